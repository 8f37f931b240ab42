"""The arm as Foxglove's 3D panel draws it: a self-contained URDF and the links' transforms.

Which URDF: ``driver.sim.urdf``, the arm the ``sim`` driver and the CAN emulator load (the
packaged two-link arm by default). Its movable joints are the arm's joints in PyBullet's order
(depth first from the root link, children in the order their joints appear in the file), the
order in which the sim driver maps them to ``arm.joints``.

What a trial file carries (``/robot_description``, schema ``std_msgs/String``: Foxglove's URDF
layer reads the URDF from a topic of that schema, field ``data``):

- the URDF text, with every mesh the display needs embedded as a ``data:`` URL (base64, with
  the media type Foxglove's model loader picks its parser by: ``model/stl``, ``model/obj``,
  ``model/vnd.collada+xml``, ``model/gltf-binary``). The Foxglove app fetches any URL that is
  not ``package://`` with the browser's own ``fetch``, which reads ``data:`` URLs, so the file
  needs no server, no ROS package path and no network. Mesh file names are resolved as PyBullet
  resolves them: relative to the URDF's folder, ``package://`` and ``model://`` stripped, then
  up the URDF's parent folders and in ``pybullet_data``. A mesh that cannot be found stays as it
  was and is listed in ``missing_meshes``.
- only the geometry Foxglove shows: its URDF layer draws a link's visuals and falls back to the
  collision geometry only for links without any, so the collision elements of links that have
  visuals are dropped (the Panda's collision meshes are a fifth of its visual ones).

``/tf`` (``foxglove.FrameTransforms``) gives the links' poses for the measured joint angles:
for each movable joint the transform from its parent link to its child link (the joint's
origin, then the rotation about its axis, or the translation along it for a prismatic joint),
and once per file the static ones: ``world`` to the root link (the base orientation of the
arm's plane, as the sim driver places it) and the fixed joints. Quaternions are ``x, y, z, w``.
"""

from __future__ import annotations

import base64
import hashlib
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.errors import BadInput

if TYPE_CHECKING:
    from runtime.config import RunConfig

WORLD_FRAME = "world"
MOVABLE = ("revolute", "continuous", "prismatic")

#: Mesh file extension -> the media type Foxglove's model loader recognises.
MESH_MEDIA_TYPES = {
    ".stl": "model/stl",
    ".obj": "model/obj",
    ".dae": "model/vnd.collada+xml",
    ".glb": "model/gltf-binary",
    ".gltf": "model/gltf+json",
}


class RobotModelError(BadInput):
    """The URDF cannot describe the arm (unreadable, or not as many movable joints)."""


def rpy_quaternion(rpy: tuple[float, float, float]) -> np.ndarray:
    """URDF ``rpy`` (fixed axes X, then Y, then Z) as a quaternion ``x, y, z, w``."""
    r, p, y = (0.5 * float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), \
        math.sin(y)
    return np.array([
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
        cr * cp * cy + sr * sp * sy,
    ])


def quaternion_product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a b`` of quaternions ``x, y, z, w`` (broadcast over leading axes)."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, float), -1, 0)
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vector ``v`` rotated by the unit quaternion ``q`` (``x, y, z, w``)."""
    u, w = q[:3], q[3]
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def _floats(text: str | None, default: tuple[float, ...]) -> np.ndarray:
    if text is None:
        return np.array(default, dtype=float)
    values = [float(x) for x in text.split()]
    if len(values) != len(default):
        raise RobotModelError(f"expected {len(default)} numbers, got {text!r}")
    return np.array(values, dtype=float)


@dataclass(frozen=True)
class UrdfJoint:
    """One URDF joint: its links, its origin (translation and quaternion) and its axis."""

    name: str
    kind: str
    parent: str
    child: str
    xyz: np.ndarray
    quaternion: np.ndarray
    axis: np.ndarray


@dataclass
class RobotModel:
    """The arm's URDF for display and its kinematic tree (see the module docstring)."""

    source: Path
    name: str
    root_link: str
    joints: list[UrdfJoint]
    movable: list[UrdfJoint]
    base_quaternion: np.ndarray
    display_urdf: str
    sha256: str
    world_frame: str = WORLD_FRAME
    missing_meshes: list[str] = field(default_factory=list)
    embedded_meshes: int = 0

    @property
    def joint_names(self) -> list[str]:
        """Names of the movable joints in the arm's joint order (as the URDF names them)."""
        return [j.name for j in self.movable]

    # -- transforms ---------------------------------------------------------------------------

    def static_transforms(self, time_ns: int) -> list[dict[str, Any]]:
        """``world`` to the root link, and every fixed joint: one ``foxglove.FrameTransform``
        each, stamped ``time_ns``."""
        stamp = _stamp(time_ns)
        out = [_transform(stamp, self.world_frame, self.root_link, np.zeros(3),
                          self.base_quaternion)]
        for j in self.joints:
            if j.kind not in MOVABLE:
                out.append(_transform(stamp, j.parent, j.child, j.xyz, j.quaternion))
        return out

    def joint_transforms(self, q: np.ndarray, time_ns: list[int]) -> list[list[dict[str, Any]]]:
        """Per row of ``q`` (ticks x joints, joint order), the movable joints' transforms.

        A non-finite angle gives no transform for that joint (Foxglove keeps the last pose).
        Plain float arithmetic: the writer and the live view ask for a few rows at a time,
        for which numpy's per-call overhead would cost more than the arithmetic.
        """
        out: list[list[dict[str, Any]]] = []
        joints = self._chain()
        for angles, t_ns in zip(np.asarray(q, dtype=float).tolist(), time_ns, strict=True):
            stamp = _stamp(t_ns)
            row = []
            for (parent, child, prismatic, (x, y, z), (ox, oy, oz, ow), (ux, uy, uz), (wx, wy, wz)
                 ), a in zip(joints, angles, strict=True):
                if not math.isfinite(a):
                    continue
                if prismatic:
                    translation = {"x": x + a * wx, "y": y + a * wy, "z": z + a * wz}
                    rotation = {"x": ox, "y": oy, "z": oz, "w": ow}
                else:
                    sn, c = math.sin(0.5 * a), math.cos(0.5 * a)
                    bx, by, bz = ux * sn, uy * sn, uz * sn
                    translation = {"x": x, "y": y, "z": z}
                    rotation = {  # origin quaternion times the rotation about the axis
                        "x": ow * bx + ox * c + oy * bz - oz * by,
                        "y": ow * by - ox * bz + oy * c + oz * bx,
                        "z": ow * bz + ox * by - oy * bx + oz * c,
                        "w": ow * c - ox * bx - oy * by - oz * bz,
                    }
                row.append({"timestamp": stamp, "parent_frame_id": parent,
                            "child_frame_id": child, "translation": translation,
                            "rotation": rotation})
            out.append(row)
        return out

    def _chain(self) -> list[tuple]:
        """The movable joints as plain floats: links, kind, origin, axis, axis in the parent."""
        cached = self.__dict__.get("_chain_cache")
        if cached is None:
            cached = [
                (j.parent, j.child, j.kind == "prismatic", tuple(j.xyz.tolist()),
                 tuple(j.quaternion.tolist()), tuple(j.axis.tolist()),
                 tuple(rotate(j.quaternion, j.axis).tolist()))
                for j in self.movable
            ]
            self.__dict__["_chain_cache"] = cached
        return cached


def _stamp(time_ns: int) -> dict[str, int]:
    sec, nsec = divmod(int(time_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _transform(stamp: dict[str, int], parent: str, child: str, xyz: np.ndarray,
               quaternion: np.ndarray) -> dict[str, Any]:
    x, y, z = (float(v) for v in xyz)
    qx, qy, qz, qw = (float(v) for v in quaternion)
    return {
        "timestamp": stamp, "parent_frame_id": parent, "child_frame_id": child,
        "translation": {"x": x, "y": y, "z": z},
        "rotation": {"x": qx, "y": qy, "z": qz, "w": qw},
    }


# -- loading ------------------------------------------------------------------------------------


def _joint(element: ET.Element) -> UrdfJoint:
    name = element.get("name", "")
    parent, child = element.find("parent"), element.find("child")
    if parent is None or child is None:
        raise RobotModelError(f"joint {name!r} has no parent or child link")
    origin = element.find("origin")
    xyz = _floats(origin.get("xyz") if origin is not None else None, (0.0, 0.0, 0.0))
    rpy = _floats(origin.get("rpy") if origin is not None else None, (0.0, 0.0, 0.0))
    axis_element = element.find("axis")
    axis = _floats(axis_element.get("xyz") if axis_element is not None else None, (1.0, 0.0, 0.0))
    norm = float(np.linalg.norm(axis))
    return UrdfJoint(
        name=name,
        kind=element.get("type", "fixed"),
        parent=parent.get("link", ""),
        child=child.get("link", ""),
        xyz=xyz,
        quaternion=rpy_quaternion((rpy[0], rpy[1], rpy[2])),
        axis=axis / norm if norm > 0 else axis,
    )


def kinematic_tree(root: ET.Element) -> tuple[str, list[UrdfJoint]]:
    """The root link and every joint, depth first from the root, children in file order
    (PyBullet's joint order)."""
    joints = [_joint(e) for e in root.findall("joint")]
    links = [e.get("name", "") for e in root.findall("link")]
    children = {j.child for j in joints}
    roots = [name for name in links if name not in children]
    if len(roots) != 1:
        raise RobotModelError(f"expected one root link, found {len(roots)}: {roots}")
    by_parent: dict[str, list[UrdfJoint]] = {}
    for j in joints:
        by_parent.setdefault(j.parent, []).append(j)
    ordered: list[UrdfJoint] = []
    seen: set[str] = set()

    def visit(link: str) -> None:
        if link in seen:
            raise RobotModelError(f"link {link!r} is reached twice: the joints form a loop")
        seen.add(link)
        for j in by_parent.get(link, []):
            ordered.append(j)
            visit(j.child)

    visit(roots[0])
    return roots[0], ordered


def _mesh_candidates(filename: str, urdf_dir: Path) -> list[Path]:
    name = filename
    for prefix in ("package://", "model://", "file://"):
        if name.startswith(prefix):
            name = name[len(prefix):]
            break
    path = Path(name)
    if path.is_absolute():
        return [path]
    candidates = [urdf_dir / path]
    parts = path.parts
    # package://<package>/<rest>: the package folder may be the URDF's folder or one above it.
    if len(parts) > 1:
        candidates.append(urdf_dir / Path(*parts[1:]))
    for parent in urdf_dir.parents:
        candidates.append(parent / path)
    try:
        import pybullet_data  # type: ignore[import-untyped]

        candidates.append(Path(pybullet_data.getDataPath()) / path)
    except ImportError:  # pragma: no cover - pybullet_data comes with pybullet
        pass
    return candidates


def data_url(path: Path) -> str | None:
    """``path``'s bytes as a base64 ``data:`` URL with its mesh media type, or None if the
    extension is not a mesh format Foxglove reads."""
    media_type = MESH_MEDIA_TYPES.get(path.suffix.lower())
    if media_type is None:
        return None
    return f"data:{media_type};base64,{base64.b64encode(path.read_bytes()).decode('ascii')}"


def _embed_meshes(root: ET.Element, urdf_dir: Path) -> tuple[int, list[str]]:
    embedded, missing = 0, []
    for link in root.findall("link"):
        if link.findall("visual"):
            for collision in link.findall("collision"):
                link.remove(collision)
        for mesh in link.iter("mesh"):
            filename = mesh.get("filename", "")
            if filename.startswith("data:"):
                continue
            found = next((p for p in _mesh_candidates(filename, urdf_dir) if p.is_file()), None)
            url = data_url(found) if found is not None else None
            if url is None:
                missing.append(filename)
                continue
            mesh.set("filename", url)
            embedded += 1
    return embedded, missing


def load_robot(
    urdf: Path, joints: int | Sequence[str], plane: str, locked: dict[str, float] | None = None
) -> RobotModel:
    """The display model of ``urdf`` for an arm of ``joints`` joints in ``plane``.

    ``joints`` is the arm's joint names (``arm.joints``) or their number. When every name is a
    movable joint of the URDF, those are the arm's, and the URDF's other movable joints (locked
    ones, ``arm.locked``: a gripper's fingers) are drawn as fixed, at the position ``locked``
    gives them (rad or m; zero for one it does not name), where the plant holds them.

    Raises ``RobotModelError`` for an unreadable URDF or one whose movable joints are not
    ``joints`` many.
    """
    key = joints if isinstance(joints, int) else tuple(joints)
    held = tuple(sorted((locked or {}).items()))
    return _load_robot_cached(Path(urdf).resolve(), key, plane, _mtime(urdf), held)


def _held_at(joint: UrdfJoint, position: float) -> UrdfJoint:
    """``joint`` made fixed at ``position``: its origin moved along, or turned about, its axis."""
    if joint.kind == "prismatic":
        return replace(joint, kind="fixed",
                       xyz=joint.xyz + position * rotate(joint.quaternion, joint.axis))
    sn, c = math.sin(0.5 * position), math.cos(0.5 * position)
    bx, by, bz = (float(v) * sn for v in joint.axis)
    ox, oy, oz, ow = (float(v) for v in joint.quaternion)
    turned = np.array([  # origin quaternion times the rotation about the axis
        ow * bx + ox * c + oy * bz - oz * by,
        ow * by - ox * bz + oy * c + oz * bx,
        ow * bz + ox * by - oy * bx + oz * c,
        ow * c - ox * bx - oy * by - oz * bz,
    ])
    return replace(joint, kind="fixed", quaternion=turned)


def _mtime(path: Path) -> float:
    try:
        return Path(path).stat().st_mtime
    except OSError as exc:
        raise RobotModelError(f"{path}: cannot read ({exc.strerror})") from exc


@lru_cache(maxsize=4)
def _load_robot_cached(
    urdf: Path, joints: int | tuple[str, ...], plane: str, mtime: float,
    held: tuple[tuple[str, float], ...] = (),
) -> RobotModel:
    try:
        text = urdf.read_bytes()
        root = ET.fromstring(text)
    except (OSError, ET.ParseError) as exc:
        raise RobotModelError(f"{urdf}: not a readable URDF ({exc})") from exc
    root_link, tree = kinematic_tree(root)
    movable = [j for j in tree if j.kind in MOVABLE]
    names = {j.name: j for j in movable}
    if not isinstance(joints, int) and all(name in names for name in joints):
        arm, at = set(joints), dict(held)
        tree = [j if j.kind not in MOVABLE or j.name in arm else _held_at(j, at.get(j.name, 0.0))
                for j in tree]
        by_name = {j.name: j for j in tree}
        movable = [by_name[name] for name in joints]
    count = joints if isinstance(joints, int) else len(joints)
    if len(movable) != count:
        raise RobotModelError(
            f"{urdf.name} has {len(movable)} movable joints, the arm has {count}")
    embedded, missing = _embed_meshes(root, urdf.parent)
    world = WORLD_FRAME
    if world in {j.child for j in tree} | {root_link}:
        world = "malc_world"
    return RobotModel(
        source=urdf,
        name=root.get("name", urdf.stem),
        root_link=root_link,
        joints=tree,
        movable=movable,
        base_quaternion=np.array(_base_orientation(plane)),
        display_urdf=ET.tostring(root, encoding="unicode"),
        sha256=hashlib.sha256(text).hexdigest(),
        world_frame=world,
        missing_meshes=missing,
        embedded_meshes=embedded,
    )


def _base_orientation(plane: str) -> tuple[float, float, float, float]:
    """The sim driver's base orientation for ``plane`` (vertical: base +y up)."""
    if plane == "vertical":
        return tuple(rpy_quaternion((math.pi / 2, 0.0, 0.0)).tolist())
    return (0.0, 0.0, 0.0, 1.0)


def arm_urdf(config: RunConfig) -> Path:
    """The URDF of the arm ``config`` describes: ``driver.sim.urdf`` (packaged by default)."""
    from drivers.sim.config import SimConfig
    from drivers.urdf.files import UrdfError, resolve_urdf_path

    name = config.driver.table_settings("sim", SimConfig).urdf
    try:
        return resolve_urdf_path(name, "driver.sim.urdf")  # packaged, pybullet_data/..., a path
    except UrdfError:
        return Path(name).expanduser()  # the reader says it cannot read it


def robot_for(config: RunConfig) -> RobotModel:
    """The display model of the arm ``config`` describes (``RobotModelError`` if it cannot)."""
    return load_robot(arm_urdf(config), config.arm.joints, config.arm.plane,
                      dict(config.arm.locked))
