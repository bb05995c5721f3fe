"""``fivebar-hil modes``: natural frequencies of the single flexible link against hub inertia.

For each hub inertia the command reports the nonzero natural frequencies of the
free, zero-torque link from the truncated modal model (exact mass-matrix
inverse; with ``--paper-form`` also the paper's eq. 13), the continuum answer,
and the clamped-free and pinned-free limits.  ``--plot`` draws the paper's
Figure 6 with the continuum and the limits, and the model's relative error.
"""
from __future__ import annotations

import argparse
import io
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from fivebar_hil.config import load_config
from fivebar_hil.errors import UserError

#: number of hub inertias from which the sweep is reported with a progress note on stderr
_PROGRESS_FROM = 200
#: the plot's dense sweep spans I_b * 10**(+-_SPAN_DECADES) when fewer than 3 inertias are given
_SPAN_DECADES = 3
#: at most this many modes are drawn (the table and JSON carry all of them)
_PLOT_MODES = 6


def configure(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The options of ``fivebar-hil modes`` on its parser ``p``."""
    p.description = __doc__.splitlines()[0].split(": ", 1)[1]
    p.add_argument("--config", metavar="FILE", default="single_link",
                   help="robot description: 'single_link' (default), 'fivebar' or a TOML file")
    p.add_argument("--length", type=float, metavar="M", help="elastic length L (m)")
    p.add_argument("--ei", type=float, metavar="NM2", help="flexural rigidity EI (N m^2)")
    p.add_argument("--rho", type=float, metavar="KG_PER_M", help="mass per unit length (kg/m)")
    p.add_argument("--hub-inertia", type=float, nargs="+", metavar="KGM2",
                   help="hub inertia(s) I_h (kg m^2); default: joints[0].hub_inertia of the config")
    p.add_argument("--sweep", nargs=3, metavar=("LO", "HI", "N"),
                   help="log sweep of N hub inertias from LO to HI (kg m^2), instead of --hub-inertia")
    p.add_argument("--payload-mass", type=float, metavar="KG", help="tip point mass (kg)")
    p.add_argument("--payload-inertia", type=float, metavar="KGM2",
                   help="tip rotary inertia about the bending axis (kg m^2)")
    p.add_argument("--modes", type=int, metavar="N", help="clamped-free modes retained (default: the config's)")
    p.add_argument("--paper-form", action="store_true",
                   help="also give the paper's eq. 13 (1/I_h in place of the exact Schur complement)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    p.add_argument("--plot", metavar="FILE.png", help="draw frequencies vs hub inertia (Figure 6) to a PNG")
    return p


@dataclass(frozen=True)
class _Beam:
    length: float
    ei: float
    rho: float
    payload_mass: float
    payload_inertia: float
    n_modes: int
    hub_inertia: tuple[float, ...]

    @property
    def inertia_about_root(self) -> float:
        return self.rho * self.length ** 3 / 3.0 + self.payload_mass * self.length ** 2 + self.payload_inertia


def _number(name: str, value: float, *, positive: bool) -> float:
    if not math.isfinite(value) or (value <= 0 if positive else value < 0):
        raise UserError(f"{name} {value!r}: must be a finite number {'> 0' if positive else '>= 0'}")
    return float(value)


def _beam_from_args(args: argparse.Namespace) -> _Beam:
    cfg = load_config(args.config)
    b = cfg.beam
    length = _number("--length", b.length if args.length is None else args.length, positive=True)
    ei = _number("--ei", b.ei if args.ei is None else args.ei, positive=True)
    rho = _number("--rho", b.rho if args.rho is None else args.rho, positive=True)
    mp = _number("--payload-mass", b.payload_mass if args.payload_mass is None else args.payload_mass,
                 positive=False)
    jp = _number("--payload-inertia",
                 b.payload_inertia if args.payload_inertia is None else args.payload_inertia, positive=False)
    n = b.n_modes if args.modes is None else args.modes
    if not 1 <= n <= 40:
        raise UserError(f"--modes {n}: must be between 1 and 40")
    if args.sweep is not None and args.hub_inertia is not None:
        raise UserError("give either --hub-inertia or --sweep, not both")
    if args.sweep is not None:
        try:
            lo, hi, count = float(args.sweep[0]), float(args.sweep[1]), int(args.sweep[2])
        except ValueError:
            raise UserError(f"--sweep {' '.join(args.sweep)}: needs two numbers and a whole count") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
            raise UserError(f"--sweep {lo!r} {hi!r}: needs 0 < LO < HI (kg m^2)")
        if not 2 <= count <= 10000:
            raise UserError(f"--sweep count {count}: must be between 2 and 10000")
        inertias = tuple(float(v) for v in np.logspace(math.log10(lo), math.log10(hi), count))
    elif args.hub_inertia is not None:
        inertias = tuple(_number("--hub-inertia", v, positive=False) for v in args.hub_inertia)
    else:
        inertias = (float(cfg.joints[0].hub_inertia),)
    if args.paper_form and min(inertias) <= 0:
        raise UserError("--paper-form needs every hub inertia > 0 (the paper's form divides by I_h)")
    return _Beam(length, ei, rho, mp, jp, int(n), inertias)


def _plot_path(text: str) -> Path:
    path = Path(text)
    if path.suffix.lower() != ".png":
        raise UserError(f"--plot {text}: the file name must end in .png")
    if not path.parent.is_dir():
        raise UserError(f"--plot {text}: directory {str(path.parent)!r} does not exist")
    return path


def _sweep(beam: _Beam, inertias: Any, paper_form: bool, progress: bool = False) -> dict[str, np.ndarray]:
    """Model, paper-form and continuum frequencies (Hz), one row per hub inertia."""
    from fivebar_hil.model.beam import clamped_free_modes
    from fivebar_hil.model.single_link import exact_frequencies_hz, natural_frequencies_hz

    modes = clamped_free_modes(beam.length, beam.ei, beam.rho, beam.n_modes, beam.payload_mass,
                               beam.payload_inertia)
    n = beam.n_modes
    out = {"model": np.empty((len(inertias), n)), "exact": np.empty((len(inertias), n)),
           "paper": np.full((len(inertias), n), np.nan)}
    for k, ih in enumerate(inertias):
        if progress and k % 100 == 0:
            print(f"fivebar-hil modes: hub inertia {k + 1}/{len(inertias)}", file=sys.stderr)
        out["model"][k] = natural_frequencies_hz(modes, ih)
        out["exact"][k] = exact_frequencies_hz(beam.length, beam.ei, beam.rho, ih, n, beam.payload_mass,
                                               beam.payload_inertia)
        if paper_form:
            out["paper"][k] = natural_frequencies_hz(modes, ih, paper_form=True)
    return out


def _result(beam: _Beam, paper_form: bool, progress: bool) -> dict[str, Any]:
    from fivebar_hil.model.single_link import clamped_free_hz, pinned_free_hz

    f = _sweep(beam, beam.hub_inertia, paper_form, progress)
    res: dict[str, Any] = {
        "modes": beam.n_modes,
        "hub_inertia": list(beam.hub_inertia),
        "model_hz": f["model"].tolist(),
        "exact_hz": f["exact"].tolist(),
        "clamped_free_hz": clamped_free_hz(beam.length, beam.ei, beam.rho, beam.n_modes, beam.payload_mass,
                                           beam.payload_inertia).tolist(),
        "pinned_free_hz": pinned_free_hz(beam.length, beam.ei, beam.rho, beam.n_modes, beam.payload_mass,
                                         beam.payload_inertia).tolist(),
        "inertia_about_root": beam.inertia_about_root,
        "beam": {"length": beam.length, "ei": beam.ei, "rho": beam.rho, "payload_mass": beam.payload_mass,
                 "payload_inertia": beam.payload_inertia},
    }
    if paper_form:
        res["paper_hz"] = f["paper"].tolist()
    return res


def _table(res: dict[str, Any]) -> str:
    b = res["beam"]
    ib = res["inertia_about_root"]
    lines = [
        f"strip: L = {b['length']:g} m, EI = {b['ei']:.6g} N m^2, rho = {b['rho']:.6g} kg/m, "
        f"tip mass {b['payload_mass']:g} kg, tip inertia {b['payload_inertia']:g} kg m^2",
        f"inertia about the root I_b = {ib:.6g} kg m^2; {res['modes']} clamped-free modes retained",
        "clamped-free (I_h -> inf) Hz: " + "  ".join(f"{v:.4f}" for v in res["clamped_free_hz"]),
        "pinned-free  (I_h -> 0)   Hz: " + "  ".join(f"{v:.4f}" for v in res["pinned_free_hz"]),
        "",
    ]
    paper = "paper_hz" in res
    head = f"{'I_h kg m^2':>12} {'I_h/I_b':>10} {'mode':>4} {'model Hz':>12} {'exact Hz':>12} {'error %':>9}"
    if paper:
        head += f" {'paper Hz':>12} {'error %':>9}"
    lines += [head, "-" * len(head)]
    for k, ih in enumerate(res["hub_inertia"]):
        for i, (fm, fe) in enumerate(zip(res["model_hz"][k], res["exact_hz"][k], strict=False)):
            row = (f"{ih:12.5g} {ih / ib:10.4g} {i + 1:4d} {fm:12.4f} {fe:12.4f} "
                   f"{100.0 * (fm / fe - 1.0):+9.4f}")
            if paper:
                fp = res["paper_hz"][k][i]
                row += f" {fp:12.4f} {100.0 * (fp / fe - 1.0):+9.4f}"
            lines.append(row if i == 0 else " " * 23 + row[23:])
    return "\n".join(lines)


def _plot(beam: _Beam, res: dict[str, Any], path: Path, paper_form: bool, progress: bool) -> None:
    """The frequencies against the hub inertia (kg m^2) and the model's error (%) as a PNG at ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ib = beam.inertia_about_root
    given = np.array(beam.hub_inertia)
    if len(given) >= 3:
        ih = np.sort(given)
        f = _sweep(beam, ih, paper_form, progress)
    else:
        ih = np.logspace(math.log10(ib) - _SPAN_DECADES, math.log10(ib) + _SPAN_DECADES, 121)
        f = _sweep(beam, ih, paper_form, progress)
    k = min(beam.n_modes, _PLOT_MODES)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, (ax, ex) = plt.subplots(2, 1, figsize=(8.5, 8.0), sharex=True,
                                 gridspec_kw={"height_ratios": [2.2, 1.0], "hspace": 0.08})
    for i in range(k):
        _draw_mode(ax, ex, i, colors[i % len(colors)], ih, f, res, paper_form)
    for v in given if len(given) < 3 else ():
        for a in (ax, ex):
            a.axvline(v, color="0.4", lw=0.8, ls=":")
        ax.annotate(f"I_h = {v:.3g}", (v, 0.0), xycoords=("data", "axes fraction"), xytext=(3, 4),
                    textcoords="offset points", fontsize=8, color="0.3")
    _frequency_axes(ax, beam, f, res, paper_form)
    _error_axes(ex, f, k, paper_form)
    buf = io.BytesIO()
    try:
        fig.savefig(buf, dpi=120, bbox_inches="tight", format="png")
    finally:
        plt.close(fig)
    try:
        path.write_bytes(buf.getvalue())
    except OSError as e:
        raise UserError(f"--plot {path}: cannot write: {e.strerror or e}") from None


def _draw_mode(ax: Any, ex: Any, i: int, c: str, ih: np.ndarray, f: dict[str, np.ndarray], res: dict[str, Any],
               paper_form: bool) -> None:
    """Mode ``i`` in colour ``c`` over the hub inertias ``ih`` (kg m^2): the model's frequency (Hz) and every
    n-th exact one on ``ax`` with the two limits, the model's error (%) on ``ex``; the paper's form with it."""
    step = max(1, len(ih) // 25)
    ax.plot(ih, f["model"][:, i], "-", color=c, lw=1.8, label=f"mode {i + 1} (model)")
    ax.plot(ih[::step], f["exact"][::step, i], "o", mfc="none", mec="k", ms=4.5, mew=0.8)
    if paper_form:
        ax.plot(ih, f["paper"][:, i], "-.", color=c, lw=1.2)
    # the limits, each drawn over the half of the sweep it is the asymptote of
    mid = math.sqrt(ih[0] * ih[-1])
    ax.hlines(res["clamped_free_hz"][i], mid / 10.0, ih[-1] * 1.6, color=c, ls="--", lw=1.0)
    ax.hlines(res["pinned_free_hz"][i], ih[0] / 1.6, mid * 10.0, color=c, ls=(0, (1.5, 2.5)), lw=1.2)
    err = np.abs(f["model"][:, i] / f["exact"][:, i] - 1.0) * 100.0
    ex.plot(ih, np.maximum(err, 1e-12), "-", color=c, lw=1.5)
    if paper_form:
        perr = np.abs(f["paper"][:, i] / f["exact"][:, i] - 1.0) * 100.0
        ex.plot(ih, np.maximum(perr, 1e-12), "-.", color=c, lw=1.1)


def _frequency_axes(ax: Any, beam: _Beam, f: dict[str, np.ndarray], res: dict[str, Any], paper_form: bool) -> None:
    """The frequency panel's scales (log-log, Hz against kg m^2), title, grid, legend of the line styles and the
    I_h / I_b axis on top."""
    ib = beam.inertia_about_root
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_ylim(bottom=0.4 * min(np.nanmin(f["model"][:, 0]), res["clamped_free_hz"][0]))   # room for the legend
    ax.set_ylabel("natural frequency (Hz)")
    tip = ""
    if beam.payload_mass or beam.payload_inertia:
        tip = f", tip {beam.payload_mass:g} kg / {beam.payload_inertia:g} kg m²"
    ax.set_title(f"Single flexible link: frequencies vs hub inertia ({beam.n_modes}-mode model{tip})\n"
                 f"L = {beam.length:g} m, EI = {beam.ei:.4g} N m², ρ = {beam.rho:.4g} kg/m, "
                 f"I_b = {ib:.4g} kg m²", fontsize=10)
    ax.grid(True, which="major", alpha=0.35)
    ax.grid(True, which="minor", alpha=0.12)
    # line styles, in grey, after the modes' colours
    ax.plot([], [], "o", mfc="none", mec="k", ms=4.5, mew=0.8, label="continuum (exact)")
    if paper_form:
        ax.plot([], [], "-.", color="0.3", lw=1.2, label="paper eq. 13")
    ax.plot([], [], "--", color="0.3", lw=1.0, label="clamped-free (I_h → ∞)")
    ax.plot([], [], ls=(0, (1.5, 2.5)), color="0.3", lw=1.2, label="pinned-free (I_h → 0)")
    ax.legend(fontsize=8, ncol=2, loc="lower left", framealpha=0.9)
    top = ax.secondary_xaxis("top", functions=(lambda x: x / ib, lambda r: r * ib))
    top.set_xlabel("I_h / I_b", fontsize=9)


def _error_axes(ex: Any, f: dict[str, np.ndarray], k: int, paper_form: bool) -> None:
    """The error panel's scales (log, % against kg m^2), labels, grid and its lower limit from the ``k`` modes
    drawn; the legend of the two forms with the paper's."""
    ex.set_yscale("log")
    ex.set_xlabel("hub inertia I_h (kg m²)")
    ex.set_ylabel("|model / exact − 1| (%)")
    ex.grid(True, which="major", alpha=0.35)
    lo = max(1e-9, np.nanmin(np.abs(f["model"][:, :k] / f["exact"][:, :k] - 1.0)) * 100.0 / 3.0)
    ex.set_ylim(bottom=lo)
    if paper_form:
        ex.plot([], [], "-", color="0.3", label="model (exact inverse)")
        ex.plot([], [], "-.", color="0.3", label="paper eq. 13")
        ex.legend(fontsize=8, loc="upper right")


def run(args: argparse.Namespace) -> int:
    beam = _beam_from_args(args)
    path = _plot_path(args.plot) if args.plot else None
    progress = len(beam.hub_inertia) >= _PROGRESS_FROM
    try:
        res = _result(beam, args.paper_form, progress)
    except ValueError as e:          # a parameter the model refuses
        raise UserError(str(e)) from None
    if path is not None:                 # written first, so that a failure prints nothing else
        _plot(beam, res, path, args.paper_form, progress)
    if args.json:
        print(json.dumps({**res, "files": {} if path is None else {"plot": str(path)}}))
    else:
        print(_table(res))
        if path is not None:
            print(f"\nplot written to {path}")
    return 0
