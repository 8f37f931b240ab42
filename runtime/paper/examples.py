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

Each runs under both holds of ``runtime.paper.plants``: the first-order hold, the paper's
continuous input (its claims are about this one), and the zero-order hold the drivers apply.
Example 2 runs the paper's law as published (``PAPERS_LAW``: no Q-filter, lead, start response
or projection) and, for comparison, malc's default law (``settings = "malc"``); ``iterations``
runs it on past its tolerance, to show what each does after it has converged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from runtime.arm.models import LinearTimeVaryingInverse, TwoLinkArm
from runtime.config import load_config
from runtime.learning import (
    PAPERS_LAW,
    learned_state,
    mac_input,
    make_learner,
    state_error,
    time_derivative,
)
from runtime.paper.condition import linear_plant_data, parse_linear_plant
from runtime.paper.plants import Hold, LinearTimeVaryingPlant, TwoLinkPlant
from runtime.paths.tasks import example1_state, paper_path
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
    hold: Hold = "first-order"
    settings: str = "paper"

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
        """The ``malc paper --json`` entry of DESIGN.md (and ``hold``, ``settings``)."""
        return {
            "example": self.example,
            "law": self.law,
            "hold": self.hold,
            "settings": self.settings,
            "tolerance": self.tolerance,
            "paper_claim": self.paper_claim,
            "iterations_to_tolerance": self.iterations_to_tolerance,
            "max_abs_error": self.max_abs_error,
        }


def run_example_1(
    law: str = "mac",
    iterations: int = EXAMPLE1_ITERATIONS,
    progress: Progress | None = None,
    hold: Hold = "first-order",
) -> ExampleResult:
    """Example 1 under ``law`` (``mac`` or ``arimoto-d``) for ``iterations`` updates."""
    if law not in ("mac", "arimoto-d"):
        raise ValueError(f"Example 1 runs 'mac' or 'arimoto-d', not {law!r}")
    spec = parse_linear_plant(linear_plant_data("paper-example-1"), "paper-example-1")
    t, dt = spec.t, spec.period
    plant = LinearTimeVaryingPlant(spec.A, spec.B, hold=hold)
    inverse = LinearTimeVaryingInverse.from_polynomials(spec.AM, spec.BM, t)
    x_desired, x_desired_rate = example1_state(t)
    result = ExampleResult(1, law, spec.tolerance, ["x1", "x2"], t, x_desired, hold=hold)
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


def run_example_2(
    progress: Progress | None = None,
    hold: Hold = "first-order",
    settings: str = "paper",
    iterations: int | None = None,
) -> ExampleResult:
    """Example 2: the runtime's ``mac`` learner on the true two-link arm, open loop.

    ``settings``: ``"paper"`` for the paper's law as published, ``"malc"`` for malc's default
    law on the same example. It stops at the first iteration within tolerance (the paper's
    step A3), or after ``iterations`` updates when they are given.
    """
    config = load_config("paper-example-2")
    if settings == "paper":
        config = config.replace(**PAPERS_LAW)
    elif settings != "malc":
        raise ValueError(f"settings must be 'paper' or 'malc', not {settings!r}")
    desired = paper_path(config.task.duration, config.loop.rate_hz, config.joints)
    learner = make_learner(config, desired)
    plant = TwoLinkPlant(TRUE_ARM, hold=hold)
    result = ExampleResult(
        2, learner.law, config.learning.tolerance, ["theta1", "theta2"], desired.t, desired.q,
        hold=hold, settings=settings,
    )
    plan = learner.first_plan()
    trials = config.learning.max_trials if iterations is None else iterations + 1
    for k in range(trials):
        q, qd, tau = plant.simulate(
            desired.t, plan.tau_ff, plan.q_ref, plan.qd_ref, plan.kp, plan.kd, desired.start
        )
        converged = result.add(q)
        if progress is not None:
            progress(result, k)
        if (converged and iterations is None) or k == trials - 1:
            break
        record = Record.allocate(plan, desired)
        record.q[:], record.qd[:], record.tau[:] = q, qd, tau
        record.progress[0] = plan.ticks
        plan = learner.update(record)
    return result


def run_examples(
    example: int | None = None,
    progress: Progress | None = None,
    hold: Hold = "first-order",
    iterations: int | None = None,
) -> list[ExampleResult]:
    """Every example and law (or only ``example``) under ``hold``, in the order of the paper.

    Under the zero-order hold Example 2 also runs malc's default law. ``iterations`` runs
    Example 2 on for that many updates.
    """
    results = []
    if example in (None, 1):
        results.append(run_example_1("mac", progress=progress, hold=hold))
        results.append(run_example_1("arimoto-d", progress=progress, hold=hold))
    if example in (None, 2):
        results.append(run_example_2(progress, hold, "paper", iterations))
        if hold == "zero-order":
            results.append(run_example_2(progress, hold, "malc", iterations))
    return results
