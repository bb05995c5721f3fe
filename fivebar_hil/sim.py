"""The closed loop without the bus: lockstep CAN runs reproduced in one thread, for sweeps and identification.

:func:`simulate` composes what a lockstep ``fivebar-hil run`` on the embedded plant composes,
minus the bus and the CANopen protocol: the plant's mechanics (:func:`~.plant.physics.make_mechanics`)
and sensor models (:mod:`.plant.sensors`: encoder and torque quantisation, the seeded gauge), the
drives' torque stage and holding brakes, the drivers' PDO codecs and unit scaling
(:class:`drivers.cyclic_io.CyclicIO` encodes the RPDOs and decodes the TPDOs, built from the same PDO
layout the start-up configures), the same controller manager and the loop's checks
(:class:`~.loop.SafetyLimits`).  The order of work per SYNC is the plant simulator's and the loop's:

1. the drives apply the target torque latched from the RPDO sent after the previous SYNC (only in
   OPERATION ENABLED; a disabled drive's brake holds its joint);
2. the sensors sample the state at the SYNC (one gauge noise draw per SYNC, from the SYNC that
   starts the power sequence on, as the gauge node does);
3. the master decodes the TPDO bytes, the controller computes, the RPDO bytes are encoded;
4. the mechanics integrate one period with the torques of 1.

The start-up the master runs in lockstep is reproduced SYNC by SYNC: SYNC 1-3 of the power
sequence see the drives SWITCH ON DISABLED, READY TO SWITCH ON, SWITCHED ON (braked, no torque;
the master already sends the gravity-holding torque of the last feedback), SYNC 4 OPERATION
ENABLED (brakes released, the holding torque acts), and the loop's cycle 0 is SYNC 5
(:data:`START_SYNCS` = 4 before it, the ``loop_start_sync`` of ``run.json``).  With the compact
PDO layout the statusword is an event-driven TPDO spaced by its inhibit time, ``m`` SYNCs
(:func:`startup_syncs`): the drives report at SYNC 1, 1 + m, 1 + 2m and 1 + 3m, are enabled from SYNC
2 + 2m, and the loop starts after SYNC 1 + 3m (m = 1 gives the classic layout's 4).

The result is the same per-cycle record and the same summary as ``run --json`` for the same
description, plant, rate, trajectory and seed (``vcan_tests/loop/test_sim.py`` checks it against
the CAN path, value for value); what only the bus has (timing columns, the safe stop) is left out.
Faults are not injected here.
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers.cia402_states import State, statusword_for
from drivers.cyclic_io import CyclicIO
from drivers.pdo_codec import PdoCodec
from drivers.units import GaugeScaling, JointScaling

from .blas import with_one_blas_thread
from .config import RobotConfig, load_config
from .devices import gauge_scaling, joint_scaling
from .errors import UserError
from .hardware import Fault, FaultKind
from .loop import LoopResult, SafetyLimits, SaturationWatch, log_columns
from .plant.physics import make_mechanics
from .plant.sensors import Encoder, StrainGauge, TorqueStage
from .session import rigid_torque_check, with_rate

#: SYNCs of the lockstep start-up before the loop's first cycle (power sequence: 3 transitions + the SYNC
#: that shows OPERATION ENABLED)
START_SYNCS = 4
#: the SYNC (1-based) from which the drives are OPERATION ENABLED
ENABLE_SYNC = 4
#: a drive's TPDO fields the plant fills: index into (statusword, position, velocity, torque actual)
_DRIVE_VALUE = {(0x6041, 0): 0, (0x6064, 0): 1, (0x606C, 0): 2, (0x6077, 0): 3}
#: the gauge's: index into (strain counts,)
_GAUGE_VALUE = {(0x6401, 1): 0}


def startup_syncs(cfg: RobotConfig) -> tuple[int, int]:
    """(SYNCs of the lockstep start-up before the loop's first cycle, first SYNC with the drives enabled)."""
    b = cfg.bus
    m = 1
    if b.tpdo_layout == "compact":
        m = max(1, math.ceil(b.statusword_inhibit_us * 1e-6 / b.period - 1e-9))
    return 1 + 3 * m, 2 + 2 * m


#: controlwords the master sends during the power sequence and the loop (values do not reach the physics)
_CW_ENABLE = 0x000F


@dataclass
class SimResult:
    """A bus-less run: per-cycle columns (as ``cycles.csv``), the loop result and the summary."""

    columns: list[str]
    data: np.ndarray
    result: LoopResult
    summary: dict[str, Any] = field(default_factory=dict)
    #: cycles of the whole move (the run's length when no check stops it)
    planned_cycles: int = 0

    @property
    def n(self) -> int:
        return int(self.data.shape[0])

    def column(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    def write_cycles(self, path: Path) -> None:
        """Write the columns as a ``cycles.csv`` (the run log's number format)."""
        from .runlog import _fmt

        lines = [",".join(self.columns)] + [",".join(_fmt(v) for v in row) for row in self.data]
        Path(path).write_text("\n".join(lines) + "\n")


class _Net:
    """What :class:`~drivers.cyclic_io.CyclicIO` needs of a network to build its codecs (no bus traffic)."""

    class _Notifier:
        def add_listener(self, listener) -> None:
            pass

        def remove_listener(self, listener) -> None:
            pass

    class _NoBus:
        """Stands for the bus: the codecs are used, nothing is ever sent."""

        def send(self, msg, timeout=None) -> None:
            raise RuntimeError("the bus-less path sends no frames")

    def __init__(self) -> None:
        self.bus = self._NoBus()
        self.notifier = self._Notifier()


@dataclass
class _DriveView:
    node_id: int
    scaling: JointScaling
    tpdos: tuple
    rpdos: tuple


@dataclass
class _GaugeView:
    node_id: int
    scaling: GaugeScaling
    tpdos: tuple


def cyclic_io_for(cfg: RobotConfig, layout: dict | None = None) -> CyclicIO:
    """The master's cyclic codecs for ``cfg`` with ``layout`` (``run.json``'s, default: the harness's)."""
    from .runrecord import default_layout, pdo_from_dict

    layout = layout or default_layout(cfg)
    drives = [_DriveView(d["node_id"], joint_scaling(cfg.drives[j]),
                         tuple(pdo_from_dict(p) for p in d["tpdos"]), tuple(pdo_from_dict(p) for p in d["rpdos"]))
              for j, d in enumerate(layout["drives"])]
    g = layout.get("gauge")
    gauge = None if g is None else _GaugeView(g["node_id"], gauge_scaling(cfg.gauge),
                                              tuple(pdo_from_dict(p) for p in g["tpdos"]))
    return CyclicIO(_Net(), drives, gauge, sync=_NoSync())  # type: ignore[arg-type]


class _NoSync:
    def send(self) -> float:
        return 0.0


@dataclass
class _Setup:
    """What a run needs that does not depend on the plant: controller design, trajectory, codecs."""

    cfg: RobotConfig
    trajectory: Any
    design: Any
    n_cycles: int


_SETUP_CACHE: dict[tuple, _Setup] = {}


def _setup(cfg: RobotConfig, trajectory: str, duration: float | None) -> _Setup:
    """Design and trajectory for the controller's description (cached: sweeps reuse them)."""
    from controllers.trajectory import trajectory_from_spec

    from .design import design_loop

    key = (cfg, trajectory, duration)
    s = _SETUP_CACHE.get(key)
    if s is None:
        if len(_SETUP_CACHE) >= 16:          # a sweep designing per point (--matched): keep memory bounded
            _SETUP_CACHE.clear()
        torque_fn, limit = rigid_torque_check(cfg)
        traj, _ = trajectory_from_spec(trajectory, cfg, torque_fn, limit)
        d = duration if duration is not None else traj.duration
        s = _SETUP_CACHE[key] = _Setup(cfg, traj, design_loop(cfg, cfg.bus.rate_hz),
                                       max(1, int(round(d * cfg.bus.rate_hz))))
    return s


def resolve(config: str | RobotConfig | None, rate: float | None) -> RobotConfig:
    cfg = config if isinstance(config, RobotConfig) else load_config(config)
    return with_rate(cfg, rate)


@with_one_blas_thread
def simulate(config: str | RobotConfig | None = None, *, plant_config: str | RobotConfig | None = None,
             rate: float | None = None, trajectory: str = "pick-and-place", duration: float | None = None,
             damping: bool = True, seed: int = 0, estimator: str = "fast",
             max_missing_cycles: int = 3, controller: str | None = None,
             controller_params: dict | None = None) -> SimResult:
    """One closed-loop run without the bus (see the module docstring); returns columns, result and summary.

    ``config``: the controller's description; ``plant_config``: the plant's (default: the same);
    the plant runs on the controller's bus settings (rate, sync window), as ``run --plant-config``.
    """
    from .commands.run import summarize
    from .control import build_host
    from .session import Session, SessionOptions

    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise UserError(f"--seed {seed!r}: must be a whole number >= 0")
    cfg = resolve(config, rate)
    plant = cfg if plant_config is None else dataclasses.replace(
        plant_config if isinstance(plant_config, RobotConfig) else load_config(plant_config), bus=cfg.bus)
    setup = _setup(cfg, trajectory, duration)
    n_cycles = setup.n_cycles
    name, params = Session._controller_choice(
        SessionOptions(controller=controller, controller_params=controller_params, damping=damping), cfg)
    manager = build_host(cfg, setup.design, setup.trajectory, name, params, estimator_mode=estimator)
    manager.prepare(n_cycles)
    P = 1.0 / cfg.bus.rate_hz
    n = cfg.n_joints
    io = cyclic_io_for(cfg)
    lim = SafetyLimits.from_config(cfg, P, manager.tau_max, max_missing_cycles)

    # ---- the plant: mechanics, sensors, drives' torque stage (the plant's own description)
    mech = make_mechanics(plant)
    rng = np.random.default_rng(seed)
    gauge = StrainGauge(gauge_scaling(plant.gauge), plant.gauge.noise_std, rng)
    enc = [Encoder(joint_scaling(d)) for d in plant.drives[:n]]
    stage = [TorqueStage(joint_scaling(d)) for d in plant.drives[:n]]
    limit_pm = [d.max_torque_permille for d in plant.drives[:n]]
    brakes = [i for i, j in enumerate(plant.joints[:n]) if j.brake]

    # TPDO payloads from the plant's values through the codecs of the layout: (codec, joint or -1) per frame
    tx_codecs = _frame_owners(io)
    # per drive: (COB-ID, codec, position of the target torque) of the RPDO that carries its torque
    rx_torque = _torque_rpdos(io)

    target = [0] * n
    applied = [0] * n
    got = [True] * len(io.frames)
    rx = [0.0] * len(io.frames)
    cols = log_columns(n)
    rows: list[list] = []
    nan = math.nan
    res = LoopResult()
    s0, enable_sync = startup_syncs(cfg)
    res.loop_start_s = s0 * P
    zero = np.zeros(n)
    last_fb = None
    saturation = SaturationWatch(lim)
    last_q: list[float] | None = None
    last_tau = np.zeros(n)
    bad_run = 0
    # the values are gathered in this order; cycles.csv's columns may be another (or have more, left empty)
    mine = ["t", "cycle", "sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us", "miss",
            "held"] + [f"{c}{j}{s}" for j in range(1, n + 1)
                       for c, s in (("q", ""), ("qd", ""), ("q", "_ref"), ("tau", ""), ("tau", "_actual"),
                                    ("q", "_true"), ("tau", "_plant"))] + ["strain", "tip_est", "tip_true"]
    order = None if mine == cols else [mine.index(c) if c in mine else -1 for c in cols]
    tip_of, strain_of = mech.tip_of, mech.strain_of     # of a state list, as the plant's readouts
    N = mech.n
    substeps = mech.substeps(P)
    h_sub = P / substeps
    kernel = mech.step_kernel
    pad = [0.0] * (3 - n)
    sw_on = statusword_for(State.OPERATION_ENABLED)
    sw_off = statusword_for(State.SWITCH_ON_DISABLED)
    cws = [_CW_ENABLE] * n
    tx_cobs = io.tx_cob_ids
    # per drive: (index in io.encode's payloads, decoder, position of the target torque) of its torque RPDO
    rx_targets = [(tx_cobs.index(cob_id), codec.struct.unpack, codec.value_slots[pos])
                  for cob_id, codec, pos in rx_torque]
    pos_of = [e.position for e in enc]
    vel_of = [e.velocity for e in enc]
    to_si = [st.to_si for st in stage]
    commands = [st.command for st in stage]
    # per frame: its packer, its joint (-1: the gauge) and, per field, which of the node's values it carries
    packers = []
    for codec, j in tx_codecs:
        fills = _GAUGE_VALUE if j < 0 else _DRIVE_VALUE
        other = [f"0x{i:04X}:{sub:02X}" for i, sub in codec.keys if (i, sub) not in fills]
        if other:
            raise UserError(f"{codec.spec.name} (COB-ID 0x{codec.spec.cob_id:03X}) maps {', '.join(other)}: the "
                            "bus-less simulation fills only " + ("the strain 0x6401:01" if j < 0 else
                            "statusword, position, velocity and torque actual") + " (run it on the CAN stack)")
        packers.append((codec.packer, j, tuple(fills[kk] for kk in codec.keys)))
    from .control import UnsafeCommand

    wall0 = time.monotonic()
    sync = 0
    k = -1
    while True:
        sync += 1
        enabled = sync >= enable_sync
        # 1. torques from the latched targets
        if enabled:
            for j in range(n):
                applied[j] = commands[j](target[j], limit_pm[j])[0]
        tau = [to_si[j](applied[j]) for j in range(n)]
        # 2. sensors at the SYNC instant
        x = mech._x
        tip_true = tip_of(x)
        counts = gauge.sample(strain_of(x))
        sw = sw_on if enabled else sw_off
        payloads = []
        for pack, j, fields in packers:
            vals = (counts,) if j < 0 else (sw, pos_of[j](x[j]), vel_of[j](x[N + j]), applied[j])
            payloads.append(pack(*[vals[i] for i in fields]))
        fb = io.decode(got, payloads, rx)
        # 3. master
        if sync <= s0:           # power sequence: holding torque from the previous cycle's feedback
            tau_cmd = zero if last_fb is None else _hold(manager, last_fb)
            last_fb = fb
        else:
            k = sync - s0 - 1
            ql, qdl = fb.q.tolist(), fb.qd.tolist()
            bad = None
            fault = None
            out = None
            if fb.strain_saturated:     # the loop's order: missing frames, saturation, speed, step, position
                bad, bad_node = f"strain gauge (node {lim.gauge_node}) at its ADC's full scale", lim.gauge_node
            else:
                fault = lim.velocity_fault(qdl)
                if fault is None and last_q is not None:
                    step = lim.step_problem(ql, last_q, bad_run + 1)
                    if step is not None:
                        bad, bad_node = step
            if fault is None and bad is not None:
                bad_run += 1
                if bad_run >= lim.max_missing_cycles:
                    fault = Fault(FaultKind.FEEDBACK, f"feedback unusable for {bad_run} cycle(s) in a row: {bad}",
                                  bad_node)
                else:
                    try:
                        out = manager.hold(k, last_tau)
                        res.held_cycles += 1
                    except UnsafeCommand as e:
                        fault = Fault(FaultKind.COMMAND, e.reason)
            elif fault is None:
                bad_run = 0
                last_q = ql
                fault = lim.position_fault(ql)
                if fault is None:
                    try:
                        out = manager.update(k, fb.q, fb.qd, fb.strain)
                    except UnsafeCommand as e:
                        fault = Fault(FaultKind.ESTIMATE if e.reason.startswith("estimate") else FaultKind.COMMAND,
                                      e.reason)
                if fault is None:
                    fault = saturation.check(out.tau.tolist())
            if fault is not None:
                res.stop(dataclasses.replace(fault, t=round((s0 + k) * P, 9)))
                break
            try:
                manager.finish()        # the filter's predict and the controller's ahead, as after the RPDOs live
            except UnsafeCommand as e:
                res.stop(Fault(FaultKind.COMMAND, e.reason, t=round((s0 + k) * P, 9)))
                break
            tl = out.tau.tolist()
            tau_cmd = last_tau = out.tau
            row = [k * P, k, 0.0, nan, nan, nan, 0, 0 if bad is None else 1]
            qa, ra, ta, qt = fb.torque.tolist(), out.q_ref.tolist(), tl, x
            for j in range(n):
                row += (ql[j], qdl[j], ra[j], ta[j], qa[j], qt[j], tau[j])
            row += (fb.strain, out.tip_estimate, tip_true)
            rows.append(row)
            res.cycles = k + 1
            manager.refill(k)           # references of later cycles, in the chunks of the live loop
        # RPDO bytes -> the drives' latched targets
        sent = io.encode(tau_cmd, cws)
        for j, (i, decode, pos) in enumerate(rx_targets):
            target[j] = decode(sent[i])[pos]
        # 4. mechanics (brakes hold disabled joints)
        t3 = tau + pad
        xn = kernel(x, t3[0], t3[1], t3[2], h_sub, substeps)
        if not enabled:
            for i in brakes:
                xn[i] = x[i]
                xn[N + i] = 0.0
        mech._x = xn
        mech._t += P
        if not math.isfinite(sum(xn)):
            res.stop(Fault(FaultKind.EXCEPTION, "the plant's mechanics diverged", t=round(sync * P, 9)))
            break
        if k == n_cycles - 1:
            break
    res.wall_s = time.monotonic() - wall0
    data = np.array(rows, dtype=float).reshape(len(rows), len(mine))
    if order is not None:               # cycles.csv's column order (columns this path has no value for: NaN)
        data = np.concatenate([data, np.full((len(rows), 1), nan)], axis=1)[:, order]
    sim = SimResult(cols, data, res, planned_cycles=n_cycles)
    sim.summary = summarize(sim, res, cfg, setup.trajectory, cfg.bus.rate_hz, damping, Path("-"))
    return sim


def _hold(manager, fb) -> np.ndarray:
    q = np.asarray(fb.q, dtype=float)
    return manager.holding_torque(q) if np.all(np.isfinite(q)) else np.zeros(len(q))


def _frame_owners(io: CyclicIO) -> list[tuple[PdoCodec, int]]:
    """(codec, joint or -1 for the gauge) of each TPDO frame, in the order of ``io.frames``."""
    return list(zip(io._codecs, io._frame_joint))


def _torque_rpdos(io: CyclicIO) -> list[tuple[int, PdoCodec, int]]:
    """Per drive (joint order): COB-ID, codec and value position of the RPDO mapping its target torque."""
    out = []
    for d in io.drives:
        for spec in d.rpdos:
            codec = PdoCodec.compile(spec)
            if (0x6071, 0) in codec.keys:
                out.append((spec.cob_id, codec, codec.keys.index((0x6071, 0))))
                break
        else:
            raise UserError(f"node {d.node_id}: no RPDO maps the target torque 0x6071")
    return out


def write_run_dir(sim: SimResult, directory: Path, cfg: RobotConfig, plant: RobotConfig | None, *,
                  trajectory: str, damping: bool, seed: int, estimator: str = "fast",
                  controller: str | None = None, controller_params: dict | None = None) -> Path:
    """A run directory of a bus-less run: ``cycles.csv``, ``summary.json`` and ``run.json`` (no ``can.log``).

    ``identify`` reads it like the directory of a CAN run.
    """
    from .runlog import write_summary
    from .runrecord import config_to_dict, default_layout, write_record

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    sim.write_cycles(directory / "cycles.csv")
    write_summary(directory, {**sim.summary, "log_dir": str(directory)})
    write_record(directory, {
        "config": config_to_dict(cfg), "config_source": cfg.source,
        "plant_config": None if plant is None else config_to_dict(plant),
        "controller": controller, "controller_params": controller_params or {},
        "trajectory": trajectory, "damping": damping, "estimator": estimator, "rate_hz": cfg.bus.rate_hz,
        "seed": seed, "embedded": True, "n_cycles": sim.n, "loop_start_sync": START_SYNCS,
        "layout": default_layout(cfg), "bus": False})
    return directory
