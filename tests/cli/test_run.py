"""``malc run`` end to end on the simulated arm: convergence, exit codes, aborts, signals."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.control.loop import LockstepClock, Loop
from runtime.control.sequencer import Sequencer
from runtime.learning import make_learner
from runtime.paths import desired_path
from tests.helpers.malc import ROOT


def write_config(tmp_path, text: str, name: str = "run.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def json_lines(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines()]


def test_default_run_converges_within_six_trials(malc, tmp_path):
    result = malc("run", "--fast", "--no-status", "--json", "--logs", str(tmp_path))
    assert result.returncode == 0, result.stderr
    lines = json_lines(result.stdout)  # stdout carries JSON lines only
    trials, final = lines[:-1], lines[-1]
    assert final["converged"] is True and final["exit_code"] == 0
    assert final["trials"] == len(trials) <= 6
    assert all(not t["aborted"] for t in trials)
    assert max(trials[-1]["max_error"]) <= math.radians(1.0)
    # the learner keeps improving: the first trial is far worse than the last
    assert max(trials[0]["max_error"]) > 3 * max(trials[-1]["max_error"])
    for key in ("run_id", "arm", "trial", "law", "ticks", "rms_error", "overruns",
                "lateness_p50_ns", "lateness_p99_ns", "lateness_max_ns", "missed_replies"):
        assert key in trials[0]


def test_requested_trials_run_exit_zero_and_keep_improving(malc, tmp_path):
    config = write_config(tmp_path, "[learning]\ntolerance_deg = 0.001\n")
    result = malc("run", config, "--fast", "--no-status", "--json", "--trials", "4",
                  "--logs", str(tmp_path))
    assert result.returncode == 0, result.stderr
    lines = json_lines(result.stdout)
    assert [t["trial"] for t in lines[:-1]] == [0, 1, 2, 3]
    assert lines[-1]["converged"] is False
    worst = [max(t["max_error"]) for t in lines[:-1]]
    assert worst == sorted(worst, reverse=True)  # past 1 degree, still improving


def test_not_converged_within_the_allowed_trials_exits_one(malc, tmp_path):
    config = write_config(
        tmp_path, "[learning]\nmax_trials = 2\ntolerance_deg = 0.01\n[loop]\nclock = 'lockstep'\n"
    )
    result = malc("run", config, "--no-status", "--logs", str(tmp_path))
    assert result.returncode == 1, result.stderr
    assert "not converged after 2 trials" in result.stderr


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[learning]\nlaw = 'magic'\n", "learning.law: must be one of"),
        ("[learning]\ns = [0.5, 1.5]\n", "learning.s[1]: must be <= 1.0"),
        ("[learning]\nkp = [1.0]\n", "learning.kp: needs one entry per joint"),
        ("[loop]\nrate_hz = 'fast'\n", "loop.rate_hz: must be a number"),
        ("[arm]\ncolour = 'red'\n", "arm.colour: unknown key"),
        ("[arm\n", "not valid TOML"),
        ("[arm]\nname = '../../escaped'\n", "arm.name: '../../escaped' must be"),
        ("[loop]\ncpu = 99999999999999999999\n", "loop.cpu: must be within"),
        ("[loop]\nrate_hz = 1" + "0" * 400 + "\n", "loop.rate_hz: must be a number of sane"),
        ("a = " + "[" * 3000 + "]" * 3000 + "\n", "nested too deeply"),
        ("[linear_plant]\nduration = 1.0\n", "describes a linear plant"),
    ],
)
def test_bad_config_is_one_line_and_exit_two(malc, tmp_path, text, message):
    result = malc("run", write_config(tmp_path, text), "--fast", "--no-status")
    assert result.returncode == 2
    assert message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "Traceback" not in result.stderr


def test_missing_config_and_bad_arguments_exit_two(malc, tmp_path):
    for args in (("run", str(tmp_path / "nope.toml")), ("run", "no-such-config"),
                 ("run", "--trials", "0"), ("run", "--driver", "warp-drive"), ("run", "--bogus"),
                 ("run", "--logs", ""), ("check", "y" * 300), ("replay", "y" * 300)):
        result = malc(*args)
        assert result.returncode == 2, args
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
        assert "Traceback" not in result.stderr


def test_task_beyond_the_velocity_limit_is_refused_before_moving(malc, tmp_path):
    config = write_config(tmp_path, "[arm.limits]\nvelocity = [1.0, 1.0]\n")
    result = malc("run", config, "--fast", "--no-status", "--logs", str(tmp_path / "logs"))
    assert result.returncode == 2
    assert "task refused: shoulder velocity" in result.stderr
    assert not (tmp_path / "logs").exists()  # nothing ran, nothing was written


def test_check_validates_without_moving(malc):
    result = malc("check", "default")
    assert result.returncode == 0, result.stderr
    assert "valid" in result.stdout and "nothing moved" in result.stdout


def test_check_runs_the_drivers_own_checks(malc, tmp_path):
    # The default's damping (kd 30) is more than the MIT protocol can carry (kd <= 5).
    config = write_config(tmp_path, "[driver]\nname = 'mit-can'\n")
    result = malc("check", config)
    assert result.returncode == 2
    assert "learning.kd[0]: 30 exceeds the range of motor AK10-9" in result.stderr


def _sequencer(config, driver):
    desired = desired_path(config)
    learner = make_learner(config, desired)
    loop = Loop(driver, LockstepClock(start_ns=0), round(1e9 / config.loop.rate_hz))
    sequencer = Sequencer(config, driver, learner, desired, loop=loop, run_id="test",
                          on_notice=lambda text: None)
    return sequencer, learner.first_plan()


def test_envelope_violation_aborts_exit_three_and_leaves_the_arm_at_rest():
    config = load_config("default").replace(**{"safety.envelope_deg": 2.0})
    with build_driver(config) as driver:
        driver.enable()
        sequencer, plan = _sequencer(config, driver)
        result = sequencer.run(plan)
        state = driver.read(sequencer.state)
        assert result.exit_code == 3
        assert "tracking error" in result.reason
        assert result.summaries[-1].aborted is True
        assert np.all(np.abs(state.qd) < 0.05)  # braked to rest and held
        limits = config.arm.limits
        assert np.all(state.q > limits.position_min) and np.all(state.q < limits.position_max)


def test_lockstep_runs_are_deterministic():
    config = load_config("default")
    records = []
    for _ in range(2):
        with build_driver(config) as driver:
            driver.enable()
            sequencer, plan = _sequencer(config, driver)
            assert sequencer.reset() is None
            record, _ = sequencer.play_trial(plan, 0)
            records.append(record)
    assert np.array_equal(records[0].q, records[1].q)
    assert np.array_equal(records[0].qd, records[1].qd)
    assert np.array_equal(records[0].tau, records[1].tau)


def test_settle_brings_the_arm_to_the_start_state():
    config = load_config("default")
    with build_driver(config) as driver:
        driver.enable()
        driver.reset_state(np.array([0.5, -0.4]), np.zeros(2))
        sequencer, _ = _sequencer(config, driver)
        assert sequencer.reset() is None
        state = driver.read(sequencer.state)
        assert np.all(np.abs(state.q - sequencer.desired.start) <= math.radians(0.05))
        assert np.all(np.abs(state.qd) <= 0.01)


def test_paper_example_two_through_the_runtime_matches_malc_paper(malc, tmp_path):
    paper = malc("paper", "--example", "2", "--json")
    assert paper.returncode == 0, paper.stderr
    expected = json.loads(paper.stdout)["examples"][0]["iterations_to_tolerance"]
    result = malc("run", "paper-example-2", "--no-status", "--json", "--logs", str(tmp_path))
    assert result.returncode == 0, result.stderr
    final = json_lines(result.stdout)[-1]
    assert final["converged"]
    updates = final["trials"] - 1  # trial 0 is u_0; k iterations are k learning updates
    assert abs(updates - expected) <= 1


def wait_for_trial_file(logs, process, timeout: float = 240.0) -> None:
    """Until the run's first trial is streaming to its file (the trial has begun)."""
    deadline = time.monotonic() + timeout
    while not list(logs.glob("*/trial-0000.mcap.part")):
        assert process.poll() is None, process.stderr.read()
        assert time.monotonic() < deadline, "the first trial never began"
        time.sleep(0.02)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_stops_the_trial_safely_and_exits_130(tmp_path, signum):
    # A shared test machine may overrun now and then: this test is about signals, not timing.
    config = write_config(tmp_path, "[loop]\noverrun_budget = 100000\n")
    process = subprocess.Popen(
        [sys.executable, "-m", "runtime", "run", config, "--no-status", "--forever", "--json",
         "--logs", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        # Real time: the signal lands in the first trial, once it has begun (its log file is
        # there), however long the host took to start the run and reset the arm.
        wait_for_trial_file(tmp_path, process)
        process.send_signal(signum)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, stderr
    lines = json_lines(stdout)
    final = lines[-1]
    assert final["exit_code"] == 130
    assert "Traceback" not in stderr
    name = signal.Signals(signum).name
    assert final["reason"] == f"stopped by {name}"
    assert lines[-2]["trial"] == 0 and lines[-2]["aborted"] is True  # stopped inside it


def test_a_stop_during_the_reset_move_brakes_the_arm_to_rest():
    config = load_config("default")
    with build_driver(config) as driver:
        driver.enable()
        driver.reset_state(np.array([1.2, -0.8]), np.zeros(2))
        sequencer, plan = _sequencer(config, driver)
        writes = []
        write = driver.send

        def counting_write(*command):
            writes.append(command)
            if len(writes) == 400:  # mid-move: the arm is travelling at speed
                sequencer.stop.set("stopped by SIGTERM", signal.SIGTERM)
            write(*command)

        driver.send = counting_write
        result = sequencer.run(plan)
        state = driver.read(sequencer.state)
    assert result.exit_code == 130 and result.trials == 0
    assert len(writes) > 400  # the brake ran after the stop
    assert np.all(np.abs(state.qd) < 0.05)


def test_resume_after_a_stop_in_the_first_open_loop_trial_learns_as_if_never_stopped(
    malc, tmp_path
):
    # Lockstep, with the signal sent by the run itself on its 300th command of trial 0
    # (tests/helpers/fault_probe.py): the stop lands inside the paper's open-loop trial 0 on
    # any host, as a real-time run could only make likely.
    logs = tmp_path / "logs"
    probe = {"signals": {"phase": "trial", "after": 300, "count": 1, "signum": 2}}
    stopped = subprocess.run(
        [sys.executable, "-m", "tests.helpers.fault_probe", str(tmp_path / "probe.json"), "run",
         "paper-example-2", "--no-status", "--logs", str(logs)],
        capture_output=True, text=True, timeout=300, cwd=ROOT,
        env={**os.environ, "MALC_PROBE": json.dumps(probe)})
    assert stopped.returncode == 130, stopped.stderr
    (run_dir,) = logs.iterdir()
    (part,) = run_dir.glob("trial-0000.mcap*")
    assert part.name == "trial-0000.mcap", part  # the stopped trial 0, finished as stopped
    resumed = malc("run", "--resume", str(run_dir), "--fast", "--no-status", "--json",
                   "--trials", "2")
    assert resumed.returncode == 0, resumed.stderr
    fresh = malc("run", "paper-example-2", "--no-status", "--json", "--trials", "2",
                 "--logs", str(tmp_path / "fresh"))
    resumed_trials, fresh_trials = json_lines(resumed.stdout)[:-1], json_lines(fresh.stdout)[:-1]
    assert [t["trial"] for t in resumed_trials] == [1, 2]  # after the stopped trial 0
    assert [t["max_error"] for t in resumed_trials] == [t["max_error"] for t in fresh_trials]
    verify = malc("replay", str(run_dir), "--verify")
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_resume_refuses_a_config_or_another_log_folder(malc, tmp_path):
    result = malc("run", "default", "--resume", str(tmp_path))
    assert result.returncode == 2
    assert "cannot be given with it" in result.stderr


def test_a_fault_in_the_reset_is_in_run_json_and_in_the_final_json_line(malc, tmp_path):
    # A settle that cannot succeed in the time given: the run aborts before trial 0.
    config = write_config(tmp_path, "[reset]\nsettle_timeout = 0.001\nsettle_deg = 0.0001\n")
    result = malc("run", config, "--fast", "--no-status", "--json", "--logs", str(tmp_path / "l"))
    assert result.returncode == 3
    final = json_lines(result.stdout)[-1]
    assert final["exit_code"] == 3 and "did not settle" in final["reason"]
    assert "did not settle" in result.stderr
    (run_dir,) = (tmp_path / "l").iterdir()
    faults = json.loads((run_dir / "run.json").read_text())["faults"]
    assert faults[0]["phase"] == "reset" and faults[0]["trial"] == 0
    assert "did not settle" in faults[0]["reason"]
