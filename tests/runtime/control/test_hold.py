"""Each hold's discrete-time stability, checked before anything moves (``runtime.control.hold``)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.base import DriverCapabilities
from drivers.sim.config import SimConfig
from drivers.sim.physics import PyBulletArm
from drivers.urdf.files import pybullet_data_path
from runtime.config import load_config
from runtime.control.hardware import arm_description
from runtime.control.hold import check_holds, single_joint_bounds, spectral_radii, step_map
from runtime.learning.convergence import HoldIntegration, integration_for, plant_for
from runtime.paths import desired_path

XARM = """
[arm]
name = "xarm6"
urdf = "pybullet_data/xarm/xarm6_robot.urdf"

[task]
kind = "waypoints"

[task.waypoints]
points = [[0.0, -0.3, -0.8, 0.0, 1.1, 0.0], [0.6, 0.0, -1.0, 0.3, 1.0, 0.6],
          [0.0, -0.3, -0.8, 0.0, 1.1, 0.0]]
velocity = 1.0
acceleration = 4.0
jerk = 30.0

[model]
kind = "urdf"
scale = 0.8

[learning]
kp = [300.0, 300.0, 200.0, 60.0, 40.0, 20.0]
kd = [20.0, 20.0, 10.0, 3.0, 2.0, KD6]
tolerance_deg = 0.1
"""

needs_xarm = pytest.mark.skipif(
    pybullet_data_path() is None
    or not (pybullet_data_path() / "xarm" / "xarm6_robot.urdf").exists(),
    reason="pybullet_data's xArm6 is not installed",
)


def xarm(tmp_path, kd6: float):
    path = tmp_path / "xarm6.toml"
    path.write_text(XARM.replace("KD6", repr(kd6)))
    return path


@pytest.mark.parametrize("kind", ["semi-implicit-euler", "sampled-pd"])
def test_the_closed_form_region_is_the_one_joint_map(kind):
    """For one joint the coupled check is the closed form of the module docstring: stable
    inside ``single_joint_bounds``, unstable outside, on both integrations."""
    integration = HoldIntegration(kind, 2.5e-4, "test")
    rng = np.random.default_rng(0)
    for _ in range(200):
        inertia, kp = 10 ** rng.uniform(-5, 0), 10 ** rng.uniform(0, 3)
        low, high = single_joint_bounds(inertia, kp, integration)
        for kd, inside in ((0.5 * (low + high), True), (1.01 * high, False)):
            if kd <= 0:
                continue
            radius = spectral_radii(step_map(np.array([[[inertia]]]), np.array([kp]),
                                             np.array([kd]), integration))[0]
            assert (radius < 1.0) == inside, (inertia, kp, kd, low, high, radius)


def test_a_sampled_stiffness_without_damping_grows_on_an_mit_motor():
    """The sampled PD needs ``kd > h kp / 2``: the torque held over the sample lags the
    position, which a stiffness alone turns into growth (slowly: malc refuses only growth
    that doubles within a second)."""
    integration = HoldIntegration("sampled-pd", 2.5e-5, "test")
    radius = spectral_radii(step_map(np.array([[[0.01]]]), np.array([100.0]), np.array([0.0]),
                                     integration))[0]
    assert 1.0 < radius < 1.0001


@needs_xarm
def test_the_stability_edge_is_pybullets_own(tmp_path):
    """The largest stable kd the check finds for the xArm6's last joint is where PyBullet's
    own simulation of the sim driver's hold turns from decaying to growing."""
    config = load_config(str(xarm(tmp_path, 1.0)))
    desired = desired_path(config)
    plant, friction, _ = plant_for(config)
    report = check_holds(config, desired, plant, friction)
    learning = next(u for u in report.unstable if u.key == "learning.kd[5]")
    assert learning.joint == "joint6" and learning.value == 1.0
    assert learning.inertia == pytest.approx(7.97e-5, rel=0.01)  # the URDF's izz of link6
    assert learning.largest == pytest.approx(0.631, abs=0.002)
    sim = config.driver.table_settings("sim", SimConfig)
    start = desired.start
    hold = plant.inverse_dynamics(start[None], np.zeros((1, 6)), np.zeros((1, 6)))[0]
    kp = np.asarray(config.learning.kp, float)

    def growth(kd6: float) -> float:
        kd = np.asarray(config.learning.kd, float)
        kd[5] = kd6
        with PyBulletArm(arm_description(config, start.tolist()), sim) as arm:
            kicked = start.copy()
            kicked[5] += 1e-3
            arm.reset_state(kicked, np.zeros(6))
            q, qd, tau, speeds = np.zeros(6), np.zeros(6), np.zeros(6), []
            for _ in range(1500):
                arm.step(start, np.zeros(6), kp, kd, hold, steps=1)  # one physics step
                arm.read(q, qd, tau)
                speeds.append(abs(qd[5]))
        return max(speeds[-100:]) / max(speeds[:10])

    assert growth(0.98 * learning.largest) < 0.1
    assert growth(1.02 * learning.largest) > 10.0


@needs_xarm
@pytest.mark.parametrize("command", ["check", "run"])
def test_an_unstable_hold_is_refused_before_anything_moves(malc, tmp_path, command):
    path = xarm(tmp_path, 1.0)
    logs = tmp_path / "logs"
    args = ("--fast", "--no-status", "--logs", str(logs)) if command == "run" else ()
    result = malc(command, str(path), *args)
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr
    line = lines[0]
    for part in ("learning.kd[5]", "joint6", "kd 1 N m s/rad", "7.98e-05 kg m^2",
                 "largest stable kd is 0.631", "use at most 0.315",
                 "0.25 ms physics step (semi-implicit Euler)", "reset.kd[5]",
                 "safety.damping_kd[5]"):
        assert part in line, line
    assert not logs.exists()  # refused before the driver opened: nothing written


@needs_xarm
def test_a_damping_inside_the_region_passes(malc, tmp_path):
    result = malc("check", str(xarm(tmp_path, 0.03)), "--limits")
    assert result.returncode == 0, result.stderr
    assert "holds stable at the sim's 0.25 ms physics step" in result.stdout


def test_the_drivers_integrations():
    sim = integration_for(load_config("default"))
    assert sim is not None and sim.kind == "semi-implicit-euler" and sim.step == 2.5e-4
    fine = integration_for(load_config("default").replace(**{"driver.sim.substeps": 10}))
    assert fine is not None and fine.step == pytest.approx(1e-4)
    emulated = integration_for(load_config("can-emulated"))
    assert emulated is not None and emulated.kind == "semi-implicit-euler"
    motors = integration_for(load_config("can-emulated").replace(**{"driver.mit_can.emulator":
                                                                     False}))
    assert motors is not None and motors.kind == "sampled-pd" and motors.step == 2.5e-5


def test_a_law_in_the_driver_is_checked_at_its_period_and_delay():
    """cia402-can computes the law once per period on the last SYNC's state (its capabilities:
    ``law_at_drive = False``, ``control_delay_periods = 1``): the hold is a sampled PD at 1 ms
    on a state one period old, whose damping edge is about half the undelayed one."""
    config = load_config("cia402-emulated")
    caps = DriverCapabilities.unbounded(config.joints)
    caps = DriverCapabilities(caps.kp_max, caps.kd_max, caps.torque_max, caps.carrier,
                              control_delay_periods=1, law_at_drive=False)
    found = integration_for(config, caps)
    assert found is not None and found.kind == "sampled-pd" and found.delay == 1
    assert found.step == config.period
    inertia, kp = 0.05, 50.0
    low, high = single_joint_bounds(inertia, kp, found)
    undelayed = single_joint_bounds(inertia, kp, HoldIntegration("sampled-pd", found.step, ""))
    assert 0.4 * undelayed[1] < high < 0.6 * undelayed[1]
    for kd, inside in ((0.9 * high, True), (1.02 * high, False)):
        radius = spectral_radii(step_map(np.array([[[inertia]]]), np.array([kp]),
                                         np.array([kd]), found))[0]
        assert (radius < 1.0) == inside, (kd, high, radius)
    # the check itself, on the emulated drives' arm, refuses a damping past the edge
    plant, friction, _ = plant_for(config)
    desired = desired_path(config)
    assert not check_holds(config, desired, plant, friction, caps).unstable
    stiff = config.replace(**{"learning.kd": [2000.0, 2000.0]})
    unstable = check_holds(stiff, desired, plant, friction, caps).unstable
    assert unstable and unstable[0].key.startswith("learning.kd[")


def test_every_packaged_arms_holds_are_stable():
    for name in ("default", "can-emulated", "paper-example-2", "waypoints", "iiwa", "panda",
                 "cia402-emulated"):
        config = load_config(name)
        plant, friction, _ = plant_for(config)
        caps = None
        if config.driver.name == "cia402-can":
            caps = DriverCapabilities((1.0,), (1.0,), (1.0,), ("",), control_delay_periods=1,
                                      law_at_drive=False)
        report = check_holds(config, desired_path(config), plant, friction, caps)
        assert not report.unstable, (name, report.unstable)
        assert all(h["stable"] for h in report.holds.values())
