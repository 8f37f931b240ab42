"""Per-tick safety checks: position window, speed, torque, tracking-error envelope, non-finite.

``SafetyMonitor.check`` runs on the loop's tick path, so it works on plain Python floats (for a
handful of joints a comparison chain on floats is several times cheaper than numpy calls on tiny
arrays) and builds a message only when something is wrong. Every comparison is written as
``lo <= x <= hi`` so that a NaN, which compares false with everything, fails it too.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from drivers.base import JointLimits


class SafetyMonitor:
    """Checks one tick's measured state against the arm's limits and a reference path.

    ``envelope`` is the largest tracking error allowed (rad); ``torque_margin`` scales the
    torque limit for the measured torque (drivers clamp what they command, so a measured torque
    beyond the limit means something outside the command, a collision or a fault).
    """

    def __init__(
        self,
        limits: JointLimits,
        envelope: float,
        torque_margin: float = 1.0,
        joint_names: Sequence[str] | None = None,
    ) -> None:
        n = limits.joints
        self.names = tuple(joint_names) if joint_names else tuple(f"joint {j}" for j in range(n))
        self.q_lo = tuple(float(x) for x in limits.position_min)
        self.q_hi = tuple(float(x) for x in limits.position_max)
        self.qd_max = tuple(float(x) for x in limits.velocity)
        # A small allowance for the torque a driver reports after clamping (rounding, CAN
        # quantisation): one part in a thousand.
        self.tau_max = tuple(float(x) * torque_margin * 1.001 for x in limits.torque)
        self.envelope = float(envelope)
        self.joints = range(n)

    def check(
        self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, reference: np.ndarray
    ) -> str | None:
        """None when the tick is safe, else a one-line reason."""
        qs, qds, taus, refs = q.tolist(), qd.tolist(), tau.tolist(), reference.tolist()
        env = self.envelope
        for j in self.joints:
            x = qs[j]
            if not (self.q_lo[j] <= x <= self.q_hi[j]):
                return self._why(j, "position", x, f"[{self.q_lo[j]:g}, {self.q_hi[j]:g}] rad")
            v = qds[j]
            vmax = self.qd_max[j]
            if not (-vmax <= v <= vmax):
                return self._why(j, "velocity", v, f"+-{vmax:g} rad/s")
            t = taus[j]
            tmax = self.tau_max[j]
            if not (-tmax <= t <= tmax):
                return self._why(j, "torque", t, f"+-{tmax:.4g} N m")
            e = refs[j] - x
            if not (-env <= e <= env):
                return self._why(j, "tracking error", e, f"envelope +-{math.degrees(env):.3g} deg")
        return None

    def _why(self, j: int, what: str, value: float, limit: str) -> str:
        if not math.isfinite(value):
            return f"{self.names[j]}: non-finite {what} ({value})"
        return f"{self.names[j]}: {what} {value:.4g} outside {limit}"
