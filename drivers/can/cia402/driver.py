"""The ``cia402-can`` driver: CiA 402 servo drives over CANopen, cyclic synchronous torque.

One drive per joint (``[driver.cia402_can]``: ``node_ids`` and ``eds``, or ``buses`` with their
node ids), on any python-can interface, the buses resolved as mit-can's are. Each drive's EDS or
DCF is read by canopen's parser and checked before anything is sent
(``drivers.can.cia402.dictionary``); the joint mapping is mit-can's (``drivers.can.mapping``):
the drives' units (0x6064 counts, 0x606C counts per second, per-mille torques of 0x6076) at
their shafts, geared to the joints.

CST carries a torque only, so the impedance law runs here, once per tick, on the latest
feedback: ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff`` in joint terms, clamped to the
torque limit, into per mille of the drive's rated torque within its max torque. The feedback is
what the TPDOs of the previous tick's SYNC carried, and the torque acts from this tick's SYNC
for one period: a control delay of one period, which ``capabilities()`` says
(``control_delay_periods``, ``law_at_drive = False``).

Per tick (``write``): frames already queued are taken first (late TPDOs update the state and do
not count for this tick; EMCYs and heartbeats are noted), each drive's RPDO1 (controlword
0x000F, target torque) goes out, then the SYNC on each bus (an RPDO received before a SYNC acts
at that SYNC), then the TPDOs are collected until every drive's have come or the deadline
``reply_timeout_us`` after the SYNC (and what is already queued then, as mit-can does).

Faults, each a ``DriverFault`` naming the node, its joint and the code (``motor_id`` is the node
id): an EMCY (its error code, the error register 0x1001), a statusword whose fault bit is set
(with 0x603F from the TPDO), a drive that left OPERATION ENABLED, a heartbeat older than
``heartbeat_timeout_ms`` (in ticks and in time), more than ``max_missed`` consecutive ticks
without a drive's TPDOs (watchdog), a share of late TPDOs above ``max_late_fraction``. As in
mit-can, the write that finds the fault raises it and later writes go on in a degraded mode: the
healthy drives get the law on the commands written (the sequencer's brake), the lost ones
(``lost_joints``) a quick stop (controlword 0x0002, the drive's own stop), and nothing raises
again but a bus that cannot send. A drive in FAULT still sends its TPDOs on every SYNC, so its
joint stays measured; only a drive whose TPDOs stopped is ``unmeasured_joints``.

Enable, per drive, every step with a timeout and a one-line error naming the node and the
object: NMT enter pre-operational; by SDO (canopen's client) device type 0x1000, identity
0x1018, the rated torque 0x6076 and the encoder resolution against the file, mode 10 into
0x6060, target torque 0 into 0x6071, the torque limit into 0x6072, the heartbeat time into
0x1017, the SYNC period into 0x1006, the PDO mapping (RPDO1, TPDO1, TPDO2 synchronous, every
other PDO disabled), read back and compared, 0x6061 read back; NMT start; the CiA 402 walk
(shutdown, switch on, enable operation: 0x0006, 0x0007, 0x000F; a fault reset 0x0080 first if
the drive is in FAULT), one SYNC per step, until each drive's statusword says OPERATION ENABLED.

Disable, after malc's brake and hold (the sequencer's, in torque): the 402 quick stop
(controlword 0x0002, the drive stops itself and goes to SWITCH ON DISABLED) or, with ``disable
= "shutdown"``, shutdown (0x0006, power off at once); then disable voltage (0x0000) and NMT enter
pre-operational. PROTOCOL.md lists every frame.
"""

from __future__ import annotations

import dataclasses
import math
import select
import struct
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from drivers.base import ArmDescription, Driver, DriverCapabilities
from drivers.can.cia402.config import TABLE, Cia402Bus, Cia402Config, joint_mapping
from drivers.can.cia402.dictionary import DriveFile, drive_files
from drivers.can.cia402.objects import (
    COMM_CYCLE_PERIOD,
    CONTROLWORD,
    CONTROLWORD_OF,
    CST,
    DEVICE_PROFILE_402,
    DEVICE_TYPE,
    DISABLE_VOLTAGE,
    EMCY_BASE,
    ENABLE_OPERATION,
    ERROR_CODE,
    FAULT,
    FAULT_REACTION_ACTIVE,
    FAULT_RESET,
    HEARTBEAT_BASE,
    HEARTBEAT_STATES,
    IDENTITY,
    MAX_TORQUE,
    MODES_DISPLAY,
    MODES_OF_OPERATION,
    NMT_ID,
    NMT_PRE_OPERATIONAL,
    NMT_START,
    OPERATION_ENABLED,
    POSITION_ACTUAL,
    POSITION_ENCODER_RESOLUTION,
    PRODUCER_HEARTBEAT,
    QUICK_STOP,
    QUICK_STOP_ACTIVE,
    RATED_TORQUE,
    READY_TO_SWITCH_ON,
    RPDO1_BASE,
    SHUTDOWN,
    STATUSWORD,
    SW_TARGET_REACHED,
    SWITCH_ON_DISABLED,
    SYNC_ID,
    SYNCHRONOUS,
    TARGET_TORQUE,
    TORQUE_ACTUAL,
    TPDO1_BASE,
    TPDO2_BASE,
    VELOCITY_ACTUAL,
    WALK,
    WALK_TARGET,
    PdoCodec,
    axes_that_fit,
    bus_load,
    error_reason,
    object_name,
    register_reason,
    state_of,
)
from drivers.can.driver import POLL_S, python_can_config
from drivers.can.framelog import FrameLog, RecordingBus
from drivers.errors import BadInput, ConfigError, DriverFault

if TYPE_CHECKING:
    from drivers.can.cia402.drive import DriveBus
    from drivers.can.emulator import Plant

DEFAULT_CHANNEL = "malc0"
DEFAULT_BITRATE = 1_000_000
WALL_FACTOR = 10
"""A wait of enable or disable counted in SYNC periods (the drives' time: the emulated arm's
in lockstep) ends after this many times as long by the host's clock, too."""
PDO_COB_BASES = {("rpdo", 1): RPDO1_BASE, ("tpdo", 1): TPDO1_BASE, ("tpdo", 2): TPDO2_BASE}


def resolve_buses(settings: Cia402Config) -> Cia402Config:
    """``settings`` with every bus named from python-can's configuration where the config
    leaves it unset (mit-can's rules: ``drivers.can.driver.resolve_bus``); an emulated bus's
    channel defaults to ``malc0`` (several: ``malc0``, ``malc1``, ...), the bit rate to 1 Mbit/s.
    Two buses on one channel are an error."""
    buses = settings.bus_list()
    resolved = []
    for i, bus in enumerate(buses):
        where = f"{TABLE}.buses[{i}]" if settings.buses else TABLE
        given = {key: value for key, value in (
            ("interface", bus.interface), ("channel", bus.channel), ("bitrate", bus.bitrate))
            if value}
        try:
            found = python_can_config(given)
        except can.CanInterfaceNotImplementedError as exc:
            raise BadInput(f"{where}.interface: cannot use {bus.interface!r}: {exc}") from exc
        except (ValueError, TypeError) as exc:
            raise BadInput(f"{where}: python-can's configuration: {exc}") from exc
        interface = str(found.get("interface") or "")
        channel = str(found.get("channel") or "")
        try:
            bitrate = int(found.get("bitrate") or DEFAULT_BITRATE)
        except (TypeError, ValueError) as exc:
            raise BadInput(f"{where}.bitrate: python-can's configuration says {exc}") from exc
        if not 10_000 <= bitrate <= 8_000_000:
            raise ConfigError(f"{where}.bitrate: {bitrate} bit/s is outside 10000..8000000")
        default_channel = f"{DEFAULT_CHANNEL[:-1]}{i}"
        if not settings.emulator:
            for key, value in (("interface", interface), ("channel", channel)):
                if not value:
                    raise BadInput(
                        f"{where}.{key}: not named for a real bus: set {where}.{key} or name "
                        f"it in python-can's configuration (CAN_{key.upper()}, ~/.canrc)")
        elif settings.buses and not bus.channel:
            channel = default_channel
        resolved.append(dataclasses.replace(
            bus, interface=interface, channel=channel or default_channel, bitrate=bitrate))
    names = [(b.interface, b.channel) for b in resolved]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise ConfigError(f"{TABLE}.buses[{i}].channel: {name[1]} is also bus "
                              f"{names.index(name)}'s; each bus needs its own channel")
    if not settings.buses:
        one = resolved[0]
        return dataclasses.replace(settings, interface=one.interface, channel=one.channel,
                                   bitrate=one.bitrate)
    return dataclasses.replace(settings, buses=resolved)


def check_settings(settings: Cia402Config, arm: ArmDescription) -> None:
    """What the bus cannot check: one drive per joint, node ids unique on each bus, every
    per-joint list one entry per joint."""
    joints = arm.joints
    ids = settings.all_node_ids()
    key = f"{TABLE}.buses[].node_ids" if settings.buses else f"{TABLE}.node_ids"
    if len(ids) != joints:
        raise ConfigError(f"{key}: needs one entry per joint ({joints}), got {len(ids)}")
    for i, bus in enumerate(settings.bus_list()):
        where = f"{TABLE}.buses[{i}].node_ids" if settings.buses else f"{TABLE}.node_ids"
        if not bus.node_ids:
            raise ConfigError(f"{where}: a bus needs at least one drive")
        if len(set(bus.node_ids)) != len(bus.node_ids):
            raise ConfigError(f"{where}: must be unique on a bus, got {list(bus.node_ids)}")
    for name in ("direction", "zero_offset", "gear_ratio", "emulator_hold_kp",
                 "emulator_hold_kd"):
        settings.per_joint(name, joints, 0.0)


def check_bus_load(settings: Cia402Config, files: list[DriveFile], arm: ArmDescription) -> None:
    """Each bus's load at the loop rate, worst-case bit stuffing, heartbeats included, at most
    ``max_bus_load`` (PROTOCOL.md, bus budget)."""
    rate = 1.0 / arm.period_s
    start = 0
    for i, bus in enumerate(settings.bus_list()):
        axes = files[start:start + len(bus.node_ids)]
        start += len(bus.node_ids)
        frames = [n for f in axes for n in f.frame_bytes()]
        bitrate = float(bus.bitrate or DEFAULT_BITRATE)
        loads = [bus_load(frames, rate, bitrate, heartbeats=len(axes),
                          heartbeat_ms=settings.heartbeat_ms, worst=worst)
                 for worst in (True, False)]
        if loads[0] > settings.max_bus_load:
            fit = axes_that_fit(axes[0].frame_bytes(), rate, bitrate,
                                heartbeat_ms=settings.heartbeat_ms, limit=settings.max_bus_load)
            where = f"{TABLE}.buses[{i}]" if settings.buses else TABLE
            raise ConfigError(
                f"{where}: {len(axes)} drives at {rate:g} Hz load a {bitrate:g} bit/s bus "
                f"{100 * loads[0]:.0f} % at worst-case bit stuffing ({100 * loads[1]:.0f} % "
                f"without), above max_bus_load = {settings.max_bus_load:g}; {fit} fit: put "
                "them on more buses or lower loop.rate_hz (drivers/can/cia402/PROTOCOL.md)"
            )


class _Axis:
    """One joint's drive: its node, its file, its PDOs' codecs and frames, its bus."""

    def __init__(self, j: int, file: DriveFile, bus: int, label: str) -> None:
        self.j = j
        self.node = file.node_id
        self.file = file
        self.bus = bus
        self.label = label
        self.rpdo = PdoCodec(file.rpdo)
        self.tpdos = [PdoCodec(layout) for layout in file.tpdos]
        self.tpdo_ids = [TPDO1_BASE + self.node, TPDO2_BASE + self.node][:len(self.tpdos)]
        self.rpdo_msg = can.Message(arbitration_id=RPDO1_BASE + self.node,
                                    data=bytearray(self.rpdo.size), is_extended_id=False)
        self.statusword_at = self.tpdos[0].position(STATUSWORD)
        self.position_at = self.tpdos[0].position(POSITION_ACTUAL)
        self.torque_at = self.tpdos[0].position(TORQUE_ACTUAL)
        self.velocity_at = self.tpdos[1].position(VELOCITY_ACTUAL)
        self.error_at = self.tpdos[1].position(ERROR_CODE)
        self.controlword_at = self.rpdo.position(CONTROLWORD)
        self.target_at = self.rpdo.position(TARGET_TORQUE)


class _Bus:
    """One bus of the driver: its drives (joints ``start`` to ``stop`` - 1) and frames."""

    def __init__(self, config: Cia402Bus, index: int, start: int) -> None:
        self.config = config
        self.index = index
        self.name = config.name
        self.start = start
        self.stop = start + len(config.node_ids)
        self.joints = slice(self.start, self.stop)
        self.bus: can.BusABC | None = None
        self.fd = -1
        self.sync = can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False)
        self.axes: list[_Axis] = []


class Cia402Driver(Driver):
    """CiA 402 drives in cyclic synchronous torque on CAN buses. See the module docstring."""

    name = "cia402-can"
    settings_type = Cia402Config
    records_frames = True
    starting_config = "cia402-emulated"
    emulated_arm = "sim"  # the emulated drives move the arm of [driver.sim]

    @classmethod
    def prepare(
        cls,
        settings: Cia402Config,
        arm: ArmDescription,
        *,
        lockstep: bool,
        make_plant: Callable[[list[float]], Plant] | None,
    ) -> Cia402Config:
        """The buses resolved (``resolve_buses``) and, with ``emulator = true``, served by
        emulated drives in front of ``make_plant``'s arm (``drive.serve_drives``)."""
        settings = resolve_buses(settings)
        if not settings.emulator:
            return settings
        if settings.emulator_mode == "realtime" and lockstep:
            raise ConfigError(
                "driver.cia402_can.emulator_mode: 'realtime' needs loop.clock = 'realtime'"
            )
        if make_plant is None:
            raise ConfigError("driver.cia402_can.emulator: no simulated arm to emulate drives of")
        from drivers.can.cia402.drive import serve_drives

        return serve_drives(settings, arm, make_plant)

    def __init__(self, arm: ArmDescription, settings: Cia402Config) -> None:
        super().__init__(arm.joint_names, arm.limits, arm.period_s)
        n = self.joints
        check_settings(settings, arm)
        self.settings = settings
        self.files = drive_files(settings, n)
        check_bus_load(settings, self.files, arm)
        self.mapping = joint_mapping(settings, n)
        self.node_ids = settings.all_node_ids()
        self._buses: list[_Bus] = []
        self._axes: list[_Axis] = []
        for b, config in enumerate(settings.bus_list()):
            bus = _Bus(config, b, self._buses[-1].stop if self._buses else 0)
            for k, node in enumerate(config.node_ids):
                j = bus.start + k
                label = f"node {node} (joint {arm.joint_names[j]}) on {config.name}"
                bus.axes.append(_Axis(j, self.files[j], b, label))
            self._buses.append(bus)
            self._axes.extend(bus.axes)
        self._where = ", ".join(b.name for b in self._buses)
        self._tpdo_of: dict[tuple[int, int], tuple[_Axis, int]] = {}
        self._node_of: dict[tuple[int, int], _Axis] = {}
        for axis in self._axes:
            self._node_of[(axis.bus, axis.node)] = axis
            for k, cob in enumerate(axis.tpdo_ids):
                self._tpdo_of[(axis.bus, cob)] = (axis, k)
        units = [f.units for f in self.files]
        gear = self.mapping.gear_ratio
        # The torque limit at each drive's shaft, in per mille of its rated torque: what the
        # drive is told (0x6072) and what the driver never exceeds.
        self._limit_permille = [
            min(u.max_permille, int(float(t) / float(g) / u.rated_torque * 1000.0))
            for u, t, g in zip(units, arm.limits.torque, gear, strict=True)
        ]
        self._permille_per_nm = np.array(
            [1000.0 / (u.rated_torque * float(g)) for u, g in zip(units, gear, strict=True)])
        self._direction = self.mapping.direction.copy()
        # Per-frame conversions on floats (cheaper than numpy scalars).
        self._per_gear = self.mapping.per_gear.tolist()
        self._times_gear = self.mapping.times_gear.tolist()
        self._offset = self.mapping.zero_offset.tolist()
        self._limit_array = np.array(self._limit_permille, float)
        self._rad = [u.rad_per_count for u in units]
        self._rad_s = [u.rad_s_per_count for u in units]
        self._nm = [u.rated_torque / 1000.0 for u in units]
        self.frame_log: FrameLog | None = None

        # Measured state (joint terms) and what the drives last said.
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._tau = np.zeros(n)
        self._tau_cmd = np.zeros(n)  # the last torque commanded (joint terms), N m
        self._statusword = [0] * n
        self._error_code = [0] * n
        self._emcy: list[tuple[int, int] | None] = [None] * n
        self._heartbeat_state = [-1] * n
        self._heartbeat_tick = [0] * n
        self._heartbeat_time = [0.0] * n
        self._got = [0] * n
        self._expect = [len(a.tpdos) for a in self._axes]
        self._consecutive = [0] * n
        self._ticks = 0
        self._missed = 0
        self._late = 0
        self._malformed = 0
        self._foreign = 0
        self._fault: str | None = None
        self._lost = np.zeros(n, dtype=bool)
        self._window_ticks = 0
        self._window_missed = 0
        self._window_limit = settings.max_late_fraction * settings.late_window * n
        self._heartbeat_ticks = math.ceil(settings.heartbeat_timeout_ms / 1000.0 / arm.period_s)
        self._operational = False  # enabled: the cycle's checks apply
        self._cycling = False  # NMT started: SYNCs are answered, a disable is due
        # Per-tick buffers.
        self._work = np.zeros(n)
        self._work2 = np.zeros(n)

    @classmethod
    def from_settings(cls, settings: Any, arm: ArmDescription, *,
                      gui: bool = False) -> Cia402Driver:
        return cls(arm, settings)

    def capabilities(self) -> DriverCapabilities:
        """Torque: what each drive gives (its max torque) through its gear. Gains: the law is
        the driver's, so the bus bounds none; it runs once per period on the state of the last
        SYNC (one period of control delay), which is what bounds them: ``malc check``."""
        gear = self.mapping.gear_ratio
        inf = (math.inf,) * self.joints
        return DriverCapabilities(
            kp_max=inf,
            kd_max=inf,
            torque_max=tuple(float(f.units.max_torque * g)
                             for f, g in zip(self.files, gear, strict=True)),
            carrier=tuple(f"drive node {a.node} (CST)" for a in self._axes),
            reason="the drive cannot give it",
            control_delay_periods=1,
            law_at_drive=False,
            # Cyclic synchronous torque with kp = kd = 0 is the feedforward alone.
            hand_guiding=True,
            # 0x606C and 0x6064 at the joint: one count of each through the gear.
            velocity_resolution=tuple(float(abs(r * g)) for r, g in zip(
                self._rad_s, self._per_gear, strict=True)),
            position_resolution=tuple(float(abs(r * g)) for r, g in zip(
                self._rad, self._per_gear, strict=True)),
        )

    # -- what the driver counted --------------------------------------------------------------

    @property
    def missed_replies(self) -> int:
        """Ticks on which a drive's TPDOs did not all come by the deadline, summed over drives."""
        return self._missed

    @property
    def late_replies(self) -> int:
        return self._late

    @property
    def malformed_frames(self) -> int:
        return self._malformed

    @property
    def foreign_frames(self) -> int:
        return self._foreign

    @property
    def fault(self) -> str | None:
        return self._fault

    @property
    def lost_joints(self) -> tuple[int, ...]:
        return tuple(int(j) for j in np.flatnonzero(self._lost))

    @property
    def unmeasured_joints(self) -> tuple[int, ...]:
        """Lost drives whose TPDOs no longer come (more than ``max_missed`` SYNCs in a row); a
        drive in FAULT, or one whose heartbeat stopped, still sends its state on every SYNC."""
        limit = self.settings.max_missed
        return tuple(j for j in self.lost_joints if self._consecutive[j] > limit)

    @property
    def statuswords(self) -> tuple[int, ...]:
        """Each drive's last statusword 0x6041."""
        return tuple(self._statusword)

    @property
    def states(self) -> tuple[str, ...]:
        """Each drive's CiA 402 state, as its last statusword says."""
        return tuple(state_of(sw) for sw in self._statusword)

    @property
    def emulators(self) -> tuple[DriveBus | None, ...]:
        """Per bus, its emulated drives when the open bus is the in-process emulator's."""
        found = []
        for b in self._buses:
            bus = b.bus.bus if isinstance(b.bus, RecordingBus) else b.bus
            found.append(getattr(bus, "emulator", None))
        return tuple(found)

    @property
    def emulator(self) -> DriveBus | None:
        return self.emulators[0]

    @property
    def bus_name(self) -> str:
        return self._where

    @property
    def can_buses(self) -> tuple[can.BusABC | None, ...]:
        return tuple(b.bus for b in self._buses)

    # -- hooks ------------------------------------------------------------------------------

    def _open(self) -> None:
        try:
            for b in self._buses:
                config = b.config
                try:
                    b.bus = can.Bus(interface=config.interface, channel=config.channel,
                                    bitrate=config.bitrate)
                except can.CanInterfaceNotImplementedError as exc:
                    raise BadInput(f"{TABLE}.interface: cannot use {config.interface!r}: "
                                   f"{exc}") from exc
                except BadInput:
                    raise  # the emulated arm's settings (driver.sim), read as the bus opens
                except (can.CanError, OSError, ValueError) as exc:
                    raise DriverFault(f"cia402-can: cannot open CAN bus {b.name}: {exc}") from exc
                try:
                    b.fd = int(b.bus.fileno())
                except (NotImplementedError, AttributeError, OSError, ValueError):
                    b.fd = -1
                if self.frame_log is not None:
                    b.bus = RecordingBus(b.bus, self.frame_log, channel=config.channel)
        except BaseException:
            self._close()
            raise
        self._selectable = len(self._buses) > 1 and all(b.fd >= 0 for b in self._buses)

    def _close(self) -> None:
        problems = []
        for b in self._buses:
            bus, b.bus = b.bus, None
            b.fd = -1
            if bus is not None:
                try:
                    bus.shutdown()
                except (can.CanError, OSError) as exc:
                    problems.append(f"cia402-can: cannot close CAN bus {b.name}: {exc}")
        if problems:
            raise DriverFault(problems[0])

    def _enable(self) -> None:
        self._fault = None
        self._lost[:] = False
        self._operational = False
        n = self.joints
        self._consecutive = [0] * n
        self._emcy = [None] * n
        self._statusword = [0] * n
        self._error_code = [0] * n
        self._heartbeat_state = [-1] * n
        self._window_ticks = self._window_missed = 0
        for axis in self._axes:
            self._nmt(axis, NMT_PRE_OPERATIONAL)
        with self._sdo_session() as nodes:
            for axis in self._axes:
                self._configure(axis, nodes[axis.j])
        self._drain()
        for axis in self._axes:
            self._nmt(axis, NMT_START)
        self._cycling = True
        now, tick = time.monotonic(), self._ticks
        self._heartbeat_time = [now] * n
        self._heartbeat_tick = [tick] * n
        self._emcy = [None] * n
        self._cycle_until(lambda a: state_of(self._statusword[a.j]) != FAULT_REACTION_ACTIVE,
                          {}, "answer its first SYNC (and end its fault reaction)",
                          check_emcy=False)
        faulted = [a for a in self._axes if state_of(self._statusword[a.j]) == FAULT]
        if faulted:
            # A fault left from before: one reset (the rising edge of bit 7), then the walk.
            self._cycle_until(lambda a: state_of(self._statusword[a.j]) == SWITCH_ON_DISABLED,
                              {a.j: FAULT_RESET for a in faulted}, "reset its fault")
        self._emcy = [None] * n
        for command in WALK:
            target = WALK_TARGET[command]
            self._cycle_until(lambda a, t=target: state_of(self._statusword[a.j]) == t,
                              {a.j: command for a in self._axes}, f"reach {target}")
        self._operational = True
        self._raise_drive_fault()

    def _disable(self) -> None:
        if any(b.bus is None for b in self._buses) or not self._cycling:
            return  # never started, or already disabled: the drives are not in the cycle
        problems = []
        self._operational = False
        self._cycling = False
        stop = QUICK_STOP if self.settings.disable == "quick-stop" else SHUTDOWN
        # Waited for: the drives the driver still hears; a faulted one stays in FAULT.
        hearing = {a.j for a in self._axes if not self._lost[a.j] and self._statusword[a.j]
                   and state_of(self._statusword[a.j]) not in (FAULT, FAULT_REACTION_ACTIVE)}
        for command in (stop, DISABLE_VOLTAGE):
            try:
                self._cycle_until(
                    lambda a, c=command: self._stopped(a, c),
                    {a.j: command for a in self._axes}, f"end its {command}", need=hearing,
                    check_emcy=False, timeout_ms=self.settings.disable_timeout_ms)
            except DriverFault as exc:
                problems.append(str(exc))
        for axis in self._axes:
            try:
                self._nmt(axis, NMT_PRE_OPERATIONAL)
            except DriverFault as exc:
                problems.append(str(exc))
        if problems:
            raise DriverFault(problems[0])

    def _stopped(self, axis: _Axis, command: str) -> bool:
        """A drive is done with a disable step: SWITCH ON DISABLED or FAULT after any; READY TO
        SWITCH ON after a shutdown; holding after a quick stop (QUICK STOP ACTIVE with bit 10:
        quick stop option codes 5..8, which disable voltage then ends)."""
        statusword = self._statusword[axis.j]
        state = state_of(statusword)
        if state in (SWITCH_ON_DISABLED, FAULT):
            return True
        if command == SHUTDOWN:
            return state == READY_TO_SWITCH_ON
        if command == QUICK_STOP:
            return state == QUICK_STOP_ACTIVE and bool(statusword & SW_TARGET_REACHED)
        return False

    def _read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        q[:] = self._q
        qd[:] = self._qd
        tau[:] = self._tau

    def _write(self, q_ref: np.ndarray, qd_ref: np.ndarray, kp: np.ndarray, kd: np.ndarray,
               tau_ff: np.ndarray) -> None:
        if self._fault is not None:
            self._degraded_tick(q_ref, qd_ref, kp, kd, tau_ff)
            return
        try:
            self._tick(q_ref, qd_ref, kp, kd, tau_ff)
        except DriverFault as exc:
            self._fail(exc)

    # -- the law and the cycle --------------------------------------------------------------

    def _law(self, q_ref: np.ndarray, qd_ref: np.ndarray, kp: np.ndarray, kd: np.ndarray,
             tau_ff: np.ndarray) -> list[int]:
        """The impedance law on the latest feedback, into each drive's per-mille target
        torque (module docstring); ``ValueError`` if it is not finite."""
        tau, work = self._tau_cmd, self._work
        np.subtract(q_ref, self._q, out=tau)
        np.multiply(tau, kp, out=tau)
        np.subtract(qd_ref, self._qd, out=work)
        np.multiply(work, kd, out=work)
        np.add(tau, work, out=tau)
        np.add(tau, tau_ff, out=tau)
        np.clip(tau, self._tau_low, self._tau_high, out=tau)
        permille = self._work2
        np.multiply(tau, self._permille_per_nm, out=permille)
        np.multiply(permille, self._direction, out=permille)
        np.clip(permille, -self._limit_array, self._limit_array, out=permille)
        values = permille.tolist()
        for x in values:
            if x != x:
                raise ValueError("torque not finite")
        return [round(x) for x in values]

    def _pack(self, controlwords: list[int], torques: list[int]) -> None:
        for axis in self._axes:
            j = axis.j
            values = [0] * len(axis.rpdo.layout)
            values[axis.controlword_at] = controlwords[j]
            values[axis.target_at] = torques[j]
            axis.rpdo.struct.pack_into(axis.rpdo_msg.data, 0, *values)

    def _exchange(self) -> None:
        """Every bus's RPDOs, then every bus's SYNC, then the TPDOs until the deadline."""
        got = self._got
        for j in range(self.joints):
            got[j] = 0
        for b in self._buses:
            for axis in b.axes:
                self._send(b, axis.rpdo_msg)
        for b in self._buses:
            self._send(b, b.sync)
        self._collect(self.settings.reply_timeout_us * 1e-6)

    def _tick(self, q_ref: np.ndarray, qd_ref: np.ndarray, kp: np.ndarray, kd: np.ndarray,
              tau_ff: np.ndarray) -> None:
        self._drain()
        try:
            torques = self._law(q_ref, qd_ref, kp, kd, tau_ff)
        except ValueError:
            raise DriverFault("cia402-can: command not finite") from None
        self._pack(self._enable_words, torques)
        self._exchange()
        missed = self._count()
        self._raise_drive_fault()
        self._window_ticks += 1
        self._window_missed += missed
        if self._window_missed > self._window_limit:
            s = self.settings
            raise DriverFault(
                f"cia402-can: {self._window_missed} of {self._window_ticks * self.joints} "
                f"drives' TPDOs in {self._window_ticks} ticks missed their deadline (late or "
                f"lost; max_late_fraction = {s.max_late_fraction:g} of {s.late_window} ticks) "
                f"on {self._where}: the state is stale on too many ticks"
            )
        if self._window_ticks >= self.settings.late_window:
            self._window_ticks = self._window_missed = 0

    @property
    def _enable_words(self) -> list[int]:
        return [CONTROLWORD_OF[ENABLE_OPERATION]] * self.joints

    def _count(self) -> int:
        """This tick's drives whose TPDOs did not all come (and in a row, per drive)."""
        self._ticks += 1
        missed = 0
        for j, got in enumerate(self._got):
            if got >= self._expect[j]:
                self._consecutive[j] = 0
            else:
                missed += 1
                self._consecutive[j] += 1
        self._missed += missed
        return missed

    def _drive_problem(self, axis: _Axis) -> DriverFault | None:
        """What is wrong with one drive after a tick, as the fault to raise (or None)."""
        j = axis.j
        s = self.settings
        emcy = self._emcy[j]
        if emcy is not None:
            code, register = emcy
            return DriverFault(
                f"cia402-can: {axis.label}: EMCY {error_reason(code)}, error register "
                f"{register_reason(register)}", motor_id=axis.node, joint=j, code=code)
        if self._consecutive[j] > s.max_missed:
            return DriverFault(
                f"cia402-can: {axis.label}: {self._consecutive[j]} consecutive SYNCs without "
                f"its TPDOs (watchdog, max_missed = {s.max_missed})", motor_id=axis.node, joint=j)
        statusword = self._statusword[j]
        state = state_of(statusword)
        if state != OPERATION_ENABLED:
            code = self._error_code[j]
            if state in (FAULT, FAULT_REACTION_ACTIVE):
                why = f"{state} (statusword 0x{statusword:04X})" + (
                    f", error code {error_reason(code)} in {object_name(ERROR_CODE)}"
                    if code else "")
            else:
                why = f"left OPERATION ENABLED: {state} (statusword 0x{statusword:04X})"
            return DriverFault(f"cia402-can: {axis.label}: {why}", motor_id=axis.node, joint=j,
                               code=code or None)
        if s.heartbeat_ms:
            ticks = self._ticks - self._heartbeat_tick[j]
            age = time.monotonic() - self._heartbeat_time[j]
            if ticks > self._heartbeat_ticks and age > s.heartbeat_timeout_ms / 1000.0:
                return DriverFault(
                    f"cia402-can: {axis.label}: heartbeat lost: none for {ticks} ticks and "
                    f"{1000 * age:.0f} ms (heartbeat_timeout_ms = {s.heartbeat_timeout_ms})",
                    motor_id=axis.node, joint=j, code=0x8130)
            hb = self._heartbeat_state[j]
            if hb not in (-1, 0x05):
                return DriverFault(
                    f"cia402-can: {axis.label}: left NMT OPERATIONAL (its heartbeat says "
                    f"{HEARTBEAT_STATES.get(hb, f'0x{hb:02X}')})", motor_id=axis.node, joint=j)
        return None

    def _raise_drive_fault(self) -> None:
        for axis in self._axes:
            problem = self._drive_problem(axis)
            if problem is not None:
                raise problem

    def _fail(self, fault: DriverFault) -> None:
        """Remember the fault and the drives it took (degraded mode), and raise it."""
        self._fault = str(fault)
        for axis in self._axes:
            if self._drive_problem(axis) is not None:
                self._lost[axis.j] = True
        raise fault

    def _degraded_tick(self, q_ref: np.ndarray, qd_ref: np.ndarray, kp: np.ndarray,
                       kd: np.ndarray, tau_ff: np.ndarray) -> None:
        """After a fault: the law for the healthy drives, a quick stop for the lost ones; drives
        that go wrong from now on join the lost ones; nothing raises but a bus that cannot
        send."""
        self._drain()
        try:
            torques = self._law(q_ref, qd_ref, kp, kd, tau_ff)
        except ValueError:
            torques = [0] * self.joints
        words = self._enable_words
        for j in np.flatnonzero(self._lost).tolist():
            words[j] = CONTROLWORD_OF[QUICK_STOP]
            torques[j] = 0
        self._pack(words, torques)
        self._exchange()
        self._count()
        for axis in self._axes:
            if not self._lost[axis.j] and self._drive_problem(axis) is not None:
                self._lost[axis.j] = True

    def _cycle_until(self, done: Any, commands: dict[int, str], what: str, *,
                     need: set[int] | None = None, check_emcy: bool = True,
                     timeout_ms: int | None = None) -> None:
        """SYNC cycles, one per period, with each joint's controlword of ``commands`` (the
        others: disable voltage) and target torque 0 until every drive of ``need`` (default
        all) answered and ``done(axis)`` holds for each, or ``timeout_ms`` (default
        ``enable_timeout_ms``) of cycles, the drives' time (``WALL_FACTOR`` times that of the
        host's, at most): a
        ``DriverFault`` naming the first drive that did not get there (or sent an EMCY)."""
        words = [CONTROLWORD_OF[commands.get(j, DISABLE_VOLTAGE)] for j in range(self.joints)]
        self._pack(words, [0] * self.joints)
        needed = [a for a in self._axes if need is None or a.j in need]
        timeout = (timeout_ms or self.settings.enable_timeout_ms) / 1000.0
        start = time.monotonic()
        for cycle in range(max(3, int(timeout / self.period_s) + 1)):
            pause = start + cycle * self.period_s - time.monotonic()
            if pause > 0:
                time.sleep(pause)  # the SYNC period the drives were told (0x1006)
            self._drain()
            self._exchange()
            self._count()
            if check_emcy:
                for axis in self._axes:
                    if self._emcy[axis.j] is not None:
                        problem = self._drive_problem(axis)
                        assert problem is not None
                        raise problem
            if all(self._got[a.j] >= self._expect[a.j] and done(a) for a in needed):
                return
            if time.monotonic() - start > WALL_FACTOR * timeout:
                break  # a host far slower than the drives' clock: not worth waiting longer
        for axis in needed:
            if self._got[axis.j] < self._expect[axis.j]:
                raise DriverFault(
                    f"cia402-can: {axis.label}: no TPDO within {timeout * 1000:.0f} ms of its "
                    f"SYNCs (to {what}; {object_name(0x1A00)})", motor_id=axis.node,
                    joint=axis.j)
            if not done(axis):
                sw = self._statusword[axis.j]
                code = self._error_code[axis.j]
                raise DriverFault(
                    f"cia402-can: {axis.label}: did not {what} within {timeout * 1000:.0f} ms: "
                    f"{object_name(STATUSWORD)} is 0x{sw:04X}, {state_of(sw)}"
                    + (f", error code {error_reason(code)}" if code else ""),
                    motor_id=axis.node, joint=axis.j, code=code or None)

    # -- SDO and NMT at enable -----------------------------------------------------------------

    @contextmanager
    def _sdo_session(self) -> Iterator[dict[int, Any]]:
        """canopen's SDO clients on every bus (a ``Network`` and a python-can ``Notifier``
        each) for the enable's configuration; the per-tick path reads the buses itself after."""
        import canopen
        from canopen.network import MessageListener

        nodes: dict[int, Any] = {}
        notifiers = []
        try:
            for b in self._buses:
                assert b.bus is not None
                network = canopen.Network(b.bus)
                notifiers.append(can.Notifier(b.bus, [MessageListener(network)], timeout=0.005))
                for axis in b.axes:
                    node = canopen.RemoteNode(axis.node, axis.file.od)
                    node.sdo.RESPONSE_TIMEOUT = self.settings.sdo_timeout_ms / 1000.0
                    network.add_node(node)
                    nodes[axis.j] = node
            yield nodes
        finally:
            for notifier in notifiers:
                notifier.stop(timeout=1.0)

    def _sdo(self, axis: _Axis, action: str, index: int, subindex: int, call: Any) -> Any:
        """One SDO transfer, its failure a one-line fault naming the node and the object."""
        from canopen.sdo import SdoAbortedError, SdoCommunicationError

        try:
            return call()
        except SdoAbortedError as exc:
            raise DriverFault(f"cia402-can: {axis.label}: {action} {object_name(index, subindex)}"
                              f": the drive aborted ({exc})", motor_id=axis.node,
                              joint=axis.j) from None
        except (SdoCommunicationError, can.CanError, OSError) as exc:
            raise DriverFault(
                f"cia402-can: {axis.label}: {action} {object_name(index, subindex)}: no answer "
                f"within {self.settings.sdo_timeout_ms} ms ({exc})", motor_id=axis.node,
                joint=axis.j) from None

    def _upload(self, axis: _Axis, node: Any, index: int, subindex: int = 0) -> int:
        var = node.sdo[index][subindex] if subindex else node.sdo[index]
        return int(self._sdo(axis, "reading", index, subindex, lambda: var.raw))

    def _download(self, axis: _Axis, node: Any, index: int, subindex: int, value: int) -> None:
        var = node.sdo[index][subindex] if subindex else node.sdo[index]

        def write() -> None:
            var.raw = value
        self._sdo(axis, "writing", index, subindex, write)

    def _configure(self, axis: _Axis, node: Any) -> None:
        """The drive checked and configured by SDO (module docstring), in PRE-OPERATIONAL."""
        file = axis.file
        label = axis.label
        device = self._upload(axis, node, DEVICE_TYPE)
        if device & 0xFFFF != DEVICE_PROFILE_402:
            raise DriverFault(f"cia402-can: {label}: {object_name(DEVICE_TYPE)} is "
                              f"0x{device:08X}, not a CiA 402 drive", motor_id=axis.node,
                              joint=axis.j)
        for sub, expected, what in ((1, file.vendor_id, "vendor"),
                                    (2, file.product_code, "product")):
            if expected and file.has(IDENTITY, sub):
                found = self._upload(axis, node, IDENTITY, sub)
                if found != expected:
                    raise DriverFault(
                        f"cia402-can: {label}: {object_name(IDENTITY, sub)} is 0x{found:08X}, "
                        f"its file {file.path} is for {what} 0x{expected:08X}",
                        motor_id=axis.node, joint=axis.j)
        units = file.units
        if file.has(RATED_TORQUE):
            milli = self._upload(axis, node, RATED_TORQUE)
            if abs(milli - units.rated_torque * 1000.0) > 0.5:
                raise DriverFault(
                    f"cia402-can: {label}: {object_name(RATED_TORQUE)} reads {milli} mN m, the "
                    f"driver's torque unit is {units.rated_torque * 1000:g} mN m (rated_torque or "
                    f"the file): torques would be wrong", motor_id=axis.node, joint=axis.j)
        if not self.settings.position_resolution and file.has(POSITION_ENCODER_RESOLUTION, 1):
            increments = self._upload(axis, node, POSITION_ENCODER_RESOLUTION, 1)
            revolutions = self._upload(axis, node, POSITION_ENCODER_RESOLUTION, 2) or 1
            if abs(increments / revolutions - units.position_per_rev) > 1e-6:
                raise DriverFault(
                    f"cia402-can: {label}: {object_name(POSITION_ENCODER_RESOLUTION)} reads "
                    f"{increments}/{revolutions} counts per revolution, the file says "
                    f"{units.position_per_rev:g}", motor_id=axis.node, joint=axis.j)
        self._download(axis, node, TARGET_TORQUE, 0, 0)
        self._download(axis, node, CONTROLWORD, 0, CONTROLWORD_OF[DISABLE_VOLTAGE])
        self._download(axis, node, MODES_OF_OPERATION, 0, CST)
        if file.max_torque_writable:
            self._download(axis, node, MAX_TORQUE, 0, self._limit_permille[axis.j])
        if self.settings.heartbeat_ms:
            self._download(axis, node, PRODUCER_HEARTBEAT, 0, self.settings.heartbeat_ms)
        if file.cycle_period:
            self._download(axis, node, COMM_CYCLE_PERIOD, 0, round(self.period_s * 1e6))
        self._map_pdos(axis, node)
        mode = self._upload(axis, node, MODES_DISPLAY)
        if mode != CST:
            raise DriverFault(
                f"cia402-can: {label}: {object_name(MODES_DISPLAY)} is {mode} after writing "
                f"{CST} (cyclic synchronous torque) to {object_name(MODES_OF_OPERATION)}",
                motor_id=axis.node, joint=axis.j)

    def _map_pdos(self, axis: _Axis, node: Any) -> None:
        """RPDO1, TPDO1 and TPDO2 mapped and synchronous, every other PDO of the file disabled
        (canopen's ``save``), then read back from the drive and compared."""
        ours = {("rpdo", 1): axis.file.rpdo, ("tpdo", 1): axis.file.tpdos[0],
                ("tpdo", 2): axis.file.tpdos[1]}
        maps = [(kind, number, pdo, (0x1400 if kind == "rpdo" else 0x1800) + number - 1)
                for kind, pdos in (("rpdo", node.rpdo), ("tpdo", node.tpdo))
                for number, pdo in pdos.map.items()]
        for kind, number, pdo, comm in maps:
            layout = ours.get((kind, number))
            pdo.clear()
            pdo.trans_type = SYNCHRONOUS
            pdo.inhibit_time = pdo.event_timer = pdo.sync_start_value = None
            if layout is None:
                pdo.cob_id = pdo.predefined_cob_id or 0
                pdo.enabled = False
            else:
                pdo.cob_id = PDO_COB_BASES[(kind, number)] + axis.node
                for m in layout:
                    pdo.add_variable(m.index, m.subindex, m.bits)
                pdo.enabled = True
            self._sdo(axis, "mapping", comm, 1, pdo.save)
        for kind, number, pdo, comm in maps:
            layout = ours.get((kind, number))
            self._sdo(axis, "reading back", comm, 1, pdo.read)
            if layout is None:
                if pdo.enabled:
                    raise DriverFault(f"cia402-can: {axis.label}: {object_name(comm, 1)} is "
                                      "still enabled after disabling it", motor_id=axis.node,
                                      joint=axis.j)
                continue
            found = [(v.index, v.subindex, v.length) for v in pdo.map]
            wanted = [(m.index, m.subindex, m.bits) for m in layout]
            cob = PDO_COB_BASES[(kind, number)] + axis.node
            if found != wanted or not pdo.enabled or pdo.cob_id != cob or (
                    pdo.trans_type != SYNCHRONOUS):
                raise DriverFault(
                    f"cia402-can: {axis.label}: {object_name(comm + 0x200)} reads back "
                    f"{_describe(found)} on 0x{pdo.cob_id:03X}, type {pdo.trans_type} "
                    f"({'enabled' if pdo.enabled else 'disabled'}), written "
                    f"{_describe(wanted)} on 0x{cob:03X}, type {SYNCHRONOUS}",
                    motor_id=axis.node, joint=axis.j)

    def _nmt(self, axis: _Axis, command: int) -> None:
        b = self._buses[axis.bus]
        self._send(b, can.Message(arbitration_id=NMT_ID, data=bytes((command, axis.node)),
                                  is_extended_id=False))

    # -- bus work ---------------------------------------------------------------------------

    def _send(self, b: _Bus, msg: can.Message) -> None:
        assert b.bus is not None
        try:
            b.bus.send(msg, timeout=0.01)
        except (can.CanError, OSError, ValueError) as exc:
            raise DriverFault(
                f"cia402-can: cannot send 0x{msg.arbitration_id:03X} on {b.name}: {exc}"
            ) from exc

    def _recv(self, b: _Bus, timeout: float) -> can.Message | None:
        assert b.bus is not None
        try:
            return b.bus.recv(timeout=timeout)
        except (can.CanError, OSError, ValueError) as exc:
            raise DriverFault(f"cia402-can: cannot receive on {b.name}: {exc}") from exc

    def _drain(self) -> None:
        """What is queued from before this tick: late TPDOs (state, not counted), EMCYs,
        heartbeats."""
        for b in self._buses:
            while (msg := self._recv(b, 0.0)) is not None:
                if self._take(b, msg, counts=False) == 1:
                    self._late += 1

    def _complete(self, b: _Bus) -> bool:
        got, expect = self._got, self._expect
        return all(got[j] >= expect[j] for j in range(b.start, b.stop))

    def _collect(self, timeout: float) -> None:
        """TPDOs until every drive's have come or the deadline (mit-can's collection)."""
        buses = self._buses
        deadline = time.perf_counter() + timeout
        deadline_stamp = time.time() + timeout
        while True:
            pending = [b for b in buses if not self._complete(b)]
            if not pending:
                break
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            if len(pending) == 1:
                b = pending[0]
                msg = self._recv(b, remaining)
                if msg is None:
                    break
                self._take(b, msg)
                continue
            took = False
            for b in pending:
                while (msg := self._recv(b, 0.0)) is not None:
                    self._take(b, msg)
                    took = True
            if took:
                continue
            if self._selectable:
                try:
                    select.select([b.fd for b in pending], [], [], remaining)
                except (OSError, ValueError) as exc:
                    raise DriverFault(f"cia402-can: cannot wait on {self._where}: {exc}") from exc
            else:
                msg = self._recv(pending[0], min(remaining, POLL_S))
                if msg is not None:
                    self._take(pending[0], msg)
        for b in buses:
            while (msg := self._recv(b, 0.0)) is not None:
                in_time = not msg.timestamp or msg.timestamp <= deadline_stamp
                if self._take(b, msg, counts=in_time) == 1 and not in_time:
                    self._late += 1

    def _take(self, b: _Bus, msg: can.Message, *, counts: bool = True) -> int:
        """Use one frame of bus ``b``: 1 for a TPDO of one of its drives, 2 for an EMCY or
        heartbeat, 0 for anything else."""
        if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self._foreign += 1
            return 0
        cob = msg.arbitration_id
        found = self._tpdo_of.get((b.index, cob))
        if found is not None:
            axis, k = found
            codec = axis.tpdos[k]
            data = msg.data
            if len(data) < codec.size:
                self._malformed += 1
                return 0
            values = codec.struct.unpack_from(data)
            self._use_tpdo(axis, k, values)
            if counts:
                self._got[axis.j] += 1
            return 1
        base, node = cob & 0x780, cob & 0x7F
        axis_ = self._node_of.get((b.index, node))
        if axis_ is not None and base == EMCY_BASE and node:
            if len(msg.data) >= 3:
                code, register = struct.unpack_from("<HB", msg.data)
                if code & 0xFF00:  # 0x00xx: error reset or no error
                    if self._emcy[axis_.j] is None:
                        self._emcy[axis_.j] = (code, register)
            return 2
        if axis_ is not None and base == HEARTBEAT_BASE and len(msg.data) >= 1:
            state = msg.data[0] & 0x7F
            self._heartbeat_tick[axis_.j] = self._ticks
            self._heartbeat_time[axis_.j] = time.monotonic()
            if self._operational:
                self._heartbeat_state[axis_.j] = state
            return 2
        self._foreign += 1
        return 0

    def _use_tpdo(self, axis: _Axis, k: int, values: tuple[int, ...]) -> None:
        j = axis.j
        if k == 0:
            self._statusword[j] = values[axis.statusword_at]
            p = values[axis.position_at] * self._rad[j]
            t = values[axis.torque_at] * self._nm[j] if axis.torque_at >= 0 else None
            self._q[j] = self._per_gear[j] * p + self._offset[j]
            self._tau[j] = self._times_gear[j] * t if t is not None else self._tau_cmd[j]
        else:
            v = values[axis.velocity_at] * self._rad_s[j]
            self._qd[j] = self._per_gear[j] * v
            if axis.error_at >= 0:
                self._error_code[j] = values[axis.error_at]


def _describe(entries: list[tuple[int, int, int]]) -> str:
    return "[" + ", ".join(f"0x{i:04X}" + (f":{s:02X}" if s else "") + f"/{n}"
                           for i, s, n in entries) + "]" if entries else "nothing"
