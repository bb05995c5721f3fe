"""Two real-time runs at once, each its own `fivebar-hil run --realtime` process: the second is refused with one
line naming the first (the machine's real-time lock), creates nothing, and leaves the first undisturbed."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

from fivebar_hil.machine.sharing import active_realtime_run
from vcan_tests.emulation import timeout_s

ROOT = Path(__file__).resolve().parents[2]


def _cli(*args: str, cwd: Path, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "fivebar_hil.cli", *args], cwd=cwd, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_a_second_realtime_run_is_refused_while_the_first_goes_on(tmp_path):
    first = _cli("run", "--realtime", "--trajectory", "hold", "--duration", "60", "--max-missing-cycles", "1000",
                 "--plant-late-rpdo-limit", "0", "--no-plots", "--no-extra-files", "--json",
                 "--log-dir", str(tmp_path / "first"), cwd=tmp_path)
    try:
        assert first.stderr is not None
        for line in first.stderr:
            if line.startswith("loop started"):
                break
        else:
            raise AssertionError(f"the first run did not start: rc {first.wait()}")
        second = _cli("run", "--realtime", "--trajectory", "hold", "--duration", "1", "--no-plots",
                      "--log-dir", str(tmp_path / "second"), cwd=tmp_path)
        out, err = second.communicate(timeout=timeout_s(120))
        assert second.returncode == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1, lines
        assert lines[0].startswith(f"fivebar-hil run: error: a real-time run is active (pid {first.pid}, started ")
        assert "--realtime" in lines[0] and lines[0].endswith("one real-time run at a time: wait for it or stop it")
        assert out == ""
        assert not (tmp_path / "second").exists()               # refused before anything was created
        # the first still runs and still holds the lock
        assert first.poll() is None
        holder = active_realtime_run()
        assert holder is not None and holder.pid == first.pid
    finally:
        first.send_signal(signal.SIGTERM)
        out, rest = first.communicate(timeout=timeout_s(60))
    assert first.returncode == 143, rest[-2000:]
    s = json.loads(out.strip().splitlines()[-1])
    assert s["stopped_by"] == "SIGTERM" and [f["kind"] for f in s["faults"]] == ["signal"]
    assert s["safe_stop"]["complete"] is True
    assert active_realtime_run() is None
