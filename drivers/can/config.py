"""The ``[driver.mit_can]`` configuration section (no python-can import here).

::

    [driver.mit_can]            bus, motors, joint mapping, reply handling, the emulator
    [[driver.mit_can.buses]]    several buses: one table per bus (else the one-bus keys)
    [driver.mit_can.ranges]     per-joint overrides of the motor model table (PROTOCOL.md)
    [driver.mit_can.faults]     fault injection by the emulator (tests, drills)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

from drivers.errors import ConfigError
from drivers.settings import spec

if TYPE_CHECKING:
    from drivers.can.mit import MotorRanges


DEFAULT_CHANNEL = "malc0"
"""The channel of the in-process emulator's bus when neither the config nor python-can names one."""
DEFAULT_BITRATE = 1_000_000
"""The bit rate when neither the config nor python-can names one: the MIT motors' 1 Mbit/s."""


@dataclass(frozen=True)
class MitCanRanges:
    """Overrides of the model table, per joint; an empty list keeps the table's values.

    Sources and firmware versions disagree and nothing on the bus reports the ranges, so driver
    and emulator read the same table and these overrides. Ranges are symmetric (``+-x``) for
    position, velocity and torque, and ``0..x`` for kp and kd.
    """

    position: list[float] = spec(
        [], min=0.0, exclusive_min=True, unit="rad",
        help="position range +-x; []: the motor model's",
    )
    velocity: list[float] = spec(
        [], min=0.0, exclusive_min=True, unit="rad/s",
        help="velocity range +-x; []: the motor model's",
    )
    torque: list[float] = spec(
        [], min=0.0, exclusive_min=True, unit="N m",
        help="torque range +-x; []: the motor model's",
    )
    kp: list[float] = spec(
        [], min=0.0, exclusive_min=True, unit="N m/rad",
        help="kp range 0..x; []: the motor model's",
    )
    kd: list[float] = spec(
        [], min=0.0, exclusive_min=True, unit="N m s/rad",
        help="kd range 0..x; []: the motor model's",
    )


@dataclass(frozen=True)
class CanBusConfig:
    """One CAN bus of an arm whose motors sit on several (``[[driver.mit_can.buses]]``).

    What ``interface``, ``channel`` and ``bitrate`` leave unset comes from python-can's own
    configuration, bus by bus, as for the one-bus form; an emulated bus's channel defaults to
    ``malc<i>`` (``malc0``, ``malc1``, ...: bus ``i`` from 0).
    """

    interface: str = spec("", help="python-can interface; \"\": python-can's configuration")
    channel: str = spec("", help="python-can channel; \"\": python-can's, else malc<i> emulated")
    bitrate: int = spec(
        0, min=0, max=8_000_000, unit="bit/s", help="bus bit rate; 0: python-can's, else 1 Mbit/s"
    )
    motor_ids: list[int] = spec([], min=1, max=0x7FF, help="CAN ids of this bus's motors")

    @property
    def name(self) -> str:
        """The bus as python-can names it, ``interface:channel`` (``socketcan:can1``)."""
        return f"{self.interface}:{self.channel}"


@dataclass(frozen=True)
class EmulatorFaults:
    """Faults the emulator injects. Fractions are per reply, drawn from a seeded RNG."""

    drop: float = spec(0.0, min=0.0, max=1.0, help="fraction of replies never sent")
    delay: float = spec(0.0, min=0.0, max=1.0, help="fraction of replies sent late")
    delay_us: int = spec(
        2000, min=0, max=1_000_000, unit="us",
        help="real time: lateness of a delayed reply (lockstep: one tick)",
    )
    corrupt: float = spec(0.0, min=0.0, max=1.0, help="fraction of replies sent malformed")
    silent: list[int] = spec([], min=1, max=0x7FF, help="motor ids that never answer")
    error_motor: int = spec(0, min=0, max=0x7FF, help="motor id that reports error_code, 0 = none")
    error_code: int = spec(2, min=1, max=255, help="AK error code (2 = over-current)")
    error_after: int = spec(0, min=0, help="plant ticks before the error appears")
    seed: int = spec(0, min=0, help="seed of the fault draws")
    bus: int = spec(
        0, min=0, max=64,
        help="the bus (1, 2, ... in [[driver.mit_can.buses]]) whose emulator injects these "
             "faults; 0: every bus",
    )


@dataclass(frozen=True)
class MitCanConfig:
    """Bus and motors, in python-can's usual terms (interface, channel, bitrate).

    ``emulator = true``: ``malc run`` (or whoever builds the driver through
    ``runtime.control.hardware``) starts the in-process motor emulator on ``channel``, with the arm
    of ``[driver.sim]`` behind it, and the driver opens it as python-can interface
    ``malc-emulator`` (``interface`` is then not used).

    The bus follows python-can's conventions: what ``interface``, ``channel`` and ``bitrate``
    leave unset (``""``, ``0``) comes from python-can's own configuration, as ``can.Bus()``
    would find it (``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE``, ``can.rc``,
    ``~/.canrc``, ``can.ini``), then from malc's defaults where one makes sense
    (``drivers.can.driver.resolve_bus``). ``emulator_mode``: ``lockstep`` (the
    plant advances one period when every motor has its command: deterministic) or ``realtime``
    (the emulator's own clock).

    Several buses: ``buses`` lists them (``[[driver.mit_can.buses]]``, each with its interface,
    channel, bit rate and motor ids), and the top-level ``interface``, ``channel``, ``bitrate``
    and ``motor_ids`` are then left out (giving both is an error). The joints map to the buses'
    motors in order: the first bus's motors are the first joints, the next bus's the next ones.
    The same motor id may be on two buses; within a bus ids (and their low bytes) are unique.

    The joint mapping (per joint; a scalar is every joint's): ``direction`` (+1 or -1),
    ``zero_offset`` (the joint angle at the motor's zero, rad) and ``gear_ratio`` (motor turns
    per joint turn, a reduction after the motor's own output). The driver converts both ways::

        q   = d q_m / g + o        q_m   = d g (q - o)          (d direction, g gear_ratio,
        qd  = d qd_m / g           qd_m  = d g qd                o zero_offset, _m: motor)
        tau = d g tau_m            tau_m = d tau / g
                                   kp_m  = kp / g^2, kd_m = kd / g^2

    so everything above the driver (gains, torques, limits, capabilities) is in joint terms.
    """

    interface: str = spec(
        "", help="python-can interface (socketcan on Linux hardware); \"\": python-can's own "
                 "configuration (CAN_INTERFACE, ~/.canrc, can.ini); --interface"
    )
    channel: str = spec(
        "", help="python-can channel (can0, vcan0); \"\": python-can's configuration, else "
                 f"{DEFAULT_CHANNEL} for the emulator; --channel"
    )
    bitrate: int = spec(
        0, min=0, max=8_000_000, unit="bit/s",
        help=f"bus bit rate; 0: python-can's configuration, else {DEFAULT_BITRATE}; --bitrate",
    )
    motor_ids: list[int] = spec(
        [1, 2], min=1, max=0x7FF, per_joint=True,
        help="CAN id of each joint's motor (one bus; several: [[driver.mit_can.buses]])",
    )
    models: list[str] = spec(
        ["AK10-9", "AK80-9"], per_joint=True,
        help="motor model of each joint: its ranges (drivers/can/PROTOCOL.md)",
    )
    direction: list[int] = spec(
        [], min=-1, max=1, per_joint=True,
        help="+1: joint and motor turn the same way, -1: opposite; []: +1 on every joint",
    )
    zero_offset: list[float] = spec(
        [], unit="rad", per_joint=True,
        help="joint angle at the motor's zero position; []: 0 on every joint",
    )
    gear_ratio: list[float] = spec(
        [], min=0.0, exclusive_min=True, per_joint=True,
        help="motor turns per joint turn, a reduction after the motor's output; []: 1 (none)",
    )
    host_id: int = spec(0, min=0, max=0x7FF, help="CAN id the motors reply on")
    reply_length: int = spec(
        8, min=6, max=8, unit="bytes", help="6: MIT firmware; 8: AK, with temperature and error"
    )
    reply_timeout_us: int = spec(
        600, min=50, max=100_000, unit="us", help="replies later than this in the tick are missed"
    )
    max_missed: int = spec(5, min=1, max=1000, help="consecutive missed replies that abort")
    max_late_fraction: float = spec(
        0.2, min=0.0, max=1.0,
        help="share of replies that may miss their tick's deadline (late or lost) within "
             "late_window ticks; above it the trial aborts (1 = never)",
    )
    late_window: int = spec(1000, min=10, max=10_000_000, help="ticks of max_late_fraction")
    emulator: bool = spec(
        True, help="answer with the in-process motor emulator (interface malc-emulator)"
    )
    emulator_mode: Literal["lockstep", "realtime"] = spec(
        "lockstep", help="lockstep: the plant steps when all commands are in; realtime: own clock"
    )
    enable_timeout_ms: int = spec(
        100, min=1, max=60_000, unit="ms",
        help="wait for the motors' answers when enabling and disabling",
    )
    command_timeout_ms: int = spec(
        100, min=0, max=60_000, unit="ms",
        help="emulated firmware: zero the command after this long without one; 0: never",
    )
    temperature_c: int = spec(
        30, min=0, max=255, unit="deg C", help="temperature the emulated motors report"
    )
    buses: list[CanBusConfig] = spec(
        [], help="several buses, one [[driver.mit_can.buses]] table each; []: the keys above"
    )
    ranges: MitCanRanges = field(default_factory=MitCanRanges)
    faults: EmulatorFaults = field(default_factory=EmulatorFaults)

    def __post_init__(self) -> None:
        if self.buses:
            given = [key for key in ("interface", "channel", "bitrate") if getattr(self, key)]
            if self.motor_ids != [1, 2]:
                given.append("motor_ids")
            if given:
                raise ConfigError(
                    f"driver.mit_can.{given[0]}: give the bus in [[driver.mit_can.buses]] or "
                    "at the top of [driver.mit_can], not both"
                )
        for j, d in enumerate(self.direction):
            if d not in (1, -1):
                raise ConfigError(f"driver.mit_can.direction[{j}]: must be 1 or -1, got {d}")

    def bus_list(self) -> list[CanBusConfig]:
        """The buses, each with its motors: ``buses``, or the one bus of the top-level keys."""
        if self.buses:
            return list(self.buses)
        return [CanBusConfig(self.interface, self.channel, self.bitrate, list(self.motor_ids))]

    def all_motor_ids(self) -> list[int]:
        """Each joint's motor id, over the buses in order (the joint order)."""
        return [m for bus in self.bus_list() for m in bus.motor_ids]

    def motor_ranges(self) -> list[MotorRanges]:
        """Each joint's ranges: its model's, with this section's overrides applied.

        An unknown model, an override list of the wrong length or a reply length other than
        6 or 8 is a ``ConfigError`` naming the key.
        """
        import dataclasses

        from drivers.can.mit import MOTOR_MODELS

        if self.reply_length not in (6, 8):
            raise ConfigError(
                f"driver.mit_can.reply_length: must be 6 or 8, got {self.reply_length}"
            )
        n = len(self.models)
        result = []
        for j, name in enumerate(self.models):
            if name not in MOTOR_MODELS:
                raise ConfigError(
                    f"driver.mit_can.models[{j}]: unknown motor model {name!r} "
                    f"(known: {', '.join(MOTOR_MODELS)})"
                )
            result.append(MOTOR_MODELS[name])
        overrides = {
            "position": ("p_min", "p_max"),
            "velocity": ("v_min", "v_max"),
            "torque": ("t_min", "t_max"),
            "kp": ("kp_min", "kp_max"),
            "kd": ("kd_min", "kd_max"),
        }
        for key, (lo_name, hi_name) in overrides.items():
            values = getattr(self.ranges, key)
            if not values:
                continue
            if len(values) != n:
                raise ConfigError(
                    f"driver.mit_can.ranges.{key}: needs one entry per joint ({n}), "
                    f"got {len(values)}"
                )
            for j, x in enumerate(values):
                lo = 0.0 if key in ("kp", "kd") else -float(x)
                result[j] = dataclasses.replace(result[j], **{lo_name: lo, hi_name: float(x)})
        return result
