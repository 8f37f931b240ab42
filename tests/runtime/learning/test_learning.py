"""Learning laws on Plan/Record arrays: the paper's mac law, Arimoto's, the filter, purity."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from runtime.arm.models import LinearTimeVaryingInverse, PolynomialMatrix, TwoLinkArm, mass_matrix
from runtime.config import load_config
from runtime.errors import ConfigError
from runtime.learning import (
    RecordNotLearnable,
    hold_modes,
    lead,
    learned_state,
    mac_input,
    make_learner,
    time_derivative,
    zero_phase_lowpass,
)
from runtime.learning.lifted import command_torque_operator
from runtime.paper.plants import LinearTimeVaryingPlant, TwoLinkPlant
from runtime.paths.tasks import example1_state, paper_path, sample_times
from runtime.trial import Plan, Record

TRUE_FLAT = TwoLinkArm(2.0, 2.0, 0.5, gravity=0.0)
TRUE_VERTICAL = TwoLinkArm(2.0, 2.0, 0.5, gravity=9.81)
DESIRED = paper_path(1.0, 1000.0, 2)
# The paper's law as published: no Q-filter, no lead, every error learned, nothing projected.
PAPERS_LAW = {
    "learning.filter_hz": 0.0,
    "learning.lead_ticks": 0,
    "learning.start_response": False,
    "learning.project_null_space": False,
    "learning.xl0": "measured",
}


def play(
    plan: Plan,
    arm: TwoLinkArm = TRUE_FLAT,
    *,
    hold: str = "first-order",
    q0: np.ndarray | None = None,
    torque_limit: tuple[float, float] | None = None,
) -> Record:
    """One trial of ``plan`` on the simulated true arm, as the runtime's loop would record it."""
    plant = TwoLinkPlant(arm, hold=hold, torque_limit=torque_limit)
    start = DESIRED.start if q0 is None else q0
    q, qd, tau = plant.simulate(
        DESIRED.t, plan.tau_ff, plan.q_ref, plan.qd_ref, plan.kp, plan.kd, start
    )
    record = Record.allocate(plan, DESIRED)
    record.q[:], record.qd[:], record.tau[:] = q, qd, tau
    record.progress[0] = plan.ticks
    return record


def paper_config(**changes):
    return load_config("paper-example-2").replace(**changes)


def test_first_plan_is_the_papers_tau_0():
    learner = make_learner(paper_config(), DESIRED)
    plan = learner.first_plan()
    assert plan.trial == 0
    np.testing.assert_array_equal(plan.q_ref, DESIRED.q)
    np.testing.assert_array_equal(plan.qd_ref, DESIRED.qd)
    model = TwoLinkArm(1.5, 1.5, 0.4, gravity=0.0, inertia_only=True)
    expected = np.einsum("nij,nj->ni", model.mass_matrix(DESIRED.q), DESIRED.qdd)  # eq. (26)
    np.testing.assert_allclose(plan.tau_ff, expected)
    np.testing.assert_array_equal(plan.kp, [0.0, 0.0])


def test_perfect_model_with_s_identity_converges_in_one_update_on_the_arm():
    # With an exact model the measured motion is the model's own for u_0: the paper's xL_0.
    config = paper_config(**{"learning.s": [1.0, 1.0], "learning.xl0": "measured"})
    learner = make_learner(config, DESIRED, model=TRUE_FLAT)
    plan = learner.first_plan()
    plan.tau_ff = 0.5 * plan.tau_ff  # a poor first input, so that trial 0 misses the path
    first = play(plan)
    assert first.max_error().max() > 0.1
    second = play(learner.update(first))
    assert second.max_error().max() < 1e-4


def test_perfect_model_with_s_identity_converges_in_one_update_on_a_linear_plant():
    A = PolynomialMatrix(np.array([[[0, 1], [-2, -3]], [[0, 0], [-5, -2]]], dtype=float))
    B = PolynomialMatrix(np.array([[[0.0], [1.0]]]))
    t = sample_times(1.0, 1000.0)
    plant = LinearTimeVaryingPlant(A, B)
    x_desired, _ = example1_state(t)
    x0 = plant.simulate(t, np.zeros((t.size, 1)))
    learned = learned_state(x0, x_desired - x0, np.ones(2))
    u = mac_input(LinearTimeVaryingInverse.from_polynomials(A, B, t), learned, 1e-3)
    assert np.abs(plant.simulate(t, u) - x_desired).max() < 1e-4


def test_mac_base_is_the_measured_trajectory_only_for_open_loop_trial_0():
    s = np.array([0.95, 0.95])
    learner = make_learner(paper_config(**PAPERS_LAW), DESIRED)
    record0 = play(learner.first_plan())
    plan1 = learner.update(record0)
    np.testing.assert_allclose(plan1.q_ref, record0.q + s * (DESIRED.q - record0.q))
    # The learned state is a trajectory: its velocity is the learned position's derivative.
    np.testing.assert_array_equal(plan1.qd_ref, time_derivative(plan1.q_ref, DESIRED.period))
    record1 = play(plan1)
    plan2 = learner.update(record1)
    assert plan2.trial == 2
    np.testing.assert_allclose(plan2.q_ref, plan1.q_ref + s * (DESIRED.q - record1.q))
    # With impedance gains the base is the plan's reference from trial 0 on.
    stiff = make_learner(load_config("default").replace(**PAPERS_LAW), DESIRED)
    plan0 = stiff.first_plan()
    record = play(plan0, TRUE_VERTICAL)
    np.testing.assert_allclose(stiff.update(record).q_ref, plan0.q_ref + s * (DESIRED.q - record.q))


def test_the_first_update_starts_from_the_path_the_first_input_came_from():
    """``xl0 = "desired"``: trial 0's plan is ``g(xD)``, so the first update learns
    ``xD + S e_0``; from the measured motion (the paper) it learns ``xD - (1 - S) e_0``, a plan
    that differs from trial 0's by only ``1 - S`` of the error."""
    s = np.array([0.95, 0.95])
    desired = make_learner(paper_config(**{**PAPERS_LAW, "learning.xl0": "desired"}), DESIRED)
    papers = make_learner(paper_config(**PAPERS_LAW), DESIRED)
    record0 = play(desired.first_plan())
    error = DESIRED.q - record0.q
    assert np.abs(error).max() > np.radians(20)  # Table I's model: trial 0 is far off
    np.testing.assert_allclose(desired.update(record0).q_ref, DESIRED.q + s * error, atol=1e-12)
    np.testing.assert_allclose(papers.update(record0).q_ref, DESIRED.q - (1 - s) * error,
                               atol=1e-12)
    # From trial 1 on both learn from the plan's own reference.
    plan1 = desired.update(record0)
    record1 = play(plan1)
    np.testing.assert_allclose(desired.update(record1).q_ref,
                               plan1.q_ref + s * (DESIRED.q - record1.q), atol=1e-12)


@pytest.mark.parametrize("filter_hz, lead_ticks", [(0.0, 0), (30.0, 1)])
def test_the_papers_velocity_learning_uses_the_velocity_error(filter_hz, lead_ticks):
    # learning.learn_velocity: eq. (6) as published, xL = (qL, qdL) each learned from its own
    # error with the same S (atol 1e-12: the derivative of qL differs from it by ~1e-6 rad/s).
    s = np.array([0.95, 0.95])
    config = paper_config(**{
        **PAPERS_LAW, "learning.learn_velocity": True, "learning.filter_hz": filter_hz,
        "learning.lead_ticks": lead_ticks,
    })
    learner = make_learner(config, DESIRED)

    def learned(base, desired, measured):
        correction = (base - desired) + s * lead(desired - measured, lead_ticks)
        if filter_hz:
            correction = zero_phase_lowpass(correction, filter_hz, 1.0 / DESIRED.period)
        return desired + correction

    record0 = play(learner.first_plan())
    plan1 = learner.update(record0)
    # Trial 0 of the pure feedforward law starts from the measured state, velocity included.
    np.testing.assert_allclose(plan1.q_ref, learned(record0.q, DESIRED.q, record0.q), atol=1e-12)
    np.testing.assert_allclose(plan1.qd_ref, learned(record0.qd, DESIRED.qd, record0.qd),
                               atol=1e-12)
    qdd = time_derivative(plan1.qd_ref, DESIRED.period)
    np.testing.assert_allclose(
        plan1.tau_ff, learner.model.inverse_dynamics(plan1.q_ref, plan1.qd_ref, qdd))
    record1 = play(plan1)
    plan2 = learner.update(record1)
    # From trial 1 on, the base is the plan's own learned state.
    np.testing.assert_allclose(plan2.qd_ref, learned(plan1.qd_ref, DESIRED.qd, record1.qd),
                               atol=1e-12)


def test_mac_tau_ff_is_the_model_of_the_learned_reference():
    learner = make_learner(paper_config(), DESIRED)
    plan = learner.update(play(learner.first_plan()))
    qd = time_derivative(plan.q_ref, DESIRED.period)
    qdd = time_derivative(qd, DESIRED.period)
    np.testing.assert_array_equal(plan.qd_ref, qd)
    np.testing.assert_allclose(plan.tau_ff, learner.model.inverse_dynamics(plan.q_ref, qd, qdd))


@pytest.mark.parametrize("kind", ["two-link-inertia", "two-link"])
def test_mac_with_impedance_learns_the_vertical_arm(kind):
    learner = make_learner(load_config("default").replace(**{"model.kind": kind}), DESIRED)
    plan, errors = learner.first_plan(), []
    for _ in range(6):
        record = play(plan, TRUE_VERTICAL)
        errors.append(record.max_error().max())
        plan = learner.update(record)
    assert errors[-1] < errors[0] / 20
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False))


def test_update_is_pure_and_deterministic_bit_for_bit():
    config = load_config("default")
    learner = make_learner(config, DESIRED)
    record = play(learner.first_plan(), TRUE_VERTICAL)
    before = {name: getattr(record, name).copy() for name in ("q", "qd", "tau")}
    first = learner.update(record)
    again = learner.update(record)
    fresh = make_learner(config, DESIRED).update(record)
    assert first.equals(again) and first.equals(fresh)
    for name, value in before.items():
        np.testing.assert_array_equal(getattr(record, name), value)
    changed = Record.allocate(record.plan, DESIRED)
    changed.q[:], changed.qd[:] = record.q, record.qd
    changed.q[500, 1] += 1e-12
    changed.progress[0] = record.plan.ticks
    assert learner.update(changed).first_difference(first) is not None


def test_arimoto_laws_update_the_feedforward_only():
    config = paper_config(
        **PAPERS_LAW,
        **{"learning.law": "arimoto-pd", "learning.gamma_d": [0.3, 0.2]},
        **{"learning.gamma_p": [2, 1]},
    )
    learner = make_learner(config, DESIRED)
    plan0 = learner.first_plan()
    record = play(plan0)
    plan1 = learner.update(record)
    assert plan1.trial == 1 and learner.update(play(plan1)).trial == 2
    np.testing.assert_array_equal(plan1.q_ref, DESIRED.q)
    np.testing.assert_array_equal(plan1.qd_ref, DESIRED.qd)
    expected = (
        plan0.tau_ff
        + np.array([0.3, 0.2]) * (DESIRED.qd - record.qd)
        + np.array([2.0, 1.0]) * (DESIRED.q - record.q)
    )
    np.testing.assert_allclose(plan1.tau_ff, expected)
    d_only = make_learner(config.replace(**{"learning.law": "arimoto-d"}), DESIRED)
    np.testing.assert_allclose(
        d_only.update(record).tau_ff,
        plan0.tau_ff + np.array([0.3, 0.2]) * (DESIRED.qd - record.qd),
    )


def test_filter_removes_high_frequencies_without_delay_and_keeps_curvature_at_the_ends():
    t = DESIRED.t
    slow = np.sin(2 * np.pi * 1.0 * t)
    fast = 0.1 * np.sin(2 * np.pi * 200.0 * t)
    filtered = zero_phase_lowpass((slow + fast)[:, None], 20.0, 1000.0)[:, 0]
    assert np.abs(filtered - slow).max() < 2e-3  # no lag on the slow part, fast part gone
    # A quadratic keeps its value, slope and curvature up to the first and last samples: the
    # mac law's feedforward is the curvature of what it filters.
    quadratic = (3 * t**2 - 2 * t + 0.5)[:, None]
    kept = zero_phase_lowpass(quadratic, 30.0, 1000.0)
    np.testing.assert_allclose(kept, quadratic, atol=1e-5)
    curvature = np.gradient(np.gradient(kept[:, 0], t, edge_order=2), t, edge_order=2)
    np.testing.assert_allclose(curvature[[0, 1, -2, -1]], 6.0, rtol=1e-2)
    learner = make_learner(paper_config(**{"learning.filter_hz": 20.0}), DESIRED)
    record = play(learner.first_plan())
    record.q[:] += 1e-3 * np.sin(2 * np.pi * 300.0 * t)[:, None]  # measurement ripple
    plain = make_learner(paper_config(**PAPERS_LAW), DESIRED).update(record)
    smooth = learner.update(record)
    ripple = lambda x: np.abs(np.diff(x, 2, axis=0)).max()  # noqa: E731
    assert ripple(smooth.q_ref) < ripple(plain.q_ref) / 10


def test_lead_attributes_each_error_to_the_command_before_it():
    error = np.arange(10.0)[:, None] * np.array([1.0, -1.0])
    led = lead(error, 2)
    np.testing.assert_array_equal(led[:8], error[2:])
    np.testing.assert_array_equal(led[8:], 0.0)  # no later error for the last commands
    np.testing.assert_array_equal(lead(error, 0), error)
    np.testing.assert_array_equal(lead(error, 1)[:9], error[1:])
    np.testing.assert_array_equal(lead(error, 1)[9], 0.0)


def test_the_start_state_alone_teaches_nothing():
    """An error that is only the hold's free response to a start-state error changes no plan."""
    learner = make_learner(load_config("default"), DESIRED)
    plan = learner.first_plan()
    record = Record.allocate(plan, DESIRED)
    mass = mass_matrix(learner.model, DESIRED.start)
    modes = hold_modes(mass, learner.kp, learner.kd, DESIRED.period, DESIRED.ticks)
    start_error = np.array([np.radians(0.05), -np.radians(0.03), 0.01, -0.02])
    record.q[:] = DESIRED.q - modes @ start_error
    record.qd[:] = DESIRED.qd - time_derivative(modes @ start_error, DESIRED.period)
    record.qd[0] = DESIRED.qd[0] - start_error[2:]
    record.progress[0] = plan.ticks
    np.testing.assert_allclose(learner.update(record).q_ref, plan.q_ref, atol=1e-9)
    papers = make_learner(load_config("default").replace(**PAPERS_LAW), DESIRED)
    moved = np.abs(papers.update(record).q_ref - plan.q_ref).max()
    assert moved > np.radians(0.04)  # the paper's law learns the start offset


def test_what_the_null_space_projection_removes_commands_no_torque():
    config = load_config("default")
    learner = make_learner(config, DESIRED)
    basis, weights = learner.null_space
    assert basis.shape[1] >= 1
    operator = command_torque_operator(
        learner.model, DESIRED.q, learner.kp, learner.kd, DESIRED.period
    )
    rng = np.random.default_rng(3)
    correction = zero_phase_lowpass(rng.standard_normal(DESIRED.q.shape), 10.0, 1000.0)
    correction += (basis @ rng.standard_normal(basis.shape[1])).reshape(correction.shape)
    removed = (basis @ (weights @ correction.reshape(-1)))
    torque = operator @ correction.reshape(-1)
    assert np.abs(operator @ removed).max() < 1e-3 * np.abs(torque).max()
    assert np.abs(removed).max() > 1e-3  # and it did remove something


def test_a_long_run_on_a_held_plant_stays_bounded():
    """200 trials on the exact arm with a zero-order hold and start states within the settle.

    The settle ends as soon as the start error is inside its threshold, so the error it leaves
    has a sign (the side the arm came from): here uniform in [0, 0.05] degrees. The paper's law
    as published learns that start error at t = 0 in every trial, so its reference walks away
    from the start state and its feedforward grows to hold the walk back; the default law
    stays where it converged.
    """
    limits = (60.0, 18.0)

    def soak(config, trials: int) -> tuple[list[float], list[float], list[float]]:
        rng = np.random.default_rng(0)
        learner = make_learner(config, DESIRED)
        plan, errors, torques, walks = learner.first_plan(), [], [], []
        for _ in range(trials):
            start = DESIRED.start + np.radians(rng.uniform(0.0, 0.05, 2))
            record = play(plan, TRUE_VERTICAL, hold="zero-order", q0=start, torque_limit=limits)
            errors.append(float(np.degrees(record.max_error()).max()))
            plan = learner.update(record)
            torques.append(float(np.abs(plan.tau_ff).max()))
            walks.append(float(np.degrees(np.abs(plan.q_ref[0] - DESIRED.q[0]).max())))
        return errors, torques, walks

    errors, torques, walks = soak(load_config("default"), 200)
    assert max(errors[12:]) < 0.1
    assert max(torques) < limits[0]
    assert abs(walks[-1] - walks[50]) < 0.1  # the reference at t = 0 stays where it settled
    errors, torques, walks = soak(load_config("default").replace(**PAPERS_LAW), 200)
    assert walks[-1] > 3.0 and walks[-1] > 2 * walks[50]  # walking, linearly
    assert torques[-1] > limits[0]


def test_records_that_must_not_be_learned_from_are_refused():
    learner = make_learner(paper_config(), DESIRED)
    record = play(learner.first_plan())
    record.aborted, record.abort_reason = True, "torque limit"
    with pytest.raises(ValueError, match="aborted"):
        learner.update(record)
    record = play(learner.first_plan())
    record.progress[0] = 10
    with pytest.raises(RecordNotLearnable, match="incomplete"):
        learner.update(record)
    record = play(learner.first_plan())
    record.qd[3, 0] = np.nan
    with pytest.raises(RecordNotLearnable, match="non-finite"):
        learner.update(record)
    short = paper_path(0.5, 1000.0, 2)
    with pytest.raises(RecordNotLearnable, match=r"record.q: shape \(1001, 2\), this run needs"):
        make_learner(paper_config(), short).update(play(learner.first_plan()))
    # A plan of the right shape against another path (a record rebuilt from another run).
    record = play(learner.first_plan())
    record.desired = short
    with pytest.raises(RecordNotLearnable, match=r"record.plan: not shaped \(1001, 2\) like"):
        learner.update(record)


def test_bad_learner_configs_are_config_errors():
    with pytest.raises(ConfigError, match="Nyquist"):
        make_learner(paper_config(**{"learning.filter_hz": 600.0}), DESIRED)
    with pytest.raises(ConfigError, match="too short to filter"):
        make_learner(paper_config(**{"learning.filter_hz": 2.0}), DESIRED)
    with pytest.raises(ConfigError, match="lead_ticks"):
        make_learner(paper_config(**{"learning.lead_ticks": 5000}), DESIRED)
    with pytest.raises(ConfigError, match="joints"):
        make_learner(paper_config(), paper_path(1.0, 1000.0, 3))
    with pytest.raises(ConfigError, match="too short to filter"):
        make_learner(paper_config(**{"learning.filter_hz": 0.5}), DESIRED)
    # The learner checks what it is given itself, also a config built around the validation.
    config = paper_config()
    bad_law = dataclasses.replace(config, learning=dataclasses.replace(config.learning, law="pid"))
    with pytest.raises(ConfigError,
                       match="must be one of mac, norm-optimal, arimoto-d, arimoto-pd, got .pid."):
        make_learner(bad_law, DESIRED)
    short_s = dataclasses.replace(config, learning=dataclasses.replace(config.learning, s=[0.5]))
    with pytest.raises(ConfigError, match=r"learning.s: needs one entry per joint \(2\)"):
        make_learner(short_s, DESIRED)


def test_the_learners_gains_cannot_be_changed_behind_its_back():
    learner = make_learner(paper_config(), DESIRED)
    with pytest.raises(ValueError, match="read-only"):
        learner.s[0] = 2.0


def test_a_q_filter_below_one_hertz_still_filters():
    # A slow filter on a long path (10 s, 100 Hz): it is applied, not skipped as "off".
    desired = paper_path(10.0, 100.0, 2)
    config = paper_config(**{"learning.filter_hz": 0.8, "loop.rate_hz": 100.0})
    outputs = []
    for hz in (0.8, 0.0):
        learner = make_learner(config.replace(**{"learning.filter_hz": hz}), desired)
        plan = learner.first_plan()
        record = Record.allocate(plan, desired)
        record.q[:] = desired.q + 0.01 * np.sin(40.0 * desired.t)[:, None]
        record.qd[:] = time_derivative(record.q, desired.period)
        record.progress[0] = plan.ticks
        outputs.append(learner.update(record).q_ref)
    assert np.abs(outputs[0] - outputs[1]).max() > 1e-3
