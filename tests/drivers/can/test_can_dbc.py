"""The generated DBC, read by cantools (a user's CAN tool), decodes frames as malc's codec does."""

from __future__ import annotations

import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

from drivers.can.dbc import DbcMotor, dbc_text
from drivers.can.mit import (
    MOTOR_MODELS,
    MotorRanges,
    pack_command,
    pack_reply,
    unpack_command,
    unpack_reply,
)

cantools = pytest.importorskip("cantools")


def load(text: str):
    return cantools.database.load_string(text, database_format="dbc")


def check_decodes(db, motors: list[DbcMotor], host_id: int, reply_length: int) -> None:
    rng = np.random.default_rng(11)
    for motor in motors:
        r, mid = motor.ranges, motor.motor_id
        lo = [r.p_min, r.v_min, r.kp_min, r.kd_min, r.t_min]
        hi = [r.p_max, r.v_max, r.kp_max, r.kd_max, r.t_max]
        for x in rng.uniform(lo, hi, size=(100, 5)):
            data = pack_command(*x, r)
            decoded = db.decode_message(mid, data)
            names = [f"{s}_{mid}" for s in ("Position", "Velocity", "Kp", "Kd", "Torque")]
            np.testing.assert_allclose([decoded[n] for n in names], unpack_command(data, r),
                                       rtol=0, atol=1e-9)
            extra = {"temperature": 41, "error": 2} if reply_length == 8 else {}
            reply = pack_reply(mid, x[0], x[1], x[4], r, **extra)
            assert len(reply) == reply_length
            decoded = db.decode_message(host_id, reply, decode_choices=False)
            _, p, v, t = unpack_reply(reply, r)
            assert decoded["MotorId"] == mid & 0xFF
            assert decoded[f"Position_{mid}"] == pytest.approx(p, abs=1e-9)
            assert decoded[f"Velocity_{mid}"] == pytest.approx(v, abs=1e-9)
            assert decoded[f"Torque_{mid}"] == pytest.approx(t, abs=1e-9)
            # Only the replying motor's signals are decoded: the multiplexer routes by byte 0.
            assert not any(k.endswith(f"_{o.motor_id}") for o in motors if o is not motor
                           for k in decoded)
            if reply_length == 8:
                assert decoded["Temperature"] == 41 and decoded["ErrorCode"] == 2
            else:
                assert "Temperature" not in decoded


def test_the_packaged_dbc_is_the_default_arms_generated_one():
    packaged = (resources.files("drivers.can") / "mit_motor.dbc").read_text(encoding="utf-8")
    done = subprocess.run([sys.executable, "-m", "runtime", "dbc"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout == packaged  # regenerate: malc dbc > drivers/can/mit_motor.dbc
    db = load(packaged)
    motors = [DbcMotor("shoulder", 1, "AK10-9", MOTOR_MODELS["AK10-9"]),
              DbcMotor("elbow", 2, "AK80-9", MOTOR_MODELS["AK80-9"])]
    check_decodes(db, motors, 0, 8)
    # The hand-worked reply vector of test_can_codec.py, read by a user's CAN tool.
    decoded = db.decode_message(0, bytes.fromhex("017AE087A6C42802"))
    assert decoded["ErrorCode"] == "over-current"
    assert decoded["Torque_1"] == pytest.approx(1732 * 130 / 4095 - 65, abs=1e-9)


@pytest.mark.parametrize("reply_length", [8, 6])
def test_every_motor_model_and_an_override_decode_in_cantools(reply_length):
    motors = [DbcMotor(f"j{k}", 0x10 + k, name, ranges)
              for k, (name, ranges) in enumerate(MOTOR_MODELS.items())]
    custom = MotorRanges(p_min=-4.0, p_max=4.0, v_min=-20.0, v_max=20.0, kp_max=100.0,
                         kd_max=2.0, t_min=-7.5, t_max=7.5)
    motors.append(DbcMotor('wrist "3"', 0x7F0, "AK80-9", custom))  # 11-bit id, quoted name
    text = dbc_text(motors, host_id=0x7FF, reply_length=reply_length, arm="bench")
    db = load(text)
    assert len(db.messages) == len(motors) + 1
    check_decodes(db, motors, 0x7FF, reply_length)
    assert db.get_message_by_frame_id(0x7F0).comment.startswith(
        "Command to motor 2032, joint wrist '3' (AK80-9)")


@pytest.mark.parametrize("ids, host, why", [
    ([1, 1], 0, "distinct"), ([1, 2], 2, "differ from the host id"),
    ([1, 0x101], 0, "low byte"),
])
def test_ambiguous_ids_are_refused(ids, host, why):
    motors = [DbcMotor(f"j{k}", i, "AK80-9", MOTOR_MODELS["AK80-9"]) for k, i in enumerate(ids)]
    with pytest.raises(ValueError, match=why):
        dbc_text(motors, host_id=host)


def test_malc_dbc_of_a_config_file_uses_its_ids_models_and_overrides(tmp_path):
    config = tmp_path / "arm.toml"
    config.write_text(
        '[driver]\nname = "mit-can"\n'
        '[driver.mit_can]\nmotor_ids = [5, 9]\nmodels = ["AK70-10", "AK60-6"]\nhost_id = 3\n'
        '[driver.mit_can.ranges]\ntorque = [20.0, 10.0]\n'
    )
    done = subprocess.run([sys.executable, "-m", "runtime", "dbc", str(config)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    db = load(done.stdout)
    torque = db.get_message_by_frame_id(5).get_signal_by_name("Torque_5")
    assert (torque.minimum, torque.maximum) == (-20.0, 20.0)
    assert db.get_message_by_frame_id(3).name == "Reply"
    bad = tmp_path / "bad.toml"
    bad.write_text('[driver.mit_can]\nmotor_ids = [1, 257]\n')
    done = subprocess.run([sys.executable, "-m", "runtime", "dbc", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1
