"""Inverse models ``g`` of the plant: the torques that produce a given motion.

Every model is vectorised over a whole trial: ``inverse_dynamics(q, qd, qdd)`` takes arrays of
shape (N+1, n) and returns the torques, (N+1, n), N m.

- ``TwoLinkArm``: the paper's two-link arm (eqs. 20 and 22 as corrected in
  runtime/paper/PAPER.md), uniform links, angles from the horizontal; ``gravity = 0`` for the
  horizontal plane. ``inertia_only=True`` is the paper's model (25), ``tau = DM(theta) thetaddot``.
- ``LinearTimeVaryingInverse``: eq. (9), ``u = (BM^T BM)^-1 BM^T (z - AM x)``, the least-squares
  input for the linear time-varying model ``xdot = AM(t) x + BM(t) u`` sampled over a trial.
- ``ArmStateSpace``: an arm seen as the paper's state-space plant, ``x = (q, qd)``, so the learning
  law's generic core ``u = g(xL, d/dt xL)`` serves the arm and the linear example alike.
- ``make_model(config)``: the arm model a run configuration asks for.

State-space models take ``x`` and ``z = d/dt x`` of shape (N+1, n) and return ``u``, (N+1, m).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from drivers.base import GRAVITY as GRAVITY  # the one value, shared with the simulated arms
from runtime.errors import ConfigError

if TYPE_CHECKING:
    from runtime.config import RunConfig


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
        m1, m2, l, g = self.m1, self.m2, self.l, self.gravity  # noqa: E741 - the paper's symbol
        c1 = np.cos(q[..., 0])
        c12 = np.cos(q[..., 0] + q[..., 1])
        g1 = m1 * g * l * c1 / 2 + m2 * g * l * c12 / 2 + m2 * g * l * c1
        g2 = m2 * g * l * c12 / 2
        return np.stack([g1, g2], -1)

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """``tau = D qdd + H + G`` (or ``D qdd`` when inertia-only), N m."""
        tau: np.ndarray = np.einsum("...ij,...j->...i", self.mass_matrix(q), qdd)
        if not self.inertia_only:
            tau = tau + self.coriolis(q, qd) + self.gravity_torque(q)
        return tau

    def forward_dynamics(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """Joint accelerations ``D^-1 (tau - H - G)`` (the true-plant direction), rad/s^2."""
        rhs = tau
        if not self.inertia_only:
            rhs = tau - self.coriolis(q, qd) - self.gravity_torque(q)
        return np.linalg.solve(self.mass_matrix(q), rhs[..., None])[..., 0]


class ArmModel(Protocol):
    """Anything with vectorised inverse dynamics: (N+1, n) arrays in, torques (N+1, n) out."""

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray: ...


class StateSpaceInverse(Protocol):
    """The paper's ``u = g(x, z; lambdaM)`` (eq. 3): the input that makes ``d/dt x = z``."""

    def inverse(self, x: np.ndarray, z: np.ndarray) -> np.ndarray: ...


def mass_matrix(model: ArmModel, q: np.ndarray) -> np.ndarray:
    """``model``'s mass matrix at joint positions ``q`` (n,), (n, n) kg m^2.

    Found by inverse dynamics with a unit acceleration on one joint at a time, so it works for
    every model with ``inverse_dynamics`` (gravity and velocity terms cancel in the difference).
    """
    q = np.asarray(q, dtype=float)
    n = q.shape[0]
    states = np.broadcast_to(q, (n + 1, n)).copy()
    qdd = np.vstack([np.zeros(n), np.eye(n)])
    tau = model.inverse_dynamics(states, np.zeros_like(states), qdd)
    mass: np.ndarray = (tau[1:] - tau[0]).T.copy()
    return mass


@dataclass(frozen=True)
class ArmStateSpace:
    """An arm as ``xdot = f(x, u)`` with ``x = (q, qd)`` (eq. 21), ``u = tau``.

    Its inverse reads the joint angles and velocities from ``x`` and the accelerations from the
    velocity half of ``z``: ``g(x, z) = tau(q, qd, z[:, n:])``. The position half of ``z`` is not
    used: for a consistent ``x`` it equals ``qd``, and the model has no input acting on it.
    """

    model: ArmModel
    joints: int

    def inverse(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        n = self.joints
        return self.model.inverse_dynamics(x[:, :n], x[:, n:], z[:, n:])


@dataclass(frozen=True)
class PolynomialMatrix:
    """A matrix function of time ``M(t) = sum_k C_k t^k``, coefficients (K, rows, cols)."""

    coefficients: np.ndarray

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=np.float64)
        if c.ndim != 3 or c.shape[0] < 1 or not np.all(np.isfinite(c)):
            raise ConfigError(
                "a polynomial matrix needs finite coefficients shaped (powers, rows, cols), "
                f"got shape {c.shape}"
            )
        object.__setattr__(self, "coefficients", c)

    @property
    def shape(self) -> tuple[int, int]:
        return self.coefficients.shape[1], self.coefficients.shape[2]

    def __call__(self, t: np.ndarray) -> np.ndarray:
        """``M(t)`` at every time of ``t`` (any shape), shape ``t.shape + (rows, cols)``."""
        t = np.asarray(t, dtype=np.float64)[..., None, None]
        value = np.broadcast_to(self.coefficients[-1], t.shape[:-2] + self.shape).copy()
        for c in self.coefficients[-2::-1]:  # Horner: fewer operations, better rounding
            value = value * t + c
        return value


class LinearTimeVaryingInverse:
    """Eq. (9): ``u = (BM^T BM)^-1 BM^T (z - AM x)`` at every sample of a trial.

    ``AM`` is (N+1, n, n) and ``BM`` (N+1, n, m) sampled at the trial's ticks. When ``BM`` has
    full column rank the pseudo-inverse is the paper's ``(BM^T BM)^-1 BM^T``: the least-squares
    input, which ignores the rows of ``z - AM x`` that no input can reach (Example 1's first row).
    """

    def __init__(self, AM: np.ndarray, BM: np.ndarray) -> None:
        AM = np.asarray(AM, dtype=np.float64)
        BM = np.asarray(BM, dtype=np.float64)
        if AM.ndim != 3 or AM.shape[1] != AM.shape[2]:
            raise ConfigError(f"AM: must be (ticks, n, n), got shape {AM.shape}")
        if BM.ndim != 3 or BM.shape[:2] != AM.shape[:2]:
            raise ConfigError(f"BM: must be (ticks, n, m) matching AM {AM.shape}, got {BM.shape}")
        rank = np.linalg.matrix_rank(BM)
        if np.any(rank < BM.shape[2]):
            tick = int(np.flatnonzero(rank < BM.shape[2])[0])
            raise ConfigError(
                f"BM: must have full column rank (eq. 9), rank-deficient at tick {tick}"
            )
        self.AM = AM
        self.BM = BM
        self.BM_pinv = np.linalg.pinv(BM)  # (N+1, m, n), stacked over the trial

    @classmethod
    def from_polynomials(
        cls, AM: PolynomialMatrix, BM: PolynomialMatrix, t: np.ndarray
    ) -> LinearTimeVaryingInverse:
        return cls(AM(t), BM(t))

    def inverse(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``u`` (N+1, m) for ``x``, ``z`` (N+1, n); trailing batch axes are carried through."""
        residual = z - np.einsum("tij,tj...->ti...", self.AM, x)
        u: np.ndarray = np.einsum("tij,tj...->ti...", self.BM_pinv, residual)
        return u


def make_model(config: RunConfig) -> ArmModel:
    """The modelled arm ``g`` of ``config.model`` with its *modelled* parameters (Table I).

    ``two-link-inertia`` is eq. (25), ``two-link`` the full eq. (20); gravity acts only when the
    arm moves in the vertical plane. ``urdf`` (and ``urdf-inertia``, its ``M(q) qdd``) loads
    ``runtime.arm.urdf_model`` only when asked, so runs that do not need PyBullet never import it.
    """
    model = config.model
    gravity = GRAVITY if config.arm.plane == "vertical" else 0.0
    if model.kind in ("two-link-inertia", "two-link"):
        if config.joints != TwoLinkArm.joints:
            raise ConfigError(f"model.kind: {model.kind!r} needs 2 joints, got {config.joints}")
        return TwoLinkArm(
            m1=model.m1,
            m2=model.m2,
            l=model.l,
            gravity=gravity,
            inertia_only=model.kind == "two-link-inertia",
        )
    if model.kind in ("urdf", "urdf-inertia"):
        from runtime.arm.urdf_model import UrdfArm

        return UrdfArm(config, inertia_only=model.kind == "urdf-inertia")
    raise ConfigError(f"model.kind: unknown model {model.kind!r}")
FULL_MODELS = ("two-link", "urdf")
"""The ``model.kind`` values whose model keeps every term: ``make_model`` is ``full_model``."""


def full_model(config: RunConfig) -> ArmModel:
    """The best model at hand: the configured one with every term (gravity, Coriolis) kept.

    The learner may use an inertia-only model (the paper's eq. 25); checks and the hold torque
    before the first trial should not leave out gravity.
    """
    m = config.model
    if m.kind in ("urdf", "urdf-inertia"):
        from runtime.arm.urdf_model import UrdfArm

        return UrdfArm(config)
    gravity = GRAVITY if config.arm.plane == "vertical" else 0.0
    return TwoLinkArm(m.m1, m.m2, m.l, gravity=gravity, inertia_only=False)


def holding_torque(model: ArmModel, q: np.ndarray) -> np.ndarray:
    """The torque that holds ``model`` at rest at ``q`` (the settle's first guess), N m."""
    q = np.asarray(q, float)[None, :]
    zeros = np.zeros_like(q)
    torque: np.ndarray = model.inverse_dynamics(q, zeros, zeros)[0]
    return torque


def joint_inertia(model: ArmModel, q: np.ndarray) -> np.ndarray:
    """The diagonal of ``model``'s mass matrix at ``q``, kg m^2: the inertia each joint feels."""
    return np.diag(mass_matrix(model, q))
