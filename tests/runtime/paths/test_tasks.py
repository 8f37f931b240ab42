"""The paper's desired paths: eq. (23) over any duration and eq. (16), with exact derivatives."""

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.paths.tasks import example1_state, paper_path, sample_times


def test_paper_path_is_eq_23_at_one_second():
    path = paper_path(1.0, 1000.0, 2)
    assert path.ticks == 1001 and path.joints == 2
    assert path.period == pytest.approx(1e-3)
    t = path.t
    expected = -5 / 3 * t**3 + 5 / 2 * t**2
    np.testing.assert_allclose(path.q, np.column_stack([expected, expected]), atol=1e-15)
    # Starts and ends at rest, from 0 to 5/6 rad, accelerating at +5 and -5 rad/s^2 at the ends.
    np.testing.assert_allclose(path.q[-1], [5 / 6, 5 / 6])
    np.testing.assert_allclose(path.qd[[0, -1]], 0.0, atol=1e-12)
    np.testing.assert_allclose(path.qdd[0], [5.0, 5.0])
    np.testing.assert_allclose(path.qdd[-1], [-5.0, -5.0])
    np.testing.assert_allclose(path.start, [0.0, 0.0])


@pytest.mark.parametrize("duration", [0.5, 2.0, 3.7])
def test_paper_path_scaled_in_time_keeps_its_derivatives_exact(duration):
    path = paper_path(duration, 500.0, 3)
    assert path.joints == 3
    assert path.t[-1] == pytest.approx(duration)
    np.testing.assert_allclose(path.q[-1], 5 / 6)
    # The closed-form derivatives agree with differentiating the samples, within the difference
    # rule's own error (a multiple of dt^2 times the third derivative -10 / T^3 of the cubic).
    dt = path.period
    bound = dt**2 * 10 / duration**3
    np.testing.assert_allclose(np.gradient(path.q, dt, axis=0, edge_order=2), path.qd, atol=bound)
    np.testing.assert_allclose(np.gradient(path.qd, dt, axis=0, edge_order=2), path.qdd, atol=1e-9)
    # Peak velocity of p(t/T) is p'(1/2) / T = 1.25 / T.
    assert path.qd.max() == pytest.approx(1.25 / duration, rel=1e-6)


def test_example1_state_is_eq_16_and_consistent():
    t = sample_times(1.0, 1000.0)
    x, x_rate = example1_state(t)
    np.testing.assert_allclose(x[-1], [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(x[:, 1], x_rate[:, 0])  # x2 = d/dt x1, as the plant's first row
    np.testing.assert_allclose(np.gradient(x, 1e-3, axis=0, edge_order=2), x_rate, atol=1e-4)
    assert x[:, 1].max() == pytest.approx(12 * (2 / 3) ** 2 / 3, rel=1e-5)  # at t = 2/3


@pytest.mark.parametrize(
    ("duration", "rate", "joints"),
    [(0.0, 1000.0, 2), (1.0, 0.0, 2), (0.001, 1000.0, 2), (float("nan"), 100.0, 2), (1.0, 10, 0)],
)
def test_bad_paths_are_config_errors(duration, rate, joints):
    with pytest.raises(ConfigError):
        paper_path(duration, rate, joints)
