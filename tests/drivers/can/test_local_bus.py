"""The ``malc-local`` python-can interface: CAN bus semantics between processes, through
python-can's own API (``can.Bus``, ``Notifier``, ``BufferedReader``, ``AsyncBufferedReader``,
``can.Logger`` and ``can.LogReader``) and python-can's own programs (``python -m can.logger``,
``python -m can.player``) in processes of their own.

Every test has its own channel (and, where it looks at files, its own runtime folder), and
stops the processes it starts by their PID.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import select
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from drivers.can.localbus import LocalBus


@pytest.fixture
def channel() -> str:
    return f"t-{uuid.uuid4().hex[:12]}"


@pytest.fixture
def folder() -> Iterator[Path]:
    """A private runtime folder with a short path (socket addresses hold 107 bytes)."""
    path = Path(tempfile.mkdtemp(prefix="mcl-"))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def frame(arbitration_id: int, data: bytes = b"", **kwargs) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data,
                       **{"is_extended_id": False, **kwargs})


def drain(bus: can.BusABC, timeout: float = 0.2) -> list[can.Message]:
    """Every frame until none came for ``timeout``."""
    got = []
    while (msg := bus.recv(timeout)) is not None:
        got.append(msg)
    return got


@contextlib.contextmanager
def process(code: str, *args: str, env: dict | None = None) -> Iterator[subprocess.Popen]:
    """``python -c code args`` with pipes. At the end its stdin is closed so it can leave the
    bus as a node does (a killed one leaves its socket file for the next node to remove), and
    it is killed (by its PID) if it has not ended 30 s later."""
    proc = subprocess.Popen(
        [sys.executable, "-u", "-c", code, *args], stdin=subprocess.PIPE,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, **(env or {})},
    )
    try:
        yield proc
    finally:
        with contextlib.suppress(OSError):
            proc.stdin.close()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)


def wait_for_nodes(bus: LocalBus, count: int, timeout: float = 60.0) -> None:
    """Until ``count`` other nodes are connected to ``bus`` (a process that joined)."""
    end = time.monotonic() + timeout
    while len(bus.nodes) < count:
        assert time.monotonic() < end, bus.nodes
        bus.recv(0.05)  # connections from new nodes are taken while receiving (or sending)


SENDER = """
import sys, time, can
bus = can.Bus(interface="malc-local", channel=sys.argv[1])
print("ready", flush=True)
sys.stdin.readline()
unsequenced = []
for i in range(int(sys.argv[3])):
    time.sleep(0.0002)  # the three senders' frames interleave
    before = bus.unsequenced
    bus.send(can.Message(arbitration_id=int(sys.argv[2]), data=i.to_bytes(2, "little"),
                         is_extended_id=False))
    if bus.unsequenced > before:
        unsequenced.append(i)
print("done", *unsequenced, flush=True)
sys.stdin.readline()
bus.shutdown()
"""
"""Sends argv[3] frames on id argv[2] when told, then says ``done`` and which of them went out
unsequenced (another sender held the bus over 5 ms: a loaded host)."""


# -- one bus, several nodes ----------------------------------------------------------------------


def test_python_can_opens_it_by_name_and_each_node_gets_every_frame_but_its_own(channel):
    a, b, c = (can.Bus(interface="malc-local", channel=channel) for _ in range(3))
    try:
        assert isinstance(a, LocalBus) and a.protocol == can.CanProtocol.CAN_20
        before = time.time()
        a.send(frame(0x123, b"\x01\x02"))
        got_b, got_c = b.recv(5), c.recv(5)
        for got in (got_b, got_c):
            assert (got.arbitration_id, bytes(got.data), got.dlc) == (0x123, b"\x01\x02", 2)
            assert got.is_rx and got.channel == channel and not got.is_extended_id
        # One instant on the bus: the same stamp at every node, taken when it went out.
        assert got_b.timestamp == got_c.timestamp and before <= got_b.timestamp <= time.time()
        assert a.recv(0.05) is None  # not its own
        b.send(frame(0x1ABCDEF, b"", is_extended_id=True))
        for bus in (a, c):
            got = bus.recv(5)
            assert got.arbitration_id == 0x1ABCDEF and got.is_extended_id and got.dlc == 0
        c.send(can.Message(arbitration_id=0x55, is_remote_frame=True, dlc=4,
                           is_extended_id=False))
        remote = a.recv(5)
        assert remote.is_remote_frame and remote.dlc == 4
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_own_frames_come_back_with_receive_own_messages_in_their_place(channel):
    me = can.Bus(interface="malc-local", channel=channel, receive_own_messages=True)
    other = can.Bus(interface="malc-local", channel=channel)
    try:
        other.send(frame(1))
        me.send(frame(2))
        other.send(frame(3))
        got = drain(me)
        assert [m.arbitration_id for m in got] == [1, 2, 3]
        assert [m.is_rx for m in got] == [True, False, True]
        assert [m.timestamp for m in got] == sorted(m.timestamp for m in got)
    finally:
        me.shutdown()
        other.shutdown()


def test_frames_of_several_processes_reach_every_node_in_one_order(channel):
    """Three processes send at once; two nodes here and python-can's own logger in a process
    of its own see the same frames, each sender's in the order it sent them, and every frame
    that got its place in the one order (all, but on a host loaded enough to deschedule a
    sender inside its fan-out for 5 ms) in the same order."""
    count = 300
    seen = [can.Bus(interface="malc-local", channel=channel) for _ in range(2)]
    logger = subprocess.Popen(
        [sys.executable, "-u", "-m", "can.logger", "-i", "malc-local", "-c", channel],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        with contextlib.ExitStack() as stack:
            senders = [stack.enter_context(process(SENDER, channel, str(k), str(count)))
                       for k in (1, 2, 3)]
            for proc in senders:
                assert proc.stdout.readline().strip() == "ready"
            wait_for_nodes(seen[0], 5)  # the other observer, the logger, three senders
            for proc in senders:
                proc.stdin.write("go\n")
                proc.stdin.flush()
            unsequenced = set()
            for k, proc in zip((1, 2, 3), senders, strict=True):
                words = proc.stdout.readline().split()
                assert words[0] == "done"
                unsequenced |= {(k, int(i).to_bytes(2, "little")) for i in words[1:]}
            seen[0].send(frame(0x7FF))  # the end, for the logger
            orders = [[(m.arbitration_id, bytes(m.data)) for m in drain(bus)
                       if m.arbitration_id != 0x7FF] for bus in seen]
        logged = []
        for line in logger.stdout:
            if " ID: " in line or "ID:" in line:
                fields = line.split()
                ident = int(fields[fields.index("ID:") + 1], 16)
                if ident == 0x7FF:
                    break
                size = int(fields[fields.index("DL:") + 1])
                data_at = fields.index("DL:") + 2
                logged.append((ident, bytes(int(x, 16) for x in fields[data_at:data_at + size])))
    finally:
        logger.send_signal(signal.SIGINT)
        try:
            logger.wait(30)
        except subprocess.TimeoutExpired:
            logger.kill()
            logger.wait(30)
        for bus in seen:
            bus.shutdown()
    assert len(orders[0]) == 3 * count, (len(orders[0]), len(orders[1]), len(logged))
    assert sorted(orders[0]) == sorted(orders[1]) == sorted(logged), (
        len(orders[0]), len(orders[1]), len(logged), set(orders[0]) ^ set(orders[1]),
        set(orders[0]) ^ set(logged), sorted(unsequenced))
    assert len(unsequenced) < count  # a few at most, on a loaded host
    ordered = [[f for f in order if f not in unsequenced] for order in (orders[0], orders[1],
                                                                         logged)]
    assert ordered[0] == ordered[1] == ordered[2]
    for order in (orders[0], orders[1], logged):
        for k in (1, 2, 3):
            mine = [int.from_bytes(data, "little") for ident, data in order if ident == k]
            assert mine == list(range(count))
    # Interleaved, not one sender after another (they went out at once) - or the order would
    # be trivially the same everywhere.
    assert len({ident for ident, _ in orders[0][:count]}) > 1


def test_notifier_buffered_reader_and_can_logger_get_another_processes_frames(channel, tmp_path):
    bus = can.Bus(interface="malc-local", channel=channel)
    reader = can.BufferedReader()
    log = tmp_path / "trace.asc"
    notifier = can.Notifier(bus, [reader, can.Logger(str(log))])
    try:
        with process(SENDER, channel, "66", "200") as proc:
            assert proc.stdout.readline().strip() == "ready"
            proc.stdin.write("go\n")
            proc.stdin.flush()
            assert proc.stdout.readline().strip() == "done"
            got = []
            end = time.monotonic() + 60
            while len(got) < 200 and time.monotonic() < end:
                msg = reader.get_message(0.5)
                if msg is not None:
                    got.append(msg)
    finally:
        notifier.stop()
        bus.shutdown()
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(200))
    read = list(can.LogReader(str(log)))
    assert [(m.arbitration_id, bytes(m.data)) for m in read] == [
        (m.arbitration_id, bytes(m.data)) for m in got]


def test_an_asyncio_notifier_on_its_descriptor_gets_every_frame(channel):
    """python-can's Notifier with an event loop waits on ``fileno()`` and reads one frame per
    wake-up: the descriptor must stay readable while frames are waiting, here with two
    connections (another node, and this node's own frames) merged in order."""
    bus = can.Bus(interface="malc-local", channel=channel, receive_own_messages=True)
    other = can.Bus(interface="malc-local", channel=channel)

    async def run() -> list[int]:
        reader = can.AsyncBufferedReader()
        notifier = can.Notifier(bus, [reader], loop=asyncio.get_running_loop())
        try:
            for i in range(50):
                (bus if i % 2 else other).send(frame(i))
            return [(await asyncio.wait_for(reader.get_message(), 10)).arbitration_id
                    for _ in range(50)]
        finally:
            notifier.stop()

    try:
        assert asyncio.run(run()) == list(range(50))
    finally:
        bus.shutdown()
        other.shutdown()


def test_the_descriptor_is_readable_while_recv_has_a_frame(channel):
    bus = can.Bus(interface="malc-local", channel=channel, receive_own_messages=True)
    other = can.Bus(interface="malc-local", channel=channel)
    try:
        fd = bus.fileno()
        assert bus.recv(0) is None  # (a node joining makes it readable once: it is let in)
        assert select.select([fd], [], [], 0.05)[0] == []
        other.send(frame(1))
        bus.send(frame(2))
        other.send(frame(3))
        got = []
        while select.select([fd], [], [], 1.0)[0]:
            msg = bus.recv(0)
            if msg is None:
                break
            got.append(msg.arbitration_id)
        assert got == [1, 2, 3]
        assert select.select([fd], [], [], 0.05)[0] == []
    finally:
        bus.shutdown()
        other.shutdown()


def test_python_can_player_replays_a_log_onto_the_bus_from_its_own_process(channel, tmp_path):
    log = tmp_path / "replay.asc"
    sent = [frame(0x100 + i, bytes([i, 255 - i])) for i in range(20)]
    with can.Logger(str(log)) as writer:
        for i, msg in enumerate(sent):
            msg.timestamp = 1000.0 + i * 0.001
            writer(msg)
    bus = can.Bus(interface="malc-local", channel=channel)
    try:
        done = subprocess.run(
            [sys.executable, "-m", "can.player", "-i", "malc-local", "-c", channel,
             "--ignore-timestamps", str(log)],
            capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        got = drain(bus)
    finally:
        bus.shutdown()
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in sent]


# -- nodes that go, stop reading, or stop ---------------------------------------------------------


def test_a_killed_node_does_not_break_the_others_and_its_socket_is_cleaned_up(channel, folder):
    code = ("import sys, can\n"
            "bus = can.Bus(interface='malc-local', channel=sys.argv[1], runtime_dir=sys.argv[2])\n"
            "print('ready', flush=True)\n"
            "sys.stdin.readline()\n")
    a = LocalBus(channel, runtime_dir=str(folder))
    b = LocalBus(channel, runtime_dir=str(folder))
    try:
        with process(code, channel, str(folder)) as proc:
            assert proc.stdout.readline().strip() == "ready"
            wait_for_nodes(a, 2)
            sockets = set(os.listdir(folder / channel)) - {"bus.lock"}
            assert len(sockets) == 3
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(30)
        dead = {name for name in sockets if name.startswith(f"{proc.pid}-")}
        assert len(dead) == 1 and dead <= set(os.listdir(folder / channel))  # left behind
        a.send(frame(7))  # its connection is found closed; the others go on
        assert b.recv(5).arbitration_id == 7
        assert len(a.nodes) == 1
        late = LocalBus(channel, runtime_dir=str(folder))  # joining finds the stale socket
        try:
            assert not dead & set(os.listdir(folder / channel))
            b.send(frame(8))
            assert a.recv(5).arbitration_id == 8 and late.recv(5).arbitration_id == 8
        finally:
            late.shutdown()
    finally:
        a.shutdown()
        b.shutdown()
    assert not (folder / channel).exists()  # the last node took the channel's folder with it


def test_the_last_node_leaving_removes_a_killed_nodes_socket_and_the_folder(channel, folder):
    code = ("import sys, can\n"
            "bus = can.Bus(interface='malc-local', channel=sys.argv[1], runtime_dir=sys.argv[2])\n"
            "print('ready', flush=True)\n"
            "sys.stdin.readline()\n")
    a = LocalBus(channel, runtime_dir=str(folder))
    try:
        with process(code, channel, str(folder)) as proc:
            assert proc.stdout.readline().strip() == "ready"
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(30)
        assert len(os.listdir(folder / channel)) == 3  # the lock, a's socket, the dead one's
    finally:
        a.shutdown()
    assert not (folder / channel).exists()


def test_a_node_that_does_not_read_loses_frames_and_counts_them_and_nobody_waits(channel):
    sender = can.Bus(interface="malc-local", channel=channel)
    idle = can.Bus(interface="malc-local", channel=channel)
    try:
        total = 5000  # far beyond one connection's queue (about 2,700 frames)
        for i in range(total):
            sender.send(frame(1, i.to_bytes(2, "little")))  # never blocks, never raises
        queued = drain(idle, 0.05)
        assert 100 < len(queued) < total
        assert [int.from_bytes(m.data, "little") for m in queued] == list(range(len(queued)))
        sender.send(frame(2))  # carries the count of what could not be given
        last = idle.recv(5)
        assert last.arbitration_id == 2
        assert len(queued) + idle.overruns == total
    finally:
        sender.shutdown()
        idle.shutdown()


def test_a_node_stopped_while_holding_the_bus_holds_the_others_up_1_ms_at_most(channel):
    """With three nodes a frame takes the bus for its place in the one order; a node frozen
    while it holds the bus (a debugger, SIGSTOP) costs the others a millisecond, after which
    their frames go out unsequenced. Two nodes never take it."""
    a, b = LocalBus(channel), LocalBus(channel)
    fd = os.open(os.path.join(a.folder, "bus.lock"), os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # as a node frozen mid-send would
        a.send(frame(1))
        assert b.recv(5).arbitration_id == 1 and a.unsequenced == 0  # two nodes: no lock
        fcntl.flock(fd, fcntl.LOCK_UN)  # joining needs the bus
        c = LocalBus(channel)
        try:
            assert b.recv(0) is None and a.recv(0) is None  # both let c in
            fcntl.flock(fd, fcntl.LOCK_EX)
            start = time.monotonic()
            a.send(frame(2))
            assert time.monotonic() - start < 5.0  # about 1 ms; a loaded host may stall more
            assert a.unsequenced == 1
            assert b.recv(5).arbitration_id == 2 and c.recv(5).arbitration_id == 2
            fcntl.flock(fd, fcntl.LOCK_UN)
            a.send(frame(3))
            assert a.unsequenced == 1
            assert b.recv(5).arbitration_id == 3 and c.recv(5).arbitration_id == 3
        finally:
            c.shutdown()
    finally:
        os.close(fd)
        a.shutdown()
        b.shutdown()


def test_a_shut_down_bus_refuses_to_send_and_receive(channel):
    bus = can.Bus(interface="malc-local", channel=channel)
    bus.shutdown()
    bus.shutdown()  # twice is fine
    with pytest.raises(can.CanOperationError, match="shut down"):
        bus.send(frame(1))
    with pytest.raises(can.CanOperationError, match="shut down"):
        bus.recv(0)


# -- lockstep nodes -------------------------------------------------------------------------------


def echo(bus: can.BusABC, stop: threading.Event, delay: float = 0.0) -> None:
    """A lockstep node's loop: answer every frame (after ``delay``) on id 0x700 + its id."""
    while not stop.is_set():
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id < 0x700:
            time.sleep(delay)
            bus.send(frame(0x700 + msg.arbitration_id, bytes(msg.data)))


def test_a_frame_to_a_lockstep_node_is_answered_before_send_returns(channel):
    host = can.Bus(interface="malc-local", channel=channel)
    motor = can.Bus(interface="malc-local", channel=channel, lockstep=True)
    stop = threading.Event()
    thread = threading.Thread(target=echo, args=(motor, stop, 0.02), daemon=True)
    thread.start()
    try:
        for i in range(5):
            host.send(frame(i, bytes([i])))
            # Queued already: no waiting for it, however slow the answer.
            answer = host.recv(0)
            assert answer is not None and answer.arbitration_id == 0x700 + i
        assert host.recv(0) is None
    finally:
        stop.set()
        thread.join(10)
        host.shutdown()
        motor.shutdown()


def test_a_lockstep_node_that_never_reads_fails_send_after_the_timeout_naming_it(channel):
    host = can.Bus(interface="malc-local", channel=channel, lockstep_timeout=0.2)
    motor = can.Bus(interface="malc-local", channel=channel, lockstep=True)
    try:
        start = time.monotonic()
        with pytest.raises(can.CanOperationError,
                           match=rf"lockstep node {os.getpid()}-\w+\.L\.sock .* within 0.2 s"):
            host.send(frame(1))
        assert time.monotonic() - start >= 0.2
    finally:
        host.shutdown()
        motor.shutdown()


def test_a_lockstep_node_that_leaves_releases_a_waiting_send(channel):
    host = can.Bus(interface="malc-local", channel=channel, lockstep_timeout=30)
    motor = can.Bus(interface="malc-local", channel=channel, lockstep=True)
    closer = threading.Timer(0.2, motor.shutdown)
    closer.start()
    try:
        start = time.monotonic()
        host.send(frame(1))  # returns once the node is gone, long before the 30 s
        assert time.monotonic() - start < 25
    finally:
        closer.join(10)
        host.shutdown()


# -- CAN FD ---------------------------------------------------------------------------------------


def test_can_fd_frames_reach_fd_nodes_only_and_classic_nodes_refuse_them(channel):
    fd_a = can.Bus(interface="malc-local", channel=channel, fd=True)
    fd_b = can.Bus(interface="malc-local", channel=channel, fd=True)
    classic = can.Bus(interface="malc-local", channel=channel)
    try:
        assert fd_a.protocol == can.CanProtocol.CAN_FD
        fd_a.send(can.Message(arbitration_id=5, data=bytes(range(64)), is_fd=True,
                              bitrate_switch=True, error_state_indicator=True,
                              is_extended_id=False))
        got = fd_b.recv(5)
        assert got.is_fd and got.bitrate_switch and got.error_state_indicator
        assert bytes(got.data) == bytes(range(64)) and got.dlc == 64
        fd_a.send(frame(6, b"\x01"))  # classic frames reach everyone
        assert classic.recv(5).arbitration_id == 6  # the FD frame was not for it
        with pytest.raises(can.CanOperationError, match="without fd"):
            classic.send(can.Message(arbitration_id=7, data=bytes(12), is_fd=True))
        with pytest.raises(ValueError, match="8 bytes at most"):
            classic.send(can.Message(arbitration_id=7, data=bytes(12), check=False))
        with pytest.raises(ValueError, match="out of range"):
            classic.send(can.Message(arbitration_id=0x800, is_extended_id=False, check=False))
    finally:
        for bus in (fd_a, fd_b, classic):
            bus.shutdown()


# -- the folder -----------------------------------------------------------------------------------


def test_the_folders_are_private_and_one_open_to_others_is_refused(channel, folder):
    bus = LocalBus(channel, runtime_dir=str(folder))
    try:
        assert stat.S_IMODE(os.stat(folder / channel).st_mode) == 0o700
        assert stat.S_IMODE(os.stat(folder / channel / "bus.lock").st_mode) == 0o600
    finally:
        bus.shutdown()
    os.chmod(folder, 0o755)
    with pytest.raises(can.CanInitializationError, match="open to other users"):
        LocalBus(channel, runtime_dir=str(folder))
    os.chmod(folder, 0o700)
    link = Path(tempfile.mkdtemp(prefix="mcl-")) / "link"
    try:
        link.symlink_to(folder)
        with pytest.raises(can.CanInitializationError, match="not a folder"):
            LocalBus(channel, runtime_dir=str(link))
    finally:
        shutil.rmtree(link.parent)


def test_the_default_folder_is_under_xdg_runtime_dir(channel, folder, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(folder))
    bus = can.Bus(interface="malc-local", channel=channel)
    try:
        assert bus.folder == str(folder / "malc-can" / channel)
        assert stat.S_IMODE(os.stat(folder / "malc-can").st_mode) == 0o700
        found = can.detect_available_configs(interfaces=["malc-local"])
        assert {"interface": "malc-local", "channel": channel} in found
    finally:
        bus.shutdown()
    assert {"interface": "malc-local", "channel": channel} not in (
        can.detect_available_configs(interfaces=["malc-local"]))


@pytest.mark.parametrize("name", ["", ".hidden", "-x", "a/b", "../up", "x" * 65, "sp ace"])
def test_a_channel_that_cannot_be_a_folder_name_is_refused(name):
    with pytest.raises(can.CanInitializationError, match="letters, digits"):
        can.Bus(interface="malc-local", channel=name)


def test_two_nodes_left_of_three_go_on_without_the_bus_and_lose_nothing(channel):
    """Three nodes number their frames; once two are left they go on without the bus, their
    frames placed after the last numbered one, which a node that joined since never saw."""
    a, b, c = (LocalBus(channel) for _ in range(3))
    try:
        a.send(frame(1))  # numbered: three nodes
        assert b.recv(5).arbitration_id == 1 and c.recv(5).arbitration_id == 1
    finally:
        b.shutdown()
    d = LocalBus(channel)
    c.shutdown()
    try:
        assert a.recv(0) is None  # a lets d in, sees c gone
        for i in range(2, 5):
            a.send(frame(i))  # two nodes now: after frame 1, which d never saw
        assert [m.arbitration_id for m in drain(d)] == [2, 3, 4]
        assert a.unsequenced == 0  # two nodes need no order: no place was lost
    finally:
        a.shutdown()
        d.shutdown()


def test_a_thread_waiting_for_ever_in_recv_is_released_by_shutdown(channel):
    bus = can.Bus(interface="malc-local", channel=channel)
    other = can.Bus(interface="malc-local", channel=channel)
    ended: list[BaseException] = []

    def wait() -> None:
        try:
            bus.recv(None)
        except can.CanOperationError as exc:
            ended.append(exc)

    thread = threading.Thread(target=wait, daemon=True)
    thread.start()
    try:
        time.sleep(0.1)  # in its wait, most likely; either way it must end
        bus.shutdown()
        thread.join(30)
        assert not thread.is_alive() and "shut down" in str(ended[0])
    finally:
        other.shutdown()
