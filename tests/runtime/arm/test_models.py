"""Models g: the two-link arm (eqs. 20, 22 corrected, 25), the LTV inverse (9), make_model."""

import numpy as np
import pytest

from runtime.arm.models import (
    ArmStateSpace,
    LinearTimeVaryingInverse,
    PolynomialMatrix,
    TwoLinkArm,
    make_model,
)
from runtime.config import load_config
from runtime.errors import ConfigError
from runtime.learning import time_derivative
from runtime.paper.plants import LinearTimeVaryingPlant
from runtime.paths.tasks import sample_times

TRUE = TwoLinkArm(m1=2.0, m2=2.0, l=0.5)


ARMS = [TRUE, TwoLinkArm(m1=1.5, m2=1.5, l=0.4), TwoLinkArm(3.0, 0.5, 1.2)]


@pytest.mark.parametrize("arm", ARMS)
def test_mass_matrix_is_symmetric_positive_definite(arm):
    q = np.random.default_rng(7).uniform(-np.pi, np.pi, size=(500, 2))
    d = arm.mass_matrix(q)
    assert d.shape == (500, 2, 2)
    np.testing.assert_array_equal(d, np.swapaxes(d, -1, -2))
    assert np.all(np.linalg.eigvalsh(d) > 0)


def test_torques_match_the_equations_at_hand_computed_points():
    # m = 2 kg, l = 0.5 m: m l^2 = 0.5. At theta = 0 (c2 = 1): D11 = 0.5/3 + 4*0.5/3 + 0.5 = 4/3,
    # D12 = 0.5/3 + 0.5/2 = 5/12, D22 = 1/6.
    zero = np.zeros((1, 2))
    tau = TRUE.inverse_dynamics(zero, zero, np.array([[1.0, 0.0]]))
    gravity = 2 * 9.81 * 0.5 / 2 * 2 + 2 * 9.81 * 0.5  # m1 g l/2 + m2 g l/2 + m2 g l at c = 1
    np.testing.assert_allclose(tau, [[4 / 3 + gravity, 5 / 12 + 2 * 9.81 * 0.5 / 2]])
    # Horizontal plane, elbow at 90 degrees (c2 = 0, s2 = 1), thetadot = (1, 2), no acceleration:
    # H1 = -0.5 * 4 / 2 - 0.5 * 1 * 2 = -2, H2 = 0.5 * 1 / 2 = 0.25.
    flat = TwoLinkArm(2.0, 2.0, 0.5, gravity=0.0)
    q = np.array([[0.3, np.pi / 2]])
    tau = flat.inverse_dynamics(q, np.array([[1.0, 2.0]]), np.zeros((1, 2)))
    np.testing.assert_allclose(tau, [[-2.0, 0.25]], atol=1e-12)
    # Gravity with the shoulder pointing straight up and the forearm horizontal: c1 = 0, c12 = 1.
    tau = TRUE.gravity_torque(np.array([[np.pi / 2, -np.pi / 2]]))
    np.testing.assert_allclose(tau, [[2 * 9.81 * 0.5 / 2, 2 * 9.81 * 0.5 / 2]], atol=1e-12)


def test_inertia_only_model_is_eq_25():
    model = TwoLinkArm(1.5, 1.5, 0.4, inertia_only=True)
    rng = np.random.default_rng(1)
    q, qd, qdd = rng.normal(size=(3, 50, 2))
    expected = np.einsum("nij,nj->ni", model.mass_matrix(q), qdd)
    np.testing.assert_allclose(model.inverse_dynamics(q, qd, qdd), expected)
    # Table I's model has 0.48 times the true inertia everywhere (m l^2: 0.24 against 0.5).
    np.testing.assert_allclose(model.mass_matrix(q), 0.48 * TRUE.mass_matrix(q))


def test_forward_dynamics_inverts_inverse_dynamics():
    rng = np.random.default_rng(2)
    q, qd, qdd = rng.normal(size=(3, 100, 2))
    tau = TRUE.inverse_dynamics(q, qd, qdd)
    np.testing.assert_allclose(TRUE.forward_dynamics(q, qd, tau), qdd, atol=1e-10)


def test_arm_state_space_inverse_reads_the_velocity_half():
    arm = TwoLinkArm(gravity=0.0)
    rng = np.random.default_rng(3)
    q, qd, qdd = rng.normal(size=(3, 20, 2))
    x = np.hstack([q, qd])
    z = np.hstack([rng.normal(size=(20, 2)), qdd])  # the position half of z is not used
    u = ArmStateSpace(arm, 2).inverse(x, z)
    np.testing.assert_allclose(u, arm.inverse_dynamics(q, qd, qdd))


def test_polynomial_matrix_evaluates_example_1s_a_of_t():
    A = PolynomialMatrix(np.array([[[0, 1], [-2, -3]], [[0, 0], [-5, -2]]], dtype=float))
    values = A(np.array([0.0, 0.5, 1.0]))
    assert values.shape == (3, 2, 2)
    np.testing.assert_allclose(values[1], [[0, 1], [-(2 + 2.5), -(3 + 1)]])
    np.testing.assert_allclose(values[2], [[0, 1], [-7, -5]])
    with pytest.raises(ConfigError):
        PolynomialMatrix(np.ones((2, 2)))


def test_ltv_inverse_recovers_a_known_input_from_its_own_trajectory():
    A = PolynomialMatrix(np.array([[[0, 1], [-2, -3]], [[0, 0], [-5, -2]]], dtype=float))
    B = PolynomialMatrix(np.array([[[0.0], [1.0]], [[0.0], [0.5]]]))  # B(t) = [0, 1 + t/2]
    t = sample_times(1.0, 1000.0)
    u = (np.sin(2 * np.pi * t) + 0.5 * t**2)[:, None]
    x = LinearTimeVaryingPlant(A, B).simulate(t, u, np.array([0.2, -0.1]))
    inverse = LinearTimeVaryingInverse.from_polynomials(A, B, t)
    recovered = inverse.inverse(x, time_derivative(x, 1e-3))
    assert recovered.shape == (1001, 1)
    np.testing.assert_allclose(recovered, u, atol=1e-4)


def test_ltv_inverse_is_least_squares_and_rejects_rank_deficient_inputs():
    AM = np.zeros((11, 2, 2))
    BM = np.broadcast_to(np.array([[0.0], [0.5]]), (11, 2, 1))
    z = np.column_stack([np.full(11, 7.0), np.full(11, 1.0)])  # first row unreachable: ignored
    np.testing.assert_allclose(LinearTimeVaryingInverse(AM, BM).inverse(np.zeros((11, 2)), z), 2.0)
    with pytest.raises(ConfigError, match="rank"):
        LinearTimeVaryingInverse(AM, np.zeros((11, 2, 1)))
    with pytest.raises(ConfigError):
        LinearTimeVaryingInverse(AM, np.zeros((10, 2, 1)))


def test_make_model_follows_the_config():
    paper = make_model(load_config("paper-example-2"))
    assert paper == TwoLinkArm(1.5, 1.5, 0.4, gravity=0.0, inertia_only=True)
    vertical = make_model(load_config("default").replace(**{"model.kind": "two-link"}))
    assert vertical == TwoLinkArm(1.5, 1.5, 0.4, gravity=9.81, inertia_only=False)
