"""URDF files as a config names them, and what a config needs from them (no PyBullet here).

A config names a URDF by path (absolute, or relative to the config file's folder: the runtime
makes it absolute when it loads the file; a configuration made in code, relative to the working
folder), by
``pybullet_data/<path>`` for the robots that ship with PyBullet
(``pybullet_data/kuka_iiwa/model.urdf``, ``pybullet_data/franka_panda/panda.urdf``), or as
``""``/``"two_link"`` for the packaged two-link arm.
``read_urdf`` reads the joints (name, type, limits) and links of a file with the standard
library's XML parser, so a config can be validated and its defaults filled from the URDF without
starting a physics engine.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

PACKAGED_URDF_NAME = "two_link.urdf"
PYBULLET_DATA = "pybullet_data/"


class UrdfError(ValueError):
    """A URDF that cannot be found or read; the message is one line naming the file."""


def packaged_urdf() -> Path:
    """Path of the packaged two-link URDF (Table I's true values)."""
    return Path(str(resources.files("drivers.sim") / "urdf" / PACKAGED_URDF_NAME))


def is_packaged_urdf(name: str) -> bool:
    """True for "" and "two_link" (names of the packaged two-link URDF) and for its path."""
    if name in ("", "two_link"):
        return True
    try:
        return Path(name).expanduser().resolve() == packaged_urdf().resolve()
    except OSError:
        return False


def pybullet_data_path() -> Path | None:
    """The folder of the ``pybullet_data`` package (PyBullet's robots), or None."""
    try:
        import pybullet_data  # type: ignore[import-untyped]
    except ImportError:  # pragma: no cover - pybullet_data comes with pybullet
        return None
    return Path(pybullet_data.getDataPath())


def names_a_file(name: str) -> bool:
    """Whether a config's URDF name is a file path (not ``""``, ``two_link`` or
    ``pybullet_data/<path>``, which name files malc finds itself)."""
    return bool(name) and name != "two_link" and not name.startswith(PYBULLET_DATA)


def resolve_urdf_path(name: str, where: str) -> Path:
    """The file a config's URDF name means; ``UrdfError`` naming ``where`` if there is none
    (and, for a relative path, the folder it was taken relative to)."""
    if is_packaged_urdf(name):
        return packaged_urdf()
    if name.startswith(PYBULLET_DATA):
        root = pybullet_data_path()
        path = root / name.removeprefix(PYBULLET_DATA) if root is not None else Path(name)
        if not path.is_file():
            raise UrdfError(f"{where}: no such URDF file: {name} (in pybullet_data, {root})")
        return path
    path = Path(name).expanduser()
    if not path.is_file():
        relative = "" if path.is_absolute() else f" (relative to the working folder, {Path.cwd()})"
        raise UrdfError(f"{where}: no such URDF file: {name}{relative}")
    return path


@dataclass(frozen=True)
class UrdfJoint:
    """One joint of a URDF: its name, type and limits (rad or m, rad/s or m/s, N m or N)."""

    name: str
    type: str
    lower: float
    upper: float
    velocity: float
    effort: float
    child: str

    @property
    def movable(self) -> bool:
        """A joint PyBullet gives a degree of freedom (not ``fixed``)."""
        return self.type != "fixed"

    def clamp(self, x: float) -> float:
        """``x`` moved inside the joint's position limits."""
        return min(max(x, self.lower), self.upper)


@dataclass(frozen=True)
class UrdfInfo:
    """What a config needs from a URDF: its joints in file order and its link names."""

    path: Path
    joints: tuple[UrdfJoint, ...]
    links: tuple[str, ...]

    @property
    def movable(self) -> list[UrdfJoint]:
        return [j for j in self.joints if j.movable]

    def joint(self, name: str) -> UrdfJoint | None:
        return next((j for j in self.joints if j.name == name), None)


def read_urdf(path: Path) -> UrdfInfo:
    """Joints and links of the URDF at ``path``.

    A joint without a ``<limit>`` (a ``continuous`` joint) gets position limits of +-2 pi and no
    velocity or effort limit (0: the config then needs its own).
    """
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise UrdfError(f"{path}: cannot read the URDF ({exc})") from exc
    joints = []
    for element in root.findall("joint"):  # not the <joint> names inside <transmission>
        if element.get("name") is None:
            continue
        kind = element.get("type", "fixed")
        limit = element.find("limit")
        bounded = kind not in ("continuous", "fixed") and limit is not None

        def value(
            key: str, default: float, _limit: ET.Element | None = limit,
            _joint: str | None = element.get("name"),
        ) -> float:
            if _limit is None or _limit.get(key) is None:
                return default
            try:
                return float(_limit.get(key, default))
            except ValueError as exc:
                raise UrdfError(f"{path}: joint {_joint}: bad limit {key}") from exc

        child = element.find("child")
        joints.append(
            UrdfJoint(
                name=str(element.get("name")),
                type=kind,
                lower=value("lower", -2 * math.pi) if bounded else -2 * math.pi,
                upper=value("upper", 2 * math.pi) if bounded else 2 * math.pi,
                velocity=value("velocity", 0.0),
                effort=value("effort", 0.0),
                child=child.get("link", "") if child is not None else "",
            )
        )
    links = tuple(str(link.get("name")) for link in root.findall("link") if link.get("name"))
    return UrdfInfo(path=path, joints=tuple(joints), links=links)
