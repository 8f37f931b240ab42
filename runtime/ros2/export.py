"""``malc export --ros2 RUN DIR``: a logged run as a rosbag2 bag, every message CDR.

The bag is a rosbag2 directory (``metadata.yaml``, version 9 as ROS 2 Jazzy writes it, and one
MCAP file), written by rosbags: rosbag2 refuses a file whose topics mix serialization formats
(rosbag2 issue 1245), so the bag is a separate, all-CDR file beside the JSON trial files, not a
channel added to them. Each trial file's messages, converted message by message
(``runtime.ros2.messages``), at their logged times:

============================  =============================  ===================================
bag topic                     type                           from the trial file's
============================  =============================  ===================================
``/joint_states``             ``sensor_msgs/msg/JointState`` ``/joint_states`` (q, qd, tau)
``/malc/desired``             ``sensor_msgs/msg/JointState`` ``/malc/desired`` (qD, qD'; no qD'')
``/malc/command``             ``sensor_msgs/msg/JointState`` ``/malc/command`` (q_ref, qd_ref,
                                                             tau_ff; kp and kd are in the file)
``/tf``                       ``tf2_msgs/msg/TFMessage``     ``/tf``, each message as it is
``/tf_static``                ``tf2_msgs/msg/TFMessage``     the static transforms of the first
                                                             ``/tf`` of each trial
``/robot_description``        ``std_msgs/msg/String``        ``/robot_description`` (the URDF)
``/malc/trial``               ``std_msgs/msg/String``        ``/malc/trial`` (the summary JSON)
============================  =============================  ===================================

``/tf_static`` is added because a trial file carries its static transforms once, in its first
``/tf``, where Foxglove keeps them; ROS 2's tf2 forgets a transform from ``/tf`` after its
buffer's 10 s, so ``ros2 bag play`` offers them again on ``/tf_static`` (and
``/robot_description``) with the transient-local QoS ``robot_state_publisher`` uses, for a
viewer that subscribes late. The other topics are offered reliable, volatile, keep last 10.

The bag is written under a temporary name beside DIR and renamed to DIR at the end: DIR is
never half written, and an existing DIR is refused, never overwritten.
"""

from __future__ import annotations

import os
import shutil
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import orjson

from runtime.errors import BadInput, LogFileError
from runtime.logs import channels as ch
from runtime.logs.reader import TrialLog, read_run, trial_messages
from runtime.logs.records import DesiredState, JointCommand
from runtime.ros2 import messages as ros

TF_STATIC = "/tf_static"

#: bag topic -> its type, in the order the bag's connections are made.
TOPICS = {
    ch.JOINT_STATES: ros.JOINT_STATE,
    ch.DESIRED: ros.JOINT_STATE,
    ch.COMMAND: ros.JOINT_STATE,
    ch.TF: ros.TF_MESSAGE,
    TF_STATIC: ros.TF_MESSAGE,
    ch.ROBOT_DESCRIPTION: ros.STRING,
    ch.TRIAL: ros.STRING,
}
LATCHED = (TF_STATIC, ch.ROBOT_DESCRIPTION)


def _qos(latched: bool) -> Any:
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    # rmw's RMW_DURATION_INFINITE as rosbag2 (Humble on) writes it: INT64_MAX ns.
    infinite = QosTime(sec=9223372036, nsec=854775807)
    return Qos(
        history=QosHistory.KEEP_LAST, depth=1 if latched else 10,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE,
        deadline=infinite, lifespan=infinite, liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=infinite, avoid_ros_namespace_conventions=False)


def bag_messages(log: TrialLog, joint_names: list[str]) -> Iterator[tuple[str, int, Any]]:
    """``(bag topic, log time ns, message)`` for every message of ``log``'s file that the bag
    carries (module docstring). ``/tf_static`` comes with the trial's first ``/tf``."""
    held: tuple[int, dict[str, Any]] | None = None  # the first /tf, until the second one
    tf_seen = False
    for topic, message in trial_messages(log.path):
        if topic not in TOPICS:
            continue
        try:
            if topic == ch.TF:
                frames = orjson.loads(message.data)
                if not tf_seen:
                    tf_seen, held = True, (message.log_time, frames)
                    continue
                if held is not None:
                    yield from _first_tf(*held, frames)
                    held = None
                yield topic, message.log_time, ros.tf_message(frames)
            else:
                yield topic, message.log_time, _convert(topic, message.data, joint_names)
        except (KeyError, TypeError, ValueError) as exc:
            raise LogFileError(f"{log.path}: a {topic} message at {message.log_time} ns is not "
                               f"as malc writes it ({type(exc).__name__}: {exc})") from None
    if held is not None:
        yield from _first_tf(*held, None)


def _first_tf(time_ns: int, first: dict[str, Any], second: dict[str, Any] | None
              ) -> Iterator[tuple[str, int, Any]]:
    """The trial's first ``/tf`` as it is, and its static transforms on ``/tf_static``: those
    whose child frame the next ``/tf`` does not move again (all of them in a one-tick trial)."""
    moved = {t["child_frame_id"] for t in second["transforms"]} if second else set()
    static = [t for t in first["transforms"] if t["child_frame_id"] not in moved]
    if static:
        yield TF_STATIC, time_ns, ros.tf_message({"transforms": static})
    yield ch.TF, time_ns, ros.tf_message(first)


def _convert(topic: str, data: bytes, joint_names: list[str]) -> Any:
    if topic == ch.JOINT_STATES:
        return ros.measured_joint_state(orjson.loads(data), joint_names)
    if topic == ch.DESIRED:
        desired = DesiredState.decode(orjson.loads(data))
        return ros.joint_state(desired.time_ns, joint_names, _floats(desired.q),
                               _floats(desired.qd))
    if topic == ch.COMMAND:
        command = JointCommand.decode(orjson.loads(data))
        return ros.joint_state(command.time_ns, joint_names, _floats(command.q_ref),
                               _floats(command.qd_ref), _floats(command.tau_ff))
    if topic == ch.ROBOT_DESCRIPTION:
        return ros.string(orjson.loads(data)["data"])
    return ros.string(data.decode("utf-8"))  # /malc/trial: the summary's JSON as written


def _floats(values: list[float | None]) -> list[float]:
    """A JSON row (null: a non-finite value) as floats, null as NaN."""
    return [float("nan") if v is None else float(v) for v in values]


def export_run(
    run_dir: Path, out: Path, *, progress: Callable[[str], None] = lambda line: None
) -> dict[str, Any]:
    """Write the run at ``run_dir`` as a rosbag2 directory ``out``; what was written.

    Raises ``LogFileError`` for a run that cannot be read (before anything is written) and
    ``BadInput`` when ``out`` exists already.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer

    if os.path.lexists(out):
        raise BadInput(f"{out}: already exists; the bag is written into a new directory")
    run = read_run(run_dir)
    joint_names = list(run.config.arm.joints)
    store = ros.typestore()
    # Written as <parent>/.<name>.partial-<pid>/<name> (rosbags names the MCAP file after the
    # bag's folder), then moved into place.
    partial = out.parent / f".{out.name}.partial-{os.getpid()}"
    counts: Counter[str] = Counter()
    try:
        partial.mkdir(parents=True)
        with Writer(partial / out.name, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            connections = {
                topic: writer.add_connection(topic, msgtype, typestore=store,
                                             offered_qos_profiles=[_qos(topic in LATCHED)])
                for topic, msgtype in TOPICS.items()
            }
            for log in run.trials:
                before = sum(counts.values())
                for topic, time_ns, message in bag_messages(log, joint_names):
                    writer.write(connections[topic], time_ns,
                                 store.serialize_cdr(message, TOPICS[topic]))
                    counts[topic] += 1
                progress(f"trial {log.trial}: {sum(counts.values()) - before} messages")
        os.rename(partial / out.name, out)
    except OSError as exc:
        raise BadInput(f"{out}: cannot write the bag ({exc.strerror or exc})") from exc
    finally:
        if partial.exists():
            shutil.rmtree(partial, ignore_errors=True)
    return {
        "bag": str(out), "run": str(run_dir), "trials": len(run.trials),
        "storage": "mcap", "serialization": "cdr",
        "messages": {topic: counts[topic] for topic in TOPICS if counts[topic]},
    }
