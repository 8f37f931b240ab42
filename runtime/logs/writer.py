"""Streaming a run's trials to MCAP without touching the loop: ``RunLogger``.

The loop runs in this process and must not lose microseconds to logging, so serialising and
compression happen in a separate writer process (``runtime.logs._writer_process``). The hand-over
is shared memory: ``begin_trial`` allocates the trial's ``Record`` arrays in one
``multiprocessing.shared_memory`` segment (pre-faulted, so the loop never takes a page fault), the
loop fills row ``i`` and advances ``record.progress[0] = i + 1``, and the writer process polls the
progress counter every 50 ms and streams the new rows. The loop's side costs nothing per tick
beyond writing its arrays.

Files (DESIGN.md, Logs): ``<root>/<run_id>/run.json`` (configuration and version) and
``trial-NNNN.mcap``, streamed as ``trial-NNNN.mcap.part`` and renamed when the trial ends.

A trial that ends early is followed by its stop (``runtime.control.stop``), and the file records
that too: ``begin_trial`` also allocates the trial's ``StopRecord`` in the same segment
(``stop_record``), which the stop plays into, and the writer streams its rows after the
trial's, on the same channels, marked on ``/malc/phase`` (``runtime.logs.messages``), through to
the last tick before the motors are released. Its pages are not touched in advance (a stop is
rare, and a page fault costs microseconds, not a tick).

The writer's health is watched while a trial runs, not only at its end: the writer reports a
failure to write (a full disk, a folder deleted or made read-only) on a pipe of its own the
moment it happens, and its death closes that pipe. A watcher thread turns either into
``on_fault(reason)`` at once (the run's stop flag), well within the 250 ms flush bound, so the
arm brakes instead of moving on unlogged.

The writer process is started isolated from the caller's directory and environment (``python
-I``, with the folder ``runtime`` was imported from as the only path added), so nothing in the
current directory or in ``PYTHONPATH`` runs in it. The run folder is locked for as long as the run
and its writer live (``runtime.logs.folder``).
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from multiprocessing import shared_memory
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from runtime import __version__
from runtime.errors import EXIT_SAFETY, LogFileError, MalcError
from runtime.logs import channels as ch
from runtime.logs._writer_process import TrialFileSpec
from runtime.logs.folder import (
    RunFolderLock,
    create_exclusive,
    free_name,
    read_regular,
    write_atomically,
)
from runtime.trial import ABSENT, Brake, DesiredPath, Plan, Record, StopRecord, TrialSummary

if TYPE_CHECKING:
    from drivers.can.framelog import FrameLog
    from runtime.config import RunConfig

RUN_JSON = "run.json"
_ALIGN = 64  # cache-line alignment of every shared array
_RECORD_ARRAYS = ("q", "qd", "tau", "scheduled_ns", "actual_ns", "lateness_ns", "overrun",
                  "progress")
_STOP_ARRAYS = (*StopRecord.JOINT_ARRAYS, *(name for name, _ in StopRecord.TICK_ARRAYS),
                "committed", "progress")
_STARTUP_TIMEOUT_S = 30.0
_REPLY_TIMEOUT_S = 120.0
RUN_JSON_LIMIT = 64 * 1024 * 1024  # bytes: a run.json larger than this is not malc's


class LogWriterError(MalcError, RuntimeError):
    """The log writer process failed or died; the trial's log is incomplete. A fault: exit 3."""

    exit_code = EXIT_SAFETY


def config_document(config: RunConfig) -> dict[str, Any]:
    """The configuration as ``run.json`` stores it: a dict ``config_from_dict`` accepts."""
    data = config.to_dict()
    data.pop("source", None)
    return data


_WRITER_BOOT = (
    "import sys; source = sys.argv[1]\n"
    "if source not in sys.path: sys.path.insert(0, source)\n"
    "from runtime.logs._writer_process import main; sys.exit(main(sys.argv[1:]))"
)


def isolated_python(code: str, *args: str) -> list[str]:
    """The command running ``code`` in this Python, isolated from the current directory.

    ``-I``: neither the current directory nor ``PYTHONPATH`` nor the user's site directory is on
    the path; the folder ``runtime`` was imported from is put first unless it is already there
    (a source checkout; an installed package is found where it is). ``code`` gets that folder as
    ``sys.argv[1]`` and ``args`` after it.
    """
    import runtime

    source = str(Path(runtime.__file__).resolve().parents[1])
    return [sys.executable, "-I", "-c", code, source, *args]


def _loop_cpu(cpu: int) -> int | None:
    """The CPU the real-time loop pins itself to (``runtime.control.loop.realtime_section``'s
    rule)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    if cpu >= 0:
        return cpu
    return cpus[-1] if len(cpus) > 1 else None


def _robot_spec(config: RunConfig) -> dict[str, Any] | None:
    """What the writer needs to put the arm's URDF and transforms in each trial file, or None
    (with one line on stderr) when the configured URDF does not describe the arm."""
    from runtime.arm.robot import RobotModelError, arm_urdf, robot_for
    from runtime.logs.messages import oversized_description

    try:
        robot = robot_for(config)
    except RobotModelError as exc:
        print(f"malc: logs: {exc}; the trial files carry no URDF for Foxglove's 3D panel",
              file=sys.stderr)
        return None
    too_large = oversized_description(robot)
    if too_large is not None:
        print(f"malc: logs: {too_large}; the trial files carry no URDF for Foxglove's 3D panel",
              file=sys.stderr)
        return None
    for mesh in robot.missing_meshes:
        print(f"malc: logs: {robot.source.name}: mesh {mesh} not found; Foxglove will not "
              f"draw it", file=sys.stderr)
    return {"urdf": str(arm_urdf(config)), "joints": list(config.arm.joints),
            "plane": config.arm.plane}


class SharedArena:
    """An ``Allocator`` for ``Record.allocate`` carving aligned arrays out of one shm segment.

    The arrays are views on a private mapping of the segment, so they stay valid for as long as
    anything references them, after the segment's name is unlinked.
    """

    def __init__(self, size: int) -> None:
        shm = shared_memory.SharedMemory(create=True, size=max(size, 1))
        self._shm = shm
        self.name = shm.name
        self.size = shm.size
        fd = os.open(f"/dev/shm/{shm.name}", os.O_RDWR)
        try:
            self._mm = mmap.mmap(fd, self.size)
        finally:
            os.close(fd)
        shm.close()  # nothing exported from shm.buf: the arrays live on self._mm
        self._used = 0
        self.offsets: dict[int, tuple[int, tuple[int, ...], str]] = {}

    def __call__(self, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        array = self.carve(shape, dtype)
        array.fill(0)  # touch every page now, not on the loop's first write to it
        return array

    def carve(self, shape: tuple[int, ...], dtype: type) -> np.ndarray:
        """The next aligned array, its pages left untouched (a new segment reads as zeros)."""
        dt = np.dtype(dtype)
        offset = -(-self._used // _ALIGN) * _ALIGN
        count = int(np.prod(shape, dtype=np.int64))
        if offset + count * dt.itemsize > self.size:
            raise MemoryError("shared arena too small for the record")
        array = np.ndarray(shape, dtype=dt, buffer=self._mm, offset=offset)
        self._used = offset + count * dt.itemsize
        self.offsets[id(array)] = (offset, tuple(shape), dt.str)
        return array

    def unlink(self) -> None:
        """Remove the segment's name (the mappings stay valid until released)."""
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass

    @staticmethod
    def size_for(plan: Plan, desired: DesiredPath, stop_ticks: int = 0) -> int:
        """Bytes the record of ``plan`` needs, alignment included, and with ``stop_ticks`` a
        ``StopRecord`` of that many ticks after it."""
        sizes: list[int] = []

        def measure(shape: tuple[int, ...], dtype: type) -> np.ndarray:
            sizes.append(int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
            return np.empty(shape, dtype=dtype)

        Record.allocate(plan, desired, allocator=measure)
        if stop_ticks:
            StopRecord.allocate(stop_ticks, plan.joints, allocator=measure)
        return sum(-(-s // _ALIGN) * _ALIGN for s in sizes) + _ALIGN


class RunLogger:
    """The log of one run: ``run.json`` and one MCAP file per trial, written by another process.

    Parameters
    ----------
    root
        Folder for runs (``logs/`` by default in the CLI).
    run_id
        Name of the run's folder under ``root``.
    config
        The run's validated configuration, stored in ``run.json`` with malc's version.
    joint_names
        The arm's joint names, in joint order (``/joint_states`` names).
    resume
        Continue writing into an existing run folder (``malc run --resume``) instead of creating
        a new one.

    Use as ``record = begin_trial(...)``; the loop fills rows; ``end_trial(record, summary)``.
    ``close()`` is idempotent and is to be called on every path (or use ``with``).
    """

    def __init__(
        self,
        root: Path,
        run_id: str,
        config: RunConfig,
        joint_names: list[str],
        *,
        resume: bool = False,
        lock: RunFolderLock | None = None,
        on_fault: Callable[[str], None] | None = None,
    ) -> None:
        self.run_dir = Path(root) / run_id
        self.run_id = run_id
        self.joint_names = list(joint_names)
        self.fault: str | None = None  # the writer's first failure, as on_fault was told
        self._on_fault = on_fault
        self._proc: subprocess.Popen[bytes] | None = None
        self._send: Connection | None = None
        self._recv: Connection | None = None
        self._health: Connection | None = None
        self._watcher: threading.Thread | None = None
        self._closing = False
        self._active: tuple[int, Record, SharedArena] | None = None
        self._ending: int | None = None  # the trial end_trial is finishing
        #: The open trial's stop record (``begin_trial``), for the stop that may follow it.
        self.stop_record: StopRecord | None = None
        # The trial's stop and the run's last, which follows it in the same file.
        safety = config.safety
        self._stop_ticks = StopRecord.ticks_for(
            config.loop.rate_hz, safety.brake_timeout, list(config.arm.limits.velocity),
            list(safety.brake_acceleration), list(safety.brake_jerk), stops=2)
        self._closed = False
        self._lock = lock
        # The raw CAN frame log (logs.can_frames): the log, its file suffix, the trial on file.
        self._frames: tuple[FrameLog, str] | None = None
        self._frames_trial: int | None = None
        self.tau_limit = [float(x) for x in config.arm.limits.torque]
        self.robot = _robot_spec(config)
        try:
            self._write_run_json(config, resume)
            self._start_writer(_loop_cpu(config.loop.cpu))
        except BaseException:
            self.close()  # the caller never gets the object, so it cannot close it
            raise

    # -- run folder -------------------------------------------------------------------------

    def _write_run_json(self, config: RunConfig, resume: bool) -> None:
        path = self.run_dir / RUN_JSON
        now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        if resume:
            if not os.path.lexists(path):
                raise LogFileError(f"{self.run_dir}: not a run folder (no {RUN_JSON})")
            if self._lock is None:
                self._lock = RunFolderLock(self.run_dir)
            try:
                document = orjson.loads(read_regular(path, RUN_JSON_LIMIT))
            except orjson.JSONDecodeError as exc:
                raise LogFileError(f"{path}: not valid JSON: {exc}") from exc
            if not isinstance(document, dict):
                raise LogFileError(f"{path}: not a malc run.json")
            document.setdefault("resumed", []).append({"time": now, "malc_version": __version__})
        else:
            try:
                self.run_dir.mkdir(parents=True, exist_ok=False)
            except FileExistsError as exc:
                raise LogFileError(f"{self.run_dir}: run folder exists already") from exc
            if self._lock is None:
                self._lock = RunFolderLock(self.run_dir)
            document = {
                "run_id": self.run_id,
                "malc_version": __version__,
                "created": now,
                "source": config.source,
                "joint_names": self.joint_names,
                "config": config_document(config),
            }
        self._replace_run_json(document)

    def _replace_run_json(self, document: dict[str, Any]) -> None:
        data = orjson.dumps(document, option=orjson.OPT_INDENT_2)
        write_atomically(self.run_dir / RUN_JSON, data)

    def record_fault(self, trial: int, phase: str, reason: str) -> str | None:
        """Add a fault to ``run.json``'s ``faults`` list: the aborts no trial file holds (a
        reset or settle that failed) as well as those of trials, so one file lists them all.

        Never raises: a full disk or a read-only folder must not turn a fault into another one.
        Returns None, or why ``run.json`` could not be updated (one line).
        """
        return self._append_run_json("faults", {"trial": trial, "phase": phase, "reason": reason},
                                     reason)

    def record_stop(self, trial: int, phase: str, brake: Brake) -> str | None:
        """Add a stop (how the arm was braked and released) to ``run.json``'s ``stops`` list.

        Like ``record_fault``, never raises; returns None or why it could not be written."""
        return self._append_run_json("stops", {"trial": trial, "phase": phase,
                                               **brake.to_dict()}, brake.describe())

    def _append_run_json(self, key: str, entry: dict[str, Any], what: str) -> str | None:
        """Append ``entry`` to ``run.json``'s ``key`` list; None, or why not, naming ``what``
        could not be recorded."""
        path = self.run_dir / RUN_JSON
        stamped = {"time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), **entry}
        try:
            document = orjson.loads(read_regular(path, RUN_JSON_LIMIT))
            document.setdefault(key, []).append(stamped)
            self._replace_run_json(document)
        except (OSError, orjson.JSONDecodeError, AttributeError, LogFileError) as exc:
            why = getattr(exc, "strerror", None) or exc
            return f"{path}: cannot record the {key[:-1]} ({why}): {what}"
        return None

    def record_convergence(self, convergence: dict[str, Any]) -> str | None:
        """Set ``run.json``'s ``convergence``: whether the run ended converged, the trial it
        first converged at and how many trials since fell outside the tolerance.

        Like ``record_fault``, never raises; returns None or why it could not be written."""
        path = self.run_dir / RUN_JSON
        try:
            document = orjson.loads(read_regular(path, RUN_JSON_LIMIT))
            document["convergence"] = convergence
            self._replace_run_json(document)
        except (OSError, orjson.JSONDecodeError, TypeError, LogFileError) as exc:
            why = getattr(exc, "strerror", None) or exc
            return f"{path}: cannot record the convergence ({why})"
        return None

    def record_run_fields(self, fields: dict[str, Any]) -> None:
        """Set top-level fields of ``run.json``: what the run's tasks depend on (``tasks``) and
        where their first plans came from (``plans_from``), written before the first trial."""
        path = self.run_dir / RUN_JSON
        document = orjson.loads(read_regular(path, RUN_JSON_LIMIT))
        document.update(fields)
        self._replace_run_json(document)

    def record_learning_event(self, event: dict[str, Any]) -> None:
        """Add a learning event (a rollback to the best plan, a refused plan and what replaced
        it) to ``run.json``'s ``learning_events`` list, with the time."""
        path = self.run_dir / RUN_JSON
        document = orjson.loads(path.read_bytes())
        stamp = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        document.setdefault("learning_events", []).append({"time": stamp, **event})
        self._replace_run_json(document)

    # -- writer process ---------------------------------------------------------------------

    def _start_writer(self, loop_cpu: int | None) -> None:
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        health_r, health_w = os.pipe()
        # The lock's descriptor goes to the writer too: the folder stays locked until both
        # processes are gone, so a resume cannot start while a killed run's writer still writes.
        lock_fd = self._lock.fd if self._lock is not None else None
        passed = (to_child_r, from_child_w, health_w) + ((lock_fd,) if lock_fd is not None else ())
        try:
            self._proc = subprocess.Popen(
                isolated_python(_WRITER_BOOT, str(to_child_r), str(from_child_w), str(health_w),
                                str(os.getpid()), str(-1 if loop_cpu is None else loop_cpu)),
                pass_fds=passed,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                # Its own session: a terminal's Ctrl-C reaches the main process only, which then
                # finishes the trial's log through the writer.
                start_new_session=True,
            )
        finally:
            os.close(to_child_r)
            os.close(from_child_w)
            os.close(health_w)
        self._send = Connection(to_child_w, readable=False)
        self._recv = Connection(from_child_r, writable=False)
        self._health = Connection(health_r, writable=False)
        self._reply("start", _STARTUP_TIMEOUT_S, expect="ready")
        self._watcher = threading.Thread(
            target=self._watch, args=(self._health,), name="malc-log-watch", daemon=True
        )
        self._watcher.start()

    def _watch(self, health: Connection) -> None:
        """The writer's health, as it happens: a reported failure, or its death (pipe EOF)."""
        try:
            while True:
                kind, text = health.recv()
                if kind == "fault":
                    self._writer_fault(text)
        except (EOFError, OSError):
            if not self._closing:
                active = self._active
                self._writer_fault(self._death_reason(
                    "the run, between trials" if active is None else f"trial {active[0]}"))

    def _writer_fault(self, text: str) -> None:
        if self.fault is None:
            self.fault = text
            if self._on_fault is not None:
                self._on_fault(f"log writer: {text}")

    @property
    def writer_pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def writer_cpu_seconds(self) -> float:
        """User + system CPU time the writer process has used so far, s (Linux /proc)."""
        if self._proc is None or self._proc.poll() is not None:
            return float("nan")
        fields = Path(f"/proc/{self._proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def _request(self, what: str, message: tuple, timeout: float) -> Any:
        if self._closed or self._send is None:
            raise LogWriterError(f"log writer: {what} after close()")
        try:
            self._send.send(message)
        except (BrokenPipeError, OSError) as exc:
            raise LogWriterError(self._death_reason(what)) from exc
        return self._reply(what, timeout)

    def _reply(self, what: str, timeout: float, expect: str = "ok") -> Any:
        assert self._recv is not None and self._proc is not None
        deadline = time.monotonic() + timeout
        while True:
            try:
                if self._recv.poll(0.1):
                    kind, value = self._recv.recv()
                    break
            except (EOFError, OSError) as exc:
                raise LogWriterError(self._death_reason(what)) from exc
            if self._proc.poll() is not None:
                raise LogWriterError(self._death_reason(what))
            if time.monotonic() > deadline:
                raise LogWriterError(f"log writer: no answer to {what} within {timeout:.0f} s")
        if kind == "error":
            raise LogWriterError(f"log writer: {what} failed: {value}")
        if kind != expect:
            raise LogWriterError(f"log writer: unexpected reply {kind!r} to {what}")
        return value

    def _death_reason(self, what: str) -> str:
        code = None
        if self._proc is not None:
            try:  # a broken pipe may be seen just before the process can be reaped
                code = self._proc.wait(timeout=1.0)
            except subprocess.TimeoutExpired:
                pass
        how = "is gone" if code is None else f"died (exit status {code})"
        return f"log writer process {how} during {what}; {self._log_lost()}"

    def _log_lost(self) -> str:
        """What a writer that died cost the trial files: the open trial's, unless none was
        open, or the one being finished was already in place (fsynced, then renamed)."""
        if self._active is not None:
            return "the trial's log is incomplete"
        if self._ending is not None:
            final = self.run_dir / ch.trial_filename(self._ending)
            if final.is_file():
                return f"{final.name} was finished before it"
            return "the trial's log is incomplete"
        return "no trial file was open"

    # -- the raw CAN frame log ----------------------------------------------------------------

    def record_frames(self, frame_log: FrameLog, first_trial: int, suffix: str) -> None:
        """Write ``frame_log``'s frames beside the trial files, one file per trial.

        ``trial-NNNN.can<suffix>`` holds every frame from the reset before trial N (for the
        run's first trial: from the moment the motors are enabled) up to the next trial's reset
        (for the last: through the final stop and disable). Files are created as the run's
        other files are: never through a symlink, never over an existing file (a resumed trial
        gets ``trial-NNNN-2.can.log``).
        """
        self._frames = (frame_log, suffix)
        self.frames_for_trial(first_trial)

    def frames_for_trial(self, trial: int) -> None:
        """From now on, frames go to trial ``trial``'s frame log (no-op without one)."""
        if self._frames is None or trial == self._frames_trial:
            return
        frame_log, suffix = self._frames
        path = free_name(self.run_dir, ch.trial_filename(trial, ""), f".can{suffix}")
        try:
            fd = create_exclusive(path)
        except OSError as exc:
            raise LogFileError(f"{path}: cannot create the frame log ({exc.strerror})") from exc
        frame_log.rotate(os.fdopen(fd, "w", encoding="ascii", newline="\n"), path.name)
        self._frames_trial = trial

    # -- trials -----------------------------------------------------------------------------

    def begin_trial(
        self, trial: int, plan: Plan, desired: DesiredPath, metadata: dict[str, str]
    ) -> Record:
        """Allocate trial ``trial``'s Record in shared memory and start streaming its file.

        ``metadata`` (the trial's learning parameters) becomes the file's ``malc.trial``
        metadata record; non-string values are stored as JSON text.
        """
        if self._active is not None:
            raise LogWriterError(f"begin_trial({trial}) while trial {self._active[0]} is open")
        if plan.ticks != desired.ticks or plan.joints != len(self.joint_names):
            raise ValueError(
                f"plan ({plan.ticks} ticks, {plan.joints} joints) does not fit the desired path "
                f"({desired.ticks} ticks) and the arm's {len(self.joint_names)} joints"
            )
        if self.fault is not None:
            if self._proc is not None and self._proc.poll() is not None:
                # Dead: said as a request to it would say it, whether or not the watcher saw
                # the death first.
                raise LogWriterError(self._death_reason(f"begin_trial({trial})"))
            raise LogWriterError(f"log writer: {self.fault}")
        final = self.run_dir / ch.trial_filename(trial)
        if os.path.lexists(final):
            raise LogFileError(f"{final}: exists already; a finished trial is never overwritten")
        arena = SharedArena(SharedArena.size_for(plan, desired, self._stop_ticks))
        record = Record.allocate(plan, desired, allocator=arena)
        layout = {name: arena.offsets[id(getattr(record, name))] for name in _RECORD_ARRAYS}
        stop = StopRecord.allocate(self._stop_ticks, plan.joints, allocator=arena.carve)
        stop_layout = {name: arena.offsets[id(getattr(stop, name))] for name in _STOP_ARRAYS}
        spec = TrialFileSpec(
            trial=trial,
            part_path=str(self.run_dir / ch.trial_filename(trial, ch.PART_SUFFIX)),
            final_path=str(final),
            shm_name=arena.name,
            shm_size=arena.size,
            layout=layout,
            stop_layout=stop_layout,
            ticks=plan.ticks,
            joint_names=self.joint_names,
            tau_limit=self.tau_limit,
            robot=self.robot,
            plan={k: np.ascontiguousarray(getattr(plan, k))
                  for k in ("t", "q_ref", "qd_ref", "tau_ff", "kp", "kd")},
            desired={k: np.ascontiguousarray(getattr(desired, k))
                     for k in ("t", "q", "qd", "qdd")},
            metadata={
                str(k): v if isinstance(v, str) else orjson.dumps(
                    v, option=orjson.OPT_SERIALIZE_NUMPY).decode()
                for k, v in metadata.items()
            },
            layout_metadata={
                "run_id": self.run_id,
                "trial": str(trial),
                "plan_trial": str(plan.trial),
                "ticks": str(plan.ticks),
                "stop_ticks": str(self._stop_ticks),
                "joint_names": orjson.dumps(self.joint_names).decode(),
                "malc_version": __version__,
            },
        )
        try:
            self._request(f"begin_trial({trial})", ("begin", spec), _REPLY_TIMEOUT_S)
        finally:
            # The writer has mapped the segment (or failed): the name is no longer needed, and
            # unlinking now means a killed run leaves nothing behind in /dev/shm.
            arena.unlink()
        self._active = (trial, record, arena)
        self.stop_record = stop
        return record

    def end_trial(
        self, record: Record, summary: TrialSummary, *, brake: Brake | None = None,
        release: Brake | None = None,
    ) -> Path:
        """Finish the open trial: remaining rows (the trial's, then its stop's), the
        ``/malc/trial`` summary, the summary index, rename from ``.part``. Blocks until the file
        is in place; returns its path.

        ``brake`` (how the stop after an aborted or interrupted trial went) becomes the file's
        ``malc.brake`` metadata record and ``release`` (the run's last stop, which followed it)
        its ``malc.release``, so the file says how the stops it records ended. They are
        serialised here, where they leave for the writer process."""
        if self._active is None or self._active[1] is not record:
            raise LogWriterError("end_trial() for a record that is not the open trial")
        trial = self._active[0]
        if summary.interrupted is ABSENT:
            summary = dataclasses.replace(summary, interrupted=bool(record.interrupted))
        message = summary.to_dict()
        stops = {ch.METADATA_BRAKE: brake, ch.METADATA_RELEASE: release}
        accounts = {name: stop.to_dict() for name, stop in stops.items() if stop is not None}
        self._active = None
        self.stop_record = None
        self._ending = trial
        try:
            path = self._request(
                f"end_trial({trial})", ("end", message, record.ticks_done, accounts),
                _REPLY_TIMEOUT_S,
            )
        finally:
            self._ending = None
        return Path(path)

    def close(self) -> None:
        """Stop the writer process. An open trial is left as its ``.part`` file with every row
        the loop completed. Idempotent; safe on error paths."""
        if self._closed:
            return
        self._closing = True
        try:
            if self._proc is not None and self._proc.poll() is None and self._send is not None:
                # Each on its own: a trial that cannot be abandoned (its streaming failed)
                # must not keep the writer from being told to stop.
                if self._active is not None:
                    try:
                        self._request("close", ("abandon",), 30.0)
                    except LogWriterError:
                        pass
                try:
                    self._request("close", ("stop",), 10.0)
                except LogWriterError:
                    pass
            if self._proc is not None:
                try:
                    self._proc.wait(timeout=10.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
        finally:
            self._closed = True
            self._active = None
            self.stop_record = None
            if self._frames is not None:
                self._frames[0].close()  # what is queued is written, the last file closed
            for conn in (self._send, self._recv):
                if conn is not None:
                    conn.close()
            if self._watcher is not None:
                self._watcher.join(timeout=5.0)
            if self._health is not None:
                self._health.close()
            if self._lock is not None:
                self._lock.release()

    def __enter__(self) -> RunLogger:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
