"""Fixtures for the driver tests: a rig of fake devices, a sniffer and the master's network on one channel."""
from __future__ import annotations

import pytest
from fake_canopen_devices import FakeDrive, FakeGauge, Sniffer

from drivers.network import open_bus, open_network


class Rig:
    """Everything on the test's channel; closed at the end of the test."""

    def __init__(self, interface: str, channel: str):
        self.interface, self.channel = interface, channel
        self._closers: list = []
        self.sniffer = Sniffer(interface, channel)
        self._closers.append(self.sniffer.close)
        self.network = open_network(open_bus(interface, channel), notifier_cycle=0.05)
        self._closers.append(self.network.disconnect)

    def drive(self, node_id: int, **kw) -> FakeDrive:
        d = FakeDrive(self.interface, self.channel, node_id, **kw)
        self._closers.append(d.close)
        return d

    def gauge(self, node_id: int = 4, **kw) -> FakeGauge:
        g = FakeGauge(self.interface, self.channel, node_id, **kw)
        self._closers.append(g.close)
        return g

    def on_close(self, fn) -> None:
        self._closers.append(fn)

    def close(self) -> list[str]:
        """Close everything (last opened first); returns what failed to close, each as one line."""
        errors = []
        for fn in reversed(self._closers):
            try:
                fn()
            except Exception as e:
                errors.append(f"{getattr(fn, '__qualname__', fn)}: {type(e).__name__}: {e}")
        return errors


@pytest.fixture
def rig(can_interface: str, can_channel: str):
    r = Rig(can_interface, can_channel)
    yield r
    # everything is closed before the test fails: a close that raises (a master or device that cannot shut down
    # cleanly, a notifier thread that does not stop) fails the test instead of passing unseen
    errors = r.close()
    if errors:
        pytest.fail("closing the rig: " + "; ".join(errors))
