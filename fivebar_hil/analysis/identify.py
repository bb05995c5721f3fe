"""Identification of the flexible link's first modes and its bending stiffness from a run's records.

The data: ``cycles.csv`` of a run that excites joint 1 (the ``chirp`` trajectory), its
measured joint-1 angle ``q1`` (rad) and root strain ``strain`` (-), one sample per SYNC
(period ``P``), cycles with held feedback left out.

Why joint-1 angle to strain.  With the joint-1 motion as the input, the strip is a beam
clamped to a moving base: the modal equations (paper eq. 32, and the full model's modal
rows) are ``eta_i'' + 2 zeta_i omega_i eta_i' + omega_i^2 eta_i = -c_i(q2, q3) q1''`` whatever
the hub, the friction or the controller do, so the transfer function from ``q1`` to the strain
has its poles at the strip's *clamped-free* frequencies (payload included) -- the
``clamped-free`` line of ``fivebar-hil modes --config FILE`` -- and the damping ratios
``zeta_i``.  (From the torque, the poles would be those of the strip coupled to the hub and the
closed loop, which depend on the configuration and the controller.)

Method (prediction-error / output-error fit, scipy):

1. an H1 frequency-response estimate ``S_xy / S_xx`` (``scipy.signal.csd``/``welch``) gives the
   two most prominent resonance peaks in the excited band: the starting frequencies;
2. an output-error model in discrete time is fitted to the strain: per mode a second-order
   section whose poles are ``exp(s_i P)``, ``s_i = -zeta_i omega_i +/- j omega_i sqrt(1 -
   zeta_i^2)`` (exactly the sampled poles of the continuous mode whatever the hold), with free
   numerators, plus a short FIR of ``q1`` (the higher modes, quasi-static in the band) and an
   offset.  For given poles the output is linear in the numerators (variable projection: they
   are solved by linear least squares inside), so the nonlinear search
   (``scipy.optimize.least_squares``) is over ``(omega_1, zeta_1, omega_2, zeta_2)`` only;
   standard deviations come from its Jacobian and the residual variance.
3. EI: with the strip's length, mass per length and payload fixed, every clamped-free
   frequency scales as ``sqrt(EI)`` (``omega_i = lambda_i^2 sqrt(EI / (rho L^4))``, ``lambda_i``
   set by the payload ratios alone), so each mode gives ``EI_i = EI_cfg (omega_i /
   omega_i,cfg)^2``; the estimate is their inverse-variance weighted mean.  The ratio of the two
   modes checks the rest of the description (``fit.mode_ratio_error``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize, signal

from fivebar_hil.config import RobotConfig
from fivebar_hil.errors import UserError

#: taps of the FIR of q1 standing for the modes above the second (quasi-static in the band)
FIR_TAPS = 3


@dataclass
class ModeEstimate:
    """One identified mode: frequency (Hz), damping ratio (-), their standard deviations."""

    hz: float
    zeta: float
    hz_std: float = math.nan
    zeta_std: float = math.nan


@dataclass
class Identification:
    """What :func:`identify` found (SI; frequencies in Hz)."""

    modes: list[ModeEstimate]
    ei: float                     # N*m^2
    ei_per_mode: list[float]
    ei_config: float
    config_hz: list[float]        # clamped-free frequencies of the config the run's controller had
    fit: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {"modes": [{"hz": m.hz, "zeta": m.zeta, "hz_std": m.hz_std, "zeta_std": m.zeta_std}
                          for m in self.modes],
                "ei": self.ei, "fit": {**self.fit, "ei_per_mode": self.ei_per_mode, "ei_config": self.ei_config,
                                       "config_hz": self.config_hz}}


def _clamped_free_hz(cfg: RobotConfig, n: int = 2) -> np.ndarray:
    from fivebar_hil.model.beam import modes_for

    return np.asarray(modes_for(cfg.beam).omega[:n], float) / (2 * math.pi)


def _sections(poles: list[tuple[float, float]], period: float) -> list[np.ndarray]:
    """Denominators [1, a1, a2] of the sampled modes (omega rad/s, zeta)."""
    out = []
    for w, z in poles:
        z = min(max(z, 0.0), 0.99)
        r = math.exp(-z * w * period)
        th = w * period * math.sqrt(1.0 - z * z)
        out.append(np.array([1.0, -2.0 * r * math.cos(th), r * r]))
    return out


def _regressors(u: np.ndarray, dens: list[np.ndarray]) -> np.ndarray:
    cols = []
    for a in dens:
        x = signal.lfilter([1.0], a, u)
        for d in range(3):
            cols.append(np.concatenate([np.zeros(d), x[:len(x) - d]]))
    for d in range(FIR_TAPS):
        cols.append(np.concatenate([np.zeros(d), u[:len(u) - d]]))
    cols.append(np.ones_like(u))
    return np.column_stack(cols)


def _peaks(u: np.ndarray, y: np.ndarray, fs: float, band: tuple[float, float]) -> tuple[list[float], dict]:
    """The two most prominent resonances (Hz) of the H1 estimate within ``band`` (Hz)."""
    nper = int(min(len(u), 2 ** int(math.log2(max(len(u) // 2, 64)))))
    f, pxy = signal.csd(u, y, fs=fs, nperseg=nper)
    _, pxx = signal.welch(u, fs=fs, nperseg=nper)
    h = np.abs(pxy / np.where(pxx > 0, pxx, np.inf))
    m = (f >= band[0]) & (f <= band[1])
    if m.sum() < 8:
        raise UserError(f"the excited band {band[0]:.3g}-{band[1]:.3g} Hz holds too few frequency bins: "
                        "the run is too short for identification")
    idx = np.flatnonzero(m)
    hm = h[idx]
    pk, props = signal.find_peaks(np.log(hm + 1e-300), prominence=0.5)
    if len(pk) < 2:
        raise UserError("fewer than two resonances in the strain's response to joint 1: was joint 1 "
                        "excited (trajectory 'chirp')?")
    best = pk[np.argsort(props["prominences"])[::-1][:2]]
    fr = sorted(float(f[idx[k]]) for k in best)
    return fr, {"frf_resolution_hz": float(f[1] - f[0])}


def identify(cycles: dict[str, np.ndarray], cfg: RobotConfig, rate_hz: float,
             band_hz: tuple[float, float] | None = None) -> Identification:
    """Identify the first two clamped-free modes and EI from a run's columns (see the module docstring).

    ``cfg``: the description the run's controller had (EI, strip and payload); ``rate_hz``: the
    SYNC rate of the records.
    """
    u, y = _usable_stretch(cycles)
    period = 1.0 / rate_hz
    if len(u) < 5 * rate_hz:
        raise UserError(f"{len(u)} usable cycles ({len(u) * period:.2g} s): identification needs at least 5 s "
                        "of joint-1 excitation (trajectory 'chirp')")
    f_cfg = _clamped_free_hz(cfg, 2)
    if band_hz is None:
        band_hz = (0.4 * f_cfg[0], min(1.8 * f_cfg[1], 0.45 * rate_hz))
    f0, info = _peaks(u, y, rate_hz, band_hz)
    sol = _fit_modes(u, y, period, f0, max(cfg.beam.damping_ratio, 1e-3))
    res = sol.fun
    modes = _mode_estimates(sol)
    ei_cfg = cfg.beam.ei
    ei, ei_i = _ei_estimate(modes, f_cfg, ei_cfg)
    y_var = float(np.var(y))
    fit = {"method": "output-error, variable projection (scipy.optimize.least_squares)",
           "samples": int(len(u)), "band_hz": [float(band_hz[0]), float(band_hz[1])],
           "start_hz": f0, "r2": 1.0 - float(np.var(res)) / y_var if y_var > 0 else math.nan,
           "residual_rms": float(np.sqrt(np.mean(res * res))), "nfev": int(sol.nfev),
           "mode_ratio_error": float((modes[1].hz / modes[0].hz) / (f_cfg[1] / f_cfg[0]) - 1.0), **info}
    return Identification(modes, ei, [float(v) for v in ei_i], float(ei_cfg), [float(v) for v in f_cfg], fit)


def _usable_stretch(cycles: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(u, y): joint 1 (rad, its mean removed) and the strain over the longest stretch of consecutive cycles
    with both finite and not held; UserError when a column is missing or no cycle is usable."""
    for col in ("q1", "strain"):
        if col not in cycles:
            raise UserError(f"cycles.csv has no column {col!r}")
    q1, strain = cycles["q1"], cycles["strain"]
    ok = np.isfinite(q1) & np.isfinite(strain)
    if "held" in cycles:
        ok &= cycles["held"] != 1
    # the longest stretch of consecutive usable cycles (the fit runs a recursion over the samples)
    runs = np.flatnonzero(np.diff(np.concatenate([[0], ok.astype(int), [0]])))
    starts, ends = runs[::2], runs[1::2]
    if not len(starts):
        raise UserError("cycles.csv has no cycle with both q1 and strain")
    i = int(np.argmax(ends - starts))
    sl = slice(starts[i], ends[i])
    return q1[sl] - np.mean(q1[sl]), strain[sl]


def _fit_modes(u: np.ndarray, y: np.ndarray, period: float, f0: list[float], zeta0: float) -> Any:
    """The output-error fit (scipy's least_squares result) of two modes, p = (omega_1 rad/s, zeta_1, omega_2,
    zeta_2), from the start frequencies ``f0`` (Hz) and damping ``zeta0``; the FIR part by least squares."""
    def residual(p: np.ndarray) -> np.ndarray:
        dens = _sections([(p[0], p[1]), (p[2], p[3])], period)
        phi = _regressors(u, dens)
        theta, *_ = np.linalg.lstsq(phi, y, rcond=None)
        return phi @ theta - y

    x0 = np.array([2 * math.pi * f0[0], zeta0, 2 * math.pi * f0[1], zeta0])
    lo = np.array([0.5 * x0[0], 0.0, 0.5 * x0[2], 0.0])
    hi = np.array([1.5 * x0[0], 0.5, 1.5 * x0[2], 0.5])
    scale = np.array([x0[0], 0.01, x0[2], 0.01])
    return optimize.least_squares(residual, x0, bounds=(lo, hi), x_scale=scale, method="trf", xtol=1e-12,
                                  ftol=1e-14, gtol=1e-14, max_nfev=400)


def _mode_estimates(sol: Any) -> list[ModeEstimate]:
    """The two modes of the fit (Hz, damping ratio) with standard deviations from its Jacobian (NaN when
    singular)."""
    p = sol.x
    res = sol.fun
    dof = max(len(res) - len(p) - 2 * 3 - FIR_TAPS - 1, 1)
    s2 = float(res @ res) / dof
    try:
        cov = np.linalg.inv(sol.jac.T @ sol.jac) * s2
        std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        std = np.full(4, math.nan)
    return [ModeEstimate(float(p[0] / (2 * math.pi)), float(p[1]), float(std[0] / (2 * math.pi)), float(std[1])),
            ModeEstimate(float(p[2] / (2 * math.pi)), float(p[3]), float(std[2] / (2 * math.pi)), float(std[3]))]


def _ei_estimate(modes: list[ModeEstimate], f_cfg: Any, ei_cfg: float) -> tuple[float, list[float]]:
    """EI (N*m^2) from each mode (the configured EI scaled by the squared frequency ratio to the configured
    modes ``f_cfg``, Hz) and their geometric mean weighted by the inverse relative variances."""
    ei_i = [ei_cfg * (m.hz / fc) ** 2 for m, fc in zip(modes, f_cfg, strict=False)]
    rel_std = [2 * m.hz_std / m.hz if m.hz_std > 0 else math.inf for m in modes]
    w = np.array([1.0 / r ** 2 if math.isfinite(r) and r > 0 else 0.0 for r in rel_std])
    if w.sum() == 0:
        w = np.array([1.0, 0.0])
    return float(math.exp(np.sum(w * np.log(ei_i)) / w.sum())), ei_i
