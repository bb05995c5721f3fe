"""Start `fivebar-hil plant` on a bus, run `fivebar-hil run` against it and stop the run's process (SIGSTOP) for a
while after its loop started; print the run's JSON summary and stderr as one JSON line.

Usage: python late_run.py --interface IFACE --channel CH --stop-after S --stop-for S [run options...]
(``--stop-for 0``: the run is not stopped)
The plant is stopped with SIGTERM at the end, on every way out.
"""
import json
import signal
import subprocess
import sys
import threading
import time

OWN = ("--interface", "--channel", "--stop-after", "--stop-for", "--timeout")


def _reader(proc: subprocess.Popen, marker: str) -> tuple[list[str], threading.Event]:
    lines: list[str] = []
    seen = threading.Event()

    def read() -> None:
        for line in proc.stderr:
            lines.append(line.rstrip())
            if marker in line:
                seen.set()

    threading.Thread(target=read, daemon=True).start()
    return lines, seen


def main() -> int:
    args = sys.argv[1:]
    opt = {k: args[args.index(k) + 1] for k in OWN if k in args}
    rest = [a for i, a in enumerate(args) if a not in OWN and (i == 0 or args[i - 1] not in OWN)]
    timeout = float(opt.get("--timeout", 120))
    exe = [sys.executable, "-m", "fivebar_hil.cli"]
    bus = ["-i", opt["--interface"], "-c", opt["--channel"]]
    plant = subprocess.Popen(exe + ["plant", *bus, "--realtime", "--late-rpdo-limit", "0"], stderr=subprocess.PIPE,
                             text=True)
    try:
        plant_lines, ready = _reader(plant, ": ready:")
        if not ready.wait(timeout):
            print(json.dumps({"error": "plant not ready", "plant_stderr": plant_lines[-10:]}))
            return 1
        run = subprocess.Popen(exe + ["run", *bus, "--json", "--no-plots", "--no-extra-files", *rest],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            run_lines, started = _reader(run, "loop started")
            if started.wait(timeout) and float(opt["--stop-for"]) > 0:
                time.sleep(float(opt["--stop-after"]))
                run.send_signal(signal.SIGSTOP)
                time.sleep(float(opt["--stop-for"]))
                run.send_signal(signal.SIGCONT)
            out = run.stdout.read()
            run.wait(timeout)
        finally:
            if run.poll() is None:
                run.kill()
                run.wait()
    finally:
        plant.send_signal(signal.SIGTERM)
        try:
            plant.wait(20)
        except subprocess.TimeoutExpired:
            plant.kill()
            plant.wait()
    lines = out.strip().splitlines()
    print(json.dumps({"run_rc": run.returncode, "summary": json.loads(lines[-1]) if lines else None,
                      "run_stderr": run_lines[-10:], "plant_stderr": plant_lines[-4:]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
