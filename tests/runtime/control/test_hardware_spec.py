"""The driver boundary of a geared CAN arm: what the preflight lets through, joint by joint, and
what the emulated motors give the plant.

The 7-joint iiwa of ``iiwa-can-emulated`` has four motor models behind gears of 4, 3, 2 and 1, so
what each joint can carry differs by up to 16 times (the MIT protocol's gains scale with the
gear's square). Each joint is checked against its own motor: a gain or torque over that range
is refused before anything moves (exit 2), naming the key, the joint's index and the motor; one
at the range passes. The limits are computed here from drivers/can/PROTOCOL.md (every AK model
carries kp 0..500 N m/rad and kd 0..5 N m s/rad at the motor) and the motor table's torque
ranges, through the gear: kp and kd times g^2, torque times g.
"""

from __future__ import annotations

import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

from drivers.can.driver import MitCanDriver
from drivers.can.mit import MOTOR_MODELS
from runtime.config import config_from_dict, load_config
from runtime.control.hardware import arm_description, build_driver, check_capabilities
from runtime.errors import ConfigError

PROTOCOL_KP, PROTOCOL_KD = 500.0, 5.0
IIWA = load_config("iiwa-can-emulated")
MODELS = IIWA.driver.settings.models
GEARS = IIWA.driver.settings.gear_ratio


def at_joint(key: str, j: int) -> float:
    """Joint ``j``'s range of ``key`` through its gear."""
    g = GEARS[j]
    return {"kp": PROTOCOL_KP * g**2, "kd": PROTOCOL_KD * g**2,
            "torque": MOTOR_MODELS[MODELS[j]].t_max * g}[key]


def with_value(path: str, j: int, value: float):
    """``IIWA`` with ``path`` (``learning.kp``, ...) set to ``value`` on joint ``j`` only."""
    data = IIWA.to_dict()
    section, _, key = path.rpartition(".")
    node = data
    for part in section.split("."):
        node = node[part]
    values = list(node[key])
    values[j] = value
    node[key] = values
    return config_from_dict(data)


def capabilities_checked(config) -> None:
    """``build_driver``'s check, on the driver the config describes (no bus, no emulator)."""
    driver = MitCanDriver.from_settings(config.driver.settings, arm_description(config))
    check_capabilities(config, driver.capabilities())


KEYS = [("learning.kp", "kp"), ("learning.kd", "kd"), ("reset.kp", "kp"), ("reset.kd", "kd"),
        ("safety.damping_kd", "kd"), ("arm.limits.torque", "torque")]


def test_the_iiwas_own_gains_and_torques_pass():
    capabilities_checked(IIWA)


@pytest.mark.parametrize("j", range(7))
@pytest.mark.parametrize(("path", "key"), KEYS)
def test_each_joint_is_held_to_its_own_motors_range(path, key, j):
    top = at_joint(key, j)
    capabilities_checked(with_value(path, j, top))  # at the range: carried
    over = top * 1.01
    # Over its own range; for every joint but the two largest, within the first joint's.
    assert j < 2 or over < at_joint(key, 0)
    with pytest.raises(ConfigError) as refused:
        capabilities_checked(with_value(path, j, over))
    text = str(refused.value)
    assert text.startswith(f"{path}[{j}]: {over:g}")
    gear = f" at gear {GEARS[j]:g}" if GEARS[j] != 1 else ""
    assert f"exceeds the range of motor {MODELS[j]}{gear}" in text
    assert f"{top:g}" in text and "\n" not in text


def test_the_last_joint_is_refused_gains_the_first_could_carry_one_line_exit_two(tmp_path):
    # j7's AK80-6 on a gear of 1 carries kp 500; j1's AK10-9 on a gear of 4 carries 8000.
    packaged = (resources.files("runtime.config") / "packaged" / "iiwa-can-emulated.toml")
    text = packaged.read_text(encoding="utf-8").replace(
        "kp = [600.0, 600.0, 300.0, 300.0, 100.0, 60.0, 30.0]",
        "kp = [600.0, 600.0, 300.0, 300.0, 100.0, 60.0, 4000.0]")
    config = tmp_path / "iiwa.toml"
    config.write_text(text, encoding="utf-8")
    for command in (["check"], ["run", "--fast", "--no-status", "--logs", str(tmp_path / "l")]):
        done = subprocess.run([sys.executable, "-m", "runtime", command[0], str(config),
                               *command[1:]], capture_output=True, text=True, timeout=300)
        assert done.returncode == 2, done.stderr
        line, = done.stderr.strip().splitlines()
        # Every joint's own motor: only j7's gains (the learner's and the reset's) are refused.
        assert line.startswith(
            "malc: error: learning.kp[6]: 4000 exceeds the range of motor AK80-6 (0..500), "
            "reset.kp[6]: 4000 exceeds the range of motor AK80-6 (0..500); the protocol cannot "
            "send it"), line
        assert "start from a config made for these motors: malc config can-emulated" in line
    assert not (tmp_path / "l").exists() or not any((tmp_path / "l").iterdir())


# -- the emulated plant -------------------------------------------------------------------------


def test_the_emulated_plant_gives_each_joint_its_motors_torque_through_its_gear():
    # Every joint commanded far past what it can carry (its largest kp, a radian away): the
    # plant behind the emulated motors applies what the motor's current limit allows times the
    # gear, on both sides, not the controller's arm.limits.torque nor the motor's own.
    limits = np.array([at_joint("torque", j) for j in range(7)])
    assert (limits > np.array(IIWA.arm.limits.torque)).sum() == 6  # the controller's: less
    kp = np.array([at_joint("kp", j) for j in range(7)])
    q, qd, tau = np.zeros(7), np.zeros(7), np.zeros(7)
    with build_driver(IIWA) as driver:
        driver.enable()
        driver.read_into(q, qd, tau)
        arm = driver.emulators[0].plant.arm
        assert arm is driver.emulators[1].plant.arm  # one arm behind both buses
        for sign in (1.0, -1.0):
            driver.send(q + sign * 1.0, np.zeros(7), kp, np.zeros(7), np.zeros(7))
            _, _, applied = arm.joint_state()
            assert applied == pytest.approx(sign * limits, rel=1e-9), (sign, applied, limits)
        driver.disable()


# -- what a driver is told and built from ---------------------------------------------------


def test_a_driver_is_told_the_arm_in_its_own_terms():
    from drivers.sim.driver import SimDriver

    cfg = load_config("panda")
    arm = arm_description(cfg, start=[0.1] * 7)
    assert arm.joint_names == tuple(cfg.arm.joints) and arm.name == cfg.arm.name
    limits = cfg.arm.limits
    for key in ("position_min", "position_max", "velocity", "torque"):
        values = getattr(arm.limits, key)
        assert values.dtype == np.float64 and values.tolist() == list(getattr(limits, key))
    assert arm.period_s == cfg.period and arm.plane == "3d"
    assert arm.damping == tuple(cfg.safety.damping_kd)
    assert all(type(k) is float for k in arm.damping)
    assert arm.locked == (("panda_finger_joint1", 0.02), ("panda_finger_joint2", 0.02))
    assert arm.gravity == (0.0, 0.0, -9.81) and arm.start == (0.1,) * 7
    assert all(type(q) is float for q in arm.start)
    assert arm_description(cfg).start == ()
    assert isinstance(build_driver(cfg), SimDriver)


@pytest.mark.parametrize(("path", "j", "value", "says"), [
    ("learning.kd", 0, 30.0, "learning.kd[0]: 30 exceeds the range of motor AK10-9 (0..5); "
                             "the protocol cannot send it"),
    ("reset.kp", 1, 600.0, "reset.kp[1]: 600 exceeds the range of motor AK80-9 (0..500); "
                           "the protocol cannot send it"),
    ("safety.damping_kd", 1, 5.5, "safety.damping_kd[1]: 5.5 exceeds the range of motor AK80-9 "
                                  "(0..5); the protocol cannot send it"),
    ("arm.limits.torque", 1, 18.5, "arm.limits.torque[1]: 18.5 N m exceeds the range of motor "
                                   "AK80-9 (+-18 N m)"),
])
def test_each_refusal_names_its_key_value_motor_and_range(path, j, value, says):
    data = load_config("can-emulated").to_dict()
    section, _, key = path.rpartition(".")
    node = data
    for part in section.split("."):
        node = node[part]
    node[key] = [*node[key][:j], value, *node[key][j + 1:]]
    with pytest.raises(ConfigError) as refused:
        build_driver(config_from_dict(data))
    assert str(refused.value).startswith(says)  # then the motor models' key and what to do
    assert str(refused.value).count("exceeds") == 1


def test_a_driver_that_drives_another_number_of_joints_is_refused(monkeypatch):
    # A plug-in driver whose own settings describe another arm: the runtime's check, after
    # the driver's own (the built-in drivers refuse such settings themselves).
    from drivers.sim.driver import SimDriver
    from runtime.control import hardware

    class ThreeJoints(SimDriver):
        @property
        def joints(self) -> int:
            return 3

    monkeypatch.setattr(hardware, "get_driver", lambda name: ThreeJoints)
    with pytest.raises(ConfigError) as refused:
        build_driver(load_config("default"))
    assert str(refused.value) == "driver 'sim' drives 3 joints, arm.joints names 2"


def test_a_real_time_emulator_under_a_lockstep_loop_is_refused():
    cfg = load_config("can-emulated").replace(**{"driver.mit_can.emulator_mode": "realtime"})
    assert cfg.loop.clock == "lockstep"
    with pytest.raises(ConfigError) as refused:
        build_driver(cfg)
    assert str(refused.value) == (
        "driver.mit_can.emulator_mode: 'realtime' needs loop.clock = 'realtime' (a lockstep "
        "loop does not wait for the emulator's clock)")
    build_driver(cfg.replace(**{"loop.clock": "realtime"})).close()


def test_the_emulator_is_served_on_each_bus_and_the_driver_opens_it_there():
    from drivers.can.emulator.bus import EmulatorBus  # noqa: F401 - the interface registered

    one = build_driver(load_config("can-emulated"))
    assert one.settings.interface == "malc-emulator" and not one.settings.buses
    two = build_driver(IIWA)
    assert [b.interface for b in two.settings.buses] == ["malc-emulator"] * 2
    assert [b.channel for b in two.settings.buses] == ["malc-iiwa-can0", "malc-iiwa-can1"]
    assert IIWA.driver.settings.buses[0].interface != "malc-emulator"  # the config unchanged


def test_an_emulated_arm_without_gears_gets_its_motors_own_torque():
    cfg = load_config("can-emulated")
    assert not cfg.driver.settings.gear_ratio
    limits = np.array([MOTOR_MODELS[m].t_max for m in cfg.driver.settings.models])
    q, qd, tau = np.zeros(2), np.zeros(2), np.zeros(2)
    with build_driver(cfg) as driver:
        driver.enable()
        driver.read_into(q, qd, tau)
        plant = driver.emulators[0].plant
        arm = plant.arm if hasattr(plant, "arm") else None
        driver.send(q - 1.0, np.zeros(2), np.array([500.0, 500.0]), np.zeros(2), np.zeros(2))
        applied = arm.joint_state()[2] if arm is not None else driver.emulators[0].plant_state()[2]
        assert applied == pytest.approx(-limits, rel=1e-9)
        driver.disable()
