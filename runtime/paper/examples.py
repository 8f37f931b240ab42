"""The paper's Examples 1 and 2, run as the paper ran them, with every iteration kept.

Trial counting is the paper's: iteration 0 is the trial under ``u_0``; "k iterations" means k
learning updates. Example 1 runs a fixed ten iterations for both laws so that they are compared
at the same count (the paper's Arimoto claim is at ten); Example 2 stops as the paper's step A3
does, at the first iteration within tolerance (or after ``learning.max_trials``).

- Example 1: ``A(t), B, AM(t), BM`` of eqs. (15) and (17) from the packaged
  ``paper-example-1`` linear-plant config, ``u_0 = 0``, ``S = 0.6 I``, ``eps = 0.005``, and
  Arimoto's D-type law (19) with ``Gamma = [0 1]`` for comparison.
- Example 2: the runtime's own ``mac`` learner (``runtime.learning``) on the packaged
  ``paper-example-2`` config (pure feedforward, horizontal plane, inertia-only model (25) with
  Table I's modelled values), against the true arm (``m = 2 kg``, ``l = 0.5 m``, full dynamics).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from runtime.check import linear_plant_data, parse_linear_plant
from runtime.config import load_config
from runtime.learning import (
    learned_state,
    mac_input,
    make_learner,
    state_error,
    time_derivative,
)
from runtime.models import LinearTimeVaryingInverse, TwoLinkArm
from runtime.paper.plants import LinearTimeVaryingPlant, TwoLinkPlant
from runtime.tasks import example1_state, paper_path
from runtime.trial import Record

EXAMPLE1_ITERATIONS = 10
EXAMPLE1_ARIMOTO_GAMMA = np.array([0.0, 1.0])  # eq. (19): Gamma = [0 1] acting on d/dt e_k
TRUE_ARM = TwoLinkArm(m1=2.0, m2=2.0, l=0.5, gravity=0.0)  # Table I, horizontal plane

PAPER_CLAIMS = {
    (1, "mac"): "within eps = 0.005 on both components after five iterations (Fig. 1)",
    (1, "arimoto-d"): "maximum absolute error still 0.06 after 10 iterations (Fig. 2)",
    (2, "mac"): "seventeen iterations bring the maximum joint error below 1 degree (Fig. 4)",
}

Progress = Callable[["ExampleResult", int], None]


@dataclass
class ExampleResult:
    """One example under one law: every iteration's trajectory and its error.

    ``trajectories[k]`` is (N+1, c) for iteration k; ``max_abs_error[k]`` the per-component
    maximum absolute error over the trial (Example 2: rad).
    """

    example: int
    law: str
    tolerance: float
    components: list[str]
    t: np.ndarray
    desired: np.ndarray
    trajectories: list[np.ndarray] = field(default_factory=list)
    max_abs_error: list[list[float]] = field(default_factory=list)

    @property
    def paper_claim(self) -> str:
        return PAPER_CLAIMS[(self.example, self.law)]

    @property
    def iterations_to_tolerance(self) -> int | None:
        """The first iteration whose error is within tolerance on every component, or None."""
        for k, errors in enumerate(self.max_abs_error):
            if max(errors) <= self.tolerance:
                return k
        return None

    def add(self, x: np.ndarray) -> bool:
        """Keep iteration ``len(trajectories)``'s trajectory; True when it is within tolerance."""
        self.trajectories.append(x)
        errors = np.abs(self.desired - x).max(axis=0)
        self.max_abs_error.append([float(e) for e in errors])
        return bool(errors.max() <= self.tolerance)

    def to_json(self) -> dict:
        """The ``malc paper --json`` entry of DESIGN.md."""
        return {
            "example": self.example,
            "law": self.law,
            "tolerance": self.tolerance,
            "paper_claim": self.paper_claim,
            "iterations_to_tolerance": self.iterations_to_tolerance,
            "max_abs_error": self.max_abs_error,
        }


def run_example_1(
    law: str = "mac", iterations: int = EXAMPLE1_ITERATIONS, progress: Progress | None = None
) -> ExampleResult:
    """Example 1 under ``law`` (``mac`` or ``arimoto-d``) for ``iterations`` updates."""
    if law not in ("mac", "arimoto-d"):
        raise ValueError(f"Example 1 runs 'mac' or 'arimoto-d', not {law!r}")
    spec = parse_linear_plant(linear_plant_data("paper-example-1"), "paper-example-1")
    t, dt = spec.t, spec.period
    plant = LinearTimeVaryingPlant(spec.A, spec.B)
    inverse = LinearTimeVaryingInverse.from_polynomials(spec.AM, spec.BM, t)
    x_desired, x_desired_rate = example1_state(t)
    result = ExampleResult(1, law, spec.tolerance, ["x1", "x2"], t, x_desired)
    u = np.zeros((t.shape[0], 1))  # u_0 = 0 (eq. 18)
    x = plant.simulate(t, u, spec.x0)
    learned = x  # xL_0 = x_0 (eq. 10)
    for k in range(iterations + 1):
        result.add(x)
        if progress is not None:
            progress(result, k)
        if k == iterations:
            break
        error = state_error(x_desired, x)
        if law == "mac":
            learned = learned_state(learned, error, spec.s)
            u = mac_input(inverse, learned, dt)
        else:
            error_rate = x_desired_rate - time_derivative(x, dt)
            u = u + (error_rate @ EXAMPLE1_ARIMOTO_GAMMA)[:, None]
        x = plant.simulate(t, u, spec.x0)
    return result


def run_example_2(progress: Progress | None = None) -> ExampleResult:
    """Example 2: the runtime's ``mac`` learner on the true two-link arm, open loop."""
    config = load_config("paper-example-2")
    desired = paper_path(config.task.duration, config.loop.rate_hz, config.joints)
    learner = make_learner(config, desired)
    plant = TwoLinkPlant(TRUE_ARM)
    result = ExampleResult(
        2, learner.law, config.learning.tolerance, ["theta1", "theta2"], desired.t, desired.q
    )
    plan = learner.first_plan()
    for k in range(config.learning.max_trials):
        q, qd, tau = plant.simulate(
            desired.t, plan.tau_ff, plan.q_ref, plan.qd_ref, plan.kp, plan.kd, desired.start
        )
        converged = result.add(q)
        if progress is not None:
            progress(result, k)
        if converged:
            break
        record = Record.allocate(plan, desired)
        record.q[:], record.qd[:], record.tau[:] = q, qd, tau
        record.progress[0] = plan.ticks
        plan = learner.update(record)
    return result


def run_examples(
    example: int | None = None, progress: Progress | None = None
) -> list[ExampleResult]:
    """Every example and law (or only ``example``), in the order of the paper."""
    results = []
    if example in (None, 1):
        results.append(run_example_1("mac", progress=progress))
        results.append(run_example_1("arimoto-d", progress=progress))
    if example in (None, 2):
        results.append(run_example_2(progress=progress))
    return results
