"""The uncompressed kernel (``vmlinux``) inside a Debian ``vmlinuz``, for a direct PVH boot.

Under TCG emulation the kernel's own xz decompressor takes about 5 s; qemu can
instead load the ELF ``vmlinux`` straight away when it carries the PVH entry note
(``XEN_ELFNOTE_PHYS32_ENTRY``; Debian's kernels have ``CONFIG_PVH=y``).
"""
from __future__ import annotations

import lzma
import struct

XZ_MAGIC = b"\xfd7zXZ\x00"
PT_NOTE = 4
XEN_ELFNOTE_PHYS32_ENTRY = 18


def has_pvh_entry(elf: bytes) -> bool:
    """True if the 64-bit ELF ``elf`` has a ``Xen`` note of type PHYS32_ENTRY."""
    if elf[:4] != b"\x7fELF" or elf[4] != 2:
        return False
    phoff, = struct.unpack_from("<Q", elf, 0x20)
    phentsize, phnum = struct.unpack_from("<HH", elf, 0x36)
    for i in range(phnum):
        base = phoff + i * phentsize
        p_type, = struct.unpack_from("<I", elf, base)
        if p_type != PT_NOTE:
            continue
        offset, = struct.unpack_from("<Q", elf, base + 0x08)
        size, = struct.unpack_from("<Q", elf, base + 0x20)
        pos, end = offset, offset + size
        while pos + 12 <= end:
            namesz, descsz, n_type = struct.unpack_from("<III", elf, pos)
            name = elf[pos + 12:pos + 12 + namesz].rstrip(b"\0")
            if name == b"Xen" and n_type == XEN_ELFNOTE_PHYS32_ENTRY:
                return True
            pos += 12 + (namesz + 3) // 4 * 4 + (descsz + 3) // 4 * 4
    return False


def vmlinux_from_bzimage(bzimage: bytes) -> bytes | None:
    """The ELF kernel in an xz-compressed bzImage if qemu can boot it directly, else None."""
    start = bzimage.find(XZ_MAGIC)
    if start < 0:
        return None
    try:
        elf = lzma.LZMADecompressor().decompress(bzimage[start:])
    except lzma.LZMAError:
        return None
    return elf if has_pvh_entry(elf) else None
