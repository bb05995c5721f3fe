"""``fivebar-hil plant``: ready line, clean stop on SIGINT/SIGTERM, python-can configuration, one-line errors."""
from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest
from canopen_master import parse_summary, plant_command

from fivebar_hil.cli import main


def _env(tmp_path, **extra):
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env["HOME"] = str(tmp_path)             # no ~/.canrc
    env.update(extra)
    return env


def _run_until_ready(args, env, sig):
    p = subprocess.Popen(plant_command() + ["plant"] + args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env, cwd=env["HOME"])
    first = p.stderr.readline()
    if ": ready:" in first:
        time.sleep(0.1)
        p.send_signal(sig)
    out, err = p.communicate(timeout=60)
    return p.returncode, first, err, out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_runs_until_signalled_and_stops_cleanly(tmp_path, sig):
    rc, first, rest, out = _run_until_ready(["-i", "virtual", "-c", "cli-test", "--config", "single_link",
                                             "--seed", "3"], _env(tmp_path), sig)
    assert first.startswith("fivebar-hil plant: ready: ") and "virtual cli-test" in first and "seed 3" in first
    lines = rest.strip().splitlines()
    assert rc == 0 and len(lines) == 1 and out == ""
    assert lines[0].startswith("fivebar-hil plant: stopped: ")
    c = parse_summary(lines[0])
    assert c["bootups"] == 2 and c["syncs"] == 0


def test_interface_and_channel_from_the_environment(tmp_path):
    rc, first, rest, _ = _run_until_ready(["--config", "single_link"],
                                          _env(tmp_path, CAN_INTERFACE="virtual", CAN_CHANNEL="from-env"),
                                          signal.SIGTERM)
    assert rc == 0 and "virtual from-env" in first


@pytest.mark.parametrize("args,env,words", [
    (["-i", "no-such-interface", "-c", "x"], {}, "no-such-interface"),
    ([], {}, "no CAN interface given"),
    (["-i", "virtual", "--seed", "-1"], {}, "--seed"),
    (["-i", "virtual", "--tpdo-delay-us", "-5"], {}, "--tpdo-delay-us"),
    (["-i", "virtual", "--config", "missing.toml"], {}, "missing.toml"),
    (["-i", "virtual", "-b", "0"], {}, "--bitrate"),
    (["-i", "socketcan", "-c", "no-such-if0"], {},
     "cannot open the CAN bus (interface=socketcan, channel=no-such-if0)"),
])
def test_bad_input_is_one_line_and_status_2(tmp_path, monkeypatch, capsys, args, env, words):
    for k in list(os.environ):
        if k.startswith("CAN_"):
            monkeypatch.delenv(k)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    rc = main(["plant"] + args)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert rc == 2, err
    assert len(lines) == 1 and lines[0].startswith("fivebar-hil plant: error: ") and words in lines[0]
    assert "Traceback" not in err
