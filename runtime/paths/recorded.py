"""A demonstrated path as the desired path: joint positions against time read from a file.

``task.kind = "recorded"`` (``[task.recorded]``): a person moved the arm (``malc record``) or
another system logged a motion, and the arm is to learn that motion. The file is

- a CSV: a header naming a time column (s) first, then one column per joint of ``arm.joints``
  (rad), in any order (other columns are left out); or no header, the time and then every joint
  in ``arm.joints``' order. ``#`` starts a comment line;
- an MCAP file: the messages on ``topic`` (``/joint_states``), either Foxglove's
  ``foxglove.JointStates`` in JSON (what malc's trial files and ``malc record`` carry) or ROS 2's
  ``sensor_msgs/msg/JointState`` in CDR (decoded by ``mcap_ros2``, the mcap library's ROS 2
  support). A message's own stamp is its time (``timestamp``, ``header.stamp``), its log time
  where the stamp is zero. Joints are found by name.

From the samples to the path:

1. Every sample's positions must lie in the position window: the first that does not refuses
   the task, naming its time, joint and value (``RecordingRefused``, exit 2, nothing moved).
2. The samples are resampled to the loop's rate by linear interpolation, held at their first
   and last positions for ``REST_PERIODS`` periods of the cut-off on either side.
3. The zero-phase Butterworth low-pass (``FILTER_ORDER``, forwards and backwards, so no lag and
   twice the order's roll-off) at ``cutoff_hz`` smooths them; the held ends give it room, so
   the smoothed motion starts and ends at rest instead of being cut where the file begins. The
   velocity and acceleration the feedforward needs are its second-order differences.
4. The samples at either end that stay within ``REST_RAD`` of their end position are trimmed
   off (the filter's tails, motion below a micro-radian); the path's first and last
   velocities and accelerations are then zero exactly.
5. The smoothed path is checked against the position window and the speed limit (the time
   named is the recording's), then, like every task, against the torque limit
   (``runtime.control.preflight.check_task``).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.errors import BadInput, ConfigError
from runtime.trial import DesiredPath

if TYPE_CHECKING:
    from runtime.config import RunConfig

FILTER_ORDER = 4
"""The Butterworth low-pass's order; run forwards and backwards, its roll-off is twice this."""
REST_PERIODS = 6.0
"""Periods of the cut-off held at rest before and after the recording: the smoothed motion's
tails are below ``REST_RAD`` within them (a 4th-order Butterworth's slowest pole decays by
1e-7 in 6 periods of its cut-off)."""
REST_RAD = 1e-6
"""Motion below this (rad) at the ends of the smoothed path is the filter's tail: trimmed."""
MIN_SAMPLE_RATE = 4.0
"""The recording's median sample rate must be at least this many times ``cutoff_hz``."""
MAX_SAMPLES = 50_000_000
"""Most samples read from a file (a 600 s path at 20 kHz is 12 million ticks)."""
MAX_DURATION_S = 600.0
"""The longest recorded path, s (``task.duration``'s bound)."""


class RecordingRefused(BadInput):
    """The recording cannot be the task's path; nothing has moved."""


@dataclass(frozen=True)
class Recording:
    """The samples of a file: times (K,) in s from the first sample, positions (K, n) in rad in
    ``arm.joints``' order; ``source`` names the file for messages, ``t0`` is the first sample's
    time in messages (s: a CSV's own time, 0 for an MCAP file's first message)."""

    t: np.ndarray
    q: np.ndarray
    source: str
    t0: float = 0.0


@dataclass(frozen=True)
class RecordedPath(DesiredPath):
    """A desired path made from a recording: ``offset_s`` is the recording's time (as messages
    name it, ``Recording.t0``) of the path's first tick, so that tick ``k`` is ``t[k] +
    offset_s`` there;
    ``source`` names the file; ``change`` is the smoothing's largest change of a position
    (rad), and ``samples`` and ``sample_rate_hz`` what the file held."""

    offset_s: float = 0.0
    source: str = ""
    change: float = 0.0
    samples: int = 0
    sample_rate_hz: float = 0.0

    def recording_time(self, tick: int) -> float:
        """Tick ``tick``'s time in the recording, s from its first sample."""
        return float(self.t[tick]) + self.offset_s


def recorded_path(config: RunConfig) -> RecordedPath:
    """The desired path of ``config``'s recorded task (module docstring).

    Raises ``RecordingRefused`` for a file that cannot be read or a motion that leaves the position
    window or the speed limit, naming the sample.
    """
    recorded = config.task.recorded
    recording = read_recording(Path(recorded.file).expanduser(), list(config.arm.joints),
                               recorded.topic)
    check_positions(recording, config)
    path = smooth(recording, config.loop.rate_hz, recorded.cutoff_hz)
    check_path(path, config)
    return path


# -- reading ------------------------------------------------------------------------------------


def read_recording(path: Path, joints: list[str], topic: str = "/joint_states") -> Recording:
    """The samples of a CSV or MCAP file (module docstring), sorted check included: times must
    rise strictly and every value be finite."""
    if not path.is_file():
        raise RecordingRefused(f"task.recorded.file: no such file: {path}")
    suffix = path.suffix.lower()
    if suffix == ".csv":
        t, q = _read_csv(path, joints)
    elif suffix == ".mcap":
        t, q = _read_mcap(path, joints, topic)
    else:
        raise RecordingRefused(f"task.recorded.file: {path.name}: not a .csv or .mcap file")
    name = path.name
    if t.shape[0] < 2:
        raise RecordingRefused(
            f"task refused: {name} holds {t.shape[0]} sample(s); a path needs two or more")
    steps = np.diff(t)
    bad = np.flatnonzero(~(steps > 0))
    if bad.size:
        k = int(bad[0]) + 1
        raise RecordingRefused(
            f"task refused: {name}: sample {k} at t = {t[k]:.6g} s does not come after sample "
            f"{k - 1} at t = {t[k - 1]:.6g} s (times must rise)")
    # Times are named as the file gives them: a CSV's own column, an MCAP's from its first
    # message (its stamps are the epoch's).
    t0 = float(t[0]) if suffix == ".csv" else 0.0
    return Recording(t=t - float(t[0]), q=q, source=name, t0=t0)


def _read_csv(path: Path, joints: list[str]) -> tuple[np.ndarray, np.ndarray]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise RecordingRefused(f"task.recorded.file: cannot read {path.name} ({exc})") from None
    lines = [(number, line) for number, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise RecordingRefused(f"task refused: {path.name} has no samples")
    rows = list(csv.reader(io.StringIO("\n".join(line for _, line in lines))))
    head = [cell.strip() for cell in rows[0]]
    if _numbers(head) is None:
        columns = _csv_columns(head, joints, path.name)
        body = list(zip(lines[1:], rows[1:], strict=True))
    else:
        if len(head) != len(joints) + 1:
            raise RecordingRefused(
                f"task refused: {path.name} has no header and {len(head)} columns; without a "
                f"header it needs the time and then one column per joint ({len(joints) + 1})")
        columns = list(range(len(joints) + 1))
        body = list(zip(lines, rows, strict=True))
    if len(body) > MAX_SAMPLES:
        raise RecordingRefused(f"task refused: {path.name} has over {MAX_SAMPLES} samples")
    values = np.empty((len(body), len(joints) + 1))
    names = ["time", *joints]
    for i, ((number, _), row) in enumerate(body):
        numbers = _numbers([row[c].strip() if c < len(row) else "" for c in columns])
        if numbers is None or not all(math.isfinite(x) for x in numbers):
            cells = [row[c].strip() if c < len(row) else "" for c in columns]
            bad = next((k for k, cell in enumerate(cells) if not _finite(cell)), 0)
            raise RecordingRefused(f"task refused: {path.name} line {number}: {names[bad]} is "
                              f"{cells[bad]!r}, not a finite number")
        values[i] = numbers
    return values[:, 0], values[:, 1:]


def _csv_columns(head: list[str], joints: list[str], name: str) -> list[int]:
    """The header's columns of the time (the first) and of each joint, in ``joints``' order."""
    missing = [joint for joint in joints if joint not in head[1:]]
    if missing:
        raise RecordingRefused(
            f"task refused: {name}'s header has no column for {missing[0]} (a time column, then "
            f"one per joint of arm.joints: {', '.join(joints)}; it has {', '.join(head)})")
    return [0, *(head.index(joint, 1) for joint in joints)]


def _numbers(cells: list[str]) -> list[float] | None:
    try:
        return [float(cell) for cell in cells]
    except ValueError:
        return None


def _finite(cell: str) -> bool:
    try:
        return math.isfinite(float(cell))
    except ValueError:
        return False


def _read_mcap(path: Path, joints: list[str], topic: str) -> tuple[np.ndarray, np.ndarray]:
    """The joint states on ``topic``: Foxglove's in JSON or ROS 2's in CDR (module docstring)."""
    import orjson
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    times: list[int] = []
    rows: list[list[float]] = []
    index = {joint: k for k, joint in enumerate(joints)}
    name = path.name
    decoders: dict[int, Any] = {}
    try:
        with path.open("rb") as stream:
            reader = make_reader(stream)
            seen = False
            for schema, channel, message in reader.iter_messages(topics=[topic]):
                seen = True
                if len(rows) >= MAX_SAMPLES:
                    raise RecordingRefused(f"task refused: {name} has over {MAX_SAMPLES} samples "
                                      f"on {topic}")
                kind = schema.name if schema is not None else ""
                if kind == "foxglove.JointStates" and channel.message_encoding == "json":
                    decoded = orjson.loads(message.data)
                    stamp = decoded.get("timestamp") or {}
                    entries = {e.get("name"): e.get("position") for e in decoded.get("joints", [])}
                elif kind == "sensor_msgs/msg/JointState" and channel.message_encoding == "cdr":
                    decode = decoders.get(channel.id)
                    if decode is None:
                        decode = decoders[channel.id] = _ros2_decoder(schema)
                    ros = decode(message.data)
                    stamp = {"sec": ros.header.stamp.sec, "nsec": ros.header.stamp.nanosec}
                    entries = dict(zip(ros.name, ros.position, strict=False))
                else:
                    raise RecordingRefused(
                        f"task refused: {name}: {topic} carries {kind or 'no schema'} in "
                        f"{channel.message_encoding}, not foxglove.JointStates (json) nor "
                        "sensor_msgs/msg/JointState (cdr)")
                ns = int(stamp.get("sec", 0)) * 1_000_000_000 + int(stamp.get("nsec", 0))
                ns = ns or int(message.log_time)
                seconds = ns * 1e-9
                row = [math.nan] * len(joints)
                for joint, position in entries.items():
                    k = index.get(joint)
                    if k is not None and position is not None:
                        row[k] = float(position)
                missing = next((joints[k] for k, x in enumerate(row) if not math.isfinite(x)),
                               None)
                if missing is not None:
                    raise RecordingRefused(
                        f"task refused: {name}: the {topic} message at t = {seconds:.6f} s has "
                        f"no finite position of {missing}")
                times.append(ns)
                rows.append(row)
            if not seen:
                raise RecordingRefused(f"task refused: {name} has no messages on {topic}")
    except RecordingRefused:
        raise
    except (McapError, OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        text = str(exc).strip().splitlines()
        raise RecordingRefused(f"task.recorded.file: cannot read {name} as MCAP joint states "
                          f"({type(exc).__name__}: {text[0] if text else ''})") from None
    # Nanoseconds from the first sample, then seconds: the epoch's 1.7e9 s would cost a float
    # its last microsecond.
    stamps = np.asarray(times, dtype=np.int64)
    return (stamps - stamps[0]) * 1e-9, np.asarray(rows, dtype=float)


def _ros2_decoder(schema: Any) -> Any:
    """A decoder of one ROS 2 message type, from the schema the file carries (mcap_ros2)."""
    from mcap_ros2.decoder import DecoderFactory

    decode = DecoderFactory().decoder_for("cdr", schema)
    if decode is None:
        raise RecordingRefused(f"task refused: no ROS 2 decoder for {schema.name}")
    return decode


# -- checks and smoothing -----------------------------------------------------------------------


def _refuse(source: str, joint: str, what: str, value: float, unit: str, time_s: float,
            low: float, high: float, sample: str = "") -> RecordingRefused:
    return RecordingRefused(
        f"task refused: {source}: {joint} {what} {value:.6g} {unit} at t = {time_s:.3f} s"
        f"{sample} leaves the limit [{low:g}, {high:g}] {unit}")


def check_positions(recording: Recording, config: RunConfig) -> None:
    """Every sample of the file within the position window, else the first that is not."""
    limits = config.arm.limits
    low, high = np.asarray(limits.position_min), np.asarray(limits.position_max)
    bad = (recording.q < low) | (recording.q > high)
    if bad.any():
        k, j = (int(x) for x in np.argwhere(bad)[0])
        raise _refuse(recording.source, config.arm.joints[j], "position",
                      float(recording.q[k, j]), "rad", recording.t0 + float(recording.t[k]),
                      float(low[j]),
                      float(high[j]), f" (sample {k})")


def check_path(path: RecordedPath, config: RunConfig) -> None:
    """The smoothed path within the position window and the speed limit (the Butterworth's
    overshoot can take a position past a sample's), naming the recording's time."""
    limits = config.arm.limits
    low, high = np.asarray(limits.position_min), np.asarray(limits.position_max)
    speed = np.asarray(limits.velocity)
    for what, values, lo, hi, unit in (("position", path.q, low, high, "rad"),
                                       ("velocity", path.qd, -speed, speed, "rad/s")):
        bad = (values < lo) | (values > hi)
        if bad.any():
            k, j = (int(x) for x in np.argwhere(bad)[0])
            raise _refuse(path.source, config.arm.joints[j], f"{what} (smoothed)",
                          float(values[k, j]), unit, path.recording_time(k), float(lo[j]),
                          float(hi[j]))


def smooth(recording: Recording, rate_hz: float, cutoff_hz: float) -> RecordedPath:
    """The recording resampled at ``rate_hz`` and smoothed at ``cutoff_hz``, at rest at both
    ends (module docstring, steps 2-4)."""
    from scipy.signal import butter, sosfiltfilt  # between trials only

    t, q, name = recording.t, recording.q, recording.source
    duration = float(t[-1])
    if duration > MAX_DURATION_S:
        raise RecordingRefused(f"task refused: {name} lasts {duration:.1f} s, over the "
                          f"{MAX_DURATION_S:g} s a task may")
    sample_rate = 1.0 / float(np.median(np.diff(t)))
    if sample_rate < MIN_SAMPLE_RATE * cutoff_hz:
        raise ConfigError(
            f"task.recorded.cutoff_hz: {name} is sampled at {sample_rate:.3g} Hz, too sparse to "
            f"smooth at {cutoff_hz:g} Hz (it needs {MIN_SAMPLE_RATE * cutoff_hz:g} Hz or a lower "
            "cut-off)")
    gaps = np.diff(t)
    widest = int(np.argmax(gaps))
    if gaps[widest] > 1.0 / (2.0 * cutoff_hz):
        raise RecordingRefused(
            f"task refused: {name} has no sample for {gaps[widest]:.3f} s after t = "
            f"{t[widest]:.3f} s: a gap wider than half a period of the {cutoff_hz:g} Hz "
            "cut-off cannot be smoothed over")
    period = 1.0 / rate_hz
    pad = math.ceil(REST_PERIODS / cutoff_hz * rate_hz)
    ticks = int(math.floor(duration * rate_hz + 1e-9)) + 1
    grid = np.arange(ticks) * period
    resampled = np.column_stack([np.interp(grid, t, q[:, j]) for j in range(q.shape[1])])
    held = np.concatenate([np.repeat(resampled[:1], pad, axis=0), resampled,
                           np.repeat(resampled[-1:], pad, axis=0)])
    sos = butter(FILTER_ORDER, cutoff_hz / (rate_hz / 2.0), output="sos")
    smoothed = sosfiltfilt(sos, held, axis=0, padtype="constant")
    moving = np.flatnonzero(np.any(np.abs(smoothed - smoothed[0]) > REST_RAD, axis=1))
    stopped = np.flatnonzero(np.any(np.abs(smoothed - smoothed[-1]) > REST_RAD, axis=1))
    if moving.size == 0:
        raise RecordingRefused(f"task refused: {name}: the arm does not move (every joint stays "
                          f"within {REST_RAD:g} rad)")
    first, last = max(int(moving[0]) - 1, 0), min(int(stopped[-1]) + 1, held.shape[0] - 1)
    path_q = np.ascontiguousarray(smoothed[first : last + 1])
    if path_q.shape[0] < 3:
        raise RecordingRefused(f"task refused: {name}: the motion lasts under three ticks")
    qd = np.gradient(path_q, period, axis=0, edge_order=2)
    qdd = np.gradient(qd, period, axis=0, edge_order=2)
    # At rest at both ends: what is left there is below a micro-radian of motion.
    qd[0] = qd[-1] = 0.0
    qdd[0] = qdd[-1] = 0.0
    change = float(np.abs(smoothed[pad : pad + ticks] - resampled).max())
    return RecordedPath(
        t=np.arange(path_q.shape[0]) * period, q=path_q, qd=qd, qdd=qdd,
        offset_s=recording.t0 + (first - pad) * period, source=name, change=change,
        samples=int(t.shape[0]), sample_rate_hz=sample_rate,
    )
