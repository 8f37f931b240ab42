"""The MIT frames where the firmware's own defaults are not the ranges or the reply form in use.

A configuration may override any range, kp's and kd's too (``MotorRanges``: the general
``[lo, hi]`` form): the driver's per-tick packer must then give the bytes ``pack_command`` gives,
which decode back to the values sent. A reply with a status is 8 bytes whichever of the
temperature and the error code is given, the temperature byte clamped to 0..255. A command
frame of another length is refused with its length named.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.can.mit import (
    CommandPacker,
    MotorRanges,
    pack_command,
    pack_reply,
    reply_status,
    unpack_command,
    unpack_reply,
)

# A motor whose gain ranges do not start at zero (a configuration's override).
OFFSET_GAINS = MotorRanges(kp_min=20.0, kp_max=420.0, kd_min=0.5, kd_max=4.5)


@pytest.mark.parametrize(("kp", "kd"), [(20.0, 0.5), (100.0, 1.25), (333.3, 3.9), (420.0, 4.5)])
def test_the_packer_spreads_gains_over_a_range_that_does_not_start_at_zero(kp, kd):
    packer = CommandPacker([OFFSET_GAINS, "AK80-9"])
    packer.pack(np.array([0.1, 0.1]), np.array([0.2, 0.2]), np.array([kp, kp]),
                np.array([kd, kd]), np.array([1.0, 1.0]))
    frame = bytes(packer.frames[0])
    assert frame == pack_command(0.1, 0.2, kp, kd, 1.0, OFFSET_GAINS)
    _, _, kp_sent, kd_sent, _ = unpack_command(frame, OFFSET_GAINS)
    assert kp_sent == pytest.approx(kp, abs=400.0 / 4095)
    assert kd_sent == pytest.approx(kd, abs=4.0 / 4095)
    assert bytes(packer.frames[1]) == pack_command(0.1, 0.2, kp, kd, 1.0, "AK80-9")


def test_the_packer_takes_lists_as_it_takes_arrays():
    packer = CommandPacker(["AK10-9"])
    packer.pack([0.3], [-1.0], [50.0], [2.0], [4.0])
    from_lists = bytes(packer.frames[0])
    packer.pack(np.array([0.3]), np.array([-1.0]), np.array([50.0]), np.array([2.0]),
                np.array([4.0]))
    assert bytes(packer.frames[0]) == from_lists == pack_command(0.3, -1.0, 50.0, 2.0, 4.0,
                                                                  "AK10-9")


def test_a_reply_with_only_a_temperature_is_8_bytes_with_no_error():
    data = pack_reply(1, 0.5, 1.0, 2.0, "AK80-9", temperature=41)
    assert len(data) == 8 and reply_status(data) == (41, 0)
    assert unpack_reply(data, "AK80-9")[0] == 1


def test_a_reply_with_only_an_error_is_8_bytes_at_temperature_zero():
    data = pack_reply(1, 0.5, 1.0, 2.0, "AK80-9", error=2)
    assert len(data) == 8 and reply_status(data) == (0, 2)


@pytest.mark.parametrize(("given", "byte"), [(-40, 0), (0, 0), (1, 1), (254.9, 254), (300, 255)])
def test_the_temperature_byte_is_clamped_to_its_range(given, byte):
    data = pack_reply(1, 0.0, 0.0, 0.0, "AK80-9", temperature=given, error=0)
    assert reply_status(data) == (byte, 0)


def test_a_command_frame_of_another_length_is_refused_naming_it():
    with pytest.raises(ValueError, match=r"^a command frame has 8 data bytes, got 7$"):
        unpack_command(bytes(7), "AK80-9")


def test_an_unknown_model_is_refused_naming_every_known_one():
    with pytest.raises(KeyError) as refused:
        pack_command(0.0, 0.0, 0.0, 0.0, 0.0, "AK99")
    assert refused.value.args[0] == (
        "unknown motor model 'AK99' (known: AK10-9, AK60-6, AK70-10, AK80-6, AK80-9, AK80-64)")
