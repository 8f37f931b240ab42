"""``[ros2]``: the arm on ROS 2's graph, as an rmw_zenoh node would publish it.

With ``ros2.enabled`` the daemon is, on its status session, a ROS 2 node (``ros2.node_name``,
``malc_<arm>`` by default, in ``ros2.namespace``, domain ``ros2.domain_id``) with two publishers
(``runtime.ros2.rmw`` for the formats, ``runtime.ros2.messages`` for the messages):

- ``joint_states`` (relative: ``<namespace>/joint_states``, ``sensor_msgs/msg/JointState``):
  while a trial runs, the latest row at the status rate (``status.telemetry_hz``), stamped with
  its tick's time. Between trials nothing: the reset moves are not recorded rows.
- ``/diagnostics`` (``diagnostic_msgs/msg/DiagnosticArray``, the topic ROS 2's diagnostic
  tools read): every status message (state changes, trial ends), and again each
  ``DIAGNOSTICS_PERIOD_S`` so a tool that starts later sees the arm within a second.

Each with its liveliness token (``NN`` for the node, ``MP`` per publisher) and the 33-byte
attachment on every sample; QoS reliable, volatile, keep last 10. Everything happens on one
thread of the bridge's own (encoding with rosbags costs tens of microseconds): the loop's
calls (``publish_state``, ``start_telemetry``) only hand over a reference and set an event, and
every put uses congestion control DROP, so the loop never waits for ROS 2 or the network.

``Ros2Status`` wraps the daemon's status publisher (or nothing, with ``--no-status``: then it
opens a session of its own from ``[status]``) and is driven exactly like it.
"""

from __future__ import annotations

import atexit
import contextlib
import threading
import time
from typing import Any

import zenoh

from runtime.config import RunConfig
from runtime.errors import BadInput
from runtime.ros2 import messages as ros
from runtime.ros2 import rmw
from runtime.status.publisher import status_payload
from runtime.status.session import daemon_config, open_session
from runtime.trial import Record, TrialSummary

DIAGNOSTICS_PERIOD_S = 1.0
JOINT_STATES = "joint_states"  # relative: in the node's namespace, as robot_state_publisher reads
DIAGNOSTICS = "/diagnostics"  # absolute: where the diagnostic aggregator listens
QOS = rmw.Qos()


class _Topic:
    """One rmw_zenoh publisher: its key, token, GID, zenoh publisher and sequence number."""

    def __init__(self, session: zenoh.Session, node: rmw.Node, entity_id: int, topic: str,
                 msgtype: str) -> None:
        self.msgtype = msgtype
        self.topic = topic
        self.key = rmw.topic_key(node.domain_id, topic, msgtype)
        self.token_key = node.publisher_token(entity_id, topic, msgtype, QOS)
        self.gid = rmw.gid(self.token_key)
        self.sequence = 0
        self.publisher = session.declare_publisher(
            self.key, congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.RELIABLE)
        self.token = session.liveliness().declare_token(self.token_key)

    def put(self, message: Any) -> None:
        """Encode and send ``message``; a put zenoh refuses (a session closing) is a sample
        dropped, as congestion control DROP would drop it."""
        self.sequence += 1
        with contextlib.suppress(zenoh.ZError):
            self.publisher.put(ros.encode(message, self.msgtype),
                               attachment=rmw.attachment(self.sequence, time.time_ns(), self.gid))

    def undeclare(self) -> None:
        self.token.undeclare()
        self.publisher.undeclare()


class Ros2Status:
    """The daemon's status publisher, and the arm on ROS 2 beside it (module docstring).

    Parameters
    ----------
    config : RunConfig
        ``[ros2]``, the arm's joints and name, ``[status]`` (rate; endpoints when ``inner`` has
        no session).
    inner : StatusPublisher, NullStatus or None
        What every call is passed to first; its ``session`` (if it has one) is shared.
    """

    def __init__(self, config: RunConfig, inner: Any = None) -> None:
        self.inner = inner
        self.arm = config.arm.name
        self.names = list(config.arm.joints)
        self.period = 1.0 / config.status.telemetry_hz if config.status.telemetry_hz > 0 else 0.0
        session = getattr(inner, "session", None)
        self._own_session = session is None
        if session is None:
            endpoints = ", ".join(config.status.listen + config.status.connect) or "no endpoint"
            session = open_session(daemon_config(config.status), f"ros2 ({endpoints})")
        self.session = session
        ros.typestore()  # half a second of loading, here rather than on the bridge's thread
        settings = config.ros2
        self.node = rmw.Node(settings.domain_id, str(session.zid()),
                             settings.node_name or rmw.node_name_for(self.arm),
                             settings.namespace or "/")
        try:
            self._node_token = session.liveliness().declare_token(self.node.token())
            namespace = settings.namespace or "/"
            self.joint_states = _Topic(session, self.node, 1,
                                       rmw.fully_qualified(namespace, JOINT_STATES),
                                       ros.JOINT_STATE)
            self.diagnostics = _Topic(session, self.node, 2, DIAGNOSTICS, ros.DIAGNOSTIC_ARRAY)
        except zenoh.ZError as exc:
            self._close_session()
            raise BadInput(f"ros2: cannot declare the node's publishers: {exc}") from exc
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._record: Record | None = None
        self._ending: Record | None = None
        self._summary: dict | None = None
        self._status: dict[str, Any] = status_payload(self.arm, "idle", None)
        self._status_new = True
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=f"malc-ros2-{self.arm}",
                                        daemon=True)
        self._thread.start()
        # Before the inner publisher's own exit hook (registered earlier, so run later).
        atexit.register(self.close)

    def __enter__(self) -> Ros2Status:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- the status publisher's interface (called from the sequencer, between trials) ----------

    def publish_state(
        self, state: str, summary: TrialSummary | None = None, **fields: Any
    ) -> None:
        """The state (and a trial's summary) to /diagnostics, as the status key carries it:
        the last trial's fields stay until the next trial ends; ``fields`` are this
        message's only."""
        if self.inner is not None:
            self.inner.publish_state(state, summary, **fields)
        if summary is not None:
            self._summary = summary.to_dict()
        message = status_payload(self.arm, state, {**(self._summary or {}), **fields})
        with self._lock:
            self._status, self._status_new = message, True
        self._wake.set()

    def start_telemetry(self, record: Record) -> None:
        if self.inner is not None:
            self.inner.start_telemetry(record)
        with self._lock:
            self._record = record
        self._wake.set()

    def stop_telemetry(self) -> None:
        if self.inner is not None:
            self.inner.stop_telemetry()
        with self._lock:
            # The trial's last row still goes out, from the bridge's thread.
            self._ending, self._record = self._record, None
        self._wake.set()

    # -- the bridge's thread ---------------------------------------------------------------------

    def _run(self) -> None:
        next_diagnostics = 0.0
        current: Record | None = None  # the trial whose rows are being sent, and how far
        done = 0
        while True:
            stopping = self._stop.is_set()  # one last pass after close(): the final state
            with self._lock:
                record, ending = self._record, self._ending
                status, new = self._status, self._status_new
                self._status_new, self._ending = False, None
            for rows in (ending, record):  # a trial that just ended, its last row first
                if rows is not None:
                    if rows is not current:
                        current, done = rows, 0
                    done = self._joint_state(rows, done)
            now = time.monotonic()
            if new or now >= next_diagnostics:
                self.diagnostics.put(ros.diagnostics(status, time.time_ns()))
                next_diagnostics = now + DIAGNOSTICS_PERIOD_S
            if stopping:
                return
            if record is not None and self.period > 0:
                wait = self.period
            else:
                wait = max(0.0, next_diagnostics - time.monotonic())
            self._wake.wait(wait)
            self._wake.clear()

    def _joint_state(self, record: Record, done: int) -> int:
        """The latest row of ``record`` past the first ``done``, if any, on /joint_states; the
        rows done now. Only rows below ``record.progress[0]`` are read (the loop's own
        progress counter, as the telemetry thread reads them)."""
        k = min(int(record.progress[0]), record.plan.ticks)
        if k <= done:
            return done
        i = k - 1
        self.joint_states.put(ros.joint_state(
            int(record.actual_ns[i]), self.names, record.q[i], record.qd[i], record.tau[i]))
        return k

    def close(self) -> None:
        """Stop the bridge, withdraw the node's tokens, then close what it wraps. Twice is safe."""
        if self._closed:
            return
        atexit.unregister(self.close)
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=2.0)
        with self._lock:
            self._closed = True
        for topic in (self.joint_states, self.diagnostics):
            topic.undeclare()
        self._node_token.undeclare()
        self._close_session()
        if self.inner is not None:
            self.inner.close()

    def _close_session(self) -> None:
        if self._own_session:
            with contextlib.suppress(zenoh.ZError):
                self.session.close()


def open_ros2(config: RunConfig, status: Any) -> Any:
    """``status`` wrapped in ``Ros2Status`` when ``[ros2]`` is enabled, else ``status``."""
    if not config.ros2.enabled:
        return status
    return Ros2Status(config, status)
