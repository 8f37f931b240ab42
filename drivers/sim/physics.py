"""The arm's physics in PyBullet: shared by the ``sim`` driver and the CAN motor emulator.

``PyBulletArm`` loads a URDF arm (by default the packaged two-link arm with Table I's true
values), turns the plane of motion into a base orientation, and plays the MIT motor law

    tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff,   clamped to the torque limit,

at every physics step (``substeps`` steps per control period), as real motors close that loop at
their own inner rate. Optional plant differences: viscous and Coulomb joint friction, a point
payload at the tip, a slow external torque on each joint (a sinusoid of the simulated time),
Gaussian position-sensor noise. And a scripted hand that moves the arm
(``drivers/sim/hand.py``), for ``malc record`` without a person.

Frames (the packaged URDF's convention): joint axes along the base z axis, links along x, angles
from the base x axis. In the vertical plane the base is turned so its y axis points up (gravity
acts in the plane of motion); in the horizontal plane the joint axes are vertical, along gravity,
so gravity exerts no joint torque. A user URDF is placed the same way, or, with plane ``3d``,
upright at the origin under the arm's ``gravity`` vector; its movable joints that are not the
arm's (``ArmDescription.locked``: a gripper's fingers) are held by stiff position motors. The
arm starts at ``driver.sim.start``, else at the task's start (``ArmDescription.start``).

The PyBullet helpers it shares with the runtime's URDF model are in ``drivers.urdf.pybullet_tools``.
"""

from __future__ import annotations

import math
import os
import sys
import weakref
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from drivers.base import ArmDescription
from drivers.errors import BadInput, ConfigError, DriverFault
from drivers.sim.config import SimConfig
from drivers.sim.hand import Hand, read_hand_script
from drivers.urdf.pybullet_tools import (
    TIP_LINK,
    add_point_mass,
    base_orientation,
    disconnect,
    is_packaged_urdf,
    load_arm,
    payload_link,
    pybullet,
    resolve_urdf,
    stdout_to_stderr,
)


def start_pose(arm: ArmDescription, sim: SimConfig, hand: Hand | None = None) -> np.ndarray:
    """Where the simulated arm starts: ``driver.sim.start``, else the task's start
    (``arm.start``), else where the scripted hand first holds it, else q = 0 moved inside the
    position limits: the first reset then begins inside the limits (a Panda's fourth joint
    cannot be at 0)."""
    if sim.start:
        return np.array(sim.start, dtype=float)
    if arm.start:
        return np.array(arm.start, dtype=float)
    if hand is not None:
        return hand.q[0].copy()
    limits = arm.limits
    return np.clip(np.zeros(arm.joints), limits.position_min, limits.position_max)


class PyBulletArm:
    """A URDF arm in its own PyBullet client, torque-controlled by the MIT motor law.

    Parameters
    ----------
    arm:
        The arm: joints, plane, torque limits (the motor law's clamp) and the control period.
    settings:
        The ``[driver.sim]`` settings (urdf, substeps, friction, coulomb, payload_kg,
        disturbance, noise_rad, noise_seed); default: the packaged two-link arm, no plant
        differences.
    torque_limit:
        The motor law's clamp per joint instead of ``arm.limits.torque`` (the CAN emulator's
        motors clamp to their own torque ranges, not to the controller's limits).
    gui:
        Open a PyBullet window instead of the headless DIRECT mode.

    Per-tick calls (``step``, ``read``) allocate no numpy arrays: they fill preallocated ones.
    ``step`` turns the command into Python floats once per call, as PyBullet's own calls build
    small tuples of floats; with the collector frozen for a trial neither costs a pause.
    """

    def __init__(
        self,
        arm: ArmDescription,
        settings: SimConfig | None = None,
        *,
        torque_limit: Sequence[float] | None = None,
        gui: bool = False,
    ) -> None:
        sim = SimConfig() if settings is None else settings
        for key in ("friction", "coulomb", "disturbance"):
            if len(getattr(sim, key)) != arm.joints:
                raise ConfigError(
                    f"driver.sim.{key}: needs one entry per joint ({arm.joints}), "
                    f"got {len(getattr(sim, key))}"
                )
        self.joints: int = arm.joints
        self.period: float = arm.period_s
        self.substeps: int = sim.substeps
        self.physics_dt: float = self.period / self.substeps
        self.plane: str = arm.plane
        if sim.start and len(sim.start) != arm.joints:
            raise ConfigError(
                f"driver.sim.start: needs one entry per joint ({arm.joints}) or none, "
                f"got {len(sim.start)}"
            )
        if arm.plane == "3d" and is_packaged_urdf(sim.urdf):
            raise ConfigError("arm.plane: '3d' is for a URDF arm (arm.urdf); the two-link arm "
                              "moves in a vertical or horizontal plane")
        urdf = resolve_urdf(sim.urdf, "driver.sim.urdf")

        if gui and sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
            # PyBullet would print to stdout and exit the whole process without an X server.
            raise BadInput("--gui needs a display: DISPLAY is not set")
        if gui:
            with stdout_to_stderr():
                self._client = pybullet.connect(pybullet.GUI)
        else:
            self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise BadInput("PyBullet: cannot open a physics client" + (" (GUI)" if gui else ""))
        self._finalizer = weakref.finalize(self, disconnect, self._client)
        try:
            self._setup(arm, sim, urdf, gui)
        except BaseException:
            self.close()
            raise

        n = self.joints
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._tau = np.zeros(n)  # motor torque of the last physics step
        self._motor = [0.0] * n  # motor torque, N m
        self._forces = [0.0] * n  # motor torque minus viscous friction, N m
        limit = arm.limits.torque if torque_limit is None else torque_limit
        self._tau_hi = [float(x) for x in limit]
        self._tau_lo = [-x for x in self._tau_hi]
        self._viscous_list = [float(x) for x in sim.friction]
        self._disturbance = [float(x) for x in sim.disturbance]
        self._disturbed = any(self._disturbance)
        self._disturbance_rate = 2.0 * math.pi / float(sim.disturbance_period_s)
        self._time = 0.0  # simulated seconds since the arm was opened
        self._push = [0.0] * n  # the disturbance's torque over this control period, N m
        self._hand: Hand | None = None
        if sim.hand:
            for key in ("hand_kp", "hand_kd"):
                if len(getattr(sim, key)) != arm.joints:
                    raise ConfigError(f"driver.sim.{key}: needs one entry per joint "
                                      f"({arm.joints}), got {len(getattr(sim, key))}")
            t_hand, q_hand = read_hand_script(Path(sim.hand).expanduser(), arm.joint_names)
            self._hand = Hand(t_hand, q_hand, sim.hand_kp, sim.hand_kd)
        self._steps = 0  # physics steps since the arm was made: the hand's clock
        self._noise_std = float(sim.noise_rad)
        self._noise = np.zeros(n)
        self._rng = np.random.default_rng(sim.noise_seed)
        self.reset_state(start_pose(arm, sim, self._hand), np.zeros(n))

    def _setup(self, arm: ArmDescription, sim: SimConfig, urdf: Path, gui: bool) -> None:
        c = self._client
        pybullet.resetSimulation(physicsClientId=c)
        pybullet.setGravity(*arm.gravity, physicsClientId=c)
        pybullet.setPhysicsEngineParameter(
            fixedTimeStep=self.physics_dt, numSubSteps=0, physicsClientId=c
        )
        self.body, self.joint_indices = load_arm(
            c, urdf, arm.joint_names, "driver.sim.urdf", base_orientation(self.plane),
            locked=dict(arm.locked),
        )
        if sim.payload_kg > 0:
            tip = payload_link(c, self.body, sim.payload_link, self.joint_indices)
            if tip is None:
                raise ConfigError(
                    f"driver.sim.payload_link: {urdf.name} has no link named "
                    f"{sim.payload_link or TIP_LINK!r} to carry the payload"
                )
            add_point_mass(c, self.body, tip, float(sim.payload_kg))
        coulomb = [float(x) for x in sim.coulomb]
        if any(coulomb):
            # Coulomb friction with true stiction: a velocity motor held at zero speed whose force
            # is capped at the friction torque; the constraint solver handles the sticking phase.
            pybullet.setJointMotorControlArray(
                self.body, self.joint_indices, pybullet.VELOCITY_CONTROL,
                targetVelocities=[0.0] * self.joints, forces=coulomb, physicsClientId=c,
            )
        if gui:
            pybullet.resetDebugVisualizerCamera(
                cameraDistance=2.0, cameraYaw=0.0,
                cameraPitch=-10.0 if self.plane == "vertical" else -80.0,
                cameraTargetPosition=(0.3, 0.0, 0.0), physicsClientId=c,
            )

    # -- state ------------------------------------------------------------------------------

    @property
    def client(self) -> int:
        """The PyBullet physics client id of this arm."""
        return self._client

    def _sense(self) -> None:
        self._states = pybullet.getJointStates(
            self.body, self.joint_indices, physicsClientId=self._client
        )
        q, qd = self._q, self._qd
        for j, state in enumerate(self._states):
            q[j] = state[0]
            qd[j] = state[1]

    def reset_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Put the arm at joint positions ``q`` (rad) and velocities ``qd`` (rad/s), at once."""
        c = self._client
        for j, index in enumerate(self.joint_indices):
            pybullet.resetJointState(
                self.body, index, float(q[j]), float(qd[j]), physicsClientId=c
            )
        self._tau[:] = 0.0
        self._motor[:] = [0.0] * self.joints
        self._sense()

    def step(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
        steps: int | None = None,
    ) -> None:
        """Advance ``steps`` physics steps (default ``substeps``: one control period).

        At every physics step ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff`` from the
        current state, clamped to the torque limit, minus viscous friction; Coulomb friction
        and the payload act through the physics; the disturbance, evaluated at the start of the
        call, is added to the joint's torque as an outside load the motor does not report.
        """
        # For a handful of joints, plain floats beat numpy ufuncs (about 0.3 us per call) several
        # times over, so the law runs on the floats PyBullet hands back and on the command as
        # Python floats (converted once per control period, zero-order hold).
        c, body, index, n = self._client, self.body, self.joint_indices, self.joints
        q_ref_, qd_ref_, kp_, kd_, tau_ff_ = (
            q_ref.tolist(), qd_ref.tolist(), kp.tolist(), kd.tolist(), tau_ff.tolist()
        )
        hi, lo, viscous = self._tau_hi, self._tau_lo, self._viscous_list
        motor, forces, push = self._motor, self._forces, self._push
        substeps = self.substeps if steps is None else steps
        if self._disturbed:  # slow beside a period: held over it
            phase = math.sin(self._disturbance_rate * self._time)
            for j in range(n):
                push[j] = self._disturbance[j] * phase
        self._time += substeps * self.physics_dt
        states = self._states
        get_states, set_control, step = (
            pybullet.getJointStates, pybullet.setJointMotorControlArray, pybullet.stepSimulation
        )
        torque_control = pybullet.TORQUE_CONTROL
        hand = self._hand
        if hand is not None:  # the script's target over this period (held, as a command is)
            hand_q, hand_qd = hand.target(self._steps * self.physics_dt)
            hand_kp, hand_kd = hand.kp, hand.kd
        self._steps += substeps
        for _ in range(substeps):
            for j in range(n):
                q, qd = states[j][0], states[j][1]
                tau = kp_[j] * (q_ref_[j] - q) + kd_[j] * (qd_ref_[j] - qd) + tau_ff_[j]
                if tau > hi[j]:
                    tau = hi[j]
                elif tau < lo[j]:
                    tau = lo[j]
                elif tau != tau:
                    # NaN would poison the simulation state for good: refuse it like a motor
                    # refusing a corrupt frame (the loop ends the trial with this reason).
                    raise DriverFault(f"non-finite torque command on joint {j}")
                motor[j] = tau
                forces[j] = tau - viscous[j] * qd + push[j]
                if hand is not None:  # a person's pull, which the motor does not measure
                    forces[j] += hand_kp[j] * (hand_q[j] - q) + hand_kd[j] * (hand_qd[j] - qd)
            # TORQUE_CONTROL holds for one physics step only: set it before each step.
            set_control(body, index, torque_control, forces=forces, physicsClientId=c)
            step(physicsClientId=c)
            states = get_states(body, index, physicsClientId=c)
        self._states = states
        q_, qd_, tau_ = self._q, self._qd, self._tau
        for j in range(n):
            q_[j] = states[j][0]
            qd_[j] = states[j][1]
            tau_[j] = motor[j]

    def read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        """Fill ``q`` (with sensor noise if configured), ``qd`` and ``tau`` in place.

        ``tau`` is the motor torque applied in the last physics step (what a motor reports;
        friction is the plant's and is not in it).
        """
        if self._noise_std > 0:
            self._rng.standard_normal(out=self._noise)
            np.multiply(self._noise, self._noise_std, out=q)
            np.add(q, self._q, out=q)
        else:
            q[:] = self._q
        qd[:] = self._qd
        tau[:] = self._tau

    def release(self) -> None:
        """Motors off: the reported torque is zero until the next ``step`` (which then holds)."""
        self._tau[:] = 0.0
        self._motor[:] = [0.0] * self.joints

    def close(self) -> None:
        """Disconnect the physics client. May be called twice."""
        self._finalizer()

    def __enter__(self) -> PyBulletArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
