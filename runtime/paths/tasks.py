"""Desired paths ``xD(t)`` of the paper, sampled at the loop rate with closed-form derivatives.

- Example 1 (eq. 16): the state ``xD(t) = [t^3 (4 - 3t), 12 t^2 (1 - t)]`` on ``[0, 1]`` and its
  time derivative, for the linear time-varying plant.
- Example 2 (eq. 23): ``thetaD_i(t) = -5/3 t^3 + 5/2 t^2`` on every joint. ``paper_path``
  stretches it over a duration ``T``: ``theta(t) = p(t / T)``, so ``thetadot = p'(t/T) / T`` and
  ``thetaddot = p''(t/T) / T^2`` are exact; the path starts and ends at rest either way.

Samples are ``t_i = i / rate_hz`` for ``i = 0 .. N`` with ``N = round(T * rate_hz)``; the path is
scaled over ``N / rate_hz`` so that its last sample is exactly its end.
"""

from __future__ import annotations

import numpy as np

from runtime.errors import ConfigError
from runtime.trial import DesiredPath


def sample_times(duration: float, rate_hz: float) -> np.ndarray:
    """``t_i = i / rate_hz``, ``i = 0 .. round(duration * rate_hz)``, s.

    Raises ``ConfigError`` unless at least two control periods fit in ``duration``.
    """
    if not (np.isfinite(duration) and np.isfinite(rate_hz)) or duration <= 0 or rate_hz <= 0:
        raise ConfigError(
            f"task: duration and rate must be positive, got {duration} s at {rate_hz} Hz"
        )
    intervals = int(round(duration * rate_hz))
    if intervals < 2:
        raise ConfigError(
            f"task.duration: {duration} s at {rate_hz} Hz is fewer than two control periods"
        )
    return np.arange(intervals + 1) / rate_hz


def paper_joint_path(tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. (23) in normalised time ``tau`` in [0, 1]: ``p, dp/dtau, d^2p/dtau^2``."""
    p = -5.0 / 3.0 * tau**3 + 2.5 * tau**2
    dp = -5.0 * tau**2 + 5.0 * tau
    ddp = -10.0 * tau + 5.0
    return p, dp, ddp


def paper_path(duration: float, rate_hz: float, joints: int) -> DesiredPath:
    """Eq. (23) on each of ``joints`` joints over ``duration`` seconds, sampled at ``rate_hz``.

    Angles in rad from the start configuration 0 (the paper's angles from the horizontal), to
    ``5/6`` rad at the end. Example: ``paper_path(1.0, 1000.0, 2)`` is the paper's Example 2 path.
    """
    if joints < 1:
        raise ConfigError(f"arm.joints: at least one joint is needed, got {joints}")
    t = sample_times(duration, rate_hz)
    span = t[-1]
    p, dp, ddp = paper_joint_path(t / span)
    columns = (joints,)
    return DesiredPath(
        t=t,
        q=np.tile(p[:, None], columns),
        qd=np.tile((dp / span)[:, None], columns),
        qdd=np.tile((ddp / span**2)[:, None], columns),
    )


def example1_state(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (16): the desired state ``xD(t)`` of Example 1 and its derivative, each (len(t), 2).

    ``xD^2 = d/dt xD^1``, so the path is consistent with the plant's first row ``x1' = x2``.
    """
    x1 = t**3 * (4.0 - 3.0 * t)
    x2 = 12.0 * t**2 * (1.0 - t)
    x2_dot = 24.0 * t - 36.0 * t**2
    return np.stack([x1, x2], axis=-1), np.stack([x2, x2_dot], axis=-1)
