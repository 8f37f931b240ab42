"""The MIT protocol codec: byte-exact vectors worked out by hand from drivers/can/PROTOCOL.md.

``to_uint(x, lo, hi, bits) = int((x - lo) * (2**bits - 1) / (hi - lo))``; the working for each
vector is in its comment.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.can.mit import (
    ENTER_MOTOR_MODE,
    EXIT_MOTOR_MODE,
    MOTOR_MODELS,
    ZERO_POSITION,
    CommandPacker,
    MotorError,
    MotorRanges,
    ReplyUnpacker,
    error_reason,
    is_special,
    pack_command,
    pack_reply,
    reply_status,
    unpack_command,
    unpack_reply,
)


def test_special_frames_are_the_protocols_bytes() -> None:
    assert ENTER_MOTOR_MODE == bytes.fromhex("FFFFFFFFFFFFFFFC")
    assert EXIT_MOTOR_MODE == bytes.fromhex("FFFFFFFFFFFFFFFD")
    assert ZERO_POSITION == bytes.fromhex("FFFFFFFFFFFFFFFE")


def test_model_table() -> None:
    ak10 = MOTOR_MODELS["AK10-9"]
    assert (ak10.p_min, ak10.p_max, ak10.v_max, ak10.t_max) == (-12.5, 12.5, 50.0, 65.0)
    assert (ak10.kp_max, ak10.kd_max) == (500.0, 5.0)
    assert MOTOR_MODELS["AK80-64"].v_max == 8.0 and MOTOR_MODELS["AK80-64"].t_max == 144.0
    assert MOTOR_MODELS["AK80-6"].v_max == 76.0 and MOTOR_MODELS["AK80-6"].t_max == 12.0
    assert set(MOTOR_MODELS) == {"AK10-9", "AK60-6", "AK70-10", "AK80-6", "AK80-9", "AK80-64"}


def test_command_vector_ak80_9() -> None:
    # p  = (1.0 + 12.5) * 65535 / 25  = 35388.9  -> 35388 = 0x8A3C
    # v  = (-2.0 + 50)  * 4095 / 100  = 1965.6   -> 1965  = 0x7AD
    # kp = 100 * 4095 / 500           = 819      -> 0x333
    # kd = 1.5 * 4095 / 5             = 1228.5   -> 1228  = 0x4CC
    # t  = (3.0 + 18) * 4095 / 36     = 2388.75  -> 2388  = 0x954
    # bytes: 8A 3C | 7A | D3 | 33 | 4C | C9 | 54
    assert pack_command(1.0, -2.0, 100.0, 1.5, 3.0, "AK80-9") == bytes.fromhex("8A3C7AD3334CC954")


def test_zero_command_ak80_9() -> None:
    # p = 12.5 * 65535 / 25 = 32767.5 -> 0x7FFF; v = 50 * 4095 / 100 = 2047.5 -> 0x7FF;
    # kp = kd = 0; t = 18 * 4095 / 36 = 2047.5 -> 0x7FF
    assert pack_command(0.0, 0.0, 0.0, 0.0, 0.0, "AK80-9") == bytes.fromhex("7FFF7FF0000007FF")


def test_reply_vector_ak10_9_with_temperature_and_error() -> None:
    # p = (-0.5 + 12.5) * 65535 / 25 = 31456.8 -> 31456 = 0x7AE0
    # v = (3.0 + 50) * 4095 / 100    = 2170.35 -> 2170  = 0x87A
    # t = (-10 + 65) * 4095 / 130    = 1732.5  -> 1732  = 0x6C4
    # bytes: 01 | 7A E0 | 87 | A6 | C4 | 28 (40 deg C) | 02 (over-current)
    data = pack_reply(1, -0.5, 3.0, -10.0, "AK10-9", temperature=40, error=2)
    assert data == bytes.fromhex("017AE087A6C42802")
    motor_id, p, v, t = unpack_reply(data, "AK10-9")
    assert motor_id == 1
    assert p == pytest.approx(31456 * 25 / 65535 - 12.5, abs=1e-12)
    assert v == pytest.approx(2170 * 100 / 4095 - 50, abs=1e-12)
    assert t == pytest.approx(1732 * 130 / 4095 - 65, abs=1e-12)
    assert reply_status(data) == (40, 2)
    assert MotorError(2).reason == "over-current"
    assert error_reason(6) == "phase-current-unbalance"
    assert error_reason(99) == "unknown error code 99"


def test_six_byte_reply() -> None:
    # zero state on an AK80-9: p 0x7FFF, v 0x7FF, t 0x7FF
    data = pack_reply(3, 0.0, 0.0, 0.0, "AK80-9")
    assert data == bytes.fromhex("037FFF7FF7FF")
    assert reply_status(data) is None
    assert unpack_reply(data, "AK80-9")[0] == 3


def test_clamped_before_packing() -> None:
    # Beyond the range the firmware would wrap the integer; clamped, p = 20 is 0xFFFF.
    assert pack_command(20.0, 0.0, 0.0, 0.0, 0.0, "AK80-9") == bytes.fromhex("FFFF7FF0000007FF")
    assert pack_command(-20.0, 0.0, 0.0, 0.0, 0.0, "AK80-9") == bytes.fromhex("00007FF0000007FF")
    # kd 8 -> 5 (0xFFF), t -30 -> -18 (0x000), kp -1 -> 0
    assert pack_command(0.0, 0.0, -1.0, 8.0, -30.0, "AK80-9") == bytes.fromhex("7FFF7FF000FFF000")
    with pytest.raises(ValueError):
        pack_command(np.nan, 0.0, 0.0, 0.0, 0.0, "AK80-9")
    with pytest.raises(ValueError):
        CommandPacker(["AK80-9"]).pack([0.0], [np.nan], [0.0], [0.0], [0.0])


def test_special_frame_guard() -> None:
    # Saturated everywhere would be FF x8; the position is lowered by one count.
    saturated = pack_command(99.0, 99.0, 999.0, 99.0, 99.0, "AK80-9")
    assert saturated == bytes.fromhex("FFFEFFFFFFFFFFFF")
    # t = 16: (34) * 4095 / 36 = 3867.5 -> 0xF1B: b6 would be FF, so the guard acts.
    assert pack_command(99, 99, 999, 99, 16.0, "AK80-9") == bytes.fromhex("FFFEFFFFFFFFFF1B")
    # t = 15: 33 * 4095 / 36 = 3753.75 -> 0xEA9: b6 = FE, not special, left alone.
    assert pack_command(99, 99, 999, 99, 15.0, "AK80-9") == bytes.fromhex("FFFFFFFFFFFFFEA9")
    assert not is_special(saturated)
    assert is_special(ENTER_MOTOR_MODE) and not is_special(ENTER_MOTOR_MODE[:7])


def test_no_command_is_ever_a_special_frame() -> None:
    rng = np.random.default_rng(1)
    packer = CommandPacker(["AK10-9", "AK80-9"])
    for _ in range(3000):
        # Values around and beyond the top of every range.
        x = rng.uniform([10, 40, 450, 4.5, 10], [14, 90, 600, 6, 200], size=(2, 5))
        for j, model in enumerate(("AK10-9", "AK80-9")):
            assert not is_special(pack_command(*x[j], model))
        frames = packer.pack(*x.T)
        assert not any(is_special(f) for f in frames)


@pytest.mark.parametrize("model", sorted(MOTOR_MODELS))
def test_round_trip_within_one_count(model: str) -> None:
    r = MOTOR_MODELS[model]
    rng = np.random.default_rng(7)
    lo = np.array([r.p_min, r.v_min, r.kp_min, r.kd_min, r.t_min])
    hi = np.array([r.p_max, r.v_max, r.kp_max, r.kd_max, r.t_max])
    steps = (hi - lo) / np.array([65535, 4095, 4095, 4095, 4095])
    for x in rng.uniform(lo, hi, size=(500, 5)):
        back = np.array(unpack_command(pack_command(*x, model), model))
        assert np.all(np.abs(back - x) <= steps + 1e-12)
        mid, p, v, t = unpack_reply(pack_reply(5, x[0], x[1], x[4], model), model)
        assert mid == 5
        assert abs(p - x[0]) <= steps[0] + 1e-12
        assert abs(v - x[1]) <= steps[1] + 1e-12
        assert abs(t - x[4]) <= steps[4] + 1e-12


def test_range_override_changes_the_scaling() -> None:
    narrow = MotorRanges(p_min=-4.0, p_max=4.0, t_min=-1.0, t_max=1.0)
    # p = 4 * 65535 / 8 = 32767.5 -> 0x7FFF for 0 rad; t = 1 * 4095 / 2 = 2047.5 -> 0x7FF
    assert pack_command(0.0, 0.0, 0.0, 0.0, 0.0, narrow) == bytes.fromhex("7FFF7FF0000007FF")
    # 2 rad: 6 * 65535 / 8 = 49151.25 -> 0xBFFF
    assert pack_command(2.0, 0.0, 0.0, 0.0, 0.0, narrow)[:2] == bytes.fromhex("BFFF")
    with pytest.raises(ValueError):
        MotorRanges(t_min=1.0, t_max=-1.0)
    with pytest.raises(KeyError, match="unknown motor model"):
        pack_command(0, 0, 0, 0, 0, "AK99-1")


def test_wrong_lengths_are_rejected() -> None:
    with pytest.raises(ValueError):
        unpack_command(b"\x00" * 7, "AK80-9")
    with pytest.raises(ValueError):
        unpack_reply(b"\x00" * 7, "AK80-9")
    unpacker = ReplyUnpacker([1, 2], ["AK10-9", "AK80-9"])
    assert unpacker.unpack(b"\x01\x00\x00") is None
    assert unpacker.unpack(pack_reply(9, 0, 0, 0, "AK80-9")) is None  # not one of ours


def test_packer_and_unpacker_agree_with_the_reference_functions() -> None:
    models = ["AK10-9", "AK80-9"]
    packer = CommandPacker(models)
    unpacker = ReplyUnpacker([1, 2], models)
    rng = np.random.default_rng(3)
    edges = np.array([[12.5, 50, 500, 5, 65], [-12.5, -50, 0, 0, -18]])
    samples = np.concatenate([rng.uniform(-80, 80, size=(2000, 2, 5)), edges[None]])
    for x in samples:
        frames = packer.pack(*x.T)
        for j, model in enumerate(models):
            assert bytes(frames[j]) == pack_command(*x[j], model)
            reply = pack_reply(j + 1, x[j, 0], x[j, 1], x[j, 4], model, temperature=30, error=0)
            mid, p, v, t = unpack_reply(reply, model)
            assert unpacker.unpack(reply) == (j, p, v, t)
            assert mid == j + 1


def test_per_tick_cost_two_joints() -> None:
    """Pack two commands and decode two replies: the driver's codec work per tick."""
    models = ["AK10-9", "AK80-9"]
    packer = CommandPacker(models)
    unpacker = ReplyUnpacker([1, 2], models)
    cmd = [np.array([0.3, -0.2]), np.array([1.0, 2.0]), np.array([200.0, 60.0])]
    cmd += [np.array([5.0, 2.0]), np.array([10.0, -3.0])]
    replies = [pack_reply(1, 0.3, 1.0, 10.0, "AK10-9", temperature=30, error=0)]
    replies.append(pack_reply(2, -0.2, 2.0, -3.0, "AK80-9", temperature=30, error=0))
    # The best of many short batches (about 0.5 ms each): on a loaded, shared host some batch
    # runs without being preempted, so the bound holds there too (3 long batches did not).
    n = 200
    best = float("inf")
    for _ in range(50):
        t0 = time.perf_counter_ns()
        for _ in range(n):
            packer.pack(*cmd)
            unpacker.unpack(replies[0])
            unpacker.unpack(replies[1])
        best = min(best, (time.perf_counter_ns() - t0) / n / 1000)
    print(f"codec per tick, 2 joints: {best:.2f} us")
    # The runtime's whole tick budget is about 15 us; the codec must be a small part of it
    # (a few us on this machine; bound loose for a shared CPU).
    assert best < 15.0
