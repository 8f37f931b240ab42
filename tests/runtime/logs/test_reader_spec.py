"""``runtime.logs.reader`` against files made here with the mcap library: every way a trial file
can be read back, and every way it can be refused in one line.

The files follow DESIGN.md's layout (channels, schemas, the ``malc.layout`` metadata before the
first message); each test changes one thing and checks what a replay would see: the record's
arrays, its flags, the summary, or the error's text.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.writer import CompressionType, Writer

from runtime.config import load_config
from runtime.errors import LogFileError
from runtime.logs import channels as ch
from runtime.logs.reader import (
    MAX_JOINTS,
    is_recovered_name,
    read_run,
    read_run_json,
    read_trial,
)
from runtime.logs.writer import RunLogger
from tests.helpers.log_records import JOINTS, fill_rows, make_path, summary_of

TWO = [0.25, -0.5]


def tick_messages(i: int, *, joints: list[str] | None = None) -> dict[str, dict]:
    names = joints or JOINTS
    t = 10**18 + i * 10**6
    sec, nsec = divmod(t, 10**9)
    row = [0.25 + i, -0.5 - i][: len(names)]
    return {
        ch.JOINT_STATES: {"timestamp": {"sec": sec, "nsec": nsec}, "joints": [
            {"name": n, "position": p, "velocity": 2 * p, "effort": 3 * p}
            for n, p in zip(names, row, strict=True)]},
        ch.COMMAND: {"tick": i, "time_ns": t, "t": i * 1e-3, "q_ref": row, "qd_ref": row,
                     "kp": [10.0, 20.0][: len(names)], "kd": [1.0, 2.0][: len(names)],
                     "tau_ff": row},
        ch.DESIRED: {"tick": i, "time_ns": t, "t": i * 1e-3, "q": row, "qd": row, "qdd": row},
        ch.TIMING: {"tick": i, "scheduled_ns": t - 5, "actual_ns": t, "lateness_ns": 5,
                    "overrun": i == 1},
    }


SUMMARY = {"run_id": "r", "arm": "arm1", "trial": 0, "law": "mac", "ticks": 3,
           "max_error": [0.0, 0.0], "rms_error": [0.0, 0.0], "converged": False,
           "aborted": False, "abort_reason": None, "overruns": 1, "lateness_p50_ns": 5,
           "lateness_p99_ns": 5, "lateness_max_ns": 5, "missed_replies": 0}


def trial_file(path: Path, *, ticks: int = 3, played: int | None = None,
               layout: dict | None = None, summary: dict | None = SUMMARY,
               compression: CompressionType = CompressionType.ZSTD, finish: bool = True,
               change=None, metadata_first: bool = True, schemas: dict | None = None,
               extra_metadata: dict | None = None, chunk_size: int = 1024 * 1024) -> Path:
    """A trial file of ``played`` ticks (default all) of a ``ticks``-tick layout; ``change(i,
    topic, body)`` may alter a message (return None to leave it out). ``chunk_size=1``: a chunk
    per message, each written as it comes (a file that is not finished keeps them all)."""
    played = ticks if played is None else played
    with open(path, "wb") as stream:
        writer = Writer(stream, compression=compression, chunk_size=chunk_size)
        writer.start(profile="", library="test")
        ids = {}
        for topic, schema in {**ch.SCHEMA_NAMES, **(schemas or {})}.items():
            if topic in ch.ROBOT_CHANNELS:
                continue
            sid = writer.register_schema(schema, ch.SCHEMA_ENCODING,
                                         ch.schema_text(ch.SCHEMA_NAMES.get(topic, schema)))
            ids[topic] = writer.register_channel(topic, ch.MESSAGE_ENCODING, sid)
        meta = {"run_id": "r", "trial": "0", "plan_trial": "0", "ticks": str(ticks),
                "joint_names": orjson.dumps(JOINTS).decode(), "malc_version": "0.2.0",
                **(layout or {})}
        meta = {k: v for k, v in meta.items() if v is not None}
        if metadata_first:
            writer.add_metadata(ch.METADATA_TRIAL, {"law": "mac"})
            writer.add_metadata(ch.METADATA_LAYOUT, meta)
        for name, values in (extra_metadata or {}).items():
            writer.add_metadata(name, values)
        for i in range(played):
            for topic, body in tick_messages(i).items():
                if change is not None:
                    body = change(i, topic, body)
                    if body is None:
                        continue
                t = 10**18 + i * 10**6
                writer.add_message(ids[topic], t, orjson.dumps(body), t, i)
        if not metadata_first:
            writer.add_metadata(ch.METADATA_LAYOUT, meta)
        if summary is not None:
            writer.add_message(ids[ch.TRIAL], 10**18, orjson.dumps(summary), 10**18, 0)
        if finish:
            writer.finish()
    return path


def refused(path: Path) -> str:
    with pytest.raises(LogFileError) as error:
        read_trial(path)
    text = str(error.value)
    assert "\n" not in text and text.startswith(f"{path}: ")
    return text[len(f"{path}: "):]


# -- what is read back --------------------------------------------------------------------------

@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4,
                                         CompressionType.NONE])
def test_every_tick_of_every_channel_is_read_back_in_any_compression(tmp_path, compression):
    log = read_trial(trial_file(tmp_path / "trial-0000.mcap", compression=compression))
    r = log.record
    assert log.trial == 0 and not log.recovered and log.metadata == {"law": "mac"}
    assert log.layout["ticks"] == "3" and log.brake is None
    assert r.ticks_done == 3 and r.plan.ticks == 3 and r.complete
    assert r.q.tolist() == [[0.25, -0.5], [1.25, -1.5], [2.25, -2.5]]
    assert r.qd.tolist() == (2 * r.q).tolist() and r.tau.tolist() == (3 * r.q).tolist()
    for name in ("q_ref", "qd_ref", "tau_ff"):
        assert getattr(r.plan, name).tolist() == r.q.tolist()
    assert r.plan.kp.tolist() == [10.0, 20.0] and r.plan.kd.tolist() == [1.0, 2.0]
    assert r.plan.t.tolist() == [0.0, 0.001, 0.002] == r.desired.t.tolist()
    for name in ("q", "qd", "qdd"):
        assert getattr(r.desired, name).tolist() == r.q.tolist()
    assert r.actual_ns.tolist() == [10**18, 10**18 + 10**6, 10**18 + 2 * 10**6]
    assert (r.actual_ns - r.scheduled_ns).tolist() == [5, 5, 5] == r.lateness_ns.tolist()
    assert r.overrun.tolist() == [False, True, False] and r.plan.trial == 0
    assert log.summary is not None and log.summary.overruns == 1


def test_the_summary_says_how_the_trial_ended_and_a_file_without_one_was_interrupted(tmp_path):
    aborted = {**SUMMARY, "aborted": True, "abort_reason": "tick 1: torque", "missed_replies": 7,
               "interrupted": True}
    r = read_trial(trial_file(tmp_path / "a.mcap", summary=aborted, played=2)).record
    assert r.aborted and r.abort_reason == "tick 1: torque" and r.missed_replies == 7
    assert r.interrupted and r.ticks_done == 2 and not r.complete
    r = read_trial(trial_file(tmp_path / "b.mcap", summary={**SUMMARY, "interrupted": False})
                   ).record
    assert not r.interrupted and not r.aborted and r.abort_reason is None and r.complete
    part = read_trial(trial_file(tmp_path / "trial-0000.mcap.part", summary=None))
    assert part.recovered and part.summary is None and part.record.interrupted
    assert not part.record.complete and part.record.ticks_done == 3


def test_a_trial_played_to_the_end_of_a_longer_layout_is_padded_with_nothing_invented(tmp_path):
    log = read_trial(trial_file(tmp_path / "t.mcap", ticks=6, played=2,
                                summary={**SUMMARY, "aborted": True, "abort_reason": "x"}))
    r = log.record
    assert r.plan.ticks == 6 and r.ticks_done == 2 and r.desired.ticks == 6
    for array in (r.q, r.qd, r.tau, r.plan.q_ref, r.plan.qd_ref, r.plan.tau_ff, r.desired.q,
                  r.desired.qd, r.desired.qdd):
        assert np.isfinite(array[:2]).all() and np.isnan(array[2:]).all()
    assert np.isnan(r.plan.t[2:]).all() and np.isnan(r.desired.t[2:]).all()
    for array in (r.scheduled_ns, r.actual_ns, r.lateness_ns):
        assert array.dtype == np.int64 and not array[2:].any()
    assert not r.overrun[2:].any()


def test_a_channel_ahead_of_the_others_in_a_cut_file_is_read_up_to_the_others(tmp_path):
    def short_timing(i, topic, body):
        return None if topic == ch.TIMING and i == 2 else body

    part = trial_file(tmp_path / "trial-0000.mcap.part", summary=None, change=short_timing)
    r = read_trial(part).record
    assert r.ticks_done == 2
    assert np.isnan(r.q[2]).all() and np.isnan(r.plan.q_ref[2]).all() and r.actual_ns[2] == 0
    finished = trial_file(tmp_path / "f.mcap", change=short_timing)
    assert refused(finished) == ("per-tick channels disagree (3 /joint_states, 3 /malc/command, "
                                 "3 /malc/desired, 2 /malc/timing)")


def test_a_joint_state_left_out_reads_as_nan_and_the_old_parallel_arrays_still_read(tmp_path):
    def gaps(i, topic, body):
        if topic == ch.JOINT_STATES and i == 1:
            del body["joints"][1]["velocity"]
            body["joints"][0]["effort"] = None
            body["joints"].reverse()  # found by name, not by place
        return body

    r = read_trial(trial_file(tmp_path / "a.mcap", change=gaps)).record
    assert r.q[1].tolist() == [1.25, -1.5]
    assert r.qd[1, 0] == 2.5 and math.isnan(r.qd[1, 1])
    assert math.isnan(r.tau[1, 0]) and r.tau[1, 1] == -4.5

    def parallel(i, topic, body):
        if topic == ch.JOINT_STATES:
            joints = body.pop("joints")
            body["name"] = [j["name"] for j in joints]
            body["position"] = [j["position"] for j in joints]
            body["velocity"] = [j["velocity"] for j in joints]
            body["effort"] = [None, joints[1]["effort"]]
        return body

    r = read_trial(trial_file(tmp_path / "b.mcap", change=parallel)).record
    assert r.q.tolist() == [[0.25, -0.5], [1.25, -1.5], [2.25, -2.5]]
    assert np.isnan(r.tau[:, 0]).all() and r.tau[:, 1].tolist() == [-1.5, -4.5, -7.5]


def test_a_command_or_path_without_its_optional_times_reads_them_as_nan(tmp_path):
    def untimed(i, topic, body):
        if topic in (ch.COMMAND, ch.DESIRED):
            del body["t"]
        if topic == ch.DESIRED:
            del body["qdd"]
        return body

    r = read_trial(trial_file(tmp_path / "a.mcap", change=untimed)).record
    assert np.isnan(r.plan.t).all() and np.isnan(r.desired.t).all()
    assert np.isnan(r.desired.qdd).all() and r.desired.q.tolist() == r.q.tolist()


def test_the_plan_trial_comes_from_the_layout_else_the_trial(tmp_path):
    r = read_trial(trial_file(tmp_path / "a.mcap", layout={"trial": "5", "plan_trial": "3"}))
    assert r.trial == 5 and r.record.plan.trial == 3
    r = read_trial(trial_file(tmp_path / "b.mcap", layout={"trial": "5", "plan_trial": None}))
    assert r.trial == 5 and r.record.plan.trial == 5


def test_a_brake_record_is_read_field_by_field_and_a_bad_one_is_left_out(tmp_path):
    log = read_trial(trial_file(tmp_path / "a.mcap", extra_metadata={
        ch.METADATA_BRAKE: {"reason": '"tick 3"', "duration_s": "0.25", "released": "true"}}))
    assert log.brake == {"reason": "tick 3", "duration_s": 0.25, "released": True}
    log = read_trial(trial_file(tmp_path / "b.mcap", extra_metadata={
        ch.METADATA_BRAKE: {"reason": "not json"}}))
    assert log.brake is None


# -- what is refused ----------------------------------------------------------------------------

@pytest.mark.parametrize(("layout", "why"), [
    ({"ticks": None}, "bad malc.layout metadata (KeyError: 'ticks')"),
    ({"ticks": "many"}, "bad malc.layout metadata (ValueError: invalid literal for int() with "
                        "base 10: 'many')"),
    ({"joint_names": '"elbow"'}, "bad malc.layout metadata (ValueError: joint_names must be a "
                                 "list of names)"),
    ({"joint_names": "[1, 2]"}, "bad malc.layout metadata (ValueError: joint_names must be a "
                                "list of names)"),
    ({"joint_names": "[nope"}, "bad malc.layout metadata (JSONDecodeError: "),
    ({"ticks": "0"}, "malc.layout says 0 ticks of 2 joints, beyond what malc writes "),
    ({"joint_names": "[]"}, "malc.layout says 3 ticks of 0 joints, beyond what malc writes "),
    ({"joint_names": orjson.dumps([f"j{k}" for k in range(MAX_JOINTS + 1)]).decode()},
     f"malc.layout says 3 ticks of {MAX_JOINTS + 1} joints, beyond what malc writes "),
])
def test_a_bad_layout_is_refused_naming_what_is_wrong(tmp_path, layout, why):
    assert refused(trial_file(tmp_path / "a.mcap", layout=layout)).startswith(why)


def test_as_many_joints_as_malc_writes_are_read(tmp_path):
    names = [f"j{k}" for k in range(MAX_JOINTS)]
    path = trial_file(tmp_path / "trial-0000.mcap.part", played=0, summary=None,
                      layout={"joint_names": orjson.dumps(names).decode()})
    assert read_trial(path).record.plan.joints == MAX_JOINTS


def test_a_message_before_the_layout_is_not_a_malc_trial_log(tmp_path):
    path = trial_file(tmp_path / "a.mcap", metadata_first=False, chunk_size=1)
    assert refused(path) == "a message before the malc.layout metadata: not a malc trial log"


def test_a_file_without_a_layout_or_a_channel_is_not_a_malc_trial_log(tmp_path):
    path = trial_file(tmp_path / "a.mcap", played=0, summary=None, metadata_first=False)
    path.write_bytes(path.read_bytes())
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        writer.finish()
    assert refused(path) == "no malc.layout metadata: not a malc trial log"

    def no_timing(i, topic, body):
        return None if topic == ch.TIMING else body

    # Every per-tick channel and the summary's must be there, even without a message.
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start(profile="", library="test")
        for topic in (ch.JOINT_STATES, ch.COMMAND, ch.DESIRED):
            schema = ch.SCHEMA_NAMES[topic]
            sid = writer.register_schema(schema, ch.SCHEMA_ENCODING, ch.schema_text(schema))
            writer.register_channel(topic, ch.MESSAGE_ENCODING, sid)
        writer.add_metadata(ch.METADATA_LAYOUT, {"ticks": "3", "trial": "0",
                                                 "joint_names": '["a"]'})
        writer.finish()
    assert refused(path) == "no /malc/timing channel: not a malc trial log"


def test_a_channel_with_another_schema_is_refused(tmp_path):
    path = trial_file(tmp_path / "a.mcap", schemas={ch.COMMAND: "malc.Tracking"})
    assert refused(path) == "/malc/command has schema 'malc.Tracking', expected 'malc.JointCommand'"


@pytest.mark.parametrize(("change", "why"), [
    (lambda i, t, b: {**b, "tick": 7} if t == ch.COMMAND and i == 1 else b,
     "corrupt or truncated MCAP (ValueError: /malc/command message 1 is for tick 7)"),
    (lambda i, t, b: {**b, "tick": 0} if t == ch.TIMING and i == 2 else b,
     "corrupt or truncated MCAP (ValueError: /malc/timing message 2 is for tick 0)"),
    (lambda i, t, b: {**b, "tick": 9} if t == ch.DESIRED and i == 0 else b,
     "corrupt or truncated MCAP (ValueError: /malc/desired message 0 is for tick 9)"),
    (lambda i, t, b: {**b, "q_ref": [1.0]} if t == ch.COMMAND and i == 1 else b,
     "corrupt or truncated MCAP (ValueError: q_ref: expected 2 values per tick)"),
    (lambda i, t, b: {**b, "joints": b["joints"][:1]} if t == ch.JOINT_STATES else b,
     "corrupt or truncated MCAP (ValueError: /joint_states: 1 joints, the layout names 2)"),
])
def test_a_message_that_does_not_fit_its_tick_or_the_layout_is_refused(tmp_path, change, why):
    assert refused(trial_file(tmp_path / "a.mcap", change=change)) == why


def test_more_messages_than_the_layout_allows_are_refused(tmp_path):
    path = trial_file(tmp_path / "a.mcap", ticks=2, played=3)
    assert refused(path) == "more /joint_states messages than the layout's 2 ticks"


def test_a_summary_that_is_not_one_is_refused(tmp_path):
    path = trial_file(tmp_path / "a.mcap", summary={"run_id": "r"})
    assert refused(path).startswith("bad /malc/trial message (")
    path = trial_file(tmp_path / "b.mcap", summary={**SUMMARY, "missed_replies": "many"})
    assert refused(path).startswith("bad /malc/trial message (ValueError: ")


def test_a_cut_finished_file_is_truncated_and_a_cut_part_is_read_to_its_last_chunk(tmp_path):
    assert refused(trial_file(tmp_path / "a.mcap", finish=False, chunk_size=1)) == \
        "corrupt or truncated MCAP (EndOfFile)"
    part = read_trial(trial_file(tmp_path / "trial-0000.mcap.part", finish=False, summary=None,
                                 chunk_size=1))
    assert part.recovered and part.record.ticks_done == 3
    with pytest.raises(LogFileError, match="no such file"):
        read_trial(tmp_path / "missing.mcap")


def test_recovered_names_are_the_unfinished_ones():
    assert is_recovered_name("trial-0001.mcap.part")
    assert is_recovered_name("trial-0001.interrupted.mcap")
    assert is_recovered_name("trial-0001.interrupted-3.mcap")
    assert is_recovered_name("trial-12345.mcap.part")
    assert not is_recovered_name("trial-0001.mcap")
    assert not is_recovered_name("trial-001.mcap.part") and not is_recovered_name("x.mcap.part")
    assert not is_recovered_name("trial-0001.mcap.part.unreadable")


# -- run folders ----------------------------------------------------------------------------------

def logged_run(tmp_path: Path, trials: int = 2) -> Path:
    with RunLogger(tmp_path, "run", load_config(), JOINTS) as logger:
        for k in range(trials):
            plan, desired = make_path(200, seed=k)
            plan.trial = k
            record = logger.begin_trial(k, plan, desired, {})
            fill_rows(record, 0, plan.ticks)
            logger.end_trial(record, summary_of(record, k))
    return tmp_path / "run"


def test_a_run_reads_its_trials_in_order_the_finished_file_before_a_part(tmp_path):
    run_dir = logged_run(tmp_path)
    (run_dir / "trial-0001.mcap.part").write_bytes(b"not read: trial 1 is finished")
    (run_dir / "trial-0010.mcap.part").write_bytes((run_dir / "trial-0000.mcap").read_bytes())
    (run_dir / "notes.txt").write_text("not a trial file")
    run = read_run(run_dir)
    assert [t.path.name for t in run.trials] == ["trial-0000.mcap", "trial-0001.mcap",
                                                 "trial-0010.mcap.part"]
    assert [t.recovered for t in run.trials] == [False, False, True]
    assert run.recovered == [run.trials[2]] and run.unreadable == [] and run.interrupted == []
    assert run.run_json["run_id"] == "run" and run.config.arm.joints == JOINTS


def test_a_run_folder_without_trials_or_run_json_is_refused_in_one_line(tmp_path):
    run_dir = logged_run(tmp_path, trials=0)
    with pytest.raises(LogFileError) as error:
        read_run(run_dir)
    assert str(error.value) == f"{run_dir}: no trial files (trial-NNNN.mcap) in the run folder"
    assert read_run(run_dir, allow_empty=True).trials == []
    with pytest.raises(LogFileError, match="no such run folder"):
        read_run(tmp_path / "missing")
    (run_dir / "run.json").unlink()
    with pytest.raises(LogFileError, match=r"not a run folder \(no run.json\)"):
        read_run_json(run_dir)


@pytest.mark.parametrize(("document", "why"), [
    (b"{not json", "not a malc run.json (JSONDecodeError: "),
    (b"[]", "not a malc run.json (TypeError: "),
    (b'{"run_id": "r"}', "not a malc run.json (KeyError: 'config')"),
    (b'{"config": {"loop": {"rate_hz": -1.0}}}', "configuration no longer valid: "),
])
def test_a_run_json_that_is_not_malcs_is_refused_naming_why(tmp_path, document, why):
    run_dir = logged_run(tmp_path, trials=0)
    (run_dir / "run.json").write_bytes(document)
    with pytest.raises(LogFileError) as error:
        read_run_json(run_dir)
    assert str(error.value).startswith(f"{run_dir / 'run.json'}: {why}")
    assert "\n" not in str(error.value)


def test_the_configuration_is_read_with_its_source(tmp_path):
    run_dir = logged_run(tmp_path, trials=0)
    document, config = read_run_json(run_dir)
    assert config.source == document["source"]
    del document["source"]
    (run_dir / "run.json").write_bytes(orjson.dumps(document))
    _, config = read_run_json(run_dir)
    assert config.source == str(run_dir / "run.json")


def test_an_unfinished_file_that_cannot_be_read_is_left_out_and_a_finished_one_refused(tmp_path):
    run_dir = logged_run(tmp_path)
    (run_dir / "trial-0002.interrupted.mcap").write_bytes(b"\x89MCAP0\r\n")
    run = read_run(run_dir)
    assert [t.trial for t in run.trials] == [0, 1] and run.interrupted == []
    (name, why), = run.unreadable
    assert name.name == "trial-0002.interrupted.mcap" and "\n" not in why
    (run_dir / "trial-0001.mcap").write_bytes(b"\x89MCAP0\r\n")
    with pytest.raises(LogFileError, match="trial-0001.mcap: "):
        read_run(run_dir)
