"""Test helpers for status: free loopback ports, plain zenoh sessions, daemon subprocesses.

The plain session is built with zenoh's own API, not malc's, so tests check what any zenoh
program sees. Every process started here is killed by PID when its context ends.
"""

from __future__ import annotations

import json
import os
import select
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager

import zenoh

SUMMARY = {
    "run_id": "run-test", "arm": "", "trial": 3, "law": "mac", "ticks": 1001,
    "max_error": [0.01, 0.02], "rms_error": [0.005, 0.01], "converged": False,
    "aborted": False, "abort_reason": None, "overruns": 2, "lateness_p50_ns": 100,
    "lateness_p99_ns": 2500, "lateness_max_ns": 90_000, "missed_replies": 0,
}

# A daemon: a StatusPublisher that publishes one trial's end, says "ready", and lives until its
# stdin closes (then closes cleanly) or it is killed.
DAEMON = """
import json, sys
from runtime.config import StatusConfig
from runtime.status.publisher import StatusPublisher
arm, endpoint, summary = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
publisher = StatusPublisher(StatusConfig(listen=[endpoint], lease_ms=1000), arm)
publisher.publish_state("learning", **summary)
print("ready", flush=True)
sys.stdin.read()
publisher.close()
"""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def plain_session(connect: list[str]) -> zenoh.Session:
    """A zenoh peer that listens nowhere, scouting off, 1 s lease, connected to ``connect``."""
    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("listen/endpoints", "[]")
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("transport/link/tx/lease", "1000")
    session = zenoh.open(config)
    deadline = time.monotonic() + 5.0
    while not list(session.info.peers_zid()) and time.monotonic() < deadline:
        time.sleep(0.005)
    return session


def wait_for(condition, timeout: float = 5.0, step: float = 0.01) -> float:
    """Seconds until ``condition()`` is true; raises AssertionError after ``timeout``."""
    start = time.monotonic()
    while not condition():
        if time.monotonic() - start > timeout:
            raise AssertionError(f"condition not met within {timeout} s")
        time.sleep(step)
    return time.monotonic() - start


@contextmanager
def daemon(arm: str, port: int, summary: dict | None = None) -> Iterator[subprocess.Popen]:
    """A status daemon process for ``arm`` on 127.0.0.1:``port``, ready when yielded."""
    process = subprocess.Popen(
        [sys.executable, "-c", DAEMON, arm, loopback(port), json.dumps(summary or SUMMARY)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        ready, _, _ = select.select([process.stdout], [], [], 20.0)
        line = process.stdout.readline() if ready else ""
        if line.strip() != "ready":
            process.kill()
            raise AssertionError(f"daemon {arm} did not start: {process.stderr.read()}")
        yield process
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=10)
        for stream in (process.stdin, process.stdout, process.stderr):
            stream.close()


def listening_sockets(pid: int | None = None) -> list[tuple[str, str, int]]:
    """``(protocol, address, port)`` of every TCP socket in LISTEN and every bound UDP socket
    the process owns (from /proc, IPv4 and IPv6, addresses as hex like the kernel shows them)."""
    pid = os.getpid() if pid is None else pid
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for proto in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/{pid}/net/{proto}") as table:
            next(table)
            for line in table:
                fields = line.split()
                local, state, inode = fields[1], fields[3], fields[9]
                listening = state == "0A" if proto.startswith("tcp") else True
                if inode in inodes and listening:
                    address, port = local.split(":")
                    found.append((proto, address, int(port, 16)))
    return found


LOOPBACK_HEX = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1 and ::1
