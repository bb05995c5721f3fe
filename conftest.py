"""Test-suite options, registered at the repository root so that they work with or without a path argument.

``--can-interface`` / ``--can-channel`` select the bus of the bus tests (see vcan_tests/conftest.py).
``--benchmark-smoke`` runs the benchmarks (``-m benchmark``) once and short, checking that they run and
produce figures, judging none (see vcan_tests/smoke.py).
"""


def pytest_addoption(parser):
    group = parser.getgroup("fivebar-hil")
    group.addoption("--can-interface", default="virtual",
                    help="python-can interface for bus tests (default: virtual, in-process)")
    group.addoption("--can-channel", default="fivebar-test",
                    help="python-can channel for bus tests (default: fivebar-test)")
    group.addoption("--benchmark-smoke", action="store_true", default=False,
                    help="with -m benchmark: every benchmark once and short; checks that it runs and that its "
                         "figures are finite and positive, judges no speed figure (vcan_tests/smoke.py)")
