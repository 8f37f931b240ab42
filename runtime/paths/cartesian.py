"""A Cartesian path of the tool, turned into a joint-space desired path by inverse kinematics.

``task.kind = "cartesian"`` (``[task.cartesian]``): the tool link's origin starts where the arm
puts it at ``start`` (joint positions, rad) and follows a straight line by ``offset``, or a full
circle of ``radius`` in the plane normal to ``normal``, back to its start. The timing along the
path is the quintic ``s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5`` over ``task.duration``, so the tool
starts and ends at rest with zero acceleration. The tool's orientation is held at its start.

Each sample is solved by PyBullet's damped least-squares inverse kinematics
(``calculateInverseKinematics``) on the arm's URDF, seeded with the previous sample's solution
and with the joint limits and the start pose as its null-space rest pose, so a redundant arm (7
joints for a 6-D target) stays near its start instead of drifting through its self-motion. A
sample the solver does not reach within ``IK_TOLERANCE_M`` refuses the task before anything
moves; the joint path's velocities and accelerations are its second-order finite differences.
``preflight.check_task`` then checks it against the position, velocity and torque limits.

``ToolKinematics`` also gives the tool position of measured joint positions, for the trial
summary's ``tool_error_mm``: the largest distance of the tool from its desired path over a
trial, in millimetres.
"""

from __future__ import annotations

import math
import weakref
from typing import TYPE_CHECKING

import numpy as np

from drivers.urdf.pybullet_tools import (
    base_orientation,
    disconnect,
    find_link,
    load_arm,
    pybullet,
    resolve_urdf,
)
from runtime.errors import BadInput, ConfigError
from runtime.paths.tasks import sample_times
from runtime.trial import DesiredPath

if TYPE_CHECKING:
    from runtime.config import RunConfig

IK_TOLERANCE_M = 1e-4
"""Largest distance, m, between a sample's target and where its IK solution puts the tool."""


class PathRefused(BadInput):
    """The tool path cannot be turned into joint space; nothing has moved."""


class ToolKinematics:
    """The arm's URDF in a headless PyBullet client: the tool's forward and inverse kinematics.

    The URDF is ``arm.urdf`` (else ``driver.sim.urdf``), placed as the sim driver places it, its
    locked joints held where ``arm.locked`` says.
    """

    def __init__(self, config: RunConfig) -> None:
        from drivers.sim.config import SimConfig

        arm = config.arm
        name = arm.urdf or config.driver.table_settings("sim", SimConfig).urdf
        tool = config.task.cartesian.tool_link
        self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise BadInput("task.cartesian: PyBullet cannot open a physics client")
        self._finalizer = weakref.finalize(self, disconnect, self._client)
        try:
            path = resolve_urdf(name, "arm.urdf")
            self.body, self.joints = load_arm(
                self._client, path, arm.joints, "arm.urdf", base_orientation(arm.plane),
                locked=arm.locked,
            )
            link = find_link(self._client, self.body, tool)
            if link is None:
                raise ConfigError(f"task.cartesian.tool_link: {path.name} has no link {tool!r}")
            self.tool = link
            c, body = self._client, self.body
            movable = [
                j for j in range(pybullet.getNumJoints(body, physicsClientId=c))
                if pybullet.getJointInfo(body, j, physicsClientId=c)[2] != pybullet.JOINT_FIXED
            ]
            self._dofs = movable
            self._columns = [movable.index(j) for j in self.joints]
            # every movable joint's position: the locked ones stay at these
            self._rest = np.array([pybullet.getJointState(body, j, physicsClientId=c)[0]
                                   for j in movable])
        except BaseException:
            self.close()
            raise

    def set_joints(self, q: np.ndarray) -> None:
        c = self._client
        for k, j in enumerate(self.joints):
            pybullet.resetJointState(self.body, j, float(q[k]), 0.0, physicsClientId=c)

    def pose(self, q: np.ndarray) -> tuple[np.ndarray, tuple[float, ...]]:
        """The tool's position (3,), m, and orientation (quaternion x, y, z, w) at ``q``."""
        self.set_joints(q)
        state = pybullet.getLinkState(self.body, self.tool, computeForwardKinematics=True,
                                      physicsClientId=self._client)
        return np.array(state[4]), tuple(state[5])

    def positions(self, q: np.ndarray) -> np.ndarray:
        """The tool's positions (K, 3), m, for joint positions (K, n)."""
        return np.array([self.pose(row)[0] for row in np.asarray(q, dtype=float)])

    def _full(self, q: np.ndarray) -> list[float]:
        full = self._rest.copy()
        full[self._columns] = q
        return full.tolist()

    def solve(self, target: np.ndarray, orientation: tuple[float, ...], seed: np.ndarray,
              rest: np.ndarray, iterations: int) -> np.ndarray:
        """Joint positions (n,) that put the tool at ``target`` with ``orientation``.

        Newton steps on the tool's 6-D pose error with the pseudo-inverse of its Jacobian
        (PyBullet's ``calculateJacobian``), from ``seed``, then one step toward ``rest`` in the
        Jacobian's null space (a redundant arm's self-motion, which leaves the tool still).
        """
        c, body, cols = self._client, self.body, self._columns
        q = np.array(seed, dtype=float)
        target_rotation = _rotation(orientation)
        jacobian = np.zeros((6, len(cols)))
        for _ in range(iterations):
            position, current = self.pose(q)
            error = np.concatenate([target - position,
                                    _rotation_error(target_rotation, _rotation(current))])
            full = self._full(q)
            zeros = [0.0] * len(full)
            linear, angular = pybullet.calculateJacobian(
                body, self.tool, [0.0, 0.0, 0.0], full, zeros, zeros, physicsClientId=c
            )
            jacobian[:3] = np.asarray(linear)[:, cols]
            jacobian[3:] = np.asarray(angular)[:, cols]
            pseudo = np.linalg.pinv(jacobian, rcond=1e-6)
            if np.abs(error).max() < 1e-7:  # 0.1 um: PyBullet's link poses are single precision
                break
            q = q + pseudo @ error
        null_space = np.eye(len(cols)) - pseudo @ jacobian
        return q + null_space @ (0.05 * (rest - q))

    def close(self) -> None:
        """Disconnect the physics client. May be called twice."""
        self._finalizer()

    def __enter__(self) -> ToolKinematics:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _rotation(quaternion: tuple[float, ...]) -> np.ndarray:
    return np.asarray(pybullet.getMatrixFromQuaternion(quaternion), dtype=float).reshape(3, 3)


def _rotation_error(target: np.ndarray, current: np.ndarray) -> np.ndarray:
    """The rotation vector (world frame, rad) that turns ``current`` into ``target``."""
    r = target @ current.T
    vector = 0.5 * np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    sine = float(np.linalg.norm(vector))
    angle = math.atan2(sine, (np.trace(r) - 1.0) / 2.0)
    return vector if sine < 1e-12 else vector * (angle / sine)


def timing(tau: np.ndarray) -> np.ndarray:
    """The quintic rest-to-rest timing law ``s(tau)`` on [0, 1]."""
    result: np.ndarray = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    return result


def tool_targets(config: RunConfig, start: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The tool's desired positions (K, 3), m, at times ``t`` from ``start`` (3,)."""
    cart = config.task.cartesian
    s = timing(t / t[-1])
    if cart.shape == "line":
        return start + s[:, None] * np.asarray(cart.offset, dtype=float)
    normal = np.asarray(cart.normal, dtype=float)
    normal = normal / np.linalg.norm(normal)
    # The centre lies one radius from the start along the plane's first axis: normal x z, or
    # normal x x when the normal is (nearly) vertical.
    axis = np.cross(normal, [0.0, 0.0, 1.0])
    if np.linalg.norm(axis) < 0.1:
        axis = np.cross(normal, [1.0, 0.0, 0.0])
    u = axis / np.linalg.norm(axis)
    v = np.cross(normal, u)
    centre = start + cart.radius * u
    angle = 2.0 * math.pi * s
    result: np.ndarray = centre - cart.radius * (
        np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * v
    )
    return result


def cartesian_path(config: RunConfig) -> DesiredPath:
    """The joint-space desired path of ``config``'s Cartesian task (see the module docstring).

    Raises ``PathRefused`` for a sample the inverse kinematics cannot reach.
    """
    cart = config.task.cartesian
    rate = config.loop.rate_hz
    t = sample_times(config.task.duration, rate)
    start_q = np.asarray(cart.start, dtype=float)
    with ToolKinematics(config) as kin:
        start, orientation = kin.pose(start_q)
        targets = tool_targets(config, start, t)
        q = np.empty((t.shape[0], config.joints))
        q[0] = start_q
        for k in range(1, t.shape[0]):
            q[k] = kin.solve(targets[k], orientation, q[k - 1], start_q, cart.ik_iterations)
            reached = kin.pose(q[k])[0]
            miss = float(np.linalg.norm(reached - targets[k]))
            if not miss <= IK_TOLERANCE_M:
                raise PathRefused(
                    f"task refused: the tool path at t = {t[k]:.3f} s is not reachable: inverse "
                    f"kinematics leaves the tool {miss * 1000:.3g} mm from it"
                )
    period = 1.0 / rate
    qd: np.ndarray = np.asarray(np.gradient(q, period, axis=0, edge_order=2))
    qdd: np.ndarray = np.asarray(np.gradient(qd, period, axis=0, edge_order=2))
    # The timing law starts and ends at rest with zero acceleration: say so exactly.
    qd[0] = qd[-1] = 0.0
    qdd[0] = qdd[-1] = 0.0
    return DesiredPath(t=t, q=q, qd=qd, qdd=qdd)


class ToolPathError:
    """The tool's path error of a trial: the largest distance, mm, of the tool from where the
    desired path puts it (the path the IK solved for), by forward kinematics of the measured
    joint positions. Made once per run; holds a PyBullet client until ``close``."""

    def __init__(self, config: RunConfig, desired: DesiredPath) -> None:
        self._kinematics = ToolKinematics(config)
        self._desired = self._kinematics.positions(desired.q)

    def __call__(self, q: np.ndarray) -> float:
        """``q``: the measured positions of the trial's first ``len(q)`` ticks, (K, n), rad."""
        if q.shape[0] == 0:
            return float("nan")
        error = self._kinematics.positions(q) - self._desired[: q.shape[0]]
        return float(np.linalg.norm(error, axis=1).max() * 1000.0)

    def close(self) -> None:
        self._kinematics.close()
