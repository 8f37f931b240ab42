"""Guards on what learning makes: every plan checked before it is played, and a watch on the trend.

The learning law is bounded by construction (``runtime/learning/LEARNING.md``, "Bounded for ever"),
but a plant far from its model, a saturating motor or a task at the edge of the limits can still
make a plan that should not be played. Two guards sit between the law and the loop:

- ``PlanBounds``: before a plan is played (the first one included) its feedforward is checked
  against the torque limit, its reference against the position window and the speed limit, and
  its distance from the desired path against ``learning.max_drift_deg``. A plan that violates
  one is never played: ``check`` returns the violation (joint, tick, value, limit) and the
  sequencer either stops the run (exit 3) or plays the best plan seen so far
  (``learning.on_divergence``).
- ``LearningWatch``: after every trial, the best trial so far (the complete trial with the
  smallest worst-joint error) and its plan, and how many trials in a row were *worse*: outside
  the tolerance and more than ``WORSE_FACTOR`` times the best trial's error. After
  ``learning.rollback_after`` worse trials the next plan is the best plan again. While every
  joint's error is within ``learning.deadband`` of the tolerance (a fraction; 0 = off) the plan
  is kept as it is.
- ``JointWatch``: each joint's own trend. A joint whose error keeps growing while the law learns
  gets its learning gain halved and the best plan is played; a joint whose error has stopped
  falling learns with a falling gain (``learning.settled_gain``), so that its plan averages the
  sensor noise of the last trials rather than learning each one's.
- A refused plan falls back to the best plan ``learning.fallback_limit`` times in a row, then
  the refused joint's gain is lowered, and if no gain down to 1/16 makes a plan that passes,
  the run stops.
- The best plan played again (a rollback, a fallback) is a measurement: when it misses by
  more than the best trial did (outside the tolerance and over ``WORSE_FACTOR`` times), the
  plant has changed since, not the law; that trial becomes the best and learning goes on
  from it (``LearningGuard.observe``).

The guard is pure: the same trials give the same decisions and the same gains, so
``malc replay --verify`` and ``malc run --resume`` reach the same plans as the run did.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from runtime.learning.laws import Learner
from runtime.trial import DesiredPath, Plan, Record

if TYPE_CHECKING:
    from runtime.config import RunConfig

WORSE_FACTOR = 2.0
"""A trial is worse when its error is more than this many times the best trial's (and outside
the tolerance): a margin over the trial-to-trial spread of a converged run, which the start state
sets (within ``reset.settle_deg``)."""

LOWER_FACTOR = 0.5
"""What a joint's learning gain is multiplied by when the guard lowers it (refused plans)."""
LOWEST_GAIN = 1.0 / 16.0
"""The smallest fraction of a joint's configured learning gain the guard lowers it to: a plan
still refused below it stops the run (exit 3) rather than falling back for ever."""

STALL_RATIO = 0.9
"""A joint's error has stopped falling when a trial's is more than this fraction of the one
before (a converging law shrinks it to 0.3-0.5 per trial on the stiff packaged arms, to 0.82 in
the paper's pure feedforward)."""
GROWING_TRIALS = 3
"""A joint diverges when its error grew in this many trials in a row to over ``WORSE_FACTOR``
times its best and over ``DIVERGING_FRACTION`` of the tolerance: the trend of a learning map
that amplifies, which the noise of a converged joint does not make (its gain has fallen and its
plan no longer chases the noise)."""
DIVERGING_FRACTION = 0.2
"""Below this fraction of the tolerance a joint's growing error is not divergence to answer:
errors of 1e-4 degrees (a converged 7-joint arm's wrist) double and halve from trial to trial
at the rounding of the start state."""

PlanSource = Literal["first", "learned", "kept", "rollback", "fallback", "carried"]
"""Where a trial's plan came from: the learner's first plan, the update of a played trial, the
same plan kept (deadband), the best plan after a run of worse trials (rollback), the best plan
in place of a refused one (fallback), or the best plan of an earlier run, carried over
(``malc run --plans-from``, ``runtime.logs.plans``)."""


@dataclass(frozen=True)
class PlanViolation:
    """Where a plan leaves its bounds: the first offending sample."""

    trial: int
    joint: str
    tick: int
    time_s: float
    what: str
    value: float
    low: float
    high: float
    unit: str

    def __str__(self) -> str:
        return (
            f"learning diverged: the plan for trial {self.trial} has {self.joint} {self.what} "
            f"{self.value:.4g} {self.unit} at t = {self.time_s:.3f} s (tick {self.tick}), "
            f"outside [{self.low:.4g}, {self.high:.4g}] {self.unit}"
        )

    def to_dict(self) -> dict[str, object]:
        return {
            "trial": self.trial, "joint": self.joint, "tick": self.tick, "time_s": self.time_s,
            "what": self.what, "value": self.value, "low": self.low, "high": self.high,
            "unit": self.unit,
        }


class PlanBounds:
    """The bounds every plan must keep (module docstring).

    Parameters
    ----------
    position_min, position_max, velocity, torque
        The arm's limits per joint: rad, rad, rad/s, N m.
    desired
        The task's desired path; the reference may be at most ``max_drift`` (rad) from it.
    joint_names
        Names for the messages, in joint order.

    The reference's position (window and drift) is checked on the joints whose plan has a
    stiffness ``kp``, its velocity on those with a damping ``kd``: on a joint with neither the
    motor applies no set-point, and the learned reference is only the trajectory the model is
    given to ask for the right torques (the paper's pure feedforward, where with Table I's model
    it runs about twice as far as the desired path); its feedforward is checked on every joint.
    """

    def __init__(
        self,
        position_min: Sequence[float],
        position_max: Sequence[float],
        velocity: Sequence[float],
        torque: Sequence[float],
        desired: DesiredPath,
        max_drift: float,
        joint_names: Sequence[str],
    ) -> None:
        self.position_min = np.asarray(position_min, dtype=float)
        self.position_max = np.asarray(position_max, dtype=float)
        self.velocity = np.asarray(velocity, dtype=float)
        self.torque = np.asarray(torque, dtype=float)
        self.desired = desired
        self.max_drift = float(max_drift)
        self.joint_names = list(joint_names)

    def check(self, plan: Plan, trial: int) -> PlanViolation | None:
        """The first sample of ``plan`` (to be played as ``trial``) out of bounds, or None."""
        drift = plan.q_ref - self.desired.q
        every = np.ones(plan.joints, dtype=bool)
        stiff, damped = plan.kp != 0, plan.kd != 0
        checks = (
            ("feedforward torque", plan.tau_ff, -self.torque, self.torque, "N m", 1.0, every),
            ("reference position", plan.q_ref, self.position_min, self.position_max, "rad", 1.0,
             stiff),
            ("reference velocity", plan.qd_ref, -self.velocity, self.velocity, "rad/s", 1.0,
             damped),
            ("reference distance from the desired path", drift, -self.max_drift,
             self.max_drift, "deg", 180.0 / math.pi, stiff),
        )
        for what, values, low, high, unit, scale, applies in checks:
            bad = ~((values >= low) & (values <= high)) & applies  # a NaN fails both
            if bad.any():
                tick, joint = (int(x) for x in np.argwhere(bad)[0])
                return PlanViolation(
                    trial=trial,
                    joint=self.joint_names[joint],
                    tick=tick,
                    time_s=float(self.desired.t[tick]),
                    what=what,
                    value=float(values[tick, joint]) * scale,
                    low=float(np.broadcast_to(low, (values.shape[1],))[joint]) * scale,
                    high=float(np.broadcast_to(high, (values.shape[1],))[joint]) * scale,
                    unit=unit,
                )
        return None


def saturated_ticks(tau: np.ndarray, torque_limit: np.ndarray, ticks: int) -> list[int]:
    """Per joint, the ticks of a trial whose applied torque sat at its limit (N m).

    Drivers clamp the torque they apply; one part in a thousand below the limit counts, for the
    rounding a driver's report carries (the MIT protocol's 12-bit torque among them).
    """
    applied = np.abs(tau[:ticks])
    return [int(x) for x in (applied >= 0.999 * np.asarray(torque_limit)).sum(axis=0)]


@dataclass
class Decision:
    """The next trial's plan, where it came from, and what happened on the way.

    ``plan`` is None when the run must stop: the learned plan was refused
    (``violation``) and ``on_divergence = "stop"``, there is no best plan to fall back to, or
    the fallback has run out (``learning.fallback_limit`` refused plans in a row at the
    lowest gain). ``event`` names what the run log and the status must record:
    ``"rollback"``, ``"fallback"``, ``"gain"`` (a joint's learning gain lowered) or ``"stop"``
    (None for an ordinary update). ``gain``: the fraction of the configured learning gain,
    per joint, the guard learns with from now on.
    """

    plan: Plan | None
    source: PlanSource
    from_trial: int | None
    violation: PlanViolation | JointDivergence | None = None
    event: str | None = None
    reason: str | None = None
    gain: list[float] | None = None
    from_run: str | None = None  # a carried plan's run (its run_id); ``from_trial`` is its trial


@dataclass(frozen=True)
class JointDivergence:
    """One joint's error growing trial after trial while the law learns: the guard's answer is
    on that joint (its learning gain halved) and the plan goes back to the best."""

    trial: int
    joint: str
    error: float  # rad, the trial's max |e| on the joint
    best: float  # rad, the joint's smallest so far
    growing: int  # trials in a row it grew
    gain: float  # the joint's learning gain from now on, a fraction of the configured one

    def __str__(self) -> str:
        return (f"{self.joint}'s error grew in {self.growing} trials in a row, to "
                f"{math.degrees(self.error):.4g} deg after trial {self.trial}, over "
                f"{WORSE_FACTOR:g} times its best ({math.degrees(self.best):.4g} deg)")

    def to_dict(self) -> dict[str, object]:
        return {"trial": self.trial, "joint": self.joint, "what": "joint error growing",
                "error_deg": math.degrees(self.error), "best_deg": math.degrees(self.best),
                "growing_trials": self.growing, "gain": self.gain}


class JointWatch:
    """Each joint's own trend: its best error, how many trials in a row it grew, and, once the
    run has converged, how many trials it has not fallen in since it was last outside the
    tolerance or over twice its best (``settled``), which the falling learning gain counts."""

    def __init__(self, joints: int, tolerance: float) -> None:
        self.tolerance = float(tolerance)
        self.best = np.full(joints, np.inf)
        self.last = np.full(joints, np.inf)
        self.growing = np.zeros(joints, dtype=int)
        self.settled = np.zeros(joints, dtype=int)
        self.converged = False

    def observe(self, errors: np.ndarray) -> None:
        """Take a complete trial's max |e| per joint (rad)."""
        errors = np.asarray(errors, dtype=float)
        grew = errors > self.last
        self.growing = np.where(grew, self.growing + 1, 0)
        # Until the run has converged (a trial within the tolerance on every joint) no joint's
        # gain falls: the falling gain is for converged runs and does not slow a run's way to
        # the tolerance. Outside the tolerance, or over twice its best (a disturbance to learn
        # again), a joint learns at its whole gain.
        self.converged = self.converged or bool(np.all(errors <= self.tolerance))
        stalled = self.converged & (errors > STALL_RATIO * self.last)
        away = (errors > self.tolerance) | (errors > WORSE_FACTOR * self.best)
        self.settled = np.where(away, 0, self.settled + stalled)
        self.best = np.minimum(self.best, errors)
        self.last = errors

    def diverging(self) -> np.ndarray:
        """The joints whose error grew ``GROWING_TRIALS`` in a row to over twice their best
        (and over ``DIVERGING_FRACTION`` of the tolerance)."""
        return ((self.growing >= GROWING_TRIALS) & (self.last > WORSE_FACTOR * self.best)
                & (self.last > DIVERGING_FRACTION * self.tolerance))


class LearningWatch:
    """The best trial so far and the run of worse trials since (module docstring).

    ``observe`` takes every complete trial in order, with the plan it played and its largest
    max |e| over the joints (rad).
    """

    def __init__(self, tolerance: float, rollback_after: int, deadband: float) -> None:
        self.tolerance = float(tolerance)
        self.rollback_after = int(rollback_after)
        self.deadband = float(deadband)
        self.best_trial: int | None = None
        self.best_error = math.inf
        self.best_plan: Plan | None = None
        self.worse = 0
        self.last_error = math.inf
        self.converged_at: int | None = None
        self.outside_since = 0

    def observe(self, trial: int, plan: Plan, worst_error: float) -> None:
        """Take complete trial ``trial``, played with ``plan``, into the watch."""
        self.last_error = worst_error
        if worst_error <= self.tolerance:
            if self.converged_at is None:
                self.converged_at = trial
        elif self.converged_at is not None:
            self.outside_since += 1
        if worst_error < self.best_error:
            self.best_trial, self.best_error, self.best_plan = trial, worst_error, plan
            self.worse = 0
        elif worst_error > max(self.tolerance, WORSE_FACTOR * self.best_error):
            self.worse += 1
        else:
            self.worse = 0

    @property
    def in_deadband(self) -> bool:
        """True when the last trial was within ``deadband`` times the tolerance on every joint."""
        return self.deadband > 0 and self.last_error <= self.deadband * self.tolerance

    @property
    def rollback_due(self) -> bool:
        return (
            self.rollback_after > 0
            and self.worse >= self.rollback_after
            and self.best_plan is not None
        )

    def error_ratio(self) -> float | None:
        """The last trial's error against the best trial's: the trend the summary carries."""
        if not (math.isfinite(self.best_error) and self.best_error > 0):
            return None
        return self.last_error / self.best_error

    def convergence(self) -> dict[str, int | None]:
        """When the run first converged, and how many complete trials since fell outside the
        tolerance (``malc run``'s last line and ``run.json``)."""
        return {"converged_at": self.converged_at, "trials_outside_since": self.outside_since}


class LearningGuard:
    """The learner behind its guards: what the next trial plays, decided the same way every time.

    ``on_divergence``: ``"fallback"`` plays the best plan in place of a refused one,
    ``"stop"`` ends the run (exit 3). The sequencer, ``malc replay --verify`` and
    ``malc run --resume`` all decide through this class, so their plans agree bit for bit.
    """

    def __init__(
        self,
        learner: Learner,
        bounds: PlanBounds,
        watch: LearningWatch,
        on_divergence: Literal["fallback", "stop"] = "fallback",
        fallback_limit: int = 3,
        settled_gain: float = 1.0,
    ) -> None:
        self.learner = learner
        self.bounds = bounds
        self.watch = watch
        self.on_divergence = on_divergence
        self.fallback_limit = int(fallback_limit)
        self.settled_gain = float(settled_gain)
        self.lowered = np.ones(learner.joints)  # by refused plans and diverging joints
        self.refused = 0  # learned plans refused in a row
        self.joints = JointWatch(learner.joints, watch.tolerance)
        # The next trial plays the best plan again (a rollback or a fallback): the gains as they
        # were before the decision, for when that trial shows the plant, not the law, changed.
        self._replaying: np.ndarray | None = None

    @property
    def gain(self) -> np.ndarray:
        """Per joint, the fraction of the configured learning gain the next update uses: what
        refusals and divergence lowered it to, times the falling gain of a settled joint,
        ``1 / (1 + m)`` after ``m`` trials in which its error did not fall, down to
        ``settled_gain``: the plan then averages the last trials' errors, sensor noise
        included, rather than learning each one whole."""
        falling = np.maximum(self.settled_gain, 1.0 / (1.0 + self.joints.settled))
        gain: np.ndarray = self.lowered * falling
        return gain

    def first(self) -> Decision:
        """Trial 0's plan: the learner's first, checked like every other."""
        plan = self.learner.first_plan()
        violation = self.bounds.check(plan, 0)
        if violation is not None:
            return Decision(None, "first", None, violation, "stop", str(violation))
        return Decision(plan, "first", None)

    def carried(self, plan: Plan, from_run: str, from_trial: int) -> Decision:
        """The first trial's plan taken from an earlier run (trial ``from_trial`` of run
        ``from_run``), checked like every other: refused, the run stops before anything moves."""
        violation = self.bounds.check(plan, 0)
        if violation is not None:
            return Decision(None, "carried", from_trial, violation, "stop", str(violation),
                            from_run=from_run)
        return Decision(plan, "carried", from_trial, from_run=from_run)

    def observe(self, trial: int, record: Record) -> None:
        """Take a played trial into the watch (only complete ones count).

        A trial that played the best plan again and is itself worse than the best trial (over
        the tolerance and over ``WORSE_FACTOR`` times its error) shows that the plan no longer
        gives what it gave: the plant has changed since (a load, a payload picked up, a warm
        motor), not the law. That trial becomes the best (its plan is the best plan, measured
        now), each joint's best is its error now, and a gain the guard lowered for the trend
        goes back to what it was: otherwise the guard plays a stale plan for ever while the
        error grows with the change (the iiwa with 1 kg and the soak's slow load: from 0.07
        degrees to 11 over 40 trials of rollbacks, never learning again).
        """
        replaying, self._replaying = self._replaying, None
        if not record.complete:
            return
        errors = record.max_error()
        worst = float(np.max(errors))
        watch = self.watch
        if replaying is not None and worst > max(watch.tolerance,
                                                 WORSE_FACTOR * watch.best_error):
            watch.best_trial, watch.best_error, watch.best_plan = trial, worst, record.plan
            watch.worse = 0
            self.joints.best = np.asarray(errors, dtype=float).copy()
            self.joints.growing[:] = 0
            self.lowered = replaying
        watch.observe(trial, record.plan, worst)
        self.joints.observe(errors)

    def decide(self, trial: int, record: Record, next_trial: int | None = None) -> Decision:
        """The plan for trial ``next_trial`` (``trial + 1``: in a cycle of tasks the task's
        next trial), after the complete trial ``trial`` (``record``)."""
        following = trial + 1 if next_trial is None else next_trial
        watch = self.watch
        diverging = np.flatnonzero(self.joints.diverging())
        if diverging.size and watch.best_plan is not None:
            return self._answer_divergence(trial, diverging, following)
        if watch.rollback_due:
            assert watch.best_plan is not None
            self._replaying = self.lowered.copy()
            decision = Decision(
                watch.best_plan, "rollback", watch.best_trial, event="rollback",
                reason=(f"{watch.worse} trials in a row worse than twice trial "
                        f"{watch.best_trial}'s error: back to its plan"),
            )
            watch.worse = 0
            return decision
        if watch.in_deadband:
            return Decision(record.plan, "kept", trial)
        plan = self.learner.update(record, self.gain)
        violation = self.bounds.check(plan, following)
        if violation is None:
            self.refused = 0
            return Decision(plan, "learned", trial, gain=self.gain.tolist())
        if self.on_divergence == "stop" or watch.best_plan is None:
            return Decision(None, "learned", trial, violation, "stop", str(violation))
        return self._fall_back(trial, record, violation, following)

    def _answer_divergence(self, trial: int, joints: np.ndarray, following: int) -> Decision:
        """Halve the learning gain of each diverging joint (what it learns with now, the
        falling gain included, which starts again from there) and play the best plan."""
        watch, names = self.watch, self.bounds.joint_names
        gain = self.gain
        self._replaying = self.lowered.copy()
        first: JointDivergence | None = None
        for j in joints:
            self.lowered[j] = max(LOWEST_GAIN, LOWER_FACTOR * gain[j])
            self.joints.settled[j] = 0
            self.joints.growing[j] = 0
            divergence = JointDivergence(
                trial, names[j], float(self.joints.last[j]), float(self.joints.best[j]),
                GROWING_TRIALS, float(self.lowered[j]),
            )
            first = first or divergence
        assert first is not None
        lowered = ", ".join(f"{names[j]} {self.lowered[j]:g}" for j in joints)
        watch.worse = 0
        return Decision(
            watch.best_plan, "rollback", watch.best_trial, first, "gain",
            f"{first}: learning gain lowered to {lowered} of its configured value; trial "
            f"{following} plays trial {watch.best_trial}'s plan",
            gain=self.gain.tolist(),
        )

    def _fall_back(
        self, trial: int, record: Record, violation: PlanViolation, following: int
    ) -> Decision:
        """The best plan in place of the refused one, ``fallback_limit`` times in a row (a
        refusal may be one bad trial's); then the refused joint's learning gain is halved and
        the update of the same trial tried again, down to ``LOWEST_GAIN`` on every joint a
        plan is refused for, and if none passes, a stop."""
        watch = self.watch
        self.refused += 1
        if self.refused <= self.fallback_limit:
            self._replaying = self.lowered.copy()
            return Decision(
                watch.best_plan, "fallback", watch.best_trial, violation, "fallback",
                f"{violation}; trial {following} plays trial {watch.best_trial}'s plan instead "
                f"(refused {self.refused} of {self.fallback_limit})",
            )
        first = violation
        while True:
            joint = self.bounds.joint_names.index(violation.joint)
            if self.lowered[joint] * LOWER_FACTOR < LOWEST_GAIN:
                return Decision(
                    None, "fallback", watch.best_trial, violation, "stop",
                    f"{violation}; refused {self.refused} times in a row, and still with "
                    f"{violation.joint}'s learning gain at {self.lowered[joint]:g} of its "
                    f"configured value: the law makes no plan the arm may play, stopping",
                )
            self.lowered[joint] *= LOWER_FACTOR
            plan = self.learner.update(record, self.gain)
            violation = self.bounds.check(plan, following)  # type: ignore[assignment]
            if violation is None:
                break
        self.refused = 0
        lowered = ", ".join(f"{name} {g:g}" for name, g in
                            zip(self.bounds.joint_names, self.lowered, strict=True) if g < 1.0)
        return Decision(
            plan, "learned", trial, first, "gain",
            f"{first}; refused {self.fallback_limit + 1} times in a row: learning again with "
            f"the learning gain lowered to {lowered} of its configured value",
            gain=self.gain.tolist(),
        )

    def restore(
        self, trials: Sequence[tuple[int, Record]], start: Decision | None = None,
        next_trial: int | None = None,
    ) -> Decision:
        """The next plan of a run whose trials so far are ``trials`` (index, record), in order.

        Replays the guard over them as the run saw them, every decision included (a rollback
        resets the count of worse trials, a refused plan counts towards lowering a gain), so
        the state it decides the next plan in is the run's; it costs one update per trial. The
        last complete trial decides. ``start`` is the run's first decision when it was not the
        learner's first plan (a plan carried from an earlier run): it stands while no trial has
        completed. ``next_trial`` is the trial the decision is for (``decide``; each earlier
        one was for the next trial in ``trials``). Used by ``malc run --resume``.
        """
        complete = [(trial, record) for trial, record in trials if record.complete]
        decision = start if start is not None else self.first()
        for k, (trial, record) in enumerate(complete):
            self.observe(trial, record)
            following = next_trial if k == len(complete) - 1 else complete[k + 1][0]
            decision = self.decide(trial, record, following)
        return decision


def make_guard(
    config: RunConfig, learner: Learner, desired: DesiredPath, joint_names: Sequence[str]
) -> LearningGuard:
    """The guard a run configuration asks for, around ``learner`` on ``desired``."""
    limits, learning = config.arm.limits, config.learning
    bounds = PlanBounds(
        limits.position_min, limits.position_max, limits.velocity, limits.torque, desired,
        math.radians(learning.max_drift_deg), joint_names,
    )
    watch = LearningWatch(learning.tolerance, learning.rollback_after, learning.deadband)
    return LearningGuard(learner, bounds, watch, learning.on_divergence, learning.fallback_limit,
                         learning.settled_gain)
