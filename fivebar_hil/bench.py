"""Benchmarks, quoted as ratios against a baseline measured in the same run.

``python -m fivebar_hil.bench`` prints (and ``--json`` emits) each figure:

* ``compute``: the loop's per-cycle compute (estimator + damping + rigid
  controller + checks, :meth:`ControllerHost.update`) against filterpy's bare
  ``predict`` + ``update`` on the same joint-1 + modal model; ratio = ours / filterpy;
* ``model``: simulating 10 s of the full flexible 5-bar model (3 modes) with the
  plant's fixed-step integrator, as CPU seconds and the real-time factor;
* ``pacer``: the pacer alone (absolute schedule, sleep then spin, SCHED_FIFO/affinity/GC
  freeze when permitted) against a plain ``time.sleep(P)`` loop, p99 period error;
* ``sync``: the real-time loop's p99 SYNC-period error (|t_sync[k] - t_sync[k-1] - P|,
  the loop with the embedded plant, as ``fivebar-hil timing`` runs it) against a plain
  ``time.sleep(P)`` loop at the same rate in the same run; ratio = loop / plain.
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _best_of(fn, n: int, repeats: int = 5) -> float:
    """Best mean time per call (s) over ``repeats`` runs of ``n`` calls."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        fn(n)
        best = min(best, (time.process_time() - t0) / n)
    return best


def compute_ratio(n: int = 3000) -> dict:
    from filterpy.kalman import KalmanFilter

    from controllers.trajectory import named_trajectory

    from .config import load_config
    from .control import build_host
    from .design import design_loop

    cfg = load_config()
    design = design_loop(cfg)
    traj = named_trajectory("pick-and-place", cfg)
    mgr = build_host(cfg, design, traj)
    mgr.prepare(n + 2)
    q0 = np.array([j.initial_position for j in cfg.joints])
    qd = np.zeros(3)
    rng = np.random.default_rng(0)
    strains = 1e-6 * rng.standard_normal(n)

    def ours(m: int) -> None:
        for k in range(m):
            mgr.update(k, q0, qd, strains[k])

    est = design.estimator
    kf = KalmanFilter(dim_x=est.c.shape[1], dim_z=2, dim_u=1)
    kf.F, kf.B, kf.H = est.ad.at(q0[1], q0[2]), est.bd.at(q0[1], q0[2]), est.c
    kf.Q, kf.R = est.qd.at(q0[1], q0[2]), est.r
    z = np.array([[0.0], [0.0]])
    u = np.array([[0.1]])

    def bare(m: int) -> None:
        for _ in range(m):
            kf.predict(u=u)
            kf.update(z)

    t_ours = _best_of(ours, n)
    t_bare = _best_of(bare, n)
    return {"compute_us": t_ours * 1e6, "filterpy_predict_update_us": t_bare * 1e6, "ratio": t_ours / t_bare}


def model_speed(seconds: float = 10.0) -> dict:
    from .config import load_config
    from .plant.physics import make_mechanics

    cfg = load_config()
    m = make_mechanics(cfg)
    period = cfg.bus.period
    steps = int(round(seconds / period))
    tau = np.array([0.5, 1.6, -0.26])
    t0 = time.process_time()
    for _ in range(steps):
        m.step(tau, period)
    cpu = time.process_time() - t0
    return {"simulated_s": seconds, "cpu_s": cpu, "realtime_factor": seconds / cpu, "modes": cfg.beam.n_modes}


def _plain_sleep_errors(period: float, n: int) -> np.ndarray:
    """|period error| (us) of a plain ``time.sleep(period)`` loop: what one writes without an absolute schedule."""
    stamps = np.empty(n)
    for k in range(n):
        time.sleep(period)
        stamps[k] = time.monotonic()
    return np.abs(np.diff(stamps) - period) * 1e6


def sync_period_ratio(rate: float = 500.0, seconds: float = 5.0) -> dict:
    import tempfile

    from .session import Session, SessionOptions

    period = 1.0 / rate
    plain = _plain_sleep_errors(period, int(seconds * rate))
    with tempfile.TemporaryDirectory() as d:
        s = Session(SessionOptions(trajectory="hold", duration=seconds, realtime=True, rate=rate, log_dir=d))
        s.execute()
        late = s.log.column("sync_lateness_us")
    loop = np.abs(np.diff(late[np.isfinite(late)]))
    p_loop, p_plain = float(np.percentile(loop, 99)), float(np.percentile(plain, 99))
    return {"rate_hz": rate, "loop_p99_us": p_loop, "plain_sleep_p99_us": p_plain, "ratio": p_loop / p_plain}


def pacer_ratio(rate: float = 500.0, seconds: float = 4.0) -> dict:
    """The pacer alone (absolute schedule, sleep then spin, the loop's real-time settings) against plain sleep."""
    from .realtime import Pacer, enter_realtime, leave_realtime

    period = 1.0 / rate
    n = int(seconds * rate)
    plain = _plain_sleep_errors(period, n)
    stamps = np.empty(n)
    rc = enter_realtime()
    try:
        pacer = Pacer(period)
        for k in range(n):
            pacer.wait(k)
            stamps[k] = time.monotonic()
    finally:
        leave_realtime(rc)
    paced = np.abs(np.diff(stamps) - period) * 1e6
    p_paced, p_plain = float(np.percentile(paced, 99)), float(np.percentile(plain, 99))
    return {"rate_hz": rate, "pacer_p99_us": p_paced, "plain_sleep_p99_us": p_plain, "ratio": p_paced / p_plain,
            "policy": rc.policy}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fivebar_hil.bench", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true")
    a = p.parse_args(argv)
    res = {"compute": compute_ratio(), "model": model_speed(), "pacer": pacer_ratio(),
           "sync": sync_period_ratio(), "sync_200hz": sync_period_ratio(rate=200.0)}
    if a.json:
        print(json.dumps(res))
    else:
        c, m = res["compute"], res["model"]
        print(f"per-cycle compute {c['compute_us']:.1f} us vs filterpy predict+update "
              f"{c['filterpy_predict_update_us']:.1f} us: ratio {c['ratio']:.2f}")
        print(f"full model, {m['modes']} modes: {m['simulated_s']:.0f} s simulated in {m['cpu_s']:.3f} s CPU "
              f"({m['realtime_factor']:.0f}x real time)")
        pc = res["pacer"]
        print(f"period error p99 at {pc['rate_hz']:g} Hz: pacer alone ({pc['policy']}) {pc['pacer_p99_us']:.1f} us vs "
              f"plain time.sleep {pc['plain_sleep_p99_us']:.1f} us: ratio {pc['ratio']:.2f}")
        for key in ("sync", "sync_200hz"):
            y = res[key]
            print(f"SYNC period error p99 at {y['rate_hz']:g} Hz: loop with the embedded plant "
                  f"{y['loop_p99_us']:.1f} us "
                  f"vs plain time.sleep {y['plain_sleep_p99_us']:.1f} us: ratio {y['ratio']:.2f}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
