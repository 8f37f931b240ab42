"""Learning laws on Plan/Record arrays: the paper's mac law, Arimoto's, the filter, purity."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.config import load_config
from runtime.errors import ConfigError
from runtime.learning import (
    RecordNotLearnable,
    learned_state,
    mac_input,
    make_learner,
    zero_phase_lowpass,
)
from runtime.models import LinearTimeVaryingInverse, PolynomialMatrix, TwoLinkArm
from runtime.paper.plants import LinearTimeVaryingPlant, TwoLinkPlant
from runtime.tasks import example1_state, paper_path, sample_times
from runtime.trial import Plan, Record

TRUE_FLAT = TwoLinkArm(2.0, 2.0, 0.5, gravity=0.0)
TRUE_VERTICAL = TwoLinkArm(2.0, 2.0, 0.5, gravity=9.81)
DESIRED = paper_path(1.0, 1000.0, 2)


def play(plan: Plan, arm: TwoLinkArm = TRUE_FLAT) -> Record:
    """One trial of ``plan`` on the simulated true arm, as the runtime's loop would record it."""
    q, qd, tau = TwoLinkPlant(arm).simulate(
        DESIRED.t, plan.tau_ff, plan.q_ref, plan.qd_ref, plan.kp, plan.kd, DESIRED.start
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
    learner = make_learner(paper_config(**{"learning.s": [1.0, 1.0]}), DESIRED, model=TRUE_FLAT)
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
    learner = make_learner(paper_config(), DESIRED)
    record0 = play(learner.first_plan())
    plan1 = learner.update(record0)
    np.testing.assert_allclose(plan1.q_ref, record0.q + s * (DESIRED.q - record0.q))
    np.testing.assert_allclose(plan1.qd_ref, record0.qd + s * (DESIRED.qd - record0.qd))
    record1 = play(plan1)
    plan2 = learner.update(record1)
    assert plan2.trial == 2
    np.testing.assert_allclose(plan2.q_ref, plan1.q_ref + s * (DESIRED.q - record1.q))
    # With impedance gains the base is the plan's reference from trial 0 on.
    stiff = make_learner(load_config("default"), DESIRED)
    plan0 = stiff.first_plan()
    record = play(plan0, TRUE_VERTICAL)
    np.testing.assert_allclose(stiff.update(record).q_ref, plan0.q_ref + s * (DESIRED.q - record.q))


def test_mac_tau_ff_is_the_model_of_the_learned_reference():
    learner = make_learner(paper_config(), DESIRED)
    plan = learner.update(play(learner.first_plan()))
    qdd = np.gradient(plan.qd_ref, DESIRED.period, axis=0, edge_order=2)
    np.testing.assert_allclose(plan.tau_ff, learner.model.inverse_dynamics(plan.q_ref, None, qdd))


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
    config = paper_config(**{"learning.filter_hz": 20.0})
    learner = make_learner(config, DESIRED)
    record = play(learner.first_plan())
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
        **{"learning.law": "arimoto-pd", "learning.gamma_d": [0.3, 0.2], "learning.gamma_p": [2, 1]}
    )
    learner = make_learner(config, DESIRED)
    plan0 = learner.first_plan()
    record = play(plan0)
    plan1 = learner.update(record)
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


def test_filter_removes_high_frequencies_of_the_update_without_delay():
    t = DESIRED.t
    slow = np.sin(2 * np.pi * 1.0 * t)
    fast = 0.1 * np.sin(2 * np.pi * 200.0 * t)
    filtered = zero_phase_lowpass((slow + fast)[:, None], 20.0, 1000.0)[:, 0]
    inner = slice(100, -100)
    assert np.abs(filtered - slow)[inner].max() < 2e-3  # no lag on the slow part, fast part gone
    learner = make_learner(paper_config(**{"learning.filter_hz": 20.0}), DESIRED)
    record = play(learner.first_plan())
    record.q[:] += 1e-3 * np.sin(2 * np.pi * 300.0 * t)[:, None]  # measurement ripple
    plain = make_learner(paper_config(), DESIRED).update(record)
    smooth = learner.update(record)
    ripple = lambda x: np.abs(np.diff(x, 2, axis=0)).max()  # noqa: E731
    assert ripple(smooth.q_ref) < ripple(plain.q_ref) / 10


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
    with pytest.raises(RecordNotLearnable, match="shape"):
        make_learner(paper_config(), short).update(play(learner.first_plan()))


def test_bad_learner_configs_are_config_errors():
    with pytest.raises(ConfigError, match="Nyquist"):
        make_learner(paper_config(**{"learning.filter_hz": 600.0}), DESIRED)
    with pytest.raises(ConfigError, match="joints"):
        make_learner(paper_config(), paper_path(1.0, 1000.0, 3))
