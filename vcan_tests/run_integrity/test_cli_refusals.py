"""Bad values stop before the bus: one line on stderr, exit status 2, no run directory, in every command."""
from __future__ import annotations

import subprocess
import sys

import pytest

from fivebar_hil import __version__
from fivebar_hil.cli import main


@pytest.fixture
def here(tmp_path, monkeypatch):
    """A fresh working directory (where ``runs/`` would appear)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _refused(capsys, here, argv, *needles):
    rc = main(argv)
    cap = capsys.readouterr()
    err = cap.err.strip().splitlines()
    assert rc == 2 and len(err) == 1, (rc, err)
    assert err[0].startswith(f"fivebar-hil {argv[0]}: error: "), err
    for n in needles:
        assert n in err[0], (n, err[0])
    assert sorted(p.name for p in here.iterdir()) == sorted(a for a in argv if (here / a).exists()), \
        "a refused command created files"
    assert not (here / "runs").exists()
    return err[0]


# a bus that does not open: an unknown interface, and a SocketCAN channel that does not exist (with or
# without SocketCAN in the kernel)
BAD_BUSES = [(["-i", "no-such-interface", "-c", "x"], "unknown CAN interface"),
             (["-i", "socketcan", "-c", "nosuchcan7"], "cannot open the CAN bus (interface=socketcan, "
                                                       "channel=nosuchcan7)")]


@pytest.mark.parametrize("bus, needle", BAD_BUSES)
@pytest.mark.parametrize("command", [["run", "--duration", "0.1"], ["timing", "--duration", "0.1"], ["plant"],
                                     ["check"]])
def test_bus_that_does_not_open(capsys, here, command, bus, needle):
    _refused(capsys, here, command + bus, needle)


@pytest.mark.parametrize("command", [["run"], ["timing"], ["plant", "-i", "virtual", "-c", "seed-test"], ["sweep"]])
@pytest.mark.parametrize("seed", ["-1", "-100"])
def test_negative_seed(capsys, here, command, seed):
    _refused(capsys, here, command + ["--seed", seed], f"--seed {seed}: must be an integer >= 0")


@pytest.mark.parametrize("command", [["run"], ["timing"]])
def test_loop_rate_too_slow_for_the_model(capsys, here, command):
    line = _refused(capsys, here, command + ["--rate", "15"], "--rate 15: too slow for the model", "4.15 Hz")
    assert "16.6 Hz" in line


def test_rate_floor_of_the_single_link_is_its_first_mode(capsys, here):
    _refused(capsys, here, ["run", "--config", "single_link", "--rate", "20"], "--rate 20: too slow", "6.58 Hz")


def test_rate_unstable_by_the_designs_own_check(capsys, here, monkeypatch):
    """Above the mode floor, the closed loop's spectral radius decides (10 Hz: over 1 at the initial pose)."""
    import fivebar_hil.runners.session as session

    monkeypatch.setattr(session, "MIN_RATE_PER_MODE", 1.0)
    cfg = here / "robot.toml"          # a consumer time long enough for 10 Hz: the rate check decides
    cfg.write_text('base = "fivebar"\n[bus]\nheartbeat_consumer_ms = 10000\n')
    _refused(capsys, here, ["run", "--config", "robot.toml", "--rate", "10"], "--rate 10: too slow for the model",
             "unstable",
             "spectral radius 1.", ">= 1 at the initial pose")


def test_stable_low_rate_accepted(capsys, here):
    assert main(["run", "--rate", "20", "--duration", "0.5", "--no-plots", "--json"]) == 0


@pytest.mark.parametrize("spec, needle", [
    ("heartbeat-stop:node=2:at=100", "at=100: the run ends at 0.5 s"),
    ("emcy:node=1:code=0x2310:at=0.5", "at=0.5: the run ends at 0.5 s"),
    ("heartbeat-stop:node=2", "missing at="),
    ("node-crash:node=3", "missing at="),
    ("bus-error", "missing at="),
])
def test_fault_outside_the_run_or_without_a_time(capsys, here, spec, needle):
    _refused(capsys, here, ["run", "--duration", "0.5", "--fault", spec], f"--fault '{spec}': ", needle)


def test_fault_at_the_trajectorys_length(capsys, here):
    """Without --duration the run lasts the trajectory (pick-and-place: 4.5 s)."""
    _refused(capsys, here, ["run", "--fault", "fault-state:node=1:at=4.5"], "the run ends at 4.5 s")


def test_plant_needs_a_time_for_a_time_bound_fault(capsys, here):
    _refused(capsys, here, ["plant", "-i", "virtual", "-c", "t", "--fault", "heartbeat-stop:node=2"], "missing at=")


def test_run_hint_names_only_run_options(capsys, here):
    line = _refused(capsys, here, ["run", "--rate", "2000"], "over the 70 % budget", "--force")
    assert "--shared-rpdo" not in line


def test_busload_hint_names_only_busload_options(capsys):
    rc = main(["busload", "--rate", "2000"])
    out = capsys.readouterr().out
    verdict = [ln for ln in out.splitlines() if ln.startswith("verdict")]
    assert rc == 1 and len(verdict) == 1
    assert "--force" not in verdict[0]


def test_timing_report_errors_name_report(capsys, here):
    line = _refused(capsys, here, ["timing", "--duration", "0.1", "--report", "/proc/x/y"], "--report /proc/x/y")
    assert "--log-dir" not in line


def test_version():
    r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.strip() == f"fivebar-hil {__version__}" and r.stderr == ""
