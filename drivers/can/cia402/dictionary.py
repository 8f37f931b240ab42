"""A drive's EDS or DCF, read by canopen's parser: what malc needs of it, its units, its PDOs.

``describe_drive`` checks one drive's file before anything is sent (``malc check`` runs it):
the objects cyclic synchronous torque needs are there, the ones malc maps into PDOs may be
mapped, the PDO communication and mapping objects can be written, the drive supports CST (its
0x6502), and it works out the units: the file's values (a DCF's ``ParameterValue``, else an
EDS's ``DefaultValue``) where the config gives none. Each problem is a one-line
``ConfigError`` naming the key, the node and the object.
"""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.can.cia402.objects import (
    CST_SUPPORTED,
    DEVICE_PROFILE_402,
    DEVICE_TYPE,
    FEED_CONSTANT,
    GEAR_RATIO,
    MAX_TORQUE,
    MODES_OF_OPERATION,
    OPTIONAL,
    POSITION_ENCODER_RESOLUTION,
    POSITION_FACTOR,
    PRODUCER_HEARTBEAT,
    RATED_TORQUE,
    RPDO1,
    RPDO_COMM,
    RPDO_MAP,
    SUPPORTED_DRIVE_MODES,
    TPDO1,
    TPDO2,
    TPDO_COMM,
    TPDO_MAP,
    TWO_PI,
    VELOCITY_ENCODER_RESOLUTION,
    Mapped,
    object_name,
)
from drivers.errors import ConfigError

if TYPE_CHECKING:
    from drivers.can.cia402.config import Cia402Config

EDS_NAME = "generic-cst.eds"
TABLE = "driver.cia402_can"


def packaged_eds() -> str:
    """The path of the packaged generic CST drive's EDS (the emulated drive's)."""
    return str(resources.files("drivers.can.cia402") / EDS_NAME)


def load_dictionary(path: str, node_id: int, where: str) -> Any:
    """canopen's object dictionary of an EDS or DCF for ``node_id`` (``$NODEID`` resolved);
    a missing or unreadable file is a ``ConfigError`` at ``where``."""
    import canopen

    if not Path(path).is_file():
        raise ConfigError(f"{where}: {path}: no such file")
    try:
        return canopen.import_od(path, node_id)
    except Exception as exc:  # noqa: BLE001 - canopen's parser raises what configparser does
        raise ConfigError(f"{where}: {path}: canopen cannot read it ({exc})") from None


@dataclass(frozen=True)
class DriveUnits:
    """A drive's units, at its shaft (the mapping's motor side): counts per revolution of
    0x6064 and per revolution per second of 0x606C, and torques in N m."""

    position_per_rev: float
    velocity_per_rev_s: float
    rated_torque: float
    max_torque: float

    @property
    def rad_per_count(self) -> float:
        return TWO_PI / self.position_per_rev

    @property
    def rad_s_per_count(self) -> float:
        return TWO_PI / self.velocity_per_rev_s

    @property
    def max_permille(self) -> int:
        """The target torque's bound, per mille of the rated torque (0x6071's units)."""
        return min(32767, int(self.max_torque / self.rated_torque * 1000.0))


@dataclass(frozen=True)
class DriveFile:
    """One drive as its file describes it, checked for what malc does with it."""

    node_id: int
    path: str
    od: Any  # canopen.ObjectDictionary
    units: DriveUnits
    rpdo: tuple[Mapped, ...]
    tpdos: tuple[tuple[Mapped, ...], ...]
    vendor_id: int
    product_code: int
    max_torque_writable: bool
    cycle_period: bool  # has a writable 0x1006

    def has(self, index: int, subindex: int = 0) -> bool:
        return file_variable(self.od, index, subindex) is not None

    def frame_bytes(self) -> list[int]:
        """The bytes of each frame one tick carries for this drive: its RPDO and TPDOs."""
        return [sum(m.bits for m in pdo) // 8 for pdo in (self.rpdo, *self.tpdos)]


def file_variable(od: Any, index: int, subindex: int = 0) -> Any:
    """canopen's variable ``index:subindex`` of ``od`` as the file defines it, or None."""
    if index not in od:
        return None
    obj = od[index]
    subindices = getattr(obj, "subindices", None)
    if subindices is None:  # a plain variable
        return obj if subindex == 0 else None
    return subindices.get(subindex)


def file_value(od: Any, index: int, subindex: int = 0) -> Any:
    """What the file sets ``index:subindex`` to: a DCF's ParameterValue, else the EDS's
    DefaultValue; None when it gives neither or has no such object."""
    var = file_variable(od, index, subindex)
    if var is None:
        return None
    return var.value if var.value is not None else var.default


def describe_drive(
    path: str,
    node_id: int,
    where: str,
    *,
    position_resolution: float = 0.0,
    velocity_resolution: float = 0.0,
    rated_torque: float = 0.0,
    max_torque: float = 0.0,
    heartbeat: bool = True,
) -> DriveFile:
    """Check ``path`` (the EDS or DCF of node ``node_id``, the config's key ``where``) for
    what the ``cia402-can`` driver does with it, and work out its units (module docstring);
    a given unit (> 0) takes precedence over the file's."""
    od = load_dictionary(path, node_id, where)
    label = f"{where}: node {node_id}'s {Path(path).name}"

    def need(index: int, subindex: int = 0, *, why: str) -> Any:
        var = file_variable(od, index, subindex)
        if var is None:
            raise ConfigError(f"{label} has no {object_name(index, subindex)}, which {why}")
        return var

    device_type = file_value(od, DEVICE_TYPE)
    if isinstance(device_type, int) and device_type and device_type & 0xFFFF != DEVICE_PROFILE_402:
        raise ConfigError(
            f"{label}: {object_name(DEVICE_TYPE)} is 0x{device_type:08X}, not a CiA 402 drive "
            f"(profile 0x{DEVICE_PROFILE_402:04X} in its low 16 bits)"
        )
    modes = file_value(od, SUPPORTED_DRIVE_MODES)
    if isinstance(modes, int) and not modes & CST_SUPPORTED:
        raise ConfigError(
            f"{label}: {object_name(SUPPORTED_DRIVE_MODES)} is 0x{modes:08X}: no cyclic "
            "synchronous torque (bit 9), which the cia402-can driver drives"
        )
    mode = need(MODES_OF_OPERATION, why="selects cyclic synchronous torque (mode 10)")
    if "w" not in mode.access_type:
        raise ConfigError(f"{label}: {object_name(MODES_OF_OPERATION)} is not writable")
    if heartbeat:
        hb = need(PRODUCER_HEARTBEAT, why="makes the drive send its heartbeat (or set "
                  "heartbeat_ms = 0)")
        if "w" not in hb.access_type:
            raise ConfigError(f"{label}: {object_name(PRODUCER_HEARTBEAT)} is not writable")

    def layout(objects: tuple[Mapped, ...], direction: str) -> tuple[Mapped, ...]:
        kept = []
        for m in objects:
            var = file_variable(od, m.index, m.subindex)
            if m.index in OPTIONAL and (var is None or not var.pdo_mappable):
                continue
            var = need(m.index, m.subindex, why=f"the {direction} carries every tick")
            if not var.pdo_mappable:
                raise ConfigError(
                    f"{label}: {object_name(m.index, m.subindex)} cannot be mapped to a PDO "
                    "(PDOMapping=0), and the cycle needs it in one"
                )
            if len(var) != m.bits:
                raise ConfigError(
                    f"{label}: {object_name(m.index, m.subindex)} is {len(var)} bits, CiA 402 "
                    f"says {m.bits}"
                )
            if direction == "RPDO" and "w" not in var.access_type:
                raise ConfigError(f"{label}: {object_name(m.index)} is not writable")
            kept.append(m)
        return tuple(kept)

    rpdo = layout(RPDO1, "RPDO")
    tpdos = (layout(TPDO1, "TPDO"), layout(TPDO2, "TPDO"))
    for comm, mapping, pdo in ((RPDO_COMM, RPDO_MAP, rpdo), (TPDO_COMM, TPDO_MAP, tpdos[0]),
                               (TPDO_COMM + 1, TPDO_MAP + 1, tpdos[1])):
        for sub in (1, 2):
            var = need(comm, sub, why="malc configures to map its PDOs")
            if "w" not in var.access_type:
                raise ConfigError(f"{label}: {object_name(comm, sub)} is not writable: malc "
                                  "maps the PDOs itself")
        for sub in range(len(pdo) + 1):
            var = need(mapping, sub, why="holds the PDO's mapping")
            if "w" not in var.access_type:
                raise ConfigError(f"{label}: {object_name(mapping, sub)} is not writable: "
                                  "malc maps the PDOs itself")

    position = float(position_resolution)
    if position <= 0:
        increments = file_value(od, POSITION_ENCODER_RESOLUTION, 1)
        revolutions = file_value(od, POSITION_ENCODER_RESOLUTION, 2) or 1
        if not increments:
            raise ConfigError(
                f"{label} gives no {object_name(POSITION_ENCODER_RESOLUTION)}: set "
                f"position_resolution for it"
            )
        _check_factor_group(od, label)
        position = float(increments) / float(revolutions)
    velocity = float(velocity_resolution)
    if velocity <= 0:
        increments = file_value(od, VELOCITY_ENCODER_RESOLUTION, 1)
        revolutions = file_value(od, VELOCITY_ENCODER_RESOLUTION, 2) or 1
        velocity = float(increments) / float(revolutions) if increments else position
    rated = float(rated_torque)
    if rated <= 0:
        milli = file_value(od, RATED_TORQUE)
        if not milli:
            raise ConfigError(
                f"{label} gives no {object_name(RATED_TORQUE)}: set rated_torque for it"
            )
        rated = float(milli) / 1000.0
    top = float(max_torque)
    if top <= 0:
        permille = file_value(od, MAX_TORQUE)
        top = rated * (float(permille) if permille else 32767.0) / 1000.0
    max_var = file_variable(od, MAX_TORQUE)
    cycle = file_variable(od, 0x1006)
    return DriveFile(
        node_id=node_id,
        path=path,
        od=od,
        units=DriveUnits(position, velocity, rated, top),
        rpdo=rpdo,
        tpdos=tpdos,
        vendor_id=int(file_value(od, 0x1018, 1) or 0),
        product_code=int(file_value(od, 0x1018, 2) or 0),
        max_torque_writable=max_var is not None and "w" in max_var.access_type,
        cycle_period=cycle is not None and "w" in cycle.access_type,
    )


def _check_factor_group(od: Any, label: str) -> None:
    """Positions in encoder increments need a factor group of one (0x6091, 0x6092, 0x6093):
    another one changes the units 0x6064 reports, which malc does not work out."""
    for index in (GEAR_RATIO, FEED_CONSTANT, POSITION_FACTOR):
        a, b = file_value(od, index, 1), file_value(od, index, 2)
        if a is not None and b is not None and a != b:
            raise ConfigError(
                f"{label} sets {object_name(index)} to {a}/{b}: positions are then not in "
                "encoder increments; set position_resolution and velocity_resolution to the "
                "units 0x6064 and 0x606C report"
            )


def drive_files(settings: Cia402Config, joints: int) -> list[DriveFile]:
    """Each joint's drive file, checked (``describe_drive``), with the config's units."""
    ids = settings.all_node_ids()
    eds = list(settings.eds)
    if len(eds) != joints:
        raise ConfigError(f"{TABLE}.eds: needs one entry per joint ({joints}), got {len(eds)}")
    units = {key: settings.per_joint(key, joints, 0.0) for key in (
        "position_resolution", "velocity_resolution", "rated_torque", "max_torque")}
    return [
        describe_drive(
            path or packaged_eds(), ids[j], f"{TABLE}.eds[{j}]",
            heartbeat=settings.heartbeat_ms > 0, **{key: units[key][j] for key in units})
        for j, path in enumerate(eds)
    ]
