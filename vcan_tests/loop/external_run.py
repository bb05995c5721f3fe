"""Start `fivebar-hil plant` as its own process on a bus, run `fivebar-hil run` against it, print the run's JSON.

Usage: python external_run.py --interface IFACE --channel CH [--command run|timing] [--plant-args "ARGS"]
       [--ready-timeout S] [--run-timeout S] [options of the command...]
The plant process is stopped with SIGTERM at the end; its exit status is reported too, with how long the plant
took to be ready and how long the command ran (s), so that a failure says which phase was slow.
"""
import json
import signal
import subprocess
import sys
import threading
import time


def main() -> int:
    args = sys.argv[1:]
    iface = args[args.index("--interface") + 1]
    chan = args[args.index("--channel") + 1]
    command = args[args.index("--command") + 1] if "--command" in args else "run"
    plant_args = args[args.index("--plant-args") + 1].split() if "--plant-args" in args else []
    ready_s = float(args[args.index("--ready-timeout") + 1]) if "--ready-timeout" in args else 240.0
    run_s = float(args[args.index("--run-timeout") + 1]) if "--run-timeout" in args else 600.0
    own = ("--interface", "--channel", "--command", "--plant-args", "--ready-timeout", "--run-timeout")
    rest = [a for i, a in enumerate(args) if a not in own and (i == 0 or args[i - 1] not in own)]
    exe = [sys.executable, "-m", "fivebar_hil.cli"]
    # the simulated drives answer at once on a loaded machine (SCHED_FIFO where permitted), as real ones do
    plant = subprocess.Popen(exe + ["plant", "-i", iface, "-c", chan, "--realtime", *plant_args],
                             stderr=subprocess.PIPE, text=True)
    ready = threading.Event()
    lines: list[str] = []

    def read() -> None:
        for line in plant.stderr:
            lines.append(line.rstrip())
            if ": ready:" in line:
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    t_start = time.monotonic()
    try:
        if not ready.wait(ready_s):
            print(json.dumps({"error": f"plant not ready after {ready_s:.0f} s", "plant_rc": plant.poll(),
                              "plant_stderr": lines[-12:]}))
            return 1
        ready_after = time.monotonic() - t_start
        t0 = time.monotonic()
        extra = ["--no-plots"] if command == "run" else []
        try:
            r = subprocess.run(exe + [command, "-i", iface, "-c", chan, "--json", *extra, *rest],
                               capture_output=True, text=True, timeout=run_s)
        except subprocess.TimeoutExpired as e:
            err = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or "")
            print(json.dumps({"error": f"{command} did not end within {run_s:.0f} s", "plant_ready_s": ready_after,
                              "run_stderr": err[-1500:], "plant_stderr": lines[-12:]}))
            return 1
    finally:
        prc = _stop(plant)                 # on every way out: no plant is left on the bus
    try:
        summary = json.loads(r.stdout.strip().splitlines()[-1])
    except (IndexError, json.JSONDecodeError):
        summary = None
    print(json.dumps({"run_rc": r.returncode, "summary": summary, "run_stderr": r.stderr[-1500:],
                      "plant_rc": prc, "plant_stderr": lines[-12:], "plant_ready_s": ready_after,
                      "wall_s": time.monotonic() - t0}))
    return 0


def _stop(plant: subprocess.Popen) -> int | None:
    """SIGTERM, then SIGKILL after 20 s; the exit status (None when it had to be killed)."""
    if plant.poll() is not None:
        return plant.returncode
    plant.send_signal(signal.SIGTERM)
    try:
        return plant.wait(timeout=20)
    except subprocess.TimeoutExpired:
        plant.kill()
        plant.wait()
        return None

if __name__ == "__main__":
    sys.exit(main())
