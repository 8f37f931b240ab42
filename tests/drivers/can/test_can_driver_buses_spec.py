"""The mit-can driver on several buses (``drivers.can.driver``), as a specification: how each
bus is named and resolved, what the driver says about its buses, and what it counts and does
per bus when replies go missing, come late, or other nodes talk.

Real parts: python-can's configuration loader, python-can ``virtual`` buses (taps and injected
traffic), the emulator bus (``malc-emulator``) with one arm behind both buses.
"""

from __future__ import annotations

import contextlib
import time
import uuid
from collections.abc import Iterator

import can
import can.interfaces.virtual
import numpy as np
import pytest

from drivers.base import JointCommand, JointState
from drivers.can.config import CanBusConfig, MitCanConfig
from drivers.can.driver import open_bus, python_can_config, resolve_bus, with_bus_override
from drivers.can.emulator.bus import EmulatorBus
from drivers.can.framelog import FrameLog, RecordingBus
from drivers.can.mit import pack_command, pack_reply
from drivers.errors import BadInput, ConfigError, DriverFault
from runtime.control.hardware import build_driver
from tests.helpers.can_buses import MAPPED, hold, two_buses


@pytest.fixture
def canless(monkeypatch, tmp_path):
    """No python-can configuration: no CAN_* variables, an empty home, no ./can.ini."""
    for name in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.chdir(tmp_path)
    return monkeypatch


def real(*buses: CanBusConfig, **over: object) -> MitCanConfig:
    return MitCanConfig(buses=list(buses), models=["AK80-9"] * sum(
        len(b.motor_ids) for b in buses), emulator=False, **over)  # type: ignore[arg-type]


# -- naming and resolving each bus ------------------------------------------------------------


def test_python_can_config_lends_an_interface_only_when_none_is_named(canless):
    canless.setenv("CAN_CHANNEL", "can5")
    canless.setenv("CAN_BITRATE", "250000")
    found = python_can_config({})
    assert found["interface"] == "" and found["channel"] == "can5"
    assert int(found["bitrate"]) == 250_000
    named = python_can_config({"interface": "virtual", "channel": "x"})
    assert named["interface"] == "virtual" and named["channel"] == "x"
    with pytest.raises(can.CanInterfaceNotImplementedError):
        python_can_config({"interface": "nosuchcan"})


@pytest.mark.parametrize(("bitrate", "ok"), [(10_000, True), (9_999, False),
                                             (8_000_000, True), (8_000_001, False)])
def test_a_bit_rate_outside_what_can_carries_is_refused_naming_the_bus(canless, bitrate, ok):
    one = MitCanConfig(interface="virtual", channel="c", bitrate=bitrate, emulator=False)
    two = real(CanBusConfig("virtual", "a", 1_000_000, [1]),
               CanBusConfig("virtual", "b", bitrate, [1]))
    if ok:
        assert resolve_bus(one).bitrate == bitrate
        assert [b.bitrate for b in resolve_bus(two).buses] == [1_000_000, bitrate]
        return
    with pytest.raises(ConfigError) as error:
        resolve_bus(one)
    assert str(error.value) == (
        f"driver.mit_can.bitrate: {bitrate} bit/s is outside 10000..8000000")
    with pytest.raises(ConfigError) as error:
        resolve_bus(two)
    assert str(error.value) == (
        f"driver.mit_can.buses[1].bitrate: {bitrate} bit/s is outside 10000..8000000")


def test_a_bit_rate_python_can_cannot_read_is_one_line(canless):
    canless.setenv("CAN_BITRATE", "fast")
    with pytest.raises(BadInput, match=r"^driver.mit_can.bitrate: python-can's configuration "
                                       r"says .*'fast'"):
        resolve_bus(MitCanConfig(interface="virtual", channel="c", emulator=False))


def test_each_real_bus_is_resolved_on_its_own_and_a_bus_named_nowhere_is_named(canless):
    canless.setenv("CAN_INTERFACE", "virtual")
    mc = real(CanBusConfig("", "can0", 0, [1]), CanBusConfig("", "can1", 500_000, [2]))
    resolved = resolve_bus(mc)
    assert [(b.interface, b.channel, b.bitrate) for b in resolved.buses] == [
        ("virtual", "can0", 1_000_000), ("virtual", "can1", 500_000)]
    assert [b.motor_ids for b in resolved.buses] == [[1], [2]]
    canless.delenv("CAN_INTERFACE")
    with pytest.raises(BadInput) as error:
        resolve_bus(real(CanBusConfig("virtual", "can0", 0, [1]),
                         CanBusConfig("virtual", "", 0, [2])))
    assert str(error.value) == (
        "driver.mit_can.buses[1].channel: not named for a real bus: set "
        "driver.mit_can.buses[1].channel, pass --channel, or name it in python-can's "
        "configuration (CAN_CHANNEL, ~/.canrc)")
    with pytest.raises(BadInput, match=r"^driver.mit_can.buses\[0\].interface: cannot use "
                                       r"'nosuchcan': "):
        resolve_bus(real(CanBusConfig("nosuchcan", "a", 0, [1])))


def test_emulated_buses_keep_a_named_channel_and_name_the_others_by_their_place(canless):
    canless.setenv("CAN_CHANNEL", "from-env")
    mc = MitCanConfig(buses=[CanBusConfig(channel="arm-left", motor_ids=[1]),
                             CanBusConfig(motor_ids=[1]), CanBusConfig(motor_ids=[2])],
                      models=["AK80-9"] * 3)
    resolved = resolve_bus(mc)
    # python-can's default channel is one bus's: every emulated bus gets its own
    assert [b.channel for b in resolved.buses] == ["arm-left", "malc1", "malc2"]
    assert [b.bitrate for b in resolved.buses] == [1_000_000] * 3
    # one emulated bus: python-can's channel if it names one
    assert resolve_bus(MitCanConfig()).channel == "from-env"


def test_two_buses_on_one_interface_and_channel_are_refused_not_one_channel_on_two(
        canless):
    with pytest.raises(ConfigError) as error:
        resolve_bus(real(CanBusConfig("virtual", "a", 0, [1]), CanBusConfig("virtual", "b", 0, [2]),
                         CanBusConfig("virtual", "a", 0, [3])))
    assert str(error.value) == (
        "driver.mit_can.buses[2].channel: a is also bus 0's; each bus needs its own channel")
    ok = resolve_bus(real(CanBusConfig("virtual", "a", 0, [1]),
                          CanBusConfig("socketcan", "a", 0, [2])))
    assert [b.name for b in ok.buses] == ["virtual:a", "socketcan:a"]


def test_command_line_flags_override_only_what_they_name():
    one = MitCanConfig(interface="socketcan", channel="can0", bitrate=500_000)
    assert with_bus_override(one) == one
    assert with_bus_override(one, bitrate=250_000).bitrate == 250_000
    flagged = with_bus_override(one, interface="virtual")
    assert (flagged.interface, flagged.channel, flagged.bitrate) == ("virtual", "can0", 500_000)
    several = real(CanBusConfig("socketcan", "a", 500_000, [1]),
                   CanBusConfig("virtual", "b", 0, [2]))
    assert with_bus_override(several) == several
    rate = with_bus_override(several, bitrate=125_000)
    assert [(b.interface, b.bitrate) for b in rate.buses] == [("socketcan", 125_000),
                                                              ("virtual", 125_000)]
    iface = with_bus_override(several, interface="pcan")
    assert [(b.interface, b.channel, b.bitrate) for b in iface.buses] == [
        ("pcan", "a", 500_000), ("pcan", "b", 0)]
    with pytest.raises(BadInput) as error:
        with_bus_override(several, channel="x")
    assert str(error.value) == (
        "--channel: the config has 2 buses ([[driver.mit_can.buses]]); name each bus's "
        "channel there")


def test_open_bus_opens_the_first_bus_and_names_what_fails():
    bus = open_bus(MitCanConfig(interface="virtual", channel="spec-open", bitrate=500_000))
    try:
        assert bus.channel_info == "Virtual bus channel spec-open"
    finally:
        bus.shutdown()
    with pytest.raises(BadInput, match=r"^driver.mit_can.interface: cannot use 'nosuchcan': "):
        open_bus(CanBusConfig("nosuchcan", "x", 1_000_000, [1]))
    with pytest.raises(DriverFault, match=r"^mit-can: cannot open CAN bus "
                                          r"malc-emulator:nobody-serves-this: no motor "
                                          r"emulator serves channel 'nobody-serves-this'"):
        open_bus(CanBusConfig("malc-emulator", "nobody-serves-this", 1_000_000, [1]))


# -- what the driver says about its buses ------------------------------------------------------


def test_the_driver_names_its_buses_and_gives_them_only_while_open(tmp_path):
    cfg, channels = two_buses()
    driver = build_driver(cfg)
    names = tuple(f"malc-emulator:{c}" for c in channels)
    assert driver.bus_names == names and driver.bus_name == ", ".join(names)
    assert driver.can_buses == (None, None) and driver.emulators == (None, None)
    assert driver.emulator is None
    with driver:
        buses = driver.can_buses
        assert all(isinstance(b, EmulatorBus) for b in buses) and buses[0] is not buses[1]
        assert [b.channel_info for b in buses] == [f"malc motor emulator on {c!r}"
                                                   for c in channels]
        first, second = driver.emulators
        assert driver.emulator is first and first is buses[0].emulator
        assert second is buses[1].emulator and first is not second
    assert driver.can_buses == (None, None) and driver.emulators == (None, None)
    # Through the frame log's recording bus, the emulators are still found.
    logged = build_driver(cfg)
    logged.frame_log = FrameLog("can")
    with logged:
        assert all(isinstance(b, RecordingBus) for b in logged.can_buses)
        assert all(e is not None for e in logged.emulators)
        assert logged.emulators[0] is logged.can_buses[0].bus.emulator


def test_capabilities_are_each_joints_motor_through_its_gear():
    cfg, _ = two_buses(MAPPED)
    caps = build_driver(cfg).capabilities()
    assert caps.carrier == ("motor AK10-9", "motor AK80-9 at gear 2")
    assert caps.reason == "the protocol cannot send it (the motor models are driver.mit_can.models)"
    plain = build_driver(two_buses()[0]).capabilities()
    assert plain.carrier == ("motor AK10-9", "motor AK80-9")
    assert caps.torque_max[0] == plain.torque_max[0] and caps.kp_max[0] == plain.kp_max[0]


# -- per bus, tick by tick ---------------------------------------------------------------------


def test_a_reply_dropped_on_one_bus_is_that_motors_miss_and_the_other_bus_is_untouched():
    cfg, _ = two_buses(**{"max_missed": 3, "max_late_fraction": 1.0})
    driver = build_driver(cfg)
    with driver:
        driver.enable()
        second = driver.emulators[1]
        second.set_faults(drop=1.0)
        for _ in range(3):
            driver.write(hold((0.0, 0.0)))
        assert driver.missed_replies == 3 and driver.fault is None
        second.set_faults(drop=0.0)
        driver.write(hold((0.0, 0.0)))  # answered again: the count of misses in a row restarts
        second.set_faults(drop=1.0)
        for _ in range(3):
            driver.write(hold((0.0, 0.0)))
        assert driver.missed_replies == 6 and driver.fault is None
        with pytest.raises(DriverFault, match=r"motor 1 on malc-emulator:bus-b-\w+: 4 "
                                              r"consecutive replies missed"):
            driver.write(hold((0.0, 0.0)))
        assert driver.lost_joints == (1,)
        driver.disable()


def test_the_late_window_counts_misses_over_every_bus_and_restarts_each_window():
    # 2 joints, a window of 10 ticks, at most 0.25 of 20 replies = 5 missed per window.
    cfg, channels = two_buses(**{"max_missed": 1000, "max_late_fraction": 0.25,
                                 "late_window": 10})
    driver = build_driver(cfg)
    with driver:
        driver.enable()
        first, second = driver.emulators
        for window in range(3):  # 5 misses a window, every window: never too many
            for tick in range(10):
                missing = tick < 5
                second.set_faults(drop=1.0 if missing else 0.0)
                driver.write(hold((0.0, 0.0)))
            assert driver.fault is None, window
        assert driver.missed_replies == 15
        second.set_faults(drop=1.0)
        for _ in range(5):
            driver.write(hold((0.0, 0.0)))
        first.set_faults(drop=1.0)  # the sixth miss of the window, on the other bus
        with pytest.raises(DriverFault) as fault:
            driver.write(hold((0.0, 0.0)))
        driver.disable()
    assert str(fault.value) == (
        "mit-can: 7 of 12 replies in 6 ticks missed their deadline (late or lost; "
        "max_late_fraction = 0.25 of 10 ticks) on "
        f"malc-emulator:{channels[0]}, malc-emulator:{channels[1]}: the state is stale on too "
        "many ticks")


def test_replies_delayed_on_one_bus_cost_that_bus_one_tick_then_answer_the_next():
    cfg, _ = two_buses(**{"max_missed": 1000, "max_late_fraction": 1.0})
    driver = build_driver(cfg)
    with driver:
        driver.enable()
        driver.emulators[1].set_faults(delay=1.0)
        for _ in range(4):
            driver.write(hold((0.0, 0.3)))
        # Every reply of bus 2 comes a tick late, ahead of the next tick's own: with no
        # sequence number it answers that tick, so only the first tick misses (emulator's
        # module docstring); bus 1 never does.
        assert driver.missed_replies == 1 and driver.late_replies == 0
        assert driver.fault is None
        driver.disable()


def test_other_nodes_frames_on_a_bus_are_foreign_and_not_replies():
    cfg, channels = two_buses()
    driver = build_driver(cfg)
    node = can.Bus(interface="virtual", channel=channels[1])
    try:
        with driver:
            driver.enable()
            assert driver.foreign_frames == 0
            node.send(can.Message(arbitration_id=0x321, data=bytes(8), is_extended_id=False))
            node.send(can.Message(arbitration_id=0, data=bytes(8), is_extended_id=True))
            node.send(can.Message(arbitration_id=0, data=bytes([9, 0, 0, 0, 0, 0]),
                                  is_extended_id=False))  # on the reply id, for no motor
            driver.write(hold((0.0, 0.0)))
            assert driver.foreign_frames == 2 and driver.malformed_frames == 1
            assert driver.missed_replies == 0 and driver.late_replies == 0  # nor late replies
            driver.disable()
    finally:
        node.shutdown()


def test_after_a_fault_on_one_bus_the_other_bus_motor_is_still_commanded():
    cfg, channels = two_buses(**{"max_missed": 2})
    driver = build_driver(cfg)
    taps = [can.Bus(interface="virtual", channel=c) for c in channels]
    try:
        with driver:
            driver.enable()
            driver.emulators[1].set_silent(1)
            with pytest.raises(DriverFault):
                for _ in range(5):
                    driver.write(hold((0.0, 0.0)))
            for tap in taps:
                while tap.recv(0.0) is not None:
                    pass
            driver.write(hold((0.25, 0.4), kp=(30.0, 30.0), kd=(2.0, 2.0)))  # no raise now
            sent = [[bytes(m.data) for m in iter(lambda t=t: t.recv(0.0), None)
                     if m.arbitration_id == 1] for t in taps]
            driver.disable()
    finally:
        for tap in taps:
            tap.shutdown()
    # bus 1's motor: the command written; bus 2's (lost): damping at its own position
    assert sent[0] == [pack_command(0.25, 0.0, 30.0, 2.0, 0.0, "AK10-9")]
    damping = float(driver.damping_kd[1])
    assert len(sent[1]) == 1 and sent[1][0][3:] == pack_command(
        0.0, 0.0, 0.0, damping, 0.0, "AK80-9")[3:]


def test_a_malformed_python_can_configuration_file_is_one_line_naming_the_bus(canless):
    from pathlib import Path

    (Path.home() / ".canrc").write_text(
        "[default]\ninterface = virtual\nchannel = rc0\nport = abc\n")
    with pytest.raises(BadInput) as error:
        resolve_bus(MitCanConfig(emulator=False))
    assert str(error.value) == (
        "driver.mit_can: python-can's configuration: Port config must be a number!")
    with pytest.raises(BadInput, match=r"^driver.mit_can.buses\[0\]: python-can's "
                                       r"configuration: Port config must be a number!$"):
        resolve_bus(real(CanBusConfig("virtual", "a", 0, [1]), CanBusConfig("", "", 0, [2])))


# -- enable: any of the three rounds answered counts ------------------------------------------


@pytest.mark.parametrize("answered", [(0,), (1,), (2,), (0, 2), ()])
def test_enable_needs_each_motor_to_answer_one_of_its_three_rounds(answered):
    cfg, channels = two_buses()
    driver = build_driver(cfg)
    with driver:
        second = driver.emulators[1]
        handle = second.handle
        calls = [0]

        def only_some_rounds(msg: can.Message) -> None:
            second.set_silent(1, silent=calls[0] < 3 and calls[0] not in answered)
            calls[0] += 1
            handle(msg)

        second.handle = only_some_rounds  # type: ignore[method-assign]
        if answered:
            driver.enable()
            assert driver.fault is None
            driver.write(hold((0.0, 0.0)))
            assert driver.missed_replies == 0
            driver.disable()
            return
        with pytest.raises(DriverFault) as fault:
            driver.enable()
    assert str(fault.value) == (
        f"mit-can: motor 1 (id 0x001) on malc-emulator:{channels[1]} does not answer")


# -- after a fault: the degraded mode ---------------------------------------------------------


def frames_of(taps: list[can.Bus]) -> list[list[bytes]]:
    return [[bytes(m.data) for m in iter(lambda t=t: t.recv(0.0), None)
             if m.arbitration_id == 1] for t in taps]


def test_the_motors_lost_at_a_fault_are_those_past_the_watchdog_not_those_at_it():
    cfg, _ = two_buses(**{"max_missed": 3, "max_late_fraction": 1.0})
    driver = build_driver(cfg)
    with driver:
        driver.enable()
        first, second = driver.emulators
        first.set_silent(1)
        driver.write(hold((0.0, 0.0)))
        second.set_silent(1)  # one tick later: at the watchdog's limit when the first is past
        with pytest.raises(DriverFault, match=r"^mit-can: motor 1 on malc-emulator:bus-a-"):
            for _ in range(3):
                driver.write(hold((0.0, 0.0)))
        assert driver.lost_joints == (0,)
        # In the degraded mode the second joins once past the limit, not at it.
        driver.write(hold((0.0, 0.0)))
        assert driver.lost_joints == (0, 1)
        driver.disable()


def test_in_the_degraded_mode_a_motor_at_the_watchdogs_limit_is_not_yet_lost():
    cfg, _ = two_buses(**{"max_missed": 2, "max_late_fraction": 1.0})
    driver = build_driver(cfg)
    with driver:
        driver.enable()
        first, second = driver.emulators
        first.set_silent(1)
        with pytest.raises(DriverFault):
            for _ in range(3):
                driver.write(hold((0.0, 0.0)))
        assert driver.lost_joints == (0,)
        second.set_silent(1)
        for _ in range(2):
            driver.write(hold((0.0, 0.0)))  # 2 missed in a row: at max_missed
        assert driver.lost_joints == (0,)
        driver.write(hold((0.0, 0.0)))  # 3: past it
        assert driver.lost_joints == (0, 1)
        driver.disable()


def test_in_the_degraded_mode_a_motor_reporting_an_error_is_lost_at_once_without_raising():
    cfg, channels = two_buses(**{"max_missed": 2, "max_late_fraction": 1.0})
    driver = build_driver(cfg)
    taps = [can.Bus(interface="virtual", channel=c) for c in channels]
    try:
        with driver:
            driver.enable()
            first, second = driver.emulators
            first.set_silent(1)
            with pytest.raises(DriverFault):
                for _ in range(3):
                    driver.write(hold((0.0, 0.0)))
            second.set_error(1, 2)
            driver.write(hold((0.0, 0.3)))  # the error comes back in this tick's reply
            assert driver.lost_joints == (0, 1)
            frames_of(taps)
            driver.write(hold((0.0, 0.3)))
            sent = frames_of(taps)
            driver.disable()
    finally:
        for tap in taps:
            tap.shutdown()
    damping = float(driver.damping_kd[1])
    assert sent[1][0][3:] == pack_command(0.0, 0.0, 0.0, damping, 0.0, "AK80-9")[3:]


def test_a_command_not_finite_after_a_fault_damps_every_motor_where_it_is():
    cfg, channels = two_buses(MAPPED, **{"max_missed": 2, "max_late_fraction": 1.0})
    driver = build_driver(cfg)
    taps = [can.Bus(interface="virtual", channel=c) for c in channels]
    state = JointState.zeros(2)
    try:
        with driver:
            driver.enable()
            for _ in range(300):
                driver.write(hold((0.3, 0.4)))
            driver.emulators[1].set_silent(1)
            with pytest.raises(DriverFault):
                for _ in range(3):
                    driver.write(hold((0.3, 0.4)))
            driver.emulators[1].set_silent(1, silent=False)
            driver.read(state)
            frames_of(taps)
            bad = hold((float("nan"), 0.4))
            driver.write(bad)  # no raise in the degraded mode
            sent = frames_of(taps)
            driver.disable()
    finally:
        for tap in taps:
            tap.shutdown()
    # Both motors: hold where the joint is, no stiffness, damping only (motor terms).
    models = ("AK10-9", "AK80-9")
    motor_q = [state.q[0], -2.0 * (state.q[1] - 0.1)]  # MAPPED: d -1, g 2, offset 0.1
    gains = [1.0, 0.25]
    for b in range(2):
        kd = float(driver.damping_kd[b]) * gains[b]
        assert sent[b] == [pack_command(motor_q[b], 0.0, 0.0, kd, 0.0, models[b])], b


def test_a_reply_queued_before_a_tick_is_a_late_reply_that_updates_the_state():
    cfg, channels = two_buses()
    driver = build_driver(cfg)
    node = can.Bus(interface="virtual", channel=channels[0])
    state = JointState.zeros(2)
    try:
        with driver:
            driver.enable()
            driver.write(hold((0.0, 0.0)))
            assert driver.late_replies == 0
            node.send(can.Message(arbitration_id=0, data=pack_reply(1, 0.7, 0.0, 0.0, "AK10-9"),
                                  is_extended_id=False))
            driver.write(hold((0.0, 0.0)))
            assert driver.late_replies == 1 and driver.missed_replies == 0
            for _ in range(2):
                node.send(can.Message(arbitration_id=0, data=pack_reply(
                    1, 0.7, 0.0, 0.0, "AK10-9"), is_extended_id=False))
            driver.write(hold((0.0, 0.0)))
            assert driver.late_replies == 3
            driver.read(state)
            driver.disable()
    finally:
        node.shutdown()
    assert abs(state.q[0]) < 0.01  # the tick's own reply, after the late ones, wins


# -- enable, disable and sending, named per bus ------------------------------------------------


def ids_3_and_5(**mit_can: object) -> tuple[object, list[str]]:
    cfg, channels = two_buses(**mit_can)
    return cfg.replace(**{"driver.mit_can.buses": [
        {"channel": channels[0], "motor_ids": [3]},
        {"channel": channels[1], "motor_ids": [5]}]}), channels


def test_enable_names_every_silent_motor_and_the_fault_carries_the_first():
    cfg, channels = ids_3_and_5(faults={"silent": [5], "bus": 2})
    with pytest.raises(DriverFault) as fault, build_driver(cfg) as driver:
        driver.enable()
    assert (fault.value.motor_id, fault.value.joint) == (5, 1)
    cfg, channels = ids_3_and_5(faults={"silent": [3, 5]})
    with pytest.raises(DriverFault) as fault, build_driver(cfg) as driver:
        driver.enable()
    assert str(fault.value) == (
        f"mit-can: motor 3 (id 0x003) on malc-emulator:{channels[0]}, motor 5 (id 0x005) on "
        f"malc-emulator:{channels[1]} does not answer")
    assert (fault.value.motor_id, fault.value.joint) == (3, 0)


def iiwa(**mit_can: object):
    from runtime.config import load_config

    tag = uuid.uuid4().hex[:8]
    cfg = load_config("iiwa-can-emulated")
    buses = [{"channel": f"iiwa-{b}-{tag}", "motor_ids": list(bus.motor_ids)}
             for b, bus in enumerate(cfg.driver.settings.buses)]
    changes = {"driver.mit_can.buses": buses, "safety.damping_kd": [
        1.0, 2.0, 3.0, 4.0, 0.5, 1.5, 2.5]}
    changes.update({f"driver.mit_can.{k}": v for k, v in mit_can.items()})
    return cfg.replace(**changes), [b["channel"] for b in buses]


def test_disable_sends_each_motor_its_own_damping_on_a_bus_of_several_motors():
    from drivers.can.mit import EXIT_MOTOR_MODE

    cfg, channels = iiwa()
    taps = [can.Bus(interface="virtual", channel=c) for c in channels]
    try:
        with build_driver(cfg) as driver:
            driver.enable()
            for t in taps:
                list(iter(lambda t=t: t.recv(0.0), None))
            driver.disable()
            seen = [[m for m in iter(lambda t=t: t.recv(0.0), None) if m.arbitration_id != 0]
                    for t in taps]
            ranges, kd = driver.ranges, driver.damping_kd * driver.mapping.gain  # motor terms
    finally:
        for tap in taps:
            tap.shutdown()
    start = 0
    for b, frames in enumerate(seen):
        ids = list(cfg.driver.settings.buses[b].motor_ids)
        damp = [(m, pack_command(0, 0, 0, float(kd[start + k]), 0, ranges[start + k]))
                for k, m in enumerate(ids)]
        exit_ = [(m, EXIT_MOTOR_MODE) for m in ids]
        zero = [(m, pack_command(0, 0, 0, 0, 0, ranges[start + k])) for k, m in enumerate(ids)]
        assert [(m.arbitration_id, bytes(m.data)) for m in frames] == damp + exit_ + zero, b
        start += len(ids)
    assert len({f for _, f in damp}) == 3  # each of the second bus's motors its own


@pytest.mark.parametrize(("bus", "joint"), [(0, 1), (1, 5)])
def test_enable_again_after_a_run_finds_a_motor_that_went_silent(bus, joint):
    # Motor id 2 of either bus: joint 1 (4 motors on bus 1) or joint 5 (3 on bus 2). Every
    # joint's answer is forgotten before each round, not only some joints' (the ticks before
    # left every joint answered).
    cfg, channels = iiwa()
    with build_driver(cfg) as driver:
        driver.enable()
        command = JointCommand(*(np.zeros(7) for _ in range(2)), np.full(7, 50.0),
                               np.full(7, 2.0), np.zeros(7))
        for _ in range(3):
            driver.write(command)
        driver.disable()
        driver.emulators[bus].set_silent(2)
        with pytest.raises(DriverFault) as fault:
            driver.enable()
    assert str(fault.value) == (
        f"mit-can: motor 2 (id 0x002) on malc-emulator:{channels[bus]} does not answer")
    assert fault.value.joint == joint


def test_a_frame_the_bus_cannot_send_is_a_fault_naming_the_motor_and_its_bus():
    cfg, channels = ids_3_and_5()
    with build_driver(cfg) as driver:
        driver.enable()
        driver.emulators[1].error = RuntimeError("gone")
        with pytest.raises(DriverFault) as fault:
            driver.write(hold((0.0, 0.0)))
        driver.emulators[1].error = None
        driver.disable()
    assert str(fault.value) == (
        f"mit-can: cannot send to motor 5 on malc-emulator:{channels[1]}: the motor emulator "
        "failed: RuntimeError('gone')")
    assert fault.value.motor_id == 5
    assert isinstance(fault.value.__cause__, can.CanOperationError)


def test_a_bus_whose_queue_stays_full_costs_a_send_at_most_ten_milliseconds():
    cfg, channels = ids_3_and_5()
    waits: list[float | None] = []

    def full(msg: can.Message, timeout: float | None = None) -> None:
        # python-can's contract: wait up to timeout (None: forever) for room, then raise.
        waits.append(timeout)
        time.sleep(2.0 if timeout is None else min(timeout, 2.0))
        raise can.CanOperationError("Transmit buffer full")

    with build_driver(cfg) as driver:
        driver.enable()
        bus = driver.can_buses[0]
        bus.send = full  # type: ignore[method-assign]
        start = time.monotonic()
        with pytest.raises(DriverFault, match=r"Transmit buffer full"):
            driver.write(hold((0.0, 0.0)))
        spent = time.monotonic() - start
        del bus.send
        driver.disable()
    assert waits == [0.01] and spent < 0.5


def test_disable_sends_every_round_even_when_one_fails_and_raises_that_rounds_fault():
    cfg, channels = ids_3_and_5()
    with build_driver(cfg) as driver:
        driver.enable()
        bus = driver.can_buses[1]
        real_send = bus.send
        sent: list[bytes] = []

        def first_fails(msg: can.Message, timeout: float | None = None) -> None:
            if not sent:
                sent.append(b"")
                raise can.CanOperationError("bus off")
            sent.append(bytes(msg.data))
            real_send(msg, timeout=timeout)

        bus.send = first_fails  # type: ignore[method-assign]
        with pytest.raises(DriverFault) as fault:
            driver.disable()
    from drivers.can.mit import EXIT_MOTOR_MODE

    assert str(fault.value) == (
        f"mit-can: cannot send to motor 5 on malc-emulator:{channels[1]}: bus off")
    assert sent[1:3] == [EXIT_MOTOR_MODE, pack_command(0, 0, 0, 0, 0, "AK80-9")]


def realtime_buses(delay: float, delay_us: int, bus: int = 0):
    """Two buses, real-time emulators, a fraction ``delay`` of replies ``delay_us`` late (on
    ``bus``, 0: both), a deadline of 100 ms (far beyond those delays, so a loaded host cannot
    make them late)."""
    cfg, channels = two_buses(**{
        "emulator_mode": "realtime", "reply_timeout_us": 100_000, "enable_timeout_ms": 1000,
        "max_late_fraction": 1.0, "command_timeout_ms": 0,
        "faults": {"delay": delay, "delay_us": delay_us, "seed": 3, "bus": bus}})
    return cfg.replace(**{"loop.clock": "realtime"}), channels


@contextlib.contextmanager
def counted_recvs(driver, waits: list[int] | None = None) -> Iterator[list[int]]:
    """Each of the driver's buses' ``recv`` calls while inside, counted per bus (and in
    ``waits``, those that may wait: a timeout other than 0)."""
    calls = [0] * len(driver.can_buses)

    def counting(b: int, real_recv):
        def counted(timeout: float | None = None) -> can.Message | None:
            calls[b] += 1
            if waits is not None and timeout != 0.0:
                waits[b] += 1
            return real_recv(timeout=timeout)
        return counted

    for b, bus in enumerate(driver.can_buses):
        bus.recv = counting(b, bus.recv)
    try:
        yield calls
    finally:
        for bus in driver.can_buses:
            del bus.recv


def test_a_tick_whose_replies_are_all_queued_takes_them_without_waiting_on_any_bus():
    # Lockstep: every reply is queued when the last command has gone out; the driver drains
    # both buses and is done, with no wait (a wait would cost up to POLL_S every tick).
    cfg, _ = two_buses()
    with build_driver(cfg) as driver:
        driver.enable()
        driver.write(hold((0.0, 0.0)))
        waits = [0, 0]
        with counted_recvs(driver, waits) as calls:
            driver.write(hold((0.0, 0.0)))
        assert min(calls) > 0 and waits == [0, 0] and driver.missed_replies == 0
        driver.disable()


def test_a_bus_whose_motors_all_answered_is_not_waited_on_while_another_is():
    # Real time, bus 2's replies 20 ms late (within the deadline): once bus 1's motor has
    # answered, the driver waits on bus 2 alone, not polling bus 1 again and again.
    cfg, _ = realtime_buses(1.0, 20_000, bus=2)
    with build_driver(cfg) as driver:
        driver.enable()
        time.sleep(0.05)
        driver.write(hold((0.0, 0.0)))  # takes in what enable left late
        with counted_recvs(driver) as calls:
            driver.write(hold((0.0, 0.0)))
        driver.disable()
    # Bus 1: drained before, its reply taken, drained after; bus 2 waited on in one recv (or a
    # few), not polled every 100 us for 20 ms.
    assert calls[0] <= 6 and calls[1] <= 8, calls


# -- the driver's own checks, message by message -----------------------------------------------


def arm2(lo=(-1.0, -2.0), hi=(1.0, 2.0), damping: tuple[float, ...] = ()):
    from drivers.base import ArmDescription, JointLimits

    limits = JointLimits(np.array(lo), np.array(hi), np.array([5.0, 5.0]),
                         np.array([10.0, 10.0]))
    return ArmDescription(("shoulder", "elbow"), limits, 0.001, damping=damping)


@pytest.mark.parametrize(("mit_can", "message"), [
    ({"motor_ids": [1, 2, 3]},
     "driver.mit_can.motor_ids: needs one entry per joint (2), got 3"),
    ({"models": ["AK80-9"]}, "driver.mit_can.models: needs one entry per joint (2), got 1"),
    ({"direction": [1]}, "driver.mit_can.direction: needs one entry per joint (2), got 1"),
    ({"zero_offset": [0.0, 0.0, 0.0]},
     "driver.mit_can.zero_offset: needs one entry per joint (2), got 3"),
    ({"gear_ratio": [2.0]}, "driver.mit_can.gear_ratio: needs one entry per joint (2), got 1"),
    ({"motor_ids": [4, 4]}, "driver.mit_can.motor_ids: must be unique on a bus, got [4, 4]"),
    ({"motor_ids": [0x102, 0x202]},
     "driver.mit_can.motor_ids: replies carry the id's low byte only; these collide"),
    ({"motor_ids": [1, 2], "host_id": 2}, "driver.mit_can.host_id: 2 is also a motor id"),
    ({"buses": [CanBusConfig("virtual", "a", 0, [1, 2]), CanBusConfig("virtual", "b", 0, [])]},
     "driver.mit_can.buses[1].motor_ids: a bus needs at least one motor"),
    ({"buses": [CanBusConfig("virtual", "a", 0, [1]), CanBusConfig("virtual", "b", 0, [7])],
      "host_id": 7}, "driver.mit_can.host_id: 7 is also a motor id"),
])
def test_the_drivers_settings_are_checked_one_line_each(mit_can, message):
    from drivers.can.driver import MitCanDriver

    settings = MitCanConfig(**{"models": ["AK80-9", "AK80-9"], **mit_can})
    with pytest.raises(ConfigError) as error:
        MitCanDriver(arm2(), settings)
    assert str(error.value) == message


def test_a_joints_limits_through_its_gear_must_fit_its_motors_position_field():
    from drivers.can.driver import MitCanDriver

    # AK80-9 carries [-12.5, 12.5] rad; elbow at gear 5, offset 0.5, reversed: limits -2 and 2
    # are motor -12.5 and 7.5: exactly at the end, which fits.
    fits = MitCanConfig(models=["AK80-9", "AK80-9"], gear_ratio=[1.0, 5.0],
                        zero_offset=[0.0, 0.5], direction=[1, -1])
    MitCanDriver(arm2(), fits)
    # and the lower end exactly at the field's end: direction +1, limit -2 is motor -12.5
    MitCanDriver(arm2(), MitCanConfig(models=["AK80-9", "AK80-9"], gear_ratio=[1.0, 5.0],
                                      zero_offset=[0.0, 0.5]))
    with pytest.raises(ConfigError) as error:
        MitCanDriver(arm2(lo=(-1.0, -2.02)), fits)  # 0.02 rad more, at the joint
    assert str(error.value) == (
        "driver.mit_can.gear_ratio[1]: joint elbow's limits [-2.02, 2] rad are [-7.5, 12.6] "
        "rad at motor AK80-9, whose position field carries [-12.5, 12.5]")
    with pytest.raises(ConfigError, match=r"^driver.mit_can.gear_ratio\[1\]: joint elbow's "
                                          r"limits \[-2, 3.1\] rad are \[-13, 12.5\] rad"):
        MitCanDriver(arm2(hi=(1.0, 3.1)), fits)
    # the first joint is checked as well, whatever the second
    with pytest.raises(ConfigError, match=r"^driver.mit_can.gear_ratio\[0\]: joint shoulder's"):
        MitCanDriver(arm2(lo=(-7.0, -2.0)), MitCanConfig(
            models=["AK80-9", "AK80-9"], gear_ratio=[2.0, 1.0]))
    # without a mapping the limits are the controller's business: nothing is refused here
    MitCanDriver(arm2(lo=(-20.0, -20.0), hi=(20.0, 20.0)), MitCanConfig(
        models=["AK80-9", "AK80-9"]))


def test_damping_is_one_positive_value_per_joint_capped_at_what_the_motor_can_send():
    from drivers.can.driver import MitCanDriver
    from drivers.can.mit import resolve_model

    settings = MitCanConfig(models=["AK80-9", "AK80-9"], gear_ratio=[1.0, 2.0])
    driver = MitCanDriver(arm2(damping=(2.0, 1000.0)), settings)
    kd_max = resolve_model("AK80-9").kd_max
    assert driver.damping_kd.tolist() == [2.0, kd_max * 4]  # joint terms: the motor's * g^2
    default = MitCanDriver(arm2(), settings)
    assert default.damping_kd.tolist() == [1.0, 1.0]
    for bad in ((1.0,), (1.0, 0.0), (1.0, -1.0), (1.0, 1.0, 1.0)):
        with pytest.raises(ConfigError) as error:
            MitCanDriver(arm2(damping=bad), settings)
        assert str(error.value) == "mit-can: damping_kd needs one value > 0 per joint"


def test_a_reply_that_came_in_time_is_not_missed_when_the_host_read_it_late():
    # A stall of this process (not of the bus): the wait for the reply returns only after the
    # deadline, empty-handed, though the reply has been queued since before it. It was in time.
    from runtime.config import load_config

    for cfg in (load_config("can-emulated").replace(**{  # one bus, and each of two
                "driver.mit_can.channel": f"stall-{uuid.uuid4().hex[:8]}"}), two_buses()[0]):
        reads_late(cfg)


def reads_late(cfg) -> None:
    with build_driver(cfg) as driver:
        driver.enable()
        bus = driver.can_buses[-1]
        real_recv = bus.recv

        def stalled(timeout: float | None = None) -> can.Message | None:
            if timeout:
                time.sleep(timeout + 0.002)
                return None
            return real_recv(timeout=timeout)

        bus.recv = stalled  # type: ignore[method-assign]
        driver.write(hold((0.0, 0.0)))
        del bus.recv
        assert driver.missed_replies == 0 and driver.late_replies == 0
        driver.disable()


class FilteringVirtualBus(can.interfaces.virtual.VirtualBus):
    """python-can's virtual bus, as a bus that filters natively (socketcan's kernel filters)
    would present itself: it has its own ``_apply_filters``; python-can applies the filters."""

    applied: list[object] = []
    bitrates: list[object] = []

    def __init__(self, channel=None, **kwargs) -> None:  # type: ignore[no-untyped-def]
        FilteringVirtualBus.bitrates.append(kwargs.get("bitrate"))
        super().__init__(channel=channel, **kwargs)

    def _apply_filters(self, filters) -> None:  # type: ignore[no-untyped-def]
        FilteringVirtualBus.applied.append(filters)


def register_filtering_bus(monkeypatch) -> None:
    """python-can opens ``FilteringVirtualBus`` as interface ``malc-test-filtering``."""
    monkeypatch.setitem(can.interfaces.BACKENDS, "malc-test-filtering",
                        (__name__, "FilteringVirtualBus"))
    monkeypatch.setattr(can.util, "VALID_INTERFACES",
                        can.util.VALID_INTERFACES | {"malc-test-filtering"})


def test_a_bus_that_filters_natively_is_asked_for_the_replies_only(monkeypatch):
    from drivers.can.emulator import MotorEmulator, RotorPlant
    from runtime.config import load_config

    register_filtering_bus(monkeypatch)
    FilteringVirtualBus.applied = []
    name = f"filtering-{uuid.uuid4().hex[:8]}"
    cfg = load_config("can-emulated").replace(**{
        "driver.mit_can.emulator": False, "driver.mit_can.interface": "malc-test-filtering",
        "driver.mit_can.channel": name, "driver.mit_can.host_id": 0x20,
        "driver.mit_can.reply_timeout_us": 100_000, "driver.mit_can.enable_timeout_ms": 5_000,
        "driver.mit_can.max_missed": 1000, "driver.mit_can.max_late_fraction": 1.0})
    motors = MotorEmulator(can.Bus(interface="virtual", channel=name), [1, 2],
                           ["AK10-9", "AK80-9"], RotorPlant(2, 0.001), host_id=0x20).start()
    node = can.Bus(interface="virtual", channel=name)
    try:
        with build_driver(cfg) as driver:
            # (python-can's own constructor applies "no filters" first)
            assert [f for f in FilteringVirtualBus.applied if f is not None] == [
                [{"can_id": 0x20, "can_mask": 0x7FF, "extended": False}]]
            driver.enable()
            node.send(can.Message(arbitration_id=0x321, data=bytes(8), is_extended_id=False))
            driver.write(hold((0.0, 0.0)))
            # The other node's frame never reached the driver; the replies did.
            assert driver.foreign_frames == 0 and driver.missed_replies == 0
            driver.disable()
    finally:
        node.shutdown()
        motors.stop()


def test_a_bus_that_cannot_be_closed_is_named_and_the_other_buses_are_closed_all_the_same():
    cfg, channels = two_buses()
    driver = build_driver(cfg)
    driver.open()
    first, second = driver.can_buses
    emulators = driver.emulators
    real_shutdown = first.shutdown

    def fails() -> None:
        raise can.CanOperationError("interface gone")

    first.shutdown = fails  # type: ignore[method-assign]
    try:
        with pytest.raises(DriverFault) as fault:
            driver.close()
        assert str(fault.value) == (
            f"mit-can: cannot close CAN bus malc-emulator:{channels[0]}: interface gone")
        assert driver.can_buses == (None, None)
        assert not emulators[1].alive  # the second bus was shut down, its emulator stopped
    finally:
        real_shutdown()


def test_open_bus_hands_python_can_the_bit_rate(monkeypatch):
    register_filtering_bus(monkeypatch)
    FilteringVirtualBus.bitrates = []
    bus = open_bus(CanBusConfig("malc-test-filtering", "rate", 500_000, [1]))
    bus.shutdown()
    assert FilteringVirtualBus.bitrates == [500_000]


# -- waiting for replies in real time ------------------------------------------------------------


def write_stalled(driver, stall_s: float) -> None:
    """One tick whose every wait on the first bus returns empty only after ``stall_s`` (a stall
    of this process, not of the bus); reads without waiting are the bus's own."""
    bus = driver.can_buses[0]
    real_recv = bus.recv

    def stalled(timeout: float | None = None) -> can.Message | None:
        if timeout:
            time.sleep(stall_s)
            return None
        return real_recv(timeout=timeout)

    bus.recv = stalled
    try:
        driver.write(hold((0.0, 0.0)))
    finally:
        del bus.recv


def test_replies_in_time_on_two_buses_are_taken_though_the_host_woke_after_the_deadline():
    # Both buses' replies come 5 ms after the commands; the host's wait on the first bus
    # returns only after the deadline (a stall of this process). The replies queued by then
    # were stamped in time: taken, neither missed nor late.
    cfg, _ = realtime_buses(1.0, 5_000)
    with build_driver(cfg) as driver:
        driver.enable()
        time.sleep(0.02)
        driver.write(hold((0.0, 0.0)))  # takes in what enable left
        missed, late = driver.missed_replies, driver.late_replies
        write_stalled(driver, 0.15)  # past the 100 ms deadline
        assert (driver.missed_replies, driver.late_replies) == (missed, late)
        driver.disable()


def test_replies_that_came_after_the_deadline_and_were_read_late_are_late_not_in_time():
    # Every reply 120 ms after its command, the deadline 100 ms: each tick misses both and
    # the next tick takes them in as late (before it sends). Then a tick whose wait returns
    # only at 300 ms (a stall of this process): its own replies, queued by then but stamped
    # after the deadline, are late too, not in time: both missed, four late.
    cfg, _ = realtime_buses(1.0, 120_000)
    with build_driver(cfg) as driver:
        driver.enable()
        time.sleep(0.3)
        driver.write(hold((0.0, 0.0)))
        time.sleep(0.3)  # that tick's replies are in by now
        missed, late = driver.missed_replies, driver.late_replies
        write_stalled(driver, 0.3)
        assert (driver.missed_replies - missed, driver.late_replies - late) == (2, 4)
        driver.disable()


def test_on_one_bus_every_motors_reply_is_waited_for_not_only_the_first():
    # One bus, two motors, half the replies 5 ms late (seeded): in a tick where one motor's
    # reply is at once and the other's late, the driver waits for the late one too.
    from runtime.config import load_config

    cfg = load_config("can-emulated").replace(**{
        "driver.mit_can.channel": f"wait-{uuid.uuid4().hex[:8]}",
        "driver.mit_can.emulator_mode": "realtime", "loop.clock": "realtime",
        "driver.mit_can.reply_timeout_us": 100_000, "driver.mit_can.enable_timeout_ms": 1000,
        "driver.mit_can.max_late_fraction": 1.0, "driver.mit_can.command_timeout_ms": 0,
        "driver.mit_can.faults": {"delay": 0.5, "delay_us": 5_000, "seed": 3},
        "arm.plane": "horizontal"})
    with build_driver(cfg) as driver:
        driver.enable()
        time.sleep(0.02)
        driver.write(hold((0.0, 0.0)))
        missed, late = driver.missed_replies, driver.late_replies
        delayed = driver.emulator.stats.delayed
        for _ in range(20):
            driver.write(hold((0.0, 0.0)))
        delayed = driver.emulator.stats.delayed - delayed
        assert 0 < delayed < 40  # some replies at once, some late, in the same ticks
        assert (driver.missed_replies, driver.late_replies) == (missed, late)
        driver.disable()


def test_buses_that_all_wait_are_polled_with_a_short_wait_not_spun_on():
    # Every reply 50 ms late on both buses: while both wait, the driver drains each without
    # blocking, then waits POLL_S on the first; the second bus is asked once per such round,
    # so at most 50 ms / POLL_S times (500), where a loop without the wait asks thousands of
    # times and holds a core.
    from drivers.can.driver import POLL_S

    cfg, _ = realtime_buses(1.0, 50_000)
    with build_driver(cfg) as driver:
        driver.enable()
        time.sleep(0.06)
        driver.write(hold((0.0, 0.0)))  # takes in what enable left late
        missed = driver.missed_replies
        with counted_recvs(driver) as calls:
            start = time.monotonic()
            driver.write(hold((0.0, 0.0)))
            waited = time.monotonic() - start
        assert driver.missed_replies == missed and waited >= 0.045
        driver.disable()
    assert calls[1] <= waited / POLL_S + 10, (calls, waited)


# -- buses with a file descriptor: waiting on them together (select) ----------------------------


class SelectableEmulatorBus(EmulatorBus):
    """The emulator bus with a file descriptor, as socketcan has: ``fileno`` is the read end
    of a pipe nothing writes to (never readable), or of one already closed (``BAD``)."""

    BAD: set[str] = set()

    def __init__(self, channel=None, **kwargs) -> None:  # type: ignore[no-untyped-def]
        import os

        super().__init__(channel=channel, **kwargs)
        self._read_end, self._write_end = os.pipe()
        if str(channel) in SelectableEmulatorBus.BAD:
            os.close(self._read_end)

    def fileno(self) -> int:
        return self._read_end

    def shutdown(self) -> None:
        import os

        for fd in (self._read_end, self._write_end):
            try:
                os.close(fd)
            except OSError:
                pass
        super().shutdown()


def selectable_buses(monkeypatch, bad: bool = False):
    """Two buses of one motor each, each bus a ``SelectableEmulatorBus`` with its own emulator
    (python-can opens them as interface ``malc-test-selectable``); the config, the channels."""
    from drivers.can.emulator import MotorEmulator, RotorPlant
    from drivers.can.emulator.bus import serve

    monkeypatch.setitem(can.interfaces.BACKENDS, "malc-test-selectable",
                        (__name__, "SelectableEmulatorBus"))
    monkeypatch.setattr(can.util, "VALID_INTERFACES",
                        can.util.VALID_INTERFACES | {"malc-test-selectable"})
    cfg, channels = two_buses(**{"emulator": False, "max_missed": 1000,
                                 "max_late_fraction": 1.0})
    for channel in channels:
        serve(channel, lambda: MotorEmulator(None, [1], ["AK10-9"], RotorPlant(1, 0.001)))
    SelectableEmulatorBus.BAD = set(channels) if bad else set()
    return cfg.replace(**{"driver.mit_can.buses": [
        {"interface": "malc-test-selectable", "channel": c, "motor_ids": [1]}
        for c in channels]}), channels


def test_buses_with_descriptors_are_waited_on_together_until_the_deadline(monkeypatch):
    # Both motors silent: nothing to drain, so the driver waits on both descriptors at once,
    # and no longer than the tick's deadline (600 us): both replies missed, the tick over.
    cfg, _ = selectable_buses(monkeypatch)
    with build_driver(cfg) as driver:
        driver.enable()
        for bus in driver.can_buses:
            bus.emulator.set_silent(1)
        missed = driver.missed_replies
        start = time.monotonic()
        driver.write(hold((0.0, 0.0)))
        took = time.monotonic() - start
        assert driver.missed_replies == missed + 2
        assert 0.0006 <= took < 0.5
        for bus in driver.can_buses:
            bus.emulator.set_silent(1, silent=False)
        driver.disable()


def test_a_descriptor_select_cannot_wait_on_is_a_fault_naming_the_buses(monkeypatch):
    # (The motors are silent so that enable's first round waits on the descriptors.)
    cfg, channels = selectable_buses(monkeypatch, bad=True)
    with pytest.raises(DriverFault) as fault, build_driver(cfg) as driver:
        for bus in driver.can_buses:
            bus.emulator.set_silent(1)
        driver.enable()
    where = ", ".join(f"malc-test-selectable:{c}" for c in channels)
    assert str(fault.value) == f"mit-can: cannot wait on {where}: [Errno 9] Bad file descriptor"
