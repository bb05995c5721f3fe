"""``local``: a python-can bus between the processes of one machine (Unix datagram sockets).

python-can's ``virtual`` bus joins the threads of one process; ``udp_multicast``
joins processes through the IP stack and puts every frame on a multicast group
(on a machine with a network, the LAN's).  This bus joins processes of one user on
one machine and nothing else: the channel is a directory, each bus handle listens
on one ``AF_UNIX`` sequenced-packet socket in it and is connected to every other
handle there; a frame is one packet sent on each connection.  No frame can leave
the machine; no privileges are needed.  (Connected sockets, because an
unconnected Unix datagram socket queues only ``net.unix.max_dgram_qlen``
datagrams, 10 by default: one SYNC's answers.)

    fivebar-hil plant -i local -c /tmp/fivebar-bus &
    fivebar-hil run -i local -c /tmp/fivebar-bus

The interface is registered with python-can (entry point ``can.interface``:
``local``), so ``can.Bus(interface="local", channel=DIR)`` and every command's
``-i local -c DIR`` open it.

Like a CAN bus (and unlike a network) it has no arbitration and no bit time:
frames arrive in the order each sender sent them; between senders, in the order
the kernel delivers them.  A new handle connects to the handles whose sockets
are in the directory; they accept it when they next receive or send.  A socket
whose process has gone is removed when a connection to it is refused.  A
member that does not read loses frames once its queue is full (an overrun, as
on CAN): the senders do not wait for it.

Reception timestamps are the sender's ``time.time()`` when it sent the frame (s), carried in the
packet: the time the frame was on the "wire", as a CAN adapter's hardware timestamp has it, whenever the
receiver gets round to reading it (a packet without it is stamped when it is taken off the socket).
Frames are classic CAN or CAN FD (up to 64 data bytes).

A handle opened with ``receive=False`` only sends (a SYNC producer): it listens on no socket, tells
every member it connects to not to send to it, and connects to members that join later when it next sends.
"""
from __future__ import annotations

import errno
import os
import select
import socket
import struct
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Any

import can

#: the most packets taken off one member's connection in one go (a member's backlog, sorted with the others')
BATCH = 256
#: socket buffer sizes asked for (bytes; the kernel caps them at net.core.wmem_max / rmem_max)
BUFFER_BYTES = 1 << 20

_HEAD = struct.Struct("<IBB")       # arbitration id, flags, data length
_STAMP = struct.Struct("<d")        # after the data: the sender's time.time() (s)
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI = (1 << i for i in range(6))
#: a control packet, not a frame: "do not send to me" (a handle opened with receive=False)
_MUTE = 1 << 7
_MUTE_PACKET = _HEAD.pack(0, _MUTE, 0)
_SUFFIX = ".canbus"


def encode(msg: can.Message, sent: float | None = None) -> bytes:
    """One frame as a datagram: id (uint32), flags, length, data; then ``sent`` (the sender's time.time(), s)
    when given."""
    flags = ((_EXTENDED if msg.is_extended_id else 0) | (_REMOTE if msg.is_remote_frame else 0)
             | (_ERROR if msg.is_error_frame else 0) | (_FD if msg.is_fd else 0)
             | (_BRS if msg.bitrate_switch else 0) | (_ESI if msg.error_state_indicator else 0))
    data = bytes(msg.data or b"")
    n = msg.dlc if msg.is_remote_frame else len(data)
    if len(data) > 64 or n > 64:
        raise can.CanOperationError(f"local bus: {len(data)} data bytes: at most 64")
    packet = _HEAD.pack(msg.arbitration_id, flags, n) + (b"" if msg.is_remote_frame else data)
    return packet if sent is None else packet + _STAMP.pack(sent)


def decode(datagram: bytes, timestamp: float, channel: str) -> can.Message | None:
    """The frame of a datagram, or None for a datagram that is not one (wrong size or flags); its timestamp
    the sender's when the datagram carries it, else ``timestamp``."""
    if len(datagram) < _HEAD.size:
        return None
    can_id, flags, n = _HEAD.unpack_from(datagram)
    data = datagram[_HEAD.size:]
    remote = bool(flags & _REMOTE)
    expected = 0 if remote else n
    if len(data) == expected + _STAMP.size:
        timestamp = _STAMP.unpack_from(data, expected)[0]
        data = data[:expected]
    if flags >> 6 or n > 64 or len(data) != expected:
        return None
    extended = bool(flags & _EXTENDED)
    if can_id >= (1 << 29 if extended else 1 << 11):
        return None
    return can.Message(timestamp=timestamp, arbitration_id=can_id, is_extended_id=extended,
                       is_remote_frame=remote, is_error_frame=bool(flags & _ERROR), is_fd=bool(flags & _FD),
                       bitrate_switch=bool(flags & _BRS), error_state_indicator=bool(flags & _ESI),
                       dlc=n, data=None if remote else data, channel=channel, is_rx=True)


class LocalBus(can.BusABC):
    """A handle on the local bus ``channel`` (a directory; created with mode 0700 if missing).

    ``receive_own_messages``: this handle also receives the frames it sends (as
    SocketCAN's option).  Packets that are not valid CAN frames are dropped and
    counted in :attr:`dropped`.  Linux (sequenced-packet Unix sockets).
    """

    def __init__(self, channel: Any = None, receive_own_messages: bool = False, receive: bool = True, **kwargs: Any):
        if not channel:
            raise can.CanInitializationError("local bus: the channel is a directory, e.g. -c /tmp/fivebar-bus")
        self.directory = Path(str(channel))
        try:
            self.directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as e:
            raise can.CanInitializationError(f"local bus: cannot create the directory {self.directory}: "
                                             f"{e.strerror}") from None
        if not self.directory.is_dir():
            raise can.CanInitializationError(f"local bus: {self.directory} is not a directory")
        self.path = str(self.directory / f"{os.getpid()}-{uuid.uuid4().hex[:8]}{_SUFFIX}")
        if len(os.fsencode(self.path)) >= 108:
            raise can.CanInitializationError(f"local bus: the directory {self.directory} has too long a path "
                                             "for a Unix socket (keep it under about 80 characters)")
        self.receive = bool(receive)
        listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        if self.receive:
            try:
                listener.bind(self.path)
                listener.listen(64)
            except OSError as e:
                listener.close()
                raise can.CanInitializationError(f"local bus: cannot listen on a socket in {self.directory}: "
                                                 f"{e.strerror}") from None
        listener.setblocking(False)
        self._listener = listener
        self.receive_own_messages = bool(receive_own_messages)
        self.channel_info = f"local bus {self.directory}"
        self._channel = str(channel)
        self._peers: dict[int, socket.socket] = {}
        self._muted: set[int] = set()          # members that only send (receive=False): not sent to
        self._connected: set[str] = set()       # the members' socket names this handle connected to
        self._dir_mtime = 0.0
        self._pending: deque[can.Message] = deque()      # received (and own) frames not yet returned
        self._lock = threading.RLock()          # senders of several threads; members added and dropped
        self._listen_poll = select.poll()       # new members, looked for at every send
        if self.receive:
            self._listen_poll.register(listener.fileno(), select.POLLIN)
        self._closed = False
        #: packets received that were not CAN frames
        self.dropped = 0
        #: frames a member did not get because its receive queue was full
        self.overruns = 0
        self._connect_all()
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, **kwargs)

    # -- members
    def _add(self, sock: socket.socket) -> None:
        with self._lock:
            self._add_locked(sock)

    def _add_locked(self, sock: socket.socket) -> None:
        for opt in (socket.SO_SNDBUF, socket.SO_RCVBUF):
            try:
                sock.setsockopt(socket.SOL_SOCKET, opt, BUFFER_BYTES)
            except OSError:
                pass
        sock.setblocking(False)
        self._peers[sock.fileno()] = sock

    def _drop(self, fd: int) -> None:
        with self._lock:
            self._muted.discard(fd)
            sock = self._peers.pop(fd, None)
            if sock is not None:
                sock.close()

    def _connect_all(self) -> None:
        own = os.path.basename(self.path)
        try:
            self._dir_mtime = os.stat(self.directory).st_mtime
            names = sorted(os.listdir(self.directory))
        except OSError:
            names = []
        for name in names:
            if not name.endswith(_SUFFIX) or name == own or name in self._connected:
                continue
            path = str(self.directory / name)
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            try:
                sock.connect(path)
            except OSError as e:
                sock.close()
                if e.errno in (errno.ECONNREFUSED, errno.ENOENT):
                    try:
                        os.unlink(path)         # nobody listens: its process has ended
                    except OSError:
                        pass
                continue
            if not self.receive:
                try:
                    sock.send(_MUTE_PACKET)
                except OSError:
                    sock.close()
                    continue
            self._connected.add(name)
            self._add(sock)

    def _new_members(self) -> None:
        """A handle that only sends: connect to the members that joined since (the directory changed)."""
        try:
            mtime = os.stat(self.directory).st_mtime
        except OSError:
            return
        if mtime != self._dir_mtime:
            self._connect_all()

    def _accept(self) -> None:
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            self._add(sock)

    @property
    def members(self) -> int:
        """The other handles this one is connected to."""
        return len(self._peers)

    # -- python-can
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send ``msg`` to every member.

        A member whose receive queue is full does not stop the others (as on CAN,
        where a receiver that does not read loses frames): without ``timeout`` the
        frame is lost for that member and counted in :attr:`overruns`; with
        ``timeout`` > 0 the send waits up to that long, then raises
        :class:`can.CanOperationError`.
        """
        if self._closed:
            raise can.CanOperationError("local bus: the bus is shut down")
        packet = encode(msg, time.time())
        with self._lock:
            if not self.receive:
                self._new_members()
            self._send_locked(packet, timeout)
        if self.receive_own_messages:
            own = decode(packet, time.time(), self._channel)
            if own is not None:
                own.is_rx = False
                self._pending.append(own)

    def _send_locked(self, packet: bytes, timeout: float | None) -> None:
        if self._listen_poll.poll(0):
            self._accept()
        muted = self._muted
        for fd, sock in list(self._peers.items()):
            if fd in muted:
                continue
            try:
                sock.send(packet)
                continue
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(fd)                  # the member has gone
                continue
            if not timeout:
                self.overruns += 1
                continue
            end = time.monotonic() + timeout
            while True:
                left = end - time.monotonic()
                if left <= 0:
                    raise can.CanOperationError(f"local bus {self.directory}: a member does not read its "
                                                f"frames (its queue is full for {timeout:g} s)")
                select.select([], [sock], [], left)
                try:
                    sock.send(packet)
                    break
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError:
                    self._drop(fd)
                    break

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """python-can's receive: the next pending frame, waiting up to ``timeout`` s (None: as long as it takes)
        for the members' packets; (None, False) when none came."""
        if self._closed:
            raise can.CanOperationError("local bus: the bus is shut down")
        pending = self._pending
        if pending:
            return pending.popleft(), False
        end = None if timeout is None else time.monotonic() + timeout
        listener = self._listener
        while True:
            # select, not poll: a timeout in microseconds (poll's are whole milliseconds)
            left = None if end is None else max(0.0, end - time.monotonic())
            try:
                ready, _, _ = select.select([listener, *self._peers.values()], [], [], left)
            except (ValueError, OSError):       # a member dropped by another thread meanwhile
                if self._closed:
                    return None, False
                continue
            self._take(ready)
            if pending:
                return pending.popleft(), False
            if end is not None and time.monotonic() >= end:
                return None, False

    def _take(self, ready: list) -> None:
        """The packets queued on each ready member (up to BATCH each) into the pending frames, in the order
        their senders sent them (their time stamps: as on a bus, where frames of different senders reach every
        node in the order they were on the wire, also when this member reads late); new members accepted when the
        listening socket is ready."""
        pending = self._pending
        before = len(pending)
        for sock in ready:
            if sock is self._listener:
                self._accept()
            else:
                self._read_member(sock)
        if len(pending) - before > 1:
            batch = sorted((pending.pop() for _ in range(len(pending) - before)), key=lambda m: m.timestamp)
            pending.extend(batch)

    def _read_member(self, sock: socket.socket) -> None:
        """Take the packets queued on member ``sock`` (at most :data:`BATCH`): a frame goes to the pending frames, a
        packet that is none is counted in :attr:`dropped`; a member that has closed its end or failed is dropped.

        All of them, not one: a member read late (its reader was busy) has a backlog on every connection, and only
        the whole backlog sorted by the senders' stamps puts a SYNC after the answers to the SYNC before it."""
        fd = sock.fileno()
        if fd < 0 or self._peers.get(fd) is not sock:
            return
        for _ in range(BATCH):
            try:
                packet = sock.recv(128)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(fd)
                return
            if not packet:                    # the member has closed its end
                self._drop(fd)
                return
            if packet == _MUTE_PACKET:        # a member that only sends
                self._muted.add(fd)
                continue
            msg = decode(packet, time.time(), self._channel)
            if msg is None:
                self.dropped += 1
            else:
                self._pending.append(msg)

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self.receive:
            try:
                os.unlink(self.path)
            except OSError:
                pass
        for fd in list(self._peers):
            self._drop(fd)
        self._listener.close()
        super().shutdown()

    @staticmethod
    def _detect_available_configs() -> list:
        return []                       # a channel is any directory: nothing to detect
