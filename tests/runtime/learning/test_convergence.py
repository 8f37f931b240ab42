"""The arm as the drivers drive it, linearised, and the mac law's lifted learning map."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers.sim.config import SimConfig
from drivers.sim.physics import PyBulletArm
from runtime.config import load_config
from runtime.control.hardware import arm_description
from runtime.learning import convergence, make_learner
from runtime.learning.convergence import (
    driver_hold,
    held_arm,
    learning_map,
    linear_arm,
    map_spectrum,
    plant_for,
)
from runtime.paths import desired_path

SHORT = {"task.duration": 0.4}  # a short trial keeps the dense matrices small


def held_map(config):
    desired = desired_path(config)
    learner = make_learner(config, desired)
    plant, friction, _ = plant_for(config)
    arm = linear_arm(plant, desired, friction)
    held = held_arm(arm, learner.kp, learner.kd, driver_hold(config))
    return learning_map(learner, held), held, arm, learner, desired


@pytest.mark.parametrize("payload", [0.0, 1.0])
def test_the_linearised_arm_moves_as_the_simulated_arm_does(payload):
    """A small change of the feedforward moves PyBullet's arm (the sim driver's physics, four
    semi-implicit Euler steps per tick, the impedance law at each, a 1 kg payload or none) as
    the held linearisation says, to a few parts in 100,000 of the response."""
    config = load_config("default").replace(**{"driver.sim.payload_kg": payload})
    _, held, arm, learner, desired = held_map(config)
    sim = config.driver.table_settings("sim", SimConfig)
    ticks, n = desired.q.shape

    def played(delta: np.ndarray) -> np.ndarray:
        with PyBulletArm(arm_description(config, desired.start.tolist()), sim) as simulated:
            simulated.reset_state(desired.q[0], desired.qd[0])
            q, qd, tau = np.zeros((ticks, n)), np.zeros(n), np.zeros(n)
            for i in range(ticks):
                simulated.read(q[i], qd, tau)
                simulated.step(desired.q[i], desired.qd[i], learner.kp, learner.kd,
                               arm.torque[i] + delta[i])
        return q

    t = desired.t[:, None]
    delta = 1e-3 * np.hstack([np.sin(9 * t), np.cos(23 * t)])  # N m
    measured = (played(delta) - played(-delta)) / 2
    commands = np.zeros((ticks, 3 * n, 1))
    commands[:, 2 * n :, 0] = delta
    predicted = held.response(commands)[:, :, 0]
    assert np.abs(measured).max() > 1e-6
    np.testing.assert_allclose(predicted, measured, atol=1e-4 * np.abs(measured).max())


def test_the_payload_is_in_the_plant():
    """The sim's payload rides on the plant the check linearises (issue 21: it was dropped)."""
    bare = load_config("default")
    loaded = bare.replace(**{"driver.sim.payload_kg": 1.0})
    desired = desired_path(bare)
    arms = [linear_arm(plant_for(c)[0], desired) for c in (bare, loaded)]
    # 1 kg at the tip, 1 m from the shoulder and 0.5 m from the elbow, the arm level at the
    # start: 9.81 and 4.905 N m more to hold it against gravity, and a point mass's inertia.
    held = [plant_for(c)[0].inverse_dynamics(np.zeros(2), np.zeros(2), np.zeros(2))
            for c in (bare, loaded)]
    np.testing.assert_allclose(held[1] - held[0], [9.81, 4.905], rtol=1e-6)
    np.testing.assert_allclose(arms[1].mass[0] - arms[0].mass[0], [[1.0, 0.5], [0.5, 0.25]],
                               atol=1e-6)
    assert "1 kg payload" in plant_for(loaded)[2]


def test_drivers_hold_and_read_as_they_do():
    sim = driver_hold(load_config("default"))
    assert (sim.integration.kind, sim.substeps, sim.delay_ticks) == ("semi-implicit-euler", 4, 0)
    emulated = load_config("can-emulated")
    assert driver_hold(emulated).delay_ticks == 0  # lockstep: the state after the tick
    realtime = emulated.replace(**{"driver.mit_can.emulator_mode": "realtime"})
    assert driver_hold(realtime).delay_ticks == 1  # answered before the command acts
    motors = driver_hold(emulated.replace(**{"driver.mit_can.emulator": False}))
    assert (motors.integration.kind, motors.substeps, motors.delay_ticks) == ("sampled-pd", 40, 1)


def test_a_delay_reads_the_state_one_tick_late():
    config = load_config("default").replace(**SHORT)
    _, held, arm, learner, _ = held_map(config)
    late = held_arm(arm, learner.kp, learner.kd,
                    convergence.DriverHold(driver_hold(config).integration, 4, 1, "late"))
    commands = np.random.default_rng(0).standard_normal((held.ticks, 6, 1))
    now, then = held.response(commands), late.response(commands)
    np.testing.assert_array_equal(then[1:], now[:-1])
    np.testing.assert_array_equal(then[0], now[0])


def test_the_operator_and_the_matrix_agree():
    m, *_ = held_map(load_config("default").replace(**SHORT))
    dense = float(np.abs(np.linalg.eigvals(m.dense())).max())
    found = map_spectrum(m, invisible=1e-3)
    assert found.rho == pytest.approx(dense, abs=1e-6)
    assert found.rho_felt == pytest.approx(dense, abs=1e-6)


def test_arpack_answers_the_same_every_time():
    """The same check gives the same figure on every call (ARPACK's start vector is fixed)."""
    m, *_ = held_map(load_config("default").replace(**SHORT))
    assert map_spectrum(m, 1e-3).rho == map_spectrum(m, 1e-3).rho


def test_the_rough_estimate_of_a_large_map_agrees_with_the_exact_one(monkeypatch):
    """Above ``EXACT_LIMIT`` unknowns only the largest eigenvalue is estimated, loosely; on the
    default arm's clustered spectrum it lands within the cluster's spread of the exact one."""
    m, *_ = held_map(load_config("default"))
    exact = map_spectrum(m, 1e-3)
    monkeypatch.setattr(convergence, "EXACT_LIMIT", 100)
    rough = map_spectrum(m, 1e-3)
    assert not rough.exact and exact.exact
    assert rough.rho == pytest.approx(exact.rho, rel=0.05)


def test_the_default_law_converges_and_the_papers_law_as_published_does_not():
    from runtime.paper.examples import PAPERS_LAW

    config = load_config("default").replace(**SHORT)
    m, held, _, learner, desired = held_map(config)
    assert convergence.verdict(map_spectrum(m, 1e-3)) == "converges"
    papers = make_learner(config.replace(**PAPERS_LAW), desired, learner.model)
    spectrum = map_spectrum(learning_map(papers, held), 1e-3)
    assert convergence.verdict(spectrum) == "diverges"
    assert spectrum.rho_felt > 1.05  # its velocity, learned from the measured one


def test_a_lead_that_does_not_match_the_hold_is_caught_before_anything_moves(malc, tmp_path):
    path = tmp_path / "lead.toml"
    path.write_text("[task]\nduration = 0.4\n[learning]\nlead_ticks = 1\nfilter_hz = 50.0\n")
    result = malc("check", str(path), "--json")
    assert result.returncode == 1, result.stderr
    found = json.loads(result.stdout)["prediction"]
    assert found["verdict"] == "diverges" and found["map"]["rho_felt"] > 1


def test_a_drift_the_arm_cannot_feel_is_not_a_divergence():
    """paper-example-2 without the projection: the reference drifts x1.00005 per trial along
    offsets the inertia-only model cannot see (issue 21: "diverges", exit 1, before); the error
    converges at the rate the run shows."""
    config = load_config("paper-example-2").replace(**{"learning.project_null_space": False})
    m, *_ = held_map(config)
    invisible = config.learning.tolerance / np.radians(config.learning.max_drift_deg)
    spectrum = map_spectrum(m, invisible)
    assert spectrum.rho > 1.0  # as the old check had it
    assert spectrum.drift is not None and spectrum.drift > 1.0
    assert spectrum.rho_felt < 0.99
    assert convergence.verdict(spectrum) == "converges"
