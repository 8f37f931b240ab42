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
not depend on. ``waypoint_path`` therefore joins rest-to-rest segments, each time-optimal and
jerk-limited, with its duration rounded up to whole ticks (ruckig's discrete durations), so the
arm stops exactly at every waypoint, on a tick. The path is slower than a pass-through one but
every waypoint is reached exactly and every segment respects the limits.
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
) -> DesiredPath:
    """Joint waypoints turned into a jerk-limited desired path ``xD`` (with ``qdd``).

    The path starts at rest at the first point and ends at rest at the last; it stops at every
    intermediate point (rest-to-rest segments, see the module docstring), each segment
    time-optimal within the per-joint limits and lasting a whole number of ticks, so every
    waypoint is a sample of the path.

    Parameters
    ----------
    points:
        Waypoints, shape (P, n) with P >= 2, rad.
    velocity, acceleration, jerk:
        Per-joint limits (rad/s, rad/s^2, rad/s^3), shape (n,) or scalars.
    rate_hz:
        Sampling rate of the path (the loop rate).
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
    v_max = _limit(velocity, "velocity", n).tolist()
    a_max = _limit(acceleration, "acceleration", n).tolist()
    j_max = _limit(jerk, "jerk", n).tolist()
    # Discrete durations: every segment lasts a whole number of ticks, so it ends on a sample.
    otg = Ruckig(n, 1.0 / rate)
    qs, qds, qdds = [], [], []
    for i in range(waypoints.shape[0] - 1):
        inp = _input(n, waypoints[i], np.zeros(n), None)
        inp.target_position = waypoints[i + 1].tolist()
        inp.target_velocity = [0.0] * n
        inp.target_acceleration = [0.0] * n
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = v_max, a_max, j_max
        inp.duration_discretization = DurationDiscretization.Discrete
        trajectory = _calculate(otg, inp, f"the segment from waypoint {i} to {i + 1}")
        segment_ticks = round(trajectory.duration * rate)
        if segment_ticks == 0:
            continue  # a repeated waypoint: nothing to move
        # Rows 0 .. segment_ticks - 1; the segment's end is the next segment's first row.
        _, q, qd, qdd = _sample(trajectory, rate, n, ticks=segment_ticks)
        qs.append(q)
        qds.append(qd)
        qdds.append(qdd)
    if not qs:
        raise BadInput("motion: the waypoints are all the same point: there is no path")
    end = waypoints[-1][None, :]
    qs.append(end)
    qds.append(np.zeros((1, n)))
    qdds.append(np.zeros((1, n)))
    q_path = np.concatenate(qs)
    t = np.arange(q_path.shape[0]) / rate
    return DesiredPath(t=t, q=q_path, qd=np.concatenate(qds), qdd=np.concatenate(qdds))
