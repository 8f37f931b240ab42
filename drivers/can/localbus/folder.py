"""Where the ``malc-local`` buses live: a per-user folder, one folder per channel, and the lock
that is the bus.

::

    $XDG_RUNTIME_DIR/malc-can/          (else /tmp/malc-can-<uid>), mode 0700, the user's own
        <channel>/                      mode 0700, one per channel
            bus.lock                    the bus: flock'ed while a frame goes out to every node;
                                        16 bytes, the frame sequence and the membership count
            <pid>-<hex>.sock            one listening socket per node (SOCK_SEQPACKET)
            <pid>-<hex>.L.sock          ... of a lockstep node (it acknowledges what it handled)
            <pid>-<hex>.O.sock          ... of a node that receives its own frames (.LO both)

A folder that exists but is not the user's own, or that others may open (mode & 0o077), is
refused: a socket there could be anyone's. LOCAL_BUS.md has the design.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import mmap
import os
import re
import stat
import tempfile
import time
from pathlib import Path

import can

LOCK_NAME = "bus.lock"
LOCK_SIZE = 16
"""The lock file's bytes: the last frame sequence number (u64) and the membership count (u64)."""
SOCKET_SUFFIX = ".sock"
SUN_PATH_MAX = 107
"""Linux's ``sockaddr_un.sun_path`` holds 108 bytes with the terminating NUL."""
CHANNEL_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}")



def runtime_folder(given: str | os.PathLike[str] | None = None) -> Path:
    """The folder of every ``malc-local`` channel of this user, created (mode 0700) if missing.

    ``given`` (the bus's ``runtime_dir``), else ``$XDG_RUNTIME_DIR/malc-can``, else
    ``<tmp>/malc-can-<uid>``. A folder that is a symlink, not the user's, or open to others is a
    ``CanInitializationError`` naming it."""
    if given:
        root = Path(given)
    elif os.environ.get("XDG_RUNTIME_DIR"):
        root = Path(os.environ["XDG_RUNTIME_DIR"]) / "malc-can"
    else:
        root = Path(tempfile.gettempdir()) / f"malc-can-{os.getuid()}"
    _own_folder(root)
    return root


def _own_folder(path: Path) -> None:
    """Create ``path`` with mode 0700, or check that the one there is a private folder of ours."""
    try:
        os.mkdir(path, 0o700)
    except FileExistsError:
        pass
    except OSError as exc:
        raise can.CanInitializationError(f"malc-local: cannot create {path}: {exc}") from exc
    try:
        st = os.lstat(path)
    except OSError as exc:
        raise can.CanInitializationError(f"malc-local: cannot use {path}: {exc}") from exc
    if not stat.S_ISDIR(st.st_mode):
        raise can.CanInitializationError(f"malc-local: {path} is not a folder (a symlink?)")
    if st.st_uid != os.getuid():
        raise can.CanInitializationError(
            f"malc-local: {path} belongs to uid {st.st_uid}, not to this user; remove it or "
            "set XDG_RUNTIME_DIR"
        )
    if st.st_mode & 0o077:
        raise can.CanInitializationError(
            f"malc-local: {path} is open to other users (mode {stat.S_IMODE(st.st_mode):o}); "
            "it must be 0700"
        )


def check_channel(channel: object) -> str:
    """The channel's name as its folder is named; a ``ValueError`` if it cannot be one."""
    name = str(channel)
    if not CHANNEL_PATTERN.fullmatch(name):
        raise ValueError(
            f"malc-local: channel {name!r}: use 1-64 letters, digits, '_', '.' or '-', "
            "not starting with '.' or '-'"
        )
    return name


def node_name(lockstep: bool, own: bool = False) -> str:
    """A node's socket file name: its process id, a random tag and what it is
    (``1234-9f3a01bc.L.sock``: lockstep; ``.O``: receives its own frames)."""
    flags = ("L" if lockstep else "") + ("O" if own else "")
    return f"{os.getpid()}-{os.urandom(4).hex()}{'.' + flags if flags else ''}{SOCKET_SUFFIX}"


def flags_of(name: str) -> tuple[bool, bool]:
    """``(lockstep, own)`` of a node by its socket file's name."""
    parts = name[: -len(SOCKET_SUFFIX)].split(".")
    flags = parts[1] if len(parts) > 1 else ""
    return "L" in flags, "O" in flags


def channels(root: Path) -> list[str]:
    """The channels of ``root`` with at least one node's socket in their folder."""
    found = []
    with contextlib.suppress(OSError):
        for entry in sorted(os.scandir(root), key=lambda e: e.name):
            if entry.is_dir(follow_symlinks=False) and any(
                name.endswith(SOCKET_SUFFIX) for name in os.listdir(entry.path)
            ):
                found.append(entry.name)
    return found


class ChannelFolder:
    """One channel's folder and its bus lock (module docstring), opened by one node."""

    def __init__(self, root: Path, channel: str) -> None:
        self.path = root / channel
        self.lock_path = self.path / LOCK_NAME
        self._fd = -1
        self._map: mmap.mmap | None = None
        self._counters: memoryview | None = None  # the map as two u64: read with no call
        if len(os.fsencode(self.path / node_name(True, True))) + 8 > SUN_PATH_MAX:
            raise can.CanInitializationError(
                f"malc-local: {self.path} is too long for a socket address "
                f"({SUN_PATH_MAX} bytes); use a shorter channel or runtime_dir"
            )
        self._open_lock()

    def _open_lock(self) -> None:
        """Open the lock file, the folder created if needed; the one we lock must be the one at
        the path (a leaving node may remove both: LOCAL_BUS.md, Joining and leaving)."""
        for _ in range(100):
            _own_folder(self.path)
            try:
                fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC
                             | os.O_NOFOLLOW, 0o600)
            except FileNotFoundError:
                continue  # the folder went away between mkdir and open: again
            except OSError as exc:
                raise can.CanInitializationError(
                    f"malc-local: cannot open {self.lock_path}: {exc}") from exc
            fcntl.flock(fd, fcntl.LOCK_EX)
            try:
                same = os.stat(self.lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if same:
                if os.fstat(fd).st_size < LOCK_SIZE:
                    os.ftruncate(fd, LOCK_SIZE)
                self._fd = fd
                self._map = mmap.mmap(fd, LOCK_SIZE)
                self._counters = memoryview(self._map).cast("Q")
                fcntl.flock(fd, fcntl.LOCK_UN)
                return
            os.close(fd)
        raise can.CanInitializationError(f"malc-local: {self.path} keeps changing; cannot join")

    # -- the bus lock --------------------------------------------------------------------------

    def take(self, timeout: float) -> None:
        """Hold the bus, waiting up to ``timeout`` (to join or leave), else
        ``CanOperationError``."""
        if not self.try_take(timeout):
            raise can.CanOperationError(
                f"malc-local: {self.path.name}: another node has held the bus for "
                f"{timeout:g} s (stopped while sending?)"
            )

    def try_take(self, wait_s: float) -> bool:
        """Hold the bus if it is free within ``wait_s``; whether it was.

        Another node holds it for the few microseconds of one frame's fan-out: a couple of
        yields catch a holder on another CPU; then short sleeps, which let a holder that was
        preempted on this CPU finish. A blocking flock could not time out, and a node stopped
        while it holds the bus (a debugger, SIGSTOP) must not stop the others."""
        end = 0.0
        tries = 0
        while True:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return True
            except BlockingIOError:
                pass
            if tries == 0:
                end = time.monotonic() + wait_s
            elif time.monotonic() > end:
                return False
            if tries < 3:
                os.sched_yield()
            else:
                time.sleep(5e-5)
            tries += 1

    def release(self) -> None:
        fcntl.flock(self._fd, fcntl.LOCK_UN)

    def next_sequence(self) -> int:
        """The next frame's number on the bus (hold the bus)."""
        assert self._counters is not None
        seq = int(self._counters[0]) + 1
        self._counters[0] = seq
        return seq

    @property
    def last_sequence(self) -> int:
        """The number of the last frame given its place, read without the bus held (a frame
        that cannot wait for the bus goes out after it)."""
        assert self._counters is not None
        return int(self._counters[0])

    @property
    def members(self) -> int:
        """How many times nodes joined: a change means new connections to accept. Read without
        the bus held; a torn read only makes the node look once more."""
        assert self._counters is not None
        return int(self._counters[1])

    def count_member(self) -> None:
        """A node joined (hold the bus)."""
        assert self._counters is not None
        self._counters[1] = int(self._counters[1]) + 1

    # -- nodes ---------------------------------------------------------------------------------

    def nodes(self) -> list[str]:
        """The socket files of the channel's nodes (some may be stale: their process died)."""
        try:
            return sorted(n for n in os.listdir(self.path) if n.endswith(SOCKET_SUFFIX))
        except FileNotFoundError:
            return []

    def remove_stale(self, name: str) -> None:
        """A socket file nobody listens on any more (its process was killed): gone."""
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.path / name)

    def close(self, own: str | None, *, held: bool) -> None:
        """Leave: our socket file removed; the channel's folder and lock too if we were the
        last node and ``held`` the bus (a node joining would otherwise lose its lock)."""
        try:
            if own is not None:
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(self.path / own)
            if held:
                for name in self.nodes():
                    if not _alive(name):
                        self.remove_stale(name)  # its process died without leaving
            if held and not self.nodes():
                with contextlib.suppress(OSError):
                    os.unlink(self.lock_path)
                with contextlib.suppress(OSError):
                    os.rmdir(self.path)
        finally:
            if self._counters is not None:
                self._counters.release()
                self._counters = None
            if self._map is not None:
                self._map.close()
                self._map = None
            if self._fd >= 0:
                os.close(self._fd)  # releases the bus too
                self._fd = -1


def _alive(name: str) -> bool:
    """Whether the process a node's socket file names still exists (another process that got
    its number keeps the file: it is removed by the next node that cannot connect to it)."""
    pid = name.split("-", 1)[0]
    if not pid.isdigit():
        return True
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def refused(exc: OSError) -> bool:
    """A connect that found a socket file with no listener behind it (a stale node)."""
    return exc.errno in (errno.ECONNREFUSED, errno.ENOENT)
