"""Before anything moves: whether the arm can do the configured task, and everything else a run
checks first.

``check_task`` refuses a path (``runtime.paths.desired_path``) that leaves the
position window, the speed limit, or (by the best model at hand, with the *modelled* parameters
and gravity included when the arm moves in a vertical plane) the torque limit. ``preflight`` is
all of what ``malc run`` and ``malc check`` check before anything moves, in one place: every
task of the cycle (its path, its learner and guard), the driver built from its own settings
with its capabilities checked (``runtime.control.hardware.build_driver``), every hold's
discrete-time stability on the arm the driver moves as the driver applies its law, along every
task's path (``runtime.control.hold``), and the status endpoints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from runtime.arm.models import FULL_MODELS, ArmModel, full_model, make_model
from runtime.config import RunConfig
from runtime.errors import BadInput
from runtime.paths import desired_path
from runtime.trial import DesiredPath

if TYPE_CHECKING:
    from drivers.base import Driver
    from runtime.control.hold import HoldReport
    from runtime.learning import Learner
    from runtime.learning.guard import LearningGuard


class TaskRefused(BadInput):
    """The task's path leaves the arm's limits; nothing has moved."""


def torque_estimate(
    config: RunConfig, desired: DesiredPath, model: ArmModel | None = None
) -> np.ndarray:
    """The torques the path needs by the full model with the modelled parameters (``model``,
    or ``full_model(config)``), N m."""
    model = model if model is not None else full_model(config)
    return model.inverse_dynamics(desired.q, desired.qd, desired.qdd)


def check_task(config: RunConfig, desired: DesiredPath, model: ArmModel | None = None) -> dict:
    """Refuse a task whose path leaves the limits; return the peak demands per joint.
    ``model``: the arm with every term (``full_model(config)`` if not given)."""
    limits = config.arm.limits
    names = config.arm.joints
    t = desired.t
    q_lo, q_hi = np.asarray(limits.position_min), np.asarray(limits.position_max)
    qd_max, tau_max = np.asarray(limits.velocity), np.asarray(limits.torque)
    tau = torque_estimate(config, desired, model)
    checks = (
        ("position", desired.q, q_lo, q_hi, "rad"),
        ("velocity", desired.qd, -qd_max, qd_max, "rad/s"),
        ("torque", tau, -tau_max, tau_max, "N m"),
    )
    for what, values, lo, hi, unit in checks:
        bad = (values < lo) | (values > hi) | ~np.isfinite(values)
        if bad.any():
            tick, joint = np.argwhere(bad)[0]
            raise TaskRefused(
                f"task refused: {names[joint]} {what} {values[tick, joint]:.4g} {unit} at "
                f"t = {t[tick]:.3f} s{_in_recording(desired, int(tick))} leaves the limit "
                f"[{lo[joint]:g}, {hi[joint]:g}] {unit}"
            )
    return {
        "peak_position": np.abs(desired.q).max(axis=0).tolist(),
        "peak_velocity": np.abs(desired.qd).max(axis=0).tolist(),
        "peak_torque": np.abs(tau).max(axis=0).tolist(),
    }


def _in_recording(desired: DesiredPath, tick: int) -> str:
    """Where a recorded path's tick is in its file, for a refusal's message."""
    from runtime.paths.recorded import RecordedPath

    if not isinstance(desired, RecordedPath):
        return ""
    return f" (t = {desired.recording_time(tick):.3f} s in {desired.source})"


@dataclass
class TaskPreflight:
    """One task as ``preflight`` checked and built it: its configuration (the run's with the
    task as its ``[task]``), path, peak demands, learner and guard."""

    name: str
    config: RunConfig
    desired: DesiredPath
    demands: dict
    learner: Learner
    guard: LearningGuard


@dataclass
class Preflight:
    """What ``preflight`` checked and built: nothing has moved, the driver is not open.

    ``tasks`` are the cycle's tasks by name, in its order; ``desired``, ``demands``,
    ``learner`` and ``guard`` are the first task's (a plain ``[task]``'s). ``model`` is the arm
    with every term (``full_model``), built once for the run's checks, its settles and its
    stops, and the learners' own when the configured model is the full one. ``plant`` is the
    arm the driver moves (``runtime.learning.convergence.plant_for``: the sim's, with its
    payload and friction), ``holds`` every hold's stability on it along the first task's path
    (every task's is checked).
    """

    desired: DesiredPath
    demands: dict
    learner: Learner
    guard: LearningGuard
    driver: Driver
    model: ArmModel
    plant: tuple[ArmModel, np.ndarray | None, str]
    holds: HoldReport
    tasks: dict[str, TaskPreflight]


def check_status_endpoints(config: RunConfig) -> None:
    """Each configured Zenoh endpoint looks like one (``BadInput`` naming the key)."""
    if not config.status.enabled:
        return
    from runtime.status.session import check_endpoint

    for key in ("listen", "connect"):
        for i, endpoint in enumerate(getattr(config.status, key)):
            check_endpoint(endpoint, f"status.{key}[{i}]")


def preflight(config: RunConfig, *, gui: bool = False) -> Preflight:
    """Everything ``malc run`` and ``malc check`` check before anything moves (module
    docstring); any refusal is bad input (exit 2)."""
    from runtime.control.hardware import build_driver
    from runtime.control.hold import check_holds, refuse_unstable
    from runtime.learning import make_learner
    from runtime.learning.convergence import plant_for
    from runtime.learning.guard import make_guard

    # Each model built once, for every task (the arm's, not a task's): the learners', and the
    # full one (the same unless the config asks for an inertia-only model) for the checks, the
    # settles and the stops.
    learned = make_model(config)
    model = learned if config.model.kind in FULL_MODELS else full_model(config)
    tasks = {}
    for name in config.task_names:
        task = config.task_config(name)
        try:
            desired = desired_path(task)
            demands = check_task(task, desired, model)
            learner = make_learner(task, desired, model=learned, plant=model)
        except BadInput as exc:
            if len(config.task_names) == 1:
                raise
            raise type(exc)(f"task {name}: {exc}") from None
        guard = make_guard(task, learner, desired, config.arm.joints)
        tasks[name] = TaskPreflight(name, task, desired, demands, learner, guard)
    first = tasks[config.cycle_order[0]]
    # The simulated arm is placed where the cycle's first task starts.
    driver = build_driver(config, gui=gui, start=first.desired.start.tolist())
    # After the driver is built (its capabilities say where its law runs), before it opens.
    plant = plant_for(config)
    reports = {}
    for name, checked in tasks.items():
        reports[name] = check_holds(checked.config, checked.desired, plant[0], plant[1],
                                    driver.capabilities())
        try:
            refuse_unstable(reports[name])
        except BadInput as exc:
            if len(tasks) == 1:
                raise
            raise type(exc)(f"task {name}: {exc}") from None
    check_status_endpoints(config)
    return Preflight(first.desired, first.demands, first.learner, first.guard, driver, model,
                     plant, reports[first.name], tasks)
