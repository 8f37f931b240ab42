"""``malc check``'s prediction of a run: held against what ``malc run --fast --json`` measures."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from runtime.config import load_config
from runtime.control.prediction import (
    GROWING,
    Forecast,
    Player,
    PredictedTrial,
    check_arm,
    format_arm_check,
    measured_rate,
    overall_verdict,
    rate_to_tolerance,
    sensor_noise,
    slow_growth,
    slow_load,
)
from runtime.learning import make_learner
from runtime.learning.convergence import Spectrum, driver_hold, held_arm, linear_arm, plant_for
from runtime.learning.guard import make_guard
from runtime.paths import desired_path


def predict(config):
    desired = desired_path(config)
    learner = make_learner(config, desired)
    return check_arm(config, desired, learner,
                     lambda: make_guard(config, learner, desired, config.arm.joints))


def test_the_rate_is_the_contraction_per_trial_down_to_the_tolerance():
    # 4 -> 2 -> 1 -> 0.5: x0.5 per trial, the tolerance 1 crossed at trial 2 exactly
    assert rate_to_tolerance(np.array([4.0, 2.0, 1.0, 0.5]), 1.0) == pytest.approx(0.5)
    # the crossing between two trials is interpolated: 2 -> 0.5 crosses 1 half-way
    assert rate_to_tolerance(np.array([4.0, 2.0, 0.5]), 1.0) == pytest.approx(0.25 ** (1 / 1.5))
    # never within: the rate over every trial
    assert rate_to_tolerance(np.array([8.0, 4.0, 2.0]), 1.0) == pytest.approx(0.5)
    assert rate_to_tolerance(np.array([0.5, 0.2]), 1.0) is None  # within from the start
    summaries = [{"max_error": [4.0, 1.0]}, {"max_error": [0.5, 2.0]}, {"max_error": [0.5, 1.0]}]
    assert measured_rate(summaries, 1.0) == pytest.approx(rate_to_tolerance(
        np.array([4.0, 2.0, 1.0]), 1.0))


def test_the_predicted_trials_are_the_measured_ones(malc, tmp_path):
    """The default arm: the predicted error of each of the first trials and the rate per
    trial down to the tolerance, against a lockstep run's (the acceptance: within 25 %)."""
    check = malc("check", "default", "--json")
    assert check.returncode == 0, check.stderr
    predicted = json.loads(check.stdout)["prediction"]["forecast"]
    run = malc("run", "default", "--fast", "--json", "--forever", "--trials", "3",
               "--no-status", "--logs", str(tmp_path / "logs"))
    assert run.returncode == 0, run.stderr
    summaries = [json.loads(line) for line in run.stdout.splitlines() if '"max_error"' in line]
    measured = np.array([s["max_error"] for s in summaries])
    np.testing.assert_allclose(np.array(predicted["trials"][0]["max_error"]), measured[0],
                               rtol=0.02)  # trial 0: the plant's answer to the model's plan
    for trial in (1, 2):  # the law's own updates on the predicted records
        np.testing.assert_allclose(np.array(predicted["trials"][trial]["max_error"]),
                                   measured[trial], rtol=0.1)
    tolerance = math.radians(1.0)
    assert predicted["rate"] == pytest.approx(measured_rate(summaries, tolerance), rel=0.25)
    assert predicted["to_tolerance"] == 1


def test_the_payload_changes_the_prediction():
    """1 kg at the two-link arm's tip: the plant the check plays now carries it (issue 21),
    so the first trial misses the path by far more, the motors saturate, and the tolerance
    takes about 11 updates, as the run measures (x0.81 per trial, saturated in trials 0-5)."""
    bare = predict(load_config("default"))["forecast"]
    loaded = predict(load_config("default").replace(**{"driver.sim.payload_kg": 1.0}))
    forecast = loaded["forecast"]
    assert forecast["worst_error"][0] > 2 * bare["worst_error"][0]
    assert bare["saturating_trials"] == [] and forecast["saturating_trials"][:2] == [0, 1]
    assert 8 <= forecast["to_tolerance"] <= 14 and bare["to_tolerance"] == 1
    assert forecast["rate"] == pytest.approx(0.81, abs=0.1)
    assert loaded["verdict"] == "converges"


def test_the_clamped_trial_keeps_the_torque_within_the_limit():
    config = load_config("default").replace(**{"driver.sim.payload_kg": 1.0})
    desired = desired_path(config)
    learner = make_learner(config, desired)
    plant, friction, _ = plant_for(config)
    arm = linear_arm(plant, desired, friction)
    hold = driver_hold(config)
    held = held_arm(arm, learner.kp, learner.kd, hold)
    limit = np.asarray(config.arm.limits.torque)
    plan = learner.first_plan()
    start = np.zeros(4)
    free = Player(arm, held, hold, learner.kp, learner.kd, np.full(2, 1e9))
    clamped = Player(arm, held, hold, learner.kp, learner.kd, limit)
    states, asked, applied = free.play(plan, start)
    # without a limit, tick by tick is the lifted solve
    np.testing.assert_allclose(free.clamped(free.deviation(plan), start)[0], states,
                               atol=1e-12)
    assert np.abs(asked).max(axis=0)[1] > limit[1]  # this plan asks too much of the elbow
    _, asked_c, applied_c = clamped.play(plan, start)
    assert np.all(np.abs(applied_c) <= limit) and np.abs(applied_c[:, 1]).max() == limit[1]


def test_a_drift_the_arm_cannot_feel_is_reported_as_drift(malc, tmp_path):
    """paper-example-2 without the projection tracks best and drifts its reference where the
    arm cannot feel it: the check said "diverges" (1.000045, exit 1); it is drift."""
    path = tmp_path / "drift.toml"
    path.write_text(load_config("paper-example-2").replace(
        **{"learning.project_null_space": False}).to_toml())
    result = malc("check", str(path))
    assert result.returncode == 0, result.stderr
    assert "DIVERGES" not in result.stdout
    assert "drift: x1.0000" in result.stdout and "the arm cannot feel" in result.stdout
    assert "within 1 deg after 17 updates" in result.stdout  # the run: 18 trials, 17 updates


def test_limits_checks_without_predicting(malc):
    result = malc("check", "default", "--limits", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["prediction"] is None
    assert report["holds"]["holds"]["learning"]["stable"]
    text = malc("check", "default", "--limits")
    assert "holds stable" in text.stdout and "predicted" not in text.stdout


def _forecast(worst: list[float], tolerance: float = 1.0) -> Forecast:
    trials = [PredictedTrial(i, np.array([w]), np.array([0.0]), np.array([0]), "learned")
              for i, w in enumerate(worst)]
    return Forecast(trials, tolerance, np.array([1.0]), last_plan=None)  # type: ignore[arg-type]


def test_the_verdicts():
    assert overall_verdict(_forecast([4.0, 1.0, 0.5, 0.4, 0.4, 0.4, 0.4, 0.4]),
                           None) == "converges"
    # within the tolerance once, then out of it again (the settle's start error amplified)
    assert overall_verdict(_forecast([4.0, 1.0, 0.5, 1.4, 1.3, 1.5, 1.4, 1.5, 1.4]),
                           None) == "exceeds-tolerance"
    assert overall_verdict(_forecast([4.0, 2.0, 1.5, 1.6, 2.0, 2.6, 3.3, 4.2, 5.5]),
                           None) == "diverges"
    aborted = _forecast([4.0])
    aborted.trials[0].abort = "tick 3: joint: velocity 20 rad/s outside [-3, 3]"
    assert overall_verdict(aborted, None) == "aborts"


def test_through_noise_an_error_levelled_over_the_tolerance_is_not_a_slow_convergence():
    """A noisy prediction scattering over the tolerance: one high trial is no growth, and an
    error no longer falling is the noise's floor, not a convergence still on its way."""
    rng = np.random.default_rng(3)
    scatter = [4.0] + list(np.maximum(1.2, 2.0 * np.exp(0.3 * rng.standard_normal(29))))
    noisy = _forecast(scatter)
    noisy.noisy = True
    assert noisy.growing() is None and noisy.levelled()
    assert overall_verdict(noisy, _spectrum(0.6)) == "exceeds-tolerance"
    # the same figures without noise: levelled says nothing (the map decides)
    quiet = _forecast(scatter)
    assert not quiet.levelled()
    assert overall_verdict(quiet, _spectrum(0.6)) == "converges-slowly"
    # still falling at x0.85 per trial: slow, not levelled, noise or not
    falling = _forecast([200.0 * 0.85**i for i in range(30)])
    falling.noisy = True
    assert falling.trend() is not None and falling.trend() < 0.9
    assert not falling.levelled()
    assert overall_verdict(falling, _spectrum(0.6)) == "converges-slowly"


def test_through_noise_a_scatter_whose_fit_rises_is_levelled_and_a_climb_still_grows():
    """The Panda's first leg with a payload and noise, as its check predicted it (degrees
    over 0.1): the fitted trend of the last ten trials is x1.06, but their two halves
    overlap; the run scatters, bounded, as the check then says. Trials that climb out of
    the last five's range still grow, noise or not."""
    scatter = [0.885, 0.237, 0.468, 0.512, 0.236, 0.281, 0.215, 0.329, 0.204, 0.128,
               0.123, 0.2, 0.15, 0.3, 0.18, 0.35, 0.25, 0.5, 0.3, 0.794]
    predicted = _forecast(scatter, tolerance=0.1)
    predicted.noisy = True
    assert predicted.trend() > GROWING  # the fit alone would call it growing
    assert predicted.growing() is None and predicted.levelled()
    assert overall_verdict(predicted, _spectrum(0.6)) == "exceeds-tolerance"
    quiet = _forecast(scatter, tolerance=0.1)
    assert quiet.growing() == pytest.approx(quiet.trend())  # without noise a trend is a trend
    climbing = _forecast([0.9, 0.3, 0.2, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.5, 0.6, 0.7, 0.8],
                         tolerance=0.1)
    climbing.loaded = True
    assert climbing.growing() is not None
    assert overall_verdict(climbing, _spectrum(0.6)) == "diverges"


def test_the_check_reads_the_sims_noise_and_its_seed():
    config = load_config("default")
    assert sensor_noise(config) is None
    noisy = config.replace(**{"driver.sim.noise_rad": 2e-4, "driver.sim.noise_seed": 7})
    first, again = sensor_noise(noisy), sensor_noise(noisy)
    assert first is not None and again is not None and first.std == 2e-4
    draws = first.draw((2000, 2))
    assert np.array_equal(draws, again.draw((2000, 2)))  # seeded: the same check twice
    assert np.std(draws) == pytest.approx(2e-4, rel=0.05)


def test_the_predicted_trials_read_the_noise_the_sim_reads():
    """The default arm through 2e-4 rad: its predicted floor is the noise's (about 3.5 standard
    deviations of 2,002 readings, 0.04 degrees), far over the quiet arm's 0.0008 degrees."""
    quiet = predict(load_config("default"))
    noisy = predict(load_config("default").replace(**{"driver.sim.noise_rad": 2e-4}))
    assert "sensor noise 0.0002 rad in the predicted trials" in noisy["plant"]
    assert "noise" not in quiet["plant"]
    assert math.degrees(quiet["forecast"]["floor"]) < 0.005
    assert 0.02 < math.degrees(noisy["forecast"]["floor"]) < 0.08
    assert noisy["verdict"] == "converges"  # within its 1 degree tolerance for all that


def test_the_check_reads_the_sims_slow_load_as_the_sim_applies_it():
    config = load_config("default")
    assert slow_load(config) is None
    loaded = slow_load(config.replace(**{"driver.sim.disturbance": [3.0, 1.0],
                                         "driver.sim.disturbance_period_s": 8.0}))
    assert loaded is not None
    # A sin(2 pi t / T) per joint, from the simulated time given, one value per tick
    load = loaded.at(1.0, 6001, 1e-3)
    assert load.shape == (6001, 2)
    assert load[0] == pytest.approx([3.0 * math.sin(math.pi / 4), math.sin(math.pi / 4)])
    assert load[1000] == pytest.approx([3.0, 1.0])  # t = 2 s, a quarter period
    assert load[5000] == pytest.approx([-3.0, -1.0])  # t = 6 s
    # where the sim's arm is the driver's: its motors emulated in front of it, not real ones
    motors = {"driver.name": "mit-can", "driver.sim.disturbance": [3.0, 1.0]}
    assert slow_load(config.replace(**motors)) is not None
    assert slow_load(config.replace(**motors, **{"driver.mit_can.emulator": False})) is None


def test_a_slow_load_keeps_the_predicted_error_out_of_the_tolerance():
    """Without the load the default arm is within 0.1 degree after an update; under 5 N m on
    the shoulder over 20 s of simulated time each trial meets a load one trial's change away
    from the one it learned, and the check says the error levels off over the tolerance."""
    config = load_config("default").replace(**{"learning.tolerance_deg": 0.1})
    quiet = predict(config)
    loaded = predict(config.replace(**{"driver.sim.disturbance": [5.0, 2.0],
                                       "driver.sim.disturbance_period_s": 20.0}))
    assert quiet["verdict"] == "converges" and "load" not in quiet["plant"]
    assert "a slow load of up to 5 N m over 20 s of simulated time" in loaded["plant"]
    assert loaded["verdict"] == "exceeds-tolerance"
    assert loaded["forecast"]["levelled"] and loaded["forecast"]["driven_by"] == ["slow load"]
    assert min(loaded["forecast"]["worst_error"][1:]) > math.radians(0.2)
    # within a coarser tolerance once, then out of it: the load, not the settle, is said
    coarse = predict(config.replace(**{"learning.tolerance_deg": 0.3,
                                       "driver.sim.disturbance": [5.0, 2.0],
                                       "driver.sim.disturbance_period_s": 20.0}))
    lines = "\n".join(format_arm_check(coarse, 0.3))
    assert "OVER the tolerance again" in lines
    assert "each trial meets another load than the last one, which the law learned" in lines
    assert "amplifies that start error" not in lines


def _spectrum(rho: float) -> Spectrum:
    """One eigenvalue the arm feels at ``rho``."""
    return Spectrum(np.array([rho + 0j]), np.array([1.0]), np.array([0]), invisible=1e-3)


def test_a_divergence_too_slow_to_matter_is_said_not_held_against_the_run():
    """From a floor of 0.1 the tolerance 1 is a factor 10 away: at x1.00001 per trial that is
    about 230,000 trials (past ``HORIZON``: converges, the count said); at x1.001, 2,300
    trials (diverges)."""
    settled = _forecast([4.0, 1.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
    slow = slow_growth(settled, _spectrum(1.00001))
    assert slow == pytest.approx(math.log(10) / math.log(1.00001))
    assert overall_verdict(settled, _spectrum(1.00001)) == "converges"
    assert slow_growth(settled, _spectrum(1.001)) is None
    assert overall_verdict(settled, _spectrum(1.001)) == "diverges"
    assert overall_verdict(settled, _spectrum(1.0 + 1e-7)) == "marginal"
    assert slow_growth(settled, _spectrum(0.5)) is None
