"""Before anything moves: whether the arm can do the configured task, and everything else a run
checks first.

``check_task`` refuses a path (``runtime.paths.desired_path``) that leaves the
position window, the speed limit, or (by the best model at hand, with the *modelled* parameters
and gravity included when the arm moves in a vertical plane) the torque limit. ``preflight`` is
all of what ``malc run`` and ``malc check`` check before anything moves, in one place: the task,
the learner and its guard, the driver built from its own settings with its capabilities checked
(``runtime.control.hardware.build_driver``), every hold's discrete-time stability on the arm the
driver moves as the driver applies its law (``runtime.control.hold``), and the status endpoints.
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
                f"t = {t[tick]:.3f} s leaves the limit [{lo[joint]:g}, {hi[joint]:g}] {unit}"
            )
    return {
        "peak_position": np.abs(desired.q).max(axis=0).tolist(),
        "peak_velocity": np.abs(desired.qd).max(axis=0).tolist(),
        "peak_torque": np.abs(tau).max(axis=0).tolist(),
    }


@dataclass
class Preflight:
    """What ``preflight`` checked and built: nothing has moved, the driver is not open.

    ``model`` is the arm with every term (``full_model``), built once for the run's checks,
    its settle and its stops, and the learner's own when the configured model is the full one.
    ``plant`` is the arm the driver moves (``runtime.learning.convergence.plant_for``: the
    sim's, with its payload and friction), ``holds`` every hold's stability on it.
    """

    desired: DesiredPath
    demands: dict
    learner: Learner
    guard: LearningGuard
    driver: Driver
    model: ArmModel
    plant: tuple[ArmModel, np.ndarray | None, str]
    holds: HoldReport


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

    desired = desired_path(config)
    # Each model built once: the learner's, and the full one (the same unless the config asks
    # for an inertia-only model) for the checks, the settle and the stops.
    learned = make_model(config)
    model = learned if config.model.kind in FULL_MODELS else full_model(config)
    demands = check_task(config, desired, model)
    learner = make_learner(config, desired, model=learned, plant=model)
    guard = make_guard(config, learner, desired, config.arm.joints)
    driver = build_driver(config, gui=gui, start=desired.start.tolist())
    # After the driver is built (its capabilities say where its law runs), before it opens.
    plant = plant_for(config)
    holds = check_holds(config, desired, plant[0], plant[1], driver.capabilities())
    refuse_unstable(holds)
    check_status_endpoints(config)
    return Preflight(desired, demands, learner, guard, driver, model, plant, holds)
