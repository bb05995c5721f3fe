"""Speed of the cyclic path's computing part: decode a full cycle's TPDOs to SI + encode the RPDOs.

Run with ``python -m pytest vcan_tests/drivers/test_cyclic_io_benchmark.py -m benchmark -s``; figures are
printed (best of several repeats), not asserted (``--benchmark-smoke``: one short repeat, the figures' shape only).
"""
from __future__ import annotations

import struct
import timeit
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.cyclic_io import CyclicIO
from drivers.objects import drive_rpdos, drive_tpdos, gauge_tpdos
from drivers.units import GaugeScaling, JointScaling
from vcan_tests import smoke

SCALING = JointScaling(gear_ratio=10.0, encoder_increments=16384, rated_torque=0.5, max_torque_permille=2000)


@pytest.mark.benchmark
@pytest.mark.parametrize("n_joints,shared", [(3, False), (3, True), (1, False)])
def test_decode_encode_per_cycle(rig, n_joints, shared, benchmark_smoke):
    drives = [SimpleNamespace(node_id=j + 1, scaling=SCALING, tpdos=drive_tpdos(j + 1),
                              rpdos=drive_rpdos(j + 1, shared=shared, slot=j, n_drives=n_joints))
              for j in range(n_joints)]
    gauge = SimpleNamespace(node_id=4, scaling=GaugeScaling(1e-8), tpdos=gauge_tpdos(4))
    io = CyclicIO(rig.network, drives, gauge)
    rig.on_close(io.close)
    frames = []
    for j in range(n_joints):
        frames += [bytearray(struct.pack("<Hih", 0x0237, 1000 * j, 10)), bytearray(struct.pack("<i", -55))]
    frames.append(bytearray(struct.pack("<h", 123)))
    got, rx = [True] * len(frames), [0.0] * len(frames)
    torque, cws = np.linspace(-1.0, 1.0, n_joints), [0x0F] * n_joints
    fb = io.decode(got, frames, rx)
    assert fb.complete and len(io.encode(torque, cws)) == len(io.tx_cob_ids)
    number, repeat = (20, 1) if benchmark_smoke else (2000, 7)

    def best(fn) -> float:
        return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6

    t_dec = best(lambda: io.decode(got, frames, rx))
    t_enc = best(lambda: io.encode(torque, cws))
    t_both = best(lambda: (io.decode(got, frames, rx), io.encode(torque, cws)))
    if benchmark_smoke:
        smoke.figures("decode, encode, decode+encode (us)", [t_dec, t_enc, t_both], (3,))
    print(f"\n{n_joints} drive(s) + gauge, {'shared' if shared else 'per-drive'} RPDO: {len(frames)} TPDOs, "
          f"{len(io.tx_cob_ids)} RPDOs: decode {t_dec:.1f} us, encode {t_enc:.1f} us, "
          f"decode+encode {t_both:.1f} us per cycle")
