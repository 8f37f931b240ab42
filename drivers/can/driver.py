"""The ``mit-can`` driver: MIT-protocol motors on one or several CAN buses through python-can.

One motor per joint (``[driver.mit_can]``: ``motor_ids``, ``models``; or ``buses``, each with its
motors, the joints being the buses' motors in order), on any python-can interface:
``socketcan`` on hardware, ``malc-emulator`` for the in-process motor emulator
(``drivers.can.emulator.bus``: a python-can bus of its own, which whoever runs the emulator
starts; the driver only opens the buses its settings name). Each joint's motor is mapped to it
by a direction, a zero offset and a gear ratio (``drivers.can.mapping``): commands are turned
into the motors' terms before packing, replies into the joints' after unpacking, so everything
above the driver (and ``capabilities()``) is in joint terms; unwrapping is in motor terms.

Per tick (``write``): stale frames already queued are taken in first (late replies update the
state but do not count for this tick), every joint's command goes out on every bus, then
replies are collected from all the buses until every motor has answered or the deadline
``reply_timeout_us`` after sending (and, past the deadline, what is already queued: a host
stall does not make a reply late). With several buses none waits behind another: each is
drained in turn, then all are waited on with ``select`` where every bus has a descriptor
(socketcan, malc-local), else one with replies due for at most ``POLL_S``. Faults name the
motor and its bus (``motor 3 on socketcan:can1``).
A motor that did not answer is a missed reply (``missed_replies``); its last state is kept.
More than ``max_missed`` consecutive misses of one motor is a ``DriverFault`` (watchdog), and
so is a share of missed replies above ``max_late_fraction`` within ``late_window`` ticks (the
state would be stale on too many ticks). A reply with an AK error code is a ``DriverFault``
naming the motor and the reason. Frames on the
reply identifier that do not decode (wrong length, unknown motor) are ignored and counted
(``malformed_frames``). Positions are unwrapped across the ends of the motor's position range;
torques are the motors' own reports.

The driver does the same on every bus: send, then collect until the deadline. On the
emulator's bus in lockstep the replies are queued before the last ``send`` returns, so a reply
the emulator dropped is missed deterministically and a slow machine never causes a spurious
miss. Kernel-side filtering (socketcan) is asked for where the bus filters natively; elsewhere
the driver sorts frames itself (``foreign_frames``).

Enable: a zero command (the motor remembers its last command and would apply it on entering
motor mode), enter motor mode, a zero command again; every motor must have answered one of them,
or the driver faults naming the silent motor.

After a fault the motors stay in motor mode, so the arm can still be braked: the write that
found the fault raises it (``fault`` keeps the reason), and later writes go on in a degraded
mode. The healthy motors get the commands written (the sequencer's brake); the lost ones
(``lost_joints``: the watchdog's silent motor, a motor reporting an error code) get a damping
command every tick instead (``p = v = t = 0``, ``kp = 0``, ``kd = damping_kd``), which a motor
that still hears commands obeys and turns into a viscous brake. A motor reporting an error still
answers, and its replies still carry its position, speed and torque: it stays measured (its
state is read as before), and only a motor that stops answering is ``unmeasured_joints``. Nothing
in the degraded mode raises again, except a bus that cannot send at all.

Disable, after a fault as after a clean run: a damping command to every motor, exit motor mode,
then a zero command (the firmware remembers the last command and would apply it on the next
entry to motor mode). In the protocol's terms (``drivers.can.mit``) the frames per motor are
``pack_command(0, 0, 0, damping_kd, 0)``, ``FF FF FF FF FF FF FF FD``, ``pack_command(0, 0, 0,
0, 0)``.
"""

from __future__ import annotations

import select
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from drivers.base import ArmDescription, Driver, DriverCapabilities
from drivers.can.config import DEFAULT_BITRATE, DEFAULT_CHANNEL, CanBusConfig, MitCanConfig
from drivers.can.framelog import FrameLog, RecordingBus
from drivers.can.mapping import JointMapping
from drivers.can.mit import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    CommandPacker,
    MotorRanges,
    ReplyUnpacker,
    error_reason,
    pack_command,
)
from drivers.errors import BadInput, ConfigError, DriverFault

if TYPE_CHECKING:
    from drivers.can.emulator import MotorEmulator, Plant

POLL_S = 100e-6
"""Several buses without descriptors to select() on: the longest wait on one of them while
another may have a reply queued (measured in ``malc bench``'s CAN tick, 7 motors on 2 buses)."""


def python_can_config(given: dict[str, Any]) -> dict[str, Any]:
    """python-can's own configuration under ``given``, key by key (``can.util.load_config``:
    ``given``, then ``can.rc``, the ``CAN_*`` variables, ``~/.canrc``, ``can.ini``).

    ``interface`` is ``""`` when it is named nowhere: load_config refuses to answer then, so it
    is lent one, and the channel and bit rate found still count. An interface named in ``given``
    that python-can does not have raises ``can.CanInterfaceNotImplementedError``.
    """
    try:
        return dict(can.util.load_config(config=given))
    except can.CanInterfaceNotImplementedError:
        if "interface" in given:
            raise
        found = dict(can.util.load_config(config={**given, "interface": "virtual"}))
        found["interface"] = ""
        return found


EMULATOR_INTERFACE = "malc-emulator"


def refuse_real_bus_for_emulator(mc: MitCanConfig) -> None:
    """A real interface named (``socketcan``) while ``emulator = true`` is a mistake: the run
    would answer with emulated motors and send nothing on that bus. Refused, naming the key
    (``--interface`` sets the same key). python-can's in-process ``virtual`` bus is no real bus
    (the emulator's bus mirrors onto it)."""
    if not mc.emulator:
        return
    where = ["driver.mit_can"] if not mc.buses else [
        f"driver.mit_can.buses[{i}]" for i in range(len(mc.buses))]
    for key, bus in zip(where, mc.bus_list(), strict=True):
        if bus.interface not in ("", EMULATOR_INTERFACE, "virtual"):
            channel = f":{bus.channel}" if bus.channel else ""
            raise ConfigError(
                f"{key}.interface: {bus.interface!r} names a real bus, but "
                f"driver.mit_can.emulator = true answers with motors emulated in this process "
                f"and sends nothing on {bus.interface}{channel}: set emulator = false to drive "
                f"the motors there, or leave interface empty to emulate them"
            )


def resolve_bus(mc: MitCanConfig) -> MitCanConfig:
    """``mc`` with its buses named: what the config leaves unset from python-can's configuration.

    python-can's ``load_config`` merges, key by key, the config's own values, then
    ``can.rc``, the ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE`` environment variables and
    the config files (``~/.canrc``, ``can.ini``). An emulated bus needs no interface (it is
    ``malc-emulator``) and defaults its channel to ``malc0`` (several buses: ``malc0``,
    ``malc1``, ...); a real one needs both named somewhere, or it is a one-line error saying
    where to name them. The bit rate defaults to the MIT motors' 1 Mbit/s. Each bus of
    ``[[driver.mit_can.buses]]`` is resolved alike; two buses on one channel are an error.
    """
    import dataclasses

    if not mc.buses:
        one = _resolve_one(mc, mc.bus_list()[0], "driver.mit_can", DEFAULT_CHANNEL)
        return dataclasses.replace(
            mc, interface=one.interface, channel=one.channel, bitrate=one.bitrate
        )
    buses = [
        _resolve_one(mc, bus, f"driver.mit_can.buses[{i}]", f"{DEFAULT_CHANNEL[:-1]}{i}")
        for i, bus in enumerate(mc.buses)
    ]
    names = [(bus.interface, bus.channel) for bus in buses]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise ConfigError(
                f"driver.mit_can.buses[{i}].channel: {name[1]} is also bus "
                f"{names.index(name)}'s; each bus needs its own channel"
            )
    return dataclasses.replace(mc, buses=buses)


def _resolve_one(
    mc: MitCanConfig, bus: CanBusConfig, where: str, default_channel: str
) -> CanBusConfig:
    import dataclasses

    given = {key: value for key, value in (
        ("interface", bus.interface), ("channel", bus.channel), ("bitrate", bus.bitrate)) if value}
    try:
        found = python_can_config(given)
    except can.CanInterfaceNotImplementedError as exc:  # named, but python-can has none such
        raise BadInput(f"{where}.interface: cannot use {bus.interface!r}: {exc}") from exc
    except (ValueError, TypeError) as exc:  # a malformed python-can configuration file
        raise BadInput(f"{where}: python-can's configuration: {exc}") from exc
    interface = str(found.get("interface") or "")
    channel = str(found.get("channel") or "")
    try:
        bitrate = int(found.get("bitrate") or DEFAULT_BITRATE)
    except (TypeError, ValueError) as exc:
        raise BadInput(f"{where}.bitrate: python-can's configuration says {exc}") from exc
    if not 10_000 <= bitrate <= 8_000_000:
        raise ConfigError(f"{where}.bitrate: {bitrate} bit/s is outside 10000..8000000")
    if not mc.emulator:
        hint = ("set {where}.{key}, pass --{key}, or name it in python-can's "
                "configuration (CAN_{KEY}, ~/.canrc)")
        for key, value in (("interface", interface), ("channel", channel)):
            if not value:
                raise BadInput(f"{where}.{key}: not named for a real bus: "
                               + hint.format(where=where, key=key, KEY=key.upper()))
    elif mc.buses and not bus.channel:
        # Several emulated buses: each its own channel, whatever python-can's default names.
        channel = default_channel
    return dataclasses.replace(
        bus, interface=interface, channel=channel or default_channel, bitrate=bitrate
    )


def with_bus_override(
    mc: MitCanConfig,
    interface: str | None = None,
    channel: str | None = None,
    bitrate: int | None = None,
) -> MitCanConfig:
    """``--interface``/``--channel``/``--bitrate`` over ``mc``: on the one bus, or with several
    buses ``--interface`` and ``--bitrate`` on every bus; ``--channel`` names one bus, so with
    several it is a ``BadInput`` (set each bus's channel in the config)."""
    import dataclasses

    if not mc.buses:
        changes: dict[str, Any] = {key: value for key, value in (
            ("interface", interface), ("channel", channel), ("bitrate", bitrate))
            if value is not None}
        return dataclasses.replace(mc, **changes)
    if channel is not None:
        raise BadInput(
            f"--channel: the config has {len(mc.buses)} buses ([[driver.mit_can.buses]]); "
            "name each bus's channel there"
        )
    buses = [
        dataclasses.replace(
            bus,
            interface=bus.interface if interface is None else interface,
            bitrate=bus.bitrate if bitrate is None else bitrate,
        )
        for bus in mc.buses
    ]
    return dataclasses.replace(mc, buses=buses)


def open_bus(bus: CanBusConfig | MitCanConfig) -> can.BusABC:
    """A python-can bus for ``bus`` (a ``MitCanConfig``: its first bus); a bad interface name
    is BadInput, a failure DriverFault whose message ends with what to check (``open_checks``).
    """
    if isinstance(bus, MitCanConfig):
        bus = bus.bus_list()[0]
    try:
        return can.Bus(interface=bus.interface, channel=bus.channel, bitrate=bus.bitrate)
    except can.CanInterfaceNotImplementedError as exc:
        raise BadInput(f"driver.mit_can.interface: cannot use {bus.interface!r}: {exc}") from exc
    except Exception as exc:  # noqa: BLE001 - an interface raises what its vendor library does
        reason = str(exc) if isinstance(exc, can.CanError | OSError | ValueError) else (
            f"{type(exc).__name__}: {exc}")
        reason = reason.rstrip(". ")
        raise DriverFault(f"mit-can: cannot open CAN bus {bus.name}: {reason}; "
                          f"{open_checks(bus, exc)}") from exc


def open_checks(bus: CanBusConfig, exc: BaseException) -> str:
    """What to check when ``bus`` did not open with ``exc``: one clause, the commands to try."""
    errno = getattr(exc, "errno", None)
    name, rate = bus.channel, bus.bitrate
    if bus.interface == "socketcan":
        if errno == 97:  # EAFNOSUPPORT: the kernel has no CAN sockets here
            return ("this system has no SocketCAN: load it (sudo modprobe can_raw), or on a "
                    "container or VM give it the host's CAN interface")
        if errno == 19:  # ENODEV: no such network interface
            return (f"no network interface {name}: `ip link show` lists them; plug the adapter "
                    f"in (dmesg says what the kernel saw), or for a test: sudo ip link add dev "
                    f"{name} type vcan && sudo ip link set {name} up")
        return (f"check: `ip -details link show {name}` (up, bitrate {rate}?), then "
                f"sudo ip link set {name} up type can bitrate {rate}")
    return (f"check: the interface name ({bus.interface!r}, as python-can names it), the channel "
            f"({name!r}), that the adapter is plugged in and its vendor driver installed, and "
            f"the bit rate ({rate} bit/s, every node alike)")


class _Bus:
    """One bus of the driver: its motors (joints ``start`` to ``stop`` - 1), codec, frames."""

    def __init__(self, config: CanBusConfig, start: int, ranges: list[MotorRanges]) -> None:
        self.config = config
        self.name = config.name
        self.start = start
        self.stop = start + len(config.motor_ids)
        self.joints = slice(self.start, self.stop)
        self.motor_ids = [int(m) for m in config.motor_ids]
        self.packer = CommandPacker(ranges)
        self.unpacker = ReplyUnpacker(self.motor_ids, ranges)
        self.bus: can.BusABC | None = None
        self.messages: list[can.Message] = []
        self.fd = -1  # the bus's file descriptor, where it has one (socketcan): select() on it


class MitCanDriver(Driver):
    """MIT-protocol motors on one or several CAN buses. See the module docstring."""

    name = "mit-can"
    settings_type = MitCanConfig
    records_frames = True
    starting_config = "can-emulated"
    emulated_arm = "sim"  # the emulated motors move the arm of [driver.sim]

    @classmethod
    def prepare(
        cls,
        settings: MitCanConfig,
        arm: ArmDescription,
        *,
        lockstep: bool,
        make_plant: Callable[[list[float]], Plant] | None,
    ) -> MitCanConfig:
        """The buses resolved (``resolve_bus``) and, with ``emulator = true``, served by the
        in-process motor emulator in front of ``make_plant``'s arm (``serve_motors``)."""
        refuse_real_bus_for_emulator(settings)
        settings = resolve_bus(settings)
        if not settings.emulator:
            return settings
        if settings.emulator_mode == "realtime" and lockstep:
            raise ConfigError(
                "driver.mit_can.emulator_mode: 'realtime' needs loop.clock = 'realtime' "
                "(a lockstep loop does not wait for the emulator's clock)"
            )
        if make_plant is None:
            raise ConfigError("driver.mit_can.emulator: no simulated arm to emulate the motors of")
        from drivers.can.emulator import serve_motors

        return serve_motors(settings, make_plant)

    def emulated_channels(self) -> list[str]:
        """The emulated buses' channels not named as malc's own (``malc0``, ``malc1``, ...): a
        real bus's name (``can0``, from the config or python-can's configuration)."""
        if not self.settings.emulator:
            return []
        return [bus.channel for bus in self.settings.bus_list()
                if not (bus.channel.startswith("malc") and bus.channel[4:].isdigit())]

    def __init__(
        self,
        arm: ArmDescription,
        settings: MitCanConfig,
    ) -> None:
        super().__init__(arm.joint_names, arm.limits, arm.period_s)
        n = self.joints
        ranges = settings.motor_ranges()
        check_settings(settings, ranges, n)
        self.settings = settings
        self.ranges = list(ranges)
        self.motor_ids = settings.all_motor_ids()
        self.mapping = JointMapping.of(settings, n)
        check_positions(settings, self.ranges, self.mapping, arm)
        self._buses: list[_Bus] = []
        for config in settings.bus_list():
            start = self._buses[-1].stop if self._buses else 0
            self._buses.append(_Bus(config, start, self.ranges[start:start + len(
                config.motor_ids)]))
        self._where = ", ".join(bus.name for bus in self._buses)
        # Each joint's motor and bus, as faults name them: "motor 3 on socketcan:can1".
        self._label = [f"motor {bus.motor_ids[k]} on {bus.name}"
                       for bus in self._buses for k in range(len(bus.motor_ids))]
        self._zero_frames = [pack_command(0.0, 0.0, 0.0, 0.0, 0.0, r) for r in self.ranges]
        # Damping for motors the driver lost and before leaving motor mode: within each motor's
        # kd range, and never zero (kd = 0 would let the joint run free). Joint terms.
        damping_kd = list(arm.damping) if arm.damping else None
        kd_damp = [1.0] * n if damping_kd is None else [float(x) for x in damping_kd]
        if len(kd_damp) != n or not all(0.0 < k for k in kd_damp):
            raise ConfigError("mit-can: damping_kd needs one value > 0 per joint")
        kd_top = [r.kd_max / g for r, g in zip(self.ranges, self.mapping.gain, strict=True)]
        self.damping_kd = np.array([min(k, top) for k, top in zip(kd_damp, kd_top, strict=True)])
        self._damping_frames = [
            pack_command(0.0, 0.0, 0.0, float(k * g), 0.0, r)
            for k, g, r in zip(self.damping_kd, self.mapping.gain, self.ranges, strict=True)
        ]
        # Python lists: per-reply bookkeeping on floats, cheaper than numpy scalars.
        self._span = [r.position_span for r in self.ranges]

        # Set before the driver is opened: every frame on the buses is recorded there (the
        # run's raw frame log, ``logs.can_frames``; ``drivers.can.framelog``).
        self.frame_log: FrameLog | None = None

        # Measured state in joint terms, and the unwrapping bookkeeping in motor terms.
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._tau = np.zeros(n)
        self._raw_p = [0.0] * n
        self._turns = [0.0] * n  # motor position offset added to the reported position, rad
        self._seen = [False] * n  # a first reply fixes the unwrapping's origin
        self._got = [False] * n
        self._error = [0] * n
        self._consecutive = [0] * n
        self._missed = 0
        self._malformed = 0
        self._foreign = 0
        self._late = 0
        self._fault: str | None = None
        self._lost = np.zeros(n, dtype=bool)  # joints lost to the fault (damped)
        # Missed replies in the present window of ``late_window`` ticks.
        self._window_ticks = 0
        self._window_missed = 0
        self._window_limit = settings.max_late_fraction * settings.late_window * n

    # -- construction -----------------------------------------------------------------------

    @classmethod
    def from_settings(
        cls, settings: Any, arm: ArmDescription, *, gui: bool = False
    ) -> MitCanDriver:
        return cls(arm, settings)

    def capabilities(self) -> DriverCapabilities:
        """The motors' ranges at the joints: what the protocol's fixed-point fields can carry,
        through each joint's gear (torque times ``g``, gains times ``g^2``)."""
        gain = self.mapping.gain
        gear = self.mapping.gear_ratio
        return DriverCapabilities(
            kp_max=tuple(float(r.kp_max / k) for r, k in zip(self.ranges, gain, strict=True)),
            kd_max=tuple(float(r.kd_max / k) for r, k in zip(self.ranges, gain, strict=True)),
            torque_max=tuple(float(r.t_max * g) for r, g in zip(self.ranges, gear, strict=True)),
            carrier=tuple(
                f"motor {m}" + (f" at gear {g:g}" if g != 1 else "")
                for m, g in zip(self.settings.models, gear, strict=True)
            ),
            reason="the protocol cannot send it (the motor models are driver.mit_can.models)",
            # kp = kd = 0 and a gravity feedforward: the motor applies the torque alone.
            hand_guiding=True,
            # A reply's fields at the joint: one motor count through the gear.
            velocity_resolution=tuple(
                float(r.velocity_step() / g) for r, g in zip(self.ranges, gear, strict=True)),
            position_resolution=tuple(
                float(r.position_step() / g) for r, g in zip(self.ranges, gear, strict=True)),
        )

    # -- what the driver counted --------------------------------------------------------------

    @property
    def missed_replies(self) -> int:
        return self._missed

    @property
    def malformed_frames(self) -> int:
        """Frames on the reply identifier that did not decode (ignored)."""
        return self._malformed

    @property
    def foreign_frames(self) -> int:
        """Frames on other identifiers (other nodes' traffic, where the bus does not filter)."""
        return self._foreign

    @property
    def late_replies(self) -> int:
        """Replies that came after their tick's deadline (used as state, counted as missed)."""
        return self._late

    @property
    def fault(self) -> str | None:
        return self._fault

    @property
    def lost_joints(self) -> tuple[int, ...]:
        return tuple(int(j) for j in np.flatnonzero(self._lost))

    @property
    def unmeasured_joints(self) -> tuple[int, ...]:
        """Lost motors that no longer answer (more than ``max_missed`` replies missed in a
        row); a motor reporting an error code still answers, its replies carrying its state."""
        limit = self.settings.max_missed
        return tuple(j for j in self.lost_joints if self._consecutive[j] > limit)

    @property
    def emulators(self) -> tuple[MotorEmulator | None, ...]:
        """Per bus, its motors' emulator when the open bus is one (``malc-emulator``), for
        tests and drills; None for any other bus (and all None when closed)."""
        found = []
        for b in self._buses:
            bus = b.bus.bus if isinstance(b.bus, RecordingBus) else b.bus
            found.append(getattr(bus, "emulator", None))
        return tuple(found)

    @property
    def emulator(self) -> MotorEmulator | None:
        """The first bus's emulator (``emulators``): the one of a one-bus arm."""
        return self.emulators[0]

    @property
    def bus_name(self) -> str:
        """The buses as python-can names them, ``interface:channel`` (``socketcan:can0``),
        joined by ``, `` when there are several."""
        return self._where

    @property
    def bus_names(self) -> tuple[str, ...]:
        return tuple(bus.name for bus in self._buses)

    @property
    def can_buses(self) -> tuple[can.BusABC | None, ...]:
        """The open python-can buses, in the buses' order (None while closed)."""
        return tuple(b.bus for b in self._buses)

    # -- hooks ------------------------------------------------------------------------------

    def _open(self) -> None:
        host = self.settings.host_id
        try:
            for b in self._buses:
                b.bus = open_bus(b.config)
                if type(b.bus)._apply_filters is not can.BusABC._apply_filters:
                    # Kernel-side filtering (socketcan) spares the loop other nodes' traffic. A
                    # bus without filters of its own filters in recv(), whose timeout=0 call
                    # returns None at a filtered frame even with replies queued behind it:
                    # _take sorts.
                    b.bus.set_filters([{"can_id": host, "can_mask": 0x7FF, "extended": False}])
                try:
                    b.fd = int(b.bus.fileno())
                except (NotImplementedError, AttributeError, OSError, ValueError):
                    b.fd = -1
                if self.frame_log is not None:
                    b.bus = RecordingBus(b.bus, self.frame_log, channel=b.config.channel)
        except BaseException:
            self._close()
            raise
        for b in self._buses:
            b.messages = [
                can.Message(arbitration_id=m, data=bytes(8), is_extended_id=False)
                for m in b.motor_ids
            ]
            for msg, frame in zip(b.messages, b.packer.frames, strict=True):
                msg.data = frame  # packed in place every tick, sent without a copy of ours
        # select() waits on every pending bus at once where all have a descriptor (socketcan).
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
                    problems.append(f"mit-can: cannot close CAN bus {b.name}: {exc}")
        if problems:
            raise DriverFault(problems[0])

    def _enable(self) -> None:
        self._fault = None
        self._lost[:] = False
        self._window_ticks = self._window_missed = 0
        self._consecutive = [0] * self.joints
        self._error = [0] * self.joints
        timeout = self.settings.enable_timeout_ms / 1000.0
        answered = self._exchange(self._zero_frames, timeout)
        answered |= self._exchange([ENTER_MOTOR_MODE] * self.joints, timeout)
        answered |= self._exchange(self._zero_frames, timeout)
        silent = [j for j in range(self.joints) if j not in answered]
        if silent:
            names = ", ".join(
                f"motor {self.motor_ids[j]} (id 0x{self.motor_ids[j]:03X}) on "
                f"{self._bus_of(j).name}" for j in silent
            )
            j = silent[0]
            raise DriverFault(f"mit-can: {names} does not answer",
                              motor_id=self.motor_ids[j], joint=j)
        self._raise_motor_error()

    def _disable(self) -> None:
        if any(b.bus is None for b in self._buses):
            return
        timeout = self.settings.enable_timeout_ms / 1000.0
        problems = []
        # Damping first: a motor leaves motor mode from a viscous brake, never from a live
        # position command; then the zero command is what it remembers (module docstring).
        for frames in (self._damping_frames, [EXIT_MOTOR_MODE] * self.joints, self._zero_frames):
            try:
                self._exchange(frames, timeout)
            except DriverFault as exc:
                problems.append(str(exc))
        if problems:
            raise DriverFault(problems[0])

    def _read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        q[:] = self._q
        qd[:] = self._qd
        tau[:] = self._tau

    def _write(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        if self._fault is not None:
            self._degraded_tick(q_ref, qd_ref, kp, kd, tau_ff)
            return
        try:
            self._tick(q_ref, qd_ref, kp, kd, tau_ff)
        except DriverFault as exc:
            self._fail(exc)

    def _pack(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        """Every bus's frames for a joint command (through the mapping); ``ValueError`` if a
        value is not finite."""
        if not self.mapping.identity:
            q_ref, qd_ref, kp, kd, tau_ff = self.mapping.to_motor(q_ref, qd_ref, kp, kd, tau_ff)
        if len(self._buses) == 1:
            self._buses[0].packer.pack(q_ref, qd_ref, kp, kd, tau_ff)
            return
        for b in self._buses:
            s = b.joints
            b.packer.pack(q_ref[s], qd_ref[s], kp[s], kd[s], tau_ff[s])

    def _send_all(self) -> None:
        """This tick's frames, every bus's, before any reply is collected."""
        got = self._got
        for j in range(self.joints):
            got[j] = False
        for b in self._buses:
            for msg in b.messages:
                self._send(b, msg)

    def _tick(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        self._drain_late()
        try:
            self._pack(q_ref, qd_ref, kp, kd, tau_ff)
        except ValueError as exc:
            raise DriverFault(f"mit-can: command not finite ({exc})") from None
        self._send_all()
        self._collect(self.settings.reply_timeout_us * 1e-6)
        missed = self._count_replies()
        for j, count in enumerate(self._consecutive):
            if count > self.settings.max_missed:
                raise DriverFault(
                    f"mit-can: {self._label[j]}: {count} consecutive replies "
                    f"missed (watchdog, max_missed = {self.settings.max_missed})",
                    motor_id=self.motor_ids[j], joint=j,
                )
        self._raise_motor_error()
        self._window_ticks += 1
        self._window_missed += missed
        if self._window_missed > self._window_limit:
            mc = self.settings
            raise DriverFault(
                f"mit-can: {self._window_missed} of {self._window_ticks * self.joints} replies "
                f"in {self._window_ticks} ticks missed their deadline (late or lost; "
                f"max_late_fraction = {mc.max_late_fraction:g} of {mc.late_window} ticks) "
                f"on {self._where}: the state is stale on too many ticks"
            )
        if self._window_ticks >= self.settings.late_window:
            self._window_ticks = self._window_missed = 0

    def _count_replies(self) -> int:
        """Count this tick's missed replies (total and per motor in a row); how many."""
        consecutive = self._consecutive
        missed = 0
        for j, got in enumerate(self._got):
            if got:
                consecutive[j] = 0
            else:
                missed += 1
                consecutive[j] += 1
        self._missed += missed
        return missed

    def _degraded_tick(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        """A tick after a fault: the command for the healthy motors, damping for the lost ones.

        Motors that stop answering or report an error from now on join the lost ones; nothing
        raises but a bus that cannot send."""
        lost = self._lost
        if lost.any():
            zero = 0.0
            q_ref = np.where(lost, self._q, q_ref)
            qd_ref = np.where(lost, zero, qd_ref)
            kp = np.where(lost, zero, kp)
            kd = np.where(lost, self.damping_kd, kd)
            tau_ff = np.where(lost, zero, tau_ff)
        self._drain_late()
        try:
            self._pack(q_ref, qd_ref, kp, kd, tau_ff)
        except ValueError:
            self._pack(self._q, np.zeros(self.joints), np.zeros(self.joints),
                       self.damping_kd, np.zeros(self.joints))
        self._send_all()
        self._collect(self.settings.reply_timeout_us * 1e-6)
        self._count_replies()
        for j, count in enumerate(self._consecutive):
            if count > self.settings.max_missed or self._error[j]:
                lost[j] = True

    # -- bus work ---------------------------------------------------------------------------

    def _bus_of(self, j: int) -> _Bus:
        for b in self._buses:
            if j < b.stop:
                return b
        raise IndexError(j)

    def _send(self, b: _Bus, msg: can.Message) -> None:
        assert b.bus is not None
        try:
            b.bus.send(msg, timeout=0.01)
        except (can.CanError, OSError, ValueError) as exc:
            raise DriverFault(
                f"mit-can: cannot send to motor {msg.arbitration_id} on {b.name}: {exc}",
                motor_id=msg.arbitration_id,
            ) from exc

    def _exchange(self, frames: list[bytes], timeout: float) -> set[int]:
        """Send one frame to each motor (every bus's, then collect replies); the joints that
        answered."""
        got = self._got
        for b in self._buses:
            for k, m in enumerate(b.motor_ids):
                got[b.start + k] = False
                msg = can.Message(arbitration_id=m, data=frames[b.start + k],
                                  is_extended_id=False)
                self._send(b, msg)
        self._collect(timeout)
        return {j for j in range(self.joints) if got[j]}

    def _collect(self, timeout: float) -> None:
        """Take replies until every motor answered or the deadline (see the module docstring).

        One bus waiting (the only one, or the last with replies due) is waited on in
        ``recv``; several are drained in turn without blocking, then waited on together with
        ``select`` where every bus has a descriptor (socketcan, malc-local), else by a short
        ``recv`` on the first of them (``POLL_S``), so no bus waits behind another for long.
        After a ``select`` only the buses it found readable are drained: asking the others
        costs a system call each and finds nothing."""
        got = self._got
        buses = self._buses
        deadline = time.perf_counter() + timeout
        deadline_stamp = time.time() + timeout  # python-can's receive timestamps' clock
        ready: set[int] | None = None  # the descriptors select found readable (None: all)
        while not all(got):
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                break
            pending = [b for b in buses if not all(got[b.joints])] if len(buses) > 1 else buses
            if len(pending) == 1:
                b = pending[0]
                msg = self._recv(b, remaining)
                if msg is None:
                    break
                self._take(b, msg)
                continue
            took = False
            for b in pending:
                if ready is not None and b.fd not in ready:
                    continue
                while (msg := self._recv(b, 0.0)) is not None:
                    self._take(b, msg)
                    took = True
            if self._selectable:
                if took and all(got):
                    break
                pending = [b for b in pending if not all(got[b.joints])]
                try:
                    ready = set(select.select([b.fd for b in pending], [], [], remaining)[0])
                except (OSError, ValueError) as exc:
                    raise DriverFault(f"mit-can: cannot wait on {self._where}: {exc}") from exc
                continue
            if took:
                continue
            b = pending[0]
            msg = self._recv(b, min(remaining, POLL_S))
            if msg is not None:
                self._take(b, msg)
        # Then what is already queued, without waiting: a reply stamped before the deadline
        # came in time and only the host was late to read it (a stall of this process, not
        # of the bus); one stamped after it is late (used as state, not counted for the
        # tick); and behind a stale reply a fresh one may wait: the newest wins.
        for b in buses:
            while (msg := self._recv(b, 0.0)) is not None:
                in_time = not msg.timestamp or msg.timestamp <= deadline_stamp
                if self._take(b, msg, counts=in_time) and not in_time:
                    self._late += 1

    def _drain_late(self) -> None:
        for b in self._buses:
            while (msg := self._recv(b, 0.0)) is not None:
                if self._take(b, msg):
                    self._late += 1

    def _recv(self, b: _Bus, timeout: float) -> can.Message | None:
        """``bus.recv``, with python-can's and the OS's errors (an interface gone down) as a
        ``DriverFault`` naming the bus."""
        assert b.bus is not None
        try:
            return b.bus.recv(timeout=timeout)
        except (can.CanError, OSError, ValueError) as exc:
            raise DriverFault(f"mit-can: cannot receive on {b.name}: {exc}") from exc

    def _take(self, b: _Bus, msg: can.Message, *, counts: bool = True) -> bool:
        """Use one received frame of bus ``b``; True if it was one of its motors' replies.
        ``counts``: the reply answers this tick (else it only updates the state)."""
        if (
            msg.arbitration_id != self.settings.host_id
            or msg.is_extended_id
            or (msg.is_error_frame or msg.is_remote_frame)
        ):
            self._foreign += 1
            return False
        data = msg.data
        reply = b.unpacker.unpack(data)
        if reply is None:
            self._malformed += 1
            return False
        k, p, v, t = reply
        j = b.start + k
        if self._seen[j]:
            # Unwrap, in motor terms: a jump of more than half the range is the counter wrapping.
            jump = p - self._raw_p[j]
            half = 0.5 * self._span[j]
            if jump > half:
                self._turns[j] -= self._span[j]
            elif jump < -half:
                self._turns[j] += self._span[j]
        else:
            self._seen[j] = True
        self._raw_p[j] = p
        self._q[j], self._qd[j], self._tau[j] = self.mapping.joint_state(
            j, p + self._turns[j], v, t)
        if counts:
            self._got[j] = True
        if len(data) == 8 and data[7]:
            self._error[j] = data[7]
        return True

    def _raise_motor_error(self) -> None:
        for j, code in enumerate(self._error):
            if code:
                raise DriverFault(
                    f"mit-can: {self._label[j]}: {error_reason(code)}",
                    motor_id=self.motor_ids[j], joint=j, code=code,
                )

    def _fail(self, fault: DriverFault) -> None:
        """Remember the fault and the motors it took, raise it (its motor id and code kept).

        The motors stay in motor mode (module docstring): later writes brake the healthy ones
        and damp the lost ones (the loop writes a hold at once, in the tick that found the
        fault), and ``disable()`` damps them all before leaving motor mode."""
        self._fault = str(fault)
        for j in range(self.joints):
            if self._consecutive[j] > self.settings.max_missed or self._error[j]:
                self._lost[j] = True
        raise fault


def check_settings(mc: MitCanConfig, ranges: list[MotorRanges], joints: int) -> None:
    """Checks of the driver's own table the bus cannot make: one motor per joint, ids unique
    on each bus (the same id may be on two buses), the mapping one entry per joint.

    Whether the learner's and the reset's gains fit the motors is the runtime's check, against
    ``capabilities()``.
    """
    ids = mc.all_motor_ids()
    key = "driver.mit_can.buses[].motor_ids" if mc.buses else "driver.mit_can.motor_ids"
    if len(ids) != joints:
        on = f" over {len(mc.buses)} buses" if mc.buses else ""
        raise ConfigError(
            f"{key}: needs one entry per joint ({joints}), got {len(ids)}{on}"
        )
    if len(ranges) != joints:
        raise ConfigError(
            f"driver.mit_can.models: needs one entry per joint ({joints}), got {len(ranges)}"
        )
    for name in ("direction", "zero_offset", "gear_ratio"):
        if getattr(mc, name) and len(getattr(mc, name)) != joints:
            raise ConfigError(
                f"driver.mit_can.{name}: needs one entry per joint ({joints}), "
                f"got {len(getattr(mc, name))}"
            )
    for i, bus in enumerate(mc.bus_list()):
        where = f"driver.mit_can.buses[{i}].motor_ids" if mc.buses else "driver.mit_can.motor_ids"
        on_bus = list(bus.motor_ids)
        if not on_bus:
            raise ConfigError(f"{where}: a bus needs at least one motor")
        if len(set(on_bus)) != len(on_bus):
            raise ConfigError(f"{where}: must be unique on a bus, got {on_bus}")
        if len({m & 0xFF for m in on_bus}) != len(on_bus):
            raise ConfigError(
                f"{where}: replies carry the id's low byte only; these collide"
            )
        if mc.host_id in on_bus:
            raise ConfigError(f"driver.mit_can.host_id: {mc.host_id} is also a motor id")


def check_positions(
    mc: MitCanConfig, ranges: list[MotorRanges], mapping: JointMapping, arm: ArmDescription
) -> None:
    """Each joint's position limits, through its mapping, within what its motor's position
    field carries (a command beyond it would be clamped: the joint could not get there)."""
    lo = np.asarray(arm.limits.position_min, float)
    hi = np.asarray(arm.limits.position_max, float)
    for j, r in enumerate(ranges):
        if mapping.identity:
            break
        ends = sorted(float(mapping.times_gear[j] * (x - mapping.zero_offset[j]))
                      for x in (lo[j], hi[j]))
        if ends[0] < r.p_min - 1e-9 or ends[1] > r.p_max + 1e-9:
            raise ConfigError(
                f"driver.mit_can.gear_ratio[{j}]: joint {arm.joint_names[j]}'s limits "
                f"[{lo[j]:g}, {hi[j]:g}] rad are [{ends[0]:.3g}, {ends[1]:.3g}] rad at motor "
                f"{mc.models[j]}, whose position field carries [{r.p_min:g}, {r.p_max:g}]"
            )
