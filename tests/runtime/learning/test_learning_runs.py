"""The learning guards through ``malc run``: refused plans, fallbacks, the deadband, --trials."""

from __future__ import annotations

import json
from pathlib import Path

import orjson
import pytest

from runtime.logs import read_run


def json_lines(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines()]


def write_config(tmp_path: Path, text: str) -> str:
    path = tmp_path / "run.toml"
    path.write_text(text)
    return str(path)


def only_run(logs: Path) -> Path:
    (run_dir,) = [p for p in logs.iterdir() if p.is_dir()]
    return run_dir


def test_forever_stops_at_the_requested_trials(malc, tmp_path):
    result = malc("run", "--fast", "--no-status", "--json", "--forever", "--trials", "4",
                  "--logs", str(tmp_path))
    assert result.returncode == 0, result.stderr
    lines = json_lines(result.stdout)
    assert [line["trial"] for line in lines[:-1]] == [0, 1, 2, 3]
    assert lines[-1]["trials"] == 4 and lines[-1]["exit_code"] == 0
    assert lines[-1]["converged"] is True  # it converged at trial 1 and went on learning
    assert (lines[-1]["converged_at"], lines[-1]["trials_outside_since"]) == (1, 0)
    document = orjson.loads((only_run(tmp_path) / "run.json").read_bytes())
    assert document["convergence"] == {"converged": True, "converged_at": 1,
                                       "trials_outside_since": 0}


def test_a_run_that_fell_outside_after_converging_has_not_converged(malc, tmp_path):
    """``converged`` is the run's verdict, not its last trial's: with sensor noise and a
    tolerance at the noise's own size, trials fall in and out of it after the first converged
    one. The last line says converged only if no trial since fell outside, and says when it
    first converged and how many fell outside since, counted here from the trial lines."""
    text = malc("config", "default").stdout
    text = text.replace("tolerance_deg = 1.0", "tolerance_deg = 0.045")
    text = text.replace("noise_rad = 0.0", "noise_rad = 2e-4")
    result = malc("run", write_config(tmp_path, text), "--fast", "--no-status", "--json",
                  "--forever", "--trials", "13", "--logs", str(tmp_path / "logs"))
    assert result.returncode == 0, result.stderr
    *trials, final = json_lines(result.stdout)
    inside = [line["converged"] for line in trials]
    first = inside.index(True)
    outside = inside[first + 1 :].count(False)
    assert outside > 0 and inside[-1]  # the case: in, out, and in again at the end
    assert (final["converged_at"], final["trials_outside_since"]) == (first, outside)
    assert final["converged"] is False
    document = orjson.loads((only_run(tmp_path / "logs") / "run.json").read_bytes())
    assert document["convergence"] == {"converged": False, "converged_at": first,
                                       "trials_outside_since": outside}
    human = malc("run", write_config(tmp_path, text), "--fast", "--no-status", "--forever",
                 "--trials", "13", "--logs", str(tmp_path / "logs"))
    assert human.stderr.splitlines()[-1].startswith(
        f"malc: done after 13 trials (converged at trial {first}; since then {outside} of "
        f"{12 - first} trials outside the tolerance)")


def test_a_diverging_plan_is_never_played_and_stops_the_run(malc, tmp_path):
    """The default arm holds gravity with about 3 degrees of set-point offset: a drift bound of
    one degree makes trial 1's learned plan a divergence, which ``on_divergence = stop`` ends."""
    config = write_config(tmp_path, "[learning]\nmax_drift_deg = 1.0\non_divergence = 'stop'\n")
    logs = tmp_path / "logs"
    result = malc("run", config, "--fast", "--no-status", "--json", "--logs", str(logs))
    assert result.returncode == 3, result.stderr
    lines = json_lines(result.stdout)
    assert [line["trial"] for line in lines[:-1]] == [0]  # trial 1 never played
    final = lines[-1]
    assert final["exit_code"] == 3
    assert final["reason"].startswith("learning diverged: the plan for trial 1 has ")
    assert "reference distance from the desired path" in final["reason"]
    assert "learning diverged" in result.stderr  # said where people look, too
    run_dir = only_run(logs)
    assert sorted(p.name for p in run_dir.glob("trial-*")) == ["trial-0000.mcap"]
    document = orjson.loads((run_dir / "run.json").read_bytes())
    (event,) = document["learning_events"]
    assert event["event"] == "stop" and event["trial"] == 1
    assert event["violation"]["what"] == "reference distance from the desired path"
    assert event["violation"]["unit"] == "deg" and event["violation"]["high"] == 1.0
    assert any(f["phase"] == "learning" and f["trial"] == 1 for f in document["faults"])


def test_a_refused_plan_falls_back_to_the_best_and_verify_agrees(malc, tmp_path):
    config = write_config(tmp_path, "[learning]\nmax_drift_deg = 1.0\n")  # fallback: default
    logs = tmp_path / "logs"
    result = malc("run", config, "--fast", "--no-status", "--json", "--forever", "--trials", "3",
                  "--logs", str(logs))
    assert result.returncode == 0, result.stderr
    trials = json_lines(result.stdout)[:-1]
    assert [(t["plan_source"], t["plan_from_trial"]) for t in trials] == [
        ("first", None), ("fallback", 0), ("fallback", 0)]
    # The same plan on the same arm: the same error, but for the settle's start state.
    assert trials[1]["max_error"] == pytest.approx(trials[0]["max_error"], rel=1e-2)
    assert "fallback: learning diverged" in result.stderr
    run_dir = only_run(logs)
    events = orjson.loads((run_dir / "run.json").read_bytes())["learning_events"]
    assert [(e["event"], e["trial"], e["plan_from_trial"]) for e in events] == [
        ("fallback", 1, 0), ("fallback", 2, 0)]
    run = read_run(run_dir)
    assert run.trials[1].record.plan.equals(run.trials[0].record.plan)
    assert run.trials[1].metadata["plan_source"] == "fallback"
    verify = malc("replay", str(run_dir), "--verify", "--json")
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_a_plan_refused_every_time_is_replayed_three_times_then_the_run_stops(malc, tmp_path):
    """A lead of one tick on the paper's pure feedforward: the lead leaves the error's last
    tick at zero, and the learned reference bends there into a torque over the elbow's 18 N m
    at the trial's end, at any gain down to 1/16. The fallback replays the best plan three times
    (``fallback_limit``), then halves the gains, then stops (exit 3), and says so per trial."""
    text = malc("config", "paper-example-2").stdout.replace("lead_ticks = 0", "lead_ticks = 1")
    config = tmp_path / "lead.toml"
    config.write_text(text)
    logs = tmp_path / "logs"
    result = malc("run", str(config), "--fast", "--no-status", "--logs", str(logs))
    assert result.returncode == 3, result.stderr
    lines = result.stdout.splitlines() + result.stderr.splitlines()
    trials = [line for line in lines if line.startswith("trial ")]
    assert len(trials) == 4
    for k, line in enumerate(trials[1:], start=1):
        best = int(line.split("plan: trial ")[1].split("'s")[0])
        assert line.endswith(f"plan: trial {best}'s (fallback)") and best < k
    fallbacks = [line for line in lines if ": fallback: learning diverged:" in line]
    assert [line.split("(refused ")[-1] for line in fallbacks] == ["1 of 3)", "2 of 3)",
                                                                   "3 of 3)"]
    assert any("still with elbow's learning gain at 0.0625 of its configured value" in line
               and line.startswith("malc: aborted: learning diverged") for line in lines)
    run_dir = only_run(logs)
    events = orjson.loads((run_dir / "run.json").read_bytes())["learning_events"]
    assert [(e["event"], e["trial"]) for e in events] == [
        ("fallback", 1), ("fallback", 2), ("fallback", 3), ("stop", 4)]
    assert events[-1]["violation"]["what"] == "feedforward torque"
    verify = malc("replay", str(run_dir), "--verify", "--json")
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_the_deadband_keeps_a_plan_that_is_good_enough(malc, tmp_path):
    # Tolerance 1 degree, deadband 0.6 of it: from the first trial under 0.6 degrees on, the
    # plan is kept as it is (the default arm is at 0.49 degrees after one update).
    config = write_config(tmp_path, "[learning]\ndeadband = 0.6\n")
    logs = tmp_path / "logs"
    result = malc("run", config, "--fast", "--no-status", "--json", "--forever", "--trials", "4",
                  "--logs", str(logs))
    assert result.returncode == 0, result.stderr
    trials = json_lines(result.stdout)[:-1]
    assert [(t["plan_source"], t["plan_from_trial"]) for t in trials] == [
        ("first", None), ("learned", 0), ("kept", 1), ("kept", 2)]
    run = read_run(only_run(logs))
    assert run.trials[3].record.plan.equals(run.trials[1].record.plan)
    verify = malc("replay", str(only_run(logs)), "--verify")
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_every_trial_says_where_its_plan_came_from_and_how_it_went(malc, tmp_path):
    result = malc("run", "--fast", "--no-status", "--json", "--forever", "--trials", "3",
                  "--logs", str(tmp_path))
    assert result.returncode == 0, result.stderr
    trials = json_lines(result.stdout)[:-1]
    for t in trials:
        assert len(t["saturated_ticks"]) == 2 and t["saturated"] == any(t["saturated_ticks"])
        assert len(t["peak_feedforward"]) == 2 and len(t["reference_drift"]) == 2
    assert [t["best_trial"] for t in trials] == [0, 1, 2]  # still improving
    assert [t["worse_trials"] for t in trials] == [0, 0, 0]
    assert trials[0]["error_ratio"] == 1.0 and trials[2]["error_ratio"] == 1.0
    # The plan for trial 1 holds gravity with a set-point offset of a few degrees.
    assert 0.02 < max(trials[1]["reference_drift"]) < 0.1



def test_verify_refuses_a_run_logged_under_another_law(malc, tmp_path):
    result = malc("run", "--fast", "--no-status", "--trials", "2", "--logs", str(tmp_path))
    assert result.returncode == 0, result.stderr
    run_dir = only_run(tmp_path)
    path = run_dir / "run.json"
    document = orjson.loads(path.read_bytes())
    assert malc("replay", str(run_dir), "--verify").returncode == 0
    document["malc_version"] = "0.1.0"  # before the law was made bounded
    path.write_bytes(orjson.dumps(document))
    refused = malc("replay", str(run_dir), "--verify")
    assert refused.returncode == 2
    assert "logged by malc 0.1.0, whose learning law differs" in refused.stderr
    assert refused.stderr.count("\n") == 1
