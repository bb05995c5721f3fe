"""``--live``: the run's signals over the Foxglove WebSocket protocol while it runs, to clients that cannot slow it.

The client is the ``websockets`` package speaking ``foxglove.websocket.v1`` (ws-protocol's spec): serverInfo and
advertise on connection, subscribe, binary Message Data frames (opcode 1, subscription id, log time, JSON).
"""
from __future__ import annotations

import asyncio
import json
import os
import re
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import websockets

ROOT = Path(__file__).resolve().parents[2]
LIVE_LINE = re.compile(r"live: (ws://\S+)")


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _start(*args: str) -> tuple[subprocess.Popen, str]:
    """A ``fivebar-hil`` command with ``--live``, and the URL its live line names."""
    p = subprocess.Popen([sys.executable, "-m", "fivebar_hil.cli", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    assert p.stderr is not None
    seen = []
    for line in p.stderr:
        seen.append(line)
        m = LIVE_LINE.search(line)
        if m:
            return p, m.group(1)
    p.wait()
    raise AssertionError("no live line: " + "".join(seen)[-2000:])


def _robot(tmp_path: Path) -> list[str]:
    """``--config`` for the real-time runs: the default robot, its heartbeats supervised over a second (a loaded
    machine's stall is not what these tests are about; the run's own tests judge its timing)."""
    f = tmp_path / "robot.toml"
    f.write_text('base = "fivebar"\n[bus]\nheartbeat_consumer_ms = 1000\n')
    return ["--config", str(f), "--max-missing-cycles", "1000", "--plant-late-rpdo-limit", "0"]


def _summary(rc: int, out: str, err: str) -> dict:
    """The run's summary; a run a loaded machine stopped early (exit 1) still served what it ran."""
    assert rc in (0, 1) and out.strip(), err[-2000:]
    s = json.loads(out.strip().splitlines()[-1])
    assert s["cycles"] >= 250, s["stopped_by"]
    return s


def _finish(p: subprocess.Popen) -> tuple[int, str, str]:
    out, err = p.communicate(timeout=600)
    return p.returncode, out, err


async def _handshake(ws) -> tuple[dict, dict[str, dict]]:
    info = json.loads(await ws.recv())
    adv = json.loads(await ws.recv())
    assert info["op"] == "serverInfo" and adv["op"] == "advertise"
    return info, {c["topic"]: c for c in adv["channels"]}


async def _subscribe_and_count(url: str, topic: str, subprotocol: str = "foxglove.websocket.v1"):
    """Subscribe to ``topic``; every message received until the server closes: (arrival s, log time ns, JSON)."""
    got = []
    async with websockets.connect(url, subprotocols=[subprotocol]) as ws:
        assert ws.subprotocol == subprotocol
        info, channels = await _handshake(ws)
        ch = channels[topic]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert json.loads(ch["schema"])["type"] == "object"
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 5, "channelId": ch["id"]}]}))
        try:
            async for m in ws:
                if isinstance(m, bytes):
                    op, sub, ns = struct.unpack_from("<BIQ", m)
                    assert (op, sub) == (1, 5)
                    got.append((time.monotonic(), ns, json.loads(m[13:])))
        except websockets.ConnectionClosed:
            pass
    return info, channels, got


def test_a_realtime_run_serves_the_joint_channel_at_the_advertised_rate(tmp_path):
    p, url = _start("run", "--realtime", "--duration", "3", "--trajectory", "hold", "--live", "0",
                    "--log-dir", str(tmp_path / "run"), "--no-plots", "--no-extra-files", "--json", *_robot(tmp_path))
    assert url.startswith("ws://127.0.0.1:")

    async def both():
        return await asyncio.gather(_subscribe_and_count(url, "/joints"),
                                    _subscribe_and_count(url, "/tip", "foxglove.sdk.v1"))
    (info, channels, joints), (_, _, tip) = asyncio.run(both())
    s = _summary(*_finish(p))
    assert set(channels) == {"/joints", "/tip", "/torques", "/timing", "/drives"}
    rate = float(info["metadata"]["rate_hz"])
    every = int(info["metadata"]["every"])
    assert rate == 50.0 and every == 10 and s["live"]["rate_hz"] == rate
    expected = -(-s["cycles"] // every)                 # the rows of cycles 0, every, 2 * every, ...
    assert s["live"]["rows_sent"] + s["live"]["rows_dropped"] == expected
    assert 0.9 * expected <= len(joints) <= expected and 0.9 * expected <= len(tip) <= expected
    # one message every `every` cycles of the run's clock: log times (the SYNCs' wall-clock time) 1/rate apart
    cycles = [m["cycle"] for _, _, m in joints]
    assert all(c % every == 0 for c in cycles) and cycles == sorted(cycles)
    gaps = np.diff([ns for _, ns, _ in joints]) / 1e9
    assert np.median(gaps) == pytest.approx(1 / rate, rel=0.02)
    # ... and they arrive while the run goes on, at that rate (not all at its end)
    arrivals = np.array([t for t, _, _ in joints])
    span = arrivals[-1] - arrivals[0]
    assert span > 0.7 * (len(joints) - 1) / rate and (len(joints) - 1) / span == pytest.approx(rate, rel=0.3)
    m = joints[len(joints) // 2][2]
    assert len(m["q"]) == 3 and all(isinstance(v, float) for v in m["q"] + m["q_ref"] + m["error"])
    assert m["q_true"] == [None, None, None]         # the plant is its own process: no truth in the loop's rows
    assert s["live"]["clients"] == 2


def test_a_lockstep_run_serves_the_embedded_plants_truth_too(tmp_path):
    p, url = _start("run", "--duration", "1", "--live", "0", "--log-dir", str(tmp_path / "run"), "--no-plots",
                    "--no-extra-files", "--json")
    _, _, joints = asyncio.run(_subscribe_and_count(url, "/joints"))
    rc, out, err = _finish(p)
    assert rc == 0, err[-2000:]
    s = json.loads(out.strip().splitlines()[-1])
    assert s["live"]["rows_sent"] == s["cycles"] // 10
    assert 0.8 * s["live"]["rows_sent"] <= len(joints) <= s["live"]["rows_sent"]     # subscribed at the start-up
    m = joints[-1][2]
    assert all(isinstance(v, float) for v in m["q_true"]) and m["q_true"] != m["q"]


def test_a_client_that_cannot_keep_up_loses_messages_and_the_run_goes_on(tmp_path):
    p, url = _start("run", "--realtime", "--duration", "3", "--trajectory", "hold", "--live", "0",
                    "--live-rate", "500", "--log-dir", str(tmp_path / "run"), "--no-plots", "--no-extra-files",
                    "--json", *_robot(tmp_path))
    host, port = url.removeprefix("ws://").rsplit(":", 1)

    async def stalled():
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.connect((host, int(port)))
        async with websockets.connect(url, sock=sock, subprotocols=["foxglove.websocket.v1"], max_queue=1) as ws:
            _, channels = await _handshake(ws)
            subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(channels.values())]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            while p.poll() is None:              # never reads again while the run goes on
                await asyncio.sleep(0.1)
    asyncio.run(stalled())
    s = _summary(*_finish(p))
    live = s["live"]
    assert live["rows_sent"] + live["rows_dropped"] == s["cycles"]   # every cycle offered, none waited for
    assert live["messages_dropped"] > 0, live                        # the client's queue overflowed


def test_a_port_in_use_is_refused_in_one_line_before_anything_starts(tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        for cmd in (["run", "--log-dir", str(tmp_path / "run")], ["timing", "--report", str(tmp_path / "t")]):
            r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", *cmd, "--live", f"127.0.0.1:{port}"],
                               capture_output=True, text=True, env=_env(), cwd=ROOT, timeout=300)
            assert r.returncode == 2, r.stderr
            lines = r.stderr.strip().splitlines()
            assert lines[-1] == (f"fivebar-hil {cmd[0]}: error: --live 127.0.0.1:{port}: cannot listen there: "
                                 "Address already in use"), r.stderr
            assert not (tmp_path / "run").exists() and not (tmp_path / "t").exists()


@pytest.mark.parametrize("value, why", [("abc", "[HOST:]PORT with a port number in 0-65535"),
                                        ("70000", "[HOST:]PORT with a port number in 0-65535"),
                                        ("example.org:8765", "'example.org' is not an IP address (or localhost)")])
def test_a_bad_live_address_is_refused_in_one_line(value, why):
    r = subprocess.run([sys.executable, "-m", "fivebar_hil.cli", "run", "--live", value], capture_output=True,
                       text=True, env=_env(), cwd=ROOT, timeout=300)
    assert r.returncode == 2
    assert r.stderr.strip() == f"fivebar-hil run: error: --live {value}: {why}"


def test_the_plant_serves_its_true_state(tmp_path):
    bus = tempfile.mkdtemp(prefix="fivebar-live-bus-")
    plant, url = _start("plant", "-i", "local", "-c", bus, "--live", "0")
    try:
        loop = subprocess.Popen([sys.executable, "-m", "fivebar_hil.cli", "run", "-i", "local", "-c", bus,
                                 "--rate", "100", "--duration", "2", "--trajectory", "hold", "--no-plots",
                                 "--no-extra-files", "--json", "--log-dir", str(tmp_path / "run")],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)

        async def watch():
            async with websockets.connect(url, subprotocols=["foxglove.websocket.v1"]) as ws:
                info, channels = await _handshake(ws)
                await ws.send(json.dumps({"op": "subscribe",
                                          "subscriptions": [{"id": 1, "channelId": channels["/joints"]["id"]}]}))
                got = []
                while loop.poll() is None or len(got) < 2:
                    try:
                        m = await asyncio.wait_for(ws.recv(), 1.0)
                    except asyncio.TimeoutError:
                        if loop.poll() is not None:
                            break
                        continue
                    if isinstance(m, bytes):
                        got.append(json.loads(m[13:]))
                return info, channels, got
        info, channels, got = asyncio.run(watch())
        out, err = loop.communicate(timeout=300)
        assert loop.returncode == 0, err[-2000:]
    finally:
        plant.send_signal(2)
        _finish(plant)
    s = json.loads(out.strip().splitlines()[-1])
    assert info["metadata"]["rate_hz"] == "50"
    assert set(channels) == {"/joints", "/tip", "/torques"}
    # 50 a second of the plant's clock (the run's SYNCs, its start-up's and safe stop's too: every other one at
    # 100 Hz), the true angles of the joints
    assert len(got) >= s["cycles"] // 2
    assert np.diff([m["t"] for m in got]) == pytest.approx(0.02, abs=1e-9)
    assert np.diff([m["cycle"] for m in got]) == pytest.approx(2)
    held = got[len(got) // 2]["q_true"]
    assert held == pytest.approx([0.0, 0.785398, 2.356194], abs=0.02)      # holding the initial pose
    assert "q" not in got[0]
