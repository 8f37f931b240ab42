"""Regular files and hard links planted under the names a run creates survive: malc refuses
them or goes around them, and never writes through them.

The symlink case is ``test_security.py``'s; a regular file or a hard link to a file outside the
folder (a name someone else made, in a shared ``logs/``) is the other half: a creation without
``O_EXCL`` would truncate or overwrite it where ``O_NOFOLLOW`` alone does not notice. Every
creation a run makes is covered: ``run.json``, ``.lock``, a trial's ``.part`` and finished file,
its CAN frame log, a recovered trial's ``.interrupted.mcap`` and a set-aside ``.unreadable``.
"""

from __future__ import annotations

import os
from pathlib import Path

import can
import orjson
import pytest

from drivers.can.framelog import FrameLog
from runtime.config import load_config
from runtime.logs import LogWriterError, RunLogger
from runtime.logs.folder import LOCK_NAME, RunFolderLock
from runtime.logs.reader import read_trial, resume_point
from tests.helpers.log_records import JOINTS, fill_rows, make_path, summary_of

KEEP = b"someone else's bytes\n"


def victim(tmp_path: Path, name: str = "victim") -> Path:
    """A file outside the run folder, with content that must survive."""
    outside = tmp_path / "outside"
    outside.mkdir(exist_ok=True)
    path = outside / name
    path.write_bytes(KEEP)
    return path


def plant(run_dir: Path, name: str, how: str, tmp_path: Path) -> Path:
    """``name`` in ``run_dir``: a regular file, or a hard link to a file outside it. Returns
    the file whose content must survive (the link's target for a hard link)."""
    target = run_dir / name
    if how == "file":
        target.write_bytes(KEEP)
        return target
    outside = victim(tmp_path, name)
    os.link(outside, target)
    return outside


def untouched(path: Path) -> bool:
    return path.read_bytes() == KEEP


@pytest.fixture
def logger(tmp_path):
    with RunLogger(tmp_path / "logs", "run", load_config(), JOINTS) as logger:
        yield logger


@pytest.mark.parametrize("how", ["file", "hard link"])
def test_a_file_planted_at_the_next_trials_part_name_is_refused_and_survives(
        logger, tmp_path, how):
    kept = plant(logger.run_dir, "trial-0000.mcap.part", how, tmp_path)
    plan, desired = make_path(200)
    with pytest.raises(LogWriterError, match=r"trial-0000\.mcap\.part: File exists"):
        logger.begin_trial(0, plan, desired, {})
    assert untouched(kept)
    assert not (logger.run_dir / "trial-0000.mcap").exists()
    # The writer is still usable: the next trial is written where nothing is planted.
    plan.trial = 1
    record = logger.begin_trial(1, plan, desired, {})
    fill_rows(record, 0, plan.ticks)
    assert read_trial(logger.end_trial(record, summary_of(record, 1))).record.complete
    assert untouched(kept)


@pytest.mark.parametrize("how", ["file", "hard link"])
def test_a_file_planted_at_a_finished_trials_name_while_it_runs_survives_and_so_does_the_trial(
        logger, tmp_path, how):
    plan, desired = make_path(300)
    record = logger.begin_trial(0, plan, desired, {})
    fill_rows(record, 0, plan.ticks)
    kept = plant(logger.run_dir, "trial-0000.mcap", how, tmp_path)
    with pytest.raises(LogWriterError, match=r"end_trial\(0\) failed: .*File exists"):
        logger.end_trial(record, summary_of(record, 0))
    assert untouched(kept)
    # Nothing written is lost: the trial is still its .part, every tick of it.
    part = read_trial(logger.run_dir / "trial-0000.mcap.part")
    assert part.recovered and part.record.ticks_done == plan.ticks


def test_a_finished_trial_already_on_file_is_refused_before_the_trial_starts(logger, tmp_path):
    kept = plant(logger.run_dir, "trial-0003.mcap", "hard link", tmp_path)
    plan, desired = make_path(200)
    plan.trial = 3
    with pytest.raises(Exception, match="exists already; a finished trial is never overwritten"):
        logger.begin_trial(3, plan, desired, {})
    assert untouched(kept)
    assert not (logger.run_dir / "trial-0003.mcap.part").exists()


@pytest.mark.parametrize("how", ["file", "hard link"])
def test_a_frame_log_planted_at_the_trials_name_is_gone_around_and_survives(
        logger, tmp_path, how):
    kept = plant(logger.run_dir, "trial-0000.can.log", how, tmp_path)
    frames = FrameLog("can0")
    logger.record_frames(frames, 0, ".log")
    frames.record(can.Message(arbitration_id=0x001, data=b"\x01\x02", is_extended_id=False),
                  is_rx=False)
    logger.close()  # the frame log is closed with it: what is queued is written
    assert untouched(kept)
    around = logger.run_dir / "trial-0000-2.can.log"
    assert around.is_file() and "001#0102" in around.read_text()


def test_a_run_json_hard_link_is_replaced_by_a_new_file_and_its_target_kept(tmp_path):
    logs = tmp_path / "logs"
    RunLogger(logs, "run", load_config(), JOINTS).close()
    run_json = logs / "run" / "run.json"
    outside = victim(tmp_path, "run.json")
    outside.write_bytes(run_json.read_bytes())
    original = outside.read_bytes()
    run_json.unlink()
    os.link(outside, run_json)
    with RunLogger(logs, "run", load_config(), JOINTS, resume=True) as logger:
        assert logger.record_fault(0, "trial", "planted") is None
    assert outside.read_bytes() == original  # the link's target: never written
    document = orjson.loads(run_json.read_bytes())
    assert document["resumed"] and document["faults"][0]["reason"] == "planted"
    assert run_json.stat().st_nlink == 1  # a file of its own now


@pytest.mark.parametrize("how", ["file", "hard link"])
def test_a_lock_file_planted_in_the_folder_is_locked_not_written(tmp_path, how):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    kept = plant(run_dir, LOCK_NAME, how, tmp_path)
    mode = kept.stat().st_mode
    with RunFolderLock(run_dir):
        with pytest.raises(Exception, match="in use by another malc process"):
            RunFolderLock(run_dir, wait_s=0.0)
    assert untouched(kept) and kept.stat().st_mode == mode


def cut_run(tmp_path: Path) -> Path:
    """A run folder: trial 0 finished, trial 1 left as a ``.part`` by a killed run."""
    logger = RunLogger(tmp_path / "logs", "run", load_config(), JOINTS)
    plan, desired = make_path(300)
    record = logger.begin_trial(0, plan, desired, {})
    fill_rows(record, 0, plan.ticks)
    logger.end_trial(record, summary_of(record, 0))
    plan, desired = make_path(3001, seed=1)
    plan.trial = 1
    record = logger.begin_trial(1, plan, desired, {})
    fill_rows(record, 0, 2000)
    logger.close()  # the open trial stays its .part, with every row filled
    return logger.run_dir


@pytest.mark.parametrize("how", ["file", "hard link"])
def test_a_recovered_trials_names_planted_are_gone_around_and_survive(tmp_path, how):
    run_dir = cut_run(tmp_path)
    kept = plant(run_dir, "trial-0001.interrupted.mcap", how, tmp_path)
    with RunFolderLock(run_dir):
        run, next_trial, _ = resume_point(run_dir)
    assert untouched(kept)
    assert next_trial == 1
    recovered = run_dir / "trial-0001.interrupted-2.mcap"
    assert read_trial(recovered).record.ticks_done == 2000
    assert not (run_dir / "trial-0001.mcap.part").exists()


@pytest.mark.parametrize("how", ["file", "hard link"])
def test_an_unreadable_parts_set_aside_name_planted_is_gone_around_and_survives(tmp_path, how):
    run_dir = cut_run(tmp_path)
    part = run_dir / "trial-0001.mcap.part"
    part.write_bytes(b"\x89MCAP0\r\n" + b"\0" * 64)  # cut before anything readable
    kept = plant(run_dir, "trial-0001.mcap.part.unreadable", how, tmp_path)
    with RunFolderLock(run_dir):
        run, _, _ = resume_point(run_dir)
    assert untouched(kept)
    aside = run_dir / "trial-0001.mcap.part-2.unreadable"
    assert aside.read_bytes() == b"\x89MCAP0\r\n" + b"\0" * 64
    assert [p.name for p, _ in run.unreadable] == [aside.name]
