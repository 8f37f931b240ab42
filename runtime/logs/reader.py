"""Reading trial logs back: files into ``Record`` objects, runs into lists of trials, resume points.

``read_trial`` rebuilds the trial's ``Plan`` (from ``/malc/command``), ``DesiredPath`` (from
``/malc/desired``), the measured arrays (``/joint_states``) and timing (``/malc/timing``) exactly,
malc's channels decoded as their record types (``runtime.logs.records``) and read by their fields:
JSON floats are written in shortest round-trip form and read back to the same bits. Non-finite
floats are written as JSON ``null`` and read back as NaN.

A trial that ended early is followed in its file by its stop (``runtime.trial.StopRecord``),
tick by tick on the same channels after a ``/malc/phase`` message that is not ``trial``: those
ticks are read into ``TrialLog.stop`` (a ``StopLog``), never into the trial's record, so what is
learned from and verified is the trial alone.

A finished ``.mcap`` must be whole: a truncated or corrupt file, or one that is not a malc trial
log, is a ``LogFileError`` with a one-line reason. A ``.part`` file (a trial still being written,
or left by a killed run) is read sequentially up to its last complete chunk, and the result says
``recovered=True``.

What a file may cost to read is bounded, so a hostile or corrupt file is a one-line error, not
gigabytes and minutes: a chunk decompresses to at most ``MAX_CHUNK_BYTES`` (malc writes 256 KiB
chunks) and is decompressed only that far; a chunk holds only the records MCAP allows in one;
no channel carries more messages than the ``malc.layout`` metadata's ticks (plus
``SPARE_MESSAGES``), which must come before the first message; the layout itself is bounded by
what a malc configuration can make (``MAX_TICKS``, ``MAX_JOINTS``). Messages are decoded one at a
time straight into the record's arrays, which grow with the ticks the file holds, not with what
its layout claims: memory follows the ticks read. The record of a trial that ended early spans
its layout's ticks all the same, the ticks it never played NaN; a file that holds too few of
them to be worth that padding (``MAX_PADDING_BYTES``) is refused instead.

Trial files are read only as regular files, never through a symlink (``runtime.logs.folder``):
one given by name is refused, one in a run folder is left out and named in ``unreadable``.

Recovery (``resume_point``) never gives up a readable trial and never destroys bytes: a ``.part``
is rewritten as a finished ``trial-NNNN.interrupted.mcap`` (then ``-2``, ``-3``, ... for a trial
killed more than once), checked by reading it back before the ``.part`` is removed; a ``.part``
that cannot be read is set aside under a new name (``.part.unreadable``), kept and reported, and
the rest of the run reads on.
"""

from __future__ import annotations

import io
import math
import os
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from runtime import __version__
from runtime.config import PLAIN_TASK, RunConfig, config_from_dict
from runtime.errors import BadInput, LogFileError
from runtime.logs import channels as ch
from runtime.logs.folder import (
    LOCK_NAME,
    free_name,
    link_into_place,
    open_regular,
    read_regular,
    unique_temporary,
)
from runtime.logs.records import DesiredState, JointCommand, LoopTiming, Phase
from runtime.logs.writer import RUN_JSON, RUN_JSON_LIMIT
from runtime.trial import PHASES, TRIAL, DesiredPath, Plan, Record, TrialSummary

_TRIAL_FILE = re.compile(
    r"^trial-(\d{4,})(\.mcap|\.mcap\.part|\.interrupted(?:-\d+)?\.mcap)$"
)
MAX_CHUNK_BYTES = ch.MAX_CHUNK_BYTES
"""Largest decompressed chunk read (malc writes 256 KiB chunks, the mcap library 1 MiB, and a
``/robot_description`` of at most ``channels.MAX_ROBOT_DESCRIPTION_BYTES``)."""
MAX_RECORD_BYTES = 64 * 1024 * 1024
"""Largest record outside a chunk (a compressed chunk, a metadata record)."""
MAX_TICKS = 600 * 20_000 + 1
"""The longest trial a configuration allows (600 s at 20 kHz), ticks."""
MAX_JOINTS = 64
MAX_STOP_TICKS = 2 * (2 * 20_000 + 2 * 20_000 * 60 + 8 * 1_000)
"""The longest stops a configuration allows (two of a brake and two 60 s holds at 20 kHz),
ticks."""
SPARE_MESSAGES = 16
"""Messages a channel may carry beyond the layout's ticks (the trial summary and the like)."""
FIRST_ROWS = 4096
"""Ticks the record's arrays hold before the first message; they double as the file needs."""
MAX_PADDING_BYTES = 512 * 1024 * 1024
"""Largest padding a read adds for the ticks a trial that ended early never played: a trial of 7
joints at 1 kHz killed at its first tick pads a million ticks within it, a file claiming the
12 million of ``MAX_TICKS`` and holding 10 would take 2 GiB for 2 joints and is refused."""
_CHUNK_RECORDS = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)


def task_name(summary: TrialSummary | None, metadata: dict[str, str]) -> str:
    """The task a logged trial played, from its summary or its metadata (``TrialLog.task``)."""
    task = None if summary is None else summary.task
    if isinstance(task, str):
        return task
    return metadata.get("task", PLAIN_TASK)


def is_recovered_name(name: str) -> bool:
    """True for a trial file that was never finished (``.part``, ``.interrupted[-K].mcap``)."""
    match = _TRIAL_FILE.match(name)
    return match is not None and match.group(2) != ch.FINISHED_SUFFIX


@dataclass
class TrialLog:
    """One trial read back from its file.

    ``summary`` is the ``/malc/trial`` message as its type (None when the trial never
    finished);
    ``metadata`` the trial's learning parameters; ``record`` the rebuilt Record, whose
    ``ticks_done`` counts the ticks logged; ``recovered`` is True for a file that was never
    finished (``.part`` or ``.interrupted.mcap``), read up to its last complete chunk;
    ``brake`` how the arm was stopped after the trial's last tick (aborted or interrupted
    trials), as ``runtime.control.stop.Brake.to_dict`` wrote it.
    """

    path: Path
    trial: int
    summary: TrialSummary | None
    metadata: dict[str, str]
    record: Record
    recovered: bool
    layout: dict[str, str] = field(default_factory=dict)
    brake: dict | None = None  # the stop after the trial (``malc.brake``), if there was one
    stop: StopLog | None = None  # the stop's ticks after the trial's, if the file has them
    release: dict | None = None  # the run's last stop, when it is in this file (``malc.release``)

    @property
    def task(self) -> str:
        """The task the trial played: its summary's ``task``, its ``malc.trial`` metadata's (a
        file never finished), else the plain task of a run that named none."""
        return task_name(self.summary, self.metadata)


@dataclass
class StopLog:
    """The ticks of the stops after a trial, as its file records them (``malc.Phase``): the
    trial's stop and the run's last, through to the release. Arrays per tick (``ticks`` rows,
    joints in the layout's order; SI units): measured ``q``, ``qd``, ``tau``, the command sent
    (``q_ref``, ``qd_ref``, ``kp``, ``kd``, ``tau_ff``), the stop's desired path (``desired_q``,
    ``desired_qd``), the loop's ``actual_ns``; ``first_tick`` is the number of its first tick
    (the trial's ticks come before); ``phases`` the ``/malc/phase`` messages, ``(tick, phase,
    stop)``, the trial's first."""

    first_tick: int
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray
    desired_q: np.ndarray
    desired_qd: np.ndarray
    actual_ns: np.ndarray
    phases: list[tuple[int, str, str | None]]

    @property
    def ticks(self) -> int:
        return int(min(a.shape[0] for a in (self.q, self.q_ref, self.desired_q,
                                            self.actual_ns)))


@dataclass
class RunLog:
    """A run folder read back: ``run.json``, its configuration, and its trials in order.

    ``interrupted`` holds trials kept as ``trial-NNNN.interrupted.mcap`` after a resume (the
    trial was re-run under the same number and is in ``trials``). ``unreadable`` lists the
    unfinished files left out, with why (one line each).
    """

    run_dir: Path
    run_json: dict
    config: RunConfig
    trials: list[TrialLog]
    interrupted: list[TrialLog] = field(default_factory=list)
    unreadable: list[tuple[Path, str]] = field(default_factory=list)

    @property
    def recovered(self) -> list[TrialLog]:
        return [t for t in self.trials if t.recovered]


# -- one file ---------------------------------------------------------------------------------


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


class _Bound(Exception):
    """A file asks more than ``read_trial`` allows (module docstring); the message says what."""


def _inflate(chunk: Chunk) -> bytes:
    """The chunk's records, decompressed no further than its declared size allows."""
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise _Bound(f"a chunk of {size} bytes decompressed, over the {MAX_CHUNK_BYTES} allowed")
    try:
        data = _decompress(chunk, size)
    except (ValueError, _Bound):
        raise
    except Exception as exc:  # noqa: BLE001 - zstandard and lz4 raise their own types
        raise ValueError(f"a chunk does not decompress ({_one_line(exc)})") from exc
    if len(data) != size:
        raise _Bound(f"a chunk decompresses to more or less than its declared {size} bytes")
    if chunk.uncompressed_crc:
        import zlib

        if zlib.crc32(data) != chunk.uncompressed_crc:
            raise ValueError("chunk CRC mismatch")
    return data


def _decompress(chunk: Chunk, size: int) -> bytes:
    """At most ``size + 1`` bytes of the chunk's data, so a short claim shows as a mismatch."""
    if chunk.compression == "zstd":
        import zstandard

        reader = zstandard.ZstdDecompressor().stream_reader(
            io.BytesIO(chunk.data), read_across_frames=True
        )
        parts, got = [], 0
        while got <= size:
            part = reader.read(size + 1 - got)
            if not part:
                break
            parts.append(part)
            got += len(part)
        return b"".join(parts)
    if chunk.compression == "lz4":
        import lz4.frame

        return lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=size + 1)
    if chunk.compression == "":
        return chunk.data
    raise ValueError(f"unknown chunk compression {chunk.compression!r}")


def _chunk_records(chunk: Chunk) -> Iterator[Schema | Channel | Message]:
    data = _inflate(chunk)
    stream = ReadDataStream(io.BytesIO(data))
    end = len(data)
    while stream.count < end:
        opcode = stream.read1()
        length = stream.read8()
        start = stream.count
        if opcode not in _CHUNK_RECORDS or length > end - start:
            raise ValueError(f"invalid record (opcode 0x{opcode:02x}, {length} bytes) in a chunk")
        if opcode == Opcode.SCHEMA:
            yield Schema.read(stream)
        elif opcode == Opcode.CHANNEL:
            yield Channel.read(stream)
        else:
            yield Message.read(stream, length)
        padding = length - (stream.count - start)
        if padding < 0:
            raise ValueError("a record in a chunk overruns its length")
        stream.read(padding)


def _records(stream: Any) -> Iterator[Any]:
    """Every record of an MCAP stream in order, chunks opened within the bounds."""
    reader = StreamReader(stream, emit_chunks=True, validate_crcs=True,
                          record_size_limit=MAX_RECORD_BYTES)
    for record in reader.records:
        if isinstance(record, Chunk):
            yield from _chunk_records(record)
        else:
            yield record


@dataclass
class _Layout:
    ticks: int
    trial: int
    plan_trial: int
    joint_names: list[str]
    stop_ticks: int = 0  # the most ticks its stops may add (files before malc 0.2: none)


def _layout(metadata: dict[str, str], path: Path) -> _Layout:
    try:
        ticks = int(metadata["ticks"])
        trial = int(metadata["trial"])
        plan_trial = int(metadata.get("plan_trial", trial))
        stop_ticks = int(metadata.get("stop_ticks", 0))
        joint_names = orjson.loads(metadata["joint_names"])
        if not (isinstance(joint_names, list) and all(isinstance(j, str) for j in joint_names)):
            raise ValueError("joint_names must be a list of names")
    except (KeyError, ValueError, orjson.JSONDecodeError) as exc:
        raise LogFileError(f"{path}: bad {ch.METADATA_LAYOUT} metadata ({_one_line(exc)})") from exc
    if not (0 < ticks <= MAX_TICKS and 0 < len(joint_names) <= MAX_JOINTS):
        raise LogFileError(
            f"{path}: {ch.METADATA_LAYOUT} says {ticks} ticks of {len(joint_names)} joints, "
            f"beyond what malc writes ({MAX_TICKS} ticks, {MAX_JOINTS} joints)"
        )
    if not 0 <= stop_ticks <= MAX_STOP_TICKS:
        raise LogFileError(
            f"{path}: {ch.METADATA_LAYOUT} says its stops take {stop_ticks} ticks, beyond what "
            f"malc writes ({MAX_STOP_TICKS})")
    return _Layout(ticks, trial, plan_trial, joint_names, stop_ticks)


#: ``/joint_states``: the record's array and the message's field for each measured quantity.
_MEASURED = (("q", "position"), ("qd", "velocity"), ("tau", "effort"))


_JOINT_ARRAYS = ("q", "qd", "tau", "q_ref", "qd_ref", "tau_ff", "des_q", "des_qd", "des_qdd")


def _resized(array: np.ndarray, rows: int, fill: float) -> np.ndarray:
    """``array``'s rows followed by ``fill`` up to ``rows`` rows."""
    grown = np.full((rows, *array.shape[1:]), fill, dtype=array.dtype)
    grown[: array.shape[0]] = array
    return grown


class _TrialRows:
    """The arrays of one trial, filled message by message as the file is read, grown as the
    ticks come (module docstring)."""

    def __init__(self, layout: _Layout) -> None:
        ticks, n = layout.ticks, len(layout.joint_names)
        self.ticks, self.n = ticks, n
        self.joint_index = {name: k for k, name in enumerate(layout.joint_names)}
        self.arrays = {name: np.empty((0, n)) for name in _JOINT_ARRAYS}
        self.plan_t = np.empty(0)
        self.desired_t = np.empty(0)
        self.timing = {name: np.empty(0, dtype=np.int64)
                       for name in ("scheduled_ns", "actual_ns", "lateness_ns")}
        self.overrun = np.empty(0, dtype=bool)
        self.capacity = 0
        self._grow(min(ticks, FIRST_ROWS))
        self.gains: dict[str, list[Any]] | None = None
        self.counts = dict.fromkeys(ch.PER_TICK, 0)

    def _grow(self, rows: int) -> None:
        self.arrays = {name: _resized(a, rows, np.nan) for name, a in self.arrays.items()}
        self.plan_t = _resized(self.plan_t, rows, np.nan)
        self.desired_t = _resized(self.desired_t, rows, np.nan)
        self.timing = {name: _resized(a, rows, 0) for name, a in self.timing.items()}
        self.overrun = _resized(self.overrun, rows, False)
        self.capacity = rows

    def padding_bytes(self) -> int:
        """What the rows the file did not reach would cost to pad to the layout's ticks."""
        row = (len(_JOINT_ARRAYS) * self.n + 2 + len(self.timing)) * 8 + 1
        return (self.ticks - self.capacity) * row

    def put(self, topic: str, data: bytes) -> None:
        i = self.counts[topic]
        if i >= self.ticks:
            raise _Bound(f"more {topic} messages than the layout's {self.ticks} ticks")
        if i >= self.capacity:
            self._grow(min(self.ticks, 2 * self.capacity))
        self._decoders[topic](self, i, orjson.loads(data))
        self.counts[topic] = i + 1

    @staticmethod
    def _tick(topic: str, i: int, tick: int) -> None:
        if tick != i:
            raise ValueError(f"{topic} message {i} is for tick {tick}")

    def _row(self, name: str, i: int, values: Any) -> None:
        row = np.array(values, dtype=np.float64)  # JSON null (a non-finite value) -> NaN
        if row.shape != (self.n,):
            raise ValueError(f"{name}: expected {self.n} values per tick")
        self.arrays[name][i] = row

    def _joint_states(self, i: int, msg: dict) -> None:
        """Foxglove's layout (``joints``: one entry per joint, found by name; a value left out
        is NaN), or the parallel arrays (``name``, ``position``, ...) of files written before
        malc 0.1 followed Foxglove's schema."""
        entries = msg.get("joints")
        if entries is None:
            for name, key in _MEASURED:
                self._row(name, i, msg[key])
            return
        if len(entries) != self.n:
            raise ValueError(f"/joint_states: {len(entries)} joints, the layout names {self.n}")
        for name, _ in _MEASURED:
            self.arrays[name][i] = np.nan
        for entry in entries:
            k = self.joint_index[entry["name"]]
            for name, key in _MEASURED:
                value = entry.get(key)
                self.arrays[name][i, k] = np.nan if value is None else float(value)

    def _command(self, i: int, msg: dict) -> None:
        command = JointCommand.decode(msg)
        self._tick(ch.COMMAND, i, command.tick)
        self.plan_t[i] = command.t
        self._row("q_ref", i, command.q_ref)
        self._row("qd_ref", i, command.qd_ref)
        self._row("tau_ff", i, command.tau_ff)
        if self.gains is None:
            self.gains = {"kp": command.kp, "kd": command.kd}

    def _desired(self, i: int, msg: dict) -> None:
        desired = DesiredState.decode(msg)
        self._tick(ch.DESIRED, i, desired.tick)
        self.desired_t[i] = desired.t
        self._row("des_q", i, desired.q)
        self._row("des_qd", i, desired.qd)
        self._row("des_qdd", i, [None] * self.n if desired.qdd is None else desired.qdd)

    def _timing(self, i: int, msg: dict) -> None:
        timing = LoopTiming.decode(msg)
        self._tick(ch.TIMING, i, timing.tick)
        self.timing["scheduled_ns"][i] = timing.scheduled_ns
        self.timing["actual_ns"][i] = timing.actual_ns
        self.timing["lateness_ns"][i] = timing.lateness_ns
        self.overrun[i] = bool(timing.overrun)

    _decoders: dict[str, Callable[[_TrialRows, int, dict], None]] = {
        ch.JOINT_STATES: _joint_states, ch.COMMAND: _command, ch.DESIRED: _desired,
        ch.TIMING: _timing,
    }

    def record(self, done: int, plan_trial: int) -> Record:
        """The trial's Record, spanning the layout's ticks (padded: ``padding_bytes``)."""
        if self.capacity < self.ticks:
            self._grow(self.ticks)
        a, n = self.arrays, self.n
        gains = self.gains or {"kp": [np.nan] * n, "kd": [np.nan] * n}
        plan = Plan(
            trial=plan_trial,
            t=self.plan_t,
            q_ref=a["q_ref"],
            qd_ref=a["qd_ref"],
            tau_ff=a["tau_ff"],
            kp=np.array(gains["kp"], dtype=np.float64),
            kd=np.array(gains["kd"], dtype=np.float64),
        )
        desired = DesiredPath(t=self.desired_t, q=a["des_q"], qd=a["des_qd"], qdd=a["des_qdd"])
        # Rows past ``done`` (a channel ahead of the others in a cut file) are not the record's.
        for array in (a["q"], a["qd"], a["tau"], plan.q_ref, plan.qd_ref, plan.tau_ff,
                      desired.q, desired.qd, desired.qdd):
            array[done:] = np.nan
        plan.t[done:] = np.nan
        desired.t[done:] = np.nan
        record = Record(
            plan=plan, desired=desired, q=a["q"], qd=a["qd"], tau=a["tau"],
            scheduled_ns=self.timing["scheduled_ns"], actual_ns=self.timing["actual_ns"],
            lateness_ns=self.timing["lateness_ns"], overrun=self.overrun,
            progress=np.array([done], dtype=np.int64),
        )
        for values in (*self.timing.values(), self.overrun):
            values[done:] = 0
        return record


class _StopRows:
    """The stop's ticks after the trial's (``StopLog``), collected message by message."""

    def __init__(self, layout: _Layout) -> None:
        self.n = len(layout.joint_names)
        self.joint_index = {name: k for k, name in enumerate(layout.joint_names)}
        self.rows: dict[str, list[Any]] = {name: [] for name in (
            "q", "qd", "tau", "q_ref", "qd_ref", "kp", "kd", "tau_ff", "desired_q",
            "desired_qd", "actual_ns")}
        self.first_tick: int | None = None

    def put(self, topic: str, data: bytes) -> None:
        msg = orjson.loads(data)
        rows = self.rows
        if topic == ch.JOINT_STATES:
            entries = msg.get("joints") or []
            values = {key: [math.nan] * self.n for key in ("q", "qd", "tau")}
            for entry in entries:
                k = self.joint_index[entry["name"]]
                for name, key in _MEASURED:
                    value = entry.get(key)
                    values[name][k] = math.nan if value is None else float(value)
            for name in ("q", "qd", "tau"):
                rows[name].append(values[name])
        elif topic == ch.COMMAND:
            command = JointCommand.decode(msg)
            self._tick(command.tick, "q_ref")
            for name in ("q_ref", "qd_ref", "kp", "kd", "tau_ff"):
                rows[name].append(self._row(getattr(command, name), name))
        elif topic == ch.DESIRED:
            desired = DesiredState.decode(msg)
            self._tick(desired.tick, "desired_q")
            rows["desired_q"].append(self._row(desired.q, "desired q"))
            rows["desired_qd"].append(self._row(desired.qd, "desired qd"))
        elif topic == ch.TIMING:
            timing = LoopTiming.decode(msg)
            self._tick(timing.tick, "actual_ns")
            rows["actual_ns"].append(int(timing.actual_ns))

    def _tick(self, tick: int, rows: str) -> None:
        if self.first_tick is None:
            self.first_tick = int(tick)
        expected = self.first_tick + len(self.rows[rows])
        if tick != expected:
            raise ValueError(f"a stop's message for tick {tick} where tick {expected} was due")

    def _row(self, values: Any, name: str) -> list[float]:
        row = [math.nan if v is None else float(v) for v in values]
        if len(row) != self.n:
            raise ValueError(f"a stop's {name}: expected {self.n} values per tick")
        return row

    def log(self, first_tick: int, phases: list[tuple[int, str, str | None]]) -> StopLog:
        n = self.n

        def joint(name: str) -> np.ndarray:
            return np.array(self.rows[name], dtype=np.float64).reshape(-1, n)

        return StopLog(
            first_tick=first_tick if self.first_tick is None else self.first_tick,
            q=joint("q"), qd=joint("qd"), tau=joint("tau"), q_ref=joint("q_ref"),
            qd_ref=joint("qd_ref"), kp=joint("kp"), kd=joint("kd"), tau_ff=joint("tau_ff"),
            desired_q=joint("desired_q"), desired_qd=joint("desired_qd"),
            actual_ns=np.array(self.rows["actual_ns"], dtype=np.int64), phases=phases)


class _TrialScan:
    """One pass over a trial file (module docstring): records in order, messages decoded."""

    def __init__(self, path: Path, lenient: bool) -> None:
        self.path = path
        self.lenient = lenient
        self.schemas: dict[int, Schema] = {}
        self.topics: dict[int, str] = {}  # channel id -> topic
        self.metadata: dict[str, dict[str, str]] = {}
        self.layout: _Layout | None = None
        self.rows: _TrialRows | None = None
        self.summary: TrialSummary | None = None
        self.channel_counts: dict[int, int] = {}
        self.finished = False
        self.stopped_by: str | None = None  # why a lenient read stopped early
        self.stop: _StopRows | None = None  # from the first /malc/phase of a stop on
        self.phases: list[tuple[int, str, str | None]] = []

    def run(self) -> _TrialScan:
        path = self.path
        with open_regular(path) as stream:
            if stream.read(8) != b"\x89MCAP0\r\n":
                raise LogFileError(f"{path}: not an MCAP file")
            stream.seek(0)
            try:
                for record in _records(stream):
                    self._take(record)
            except LogFileError:
                raise
            except _Bound as exc:
                if not self.lenient:
                    raise LogFileError(f"{path}: {exc}") from None
                self.stopped_by = str(exc)
            except MemoryError:
                raise LogFileError(f"{path}: too large to read in the memory available") from None
            except Exception as exc:  # noqa: BLE001 - mcap, struct, zstd, JSON share no base
                if not self.lenient:
                    raise LogFileError(
                        f"{path}: corrupt or truncated MCAP ({_one_line(exc)})") from exc
                self.stopped_by = _one_line(exc)
        if not self.lenient and not self.finished:
            raise LogFileError(f"{path}: truncated MCAP (no footer)")
        return self

    def _take(self, record: Any) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            want = ch.SCHEMA_NAMES.get(record.topic)
            if want is not None:
                schema = self.schemas.get(record.schema_id)
                got = None if schema is None else schema.name
                if got != want:
                    raise LogFileError(
                        f"{self.path}: {record.topic} has schema {got!r}, expected {want!r}")
            if record.id not in self.topics and len(self.topics) >= 4 * len(ch.SCHEMA_NAMES):
                raise _Bound("more channels than a malc trial file has")
            self.topics[record.id] = record.topic
        elif isinstance(record, Message):
            self._message(record)
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
            if record.name == ch.METADATA_LAYOUT and self.layout is None:
                self.layout = _layout(self.metadata[record.name], self.path)
                try:
                    self.rows = _TrialRows(self.layout)
                except MemoryError:
                    raise LogFileError(
                        f"{self.path}: too large to read in the memory available "
                        f"({self.layout.ticks} ticks)") from None
        elif isinstance(record, Footer):
            self.finished = True

    def _message(self, message: Message) -> None:
        rows = self.rows
        if rows is None:
            raise LogFileError(
                f"{self.path}: a message before the {ch.METADATA_LAYOUT} metadata: "
                "not a malc trial log")
        count = self.channel_counts.get(message.channel_id, 0) + 1
        self.channel_counts[message.channel_id] = count
        stop_ticks = self.layout.stop_ticks if self.layout is not None else 0
        if count > rows.ticks + stop_ticks + SPARE_MESSAGES:
            raise _Bound(f"more messages on one channel than the layout's {rows.ticks} ticks"
                         + (f" and {stop_ticks} of its stops" if stop_ticks else ""))
        topic = self.topics.get(message.channel_id)
        if topic == ch.PHASE:
            self._phase(message.data)
        elif self.stop is not None and topic in rows.counts:
            self.stop.put(topic, message.data)
        elif topic in rows.counts:
            rows.put(topic, message.data)
        elif topic == ch.TRIAL:
            try:
                self.summary = TrialSummary.from_dict(orjson.loads(message.data))
            except ValueError as exc:
                raise LogFileError(f"{self.path}: bad /malc/trial message ({exc})") from None


    def _phase(self, data: bytes) -> None:
        phase = Phase.decode(orjson.loads(data))
        if phase.phase not in PHASES:
            raise ValueError(f"/malc/phase: unknown phase {phase.phase!r}")
        self.phases.append((int(phase.tick), phase.phase, phase.stop))
        if phase.phase != PHASES[TRIAL] and self.stop is None:
            assert self.layout is not None
            self.stop = _StopRows(self.layout)


def read_trial(path: Path | str) -> TrialLog:
    """Read one trial file (``.mcap``, ``.mcap.part`` or ``.interrupted[-K].mcap``) back.

    Raises ``LogFileError`` (one line) for a file that is missing, not MCAP, corrupt,
    truncated (unless it was never finished), not a malc trial log, or beyond the read bounds
    of the module docstring.
    """
    path = Path(path)
    if not os.path.lexists(path):
        raise LogFileError(f"{path}: no such file")
    return _read_trial(path, lenient=is_recovered_name(path.name))


def _read_trial(path: Path, lenient: bool) -> TrialLog:
    scan = _TrialScan(path, lenient).run()
    if scan.layout is None or scan.rows is None:
        raise LogFileError(f"{path}: no {ch.METADATA_LAYOUT} metadata: not a malc trial log")
    for topic in ch.PER_TICK + (ch.TRIAL,):
        if topic not in scan.topics.values():
            raise LogFileError(f"{path}: no {topic} channel: not a malc trial log")
    rows, layout = scan.rows, scan.layout
    counts = rows.counts
    done = min(counts.values())
    if not lenient and len(set(counts.values())) != 1:
        detail = ", ".join(f"{c} {t}" for t, c in counts.items())
        raise LogFileError(f"{path}: per-tick channels disagree ({detail})")
    if rows.padding_bytes() > MAX_PADDING_BYTES:
        raise LogFileError(
            f"{path}: holds {done} of the {layout.ticks} ticks its {ch.METADATA_LAYOUT} metadata "
            f"says; the rest would take {rows.padding_bytes() >> 20} MiB to pad, over the "
            f"{MAX_PADDING_BYTES >> 20} MiB a read adds")
    record = rows.record(done, layout.plan_trial)
    summary = scan.summary
    if summary is not None:
        try:
            record.aborted = bool(summary.aborted)
            record.abort_reason = summary.abort_reason
            record.missed_replies = int(summary.missed_replies)
            record.interrupted = summary.interrupted is True
        except (TypeError, ValueError) as exc:
            raise LogFileError(f"{path}: bad /malc/trial message ({_one_line(exc)})") from exc
    else:
        record.interrupted = True
    return TrialLog(
        path=path,
        trial=layout.trial,
        summary=summary,
        metadata=scan.metadata.get(ch.METADATA_TRIAL, {}),
        record=record,
        recovered=lenient,
        layout=scan.metadata.get(ch.METADATA_LAYOUT, {}),
        brake=_brake_metadata(scan.metadata.get(ch.METADATA_BRAKE)),
        stop=None if scan.stop is None else scan.stop.log(done, scan.phases),
        release=_brake_metadata(scan.metadata.get(ch.METADATA_RELEASE)),
    )


def trial_messages(path: Path | str) -> Iterator[tuple[str, Message]]:
    """Every message of a trial file in file order, with its topic, within ``read_trial``'s
    bounds (call it first: it says what is wrong with a file). A file never finished is read
    to its last complete chunk."""
    path = Path(path)
    lenient = is_recovered_name(path.name)
    topics: dict[int, str] = {}
    with open(path, "rb") as stream:
        try:
            for record in _records(stream):
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message) and record.channel_id in topics:
                    yield topics[record.channel_id], record
        except Exception as exc:  # noqa: BLE001 - a cut file, as read_trial reads it
            if not lenient:
                raise LogFileError(f"{path}: corrupt or truncated MCAP ({_one_line(exc)})"
                                   ) from exc


def _brake_metadata(metadata: dict[str, str] | None) -> dict | None:
    if metadata is None:
        return None
    try:
        return {k: orjson.loads(v) for k, v in metadata.items()}
    except orjson.JSONDecodeError:
        return None


# -- run folders ------------------------------------------------------------------------------


def _trial_files(
    run_dir: Path,
) -> tuple[dict[int, Path], list[Path], list[tuple[Path, str]]]:
    """Trial index -> the file to read (finished preferred over .part); interrupted files; the
    names of trial files that are symlinks or not regular files, with why they are not read."""
    main: dict[int, Path] = {}
    interrupted: list[Path] = []
    refused: list[tuple[Path, str]] = []
    for entry in sorted(run_dir.iterdir()):
        match = _TRIAL_FILE.match(entry.name)
        if not match:
            continue
        if entry.is_symlink() or not entry.is_file():
            try:
                open_regular(entry).close()  # the one-line reason it is not read
                why = f"{entry}: not a regular file"
            except LogFileError as exc:
                why = str(exc)
            refused.append((entry, why))
            continue
        index, suffix = int(match.group(1)), match.group(2)
        if suffix not in (ch.FINISHED_SUFFIX, ch.PART_SUFFIX):
            interrupted.append(entry)
        elif suffix == ch.FINISHED_SUFFIX or index not in main:
            main[index] = entry
    return main, interrupted, refused


def read_run_json(run_dir: Path) -> tuple[dict, RunConfig]:
    """``run.json`` of a run folder and the configuration it holds."""
    path = run_dir / RUN_JSON
    if not os.path.lexists(path):
        raise LogFileError(f"{run_dir}: not a run folder (no {RUN_JSON})")
    try:
        document = orjson.loads(read_regular(path, RUN_JSON_LIMIT))
        config = config_from_dict(document["config"], source=document.get("source", str(path)))
    except (orjson.JSONDecodeError, KeyError, TypeError) as exc:
        raise LogFileError(f"{path}: not a malc run.json ({_one_line(exc)})") from exc
    except LogFileError:
        raise
    except BadInput as exc:
        raise LogFileError(f"{path}: configuration no longer valid: {exc}") from exc
    return document, config


def read_run(path: Path | str, *, allow_empty: bool = False) -> RunLog:
    """Read a run folder: ``run.json`` and every trial file, in trial order.

    A folder without ``run.json``, or (unless ``allow_empty``) without trial files, is a
    ``LogFileError``, and so is a finished trial that cannot be read. A file that was never
    finished (``.part``, ``.interrupted.mcap``) and cannot be read, and a symlink (or anything
    but a regular file) under a trial file's name, are left out and listed in ``unreadable``:
    the rest of the run still reads.
    """
    run_dir = Path(path)
    if not run_dir.is_dir():
        raise LogFileError(f"{run_dir}: no such run folder")
    document, config = read_run_json(run_dir)
    files, interrupted, refused = _trial_files(run_dir)
    if not files and not interrupted and not allow_empty:
        raise LogFileError(f"{run_dir}: no trial files (trial-NNNN.mcap) in the run folder")
    unreadable: list[tuple[Path, str]] = list(refused)

    def readable(file: Path) -> TrialLog | None:
        try:
            return read_trial(file)
        except LogFileError as exc:
            if not is_recovered_name(file.name):
                raise
            unreadable.append((file, str(exc)))
            return None

    trials = [t for t in (readable(files[i]) for i in sorted(files)) if t is not None]
    kept = [t for t in (readable(p) for p in interrupted) if t is not None]
    return RunLog(
        run_dir=run_dir,
        run_json=document,
        config=config,
        trials=trials,
        interrupted=kept,
        unreadable=unreadable,
    )


# -- resume -----------------------------------------------------------------------------------


def _finish_recovered(part: Path, target: Path) -> None:
    """Rewrite the complete chunks of a ``.part`` as a finished MCAP at ``target``.

    The result opens in Foxglove and the mcap tools. It is written under a unique temporary
    name, read back as a trial, and only then linked to ``target`` (which must not exist);
    the ``.part`` is removed last, so its bytes live until their copy is in place.
    """
    fd, tmp = unique_temporary(target.parent, target.name)
    try:
        with os.fdopen(fd, "wb") as stream:
            writer = Writer(stream, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"malc {__version__} (recovered)")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            with open_regular(part) as source:
                try:
                    for record in _records(source):
                        if isinstance(record, Schema):
                            schema_ids[record.id] = writer.register_schema(
                                record.name, record.encoding, record.data)
                        elif isinstance(record, Channel):
                            channel_ids[record.id] = writer.register_channel(
                                record.topic, record.message_encoding,
                                schema_ids.get(record.schema_id, 0), dict(record.metadata))
                        elif isinstance(record, Metadata):
                            writer.add_metadata(record.name, dict(record.metadata))
                        elif isinstance(record, Message) and record.channel_id in channel_ids:
                            writer.add_message(channel_ids[record.channel_id], record.log_time,
                                               record.data, record.publish_time, record.sequence)
                except Exception:  # noqa: BLE001 - a cut file, as read_trial reads it
                    pass  # keep what came before the cut
            writer.finish()
            stream.flush()
            os.fsync(stream.fileno())
        _read_trial(tmp, lenient=True)
        link_into_place(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    part.unlink()


def _refuse_planted(run_dir: Path) -> None:
    """A symlink or other non-file under one of malc's names is refused before a resume
    touches anything: malc would otherwise have to write through it or around it."""
    for entry in run_dir.iterdir():
        if entry.name in (RUN_JSON, LOCK_NAME) or _TRIAL_FILE.match(entry.name):
            if entry.is_symlink() or not entry.is_file():
                what = "a symlink" if entry.is_symlink() else "not a regular file"
                raise LogFileError(
                    f"{entry}: {what} under a name malc writes; remove it before resuming"
                )


def resume_point(run_dir: Path | str) -> tuple[RunLog, int, TrialLog | None]:
    """Where ``malc run --resume`` continues a run: ``(run, next_trial, last_complete)``.

    An unfinished trial (``trial-NNNN.mcap.part`` from a killed run) is kept as
    ``trial-NNNN.interrupted.mcap`` (its complete chunks, as a finished MCAP; ``-2``, ``-3``,
    ... when the same trial was killed again) and re-run: ``next_trial`` is its number.
    Otherwise ``next_trial`` follows the last trial. A ``.part`` that cannot be read is set
    aside as ``trial-NNNN.mcap.part.unreadable`` (kept, listed in ``run.unreadable``).
    ``last_complete`` is the last trial that ran every tick without abort or interruption, the
    one the learner updates from: the next plan is ``learner.update(last_complete.record)``
    (None: no trial completed, start from the learner's first plan).

    The caller holds the run folder's lock (``runtime.logs.folder.RunFolderLock``).
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise LogFileError(f"{run_dir}: no such run folder")
    read_run_json(run_dir)  # not a run folder: nothing is touched
    _refuse_planted(run_dir)
    files, _, _ = _trial_files(run_dir)
    set_aside: list[tuple[Path, str]] = []
    for index, file in sorted(files.items()):
        if not file.name.endswith(ch.PART_SUFFIX):
            continue
        try:
            _read_trial(file, lenient=True)
        except LogFileError as exc:
            aside = free_name(run_dir, file.name, ".unreadable")
            link_into_place(file, aside)
            set_aside.append((aside, str(exc)))
            continue
        stem = ch.trial_filename(index, ch.INTERRUPTED_SUFFIX).removesuffix(".mcap")
        _finish_recovered(file, free_name(run_dir, stem, ".mcap"))
    run = read_run(run_dir, allow_empty=True)
    run.unreadable[:0] = set_aside
    finished = [t.trial for t in run.trials]
    unfinished = [t.trial for t in run.interrupted]
    next_trial = max([i + 1 for i in finished] + [i for i in unfinished if i not in finished],
                     default=0)
    last_complete = next((t for t in reversed(run.trials) if t.record.complete), None)
    return run, next_trial, last_complete
