"""``malc router``: a Zenoh router for a cell of arms, as a Python session in router mode.

The ``zenohd`` binary does the same job where a user has it (it is not on PyPI); this is the
same zenoh library's router, configured as malc configures every session
(``runtime.status.session.build_config``): exactly the listen endpoints given (loopback
``tcp/127.0.0.1:7447`` by default), multicast and gossip scouting off, the 1 s lease, and a
zenoh configuration file handed through for TLS and user/password authentication.

Daemons with ``status.listen = []`` and ``status.connect`` set are its clients; monitors (peers)
connect to it and see every arm it knows. Two routers linked to each other (the second started
with ``--connect`` to the first) let every daemon and monitor hold a second route: a daemon
fails over to its other router in milliseconds when one goes.

Health: the admin space is on and read-only (``adminspace/permissions``: read, not write), so
anyone on the cell can ``get @/<zid>/router`` (its locators and sessions, as zenoh's JSON) and
nobody can change the router's configuration through it. The router prints one line on stderr
when it starts and one per session that links or leaves.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

import zenoh

from runtime.errors import BadInput
from runtime.status.session import build_config, open_session

DEFAULT_LISTEN = ["tcp/127.0.0.1:7447"]


def router_config(
    listen: list[str], connect: list[str], *, zenoh_config: str = "", lease_ms: int = 1000
) -> zenoh.Config:
    """The router's zenoh configuration: ``build_config`` in router mode, admin space read-only.

    ``listen = []`` is refused: a router nobody can reach routes nothing.
    """
    if not listen:
        raise BadInput("router: --listen: at least one endpoint is needed")
    config = build_config(listen, connect, lease_ms=lease_ms, mode="router",
                          zenoh_config=zenoh_config, what="router")
    for key, value in (("adminspace/enabled", True), ("adminspace/permissions/read", True),
                       ("adminspace/permissions/write", False)):
        config.insert_json5(key, json.dumps(value))
    return config


class Router:
    """An open router session (a context manager); ``health()`` reads its admin space."""

    def __init__(
        self, listen: list[str], connect: list[str] | None = None, *, zenoh_config: str = "",
        lease_ms: int = 1000,
    ) -> None:
        self.listen = list(listen)
        config = router_config(self.listen, list(connect or []), zenoh_config=zenoh_config,
                               lease_ms=lease_ms)
        self.session = open_session(config, f"router ({', '.join(self.listen)})")
        self.zid = str(self.session.zid())

    def __enter__(self) -> Router:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def health(self, timeout: float = 2.0) -> dict[str, Any]:
        """The router's own admin-space record ``@/<zid>/router``: locators, sessions, version."""
        for reply in self.session.get(f"@/{self.zid}/router", timeout=timeout):
            if reply.ok is not None:
                document = json.loads(reply.ok.payload.to_bytes())
                return document if isinstance(document, dict) else {}
        return {}

    def close(self) -> None:
        if not self.session.is_closed():
            self.session.close()


def run_router(
    listen: list[str], connect: list[str], *, zenoh_config: str = "", lease_ms: int = 1000,
    err: TextIO = sys.stderr, until: Callable[[], bool] = lambda: False,
) -> None:
    """Route until ``until()`` or SIGINT/SIGTERM (raised as ``KeyboardInterrupt``).

    One line on ``err`` when up (its id, endpoints, where its health is read), then one per
    session that links or leaves.
    """
    with Router(listen, connect, zenoh_config=zenoh_config, lease_ms=lease_ms) as router:
        linked: set[str] = set()
        lock = threading.Lock()

        def on_transport(event: zenoh.TransportEvent) -> None:
            remote = event.transport
            zid = str(remote.zid)
            with lock:
                joined = event.kind == zenoh.SampleKind.PUT
                (linked.add if joined else linked.discard)(zid)
                print(f"malc router: {str(remote.whatami).lower()} {zid[:8]} "
                      f"{'linked' if joined else 'left'} ({len(linked)} linked)", file=err,
                      flush=True)

        print(f"malc router: {router.zid} routing on {', '.join(listen)}"
              + (f", linked to {', '.join(connect)}" if connect else "")
              + f"; health (read-only): get @/{router.zid}/router", file=err, flush=True)
        listener = router.session.info.declare_transport_events_listener(on_transport)
        restore = _sigterm_as_interrupt()
        try:
            while not until():
                time.sleep(0.1)
        finally:
            restore()
            listener.undeclare()


def _sigterm_as_interrupt() -> Callable[[], None]:
    """SIGTERM stops the router like Ctrl-C; returns the function restoring the old handler."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, interrupt)

    def restore() -> None:
        signal.signal(signal.SIGTERM, old)

    return restore
