"""Bus-load budget: frame lengths, cycle totals, maximum rates, refusal, CLI.

Every expected number here is worked out by hand from the PDO layout
(SYNC DLC 0; per drive RPDO1 DLC 4, TPDO1 DLC 8, TPDO2 DLC 4; gauge TPDO1
DLC 2; heartbeats DLC 1) and written out, not recomputed with the module's
formula.  The frame-length bound is also checked against an independent
bit-level encoder of CAN frames (CRC-15 and bit stuffing) below.
"""
from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fivebar_hil import cli
from fivebar_hil.analysis.busload import (
    check_rate,
    frame_bits_nominal,
    frame_bits_worst,
    over_budget_message,
    require_fits,
)
from fivebar_hil.config import load_config
from fivebar_hil.errors import UserError

# ----------------------------------------------------------------- independent reference: a CAN bit stream


def crc15(bits: list[int]) -> int:
    """CRC-15/CAN (polynomial 0x4599) of a bit sequence, bit by bit as ISO 11898-1 describes it."""
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def _bits(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def exact_frame_bits(can_id: int, data: bytes) -> tuple[int, int]:
    """(bits without stuffing, bits with the actual stuff bits) of a standard data frame, 3-bit IFS included."""
    head = [0] + _bits(can_id, 11) + [0, 0, 0] + _bits(len(data), 4)  # SOF, ID, RTR, IDE, r0, DLC
    for byte in data:
        head += _bits(byte, 8)
    stuffable = head + _bits(crc15(head), 15)
    stuffed, run, last = 0, 0, None
    for b in stuffable:
        if b == last:
            run += 1
        else:
            run, last = 1, b
        if run == 5:  # a stuff bit of the opposite level follows and starts a new run
            stuffed += 1
            run, last = 1, 1 - b
    tail = 1 + 1 + 1 + 7 + 3  # CRC delimiter, ACK slot, ACK delimiter, EOF, IFS
    return len(stuffable) + tail, len(stuffable) + stuffed + tail


def test_crc15_check_value():
    """CRC-15/CAN of ASCII '123456789' is 0x059E (the catalogued check value)."""
    bits = [b for ch in b"123456789" for b in _bits(ch, 8)]
    assert crc15(bits) == 0x059E


def test_frame_lengths_by_hand():
    # worst case 55 + 10*DLC, nominal 47 + 8*DLC, both with the 3-bit interframe space
    assert [frame_bits_worst(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    assert [frame_bits_nominal(n) for n in range(9)] == [47, 55, 63, 71, 79, 87, 95, 103, 111]
    with pytest.raises(ValueError):
        frame_bits_worst(9)


@settings(max_examples=300, deadline=None)
@given(can_id=st.integers(0, 0x7FF), data=st.binary(min_size=0, max_size=8))
def test_bound_holds_for_encoded_frames(can_id: int, data: bytes):
    nominal, exact = exact_frame_bits(can_id, data)
    assert nominal == frame_bits_nominal(len(data))
    assert nominal <= exact <= frame_bits_worst(len(data))


def test_bound_is_above_the_five_bit_stuffing_estimate():
    """One stuff bit per 5 stuffable bits, 47 + 8n + floor((34 + 8n)/5), is not an upper bound.

    That estimate (can-utils' CFL_WORSTCASE, (269 + 48n) / 5) gives 130 bits for
    DLC 8; this frame needs more, and still no more than 55 + 10*8 = 135.
    """
    _, exact = exact_frame_bits(0x02F, bytes([0x3C] * 8))
    assert exact > (269 + 48 * 8) // 5 == 130
    assert exact <= 135


# ----------------------------------------------------------------- the default 5-bar layout


def test_default_frames_at_500_hz():
    r = check_rate(load_config("fivebar_classic"), rate_hz=500, bitrate=1_000_000, shared_rpdo=False)
    got = [(f.cob_id, f.dlc, f.bits_worst, f.bits_nominal, f.group) for f in r.frames]
    assert got == [
        (0x080, 0, 55, 47, "sync"),
        (0x181, 8, 135, 111, "tpdo"), (0x182, 8, 135, 111, "tpdo"), (0x183, 8, 135, 111, "tpdo"),
        (0x184, 2, 75, 63, "tpdo"),
        (0x281, 4, 95, 79, "tpdo"), (0x282, 4, 95, 79, "tpdo"), (0x283, 4, 95, 79, "tpdo"),
        (0x201, 4, 95, 79, "rpdo"), (0x202, 4, 95, 79, "rpdo"), (0x203, 4, 95, 79, "rpdo"),
    ]
    # 55 + 3*135 + 75 + 3*95 + 3*95 = 1105; nominal 47 + 3*111 + 63 + 3*79 + 3*79 = 917
    assert r.bits_per_cycle_worst == 1105
    assert r.bits_per_cycle_nominal == 917
    assert r.events == ()
    # heartbeats of 3 drives, the gauge and the master: 5 * 65 bits every 0.1 s = 3250 bit/s
    assert sorted((f.cob_id, f.bits_worst) for f in r.heartbeats) == [
        (0x701, 65), (0x702, 65), (0x703, 65), (0x704, 65), (0x77F, 65)]
    assert r.background_bits_per_s_worst == pytest.approx(3250.0)
    # (1105 * 500 + 3250) / 1e6
    assert r.load_cyclic_worst == pytest.approx(0.5525)
    assert r.load_worst == pytest.approx(0.55575)
    assert r.load_nominal == pytest.approx((917 * 500 + 5 * 55 * 10) / 1e6)
    # (1e6 - 3250) / 1105 and (0.7e6 - 3250) / 1105
    assert r.max_rate_hz == pytest.approx(996750 / 1105)
    assert r.max_rate_hz_at_budget == pytest.approx(696750 / 1105)
    assert 902 < r.max_rate_hz < 903 and 630 < r.max_rate_hz_at_budget < 631
    assert r.fits
    # in-cycle order at 1 bit/us: SYNC + TPDOs 55 + 405 + 75 + 285 = 820 us, RPDOs 285 us, left 2000 - 1105 us
    o = r.order
    assert o.period_s == pytest.approx(2000e-6)
    assert o.sync_tpdo_s == pytest.approx(820e-6)
    assert o.rpdo_s == pytest.approx(285e-6)
    assert o.compute_s == pytest.approx(895e-6)
    assert o.heartbeat_burst_s == pytest.approx(325e-6)
    assert o.compute_with_heartbeats_s == pytest.approx(570e-6)


def test_defaults_come_from_the_config():
    cfg = load_config("fivebar_classic")
    assert check_rate(cfg) == check_rate(cfg, rate_hz=500.0, bitrate=1_000_000, shared_rpdo=False, budget=0.7)


def test_shared_rpdo_layout():
    r = check_rate(load_config("fivebar_classic"), rate_hz=1000, shared_rpdo=True)
    rpdos = [(f.cob_id, f.dlc, f.bits_worst) for f in r.frames if f.group == "rpdo"]
    assert rpdos == [(0x210, 6, 115)]  # one frame, three 2-byte torque slots
    # the controlword travels in each drive's event-driven RPDO2 (DLC 2), not counted per cycle
    assert [(f.cob_id, f.dlc, f.bits_worst) for f in r.events] == [(0x301, 2, 75), (0x302, 2, 75), (0x303, 2, 75)]
    assert r.event_bits == 225
    # 1105 - 3*95 + 115 = 935
    assert r.bits_per_cycle_worst == 935
    assert r.load_worst == pytest.approx((935 * 1000 + 3250) / 1e6)  # 0.93825
    assert r.max_rate_hz == pytest.approx(996750 / 935)             # 1066.0 Hz
    assert r.max_rate_hz_at_budget == pytest.approx(696750 / 935)   # 745.2 Hz
    assert r.order.compute_s == pytest.approx(65e-6)


def test_shared_rpdo_makes_1_khz_fit_the_wire_default_does_not():
    cfg = load_config("fivebar_classic")
    default = check_rate(cfg, rate_hz=1000, budget=1.0, shared_rpdo=False)
    shared = check_rate(cfg, rate_hz=1000, budget=1.0, shared_rpdo=True)
    assert default.load_worst == pytest.approx(1.10825) and not default.fits
    assert shared.load_worst == pytest.approx(0.93825) and shared.fits
    # ... but neither fits the 70 % budget at 1 kHz at 1 Mbit/s
    assert not check_rate(cfg, rate_hz=1000, shared_rpdo=True).fits


def test_at_700_hz_shared_fits_the_budget_default_does_not():
    cfg = load_config("fivebar_classic")
    default = check_rate(cfg, rate_hz=700, shared_rpdo=False)
    shared = check_rate(cfg, rate_hz=700, shared_rpdo=True)
    assert default.load_worst == pytest.approx((1105 * 700 + 3250) / 1e6)  # 0.77675
    assert shared.load_worst == pytest.approx((935 * 700 + 3250) / 1e6)    # 0.65775
    assert not default.fits and shared.fits


def test_max_rate_is_the_edge_of_the_budget():
    cfg = load_config("fivebar_classic")
    r = check_rate(cfg)
    edge = r.max_rate_hz_at_budget
    assert check_rate(cfg, rate_hz=edge * 0.999).fits
    assert not check_rate(cfg, rate_hz=edge * 1.001).fits
    # the cycle's 1105 bits alone fill the period at 1e6 / 1105 = 905.0 Hz
    assert check_rate(cfg, rate_hz=1e6 / 1105 * 0.999).order.compute_s > 0
    assert check_rate(cfg, rate_hz=1e6 / 1105 * 1.001).order.compute_s < 0


def test_bitrate_scales_time_and_load():
    r = check_rate(load_config("fivebar_classic"), bitrate=500_000)
    assert r.load_worst == pytest.approx((1105 * 500 + 3250) / 5e5)  # 1.1115
    assert r.order.sync_tpdo_s == pytest.approx(1640e-6)
    assert r.max_rate_hz_at_budget == pytest.approx((350000 - 3250) / 1105)  # 313.8 Hz


def test_single_link():
    r = check_rate(load_config("single_link"))
    assert [(f.cob_id, f.dlc, f.bits_worst) for f in r.frames] == [
        (0x080, 0, 55), (0x181, 8, 135), (0x184, 2, 75), (0x281, 4, 95), (0x201, 4, 95)]
    assert r.bits_per_cycle_worst == 455
    assert r.background_bits_per_s_worst == pytest.approx(1950.0)  # drive, gauge, master
    assert r.load_worst == pytest.approx((455 * 500 + 1950) / 1e6)  # 0.22945
    assert r.max_rate_hz == pytest.approx(998050 / 455)            # 2193.5 Hz
    assert r.fits
    shared = check_rate(load_config("single_link"), shared_rpdo=True)
    assert [(f.cob_id, f.dlc) for f in shared.frames if f.group == "rpdo"] == [(0x210, 2)]
    assert shared.bits_per_cycle_worst == 435


def test_heartbeat_period_changes_the_background(tmp_path):
    p = tmp_path / "hb.toml"
    p.write_text('base = "fivebar_classic"\n[bus]\nheartbeat_ms = 10\n')
    r = check_rate(load_config(p))
    assert r.background_bits_per_s_worst == pytest.approx(5 * 65 * 100)  # 32500 bit/s
    assert r.load_worst == pytest.approx((1105 * 500 + 32500) / 1e6)
    # a 2 ms period holds one heartbeat of each producer
    assert r.order.heartbeat_burst_s == pytest.approx(325e-6)


# ----------------------------------------------------------------- refusal


def test_require_fits_refuses_with_one_line():
    r = check_rate(load_config("fivebar_classic"), rate_hz=700)
    with pytest.raises(UserError) as e:
        require_fits(r, force=False)
    assert str(e.value) == ("700 Hz needs 78 % of 1 Mbit/s (worst case), over the 70 % budget; max 630 Hz; "
                            "use --shared-rpdo, a lower rate, or --force")
    assert "\n" not in str(e.value)
    assert require_fits(r, force=True) == str(e.value)
    assert require_fits(check_rate(load_config("fivebar_classic")), force=False) is None


def test_refusal_message_suggests_only_what_helps():
    cfg = load_config("fivebar_classic")
    msg = over_budget_message(check_rate(cfg, bitrate=500_000))
    assert msg == ("500 Hz needs 111 % of 500 kbit/s (worst case), over the 70 % budget; max 313 Hz; "
                   "use --shared-rpdo, a higher bitrate, a lower rate, or --force")
    msg = over_budget_message(check_rate(cfg, rate_hz=1000, shared_rpdo=True))
    assert msg == ("1000 Hz needs 94 % of 1 Mbit/s (worst case), over the 70 % budget; max 745 Hz; "
                   "use a lower rate, or --force")


@pytest.mark.parametrize("kwargs, word", [
    ({"rate_hz": -500}, "rate"), ({"rate_hz": 0}, "rate"), ({"rate_hz": float("nan")}, "rate"),
    ({"bitrate": 0}, "bitrate"), ({"bitrate": 2_000_000}, "bitrate"), ({"bitrate": 1.5e5 + 0.5}, "bitrate"),
    ({"budget": 0}, "budget"), ({"budget": 1.2}, "budget"), ({"budget": -0.1}, "budget"),
])
def test_bad_input(kwargs, word):
    with pytest.raises(UserError, match=word):
        check_rate(load_config("fivebar_classic"), **kwargs)


# ----------------------------------------------------------------- the command


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    rc = cli.main(["busload", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_json(capsys):
    rc, out, _ = run_cli(capsys, "--json", "--config", "fivebar_classic")
    d = json.loads(out)
    assert rc == 0
    for key in ("bitrate", "rate_hz", "budget", "frames", "bits_per_cycle_worst", "load_worst", "max_rate_hz",
                "max_rate_hz_at_budget"):
        assert key in d
    assert (d["bitrate"], d["rate_hz"], d["budget"]) == (1_000_000, 500.0, 0.7)
    assert d["bits_per_cycle_worst"] == 1105
    assert d["load_worst"] == pytest.approx(0.55575)
    assert d["fits"] is True
    for f in d["frames"]:
        assert {"name", "cob_id", "dlc", "bits_worst", "bits_nominal"} <= set(f)
    assert sum(f["bits_worst"] for f in d["frames"]) == 1105
    assert {f["cob_id"] for f in d["background"]} == {0x701, 0x702, 0x703, 0x704, 0x77F}


def test_cli_exit_status_and_table(capsys):
    rc, out, _ = run_cli(capsys, "--rate", "500", "--config", "fivebar_classic")
    assert rc == 0
    assert "verdict: fits" in out and "averaged" in out
    assert any(line.startswith("SYNC") and "0x080" in line and " 55 " in line for line in out.splitlines())
    rc, out, _ = run_cli(capsys, "--rate", "1000", "--shared-rpdo", "--config", "fivebar_classic")
    assert rc == 1
    assert "verdict: over budget" in out
    assert "on controlword changes only" in out
    rc, out, _ = run_cli(capsys, "--rate", "1000", "--shared-rpdo", "--budget", "1", "--config", "fivebar_classic")
    assert rc == 0
    rc, out, _ = run_cli(capsys, "--config", "single_link", "--json", "--rate", "1500")
    assert rc == 0 and json.loads(out)["bits_per_cycle_worst"] == 455  # (455 * 1500 + 1950) / 1e6 = 68.4 %


@pytest.mark.parametrize("argv", [
    ["--rate", "-5"], ["--rate", "0"], ["--rate", "nan"], ["--budget", "0"], ["--budget", "1.5"],
    ["--bitrate", "0"], ["--bitrate", "fast"], ["--config", "/nonexistent/robot.toml"],
])
def test_cli_bad_input_exit_2(capsys, argv):
    try:
        rc = cli.main(["busload", *argv])
    except SystemExit as e:  # argparse's own type errors
        rc = e.code
    _, err = capsys.readouterr()
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln]
    assert len(lines) == 1 and "error" in lines[0], err



# ----------------------------------------------------------------- the compact layout (the default)
def test_default_compact_layout_carries_1_khz_within_the_budget():
    """SYNC 55 + 3 x TPDO2 (position + velocity, DLC 8) 135 + gauge 75 + shared RPDO (DLC 6) 115 = 650 bits a
    cycle; the statusword TPDOs (DLC 2, 75 bits) at most every 5 ms each and 5 heartbeats every 100 ms:
    3 x 75 / 0.005 + 5 x 65 / 0.1 = 48250 bit/s in the background."""
    r = check_rate(load_config(), rate_hz=1000)
    assert (r.tpdo_layout, r.shared_rpdo) == ("compact", True)
    assert [(f.cob_id, f.dlc, f.group) for f in r.frames] == [
        (0x080, 0, "sync"), (0x184, 2, "tpdo"), (0x281, 8, "tpdo"), (0x282, 8, "tpdo"), (0x283, 8, "tpdo"),
        (0x210, 6, "rpdo")]
    assert r.bits_per_cycle_worst == 55 + 3 * 135 + 75 + 115 == 650
    assert [(f.cob_id, f.dlc, f.frame.period_s) for f in r.status] == [(0x181, 2, 0.005), (0x182, 2, 0.005),
                                                                     (0x183, 2, 0.005)]
    assert r.background_bits_per_s_worst == pytest.approx(3 * 75 / 0.005 + 5 * 65 / 0.1)
    assert r.load_worst == pytest.approx((650 * 1000 + 48250) / 1e6) and r.load_worst <= 0.7
    assert r.fits and r.max_rate_hz_at_budget == pytest.approx((0.7e6 - 48250) / 650)
    assert r.max_rate_hz_at_budget >= 1000
    # nominal: no stuff bits, the statusword at its event timer (100 ms)
    assert r.load_nominal == pytest.approx((538 * 1000 + 3 * 63 / 0.1 + 5 * 55 / 0.1) / 1e6)


def test_statusword_inhibit_time_bounds_its_load(tmp_path):
    p = tmp_path / "inhibit.toml"
    p.write_text('base = "fivebar"\n[bus]\nstatusword_inhibit_us = 10000\n')
    r = check_rate(load_config(p), rate_hz=1000)
    assert r.background_bits_per_s_worst == pytest.approx(3 * 75 / 0.010 + 5 * 65 / 0.1)
    # no inhibit time: a statusword can follow every SYNC
    p.write_text('base = "fivebar"\n[bus]\nstatusword_inhibit_us = 0\nstatusword_event_ms = 50\n')
    r = check_rate(load_config(p), rate_hz=1000)
    assert r.background_bits_per_s_worst == pytest.approx(3 * 75 * 1000 + 5 * 65 / 0.1)
    assert not r.fits


def test_cli_busload_1_khz_default(capsys):
    rc, out, _ = run_cli(capsys, "--rate", "1000", "--json")
    d = json.loads(out)
    assert rc == 0 and d["fits"] and d["load_worst"] <= 0.7 and d["max_rate_hz_at_budget"] >= 1000
    assert d["tpdo_layout"] == "compact"
    assert {f["cob_id"] for f in d["background"]} >= {0x181, 0x182, 0x183}
