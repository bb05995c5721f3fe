"""One closed-loop session: plant (embedded or on a bus), master, hardware interface, loop and run log.

Used by ``fivebar-hil run`` and ``fivebar-hil timing``.  The order of work is
the user's safety order: everything that can be checked without the bus
(config, rate against the bus budget, trajectory against joint and torque
limits, controller design, run directory) is checked before the bus is
opened; torque is applied only after the drives' start-up; whatever happens,
the drives get a safe stop and the log is closed with everything recorded.

Stop signals (:class:`StopSignals`): SIGINT and SIGTERM are stop requests.
Before the loop runs (checks, bus set-up, the devices' start-up, which blocks
on the devices) the handler raises :class:`StopRequested`, so a start-up
waiting for a device is cut short; during the loop it asks the loop to stop at
the next cycle; during the safe stop and while the log is written it is only
recorded (a second Ctrl-C never cuts the safe stop short).

The embedded plant's bus in this process is a python-can ``virtual`` channel named
:attr:`Session.channel` (``SessionOptions.embedded_channel`` if given, else a fresh
unique name): another bus handle in the same process on that channel sees all
the traffic and can add frames to it.
"""
from __future__ import annotations

import dataclasses
import math
import signal
import sys
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.errors import BusError, DeviceError
from drivers.network import BusReceiver, open_bus, open_network
from fivebar_hil.analysis.busload import SHARED_RPDO_IN_CONFIG, check_rate, require_fits
from fivebar_hil.config import RobotConfig, RobotKind, load_config
from fivebar_hil.cycle.port import RunMode
from fivebar_hil.devices import joint_scaling, master_setup
from fivebar_hil.errors import UserError
from fivebar_hil.faults import FaultKind
from fivebar_hil.records.rundir import RunDir, check_log_dir, claim


class _Refused(UserError):
    """The run directory or the bus could not be had: nothing was created, nothing moved."""


def check_seed(seed) -> int:
    """The plant's noise seed: a whole number >= 0 (one-line UserError otherwise)."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserError(f"--seed {seed}: must be an integer >= 0")
    return int(seed)


class StopRequested(Exception):
    """SIGINT or SIGTERM arrived before the loop could take it as a stop request (``signame``)."""

    def __init__(self, signame: str):
        self.signame = signame
        super().__init__(signame)


class SignalMode(StrEnum):
    """What a stop signal does at this point of a session (:attr:`StopSignals.mode`)."""

    RAISE = "raise"      #: the handler raises :class:`StopRequested`, once (before the loop runs)
    FLAG = "flag"        #: it asks the loop to stop at its next cycle (``target``: the loop's ``request_stop``)
    HOLD = "hold"        #: it only records (the safe stop and the log's close are never cut short)


class StopSignals:
    """SIGINT and SIGTERM as stop requests, for as long as the context lasts.

    :attr:`mode`: a :class:`SignalMode`.  :attr:`received` is the first
    signal's name.  Outside the main thread (signals cannot be handled there) the
    context does nothing.
    """

    def __init__(self, mode: SignalMode = SignalMode.RAISE):
        self.mode = mode
        self.target: Callable[[str], None] | None = None
        self.received: str | None = None
        self._raised = False
        self._old: dict = {}

    def _handler(self, num: int, frame) -> None:
        name = signal.Signals(num).name
        if self.received is None:
            self.received = name
        if self.mode is SignalMode.RAISE and not self._raised:
            self._raised = True
            raise StopRequested(name)
        if self.mode is SignalMode.FLAG and self.target is not None:
            self.target(name)

    def __enter__(self) -> StopSignals:
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}


def exit_status(signame: str | None) -> int:
    """The shell's exit status for a stop by ``signame``: 128 + signal number (130 SIGINT, 143 SIGTERM)."""
    return 128 + int(getattr(signal, signame)) if signame else 1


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
    #: changes of the embedded plant's tip body (``--event payload:...`` strings or
    #: :class:`~fivebar_hil.plant.events.TipChange`), on the run clock
    events: tuple = field(default_factory=tuple)
    #: the pick-and-place grips a part of this mass (kg) at its start pose and releases it at its place pose
    #: (the embedded plant's tip body; the controller is not told); None or 0: none
    pick_mass: float | None = None
    #: read the embedded plant's true state every cycle (for the run's report); the read waits for the
    #: plant's step of the cycle, so the timing suite leaves it out
    truth: bool = True
    max_missing_cycles: int = 3
    plant_late_rpdo_limit: int | None = None
    #: the controller: a registered name or ``module:Class`` (``None``: the config's ``[controller]``, else
    #: the default); ``controller_params`` replace the config's parameters when given
    controller: str | None = None
    controller_params: dict | None = None
    #: cycles.csv columns kept in memory over the whole run (``session.log.column``; the others are streamed)
    keep_columns: tuple = ()
    #: take a ``log_dir`` that already holds a run (its run files are removed)
    overwrite: bool = False
    #: each drive's torque limit cut to this fraction of its configured one (a first power-on), 1 = as configured
    torque_limit: float = 1.0
    #: where the bus came from, for messages (the command line, the environment, python-can's configuration)
    bus_origin: str | None = None
    #: the option that named ``log_dir``, for messages (``--log-dir``, ``--report``)
    log_dir_option: str = "--log-dir"
    #: prefix of the default run directory's name (``runs/<prefix><date-time>``)
    log_prefix: str = ""
    #: the embedded plant's own robot description (a file, a builtin name or a RobotConfig); None: the
    #: controller's.  The plant differs, the controller keeps the description it was designed for.
    plant_config: object = None
    #: real-time runs on the embedded plant: the plant as its own process on a local bus (True, or None: the
    #: default), in the loop's process on a virtual bus (False).  Lockstep runs always have it in-process.
    plant_process: bool | None = None
    #: the virtual channel of an embedded plant in this process (a fresh unique name by default): another handle
    #: on it sees the run's traffic (it names the channel, nothing else)
    embedded_channel: str | None = None
    #: the run directory's files for other tools, of ``dbc``, ``mf4``, ``mcap`` (``fivebar_hil.records.extra_files``;
    #: the commands ask for all three unless ``--no-extra-files``)
    extra_files: tuple[str, ...] = ()
    #: the live view: (host, port) its server listens on (``--live``; port 0: any free port), None: none
    live: tuple[str, int] | None = None
    #: the live view's rate (rows a second of the run's clock)
    live_rate: float = 50.0

    @property
    def embedded(self) -> bool:
        return self.interface is None and self.channel is None

    def check(self) -> None:
        """The option values on their own (one-line UserError naming the option)."""
        if self.duration is not None and not (math.isfinite(self.duration) and self.duration > 0):
            raise UserError(f"--duration {self.duration:g}: must be a positive number of seconds")
        if not (math.isfinite(self.tpdo_delay_us) and self.tpdo_delay_us >= 0):
            raise UserError(f"--plant-tpdo-delay-us {self.tpdo_delay_us:g}: must be a number of us >= 0")
        m = self.max_missing_cycles
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= 1000:
            raise UserError(f"--max-missing-cycles {m}: must be a whole number of cycles in [1, 1000]")
        late = self.plant_late_rpdo_limit
        if late is not None and (isinstance(late, bool) or not isinstance(late, int) or late < 0):
            raise UserError(f"--plant-late-rpdo-limit {late}: must be a whole number >= 0 (0 = never)")
        check_seed(self.seed)
        if self.overwrite and not self.log_dir:
            raise UserError(f"--overwrite goes with {self.log_dir_option} DIR (a new run directory holds no run to "
                            "replace)")
        if self.embedded:
            return
        for given, what in ((self.tpdo_delay_us, "--plant-tpdo-delay-us works on the embedded plant only (give it "
                                                 "to `fivebar-hil plant`)"),
                            (self.faults, "--fault works on the embedded plant only; with -i/-c the faults are "
                                          "injected with `fivebar-hil plant --fault`"),
                            (self.events, "--event works on the embedded plant only; with -i/-c give it to "
                                          "`fivebar-hil plant --event`"),
                            (self.pick_mass, "--pick-mass works on the embedded plant only (a real gripper "
                                             "picks real parts)"),
                            (late is not None, "--plant-late-rpdo-limit works on the embedded plant only (give "
                                               "--late-rpdo-limit to `fivebar-hil plant`)")):
            if given:
                raise UserError(what)

    @property
    def uses_plant_process(self) -> bool:
        """The embedded plant runs as a process of its own (a real-time run; see ``plant_process``)."""
        if not (self.embedded and self.realtime):
            return False
        return self.plant_process is not False

    @property
    def plant_in_this_process(self) -> bool:
        """The embedded plant runs in the loop's process (lockstep, ``--plant-in-process``): it shares the
        loop's interpreter and answers only when the loop gives it up."""
        return self.embedded and not self.uses_plant_process

    @property
    def loop_writes_log(self) -> bool:
        """The loop's thread writes the run log between cycles (``CycleLog(by_loop=True)``): a real-time run,
        unless the embedded plant shares the loop's interpreter (its work after the command needs that time)."""
        realtime = self.realtime or not self.embedded
        return realtime and not self.plant_in_this_process


def with_torque_limit(cfg: RobotConfig, fraction: float) -> RobotConfig:
    """``cfg`` with every drive's torque limit (0x6072, per mille of rated) cut to ``fraction`` of its own: the
    drives enforce it, the controller is told it, the trajectory is checked against it (a first power-on)."""
    if not (math.isfinite(fraction) and 0 < fraction <= 1):
        raise UserError(f"--torque-limit {fraction:g}: must be a fraction of each drive's limit in (0, 1]")
    if fraction == 1:
        return cfg
    drives = tuple(dataclasses.replace(d, max_torque_permille=max(1, int(d.max_torque_permille * fraction)))
                   for d in cfg.drives)
    return dataclasses.replace(cfg, drives=drives)


def with_rate(cfg: RobotConfig, rate: float | None) -> RobotConfig:
    """``cfg`` at another loop rate; the sync window keeps its fraction of the period (at most 90 % of it)."""
    if rate is None:
        return cfg
    if not (math.isfinite(rate) and 0 < rate <= 10000):
        raise UserError(f"--rate {rate:g}: must be a number of Hz in (0, 10000]")
    window = int(min(cfg.bus.sync_window_us * cfg.bus.rate_hz / rate, 0.9 * 1e6 / rate))
    return dataclasses.replace(cfg, bus=dataclasses.replace(cfg.bus, rate_hz=rate, sync_window_us=window))


#: the loop rate must be at least this many times the first (lowest) mode of the flexible link
MIN_RATE_PER_MODE = 4.0


def check_loop_rate(cfg: RobotConfig, design, manager) -> None:
    """Refuse a loop rate too slow for the model (one-line UserError), before anything moves.

    Two checks: the rate is at least :data:`MIN_RATE_PER_MODE` times the link's first
    natural frequency (the design's modal model, clamped-free), and, on the 5-bar with the
    built-in controller, the design's own stability check: the controller closed around the linearised full model
    at the initial pose (:func:`fivebar_hil.analysis.stability.closed_loop_radius`) has a spectral
    radius below 1.
    """
    rate = cfg.bus.rate_hz
    f1 = float(design.modes.omega[0]) / (2 * math.pi)
    floor = MIN_RATE_PER_MODE * f1
    if rate < floor:
        raise UserError(f"--rate {rate:g}: too slow for the model: the loop needs at least {floor:.1f} Hz "
                        f"({MIN_RATE_PER_MODE:g} x the link's first mode, {f1:.2f} Hz)")
    if cfg.kind is RobotKind.FIVEBAR:
        from fivebar_hil.analysis.stability import closed_loop_radius, default_controller

        try:
            default_controller(manager)
        except TypeError:          # another controller: the analysis is of the built-in one
            return
        q2, q3 = cfg.joints[1].initial_position, cfg.joints[2].initial_position
        pt = closed_loop_radius(cfg, design, manager, q2, q3)
        if not pt.radius < 1.0:
            raise UserError(f"--rate {rate:g}: too slow for the model: the closed loop is unstable at {rate:g} Hz "
                            f"(spectral radius {pt.radius:.4f} >= 1 at the initial pose q2 = {q2:g}, q3 = {q3:g} "
                            "rad); use a higher rate")


def rigid_torque_check(cfg: RobotConfig):
    """(torque_fn, limits) for checking trajectories against the drives' torque limits (5-bar), else (None, None)."""
    if cfg.kind is not RobotKind.FIVEBAR:
        return None, None

    from fivebar_hil.model.rigid import RigidFiveBar

    rigid = RigidFiveBar(cfg, friction=True)
    hubs = np.diag([j.hub_inertia for j in cfg.joints])

    def torque_fn(q, qd, qdd):  # rigid-model inverse dynamics (N*m)
        return (rigid.mass_matrix(q[1], q[2]) + hubs) @ qdd + rigid.forces(q, qd)

    return torque_fn, np.array([joint_scaling(d).max_torque for d in cfg.drives])


class _TraceListener(can.Listener):
    """Feeds every frame on the bus to the run's candump log."""

    def __init__(self, log):
        self.log = log

    def on_message_received(self, msg: can.Message) -> None:
        self.log.on_message(msg)


class Session:
    """Prepare with the constructor (no bus yet), then :meth:`execute` runs start-up, loop and safe stop.

    ``status``: progress callback of the loop; ``on_startup`` / ``on_loop_start``: called
    when the devices' start-up begins and right before the first cycle; ``signals``: the
    caller's :class:`StopSignals` (else :meth:`execute` installs its own).
    """

    def __init__(self, opts: SessionOptions, status=None, *, on_startup=None, on_loop_start=None,
                 signals: StopSignals | None = None):
        self.opts = opts
        opts.check()
        self.cfg = cfg = with_torque_limit(with_rate(load_config(opts.config), opts.rate), opts.torque_limit)
        self.rate = cfg.bus.rate_hz
        self.plant_cfg = self._plant_config(opts, cfg)
        #: how the run goes, decided once: lockstep on the embedded plant, real time with --realtime or a bus
        self.mode = RunMode(realtime=opts.realtime or not opts.embedded, max_missing_cycles=opts.max_missing_cycles)
        self.faults = self._parse_faults(opts.faults, cfg)
        self.tip_changes = self._tip_changes(opts, cfg)
        self._check_bus(cfg)
        #: the run directory: ``--log-dir`` as given, else set when execute() claims a new one
        self.log_dir: Path | None = Path(opts.log_dir) if opts.log_dir else None
        self.run_dir: RunDir | None = None
        #: when execute() began (UTC, ISO 8601)
        self.started_utc: str | None = None
        self.status = status
        self.on_startup = on_startup
        self.on_loop_start = on_loop_start
        self.signals = signals
        self.plant: Any = None
        self.result: Any = None
        self.log: Any = None
        self.bus: can.BusABC | None = None
        self.channel: str | None = None
        self.hardware: Any = None
        self.safe_stop_s: float | None = None
        self.stop_report = None
        self.startup_error: str | None = None
        self.live: Any = None
        #: what the live view's server reported when it stopped (clients, messages sent and dropped)
        self.live_report: dict | None = None
        self.extra: Any = None
        self._lock = self._machine()
        self.sync_producer: Any = None
        try:
            self._start_helpers(cfg)
            if opts.uses_plant_process:
                self._spawn_plant_process()
            # the SYNC producer's process gets ready while the controller is designed (a bus known now)
            if opts.uses_plant_process or not opts.embedded:
                self.sync_producer = self._producer()
                if self.sync_producer is not None:
                    self.sync_producer.spawn()
            self._prepare_motion(cfg)
            self._prepare_controller(cfg)
            # a directory that cannot take the run is refused now; it is claimed (created) by execute()
            check_log_dir(opts.log_dir, opts.overwrite, opts.log_dir_option)
            if self.live is not None:
                self.live.wait_ready()        # a port in use: refused before anything is created or moves
        except BaseException:
            self.close()
            raise

    def _start_helpers(self, cfg: RobotConfig) -> None:
        """The live view's server and, in lockstep, the writer of the extra files: started now, so that they
        import and get ready while the controller is designed (:mod:`fivebar_hil.runners.extra_files`)."""
        opts = self.opts
        if opts.extra_files:
            from fivebar_hil.runners.extra_files import ExtraFiles

            self.extra = ExtraFiles(opts.extra_files)
            if self.mode.lockstep:
                self.extra.spawn()
        if opts.live is not None:
            from fivebar_hil.cycle.loop import log_columns
            from fivebar_hil.records.live_feed import LiveFeed

            self.live = LiveFeed(log_columns(cfg.n_joints), opts.live, self.rate, opts.live_rate,
                                 name=f"fivebar-hil run ({cfg.name})")
            self.live.start()

    def extra_files_done(self) -> dict[str, str]:
        """Wait for the run's extra files (``opts.extra_files``); the files written, by format."""
        return self.extra.wait() if self.extra is not None else {}

    def _machine(self) -> Any:
        """A real-time run takes the machine's real-time lock (refused, naming the holder, when another has it);
        any other run says when a real-time run is active."""
        from fivebar_hil.machine.sharing import RealtimeLock, note_realtime_run

        if self.mode.lockstep:
            note_realtime_run()
            return None
        lock = RealtimeLock()
        lock.acquire()
        return lock

    def _check_bus(self, cfg: RobotConfig) -> None:
        """The heartbeat times against the period, the rate against the bus budget (one-line UserError)."""
        from drivers.heartbeat import heartbeat_times_problem

        problem = heartbeat_times_problem(cfg.bus.heartbeat_ms, cfg.bus.heartbeat_consumer_ms, cfg.bus.period)
        if problem:
            raise UserError(f"{cfg.source}: [bus] heartbeat_consumer_ms = {cfg.bus.heartbeat_consumer_ms}: {problem}")
        # the bitrate the bus runs at: -b / CAN_BITRATE / python-can's configuration, else the config's
        self.busload = check_rate(cfg, bitrate=self.opts.bitrate)
        self.warning = require_fits(self.busload, self.opts.force, shared_rpdo_hint=SHARED_RPDO_IN_CONFIG)

    def _prepare_motion(self, cfg: RobotConfig) -> None:
        """The trajectory checked against the limits, the run's length, the faults' times within it."""
        from controllers.trajectory import trajectory_from_spec

        opts = self.opts
        torque_fn, limit = rigid_torque_check(cfg)
        self.trajectory, _ = trajectory_from_spec(opts.trajectory, cfg, torque_fn, limit)
        duration = opts.duration if opts.duration is not None else self.trajectory.duration
        self.n_cycles = max(1, int(round(duration * self.rate)))
        if self.faults:
            from fivebar_hil.plant.faults import check_in_run

            for f in self.faults:
                try:
                    check_in_run(f, self.n_cycles / self.rate)
                except UserError as e:
                    raise UserError(f"--{e}") from None

    def _prepare_controller(self, cfg: RobotConfig) -> None:
        """The controller built and prepared on the loop's design, the rate checked against the model."""
        from fivebar_hil.control.design import design_loop
        from fivebar_hil.control.host import build_host
        from fivebar_hil.control.registry import controller_choice

        opts = self.opts
        self.controller_name, params = controller_choice(cfg, opts.controller, opts.controller_params, opts.damping)
        self._controller_params = dict(params)
        self.design = design_loop(cfg, self.rate)
        self.manager = build_host(cfg, self.design, self.trajectory, self.controller_name, params,
                                  estimator=opts.estimator)
        check_loop_rate(cfg, self.design, self.manager)

    @staticmethod
    def _plant_config(opts: SessionOptions, cfg: RobotConfig) -> RobotConfig:
        """The embedded plant's description: ``opts.plant_config`` at the loop's rate, else ``cfg``."""
        pc = opts.plant_config
        if pc is None:
            return cfg
        if not opts.embedded:
            raise UserError("--plant-config works on the embedded plant only (give --config to `fivebar-hil plant`)")
        plant = pc if isinstance(pc, RobotConfig) else load_config(str(pc))
        if plant.kind != cfg.kind:
            raise UserError(f"--plant-config {plant.source}: a {plant.kind} robot; the controller's config "
                            f"{cfg.source} is a {cfg.kind}")
        # the bus is the controller's: the plant runs at the master's rate and sync window
        return dataclasses.replace(plant, bus=cfg.bus)

    def _tip_changes(self, opts: SessionOptions, cfg: RobotConfig) -> tuple:
        """The plant's tip body changes: ``--event`` and ``--pick-mass`` (its times from the loop's first cycle,
        after the lockstep start-up's SYNCs: in real time the start-up may take a few SYNCs more)."""
        from fivebar_hil.plant.events import TipChange, check_changes, parse_event, pick_and_place_changes

        changes = [e if isinstance(e, TipChange) else parse_event(e) for e in opts.events]
        if opts.pick_mass:
            from fivebar_hil.cycle.sim_port import startup_syncs

            offset = startup_syncs(cfg)[0] / self.rate
            changes += pick_and_place_changes(cfg, self.plant_cfg, opts.trajectory, opts.pick_mass, offset)
        return check_changes(self.plant_cfg, changes)

    @staticmethod
    def _parse_faults(specs, cfg: RobotConfig) -> tuple:
        """The plant's faults (``--fault`` strings or parsed specs, checked against the robot), before any bus."""
        if not specs:
            return ()
        from fivebar_hil.plant.faults import FaultSpec, check_targets, parse_fault

        def one(f):
            try:
                return check_targets(f, cfg) if isinstance(f, FaultSpec) else parse_fault(f, cfg)
            except UserError as e:
                raise UserError(f"--{e}") from None            # "--fault 'SPEC': ..."

        return tuple(one(f) for f in specs)

    def _open_embedded(self, cfg: RobotConfig):
        """The embedded plant on a virtual channel, and the master's bus handle on it."""
        from fivebar_hil.plant.simulator import PlantSimulator

        channel = self.opts.embedded_channel or f"fivebar-embedded-{uuid.uuid4().hex[:8]}"
        self.channel = channel
        # python-can's configuration (environment, files) is for real buses: never for the embedded one
        self._plant_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        late = self.opts.plant_late_rpdo_limit
        if late is None and self.mode.lockstep:
            # lockstep: the plant takes each cycle's RPDO at the SYNC the master sends after it, so
            # "late" against the wall clock means a busy machine, not a command the drive missed
            late = 0
        kw = {} if late is None else {"late_rpdo_limit": late}
        self.plant = PlantSimulator(self._plant_bus, self.plant_cfg, seed=self.opts.seed,
                                    tpdo_delay_us=self.opts.tpdo_delay_us, faults=self.faults,
                                    lockstep=self.mode.lockstep, tip_changes=self.tip_changes, **kw)
        self.plant.start()
        # own frames come back so that the CAN trace holds both directions
        return can.Bus(interface="virtual", channel=channel, receive_own_messages=True, ignore_config=True)

    def _spawn_plant_process(self) -> None:
        """The embedded plant as its own process (real-time runs), started now: it gets ready while this process
        designs the controller."""
        from fivebar_hil.plant.process import PlantProcess

        self.plant = plant = PlantProcess(self.plant_cfg, seed=self.opts.seed, tpdo_delay_us=self.opts.tpdo_delay_us,
                                          faults=self.faults, tip_changes=self.tip_changes,
                                          late_rpdo_limit=self.opts.plant_late_rpdo_limit)
        self.channel = plant.channel
        plant.spawn()

    def _open_plant_process(self):
        """The master's handle on the plant process's local bus, once the plant is ready."""
        from fivebar_hil.plant.process import INTERFACE

        plant = self.plant
        plant.log_copy = self.run_path / "plant.log"
        plant.wait_ready()
        return can.Bus(interface=INTERFACE, channel=plant.channel, receive_own_messages=True, ignore_config=True)

    def close(self) -> None:
        """Let go of what the constructor took when :meth:`execute` will not run (it lets go itself): the plant
        process started early, the machine's real-time lock."""
        if self.plant is not None and self.opts.uses_plant_process and self.result is None:
            self.plant.stop()
        if self.live is not None and self.result is None:
            self.live.close()
        if self.extra is not None and self.result is None:
            self.extra.cancel()
            self.extra.wait()
        if self.sync_producer is not None and self.result is None:
            self.sync_producer.close()
        if self._lock is not None:
            self._lock.release()

    def execute(self):
        """Open the bus, start the devices, run the loop, stop safely; returns the loop result.

        Whatever ends the run (completion, a fault, a signal, an exception, a start-up
        failure), the drives get the safe stop, the log gets everything recorded, and
        ``error.txt`` in the run directory gets the traceback of an exception.
        """
        from fivebar_hil.cycle.loop import LoopResult

        lock, self._lock = self._lock, None
        sig = self.signals if self.signals is not None else StopSignals()
        own = self.signals is None
        if own:
            sig.__enter__()
        sig.mode = SignalMode.RAISE
        self._plant_bus = None
        hw = None
        refused: _Refused | None = None
        import datetime

        self.started_utc = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="milliseconds") \
            .replace("+00:00", "Z")
        try:
            try:
                self.result = self._run(sig)
            except _Refused as e:
                refused = e
            except StopRequested as e:
                self.result = LoopResult()
                self.result.stop(self._fault(FaultKind.SIGNAL, e.signame, hw))
            except DeviceError as e:
                self.startup_error = f"start-up failed: {e}"
                self.result = LoopResult()
                self.result.stop(self._fault(FaultKind.STARTUP, self.startup_error, hw, getattr(e, "node_id", None)))
            except Exception as e:  # noqa: BLE001 - stop safely, report in one line, keep the traceback
                import traceback

                self.result = LoopResult(exception=e, traceback=traceback.format_exc())
                text = " ".join(str(e).split())
                self.result.stop(self._fault(FaultKind.EXCEPTION, f"error before the loop: {type(e).__name__}"
                                             + (f": {text}" if text else ""), hw))
        finally:
            sig.mode = SignalMode.HOLD
            self._finish()
            if lock is not None:
                lock.release()
            if refused is not None and self.run_dir is not None:
                self.run_dir.release()
                self.run_dir = None
                if not self.opts.log_dir:
                    self.log_dir = None
            if own:
                sig.__exit__(None, None, None)
            self._hand_over_files()
        if refused is not None:
            raise UserError(str(refused))
        return self.result

    def _hand_over_files(self) -> None:
        """The extra files' writer gets the run directory, its records complete (it writes while the run plots);
        a run without one: it ends with nothing written."""
        if self.extra is None:
            return
        if self.run_dir is not None:
            self.extra.go(self.run_path)
        else:
            self.extra.cancel()

    def provenance(self, argv: list[str] | None = None) -> dict[str, Any]:
        """What made the run, for its summary: version, start time, command line, config and its hash, bus,
        rate, trajectory, controller (see docs/run-files.md)."""
        import hashlib
        import json as _json
        import shlex

        from fivebar_hil import __version__
        from fivebar_hil.records.runrecord import config_to_dict

        opts, cfg = self.opts, self.cfg
        resolved = _json.dumps(config_to_dict(cfg), sort_keys=True, separators=(",", ":"), default=str)
        if opts.uses_plant_process:
            bus = {"interface": "local", "channel": self.channel, "bitrate": None, "plant": "process"}
        elif opts.embedded:
            bus = {"interface": "virtual", "channel": self.channel, "bitrate": None}
        else:
            from drivers.network import bus_kwargs

            c: dict[str, Any] = bus_kwargs(opts.interface, opts.channel, opts.bitrate)
            try:
                c = dict(can.util.load_config(config=dict(c)))
            except Exception:  # noqa: BLE001 - only for the record
                pass
            bus = {"interface": c.get("interface"), "channel": c.get("channel"), "bitrate": c.get("bitrate")}
        traj: dict[str, Any] = {"trajectory": opts.trajectory}
        path = Path(opts.trajectory)
        if path.is_file():
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            traj["trajectory_sha256"] = h.hexdigest()
        return {"version": __version__, "started_utc": self.started_utc,
                "command_line": shlex.join(argv) if argv else None,
                "config": cfg.name, "config_source": str(cfg.source),
                "config_sha256": hashlib.sha256(resolved.encode()).hexdigest(),
                "seed": int(opts.seed), "embedded": opts.embedded, **bus, "config_bitrate": int(cfg.bus.bitrate),
                "rate_hz": float(self.rate), **traj, "controller": getattr(self, "controller_name", None)}

    def plot_info(self) -> Any:
        """What the run's plots say about it: controller, seed, plant, the drives' limits, the residual window."""
        from fivebar_hil.records.plots import PlotInfo

        plant = self.plant_cfg
        where = "real drives" if not self.opts.embedded else \
            f"{plant.name} ({plant.source})" if plant is not self.cfg else f"{plant.name} (the controller's)"
        return PlotInfo(self.controller_name, int(self.opts.seed), where, [float(v) for v in self.manager.tau_max],
                        float(self.trajectory.t_end_of_last_move))

    @property
    def run_path(self) -> Path:
        """The claimed run directory (a RuntimeError before :meth:`execute` claimed it)."""
        if self.run_dir is None:
            raise RuntimeError("the run directory is claimed by execute()")
        return self.run_dir.path

    @property
    def log_dir_created(self) -> bool:
        """True once the run directory is claimed (and kept)."""
        return self.run_dir is not None

    def _claim_log_dir(self) -> None:
        opts = self.opts
        try:
            self.run_dir = claim(opts.log_dir, overwrite=opts.overwrite, prefix=opts.log_prefix,
                                 option=opts.log_dir_option)
        except UserError as e:
            raise _Refused(str(e)) from None
        self.log_dir = self.run_dir.path

    def _fault(self, kind: FaultKind, detail: str, hw, node: int | None = None):
        from fivebar_hil.faults import Fault

        hw = hw or self.hardware
        t = round(hw.syncs_sent / self.rate, 9) if hw is not None and hw.master.sync.count else None
        return Fault(kind, detail, node, t=t)

    def _run(self, sig: StopSignals):
        """Run directory, bus, log, master and loop; the devices' start-up; the loop's cycles."""
        from fivebar_hil.cycle.loop import ControlLoop

        self._claim_log_dir()
        self.bus = self._open_bus()
        self._network = network = open_network(self.bus)
        log = self._open_log(network)
        if self.mode.realtime:
            # from the start-up on, the threads that produce and consume heartbeats (the bus receiver with
            # the master heartbeat, an embedded plant's) do not lose their CPU to the machine's load
            from fivebar_hil.machine.realtime import realtime_threads

            self.realtime_note = realtime_threads(70)
        self.hardware = hw = self._hardware(network)
        self._loop = loop = ControlLoop(hw, self.manager, log, status=self.status, on_start=self.on_loop_start)
        loop.prepare(self.n_cycles)      # before the drives are enabled: no pause between enable and cycle 0
        if self.on_startup is not None:
            self.on_startup()
        self._write_record(None)         # before the start-up: nothing to write between enable and cycle 0
        if self.mode.realtime:
            # the garbage now, before any heartbeat is produced or consumed: the loop start then has no
            # full collection to do (it holds the interpreter, and the heartbeats with it)
            from fivebar_hil.machine.realtime import collect_now

            collect_now()
            self._collected = True
        hw.start(enable_timeout=self._power_timeouts()[1], holding_torque=self.manager.holding_torque)
        sig.target = loop.request_stop
        sig.mode = SignalMode.FLAG
        if sig.received:               # arrived between the start-up and now
            loop.request_stop(sig.received)
        return loop.run(self.n_cycles)

    def _open_bus(self) -> can.BusABC:
        """The run's bus: the embedded plant's (in this process or its own), or the one named (-i/-c)."""
        opts = self.opts
        if opts.uses_plant_process:
            return self._open_plant_process()
        if opts.embedded:
            return self._open_embedded(self.cfg)
        try:
            try:
                return open_bus(opts.interface, opts.channel, opts.bitrate, receive_own_messages=True)
            except BusError as e:
                if "own messages" not in str(e):
                    raise
                # an interface without the option (udp_multicast loops its frames back by itself)
                return open_bus(opts.interface, opts.channel, opts.bitrate)
        except BusError as e:
            where = f" [the bus: {opts.bus_origin}]" if opts.bus_origin else ""
            raise _Refused(str(e).replace(", receive_own_messages=True", "") + where) from None

    def _open_log(self, network) -> Any:
        """The run log (cycles.csv, can.log), fed every frame of the bus off the cycle's path."""
        from fivebar_hil.cycle.loop import log_columns
        from fivebar_hil.records.runlog import CycleLog, RunStats, plot_columns

        cfg, opts = self.cfg, self.opts
        cols = log_columns(cfg.n_joints)
        stats = RunStats({c: i for i, c in enumerate(cols)}, cfg.n_joints,
                         window_start=float(self.trajectory.t_end_of_last_move))
        self.log = log = CycleLog(self.run_path, cols, keep=opts.keep_columns, stats=stats,
                                  plot_columns=plot_columns(cfg.n_joints), wait_for_writer=self.mode.lockstep,
                                  by_loop=opts.loop_writes_log, live=self.live)
        trace = _TraceListener(log)
        if isinstance(network.notifier, BusReceiver):
            network.notifier.add_listener(trace, deferred=True)     # off the cycle's path, in bus order
        else:
            network.notifier.add_listener(trace)
        return log

    def _power_timeouts(self) -> tuple[float, float]:
        """(one CiA 402 transition, the whole power sequence) in s: a transition may take a few cycles (at low
        rates more than ``[bus] transition_timeout_ms``); the sequence gets six configured ones, at least 3 s."""
        configured = self.cfg.bus.transition_timeout_ms / 1000.0
        return max(configured, 10.0 / self.rate), max(3.0, 6 * configured)

    def _hardware(self, network) -> Any:
        """The master on ``network`` as the loop's CANopen port."""
        from drivers.master import Master
        from fivebar_hil.cycle.canopen_port import CanopenHardware
        from fivebar_hil.machine.realtime import spare_cpu

        cfg, opts, mode = self.cfg, self.opts, self.mode
        transition_timeout, _ = self._power_timeouts()
        if self.sync_producer is None:
            self.sync_producer = self._producer()        # the in-process plant's virtual bus: a thread
        master = Master(network, master_setup(cfg), transition_timeout=transition_timeout, lockstep=mode.lockstep,
                        producer=self.sync_producer)
        # no busy wait for the feedback when the plant in this process answers only once the loop gives up
        # the interpreter, nor on a single CPU (the loop would hold the CPU the frames' sender needs)
        busy = cfg.bus.busy_wait_us * 1e-6 if spare_cpu() and not opts.plant_in_this_process else 0.0
        return CanopenHardware(master, mode, self.plant if opts.truth else None, busy_wait_s=busy)

    def _producer(self) -> Any:
        """The SYNC producer of a real-time run (``[bus] sync_producer``; None: the loop sends the SYNC): by default a
        process of its own with its own handle on the run's bus, on the loop's CPU at a priority above it; on
        python-can's in-process virtual bus (``--plant-in-process``) the loop (a thread there would share the
        interpreter with the loop and the plant), unless ``thread`` is asked for."""
        from drivers.network import bus_kwargs
        from drivers.producer import CyclicProducer, ProducerKind, ProducerSetup
        from fivebar_hil.machine.realtime import loop_cpu

        cfg, opts = self.cfg, self.opts
        choice = cfg.bus.sync_producer
        if self.mode.lockstep or choice == "loop":
            return None
        kw: dict[str, Any]
        if opts.uses_plant_process:
            kw = {"interface": "local", "channel": self.channel}
        elif opts.embedded:
            kw = {"interface": "virtual", "channel": self.channel, "ignore_config": True}
        else:
            kw = bus_kwargs(opts.interface, opts.channel, opts.bitrate)
            try:
                kw = {k: v for k, v in can.util.load_config(config=dict(kw)).items() if v is not None}
            except Exception:  # noqa: BLE001 - the bus opened with these: the producer gets what was given
                pass
        if choice == "auto" and kw.get("interface") == "virtual":
            return None        # in-process: a thread would share the interpreter with the loop (and the plant)
        kind = "process" if choice == "auto" else choice
        cpu = loop_cpu()
        setup = ProducerSetup(cfg.bus.period, cfg.bus.heartbeat_ms / 1000.0, cfg.bus.master_node_id,
                              cpus=() if cpu is None else (cpu,), bus=kw)
        return CyclicProducer(ProducerKind(kind), setup)

    def device_notes(self) -> list[str]:
        """The start-up's notes worth a line: objects a device's EDS lists that it lacks, a drive's own mapping
        used."""
        hw = self.hardware
        if hw is None:
            return []
        return [f"node {d.node_id}: {n}" for d in hw.master.devices for n in d.report.notes
                if "absent from the device" in n or "read-only on this device" in n]

    def producer_summary(self) -> dict[str, Any] | None:
        """What the SYNC producer did (None when the loop sent the SYNC): its kind, conditions and counts."""
        hw = self.hardware
        p = None if hw is None else hw.master.producer
        if p is None:
            return None
        st = getattr(p, "stats_at_close", None) or p.stats()
        return {"kind": p.kind.value, "conditions": p.conditions, "heartbeat": hw.master.heartbeat_source,
                "syncs": st.syncs, "rpdo_repeats": st.repeats, "heartbeats": st.heartbeats,
                "send_errors": st.send_errors, "worst_lateness_s": st.worst_lateness_s,
                "longest_interval_s": st.longest_interval_s,
                "leave_notes": list(hw.master.leave_notes)}

    def _write_record(self, hw) -> None:
        """``run.json``: config, options, start SYNC and PDO layout, for replay and identification.

        Written before the start-up with the layout the harness configures (``loop_start_sync`` null),
        and again after the safe stop with the layout read back from the devices and the loop's first SYNC.
        """
        from fivebar_hil.records.runrecord import config_to_dict, default_layout, layout_of, write_record

        o = self.opts
        rec = {"config": config_to_dict(self.cfg), "config_source": self.cfg.source,
               "controller": self.controller_name, "controller_params": self._controller_params,
               "plant_config": (config_to_dict(self.plant_cfg)
                                if o.embedded and self.plant_cfg is not self.cfg else None),
               "trajectory": o.trajectory, "damping": o.damping, "estimator": o.estimator,
               "rate_hz": self.rate, "seed": o.seed, "embedded": o.embedded, "n_cycles": self.n_cycles,
               "max_missing_cycles": o.max_missing_cycles,
               "loop_start_sync": None, "layout": default_layout(self.cfg),
               "tip_changes": [c.as_dict() for c in self.tip_changes], "pick_mass": o.pick_mass or None}
        if hw is not None and self.result is not None and hw.master.io is not None:
            rec["loop_start_sync"] = int(round(self.result.loop_start_s * self.rate))
            rec["layout"] = layout_of(hw.master)
        try:
            write_record(self.run_path, rec)
        except OSError as e:
            print(f"warning: cannot write {self.run_path / 'run.json'}: {e.strerror}", file=sys.stderr)

    def _finish(self) -> None:
        """Safe stop, bus and log closed, faults gathered, error.txt written (each step on its own)."""
        from fivebar_hil.cycle.loop import LoopResult

        if getattr(self, "_collected", False):
            from fivebar_hil.machine.realtime import resume_collection

            resume_collection()      # the loop's end did it already unless the start-up failed
            self._collected = False
        if self.result is None:          # not an Exception (SystemExit, an interrupt outside the main thread)
            self.result = LoopResult()
            self.result.stop(self._fault(FaultKind.EXCEPTION, "interrupted", self.hardware))
        if self.hardware is not None:
            self._stop_hardware(self.hardware)
        if self.sync_producer is not None:
            self.sync_producer.close()         # closed with the master; here when the master never came
        network = getattr(self, "_network", None)
        if network is not None:
            network.disconnect()  # stops the notifier (and the trace) before the log closes
        elif self.bus is not None:
            self.bus.shutdown()
        if self.log is not None:
            self.log.close()
        if self.live is not None:
            self.live_report = self.live.close()
        if self.plant is not None:
            self.plant.stop()                # a plant process hands over its results when it stops
            injected = getattr(self.plant, "injected", None)
            if injected is not None:
                self.result.faults.extend({"source": "plant", **d} for d in injected())
        if self._plant_bus is not None:
            self._plant_bus.shutdown()
        self._write_error()

    def _stop_hardware(self, hw) -> None:
        """The safe stop (its problems among the run's faults), the master closed, run.json written again."""
        res = self.result
        try:
            self.safe_stop_s = hw.safe_stop()
            self.stop_report = hw.stop_report
        except Exception as e:  # noqa: BLE001 - the bus may be gone; the summary says so
            print(f"warning: safe stop incomplete: {e}", file=sys.stderr)
            res.faults.append(self._fault(FaultKind.SAFE_STOP, f"safe stop incomplete: {e}", hw).as_dict())
        if self.stop_report is not None:
            for node, line in self.stop_report.problems():
                res.faults.append(self._fault(FaultKind.SAFE_STOP, line, hw, node).as_dict())
        try:
            hw.close()
        except Exception as e:  # noqa: BLE001
            print(f"warning: closing the master: {e}", file=sys.stderr)
        if res.cycles:
            self._write_record(hw)

    def _write_error(self) -> None:
        """``error.txt`` in the run directory with the traceback of an exception that ended the run."""
        res = self.result
        if res.traceback and self.run_dir is not None:
            try:
                (self.run_path / "error.txt").write_text(res.traceback)
            except OSError as e:
                print(f"warning: cannot write {self.run_path / 'error.txt'}: {e.strerror}", file=sys.stderr)
