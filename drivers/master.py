"""The CANopen master: the robot's drives and gauge started up and run as one cyclic I/O unit.

:class:`Master` builds one :class:`~drivers.cia402.Cia402Drive` per joint
(``cfg.n_joints``: 3 for the 5-bar, 1 for the single link; joint j on
``cfg.drives[j].node_id``) and the :class:`~drivers.gauge.StrainGauge`,
runs the master heartbeat, supervises the devices' heartbeats and EMCYs,
and after :meth:`Master.startup` offers :attr:`Master.io`, a
:class:`~drivers.cyclic_io.CyclicIO`, plus one
:class:`~drivers.cia402.PowerControl` per drive for the controlwords.

Start-up order: master heartbeat on; all devices reset at once, then each
boot-up awaited (``options.bootup_timeout`` for all together); each device
configured (SDO, read back); the cyclic path built from the read-back
mappings; NMT start of each device, confirmed by its heartbeat; heartbeat
supervision on.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Any, Mapping, Sequence

import canopen
import numpy as np

from fivebar_hil.config import RobotConfig

from .cia402 import Cia402Drive, DriveSetup, PowerControl
from .cia402_states import State
from .cyclic_io import CyclicIO, Feedback
from .device import CanopenDevice, DeviceReport, StartupOptions
from .emcy import EmcyMonitor, EmcyRecord
from .errors import StateTimeout
from .gauge import GaugeSetup, StrainGauge
from .heartbeat import HeartbeatConsumer, HeartbeatEvent, HeartbeatProducer
from .sync import SyncProducer

__all__ = ["Master", "CyclicIO", "Feedback"]


class Master:
    """All devices of robot ``cfg`` on ``network``.

    ``drive_overrides[j]`` / ``gauge_overrides``: fields of
    :class:`~drivers.cia402.DriveSetup` / :class:`~drivers.gauge.GaugeSetup`
    to change (e.g. ``eds``, ``expected_vendor``, ``abort_connection_option``).
    ``transition_timeout`` (s) per CiA 402 transition; ``sync_counter`` the
    SYNC counter overflow (0: no counter).
    """

    def __init__(self, network: canopen.Network, cfg: RobotConfig, options: StartupOptions = StartupOptions(), *,
                 drive_overrides: Sequence[Mapping[str, Any]] | None = None,
                 gauge_overrides: Mapping[str, Any] | None = None,
                 transition_timeout: float = 0.5, sync_counter: int = 0, with_gauge: bool = True):
        self.network = network
        self.cfg = cfg
        self.options = options
        n = cfg.n_joints
        ovr = list(drive_overrides) if drive_overrides is not None else [{}] * n
        if len(ovr) != n:
            raise ValueError(f"drive_overrides has {len(ovr)} entries for {n} drives")
        self.drives = [Cia402Drive(network, DriveSetup.from_config(cfg, j, **ovr[j]), options) for j in range(n)]
        self.gauge = (StrainGauge(network, GaugeSetup.from_config(cfg, **(gauge_overrides or {})), options)
                      if with_gauge else None)
        self.devices: list[CanopenDevice] = [*self.drives, *([self.gauge] if self.gauge else [])]
        b = cfg.bus
        self.heartbeat = HeartbeatProducer(network.bus, b.master_node_id, b.heartbeat_ms / 1000.0)
        self.peers = HeartbeatConsumer.for_nodes(network, [d.node_id for d in self.devices],
                                                 b.heartbeat_consumer_ms / 1000.0)
        self.emcy = EmcyMonitor(network, [d.node_id for d in self.devices])
        self.sync = SyncProducer(network.bus, counter_overflow=sync_counter)
        self.power = [PowerControl(d.node_id, transition_timeout) for d in self.drives]
        self._alerts: deque[str] = deque(maxlen=256)
        self.peers.add_callback(self._alert)
        self.emcy.add_callback(self._alert)
        self.io: CyclicIO | None = None
        self.period = b.period

    @property
    def n_joints(self) -> int:
        return len(self.drives)

    # ------------------------------------------------------------ start-up
    def startup(self) -> list[DeviceReport]:
        """Bring every device to OPERATIONAL with the cyclic path ready; returns the devices' reports."""
        self.heartbeat.start()
        self.peers.start()
        self.emcy.start()
        self.peers.unmonitor()
        before = [d.request_reset() for d in self.devices]
        deadline = time.monotonic() + self.options.bootup_timeout
        for d, b in zip(self.devices, before):
            d.wait_bootup(b, deadline)
        for d in self.devices:
            d.configure()
        if self.io is not None:
            self.io.close()
        self.io = CyclicIO(self.network, self.drives, self.gauge, self.sync)
        for d in self.devices:
            d.nmt_start(self.cfg.bus.heartbeat_ms / 1000.0)
        self.peers.monitor()
        return [d.report for d in self.devices]

    # ------------------------------------------------------------ cycles
    def request_power(self, target: State) -> None:
        """Set every drive's power-state target (see :class:`~drivers.cia402.PowerControl`)."""
        now = time.monotonic()
        for p in self.power:
            p.request(target, now)

    def controlwords(self, fb: Feedback) -> list[int]:
        """This cycle's controlwords from the feedback's statuswords (one power-state step per cycle)."""
        now = time.monotonic()
        return [p.update(fb.statusword_of(j), now) for j, p in enumerate(self.power)]

    def cycle(self, torque_nm: np.ndarray | Sequence[float], feedback_budget: float | None = None) -> Feedback:
        """One cycle: SYNC, feedback (waiting at most ``feedback_budget`` s, default half a period),
        controlwords from the power controllers, RPDOs with ``torque_nm`` (N*m)."""
        if self.io is None:
            raise RuntimeError("Master.cycle() before startup()")
        budget = 0.5 * self.period if feedback_budget is None else feedback_budget
        t = self.io.send_sync()
        fb = self.io.wait_feedback(t + budget)
        self.io.send_commands(torque_nm, self.controlwords(fb))
        return fb

    def run_power_sequence(self, target: State = State.OPERATION_ENABLED, timeout: float = 2.0,
                           feedback_budget: float | None = None) -> Feedback:
        """Cycle at the configured rate with zero torque until every drive shows ``target``; returns the last feedback.

        ``feedback_budget``: as in :meth:`cycle`.

        Raises :class:`~drivers.errors.StateTimeout` (from a drive's transition
        timeout, or after ``timeout`` s overall).
        """
        self.request_power(target)
        zero = np.zeros(self.n_joints)
        t_next = time.monotonic()
        end = t_next + timeout
        while True:
            fb = self.cycle(zero, feedback_budget)
            if all(p.reached for p in self.power):
                return fb
            if time.monotonic() > end:
                lagging = [p for p in self.power if not p.reached][0]
                raise StateTimeout(lagging.node_id, f"CiA 402: not {target.value} within {timeout:g} s "
                                                    f"(state {lagging.state.value if lagging.state else 'unknown'})")
            t_next += self.period
            delay = t_next - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                t_next = time.monotonic()

    def _alert(self, event: Any) -> None:
        if isinstance(event, HeartbeatEvent) and not (event.monitored and event.kind in ("bootup", "expired")):
            return
        if isinstance(event, EmcyRecord) and event.is_reset:
            return
        self._alerts.append(str(event))

    def check(self, now: float | None = None) -> list[str]:
        """Supervision alerts since the last call, one line each: heartbeat lost or device reset (monitored
        devices), EMCYs other than error resets.  Polls the heartbeat consumer for expiries (call once a cycle)."""
        self.peers.poll(now)
        out = []
        while self._alerts:
            out.append(self._alerts.popleft())
        return out

    def close(self) -> None:
        """Stop the cyclic path, heartbeats and supervision (devices are left as they are: a drive that
        loses the master heartbeat reacts with its abort connection option)."""
        if self.io is not None:
            self.io.close()
        self.heartbeat.stop()
        self.peers.stop()
        self.emcy.stop()
