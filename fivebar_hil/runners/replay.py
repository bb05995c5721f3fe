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

SYNCs the live loop came too late for (a SYNC producer held the last commands; ``cycles.csv`` rows held and
without a SYNC lateness) are followed over as the live port followed the producer: the loop makes its held rows
for them, and their torques are those the producer held.  A trace that holds fewer of the loop's cycles than
``cycles.csv`` records ends the replay there, and the notes say so.

The cycles run through the live loop itself (:class:`~fivebar_hil.cycle.loop.ControlLoop` on the log-replay
port :class:`~fivebar_hil.cycle.replay_port.ReplayHardware`): the same supervisor (a frame missing, the gauge
saturated or an encoder step: the controller's ``stale`` path; a limit or saturation: the loop stops, and the
replay says where), the same controller host.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fivebar_hil.config import RobotConfig, load_config
from fivebar_hil.cycle.replay_port import (
    LoggedCycle,
    LoopTimes,
    ReplayHardware,
    first_enabled_cycle,
    loop_cycles,
    read_cycles_from_log,
)
from fivebar_hil.errors import UserError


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
class _Source:
    """What a replay reads: the trace, the run's record and description, and its ``cycles.csv`` (if any)."""

    log_path: Path
    rec: dict | None
    cfg: RobotConfig
    csv: dict | None
    notes: list[str]

    @classmethod
    def open(cls, run_dir: Path, config: str | None, rate: float | None) -> _Source:
        from fivebar_hil.records.runlog import read_cycles
        from fivebar_hil.records.runrecord import config_from_record, read_record
        from fivebar_hil.runners.session import with_rate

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
        csv_path = run_dir / "cycles.csv"
        csv = read_cycles(csv_path) if run_dir.is_dir() and csv_path.is_file() else None
        return cls(log_path, rec, with_rate(cfg, rate), csv, notes)

    def get(self, key: str, default: Any = None) -> Any:
        return self.rec.get(key, default) if self.rec is not None else default


def _controller_of(src: _Source, controller: str | None, controller_params: dict | None,
                   damping: bool | None) -> tuple[str, dict, bool]:
    """(name, parameters, damping) of the replayed controller: the option, else the run's own."""
    from fivebar_hil.control.registry import controller_choice, has_damping_option

    own = controller is None or controller == src.get("controller")
    if damping is None:
        # the recorded run's --no-damping belongs to its own controller; another one runs as it is
        damping = bool(src.get("damping", True)) if own else True
    if own and src.get("controller"):
        name, params = src.get("controller"), dict(src.get("controller_params") or {})
        if controller_params is not None:
            params = dict(controller_params)
        if not damping and has_damping_option(name):
            params["damping"] = False
        return name, params, damping
    name, params = controller_choice(src.cfg, controller, controller_params, damping)
    return name, params, damping


def _cycles(src: _Source) -> tuple[list[LoggedCycle], int, int, frozenset[int]]:
    """The trace's cycles, the SYNC number of the loop's first cycle, the number of the loop's cycles and those of
    them the live loop skipped (:func:`_skipped_from_csv`)."""
    layout = src.get("layout")
    probe = ReplayHardware(src.cfg, layout, [], 0)
    tr = probe.trace
    start = src.get("loop_start_sync")
    times = _loop_times(src.csv, start)
    cycles = read_cycles_from_log(src.log_path, tr.tpdo_ids, tr.rpdo_ids, tr.sizes, strict_order=src.csv is None,
                                  status_ids=tr.status_ids,
                                  commands=None if times is None else (times, {f.cob_id for f in tr.torque}))
    if not cycles:
        raise UserError(f"{src.log_path}: no SYNC in the trace")
    if start is None:
        probe.cycles = cycles
        start = first_enabled_cycle(probe)
        if start is None:
            raise UserError(f"{src.log_path}: no cycle with every drive OPERATION ENABLED: the loop never ran")
    skipped = _skipped_from_csv(src.csv)
    rows = len(src.csv["t"]) if src.csv is not None else None
    n = loop_cycles(cycles, start, tr, rows, skipped)
    if n == 0:
        raise UserError(f"{src.log_path}: no cycle of the loop in the trace (after SYNC {start})")
    if rows is not None and n < rows:
        src.notes.append(f"the trace holds {n} of the {rows} cycles cycles.csv records (cycle {n} has no torque "
                         "RPDO of the loop's): the replay ends there")
    if src.csv is not None and "held" in src.csv:
        _missing_from_csv(cycles[start:start + n], src.csv, probe)
    return cycles, int(start), n, skipped


def _loop_times(csv: dict | None, start: int | None) -> LoopTimes | None:
    """When the live loop took each SYNC and had sent that cycle's commands (``cycles.csv``'s ``t_epoch`` and
    ``command_latency_us``) by SYNC number; None without them or without the SYNC number of the loop's first
    cycle."""
    if csv is None or start is None or "t_epoch" not in csv or "command_latency_us" not in csv:
        return None
    t_sync = np.asarray(csv["t_epoch"], dtype=float)
    sent = t_sync + np.asarray(csv["command_latency_us"], dtype=float) * 1e-6
    return LoopTimes({int(start) + k: float(t) for k, t in enumerate(t_sync) if math.isfinite(t)},
                     {int(start) + k: float(t) for k, t in enumerate(sent) if math.isfinite(t)})


def _skipped_from_csv(csv: dict | None) -> frozenset[int]:
    """The cycles ``cycles.csv`` records as skipped: the live loop came too late for their SYNC and a SYNC
    producer held the last commands (held, and no SYNC lateness measured: the loop never took that SYNC)."""
    if csv is None or "held" not in csv or "sync_lateness_us" not in csv:
        return frozenset()
    held, late = csv["held"], csv["sync_lateness_us"]
    return frozenset(k for k in range(len(held)) if held[k] == 1 and not np.isfinite(late[k]))


def replay(run_dir: Path, *, controller: str | None = None, controller_params: dict | None = None,
           config: str | None = None, trajectory: str | None = None, tolerance: float = 1e-9,
           damping: bool | None = None, rate: float | None = None) -> ReplayResult:
    """Replay ``run_dir``'s ``can.log`` through a controller (default: the run's own)."""
    from controllers.trajectory import trajectory_from_spec
    from fivebar_hil.control.design import design_loop
    from fivebar_hil.control.host import build_host
    from fivebar_hil.cycle.loop import ControlLoop, log_columns
    from fivebar_hil.cycle.port import RunMode
    from fivebar_hil.records.runlog import MemoryLog
    from fivebar_hil.runners.session import rigid_torque_check

    src = _Source.open(Path(run_dir), config, rate)
    cfg = src.cfg
    name, params, damping = _controller_of(src, controller, controller_params, damping)
    cycles, start, n_loop, skipped = _cycles(src)
    torque_fn, limit = rigid_torque_check(cfg)
    traj, _ = trajectory_from_spec(trajectory or src.get("trajectory") or "pick-and-place", cfg, torque_fn, limit)
    host = build_host(cfg, design_loop(cfg, cfg.bus.rate_hz), traj, name, params,
                      estimator=str(src.get("estimator", "fast")))
    port = ReplayHardware(cfg, src.get("layout"), cycles, start, skipped)
    port.mode = RunMode(realtime=False, max_missing_cycles=int(src.get("max_missing_cycles", 3)))
    log = MemoryLog(log_columns(cfg.n_joints), n_loop)
    loop = ControlLoop(port, host, log)
    loop.prepare(n_loop)
    port.start()
    res = loop.run(n_loop)
    m = res.cycles
    notes = src.notes
    if res.fault is not None:
        notes.append(f"cycle {m}: the loop stopped: {res.stopped_by}")
    out = ReplayResult(np.array(port.recorded[:m]).reshape(m, cfg.n_joints),
                       np.array(port.replayed[:m]).reshape(m, cfg.n_joints),
                       np.array(port.replayed_raw[:m]).reshape(m, cfg.n_joints),
                       log.column("held")[:m] == 1, float(tolerance), name, start, notes=notes,
                       ambiguous=_ambiguous(src.csv, log, cfg.n_joints))
    if out.ambiguous:
        notes.append(f"{len(out.ambiguous)} cycle(s) from cycle {out.ambiguous[0]} on: cycles.csv records complete "
                     "feedback the trace does not hold before the next SYNC, or other values than the trace's "
                     "(answers logged late); the replay differs from there")
    out.csv_max_abs_diff_nm = _csv_difference(src.csv, out.replayed_raw, cfg.n_joints)
    return out


def _ambiguous(csv: dict | None, log: Any, n_joints: int) -> list[int]:
    """Cycles ``cycles.csv`` records as complete (``held`` 0) whose feedback the replay did not have or had with
    other values."""
    if csv is None or "held" not in csv:
        return []
    held, n = csv["held"], log.n
    q = [log.column(f"q{j + 1}") for j in range(n_joints)]
    qd = [log.column(f"qd{j + 1}") for j in range(n_joints)]
    strain = log.column("strain")
    replay_held = log.column("held")
    out = []
    for k in range(min(n, len(held))):
        if held[k] != 0:
            continue
        if replay_held[k] == 1 or not _same_feedback(csv, k, [a[k] for a in q], [a[k] for a in qd], strain[k]):
            out.append(k)
    return out


def _csv_difference(csv: dict | None, raw: np.ndarray, n: int) -> float | None:
    """The largest difference (N*m) between the unquantised torques replayed and those of ``cycles.csv``."""
    if csv is None or not all(f"tau{j + 1}" in csv for j in range(n)):
        return None
    m = min(len(raw), len(csv["t"]))
    rows = np.column_stack([csv[f"tau{j + 1}"][:m] for j in range(n)])
    ok = np.all(np.isfinite(rows), axis=1)
    return float(np.max(np.abs(rows[ok] - raw[:m][ok]))) if ok.any() else None


def _same_feedback(csv: dict, k: int, q, qd, strain: float = math.nan) -> bool:
    """Whether cycle ``k``'s decoded ``q`` (rad), ``qd`` (rad/s) and ``strain`` (m/m) are those ``cycles.csv``
    recorded.

    The columns carry 9 significant digits; one encoder count is far larger than that, so a trace
    frame that is not the one the loop decoded (a late answer of the cycle before, logged in this
    cycle's window) differs.  The strain is compared relative to its size (one ADC count is about 1e-8
    of strain, the size of the joints' absolute tolerance).  A column the file does not have, or an empty
    cell, is not compared.
    """
    for j in range(len(q)):
        for name, v in ((f"q{j + 1}", q[j]), (f"qd{j + 1}", qd[j])):
            col = csv.get(name)
            if col is None or k >= len(col) or not np.isfinite(col[k]):
                continue
            if abs(float(v) - float(col[k])) > 1e-8 * max(1.0, abs(float(col[k]))):
                return False
    col = csv.get("strain")
    if col is not None and k < len(col) and np.isfinite(col[k]):
        ref = float(col[k])
        return abs(float(strain) - ref) <= 1e-8 * abs(ref) + 1e-15    # False for a NaN strain too
    return True


def _missing_from_csv(cycles: list[LoggedCycle], csv: dict, port: ReplayHardware) -> None:
    """Drop the frames the live loop did not have in time, as ``cycles.csv`` records them.

    A real-time master decodes what arrived by its deadline; a frame that arrives after it (and still
    before the cycle's RPDO) is in the trace but was missing for the loop.  ``cycles.csv`` marks such
    a cycle ``held`` = 1 and leaves the stale joints' ``q{j}`` (and a stale ``strain``) empty.
    """
    io = port.io
    joint_of = {cid: j for cid, (_, j) in zip(io.cob_ids, io.frame_owners(), strict=True)}
    held = csv["held"]
    for k, c in enumerate(cycles):
        if k >= len(held) or held[k] != 1:
            continue
        stale = {j for j in range(port.n) if not np.isfinite(csv[f"q{j + 1}"][k])}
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
        ax.set_ylabel(f"joint {j + 1} torque (N*m)")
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
