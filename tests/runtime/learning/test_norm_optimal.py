"""The norm-optimal law: its update against the lifted normal equations, its held model against
``malc check``'s, and the paper's Example 2 through ``malc run`` in six updates."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.arm.models import full_model
from runtime.config import load_config
from runtime.errors import ConfigError
from runtime.learning import make_learner
from runtime.learning.convergence import DriverHold, HoldIntegration, held_arm, linear_arm
from runtime.learning.norm_optimal import NormOptimal, batched_expm, held_torque_response
from runtime.paths.tasks import paper_path
from runtime.trial import Record

SHORT = paper_path(0.15, 1000.0, 2)


def lifted_response(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """G: joint positions (ticks n) per torque (ticks n), by running the recursion per column."""
    ticks, m, n = b.shape
    g = np.zeros((ticks * n, ticks * n))
    for column in range(ticks * n):
        tick, joint = divmod(column, n)
        x = b[tick][:, joint]
        for later in range(tick + 1, ticks):
            g[later * n:(later + 1) * n, column] = x[:n]
            x = a[later] @ x
    return g


@pytest.mark.parametrize("name", ["default", "paper-example-2"])
def test_the_update_is_the_minimiser_of_the_predicted_error_and_the_change(name):
    config = load_config(name)
    kp, kd = np.asarray(config.learning.kp), np.asarray(config.learning.kd)
    a, b = held_torque_response(full_model(config), SHORT, kp, kd, SHORT.period)
    q_weight, r_weight = np.array([1.0, 3.0]), np.array([2e-8, 1e-8])
    error = np.random.default_rng(1).standard_normal(SHORT.q.shape) * 1e-3
    g = lifted_response(a, b)
    q, r = np.diag(np.tile(q_weight, SHORT.ticks)), np.diag(np.tile(r_weight, SHORT.ticks))
    expected = np.linalg.solve(g.T @ q @ g + r, g.T @ q @ error.ravel()).reshape(error.shape)
    step = NormOptimal.build(a, b, q_weight, r_weight).step(error)
    assert np.abs(step - expected).max() < 1e-8 * np.abs(expected).max()
    assert np.all(step[-1] == 0.0)  # the last command acts on no sample of the trial


def test_the_held_model_is_the_checks_linearisation_of_the_same_arm():
    """Two linearisations of the model under the gains with a held torque: the law's, exact
    over the tick (a matrix exponential of the inverse dynamics' Jacobians), and ``malc
    check``'s, a driver's inner steps on the forward dynamics: they agree as the check's step
    shrinks (first order in the step)."""
    config = load_config("default")
    kp, kd = np.asarray(config.learning.kp), np.asarray(config.learning.kd)
    model = full_model(config)
    a, b = held_torque_response(model, SHORT, kp, kd, SHORT.period)
    arm = linear_arm(model, SHORT)
    apart = []
    for substeps in (16, 256):
        hold = DriverHold(HoldIntegration("sampled-pd", SHORT.period / substeps, "fine"),
                          substeps, 0, "fine")
        check = held_arm(arm, kp, kd, hold)
        torque = check.b[:, :, 2 * SHORT.joints:]
        apart.append(max(np.abs(a - check.a).max() / np.abs(check.a).max(),
                         np.abs(b - torque).max() / np.abs(torque).max()))
    assert apart[1] < 2e-3 and apart[1] < apart[0] / 8, apart


def test_the_batched_exponential_is_the_exponential():
    from scipy.linalg import expm

    rng = np.random.default_rng(2)
    matrices = rng.standard_normal((40, 6, 6)) * rng.uniform(0.01, 20.0, 40)[:, None, None]
    for mine, matrix in zip(batched_expm(matrices), matrices, strict=True):
        exact = expm(matrix)
        assert np.abs(mine - exact).max() < 1e-11 * np.abs(exact).max()


def test_the_law_learns_the_feedforward_from_the_path_and_is_pure():
    config = load_config("default").replace(**{"learning.law": "norm-optimal"})
    learner = make_learner(config, SHORT)
    plan = learner.first_plan()
    record = Record.allocate(plan, SHORT)
    record.q[:] = SHORT.q - 1e-3 * np.sin(np.pi * SHORT.t / SHORT.t[-1])[:, None]
    record.qd[:] = SHORT.qd
    record.progress[0] = plan.ticks
    learned = learner.update(record)
    assert learned.trial == 1
    np.testing.assert_array_equal(learned.q_ref, SHORT.q)  # the reference stays the path
    np.testing.assert_array_equal(learned.qd_ref, SHORT.qd)
    change = learned.tau_ff - plan.tau_ff
    assert np.abs(change).max() > 0.1  # N m: a millirad short asks for more torque
    assert change[SHORT.ticks // 2].min() > 0  # in the direction of the error
    assert learner.update(record).first_difference(learned) is None  # bit for bit again


def test_a_lead_is_refused_with_the_norm_optimal_law():
    config = load_config("default").replace(**{"learning.law": "norm-optimal",
                                                "learning.lead_ticks": 1})
    with pytest.raises(ConfigError, match="learning.lead_ticks: the norm-optimal law"):
        make_learner(config, SHORT)


def test_the_papers_example_2_in_six_updates_through_the_runtime(malc, tmp_path):
    """The paper's Table I model has half the arm's inertia: any model-based step falls short
    by that factor, so the error halves per update (34 degrees in trial 0): six updates."""
    config = tmp_path / "pe2.toml"
    text = malc("config", "paper-example-2").stdout.replace('law = "mac"',
                                                           'law = "norm-optimal"')
    config.write_text(text)
    result = malc("run", str(config), "--fast", "--no-status", "--json", "--logs",
                  str(tmp_path / "logs"))
    assert result.returncode == 0, result.stderr
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    trials, final = lines[:-1], lines[-1]
    assert final["converged"] and final["trials"] - 1 <= 6
    errors = [max(t["max_error"]) for t in trials]
    pairs = zip(errors[1:-1], errors[2:], strict=True)
    assert all(later < 0.6 * earlier for earlier, later in pairs)  # halved, give or take
    (run_dir,) = (tmp_path / "logs").iterdir()
    verify = malc("replay", str(run_dir), "--verify", "--json")
    assert verify.returncode == 0, verify.stdout + verify.stderr
