"""The codec at its edges: values beyond every range through the driver's per-tick packer, the
ranges' own checks, the resolution of one count, and the errors a user decoding a capture sees.
"""

from __future__ import annotations

import itertools

import pytest

from drivers.can.mit import (
    MOTOR_MODELS,
    CommandPacker,
    MotorRanges,
    ReplyUnpacker,
    pack_command,
    unpack_reply,
)

FIELDS = ("p", "v", "kp", "kd", "t")


@pytest.mark.parametrize("model", ["AK10-9", "AK80-9"])
def test_the_packer_clamps_every_field_beyond_its_range_as_pack_command_does(model):
    r = MOTOR_MODELS[model]
    lows = [r.p_min, r.v_min, r.kp_min, r.kd_min, r.t_min]
    highs = [r.p_max, r.v_max, r.kp_max, r.kd_max, r.t_max]
    packer = CommandPacker([model])
    for field, (lo, hi) in enumerate(zip(lows, highs, strict=True)):
        for x in (lo - 10 * (hi - lo), lo, hi, hi + 10 * (hi - lo)):
            values = [0.0, 0.0, 10.0, 1.0, 0.0]
            values[field] = x
            packer.pack(*([v] for v in values))
            assert bytes(packer.frames[0]) == pack_command(*values, model), (FIELDS[field], x)
    # And a command beyond every range at once is the all-top command, guarded off FF x8.
    packer.pack(*([h * 10] for h in highs))
    assert bytes(packer.frames[0]) == pack_command(*(h * 10 for h in highs), model)
    assert bytes(packer.frames[0])[:7] != b"\xff" * 7


def test_a_field_beyond_its_top_never_spills_into_its_neighbours():
    # kp far above 500 must stay kp's 12 bits at full count, not carry into v or kd.
    frame = pack_command(0.0, 0.0, 1e6, 0.0, 0.0, "AK80-9")
    packer = CommandPacker(["AK80-9"])
    packer.pack([0.0], [0.0], [1e6], [0.0], [0.0])
    assert bytes(packer.frames[0]) == frame
    v = frame[2] << 4 | frame[3] >> 4
    kp = (frame[3] & 0xF) << 8 | frame[4]
    kd = frame[5] << 4 | frame[6] >> 4
    assert (v, kp, kd) == (2047, 4095, 0)


@pytest.mark.parametrize("name", FIELDS)
def test_a_range_must_have_min_below_max(name):
    for lo, hi in ((1.0, 1.0), (2.0, 1.0)):
        with pytest.raises(ValueError, match=rf"^{name} range must have min < max, got "):
            MotorRanges(**{f"{name}_min": lo, f"{name}_max": hi})


def test_one_count_of_position_and_torque():
    r = MOTOR_MODELS["AK10-9"]
    assert r.position_step() == 25.0 / 65535
    assert r.torque_step() == 130.0 / 4095
    assert MotorRanges(t_min=-10.0, t_max=30.0).torque_step() == 40.0 / 4095
    assert MotorRanges(p_min=-1.0, p_max=3.0).position_step() == 4.0 / 65535
    assert r.position_span == 25.0


def test_decoding_errors_say_what_is_wrong():
    with pytest.raises(ValueError, match=r"^a reply has 6 or 8 data bytes, got 5$"):
        unpack_reply(b"\x01\x02\x03\x04\x05", "AK80-9")
    with pytest.raises(ValueError, match=r"^motor ids must differ in their low byte"):
        ReplyUnpacker([1, 0x101], ["AK80-9", "AK80-9"])
    for a, b in itertools.combinations(range(1, 5), 2):
        assert len(ReplyUnpacker([a, b], ["AK80-9", "AK80-9"]).index) == 2
