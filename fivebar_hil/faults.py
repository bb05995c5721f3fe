"""Why a run stops: the kind of a fault (typed, never read back from a message) and the fault itself.

Every stop reason of the cycle -- the supervisor's checks, the controller host's refusals, a port's
supervision events (heartbeats, EMCY, the bus) -- is a :class:`Fault` whose :class:`FaultKind` is set
where the fault is found.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum


class FaultKind(StrEnum):
    """Why the master stopped the robot (the values are the names in ``summary.json`` and ``--json``)."""

    HEARTBEAT = "heartbeat"          #: a device's heartbeat lost
    RESET = "reset"                  #: a device's boot-up message (it reset)
    NMT = "nmt"                      #: a device left NMT OPERATIONAL
    EMCY = "emcy"                    #: an EMCY other than an error reset
    STATUSWORD = "statusword"        #: a drive in FAULT or out of OPERATION ENABLED
    FEEDBACK = "feedback"            #: feedback unusable (TPDOs missing, gauge saturated, encoder glitch)
    BUS = "bus"                      #: error frames, bus-off, a frame the bus refused
    ESTIMATE = "estimate"            #: the estimate not finite or diverged
    COMMAND = "command"              #: a measurement or torque not finite (the control law's checks)
    LIMIT = "limit"                  #: a joint position or speed out of bounds
    SATURATION = "saturation"        #: torque at a drive's limit too long
    SIGNAL = "signal"                #: SIGINT, SIGTERM
    DEVICE = "device"                #: a drive's CiA 402 transition timed out
    EXCEPTION = "exception"          #: an error in the loop
    STARTUP = "start-up"             #: the start-up failed
    SAFE_STOP = "safe-stop"          #: the safe stop could not confirm a drive
    SUPERVISION = "supervision"      #: any other supervision event


@dataclass(frozen=True)
class Fault:
    """A reason to stop the robot, as the master saw it.

    ``kind``: a :class:`FaultKind` (its value given as a string is taken too;
    an unknown one is a ``ValueError``).
    ``detail``: one line naming the node (and for an EMCY the code and its CiA
    301/402 meaning).  ``t``: the run clock (s) of the cycle it was acted on.
    """

    kind: FaultKind
    detail: str
    node: int | None = None
    code: int | None = None
    meaning: str | None = None
    t: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.kind, FaultKind):
            object.__setattr__(self, "kind", FaultKind(self.kind))

    def as_dict(self) -> dict:
        d = {"source": "master", "kind": self.kind.value, "node": self.node, "t": self.t, "detail": self.detail}
        if self.code is not None:
            d["code"] = f"0x{self.code:04X}"
            d["meaning"] = self.meaning
        return d


class HardwareFault(Exception):
    """The hardware cannot carry on (the bus refused a frame): ``fault`` says why."""

    def __init__(self, fault: Fault):
        self.fault = fault
        super().__init__(fault.detail)


def at(fault: Fault, t: float) -> Fault:
    """``fault`` stamped with the run clock ``t`` (s) unless it carries its own time."""
    return fault if fault.t is not None else replace(fault, t=t)
