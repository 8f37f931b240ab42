"""The paper's examples reproduced, their plants' accuracy, and ``malc paper`` (human and JSON)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from runtime.arm.models import PolynomialMatrix, TwoLinkArm
from runtime.cli import main as malc_main
from runtime.paper.examples import run_example_1, run_example_2
from runtime.paper.plants import LinearTimeVaryingPlant, TwoLinkPlant
from runtime.paths.tasks import sample_times


@pytest.fixture(scope="module")
def example1_mac():
    return run_example_1("mac")


@pytest.fixture(scope="module")
def example1_arimoto():
    return run_example_1("arimoto-d")


@pytest.fixture(scope="module")
def example2():
    return run_example_2()


def test_example_1_mac_is_within_eps_after_at_most_five_iterations(example1_mac):
    errors = np.asarray(example1_mac.max_abs_error)
    assert errors.shape == (11, 2)
    np.testing.assert_allclose(errors[0], [1.0, 16 / 9], rtol=1e-5)  # u_0 = 0: x_0 = 0, e_0 = xD
    assert example1_mac.iterations_to_tolerance is not None
    assert example1_mac.iterations_to_tolerance <= 5
    assert np.all(errors[5] <= 0.005)
    assert np.all(np.diff(errors.max(axis=1)) < 0)  # every iteration contracts (condition 14)


def test_example_1_arimoto_is_slower_than_mac(example1_arimoto, example1_mac):
    errors = np.asarray(example1_arimoto.max_abs_error)
    assert errors.shape == (11, 2)
    # Reported as it is: at ten iterations Arimoto's law is not yet within eps while MAC was at
    # four, and its error after ten iterations is larger than MAC's after five.
    assert errors[10].max() > 0.005
    assert errors[10].max() > np.max(example1_mac.max_abs_error[5])
    assert errors[10].max() < errors[0].max() / 100  # but it does converge


def test_example_2_is_below_one_degree_within_17_plus_minus_2_iterations(example2):
    assert example2.tolerance == pytest.approx(np.radians(1.0))
    assert 15 <= example2.iterations_to_tolerance <= 19
    assert len(example2.max_abs_error) == example2.iterations_to_tolerance + 1  # stops at A3
    errors = np.asarray(example2.max_abs_error)
    assert np.all(errors[-1] < np.radians(1.0)) and np.all(errors[-2].max() > np.radians(1.0))


def test_ltv_plant_matches_the_matrix_exponential():
    A0 = np.array([[0.0, 1.0], [-2.0, -3.0]])
    plant = LinearTimeVaryingPlant(
        PolynomialMatrix(A0[None]), PolynomialMatrix(np.array([[[0.0], [1.0]]]))
    )
    t = sample_times(1.0, 100.0)
    x = plant.simulate(t, np.zeros((t.size, 1)), np.array([1.0, 0.0]))
    exact = np.array([expm(A0 * ti) @ [1.0, 0.0] for ti in t])
    np.testing.assert_allclose(x, exact, atol=1e-10)
    # A constant input (held exactly by the interpolation) with zero start: x(inf) = -A^-1 B u.
    x = plant.simulate(sample_times(20.0, 100.0), np.ones((2001, 1)))
    np.testing.assert_allclose(x[-1], [0.5, 0.0], atol=1e-8)


def test_two_link_plant_matches_a_tight_adaptive_integration():
    arm = TwoLinkArm(2.0, 2.0, 0.5, gravity=9.81)
    t = sample_times(1.0, 1000.0)
    tau = np.column_stack([8 + 5 * np.sin(3 * t), np.cos(2 * t)])
    q, qd, applied = TwoLinkPlant(arm).simulate(t, tau)
    np.testing.assert_array_equal(applied, tau)  # no gains: the plan's torque exactly

    def f(time, x):
        u = [np.interp(time, t, tau[:, 0]), np.interp(time, t, tau[:, 1])]
        return np.concatenate([x[2:], arm.forward_dynamics(x[:2], x[2:], np.array(u))])

    reference = solve_ivp(f, (0, 1), np.zeros(4), t_eval=t, rtol=1e-11, atol=1e-12, max_step=1e-3)
    np.testing.assert_allclose(q, reference.y[:2].T, atol=1e-6)
    np.testing.assert_allclose(qd, reference.y[2:].T, atol=1e-5)


def test_two_link_plant_applies_the_impedance_law():
    arm = TwoLinkArm(2.0, 2.0, 0.5, gravity=9.81)
    t = sample_times(1.0, 1000.0)
    q_ref = np.column_stack([0.4 * t, -0.2 * t])
    qd_ref = np.column_stack([np.full_like(t, 0.4), np.full_like(t, -0.2)])
    kp, kd = np.array([50.0, 20.0]), np.array([5.0, 2.0])
    tau_ff = np.column_stack([np.full_like(t, 10.0), np.full_like(t, 2.0)])
    q, qd, tau = TwoLinkPlant(arm).simulate(t, tau_ff, q_ref, qd_ref, kp, kd)
    np.testing.assert_allclose(tau, tau_ff + kp * (q_ref - q) + kd * (qd_ref - qd))

    def f(time, x):
        u = np.array([10.0, 2.0]) + kp * (np.array([0.4, -0.2]) * time - x[:2])
        u += kd * (np.array([0.4, -0.2]) - x[2:])
        return np.concatenate([x[2:], arm.forward_dynamics(x[:2], x[2:], u)])

    reference = solve_ivp(f, (0, 1), np.zeros(4), t_eval=t, rtol=1e-11, atol=1e-12, max_step=1e-3)
    np.testing.assert_allclose(q, reference.y[:2].T, atol=1e-6)


def test_malc_paper_json_is_one_object_in_designs_format(capsys):
    assert malc_main(["paper", "--example", "1", "--json"]) == 0
    out = capsys.readouterr().out
    assert out.count("\n") == 1
    document = json.loads(out)
    assert set(document) == {"examples", "zero_order_hold"}
    entries = document["examples"]
    assert [(e["example"], e["law"]) for e in entries] == [(1, "mac"), (1, "arimoto-d")]
    held = document["zero_order_hold"]
    assert [(e["example"], e["law"], e["hold"]) for e in held] == [
        (1, "mac", "zero-order"), (1, "arimoto-d", "zero-order")]
    for entry in entries + held:
        assert set(entry) == {
            "example",
            "law",
            "hold",
            "settings",
            "tolerance",
            "paper_claim",
            "iterations_to_tolerance",
            "max_abs_error",
        }
        assert entry["tolerance"] == 0.005 and isinstance(entry["paper_claim"], str)
        assert len(entry["max_abs_error"]) == 11
        assert all(
            len(row) == 2 and all(isinstance(v, float) for v in row)
            for row in entry["max_abs_error"]
        )
    assert entries[0]["iterations_to_tolerance"] == 4
    assert entries[1]["iterations_to_tolerance"] is None
    assert {e["hold"] for e in entries} == {"first-order"}  # the paper's claims are about it


def test_both_holds_side_by_side_and_the_long_run_of_example_2(capsys):
    """Example 2 run on past its tolerance: the paper's law and malc's, under both holds."""
    assert malc_main(["paper", "--example", "2", "--iterations", "60", "--json"]) == 0
    document = json.loads(capsys.readouterr().out)
    (papers,) = document["examples"]
    held = {e["settings"]: e for e in document["zero_order_hold"]}
    assert papers["hold"] == "first-order" and set(held) == {"paper", "malc"}
    # The paper's law as published needs 18 under either hold (the paper: 17); malc's, which
    # learns from trial 0's desired path rather than its measured motion (learning.xl0), one
    # fewer: its first update is not a near-repeat of trial 0.
    assert papers["iterations_to_tolerance"] == held["paper"]["iterations_to_tolerance"] == 18
    assert held["malc"]["iterations_to_tolerance"] == 17
    for entry in (papers, held["paper"], held["malc"]):
        assert len(entry["max_abs_error"]) == 61  # on past the tolerance
        assert max(entry["max_abs_error"][-1]) < np.radians(0.1)  # and still within it


def test_malc_paper_human_output_and_figures(capsys, tmp_path):
    assert malc_main(["paper", "--example", "2", "--figures", str(tmp_path / "figs")]) == 0
    captured = capsys.readouterr()
    lines = captured.out.splitlines()
    assert lines[:2] == [
        "Example 2, law mac, tolerance 0.01745 rad (1 deg)",
        "   k  max |e| theta1 (rad)  max |e| theta2 (rad)",
    ]
    assert lines[2] == "   0             3.746e-01             5.951e-01"
    assert lines[20].startswith("  18 ") and lines[20].endswith("  within tolerance")
    assert lines[21] == "  tolerance met at iteration 18"
    assert "seventeen iterations" in lines[22]  # the paper's claim beside it
    # Every number once: the rows are the progress, stderr only names the figures.
    assert "3.746e-01" not in captured.err and captured.out.count("3.746e-01") == 1
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    assert names == ["error_per_iteration.png", "fig4_example2_mac.png"]
    for name in names:
        assert (tmp_path / "figs" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_malc_paper_bad_input_is_one_line_and_exit_2(capsys, tmp_path, malc):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert malc_main(["paper", "--example", "1", "--figures", str(blocker / "sub")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("malc: error: --figures") and err.count("\n") == 1
    result = malc("paper", "--example", "3")
    assert result.returncode == 2 and "Traceback" not in result.stderr
