"""The bus-less lockstep path against the CAN path: the same records and the same summary, value for value."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fivebar_hil.config import load_config
from fivebar_hil.records.runlog import format_cell
from fivebar_hil.records.summary import summarize
from fivebar_hil.runners.session import Session, SessionOptions
from fivebar_hil.runners.sim import simulate

#: what only the bus path has: the machine's timing and the safe stop's protocol
BUS_ONLY = {"wall_s", "log_dir", "safe_stop_s", "safe_stop"}
#: columns that time the machine (the bus-less path has no bus to time, and sends no SYNC)
TIMING = {"sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us", "t_epoch"}
#: the drives' statuswords: the bus-less path models no drive's state machine on the bus (with the compact layout it
#: decodes no statusword at all; with the classic one it shows the bare CiA 402 pattern of the state)
NOT_SIMULATED = {"statusword1", "statusword2", "statusword3"}


def _config(tmp_path) -> str:
    """The default robot with heartbeat consumer times of 10 s: a loaded machine may starve the heartbeat
    threads of a lockstep run for longer than 300 ms; what is compared here is the physics."""
    path = tmp_path / "robot.toml"
    path.write_text('base = "fivebar"\n[bus]\nheartbeat_consumer_ms = 10000\n')
    return str(path)


def _can_run(tmp_path, **kw):
    kw.setdefault("config", _config(tmp_path))
    s = Session(SessionOptions(log_dir=str(tmp_path / "run"), **kw))
    res = s.execute()
    return s, res, summarize(s.log, res, s.cfg, s.trajectory, s.rate, s.manager.damps, s.log_dir,
                             s.manager.description)


def _compare(session, summary, sim) -> None:
    a = {k: v for k, v in summary.items() if k not in BUS_ONLY}
    b = {k: v for k, v in sim.summary.items() if k not in BUS_ONLY}
    assert a == b
    log = session.log
    assert log.n == sim.n
    for name in log.columns:
        if name in TIMING or name in NOT_SIMULATED:
            continue
        # the CAN path's columns come back from cycles.csv: the bus-less values as written there
        written = np.array([float(format_cell(v)) if format_cell(v) else np.nan for v in sim.column(name).tolist()])
        np.testing.assert_array_equal(log.column(name), written, err_msg=name)


def test_default_move_same_as_the_can_path(tmp_path) -> None:
    session, res, summary = _can_run(tmp_path, seed=7)
    assert res.stopped_by == "completed"
    _compare(session, summary, simulate(_config(tmp_path), seed=7))


def test_other_plant_rate_and_no_damping_same_as_the_can_path(tmp_path) -> None:
    """A plant that is not the controller's (stiffer strip, heavier payload, more friction) at 250 Hz."""
    base = load_config(_config(tmp_path))
    plant = dataclasses.replace(
        base, beam=dataclasses.replace(base.beam, youngs_modulus=1.25 * base.beam.youngs_modulus, payload_mass=0.3),
        joints=tuple(dataclasses.replace(j, viscous=1.5 * j.viscous, coulomb=1.5 * j.coulomb) for j in base.joints))
    kw = dict(seed=3, rate=250.0, plant_config=plant, duration=2.0, damping=False)
    session, res, summary = _can_run(tmp_path, **kw)
    sim = simulate(base, seed=3, rate=250.0, plant_config=plant, duration=2.0, damping=False)
    _compare(session, summary, sim)
    # and the plant did differ: the controller's own plant gives another record
    other = simulate(base, seed=3, rate=250.0, duration=2.0, damping=False)
    assert not np.array_equal(other.column("tip_true"), sim.column("tip_true"))


def test_a_stop_by_the_loop_checks_same_as_the_can_path(tmp_path) -> None:
    """A plant the design cannot hold (a strip 3 % as stiff): the same stop, at the same cycle, same reason."""
    base = load_config(_config(tmp_path))
    soft = dataclasses.replace(base.beam, youngs_modulus=0.03 * base.beam.youngs_modulus)
    plant = dataclasses.replace(base, beam=soft)
    session, res, summary = _can_run(tmp_path, seed=1, plant_config=plant)
    sim = simulate(base, seed=1, plant_config=plant)
    if res.stopped_by == "completed":
        pytest.fail("the soft strip was expected to trip a check; pick a plant that does")
    _compare(session, summary, sim)


def test_single_link_rig_same_as_the_can_path(tmp_path) -> None:
    """The single flexible-link rig (one drive, no linkage kernel): the same record as on the CAN stack."""
    path = tmp_path / "rig.toml"
    path.write_text('base = "single_link"\n[bus]\nheartbeat_consumer_ms = 10000\n')
    session, res, summary = _can_run(tmp_path, config=str(path), seed=5, duration=2.0)
    assert res.stopped_by == "completed"
    sim = simulate(str(path), seed=5, duration=2.0)
    assert sim.summary["stopped_by"] == "completed" and len(sim.summary["tracking_rms_rad"]) == 1
    _compare(session, summary, sim)


def test_a_tpdo_field_the_plant_does_not_fill_is_a_one_line_error(monkeypatch) -> None:
    """A layout mapping an object the bus-less plant has no value for: UserError naming the frame and object."""
    import fivebar_hil.cycle.codecs as codecs
    from fivebar_hil.errors import UserError

    real = codecs.default_layout

    def layout(cfg):
        out = real(cfg)
        tpdo = out["drives"][1]["tpdos"][-1]
        tpdo["entries"] = [*tpdo["entries"][:1], [0x6061, 0, 8, True]]     # modes of operation display
        return out

    monkeypatch.setattr(codecs, "default_layout", layout)
    with pytest.raises(UserError, match=r"COB-ID 0x282\) maps 0x6061:00: the bus-less simulation fills only"):
        simulate(None, seed=0, duration=0.01)


def test_the_start_torque_is_what_the_drives_act_on_when_the_loop_begins():
    """The bus-less port's start-up: the torques of its last SYNC are what the drives apply over the loop's first
    step, and what :meth:`start_torque` names (a cycle held before the loop commanded holds them)."""
    from fivebar_hil.cycle.port import RunMode
    from fivebar_hil.cycle.sim_port import SimulatedHardware
    from fivebar_hil.devices import joint_scaling
    from fivebar_hil.runners.sim import resolve

    cfg = resolve("fivebar", 100.0)
    port = SimulatedHardware(cfg, cfg, 0, RunMode())
    assert port.start_torque() is None
    holding = np.array([0.05, 1.6, -0.25])
    port.start(lambda q: holding)
    quantum = np.array([joint_scaling(d).nm_per_permille for d in cfg.drives])
    np.testing.assert_array_equal(port.start_torque(), holding)
    port.sync()                                   # the loop's first SYNC: the start-up's last RPDO acts
    assert np.all(np.abs(np.array(port.truth().torque) - holding) <= quantum / 2 + 1e-12), port.truth().torque
