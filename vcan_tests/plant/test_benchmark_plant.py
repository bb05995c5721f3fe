"""Speed of the plant in lockstep: SYNCs per second a master can drive, as a multiple of real time.

Run with ``python -m pytest vcan_tests/plant -m benchmark -s``; figures are printed, not asserted
(``--benchmark-smoke``: 20 cycles, the figures' shape only).
"""
from __future__ import annotations

import time

import numpy as np
import pytest
from canopen_master import NMT_START, RPDO1, TPDO1, TPDO2, rpdo1

from fivebar_hil.config import load_config
from fivebar_hil.plant.physics import make_mechanics
from vcan_tests import smoke


@pytest.mark.benchmark
@pytest.mark.parametrize("config", ["single_link", "fivebar"])
def test_lockstep_rate(plant_factory, master_factory, config, benchmark_smoke):
    cfg = load_config(config)
    ids = [d.node_id for d in cfg.drives[:cfg.n_joints]]
    plant_factory(config=config)
    m = master_factory()
    for n in ids:
        m.node(n).sdo[0x6060].raw = 10
    m.nmt(NMT_START)
    m.enable(ids)
    want = [TPDO1 + n for n in ids] + [TPDO2 + n for n in ids] + [TPDO1 + 4]
    cycles = 20 if benchmark_smoke else 500
    t0 = time.perf_counter()
    for _ in range(cycles):
        for n in ids:
            m.send(RPDO1 + n, rpdo1(0x0F, 100 if n == 1 else 0))
        got = m.sync(want)
        if benchmark_smoke:
            assert set(want) <= set(got), f"SYNC not answered: {sorted(set(want) - set(got))}"
    wall = time.perf_counter() - t0
    mech = make_mechanics(cfg)
    t1 = time.perf_counter()
    for _ in range(cycles):
        mech.step(np.zeros(mech.n_joints), cfg.bus.period)
    step = (time.perf_counter() - t1) / cycles
    if benchmark_smoke:
        smoke.figures("cycles/s, x real time, us/cycle of the mechanics",
                      [cycles / wall, cycles * cfg.bus.period / wall, step * 1e6], (3,))
    print(f"\n{config}: {cycles} lockstep cycles in {wall:.3f} s = {cycles / wall:.0f} cycles/s, "
          f"{cycles * cfg.bus.period / wall:.2f} x real time at {cfg.bus.rate_hz:g} Hz; "
          f"mechanics alone {step * 1e6:.0f} us/cycle ({mech.substeps(cfg.bus.period)} RK4 substeps, "
          f"{step / cfg.bus.period:.2f} of the period)")
