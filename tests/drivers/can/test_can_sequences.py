"""Wire scripts of the mit-can driver against the motor emulator, byte for byte (canopen's style).

A tap, a plain python-can bus on the same ``virtual`` channel, sees every frame the driver sends
and every reply the emulator sends. The tap is opened before the driver: python-can's virtual
bus hands a frame to the channel's queues in the order they were opened, so the tap always gets
a frame before its addressee can react to it, and the tap's order is the bus's causal order.

The scripts are the protocol's rules for a motor that remembers its last command
(drivers/can/PROTOCOL.md, "Traps") and the driver's stop rule (drivers/can/driver.py): a zero
command, then ENTER_MOTOR_MODE, then a zero command on enable; a damping command (kp = 0,
kd > 0), then EXIT_MOTOR_MODE, then a zero command on disable, after a fault too; after a fault,
damping every tick to the motors the driver lost and the commands written (the brake) to the
others, nothing else; every round answered before the next goes out. Then the two facts a
driver's bookkeeping rests on: when a delayed reply arrives together with the fresh one, the
fresh one is the state; and missed replies are counted per trial.
"""

from __future__ import annotations

import dataclasses
import uuid
from collections.abc import Iterator
from contextlib import contextmanager

import can
import numpy as np
import pytest

from drivers.base import JointCommand, JointState
from drivers.can.config import MitCanConfig
from drivers.can.driver import MitCanDriver, open_bus
from drivers.can.emulator import emulator_for
from drivers.can.mit import MOTOR_MODELS, pack_command
from runtime.bench.suite import hold_trial
from runtime.config import RunConfig, load_config
from runtime.control.hardware import arm_description, build_driver, emulator_plant
from runtime.control.loop import LockstepClock, Loop
from runtime.errors import BadInput, DriverFault
from runtime.trial import Record, TrialSummary

# The protocol's frames, written out rather than taken from the codec under test.
ZERO = bytes.fromhex("7FFF7FF0000007FF")  # p = 0, v = 0, kp = 0, kd = 0, t = 0 (symmetric ranges)
ENTER = bytes.fromhex("FFFFFFFFFFFFFFFC")
EXIT = bytes.fromhex("FFFFFFFFFFFFFFFD")
MOTORS = (1, 2)
MODELS = ("AK10-9", "AK80-9")
HOST_ID = 0
# Damping, per motor: p = 0, v = 0, kp = 0, kd = safety.damping_kd below (2.0 and 1.0 of both
# models' 0..5 N m s/rad: counts 1638 = 0x666 and 819 = 0x333), t = 0.
DAMPING_KD = [2.0, 1.0]
DAMP = [bytes.fromhex("7FFF7FF0006667FF"), bytes.fromhex("7FFF7FF0003337FF")]
# What follows the position field in a damping frame to motor 1 (v, kp, kd, t).
DAMP_TAIL_1 = bytes.fromhex("7FF0006667FF")


def config(**changes: object) -> RunConfig:
    base = load_config("can-emulated")
    return base.replace(**{
        "driver.mit_can.channel": f"test-seq-{uuid.uuid4().hex}",
        "safety.damping_kd": DAMPING_KD,
        **changes,
    })


@contextmanager
def tapped(cfg: RunConfig) -> Iterator[tuple[MitCanDriver, can.BusABC]]:
    """The driver of ``cfg`` (not yet opened) and a tap opened on its bus before it."""
    tap = can.Bus(interface="virtual", channel=cfg.driver.settings.channel)
    try:
        yield build_driver(cfg), tap
    finally:
        tap.shutdown()


def frames(tap: can.BusABC) -> list[can.Message]:
    out = []
    while (msg := tap.recv(timeout=0.0)) is not None:
        out.append(msg)
    return out


def script(
    messages: list[can.Message], faulted: int | None = None
) -> list[tuple[list[tuple[int, str]], list[int]]]:
    """The bus as rounds: ``([(motor id, data hex) sent, ...], [motor ids that answered])``.

    A round is one frame to each motor; the replies counted for it are those seen before the
    next round's first frame. Every reply must be a well-formed AK reply without an error, but
    the ``faulted`` motor's, which may carry one.
    """
    rounds: list[tuple[list[tuple[int, str]], list[int]]] = []
    for msg in messages:
        data = bytes(msg.data)
        if msg.arbitration_id == HOST_ID:
            assert len(data) == 8 and data[0] in MOTORS, data.hex()
            assert data[7] == 0 or data[0] == faulted, f"an error in {data.hex()}"
            assert rounds, f"a reply {data.hex()} before any frame was sent"
            rounds[-1][1].append(data[0])
            continue
        assert msg.arbitration_id in MOTORS and not msg.is_extended_id
        if not rounds or len(rounds[-1][0]) == len(MOTORS):
            rounds.append(([], []))
        rounds[-1][0].append((msg.arbitration_id, data.hex().upper()))
    return [(sent, sorted(replies)) for sent, replies in rounds]


def each(data: bytes | list[bytes]) -> list[tuple[int, str]]:
    """One frame to every motor, in motor order: ``data`` for all, or one per motor."""
    per_motor = data if isinstance(data, list) else [data] * len(MOTORS)
    return [(m, d.hex().upper()) for m, d in zip(MOTORS, per_motor, strict=True)]


ANSWERED = sorted(MOTORS)
DISABLE = [each(DAMP), each(EXIT), each(ZERO)]


def hold(tau: tuple[float, float] = (0.0, 0.0)) -> JointCommand:
    return JointCommand(
        np.zeros(2), np.zeros(2), np.array([100.0, 40.0]), np.array([5.0, 2.0]), np.array(tau)
    )


def packed(cmd: JointCommand) -> list[bytes]:
    return [
        pack_command(cmd.q_ref[j], cmd.qd_ref[j], cmd.kp[j], cmd.kd[j], cmd.tau_ff[j], MODELS[j])
        for j in range(len(MOTORS))
    ]


# -- enable and disable, byte for byte --------------------------------------------------------


def test_enable_is_zero_enter_zero_and_disable_is_damping_exit_zero_each_round_answered():
    with tapped(config()) as (driver, tap):
        with driver:
            driver.enable()
            enabled = script(frames(tap))
            driver.disable()
            disabled = script(frames(tap))
        closed = frames(tap)
    assert enabled == [
        (each(ZERO), ANSWERED),  # the command a motor remembers is zeroed first ...
        (each(ENTER), ANSWERED),  # ... so that entering motor mode applies nothing ...
        (each(ZERO), ANSWERED),  # ... and the first command in motor mode is zero too
    ]
    assert disabled == [
        (each(DAMP), ANSWERED),  # a motor leaves motor mode from a viscous brake ...
        (each(EXIT), ANSWERED),
        (each(ZERO), ANSWERED),  # ... and remembers a zero command for its next entry
    ]
    # Closing puts the motors safe again whatever state they were left in: nothing but that.
    assert script(closed) in ([], disabled)


def test_a_whole_session_on_the_bus():
    command = hold(tau=(19.6, 4.9))
    with tapped(config()) as (driver, tap):
        driver.open()
        assert frames(tap) == []  # opening touches nothing on the bus
        driver.enable()
        state = JointState.zeros(2)
        for _ in range(3):
            driver.read(state)
            driver.write(command)
        driver.close()  # without disable(): close leaves the motors safe by itself
        driver.close()
        session = script(frames(tap))
    assert session == [
        (each(ZERO), ANSWERED),
        (each(ENTER), ANSWERED),
        (each(ZERO), ANSWERED),
        *[(each(packed(command)), ANSWERED)] * 3,
        *[(sent, ANSWERED) for sent in DISABLE],
    ]


def held_commands(
    messages: list[can.Message], last: dict[int, bytes] | None = None
) -> Iterator[tuple[int, bytes, bytes | None]]:
    """For every ENTER or EXIT sent: ``(motor, frame, the last command that motor got)``;
    ``last`` holds the commands the motors had before ``messages`` began."""
    last = dict(last or {})
    for msg in messages:
        data = bytes(msg.data)
        if msg.arbitration_id not in MOTORS:
            continue
        if data in (ENTER, EXIT):
            yield msg.arbitration_id, data, last.get(msg.arbitration_id)
        else:
            last[msg.arbitration_id] = data


def remembered_after_exit(messages: list[can.Message]) -> dict[int, bytes | None]:
    """Per motor, the last command it got after its last EXIT (None: none after it)."""
    out: dict[int, bytes | None] = {}
    for msg in messages:
        data = bytes(msg.data)
        if msg.arbitration_id not in MOTORS or data == ENTER:
            continue
        if data == EXIT:
            out[msg.arbitration_id] = None
        elif msg.arbitration_id in out:
            out[msg.arbitration_id] = data
    return out


def test_a_stale_command_left_in_the_motors_is_zeroed_before_motor_mode():
    # Motors that outlive the host's session (an emulator of our own, not the driver's), and a
    # previous session that left a 5 N m torque command in both (the firmware remembers it in
    # any mode and would apply it on entering motor mode: drivers/can/PROTOCOL.md's kick).
    cfg = config(**{"driver.mit_can.emulator": False})
    name = cfg.driver.settings.channel
    tap = can.Bus(interface="virtual", channel=name)
    stale = {
        m: pack_command(0.0, 0.0, 0.0, 0.0, 5.0, model)
        for m, model in zip(MOTORS, MODELS, strict=True)
    }
    try:
        with emulator_for(*plant_of(cfg), can.Bus(interface="virtual", channel=name)) as emulator:
            for m, data in stale.items():
                tap.send(can.Message(arbitration_id=m, data=data, is_extended_id=False))
            assert len([tap.recv(timeout=2.0) for _ in MOTORS]) == 2  # both took it
            assert emulator.command_of(1)[4] == pytest.approx(5.0, abs=0.05)
            with build_driver(cfg) as driver:
                driver.enable()
                for m in MOTORS:
                    assert emulator.in_motor_mode(m)
                    assert emulator.command_of(m) == pytest.approx((0.0,) * 5, abs=0.02)
            seen_frames = frames(tap)
            seen = list(held_commands(seen_frames, last=stale))
    finally:
        tap.shutdown()
    enters = [(m, held) for m, frame, held in seen if frame == ENTER]
    assert sorted(m for m, _ in enters) == list(MOTORS)
    for m, held in enters:
        assert held == ZERO, f"motor {m} entered motor mode holding {held and held.hex()}"
    exits = [(m, held) for m, frame, held in seen if frame == EXIT]
    assert sorted(m for m, _ in exits) == list(MOTORS)
    for m, held in exits:
        assert held == DAMP[m - 1], f"motor {m} left motor mode holding {held and held.hex()}"
    # What each motor remembers once the session is over: a zero command, given after its EXIT.
    assert remembered_after_exit(seen_frames) == {m: ZERO for m in MOTORS}


@pytest.mark.parametrize(
    ("fault", "reason", "faulted", "answered"),
    [
        ({"driver.mit_can.faults.error_motor": 2, "driver.mit_can.faults.error_after": 30},
         r"motor 2 on malc-emulator:\S+: over-current", 2, ANSWERED),
        ({"driver.mit_can.max_missed": 2}, r"motor 1 on \S+: 3 consecutive", None, [2]),
    ],
    ids=["error-code", "watchdog"],
)
def test_after_a_fault_every_motor_is_damped_then_leaves_motor_mode_then_is_zeroed(
    fault, reason, faulted, answered
):
    command = hold(tau=(19.6, 4.9))
    with tapped(config(**fault)) as (driver, tap):
        with driver:
            driver.enable()
            if "driver.mit_can.max_missed" in fault:
                driver.emulator.set_silent(1)
            frames(tap)
            state = JointState.zeros(2)
            written = 0
            with pytest.raises(DriverFault, match=reason):
                for _ in range(100):
                    driver.read(state)
                    written += 1
                    driver.write(command)
        after = script(frames(tap), faulted=faulted)
    assert 0 < written < 100
    # Byte for byte from the first command after enable: the ticks up to the one that found
    # the fault, then the disable of the module docstring to every motor, the faulted one
    # too (it may still hear commands); nothing else, and no ENTER_MOTOR_MODE.
    assert after == [
        *[(each(packed(command)), answered)] * written,
        *[(sent, answered) for sent in DISABLE],
    ]


def test_after_a_fault_the_driver_sends_only_damping_brake_and_disable_frames():
    # Issue 10's rule: a fault does not release the arm. The lost motor (silent: the watchdog)
    # gets a damping command every tick, which a motor that still hears turns into a viscous
    # brake; the healthy one gets what is written (the sequencer's brake); later writes do not
    # raise again; disable damps both, leaves motor mode and zeroes them.
    brake = JointCommand(np.array([0.1, -0.2]), np.array([0.5, -0.25]), np.array([77.0, 33.0]),
                         np.array([3.0, 1.5]), np.array([1.0, 2.0]))
    with tapped(config(**{"driver.mit_can.max_missed": 2})) as (driver, tap):
        driver.open()
        driver.enable()
        emulator = driver.emulator
        # Motor 1's last word: its reply to enable's second zero command.
        last_reply = [bytes(m.data) for m in frames(tap)
                      if m.arbitration_id == HOST_ID and m.data[0] == 1][-1]
        emulator.set_silent(1)
        with pytest.raises(DriverFault, match=r"motor 1 on malc-emulator:\S+: 3 consecutive"):
            for _ in range(10):
                driver.write(hold())
        reason = driver.fault
        frames(tap)
        for _ in range(5):
            driver.write(brake)  # no fault raised again
        assert driver.fault == reason and driver.lost_joints == (0,)
        assert emulator.in_motor_mode(1) and emulator.in_motor_mode(2)
        degraded = script(frames(tap))
        driver.disable()
        disabled = script(frames(tap))
        assert not emulator.in_motor_mode(1) and not emulator.in_motor_mode(2)
        driver.close()
        closed = script(frames(tap))
    # Closing puts the motors safe again whatever state they were left in: nothing but that.
    assert closed in ([], disabled)
    (damp_1, healthy), _ = degraded[0]
    assert degraded == [([damp_1, healthy], [2])] * 5
    assert healthy == (2, packed(brake)[1].hex().upper())
    # Motor 1: damping where it was last seen (kp = 0: the position is not pulled towards).
    frame_1 = bytes.fromhex(damp_1[1])
    assert damp_1[0] == 1 and frame_1[2:] == DAMP_TAIL_1, damp_1
    reported = int.from_bytes(last_reply[1:3], "big")
    assert abs(int.from_bytes(frame_1[:2], "big") - reported) <= 1  # one count of rounding
    assert disabled == [(sent, [2]) for sent in DISABLE]


# -- the newest reply wins --------------------------------------------------------------------


def swing(i: int) -> JointCommand:
    t = i * 1e-3
    q = 0.3 * np.sin(2 * np.pi * t) * np.ones(2)
    qd = 0.6 * np.pi * np.cos(2 * np.pi * t) * np.ones(2)
    return JointCommand(q, qd, np.array([150.0, 60.0]), np.array([5.0, 2.0]), np.array([20.0, 5.0]))


def test_a_delayed_reply_arriving_with_the_fresh_one_does_not_win():
    ticks, late = 60, 40

    def run(delay_at: int | None) -> tuple[np.ndarray, list[int], list[int]]:
        with tapped(config()) as (driver, tap):
            with driver:
                driver.enable()
                emulator = driver.emulator
                state = JointState.zeros(2)
                q, missed, replies = np.zeros((ticks, 2)), [], []
                for i in range(ticks):
                    frames(tap)
                    emulator.set_faults(delay=1.0 if i == delay_at else 0.0)
                    before = driver.missed_replies
                    driver.write(swing(i))
                    driver.read(state)
                    q[i] = state.q
                    missed.append(driver.missed_replies - before)
                    replies.append(sum(m.arbitration_id == HOST_ID for m in frames(tap)))
        return q, missed, replies

    q_ok, _, _ = run(None)
    q_late, missed, replies = run(late)
    assert missed[late] == 2 and replies[late] == 0  # both replies of tick 40 held back
    assert np.array_equal(q_late[late], q_late[late - 1])  # missed: the last state is kept
    # Tick 41: the two stale replies of tick 40 come, then tick 41's own; the newest wins.
    assert replies[late + 1] == 4 and missed[late + 1] == 0
    assert not np.array_equal(q_ok[late + 1], q_ok[late])  # the arm moved between the two
    assert np.array_equal(q_late[late + 1], q_ok[late + 1]), (
        "the state after tick 41 is tick 40's: a delayed reply overwrote the fresh one"
    )
    assert np.array_equal(q_late[late + 1 :], q_ok[late + 1 :])


# -- missed replies are counted per trial -----------------------------------------------------


def test_missed_replies_are_counted_per_trial_not_over_the_drivers_life():
    cfg = config(**{
        "arm.plane": "horizontal",
        "driver.mit_can.faults.drop": 0.1,
        "driver.mit_can.faults.seed": 7,
        "driver.mit_can.max_missed": 1000,
    })
    plan, desired = hold_trial(cfg, 0.2)
    with build_driver(cfg) as driver:
        driver.enable()
        loop = Loop(driver, LockstepClock(start_ns=0), 1_000_000)
        counted, records = [], []
        for drop in (0.1, 0.0, 0.1):
            driver.emulator.set_faults(drop=drop)
            before = driver.missed_replies
            records.append(loop.play(Record.allocate(plan, desired)))
            counted.append(driver.missed_replies - before)
    assert all(r.complete for r in records)
    assert counted[0] > 0 and counted[1] == 0 and counted[2] > 0
    assert [r.missed_replies for r in records] == counted, (
        "each trial reports the replies missed during it, not the driver's running total"
    )
    summaries = [
        TrialSummary.of(r, run_id="r", arm="arm1", trial=k, law="mac", tolerance=0.01)
        for k, r in enumerate(records)
    ]
    assert [s.missed_replies for s in summaries] == counted


# -- the driver's other edges (from mutmut's survivors) ---------------------------------------


def test_velocity_and_torque_are_the_motors_reports():
    driver = build_driver(config(**{"arm.plane": "horizontal"}))
    spin = JointCommand(np.zeros(2), np.array([4.0, 0.0]), np.zeros(2), np.array([5.0, 2.0]),
                        np.zeros(2))
    state = JointState.zeros(2)
    with driver:
        driver.enable()
        for _ in range(400):
            driver.write(spin)
        driver.read(state)
        _, qd, tau = driver.emulator.plant_state()
    step = MOTOR_MODELS["AK10-9"]
    assert state.qd[0] == pytest.approx(qd[0], abs=100 / 4095)  # one velocity count
    assert state.qd[0] > 1.0  # spinning, driven by the damping towards 4 rad/s
    assert state.tau[0] == pytest.approx(tau[0], abs=step.torque_step())


def test_a_command_that_is_not_finite_is_a_fault_naming_it():
    driver = build_driver(config())
    bad = JointCommand(np.array([np.nan, 0.0]), np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2))
    with driver:
        driver.enable()
        with pytest.raises(DriverFault, match=r"^mit-can: command not finite \("):
            driver.write(bad)


def test_the_emulators_bus_is_started_by_whoever_runs_the_emulator_not_the_driver():
    # The driver only opens the bus it is told: on a channel no emulator serves, it finds none.
    cfg = config()
    settings = dataclasses.replace(cfg.driver.settings, interface="malc-emulator",
                                   channel=f"nobody-{uuid.uuid4().hex}")
    driver = MitCanDriver(arm_description(cfg), settings)
    with pytest.raises(DriverFault, match=r"^mit-can: cannot open CAN bus malc-emulator:nobody-"
                                          r".*: no motor emulator serves channel"):
        driver.open()
    # Served (as runtime.control.hardware does for emulator = true), a user's own python-can code
    # opens the same bus by its interface name and talks to the motors.
    build_driver(cfg)  # serves cfg's channel
    with can.Bus(interface="malc-emulator", channel=cfg.driver.settings.channel) as bus:
        bus.send(can.Message(arbitration_id=1, data=ENTER, is_extended_id=False))
        reply = bus.recv(timeout=1.0)
        assert reply is not None and reply.arbitration_id == HOST_ID and reply.data[0] == 1
        assert bus.emulator.in_motor_mode(1)


def test_a_bus_that_cannot_be_opened_is_named():
    with pytest.raises(BadInput, match=r"^driver.mit_can.interface: cannot use 'nosuchbus': "):
        open_bus(MitCanConfig(interface="nosuchbus", channel="x"))
    with pytest.raises(DriverFault, match=r"^mit-can: cannot open CAN bus socketcan:nosuchcan9: "):
        open_bus(MitCanConfig(interface="socketcan", channel="nosuchcan9"))


def test_the_drivers_limits_are_the_arms_configured_limits():
    cfg = config()
    limits = build_driver(cfg).limits
    arm = cfg.arm.limits
    for name in ("position_min", "position_max", "velocity", "torque"):
        assert np.array_equal(getattr(limits, name), np.asarray(getattr(arm, name))), name


@pytest.mark.parametrize("direction", [1.0, -1.0], ids=["up", "down"])
def test_position_is_unwrapped_across_the_range_ends_turn_after_turn(direction):
    # Two turns of the 25 rad counter in either direction: each wrap adds or takes one span.
    driver = build_driver(config(**{"arm.plane": "horizontal"}))
    spin = JointCommand(np.zeros(2), np.array([40.0 * direction, 0.0]), np.zeros(2),
                        np.array([5.0, 2.0]), np.zeros(2))
    state = JointState.zeros(2)
    q = []
    with driver:
        driver.enable()
        for _ in range(2000):
            driver.write(spin)
            q.append(driver.read(state).q[0])
        plant_q = driver.emulator.plant_state()[0][0]
    assert plant_q * direction > 12.5 + 25.0 + 12.5  # wrapped twice: at +12.5 and at +37.5
    assert np.all(np.diff(q) * direction > -1e-3)  # never a jump back by a span
    assert q[-1] == pytest.approx(plant_q, abs=0.01)


def test_six_byte_replies_without_status_are_read_too():
    cfg = config(**{"driver.mit_can.reply_length": 6})
    with build_driver(cfg) as driver:
        driver.enable()
        for _ in range(20):
            driver.write(hold(tau=(19.6, 4.9)))
        assert driver.missed_replies == 0 and driver.malformed_frames == 0


def test_error_remote_and_extended_frames_are_not_replies():
    cfg = config()
    injector = can.Bus(interface="virtual", channel=cfg.driver.settings.channel)
    try:
        with build_driver(cfg) as driver:
            driver.enable()
            driver.write(hold())
            reply = bytes.fromhex("017FFF7FF7FF1E00")  # motor 1 at rest, well formed
            for msg in (
                can.Message(arbitration_id=0, is_error_frame=True, data=reply),
                can.Message(arbitration_id=0, is_remote_frame=True, is_extended_id=False),
                can.Message(arbitration_id=0, data=reply, is_extended_id=True),
                can.Message(arbitration_id=0x123, data=reply, is_extended_id=False),
            ):
                injector.send(msg)
            state = driver.read(JointState.zeros(2)).q.copy()
            driver.write(hold())
            assert driver.foreign_frames == 4 and driver.malformed_frames == 0
            assert driver.late_replies == 0  # none of them counted as a late reply
            assert np.abs(driver.read(JointState.zeros(2)).q - state).max() < 0.01
    finally:
        injector.shutdown()


def test_the_watchdog_counts_from_zero_after_enable():
    with build_driver(config(**{"driver.mit_can.max_missed": 3})) as driver:
        driver.enable()
        driver.emulator.set_silent(1)
        for _ in range(3):
            driver.write(hold())  # three misses in a row are allowed right after enable
        assert driver.missed_replies == 3
        with pytest.raises(DriverFault, match=r"motor 1 on malc-emulator:\S+: 4 consecutive"):
            driver.write(hold())


def test_a_fault_carries_the_motor_id_and_its_error_code_as_data():
    cfg = config(**{"driver.mit_can.faults.error_motor": 2, "driver.mit_can.faults.error_code": 2,
                    "driver.mit_can.faults.error_after": 5})
    with build_driver(cfg) as driver:
        driver.enable()
        cmd = JointCommand.zeros(2)
        with pytest.raises(DriverFault) as fault:
            for _ in range(50):
                driver.write(cmd)
    assert (fault.value.motor_id, fault.value.joint, fault.value.code) == (2, 1, 2)
    assert str(fault.value).startswith(f"mit-can: motor 2 on {driver.bus_name}: ")


def test_a_can_interface_going_down_is_a_driver_fault_not_a_traceback():
    # What python-can's socketcan raises when the interface goes down mid-run (ENETDOWN).
    with build_driver(config()) as driver:
        driver.enable()
        bus = driver.can_buses[0]

        def down(timeout=None):
            raise can.CanOperationError("Network is down [Error Code 100]")

        bus.recv = down
        with pytest.raises(DriverFault, match=r"^mit-can: cannot receive on .*: Network is down"):
            driver.write(JointCommand.zeros(2))
        # Disabling on a dead bus is the same fault, once, and the driver still closes.
        with pytest.raises(DriverFault, match=r"^mit-can: cannot receive on "):
            driver.disable()
        del bus.recv


def plant_of(cfg):
    """The CAN settings and the emulated arm of ``cfg``, as ``emulator_for`` takes them."""
    return cfg.driver.settings, emulator_plant(cfg, cfg.driver.settings)()
