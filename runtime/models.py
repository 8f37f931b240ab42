"""Inverse models ``g`` of the plant: the torques that produce a given motion.

Every model is vectorised over a whole trial: ``inverse_dynamics(q, qd, qdd)`` takes arrays of
shape (N+1, n) and returns the torques, (N+1, n), N m.

- ``TwoLinkArm``: the paper's two-link arm (PAPER.md, eqs. 20 and 22 as corrected), uniform links,
  angles from the horizontal; ``gravity = 0`` for the horizontal plane. ``inertia_only=True`` is
  the paper's model (25), ``tau = DM(theta) thetaddot``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY = 9.81


@dataclass(frozen=True)
class TwoLinkArm:
    """Two uniform links of masses ``m1, m2`` (kg) and common length ``l`` (m).

    ``gravity`` is the acceleration acting in the plane of motion (9.81 in a vertical plane,
    0 in a horizontal one). ``inertia_only`` drops the Coriolis/centrifugal and gravity terms.
    """

    m1: float = 2.0
    m2: float = 2.0
    l: float = 0.5  # noqa: E741 - the paper's symbol
    gravity: float = GRAVITY
    inertia_only: bool = False

    joints = 2

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """``D(theta)``, shape (..., 2, 2), for joint angles of shape (..., 2)."""
        m1, m2, l2 = self.m1, self.m2, self.l**2
        c2 = np.cos(q[..., 1])
        d11 = m1 * l2 / 3 + 4 * m2 * l2 / 3 + m2 * c2 * l2
        d12 = m2 * l2 / 3 + m2 * c2 * l2 / 2
        d22 = np.full_like(c2, m2 * l2 / 3)
        return np.stack([np.stack([d11, d12], -1), np.stack([d12, d22], -1)], -2)

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """``H(theta, thetadot)``, shape (..., 2)."""
        m2, l2 = self.m2, self.l**2
        s2 = np.sin(q[..., 1])
        h1 = -m2 * s2 * l2 * qd[..., 1] ** 2 / 2 - m2 * s2 * l2 * qd[..., 0] * qd[..., 1]
        h2 = m2 * s2 * l2 * qd[..., 0] ** 2 / 2
        return np.stack([h1, h2], -1)

    def gravity_torque(self, q: np.ndarray) -> np.ndarray:
        """``G(theta)``, shape (..., 2): angles from the horizontal, gravity pulling down."""
        m1, m2, l, g = self.m1, self.m2, self.l, self.gravity
        c1 = np.cos(q[..., 0])
        c12 = np.cos(q[..., 0] + q[..., 1])
        g1 = m1 * g * l * c1 / 2 + m2 * g * l * c12 / 2 + m2 * g * l * c1
        g2 = m2 * g * l * c12 / 2
        return np.stack([g1, g2], -1)

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """``tau = D qdd + H + G`` (or ``D qdd`` when inertia-only), N m."""
        tau = np.einsum("...ij,...j->...i", self.mass_matrix(q), qdd)
        if not self.inertia_only:
            tau = tau + self.coriolis(q, qd) + self.gravity_torque(q)
        return tau

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Joint accelerations ``D^-1 (tau - H - G)`` (the true-plant direction), rad/s^2."""
        rhs = tau
        if not self.inertia_only:
            rhs = tau - self.coriolis(q, qd) - self.gravity_torque(q)
        return np.linalg.solve(self.mass_matrix(q), rhs[..., None])[..., 0]
