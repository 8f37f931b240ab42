"""The mit-can driver on several buses (``drivers.can.driver``), as a specification: how each
bus is named and resolved, what the driver says about its buses, and what it counts and does
per bus when replies go missing, come late, or other nodes talk.

Real parts: python-can's configuration loader, python-can ``virtual`` buses (taps and injected
traffic), the emulator bus (``malc-emulator``) with one arm behind both buses.
"""

from __future__ import annotations

import can
import pytest

from drivers.base import JointState
from drivers.can.config import CanBusConfig, MitCanConfig
from drivers.can.driver import open_bus, python_can_config, resolve_bus, with_bus_override
from drivers.can.emulator_bus import EmulatorBus
from drivers.can.framelog import FrameLog, RecordingBus
from drivers.can.mit import pack_command, pack_reply
from drivers.errors import BadInput, ConfigError, DriverFault
from runtime.hardware import build_driver
from tests.test_can_buses import MAPPED, hold, two_buses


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
    assert caps.reason == "the protocol cannot send it"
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
            assert driver.missed_replies == 0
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
