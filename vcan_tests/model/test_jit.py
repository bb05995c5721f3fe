"""The compiled stepper (fivebar_hil/model/jit.py) against the Python kernel it is generated from.

The claim is bit-for-bit equality: the same expressions in the same order, IEEE arithmetic.
It is checked on long runs with torques that change sign (the smoothed Coulomb friction) and
on a whole closed-loop simulation, against the same run with the compiled stepper turned off.
"""
from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from fivebar_hil.config import load_config
from fivebar_hil.model import jit
from fivebar_hil.model.flexible import FlexibleFiveBar
from fivebar_hil.plant.physics import make_mechanics

pytestmark = pytest.mark.skipif(not jit.enabled(), reason="numba is not installed or FIVEBAR_HIL_JIT=0")


def _pair(cfg, **options):
    fast = FlexibleFiveBar(cfg, compiled=True, **options)
    slow = FlexibleFiveBar(cfg, **options)
    assert fast.compiled and not slow.compiled
    return fast, slow


@pytest.mark.parametrize("options", [{}, {"n_modes": 2}, {"simplified": True}, {"n_modes": 0}],
                         ids=["full-3-modes", "full-2-modes", "simplified", "rigid"])
def test_compiled_steps_equal_the_python_kernel_bit_for_bit(options):
    cfg = load_config(None)
    fast, slow = _pair(cfg, **options)
    rng = np.random.default_rng(7)
    x = [float(j.initial_position) for j in cfg.joints] + [0.0] * (2 * fast.n - 3)
    xs, xf = list(x), list(x)
    h, n = 0.002 / 3, 3
    for i in range(2000):
        tau = (rng.normal(size=3) * (0.4 if i % 200 < 150 else 0.0)).tolist()   # holds too: friction at rest
        xs = slow.step_list(xs, *tau, h, n)
        xf = fast.step_list(xf, *tau, h, n)
        assert xf == xs, f"step {i}: {xf} != {xs}"
    assert all(type(v) is float for v in xf)
    if fast.n_modes:
        assert max(abs(v) for v in xs[3:fast.n]) > 1e-4      # the modes were excited


def test_the_plant_mechanics_use_it_and_a_simulation_is_unchanged(monkeypatch):
    from fivebar_hil.runners.sim import simulate

    cfg = load_config(None)
    assert make_mechanics(cfg).model.compiled
    on = simulate(cfg, seed=3, duration=1.0)
    monkeypatch.setenv(jit.ENV, "0")
    assert not jit.enabled()
    assert not make_mechanics(cfg).model.compiled
    off = simulate(cfg, seed=3, duration=1.0)
    a, b = dict(on.summary), dict(off.summary)
    assert a.pop("wall_s") > 0 and b.pop("wall_s") > 0                  # the one thing allowed to differ
    assert a == b and a["stopped_by"] == "completed"
    assert np.array_equal(on.data, off.data, equal_nan=True)


def test_one_compiled_kernel_serves_every_description():
    cfg = load_config(None)
    other = dataclasses.replace(cfg, beam=dataclasses.replace(cfg.beam, youngs_modulus=cfg.beam.youngs_modulus * 1.3))
    a, b = FlexibleFiveBar(cfg, compiled=True), FlexibleFiveBar(other, compiled=True)
    assert a.compiled and b.compiled
    assert jit._module.cache_info().currsize >= 1
    mod = jit._module("full", a.n_modes)
    path = mod.__file__
    assert path.endswith(".py") and "fivebar_kernel_full_" in path
    x = [0.1, 1.9, 1.2] + [0.0] * (2 * a.n - 3)
    xa, xb = a.step_list(x, 0.5, 0.0, 0.0, 1e-3, 20), b.step_list(x, 0.5, 0.0, 0.0, 1e-3, 20)
    assert xa != xb                                    # the constants differ, the machine code is shared
    assert xb == FlexibleFiveBar(other).step_list(x, 0.5, 0.0, 0.0, 1e-3, 20)


def test_a_kernel_that_cannot_be_built_falls_back_with_one_warning(monkeypatch):
    def broken(variant, n):
        raise ImportError("no module named numba\nsecond line")

    monkeypatch.setattr(jit, "_module", broken)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        m = FlexibleFiveBar(load_config(None), compiled=True)
    assert not m.compiled
    msgs = [str(w.message) for w in seen if issubclass(w.category, RuntimeWarning)]
    assert msgs == ["compiled kernel unavailable (ImportError: no module named numba); using the Python kernel"]


def test_the_generated_module_is_the_kernel_source_with_constants_passed_in():
    src = jit.jit_source("full", 3)
    assert src.count("@numba.njit(cache=True, nogil=True, error_model='python')") == 2
    assert "def accel(q2, q3, _e0, _e1, _e2, q1d, q2d, q3d, _ed0, _ed1, _ed2, tau1, tau2, tau3, K):" in src
    assert "def step(x, tau1, tau2, tau3, h, nsteps, K):" in src
    assert src.count("tau1, tau2, tau3, K)") == 4 + 1           # four RK4 stages, and the signature
    _, names = jit._constants_maker("full", 3)
    assert "inv_eps" in names and "_w2" in names and "p" not in names
    for i, k in enumerate(names):
        assert f"    {k} = K[{i}]\n" in src


def test_kernels_unused_for_a_month_are_pruned_from_the_cache(monkeypatch, tmp_path):
    """Loading a kernel removes the cache's kernels (source, marker, machine code) unused for PRUNE_AFTER_S."""
    import os
    import time

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    d = tmp_path / "fivebar-hil" / "kernels"
    (d / "__pycache__").mkdir(parents=True)
    old = time.time() - jit.PRUNE_AFTER_S - 86400.0

    def kernel(stem: str, used: float | None) -> list:
        files = [d / f"{stem}.py", d / "__pycache__" / f"{stem}.step-100.py311.nbi",
                 d / "__pycache__" / f"{stem}.step-100.py311.1.nbc"]
        for f in files:
            f.write_text("# a kernel\n")
            os.utime(f, (old, old))
        if used is not None:
            (d / f"{stem}.used").touch()
            os.utime(d / f"{stem}.used", (used, used))
            files.append(d / f"{stem}.used")
        return files

    stale = kernel("fivebar_kernel_full_3_0000000000000000", None)           # never marked, a month old
    stale_marked = kernel("fivebar_kernel_full_2_1111111111111111", old)     # marked, last a month ago
    in_use = kernel("fivebar_kernel_full_3_2222222222222222", time.time())   # another version uses it
    mod = jit._module.__wrapped__("full", 3)
    assert all(not f.exists() for f in stale + stale_marked)
    assert all(f.exists() for f in in_use)
    mine = d / f"{mod.__name__}.py"
    assert mine.exists() and mine.with_suffix(".used").exists()
