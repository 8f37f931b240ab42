"""The ``[driver.cia402_can]`` configuration section (no python-can or canopen import here).

::

    [driver.cia402_can]            bus, drives (node id, EDS/DCF), units, joint mapping, timing
    [[driver.cia402_can.buses]]    several buses: one table per bus (else the one-bus keys)
    [driver.cia402_can.faults]     fault injection by the emulated drives (tests, drills)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from drivers.errors import ConfigError
from drivers.settings import spec

if TYPE_CHECKING:
    from drivers.can.mapping import JointMapping

TABLE = "driver.cia402_can"


@dataclass(frozen=True)
class Cia402Bus:
    """One CAN bus of an arm whose drives sit on several (``[[driver.cia402_can.buses]]``).

    What ``interface``, ``channel`` and ``bitrate`` leave unset comes from python-can's own
    configuration, bus by bus; an emulated bus's channel defaults to ``malc<i>``.
    """

    interface: str = spec("", help="python-can interface; \"\": python-can's configuration")
    channel: str = spec("", help="python-can channel; \"\": python-can's, else malc<i> emulated")
    bitrate: int = spec(
        0, min=0, max=8_000_000, unit="bit/s", help="bus bit rate; 0: python-can's, else 1 Mbit/s"
    )
    node_ids: list[int] = spec([], min=1, max=127, help="CANopen node ids of this bus's drives")

    @property
    def name(self) -> str:
        """The bus as python-can names it, ``interface:channel`` (``socketcan:can1``)."""
        return f"{self.interface}:{self.channel}"


@dataclass(frozen=True)
class DriveFaults:
    """Faults the emulated drives inject, counted in SYNCs (plant periods) from the start.

    ``error_*``: the drive faults (FAULT REACTION ACTIVE, then FAULT) with ``error_code`` in
    0x603F, announced by an EMCY unless ``error_emcy = false`` (then only the statusword's fault
    bit and 0x603F in its TPDO say so). ``warning_*``: an EMCY while the drive keeps running.
    ``heartbeat_*``: the drive's heartbeat stops (its PDOs go on). ``silent_*``: the drive stops
    answering (no TPDO, no heartbeat). ``drop``: a share of TPDOs never sent (seeded).
    """

    error_node: int = spec(0, min=0, max=127, help="node id that faults, 0 = none")
    error_code: int = spec(0x2310, min=1, max=0xFFFF,
                           help="its error code 0x603F (0x2310 = continuous over-current)")
    error_after: int = spec(0, min=0, help="SYNCs before the fault")
    error_emcy: bool = spec(True, help="announce the fault with an EMCY (false: fault bit only)")
    warning_node: int = spec(0, min=0, max=127, help="node id that sends a warning EMCY, 0 = none")
    warning_code: int = spec(0x4210, min=1, max=0xFFFF,
                             help="the warning's error code (0x4210 = excess temperature)")
    warning_after: int = spec(0, min=0, help="SYNCs before the warning")
    heartbeat_node: int = spec(0, min=0, max=127, help="node id whose heartbeat stops, 0 = none")
    heartbeat_after: int = spec(0, min=0, help="SYNCs before the heartbeat stops")
    silent_node: int = spec(0, min=0, max=127, help="node id that stops answering, 0 = none")
    silent_after: int = spec(0, min=0, help="SYNCs before it stops answering")
    drop: float = spec(0.0, min=0.0, max=1.0, help="fraction of TPDOs never sent")
    seed: int = spec(0, min=0, help="seed of the drop draws")
    bus: int = spec(
        0, min=0, max=64,
        help="the bus (1, 2, ... in [[driver.cia402_can.buses]]) whose drives inject these "
             "faults; 0: every bus",
    )


@dataclass(frozen=True)
class Cia402Config:
    """CiA 402 servo drives over CANopen, cyclic synchronous torque (mode 10), on python-can.

    One drive per joint: its node id (``node_ids``, or ``buses`` with theirs) and its EDS or
    DCF file (``eds``; ``""``: the packaged generic drive's, drivers/can/cia402/generic-cst.eds).
    The units come from that file unless given here: ``position_resolution`` (0x6064 counts per
    revolution of the drive's shaft; the file's 0x608F), ``velocity_resolution`` (0x606C counts
    per revolution per second; the file's 0x6090, else the position's), ``rated_torque`` (N m,
    the unit of the per-mille target torque 0x6071; the file's 0x6076) and ``max_torque`` (N m,
    what the drive can give; the file's 0x6072 times the rated torque). The joint mapping
    (``direction``, ``zero_offset``, ``gear_ratio``) is mit-can's (drivers/can/mapping.py).

    CST carries a torque only: the impedance law runs in the driver, once per tick, on the state
    of the last SYNC (PROTOCOL.md: the control delay). ``emulator = true``: ``malc run``
    serves the buses with emulated drives (canopen's LocalNode) in front of the arm of
    ``[driver.sim]``. The bus follows python-can's conventions, as mit-can's does.
    """

    interface: str = spec(
        "", help="python-can interface (socketcan on Linux hardware); \"\": python-can's own "
                 "configuration (CAN_INTERFACE, ~/.canrc, can.ini)"
    )
    channel: str = spec(
        "", help="python-can channel (can0); \"\": python-can's configuration, else malc0 for "
                 "the emulator"
    )
    bitrate: int = spec(
        0, min=0, max=8_000_000, unit="bit/s",
        help="bus bit rate; 0: python-can's configuration, else 1000000",
    )
    node_ids: list[int] = spec(
        [1, 2], min=1, max=127, per_joint=True,
        help="CANopen node id of each joint's drive (one bus; several: "
             "[[driver.cia402_can.buses]])",
    )
    eds: list[str] = spec(
        ["", ""], per_joint=True, path=True,
        help="EDS or DCF file of each joint's drive (a path relative to this file); \"\": the "
             "packaged generic CST drive's",
    )
    position_resolution: list[float] = spec(
        [], min=0.0, exclusive_min=True, per_joint=True,
        help="0x6064 position counts per revolution of the drive's shaft; []: the file's 0x608F",
    )
    velocity_resolution: list[float] = spec(
        [], min=0.0, exclusive_min=True, per_joint=True,
        help="0x606C velocity counts per revolution per second; []: the file's 0x6090",
    )
    rated_torque: list[float] = spec(
        [], min=0.0, exclusive_min=True, unit="N m", per_joint=True,
        help="the drive's rated torque, the unit of the per-mille target torque; []: 0x6076",
    )
    max_torque: list[float] = spec(
        [], min=0.0, exclusive_min=True, unit="N m", per_joint=True,
        help="the most torque the drive gives; []: the file's 0x6072 times the rated torque",
    )
    direction: list[int] = spec(
        [], min=-1, max=1, per_joint=True,
        help="+1: joint and drive turn the same way, -1: opposite; []: +1 on every joint",
    )
    zero_offset: list[float] = spec(
        [], unit="rad", per_joint=True,
        help="joint angle at the drive's zero position; []: 0 on every joint",
    )
    gear_ratio: list[float] = spec(
        [], min=0.0, exclusive_min=True, per_joint=True,
        help="drive shaft turns per joint turn, a reduction after the drive; []: 1 (none)",
    )
    reply_timeout_us: int = spec(
        700, min=50, max=100_000, unit="us",
        help="TPDOs later than this after the SYNC are missed for the tick",
    )
    max_missed: int = spec(
        5, min=1, max=1000, help="consecutive ticks without a drive's TPDOs that abort"
    )
    max_late_fraction: float = spec(
        0.2, min=0.0, max=1.0,
        help="share of TPDOs that may miss their tick within late_window ticks (1 = never abort)",
    )
    late_window: int = spec(1000, min=10, max=10_000_000, help="ticks of max_late_fraction")
    heartbeat_ms: int = spec(
        20, min=0, max=65_535, unit="ms",
        help="producer heartbeat time written to each drive's 0x1017; 0: not used",
    )
    heartbeat_timeout_ms: int = spec(
        100, min=1, max=65_535, unit="ms",
        help="a drive whose heartbeat is older than this (in ticks and in time) is lost",
    )
    sdo_timeout_ms: int = spec(
        100, min=1, max=60_000, unit="ms", help="wait for each SDO answer when enabling",
    )
    enable_timeout_ms: int = spec(
        200, min=1, max=60_000, unit="ms",
        help="wait for each state of the CiA 402 walk when enabling",
    )
    disable_timeout_ms: int = spec(
        1500, min=1, max=60_000, unit="ms",
        help="wait for each drive's own stop (quick stop) and each state when disabling",
    )
    disable: Literal["quick-stop", "shutdown"] = spec(
        "quick-stop",
        help="after malc's brake: quick-stop (the drive's own stop, then SWITCH ON DISABLED) or "
             "shutdown (power off at once, READY TO SWITCH ON)",
    )
    max_bus_load: float = spec(
        1.0, min=0.0, exclusive_min=True, max=2.0,
        help="a bus's load at the loop rate, at worst-case bit stuffing, refused above this",
    )
    emulator: bool = spec(
        True, help="serve the buses with emulated drives in process (interface malc-emulator)"
    )
    emulator_mode: Literal["lockstep", "realtime"] = spec(
        "lockstep", help="lockstep: the plant steps at each SYNC; realtime: on its own clock"
    )
    emulator_hold_kp: list[float] = spec(
        [], min=0.0, unit="N m/rad", per_joint=True,
        help="emulated drives: stiffness of their own stop (quick stop, fault reaction); []: 0",
    )
    emulator_hold_kd: list[float] = spec(
        [], min=0.0, unit="N m s/rad", per_joint=True,
        help="emulated drives: damping of their own stop; []: the arm's safety.damping_kd",
    )
    buses: list[Cia402Bus] = spec(
        [], help="several buses, one [[driver.cia402_can.buses]] table each; []: the keys above"
    )
    faults: DriveFaults = field(default_factory=DriveFaults)

    def __post_init__(self) -> None:
        if self.buses:
            given = [key for key in ("interface", "channel", "bitrate") if getattr(self, key)]
            if self.node_ids != [1, 2]:
                given.append("node_ids")
            if given:
                raise ConfigError(
                    f"{TABLE}.{given[0]}: give the bus in [[driver.cia402_can.buses]] or at the "
                    "top of [driver.cia402_can], not both"
                )
        for j, d in enumerate(self.direction):
            if d not in (1, -1):
                raise ConfigError(f"{TABLE}.direction[{j}]: must be 1 or -1, got {d}")

    def bus_list(self) -> list[Cia402Bus]:
        """The buses, each with its drives: ``buses``, or the one bus of the top-level keys."""
        if self.buses:
            return list(self.buses)
        return [Cia402Bus(self.interface, self.channel, self.bitrate, list(self.node_ids))]

    def all_node_ids(self) -> list[int]:
        """Each joint's node id, over the buses in order (the joint order)."""
        return [m for bus in self.bus_list() for m in bus.node_ids]

    def per_joint(self, key: str, joints: int, default: float) -> list[float]:
        """A per-joint list of this section (``[]``: ``default`` on every joint); another
        length is a ``ConfigError`` naming the key."""
        values = list(getattr(self, key))
        if not values:
            return [default] * joints
        if len(values) != joints:
            raise ConfigError(
                f"{TABLE}.{key}: needs one entry per joint ({joints}), got {len(values)}"
            )
        return [float(x) for x in values]


def joint_mapping(settings: Cia402Config, joints: int) -> JointMapping:
    """The joint mapping of ``[driver.cia402_can]`` (mit-can's, drivers/can/mapping.py)."""
    from drivers.can.mapping import JointMapping

    return JointMapping(settings.per_joint("direction", joints, 1.0),
                        settings.per_joint("zero_offset", joints, 0.0),
                        settings.per_joint("gear_ratio", joints, 1.0))
