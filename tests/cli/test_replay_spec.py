"""``malc replay`` in this process (``runtime.cli.main``): the table a user reads, the newest run
of a folder, what a lone trial file can and cannot do, the refusal of another law's run, the
mismatch's text, and the JSON lines, on real runs logged here.
"""

from __future__ import annotations

import math
import os
import shutil
import signal
import time
from pathlib import Path

import orjson
import pytest

from runtime import cli
from runtime.cli import replay
from runtime.cli.replay import LAW_VERSION, Mismatch, format_table, newest_run
from runtime.logs.reader import read_run


def malc(*args: str) -> int:
    """``runtime.cli.main`` here, with this process's signal handlers kept (a command installs
    its own, and ``malc run`` ignores signals once its result is decided)."""
    kept = {signum: signal.getsignal(signum) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        return cli.main(list(args))
    finally:
        for signum, handler in kept.items():
            signal.signal(signum, handler)


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """Two lockstep runs of the default arm: one of two trials, a newer one of one."""
    root = tmp_path_factory.mktemp("logs")
    for trials in ("2", "1"):
        assert malc("run", "--fast", "--no-status", "--trials", trials, "--logs",
                    str(root)) == 0
        time.sleep(0.01)  # distinct folder times
    return root


def runs(logs: Path) -> list[Path]:
    return sorted(d for d in logs.iterdir() if d.is_dir())


def replayed(capsys, *args: str) -> tuple[int, str, str]:
    code = malc("replay", *args)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_a_folder_of_runs_replays_the_one_written_last_and_says_so(logs, capsys):
    older, newer = sorted(runs(logs), key=lambda d: d.stat().st_mtime_ns)
    assert newest_run(logs) == newer
    code, out, err = replayed(capsys, str(logs))
    assert code == 0
    assert err == f"malc replay: {newer} (the newest run in {logs})\n"
    assert out.splitlines()[0] == f"run {newer.name}: 1 trial(s) in {newer}"
    # A trial finished in the older run since makes it the newest.
    os.utime(older, ns=(time.time_ns(), time.time_ns() + 10**9))
    assert newest_run(logs) == older
    os.utime(newer, ns=(time.time_ns(), time.time_ns() + 2 * 10**9))
    assert newest_run(older) is None  # a run folder is not a folder of runs
    assert newest_run(logs / "missing") is None
    empty = logs / "empty"
    empty.mkdir()
    assert newest_run(empty) is None
    (empty / "not-a-run").mkdir()
    assert newest_run(empty) is None
    shutil.rmtree(empty)


def test_the_table_has_a_row_per_trial_in_degrees_and_how_it_ended(logs, capsys):
    run_dir = max(runs(logs), key=lambda d: len(list(d.glob("trial-*.mcap"))))
    code, out, _ = replayed(capsys, str(run_dir))
    assert code == 0
    lines = out.splitlines()
    assert lines[0] == f"run {run_dir.name}: 2 trial(s) in {run_dir}"
    head, names = lines[1], lines[2]
    assert "max |qD - q| (deg)" in head and "rms of qD - q (deg)" in head
    assert "lateness" not in head  # a lockstep run: no lateness column
    assert names.split() == ["trial", "ticks", "shoulder", "elbow", "shoulder", "elbow",
                             "converged", "ended"]
    run = read_run(run_dir)
    for line, trial in zip(lines[3:5], run.trials, strict=True):
        fields = line.split()
        s = trial.summary
        assert fields[0] == str(trial.trial) and fields[1] == str(s.ticks)
        degrees = [f"{math.degrees(v):.4f}" for v in s.max_error + s.rms_error]
        assert fields[2:6] == degrees
        assert fields[6] == ("yes" if s.converged else "no") and fields[7] == "complete"
    assert len(lines) == 5


def row(**fields) -> dict:
    base = {"trial": 0, "ticks": 10, "max_error": [0.01, math.nan], "rms_error": [0.001, None],
            "converged": False, "recovered": False, "aborted": False, "abort_reason": None,
            "file": "/x/trial-0000.mcap", "overruns": 2, "lateness_p50_ns": 1500,
            "lateness_p99_ns": 25_000, "lateness_max_ns": 1_234_567}
    return {**base, **fields}


def test_the_table_of_a_real_time_run_shows_its_lateness_and_a_tool_error(capsys):
    text = format_table([row(tool_error_mm=1.23456), row(trial=1, tool_error_mm=None)],
                        ["a", "b"])
    head, names, first, second = text.splitlines()
    assert "lateness (us)" in head and "tool" in head
    assert names.split()[-7:] == ["overruns", "p50", "p99", "max", "error", "mm", "ended"]
    fields = first.split()
    assert fields[2:6] == ["0.5730", "nan", "0.0573", "nan"]
    assert fields[7:11] == ["2", "1.5", "25.0", "1234.6"] and fields[11] == "1.235"
    assert second.split()[11] == "-"
    assert first == first.rstrip() and all(line == line.rstrip() for line in (head, names))


@pytest.mark.parametrize(("fields", "ended"), [
    ({}, "complete"),
    ({"aborted": True, "abort_reason": "tick 3: torque limit on b"},
     "aborted: tick 3: torque limit on b"),
    ({"aborted": True, "interrupted": True, "abort_reason": "stopped by SIGINT"},
     "stopped (stopped by SIGINT)"),
    ({"recovered": True, "file": "/r/trial-0002.mcap.part"},
     "recovered from trial-0002.mcap.part (unfinished)"),
    ({"drive_max_deviation_deg": [0.12345, 2.0]},
     "complete; re-driven: max deviation 0.1235, 2.0000 deg"),
    ({"converged": True}, "complete"),
])
def test_each_row_says_how_its_trial_ended(fields, ended):
    line = format_table([row(**fields)], ["a", "b"], realtime=False).splitlines()[-1]
    assert line.endswith("  " + ended)
    assert line.split()[6] == ("yes" if fields.get("converged") else "no")


def test_long_joint_names_widen_their_columns():
    text = format_table([row()], ["shoulder_pitch_joint", "b"], realtime=False)
    names = text.splitlines()[1]
    assert "shoulder_pitch_joint" in names and names.index("shoulder_pitch_joint") > 0
    width = len("shoulder_pitch_joint")
    assert f"{'b':>{width}}" in names


def test_the_json_lines_carry_every_trial_and_the_run(logs, capsys):
    run_dir = max(runs(logs), key=lambda d: len(list(d.glob("trial-*.mcap"))))
    code, out, _ = replayed(capsys, str(run_dir), "--json", "--verify")
    lines = [orjson.loads(line) for line in out.splitlines()]
    assert code == 0 and len(lines) == 3
    for k, line in enumerate(lines[:2]):
        assert line["trial"] == k and line["file"] == str(run_dir / f"trial-000{k}.mcap")
        assert line["recovered"] is False
    assert lines[2] == {"run": run_dir.name, "trials": 2, "path": str(run_dir),
                        "recovered": [], "unreadable": [], "verified": True,
                        "verified_trials": [0, 1], "mismatch": None, "exit_code": 0}


def test_a_lone_trial_file_replays_from_its_own_metadata(logs, capsys, tmp_path):
    run_dir = runs(logs)[0]
    lone = tmp_path / "trial-0000.mcap"
    lone.write_bytes((run_dir / "trial-0000.mcap").read_bytes())
    code, out, _ = replayed(capsys, str(lone))
    assert code == 0
    assert out.splitlines()[0] == f"run trial-0000: 1 trial(s) in {lone}"
    assert out.splitlines()[2].split()[2:4] == ["shoulder", "elbow"]  # names from the layout
    for option in ("--verify", "--drive", "--publish", "--foxglove"):
        args = [str(lone), option] + (["sim"] if option == "--drive" else [])
        code, _, err = replayed(capsys, *args)
        assert code == 2
        assert err == f"malc: error: {lone}: {option} needs the run folder's run.json\n"
    # In a run folder, the lone file replays with the run's configuration.
    code, out, _ = replayed(capsys, str(run_dir / "trial-0000.mcap"), "--verify")
    assert code == 0 and "verify: ok, 1 plan(s) recomputed bit for bit" in out


def test_a_run_of_another_learning_law_is_not_verified(logs, tmp_path, capsys):
    run_dir = tmp_path / "old"
    shutil.copytree(runs(logs)[0], run_dir)
    document = orjson.loads((run_dir / "run.json").read_bytes())
    for version, refused in (("0.1.4", True), (f"{LAW_VERSION}.9", False), ("0.20", True)):
        document["malc_version"] = version
        (run_dir / "run.json").write_bytes(orjson.dumps(document))
        code, _, err = replayed(capsys, str(run_dir), "--verify")
        if refused:
            assert code == 2
            assert err == (f"malc: error: --verify: {run_dir} was logged by malc {version}, "
                           f"whose learning law differs from this malc's ({LAW_VERSION}); it "
                           "cannot be recomputed bit for bit\n")
        else:
            assert code == 0, err
    del document["malc_version"]  # no version: taken as this law's
    (run_dir / "run.json").write_bytes(orjson.dumps(document))
    assert replayed(capsys, str(run_dir), "--verify")[0] == 0


def test_a_mismatch_says_where_and_against_what():
    m = Mismatch(3, "qd_ref", 17, "the update of trial 2", "trial-0003.mcap")
    assert str(m) == ("trial 3 (trial-0003.mcap): logged plan differs from the update of "
                      "trial 2 in qd_ref at tick 17")
    m = Mismatch(3, "kp", -1, "the learner's first plan", "trial-0003.mcap")
    assert str(m).endswith("in kp at gains")
    m = Mismatch(4, "plan_source", -1, "trial 1's plan (rollback)", "trial-0004.mcap")
    assert str(m) == ("trial 4 (trial-0004.mcap): its summary names another source for its "
                      "plan than the replayed run decides: trial 1's plan (rollback)")


def test_what_each_decided_plan_is_called():
    class Decision:
        def __init__(self, source: str, from_trial: int | None) -> None:
            self.source, self.from_trial = source, from_trial

    described = {s: replay._described(Decision(s, 4)) for s in
                 ("first", "learned", "kept", "rollback", "fallback")}
    assert described == {
        "first": "the learner's first plan",
        "learned": "the update of trial 4",
        "kept": "trial 4's plan, kept (deadband)",
        "rollback": "trial 4's plan (rollback)",
        "fallback": "trial 4's plan (fallback for a refused plan)",
    }


def test_a_recovered_trial_is_summarised_from_its_record(logs, tmp_path, capsys):
    from runtime.logs.reader import read_trial

    run_dir = tmp_path / "cut"
    shutil.copytree(runs(logs)[0], run_dir)
    data = (run_dir / "trial-0001.mcap").read_bytes()
    (run_dir / "trial-0001.mcap").unlink()
    part = run_dir / "trial-0001.mcap.part"
    part.write_bytes(data[: len(data) * 7 // 10])  # killed: no summary, its last chunks lost
    ticks = read_trial(part).record.ticks_done
    assert 0 < ticks < 1001
    code, out, _ = replayed(capsys, str(run_dir), "--json")
    lines = [orjson.loads(line) for line in out.splitlines()]
    assert code == 0 and lines[-1]["recovered"] == [1]
    recovered = lines[1]
    assert recovered["recovered"] is True and recovered["interrupted"] is True
    assert recovered["run_id"] == runs(logs)[0].name and recovered["arm"] == "arm1"
    assert recovered["law"] == "mac" and recovered["ticks"] == ticks
    assert recovered["converged"] is False and recovered["trial"] == 1
    code, out, _ = replayed(capsys, str(run_dir))
    assert (f"note: trial-0001.mcap.part was never finished (killed run); recovered {ticks} "
            "ticks from its complete chunks") in out
    assert out.splitlines()[-1].endswith("recovered from trial-0001.mcap.part (unfinished)")
