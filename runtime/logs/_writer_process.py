"""The log writer process: turns the rows the loop fills in shared memory into MCAP messages.

Started by ``runtime.logs.writer.RunLogger`` in an isolated Python (``python -I``, see
``isolated_python``) with ``main([source, IN, OUT, HEALTH, PARENT_PID, LOOP_CPU])``: three pipe
file descriptors (commands in, replies out, health out; pickled tuples). Serialising and
compressing happen here, in another process, so they never take the loop's GIL.

Per trial: ``begin`` maps the trial's shared-memory record and opens ``trial-NNNN.mcap.part``;
every ``POLL_S`` the process reads the loop's progress counter and writes each new tick's
messages (``runtime.logs.messages``; log time = the tick's ``actual_ns``), closing a small zstd
chunk and flushing the file at least every ``FLUSH_S``; once the stop after a trial that ended
early has rows (its ``StopRecord``, in the same segment), the trial's rows are final and the
stop's follow them, numbered on from the trial's ticks; ``end`` writes the rest, the
``/malc/trial`` summary and the stops' accounts, finishes the file with its summary index,
fsyncs it and renames it into place. When the parent dies (pipe EOF or a new parent pid) the
process writes every row the loop completed, flushes, and exits, so the ``.part`` holds
everything up to the parent's last tick.

Failing to write while streaming (a full disk, the file or its folder deleted, the folder made
read-only so the finished file could not be put in place) is reported at once on the health
pipe, as one line, and the trial's streaming stops there. At every flush the process checks that
its file still has a name and that the folder can still take the finished file.

Files are created exclusively (``O_EXCL | O_NOFOLLOW``) and put in place without replacing
anything (``runtime.logs.folder``): a name planted in the run folder makes the trial fail, never
a write outside the folder.
"""

from __future__ import annotations

import errno
import mmap
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.writer import CompressionType, Writer

from runtime import __version__
from runtime.logs import channels as ch
from runtime.logs.folder import create_exclusive, link_into_place
from runtime.logs.messages import TrialMessages

POLL_S = 0.05
FLUSH_S = 0.2
# Chunks close on time (FLUSH_S) or on size, whichever comes first; small chunks keep each
# flush cheap and bound what a crash can lose.
CHUNK_BYTES = 256 * 1024

_dumps = orjson.dumps


def _robot(spec: dict[str, Any] | None) -> Any:
    """The arm's display model the RunLogger checked (cached per URDF), or None: a URDF that
    became unreadable since, or too large for the file's chunk bound, costs the file its 3D
    view, never the trial's log."""
    if spec is None:
        return None
    from runtime.arm.robot import RobotModelError, load_robot
    from runtime.logs.messages import oversized_description

    try:
        joints = spec["joints"]
        robot = load_robot(Path(spec["urdf"]),
                           int(joints) if isinstance(joints, int) else list(joints), spec["plane"])
    except RobotModelError as exc:
        print(f"malc: logs: {exc}; this trial file carries no URDF", file=sys.stderr)
        return None
    too_large = oversized_description(robot)
    if too_large is not None:
        print(f"malc: logs: {too_large}; this trial file carries no URDF", file=sys.stderr)
        return None
    return robot


def _attach(name: str, size: int) -> mmap.mmap:
    # POSIX shared memory lives in /dev/shm on Linux; mapping it directly (rather than through
    # multiprocessing.shared_memory) keeps this process out of the resource tracker, so the
    # segment's lifetime stays with the RunLogger that created it.
    fd = os.open(f"/dev/shm/{name}", os.O_RDONLY)
    try:
        return mmap.mmap(fd, size, prot=mmap.PROT_READ)
    finally:
        os.close(fd)


@dataclass(frozen=True)
class TrialFileSpec:
    """What the writer process needs to stream one trial's file (``RunLogger.begin_trial``
    builds it; it crosses the pipe pickled).

    ``layout`` maps each of the Record's arrays to ``(offset, shape, dtype)`` in the shared
    memory segment ``shm_name`` of ``shm_size`` bytes, and ``stop_layout`` the trial's
    ``StopRecord``'s (empty: none); ``plan`` and ``desired`` are the plan's
    and desired path's arrays (rad, rad/s, N m, s); ``tau_limit`` the torque limit per joint
    (N m); ``robot`` the arm's URDF source (``urdf``, ``joints``, ``plane``) or None; and the
    two metadata records are the file's ``malc.trial`` and ``malc.layout`` (strings).
    """

    trial: int
    part_path: str
    final_path: str
    shm_name: str
    shm_size: int
    layout: dict[str, tuple[int, tuple[int, ...], str]]
    stop_layout: dict[str, tuple[int, tuple[int, ...], str]]
    ticks: int
    joint_names: list[str]
    tau_limit: list[float]
    robot: dict[str, Any] | None
    plan: dict[str, np.ndarray]
    desired: dict[str, np.ndarray]
    metadata: dict[str, str]
    layout_metadata: dict[str, str]


class TrialFile:
    """One trial's MCAP file being streamed from a shared-memory Record."""

    def __init__(self, spec: TrialFileSpec) -> None:
        self.trial = spec.trial
        self.part_path = Path(spec.part_path)
        self.final_path = Path(spec.final_path)
        self._mm = _attach(spec.shm_name, spec.shm_size)
        self.rows = {
            name: np.ndarray(shape, dtype=np.dtype(dtype), buffer=self._mm, offset=offset)
            for name, (offset, shape, dtype) in spec.layout.items()
        }
        self.stop = {
            name: np.ndarray(shape, dtype=np.dtype(dtype), buffer=self._mm, offset=offset)
            for name, (offset, shape, dtype) in spec.stop_layout.items()
        }
        self.ticks = spec.ticks
        self.names = list(spec.joint_names)
        # Plan and desired path never change during a trial; converted to lists per batch of
        # rows (not once for the trial, which would cost ~50 bytes per float for long trials).
        self.plan = spec.plan
        self.desired = spec.desired
        robot = _robot(spec.robot)
        self.messages = TrialMessages(
            self.names, self.plan["kp"].tolist(), self.plan["kd"].tolist(),
            spec.tau_limit, self.ticks, robot)
        self.written = 0
        self.stop_written = 0
        self.trial_done: int | None = None  # the trial's ticks, final once its stop began
        if self.stop:
            # The stop's rows as the builder reads them: measured, command (gains per tick),
            # desired, and a plan time running on from the trial's.
            period = float(self.plan["t"][1] - self.plan["t"][0]) if self.ticks > 1 else 0.0
            self.stop_measured = {k: self.stop[k] for k in (
                "q", "qd", "tau", "scheduled_ns", "actual_ns", "lateness_ns", "overrun")}
            self.stop_plan = {k: self.stop[k] for k in ("q_ref", "qd_ref", "tau_ff", "kp", "kd")}
            self.stop_t = np.zeros(self.stop["phase"].shape[0])
            self.stop_plan["t"] = self.stop_t
            self.stop_desired = {"q": self.stop["desired_q"], "qd": self.stop["desired_qd"],
                                 "t": self.stop_t}
            self.stop_period = period
        self.last_time_ns = 0
        self.unflushed = False
        self.last_flush = time.monotonic()

        try:
            fd = create_exclusive(self.part_path)
        except BaseException:
            self._release()
            raise
        self._file = os.fdopen(fd, "wb")  # closed in finish/abandon
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"malc {__version__}")
        self.channel: dict[str, int] = {}
        for topic, schema_name in ch.SCHEMA_NAMES.items():
            if robot is None and topic in ch.ROBOT_CHANNELS:
                continue
            schema_id = self._writer.register_schema(
                name=schema_name, encoding=ch.SCHEMA_ENCODING, data=ch.schema_text(schema_name)
            )
            self.channel[topic] = self._writer.register_channel(
                topic=topic, message_encoding=ch.MESSAGE_ENCODING, schema_id=schema_id
            )
        self._writer.add_metadata(ch.METADATA_TRIAL, spec.metadata)
        self._writer.add_metadata(ch.METADATA_LAYOUT, spec.layout_metadata)
        if robot is not None:
            self._writer.add_metadata(ch.METADATA_ROBOT, {
                "urdf": str(robot.source), "sha256": robot.sha256, "name": robot.name,
                "root_link": robot.root_link, "world_frame": robot.world_frame,
                "joints": _dumps(robot.joint_names).decode(),
                "embedded_meshes": str(robot.embedded_meshes),
                "missing_meshes": _dumps(robot.missing_meshes).decode(),
            })
        self._writer.flush()

    def write_rows(self, upto: int | None = None) -> int:
        """Write the messages of every tick completed since the last call, the trial's then its
        stop's; returns ticks written. ``upto``: the trial's final tick count (at its end)."""
        stop_done = self._stop_done()
        if stop_done and self.trial_done is None:
            # The stop began, so the trial's loop has ended: its progress is final.
            self.trial_done = int(self.rows["progress"][0])
        if upto is not None:
            done = upto
        elif self.trial_done is not None:
            done = self.trial_done
        else:
            done = int(self.rows["progress"][0])
        a, b = self.written, min(done, self.ticks)
        written = 0
        if b > a:
            self._add(self.messages.rows(a, b, self.rows, self.plan, self.desired))
            self.written = b
            written += b - a
        c, d = self.stop_written, stop_done
        if d > c:
            first = self.written
            self.stop_t[c:d] = (first + np.arange(c, d)) * self.stop_period
            self._add(self.messages.rows(c, d, self.stop_measured, self.stop_plan,
                                         self.stop_desired,
                                         first_tick=first,
                                         phases=(self.stop["phase"], self.stop["stop"])))
            self.stop_written = d
            written += d - c
        return written

    def _stop_done(self) -> int:
        """The stop's rows filled so far (``StopRecord``: committed first, then progress)."""
        if not self.stop:
            return 0
        committed = int(self.stop["committed"][0])
        progress = int(self.stop["progress"][0])
        return min(committed + progress, int(self.stop["phase"].shape[0]))

    def _add(self, messages: Any) -> None:
        add, channel = self._writer.add_message, self.channel
        last = self.last_time_ns
        for topic, t_ns, data, sequence in messages:
            add(channel[topic], t_ns, data, t_ns, sequence)
            last = t_ns
        self.last_time_ns = last
        self.unflushed = True

    def maybe_flush(self) -> None:
        now = time.monotonic()
        if self.unflushed and now - self.last_flush >= FLUSH_S:
            self.flush(now)

    def flush(self, now: float | None = None) -> None:
        self._writer.flush()  # closes the open chunk and flushes the file object
        self.unflushed = False
        self.last_flush = time.monotonic() if now is None else now
        self.check_place()

    def check_place(self) -> None:
        """Raise ``OSError`` if the file lost its name or the folder can no longer take it."""
        if os.fstat(self._file.fileno()).st_nlink == 0:
            raise OSError(errno.ENOENT, "the trial file was deleted (the run folder is gone?)",
                          str(self.part_path))
        folder = self.part_path.parent
        if not os.access(folder, os.W_OK):
            raise OSError(errno.EACCES, "the run folder is no longer writable", str(folder))

    def finish(
        self, summary: dict[str, Any] | None, ticks_done: int,
        stops: dict[str, dict[str, Any]] | None = None,
    ) -> Path:
        """Write the rest, the summary and the stops' accounts (metadata name -> ``Brake``
        fields: ``malc.brake``, ``malc.release``), finish the file, rename it from ``.part``."""
        self.trial_done = ticks_done
        self.write_rows(ticks_done)
        if summary is not None:
            t_ns = self.last_time_ns if self.written else time.time_ns()
            self._writer.add_message(self.channel[ch.TRIAL], t_ns, _dumps(summary), t_ns, 0)
        for name, account in (stops or {}).items():
            # Metadata values are strings: each field as JSON text.
            self._writer.add_metadata(name, {k: _dumps(v).decode() for k, v in account.items()})
        self._writer.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()
        link_into_place(self.part_path, self.final_path)
        self._release()
        return self.final_path

    def abandon(self) -> Path:
        """Write what the loop completed and leave the file as ``.part`` (no summary index)."""
        try:
            self.write_rows()
            self.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
            self._release()
        return self.part_path

    def _release(self) -> None:
        self.rows.clear()
        self.stop.clear()
        for name in ("stop_measured", "stop_plan", "stop_desired"):
            getattr(self, name, {}).clear()
        self._mm.close()


class StreamingFailed(Exception):
    """The trial's streaming failed earlier (already reported): it cannot be finished."""


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, StreamingFailed):
        return str(exc)
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror}"
    return f"{type(exc).__name__}: {exc}"


def serve(
    conn_in: Connection, conn_out: Connection, parent_pid: int, health: Connection | None = None
) -> None:
    """Answer the RunLogger's commands until told to stop or the parent goes away.

    A failure while streaming is sent on ``health`` at once (and answered to the next
    command); failures are one line, and only a bug in this process prints a traceback."""
    trial: TrialFile | None = None
    failure: str | None = None  # an error while streaming, reported at the next command
    conn_out.send(("ready", os.getpid()))
    while True:
        try:
            message = conn_in.recv() if conn_in.poll(POLL_S) else None
        except (EOFError, OSError):
            message = ("parent-gone",)
        if message is None and os.getppid() != parent_pid:
            message = ("parent-gone",)
        if message is not None:
            kind = message[0]
            if kind == "parent-gone":
                if trial is not None and failure is None:
                    trial.abandon()
                return
            try:
                if failure is not None and kind in ("end", "abandon"):
                    raise StreamingFailed(failure)
                if kind == "begin":
                    if trial is not None:
                        raise RuntimeError(f"trial {trial.trial} is still open")
                    failure = None
                    trial = TrialFile(message[1])
                    conn_out.send(("ok", trial.trial))
                elif kind == "end":
                    assert trial is not None, "end without begin"
                    path = trial.finish(*message[1:])
                    trial = None
                    conn_out.send(("ok", str(path)))
                elif kind == "abandon":
                    left = trial.abandon() if trial is not None else None
                    trial = None
                    conn_out.send(("ok", None if left is None else str(left)))
                elif kind == "stop":
                    conn_out.send(("ok", None))
                    return
                else:
                    raise RuntimeError(f"unknown command {kind!r}")
            except Exception as exc:  # noqa: BLE001 - reported to the RunLogger, which raises
                if not isinstance(exc, OSError | StreamingFailed):
                    traceback.print_exc(file=sys.stderr)  # a bug here: its traceback helps
                trial, failure = None, None
                conn_out.send(("error", _one_line(exc)))
            continue
        if trial is not None and failure is None:
            try:
                trial.write_rows()
                trial.maybe_flush()
            except Exception as exc:  # noqa: BLE001 - kept for the next command's reply
                if not isinstance(exc, OSError):
                    traceback.print_exc(file=sys.stderr)
                failure = f"writing trial {trial.trial} failed: {_one_line(exc)}"
                if health is not None:
                    try:
                        health.send(("fault", failure))
                    except OSError:
                        pass


def keep_off_the_loop(loop_cpu: int) -> None:
    """Run on the CPUs the real-time loop does not use, a little below normal priority.

    Compressing a chunk takes milliseconds; on the loop's CPU it would compete with the loop
    whenever the loop cannot get SCHED_FIFO.
    """
    try:
        cpus = os.sched_getaffinity(0) - {loop_cpu}
        if cpus:
            os.sched_setaffinity(0, cpus)
    except (AttributeError, OSError):
        pass
    try:
        os.nice(5)
    except OSError:
        pass


def main(argv: list[str]) -> int:
    """``argv[1:6]``: command, reply and health descriptors, the parent's pid, the loop's CPU."""
    # Ctrl-C goes to the main process, which stops the trial and finishes its log through us.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    fd_in, fd_out, fd_health, parent_pid, loop_cpu = (int(x) for x in argv[1:6])
    keep_off_the_loop(loop_cpu)
    conn_in = Connection(fd_in, writable=False)
    conn_out = Connection(fd_out, readable=False)
    health = Connection(fd_health, readable=False)
    try:
        serve(conn_in, conn_out, parent_pid, health)
    except (BrokenPipeError, EOFError):
        pass
    return 0
