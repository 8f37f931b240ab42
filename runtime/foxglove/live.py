"""``malc run --foxglove[=[HOST:]PORT]``: the run, live, in the Foxglove app.

``LiveView`` opens Foxglove's WebSocket server (``foxglove.start_server`` from the
``foxglove-sdk`` package; the Foxglove WebSocket protocol, subprotocol ``foxglove.sdk.v1``) on
loopback, ``127.0.0.1:8765`` by default; another address only when one is given. It advertises
the trial files' channels, with the same schemas and the same messages
(``runtime.logs.messages``):

- while a trial runs, a thread samples the rows the loop has filled at ``rate_hz`` (50 Hz by
  default): the latest tick on every per-tick channel and on ``/tf``, and on ``/malc/timing``
  also the window's most late tick (largest lateness since the last sample), so a late tick
  between samples is not lost from the lateness plot;
- at each trial's end its ``/malc/trial`` summary;
- ``/robot_description`` and the static ``/tf`` transforms whenever a client subscribes to
  them (a live stream has no history to seek back into), and the URDF as an asset:
  ``package://malc/robot.urdf`` answers Foxglove's ``fetchAsset`` with the same URDF, so a URDF
  layer can also load it by URL.

It never blocks the loop: nothing here runs on the tick path. The sampling thread wakes at
``rate_hz``, turns a handful of rows into JSON (tens of microseconds with the GIL) and hands
the bytes to the SDK, whose server runs in Rust threads that never take the GIL; a slow client
loses messages (the SDK's per-client backlog drops the oldest), the run never waits for it. The
server's threads and the sampling thread run off the loop's CPU; the server's threads, which
never take the GIL, also a little below normal priority, as the log writer does (they are
created from a thread set up that way, and threads inherit it). The sampling thread takes the
GIL, so it keeps normal priority: niced, it could be preempted while holding the GIL and keep
the loop waiting.

``LiveView`` has the status publisher's interface (``publish_state``, ``start_telemetry``,
``stop_telemetry``, ``close``), so the sequencer drives it next to Zenoh status through
``StatusFanout``.
"""

from __future__ import annotations

import contextlib
import os
import re
import sys
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson
from foxglove.websocket import ServerListener

from runtime.errors import BadInput
from runtime.logs import channels as ch
from runtime.logs.messages import TrialMessages

if TYPE_CHECKING:
    import foxglove

    from runtime.arm.robot import RobotModel
    from runtime.config import RunConfig
    from runtime.trial import Record, TrialSummary

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
LIVE_HZ = 50.0
ROBOT_ASSET = "package://malc/robot.urdf"
#: At close, time for the SDK to send what is queued (the last summary) before it stops.
LINGER_S = 0.3

_ADDRESS = re.compile(r"^(?:(?P<host>\[[0-9a-fA-F:]+\]|[^:\s]+):)?(?P<port>\d{1,5})$")


def parse_address(value: str | None) -> tuple[str, int]:
    """``--foxglove`` 's value: ``PORT`` or ``HOST:PORT`` (None: ``127.0.0.1:8765``)."""
    if value is None:
        return DEFAULT_HOST, DEFAULT_PORT
    match = _ADDRESS.match(value.strip())
    port = int(match.group("port")) if match else -1
    if match is None or not 0 <= port <= 65535:
        raise BadInput(f"--foxglove: {value!r} is not PORT or HOST:PORT (write --foxglove=8765; "
                       f"a CONFIG goes before a bare --foxglove)")
    host = match.group("host") or DEFAULT_HOST
    return host.strip("[]"), port


def keep_off_the_loop(loop_cpu: int | None, *, nice: bool = True) -> None:
    """The calling thread on the CPUs the real-time loop does not use, with normal scheduling
    and (``nice``) a little below normal priority; threads it starts inherit all three.

    A thread that takes the GIL must not be niced: the kernel would preempt it for other
    processes while it holds the GIL, and the loop would wait for it (priority inversion).
    """
    with contextlib.suppress(OSError, AttributeError):
        if os.sched_getscheduler(0) != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    if loop_cpu is not None:
        with contextlib.suppress(OSError, AttributeError):
            cpus = os.sched_getaffinity(0) - {loop_cpu}
            if cpus:
                os.sched_setaffinity(0, cpus)
    if nice:
        with contextlib.suppress(OSError):
            os.nice(5)


def _in_helper_thread(work: Callable[[], Any], loop_cpu: int | None) -> Any:
    """Run ``work`` in a short-lived thread set up by ``keep_off_the_loop``; its result."""
    result: dict[str, Any] = {}

    def run() -> None:
        keep_off_the_loop(loop_cpu)
        try:
            result["value"] = work()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
            result["error"] = exc

    thread = threading.Thread(target=run, name="malc-foxglove-start", daemon=True)
    thread.start()
    thread.join()
    if "error" in result:
        raise result["error"]
    return result.get("value")


class _Listener(ServerListener):
    """Re-sends the latched messages (URDF, static transforms, last summary) on subscribe, and
    notes who subscribed (``LiveView.clients``)."""

    def __init__(self, view: LiveView) -> None:
        self.view = view

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self.view._subscribed(int(client.id), channel.topic)
        self.view._resend(channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        return None


class LiveView:
    """Foxglove's WebSocket server streaming one arm's run (see the module docstring).

    Parameters
    ----------
    config
        The run's configuration: joint names, torque limits, the loop's CPU.
    host, port
        Where the server listens (``parse_address``). Port 0 picks a free one (``self.port``).
    robot
        The arm's display model (``runtime.arm.robot.robot_for``), or None: no URDF.
    name
        The server's name, shown by the Foxglove app.
    rate_hz
        Samples per second while a trial runs.

    Raises ``BadInput`` (one line) when the server cannot listen there.
    """

    def __init__(
        self,
        config: RunConfig,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        robot: RobotModel | None = None,
        name: str | None = None,
        rate_hz: float = LIVE_HZ,
    ) -> None:
        import foxglove

        from runtime.logs.writer import _loop_cpu

        self.config = config
        self.robot = robot
        self.joint_names = list(config.arm.joints)
        self.tau_limit = [float(x) for x in config.arm.limits.torque]
        self.rate_hz = float(rate_hz)
        self._loop_cpu = _loop_cpu(config.loop.cpu)
        self._lock = threading.Lock()
        self._closed = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._last_summary: bytes | None = None
        self._last_time_ns = 0
        self._clients: dict[int, list[str]] = {}  # every client that subscribed: its topics
        self._client_came = threading.Event()
        self.on_client: Callable[[int], None] | None = None  # called once per new client
        self._context = foxglove.Context()
        self.channels: dict[str, foxglove.Channel] = {}
        for topic, schema_name in ch.SCHEMA_NAMES.items():
            if robot is None and topic in ch.ROBOT_CHANNELS:
                continue
            schema = foxglove.Schema(name=schema_name, encoding=ch.SCHEMA_ENCODING,
                                     data=ch.schema_text(schema_name))
            self.channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding=ch.MESSAGE_ENCODING,
                context=self._context)
        self._description = (None if robot is None
                             else orjson.dumps({"data": robot.display_urdf}))
        server_name = name or f"malc {config.arm.name}"
        try:
            self.server: foxglove.WebSocketServer = _in_helper_thread(
                lambda: foxglove.start_server(
                    name=server_name, host=host, port=port, context=self._context,
                    server_listener=_Listener(self), asset_handler=self._asset),
                self._loop_cpu)
        except RuntimeError as exc:
            reason = str(exc).removeprefix("FoxgloveError: ")
            raise BadInput(f"--foxglove {host}:{port}: cannot listen: {reason}") from exc
        self.host = host
        self.port = int(self.server.port)

    @property
    def url(self) -> str:
        """The WebSocket URL a Foxglove app connects to."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- latched messages and assets ----------------------------------------------------------

    def _asset(self, uri: str) -> bytes | None:
        if uri == ROBOT_ASSET and self.robot is not None:
            return self.robot.display_urdf.encode()
        return None

    def _stamp(self) -> int:
        return self._last_time_ns or time.time_ns()

    def _resend(self, topic: str) -> None:
        if self._closed:
            return
        if topic == ch.ROBOT_DESCRIPTION and self._description is not None:
            self._log(topic, self._description, self._stamp())
        elif topic == ch.TF and self.robot is not None:
            self._log(topic, orjson.dumps(
                {"transforms": self.robot.static_transforms(self._stamp())}), self._stamp())
        elif topic == ch.TRIAL and self._last_summary is not None:
            self._log(topic, self._last_summary, self._stamp())

    def _log(self, topic: str, data: bytes, time_ns: int) -> None:
        channel = self.channels.get(topic)
        if channel is not None and not self._closed:
            channel.log(data, log_time=int(time_ns))

    # -- the status interface -----------------------------------------------------------------

    def publish_state(
        self, state: str, summary: TrialSummary | None = None, **fields: Any
    ) -> None:
        """At a trial's end (``summary`` given): its ``/malc/trial`` summary."""
        if summary is None:
            return
        data = orjson.dumps(summary.to_dict(), option=orjson.OPT_SERIALIZE_NUMPY)
        self._last_summary = data
        self._log(ch.TRIAL, data, self._stamp())

    def start_telemetry(self, record: Record) -> None:
        """Stream decimated rows of ``record`` from a background thread until stopped."""
        self.stop_telemetry()
        if self._closed or self.rate_hz <= 0:
            return
        self._stop = threading.Event()
        self._thread = threading.Thread(
            target=self._sample_loop, args=(record, self._stop), name="malc-foxglove",
            daemon=True)
        self._thread.start()

    def stop_telemetry(self) -> None:
        """Stop the sampling thread after one last sample of the rows written so far."""
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            thread.join(timeout=2.0)

    def _sample_loop(self, record: Record, stop: threading.Event) -> None:
        keep_off_the_loop(self._loop_cpu, nice=False)  # it takes the GIL: not niced
        sampler = LiveSampler(record, self.joint_names, self.tau_limit, self.robot)
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        while True:
            deadline += period
            stopping = stop.wait(max(0.0, deadline - time.monotonic()))
            for topic, t_ns, data, _ in sampler.sample():
                self._log(topic, data, t_ns)
                self._last_time_ns = t_ns
            if stopping or self._closed:
                return

    def _subscribed(self, client: int, topic: str) -> None:
        with self._lock:
            new = client not in self._clients
            self._clients.setdefault(client, []).append(topic)
        self._client_came.set()
        if new and self.on_client is not None:
            self.on_client(client)

    @property
    def clients(self) -> dict[int, list[str]]:
        """Every client that subscribed to something so far (by the server's client id), with
        the topics it subscribed to: who watched."""
        with self._lock:
            return {client: list(topics) for client, topics in self._clients.items()}

    def wait_for_client(self, timeout: float | None = None) -> bool:
        """Wait until a client has subscribed (at once if one has); False after ``timeout`` s
        (None: no limit) without one."""
        return self._client_came.wait(timeout)

    def watchers(self) -> str:
        """Who watched, for a person: ``no client``, ``1 client (client 1)``, ..."""
        ids = sorted(self.clients)
        if not ids:
            return "no client"
        return (f"{len(ids)} client{'s' if len(ids) > 1 else ''} "
                f"({', '.join(f'client {i}' for i in ids)})")

    def clients_subscribed(self, topic: str = ch.JOINT_STATES) -> bool:
        """Whether any client is subscribed to ``topic`` right now."""
        channel = self.channels.get(topic)
        return channel is not None and channel.has_sinks()

    def close(self) -> None:
        """Stop sampling and the server. Safe to call twice."""
        if self._closed:
            return
        self.stop_telemetry()
        if any(channel.has_sinks() for channel in self.channels.values()):
            time.sleep(LINGER_S)
        self._closed = True
        self.server.stop()


class LiveSampler:
    """The messages of the rows a trial has filled since the last call (see the module
    docstring: the latest tick on every channel, and the window's most late tick on timing)."""

    def __init__(self, record: Record, joint_names: list[str], tau_limit: list[float],
                 robot: RobotModel | None) -> None:
        self.record = record
        plan = record.plan
        self.messages = TrialMessages(joint_names, plan.kp.tolist(), plan.kd.tolist(),
                                      tau_limit, plan.ticks, robot, tf_every=1)
        self.messages.description_sent = True  # latched: sent on subscribe instead
        self.measured = {name: getattr(record, name) for name in (
            "q", "qd", "tau", "scheduled_ns", "actual_ns", "lateness_ns", "overrun")}
        self.plan = {name: getattr(plan, name) for name in ("t", "q_ref", "qd_ref", "tau_ff")}
        desired = record.desired
        self.desired = {name: getattr(desired, name) for name in ("t", "q", "qd", "qdd")}
        self.done = 0

    def sample(self) -> list[tuple[str, int, bytes, int]]:
        r = self.record
        k = min(int(r.progress[0]), r.plan.ticks)
        if k <= self.done:
            return []
        window = slice(self.done, k)
        latest = k - 1
        worst = self.done + int(np.argmax(r.lateness_ns[window]))
        self.done = k
        ticks = sorted({worst, latest})
        out = []
        for message in self.messages.rows(ticks[0], latest + 1, self.measured, self.plan,
                                          self.desired, only=ticks):
            topic, _, _, tick = message
            if tick == latest or topic == ch.TIMING:
                out.append(message)
        return out


class StatusFanout:
    """Several status publishers driven as one (Zenoh status next to the Foxglove live view):
    every call goes to each, in order."""

    def __init__(self, *publishers: Any) -> None:
        self.publishers = [p for p in publishers if p is not None]

    def publish_state(
        self, state: str, summary: TrialSummary | None = None, **fields: Any
    ) -> None:
        for p in self.publishers:
            p.publish_state(state, summary, **fields)

    def start_telemetry(self, record: Record) -> None:
        for p in self.publishers:
            p.start_telemetry(record)

    def stop_telemetry(self) -> None:
        for p in self.publishers:
            p.stop_telemetry()

    def close(self) -> None:
        for p in reversed(self.publishers):
            p.close()


def open_live_view(config: RunConfig, address: str | None, **kwargs: Any) -> LiveView:
    """The live view of ``config``'s arm at ``address`` (``--foxglove``'s value), with the URDF
    when the configured one describes the arm (one line on stderr when it does not)."""
    from runtime.arm.robot import RobotModelError, robot_for

    host, port = parse_address(address)
    try:
        robot = robot_for(config)
    except RobotModelError as exc:
        print(f"malc: foxglove: {exc}; the live view has no URDF", file=sys.stderr)
        robot = None
    return LiveView(config, host, port, robot=robot, **kwargs)
