"""The embedded plant as a process of its own, on a local bus (real-time runs).

In a real-time run the plant must not share the loop's interpreter: its SYNC
answers and its physics would compete with the loop for the GIL and for the
loop's CPU.  :class:`PlantProcess` starts ``fivebar-hil plant`` as a child
process on a :mod:`~fivebar_hil.machine.localbus` channel (a private directory; no frame
leaves the machine), pinned to the CPUs the loop does not take, and waits for
its ``ready`` line.  When it is stopped, the child writes what the session
reports (injected faults, RPDO arrival times, counters, the final true state)
to a results file, which :meth:`PlantProcess.stop` reads.

The plant's stderr goes to ``plant.log`` in the run directory.  The true state
is not available while the run goes on (it lives in the other process): the
per-cycle truth columns of a real-time run with the plant process are empty.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import IO, Any

from fivebar_hil.errors import UserError

#: how long the plant process may take to power on (s): imports, EDS parsing, boot-up
READY_TIMEOUT_S = 120.0
#: how long it may take to stop and write its results after SIGINT (s)
STOP_TIMEOUT_S = 30.0
#: python-can interface of the plant process's bus
INTERFACE = "local"


def plant_cpus() -> list[int]:
    """The CPUs for the plant process: all this process may use but the loop's
    (:func:`fivebar_hil.machine.realtime.loop_cpu`); all of them on a single-CPU machine."""
    from fivebar_hil.machine.realtime import other_cpus

    if not hasattr(os, "sched_getaffinity"):
        return []
    return other_cpus() or sorted(os.sched_getaffinity(0))


class PlantProcess:
    """``fivebar-hil plant`` in a child process on a fresh local-bus channel.

    ``cfg``: the plant's robot description (a :class:`~fivebar_hil.config.RobotConfig`);
    ``faults``: fault specs (their text is passed as ``--fault``); ``log_path``: where the
    child's stderr goes.  The master opens ``can.Bus(interface=self.interface, channel=self.channel)``:
    a fresh local-bus channel, unless ``interface`` and ``channel`` name another bus.
    """

    def __init__(self, cfg, *, seed: int = 0, tpdo_delay_us: float = 0.0, faults: tuple = (),
                 tip_changes: tuple = (), late_rpdo_limit: int | None = None, log_path: str | Path | None = None,
                 realtime: bool = True, interface: str = INTERFACE, channel: str | None = None):
        self.cfg = cfg
        self.seed = int(seed)
        self.tpdo_delay_us = float(tpdo_delay_us)
        self.faults = tuple(faults)
        #: the tip body's changes (:class:`~fivebar_hil.plant.events.TipChange`), passed as ``--event``
        self.tip_changes = tuple(tip_changes)
        self.late_rpdo_limit = late_rpdo_limit
        self.realtime = realtime
        self._tmp = Path(tempfile.mkdtemp(prefix="fivebar-plant-"))
        self.interface = interface
        #: the bus's channel (for the local bus: a directory)
        self.channel = str(self._tmp / "bus") if channel is None else channel
        self.log_path = Path(log_path) if log_path is not None else self._tmp / "plant.log"
        self._results_path = self._tmp / "results.json"
        self._results: dict[str, Any] = {}
        self._proc: subprocess.Popen | None = None
        self._log: IO[str] | None = None
        self._lifeline: Any = None
        self._spawned = 0.0
        #: where the child's log is copied when it stops (the run directory, once it is known)
        self.log_copy: Path | None = None

    # ------------------------------------------------------------ life
    def argv(self) -> list[str]:
        from fivebar_hil.records.runrecord import config_to_dict

        cfg_path = self._tmp / "plant-config.json"
        cfg_path.write_text(json.dumps(config_to_dict(self.cfg)))
        argv = [sys.executable, "-m", "fivebar_hil.cli", "plant", "-i", self.interface, "-c", self.channel,
                "--config-record", str(cfg_path), "--seed", str(self.seed),
                "--tpdo-delay-us", repr(self.tpdo_delay_us), "--results", str(self._results_path)]
        if self.late_rpdo_limit is not None:
            argv += ["--late-rpdo-limit", str(int(self.late_rpdo_limit))]
        for f in self.faults:
            argv += ["--fault", str(f)]
        for c in self.tip_changes:
            argv += ["--event", c.spec()]
        if self.realtime:
            argv.append("--realtime")
        cpus = plant_cpus()
        if cpus:
            argv += ["--cpus", ",".join(map(str, cpus))]
        return argv

    def start(self) -> None:
        """Start the child and wait for its ``ready`` line (:meth:`spawn`, then :meth:`wait_ready`)."""
        self.spawn()
        self.wait_ready()

    def spawn(self) -> None:
        """Start the child, without waiting for it (its imports and start-up take about a second: the parent can
        do its own meanwhile).

        The child never outlives this process (:mod:`fivebar_hil.machine.lifeline`: it stops and removes the
        temporary folder when this process is gone, whatever ended it).  A plant an older run left behind is
        named on stderr first."""
        from fivebar_hil.machine.lifeline import Lifeline

        _name_stale_plants()
        env = dict(os.environ)
        # the child imports this very tree (a source checkout as well as an installed package)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
            env.pop(k, None)                       # its bus is named on its command line, nothing else
        self._log = open(self.log_path, "w", encoding="utf-8")
        self._lifeline = lifeline = Lifeline()
        argv = self.argv() + lifeline.child_args() + ["--owner-folder", str(self._tmp)]
        self._proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=self._log,
                                      stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                      pass_fds=(lifeline.fd,))
        lifeline.started()
        self._spawned = time.monotonic()

    def wait_ready(self) -> None:
        """Wait for the child's ``ready`` line; a child that ends or does not get ready raises (one line)."""
        if self._proc is None:
            raise RuntimeError("wait_ready() before spawn()")
        end = self._spawned + READY_TIMEOUT_S
        while True:
            text = self._read_log()
            if ": ready:" in text:
                return
            if self._proc.poll() is not None:
                raise UserError("the embedded plant's process ended at start-up: " + _last_line(text))
            if time.monotonic() > end:
                self._kill()
                raise UserError(f"the embedded plant's process was not ready within {READY_TIMEOUT_S:g} s")
            time.sleep(0.02)

    def stop(self) -> None:
        """SIGINT, wait for the child to write its results and end (else kill it); read the results."""
        proc = self._proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self._kill()
        if self._lifeline is not None:
            self._lifeline.close()
            self._lifeline = None
        if self._log is not None:
            self._log.close()
            self._log = None
        try:
            self._results = json.loads(self._results_path.read_text())
        except (OSError, ValueError):
            self._results = {}
        if self.log_copy is not None and self.log_path.is_file() and self.log_path != self.log_copy:
            try:
                shutil.copyfile(self.log_path, self.log_copy)
            except OSError as e:
                print(f"warning: cannot write {self.log_copy}: {e.strerror}", file=sys.stderr)
        shutil.rmtree(self._tmp, ignore_errors=True)

    def _kill(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait()

    def _read_log(self) -> str:
        try:
            return self.log_path.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    # ------------------------------------------------------------ what the session asks of a plant
    def truth(self) -> None:
        """Not available during the run: the plant's state is in the other process."""
        return None

    def injected(self) -> list[dict]:
        """The faults the plant injected (after :meth:`stop`), as :meth:`PlantSimulator.injected`."""
        return list(self._results.get("injected", []))

    def tip_changes_applied(self) -> list[dict]:
        """The tip body's changes the plant made (after :meth:`stop`), as ``PlantSimulator.tips.applied``."""
        return list(self._results.get("tip_changes", []))

    def rpdo_arrivals_us(self) -> list[float]:
        """Every synchronous RPDO's arrival after its SYNC (us), as the drives saw them (after :meth:`stop`)."""
        return [float(v) for v in self._results.get("rpdo_arrivals_us", [])]

    def counters(self) -> dict[str, int]:
        """The plant's counters (after :meth:`stop`; see :class:`~fivebar_hil.plant.simulator.PlantCounters`)."""
        return dict(self._results.get("counters", {}))


def _name_stale_plants() -> None:
    """One line on stderr for each plant process an earlier run left running (its run is gone)."""
    from fivebar_hil.machine.sharing import stale_plants

    for e in stale_plants():
        print(f"warning: a plant process of an earlier run is still running: pid {e.pid} (started {e.started}, "
              f"its run, pid {e.parent}, is gone; bus {e.channel}): stop it with `kill {e.pid}`", file=sys.stderr)


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1].strip() if lines else "(no output)"
