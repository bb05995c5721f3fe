"""The benchmarks' smoke mode (``pytest -m benchmark --benchmark-smoke``, option: ../conftest.py).

Under it every benchmark runs once and short (small sizes and durations) and judges no speed figure: it checks
only that the measurement ran and that its figures are finite, positive numbers of the expected shape, so that
a benchmark that no longer runs, or measures nothing, fails where the figures themselves mean nothing (CI).
Without the option the benchmarks measure as before.
"""
from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def figures(name: str, values: Iterable | float, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """``values`` as an array, checked to be finite and > 0 (and of ``shape`` where given); ``name`` in the message."""
    a = np.asarray(values, dtype=float)
    assert a.size > 0, f"{name}: no figures"
    if shape is not None:
        assert a.shape == shape, f"{name}: shape {a.shape}, {shape} expected"
    assert np.all(np.isfinite(a)), f"{name}: not finite: {a}"
    assert np.all(a > 0), f"{name}: not positive: {a}"
    return a


def figure(name: str, value: float | None) -> float:
    """One figure, checked to be a finite number > 0."""
    assert value is not None and isinstance(value, (int, float)), f"{name}: {value!r} is not a number"
    assert math.isfinite(value) and value > 0, f"{name}: {value!r} is not a finite number > 0"
    return float(value)
