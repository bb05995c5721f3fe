"""The layers point one way: ``drivers/`` and ``controllers/`` import nothing from ``fivebar_hil`` (checked on the
source's AST).

Every ``import`` and ``from ... import`` statement is looked at, wherever it is
(top level, inside a function, under ``if TYPE_CHECKING``), so a lazy import does
not slip through.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
#: packages that must not import the harness package
INDEPENDENT = ("drivers", "controllers")
FORBIDDEN = "fivebar_hil"


def imported_modules(source: str, filename: str) -> list[tuple[int, str]]:
    """(line, module) of every import in ``source`` (relative imports resolved to their leading dots)."""
    out = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append((node.lineno, "." * node.level + (node.module or "")))
    return out


def offending(package: str) -> list[str]:
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for line, mod in imported_modules(path.read_text(encoding="utf-8"), str(path)):
            if mod == FORBIDDEN or mod.startswith(FORBIDDEN + "."):
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {mod}")
    return bad


def test_the_scan_finds_imports_everywhere():
    src = ("import os\nfrom fivebar_hil.config import RobotConfig\nif True:\n    import fivebar_hil.errors as e\n"
           "def f():\n    from fivebar_hil import cli\nfrom .units import JointScaling\n")
    mods = [m for _, m in sorted(imported_modules(src, "<test>"))]
    assert mods == ["os", "fivebar_hil.config", "fivebar_hil.errors", "fivebar_hil", ".units"]


@pytest.mark.parametrize("package", INDEPENDENT)
def test_package_imports_nothing_from_the_harness(package):
    assert (ROOT / package / "__init__.py").is_file()
    assert offending(package) == []


@pytest.mark.parametrize("package", INDEPENDENT)
def test_package_imports_with_the_harness_absent(package):
    """Every module of the package imports in an interpreter where ``fivebar_hil`` cannot be imported at all."""
    import subprocess
    import sys

    code = ("import importlib, pkgutil, sys\n"
            "sys.modules['fivebar_hil'] = None\n"          # any import of it raises ImportError
            f"import {package}\n"
            f"for m in pkgutil.walk_packages({package}.__path__, '{package}.'):\n"
            "    importlib.import_module(m.name)\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr[-2000:]
