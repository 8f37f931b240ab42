"""The mistakes a newcomer makes in a config, each a one-line error that points the way: a
misspelt key names the near one, a misspelt driver table is not ignored, a relative path is the
config file's neighbour (and a missing one says relative to what), and position limits in
degrees, or beyond the URDF's own, are refused."""

from __future__ import annotations

import tomllib

import pytest

from runtime.config import config_from_dict, load_config
from runtime.errors import ConfigError


@pytest.mark.parametrize(
    ("document", "suggestion"),
    [
        ({"learning": {"kdd": 3}}, "learning.kdd: unknown key; did you mean learning.kd?"),
        ({"arm": {"joint": ["a", "b"]}}, "arm.joint: unknown key; did you mean arm.joints?"),
        ({"arm": {"limits": {"position-max": [1, 1]}}},
         "arm.limits.position-max: unknown key; did you mean arm.limits.position_max?"),
        ({"reset": {"KP": [1, 1]}}, "reset.KP: unknown key; did you mean reset.kp?"),
        ({"driver": {"name": "mit-can", "mit_can": {"chanel": "can0"}}},
         "driver.mit_can.chanel: unknown key; did you mean driver.mit_can.channel?"),
        ({"driver": {"nmae": "sim"}}, "driver.nmae: unknown key; did you mean driver.name?"),
        ({"lerning": {"kd": 3}}, "lerning: unknown key; did you mean learning?"),
    ],
)
def test_an_unknown_key_names_the_near_one_first(document, suggestion):
    with pytest.raises(ConfigError) as error:
        config_from_dict(document, source="my-arm.toml")
    message = str(error.value)
    assert message.startswith(f"my-arm.toml: {suggestion}")
    assert "(known: " in message and "\n" not in message


def test_a_key_nothing_is_near_lists_the_known_ones_only():
    with pytest.raises(ConfigError) as error:
        config_from_dict({"learning": {"colour": "red"}})
    message = str(error.value)
    assert "learning.colour: unknown key (known: deadband, " in message
    known = message.split("(known: ", 1)[1].rstrip(")").split(", ")
    assert known == sorted(known) and {"filter_hz", "tolerance_deg", "kp"} <= set(known)
    assert "did you mean" not in str(error.value)


@pytest.mark.parametrize("table", ["mit-can", "mitcan", "mit_cn"])
def test_a_misspelt_table_of_the_selected_driver_is_refused_not_ignored(table):
    # Another driver's table is kept unchecked; this one would have been, and the run would
    # have driven the default motors on the default bus.
    with pytest.raises(ConfigError) as error:
        config_from_dict({"driver": {"name": "mit-can", table: {"channel": "can0"}}})
    assert f"driver.{table}: not a driver's table; did you mean [driver.mit_can]" in str(
        error.value)


def test_another_drivers_table_is_still_kept_as_written():
    config = config_from_dict({"driver": {"name": "mit-can", "sim": {"substeps": 2}}})
    assert config.driver.tables == {"sim": {"substeps": 2}}


def test_malc_minus_v_prints_the_version(malc):
    from runtime import __version__

    for flag in ("-V", "--version"):
        result = malc(flag)
        assert result.returncode == 0, result.stderr
        assert result.stdout == f"malc {__version__}\n"


# -- paths: relative to the config file's folder -------------------------------------------------

ARM_URDF = """<?xml version="1.0"?>
<robot name="rig">
  <link name="base"/>
  <link name="upper"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01"
    ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="slide"><inertial><mass value="0.5"/><inertia ixx="0.01" iyy="0.01" izz="0.01"
    ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="wrist"><inertial><mass value="0.2"/><inertia ixx="0.01" iyy="0.01" izz="0.01"
    ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/>
    <axis xyz="0 0 1"/><limit lower="-2.5" upper="2.5" velocity="3" effort="40"/></joint>
  <joint name="lift" type="prismatic"><parent link="upper"/><child link="slide"/>
    <axis xyz="0 0 1"/><limit lower="0" upper="0.4" velocity="1" effort="100"/></joint>
  <joint name="wrist" type="continuous"><parent link="slide"/><child link="wrist"/>
    <axis xyz="0 0 1"/><limit velocity="6" effort="5"/></joint>
</robot>
"""


def arm_folder(root, config_text: str = ""):
    """A config in ``root/cell`` naming ``urdf/rig.urdf`` beside it; its path."""
    (root / "cell" / "urdf").mkdir(parents=True)
    (root / "cell" / "urdf" / "rig.urdf").write_text(ARM_URDF)
    path = root / "cell" / "rig.toml"
    path.write_text('[arm]\nurdf = "urdf/rig.urdf"\n[learning]\nkp = 50\nkd = 2\n' + config_text)
    return path


def test_a_relative_urdf_is_the_config_files_neighbour_not_the_working_folders(
        tmp_path, monkeypatch):
    path = arm_folder(tmp_path)
    # A file of the same name where the command runs is not the one the config means.
    (tmp_path / "urdf").mkdir()
    (tmp_path / "urdf" / "rig.urdf").write_text("<robot name='other'/>")
    monkeypatch.chdir(tmp_path)
    config = load_config(str(path.relative_to(tmp_path)))
    expected = str(tmp_path / "cell" / "urdf" / "rig.urdf")
    assert config.arm.urdf == expected
    # the plant and the model the URDF arm fills in are the same file
    assert config.driver.settings.urdf == expected and config.model.urdf == expected
    assert list(config.arm.joints) == ["shoulder", "lift", "wrist"]


def test_the_resolved_configuration_loads_anywhere(tmp_path, monkeypatch):
    # run.json keeps config.to_dict(): a resume from another folder finds the same files.
    config = load_config(str(arm_folder(tmp_path)))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    again = config_from_dict(config.to_dict())
    assert again.arm.urdf == config.arm.urdf and again.to_dict() == config.to_dict()


def test_malc_config_prints_the_paths_it_resolved_and_they_load_back(malc, tmp_path):
    path = arm_folder(tmp_path)
    result = malc("config", str(path), cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert f'urdf = "{tmp_path / "cell" / "urdf" / "rig.urdf"}"' in result.stdout
    copy = tmp_path / "copy.toml"
    copy.write_text(result.stdout)
    assert load_config(str(copy)).to_dict() == load_config(str(path)).to_dict()


@pytest.mark.parametrize("key", ["arm", "model", "driver.sim"])
def test_a_missing_file_says_relative_to_what(tmp_path, key):
    path = arm_folder(tmp_path)
    table = "[model]\nkind = 'urdf'\n" if key == "model" else f"[{key}]\n"
    text = path.read_text().replace('[arm]\nurdf = "urdf/rig.urdf"\n', "") if key == "arm" \
        else path.read_text()
    path.write_text(text + table + 'urdf = "urdf/missing.urdf"\n')
    with pytest.raises(ConfigError) as error:
        load_config(str(path))
    assert str(error.value) == (
        f"{path}: {key}.urdf: no such file: urdf/missing.urdf (relative to the config file's "
        f"folder, {path.parent})")


def test_a_configuration_without_a_file_is_relative_to_the_working_folder(tmp_path,
                                                                            monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as error:
        config_from_dict({"arm": {"urdf": "urdf/rig.urdf"}}, source="<dict>")
    assert str(error.value) == ("<dict>: arm.urdf: no such URDF file: urdf/rig.urdf (relative "
                                f"to the working folder, {tmp_path})")


def test_absolute_paths_and_pybullet_data_are_kept_as_written(tmp_path):
    path = arm_folder(tmp_path)
    absolute = str(tmp_path / "cell" / "urdf" / "rig.urdf")
    path.write_text(path.read_text().replace('"urdf/rig.urdf"', f'"{absolute}"')
                    + '[driver.sim]\nurdf = "pybullet_data/kuka_iiwa/model.urdf"\n')
    config = load_config(str(path))
    assert config.arm.urdf == absolute
    assert config.driver.settings.urdf == "pybullet_data/kuka_iiwa/model.urdf"


def test_the_path_keys_are_declared_where_the_sections_are():
    from drivers.can.cia402.config import Cia402Config
    from drivers.settings import path_keys
    from drivers.sim.config import SimConfig
    from runtime.config import RunConfig

    assert path_keys(SimConfig) == [("urdf",), ("hand",)]  # the scripted hand of malc record
    assert ("eds",) in path_keys(Cia402Config)  # one drive file per joint
    # a recorded task's file (a cycle's tasks are [task]s: resolve_paths takes each as one)
    assert path_keys(RunConfig) == [("arm", "urdf"), ("task", "recorded", "file"),
                                    ("model", "urdf"), ("status", "zenoh_config")]


# -- limits a unit mistake would produce ------------------------------------------------------


@pytest.mark.parametrize(("limits", "message"), [
    ("position_max = [170, 170]",
     "arm.limits.position_max[0]: 170 rad is beyond a revolute joint's turn (2 pi = 6.283 rad): "
     "degrees typed into radians? (170 deg = 2.967 rad; the config's angles are in rad)"),
    ("position_min = [-2.9, -400]",
     "arm.limits.position_min[1]: -400 rad is beyond a revolute joint's turn (2 pi = 6.283 rad)"),
])
def test_the_two_link_arm_refuses_position_limits_beyond_a_turn(limits, message):
    document = tomllib.loads(f"[arm.limits]\n{limits}\n")
    with pytest.raises(ConfigError) as error:
        config_from_dict(document, source="my-arm.toml")
    assert str(error.value) == f"my-arm.toml: {message}"
    # -400 deg is more than a turn too: no hint that would not fix it
    assert ("degrees typed" in str(error.value)) == ("170" in limits)


@pytest.mark.parametrize(("limits", "message"), [
    ("position_max = [2.6, 0.4, 1.0]",
     "arm.limits.position_max[0]: 2.6 rad is beyond shoulder's own limit in rig.urdf (2.5 rad); "
     "leave the key out to take the URDF's"),
    ("position_max = [140, 0.4, 1.0]",
     "arm.limits.position_max[0]: 140 rad is beyond shoulder's own limit in rig.urdf (2.5 rad): "
     "degrees typed into radians? (140 deg = 2.443 rad; the config's angles are in rad); leave "
     "the key out to take the URDF's"),
    ("position_max = [2.5, 0.5, 1.0]",
     "arm.limits.position_max[1]: 0.5 m is beyond lift's own limit in rig.urdf (0.4 m)"),
    ("position_min = [-2.5, -0.1, -1.0]",
     "arm.limits.position_min[1]: -0.1 m is beyond lift's own limit in rig.urdf (0 m)"),
])
def test_a_urdf_arm_refuses_position_limits_beyond_the_urdfs(tmp_path, limits, message):
    path = arm_folder(tmp_path, f"[arm.limits]\n{limits}\n")
    with pytest.raises(ConfigError) as error:
        load_config(str(path))
    assert str(error.value).startswith(f"{path}: {message}")


def test_a_continuous_joint_may_turn_further_and_limits_inside_the_urdfs_are_kept(tmp_path):
    path = arm_folder(tmp_path, "[arm.limits]\nposition_min = [-2, 0.1, -12]\n"
                                "position_max = [2, 0.3, 12]\n")
    limits = load_config(str(path)).arm.limits
    assert limits.position_min == [-2, 0.1, -12] and limits.position_max == [2, 0.3, 12]


def test_a_drives_eds_files_are_relative_to_the_config_file_too(tmp_path, monkeypatch):
    from importlib import resources

    (tmp_path / "cell" / "drives").mkdir(parents=True)
    generic = resources.files("drivers.can.cia402") / "generic-cst.eds"
    (tmp_path / "cell" / "drives" / "joint1.eds").write_bytes(generic.read_bytes())
    path = tmp_path / "cell" / "arm.toml"
    path.write_text('[driver]\nname = "cia402-can"\n[driver.cia402_can]\n'
                    'eds = ["drives/joint1.eds", ""]\n')
    monkeypatch.chdir(tmp_path)
    config = load_config("cell/arm.toml")
    assert config.driver.settings.eds == [str(tmp_path / "cell" / "drives" / "joint1.eds"), ""]
    path.write_text(path.read_text().replace("joint1.eds", "joint9.eds"))
    with pytest.raises(ConfigError) as error:
        load_config("cell/arm.toml")
    assert str(error.value) == (
        f"cell/arm.toml: driver.cia402_can.eds[0]: no such file: drives/joint9.eds (relative to "
        f"the config file's folder, {tmp_path / 'cell'})")


def test_a_zenoh_configuration_file_is_relative_to_the_config_file(tmp_path):
    (tmp_path / "cell").mkdir()
    (tmp_path / "cell" / "tls.json5").write_text("{}\n")
    path = tmp_path / "cell" / "arm.toml"
    path.write_text('[status]\nzenoh_config = "tls.json5"\n')
    assert load_config(str(path)).status.zenoh_config == str(tmp_path / "cell" / "tls.json5")
