"""A gzip-compressed ``newc`` cpio archive, the format the Linux kernel unpacks as initramfs.

Written here rather than with ``cpio(1)`` so that device nodes (``/dev/console``)
go in without ``mknod`` and the host needs no extra package.  Format:
``Documentation/driver-api/early-userspace/buffer-format.rst`` in the kernel tree.
"""
from __future__ import annotations

import gzip
import stat
from dataclasses import dataclass, field


def _pad4(n: int) -> bytes:
    return b"\0" * (-n % 4)


@dataclass
class Initramfs:
    """Entries added in order; ``build()`` returns the compressed archive."""

    _chunks: list[bytes] = field(default_factory=list)
    _ino: int = 1

    def _entry(self, name: str, mode: int, data: bytes = b"",
               rdev: tuple[int, int] = (0, 0)) -> None:
        encoded = name.lstrip("/").encode() + b"\0"
        fields = (self._ino, mode, 0, 0, 2 if stat.S_ISDIR(mode) else 1, 0, len(data),
                  0, 0, rdev[0], rdev[1], len(encoded), 0)
        header = b"070701" + b"".join(b"%08X" % v for v in fields)
        self._ino += 1
        self._chunks += [header, encoded, _pad4(len(header) + len(encoded)), data, _pad4(len(data))]

    def directory(self, name: str) -> None:
        """A directory (parents must have been added first)."""
        self._entry(name, stat.S_IFDIR | 0o755)

    def file(self, name: str, data: bytes, executable: bool = False) -> None:
        """A regular file."""
        self._entry(name, stat.S_IFREG | (0o755 if executable else 0o644), data)

    def symlink(self, name: str, target: str) -> None:
        """A symbolic link to ``target``."""
        self._entry(name, stat.S_IFLNK | 0o777, target.encode())

    def char_device(self, name: str, major: int, minor: int) -> None:
        """A character device node."""
        self._entry(name, stat.S_IFCHR | 0o600, rdev=(major, minor))

    def build(self) -> bytes:
        """The archive, trailer included, gzip-compressed (reproducible: no timestamps)."""
        trailer = Initramfs(_ino=0)
        trailer._entry("TRAILER!!!", 0)
        return gzip.compress(b"".join(self._chunks + trailer._chunks), compresslevel=6, mtime=0)
