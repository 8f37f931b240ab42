"""The numbered examples of runtime/examples run as a user runs them, and say what they did."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests.helpers.malc import ROOT, run_malc
from tests.helpers.trial_files import alter_command

EXAMPLES = sorted(p.stem for p in (ROOT / "runtime" / "examples").glob("[0-9][0-9]_*.py"))


def example(name: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", f"runtime.examples.{name}", *args],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_the_examples_are_numbered_in_reading_order():
    assert EXAMPLES == ["01_run_a_simulated_arm", "02_read_a_trial", "03_write_a_driver",
                        "04_verify_a_replay"]


def test_example_1_learns_the_paper_path_to_the_tolerance():
    done = example(EXAMPLES[0])
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0].startswith("trial 0: max |e| ")
    assert lines[-1].startswith("exit code 0: converged")
    assert "converged" in lines[-2]


def test_examples_2_and_4_read_and_verify_a_logged_run(tmp_path: Path):
    logged = run_malc("run", "--fast", "--no-status", "--forever", "--trials", "3", "--logs",
                      str(tmp_path))
    assert logged.returncode == 0, logged.stderr
    (run_dir,) = tmp_path.iterdir()
    read = example(EXAMPLES[1], str(run_dir))
    assert read.returncode == 0, read.stderr
    assert read.stdout.splitlines()[0] == f"run {run_dir.name}: 3 trials of arm1"
    assert "/malc/trial of trial 0: max_error [" in read.stdout
    verified = example(EXAMPLES[3], str(run_dir))
    assert verified.returncode == 0, verified.stderr
    assert verified.stdout.splitlines()[-1] == "2 update(s) recomputed, 0 differ"
    assert verified.stdout.count("bit for bit") == 2


def test_example_4_finds_a_changed_plan(tmp_path: Path):
    """A logged plan the learner would not have made is named, and the example exits 1."""
    logged = run_malc("run", "--fast", "--no-status", "--trials", "2", "--logs", str(tmp_path))
    assert logged.returncode == 0, logged.stderr
    (run_dir,) = tmp_path.iterdir()
    trial = run_dir / "trial-0001.mcap"
    original = tmp_path / "trial-0001.original.mcap"
    trial.rename(original)
    alter_command(original, trial, tick=500)  # one feedforward sample, one part in 1e12
    verified = example(EXAMPLES[3], str(run_dir))
    assert verified.returncode == 1, verified.stderr
    assert "DIFFERS" in verified.stdout


def test_example_3_holds_its_own_driver_at_the_target():
    done = example(EXAMPLES[2])
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("held at [") and "(target [0.5, -0.25])" in done.stdout
