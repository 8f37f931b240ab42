"""The log writer's health while a trial runs, and recovery that never gives up a readable trial.

``RunLogger`` against its real writer process: a death or a failure to write reaches
``on_fault`` while the trial runs, from the logger's own watch (by design within a poll and a
flush period, 250 ms; how long that takes on a loaded host is the host's, so the tests bound it
only as a loaded host meets it); run folders with unreadable or repeated ``.part``
files still replay and resume, and no byte of them is destroyed.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import orjson
import pytest

from runtime.config import load_config
from runtime.errors import EXIT_SAFETY, LogFileError
from runtime.logs import LogWriterError, RunLogger
from runtime.logs.folder import RunFolderLock
from runtime.logs.reader import read_run, read_trial, resume_point
from runtime.trial import Brake
from tests.helpers.log_records import JOINTS, fill_rows, make_path, summary_of

LOADED_HOST_S = 10.0  # what the same takes on a host several times over-committed


class Faults:
    """``on_fault`` for a RunLogger: when and why, as the run's stop flag would be told."""

    def __init__(self) -> None:
        self.reasons: list[str] = []
        self.times: list[float] = []
        self.event = threading.Event()

    def __call__(self, reason: str) -> None:
        self.times.append(time.monotonic())
        self.reasons.append(reason)
        self.event.set()


def stream(record, stop: threading.Event, rate_hz: float = 1000.0) -> None:
    """Fill the record's rows at about the loop's pace until told to stop (a trial running)."""
    done = record.progress[0]
    while not stop.is_set() and done < record.plan.ticks:
        fill_rows(record, done, done + 10)
        done += 10
        time.sleep(10 / rate_hz)


def test_a_killed_writer_is_reported_at_once(tmp_path):
    faults = Faults()
    with RunLogger(tmp_path, "run", load_config(), JOINTS, on_fault=faults) as logger:
        plan, desired = make_path(5001)
        record = logger.begin_trial(0, plan, desired, {})
        fill_rows(record, 0, 100)
        killed = time.monotonic()
        os.kill(logger.writer_pid, signal.SIGKILL)
        assert faults.event.wait(LOADED_HOST_S)
        assert faults.times[0] - killed < LOADED_HOST_S
        assert "log writer process died (exit status -9)" in faults.reasons[0]
        with pytest.raises(LogWriterError, match="died") as err:
            logger.end_trial(record, summary_of(record, 0))
        assert err.value.exit_code == EXIT_SAFETY  # a fault, not "not converged"
        with pytest.raises(LogWriterError):
            logger.begin_trial(1, plan, desired, {})
    assert len(faults.reasons) == 1


def test_a_writer_killed_after_its_trial_was_finished_does_not_call_it_incomplete(tmp_path):
    # A lockstep trial is finished (fsynced, renamed) before the next begins: a writer killed
    # between the two costs no trial file, and the fault says so.
    faults = Faults()
    with RunLogger(tmp_path, "run", load_config(), JOINTS, on_fault=faults) as logger:
        plan, desired = make_path(201)
        record = logger.begin_trial(0, plan, desired, {})
        fill_rows(record, 0, plan.ticks)
        logger.end_trial(record, summary_of(record, 0))
        os.kill(logger.writer_pid, signal.SIGKILL)
        assert faults.event.wait(5.0)
        assert faults.reasons[0].endswith("; no trial file was open"), faults.reasons
        assert "incomplete" not in faults.reasons[0]
    assert read_trial(logger.run_dir / "trial-0000.mcap").record.ticks_done == plan.ticks


def test_a_closed_logger_reports_no_fault(tmp_path):
    faults = Faults()
    with RunLogger(tmp_path, "run", load_config(), JOINTS, on_fault=faults) as logger:
        plan, desired = make_path(200)
        record = logger.begin_trial(0, plan, desired, {})
        fill_rows(record, 0, plan.ticks)
        logger.end_trial(record, summary_of(record, 0))
    assert not faults.event.wait(0.5)



def test_a_writer_that_reported_a_fault_takes_no_new_trial(tmp_path):
    # The fault here leaves the writer process alive and able to write (the trial's file was
    # deleted, the folder is fine): the logger itself must refuse the next trial, so that the
    # run stops on the fault instead of logging on past it.
    faults = Faults()
    with RunLogger(tmp_path, "run", load_config(), JOINTS, on_fault=faults) as logger:
        plan, desired = make_path(20001)
        record = logger.begin_trial(0, plan, desired, {})
        fill_rows(record, 0, 100)
        (logger.run_dir / "trial-0000.mcap.part").unlink()
        fill_rows(record, 100, 200)
        assert faults.event.wait(LOADED_HOST_S), "never reported"
        assert "the trial file was deleted" in faults.reasons[0]
        with pytest.raises(LogWriterError, match="the trial file was deleted"):
            logger.end_trial(record, summary_of(record, 0))
        plan.trial = 1
        with pytest.raises(LogWriterError, match="the trial file was deleted") as err:
            logger.begin_trial(1, plan, desired, {})
        assert err.value.exit_code == EXIT_SAFETY
        assert os.waitpid(logger.writer_pid, os.WNOHANG) == (0, 0)  # alive: it would have
        assert not list(logger.run_dir.glob("trial-0001*"))
    assert len(faults.reasons) == 1


@pytest.mark.parametrize("change", ["remove", "readonly"])
def test_a_folder_removed_or_made_read_only_is_reported_while_the_trial_runs(tmp_path, change):
    if change == "readonly" and os.geteuid() == 0 and not os.environ.get("MALC_IN_USERNS"):
        # Root writes to read-only folders: rerun this test unprivileged, in a user namespace.
        if shutil.which("unshare") is None or subprocess.run(
                ["unshare", "--user", "true"], capture_output=True).returncode != 0:
            pytest.skip("root, and no unprivileged user namespace to drop the privilege")
        here = Path(__file__)
        node = f"{here}::{sys._getframe().f_code.co_name}[readonly]"
        done = subprocess.run(
            ["unshare", "--user", sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
             node, "--basetemp", str(tmp_path / "inner")],
            capture_output=True, text=True, env={**os.environ, "MALC_IN_USERNS": "1"},
            cwd=here.parents[2], timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
        return
    faults = Faults()
    logger = RunLogger(tmp_path, "run", load_config(), JOINTS, on_fault=faults)
    try:
        plan, desired = make_path(20001)
        record = logger.begin_trial(0, plan, desired, {})
        stop = threading.Event()
        filler = threading.Thread(target=stream, args=(record, stop))
        filler.start()
        time.sleep(0.5)
        changed = time.monotonic()
        if change == "remove":
            shutil.rmtree(logger.run_dir)
        else:
            os.chmod(logger.run_dir, 0o555)
        try:
            assert faults.event.wait(LOADED_HOST_S), "never reported"
            # Checked at every flush (0.2 s), polled every 50 ms: by design within the 250 ms
            # bound, while the trial still streams (the filler thread is still filling rows).
            assert faults.times[0] - changed < LOADED_HOST_S
            assert filler.is_alive(), "reported only once the trial had ended"
            why = "was deleted" if change == "remove" else "no longer writable"
            assert why in faults.reasons[0] and "Traceback" not in faults.reasons[0]
        finally:
            stop.set()
            filler.join()
            if change == "readonly":
                os.chmod(logger.run_dir, 0o755)
        closing = time.monotonic()
        logger.close()
        assert time.monotonic() - closing < 5.0  # the writer is told to stop, not killed
    finally:
        logger.close()


# -- recovery -----------------------------------------------------------------------------------

def two_trials_and_a_cut_third(tmp_path: Path) -> Path:
    """A run folder: trials 0 and 1 finished, trial 2 left as a ``.part`` by a killed run."""
    with RunLogger(tmp_path, "run", load_config(), JOINTS) as logger:
        for trial in range(2):
            plan, desired = make_path(300, seed=trial)
            plan.trial = trial
            record = logger.begin_trial(trial, plan, desired, {})
            fill_rows(record, 0, plan.ticks)
            logger.end_trial(record, summary_of(record, trial))
        plan, desired = make_path(3001, seed=2)
        plan.trial = 2
        record = logger.begin_trial(2, plan, desired, {})
        fill_rows(record, 0, 2000)
        time.sleep(0.4)  # a flush
    return tmp_path / "run"


@pytest.mark.parametrize("damage", ["empty", "cut"])
def test_an_unreadable_part_is_set_aside_kept_and_the_rest_replays_and_resumes(tmp_path, damage):
    run_dir = two_trials_and_a_cut_third(tmp_path)
    part = run_dir / "trial-0002.mcap.part"
    data = part.read_bytes()
    part.write_bytes(b"" if damage == "empty" else data[:40])
    damaged = part.read_bytes()
    run = read_run(run_dir)  # replay: the rest reads, the damaged file is named
    assert [t.trial for t in run.trials] == [0, 1]
    assert [p.name for p, _ in run.unreadable] == ["trial-0002.mcap.part"]
    run, next_trial, last = resume_point(run_dir)
    aside = run_dir / "trial-0002.mcap.part.unreadable"
    assert aside.read_bytes() == damaged  # kept, byte for byte
    assert not part.exists() and [p.name for p, _ in run.unreadable] == [aside.name]
    assert next_trial == 2 and last is not None and last.trial == 1
    # A second resume finds nothing new to set aside and the same point.
    assert resume_point(run_dir)[1] == 2


def test_a_trial_cut_three_times_keeps_every_cut(tmp_path):
    run_dir = two_trials_and_a_cut_third(tmp_path)
    ticks = []
    for cut in range(3):
        kept = resume_point(run_dir)[0].interrupted
        ticks.append(sorted(t.record.ticks_done for t in kept))
        with RunLogger(tmp_path, "run", load_config(), JOINTS, resume=True) as logger:
            plan, desired = make_path(3001, seed=2)
            plan.trial = 2
            record = logger.begin_trial(2, plan, desired, {})
            fill_rows(record, 0, 500 + 100 * cut)
            time.sleep(0.4)
    run, next_trial, _ = resume_point(run_dir)
    names = sorted(p.name for p in run_dir.glob("trial-0002.*"))
    assert names == ["trial-0002.interrupted-2.mcap", "trial-0002.interrupted-3.mcap",
                     "trial-0002.interrupted-4.mcap", "trial-0002.interrupted.mcap"]
    assert sorted(t.record.ticks_done for t in run.interrupted) == [500, 600, 700, 2000]
    assert next_trial == 2
    assert ticks[0] == [2000]


def test_recovery_checks_its_copy_before_removing_the_part(tmp_path, monkeypatch):
    """If the rewritten file does not read back, the .part stays where it was, whole."""
    run_dir = two_trials_and_a_cut_third(tmp_path)
    part = run_dir / "trial-0002.mcap.part"
    data = part.read_bytes()
    from runtime.logs import reader

    real = reader._read_trial

    def failing_check(path, lenient):
        if path.name.startswith(".trial-0002.interrupted"):
            raise LogFileError(f"{path}: injected failure")
        return real(path, lenient)

    monkeypatch.setattr(reader, "_read_trial", failing_check)
    with pytest.raises(LogFileError, match="injected"):
        resume_point(run_dir)
    assert part.read_bytes() == data
    assert sorted(p.name for p in run_dir.iterdir()) == [
        ".lock", "run.json", "trial-0000.mcap", "trial-0001.mcap", "trial-0002.mcap.part"]


def test_a_run_folder_is_locked_for_as_long_as_its_run(tmp_path):
    with RunLogger(tmp_path, "run", load_config(), JOINTS):
        with pytest.raises(LogFileError, match="in use by another malc process"):
            RunFolderLock(tmp_path / "run", wait_s=0.1)
    RunFolderLock(tmp_path / "run", wait_s=0.0).release()


def test_run_json_is_replaced_without_following_a_planted_link(tmp_path):
    victim = tmp_path / "victim"
    victim.write_text("keep")
    with RunLogger(tmp_path, "run", load_config(), JOINTS) as logger:
        (logger.run_dir / "run.json.tmp").symlink_to(victim)
        assert logger.record_fault(0, "trial", "test") is None
    assert victim.read_text() == "keep"
    document = orjson.loads((tmp_path / "run" / "run.json").read_bytes())
    assert document["faults"][0]["reason"] == "test"
    assert oct((tmp_path / "run" / "run.json").stat().st_mode & 0o777) == "0o644"


def test_a_run_json_that_cannot_be_written_is_said_not_raised(tmp_path):
    with RunLogger(tmp_path, "run", load_config(), JOINTS) as logger:
        (logger.run_dir / "run.json").unlink()
        (logger.run_dir / "run.json").mkdir()  # cannot be read nor replaced
        problem = logger.record_fault(0, "trial", "motor 2: over-current")
    assert problem is not None and "cannot record the fault" in problem
    assert "motor 2: over-current" in problem


def test_the_brake_goes_into_the_trial_file(tmp_path):
    brake = Brake(why="tick 3: stopped by SIGINT", ticks=120, duration_s=0.12,
                  speed_before=[0.5, None], speed_released=[0.001, None],
                  position_released=[0.2, None], at_rest=True, lost_joints=["elbow"])
    with RunLogger(tmp_path, "run", load_config(), JOINTS) as logger:
        plan, desired = make_path(100)
        record = logger.begin_trial(0, plan, desired, {})
        fill_rows(record, 0, 4)
        record.interrupted = True
        path = logger.end_trial(record, summary_of(record, 0), brake=brake)
    assert read_trial(path).brake == brake.to_dict()
