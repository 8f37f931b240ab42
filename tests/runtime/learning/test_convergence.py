"""The lifted learning map on the arm (``malc check CONFIG``): the plant as the drivers hold it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.arm.models import TwoLinkArm
from runtime.config import load_config
from runtime.learning import convergence, make_learner
from runtime.learning.convergence import (
    check_arm,
    learning_map,
    linearise,
    plant_for,
    spectral_radius,
)
from runtime.paper.plants import TwoLinkPlant
from runtime.paths import desired_path

SHORT = {"task.duration": 0.4}  # a short trial keeps the dense matrices small


def held_map(**changes):
    config = load_config("default").replace(**{**SHORT, **changes})
    desired = desired_path(config)
    learner = make_learner(config, desired)
    plant, friction, _ = plant_for(config)
    held = linearise(plant, desired, learner.kp, learner.kd, desired.period, friction)
    return learning_map(learner, held), held, learner, desired


def test_the_linearised_arm_is_the_held_arm():
    """A small change of the plan moves the simulated arm (RK4, each command held for its
    tick, as the drivers hold it) as the linearisation says."""
    _, held, learner, desired = held_map()
    plan = learner.first_plan()
    true_arm = TwoLinkArm(2.0, 2.0, 0.5, gravity=9.81)
    plant = TwoLinkPlant(true_arm, hold="zero-order")
    hold_torque = true_arm.inverse_dynamics(desired.q, desired.qd, desired.qdd)

    def played(delta: np.ndarray) -> np.ndarray:
        q, _, _ = plant.simulate(desired.t, hold_torque + delta, desired.q, desired.qd,
                                 plan.kp, plan.kd, desired.start)
        return q

    t = desired.t[:, None]
    delta = 1e-3 * np.hstack([np.sin(9 * t), np.cos(23 * t)])  # N m
    measured = (played(delta) - played(-delta)) / 2
    commands = np.zeros((desired.ticks, 6, 1))
    commands[:, 4:, 0] = delta
    predicted = held.response(commands)[:, :, 0]
    assert np.abs(measured).max() > 1e-6
    np.testing.assert_allclose(predicted, measured, atol=1e-4 * np.abs(measured).max())


def test_the_transpose_is_the_adjoint():
    m, _, _, _ = held_map()
    rng = np.random.default_rng(1)
    x, y = rng.standard_normal((m.size, 2)), rng.standard_normal((m.size, 2))
    left, right = (m.apply(x) * y).sum(axis=0), (x * m.transpose(y)).sum(axis=0)
    np.testing.assert_allclose(left, right, rtol=1e-9, atol=1e-9 * np.abs(left).max())


def test_the_operator_and_the_matrix_agree(monkeypatch):
    m, _, _, _ = held_map()
    dense = spectral_radius(m)
    monkeypatch.setattr(convergence, "DENSE_LIMIT", 10)
    assert spectral_radius(m) == pytest.approx(dense, abs=2e-3)
    assert convergence.norm(m) == pytest.approx(np.linalg.norm(m.dense(), 2), rel=1e-4)


def test_arpack_answers_the_same_every_time_and_as_lapack_does():
    """``malc check`` gives the same figure on every call (ARPACK's start vector is fixed), and
    on the default arm's clustered eigenvalues it agrees with LAPACK's far inside its margin."""
    m, *_ = held_map()
    assert m.size > convergence.SMALL  # the ARPACK path
    first = spectral_radius(m)
    assert spectral_radius(m) == first
    assert first == pytest.approx(spectral_radius(m, exact=True), abs=1e-6)


def test_the_default_law_converges_and_the_papers_law_as_published_does_not():
    config = load_config("default").replace(**SHORT)
    report = check_arm(config, desired_path(config), compare=True)
    assert report["verdict"] == "converges" and report["rho"] < 0.9
    assert report["papers_law"]["verdict"] == "diverges"  # the hold: rho just above 1
    assert report["monotone_below_hz"] > 0 and report["norm_below"] < 1


def test_a_lead_that_does_not_match_the_hold_is_caught_before_anything_moves(malc, tmp_path):
    path = tmp_path / "lead.toml"
    path.write_text("[task]\nduration = 0.4\n[learning]\nlead_ticks = 1\nfilter_hz = 50.0\n")
    result = malc("check", str(path), "--json")
    assert result.returncode == 1, result.stderr
    learning_map_report = json.loads(result.stdout)["learning_map"]
    assert learning_map_report["verdict"] == "diverges" and learning_map_report["rho"] > 1


def test_malc_check_prints_the_verdict(malc):
    result = malc("check", "default")
    assert result.returncode == 0, result.stderr
    assert "spectral radius rho(M) = 0.52" in result.stdout
    assert "converges: bounded for ever" in result.stdout


def test_a_motion_too_large_to_check_whole_is_checked_over_its_leading_window(monkeypatch):
    """Above the size bound the map of the motion's first second is built, on that window's
    own learner, and the report and the text say which part was checked."""
    config = load_config("default").replace(**{"task.duration": 2.0})
    desired = desired_path(config)
    assert desired.ticks * desired.joints == 4002
    short = config.replace(**SHORT)
    assert "window" not in check_arm(short, desired_path(short))  # below the bound: whole
    monkeypatch.setattr(convergence, "WHOLE_LIMIT", 4000)
    report = check_arm(config, desired)
    window = report["window"]
    assert report["ticks"] == window["ticks"] == 1001 and window["motion_ticks"] == 2001
    assert window["seconds"] == pytest.approx(1.0) and window["motion_unknowns"] == 4002
    # the first second of the 2 s path is the map of that second's samples alone
    first = convergence.leading_window(desired, 1001)
    learner = make_learner(config, first)
    plant, friction, _ = plant_for(config)
    held = linearise(plant, first, learner.kp, learner.kd, first.period, friction)
    direct = spectral_radius(learning_map(learner, held), exact=True)
    assert report["rho"] == pytest.approx(direct, abs=convergence.ARPACK_MARGIN)
    text = "\n".join(convergence.format_arm_check(report))
    assert "window: the first 1.00 s of the 2.00 s motion (1001 of 2001 ticks)" in text
    assert "the rest is not checked" in text
