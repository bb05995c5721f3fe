"""Kernel module dependency order, read from the modules' own ``.modinfo`` sections.

A kernel package unpacked with ``dpkg-deb -x`` carries no ``modules.dep`` (``depmod``
writes it at install time), and the host may have no ``kmod``.  Each ``.ko`` is an
ELF object whose ``.modinfo`` section lists ``name=`` and ``depends=``; that is all
``insmod`` needs to load a set of modules in an order that works.
"""
from __future__ import annotations

import lzma
from dataclasses import dataclass
from pathlib import Path

from elf_info import ElfError, modinfo


class ModuleError(Exception):
    """A wanted module, or one it depends on, is not in the kernel tree."""


@dataclass(frozen=True)
class KernelModule:
    """One loadable module: its name (underscores), its file, the modules it needs."""

    name: str
    path: Path
    depends: tuple[str, ...]


def module_bytes(path: Path) -> bytes:
    """The ELF image of ``path`` (``.ko`` as is, ``.ko.xz`` decompressed)."""
    data = path.read_bytes()
    if path.name.endswith(".ko.xz"):
        return lzma.decompress(data)
    if path.name.endswith(".ko"):
        return data
    raise ModuleError(f"{path}: unsupported module compression (need .ko or .ko.xz)")


def _canonical(name: str) -> str:
    return name.replace("-", "_")


def _index(moddir: Path) -> dict[str, Path]:
    """Module name -> file, for every module under ``moddir/kernel``."""
    index: dict[str, Path] = {}
    for path in (moddir / "kernel").rglob("*.ko*"):
        stem = path.name.split(".ko", 1)[0]
        index[_canonical(stem)] = path
    return index


def _builtin(moddir: Path) -> set[str]:
    listing = moddir / "modules.builtin"
    if not listing.exists():
        return set()
    return {_canonical(Path(line.strip()).name.split(".ko", 1)[0])
            for line in listing.read_text().splitlines() if line.strip()}


def load_order(moddir: Path, wanted: list[str]) -> list[KernelModule]:
    """``wanted`` and everything they depend on, each after its dependencies.

    ``moddir`` is ``lib/modules/<version>`` of an unpacked kernel package.  Modules
    built into the kernel are left out.  Raises ``ModuleError`` naming a module that
    is neither a file nor built in.
    """
    index = _index(moddir)
    builtin = _builtin(moddir)
    order: list[KernelModule] = []
    done: set[str] = set()
    visiting: set[str] = set()

    def visit(name: str, needed_by: str) -> None:
        name = _canonical(name)
        if name in done or name in builtin:
            return
        if name in visiting:
            raise ModuleError(f"module dependency cycle through {name}")
        path = index.get(name)
        if path is None:
            raise ModuleError(f"module {name} (needed by {needed_by}) is not in {moddir}")
        visiting.add(name)
        try:
            info = modinfo(module_bytes(path))
        except ElfError as exc:
            raise ModuleError(f"{path}: {exc}") from None
        deps = tuple(d for d in info.get("depends", "").split(",") if d)
        for dep in deps:
            visit(dep, name)
        visiting.discard(name)
        done.add(name)
        order.append(KernelModule(name=name, path=path, depends=deps))

    for name in wanted:
        visit(name, "the VM")
    return order
