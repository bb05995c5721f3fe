"""`fivebar-hil run --rate R` with R over the bus budget (docs/busload.md): refused in one line without --force,
run with it, the same line then a warning; `fivebar-hil busload` gives the same verdict for the same rate."""
from __future__ import annotations

import json

from fivebar_hil.cli import main

#: over the 70 % budget of the default layout at 1 Mbit/s (max 1002 Hz) but within the period
RATE = "1200"
MESSAGE = ("1200 Hz needs 83 % of 1 Mbit/s (worst case), over the 70 % budget; max 1002 Hz; use a lower rate, "
           "or --force")


def test_busload_says_the_rate_is_over_the_budget(capsys):
    assert main(["busload", "--rate", RATE, "--json"]) == 1
    r = json.loads(capsys.readouterr().out)
    assert r["fits"] is False and r["rate_hz"] == float(RATE)
    assert r["budget"] < r["load_worst"] < 1.0
    assert int(r["max_rate_hz_at_budget"]) == 1002


def test_over_budget_refused_without_force(capsys, tmp_path):
    d = tmp_path / "r"
    rc = main(["run", "--rate", RATE, "--duration", "0.2", "--no-plots", "--log-dir", str(d)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err == [f"fivebar-hil run: error: {MESSAGE}"]
    assert not d.exists()                                   # refused before anything was created


def test_over_budget_runs_with_force_and_says_so(capsys, tmp_path):
    d = tmp_path / "r"
    rc = main(["run", "--rate", RATE, "--duration", "0.2", "--force", "--json", "--no-plots", "--no-extra-files",
               "--log-dir", str(d)])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert f"warning: {MESSAGE}" in err.splitlines()
    s = json.loads(out.strip().splitlines()[-1])
    assert s["rate_hz"] == float(RATE) and s["stopped_by"] == "completed" and s["cycles"] == 240
    assert sum(1 for _ in open(d / "cycles.csv")) == 241                    # header + one row a cycle
