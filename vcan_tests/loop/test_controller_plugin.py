"""Bring your own controller: the documented example (docs/controllers.md), the registry, the [controller] table,
the loop's checks."""
import ast
import csv
import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from controllers.trajectory import named_trajectory
from fivebar_hil.cli import main
from fivebar_hil.config import load_config
from fivebar_hil.model.rigid import RigidFiveBar

ROOT = Path(__file__).resolve().parents[2]
P = 1.0 / 500.0


def _readme_controller() -> str:
    text = (ROOT / "docs" / "controllers.md").read_text()
    section = text.split("# Bring your own controller", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the section shows exactly one python block"
    return blocks[0]


def _run(tmp_path, name, *args):
    d = tmp_path / name
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["run", "--log-dir", str(d), "--json", "--no-plots", "--seed", "7", *args])
    lines = out.getvalue().strip().splitlines()
    return rc, (json.loads(lines[-1]) if lines else None), err.getvalue(), d


def _rows(d):
    with open(d / "cycles.csv") as f:
        return list(csv.DictReader(f))


def test_readme_controller_runs_and_commands_its_law(tmp_path, monkeypatch):
    """The documented block saved as a module runs with --controller module:Class; the torques are its PD law."""
    src = _readme_controller()
    (tmp_path / "my_pd.py").write_text(src)
    monkeypatch.chdir(tmp_path)                     # found in the current directory, as the README says
    rc, s, err, d = _run(tmp_path, "readme", "--controller", "my_pd:JointPD", "--duration", "1.5")
    assert rc == 0 and s["stopped_by"] == "completed", err
    assert s["cycles"] == 750
    assert max(s["tracking_rms_rad"]) < 0.05, s     # a plain PD without feed-forward still follows the move
    # an independent evaluation of the README's law on the logged measurements and the trajectory
    cfg = load_config()
    traj = named_trajectory("pick-and-place", cfg)
    rigid = RigidFiveBar(cfg)
    rows = _rows(d)
    lim = 10.0
    worst = 0.0
    for r in rows[:: 7]:
        k = int(r["cycle"])
        q = np.array([float(r[f"q{j}"]) for j in (1, 2, 3)])
        qd = np.array([float(r[f"qd{j}"]) for j in (1, 2, 3)])
        qr, qdr, _ = traj.sample((k + 1) * P)
        want = np.clip(20.0 * (qr - q) + 1.5 * (qdr - qd) + rigid.gravity(q[1], q[2]), -lim, lim)
        got = np.array([float(r[f"tau{j}"]) for j in (1, 2, 3)])
        worst = max(worst, float(np.max(np.abs(got - want))))
    assert worst < 1e-6, worst                    # cycles.csv keeps 9 significant digits
    # gravity holding: at rest at the start, joints 2-3 carry the gravity torque
    g = rigid.gravity(cfg.joints[1].initial_position, cfg.joints[2].initial_position)
    assert float(rows[0]["tau2"]) == pytest.approx(g[1], abs=0.05)


BAD = textwrap.dedent('''
    import math
    from controllers.standard import JointPDController

    class Bad(JointPDController):
        """Behaves until cycle 100, then does what ``mode`` says."""

        def __init__(self, mode="nan", **kw):
            super().__init__(**kw)
            self.mode = mode

        def step(self, cycle):
            tau = list(super().step(cycle))
            if cycle.k < 100:
                return tau
            if self.mode == "nan":
                tau[1] = math.nan
            elif self.mode == "few":
                tau = tau[:2]
            elif self.mode == "over":
                tau[2] = 10.5
            elif self.mode == "raise":
                raise ZeroDivisionError("gain schedule ran out")
            return tau
''')


@pytest.mark.parametrize("mode, reason", [
    ("nan", "controller 'badctl:Bad': step: torque of joint 2 not finite (nan)"),
    ("few", "controller 'badctl:Bad': step returned 2 torque(s) for 3 joints"),
    ("over", "controller 'badctl:Bad': step: torque of joint 3 10.5 N*m beyond the drive's limit 10 N*m"),
    ("raise", "controller 'badctl:Bad' raised in step: ZeroDivisionError: gain schedule ran out"),
])
def test_misbehaving_controller_stops_safely_with_the_reason(tmp_path, monkeypatch, mode, reason):
    (tmp_path / "badctl.py").write_text(BAD)
    cfg = tmp_path / "robot.toml"
    cfg.write_text(f'base = "fivebar"\n[controller]\nname = "badctl:Bad"\nmode = "{mode}"\n')
    monkeypatch.chdir(tmp_path)
    rc, s, err, d = _run(tmp_path, mode, "--config", str(cfg), "--duration", "1", "--trajectory", "hold")
    assert rc == 1
    assert s["stopped_by"] == reason and s["faults"][0]["kind"] == "command"
    assert s["stop_time_s"] == pytest.approx(s["loop_start_s"] + 100 * P)
    assert err.strip().splitlines()[-1] == f"fivebar-hil run: stopped: {reason}"
    assert "Traceback" not in err
    assert s["cycles"] == 100 and len(_rows(d)) == 100      # the bad command was never sent
    assert s["safe_stop"]["complete"] is True
    if mode == "raise":
        tb = (d / "error.txt").read_text()
        assert tb.startswith("Traceback") and "ZeroDivisionError: gain schedule ran out" in tb


@pytest.mark.parametrize("spec, needle", [
    ("no-such-controller", "not a registered controller (default, lqi, pd-gravity"),
    ("no_such_module:X", "no module named 'no_such_module'"),
    ("controllers.standard:Nope", "module 'controllers.standard' has no attribute 'Nope'"),
    ("controllers.standard:", "expected module:Class"),
])
def test_bad_controller_spec_one_line_exit_2_before_the_bus(tmp_path, monkeypatch, capsys, spec, needle):
    from fivebar_hil.runners import session as session_mod

    def no_bus(self):
        raise AssertionError("the bus must not be opened")

    monkeypatch.setattr(session_mod.Session, "execute", no_bus)
    rc = main(["run", "--controller", spec, "--log-dir", str(tmp_path / "r"), "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and needle in err[0], err
    assert err[0].startswith("fivebar-hil run: error: ")
    assert not (tmp_path / "r").exists()


def test_bad_controller_parameters_from_the_toml_one_line(tmp_path, capsys):
    cfg = tmp_path / "robot.toml"
    cfg.write_text('base = "fivebar"\n[controller]\nname = "pd-gravity"\nbandwith_hz = 2.0\n')
    rc = main(["run", "--config", str(cfg), "--log-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "controller 'pd-gravity'" in err[0] and "bandwith_hz" in err[0], err
    cfg.write_text('base = "fivebar"\n[controller]\nname = "default"\nzeta = -1\n')
    rc = main(["run", "--config", str(cfg), "--log-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == ["fivebar-hil run: error: controller 'default': controller parameter zeta = -1: "
                               "must be a number > 0"]
    # --no-damping is a parameter of the controller: one that does not take it says so
    cfg.write_text('base = "fivebar"\n[controller]\nname = "pd-gravity"\n')
    rc = main(["run", "--config", str(cfg), "--no-damping", "--log-dir", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "damping" in err[0], err


def test_controller_table_and_option(tmp_path):
    from controllers.standard import DampedRigidController, JointPDController
    from fivebar_hil.runners.session import Session, SessionOptions

    cfg = tmp_path / "robot.toml"
    cfg.write_text('base = "fivebar"\n[controller]\nname = "pd-gravity"\nbandwidth_hz = 1.5\n')
    s = Session(SessionOptions(config=str(cfg), log_dir=str(tmp_path / "a")))
    ctl = s.manager.controller
    assert isinstance(ctl, JointPDController) and ctl.bandwidth_hz == 1.5
    m = np.diag(s.manager.setup.model.mass_matrix(s.manager.setup.q_initial))
    assert ctl.law.kp == pytest.approx(m * (2 * np.pi * 1.5) ** 2)
    # the option names another controller: the table's parameters stay with the table's controller
    s = Session(SessionOptions(config=str(cfg), controller="default", damping=False, log_dir=str(tmp_path / "b")))
    assert isinstance(s.manager.controller, DampedRigidController) and s.manager.controller.damping is False
    assert s.controller_name == "default"


def test_builtin_controllers_registered_through_entry_points():
    """The registry is the installed distribution's entry points, as pyproject.toml declares them."""
    import tomllib

    from fivebar_hil.control.registry import ENTRY_POINT_GROUP, registered_controllers, resolve_controller

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"][ENTRY_POINT_GROUP]
    eps = registered_controllers()
    assert {k: v.value for k, v in eps.items()} == declared
    from controllers.adaptive import AdaptiveDampedController
    from controllers.standard import DampedRigidController, JointPDController

    assert resolve_controller("default") is AdaptiveDampedController
    assert resolve_controller("lqi") is DampedRigidController
    assert resolve_controller("pd-gravity") is JointPDController


def test_builtin_names_resolve_from_the_package_itself(monkeypatch):
    """The package's own names do not depend on the installed entry-point table (a stale one cannot shadow them)."""
    import fivebar_hil.control.registry as control
    from controllers.adaptive import AdaptiveDampedController
    from controllers.standard import DampedRigidController

    monkeypatch.setattr(control, "_LOADED", {})
    monkeypatch.setattr(control, "registered_controllers", lambda: {})       # no distribution registers anything
    assert set(control.BUILTIN_CONTROLLERS) == {"default", "lqi", "pd-gravity"}
    assert control.resolve_controller("default") is AdaptiveDampedController
    assert control.resolve_controller("lqi") is DampedRigidController


def test_controllers_import_nothing_from_the_harness():
    for path in sorted((ROOT / "controllers").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0 else []
            assert not any(n == "fivebar_hil" or n.startswith("fivebar_hil.") for n in names), (path, names)
    # and they import with the harness unavailable
    code = ("import sys; sys.modules['fivebar_hil'] = None\n"
            "import controllers.interface, controllers.standard, controllers.trajectory, controllers.limits\n"
            "import controllers.rigid, controllers.damping\nprint('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


STALE = textwrap.dedent('''
    from controllers.standard import JointPDController

    class Marked(JointPDController):
        """Its stale cycles command a marker torque, and count."""

        def __init__(self, **kw):
            super().__init__(**kw)
            self.stale_cycles = []

        def stale(self, cycle):
            self.stale_cycles.append(cycle.k)
            assert cycle.last_torque.shape == (3,) and cycle.estimate is None
            return [0.125, 1.5, -0.25]
''')


def test_stale_cycles_go_to_the_controllers_stale(tmp_path, monkeypatch):
    """Cycles with feedback missing call the controller's stale(); what it returns is sent (and checked)."""
    (tmp_path / "stalectl.py").write_text(STALE)
    monkeypatch.chdir(tmp_path)
    rc, s, err, d = _run(tmp_path, "stale", "--controller", "stalectl:Marked", "--trajectory", "hold",
                         "--duration", "1", "--fault", "tpdo-drop:node=1:rate=0.2", "--max-missing-cycles", "50")
    assert rc == 0 and s["stopped_by"] == "completed", (s, err)
    rows = _rows(d)
    held = [r for r in rows if r["held"] == "1"]
    assert len(held) == s["held_cycles"] > 20
    for r in held:
        assert [float(r[f"tau{j}"]) for j in (1, 2, 3)] == [0.125, 1.5, -0.25]
    good = [r for r in rows if r["held"] == "0"]
    assert all(float(r["tau1"]) != 0.125 for r in good)


def test_timing_takes_the_controller_option(tmp_path, monkeypatch, capsys):
    from fivebar_hil.runners import session as session_mod

    def no_bus(self):
        raise AssertionError("the bus must not be opened")

    monkeypatch.setattr(session_mod.Session, "execute", no_bus)
    rc = main(["timing", "--controller", "no_such_module:X", "--report", str(tmp_path / "t")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("fivebar-hil timing: error: --controller"), err


BANG = '''
import numpy as np
from controllers.interface import ControllerBase


class Bang(ControllerBase):
    """Gravity, and from cycle 100 on joint 1 at its drive's torque limit, the sign alternating each cycle."""

    def prepare(self, setup):
        super().prepare(setup)
        self.limit = np.asarray(setup.torque_max, dtype=float)

    def step(self, cycle):
        tau = np.clip(self.setup.model.gravity(cycle.q), -0.5 * self.limit, 0.5 * self.limit)
        if cycle.k >= 100:
            tau[0] = self.limit[0] * (1 if cycle.k % 2 else -1)
        return tau
'''


def test_torque_at_the_limit_too_long_stops_on_the_same_cycle_with_and_without_the_bus(tmp_path, monkeypatch):
    """0.2 s (100 cycles at 500 Hz) at a drive's limit stops the run: in `run` over the CAN stack and in the
    bus-less simulation of sweeps, on cycle 100 + 99."""
    from fivebar_hil.runners.sim import simulate

    (tmp_path / "bang.py").write_text(BANG)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    rc, s, err, d = _run(tmp_path, "bang", "--controller", "bang:Bang", "--duration", "1.0")
    assert rc != 0 and s is not None, err
    assert re.fullmatch(r"joint 1 \(node 1\): torque at the drive's limit [0-9.]+ N\*m for 100 cycles "
                        r"\(0\.2 s\) in a row", s["stopped_by"]), s["stopped_by"]
    assert s["stop_time_s"] == pytest.approx(s["loop_start_s"] + 199 * P, abs=1e-9)
    sim = simulate(controller="bang:Bang", duration=1.0, seed=7)
    assert sim.summary["stopped_by"] == s["stopped_by"]
    assert sim.summary["stop_time_s"] == pytest.approx(s["stop_time_s"], abs=1e-9)


def test_a_registered_controller_is_looked_up_once_per_process(monkeypatch):
    """The entry-point scan (~10 ms) runs for the first lookup of a name, not for every run of a sweep."""
    from importlib import metadata

    import fivebar_hil.control.registry as control
    from controllers.standard import JointPDController

    monkeypatch.setattr(control, "_LOADED", {})
    calls = []
    ep = metadata.EntryPoint("other-pd", "controllers.standard:JointPDController", control.ENTRY_POINT_GROUP)
    monkeypatch.setattr(control, "registered_controllers", lambda: calls.append(1) or {"other-pd": ep})
    assert control.resolve_controller("other-pd") is JointPDController
    assert control.resolve_controller(" other-pd ") is JointPDController
    assert calls == [1]
    assert control.resolve_controller("pd-gravity") is JointPDController    # a built-in name: no scan
    assert calls == [1]
    with pytest.raises(control.InputError, match="not a registered controller"):
        control.resolve_controller("no-such-controller")
    assert calls == [1, 1]                           # an unknown name is looked up again (it may be installed)


AHEAD = '''
from controllers.standard import JointPDController

EVENTS = []


class Ahead(JointPDController):
    """The PD law; records when its ahead and step run, and raises in ahead at ``fail_at`` (a reference time)."""

    def __init__(self, fail_at=-1.0, **kw):
        super().__init__(**kw)
        self.fail_at = fail_at

    def ahead(self, reference):
        EVENTS.append(("ahead", round(reference.t, 9)))
        if abs(reference.t - self.fail_at) < 1e-9:
            raise LookupError("no feed-forward table here")

    def step(self, cycle):
        EVENTS.append(("step", round(cycle.reference.t, 9)))
        return super().step(cycle)
'''


def test_ahead_runs_after_the_cycles_rpdos_with_the_next_steps_reference(tmp_path, monkeypatch):
    """In a run the controller's ahead comes after the cycle's RPDOs are sent and before the next SYNC, with the
    reference the next step receives; one raising there stops the robot with the reason in one line."""
    from fivebar_hil.cycle import canopen_port as hardware

    (tmp_path / "aheadctl.py").write_text(AHEAD)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    import aheadctl

    events = aheadctl.EVENTS
    sync, write = hardware.CanopenHardware.sync, hardware.CanopenHardware.write
    monkeypatch.setattr(hardware.CanopenHardware, "sync", lambda self: (events.append(("sync",)), sync(self))[1])
    monkeypatch.setattr(hardware.CanopenHardware, "write",
                        lambda self, tau: (events.append(("rpdo",)), write(self, tau))[1])
    rc, s, err, d = _run(tmp_path, "ahead", "--controller", "aheadctl:Ahead", "--duration", "0.2",
                         "--trajectory", "hold")
    assert rc == 0 and s["cycles"] == 100, err
    cycles = events[events.index(("ahead", round(P, 9))):]    # from the loop's preparation on
    k = 0
    i = 1
    while k < 99:
        # SYNC k -> step (reference at SYNC k + 1) -> RPDOs -> ahead (reference at SYNC k + 2)
        assert cycles[i:i + 4] == [("sync",), ("step", round((k + 1) * P, 9)), ("rpdo",),
                                   ("ahead", round((k + 2) * P, 9))], (k, cycles[i:i + 4])
        i += 4
        k += 1
    events.clear()
    cfg = tmp_path / "robot.toml"
    cfg.write_text(f'base = "fivebar"\n[controller]\nname = "aheadctl:Ahead"\nfail_at = {60 * P}\n')
    rc, s, err, d = _run(tmp_path, "ahead-fails", "--config", str(cfg), "--duration", "1", "--trajectory", "hold")
    reason = "controller 'aheadctl:Ahead' raised in ahead: LookupError: no feed-forward table here"
    assert rc == 1 and s["stopped_by"] == reason and s["faults"][0]["kind"] == "command"
    assert s["stop_time_s"] == pytest.approx(s["loop_start_s"] + 58 * P)   # ahead of cycle 59 ran after cycle 58
    assert "Traceback" not in err and s["safe_stop"]["complete"] is True
    assert "LookupError" in (d / "error.txt").read_text()
