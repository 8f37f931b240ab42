"""Guards on what learning makes: every plan checked before it is played, and a watch on the trend.

The learning law is bounded by construction (``runtime.learning.laws``, "Bounded for ever"), but a
plant far from its model, a saturating motor or a task at the edge of the limits can still make a
plan that should not be played. Two guards sit between the law and the loop:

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

Both are pure: the same trials give the same decisions, so ``malc replay --verify`` and
``malc run --resume`` reach the same plans as the run did.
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
    (``violation``) and ``on_divergence = "stop"``, or there is no best plan to fall back to.
    ``event`` names what the run log and the status must record: ``"rollback"``, ``"fallback"``
    or ``"stop"`` (None for an ordinary update).
    """

    plan: Plan | None
    source: PlanSource
    from_trial: int | None
    violation: PlanViolation | None = None
    event: str | None = None
    reason: str | None = None
    from_run: str | None = None  # a carried plan's run (its run_id); ``from_trial`` is its trial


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

    def observe(self, trial: int, plan: Plan, worst_error: float) -> None:
        """Take complete trial ``trial``, played with ``plan``, into the watch."""
        self.last_error = worst_error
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
    ) -> None:
        self.learner = learner
        self.bounds = bounds
        self.watch = watch
        self.on_divergence = on_divergence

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
        """Take a played trial into the watch (only complete ones count)."""
        if record.complete:
            self.watch.observe(trial, record.plan, float(np.max(record.max_error())))

    def decide(self, trial: int, record: Record, next_trial: int | None = None) -> Decision:
        """The plan for trial ``next_trial`` (``trial + 1``: in a cycle of tasks the task's
        next trial), after the complete trial ``trial`` (``record``)."""
        following = trial + 1 if next_trial is None else next_trial
        watch = self.watch
        if watch.rollback_due:
            assert watch.best_plan is not None
            decision = Decision(
                watch.best_plan, "rollback", watch.best_trial, event="rollback",
                reason=(f"{watch.worse} trials in a row worse than twice trial "
                        f"{watch.best_trial}'s error: back to its plan"),
            )
            watch.worse = 0
            return decision
        if watch.in_deadband:
            return Decision(record.plan, "kept", trial)
        plan = self.learner.update(record)
        violation = self.bounds.check(plan, following)
        if violation is None:
            return Decision(plan, "learned", trial)
        if self.on_divergence == "fallback" and watch.best_plan is not None:
            return Decision(
                watch.best_plan, "fallback", watch.best_trial, violation, "fallback",
                f"{violation}; trial {following} plays trial {watch.best_trial}'s plan instead",
            )
        return Decision(None, "learned", trial, violation, "stop", str(violation))

    def restore(
        self, trials: Sequence[tuple[int, Record]], start: Decision | None = None,
        next_trial: int | None = None,
    ) -> Decision:
        """The next plan of a run whose trials so far are ``trials`` (index, record), in order.

        Replays the watch over them as the run saw them (a rollback decided after a trial reset
        its count of worse trials then, so it does here); the last complete trial decides.
        ``start`` is the run's first decision when it was not the learner's first plan (a plan
        carried from an earlier run): it stands while no trial has completed. ``next_trial``
        is the trial the decision is for (``decide``). Used by ``malc run --resume``.
        """
        complete = [(trial, record) for trial, record in trials if record.complete]
        if not complete:
            return start if start is not None else self.first()
        for trial, record in complete[:-1]:
            self.observe(trial, record)
            if self.watch.rollback_due:
                self.watch.worse = 0
        self.observe(*complete[-1])
        return self.decide(*complete[-1], next_trial)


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
    return LearningGuard(learner, bounds, watch, learning.on_divergence)
