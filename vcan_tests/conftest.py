"""Suite-wide fixtures: which CAN interface and channel the bus tests use (options: ../conftest.py).

By default every bus test runs on python-can's in-process ``virtual``
interface.  ``--can-interface socketcan --can-channel vcan0`` runs the same
tests against kernel SocketCAN, with the plant as its own process where a test
needs one (``vcan_tests/vm/run`` does this inside a VM).
"""
from __future__ import annotations

import itertools

import pytest

_counter = itertools.count()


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
