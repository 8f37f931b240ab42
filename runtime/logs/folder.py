"""A run folder that is safe to share: how malc creates, replaces and locks files in it.

A run folder may be writable by others (a shared ``logs/``), so nothing in it is trusted:

- new files are created with ``O_CREAT | O_EXCL | O_NOFOLLOW``: a file or symlink planted at
  the name makes the creation fail instead of writing through it (``create_exclusive``);
- a file is replaced by writing a temporary with a unique, unpredictable name next to it, then
  ``rename`` over the target (``write_atomically``): the rename replaces a planted symlink
  itself, never the file it points to;
- a finished file is put in place without replacing anything (``link_into_place``: a hard link,
  which fails if the name exists, then the temporary name is removed);
- both are durable when they return: the file's data is synced before it gets its name, and
  the folder after (``sync_folder``), so a power cut never leaves the name of a file whose data
  is not on disk, nor loses a name already reported;
- files are read only if they are regular files, not through a symlink (``open_regular``,
  ``read_regular``);
- one process at a time works in a folder: ``RunFolderLock`` holds an advisory ``flock`` on
  ``<run>/.lock`` for the run's lifetime (and its writer process's: the descriptor is passed on),
  so a second run or a resume of a live run is refused.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
import tempfile
import time
from pathlib import Path
from typing import BinaryIO

from runtime.errors import LogFileError

LOCK_NAME = ".lock"
_CREATE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC


def create_exclusive(path: Path, mode: int = 0o644) -> int:
    """Create ``path`` for writing; fails if anything (a symlink too) exists there. A descriptor.

    Raises ``FileExistsError`` (or another ``OSError``) rather than writing through a name that
    someone else made."""
    return os.open(path, _CREATE, mode)


def unique_temporary(folder: Path, name: str, mode: int = 0o644) -> tuple[int, Path]:
    """A new file next to ``name`` in ``folder`` with an unpredictable name: ``(fd, path)``.

    Created exclusively, not through a symlink (``tempfile.mkstemp``); ``mode`` as the run's
    other files (mkstemp's own is 0600)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
    os.fchmod(fd, mode)
    return fd, Path(tmp)


def sync_folder(folder: Path) -> None:
    """fsync ``folder`` itself: the names created, renamed and removed in it are on disk.

    A rename or link is only as durable as the folder holding the name (``fsync(2)``: syncing
    a file does not sync the entry naming it). A file system that cannot sync a folder
    (``EINVAL``: some network and FUSE ones) keeps its own guarantees."""
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP):
            raise
    finally:
        os.close(fd)


def write_atomically(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data``: a unique temporary, fsync, rename over ``path``, fsync of
    the folder."""
    fd, tmp = unique_temporary(path.parent, path.name)
    try:
        with os.fdopen(fd, "wb") as stream:
            stream.write(data)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    sync_folder(path.parent)


def link_into_place(tmp: Path, final: Path) -> None:
    """Give the finished file ``tmp`` the name ``final`` without replacing anything there.

    ``FileExistsError`` if ``final`` exists (a file, or a symlink planted there). Where the file
    system has no hard links, falls back to a rename after checking that ``final`` is free.
    ``tmp``'s data must be synced already; the folder is synced here, after the new name."""
    try:
        os.link(tmp, final, follow_symlinks=False)
    except OSError as exc:
        if exc.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EXDEV):
            raise
        if os.path.lexists(final):
            raise FileExistsError(errno.EEXIST, os.strerror(errno.EEXIST), str(final)) from exc
        os.rename(tmp, final)
    else:
        os.unlink(tmp)
    sync_folder(final.parent)


def free_name(folder: Path, stem: str, suffix: str) -> Path:
    """``stem + suffix``, or ``stem-2 + suffix``, ``-3``, ...: the first name nothing uses."""
    candidate = folder / f"{stem}{suffix}"
    k = 1
    while os.path.lexists(candidate):
        k += 1
        candidate = folder / f"{stem}-{k}{suffix}"
    return candidate


def open_regular(path: Path) -> BinaryIO:
    """``path`` open for reading if it is a regular file, never through a symlink.

    ``LogFileError`` (one line) for a symlink, a name that cannot be opened, or anything but a
    regular file (opened without blocking, so a FIFO planted there is not waited on)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise LogFileError(f"{path}: is a symlink; malc does not follow links in a run "
                               "folder") from exc
        raise LogFileError(f"{path}: cannot open: {exc.strerror}") from exc
    try:
        # Before the descriptor becomes a stream: a folder is refused by fdopen itself, as an
        # OSError naming the descriptor.
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise LogFileError(f"{path}: not a regular file")
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: Path, limit: int) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``limit`` bytes (no symlink)."""
    with open_regular(path) as stream:
        info = os.fstat(stream.fileno())
        if info.st_size > limit:
            raise LogFileError(f"{path}: {info.st_size} bytes, more than the {limit} allowed")
        return stream.read(limit + 1)[:limit]


class RunFolderLock:
    """An exclusive advisory lock on a run folder, held until ``release()`` (or process exit).

    Raises ``LogFileError`` (one line) when another process holds it for longer than
    ``wait_s``: a run still going, or a resume of it. The short wait lets the writer of a run
    just killed finish its last flush (it holds the lock too, and exits within a poll period).
    The lock file is opened read-only, so it never keeps a file system busy."""

    def __init__(self, run_dir: Path, wait_s: float = 2.0) -> None:
        self.path = Path(run_dir) / LOCK_NAME
        try:
            self.fd: int | None = os.open(
                self.path, os.O_RDONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o644
            )
        except OSError as exc:
            raise LogFileError(f"{run_dir}: cannot lock the run folder ({exc.strerror})") from exc
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if time.monotonic() < deadline:
                    time.sleep(0.05)
                    continue
            os.close(self.fd)
            self.fd = None
            raise LogFileError(
                f"{run_dir}: in use by another malc process (a run, or a resume of it, is still "
                "going); wait for it to end or stop it first"
            ) from None

    def release(self) -> None:
        if self.fd is not None:
            fd, self.fd = self.fd, None
            os.close(fd)

    def __enter__(self) -> RunFolderLock:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
