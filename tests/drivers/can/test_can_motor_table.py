"""Every row of the motor table against the vendor's published ranges.

Source: CubeMars, "AK Series Actuator Driver Manual" V1.0.8, section 5.3 "MIT power mode
communication protocol", the table of ranges per module (pages 49-50 of 52), as published by
CubeMars (https://www.cubemars.com/, Technical Support and Download) and mirrored at
https://www.manualshelf.com/manual/cubemars/ak80-64-kv80/ak80-64-ak-series-actuator-driver-manual-v1-0-8-english-somali/page-50.html
Position -12.5..12.5 rad, Kp 0..500, Kd 0..5 for every module; speed and torque per module
below. (The sixth column is headed "AK80-80" in that page's text; its ranges, +-8 rad/s and
+-144 N m, are the AK80-64's, the module that edition of the manual is for.)

The table is written out here from the manual, not taken from ``drivers/can/mit.py`` or the
repository's notes, so that a slip in either (a row's speed and torque swapped, a digit lost)
fails. Each row is then checked where it acts: the codec's range ends, and the driver's refusal
of a torque limit the motor cannot carry.
"""

from __future__ import annotations

import uuid

import pytest

from drivers.can.mit import (
    MOTOR_MODELS,
    CommandPacker,
    MotorRanges,
    pack_command,
    unpack_reply,
)
from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.errors import ConfigError

# module: (speed rad/s, torque N m), each symmetric about 0.
CUBEMARS_MANUAL_V1_0_8 = {
    "AK10-9": (50.0, 65.0),
    "AK60-6": (45.0, 15.0),
    "AK70-10": (50.0, 25.0),
    "AK80-6": (76.0, 12.0),
    "AK80-9": (50.0, 18.0),
    "AK80-64": (8.0, 144.0),
}
POSITION = (-12.5, 12.5)
KP = (0.0, 500.0)
KD = (0.0, 5.0)


def test_the_table_has_exactly_the_manuals_modules():
    assert set(MOTOR_MODELS) == set(CUBEMARS_MANUAL_V1_0_8)


@pytest.mark.parametrize("model", sorted(CUBEMARS_MANUAL_V1_0_8))
def test_every_range_of_the_row_is_the_manuals(model):
    speed, torque = CUBEMARS_MANUAL_V1_0_8[model]
    r = MOTOR_MODELS[model]
    assert (r.p_min, r.p_max) == POSITION
    assert (r.v_min, r.v_max) == (-speed, speed), f"{model} speed range"
    assert (r.t_min, r.t_max) == (-torque, torque), f"{model} torque range"
    assert (r.kp_min, r.kp_max) == KP
    assert (r.kd_min, r.kd_max) == KD


@pytest.mark.parametrize("model", sorted(CUBEMARS_MANUAL_V1_0_8))
def test_the_codec_spreads_each_field_over_the_manuals_range(model):
    speed, torque = CUBEMARS_MANUAL_V1_0_8[model]
    # A reply with every count at its top decodes to the top of each range, at 0 to the bottom.
    top = unpack_reply(bytes([7, 0xFF, 0xFF, 0xFF, 0xFF, 0xFF]), model)
    bottom = unpack_reply(bytes([7, 0, 0, 0, 0, 0]), model)
    assert top == (7, POSITION[1], speed, torque)
    assert bottom == (7, POSITION[0], -speed, -torque)
    # A command beyond the range is clamped to its end: speed and torque fields at full count.
    frame = pack_command(0.0, 2 * speed, 0.0, 0.0, -2 * torque, model)
    v = frame[2] << 4 | frame[3] >> 4
    t = (frame[6] & 0xF) << 8 | frame[7]
    assert (v, t) == (0xFFF, 0)
    # One count inside the range end is no longer clamped (the range is not wider than this).
    inside = pack_command(0.0, speed * (1 - 1.5 / 4095), 0.0, 0.0, 0.0, model)
    assert (inside[2] << 4 | inside[3] >> 4) == 0xFFE
    # The driver's per-tick packer uses the same row.
    packer = CommandPacker([model])
    packer.pack([0.0], [2 * speed], [0.0], [0.0], [-2 * torque])
    assert bytes(packer.frames[0]) == frame


@pytest.mark.parametrize("model", sorted(CUBEMARS_MANUAL_V1_0_8))
def test_the_driver_refuses_a_torque_limit_beyond_the_motors_range(model):
    _, torque = CUBEMARS_MANUAL_V1_0_8[model]
    config = load_config("can-emulated").replace(**{
        "driver.mit_can.channel": f"test-table-{uuid.uuid4().hex}",
        "driver.mit_can.models": [model, model],
    })
    at_range = config.replace(**{"arm.limits.torque": [torque, torque]})
    assert build_driver(at_range).ranges[0].t_max == torque
    beyond = config.replace(**{"arm.limits.torque": [torque * 1.01, torque]})
    refusal = rf"torque\[0\]: .* exceeds the range of motor {model} \(\+-{torque:g} N m\)"
    with pytest.raises(ConfigError, match=refusal):
        build_driver(beyond)


def test_a_config_overrides_a_models_ranges_joint_by_joint():
    # Firmware versions disagree with the manual: a config can set each range per joint.
    config = load_config("can-emulated").replace(**{
        "driver.mit_can.ranges.position": [95.5, 12.5],
        "driver.mit_can.ranges.velocity": [30.0, 45.0],
        "driver.mit_can.ranges.torque": [54.0, 20.0],
        "driver.mit_can.ranges.kp": [400.0, 300.0],
        "driver.mit_can.ranges.kd": [4.0, 3.0],
    })
    shoulder, elbow = config.driver.settings.motor_ranges()
    assert shoulder == MotorRanges(-95.5, 95.5, -30.0, 30.0, 0.0, 400.0, 0.0, 4.0, -54.0, 54.0)
    assert elbow == MotorRanges(-12.5, 12.5, -45.0, 45.0, 0.0, 300.0, 0.0, 3.0, -20.0, 20.0)
    # Without overrides, the table's rows.
    plain = load_config("can-emulated").driver.settings.motor_ranges()
    assert plain == [MOTOR_MODELS["AK10-9"], MOTOR_MODELS["AK80-9"]]


def test_override_lists_and_model_names_are_checked_naming_the_key():
    base = load_config("can-emulated")
    short = base.replace(**{"driver.mit_can.ranges.torque": [54.0]})
    with pytest.raises(ConfigError, match=r"^driver.mit_can.ranges.torque: needs one entry per "
                                          r"joint \(2\), got 1$"):
        short.driver.settings.motor_ranges()
    unknown = base.replace(**{"driver.mit_can.models": ["AK10-9", "AK99"]})
    known = ", ".join(MOTOR_MODELS)
    with pytest.raises(ConfigError, match=rf"^driver.mit_can.models\[1\]: unknown motor model "
                                          rf"'AK99' \(known: {known}\)$"):
        unknown.driver.settings.motor_ranges()
    # 7 bytes is within the key's 6..8 but no firmware's reply: 6 (MIT) or 8 (AK, temperature
    # and error code).
    seven = base.replace(**{"driver.mit_can.reply_length": 7})
    with pytest.raises(ConfigError, match=r"^driver.mit_can.reply_length: must be 6 or 8, got 7$"):
        seven.driver.settings.motor_ranges()
