"""Changes of the plant's tip body during a run, as data: a part gripped or released.

``--event payload:mass=KG[:inertia=KGM2]:at=T`` (repeatable, beside ``--fault``): from the first step of the
mechanics that starts at or after ``T`` s on the run clock (the faults' clock: SYNC ``k`` samples the state of
time ``(k - 1) P``), the tip body has mass ``KG`` kg (and rotary inertia ``KGM2`` kg*m^2 about the bending axis;
default: unchanged).  ``--pick-mass KG``: the pick-and-place grips a part of that mass at its start pose and
releases it at its place pose (:func:`controllers.trajectory.pick_and_place`'s ``payload_events``, on top of the
plant's own tip body; their times are the trajectory's, on the run clock from the loop's first cycle).  The
controller is told nothing.

The state is carried across a change by :func:`fivebar_hil.model.payload.map_payload_change` (the deflection
projected onto the new modes; a grip conserves the momentum of structure and part, a release keeps the
velocities).  The 5-bar only: the single-link rig's tip is not a gripper.
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from fivebar_hil.config import RobotConfig, RobotKind
from fivebar_hil.errors import UserError

#: the event kinds of ``--event``
KINDS = ("payload",)


@dataclass(frozen=True)
class TipChange:
    """From run time ``t`` (s) on, the tip body has ``mass`` (kg) and ``inertia`` (kg*m^2; None: unchanged)."""

    t: float
    mass: float
    inertia: float | None = None
    #: where it comes from (the spec, or ``pick``/``place``), for messages and the run record
    source: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"t": self.t, "mass": self.mass, "inertia": self.inertia, "source": self.source}

    def spec(self) -> str:
        """The ``--event`` text of this change."""
        inertia = "" if self.inertia is None else f":inertia={self.inertia!r}"
        return f"payload:mass={self.mass!r}{inertia}:at={self.t!r}"


def _number(spec: str, key: str, text: str, minimum: float) -> float:
    try:
        v = float(text)
    except ValueError:
        raise UserError(f"--event {spec!r}: {key}={text!r} is not a number") from None
    if not math.isfinite(v) or v < minimum:
        raise UserError(f"--event {spec!r}: {key}={text!r} must be a finite number >= {minimum:g}")
    return v


def parse_event(spec: str) -> TipChange:
    """``payload:mass=KG[:inertia=KGM2]:at=T`` as a :class:`TipChange`; a one-line UserError naming what is wrong."""
    if not isinstance(spec, str) or not spec.strip():
        raise UserError(f"--event {spec!r}: expected payload:mass=KG:at=S")
    kind, *parts = spec.strip().split(":")
    if kind not in KINDS:
        raise UserError(f"--event {spec!r}: unknown kind {kind!r} (kinds: {', '.join(KINDS)})")
    values: dict[str, float] = {}
    for part in parts:
        key, eq, text = part.partition("=")
        if not eq or not key:
            raise UserError(f"--event {spec!r}: {part!r} is not key=value")
        if key not in ("mass", "inertia", "at"):
            raise UserError(f"--event {spec!r}: unknown key {key!r} (keys: mass, inertia, at)")
        if key in values:
            raise UserError(f"--event {spec!r}: {key} given twice")
        values[key] = _number(spec, key, text, 0.0)
    missing = [k for k in ("mass", "at") if k not in values]
    if missing:
        raise UserError(f"--event {spec!r}: {' and '.join(missing)} required (payload:mass=KG:at=S)")
    return TipChange(values["at"], values["mass"], values.get("inertia"), spec.strip())


def parse_events(specs: Iterable[str] | None) -> tuple[TipChange, ...]:
    """Every spec of a repeated ``--event`` (None: none), in order."""
    return tuple(parse_event(s) for s in (specs or ()))


def pick_changes(plant: RobotConfig, trajectory: Any, offset: float = 0.0) -> list[TipChange]:
    """The tip body along a trajectory's ``payload_events`` (a part gripped and released), on top of the plant's
    own; times shifted by ``offset`` s (trajectory time -> run clock)."""
    m, j = plant.beam.payload_mass, plant.beam.payload_inertia
    out = []
    for ev in getattr(trajectory, "payload_events", ()):
        m, j = m + ev.mass, j + ev.inertia
        out.append(TipChange(round(ev.t + offset, 12), max(round(m, 12), 0.0), max(round(j, 15), 0.0),
                             "pick" if ev.mass > 0 else "place"))
    return out


def pick_and_place_changes(cfg: RobotConfig, plant: RobotConfig, trajectory: str, pick_mass: float,
                           offset: float) -> list[TipChange]:
    """``--pick-mass``: the part the default pick-and-place of ``cfg`` (the controller's description) grips at its
    start pose and releases at its place pose, on ``plant``'s own tip body; the times on the run clock (the
    trajectory's plus ``offset`` s, the start-up before the loop's first cycle)."""
    from controllers.trajectory import named_trajectory

    if isinstance(pick_mass, bool) or not isinstance(pick_mass, (int, float)) or not math.isfinite(pick_mass) \
            or pick_mass < 0:
        raise UserError(f"--pick-mass {pick_mass!r}: must be a mass in kg >= 0")
    if not pick_mass:
        return []
    if trajectory.strip().lower().replace("_", "-") != "pick-and-place":
        raise UserError(f"--pick-mass goes with the pick-and-place trajectory (not {trajectory!r}): it grips the "
                        "part at the start pose and releases it at the place pose")
    traj = named_trajectory("pick-and-place", cfg, pick_mass=float(pick_mass))
    return pick_changes(plant, traj, offset)


def check_changes(plant: RobotConfig, changes: Sequence[TipChange]) -> tuple[TipChange, ...]:
    """The run's changes in time order; a UserError for a robot without a gripper or a negative tip body."""
    if changes and plant.kind is not RobotKind.FIVEBAR:
        raise UserError(f"--event payload / --pick-mass: the tip body changes on the 5-bar only (robot "
                        f"{plant.name!r} is a {plant.kind.value})")
    for c in changes:
        if c.mass < 0 or (c.inertia is not None and c.inertia < 0):
            raise UserError(f"payload change {c.source or c}: the tip body's mass and inertia must be >= 0")
    return tuple(sorted(changes, key=lambda c: c.t))


class TipSchedule:
    """The run's tip changes, applied to the mechanics at the first step that starts at or after each time.

    :meth:`apply` returns the mechanics to step on (a new object when the tip body changed);
    :attr:`applied` lists what happened (``{"t", "mass", "inertia", "source"}``, ``t`` the step's start).
    """

    def __init__(self, changes: Sequence[TipChange] = ()):
        self.pending = sorted(changes, key=lambda c: c.t)
        self.applied: list[dict[str, Any]] = []

    def __bool__(self) -> bool:
        return bool(self.pending)

    def apply(self, mech: Any) -> Any:
        """The mechanics with every change due at ``mech.t`` made (``mech`` itself when none is due)."""
        pending = self.pending
        while pending and pending[0].t <= mech.t + 1e-9:
            c = pending.pop(0)
            inertia = mech.cfg.beam.payload_inertia if c.inertia is None else c.inertia
            mech = mech.with_tip(c.mass, inertia)
            self.applied.append({**c.as_dict(), "t": round(mech.t, 9), "inertia": inertia})
        return mech
