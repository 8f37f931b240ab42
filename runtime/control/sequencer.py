"""The trial sequencer: reset, settle, play, log, learn, repeat until converged.

One trial::

    resetting: a ruckig move from wherever the arm is back to the start state xi0
               (within the reset velocity, acceleration and jerk limits), then a settle hold
    running:   the loop plays the plan; the log writer and status read the record behind it
    learning:  the learner computes the next plan from the record (never from an aborted one)

The settle hold is what makes ILC's first assumption (the same initial state every trial) true
on a real arm: the arm holds xi0 with the reset gains while a static-error integrator adjusts
the hold torque every ``SETTLE_CHUNK_S``, so gravity and friction are taken up without an exact
model, until the start error and speed are under the configured thresholds.

The integrator's gain comes from the hold's stability margin. A joint of inertia ``I`` held by
``kp, kd`` with an integral gain ``ki`` is ``I s^3 + kd s^2 + kp s + ki``, stable only while
``ki < kd kp / I`` (Routh). The integrator runs at an eighth of that bound (``SETTLE_MARGIN``,
with the modelled inertia, which Table I's model underestimates by half): per chunk of ``T``
seconds, ``bias += g kp e`` with ``g = kd T / (8 I)``, capped at 1. Chunks are short (20 ms)
so that the sampled integrator adds little phase lag. A lightly damped hold (MIT motors allow
only kd <= 5) thus integrates slowly instead of winding up on its own oscillation.

A safety abort ends the run: the arm is braked to rest (a jerk-limited ruckig stop), held, the
trial is logged with its reason and the run exits 3. A signal stops the trial in progress the
same way and exits 130.

The stop (``brake_and_hold``) has one rule: the motors are released only at rest, or after a
bounded time that is logged as such. It runs after every abort, stop and fault, and at the end of
every run, converged or not, so ``disable()`` always finds the arm at rest:

    braking:  a jerk-limited ruckig stop from the measured state (``safety.brake_acceleration``
              and ``brake_jerk``), with the reset gains
    holding:  hold where the stop ended, in 50 ms chunks, until every joint the driver still
              controls stays under ``safety.rest_velocity`` for a whole chunk (at rest), or
              ``safety.brake_timeout`` has passed
    released: the caller may disable the motors; the stop's record (``Brake``) says how the
              arm was, and goes to ``run.json`` and, for a trial, into the trial's file

Signals during a stop never cut it short: the stop plays through a loop whose stop flag is the
run's ``escalation``, which no handler sets; the third signal of a run turns it into an immediate
damped stop (``kp = 0``, ``kd = safety.damping_kd``, no set-point), held until at rest or the
same time bound. Joints the driver lost to a fault (``Driver.lost_joints``) are damped by the
driver; they cannot be seen at rest, so the hold then lasts the whole bound.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import sys
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drivers.base import Driver, JointState
from runtime.arm.models import holding_torque, joint_inertia
from runtime.config import RunConfig
from runtime.control.loop import Loop, NeverStop, StopFlag, realtime_section
from runtime.control.safety import SafetyMonitor
from runtime.errors import (
    EXIT_INTERRUPTED,
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    EXIT_SAFETY,
)
from runtime.learning import Learner
from runtime.learning.guard import Decision, LearningGuard, PlanSource, make_guard, saturated_ticks
from runtime.logs.writer import LogWriterError
from runtime.paths import motion
from runtime.trial import DesiredPath, Plan, Record, TrialSummary

if TYPE_CHECKING:
    from runtime.logs.writer import RunLogger
    from runtime.status.publisher import StatusPublisher

SETTLE_CHUNK_S = 0.02
SETTLE_MARGIN = 8.0
REST_WINDOW_S = 0.05
"""A stop's hold is played in chunks this long; at rest when a whole chunk is below the speed."""
KEPT_SUMMARIES = 100
"""Trial summaries a run keeps (the last ones): a daemon's memory must not grow per trial."""


@dataclass
class RunResult:
    """How a run ended: its exit code, trials played, the last summaries, and why."""

    exit_code: int
    trials: int
    converged: bool
    summaries: Sequence[dict] = field(default_factory=list)  # kept as a list of the last ones
    reason: str | None = None

    def __post_init__(self) -> None:
        self.summaries = list(self.summaries)[-KEPT_SUMMARIES:]


@dataclass
class Brake:
    """How one stop went (module docstring): what started it, and how the arm was released.

    Speeds are ``|qd|`` per joint (rad/s) and positions rad, as the driver measured them at
    the first and last tick of the stop; None for a joint the driver lost (stale reading).
    ``at_rest``: every joint the driver controls ended below ``safety.rest_velocity``;
    otherwise the motors are released after ``safety.brake_timeout`` (``note`` says why).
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

    def to_dict(self) -> dict:
        return {
            "why": self.why,
            "ticks": self.ticks,
            "duration_s": self.duration_s,
            "speed_before": self.speed_before,
            "speed_released": self.speed_released,
            "position_released": self.position_released,
            "at_rest": self.at_rest,
            "damped": self.damped,
            "lost_joints": self.lost_joints,
            "note": self.note,
        }

    def describe(self) -> str:
        known = [v for v in self.speed_released if v is not None]
        fastest = f"{max(known):.3g} rad/s" if known else "unknown"
        how = "at rest" if self.at_rest else "NOT at rest"
        kind = "damped stop" if self.damped else "brake"
        text = f"{kind} ({self.why}): released {how} after {self.duration_s:.2f} s, " \
               f"fastest joint {fastest}"
        if self.lost_joints:
            text += f"; lost: {', '.join(self.lost_joints)} (damped)"
        return text + (f"; {self.note}" if self.note else "")


class Sequencer:
    """Runs trials of one task on one driver with one learner.

    ``logger`` and ``status`` follow ``runtime.logs.RunLogger`` and
    ``runtime.status.StatusPublisher``; ``on_trial`` receives every trial's summary (progress
    output). The driver must be open and enabled.
    """

    def __init__(
        self,
        config: RunConfig,
        driver: Driver,
        learner: Learner,
        desired: DesiredPath,
        *,
        loop: Loop,
        run_id: str,
        logger: RunLogger | None = None,
        status: StatusPublisher | None = None,
        on_trial: Callable[[dict], None] | None = None,
        on_notice: Callable[[str], None] | None = None,
        guard: LearningGuard | None = None,
    ) -> None:
        self.config = config
        self.driver = driver
        self.learner = learner
        self.desired = desired
        self.loop = loop
        self.run_id = run_id
        self.logger = logger
        self.status = status
        self.on_trial = on_trial or (lambda summary: None)
        self.on_notice = on_notice or (lambda text: print(f"malc: {text}", file=sys.stderr))
        limits = driver.limits
        self.safety = SafetyMonitor(
            limits,
            envelope=math.radians(config.safety.envelope_deg),
            torque_margin=config.safety.torque_margin,
            joint_names=driver.joint_names,
        )
        # Resets sag and overshoot more than a learned trial tracks: a wider envelope there.
        self.reset_safety = SafetyMonitor(
            limits,
            envelope=math.radians(config.safety.reset_envelope_deg),
            torque_margin=config.safety.torque_margin,
            joint_names=driver.joint_names,
        )
        self.state = JointState.zeros(driver.joints)
        self.hold_bias = holding_torque(config, desired.start)
        self._start_hold = self.hold_bias.copy()  # the model's part of hold_bias
        inertia = joint_inertia(config, desired.start)
        kd = np.asarray(config.reset.kd, float)
        self.settle_gain = np.minimum(1.0, kd * SETTLE_CHUNK_S / (SETTLE_MARGIN * inertia))
        self._notice_given = False
        self._trial = 0  # the trial being played or last played (for the run's fault log)
        # The learner behind its guards; a resumed run passes the one that decided its plan.
        self.guard = guard or make_guard(config, learner, desired, driver.joint_names)
        # Where the plan being played came from (its trial summary says so).
        self.plan_source: PlanSource = "first"
        self.plan_from_trial: int | None = None

    @property
    def stop(self) -> StopFlag:
        return self.loop.stop

    # -- status ---------------------------------------------------------------------------

    @functools.cached_property
    def _tool_error(self) -> Callable[[np.ndarray], float]:
        """A Cartesian task's tool path error of a trial, mm (runtime.paths.cartesian)."""
        from runtime.paths.cartesian import ToolPathError

        return ToolPathError(self.config, self.desired)

    def _publish(self, state: str, summary: dict | None = None) -> None:
        if self.status is not None:
            self.status.publish_state(state, summary)

    # -- playing through the loop ----------------------------------------------------------

    def _section(self) -> contextlib.AbstractContextManager:
        """The real-time section for the configured clock (nothing to ask for in lockstep)."""
        if not self.loop.clock.realtime:
            return contextlib.nullcontext(None)
        return realtime_section(self.config.loop.realtime_priority, self.config.loop.cpu)

    def _play(
        self,
        record: Record,
        reference: np.ndarray | None = None,
        safety: SafetyMonitor | None = None,
    ) -> Record:
        with self._section() as report:
            self._realtime_notice(report)
            return self.loop.play(record, safety, reference)

    def _realtime_notice(self, report: object) -> None:
        notice = getattr(report, "notice", None)
        if notice and not self._notice_given:
            self._notice_given = True
            self.on_notice(notice)

    def _plan_from_path(
        self, q: np.ndarray, qd: np.ndarray, kp: np.ndarray, kd: np.ndarray, bias: np.ndarray
    ) -> tuple[Plan, DesiredPath]:
        t = np.arange(q.shape[0]) * self.config.period
        tau = np.broadcast_to(bias, q.shape).copy()
        plan = Plan(trial=-1, t=t, q_ref=q, qd_ref=qd, tau_ff=tau, kp=kp, kd=kd)
        plan.clamp_feedforward(self.driver.limits.torque)  # the command as sent
        return plan, DesiredPath(t=t, q=q, qd=qd, qdd=np.zeros_like(q))

    def _current_state(self) -> JointState:
        return self.driver.read(self.state)

    # -- reset and settle ------------------------------------------------------------------

    def reset(self) -> str | None:
        """Move to the start state and settle there. None on success, else why it failed."""
        cfg = self.config.reset
        start = self.desired.start
        state = self._current_state()
        _, q, qd, _ = motion.move_to(
            state.q.copy(),
            state.qd.copy(),
            start,
            np.asarray(cfg.velocity),
            np.asarray(cfg.acceleration),
            np.asarray(cfg.jerk),
            self.config.loop.rate_hz,
        )
        kp, kd = np.asarray(cfg.kp, float), np.asarray(cfg.kd, float)
        plan, path = self._plan_from_path(q, qd, kp, kd, self.hold_bias)
        record = self._play(Record.allocate(plan, path), reference=q, safety=self.reset_safety)
        if not record.complete:
            return f"reset move: {record.abort_reason}"
        return self._settle(start, kp)

    def _settle(self, start: np.ndarray, kp: np.ndarray) -> str | None:
        cfg = self.config.reset
        ticks = max(2, round(SETTLE_CHUNK_S * self.config.loop.rate_hz))
        q_hold = np.broadcast_to(start, (ticks, start.shape[0])).copy()
        qd_hold = np.zeros_like(q_hold)
        kd = np.asarray(cfg.kd, float)
        tolerance = math.radians(cfg.settle_deg)
        tail = slice(-max(1, ticks // 4), None)
        chunks = math.ceil(cfg.settle_timeout / SETTLE_CHUNK_S)
        # One real-time section for the whole hold: chunks follow each other without a gap.
        with self._section():
            for _ in range(chunks):
                plan, path = self._plan_from_path(q_hold, qd_hold, kp, kd, self.hold_bias)
                record = Record.allocate(plan, path)
                self.loop.play(record, self.reset_safety)
                if not record.complete:
                    return f"settle: {record.abort_reason}"
                # Judge the end of the chunk by its mean, so sensor noise cannot defeat it.
                error = start - record.q[tail].mean(axis=0)
                speed = np.abs(record.qd[tail].mean(axis=0))
                if np.all(np.abs(error) <= tolerance) and np.all(speed <= cfg.settle_velocity):
                    return None
                # Integral action on the static error, at a gain the hold takes without
                # winding up (module docstring).
                self.hold_bias = self.hold_bias + self.settle_gain * kp * error
        worst = float(np.degrees(np.abs(start - self._current_state().q).max()))
        return (
            f"did not settle at the start state within {cfg.settle_timeout:g} s "
            f"(error {worst:.3g} deg, threshold {cfg.settle_deg:g} deg)"
        )

    def brake_and_hold(self, why: str = "stop") -> Brake:
        """Bring the arm to rest and hold it there: the stop of the module docstring.

        Returns the stop's record; the motors may be released when it returns. Never raises for
        what the arm or the driver does: a driver that refuses commands ends the stop early,
        with the reason in ``note``.
        """
        safety = self.config.safety
        rate = self.config.loop.rate_hz
        n = self.driver.joints
        hold_limit = max(1, round(safety.brake_timeout * rate))
        chunk = max(2, round(REST_WINDOW_S * rate))
        escalation = self.stop.escalation
        first = self._current_state()
        before = (first.q.copy(), first.qd.copy())
        finite = bool(np.all(np.isfinite(first.q)) and np.all(np.isfinite(first.qd)))
        damped = bool(escalation) or not finite
        ticks = 0
        held = 0
        at_rest, lost = False, set(self.driver.lost_joints)
        note = None if finite else "non-finite state: damped stop"
        last: Record | None = None
        # One real-time section for the whole stop: the chunks follow each other without a gap.
        with self._section() as report:
            self._realtime_notice(report)
            if not damped:
                bias = self._stop_feedforward(before[0])
                brake, q_end = self._brake_record(first.q, first.qd, bias)
                last = self.loop.play(brake, stop=escalation)
                ticks += last.ticks_done
                if last.aborted:
                    note = f"the driver refused the brake: {last.abort_reason}"
                damped = last.interrupted
                while not (damped or last.aborted) and held < hold_limit:
                    last = self.loop.play(self._hold_record(q_end, chunk, bias),
                                          stop=escalation)
                    ticks += last.ticks_done
                    held += last.ticks_done
                    if last.aborted:
                        note = f"the driver refused the hold: {last.abort_reason}"
                    damped = last.interrupted
                    at_rest, lost = self._at_rest(last)
                    if at_rest and not lost:
                        break
            if damped and not (last is not None and last.aborted):
                held = 0
                while held < hold_limit:
                    last = self.loop.play(self._damping_record(chunk), stop=NeverStop())
                    ticks += last.ticks_done
                    held += last.ticks_done
                    if last.aborted:
                        note = f"the driver refused the damped stop: {last.abort_reason}"
                        break
                    at_rest, lost = self._at_rest(last)
                    if at_rest and not lost:
                        break
        end = self._current_state()
        lost = set(self.driver.lost_joints)
        names = self.driver.joint_names
        if note is None and not at_rest:
            note = f"not at rest after the {safety.brake_timeout:g} s hold: released at the bound"
        elif note is None and lost:
            note = (f"{', '.join(names[j] for j in sorted(lost))} lost to the fault: damped for "
                    f"the whole {safety.brake_timeout:g} s bound, then released")

        def known(values: np.ndarray) -> list[float | None]:
            return [None if j in lost else float(values[j]) for j in range(n)]

        return Brake(
            why=why,
            ticks=ticks,
            duration_s=ticks / rate,
            speed_before=known(np.abs(before[1])),
            speed_released=known(np.abs(end.qd)),
            position_released=known(end.q),
            at_rest=at_rest,
            damped=damped,
            lost_joints=[names[j] for j in sorted(lost)],
            note=note,
        )

    def _brake_record(
        self, q0: np.ndarray, qd0: np.ndarray, bias: np.ndarray
    ) -> tuple[Record, np.ndarray]:
        """The jerk-limited ruckig stop from ``(q0, qd0)`` with the reset gains and the
        feedforward ``bias``; and where it ends."""
        cfg = self.config.reset
        _, q, qd, _ = motion.brake(
            q0.copy(),
            qd0.copy(),
            np.asarray(self.config.safety.brake_acceleration),
            np.asarray(self.config.safety.brake_jerk),
            self.config.loop.rate_hz,
        )
        kp, kd = np.asarray(cfg.kp, float), np.asarray(cfg.kd, float)
        plan, path = self._plan_from_path(q, qd, kp, kd, bias)
        return Record.allocate(plan, path), q[-1].copy()

    def _hold_record(self, q_hold: np.ndarray, ticks: int, bias: np.ndarray) -> Record:
        cfg = self.config.reset
        q = np.broadcast_to(q_hold, (ticks, q_hold.shape[0])).copy()
        kp, kd = np.asarray(cfg.kp, float), np.asarray(cfg.kd, float)
        plan, path = self._plan_from_path(q, np.zeros_like(q), kp, kd, bias)
        return Record.allocate(plan, path)

    def _stop_feedforward(self, q: np.ndarray) -> np.ndarray:
        """The torque that holds the arm at rest at ``q``, where a stop begins: the model's
        (gravity) there, plus what the settle's integrator found the model misses at the start
        state. The hold's stiffness takes up the rest."""
        model = holding_torque(self.config, q)
        tau = model + (self.hold_bias - self._start_hold)
        if not np.all(np.isfinite(tau)):
            return self.hold_bias
        limit = self.driver.limits.torque
        return np.clip(tau, -limit, limit)

    def _damping_record(self, ticks: int) -> Record:
        """Pure damping: no set-point to follow, no stiffness, no feedforward."""
        n = self.driver.joints
        state = self._current_state()
        q = np.broadcast_to(np.nan_to_num(state.q), (ticks, n)).copy()
        kd = np.asarray(self.config.safety.damping_kd, float)
        plan, path = self._plan_from_path(q, np.zeros_like(q), np.zeros(n), kd, np.zeros(n))
        return Record.allocate(plan, path)

    def _at_rest(self, record: Record) -> tuple[bool, set[int]]:
        """Whether every joint the driver still controls stayed under the rest speed on every
        tick of the chunk just played; and the joints it lost (their readings are stale)."""
        lost = set(self.driver.lost_joints)
        joints = [j for j in range(self.driver.joints) if j not in lost]
        done = record.ticks_done
        if done == 0 or not joints:
            return not joints, lost
        speeds = record.qd[:done][:, joints]
        return bool(np.all(np.abs(speeds) <= self.config.safety.rest_velocity)), lost

    def _log_stop(self, phase: str, brake: Brake) -> None:
        """The stop goes to ``run.json``; a release that was not at rest is said at once."""
        if not brake.at_rest or brake.damped:
            self.on_notice(brake.describe())
        if self.logger is not None:
            problem = self.logger.record_stop(self._trial, phase, brake.to_dict())
            if problem:
                self.on_notice(problem)

    # -- trials ----------------------------------------------------------------------------

    def _metadata(self, trial: int) -> dict[str, str]:
        lc = self.config.learning
        return {
            "trial": str(trial),
            "law": lc.law,
            "s": repr(lc.s),
            "kp": repr(lc.kp),
            "kd": repr(lc.kd),
            "gamma_p": repr(lc.gamma_p),
            "gamma_d": repr(lc.gamma_d),
            "filter_hz": repr(lc.filter_hz),
            "tolerance_rad": repr(lc.tolerance),
            "model": self.config.model.kind,
            "model_parameters": repr(
                {"m1": self.config.model.m1, "m2": self.config.model.m2, "l": self.config.model.l}
            ),
            "rate_hz": repr(self.config.loop.rate_hz),
            "run_id": self.run_id,
            "plan_source": self.plan_source,
            "plan_from_trial": repr(self.plan_from_trial),
        }

    def _learning_fields(self, record: Record) -> dict:
        """The trial summary's account of the plan and of the learning trend
        (runtime.learning.guard)."""
        plan, watch = record.plan, self.guard.watch
        ticks = record.ticks_done
        saturated = saturated_ticks(record.tau, self.driver.limits.torque, ticks)
        ratio = watch.error_ratio() if record.complete else None
        return {
            "plan_source": self.plan_source,
            "plan_from_trial": self.plan_from_trial,
            "saturated": any(saturated),
            "saturated_ticks": saturated,
            "peak_feedforward": np.abs(plan.tau_ff).max(axis=0).tolist(),
            "reference_drift": np.abs(plan.q_ref - self.desired.q).max(axis=0).tolist(),
            "best_trial": watch.best_trial,
            "worse_trials": watch.worse,
            "error_ratio": ratio,
        }


    def play_trial(self, plan: Plan, trial: int) -> tuple[Record, dict]:
        """Play one trial (the arm must be settled at the start state)."""
        self._trial = trial
        # Accepted by the guard unclamped; from here on the plan is the command as sent, which
        # the log's /malc/command shows (a plan within the limit is unchanged).
        plan.clamp_feedforward(self.driver.limits.torque)
        if self.logger is not None:
            record = self.logger.begin_trial(trial, plan, self.desired, self._metadata(trial))
        else:
            record = Record.allocate(plan, self.desired)
        self._publish("running")
        if self.status is not None:
            self.status.start_telemetry(record)
        try:
            self._play(record, safety=self.safety)
        finally:
            if self.status is not None:
                self.status.stop_telemetry()
        brake = None
        if not record.complete:
            # Brake before anything else (the log can be finished once the arm is at rest).
            brake = self.brake_and_hold(record.abort_reason or "stopped")
        typed = TrialSummary.of(
            record,
            run_id=self.run_id,
            arm=self.config.arm.name,
            trial=trial,
            law=self.learner.law,
            tolerance=self.config.learning.tolerance,
        )
        if record.interrupted:
            typed.aborted = True
        if brake is not None:
            self._log_stop("trial", brake)
        if self.config.task.kind == "cartesian":
            typed.tool_error_mm = self._tool_error(record.q[: record.ticks_done])
        self.guard.observe(trial, record)
        typed = dataclasses.replace(typed, **self._learning_fields(record))
        summary = typed.to_dict()
        if self.logger is not None:
            try:
                self.logger.end_trial(
                    record, summary, brake=None if brake is None else brake.to_dict()
                )
            except LogWriterError as exc:
                # The trial's file is lost or incomplete: the run stops here, through the brake.
                self.stop.set(str(exc), fault=True)
        return record, summary

    def run(
        self,
        plan: Plan,
        *,
        first_trial: int = 0,
        max_trials: int | None = None,
        trials_requested: bool = False,
        forever: bool = False,
        plan_source: PlanSource = "first",
        plan_from_trial: int | None = None,
    ) -> RunResult:
        """Play trials from ``plan`` until converged, the trial budget, an abort or a signal.

        ``forever`` keeps learning after convergence, until a signal, an abort or, when
        ``trials_requested``, ``max_trials``. ``plan_source`` and ``plan_from_trial`` say where
        ``plan`` came from (a resumed run's next plan need not be its learner's first). Every
        run ends through ``brake_and_hold`` (module docstring), also when an exception leaves
        it, so the caller disables motors that are at rest.
        """
        self.plan_source, self.plan_from_trial = plan_source, plan_from_trial
        try:
            return self._run_trials(plan, first_trial, max_trials, trials_requested, forever)
        finally:
            self._end_of_run()

    def _run_trials(
        self,
        plan: Plan,
        first_trial: int,
        max_trials: int | None,
        trials_requested: bool,
        forever: bool,
    ) -> RunResult:
        limit = max_trials if max_trials is not None else self.config.learning.max_trials
        summaries: deque[dict] = deque(maxlen=KEPT_SUMMARIES)
        converged = False
        trial = first_trial
        played = 0
        self._publish("idle")
        while (forever and max_trials is None) or played < limit:
            if self.stop:
                return self._stopped(summaries, converged, played)
            self._publish("resetting")
            self._trial = trial
            if self.logger is not None:
                self.logger.frames_for_trial(trial)  # the raw CAN frames, if recorded
            failure = self.reset()
            if failure is not None or self.stop:
                self._log_stop("reset", self.brake_and_hold(failure or "stopped"))
            if self.stop:
                return self._stopped(summaries, converged, played)
            if failure is not None:
                failure = f"trial {trial} reset: {failure}"
                self._record_fault("reset", failure)
                self._publish("aborted", {"aborted": True, "abort_reason": failure})
                return RunResult(EXIT_SAFETY, played, False, summaries, failure)
            record, summary = self.play_trial(plan, trial)
            summaries.append(summary)
            played += 1
            self.on_trial(summary)
            if record.aborted:
                self._record_fault("trial", record.abort_reason or "aborted")
                self._publish("aborted", summary)
                return RunResult(EXIT_SAFETY, played, False, summaries, record.abort_reason)
            if record.interrupted or self.stop:
                return self._stopped(summaries, converged, played)
            converged = summary["converged"]
            if converged and not forever:
                self._publish("converged", summary)
                return RunResult(EXIT_OK, played, True, summaries)
            if not (forever and max_trials is None) and played >= limit:
                break  # no next trial: nothing to decide, nothing to log about it
            self._publish("learning", summary)
            decision = self.guard.decide(trial, record)
            if decision.event is not None:
                self._learning_event(trial + 1, decision, summary)
            if decision.plan is None:
                reason = decision.reason or "learning diverged"
                self._trial = trial + 1
                self._record_fault("learning", reason)
                self._publish("aborted", {**summary, "aborted": True, "abort_reason": reason})
                return RunResult(EXIT_SAFETY, played, converged, summaries, reason)
            plan = decision.plan
            self.plan_source, self.plan_from_trial = decision.source, decision.from_trial
            trial += 1
        code = EXIT_OK if trials_requested else EXIT_NOT_CONVERGED
        self._publish("stopped", summaries[-1] if summaries else None)
        return RunResult(code, played, converged, summaries, "trial limit reached")

    def _learning_event(self, trial: int, decision: Decision, summary: dict) -> None:
        """A rollback, a fallback or a refusal: said, kept in run.json, published with the
        last trial's ``summary``."""
        event = {
            "trial": trial,
            "event": decision.event,
            "plan_from_trial": decision.from_trial,
            "reason": decision.reason,
            "violation": None if decision.violation is None else decision.violation.to_dict(),
        }
        if decision.event != "stop":  # a stop is said by the run's own fault path
            self.on_notice(f"trial {trial}: {decision.event}: {decision.reason}")
        if self.logger is not None:
            self.logger.record_learning_event(event)
        if self.status is not None:
            self.status.publish_state("learning", {**summary, "learning_event": event})
            # Once: the status repeats its last summary in every later message.
            self.status.publish_state("learning", summary)

    def _stopped(self, summaries: deque[dict], converged: bool, played: int) -> RunResult:
        stop = self.stop
        last = summaries[-1] if summaries else None
        if stop.fault:
            self._record_fault("run", stop.reason or "fault")
            self._publish("aborted", last)
            return RunResult(EXIT_SAFETY, played, False, summaries, stop.reason)
        self._publish("stopped", last)
        return RunResult(EXIT_INTERRUPTED, played, converged, summaries, stop.reason)

    def _record_fault(self, phase: str, reason: str) -> None:
        if self.logger is not None:
            problem = self.logger.record_fault(self._trial, phase, reason)
            if problem:
                self.on_notice(problem)

    def _end_of_run(self) -> None:
        """The last stop of every run: at rest before the caller disables the motors."""
        why = f"end of run: {self.stop.reason}" if self.stop else "end of run"
        try:
            brake = self.brake_and_hold(why)
        except Exception as exc:  # noqa: BLE001 - must not hide how the run itself ended
            self.on_notice(f"the end-of-run brake failed: {type(exc).__name__}: {exc}")
            return
        self._log_stop("end", brake)
