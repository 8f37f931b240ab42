"""``LocalBus``: the python-can interface ``malc-local``, CAN buses between processes of one host.

Every bus opened on a channel is a node of it; each node sees every frame the others send, in
the one order all see (and its own too with ``receive_own_messages``), stamped with the time it
went on the bus. Nodes are connected pairwise by Unix SOCK_SEQPACKET sockets in a per-user
folder (``drivers.can.localbus.folder``); a node sends a frame to all others while it holds the
channel's lock, which is the bus: one frame on it at a time, as on the wire. A node that leaves
or dies does not disturb the others; a node that does not read loses frames once its queue is
full (``overruns``), and nobody waits for it.

A node opened with ``lockstep=True`` (``malc emulate`` in lockstep) acknowledges each frame when
it asks for the next one, having answered it by then; a frame sent by any other node waits for
those acknowledgements before ``send`` returns, so the answers are queued when it returns, as on
the in-process ``malc-emulator`` bus. LOCAL_BUS.md has the design, the wire format and limits.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import os
import select
import socket
import threading
import time
from typing import Any

import can
from can.bus import CanProtocol
from can.typechecking import AutoDetectedConfig

from drivers.can.localbus import wire
from drivers.can.localbus.folder import (
    ChannelFolder,
    channels,
    check_channel,
    flags_of,
    node_name,
    refused,
    runtime_folder,
)

INTERFACE = "malc-local"
DEFAULT_CHANNEL = "malc0"
BUFFER_BYTES = 1 << 20
"""Send buffer of each connection: about 2,700 frames queued towards one node before it loses
frames (a small frame costs about 768 bytes of the 2 MiB the kernel grants for this)."""
JOIN_TIMEOUT_S = 5.0
"""The longest a node waits for the bus to join or leave."""
BUS_WAIT_S = 5e-3
"""The longest a frame waits for another node's fan-out (microseconds, unless that node was
descheduled in it); then it goes out unsequenced rather than hold a real-time sender up."""
_SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))


class _Peer:
    """One connection: to another node, or (``loop``) from this node to itself."""

    __slots__ = ("sock", "fd", "pid", "name", "lockstep", "own", "loop", "sent", "acked",
                 "dropped", "received", "handled", "told")

    def __init__(self, sock: socket.socket, pid: int, name: str, lockstep: bool,
                 own: bool = False, loop: bool = False) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.pid = pid
        self.name = name
        self.lockstep = lockstep
        self.own = own  # it receives its own frames: it merges two connections
        self.loop = loop
        # Frames counted per connection (each is in order), for the acknowledgements:
        self.sent = 0  # frames given to it
        self.acked = 0  # of those, how many it acknowledged handled (it is a lockstep node)
        self.dropped = 0  # frames it could not be given since the last one it was
        self.received = 0  # frames it gave us
        self.handled = 0  # we are a lockstep node: of those, how many we returned (or dropped)
        self.told = 0  # ... and acknowledged


class LocalBus(can.BusABC):
    """A node of a ``malc-local`` channel (module docstring).

    Parameters
    ----------
    channel:
        The channel's name: 1-64 letters, digits, ``_``, ``.``, ``-`` (default ``malc0``).
    receive_own_messages:
        Also receive the frames this node sends (``is_rx`` False), in their place in the order.
    fd:
        CAN FD frames allowed (up to 64 bytes); without it they are refused on send and not
        received, as socketcan does.
    lockstep:
        This node acknowledges every frame when it next calls ``recv``; other nodes' ``send``
        waits for that (an emulator that answers in lockstep).
    lockstep_timeout:
        The longest ``send`` waits for a lockstep node's acknowledgement (s); then
        ``CanOperationError``.
    runtime_dir:
        The folder of the channels (default ``$XDG_RUNTIME_DIR/malc-can``, else
        ``<tmp>/malc-can-<uid>``), mode 0700.
    """

    def __init__(
        self,
        channel: Any = None,
        can_filters: Any = None,
        *,
        receive_own_messages: bool = False,
        fd: bool = False,
        lockstep: bool = False,
        lockstep_timeout: float = 10.0,
        runtime_dir: str | None = None,
        **kwargs: Any,
    ) -> None:
        try:
            name = check_channel(DEFAULT_CHANNEL if channel is None else channel)
        except ValueError as exc:
            raise can.CanInitializationError(str(exc)) from None
        self.channel_name = name
        self.receive_own_messages = bool(receive_own_messages)
        self.lockstep = bool(lockstep)
        self.lockstep_timeout = float(lockstep_timeout)
        self._fd_frames = bool(fd)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._lock = threading.Lock()  # the connections, the pending frames, the counters
        self._waiters = 0  # threads in epoll's wait: shutdown lets them out before closing
        self._waiting = threading.Condition()
        self._peers: dict[int, _Peer] = {}
        # What the hot paths look at instead of working it out per frame (``_reshape``): the
        # connections, whether there is one other node only (no order needed, no lock), and
        # that node's connection when frames come over it alone (``recv`` reads it directly).
        self._peer_list: tuple[_Peer, ...] = ()
        self._alone = True
        self._direct: _Peer | None = None
        # Frames read, in the bus's order: (seq, 0 or 1 if unsequenced: after frame seq,
        # arrival, message or None if not for us, the connection, its count on that one).
        self._pending: list[tuple[int, int, int, can.Message | None, _Peer, int]] = []
        self._order = itertools.count()
        self._top = 0  # the highest place read (a frame's number, or the one it goes after)
        self._confirmed = 0  # every frame up to it that this node gets has been read
        self._overruns = 0
        self._unsequenced = 0
        self._woken = False  # a wake message is on the loop connection
        self._closed = False
        self._folder = ChannelFolder(runtime_folder(runtime_dir), name)
        self._own = node_name(self.lockstep, self.receive_own_messages)
        self._epoll = select.epoll()
        rx, tx = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        for sock in (rx, tx):
            sock.setblocking(False)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, BUFFER_BYTES)
        self._loop_tx = tx
        self._loop = _Peer(rx, os.getpid(), self._own, False, loop=True)
        self._epoll.register(rx.fileno(), select.EPOLLIN)
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        self._members = -1
        try:
            self._join()
        except BaseException:
            self._close_sockets()
            self._folder.close(None, held=False)
            raise
        self.channel_info = f"malc-local channel {name!r}"
        super().__init__(channel=name, can_filters=can_filters, **kwargs)

    # -- joining and leaving ---------------------------------------------------------------------

    def _join(self) -> None:
        """Listen on our socket file, connect to every node already there (a file nobody listens
        on is a stale node's, removed), all while holding the bus, so no frame goes out half
        way through."""
        folder = self._folder
        folder.take(JOIN_TIMEOUT_S)
        try:
            self._listener.bind(os.fspath(folder.path / self._own))
            self._listener.listen(128)
            self._listener.setblocking(False)
            self._epoll.register(self._listener.fileno(), select.EPOLLIN)
            hello = wire.pack_hello(os.getpid(), self._own, self.lockstep,
                                    self.receive_own_messages)
            for name in folder.nodes():
                if name == self._own:
                    continue
                sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
                sock.settimeout(1.0)  # a listener with a full backlog: a node that never reads
                try:
                    sock.connect(os.fspath(folder.path / name))
                except OSError as exc:
                    sock.close()
                    if refused(exc):
                        folder.remove_stale(name)
                    continue
                sock.setblocking(False)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, BUFFER_BYTES)
                sock.send(hello)
                pid = int(name.split("-", 1)[0]) if name.split("-", 1)[0].isdigit() else 0
                self._add(_Peer(sock, pid, name, *flags_of(name)))
            folder.count_member()
            self._members = folder.members
        finally:
            folder.release()

    def _add(self, peer: _Peer) -> None:
        self._peers[peer.fd] = peer
        self._epoll.register(peer.fd, select.EPOLLIN)
        self._reshape()

    def _remove(self, peer: _Peer) -> None:
        if self._peers.pop(peer.fd, None) is not None:
            with contextlib.suppress(OSError, ValueError):
                self._epoll.unregister(peer.fd)
            peer.sock.close()
            self._reshape()

    def _reshape(self) -> None:
        """The connections changed (or a node said who it is): what the hot paths use."""
        self._peer_list = tuple(self._peers.values())
        own = self.receive_own_messages
        self._alone = len(self._peer_list) <= 1 and not own and not any(
            p.own for p in self._peer_list)
        self._direct = (self._peer_list[0] if len(self._peer_list) == 1 and not own
                        and not self.lockstep else None)

    def _admit(self) -> None:
        """Accept the nodes that connected since we last looked. Their hello (who they are:
        lockstep, receiving their own frames) is the first message on the connection, read in
        its turn; until then they are plain nodes."""
        self._members = self._folder.members
        while True:
            try:
                conn, _ = self._listener.accept()
            except OSError:
                break
            conn.setblocking(False)
            conn.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, BUFFER_BYTES)
            peer = _Peer(conn, 0, "?", False)
            self._add(peer)
            self._read(peer, False)  # its hello, there unless it is still joining

    def _check_members(self) -> None:
        """Let in the nodes that joined since we last looked (the count is in shared memory:
        reading it costs no system call)."""
        if self._folder.members != self._members:
            self._admit()

    def shutdown(self) -> None:
        """Leave the channel: the others see this node's connections close; its socket file,
        and the channel's folder if it was the last node, are removed."""
        if self._closed:
            return
        self._closed = True
        # A thread waiting in recv: woken, and out of epoll's wait before the descriptors
        # close (a closed descriptor's event is dropped, and closing an epoll descriptor does
        # not wake its waiter: it would wait for ever).
        with contextlib.suppress(OSError):
            self._loop_tx.send(wire.WAKE_MESSAGE, _SEND_FLAGS)
        with self._waiting:
            self._waiting.wait_for(lambda: self._waiters == 0, JOIN_TIMEOUT_S)
        with self._lock:
            with contextlib.suppress(OSError):
                self._tell_handled()
            held = True
            try:
                self._folder.take(JOIN_TIMEOUT_S)
            except can.CanOperationError:
                held = False  # leave anyway; the folder is left to the next node to join
            try:
                self._close_sockets()
            finally:
                self._folder.close(self._own, held=held)
        super().shutdown()

    def _close_sockets(self) -> None:
        for peer in list(self._peers.values()):
            self._remove(peer)
        for sock in (self._listener, self._loop.sock, self._loop_tx):
            sock.close()
        self._epoll.close()

    # -- sending ---------------------------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the bus: to every other node (and to this one with
        ``receive_own_messages``), stamped now. Never waits for a receiver (one whose queue is
        full loses the frame) and at most ``BUS_WAIT_S`` for another node's frame going out;
        when lockstep nodes are on the channel, it waits for their acknowledgements
        (``lockstep_timeout``). ``timeout`` is not needed: nothing else waits."""
        if self._closed:
            raise can.CanOperationError(f"malc-local: {self.channel_name}: the bus is shut down")
        data = bytes(msg.data)
        self._check_frame(msg, data)
        waiting: list[tuple[_Peer, int]] = []
        with self._lock:
            folder = self._folder
            # Two nodes need no common order (each sees only the other's frames, in the order
            # they were sent): no lock. With more, the frame takes the bus and its number in
            # the one order, unless another node has held the bus too long: then it goes out
            # unsequenced rather than wait (LOCAL_BUS.md, Order).
            if folder.members != self._members:
                self._admit()
            alone = self._alone
            sequenced = not alone and folder.try_take(BUS_WAIT_S)
            try:
                if sequenced:
                    seq = folder.next_sequence()
                else:
                    seq = folder.last_sequence
                    self._unsequenced += not alone
                message = wire.pack_frame(msg, data, seq, time.time(), sequenced)
                for peer in self._peer_list:
                    out = message
                    if peer.dropped:
                        out = wire.with_overruns(message, peer.dropped)
                    try:
                        peer.sock.send(out, _SEND_FLAGS)
                    except BlockingIOError:
                        peer.dropped += 1  # its queue is full: it loses this frame
                        continue
                    except OSError:
                        self._remove(peer)  # gone (closed, killed)
                        continue
                    peer.dropped = 0
                    peer.sent += 1
                    if peer.lockstep and not self.lockstep:
                        waiting.append((peer, peer.sent))
                if self.receive_own_messages:
                    with contextlib.suppress(BlockingIOError):
                        self._loop_tx.send(message, _SEND_FLAGS)
            finally:
                if sequenced:
                    folder.release()
        if waiting:
            self._wait_handled(waiting)

    def _check_frame(self, msg: can.Message, data: bytes) -> None:
        if msg.is_fd:
            if not self._fd_frames:
                raise can.CanOperationError(
                    f"malc-local: {self.channel_name}: a CAN FD frame on a bus opened without fd")
            if len(data) not in _FD_LENGTHS:
                raise ValueError(f"malc-local: a CAN FD frame cannot carry {len(data)} bytes")
        elif len(data) > 8:
            raise ValueError(f"malc-local: a classic CAN frame carries 8 bytes at most, "
                             f"not {len(data)}")
        if not 0 <= msg.arbitration_id < (1 << (29 if msg.is_extended_id else 11)):
            raise ValueError(f"malc-local: identifier 0x{msg.arbitration_id:X} out of range")

    def _wait_handled(self, waiting: list[tuple[_Peer, int]]) -> None:
        """Until every lockstep node in ``waiting`` acknowledged the frames it was given up to
        its count there (or left); what else comes meanwhile (their answers) is kept for
        ``recv``."""
        end = time.monotonic() + self.lockstep_timeout
        while True:
            with self._lock:
                self._pass()
                late = [p for p, count in waiting if p.acked < count and p.fd in self._peers]
                if not late:
                    if self._pending:
                        self._wake()
                    return
            remaining = end - time.monotonic()
            if remaining <= 0:
                names = ", ".join(f"{p.name} (pid {p.pid})" for p in late)
                raise can.CanOperationError(
                    f"malc-local: {self.channel_name}: lockstep node {names} did not handle a "
                    f"frame within {self.lockstep_timeout:g} s"
                )
            # Short waits: another thread of ours (a Notifier) may take the acknowledgement.
            with contextlib.suppress(OSError, ValueError):
                select.select([p.sock for p in late], [], [], min(remaining, 0.002))

    def _wake(self) -> None:
        """Make our descriptor readable while frames wait in ``_pending`` (asyncio, select)."""
        if not self._woken:
            with contextlib.suppress(BlockingIOError):
                self._loop_tx.send(wire.WAKE_MESSAGE, _SEND_FLAGS)
                self._woken = True

    # -- receiving -------------------------------------------------------------------------------

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._closed:
            raise can.CanOperationError(f"malc-local: {self.channel_name}: the bus is shut down")
        end = None if timeout is None else time.monotonic() + timeout
        if self.lockstep:
            with self._lock:
                self._tell_handled()
        while True:
            with self._lock:
                if self._closed:
                    raise can.CanOperationError(
                        f"malc-local: {self.channel_name}: the bus is shut down")
                msg, again = self._next()
                if msg is not None:
                    return msg, False
            if again:
                continue
            remaining = None if end is None else end - time.monotonic()
            if remaining is not None and remaining <= 0:
                return None, False
            with self._waiting:
                if self._closed:
                    continue  # shut down meanwhile: said at the top of the loop
                self._waiters += 1
            try:
                events = self._epoll.poll(-1 if remaining is None else remaining)
            except (OSError, ValueError) as exc:
                if self._closed:
                    raise can.CanOperationError(
                        f"malc-local: {self.channel_name}: the bus is shut down") from None
                raise can.CanOperationError(f"malc-local: {self.channel_name}: {exc}") from exc
            finally:
                with self._waiting:
                    self._waiters -= 1
                    self._waiting.notify_all()
            if any(fd == self._listener.fileno() for fd, _ in events):
                with self._lock:
                    self._admit()
            if not events:
                return None, False

    def _next(self) -> tuple[can.Message | None, bool]:
        """The next frame if one can be given now; else whether to look again at once (hold
        ``_lock``)."""
        direct = self._direct
        if direct is not None and not self._pending and not self._woken:
            if self._folder.members != self._members:
                self._admit()
                return None, True
            msg = self._read_direct(direct)
            if msg is not None:
                return msg, False
            return None, self._direct is not direct or bool(self._pending)
        msg = self._take()
        if msg is None:
            got = self._pass(one=True)
            msg = self._take()
            if msg is None:
                return None, bool(got)  # frames came that the next pass confirms
        if self._pending:
            self._wake()
        return msg, False

    def _take(self) -> can.Message | None:
        """The oldest frame read, if nothing older can still come."""
        while self._pending and self._pending[0][0] <= self._confirmed:
            _, _, _, msg, source, count = heapq.heappop(self._pending)
            if source.handled < count:
                source.handled = count
            if msg is not None:
                return msg
        return None

    def _tell_handled(self) -> None:
        """A lockstep node asks for the next frame: the ones it was given are handled."""
        if not self.lockstep:
            return
        for peer in list(self._peers.values()):
            if peer.handled > peer.told and not peer.loop:
                try:
                    peer.sock.send(wire.pack_ack(peer.handled), _SEND_FLAGS)
                    peer.told = peer.handled
                except BlockingIOError:
                    pass  # its queue is full; the next acknowledgement covers this one
                except OSError:
                    self._remove(peer)

    def _pass(self, one: bool = False) -> int:
        """Read what every connection has (``one``: a single frame when only one connection
        carries frames); how many frames.

        The order: a node sends a frame to everyone before the next frame can go out, so once
        a frame is read every earlier one is in its connection's queue; so everything read
        before a pass over all connections began is complete after it (``_confirmed``).
        """
        self._check_members()
        before = self._top
        sources = len(self._peers) + (1 if self.receive_own_messages else 0)
        got = 0
        for peer in list(self._peers.values()):
            got += self._read(peer, one and sources == 1)
        if self.receive_own_messages or self._woken:
            got += self._read(self._loop, False)
        self._check_members()
        if sources == 1 and len(self._peers) + (1 if self.receive_own_messages else 0) == 1:
            self._confirmed = self._top  # one connection: its order is the bus's
        elif before > self._confirmed:
            self._confirmed = before
        return got

    def _read(self, peer: _Peer, one: bool) -> int:
        got = 0
        recv = peer.sock.recv
        while True:
            try:
                message = recv(wire.MAX_MESSAGE)
            except BlockingIOError:
                return got
            except OSError:
                self._remove(peer)
                return got
            if not message:
                self._remove(peer)  # the node left (or its process died)
                return got
            kind = message[0]
            if kind == wire.FRAME:
                try:
                    msg, seq, sequenced, overruns = wire.unpack_frame(
                        message, self.channel_name, is_rx=not peer.loop)
                except ValueError:
                    continue
                peer.received += 1
                self._overruns += overruns
                if seq > self._top:
                    self._top = seq
                keep = msg if self._fd_frames or not msg.is_fd else None  # as socketcan
                # An unsequenced frame (sent without the bus) goes right after the frame whose
                # number it carries, the last placed when it went out.
                heapq.heappush(self._pending, (seq, 0 if sequenced else 1, next(self._order),
                                               keep, peer, peer.received))
                got += 1
                if one:
                    return got
            elif kind == wire.ACK:
                peer.acked = max(peer.acked, wire.unpack_ack(message))
            elif kind == wire.HELLO:
                if not self._hello(peer, message):
                    return got
            elif kind == wire.WAKE:
                self._woken = False

    def _hello(self, peer: _Peer, message: bytes) -> bool:
        """Who the node at the other end is; False (and the connection closed) if it is not a
        node of this version."""
        try:
            peer.pid, peer.name, peer.lockstep, peer.own = wire.unpack_hello(message)
        except ValueError:
            self._remove(peer)
            return False
        self._reshape()
        return True

    def _read_direct(self, peer: _Peer) -> can.Message | None:
        """The next frame of the one connection frames come over (``_direct``), if one is
        there: no merging, so no pending list."""
        recv = peer.sock.recv
        while True:
            try:
                message = recv(wire.MAX_MESSAGE)
            except BlockingIOError:
                return None
            except OSError:
                self._remove(peer)
                return None
            if not message:
                self._remove(peer)
                return None
            kind = message[0]
            if kind == wire.FRAME:
                try:
                    msg, seq, _, overruns = wire.unpack_frame(message, self.channel_name)
                except ValueError:
                    continue
                peer.received += 1
                self._overruns += overruns
                if seq > self._top:
                    self._top = seq
                if msg.is_fd and not self._fd_frames:
                    continue
                self._confirmed = self._top
                return msg
            if kind == wire.ACK:
                peer.acked = max(peer.acked, wire.unpack_ack(message))
            elif kind == wire.HELLO and not self._hello(peer, message):
                return None
            if self._direct is not peer:
                return None  # it said it receives its own frames: merging from now on

    # -- what python-can asks of an interface ----------------------------------------------------

    def fileno(self) -> int:
        """Readable while ``recv`` has a frame, and once when a node joins (an epoll
        descriptor over the connections); ``recv(0)`` until None before waiting on it."""
        return self._epoll.fileno()

    @property
    def unsequenced(self) -> int:
        """Frames this node sent without a place in the one order (another node held the
        bus longer than ``BUS_WAIT_S``: three or more nodes only)."""
        return self._unsequenced

    @property
    def overruns(self) -> int:
        """Frames this node lost because its queue was full when they went out."""
        return self._overruns

    @property
    def nodes(self) -> tuple[tuple[int, str, bool], ...]:
        """The other nodes connected now: ``(pid, socket file, lockstep)`` each."""
        with self._lock:
            return tuple((p.pid, p.name, p.lockstep) for p in self._peers.values())

    @property
    def folder(self) -> str:
        """The channel's folder (its lock and the nodes' sockets)."""
        return os.fspath(self._folder.path)

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        """The channels with nodes on them now, in the default folder."""
        try:
            root = runtime_folder()
        except can.CanError:
            return []
        return [{"interface": INTERFACE, "channel": name} for name in channels(root)]
