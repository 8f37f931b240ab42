"""The arm as the drivers drive it, linearised along the path, and the law's lifted learning map.

``malc check CONFIG`` predicts what a run will do before anything moves
(``runtime/learning/CHECK.md`` says what is modelled and what is not). This module holds its linear
pieces:

- ``linear_arm``: the arm the driver moves (``plant_for``: the sim's URDF,
  payload and friction, every difference the config states) linearised along the desired
  path, ``M dqdd + K dq + D dqd = dtau`` at every tick (the mass matrix, and the gradients of
  gravity, of the velocity terms and of the friction).
- ``held_arm``: the arm under the motor law ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff``
  over one tick, each command held for its tick and integrated as the driver does
  (``driver_hold``: PyBullet's semi-implicit Euler at the sim's physics step, or an MIT motor's
  sampled law at its inner rate), read as the driver reads it (a tick late on real motors).
- ``LearningMap``: what one trial and one update do to the learned correction ``dq = qL - qD``
  of the ``mac`` law, ``dq_{k+1} = Pi Q (dq_k + S lead(e_k))`` with ``e_k = -P C dq_k``,
  linearised about a learned reference (the converged plan's, which ``runtime.control.prediction``
  predicts: with a model 50 % off, pure feedforward learns a reference 105 degrees from the
  desired path, and the feedforward's sensitivity there is not the one at the path).
- ``map_spectrum``: the map's largest eigenvalues, and which of them the arm cannot feel (drift)
  rather than diverges along.

The lifted system is sparse: the recursion over the trial is one block-bidiagonal solve (no
fill-in), so applying the map costs milliseconds even for a 7-joint arm's 5.5 s motion (38,829
unknowns), and ARPACK works on the operator, never on a matrix.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigs, splu

from runtime.learning.laws import Learner, zero_phase_lowpass
from runtime.learning.lifted import command_torque_operator, gradient_operator, model_jacobians

if TYPE_CHECKING:
    from drivers.base import DriverCapabilities
    from runtime.arm.models import ArmModel
    from runtime.config import RunConfig
    from runtime.trial import DesiredPath

STEP = 1e-6
"""Central-difference step of the linearisation, rad and rad/s."""

CONTINUOUS_SUBSTEPS = 40
"""Steps per tick for a driver whose inner loop is not known (a plug-in's): the law taken as
sampled at 40 kHz, which is as good as continuous at a 1 kHz tick."""


def emulates_sim(config: RunConfig) -> bool:
    """Whether ``config``'s driver moves emulated hardware in front of the sim's arm: its class
    says the arm behind its emulation is ``[driver.sim]``'s (``Driver.emulated_arm``) and its
    table asks for the emulation (``emulator = true``)."""
    from drivers import get_driver

    cls = get_driver(config.driver.name)
    return cls.emulated_arm == "sim" and bool(getattr(config.driver.settings, "emulator", False))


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
    emulated = emulates_sim(config)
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


# --- how a driver plays a tick ----------------------------------------------------------------


@dataclass(frozen=True)
class DriverHold:
    """How a driver turns one tick's command into motion, and when it reads the state.

    ``integration`` is the inner step (``integration_for``), ``substeps`` how many of them make a
    tick, ``delay_ticks`` how many ticks old the state the loop reads is (an MIT motor answers
    a command with the state it had when the command arrived, before the command acts).
    """

    integration: HoldIntegration
    substeps: int
    delay_ticks: int
    what: str


def driver_hold(
    config: RunConfig, capabilities: DriverCapabilities | None = None
) -> DriverHold:
    """The hold of ``config``'s driver (the class docstring). A law the driver computes once
    per period on a delayed state (``capabilities.law_at_drive`` False, ``cia402-can``) is
    taken as at the drive: the prediction does not model its delay (``CHECK.md``)."""
    name = config.driver.name
    found = integration_for(config)
    if capabilities is not None and not capabilities.law_at_drive and found is not None:
        found = HoldIntegration(found.kind, found.step,
                                f"{found.what}, the driver's law per period and its "
                                f"{capabilities.control_delay_periods}-period delay not modelled")
    if found is None:
        step = config.period / CONTINUOUS_SUBSTEPS
        integration = HoldIntegration("sampled-pd", step, "a law sampled at 40 kHz (assumed)")
        return DriverHold(integration, CONTINUOUS_SUBSTEPS, 0,
                          f"driver {name!r}: its inner loop taken as continuous, no delay")
    substeps = max(1, round(config.period / found.step))
    if name == "mit-can":
        settings = config.driver.settings
        lockstep = settings.emulator and settings.emulator_mode == "lockstep"
        delay = 0 if lockstep else 1
        reading = ("the emulator answers with the state after the tick" if lockstep
                   else "the motors answer with the state before the command acts: a tick late")
        return DriverHold(found, substeps, delay, f"{found.what}; {reading}")
    return DriverHold(found, substeps, 0, f"{found.what}; the state read after the tick")


# --- the plant, linearised


def plant_for(config: RunConfig) -> tuple[ArmModel, np.ndarray | None, str]:
    """The arm the driver moves: (model of it, viscous joint friction or None, what it is).

    For the ``sim`` driver, and for ``mit-can`` and ``cia402-can`` against their emulated
    motors or drives, the simulated arm of ``[driver.sim]`` as PyBullet builds it: its URDF (the
    packaged one with Table I's true values), its payload on its payload link, its viscous
    friction, gravity as the arm's plane puts it. Coulomb friction is not linear and is left
    out (``runtime/learning/CHECK.md``); the sensor's noise and the slow load change from trial
    to trial and are applied in the predicted trials (``runtime.control.prediction``'s
    ``SensorNoise`` and ``SlowLoad``), not here. For any other driver, the
    configured model with every term (``runtime.arm.models.full_model``).
    """
    emulated = emulates_sim(config)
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
            extras.append(f"sensor noise {sim.noise_rad:g} rad in the predicted trials")
        if any(sim.disturbance):
            extras.append(f"a slow load of up to {max(sim.disturbance):g} N m over "
                          f"{sim.disturbance_period_s:g} s of simulated time")
        detail = "; ".join([urdf, *extras])
        return UrdfArm(plant_config), np.asarray(sim.friction, dtype=float), f"{what} ({detail})"
    from runtime.arm.models import full_model

    return (full_model(config), None,
            "the configured model with every term (the real arm is not known to malc)")


@dataclass(frozen=True, eq=False)
class LinearArm:
    """The arm linearised along a path: ``M dqdd + K dq + D dqd = dtau`` at every tick.

    ``mass``, ``stiffness`` (``d tau / d q``, gravity's and the velocity terms' gradients),
    ``damping`` (``d tau / d qd`` with the viscous friction) are (ticks, n, n); ``torque``
    (ticks, n) is the motor torque that keeps the arm on the path exactly.
    """

    desired: DesiredPath
    mass: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray
    torque: np.ndarray

    @cached_property
    def inverse_mass(self) -> np.ndarray:
        inverse: np.ndarray = np.linalg.inv(self.mass)
        return inverse


JACOBIAN_EVERY = 4
"""The arm's mass matrix and gradients are evaluated every this many ticks and interpolated
linearly between: they change with the pose, which moves little in 4 ms (the linearised arm
then matches PyBullet's response to a command to 2e-5 of it, as at every tick), and their
evaluation is most of the check's own time on a 7-joint arm."""


def linear_arm(
    plant: ArmModel, desired: DesiredPath, friction: np.ndarray | None = None
) -> LinearArm:
    """``plant`` linearised along ``desired`` (central differences, one batched call)."""
    ticks, n = desired.q.shape
    viscous = np.zeros(n) if friction is None else np.asarray(friction, dtype=float)
    picked = np.unique(np.append(np.arange(0, ticks, JACOBIAN_EVERY), ticks - 1))
    q, qd, qdd = desired.q[picked], desired.qd[picked], desired.qdd[picked]
    # Every evaluation in one batch: n unit accelerations on the path (the mass matrix: inverse
    # dynamics is linear in qdd), and +-STEP on each position and each velocity.
    qs, qds, qdds = [q], [qd], [qdd]
    for j in range(n):
        unit = qdd.copy()
        unit[:, j] += 1.0
        qs.append(q)
        qds.append(qd)
        qdds.append(unit)
    for which in (0, 1):
        for j in range(n):
            for sign in (1.0, -1.0):
                moved = (q if which == 0 else qd).copy()
                moved[:, j] += sign * STEP
                qs.append(moved if which == 0 else q)
                qds.append(qd if which == 0 else moved)
                qdds.append(qdd)
    tau = plant.inverse_dynamics(np.concatenate(qs), np.concatenate(qds), np.concatenate(qdds))
    tau = tau.reshape(-1, picked.size, n)
    mass = np.moveaxis(tau[1 : n + 1] - tau[0], 0, -1)
    differences = tau[n + 1 :].reshape(2, n, 2, picked.size, n)
    gradient = np.moveaxis((differences[:, :, 0] - differences[:, :, 1]) / (2 * STEP), 1, -1)

    def every_tick(values: np.ndarray) -> np.ndarray:
        flat = values.reshape(picked.size, -1)
        columns = [np.interp(np.arange(ticks), picked, flat[:, c]) for c in range(flat.shape[1])]
        return np.stack(columns, axis=-1).reshape((ticks, *values.shape[1:]))

    torque = plant.inverse_dynamics(desired.q, desired.qd, desired.qdd) + viscous * desired.qd
    return LinearArm(desired, every_tick(mass), every_tick(gradient[0]),
                     every_tick(gradient[1]) + np.diag(viscous), torque)


@dataclass(frozen=True, eq=False)
class HeldArm:
    """The arm under the motor law, one tick at a time, for commands held over each tick.

    ``a`` (ticks, 2n, 2n) and ``b`` (ticks, 2n, 3n): ``x_{i+1} = a_i x_i + b_i c_i`` for the
    state ``x = (q, qd)`` and the command ``c = (q_ref, qd_ref, tau_ff)``, deviations from the
    path. What the loop reads at tick ``i`` is ``x_{i - delay}`` (``x_0`` before that): the
    record's row ``i``, from which the law learns.
    """

    a: np.ndarray
    b: np.ndarray
    delay: int = 0

    @property
    def ticks(self) -> int:
        return int(self.a.shape[0])

    @property
    def joints(self) -> int:
        return int(self.a.shape[1] // 2)

    @cached_property
    def _lifted(self) -> tuple[Any, sp.csr_matrix]:
        """The recursion over the whole trial as one sparse system: ``L X = B c``.

        ``X`` stacks the states of every tick; ``L`` is the identity less ``a_{i-1}`` below its
        diagonal (block bidiagonal, so its LU has no fill-in) and ``B`` places ``b_{i-1} c_{i-1}``
        in block row ``i``. A sweep is then one sparse triangular solve in compiled code.
        """
        ticks, n = self.ticks, self.joints
        m = 2 * n

        def below(blocks: np.ndarray, width: int) -> sp.csr_matrix:
            r, c = np.meshgrid(np.arange(m), np.arange(width), indexing="ij")
            rows = (np.arange(1, ticks)[:, None] * m + r.ravel()[None, :]).ravel()
            cols = (np.arange(ticks - 1)[:, None] * width + c.ravel()[None, :]).ravel()
            return sp.csr_matrix((blocks[:-1].reshape(ticks - 1, -1).ravel(), (rows, cols)),
                                 shape=(ticks * m, ticks * width))

        system = (sp.identity(ticks * m, format="csr") - below(self.a, m)).tocsc()
        return splu(system), below(self.b, 3 * n)

    def trajectory(self, commands: np.ndarray, start: np.ndarray | None = None) -> np.ndarray:
        """The states of the ticks themselves (ticks, 2n, k) for commands (ticks, 3n, k), from
        the deviation ``start`` (2n, k) at tick 0 (default none)."""
        lu, inputs = self._lifted
        ticks, _, k = commands.shape
        rhs = np.asarray(inputs @ commands.reshape(-1, k))
        if start is not None:
            rhs[: 2 * self.joints] += start
        solved: np.ndarray = lu.solve(rhs)
        return solved.reshape(ticks, -1, k)

    def read(self, states: np.ndarray) -> np.ndarray:
        """What the loop reads of ``states`` (ticks, ...): row ``i`` is ``x_{i - delay}``,
        ``x_0`` before that (the state the settle left)."""
        if not self.delay:
            return states
        read = np.empty_like(states)
        read[self.delay :] = states[: -self.delay]
        read[: self.delay] = states[:1]
        return read

    def response(self, commands: np.ndarray) -> np.ndarray:
        """Joint positions (ticks, n, k) as read, for commands (ticks, 3n, k)."""
        return self.read(self.trajectory(commands)[:, : self.joints])


def held_arm(arm: LinearArm, kp: np.ndarray, kd: np.ndarray, hold: DriverHold) -> HeldArm:
    """``arm`` under the motor law with gains ``kp, kd``, over each tick as ``hold`` plays it."""
    a_sub, b_sub = substep_matrices(arm, kp, kd, hold.integration)
    a, b = a_sub.copy(), b_sub.copy()
    for _ in range(hold.substeps - 1):
        b = a_sub @ b + b_sub
        a = a_sub @ a
    return HeldArm(a, b, hold.delay_ticks)


def substep_matrices(
    arm: LinearArm, kp: np.ndarray, kd: np.ndarray, integration: HoldIntegration
) -> tuple[np.ndarray, np.ndarray]:
    """One inner step of the driver at every tick: (ticks, 2n, 2n) and (ticks, 2n, 3n).

    ``qdd = M^-1 (-(K + Kp) dq - (D + Kd) dqd + Kp dq_ref + Kd dqd_ref + dtau_ff)`` from the
    state at the start of the step; the sim's semi-implicit Euler moves the position with the
    new velocity, a sampled law on a rigid body moves it by ``h qd + h^2/2 qdd``.
    """
    h = integration.step
    inverse = arm.inverse_mass
    ticks, n, _ = inverse.shape
    kp, kd = np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)
    accel_q = -inverse @ (arm.stiffness + np.diag(kp))
    accel_v = -inverse @ (arm.damping + np.diag(kd))
    accel_c = np.concatenate([inverse * kp, inverse * kd, inverse], axis=-1)
    eye = np.broadcast_to(np.eye(n), (ticks, n, n))
    velocity = np.concatenate([h * accel_q, eye + h * accel_v], axis=-1)
    if integration.kind == "semi-implicit-euler":
        position = np.concatenate([eye, np.zeros_like(eye)], axis=-1) + h * velocity
        position_c = h * h * accel_c
    else:
        position = np.concatenate([eye + 0.5 * h * h * accel_q, h * eye + 0.5 * h * h * accel_v],
                                  axis=-1)
        position_c = 0.5 * h * h * accel_c
    a = np.concatenate([position, velocity], axis=-2)
    b = np.concatenate([position_c, h * accel_c], axis=-2)
    return a, b


# --- the mac law's learning map -------------------------------------------------------------


@dataclass
class LearningMap:
    """``M`` for the ``mac`` law on one arm, applied matrix-free (``apply``, ``operator``).

    The map's state at each tick is the learned correction ``dq`` (n values), and with
    ``learn_velocity`` (the paper's law as published) its velocity ``dqd`` too (2n values,
    learned from the measured velocity error with the same ``S``).
    """

    held: HeldArm
    command: sp.csr_matrix  # state (ticks w) -> command (ticks 3n), time-major
    s: np.ndarray
    lead_ticks: int
    filter_hz: float
    null_space: tuple[np.ndarray, np.ndarray] | None
    period: float
    learn_velocity: bool = False

    @property
    def width(self) -> int:
        """Values of the state per tick."""
        return self.held.joints * (2 if self.learn_velocity else 1)

    @property
    def size(self) -> int:
        return self.held.ticks * self.width

    def _lead(self, x: np.ndarray) -> np.ndarray:
        """Rows advanced by the lead, the last ones zero (``runtime.learning.laws.lead``)."""
        shift = self.lead_ticks
        if shift <= 0:
            return x
        out = np.zeros_like(x)
        out[:-shift] = x[shift:]
        return out

    def _filter(self, x: np.ndarray) -> np.ndarray:
        """The law's Q-filter (``zero_phase_lowpass``) on every column at once."""
        if self.filter_hz <= 0:
            return x
        ticks, w, k = x.shape
        filtered = zero_phase_lowpass(x.reshape(ticks, w * k), self.filter_hz, 1.0 / self.period)
        return filtered.reshape(ticks, w, k)

    def _project(self, x: np.ndarray) -> np.ndarray:
        if self.null_space is None:
            return x
        basis, weights = self.null_space
        flat = x.reshape(self.size, -1)
        return (flat - basis @ (weights @ flat)).reshape(x.shape)

    def error(self, x: np.ndarray) -> np.ndarray:
        """The error (ticks, w, k) a state ``x`` (ticks, w, k) makes, as the loop reads it: the
        position error, and with ``learn_velocity`` the velocity error beside it."""
        ticks, w, k = x.shape
        n = self.held.joints
        commands = (self.command @ x.reshape(ticks * w, k)).reshape(ticks, 3 * n, k)
        states = self.held.read(self.held.trajectory(commands))
        error: np.ndarray = -states[:, :w]
        return error

    def apply(self, x: np.ndarray) -> np.ndarray:
        """``M x`` for states ``x`` (ticks w, k)."""
        ticks, w, s = self.held.ticks, self.width, self.s
        state = x.reshape(ticks, w, -1)
        gain = np.concatenate([s, s]) if self.learn_velocity else s
        step = state + gain[None, :, None] * self._lead(self.error(state))
        return self._project(self._filter(step)).reshape(x.shape)

    def operator(self) -> LinearOperator:
        size = self.size

        def matvec(v: np.ndarray) -> np.ndarray:
            return self.apply(np.asarray(v, dtype=float).reshape(size, 1)).ravel()

        def matmat(v: np.ndarray) -> np.ndarray:
            return self.apply(np.asarray(v, dtype=float))

        return LinearOperator((size, size), matvec=matvec, matmat=matmat, dtype=float)

    def dense(self) -> np.ndarray:
        """``M`` as a matrix (small cases and tests)."""
        return self.apply(np.eye(self.size))


def learning_map(learner: Learner, held: HeldArm, about: np.ndarray | None = None) -> LearningMap:
    """The ``mac`` law's learning map on ``held``, its feedforward linearised about ``about``.

    ``about`` (ticks, n) is the learned reference the law's model is evaluated at (default:
    the desired path, where the first update starts).
    """
    desired = learner.desired
    ticks, n = desired.q.shape
    reference = desired.q if about is None else np.asarray(about, dtype=float)
    lifted_d = sp.kron(gradient_operator(ticks, desired.period), sp.identity(n), format="csr")
    eye = sp.identity(ticks * n, format="csr")
    if learner.learn_velocity:
        # The state is (dq, dqd) per tick: the plan's q_ref, qd_ref and the model's torque
        # for them, g(qL, qdL, d/dt qdL).
        d = gradient_operator(ticks, desired.period)
        rate = d @ reference
        g_q, g_qd, g_qdd = model_jacobians(learner.model, reference, rate, d @ rate)
        blocks = [sp.block_diag(list(g), format="csr") for g in (g_q, g_qd, g_qdd)]
        parts = [[eye, None], [None, eye], [blocks[0], blocks[1] + blocks[2] @ lifted_d]]
        width = 2 * n
    else:
        feedforward = command_torque_operator(
            learner.model, reference, np.zeros(n), np.zeros(n), desired.period
        )
        parts = [[eye], [lifted_d], [feedforward]]
        width = n
    # Per tick the command is (q_ref, qd_ref, tau_ff) and the state has ``width`` values:
    # interleave the lifted operators, each (ticks n, ticks n), into time-major order.
    rows, cols, data = [], [], []
    for which, row in enumerate(parts):
        for half, part in enumerate(row):
            if part is None:
                continue
            coo = part.tocoo()
            tick, joint = np.divmod(coo.row, n)
            col_tick, col_joint = np.divmod(coo.col, n)
            rows.append(tick * 3 * n + which * n + joint)
            cols.append(col_tick * width + half * n + col_joint)
            data.append(coo.data)
    command = sp.csr_matrix((np.concatenate(data), (np.concatenate(rows), np.concatenate(cols))),
                            shape=(ticks * 3 * n, ticks * width))
    return LearningMap(
        held=held,
        command=command,
        s=np.asarray(learner.s, dtype=float),
        lead_ticks=learner.lead_ticks,
        filter_hz=float(learner.filter_hz),
        null_space=learner.null_space,
        period=desired.period,
        learn_velocity=learner.learn_velocity,
    )


# --- its spectrum: converges, drifts, diverges --------------------------------------------------

EIGENVALUES = 12
"""Eigenvalues ARPACK is asked for when they are to be found exactly: the largest come in
close pairs and clusters (0.52497, 0.52497, 0.52455, ... on the default arm), and asked for
fewer, in a narrow subspace, ARPACK settles on a value 3 % off (0.537) as if converged."""

TOLERANCE = 1e-6
"""ARPACK's relative tolerance when the eigenvalues are to be found exactly."""

EXACT_LIMIT = 8000
"""Up to this many unknowns (ticks x joints) the largest eigenvalues are found exactly. Above,
the largest alone (``map_spectrum``): on the iiwa's 5.5 s motion (38,829 unknowns) the
largest of a dense cluster at 0.245-0.255 comes out right to 1e-4 in 19 applications, where a
dozen to 1e-6 took thousands (minutes); near 1 (``NEAR_ONE``), where the eigenvalues that
matter stand apart, ARPACK makes it exact in a few dozen more."""

ROUGH_TOLERANCE = 1e-2
NEAR_ONE = 0.9

MARGIN = 1e-6
"""An eigenvalue within this of 1 is marginal: a direction the law never corrects (ARPACK finds
the largest to 1e-7 or better here). Above it an eigenvalue the arm feels is a divergence,
however slow; ``runtime.control.prediction`` says how many trials it would take to matter."""


@dataclass
class Spectrum:
    """The map's largest eigenvalues and, for each, how much of it the arm feels.

    ``visibility`` is the largest error an eigenvector makes per its own largest value (both
    max-abs over the trial's samples and joints); a direction is felt when that is at least
    ``invisible`` (``map_spectrum``).
    """

    values: np.ndarray  # complex, by magnitude, largest first
    visibility: np.ndarray
    joints: np.ndarray  # the joint each eigenvector lives on most (its largest share)
    invisible: float
    seconds: float = 0.0
    exact: bool = True  # False: the largest eigenvalue only, to ROUGH_TOLERANCE

    @property
    def felt(self) -> np.ndarray:
        result: np.ndarray = self.visibility >= self.invisible
        return result

    @property
    def rho(self) -> float:
        """The spectral radius."""
        return float(np.abs(self.values).max())

    @property
    def rho_felt(self) -> float | None:
        """The largest eigenvalue among the directions the arm feels: the error's rate for ever
        after (None if every eigenvalue found is drift)."""
        felt = np.abs(self.values)[self.felt]
        return float(felt.max()) if felt.size else None

    @property
    def drift(self) -> float | None:
        """The largest eigenvalue among directions the arm cannot feel, if it is at or above
        ``1 - MARGIN`` (the plan moves along them, the error does not), else None."""
        unfelt = np.abs(self.values)[~self.felt]
        if unfelt.size and float(unfelt.max()) >= 1.0 - MARGIN:
            return float(unfelt.max())
        return None


def _start_vector(size: int) -> np.ndarray:
    """ARPACK's starting vector, the same on every call: without one ARPACK draws it from a
    generator whose state carries over between calls, so the same check could answer
    differently in its last digits from one run (or one call) to the next."""
    return np.random.default_rng(0).standard_normal(size)


def map_spectrum(m: LearningMap, invisible: float) -> Spectrum:
    """The largest eigenvalues of ``m`` by ARPACK on the operator, each with whether the arm
    feels it: ``invisible`` is the error per size under which a direction is drift
    (``Spectrum``).

    Up to ``EXACT_LIMIT`` unknowns the ``EIGENVALUES`` largest, to ``TOLERANCE``. Above, the
    largest alone, to ``ROUGH_TOLERANCE``, made exact when it is near 1; while it is drift, the
    next is found the same way on the map with the drift's directions taken out (they span an
    invariant subspace, so the rest of the spectrum is the spectrum of what is left), up to
    ``EIGENVALUES`` of them.
    """
    import time

    started = time.perf_counter()
    if m.size <= EXACT_LIMIT:
        found = _classified(m, *_eigs(m.operator(), m.size, EIGENVALUES, TOLERANCE), invisible)
        found.seconds = time.perf_counter() - started
        return found
    values: list[np.ndarray] = []
    vectors: list[np.ndarray] = []
    deflated = np.zeros((m.size, 0))
    while True:
        operator = _without(m.operator(), deflated)
        value, vector = _eigs(operator, m.size, 1, ROUGH_TOLERANCE)
        if abs(value[0]) >= NEAR_ONE:
            value, vector = _eigs(operator, m.size, 1, TOLERANCE)
        one = _classified(m, value, vector, invisible)
        values.append(value)
        vectors.append(vector)
        if bool(one.felt[0]) or len(values) >= EIGENVALUES:
            break
        # A complex pair's real and imaginary parts span its invariant plane; a real
        # eigenvector has no imaginary part to add.
        parts = [vector.real] + ([vector.imag] if np.abs(vector.imag).max() > 0 else [])
        deflated, _ = np.linalg.qr(np.hstack([deflated, *parts]))
    found = _classified(m, np.concatenate(values), np.hstack(vectors), invisible)
    found.exact = bool(np.abs(found.values[-1]) >= NEAR_ONE)
    found.seconds = time.perf_counter() - started
    return found


def _without(operator: LinearOperator, basis: np.ndarray) -> LinearOperator:
    """``operator`` on the orthogonal complement of ``basis`` (orthonormal columns)."""
    if basis.shape[1] == 0:
        return operator

    def complement(x: np.ndarray) -> np.ndarray:
        flat = x.reshape(basis.shape[0], -1)
        return flat - basis @ (basis.T @ flat)

    def matvec(v: np.ndarray) -> np.ndarray:
        return complement(operator.matmat(complement(v))).ravel()

    return LinearOperator(operator.shape, matvec=matvec, dtype=float)


def _eigs(
    operator: LinearOperator, size: int, count: int, tolerance: float
) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` largest eigenvalues of ``operator`` and their vectors, largest first."""
    if size <= 2 * count + 2:
        values, vectors = np.linalg.eig(operator.matmat(np.eye(size)))
    else:
        try:
            values, vectors = eigs(operator, k=count, which="LM", tol=tolerance,
                                   ncv=min(size - 1, max(20, 4 * count)), maxiter=100 * size,
                                   v0=_start_vector(size))
        except ArpackNoConvergence as partial:  # what converged, if anything did
            values, vectors = partial.eigenvalues, partial.eigenvectors
            if values.size == 0:
                raise
    order = np.argsort(-np.abs(values))
    return values[order], vectors[:, order]


def _classified(
    m: LearningMap, values: np.ndarray, vectors: np.ndarray, invisible: float
) -> Spectrum:
    ticks, w, n = m.held.ticks, m.width, m.held.joints
    shaped = vectors.reshape(ticks, w, -1)
    # A complex pair's real and imaginary parts span one real plane of motion: its error per
    # size is that plane's, taken over both parts.
    parts = np.concatenate([shaped.real, shaped.imag], axis=-1)
    made = np.abs(m.error(parts)).max(axis=(0, 1))
    own = np.abs(parts).max(axis=(0, 1))
    k = values.shape[0]
    visibility = np.maximum(made[:k], made[k:]) / np.maximum(np.maximum(own[:k], own[k:]), 1e-300)
    share = (np.abs(shaped) ** 2).sum(axis=0).reshape(-1, n, k).sum(axis=0)  # (n, k)
    return Spectrum(values, visibility, share.argmax(axis=0), invisible)


def verdict(spectrum: Spectrum) -> str:
    """``converges``, ``marginal`` or ``diverges`` on the directions the arm feels."""
    rho = spectrum.rho_felt
    if rho is None:  # every eigenvalue found is drift: the felt ones are below the last
        rho = float(np.abs(spectrum.values).min())
    if rho < 1.0 - MARGIN:
        return "converges"
    if rho <= 1.0 + MARGIN:
        return "marginal"
    return "diverges"


def _joint_rates(spectrum: Spectrum, names: list[str]) -> list[str]:
    """The felt eigenvalues above 1, by the joint they live on."""
    out = []
    for value, felt, joint in zip(np.abs(spectrum.values), spectrum.felt, spectrum.joints,
                                  strict=True):
        if felt and value > 1.0 + MARGIN and names[joint] not in out:
            out.append(names[int(joint)])
    return out


def spectrum_summary(spectrum: Spectrum, names: list[str]) -> dict:
    """The JSON form of a spectrum (``malc check --json``)."""
    return {
        "rho": spectrum.rho,
        "rho_felt": spectrum.rho_felt,
        "drift": spectrum.drift,
        "verdict": verdict(spectrum),
        "diverging_joints": _joint_rates(spectrum, names),
        "eigenvalues": [
            {"abs": float(abs(v)), "felt": bool(f), "error_per_size": float(e),
             "joint": names[int(j)]}
            for v, f, e, j in zip(spectrum.values, spectrum.felt, spectrum.visibility,
                                  spectrum.joints, strict=True)
        ],
        "exact": spectrum.exact,
        "seconds": spectrum.seconds,
    }
