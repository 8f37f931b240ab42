"""The trial sequencer: reset, settle, play, log, learn, repeat until converged, for one task
or a cycle of tasks played in turn, each with its own learner (``runtime.control.cycle``).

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
always finds the arm at rest; a run whose last stop could not bring it to rest (a joint lost to
a fault still moving, or not measured, at the time bound) says so in its reason and exits 3.

A trial that ends early ends the run: its stop, and then the run's last stop, are played while
the trial's file is still open, so the file records both tick by tick through to the last tick
before the motors are released (``runtime.trial.StopRecord``).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from drivers.base import Driver, JointState
from runtime.arm.models import ArmModel, full_model
from runtime.config import PLAIN_TASK, RunConfig
from runtime.control.cycle import Cycle, TaskRun, continues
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
from runtime.trial import REST_WINDOW_S, DesiredPath, Plan, Record, StopRecord, TrialSummary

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
    convergence: dict = field(default_factory=dict)  # converged_at, trials_outside_since
    release: Brake | None = None  # the run's last stop, before the motors were let go

    def __post_init__(self) -> None:
        self.summaries = list(self.summaries)[-KEPT_SUMMARIES:]


def trial_metadata(
    config: RunConfig, run_id: str, trial: int, plan_source: str = "first",
    plan_from_trial: int | None = None, plan_from_run: str | None = None,
    task: str = PLAIN_TASK, task_trial: int | None = None, hold_bias: np.ndarray | None = None,
) -> dict[str, str]:
    """A trial file's ``malc.trial`` metadata: the task it played (and its index among that
    task's own trials, ``trial`` for a plain ``[task]``), the learning parameters it was played
    under, where its plan came from (``--resume`` checks a logged run against them), and the
    settle's hold torque at its start (``hold_bias``, N m as JSON: what a carried or resumed
    task's settle starts from)."""
    lc = config.learning
    return {
        "trial": str(trial),
        "task": task,
        "task_trial": str(trial if task_trial is None else task_trial),
        "law": lc.law,
        "s": repr(lc.s),
        "kp": repr(lc.kp),
        "kd": repr(lc.kd),
        "gamma_p": repr(lc.gamma_p),
        "gamma_d": repr(lc.gamma_d),
        "filter_hz": repr(lc.filter_hz),
        "tolerance_rad": repr(lc.tolerance),
        "model": config.model.kind,
        "model_parameters": repr(
            {"m1": config.model.m1, "m2": config.model.m2, "l": config.model.l}
        ),
        "rate_hz": repr(config.loop.rate_hz),
        "run_id": run_id,
        "plan_source": plan_source,
        "plan_from_trial": repr(plan_from_trial),
        **({} if plan_from_run is None else {"plan_from_run": plan_from_run}),
        **({} if hold_bias is None else {"hold_bias": orjson.dumps(hold_bias.tolist()).decode()}),
    }



def run_convergence(tasks: dict[str, TaskRun]) -> dict[str, Any]:
    """The run's convergence from its tasks' (``LearningWatch.convergence``): the trial by which
    every task had first converged (None while one has not) and the trials since that fell
    outside the tolerance, in all tasks; a cycle's also per task (``tasks``)."""
    each = {name: task.guard.watch.convergence() for name, task in tasks.items()}
    at = [c["converged_at"] for c in each.values()]
    run: dict[str, Any] = {
        "converged_at": None if None in at else max(a for a in at if a is not None),
        "trials_outside_since": sum(c["trials_outside_since"] or 0 for c in each.values()),
    }
    if len(each) > 1:
        run["tasks"] = each
    return run

class Sequencer:
    """Runs the trials of a cycle of tasks (one task, or several in turn: ``runtime.control.
    cycle``) on one driver, each task with its own learner.

    A single task is given as ``learner`` and ``desired`` (and ``guard``); a cycle as ``tasks``,
    one ``TaskRun`` per task of ``config.cycle_order``. ``logger`` and ``status`` follow
    ``runtime.logs.RunLogger`` and ``runtime.status.StatusPublisher``; ``on_trial`` receives
    every trial's summary (progress output). The driver must be open and enabled.
    """

    def __init__(
        self,
        config: RunConfig,
        driver: Driver,
        learner: Learner | None = None,
        desired: DesiredPath | None = None,
        *,
        loop: Loop,
        run_id: str,
        logger: RunLogger | None = None,
        status: StatusPublisher | None = None,
        on_trial: Callable[[TrialSummary], None] | None = None,
        on_notice: Callable[[str], None] | None = None,
        guard: LearningGuard | None = None,
        model: ArmModel | None = None,
        tasks: Sequence[TaskRun] | None = None,
    ) -> None:
        self.config = config
        self.driver = driver
        self.run_id = run_id
        self.logger = logger
        self.status = status
        self.on_trial = on_trial or (lambda summary: None)
        self.on_notice = on_notice or (lambda text: print(f"malc: {text}", file=sys.stderr))
        self.stops: list[Brake] = []  # every stop of this run so far, in order (how it went)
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
        if tasks is None:
            if learner is None or desired is None:
                raise ValueError("Sequencer: a learner and a desired path, or tasks")
            name = config.cycle_order[0]
            # The learner behind its guards; a resumed run passes the one that decided its plan.
            tasks = [TaskRun(name, config, desired, learner,
                             guard or make_guard(config, learner, desired, driver.joint_names))]
        self.tasks = {task.name: task for task in tasks}
        self.cycle = Cycle(config.cycle_order if len(self.tasks) > 1 else list(self.tasks))
        missing = [name for name in self.cycle.order if name not in self.tasks]
        if missing:
            raise ValueError(f"Sequencer: no TaskRun for task {missing[0]!r} of the cycle")
        # The arm with every term, built once (a URDF model is a PyBullet client of its own),
        # for every task's settle and the stops.
        self.model = model if model is not None else full_model(config)
        for task in self.tasks.values():
            # Each task settles at its own start, its hold's integrator its own.
            task.settle = Settle(task.config, self.player, task.desired.start, self.reset_safety,
                                 self.model)
            if task.hold_bias is not None:  # what an earlier run's settle had learned there
                task.settle.hold_bias = task.hold_bias.copy()
        self.current = self.tasks[self.cycle.order[0]]  # the task played or to be played
        self.stopper = Stop(config, self.player, self.settle)
        self._trial = 0  # the trial being played or last played (for the run's fault log)
        self._last_stop: Brake | None = None  # the run's last stop, once it has been played

    # The task being played (or to be played first): what one task's callers knew as the
    # sequencer's own.
    @property
    def learner(self) -> Learner:
        return self.current.learner

    @property
    def desired(self) -> DesiredPath:
        return self.current.desired

    @property
    def guard(self) -> LearningGuard:
        return self.current.guard

    @property
    def settle(self) -> Settle:
        assert self.current.settle is not None
        return self.current.settle

    @property
    def plan_source(self) -> PlanSource:
        """Where the plan being played came from (its trial summary says so)."""
        return self.current.source

    @property
    def plan_from_trial(self) -> int | None:
        return self.current.from_trial

    @property
    def plan_gain(self) -> list[float] | None:
        """The learning gain the plan being played was learned with, per joint."""
        return self.current.gain

    @property
    def plan_from_run(self) -> str | None:
        """A carried plan's earlier run."""
        return self.current.from_run

    def _switch(self, trial: int) -> TaskRun:
        """Make the task trial ``trial`` plays the current one: its settle, its stop's hold."""
        self.current = self.tasks[self.cycle.task_of(trial)]
        self.stopper.settle = self.settle
        return self.current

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
    def last_stop(self) -> Brake | None:
        """The run's last stop, once played: how the arm was when the motors were let go."""
        return self._last_stop

    @property
    def state(self) -> JointState:
        """The arrays the driver's latest measurement is read into."""
        return self.player.state

    def _notice(self, text: str) -> None:
        self.on_notice(text)

    @property
    def _tool_error(self) -> Callable[[np.ndarray], float]:
        """A Cartesian task's tool path error of a trial, mm (runtime.paths.cartesian), made
        once per task."""
        task = self.current
        if task.tool_error is None:
            from runtime.paths.cartesian import ToolPathError

            task.tool_error = ToolPathError(task.config, task.desired)
        return task.tool_error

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

    def _reset_after(self, previous: TaskRun | None) -> str | None:
        """The reset before the current task's trial: where the task before it ended at this
        one's start, no move, only the settle there (``runtime.control.cycle.continues``)."""
        within = math.radians(self.config.reset.settle_deg)
        if previous is not None and continues(previous, self.current, within):
            return self.settle.settle(np.asarray(self.config.reset.kp, float))
        return self.reset()

    def brake_and_hold(
        self, why: str = "stop", *, record: StopRecord | None = None, kind: int = 0
    ) -> Brake:
        """Bring the arm to rest and hold it there (``Stop.brake_and_hold``: its ticks into
        ``record``, as stop ``kind``); its account."""
        return self.stopper.brake_and_hold(why, record=record, kind=kind)

    def _log_stop(self, phase: str, brake: Brake) -> None:
        """The stop goes to ``run.json``; a release that was not at rest is said at once."""
        self.stops.append(brake)
        if not brake.at_rest or brake.damped:
            self.on_notice(brake.describe())
        if self.logger is not None:
            problem = self.logger.record_stop(self._trial, phase, brake)
            if problem:
                self.on_notice(problem)

    # -- trials ----------------------------------------------------------------------------

    def _learning_fields(self, record: Record) -> dict:
        """The trial summary's account of the plan and of the learning trend
        (runtime.learning.guard)."""
        plan, watch = record.plan, self.guard.watch
        ticks = record.ticks_done
        saturated = saturated_ticks(record.tau, self.driver.limits.torque, ticks)
        ratio = watch.error_ratio() if record.complete else None
        return {
            "task": self.current.name,
            "task_trial": self.cycle.task_trial(self._trial),
            "plan_source": self.plan_source,
            "plan_from_trial": self.plan_from_trial,
            "learning_gain": self.plan_gain,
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
            metadata = trial_metadata(self.config, self.run_id, trial, self.plan_source,
                                      self.plan_from_trial, self.plan_from_run,
                                      self.current.name, self.cycle.task_trial(trial),
                                      self.settle.hold_bias)
            record = self.logger.begin_trial(trial, plan, self.desired, metadata)
        else:
            record = Record.allocate(plan, self.desired)
        # The telemetry names the trial by its index in the run and its task (the plan's own
        # index is its learner's).
        record.extra.update(trial=trial, task=self.current.name)
        self._publish("running")
        if self.status is not None:
            self.status.start_telemetry(record)
        try:
            self.player.play(record, safety=self.safety)
        finally:
            if self.status is not None:
                self.status.stop_telemetry()
        brake = release = None
        tape = self.logger.stop_record if self.logger is not None else None
        if not record.complete:
            # Brake before anything else (the log can be finished once the arm is at rest).
            brake = self.brake_and_hold(record.abort_reason or "stopped", record=tape)
            self._log_stop("trial", brake)
            # The trial ends the run: the run's last stop follows, into the same file. The time
            # bound is the incident's: after a stop that used it up, one window more.
            release = self._end_of_run(tape, None if brake.at_rest else REST_WINDOW_S)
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
        if self.current.config.task.kind == "cartesian":
            typed.tool_error_mm = self._tool_error(record.q[: record.ticks_done])
        self.guard.observe(trial, record)
        summary = dataclasses.replace(typed, **self._learning_fields(record))
        if self.logger is not None:
            try:
                self.logger.end_trial(record, summary, brake=brake, release=release)
            except LogWriterError as exc:
                # The trial's file is lost or incomplete: the run stops here, through the brake.
                self.stop.set(str(exc), fault=True)
        return record, summary

    def run(
        self,
        plan: Plan | None = None,
        *,
        first_trial: int = 0,
        max_trials: int | None = None,
        trials_requested: bool = False,
        forever: bool = False,
        plan_source: PlanSource = "first",
        plan_from_trial: int | None = None,
        plan_from_run: str | None = None,
    ) -> RunResult:
        """Play trials until every task has converged, the trial budget, an abort or a signal.

        ``plan`` is the first plan of the task trial ``first_trial`` plays (the only task, for
        one), and ``plan_source``, ``plan_from_trial`` and ``plan_from_run`` say where it came
        from (a resumed run's next plan need not be its learner's first; a carried plan is an
        earlier run's); the other tasks' first plans are their ``TaskRun``'s (``take``).
        ``max_trials`` is each task's budget of trials (``learning.max_trials``): with a cycle of
        three tasks, ``max_trials`` cycles. ``forever`` keeps learning after convergence, until
        a signal, an abort or, when ``trials_requested``, ``max_trials``. Every run ends through
        ``brake_and_hold`` (module docstring), also when an exception leaves it, so the caller
        disables motors that are at rest.
        """
        if plan is not None:
            self.tasks[self.cycle.task_of(first_trial)].take(
                Decision(plan, plan_source, plan_from_trial, from_run=plan_from_run))
        unplanned = [task.name for task in self.tasks.values() if task.plan is None]
        if unplanned:
            raise ValueError(f"Sequencer.run: no first plan for task {unplanned[0]!r}")
        self._switch(first_trial)
        self._last_stop = None
        for text in self.stopper.notices():
            self.on_notice(text)
        try:
            result = self._run_trials(first_trial, max_trials, trials_requested, forever)
        except BaseException:
            self._end_of_run()
            raise
        result = self._released(result, self._end_of_run())
        result.convergence = run_convergence(self.tasks)
        # The run's verdict, not its last trial's: a run that learned on past convergence
        # (--forever) has converged only if no trial since fell outside the tolerance.
        result.converged = result.converged and not result.convergence["trials_outside_since"]
        if self.logger is not None:
            self.logger.record_convergence({"converged": result.converged,
                                            **result.convergence})
        return result

    def _released(self, result: RunResult, last: Brake | None) -> RunResult:
        """``result`` with how the arm was let go: a release not at rest, or a driver fault
        during the last stop, is a fault (exit 3) whatever ended the run, its reason saying
        which fault, which joints moved how fast, or were not measured (also in ``run.json``'s
        faults)."""
        result.release = last
        problems = [] if last is None else [last.release_problem()]
        if last is not None and last.fault and last.fault not in (result.reason or ""):
            # A driver fault in the last stop (a motor gone silent while it held the arm) is
            # the run's fault, whether or not the arm was at rest when it came.
            problems.insert(0, f"end of run: {last.fault}")
        problem = "; ".join(p for p in problems if p)
        if not problem:
            return result
        reason = f"{result.reason}; {problem}" if result.reason else problem
        self._record_fault("end", problem)
        if result.exit_code != EXIT_SAFETY:
            self._publish("aborted", result.summaries[-1] if result.summaries else None,
                          aborted=True, abort_reason=reason)
        return RunResult(EXIT_SAFETY, result.trials, result.converged, result.summaries, reason,
                         release=last)

    def _run_trials(
        self,
        first_trial: int,
        max_trials: int | None,
        trials_requested: bool,
        forever: bool,
    ) -> RunResult:
        """The trial policy, the same for every task: reset (to the task's start), play, learn
        the task's next plan; the cycle's next task each time (``runtime.control.cycle``)."""
        limit = max_trials if max_trials is not None else self.config.learning.max_trials
        unlimited = forever and max_trials is None
        summaries: deque[TrialSummary] = deque(maxlen=KEPT_SUMMARIES)
        converged = False  # every task's last trial converged
        trial = first_trial
        played = 0
        previous: TaskRun | None = None  # the task of the trial before, in this run
        self._publish("idle")
        while True:
            task = self._switch(trial)
            if not unlimited and task.played >= limit:
                break  # the task's budget is spent: the run ends at its turn
            if self.stop:
                return self._stopped(summaries, converged, played)
            self._publish("resetting")
            self._trial = trial
            if self.logger is not None:
                self.logger.frames_for_trial(trial)  # the raw CAN frames, if recorded
            failure = self._reset_after(previous)
            if failure is not None or self.stop:
                self._log_stop("reset", self.brake_and_hold(failure or "stopped"))
            if self.stop:
                return self._stopped(summaries, converged, played)
            if failure is not None:
                failure = f"trial {trial} reset: {failure}"
                self._record_fault("reset", failure)
                self._publish("aborted", aborted=True, abort_reason=failure)
                return RunResult(EXIT_SAFETY, played, False, summaries, failure)
            assert task.plan is not None
            record, summary = self.play_trial(task.plan, trial)
            summaries.append(summary)
            played += 1
            task.played += 1
            previous = task
            self.on_trial(summary)
            if record.aborted:
                self._record_fault("trial", record.abort_reason or "aborted")
                self._publish("aborted", summary)
                return RunResult(EXIT_SAFETY, played, False, summaries, record.abort_reason)
            if record.interrupted or self.stop:
                return self._stopped(summaries, converged, played)
            task.converged = summary.converged
            converged = all(t.converged for t in self.tasks.values())
            if converged and not forever:
                self._publish("converged", summary)
                return RunResult(EXIT_OK, played, True, summaries)
            following = self.tasks[self.cycle.task_of(trial + 1)]
            if not unlimited and following.played >= limit:
                break  # no next trial: nothing to decide, nothing to log about it
            if not unlimited and task.played >= limit:
                trial += 1  # this task plays no more: its next plan would never be played
                continue
            self._publish("learning", summary)
            next_trial = self.cycle.next_trial_of(trial)
            decision = task.guard.decide(trial, record, next_trial)
            if decision.event is not None:
                self._learning_event(next_trial, decision, summary)
            if decision.plan is None:
                reason = decision.reason or "learning diverged"
                self._trial = next_trial
                self._record_fault("learning", reason)
                self._publish("aborted", summary, aborted=True, abort_reason=reason)
                return RunResult(EXIT_SAFETY, played, converged, summaries, reason)
            task.take(decision)
            trial += 1
        code = EXIT_OK if trials_requested else EXIT_NOT_CONVERGED
        self._publish("stopped", summaries[-1] if summaries else None)
        return RunResult(code, played, converged, summaries, "trial limit reached")

    def _learning_event(self, trial: int, decision: Decision, summary: TrialSummary) -> None:
        """A rollback, a fallback or a refusal: said, kept in run.json, published with the
        last trial's ``summary``."""
        event = {
            "trial": trial,
            "task": self.current.name,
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

    def _end_of_run(
        self, record: StopRecord | None = None, hold_s: float | None = None
    ) -> Brake | None:
        """The last stop of every run, once: at rest before the caller disables the motors (its
        ticks into ``record``, a trial file's, when the trial ended the run; its hold bounded
        by ``hold_s``); its account, or None if it failed."""
        if self._last_stop is not None:
            return self._last_stop
        why = f"end of run: {self.stop.reason}" if self.stop else "end of run"
        try:
            brake = self.stopper.brake_and_hold(why, record=record, kind=1, hold_s=hold_s)
        except Exception as exc:  # noqa: BLE001 - must not hide how the run itself ended
            self.on_notice(f"the end-of-run brake failed: {type(exc).__name__}: {exc}")
            return None
        self._log_stop("end", brake)
        self._last_stop = brake
        return brake
