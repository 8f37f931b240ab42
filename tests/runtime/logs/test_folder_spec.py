"""``runtime.logs.folder`` function by function: how a run folder's files are created, replaced,
put in place, read and locked (the rules of its docstring), on real files.

A file system without hard links (``link_into_place``'s fallback) and one that cannot sync a
folder are not at hand here: ``os.link`` and ``os.fsync`` are made to fail as those do.
"""

from __future__ import annotations

import errno
import fcntl
import os
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from runtime.errors import LogFileError
from runtime.logs import folder
from runtime.logs.folder import (
    LOCK_NAME,
    RunFolderLock,
    create_exclusive,
    free_name,
    link_into_place,
    open_regular,
    read_regular,
    sync_folder,
    unique_temporary,
    write_atomically,
)


@pytest.fixture
def umask_022():
    old = os.umask(0o022)
    yield
    os.umask(old)


def mode(path: Path) -> int:
    return stat.S_IMODE(os.lstat(path).st_mode)


def open_fds() -> set[int]:
    return {int(fd) for fd in os.listdir("/proc/self/fd")}


# -- creating ---------------------------------------------------------------------------------

def test_create_exclusive_makes_a_new_file_for_writing_only(tmp_path, umask_022):
    path = tmp_path / "new"
    fd = create_exclusive(path)
    try:
        assert os.write(fd, b"abc") == 3
        with pytest.raises(OSError, match="Bad file descriptor"):
            os.read(fd, 1)  # write only
        assert fcntl.fcntl(fd, fcntl.F_GETFD) & fcntl.FD_CLOEXEC  # not passed to children
    finally:
        os.close(fd)
    assert path.read_bytes() == b"abc" and mode(path) == 0o644
    fd = create_exclusive(tmp_path / "private", 0o600)
    os.close(fd)
    assert mode(tmp_path / "private") == 0o600


@pytest.mark.parametrize("planted", ["file", "symlink", "dangling symlink"])
def test_create_exclusive_refuses_anything_at_the_name(tmp_path, planted):
    path = tmp_path / "taken"
    target = tmp_path / "target"
    if planted == "file":
        path.write_bytes(b"keep")
    else:
        if planted == "symlink":
            target.write_bytes(b"keep")
        path.symlink_to(target)
    with pytest.raises(FileExistsError):
        create_exclusive(path)
    if planted != "dangling symlink":
        assert (target if planted == "symlink" else path).read_bytes() == b"keep"
    else:
        assert not target.exists()


def test_unique_temporaries_are_hidden_beside_the_name_unpredictable_and_of_the_mode_asked(
        tmp_path, umask_022):
    made = [unique_temporary(tmp_path, "run.json") for _ in range(3)]
    try:
        paths = [path for _, path in made]
        assert len(set(paths)) == 3
        for path in paths:
            assert path.parent == tmp_path
            assert path.name.startswith(".run.json.") and path.name.endswith(".tmp")
            assert len(path.name) > len(".run.json..tmp") + 4
            assert mode(path) == 0o644  # not mkstemp's 0600, nor the umask's
    finally:
        for fd, _ in made:
            os.close(fd)
    fd, path = unique_temporary(tmp_path, "x", 0o640)
    os.close(fd)
    assert mode(path) == 0o640


# -- replacing ------------------------------------------------------------------------------

def test_write_atomically_replaces_the_file_by_a_new_one_and_leaves_no_temporary(tmp_path,
                                                                                 umask_022):
    path = tmp_path / "run.json"
    write_atomically(path, b"first")
    assert path.read_bytes() == b"first" and mode(path) == 0o644
    held = open(path, "rb")  # noqa: SIM115 - the old file, kept open across the replacement
    write_atomically(path, b"second")
    assert path.read_bytes() == b"second"
    assert held.read() == b"first"  # a new file took the name; the old one was not rewritten
    held.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]


def test_a_failed_write_atomically_leaves_the_old_file_and_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "run.json"
    path.write_bytes(b"old")

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(folder.os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        write_atomically(path, b"new")
    assert path.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run.json"]


# -- putting in place -------------------------------------------------------------------------

def test_link_into_place_gives_the_file_its_name_and_removes_the_temporary(tmp_path):
    tmp, final = tmp_path / ".x.tmp", tmp_path / "trial-0000.mcap"
    tmp.write_bytes(b"data")
    inode = tmp.stat().st_ino
    link_into_place(tmp, final)
    assert final.read_bytes() == b"data" and final.stat().st_ino == inode
    assert final.stat().st_nlink == 1 and not tmp.exists()


@pytest.mark.parametrize("planted", ["file", "dangling symlink"])
def test_link_into_place_never_replaces_a_name_and_keeps_the_file(tmp_path, planted):
    tmp, final = tmp_path / ".x.tmp", tmp_path / "trial-0000.mcap"
    tmp.write_bytes(b"data")
    if planted == "file":
        final.write_bytes(b"keep")
    else:
        final.symlink_to(tmp_path / "nowhere")
    with pytest.raises(FileExistsError):
        link_into_place(tmp, final)
    assert tmp.read_bytes() == b"data"
    assert final.read_bytes() == b"keep" if planted == "file" else final.is_symlink()
    assert not (tmp_path / "nowhere").exists()


@pytest.mark.parametrize("code", [errno.EPERM, errno.EOPNOTSUPP, errno.EXDEV])
def test_without_hard_links_the_file_is_renamed_into_place_if_the_name_is_free(
        tmp_path, monkeypatch, code):
    def no_links(src, dst, *, follow_symlinks=True):
        raise OSError(code, os.strerror(code))

    monkeypatch.setattr(folder.os, "link", no_links)
    tmp, final = tmp_path / ".x.tmp", tmp_path / "trial-0000.mcap"
    tmp.write_bytes(b"data")
    link_into_place(tmp, final)
    assert final.read_bytes() == b"data" and not tmp.exists()
    # ... and refused, the file kept, when the name is taken (by a dangling link too).
    tmp.write_bytes(b"more")
    other = tmp_path / "trial-0001.mcap"
    other.symlink_to(tmp_path / "nowhere")
    with pytest.raises(FileExistsError) as refused:
        link_into_place(tmp, other)
    assert refused.value.errno == errno.EEXIST and refused.value.filename == str(other)
    assert tmp.read_bytes() == b"more" and other.is_symlink()


def test_a_link_that_fails_otherwise_is_raised_and_nothing_moves(tmp_path, monkeypatch):
    def refused(src, dst, *, follow_symlinks=True):
        raise OSError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(folder.os, "link", refused)
    tmp, final = tmp_path / ".x.tmp", tmp_path / "trial-0000.mcap"
    tmp.write_bytes(b"data")
    with pytest.raises(OSError, match="Permission denied"):
        link_into_place(tmp, final)
    assert tmp.exists() and not final.exists()


def test_link_into_place_does_not_follow_a_symlink_given_as_the_file(tmp_path):
    real = tmp_path / "real"
    real.write_bytes(b"data")
    tmp, final = tmp_path / ".x.tmp", tmp_path / "trial-0000.mcap"
    tmp.symlink_to(real)
    link_into_place(tmp, final)
    assert final.is_symlink()  # the link itself got the name, not the file it points to
    assert real.stat().st_nlink == 1


# -- syncing a folder -----------------------------------------------------------------------

@pytest.mark.parametrize("code", [errno.EINVAL, errno.ENOTSUP, errno.EOPNOTSUPP])
def test_a_folder_that_cannot_be_synced_is_left_to_its_file_system(tmp_path, monkeypatch, code):
    def cannot(fd: int) -> None:
        assert stat.S_ISDIR(os.fstat(fd).st_mode)
        raise OSError(code, os.strerror(code))

    before = open_fds()
    monkeypatch.setattr(folder.os, "fsync", cannot)
    sync_folder(tmp_path)
    assert open_fds() == before  # its descriptor closed


def test_a_folder_sync_that_fails_is_raised_and_its_descriptor_closed(tmp_path, monkeypatch):
    def broken(fd: int) -> None:
        raise OSError(errno.EIO, "Input/output error")

    before = open_fds()
    monkeypatch.setattr(folder.os, "fsync", broken)
    with pytest.raises(OSError, match="Input/output error"):
        sync_folder(tmp_path)
    assert open_fds() == before


def test_sync_folder_syncs_the_folder_itself(tmp_path, monkeypatch):
    synced = []
    real = os.fsync

    def record(fd: int) -> None:
        synced.append(os.fstat(fd).st_ino)
        real(fd)

    monkeypatch.setattr(folder.os, "fsync", record)
    before = open_fds()
    sync_folder(tmp_path)
    assert synced == [tmp_path.stat().st_ino] and open_fds() == before
    with pytest.raises(NotADirectoryError):
        (tmp_path / "file").write_bytes(b"")
        sync_folder(tmp_path / "file")


# -- names and reading ----------------------------------------------------------------------

def test_free_name_counts_up_past_every_name_taken_a_dangling_link_too(tmp_path):
    assert free_name(tmp_path, "trial-0001", ".can.log") == tmp_path / "trial-0001.can.log"
    (tmp_path / "trial-0001.can.log").write_bytes(b"")
    assert free_name(tmp_path, "trial-0001", ".can.log") == tmp_path / "trial-0001-2.can.log"
    (tmp_path / "trial-0001-2.can.log").symlink_to(tmp_path / "nowhere")
    assert free_name(tmp_path, "trial-0001", ".can.log") == tmp_path / "trial-0001-3.can.log"


def test_open_regular_reads_a_regular_file_from_its_start(tmp_path):
    path = tmp_path / "f"
    path.write_bytes(b"content")
    with open_regular(path) as stream:
        assert stream.read() == b"content"
        assert fcntl.fcntl(stream.fileno(), fcntl.F_GETFD) & fcntl.FD_CLOEXEC


def test_open_regular_refuses_links_folders_fifos_and_missing_names_in_one_line(tmp_path):
    (tmp_path / "real").write_bytes(b"x")
    (tmp_path / "link").symlink_to(tmp_path / "real")
    (tmp_path / "folder").mkdir()
    os.mkfifo(tmp_path / "fifo")  # opened without blocking: no writer is waited for
    before = open_fds()
    cases = {
        "link": "is a symlink; malc does not follow links in a run folder",
        "folder": "not a regular file",
        "fifo": "not a regular file",
        "missing": "cannot open: No such file or directory",
    }
    for name, says in cases.items():
        with pytest.raises(LogFileError) as refused:
            open_regular(tmp_path / name)
        assert str(refused.value) == f"{tmp_path / name}: {says}"
    assert open_fds() == before  # nothing left open


def test_read_regular_reads_up_to_its_limit_and_refuses_more(tmp_path):
    path = tmp_path / "run.json"
    path.write_bytes(b"12345")
    assert read_regular(path, 5) == b"12345"
    with pytest.raises(LogFileError) as refused:
        read_regular(path, 4)
    assert str(refused.value) == f"{path}: 5 bytes, more than the 4 allowed"
    with pytest.raises(LogFileError, match="is a symlink"):
        (tmp_path / "link").symlink_to(path)
        read_regular(tmp_path / "link", 100)


# -- the lock ---------------------------------------------------------------------------------

HOLD = """
import fcntl, os, sys, time
fd = os.open(sys.argv[1], os.O_RDONLY | os.O_CREAT, 0o644)
fcntl.flock(fd, fcntl.LOCK_EX)
print("held", flush=True)
sys.stdin.read()
"""


def test_a_lock_is_refused_while_another_process_holds_it_and_taken_once_it_is_gone(tmp_path,
                                                                                   umask_022):
    holder = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path / LOCK_NAME)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        started = time.monotonic()
        with pytest.raises(LogFileError) as refused:
            RunFolderLock(tmp_path, wait_s=0.3)
        assert time.monotonic() - started >= 0.3  # it waited the time it was given
        assert str(refused.value) == (
            f"{tmp_path}: in use by another malc process (a run, or a resume of it, is still "
            "going); wait for it to end or stop it first")
        assert refused.value.__cause__ is None and refused.value.__suppress_context__
    finally:
        holder.stdin.close()
        holder.wait(timeout=30)
    with RunFolderLock(tmp_path, wait_s=0.0) as lock:
        assert lock.fd is not None and lock.path == tmp_path / LOCK_NAME
        assert fcntl.fcntl(lock.fd, fcntl.F_GETFD) & fcntl.FD_CLOEXEC
        with pytest.raises(OSError):
            os.write(lock.fd, b"x")  # read-only: it never keeps a file system busy writing
    assert lock.fd is None
    assert mode(tmp_path / LOCK_NAME) == 0o644 and (tmp_path / LOCK_NAME).read_bytes() == b""


def test_a_lock_released_while_waited_for_is_taken(tmp_path):
    first = RunFolderLock(tmp_path)
    releaser = threading.Timer(0.3, first.release)
    releaser.start()
    try:
        second = RunFolderLock(tmp_path, wait_s=60.0)  # a loaded host: a generous bound
    finally:
        releaser.join()
    assert second.fd is not None
    second.release()
    second.release()  # idempotent
    assert second.fd is None


def test_the_default_wait_outlasts_a_killed_runs_writer_by_a_poll(tmp_path):
    first = RunFolderLock(tmp_path)
    try:
        started = time.monotonic()
        with pytest.raises(LogFileError):
            RunFolderLock(tmp_path)
        assert 2.0 <= time.monotonic() - started
    finally:
        first.release()


def test_a_lock_in_a_folder_that_cannot_hold_one_is_a_one_line_error(tmp_path):
    with pytest.raises(LogFileError) as refused:
        RunFolderLock(tmp_path / "missing")
    assert str(refused.value) == (f"{tmp_path / 'missing'}: cannot lock the run folder "
                                  "(No such file or directory)")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / LOCK_NAME).symlink_to(tmp_path / "elsewhere")
    with pytest.raises(LogFileError, match="cannot lock the run folder"):
        RunFolderLock(tmp_path / "run")
    assert not (tmp_path / "elsewhere").exists()
