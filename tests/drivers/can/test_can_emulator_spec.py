"""The emulator of an arm on several buses (``drivers.can.emulator``): one ``SharedArm`` behind
a ``MotorEmulator`` per bus, each motor geared to its joint, and how the config builds them.

The emulators serve in process (``connect``: the frames they send are collected here), with
``RotorPlant`` (independent rotors, a law checked by hand below) behind them, so every number is
the firmware's and the mapping's, not a physics engine's.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import can
import numpy as np
import pytest

from drivers.can.config import CanBusConfig, EmulatorFaults, MitCanConfig
from drivers.can.emulator import (
    BusView,
    MotorEmulator,
    RotorPlant,
    SharedArm,
    bus_emulator_for,
    bus_faults,
    emulator_for,
    shared_arm,
)
from drivers.can.mapping import JointMapping
from drivers.can.mit import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    pack_command,
    resolve_model,
    unpack_reply,
)

PERIOD = 0.001
MODELS = ["AK80-9", "AK80-9", "AK10-9"]
# Joint 0 on bus 0; joints 1 and 2 on bus 1. Every joint mapped differently.
D, OFF, G = [1, -1, 1], [0.1, -0.2, 0.0], [2.0, 1.0, 3.0]


class CountingPlant(RotorPlant):
    """Rotors that count their steps and closes."""

    def __init__(self, joints: int) -> None:
        super().__init__(joints, PERIOD, inertia=0.05, torque_limit=100.0, substeps=1)
        self.steps: list[np.ndarray] = []
        self.closed = 0

    def step(self, q_ref, qd_ref, kp, kd, tau_ff) -> None:  # type: ignore[override]
        self.steps.append(np.array([q_ref, qd_ref, kp, kd, tau_ff], float))
        super().step(q_ref, qd_ref, kp, kd, tau_ff)

    def close(self) -> None:
        self.closed += 1


def settings(**over: object) -> MitCanConfig:
    base: dict[str, object] = dict(
        buses=[CanBusConfig(channel="a", motor_ids=[1]), CanBusConfig(channel="b",
                                                                      motor_ids=[1, 2])],
        models=MODELS, direction=D, zero_offset=OFF, gear_ratio=G,
    )
    base.update(over)
    return MitCanConfig(**base)  # type: ignore[arg-type]


class Rig:
    """Two in-process emulators (buses 0 and 1) in front of one arm; what each sends."""

    def __init__(self, mode: str = "lockstep", **over: object) -> None:
        self.settings = settings(**over)
        self.plant = CountingPlant(3)
        self.arm = shared_arm(self.settings, self.plant, mode=mode)
        self.sent: list[list[can.Message]] = [[], []]
        self.emulators = []
        for b in range(2):
            emu = bus_emulator_for(self.settings, self.arm, b, None, mode=mode)
            emu.connect(self.sent[b].append)
            self.emulators.append(emu.start())

    def send(self, b: int, motor_id: int, data: bytes) -> None:
        self.emulators[b].handle(can.Message(arbitration_id=motor_id, data=data,
                                             is_extended_id=False))

    def replies(self, b: int) -> list[tuple[int, float, float, float]]:
        out = [unpack_reply(bytes(m.data), MODELS[self.joint_of(b, m.data[0])])
               for m in self.sent[b]]
        self.sent[b].clear()
        return out

    @staticmethod
    def joint_of(b: int, motor_id: int) -> int:
        return 0 if b == 0 else motor_id

    def stop(self) -> None:
        for emu in self.emulators:
            emu.stop()


def test_the_arm_steps_once_when_every_motor_on_every_bus_has_its_command():
    rig = Rig()
    try:
        for b, m in ((0, 1), (1, 1), (1, 2)):
            rig.send(b, m, ENTER_MOTOR_MODE)
        rig.replies(0), rig.replies(1)
        commands = {  # motor terms: (p, v, kp, kd, t)
            (0, 1): (0.5, 0.0, 20.0, 1.0, 0.4),
            (1, 1): (-0.3, 0.2, 30.0, 0.5, 0.0),
            (1, 2): (0.9, 0.0, 9.0, 0.9, -0.6),
        }
        rig.send(0, 1, pack_command(*commands[(0, 1)], MODELS[0]))
        assert rig.arm.ticks == 0 and rig.sent == [[], []]  # bus 1 has not commanded yet
        rig.send(1, 1, pack_command(*commands[(1, 1)], MODELS[1]))
        assert rig.arm.ticks == 0 and rig.sent == [[], []]  # nor has bus 1's second motor
        rig.send(1, 2, pack_command(*commands[(1, 2)], MODELS[2]))
        assert rig.arm.ticks == 1 and len(rig.plant.steps) == 1
        assert [len(s) for s in rig.sent] == [1, 2]  # then every bus answers its commands
        assert [e.stats.ticks for e in rig.emulators] == [1, 1]
        # The plant got the motors' law in joint terms: q_ref = d p / g + o, kp g^2, t d g.
        step = rig.plant.steps[0]
        decoded = [rig.emulators[b].command_of(m) for b, m in ((0, 1), (1, 1), (1, 2))]
        p, v, kp, kd, t = (np.array(x) for x in zip(*decoded, strict=True))
        d, o, g = np.array(D, float), np.array(OFF), np.array(G)
        np.testing.assert_allclose(step[0], d * p / g + o)
        np.testing.assert_allclose(step[1], d * v / g)
        np.testing.assert_allclose(step[2], kp * g**2)
        np.testing.assert_allclose(step[3], kd * g**2)
        np.testing.assert_allclose(step[4], t * d * g)
        # The replies carry the state after the step, in each motor's terms.
        q, qd, tau = rig.arm.joint_state()
        assert np.any(qd != 0.0)
        replies = {(0, 1): rig.replies(0)[0]}
        for r in rig.replies(1):
            replies[(1, r[0])] = r
        for j, key in enumerate(((0, 1), (1, 1), (1, 2))):
            ranges = resolve_model(MODELS[j])
            _, p_m, v_m, t_m = replies[key]
            assert p_m == pytest.approx(d[j] * g[j] * (q[j] - o[j]), abs=2 * ranges.p_max / 65535)
            assert v_m == pytest.approx(d[j] * g[j] * qd[j], abs=2 * ranges.v_max / 4095)
            assert t_m == pytest.approx(d[j] * tau[j] / g[j], abs=2 * ranges.t_max / 4095)
        # A second tick: again only once all three are in.
        rig.send(1, 2, pack_command(*commands[(1, 2)], MODELS[2]))
        rig.send(1, 1, pack_command(*commands[(1, 1)], MODELS[1]))
        assert rig.arm.ticks == 1
        rig.send(0, 1, pack_command(*commands[(0, 1)], MODELS[0]))
        assert rig.arm.ticks == 2
    finally:
        rig.stop()
    assert rig.plant.closed == 1  # closed once, when the last view closed


def test_a_joint_state_set_through_one_bus_is_its_motors_positions_and_the_others_stay():
    rig = Rig()
    try:
        rig.emulators[0].set_state([0.0])
        rig.emulators[1].set_state([0.4, -0.9], [0.5, 1.5])
        q, qd, _ = rig.arm.joint_state()
        # bus 1's motors at 0.4 and -0.9 rad: joints d q_m / g + o
        np.testing.assert_allclose(q, [0.1, -0.4 - 0.2, -0.3])
        np.testing.assert_allclose(qd, [0.0, -0.5, 0.5])
        # Each bus reads its own motors' state, in motor terms.
        q_m, qd_m, _ = rig.emulators[1].plant_state()
        np.testing.assert_allclose(q_m, [0.4, -0.9])
        np.testing.assert_allclose(qd_m, [0.5, 1.5])
        q0, _, _ = rig.emulators[0].plant_state()
        np.testing.assert_allclose(q0, [0.0])
        # Setting bus 0's motor leaves bus 1's joints where they are.
        rig.emulators[0].set_state([0.6])
        q, _, _ = rig.arm.joint_state()
        np.testing.assert_allclose(q, [0.4, -0.6, -0.3])
    finally:
        rig.stop()


def test_in_real_time_the_arm_steps_when_every_bus_clock_ticked_once():
    plant = CountingPlant(3)
    mapping = JointMapping(D, OFF, G)
    arm = SharedArm(plant, mapping, [slice(0, 1), slice(1, 3)], mode="realtime")
    first, second = arm.views
    assert isinstance(first, BusView) and first.joints == slice(0, 1) and second.index == 1
    assert first.period == second.period == PERIOD
    first.step(np.array([0.2]), np.array([0.0]), np.array([10.0]), np.array([1.0]),
               np.array([0.0]))
    first.step(np.array([0.2]), np.array([0.0]), np.array([10.0]), np.array([1.0]),
               np.array([0.0]))
    assert arm.ticks == 0 and plant.steps == []  # one bus twice is not every bus
    second.step(np.array([0.3, 0.6]), np.array([0.1, 0.0]), np.array([4.0, 1.0]),
                np.array([0.5, 0.1]), np.array([1.0, 2.0]))
    assert arm.ticks == 1
    np.testing.assert_allclose(plant.steps[0], [
        [0.2 / 2 + 0.1, -0.3 - 0.2, 0.2], [0.0, -0.1, 0.0], [40.0, 4.0, 9.0],
        [4.0, 0.5, 0.9], [0.0, -1.0, 6.0]])
    second.step(np.array([0.3, 0.6]), np.array([0.1, 0.0]), np.array([4.0, 1.0]),
                np.array([0.5, 0.1]), np.array([1.0, 2.0]))
    assert arm.ticks == 1  # the ready set was cleared by the step
    first.close()
    assert plant.closed == 0 and not arm.closed
    second.close()
    assert plant.closed == 1 and arm.closed


def test_each_view_reads_its_own_joints_in_its_motors_terms():
    plant = CountingPlant(3)
    plant.reset_state(np.array([0.35, 0.5, -0.2]), np.array([1.0, -2.0, 0.5]))
    arm = SharedArm(plant, JointMapping(D, OFF, G), [slice(0, 1), slice(1, 3)], mode="lockstep")
    q, qd, tau = np.zeros(1), np.zeros(1), np.zeros(1)
    arm.views[0].read(q, qd, tau)
    np.testing.assert_allclose([q[0], qd[0]], [2.0 * (0.35 - 0.1), 2.0])
    q2, qd2, tau2 = np.zeros(2), np.zeros(2), np.zeros(2)
    arm.views[1].read(q2, qd2, tau2)
    np.testing.assert_allclose(q2, [-(0.5 + 0.2), 3.0 * -0.2])
    np.testing.assert_allclose(qd2, [2.0, 1.5])
    # joint_state gives copies: changing them changes nothing
    state = arm.joint_state()
    state[0][:] = 99.0
    assert arm.joint_state()[0][0] == pytest.approx(0.35)


def test_the_emulator_of_a_bus_has_its_motors_and_the_config_settings():
    mc = settings(host_id=5, reply_length=6, command_timeout_ms=40, temperature_c=55,
                  faults=EmulatorFaults(drop=0.5, bus=2))
    arm = shared_arm(mc, CountingPlant(3))
    assert arm.mode == "lockstep" and [v.joints for v in arm.views] == [slice(0, 1),
                                                                          slice(1, 3)]
    assert arm.mapping.gear_ratio.tolist() == G and arm.mapping.zero_offset.tolist() == OFF
    first = bus_emulator_for(mc, arm, 0, None)
    second = bus_emulator_for(mc, arm, 1, None)
    assert first.motor_ids == [1] and second.motor_ids == [1, 2]
    assert first.ranges == [resolve_model("AK80-9")]
    assert second.ranges == [resolve_model("AK80-9"), resolve_model("AK10-9")]
    for emu in (first, second):
        assert emu.mode == "lockstep" and emu.host_id == 5 and emu.reply_length == 6
        assert emu.command_timeout_s == pytest.approx(0.04) and emu.temperature_c == 55
    assert first.plant is arm.views[0] and second.plant is arm.views[1]
    assert first._drop == 0.0 and second._drop == 0.5  # faults only on bus 2 (from 1)
    real = shared_arm(mc, CountingPlant(3), mode="realtime")
    assert real.mode == "realtime"
    assert bus_emulator_for(mc, real, 1, None, mode="realtime").mode == "realtime"
    assert shared_arm(settings(emulator_mode="realtime"), CountingPlant(3)).mode == "realtime"


@pytest.mark.parametrize(("bus", "injecting"), [(0, [True, True, True]),
                                                (1, [True, False, False]),
                                                (3, [False, False, True])])
def test_faults_are_injected_on_the_bus_they_name_or_on_every_bus(bus, injecting):
    faults = EmulatorFaults(drop=0.1, bus=bus)
    mc = MitCanConfig(buses=[CanBusConfig(motor_ids=[1])] * 3, models=["AK80-9"] * 3,
                      faults=faults)
    got = [bus_faults(mc, b) for b in range(3)]
    assert [f is faults for f in got] == injecting
    assert all(f is None for f, on in zip(got, injecting, strict=True) if not on)


def test_emulator_for_closes_the_plant_it_cannot_emulate():
    plant = CountingPlant(2)
    with pytest.raises(ValueError, match="mode must be one of"):
        emulator_for(MitCanConfig(), plant, None, mode="sometimes")
    assert plant.closed == 1
    plant = CountingPlant(2)
    emu = emulator_for(MitCanConfig(host_id=3, temperature_c=41), plant, None)
    assert emu.motor_ids == [1, 2] and emu.host_id == 3 and emu.temperature_c == 41
    assert emu.mode == "lockstep" and emu.reply_length == 8
    assert emu.command_timeout_s == pytest.approx(0.1)
    assert plant.closed == 0
    mc = MitCanConfig(motor_ids=[4, 6], models=["AK10-9", "AK80-9"], reply_length=6,
                      command_timeout_ms=40, emulator_mode="realtime",
                      faults=EmulatorFaults(drop=1.0))
    emu = emulator_for(mc, CountingPlant(2), None, mode="lockstep")
    assert emu.motor_ids == [4, 6] and emu.ranges == [resolve_model("AK10-9"),
                                                      resolve_model("AK80-9")]
    assert emu.mode == "lockstep" and emu.reply_length == 6
    assert emu.command_timeout_s == pytest.approx(0.04)
    assert emulator_for(mc, CountingPlant(2), None).mode == "realtime"
    sent: list[can.Message] = []
    emu.connect(sent.append)
    emu.start()
    emu.handle(can.Message(arbitration_id=4, data=ENTER_MOTOR_MODE, is_extended_id=False))
    emu.stop()
    assert sent == [] and emu.stats.dropped == 1  # the config's faults are injected


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"mode": "fast"}, r"^mode must be one of \('lockstep', 'realtime'\), got 'fast'$"),
    ({"reply_length": 7}, r"^reply_length must be 6 or 8, got 7$"),
    ({"motor_ids": [1, 1]}, r"^one model per motor, and motor ids must be unique$"),
    ({"motor_ids": [1]}, r"^one model per motor"),
])
def test_a_malformed_emulator_is_refused(kwargs, message):
    args = {"motor_ids": [1, 2], **kwargs}
    ids = args.pop("motor_ids")
    with pytest.raises(ValueError, match=message):
        MotorEmulator(None, ids, ["AK80-9", "AK80-9"], RotorPlant(2, PERIOD), **args)


def test_an_emulator_on_a_bus_of_its_own_cannot_also_serve_in_process():
    bus = can.Bus(interface="virtual", channel="spec-own-bus")
    emu = MotorEmulator(bus, [1], ["AK80-9"], RotorPlant(1, PERIOD))
    try:
        with pytest.raises(ValueError, match=r"^this emulator answers on a bus of its own$"):
            emu.connect(lambda msg: None)
    finally:
        emu.stop()


def test_in_process_lockstep_is_alive_from_start_to_stop():
    plant = CountingPlant(1)
    emu = MotorEmulator(None, [1], ["AK80-9"], plant)
    sent: list[can.Message] = []
    emu.connect(sent.append)
    assert not emu.alive
    assert emu.start() is emu and emu.alive and emu._thread is None  # no thread in lockstep
    emu.handle(can.Message(arbitration_id=1, data=ENTER_MOTOR_MODE, is_extended_id=False))
    assert emu.handled == 1 and emu.wait_handled(1, 0.01) and not emu.wait_handled(2, 0.01)
    assert len(sent) == 1 and emu.stats.replies == 1 and emu.stats.specials == 1
    emu.stop()
    assert not emu.alive and plant.closed == 1
    emu.stop()  # twice is fine


def test_exit_motor_mode_forgets_the_command_and_a_faulted_motor_stops_driving():
    plant = CountingPlant(2)
    emu = MotorEmulator(None, [1, 2], ["AK80-9", "AK80-9"], plant)
    sent: list[can.Message] = []
    emu.connect(sent.append)
    emu.start()
    try:
        for m in (1, 2):
            emu.handle(can.Message(arbitration_id=m, data=ENTER_MOTOR_MODE, is_extended_id=False))
        frame = pack_command(0.5, 0.0, 10.0, 1.0, 0.2, "AK80-9")
        emu.set_error(2, 7, after_ticks=2)
        for _ in range(3):
            for m in (1, 2):
                emu.handle(can.Message(arbitration_id=m, data=frame, is_extended_id=False))
        assert emu.stats.ticks == 3
        # motor 2 faulted at the second tick: out of motor mode, its command forgotten
        assert not emu.in_motor_mode(2) and emu.command_of(2) == (0.0,) * 5
        assert emu.in_motor_mode(1) and emu.command_of(1)[0] == pytest.approx(0.5, abs=1e-3)
        assert plant.steps[-1][2][1] == 0.0 and plant.steps[-1][2][0] > 0  # kp: 0 for motor 2
        assert [m.data[7] for m in sent[-2:]] == [0, 7]
        emu.handle(can.Message(arbitration_id=1, data=EXIT_MOTOR_MODE, is_extended_id=False))
        assert not emu.in_motor_mode(1) and emu.command_of(1) == (0.0,) * 5
    finally:
        emu.stop()


def test_fault_fractions_change_at_run_time_and_silence_lifts():
    emu = MotorEmulator(None, [1], ["AK80-9"], RotorPlant(1, PERIOD),
                        faults=EmulatorFaults(seed=3))
    sent: list[can.Message] = []
    emu.connect(sent.append)
    emu.start()
    frame = pack_command(0.0, 0.0, 0.0, 0.0, 0.0, "AK80-9")

    def ticks(n: int) -> None:
        for _ in range(n):
            emu.handle(can.Message(arbitration_id=1, data=frame, is_extended_id=False))

    try:
        emu.set_faults(drop=1.0)
        ticks(5)
        assert sent == [] and emu.stats.dropped == 5
        emu.set_faults(drop=0.0, corrupt=1.0)
        ticks(5)
        assert len(sent) == 5 and emu.stats.corrupted == 5
        assert all(len(m.data) < 8 or m.data[0] != 1 for m in sent)
        sent.clear()
        emu.set_faults(corrupt=0.0, delay=1.0)
        ticks(3)  # lockstep: each delayed reply goes out at the next tick, ahead of its own
        assert emu.stats.delayed == 3 and len(sent) == 2
        emu.set_faults(delay=0.0)
        ticks(1)
        assert len(sent) == 4 and emu.stats.delayed == 3
        sent.clear()
        emu.set_silent()  # every motor
        ticks(2)
        assert sent == [] and emu.stats.silenced == 2
        emu.set_silent(1, silent=False)
        ticks(1)
        assert len(sent) == 1
    finally:
        emu.stop()


def test_rotor_plant_follows_its_law_and_clamps_at_its_limit():
    plant = RotorPlant(2, 0.01, inertia=0.5, torque_limit=[1.0, 100.0], substeps=2)
    plant.reset_state(np.array([0.0, 1.0]), np.array([0.0, 0.0]))
    plant.step(np.array([10.0, 1.0]), np.zeros(2), np.array([10.0, 0.0]), np.zeros(2),
               np.array([0.0, 3.0]))
    q, qd, tau = np.zeros(2), np.zeros(2), np.zeros(2)
    plant.read(q, qd, tau)
    dt = 0.005
    # Joint 0: 100 N m asked, 1 N m given (clamped); joint 1: 3 N m feedforward.
    np.testing.assert_allclose(tau, [1.0, 3.0])
    np.testing.assert_allclose(qd, [2 * dt * 1.0 / 0.5, 2 * dt * 3.0 / 0.5])
    np.testing.assert_allclose(q, [dt * dt * 2.0 * (1 + 2), 1.0 + dt * dt * 6.0 * (1 + 2)])
    plant.reset_state(np.array([0.5, 0.5]), np.array([0.0, 0.0]))
    plant.read(q, qd, tau)
    np.testing.assert_allclose(np.concatenate([q, qd, tau]), [0.5, 0.5, 0, 0, 0, 0])
    plant.close()


# -- one emulator, in process: what goes out on the wire ---------------------------------------


def in_process(**kwargs: object) -> tuple[MotorEmulator, list[can.Message]]:
    args: dict[str, object] = {"motor_ids": [1, 2], "models": ["AK80-9", "AK10-9"]}
    args.update(kwargs)
    ids, models = args.pop("motor_ids"), args.pop("models")
    emu = MotorEmulator(None, ids, models, RotorPlant(len(ids), PERIOD),  # type: ignore[arg-type]
                        **args)  # type: ignore[arg-type]
    sent: list[can.Message] = []
    emu.connect(sent.append)
    emu.start()
    return emu, sent


def frame(motor_id: int, data: bytes, **kwargs: object) -> can.Message:
    return can.Message(arbitration_id=motor_id, data=data, is_extended_id=False, **kwargs)


def test_replies_are_on_the_host_id_six_bytes_or_eight_with_temperature_and_error():
    emu, sent = in_process(host_id=0x10, temperature_c=47)
    try:
        emu.handle(frame(2, ENTER_MOTOR_MODE))
        reply = sent[-1]
        assert reply.arbitration_id == 0x10 and not reply.is_extended_id
        assert len(reply.data) == 8 and reply.data[0] == 2
        assert reply.data[6] == 47 and reply.data[7] == 0
    finally:
        emu.stop()
    emu, sent = in_process(reply_length=6)
    try:
        emu.handle(frame(1, ENTER_MOTOR_MODE))
        assert len(sent[-1].data) == 6 and sent[-1].data[0] == 1
    finally:
        emu.stop()


def test_frames_not_for_its_motors_or_not_data_frames_are_not_answered_nor_counted():
    emu, sent = in_process()
    try:
        emu.handle(frame(3, ENTER_MOTOR_MODE))  # another motor
        emu.handle(can.Message(arbitration_id=1, data=ENTER_MOTOR_MODE, is_extended_id=True))
        emu.handle(frame(1, b"", is_remote_frame=True))
        emu.handle(frame(1, ENTER_MOTOR_MODE, is_error_frame=True))
        assert sent == [] and emu.stats.frames == 0 and emu.handled == 0
        emu.handle(frame(1, ENTER_MOTOR_MODE[:7]))  # one of ours, the wrong length
        assert sent == [] and emu.stats.frames == 1 and emu.stats.ignored == 1
        assert emu.handled == 1 and not emu.in_motor_mode(1)
        emu.handle(frame(1, ENTER_MOTOR_MODE))
        assert len(sent) == 1 and emu.stats.frames == 2 and emu.stats.ignored == 1
        assert emu.last_frame == {1: ENTER_MOTOR_MODE}
    finally:
        emu.stop()


def test_a_corrupted_reply_is_short_or_routed_to_no_motor_of_this_bus():
    emu, sent = in_process(motor_ids=[1, 2], faults=EmulatorFaults(corrupt=1.0, seed=5))
    try:
        for _ in range(40):
            emu.handle(frame(1, ENTER_MOTOR_MODE))
        short = [m for m in sent if len(m.data) < 8]
        routed = [m for m in sent if len(m.data) == 8]
        assert len(sent) == 40 == emu.stats.corrupted
        assert short and routed
        assert all(1 <= len(m.data) <= 5 for m in short)
        assert {m.data[0] for m in routed} == {3}  # the lowest id no motor of this bus has
    finally:
        emu.stop()


def test_the_zero_position_frame_makes_the_present_position_read_zero():
    from drivers.can.mit import ZERO_POSITION

    emu, sent = in_process()
    try:
        emu.set_state([1.5, -0.5])
        emu.handle(frame(1, ZERO_POSITION))
        assert unpack_reply(bytes(sent[-1].data), "AK80-9")[1] == pytest.approx(0.0, abs=1e-3)
        emu.handle(frame(2, ENTER_MOTOR_MODE))
        assert unpack_reply(bytes(sent[-1].data), "AK10-9")[1] == pytest.approx(-0.5, abs=1e-3)
    finally:
        emu.stop()


def test_in_process_real_time_advances_on_its_own_clock_and_times_out_a_stale_command():
    emu, sent = in_process(mode="realtime", command_timeout_s=0.02)
    try:
        assert emu.alive and emu._thread is not None
        for m in (1, 2):
            emu.handle(frame(m, ENTER_MOTOR_MODE))
        emu.handle(frame(1, pack_command(1.0, 0.0, 20.0, 1.0, 0.0, "AK80-9")))
        assert len(sent) == 3  # answered at once in real time
        end = time.monotonic() + 5.0
        while time.monotonic() < end and emu.stats.timeouts == 0:
            time.sleep(0.01)
        assert emu.stats.ticks > 10
        # Only motor 1 had a command to forget: motor 2's zero command is no timeout.
        assert emu.stats.timeouts == 1
        assert emu.command_of(1) == (0.0,) * 5 and emu.in_motor_mode(1)
    finally:
        emu.stop()
    assert not emu.alive


def test_rotor_plant_damps_towards_a_velocity_and_clamps_both_ways():
    plant = RotorPlant(2, 0.004)
    assert plant.joints == 2 and plant.substeps == 4  # defaults: 0.01 kg m^2, 18 N m
    plant.reset_state(np.zeros(2), np.array([0.0, 1.0]))
    plant.step(np.zeros(2), np.array([2.0, 0.0]), np.zeros(2), np.array([1.0, 1.0]),
               np.array([0.0, -100.0]))
    q, qd, tau = np.zeros(2), np.zeros(2), np.zeros(2)
    plant.read(q, qd, tau)
    # Joint 0: kd (2 - qd) pulls it up; joint 1: -100 N m clamped to -18 at every substep.
    dt, inertia = 0.001, 0.01
    v0 = 0.0
    for _ in range(4):
        v0 += (2.0 - v0) * dt / inertia
    assert qd[0] == pytest.approx(v0)
    assert tau[1] == pytest.approx(-18.0)
    assert qd[1] == pytest.approx(1.0 - 4 * 18.0 * dt / inertia)


def test_the_emulators_thread_is_a_daemon_named_for_its_bus():
    # A daemon: an emulator left running does not keep the process alive; named for where it
    # answers, so a thread listing (py-spy, faulthandler) says which emulator it is.
    bus = can.Bus(interface="virtual", channel="spec-thread-bus")
    own = MotorEmulator(bus, [1], ["AK80-9"], RotorPlant(1, PERIOD)).start()
    real_time, _ = in_process(mode="realtime", command_timeout_s=0)
    try:
        assert own._thread is not None and own._thread.daemon
        assert own._thread.name == "mit-emulator-Virtual bus channel spec-thread-bus"
        assert real_time._thread is not None and real_time._thread.daemon
        assert real_time._thread.name == "mit-emulator-in process"
    finally:
        own.stop()
        real_time.stop()


# -- errors set now or after ticks, waiting for frames handled ----------------------------------


def test_an_error_set_now_is_in_the_next_reply_and_one_after_a_tick_waits_for_that_tick():
    emu, sent = in_process(models=["AK80-9", "AK80-9"])
    try:
        emu.set_error(1, 5)  # now (after_ticks=0 is the default)
        emu.set_error(2, 6, after_ticks=1)
        for m in (1, 2):
            emu.handle(frame(m, ENTER_MOTOR_MODE))
        assert emu.stats.ticks == 0 and [m.data[7] for m in sent] == [5, 0]
        command = pack_command(0.0, 0.0, 0.0, 0.0, 0.0, "AK80-9")
        for m in (1, 2):
            emu.handle(frame(m, command))
        assert emu.stats.ticks == 1 and [m.data[7] for m in sent[-2:]] == [5, 6]
    finally:
        emu.stop()


def test_wait_handled_returns_when_the_frame_is_handled_not_before():
    bus = can.Bus(interface="virtual", channel="spec-wait-handled")
    host = can.Bus(interface="virtual", channel="spec-wait-handled")
    emu = MotorEmulator(bus, [1], ["AK80-9"], RotorPlant(1, PERIOD)).start()
    later = threading.Timer(0.05, lambda: host.send(frame(1, ENTER_MOTOR_MODE)))
    try:
        start = time.monotonic()
        later.start()
        assert emu.wait_handled(1, timeout=0.9)  # under a second: every part of it waited
        assert emu.handled == 1 and 0.04 < time.monotonic() - start < 0.9
        assert not emu.wait_handled(2, timeout=0.05)  # nothing more comes
    finally:
        later.join()
        emu.stop()
        host.shutdown()


# -- the real-time clock, on a simulated clock ------------------------------------------------


class SimulatedTime:
    """Stands for ``time`` in ``drivers.can.emulator.motors``: a clock that moves only when the
    emulator's clock thread sleeps, so its schedule is exact and the same on any host. The
    first sleep that starts at ``stall_at`` or later lasts ``stall_s`` longer (the host stalls
    the thread; a poll of no time, as the emulator reads the bus between steps, is not a
    sleep). Frames are handed in (``emu.handle``) at set instants while the thread sleeps
    through them, as another thread's frames come in on a real host. At ``until`` the clock
    stops moving, ``done`` is set, and the thread idles in real sleeps until stopped."""

    def __init__(self, until: float, stall_at: float = math.inf, stall_s: float = 0.0) -> None:
        self.now, self.until = 0.0, until
        self.stall_at, self.stall_s = stall_at, stall_s
        self.events: list[tuple[float, Callable[[], None]]] = []  # (instant, action), in order
        self.done = threading.Event()

    def monotonic(self) -> float:
        return self.now

    def wait_until(self, dt: float) -> float | None:
        """Where a wait of ``dt`` from now ends (the stall added to the first due); None at
        ``until``, after a short real sleep."""
        if self.now >= self.until:
            self.done.set()
            time.sleep(0.001)
            return None
        if self.now >= self.stall_at and dt > 0:  # a poll that does not wait is not the sleep
            dt, self.stall_at = dt + self.stall_s, math.inf
        return self.now + dt

    def sleep(self, dt: float) -> None:
        target = self.wait_until(dt)
        if target is None:
            return
        while self.events and self.events[0][0] <= target:
            at, action = self.events.pop(0)
            self.now = max(self.now, at)
            action()
        self.now = target


class TimedPlant(RotorPlant):
    """Rotors that note the simulated time of each step, us."""

    def __init__(self, sim: SimulatedTime) -> None:
        super().__init__(1, PERIOD)
        self.sim = sim
        self.times_us: list[int] = []

    def step(self, q_ref, qd_ref, kp, kd, tau_ff) -> None:  # type: ignore[override]
        super().step(q_ref, qd_ref, kp, kd, tau_ff)
        self.times_us.append(round(self.sim.now * 1e6))


class SimulatedBus:
    """A CAN bus on ``SimulatedTime`` for an emulator that reads a bus of its own (the thread
    of ``malc emulate``): ``recv`` waits simulated time and ends at a frame's instant with an
    ENTER_MOTOR_MODE frame; what the emulator sends is noted with its time (us)."""

    channel_info = "simulated bus"

    def __init__(self, sim: SimulatedTime, frames_at: tuple[float, ...]) -> None:
        self.sim, self.frames = sim, sorted(frames_at)
        self.sent: list[tuple[int, can.Message]] = []

    def recv(self, timeout: float | None = None) -> can.Message | None:
        sim = self.sim
        target = sim.wait_until(timeout or 0.0)
        if target is None:
            return None
        if self.frames and self.frames[0] <= target:
            sim.now = max(sim.now, self.frames.pop(0))
            return frame(1, ENTER_MOTOR_MODE)
        sim.now = target
        return None

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((round(self.sim.now * 1e6), msg))

    def shutdown(self) -> None:
        pass


WHERE = ["in process", "on its own bus"]


def simulated_clock(monkeypatch, where: str, until: float, stall_at: float = math.inf,
                    stall_s: float = 0.0, frames_at: tuple[float, ...] = (),
                    plant_type: type[TimedPlant] = TimedPlant, **kwargs: object):
    """A real-time emulator on ``SimulatedTime`` run to ``until``, in process (its clock
    thread; frames handed in) or on a bus of its own (its reading thread), with an
    ENTER_MOTOR_MODE frame at each of ``frames_at``; its plant, and the replies sent, each with
    its simulated time (us)."""
    import drivers.can.emulator.motors as emulator_module

    sim = SimulatedTime(until, stall_at, stall_s)
    monkeypatch.setattr(emulator_module, "time", sim)
    plant = plant_type(sim)
    bus = SimulatedBus(sim, frames_at) if where == "on its own bus" else None
    emu = MotorEmulator(bus, [1], ["AK80-9"], plant, mode="realtime",  # type: ignore[arg-type]
                        command_timeout_s=0, **kwargs)  # type: ignore[arg-type]
    if bus is None:
        sent: list[tuple[int, can.Message]] = []
        emu.connect(lambda msg: sent.append((round(sim.now * 1e6), msg)))
        sim.events = [(at, lambda: emu.handle(frame(1, ENTER_MOTOR_MODE))) for at in frames_at]
    else:
        sent = bus.sent
    emu.start()
    try:
        assert sim.done.wait(10.0), "the simulated clock stopped moving (a thread that spins)"
        assert emu.error is None
    finally:
        emu.stop()
    return plant, sent


def ms(*steps: int) -> list[int]:
    return [1000 * k for k in steps]


@pytest.mark.parametrize("where", WHERE)
def test_the_clock_steps_the_plant_once_a_period_from_a_period_after_start(monkeypatch, where):
    plant, _ = simulated_clock(monkeypatch, where, 0.0205)  # the last sleep ends at 21 ms
    assert plant.times_us == ms(*range(1, 22))


@pytest.mark.parametrize("where", WHERE)
def test_a_stall_shorter_than_ten_periods_is_made_up_at_once(monkeypatch, where):
    # The sleep after step 10 ends 5 ms late, at 16 ms: steps 11 to 16 are due and run at
    # once; step 17 on time.
    plant, _ = simulated_clock(monkeypatch, where, 0.0205, stall_at=0.010, stall_s=0.005)
    assert plant.times_us == ms(*range(1, 11)) + [16000] * 6 + ms(*range(17, 22))


@pytest.mark.parametrize("where", WHERE)
def test_a_longer_stall_is_not_made_up_the_clock_goes_on_from_where_it_is(monkeypatch, where):
    # The sleep after step 10 ends 100 ms late, at 111 ms: one step then, then one a period
    # from there, no burst of a hundred.
    plant, _ = simulated_clock(monkeypatch, where, 0.1135, stall_at=0.010, stall_s=0.100)
    assert plant.times_us == ms(*range(1, 11)) + ms(111, 112, 113, 114)


@pytest.mark.parametrize("where", WHERE)
def test_a_delayed_reply_is_sent_at_its_time_between_plant_steps(monkeypatch, where):
    # A frame at 2.5 ms, its reply delayed 1.3 ms: sent at 3.8 ms, not at the 4 ms step (in
    # process the frame's arrival does not wake the sleeping clock: it comes from another
    # thread; on its own bus it ends the thread's wait).
    faults = EmulatorFaults(delay=1.0, delay_us=1300)
    _, sent = simulated_clock(monkeypatch, where, 0.0055, frames_at=(0.0025,), faults=faults)
    assert [at for at, _ in sent] == [3800]
    assert sent[0][1].data[0] == 1


class SlowPlant(TimedPlant):
    """Rotors whose every step takes a whole period of the host's time (a loaded host)."""

    def step(self, q_ref, qd_ref, kp, kd, tau_ff) -> None:  # type: ignore[override]
        super().step(q_ref, qd_ref, kp, kd, tau_ff)
        self.sim.now += PERIOD


def test_a_motor_whose_every_step_takes_a_period_still_answers_its_bus(monkeypatch):
    # Each step ends when the next is due, so the clock is always behind: the frame at 2.5 ms
    # is answered right after the step that follows it, where a loop that only steps while
    # behind never read its bus again (a 20 kHz enable on a loaded host: motors "silent").
    plant, sent = simulated_clock(monkeypatch, "on its own bus", 0.0055, frames_at=(0.0025,),
                                  plant_type=SlowPlant)
    assert [at for at, _ in sent] == [3000]
    assert sent[0][1].data[0] == 1
    assert plant.times_us[:4] == ms(1, 2, 3, 4)  # back to back, each a period long


class FailingPlant(RotorPlant):
    """Rotors whose step fails (a physics engine that lost its server)."""

    def step(self, q_ref, qd_ref, kp, kd, tau_ff) -> None:  # type: ignore[override]
        raise RuntimeError("plant lost")


def test_a_failure_in_the_emulators_thread_is_kept_for_the_driver_and_the_thread_ends():
    emu = MotorEmulator(None, [1], ["AK80-9"], FailingPlant(1, PERIOD), mode="realtime",
                        command_timeout_s=0)
    emu.connect(lambda msg: None)
    emu.start()
    try:
        deadline = time.monotonic() + 5.0
        while emu.alive and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not emu.alive
        assert isinstance(emu.error, RuntimeError) and str(emu.error) == "plant lost"
    finally:
        emu.stop()


def test_the_emulators_counts_say_what_each_frame_was():
    # Two special frames, three commands counted (a fourth, to a motor in error, is not), two
    # frames too short to be either; modes are plain booleans, also of a motor out of motor
    # mode by its own error.
    emu, _ = in_process(models=["AK80-9", "AK80-9"])
    try:
        command = pack_command(0.0, 0.0, 0.0, 0.0, 0.0, "AK80-9")
        emu.handle(frame(1, ENTER_MOTOR_MODE))
        emu.handle(frame(1, command))
        emu.handle(frame(2, command))
        emu.handle(frame(1, b"\x01\x02"))
        emu.handle(frame(2, b"\x03"))
        emu.set_error(2, 7)
        emu.handle(frame(2, command))
        emu.handle(frame(1, command))
        emu.handle(frame(1, EXIT_MOTOR_MODE))
        stats = emu.stats
        assert (stats.specials, stats.commands, stats.ignored) == (2, 3, 2)
        assert emu.in_motor_mode(1) is False and emu.in_motor_mode(2) is False
    finally:
        emu.stop()
