"""A cycle of tasks as the sequencer plays it: each task's own learning state, and the cycle's
order.

A configuration's ``cycle`` names its tasks in the order they play, repeated (a plain
``[task]`` is a cycle of one, ``runtime.config.PLAIN_TASK``). Trial ``k`` plays task
``cycle[k % len(cycle)]``, so a trial file's index says which task it is, a resumed run
goes on at the right task, and each task's own trials are every ``len(cycle)``-th (or, when a
name comes twice in the cycle, every time it comes).

Each task is a ``TaskRun``: its configuration (the run's, with the task as its ``[task]``), its
desired path, learner and guard (``runtime.learning.guard``: its watch, best trial and
rollbacks see only its own trials), its settle at its own start (``runtime.control.settle``: the
hold's integrator learns the start it holds; a carried or resumed task's begins at the hold
torque its logged trial started from, so the start is as precise from trial 0 as the plan is
learned), the plan it plays next and where that came from, and whether its last trial
converged. The trial policy is the same for every task; the
sequencer plays the cycle's next task each time and keeps the others' state as it was.

Between two tasks the arm moves to the next one's start with the reset's ruckig move, unless
one ends where the next begins (``continues``: within ``reset.settle_deg``, the closeness a
trial's start asks for, so the settle alone gets there): then it only settles there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from runtime.learning.guard import Decision, LearningGuard, PlanSource

if TYPE_CHECKING:
    from runtime.config import RunConfig
    from runtime.control.settle import Settle
    from runtime.learning import Learner
    from runtime.trial import DesiredPath, Plan

@dataclass
class TaskRun:
    """One task of the cycle and its own learning state (module docstring)."""

    name: str
    config: RunConfig
    desired: DesiredPath
    learner: Learner
    guard: LearningGuard
    plan: Plan | None = None
    source: PlanSource = "first"
    from_trial: int | None = None
    from_run: str | None = None
    gain: list[float] | None = None  # per joint, the learning gain the plan was learned with
    # The settle's hold torque at its start to begin from (carried from an earlier run, or a
    # resumed run's own): what its integrator had learned; None: the model's holding torque.
    hold_bias: np.ndarray | None = None
    played: int = 0  # trials of this task this run (this invocation) has played
    converged: bool = False  # its last trial converged
    settle: Settle | None = None  # the sequencer's, made once it has a player
    tool_error: Callable[[np.ndarray], float] | None = field(default=None, repr=False)

    def take(self, decision: Decision) -> None:
        """The plan its next trial plays, and where it came from."""
        self.plan = decision.plan
        self.source, self.from_trial, self.from_run, self.gain = (
            decision.source, decision.from_trial, decision.from_run, decision.gain)


class Cycle:
    """The cycle's order over the task names: which task trial ``k`` plays, and its place among
    that task's own trials."""

    def __init__(self, order: Sequence[str]) -> None:
        if not order:
            raise ValueError("a cycle needs one task at least")
        self.order = list(order)

    def __len__(self) -> int:
        return len(self.order)

    def task_of(self, trial: int) -> str:
        """The task trial ``trial`` plays."""
        return self.order[trial % len(self.order)]

    def task_trial(self, trial: int) -> int:
        """How many trials of the same task come before trial ``trial``: its index among that
        task's own trials (its learner counts them so)."""
        name, size = self.task_of(trial), len(self.order)
        whole, rest = divmod(trial, size)
        per_cycle = self.order.count(name)
        return whole * per_cycle + self.order[:rest].count(name)

    def next_trial_of(self, trial: int) -> int:
        """The next trial after ``trial`` that plays the same task (the one a plan decided after
        ``trial`` is for)."""
        name = self.task_of(trial)
        step = 1
        while self.task_of(trial + step) != name:
            step += 1
        return trial + step


def continues(previous: TaskRun, following: TaskRun, within_rad: float) -> bool:
    """Whether ``following`` begins where ``previous`` ends, every joint within ``within_rad``
    (the same waypoint written twice; a recorded path's end, at rest within a micro-radian of
    its file's): then no reset move between them, only the settle at ``following``'s start."""
    return previous is not following and bool(
        np.all(np.abs(previous.desired.q[-1] - following.desired.start) <= within_rad))
