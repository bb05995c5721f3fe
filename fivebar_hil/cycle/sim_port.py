"""The bus-less port: the plant's mechanics and sensor models behind the drivers' PDO codecs, in one thread.

:class:`SimulatedHardware` is what a lockstep run on the embedded plant composes, minus the bus and the
CANopen protocol: the plant's mechanics (:func:`~fivebar_hil.plant.physics.make_mechanics`) and sensor models
(:mod:`fivebar_hil.plant.sensors`: encoder and torque quantisation, the seeded gauge), the drives' torque stage
and holding brakes, and the drivers' PDO codecs and unit scaling (:class:`drivers.cyclic_io.CyclicIO` encodes
the RPDOs and decodes the TPDOs, built from the PDO layout the start-up configures).  The order of work per
SYNC is the plant simulator's:

1. :meth:`~SimulatedHardware.sync`: the drives apply the target torque latched from the RPDO sent after the
   previous SYNC (only in OPERATION ENABLED; a disabled drive's brake holds its joint);
2. :meth:`~SimulatedHardware.read`: the sensors sample the state at the SYNC (one gauge noise draw per SYNC, from
   the SYNC that starts the power sequence on, as the gauge node does) and the TPDO bytes are decoded;
3. the loop's supervisor and controller;
4. :meth:`~SimulatedHardware.write`: the RPDO bytes are encoded, the drives latch their targets, the mechanics
   integrate one period with the torques of 1.

The lockstep start-up is reproduced SYNC by SYNC (:meth:`~SimulatedHardware.start`): with the compact PDO
layout the statusword is an event-driven TPDO spaced by its inhibit time, ``m`` SYNCs (:func:`startup_syncs`):
the drives report at SYNC 1, 1 + m, 1 + 2m and 1 + 3m, are enabled from SYNC 2 + 2m, and the loop starts after
SYNC 1 + 3m (m = 1 gives the classic layout's 4); the master sends the holding torque of the last feedback
meanwhile.  What only the bus has (timing, the safe stop, faults on the bus) is not here.
"""
from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from drivers.cia402_states import State, statusword_for
from drivers.cyclic_io import CyclicIO, Feedback
from fivebar_hil.config import RobotConfig, TpdoLayout
from fivebar_hil.cycle.codecs import cyclic_io_for, torque_fields
from fivebar_hil.cycle.port import HardwarePort, RunMode
from fivebar_hil.devices import gauge_scaling, joint_scaling
from fivebar_hil.errors import UserError
from fivebar_hil.faults import Fault, FaultKind, HardwareFault
from fivebar_hil.plant.events import TipChange, TipSchedule, check_changes
from fivebar_hil.plant.physics import make_mechanics
from fivebar_hil.plant.sensors import Encoder, StrainGauge, TorqueStage

#: a drive's TPDO fields the plant fills: index into (statusword, position, velocity, torque actual)
_DRIVE_VALUE = {(0x6041, 0): 0, (0x6064, 0): 1, (0x606C, 0): 2, (0x6077, 0): 3}
#: the gauge's: index into (strain counts,)
_GAUGE_VALUE = {(0x6401, 1): 0}
#: the controlword the master sends in the loop's cycles (its value does not reach the physics)
_CW_ENABLE = 0x000F


def startup_syncs(cfg: RobotConfig) -> tuple[int, int]:
    """(SYNCs of the lockstep start-up before the loop's first cycle, first SYNC with the drives enabled)."""
    b = cfg.bus
    m = 1
    if b.tpdo_layout is TpdoLayout.COMPACT:
        m = max(1, math.ceil(b.statusword_inhibit_us * 1e-6 / b.period - 1e-9))
    return 1 + 3 * m, 2 + 2 * m


class SimTruth(NamedTuple):
    """The simulated plant's state after its last step (the state the next SYNC samples), SI."""

    q: list[float]            # joint angles (rad)
    tip_deflection: float     # m
    torque: list[float]       # joint torques applied over the last step (N*m)
    syncs: int                # SYNCs processed


class SimulatedHardware(HardwarePort):
    """The plant of description ``plant`` behind the PDO codecs of ``cfg`` (the controller's), without a bus.

    ``seed``: the gauge noise's; the plant runs on the controller's bus settings (rate, PDO layout).
    """

    clock = False

    def __init__(self, cfg: RobotConfig, plant: RobotConfig, seed: int, mode: RunMode | None = None,
                 tip_changes: Sequence[TipChange] = ()):
        self.mode = mode or RunMode()
        #: the tip body's changes (:mod:`fivebar_hil.plant.events`), on the run clock
        self.tips = TipSchedule(check_changes(plant, tip_changes))
        self.cfg = cfg
        self.period = cfg.bus.period
        n = self.n = cfg.n_joints
        self.io = io = cyclic_io_for(cfg)
        self.mech = make_mechanics(plant)
        self._gauge = StrainGauge(gauge_scaling(plant.gauge), plant.gauge.noise_std, np.random.default_rng(seed))
        enc = [Encoder(joint_scaling(d)) for d in plant.drives[:n]]
        stage = [TorqueStage(joint_scaling(d)) for d in plant.drives[:n]]
        self._limit_pm = [d.max_torque_permille for d in plant.drives[:n]]
        self._brakes = [i for i, j in enumerate(plant.joints[:n]) if j.brake]
        self._pos_of = [e.position for e in enc]
        self._vel_of = [e.velocity for e in enc]
        self._to_si = [st.to_si for st in stage]
        self._commands = [st.command for st in stage]
        self._packers = _packers(io)
        tx = io.tx_cob_ids
        # per drive: (index in io.encode's payloads, decoder, position of the target torque) of its torque RPDO
        self._rx_targets = [(tx.index(f.cob_id), f.codec.struct.unpack, f.codec.value_slots[f.position])
                            for f in torque_fields(io)]
        self._loop_start, self._enable_sync = startup_syncs(cfg)
        self._sw_on = statusword_for(State.OPERATION_ENABLED)
        self._sw_off = statusword_for(State.SWITCH_ON_DISABLED)
        self._cws = [_CW_ENABLE] * n
        self._target = [0] * n
        self._applied = [0] * n
        self._tau = [0.0] * n              # N*m applied over the current step
        self._got = [True] * len(io.frames)
        self._rx = [math.nan] * len(io.frames)
        self._syncs = 0
        self._enabled = False
        self._start_tau: np.ndarray | None = None

    @property
    def syncs_sent(self) -> int:
        return self._syncs

    @property
    def loop_start_sync(self) -> int:
        """SYNCs of the start-up before the loop's first cycle (``run.json``'s ``loop_start_sync``)."""
        return self._loop_start

    def start(self, holding_torque: Callable[[np.ndarray], np.ndarray]) -> None:
        """The lockstep start-up's SYNCs: the power sequence with the holding torque of the last feedback."""
        last: Feedback | None = None
        zero = np.zeros(self.n)
        while self._syncs < self._loop_start:
            self.sync()
            fb = self.read(math.nan)
            tau = zero
            if last is not None:
                q = np.asarray(last.q, dtype=float)
                tau = holding_torque(q) if np.all(np.isfinite(q)) else zero
            last = fb
            self.write(tau)
            self._start_tau = np.array(tau, dtype=float)

    def start_torque(self) -> np.ndarray | None:
        """The holding torque (N*m) the start-up's last SYNC sent (None before :meth:`start`)."""
        return None if self._start_tau is None else self._start_tau.copy()

    def sync(self) -> float:
        self._syncs += 1
        self._enabled = enabled = self._syncs >= self._enable_sync
        n, applied = self.n, self._applied
        if enabled:
            target, commands, lim = self._target, self._commands, self._limit_pm
            for j in range(n):
                applied[j] = commands[j](target[j], lim[j])[0]
        to_si = self._to_si
        self._tau = [to_si[j](applied[j]) for j in range(n)]
        return math.nan

    def read(self, deadline: float) -> Feedback:
        mech = self.mech
        x = mech.state_list
        counts = self._gauge.sample(mech.strain_of(x))
        sw = self._sw_on if self._enabled else self._sw_off
        N = mech.n
        pos_of, vel_of, applied = self._pos_of, self._vel_of, self._applied
        payloads = []
        for pack, j, fields in self._packers:
            vals = (counts,) if j < 0 else (sw, pos_of[j](x[j]), vel_of[j](x[N + j]), applied[j])
            payloads.append(pack(*[vals[i] for i in fields]))
        return self.io.decode(self._got, payloads, self._rx)

    def write(self, tau: np.ndarray) -> float:
        sent = self.io.encode(tau, self._cws)
        target = self._target
        for j, (i, decode, pos) in enumerate(self._rx_targets):
            target[j] = decode(sent[i])[pos]
        t = self._tau + [0.0] * (3 - self.n)
        if self.tips:
            self.mech = self.tips.apply(self.mech)
        if not self.mech.advance(t[0], t[1], t[2], self.period, () if self._enabled else self._brakes):
            raise HardwareFault(Fault(FaultKind.EXCEPTION, "the plant's mechanics diverged",
                                      t=round(self._syncs * self.period, 9)))
        return math.nan

    def truth(self) -> SimTruth:
        mech = self.mech
        x = mech.state_list
        return SimTruth(x[:self.n], mech.tip_of(x), self._tau, self._syncs)


def _packers(io: CyclicIO) -> list[tuple]:
    """Per cyclic TPDO: its packer, its joint (-1: the gauge) and, per field, which of the node's values it
    carries; a one-line UserError for a field the plant's sensors do not fill."""
    packers = []
    for codec, j in io.frame_owners():
        fills = _GAUGE_VALUE if j < 0 else _DRIVE_VALUE
        other = [f"0x{i:04X}:{sub:02X}" for i, sub in codec.keys if (i, sub) not in fills]
        if other:
            raise UserError(f"{codec.spec.name} (COB-ID 0x{codec.spec.cob_id:03X}) maps {', '.join(other)}: the "
                            "bus-less simulation fills only " + ("the strain 0x6401:01" if j < 0 else
                            "statusword, position, velocity and torque actual") + " (run it on the CAN stack)")
        packers.append((codec.packer, j, tuple(fills[kk] for kk in codec.keys)))
    return packers
