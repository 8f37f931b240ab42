"""Whether the learning law converges on the arm, as the drivers drive it, before anything moves.

``malc check CONFIG`` builds the law's learning map: what one trial and one update do to the
learned correction ``dq = qL - qD`` (``runtime.learning.laws``), lifted over the trial's samples and
linearised along the desired path:

    dq_{k+1} = M dq_k + (terms that do not depend on dq),   M = Pi Q (I - S Lambda P)

with ``P`` the arm's response to a correction (the plan's set-point, damping and modelled
feedforward, held for one tick each as every driver holds a command, the state read before the
tick's command acts), ``Lambda`` the lead, ``S`` the learning gain, ``Q`` the Q-filter and ``Pi``
the removal of the corrections the commanded torque cannot see. The law converges to a bounded
plan, for ever, when the spectral radius ``rho(M) < 1`` (the asymptotic condition); it shrinks
the correction every single trial when ``||M|| < 1`` (the monotone one, in the 2-norm over the
samples). These are the lifted conditions of Bristow, Tharayil and Alleyne ("A survey of
iterative learning control", IEEE Control Systems Magazine 26(3), 2006), the arm's counterpart of
the paper's condition (14), which ``runtime.paper.condition`` estimates for linear plants.

The plant is the arm the driver drives: for the ``sim`` driver, and for ``mit-can`` and
``cia402-can`` against their emulated motors or drives, the simulated arm itself (the packaged
URDF's true values, its viscous friction, its payload); for real motors the configured model
with every term kept (``runtime.arm.models.full_model``), which is the best knowledge of the real
arm there is. Coulomb friction and sensor noise are not in the linearisation (the soak of
``malc bench --soak`` covers them). Linearisation: the continuous dynamics under the motor law
``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff`` by central differences at every tick of the
path, discretised exactly for a command held over the tick (the matrix exponential of the
augmented system).

Up to ``DENSE_LIMIT`` unknowns the map is built as a matrix (LAPACK finds its eigenvalues, which
takes 10 to 40 s for a 1 s trial of two joints on this project's 2-core machine); above, it is
applied as an operator (forward and adjoint sweeps over the trial) and ARPACK finds the spectral
radius. The norms come from ARPACK either way. Above ``WHOLE_LIMIT`` unknowns (a 7-joint arm's
motion of several seconds) the map of the motion's first ``WINDOW_S`` second is built instead,
and the report says so (``window``): the whole map would take far longer than a check should.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import scipy.sparse as sp
from scipy.linalg import expm
from scipy.sparse.linalg import LinearOperator, eigs, splu, svds

from runtime.arm.models import ArmModel
from runtime.learning.laws import PAPERS_LAW, Learner, make_learner, zero_phase_lowpass
from runtime.learning.lifted import command_torque_operator, gradient_operator
from runtime.trial import DesiredPath

if TYPE_CHECKING:
    from drivers.base import DriverCapabilities
    from runtime.config import RunConfig

DENSE_LIMIT = 4000
"""Largest lifted size (samples x joints) built as a dense matrix."""

WHOLE_LIMIT = 8000
"""Largest lifted size (samples x joints) ``check_arm`` takes the whole motion at. Above it the
map of a leading window is built instead (``WINDOW_S``): the operator's sweeps and ARPACK grow
faster than the size, and a 7-joint arm's 5.5 s motion (38,829 unknowns) had not finished after
25 minutes on a 2-core machine, where its first 0.96 s (6,720 unknowns) took 22 s."""

WINDOW_S = 1.0
"""The leading window, s, whose map ``check_arm`` builds for a motion above ``WHOLE_LIMIT``."""

STEP = 1e-6
"""Central-difference step of the linearisation, rad and rad/s."""


# --- how a driver applies the impedance law ---------------------------------------------------

Integration = Literal["semi-implicit-euler", "sampled-pd"]

MIT_INNER_RATE_HZ = 40_000.0
"""The rate at which an MIT motor computes its law: the MIT Mini Cheetah motor controller's
current loop and impedance law run at 40 kHz (Ben Katz's ``motorcontrol`` firmware, ``DT =
0.000025`` s), and the CubeMars AK controllers derive from it."""


@dataclass(frozen=True)
class HoldIntegration:
    """How a driver applies the impedance law: the integration, its step, s, and how many steps
    old the state the law acts on is (``delay``: 0 at a motor's or the simulation's inner rate;
    the driver's ``control_delay_periods`` for a law the driver computes once per period)."""

    kind: Integration
    step: float
    what: str
    delay: int = 0


def integration_for(
    config: RunConfig, capabilities: DriverCapabilities | None = None
) -> HoldIntegration | None:
    """The hold's integration for ``config``'s driver, or None for a driver of unknown inside.

    ``capabilities`` (the built driver's, ``None``: the law at the drive, no delay) say where
    the law runs. A law in the driver (``law_at_drive = False``, ``cia402-can``) is computed
    once per control period on a state ``control_delay_periods`` old, its torque held for the
    period. At the drive: the ``sim`` driver and the CAN emulators' arm (``[driver.sim]``) step
    PyBullet ``substeps`` times per control period; real MIT motors run their own loop at
    ``MIT_INNER_RATE_HZ``.
    """
    from drivers.sim.config import SimConfig

    name = config.driver.name
    if capabilities is not None and not capabilities.law_at_drive:
        delay = capabilities.control_delay_periods
        return HoldIntegration(
            "sampled-pd", config.period,
            f"the driver's law once per {config.period * 1e3:g} ms period (torque held) on a "
            f"state {delay} period{'s' if delay != 1 else ''} old", delay)
    emulated = name in ("mit-can", "cia402-can") and config.driver.settings.emulator
    if name == "sim" or emulated:
        sim = config.driver.table_settings("sim", SimConfig)
        step = config.period / sim.substeps
        where = "the CAN emulator's simulated arm" if emulated else "the sim"
        return HoldIntegration("semi-implicit-euler", step,
                               f"{where}'s {step * 1e3:.3g} ms physics step (semi-implicit Euler)")
    if name == "mit-can":
        step = 1.0 / MIT_INNER_RATE_HZ
        return HoldIntegration("sampled-pd", step,
                               f"the MIT motors' {MIT_INNER_RATE_HZ / 1e3:g} kHz inner loop "
                               "(sampled PD, torque held)")
    return None


@dataclass(frozen=True, eq=False)
class HeldArm:
    """The arm linearised along a path, one tick at a time, for commands held over each tick.

    ``a`` (ticks, 2n, 2n) and ``b`` (ticks, 2n, 3n): ``x_{i+1} = a_i x_i + b_i c_i`` for the
    state ``x = (q, qd)`` and the command ``c = (q_ref, qd_ref, tau_ff)``, deviations from the
    path. The state of tick ``i`` is what the loop reads before it writes command ``i``.
    """

    a: np.ndarray
    b: np.ndarray

    @property
    def ticks(self) -> int:
        return int(self.a.shape[0])

    @property
    def joints(self) -> int:
        return int(self.a.shape[1] // 2)

    @cached_property
    def _lifted(self) -> tuple[Any, sp.csr_matrix, sp.csr_matrix]:
        """The recursion over the whole trial as one sparse system: ``L X = B c``, ``q = C X``.

        ``X`` stacks the states of every tick; ``L`` is the identity less ``a_{i-1}`` below its
        diagonal (block bidiagonal, so its LU has no fill-in) and ``B`` places ``b_{i-1} c_{i-1}``
        in block row ``i``. A sweep is then one sparse triangular solve in compiled code.
        """
        ticks, n = self.ticks, self.joints
        m = 2 * n
        rows_below = np.arange(1, ticks)

        def below(blocks: np.ndarray, width: int) -> sp.csr_matrix:
            coo_rows, coo_cols, values = [], [], []
            r, c = np.meshgrid(np.arange(m), np.arange(width), indexing="ij")
            for i in rows_below:
                coo_rows.append(i * m + r.ravel())
                coo_cols.append((i - 1) * width + c.ravel())
                values.append(blocks[i - 1].ravel())
            return sp.csr_matrix(
                (np.concatenate(values), (np.concatenate(coo_rows), np.concatenate(coo_cols))),
                shape=(ticks * m, ticks * width),
            )

        system = (sp.identity(ticks * m, format="csr") - below(self.a, m)).tocsc()
        inputs = below(self.b, 3 * n)
        select = sp.kron(sp.identity(ticks), sp.eye(n, m), format="csr")
        return splu(system), inputs, select

    def response(self, commands: np.ndarray) -> np.ndarray:
        """Joint positions (ticks, n, k) for commands (ticks, 3n, k), from zero deviation."""
        lu, inputs, select = self._lifted
        ticks, _, k = commands.shape
        states = lu.solve(np.asarray(inputs @ commands.reshape(-1, k)))
        return np.asarray(select @ states).reshape(ticks, self.joints, k)

    def adjoint(self, positions: np.ndarray) -> np.ndarray:
        """The transpose of ``response``: cotangents of positions (ticks, n, k) to commands."""
        lu, inputs, select = self._lifted
        ticks, _, k = positions.shape
        states = lu.solve(np.asarray(select.T @ positions.reshape(-1, k)), trans="T")
        return np.asarray(inputs.T @ states).reshape(ticks, 3 * self.joints, k)


def linearise(
    plant: ArmModel,
    desired: DesiredPath,
    kp: np.ndarray,
    kd: np.ndarray,
    period: float,
    friction: np.ndarray | None = None,
) -> HeldArm:
    """``plant`` under the motor law, linearised along ``desired`` and held per tick.

    ``friction``: viscous joint friction (N m s/rad), part of the plant and not of its model.
    """
    q, qd, qdd = desired.q, desired.qd, desired.qdd
    ticks, n = q.shape
    viscous = np.zeros(n) if friction is None else np.asarray(friction, dtype=float)
    hold = plant.inverse_dynamics(q, qd, qdd) + viscous * qd  # the torque that keeps the path

    def acceleration(q_: np.ndarray, qd_: np.ndarray, tau: np.ndarray) -> np.ndarray:
        bias = plant.inverse_dynamics(q_, qd_, np.zeros_like(q_)) + viscous * qd_
        solved: np.ndarray = np.linalg.solve(_masses(plant, q_), (tau - bias)[..., None])[..., 0]
        return solved

    # Under the law, tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff; at the path with the
    # command (qD, qdD, hold) the arm follows the path exactly.
    a_cont = np.zeros((ticks, 2 * n, 2 * n))
    a_cont[:, :n, n:] = np.eye(n)

    def accelerated(position: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        torque = kp * (q - position) + kd * (qd - velocity) + hold
        return acceleration(position, velocity, torque)

    for j in range(2 * n):
        plus, minus = [q.copy(), qd.copy()], [q.copy(), qd.copy()]
        plus[j // n][:, j % n] += STEP
        minus[j // n][:, j % n] -= STEP
        a_cont[:, n:, j] = (accelerated(*plus) - accelerated(*minus)) / (2 * STEP)
    # The command enters through the torque only: d qdd / d c = M^-1 [Kp, Kd, I].
    inverse = np.linalg.inv(_masses(plant, q))
    b_cont = np.zeros((ticks, 2 * n, 3 * n))
    b_cont[:, n:, :n] = inverse * kp[None, None, :]
    b_cont[:, n:, n : 2 * n] = inverse * kd[None, None, :]
    b_cont[:, n:, 2 * n :] = inverse
    a = np.empty_like(a_cont)
    b = np.empty_like(b_cont)
    augmented = np.zeros((5 * n, 5 * n))
    for i in range(ticks):
        augmented[: 2 * n, : 2 * n] = a_cont[i]
        augmented[: 2 * n, 2 * n :] = b_cont[i]
        held = expm(augmented * period)  # exact for a command constant over the tick
        a[i] = held[: 2 * n, : 2 * n]
        b[i] = held[: 2 * n, 2 * n :]
    return HeldArm(a, b)


def _masses(plant: ArmModel, q: np.ndarray) -> np.ndarray:
    """Mass matrices (ticks, n, n) by inverse dynamics, batched over the samples."""
    ticks, n = q.shape
    zero = np.zeros_like(q)
    base = plant.inverse_dynamics(q, zero, zero)
    columns = []
    for j in range(n):
        unit = zero.copy()
        unit[:, j] = 1.0
        columns.append(plant.inverse_dynamics(q, zero, unit) - base)
    return np.stack(columns, axis=-1)


def q_filter_matrix(learner: Learner) -> sp.csr_matrix | None:
    """The Q-filter as a sparse (ticks, ticks) matrix acting on each joint's samples, or None.

    Built by filtering the identity (the filter is linear, its ends included), entries below
    1e-12 of the largest dropped: the filter's response dies out within a few of its periods.
    """
    if learner.filter_hz <= 0:
        return None
    ticks = learner.desired.ticks
    rate = 1.0 / learner.desired.period
    blocks = []
    for start in range(0, ticks, 512):
        stop = min(ticks, start + 512)
        unit = np.zeros((ticks, stop - start))
        unit[np.arange(start, stop), np.arange(stop - start)] = 1.0
        filtered = zero_phase_lowpass(unit, learner.filter_hz, rate)
        filtered[np.abs(filtered) < 1e-12] = 0.0
        blocks.append(sp.csc_matrix(filtered))
    return sp.hstack(blocks, format="csr")


@dataclass
class LearningMap:
    """``M`` for one law on one arm, with a matrix-free ``apply`` and ``transpose``."""

    held: HeldArm
    command: sp.csr_matrix  # dq (ticks n) -> c (ticks 3n), time-major
    s: np.ndarray
    lead_ticks: int
    q_filter: sp.csr_matrix | None
    null_space: tuple[np.ndarray, np.ndarray] | None

    @property
    def size(self) -> int:
        return self.held.ticks * self.held.joints

    def _lead(self, x: np.ndarray, forward: bool) -> np.ndarray:
        """Rows advanced by the lead (zero fill), or the transpose (delayed)."""
        shift = self.lead_ticks
        if shift <= 0:
            return x
        out = np.zeros_like(x)
        if forward:
            out[:-shift] = x[shift:]
        else:
            out[shift:] = x[:-shift]
        return out

    def _filter(self, x: np.ndarray, transpose: bool) -> np.ndarray:
        if self.q_filter is None:
            return x
        ticks, n, k = x.shape
        q = self.q_filter.T if transpose else self.q_filter
        return np.asarray(q @ x.reshape(ticks, n * k)).reshape(ticks, n, k)

    def _project(self, x: np.ndarray, transpose: bool) -> np.ndarray:
        if self.null_space is None:
            return x
        basis, weights = self.null_space
        flat = x.reshape(self.size, -1)
        removed = weights.T @ (basis.T @ flat) if transpose else basis @ (weights @ flat)
        return (flat - removed).reshape(x.shape)

    def _response(self, x: np.ndarray) -> np.ndarray:
        ticks, n, k = x.shape
        commands = (self.command @ x.reshape(ticks * n, k)).reshape(ticks, 3 * n, k)
        return self.held.response(commands)

    def _response_adjoint(self, y: np.ndarray) -> np.ndarray:
        ticks, n, k = y.shape
        commands = self.held.adjoint(y).reshape(ticks * 3 * n, k)
        return np.asarray(self.command.T @ commands).reshape(ticks, n, k)

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``M x`` for corrections ``x`` (ticks n, k)."""
        ticks, n = self.held.ticks, self.held.joints
        dq = x.reshape(ticks, n, -1)
        error = -self._response(dq)
        step = dq + self.s[None, :, None] * self._lead(error, forward=True)
        return self._project(self._filter(step, False), False).reshape(x.shape)

    def transpose(self, y: np.ndarray) -> np.ndarray:
        """``M^T y`` for ``y`` (ticks n, k)."""
        ticks, n = self.held.ticks, self.held.joints
        z = self._filter(self._project(y.reshape(ticks, n, -1), True), True)
        back = self._lead(self.s[None, :, None] * z, forward=False)
        return (z - self._response_adjoint(back)).reshape(y.shape)

    def operator(self) -> LinearOperator:
        size = self.size

        def matvec(v: np.ndarray) -> np.ndarray:
            return self.apply(np.asarray(v, dtype=float).reshape(size, 1)).ravel()

        def rmatvec(v: np.ndarray) -> np.ndarray:
            return self.transpose(np.asarray(v, dtype=float).reshape(size, 1)).ravel()

        def matmat(v: np.ndarray) -> np.ndarray:
            return self.apply(np.asarray(v, dtype=float))

        return LinearOperator((size, size), matvec=matvec, rmatvec=rmatvec, matmat=matmat,
                              dtype=float)

    def dense(self) -> np.ndarray:
        """``M`` as a matrix (small cases and tests)."""
        return self.apply(np.eye(self.size))


def learning_map(learner: Learner, held: HeldArm) -> LearningMap:
    """The mac law's learning map on ``held`` (module docstring)."""
    desired = learner.desired
    ticks, n = desired.q.shape
    derivative = sp.kron(gradient_operator(ticks, desired.period), sp.identity(n), format="csr")
    feedforward = command_torque_operator(
        learner.model, desired.q, np.zeros(n), np.zeros(n), desired.period
    )
    # Per tick the command is (q_ref, qd_ref, tau_ff): interleave the three lifted operators.
    parts = [sp.identity(ticks * n, format="csr"), derivative, feedforward]
    rows = []
    for part in parts:
        rows.append(part.tocoo())
    stacked = []
    for which, part in enumerate(rows):
        tick, joint = np.divmod(part.row, n)
        stacked.append((tick * 3 * n + which * n + joint, part.col, part.data))
    command = sp.csr_matrix(
        (np.concatenate([s[2] for s in stacked]),
         (np.concatenate([s[0] for s in stacked]), np.concatenate([s[1] for s in stacked]))),
        shape=(ticks * 3 * n, ticks * n),
    )
    return LearningMap(
        held=held,
        command=command,
        s=np.asarray(learner.s, dtype=float),
        lead_ticks=learner.lead_ticks,
        q_filter=q_filter_matrix(learner),
        null_space=learner.null_space,
    )


def plant_for(config: RunConfig) -> tuple[ArmModel, np.ndarray | None, str]:
    """The arm the driver moves: (model of it, viscous joint friction or None, what it is).

    For the ``sim`` driver, and for ``mit-can`` and ``cia402-can`` against their emulated
    motors or drives, the simulated arm of ``[driver.sim]`` as PyBullet builds it: its URDF (the
    packaged one with Table I's true values), its payload on its payload link, its viscous
    friction, gravity as the arm's plane puts it. Coulomb friction and sensor noise are not
    linear and are left out (``runtime/learning/CHECK.md``). For any other driver, the
    configured model with every term (``runtime.arm.models.full_model``).
    """
    emulated = config.driver.name in ("mit-can", "cia402-can") and config.driver.settings.emulator
    if config.driver.name == "sim" or emulated:
        from drivers.sim.config import SimConfig
        from drivers.urdf.pybullet_tools import is_packaged_urdf
        from runtime.arm.urdf_model import UrdfArm

        sim = config.driver.table_settings("sim", SimConfig)
        packaged = is_packaged_urdf(sim.urdf)
        plant_config = config.replace(**{
            "model.kind": "urdf", "model.urdf": "two_link" if packaged else sim.urdf,
            "model.scale": 1.0, "model.payload_kg": sim.payload_kg,
            "model.payload_link": sim.payload_link,
            # the packaged URDF is rebuilt from these: Table I's true values
            "model.m1": 2.0, "model.m2": 2.0, "model.l": 0.5,
        })
        what = "the emulated motors' arm" if emulated else "the simulated arm"
        urdf = "the packaged URDF's true values, Table I" if packaged else sim.urdf
        extras = [f"{sim.payload_kg:g} kg payload"] if sim.payload_kg > 0 else []
        if any(sim.friction):
            extras.append("viscous friction " + ", ".join(f"{f:g}" for f in sim.friction)
                          + " N m s/rad")
        if any(sim.coulomb):
            extras.append("Coulomb friction left out")
        if sim.noise_rad > 0:
            extras.append("sensor noise left out")
        detail = "; ".join([urdf, *extras])
        return UrdfArm(plant_config), np.asarray(sim.friction, dtype=float), f"{what} ({detail})"
    from runtime.arm.models import full_model

    return (full_model(config), None,
            "the configured model with every term (the real arm is not known to malc)")


SMALL = 300
"""Up to this size singular values by LAPACK in full; above, by ARPACK."""


NEAR_ONE = 0.01
"""An ARPACK spectral radius this close to 1 is refined by LAPACK on the whole matrix."""


def _start_vector(size: int) -> np.ndarray:
    """ARPACK's starting vector, the same on every call: without one ARPACK draws it from a
    generator whose state carries over between calls, so the same check could answer
    differently in its last digits from one run (or one call) to the next."""
    return np.random.default_rng(0).standard_normal(size)


def spectral_radius(m: LearningMap, exact: bool = False) -> float:
    """``rho(M)``: the largest eigenvalue magnitude.

    ARPACK on the operator finds it in seconds (to 1e-7 on the default arm; the verdicts count
    it good to ``ARPACK_MARGIN``); where that is not enough to
    tell (within ``NEAR_ONE`` of 1, or ``exact``) LAPACK computes every eigenvalue of the
    matrix, up to ``DENSE_LIMIT`` unknowns (tens of seconds for two joints over a 1 s trial).
    """
    small = m.size <= SMALL
    rho = math.nan
    if not (small or exact):
        # The largest eigenvalues come in close pairs and clusters (0.52497, 0.52497, 0.52455,
        # ... on the default arm): six Ritz values to 1e-6 settled up to 2e-3 off the largest;
        # twenty to 1e-8 in a wider subspace settle to 1e-7, and faster.
        values = eigs(m.operator(), k=min(20, m.size - 2), which="LM",
                      ncv=min(120, m.size - 1), tol=1e-8, maxiter=20 * m.size,
                      v0=_start_vector(m.size), return_eigenvectors=False)
        rho = float(np.abs(values).max())
    if (small or exact or abs(rho - 1.0) < NEAR_ONE) and m.size <= DENSE_LIMIT:
        rho = float(np.abs(np.linalg.eigvals(m.dense())).max())
    return rho


def _largest_singular_value(apply: Any, transpose: Any, rows: int, columns: int) -> float:
    if min(rows, columns) <= SMALL:
        return float(np.linalg.norm(apply(np.eye(columns)), 2))
    if rows * columns <= DENSE_LIMIT * DENSE_LIMIT:
        matrix = apply(np.eye(columns))
        return float(svds(matrix, k=1, tol=1e-6, v0=_start_vector(min(rows, columns)),
                          return_singular_vectors=False).max())
    operator = LinearOperator(
        (rows, columns), dtype=float,
        matvec=lambda v: apply(np.asarray(v, dtype=float).reshape(columns, 1)).ravel(),
        rmatvec=lambda v: transpose(np.asarray(v, dtype=float).reshape(rows, 1)).ravel(),
    )
    return float(svds(operator, k=1, tol=1e-6, v0=_start_vector(min(rows, columns)),
                      return_singular_vectors=False).max())


def norm(m: LearningMap) -> float:
    """``||M||_2`` over every correction, the largest singular value."""
    return _largest_singular_value(m.apply, m.transpose, m.size, m.size)


def smooth_corrections(desired: DesiredPath, band_hz: float) -> np.ndarray:
    """An orthonormal basis (ticks n, k) of the corrections slower than ``band_hz``.

    The cosines of frequency ``j / (2 T)`` Hz below ``band_hz`` on each joint (as
    ``runtime.paper.condition`` does for linear plants).
    """
    ticks, n = desired.q.shape
    span = desired.t[-1]
    modes = max(1, int(2 * band_hz * span) + 1)
    cosines = np.cos(np.pi * np.outer(desired.t / span, np.arange(modes)))
    basis = np.einsum("tj,cd->tcjd", cosines, np.eye(n)).reshape(ticks * n, modes * n)
    orthonormal, _ = np.linalg.qr(basis)
    return orthonormal


MONOTONE_BANDS_HZ = (0.5, 1.0, 2.0, 3.0, 5.0, 7.0, 10.0, 15.0, 20.0, 30.0, 50.0, 100.0)


def monotone_band(m: LearningMap, desired: DesiredPath, up_to_hz: float) -> tuple[float, float]:
    """The widest band (Hz, from ``MONOTONE_BANDS_HZ`` up to ``up_to_hz``) on whose corrections
    ``||M|| < 1``, and the norm there; ``(0, norm on the narrowest band)`` if none."""
    found, value = 0.0, math.nan
    for band in MONOTONE_BANDS_HZ:
        if band > up_to_hz:
            break
        basis = smooth_corrections(desired, band)
        size = _largest_singular_value(
            lambda x, basis=basis: m.apply(basis @ x),
            lambda y, basis=basis: basis.T @ m.transpose(y),
            m.size, basis.shape[1],
        )
        if size >= 1.0:
            if not found:
                value = size
            break
        found, value = band, size
    return found, value


def check_arm(
    config: RunConfig,
    desired: DesiredPath,
    learner: Learner | None = None,
    compare: bool = False,
) -> dict:
    """The learning map's spectral radius and norm for ``config``'s law on its arm.

    Returns a report: ``rho``, ``norm``, ``verdict`` (``converges``, ``marginal`` or
    ``diverges``), ``monotone`` (``norm < 1``) and the band below which it is, the plant used,
    the size and the seconds taken; with ``compare``, the same for the paper's law as published
    (``papers_law``: the velocity learned on its own, no Q-filter, lead, start response or
    projection). Only the ``mac`` law has a map here; for others ``rho`` is None.
    """
    started = time.perf_counter()
    learning = config.learning
    report: dict[str, Any] = {
        "law": learning.law,
        "ticks": desired.ticks,
        "joints": desired.joints,
        "hold": "zero-order",
    }
    if learning.law != "mac":
        report.update(rho=None, norm=None, converges=None, monotone=None,
                      note="the lifted map is built for the mac law only")
        return report
    whole = desired
    if desired.ticks * desired.joints > WHOLE_LIMIT:
        # The map of a leading window: the law's own behaviour on the first second of the
        # motion (its gains, filter and lead are the same), in tens of seconds, rather than no
        # answer at all. What comes later in the motion is not checked, and the report says so.
        ticks = max(2, min(desired.ticks, round(WINDOW_S / desired.period) + 1,
                           WHOLE_LIMIT // desired.joints))
        desired = leading_window(desired, ticks)
        learner = make_learner(config, desired)
        report.update(ticks=desired.ticks, window={
            "ticks": desired.ticks, "seconds": float(desired.t[-1] - desired.t[0]),
            "motion_ticks": whole.ticks, "motion_seconds": float(whole.t[-1] - whole.t[0]),
            "motion_unknowns": whole.ticks * whole.joints, "limit_unknowns": WHOLE_LIMIT,
        })
    learner = learner or make_learner(config, desired)
    plant, friction, what = plant_for(config)
    held = linearise(plant, desired, learner.kp, learner.kd, desired.period, friction)
    m = learning_map(learner, held)
    rho, size = spectral_radius(m), norm(m)
    up_to = learner.filter_hz if learner.filter_hz > 0 else 0.1 / desired.period
    band, band_norm = monotone_band(m, desired, up_to)
    exact = m.size <= DENSE_LIMIT and abs(rho - 1.0) < NEAR_ONE or m.size <= SMALL
    margin = MARGINAL if exact else ARPACK_MARGIN
    report.update(plant=what, rho=rho, norm=size, converges=rho < 1.0 - margin,
                  monotone=size < 1.0, verdict=_verdict(rho, margin),
                  monotone_below_hz=band, norm_below=band_norm,
                  method="LAPACK, every eigenvalue" if exact else "ARPACK, rho to about 1e-3")
    # The paper's law has eigenvalues clustered at the unit circle, where ARPACK converges
    # slowly and only to about 1e-3: it is compared where LAPACK takes the whole matrix.
    if compare and m.size <= DENSE_LIMIT:
        papers = config.replace(**PAPERS_LAW)
        baseline = spectral_radius(learning_map(make_learner(papers, desired), held), exact=True)
        report["papers_law"] = {"rho": baseline, "verdict": _verdict(baseline, MARGINAL)}
    report["seconds"] = time.perf_counter() - started
    return report


def leading_window(desired: DesiredPath, ticks: int) -> DesiredPath:
    """The first ``ticks`` samples of ``desired``, as a path of its own."""
    return DesiredPath(desired.t[:ticks].copy(), desired.q[:ticks].copy(),
                       desired.qd[:ticks].copy(), desired.qdd[:ticks].copy())


MARGINAL = 1e-6
"""A spectral radius within this of 1 is marginal: directions the law never corrects."""
ARPACK_MARGIN = 2e-3
"""The same, for a spectral radius ARPACK found on the operator (it is good to about 1e-3)."""


def _verdict(rho: float, margin: float) -> str:
    if rho < 1.0 - margin:
        return "converges"
    if rho <= 1.0 + margin:
        return "marginal"
    return "diverges"


def _window_lines(window: dict | None) -> list[str]:
    if window is None:
        return []
    return [
        f"    window: the first {window['seconds']:.2f} s of the {window['motion_seconds']:.2f} s "
        f"motion ({window['ticks']} of {window['motion_ticks']} ticks); the rest is not checked",
        f"      (the whole motion's map has {window['motion_unknowns']:,} unknowns, above the "
        f"{window['limit_unknowns']:,} a check builds in reasonable time)",
    ]


def format_arm_check(report: dict) -> list[str]:
    """The report's lines for ``malc check`` (indented, one verdict each)."""
    if report["rho"] is None:
        return [f"  learning map: not built ({report['note']})"]
    rho, size = report["rho"], report["norm"]
    lines = [
        f"  learning map of the {report['law']} law over {report['ticks']} ticks x "
        f"{report['joints']} joints, each command held for its tick as the drivers hold it",
        f"    plant: {report['plant']}",
        *_window_lines(report.get("window")),
        f"    spectral radius rho(M) = {rho:.5f}: " + {
            "converges": f"converges: bounded for ever, settling by a factor {rho:.3g} per trial",
            "marginal": "marginal: some corrections are never corrected, the plan can drift",
            "diverges": "DIVERGES: the plan grows without bound, however slowly",
        }[report["verdict"]],
        f"    norm ||M|| = {size:.4g}: "
        + ("monotone: the correction shrinks every trial" if size < 1
           else "not monotone: some corrections grow for a few trials before they decay"),
    ]
    if size >= 1:
        band = report["monotone_below_hz"]
        lines.append(
            f"    on corrections slower than {band:g} Hz ||M|| = {report['norm_below']:.3g}: "
            "those shrink every trial" if band > 0 else
            f"    not monotone on slow corrections either (||M|| = {report['norm_below']:.3g} "
            f"below {MONOTONE_BANDS_HZ[0]:g} Hz)"
        )
    papers = report.get("papers_law")
    if papers is not None:
        lines.append(
            f"    the paper's law as published (no Q-filter, lead or projection): "
            f"rho = {papers['rho']:.5f}, {papers['verdict']}"
        )
    if math.isfinite(report.get("seconds", math.nan)):
        lines.append(f"    ({report['method']}, {report['seconds']:.1f} s)")
    return lines
