"""``malc config``: a complete, commented configuration made from the config sections themselves."""

from __future__ import annotations

import dataclasses
import tomllib
import typing

import pytest

from drivers import get_driver
from drivers.can.config import MitCanConfig
from drivers.sim.config import SimConfig
from runtime.config import (
    PER_JOINT,
    DriverConfig,
    RunConfig,
    TaskConfig,
    config_from_dict,
    load_config,
    packaged_configs,
    read_config_document,
)
from runtime.config.spec import spec, to_toml


def arm_configs() -> list[str]:
    """The packaged configs that describe an arm (``paper-example-1`` is a linear plant)."""
    return [n for n in packaged_configs() if "linear_plant" not in read_config_document(n)[0]]


def sections(cls: type, where: str = "") -> typing.Iterator[tuple[str, type]]:
    yield where, cls
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            yield from sections(hints[f.name], f"{where}.{f.name}".lstrip("."))


def keys(cls: type, where: str = "") -> list[tuple[str, dataclasses.Field]]:
    """Every (section, field) that is a key (not a subsection), ``source`` excepted; of
    ``[driver]`` only ``name`` (the driver's own table is its settings type's)."""
    found = []
    for inner, section in sections(cls, where):
        hints = typing.get_type_hints(section)
        for f in dataclasses.fields(section):
            if section is DriverConfig and f.name != "name":
                continue
            if not dataclasses.is_dataclass(hints[f.name]) and f.name != "source":
                found.append((inner, f))
    return found


def config_keys(config: RunConfig) -> set[tuple[str, str]]:
    """The keys a template of ``config`` has: the runtime's and its driver's table's."""
    driver = get_driver(config.driver.name)
    found = {(where, f.name) for where, f in keys(RunConfig)} - {("", "cycle"), ("", "tasks")}
    if config.tasks:  # a cycle: its order at the root, each task's table where [task] would be
        found = {(where, key) for where, key in found if where.split(".")[0] != "task"}
        found.add(("", "cycle"))
        for name in config.tasks:
            found |= {(where, f.name) for where, f in keys(TaskConfig, f"tasks.{name}")}
    if driver.settings_type is not None:
        table = f"driver.{driver.table_name()}"
        found |= {(where, f.name) for where, f in keys(driver.settings_type, table)}
    # the other drivers' tables, as written (a mit-can config's [driver.sim]: its emulator's arm)
    found |= {(f"driver.{table}", key) for table, value in config.driver.tables.items()
              for key in value}
    return found


def test_the_packaged_configs_include_arms():
    assert {"default", "paper-example-2", "waypoints", "can-emulated"} <= set(arm_configs())


@pytest.mark.parametrize("name", arm_configs())
def test_the_template_loads_back_to_exactly_the_config_it_was_made_from(name):
    config = load_config(name)
    text = config.to_toml()
    again = config_from_dict(tomllib.loads(text), source=name)
    assert again == config


def comments(text: str) -> dict[tuple[str, str], str]:
    """(table, key) -> the comment line above the key, for every key in a template."""
    lines = text.splitlines()
    found = {}
    table = ""
    for i, line in enumerate(lines):
        if line.startswith("["):
            table = line.strip("[]")
        elif line and not line.startswith("#"):
            found[(table, line.split(" = ")[0])] = lines[i - 1]
    return found


@pytest.mark.parametrize("name", arm_configs())
def test_the_template_has_every_key_under_one_comment_line(name):
    config = load_config(name)
    written = comments(config.to_toml())
    assert set(written) == config_keys(config)
    for key, comment in written.items():
        assert comment.startswith("# ") and len(comment) > 10, (key, comment)


def test_every_key_has_help_and_every_section_a_docstring():
    for where, section in sections(RunConfig):
        doc = section.__doc__ or ""
        # A dataclass without a docstring gets its signature as __doc__.
        assert doc and not doc.startswith(section.__name__ + "("), where
    for settings in (RunConfig, SimConfig, MitCanConfig):
        for _where, section in sections(settings):
            assert section.__doc__ and not section.__doc__.startswith(section.__name__ + "(")
        for where, f in keys(settings):
            assert f.metadata.get("help"), f"{where}.{f.name} has no help text"


def test_comments_give_unit_range_and_per_joint():
    written = comments(load_config("default").to_toml())
    assert written[("arm.limits", "velocity")] == (
        "# joint speed limit; a trial aborts above it (rad/s; > 0; one per joint)")
    assert written[("loop", "rate_hz")].endswith("(Hz; 1 .. 20000)")
    assert written[("learning", "tolerance_deg")].endswith("(deg; > 0)")
    assert written[("learning", "s")].endswith("(0 < x <= 1; one per joint)")
    for section, names in PER_JOINT.items():
        for name in names:
            assert "one per joint" in written[(section, name)], (section, name)
    for name in ("friction", "coulomb"):
        assert "one per joint" in written[("driver.sim", name)], name
    assert "one per joint" not in written[("task.waypoints", "points")]


def test_choices_are_listed_unless_the_help_names_them():
    @dataclasses.dataclass(frozen=True)
    class Section:
        """A section."""

        mode: typing.Literal["fast", "slow"] = spec("fast", help="how to go")
        clock: typing.Literal["realtime", "lockstep"] = spec("realtime", help="realtime, lockstep")

    written = comments(to_toml(Section()))
    assert written[("", "mode")] == '# how to go ("fast" | "slow")'
    assert written[("", "clock")] == "# realtime, lockstep"


def test_a_value_that_differs_from_the_default_says_the_default():
    text = load_config("can-emulated").to_toml()
    assert "default [400.0, 150.0])\nkp = [100.0, 40.0]" in text
    assert 'default "sim")\nname = "mit-can"' in text
    # An unchanged value says nothing about a default.
    assert "(rad/s; > 0; one per joint)\nvelocity = [8.0, 8.0]" in text


def test_strings_and_nested_lists_round_trip(tmp_path):
    config = load_config("can-emulated").replace(**{
        "driver.mit_can.channel": 'a "quoted" back\\slash, tab\t, unicode \u00e9\u2713 and \x7f',
        "logs.dir": "C:\\logs\\arm 1",
        "task.waypoints.points": [[0.0, 0.0], [1e-05, -2.5e-10], [0.1, 1.0 / 3.0]],
        "safety.torque_margin": 1e16,  # a float TOML writes with an exponent (no upper bound)
    })
    again = config_from_dict(tomllib.loads(config.to_toml()), source=config.source)
    assert again == config


def test_malc_config_prints_a_file_that_check_and_run_accept(malc, tmp_path):
    printed = malc("config")
    assert printed.returncode == 0, printed.stderr
    path = tmp_path / "my-arm.toml"
    path.write_text(printed.stdout)
    assert load_config(str(path)) == dataclasses.replace(load_config("default"), source=str(path))
    checked = malc("check", str(path))
    assert checked.returncode == 0, checked.stderr
    # A file of the user's own comes back completed, with its changes marked.
    path.write_text('[learning]\ntolerance_deg = 0.5\n')
    completed = malc("config", str(path))
    assert completed.returncode == 0
    assert "(deg; > 0; default 1.0)\ntolerance_deg = 0.5" in completed.stdout
    assert f"configuration '{path}'" in completed.stdout


def test_malc_config_of_a_linear_plant_or_a_missing_file_is_bad_input(malc, tmp_path):
    plant = malc("config", "paper-example-1")
    assert plant.returncode == 2 and plant.stdout == ""
    assert plant.stderr.count("\n") == 1 and "linear plant" in plant.stderr
    missing = malc("config", str(tmp_path / "nope.toml"))
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
