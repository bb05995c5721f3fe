"""The plant simulator: the robot's drives and strain-gauge node as CANopen slaves on one bus.

:class:`PlantSimulator` puts one :class:`~.drive.SimulatedDrive` per joint (5-bar:
nodes 1-3; single link: node 1) and the :class:`~.gauge.SimulatedGauge` (node 4) on a
``canopen.Network`` over the given python-can bus, and steps the mechanics
(:mod:`.physics`) in lockstep with SYNC.  On SYNC k (COB-ID 0x080, length 0 or 1):

1. every node applies its latched synchronous RPDOs; each drive sets the torque it
   produces from ``t_k`` on (:mod:`.drive`);
2. the sensors are sampled at the state of time ``t_k`` (encoders, torque actual, the
   gauge with its seeded noise) and the TPDOs due are sent -- at once, node by node (the
   master takes a node's frames off the bus while the next node's are encoded), or held
   ``tpdo_delay_us`` after the SYNC was received by a dedicated sender thread, which
   waits in ``time.sleep`` and yields the interpreter while it waits (``sleep(0)``), so
   the SYNC handler goes on with step 3 and SDO requests keep being served;
3. the mechanics integrate from ``t_k`` to ``t_k + P`` with those torques,
   ``P`` = 0x1006 of the first drive (``1e6 / cfg.bus.rate_hz`` us by default) --
   not at once: the step is *pending* until the master's synchronous RPDO of the cycle
   arrives (the master has sent its commands: the integration no longer competes with
   its compute when the plant shares its interpreter), or the next SYNC comes, or
   someone reads the state (:meth:`PlantSimulator.truth`), whichever is first.  The
   torques and the brakes of the step are those of SYNC ``k`` either way, so the result
   does not depend on when it is computed.

Encoded ahead (not in lockstep, without faults and TPDO delay): once a step is integrated, the
state at the next SYNC is known, so the sensors are sampled for it then (the gauge's noise drawn
then: one conversion per SYNC either way) and every TPDO sent at every SYNC that maps only those
samples (position and velocity actual; the strain) is encoded.  The next SYNC sends these
before anything else, drives first, then runs steps 1-2 for the rest (statuswords,
event-driven TPDOs); a node whose NMT state or PDO mapping changed meanwhile gets its frames
encoded at the SYNC as above.  The frames' content is the same either way; only a SYNC's
statusword or event-driven TPDOs now follow its sampled ones.

So a run is deterministic for a given seed and goes as fast as the master sends SYNCs.
The harness (running the plant in its own process, on a ``virtual`` bus) reads the true
state with :meth:`PlantSimulator.truth`; :meth:`PlantSimulator.counters` gives the
statistics.  A thread supervises the heartbeats the nodes consume (0x1016) every 5 ms, on the
frames' arrival times (:meth:`PlantSimulator._supervise`).

``lockstep=True`` (the embedded plant of a lockstep run, whose master counts SYNCs
too): from the first SYNC on, the nodes produce their heartbeats on the SYNC count
and supervise the ones they consume on the run clock, checked at every SYNC -- no
wall-clock timer is left in the plant, so a busy machine changes no outcome.
Before the first SYNC (the master's start-up) heartbeats are timed as usual, and
nothing is supervised: the run clock stands still.

Frames from one simulated node are not delivered to the other simulated nodes (they
share one bus handle); the harness's devices only ever talk to the master.

Faults (:mod:`.faults`, ``faults=``) are applied by a :class:`~.faults.FaultInjector`
on the run clock ``t`` of each SYNC (the SYNCs processed before it times the period:
the mechanics time); :meth:`PlantSimulator.injected` lists them as they happened.
Drives fault after ``late_rpdo_limit`` late RPDOs in a row (:mod:`.drive`).
Changes of the tip body (:mod:`.events`, ``tip_changes=``: a part gripped or released) are made at the
first step that starts at or after their time on the same clock; :attr:`PlantSimulator.tips` lists them.
"""
from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import can
import canopen
import numpy as np

from drivers.cia402_states import State
from drivers.objects import SYNC_COB_ID
from fivebar_hil.config import RobotConfig
from fivebar_hil.plant.drive import SimulatedDrive
from fivebar_hil.plant.events import TipChange, TipSchedule, check_changes
from fivebar_hil.plant.faults import FaultInjector, FaultSpec, check_targets
from fivebar_hil.plant.gauge import COUNTS, SimulatedGauge
from fivebar_hil.plant.guard import GuardedListener, WatchedReceive
from fivebar_hil.plant.node import SimulatedNode, counters_sum
from fivebar_hil.plant.physics import make_mechanics

log = logging.getLogger(__name__)

__all__ = ["PlantSimulator", "PlantTruth", "PlantCounters", "EMCY_SIMULATION_DIVERGED"]

#: drive states in which the holding brake is released (CiA 402: the drive controls the motor)
_BRAKE_RELEASED = (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
#: EMCY / 0x603F code of the drives when the mechanics' state stops being finite
EMCY_SIMULATION_DIVERGED = 0x6100
#: longest wait of the receive thread in one call (s): bounds how long stop() takes
NOTIFIER_CYCLE = 0.05
#: heartbeat supervision period (s)
SUPERVISION_PERIOD = 0.005
#: a supervision wake-up later than this (s) means the process stalled: the wall clock is not trusted again
#: before this long
STALL_GUARD_S = 0.05
#: the TPDO sender sleeps until this long (s) before the deadline, then yields in a loop
_SPIN_MARGIN = 0.0005
#: default number of late synchronous RPDOs in a row after which a drive faults
LATE_RPDO_LIMIT = 10


@dataclass(frozen=True)
class PlantTruth:
    """The true state of the plant at the last SYNC's instant ``t`` (SI).

    ``q``, ``qd``: joint angles (rad) and velocities (rad/s) at ``t`` (after the step of
    the last SYNC: the state the next SYNC will sample); ``tip_deflection`` (m);
    ``strain``: noise-free surface strain at the gauge; ``torque``: the joint torques
    (N*m) applied over the last cycle; ``syncs``: SYNCs processed.
    """

    t: float
    q: np.ndarray
    qd: np.ndarray
    tip_deflection: float
    strain: float
    torque: np.ndarray
    syncs: int


@dataclass(frozen=True)
class PlantCounters:
    """Statistics since start (counts; summed over the nodes where per node)."""

    syncs: int
    frames: int
    ignored_frames: int
    unhandled_frames: int
    bad_frames: int
    callback_errors: int
    receive_errors: int
    send_errors: int
    rpdos: int
    late_rpdos: int
    tpdos: int
    emcys: int
    bootups: int
    heartbeat_losses: int

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def summary(self) -> str:
        """``key=value`` pairs on one line (stable keys: parsed by tests)."""
        return " ".join(f"{k}={v}" for k, v in asdict(self).items())


@dataclass
class _Prepared:
    """What was sampled and encoded for the next SYNC once its state was known (see the module docstring)."""

    #: node id -> its TPDOs that map only samples, ``(pdo, cob_id, data)`` (:meth:`SimulatedNode.sampled_tpdos`)
    frames: dict[int, list]
    #: node id -> the same frames as messages, ready to send
    messages: dict[int, list[can.Message]]
    #: drive node id -> its encoder values (:meth:`SimulatedDrive.sampled`)
    samples: dict[int, dict[tuple[int, int], int]]
    #: the gauge's conversion (ADC counts), its noise drawn then
    counts: int


def _messages(frames: Iterable[tuple[int, bytes]]) -> list[can.Message]:
    """``(cob_id, data)`` frames (11-bit identifiers) as messages."""
    return [can.Message(arbitration_id=cob, is_extended_id=False, data=data, check=False) for cob, data in frames]


def _checked_options(cfg: RobotConfig, seed: int, tpdo_delay_us: float, faults: Iterable[FaultSpec],
                     late_rpdo_limit: int) -> tuple[FaultSpec, ...]:
    """The plant's options checked (ValueError / TypeError, one line): ``tpdo_delay_us`` finite >= 0 (us), ``seed``
    and ``late_rpdo_limit`` integers >= 0, ``faults`` FaultSpec objects; returns the faults checked against the
    robot (:func:`~.faults.check_targets`)."""
    if not (isinstance(tpdo_delay_us, (int, float)) and math.isfinite(tpdo_delay_us) and tpdo_delay_us >= 0):
        raise ValueError(f"tpdo_delay_us must be a finite number >= 0 (us), got {tpdo_delay_us!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be an integer >= 0, got {seed!r}")
    if isinstance(late_rpdo_limit, bool) or not isinstance(late_rpdo_limit, int) or late_rpdo_limit < 0:
        raise ValueError(f"late_rpdo_limit must be an integer >= 0 (0 = never), got {late_rpdo_limit!r}")
    for f in faults:
        if not isinstance(f, FaultSpec):
            raise TypeError(f"faults must be FaultSpec objects (parse_faults), got {f!r}")
    return tuple(check_targets(f, cfg) for f in faults)


class PlantSimulator:
    """The simulated robot on ``bus`` (a python-can bus the caller owns and shuts down).

    ``cfg``: the robot description; ``seed``: seeds the gauge noise (and the faults' random
    draws); ``tpdo_delay_us``: hold the TPDOs this long after each SYNC (us, >= 0);
    ``faults``: the run's faults (:func:`~.faults.parse_faults`; a node not in the robot is a
    :class:`~fivebar_hil.errors.UserError`); ``late_rpdo_limit``: late synchronous RPDOs in a
    row after which an enabled drive faults with 0x8250 (0 = never); ``lockstep``: heartbeats on the
    SYNC count and the run clock (see the module docstring).
    """

    #: called with the true state at the first SYNC of every ``watch_period`` s of the run clock, once the SYNC's
    #: TPDOs are out (the plant's live view: it must only take the state, never wait)
    watch: Callable[[PlantTruth], None] | None = None
    watch_period = 0.0
    _watch_next = 0.0

    def __init__(self, bus: can.BusABC, cfg: RobotConfig, seed: int = 0, tpdo_delay_us: float = 0.0, *,
                 faults: tuple[FaultSpec, ...] | list[FaultSpec] = (),
                 late_rpdo_limit: int = LATE_RPDO_LIMIT, lockstep: bool = False,
                 tip_changes: Sequence[TipChange] = ()) -> None:
        faults = _checked_options(cfg, seed, tpdo_delay_us, faults, late_rpdo_limit)
        #: the tip body's changes (:mod:`.events`: a part gripped or released), on the run clock
        self.tips = TipSchedule(check_changes(cfg, tip_changes))
        self.cfg = cfg
        self.bus = bus
        self.seed = seed
        self.tpdo_delay = tpdo_delay_us * 1e-6
        self.lock = threading.RLock()
        self.network = canopen.Network(bus)
        self.network.NOTIFIER_CYCLE = NOTIFIER_CYCLE
        self._receiver = WatchedReceive(bus)
        self.listener = GuardedListener(self.network, self.lock, self._receiver)
        listeners: list[Any] = [self.listener]
        self.network.listeners = listeners
        self.rng = np.random.default_rng(seed)
        self.mechanics = make_mechanics(cfg)
        self._make_nodes(cfg, late_rpdo_limit)
        #: (joint 0-based, its drive) of the joints with a holding brake
        self._braked = tuple((i, d) for i, (d, j) in enumerate(zip(self.drives, cfg.joints, strict=False)) if j.brake)
        self.faults = faults
        self.lockstep = bool(lockstep)
        #: encode the next SYNC's sampled TPDOs once its state is known (see the module docstring)
        self.ahead = not self.lockstep and not faults and self.tpdo_delay == 0
        #: what was sampled and encoded ahead for the next SYNC
        self._ahead: _Prepared | None = None
        if self.lockstep:
            for n in self.nodes:
                n.run_clock = self._run_clock
        self.injector = FaultInjector(faults, {n.id: n for n in self.nodes}, self.gauge, self._send_raw,
                                      self.listener.on_message_received, seed)
        self.network.subscribe(SYNC_COB_ID, self._on_sync)
        self._applied = np.zeros(len(self.drives))
        self._peak = np.zeros(len(self.drives))
        self._clock = 0.0
        self._syncs = 0
        self._send_errors = 0
        self._diverged = False
        #: the step of the last SYNC, not integrated yet: (torques N*m, joints held by their brakes)
        self._pending: tuple[np.ndarray, list[int]] | None = None
        for d in self.drives:
            d.on_sync_rpdo = self._step_pending
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        #: TPDO senders by delay (s): one thread each, so every queue's deadlines come in order
        self._tx: dict[float, queue.SimpleQueue] = {}
        self._state = "created"

    def _make_nodes(self, cfg: RobotConfig, late_rpdo_limit: int) -> None:
        """The drives and the gauge on the network, with their cycle, heartbeat and late-RPDO settings."""
        bus_cfg = cfg.bus
        cycle_us = int(round(1e6 / bus_cfg.rate_hz))
        self.drives: list[SimulatedDrive] = [
            SimulatedDrive(p, self.network, self.lock, cycle_us=cycle_us, sync_window_us=bus_cfg.sync_window_us,
                           heartbeat_ms=bus_cfg.heartbeat_ms, serial=p.node_id)
            for p in cfg.drives[:cfg.n_joints]]
        self.gauge = SimulatedGauge(cfg.gauge, self.network, self.lock, self.rng, heartbeat_ms=bus_cfg.heartbeat_ms,
                                    serial=cfg.gauge.node_id)
        self.nodes: list[SimulatedNode] = [*self.drives, self.gauge]
        for d in self.drives:
            d.late_rpdo_limit = late_rpdo_limit
        self.late_rpdo_limit = late_rpdo_limit

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Power on: start receiving, every node sends its boot-up and enters PRE-OPERATIONAL."""
        if self._state != "created":
            raise RuntimeError(f"plant simulator already {self._state}")
        self._state = "running"
        # canopen's Network.connect(), with the notifier reading through the receive watch (the bus clock)
        self.network.notifier = can.Notifier(self._receiver, self.network.listeners,  # type: ignore[arg-type]
                                             self.network.NOTIFIER_CYCLE)
        with self.lock:
            for n in self.nodes:
                n.power_on()
        if not self.lockstep:       # lockstep: supervised at every SYNC on the run clock
            self._threads.append(threading.Thread(target=self._supervise, name="plant-heartbeat", daemon=True))
        delays = {self.tpdo_delay} | {us * 1e-6 for us in self.injector.delays_us}
        for delay in sorted(d for d in delays if d > 0):
            q: queue.SimpleQueue = queue.SimpleQueue()
            self._tx[delay] = q
            self._threads.append(threading.Thread(target=self._delayed_sender, args=(q,),
                                                  name=f"plant-tpdo-{delay * 1e6:g}us", daemon=True))
        for t in self._threads:
            t.start()
        self.injector.start()

    def stop(self) -> None:
        """Stop producing and receiving (the bus itself stays open: its owner shuts it down)."""
        if self._state != "running":
            self._state = "stopped"
            return
        self._state = "stopped"
        self._stop.set()
        self.injector.stop()
        for q in self._tx.values():
            q.put(None)
        for t in self._threads:
            t.join(timeout=2.0)
        with self.lock:
            for n in self.nodes:
                n.shutdown()
        if self.network.notifier is not None:
            self.network.notifier.stop(self.network.NOTIFIER_SHUTDOWN_TIMEOUT)

    def __enter__(self) -> PlantSimulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ harness access
    def truth(self) -> PlantTruth:
        """The true state (a snapshot, SI units)."""
        with self.lock:
            self._step_pending()
            m = self.mechanics
            return PlantTruth(m.t, m.q, m.qd, m.tip_deflection, m.root_strain, self._applied.copy(), self._syncs)

    def injected(self) -> list[dict]:
        """The faults injected so far, in order: ``{"kind", "node", "t", "detail"}`` each (``t``: run clock, s;
        ``node`` None for the bus faults).  A continuous fault has one entry when it starts and one when it ends
        (``until``)."""
        return self.injector.injected()

    def tip_changes_applied(self) -> list[dict]:
        """The tip body's changes made so far (:attr:`tips`' ``applied``)."""
        return list(self.tips.applied)

    def peak_torque(self) -> np.ndarray:
        """Largest |torque| (N*m) each drive has applied over any cycle since start (joint order)."""
        with self.lock:
            return self._peak.copy()

    def rpdo_arrivals_us(self) -> list[float]:
        """Every synchronous RPDO's arrival after its SYNC (us), all drives, as the drives saw them."""
        with self.lock:
            return [v for d in self.drives for v in d.rpdo_arrivals_us]

    def counters(self) -> PlantCounters:
        """Statistics since start."""
        with self.lock:
            fc = self.listener.counters
            nc = counters_sum(self.nodes)
            return PlantCounters(
                syncs=self._syncs, frames=fc.frames, ignored_frames=fc.ignored, unhandled_frames=fc.unhandled,
                bad_frames=nc.bad_frames, callback_errors=fc.callback_errors, receive_errors=fc.receive_errors,
                send_errors=self._send_errors, rpdos=nc.rpdos, late_rpdos=nc.late_rpdos, tpdos=nc.tpdos,
                emcys=nc.emcys, bootups=nc.bootups, heartbeat_losses=nc.heartbeat_losses)

    def node(self, node_id: int) -> SimulatedNode:
        """The simulated node with this ID."""
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(f"no simulated node {node_id}")

    def inject_fault(self, node_id: int, code: int) -> None:
        """Make drive ``node_id`` fault with error code ``code`` (0x603F, EMCY)."""
        drive = self.node(node_id)
        if not isinstance(drive, SimulatedDrive):
            raise KeyError(f"node {node_id} is not a drive")
        with self.lock:
            drive.fault(code)

    # ------------------------------------------------------------------ the cycle
    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """SYNC k (``timestamp``: its arrival, s): the TPDOs encoded ahead first, then every live node's SYNC
        handling, the sensors sampled at ``t_k``, the TPDOs due sent or queued, the step from ``t_k`` pending
        (steps 1-3 of the module docstring)."""
        t_rx = time.perf_counter()
        if len(data) > 1:
            self._bad_sync()
            return
        self._step_pending()
        ahead, self._ahead = self._ahead, None
        ready = self._send_ahead(ahead) if ahead is not None else {}
        self.injector.at_sync(self._clock)
        self._syncs += 1
        live = [n for n in self.nodes if not n.crashed]
        if self.lockstep:
            self._lockstep_sync(live)
        for n in live:
            n.on_sync(timestamp)
        tau = np.array([d.applied_torque for d in self.drives])
        self._sample(ahead)
        self.injector.after_sample()
        self._send_tpdos(live, ready, t_rx)
        self._applied = tau
        np.maximum(self._peak, np.abs(tau), out=self._peak)
        if self.watch is not None and self._clock + 1e-9 >= self._watch_next:
            self._watched(tau)
        self._clock += self.drives[0].period
        if not self._diverged:
            self._pending = (tau, self._held_joints())

    def _watched(self, tau: np.ndarray) -> None:
        """The true state at this SYNC (its step is still pending) to :attr:`watch`; the next one due."""
        p = self.watch_period
        self._watch_next = (math.floor(self._clock / p + 1e-9) + 1) * p if p > 0 else self._clock
        m = self.mechanics
        if self.watch is not None:
            self.watch(PlantTruth(m.t, m.q, m.qd, m.tip_deflection, m.root_strain, tau, self._syncs))

    def _bad_sync(self) -> None:
        """A SYNC longer than one byte: every live node reacts (EMCY), nothing else happens."""
        for n in self.nodes:
            if not n.crashed:
                n.bad_sync()

    def _send_ahead(self, ahead: _Prepared) -> dict[int, list]:
        """Send the TPDOs encoded ahead of this SYNC, of the nodes that still hold them (NMT state and mapping
        unchanged), drives first; returns those nodes' frames by node id (not encoded again)."""
        ready: dict[int, list] = {}
        early: list[can.Message] = []
        for n in self.nodes:
            pp = ahead.frames.get(n.id)
            if pp and n.holds(pp):
                ready[n.id] = pp
                early += ahead.messages[n.id]
        self._send_messages(early)
        return ready

    def _lockstep_sync(self, live: list[SimulatedNode]) -> None:
        """Lockstep: the live nodes' heartbeats on the SYNC count (period s) and their supervision on the run
        clock."""
        period = self.drives[0].period
        for n in live:
            n.sync_heartbeat(period)
            n.poll(self._clock)

    def _sample(self, ahead: _Prepared | None) -> None:
        """The sensors at this SYNC's state: the samples taken ahead (the same state; the gauge's conversion with
        this SYNC's noise) or, without them, the encoders (rad, rad/s) and the gauge (strain) sampled now."""
        if ahead is not None:
            for d in self.drives:
                d.set_samples(ahead.samples[d.id])
            self.gauge.set_counts(ahead.counts)
            return
        m = self.mechanics
        q, qd = m.joint_sample()
        for i, d in enumerate(self.drives):
            d.sample(q[i], qd[i])
        self.gauge.sample(m.root_strain)

    def _send_tpdos(self, live: list[SimulatedNode], ready: dict[int, list], t_rx: float) -> None:
        """The TPDOs due at this SYNC from each live node (less those sent ahead, ``ready``), as the faults route
        them: sent node by node at once, or queued to their sender ``delay`` s after ``t_rx`` (perf_counter s)."""
        delayed: dict[float, list[tuple[int, bytes]]] = {}
        for n in live:
            sent = ready.get(n.id, ())
            due = n.tpdo_frames(self._clock, sent)
            frames, delay_us = self.injector.route(n.id, due)
            n.counters.tpdos -= len(due) - len(frames)      # dropped by a fault: not sent
            if not frames:
                continue
            delay = self.tpdo_delay if delay_us is None else delay_us * 1e-6
            if delay > 0:
                delayed.setdefault(delay, []).extend(frames)
            else:
                # node by node: the master takes these frames off the bus while the next node's are encoded
                self._send(frames)
        for delay, frames in delayed.items():
            self._tx[delay].put((t_rx + delay, frames))

    def _held_joints(self) -> list[int]:
        """Holding brakes: the joints (0-based) whose drive does not hold them under control stay where they were."""
        return [i for i, d in self._braked if d.state not in _BRAKE_RELEASED]

    def _run_clock(self) -> float:
        """The run time (s) of the next SYNC to come (during a SYNC's handling: of that SYNC)."""
        return self._clock

    def _step_pending(self) -> None:
        """Integrate the last SYNC's step if it is still pending (under the plant's lock); then encode ahead."""
        pending, self._pending = self._pending, None
        if pending is not None and not self._diverged:
            self._step(*pending)
            if self.ahead and not self._diverged:
                self._encode_ahead()

    def _encode_ahead(self) -> None:
        """The next SYNC's samples (its state is known now) and the TPDOs that map only them, encoded."""
        m = self.mechanics
        q, qd = m.joint_sample()
        samples = {d.id: d.sampled(q[i], qd[i]) for i, d in enumerate(self.drives)}
        frames = {d.id: d.sampled_tpdos(samples[d.id]) for d in self.drives}
        g = self.gauge
        counts = g.sensor.sample(m.root_strain)     # the next SYNC's conversion: its noise drawn now
        frames[g.id] = g.sampled_tpdos({COUNTS: counts})
        self._ahead = _Prepared(frames, {i: _messages((cob, data) for _, cob, data in pp) for i, pp in frames.items()},
                                samples, counts)

    def _step(self, tau: np.ndarray, held: list[int]) -> None:
        if self.tips:
            self.mechanics = self.tips.apply(self.mechanics)
        m = self.mechanics
        t3 = tau.tolist() + [0.0] * (3 - len(tau))
        if not m.advance(t3[0], t3[1], t3[2], self.drives[0].period, held):
            self._diverged = True           # the last finite state stays, frozen
            log.error("the mechanics diverged at t = %.4f s; the plant is frozen and the drives faulted", m.t)
            for d in self.drives:
                d.fault(EMCY_SIMULATION_DIVERGED)

    def _send(self, frames: list[tuple[int, bytes]]) -> None:
        self._send_messages(_messages(frames))

    def _send_messages(self, msgs: list[can.Message]) -> None:
        """TPDOs on the bus, in order; a frame the bus refuses is counted and logged, the others still go."""
        if not msgs:
            return
        send = self.bus.send
        with self.network.send_lock:
            for msg in msgs:
                try:
                    send(msg)
                except (can.CanError, OSError) as e:
                    self._send_errors += 1
                    log.warning("TPDO 0x%03X not sent: %s", msg.arbitration_id, e)

    def _send_raw(self, msg: can.Message) -> bool:
        """One frame on the bus as it is (error frames, the babbler's frames); False if it was refused."""
        try:
            with self.network.send_lock:
                self.bus.send(msg)
            return True
        except (can.CanError, OSError, ValueError) as e:
            self._send_errors += 1
            (log.debug if self._send_errors > 1 else log.warning)("frame not sent: %s", e)
            return False

    def _delayed_sender(self, q: queue.SimpleQueue) -> None:
        while True:
            item = q.get()
            if item is None:
                return
            deadline, frames = item
            wait = deadline - time.perf_counter() - _SPIN_MARGIN
            if wait > 0:
                time.sleep(wait)
            while time.perf_counter() < deadline:
                time.sleep(0)
            self._send(frames)              # not under the plant lock: the SYNC handler may be integrating

    def _supervise(self) -> None:
        """Every SUPERVISION_PERIOD: the nodes' heartbeat consumers against the bus clock.

        The bus clock (:meth:`.guard.GuardedListener.bus_now`) is the latest processed frame's arrival, plus the
        time since while the receive thread waits on an empty bus.  After a stall of the whole process (this
        thread woke late: a busy or emulated machine) only the frames' own arrival times count for STALL_GUARD_S,
        the time the receive thread needs to catch up where the interface cannot show frames waiting."""
        last_wake = awake_since = time.monotonic()
        while not self._stop.wait(SUPERVISION_PERIOD):
            mono = time.monotonic()
            if mono - last_wake > STALL_GUARD_S:
                awake_since = mono
            last_wake = mono
            with self.lock:
                rx = self.listener
                if mono - awake_since >= STALL_GUARD_S:
                    now = rx.bus_now(mono)          # to this wake-up: a pause after it (the lock, a GC) not counted
                else:
                    now = rx.bus_time
                if now is None:
                    continue
                for n in self.nodes:
                    try:
                        n.poll(now)
                    except Exception:  # noqa: BLE001 - supervision must go on
                        self.listener.counters.callback_errors += 1
                        log.exception("heartbeat supervision of node %d failed", n.id)
