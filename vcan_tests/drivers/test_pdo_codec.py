"""The precompiled PDO codec against hand-packed frames."""
import struct

import pytest

from drivers.objects import SHARED_RPDO_COB_ID, MapEntry, PdoSpec, drive_rpdos, drive_tpdos, gauge_tpdos
from drivers.pdo_codec import PdoCodec, PdoLayoutError, entry_from_word


def test_tpdo1_layout_bytes():
    c = PdoCodec.compile(drive_tpdos(2)[0])
    assert c.spec.cob_id == 0x182 and c.size == 8
    # statusword 0x0627, position -5 increments, torque actual 300 per-mille, little-endian
    frame = bytes([0x27, 0x06, 0xFB, 0xFF, 0xFF, 0xFF, 0x2C, 0x01])
    assert c.encode(0x0627, -5, 300) == frame
    assert c.decode(frame) == (0x0627, -5, 300)
    with pytest.raises(struct.error):
        c.decode(frame[:7])


def test_shared_rpdo_slots_and_dummies():
    specs = [drive_rpdos(n, shared=True)[0] for n in (1, 2, 3)]
    assert {s.cob_id for s in specs} == {SHARED_RPDO_COB_ID}
    codecs = [PdoCodec.compile(s) for s in specs]
    frame = struct.pack("<hhh", 100, -200, 300)
    assert [c.decode(frame) for c in codecs] == [(100,), (-200,), (300,)]
    assert codecs[1].encode(-200) == struct.pack("<hhh", 0, -200, 0)
    # the packer: encode's bytes, with the dummies (zeros) filled in, or struct.pack itself without dummies
    assert codecs[1].packer(-200) == codecs[1].encode(-200) and codecs[2].packer(300) == struct.pack("<hhh", 0, 0, 300)
    tpdo = PdoCodec.compile(drive_tpdos(2)[0])
    assert tpdo.packer == tpdo.struct.pack and tpdo.packer(0x0627, -5, 300) == tpdo.encode(0x0627, -5, 300)


def test_mapping_words_and_limits():
    e = entry_from_word(0x60710010, signed=True)
    assert (e.index, e.subindex, e.bits, e.signed) == (0x6071, 0, 16, True)
    assert entry_from_word(0x00030010).signed is True  # INTEGER16 dummy
    assert PdoCodec.compile(gauge_tpdos(4)[0]).size == 2
    too_long = PdoSpec("x", 0x181, 1, tuple(MapEntry(0x6064, 0, 32, True) for _ in range(3)))
    with pytest.raises(PdoLayoutError, match="12 bytes"):
        PdoCodec.compile(too_long)
    with pytest.raises(PdoLayoutError, match="24 bits"):
        PdoCodec.compile(PdoSpec("y", 0x181, 1, (MapEntry(0x6064, 0, 24, True),)))
