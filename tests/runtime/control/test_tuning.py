"""``malc check --tune``: the learning gain and Q-filter the prediction ranks best, held against
the runs of both the configured pair and the one it names (runtime/control/tuning.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.config import load_config
from runtime.control.tuning import MARGIN, Variant, _better, cutoffs

PANDA_SHORT = {
    # The packaged Panda with 1 kg its model lacks and the soak's sensor noise, on the first
    # leg of its motion only (2 s, not 6): the same scatter of its wrist under the configured
    # S = 0.95 and 30 Hz Q-filter (runtime/learning/LEARNING.md), at a third of the cost.
    "driver.sim.payload_kg": 1.0,
    "driver.sim.noise_rad": 2e-4,
    "task.waypoints.points": [[0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8],
                              [0.7, 0.0, 0.0, -2.0, 0.0, 2.0, 1.5],
                              [0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.8]],
}


def test_the_cutoffs_tried_start_from_the_configured_one():
    assert cutoffs(30.0) == [30.0, 15.0, 10.0, 5.0]
    assert cutoffs(0.0) == [0.0, 30.0, 10.0, 5.0]  # the filter off: none, then some


def variant(level_deg: float, within: bool = False, to_tolerance: int | None = None,
            configured: bool = False, abort: str | None = None) -> Variant:
    v = Variant(1.0 if configured else 0.5, [0.95], 30.0, configured)
    v.level, v.low = math.radians(level_deg), math.radians(level_deg) / 2
    v.within, v.to_tolerance, v.abort = within, to_tolerance, abort
    return v


def test_a_change_must_beat_the_configured_pair_by_the_margin():
    configured = variant(0.5, configured=True)
    assert _better(variant(0.5 * MARGIN * 0.99), configured)
    assert not _better(variant(0.5 * MARGIN * 1.01), configured)  # one prediction's noise
    assert not _better(configured, configured)


def test_within_the_tolerance_beats_over_it_and_sooner_beats_later():
    over = variant(0.3, configured=True)
    assert _better(variant(0.09, within=True, to_tolerance=20), over)
    soon = variant(0.05, within=True, to_tolerance=4, configured=True)
    assert not _better(variant(0.04, within=True, to_tolerance=6), soon)
    assert _better(variant(0.06, within=True, to_tolerance=3), soon)
    assert not _better(variant(0.06, within=True, to_tolerance=4), soon)


def test_a_pair_that_aborts_is_never_named_and_one_that_does_not_beats_it():
    configured = variant(0.3, configured=True)
    assert not _better(variant(0.01, within=True, to_tolerance=1, abort="trial 3: x"), configured)
    assert _better(variant(0.3), variant(0.3, configured=True, abort="trial 0: x"))
    ranked = sorted([variant(0.01, abort="trial 2: x"), variant(0.4), variant(0.2)],
                    key=Variant.rank)
    assert [v.abort for v in ranked] == [None, None, "trial 2: x"]
    assert ranked[0].level == pytest.approx(math.radians(0.2))


def test_tune_tries_every_pair_and_says_which_cutoffs_the_trial_is_too_short_for(
        malc, tmp_path):
    # 701 ticks: a 5 Hz filter needs 2 x 400 ticks of end extension, 10 Hz 2 x 200.
    path = tmp_path / "short.toml"
    path.write_text(load_config("default").replace(**{"task.duration": 0.7}).to_toml())
    checked = malc("check", str(path), "--tune", "--json")
    assert checked.returncode == 0, checked.stderr
    tuning = json.loads(checked.stdout)["tuning"]
    pairs = [(v["gain_factor"], v["filter_hz"]) for v in tuning["variants"]]
    assert pairs == [(f, hz) for f in (1.0, 0.5, 1 / 3) for hz in (30.0, 15.0, 10.0, 5.0)]
    for v in tuning["variants"]:
        assert v["s"] == pytest.approx([0.95 * v["gain_factor"]] * 2)
        if v["filter_hz"] == 5.0:
            assert "too short to filter at 5 Hz" in v["refused"] and v["level"] is None
        else:
            assert v["refused"] is None and v["level"] > 0 and len(v["worst_error"]) >= 5
    assert [v["configured"] for v in tuning["variants"]].count(True) == 1
    # the configured pair's predicted run is the check's own prediction, trial for trial
    prediction = json.loads(checked.stdout)["prediction"]
    assert tuning["configured"]["worst_error"] == prediction["forecast"]["worst_error"]
    progress = [line for line in checked.stderr.splitlines() if "tuning " in line]
    assert len(progress) == 12 and progress[0].startswith("malc check: tuning 1/12: S x1 (0.95)")


def test_a_law_without_s_is_tuned_by_its_cutoff_alone(malc, tmp_path):
    path = tmp_path / "norm-optimal.toml"
    path.write_text(load_config("default").replace(**{"learning.law": "norm-optimal"}).to_toml())
    checked = malc("check", str(path), "--tune")
    assert checked.returncode == 0, checked.stderr
    rows = [line.strip() for line in checked.stdout.splitlines() if " deg" in line
            and line.strip().split(" ")[0].replace(".", "").isdigit() and " Hz " in line]
    assert [row.split(" ")[0] for row in rows] == ["30", "15", "10", "5"]
    assert "S x" not in checked.stdout and "      s = " not in checked.stdout


def test_tune_needs_the_prediction_and_an_arm(malc):
    for args in (["default", "--tune", "--limits"], ["paper-example-1", "--tune"]):
        refused = malc("check", *args)
        assert refused.returncode == 2, refused.stderr
        assert refused.stderr.count("\n") == 1 and "--tune" in refused.stderr
        assert "Traceback" not in refused.stderr and refused.stdout == ""


def measured_level(ran, trials: int) -> float:
    summaries = [json.loads(line) for line in ran.stdout.splitlines() if '"max_error"' in line]
    assert len(summaries) == trials, ran.stderr
    return float(np.degrees(max(max(s["max_error"]) for s in summaries[-10:])))


def test_the_pair_tune_names_is_better_on_the_arm_than_the_configured_one(malc, tmp_path):
    """The Panda with a payload and noise: the configured pair scatters over the tolerance,
    the pair ``--tune`` names settles within it, in the prediction and in the runs."""
    config = load_config("panda").replace(**PANDA_SHORT)
    configured = tmp_path / "configured.toml"
    configured.write_text(config.to_toml())
    checked = malc("check", str(configured), "--tune", "--json")
    assert checked.returncode == 1, checked.stderr  # the configured pair: not within
    tuning = json.loads(checked.stdout)["tuning"]
    best = tuning["best"]
    assert tuning["better"] and not best["configured"] and best["within"]
    assert best["level"] < 0.5 * tuning["configured"]["level"]

    tuned = tmp_path / "tuned.toml"
    tuned.write_text(config.replace(**{"learning.s": best["s"],
                                       "learning.filter_hz": best["filter_hz"]}).to_toml())
    trials = 25
    levels = {}
    for name, path in (("configured", configured), ("tuned", tuned)):
        ran = malc("run", str(path), "--fast", "--forever", "--trials", str(trials), "--json",
                   "--no-status", "--logs", str(tmp_path / name))
        assert ran.returncode in (0, 1), ran.stderr
        levels[name] = measured_level(ran, trials)
    # Measured here: configured 0.78 degrees over its last ten trials, tuned 0.096.
    assert levels["tuned"] < 0.5 * levels["configured"], levels
    assert levels["tuned"] < 1.5 * config.learning.tolerance_deg, levels
    assert levels["configured"] > 2 * config.learning.tolerance_deg, levels
