"""Hardware in the loop: the mit-can driver against the motor emulator on python-can's virtual bus.

Every test uses its own channel name, so buses of different tests never meet.
"""

from __future__ import annotations

import time
import uuid

import can
import numpy as np
import pytest

from drivers import get_driver
from drivers.base import JointCommand, JointState
from drivers.can.driver import MitCanDriver
from drivers.can.mit import EXIT_MOTOR_MODE, pack_command, pack_reply
from runtime.config import RunConfig, load_config
from runtime.control.hardware import build_driver
from runtime.errors import EXIT_SAFETY, ConfigError, DriverFault


def config(**changes: object) -> RunConfig:
    base = load_config("can-emulated")
    return base.replace(**{"driver.mit_can.channel": f"test-drv-{uuid.uuid4().hex}", **changes})


def hold(kp: tuple[float, float] = (100.0, 40.0), tau: tuple[float, float] = (0.0, 0.0)):
    return JointCommand(np.zeros(2), np.zeros(2), np.array(kp), np.array([5.0, 2.0]), np.array(tau))


def swing(ticks: int) -> list[JointCommand]:
    """A smooth 1 Hz swing of both joints with stiff-ish gains (a tick's commands)."""
    t = np.arange(ticks) * 1e-3
    out = []
    for ti in t:
        q = 0.3 * np.sin(2 * np.pi * ti) * np.ones(2)
        qd = 0.6 * np.pi * np.cos(2 * np.pi * ti) * np.ones(2)
        out.append(
            JointCommand(
                q, qd, np.array([150.0, 60.0]), np.array([5.0, 2.0]), np.array([20.0, 5.0])
            )
        )
    return out


def play(driver: MitCanDriver, commands: list[JointCommand]) -> tuple[np.ndarray, list[int]]:
    """Read then write each tick, as the loop does; the positions read and misses per tick."""
    state = JointState.zeros(driver.joints)
    q = np.zeros((len(commands), driver.joints))
    missed = []
    for i, cmd in enumerate(commands):
        driver.read(state)
        q[i] = state.q
        before = driver.missed_replies
        driver.write(cmd)
        missed.append(driver.missed_replies - before)
    return q, missed


def test_registered_and_rejects_what_the_protocol_cannot_send() -> None:
    assert get_driver("mit-can") is MitCanDriver
    with pytest.raises(ConfigError, match=r"learning\.kd\[0\]: 30 exceeds .* AK10-9 \(0\.\.5\)"):
        build_driver(load_config("default").replace(**{"driver.name": "mit-can"}))
    with pytest.raises(ConfigError, match="unknown motor model"):
        build_driver(config(**{"driver.mit_can.models": ["AK10-9", "AK99"]}))
    with pytest.raises(ConfigError, match="must be unique"):
        build_driver(config(**{"driver.mit_can.motor_ids": [3, 3]}))
    with pytest.raises(ConfigError, match="needs loop.clock = 'realtime'"):
        build_driver(config(**{"driver.mit_can.emulator_mode": "realtime"}))
    with pytest.raises(ConfigError, match=r"arm\.limits\.torque\[1\]"):
        build_driver(config(**{"arm.limits.torque": [60.0, 20.0]}))


def test_enable_holds_and_disable_leaves_every_motor_safe() -> None:
    driver = build_driver(config())
    with driver:
        emulator = driver.emulator
        assert emulator is not None and emulator.alive
        driver.enable()
        assert all(emulator.in_motor_mode(m) for m in (1, 2))
        q, missed = play(driver, [hold(tau=(19.6, 4.9))] * 300)
        state = driver.read(JointState.zeros(2))
    assert not emulator.alive  # close stops the in-process emulator
    for m, model in ((1, "AK10-9"), (2, "AK80-9")):
        assert not emulator.in_motor_mode(m)
        # Zero packs to a few counts off zero (drivers.can.mit): one count is the tolerance.
        assert emulator.command_of(m) == pytest.approx((0.0,) * 5, abs=0.04)
        # Out of motor mode, and the command it remembers for the next enable is zero.
        assert emulator.last_frame[m] == pack_command(0, 0, 0, 0, 0, model)
    assert sum(missed) == 0 and driver.missed_replies == 0
    # Gravity fed forward (level arm): the hold stays within a few mrad of 0 ...
    assert np.abs(q[-50:]).max() < 0.02
    # ... and the reported torque is the motor's (about the gravity torque at rest).
    assert state.tau[0] == pytest.approx(19.6, abs=1.5)


def run_swing(ticks: int, **faults: float) -> tuple[np.ndarray, list[int], MitCanDriver]:
    changes = {f"driver.mit_can.faults.{k}": v for k, v in faults.items()}
    driver = build_driver(config(**changes))
    with driver:
        driver.enable()
        q, missed = play(driver, swing(ticks))
    return q, missed, driver


def test_dropped_replies_are_counted_and_tracking_holds() -> None:
    q_ok, _, clean = run_swing(1500)
    q_drop, per_tick, driver = run_swing(1500, drop=0.05)
    assert clean.missed_replies == 0
    # Two motors, 1500 ticks, 5 %: about 150 missed replies (seeded, so exactly reproducible).
    assert 100 <= driver.missed_replies <= 200 and sum(per_tick) == driver.missed_replies
    # The motors close their loop themselves, so the arm moves exactly as without faults; a
    # missed reply leaves the previous reading in place (read at tick i: the reply to i - 1).
    fresh = q_drop[1:] == q_ok[1:]
    kept = q_drop[1:] == q_drop[:-1]
    assert np.all(fresh | kept)
    assert (~fresh).any(axis=1).sum() >= 0.8 * driver.missed_replies / 2
    q_again, _, _ = run_swing(1500, drop=0.05)
    np.testing.assert_array_equal(q_again, q_drop)  # lockstep: deterministic


def test_delayed_replies_arrive_a_tick_late_and_the_newest_wins() -> None:
    q_ok, _, _ = run_swing(600)
    q_late, _, driver = run_swing(600, delay=0.1)
    assert driver.emulator is None  # closed with the driver
    assert 0 < driver.missed_replies < 0.1 * 2 * 600
    # A reading is this tick's, or one tick old (the delayed reply), or the one kept before.
    ok = (q_late[2:] == q_ok[2:]) | (q_late[2:] == q_ok[1:-1]) | (q_late[2:] == q_late[1:-1])
    assert np.all(ok)
    assert np.abs(q_late - q_ok).max() < 0.01


def test_silent_motor_at_enable_names_it_and_leaves_the_arm_safe() -> None:
    driver = build_driver(config(**{"driver.mit_can.faults.silent": [2]}))
    with driver:
        emulator = driver.emulator
        with pytest.raises(DriverFault, match=r"motor 2 \(id 0x002\) .* does not answer") as err:
            driver.enable()
        assert err.value.exit_code == EXIT_SAFETY
        for m, model in ((1, "AK10-9"), (2, "AK80-9")):
            assert not emulator.in_motor_mode(m)
            assert emulator.last_frame[m] == pack_command(0, 0, 0, 0, 0, model)
            assert emulator.command_of(m) == pytest.approx((0.0,) * 5, abs=0.04)


def frames_to(listener: can.BusABC, motor_ids: tuple[int, ...]) -> dict[int, list[bytes]]:
    """Every frame the listener received since the last call, per motor id, in order."""
    out: dict[int, list[bytes]] = {m: [] for m in motor_ids}
    while (msg := listener.recv(timeout=0.0)) is not None:
        if msg.arbitration_id in out:
            out[msg.arbitration_id].append(bytes(msg.data))
    return out


def test_disable_damps_every_motor_before_leaving_motor_mode() -> None:
    """The frames of a disable, byte for byte: damping, exit motor mode, zero command."""
    cfg = config()
    driver = build_driver(cfg)
    listener = can.Bus(interface="virtual", channel=cfg.driver.settings.channel)
    try:
        with driver:
            driver.enable()
            play(driver, [hold()] * 20)
            seen = frames_to(listener, (1, 2))
            driver.disable()
            after = frames_to(listener, (1, 2))
    finally:
        listener.shutdown()
    kd = cfg.safety.damping_kd
    for (m, model), k in zip(((1, "AK10-9"), (2, "AK80-9")), kd, strict=True):
        assert seen[m]  # the listener hears the bus
        assert after[m] == [pack_command(0, 0, 0, k, 0, model), EXIT_MOTOR_MODE,
                          pack_command(0, 0, 0, 0, 0, model)]


def test_error_code_aborts_with_its_reason_and_the_healthy_motor_stays_commanded() -> None:
    changes = {"driver.mit_can.faults.error_motor": 2, "driver.mit_can.faults.error_after": 40}
    cfg = config(**changes)
    driver = build_driver(cfg)
    with driver:
        emulator = driver.emulator
        driver.enable()
        with pytest.raises(DriverFault, match=r"motor 2 on malc-emulator:\S+: over-current"):
            play(driver, [hold()] * 100)
        assert emulator.stats.ticks < 50
        assert driver.fault == f"mit-can: motor 2 on {driver.bus_name}: over-current"
        assert driver.lost_joints == (1,)
        # The faulted controller let its motor go; the healthy one stays in motor mode and
        # takes the commands a brake sends (later writes do not raise the same fault again).
        assert emulator.in_motor_mode(1) and not emulator.in_motor_mode(2)
        driver.write(hold(kp=(77.0, 40.0)))
        assert emulator.command_of(1)[2] == pytest.approx(77.0, abs=0.2)
        driver.disable()
        assert not emulator.in_motor_mode(1) and not emulator.in_motor_mode(2)


def test_watchdog_on_consecutive_missed_replies_damps_the_silent_motor() -> None:
    cfg = config(**{"driver.mit_can.max_missed": 3})
    driver = build_driver(cfg)
    with driver:
        emulator = driver.emulator
        driver.enable()
        play(driver, [hold()] * 20)
        emulator.set_silent(1)
        for _ in range(3):
            driver.write(hold())
        assert driver.missed_replies == 3
        with pytest.raises(DriverFault, match=r"motor 1 on malc-emulator:\S+: 4 consecutive"):
            driver.write(hold())
        assert driver.lost_joints == (0,)
        driver.write(hold())
        # A silent motor may still hear commands: it gets damping, kp = 0, kd > 0, while the
        # healthy one keeps the command written.
        p, v, kp, kd, t = emulator.command_of(1)
        assert kp == 0.0 and v == pytest.approx(0.0, abs=0.02) and t == pytest.approx(0, abs=0.02)
        assert kd == pytest.approx(cfg.safety.damping_kd[0], abs=0.01)
        assert emulator.command_of(2)[2] == pytest.approx(40.0, abs=0.2)
        assert emulator.in_motor_mode(1) and emulator.in_motor_mode(2)
        driver.disable()
        assert not emulator.in_motor_mode(1) and not emulator.in_motor_mode(2)


def test_too_many_late_replies_abort_with_the_reason() -> None:
    """Half of the replies a tick late: the watchdog never fires, the stale share does."""
    cfg = config(**{"driver.mit_can.faults.delay": 0.5, "driver.mit_can.late_window": 200})
    driver = build_driver(cfg)
    with driver:
        driver.enable()
        with pytest.raises(DriverFault, match=r"missed their deadline .*max_late_fraction = 0.2"):
            play(driver, [hold()] * 400)
        assert driver.lost_joints == ()  # every motor still answers: all are braked normally
    # 5 % lost replies stay within the bound (the drop test above converges with them).
    q, missed, quiet = run_swing(1500, drop=0.05)
    assert quiet.fault is None


def test_malformed_frames_are_ignored_and_counted() -> None:
    cfg = config()
    driver = build_driver(cfg)
    injector = can.Bus(interface="virtual", channel=cfg.driver.settings.channel)
    try:
        with driver:
            driver.enable()
            play(driver, [hold()] * 10)
            state = driver.read(JointState.zeros(2)).q.copy()
            bad = [b"\x01\x02\x03", b"\x01" * 7, pack_reply(9, 5.0, 0, 0, "AK80-9")]
            for data in bad:
                injector.send(can.Message(arbitration_id=0, data=data, is_extended_id=False))
            # Another node's traffic on another identifier is not ours to count.
            injector.send(can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False))
            play(driver, [hold()] * 10)
            assert driver.malformed_frames == 3
            assert driver.foreign_frames == 1
            assert driver.missed_replies == 0
            assert np.abs(driver.read(JointState.zeros(2)).q - state).max() < 0.01
    finally:
        injector.shutdown()


def test_position_is_unwrapped_across_the_range_ends() -> None:
    driver = build_driver(config(**{"arm.plane": "horizontal"}))
    with driver:
        emulator = driver.emulator
        emulator.set_state([12.2, 0.0])
        driver.enable()
        spin = JointCommand(
            np.zeros(2), np.array([4.0, 0.0]), np.zeros(2), np.array([5.0, 2.0]), np.zeros(2)
        )
        q, _ = play(driver, [spin] * 600)
        plant_q = emulator.plant_state()[0]
    assert plant_q[0] > 12.9  # past the +12.5 rad end of the position range
    assert np.all(np.diff(q[:, 0]) > -1e-3)  # no jump of -25 rad
    assert q[-1, 0] == pytest.approx(plant_q[0], abs=0.01)


def test_realtime_emulator_at_1khz() -> None:
    """The driver against the emulator on its own real-time clock at 1 kHz.

    Only what a loaded, shared 2-core host cannot break is asserted: every command answered
    within a generous deadline (100 ms), the plant advancing on the emulator's clock while the
    driver is silent and never faster than the wall clock, the arm held. How many replies come
    inside an 800 us tick is a measurement of the host: ``malc bench`` reports it (``can``:
    ``missed_fraction``, ``late_replies``, round trip percentiles).
    """
    changes = {
        "driver.mit_can.emulator_mode": "realtime",
        "loop.clock": "realtime",
        "driver.mit_can.reply_timeout_us": 100_000,
        "driver.mit_can.enable_timeout_ms": 5_000,
        # A host stall longer than the firmware's command timeout must not drop the arm here
        # (the timeout has its own test in test_can_emulator.py).
        "driver.mit_can.command_timeout_ms": 0,
        "driver.mit_can.max_missed": 1000,
    }
    driver = build_driver(config(**changes))
    with driver:
        driver.enable()
        emulator = driver.emulator
        state = JointState.zeros(2)
        period = 0.001
        start, ticks_at_start = time.monotonic(), emulator.stats.ticks
        for _ in range(300):
            time.sleep(period)  # sleep, not spin: the emulator thread needs the GIL
            driver.read(state)
            driver.write(hold(tau=(19.6, 4.9)))
        assert driver.missed_replies == 0 and driver.late_replies == 0
        # Silent for 50 ms: the motors go on holding the last command on their own clock.
        silent_from = emulator.stats.ticks
        time.sleep(0.05)
        assert emulator.stats.ticks > silent_from
        driver.write(hold(tau=(19.6, 4.9)))
        elapsed = time.monotonic() - start
        ticks = emulator.stats.ticks - ticks_at_start
        assert 0 < ticks <= elapsed / period + 1  # a load slows the clock, never speeds it
        driver.read(state)
        assert np.abs(state.q).max() < 0.05


def test_socketcan_vcan_when_available() -> None:
    try:
        probe = can.Bus(interface="socketcan", channel="vcan0")
    except (OSError, can.CanError, ImportError):
        pytest.skip("no socketcan vcan0 on this host")
    probe.shutdown()
    driver = build_driver(
        config(**{"driver.mit_can.interface": "socketcan", "driver.mit_can.channel": "vcan0"})
    )
    with driver:
        driver.enable()
        play(driver, [hold()] * 50)
        assert driver.missed_replies == 0


def test_bus_budget_matches_protocol() -> None:
    from runtime.bench.can_path import bus_load, max_rate_hz

    # drivers/can/PROTOCOL.md: one motor 222-270 us per tick; three at 1 kHz are 81 % at worst.
    assert bus_load(1, 1000.0) == pytest.approx((0.222, 0.270))
    assert bus_load(3, 1000.0)[1] == pytest.approx(0.81)
    assert [round(max_rate_hz(n), -1) for n in (1, 2, 3)] == [3700.0, 1850.0, 1230.0]


def test_bench_can_reports_the_real_time_path() -> None:
    from runtime.bench.can_path import bench_can

    result = bench_can(2, 0.3)
    assert result["ticks"] == 300 and result["motors"] == 2
    assert 0 < result["round_trip_us"]["p50"] <= result["round_trip_us"]["max"]
    # The emulator answers in tens of us (drivers/FACTS.md), the deadline is 600 us: most
    # replies are in time even on a loaded host, and the share is the count's.
    assert result["missed_fraction"] < 0.5, result
    assert result["missed_fraction"] == round(result["missed_replies"] / 600, 5)
    assert result["late_replies"] <= result["missed_replies"]
    assert result["bus_load_1mbit"] == {"min": 0.444, "max": 0.54}
    assert result["fits_one_bus"] and result["buses_needed"] == 1
    six = bench_can(6, 0.1)
    assert not six["fits_one_bus"] and six["buses_needed"] == 2


def test_bench_can_measures_a_path_too_slow_for_its_rate_instead_of_aborting() -> None:
    """At 20 kHz (30 us to answer, about the emulator thread's fastest round trip) most replies
    miss their tick: the bench reports the share, where a run's driver would abort on it
    (max_late_fraction)."""
    from runtime.bench.can_path import bench_can

    result = bench_can(6, 0.05, rate_hz=20_000.0)
    assert result["ticks"] == 1000
    assert result["missed_fraction"] > 0.2 and result["missed_replies"] > 0.2 * 6 * 1000
