"""Ruckig motions: within velocity, acceleration and jerk limits, ending where they should."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.errors import BadInput
from runtime.paths.motion import brake, move_to, waypoint_path
from runtime.trial import DesiredPath

RATE = 1000.0
V = np.array([2.0, 1.5])
A = np.array([8.0, 6.0])
J = np.array([80.0, 60.0])
SLACK = 1 + 1e-9


def assert_within_limits(qd, qdd, velocity=None, acceleration=A, jerk=J):
    if velocity is not None:
        assert np.all(np.abs(qd) <= velocity * SLACK), np.abs(qd).max(axis=0)
    assert np.all(np.abs(qdd) <= acceleration * SLACK), np.abs(qdd).max(axis=0)
    # The jerk between samples, by finite differences of the sampled acceleration.
    jerk_estimate = np.abs(np.diff(qdd, axis=0)) * RATE
    assert np.all(jerk_estimate <= jerk * SLACK + 1e-6), jerk_estimate.max(axis=0)


def assert_consistent(t, q, qd, qdd):
    """Velocity and acceleration are the derivatives of the sampled position."""
    np.testing.assert_allclose(np.diff(t), 1 / RATE)
    np.testing.assert_allclose(np.gradient(q, t, axis=0)[1:-1], qd[1:-1], atol=2e-3)
    np.testing.assert_allclose(np.gradient(qd, t, axis=0)[1:-1], qdd[1:-1], atol=0.1)


@pytest.mark.parametrize(
    "q_from, qd_from, q_to",
    [
        ([0.0, 0.0], [0.0, 0.0], [1.0, -0.5]),
        ([0.3, -0.2], [1.0, -1.2], [-0.4, 0.6]),  # moving away from the target at the start
        ([0.5, 0.5], [0.0, 0.0], [0.5, 0.5]),  # already there
    ],
)
def test_move_to_ends_at_the_target_at_rest_within_limits(q_from, qd_from, q_to):
    t, q, qd, qdd = move_to(q_from, qd_from, q_to, V, A, J, RATE)
    assert t[0] == 0.0 and q.shape == qd.shape == qdd.shape == (t.shape[0], 2)
    np.testing.assert_allclose(q[0], q_from, atol=1e-12)
    np.testing.assert_allclose(qd[0], qd_from, atol=1e-12)
    np.testing.assert_allclose(q[-1], q_to, atol=1e-9)
    np.testing.assert_allclose(qd[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(qdd[-1], 0.0, atol=1e-9)
    assert_within_limits(qd, qdd, velocity=V)
    if t.shape[0] > 3:
        assert_consistent(t, q, qd, qdd)


def test_move_to_is_time_optimal():
    # One joint, a long move that reaches every limit: the textbook seven-phase profile lasts
    # D / v + v / a + a / j.
    distance, v, a, j = 2.0, 2.0, 8.0, 80.0
    t, q, _, _ = move_to([0.0], [0.0], [distance], v, a, j, RATE)
    optimum = distance / v + v / a + a / j
    assert t[-1] == pytest.approx(np.ceil(optimum * RATE) / RATE)
    assert np.abs(q[:-1, 0] - distance).min() > 0  # it only arrives at the end


def test_move_to_brakes_a_start_above_the_velocity_limit_into_it():
    t, q, qd, qdd = move_to([0.0, 0.0], [3.0, 0.0], [1.0, 0.0], V, A, J, RATE)
    np.testing.assert_allclose(q[-1], [1.0, 0.0], atol=1e-9)
    assert_within_limits(qd, qdd)  # acceleration and jerk limits hold throughout


def test_move_to_accepts_a_start_acceleration():
    _, _, _, qdd = move_to([0.0, 0.0], [0.0, 0.0], [1.0, 1.0], V, A, J, RATE, qdd_from=[2.0, -1.0])
    np.testing.assert_allclose(qdd[0], [2.0, -1.0], atol=1e-12)


def test_brake_comes_to_rest_within_limits():
    q_from, qd_from = np.array([0.2, -0.1]), np.array([3.0, -2.0])
    t, q, qd, qdd = brake(q_from, qd_from, A, J, RATE)
    np.testing.assert_allclose(q[0], q_from, atol=1e-12)
    np.testing.assert_allclose(qd[-1], 0.0, atol=1e-9)
    np.testing.assert_allclose(qdd[-1], 0.0, atol=1e-9)
    assert_within_limits(qd, qdd)
    assert_consistent(t, q, qd, qdd)
    # It keeps going the way it was going until it stops: no reversal.
    assert np.all(qd[:, 0] >= -1e-9) and np.all(qd[:, 1] <= 1e-9)
    assert q[-1, 0] > q_from[0] and q[-1, 1] < q_from[1]
    # Time-optimal within the limits: the shoulder needs v/a + a/j to shed 3 rad/s at 8 rad/s^2.
    assert t[-1] <= np.ceil((3.0 / 8.0 + 8.0 / 80.0) * RATE) / RATE + 1e-12


def test_brake_at_rest_is_a_single_sample():
    t, q, qd, _ = brake([0.1, 0.2], [0.0, 0.0], A, J, RATE)
    assert t.shape == (1,)
    np.testing.assert_allclose(q[0], [0.1, 0.2])


POINTS = np.array([[0.0, 0.0], [0.8, -0.6], [0.3, 0.9], [0.0, 0.0]])


def test_waypoint_path_passes_through_every_waypoint_at_rest():
    path = waypoint_path(POINTS, V, A, J, RATE)
    assert isinstance(path, DesiredPath)
    np.testing.assert_allclose(path.t, np.arange(path.ticks) / RATE)
    np.testing.assert_allclose(path.q[0], POINTS[0], atol=0)
    np.testing.assert_allclose(path.q[-1], POINTS[-1], atol=0)
    for point in POINTS[1:-1]:
        hits = np.flatnonzero(np.abs(path.q - point).max(axis=1) < 1e-9)
        assert hits.size >= 1, f"the path misses {point}"
        np.testing.assert_allclose(path.qd[hits[0]], 0.0, atol=1e-9)
    # Visited in order.
    order = [int(np.abs(path.q - p).max(axis=1).argmin()) for p in POINTS[1:-1]]
    assert order == sorted(order) and 0 < order[0]
    assert_within_limits(path.qd, path.qdd, velocity=V)
    assert_consistent(path.t, path.q, path.qd, path.qdd)


def test_waypoint_path_segments_are_time_optimal_and_whole_ticks():
    path = waypoint_path(POINTS, V, A, J, RATE)
    durations = []
    for a, b in zip(POINTS[:-1], POINTS[1:], strict=True):
        t, *_ = move_to(a, [0, 0], b, V, A, J, RATE)
        durations.append(t[-1])
    # Each segment takes the optimal rest-to-rest time, rounded up to whole ticks.
    assert path.t[-1] == pytest.approx(sum(durations), abs=len(durations) / RATE)
    assert path.t[-1] >= sum(durations) - 1e-12


ONWARD = np.array([[0.0, 0.0], [0.5, 0.2], [1.0, 0.6], [1.5, 0.3], [0.0, 0.0]])


def test_pass_through_path_crosses_waypoints_in_motion_within_limits():
    stop = waypoint_path(ONWARD, V, A, J, RATE)
    path = waypoint_path(ONWARD, V, A, J, RATE, pass_through=True)
    np.testing.assert_allclose(path.q[[0, -1]], ONWARD[[0, -1]], atol=0)
    np.testing.assert_allclose(path.qd[[0, -1]], 0.0, atol=0)
    crossings = []
    for point in ONWARD[1:-1]:
        hits = np.flatnonzero(np.abs(path.q - point).max(axis=1) < 1e-9)
        assert hits.size == 1, f"the path misses {point}"
        crossings.append(path.qd[hits[0]])
    crossings = np.array(crossings)
    # Shoulder keeps rising through waypoints 1 and 2: it crosses them moving, at positive speed.
    assert np.all(crossings[:2, 0] > 0.1)
    # Elbow reverses at waypoint 2 (0.6 is its peak): it stops there.
    assert abs(crossings[1, 1]) < 1e-9
    assert_within_limits(path.qd, path.qdd, velocity=V)
    assert_consistent(path.t, path.q, path.qd, path.qdd)  # no velocity jumps at the joins
    assert path.t[-1] < stop.t[-1]  # not stopping is faster


def test_waypoint_path_skips_repeated_points():
    twice = np.array([[0.0, 0.0], [0.5, 0.5], [0.5, 0.5], [0.0, 0.0]])
    once = np.array([[0.0, 0.0], [0.5, 0.5], [0.0, 0.0]])
    np.testing.assert_array_equal(
        waypoint_path(twice, V, A, J, RATE).q, waypoint_path(once, V, A, J, RATE).q
    )


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: move_to([0, 0], [0, 0], [1, np.nan], V, A, J, RATE), "q_to must be finite"),
        (lambda: move_to([0, 0], [0, 0], [1, 1, 1], V, A, J, RATE), "q_to must have shape"),
        (lambda: move_to([0, 0], [0, 0], [1, 1], [1.0, 0.0], A, J, RATE), "velocity"),
        (lambda: move_to([0, 0], [0, 0], [1, 1], V, A, [1.0], RATE), "jerk needs one value"),
        (lambda: move_to([0], [0], [1e300], 1.0, 1.0, 1.0, RATE), "ruckig cannot compute"),
        (lambda: move_to([0], [0], [10.0], 1e-6, 1.0, 1.0, RATE), "would last"),
        (lambda: brake([0, 0], [1, 1], A, J, 0.0), "rate_hz"),
        (lambda: brake([0, 0], [1, np.inf], A, J, RATE), "qd_from must be finite"),
        (lambda: waypoint_path([[0.0, 0.0]], V, A, J, RATE), "P >= 2"),
        (lambda: waypoint_path([[0.0, 0.0], [0.0, 0.0]], V, A, J, RATE), "same point"),
        (lambda: waypoint_path([[0.0, 0.0], [1.0]], V, A, J, RATE), "table of numbers"),
    ],
)
def test_bad_input_is_a_clear_error(call, match):
    with pytest.raises(BadInput, match=match):
        call()
