"""Time-optimal, jerk-limited joint motions by ruckig, sampled at the loop rate.

Three motions, each computed offline (between trials) and returned as whole arrays:

- ``move_to``: from any state to rest at a target (the reset move back to the start state).
- ``brake``: from any state to zero velocity (ruckig's velocity interface), after a safety abort.
- ``waypoint_path``: joint waypoints turned into a desired path ``xD`` (``DesiredPath``).

Samples are at ``t_k = k / rate_hz``, ``k = 0 .. K``, with ``t_K`` the first tick at or after the
motion's end, so the last row is the final state (ruckig holds it after the end). Arrays of
joint quantities are ``(K+1, n)``: rad, rad/s, rad/s^2.

Waypoints: the community edition of ruckig computes trajectories through intermediate waypoints
only through its cloud API (it prints a notice and needs the network), which a controller must
not depend on. ``waypoint_path`` therefore joins one local ruckig segment per pair of
waypoints, each time-optimal and jerk-limited for its boundary states, with its duration rounded
up to whole ticks (ruckig's discrete durations), so every waypoint is reached exactly, on a tick,
and every segment respects the limits. By default the arm stops at every waypoint
(rest-to-rest); ``pass_through=True`` crosses them in motion with heuristic crossing velocities
(see ``waypoint_path``), faster but not the globally time-optimal pass-through path.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from ruckig import (
    ControlInterface,
    DurationDiscretization,
    InputParameter,
    Result,
    Ruckig,
    RuckigError,
    Trajectory,
)

from runtime.errors import BadInput
from runtime.trial import DesiredPath

ArrayLike = np.ndarray | Sequence[float] | float

MAX_DURATION_S = 3600.0
"""Longest motion computed: a longer one means limits far too low, and would fill the memory."""

Motion = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""``(t, q, qd, qdd)``: times (K+1,) in s and joint arrays (K+1, n)."""


def _state(x: ArrayLike, name: str, n: int | None = None) -> np.ndarray:
    a = np.atleast_1d(np.asarray(x, dtype=float))
    if a.ndim != 1 or (n is not None and a.shape[0] != n):
        want = f"({n},)" if n is not None else "one value per joint"
        raise BadInput(f"motion: {name} must have shape {want}, got {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise BadInput(f"motion: {name} must be finite, got {a.tolist()}")
    return a


def _limit(x: ArrayLike, name: str, n: int) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    a = np.full(n, float(a)) if a.ndim == 0 else a
    if a.shape != (n,):
        raise BadInput(f"motion: {name} needs one value per joint ({n}), got {a.shape}")
    if not np.all(np.isfinite(a) & (a > 0)):
        raise BadInput(f"motion: {name} must be finite and > 0, got {a.tolist()}")
    return a


def _rate(rate_hz: float) -> float:
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise BadInput(f"motion: rate_hz must be finite and > 0, got {rate_hz}")
    return float(rate_hz)


def _calculate(otg: Ruckig, inp: InputParameter, what: str) -> Trajectory:
    trajectory = Trajectory(inp.degrees_of_freedom)
    try:
        result = otg.calculate(inp, trajectory)
    except ValueError as exc:  # a result code the Python enum does not name
        raise BadInput(f"motion: ruckig cannot compute {what} ({exc})") from exc
    except RuckigError as exc:
        reason = str(exc).strip().splitlines()[0].removeprefix("[ruckig] ")
        reason = reason.strip().removesuffix(":").removesuffix(" input").replace("dof", "joint")
        raise BadInput(f"motion: ruckig cannot compute {what} ({reason})") from exc
    if result not in (Result.Working, Result.Finished):
        raise BadInput(f"motion: ruckig cannot compute {what} ({result.name})")
    if not trajectory.duration <= MAX_DURATION_S:
        raise BadInput(
            f"motion: {what} would last {trajectory.duration:.3g} s (over {MAX_DURATION_S:g} s):"
            " are the limits far too low?"
        )
    return trajectory


def _sample(trajectory: Trajectory, rate_hz: float, n: int, ticks: int | None = None) -> Motion:
    """Sample at ``k / rate_hz`` up to the first tick at or after the end (or ``ticks`` rows)."""
    if ticks is None:
        # A tiny slack keeps a duration that is a whole number of ticks from gaining one more.
        ticks = math.ceil(trajectory.duration * rate_hz - 1e-9) + 1
    t = np.arange(ticks) / rate_hz
    q, qd, qdd = np.empty((ticks, n)), np.empty((ticks, n)), np.empty((ticks, n))
    for k in range(ticks):
        q[k], qd[k], qdd[k] = trajectory.at_time(float(t[k]))
    return t, q, qd, qdd


def _input(n: int, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray | None) -> InputParameter:
    inp = InputParameter(n)
    inp.current_position = q.tolist()
    inp.current_velocity = qd.tolist()
    inp.current_acceleration = [0.0] * n if qdd is None else qdd.tolist()
    return inp


def move_to(
    q_from: ArrayLike,
    qd_from: ArrayLike,
    q_to: ArrayLike,
    velocity: ArrayLike,
    acceleration: ArrayLike,
    jerk: ArrayLike,
    rate_hz: float,
    *,
    qdd_from: ArrayLike | None = None,
) -> Motion:
    """A time-optimal, jerk-limited move from ``(q_from, qd_from)`` to rest at ``q_to``.

    Parameters
    ----------
    q_from, qd_from, q_to:
        Start positions (rad), start velocities (rad/s), target positions (rad), shape (n,).
    velocity, acceleration, jerk:
        Per-joint limits (rad/s, rad/s^2, rad/s^3), shape (n,) or a scalar for every joint.
        A start velocity above the limit is first braked into it by ruckig.
    rate_hz:
        Sampling rate (the loop rate).
    qdd_from:
        Start accelerations (rad/s^2), zero if not given.

    Returns
    -------
    ``(t, q, qd, qdd)``: t (K+1,) s from 0; q, qd, qdd (K+1, n). The last row is ``q_to`` at rest.

    Example
    -------
    >>> t, q, qd, qdd = move_to([0, 0], [0, 0], [1, -1], 2.0, 8.0, 80.0, 1000.0)
    >>> bool(abs(q[-1] - [1, -1]).max() < 1e-9)
    True
    """
    q0 = _state(q_from, "q_from")
    n = q0.shape[0]
    qd0 = _state(qd_from, "qd_from", n)
    qdd0 = None if qdd_from is None else _state(qdd_from, "qdd_from", n)
    target = _state(q_to, "q_to", n)
    rate = _rate(rate_hz)
    inp = _input(n, q0, qd0, qdd0)
    inp.target_position = target.tolist()
    inp.target_velocity = [0.0] * n
    inp.target_acceleration = [0.0] * n
    inp.max_velocity = _limit(velocity, "velocity", n).tolist()
    inp.max_acceleration = _limit(acceleration, "acceleration", n).tolist()
    inp.max_jerk = _limit(jerk, "jerk", n).tolist()
    trajectory = _calculate(Ruckig(n), inp, "the move")
    return _sample(trajectory, rate, n)


def brake(
    q_from: ArrayLike,
    qd_from: ArrayLike,
    acceleration: ArrayLike,
    jerk: ArrayLike,
    rate_hz: float,
    *,
    qdd_from: ArrayLike | None = None,
) -> Motion:
    """A time-optimal, jerk-limited stop from ``(q_from, qd_from)`` to zero velocity.

    Ruckig's velocity interface: the position is wherever the stop ends. Limits per joint
    (rad/s^2, rad/s^3) or scalars. Returns ``(t, q, qd, qdd)`` as ``move_to`` does; the last row
    is at rest.
    """
    q0 = _state(q_from, "q_from")
    n = q0.shape[0]
    qd0 = _state(qd_from, "qd_from", n)
    qdd0 = None if qdd_from is None else _state(qdd_from, "qdd_from", n)
    rate = _rate(rate_hz)
    inp = _input(n, q0, qd0, qdd0)
    inp.control_interface = ControlInterface.Velocity
    inp.target_velocity = [0.0] * n
    inp.target_acceleration = [0.0] * n
    inp.max_acceleration = _limit(acceleration, "acceleration", n).tolist()
    inp.max_jerk = _limit(jerk, "jerk", n).tolist()
    trajectory = _calculate(Ruckig(n), inp, "the stop")
    return _sample(trajectory, rate, n)


def waypoint_path(
    points: Sequence[Sequence[float]] | np.ndarray,
    velocity: ArrayLike,
    acceleration: ArrayLike,
    jerk: ArrayLike,
    rate_hz: float,
    *,
    pass_through: bool = False,
) -> DesiredPath:
    """Joint waypoints turned into a jerk-limited desired path ``xD`` (with ``qdd``).

    The path starts at rest at the first point and ends at rest at the last. Between them it
    joins one ruckig segment per pair of waypoints, each time-optimal within the per-joint limits
    for its boundary states and lasting a whole number of ticks, so every waypoint is a sample of
    the path. Repeated waypoints are skipped.

    By default the path stops at every intermediate waypoint (rest-to-rest segments, see the
    module docstring). With ``pass_through=True`` it passes through them without stopping: a
    joint that keeps its direction at a waypoint crosses it at the mean of its two neighbouring
    segments' rest-to-rest average speeds (never above its velocity limit), a joint that
    reverses there stops; accelerations are zero at the waypoints, so position, velocity and
    acceleration stay continuous. That is a common heuristic, not ruckig's own pass-through
    optimisation (cloud-only in the community edition), but it is usually much faster.

    Parameters
    ----------
    points:
        Waypoints, shape (P, n) with P >= 2, rad.
    velocity, acceleration, jerk:
        Per-joint limits (rad/s, rad/s^2, rad/s^3), shape (n,) or scalars.
    rate_hz:
        Sampling rate of the path (the loop rate).
    pass_through:
        Cross intermediate waypoints in motion instead of stopping at each.
    """
    try:
        waypoints = np.asarray(points, dtype=float)
    except ValueError as exc:
        raise BadInput(f"motion: waypoints must be a (P, n) table of numbers: {exc}") from exc
    if waypoints.ndim != 2 or waypoints.shape[0] < 2 or waypoints.shape[1] < 1:
        raise BadInput(
            f"motion: waypoints must have shape (P, n) with P >= 2, got {waypoints.shape}"
        )
    if not np.all(np.isfinite(waypoints)):
        raise BadInput("motion: waypoints must be finite")
    n = waypoints.shape[1]
    rate = _rate(rate_hz)
    limits = (
        _limit(velocity, "velocity", n).tolist(),
        _limit(acceleration, "acceleration", n).tolist(),
        _limit(jerk, "jerk", n).tolist(),
    )
    moves = np.any(np.diff(waypoints, axis=0) != 0, axis=1)
    if not np.any(moves):
        raise BadInput("motion: the waypoints are all the same point: there is no path")
    waypoints = waypoints[np.concatenate([[True], moves])]
    crossing = np.zeros_like(waypoints)  # velocity at each waypoint, rad/s
    if pass_through and waypoints.shape[0] > 2:
        crossing[1:-1] = _crossing_velocities(waypoints, limits)
    # Discrete durations: every segment lasts a whole number of ticks, so it ends on a sample.
    otg = Ruckig(n, 1.0 / rate)
    qs, qds, qdds = [], [], []
    for i in range(waypoints.shape[0] - 1):
        trajectory = _segment(
            otg, waypoints[i], crossing[i], waypoints[i + 1], crossing[i + 1], limits,
            DurationDiscretization.Discrete, f"the segment from waypoint {i} to {i + 1}",
        )
        # Rows 0 .. ticks - 1; the segment's end is the next segment's first row.
        _, q, qd, qdd = _sample(trajectory, rate, n, ticks=round(trajectory.duration * rate))
        qs.append(q)
        qds.append(qd)
        qdds.append(qdd)
    qs.append(waypoints[-1][None, :])
    qds.append(np.zeros((1, n)))
    qdds.append(np.zeros((1, n)))
    q_path = np.concatenate(qs)
    t = np.arange(q_path.shape[0]) / rate
    return DesiredPath(t=t, q=q_path, qd=np.concatenate(qds), qdd=np.concatenate(qdds))


Limits = tuple[list[float], list[float], list[float]]


def _segment(
    otg: Ruckig,
    q0: np.ndarray,
    v0: np.ndarray,
    q1: np.ndarray,
    v1: np.ndarray,
    limits: Limits,
    discretization: DurationDiscretization,
    what: str,
) -> Trajectory:
    n = q0.shape[0]
    inp = _input(n, q0, v0, None)
    inp.target_position = q1.tolist()
    inp.target_velocity = v1.tolist()
    inp.target_acceleration = [0.0] * n
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = limits
    inp.duration_discretization = discretization
    return _calculate(otg, inp, what)


def _crossing_velocities(waypoints: np.ndarray, limits: Limits) -> np.ndarray:
    """Velocities at the intermediate waypoints, (P-2, n): see ``waypoint_path``."""
    n = waypoints.shape[1]
    otg = Ruckig(n)
    rest = np.zeros(n)
    durations = np.array(
        [
            _segment(
                otg, a, rest, b, rest, limits, DurationDiscretization.Continuous,
                f"the segment ending at waypoint {i + 1}",
            ).duration
            for i, (a, b) in enumerate(zip(waypoints[:-1], waypoints[1:], strict=True))
        ]
    )
    mean_speed = np.diff(waypoints, axis=0) / durations[:, None]  # (P-1, n), within limits
    incoming, outgoing = mean_speed[:-1], mean_speed[1:]
    keeps_direction = incoming * outgoing > 0
    return np.where(keeps_direction, (incoming + outgoing) / 2, 0.0)
