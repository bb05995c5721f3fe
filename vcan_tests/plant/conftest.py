"""Fixtures of the plant tests: a running plant and an independent canopen master on the same bus.

On the default ``virtual`` interface the plant is a :class:`PlantSimulator` in this
process on its own bus handle; with ``--can-interface socketcan`` (or any interface that
reaches other processes) it is started as its own process, ``fivebar-hil plant -i IFACE
-c CHANNEL``, and the tests talk to it over the bus only.  Either way
:meth:`PlantHandle.stop` stops it and returns its counters (cross-process: parsed from
the summary line the command prints on exit, whose exit status must be 0).
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import can
import pytest

sys.path.insert(0, os.path.dirname(__file__))

from canopen_master import Master, parse_summary, plant_command  # noqa: E402

from vcan_tests.emulation import timeout_s  # noqa: E402

#: how long the plant process may take to print its ready line (the emulated VM is slower: vcan_tests/emulation.py)
READY_TIMEOUT = timeout_s(30.0)


@dataclass
class PlantHandle:
    """A running plant: in this process (``sim``) or as a subprocess (``proc``)."""

    sim: object | None = None
    bus: can.BusABC | None = None
    proc: subprocess.Popen | None = None
    stderr: list[str] = field(default_factory=list)
    result: dict[str, float] | None = None

    def stop(self) -> dict[str, float]:
        if self.result is not None:
            return self.result
        if self.sim is not None:
            self.sim.stop()
            self.bus.shutdown()
            left = [t.name for t in getattr(self.sim, "_threads", ()) if t.is_alive()]
            assert not left, f"the plant's threads still run after stop(): {left}"
            self.result = {k: float(v) for k, v in self.sim.counters().as_dict().items()}
            return self.result
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        try:
            rc = self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            raise AssertionError("the plant did not stop on SIGTERM") from None
        self._reader.join(timeout=5)
        assert rc == 0, f"plant exited with {rc}: {self.stderr[-5:]}"
        stopped = [ln for ln in self.stderr if ": stopped:" in ln]
        assert stopped, f"no summary line from the plant: {self.stderr[-5:]}"
        self.result = parse_summary(stopped[-1])
        return self.result

    def start_reader(self) -> threading.Event:
        ready = threading.Event()

        def read() -> None:
            assert self.proc is not None and self.proc.stderr is not None
            for line in self.proc.stderr:
                self.stderr.append(line.rstrip("\n"))
                if ": ready:" in line:
                    ready.set()
        self._reader = threading.Thread(target=read, daemon=True)
        self._reader.start()
        return ready


def start_plant(interface: str, channel: str, cross_process: bool, config: str = "fivebar", seed: int = 0,
                tpdo_delay_us: float = 0.0, late_rpdo_limit: int = 0) -> PlantHandle:
    """The plant on the bus; ``late_rpdo_limit`` 0 by default: the tests' master is no real-time controller (it
    cycles at the machine's pace, so on a busy machine every RPDO comes after the sync window), and the drives'
    late-command fault is not what these tests are about (they count late RPDOs all the same; the fault has its
    own tests in ``vcan_tests/faults``)."""
    if not cross_process:
        from fivebar_hil.config import load_config
        from fivebar_hil.plant.simulator import PlantSimulator

        bus = can.Bus(interface=interface, channel=channel)
        sim = PlantSimulator(bus, load_config(config), seed=seed, tpdo_delay_us=tpdo_delay_us,
                             late_rpdo_limit=late_rpdo_limit)
        sim.start()
        return PlantHandle(sim=sim, bus=bus)
    cmd = plant_command() + ["plant", "-i", interface, "-c", channel, "--config", config, "--seed", str(seed),
                             "--tpdo-delay-us", str(tpdo_delay_us), "--late-rpdo-limit", str(late_rpdo_limit)]
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    h = PlantHandle(proc=proc)
    ready = h.start_reader()
    if not ready.wait(READY_TIMEOUT):
        proc.kill()
        proc.wait()
        raise AssertionError(f"plant not ready within {READY_TIMEOUT} s: {h.stderr[-5:]}")
    return h


@pytest.fixture
def plant_factory(can_interface: str, can_channel: str, cross_process: bool
                  ) -> Iterator[Callable[..., PlantHandle]]:
    """``start(config="fivebar", seed=0, tpdo_delay_us=0.0, late_rpdo_limit=0) -> PlantHandle``; all stopped at
    teardown."""
    handles: list[PlantHandle] = []

    def start(**kw: object) -> PlantHandle:
        h = start_plant(can_interface, can_channel, cross_process, **kw)
        handles.append(h)
        return h
    yield start
    # a plant the test did not stop is stopped here; one that exits non-zero, prints no summary or leaves a
    # thread running fails the test (after every plant is stopped), as it does when the test stops it itself
    problems = []
    for h in handles:
        if h.result is None:
            try:
                h.stop()
            except AssertionError as e:
                problems.append(str(e))
        if h.proc is not None and h.proc.poll() is None:
            h.proc.kill()
            h.proc.wait()
    if problems:
        pytest.fail("plant teardown: " + "; ".join(problems))


@pytest.fixture
def master_factory(can_interface: str, can_channel: str) -> Iterator[Callable[[], Master]]:
    masters: list[Master] = []

    def make() -> Master:
        m = Master(can_interface, can_channel)
        masters.append(m)
        return m
    yield make
    for m in masters:
        m.close()
