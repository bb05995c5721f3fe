"""Suite-wide fixtures: which CAN interface and channel the bus tests use (options: ../conftest.py).

By default every bus test runs on python-can's in-process ``virtual``
interface.  ``--can-interface socketcan --can-channel vcan0`` runs the same
tests against kernel SocketCAN, with the plant as its own process where a test
needs one (``vcan_tests/vm/run`` does this inside a VM).  Those tests are the
ones marked ``bus`` (:func:`pytest_collection_modifyitems`).

The suite does not depend on the developer's python-can set-up: the
``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE`` and ``CAN_CONFIG`` variables
are removed from the environment (also for the commands the tests start), and
python-can's configuration files are not read in the test process.  A test
that exercises them sets them itself.

On a bus shared by the whole run (any interface but ``virtual``: SocketCAN vcan0 in
the VM) a process a test leaves behind -- a plant, a ``run`` -- would answer the next
tests' SYNCs, heartbeats and SDO requests.  There every bus test ends with no process
of its own still running (:func:`_nothing_left_on_the_bus`): the test process is made
the subreaper of the processes it starts, so that even a grandchild whose parent
died is found; what is left is killed and the test that left it fails.
"""
from __future__ import annotations

import ctypes
import itertools
import os
import sys
import tempfile

import can.util
import psutil
import pytest

#: the developer's python-can environment, removed for the suite
_REMOVED = {k: os.environ.pop(k) for k in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG")
            if k in os.environ}
#: the machine's real-time lock and plant registry (fivebar_hil.machine.sharing) in a folder of the suite's own:
#: a real-time run elsewhere on the machine neither refuses the suite's nor is refused by them
os.environ["FIVEBAR_HIL_LOCK_DIR"] = tempfile.mkdtemp(prefix="fivebar-tests-lock-")
#: python-can's configuration files, not read in the test process
_CONFIG_FILES = tuple(can.util.CONFIG_FILES)
can.util.CONFIG_FILES = []
can.rc.clear()


def pytest_report_header(config):
    lines = []
    if _REMOVED:
        lines.append("python-can environment removed for the suite: " + ", ".join(sorted(_REMOVED)))
    found = [f for f in _CONFIG_FILES if os.path.isfile(os.path.expanduser(f))]
    if found:
        lines.append("python-can configuration files not read by the test process (commands the tests start "
                     "with HOME left as it is may read them): " + ", ".join(found))
    return lines

_counter = itertools.count()

#: prctl(2) option: orphaned descendants are reparented to this process, not to init
_PR_SET_CHILD_SUBREAPER = 36


def pytest_configure(config: pytest.Config) -> None:
    if config.getoption("--can-interface") != "virtual" and sys.platform == "linux":
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0) != 0:
            raise pytest.UsageError(f"prctl(PR_SET_CHILD_SUBREAPER) failed: {os.strerror(ctypes.get_errno())}")


def _left_behind() -> list[psutil.Process]:
    """This process's descendants still running (zombies reaped)."""
    out = []
    for p in psutil.Process().children(recursive=True):
        try:
            if p.status() == psutil.STATUS_ZOMBIE:
                if p.ppid() == os.getpid():
                    os.waitpid(p.pid, os.WNOHANG)
                continue
            out.append(p)
        except (psutil.NoSuchProcess, ChildProcessError):
            continue
    return out


@pytest.fixture(autouse=True)
def _nothing_left_on_the_bus(request: pytest.FixtureRequest):
    """On a shared bus: a bus test that leaves a process running fails, and the process is killed."""
    shared = request.config.getoption("--can-interface") != "virtual" and "bus" in request.keywords
    yield
    if not shared:
        return
    left = _left_behind()
    if not left:
        return
    names = []
    for p in left:
        try:
            names.append(f"{p.pid} {' '.join(p.cmdline())[:120]}")
            p.kill()
        except psutil.NoSuchProcess:
            continue
    psutil.wait_procs(left, timeout=10)
    _left_behind()
    pytest.fail(f"{len(names)} process(es) left running on the shared bus (killed): " + "; ".join(names))

#: the fixtures through which a test gets the bus under test: such a test is marked ``bus``
BUS_FIXTURES = frozenset({"can_interface", "can_channel", "cross_process"})


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Mark ``bus`` every test that opens the bus under test (directly or through a fixture).

    ``-m bus`` then selects exactly the tests that change with ``--can-interface``: the
    VM stage runs those against kernel SocketCAN and leaves the pure-math tests out.
    """
    for item in items:
        if BUS_FIXTURES.intersection(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.bus)
    if config.getoption("--benchmark-smoke"):
        # a benchmark that does not know the smoke mode would run its full measurement: it is told to
        unaware = [item.nodeid for item in items if item.get_closest_marker("benchmark")
                   and "benchmark_smoke" not in getattr(item, "fixturenames", ())]
        if unaware:
            raise pytest.UsageError("--benchmark-smoke: benchmarks without the benchmark_smoke fixture "
                                    "(vcan_tests/smoke.py): " + ", ".join(unaware))


@pytest.fixture
def benchmark_smoke(request: pytest.FixtureRequest) -> bool:
    """True under ``--benchmark-smoke``: the benchmark runs once and short and checks its figures' shape only."""
    return bool(request.config.getoption("--benchmark-smoke"))


@pytest.fixture(scope="session")
def can_interface(request: pytest.FixtureRequest) -> str:
    return request.config.getoption("--can-interface")


@pytest.fixture
def can_channel(request: pytest.FixtureRequest, can_interface: str) -> str:
    """The channel; on the virtual interface a fresh one per test so tests never share a bus."""
    ch = request.config.getoption("--can-channel")
    if can_interface == "virtual":
        return f"{ch}-{next(_counter)}"
    return ch


@pytest.fixture
def cross_process(can_interface: str) -> bool:
    """True when the bus reaches other processes (the plant then runs as its own process)."""
    return can_interface != "virtual"
