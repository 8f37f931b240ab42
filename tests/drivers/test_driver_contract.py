"""One suite of the driver contract (``drivers.base``), run on every backend.

- ``sim``: the PyBullet arm;
- ``mit-can``: the MIT motors on the in-process emulator's python-can bus (lockstep);
- ``cia402-can``: CiA 402 drives in cyclic synchronous torque, emulated in process on canopen's
  LocalNode (lockstep);
- ``example-rotors``: the example third-party driver of ``tests/drivers/plugin_driver`` (its
  class, built from its own settings type as the registry would;
  ``tests/drivers/test_plugin_driver.py`` installs the package and runs it through its entry
  point).

Each backend is built the way the runtime builds a driver: its own settings and an
``ArmDescription``, never the run configuration. The arm moves in the horizontal plane, so a
hold needs no gravity torque and the same assertions hold on all three.
"""

from __future__ import annotations

import sys
import uuid
from collections.abc import Iterator

import numpy as np
import pytest

from drivers.base import Driver, DriverState, JointCommand, JointState
from drivers.errors import DriverFault
from runtime.config import load_config
from runtime.control.hardware import arm_description, build_driver
from tests.helpers.malc import ROOT

BACKENDS = ("sim", "mit-can", "cia402-can", "example-rotors")


def make(backend: str) -> Driver:
    if backend == "sim":
        return build_driver(load_config("default").replace(**{"arm.plane": "horizontal"}))
    if backend == "mit-can":
        return build_driver(load_config("can-emulated").replace(**{
            "arm.plane": "horizontal",
            "driver.mit_can.channel": f"contract-{uuid.uuid4().hex}",
        }))
    if backend == "cia402-can":
        return build_driver(load_config("cia402-emulated").replace(**{
            "arm.plane": "horizontal",
            "driver.cia402_can.channel": f"contract-{uuid.uuid4().hex}",
        }))
    sys.path.insert(0, str(ROOT / "tests" / "drivers" / "plugin_driver"))
    try:
        from malc_example_driver import RotorDriver, RotorSettings
    finally:
        sys.path.pop(0)
    config = load_config("default").replace(**{"arm.plane": "horizontal"})
    return RotorDriver.from_settings(RotorSettings(), arm_description(config))


@pytest.fixture(params=BACKENDS)
def driver(request: pytest.FixtureRequest) -> Iterator[Driver]:
    made = make(request.param)
    try:
        yield made
    finally:
        made.close()


def hold(q: np.ndarray, tau: tuple[float, float] = (0.0, 0.0)) -> JointCommand:
    """A stiff hold at ``q``, within every backend's gain range (the CAN motors' kd <= 5)."""
    return JointCommand(q.copy(), np.zeros(2), np.array([100.0, 40.0]), np.array([5.0, 2.0]),
                        np.array(tau))


def play(driver: Driver, commands: list[JointCommand]) -> np.ndarray:
    state = JointState.zeros(driver.joints)
    q = np.zeros((len(commands), driver.joints))
    for i, command in enumerate(commands):
        driver.write(command)
        q[i] = driver.read(state).q
    return q


def test_the_lifecycle_refuses_commands_outside_enable_and_closes_twice(driver):
    with pytest.raises(DriverFault, match=r"write\(\) while closed"):
        driver.write(JointCommand.zeros(2))
    with pytest.raises(DriverFault, match=r"enable\(\) before open\(\)"):
        driver.enable()
    driver.open()
    assert driver.state is DriverState.OPEN
    with pytest.raises(DriverFault, match=r"write\(\) while open"):
        driver.write(JointCommand.zeros(2))
    driver.enable()
    driver.write(hold(np.zeros(2)))
    driver.disable()
    driver.disable()  # idempotent
    with pytest.raises(DriverFault, match=r"write\(\) while open"):
        driver.write(JointCommand.zeros(2))
    driver.close()
    driver.close()  # twice, without a word
    assert driver.state is DriverState.CLOSED


def test_read_fills_the_arrays_it_is_given(driver):
    with driver:
        driver.enable()
        out = JointState.zeros(2)
        assert driver.read(out) is out
        q, qd, tau = np.full(2, np.nan), np.full(2, np.nan), np.full(2, np.nan)
        driver.read_into(q, qd, tau)
        assert np.isfinite(q).all() and np.isfinite(qd).all() and np.isfinite(tau).all()


def test_a_hold_keeps_the_arm_where_it_is(driver):
    with driver:
        driver.enable()
        q = play(driver, [hold(np.zeros(2))] * 300)
    assert np.abs(q).max() < 0.01  # rad; 0.57 deg


def test_a_set_point_is_reached_through_the_motor_law(driver):
    target = np.array([0.2, -0.15])
    with driver:
        driver.enable()
        q = play(driver, [hold(target)] * 1500)
    assert np.abs(q[-1] - target).max() < 0.01, q[-1]
    assert np.abs(q[0]).max() < 0.05  # it moved there, it did not jump


def test_feedforward_beyond_the_torque_limit_is_clamped(driver):
    limit = driver.limits.torque
    free = JointCommand(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), 10 * limit)
    with driver:
        driver.enable()
        state = JointState.zeros(2)
        for _ in range(3):
            driver.write(free)
            driver.read(state)
    # The motors' reported torque (CAN: 12-bit counts of their own range) at the limit.
    assert np.all(state.tau <= limit * 1.01 + 0.05), (state.tau, limit)
    assert np.all(state.tau >= limit * 0.95), (state.tau, limit)


def test_a_command_that_is_not_finite_is_a_driver_fault(driver):
    bad = JointCommand(np.array([np.nan, 0.0]), np.zeros(2), np.zeros(2), np.zeros(2),
                       np.zeros(2))
    with driver:
        driver.enable()
        with pytest.raises(DriverFault):
            driver.write(bad)


def test_capabilities_bound_every_joint(driver):
    caps = driver.capabilities()
    for values in (caps.kp_max, caps.kd_max, caps.torque_max, caps.carrier):
        assert len(values) == driver.joints
    assert all(k > 0 for k in caps.kd_max) and all(t > 0 for t in caps.torque_max)
    # The hold of this suite is within what every backend carries.
    hold_gains = hold(np.zeros(2))
    assert np.all(hold_gains.kp <= caps.kp_max) and np.all(hold_gains.kd <= caps.kd_max)


@pytest.mark.parametrize("backend", BACKENDS)
def test_the_same_commands_give_the_same_readings_in_lockstep(backend):
    runs = []
    for _ in range(2):
        with make(backend) as driver:
            driver.enable()
            swing = [hold(np.array([0.1 * np.sin(i / 50), 0.0]), (0.5, -0.2)) for i in range(200)]
            runs.append(play(driver, swing))
    assert np.array_equal(runs[0], runs[1])
    assert np.abs(runs[0]).max() > 0.01  # it moved


def test_capabilities_say_what_a_reading_resolves(driver):
    # One count per joint, or nothing said (exact); never negative.
    caps = driver.capabilities()
    for values in (caps.velocity_resolution, caps.position_resolution):
        assert len(values) in (0, driver.joints) and all(v >= 0 for v in values)


@pytest.mark.parametrize("backend", ["mit-can", "cia402-can"])
def test_a_velocity_reading_is_within_one_count_of_the_plants_speed(backend):
    # The emulated plant is put at known speeds (its state, read back as the drive's firmware
    # encodes it): every reading lies within the count the capabilities say, and a count is
    # what the protocol's field carries (mit-can: 100 rad/s over 4095 counts on both motors).
    with make(backend) as driver:
        driver.enable()
        caps = driver.capabilities()
        if backend == "mit-can":
            np.testing.assert_allclose(caps.velocity_resolution, [100 / 4095] * 2, rtol=1e-12)
            np.testing.assert_allclose(caps.position_resolution, [25 / 65535] * 2, rtol=1e-12)
        state = JointState.zeros(2)
        emulator = driver.emulator
        step = np.asarray(caps.velocity_resolution)
        for speed in (-0.5, -0.03, -0.013, 0.0, 0.011, 0.0366, 0.25, 1.7):
            emulator.set_state([0.1, -0.1], [speed, -speed])
            plant = emulator.arm if backend == "cia402-can" else emulator
            before = (plant.joint_state() if backend == "cia402-can" else
                      plant.plant_state())[1]
            driver.write(JointCommand(*(np.zeros(2) for _ in range(5))))
            after = (plant.joint_state() if backend == "cia402-can" else plant.plant_state())[1]
            driver.read(state)
            # The reading is of the state before or after this tick's step (mit-can: after;
            # CiA 402: the TPDOs of this SYNC), within one count of it.
            near = np.minimum(np.abs(state.qd - before), np.abs(state.qd - after))
            assert np.all(near <= step * (1 + 1e-9)), (speed, state.qd, before, after)


def test_a_motor_reporting_an_error_is_lost_but_still_measured():
    # mit-can: the controller in error lets its motor go and ignores commands, but its replies
    # carry its state: the joint is lost, not unmeasured, and its reading follows the plant.
    driver = make("mit-can")
    with driver:
        driver.enable()
        driver.emulator.set_state([0.2, 0.0], [1.5, 0.0])
        driver.emulator.set_error(1, 2)
        command = JointCommand(*(np.zeros(2) for _ in range(5)))
        with pytest.raises(DriverFault, match="motor 1 on .*: over-current"):
            driver.write(command)
        assert driver.lost_joints == (0,) and driver.unmeasured_joints == ()
        state = JointState.zeros(2)
        for _ in range(20):
            driver.write(command)  # the degraded mode: no fault raised again
            driver.read(state)
            plant = driver.emulator.plant_state()[1]
            assert abs(state.qd[0] - plant[0]) <= driver.capabilities().velocity_resolution[0]
        assert abs(state.qd[0]) > 1.0  # still spinning, and seen to


def test_a_silent_motor_is_lost_and_no_longer_measured():
    driver = make("mit-can")
    with driver:
        driver.enable()
        driver.emulator.set_silent(2)
        command = JointCommand(*(np.zeros(2) for _ in range(5)))
        with pytest.raises(DriverFault, match="watchdog"):
            for _ in range(10):
                driver.write(command)
        assert driver.lost_joints == (1,) and driver.unmeasured_joints == (1,)
        driver.emulator.set_silent(2, silent=False)
        driver.write(command)  # it answers again: measured again, still lost
        assert driver.lost_joints == (1,) and driver.unmeasured_joints == ()


def test_a_cia402_drive_in_fault_is_lost_but_still_measured_a_silent_one_is_not():
    driver = make("cia402-can")
    with driver:
        driver.enable()
        command = JointCommand(*(np.zeros(2) for _ in range(5)))
        driver.emulator.set_fault(2, 0x2310)
        with pytest.raises(DriverFault, match="EMCY 0x2310"):
            for _ in range(10):
                driver.write(command)
        assert driver.lost_joints == (1,) and driver.unmeasured_joints == ()
        driver.emulator.set_silent(1)
        for _ in range(10):
            driver.write(command)
        assert driver.lost_joints == (0, 1) and driver.unmeasured_joints == (0,)


def test_the_sim_measures_every_joint_exactly():
    with make("sim") as driver:
        caps = driver.capabilities()
        assert caps.velocity_step(0) == caps.position_step(1) == 0.0
        assert driver.unmeasured_joints == () == driver.lost_joints
