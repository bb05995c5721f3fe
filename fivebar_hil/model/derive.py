"""Symbolic derivation of the 5-bar dynamics, rigid and with a flexible link 4 (paper eqs. 1, 14-34).

Run ``python -m fivebar_hil.model.derive`` to regenerate ``_generated_fivebar.py`` (committed;
``--check`` only compares).  Nothing here is imported at run time: the models use the
generated plain-Python code.

Kinematics (see :mod:`fivebar_hil.config`)
-----------------------------------------
Base frame ``(x, y, z)``, z up.  The linkage plane turns with ``q1`` about z; in it
``e_r = (cos q1, sin q1, 0)`` is the radial and ``e_z`` the vertical direction, and
``e_t = (-sin q1, cos q1, 0)`` is the plane normal.  ``u(t) = cos t e_r + sin t e_z``.

* link 1: CoG at ``lc1 u(q2)``; link 2: CoG at ``lc2 u(q3)``;
* link 3: CoG at ``l2 u(q3) + lc3 u(q2)``;
* link 4, rigid part: CoG at ``A - lc4 u(q3)``, ``A = l1 u(q2)``;
* strip point at distance ``a`` from A: ``A - a u(q3) + w(a, t) e_t``;
* tip body (mass ``mp``, rotary inertia ``Jp`` about the bending axis) at ``a = h4``.

A rigid link with angle ``t`` has the body frame ``[e_t, u_perp(t), u(t)]`` (plane normal,
in-plane normal, link axis), in which its inertia is ``diag(I11, I22, I33)``.  The tip body's
frame is link 4's frame turned by ``-w'(h4)`` about ``u_perp`` (the strip's tangent is
``-u + w' e_t``).  The strip's own cross-section inertia (``Is11, Is22, Is33`` about its CoG,
beyond the line mass) moves rigidly with link 4; the section's rotation by the bending slope is
neglected (Euler-Bernoulli), as the beam modes do.

The deflection enters the kinetic energy only through the moments of the mass measure
``dmu = rho da + mp delta(a - h4)`` (strip line mass plus tip mass)::

    W0 = int w dmu      W1 = int a w dmu     WW = int w^2 dmu     S = w'(h4)
    V0, V1, Sd, WWd = time derivatives of W0, W1, S, WW

and ``int wdot^2 dmu + Jp Sd^2 = sum eta_i_dot^2`` (mass-normalised modes).  With
``w = sum phi_i eta_i`` these are ``W0 = c0.eta``, ``W1 = d1.eta``, ``S = s.eta`` with the
mode vectors ``c0 = int_rho_phi``, ``d1 = gamma - Jp tip_slope``, ``s = tip_slope`` and
``WW = eta.eta - Jp S^2``, so the derivation holds for any number of modes: the
Euler-Lagrange equation of mode ``i`` is ``sum_k v_k,i (d/dt dL/dV_k - dL/dW_k) +
eta_i_dd - 2 dL/dWW (G eta)_i + omega_i^2 eta_i = 0`` (``v = (c0, d1, s)``, ``G = I - Jp s s^T``).

Generated output
----------------
For each variant (``full``: all terms of eq. 21; ``simplified``: eqs. 29-32, i.e. the
Lagrangian without the ``W0``, ``W1`` and ``WW`` terms = M12, M13 and rho int w^2 of M11)
the module holds

* ``make_terms_<variant>(p)`` -> ``terms(q2, q3, q1d, q2d, q3d, W0, W1, WW, V0, V1, WWd, Sd)``
  returning ``(M11, M12, M13, M22, M23, M33, alpha (3x3 row-major), h1, h2, h3, beta0, beta1,
  betas, betaW)``: the rigid block of M, the coupling ``M[j, 3 + i] = sum_k alpha[j][k]
  v_k,i``, the rigid-coordinate forces (Coriolis/centrifugal + gravity) and the mode forces
  ``h_i = sum_k v_k,i beta_k + betaW (G eta)_i + omega_i^2 eta_i``;
* ``KERNEL_<VARIANT>``: code blocks (parameter-only constants, then statements) of the
  accelerations through the 3x3 Schur complement of the mode block (M's mode block is I):
  inputs ``KERNEL_INPUTS`` plus the Gram matrix ``P`` of the mode vectors; outputs the reduced
  joint block ``m11..m33``, its right-hand side ``r1..r3`` (without torques and friction),
  ``bw`` and, given the joint accelerations, ``u0, u1, us`` (the mode accelerations are
  ``-(c0_i u0 + d1_i u1 + s_i (us - bw Jp S) + (bw + omega_i^2) eta_i + 2 zeta omega_i eta_i_dot)``).
  :mod:`fivebar_hil.model.kernels` assembles them into code unrolled over the modes;
* ``make_rigid(p)`` -> ``(mass, coriolis, gravity, potential)`` of the rigid linkage;

``p`` is the tuple of parameter values in the order :data:`PARAMS`.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path

import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

__all__ = ["PARAMS", "derive", "generate_source", "main", "GENERATED"]

GENERATED = Path(__file__).with_name("_generated_fivebar.py")

PARAMS = (
    "l1", "l2", "lc1", "lc2", "lc3", "lc4", "m1", "m2", "m3", "m4",
    "I1_11", "I1_22", "I1_33", "I2_11", "I2_22", "I2_33",
    "I3_11", "I3_22", "I3_33", "I4_11", "I4_22", "I4_33",
    "rho", "h4", "mp", "Jp", "Is11", "Is22", "Is33",
    "Ih1", "Ih2", "Ih3", "g",
)
_P = {name: sp.Symbol(name, real=True) for name in PARAMS}
# Gram matrix of the mode vectors (c0, d1, s): numbers at build time, constants here.
_GRAM = tuple(f"P{a}{b}" for a in "01s" for b in "01s" if "01s".index(a) <= "01s".index(b))
_G = {name: sp.Symbol(name, real=True) for name in _GRAM}

# generalised coordinates: cosines/sines of q2, q3 (q1 drops out), velocities, accelerations
C1, S1, C2, S2, C3, S3 = sp.symbols("c1 s1 C2 S2 C3 S3", real=True)
Q1D, Q2D, Q3D = sp.symbols("q1d q2d q3d", real=True)
Q1DD, Q2DD, Q3DD = sp.symbols("q1dd q2dd q3dd", real=True)
# deflection aggregates (see module docstring) and their derivatives
W0, W1, WW, S = sp.symbols("W0 W1 WW S", real=True)
V0, V1, WWD, SD = sp.symbols("V0 V1 WWd Sd", real=True)
A0, A1, WWDD, AS = sp.symbols("A0 A1 WWdd As", real=True)
# local deflection at a strip point and its rate, and the distance a
WL, WLD, ALEN = sp.symbols("w wdot a", real=True)
TTL, KEMOD = sp.symbols("TTline KEmodal", real=True)

#: total time derivative of each variable
_DDT = {
    C1: -S1 * Q1D, S1: C1 * Q1D, C2: -S2 * Q2D, S2: C2 * Q2D, C3: -S3 * Q3D, S3: C3 * Q3D,
    Q1D: Q1DD, Q2D: Q2DD, Q3D: Q3DD,
    W0: V0, W1: V1, WW: WWD, S: SD, V0: A0, V1: A1, WWD: WWDD, SD: AS,
    WL: WLD,
}
_QD = (Q1D, Q2D, Q3D)
_QDD = (Q1DD, Q2DD, Q3DD)
_ANGLE = {1: (C1, S1), 2: (C2, S2), 3: (C3, S3)}
_PAIRS = ((C1, S1), (C2, S2), (C3, S3))


def ddt(f: sp.Expr) -> sp.Expr:
    """Total time derivative through :data:`_DDT`."""
    return sp.Add(*[f.diff(v) * dv for v, dv in _DDT.items() if f.has(v)])


def d_dq(f: sp.Expr, j: int) -> sp.Expr:
    """Partial derivative with respect to the angle q_j (through its cosine and sine)."""
    c, s = _ANGLE[j]
    return f.diff(c) * (-s) + f.diff(s) * c


def trig_reduce(f: sp.Expr) -> sp.Expr:
    """Normal form modulo cos^2 + sin^2 = 1: every sine appears at most to the first power."""
    f = sp.expand(f)
    for c, s in _PAIRS:
        while True:
            g = f.replace(lambda e, s=s: e.is_Pow and e.base == s and e.exp >= 2,
                          lambda e, c=c, s=s: s ** (e.exp - 2) * (1 - c ** 2))
            g = sp.expand(g)
            if g == f:
                break
            f = g
    return f


def _vec(*xs: sp.Expr) -> sp.Matrix:
    return sp.Matrix(xs)


def _frames() -> tuple[sp.Matrix, sp.Matrix, sp.Matrix, Callable[[sp.Expr, sp.Expr], sp.Matrix]]:
    """Base-frame unit vectors e_r, e_t, e_z and u(t) as a function of (cos t, sin t)."""
    er = _vec(C1, S1, 0)
    et = _vec(-S1, C1, 0)
    ez = _vec(0, 0, 1)

    def u(c: sp.Expr, s: sp.Expr) -> sp.Matrix:
        return c * er + s * ez

    return er, et, ez, u


def _body_rotation(c: sp.Expr, s: sp.Expr) -> sp.Matrix:
    """Rotation matrix (columns = body axes in the base frame) of a link at angle t."""
    er, et, ez, u = _frames()
    uperp = -s * er + c * ez
    return sp.Matrix.hstack(et, uperp, u(c, s))


def _omega_body(R: sp.Matrix) -> sp.Matrix:
    """Angular velocity in body axes from R^T dR/dt (skew)."""
    Om = (R.T * R.applyfunc(ddt)).applyfunc(trig_reduce)
    return _vec(Om[2, 1], Om[0, 2], Om[1, 0])


def _rigid_body_ke(pos: sp.Matrix, R: sp.Matrix, m: sp.Expr, inertia: tuple) -> sp.Expr:
    v = pos.applyfunc(ddt)
    om = _omega_body(R)
    return sp.Rational(1, 2) * m * (v.T * v)[0] + sp.Rational(1, 2) * sum(
        i * w ** 2 for i, w in zip(inertia, om, strict=False))


def lagrangian() -> tuple[sp.Expr, sp.Expr]:
    """(kinetic energy without the modal term 1/2 |eta_dot|^2, gravitational potential)."""
    p = _P
    er, et, ez, u = _frames()
    u2, u3 = u(C2, S2), u(C3, S3)
    R2, R3 = _body_rotation(C2, S2), _body_rotation(C3, S3)
    A = p["l1"] * u2
    bodies = [  # (CoG position, rotation, mass, (I11, I22, I33))
        (p["lc1"] * u2, R2, p["m1"], (p["I1_11"], p["I1_22"], p["I1_33"])),
        (p["lc2"] * u3, R3, p["m2"], (p["I2_11"], p["I2_22"], p["I2_33"])),
        (p["l2"] * u3 + p["lc3"] * u2, R2, p["m3"], (p["I3_11"], p["I3_22"], p["I3_33"])),
        (A - p["lc4"] * u3, R3, p["m4"], (p["I4_11"], p["I4_22"], p["I4_33"])),
    ]
    ke = sum(_rigid_body_ke(*b) for b in bodies)
    # strip cross-section inertia, carried rigidly by link 4 (translation is in the line mass)
    om4 = _omega_body(R3)
    ke += sp.Rational(1, 2) * sum(i * w ** 2 for i, w in zip((p["Is11"], p["Is22"], p["Is33"]), om4, strict=False))

    # strip line mass + tip mass: integrand |P_dot|^2 over dmu, mapped onto the moments
    P = A - ALEN * u3 + WL * et
    v = P.applyfunc(ddt)
    integrand = trig_reduce((v.T * v)[0])
    rho, h4, mp = p["rho"], p["h4"], p["mp"]
    moments = {
        (0, 0, 0): rho * h4 + mp, (1, 0, 0): rho * h4 ** 2 / 2 + mp * h4,
        (2, 0, 0): rho * h4 ** 3 / 3 + mp * h4 ** 2,
        (0, 1, 0): W0, (1, 1, 0): W1, (0, 2, 0): WW,
        (0, 0, 1): V0, (1, 0, 1): V1, (0, 0, 2): TTL, (0, 1, 1): WWD / 2,
    }
    poly = sp.Poly(integrand, ALEN, WL, WLD)
    line = 0
    for mono, coeff in poly.terms():
        if mono not in moments:
            raise AssertionError(f"unexpected strip monomial a^{mono[0]} w^{mono[1]} wdot^{mono[2]}")
        line += coeff * moments[mono]
    ke += sp.Rational(1, 2) * line

    # tip body rotation: link-4 frame turned by psi = -w'(h4) about its u_perp axis
    psi_rate = -SD
    om_tip_2 = om4[1] + psi_rate
    ke += sp.Rational(1, 2) * p["Jp"] * om_tip_2 ** 2

    # modal kinetic energy: int wdot^2 dmu + Jp Sd^2 = |eta_dot|^2
    ke = trig_reduce(ke.subs(TTL, KEMOD - p["Jp"] * SD ** 2))
    if ke.coeff(KEMOD) != sp.Rational(1, 2) or ke.diff(KEMOD, 2) != 0:
        raise AssertionError("modal kinetic energy is not 1/2 |eta_dot|^2")
    ke = sp.expand(ke - KEMOD / 2)
    if ke.has(C1) or ke.has(S1):
        raise AssertionError("kinetic energy depends on q1")
    ke += sp.Rational(1, 2) * (p["Ih1"] * Q1D ** 2 + p["Ih2"] * Q2D ** 2 + p["Ih3"] * Q3D ** 2)

    g = p["g"]
    zs = [b[0][2] for b in bodies]
    pot = g * sum(b[2] * z for b, z in zip(bodies, zs, strict=False))
    # strip + tip: int z dmu, z = l1 S2 - a S3 (w is horizontal)
    pot += g * ((rho * h4 + mp) * p["l1"] * S2 - (rho * h4 ** 2 / 2 + mp * h4) * S3)
    return sp.expand(ke), sp.expand(pot)


def derive(variant: str = "full") -> dict[str, object]:
    """Euler-Lagrange equations of a variant (``full``, ``simplified`` or ``rigid``).

    Returns sympy expressions: ``M`` (3x3 rigid block), ``alpha`` (3x3: rigid equation j x
    aggregate acceleration (A0, A1, As)), ``h`` (3: rigid-coordinate forces at zero
    acceleration), ``beta`` (beta0, beta1, betas), ``betaW``, ``V`` (gravitational potential),
    ``T`` (kinetic energy without the modal term).
    """
    ke, pot = lagrangian()
    if not isinstance(variant, str) or variant not in _VARIANT_ZEROS:
        raise ValueError(f"unknown variant {variant!r}")
    zeros = _VARIANT_ZEROS[variant]
    if zeros:
        ke = ke.subs(dict.fromkeys(zeros, 0))
    lag = ke - pot
    acc = {**{a: 0 for a in _QDD}, A0: 0, A1: 0, AS: 0, WWDD: 0}
    M, alpha, h = _rigid_equations(lag, acc)
    beta = _mode_equations(lag, acc, alpha)
    beta_w = trig_reduce(-2 * lag.diff(WW))
    for j in range(3):
        for k in range(3):
            if sp.expand(M[j, k] - M[k, j]) != 0:
                raise AssertionError("rigid block is not symmetric")
    return {"M": M, "alpha": alpha, "h": h, "beta": beta, "betaW": beta_w, "V": pot, "T": ke}


#: the aggregates each variant leaves out of the kinetic energy (set to zero): ``simplified`` drops the
#: strip's deflection from the rigid inertia (W0, W1, WW), ``rigid`` also the coupling of the modes (V0, V1, SD)
_VARIANT_ZEROS: dict[str, tuple[sp.Symbol, ...]] = {
    "full": (),
    "simplified": (W0, W1, WW),
    "rigid": (W0, W1, WW, V0, V1, SD),
}


def _rigid_equations(lag: sp.Expr, acc: dict) -> tuple[sp.Matrix, sp.Matrix, list]:
    """The three rigid Euler-Lagrange equations of ``lag``: mass block ``M`` (3x3), ``alpha`` (3x3, equation j
    x aggregate acceleration A0, A1, As) and ``h`` (3: the forces at zero acceleration, ``acc`` all zero)."""
    M = sp.zeros(3, 3)
    alpha = sp.zeros(3, 3)
    h = []
    for j in range(3):
        ej = trig_reduce(ddt(lag.diff(_QD[j])) - d_dq(lag, j + 1))
        if ej.diff(WWDD) != 0:
            raise AssertionError("second derivative of int w^2 in a rigid equation")
        for k in range(3):
            M[j, k] = sp.factor_terms(ej.diff(_QDD[k]))
        for k, ak in enumerate((A0, A1, AS)):
            alpha[j, k] = ej.diff(ak)
        h.append(ej.subs(acc))
    return M, alpha, h


def _mode_equations(lag: sp.Expr, acc: dict, alpha: sp.Matrix) -> list:
    """The mode equations through the aggregates: ``beta`` (beta0, beta1, betas) at zero acceleration, checked
    for identity mode-mode mass terms and for coupling terms symmetric with the rigid equations' ``alpha``."""
    if lag.diff(S) != 0 or lag.diff(WWD) != 0:
        raise AssertionError("the Lagrangian depends on S or WWd")
    beta = []
    for k, (pos, vel) in enumerate(((W0, V0), (W1, V1), (S, SD))):
        pv = lag.diff(vel)
        if any(pv.has(x) for x in (V0, V1, SD, WW, W0, W1)):
            raise AssertionError("mode-mode mass terms beyond the identity")
        dpv = trig_reduce(ddt(pv))
        for j in range(3):
            if sp.expand(dpv.diff(_QDD[j]) - alpha[j, k]) != 0:
                raise AssertionError("mass matrix is not symmetric")
        beta.append(trig_reduce(dpv.subs(acc) - lag.diff(pos)))
    return beta


# --------------------------------------------------------------------------- code generation

class _Printer(PythonCodePrinter):
    """Plain-Python printer: bare ``cos``/``sin``, small integer powers as products."""

    def _print_Pow(self, expr, rational=False):  # noqa: N802 (sympy API)
        b, e = expr.as_base_exp()
        if e.is_Integer and 2 <= int(e) <= 4 and (b.is_Symbol):
            return "*".join([self._print(b)] * int(e))
        if e == -1:
            return f"1.0/({self._print(b)})"
        return super()._print_Pow(expr, rational=rational)

    def _print_Rational(self, expr):  # noqa: N802
        return repr(float(expr))

    def _print_Float(self, expr):  # noqa: N802
        return repr(float(expr))


_PR = _Printer({"fully_qualified_modules": False, "standard": "python3"})

_STATE = (C2, S2, C3, S3, Q1D, Q2D, Q3D, Q1DD, Q2DD, Q3DD,
          W0, W1, WW, S, V0, V1, WWD, SD, sp.Symbol("F0"), sp.Symbol("F1"), sp.Symbol("Fs"))


class _Block:
    """Code for a list of outputs: parameter-only coefficients hoisted into the factory."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.consts: dict[sp.Expr, sp.Symbol] = {}
        self.const_lines: list[str] = []

    def _const(self, coeff: sp.Expr) -> sp.Expr:
        coeff = sp.factor_terms(coeff)
        if coeff.is_Number:
            return coeff
        neg = sp.factor_terms(-coeff)
        if neg in self.consts:
            return -self.consts[neg]
        if coeff not in self.consts:
            sym = sp.Symbol(f"{self.prefix}{len(self.consts)}")
            self.consts[coeff] = sym
            self.const_lines.append(f"{sym} = {_PR.doprint(coeff)}")
        return self.consts[coeff]

    def hoist(self, expr: sp.Expr) -> sp.Expr:
        """Rewrite as a polynomial in the state symbols with hoisted constant coefficients."""
        expr = sp.expand(expr)
        if expr == 0:
            return sp.Integer(0)
        gens = [s for s in _STATE if expr.has(s)]
        if not gens:
            return self._const(expr)
        poly = sp.Poly(expr, *gens)
        out = 0
        for mono, coeff in poly.terms():
            out += self._const(coeff) * sp.Mul(*[g ** e for g, e in zip(gens, mono, strict=False)])
        return out

    def body(self, exprs: list[sp.Expr], names: list[str], indent: str) -> list[str]:
        hoisted = [self.hoist(e) for e in exprs]
        repl, reduced = sp.cse(hoisted, symbols=sp.numbered_symbols(f"{self.prefix}x"))
        lines = [f"{indent}{s} = {_PR.doprint(e)}" for s, e in repl]
        lines += [f"{indent}{n} = {_PR.doprint(e)}" for n, e in zip(names, reduced, strict=False)]
        return lines


def _factory_header(name: str, doc: str, extra_args: str = "") -> list[str]:
    return [
        f"def {name}(p{extra_args}):",
        f'    """{doc}"""',
        f"    ({', '.join(PARAMS)},) = p",
    ]


def _gen_rigid(d: dict) -> str:
    blk = _Block("kr")
    mass = [d["M"][0, 0], d["M"][0, 1], d["M"][0, 2], d["M"][1, 1], d["M"][1, 2], d["M"][2, 2]]
    pot = d["V"]
    grav = [d_dq(pot, j) for j in (1, 2, 3)]
    cor = [sp.expand(hj - gj) for hj, gj in zip(d["h"], grav, strict=False)]
    trig = "C2 = cos(q2); S2 = sin(q2); C3 = cos(q3); S3 = sin(q3)"

    def fn(name: str, args: str, exprs: list, names: list, ret: str) -> list[str]:
        lines = [f"    def {name}({args}):", "        " + trig]
        lines += blk.body(exprs, names, "        ")
        lines.append(f"        return {ret}")
        return lines

    f_mass = fn("mass", "q2, q3", mass, ["m11", "m12", "m13", "m22", "m23", "m33"],
                "((m11, m12, m13), (m12, m22, m23), (m13, m23, m33))")
    f_cor = fn("coriolis", "q2, q3, q1d, q2d, q3d", cor, ["c1", "c2_", "c3_"], "(c1, c2_, c3_)")
    f_grav = fn("gravity", "q2, q3", grav, ["g1", "g2", "g3"], "(g1, g2, g3)")
    f_pot = fn("potential", "q2, q3", [pot], ["v"], "v")
    head = _factory_header("make_rigid", "Rigid linkage: mass(q2, q3) (3x3 nested tuples, kg m^2), "
                           "coriolis(q2, q3, q1d, q2d, q3d) = C(q, qd) qd (N m), gravity(q2, q3) (N m), "
                           "potential(q2, q3) (J).")
    lines = head + ["    " + ln for ln in blk.const_lines] + f_mass + f_cor + f_grav + f_pot
    lines.append("    return mass, coriolis, gravity, potential")
    return "\n".join(lines)


def _gen_terms(d: dict, variant: str) -> str:
    blk = _Block("kt")
    M, al = d["M"], d["alpha"]
    exprs = [M[0, 0], M[0, 1], M[0, 2], M[1, 1], M[1, 2], M[2, 2]]
    names = ["m11", "m12", "m13", "m22", "m23", "m33"]
    for j in range(3):
        for k in range(3):
            exprs.append(al[j, k])
            names.append(f"a{j}{k}")
    exprs += list(d["h"]) + list(d["beta"]) + [d["betaW"]]
    names += ["h1", "h2", "h3", "b0", "b1", "bs", "bw"]
    body = blk.body(exprs, names, "        ")
    head = _factory_header(
        f"make_terms_{variant}",
        f"Mass-matrix and force terms of the {variant} model (see the module docstring).")
    lines = head + ["    " + ln for ln in blk.const_lines]
    lines.append("    def terms(q2, q3, q1d, q2d, q3d, W0, W1, WW, V0, V1, WWd, Sd):")
    lines.append("        C2 = cos(q2); S2 = sin(q2); C3 = cos(q3); S3 = sin(q3)")
    lines += body
    lines.append("        return (m11, m12, m13, m22, m23, m33, ((a00, a01, a02), (a10, a11, a12), "
                 "(a20, a21, a22)), (h1, h2, h3), (b0, b1, bs), bw)")
    lines.append("    return terms")
    return "\n".join(lines)


def _gen_kernel(d: dict, variant: str) -> str:
    """Code blocks of the reduced (Schur-complement) accelerations, as data for ``kernels.py``."""
    blk = _Block("kf")
    M, al = d["M"], d["alpha"]
    Pm = sp.Matrix([[_G["P00"], _G["P01"], _G["P0s"]],
                    [_G["P01"], _G["P11"], _G["P1s"]],
                    [_G["P0s"], _G["P1s"], _G["Pss"]]])
    F = sp.Matrix(sp.symbols("F0 F1 Fs"))
    beta = sp.Matrix(d["beta"])
    bw = d["betaW"]
    y = sp.Matrix([W0, W1, S])
    # (M_rr - B^T B) qdd = tau - h_r + B^T h_e with B = V^T alpha^T, V V^T = P
    Ared = (M - al * Pm * al.T).applyfunc(trig_reduce)
    rhs_red = (-sp.Matrix(d["h"]) + al * (Pm * beta + bw * (y - _P["Jp"] * Pm[:, 2] * S) + F))
    rhs_red = rhs_red.applyfunc(trig_reduce)
    exprs = [Ared[0, 0], Ared[0, 1], Ared[0, 2], Ared[1, 1], Ared[1, 2], Ared[2, 2],
             rhs_red[0], rhs_red[1], rhs_red[2], bw]
    names = ["m11", "m12", "m13", "m22", "m23", "m33", "r1", "r2", "r3", "bw"]
    body = blk.body(exprs, names, "")
    # kappa_k = beta_k + sum_j alpha_jk qdd_j: eta_dd = -(V^T kappa + betaW G eta + f)
    kappa = (beta + al.T * sp.Matrix(_QDD)).applyfunc(sp.expand)
    kblk = _Block("kk")
    kbody = kblk.body(list(kappa), ["u0", "u1", "us"], "")
    data = {"constants": tuple(blk.const_lines + kblk.const_lines), "body": tuple(body),
            "kappa": tuple(kbody)}
    lines = [f"KERNEL_{variant.upper()} = {{"]
    for key, val in data.items():
        lines.append(f"    {key!r}: (")
        lines += [f"        {ln!r}," for ln in val]
        lines.append("    ),")
    lines.append("}")
    return "\n".join(lines)


def generate_source() -> str:
    """The text of ``_generated_fivebar.py``."""
    full = derive("full")
    simp = derive("simplified")
    rigid = derive("rigid")
    parts = [
        '"""Generated by ``python -m fivebar_hil.model.derive`` -- do not edit.\n\n'
        "Plain-Python dynamics of the 5-bar linkage with a flexible link 4 (full and simplified\n"
        "models) and of the rigid linkage; see :mod:`fivebar_hil.model.derive` for the meaning of\n"
        'every argument and result.\n"""',
        "from math import cos, sin, tanh  # noqa: F401",
        "",
        f"PARAMS = {PARAMS!r}",
        f"GRAM = {_GRAM!r}",
        f"KERNEL_INPUTS = {tuple(str(v) for v in _STATE if v not in _QDD)!r}",
        "",
        _gen_rigid(rigid),
        "",
        _gen_terms(full, "full"),
        "",
        _gen_terms(simp, "simplified"),
        "",
        _gen_kernel(full, "full"),
        "",
        _gen_kernel(simp, "simplified"),
        "",
    ]
    return "\n\n".join(p for p in parts[:3]) + "\n" + "\n".join(parts[3:6]) + "\n\n" + "\n\n\n".join(
        p for p in parts[6:] if p) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fivebar_hil.model.derive",
                                 description="Regenerate the 5-bar dynamics module from the symbolic derivation.")
    ap.add_argument("--check", action="store_true", help="only compare with the committed module")
    ap.add_argument("--output", type=Path, default=GENERATED, help="file to write (default: %(default)s)")
    args = ap.parse_args(argv)
    src = generate_source()
    if args.check:
        old = args.output.read_text() if args.output.exists() else ""
        if old != src:
            print(f"{args.output}: out of date; run python -m fivebar_hil.model.derive", file=sys.stderr)
            return 1
        print(f"{args.output}: up to date")
        return 0
    args.output.write_text(src)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
