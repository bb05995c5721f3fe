"""Replay: a controller fed, cycle by cycle, the feedback a run recorded on the bus; no plant, no bus.

The CAN trace (``can.log``, candump format) is read with python-can's :class:`can.LogReader`.
A SYNC (COB-ID 0x080, 0 or 1 data bytes) opens a cycle; the cycle's TPDOs are the frames on the
layout's TPDO COB-IDs after it and before the first RPDO the master sent in that cycle (what the
master had when it computed); the RPDOs are the first frame on each RPDO COB-ID after the SYNC (the
safe stop's quick-stop frames that may follow in the same cycle are not commands of the loop).
The feedback is decoded by the drivers' :class:`~drivers.cyclic_io.CyclicIO` built from the run's
own PDO layout (``run.json``, written at the start-up; the harness's default layout for a trace
without one), so the values are what the live loop decoded, bit for bit.

Which SYNC is the loop's cycle 0: ``loop_start_sync`` of ``run.json`` (SYNCs of the power sequence
before it); for a trace without ``run.json`` the SYNC after the first cycle whose statuswords show
every drive OPERATION ENABLED (the power sequence ends there).  The loop's cycles end with the
trace, or with the first cycle whose controlwords are not "enable operation" (the safe stop), or
after the number of rows of ``cycles.csv`` when there is one.

What is compared.  The RPDO carries the torque quantised to the drive's unit (per mille of the rated
torque, ``nm_per_permille`` N*m each: 5 mN*m on the default drives).  The replayed torque is
quantised by the same drivers' encoder (``CyclicIO.encode``) and the two per-mille values are
compared, converted to N*m: for the same controller and description they are equal, so the
difference is exactly 0 (every cycle within 1e-9 N*m); any other controller differs by whole
per-mille steps.  The unquantised command in ``cycles.csv`` (``tau{j}``, 9 significant digits) is
compared too (``csv_max_abs_diff_nm``: its print precision, ~1e-10 N*m).

The cycles run through the live loop's logic: the feedback checks of :class:`~fivebar_hil.loop.SafetyLimits`
(a frame missing, the gauge saturated or an encoder step: the controller's ``stale`` path, as
:meth:`~fivebar_hil.control.ControllerHost.hold`), otherwise ``update``.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.cia402_states import CW_ENABLE_OPERATION, State, decode_statusword
from drivers.objects import SYNC_COB_ID
from drivers.pdo_codec import PdoCodec

from .config import load_config
from .errors import UserError


@dataclass
class ReplayResult:
    """Per cycle (rows) and joint (columns): recorded and replayed torques (N*m, quantised as on the bus)."""

    recorded: np.ndarray
    replayed: np.ndarray
    replayed_raw: np.ndarray          # unquantised (N*m)
    held: np.ndarray                  # cycles that took the stale path
    tolerance: float
    controller: str
    start_sync: int
    csv_max_abs_diff_nm: float | None = None
    notes: list[str] = field(default_factory=list)
    #: cycles cycles.csv records as complete whose frames the trace does not hold in time (a real-time
    #: trace where the devices' answers are logged late): the replay cannot know what the loop decoded
    ambiguous: list[int] = field(default_factory=list)

    @property
    def cycles(self) -> int:
        return int(self.recorded.shape[0])

    @property
    def diff(self) -> np.ndarray:
        return self.replayed - self.recorded

    def first_exceed(self, j: int | None = None) -> int | None:
        d = np.abs(self.diff)
        d = d.max(axis=1) if j is None else d[:, j]
        idx = np.flatnonzero(d > self.tolerance)
        return int(idx[0]) if idx.size else None

    def as_dict(self) -> dict[str, Any]:
        d = np.abs(self.diff)
        out: dict[str, Any] = {
            "cycles": self.cycles, "max_abs_diff_nm": float(d.max()) if d.size else 0.0,
            "first_exceed_cycle": self.first_exceed(), "tolerance_nm": self.tolerance, "controller": self.controller,
            "joints": [{"joint": j + 1, "max_abs_diff_nm": float(d[:, j].max()) if d.size else 0.0,
                        "rms_diff_nm": float(np.sqrt(np.mean(d[:, j] ** 2))) if d.size else 0.0,
                        "first_exceed_cycle": self.first_exceed(j)} for j in range(self.recorded.shape[1])],
            "held_cycles": int(self.held.sum()), "loop_start_sync": self.start_sync,
            "csv_max_abs_diff_nm": self.csv_max_abs_diff_nm,
            "ambiguous_cycles": self.ambiguous[:50],
            "first_ambiguous_cycle": self.ambiguous[0] if self.ambiguous else None,
        }
        if self.notes:
            out["notes"] = self.notes
        return out


@dataclass
class _Cycle:
    tpdo: dict[int, can.Message] = field(default_factory=dict)
    rpdo: dict[int, can.Message] = field(default_factory=dict)
    bad: int = 0
    #: event-driven TPDOs (a statusword sent on change) received in the cycle, in order
    status: list = field(default_factory=list)
    #: RPDOs after the cycle's commands (the safe stop's first frames), in order
    after: list = field(default_factory=list)


def read_cycles_from_log(path: Path, tpdo_ids: set[int], rpdo_ids: set[int],
                         sizes: dict[int, int], strict_order: bool = True,
                         status_ids: set[int] | None = None) -> list[_Cycle]:
    """The trace's cycles, one per SYNC (see the module docstring).

    ``strict_order``: a cycle's TPDOs are the frames before its first RPDO; else every TPDO up to the
    next SYNC (when ``cycles.csv`` says which frames were late, and a bus that echoes the master's own
    frames through the network may put them before the devices' answers).
    """
    try:
        reader = can.LogReader(str(path))
    except (ValueError, OSError) as e:
        raise UserError(f"{path}: not a CAN log python-can reads: {e}") from None
    msgs: list[can.Message] = []
    try:
        for msg in reader:
            if not msg.is_error_frame and not msg.is_extended_id and not msg.is_remote_frame:
                msgs.append(msg)
    except ValueError as e:       # python-can's reader on a malformed line
        raise UserError(f"{path}: malformed candump line: {e}") from None
    finally:
        stop = getattr(reader, "stop", None)
        if stop is not None:
            stop()
    # a frame belongs to the cycle of the last SYNC sent before it (by time stamp: a bus that echoes
    # the master's own frames may log a SYNC after the first answers to it)
    syncs = [m.timestamp for m in msgs if m.arbitration_id == SYNC_COB_ID and len(m.data) <= 1]
    cycles = [_Cycle() for _ in syncs]
    frames: list[tuple[int, can.Message]] = []
    status_ids = status_ids or set()
    for m in msgs:
        cid = m.arbitration_id
        if cid in rpdo_ids or cid in tpdo_ids:
            k = bisect.bisect_right(syncs, m.timestamp) - 1
            if k >= 0:
                frames.append((k, m))
        elif cid in status_ids and cycles:
            # an event-driven TPDO counts from when it arrived; before the first SYNC: for the first cycle
            cycles[max(bisect.bisect_right(syncs, m.timestamp) - 1, 0)].status.append(m)
    # the loop's commands of a cycle: its RPDOs up to the second frame on a COB-ID already seen (the safe
    # stop's first quick-stop frames follow the last cycle's commands before the next SYNC)
    closed: set[int] = set()
    for k, m in frames:
        cid = m.arbitration_id
        if cid in rpdo_ids:
            if k in closed or cid in cycles[k].rpdo:
                closed.add(k)
                cycles[k].after.append(m)
            else:
                cycles[k].rpdo[cid] = m
    for k, m in frames:
        cid = m.arbitration_id
        if cid not in tpdo_ids:
            continue
        c = cycles[k]
        if strict_order and c.rpdo and m.timestamp > min(r.timestamp for r in c.rpdo.values()):
            continue
        if len(m.data) != sizes[cid]:
            c.bad += 1
        else:                # the master decodes the cycle's set once complete: later copies are late
            c.tpdo.setdefault(cid, m)
    return cycles


def replay(run_dir: Path, *, controller: str | None = None, controller_params: dict | None = None,
           config: str | None = None, trajectory: str | None = None, tolerance: float = 1e-9,
           damping: bool | None = None, rate: float | None = None) -> ReplayResult:
    """Replay ``run_dir``'s ``can.log`` through a controller (default: the run's own)."""
    from controllers.trajectory import trajectory_from_spec

    from .control import UnsafeCommand, build_host
    from .design import design_loop
    from .identify import read_cycles
    from .loop import SafetyLimits
    from .runrecord import config_from_record, read_record
    from .session import Session, SessionOptions, rigid_torque_check, with_rate
    from .sim import cyclic_io_for

    run_dir = Path(run_dir)
    log_path = run_dir / "can.log" if run_dir.is_dir() else run_dir
    if not log_path.is_file():
        raise UserError(f"{log_path}: no CAN log (a run directory holds can.log)")
    rec = read_record(run_dir) if run_dir.is_dir() else None
    notes: list[str] = []
    if config is not None:
        cfg = load_config(config)
    elif rec is not None:
        cfg = config_from_record(rec["config"], str(run_dir / "run.json"))
    else:
        cfg = load_config(None)
        notes.append("no run.json and no --config: the default robot description")
    rate = rate or (float(rec["rate_hz"]) if rec is not None else None)
    cfg = with_rate(cfg, rate)
    traj_spec = trajectory or (rec.get("trajectory") if rec is not None else None) or "pick-and-place"
    if damping is None:
        damping = bool(rec.get("damping", True)) if rec is not None else True
    if controller is None and rec is not None and rec.get("controller"):
        name, params = rec["controller"], dict(rec.get("controller_params") or {})
        if controller_params is not None:
            params = dict(controller_params)
        if not damping:
            params["damping"] = False
    else:
        name, params = Session._controller_choice(
            SessionOptions(controller=controller, controller_params=controller_params, damping=damping), cfg)
    layout = rec.get("layout") if rec is not None else None
    io = cyclic_io_for(cfg, layout)
    n = cfg.n_joints
    tpdo_ids = set(io.cob_ids)
    sizes = {cid: io._dlc[k] for k, cid in enumerate(io.cob_ids)}
    torque_rpdo = []              # per drive: (COB-ID, codec, position of 0x6071, position of 0x6040 or None)
    for d in io.drives:
        tq = cw = None
        for spec in d.rpdos:
            codec = PdoCodec.compile(spec)
            if (0x6071, 0) in codec.keys:
                tq = (spec.cob_id, codec, codec.keys.index((0x6071, 0)))
            if (0x6040, 0) in codec.keys:
                cw = (spec.cob_id, codec, codec.keys.index((0x6040, 0)))
        if tq is None:
            raise UserError(f"node {d.node_id}: no RPDO of the layout maps the target torque 0x6071")
        torque_rpdo.append((tq, cw))
    rpdo_ids = {t[0][0] for t in torque_rpdo} | {t[1][0] for t in torque_rpdo if t[1] is not None}
    have_csv = run_dir.is_dir() and (run_dir / "cycles.csv").is_file()
    status_ids = {st.cob_id for st in getattr(io, "_status", ())}
    cycles = read_cycles_from_log(log_path, tpdo_ids, rpdo_ids, sizes, strict_order=not have_csv,
                                  status_ids=status_ids)
    if not cycles:
        raise UserError(f"{log_path}: no SYNC in the trace")

    def decode(c: _Cycle):
        io.cycle += 1                               # what send_sync counts: the event frames' age
        status = getattr(io, "_status", ())
        index = getattr(io, "_status_index", {})
        for m in c.status:
            st = status[index[m.arbitration_id]]
            if len(m.data) == st.dlc:
                st.data, st.rx, st.cycle, st.new = bytes(m.data), m.timestamp, io.cycle, True
                st.count += 1
        got = [cid in c.tpdo for cid in io.cob_ids]
        data = [bytes(c.tpdo[cid].data) if cid in c.tpdo else None for cid in io.cob_ids]
        rx = [c.tpdo[cid].timestamp if cid in c.tpdo else math.nan for cid in io.cob_ids]
        return io.decode(got, data, rx, c.bad)

    start = rec.get("loop_start_sync") if rec is not None else None
    if start is None:
        start = None
        for s, c in enumerate(cycles):
            fb = decode(c)
            sws = [fb.statusword_of(j) for j in range(n)]
            if all(sw is not None and decode_statusword(sw) is State.OPERATION_ENABLED for sw in sws):
                start = s + 1
                break
        if start is None:
            raise UserError(f"{log_path}: no cycle with every drive OPERATION ENABLED: the loop never ran")
        io = cyclic_io_for(cfg, layout)          # decoding again from the loop's first cycle on: fresh held values
        for c in cycles[:start]:
            decode(c)
    else:
        for c in cycles[:start]:                  # the held values of the start-up's cycles, as live
            decode(c)
    loop_cycles = cycles[start:]
    csv = None
    if run_dir.is_dir() and (run_dir / "cycles.csv").is_file():
        csv = read_cycles(run_dir / "cycles.csv")
        loop_cycles = loop_cycles[:len(csv["t"])]
    # the loop's cycles: RPDOs with "enable operation"
    # (an event-driven controlword is sent on change: the last one sent holds; the start-up's cycles set it)
    n_loop = 0
    last_cw: dict[int, int] = {}

    def note_cws(frames) -> None:
        for m in frames:
            for (_, cw) in torque_rpdo:
                if cw is not None and cw[0] == m.arbitration_id:
                    last_cw[cw[0]] = cw[1].decode(bytes(m.data))[cw[2]]

    for c in cycles[:start]:
        note_cws(c.rpdo.values())
        note_cws(c.after)
    for c in loop_cycles:
        note_cws(c.rpdo.values())
        if not all(cid in c.rpdo for cid in {t[0][0] for t in torque_rpdo}) or \
                any((w & 0x008F) != CW_ENABLE_OPERATION for w in last_cw.values()):
            break
        note_cws(c.after)
        n_loop += 1
    loop_cycles = loop_cycles[:n_loop]
    if csv is not None and "held" in csv:
        _missing_from_csv(loop_cycles, csv, io)
    if not loop_cycles:
        raise UserError(f"{log_path}: no cycle of the loop in the trace (after SYNC {start})")

    torque_fn, limit = rigid_torque_check(cfg)
    traj, _ = trajectory_from_spec(traj_spec, cfg, torque_fn, limit)
    host = build_host(cfg, design_loop(cfg, cfg.bus.rate_hz), traj, name, params,
                      estimator_mode=str(rec.get("estimator", "fast")) if rec is not None else "fast")
    host.prepare(len(loop_cycles))
    lim = SafetyLimits.from_config(cfg, 1.0 / cfg.bus.rate_hz, host.tau_max)
    scale = [d.scaling.nm_per_permille for d in io.drives]
    rec_t = np.zeros((len(loop_cycles), n))
    rep_t = np.zeros((len(loop_cycles), n))
    raw_t = np.zeros((len(loop_cycles), n))
    held = np.zeros(len(loop_cycles), dtype=bool)
    last_tau = np.zeros(n)
    last_q = None
    bad_run = 0
    ambiguous: list[int] = []
    csv_held = csv["held"] if csv is not None and "held" in csv else None
    for k, c in enumerate(loop_cycles):
        fb = decode(c)
        if csv_held is not None and k < len(csv_held) and csv_held[k] == 0 and \
                (fb.missing or not _same_feedback(csv, k, fb.q, fb.qd)):
            ambiguous.append(k)
        for j, ((cid, codec, pos), _) in enumerate(torque_rpdo):
            rec_t[k, j] = codec.decode(bytes(c.rpdo[cid].data))[pos] * scale[j]
        bad = bool(fb.missing) or fb.bad > 0 or fb.strain_saturated
        ql = fb.q.tolist()
        if not bad and last_q is not None and lim.step_problem(ql, last_q, bad_run + 1) is not None:
            bad = True
        try:
            if bad:
                bad_run += 1
                out = host.hold(k, last_tau)
                held[k] = True
            else:
                bad_run = 0
                last_q = ql
                out = host.update(k, fb.q, fb.qd, fb.strain)
        except UnsafeCommand as e:
            notes.append(f"cycle {k}: the controller's command was refused: {e.reason}")
            rec_t, rep_t, raw_t, held = rec_t[:k], rep_t[:k], raw_t[:k], held[:k]
            break
        tau = out.tau
        last_tau = tau
        raw_t[k] = tau
        frames = dict(zip(io.tx_cob_ids, io.encode(tau, [CW_ENABLE_OPERATION] * n)))
        for j, ((cid, codec, pos), _) in enumerate(torque_rpdo):
            rep_t[k, j] = codec.decode(frames[cid])[pos] * scale[j]
        try:
            host.finish()               # the filter's predict and the controller's ahead, as in the live loop
        except UnsafeCommand as e:
            notes.append(f"cycle {k}: the controller failed after its command: {e.reason}")
            rec_t, rep_t, raw_t, held = rec_t[:k + 1], rep_t[:k + 1], raw_t[:k + 1], held[:k + 1]
            break
        host.refill(k)                  # references of later cycles, in the chunks of the live loop
    res = ReplayResult(rec_t, rep_t, raw_t, held, float(tolerance), name, int(start), notes=notes,
                       ambiguous=ambiguous)
    if ambiguous:
        notes.append(f"{len(ambiguous)} cycle(s) from cycle {ambiguous[0]} on: cycles.csv records complete feedback "
                     "the trace does not hold before the next SYNC, or other values than the trace's (answers "
                     "logged late); the replay differs from there")
    if csv is not None and all(f"tau{j + 1}" in csv for j in range(n)):
        m = min(len(raw_t), len(csv["t"]))
        rows = np.column_stack([csv[f"tau{j + 1}"][:m] for j in range(n)])
        ok = np.all(np.isfinite(rows), axis=1)
        if ok.any():
            res.csv_max_abs_diff_nm = float(np.max(np.abs(rows[ok] - raw_t[:m][ok])))
    return res


def _same_feedback(csv: dict, k: int, q, qd) -> bool:
    """Whether cycle ``k``'s decoded ``q`` (rad) and ``qd`` (rad/s) are those ``cycles.csv`` recorded.

    The columns carry 9 significant digits; one encoder count is far larger than that, so a trace
    frame that is not the one the loop decoded (a late answer of the cycle before, logged in this
    cycle's window) differs.  A column the file does not have, or an empty cell, is not compared.
    """
    for j in range(len(q)):
        for name, v in ((f"q{j + 1}", q[j]), (f"qd{j + 1}", qd[j])):
            col = csv.get(name)
            if col is None or k >= len(col) or not np.isfinite(col[k]):
                continue
            if abs(float(v) - float(col[k])) > 1e-8 * max(1.0, abs(float(col[k]))):
                return False
    return True


def _missing_from_csv(cycles: list[_Cycle], csv: dict, io) -> None:
    """Drop the frames the live loop did not have in time, as ``cycles.csv`` records them.

    A real-time master decodes what arrived by its deadline; a frame that arrives after it (and still
    before the cycle's RPDO) is in the trace but was missing for the loop.  ``cycles.csv`` marks such
    a cycle ``held`` = 1 and leaves the stale joints' ``q{j}`` (and a stale ``strain``) empty.
    """
    n = io.n_joints
    joint_of = dict(zip(io.cob_ids, io._frame_joint))
    held = csv["held"]
    for k, c in enumerate(cycles):
        if k >= len(held) or held[k] != 1:
            continue
        stale = {j for j in range(n) if not np.isfinite(csv[f"q{j + 1}"][k])}
        gauge_stale = "strain" in csv and not np.isfinite(csv["strain"][k])
        for cid in list(c.tpdo):
            j = joint_of[cid]
            if (j >= 0 and j in stale) or (j < 0 and gauge_stale):
                del c.tpdo[cid]


def plot(res: ReplayResult, rate: float, path: Path) -> Path:
    """Recorded and replayed torques per joint and their difference (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = res.recorded.shape[1]
    t = np.arange(res.cycles) / rate
    fig, axes = plt.subplots(n, 2, figsize=(11, 2.3 * n), sharex=True, squeeze=False)
    for j in range(n):
        ax = axes[j, 0]
        ax.plot(t, res.recorded[:, j], label="recorded (RPDO)")
        ax.plot(t, res.replayed[:, j], "--", label=f"replayed ({res.controller})")
        ax.set_ylabel(f"tau{j + 1} (N*m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax = axes[j, 1]
        ax.plot(t, res.diff[:, j], color="C3")
        k = res.first_exceed(j)
        if k is not None:
            ax.axvline(k / rate, color="k", ls=":", lw=1)
        ax.set_ylabel("difference (N*m)")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    axes[-1, 1].set_xlabel("t (s)")
    fig.suptitle(f"replay: {res.controller} on the recorded feedback (tolerance {res.tolerance:g} N*m)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
