"""PyBullet helpers shared by the ``sim`` driver and the runtime's URDF model (driver contract).

Neutral ground: the simulated arm (``drivers.sim.physics``) and the inverse-dynamics model
(``runtime.arm.urdf_model``) load URDF arms the same way (fixed base, zero damping, velocity motors
off, the base turned for the plane of motion), so both use these helpers and neither imports the
other. Imports nothing of the runtime.

Importing this module imports PyBullet with its build banner kept off stdout and stderr, so
``malc run --json`` keeps stdout to JSON lines.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from types import ModuleType

from drivers.errors import ConfigError
from drivers.urdf.files import (  # noqa: F401 - re-exported: the sim driver and model use them
    PACKAGED_URDF_NAME,
    UrdfError,
    is_packaged_urdf,
    packaged_urdf,
    resolve_urdf_path,
)


@contextlib.contextmanager
def c_output_silenced() -> Iterator[None]:
    """Point fds 1 and 2 at /dev/null for the block: PyBullet prints URDF parse errors from C,
    on stdout (which may carry JSON lines); the error it raises becomes malc's own one line."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


def _import_pybullet_quietly() -> ModuleType:
    """Import pybullet with its C banner silenced."""
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    with c_output_silenced():
        import pybullet
    return pybullet


pybullet = _import_pybullet_quietly()


@contextlib.contextmanager
def stdout_to_stderr() -> Iterator[None]:
    """Send what C code prints on fd 1 to fd 2 (the GUI's start-up chatter), then restore."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        ctypes.CDLL(None).fflush(None)
        os.dup2(saved, 1)
        os.close(saved)

TIP_LINK = "tip"


def _set(root: ET.Element, path: str, attribute: str, value: float | str) -> None:
    element = root.find(path)
    if element is None:
        raise RuntimeError(f"the packaged URDF has no {path}")  # a packaging bug, not input
    element.set(attribute, value if isinstance(value, str) else repr(float(value)))


def two_link_urdf_text(m1: float, m2: float, l: float) -> str:  # noqa: E741 - the paper's symbol
    """The packaged two-link URDF with other masses and link length (uniform links kept).

    Used for models with *modelled* parameters (Table I's ``m1M, m2M, lM``): link i's centre of
    mass sits at l/2, its inertia about it is ``m l^2 / 12``, joint 2 and the tip at l.
    """
    root = ET.parse(packaged_urdf()).getroot()
    for name, mass in (("link1", m1), ("link2", m2)):
        link = f"./link[@name='{name}']"
        _set(root, f"{link}/inertial/origin", "xyz", f"{l / 2!r} 0 0")
        _set(root, f"{link}/inertial/mass", "value", mass)
        _set(root, f"{link}/inertial/inertia", "iyy", mass * l**2 / 12)
        _set(root, f"{link}/inertial/inertia", "izz", mass * l**2 / 12)
        _set(root, f"{link}/visual/origin", "xyz", f"{l / 2!r} 0 0")
        _set(root, f"{link}/visual/geometry/cylinder", "length", l)
    for joint in ("elbow", "tip_joint"):
        _set(root, f"./joint[@name='{joint}']/origin", "xyz", f"{l!r} 0 0")
    return ET.tostring(root, encoding="unicode")


def resolve_urdf(name: str, where: str) -> Path:
    """The URDF file a config names ("" = packaged, ``pybullet_data/...``); a missing file is a
    ConfigError."""
    try:
        return resolve_urdf_path(name, where)
    except UrdfError as exc:
        raise ConfigError(str(exc)) from None


def base_orientation(plane: str) -> tuple[float, float, float, float]:
    """Base quaternion: vertical turns base +y to world +z (up), horizontal keeps z up."""
    if plane == "vertical":
        x, y, z, w = pybullet.getQuaternionFromEuler((math.pi / 2, 0.0, 0.0))
        return (x, y, z, w)
    return (0.0, 0.0, 0.0, 1.0)


LOCK_FORCE = 1e5
"""Force or torque (N, N m) of the position motor that holds a locked joint: a stiff hold."""


def load_arm(
    client: int,
    urdf: Path,
    joints: int | Sequence[str],
    where: str,
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0),
    locked: Mapping[str, float] | None = None,
) -> tuple[int, list[int]]:
    """Load ``urdf`` with a fixed base at the origin; return the body and the arm's joints.

    ``joints`` names the arm's joints in the arm's order (or, for a URDF whose joint names the
    config does not use, gives their number: then every movable joint is the arm's, in file
    order). ``locked`` maps the other movable joints to the positions they are held at, by a
    stiff position motor (a gripper's fingers); a movable joint not named there is held at the
    position nearest 0 within its limits.

    Damping is set to zero on every link (PyBullet's default of 0.04 would add a drag the
    equations don't have), sleeping is disabled, and the default velocity motors are switched
    off, so that torque control acts alone.
    """
    try:
        with c_output_silenced():
            body = pybullet.loadURDF(
                str(urdf),
                basePosition=(0.0, 0.0, 0.0),
                baseOrientation=orientation,
                useFixedBase=True,
                flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                physicsClientId=client,
            )
    except pybullet.error as exc:
        raise ConfigError(f"{where}: PyBullet cannot load {urdf}: {exc}") from exc
    infos = [
        pybullet.getJointInfo(body, j, physicsClientId=client)
        for j in range(pybullet.getNumJoints(body, physicsClientId=client))
    ]
    by_name = {info[1].decode(): info[0] for info in infos if info[2] != pybullet.JOINT_FIXED}
    names = None if isinstance(joints, int) else list(joints)
    count = joints if isinstance(joints, int) else len(joints)
    if names is not None and all(name in by_name for name in names):
        movable = [by_name[name] for name in names]
    elif names is not None and any(name in by_name for name in names):
        missing = next(name for name in names if name not in by_name)
        raise ConfigError(f"{where}: {urdf.name} has no movable joint {missing!r} "
                          f"(movable: {', '.join(by_name)})")
    else:
        movable = list(by_name.values())
        if len(movable) != count:
            raise ConfigError(
                f"{where}: {urdf.name} has {len(movable)} movable joints, arm.joints names {count}"
            )
    locked = dict(locked or {})
    for name, index in by_name.items():
        if index in movable:
            continue
        lower, upper = infos[index][8], infos[index][9]
        position = locked.get(name, min(max(0.0, lower), upper) if lower <= upper else 0.0)
        pybullet.resetJointState(body, index, position, 0.0, physicsClientId=client)
        pybullet.setJointMotorControl2(
            body, index, pybullet.POSITION_CONTROL, targetPosition=position, force=LOCK_FORCE,
            physicsClientId=client,
        )
    for link in range(-1, pybullet.getNumJoints(body, physicsClientId=client)):
        pybullet.changeDynamics(
            body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
            physicsClientId=client,
        )
    # Bullet puts slow bodies to sleep: a resting or slowly creeping arm would freeze and then
    # ignore small torques (measured: an arm creeping at 1e-4 rad/s stopped after 2 s).
    pybullet.changeDynamics(
        body, -1, activationState=pybullet.ACTIVATION_STATE_DISABLE_SLEEPING,
        physicsClientId=client,
    )
    pybullet.setJointMotorControlArray(
        body, movable, pybullet.VELOCITY_CONTROL, forces=[0.0] * count, physicsClientId=client
    )
    return body, movable


def locked_positions(client: int, body: int) -> dict[int, float]:
    """The positions of the movable joints, by PyBullet joint index (after ``load_arm``)."""
    return {
        j: pybullet.getJointState(body, j, physicsClientId=client)[0]
        for j in range(pybullet.getNumJoints(body, physicsClientId=client))
        if pybullet.getJointInfo(body, j, physicsClientId=client)[2] != pybullet.JOINT_FIXED
    }


def add_point_mass(client: int, body: int, link: int, kg: float) -> None:
    """Add a point mass at ``link``'s centre of mass: its own inertia is negligible, its lever
    arm is the link's. A massless link (the two-link arm's ``tip``) gets a tiny inertia, which
    PyBullet needs for a body with mass."""
    mass = pybullet.getDynamicsInfo(body, link, physicsClientId=client)[0]
    if mass > 0:
        pybullet.changeDynamics(body, link, mass=mass + kg, physicsClientId=client)
    else:
        pybullet.changeDynamics(
            body, link, mass=kg, localInertiaDiagonal=(1e-9,) * 3, physicsClientId=client
        )


def payload_link(client: int, body: int, name: str, arm_joints: Sequence[int]) -> int | None:
    """The link index a payload sits on: ``name``, or the two-link arm's ``tip``, or the child
    link of the arm's last joint (a PyBullet link index equals its parent joint's index)."""
    if name:
        return find_link(client, body, name)
    tip = find_link(client, body, TIP_LINK)
    return tip if tip is not None else int(arm_joints[-1])


def find_link(client: int, body: int, name: str) -> int | None:
    """Index of the link called ``name``, or None."""
    for j in range(pybullet.getNumJoints(body, physicsClientId=client)):
        if pybullet.getJointInfo(body, j, physicsClientId=client)[12].decode() == name:
            return j
    return None


def disconnect(client: int) -> None:
    """Disconnect a PyBullet physics client; a client already gone is not an error."""
    try:
        pybullet.disconnect(physicsClientId=client)
    except pybullet.error:
        pass  # already gone (e.g. the GUI window was closed by the user)
