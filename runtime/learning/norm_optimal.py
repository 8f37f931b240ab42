"""The norm-optimal learning update: the change of feedforward torque that minimises the next
trial's predicted error and the change itself, on the model's arm as the drivers hold it.

With ``e_k`` the last trial's joint error (ticks, n) and ``G`` the lifted response of the
joint positions to a change of the feedforward torque (the model's arm under the plan's gains,
linearised along the desired path, each command held for its tick), the update is

    du = argmin  sum_i |e_k,i - (G du)_i|^2_Q  +  sum_i |du_i|^2_R
       = (G^T Q G + R)^-1 G^T Q e_k

(Amann, Owens and Rogers, "Iterative learning control for discrete-time systems with
exponential rate of convergence", IEE Proc. Control Theory Appl. 143(2), 1996). ``G`` is causal
and banded in time, so the minimisation is a finite-horizon linear-quadratic tracking problem:
a backward Riccati recursion, which depends on the model, the gains and the weights only, is
solved once (``NormOptimal.build``); each update is then a backward sweep for the error's
co-state and a forward sweep of the closed loop, two block-bidiagonal sparse solves over the
trial (``NormOptimal.step``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from runtime.arm.models import ArmModel
from runtime.learning.lifted import model_jacobians
from runtime.trial import DesiredPath


def held_torque_response(
    model: ArmModel, desired: DesiredPath, kp: np.ndarray, kd: np.ndarray, period: float
) -> tuple[np.ndarray, np.ndarray]:
    """``model`` under the motor law, linearised along ``desired``, a torque held per tick.

    Returns ``(a, b)``, (ticks, 2n, 2n) and (ticks, 2n, n): ``x_{i+1} = a_i x_i + b_i du_i``
    for the deviation ``x = (q, qd)`` from the path and a change ``du`` of the feedforward
    torque, with the state of tick ``i`` read before command ``i`` acts. The motor law is
    ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff``, so the linearised arm is
    ``M dq'' + (g_qd + Kd) dq' + (g_q + Kp) dq = du`` with the model's Jacobians
    (``runtime.learning.lifted.model_jacobians``), and holding ``du`` over the tick is exact
    through the matrix exponential of the system augmented with its input.
    """
    q, qd, qdd = desired.q, desired.qd, desired.qdd
    ticks, n = q.shape
    g_q, g_qd, g_qdd = model_jacobians(model, q, qd, qdd)
    inverse = np.linalg.inv(g_qdd)  # the mass matrix along the path
    augmented = np.zeros((ticks, 3 * n, 3 * n))
    augmented[:, :n, n : 2 * n] = np.eye(n)
    augmented[:, n : 2 * n, :n] = -inverse @ (g_q + np.diag(kp))
    augmented[:, n : 2 * n, n : 2 * n] = -inverse @ (g_qd + np.diag(kd))
    augmented[:, n : 2 * n, 2 * n :] = inverse
    held = batched_expm(augmented * period)
    return (np.ascontiguousarray(held[:, : 2 * n, : 2 * n]),
            np.ascontiguousarray(held[:, : 2 * n, 2 * n :]))


TAYLOR_TERMS = 18
"""Terms of ``batched_expm``'s series on a matrix scaled to norm 1 or less: the first left out is
below 1/18! = 1.6e-16 of it, under a double's rounding."""


def batched_expm(matrices: np.ndarray) -> np.ndarray:
    """The matrix exponential of each of ``matrices`` (k, m, m), by scaling and squaring.

    Each is scaled by a power of two to a 1-norm of 1 or less, summed as its Taylor series
    (``TAYLOR_TERMS``) and squared back, with numpy's stacked products. (``scipy.linalg.expm``
    on a stack goes through LAPACK one matrix at a time: measured 7.6 s for 1,001 matrices of
    6 x 6 on a loaded 2-core host, against 0.08 s with OpenBLAS held to one thread.)
    """
    norms = np.abs(matrices).sum(axis=-2).max(axis=-1)  # the 1-norm of each
    squarings = np.maximum(0, np.ceil(np.log2(np.maximum(norms, 1e-300)))).astype(int)
    scaled = matrices / (2.0 ** squarings)[:, None, None]
    identity = np.broadcast_to(np.eye(matrices.shape[-1]), matrices.shape)
    term = identity.copy()
    total = identity.copy()
    for k in range(1, TAYLOR_TERMS):
        term = term @ scaled / k
        total = total + term
    for round_ in range(int(squarings.max(initial=0))):
        again = squarings > round_
        total[again] = total[again] @ total[again]
    return total


@dataclass(frozen=True, eq=False)
class NormOptimal:
    """The update ``du = (G^T Q G + R)^-1 G^T Q e`` of the module docstring, ready to apply.

    Built by ``build`` from the held model ``(a, b)`` and the per-joint weights ``q_weight``
    (on the error, 1/rad^2) and ``r_weight`` (on the change of torque, 1/(N m)^2); the arrays
    are the Riccati recursion's closed loop, lifted:

    - ``costate``: the LU of the block upper-bidiagonal ``I - Acl^T`` shift, for the co-state
      ``s_i = C^T Q e_i + Acl_i^T s_{i+1}``;
    - ``feedforward``: ``k_i = (R + b_i^T P_{i+1} b_i)^-1 b_i^T s_{i+1}``, a sparse map from
      the co-states;
    - ``forward``: the LU of the block lower-bidiagonal closed loop ``x_{i+1} = Acl_i x_i +
      b_i k_i`` from ``x_0 = 0``, with ``inputs`` placing ``b_i k_i`` and ``gains`` the
      feedback ``K_i``, so that ``du_i = k_i - K_i x_i``.
    """

    ticks: int
    joints: int
    q_weight: np.ndarray
    costate: object  # scipy SuperLU
    feedforward: sp.csr_matrix
    forward: object  # scipy SuperLU
    inputs: sp.csr_matrix
    gains: sp.csr_matrix

    @classmethod
    def build(
        cls, a: np.ndarray, b: np.ndarray, q_weight: np.ndarray, r_weight: np.ndarray
    ) -> NormOptimal:
        """The backward Riccati recursion of the tracking problem, solved once.

        ``P_N = C^T Q C``; ``K_i = H_i^-1 b_i^T P_{i+1} a_i`` with ``H_i = R + b_i^T P_{i+1}
        b_i``; ``P_i = C^T Q C + a_i^T P_{i+1} (a_i - b_i K_i)``. The last command acts on no
        sample of the trial and is not changed.
        """
        ticks, m, n = b.shape
        output = np.zeros((m, m))
        output[:n, :n] = np.diag(q_weight)
        r = np.diag(r_weight)
        p = output.copy()
        closed = np.zeros((ticks - 1, m, m))
        gain = np.zeros((ticks - 1, n, m))
        to_input = np.zeros((ticks - 1, n, m))
        for i in range(ticks - 2, -1, -1):
            pb = p @ b[i]
            h = r + b[i].T @ pb
            gain[i] = np.linalg.solve(h, pb.T @ a[i])
            to_input[i] = np.linalg.solve(h, b[i].T)
            closed[i] = a[i] - b[i] @ gain[i]
            p = output + a[i].T @ p @ closed[i]
            p = 0.5 * (p + p.T)  # symmetric in exact arithmetic; kept so in floating point
        size = ticks * m
        shift = _block_bidiagonal(closed, m, below=True)
        lower = (sp.identity(size, format="csc") - shift).tocsc()
        upper = (sp.identity(size, format="csc") - shift.T).tocsc()
        # k_i from s_{i+1}: block row i (of n), block column i + 1 (of m).
        feedforward = _blocks(to_input, ticks * n, size, row_offset=0, col_offset=m)
        # b_i k_i enters x_{i+1}: block row i + 1 (of m), block column i (of n).
        inputs = _blocks(b[:-1], size, ticks * n, row_offset=m, col_offset=0)
        gains = _blocks(gain, ticks * n, size, row_offset=0, col_offset=0)
        return cls(ticks, n, np.asarray(q_weight, dtype=float), splu(upper), feedforward,
                   splu(lower), inputs, gains)

    def step(self, error: np.ndarray) -> np.ndarray:
        """The change of feedforward torque (ticks, n), N m, for the joint error (ticks, n)."""
        ticks, n = self.ticks, self.joints
        m = 2 * n
        weighted = np.zeros((ticks, m))
        weighted[:, :n] = self.q_weight * error
        costate = self.costate.solve(weighted.reshape(-1))  # type: ignore[attr-defined]
        k = self.feedforward @ costate
        states = self.forward.solve(self.inputs @ k)  # type: ignore[attr-defined]
        change: np.ndarray = (k - self.gains @ states).reshape(ticks, n)
        return change


def _blocks(
    blocks: np.ndarray, rows: int, columns: int, row_offset: int, col_offset: int
) -> sp.csr_matrix:
    """A sparse matrix with ``blocks[i]`` (r, c) at rows ``row_offset + i r``, columns
    ``col_offset + i c``."""
    count, r, c = blocks.shape
    block_rows, block_cols = np.meshgrid(np.arange(r), np.arange(c), indexing="ij")
    index = np.arange(count)[:, None, None]
    row = row_offset + index * r + block_rows[None]
    col = col_offset + index * c + block_cols[None]
    return sp.csr_matrix((blocks.ravel(), (row.ravel(), col.ravel())), shape=(rows, columns))


def _block_bidiagonal(blocks: np.ndarray, m: int, below: bool) -> sp.csr_matrix:
    """``blocks[i]`` (m, m) at block (i + 1, i) of a (ticks m)-square matrix."""
    size = (blocks.shape[0] + 1) * m
    return _blocks(blocks, size, size, row_offset=m if below else 0, col_offset=0)
