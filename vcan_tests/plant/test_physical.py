"""The physical response seen over the bus: torque moves the joint, gravity acts, the strip bends."""
from __future__ import annotations

import math

import numpy as np
from canopen_master import GAUGE_EDS, NMT_START, RPDO1, TPDO1, TPDO2, rpdo1, sw_state, tpdo1, tpdo2

from fivebar_hil.config import load_config

FIVEBAR = load_config("fivebar")
SINGLE = load_config("single_link")


def gravity_gradient(cfg, q2: float, q3: float) -> tuple[float, float]:
    """dV/dq2, dV/dq3 (N m) of the linkage's potential energy, from the geometry in the configuration.

    Heights of the centres of gravity (frames as in fivebar.toml): link 1 ``c1 sin q2``; link 2
    ``c2 sin q3``; link 3 (from B = l2 u(q3), parallel to link 1) ``l2 sin q3 + c3 sin q2``; link 4's rigid
    part (from A = l1 u(q2) along -u(q3)) ``l1 sin q2 - c4 sin q3``; the strip (mass rho L, centre at L/2
    along -u(q3) from A) and the payload (at L).
    """
    g = cfg.gravity
    (l1, m1, c1), (l2, m2, c2), (_, m3, c3), (_, m4, c4) = [(k.length, k.mass, k.com) for k in cfg.links]
    L, mb, mp = cfg.beam.length, cfg.beam.mass, cfg.beam.payload_mass
    d2 = g * math.cos(q2) * (m1 * c1 + m3 * c3 + (m4 + mb + mp) * l1)
    d3 = g * math.cos(q3) * (m2 * c2 + m3 * l2 - m4 * c4 - mb * L / 2 - mp * L)
    return d2, d3


def run(m, ids, cycles, cw=0x0F, torque=None):
    """Cycles of RPDO (drives ``torque`` dict) + SYNC; per cycle {node: (sw, pos, torque, vel)} and gauge counts."""
    out, gauge = [], []
    want = [TPDO1 + n for n in ids] + [TPDO2 + n for n in ids] + [TPDO1 + 4]
    for _ in range(cycles):
        for n in ids:
            m.send(RPDO1 + n, rpdo1(cw, (torque or {}).get(n, 0)))
        got = m.sync(want)
        out.append({n: tpdo1(got[TPDO1 + n]) + (tpdo2(got[TPDO2 + n]),) for n in ids})
        gauge.append(int.from_bytes(got[TPDO1 + 4], "little", signed=True))
    return out, np.array(gauge)


def noise_counts(cfg) -> float:
    return cfg.gauge.noise_std / cfg.gauge.strain_per_count


def test_single_link_torque_turns_the_hub_and_bends_the_strip(plant_factory, master_factory):
    plant_factory(config="single_link")
    m = master_factory()
    m.node(1).sdo[0x6060].raw = 10
    m.nmt(NMT_START)
    m.enable([1])
    fb, counts = run(m, [1], 40, torque={1: 300})
    pos = np.array([f[1][1] for f in fb])
    vel = np.array([f[1][3] for f in fb])
    assert all(sw_state(f[1][0]) == "OPERATION ENABLED" for f in fb)
    # the hub speeds up (with the strip's vibration on top, so not at a steady rate) and turns forward
    assert vel[0] == 0 and np.all(vel[1:] > 0) and vel[-1] > vel[20] > vel[5]
    assert np.all(np.diff(pos[1:]) > 0)
    # the strip lags the accelerating hub: the gauge side is compressed (negative strain) at first
    assert np.mean(counts[2:12]) < -10 * noise_counts(SINGLE)


def test_fivebar_gravity_and_joint1_torque(plant_factory, master_factory):
    plant_factory(config="fivebar")
    m = master_factory()
    for n in (1, 2, 3):
        m.node(n).sdo[0x6060].raw = 10
    m.nmt(NMT_START)
    # disabled drives: the holding brakes keep the joints where they are
    held, _ = run(m, [1, 2, 3], 10, cw=0x00)
    for n in (1, 2, 3):
        assert len({f[n][1] for f in held}) == 1 and all(f[n][3] == 0 for f in held)
    # enabled with zero torque: the brakes are released and gravity acts on joints 2 and 3
    m.enable([1, 2, 3])
    fb, counts = run(m, [1, 2, 3], 30, torque={1: 0, 2: 0, 3: 0})
    q0 = [j.initial_position for j in FIVEBAR.joints]
    d2, d3 = gravity_gradient(FIVEBAR, q0[1], q0[2])
    p = {n: np.array([f[n][1] for f in fb]) for n in (1, 2, 3)}
    v = {n: np.array([f[n][3] for f in fb]) for n in (1, 2, 3)}
    assert np.sign(p[2][-1] - p[2][0]) == -np.sign(d2) != 0
    assert np.sign(p[3][-1] - p[3][0]) == -np.sign(d3) != 0
    assert np.sign(v[2][-1]) == -np.sign(d2) and np.sign(v[3][-1]) == -np.sign(d3)
    assert np.all(p[1] == p[1][0]) and np.all(v[1] == 0)      # q1 turns about the vertical: no gravity torque
    assert np.all(np.abs(counts) < 6 * noise_counts(FIVEBAR) + 1)   # in-plane motion does not bend the strip
    # joint 1 enabled with +30 %: it turns forward and the strip bends
    m.enable([1])
    fb, counts = run(m, [1], 30, torque={1: 300})
    p1 = np.array([f[1][1] for f in fb])
    v1 = np.array([f[1][3] for f in fb])
    assert np.all(v1[1:] > 0) and v1[-1] > v1[10] > v1[1] and np.all(np.diff(p1[1:]) > 0)
    assert np.max(np.abs(counts)) > 50 * noise_counts(FIVEBAR)
    assert m.node(4, GAUGE_EDS).sdo[0x6401][1].raw == counts[-1]
