"""``runtime.logs.writer``: the RunLogger's side of a run's log, against its real writer process.

What ``run.json`` holds and how it grows, the shared record's layout, the checks before a trial
opens and after it ends, what the writer is told of the arm, where it runs, and how each of its
failures reads.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np
import orjson
import pytest

from runtime import __version__
from runtime.config import load_config
from runtime.control.stop import stop_capacity
from runtime.errors import LogFileError
from runtime.logs import writer
from runtime.logs.reader import read_trial
from runtime.logs.writer import (
    RUN_JSON,
    LogWriterError,
    RunLogger,
    SharedArena,
    config_document,
    isolated_python,
)
from runtime.trial import Brake, Record
from tests.helpers.log_records import JOINTS, fill_rows, make_path, summary_of


@pytest.fixture
def logger(tmp_path):
    with RunLogger(tmp_path, "run", load_config(), JOINTS) as logger:
        yield logger


def run_json(logger: RunLogger) -> dict:
    return orjson.loads((logger.run_dir / RUN_JSON).read_bytes())


def test_run_json_holds_the_run_its_version_joints_and_configuration(logger):
    document = run_json(logger)
    config = load_config()
    assert document["run_id"] == "run" and document["malc_version"] == __version__
    assert document["joint_names"] == JOINTS and document["source"] == config.source
    assert document["config"] == config_document(config)
    assert "source" not in document["config"] and document["created"].endswith("Z")
    assert logger.run_dir == logger.run_dir.parent / "run" and logger.run_id == "run"
    assert logger.tau_limit == [float(x) for x in config.arm.limits.torque]


def _brake(why: str, duration_s: float) -> Brake:
    """A stop's account as the stop gives it to the writer."""
    return Brake(why=why, ticks=round(duration_s * 1000), duration_s=duration_s,
                 speed_before=[0.5, 0.4], speed_released=[0.001, 0.002],
                 position_released=[0.1, 0.2], at_rest=True, joints=["shoulder", "elbow"])


def test_faults_stops_and_learning_events_are_appended_with_their_time(logger):
    assert logger.record_fault(2, "reset", "did not settle") is None
    assert logger.record_stop(2, "reset", _brake("stopped", 0.3)) is None
    logger.record_learning_event({"kind": "rollback", "to_trial": 1})
    assert logger.record_fault(3, "trial", "tick 5: torque") is None
    document = run_json(logger)
    assert [(f["trial"], f["phase"], f["reason"]) for f in document["faults"]] == [
        (2, "reset", "did not settle"), (3, "trial", "tick 5: torque")]
    (stop,) = document["stops"]
    assert stop["trial"] == 2 and stop["phase"] == "reset" and stop["duration_s"] == 0.3
    (event,) = document["learning_events"]
    assert event["kind"] == "rollback" and event["to_trial"] == 1
    for entry in (*document["faults"], stop, event):
        assert entry["time"].endswith("Z") and list(entry)[0] == "time"


def test_a_run_json_that_cannot_be_read_back_is_said_in_one_line_not_raised(logger):
    (logger.run_dir / RUN_JSON).write_bytes(b"{broken")
    why = logger.record_fault(1, "trial", "tick 9: envelope")
    assert why.startswith(f"{logger.run_dir / RUN_JSON}: cannot record the fault (")
    assert why.endswith("): tick 9: envelope") and "\n" not in why
    (logger.run_dir / RUN_JSON).write_bytes(b"[]")
    brake = _brake("stopped", 0.3)
    why = logger.record_stop(1, "trial", brake)
    assert why.startswith(f"{logger.run_dir / RUN_JSON}: cannot record the stop (")
    # What could not be recorded is said: how the arm was stopped and released.
    assert why.endswith(f"): {brake.describe()}") and "brake (stopped)" in why


def test_a_resume_adds_to_run_json_what_it_resumed_with(tmp_path):
    RunLogger(tmp_path, "run", load_config(), JOINTS).close()
    with RunLogger(tmp_path, "run", load_config(), JOINTS, resume=True):
        pass
    with RunLogger(tmp_path, "run", load_config(), JOINTS, resume=True) as again:
        document = run_json(again)
    assert [r["malc_version"] for r in document["resumed"]] == [__version__] * 2
    assert document["run_id"] == "run"
    (tmp_path / "run" / RUN_JSON).write_bytes(b"[1, 2]")
    with pytest.raises(LogFileError, match=r"run.json: not a malc run.json"):
        RunLogger(tmp_path, "run", load_config(), JOINTS, resume=True)
    (tmp_path / "run" / RUN_JSON).write_bytes(b"{nope")
    with pytest.raises(LogFileError, match=r"run.json: not valid JSON: "):
        RunLogger(tmp_path, "run", load_config(), JOINTS, resume=True)


def test_a_trial_that_does_not_fit_the_arm_or_its_path_is_refused(logger):
    plan, desired = make_path(100)
    short, _ = make_path(99)
    with pytest.raises(ValueError) as refused:
        logger.begin_trial(0, short, desired, {})
    assert str(refused.value) == ("plan (99 ticks, 2 joints) does not fit the desired path "
                                  "(100 ticks) and the arm's 2 joints")
    one = make_path(100)[0]
    one.q_ref = one.q_ref[:, :1]
    with pytest.raises(ValueError, match=r"plan \(100 ticks, 1 joints\)"):
        logger.begin_trial(0, one, desired, {})
    record = logger.begin_trial(0, plan, desired, {})
    with pytest.raises(LogWriterError, match=r"begin_trial\(1\) while trial 0 is open"):
        logger.begin_trial(1, plan, desired, {})
    stranger = Record.allocate(plan, desired)
    with pytest.raises(LogWriterError, match="end_trial\\(\\) for a record that is not the open"):
        logger.end_trial(stranger, {})
    fill_rows(record, 0, plan.ticks)
    assert logger.end_trial(record, summary_of(record, 0)).name == "trial-0000.mcap"
    with pytest.raises(LogWriterError, match="not the open trial"):
        logger.end_trial(record, {})  # ended already


def test_a_trials_metadata_is_text_and_its_layout_names_the_trial_its_plan_and_joints(logger):
    plan, desired = make_path(50)
    plan.trial = 2
    record = logger.begin_trial(3, plan, desired, {"law": "mac", "s": [0.5, 0.25],
                                                   "gain": 2.0, 7: True})
    fill_rows(record, 0, plan.ticks)
    log = read_trial(logger.end_trial(record, summary_of(record, 3)))
    assert log.metadata == {"law": "mac", "s": "[0.5,0.25]", "gain": "2.0", "7": "true"}
    # Room for the trial's stop and the run's last after it, the longest this config's take.
    stops = str(stop_capacity(load_config(), stops=2))
    assert log.layout == {"run_id": "run", "trial": "3", "plan_trial": "2", "ticks": "50",
                          "joint_names": '["shoulder","elbow"]', "malc_version": __version__,
                          "stop_ticks": stops}
    assert log.trial == 3 and log.record.plan.trial == 2


def test_the_interrupted_flag_is_the_records_unless_the_summary_says(logger):
    plan, desired = make_path(60)
    for trial, interrupted, summary in ((0, True, {}), (1, False, {"interrupted": True})):
        record = logger.begin_trial(trial, plan, desired, {})
        fill_rows(record, 0, 30)
        record.interrupted = interrupted
        path = logger.end_trial(record, dataclasses.replace(summary_of(record, trial), **summary))
        assert read_trial(path).summary.interrupted is True
    record = logger.begin_trial(2, plan, desired, {})
    fill_rows(record, 0, plan.ticks)
    assert read_trial(logger.end_trial(record, summary_of(record, 2))).summary.interrupted is False


def test_the_shared_record_is_laid_out_in_aligned_arrays_of_one_segment():
    plan, desired = make_path(101)
    size = SharedArena.size_for(plan, desired)
    arena = SharedArena(size)
    try:
        record = Record.allocate(plan, desired, allocator=arena)
        arrays = [record.q, record.qd, record.tau, record.scheduled_ns, record.actual_ns,
                  record.lateness_ns, record.overrun, record.progress]
        offsets = [arena.offsets[id(a)][0] for a in arrays]
        assert all(offset % 64 == 0 for offset in offsets)
        assert offsets == sorted(offsets) and len(set(offsets)) == len(offsets)
        ends = [o + a.nbytes for o, a in zip(offsets, arrays, strict=True)]
        assert all(end <= start for end, start in zip(ends, offsets[1:], strict=False))
        assert ends[-1] <= arena.size and arena.size >= size
        assert arena.offsets[id(record.q)][1:] == ((101, 2), "<f8")
        assert arena.offsets[id(record.overrun)][1:] == ((101,), "|b1")
        assert not record.q.any() and record.progress[0] == 0  # zeroed: every page touched
        with pytest.raises(MemoryError, match="shared arena too small for the record"):
            arena((10**6,), np.float64)
    finally:
        arena.unlink()
        arena.unlink()  # twice: already gone is fine
    assert not Path(f"/dev/shm/{arena.name}").exists()


def test_the_writer_runs_isolated_in_this_python_with_runtime_found_where_it_was_imported():
    import runtime

    command = isolated_python("print(1)", "a", "b")
    assert command[:4] == [sys.executable, "-I", "-c", "print(1)"]
    assert command[4] == str(Path(runtime.__file__).resolve().parents[1])
    assert command[5:] == ["a", "b"]


@pytest.mark.parametrize(("affinity", "cpu", "expected"), [
    ({0, 1, 2, 3}, -1, 3), ({0, 1, 2, 3}, 1, 1), ({5}, -1, None), ({2, 7}, -1, 7),
])
def test_the_writer_keeps_off_the_cpu_the_loop_pins_itself_to(monkeypatch, affinity, cpu,
                                                               expected):
    monkeypatch.setattr(writer.os, "sched_getaffinity", lambda pid: set(affinity))
    assert writer._loop_cpu(cpu) == expected


def test_without_cpu_affinity_the_loop_cpu_is_unknown(monkeypatch):
    def refused(pid):
        raise OSError("not here")

    monkeypatch.setattr(writer.os, "sched_getaffinity", refused)
    assert writer._loop_cpu(-1) is None and writer._loop_cpu(2) is None


def test_the_writers_cpu_time_is_measured_while_it_runs(tmp_path):
    logger = RunLogger(tmp_path, "run", load_config(), JOINTS)
    try:
        used = logger.writer_cpu_seconds()
        assert 0.0 <= used < 60.0 and logger.writer_pid is not None
    finally:
        logger.close()
    assert np.isnan(logger.writer_cpu_seconds())
    assert logger.writer_pid is not None  # the pid of the process it had


def test_a_configured_urdf_that_does_not_describe_the_arm_costs_the_files_their_3d_view(
        tmp_path, capfd):
    config = load_config().replace(**{"driver.sim.urdf": str(tmp_path / "missing.urdf")})
    with RunLogger(tmp_path, "run", config, JOINTS) as logger:
        assert logger.robot is None
    err = capfd.readouterr().err
    assert err.startswith("malc: logs: ") and err.rstrip().endswith(
        "; the trial files carry no URDF for Foxglove's 3D panel")
    with RunLogger(tmp_path, "run2", load_config(), JOINTS) as logger:
        assert logger.robot == {"urdf": logger.robot["urdf"], "joints": JOINTS,
                                "plane": "vertical"}
        assert Path(logger.robot["urdf"]).name == "two_link.urdf"


def test_a_writer_that_does_not_answer_or_answers_otherwise_is_a_fault(logger, monkeypatch):
    monkeypatch.setattr(writer, "_REPLY_TIMEOUT_S", 0.3)
    os.kill(logger.writer_pid, 19)  # SIGSTOP: alive, silent
    try:
        plan, desired = make_path(50)
        with pytest.raises(LogWriterError) as refused:
            logger.begin_trial(0, plan, desired, {})
        assert str(refused.value) == "log writer: no answer to begin_trial(0) within 0 s"
    finally:
        os.kill(logger.writer_pid, 18)  # SIGCONT


@pytest.mark.parametrize("watched", [False, True], ids=["at-once", "after-the-watcher-saw-it"])
def test_a_writer_that_died_is_named_with_its_exit_status(logger, watched):
    # Whether the next request or the logger's watcher thread sees the death first (a race
    # on a loaded host), the refusal reads the same.
    pid = logger.writer_pid
    os.kill(pid, 9)
    if watched:
        deadline = time.monotonic() + 30
        while logger.fault is None:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        assert logger.fault == ("log writer process died (exit status -9) during the run, "
                                "between trials; no trial file was open")
    plan, desired = make_path(50)
    with pytest.raises(LogWriterError) as refused:
        logger.begin_trial(0, plan, desired, {})
    # Before trial 0's file was begun: no file is incomplete.
    assert str(refused.value) == ("log writer process died (exit status -9) during "
                                  "begin_trial(0); no trial file was open")



def test_a_closed_logger_takes_no_trial(tmp_path):
    logger = RunLogger(tmp_path, "run", load_config(), JOINTS)
    logger.close()
    plan, desired = make_path(50)
    with pytest.raises(LogWriterError, match=r"^log writer: begin_trial\(0\) after close\(\)$"):
        logger.begin_trial(0, plan, desired, {})


def test_the_run_folder_must_be_new_and_is_created_with_its_parents(tmp_path):
    deep = tmp_path / "a" / "b"
    RunLogger(deep, "run", load_config(), JOINTS).close()
    assert (deep / "run" / RUN_JSON).is_file()
    with pytest.raises(LogFileError) as refused:
        RunLogger(deep, "run", load_config(), JOINTS)
    assert str(refused.value) == f"{deep / 'run'}: run folder exists already"
