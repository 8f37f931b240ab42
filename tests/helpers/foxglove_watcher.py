"""A person with the Foxglove app open on the live view: connects to a Foxglove WebSocket URL
whenever a server is there, subscribes to every channel, reads until the server goes, and
connects again, until SIGTERM. Each connection is a line ``connected`` in the log it writes.

Run as a script (the tour's shell starts it beside the tour's commands)::

    python tests/helpers/foxglove_watcher.py ws://127.0.0.1:8765 watcher.log
"""

from __future__ import annotations

import os
import signal
import sys
import time

from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from runtime.foxglove.client import FoxgloveClient


def watch(url: str, log_path: str) -> None:
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    with open(log_path, "a", buffering=1) as log:
        log.write(f"pid {os.getpid()}\n")
        while not stopping:
            try:
                client = FoxgloveClient(url, timeout=2.0)
            except OSError:
                time.sleep(0.2)  # no server yet: the app's own reconnect does the same
                continue
            with client:
                try:
                    deadline = time.monotonic() + 5.0
                    while not client.channels and time.monotonic() < deadline:
                        client._receive(0.2)
                    client.subscribe(client.topics())
                    log.write(f"connected {len(client.topics())} channels\n")
                    # Watch until the server goes (a quiet stretch between trials is no end).
                    while not stopping and client.connection.state is State.OPEN:
                        for _ in client.messages(timeout=0.5):
                            if stopping:
                                break
                except (OSError, TimeoutError, ConnectionClosed):
                    pass  # the server went away while we spoke: connect again
            time.sleep(0.2)


if __name__ == "__main__":
    watch(sys.argv[1], sys.argv[2])
