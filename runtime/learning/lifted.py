"""Trial-wide ("lifted") linear operators of the learning loop, as sparse matrices.

A trial's signal of ``ticks`` samples on ``n`` joints is a vector of ``ticks * n`` numbers,
time-major (sample ``i`` of joint ``j`` at ``i * n + j``), as in the lifted description of ILC
(Bristow, Tharayil and Alleyne, "A survey of iterative learning control", IEEE Control Systems
Magazine 26(3), 2006). The learning law and ``malc check`` share these operators:

- ``gradient_operator``: the law's ``d/dt`` (``np.gradient`` with second-order ends).
- ``command_torque_operator``: what a change of the learned reference does to the torque the
  plan commands, with the arm's state held fixed (set-point stiffness, damping, and the model's
  feedforward of the reference's own derivatives), linearised along a reference.
- ``near_null_space``: the corrections that operator cannot see.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from runtime.arm.models import ArmModel, mass_matrix

INVISIBLE_FRACTION = 0.01
"""A correction is invisible when it commands less than this fraction of the torque the least
visible plain correction does: a constant offset of one joint against its stiffness ``kp``, or,
with no stiffness, the trial's slowest curve against the joint's inertia, ``M (pi / T)^2`` (both
for corrections of the same size). Measured on the packaged configs, the invisible directions
command 1e-9 to 1e-2 of that and the first visible ones 0.5 to 1 of it, so the line between
them is not a fine one."""


def gradient_operator(ticks: int, period: float) -> sp.csr_matrix:
    """``np.gradient(x, period, axis=0, edge_order=2)`` on ``ticks`` samples, (ticks, ticks)."""
    if ticks < 3:
        raise ValueError(f"the derivative needs at least 3 samples, got {ticks}")
    inner = np.arange(1, ticks - 1)
    last = ticks - 1
    rows = np.concatenate([inner, inner, [0, 0, 0, last, last, last]])
    cols = np.concatenate([inner - 1, inner + 1, [0, 1, 2, last - 2, last - 1, last]])
    h = 1.0 / period
    values = np.concatenate([
        np.full(inner.size, -0.5 * h), np.full(inner.size, 0.5 * h),
        [-1.5 * h, 2.0 * h, -0.5 * h, 0.5 * h, -2.0 * h, 1.5 * h],
    ])
    return sp.csr_matrix((values, (rows, cols)), shape=(ticks, ticks))


def model_jacobians(
    model: ArmModel, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, step: float = 1e-6
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``d tau / d q``, ``d tau / d qd``, ``d tau / d qdd`` of ``model`` along a trajectory.

    Central differences, each (ticks, n, n) with ``[i, row, column]`` = d tau_row / d x_column at
    sample ``i`` (N m/rad, N m s/rad, kg m^2).
    """
    ticks, n = q.shape
    jacobians = []
    for which in range(3):
        jacobian = np.empty((ticks, n, n))
        for j in range(n):
            args = [q.copy(), qd.copy(), qdd.copy()]
            args[which][:, j] += step
            plus = model.inverse_dynamics(*args)
            args[which][:, j] -= 2 * step
            minus = model.inverse_dynamics(*args)
            jacobian[:, :, j] = (plus - minus) / (2 * step)
        jacobians.append(jacobian)
    return jacobians[0], jacobians[1], jacobians[2]


def command_torque_operator(
    model: ArmModel,
    q: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    period: float,
) -> sp.csr_matrix:
    """The change of commanded torque per change ``dq`` of the learned reference, lifted.

    The mac law commands ``kp (qL - q) + kd (d/dt qL - qd) + g(qL, d/dt qL, d^2/dt^2 qL)``
    with the law's own ``d/dt``; at a fixed measured state its change is
    ``(Kp + G_q) dq + (Kd + G_qd) D dq + G_qdd D^2 dq``, with the model's Jacobians taken along
    ``q`` (ticks, n). Returns a sparse (ticks n, ticks n) matrix.
    """
    ticks, n = q.shape
    derivative = gradient_operator(ticks, period)
    qd = derivative @ q
    qdd = derivative @ qd
    g_q, g_qd, g_qdd = model_jacobians(model, q, qd, qdd)
    d = sp.kron(derivative, sp.identity(n), format="csr")

    def blocks(per_tick: np.ndarray) -> sp.csr_matrix:
        return sp.block_diag(list(per_tick), format="csr")

    stiffness = blocks(g_q + np.diag(kp))
    damping = blocks(g_qd + np.diag(kd))
    return (stiffness + damping @ d + blocks(g_qdd) @ (d @ d)).tocsr()


INVERSE_ITERATIONS = 5
"""Steps of ``near_null_space``'s iteration. Each shrinks what the block holds of a visible
direction by ``(sigma_in^2 + tau^2) / (sigma_out^2 + tau^2)``, below 1e-3 on the packaged configs
(the first singular value past the block is 50 to 100 times the threshold ``tau``): five steps
take a random block to rounding error."""


def near_null_space(
    operator: sp.spmatrix, count: int, threshold: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The right singular vectors of ``operator`` it nearly annihilates, and their values.

    Block inverse iteration on ``operator^T operator + threshold^2 I``, ``count`` vectors at
    once, then a Rayleigh-Ritz step on ``operator``. The solve goes through one sparse LU of
    the augmented matrix ``[[tau I, A], [A^T, -tau I]]`` (``tau = threshold``): its lower
    half solves ``(A^T A + tau^2 I) x = -tau b`` without forming ``A^T A``, and its condition
    is ``||A|| / tau`` where that of ``A`` itself can be 1e17 (pure feedforward, whose reference
    offsets and slopes ``A`` annihilates exactly). So the subspace found is off the exact one
    by about ``eps ||A|| / gap`` (8e-11 from LAPACK's dense SVD on paper-example-2), the same
    on any BLAS kernel. Inverse iteration through an LU of ``A`` itself left parts of 1e-7 of
    its stiffest directions in the basis, which changed with the kernel and, projected out,
    commanded tenths of N m at the Nyquist rate: paper-example-2 took 25 updates instead of 17.

    Returns ``(basis, singular_values)``: orthonormal columns whose singular value is at most
    ``threshold``, and all ``count`` singular values found, ascending (those above the
    threshold are upper bounds only).
    """
    size = operator.shape[0]
    tau = float(threshold)
    identity = sp.identity(size, format="csc")
    augmented = sp.bmat(
        [[tau * identity, operator], [operator.T, -tau * identity]], format="csc"
    )
    lu = splu(augmented)
    rng = np.random.default_rng(seed)
    block, _ = np.linalg.qr(rng.standard_normal((size, count)))
    zeros = np.zeros((size, count))
    for _ in range(INVERSE_ITERATIONS):
        block, _ = np.linalg.qr(lu.solve(np.vstack([zeros, block]))[size:])
    _, values, vt = np.linalg.svd(operator @ block, full_matrices=False)
    vectors = block @ vt.T
    order = np.argsort(values)
    values, vectors = values[order], vectors[:, order]
    keep = values <= threshold
    basis, _ = np.linalg.qr(vectors[:, keep]) if keep.any() else (vectors[:, :0], None)
    return basis, values


START_WEIGHT = 10.0
"""Where the feedforward cannot tell equivalent corrections apart (pure feedforward, where the
invisible ones are a reference's offsets and slopes), the one that starts the reference at the
start state, at rest, is chosen: the correction's start value and slope are weighed beside its
feedforward torque at this many times the invisibility threshold (N m/rad). With stiffness the
feedforward of an invisible direction is of the order of ``kp``, far above this, so there the
choice is the least-feedforward one and the reference may start off the start state (a set-point
offset holding gravity)."""


def invisible_corrections(
    model: ArmModel, q: np.ndarray, kp: np.ndarray, kd: np.ndarray, period: float
) -> tuple[np.ndarray, np.ndarray]:
    """The null space of the commanded torque along ``q``, and how to take it out of a correction.

    Returns ``(basis, weights)``: ``basis`` (ticks n, k) spans the corrections the commanded
    torque (``command_torque_operator``) cannot see; ``weights`` (k, ticks n) maps a
    correction ``x`` to the coefficients ``c`` for which ``x - basis c`` has the least modelled
    feedforward torque (``command_torque_operator`` without the gains) together with, weighed by
    ``START_WEIGHT``, the least start value and slope. ``x - basis (weights x)`` commands the
    same torque as ``x``.
    """
    ticks, n = q.shape
    feedforward = command_torque_operator(model, q, np.zeros(n), np.zeros(n), period)
    gains = gain_torque_operator(kp, kd, ticks, period)
    inertia = np.diag(mass_matrix(model, q[0]))
    span = (ticks - 1) * period
    threshold = INVISIBLE_FRACTION * float(np.min(kp + inertia * (np.pi / span) ** 2))
    basis, _ = near_null_space((feedforward + gains).tocsr(), 4 * n, threshold)
    if basis.shape[1] == 0:
        return basis, np.zeros((0, ticks * n))
    # The start value and the start slope (the law's own derivative, times the trial's span so
    # both are in rad) of a correction, as 2n rows over its ticks n entries.
    derivative = sp.kron(gradient_operator(ticks, period)[:1], sp.identity(n), format="csr")
    start = sp.vstack([sp.eye(n, ticks * n, format="csr"), span * derivative], format="csr")
    # An invisible correction's feedforward is minus its gains' torque, exactly: the two cancel.
    # Computed as ``feedforward @ basis`` it would carry rounding of eps ||feedforward|| (the
    # stiffest directions, about 1e6 N m/rad), which in pure feedforward, where there are no
    # gains and that rounding is all there is, would decide among the equivalent plans at
    # random, differently on every BLAS kernel.
    seen, started = -(gains @ basis), start @ basis
    weight = (START_WEIGHT * threshold) ** 2
    gram = seen.T @ seen + weight * (started.T @ started)
    rows = np.asarray((feedforward.T @ seen).T) + weight * np.asarray((start.T @ started).T)
    return basis, np.linalg.solve(gram, rows)


def gain_torque_operator(
    kp: np.ndarray, kd: np.ndarray, ticks: int, period: float
) -> sp.csr_matrix:
    """The torque of the plan's gains per change ``dq`` of the reference, ``Kp dq + Kd D dq``,
    lifted (time-major, (ticks n, ticks n)) with the law's ``d/dt``."""
    derivative = gradient_operator(ticks, period)
    return (sp.kron(sp.identity(ticks), sp.diags(kp)) + sp.kron(derivative, sp.diags(kd))).tocsr()
