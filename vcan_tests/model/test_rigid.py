"""Rigid 5-bar linkage: the derived mass matrix against paper eq. 1 (decoded), decoupling,
Coriolis terms against Christoffel symbols of M, gravity against the potential, energy."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from fivebar_hil.config import ConfigError, load_config
from fivebar_hil.model.rigid import RigidFiveBar, link4_composite

angles = st.floats(-math.pi, math.pi, allow_nan=False)
rates = st.floats(-3.0, 3.0, allow_nan=False)


def composite_link4(cfg):
    """Link 4 = rigid part + strip (line mass + section) + tip payload: (m, lc4, I11, I22, I33)."""
    lk, b = cfg.links[3], cfg.beam
    ms = b.rho * b.length
    parts = [(lk.mass, lk.com, lk.inertia[0], lk.inertia[1], lk.inertia[2]),
             (ms, b.length / 2, ms * (b.length ** 2 + b.width ** 2) / 12, ms * (b.length ** 2 + b.thickness ** 2) / 12,
              ms * (b.width ** 2 + b.thickness ** 2) / 12),
             (b.payload_mass, b.length, 0.0, b.payload_inertia, 0.0)]
    m = sum(p[0] for p in parts)
    c = sum(p[0] * p[1] for p in parts) / m
    i11 = sum(p[2] + p[0] * (p[1] - c) ** 2 for p in parts)
    i22 = sum(p[3] + p[0] * (p[1] - c) ** 2 for p in parts)
    i33 = sum(p[4] for p in parts)
    return m, c, i11, i22, i33


def eq1_mass_matrix(cfg, q2, q3):
    """Paper eq. 1, decoded: lc1 -> lc3 where it multiplies m3, and every link's rotation
    about the vertical weighted I22 cos^2 + I33 sin^2 of its own angle (I22 about the in-plane
    normal, I33 about the link axis); plus the hub inertias on the diagonal."""
    L = cfg.links
    l1, l2 = L[0].length, L[1].length
    m1, m2, m3 = L[0].mass, L[1].mass, L[2].mass
    lc1, lc2, lc3 = L[0].com, L[1].com, L[2].com
    I1, I2, I3 = L[0].inertia, L[1].inertia, L[2].inertia
    m4, lc4, I4_11, I4_22, I4_33 = composite_link4(cfg)
    c2, s2, c3, s3 = math.cos(q2), math.sin(q2), math.cos(q3), math.sin(q3)
    m11 = ((I1[1] * c2 ** 2 + I1[2] * s2 ** 2 + m1 * lc1 ** 2 * c2 ** 2)
           + (I2[1] * c3 ** 2 + I2[2] * s3 ** 2 + m2 * lc2 ** 2 * c3 ** 2)
           + (I3[1] * c2 ** 2 + I3[2] * s2 ** 2 + m3 * (l2 * c3 + lc3 * c2) ** 2)
           + (I4_22 * c3 ** 2 + I4_33 * s3 ** 2 + m4 * (l1 * c2 - lc4 * c3) ** 2))
    m22 = I1[0] + m1 * lc1 ** 2 + I3[0] + m3 * lc3 ** 2 + m4 * l1 ** 2
    m33 = I2[0] + m2 * lc2 ** 2 + m3 * l2 ** 2 + I4_11 + m4 * lc4 ** 2
    m23 = (m3 * l2 * lc3 - m4 * l1 * lc4) * math.cos(q2 - q3)
    h = [j.hub_inertia for j in cfg.joints]
    return np.array([[m11 + h[0], 0, 0], [0, m22 + h[1], m23], [0, m23, m33 + h[2]]])


def with_link(cfg, k, **changes):
    links = list(cfg.links)
    links[k] = dataclasses.replace(links[k], **changes)
    return dataclasses.replace(cfg, links=tuple(links))


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def coupled_cfg(cfg):
    """The default linkage with link 3's counterweight moved: m3 l2 lc3 != m4 l1 lc4."""
    return with_link(cfg, 2, com=0.15)


def test_default_config_is_decoupled(cfg):
    m4, lc4, *_ = composite_link4(cfg)
    lhs = cfg.links[2].mass * cfg.links[1].length * cfg.links[2].com
    rhs = m4 * cfg.links[0].length * lc4
    assert lhs == pytest.approx(rhs, rel=1e-12)
    comp = link4_composite(cfg)
    assert (comp.mass, comp.com) == pytest.approx((m4, lc4), rel=1e-12)
    assert comp.inertia == pytest.approx(composite_link4(cfg)[2:], rel=1e-12)


@settings(max_examples=60, deadline=None)
@given(q2=angles, q3=angles)
def test_mass_matrix_is_decoded_eq1(cfg, coupled_cfg, q2, q3):
    for c in (cfg, coupled_cfg):
        M = RigidFiveBar(c).mass_matrix(q2, q3)
        ref = eq1_mass_matrix(c, q2, q3)
        np.testing.assert_allclose(M, ref, rtol=1e-12, atol=1e-15)


@settings(max_examples=60, deadline=None)
@given(q2=angles, q3=angles)
def test_mass_matrix_symmetric_positive_definite(coupled_cfg, q2, q3):
    M = RigidFiveBar(coupled_cfg).mass_matrix(q2, q3)
    assert np.array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0


def test_structure_of_eq1(cfg, coupled_cfg):
    rng = np.random.default_rng(4)
    qs = rng.uniform(-math.pi, math.pi, (40, 2))
    for c, decoupled in ((cfg, True), (coupled_cfg, False)):
        model = RigidFiveBar(c)
        Ms = np.array([model.mass_matrix(*q) for q in qs])
        assert np.all(Ms[:, 0, 1] == 0) and np.all(Ms[:, 0, 2] == 0)
        # M22 and M33 are invariant in any case
        assert np.ptp(Ms[:, 1, 1]) < 1e-15 and np.ptp(Ms[:, 2, 2]) < 1e-15
        m4, lc4, *_ = composite_link4(c)
        k = c.links[2].mass * c.links[1].length * c.links[2].com - m4 * c.links[0].length * lc4
        np.testing.assert_allclose(Ms[:, 1, 2], k * np.cos(qs[:, 0] - qs[:, 1]), rtol=1e-12, atol=1e-16)
        if decoupled:
            assert np.max(np.abs(Ms[:, 1, 2])) < 1e-15
        else:
            assert np.ptp(Ms[:, 1, 2]) > 1e-3           # coupled and configuration dependent


def test_decoupling_condition_for_another_payload(cfg):
    """Re-balance link 3 for a heavier payload: the mass matrix becomes diagonal again."""
    heavy = dataclasses.replace(cfg, beam=dataclasses.replace(cfg.beam, payload_mass=0.12))
    assert RigidFiveBar(heavy).mass_matrix(0.5, 2.0)[1, 2] != pytest.approx(0.0, abs=1e-4)
    m4, lc4, *_ = composite_link4(heavy)
    lc3 = m4 * heavy.links[0].length * lc4 / (heavy.links[2].mass * heavy.links[1].length)
    balanced = with_link(heavy, 2, com=lc3)
    model = RigidFiveBar(balanced)
    for q2, q3 in ((0.5, 2.0), (1.2, 1.9), (-2.0, 0.3)):
        M = model.mass_matrix(q2, q3)
        assert np.count_nonzero(np.abs(M - np.diag(np.diag(M))) > 1e-15) == 0


def numeric_dM(model, q2, q3, eps=1e-6):
    """dM/dq_k (k = 1, 2, 3) by central differences (M does not depend on q1)."""
    d = [np.zeros((3, 3))]
    d.append((model.mass_matrix(q2 + eps, q3) - model.mass_matrix(q2 - eps, q3)) / (2 * eps))
    d.append((model.mass_matrix(q2, q3 + eps) - model.mass_matrix(q2, q3 - eps)) / (2 * eps))
    return d


@settings(max_examples=40, deadline=None)
@given(q2=angles, q3=angles, v1=rates, v2=rates, v3=rates)
def test_coriolis_are_christoffel_terms(coupled_cfg, q2, q3, v1, v2, v3):
    model = RigidFiveBar(coupled_cfg)
    qd = np.array([v1, v2, v3])
    dM = numeric_dM(model, q2, q3)
    ref = np.array([sum(0.5 * (dM[j][k, i] + dM[i][k, j] - dM[k][i, j]) * qd[i] * qd[j]
                        for i in range(3) for j in range(3)) for k in range(3)])
    c = model.coriolis(np.array([0.0, q2, q3]), qd)
    np.testing.assert_allclose(c, ref, rtol=1e-6, atol=1e-8 * (1 + qd @ qd))


@settings(max_examples=40, deadline=None)
@given(q2=angles, q3=angles)
def test_gravity_is_gradient_of_potential_eqs_30_31(coupled_cfg, q2, q3):
    c = coupled_cfg
    model = RigidFiveBar(c)
    gvec = model.gravity(q2, q3)
    eps = 1e-6
    num = [0.0] + [(model.potential(np.array([0, q2 + eps * (k == 1), q3 + eps * (k == 2)]))
                    - model.potential(np.array([0, q2 - eps * (k == 1), q3 - eps * (k == 2)]))) / (2 * eps)
                   for k in (1, 2)]
    np.testing.assert_allclose(gvec, num, atol=1e-7)
    L = c.links
    m4, lc4, *_ = composite_link4(c)
    g2 = (L[0].mass * L[0].com + L[2].mass * L[2].com + m4 * L[0].length) * c.gravity * math.cos(q2)
    g3 = (L[1].mass * L[1].com + L[2].mass * L[1].length - m4 * lc4) * c.gravity * math.cos(q3)
    np.testing.assert_allclose(gvec, [0.0, g2, g3], rtol=1e-12, atol=1e-14)


def test_fast_rhs_matches_dense_solve(coupled_cfg):
    rng = np.random.default_rng(7)
    for friction in (False, True):
        model = RigidFiveBar(coupled_cfg, friction=friction)
        for _ in range(20):
            x = np.r_[rng.uniform(-3, 3, 3), rng.normal(0, 1, 3)]
            tau = rng.normal(0, 0.5, 3)
            ref = model.accel(x[:3], x[3:], tau)
            fast = model.rhs_list(x.tolist(), *tau)
            np.testing.assert_allclose(fast[3:], ref, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(fast[:3], x[3:])


def test_energy_conserved(coupled_cfg):
    model = RigidFiveBar(coupled_cfg)
    x0 = np.array([0.0, 0.8, 2.3, 1.2, 0.7, -0.9])
    sol = solve_ivp(lambda t, x: model.rhs_list(x.tolist(), 0.0, 0.0, 0.0), (0.0, 10.0), x0,
                    method="DOP853", rtol=1e-11, atol=1e-12, t_eval=np.linspace(0, 10, 201))
    assert sol.success
    E = np.array([model.energy(x) for x in sol.y.T])
    total = E.sum(axis=1)
    assert np.ptp(E[:, 0]) > 0.1 * E[:, 0].max()          # energy really moves between forms
    assert np.max(np.abs(total - total[0])) < 1e-6 * E[:, 0].max()


def test_friction_dissipates(cfg):
    model = RigidFiveBar(cfg, friction=True)
    x = [0.0, 0.8, 2.3, 1.0, 0.5, -0.5]
    e0 = sum(model.energy(np.array(x)))
    x1 = model.step_list(x, 0.0, 0.0, 0.0, 1e-3, 500)
    assert sum(model.energy(np.array(x1))) < e0


def test_single_link_config_rejected():
    with pytest.raises(ConfigError, match="fivebar"):
        RigidFiveBar(load_config("single_link"))
