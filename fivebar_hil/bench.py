"""Benchmarks, quoted as ratios against a baseline measured in the same run.

``python -m fivebar_hil.bench`` prints (and ``--json`` emits) each figure:

* ``compute``: the loop's per-cycle compute (estimator + damping + rigid
  controller + checks, :meth:`ControllerHost.update` and :meth:`ControllerHost.finish`)
  along the default move against filterpy's bare ``predict`` + ``update`` on the same
  joint-1 + modal model; ratio = ours / filterpy; ``feedback_to_command_us`` is the
  part between a cycle's feedback and its command (``update`` alone: ``finish`` runs
  after the RPDOs);
* ``model``: simulating 10 s of the full flexible 5-bar model (3 modes) with the
  plant's fixed-step integrator, as CPU seconds and the real-time factor;
* ``pacer``: the pacer alone (absolute schedule, sleep then spin, SCHED_FIFO/affinity/GC
  freeze when permitted) against a plain ``time.sleep(P)`` loop, p99 period error;
* ``sync``: the real-time loop's p99 SYNC-period error (|t_sync[k] - t_sync[k-1] - P|,
  the loop with the embedded plant, as ``fivebar-hil timing`` runs it) against a plain
  ``time.sleep(P)`` loop at the same rate in the same run; ratio = loop / plain;
* ``floor`` (``--floor``: only this): the harness's feedback latency (SYNC to the
  cycle's last TPDO) and command latency (SYNC to the last RPDO sent) at 1 kHz against
  the floor on the same bus in the same run: a bare single-thread master (SYNC on the
  same absolute schedule, ``bus.recv`` until the cycle's TPDOs are in, a 60 us spin for
  the compute, the RPDO) and a bare responder answering each SYNC with the layout's
  TPDOs; ratios harness / floor at p50 and p99, for the embedded plant as real-time runs
  have it (its own process on a local bus, the responder then in its own process too), for
  the embedded plant in the loop's process (``--plant-in-process``: in-process virtual
  bus, the responder a thread) and for ``fivebar-hil plant`` started on its own
  (udp_multicast inside a private, loopback-only network namespace, ``unshare -n``:
  skipped where that is not permitted).  Each side's ``--seconds`` is run in ``--rounds``
  blocks, the floor's and the harness's alternating (floor first in the even rounds,
  harness first in the odd ones), so that both sides see the same stretch of the machine's
  load; the percentiles are over the pooled cycles, and ``rounds`` lists each pair of blocks'
  own command-latency ratios (the spread a single block would have shown).
* ``compare`` (``--compare A,B``: only this): the per-cycle compute of two controllers, alternating in the
  same run, on the feedback of a real bus-less run and on the compute benchmark's synthetic feedback;
* ``live`` (``--live``: only this, with ``--files`` that too): ``fivebar-hil timing --rate RATE`` with ``--live 0``
  and a Foxglove WebSocket client subscribed to every channel (a process of its own) against the same without
  ``--live``, ``--rounds`` blocks of ``--seconds / --rounds`` each side, alternating; the command latency's p99
  (and p50) pooled over the blocks, ratio with / without, and each round's own ratio;
* ``files`` (``--files``: only this): the wall time of a lockstep ``fivebar-hil run`` (the default move, its
  plots) with its extra files (``bus.dbc``, ``cycles.mf4``, ``run.mcap``) against ``--no-extra-files``,
  ``--rounds`` runs each (3 in the full set), alternating; the ratio of the medians;
* ``memory`` (``--memory SECONDS``: only this): a real-time ``fivebar-hil run
  --realtime --trajectory hold --duration SECONDS`` as its own process, its resident memory (VmRSS of the
  run and of its plant process, MiB) sampled every second; the growth after the first
  minute (or after the first sixth of a shorter run) is what a long run adds.
"""
from __future__ import annotations

import argparse
import json
import math
import os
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


def compute_ratio(n: int = 3000, controller: str | None = None) -> dict:
    from filterpy.kalman import KalmanFilter

    from controllers.trajectory import named_trajectory
    from fivebar_hil.config import load_config
    from fivebar_hil.control.design import design_loop
    from fivebar_hil.control.host import build_host

    cfg = load_config()
    design = design_loop(cfg)
    traj = named_trajectory("pick-and-place", cfg)
    mgr = build_host(cfg, design, traj, controller)
    mgr.prepare(n + 2)
    q0 = np.array([j.initial_position for j in cfg.joints])
    qd = np.zeros(3)
    rng = np.random.default_rng(0)
    strains = 1e-6 * rng.standard_normal(n)

    refs = [np.asarray(mgr.reference(k).q, dtype=float) for k in range(n)]   # along the move: the
    qs = [r + 1e-4 for r in refs]                                           # feed-forward changes

    def ours(m: int) -> float:
        """``m`` whole cycles; returns the time spent in ``update`` (between feedback and command, s)."""
        mgr.prepare(n + 2)
        spent = 0.0
        clock = time.perf_counter
        for k in range(m):
            t0 = clock()
            mgr.update(k, qs[k], qd, strains[k])
            spent += clock() - t0
            mgr.finish()
            mgr.refill(k)
        return spent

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
    t_path = min(ours(n) for _ in range(5)) / n
    return {"compute_us": t_ours * 1e6, "feedback_to_command_us": t_path * 1e6,
            "filterpy_predict_update_us": t_bare * 1e6, "ratio": t_ours / t_bare}


def compute_replay(controllers: tuple[str, str] = ("default", "lqi"), rounds: int = 4, seed: int = 7) -> dict:
    """Per-cycle compute (us: :meth:`ControllerHost.update` + ``finish`` + ``refill``) of two controllers fed the
    feedback of a real closed-loop run (the bus-less default move of the nominal plant under the first
    controller, seed ``seed``), cycle by cycle.  The two are timed alternately, ``rounds`` times each (ABAB..,
    best of 3 per round); ``ratio`` = the first's median over the second's.  Unlike :func:`compute_ratio`
    (constant joint rates and strain noise, where an on-line stiffness estimate never settles), the
    controllers see what they see in a run."""
    from controllers.trajectory import named_trajectory
    from fivebar_hil.config import load_config
    from fivebar_hil.control.design import design_loop
    from fivebar_hil.control.host import build_host
    from fivebar_hil.runners.sim import simulate

    cfg = load_config()
    design = design_loop(cfg)
    traj = named_trajectory("pick-and-place", cfg)
    rec = simulate(cfg, seed=seed, controller=controllers[0])
    q = np.stack([rec.column(f"q{j}") for j in (1, 2, 3)], axis=1)
    qd = np.stack([rec.column(f"qd{j}") for j in (1, 2, 3)], axis=1)
    strain = rec.column("strain")
    n = len(strain)
    hosts = {name: build_host(cfg, design, traj, name) for name in controllers}

    def one(name: str) -> float:
        h = hosts[name]
        h.prepare(n + 2)
        clock = time.perf_counter
        t0 = clock()
        for k in range(n):
            h.update(k, q[k], qd[k], float(strain[k]))
            h.finish()
            h.refill(k)
        return (clock() - t0) / n

    times: dict[str, list[float]] = {name: [] for name in controllers}
    for r in range(rounds):
        for name in (controllers if r % 2 == 0 else controllers[::-1]):
            times[name].append(min(one(name) for _ in range(3)) * 1e6)
    med = {name: float(np.median(v)) for name, v in times.items()}
    return {"cycles": n, "us": {k: [round(x, 2) for x in v] for k, v in times.items()}, "median_us": med,
            "ratio": med[controllers[0]] / med[controllers[1]]}


def compare(names: tuple[str, str], rounds: int) -> dict:
    """``--compare A,B``: per-cycle compute of two controllers, alternating, on a real run's feedback
    (:func:`compute_replay`) and on :func:`compute_ratio`'s synthetic feedback."""
    synthetic: dict[str, list[float]] = {n: [] for n in names}
    for r in range(rounds):
        for n in (names if r % 2 == 0 else names[::-1]):
            synthetic[n].append(compute_ratio(controller=n)["compute_us"])
    med = {n: float(np.median(v)) for n, v in synthetic.items()}
    return {"controllers": list(names), "replay": compute_replay(names, rounds=rounds),
            "synthetic": {"us": synthetic, "median_us": med, "ratio": med[names[0]] / med[names[1]]}}


def format_compare(res: dict) -> str:
    a, b = res["controllers"]
    rp, sy = res["replay"], res["synthetic"]
    return (f"per-cycle compute on a real run's feedback: {a} {rp['median_us'][a]:.1f} us, {b} "
            f"{rp['median_us'][b]:.1f} us, ratio {rp['ratio']:.2f} ({len(rp['us'][a])} alternating rounds)\n"
            f"on the compute benchmark's synthetic feedback: {a} {sy['median_us'][a]:.1f} us, {b} "
            f"{sy['median_us'][b]:.1f} us, ratio {sy['ratio']:.2f}")


def model_speed(seconds: float = 10.0) -> dict:
    from fivebar_hil.config import load_config
    from fivebar_hil.plant.physics import make_mechanics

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

    from fivebar_hil.runners.session import Session, SessionOptions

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
    from fivebar_hil.machine.realtime import Pacer, enter_realtime, leave_realtime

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


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m fivebar_hil.bench", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true")
    p.add_argument("--floor", action="store_true", help="only the floor benchmark (harness vs bare master/responder)")
    p.add_argument("--rate", type=float, default=1000.0,
                   help="rate of the floor and live benchmarks (Hz, default 1000)")
    p.add_argument("--seconds", type=float, default=3.0,
                   help="length of each side of a floor or live measurement, all its rounds together (s, default 3)")
    p.add_argument("--rounds", type=int, default=FLOOR_ROUNDS,
                   help=f"blocks (runs) each side of a measurement is run in, alternating (default {FLOOR_ROUNDS})")
    p.add_argument("--compare", default=None, metavar="A,B",
                   help="only the per-cycle compute of controllers A and B (e.g. default,lqi), alternating, on a real "
                        "run's feedback and on the compute benchmark's synthetic feedback")
    p.add_argument("--memory", type=float, default=None, metavar="SECONDS",
                   help="only the memory benchmark: RSS of a real-time run of this length (s)")
    p.add_argument("--live", action="store_true",
                   help="only the live view's benchmark: timing --rate RATE with and without --live, alternating")
    p.add_argument("--files", action="store_true",
                   help="only the extra files' benchmark: a lockstep run with and without them, alternating")
    p.add_argument("--in-namespace", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--live-client", metavar="URL", default=None, help=argparse.SUPPRESS)
    return p


def _live_and_files(a: argparse.Namespace) -> int:
    """``--live`` and/or ``--files``: those benchmarks only."""
    res = {}
    if a.live:
        res["live"] = live_ratio(a.rate, a.seconds, a.rounds)
    if a.files:
        res["files"] = files_ratio(a.rounds)
    if a.json:
        print(json.dumps(res))
    else:
        if "live" in res:
            print(format_live(res["live"]))
        if "files" in res:
            print(format_files(res["files"]))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = _parser()
    a = p.parse_args(argv)
    if a.live_client is not None:
        live_client(a.live_client)
        return 0
    problem = floor_arguments_problem(a.rate, a.seconds, a.rounds)
    if problem:
        p.error(problem)
    if a.memory is not None:
        if not (math.isfinite(a.memory) and a.memory >= 2):
            p.error(f"--memory {a.memory:g}: must be at least 2 s")
        res = memory_growth(a.memory)
        print(json.dumps(res) if a.json else format_memory(res))
        return 0 if res["exit_status"] == 0 else 1
    if a.compare is not None:
        names = tuple(x.strip() for x in a.compare.split(","))
        if len(names) != 2 or not all(names):
            p.error(f"--compare {a.compare!r}: expected two controller names, A,B")
        cmp_ = compare((names[0], names[1]), a.rounds)
        print(json.dumps(cmp_) if a.json else format_compare(cmp_))
        return 0
    if a.live or a.files:
        return _live_and_files(a)
    if a.in_namespace:          # the cross-process half, already inside the private namespace
        print(json.dumps(floor_process(a.rate, a.seconds, a.rounds)))
        return 0
    if a.floor:
        res = {"floor_embedded": floor_embedded(a.rate, a.seconds, a.rounds),
               "floor_in_process": floor_in_process(a.rate, a.seconds, a.rounds),
               "floor_process": floor_process_in_namespace(a.rate, a.seconds, a.rounds)}
        if a.json:
            print(json.dumps(res))
        else:
            _print_floors(res)
        return 0
    res = {"compute": compute_ratio(), "model": model_speed(), "pacer": pacer_ratio(),
           "sync": sync_period_ratio(), "sync_200hz": sync_period_ratio(rate=200.0),
           "floor_embedded": floor_embedded(a.rate, a.seconds, a.rounds),
           "floor_in_process": floor_in_process(a.rate, a.seconds, a.rounds),
           "floor_process": floor_process_in_namespace(a.rate, a.seconds, a.rounds),
           "live": live_ratio(a.rate, a.seconds, a.rounds), "files": files_ratio()}
    print(json.dumps(res) if a.json else _full_text(res))
    return 0


def _full_text(res: dict) -> str:
    c, m = res["compute"], res["model"]
    lines = [f"per-cycle compute {c['compute_us']:.1f} us ({c['feedback_to_command_us']:.1f} us of it between "
             f"feedback and command) vs filterpy predict+update {c['filterpy_predict_update_us']:.1f} us: "
             f"ratio {c['ratio']:.2f}",
             f"full model, {m['modes']} modes: {m['simulated_s']:.0f} s simulated in {m['cpu_s']:.3f} s CPU "
             f"({m['realtime_factor']:.0f}x real time)"]
    pc = res["pacer"]
    lines.append(f"period error p99 at {pc['rate_hz']:g} Hz: pacer alone ({pc['policy']}) {pc['pacer_p99_us']:.1f} us "
                 f"vs plain time.sleep {pc['plain_sleep_p99_us']:.1f} us: ratio {pc['ratio']:.2f}")
    for key in ("sync", "sync_200hz"):
        y = res[key]
        lines.append(f"SYNC period error p99 at {y['rate_hz']:g} Hz: loop with the embedded plant "
                     f"{y['loop_p99_us']:.1f} us vs plain time.sleep {y['plain_sleep_p99_us']:.1f} us: "
                     f"ratio {y['ratio']:.2f}")
    lines += [format_floor("embedded plant (its own process)", res["floor_embedded"]),
              format_floor("embedded plant in-process", res["floor_in_process"]),
              format_floor("plant process (fivebar-hil plant)", res["floor_process"]),
              format_live(res["live"]), format_files(res["files"])]
    return "\n".join(lines)


def _print_floors(res: dict) -> None:
    print(format_floor("embedded plant (its own process)", res["floor_embedded"]))
    print(format_floor("embedded plant in-process", res["floor_in_process"]))
    print(format_floor("plant process (fivebar-hil plant)", res["floor_process"]))




# ------------------------------------------------------------------ the floor: a bare master and a bare responder
#: multicast group of the cross-process measurements (only ever inside a private, loopback-only namespace)
_NS_GROUP = "239.74.163.9"


def _floor_frames(cfg) -> tuple[list, list]:
    """The TPDOs one SYNC brings in ``cfg``'s layout (every-SYNC ones), as can.Message, and the torque RPDO."""
    import can

    from drivers.cycle import cycle_frames
    from fivebar_hil.devices import master_setup

    frames = cycle_frames(master_setup(cfg))
    tpdos = [can.Message(arbitration_id=f.cob_id, is_extended_id=False, data=bytes(f.dlc))
             for f in frames if f.group == "tpdo"]
    rpdo = [can.Message(arbitration_id=f.cob_id, is_extended_id=False, data=bytes(f.dlc))
            for f in frames if f.group == "rpdo"]
    return tpdos, rpdo


def floor_responder(bus, tpdos, stop) -> None:
    """Answer every SYNC (0x080) on ``bus`` with ``tpdos``, in this thread, until ``stop()``."""
    while not stop():
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id == 0x080 and not msg.is_extended_id:
            for m in tpdos:
                bus.send(m)


#: untimed round trips of the floor master before its schedule starts (the first frames on a bus are slow)
FLOOR_WARMUP = 20


def _round_trip(bus, sync, want: set[int], rpdo, window: float, compute_s: float) -> tuple[float, float, float, bool]:
    """One floor cycle: send SYNC, ``bus.recv`` until every id in ``want`` is in or ``window`` (s) after the
    SYNC has passed, spin ``compute_s``, send the RPDO(s). Returns the times (monotonic s) of the SYNC, the
    last wanted TPDO (nan: none came) and the command, and whether every wanted TPDO came."""
    bus.send(sync)
    t_sync = time.monotonic()
    end = t_sync + window
    got: set[int] = set()
    t_last = math.nan
    while len(got) < len(want):
        left = end - time.monotonic()
        if left <= 0:
            break
        m = bus.recv(left)
        if m is not None and m.arbitration_id in want:
            got.add(m.arbitration_id)
            t_last = time.monotonic()
    t_end = time.monotonic() + compute_s
    while time.monotonic() < t_end:
        pass
    for m in rpdo:
        bus.send(m)
    return t_sync, t_last, time.monotonic(), len(got) == len(want)


def floor_master(bus, tpdos, rpdo, rate: float, seconds: float, compute_s: float = 60e-6) -> dict:
    """One thread: SYNC on an absolute schedule, wait for the cycle's TPDOs with ``bus.recv``, spin
    ``compute_s``, send the RPDO(s); feedback and command latency (us) per cycle.

    :data:`FLOOR_WARMUP` round trips come first, untimed and unpaced: the first frames on a bus
    between processes can take tens of ms (the bus's connections, the pages mlockall faults in),
    and on an absolute schedule the cycles after such a stall would run back to back and count as
    misses; the harness has its devices' start-up before its first cycle."""
    import can

    from fivebar_hil.machine.realtime import Pacer, enter_realtime, leave_realtime

    period = 1.0 / rate
    n = int(seconds * rate)
    want = {m.arbitration_id for m in tpdos}
    sync = can.Message(arbitration_id=0x080, is_extended_id=False, data=b"")
    fb = np.full(n, np.nan)
    cmd = np.full(n, np.nan)
    misses = 0
    rc = enter_realtime()
    try:
        for _ in range(FLOOR_WARMUP):
            _round_trip(bus, sync, want, rpdo, 0.5, 0.0)
        pacer = Pacer(period)
        for k in range(n):
            pacer.wait(k)
            t_sync, t_last, t_cmd, complete = _round_trip(bus, sync, want, rpdo, period, compute_s)
            if t_cmd > pacer.due(k + 1) or not complete:
                misses += 1
            fb[k] = (t_last - t_sync) * 1e6
            cmd[k] = (t_cmd - t_sync) * 1e6
    finally:
        leave_realtime(rc)
    return {"feedback_latency_us": fb, "command_latency_us": cmd, "misses": misses, "cycles": n}


def _pcts(x: np.ndarray) -> dict:
    x = x[np.isfinite(x)]
    return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99))} if x.size else {}


def _harness(rate: float, seconds: float, interface: str | None = None, channel: str | None = None,
             plant_process: bool | None = None) -> dict:
    import tempfile

    from fivebar_hil.runners.session import Session, SessionOptions

    with tempfile.TemporaryDirectory() as d:
        s = Session(SessionOptions(trajectory="hold", duration=seconds, realtime=True, rate=rate, log_dir=d,
                                   interface=interface, channel=channel, truth=False, max_missing_cycles=1000,
                                   plant_late_rpdo_limit=0 if interface is None else None, force=True,
                                   plant_process=plant_process))
        res = s.execute()
        cols = {m: s.log.column(m) for m in ("feedback_latency_us", "command_latency_us")}
    return {**cols, "misses": res.deadline_misses, "cycles": res.cycles, "stopped_by": res.stopped_by}


def _ratios(h: dict, f: dict) -> dict:
    out: dict = {"harness_misses": h["misses"], "harness_cycles": h["cycles"], "floor_misses": f["misses"],
                 "floor_cycles": f["cycles"]}
    if "stopped_by" in h:
        out["harness_stopped_by"] = h["stopped_by"]
    for m in ("feedback_latency_us", "command_latency_us"):
        hs, fs = _pcts(np.asarray(h[m], dtype=float)), _pcts(np.asarray(f[m], dtype=float))
        out[m] = {"harness": hs, "floor": fs,
                  "ratio": {p: hs[p] / fs[p] for p in ("p50", "p99") if p in hs and p in fs and fs[p] > 0}}
    return out


def _responder_process(interface: str, channel: str, seconds: float):
    """A bare responder (:func:`floor_responder`) in a process of its own on ``interface``/``channel``, once ready."""
    import subprocess
    import sys

    code = ("import can,sys,time; from fivebar_hil.bench import floor_responder, _floor_frames;"
            "from fivebar_hil.config import load_config; t,_=_floor_frames(load_config());"
            f"b=can.Bus(interface={interface!r}, channel={channel!r}); end=time.monotonic()+{seconds + 30};"
            "from fivebar_hil.machine.realtime import realtime_threads; realtime_threads();"
            "print('ready', flush=True); floor_responder(b, t, lambda: time.monotonic() > end)")
    from fivebar_hil.plant.process import plant_cpus

    cpus = plant_cpus()
    resp = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            preexec_fn=(lambda: os.sched_setaffinity(0, cpus)) if cpus else None)
    if resp.stdout is not None:
        resp.stdout.readline()
    return resp


def _floor_across_processes(interface: str, channel: str, rate: float, seconds: float) -> dict:
    """The floor with the bare responder in a process of its own and the bare master here, on one bus."""
    import can

    from fivebar_hil.config import load_config

    tpdos, rpdo = _floor_frames(load_config())
    resp = _responder_process(interface, channel, seconds)
    try:
        mbus = can.Bus(interface=interface, channel=channel)
        try:
            return floor_master(mbus, tpdos, rpdo, rate, seconds)
        finally:
            mbus.shutdown()
    finally:
        resp.kill()
        resp.wait()


#: blocks each side of a floor measurement is run in by default (alternating floor and harness)
FLOOR_ROUNDS = 4
#: shortest block of a floor measurement (s): a block's p99 needs a few hundred cycles
FLOOR_MIN_BLOCK_S = 0.25


def floor_arguments_problem(rate: float, seconds: float, rounds: int) -> str | None:
    """What is wrong with a floor measurement's ``rate`` (Hz), ``seconds`` (each side) and ``rounds``, or None."""
    if not (math.isfinite(rate) and 1.0 <= rate <= 10000.0):
        return f"--rate {rate:g}: must be between 1 and 10000 Hz"
    if not (math.isfinite(seconds) and seconds > 0):
        return f"--seconds {seconds:g}: must be a number of seconds > 0"
    if rounds < 1:
        return f"--rounds {rounds}: must be at least 1"
    if seconds / rounds < FLOOR_MIN_BLOCK_S:
        return (f"--seconds {seconds:g} in --rounds {rounds}: blocks of {seconds / rounds:g} s, "
                f"at least {FLOOR_MIN_BLOCK_S:g} s each needed")
    return None


def _pooled(blocks: list[dict]) -> dict:
    """Blocks of one side (``floor_master`` or ``_harness`` results) as one: latencies joined, misses summed."""
    out: dict = {m: np.concatenate([np.asarray(b[m], dtype=float) for b in blocks])
                 for m in ("feedback_latency_us", "command_latency_us")}
    out["misses"] = sum(b["misses"] for b in blocks)
    out["cycles"] = sum(b["cycles"] for b in blocks)
    stopped = [b["stopped_by"] for b in blocks if b.get("stopped_by", "completed") != "completed"]
    if any("stopped_by" in b for b in blocks):
        out["stopped_by"] = stopped[0] if stopped else "completed"
    return out


def _progress(text: str) -> None:
    """One progress line of a long measurement on stderr (:data:`PROGRESS` first: the namespace run passes it on)."""
    import sys

    print(f"{PROGRESS}{text}", file=sys.stderr, flush=True)


#: prefix of the progress lines on stderr
PROGRESS = "bench: "


def interleaved(floor, harness, rounds: int, name: str = "floor") -> dict:
    """``floor()`` and ``harness()`` (each one block's result) ``rounds`` times each, alternating, pooled.

    The floor goes first in the even rounds and the harness in the odd ones, so a drift of the
    machine's load over the measurement weighs on both sides alike.  Returns :func:`_ratios` of the
    pooled blocks plus ``rounds``: each pair's own command-latency ratios (p50, p99) and misses."""
    fs: list[dict] = []
    hs: list[dict] = []
    for r in range(rounds):
        _progress(f"{name}: round {r + 1} of {rounds}")
        if r % 2 == 0:
            fs.append(floor())
            hs.append(harness())
        else:
            hs.append(harness())
            fs.append(floor())
    per = []
    for h, f in zip(hs, fs, strict=False):
        q = _ratios(h, f)
        per.append({"command_latency_ratio": q["command_latency_us"]["ratio"],
                    "feedback_latency_ratio": q["feedback_latency_us"]["ratio"],
                    "harness_misses": h["misses"], "floor_misses": f["misses"]})
    return {**_ratios(_pooled(hs), _pooled(fs)), "rounds": per}


def floor_embedded(rate: float = 1000.0, seconds: float = 3.0, rounds: int = 1) -> dict:
    """Harness (embedded plant, real time: its own process on a local bus) vs the floor (the bare responder in
    its own process) on the same local bus; ``seconds`` each side, in ``rounds`` alternating blocks."""
    import tempfile

    block = seconds / rounds

    def floor() -> dict:
        with tempfile.TemporaryDirectory(prefix="fivebar-floor-") as d:
            return _floor_across_processes("local", d, rate, block)

    res = interleaved(floor, lambda: _harness(rate, block), rounds, "embedded plant")
    return {"rate_hz": rate, "bus": "local (embedded plant process)", **res}


def floor_in_process(rate: float = 1000.0, seconds: float = 3.0, rounds: int = 1) -> dict:
    """Harness (embedded plant in the loop's process, ``--plant-in-process``) vs the floor, both on python-can's
    in-process virtual bus; ``seconds`` each side, in ``rounds`` alternating blocks."""
    import threading
    import uuid

    import can

    from fivebar_hil.config import load_config

    tpdos, rpdo = _floor_frames(load_config())
    block = seconds / rounds

    def floor() -> dict:
        ch = f"floor-{uuid.uuid4().hex[:8]}"
        mbus, rbus = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
        done = threading.Event()
        t = threading.Thread(target=floor_responder, args=(rbus, tpdos, done.is_set), daemon=True)
        t.start()
        try:
            return floor_master(mbus, tpdos, rpdo, rate, block)
        finally:
            done.set()
            t.join(2)
            mbus.shutdown()
            rbus.shutdown()

    res = interleaved(floor, lambda: _harness(rate, block, plant_process=False), rounds, "embedded in-process")
    return {"rate_hz": rate, "bus": "virtual (embedded plant in-process)", **res}


def _plant_harness(rate: float, seconds: float) -> dict:
    """One harness block against ``fivebar-hil plant`` started for it (udp_multicast on :data:`_NS_GROUP`)."""
    from fivebar_hil.config import load_config
    from fivebar_hil.plant.process import PlantProcess

    plant = PlantProcess(load_config(), late_rpdo_limit=0, interface="udp_multicast", channel=_NS_GROUP)
    plant.start()                        # pinned where the bare responder runs (plant_cpus)
    try:
        return _harness(rate, seconds, "udp_multicast", _NS_GROUP)
    finally:
        plant.stop()


def floor_process(rate: float = 1000.0, seconds: float = 3.0, rounds: int = 1) -> dict:
    """Harness against ``fivebar-hil plant`` in its own process vs the floor with the bare responder in its own
    process, both over udp_multicast; ``seconds`` each side, in ``rounds`` alternating blocks.  Call only
    inside a private loopback-only network namespace."""
    block = seconds / rounds
    res = interleaved(lambda: _floor_across_processes("udp_multicast", _NS_GROUP, rate, block),
                      lambda: _plant_harness(rate, block), rounds, "plant process")
    return {"rate_hz": rate, "bus": "udp_multicast (plant process, private namespace)", **res}


def floor_process_in_namespace(rate: float = 1000.0, seconds: float = 3.0, rounds: int = 1) -> dict:
    """:func:`floor_process` in a private loopback-only network namespace (``unshare -n``): no frame leaves it."""
    import shutil
    import subprocess
    import sys
    import threading

    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return {"skipped": "needs unshare and ip"}
    inner = (f"ip link set lo up && ip route add 224.0.0.0/4 dev lo && exec {sys.executable} -m fivebar_hil.bench "
             f"--in-namespace --rate {rate:g} --seconds {seconds:g} --rounds {rounds}")
    proc = subprocess.Popen(["unshare", "-n", "sh", "-c", inner], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stderr is not None and proc.stdout is not None
    limit = 600.0 + 30.0 * rounds + 4.0 * seconds
    watchdog = threading.Timer(limit, proc.kill)        # a run that hangs ends, and says so
    watchdog.start()
    errors = []
    try:
        for line in proc.stderr:            # progress passed on as it comes; the rest kept for the reason
            if line.startswith(PROGRESS):
                print(line, end="", file=sys.stderr, flush=True)
            else:
                errors.append(line.rstrip())
        out = proc.stdout.read()
        status = proc.wait()
    finally:
        watchdog.cancel()
    if status != 0:
        last = [e for e in errors if e.strip()][-1:]
        if status == -9:                    # the watchdog's kill
            why = f"no result within {limit:g} s"
        else:
            why = last[0] if last else f"exit status {status}"
        return {"skipped": f"namespace run failed: {why}"}
    return json.loads(out.strip().splitlines()[-1])


def format_floor(name: str, r: dict) -> str:
    if "skipped" in r:
        return f"{name}: skipped ({r['skipped']})"
    lines = [f"{name} at {r['rate_hz']:g} Hz on {r['bus']}: deadline misses harness {r['harness_misses']} of "
             f"{r['harness_cycles']}, floor {r['floor_misses']} of {r['floor_cycles']}"
             + (f" (harness run: {r['harness_stopped_by']})" if r.get("harness_stopped_by", "completed") != "completed"
                else "")]
    for m, label in (("feedback_latency_us", "feedback latency"), ("command_latency_us", "command latency")):
        d = r[m]
        h, f, q = d["harness"], d["floor"], d["ratio"]
        if not q:
            lines.append(f"  {label}: no samples")
            continue
        lines.append(f"  {label}: harness p50 {h['p50']:.0f} / p99 {h['p99']:.0f} us, floor p50 {f['p50']:.0f} / "
                     f"p99 {f['p99']:.0f} us: ratio p50 {q['p50']:.2f}, p99 {q['p99']:.2f}")
    per = [x["command_latency_ratio"].get("p99") for x in r.get("rounds", ())]
    if len(per) > 1:
        lines.append("  command latency ratio p99 of each round: "
                     + ", ".join("-" if v is None else f"{v:.2f}" for v in per))
    return "\n".join(lines)


# ---------------------------------------------------------------------- memory of a long real-time run
def rss_mib(pid: int) -> float | None:
    """Resident memory (RSS) of process ``pid`` in MiB, None once it is gone."""
    import psutil

    try:
        return psutil.Process(pid).memory_info().rss / 2**20
    except psutil.Error:
        return None


def _children(pid: int) -> list[int]:
    """The processes whose parent is ``pid``."""
    import psutil

    try:
        return [c.pid for c in psutil.Process(pid).children()]
    except psutil.Error:
        return []


def memory_growth(seconds: float, sample_s: float = 1.0) -> dict:
    """RSS (MiB) of ``fivebar-hil run --realtime --trajectory hold --duration seconds`` and of its plant process,
    every ``sample_s``; the growth from one minute after the loop's start (a sixth of a shorter run) to its end."""
    import subprocess
    import sys
    import tempfile
    import threading

    with tempfile.TemporaryDirectory(prefix="fivebar-memory-") as tmp:
        cmd = [sys.executable, "-m", "fivebar_hil.cli", "run", "--realtime", "--duration", f"{seconds:g}", "--json",
               "--trajectory", "hold", "--log-dir", os.path.join(tmp, "run"),
               # memory is measured here, not timing: a late cycle on a busy machine must not end the run
               "--max-missing-cycles", "1000", "--plant-late-rpdo-limit", "0"]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        loop_started: list[float] = []

        def read_stderr() -> None:          # the loop's start, from the run's "loop started" line
            assert proc.stderr is not None
            for line in proc.stderr:
                if line.startswith("loop started") and not loop_started:
                    loop_started.append(time.monotonic() - t0)
        reader = threading.Thread(target=read_stderr, daemon=True)
        reader.start()
        t, loop_rss, plant_rss = [], [], []      # seconds since the start; MiB (None: no plant process yet)
        while proc.poll() is None:
            rss = rss_mib(proc.pid)
            kids = [r for r in map(rss_mib, _children(proc.pid)) if r is not None]
            if rss is not None:
                t.append(time.monotonic() - t0)
                loop_rss.append(rss)
                plant_rss.append(max(kids) if kids else None)
            time.sleep(sample_s)
        out = proc.stdout.read() if proc.stdout else ""
        rc = proc.wait()
        reader.join(timeout=5)
    try:
        summary = json.loads(out)
    except ValueError:
        summary = {}
    # from the loop's start (else the process's) up to the loop's end: the run's report and plots come after it
    start = loop_started[0] if loop_started else 0.0
    settle, end = start + min(60.0, seconds / 6.0), start + seconds

    def growth(values: list) -> dict:
        inside = [v for ti, v in zip(t, values, strict=False) if v is not None and settle <= ti <= end]
        if not inside:
            return {"settled": None, "end": None, "peak": None, "growth": None}
        return {"settled": inside[0], "end": inside[-1], "peak": max(inside), "growth": inside[-1] - inside[0]}
    return {"seconds": seconds, "exit_status": rc, "samples": len(t), "loop_started_s": round(start, 1),
            "settled_at_s": round(settle, 1), "loop_rss_mib": growth(loop_rss), "plant_rss_mib": growth(plant_rss),
            "series": [[round(ti, 1), a, b] for ti, a, b in zip(t, loop_rss, plant_rss, strict=False)],
            "cycles": summary.get("cycles"), "stopped_by": summary.get("stopped_by"),
            "deadline_misses": summary.get("deadline_misses")}


def format_memory(r: dict) -> str:
    lo, pl = r["loop_rss_mib"], r["plant_rss_mib"]

    def f(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"
    return (f"real-time run of {r['seconds']:g} s ({r['cycles']} cycles, {r['stopped_by']}, exit {r['exit_status']}): "
            f"loop RSS {f(lo['settled'])} MiB at {r['settled_at_s']:g} s -> {f(lo['end'])} MiB at the loop's end "
            f"(growth {f(lo['growth'])} MiB, peak {f(lo['peak'])}); plant process {f(pl['settled'])} -> "
            f"{f(pl['end'])} MiB (growth {f(pl['growth'])} MiB)")



# ---------------------------------------------------------------------- the live view and the extra files
def _cli(*args: str) -> list[str]:
    import sys

    return [sys.executable, "-m", "fivebar_hil.cli", *args]


def _env() -> dict:
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def live_client(url: str) -> None:
    """A Foxglove WebSocket client (``foxglove.websocket.v1``) subscribed to every channel, counting what it gets
    until the server closes; prints ``subscribed`` once subscribed, then the count as JSON (``--live-client``)."""
    import asyncio
    import sys

    import websockets

    async def go() -> int:
        n = 0
        from websockets.typing import Subprotocol

        async with websockets.connect(url, subprotocols=[Subprotocol("foxglove.websocket.v1")]) as ws:
            await ws.recv()                                  # serverInfo
            adv = json.loads(await ws.recv())
            subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(adv["channels"])]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            print("subscribed", flush=True)
            try:
                async for m in ws:
                    n += isinstance(m, bytes)
            except websockets.ConnectionClosed:
                pass
        return n
    n = asyncio.run(go())
    sys.stdout.write(json.dumps({"messages": n}) + "\n")


def _timing_block(rate: float, seconds: float, live: bool) -> dict:
    """One ``fivebar-hil timing --rate RATE`` of ``seconds`` (``--live 0`` with a client subscribed to every
    channel, in a process of its own): its cycles' command and feedback latencies (us), misses, messages."""
    import subprocess
    import tempfile

    with tempfile.TemporaryDirectory(prefix="fivebar-bench-live-") as d:
        cmd = _cli("timing", "--rate", f"{rate:g}", "--duration", f"{seconds:g}", "--report", os.path.join(d, "t"),
                   "--json", "--no-extra-files", "--max-missing-cycles", "1000") + (["--live", "0"] if live else [])
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
        client = None
        assert proc.stderr is not None
        if live:
            for line in proc.stderr:
                if line.startswith("live: "):
                    url = line.split()[1]
                    client = subprocess.Popen(_cli_bench("--live-client", url), stdout=subprocess.PIPE, text=True,
                                              env=_env())
                    assert client.stdout is not None
                    client.stdout.readline()            # subscribed: before the loop's first cycle
                    break
        out, err = proc.communicate()
        messages = None
        if client is not None:
            cout, _ = client.communicate(timeout=60)
            messages = json.loads(cout.strip().splitlines()[-1])["messages"] if cout.strip() else 0
        from fivebar_hil.records.runlog import read_cycles

        try:
            from pathlib import Path

            cols = read_cycles(Path(d) / "t" / "cycles.csv")
        except Exception:  # noqa: BLE001 - the run failed: say why
            raise RuntimeError(f"timing run failed: {err[-500:]}") from None
        rep = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    return {"command_latency_us": cols["command_latency_us"], "feedback_latency_us": cols["feedback_latency_us"],
            "misses": int(np.nansum(cols["miss"])), "cycles": len(cols["cycle"]), "messages": messages,
            "live": rep.get("live")}


def _cli_bench(*args: str) -> list[str]:
    import sys

    return [sys.executable, "-m", "fivebar_hil.bench", *args]


def live_ratio(rate: float = 1000.0, seconds: float = 8.0, rounds: int = 4) -> dict:
    """``fivebar-hil timing --rate RATE`` with ``--live`` (a client subscribed to every channel) and without,
    ``rounds`` blocks of ``seconds / rounds`` each, alternating (without first in the even rounds); the
    command latency's p50 / p99 pooled over the blocks, ratio with / without."""
    block = seconds / rounds
    with_live: list[dict] = []
    without: list[dict] = []
    for r in range(rounds):
        _progress(f"live: round {r + 1} of {rounds}")
        order = (False, True) if r % 2 == 0 else (True, False)
        for live in order:
            (with_live if live else without).append(_timing_block(rate, block, live))
    out: dict = {"rate_hz": rate, "seconds_each": seconds, "rounds": rounds}
    for m in ("command_latency_us", "feedback_latency_us"):
        a = _pcts(np.concatenate([b[m] for b in with_live]))
        b = _pcts(np.concatenate([b[m] for b in without]))
        out[m] = {"live": a, "without": b, "ratio": {p: a[p] / b[p] for p in ("p50", "p99") if p in a and b.get(p)}}
    out["per_round_p99_ratio"] = [
        _pcts(x["command_latency_us"]).get("p99", math.nan) / _pcts(y["command_latency_us"]).get("p99", math.nan)
        for x, y in zip(with_live, without, strict=True)]
    out["misses"] = {"live": sum(b["misses"] for b in with_live), "without": sum(b["misses"] for b in without)}
    out["cycles"] = {"live": sum(b["cycles"] for b in with_live), "without": sum(b["cycles"] for b in without)}
    out["messages_received"] = sum(b["messages"] or 0 for b in with_live)
    out["messages_dropped"] = sum((b["live"] or {}).get("messages_dropped", 0) for b in with_live)
    return out


def _lockstep_run_wall(extra: bool, duration: float | None) -> tuple[float, float]:
    """The wall time and the CPU time (s, the run and every process it waited for) of one ``fivebar-hil run``
    (lockstep, the default move, plots) as a process of its own, with the extra files or ``--no-extra-files``."""
    import resource
    import subprocess
    import tempfile

    def cpu() -> float:
        r = resource.getrusage(resource.RUSAGE_CHILDREN)
        return r.ru_utime + r.ru_stime

    with tempfile.TemporaryDirectory(prefix="fivebar-bench-files-") as d:
        cmd = _cli("run", "--log-dir", os.path.join(d, "run"), "--json") + ([] if extra else ["--no-extra-files"])
        if duration is not None:
            cmd += ["--duration", f"{duration:g}"]
        t0, c0 = time.monotonic(), cpu()
        r = subprocess.run(cmd, capture_output=True, text=True, env=_env())
        wall, used = time.monotonic() - t0, cpu() - c0
        if r.returncode != 0:
            raise RuntimeError(f"run failed: {r.stderr[-500:]}")
        files = json.loads(r.stdout.strip().splitlines()[-1])["files"]
        if extra and not {"dbc", "mf4", "mcap"} <= set(files):
            raise RuntimeError(f"the extra files were not written: {sorted(files)}")
    return wall, used


def files_ratio(rounds: int = 3, duration: float | None = None) -> dict:
    """The wall time of a lockstep ``fivebar-hil run`` with its extra files (bus.dbc, cycles.mf4, run.mcap)
    against ``--no-extra-files``, ``rounds`` runs each, alternating; ratio of the medians (and of each pair).
    Also their CPU time (the run with the processes it waited for): what the files cost where no CPU is idle
    for their writer (the wall time's ratio counts on the other CPU being free)."""
    runs: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
    for r in range(rounds):
        _progress(f"files: round {r + 1} of {rounds}")
        for extra in ((False, True) if r % 2 == 0 else (True, False)):
            runs[extra].append(_lockstep_run_wall(extra, duration))
    with_files, without = [w for w, _ in runs[True]], [w for w, _ in runs[False]]
    med_with, med_without = float(np.median(with_files)), float(np.median(without))
    cpu_with, cpu_without = float(np.median([c for _, c in runs[True]])), float(np.median([c for _, c in runs[False]]))
    return {"rounds": rounds, "wall_s": {"with": with_files, "without": without},
            "median_s": {"with": med_with, "without": med_without}, "ratio": med_with / med_without,
            "per_round_ratio": [a / b for a, b in zip(with_files, without, strict=True)],
            "cpu_median_s": {"with": cpu_with, "without": cpu_without}, "cpu_ratio": cpu_with / cpu_without}


def format_live(r: dict) -> str:
    c, f = r["command_latency_us"], r["feedback_latency_us"]
    nan = math.nan
    return (f"live view at {r['rate_hz']:g} Hz ({r['rounds']} rounds, {r['seconds_each']:g} s each side): command "
            f"latency p99 {c['live'].get('p99', nan):.0f} us with --live vs {c['without'].get('p99', nan):.0f}"
            f" us without: ratio {c['ratio'].get('p99', math.nan):.3f} (p50 {c['ratio'].get('p50', math.nan):.3f}); "
            f"feedback p99 ratio {f['ratio'].get('p99', math.nan):.3f}; misses {r['misses']['live']} vs "
            f"{r['misses']['without']} of {r['cycles']['live']}; the client got {r['messages_received']} messages "
            f"({r['messages_dropped']} dropped); per round p99 ratios "
            + ", ".join(f"{v:.2f}" for v in r["per_round_p99_ratio"]))


def format_files(r: dict) -> str:
    m = r["median_s"]
    c = r["cpu_median_s"]
    return (f"extra files: lockstep run {m['with']:.2f} s with bus.dbc, cycles.mf4, run.mcap vs {m['without']:.2f} s "
            f"without (median of {r['rounds']}): ratio {r['ratio']:.3f}; per round "
            + ", ".join(f"{v:.2f}" for v in r["per_round_ratio"])
            + f"; CPU {c['with']:.2f} vs {c['without']:.2f} s: ratio {r['cpu_ratio']:.3f}")


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
