"""``malc replay``: the table, ``--verify`` bit for bit, ``--drive sim``, ``--plots``, bad input,
and a run killed with SIGKILL mid-trial that ``--resume`` finishes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from runtime.logs.reader import read_trial
from tests.helpers.malc import ROOT, run_malc
from tests.helpers.trial_files import alter_command


def json_lines(stdout: str) -> list[dict]:
    return [orjson.loads(line) for line in stdout.splitlines() if line.startswith("{")]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A real lockstep run of the default config: sim arm, mac law, three trials at most."""
    logs = tmp_path_factory.mktemp("logs")
    result = run_malc("run", "--fast", "--trials", "3", "--logs", str(logs), "--no-status",
                      "--json", timeout=120)
    assert result.returncode in (0, 1), result.stderr
    (folder,) = [p for p in logs.iterdir() if p.is_dir()]
    assert len(list(folder.glob("trial-*.mcap"))) >= 2
    return folder


def test_replay_table_lists_every_trial(run_dir):
    result = run_malc("replay", str(run_dir))
    assert result.returncode == 0, result.stderr
    trials = sorted(run_dir.glob("trial-*.mcap"))
    assert f"{len(trials)} trial(s)" in result.stdout
    assert "shoulder" in result.stdout and "complete" in result.stdout

    rows = json_lines(run_malc("replay", str(run_dir), "--json").stdout)
    assert [r["trial"] for r in rows[:-1]] == list(range(len(trials)))
    for row, path in zip(rows, trials, strict=False):
        logged = read_trial(path).summary
        assert logged is not None
        assert row == {**logged.to_dict(), "file": str(path), "recovered": False}
    assert rows[-1]["exit_code"] == 0


def test_a_real_runs_files_carry_the_generated_schemas_and_messages_of_exactly_their_fields(
        run_dir):
    """Every malc message of a real ``malc run`` is valid against its generated schema (a real
    validator, ``jsonschema``) and has exactly its record's fields in order: a field added to a
    type but not written, or written but not in the type, fails here. ``/malc/trial`` has every
    key in ``TrialSummary`` and the required ones."""
    from jsonschema import Draft202012Validator

    from runtime.logs import channels as ch
    from runtime.logs.records import RECORDS
    from runtime.schema import field_names, json_schema, schema_text

    records = {cls.SCHEMA_NAME: cls for cls in RECORDS}
    checked: dict[str, int] = {}
    for path in sorted(run_dir.glob("trial-*.mcap")):
        with open(path, "rb") as f:
            for schema, channel, message in make_reader(f).iter_messages():
                record = records.get(schema.name)
                if record is None:
                    continue  # Foxglove's own: tests/runtime/foxglove/test_foxglove.py checks them
                assert schema.data.decode() == schema_text(record), (path.name, schema.name)
                assert ch.SCHEMA_NAMES[channel.topic] == schema.name
                document = orjson.loads(message.data)
                # Open as shipped (a later malc may add fields), closed for malc's own files.
                strict = {**json_schema(record), "additionalProperties": False}
                Draft202012Validator(strict).validate(document)
                if schema.name != "malc.TrialSummary":  # its optional fields come and go
                    assert tuple(document) == field_names(record), (path.name, schema.name)
                checked[schema.name] = checked.get(schema.name, 0) + 1
    assert set(checked) == set(records)
    assert checked["malc.TrialSummary"] == len(list(run_dir.glob("trial-*.mcap")))
    assert checked["malc.LoopTiming"] > 1000


def test_verify_recomputes_every_plan_bit_for_bit(run_dir):
    result = run_malc("replay", str(run_dir), "--verify", "--json")
    assert result.returncode == 0, result.stdout + result.stderr
    final = json_lines(result.stdout)[-1]
    n = len(list(run_dir.glob("trial-*.mcap")))
    assert final["verified"] is True and final["verified_trials"] == list(range(n))


@pytest.mark.parametrize(("field", "tick", "where"), [
    ("tau_ff", 17, "tick 17"),
    ("q_ref", 17, "tick 17"),
    ("qd_ref", 17, "tick 17"),  # the learned velocity reference: a plan is all of its arrays
    ("qd_ref", 640, "tick 640"),
    ("kp", 0, "gains"),
    ("kd", 0, "gains"),
])
def test_verify_fails_naming_the_trial_and_tick_of_an_altered_plan(run_dir, tmp_path, field,
                                                                   tick, where):
    altered = tmp_path / run_dir.name
    altered.mkdir()
    for path in run_dir.iterdir():
        (altered / path.name).write_bytes(path.read_bytes())
    alter_command(run_dir / "trial-0001.mcap", altered / "trial-0001.mcap", tick=tick,
                  field=field)
    changed = getattr(read_trial(altered / "trial-0001.mcap").record.plan, field)
    logged = getattr(read_trial(run_dir / "trial-0001.mcap").record.plan, field)
    rows = np.flatnonzero(changed != logged) if where == "gains" else \
        np.flatnonzero((changed != logged).any(axis=1))
    assert rows.tolist() == [1 if where == "gains" else tick], "the file was not altered"
    result = run_malc("replay", str(altered), "--verify")
    assert result.returncode == 1
    assert "verify: FAILED: trial 1 (trial-0001.mcap):" in result.stdout
    assert f"{field} at {where}" in result.stdout
    final = json_lines(run_malc("replay", str(altered), "--verify", "--json").stdout)[-1]
    assert final["mismatch"]["trial"] == 1 and final["mismatch"]["field"] == field
    assert final["mismatch"]["tick"] == (-1 if where == "gains" else tick)
    assert final["verified"] is False and final["exit_code"] == 1


def test_a_command_without_a_field_of_its_type_is_a_one_line_error_naming_it(run_dir, tmp_path):
    altered = tmp_path / run_dir.name
    altered.mkdir()
    for path in run_dir.iterdir():
        (altered / path.name).write_bytes(path.read_bytes())
    alter_command(run_dir / "trial-0001.mcap", altered / "trial-0001.mcap", tick=17,
                  field="qd_ref", remove=True)
    result = run_malc("replay", str(altered))
    assert result.returncode == 2, result.stdout + result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "trial-0001.mcap" in result.stderr
    assert "malc.JointCommand message without 'qd_ref'" in result.stderr


def test_a_summary_without_a_field_of_its_type_is_a_one_line_error_naming_it(run_dir, tmp_path):
    altered = tmp_path / run_dir.name
    altered.mkdir()
    for path in run_dir.iterdir():
        (altered / path.name).write_bytes(path.read_bytes())
    alter_command(run_dir / "trial-0001.mcap", altered / "trial-0001.mcap", tick=None,
                  field="max_error", remove=True, topic="/malc/trial")
    result = run_malc("replay", str(altered))
    assert result.returncode == 2, result.stdout + result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert "trial-0001.mcap: bad /malc/trial message" in result.stderr
    assert "malc.TrialSummary message without 'max_error'" in result.stderr


def test_drive_sim_reproduces_the_logged_lockstep_trajectory(run_dir):
    result = run_malc("replay", str(run_dir), "--drive", "sim", "--json", timeout=120)
    assert result.returncode == 0, result.stderr
    rows = json_lines(result.stdout)[:-1]
    for row in rows:
        # Same physics, same start state, same commands: the same motion to well under 1e-3 deg.
        assert max(row["drive_max_deviation_deg"]) < 1e-3


def test_plots_are_png_files_and_a_lockstep_run_has_no_lateness_plot(run_dir, tmp_path):
    result = run_malc("replay", str(run_dir), "--plots", str(tmp_path / "figs"))
    assert result.returncode == 0, result.stderr
    names = sorted(p.name for p in (tmp_path / "figs").iterdir())
    # The run is lockstep: its clock never waits, so a lateness histogram would show nothing.
    assert names == ["error_per_trial.png", "joint_paths.png", "torque.png",
                     "tracking_error.png"]
    for name in names:
        assert (tmp_path / "figs" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_verify_says_a_missing_middle_trial_instead_of_a_plan_that_differs(tmp_path):
    # Trial 2's plan was learned from trial 1: without trial 1 it cannot be recomputed, which
    # is not a mismatch of the logged plan. Three trials (a tolerance no run meets).
    config = tmp_path / "strict.toml"
    config.write_text("[learning]\ntolerance_deg = 1e-6\n")
    logs = tmp_path / "logs"
    done = run_malc("run", str(config), "--fast", "--trials", "3", "--logs", str(logs),
                    "--no-status", timeout=120)
    assert done.returncode == 0 and "done after 3 trials" in done.stderr, done.stderr
    (copy,) = logs.iterdir()
    (copy / "trial-0001.mcap").unlink()
    result = run_malc("replay", str(copy), "--verify")
    assert result.returncode == 2, result.stderr
    assert result.stderr == (f"malc: error: --verify: trial 1 missing (no readable trial file of "
                             f"it in {copy}): the trials from 2 on cannot be recomputed\n")
    assert "differs" not in result.stdout + result.stderr


def test_a_part_file_is_recovered_and_said_so(run_dir, tmp_path):
    data = (run_dir / "trial-0001.mcap").read_bytes()
    part = tmp_path / "trial-0001.mcap.part"
    part.write_bytes(data[: len(data) * 2 // 3])  # what a killed writer leaves: complete chunks
    result = run_malc("replay", str(part))
    assert result.returncode == 0, result.stderr
    assert "never finished" in result.stdout and "recovered" in result.stdout
    ticks = read_trial(part).record.ticks_done
    assert 0 < ticks < 1001


def test_bad_paths_are_one_line_errors_with_exit_2(run_dir, tmp_path):
    data = (run_dir / "trial-0000.mcap").read_bytes()
    truncated = tmp_path / "trial-0000.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    text = tmp_path / "readme.mcap"
    text.write_text("hello\n")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "run.json").write_bytes((run_dir / "run.json").read_bytes())
    for path in (truncated, text, empty, tmp_path / "missing", tmp_path):
        result = run_malc("replay", str(path))
        assert result.returncode == 2, (path, result.stdout, result.stderr)
        assert result.stderr.startswith("malc: error: ") and result.stderr.count("\n") == 1
        assert "Traceback" not in result.stderr


def process_state(pid: int) -> bytes:
    """The ``State:`` line of ``/proc/PID/status`` (empty once the process is gone)."""
    try:
        status = Path(f"/proc/{pid}/status").read_bytes()
    except (FileNotFoundError, ProcessLookupError):
        return b""
    return next((line for line in status.splitlines() if line.startswith(b"State:")), b"")


def test_sigkill_mid_trial_then_resume_converges_and_verifies(tmp_path):
    logs = tmp_path / "logs"
    # Real time (1 s trials), so the kill lands inside a trial's streaming; on a shared test
    # machine the loop may overrun, which must not abort this run before the kill.
    config = tmp_path / "patient.toml"
    config.write_text("[loop]\noverrun_budget = 1000000\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "runtime", "run", str(config), "--trials", "6", "--logs",
         str(logs), "--no-status", "--json"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    writer = None
    try:
        deadline = time.monotonic() + 240
        part = None
        while time.monotonic() < deadline and part is None:
            time.sleep(0.01)
            parts = list(logs.glob("*/trial-0001.mcap.part"))
            try:
                if parts and parts[0].stat().st_size > 20_000:
                    part = parts[0]
            except FileNotFoundError:  # trial 1 ended between the glob and the stat
                pass
        assert part is not None, "trial 1 never started streaming"
        # Killed at once: trial 1 is streaming (a real-time trial only lasts longer on a loaded
        # host). Its writer, the run's only child, outlives it to drain the shared record.
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        (writer,) = (int(pid) for pid in children
                     if b"_writer_process" in Path(f"/proc/{pid}/cmdline").read_bytes())
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.communicate()
    run_dir = part.parent
    deadline = time.monotonic() + 60
    while Path(f"/proc/{writer}").exists() and b"zombie" not in process_state(writer):
        assert time.monotonic() < deadline, "the writer process never finished the .part"
        time.sleep(0.02)

    replay = run_malc("replay", str(run_dir), "--verify", "--json")
    assert replay.returncode == 0, replay.stdout + replay.stderr
    final = json_lines(replay.stdout)[-1]
    assert final["recovered"] == [1] and final["verified_trials"] == [0, 1]

    resumed = run_malc("run", "--resume", str(run_dir), "--fast", "--no-status", "--json",
                       timeout=180)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert (run_dir / "trial-0001.interrupted.mcap").exists()
    assert not list(run_dir.glob("*.part"))
    verified = run_malc("replay", str(run_dir), "--verify", "--json")
    assert verified.returncode == 0, verified.stdout
    rows = json_lines(verified.stdout)
    assert rows[-2]["converged"] is True
    assert rows[-1]["verified_trials"] == [r["trial"] for r in rows[:-1]]
