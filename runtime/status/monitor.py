"""``malc monitor``: every arm's status, from the daemons' Zenoh keys.

The monitor is a zenoh peer that listens nowhere and connects to the given endpoints, by
default to every port of ``runtime.status.session.LOCAL_PORTS`` on 127.0.0.1 (one port per arm
on this host, see ``runtime.status.session``); ports not up yet are retried, so arms started
later appear. It never listens, so it can never take a daemon's port.

What it shows per arm (``ArmView.row``): state, the task (of the last ended trial, or the one
playing), the last ended trial's index, maximum error per joint in degrees, converged, lateness
p99 and overruns; alive or gone from the liveliness token
(a killed daemon is gone within milliseconds, a hung one within the 1 s lease); and the age of
the last message. While a trial runs, telemetry adds its progress and the running maximum error.

- ``snapshot``: the current picture, from ``get`` on ``<prefix>/*/status`` (the queryables) and
  on the liveliness tokens ``<prefix>/*/alive``; ``first_picture`` (``--once``) asks again until
  an arm has answered or the timeout, so a daemon that is still starting is waited for.
- ``watch``: subscribers on status, telemetry and liveliness, the table redrawn in place about
  5 times a second on a terminal (ANSI), or one line per change otherwise; ``json=True`` prints
  each changed row as one JSON object per line.

Ages are measured on this machine's wall clock: from the moment a message was received, or for
a status obtained by ``get`` or from a publisher's cache (received more than ``STALE_S`` after it
was sent) from its ``time_ns`` (the sender's clock).

Routers (``malc monitor --connect ROUTER``, ``runtime.status.router``): the monitor is served by
every router it connects to and follows them with zenoh's transport events. When a router goes,
every arm whose token went with it (within ``LOSS_WINDOW_S``) is shown ``lost`` (``alive``
null), not ``gone``, with its last status: the arm's daemon is unreachable, not known dead. The
rows turn alive again when the tokens come back (a daemon fails over to its second router in
milliseconds, or reconnects when the router is back); an arm still missing ``REJOIN_S`` after a
router is up again is shown ``gone``. Router changes are printed too: a line per change, in
``--json`` an object ``{"router": ..., "zid": ..., "connected": ...}``.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, TextIO

import zenoh
import zenoh.ext

from runtime.status.session import monitor_config, open_session
from runtime.status.telemetry import Telemetry

REDRAW_S = 0.2
#: A status received this long after its ``time_ns`` came from a cache: it ages from when sent.
STALE_S = 1.0
#: Tokens that go within this long of a router's link are the router's loss, not the arms' (a
#: router's tokens all go within milliseconds of its link; a daemon that dies this close to
#: its router shows lost, then gone after ``REJOIN_S``).
LOSS_WINDOW_S = 0.5
#: An arm not back this long after a router is up again is gone (a client daemon retries its
#: routers every few seconds at most).
REJOIN_S = 10.0
#: An arm first heard of this long ago is still joining: its status and its token come on
#: separate keys, in either order.
JOIN_S = 1.0
COLUMNS = (
    ("ARM", 10), ("STATE", 14), ("TASK", 8), ("TRIAL", 5), ("MAX ERR deg", 16), ("CONV", 4),
    ("P99 us", 8), ("OVERRUNS", 8), ("ALIVE", 5), ("AGE s", 6),
)


@dataclass
class ArmView:
    """What the monitor knows of one arm: its last status, last telemetry and liveliness."""

    arm: str
    status: dict[str, Any] = field(default_factory=dict)
    telemetry: Telemetry | None = None
    alive: bool | None = False  # None: unreachable since a router went (shown "lost")
    last_ns: int = 0
    appeared: float = field(default_factory=time.monotonic)
    lost_at: float = 0.0  # when its token went, or a router's loss took it (monotonic)
    had_token: bool = False  # its liveliness token was seen at least once

    def heard(self, at_ns: int) -> None:
        self.last_ns = max(self.last_ns, at_ns)

    def row(self, now_ns: int) -> dict[str, Any]:
        """The arm's row: the fields of ``--json``, ``None`` where nothing is known yet."""
        s = self.status
        state = s.get("state")
        row: dict[str, Any] = {
            "arm": self.arm,
            "alive": self.alive,
            "state": state,
            "task": s.get("task"),
            "trial": s.get("trial"),
            "run_id": s.get("run_id"),
            "law": s.get("law"),
            "max_error_deg": _degrees(s.get("max_error")),
            "converged": s.get("converged"),
            "abort_reason": s.get("abort_reason"),
            "lateness_p99_us": _micro(s.get("lateness_p99_ns")),
            "overruns": s.get("overruns"),
            "age_s": round((now_ns - self.last_ns) / 1e9, 1) if self.last_ns else None,
            "replay": bool(s.get("replay", False)),
        }
        t = self.telemetry
        if state == "running" and t is not None and t.trial != s.get("trial"):
            row["running"] = {
                "trial": t.trial,
                "task": t.task or None,
                "tick": t.tick,
                "ticks": t.ticks,
                "max_error_deg": _degrees(t.max_error),
            }
        return row


def _degrees(radians: list[float | None] | None) -> list[float | None] | None:
    if radians is None:
        return None
    return [None if x is None else round(math.degrees(x), 3) for x in radians]


def _micro(ns: int | None) -> float | None:
    return None if ns is None else round(ns / 1000.0, 1)


@dataclass
class RouterView:
    """A router the monitor is (or was) linked to: its zenoh id and the endpoint reached."""

    zid: str
    endpoint: str | None
    connected: bool

    def row(self) -> dict[str, Any]:
        return {"router": self.endpoint, "zid": self.zid, "connected": self.connected}


class Picture:
    """Every arm seen, fed from zenoh's callback threads (hence the lock)."""

    def __init__(self, prefix: str = "malc") -> None:
        self.prefix = prefix
        self.arms: dict[str, ArmView] = {}
        self.routers: dict[str, RouterView] = {}
        self._asked: dict[str, float] = {}
        self._lock = threading.Lock()
        self._router_lost_at = -1e9
        self._router_up_at = -1e9

    def _arm_of(self, key: str) -> str | None:
        parts = key.split("/")
        head = self.prefix.split("/")
        if len(parts) != len(head) + 2 or parts[: len(head)] != head:
            return None
        return parts[len(head)]

    def _view(self, arm: str) -> ArmView:
        view = self.arms.get(arm)
        if view is None:
            view = self.arms[arm] = ArmView(arm)
        return view

    def on_status(self, key: str, payload: bytes, received_ns: int | None = None) -> None:
        """A status message; ``received_ns`` None means an answer to ``get`` (age from its time)."""
        arm = self._arm_of(key)
        message = _json(payload)
        if arm is None or message is None:
            return
        with self._lock:
            view = self._view(arm)
            sent = int(message.get("time_ns") or 0)
            if sent < int(view.status.get("time_ns") or 0):
                return  # a get reply older than what a subscriber already delivered
            view.status = message
            cached = received_ns is None or (sent and received_ns - sent > STALE_S * 1e9)
            view.heard(sent if cached else int(received_ns or 0))

    def on_telemetry(self, key: str, payload: bytes, received_ns: int) -> None:
        arm = self._arm_of(key)
        message = _json(payload)
        if arm is None or message is None:
            return
        try:
            telemetry = Telemetry.decode(message)
        except ValueError:
            telemetry = None  # not malc's telemetry (a field missing): heard, not shown
        with self._lock:
            view = self._view(arm)
            if telemetry is not None:
                view.telemetry = telemetry
            view.heard(received_ns)

    def on_alive(self, key: str, alive: bool) -> None:
        """A token came (``alive``) or went: gone, or lost with a router that just went."""
        arm = self._arm_of(key)
        if arm is None:
            return
        now = time.monotonic()
        with self._lock:
            view = self._view(arm)
            if alive:
                view.alive = view.had_token = True
                self._asked.pop(arm, None)
            elif self._routers_down(now):
                view.alive, view.lost_at = None, now
            else:
                view.alive, view.lost_at = False, now

    def _routers_down(self, now: float) -> bool:
        """Whether a router went just now, or every router the monitor had is gone."""
        if now - self._router_lost_at < LOSS_WINDOW_S:
            return True
        return bool(self.routers) and not any(r.connected for r in self.routers.values())

    def on_router(self, zid: str, connected: bool, endpoint: str | None = None) -> None:
        """A router's link opened or closed (zenoh's transport events)."""
        now = time.monotonic()
        with self._lock:
            # Known by the endpoint reached: a router restarted there (a new zid) is the same.
            known = next((k for k, r in self.routers.items() if r.zid == zid), None)
            where = endpoint or (self.routers[known].endpoint if known else None)
            if known is not None:
                del self.routers[known]
            self.routers[where or zid] = RouterView(zid, where, connected)
            if connected:
                self._router_up_at = now
            else:
                self._router_lost_at = now
                # Arms whose tokens went a moment before the router's own event are its too.
                for view in self.arms.values():
                    if view.alive is False and now - view.lost_at < LOSS_WINDOW_S:
                        view.alive = None

    def expire(self, now: float | None = None) -> None:
        """Arms lost with a router and not back ``REJOIN_S`` after a router is up: gone."""
        now = time.monotonic() if now is None else now
        with self._lock:
            if not any(r.connected for r in self.routers.values()):
                return
            for view in self.arms.values():
                if view.alive is None and now - max(view.lost_at, self._router_up_at) > REJOIN_S:
                    view.alive = False

    def router_rows(self) -> list[dict[str, Any]]:
        with self._lock:
            return [self.routers[key].row() for key in sorted(self.routers)]

    def take_silent(self, again_s: float = 2.0) -> list[str]:
        """Alive arms with no status yet, not asked in the last ``again_s`` seconds."""
        now = time.monotonic()
        with self._lock:
            silent = [
                arm for arm, view in self.arms.items()
                if view.alive and not view.status and now - self._asked.get(arm, -1e9) > again_s
            ]
            self._asked.update(dict.fromkeys(silent, now))
            return silent

    def undecided(self, arm: str, now: float | None = None) -> bool:
        """Whether ``arm`` has no token and it is too early to call it gone.

        Its token went less than ``LOSS_WINDOW_S`` ago: its router's own event may still follow
        and make it ``lost`` (the tokens of a router's arms often go a moment before its link).
        Or it was first heard of by its status less than ``JOIN_S`` ago: its token is on the way.
        """
        now = time.monotonic() if now is None else now
        with self._lock:
            view = self.arms.get(arm)
            if view is None or view.alive is not False:
                return False
            if view.had_token:
                return now - view.lost_at < LOSS_WINDOW_S
            return now - view.appeared < JOIN_S

    def young(self, arm: str, seconds: float = JOIN_S) -> bool:
        """Whether ``arm`` was first seen less than ``seconds`` ago."""
        with self._lock:
            view = self.arms.get(arm)
            return view is not None and time.monotonic() - view.appeared < seconds

    def rows(self, now_ns: int | None = None) -> list[dict[str, Any]]:
        now = time.time_ns() if now_ns is None else now_ns
        with self._lock:
            return [self.arms[arm].row(now) for arm in sorted(self.arms)]


def _json(payload: bytes) -> dict[str, Any] | None:
    try:
        message = json.loads(payload)
    except ValueError:
        return None
    return message if isinstance(message, dict) else None


@contextmanager
def monitor_session(
    connect: list[str] | None, lease_ms: int = 1000, zenoh_config: str = ""
) -> Iterator[zenoh.Session]:
    """The monitor's session (listens nowhere), closed on exit."""
    endpoints = ", ".join(connect) if connect else "127.0.0.1 ports 7447-7456"
    config = monitor_config(connect, lease_ms=lease_ms, zenoh_config=zenoh_config)
    session = open_session(config, f"monitor ({endpoints})")
    try:
        yield session
    finally:
        session.close()


def wait_for_peers(session: zenoh.Session, timeout: float, settle: float = 0.1) -> int:
    """Wait until the session's peers and routers stop changing for ``settle`` s (or
    ``timeout``); their count."""
    deadline = time.monotonic() + timeout
    count, since = 0, time.monotonic()
    info = session.info
    while time.monotonic() < deadline:
        now_count = len(list(info.peers_zid())) + len(list(info.routers_zid()))
        if now_count != count:
            count, since = now_count, time.monotonic()
        elif count and time.monotonic() - since >= settle:
            break
        time.sleep(0.005)
    return count


def snapshot(session: zenoh.Session, prefix: str = "malc", timeout: float = 1.0) -> Picture:
    """The current picture from the queryables and the liveliness tokens.

    Waits for the connections to settle (at most ``timeout``), then asks; each ``get`` returns
    when every connected daemon has answered or after the time left.
    """
    start = time.monotonic()
    wait_for_peers(session, timeout)
    left = max(0.1, timeout - (time.monotonic() - start))
    picture = Picture(prefix)
    for reply in session.liveliness().get(f"{prefix}/*/alive", timeout=left):
        if reply.ok is not None:
            picture.on_alive(str(reply.ok.key_expr), True)
    for reply in session.get(f"{prefix}/*/status", timeout=left):
        if reply.ok is not None:
            picture.on_status(str(reply.ok.key_expr), reply.ok.payload.to_bytes())
    return picture


def first_picture(
    session: zenoh.Session, prefix: str = "malc", timeout: float = 1.0, again_s: float = 0.25
) -> Picture:
    """``--once``: the picture as soon as an arm has answered with its status, asking again
    every ``again_s`` until ``timeout`` (a daemon takes seconds to start: its port opens, then
    its status). At the timeout, what there is: maybe an arm alive without a status yet, maybe
    nothing."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        picture = snapshot(session, prefix, max(0.1, min(left, 1.0)))
        if any(row["state"] is not None for row in picture.rows()):
            return picture
        left = deadline - time.monotonic()
        if left <= 0:
            return picture
        time.sleep(min(again_s, left))


def subscribe(session: zenoh.Session, picture: Picture) -> list[Any]:
    """Feed ``picture`` from status, telemetry, liveliness and the routers' links; returns what
    to undeclare.

    Status comes through a ``zenoh.ext`` AdvancedSubscriber: each daemon's cached last status
    at once (history, late publishers too), and any status missed while a router was down
    (recovery by the publishers' heartbeat).
    """
    prefix = picture.prefix

    def status(sample: zenoh.Sample) -> None:
        picture.on_status(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def telemetry(sample: zenoh.Sample) -> None:
        picture.on_telemetry(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

    def alive(sample: zenoh.Sample) -> None:
        picture.on_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def transport(event: zenoh.TransportEvent) -> None:
        remote = event.transport
        if remote.whatami != zenoh.WhatAmI.ROUTER:
            return
        zid = str(remote.zid)
        endpoint = next((link.dst for link in session.info.links() if str(link.zid) == zid),
                        None)
        picture.on_router(zid, event.kind == zenoh.SampleKind.PUT, endpoint)

    # Routers first: a token that goes with its router must find the router gone.
    routers = session.info.declare_transport_events_listener(transport, history=True)
    return [
        routers,
        zenoh.ext.declare_advanced_subscriber(
            session, f"{prefix}/*/status", status,
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
            recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
        ),
        session.declare_subscriber(f"{prefix}/*/telemetry", telemetry),
        session.liveliness().declare_subscriber(f"{prefix}/*/alive", alive, history=True),
    ]


def ask_silent_arms(session: zenoh.Session, picture: Picture) -> None:
    """Ask the queryable of every alive arm with no status yet (idle since before we connected).

    Called from the redraw loop rather than the liveliness callback: a daemon's token arrives as
    soon as its link is up, which is when its queryable can first be reached.
    """

    def answer(reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            picture.on_status(str(reply.ok.key_expr), reply.ok.payload.to_bytes())

    for arm in picture.take_silent():
        session.get(f"{picture.prefix}/{arm}/status", answer, timeout=2.0)


def format_header() -> str:
    return "  ".join(name.ljust(width) for name, width in COLUMNS).rstrip()


def format_row(row: dict[str, Any]) -> str:
    """One table line of ``row``; ``-`` where nothing is known yet."""
    state = row["state"] or "-"
    max_error = row["max_error_deg"]
    running = row.get("running")
    if running and running.get("ticks"):
        state = f"running {100 * (running['tick'] + 1) // running['ticks']}%"
    if row["replay"]:
        state += " (replay)"
    task = row.get("task")
    if running and running.get("task"):
        task = running["task"]  # the task playing now; its trial is still the last ended one's
    cells = [
        row["arm"],
        state,
        _cell(task),
        _cell(row["trial"]),
        "-" if max_error is None else " ".join("-" if x is None else f"{x:.3f}" for x in max_error),
        {True: "yes", False: "no", None: "-"}[row["converged"]],
        _cell(row["lateness_p99_us"]),
        _cell(row["overruns"]),
        {True: "alive", False: "gone", None: "lost"}[row["alive"]],
        _cell(row["age_s"]),
    ]
    return "  ".join(c.ljust(width) for c, (_, width) in zip(cells, COLUMNS, strict=True)).rstrip()


def _cell(value: Any) -> str:
    return "-" if value is None else str(value)


def format_router(row: dict[str, Any]) -> str:
    """One line saying where a router stands: ``router tcp/...:7447 (zid) connected``."""
    where = row["router"] or "?"
    state = "connected" if row["connected"] else "LOST: its arms show lost until they are back"
    return f"router {where} ({row['zid'][:8]}) {state}"


def print_picture(picture: Picture, out: TextIO, *, as_json: bool) -> int:
    """Print every arm once (table or JSON lines); returns the number of arms."""
    rows = picture.rows()
    if as_json:
        for row in rows:
            out.write(json.dumps(row) + "\n")
    elif rows:
        out.write(format_header() + "\n")
        for row in rows:
            out.write(format_row(row) + "\n")
    out.flush()
    return len(rows)


class ChangePrinter:
    """The lines of the monitor's log (not a terminal): a line per router or row that changed.

    A row is printed once complete (an arm first seen prints when its status is in) and once
    decided (``Picture.undecided``): an arm whose token just went is held back for
    ``LOSS_WINDOW_S``, so an arm lost with its router is never printed ``gone`` first, and an
    arm heard of by its status alone for ``JOIN_S``, so a joining monitor does not print the
    arms whose tokens are still on their way as ``gone``.
    """

    def __init__(self, *, as_json: bool) -> None:
        self.as_json = as_json
        self._rows: dict[str, dict[str, Any]] = {}
        self._routers: dict[str, dict[str, Any]] = {}

    def lines(self, picture: Picture, now: float | None = None) -> list[str]:
        """What changed since the last call, each line without its newline."""
        lines = []
        for router in picture.router_rows():
            said = router["router"] or router["zid"]
            if self._routers.get(said) != router:
                self._routers[said] = router
                lines.append(json.dumps(router) if self.as_json else format_router(router))
        for row in picture.rows():
            arm = row["arm"]
            if row["state"] is None and row["alive"] and picture.young(arm):
                continue  # its status is on the way: print the row once, complete
            if picture.undecided(arm, now):
                continue  # gone, or lost with a router whose event is on the way
            key = {k: v for k, v in row.items() if k != "age_s"}
            if self._rows.get(arm) != key:
                self._rows[arm] = key
                lines.append(json.dumps(row) if self.as_json else format_row(row))
        return lines


def watch(
    session: zenoh.Session,
    picture: Picture,
    out: TextIO,
    *,
    as_json: bool,
    until: Callable[[], bool] = lambda: False,
) -> None:
    """Show ``picture`` live until ``until()`` or Ctrl-C / SIGTERM.

    On a terminal (and without ``as_json``) the table is redrawn in place; otherwise each row
    is printed when it changes (its age excepted), see ``ChangePrinter``.
    """
    subscribers = subscribe(session, picture)
    in_place = out.isatty() and not as_json
    printer = ChangePrinter(as_json=as_json)
    drawn = 0
    restore = _sigterm_as_interrupt()
    try:
        if not in_place and not as_json:
            out.write(format_header() + "\n")
        while not until():
            ask_silent_arms(session, picture)
            picture.expire()
            if in_place:
                rows = picture.rows()
                lines = [format_router(r) for r in picture.router_rows()]
                lines += [format_header()] + [format_row(r) for r in rows]
                if not rows:
                    lines.append("(no arm seen yet)")
                # Back to the first line drawn, rewrite each line, clear what is left below.
                up = f"\x1b[{drawn}F" if drawn else ""
                out.write(up + "".join(f"{line}\x1b[K\n" for line in lines) + "\x1b[J")
                drawn = len(lines)
            else:
                out.write("".join(f"{line}\n" for line in printer.lines(picture)))
            out.flush()
            time.sleep(REDRAW_S)
    finally:
        restore()
        for subscriber in subscribers:
            subscriber.undeclare()


def _sigterm_as_interrupt() -> Callable[[], None]:
    """SIGTERM stops the monitor like Ctrl-C; returns the function restoring the old handler."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, interrupt)

    def restore() -> None:
        signal.signal(signal.SIGTERM, old)

    return restore


def main_monitor(
    connect: list[str] | None, *, once: bool, as_json: bool, timeout: float,
    out: TextIO = sys.stdout, prefix: str = "malc", zenoh_config: str = "",
) -> int:
    """``malc monitor``: 0 when done (``--once``: at least one arm seen, else 1).

    A reader that goes away (``malc monitor --json | head -3``) ends the monitor quietly.
    """
    with monitor_session(connect, zenoh_config=zenoh_config) as session:
        try:
            if once:
                seen = print_picture(first_picture(session, prefix, timeout), out,
                                     as_json=as_json)
                if not seen:
                    where = ", ".join(connect) if connect else "127.0.0.1 ports 7447-7456"
                    print(f"malc monitor: no arm answered on {where} within {timeout:g} s: "
                          f"start one (malc run CONFIG; its first line names its status "
                          f"endpoint), give a daemon that is starting longer (--timeout S), or "
                          f"name another endpoint (--connect tcp/HOST:PORT)", file=sys.stderr)
                return 0 if seen else 1
            watch(session, Picture(prefix), out, as_json=as_json)
        except BrokenPipeError:
            # Point stdout at /dev/null so the interpreter's final flush cannot fail again.
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, out.fileno())
            os.close(devnull)
        return 0
