"""What ``malc run`` tells its user: header, trial lines, stops, overruns, a reader that leaves."""

from __future__ import annotations

import json
import math
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import mcap.reader
import pytest

from runtime.cli.run import Progress
from runtime.config import load_config
from runtime.control.loop import StopFlag
from runtime.control.sequencer import RunResult
from runtime.trial import Brake, TrialSummary


def summary(trial=0, errors=(0.05, 0.02), **changes):
    fields = {
        "run_id": "r", "arm": "arm1", "trial": trial, "law": "mac", "ticks": 1001,
        "max_error": list(errors), "rms_error": list(errors), "converged": False,
        "aborted": False, "abort_reason": None, "overruns": 0, "lateness_p50_ns": 100,
        "lateness_p99_ns": 12_300, "lateness_max_ns": 250_000, "missed_replies": 0,
    }
    fields.update(changes)
    return TrialSummary(**fields)


def started(clock="lockstep", json_lines=False):
    config = load_config("default").replace(**{"loop.clock": clock})
    progress = Progress(json_lines, config.learning.tolerance)
    stop = StopFlag()
    progress.start(config, "20261215-000000-arm1", Path("logs/20261215-000000-arm1"), stop)
    return progress, stop


def test_the_header_says_what_runs_where(capsys):
    started("realtime")
    header = capsys.readouterr().err.splitlines()
    assert header == [
        "malc run 20261215-000000-arm1: arm arm1 (2 joints: shoulder, elbow), driver sim, "
        "real time at 1000 Hz, law mac, tolerance 1 deg; logs logs/20261215-000000-arm1/; "
        "status tcp/127.0.0.1:7447"
    ]


def test_trial_lines_name_the_joints_and_their_units(capsys):
    progress, _ = started("lockstep")
    capsys.readouterr()
    progress.trial(summary(3, (math.radians(0.5), math.radians(0.25)), converged=True))
    line = capsys.readouterr().err
    assert line == ("trial   3  max |e| deg: shoulder 0.500  elbow 0.250  (tolerance 1)"
                    "  converged\n")
    # Lockstep never waits: lateness and overruns mean nothing there and are not shown.
    assert "late" not in line and "overrun" not in line


def test_real_time_lines_show_lateness_and_explain_overruns_once(capsys):
    progress, _ = started("realtime")
    capsys.readouterr()
    progress.trial(summary(0, overruns=0))
    progress.trial(summary(1, overruns=2))
    progress.trial(summary(2, overruns=5))
    lines = capsys.readouterr().err.splitlines()
    assert "late p99 12.3 us, max 250 us  overruns 0" in lines[0]
    assert lines[1].endswith("overruns 2")
    assert lines[2].startswith("malc: note: an overrun is a tick that began over one period (1 ms)")
    assert "loop.overrun_budget (20)" in lines[2]
    assert lines[3].endswith("overruns 5")
    assert len(lines) == 4


def test_a_signal_stop_reads_as_a_stop_and_an_abort_as_an_abort(capsys):
    progress, stop = started("lockstep")
    capsys.readouterr()
    progress.trial(summary(0, aborted=True, abort_reason="tick 17: torque limit on elbow",
                           abort_tick=17))
    stop.set("stopped by SIGINT", signal.SIGINT)
    progress.stops.append(brake(at_rest=True))  # the trial's stop, logged before its summary
    progress.trial(summary(1, aborted=True, abort_reason="tick 523: stopped by SIGINT",
                           abort_tick=523))
    aborted, stopped = capsys.readouterr().err.splitlines()
    assert aborted.endswith("  aborted: tick 17: torque limit on elbow")
    assert stopped.endswith("  stopped by SIGINT at tick 523: braked to rest, not learned from")
    assert "ABORTED" not in aborted + stopped
    progress.stops.append(brake(at_rest=True))  # the end of the run's
    code = progress.done(RunResult(130, 2, False, [], "stopped by SIGINT"), "r", "logs/r")
    assert code == 130
    assert capsys.readouterr().err == (
        "malc: stopped by SIGINT after 2 trials: the arm was braked to rest; logs in logs/r\n")


def brake(*, at_rest: bool, damped: bool = False) -> Brake:
    return Brake(why="stopped by SIGINT", ticks=3000, duration_s=3.0, speed_before=[1.0, 1.0],
                 speed_released=[0.0, 0.3], position_released=[0.1, 0.2], at_rest=at_rest,
                 damped=damped)


@pytest.mark.parametrize(("at_rest", "damped", "said"), [
    (True, False, "braked to rest"),
    (True, True, "damped to rest"),
    (False, False, "braked, released NOT at rest after 3.00 s"),
    (False, True, "damped, released NOT at rest after 3.00 s"),
])
def test_a_stopped_trial_and_the_run_say_how_the_arm_ended(capsys, at_rest, damped, said):
    progress, stop = started("lockstep")
    capsys.readouterr()
    stop.set("stopped by SIGINT", signal.SIGINT)
    progress.stops.append(brake(at_rest=at_rest, damped=damped))
    progress.trial(summary(0, aborted=True, abort_reason="tick 40: stopped by SIGINT",
                           abort_tick=40))
    progress.done(RunResult(130, 1, False, [], "stopped by SIGINT"), "r", "logs/r")
    trial, last = capsys.readouterr().err.splitlines()
    assert trial.endswith(f"  stopped by SIGINT at tick 40: {said}, not learned from")
    assert last == f"malc: stopped by SIGINT after 1 trial: the arm was {said}; logs in logs/r"


def run_in_shell(command: str, tmp_path: Path) -> tuple[int, str, str]:
    """Run a shell pipeline with `malc` on PATH: malc's exit code, its stderr, the pipe's end."""
    bin_dir = Path(sys.executable).parent
    script = f'exec 2>"{tmp_path}/stderr"; {command}; echo "malc exit ${{PIPESTATUS[0]}}"'
    done = subprocess.run(
        ["bash", "-c", script], capture_output=True, text=True, timeout=120, cwd=tmp_path,
        env={"PATH": f"{bin_dir}:/usr/bin:/bin", "HOME": str(tmp_path)},
    )
    code = int(done.stdout.strip().splitlines()[-1].split()[-1])
    return code, (tmp_path / "stderr").read_text(), done.stdout


def assert_logs_finished(run_dir: Path, trials_at_least: int) -> None:
    """Every trial file finished (no .part) and readable by the mcap library's own reader."""
    files = sorted(run_dir.glob("trial-*"))
    assert len(files) >= trials_at_least
    assert all(f.name.endswith(".mcap") and ".part" not in f.name for f in files), files
    for path in files:
        with path.open("rb") as stream:
            reader = mcap.reader.make_reader(stream)
            assert reader.get_summary() is not None  # finished: summary section written
            assert sum(1 for _ in reader.iter_messages(topics=["/malc/trial"])) == 1


def test_a_closed_stdout_stops_the_run_cleanly_with_exit_130(tmp_path):
    code, stderr, stdout = run_in_shell(
        "malc run --fast --no-status --json --logs runs | head -1", tmp_path)
    first = json.loads(stdout.splitlines()[0])
    assert first["trial"] == 0
    assert code == 130, stderr
    assert "Traceback" not in stderr and "Exception ignored" not in stderr
    assert "malc: stopped after" in stderr and "stdout closed" in stderr
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert_logs_finished(run_dir, 1)
    # The logs are whole: every learning update recomputes bit for bit from them.
    verify = subprocess.run(
        [sys.executable, "-m", "runtime", "replay", str(run_dir), "--verify"],
        capture_output=True, text=True, timeout=120,
    )
    assert verify.returncode == 0, verify.stdout + verify.stderr


def test_a_closed_stderr_stops_a_long_run_after_the_trial_in_progress(tmp_path):
    # Human output goes to stderr: `head -1` takes the header and leaves.
    code, _, stdout = run_in_shell(
        "malc run paper-example-2 --fast --no-status --logs runs 2>&1 | head -1", tmp_path)
    assert stdout.startswith("malc run ")
    assert code == 130
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert_logs_finished(run_dir, 1)
    assert len(list(run_dir.glob("trial-*"))) < 19  # paper-example-2 needs 19 to converge


@pytest.mark.parametrize("command", [
    "malc replay runs --json | head -1",
    "malc config | head -c 10",
])
def test_other_commands_end_quietly_on_a_closed_stdout(tmp_path, command):
    subprocess.run([sys.executable, "-m", "runtime", "run", "paper-example-2", "--fast",
                    "--no-status", "--logs", str(tmp_path / "runs")], capture_output=True,
                   timeout=120)
    code, stderr, _ = run_in_shell(command, tmp_path)
    assert code in (0, 130)  # 0 when all of it fitted into the pipe before the reader left
    assert "Traceback" not in stderr and "Exception ignored" not in stderr


def test_a_signal_stop_in_real_time_says_stopped_not_aborted(tmp_path):
    config = tmp_path / "run.toml"
    config.write_text("[loop]\noverrun_budget = 100000\n")  # about signals, not timing
    process = subprocess.Popen(
        [sys.executable, "-m", "runtime", "run", str(config), "--no-status", "--forever",
         "--logs", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        # In the first trial once it has begun (its log file is there), however long the host
        # took to get there.
        deadline = time.monotonic() + 240
        while not list(tmp_path.glob("*/trial-0000.mcap.part")):
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.02)
        process.send_signal(signal.SIGINT)
        _, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 130, stderr
    assert "ABORTED" not in stderr and "aborted" not in stderr
    assert re.fullmatch(r"malc: stopped by SIGINT after \d+ trials?: the arm was braked to rest; "
                        r"logs in \S+", stderr.splitlines()[-1]), stderr
