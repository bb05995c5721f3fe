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

The embedded plant's bus is a python-can ``virtual`` channel named
:attr:`Session.channel` (``$FIVEBAR_HIL_EMBEDDED_CHANNEL`` if set, else a fresh
unique name): another bus handle in the same process on that channel sees all
the traffic and can add frames to it.
"""
from __future__ import annotations

import dataclasses
import math
import os
import signal
import sys
import threading
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import can
import numpy as np

from drivers.errors import BusError, DeviceError
from drivers.network import BusReceiver, open_bus, open_network

from .busload import SHARED_RPDO_IN_CONFIG, check_rate, require_fits
from .config import RobotConfig, load_config
from .errors import UserError
from .devices import joint_scaling, master_setup
from .rundir import RunDir, check_log_dir, claim
from .hardware import FaultKind

#: environment variable naming the embedded plant's virtual CAN channel (tests put a second handle on it)
EMBEDDED_CHANNEL_ENV = "FIVEBAR_HIL_EMBEDDED_CHANNEL"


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


class StopSignals:
    """SIGINT and SIGTERM as stop requests, for as long as the context lasts.

    :attr:`mode`: ``"raise"`` (the handler raises :class:`StopRequested`, once),
    ``"flag"`` (it calls :attr:`target` with the signal's name: the loop's
    ``request_stop``), ``"hold"`` (it only records).  :attr:`received` is the first
    signal's name.  Outside the main thread (signals cannot be handled there) the
    context does nothing.
    """

    def __init__(self, mode: str = "raise"):
        self.mode = mode
        self.target: Callable[[str], None] | None = None
        self.received: str | None = None
        self._raised = False
        self._old: dict = {}

    def _handler(self, num: int, frame) -> None:
        name = signal.Signals(num).name
        if self.received is None:
            self.received = name
        if self.mode == "raise" and not self._raised:
            self._raised = True
            raise StopRequested(name)
        if self.mode == "flag" and self.target is not None:
            self.target(name)

    def __enter__(self) -> "StopSignals":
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
    #: the option that named ``log_dir``, for messages (``--log-dir``, ``--report``)
    log_dir_option: str = "--log-dir"
    #: prefix of the default run directory's name (``runs/<prefix><date-time>``)
    log_prefix: str = ""
    #: the embedded plant's own robot description (a file, a builtin name or a RobotConfig); None: the
    #: controller's.  The plant differs, the controller keeps the description it was designed for.
    plant_config: object = None
    #: real-time runs on the embedded plant: the plant as its own process on a local bus (True), in the
    #: loop's process on a virtual bus (False); None: its own process unless $FIVEBAR_HIL_EMBEDDED_CHANNEL
    #: names a virtual channel.  Lockstep runs always have it in-process (deterministic).
    plant_process: bool | None = None

    @property
    def embedded(self) -> bool:
        return self.interface is None and self.channel is None

    @property
    def uses_plant_process(self) -> bool:
        """The embedded plant runs as a process of its own (a real-time run; see ``plant_process``)."""
        if not (self.embedded and self.realtime):
            return False
        if self.plant_process is None:
            return not os.environ.get(EMBEDDED_CHANNEL_ENV)
        return bool(self.plant_process)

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
    at the initial pose (:func:`fivebar_hil.stability.closed_loop_radius`) has a spectral
    radius below 1.
    """
    rate = cfg.bus.rate_hz
    f1 = float(design.modes.omega[0]) / (2 * math.pi)
    floor = MIN_RATE_PER_MODE * f1
    if rate < floor:
        raise UserError(f"--rate {rate:g}: too slow for the model: the loop needs at least {floor:.1f} Hz "
                        f"({MIN_RATE_PER_MODE:g} x the link's first mode, {f1:.2f} Hz)")
    if cfg.kind == "fivebar":
        from .stability import closed_loop_radius, default_controller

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
    if cfg.kind != "fivebar":
        return None, None

    from .model.rigid import RigidFiveBar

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
        from controllers.trajectory import trajectory_from_spec

        from .control import build_host
        from .design import design_loop

        self.opts = opts
        self.cfg = cfg = with_rate(load_config(opts.config), opts.rate)
        self.rate = cfg.bus.rate_hz
        self.plant_cfg = self._plant_config(opts, cfg)
        if opts.duration is not None and not (math.isfinite(opts.duration) and opts.duration > 0):
            raise UserError(f"--duration {opts.duration:g}: must be a positive number of seconds")
        if not (math.isfinite(opts.tpdo_delay_us) and opts.tpdo_delay_us >= 0):
            raise UserError(f"--plant-tpdo-delay-us {opts.tpdo_delay_us:g}: must be a number of us >= 0")
        if opts.tpdo_delay_us and not opts.embedded:
            raise UserError("--plant-tpdo-delay-us works on the embedded plant only (give it to `fivebar-hil plant`)")
        if opts.faults and not opts.embedded:
            raise UserError("--fault works on the embedded plant only; with -i/-c the faults are injected with "
                            "`fivebar-hil plant --fault`")
        if isinstance(opts.max_missing_cycles, bool) or not isinstance(opts.max_missing_cycles, int) \
                or not 1 <= opts.max_missing_cycles <= 1000:
            raise UserError(f"--max-missing-cycles {opts.max_missing_cycles}: must be a whole number of cycles "
                            "in [1, 1000]")
        late = opts.plant_late_rpdo_limit
        if late is not None and (isinstance(late, bool) or not isinstance(late, int) or late < 0):
            raise UserError(f"--plant-late-rpdo-limit {late}: must be a whole number >= 0 (0 = never)")
        if late is not None and not opts.embedded:
            raise UserError("--plant-late-rpdo-limit works on the embedded plant only (give --late-rpdo-limit to "
                            "`fivebar-hil plant`)")
        check_seed(opts.seed)
        self.faults = self._parse_faults(opts.faults, cfg)
        from drivers.heartbeat import heartbeat_times_problem

        problem = heartbeat_times_problem(cfg.bus.heartbeat_ms, cfg.bus.heartbeat_consumer_ms, cfg.bus.period)
        if problem:
            raise UserError(f"{cfg.source}: [bus] heartbeat_consumer_ms = {cfg.bus.heartbeat_consumer_ms}: {problem}")
        # the bitrate the bus runs at: -b / CAN_BITRATE / python-can's configuration, else the config's
        self.busload = check_rate(cfg, bitrate=opts.bitrate)
        self.warning = require_fits(self.busload, opts.force, shared_rpdo_hint=SHARED_RPDO_IN_CONFIG)
        torque_fn, limit = rigid_torque_check(cfg)
        self.trajectory, _ = trajectory_from_spec(opts.trajectory, cfg, torque_fn, limit)
        duration = opts.duration if opts.duration is not None else self.trajectory.duration
        self.n_cycles = max(1, int(round(duration * self.rate)))
        if self.faults:
            from .plant.faults import check_in_run

            for f in self.faults:
                try:
                    check_in_run(f, self.n_cycles / self.rate)
                except UserError as e:
                    raise UserError(f"--{e}") from None
        self.controller_name, params = self._controller_choice(opts, cfg)
        self._controller_params = dict(params)
        self.design = design_loop(cfg, self.rate)
        self.manager = build_host(cfg, self.design, self.trajectory, self.controller_name, params,
                                  estimator_mode=opts.estimator)
        check_loop_rate(cfg, self.design, self.manager)
        # a directory that cannot take the run is refused now; it is claimed (created) by execute()
        check_log_dir(opts.log_dir, opts.overwrite, opts.log_dir_option)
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

    @staticmethod
    def _controller_choice(opts: SessionOptions, cfg: RobotConfig) -> tuple[str, dict]:
        """(name, parameters) of the run's controller: the option over the config's ``[controller]`` table.

        The table's parameters go with the table's controller only; ``damping = False``
        (``--no-damping``) is a parameter of the controller (the default one takes it).
        """
        from .control import DEFAULT_CONTROLLER

        choice = cfg.controller
        name = opts.controller or choice.name or DEFAULT_CONTROLLER
        same = opts.controller is None or opts.controller == (choice.name or DEFAULT_CONTROLLER)
        params = dict(opts.controller_params) if opts.controller_params is not None else \
            (dict(choice.params) if same else {})
        if not opts.damping:
            params["damping"] = False
        return name, params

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

    @staticmethod
    def _parse_faults(specs, cfg: RobotConfig) -> tuple:
        """The plant's faults (``--fault`` strings or parsed specs, checked against the robot), before any bus."""
        if not specs:
            return ()
        from .plant.faults import FaultSpec, check_targets, parse_fault

        def one(f):
            try:
                return check_targets(f, cfg) if isinstance(f, FaultSpec) else parse_fault(f, cfg)
            except UserError as e:
                raise UserError(f"--{e}") from None            # "--fault 'SPEC': ..."

        return tuple(one(f) for f in specs)

    def _open_embedded(self, cfg: RobotConfig):
        """The embedded plant on a virtual channel, and the master's bus handle on it."""
        from .plant.simulator import PlantSimulator

        channel = os.environ.get(EMBEDDED_CHANNEL_ENV) or f"fivebar-embedded-{uuid.uuid4().hex[:8]}"
        self.channel = channel
        # python-can's configuration (environment, files) is for real buses: never for the embedded one
        self._plant_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
        late = self.opts.plant_late_rpdo_limit
        if late is None and not self.opts.realtime:
            # lockstep: the plant takes each cycle's RPDO at the SYNC the master sends after it, so
            # "late" against the wall clock means a busy machine, not a command the drive missed
            late = 0
        kw = {} if late is None else {"late_rpdo_limit": late}
        self.plant = PlantSimulator(self._plant_bus, self.plant_cfg, seed=self.opts.seed,
                                    tpdo_delay_us=self.opts.tpdo_delay_us, faults=self.faults,
                                    lockstep=not self.opts.realtime, **kw)
        self.plant.start()
        # own frames come back so that the CAN trace holds both directions
        return can.Bus(interface="virtual", channel=channel, receive_own_messages=True, ignore_config=True)

    def _open_plant_process(self):
        """The embedded plant as its own process on a local bus (real-time runs), and the master's handle."""
        from .plant.process import INTERFACE, PlantProcess

        late = self.opts.plant_late_rpdo_limit
        log_path = self.log_dir / "plant.log" if self.log_dir is not None else None
        self.plant = plant = PlantProcess(self.plant_cfg, seed=self.opts.seed, tpdo_delay_us=self.opts.tpdo_delay_us,
                                          faults=self.faults, late_rpdo_limit=late, log_path=log_path)
        self.channel = plant.channel
        plant.start()
        return can.Bus(interface=INTERFACE, channel=plant.channel, receive_own_messages=True, ignore_config=True)

    def execute(self):
        """Open the bus, start the devices, run the loop, stop safely; returns the loop result.

        Whatever ends the run (completion, a fault, a signal, an exception, a start-up
        failure), the drives get the safe stop, the log gets everything recorded, and
        ``error.txt`` in the run directory gets the traceback of an exception.
        """
        from .loop import LoopResult

        sig = self.signals if self.signals is not None else StopSignals()
        own = self.signals is None
        if own:
            sig.__enter__()
        sig.mode = "raise"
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
            sig.mode = "hold"
            self._finish()
            if refused is not None and self.run_dir is not None:
                self.run_dir.release()
                self.run_dir = None
                if not self.opts.log_dir:
                    self.log_dir = None
            if own:
                sig.__exit__(None, None, None)
        if refused is not None:
            raise UserError(str(refused))
        return self.result

    def provenance(self, argv: list[str] | None = None) -> dict[str, Any]:
        """What made the run, for its summary: version, start time, command line, config and its hash, bus,
        rate, trajectory, controller (see docs/run-files.md)."""
        import hashlib
        import json as _json
        import shlex

        from . import __version__
        from .runrecord import config_to_dict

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
        from .hardware import Fault

        hw = hw or self.hardware
        t = round(hw.syncs_sent / self.rate, 9) if hw is not None and hw.master.sync.count else None
        return Fault(kind, detail, node, t=t)

    def _run(self, sig: StopSignals):
        from drivers.master import Master

        from .hardware import CanopenHardware
        from .loop import ControlLoop, log_columns
        from .runlog import CycleLog, RunStats, plot_columns

        cfg, opts = self.cfg, self.opts
        self._claim_log_dir()
        if opts.uses_plant_process:
            self.bus = bus = self._open_plant_process()
        elif opts.embedded:
            self.bus = bus = self._open_embedded(cfg)
        else:
            try:
                try:
                    self.bus = bus = open_bus(opts.interface, opts.channel, opts.bitrate, receive_own_messages=True)
                except BusError as e:
                    if "own messages" not in str(e):
                        raise
                    # an interface without the option (udp_multicast loops its frames back by itself)
                    self.bus = bus = open_bus(opts.interface, opts.channel, opts.bitrate)
            except BusError as e:
                raise _Refused(str(e).replace(", receive_own_messages=True", "")) from None
        self._network = network = open_network(bus)
        cols = log_columns(cfg.n_joints)
        index = {c: i for i, c in enumerate(cols)}
        stats = RunStats(index, cfg.n_joints, window_start=float(self.trajectory.t_end_of_last_move))
        realtime = opts.realtime or not opts.embedded
        self.log = log = CycleLog(self.log_dir, cols, keep=opts.keep_columns, stats=stats,
                                  plot_columns=plot_columns(cfg.n_joints), wait_for_writer=not realtime,
                                  by_loop=opts.loop_writes_log)
        trace = _TraceListener(log)
        if isinstance(network.notifier, BusReceiver):
            network.notifier.add_listener(trace, deferred=True)     # off the cycle's path, in bus order
        else:
            network.notifier.add_listener(trace)
        if realtime:
            # from the start-up on, the threads that produce and consume heartbeats (the bus receiver with
            # the master heartbeat, an embedded plant's) do not lose their CPU to the machine's load
            from .realtime import realtime_threads

            self.realtime_note = realtime_threads(70)
        # a CiA 402 transition may take a few cycles: at low rates, more than the 0.5 s default
        transition_timeout = max(0.5, 10.0 / self.rate)
        master = Master(network, master_setup(cfg), transition_timeout=transition_timeout, lockstep=not realtime)
        # no busy wait for the feedback when the plant in this process answers only once the loop gives up
        # the interpreter, nor on a single CPU (the loop would hold the CPU the frames' sender needs)
        from .realtime import spare_cpu

        busy = cfg.bus.busy_wait_us * 1e-6 if spare_cpu() and not opts.plant_in_this_process else 0.0
        self.hardware = hw = CanopenHardware(master,
                                             self.plant if self.opts.truth else None,
                                             max_missing_cycles=opts.max_missing_cycles, lockstep=not realtime,
                                             busy_wait_s=busy)
        self._loop = loop = ControlLoop(hw, self.manager, log, 1.0 / self.rate, realtime=realtime,
                                        status=self.status, on_start=self.on_loop_start)
        loop.prepare(self.n_cycles)      # before the drives are enabled: no pause between enable and cycle 0
        if self.on_startup is not None:
            self.on_startup()
        self._write_record(None)         # before the start-up: nothing to write between enable and cycle 0
        if realtime:
            # the garbage now, before any heartbeat is produced or consumed: the loop start then has no
            # full collection to do (it holds the interpreter, and the heartbeats with it)
            from .realtime import collect_now

            collect_now()
            self._collected = True
        hw.start(lockstep=not realtime, holding_torque=self.manager.holding_torque)
        sig.target = loop.request_stop
        sig.mode = "flag"
        if sig.received:               # arrived between the start-up and now
            loop.request_stop(sig.received)
        return loop.run(self.n_cycles)

    def _write_record(self, hw) -> None:
        """``run.json``: config, options, start SYNC and PDO layout, for replay and identification.

        Written before the start-up with the layout the harness configures (``loop_start_sync`` null),
        and again after the safe stop with the layout read back from the devices and the loop's first SYNC.
        """
        from .runrecord import config_to_dict, default_layout, layout_of, write_record

        o = self.opts
        rec = {"config": config_to_dict(self.cfg), "config_source": self.cfg.source,
               "controller": self.controller_name, "controller_params": self._controller_params,
               "plant_config": (config_to_dict(self.plant_cfg)
                                if o.embedded and self.plant_cfg is not self.cfg else None),
               "trajectory": o.trajectory, "damping": o.damping, "estimator": o.estimator,
               "rate_hz": self.rate, "seed": o.seed, "embedded": o.embedded, "n_cycles": self.n_cycles,
               "loop_start_sync": None, "layout": default_layout(self.cfg)}
        if hw is not None and self.result is not None and hw.master.io is not None:
            rec["loop_start_sync"] = int(round(self.result.loop_start_s * self.rate))
            rec["layout"] = layout_of(hw.master)
        try:
            write_record(self.log_dir, rec)
        except OSError as e:
            print(f"warning: cannot write {self.log_dir / 'run.json'}: {e.strerror}", file=sys.stderr)

    def _finish(self) -> None:
        """Safe stop, bus and log closed, faults gathered, error.txt written (each step on its own)."""
        from .loop import LoopResult

        if getattr(self, "_collected", False):
            from .realtime import resume_collection

            resume_collection()      # the loop's end did it already unless the start-up failed
            self._collected = False
        hw = self.hardware
        if self.result is None:          # not an Exception (SystemExit, an interrupt outside the main thread)
            self.result = LoopResult()
            self.result.stop(self._fault(FaultKind.EXCEPTION, "interrupted", hw))
        res = self.result
        if hw is not None:
            try:
                self.safe_stop_s = hw.safe_stop()
                self.stop_report = hw.stop_report
            except Exception as e:  # noqa: BLE001 - the bus may be gone; the summary says so
                print(f"warning: safe stop incomplete: {e}", file=sys.stderr)
                res.faults.append(self._fault(FaultKind.SAFE_STOP, f"safe stop incomplete: {e}", hw).as_dict())
            if self.stop_report is not None:
                for line in self.stop_report.problems():
                    node = int(line.split()[1].rstrip(":")) if line.startswith("node ") else None
                    res.faults.append(self._fault(FaultKind.SAFE_STOP, line, hw, node).as_dict())
            try:
                hw.close()
            except Exception as e:  # noqa: BLE001
                print(f"warning: closing the master: {e}", file=sys.stderr)
            if self.result is not None and self.result.cycles:
                self._write_record(hw)
        network = getattr(self, "_network", None)
        if network is not None:
            network.disconnect()  # stops the notifier (and the trace) before the log closes
        elif self.bus is not None:
            self.bus.shutdown()
        if self.log is not None:
            self.log.close()
        if self.plant is not None:
            self.plant.stop()                # a plant process hands over its results when it stops
            injected = getattr(self.plant, "injected", None)
            if injected is not None:
                res.faults.extend({"source": "plant", **d} for d in injected())
        if self._plant_bus is not None:
            self._plant_bus.shutdown()
        if res.traceback and self.log_dir is not None and self.run_dir is not None:
            try:
                (self.log_dir / "error.txt").write_text(res.traceback)
            except OSError as e:
                print(f"warning: cannot write {self.log_dir / 'error.txt'}: {e.strerror}", file=sys.stderr)
