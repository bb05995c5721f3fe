"""The reference-only work done between cycles: the controller's ``ahead`` and the host's ``finish``.

``ahead(reference)`` must not change what a controller returns (a replay may not call it), and the
host runs it, with the filter's predict, after a cycle's commands are sent.
"""
from __future__ import annotations

import numpy as np
import pytest

from controllers.interface import Cycle, ModalEstimate, Reference, StaleCycle
from controllers.standard import DampedRigidController
from controllers.trajectory import named_trajectory
from fivebar_hil.config import load_config
from fivebar_hil.control.design import design_loop
from fivebar_hil.control.host import UnsafeCommand, build_host
from fivebar_hil.control.setup import controller_setup


@pytest.fixture(scope="module")
def robot():
    cfg = load_config()
    return cfg, design_loop(cfg)


def _cycles(cfg, design, n: int, seed: int = 3):
    """Cycles along the default move with noisy measurements and a made-up estimate; every 7th one stale."""
    traj = named_trajectory("pick-and-place", cfg)
    period = design.period
    rng = np.random.default_rng(seed)
    dim = design.estimator.c.shape[1]
    n_modes = design.modes.n_modes
    out = []
    for k in range(n):
        q, qd, qdd = traj.sample((k + 1) * period)
        ref = Reference((k + 1) * period, np.asarray(q, float), np.asarray(qd, float), np.asarray(qdd, float),
                        rng.normal(0.0, 5.0, size=3))
        if k % 7 == 6:
            out.append(StaleCycle(k, k * period, ref, np.array([0.1, 1.5, -0.2])))
            continue
        qm, qdm, _ = traj.sample(k * period)
        qm = np.asarray(qm, float) + rng.normal(0.0, 1e-4, size=3)
        qdm = np.asarray(qdm, float) + rng.normal(0.0, 1e-3, size=3)
        st = np.zeros(dim)
        st[0] = qm[0]
        st[1:] = rng.normal(0.0, 1e-4, size=dim - 1)
        out.append(Cycle(k, k * period, qm, qdm, 1e-6, ref, ModalEstimate(st, n_modes, 0.0)))
    return out


@pytest.mark.parametrize("damping", [True, False])
def test_ahead_does_not_change_a_single_torque(robot, damping):
    """The default controller with ahead called before every cycle returns the same torques, to the last bit, as
    one that never gets it; stale cycles in between move its reference filter once either way."""
    cfg, design = robot
    setup = controller_setup(cfg, design)
    with_, without = DampedRigidController(damping=damping), DampedRigidController(damping=damping)
    with_.prepare(setup)
    without.prepare(setup)
    taus = {id(with_): [], id(without): []}
    for c in _cycles(cfg, design, 400):
        with_.ahead(c.reference)
        with_.ahead(c.reference)                       # twice: computed once per reference time
        for ctl in (with_, without):
            tau = ctl.stale(c) if isinstance(c, StaleCycle) else ctl.step(c)
            taus[id(ctl)].append(np.asarray(tau, dtype=float))
    a, b = np.array(taus[id(with_)]), np.array(taus[id(without)])
    assert a.shape == (400, 3) and np.any(a[:, 0] != 0.0)
    assert np.array_equal(a, b)


def test_host_finish_predicts_and_hands_the_next_reference_ahead(robot):
    """update: correction and torques only; finish: the filter's predict with the joint-1 torque just commanded
    and the controller's ahead with the reference its next step receives."""
    cfg, design = robot
    host = build_host(cfg, design, named_trajectory("pick-and-place", cfg), "lqi")
    seen: list[float] = []
    steps: list[float] = []
    ctl = host.controller
    ahead, step = ctl.ahead, ctl.step
    ctl.ahead = lambda r: (seen.append(r.t), ahead(r))[1]
    ctl.step = lambda c: (steps.append(c.reference.t), step(c))[1]
    host._ahead = ctl.ahead
    host.prepare(50)
    P = design.period
    assert seen == [pytest.approx(P)]                  # before the first cycle: cycle 0's reference
    q = np.array([j.initial_position for j in cfg.joints])
    for k in range(20):
        out = host.update(k, q, np.zeros(3), 2e-6)
        posterior = host.estimator.x.copy()
        assert np.isnan(out.tip_estimate) and len(seen) == k + 1
        host.finish()
        sched = design.estimator
        want = sched.ad.at(q[1], q[2]) @ posterior + sched.bd.at(q[1], q[2])[:, 0] * float(out.tau[0])
        assert np.allclose(host.estimator.x, want, rtol=1e-9, atol=1e-15)
        assert out.tip_estimate == pytest.approx(float(design.estimator.tip_row @ want))
        assert seen[-1] == pytest.approx((k + 2) * P)
        host.finish()                                  # a second finish does nothing
        assert len(seen) == k + 2
    assert steps == pytest.approx(seen[:-1])


def test_update_without_finish_gives_the_same_torques(robot):
    """A caller that never calls finish (no bus) gets the same torques: the next update finishes the cycle.

    The two hosts share one loop design, their cycles interleaved: each blends its schedule in a buffer of
    its own."""
    cfg, design = robot
    traj = named_trajectory("pick-and-place", cfg)
    a, b = build_host(cfg, design, traj), build_host(cfg, design, traj)
    a.prepare(300)
    b.prepare(300)
    rng = np.random.default_rng(1)
    for k in range(300):
        qr = a.reference(k).q
        q = qr + rng.normal(0.0, 1e-4, size=3)
        ta = a.update(k, q, np.zeros(3), 1e-6).tau
        a.finish()
        tb = b.update(k, q, np.zeros(3), 1e-6).tau
        assert np.array_equal(ta, tb)
        a.refill(k)
        b.refill(k)


def test_an_ahead_that_raises_is_an_unsafe_command(robot):
    cfg, design = robot
    host = build_host(cfg, design, named_trajectory("hold", cfg))
    host.prepare(10)
    q = np.array([j.initial_position for j in cfg.joints])
    host.update(0, q, np.zeros(3), 0.0)

    def boom(r):
        raise KeyError("table")

    host._ahead = boom
    with pytest.raises(UnsafeCommand) as e:
        host.finish()
    assert e.value.reason == "controller 'default' raised in ahead: KeyError: 'table'"
    assert "KeyError" in e.value.traceback


def test_host_finish_predicts_on_the_adaptive_tables(robot):
    """With the adaptive default controller the filter predicts with the tables at the controller's point."""
    cfg, design = robot
    host = build_host(cfg, design, named_trajectory("pick-and-place", cfg))
    assert host.adaptive
    host.prepare(30)
    q = np.array([j.initial_position for j in cfg.joints])
    tables = host.setup.joint1
    for k in range(10):
        out = host.update(k, q, np.zeros(3), 2e-6)
        posterior = host.estimator.x.copy()
        sched = {n: v.copy() for n, v in tables.filter_at(q[1], q[2]).items()}   # at the point the step set
        host.finish()
        want = sched["ad"] @ posterior + sched["bd"][:, 0] * float(out.tau[0])
        assert np.allclose(host.estimator.x, want, rtol=1e-9, atol=1e-15)
        assert out.tip_estimate == pytest.approx(float(sched["tip"] @ want))
