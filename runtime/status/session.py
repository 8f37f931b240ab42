"""Zenoh sessions for malc status: built from ``StatusConfig``, loopback only unless configured.

Every session malc opens is a *peer* with multicast and gossip scouting off, so it talks only to
the endpoints named in its configuration, and with ``listen/endpoints`` always set (a zenoh peer
otherwise listens on every interface). The lease ``transport/link/tx/lease`` is
``StatusConfig.lease_ms`` (1000 ms by default) on the daemon and the monitor alike, so a hung
daemon's liveliness token goes within about a second; a killed one's goes within milliseconds
when its TCP link drops.

Topology: one listen port per arm. A daemon listens on exactly its ``status.listen`` endpoints
(default ``tcp/127.0.0.1:7447``) and a taken port is a one-line ``BadInput``, never a silent
fallback. Two arms on one host therefore take consecutive ports: the first keeps the default,
the second sets ``status.listen = ["tcp/127.0.0.1:7448"]``, and so on. ``malc monitor`` connects
by default to every port of ``LOCAL_PORTS`` (7447 to 7456 on 127.0.0.1) and retries the ones not
up yet, so up to ten arms on one host are seen with no monitor options, each independently of the
others' lifetimes (a daemon that joined another one's port would vanish with it).

A cell (any number of arms, any number of hosts): ``malc router`` (``runtime.status.router``)
and daemons with ``status.listen = []`` and ``status.connect`` set to one or two routers: each
daemon is then a zenoh *client* of its routers and listens on nothing; ``malc monitor --connect
ROUTER`` sees every arm the routers know. ``status.zenoh_config`` hands a zenoh configuration
file through (TLS, user and password). runtime/status/CELL.md has the whole picture.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import zenoh

from runtime.config import StatusConfig
from runtime.errors import BadInput

DEFAULT_PORT = 7447
LOCAL_PORTS = range(DEFAULT_PORT, DEFAULT_PORT + 10)
LOCAL_ENDPOINTS = [f"tcp/127.0.0.1:{port}" for port in LOCAL_PORTS]

# <protocol>/<address>[?<metadata>][#<config>]: zenoh's endpoint syntax, checked before zenoh sees
# it so the user gets a message naming the endpoint instead of a Rust source location.
_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|ws|unixsock-stream)/[^/\s]+$")


def check_endpoint(endpoint: str, key: str) -> str:
    """``endpoint`` if it looks like a zenoh endpoint, else ``BadInput`` naming ``key``."""
    base = endpoint.split("?", 1)[0].split("#", 1)[0]
    if not _ENDPOINT.match(base):
        raise BadInput(f"{key}: {endpoint!r} is not a zenoh endpoint (e.g. tcp/127.0.0.1:7447)")
    return endpoint


def build_config(
    listen: list[str], connect: list[str], *, lease_ms: int = 1000, mode: str = "peer",
    zenoh_config: str = "", what: str = "status",
) -> zenoh.Config:
    """A zenoh configuration (``mode``: peer, client or router) on exactly these endpoints,
    scouting off, timestamps on (the AdvancedPublisher's cache needs them).

    ``listen = []`` opens no listening socket at all (the monitor's case). ``zenoh_config`` is a
    zenoh configuration file (JSON5) to start from, for what malc does not set itself: TLS
    certificates (``transport/link/tls``), user and password (``transport/auth/usrpwd``); the
    keys below override the file's. ``what`` names the setting in error messages.
    """
    for endpoint in listen:
        check_endpoint(endpoint, f"{what}.listen")
    for endpoint in connect:
        check_endpoint(endpoint, f"{what}.connect")
    config = read_zenoh_config(zenoh_config, f"{what}.zenoh_config")
    settings = {
        "mode": mode,
        "listen/endpoints": list(listen),
        "connect/endpoints": list(connect),
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
        # No scouting, so nothing to wait for: open at once (the default delay is 500 ms).
        "scouting/delay": 0,
        "transport/link/tx/lease": int(lease_ms),
        "timestamping/enabled": True,
    }
    for key, value in settings.items():
        config.insert_json5(key, json.dumps(value))
    return config


def read_zenoh_config(path: str, key: str) -> zenoh.Config:
    """The zenoh configuration file at ``path`` (an empty path: zenoh's defaults); a file that
    is missing or that zenoh refuses is one line of ``BadInput`` naming ``key``."""
    if not path:
        return zenoh.Config()
    if not Path(path).is_file():
        raise BadInput(f"{key}: {path}: no such file")
    try:
        return zenoh.Config.from_file(path)
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise BadInput(f"{key}: {path}: not a zenoh configuration ({_config_reason(exc)})"
                       ) from None


def _config_reason(exc: Exception) -> str:
    """zenoh's complaint about a configuration file, without its parser's drawing."""
    text = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", str(exc))
    quoted = re.search(r'msg: "(.*?)", location: Some\(Location \{ line: (\d+)', text)
    if quoted:
        return f"line {quoted.group(2)}: {quoted.group(1)}"
    expected = re.search(r"-->\s*(\d+):\d+.*=\s*(.*)$", text, re.S)
    if expected:
        return f"line {expected.group(1)}: {' '.join(expected.group(2).split())}"
    return " ".join(text.split())


def daemon_mode(config: StatusConfig) -> str:
    """``client`` of its routers when the daemon listens nowhere and connects somewhere
    (``listen = []``, ``connect`` set), else ``peer`` (today's one listen port per arm).

    A client holds one link, to the first of its ``connect`` endpoints that answers, and moves
    to the next when that router goes: the routers carry its traffic to every monitor.
    """
    return "client" if not config.listen and config.connect else "peer"


def daemon_config(config: StatusConfig) -> zenoh.Config:
    """The daemon's session: listens on ``config.listen``, connects to ``config.connect``."""
    return build_config(config.listen, config.connect, lease_ms=config.lease_ms,
                        mode=daemon_mode(config), zenoh_config=config.zenoh_config)


def monitor_config(
    connect: list[str] | None, *, lease_ms: int = 1000, zenoh_config: str = ""
) -> zenoh.Config:
    """The monitor's session: listens nowhere, connects to ``connect`` (default LOCAL_ENDPOINTS).

    A peer, so that it holds a link to every endpoint given: daemons listening on their ports
    and routers alike (a peer behind a router is served by it; two routers give two links).
    """
    config = build_config([], list(connect) if connect else LOCAL_ENDPOINTS, lease_ms=lease_ms,
                          zenoh_config=zenoh_config, what="monitor")
    # An endpoint not up yet is tried again every 0.1 s at first, then at most every second
    # (zenoh's default backs off from 1 s to 4 s: a daemon that opens its port a moment after
    # `malc monitor --once --timeout 5` started could be missed).
    config.insert_json5("connect/retry", json.dumps(
        {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
    return config


def open_session(config: zenoh.Config, what: str) -> zenoh.Session:
    """Open a zenoh session, turning zenoh's failure into one line of ``BadInput``."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        raise BadInput(f"{what}: cannot open the zenoh session: {_reason(str(exc))}") from exc


def _reason(message: str) -> str:
    """zenoh's error text without its Rust source locations, on one line."""
    message = re.sub(r"\s*at /\S+\.rs:\d+\.?", "", message)
    inner = re.search(r"\[([^\[\]]*(?:in use|refused|invalid)[^\[\]]*)\]", message)
    text = inner.group(1) if inner else message
    if "Unable to connect to any of" in text:
        endpoints = ", ".join(re.findall(r"Single\(([^)]*)\)", text))
        text = (f"no router answered at {endpoints} (a client needs its router up first:"
                " malc router; or check status.connect and status.zenoh_config)")
    if "Address already in use" in text:
        text += (" (another malc daemon? give this arm its own status.listen port;"
                 f" malc monitor watches 127.0.0.1:{LOCAL_PORTS[0]}-{LOCAL_PORTS[-1]})")
    return " ".join(text.split())
