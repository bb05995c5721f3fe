"""One BLAS thread inside the harness's work (fivebar_hil/machine/blas.py), the caller's setting back after it."""
from __future__ import annotations

import numpy as np  # noqa: F401 - loads numpy's BLAS
import pytest
import scipy.linalg  # noqa: F401 - and scipy's

from fivebar_hil.machine import blas

threadpoolctl = pytest.importorskip("threadpoolctl")


def _threads() -> list[int]:
    return [i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"]


def test_one_thread_inside_nested_blocks_and_the_setting_restored():
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        assert _threads() and set(_threads()) == {2}
        with blas.one_blas_thread():
            assert set(_threads()) == {1}
            with blas.one_blas_thread():
                assert set(_threads()) == {1} and blas._depth == 2
            assert set(_threads()) == {1}
        assert set(_threads()) == {2} and blas._depth == 0


def test_marked_functions_and_the_realtime_loop_run_with_one_thread():
    from fivebar_hil.machine.realtime import enter_realtime, leave_realtime

    seen = []
    probe = blas.with_one_blas_thread(lambda: seen.append(set(_threads())) or "done")
    with threadpoolctl.threadpool_limits(limits=2, user_api="blas"):
        assert probe() == "done" and seen == [{1}]
        rc = enter_realtime(lock_memory=False)
        try:
            assert set(_threads()) == {1}
        finally:
            leave_realtime(rc)
        assert set(_threads()) == {2}


def test_the_libraries_are_found_once_and_are_every_loaded_blas():
    ctl = blas._controller()
    assert ctl is blas._controller()                      # one discovery a process
    held = sorted(i["filepath"] for i in ctl.info() if i["user_api"] == "blas")
    loaded = sorted(i["filepath"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas")
    assert held and held == loaded                        # numpy's and scipy's, nothing missed
