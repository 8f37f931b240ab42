"""An n-joint model ``g`` by PyBullet inverse dynamics on a URDF with modelled parameters.

``UrdfArm(config)`` loads ``config.model.urdf`` into its own headless PyBullet client, with
gravity as the ``sim`` driver applies it (``config.arm.plane``, or ``arm.gravity`` for a 3-D arm),
and answers ``inverse_dynamics(q, qd, qdd) -> tau`` over whole trials (the same vectorised API as
``runtime.arm.models.TwoLinkArm``). ``model.kind = "urdf-inertia"`` keeps only ``M(q) qdd``.

Which parameters: a URDF carries its own masses, inertias and lengths, and those are the model's.
The model URDF may differ from the plant's (``driver.sim.urdf``): a CAD estimate against the real
arm. ``model.scale`` multiplies every link's mass and principal inertias (a model off by 20 %
is ``scale = 0.8`` or ``1.2``: the centres of mass stay where they are), and ``model.payload_kg``
puts a point mass the model knows of on ``model.payload_link``. The one exception is the
packaged two-link URDF (``model.urdf = "two_link"`` or its installed path): it is the *true*
arm, so the model rebuilds it with ``config.model``'s ``m1``, ``m2`` and ``l`` (Table I's
modelled values by default), keeping uniform links. For any other URDF ``m1, m2, l`` are ignored.

Joints are the arm's by name (``arm.joints``); the URDF's other movable joints (a gripper's
fingers) are held at ``arm.locked``'s positions, with no speed or acceleration, so their mass
rides on the arm as it does in the plant.

PyBullet has no batch call, so samples are computed one by one in a Python loop (about 2 us
each): this runs between trials, never on the tick path.
"""

from __future__ import annotations

import os
import tempfile
import weakref
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drivers.base import GRAVITY
from drivers.urdf.pybullet_tools import (
    add_point_mass,
    disconnect,
    is_packaged_urdf,
    load_arm,
    locked_positions,
    payload_link,
    pybullet,
    resolve_urdf,
    two_link_urdf_text,
)
from runtime.errors import BadInput, ConfigError

if TYPE_CHECKING:
    from runtime.config import RunConfig


class UrdfArm:
    """Inverse dynamics of a URDF arm: ``tau = M(q) qdd + C(q, qd) qd + G(q)``, N m.

    Parameters
    ----------
    config:
        A validated run configuration: ``config.model`` (urdf; m1, m2, l for the packaged arm),
        ``config.arm`` (joints, plane).
    inertia_only:
        Keep only ``M(q) qdd``, the analogue of the paper's model (25): no Coriolis,
        centrifugal or gravity terms.
    """

    def __init__(self, config: RunConfig, *, inertia_only: bool = False) -> None:
        model = config.model
        self.joints: int = config.joints
        self.inertia_only = inertia_only
        self.plane = config.arm.plane
        # PyBullet's inverse dynamics works in the base frame and ignores the base orientation,
        # so gravity is given in base coordinates (the sim driver's convention): along -y in the
        # vertical plane, along the joint axes (-z, no joint torque) in the horizontal one; a 3-D
        # arm's base is not turned, so its base frame is the world's.
        self.gravity = 0.0 if inertia_only else GRAVITY
        if inertia_only:
            gravity: tuple[float, float, float] = (0.0, 0.0, 0.0)
        elif self.plane == "vertical":
            gravity = (0.0, -GRAVITY, 0.0)
        else:
            gravity = config.arm.gravity_vector()
        self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise BadInput("model: PyBullet cannot open a physics client")
        self._finalizer = weakref.finalize(self, disconnect, self._client)
        try:
            pybullet.setGravity(*gravity, physicsClientId=self._client)
            if is_packaged_urdf(model.urdf):
                self.urdf = "two_link"
                self.body, self._index = self._load_packaged(model.m1, model.m2, model.l)
            else:
                path = resolve_urdf(model.urdf, "model.urdf")
                self.urdf = str(path)
                self.body, self._index = load_arm(
                    self._client, path, config.arm.joints, "model.urdf",
                    locked=config.arm.locked,
                )
            self._scale_and_load(model.scale, model.payload_kg, model.payload_link)
            # inverse dynamics takes every movable joint: the locked ones at their positions
            positions = locked_positions(self._client, self.body)
            order = sorted(positions)
            self._dofs = len(order)
            self._template = np.array([positions[j] for j in order])
            self._columns = np.array([order.index(j) for j in self._index])
        except BaseException:
            self.close()
            raise

    def _scale_and_load(self, scale: float, payload_kg: float, link_name: str) -> None:
        c, body = self._client, self.body
        if scale != 1.0:
            for link in range(-1, pybullet.getNumJoints(body, physicsClientId=c)):
                mass, _, inertia = pybullet.getDynamicsInfo(body, link, physicsClientId=c)[:3]
                pybullet.changeDynamics(
                    body, link, mass=mass * scale,
                    localInertiaDiagonal=[x * scale for x in inertia], physicsClientId=c,
                )
        if payload_kg > 0:
            carrier = payload_link(c, body, link_name, self._index)
            if carrier is None:
                raise ConfigError(f"model.payload_link: the model URDF has no link {link_name!r}")
            add_point_mass(c, body, carrier, payload_kg)  # as the sim driver adds one

    def _load_packaged(self, m1: float, m2: float, l: float) -> tuple[int, list[int]]:  # noqa: E741
        fd, name = tempfile.mkstemp(prefix="malc-model-", suffix=".urdf")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(two_link_urdf_text(m1, m2, l))
            return load_arm(self._client, Path(name), self.joints, "model.urdf")
        finally:
            os.unlink(name)  # PyBullet has read it; the model lives in the client now

    def inverse_dynamics(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
        """Torques (N m) for positions, velocities, accelerations of shape (N+1, n) or (n,)."""
        q, qd, qdd = (np.asarray(x, dtype=float) for x in (q, qd, qdd))
        if not (q.shape == qd.shape == qdd.shape) or q.shape[-1:] != (self.joints,):
            raise BadInput(
                f"model: q, qd, qdd must share a shape (..., {self.joints}), "
                f"got {q.shape}, {qd.shape}, {qdd.shape}"
            )
        rows = int(np.prod(q.shape[:-1], dtype=int))
        cols = self._columns
        full_q = np.tile(self._template, (rows, 1))
        full_qd = np.zeros((rows, self._dofs))
        full_qdd = np.zeros((rows, self._dofs))
        full_q[:, cols] = q.reshape(-1, self.joints)
        if not self.inertia_only:
            full_qd[:, cols] = qd.reshape(-1, self.joints)
        full_qdd[:, cols] = qdd.reshape(-1, self.joints)
        tau = np.empty((rows, self.joints))
        body, c, solve = self.body, self._client, pybullet.calculateInverseDynamics
        for k in range(rows):
            tau[k] = np.asarray(solve(
                body, full_q[k].tolist(), full_qd[k].tolist(), full_qdd[k].tolist(),
                physicsClientId=c,
            ))[cols]
        return tau.reshape(q.shape)

    def close(self) -> None:
        """Disconnect the physics client. May be called twice."""
        self._finalizer()

    def __enter__(self) -> UrdfArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
