"""``fivebar-hil identify RUN_DIR``: the flexible link's first two modes and its EI from a run's records.

Reads ``cycles.csv`` (joint-1 angle, root strain) and ``run.json`` (the description the run's
controller had, the rate) of a run that excited joint 1 -- best ``fivebar-hil run --trajectory
chirp --no-damping`` (with damping on, the controller feeds the gauge's noise back into joint 1,
which biases the second mode by about 1 %) -- and identifies the strip's first two clamped-free
frequencies and damping ratios and the equivalent bending stiffness EI
(:mod:`fivebar_hil.analysis.identify`).  ``--write-config FILE`` writes a config override with the
corrected keys (``[beam] youngs_modulus`` for EI at the same cross-section, ``damping_ratio``),
starting ``base = "<builtin>"`` when the run's description was a builtin one, else holding the
run's whole description with those keys corrected.  ``--json`` prints ``{"modes": [{"hz", "zeta"}],
"ei", "fit": {...}}``; a plot of the measured and fitted response goes to ``RUN_DIR/identify.png``.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from fivebar_hil.errors import UserError


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil identify`` on its parser ``p``."""
    p.description = __doc__.splitlines()[0].split(": ", 1)[1]
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (cycles.csv, run.json)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--write-config", metavar="FILE", help="write a config override with EI and damping corrected")
    p.add_argument("--no-plot", action="store_true", help="skip RUN_DIR/identify.png")
    return p


def override_text(record: dict, ident, where: str) -> str:
    """The TOML override: ``base`` (builtin) or the whole description, with EI and the damping corrected."""
    from fivebar_hil.config import BUILTIN
    from fivebar_hil.records.runrecord import config_from_record

    cfg = config_from_record(record["config"], where)
    src = str(record.get("config_source", ""))
    builtin = next((b for b in BUILTIN if src == f"<builtin {b}>"), None)
    e_new = cfg.beam.youngs_modulus * ident.ei / cfg.beam.ei
    zeta = sum(m.zeta for m in ident.modes) / len(ident.modes)
    head = (f"# fivebar-hil identify {where}: EI {ident.ei:.6g} N*m^2 (was {cfg.beam.ei:.6g}), "
            + ", ".join(f"mode {i + 1} {m.hz:.5g} Hz zeta {m.zeta:.4g}" for i, m in enumerate(ident.modes)) + "\n")
    if builtin is not None:
        return (head + f'base = "{builtin}"\n\n[beam]\n'
                f"youngs_modulus = {e_new!r}   # Pa: EI = {ident.ei:.6g} N*m^2 at the same cross-section\n"
                f"damping_ratio = {zeta!r}\n")
    data = dict(record["config"])
    data["beam"] = {**data["beam"], "youngs_modulus": e_new, "damping_ratio": zeta}
    return head + "# the run's description was not a builtin one: all of it, with the identified keys\n" + \
        _toml(data)


def _toml(data: dict) -> str:
    """A robot description dict as TOML (scalars, tables, arrays of tables)."""
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(float(v)) if isinstance(v, float) else str(v)

    out = [f"{k} = {val(v)}" for k, v in data.items() if not isinstance(v, (dict, list))]
    for k, v in data.items():
        if isinstance(v, dict):
            out.append(f"\n[{k}]")
            out += [f"{kk} = {val(vv)}" for kk, vv in v.items() if vv is not None]
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                out.append(f"\n[[{k}]]")
                out += [f"{kk} = {val(vv)}" for kk, vv in item.items()]
    return "\n".join(out) + "\n"


def _plot(cycles: dict, ident, rate: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from scipy import signal

    q1, s = cycles["q1"], cycles["strain"]
    ok = np.isfinite(q1) & np.isfinite(s)
    u, y = q1[ok] - np.mean(q1[ok]), s[ok]
    nper = int(min(len(u), 2 ** int(math.log2(max(len(u) // 2, 64)))))
    f, pxy = signal.csd(u, y, fs=rate, nperseg=nper)
    _, pxx = signal.welch(u, fs=rate, nperseg=nper)
    fig, ax = plt.subplots(figsize=(8, 3.5))
    m = (f > 0.2) & (f < min(0.45 * rate, 3 * ident.modes[-1].hz))
    ax.semilogy(f[m], np.abs(pxy[m] / pxx[m]), label="measured |strain / q1| (H1 estimate)")
    for i, mo in enumerate(ident.modes):
        ax.axvline(mo.hz, color="C1", ls="--", lw=1, label="identified modes" if i == 0 else None)
    for i, fc in enumerate(ident.config_hz):
        ax.axvline(fc, color="C2", ls=":", lw=1, label="the config's modes" if i == 0 else None)
    ax.set_xlabel("frequency (Hz)")
    ax.set_ylabel("strain per rad")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from fivebar_hil.analysis.identify import identify
    from fivebar_hil.records.runlog import read_cycles
    from fivebar_hil.records.runrecord import config_from_record, read_record

    d = Path(args.run_dir)
    if not d.is_dir():
        raise UserError(f"{d}: not a directory")
    record = read_record(d)
    if record is None:
        raise UserError(f"{d}: no run.json (a run directory of `fivebar-hil run` holds one)")
    cfg = config_from_record(record["config"], str(d / "run.json"))
    rate = float(record.get("rate_hz") or cfg.bus.rate_hz)
    cycles = read_cycles(d / "cycles.csv")
    ident = identify(cycles, cfg, rate)
    out = ident.as_dict()
    if args.write_config:
        path = Path(args.write_config)
        try:
            path.write_text(override_text(record, ident, str(d)))
        except OSError as e:
            raise UserError(f"--write-config {path}: cannot write: {e.strerror}") from None
        out["config_written"] = str(path)
    if not args.no_plot:
        try:
            _plot(cycles, ident, rate, d / "identify.png")
            out["plot"] = str(d / "identify.png")
        except Exception as e:  # noqa: BLE001 - the numbers are out; a plot is not worth a traceback
            print(f"warning: plot not written: {e}", file=sys.stderr)
    if args.json:
        files = {"config": out.get("config_written"), "plot": out.get("plot")}
        print(json.dumps({**out, "files": {k: v for k, v in files.items() if v}}))
        return 0
    print(f"identified from {d} ({ident.fit['samples']} cycles at {rate:g} Hz, R^2 {ident.fit['r2']:.6f}):")
    for i, (m, fc) in enumerate(zip(ident.modes, ident.config_hz, strict=False)):
        print(f"  mode {i + 1}: {m.hz:.4f} Hz (+/- {m.hz_std:.2g}), zeta {m.zeta:.4g} (+/- {m.zeta_std:.2g}); "
              f"the config's {fc:.4f} Hz ({100 * (m.hz / fc - 1):+.2f} %)")
    print(f"  EI: {ident.ei:.5g} N*m^2 (the config's {ident.ei_config:.5g}, "
          f"{100 * (ident.ei / ident.ei_config - 1):+.2f} %)")
    if args.write_config:
        print(f"config override written: {args.write_config}")
    return 0
