"""Helpers of the master-side fault tests: `fivebar-hil run` in this process with a second handle on its bus.

The embedded plant's virtual channel is named by ``run --embedded-channel`` (:data:`EMBEDDED_CHANNEL`); a
:class:`BusAgent` opens its own handle on that channel first, sees every frame of the run
and can put frames on it (an EMCY, error frames) after a given number of SYNCs -- the run
clock of the fault specs: SYNC n (1-based, start-up SYNCs included) at ``(n - 1) * P``.

The runs use the packaged ``fivebar_classic`` robot (the classic PDO layout; the default
compact layout has its own fault tests in ``test_compact_layout.py``).
The run's ``can.log`` is read back with python-can's ``LogReader`` and decoded here from
the CiA 301/402 classic layout, written out independently of ``drivers/``: drive RPDO1
(0x200 + n) = controlword u16, target torque i16 (per-mille of rated torque); drive TPDO1
(0x180 + n) = statusword u16, position i32, torque actual i16.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import struct
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import can

from fivebar_hil.cli import main

SYNC = 0x080
EMCY = 0x080
TPDO1 = 0x180
RPDO1 = 0x200
HEARTBEAT = 0x700
SDO_TX = 0x580
CW_QUICK_STOP = 0x0002
CW_DISABLE_VOLTAGE = 0x0000
DRIVES = (1, 2, 3)
#: the embedded plant's channel of the runs of ``run_cli`` (None: a fresh one; a test's fixture names it to put
#: a BusAgent on it: ``run --embedded-channel``)
EMBEDDED_CHANNEL: str | None = None

# CiA 402 statusword patterns (mask, value)
_STATES = {"SWITCH ON DISABLED": (0x4F, 0x40), "READY TO SWITCH ON": (0x6F, 0x21), "SWITCHED ON": (0x6F, 0x23),
           "OPERATION ENABLED": (0x6F, 0x27), "QUICK STOP ACTIVE": (0x6F, 0x07), "FAULT": (0x4F, 0x08),
           "FAULT REACTION ACTIVE": (0x4F, 0x0F), "NOT READY TO SWITCH ON": (0x4F, 0x00)}


def state_of(sw: int) -> str:
    for name, (mask, value) in _STATES.items():
        if sw & mask == value:
            return name
    return f"0x{sw:04X}"


def fresh_channel() -> str:
    return f"master-faults-{uuid.uuid4().hex[:8]}"


class BusAgent:
    """A second bus handle on the run's virtual channel.

    ``at(n_sync, action)``: ``action(bus)`` runs in a thread of its own once the n-th SYNC
    was seen (so it may block, e.g. on an SDO transfer).
    """

    def __init__(self, channel: str):
        self.channel = channel
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.syncs = 0
        self._actions: list[tuple[int, Callable[[can.BusABC], None]]] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.errors: list[BaseException] = []
        self._rx = threading.Thread(target=self._receive, daemon=True)
        self._rx.start()

    def at(self, n_sync: int, action: Callable[[can.BusABC], None]) -> None:
        self._actions.append((n_sync, action))

    def _receive(self) -> None:
        while not self._stop.is_set():
            msg = self.bus.recv(0.05)
            if msg is None or msg.arbitration_id != SYNC or msg.is_error_frame or msg.is_extended_id \
                    or msg.is_remote_frame or len(msg.data) > 1:
                continue
            self.syncs += 1
            for _, action in [a for a in self._actions if a[0] == self.syncs]:
                t = threading.Thread(target=self._run, args=(action,), daemon=True)
                self._threads.append(t)
                t.start()

    def _run(self, action) -> None:
        try:
            action(self.bus)
        except BaseException as e:  # noqa: BLE001 - reported by the test
            self.errors.append(e)

    def close(self) -> None:
        self._stop.set()
        self._rx.join(2.0)
        for t in self._threads:
            t.join(10.0)
        self.bus.shutdown()


def run_cli(log_dir: Path, *args: str) -> tuple[int, dict, str]:
    """``fivebar-hil run --json --no-plots`` in this process: (exit status, summary, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    if "--config" not in args:
        args = ("--config", "fivebar_classic", *args)
    if EMBEDDED_CHANNEL is not None:
        args = ("--embedded-channel", EMBEDDED_CHANNEL, *args)
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["run", "--log-dir", str(log_dir), "--json", "--no-plots", *args])
    lines = out.getvalue().strip().splitlines()
    summary = json.loads(lines[-1]) if lines else {}
    return rc, summary, err.getvalue()


def hook_session(monkeypatch, setup: Callable | None = None, at_cycle: int | None = None,
                 action: Callable | None = None) -> None:
    """Make `fivebar-hil run` build a session on which ``setup(session)`` runs after its construction and
    ``action(session)`` once the loop reached cycle ``at_cycle`` (a multiple of 50: the status callback)."""
    import fivebar_hil.runners.session as run_cmd  # `run` takes its Session from there when it runs

    base = run_cmd.Session

    class Hooked(base):  # type: ignore[misc, valid-type]
        def __init__(self, opts, status=None, **kw):
            done: list[int] = []

            def st(k, t, misses, tip):
                if status is not None:
                    status(k, t, misses, tip)
                if action is not None and not done and k >= at_cycle:
                    done.append(k)
                    action(self)

            super().__init__(opts, status=st, **kw)
            if setup is not None:
                setup(self)

    monkeypatch.setattr(run_cmd, "Session", Hooked)


# ------------------------------------------------------------------ the trace
def read_trace(log_dir: Path) -> list[can.Message]:
    return list(can.LogReader(str(Path(log_dir) / "can.log")))


def data_frame(m: can.Message, cob: int) -> bool:
    return (m.arbitration_id == cob and not m.is_extended_id and not m.is_remote_frame
            and not m.is_error_frame)


def is_sync(m: can.Message) -> bool:
    return data_frame(m, SYNC) and len(m.data) <= 1


def rpdo(m: can.Message) -> tuple[int, int, int] | None:
    """(node, controlword, torque per-mille) of a drive RPDO1, else None."""
    for n in DRIVES:
        if data_frame(m, RPDO1 + n) and len(m.data) == 4:
            cw, tq = struct.unpack("<Hh", bytes(m.data))
            return n, cw, tq
    return None


def tpdo1(m: can.Message) -> tuple[int, int, int, int] | None:
    """(node, statusword, position, torque actual per-mille) of a drive TPDO1, else None."""
    for n in DRIVES:
        if data_frame(m, TPDO1 + n) and len(m.data) == 8:
            sw, pos, tq = struct.unpack("<Hih", bytes(m.data))
            return n, sw, pos, tq
    return None


@dataclass
class StopTrace:
    """The safe stop as the trace shows it."""

    first_qs: int               # index of the first RPDO with controlword 0x0002
    syncs_before: list[int]     # indices of the SYNCs before it
    syncs_after: int            # SYNCs after the first quick-stop RPDO until every drive shows SWITCH ON DISABLED
    ramp: int                   # R: SYNCs the drives' quick-stop ramp needs from the torque at the stop
    torques_after: set          # target torques of every RPDO from the first quick stop on
    controlwords_after: dict    # node -> controlwords sent from the first quick stop on
    last_states: dict           # node -> last statusword state in the trace


def stop_trace(msgs: list[can.Message], step_permille: int, answering=DRIVES) -> StopTrace:
    first = next(i for i, m in enumerate(msgs) if (r := rpdo(m)) is not None and r[1] == CW_QUICK_STOP)
    syncs_before = [i for i in range(first) if is_sync(msgs[i])]
    last_torque: dict[int, int] = {}
    for m in msgs[:first]:
        t = tpdo1(m)
        if t is not None:
            last_torque[t[0]] = t[3]
    ramp = max(max(1, math.ceil(abs(last_torque.get(n, 0)) / step_permille)) for n in answering)
    torques, cws = set(), {n: [] for n in DRIVES}
    syncs, done_at, sent_off = 0, None, set()
    states = {}
    for m in msgs[first:]:
        if is_sync(m):
            syncs += 1
            continue
        r = rpdo(m)
        if r is not None:
            torques.add(r[2])
            cws[r[0]].append(r[1])
            if r[1] == CW_DISABLE_VOLTAGE:
                sent_off.add(r[0])
            continue
        t = tpdo1(m)
        if t is not None:
            states[t[0]] = state_of(t[1])
            if done_at is None and all(states.get(n) == "SWITCH ON DISABLED" for n in answering) \
                    and set(answering) <= sent_off:
                done_at = syncs
    return StopTrace(first, syncs_before, done_at if done_at is not None else -1, ramp, torques, cws, states)


def syncs_between(msgs: list[can.Message], i0: int, i1: int) -> int:
    return sum(1 for m in msgs[i0 + 1:i1] if is_sync(m))


# ------------------------------------------------------------------ random traffic
def storm_frames(rng, cfg):
    """Random frames for a storm at the master: 11-bit and 29-bit identifiers, any length and data, RTR --
    but not the frames a CANopen device or master is right to believe or to act on (CAN has no sender
    authentication, so a forged valid frame would be obeyed; that is not what a storm tests):

    * a TPDO of the right length on a drive's or the gauge's TPDO COB-ID (the master would take it for
      the device's feedback);
    * any data frame on a drive's RPDO COB-ID (the right length is a forged command; a wrong length is
      answered with EMCY 0x8210 by the drive, and an EMCY stops the run, as it must), on the SYNC COB-ID
      (a SYNC, or EMCY 0x8240 for a wrong length) or on the devices' EMCY COB-IDs (an EMCY of any length
      stops the run);
    * a 1-byte frame on a device's or the master's heartbeat COB-ID, a 2-byte NMT command, an 8-byte
      SDO request to a device or response from one;
    * error frames (10 within 1 s stop the run, by design).

    Everything else is drawn: random IDs with wrong lengths on the TPDO COB-IDs, RTR frames on every ID
    (the RPDO, TPDO and SYNC COB-IDs too), 29-bit frames whose number equals a COB-ID.
    """
    from drivers.objects import drive_rpdos, drive_tpdos, gauge_tpdos

    drives = [d.node_id for d in cfg.drives[:cfg.n_joints]]
    nodes = drives + [cfg.gauge.node_id]
    tpdo_len = {}
    for n in drives:
        for spec in drive_tpdos(n):
            tpdo_len[spec.cob_id] = spec.dlc
    for spec in gauge_tpdos(cfg.gauge.node_id):
        tpdo_len[spec.cob_id] = spec.dlc
    rpdo_ids = {spec.cob_id for n in drives for spec in drive_rpdos(n, cfg.bus.shared_rpdo, n_drives=cfg.n_joints)}
    never = rpdo_ids | {SYNC} | {EMCY + n for n in nodes}
    heartbeat = {HEARTBEAT + n for n in nodes} | {HEARTBEAT + cfg.bus.master_node_id}
    sdo = {0x600 + n for n in nodes} | {SDO_TX + n for n in nodes}
    hot = sorted(tpdo_len) + sorted(rpdo_ids) + [SYNC]

    def believed(cob: int, n: int) -> bool:
        return (cob in never or tpdo_len.get(cob) == n or (cob in heartbeat and n == 1)
                or (cob == 0 and n == 2) or (cob in sdo and n == 8))

    while True:
        u = rng.random()
        n = rng.randrange(9)
        data = bytes(rng.randrange(256) for _ in range(n))
        if u < 0.15:
            cob = rng.choice(hot) if rng.random() < 0.5 else rng.randrange(1 << 29)
            yield can.Message(arbitration_id=cob, is_extended_id=True, data=data)
        elif u < 0.30:
            cob = rng.choice(hot) if rng.random() < 0.5 else rng.randrange(0x800)
            yield can.Message(arbitration_id=cob, is_extended_id=False, is_remote_frame=True, dlc=n)
        else:
            cob = rng.choice(sorted(tpdo_len)) if u < 0.45 else rng.randrange(0x800)
            if not believed(cob, n):
                yield can.Message(arbitration_id=cob, is_extended_id=False, data=data)
