"""The ``malc`` command's launcher (``runtime/cli/malc``): Ctrl-C while malc starts is a quiet 130.

Real signals, sent at many delays after ``malc run`` was started, to the command as pip
installed it: most land in Python's own start-up or in malc's imports (tenths of a second, more
on a loaded host), where an unblocked interpreter dies with "Fatal Python error:
init_import_site", a KeyboardInterrupt traceback, or of the signal itself. Part of them are sent
with the CPUs kept busy by other processes. Only bounds a loaded host meets are asserted.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

LAUNCHER = Path(sys.executable).parent / "malc"
DELAYS = (0.02, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 1.0)


def _installed() -> bool:
    try:
        return LAUNCHER.read_bytes().startswith(b"#!/bin/sh")
    except OSError:
        return False


pytestmark = pytest.mark.skipif(not _installed(), reason=f"{LAUNCHER}: the launcher is not "
                                "installed in this environment (pip install -e . installs it)")


def interrupted(tmp_path: Path, delay: float, *, signum: int = signal.SIGINT,
                launcher: Path = LAUNCHER, env: dict | None = None) -> tuple[int, str]:
    """Start ``malc run`` through ``launcher``, send ``signum`` after ``delay`` seconds; its
    exit code and stderr."""
    logs = tmp_path / f"logs-{delay}-{signum}"
    process = subprocess.Popen(
        [str(launcher), "run", "--fast", "--no-status", "--logs", str(logs)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, **(env or {})})
    try:
        time.sleep(delay)
        process.send_signal(signum)
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    return process.returncode, stderr


def assert_quiet_130(code: int, stderr: str) -> None:
    assert code == 130, (code, stderr)
    assert "Traceback" not in stderr and "Fatal Python error" not in stderr, stderr
    # Quiet: malc's own lines only ("malc: interrupted", or a run's header and stop).
    assert all(line.startswith("malc") for line in stderr.splitlines()), stderr


@pytest.fixture
def busy():
    """Two processes spinning on the CPUs for as long as the test runs."""
    spinners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        yield
    finally:
        for spinner in spinners:
            spinner.kill()
            spinner.wait()


@pytest.mark.parametrize("delay", DELAYS)
def test_ctrl_c_while_malc_starts_is_a_quiet_130(tmp_path, delay):
    assert_quiet_130(*interrupted(tmp_path, delay))


def test_ctrl_c_while_malc_starts_on_a_loaded_host_is_a_quiet_130(tmp_path, busy):
    for delay in DELAYS[::2]:
        assert_quiet_130(*interrupted(tmp_path, delay))


def test_sigterm_while_malc_starts_is_a_quiet_130(tmp_path):
    assert_quiet_130(*interrupted(tmp_path, 0.2, signum=signal.SIGTERM))


def test_malc_unblocks_the_signals_once_its_handler_is_in(tmp_path):
    # The run that started with both signals blocked has them unblocked (a second Ctrl-C
    # still counts), and its log writer, started after, never had them blocked.
    logs = tmp_path / "logs"
    process = subprocess.Popen(
        [str(LAUNCHER), "run", "--fast", "--forever", "--no-status", "--logs", str(logs)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not list(logs.glob("*/trial-0000.mcap*")):
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        # malc and its log writer (multiprocessing's resource tracker blocks them itself).
        writers = [pid for pid in _children(process.pid)
                   if b"_writer_process" in Path(f"/proc/{pid}/cmdline").read_bytes()]
        assert len(writers) == 1
        for pid in (process.pid, *writers):
            blocked = int(_status(pid)["SigBlk"], 16)
            assert not blocked & (1 << (signal.SIGINT - 1) | 1 << (signal.SIGTERM - 1)), pid
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=120)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, stderr
    assert "stopped by SIGINT" in stderr and "Traceback" not in stderr


def _status(pid: int) -> dict[str, str]:
    lines = Path(f"/proc/{pid}/status").read_text().splitlines()
    return dict(line.split(":\t", 1) for line in lines if ":\t" in line)


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        found.extend(int(child) for child in text)
    return found


def test_the_launcher_through_a_symbolic_link_from_another_folder(tmp_path):
    link = tmp_path / "bin" / "malc"
    link.parent.mkdir()
    link.symlink_to(LAUNCHER)
    done = subprocess.run([str(link), "--version"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and done.stdout.startswith("malc "), done.stderr
    assert_quiet_130(*interrupted(tmp_path, 0.2, launcher=link))


def test_without_gnu_env_the_launcher_blocks_the_signals_with_perl(tmp_path):
    # An env without --block-signal (BSD, macOS, coreutils before 8.31) earlier on the PATH.
    # Perl's own start-up, before it blocks them, is not covered: the signals come after it
    # (the fake env is a shell script, slow on a loaded host).
    if subprocess.run(["perl", "-MPOSIX", "-e", "1"], capture_output=True).returncode:
        pytest.skip("no perl with POSIX here")
    fake = tmp_path / "fake"
    fake.mkdir()
    env_path = subprocess.run(["sh", "-c", "command -v env"], capture_output=True,
                              text=True).stdout.strip()
    (fake / "env").write_text(
        "#!/bin/sh\n"
        'case "$1" in --block-signal*) echo "env: unrecognized option" >&2; exit 125;; esac\n'
        f'exec {env_path} "$@"\n')
    (fake / "env").chmod(0o755)
    path = {"PATH": f"{fake}:{os.environ['PATH']}"}
    for delay in (0.5, 1.0):
        assert_quiet_130(*interrupted(tmp_path, delay, env=path))
