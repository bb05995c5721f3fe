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


#: the harness's packages and top-level modules, lowest layer first: each imports only from layers below its
#: own (or from itself): the block diagram read bottom-up (description, models and records, the controller
#: host and the plant, the cycle and the analyses, the runs, the commands)
HARNESS_LAYERS = (
    ("config",),
    ("errors", "faults", "devices", "cache"),
    ("model", "machine", "records"),
    ("control", "plant"),
    ("cycle", "analysis"),
    ("runners",),
    ("bench", "commands"),
    ("cli",),
)


def harness_imports(root: Path = ROOT) -> list[tuple[str, int, str, str]]:
    """(file, line, its part, the part it imports) for every import of one part of fivebar_hil by another."""
    out = []
    for path in sorted((root / FORBIDDEN).rglob("*.py")):
        rel = path.relative_to(root / FORBIDDEN).with_suffix("").parts
        if rel == ("__init__",) or rel == ("__main__",):
            continue
        part = rel[0]
        for line, mod in imported_modules(path.read_text(encoding="utf-8"), str(path)):
            if mod.startswith(FORBIDDEN + "."):
                other = mod.split(".")[1]
                if other != part:
                    out.append((str(path.relative_to(root)), line, part, other))
    return out


def test_the_harness_layers_point_one_way():
    layer = {name: i for i, names in enumerate(HARNESS_LAYERS) for name in names}
    parts = {p.name.removesuffix(".py") for p in (ROOT / FORBIDDEN).iterdir()
             if (p.is_dir() and (p / "__init__.py").is_file()) or (p.suffix == ".py" and p.stem != "__init__")}
    assert parts - {"__main__"} == set(layer), "every part of the harness has a layer"
    upward = [f"{f}:{line}: {part} (layer {layer[part]}) imports {other} (layer {layer[other]})"
              for f, line, part, other in harness_imports() if layer[other] >= layer[part]]
    assert upward == []


def test_the_layer_check_sees_an_upward_import(tmp_path):
    """A planted import of the commands from the cycle is found (the check is not vacuous)."""
    (tmp_path / FORBIDDEN / "cycle").mkdir(parents=True)
    (tmp_path / FORBIDDEN / "cycle" / "x.py").write_text("def f():\n    from fivebar_hil.commands.run import run\n")
    assert harness_imports(tmp_path) == [(f"{FORBIDDEN}/cycle/x.py", 2, "cycle", "commands")]


#: the longest function (lines from ``def`` to its last line, docstring included) outside generated code
MAX_FUNCTION_LINES = 60


def long_functions(root: Path = ROOT, packages: tuple[str, ...] = (FORBIDDEN, *INDEPENDENT)) -> list[str]:
    """``file:line: name (N lines)`` of every function longer than :data:`MAX_FUNCTION_LINES` (generated
    modules, ``_generated*.py``, left out)."""
    out = []
    for package in packages:
        for path in sorted((root / package).rglob("*.py")):
            if path.name.startswith("_generated"):
                continue
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    n = (node.end_lineno or node.lineno) - node.lineno + 1
                    if n > MAX_FUNCTION_LINES:
                        out.append(f"{path.relative_to(root)}:{node.lineno}: {node.name} ({n} lines)")
    return out


def test_no_function_over_sixty_lines():
    assert long_functions() == []


def test_the_length_check_sees_a_long_function(tmp_path):
    """A planted 61-line function is found, a 60-line one and a generated module's are not."""
    (tmp_path / "pkg").mkdir()
    body = "".join(f"    x{i} = {i}\n" for i in range(59))
    (tmp_path / "pkg" / "a.py").write_text(f"def ok():\n{body}\n\ndef long():\n{body}    return 1\n")
    (tmp_path / "pkg" / "_generated_b.py").write_text(f"def gen():\n{body}    return 1\n    return 2\n")
    assert long_functions(tmp_path, ("pkg",)) == ["pkg/a.py:63: long (61 lines)"]
