"""Plain-Python kernels of the 5-bar dynamics, unrolled over the modes, with a fused RK4 stepper.

The symbolic derivation (:mod:`fivebar_hil.model.derive`) leaves the joint-coordinate part of
the accelerations as code blocks (``_generated_fivebar.KERNEL_FULL`` / ``KERNEL_SIMPLIFIED``)
whose only link to the modes is through a few moments of the mode vectors.  This module
writes, once per model build, a Python function for a given number of modes ``n`` with every
mode sum written out and every quantity a local float, and compiles it: per evaluation there
are no loops, lists or numpy calls, which is what makes real-time-plus simulation possible in
CPython.  The source is fully determined by ``(variant, n)`` and can be inspected with
:func:`kernel_source`.

Accelerations: the mode block of M is the identity, so with ``B`` the coupling block,
``(M_rr - B^T B) qdd_r = tau - friction - h_r + B^T h_e`` (3x3, solved by cofactors) and
``eta_dd = -h_e - B qdd_r``.
"""
from __future__ import annotations

import re
from collections.abc import Callable, Sequence
from functools import cache
from math import cos, sin, tanh
from typing import Any

from fivebar_hil.model import _generated_fivebar as _gen

__all__ = ["kernel_source", "build_kernels", "make_arguments"]


def _sum(terms: list[str]) -> str:
    return " + ".join(terms) if terms else "0.0"


#: the joint-coordinate solve of the accelerations: friction, then the 3x3 system by cofactors
_SOLVE = (
    "t1 = tau1 - fv1 * q1d - fc1 * tanh(q1d * inv_eps) + r1",
    "t2 = tau2 - fv2 * q2d - fc2 * tanh(q2d * inv_eps) + r2",
    "t3 = tau3 - fv3 * q3d - fc3 * tanh(q3d * inv_eps) + r3",
    "k11 = m22 * m33 - m23 * m23",
    "k12 = m13 * m23 - m12 * m33",
    "k13 = m12 * m23 - m13 * m22",
    "k22 = m11 * m33 - m13 * m13",
    "k23 = m12 * m13 - m11 * m23",
    "k33 = m11 * m22 - m12 * m12",
    "idet = 1.0 / (m11 * k11 + m12 * k12 + m13 * k13)",
    "q1dd = (k11 * t1 + k12 * t2 + k13 * t3) * idet",
    "q2dd = (k12 * t1 + k22 * t2 + k23 * t3) * idet",
    "q3dd = (k13 * t1 + k23 * t2 + k33 * t3) * idet",
)


@cache
def kernel_source(variant: str, n: int) -> str:
    """Source of ``make(p, P, modal, fric) -> (accel, rhs, step)`` for ``n`` modes."""
    data = {"full": _gen.KERNEL_FULL, "simplified": _gen.KERNEL_SIMPLIFIED}[variant]
    modes = range(n)
    L = _make_prologue(data, modes)
    e = [f"_e{i}" for i in modes]
    ed = [f"_ed{i}" for i in modes]
    args = ", ".join(["q2", "q3", *e, "q1d", "q2d", "q3d", *ed, "tau1", "tau2", "tau3"])
    L.append(f"    def accel({args}):")
    L += ["        " + ln for ln in _accel_body(data, modes)]
    L += _rhs_and_step(["q1", "q2", "q3", *e], ["q1d", "q2d", "q3d", *ed])
    L.append("    return accel, rhs, step")
    return "\n".join(L) + "\n"


def _make_prologue(data: dict[str, Any], modes: range) -> list[str]:
    """``make``'s first lines: the parameters, Gram entries, the derivation's constants, friction and each
    mode's moments as locals."""
    L: list[str] = [
        "def make(p, P, modal, fric):",
        f"    ({', '.join(_gen.PARAMS)},) = p",
        f"    ({', '.join(_gen.GRAM)},) = P",
    ]
    L += ["    " + ln for ln in data["constants"]]
    L += [
        "    c0v, d1v, sv, w2v, dampv = modal",
        "    fv1, fv2, fv3, fc1, fc2, fc3, ceps = fric",
        "    inv_eps = 1.0 / ceps",
    ]
    for i in modes:
        L.append(f"    _c{i} = c0v[{i}]; _d{i} = d1v[{i}]; _s{i} = sv[{i}]; _w{i} = w2v[{i}]; _z{i} = dampv[{i}]")
    return L


def _accel_body(data: dict[str, Any], modes: range) -> list[str]:
    """The lines of ``accel`` (not indented): the mode forces and the aggregates the derivation's block uses,
    the block, the joint solve (_SOLVE) and the mode accelerations."""
    body = list(data["body"])
    text = "\n".join(body)
    A: list[str] = [f"_f{i} = _w{i} * _e{i} + _z{i} * _ed{i}" for i in modes]
    needed = {name: re.search(rf"\b{name}\b", text) is not None for name in _gen.KERNEL_INPUTS}
    needed["S"] = True       # tip slope, used by the mode accelerations
    A += _aggregates(needed, modes)
    A.append("C2 = cos(q2); S2 = sin(q2); C3 = cos(q3); S3 = sin(q3)")
    A += body
    A += _SOLVE
    A += list(data["kappa"])
    A.append("us = us - bw * Jp * S")
    A += [f"_a{i} = -(_c{i} * u0 + _d{i} * u1 + _s{i} * us + bw * _e{i} + _f{i})" for i in modes]
    A.append("return " + ", ".join(["q1dd", "q2dd", "q3dd", *[f"_a{i}" for i in modes]]) + ",")
    return A


def _aggregates(needed: dict[str, bool], modes: range) -> list[str]:
    """The mode sums (moments of the modal coordinates) among the block's inputs that it ``needed``."""
    agg = {
        "W0": [f"_c{i} * _e{i}" for i in modes], "W1": [f"_d{i} * _e{i}" for i in modes],
        "S": [f"_s{i} * _e{i}" for i in modes], "V0": [f"_c{i} * _ed{i}" for i in modes],
        "V1": [f"_d{i} * _ed{i}" for i in modes], "Sd": [f"_s{i} * _ed{i}" for i in modes],
        "F0": [f"_c{i} * _f{i}" for i in modes], "F1": [f"_d{i} * _f{i}" for i in modes],
        "Fs": [f"_s{i} * _f{i}" for i in modes],
    }
    A = [f"{name} = {_sum(terms)}" for name, terms in agg.items()
         if needed[name] or (name == "Sd" and needed["WWd"])]
    if needed["WW"]:
        A.append(f"WW = {_sum([f'_e{i} * _e{i}' for i in modes])} - Jp * S * S")
    if needed["WWd"]:
        A.append(f"WWd = 2.0 * ({_sum([f'_e{i} * _ed{i}' for i in modes])} - Jp * S * Sd)")
    return A


def _rhs_and_step(pos: list[str], vel: list[str]) -> list[str]:
    """The lines of ``rhs`` (dx/dt) and ``step`` (fused RK4, every stage unrolled) over the coordinates ``pos``
    and velocities ``vel``."""
    m = len(pos)

    def call(p: list[str], v: list[str], out: list[str], indent: str) -> str:
        return f"{indent}{', '.join(out)}, = accel({', '.join(p[1:] + v)}, tau1, tau2, tau3)"

    L = ["    def rhs(x, tau1, tau2, tau3):", f"        {', '.join(pos + vel)}, = x"]
    acc = [f"_k{j}" for j in range(m)]
    L.append(call(pos, vel, acc, "        "))
    L.append(f"        return [{', '.join(vel + acc)}]")

    L.append("    def step(x, tau1, tau2, tau3, h, nsteps):")
    L.append(f"        {', '.join(pos + vel)}, = x")
    L.append("        h2 = 0.5 * h; h6 = h / 6.0")
    L.append("        for _ in range(nsteps):")
    ind = "            "
    ks = [[f"_k{s}_{j}" for j in range(m)] for s in range(4)]
    ps = [pos] + [[f"_p{s}_{j}" for j in range(m)] for s in (1, 2, 3)]
    vs = [vel] + [[f"_v{s}_{j}" for j in range(m)] for s in (1, 2, 3)]
    L.append(call(ps[0], vs[0], ks[0], ind))
    for s, hh in ((1, "h2"), (2, "h2"), (3, "h")):
        for j in range(m):
            L.append(f"{ind}{ps[s][j]} = {pos[j]} + {hh} * {vs[s - 1][j]}; "
                     f"{vs[s][j]} = {vel[j]} + {hh} * {ks[s - 1][j]}")
        L.append(call(ps[s], vs[s], ks[s], ind))
    for j in range(m):
        L.append(f"{ind}{pos[j]} += h6 * ({vel[j]} + 2.0 * ({vs[1][j]} + {vs[2][j]}) + {vs[3][j]})")
        L.append(f"{ind}{vel[j]} += h6 * ({ks[0][j]} + 2.0 * ({ks[1][j]} + {ks[2][j]}) + {ks[3][j]})")
    L.append(f"        return [{', '.join(pos + vel)}]")
    return L


@cache
def _compiled(variant: str, n: int):
    src = kernel_source(variant, n)
    code = compile(src, f"<fivebar kernel {variant} n_modes={n}>", "exec")
    ns: dict = {"cos": cos, "sin": sin, "tanh": tanh}
    exec(code, ns)  # noqa: S102 - source generated above from the derivation's code blocks
    return ns["make"]


def build_kernels(variant: str, p: Sequence[float], P: Sequence[float],
                  modal: Sequence[Any], fric: Sequence[float]) -> tuple[Callable, Callable, Callable]:
    """``(accel, rhs, step)`` for the parameters ``p`` (``_generated_fivebar.PARAMS`` order).

    ``P``: Gram entries (P00, P01, P0s, P11, P1s, Pss) of the mode vectors (c0, d1, s);
    ``modal``: the sequences (c0, d1, s, omega^2, 2 zeta omega) (length n = number of modes);
    ``fric``: (viscous1..3, coulomb1..3, eps).  All values are converted to float.

    * ``accel(q2, q3, eta_1..eta_n, q1d, q2d, q3d, etad_1..etad_n, tau1, tau2, tau3)`` -> tuple
      of the n + 3 generalised accelerations;
    * ``rhs(x, tau1, tau2, tau3)`` -> list dx/dt for the state list ``x = [q, qd]``;
    * ``step(x, tau1, tau2, tau3, h, nsteps)`` -> list: ``nsteps`` RK4 steps of ``h`` (s).
    """
    make = _compiled(variant, len(modal[0]))
    return make(*make_arguments(p, P, modal, fric))


def make_arguments(p: Sequence[float], P: Sequence[float], modal: Sequence[Any],
                   fric: Sequence[float]) -> tuple[tuple, tuple, tuple, tuple]:
    """:func:`build_kernels`'s arguments as the generated ``make`` takes them (tuples of floats)."""
    return (tuple(float(v) for v in p), tuple(float(v) for v in P),
            tuple(tuple(float(v) for v in arr) for arr in modal), tuple(float(v) for v in fric))
