"""The arrays one trial is made of: the desired path, the plan the loop plays, the record it fills.

All arrays span the N+1 ticks ``t = 0, dt, ..., N dt`` of one trial and are allocated once per
trial; the loop only fills rows. Joint arrays are ``(N+1, n)`` in the arm's joint order, SI units
(rad, rad/s, N m). Times on the wall clock are integer nanoseconds.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from runtime.schema import json_decoder, json_schema, schema_field, schema_text

Allocator = Callable[[tuple[int, ...], type], np.ndarray]


def _zeros(shape: tuple[int, ...], dtype: type) -> np.ndarray:
    return np.zeros(shape, dtype=dtype)


@dataclass(frozen=True)
class DesiredPath:
    """The desired state ``xD(t) = (q, qd)`` sampled at the loop rate, with ``qdd`` for models.

    ``start`` is the start state ``xi0`` (joint positions; the start velocity is zero).
    """

    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray

    @property
    def ticks(self) -> int:
        """Number of samples, N+1."""
        return int(self.t.shape[0])

    @property
    def joints(self) -> int:
        return int(self.q.shape[1])

    @property
    def period(self) -> float:
        """Sampling period in seconds."""
        return float(self.t[1] - self.t[0])

    @property
    def start(self) -> np.ndarray:
        start: np.ndarray = self.q[0]
        return start


@dataclass
class Plan:
    """What the loop plays in trial ``trial``: per-tick set-point and feedforward, per-joint gains.

    The driver applies ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff`` at its inner rate.
    For the ``mac`` law ``q_ref, qd_ref`` is the learned reference ``xL``; with ``kp = kd = 0``
    the plan is the paper's pure feedforward input ``u_k = tau_ff``.
    """

    trial: int
    t: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    tau_ff: np.ndarray
    kp: np.ndarray
    kd: np.ndarray

    @property
    def ticks(self) -> int:
        return int(self.t.shape[0])

    @property
    def joints(self) -> int:
        return int(self.q_ref.shape[1])

    def clamp_feedforward(self, limit: np.ndarray) -> Plan:
        """The plan as it will be sent: ``tau_ff`` within ``+-limit`` per joint (in place, or
        in a copy if the array is read-only); ``self``. A plan within the limit is unchanged."""
        limit = np.asarray(limit, dtype=float)
        if bool((np.abs(self.tau_ff) > limit).any()):
            if self.tau_ff.flags.writeable:
                np.clip(self.tau_ff, -limit, limit, out=self.tau_ff)
            else:
                self.tau_ff = np.clip(self.tau_ff, -limit, limit)
        return self

    def equals(self, other: Plan) -> bool:
        """Bit-for-bit equality of every array (used by replay verification and tests)."""
        return self.first_difference(other) is None

    def first_difference(self, other: Plan) -> tuple[str, int] | None:
        """``(field, tick)`` of the first array element that differs bit for bit, else None.

        Gains differ at tick -1 (they are per joint, not per tick).
        """
        for name in ("q_ref", "qd_ref", "tau_ff"):
            a, b = getattr(self, name), getattr(other, name)
            if a.shape != b.shape:
                return name, 0
            diff = np.flatnonzero(np.any(a.view(np.uint64) != b.view(np.uint64), axis=1))
            if diff.size:
                return name, int(diff[0])
        for name in ("kp", "kd"):
            a, b = getattr(self, name), getattr(other, name)
            if a.shape != b.shape or np.any(a.view(np.uint64) != b.view(np.uint64)):
                return name, -1
        return None


@dataclass
class Record:
    """A played trial: its plan and desired path, what was measured per tick, how it ended.

    ``progress[0]`` is the number of ticks completed so far; the loop advances it after filling a
    row, and readers in other threads or processes (log writer, status) never read past it.
    Arrays may live in shared memory (see ``Record.allocate``'s ``allocator``).
    """

    plan: Plan
    desired: DesiredPath
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    scheduled_ns: np.ndarray
    actual_ns: np.ndarray
    lateness_ns: np.ndarray
    overrun: np.ndarray
    progress: np.ndarray
    aborted: bool = False
    abort_reason: str | None = None
    abort_tick: int | None = None
    missed_replies: int = 0
    interrupted: bool = False
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def allocate(
        cls, plan: Plan, desired: DesiredPath, allocator: Allocator = _zeros
    ) -> Record:
        """Allocate the measurement arrays for ``plan`` once, before the trial starts."""
        n1, n = plan.ticks, plan.joints
        return cls(
            plan=plan,
            desired=desired,
            q=allocator((n1, n), np.float64),
            qd=allocator((n1, n), np.float64),
            tau=allocator((n1, n), np.float64),
            scheduled_ns=allocator((n1,), np.int64),
            actual_ns=allocator((n1,), np.int64),
            lateness_ns=allocator((n1,), np.int64),
            overrun=allocator((n1,), np.bool_),
            progress=allocator((1,), np.int64),
        )

    @property
    def ticks_done(self) -> int:
        return int(self.progress[0])

    @property
    def complete(self) -> bool:
        """True when every tick ran and nothing aborted or interrupted the trial."""
        return (
            not self.aborted and not self.interrupted and self.ticks_done == self.plan.ticks
        )

    @property
    def error(self) -> np.ndarray:
        """Position error ``e = qD - q`` over the completed ticks, (ticks_done, n), rad."""
        k = self.ticks_done
        error: np.ndarray = self.desired.q[:k] - self.q[:k]
        return error

    def max_error(self) -> np.ndarray:
        """Maximum absolute position error per joint over the completed ticks, rad."""
        e = self.error
        return np.abs(e).max(axis=0) if e.size else np.full(self.plan.joints, np.nan)

    def rms_error(self) -> np.ndarray:
        e = self.error
        return np.sqrt((e**2).mean(axis=0)) if e.size else np.full(self.plan.joints, np.nan)

    def overruns(self) -> int:
        return int(self.overrun[: self.ticks_done].sum())

    def lateness_percentiles(self) -> dict[str, int]:
        """Lateness p50, p99 and max over the completed ticks, integer ns."""
        late = self.lateness_ns[: self.ticks_done]
        if late.size == 0:
            return {"lateness_p50_ns": 0, "lateness_p99_ns": 0, "lateness_max_ns": 0}
        p50, p99 = np.percentile(late, [50, 99])
        return {
            "lateness_p50_ns": int(p50),
            "lateness_p99_ns": int(p99),
            "lateness_max_ns": int(late.max()),
        }


ABSENT: Any = type("Absent", (), {"__repr__": lambda self: "ABSENT"})()
"""A ``TrialSummary`` field that is not part of this summary (left out of ``to_dict``)."""


def _field(schema: dict[str, Any], description: str, *, required: bool = True) -> Any:
    """A ``TrialSummary`` field (``runtime.schema.schema_field``); the optional ones ``ABSENT``
    until set. The descriptions carry their units in their text."""
    if required:
        return schema_field(schema, description)
    return schema_field(schema, description, required=False, default=ABSENT)


@dataclass(kw_only=True)
class TrialSummary:
    """How one trial went: position error per joint (rad), convergence, aborts, loop timing.

    The ``malc.TrialSummary`` channel of a trial file, the ``--json`` line of ``malc run`` and the
    status's last summary carry ``to_dict()``; the shipped JSON Schema
    (``runtime/logs/schemas/malc.TrialSummary.json``) is ``schema_text()``, generated from the
    fields below by ``runtime.schema``, as the per-tick channels' are (``runtime.logs.records``;
    a test checks the file equals it). The optional fields are ``ABSENT`` until
    set: ``interrupted`` (a recovered file), and the learning fields, which the sequencer adds
    for a trial it played (``runtime.learning.guard``).
    """

    SCHEMA_NAME: ClassVar[str] = "malc.TrialSummary"

    run_id: str = _field(
        {"type": "string"},
        "the run's folder name under the logs folder",
    )
    arm: str = _field(
        {"type": "string"},
        "arm.name of the configuration",
    )
    trial: int = _field(
        {"type": "integer", "minimum": 0},
        "trial index, 0 for the trial under the first plan (u_0)",
    )
    task: str = _field(
        {"type": "string"},
        "the task the trial played: a name of the configuration's cycle, \"task\" for a plain "
        "[task]; absent in files of malc 0.2",
        required=False,
    )
    task_trial: int = _field(
        {"type": "integer", "minimum": 0},
        "the trial's index among its task's own trials (in a cycle of one, trial)",
        required=False,
    )
    law: str = _field(
        {"type": "string"},
        "learning law: mac, norm-optimal, arimoto-d or arimoto-pd",
    )
    ticks: int = _field(
        {"type": "integer", "minimum": 0},
        "ticks played",
    )
    max_error: list[float | None] = _field(
        {"type": "array", "items": {"type": ["number", "null"]}},
        "max |qD - q| per joint, rad",
    )
    rms_error: list[float | None] = _field(
        {"type": "array", "items": {"type": ["number", "null"]}},
        "RMS of qD - q per joint, rad",
    )
    converged: bool = _field(
        {"type": "boolean"},
        "complete and max_error within the tolerance on every joint",
    )
    aborted: bool = _field(
        {"type": "boolean"},
        "ended before its last tick: a safety limit, a fault, or a stop",
    )
    abort_reason: str | None = _field(
        {"type": ["string", "null"]},
        "why it ended early (tick and limit), or null",
    )
    abort_tick: int | None = _field(
        {"type": ["integer", "null"]},
        "the tick at which it ended early (the tick of abort_reason), or null",
        required=False,
    )
    interrupted: bool = _field(
        {"type": "boolean"},
        "stopped by a signal or an error before the end",
        required=False,
    )
    overruns: int = _field(
        {"type": "integer", "minimum": 0},
        "ticks more than one control period late",
    )
    lateness_p50_ns: int = _field(
        {"type": "integer"},
        "median lateness of the ticks after their deadlines, ns",
    )
    lateness_p99_ns: int = _field(
        {"type": "integer"},
        "99th percentile of the ticks' lateness, ns",
    )
    lateness_max_ns: int = _field(
        {"type": "integer"},
        "largest lateness of a tick, ns",
    )
    missed_replies: int = _field(
        {"type": "integer", "minimum": 0},
        "motor replies that did not arrive within the tick (mit-can)",
    )
    plan_source: str = _field(
        {"type": "string",
         "enum": ["first", "learned", "kept", "rollback", "fallback", "carried"]},
        "where the trial's plan came from: the learner's first plan, the update of trial "
        "plan_from_trial, kept (deadband), the best plan after worse trials (rollback) or in "
        "place of a refused plan (fallback), or the best plan of an earlier run, trial "
        "plan_from_trial of run plan_from_run (carried)",
        required=False,
    )
    plan_from_trial: int | None = _field(
        {"type": ["integer", "null"]},
        "the trial the plan was learned from or taken from; null for the first plan",
        required=False,
    )
    learning_gain: list[float] | None = _field(
        {"type": ["array", "null"], "items": {"type": "number"}},
        "per joint, the fraction of the configured learning gain the plan was learned with "
        "(the guard lowers it); null for a plan not learned",
        required=False,
    )
    plan_from_run: str | None = _field(
        {"type": ["string", "null"]},
        "a carried plan's earlier run (its run_id); absent for the other sources",
        required=False,
    )
    saturated: bool = _field(
        {"type": "boolean"},
        "some joint's applied torque sat at its limit on some tick",
        required=False,
    )
    saturated_ticks: list[int] = _field(
        {"type": "array", "items": {"type": "integer"}},
        "ticks at the torque limit, per joint",
        required=False,
    )
    peak_feedforward: list[float] = _field(
        {"type": "array", "items": {"type": "number"}},
        "largest |tau_ff| of the plan per joint, N m",
        required=False,
    )
    reference_drift: list[float] = _field(
        {"type": "array", "items": {"type": "number"}},
        "largest |q_ref - qD| of the plan per joint, rad",
        required=False,
    )
    best_trial: int | None = _field(
        {"type": ["integer", "null"]},
        "the complete trial with the smallest error so far, this one included",
        required=False,
    )
    worse_trials: int = _field(
        {"type": "integer", "minimum": 0},
        "trials in a row outside the tolerance and over twice the best trial's error",
        required=False,
    )
    error_ratio: float | None = _field(
        {"type": ["number", "null"]},
        "this trial's largest max_error over the best trial's: the learning's trend (1 at the"
        " best)",
        required=False,
    )
    tool_error_mm: float | None = _field(
        {"type": ["number", "null"]},
        "Cartesian tasks only: the tool's largest distance from its desired path over the "
        "trial, by forward kinematics of the measured joint positions, mm",
        required=False,
    )

    @classmethod
    def of(
        cls, record: Record, *, run_id: str, arm: str, trial: int, law: str, tolerance: float
    ) -> TrialSummary:
        """The summary of a played trial. ``converged`` means the trial completed and
        ``max |e| <= tolerance`` (rad) on every joint."""
        max_error = record.max_error()
        late = record.lateness_percentiles()
        return cls(
            run_id=run_id,
            arm=arm,
            trial=trial,
            law=law,
            ticks=record.ticks_done,
            max_error=[float(x) for x in max_error],
            rms_error=[float(x) for x in record.rms_error()],
            converged=bool(record.complete and np.all(max_error <= tolerance)),
            aborted=bool(record.aborted),
            abort_reason=record.abort_reason,
            abort_tick=record.abort_tick,
            overruns=record.overruns(),
            lateness_p50_ns=late["lateness_p50_ns"],
            lateness_p99_ns=late["lateness_p99_ns"],
            lateness_max_ns=late["lateness_max_ns"],
            missed_replies=int(record.missed_replies),
        )

    def to_dict(self) -> dict[str, Any]:
        """The fields as JSON values, in the schema's order, the absent ones left out."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) is not ABSENT
        }

    @classmethod
    def from_dict(cls, message: dict[str, Any]) -> TrialSummary:
        """A summary read back from its message (``to_dict()``'s inverse): the optional fields
        it lacks are ``ABSENT``, keys the type does not have (a later malc's) are ignored, and
        a required field missing is a ``ValueError`` naming it."""
        if not isinstance(message, dict):
            raise ValueError(f"malc.TrialSummary message is a {type(message).__name__}, "
                             "not an object")
        return _decode_summary(message)

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """The JSON Schema (draft 2020-12) of ``to_dict()``."""
        return json_schema(cls)

    @classmethod
    def schema_text(cls) -> str:
        """``json_schema()`` as the shipped file's text: one property per line."""
        return schema_text(cls)


_decode_summary: Callable[[dict[str, Any]], TrialSummary] = json_decoder(TrialSummary)


REST_WINDOW_S = 0.05
"""A stop's hold is played in chunks this long; at rest when a whole chunk is
(``runtime.control.stop``)."""
OVERSPEED = 2.0
"""A stop record is sized (``StopRecord.ticks_for``) for a brake from this many times the speed
limit."""


def _brake_seconds(speed: float, acceleration: float, jerk: float) -> float:
    """How long a jerk-limited stop from ``speed`` takes (from zero acceleration), s."""
    if speed <= acceleration**2 / jerk:
        return 2.0 * math.sqrt(speed / jerk)
    return speed / acceleration + acceleration / jerk


#: What a stop's tick was doing (``StopRecord.phase``; ``malc.Phase`` in a trial file): 0 the
#: trial itself, then the stop's parts (``runtime.control.stop``).
PHASES = ("trial", "brake", "hold", "damped")
TRIAL, BRAKE, HOLD, DAMPED = range(len(PHASES))


@dataclass
class StopRecord:
    """The ticks of the stops after a trial, played into arrays a log writer can read behind
    the loop (``runtime.logs.writer``): the trial file records its stop tick by tick, on the
    trial's own channels, through to the last tick before the motors are released.

    A stop is played as several short plans (the brake, hold chunks, damped chunks:
    ``runtime.control.stop``); each is played into a ``Record`` whose arrays are views of the
    next free rows here (``part``), then ``commit``-ted. Per row: the measured state, the command
    sent (set-point, gains, feedforward), the stop's desired path, the loop's timing, the part's
    phase (``PHASES``) and which stop it belongs to (0 the trial's, 1 the end of the run's,
    ``stop``). ``capacity`` rows in all: a part that no longer fits is played all the same (a
    log never cuts a stop short) into arrays of its own, and ``overflowed`` says the record ends
    there.

    Readers in other processes read ``committed[0]`` first, then ``progress[0]`` (the rows of the
    part being played): ``commit`` zeroes ``progress`` before it advances ``committed``, so
    their sum never counts a row the loop has not filled.
    """

    capacity: int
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
    scheduled_ns: np.ndarray
    actual_ns: np.ndarray
    lateness_ns: np.ndarray
    overrun: np.ndarray
    phase: np.ndarray
    stop: np.ndarray
    committed: np.ndarray
    progress: np.ndarray
    overflowed: bool = False

    JOINT_ARRAYS: ClassVar[tuple[str, ...]] = (
        "q", "qd", "tau", "q_ref", "qd_ref", "kp", "kd", "tau_ff", "desired_q", "desired_qd")
    TICK_ARRAYS: ClassVar[tuple[tuple[str, type], ...]] = (
        ("scheduled_ns", np.int64), ("actual_ns", np.int64), ("lateness_ns", np.int64),
        ("overrun", np.bool_), ("phase", np.int8), ("stop", np.int8))

    @classmethod
    def allocate(cls, capacity: int, joints: int, allocator: Allocator = _zeros) -> StopRecord:
        """The arrays of ``capacity`` stop ticks of ``joints`` joints, allocated once."""
        capacity = max(1, int(capacity))
        arrays: dict[str, Any] = {
            name: allocator((capacity, joints), np.float64) for name in cls.JOINT_ARRAYS}
        arrays.update({name: allocator((capacity,), dtype) for name, dtype in cls.TICK_ARRAYS})
        return cls(capacity=capacity, committed=allocator((1,), np.int64),
                   progress=allocator((1,), np.int64), **arrays)

    @staticmethod
    def ticks_for(
        rate_hz: float, brake_timeout: float, speed_limit: list[float],
        brake_acceleration: list[float], brake_jerk: list[float], stops: int = 1,
    ) -> int:
        """Ticks ``stops`` stops can take at most: each a brake from ``OVERSPEED`` times the
        speed limit (rad/s, with the brake's rad/s^2 and rad/s^3), a hold and a damped stop of
        ``brake_timeout`` (s) each, and a chunk to spare each way."""
        brake = max(_brake_seconds(OVERSPEED * float(v), float(a), float(j)) for v, a, j in zip(
            speed_limit, brake_acceleration, brake_jerk, strict=True))
        chunk = max(2, round(REST_WINDOW_S * rate_hz))
        hold = max(1, round(brake_timeout * rate_hz))
        return stops * (math.ceil(brake * rate_hz) + 2 + 2 * (hold + 2 * chunk))

    @property
    def ticks(self) -> int:
        """Rows committed so far (the parts played to their end)."""
        return int(self.committed[0])

    def part(self, plan: Plan, desired: DesiredPath, phase: int, stop: int) -> Record:
        """A ``Record`` to play ``plan`` into, its arrays the next free rows (the plan's command
        and ``desired`` copied there first, with ``phase`` and ``stop`` on every row); arrays of
        its own if the rows left are too few (``overflowed``)."""
        start, ticks = self.ticks, plan.ticks
        if self.overflowed or start + ticks > self.capacity:
            self.overflowed = True
            return Record.allocate(plan, desired)
        rows = slice(start, start + ticks)
        self.q_ref[rows] = plan.q_ref
        self.qd_ref[rows] = plan.qd_ref
        self.kp[rows] = plan.kp
        self.kd[rows] = plan.kd
        self.tau_ff[rows] = plan.tau_ff
        self.desired_q[rows] = desired.q
        self.desired_qd[rows] = desired.qd
        self.phase[rows] = phase
        self.stop[rows] = stop
        self.progress[0] = 0
        return Record(
            plan=plan, desired=desired, q=self.q[rows], qd=self.qd[rows], tau=self.tau[rows],
            scheduled_ns=self.scheduled_ns[rows], actual_ns=self.actual_ns[rows],
            lateness_ns=self.lateness_ns[rows], overrun=self.overrun[rows],
            progress=self.progress,
        )

    def commit(self, record: Record) -> int:
        """The rows ``record`` (from ``part``) played are the stop's; how many. A record of its
        own (``overflowed``) adds none."""
        done = record.ticks_done
        if record.progress is not self.progress:
            return done
        self.progress[0] = 0  # first: a reader's committed + progress never runs ahead
        self.committed[0] = self.ticks + done
        return done


@dataclass
class Brake:
    """How one stop went (``runtime.control.stop``): what started it, and how the arm was
    released.

    Speeds are ``|qd|`` per joint (rad/s) and positions rad, as the driver measured them at
    the first and last tick of the stop, in the order of ``joints``; None for a joint the driver
    no longer measures (``unmeasured_joints``: a motor that stopped answering, whose reading is
    stale). A joint the driver lost to a fault but still measures (a motor reporting an error
    still answers) has its speeds: it may be let go moving, and the record says how fast.
    ``at_rest``: every joint measured, and each stayed within its ``rest_velocity`` (the
    configured speed, raised to what the driver's velocity reading resolves) over the last rest
    window; otherwise the motors are released after ``safety.brake_timeout`` (``note`` says why).
    """

    why: str
    ticks: int
    duration_s: float
    speed_before: list[float | None]
    speed_released: list[float | None]
    position_released: list[float | None]
    at_rest: bool
    damped: bool = False
    lost_joints: list[str] = field(default_factory=list)
    note: str | None = None
    joints: list[str] = field(default_factory=list)
    unmeasured_joints: list[str] = field(default_factory=list)
    rest_velocity: list[float] = field(default_factory=list)
    #: The driver's fault that ended the stop early (it refused the commands), or None.
    fault: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "why": self.why,
            "ticks": self.ticks,
            "duration_s": self.duration_s,
            "joints": self.joints,
            "speed_before": self.speed_before,
            "speed_released": self.speed_released,
            "position_released": self.position_released,
            "at_rest": self.at_rest,
            "rest_velocity": self.rest_velocity,
            "damped": self.damped,
            "lost_joints": self.lost_joints,
            "unmeasured_joints": self.unmeasured_joints,
            "note": self.note,
            "fault": self.fault,
        }

    def _name(self, j: int) -> str:
        return self.joints[j] if j < len(self.joints) else f"joint {j}"

    def fastest(self) -> str:
        """The fastest measured joint at release, ``shoulder 6.64 rad/s`` (or ``unknown``)."""
        known = [(v, j) for j, v in enumerate(self.speed_released) if v is not None]
        if not known:
            return "unknown"
        speed, j = max(known)
        name = self._name(j)
        return f"{name} {speed:.3g} rad/s" if self.joints else f"{speed:.3g} rad/s"

    def release_problem(self) -> str | None:
        """None when released at rest; else one phrase for the run's reason: how the arm was
        let go, naming the joints not at rest and how fast each was moving, and those whose
        speed is unknown."""
        if self.at_rest:
            return None
        moving = [f"{self._name(j)} {v:.3g} rad/s" for j, v in enumerate(self.speed_released)
                  if v is not None and self.rest_velocity and j < len(self.rest_velocity)
                  and v > self.rest_velocity[j]]
        unknown = [f"{name} not measured" for name in self.unmeasured_joints]
        detail = ", ".join(moving + unknown) or f"fastest joint {self.fastest()}"
        return f"released NOT at rest after the {self.duration_s:.2f} s stop ({detail})"

    def outcome(self) -> str:
        """How the arm ended, in a few words for a trial's or a run's last line: ``braked to
        rest``, ``damped to rest``, or ``released NOT at rest after 3.00 s``."""
        kind = "damped" if self.damped else "braked"
        if self.at_rest:
            return f"{kind} to rest"
        return f"{kind}, released NOT at rest after {self.duration_s:.2f} s"

    def describe(self) -> str:
        how = "at rest" if self.at_rest else "NOT at rest"
        kind = "damped stop" if self.damped else "brake"
        text = f"{kind} ({self.why}): released {how} after {self.duration_s:.2f} s, " \
               f"fastest joint {self.fastest()}"
        if self.lost_joints:
            unmeasured = set(self.unmeasured_joints)
            parts = [f"{name} (not measured, damped)" if name in unmeasured else
                     f"{name} (measured, damped)" for name in self.lost_joints]
            text += f"; lost: {', '.join(parts)}" if self.unmeasured_joints or self.joints \
                else f"; lost: {', '.join(self.lost_joints)} (damped)"
        return text + (f"; {self.note}" if self.note else "")
