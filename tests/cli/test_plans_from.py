"""Learning kept across runs: ``malc run --plans-from RUN`` (``learning.plans_from``) starts from
the best plan of an earlier run of the same arm and task, after that run was killed too; a plan
learned for another problem is refused in one line naming what differs; ``replay --verify``
checks the carried plan against the earlier run's own file."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys

import pytest

from tests.helpers.malc import run_malc

RUN = ("--fast", "--no-status", "--json")


def lines(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]


def worst(summary: dict) -> float:
    return max(summary["max_error"])


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """A daemon of the default arm (lockstep), killed with SIGKILL after its sixth trial: its
    folder, and the summaries it printed."""
    logs = tmp_path_factory.mktemp("carry") / "logs"
    process = subprocess.Popen(
        [sys.executable, "-m", "runtime", "run", *RUN, "--forever", "--logs", str(logs)],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    summaries = []
    try:
        assert process.stdout is not None
        for line in process.stdout:
            summaries.append(json.loads(line))
            if len(summaries) == 6:
                break
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=60)
    (run,) = [d for d in logs.iterdir() if d.is_dir()]
    return logs, run, summaries


def test_after_a_kill_the_next_run_starts_at_the_learned_error(killed_run, tmp_path):
    logs, run, before = killed_run
    best = min(before, key=worst)
    first = before[0]
    assert worst(first) > math.radians(3)  # the model's first plan: 3.6 degrees on this arm
    done = run_malc("run", *RUN, "--trials", "3", "--forever", "--logs", str(tmp_path),
                    "--plans-from", str(logs))  # a folder of runs: its newest, the killed one
    assert done.returncode == 0, done.stderr
    assert f"starting from the plan of trial {best['trial']} of run {run.name}" in done.stderr
    after = lines(done.stdout)
    trial0 = after[0]
    assert trial0["plan_source"] == "carried"
    assert trial0["plan_from_run"] == run.name and trial0["plan_from_trial"] == best["trial"]
    # Within twice the earlier run's best, not at the first plan's error.
    assert worst(trial0) <= 2 * worst(best)
    assert worst(trial0) < worst(first) / 20
    assert after[1]["plan_source"] == "learned" and "plan_from_run" not in after[1]
    (new,) = [d for d in tmp_path.iterdir() if d.is_dir() and d.name != run.name]
    document = json.loads((new / "run.json").read_text())
    assert document["plans_from"]["run"] == str(run.resolve())
    assert document["plans_from"]["tasks"]["task"]["trial"] == best["trial"]
    assert document["tasks"]["task"]["plan_hash"].startswith("sha256:")
    # Every plan of the new run recomputed: the first against the earlier run's file.
    verified = run_malc("replay", str(new), "--verify", "--json")
    assert verified.returncode == 0, verified.stdout + verified.stderr
    assert lines(verified.stdout)[-1]["verified_trials"] == [0, 1, 2]
    # The earlier run gone, the first plan cannot be checked; the updates after it still are.
    moved = tmp_path / "elsewhere"
    shutil.copytree(run, moved)
    try:
        (run / f"trial-{best['trial']:04d}.mcap").unlink()
        again = run_malc("replay", str(new), "--verify")
        assert again.returncode == 0, again.stdout
        assert "verify: ok, 2 plan(s) recomputed bit for bit; skipped [0]" in again.stdout
    finally:
        shutil.copy(moved / f"trial-{best['trial']:04d}.mcap", run)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("learning.kp", "[300.0, 150.0]", "the gains (learning.kp, kd) differ: learning.kp is "
     "[400.0,150.0] there, [300.0,150.0] here"),
    ("model.m1", "1.6", "the model differs: model.m1 is 1.5 there, 1.6 here"),
    ("task.duration", "1.2", "the task (its desired path) differs: its path is another (1001 "
     "ticks there, 1201 here"),
    ("learning.s", "0.9", "the law and its parameters differ: learning.s is [0.95,0.95] there, "
     "[0.9,0.9] here"),
])
def test_a_plan_learned_for_another_problem_is_refused_naming_what_differs(
        killed_run, tmp_path, key, value, message):
    _, run, _ = killed_run
    section, name = key.split(".")
    config = tmp_path / "changed.toml"
    config.write_text(f"[{section}]\n{name} = {value}\n")
    done = run_malc("run", str(config), *RUN, "--logs", str(tmp_path / "logs"),
                    "--plans-from", str(run))
    assert done.returncode == 2
    last = done.stderr.strip().splitlines()
    assert len(last) == 1, done.stderr  # one line, before anything: no header, no folder
    assert last[0].startswith(f"malc: error: --plans-from {run}: task task's plan was learned "
                              "for another problem: ")
    assert message in last[0]
    assert not (tmp_path / "logs").exists()


def test_another_arm_has_no_plans_to_carry(killed_run, tmp_path):
    logs, run, _ = killed_run
    config = tmp_path / "other.toml"
    config.write_text('[arm]\nname = "arm2"\n')
    done = run_malc("run", str(config), *RUN, "--logs", str(tmp_path / "logs"),
                    "--plans-from", str(logs))
    assert done.returncode == 2
    assert done.stderr.strip() == (f"malc: error: --plans-from {logs}: no run of arm arm2 there "
                                   "with a complete trial of its task")
    named = run_malc("run", str(config), *RUN, "--logs", str(tmp_path / "logs"),
                     "--plans-from", str(run))
    assert named.returncode == 2
    assert 'the arm differs: arm.name is "arm1" there, "arm2" here' in named.stderr


def test_a_daemon_carries_from_its_newest_run_by_its_config(tmp_path):
    """``learning.plans_from = "newest"``: the first start has nothing to carry (said, and the
    first plan), each later start carries from the run before."""
    config = tmp_path / "daemon.toml"
    config.write_text('[learning]\nplans_from = "newest"\n[logs]\ndir = "logs"\n')
    first = run_malc("run", str(config), *RUN, "--trials", "4", "--forever", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    assert "learning.plans_from: no earlier run of arm arm1 in logs with a complete trial of " \
        "every task: starting from the first plans" in first.stderr
    assert lines(first.stdout)[0]["plan_source"] == "first"
    second = run_malc("run", str(config), *RUN, "--trials", "1", cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    carried = lines(second.stdout)[0]
    assert carried["plan_source"] == "carried"
    assert carried["plan_from_trial"] == min(lines(first.stdout)[:4], key=worst)["trial"]


def test_a_relative_plans_from_is_beside_the_config(killed_run, tmp_path, monkeypatch):
    logs, run, _ = killed_run
    folder = tmp_path / "cell"
    folder.mkdir()
    os.symlink(logs, folder / "earlier")
    (folder / "arm.toml").write_text('[learning]\nplans_from = "earlier"\n')
    monkeypatch.chdir(tmp_path)
    from runtime.config import load_config

    assert load_config("cell/arm.toml").learning.plans_from == str(folder / "earlier")


def test_a_resumed_carried_run_whose_trials_never_completed_starts_from_the_carried_plan_again(
        killed_run, tmp_path):
    logs, run, _ = killed_run
    done = run_malc("run", *RUN, "--trials", "1", "--logs", str(tmp_path), "--plans-from",
                    str(run))
    assert done.returncode == 0, done.stderr
    (new,) = [d for d in tmp_path.iterdir() if d.is_dir()]
    trial0 = lines(done.stdout)[0]
    (new / "trial-0000.mcap").unlink()  # as if it had never completed
    resumed = run_malc("run", "--resume", str(new), *RUN, "--trials", "1")
    assert resumed.returncode == 0, resumed.stderr
    again = lines(resumed.stdout)[0]
    assert again["trial"] == 0 and again["plan_source"] == "carried"
    assert again["plan_from_trial"] == trial0["plan_from_trial"]
    assert worst(again) == pytest.approx(worst(trial0), rel=0.5)
