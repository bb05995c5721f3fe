"""The few facts about 64-bit little-endian ELF files that building the VM needs.

Whether an executable is static (busybox must run without a libc), whether a kernel
has the PVH entry note (qemu can then boot it uncompressed), and a module's
``.modinfo`` strings (its name and dependencies).
"""
from __future__ import annotations

import struct
from collections.abc import Iterator

PT_INTERP = 3
PT_NOTE = 4
XEN_ELFNOTE_PHYS32_ENTRY = 18


class ElfError(Exception):
    """Not an ELF file of the expected kind, or one without the wanted part."""


def _check(elf: bytes) -> None:
    if elf[:4] != b"\x7fELF" or elf[4] != 2 or elf[5] != 1:
        raise ElfError("not a 64-bit little-endian ELF file")


def _program_headers(elf: bytes) -> Iterator[tuple[int, int, int]]:
    """(p_type, p_offset, p_filesz) of each program header."""
    _check(elf)
    phoff, = struct.unpack_from("<Q", elf, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", elf, 0x36)
    for i in range(phnum):
        base = phoff + i * phentsize
        p_type, = struct.unpack_from("<I", elf, base)
        p_offset, = struct.unpack_from("<Q", elf, base + 0x08)
        p_filesz, = struct.unpack_from("<Q", elf, base + 0x20)
        yield p_type, p_offset, p_filesz


def is_static_executable(elf: bytes) -> bool:
    """True for an ELF executable with no program interpreter (statically linked)."""
    try:
        return all(p_type != PT_INTERP for p_type, _, _ in _program_headers(elf))
    except ElfError:
        return False


def has_pvh_entry(elf: bytes) -> bool:
    """True if the ELF has a ``Xen`` note of type PHYS32_ENTRY (the PVH boot entry)."""
    try:
        headers = list(_program_headers(elf))
    except ElfError:
        return False
    for p_type, offset, size in headers:
        if p_type != PT_NOTE:
            continue
        pos, end = offset, offset + size
        while pos + 12 <= end:
            namesz, descsz, n_type = struct.unpack_from("<III", elf, pos)
            name = elf[pos + 12:pos + 12 + namesz].rstrip(b"\0")
            if name == b"Xen" and n_type == XEN_ELFNOTE_PHYS32_ENTRY:
                return True
            pos += 12 + (namesz + 3) // 4 * 4 + (descsz + 3) // 4 * 4
    return False


def modinfo(elf: bytes) -> dict[str, str]:
    """The ``key=value`` strings of the ``.modinfo`` section of a kernel module."""
    _check(elf)
    shoff, = struct.unpack_from("<Q", elf, 0x28)
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", elf, 0x3A)

    def section(i: int) -> tuple[int, int, int]:
        base = shoff + i * shentsize
        name_off, = struct.unpack_from("<I", elf, base)
        offset, size = struct.unpack_from("<QQ", elf, base + 0x18)
        return name_off, offset, size

    _, names, _ = section(shstrndx)
    for i in range(shnum):
        name_off, offset, size = section(i)
        start = names + name_off
        if elf[start:elf.index(b"\0", start)] == b".modinfo":
            info: dict[str, str] = {}
            for entry in elf[offset:offset + size].split(b"\0"):
                key, sep, value = entry.decode("utf-8", "replace").partition("=")
                if sep and key not in info:
                    info[key] = value
            return info
    raise ElfError("no .modinfo section")
