"""The mistakes a newcomer makes in a config, each a one-line error that points the way:
a misspelt key names the near one, a misspelt driver table is not ignored."""

from __future__ import annotations

import pytest

from runtime.config import config_from_dict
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
    assert "learning.colour: unknown key (known: deadband, filter_hz" in str(error.value)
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
