"""A simulated CiA 402 servo drive in cyclic synchronous torque mode (CST, mode 10).

The power state machine is :mod:`drivers.cia402_states`; the controlword comes in
RPDOs (or SDO writes of 0x6040) and is evaluated when it takes effect (synchronous
RPDO: at the SYNC; event RPDO or SDO: at once).  Per SYNC the drive

1. applies the latched synchronous RPDOs (controlword -> state transition),
2. sets the torque it produces from ``t_k`` on: the target torque 0x6071 in whole
   per-mille, saturated at +/- 0x6072, only in OPERATION ENABLED with mode 10 shown in
   0x6061 (otherwise zero; in QUICK STOP ACTIVE the quick-stop ramp),
3. samples position 0x6064, velocity 0x606C, torque actual 0x6077 (= the torque of 2)
   and builds its statusword 0x6041.

Behaviour worth knowing:

* 0x6060 accepts 0 (no mode) and the modes whose bit is set in 0x6502 (bit ``m - 1``
  for mode ``m``: only CST, bit 9); any other value is refused with SDO abort
  0x06090030.  0x6061 follows at once.
* Quick stop (0x605A): option 0 disables the drive at once (SWITCH ON DISABLED, torque
  off); options 1-3 ramp the torque to zero at ``QUICK_STOP_SLOPE`` per-mille/s, one
  cycle per SYNC, and go to SWITCH ON DISABLED at the SYNC after the torque reached
  zero.  Other option codes are refused (0x06090030).
* Faults: FAULT REACTION ACTIVE switches the torque off and passes to FAULT at once;
  0x603F holds the error code, 0x1001 the error register, and an EMCY with that code
  is sent.  A fault reset (rising edge of controlword bit 7) clears them and sends the
  EMCY "error reset" (0x0000).
* Loss of the master's heartbeat (0x1016): EMCY 0x8130, then per 0x6007: 0 nothing,
  1 fault 0x8130, 2 disable voltage, 3 quick stop.
* Late commands: ``late_rpdo_limit`` synchronous RPDOs in a row outside the sync window
  0x1007 (0 = never; the plant's keyword, default 10) while OPERATION ENABLED -> fault
  0x8250 (EMCY and 0x603F; error register generic + communication).  CiA 301 has no code
  for "RPDO outside the sync window"; 0x8250 "RPDO timeout" is its monitoring code for
  commands that did not come in time (CiA 402 adds none), so that is the one used.  In
  the other states the target torque has no effect and the count only goes on.
* A crashed drive (fault injection) has its power stage off: no torque.
* Statusword extras: bit 9 remote always; bit 12 (CST: following the target torque)
  in OPERATION ENABLED with mode 10; bit 11 (internal limit) while the torque is
  saturated.
"""
from __future__ import annotations

import dataclasses
import math
import threading

import canopen
from canopen.sdo import SdoAbortedError
from canopen.sdo.constants import ABORT_INVALID_VALUE

from drivers.cia402_states import (
    SW_FOLLOWING_COMMAND,
    SW_INTERNAL_LIMIT,
    SW_REMOTE,
    Command,
    State,
    command_of,
    next_state,
    statusword_for,
)
from drivers.objects import MODE_CST, Obj
from fivebar_hil.config import DriveParams
from fivebar_hil.devices import joint_scaling
from fivebar_hil.plant.node import EMCY_ERROR_RESET, EMCY_HEARTBEAT, ERR_COMMUNICATION, ERR_GENERIC, Key, SimulatedNode
from fivebar_hil.plant.sensors import Encoder, TorqueStage

__all__ = ["SimulatedDrive", "QUICK_STOP_SLOPE", "EMCY_RPDO_TIMEOUT"]

#: EMCY / 0x603F code of the late-command fault (CiA 301 "RPDO timeout", see the module docstring)
EMCY_RPDO_TIMEOUT = 0x8250

#: torque slope of the quick-stop ramp (per-mille of rated torque per second): 10 ms from rated torque
QUICK_STOP_SLOPE = 100_000.0

_QUICK_STOP_OPTIONS = (0, 1, 2, 3)
_ABORT_OPTIONS = (0, 1, 2, 3)
_KEY = {name: (getattr(Obj, name), 0) for name in (
    "CONTROLWORD", "STATUSWORD", "MODES_OF_OPERATION", "MODES_DISPLAY", "TARGET_TORQUE", "MAX_TORQUE",
    "RATED_TORQUE", "TORQUE_ACTUAL", "POSITION_ACTUAL", "VELOCITY_ACTUAL", "ERROR_CODE", "QUICK_STOP_OPTION",
    "ABORT_CONNECTION", "SUPPORTED_MODES", "COMM_CYCLE_PERIOD", "SYNC_WINDOW", "PRODUCER_HEARTBEAT")}


class SimulatedDrive(SimulatedNode):
    """One CiA 402 drive (node ``params.node_id``) on the plant's network.

    ``cycle_us``, ``sync_window_us``, ``heartbeat_ms`` are its commissioned 0x1006,
    0x1007, 0x1017; ``serial`` its 0x1018:04.  ``params`` gives the rated torque 0x6076,
    the torque limit 0x6072 and the encoder/gear scaling.
    """

    EDS = "fivebar_drive.eds"

    def __init__(self, params: DriveParams, network: canopen.Network, lock: threading.RLock, *,
                 cycle_us: int, sync_window_us: int, heartbeat_ms: int, serial: int = 0) -> None:
        self.params = params
        self.base_scaling = joint_scaling(params)
        self.scaling = self.base_scaling
        self.encoder = Encoder(self.scaling)
        self.torque_stage = TorqueStage(self.scaling)
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.applied_permille = 0
        self.saturated = False
        self._prev_cw = 0
        self._qs_zero_seen = False
        commissioning = {
            _KEY["COMM_CYCLE_PERIOD"]: int(cycle_us),
            _KEY["SYNC_WINDOW"]: int(sync_window_us),
            _KEY["PRODUCER_HEARTBEAT"]: int(heartbeat_ms),
            (Obj.IDENTITY, 4): int(serial),
            _KEY["MAX_TORQUE"]: int(params.max_torque_permille),
            _KEY["RATED_TORQUE"]: self.base_scaling.rated_torque_mnm,
        }
        super().__init__(params.node_id, network, lock, commissioning)

    # ------------------------------------------------------------------ properties
    @property
    def period(self) -> float:
        """Communication cycle period 0x1006 (s); the configured one when 0x1006 = 0."""
        us = self._comm_read(Obj.COMM_CYCLE_PERIOD)
        return us * 1e-6 if us > 0 else self.commissioning[_KEY["COMM_CYCLE_PERIOD"]] * 1e-6

    @property
    def mode(self) -> int:
        """Mode of operation shown in 0x6061."""
        return self.values[_KEY["MODES_DISPLAY"]]

    @property
    def applied_torque(self) -> float:
        """Joint torque (N*m) produced from the last SYNC on."""
        return self.torque_stage.to_si(self.applied_permille)

    @property
    def in_fault(self) -> bool:
        """FAULT or FAULT REACTION ACTIVE."""
        return self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE)

    @property
    def statusword(self) -> int:
        return self.values[_KEY["STATUSWORD"]]

    def mode_supported(self, mode: int) -> bool:
        """0 (no mode) or a mode whose bit ``mode - 1`` is set in 0x6502."""
        if mode == 0:
            return True
        return 1 <= mode <= 32 and bool(self.values[_KEY["SUPPORTED_MODES"]] >> (mode - 1) & 1)

    # ------------------------------------------------------------------ hooks
    def reset_application(self) -> None:
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.applied_permille = 0
        self.saturated = False
        self._prev_cw = self.values[_KEY["CONTROLWORD"]]
        self._rescale()
        self._set_state(next_state(self.state, Command.NONE))   # initialisation done: SWITCH ON DISABLED

    def check_value(self, key: Key, value: int) -> None:
        if key == _KEY["MODES_OF_OPERATION"] and not self.mode_supported(value):
            raise SdoAbortedError(ABORT_INVALID_VALUE)
        if key == _KEY["QUICK_STOP_OPTION"] and value not in _QUICK_STOP_OPTIONS:
            raise SdoAbortedError(ABORT_INVALID_VALUE)
        if key == _KEY["ABORT_CONNECTION"] and value not in _ABORT_OPTIONS:
            raise SdoAbortedError(ABORT_INVALID_VALUE)
        if key == _KEY["RATED_TORQUE"] and value <= 0:
            raise SdoAbortedError(ABORT_INVALID_VALUE)

    def on_value(self, key: Key, value: int) -> None:
        if key == _KEY["CONTROLWORD"]:
            cmd = command_of(value, self._prev_cw)
            self._prev_cw = value
            self._command(cmd)
        elif key == _KEY["MODES_OF_OPERATION"]:
            self.values[_KEY["MODES_DISPLAY"]] = value
            self._update_statusword()
        elif key == _KEY["RATED_TORQUE"]:
            self._rescale()

    def on_heartbeat_lost(self, node: int) -> None:
        option = self.values[_KEY["ABORT_CONNECTION"]]
        if option == 1:
            self.fault(EMCY_HEARTBEAT)
            return
        self.emcy(EMCY_HEARTBEAT, bytes([node]))
        if option == 2:
            self._command(Command.DISABLE_VOLTAGE)
        elif option == 3:
            self._command(Command.QUICK_STOP)

    def on_late_rpdos(self, in_row: int) -> None:
        if self.state is State.OPERATION_ENABLED:
            self.error_register |= ERR_COMMUNICATION
            self.fault(EMCY_RPDO_TIMEOUT)
            self.counters.late_in_row = 0

    def crash(self) -> None:
        super().crash()
        self.applied_permille, self.saturated = 0, False

    def on_sync(self, timestamp: float) -> None:
        super().on_sync(timestamp)
        s = self.state
        if s is State.QUICK_STOP_ACTIVE:
            if self._qs_zero_seen:
                self._set_state(State.SWITCH_ON_DISABLED)
            else:
                step = max(1, int(math.ceil(QUICK_STOP_SLOPE * self.period)))
                t = self.applied_permille
                self.applied_permille = 0 if abs(t) <= step else t - step if t > 0 else t + step
                self.saturated = False
                self._qs_zero_seen = self.applied_permille == 0
        elif s is State.OPERATION_ENABLED and self.mode == MODE_CST:
            self.applied_permille, self.saturated = self.torque_stage.command(
                self.values[_KEY["TARGET_TORQUE"]], self.values[_KEY["MAX_TORQUE"]])
        else:
            self.applied_permille, self.saturated = 0, False
        self._update_statusword()

    # ------------------------------------------------------------------ cyclic sampling
    def sampled(self, q: float, qd: float) -> dict[tuple[int, int], int]:
        """The encoder's raw values for joint angle ``q`` (rad) and velocity ``qd`` (rad/s): what :meth:`sample`
        stores besides the torque actual."""
        return {_KEY["POSITION_ACTUAL"]: self.encoder.position(q), _KEY["VELOCITY_ACTUAL"]: self.encoder.velocity(qd)}

    def sample(self, q: float, qd: float) -> None:
        """Feedback at the SYNC instant: joint angle ``q`` (rad), velocity ``qd`` (rad/s)."""
        self.set_samples(self.sampled(q, qd))

    def set_samples(self, sampled: dict[tuple[int, int], int]) -> None:
        """The SYNC's encoder values (:meth:`sampled`, possibly taken ahead of it) and its torque actual, stored."""
        v = self.values
        v.update(sampled)
        v[_KEY["TORQUE_ACTUAL"]] = self.applied_permille

    # ------------------------------------------------------------------ faults
    def fault(self, code: int) -> None:
        """Enter FAULT with error code ``code`` (0x603F), torque off, EMCY ``code``."""
        if self.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            return
        self.values[_KEY["ERROR_CODE"]] = code
        reg = ERR_GENERIC | (ERR_COMMUNICATION if code & 0xFF00 == 0x8100 else 0)
        self.error_register |= reg
        self._set_state(State.FAULT_REACTION_ACTIVE)
        self.applied_permille, self.saturated = 0, False
        self._set_state(next_state(State.FAULT_REACTION_ACTIVE, Command.NONE))
        self.emcy(code)

    # ------------------------------------------------------------------ internals
    def _rescale(self) -> None:
        rated = self.values.get(_KEY["RATED_TORQUE"], self.base_scaling.rated_torque_mnm) / 1000.0
        self.scaling = dataclasses.replace(self.base_scaling, rated_torque=rated)
        self.torque_stage = TorqueStage(self.scaling)

    def _command(self, cmd: Command) -> None:
        old = self.state
        if old is State.QUICK_STOP_ACTIVE and cmd is not Command.DISABLE_VOLTAGE:
            return          # options 1-3: the stop runs to its end (no transition 16)
        new = next_state(old, cmd, quick_stop_done=False)
        if new is old:
            return
        if old is State.FAULT:
            self.values[_KEY["ERROR_CODE"]] = 0
            self.error_register = 0
            self._set_state(new)
            self.emcy(EMCY_ERROR_RESET)
            return
        if new is State.QUICK_STOP_ACTIVE:
            self._qs_zero_seen = False
            if self.values[_KEY["QUICK_STOP_OPTION"]] == 0:
                new = State.SWITCH_ON_DISABLED
        if new is not State.OPERATION_ENABLED and new is not State.QUICK_STOP_ACTIVE:
            self.applied_permille, self.saturated = 0, False
        self._set_state(new)

    def _set_state(self, state: State) -> None:
        self.state = state
        self._update_statusword()

    def _update_statusword(self) -> None:
        extra = SW_REMOTE
        if self.state is State.OPERATION_ENABLED and self.mode == MODE_CST:
            extra |= SW_FOLLOWING_COMMAND
        if self.saturated:
            extra |= SW_INTERNAL_LIMIT
        self.values[_KEY["STATUSWORD"]] = statusword_for(self.state, extra)
