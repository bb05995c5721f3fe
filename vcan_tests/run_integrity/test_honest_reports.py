"""Every number printed is true of the run, options compose, and every accepted option completes (or is refused)."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from fivebar_hil.cli import main

ROOT = Path(__file__).resolve().parents[2]

NO_DAMPING_PARAM = '''
from controllers.interface import ControllerBase


class Hold(ControllerBase):
    """Gravity holding on every joint: no damping option."""

    def step(self, cycle):
        return self.setup.model.gravity(cycle.q)


class Damped(ControllerBase):
    """Gravity holding, with a damping option it records."""

    def __init__(self, damping=True):
        self.damping = damping

    def step(self, cycle):
        return self.setup.model.gravity(cycle.q)
'''


def _run(capsys, *argv: str) -> tuple[int, dict, str]:
    rc = main(["run", "--no-plots", "--json", *argv])
    cap = capsys.readouterr()
    lines = cap.out.strip().splitlines()
    return rc, (json.loads(lines[-1]) if lines else {}), cap.err


def _text_run(capsys, *argv: str) -> tuple[int, str]:
    rc = main(["run", "--no-plots", *argv])
    return rc, capsys.readouterr().out


def test_no_damping_is_refused_for_a_controller_without_the_option(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "holdctl.py").write_text(NO_DAMPING_PARAM)
    for spec in ("pd-gravity", "holdctl:Hold"):
        rc = main(["run", "--controller", spec, "--no-damping"])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and "has no damping option" in err[0] and spec in err[0], err
    assert not (tmp_path / "runs").exists()


def test_no_damping_reaches_a_module_controller_that_has_the_option(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "holdctl.py").write_text(NO_DAMPING_PARAM)
    rc, s, err = _run(capsys, "--controller", "holdctl:Damped", "--no-damping", "--trajectory", "hold",
                      "--duration", "0.2", "--log-dir", str(tmp_path / "r"))
    assert rc == 0, err
    assert s["damping"] is False and s["controller_description"] == "Gravity holding, with a damping option it records"
    rec = json.loads((tmp_path / "r" / "run.json").read_text())
    assert rec["controller_params"] == {"damping": False}


def test_the_summary_says_what_the_controller_is(capsys, tmp_path):
    rc, s, _ = _run(capsys, "--controller", "pd-gravity", "--trajectory", "hold", "--duration", "0.2",
                    "--log-dir", str(tmp_path / "r"))
    assert rc == 0 and s["damping"] is False
    assert s["controller_description"] == "PD with gravity compensation on every joint; no vibration damping"
    rc, text = _text_run(capsys, "--controller", "pd-gravity", "--trajectory", "hold", "--duration", "0.2",
                         "--log-dir", str(tmp_path / "r2"))
    assert "controller: pd-gravity: PD with gravity compensation" in text and "damping: on" not in text


def test_a_run_cut_short_has_no_residual_vibration(capsys, tmp_path):
    rc, s, _ = _run(capsys, "--duration", "0.5", "--seed", "3", "--log-dir", str(tmp_path / "r"))
    assert rc == 0 and s["stopped_by"] == "completed"
    assert s["move_finished"] is False and s["residual_vibration_rms_m"] is None
    assert s["move_stopped_s"] == pytest.approx(0.498) and s["last_second_rms_m"] > 0
    rc, text = _text_run(capsys, "--duration", "0.5", "--seed", "3", "--log-dir", str(tmp_path / "r2"))
    assert "move not finished (the run ended at t = 0.498 s)" in text and "residual RMS" not in text


def test_a_whole_move_has_its_residual_vibration(capsys, tmp_path):
    rc, s, _ = _run(capsys, "--seed", "3", "--log-dir", str(tmp_path / "r"))
    assert rc == 0 and s["move_finished"] is True and 0 < s["residual_vibration_rms_m"] < s["peak_vibration_m"]
    assert "last_second_rms_m" not in s


def test_a_fault_is_said_once_with_the_safe_stop(capsys, tmp_path):
    """The stop reason appears once in the printed summary (and not again on stderr), the safe stop's outcome
    and its cycles are printed."""
    rc, text = _text_run(capsys, "--fault", "heartbeat-stop:node=2:at=1.0", "--log-dir", str(tmp_path / "r"))
    err = capsys.readouterr().err
    assert rc == 1
    reason = json.loads((tmp_path / "r" / "summary.json").read_text())["stopped_by"]
    assert reason.startswith("node 2: heartbeat lost")
    assert text.count(reason) == 1 and reason not in err
    assert "safe stop: complete (" in text and "cycles" in text.split("safe stop:")[1].splitlines()[0]


def test_a_fault_with_json_is_said_once_on_stderr(capsys, tmp_path):
    rc, s, err = _run(capsys, "--fault", "heartbeat-stop:node=2:at=1.0", "--log-dir", str(tmp_path / "r"))
    assert rc == 1 and err.count(s["stopped_by"]) == 1


@pytest.mark.parametrize("rate", ["100"])
def test_the_chirp_below_its_rate_is_refused_before_the_bus(capsys, tmp_path, monkeypatch, rate):
    monkeypatch.chdir(tmp_path)
    assert main(["run", "--trajectory", "chirp", "--no-damping", "--rate", rate]) == 2
    err = capsys.readouterr().err.strip()
    assert "needs a loop rate of at least 250 Hz" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize("rate", [250.0, 500.0])
@pytest.mark.parametrize("ei", [0.7, 1.0, 1.3])
def test_the_chirp_completes_at_the_rates_it_accepts(rate, ei):
    """The identification move, without damping (as `identify` wants it), on the nominal plant and at EI 0.7 and
    1.3 (bus-less: the same records as the CAN path, vcan_tests/sim)."""
    from fivebar_hil.config import load_config
    from fivebar_hil.runners.sim import simulate
    from fivebar_hil.runners.sweep import plant_for

    cfg = load_config(None)
    s = simulate(cfg, plant_config=plant_for(cfg, {"ei_scale": ei}), rate=rate, trajectory="chirp", damping=False,
                 seed=1).summary
    assert s["stopped_by"] == "completed", s["stopped_by"]


def test_help_and_a_refusal_import_no_heavy_library():
    """The command line imports only the command given: its help and a refused value load none of numpy, python-can,
    canopen, scipy (what costs the seconds of a start)."""
    code = ("import sys\nfrom fivebar_hil.cli import main\nrc = main(sys.argv[1:])\n"
            "heavy = [m for m in ('numpy', 'can', 'canopen', 'scipy', 'matplotlib', 'numba') if m in sys.modules]\n"
            "print('HEAVY', heavy, rc)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    for argv in (["--help"], ["run", "--help"], ["run", "--rate", "-5"], ["timing", "--seed", "x"]):
        r = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, env=env, timeout=120)
        last = [ln for ln in r.stdout.splitlines() if ln.startswith("HEAVY")]
        assert last and last[0].startswith("HEAVY []"), (argv, r.stdout[-300:], r.stderr[-300:])


def test_the_help_is_plain_text(capsys):
    for command in ("run", "plant", "timing", "check", "sweep", "replay", "identify", "busload", "modes"):
        assert main([command, "--help"]) == 0
        assert "`" not in capsys.readouterr().out, command


def test_overwrite_without_a_run_directory_is_refused(capsys):
    assert main(["run", "--overwrite"]) == 2
    assert "--overwrite goes with --log-dir DIR" in capsys.readouterr().err


def test_check_on_a_local_bus_that_does_not_exist(capsys, tmp_path):
    where = tmp_path / "no-bus"
    assert main(["check", "-i", "local", "-c", str(where)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no local bus at" in err[0]
    assert not where.exists()


def test_check_where_no_device_answers(capsys, tmp_path):
    """A bus nobody answers on is "no bus": one line, exit 2, and canopen's own abort messages are not shown."""
    where = tmp_path / "empty-bus"
    where.mkdir()
    assert main(["check", "-i", "local", "-c", str(where), "--sdo-timeout", "0.05"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no device answered" in err[0], err


def test_socketcan_without_the_kernel_says_what_to_do(capsys, monkeypatch):
    import socket

    if hasattr(socket, "AF_CAN"):
        try:
            socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
            pytest.skip("this kernel has SocketCAN: the message for its absence cannot be seen here")
        except OSError:
            pass
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can0")
    assert main(["check"]) == 2
    err = capsys.readouterr().err.strip()
    assert "this kernel has no SocketCAN" in err and "environment (CAN_INTERFACE, CAN_CHANNEL)" in err


def test_the_plots_say_what_run_they_are(tmp_path):
    """Each plot of a run names its controller, seed and plant; the torque plot draws the drives' limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.axes

    from fivebar_hil.records.plots import PlotInfo, plot_torques

    info = PlotInfo("default", 7, "fivebar-default (the controller's)", [10.0, 10.0, 10.0], 2.5)
    assert info.title("Torques", "") == "Torques\ncontroller default, seed 7, plant fivebar-default (the controller's)"
    import numpy as np

    t = np.linspace(0, 1, 50)
    d = {"t": t, "tau1": np.sin(t), "tau2": np.cos(t), "tau3": t}
    calls = []
    real = matplotlib.axes.Axes.axhline

    def spy(self, y=0, *a, **k):
        calls.append(y)
        return real(self, y, *a, **k)

    matplotlib.axes.Axes.axhline = spy
    try:
        plot_torques(d, 3, info, "", tmp_path / "torques.png")
    finally:
        matplotlib.axes.Axes.axhline = real
    assert sorted(calls) == [-10.0, -10.0, -10.0, 10.0, 10.0, 10.0]
    assert (tmp_path / "torques.png").stat().st_size > 10_000
