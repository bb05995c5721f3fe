"""Bus and network set-up: python-can's conventions (only the given arguments; env vars and config file fill in)."""
from __future__ import annotations

import argparse
import time

import can
import pytest

from drivers.bus_options import add_bus_arguments
from drivers.errors import BusError
from drivers.network import bus_kwargs, open_bus, open_bus_from_args, open_network


@pytest.fixture
def clean_env(monkeypatch, tmp_path):
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))     # no user config file unless the test writes one
    # python-can's per-user configuration files (the suite switches them off: vcan_tests/conftest.py)
    monkeypatch.setattr(can.util, "CONFIG_FILES", ["~/can.conf", "~/.can", "~/.canrc"])
    return tmp_path


def test_only_given_keys_are_passed():
    assert bus_kwargs() == {}
    assert bus_kwargs("socketcan", "can0") == {"interface": "socketcan", "channel": "can0"}
    assert bus_kwargs(channel="vcan0", bitrate=500000) == {"channel": "vcan0", "bitrate": 500000}


def test_environment_fills_in(clean_env, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "env-channel")
    bus = open_bus()
    try:
        assert isinstance(bus, can.interfaces.virtual.VirtualBus) and bus.channel_id == "env-channel"
    finally:
        bus.shutdown()
    bus = open_bus(channel="given")        # a given argument wins over the environment
    try:
        assert bus.channel_id == "given"
    finally:
        bus.shutdown()


def test_config_file_fills_in(clean_env):
    (clean_env / ".canrc").write_text("[default]\ninterface = virtual\nchannel = file-channel\n")
    bus = open_bus()
    try:
        assert isinstance(bus, can.interfaces.virtual.VirtualBus) and bus.channel_id == "file-channel"
    finally:
        bus.shutdown()


def test_bad_bus_is_one_line_user_error(clean_env):
    with pytest.raises(BusError, match=r"^cannot open the CAN bus \(interface=nonesuch, channel=x\): ") as e:
        open_bus("nonesuch", "x")
    assert "\n" not in str(e.value)
    with pytest.raises(BusError, match=r"no CAN interface given: use -i/--interface and -c/--channel"):
        open_bus()


def test_cli_arguments_follow_python_can():
    p = argparse.ArgumentParser()
    add_bus_arguments(p)
    a = p.parse_args(["-i", "virtual", "-c", "cli-channel", "-b", "500000"])
    assert (a.interface, a.channel, a.bitrate) == ("virtual", "cli-channel", 500000)
    bus = open_bus_from_args(a)
    try:
        assert bus.channel_id == "cli-channel"
    finally:
        bus.shutdown()


def test_network_ignores_29_bit_frames(can_interface, can_channel):
    net = open_network(open_bus(can_interface, can_channel), notifier_cycle=0.05)
    other = can.Bus(interface=can_interface, channel=can_channel)
    try:
        got = []
        net.subscribe(0x701, lambda cid, data, ts: got.append(bytes(data)))
        other.send(can.Message(arbitration_id=0x701, data=b"\x7f", is_extended_id=True))
        other.send(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.002)
        assert got == [b"\x05"]          # the 29-bit frame, sent first, was not delivered
    finally:
        other.shutdown()
        net.disconnect()
