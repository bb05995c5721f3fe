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
    p.add_argument("--floor", action="store_true", help="only the floor benchmark (harness vs bare master/responder)")
    p.add_argument("--rate", type=float, default=1000.0, help="rate of the floor benchmark (Hz, default 1000)")
    p.add_argument("--seconds", type=float, default=3.0,
                   help="length of each side of a floor measurement, all its rounds together (s, default 3)")
    p.add_argument("--rounds", type=int, default=FLOOR_ROUNDS,
                   help=f"blocks each side of a floor measurement is run in, alternating (default {FLOOR_ROUNDS})")
    p.add_argument("--memory", type=float, default=None, metavar="SECONDS",
                   help="only the memory benchmark: RSS of a real-time run of this length (s)")
    p.add_argument("--in-namespace", action="store_true", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    problem = floor_arguments_problem(a.rate, a.seconds, a.rounds)
    if problem:
        p.error(problem)
    if a.memory is not None:
        if not (math.isfinite(a.memory) and a.memory >= 2):
            p.error(f"--memory {a.memory:g}: must be at least 2 s")
        res = memory_growth(a.memory)
        print(json.dumps(res) if a.json else format_memory(res))
        return 0 if res["exit_status"] == 0 else 1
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
           "floor_process": floor_process_in_namespace(a.rate, a.seconds, a.rounds)}
    if a.json:
        print(json.dumps(res))
    else:
        c, m = res["compute"], res["model"]
        print(f"per-cycle compute {c['compute_us']:.1f} us ({c['feedback_to_command_us']:.1f} us of it between "
              f"feedback and command) vs filterpy predict+update {c['filterpy_predict_update_us']:.1f} us: "
              f"ratio {c['ratio']:.2f}")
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
        _print_floors(res)
    return 0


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

    from .devices import master_setup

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

    from .realtime import Pacer, enter_realtime, leave_realtime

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

    from .session import Session, SessionOptions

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
            "from fivebar_hil.realtime import realtime_threads; realtime_threads();"
            "print('ready', flush=True); floor_responder(b, t, lambda: time.monotonic() > end)")
    from .plant.process import plant_cpus

    cpus = plant_cpus()
    resp = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            preexec_fn=(lambda: os.sched_setaffinity(0, cpus)) if cpus else None)
    resp.stdout.readline()
    return resp


def _floor_across_processes(interface: str, channel: str, rate: float, seconds: float) -> dict:
    """The floor with the bare responder in a process of its own and the bare master here, on one bus."""
    import can

    from .config import load_config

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
    for h, f in zip(hs, fs):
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

    from .config import load_config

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
    from .config import load_config
    from .plant.process import PlantProcess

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
        inside = [v for ti, v in zip(t, values) if v is not None and settle <= ti <= end]
        if not inside:
            return {"settled": None, "end": None, "peak": None, "growth": None}
        return {"settled": inside[0], "end": inside[-1], "peak": max(inside), "growth": inside[-1] - inside[0]}
    return {"seconds": seconds, "exit_status": rc, "samples": len(t), "loop_started_s": round(start, 1),
            "settled_at_s": round(settle, 1), "loop_rss_mib": growth(loop_rss), "plant_rss_mib": growth(plant_rss),
            "series": [[round(ti, 1), a, b] for ti, a, b in zip(t, loop_rss, plant_rss)],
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


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
