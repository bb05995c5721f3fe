"""A run's files for other tools (``bus.dbc``, ``cycles.mf4``, ``run.mcap``), written by a process of its own.

The writers' libraries take more to import than the files take to write (asammdf with pandas and
canmatrix: about a second), and the run's own process has its loop, then its plots to do.  So a run
hands the work to a process of its own, ``python -m fivebar_hil.records.extra_files`` (what ``fivebar-hil export``
does, without the command line's imports):

* a lockstep run starts it with the session, so that it imports while the run goes on (on another
  CPU: the lockstep run has one busy thread at a time), and tells it the run directory once the run's
  records are complete (:meth:`ExtraFiles.go`); it writes them while the run draws its plots;
* a real-time run starts it only then, after the loop and the plant have stopped: nothing of it runs
  beside a real-time loop;
* the run waits for it before its last ``summary.json`` (:meth:`ExtraFiles.wait`), which names the files.

The child reads the run directory from its standard input: when the run ends without one (refused) or
its process is gone, the end of that input ends the child with nothing written.  It runs in a session of
its own (a Ctrl-C at the terminal is the run's to handle).  A file it cannot write is a warning.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path


class ExtraFiles:
    """The child process that writes ``formats`` (of ``dbc``, ``mf4``, ``mcap``) into a run directory."""

    def __init__(self, formats: tuple[str, ...]):
        self.formats = tuple(formats)
        self._proc: subprocess.Popen | None = None
        self._told = False
        #: the files written, by format (after :meth:`wait`)
        self.files: dict[str, str] = {}

    def spawn(self) -> None:
        """Start the child (it imports its libraries, then waits for the run directory)."""
        if self._proc is not None or not self.formats:
            return
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        argv = [sys.executable, "-m", "fivebar_hil.records.extra_files", "--formats", ",".join(self.formats)]
        self._proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, env=env,
                                      text=True, start_new_session=True)

    def go(self, run_dir: Path) -> None:
        """Write the files into ``run_dir`` (its records complete); the child is started now if it is not yet."""
        if not self.formats or self._told:
            return
        self.spawn()
        self._told = True
        self._tell(f"{Path(run_dir).resolve()}\n")

    def cancel(self) -> None:
        """No files: the child ends without writing."""
        if not self._told:
            self._told = True
            self._tell("")

    def _tell(self, text: str) -> None:
        proc = self._proc
        if proc is None or proc.stdin is None:
            return
        try:
            if text:
                proc.stdin.write(text)
            proc.stdin.close()
        except OSError:                 # the child is gone: wait() says so
            pass
        proc.stdin = None

    def wait(self) -> dict[str, str]:
        """Wait for the child; the files it wrote, by format ({} when none were asked for or it failed)."""
        proc = self._proc
        if proc is None:
            return self.files
        if not self._told:
            self.cancel()
        out, _ = proc.communicate()
        self._proc = None
        for line in (out or "").splitlines():
            if line.startswith("{"):
                try:
                    self.files = dict(json.loads(line).get("files", {}))
                except (ValueError, AttributeError):
                    pass
        if proc.returncode not in (0, 1):
            print(f"warning: the run's extra files were not written (exit status {proc.returncode})",
                  file=sys.stderr)
        return self.files
