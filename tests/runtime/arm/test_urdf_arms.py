"""Any URDF arm: configs filled from the URDF, locked joints, the start pose, the URDF model's
forms, the tasks a 7-joint arm needs, and the packaged 7-joint configs learning (short runs; the
long ones are in ``malc bench``)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drivers.sim.physics import PyBulletArm, pybullet
from drivers.urdf.files import pybullet_data_path
from runtime.arm.models import make_model
from runtime.arm.urdf_model import UrdfArm
from runtime.config import config_from_dict, load_config
from runtime.control.hardware import arm_description, build_driver
from runtime.errors import ConfigError
from runtime.paths import desired_path
from runtime.paths.cartesian import PathRefused, ToolKinematics, cartesian_path, tool_targets
from tests.helpers.malc import ROOT

IIWA = "pybullet_data/kuka_iiwa/model.urdf"
PANDA = "pybullet_data/franka_panda/panda.urdf"
PANDA_ARM = [f"panda_joint{i}" for i in range(1, 8)]


def arm(urdf: str = IIWA, **tables: dict) -> dict:
    """A config document: the URDF arm and the two gain lists it needs, plus ``tables``."""
    data: dict = {"arm": {"urdf": urdf}, "learning": {"kp": 100.0, "kd": 5.0}}
    for key, table in tables.items():
        data.setdefault(key, {}).update(table)
    return data


def test_a_urdf_arm_takes_its_joints_limits_plant_and_model_from_the_urdf():
    config = config_from_dict(arm())
    assert config.arm.joints == [f"lbr_iiwa_joint_{i}" for i in range(1, 8)]
    assert config.arm.plane == "3d" and config.arm.gravity == [0.0, 0.0, -9.81]
    assert config.arm.limits.position_max[1] == pytest.approx(2.09439510239)
    assert config.arm.limits.velocity == [10.0] * 7 and config.arm.limits.torque == [300.0] * 7
    assert config.driver.settings.urdf == IIWA and config.model.urdf == IIWA
    assert config.model.kind == "urdf"
    # scalars broadcast; the reset and the damped stop take the learning's gains
    assert config.learning.kp == [100.0] * 7 and config.reset.kd == [5.0] * 7
    assert config.safety.damping_kd == [5.0] * 7
    # uniform defaults are every joint's
    assert config.learning.s == [0.95] * 7 and config.reset.velocity == [1.5] * 7
    # what was filled in is written out: the complete config loads back to itself
    import tomllib

    assert config_from_dict(tomllib.loads(config.to_toml()), source=config.source) == config


def test_a_limit_given_overrides_the_urdf_and_a_scalar_means_every_joint():
    config = config_from_dict(arm(arm={"urdf": IIWA, "limits": {"torque": 150}}))
    assert config.arm.limits.torque == [150.0] * 7
    assert config.arm.limits.position_min[0] == pytest.approx(-2.96705972839)


def test_the_two_link_arm_still_needs_its_own_lists_and_takes_scalars():
    config = config_from_dict({"learning": {"s": 0.9}})
    assert config.learning.s == [0.9, 0.9] and config.learning.kp == [400.0, 150.0]
    assert config == config_from_dict({"learning": {"s": [0.9, 0.9]}})


def test_the_panda_locks_its_fingers():
    config = config_from_dict(arm(PANDA, arm={"urdf": PANDA, "joints": PANDA_ARM}))
    assert config.arm.locked == {"panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}
    assert config.arm.limits.position_max[3] == 0.0  # the fourth joint's range ends below 0
    held = config_from_dict(arm(PANDA, arm={"urdf": PANDA, "joints": PANDA_ARM,
                                            "locked": {"panda_finger_joint1": 0.03}}))
    assert held.arm.locked == {"panda_finger_joint1": 0.03, "panda_finger_joint2": 0.0}


@pytest.mark.parametrize(("change", "message"), [
    ({"arm": {"urdf": "pybullet_data/no/such.urdf"}}, "arm.urdf: no such URDF file"),
    ({"arm": {"urdf": IIWA, "joints": ["lbr_iiwa_joint_1", "elbow"]}},
     r"arm.joints\[1\]: 'elbow' is not a movable joint of model.urdf \(movable: lbr_iiwa_joint_1"),
    ({"arm": {"urdf": IIWA, "locked": {"finger": 0.0}}},
     "arm.locked.finger: not a movable joint"),
    ({"arm": {"urdf": PANDA}}, r"learning.kp: needs one entry per joint \(9\)"),
])
def test_bad_urdf_and_joint_names_are_one_line_errors(change, message):
    data = arm()
    data["arm"] = change["arm"]
    if "joints" not in change["arm"] and change["arm"].get("urdf") == PANDA:
        data["learning"] = {"kp": [1.0] * 7, "kd": [1.0] * 7}
    with pytest.raises(ConfigError, match=message) as error:
        config_from_dict(data)
    assert "\n" not in str(error.value)


def test_sections_the_run_does_not_use_are_not_validated():
    # a 7-joint arm with the two-joint defaults of the waypoint task and the CAN driver
    config = config_from_dict(arm(task={"kind": "paper"}))
    assert len(config.task.waypoints.points[0]) == 2
    with pytest.raises(ConfigError, match="task.waypoints.points"):
        config_from_dict(arm(task={"kind": "waypoints"}))
    # the CAN motors' ids have no meaning on another arm: the mit-can driver asks for them
    can = config_from_dict(arm(task={"kind": "paper"}, driver={"name": "mit-can"}))
    assert can.driver.settings.motor_ids == [1, 2]
    with pytest.raises(ConfigError, match="driver.mit_can.motor_ids"):
        build_driver(can)


def test_the_simulated_panda_starts_where_its_task_starts_and_holds_its_fingers():
    config = load_config("panda").replace(**{"loop.clock": "lockstep"})
    desired = desired_path(config)
    placed = arm_description(config, desired.start)
    assert placed.start == pytest.approx(desired.start.tolist())
    with PyBulletArm(placed, config.driver.settings) as sim:
        q, qd, tau = np.zeros(7), np.zeros(7), np.zeros(7)
        sim.read(q, qd, tau)
        assert q == pytest.approx(desired.start, abs=1e-12)
        zeros = np.zeros(7)
        for _ in range(200):  # fall freely for 0.2 s: the fingers stay where they are held
            sim.step(zeros, zeros, zeros, zeros, zeros)
        fingers = [pybullet.getJointState(sim.body, j, physicsClientId=sim.client)[0]
                   for j in (9, 10)]
        assert fingers == pytest.approx([0.02, 0.02], abs=1e-4)
    # with no start configured at all, the arm starts inside its limits, not at q = 0
    with PyBulletArm(arm_description(config), config.driver.settings) as sim:
        sim.read(q, qd, tau)
        lo, hi = config.arm.limits.position_min, config.arm.limits.position_max
        assert np.all(q >= np.array(lo) - 1e-12) and np.all(q <= np.array(hi) + 1e-12)


def test_the_model_scale_scales_every_torque_and_inertia_only_drops_gravity_and_coriolis():
    base = config_from_dict(arm())
    rng = np.random.default_rng(0)
    q, qd, qdd = (rng.uniform(-1, 1, (5, 7)) for _ in range(3))
    with UrdfArm(base) as true, UrdfArm(base.replace(**{"model.scale": 0.8})) as light:
        tau = true.inverse_dynamics(q, qd, qdd)
        # every term of the dynamics is linear in the masses and inertias
        assert light.inverse_dynamics(q, qd, qdd) == pytest.approx(0.8 * tau, rel=1e-6, abs=1e-9)
    inertia = make_model(base.replace(**{"model.kind": "urdf-inertia"}))
    with UrdfArm(base) as full:
        m_qdd = full.inverse_dynamics(q, qd, qdd) - full.inverse_dynamics(q, qd, 0 * qdd)
        assert inertia.inverse_dynamics(q, qd, qdd) == pytest.approx(m_qdd, abs=1e-6)
        assert inertia.inverse_dynamics(q, qd, 0 * qdd) == pytest.approx(0 * q, abs=1e-12)


def test_a_payload_on_a_named_link_weighs_what_it_should():
    base = config_from_dict(arm())
    q = np.array([[0.0, 0.5, 0.0, -1.0, 0.0, 0.5, 0.0]])
    zeros = np.zeros_like(q)
    loaded = base.replace(**{"model.payload_kg": 2.0, "model.payload_link": "lbr_iiwa_link_4"})
    with UrdfArm(base) as plain, UrdfArm(loaded) as heavy, ToolKinematics(
        base.replace(**{"task.cartesian.tool_link": "lbr_iiwa_link_4"})
    ) as kin:
        extra = heavy.inverse_dynamics(q, zeros, zeros) - plain.inverse_dynamics(q, zeros, zeros)
        # joint 2's axis is the base's y axis through its z axis (with j1 = 0): it carries
        # m g times the x of the link's centre of mass
        c = kin._client
        kin.set_joints(q[0])
        com = np.array(pybullet.getLinkState(kin.body, kin.joints[3], physicsClientId=c)[0])
        assert abs(extra[0, 1]) == pytest.approx(2.0 * 9.81 * com[0], rel=1e-6)
        assert extra[0, 0] == pytest.approx(0.0, abs=1e-9)  # j1's axis is vertical
    with pytest.raises(ConfigError, match="model.payload_link"):
        UrdfArm(base.replace(**{"model.payload_kg": 1.0, "model.payload_link": "hand"}))
    with pytest.raises(ConfigError, match="driver.sim.payload_link"):
        bad = base.replace(**{"driver.sim.payload_kg": 1.0, "driver.sim.payload_link": "hand"})
        PyBulletArm(arm_description(bad), bad.driver.settings)


def test_pass_through_waypoints_cross_in_motion_and_finish_sooner():
    config = load_config("iiwa")
    through = desired_path(config)
    stops = desired_path(config.replace(**{"task.waypoints.pass_through": False}))
    assert through.t[-1] < stops.t[-1]
    points = np.array(config.task.waypoints.points)
    # over the pick point, joint 2 keeps going down (it keeps its direction) and is crossed at
    # speed; joint 1 holds there (its next segment does not move it), so it must stop
    k = int(np.flatnonzero(np.all(np.abs(through.q - points[1]) < 1e-9, axis=1))[0])
    assert through.qd[k, 1] > 0.1 and through.qd[k, 0] == 0.0
    assert np.abs(through.qd[[0, -1]]).max() == 0.0


def cartesian(**task: object) -> dict:
    table = {"tool_link": "lbr_iiwa_link_7", "start": [0.0, 0.4, 0.0, -1.4, 0.0, 1.2, 0.0]}
    table.update(task)
    return arm(task={"kind": "cartesian", "duration": 0.5, "cartesian": table})


def test_a_cartesian_line_is_followed_by_the_tool_and_starts_and_ends_at_rest():
    config = config_from_dict(cartesian(shape="line", offset=[0.0, 0.1, -0.05]))
    desired = cartesian_path(config)
    with ToolKinematics(config) as kin:
        tool = kin.positions(desired.q)
        targets = tool_targets(config, tool[0], desired.t)
    assert np.linalg.norm(tool - targets, axis=1).max() < 1e-6
    assert tool[-1] - tool[0] == pytest.approx([0.0, 0.1, -0.05], abs=1e-6)
    assert np.abs(desired.qd[[0, -1]]).max() == 0.0
    assert np.abs(desired.qd).max() < 5.0  # smooth: no jumps between IK branches


def test_an_unreachable_tool_path_or_link_is_refused_before_anything_moves():
    with pytest.raises(PathRefused, match="not reachable"):
        cartesian_path(config_from_dict(cartesian(offset=[3.0, 0.0, 0.0])))
    with pytest.raises(ConfigError, match="tool_link: model.urdf has no link 'flange'"):
        cartesian_path(config_from_dict(cartesian(tool_link="flange")))


def test_pybullet_data_is_where_the_packaged_7_joint_configs_find_their_urdfs():
    root = pybullet_data_path()
    assert root is not None and (root / "kuka_iiwa" / "model.urdf").is_file()


def json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines()]


@pytest.mark.parametrize("name", ["iiwa", "panda"])
def test_the_packaged_7_joint_arms_learn_to_the_acceptance(malc, tmp_path, name):
    config = tmp_path / f"{name}.toml"
    # the packaged motion and its 20 % model error: below 1 deg within 6, 0.1 deg within 12
    config.write_text(load_config(name).replace(**{"logs.enabled": False}).to_toml())
    result = malc("run", str(config), "--fast", "--no-status", "--json", "--trials", "12")
    assert result.returncode == 0, result.stderr
    lines = json_lines(result.stdout)
    trials = [max(t["max_error"]) for t in lines[:-1]]
    assert lines[-1]["converged"] is True and len(trials) <= 12
    below_one = next(k for k, e in enumerate(trials) if e <= math.radians(1.0))
    assert below_one < 6
    assert trials[-1] <= math.radians(0.1) and trials[0] > 3 * trials[-1]


def test_the_packaged_cartesian_arm_reports_its_tool_error_in_millimetres(malc, tmp_path):
    result = malc("run", "iiwa-circle", "--fast", "--no-status", "--json", "--trials", "2",
                  "--logs", str(tmp_path))
    assert result.returncode == 0, result.stderr
    trials = json_lines(result.stdout)[:-1]
    assert trials[0]["tool_error_mm"] > 5 * trials[1]["tool_error_mm"] > 0
    assert trials[1]["tool_error_mm"] < 2.0
    table = malc("replay", str(tmp_path))
    assert table.returncode == 0, table.stderr
    assert "error mm" in table.stdout and f"{trials[1]['tool_error_mm']:.3f}" in table.stdout


def test_the_documented_dozen_line_urdf_arm_runs_as_printed(malc, tmp_path):
    document = (ROOT / "runtime/arm/URDF.md").read_text()
    text = document.split("```toml\n", 1)[1].split("```", 1)[0]
    lines = [line for line in text.splitlines() if line.strip() and not line.startswith("[")]
    assert len(lines) <= 12  # a dozen lines, the table headers aside
    path = tmp_path / "my-iiwa.toml"
    path.write_text(text)
    result = malc("run", str(path), "--fast", "--no-status", "--json", "--trials", "3",
                  "--logs", str(tmp_path))
    assert result.returncode == 0, result.stderr
    lines = json_lines(result.stdout)
    # the model is the plant's own URDF here: the first trial is already well inside 1 deg
    assert lines[-1]["converged"] is True
    assert max(lines[-2]["max_error"]) < math.radians(1.0)


@pytest.mark.parametrize(("text", "message"), [
    ('[arm]\nurdf = "pybullet_data/kuka_iiwa/model.urdf"\njoints = ["j1"]\n',
     "arm.joints[0]: 'j1' is not a movable joint of model.urdf"),
    ('[arm]\nurdf = "pybullet_data/kuka_iiwa/model.urdf"\n[learning]\nkp = 1\nkd = 1\n'
     '[driver.sim]\npayload_kg = 1.0\npayload_link = "tip"\n',
     "driver.sim.payload_link: model.urdf has no link 'tip' (links: lbr_iiwa_link_0"),
    ('[arm]\nurdf = "pybullet_data/kuka_iiwa/model.urdf"\n[learning]\nkp = 1\nkd = 1\n'
     '[task]\nkind = "cartesian"\n[task.cartesian]\ntool_link = "flange"\nstart = 0\n',
     "task.cartesian.tool_link: model.urdf has no link 'flange'"),
    ('[arm]\nurdf = "no/such/arm.urdf"\n',
     "arm.urdf: no such file: no/such/arm.urdf (relative to the config file's folder, "),
])
def test_bad_names_stop_malc_check_and_run_with_one_line_and_exit_2(malc, tmp_path, text, message):
    path = tmp_path / "arm.toml"
    path.write_text(text)
    for command in ("check", "run"):
        result = malc(command, str(path), "--no-status") if command == "run" else malc(
            command, str(path))
        assert result.returncode == 2, result.stderr
        assert message in result.stderr and len(result.stderr.strip().splitlines()) == 1
        assert "Traceback" not in result.stderr


def test_every_soak_case_runs_with_noise_and_a_slow_load_its_model_does_not_know(tmp_path):
    """A lockstep soak without them ends on an exact fixed point: every case has sensor noise
    and a slow sinusoidal load of 1 % of each joint's torque limit; the payload cases carry the
    kilogram on the 7-joint arms' flange."""
    from drivers.sim.config import SimConfig
    from runtime.bench.soak import case_config, soak_cases

    for case in soak_cases():
        config = case_config(case, tmp_path)
        sim = config.driver.table_settings("sim", SimConfig)
        noise = {"noise": 1e-3, "paper-example-2": 2e-5}.get(case.name, 2e-4)
        assert sim.noise_rad == noise, case.name
        load = 0.0 if case.name == "paper-example-2" else 0.01  # open loop: no load (soak.py)
        assert sim.disturbance == pytest.approx(
            [load * x for x in config.arm.limits.torque]), case.name
        assert sim.disturbance_period_s == 600.0
        if case.name.endswith("+1kg"):
            assert config.joints == 7 and sim.payload_kg == 1.0


def test_the_default_soak_keeps_to_the_two_link_cases_and_the_7_joint_ones_run_by_name(malc):
    """A thousand 7-joint trials take about an hour each: ``--soak`` runs the two-link cases it
    always ran, and ``--soak-case`` picks any case, the 7-joint arms among them."""
    from runtime.bench.soak import cases_named, default_cases, soak_cases

    default = [case.name for case in default_cases()]
    assert sorted(default) == sorted(["default", "waypoints", "can-emulated", "cia402-emulated",
                                      "paper-example-2", "masses+30%", "masses-30%", "friction",
                                      "payload", "noise"])
    seven = [case.name for case in soak_cases() if not case.default]
    assert sorted(seven) == ["iiwa", "iiwa+1kg", "iiwa-can-emulated", "iiwa-cia402-emulated",
                             "iiwa-circle", "iiwa-cycle", "panda", "panda+1kg"]
    # Every packaged run config is a case of its own (the linear plant of Example 1 is not an
    # arm): a config merged later joins the soak without a list to keep.
    folder = ROOT / "runtime" / "config" / "packaged"
    packaged = {path.stem for path in folder.glob("*.toml")} - {"paper-example-1"}
    assert {case.name for case in soak_cases() if case.name == case.config} == packaged
    assert [case.name for case in cases_named(["panda", "default", "panda"])] == ["panda",
                                                                                  "default"]
    result = malc("bench", "--soak", "--soak-case", "no-such", "--soak-trials", "1")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert ("--soak-case: no case 'no-such' (cases: can-emulated, cia402-emulated, default, "
            "iiwa") in result.stderr
    result = malc("bench", "--soak", "--soak-case", "iiwa", "--soak-trials", "2", "--json")
    assert result.returncode == 0, result.stderr
    (case,) = json.loads(result.stdout)["soak"]
    assert case["case"] == "iiwa" and case["trials"] == 2 and case["exit_code"] == 0
    assert case["trials_to_1deg"] is not None
