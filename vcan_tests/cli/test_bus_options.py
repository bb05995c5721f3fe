"""Bus options like python-can's tools on every command that opens a bus: -i/-c/-b, the CAN_* environment
variables and python-can's configuration file, read by python-can itself; -b reaches the bus budget."""
from __future__ import annotations

import argparse
import importlib
import os
from pathlib import Path

import can.util
import pytest

from fivebar_hil.analysis.busload import check_rate
from fivebar_hil.cli import COMMANDS, build_parser, main
from fivebar_hil.commands.bus import command_bus
from fivebar_hil.config import load_config

BUS_COMMANDS = ("run", "timing", "plant", "check")


def opens_a_bus(modname: str) -> bool:
    """A command module that opens a CAN bus (directly, or through a session)."""
    text = Path(importlib.import_module(modname).__file__).read_text()
    return any(w in text for w in ("open_bus(", "Session(", "can.Bus(", "open_network("))


def _has_bus_options(command: str) -> bool:
    try:
        a = bus_args(command, "-i", "virtual", "-c", "ch", "-b", "500000")
    except SystemExit:
        return False
    return (a.interface, a.channel, a.bitrate) == ("virtual", "ch", 500000)


@pytest.mark.parametrize("command", [n for n, (m, _) in COMMANDS.items() if opens_a_bus(m)])
def test_every_command_that_opens_a_bus_takes_i_c_b(command):
    assert _has_bus_options(command)


@pytest.fixture
def user_can(monkeypatch, tmp_path):
    """A user's python-can set-up under a fresh HOME: the per-user configuration files are read again."""
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(can.util, "CONFIG_FILES", ["~/can.conf", "~/.can", "~/.canrc"])
    return tmp_path


def bus_args(command, *argv):
    return build_parser(command).parse_args([command, *argv])


def test_the_suite_runs_without_the_developers_python_can_setup():
    assert not [k for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG") if k in os.environ]
    assert can.util.CONFIG_FILES == []


@pytest.mark.parametrize("command", BUS_COMMANDS)
def test_every_bus_command_has_python_cans_options(command):
    a = bus_args(command, "-i", "virtual", "-c", "ch", "-b", "500000")
    assert (a.interface, a.channel, a.bitrate) == ("virtual", "ch", 500000)
    a = bus_args(command, "--interface", "socketcan", "--channel", "can0", "--bitrate", "250000")
    assert (a.interface, a.channel, a.bitrate) == ("socketcan", "can0", 250000)


@pytest.mark.parametrize("command", ("run", "timing"))
def test_no_bus_anywhere_is_the_embedded_plant(user_can, command):
    b = command_bus(bus_args(command), allow_embedded=True)
    assert b.embedded and b.bitrate is None


@pytest.mark.parametrize("command", BUS_COMMANDS)
def test_environment_names_the_bus_for_every_command(user_can, monkeypatch, command):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    monkeypatch.setenv("CAN_BITRATE", "250000")
    b = command_bus(bus_args(command), allow_embedded=True)
    assert (b.embedded, b.interface, b.channel, b.bitrate) == (False, "virtual", "from-env", 250000)
    assert "environment (CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE)" in b.describe()
    # the command line wins over the environment, option by option (python-can's own merge)
    b = command_bus(bus_args(command, "-c", "from-args", "-b", "125000"), allow_embedded=True)
    assert (b.interface, b.channel, b.bitrate) == ("virtual", "from-args", 125000)


@pytest.mark.parametrize("command", BUS_COMMANDS)
def test_config_file_names_the_bus_for_every_command(user_can, command):
    (user_can / ".canrc").write_text("[default]\ninterface = virtual\nchannel = from-file\nbitrate = 500000\n")
    b = command_bus(bus_args(command), allow_embedded=True)
    assert (b.embedded, b.interface, b.channel, b.bitrate) == (False, "virtual", "from-file", 500000)
    assert "python-can configuration" in b.describe()


@pytest.mark.parametrize("command", ("run", "timing"))
def test_embedded_flag_keeps_the_embedded_plant_whatever_the_environment_says(user_can, monkeypatch, command):
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can0")
    assert command_bus(bus_args(command, "--embedded"), allow_embedded=True).embedded
    b = command_bus(bus_args(command), allow_embedded=True)
    assert not b.embedded and (b.interface, b.channel) == ("socketcan", "can0")


def test_bitrate_without_an_interface_still_counts(user_can, monkeypatch):
    monkeypatch.setenv("CAN_BITRATE", "125000")
    b = command_bus(bus_args("run"), allow_embedded=True)
    assert b.embedded and b.bitrate == 125000


def test_run_bitrate_is_checked_against_the_budget(user_can, tmp_path, capsys):
    cfg = load_config(None)
    report = check_rate(cfg, bitrate=125000)
    # 650 bits per cycle at 500 Hz alone are 260 % of 125 kbit/s (heartbeats and statuswords add 39 %)
    assert report.bits_per_cycle_worst == 650 and 2.6 < report.load_worst < 3.0
    rc = main(["run", "-b", "125000", "--log-dir", str(tmp_path / "r"), "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("fivebar-hil run: error: ")
    assert "125 kbit/s" in err[0] and f"{report.load_worst * 100:.0f} % of 125 kbit/s" in err[0]
    assert not (tmp_path / "r").exists()                 # refused before anything was set up


def test_timing_bitrate_from_the_environment_is_checked_against_the_budget(user_can, monkeypatch, tmp_path,
                                                                           capsys):
    monkeypatch.setenv("CAN_BITRATE", "125000")
    rc = main(["timing", "--report", str(tmp_path / "t"), "--duration", "0.1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "125 kbit/s" in err[0]


def test_unknown_interface_from_the_environment_is_one_line(user_can, monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("CAN_INTERFACE", "nonesuch")
    rc = main(["run", "--log-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "unknown CAN interface (environment (CAN_INTERFACE))" in err[0]


def test_add_bus_arguments_documents_where_unset_options_come_from():
    from drivers.bus_options import add_bus_arguments

    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    text = p.format_help()
    assert "CAN_INTERFACE" in text and "~/.canrc" in text
