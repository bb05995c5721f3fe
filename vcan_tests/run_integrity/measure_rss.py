"""Memory of a long run: `python vcan_tests/run_integrity/measure_rss.py SECONDS [--lockstep] [run options...]`.

Starts `fivebar-hil run --realtime --duration SECONDS --no-plots --json [options]` (without `--realtime`
with `--lockstep`), reads the process's resident set size (VmRSS, /proc) once a second with the rows
written so far, and prints one JSON object: the RSS once the first minute of the run (500 Hz: 30 000 rows)
is in cycles.csv, the largest RSS after it, the growth in between (MB), the rows and how the run ended.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _rows(path: Path) -> int:
    try:
        with open(path, "rb") as f:
            return sum(1 for _ in f) - 1
    except OSError:
        return 0


def main() -> int:
    seconds = float(sys.argv[1])
    rest = sys.argv[2:]
    pace = [] if "--lockstep" in rest else ["--realtime"]
    rest = [a for a in rest if a != "--lockstep"]
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / "run"
        cmd = [sys.executable, "-m", "fivebar_hil.cli", "run", *pace, "--duration", str(seconds),
               "--no-plots", "--json", "--log-dir", str(d), *rest]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        samples: list[tuple[int, float]] = []
        while p.poll() is None:
            time.sleep(1.0)
            r = rss_mb(p.pid)
            if r is not None:
                samples.append((_rows(d / "cycles.csv"), r))
        out, err = p.communicate()
        rows = _rows(d / "cycles.csv")
    after_1min = [r for n, r in samples if n >= 30_000]
    summary = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    print(json.dumps({"rc": p.returncode, "rows": rows, "stopped_by": summary.get("stopped_by"),
                      "rss_at_1min_mb": after_1min[0] if after_1min else None,
                      "rss_end_mb": samples[-1][1] if samples else None,
                      "rss_max_after_1min_mb": max(after_1min) if after_1min else None,
                      "growth_after_1min_mb": (max(after_1min) - after_1min[0]) if after_1min else None,
                      "samples_rows_mb": [(n, round(r, 1)) for n, r in samples[::max(1, len(samples) // 40)]],
                      "stderr_tail": err.strip().splitlines()[-2:]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
