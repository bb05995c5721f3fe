"""The live view's server: a run's Foxglove topics over the Foxglove WebSocket protocol, in a process of its own.

Started by :class:`fivebar_hil.records.live_feed.LiveFeed` (``python -m fivebar_hil.records.live_server``):
it reads rows from standard input (``8 * columns`` bytes each, little-endian float64 in the order of
``--columns``), makes each row's messages (:class:`~fivebar_hil.records.foxglove_topics.Topics`) and
sends them to every client subscribed to their channel.  When its input ends (the run is over, or
gone) it closes the connections and prints one JSON line: clients served, messages sent and dropped.

The protocol (https://github.com/foxglove/ws-protocol, ``docs/spec.md``): the subprotocol
``foxglove.websocket.v1`` (or ``foxglove.sdk.v1``, its newer name: the same messages; foxglove-sdk's
own server speaks only that one, so that older viewers (Lichtblick, PlotJuggler, Foxglove
before 2025) could not connect to it).  On connection the server sends ``serverInfo`` (its
``metadata``: ``rate_hz``, the rows a second of the run's clock, ``every``, the cycles per row of a run)
and ``advertise`` (one channel per topic, JSON encoding, its JSON schema); the client sends
``subscribe`` / ``unsubscribe``; each message is a binary ``Message Data`` frame (opcode 0x01,
subscription id u32, log time u64 ns, the JSON payload).

A client that cannot keep up loses messages, and never slows anything: each client has a bounded
queue of :data:`BACKLOG` messages; a full queue drops its oldest (counted); the kernel buffers little
for it (:data:`SOCKET_BUFFER`), so what it gets when it catches up is recent.  The feed's pipe itself
drops rows when this process is behind (:mod:`.live_feed`).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import socket
import struct
import sys
import threading
import uuid
from collections.abc import Sequence

import numpy as np

from fivebar_hil.records.foxglove_topics import Topics

#: the subprotocols the server speaks (the same protocol under its two names), the first preferred
SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
#: messages a client's queue holds before its oldest are dropped
BACKLOG = 256
#: bytes the WebSocket layer buffers for a client before its sender waits (and the queue fills)
WRITE_LIMIT = 1 << 16
#: the kernel's send buffer of a client's socket (bytes): a slow client's backlog stays in its queue, where the
#: oldest messages are dropped, instead of megabytes of old messages in the kernel
SOCKET_BUFFER = 1 << 16
#: how long closing the connections may take at the end (s)
CLOSE_S = 1.0
#: the server's niceness: the run's loop and plant first when the CPUs are busy (rows it is late for are dropped)
NICE = 10
_DATA = struct.Struct("<BIQ")        # opcode 0x01, subscription id, log time (ns)


class _Client:
    def __init__(self, ws) -> None:
        self.ws = ws
        self.subs: dict[int, int] = {}                  # subscription id -> channel id
        self.queue: asyncio.Queue[bytes] = asyncio.Queue(BACKLOG)
        self.sent = 0
        self.dropped = 0

    def offer(self, frame: bytes) -> None:
        q = self.queue
        if q.full():
            q.get_nowait()
            self.dropped += 1
        q.put_nowait(frame)


class LiveServer:
    """Serves rows of ``columns`` (see the module docstring) to the clients connected."""

    def __init__(self, columns: Sequence[str], name: str, metadata: dict[str, str]):
        self.topics = Topics(columns)
        self.width = len(columns)
        self.name = name
        self.metadata = metadata
        self.channels = {i + 1: t for i, t in enumerate(self.topics.topics)}
        self._by_topic = {t.name: i for i, t in self.channels.items()}
        self.clients: set[_Client] = set()
        self.served = 0
        self.dropped = 0
        self.sent = 0
        self.rows = 0
        self.session = uuid.uuid4().hex

    def _server_info(self) -> str:
        return json.dumps({"op": "serverInfo", "name": self.name, "capabilities": [], "supportedEncodings": [],
                           "metadata": self.metadata, "sessionId": self.session})

    def _advertise(self) -> str:
        chans = [{"id": i, "topic": t.name, "encoding": "json", "schemaName": t.title,
                  "schema": json.dumps(t.schema()), "schemaEncoding": "jsonschema"} for i, t in self.channels.items()]
        return json.dumps({"op": "advertise", "channels": chans})

    async def handler(self, ws) -> None:
        sock = ws.transport.get_extra_info("socket") if getattr(ws, "transport", None) is not None else None
        if sock is not None:            # what a slow client has not taken waits in its queue, not in the kernel
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SOCKET_BUFFER)
            except OSError:
                pass
        client = _Client(ws)
        self.clients.add(client)
        self.served += 1
        sender = asyncio.create_task(self._send(client))
        try:
            await ws.send(self._server_info())
            await ws.send(self._advertise())
            async for text in ws:
                if isinstance(text, str):
                    self._request(client, text)
        except Exception:  # noqa: BLE001 - a client that goes away, or speaks nonsense, is only dropped
            pass
        finally:
            self.clients.discard(client)
            sender.cancel()
            self.sent += client.sent
            self.dropped += client.dropped

    def _request(self, client: _Client, text: str) -> None:
        try:
            msg = json.loads(text)
        except ValueError:
            return
        if not isinstance(msg, dict):
            return
        if msg.get("op") == "subscribe":
            for s in msg.get("subscriptions") or []:
                if isinstance(s, dict) and s.get("channelId") in self.channels and isinstance(s.get("id"), int):
                    client.subs[s["id"]] = s["channelId"]
        elif msg.get("op") == "unsubscribe":
            for sid in msg.get("subscriptionIds") or []:
                client.subs.pop(sid, None)

    async def _send(self, client: _Client) -> None:
        while True:
            frame = await client.queue.get()
            await client.ws.send(frame)
            client.sent += 1

    def feed(self, data: np.ndarray) -> None:
        """Rows (an (n, columns) array) to every subscribed client's queue."""
        for row in data.tolist():
            self.rows += 1
            if not self.clients:
                continue
            ns = self.topics.log_time_ns(row) or 0
            wanted = {c for cl in self.clients for c in cl.subs.values()}
            for topic, payload in self.topics.messages(row) if wanted else ():
                cid = self._by_topic[topic.name]
                if cid not in wanted:
                    continue
                for cl in self.clients:
                    for sid, ch in cl.subs.items():
                        if ch == cid:
                            cl.offer(_DATA.pack(1, sid, ns) + payload)

    def report(self) -> dict:
        pending = sum(c.sent for c in self.clients)
        return {"clients": self.served, "rows": self.rows, "messages_sent": self.sent + pending,
                "messages_dropped": self.dropped + sum(c.dropped for c in self.clients)}


def _reader(loop: asyncio.AbstractEventLoop, server: LiveServer, done: asyncio.Event) -> None:
    """Standard input's rows, handed to the server's event loop until the end of the input."""
    size = 8 * server.width
    rest = b""
    fd = sys.stdin.fileno()
    while True:
        try:
            chunk = os.read(fd, 1 << 16)
        except OSError:
            chunk = b""
        if not chunk:
            break
        rest += chunk
        n = len(rest) // size
        if n:
            rows = np.frombuffer(rest[:n * size], dtype="<f8").reshape(n, server.width)
            rest = rest[n * size:]
            loop.call_soon_threadsafe(server.feed, rows)
    loop.call_soon_threadsafe(done.set)


async def _serve(args: argparse.Namespace) -> dict:
    from websockets.asyncio.server import serve
    from websockets.typing import Subprotocol

    columns = args.columns.split(",")
    meta = {"rate_hz": f"{args.rate:g}", "columns": str(len(columns))}
    if args.every is not None:
        meta["every"] = str(args.every)
    server = LiveServer(columns, args.name, meta)
    try:
        ws_server = await serve(server.handler, args.host, args.port,
                                subprotocols=[Subprotocol(p) for p in SUBPROTOCOLS], compression=None,
                                write_limit=WRITE_LIMIT, max_size=1 << 16, close_timeout=CLOSE_S)
    except OSError as e:
        why = os.strerror(e.errno) if e.errno else str(e)
        print(f"error: cannot listen there: {why}", flush=True)
        raise SystemExit(2) from None
    sock = next(iter(ws_server.sockets))
    host, port = sock.getsockname()[:2]
    shown = f"[{host}]" if ":" in host else host
    _say(f"listening ws://{shown}:{port}")
    done = asyncio.Event()
    threading.Thread(target=_reader, args=(asyncio.get_running_loop(), server, done), daemon=True).start()
    await done.wait()
    for _ in range(50):                  # what the queues hold goes out first (at most 0.5 s)
        if not any(c.queue.qsize() for c in server.clients):
            break
        await asyncio.sleep(0.01)
    report = server.report()
    _say(json.dumps(report))             # before the connections close: a client that reads nothing may hold that
    ws_server.close()
    try:
        await asyncio.wait_for(ws_server.wait_closed(), CLOSE_S)
    except asyncio.TimeoutError:
        pass
    return report


def _say(line: str) -> None:
    try:
        print(line, flush=True)
    except BrokenPipeError:             # the run that started it is gone
        pass


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m fivebar_hil.records.live_server")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--rate", type=float, required=True)
    p.add_argument("--every", type=int, default=None)
    p.add_argument("--name", default="fivebar-hil")
    p.add_argument("--columns", required=True)
    args = p.parse_args(argv)
    try:
        os.nice(NICE)                   # behind the run's loop and its plant on a busy machine
    except OSError:
        pass
    asyncio.run(_serve(args))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
