"""The motor emulator as a python-can bus (``drivers.can.emulator.bus``, interface
``malc-emulator``), opened through python-can's own ``can.Bus`` as a user would.
"""

from __future__ import annotations

import time
import uuid

import can
import pytest

from drivers.can.emulator import MotorEmulator, RotorPlant
from drivers.can.emulator.bus import EmulatorBus, serve, served
from drivers.can.mit import ENTER_MOTOR_MODE, pack_command, unpack_reply


class ClosingPlant(RotorPlant):
    def __init__(self) -> None:
        super().__init__(2, 0.001)
        self.closed = 0

    def close(self) -> None:
        self.closed += 1


def serve_two(mode: str = "lockstep") -> tuple[str, list[MotorEmulator], list[ClosingPlant]]:
    name = f"spec-emu-{uuid.uuid4().hex[:8]}"
    built: list[MotorEmulator] = []
    plants: list[ClosingPlant] = []

    def make() -> MotorEmulator:
        plants.append(ClosingPlant())
        built.append(MotorEmulator(None, [1, 2], ["AK80-9", "AK10-9"], plants[-1], mode=mode))
        return built[-1]

    serve(name, make)
    return name, built, plants


def msg(motor_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=motor_id, data=data, is_extended_id=False)


def test_a_channel_nobody_serves_is_refused_naming_it():
    name = f"spec-unserved-{uuid.uuid4().hex[:8]}"
    assert not served(name)
    with pytest.raises(can.CanInitializationError) as error:
        can.Bus(interface="malc-emulator", channel=name)
    assert str(error.value) == (
        f"no motor emulator serves channel {name!r} (drivers.can.emulator.bus.serve)")


def test_each_bus_opened_builds_starts_and_stops_its_own_emulator():
    name, built, plants = serve_two()
    assert served(name)
    first = can.Bus(interface="malc-emulator", channel=name)
    second = can.Bus(interface="malc-emulator", channel=name)
    try:
        assert isinstance(first, EmulatorBus) and len(built) == 2
        assert first.emulator is built[0] and second.emulator is built[1]
        assert first.channel_info == f"malc motor emulator on {name!r}"
        assert built[0].alive and built[1].alive
    finally:
        first.shutdown()
    assert not built[0].alive and plants[0].closed == 1
    assert built[1].alive and plants[1].closed == 0
    second.shutdown()
    assert plants[1].closed == 1


def test_send_is_answered_before_it_returns_and_replies_carry_the_time_they_came():
    name, built, _ = serve_two()
    with can.Bus(interface="malc-emulator", channel=name) as bus:
        before = time.time()
        bus.send(msg(1, ENTER_MOTOR_MODE))
        reply = bus.recv(timeout=0.0)  # no waiting: the reply is queued already
        assert reply is not None and reply.data[0] == 1 and reply.arbitration_id == 0
        assert before <= reply.timestamp <= time.time()
        assert bus.recv(timeout=0.0) is None
        # lockstep: a command to each motor, then both replies, in order
        bus.send(msg(1, pack_command(0.1, 0, 5, 1, 0, "AK80-9")))
        assert bus.recv(timeout=0.0) is None  # motor 2 has not had its command
        bus.send(msg(2, pack_command(0.1, 0, 5, 1, 0, "AK10-9")))
        got = [bus.recv(timeout=0.0), bus.recv(timeout=0.0)]
        assert [m.data[0] for m in got if m is not None] == [1, 2]
        assert built[0].stats.ticks == 1


def test_everything_on_the_bus_is_on_the_virtual_bus_of_its_name_and_other_nodes_reach_the_host():
    name, _, _ = serve_two()
    tap = can.Bus(interface="virtual", channel=name)
    try:
        with can.Bus(interface="malc-emulator", channel=name) as bus:
            bus.send(msg(2, ENTER_MOTOR_MODE))
            seen = [tap.recv(timeout=1.0), tap.recv(timeout=1.0)]
            assert [(m.arbitration_id, bytes(m.data)) for m in seen] == [
                (2, ENTER_MOTOR_MODE), (0, bytes(seen[1].data))]
            assert unpack_reply(bytes(seen[1].data), "AK10-9")[0] == 2
            assert bus.recv(timeout=0.0).data[0] == 2  # the reply itself
            tap.send(msg(0x555, b"\x01\x02"))  # another node's frame
            other = bus.recv(timeout=1.0)
            assert other is not None and other.arbitration_id == 0x555
            assert bytes(other.data) == b"\x01\x02"
    finally:
        tap.shutdown()


def test_recv_waits_for_its_timeout_and_no_longer():
    name, _, _ = serve_two()
    with can.Bus(interface="malc-emulator", channel=name) as bus:
        start = time.monotonic()
        assert bus.recv(timeout=0.05) is None
        waited = time.monotonic() - start
        assert 0.05 <= waited < 1.0


def test_a_reply_sent_from_the_emulators_clock_wakes_a_waiting_recv():
    # Real time: the emulator's own thread sends a delayed reply while the host waits in recv.
    name = f"spec-emu-rt-{uuid.uuid4().hex[:8]}"
    made: list[MotorEmulator] = []

    def make() -> MotorEmulator:
        made.append(MotorEmulator(None, [1], ["AK80-9"], RotorPlant(1, 0.001), mode="realtime",
                                  command_timeout_s=0))
        made[-1].set_faults(delay=1.0)
        made[-1]._delay_s = 0.05
        return made[-1]

    serve(name, make)
    with can.Bus(interface="malc-emulator", channel=name) as bus:
        bus.send(msg(1, ENTER_MOTOR_MODE))
        assert bus.recv(timeout=0.0) is None  # delayed, not lost
        reply = bus.recv(timeout=2.0)
        assert reply is not None and reply.data[0] == 1
        assert made[0].stats.delayed == 1


def test_a_failed_emulator_makes_send_fail_naming_the_failure():
    name, built, _ = serve_two()
    with can.Bus(interface="malc-emulator", channel=name) as bus:
        built[0].error = RuntimeError("plant exploded")
        with pytest.raises(can.CanOperationError) as error:
            bus.send(msg(1, ENTER_MOTOR_MODE))
        assert str(error.value) == (
            "the motor emulator failed: RuntimeError('plant exploded')")


def test_an_emulator_that_cannot_start_leaves_no_bus_open():
    name = f"spec-emu-bad-{uuid.uuid4().hex[:8]}"

    def make() -> MotorEmulator:
        raise ValueError("no such arm")

    serve(name, make)
    with pytest.raises(ValueError, match="no such arm"):
        can.Bus(interface="malc-emulator", channel=name)
    # the mirror was shut down: a fresh virtual bus of that name hears nothing left over
    tap = can.Bus(interface="virtual", channel=name)
    try:
        assert tap.recv(timeout=0.0) is None
    finally:
        tap.shutdown()


@pytest.mark.parametrize("timeout", [None, 5.0])
def test_recv_waits_for_another_nodes_frame_and_ends_when_it_comes(timeout):
    # No timeout: recv blocks until the frame; a long one: it ends at the frame, not at the
    # timeout. Frames from other nodes come on the mirror, polled every millisecond: the
    # frame is not left waiting (0.5 s: a loaded host's bound).
    import threading

    name, _, _ = serve_two()
    tap = can.Bus(interface="virtual", channel=name)
    try:
        with can.Bus(interface="malc-emulator", channel=name) as bus:
            later = threading.Timer(0.05, lambda: tap.send(msg(0x123, b"\x07")))
            start = time.monotonic()
            later.start()
            got = bus.recv(timeout=timeout)
            waited = time.monotonic() - start
            later.join()
            assert got is not None and got.arbitration_id == 0x123
            assert waited < 0.5
    finally:
        tap.shutdown()


def test_a_bus_with_filters_gets_only_the_frames_they_admit():
    # The bus filters nothing itself: python-can's recv applies the filters to every frame,
    # the emulator's replies and other nodes' frames alike.
    name, _, _ = serve_two()
    tap = can.Bus(interface="virtual", channel=name)
    try:
        with can.Bus(interface="malc-emulator", channel=name,
                     can_filters=[{"can_id": 0x555, "can_mask": 0x7FF}]) as bus:
            bus.send(msg(1, ENTER_MOTOR_MODE))  # its reply (id 0) is queued, not admitted
            assert bus.recv(timeout=0.02) is None
            tap.send(msg(0x123, b"\x01"))
            tap.send(msg(0x555, b"\x02"))
            got = bus.recv(timeout=1.0)
            assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x555, b"\x02")
            assert bus.recv(timeout=0.02) is None
    finally:
        tap.shutdown()


def test_a_recv_that_waits_for_nothing_sleeps_through_its_timeout():
    # No traffic for 0.3 s: the bus waits on its condition (woken each millisecond to look at
    # the mirror) and python-can's recv does not call it again and again. A loop that spins
    # would spend most of the time waited on the CPU; the bound leaves a loaded host room.
    name, _, _ = serve_two()
    with can.Bus(interface="malc-emulator", channel=name) as bus:
        cpu, start = time.process_time(), time.monotonic()
        assert bus.recv(timeout=0.3) is None
        cpu, waited = time.process_time() - cpu, time.monotonic() - start
    assert waited >= 0.3 and cpu < 0.25 * waited, (cpu, waited)
