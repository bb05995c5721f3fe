"""One BLAS thread for the harness's own work: its matrices are tiny, and idle BLAS threads spin.

Every matrix the harness multiplies or factors is small (the estimator's 7 x 7, a design's
Riccati equations of a few dozen rows).  OpenBLAS, which numpy and scipy ship, still starts a
thread per CPU, and its threads spin for a while after each call waiting for the next one: on
this kind of machine that spinning takes CPU from the loop, the plant and the other workers of
a sweep.  One thread does the same arithmetic without them (measured with
``pytest -m benchmark -s vcan_tests/sweep``: a simulation about a quarter faster, a pool of two
workers about 30 % more simulations a minute).

:func:`one_blas_thread` limits the BLAS libraries that are loaded (through threadpoolctl)
for the duration of a ``with`` block and restores them after; the command line runs every
sub-command inside it; :func:`with_one_blas_thread` marks the library's entry points that do
the same (:func:`fivebar_hil.runners.sim.simulate`, a sweep's point).
"""
from __future__ import annotations

import functools
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext
from typing import Any, ParamSpec, TypeVar

__all__ = ["one_blas_thread", "with_one_blas_thread"]

_P = ParamSpec("_P")
_R = TypeVar("_R")


_depth = 0      # one_blas_thread blocks entered and not left (a nested one has nothing to do)


@functools.cache
def _controller() -> Any:
    """threadpoolctl's view of this process's BLAS libraries, found once (None without threadpoolctl).

    Finding them walks the loaded shared objects (a few ms); the harness's BLAS libraries are
    numpy's and scipy's, loaded here first so that the view holds them.
    """
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:                 # a dependency; without it everything still works, only slower
        return None
    import numpy  # noqa: F401
    import scipy.linalg  # noqa: F401

    return ThreadpoolController()


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """A block in which the loaded BLAS libraries use one thread (nothing happens without threadpoolctl).

    Only the outermost block calls threadpoolctl (the libraries are found once a process, then
    setting and restoring the limit costs tens of microseconds); blocks inside it (the CLI runs a
    sweep whose points are marked too) cost nothing.
    """
    global _depth
    if _depth:
        limits: AbstractContextManager[Any] = nullcontext()
    else:
        ctl = _controller()
        limits = nullcontext() if ctl is None else ctl.limit(limits=1, user_api="blas")
    with limits:
        _depth += 1
        try:
            yield
        finally:
            _depth -= 1


def with_one_blas_thread(fn: Callable[_P, _R]) -> Callable[_P, _R]:
    """``fn`` run inside :func:`one_blas_thread` (for whole simulations, not cycles)."""
    @functools.wraps(fn)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        with one_blas_thread():
            return fn(*args, **kwargs)
    return wrapper
