"""Timing statistics of a real-time run, budgets and the verdict.

Every cycle k is measured against its own slot t0 + k*P (the schedule is
never re-based after an overrun, so a late cycle cannot hide the ones behind
it: no coordinated omission):

* ``sync_lateness_us``: SYNC sent - slot k;
* ``feedback_latency_us``: last TPDO received - SYNC sent;
* ``compute_us``: feedback complete -> commands ready (estimator + controllers + checks);
* ``command_latency_us``: last RPDO sent - SYNC sent; it must leave room for the
  RPDOs' time on the wire before the next SYNC;
* ``rpdo_arrival_us`` (embedded plant only): RPDO arrival at the drive - SYNC
  received by the drive, as the plant sees it.

Budgets default from the rate and the bus layout (:func:`default_budget`); a
TOML file may override any of them.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from fivebar_hil.errors import UserError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

METRICS = ("sync_lateness_us", "feedback_latency_us", "compute_us", "command_latency_us", "rpdo_arrival_us")
PERCENTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p999", 99.9), ("max", 100.0))


def stats(x: np.ndarray) -> dict[str, float] | None:
    """p50, p90, p99, p99.9 and max of the finite samples (us), or None without samples."""
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if not x.size:
        return None
    return {name: float(np.percentile(x, p)) for name, p in PERCENTILES} | {"n": int(x.size)}


@dataclass(frozen=True)
class Budget:
    """Limits on the p99 of each metric (us) and on the deadline misses (count)."""

    sync_lateness_us: float
    feedback_latency_us: float
    compute_us: float
    command_latency_us: float
    rpdo_arrival_us: float
    deadline_misses: int = 0
    source: str = "defaults"

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: deadline misses allowed by the default budget, as a fraction of the cycles measured
MISS_FRACTION = 0.001


def default_budget(period_s: float, rpdo_wire_s: float, tpdo_wire_s: float, n_cycles: int = 0) -> Budget:
    """Budgets from the period and the wire times of the cycle's frames (from the bus-load calculation).

    Commands must be sent early enough that the RPDOs cross the bus before the
    next SYNC: command latency <= P - RPDO wire time - 5 % of P.  Feedback may
    take the TPDOs' wire time plus 20 % of P; compute 25 % of P; SYNC lateness 10 %.
    Deadline misses: at most :data:`MISS_FRACTION` (0.1 %) of ``n_cycles``.
    """
    p = period_s * 1e6
    cmd = p - rpdo_wire_s * 1e6 - 0.05 * p
    return Budget(sync_lateness_us=0.10 * p, feedback_latency_us=tpdo_wire_s * 1e6 + 0.20 * p,
                  compute_us=0.25 * p, command_latency_us=cmd, rpdo_arrival_us=cmd + rpdo_wire_s * 1e6,
                  deadline_misses=int(MISS_FRACTION * n_cycles))


def load_budget(path: str | Path, base: Budget) -> Budget:
    """Override ``base`` from a TOML file with a ``[budget]`` table (keys as :class:`Budget`, us)."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{p}: budget file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{p}: cannot read budget file: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{p}: not valid TOML: {e}") from None
    table = data.get("budget")
    if not isinstance(table, dict) or set(data) != {"budget"}:
        raise UserError(f"{p}: expected one [budget] table")
    allowed = [f.name for f in fields(Budget) if f.name != "source"]
    kw = {}
    for k, v in table.items():
        if k not in allowed:
            raise UserError(f"{p}: [budget] unknown key {k!r}; allowed: {', '.join(allowed)}")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise UserError(f"{p}: [budget] {k} = {v!r}: must be a number >= 0")
        if k == "deadline_misses" and float(v) != int(v):
            raise UserError(f"{p}: [budget] deadline_misses = {v!r}: must be a whole number")
        kw[k] = int(v) if k == "deadline_misses" else float(v)
    values: dict[str, Any] = base.as_dict() | kw | {"source": str(p)}
    return Budget(**values)


@dataclass
class TimingReport:
    """``samples``: the cycles whose SYNC lateness was measured; ``cycles``: every cycle of the run, including
    ``skipped_syncs`` SYNCs the loop came too late for (the SYNC producer held the last commands; each is a
    deadline miss with no latency to measure)."""
    samples: int
    rate_hz: float
    deadline_misses: int
    metrics: dict
    conditions: dict
    budget: Budget
    violations: list[str] = field(default_factory=list)
    cycles: int = 0
    skipped_syncs: int = 0

    @property
    def headline(self) -> str:
        """"N cycles at R Hz", with how many were measured and skipped when not all were (table and figure)."""
        if self.samples == self.cycles:
            return f"{self.cycles} cycles at {self.rate_hz:g} Hz"
        skipped = f", {self.skipped_syncs} SYNCs the loop came too late for" if self.skipped_syncs else ""
        return f"{self.cycles} cycles at {self.rate_hz:g} Hz ({self.samples} measured{skipped})"

    @property
    def verdict(self) -> str:
        return "pass" if not self.violations else "fail"

    def as_dict(self) -> dict:
        return {"samples": self.samples, "cycles": self.cycles, "skipped_syncs": self.skipped_syncs,
                "rate_hz": self.rate_hz, "deadline_misses": self.deadline_misses,
                "verdict": self.verdict, "violations": self.violations,
                "metrics": {k: v for k, v in self.metrics.items() if v is not None},
                "budget": self.budget.as_dict(), "conditions": self.conditions}


def evaluate(columns: dict[str, np.ndarray], misses: int, rate_hz: float, budget: Budget,
             conditions: dict, skipped_syncs: int = 0) -> TimingReport:
    """Statistics of each metric and the verdict against the budget (p99 of each, misses).  ``columns`` hold
    one row a cycle (NaN where a cycle has no value); ``skipped_syncs`` of those rows are SYNCs the loop came
    too late for."""
    metrics = {m: stats(columns[m]) if m in columns else None for m in METRICS}
    lateness = np.asarray(columns["sync_lateness_us"], dtype=float)
    n = int(np.sum(np.isfinite(lateness)))
    rep = TimingReport(n, rate_hz, misses, metrics, conditions, budget, cycles=int(lateness.size),
                       skipped_syncs=int(skipped_syncs))
    for m in METRICS:
        s = metrics[m]
        lim = getattr(budget, m)
        if s is not None and s["p99"] > lim:
            rep.violations.append(f"{m} p99 {s['p99']:.0f} us > budget {lim:.0f} us")
    if misses > budget.deadline_misses:
        rep.violations.append(f"deadline misses {misses} > budget {budget.deadline_misses}")
    return rep


def format_table(rep: TimingReport) -> str:
    lines = [f"{'metric':22s} " + " ".join(f"{n:>9s}" for n, _ in PERCENTILES)
             + f" {'samples':>8s} {'budget p99':>10s}"]
    for m in METRICS:
        s = rep.metrics.get(m)
        if s is None:
            continue
        lines.append(f"{m:22s} " + " ".join(f"{s[n]:9.1f}" for n, _ in PERCENTILES)
                     + f" {s['n']:8d} {getattr(rep.budget, m):10.0f}")
    c = rep.conditions
    lines.append(f"{rep.headline}, deadline misses {rep.deadline_misses} "
                 f"(budget {rep.budget.deadline_misses}); verdict: {rep.verdict.upper()}")
    lines.append(f"conditions: kernel {c.get('kernel')}, {c.get('policy')} priority {c.get('priority')}, "
                 f"CPUs {c.get('affinity')}, mlockall {c.get('mlockall')}, interface {c.get('interface')}"
                 + (f", busy wait for feedback {c['feedback_busy_wait_us']:g} us" if c.get("feedback_busy_wait_us")
                    else "")
                 + ("" if c.get("cpu_steal") is None else f", CPU steal {100 * c['cpu_steal']:.1f} %"))
    for note in c.get("notes", []):
        lines.append(f"  note: {note}")
    for v in rep.violations:
        lines.append(f"  over budget: {v}")
    return "\n".join(lines)


def plot_histograms(columns: dict[str, np.ndarray], rep: TimingReport, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [m for m in METRICS if rep.metrics.get(m) is not None]
    fig, axes = plt.subplots(max(1, len(shown)), 1, figsize=(8, 2.2 * max(1, len(shown))), squeeze=False)
    if not shown:                   # the run stopped before its first measured cycle: the figure says so
        axes[0, 0].axis("off")
        axes[0, 0].text(0.5, 0.5, "no cycle measured", ha="center", va="center")
    for ax, m in zip(axes[:, 0], shown, strict=False):
        x = np.asarray(columns[m], dtype=float)
        x = x[np.isfinite(x)]
        ax.hist(x, bins=80, color="tab:blue", alpha=0.8, log=True)
        s = rep.metrics[m]
        for name, style in (("p50", ":"), ("p99", "--")):
            ax.axvline(s[name], color="k", linestyle=style, linewidth=1, label=f"{name} {s[name]:.0f} us")
        ax.axvline(getattr(rep.budget, m), color="tab:red", linewidth=1.5, label="budget (p99)")
        ax.set_title(m, fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        ax.set_ylabel("cycles")
    axes[-1, 0].set_xlabel("us")
    fig.suptitle(f"{rep.headline}: {rep.verdict.upper()}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
