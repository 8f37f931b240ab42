"""The motor emulator speaks the firmware's behaviour on python-can's virtual bus
(drivers/can/PROTOCOL.md).

A plain python-can bus plays the host, so these tests see exactly the frames on the wire.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator

import can
import numpy as np
import pytest

from drivers.can.config import EmulatorFaults
from drivers.can.emulator import MotorEmulator, RotorPlant, emulator_for
from drivers.can.mit import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    MOTOR_MODELS,
    ZERO_POSITION,
    pack_command,
    reply_status,
    unpack_reply,
)
from runtime.config import load_config
from runtime.control.hardware import build_driver, emulator_plant

MODELS = ["AK10-9", "AK80-9"]
IDS = [1, 2]


def channel() -> str:
    return f"test-emu-{uuid.uuid4().hex}"


class Host:
    """The host's end of the bus: send frames, read replies."""

    def __init__(self, name: str) -> None:
        self.bus = can.Bus(interface="virtual", channel=name)

    def send(self, motor_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=motor_id, data=data, is_extended_id=False))

    def replies(self, count: int, timeout: float = 2.0) -> list[can.Message]:
        out = []
        end = time.monotonic() + timeout
        while len(out) < count and time.monotonic() < end:
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                out.append(msg)
        return out

    def quiet(self, timeout: float = 0.1) -> bool:
        return self.bus.recv(timeout=timeout) is None


@pytest.fixture
def rig() -> Iterator[tuple[MotorEmulator, Host]]:
    name = channel()
    emu = MotorEmulator(
        can.Bus(interface="virtual", channel=name),
        IDS,
        MODELS,
        RotorPlant(2, 0.001, inertia=0.05, torque_limit=[65.0, 18.0]),
        mode="lockstep",
    )
    host = Host(name)
    with emu:
        yield emu, host
    host.bus.shutdown()


def command(p: float, v: float, kp: float, kd: float, t: float, j: int) -> bytes:
    return pack_command(p, v, kp, kd, t, MODELS[j])


def tick(emu: MotorEmulator, host: Host, frames: list[bytes]) -> list[tuple]:
    """One lockstep tick: a command to each motor, both replies decoded (in motor order)."""
    for j, data in enumerate(frames):
        host.send(IDS[j], data)
    replies = host.replies(len(frames))
    assert len(replies) == len(frames)
    decoded = {}
    for msg in replies:
        mid = msg.data[0]
        decoded[mid] = unpack_reply(msg.data, MODELS[IDS.index(mid)])
    return [decoded[m] for m in IDS]


def test_answers_special_frames_and_ignores_wrong_lengths(rig) -> None:
    emu, host = rig
    for frame in (ENTER_MOTOR_MODE, ZERO_POSITION, EXIT_MOTOR_MODE):
        host.send(2, frame)
        (reply,) = host.replies(1)
        assert reply.arbitration_id == 0 and reply.data[0] == 2 and len(reply.data) == 8
        assert reply_status(reply.data) == (30, 0)
    host.send(1, b"\x00\x01\x02")
    assert host.quiet()
    assert emu.stats.ignored == 1
    assert emu.stats.ticks == 0  # special frames do not advance lockstep time


def test_lockstep_advances_only_when_every_motor_has_its_command(rig) -> None:
    emu, host = rig
    host.send(1, command(0, 0, 0, 0, 0, 0))
    assert host.quiet(0.2)  # motor 2 has no command yet: no step, no reply
    assert emu.stats.ticks == 0
    host.send(2, command(0, 0, 0, 0, 0, 1))
    assert len(host.replies(2)) == 2
    assert emu.stats.ticks == 1


def test_commands_act_only_in_motor_mode_and_are_remembered(rig) -> None:
    emu, host = rig
    push = [command(0, 0, 0, 0, 5.0, 0), command(0, 0, 0, 0, 5.0, 1)]
    for _ in range(20):
        state = tick(emu, host, push)
    assert all(abs(p) < 1e-3 for _, p, _, _ in state)  # out of motor mode: no torque
    # Entering motor mode applies the remembered command: the kick drivers/can/PROTOCOL.md warns of.
    for j in range(2):
        host.send(IDS[j], ENTER_MOTOR_MODE)
    host.replies(2)
    assert emu.command_of(1)[4] == pytest.approx(5.0, abs=MOTOR_MODELS["AK10-9"].torque_step())
    state = tick(emu, host, push)
    assert state[0][3] == pytest.approx(5.0, abs=0.05) and state[0][2] > 0
    # Exit zeroes the command.
    host.send(1, EXIT_MOTOR_MODE)
    host.replies(1)
    assert emu.command_of(1) == (0.0, 0.0, 0.0, 0.0, 0.0)
    assert not emu.in_motor_mode(1) and emu.in_motor_mode(2)


def test_motor_law_uses_the_quantised_command(rig) -> None:
    emu, host = rig
    for j in range(2):
        host.send(IDS[j], ENTER_MOTOR_MODE)
    host.replies(2)
    # kp 101 toward 0.5 rad from 0: 101 * 4095 / 500 = 827.19 -> 827, decoded 100.977 N m/rad.
    frames = [command(0.5, 0, 101.0, 0, 0, 0), command(0.5, 0, 101.0, 0, 0, 1)]
    state = tick(emu, host, frames)
    p_des, _, kp, _, t_ff = emu.command_of(1)
    assert kp == 827 * 500 / 4095
    # The reported torque is the law of the last substep (the rotor moved about 0.4 mrad in
    # the period), quantised to one count of the AK10-9's +-65 N m.
    expected = kp * (p_des - emu.plant_state()[0][0]) + t_ff
    assert state[0][3] == pytest.approx(expected, abs=0.1)
    # Zero feedforward is not representable: the motor acts on 2047 counts, -0.0044 N m.
    assert emu.command_of(2)[4] == 2047 * 36 / 4095 - 18


def test_zero_position_and_wrap(rig) -> None:
    emu, host = rig
    emu.set_state([12.6, 1.0])
    host.send(1, ENTER_MOTOR_MODE)
    host.send(2, ZERO_POSITION)
    replies = {m.data[0]: unpack_reply(m.data, MODELS[m.data[0] - 1]) for m in host.replies(2)}
    assert replies[1][1] == pytest.approx(12.6 - 25.0, abs=1e-3)  # wrapped: about -12.4
    assert replies[2][1] == pytest.approx(0.0, abs=1e-3)  # the present position reads 0


def test_realtime_clock_and_command_timeout() -> None:
    name = channel()
    emu = MotorEmulator(
        can.Bus(interface="virtual", channel=name),
        IDS,
        MODELS,
        RotorPlant(2, 0.001),
        mode="realtime",
        command_timeout_s=0.02,
    )
    host = Host(name)
    with emu:
        for j in range(2):
            host.send(IDS[j], ENTER_MOTOR_MODE)
            host.send(IDS[j], command(1.0, 0, 50.0, 1.0, 0.0, j))
        assert len(host.replies(4)) == 4  # real time: answered at once
        # Its own clock advances the plant, and 20 ms without a command times each motor out
        # (how soon on a loaded host is the host's: waited for, not slept).
        deadline = time.monotonic() + 30
        while not (emu.stats.ticks > 50 and emu.stats.timeouts == 2):
            assert time.monotonic() < deadline, emu.stats
            time.sleep(0.01)
        assert emu.stats.timeouts == 2
        assert emu.command_of(1) == (0.0, 0.0, 0.0, 0.0, 0.0)
        assert emu.in_motor_mode(1) and emu.in_motor_mode(2)  # stays in motor mode
    host.bus.shutdown()


def _run_with_faults(faults: EmulatorFaults, ticks: int) -> tuple[list[bytes], MotorEmulator]:
    name = channel()
    emu = MotorEmulator(
        can.Bus(interface="virtual", channel=name),
        IDS,
        MODELS,
        RotorPlant(2, 0.001),
        faults=faults,
    )
    host = Host(name)
    seen: list[bytes] = []
    with emu:
        for _ in range(ticks):
            before = emu.handled
            for j in range(2):
                host.send(IDS[j], command(0.2, 0, 20.0, 0.5, 0.0, j))
            assert emu.wait_handled(before + 2, 2.0)
            while (msg := host.bus.recv(timeout=0.0)) is not None:
                seen.append(bytes(msg.data))
    host.bus.shutdown()
    return seen, emu


def test_dropped_replies_are_seeded_and_never_resent() -> None:
    faults = EmulatorFaults(drop=0.1, seed=4)
    seen, emu = _run_with_faults(faults, 300)
    assert emu.stats.dropped + len(seen) == 600
    assert 30 <= emu.stats.dropped <= 90
    again, _ = _run_with_faults(faults, 300)
    assert again == seen  # lockstep with a seeded RNG: the same frames, byte for byte


def test_corrupt_delay_error_and_silence() -> None:
    seen, emu = _run_with_faults(EmulatorFaults(corrupt=0.2, seed=1), 100)
    bad = [d for d in seen if len(d) != 8 or d[0] not in IDS]
    assert len(bad) == emu.stats.corrupted > 0
    seen, emu = _run_with_faults(EmulatorFaults(delay=0.2, seed=1), 100)
    # Late, not lost: each comes one tick later (only a last tick's may still be held).
    assert emu.stats.delayed > 0 and len(seen) == emu.stats.replies >= 198
    assert any(seen[i][0] == seen[i + 1][0] for i in range(len(seen) - 1))  # out of turn
    seen, emu = _run_with_faults(EmulatorFaults(error_motor=2, error_code=2, error_after=10), 20)
    codes = [(d[0], d[7]) for d in seen]
    assert (2, 2) in codes and (1, 2) not in codes
    assert codes[:18] == [(1, 0), (2, 0)] * 9 and codes[19] == (2, 2)  # from the 10th tick on
    assert not emu.in_motor_mode(2)
    seen, emu = _run_with_faults(EmulatorFaults(silent=[1]), 10)
    assert {d[0] for d in seen} == {2} and emu.stats.silenced == 10


def test_pybullet_arm_behind_the_motors_falls_without_torque() -> None:
    config = load_config("can-emulated").replace(**{"driver.mit_can.channel": channel()})
    name = config.driver.settings.channel
    emu = emulator_for(*plant_of(config), can.Bus(interface="virtual", channel=name))
    host = Host(name)
    zero = [command(0, 0, 0, 0, 0, j) for j in range(2)]
    with emu:
        for _ in range(200):
            state = tick(emu, host, zero)
    host.bus.shutdown()
    # Out of motor mode in the vertical plane, the arm held level at 0 drops under gravity.
    assert state[0][1] < -0.1
    q, qd, _ = emu.plant_state()
    assert state[0][1] == pytest.approx(q[0], abs=MOTOR_MODELS["AK10-9"].position_step())
    assert np.all(np.isfinite(qd))


def test_emulate_serves_a_driver_until_stopped() -> None:
    """``serve`` answers every frame a driver sends until it is stopped, then returns its counts.

    Deterministic on a loaded host: the driver waits up to 100 ms for each answer (the real-time
    emulator answers a frame as it arrives, so only a stalled machine comes near that), and the
    counts asserted are of frames, not of time.
    """
    import threading

    from drivers.base import JointCommand, JointState
    from runtime.cli.emulate import bus_of, serve

    config = load_config("can-emulated").replace(
        **{
            "driver.mit_can.channel": channel(),
            "driver.mit_can.max_missed": 1000,
            "driver.mit_can.reply_timeout_us": 100_000,
            "driver.mit_can.enable_timeout_ms": 5_000,
        }
    )
    # The config's virtual bus is in-process only: malc-local on its channel, the one a run
    # with --interface malc-local opens; another interface without a channel: vcan0.
    assert bus_of(config, None, None) == (
        "malc-local", config.driver.settings.channel, 1_000_000)
    assert bus_of(config, "socketcan", None) == ("socketcan", "vcan0", 1_000_000)
    assert bus_of(config, "virtual", "x", 500_000) == ("virtual", "x", 500_000)
    stop, ready = threading.Event(), threading.Event()
    result: dict = {}
    server = threading.Thread(
        target=lambda: result.update(
            serve(
                config,
                "virtual",
                config.driver.settings.channel,
                stop,
                on_ready=lambda _: ready.set(),
            )
        )
    )
    server.start()
    try:
        assert ready.wait(30)
        driver = build_driver(config.replace(**{"driver.mit_can.emulator": False}))
        with driver:
            assert driver.emulator is None
            driver.enable()
            state = JointState.zeros(2)
            hold = JointCommand(
                np.zeros(2),
                np.zeros(2),
                np.array([100.0, 40.0]),
                np.array([5.0, 2.0]),
                np.array([19.6, 4.9]),
            )
            for _ in range(100):
                driver.read(state)
                driver.write(hold)
            assert driver.missed_replies == 0
        assert server.is_alive()  # serves until told to stop, not until a driver leaves
    finally:
        stop.set()
        server.join(10)
    assert not server.is_alive()
    # Enable (zero, enter, zero), 100 ticks, close (damping, exit, zero), two motors: every
    # frame of the session reached the emulator and was answered.
    assert result["frames"] == result["replies"] == 2 * (3 + 100 + 3)
    assert result["ticks"] > 0  # its own clock ran the plant


def test_emulate_command_exits_2_on_a_bus_it_cannot_open() -> None:
    import subprocess
    import sys

    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "runtime",
            "emulate",
            "--interface",
            "socketcan",
            "--channel",
            "nosuchcan9",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "cannot open CAN bus socketcan:nosuchcan9" in lines[0]
    assert "Traceback" not in done.stderr


def test_emulate_command_stops_cleanly_on_sigterm() -> None:
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "runtime",
            "emulate",
            "--interface",
            "virtual",
            "--channel",
            channel(),
        ],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        first = proc.stderr.readline()
        assert "malc emulate: motors 1 (AK10-9), 2 (AK80-9) on virtual:" in first
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130  # runtime/DESIGN.md: stopped by a signal after a clean stop
    assert "stopped after" in rest


def test_emulate_process_answers_a_driver_over_vcan() -> None:
    import signal
    import subprocess
    import sys

    from drivers.base import JointCommand, JointState

    try:
        probe = can.Bus(interface="socketcan", channel="vcan0")
    except (OSError, can.CanError, ImportError):
        pytest.skip("no socketcan vcan0 on this host")
    probe.shutdown()
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime", "emulate", "can-emulated", "--interface", "socketcan",
         "--channel", "vcan0"],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        assert "on socketcan:vcan0" in proc.stderr.readline()
        config = load_config("can-emulated").replace(
            **{
                "driver.mit_can.interface": "socketcan",
                "driver.mit_can.channel": "vcan0",
                "driver.mit_can.emulator": False,
                "driver.mit_can.max_missed": 1000,
            }
        )
        driver = build_driver(config)
        with driver:
            driver.enable()
            state = JointState.zeros(2)
            hold = JointCommand(
                np.zeros(2),
                np.zeros(2),
                np.array([100.0, 40.0]),
                np.array([5.0, 2.0]),
                np.array([19.6, 4.9]),
            )
            for _ in range(200):
                time.sleep(0.001)
                driver.read(state)
                driver.write(hold)
            assert driver.missed_replies < 100
            assert np.abs(state.q).max() < 0.05
    finally:
        proc.send_signal(signal.SIGTERM)
        _, rest = proc.communicate(timeout=30)
    # As on the virtual bus above: a signal after a clean stop is exit 130 (runtime/DESIGN.md).
    assert proc.returncode == 130
    assert "stopped after" in rest


def plant_of(cfg):
    """The CAN settings and the emulated arm of ``cfg``, as ``emulator_for`` takes them."""
    return cfg.driver.settings, emulator_plant(cfg, cfg.driver.settings)()
