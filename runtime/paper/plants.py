"""The examples' true plants, integrated accurately over one trial, under either hold.

Both integrators are the classical fixed-step RK4 with ``substeps`` steps per control period
(default 4, so 4 kHz for a 1 kHz trial). The input is known only at the samples ``t_i``; what
the plant sees between them is the *hold*:

- ``"first-order"``: the samples interpolated linearly. The paper's input ``u(t)`` is a
  continuous function of time and this is its closest reconstruction, so the paper's examples
  are reproduced with it.
- ``"zero-order"``: sample ``i`` held for the whole period ``[t_i, t_{i+1})``. This is what every
  driver does (the sim driver between its writes, an MIT motor between two CAN frames), and what
  a learning law meets on a real arm: on average the input arrives half a period late, and the
  state measured at ``t_i`` is read before command ``i`` acts, so command ``i`` first shows in
  the state at ``t_{i+1}``. A law that ignores this converges on the interpolated plant and
  diverges slowly on the held one (``runtime.learning`` explains the cure).

RK4 is fourth-order accurate per step on either hold (the held input is constant inside a
period). With impedance gains the motor law ``kp (q_ref - q) + kd (qd_ref - qd) + tau_ff`` is
evaluated at every RK4 stage on the held set-point, as a motor closes its loop at tens of kHz,
and clamped to the torque limit when one is given, as the drivers clamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from runtime.arm.models import PolynomialMatrix, TwoLinkArm

DEFAULT_SUBSTEPS = 4
Hold = Literal["first-order", "zero-order"]
HOLDS: tuple[Hold, ...] = ("first-order", "zero-order")


def _hold_weights(hold: Hold, fractions: np.ndarray) -> np.ndarray:
    """Weight of sample ``i + 1`` at each fraction of period ``i`` (sample ``i`` gets the rest)."""
    if hold == "first-order":
        return fractions
    if hold == "zero-order":
        return np.zeros_like(fractions)
    raise ValueError(f"hold must be one of {', '.join(HOLDS)}, got {hold!r}")


@dataclass(frozen=True)
class LinearTimeVaryingPlant:
    """``xdot = A(t) x + B(t) u`` (eq. 8) with ``A``, ``B`` polynomial in t.

    ``simulate`` runs a batch of independent trials at once (``u`` of shape (N+1, batch, m)),
    which is how ``runtime.paper.condition`` builds the lifted operator ``L`` column by column.
    """

    A: PolynomialMatrix
    B: PolynomialMatrix
    substeps: int = DEFAULT_SUBSTEPS
    hold: Hold = "first-order"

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
        later = _hold_weights(self.hold, fractions)[:, None, None]
        for i in range(t.shape[0] - 1):
            dt = t[i + 1] - t[i]
            h = dt / self.substeps
            times = t[i] + fractions * dt
            A = self.A(times)  # (2 substeps + 1, n, n): every RK4 stage time of this period
            B = self.B(times)
            Bu = np.einsum("sij,bj->sbi", B, u[i]) * (1 - later)
            if self.hold == "first-order":
                Bu += np.einsum("sij,bj->sbi", B, u[i + 1]) * later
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

    ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff`` with the plan's rows under ``hold``
    (module docstring), clamped to ``torque_limit`` (N m per joint) when it is given;
    ``kp = kd = 0`` is the paper's open-loop input. The arm's two joints are integrated in scalar
    floats: a 2x2 solve per stage is cheaper in plain Python than numpy's per-call overhead, and
    the trial is sequential in time anyway.
    """

    arm: TwoLinkArm
    substeps: int = DEFAULT_SUBSTEPS
    hold: Hold = "first-order"
    torque_limit: tuple[float, float] | None = None

    def simulate(
        self,
        t: np.ndarray,
        tau_ff: np.ndarray,
        q_ref: np.ndarray | None = None,
        qd_ref: np.ndarray | None = None,
        kp: np.ndarray | None = None,
        kd: np.ndarray | None = None,
        q0: np.ndarray | None = None,
        qd0: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Measured ``q``, ``qd`` and the applied ``tau`` at every sample, each (N+1, 2).

        ``q0``, ``qd0``: the start state (rest at 0 by default). ``tau[i]`` is the torque the
        law applies at ``t_i`` on sample ``i``'s command, after the clamp.
        """
        _hold_weights(self.hold, np.zeros(1))  # an unknown hold is an error before any work
        ticks = t.shape[0]
        zeros = np.zeros((ticks, 2))
        q_ref = zeros if q_ref is None else q_ref
        qd_ref = zeros if qd_ref is None else qd_ref
        kp1, kp2 = (0.0, 0.0) if kp is None else (float(kp[0]), float(kp[1]))
        kd1, kd2 = (0.0, 0.0) if kd is None else (float(kd[0]), float(kd[1]))
        inf = math.inf
        hi1, hi2 = (inf, inf) if self.torque_limit is None else map(float, self.torque_limit)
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
        x = [0.0, 0.0, 0.0, 0.0]
        if q0 is not None:
            x[0], x[1] = float(q0[0]), float(q0[1])
        if qd0 is not None:
            x[2], x[3] = float(qd0[0]), float(qd0[1])
        n_sub = self.substeps
        held = self.hold == "zero-order"

        def torque(x: list[float], r: list[float]) -> tuple[float, float]:
            u1 = r[0] + kp1 * (r[2] - x[0]) + kd1 * (r[4] - x[2])
            u2 = r[1] + kp2 * (r[3] - x[1]) + kd2 * (r[5] - x[3])
            return min(max(u1, -hi1), hi1), min(max(u2, -hi2), hi2)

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
                if held:
                    ra = rm = rb = r0
                else:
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
