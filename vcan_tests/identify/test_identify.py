"""Identification of the strip from a chirp run: frequencies, damping, EI against the plant's own description.

The references are independent of the identification: the plant's clamped-free frequencies from the
beam model (what ``fivebar-hil modes --config PLANT`` prints as ``clamped-free``) and the plant's EI.
Targets: first mode within 1 %, second within 3 %, EI within 3 %, for a plant whose EI is 30 % off the
controller's description either way; a run with the written override damps as well as one with the
plant's true description (within the seed-to-seed spread of the residual vibration).
"""
from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest

from fivebar_hil.cli import main
from fivebar_hil.commands.modes import _Beam, _result
from fivebar_hil.config import load_config
from fivebar_hil.runners.sim import simulate, write_run_dir

BASE = load_config()


def _plant(scale: float):
    beam = dataclasses.replace(BASE.beam, youngs_modulus=scale * BASE.beam.youngs_modulus)
    return dataclasses.replace(BASE, beam=beam)


def _exact_hz(cfg) -> list[float]:
    """The ``clamped-free`` line of ``fivebar-hil modes --config`` for this description."""
    b = cfg.beam
    res = _result(_Beam(b.length, b.ei, b.rho, b.payload_mass, b.payload_inertia, b.n_modes, (1e-3,)), False, False)
    return res["clamped_free_hz"][:2]


def _plant_file(tmp_path, scale: float) -> str:
    p = tmp_path / f"plant_{scale:g}.toml"
    p.write_text(f'base = "fivebar"\n[beam]\nyoungs_modulus = {scale * BASE.beam.youngs_modulus!r}\n')
    return str(p)


def _identify_cli(run_dir, tmp_path, capsys) -> tuple[dict, str]:
    out_cfg = tmp_path / "identified.toml"
    assert main(["identify", str(run_dir), "--json", "--write-config", str(out_cfg)]) == 0
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1]), str(out_cfg)


def _check(res: dict, plant) -> None:
    exact = _exact_hz(plant)
    f1, f2 = (m["hz"] for m in res["modes"])
    assert abs(f1 / exact[0] - 1) < 0.01, (f1, exact)
    assert abs(f2 / exact[1] - 1) < 0.03, (f2, exact)
    assert abs(res["ei"] / plant.beam.ei - 1) < 0.03, (res["ei"], plant.beam.ei)
    for m in res["modes"]:
        assert 0.5 * plant.beam.damping_ratio < m["zeta"] < 2 * plant.beam.damping_ratio


def test_identify_a_softer_plant_through_the_can_stack(tmp_path, capsys) -> None:
    """EI -30 %: `run --trajectory chirp --no-damping --plant-config` on the embedded plant, then `identify`."""
    run_dir = tmp_path / "chirp"
    heartbeat = tmp_path / "robot.toml"     # long consumer times: a loaded machine may starve the heartbeat
    heartbeat.write_text('base = "fivebar"\n[bus]\nheartbeat_consumer_ms = 10000\n')
    plant = _plant_file(tmp_path, 0.7)
    assert main(["run", "--config", str(heartbeat), "--plant-config", plant, "--trajectory", "chirp",
                 "--no-damping", "--seed", "5", "--log-dir", str(run_dir), "--no-plots", "--json"]) == 0
    capsys.readouterr()
    res, written = _identify_cli(run_dir, tmp_path, capsys)
    _check(res, load_config(plant))
    assert 'base = "fivebar"' not in open(written).read()   # the run's description was a file: all of it
    ident = load_config(written)
    assert ident.beam.ei == pytest.approx(res["ei"], rel=1e-12)
    assert (run_dir / "identify.png").stat().st_size > 0


@pytest.fixture(scope="module")
def chirp_runs(tmp_path_factory):
    """Bus-less chirp runs (the same records as the CAN path: vcan_tests/sim) per plant EI scale."""
    cache: dict[float, object] = {}

    def get(scale: float):
        if scale not in cache:
            plant = _plant(scale)
            sim = simulate(BASE, plant_config=plant, trajectory="chirp", damping=False, seed=5)
            assert sim.summary["stopped_by"] == "completed"
            d = tmp_path_factory.mktemp(f"chirp{scale:g}")
            cache[scale] = write_run_dir(sim, d, BASE, plant, trajectory="chirp", damping=False, seed=5)
        return cache[scale]

    return get


@pytest.mark.parametrize("scale", [1.3, 1.0, 0.7])
def test_identify_on_the_bus_less_path(tmp_path, capsys, chirp_runs, scale) -> None:
    plant = _plant(scale)
    res, written = _identify_cli(chirp_runs(scale), tmp_path, capsys)
    _check(res, plant)
    text = open(written).read()
    assert text.startswith("# fivebar-hil identify") and 'base = "fivebar"' in text
    assert load_config(written).beam.ei == pytest.approx(res["ei"], rel=1e-12)


def _residual_or_inf(summary: dict) -> float:
    return summary["residual_vibration_rms_m"] if summary["move_finished"] else math.inf


@pytest.mark.parametrize("scale", [0.7, 1.3])
def test_the_written_config_damps_as_well_as_the_true_one(tmp_path, capsys, chirp_runs, scale) -> None:
    plant = _plant(scale)
    _, written = _identify_cli(chirp_runs(scale), tmp_path, capsys)
    seeds = (7, 8, 9, 10)
    # the fixed design (--controller lqi) is the one that needs the identified description: the default estimates
    # the stiffness on line
    kw = {"controller": "lqi"}
    mine = np.array([simulate(written, plant_config=plant, seed=s, **kw).summary["residual_vibration_rms_m"]
                     for s in seeds])
    true = np.array([simulate(plant, seed=s, **kw).summary["residual_vibration_rms_m"] for s in seeds])
    # the nominal description may not finish the move on this plant (EI 0.7: it stops on the gauge at full scale):
    # that is damping worse than any residual
    nominal = np.array([_residual_or_inf(simulate(BASE, plant_config=plant, seed=s, **kw).summary) for s in seeds])
    spread = np.std(true, ddof=1) / math.sqrt(len(seeds))
    assert mine.mean() <= true.mean() + 2 * spread, (mine, true)
    # and identification matters: the nominal description on this plant damps worse
    assert nominal.mean() > 2 * true.mean()
