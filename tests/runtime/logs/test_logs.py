"""Trial logs: MCAP files read back with the mcap reader, streaming, .part recovery, resume."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from runtime.config import load_config
from runtime.errors import LogFileError
from runtime.logs import LogWriterError, RunLogger
from runtime.logs import channels as ch
from runtime.logs.reader import read_run, read_trial, resume_point
from tests.helpers.log_records import JOINTS, fill_rows, make_path, summary_of
from tests.helpers.malc import ROOT


@pytest.fixture
def logger(tmp_path):
    lg = RunLogger(tmp_path, "run", load_config(), JOINTS)
    yield lg
    lg.close()


def test_trial_file_has_design_channels_schemas_and_one_message_per_tick(logger):
    plan, desired = make_path()
    record = logger.begin_trial(0, plan, desired, {"law": "mac", "s": "[0.95, 0.95]"})
    fill_rows(record, 0, plan.ticks)
    path = logger.end_trial(record, summary_of(record, 0))
    assert path == logger.run_dir / "trial-0000.mcap"
    assert not (logger.run_dir / "trial-0000.mcap.part").exists()

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes, "finished with a summary index"
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(ch.SCHEMA_NAMES), "the packaged URDF describes the arm"
        for topic, channel in topics.items():
            schema = summary.schemas[channel.schema_id]
            assert schema.name == ch.SCHEMA_NAMES[topic]
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            assert orjson.loads(schema.data)["type"] == "object"
        counts = summary.statistics.channel_message_counts
        for topic in ch.EVERY_TICK:
            assert counts[topics[topic].id] == plan.ticks
        assert counts[topics[ch.TRIAL].id] == 1
        assert counts[topics[ch.ROBOT_DESCRIPTION].id] == 1
        # /tf every 10th tick and on the last one: ticks 0, 10, ..., 1000 of 1001.
        assert counts[topics[ch.TF].id] == 101
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        assert metadata[ch.METADATA_TRIAL] == {"law": "mac", "s": "[0.95, 0.95]"}

        js = [(m.log_time, orjson.loads(m.data))
              for _, _, m in reader.iter_messages(topics=[ch.JOINT_STATES])]
    log_times = np.array([t for t, _ in js])
    assert np.array_equal(log_times, record.actual_ns), "log time is the tick's actual_ns"
    first = js[0][1]
    assert set(first) == {"timestamp", "joints"}, "Foxglove's JointStates layout"
    assert [j["name"] for j in first["joints"]] == JOINTS
    assert set(first["joints"][0]) == {"name", "position", "velocity", "effort"}
    sec, nsec = divmod(int(record.actual_ns[0]), 10**9)
    assert first["timestamp"] == {"sec": sec, "nsec": nsec}
    for key, values in (("position", record.q), ("velocity", record.qd), ("effort", record.tau)):
        logged = np.array([[j[key] for j in m["joints"]] for _, m in js])
        assert np.array_equal(logged, values), key


def test_read_trial_rebuilds_the_record_bit_for_bit(logger):
    plan, desired = make_path(seed=3)
    plan.q_ref[5, 1] = np.nan  # non-finite values survive as NaN
    record = logger.begin_trial(0, plan, desired, {"law": "mac"})
    fill_rows(record, 0, plan.ticks)
    summary = summary_of(record, 0)
    back = read_trial(logger.end_trial(record, summary))
    rebuilt = back.record
    assert not back.recovered and back.trial == 0
    assert back.summary is not None
    assert back.summary.to_dict() == {**summary.to_dict(), "interrupted": False}
    # Plan.first_difference compares the bits (NaN payloads included), so this is exact.
    assert rebuilt.plan.first_difference(plan) is None
    for name in ("t", "q", "qd", "qdd"):
        assert np.array_equal(getattr(rebuilt.desired, name), getattr(desired, name))
    assert np.array_equal(rebuilt.plan.t, plan.t)
    for name in ("q", "qd", "tau", "scheduled_ns", "actual_ns", "lateness_ns", "overrun"):
        assert np.array_equal(getattr(rebuilt, name), getattr(record, name)), name
    assert rebuilt.ticks_done == plan.ticks and rebuilt.complete


def test_part_file_is_flushed_while_the_trial_runs(logger):
    plan, desired = make_path()
    record = logger.begin_trial(0, plan, desired, {})
    fill_rows(record, 0, 300)
    part = logger.run_dir / "trial-0000.mcap.part"

    def ticks_on_disk() -> list[int]:
        ticks = []
        with open(part, "rb") as f, pytest.raises(EndOfFile):
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                if channel.topic == ch.TIMING:
                    ticks.append(message.sequence)
        return ticks

    # One poll (50 ms) and one flush period (200 ms) by design; how long that takes on a loaded
    # host is the host's (malc bench measures it): polled here, with the trial still open.
    deadline = time.monotonic() + 30
    while (ticks := ticks_on_disk()) != list(range(300)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert ticks == list(range(300)), "every completed tick is flushed while the trial runs"
    recovered = read_trial(part)
    assert recovered.recovered and recovered.summary is None
    assert recovered.record.ticks_done == 300
    fill_rows(record, 300, plan.ticks)
    logger.end_trial(record, summary_of(record, 0))


def test_an_aborted_trial_keeps_its_reason_and_played_ticks(logger):
    plan, desired = make_path()
    record = logger.begin_trial(0, plan, desired, {})
    fill_rows(record, 0, 420)
    record.aborted, record.abort_reason = True, "torque limit on elbow"
    back = read_trial(logger.end_trial(record, summary_of(record, 0)))
    assert back.record.aborted and back.record.abort_reason == "torque limit on elbow"
    assert back.record.ticks_done == 420 and not back.record.complete
    assert back.record.plan.ticks == plan.ticks
    assert np.array_equal(back.record.plan.q_ref[:420], plan.q_ref[:420])
    assert np.isnan(back.record.plan.q_ref[420:]).all(), "unplayed ticks are not invented"


KILLED_WRITER = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    sys.path.insert(0, {root_dir!r})
    from tests.helpers.log_records import JOINTS, fill_rows, make_path, summary_of
    from runtime.config import load_config
    from runtime.logs import RunLogger
    logger = RunLogger(Path({root!r}), "run", load_config(), JOINTS)
    plan, desired = make_path()
    record = logger.begin_trial(0, plan, desired, {{"law": "mac"}})
    fill_rows(record, 0, plan.ticks)
    logger.end_trial(record, summary_of(record, 0))
    plan.trial = 1
    record = logger.begin_trial(1, plan, desired, {{"law": "mac"}})
    print("writer", logger.writer_pid, flush=True)
    for i in range(plan.ticks):
        fill_rows(record, i, i + 1)
        print("tick", i + 1, flush=True)
        time.sleep(0.002)
    """
)


def test_sigkill_leaves_finished_trials_intact_and_a_recoverable_part(tmp_path):
    script = KILLED_WRITER.format(root_dir=str(ROOT), root=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT)
    writer_pid, done = None, 0
    assert proc.stdout is not None
    for line in proc.stdout:
        word, value = line.split()
        if word == "writer":
            writer_pid = int(value)
        elif int(value) >= 400:
            done = int(value)
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert writer_pid is not None
    deadline = time.monotonic() + 5
    while Path(f"/proc/{writer_pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.02)  # the writer notices its parent died, flushes, exits
    assert not Path(f"/proc/{writer_pid}").exists(), "writer outlived its parent"

    run_dir = tmp_path / "run"
    assert read_trial(run_dir / "trial-0000.mcap").record.complete
    part = read_trial(run_dir / "trial-0001.mcap.part")
    assert part.recovered and part.summary is None and part.record.interrupted
    # The writer drained the shared record after the parent died: at least every tick printed.
    assert done <= part.record.ticks_done < 1001
    plan, desired = make_path()
    k = part.record.ticks_done
    assert np.array_equal(part.record.plan.tau_ff[:k], plan.tau_ff[:k])

    run = read_run(run_dir)
    assert [t.trial for t in run.trials] == [0, 1] and [t.trial for t in run.recovered] == [1]

    run, next_trial, last_complete = resume_point(run_dir)
    assert next_trial == 1 and last_complete is not None and last_complete.trial == 0
    kept = run_dir / "trial-0001.interrupted.mcap"
    assert kept.exists() and not (run_dir / "trial-0001.mcap.part").exists()
    with open(kept, "rb") as f:
        assert make_reader(f).get_summary() is not None, "kept evidence is a finished MCAP"
    assert read_trial(kept).record.ticks_done == k
    assert [t.trial for t in run.trials] == [0] and [t.trial for t in run.interrupted] == [1]

    # Resuming writes into the same folder from trial 1.
    with RunLogger(tmp_path, "run", load_config(), JOINTS, resume=True) as logger:
        with pytest.raises(LogFileError, match="never overwritten"):
            logger.begin_trial(0, plan, desired, {})
        plan.trial = 1
        record = logger.begin_trial(1, plan, desired, {})
        fill_rows(record, 0, plan.ticks)
        logger.end_trial(record, summary_of(record, 1))
    run, next_trial, last_complete = resume_point(run_dir)
    assert next_trial == 2 and last_complete.trial == 1
    assert len(orjson.loads((run_dir / "run.json").read_bytes())["resumed"]) == 1


def test_writer_death_is_noticed_at_end_of_trial(logger):
    plan, desired = make_path()
    record = logger.begin_trial(0, plan, desired, {})
    fill_rows(record, 0, 100)
    os.kill(logger.writer_pid, signal.SIGKILL)
    with pytest.raises(LogWriterError, match="log writer process died"):
        logger.end_trial(record, summary_of(record, 0))
    logger.close()
    logger.close()


def test_close_with_an_open_trial_leaves_its_part_file(tmp_path, monkeypatch):
    # Other processes on the host create and remove their own segments in /dev/shm: only the
    # names of this logger's own segments are looked for there.
    from runtime.logs import writer

    created: list[str] = []
    arena = writer.SharedArena

    class RecordedArena(arena):
        def __init__(self, size: int) -> None:
            super().__init__(size)
            created.append(self.name)

    monkeypatch.setattr(writer, "SharedArena", RecordedArena)
    logger = RunLogger(tmp_path, "run", load_config(), JOINTS)
    plan, desired = make_path()
    record = logger.begin_trial(0, plan, desired, {})
    assert len(created) == 1
    assert not (Path("/dev/shm") / created[0]).exists(), "segment unlinked once mapped"
    fill_rows(record, 0, 250)
    logger.close()
    logger.close()
    part = read_trial(tmp_path / "run" / "trial-0000.mcap.part")
    assert part.recovered and part.record.ticks_done == 250


def test_run_folder_rules(tmp_path):
    config = load_config()
    with RunLogger(tmp_path, "run", config, JOINTS):
        pass
    document = orjson.loads((tmp_path / "run" / "run.json").read_bytes())
    assert document["run_id"] == "run" and document["malc_version"]
    with pytest.raises(LogFileError, match="exists already"):
        RunLogger(tmp_path, "run", config, JOINTS)
    with pytest.raises(LogFileError, match="not a run folder"):
        RunLogger(tmp_path, "other", config, JOINTS, resume=True)
    run, next_trial, last_complete = resume_point(tmp_path / "run")
    assert run.config == config.replace(source=document["source"])
    assert next_trial == 0 and last_complete is None


def _finished_file(tmp_path: Path) -> Path:
    with RunLogger(tmp_path, "run", load_config(), JOINTS) as logger:
        plan, desired = make_path()
        record = logger.begin_trial(0, plan, desired, {})
        fill_rows(record, 0, plan.ticks)
        return logger.end_trial(record, summary_of(record, 0))


def test_bad_files_are_one_line_log_file_errors(tmp_path):
    good = _finished_file(tmp_path)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    corrupt = tmp_path / "corrupt.mcap"
    middle = len(data) // 2
    corrupt.write_bytes(data[:middle] + bytes(b ^ 0xFF for b in data[middle:middle + 64])
                        + data[middle + 64:])
    text = tmp_path / "notes.mcap"
    text.write_text("not an mcap file\n")
    for path, reason in ((truncated, "truncated"), (corrupt, "corrupt"), (text, "not an MCAP")):
        with pytest.raises(LogFileError, match=reason) as info:
            read_trial(path)
        assert "\n" not in str(info.value)
    empty = tmp_path / "empty-run"
    empty.mkdir()
    with pytest.raises(LogFileError, match="no run.json"):
        read_run(empty)
    (empty / "run.json").write_bytes((tmp_path / "run" / "run.json").read_bytes())
    with pytest.raises(LogFileError, match="no trial files"):
        read_run(empty)


def test_every_message_is_valid_against_its_schema_in_the_file(logger):
    """A real JSON Schema validator (``jsonschema``) on every message, against the schema the
    file itself carries; Foxglove's schemas are checked against Foxglove's own definitions in
    tests/runtime/foxglove/test_foxglove.py."""
    from jsonschema import Draft202012Validator

    plan, desired = make_path(ticks=200)
    record = logger.begin_trial(0, plan, desired, {})
    fill_rows(record, 0, plan.ticks)
    path = logger.end_trial(record, summary_of(record, 0))
    validators = {}
    seen = set()
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if schema.name not in validators:
                document = orjson.loads(schema.data)
                Draft202012Validator.check_schema(document)
                assert schema.data == ch.schema_text(schema.name)
                validators[schema.name] = Draft202012Validator(document)
            validators[schema.name].validate(orjson.loads(message.data))
            seen.add(channel.topic)
    assert seen == set(ch.SCHEMA_NAMES)
    timing = validators["malc.LoopTiming"]
    assert not timing.is_valid({"tick": 1}), "required fields are enforced"


def test_logging_probe_measures_both_modes_and_the_writer_keeps_up():
    from runtime.bench.log_writer import logging_overhead_probe

    result = logging_overhead_probe(seconds=0.2, repeats=1)
    assert result["off"]["ticks"] == result["on"]["ticks"] == 201
    assert result["file_bytes_per_trial"] > 0
    # 1 kHz x 5 per-tick channels with a wide margin for a loaded machine.
    assert result["throughput_ticks_per_s"] > 3 * 1000
    assert result["throughput_messages_per_s"] > 3 * 5 * 1000
