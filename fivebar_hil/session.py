"""One closed-loop session: plant (embedded or on a bus), master, hardware interface, loop and run log.

Used by ``fivebar-hil run`` and ``fivebar-hil timing``.  The order of work is
the user's safety order: everything that can be checked without the bus
(config, rate against the bus budget, trajectory against joint and torque
limits, controller design, run directory) is checked before the bus is
opened; torque is applied only after the drives' start-up; whatever happens,
the drives get a safe stop and the log is closed with everything recorded.
"""
from __future__ import annotations

import dataclasses
import math
import signal
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from drivers.errors import DeviceError
from drivers.network import open_bus, open_network

from .busload import check_rate, require_fits
from .config import RobotConfig, load_config
from .errors import UserError


@dataclass
class SessionOptions:
    """What a session runs on and how (SI; ``None`` means: from the config or the default)."""

    config: str | None = None
    rate: float | None = None
    interface: str | None = None
    channel: str | None = None
    bitrate: int | None = None
    trajectory: str = "pick-and-place"
    duration: float | None = None
    damping: bool = True
    realtime: bool = False
    seed: int = 0
    estimator: str = "fast"
    log_dir: str | None = None
    force: bool = False
    tpdo_delay_us: float = 0.0
    faults: tuple = field(default_factory=tuple)

    @property
    def embedded(self) -> bool:
        return self.interface is None and self.channel is None


def with_rate(cfg: RobotConfig, rate: float | None) -> RobotConfig:
    """``cfg`` at another loop rate (the sync window shrinks to 90 % of the period if needed)."""
    if rate is None:
        return cfg
    if not (math.isfinite(rate) and 0 < rate <= 10000):
        raise UserError(f"--rate {rate:g}: must be a number of Hz in (0, 10000]")
    window = min(cfg.bus.sync_window_us, int(0.9 * 1e6 / rate))
    return dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, rate_hz=rate, sync_window_us=window))


def rigid_torque_check(cfg: RobotConfig):
    """(torque_fn, limits) for checking trajectories against the drives' torque limits (5-bar), else (None, None)."""
    if cfg.kind != "fivebar":
        return None, None
    from drivers.units import JointScaling

    from .model.rigid import RigidFiveBar

    rigid = RigidFiveBar(cfg, friction=True)
    hubs = np.diag([j.hub_inertia for j in cfg.joints])

    def torque_fn(q, qd, qdd):  # rigid-model inverse dynamics (N*m)
        return (rigid.mass_matrix(q[1], q[2]) + hubs) @ qdd + rigid.forces(q, qd)

    return torque_fn, np.array([JointScaling.from_params(d).max_torque for d in cfg.drives])


class _TraceListener(can.Listener):
    """Feeds every frame on the bus to the run's candump log."""

    def __init__(self, log):
        self.log = log

    def on_message_received(self, msg: can.Message) -> None:
        self.log.on_message(msg)


class Session:
    """Prepare with the constructor (no bus yet), then :meth:`execute` runs start-up, loop and safe stop."""

    def __init__(self, opts: SessionOptions, status=None):
        from controllers.trajectory import trajectory_from_spec

        from .control import ControllerManager
        from .design import design_loop

        self.opts = opts
        self.cfg = cfg = with_rate(load_config(opts.config), opts.rate)
        self.rate = cfg.bus.rate_hz
        if opts.duration is not None and not (math.isfinite(opts.duration) and opts.duration > 0):
            raise UserError(f"--duration {opts.duration:g}: must be a positive number of seconds")
        if not (math.isfinite(opts.tpdo_delay_us) and opts.tpdo_delay_us >= 0):
            raise UserError(f"--plant-tpdo-delay-us {opts.tpdo_delay_us:g}: must be a number of us >= 0")
        if opts.tpdo_delay_us and not opts.embedded:
            raise UserError("--plant-tpdo-delay-us works on the embedded plant only (give it to `fivebar-hil plant`)")
        self.busload = check_rate(cfg)
        self.warning = require_fits(self.busload, opts.force)
        torque_fn, limit = rigid_torque_check(cfg)
        self.trajectory, _ = trajectory_from_spec(opts.trajectory, cfg, torque_fn, limit)
        duration = opts.duration if opts.duration is not None else self.trajectory.duration
        self.n_cycles = max(1, int(round(duration * self.rate)))
        self.design = design_loop(cfg, self.rate)
        self.manager = ControllerManager(cfg, self.design, self.trajectory, damping=opts.damping,
                                         estimator_mode=opts.estimator)
        self.log_dir = Path(opts.log_dir) if opts.log_dir else Path("runs") / time.strftime("%Y%m%d-%H%M%S")
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise UserError(f"--log-dir {self.log_dir}: cannot create the run directory: {e.strerror}") from None
        self.status = status
        self.plant = None
        self.result = None
        self.log = None
        self.safe_stop_s: float | None = None
        self.startup_error: str | None = None

    def execute(self):
        """Open the bus, start the devices, run the loop, stop safely; returns the loop result."""
        from drivers.master import Master

        from .hardware import CanopenHardware
        from .loop import ControlLoop, LoopResult, log_columns
        from .runlog import CycleLog

        cfg, opts = self.cfg, self.opts
        plant_bus = None
        if opts.embedded:
            from .plant.simulator import PlantSimulator

            channel = f"fivebar-embedded-{uuid.uuid4().hex[:8]}"
            plant_bus = can.Bus(interface="virtual", channel=channel)
            bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=True)
            self.plant = PlantSimulator(plant_bus, cfg, seed=opts.seed, tpdo_delay_us=opts.tpdo_delay_us)
            self.plant.start()
        else:
            # own frames come back so that the CAN trace holds both directions
            bus = open_bus(opts.interface, opts.channel, opts.bitrate, receive_own_messages=True)
        network = open_network(bus)
        self.log = log = CycleLog(self.log_dir, log_columns(cfg.n_joints), capacity=self.n_cycles + 2)
        network.notifier.add_listener(_TraceListener(log))
        hw = CanopenHardware(Master(network, cfg), self.plant)
        realtime = opts.realtime or not opts.embedded
        loop = ControlLoop(hw, self.manager, log, 1.0 / self.rate, realtime=realtime, status=self.status)
        old = {s: signal.signal(s, lambda num, frm: loop.request_stop(signal.Signals(num).name))
               for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            try:
                hw.start(lockstep=not realtime)
            except DeviceError as e:
                self.startup_error = f"start-up failed: {e}"
                self.result = LoopResult(stopped_by=self.startup_error)
            else:
                self.result = loop.run(self.n_cycles)
        finally:
            try:
                self.safe_stop_s = hw.safe_stop()
            except Exception as e:  # noqa: BLE001 - the bus may be gone; the summary says so
                print(f"warning: safe stop incomplete: {e}", file=sys.stderr)
            for s, h in old.items():
                signal.signal(s, h)
            hw.close()
            network.disconnect()  # stops the notifier (and the trace) before the log closes
            log.close()
            if self.plant is not None:
                self.plant.stop()
                plant_bus.shutdown()
        return self.result
