"""The closed loop without the bus: lockstep CAN runs reproduced in one thread, for sweeps and identification.

:func:`simulate` runs the loop (:class:`~fivebar_hil.cycle.loop.ControlLoop`, its supervisor, the controller
host) on the bus-less port (:class:`~fivebar_hil.cycle.sim_port.SimulatedHardware`: the plant's mechanics and
sensor models behind the drivers' PDO codecs).  The result is the same per-cycle record and the same summary as
``run --json`` for the same description, plant, rate, trajectory and seed (``vcan_tests/sim`` checks it
against the CAN path, value for value); what only the bus has (the timing columns, the safe stop) is left out.
Faults are not injected here; the tip body's changes (a part gripped or released) are.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fivebar_hil.config import RobotConfig, load_config
from fivebar_hil.control.design import LoopDesign, design_loop
from fivebar_hil.control.host import build_host
from fivebar_hil.control.registry import controller_choice
from fivebar_hil.cycle.loop import ControlLoop, LoopResult, log_columns
from fivebar_hil.cycle.port import RunMode
from fivebar_hil.cycle.sim_port import SimulatedHardware, startup_syncs
from fivebar_hil.errors import UserError
from fivebar_hil.machine.blas import with_one_blas_thread
from fivebar_hil.plant.events import TipChange, parse_event, pick_and_place_changes
from fivebar_hil.records.runlog import MemoryLog
from fivebar_hil.records.summary import summarize
from fivebar_hil.runners.session import rigid_torque_check, with_rate


@dataclass
class SimResult:
    """A bus-less run: per-cycle rows (as ``cycles.csv``), the loop result and the summary."""

    log: MemoryLog
    result: LoopResult
    summary: dict[str, Any] = field(default_factory=dict)
    #: cycles of the whole move (the run's length when no check stops it)
    planned_cycles: int = 0
    #: SYNCs of the start-up before the loop's first cycle
    loop_start_sync: int = 0

    @property
    def columns(self) -> list[str]:
        return self.log.columns

    @property
    def data(self) -> np.ndarray:
        return self.log.data

    @property
    def n(self) -> int:
        return self.log.n

    def column(self, name: str) -> np.ndarray:
        return self.log.column(name)

    def write_cycles(self, path: Path) -> None:
        """Write the rows as a ``cycles.csv`` (the run log's number format)."""
        self.log.write_csv(path)


@dataclass
class _Setup:
    """What a run needs that does not depend on the plant: controller design, trajectory, its length."""

    cfg: RobotConfig
    trajectory: Any
    design: LoopDesign
    n_cycles: int


_SETUP_CACHE: dict[tuple, _Setup] = {}


def _setup(cfg: RobotConfig, trajectory: str, duration: float | None) -> _Setup:
    """Design and trajectory for the controller's description (cached: sweeps reuse them)."""
    from controllers.trajectory import trajectory_from_spec

    key = (cfg, trajectory, duration)
    s = _SETUP_CACHE.get(key)
    if s is None:
        if len(_SETUP_CACHE) >= 16:          # a sweep designing per point (--matched): keep memory bounded
            _SETUP_CACHE.clear()
        torque_fn, limit = rigid_torque_check(cfg)
        traj, _ = trajectory_from_spec(trajectory, cfg, torque_fn, limit)
        d = duration if duration is not None else traj.duration
        s = _SETUP_CACHE[key] = _Setup(cfg, traj, design_loop(cfg, cfg.bus.rate_hz),
                                       max(1, int(round(d * cfg.bus.rate_hz))))
    return s


def resolve(config: str | RobotConfig | None, rate: float | None) -> RobotConfig:
    cfg = config if isinstance(config, RobotConfig) else load_config(config)
    return with_rate(cfg, rate)


def _plant_of(cfg: RobotConfig, plant_config: str | RobotConfig | None) -> RobotConfig:
    """The plant's description on the controller's bus settings (rate, sync window), as ``run --plant-config``."""
    if plant_config is None:
        return cfg
    plant = plant_config if isinstance(plant_config, RobotConfig) else load_config(plant_config)
    return dataclasses.replace(plant, bus=cfg.bus)


@with_one_blas_thread
def simulate(config: str | RobotConfig | None = None, *, plant_config: str | RobotConfig | None = None,
             rate: float | None = None, trajectory: str = "pick-and-place", duration: float | None = None,
             damping: bool = True, seed: int = 0, estimator: str = "fast",
             max_missing_cycles: int = 3, controller: str | None = None,
             controller_params: dict | None = None, events: Sequence[str | TipChange] = (),
             pick_mass: float | None = None) -> SimResult:
    """One closed-loop run without the bus (see the module docstring); returns the rows, result and summary.

    ``config``: the controller's description; ``plant_config``: the plant's (default: the same);
    the plant runs on the controller's bus settings (rate, sync window), as ``run --plant-config``.
    ``events`` (``run --event``) and ``pick_mass`` (``run --pick-mass``): changes of the plant's tip body
    (:mod:`fivebar_hil.plant.events`); the controller is not told.
    """
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise UserError(f"--seed {seed!r}: must be a whole number >= 0")
    cfg = resolve(config, rate)
    setup = _setup(cfg, trajectory, duration)
    name, params = controller_choice(cfg, controller, controller_params, damping)
    host = build_host(cfg, setup.design, setup.trajectory, name, params, estimator=estimator)
    plant = _plant_of(cfg, plant_config)
    changes = [e if isinstance(e, TipChange) else parse_event(e) for e in events]
    if pick_mass:
        offset = startup_syncs(cfg)[0] / cfg.bus.rate_hz          # trajectory time 0: the loop's first cycle
        changes += pick_and_place_changes(cfg, plant, trajectory, pick_mass, offset)
    port = SimulatedHardware(cfg, plant, seed, RunMode(realtime=False, max_missing_cycles=max_missing_cycles),
                             tip_changes=changes)
    log = MemoryLog(log_columns(cfg.n_joints), setup.n_cycles)
    loop = ControlLoop(port, host, log)
    loop.prepare(setup.n_cycles)          # before the drives are enabled, as the CAN path does
    port.start(host.holding_torque)
    res = loop.run(setup.n_cycles)
    sim = SimResult(log, res, planned_cycles=setup.n_cycles, loop_start_sync=port.loop_start_sync)
    sim.summary = summarize(log, res, cfg, setup.trajectory, cfg.bus.rate_hz, host.damps, Path("-"),
                            host.description)
    return sim


def write_run_dir(sim: SimResult, directory: Path, cfg: RobotConfig, plant: RobotConfig | None, *,
                  trajectory: str, damping: bool, seed: int, estimator: str = "fast",
                  controller: str | None = None, controller_params: dict | None = None) -> Path:
    """A run directory of a bus-less run: ``cycles.csv``, ``summary.json`` and ``run.json`` (no ``can.log``).

    ``identify`` reads it like the directory of a CAN run.
    """
    from fivebar_hil.records.runlog import write_summary
    from fivebar_hil.records.runrecord import config_to_dict, default_layout, write_record

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    sim.write_cycles(directory / "cycles.csv")
    write_summary(directory, {**sim.summary, "log_dir": str(directory)})
    write_record(directory, {
        "config": config_to_dict(cfg), "config_source": cfg.source,
        "plant_config": None if plant is None else config_to_dict(plant),
        "controller": controller, "controller_params": controller_params or {},
        "trajectory": trajectory, "damping": damping, "estimator": estimator, "rate_hz": cfg.bus.rate_hz,
        "seed": seed, "embedded": True, "n_cycles": sim.n, "loop_start_sync": sim.loop_start_sync,
        "layout": default_layout(cfg), "bus": False})
    return directory
