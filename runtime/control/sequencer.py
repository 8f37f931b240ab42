"""The trial sequencer: reset, settle, play, log, learn, repeat until converged.

One trial::

    resetting: a ruckig move from wherever the arm is back to the start state xi0
               (within the reset velocity, acceleration and jerk limits), then a settle hold
               (``runtime.control.settle``)
    running:   the loop plays the plan; the log writer and status read the record behind it
    learning:  the guard and the learner decide the next plan from the record (never from an
               aborted one)

A safety abort ends the run: the arm is braked to rest (``runtime.control.stop``), held, the
trial is logged with its reason and the run exits 3. A signal stops the trial in progress the
same way and exits 130. Every run ends through the stop, converged or not, so ``disable()``
always finds the arm at rest.
"""

from __future__ import annotations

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
from runtime.config import RunConfig
from runtime.control.loop import Loop, StopFlag
from runtime.control.player import Player
from runtime.control.safety import SafetyMonitor
from runtime.control.settle import Settle
from runtime.control.stop import Brake, Stop
from runtime.errors import (
    EXIT_INTERRUPTED,
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    EXIT_SAFETY,
)
from runtime.learning import Learner
from runtime.learning.guard import Decision, LearningGuard, PlanSource, make_guard, saturated_ticks
from runtime.logs.writer import LogWriterError
from runtime.trial import DesiredPath, Plan, Record, TrialSummary

if TYPE_CHECKING:
    from runtime.logs.writer import RunLogger
    from runtime.status.publisher import StatusPublisher

KEPT_SUMMARIES = 100
"""Trial summaries a run keeps (the last ones): a daemon's memory must not grow per trial."""


@dataclass
class RunResult:
    """How a run ended: its exit code, trials played, the last summaries, and why."""

    exit_code: int
    trials: int
    converged: bool
    summaries: Sequence[TrialSummary] = field(default_factory=list)  # the last ones, as a list
    reason: str | None = None

    def __post_init__(self) -> None:
        self.summaries = list(self.summaries)[-KEPT_SUMMARIES:]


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
        on_trial: Callable[[TrialSummary], None] | None = None,
        on_notice: Callable[[str], None] | None = None,
        guard: LearningGuard | None = None,
    ) -> None:
        self.config = config
        self.driver = driver
        self.learner = learner
        self.desired = desired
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
        self.player = Player(config, driver, loop, self._notice)
        self.settle = Settle(config, self.player, desired.start, self.reset_safety)
        self.stopper = Stop(config, self.player, self.settle)
        self._trial = 0  # the trial being played or last played (for the run's fault log)
        # The learner behind its guards; a resumed run passes the one that decided its plan.
        self.guard = guard or make_guard(config, learner, desired, driver.joint_names)
        # Where the plan being played came from (its trial summary says so).
        self.plan_source: PlanSource = "first"
        self.plan_from_trial: int | None = None
        self.plan_from_run: str | None = None  # a carried plan's earlier run

    @property
    def loop(self) -> Loop:
        return self.player.loop

    @loop.setter
    def loop(self, loop: Loop) -> None:
        self.player.loop = loop

    @property
    def stop(self) -> StopFlag:
        return self.loop.stop

    @property
    def state(self) -> JointState:
        """The arrays the driver's latest measurement is read into."""
        return self.player.state

    def _notice(self, text: str) -> None:
        self.on_notice(text)

    @functools.cached_property
    def _tool_error(self) -> Callable[[np.ndarray], float]:
        """A Cartesian task's tool path error of a trial, mm (runtime.paths.cartesian)."""
        from runtime.paths.cartesian import ToolPathError

        return ToolPathError(self.config, self.desired)

    def _publish(
        self, state: str, summary: TrialSummary | None = None, **fields: object
    ) -> None:
        if self.status is not None:
            self.status.publish_state(state, summary, **fields)

    # -- the phases that move the arm between trials ----------------------------------------

    def reset(self) -> str | None:
        """Move to the start state and settle there (``Settle.reset``). None on success, else
        why it failed."""
        return self.settle.reset()

    def brake_and_hold(self, why: str = "stop") -> Brake:
        """Bring the arm to rest and hold it there (``Stop.brake_and_hold``); its record."""
        return self.stopper.brake_and_hold(why)

    def _log_stop(self, phase: str, brake: Brake) -> None:
        """The stop goes to ``run.json``; a release that was not at rest is said at once."""
        if not brake.at_rest or brake.damped:
            self.on_notice(brake.describe())
        if self.logger is not None:
            problem = self.logger.record_stop(self._trial, phase, brake)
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
            **({} if self.plan_from_run is None else {"plan_from_run": self.plan_from_run}),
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
            **({} if self.plan_from_run is None else {"plan_from_run": self.plan_from_run}),
            "saturated": any(saturated),
            "saturated_ticks": saturated,
            "peak_feedforward": np.abs(plan.tau_ff).max(axis=0).tolist(),
            "reference_drift": np.abs(plan.q_ref - self.desired.q).max(axis=0).tolist(),
            "best_trial": watch.best_trial,
            "worse_trials": watch.worse,
            "error_ratio": ratio,
        }


    def play_trial(self, plan: Plan, trial: int) -> tuple[Record, TrialSummary]:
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
            self.player.play(record, safety=self.safety)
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
        summary = dataclasses.replace(typed, **self._learning_fields(record))
        if self.logger is not None:
            try:
                self.logger.end_trial(record, summary, brake=brake)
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
        plan_from_run: str | None = None,
    ) -> RunResult:
        """Play trials from ``plan`` until converged, the trial budget, an abort or a signal.

        ``forever`` keeps learning after convergence, until a signal, an abort or, when
        ``trials_requested``, ``max_trials``. ``plan_source``, ``plan_from_trial`` and
        ``plan_from_run`` say where ``plan`` came from (a resumed run's next plan need not be its
        learner's first; a carried plan is an earlier run's). Every
        run ends through ``brake_and_hold`` (module docstring), also when an exception leaves
        it, so the caller disables motors that are at rest.
        """
        self.plan_source, self.plan_from_trial = plan_source, plan_from_trial
        self.plan_from_run = plan_from_run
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
        summaries: deque[TrialSummary] = deque(maxlen=KEPT_SUMMARIES)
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
                self._publish("aborted", aborted=True, abort_reason=failure)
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
            converged = summary.converged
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
                self._publish("aborted", summary, aborted=True, abort_reason=reason)
                return RunResult(EXIT_SAFETY, played, converged, summaries, reason)
            plan = decision.plan
            self.plan_source, self.plan_from_trial = decision.source, decision.from_trial
            self.plan_from_run = decision.from_run
            trial += 1
        code = EXIT_OK if trials_requested else EXIT_NOT_CONVERGED
        self._publish("stopped", summaries[-1] if summaries else None)
        return RunResult(code, played, converged, summaries, "trial limit reached")

    def _learning_event(self, trial: int, decision: Decision, summary: TrialSummary) -> None:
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
            # In this message only: the status repeats the summary, not the event, after it.
            self.status.publish_state("learning", summary, learning_event=event)

    def _stopped(
        self, summaries: deque[TrialSummary], converged: bool, played: int
    ) -> RunResult:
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
