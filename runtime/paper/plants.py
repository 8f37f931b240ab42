"""The examples' true plants, integrated accurately over one trial.

Both integrators are the classical fixed-step RK4 with ``substeps`` steps per control period
(default 4, so 4 kHz for a 1 kHz trial). The input is known only at the samples ``t_i``; between
them it is interpolated linearly (a first-order hold), because the paper's input ``u(t)`` is a
continuous function of time, and a linear interpolation of its samples is its closest
reconstruction (a zero-order hold would delay it by half a period, an error the law would learn).
RK4 is then fourth-order accurate per step on the interpolated input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.models import PolynomialMatrix, TwoLinkArm

DEFAULT_SUBSTEPS = 4


@dataclass(frozen=True)
class LinearTimeVaryingPlant:
    """``xdot = A(t) x + B(t) u`` (eq. 8) with ``A``, ``B`` polynomial in t.

    ``simulate`` runs a batch of independent trials at once (``u`` of shape (N+1, batch, m)),
    which is how ``runtime.check`` builds the lifted operator ``L`` column by column.
    """

    A: PolynomialMatrix
    B: PolynomialMatrix
    substeps: int = DEFAULT_SUBSTEPS

    @property
    def states(self) -> int:
        return self.A.shape[0]

    def simulate(self, t: np.ndarray, u: np.ndarray, x0: np.ndarray | None = None) -> np.ndarray:
        """The state at every sample of ``t`` under the input samples ``u``.

        ``u`` is (N+1, m) or (N+1, batch, m); the result is (N+1, n) or (N+1, batch, n).
        ``x0`` defaults to zero.
        """
        single = u.ndim == 2
        u = u[:, None, :] if single else u
        batch, n = u.shape[1], self.states
        x = np.zeros((batch, n)) if x0 is None else np.broadcast_to(x0, (batch, n)).astype(float)
        out = np.empty((t.shape[0], batch, n))
        out[0] = x
        fractions = np.arange(2 * self.substeps + 1) / (2 * self.substeps)
        for i in range(t.shape[0] - 1):
            dt = t[i + 1] - t[i]
            h = dt / self.substeps
            times = t[i] + fractions * dt
            A = self.A(times)  # (2 substeps + 1, n, n): every RK4 stage time of this period
            Bu = np.einsum("sij,bj->sbi", self.B(times), u[i]) * (1 - fractions)[:, None, None]
            Bu += np.einsum("sij,bj->sbi", self.B(times), u[i + 1]) * fractions[:, None, None]
            for j in range(self.substeps):
                a, m, b = 2 * j, 2 * j + 1, 2 * j + 2
                k1 = x @ A[a].T + Bu[a]
                k2 = (x + h / 2 * k1) @ A[m].T + Bu[m]
                k3 = (x + h / 2 * k2) @ A[m].T + Bu[m]
                k4 = (x + h * k3) @ A[b].T + Bu[b]
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            out[i + 1] = x
        return out[:, 0, :] if single else out


@dataclass(frozen=True)
class TwoLinkPlant:
    """The true two-link arm (``TwoLinkArm`` in full) driven by the impedance law of DESIGN.md.

    ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff`` with the plan's rows interpolated
    linearly between samples; ``kp = kd = 0`` is the paper's open-loop input. The arm's two
    joints are integrated in scalar floats: a 2x2 solve per stage is cheaper in plain Python
    than numpy's per-call overhead, and the trial is sequential in time anyway.
    """

    arm: TwoLinkArm
    substeps: int = DEFAULT_SUBSTEPS

    def simulate(
        self,
        t: np.ndarray,
        tau_ff: np.ndarray,
        q_ref: np.ndarray | None = None,
        qd_ref: np.ndarray | None = None,
        kp: np.ndarray | None = None,
        kd: np.ndarray | None = None,
        q0: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Measured ``q``, ``qd`` and the applied ``tau`` at every sample, each (N+1, 2)."""
        ticks = t.shape[0]
        zeros = np.zeros((ticks, 2))
        q_ref = zeros if q_ref is None else q_ref
        qd_ref = zeros if qd_ref is None else qd_ref
        kp1, kp2 = (0.0, 0.0) if kp is None else (float(kp[0]), float(kp[1]))
        kd1, kd2 = (0.0, 0.0) if kd is None else (float(kd[0]), float(kd[1]))
        arm = self.arm
        l2 = arm.l**2
        # Constant parts of D, H and G (see TwoLinkArm for the equations).
        a0 = arm.m1 * l2 / 3 + 4 * arm.m2 * l2 / 3
        b0 = arm.m2 * l2 / 3
        m2l2 = arm.m2 * l2
        g1, g2 = arm.gravity * arm.l * (arm.m1 / 2 + arm.m2), arm.gravity * arm.l * arm.m2 / 2
        full = not arm.inertia_only

        def accel(
            q1: float, q2: float, w1: float, w2: float, u1: float, u2: float
        ) -> tuple[float, float]:
            c2 = math.cos(q2)
            d11 = a0 + m2l2 * c2
            d12 = b0 + m2l2 * c2 / 2
            if full:
                s2 = math.sin(q2)
                c1, c12 = math.cos(q1), math.cos(q1 + q2)
                u1 -= -m2l2 * s2 * (w2 * w2 / 2 + w1 * w2) + g1 * c1 + g2 * c12
                u2 -= m2l2 * s2 * w1 * w1 / 2 + g2 * c12
            det = d11 * b0 - d12 * d12
            return (b0 * u1 - d12 * u2) / det, (d11 * u2 - d12 * u1) / det

        rows = np.hstack([tau_ff, q_ref, qd_ref]).tolist()
        q = np.empty((ticks, 2))
        qd = np.empty((ticks, 2))
        tau = np.empty((ticks, 2))
        x = [0.0, 0.0, 0.0, 0.0] if q0 is None else [float(q0[0]), float(q0[1]), 0.0, 0.0]
        n_sub = self.substeps

        def torque(x: list[float], r: list[float]) -> tuple[float, float]:
            u1 = r[0] + kp1 * (r[2] - x[0]) + kd1 * (r[4] - x[2])
            u2 = r[1] + kp2 * (r[3] - x[1]) + kd2 * (r[5] - x[3])
            return u1, u2

        def f(x: list[float], r: list[float]) -> list[float]:
            a1, a2 = accel(x[0], x[1], x[2], x[3], *torque(x, r))
            return [x[2], x[3], a1, a2]

        for i in range(ticks):
            q[i] = x[0], x[1]
            qd[i] = x[2], x[3]
            tau[i] = torque(x, rows[i])
            if i == ticks - 1:
                break
            h = float(t[i + 1] - t[i]) / n_sub
            r0, r1 = rows[i], rows[i + 1]
            for j in range(n_sub):
                ra = [p + (s - p) * j / n_sub for p, s in zip(r0, r1, strict=True)]
                rm = [p + (s - p) * (j + 0.5) / n_sub for p, s in zip(r0, r1, strict=True)]
                rb = [p + (s - p) * (j + 1) / n_sub for p, s in zip(r0, r1, strict=True)]
                k1 = f(x, ra)
                k2 = f([xi + h / 2 * ki for xi, ki in zip(x, k1, strict=True)], rm)
                k3 = f([xi + h / 2 * ki for xi, ki in zip(x, k2, strict=True)], rm)
                k4 = f([xi + h * ki for xi, ki in zip(x, k3, strict=True)], rb)
                x = [
                    xi + h / 6 * (p1 + 2 * p2 + 2 * p3 + p4)
                    for xi, p1, p2, p3, p4 in zip(x, k1, k2, k3, k4, strict=True)
                ]
        return q, qd, tau
