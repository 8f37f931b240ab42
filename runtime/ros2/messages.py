"""The ROS 2 messages malc sends and exports, built as rosbags' Jazzy types and CDR-encoded.

- ``sensor_msgs/msg/JointState``: ``header.stamp`` the tick's time, ``name`` the arm's joints in
  order, ``position``/``velocity``/``effort`` the measured ``q``/``qd``/``tau`` (rad, rad/s, N m;
  a value the loop kept non-finite is NaN, as JointState allows). The export also writes the
  desired path (``position`` qD, ``velocity`` qD', ``effort`` empty: JointState has no
  acceleration) and the command sent (``position`` q_ref, ``velocity`` qd_ref, ``effort``
  tau_ff) as JointState.
- ``diagnostic_msgs/msg/DiagnosticArray`` for the status: one ``DiagnosticStatus`` named
  ``malc: <arm>``, ``hardware_id`` the arm, ``message`` the state and the last trial in a few
  words, ``level`` ERROR for ``aborted``, WARN for ``stopped`` or a learning event, else OK, and
  every field of the status message as a ``KeyValue`` (numbers and lists in JSON).
  DiagnosticArray rather than a ``std_msgs/String`` of the JSON: ROS 2's diagnostic tools
  (diagnostic_aggregator, rqt_robot_monitor, Foxglove's diagnostics panels) read it as it is,
  and ``values`` still carries every field.
- ``tf2_msgs/msg/TFMessage`` from a trial file's ``/tf`` (``foxglove.FrameTransforms``): one
  ``geometry_msgs/msg/TransformStamped`` per transform, ``header.frame_id`` the parent frame.
- ``std_msgs/msg/String``: the URDF of ``/robot_description``, the summary JSON of
  ``/malc/trial``.

CDR here is rosbags' ``serialize_cdr``: little-endian, with its 4-byte encapsulation header.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import cache
from typing import Any

import numpy as np
import orjson

JOINT_STATE = "sensor_msgs/msg/JointState"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
STRING = "std_msgs/msg/String"


@cache
def typestore() -> Any:
    """rosbags' ROS 2 Jazzy type store (loaded once: about half a second)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _time(time_ns: int) -> Any:
    sec, nanosec = divmod(int(time_ns), 1_000_000_000)
    return typestore().types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _header(time_ns: int, frame_id: str = "") -> Any:
    return typestore().types["std_msgs/msg/Header"](stamp=_time(time_ns), frame_id=frame_id)


def encode(message: Any, msgtype: str) -> bytes:
    """``message`` in CDR (rosbags' ``serialize_cdr``)."""
    return bytes(typestore().serialize_cdr(message, msgtype))


def joint_state(
    time_ns: int, names: Sequence[str], position: Sequence[float] | np.ndarray,
    velocity: Sequence[float] | np.ndarray = (), effort: Sequence[float] | np.ndarray = (),
) -> Any:
    """A ``sensor_msgs/msg/JointState`` stamped ``time_ns`` (an array may be empty)."""

    def row(values: Sequence[float] | np.ndarray) -> np.ndarray:
        return np.asarray(values, dtype=np.float64).reshape(-1)

    return typestore().types[JOINT_STATE](
        header=_header(time_ns), name=list(names), position=row(position),
        velocity=row(velocity), effort=row(effort))


def string(data: str) -> Any:
    return typestore().types[STRING](data=data)


def _level(status: dict[str, Any]) -> int:
    diagnostic = typestore().types["diagnostic_msgs/msg/DiagnosticStatus"]
    if status.get("state") == "aborted":
        return int(diagnostic.ERROR)
    if status.get("state") == "stopped" or status.get("learning_event"):
        return int(diagnostic.WARN)
    return int(diagnostic.OK)


def _value(value: Any) -> str:
    return value if isinstance(value, str) else orjson.dumps(value).decode()


def diagnostics(status: dict[str, Any], time_ns: int) -> Any:
    """A ``diagnostic_msgs/msg/DiagnosticArray`` of one ``malc/<arm>/status`` message."""
    types = typestore().types
    arm = str(status.get("arm", ""))
    words = [str(status.get("state", "?"))]
    if status.get("trial") is not None:
        words.append(f"trial {status['trial']}")
    if status.get("max_error") is not None:
        errors = " ".join("-" if x is None else f"{np.degrees(x):.3g}"
                          for x in status["max_error"])
        words.append(f"max error {errors} deg")
    if status.get("abort_reason"):
        words.append(str(status["abort_reason"]))
    values = [types["diagnostic_msgs/msg/KeyValue"](key=str(k), value=_value(v))
              for k, v in status.items()]
    entry = types["diagnostic_msgs/msg/DiagnosticStatus"](
        level=_level(status), name=f"malc: {arm}", message=", ".join(words), hardware_id=arm,
        values=values)
    return types[DIAGNOSTIC_ARRAY](header=_header(time_ns), status=[entry])


def _stamp_ns(stamp: dict[str, Any]) -> int:
    return int(stamp["sec"]) * 1_000_000_000 + int(stamp["nsec"])


def tf_message(frames: dict[str, Any]) -> Any:
    """A ``tf2_msgs/msg/TFMessage`` of a trial file's ``/tf`` (``foxglove.FrameTransforms``)."""
    types = typestore().types
    out = []
    for t in frames["transforms"]:
        move, turn = t["translation"], t["rotation"]
        out.append(types["geometry_msgs/msg/TransformStamped"](
            header=_header(_stamp_ns(t["timestamp"]), t["parent_frame_id"]),
            child_frame_id=t["child_frame_id"],
            transform=types["geometry_msgs/msg/Transform"](
                translation=types["geometry_msgs/msg/Vector3"](
                    x=float(move["x"]), y=float(move["y"]), z=float(move["z"])),
                rotation=types["geometry_msgs/msg/Quaternion"](
                    x=float(turn["x"]), y=float(turn["y"]), z=float(turn["z"]),
                    w=float(turn["w"])))))
    return types[TF_MESSAGE](transforms=out)


def measured_joint_state(message: dict[str, Any], names: Sequence[str]) -> Any:
    """``sensor_msgs/msg/JointState`` of a trial file's ``/joint_states`` (Foxglove's layout:
    ``timestamp``, ``joints``; a value left out of a joint's entry is NaN), in ``names`` order."""
    entries = {entry["name"]: entry for entry in message["joints"]}

    def column(key: str) -> list[float]:
        return [float(entries[n].get(key, np.nan)) if n in entries else np.nan for n in names]

    return joint_state(_stamp_ns(message["timestamp"]), names, column("position"),
                       column("velocity"), column("effort"))
