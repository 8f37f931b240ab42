"""Bad input the fault campaign found to give tracebacks: each is now one line and exit 2 (or a
clean 130 for an early Ctrl-C), and nothing already written is lost."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.control.loop import LockstepClock, Loop
from runtime.control.sequencer import KEPT_SUMMARIES, Sequencer
from runtime.learning import make_learner
from runtime.paths import desired_path


def write(tmp_path, text: str, name: str = "bad.toml") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


@pytest.mark.parametrize("text, message", [
    ("[model]\nm1 = 1e308\nm2 = 1e308\n", "model.m1: must be <= 10000.0"),
    ("[model]\nl = 1e308\n", "model.l: must be <= 100.0"),
    ('[logs]\ndir = "a\\u0000b"\n', "logs.dir: must not contain a NUL byte"),
    ('[arm]\nname = "arm\\u0000"\n', "arm.name: must not contain a NUL byte"),
    ('[arm]\nurdf = "a\\u0000b"\n', "arm.urdf: must not contain a NUL byte"),
    ('[arm]\njoints = ["", "elbow"]\n', "arm.joints[0]: a joint name must not be empty"),
    ('[model]\nkind = "urdf"\nurdf = "a\\u0000b"\n', "model.urdf: must not contain a NUL byte"),
    ("[reset]\nsettle_timeout = 1e308\n", "reset.settle_timeout: must be <= 3600.0"),
    ("[safety]\ndamping_kd = [5.0]\n", "safety.damping_kd: needs one entry per joint (2)"),
    ("[safety]\nbrake_timeout = 0\n", "safety.brake_timeout: must be > 0.0"),
])
def test_values_that_gave_tracebacks_are_one_line(malc, tmp_path, text, message):
    for command in (("run", "--fast", "--no-status", "--logs", str(tmp_path / "l")), ("check",)):
        result = malc(command[0], write(tmp_path, text), *command[1:])
        assert result.returncode == 2, result.stderr
        assert message in result.stderr and "Traceback" not in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "l").exists()  # no run folder left behind


def test_damping_beyond_what_the_protocol_carries_is_refused(malc, tmp_path):
    from importlib import resources

    can = (resources.files("runtime.config") / "packaged" / "can-emulated.toml").read_text()
    result = malc("check", write(tmp_path, can + "\n[safety]\ndamping_kd = [5.0, 6.0]\n"))
    assert result.returncode == 2
    assert "safety.damping_kd[1]: 6 exceeds the range of motor AK80-9" in result.stderr


def test_a_home_relative_log_folder_is_expanded(malc, tmp_path, monkeypatch):
    config = write(tmp_path, '[logs]\ndir = "~/malc-logs"\n')
    home = tmp_path / "home"
    home.mkdir()
    done = subprocess.run(
        [sys.executable, "-m", "runtime", "run", config, "--fast", "--no-status", "--trials", "1"],
        capture_output=True, text=True, cwd=tmp_path, timeout=300,
        env={**__import__("os").environ, "HOME": str(home)},
    )
    assert done.returncode == 0, done.stderr
    assert len(list((home / "malc-logs").iterdir())) == 1
    assert not (tmp_path / "~").exists()


@pytest.mark.parametrize("value", ["inf", "nan", "-1", "1e9"])
def test_monitor_refuses_a_timeout_it_would_wait_forever_for(malc, value):
    result = malc("monitor", "--once", "--timeout", value, timeout=30)
    assert result.returncode == 2 and "--timeout: must be a number of seconds" in result.stderr


def _sigint_blocked(pid: int) -> bool:
    """Whether process ``pid`` blocks SIGINT (``/proc/PID/status``, ``SigBlk``)."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    blocked = next(line for line in text.splitlines() if line.startswith("SigBlk:"))
    return bool(int(blocked.split()[1], 16) & 1 << (signal.SIGINT - 1))


@pytest.mark.parametrize("delay", [0.0, 0.05, 0.1, 0.25, 0.5])
def test_ctrl_c_while_malc_imports_exits_130_without_a_traceback_or_a_crash(tmp_path, delay):
    # ``python -m runtime``: Python's own start-up is the launcher's business (test_launcher);
    # from malc's first line, which blocks SIGINT, a Ctrl-C during its imports (numpy, orjson,
    # PyBullet, ...) waits for its handler: a KeyboardInterrupt raised inside orjson's module
    # initialisation once killed malc with SIGSEGV. Sent ``delay`` s after that first line.
    process = subprocess.Popen(
        [sys.executable, "-m", "runtime", "run", "--fast", "--no-status", "--trials", "1",
         "--logs", str(tmp_path)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not _sigint_blocked(process.pid):
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.001)
    time.sleep(delay)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=120)
    assert "Traceback" not in stderr and "Fatal Python error" not in stderr, stderr
    assert process.returncode in (130, 0), (process.returncode, stderr)  # 0: finished already


@pytest.mark.parametrize("late", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_after_the_run_is_done_keeps_the_decided_exit_code(tmp_path, late):
    # The run's result is final once it is printed; a Ctrl-C a moment too late, in Python's
    # teardown, must not turn exit 0 into a death by signal (-2) with no word on stderr.
    process = subprocess.Popen(
        [sys.executable, "-m", "runtime", "run", "--fast", "--no-status", "--trials", "1",
         "--logs", str(tmp_path)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    lines = []
    for line in process.stderr:
        lines.append(line)
        if line.startswith("malc: done"):
            process.send_signal(late)
            for _ in range(20):  # a burst, so that one lands in the teardown
                if process.poll() is not None:
                    break
                process.send_signal(late)
                time.sleep(0.002)
            break
    rest = process.stderr.read()
    process.wait(timeout=120)
    stderr = "".join(lines) + rest
    assert "Traceback" not in stderr, stderr
    assert process.returncode in (0, 130), (process.returncode, stderr)


def test_resume_refuses_a_run_json_that_does_not_match_its_trials(malc, tmp_path):
    logs = tmp_path / "logs"
    first = malc("run", "--fast", "--no-status", "--trials", "1", "--logs", str(logs))
    assert first.returncode == 0, first.stderr
    (run_dir,) = logs.iterdir()
    path = run_dir / "run.json"
    original = path.read_text()
    document = json.loads(original)
    document["config"]["learning"]["s"] = [0.5, 0.5]
    path.write_text(json.dumps(document))
    result = malc("run", "--resume", str(run_dir), "--fast", "--no-status", "--trials", "1")
    assert result.returncode == 2
    assert "run.json does not match trial-0000.mcap: s is [0.5, 0.5]" in result.stderr
    # An emptied configuration would resume under defaults: refused as well.
    document["config"] = {"task": {"duration": 2.0}}
    path.write_text(json.dumps(document))
    result = malc("run", "--resume", str(run_dir), "--fast", "--no-status", "--trials", "1")
    assert result.returncode == 2 and "ticks in the trial" in result.stderr
    # Nothing was written: the folder is as the first run left it, and resumes once mended.
    assert sorted(p.name for p in run_dir.iterdir()) == [".lock", "run.json", "trial-0000.mcap"]
    path.write_text(original)
    assert malc("run", "--resume", str(run_dir), "--fast", "--no-status",
                "--trials", "1").returncode == 0


def test_a_daemon_keeps_a_bounded_number_of_summaries():
    """--forever: the run's memory must not grow per trial (the summaries it keeps are capped)."""
    config = load_config("default").replace(**{
        "task.duration": 0.5, "learning.filter_hz": 20.0, "loop.rate_hz": 250.0})
    trials = KEPT_SUMMARIES + 30
    with build_driver(config) as driver:
        driver.enable()
        desired = desired_path(config)
        learner = make_learner(config, desired)
        loop = Loop(driver, LockstepClock(start_ns=0), round(1e9 / config.loop.rate_hz))
        sequencer = Sequencer(config, driver, learner, desired, loop=loop, run_id="daemon",
                              on_notice=lambda text: None)
        result = sequencer.run(learner.first_plan(), max_trials=trials, forever=True,
                               trials_requested=True)
    assert result.exit_code == 0 and result.trials == trials  # --trials stops --forever too
    assert len(result.summaries) == KEPT_SUMMARIES
    assert [s.trial for s in result.summaries] == list(range(30, trials))
    assert np.all(np.isfinite(result.summaries[-1].max_error))


def _single_valued_options() -> list[tuple[str, str]]:
    """Every (command, option) of the CLI that takes exactly one value."""
    import argparse

    from runtime.cli import build_parser

    parser = build_parser()
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return [(name, option.option_strings[-1])
            for name, command in sub.choices.items() for option in command._actions
            if option.option_strings and option.nargs is None]


@pytest.mark.parametrize(("command", "option"), _single_valued_options())
def test_every_single_valued_option_refuses_a_list_value(command, option, capsys):
    # argparse reads ``--opt=--`` as an empty list; an option that takes one value refuses it.
    from runtime.cli import build_parser

    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args([command, f"{option}=--"])
    assert exit_.value.code == 2
    assert capsys.readouterr().err == f"malc: error: {option}: expected one value, got --\n"


def test_run_resume_with_an_empty_list_starts_nothing(tmp_path):
    # It used to start a new real-time run of the default arm.
    done = subprocess.run([sys.executable, "-m", "runtime", "run", "--resume=--"],
                          capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert done.returncode == 2 and done.stderr == (
        "malc: error: --resume: expected one value, got --\n")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("option", [["--soak-case", "planar"], ["--soak-trials", "3"]])
def test_bench_soak_options_without_soak_are_refused(malc, option):
    # They were ignored, and the whole bench (minutes of it) run instead.
    result = malc("bench", *option, timeout=60)
    assert result.returncode == 2
    assert result.stderr == f"malc: error: {option[0]}: only with --soak\n"
