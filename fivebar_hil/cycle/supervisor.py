"""The per-cycle supervisor: is this cycle's feedback usable, may its command go out? (pure, no I/O, no clock).

Every port runs the same checks through one :class:`Supervisor` -- the CAN bus, the bus-less simulation
and the log replay -- so a new check is made once.  Per cycle:

1. :meth:`Supervisor.supervise` with the port's first supervision event (``alert``: a heartbeat lost, a
   device reset or out of NMT OPERATIONAL, an EMCY, the bus) and the cycle's decoded
   :class:`~drivers.cyclic_io.Feedback` returns one of

   * :class:`Stop` (with the :class:`~fivebar_hil.cycle.faults.Fault`): the alert; a drive's statusword showing
     FAULT or any state other than OPERATION ENABLED; a joint speed over ``velocity_max * VELOCITY_FACTOR``;
     a joint position outside ``[position_min - POSITION_MARGIN, position_max + POSITION_MARGIN]`` reached
     by a plausible motion; or feedback unusable for ``max_missing_cycles`` cycles in a row;
   * :class:`Hold` (the feedback is unusable this cycle: a TPDO missing -- a malformed frame on its COB-ID is
     ignored and counted, the well-formed one decides --, the strain gauge at its ADC's full scale, or a joint
     position that moved more since the last good cycle than the speed limit allows, an encoder glitch):
     the last command is repeated and nothing is computed from the bad values;
   * :data:`UPDATE`: the controller computes from the feedback.

   The order of the checks: alert, statuswords, missing frames, gauge saturation, speed, plausibility of the
   position step, position.
2. :meth:`Supervisor.command` with the torques computed: a torque at a drive's limit for ``SATURATION_S``
   in a row stops the run (counted in cycles, so a lockstep run stops on the same cycle every time).

Holding rather than zero torque on unusable feedback: a robot holding against gravity would drop on one lost
frame, and the allowance bounds how long a held command can act (2 periods at the default).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from drivers.cia402_states import State, decode_statusword
from drivers.cyclic_io import Feedback
from fivebar_hil.faults import Fault, FaultKind

#: joint position margin beyond the configured limits (rad)
POSITION_MARGIN = 0.05
#: joint speed limit factor on ``velocity_max``
VELOCITY_FACTOR = 1.2
#: longest continuous torque saturation at a drive's limit (s)
SATURATION_S = 0.2
#: default allowance of consecutive cycles with unusable feedback (the last one stops)
MAX_MISSING_CYCLES = 3
#: position change between two good cycles beyond the speed limit still taken as plausible (rad)
STEP_TOLERANCE = 1e-3


@dataclass(frozen=True)
class SafetyLimits:
    """The loop's checks outside the control law (SI; margins already applied)."""

    position_min: tuple[float, ...]      # rad
    position_max: tuple[float, ...]      # rad
    velocity_max: tuple[float, ...]      # rad/s
    torque_max: tuple[float, ...]        # N*m, the drives' limit
    saturation_cycles: int               # consecutive cycles at the torque limit that stop the run
    max_missing_cycles: int = MAX_MISSING_CYCLES
    nodes: tuple[int, ...] = ()
    gauge_node: int | None = None
    period: float = 0.0                  # s

    @classmethod
    def from_config(cls, cfg: Any, period: float, torque_max: Any, max_missing_cycles: int = MAX_MISSING_CYCLES,
                    position_margin: float = POSITION_MARGIN, velocity_factor: float = VELOCITY_FACTOR,
                    saturation_s: float = SATURATION_S) -> SafetyLimits:
        """From ``cfg.joints`` (``period`` s, ``torque_max`` N*m per joint)."""
        js = cfg.joints[:cfg.n_joints]
        return cls(tuple(j.position_min - position_margin for j in js),
                   tuple(j.position_max + position_margin for j in js),
                   tuple(j.velocity_max * velocity_factor for j in js),
                   tuple(float(t) for t in torque_max),
                   max(1, math.ceil(saturation_s / period - 1e-9)), max_missing_cycles,
                   tuple(d.node_id for d in cfg.drives[:cfg.n_joints]), cfg.gauge.node_id, period)

    def node(self, j: int) -> int | None:
        return self.nodes[j] if j < len(self.nodes) else None

    def velocity_fault(self, qd: list[float]) -> Fault | None:
        """A joint speed over its bound (a Fault naming joint and node), else None."""
        for j in range(len(self.velocity_max)):
            w = qd[j]
            if abs(w) > self.velocity_max[j]:
                return Fault(FaultKind.LIMIT, f"joint {j + 1} (node {self.node(j)}): speed {w:.3f} rad/s over "
                                              f"{self.velocity_max[j]:.3f} rad/s ({VELOCITY_FACTOR:g} x velocity_max)",
                             self.node(j))
        return None

    def position_fault(self, q: list[float]) -> Fault | None:
        """A joint position outside its bounds (a Fault naming joint and node), else None."""
        for j in range(len(self.position_min)):
            v = q[j]
            if v < self.position_min[j] or v > self.position_max[j]:
                return Fault(FaultKind.LIMIT, f"joint {j + 1} (node {self.node(j)}): position {v:.4f} rad outside "
                                              f"[{self.position_min[j]:.4f}, {self.position_max[j]:.4f}] (limits "
                                              f"+/- {POSITION_MARGIN:g} rad)", self.node(j))
        return None

    def step_problem(self, q: list[float], last: list[float], cycles: int) -> tuple[str, int | None] | None:
        """(what, node) for a joint position that moved more in ``cycles`` periods since ``last`` than its speed
        limit allows, else None."""
        for j in range(len(self.position_min)):
            d = q[j] - last[j]
            allowed = self.velocity_max[j] * self.period * cycles + STEP_TOLERANCE
            if abs(d) > allowed:
                return (f"joint {j + 1} (node {self.node(j)}): position step {d:+.4f} rad in {cycles} cycle(s), "
                        f"over the {allowed:.4f} rad its speed limit allows (encoder glitch)", self.node(j))
        return None


class SaturationWatch:
    """Cycles in a row each joint's command has been at its drive's limit (``SafetyLimits.saturation_cycles`` stop).

    Counted in cycles, so a lockstep run stops on the same cycle every time.
    """

    def __init__(self, lim: SafetyLimits) -> None:
        self.lim = lim
        self._limit = [0.999999 * t for t in lim.torque_max]
        self._run = [0] * len(lim.torque_max)

    def check(self, tau: list[float]) -> Fault | None:
        """Count this cycle's torques ``tau`` (N*m); a SATURATION fault once a joint has been at its limit too long."""
        lim, run, fault = self.lim, self._run, None
        for j in range(len(run)):
            if abs(tau[j]) >= self._limit[j]:
                run[j] += 1
                if run[j] >= lim.saturation_cycles:
                    fault = Fault(FaultKind.SATURATION,
                                  f"joint {j + 1} (node {lim.node(j)}): torque at the drive's limit "
                                  f"{lim.torque_max[j]:g} N*m for {run[j]} cycles ({run[j] * lim.period:g} s) in a row",
                                  lim.node(j))
            else:
                run[j] = 0
        return fault


@dataclass(frozen=True)
class Update:
    """The feedback is usable: the controller computes from it."""


@dataclass(frozen=True)
class Hold:
    """The feedback is unusable this cycle (``reason``, ``node`` when one node's): repeat the last command."""

    reason: str
    node: int | None = None


@dataclass(frozen=True)
class Stop:
    """Stop the robot safely for ``fault``."""

    fault: Fault


#: the verdict of a cycle whose feedback is usable (one object, compared by identity in the loop)
UPDATE = Update()
Verdict = Update | Hold | Stop


def drive_state_fault(fb: Feedback, nodes: tuple[int, ...]) -> Fault | None:
    """A drive whose statusword this cycle shows FAULT or any state other than OPERATION ENABLED, else None.

    A statusword counts in the cycle it arrives (``Feedback.statusword_stale`` when it did not)."""
    stale = fb.statusword_stale.tolist()
    if all(stale):
        return None
    words = fb.statusword.tolist()
    for j, node in enumerate(nodes):
        if stale[j]:
            continue
        sw = words[j]
        state = decode_statusword(sw)
        if state is State.OPERATION_ENABLED:
            continue
        if state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return Fault(FaultKind.STATUSWORD, f"node {node}: drive in FAULT (statusword 0x{sw:04X})", node)
        return Fault(FaultKind.STATUSWORD, f"node {node}: drive left OPERATION ENABLED ({state.value}, "
                                           f"statusword 0x{sw:04X})", node)
    return None


class Supervisor:
    """The checks of every cycle (see the module docstring) over ``limits``; keeps what spans cycles.

    State: the positions of the last cycle with usable feedback, the run of cycles with unusable feedback
    and the saturation counts.
    """

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self.saturation = SaturationWatch(limits)
        self.last_q: list[float] | None = None   # positions of the last cycle with usable feedback (rad)
        self.bad_run = 0                         # consecutive cycles with unusable feedback

    def supervise(self, fb: Feedback, alert: Fault | None = None) -> Verdict:
        """This cycle's verdict from the port's first supervision event ``alert`` and its feedback ``fb``."""
        if alert is not None:
            return Stop(alert)
        lim = self.limits
        fault = drive_state_fault(fb, lim.nodes)
        if fault is not None:
            return Stop(fault)
        problem: tuple[str, int | None] | None
        if fb.missing:
            problem = ", ".join(map(str, fb.missing)) + " missing", fb.missing_node()
        elif fb.strain_saturated:
            problem = f"strain gauge (node {lim.gauge_node}) at its ADC's full scale", lim.gauge_node
        else:
            ql = fb.q.tolist()
            fault = lim.velocity_fault(fb.qd.tolist())
            if fault is not None:
                return Stop(fault)
            last = self.last_q
            problem = lim.step_problem(ql, last, self.bad_run + 1) if last is not None else None
            if problem is None:
                self.bad_run = 0
                self.last_q = ql
                fault = lim.position_fault(ql)
                return UPDATE if fault is None else Stop(fault)
        self.bad_run += 1
        what, node = problem
        if self.bad_run >= lim.max_missing_cycles:
            return Stop(Fault(FaultKind.FEEDBACK, f"feedback unusable for {self.bad_run} cycle(s) in a row: {what}",
                              node))
        return Hold(what, node)

    def skipped(self, n: int) -> Stop | None:
        """``n`` SYNCs passed without a cycle of the loop (it came late; the SYNC producer sent the last commands
        again at each): counted as cycles with unusable feedback, a Stop once they reach the allowance."""
        self.bad_run += n
        lim = self.limits
        if self.bad_run >= lim.max_missing_cycles:
            return Stop(Fault(FaultKind.FEEDBACK, f"the loop missed {n} SYNC(s) ({n * lim.period * 1e3:.1f} ms; the "
                                                  f"SYNC producer held the last commands): feedback unusable for "
                                                  f"{self.bad_run} cycle(s) in a row"))
        return None

    def command(self, tau: list[float]) -> Fault | None:
        """The torques (N*m) computed from usable feedback: a SATURATION fault once one has been at its drive's
        limit for too long, else None."""
        return self.saturation.check(tau)
