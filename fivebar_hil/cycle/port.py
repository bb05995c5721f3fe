"""The hardware port of the cycle: what the loop needs of whatever it runs on, and how it runs.

One read -> update -> write cycle per period, as ros2_control's hardware interface has it: the loop calls
:meth:`HardwarePort.sync` (the cycle's SYNC), :meth:`~HardwarePort.read` (the cycle's feedback, decoded to SI
by the drivers), :meth:`~HardwarePort.alert` (the first supervision event since the last cycle) and, once the
controller has computed, :meth:`~HardwarePort.write` (the torques).  Three ports implement it:

* :class:`fivebar_hil.cycle.canopen_port.CanopenHardware`: the CANopen master's drives and gauge on a bus;
* :class:`fivebar_hil.cycle.sim_port.SimulatedHardware`: the plant's mechanics and sensor models, the drives'
  torque stage and the drivers' PDO codecs, without a bus (sweeps);
* :class:`fivebar_hil.cycle.replay_port.ReplayHardware`: the frames of a recorded ``can.log``.

Like python-can's ``BusABC``, the optional parts have defaults here, so the loop never probes a port.
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers.cyclic_io import Feedback
from fivebar_hil.cycle.supervisor import MAX_MISSING_CYCLES
from fivebar_hil.faults import Fault


@dataclass(frozen=True)
class RunMode:
    """How a run goes, decided once: paced by the wall clock (``realtime``) or in lockstep, and its allowances.

    * lockstep (the embedded plant, default): the next SYNC goes out as soon as the cycle's commands are sent;
      the plant advances one period per SYNC, so the run is deterministic for a seed;
    * real time (``--realtime`` or an external bus): SYNC k is due at t0 + k*P on the wall clock.

    ``max_missing_cycles``: consecutive cycles with unusable feedback, the last of which stops the run.
    """

    realtime: bool = False
    max_missing_cycles: int = MAX_MISSING_CYCLES

    @property
    def lockstep(self) -> bool:
        return not self.realtime


class Truth(Protocol):
    """A simulated plant's true state after its last step (the state the next SYNC samples), SI."""

    @property
    def q(self) -> Sequence[float]: ...             # joint angles (rad), joint order

    @property
    def tip_deflection(self) -> float: ...          # m

    @property
    def torque(self) -> Sequence[float]: ...        # joint torques applied over the last step (N*m)

    @property
    def syncs(self) -> int: ...                     # SYNCs the plant has processed


class HardwarePort(ABC):
    """What the loop runs on (see the module docstring).  ``mode``: the run's :class:`RunMode`; ``clock``: the
    port's cycles take the machine's time (the loop's timing columns are measured; False for a port that
    computes its plant or reads a log: they stay empty, and the records are the same every time)."""

    mode: RunMode
    clock: bool = True

    @property
    @abstractmethod
    def syncs_sent(self) -> int:
        """SYNCs sent since the start-up began (the run clock counts them: SYNC s at (s - 1) * P)."""

    @abstractmethod
    def sync(self) -> float:
        """Send the cycle's SYNC; its time (monotonic s, NaN where there is no clock)."""

    @abstractmethod
    def read(self, deadline: float) -> Feedback:
        """The cycle's feedback, waiting at most until ``deadline`` (monotonic s) for its frames."""

    @abstractmethod
    def write(self, tau: np.ndarray) -> float:
        """Send the torques (N*m, joint order); the time the last command left (monotonic s, NaN without a clock).

        Raises :class:`~fivebar_hil.faults.HardwareFault` when the hardware cannot carry on."""

    def alert(self) -> Fault | None:
        """The first supervision event (heartbeat, NMT, EMCY, the bus) since the last call, as a Fault."""
        return None

    def start_torque(self) -> np.ndarray | None:
        """The torques (N*m, joint order) the start-up last commanded: what the drives act on when the loop's
        first cycle begins, and so what a cycle without usable feedback holds before the loop has commanded its
        own.  None where no start-up sent any (zero is held then)."""
        return None

    def truth(self) -> Truth | None:
        """A simulated plant's true state (for the run's records), None for real hardware."""
        return None

    def begin_cycles(self) -> None:  # noqa: B027 - an optional hook: by default nothing to do
        """The loop's cycles start (the loop's thread takes the bus over)."""

    def end_cycles(self) -> None:  # noqa: B027 - an optional hook: by default nothing to do
        """The loop's cycles have ended (before the safe stop)."""

    def serve(self, until: float) -> None:
        """Between real-time cycles: serve the hardware until ``until`` (monotonic s); default: sleep."""
        rest = until - time.monotonic()
        if rest > 0:
            time.sleep(rest)

    def end_cycle(self) -> None:  # noqa: B027 - an optional hook: by default nothing to do
        """After a lockstep cycle's commands (there is no time between cycles): hand its frames to the trace."""

    def sync_slot(self) -> float | None:
        """When a SYNC producer of the port's own sends the SYNCs (real time): the slot (monotonic s) the SYNC
        :meth:`sync` last returned was due in, on the producer's schedule; None when :meth:`sync` sends the SYNC
        itself.  The loop then follows that schedule, and a SYNC it came too late for (:attr:`syncs_sent` ahead
        of its cycles) is a cycle the producer held the last commands for."""
        return None
