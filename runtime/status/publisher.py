"""The daemon side of status: state changes, decimated telemetry, a queryable and a token.

Keys under ``<prefix>/<arm>/`` (prefix ``StatusConfig.key_prefix``, ``malc`` by default), JSON
payloads (DESIGN.md, Status):

- ``status``: published on every state change and trial end, and answered by a queryable with
  the latest one: ``arm``, ``state`` (one of ``STATES``), ``time_ns`` (wall clock, integer ns)
  and the last ended trial's ``malc.TrialSummary`` fields (``trial``, ``max_error``, ...), which
  stay in every later status until the next trial ends.
- ``telemetry``: while a trial runs, about ``telemetry_hz`` samples a second of its latest row
  (``runtime.status.telemetry.Telemetry``): ``arm``, ``trial``, ``task``, ``tick``, ``ticks``,
  ``t`` (s
  into the trial), ``time_ns``, ``q``, ``qd``, ``tau``, ``q_desired``, ``error`` (``qD - q``,
  rad), and over the trial so far ``max_error`` (rad per joint), ``overruns`` and
  ``lateness_max_ns``.
- ``alive``: a liveliness token held while the publisher is open.

``status`` is a ``zenoh.ext`` AdvancedPublisher: a cache of its last sample, publisher detection
and a heartbeat, so that a monitor that starts after the daemon (``zenoh.ext``
AdvancedSubscriber with history) gets every arm's last status at once, and one that missed a
status during a router outage gets it when the router is back.

Nothing here runs on the loop's tick path. ``publish_state`` is called between trials; the
telemetry thread only reads rows below ``record.progress[0]``, wakes at the telemetry rate, does
a few microseconds of work per wake (a numpy max over the rows since the last wake, one small
JSON object, one put) and sleeps in ``Event.wait`` so the GIL is free while the loop spins.
Every put uses congestion control DROP: a slow or stuck subscriber loses samples, the daemon
never waits for it.

Topology (one listen port per arm, ``malc monitor`` connects to 7447 to 7456 on loopback): see
``runtime.status.session``.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import re
import sys
import threading
import time
import typing
from typing import Any

import numpy as np
import orjson
import zenoh
import zenoh.ext

from runtime.config import StatusConfig
from runtime.errors import BadInput
from runtime.status.session import daemon_config, open_session
from runtime.status.telemetry import Telemetry
from runtime.trial import Record, TrialSummary

#: How often (s) the status publisher says which sample it sent last, so that a monitor that
#: missed one (a router outage) asks its cache for it.
HEARTBEAT_S = 0.5

STATES = ("idle", "resetting", "running", "learning", "converged", "aborted", "stopped")

# A key chunk may not contain the separators or wildcards of zenoh key expressions.
_CHUNK = re.compile(r"^[^/*$?#\s]+$")


def status_keys(prefix: str, arm: str) -> dict[str, str]:
    """The three keys of one arm: ``status``, ``telemetry`` and ``alive``."""
    for what, value in (("status.key_prefix", prefix), ("arm.name", arm)):
        if not all(_CHUNK.match(chunk) for chunk in value.split("/")):
            raise BadInput(f"{what}: {value!r} cannot be used in a zenoh key (no * $ ? # or //)")
    return {name: f"{prefix}/{arm}/{name}" for name in ("status", "telemetry", "alive")}


def status_payload(arm: str, state: str, summary: dict | None) -> dict[str, Any]:
    """One ``status`` message: ``arm``, ``state``, ``time_ns``, then the summary's fields."""
    if state not in STATES:
        raise ValueError(f"state {state!r} is not one of {', '.join(STATES)}")
    head = {"arm": arm, "state": state, "time_ns": time.time_ns()}
    return {**head, **{k: v for k, v in (summary or {}).items() if k not in head}}


class StatusPublisher:
    """An open zenoh session publishing one arm's status (see the module docstring).

    Parameters
    ----------
    config : StatusConfig
        Endpoints, key prefix, lease and telemetry rate.
    arm : str
        The arm's name, the second chunk of every key.
    extra : dict, optional
        Fields added to every status message (``{"replay": True}`` for ``malc replay --publish``).

    Raises ``BadInput`` in one line when the session cannot open (port taken, bad endpoint).
    A context manager; ``close()`` may be called twice.
    """

    def __init__(self, config: StatusConfig, arm: str, *, extra: dict | None = None) -> None:
        self.config = config
        self.arm = arm
        self.keys = status_keys(config.key_prefix, arm)
        self._extra = dict(extra or {})
        self._summary: dict | None = None
        self._latest = orjson.dumps(status_payload(arm, "idle", self._extra))
        self._telemetry: threading.Thread | None = None
        self._telemetry_stop = threading.Event()
        self._closed = False
        # CPUs of the opening thread: the telemetry thread goes back to them even when started
        # from inside the loop's realtime_section (pinned, SCHED_FIFO), which threads inherit.
        self._cpus = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
        endpoints = ", ".join(config.listen + config.connect) or "no endpoint"
        self._session = open_session(daemon_config(config), f"status ({endpoints})")
        try:
            json = zenoh.Encoding.APPLICATION_JSON
            drop = zenoh.CongestionControl.DROP
            # The last status stays in a cache of one sample that a monitor joining late (or
            # back after a router outage) fetches; the heartbeat tells it a sample was missed.
            self._status_pub = zenoh.ext.declare_advanced_publisher(
                self._session, self.keys["status"], encoding=json, congestion_control=drop,
                cache=zenoh.ext.CacheConfig(max_samples=1), publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(
                    heartbeat=HEARTBEAT_S, sporadic_heartbeat=None),
            )
            self._telemetry_pub = self._session.declare_publisher(
                self.keys["telemetry"], encoding=json, congestion_control=drop,
                priority=zenoh.Priority.DATA_LOW,
            )
            self._queryable = self._session.declare_queryable(
                self.keys["status"], self._answer, complete=True
            )
            self._token = self._session.liveliness().declare_token(self.keys["alive"])
        except zenoh.ZError as exc:
            self._session.close()
            raise BadInput(f"status: cannot declare {self.keys['status']}: {exc}") from exc
        # A session left open at interpreter exit can hang zenoh's finaliser: close it first.
        atexit.register(self.close)

    def __enter__(self) -> StatusPublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        """The open zenoh session (the ROS 2 publisher shares it: one link per daemon)."""
        return self._session

    def _answer(self, query: zenoh.Query) -> None:
        query.reply(self.keys["status"], self._latest, encoding=zenoh.Encoding.APPLICATION_JSON)

    def wait_for_peer(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a first connected peer (and its declarations); connected?"""
        deadline = time.monotonic() + timeout
        info = self._session.info
        while not self._closed and time.monotonic() < deadline:
            if list(info.peers_zid()) or list(info.routers_zid()):
                time.sleep(0.1)  # the peer's subscriber declarations follow its link
                return True
            time.sleep(0.01)
        return False

    def telemetry_subscribed(self) -> bool:
        """Whether any subscriber anywhere matches this arm's telemetry key right now."""
        # zenoh 1.10's stub types the property as bool; it returns a MatchingStatus.
        status = typing.cast(zenoh.MatchingStatus, self._telemetry_pub.matching_status)
        return not self._closed and status.matching

    def publish_state(
        self, state: str, summary: TrialSummary | None = None, **fields: Any
    ) -> None:
        """Publish ``state``; ``summary`` when a trial has ended.

        Without ``summary`` the last trial's fields are repeated, so every status message says
        where the run stands. ``fields`` go into this message only, over the summary's (a
        learning event, or why a run ended before its first trial).
        """
        if summary is not None:
            self._summary = summary.to_dict()
        payload = orjson.dumps(
            status_payload(self.arm, state, {**(self._summary or {}), **fields, **self._extra})
        )
        self._latest = payload
        if not self._closed:
            self._status_pub.put(payload)

    def start_telemetry(self, record: Record) -> None:
        """Publish decimated samples of ``record`` from a background thread until stopped."""
        self.stop_telemetry()
        if self._closed or self.config.telemetry_hz <= 0:
            return
        self._telemetry_stop = threading.Event()
        self._telemetry = threading.Thread(
            target=self._telemetry_loop,
            args=(record, self._telemetry_stop, 1.0 / self.config.telemetry_hz),
            name=f"malc-telemetry-{self.arm}",
            daemon=True,
        )
        self._telemetry.start()

    def stop_telemetry(self) -> None:
        """Stop the telemetry thread after one last sample of the rows written so far."""
        thread, self._telemetry = self._telemetry, None
        if thread is not None:
            self._telemetry_stop.set()
            thread.join(timeout=2.0)

    def _telemetry_loop(self, record: Record, stop: threading.Event, period: float) -> None:
        _normal_scheduling(self._cpus)
        sampler = TelemetrySampler(record, self.arm)
        deadline = time.monotonic()
        while True:
            deadline += period
            stopping = stop.wait(max(0.0, deadline - time.monotonic()))
            sample = sampler.sample()
            if sample is not None and not self._closed:
                self._telemetry_pub.put(sample)
            if stopping:
                return

    def close(self) -> None:
        """Stop telemetry, withdraw the token and close the session. Safe to call twice."""
        if self._closed:
            return
        self.stop_telemetry()
        self._closed = True
        atexit.unregister(self.close)
        for entity in (self._token, self._queryable, self._telemetry_pub, self._status_pub):
            entity.undeclare()
        self._session.close()


def _normal_scheduling(cpus: set[int] | None) -> None:
    """Run the calling thread with normal priority on ``cpus`` (no-op where unsupported)."""
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if cpus:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, cpus)


class TelemetrySampler:
    """Turns the rows a trial has filled since the last call into one telemetry message.

    Running maxima are updated over the new rows only, so a call costs the same at tick 10 as
    at tick 100 000.
    """

    def __init__(self, record: Record, arm: str) -> None:
        self.record = record
        self.arm = arm
        self.done = 0
        self.max_error = np.zeros(record.plan.joints)
        self.overruns = 0
        self.lateness_max_ns = 0

    def sample(self) -> bytes | None:
        """JSON bytes of the latest row, or None when no row was filled since the last call."""
        r = self.record
        k = min(int(r.progress[0]), r.plan.ticks)
        if k <= self.done:
            return None
        new = slice(self.done, k)
        np.maximum(
            self.max_error, np.abs(r.desired.q[new] - r.q[new]).max(axis=0), out=self.max_error
        )
        self.overruns += int(np.count_nonzero(r.overrun[new]))
        self.lateness_max_ns = max(self.lateness_max_ns, int(r.lateness_ns[new].max()))
        self.done = k
        i = k - 1
        return Telemetry.encode(
            arm=self.arm,
            # The trial's index in the run and its task, as the sequencer puts them on the
            # record (the plan's own index is its learner's count).
            trial=int(r.extra.get("trial", r.plan.trial)),
            task=str(r.extra.get("task", "")),
            tick=i,
            ticks=r.plan.ticks,
            t=float(r.plan.t[i]),
            time_ns=time.time_ns(),
            q=r.q[i].tolist(),
            qd=r.qd[i].tolist(),
            tau=r.tau[i].tolist(),
            q_desired=r.desired.q[i].tolist(),
            error=(r.desired.q[i] - r.q[i]).tolist(),
            max_error=self.max_error.tolist(),
            overruns=self.overruns,
            lateness_max_ns=self.lateness_max_ns,
        )


class NullStatus:
    """The publisher's interface doing nothing: ``malc run --no-status``."""

    def __enter__(self) -> NullStatus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def publish_state(
        self, state: str, summary: TrialSummary | None = None, **fields: Any
    ) -> None:
        if state not in STATES:
            raise ValueError(f"state {state!r} is not one of {', '.join(STATES)}")

    def start_telemetry(self, record: Record) -> None:
        pass

    def stop_telemetry(self) -> None:
        pass

    def close(self) -> None:
        pass


def open_status(
    config: StatusConfig, arm: str, *, required: bool
) -> StatusPublisher | NullStatus:
    """The arm's status publisher, or ``NullStatus`` when status is off or optional and failed.

    ``config.enabled = false`` gives ``NullStatus``. If the session cannot open, ``required``
    raises ``BadInput`` (the run exits 2 before anything moves); otherwise one line goes to
    stderr and the run goes on without status.
    """
    if not config.enabled:
        return NullStatus()
    try:
        return StatusPublisher(config, arm)
    except BadInput as exc:
        if required:
            raise
        print(f"malc: {exc}; going on without status", file=sys.stderr)
        return NullStatus()
