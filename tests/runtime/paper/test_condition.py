"""Condition (14) for linear plants: the lifted estimate, the linear-plant config, bad input."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from runtime.errors import ConfigError
from runtime.paper.condition import (
    check_linear_plant,
    format_check,
    is_linear_plant,
    linear_plant_data,
    parse_linear_plant,
)


@pytest.fixture
def example1():
    return linear_plant_data("paper-example-1")


def test_example_1_contracts_at_the_rate_the_examples_show(example1):
    report = check_linear_plant(example1, "paper-example-1")
    assert report["contracts"] and report["converges"]
    assert 0.0 < report["rho"] < 1.0
    # The continuous operator's direct term is 1 - s * B / BM = 1 - 0.6 * 1 / 0.5 = -0.2, the
    # asymptotic rate; the sampled estimate finds it.
    assert report["spectral_radius"] == pytest.approx(0.2, abs=0.02)
    text = format_check(report)
    assert "rho = " in text and "below 1" in text and "paper-example-1" in text


def test_perfect_model_with_s_identity_has_rho_near_zero(example1):
    data = copy.deepcopy(example1)
    plant = data["linear_plant"]
    plant["AM"], plant["BM"], plant["s"] = plant["A"], plant["B"], [1.0, 1.0]
    report = check_linear_plant(data)
    assert report["rho"] < 0.01


def test_an_overestimated_input_gain_diverges(example1):
    data = copy.deepcopy(example1)
    data["linear_plant"]["BM"] = [[[0.0], [0.2]]]  # model 5x too weak: 1 - 0.6 * 5 = -2
    report = check_linear_plant(data, "weak-model")
    assert not report["contracts"] and not report["converges"]
    assert report["spectral_radius"] == pytest.approx(2.0, abs=0.1)
    assert "NOT converge" in format_check(report)


def test_check_is_fast_and_reports_its_sampling(example1):
    report = check_linear_plant(example1)
    assert report["ticks"] == 1001 and report["rate_hz"] == 1000.0
    assert report["modes"] == 21 and report["bandwidth_hz"] == 10.0


def test_linear_plant_configs_are_recognised(tmp_path):
    assert is_linear_plant({"linear_plant": {}})
    assert not is_linear_plant({"arm": {}})
    assert linear_plant_data("default") is None  # a run config: checked as one by the lead's code
    assert linear_plant_data("no-such-packaged-config") is None
    with pytest.raises(ConfigError, match="no such"):
        linear_plant_data(str(tmp_path / "missing.toml"))
    bad = tmp_path / "bad.toml"
    bad.write_text("[linear_plant\n")
    with pytest.raises(ConfigError, match="TOML"):
        linear_plant_data(str(bad))
    spec = parse_linear_plant(linear_plant_data("paper-example-1"), "paper-example-1")
    assert spec.states == 2 and spec.t.shape == (1001,)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"rate_hz": 0}, "rate_hz: must be > 0"),
        ({"s": [0.6]}, "s: must be a list of 2"),
        ({"s": [0.6, 1.5]}, r"\(0, 1\]"),
        ({"A": [[[0.0, 1.0]]]}, "square"),
        ({"B": [[[0.0], [1.0], [2.0]]]}, "2 x any"),
        ({"BM": [[[0.0, 1.0], [0.5, 0.0]]]}, "2 x 1"),
        ({"AM": "zero"}, "numeric matrices"),
        ({"AM": [[0.0, 1.0]]}, "list over powers"),
        ({"BM": [[[0.0], [0.0]]]}, "rank"),
        ({"gain": 2}, "unknown key"),
        ({"bandwidth_hz": 900.0}, "Nyquist"),
        ({"duration": 0.001}, "two control periods"),
    ],
)
def test_bad_linear_plants_are_one_line_config_errors(example1, change, message):
    data = copy.deepcopy(example1)
    data["linear_plant"].update(change)
    with pytest.raises(ConfigError, match=message) as info:
        check_linear_plant(data, "bad")
    assert "\n" not in str(info.value)


def test_missing_keys_and_extra_tables_are_refused(example1):
    data = copy.deepcopy(example1)
    del data["linear_plant"]["A"]
    with pytest.raises(ConfigError, match="A: missing"):
        check_linear_plant(data)
    with pytest.raises(ConfigError, match="unknown table"):
        check_linear_plant({**example1, "arm": {}})
    with pytest.raises(ConfigError, match="not a linear-plant"):
        check_linear_plant({"arm": {}})
    np.testing.assert_array_equal(
        parse_linear_plant(example1).s, [0.6, 0.6]
    )  # the original is untouched


def test_the_linear_check_also_holds_the_input_as_a_driver_does(example1):
    """The paper's Example 1 contracts under both holds (its plant is slow against 1 kHz)."""
    report = check_linear_plant(example1, "paper-example-1")
    held = report["zero_order_hold"]
    assert held["contracts"] and held["converges"]
    assert held["rho"] == pytest.approx(report["rho"], abs=0.01)
    assert held["spectral_radius"] != report["spectral_radius"]  # a different plant, though
