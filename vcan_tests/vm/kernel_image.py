"""The uncompressed kernel (``vmlinux``) inside a Debian ``vmlinuz``, for a direct PVH boot.

Under TCG emulation the kernel's own xz decompressor takes about 5 s; qemu can
instead load the ELF ``vmlinux`` straight away when it carries the PVH entry note
(``XEN_ELFNOTE_PHYS32_ENTRY``; Debian's kernels have ``CONFIG_PVH=y``).
"""
from __future__ import annotations

import lzma

from elf_info import has_pvh_entry

XZ_MAGIC = b"\xfd7zXZ\x00"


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
