"""Precompiled PDO layouts: a mapping turned once into a ``struct.Struct`` for the cyclic path.

CANopen PDOs are little-endian; the harness maps byte-aligned 8/16/32-bit
objects (and CiA 301 dummy entries), which covers CiA 402 drives' cyclic
objects.  Decoding a PDO is one ``Struct.unpack`` call; encoding one ``pack``.
"""
from __future__ import annotations

import struct
from collections.abc import Callable
from dataclasses import dataclass

from .objects import DUMMY_INT16, DUMMY_UINT16, DUMMY_UINT32, MapEntry, PdoSpec

_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h", (32, False): "I", (32, True): "i"}
_DUMMIES = {0x0002: (8, True), DUMMY_INT16: (16, True), 0x0004: (32, True), 0x0005: (8, False),
            DUMMY_UINT16: (16, False), DUMMY_UINT32: (32, False)}


class PdoLayoutError(ValueError):
    """A mapping the cyclic codec cannot handle (not byte-aligned, too long, unknown size)."""


def is_dummy(entry: MapEntry) -> bool:
    """True for CiA 301 dummy mapping entries (indices 0x0002-0x0007)."""
    return entry.index in _DUMMIES


def struct_code(entry: MapEntry) -> str:
    """The ``struct`` format character of a mapped entry (8/16/32 bits, signed or not; REAL32)."""
    code = "f" if entry.real and entry.bits == 32 else _CODES.get((entry.bits, entry.signed))
    if code is None:
        raise PdoLayoutError(f"entry 0x{entry.index:04X}:{entry.subindex:02X} has {entry.bits} bits; "
                             "only 8, 16 and 32 are supported")
    return code


def entry_from_word(word: int, signed: bool | None = None) -> MapEntry:
    """A mapping entry from its 32-bit word (index << 16 | sub << 8 | bits); signedness from dummies or ``signed``."""
    index, sub, bits = word >> 16, (word >> 8) & 0xFF, word & 0xFF
    if index in _DUMMIES:
        signed = _DUMMIES[index][1]
    return MapEntry(index, sub, bits, bool(signed))


@dataclass(frozen=True)
class PdoCodec:
    """Encoder/decoder for one PDO layout.

    ``keys`` are the ``(index, subindex)`` of the non-dummy entries in frame
    order; ``decode`` returns their raw device values in that order.
    """

    spec: PdoSpec
    struct: struct.Struct
    keys: tuple[tuple[int, int], ...]
    value_slots: tuple[int, ...]

    @classmethod
    def compile(cls, spec: PdoSpec) -> PdoCodec:
        fmt = "<"
        keys, slots = [], []
        for i, e in enumerate(spec.entries):
            code = "f" if e.real and e.bits == 32 else _CODES.get((e.bits, e.signed))
            if code is None:
                raise PdoLayoutError(f"{spec.name} (COB-ID 0x{spec.cob_id:03X}): entry "
                                     f"0x{e.index:04X}:{e.subindex:02X} has {e.bits} bits; only 8, 16 and 32 are "
                                     "supported")
            fmt += code
            if not is_dummy(e):
                keys.append((e.index, e.subindex))
                slots.append(i)
        st = struct.Struct(fmt)
        if st.size > 8:
            raise PdoLayoutError(f"{spec.name} (COB-ID 0x{spec.cob_id:03X}) maps {st.size} bytes; a CAN frame holds 8")
        return cls(spec, st, tuple(keys), tuple(slots))

    @property
    def size(self) -> int:
        """Frame length in bytes (DLC)."""
        return self.struct.size

    def decode(self, data: bytes | bytearray) -> tuple[int, ...]:
        """Raw values of the non-dummy entries; raises ``struct.error`` on a wrong length."""
        vals = self.struct.unpack(data)
        if len(self.value_slots) == len(vals):
            return vals
        return tuple(vals[i] for i in self.value_slots)

    @property
    def packer(self) -> Callable[..., bytes]:
        """``packer(*values) -> bytes`` for the non-dummy entries' raw values: ``struct.pack`` itself when the
        frame has no dummy entries (no checks: for a caller that always passes the right number), else
        :meth:`encode`."""
        return self.struct.pack if len(self.value_slots) == len(self.spec.entries) else self.encode

    def encode(self, *values: int) -> bytes:
        """Frame bytes from the raw values of the non-dummy entries (dummies are sent as zero)."""
        if len(values) != len(self.value_slots):
            raise ValueError(f"{self.spec.name}: {len(values)} values for {len(self.value_slots)} entries")
        if len(self.value_slots) == len(self.spec.entries):
            return self.struct.pack(*values)
        full = [0] * len(self.spec.entries)
        for slot, v in zip(self.value_slots, values, strict=False):
            full[slot] = v
        return self.struct.pack(*full)
