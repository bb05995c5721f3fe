"""Run directories: each run gets a directory of its own, claimed exclusively.

A run directory holds the files of one run (see ``docs/run-files.md``).  Two
runs never share one, even when started in the same second:

* without ``--log-dir`` the directory is ``runs/<prefix><date-time>``, created
  with :func:`os.mkdir` (which fails if the name exists); a name already taken
  gets a suffix ``-2``, ``-3``, ... until a ``mkdir`` succeeds;
* with ``--log-dir DIR`` the directory may exist, but it must not hold a run
  (any of :data:`RUN_FILES`) unless ``overwrite``; the claim itself is the
  exclusive creation (``O_CREAT | O_EXCL``) of :data:`CLAIM_FILE` in it, so of
  two runs started at once on the same empty directory one is refused.

A claim that turns out not to be needed (the bus did not open) is released
with :meth:`RunDir.release`: the claim file and every directory the claim
created are removed, so a refused start leaves nothing behind.
"""
from __future__ import annotations

import errno
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from fivebar_hil.errors import UserError

#: the files a run (``run``, ``timing``) writes into its directory
RUN_FILES = ("cycles.csv", "can.log", "summary.json", "run.json", "error.txt", "joints.png", "tip.png", "torques.png",
             "timing.json", "timing.png")
#: created exclusively to claim a directory (the cycle log then writes into it)
CLAIM_FILE = "cycles.csv"
#: where runs go without ``--log-dir``
DEFAULT_ROOT = Path("runs")
#: suffixes tried for a default name already taken before giving up
MAX_SUFFIX = 10000


def run_files_in(path: Path) -> list[str]:
    """The run files (:data:`RUN_FILES`) that ``path`` holds (empty if it holds none or is not a directory)."""
    return [name for name in RUN_FILES if (path / name).exists()]


def check_log_dir(path: str | Path | None, overwrite: bool, option: str = "--log-dir") -> None:
    """Refuse, before anything is created, a directory that cannot take a new run (one-line UserError)."""
    if path is None:
        return
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UserError(f"{option} {p}: exists and is not a directory")
    held = run_files_in(p) if p.is_dir() else []
    if held and not overwrite:
        raise UserError(f"{option} {p}: already holds a run ({', '.join(held)}); give another directory "
                        f"or --overwrite")


@dataclass
class RunDir:
    """A claimed run directory (``path``) and what the claim created (for :meth:`release`)."""

    path: Path
    created_dirs: list[Path] = field(default_factory=list)
    claim_file: Path | None = None

    def release(self) -> None:
        """Undo the claim: remove the claim file if still empty, then the directories the claim created, if empty."""
        if self.claim_file is not None:
            try:
                if self.claim_file.stat().st_size == 0:
                    self.claim_file.unlink()
            except OSError:
                pass
        for d in reversed(self.created_dirs):
            try:
                d.rmdir()
            except OSError:
                break


def _mkdirs(path: Path, option: str) -> list[Path]:
    """Create the missing parents of ``path`` (not ``path`` itself); the ones created, outermost first."""
    missing = []
    p = path.parent
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    created = []
    for d in reversed(missing):
        try:
            os.mkdir(d)
            created.append(d)
        except FileExistsError:
            pass
        except OSError as e:
            raise UserError(f"{option} {path}: cannot create the run directory: {e.strerror}") from None
    return created


def claim(path: str | Path | None = None, *, overwrite: bool = False, prefix: str = "",
          option: str = "--log-dir", root: Path = DEFAULT_ROOT, now: float | None = None) -> RunDir:
    """Claim a run directory: ``path`` (``--log-dir``/``--report``), else a new ``root/<prefix><date-time>[-N]``.

    Raises :class:`UserError` (one line naming ``option``) when the directory cannot
    be created, holds a run (unless ``overwrite``: its run files are removed), or was
    claimed by another run at the same moment.
    """
    if path is None:
        return _claim_new(root, prefix, option, now)
    return _claim_given(Path(path), overwrite, option)


def _claim_new(root: Path | str, prefix: str, option: str, now: float | None) -> RunDir:
    """A new run directory ``root/<prefix><date-time of now (s since the epoch; None: now)>[-N]``, N from 2 up to
    MAX_SUFFIX when others of the same second exist; the folders it creates are removed again on failure."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(now))
    base = Path(root) / f"{prefix}{stamp}"
    created = _mkdirs(base, option)
    for n in range(1, MAX_SUFFIX + 1):
        cand = base if n == 1 else base.with_name(f"{base.name}-{n}")
        try:
            os.mkdir(cand)
        except FileExistsError:
            continue
        except OSError as e:
            RunDir(cand, created).release()
            raise UserError(f"cannot create the run directory {cand}: {e.strerror}") from None
        rd = RunDir(cand, created + [cand])
        rd.claim_file = _claim_file(cand, option)
        return rd
    RunDir(base, created).release()
    raise UserError(f"cannot create a run directory under {root}: {MAX_SUFFIX} runs started in the same second")


def _claim_given(p: Path, overwrite: bool, option: str) -> RunDir:
    """The run directory ``p`` named by ``option``: created if missing, refused when it holds a run unless
    ``overwrite`` (then its run files are removed)."""
    check_log_dir(p, overwrite, option)
    created = _mkdirs(p, option)
    try:
        os.mkdir(p)
        created.append(p)
    except FileExistsError:
        if not p.is_dir():
            RunDir(p, created).release()
            raise UserError(f"{option} {p}: exists and is not a directory") from None
    except OSError as e:
        RunDir(p, created).release()
        raise UserError(f"{option} {p}: cannot create the run directory: {e.strerror}") from None
    if overwrite:
        _remove_run_files(p, option)
    rd = RunDir(p, created)
    try:
        rd.claim_file = _claim_file(p, option)
    except UserError:
        rd.release()
        raise
    return rd


def _remove_run_files(p: Path, option: str) -> None:
    """Remove the files of an earlier run (RUN_FILES) from ``p``; UserError when one cannot be removed."""
    for name in RUN_FILES:
        try:
            (p / name).unlink()
        except FileNotFoundError:
            pass
        except OSError as e:
            raise UserError(f"{option} {p}: cannot remove the old {name}: {e.strerror}") from None


def _claim_file(d: Path, option: str) -> Path:
    f = d / CLAIM_FILE
    try:
        fd = os.open(f, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o644)
    except FileExistsError:
        raise UserError(f"{option} {d}: already holds a run ({CLAIM_FILE}, started at the same moment); give "
                        "another directory") from None
    except OSError as e:
        if e.errno in (errno.EACCES, errno.EROFS, errno.EPERM):
            raise UserError(f"{option} {d}: cannot write the run directory: {e.strerror}") from None
        raise UserError(f"{option} {d}: cannot create {CLAIM_FILE}: {e.strerror}") from None
    os.close(fd)
    return f
