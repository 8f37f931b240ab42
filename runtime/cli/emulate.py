"""``malc emulate [CONFIG] [--interface NAME --channel NAME] [--mode MODE] [--priority N]``: the
arm's motors on CAN buses, in a process of their own.

Runs the motor emulator (``drivers.can.emulator``), the arm's PyBullet physics behind it, until
SIGINT or SIGTERM; a ``malc run`` of the same config with ``--interface`` (the ``mit-can``
driver with ``emulator = false``) then drives it as it would drive real motors. The bus is
``--interface``/``--channel``/``--bitrate``, else the config's when it names a real interface,
else python-can's own configuration (``CAN_INTERFACE``, ``~/.canrc``, ...), else ``malc-local``
(``drivers.can.localbus``: buses between the processes of this host) on the config's channel.
python-can's ``virtual`` bus does not cross processes, so it is never a default. On Linux
hosts with vcan, ``--interface socketcan --channel vcan0`` serves real socketcan buses::

    sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0

``--mode`` is the config's ``emulator_mode`` unless given: ``lockstep`` (the arm steps when
every motor on every bus has its tick's command; a run in lockstep, ``--fast``, is then
deterministic) needs ``malc-local``, whose lockstep node acknowledges each frame it answered
before the driver's ``send`` returns; ``realtime`` (the emulator's own clock, for a run with
``loop.clock = "realtime"``) works on any bus and is the default on the others.

Motor firmware answers in microseconds whatever else the host does; in real time the emulator
process asks for SCHED_FIFO at ``--priority`` (default the config's ``loop.realtime_priority``;
0: normal scheduling; lockstep's default is 0, it has no deadline) on the CPUs the loop does not
use (``runtime.control.hardware.emulator_scheduling``),
and says what it got.

A config with several buses (``[[driver.mit_can.buses]]``) is served on all of them at once,
one arm behind every bus (``drivers.can.emulator.SharedArm``), each motor geared to its joint
as the config's mapping says. Each bus is its table's interface and channel when it names a
real interface, else ``malc-local`` on its channel (default ``malc0``, ``malc1``, ...), or with
another ``--interface`` the channels ``vcan0``, ``vcan1``, ...; ``--interface`` and
``--bitrate`` apply to every bus, and ``--channel``, which names one bus, is refused (exit 2).
A bus that cannot be opened is a one-line error, exit 2.

A ``cia402-can`` config is served with emulated CiA 402 drives instead
(``drivers.can.cia402.drive``: canopen's LocalNode, the arm stepping on the emulator's clock),
on each bus's own interface and channel when it names a reachable one, else ``malc-local`` on
``malc0``, ``malc1``, ....
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from runtime.config import RunConfig, load_config
from runtime.control.hardware import emulator_plant, emulator_scheduling
from runtime.errors import EXIT_INTERRUPTED, EXIT_OK, BadInput

if TYPE_CHECKING:
    from drivers.can.config import MitCanConfig

DEFAULT_INTERFACE = "malc-local"
DEFAULT_CHANNEL = "malc0"
VCAN_CHANNEL = "vcan0"
IN_PROCESS = ("", "virtual", "malc-emulator")
"""Interfaces a config may name that no other process can reach."""


DESCRIPTION = """\
Answer on CAN buses as the arm's MIT-protocol motors would
(drivers/can/PROTOCOL.md), the PyBullet arm behind them, until SIGINT or
SIGTERM; a malc run of the same config with --interface then drives them from
another process. The buses are malc-local (drivers/can/localbus/LOCAL_BUS.md:
between the processes of this host) unless the config or --interface names
another. A config with several buses is served on all of them, one arm behind
every bus (--interface and --bitrate apply to each; --channel is refused).
"""

EPILOG = """\
examples:
  malc emulate can-emulated               # then: malc run can-emulated --interface malc-local
  malc emulate iiwa-can-emulated          # its two buses, one arm behind them
  malc emulate can-emulated --mode realtime   # for a run with loop.clock = "realtime"
  malc emulate can-emulated --interface socketcan --channel vcan0   # Linux vcan
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc emulate``'s arguments."""
    parser.add_argument("config", nargs="?", metavar="CONFIG",
                        help="TOML file or packaged config name (default: default)")
    parser.add_argument("--interface", metavar="NAME",
                        help="python-can interface (default: the config's, python-can's "
                        "configuration, else malc-local)")
    parser.add_argument("--channel", metavar="NAME",
                        help="python-can channel (default: the config's, python-can's, "
                        "else malc0, or vcan0 for another interface; one bus only)")
    parser.add_argument("--bitrate", type=int, metavar="BIT/S",
                        help="bus bit rate (default: the config's, python-can's, else 1000000)")
    parser.add_argument("--mode", choices=("lockstep", "realtime"),
                        help="lockstep: the arm steps when every command is in (malc-local "
                        "only; for a lockstep run, --fast); realtime: its own clock "
                        "(default: the config's emulator_mode on malc-local, else realtime)")
    parser.add_argument("--priority", type=int, metavar="N",
                        help="SCHED_FIFO priority of the emulator, on the CPUs the loop does "
                        "not use (default: in real time the config's loop.realtime_priority, "
                        "in lockstep 0: normal scheduling)")


def can_settings(config: RunConfig) -> MitCanConfig:
    """The config's ``[driver.mit_can]`` (its driver's, or the table as written if another
    driver is selected)."""
    from drivers.can.config import MitCanConfig

    return config.driver.table_settings("mit_can", MitCanConfig)


def bus_of(
    config: RunConfig, interface: str | None, channel: str | None, bitrate: int | None = None
) -> tuple[str, str, int]:
    """The interface, channel and bit rate to emulate on (see the module docstring): the command
    line's, else the config's when it names a bus other processes can reach, else python-can's
    own configuration, else malc-local on the config's channel (``malc0`` if it names none) at
    1 Mbit/s; another interface without a channel is on vcan0."""
    import can

    from drivers.can.config import DEFAULT_BITRATE
    from drivers.can.driver import python_can_config

    mc = can_settings(config)
    named = mc.interface not in IN_PROCESS
    given = {key: value for key, value in (
        ("interface", interface or (mc.interface if named else "")),
        ("channel", channel or (mc.channel if named else "")),
        ("bitrate", bitrate or mc.bitrate)) if value}
    try:
        found = python_can_config(given)
    except can.CanInterfaceNotImplementedError as exc:
        raise BadInput(f"emulate: cannot use interface {given['interface']!r}: {exc}") from exc
    if interface is None and found.get("interface") in IN_PROCESS[1:]:  # same reason
        found.pop("interface")
        found.pop("channel", None)
    chosen = str(found.get("interface") or DEFAULT_INTERFACE)
    default = (mc.channel or DEFAULT_CHANNEL) if chosen == DEFAULT_INTERFACE else VCAN_CHANNEL
    return (chosen, str(found.get("channel") or default),
            int(found.get("bitrate") or DEFAULT_BITRATE))


def buses_of(
    config: RunConfig, interface: str | None, channel: str | None, bitrate: int | None = None
) -> list[tuple[str, str, int]]:
    """The interface, channel and bit rate of every bus to emulate on: ``bus_of``'s for a
    one-bus config; with several buses, each bus's own when it names a bus other processes can
    reach, else malc-local on its channel (``malc<i>`` if it names none), or another
    ``interface`` on ``vcan<i>`` (module docstring)."""
    from drivers.can.config import DEFAULT_BITRATE

    mc = can_settings(config)
    if not mc.buses:
        return [bus_of(config, interface, channel, bitrate)]
    if channel is not None:
        raise BadInput(
            f"emulate: --channel: the config has {len(mc.buses)} buses "
            "([[driver.mit_can.buses]]); name each bus's channel there"
        )
    found = []
    for i, bus in enumerate(mc.buses):
        named = bus.interface not in IN_PROCESS
        chosen = interface or (bus.interface if named else DEFAULT_INTERFACE)
        if named and bus.channel or chosen == DEFAULT_INTERFACE:
            on = bus.channel or f"{DEFAULT_CHANNEL[:-1]}{i}"
        else:
            on = f"{VCAN_CHANNEL[:-1]}{i}"
        found.append((chosen, on, int(bitrate or bus.bitrate or DEFAULT_BITRATE)))
    return found


def mode_of(config: RunConfig, buses: list[tuple[str, str, int]], mode: str | None) -> str:
    """The emulator's mode: ``mode``, else the config's ``emulator_mode`` on malc-local buses
    and ``realtime`` on others; lockstep on any other bus is a ``BadInput``."""
    local = all(interface == DEFAULT_INTERFACE for interface, _, _ in buses)
    chosen = mode or (can_settings(config).emulator_mode if local else "realtime")
    if chosen == "lockstep" and not local:
        other = next(f"{i}:{c}" for i, c, _ in buses if i != DEFAULT_INTERFACE)
        raise BadInput(
            f"emulate: --mode lockstep needs interface {DEFAULT_INTERFACE} on every bus, not "
            f"{other}: only there does the driver's send wait for the emulator's answer"
        )
    return chosen


def serve(
    config: RunConfig,
    interface: str,
    channel: str,
    stop: threading.Event,
    *,
    on_ready: Any = None,
    bitrate: int | None = None,
    mode: str = "realtime",
) -> dict[str, int]:
    """Emulate the config's motors on ``interface:channel`` until ``stop`` is set (a one-bus
    config; ``serve_buses`` for several). Returns the emulator's counters.
    ``on_ready(emulator)`` is called once it answers."""
    mc = can_settings(config)
    stats = serve_buses(config, [(interface, channel, bitrate or mc.bitrate or 0)], stop,
                        on_ready=(lambda emulators: on_ready(emulators[0])) if on_ready else None,
                        mode=mode)
    return stats[0]


def serve_buses(
    config: RunConfig,
    buses: list[tuple[str, str, int]],
    stop: threading.Event,
    *,
    on_ready: Any = None,
    mode: str = "realtime",
    start: Sequence[float] = (),
) -> list[dict[str, int]]:
    """Emulate the config's motors on ``buses`` (``(interface, channel, bitrate)`` per bus, in
    the config's bus order) in ``mode`` until ``stop`` is set, one arm behind all of them,
    placed at ``start`` (the task's first pose, as ``malc run``'s in-process emulator places
    it; default the arm's own).

    In lockstep the malc-local buses are opened as lockstep nodes (``drivers.can.localbus``):
    each frame is acknowledged once answered, so the driver's ``send`` returns with the replies
    queued. Returns each bus's emulator's counters. ``on_ready(emulators)`` is called once
    they answer.
    """
    import can

    from drivers.can.emulator import bus_emulator_for, shared_arm

    mc = can_settings(config)
    mc.motor_ranges()  # model names and overrides checked before a bus is touched
    if len(buses) != len(mc.bus_list()):
        raise BadInput(f"emulate: {len(buses)} buses given, the config has {len(mc.bus_list())}")
    opened: list[can.BusABC] = []
    try:
        for interface, channel, bitrate in buses:
            extra: dict[str, Any] = {"lockstep": True} if mode == "lockstep" else {}
            try:
                opened.append(can.Bus(interface=interface, channel=channel,
                                      bitrate=bitrate or None, **extra))
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise BadInput(
                    f"emulate: cannot open CAN bus {interface}:{channel}: {exc}"
                ) from exc
        # In real time the arm is parked while no run drives it (SharedArm): it waits for
        # runs as long as it serves, and an undamped arm would swing all that while.
        arm = shared_arm(mc, emulator_plant(config, mc, start)(), mode=mode,
                         park=mode == "realtime")
    except BaseException:
        for bus in opened:
            bus.shutdown()
        raise
    emulators = []
    try:
        for b, bus in enumerate(opened):
            emulators.append(bus_emulator_for(mc, arm, b, bus, mode=mode).start())
        if on_ready is not None:
            on_ready(emulators)
        while not stop.wait(0.2):
            for emulator in emulators:
                if not emulator.alive:
                    raise BadInput(f"emulate: the emulator stopped: {emulator.error!r}")
    finally:
        for emulator in emulators:
            emulator.stop()
        for bus in opened[len(emulators):]:
            bus.shutdown()
    return [dict(vars(emulator.stats)) for emulator in emulators]


def cia402_buses_of(
    config: RunConfig, interface: str | None, channel: str | None, bitrate: int | None = None
) -> list[tuple[str, str, int]]:
    """The buses to serve a ``cia402-can`` config's drives on: each bus's own interface and
    channel when it names one other processes can reach, else ``socketcan`` on ``vcan<i>``;
    ``--interface`` and ``--bitrate`` on every bus, ``--channel`` for a one-bus config only."""
    from drivers.can.cia402.config import Cia402Config

    buses = config.driver.table_settings("cia402_can", Cia402Config).bus_list()
    if channel is not None and len(buses) > 1:
        raise BadInput(f"emulate: --channel: the config has {len(buses)} buses "
                       "([[driver.cia402_can.buses]]); name each bus's channel there")
    found = []
    for i, bus in enumerate(buses):
        named = bus.interface not in ("", "virtual")  # python-can's virtual is in-process only
        found.append((
            interface or (bus.interface if named else DEFAULT_INTERFACE),
            channel or (bus.channel if named and bus.channel else f"{DEFAULT_CHANNEL[:-1]}{i}"),
            int(bitrate or bus.bitrate or 1_000_000),
        ))
    return found


def serve_cia402(
    config: RunConfig, buses: list[tuple[str, str, int]], stop: threading.Event, *,
    on_ready: Any = None,
) -> list[dict[str, int]]:
    """Emulate a ``cia402-can`` config's drives on ``buses`` in real time until ``stop`` is set,
    one arm behind all of them (``drivers.can.cia402.drive``); each bus's counters."""
    import can

    from drivers.can.cia402.config import Cia402Config
    from drivers.can.cia402.drive import drives_on_buses
    from runtime.control.hardware import arm_description, sim_plant

    settings = config.driver.table_settings("cia402_can", Cia402Config)
    opened: list[can.BusABC] = []
    try:
        for interface, channel, bitrate in buses:
            try:
                opened.append(can.Bus(interface=interface, channel=channel, bitrate=bitrate))
            except (can.CanError, OSError, ValueError, ImportError) as exc:
                raise BadInput(f"emulate: cannot open CAN bus {interface}:{channel}: "
                               f"{exc}") from exc
        drives = drives_on_buses(settings, arm_description(config), sim_plant(config), opened)
    except BaseException:
        for bus in opened:
            bus.shutdown()
        raise
    try:
        for drive_bus in drives:
            drive_bus.start()
        if on_ready is not None:
            on_ready(drives)
        while not stop.wait(0.2):
            for drive_bus in drives:
                if not drive_bus.alive:
                    raise BadInput(f"emulate: the emulated drives stopped: {drive_bus.error!r}")
    finally:
        for drive_bus in drives:
            drive_bus.stop()
    return [dict(vars(drive_bus.stats)) for drive_bus in drives]


def run_hint(name: str, config: RunConfig, buses: list[tuple[str, str, int]], mode: str) -> str:
    """The ``malc run`` command line that drives what is served (printed when it is ready)."""
    mc = can_settings(config)
    words = ["malc", "run", name]
    interfaces = sorted({interface for interface, _, _ in buses})
    if len(interfaces) == 1:
        words += ["--interface", interfaces[0]]
    channels = [channel for _, channel, _ in buses]
    configured = [bus.channel for bus in mc.bus_list()]
    note = ""
    if not mc.buses and channels != configured:
        words += ["--channel", channels[0]]
    elif mc.buses and channels != configured:
        note = f" (each bus's channel in the config: {', '.join(channels)})"
    if mode == "lockstep" and config.loop.clock != "lockstep":
        words.append("--fast")
    if mode == "realtime" and config.loop.clock == "lockstep":
        note += ' (with loop.clock = "realtime" in the config)'
    return " ".join(words) + note


def main(args: argparse.Namespace) -> int:
    from runtime.paths import desired_path

    config = load_config(args.config)
    cia402 = config.driver.name == "cia402-can"
    if cia402:
        buses = cia402_buses_of(config, args.interface, args.channel, args.bitrate)
        mode = "realtime"  # the emulated drives answer SYNC on their own clock
    else:
        buses = buses_of(config, args.interface, args.channel, args.bitrate)
        mode = mode_of(config, buses, getattr(args, "mode", None))
    start = desired_path(config).start.tolist()
    stop = threading.Event()
    stopped_by: list[int] = []

    def _stop(signum: int, frame: object) -> None:
        stopped_by.append(signum)
        stop.set()

    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    # Lockstep has no deadline to meet: only real time asks the host for priority.
    default = config.loop.realtime_priority if mode == "realtime" else 0
    priority = default if getattr(args, "priority", None) is None else args.priority
    if priority < 0 or priority > 99:
        raise BadInput(f"emulate: --priority: {priority} is outside 0..99")
    scheduling = emulator_scheduling(priority, config.loop.cpu)
    if cia402:
        def drives_ready(drive_buses: object) -> None:
            print(f"malc emulate: CiA 402 drives on "
                  f"{', '.join(f'{i}:{c}' for i, c, _ in buses)}, real time at "
                  f"{config.loop.rate_hz:g} Hz, {scheduling}; Ctrl-C to stop",
                  file=sys.stderr, flush=True)

        counts = serve_cia402(config, buses, stop, on_ready=drives_ready)
        print(f"malc emulate: stopped after {sum(c['syncs'] for c in counts)} SYNCs, "
              f"{sum(c['tpdos'] for c in counts)} TPDOs", file=sys.stderr)
        return EXIT_INTERRUPTED if stopped_by else EXIT_OK
    mc = can_settings(config)
    models = iter(mc.models)
    described = []
    for (interface, channel, _), bus in zip(buses, mc.bus_list(), strict=True):
        motors = ", ".join(f"{m} ({next(models, '?')})" for m in bus.motor_ids)
        described.append(f"motors {motors} on {interface}:{channel}")
    timing = ("lockstep (the arm steps when every motor has its tick's command)"
              if mode == "lockstep" else f"real time at {config.loop.rate_hz:g} Hz")

    def ready(emulators: object) -> None:
        print(
            f"malc emulate: {'; '.join(described)}, replies on "
            f"0x{mc.host_id:03X}, {timing}, {scheduling}; Ctrl-C to stop",
            file=sys.stderr,
            flush=True,
        )
        hint = run_hint(args.config or "default", config, buses, mode)
        print(f"malc emulate: drive them with: {hint}", file=sys.stderr, flush=True)

    stats = serve_buses(config, buses, stop, on_ready=ready, mode=mode, start=start)
    print(
        f"malc emulate: stopped after {stats[0]['ticks']} ticks, "
        f"{sum(s['frames'] for s in stats)} frames, {sum(s['replies'] for s in stats)} replies",
        file=sys.stderr,
    )
    return EXIT_INTERRUPTED if stopped_by else EXIT_OK
