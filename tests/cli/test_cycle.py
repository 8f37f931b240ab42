"""A cycle of tasks through the command line: the config's ``[tasks.<name>]`` and ``cycle``,
refused in one line when they do not fit together; the run's ``--json`` lines, trial files,
``run.json`` and ``malc replay`` (a table per task, ``--verify``) naming the task; ``--resume``
after a kill in the middle of a cycle, and ``--plans-from`` carrying every task."""

from __future__ import annotations

import json
import signal
import subprocess
import sys

import pytest
from mcap.reader import make_reader

from tests.helpers.malc import run_malc

RUN = ("--fast", "--no-status", "--json")
TASKS = ["out", "back", "swing"]

CELL = """
cycle = ["out", "back", "swing"]

[arm]
name = "cell"
plane = "horizontal"

[tasks.out]
kind = "waypoints"
[tasks.out.waypoints]
points = [[0.0, 0.0], [0.8, -0.6]]
velocity = 2.0
acceleration = 8.0
jerk = 80.0

[tasks.back]
kind = "waypoints"
[tasks.back.waypoints]
points = [[0.8, -0.6], [0.4, 0.2], [0.0, 0.0]]
velocity = 2.0
acceleration = 8.0
jerk = 80.0

[tasks.swing]
kind = "waypoints"
[tasks.swing.waypoints]
points = [[0.3, 0.9], [-0.2, 0.4], [0.0, 0.0]]
velocity = 2.0
acceleration = 8.0
jerk = 80.0

[learning]
kp = [400.0, 150.0]
kd = [30.0, 10.0]
tolerance_deg = 0.01
"""


def lines(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]


def worst(summary: dict) -> float:
    return max(summary["max_error"])


@pytest.fixture(scope="module")
def config(tmp_path_factory):
    path = tmp_path_factory.mktemp("cell") / "cell.toml"
    path.write_text(CELL)
    return path


@pytest.fixture(scope="module")
def two_cycles(config, tmp_path_factory):
    """Two cycles of the three tasks (``--trials 2``: two trials of each): the run folder and
    its --json lines."""
    logs = tmp_path_factory.mktemp("logs")
    done = run_malc("run", str(config), *RUN, "--trials", "2", "--logs", str(logs))
    assert done.returncode == 0, done.stderr
    (run,) = [d for d in logs.iterdir() if d.is_dir()]
    return run, lines(done.stdout)


@pytest.mark.parametrize("edit, message", [
    ('cycle = ["out", "back", "swing", "lift"]',
     "cycle[3]: no task 'lift' (tasks: out, back, swing)"),
    ('cycle = ["out", "back"]', "tasks.swing: not in cycle (out, back): a task that never plays"),
    ('cycle = ["out", "back", "swing"]\n[task]\nkind = "paper"',
     "task: give either one [task] or [tasks.<name>] tables (a cycle), not both"),
    ('cycle = ["out", "back", "swing"]\n[tasks."a b"]\nkind = "paper"',
     "tasks.a b: a task's name is 1-64 letters"),
    ('cycle = ["out", "back", "swing"]\n[tasks.back.waypoints]\npoints = [[0.8, -0.6]]',
     "tasks.back.waypoints.points: at least two waypoints are needed"),
])
def test_a_cycle_that_does_not_fit_together_is_one_line_exit_2(tmp_path, edit, message):
    text = CELL.replace('cycle = ["out", "back", "swing"]', edit)
    if "[tasks.back.waypoints]\npoints = [[0.8, -0.6]]" in edit:  # replaces back's table
        text = CELL.replace('[tasks.back.waypoints]\npoints = [[0.8, -0.6], [0.4, 0.2], '
                            '[0.0, 0.0]]', '[tasks.back.waypoints]\npoints = [[0.8, -0.6]]')
    path = tmp_path / "bad.toml"
    path.write_text(text)
    done = run_malc("run", str(path), *RUN, "--trials", "1", "--logs", str(tmp_path / "logs"))
    assert done.returncode == 2, done.stderr
    (line,) = done.stderr.strip().splitlines()
    assert message in line and "Traceback" not in done.stderr
    assert not (tmp_path / "logs").exists()  # refused before anything ran


def test_a_task_out_of_the_limits_is_refused_by_name_before_anything_moves(config, tmp_path):
    text = config.read_text().replace("points = [[0.3, 0.9], [-0.2, 0.4], [0.0, 0.0]]",
                                      "points = [[0.3, 0.9], [-0.2, 9.0], [0.0, 0.0]]")
    path = tmp_path / "far.toml"
    path.write_text(text)
    done = run_malc("run", str(path), *RUN, "--trials", "1", "--logs", str(tmp_path / "logs"))
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().startswith("malc: ") and "task swing: " in done.stderr
    assert not (tmp_path / "logs").exists()


def test_every_record_of_the_run_names_the_task(two_cycles):
    run, summaries = two_cycles
    trials, final = summaries[:-1], summaries[-1]
    assert [s["task"] for s in trials] == TASKS * 2
    assert [s["task_trial"] for s in trials] == [0, 0, 0, 1, 1, 1]
    assert [s["plan_from_trial"] for s in trials[3:]] == [0, 1, 2]
    assert final["trials"] == 6 and final["exit_code"] == 0
    # The files stay trial-NNNN.mcap in play order; each names its task, read by mcap's reader.
    for k, summary in enumerate(trials):
        with open(run / f"trial-{k:04d}.mcap", "rb") as f:
            metadata = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
        assert metadata["malc.trial"]["task"] == summary["task"]
        assert metadata["malc.trial"]["task_trial"] == str(summary["task_trial"])
    document = json.loads((run / "run.json").read_text())
    assert document["config"]["cycle"] == TASKS and list(document["config"]["tasks"]) == TASKS
    assert "task" not in document["config"]
    assert sorted(document["tasks"]) == sorted(TASKS)
    hashes = {document["tasks"][name]["plan_hash"] for name in TASKS}
    assert len(hashes) == 3  # each task's plan depends on its own path


def test_replay_prints_a_table_per_task_and_verifies_each_tasks_updates(two_cycles):
    run, _ = two_cycles
    table = run_malc("replay", str(run))
    assert table.returncode == 0, table.stderr
    out = table.stdout
    assert "6 trial(s) of 3 tasks (out, back, swing)" in out
    heads = [out.index(f"task {name}: 2 trial(s)") for name in TASKS]
    assert heads == sorted(heads)
    # Under each task's heading its own trials: back's are trials 1 and 4.
    back = out[heads[1]:heads[2]].splitlines()
    assert [row.split()[0] for row in back[3:]] == ["1", "4"]
    verified = run_malc("replay", str(run), "--verify", "--json")
    assert verified.returncode == 0, verified.stdout + verified.stderr
    rows = lines(verified.stdout)
    assert [row["task"] for row in rows[:-1]] == TASKS * 2
    # Every update recomputed, each task's by its own learner from its own last trial (one
    # learner over all the trials would differ from trial 3 on, in ticks and in values).
    assert rows[-1]["verified_trials"] == list(range(6))


def test_a_run_killed_mid_cycle_resumes_at_its_task_with_every_tasks_learning(config, tmp_path):
    logs = tmp_path / "logs"
    process = subprocess.Popen(
        [sys.executable, "-m", "runtime", "run", str(config), *RUN, "--forever",
         "--logs", str(logs)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    before = []
    try:
        assert process.stdout is not None
        for line in process.stdout:
            before.append(json.loads(line))
            if len(before) == 4:  # out, back, swing, out: killed during back's second trial
                break
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=60)
    (run,) = [d for d in logs.iterdir() if d.is_dir()]
    done = run_malc("run", *RUN, "--resume", str(run), "--trials", "1")
    assert done.returncode == 0, done.stderr
    after = lines(done.stdout)[:-1]
    # It goes on at trial 4, back's second, learned from back's first (trial 1); then each task
    # plays its one trial of this invocation.
    assert after[0]["trial"] == 4 and after[0]["task"] == "back"
    assert after[0]["task_trial"] == 1 and after[0]["plan_from_trial"] == 1
    assert [s["task"] for s in after] == ["back", "swing", "out"]
    assert after[1]["plan_from_trial"] == 2 and after[2]["plan_from_trial"] == 3
    verified = run_malc("replay", str(run), "--verify", "--json")
    assert verified.returncode == 0, verified.stdout + verified.stderr


def test_plans_from_carries_every_task_its_own_best_plan(two_cycles, config, tmp_path):
    run, before = two_cycles
    best = {name: min((s for s in before[:-1] if s["task"] == name), key=worst)
            for name in TASKS}
    done = run_malc("run", str(config), *RUN, "--trials", "1", "--logs", str(tmp_path),
                    "--plans-from", str(run))
    assert done.returncode == 0, done.stderr
    after = lines(done.stdout)[:-1]
    assert [s["task"] for s in after] == TASKS
    for summary in after:
        source = best[summary["task"]]
        assert summary["plan_source"] == "carried" and summary["plan_from_run"] == run.name
        assert summary["plan_from_trial"] == source["trial"]
        assert worst(summary) <= 2 * worst(source)
    (new,) = [d for d in tmp_path.iterdir() if d.is_dir()]
    verified = run_malc("replay", str(new), "--verify", "--json")
    assert verified.returncode == 0, verified.stdout + verified.stderr
    # One task's path changed: its plan is not carried, and the line names the task.
    moved = tmp_path / "moved.toml"
    moved.write_text(config.read_text().replace("[[0.0, 0.0], [0.8, -0.6]]",
                                                "[[0.0, 0.0], [0.7, -0.6]]"))
    refused = run_malc("run", str(moved), *RUN, "--trials", "1", "--logs", str(tmp_path / "x"),
                       "--plans-from", str(run))
    assert refused.returncode == 2, refused.stderr
    (line,) = refused.stderr.strip().splitlines()
    assert "task out" in line


def test_check_reports_every_task_of_the_cycle(config):
    done = run_malc("check", str(config), "--json")
    # The prediction starts each trial anywhere within the settle's window, so at this config's
    # 0.01 degree tolerance it forecasts a floor above it (exit 1) where the run gets below it
    # (runtime/learning/CHECK.md, what is not modelled): each task is still reported, its law's
    # learning map converging.
    assert done.returncode in (0, 1), done.stderr
    report = json.loads(done.stdout)
    assert report["cycle"] == TASKS and list(report["tasks"]) == TASKS
    ticks = [report["tasks"][name]["ticks"] for name in TASKS]
    assert len(set(ticks)) == 3 and report["ticks"] == ticks[0]  # the first task's at the top
    for name in TASKS:
        prediction = report["tasks"][name]["prediction"]
        assert prediction["ticks"] == report["tasks"][name]["ticks"], name
        assert prediction["map"]["verdict"] == "converges" and prediction["map"]["rho"] < 1, name
