"""Test helpers for a cell: `malc router` processes, daemons that are clients of routers.

Every process started here runs below normal priority (``nice 19``: twenty of them share two
cores with everything else) and is killed by PID when its context ends.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

from tests.helpers.zenoh_sessions import SUMMARY

# A status-only daemon: the daemon's own StatusPublisher as a client of its routers, one trial's
# end published, then nothing but its token until stdin closes or it is killed.
LIGHT_DAEMON = """
import json, sys
from runtime.config import StatusConfig
from runtime.status.publisher import StatusPublisher
arm, connect, summary, extra = sys.argv[1], json.loads(sys.argv[2]), json.loads(sys.argv[3]), \
    sys.argv[4]
config = StatusConfig(listen=[], connect=connect, lease_ms=1000, zenoh_config=extra)
publisher = StatusPublisher(config, arm)
publisher.publish_state("learning", **summary)
print("ready", flush=True)
sys.stdin.read()
publisher.close()
"""

TINY_CONFIG = """\
[arm]
name = "{arm}"
[task]
duration = 0.5
[loop]
clock = "lockstep"
[logs]
enabled = false
[status]
listen = []
connect = {connect}
telemetry_hz = 10.0
"""


def _niced() -> None:
    os.nice(19)


class Process:
    """A child process whose stderr is drained by a thread (a full pipe would stall it)."""

    def __init__(self, args: list[str], *, stdin: bool = False) -> None:
        self.popen = subprocess.Popen(
            args, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=_niced)
        self.err: list[str] = []
        self._reader = threading.Thread(target=self._drain, daemon=True)
        self._reader.start()

    def _drain(self) -> None:
        assert self.popen.stderr is not None
        for line in self.popen.stderr:
            self.err.append(line)

    def wait_stdout(self, expected: str, timeout: float = 60.0) -> None:
        assert self.popen.stdout is not None
        ready, _, _ = select.select([self.popen.stdout], [], [], timeout)
        line = self.popen.stdout.readline() if ready else ""
        if line.strip() != expected:
            self.kill()
            raise AssertionError(f"{self.popen.args[:4]} did not start: {''.join(self.err)}")

    def wait_stderr(self, prefix: str, timeout: float = 60.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.err):
                if line.startswith(prefix):
                    return line
            if self.popen.poll() is not None:
                break
            time.sleep(0.02)
        self.kill()
        raise AssertionError(f"{self.popen.args[:4]} said only {''.join(self.err)!r}")

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait(timeout=30)
        for stream in (self.popen.stdin, self.popen.stdout, self.popen.stderr):
            if stream is not None:
                stream.close()


@contextmanager
def router(endpoint: str, connect: list[str] | None = None,
           zenoh_config: str | None = None) -> Iterator[Process]:
    """``malc router --listen endpoint [--connect ...]``, up when yielded."""
    args = [sys.executable, "-m", "runtime", "router", "--listen", endpoint]
    for other in connect or []:
        args += ["--connect", other]
    if zenoh_config:
        args += ["--zenoh-config", zenoh_config]
    process = Process(args)
    try:
        process.wait_stderr("malc router: ")
        yield process
    finally:
        process.kill()


def start_light(arm: str, connect: list[str], zenoh_config: str = "") -> Process:
    process = Process([sys.executable, "-c", LIGHT_DAEMON, arm, json.dumps(connect),
                       json.dumps(SUMMARY), zenoh_config], stdin=True)
    process.wait_stdout("ready")
    return process


def start_run(arm: str, connect: list[str], folder: Path) -> Process:
    """``malc run TINY --fast --forever``: a real lockstep daemon, a client of ``connect``."""
    config = folder / f"{arm}.toml"
    config.write_text(TINY_CONFIG.format(arm=arm, connect=json.dumps(connect)))
    return Process([sys.executable, "-m", "runtime", "run", str(config), "--fast", "--forever"])


@contextmanager
def processes() -> Iterator[list[Process]]:
    """A list to put processes in; every one is killed when the context ends."""
    started: list[Process] = []
    with ExitStack() as stack:
        stack.callback(lambda: [p.kill() for p in started])
        yield started
