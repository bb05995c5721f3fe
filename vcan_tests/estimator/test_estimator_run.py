"""`fivebar-hil run --estimator filterpy`: filterpy's full covariance predict/update in the loop.  Its covariance
starts at the steady-state one and its gain follows the pose, so it is not the fast path's filter sample for
sample; in a run it must agree with it (docs/estimator.md: "both paths agree in steady state")."""
from __future__ import annotations

import csv
import json

import numpy as np

from fivebar_hil.cli import main

#: a controller without the adaptive tables (those run with the fast path only); lockstep, same seed
ARGS = ["run", "--controller", "lqi", "--duration", "0.6", "--seed", "4", "--json", "--no-plots", "--no-extra-files"]
#: the two runs' tip estimates apart by at most this share of the run's largest (measured: 0.6 % over 1 s)
TIP_BOUND = 0.03


def _run(capsys, d, estimator: str) -> tuple[dict, dict[str, np.ndarray]]:
    rc = main([*ARGS, "--estimator", estimator, "--log-dir", str(d)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    with open(d / "cycles.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {k: np.array([float(r[k]) for r in rows]) for k in ("tip_est", "tip_true")}
    return json.loads(out.strip().splitlines()[-1]), cols


def test_filterpy_run_completes_and_agrees_with_the_fast_path(capsys, tmp_path):
    s_fast, fast = _run(capsys, tmp_path / "fast", "fast")
    s_fp, fp = _run(capsys, tmp_path / "filterpy", "filterpy")
    assert s_fast["stopped_by"] == s_fp["stopped_by"] == "completed"
    assert s_fast["cycles"] == s_fp["cycles"] == len(fp["tip_est"]) == 300
    assert json.loads((tmp_path / "filterpy" / "run.json").read_text())["estimator"] == "filterpy"
    assert np.isfinite(fp["tip_est"]).all()
    peak = np.max(np.abs(fast["tip_est"]))
    assert peak > 1e-4                                    # the move bends the strip: there is something to estimate
    assert np.max(np.abs(fp["tip_est"] - fast["tip_est"])) <= TIP_BOUND * peak
    # each tracks the plant's true tip as well as the other
    assert s_fp["estimation_rms_m"] <= 1.25 * s_fast["estimation_rms_m"]
    assert s_fast["estimation_rms_m"] <= 1.25 * s_fp["estimation_rms_m"]


def test_filterpy_with_the_adaptive_default_is_refused_in_one_line(capsys, tmp_path):
    d = tmp_path / "r"
    rc = main(["run", "--duration", "0.2", "--estimator", "filterpy", "--no-plots", "--log-dir", str(d)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0] == ("fivebar-hil run: error: controller 'default': its tables over the payload and the stiffness "
                       "run with --estimator fast only")
    assert not (d / "cycles.csv").exists()
