"""The fault matrix: every way a run can be stopped, on the sim arm and on the emulated CAN motors.

Each case runs ``malc run`` in its own process through ``tests/helpers/fault_probe.py``, which
delivers the fault at a given phase and command count (real signals, a killed writer, a silenced
motor, a folder made read-only or removed) and measures, on the plant and not through malc, how fast
each joint moves when the driver lets it go. Every case asserts that speed (below ``REST``, or the
bound the stop logged), the exit code, and the reason in the output and in the run's log.

Runs are lockstep (``--fast``) unless the case is about time (the writer's health within the
250 ms flush bound), so the phases are hit at the same tick every time.
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import uuid
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import orjson
import pytest

from runtime.logs.reader import read_run, read_trial
from tests.helpers.malc import ROOT

PROBE = ROOT / "tests" / "helpers" / "fault_probe.py"
REST = 0.05  # rad/s: the arm is at rest when let go below this (the acceptance bound)
CAN = (resources.files("runtime.config") / "packaged" / "can-emulated.toml").read_text(
    encoding="utf-8")
DRIVERS = ("sim", "can")


def config_file(tmp_path: Path, driver: str, extra: str = "") -> Path:
    """The default sim run, or the packaged can-emulated run on a bus of its own."""
    if driver == "sim":
        text = ""
    else:
        text = CAN.replace('channel = "malc-can-emulated"', f'channel = "f-{uuid.uuid4().hex}"')
    path = tmp_path / f"{driver}-{uuid.uuid4().hex[:6]}.toml"
    path.write_text(text + "\n" + textwrap.dedent(extra), encoding="utf-8")
    return path


@dataclass
class Outcome:
    code: int
    lines: list[dict]
    stderr: str
    report: dict
    logs: Path

    @property
    def final(self) -> dict:
        return self.lines[-1]

    @property
    def run_dir(self) -> Path:
        (run_dir,) = [p for p in self.logs.iterdir() if p.is_dir()]
        return run_dir

    def run_json(self) -> dict:
        return orjson.loads((self.run_dir / "run.json").read_bytes())

    def released_speeds(self) -> list[float]:
        """The plant's joint speeds when the host let the motors go (rad/s)."""
        speeds: list[float] = []
        for entry in self.report["released"]:
            if entry.get("by", "host") != "host":
                continue
            value = entry["speed"]
            speeds.extend(value if isinstance(value, list) else [value])
        return speeds


def run_probe(tmp_path: Path, config: Path, *args: str, probe: dict | None = None,
              wrapper: tuple[str, ...] = (), logs: Path | None = None, fast: bool = True,
              timeout: float = 600, json: bool = True) -> Outcome:
    logs = logs or tmp_path / "logs"
    report = tmp_path / f"report-{uuid.uuid4().hex[:6]}.json"
    env = {**os.environ, "MALC_PROBE": orjson.dumps(probe or {}).decode()}
    done = subprocess.run(
        [*wrapper, sys.executable, str(PROBE), str(report), "run", str(config), "--no-status",
         *(["--json"] if json else []), "--logs", str(logs), *(["--fast"] if fast else []),
         *args],
        capture_output=True, text=True, timeout=timeout, env=env,
    )
    lines = [orjson.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    data = orjson.loads(report.read_bytes()) if report.exists() else {"released": []}
    return Outcome(done.returncode, lines, done.stderr, data, logs)


def assert_stopped(out: Outcome, code: int, reason: str, *, bound: float = REST) -> None:
    """Exit code, the reason in the final line (and on stderr for a fault), the arm let go slower
    than ``bound``, and the reason in run.json's stops or faults."""
    assert out.code == code, out.stderr
    assert "Traceback" not in out.stderr, out.stderr
    assert out.lines and out.final["exit_code"] == code
    assert reason in (out.final["reason"] or ""), out.final
    if code == 3:
        assert f"malc: aborted: {out.final['reason']}" in out.stderr
    speeds = out.released_speeds()
    assert speeds, "the driver was never disabled"
    assert max(speeds) < bound, (speeds, out.report["events"])
    document = out.run_json()
    logged = [s["why"] for s in document.get("stops", [])]
    logged += [f["reason"] for f in document.get("faults", [])]
    assert any(reason in text for text in logged), logged
    # The last stop before the motors were let go says how the arm was then.
    last = document["stops"][-1]
    assert last["phase"] == "end"
    assert last["at_rest"] or last["lost_joints"], last


# -- signals: one and two, in every phase -------------------------------------------------------

PHASES = {
    "reset": {"phase": "reset", "after": 200},  # the ruckig move back to the start
    "settle": {"phase": "settle", "after": 5},  # the hold at the start state
    "trial": {"phase": "trial", "after": 500},  # mid-trial, at the path's top speed
    "learning": {"phase": "learning", "after": 0},  # the update after trial 0
}


@pytest.mark.parametrize("signals", [1, 2])
@pytest.mark.parametrize("phase", list(PHASES))
@pytest.mark.parametrize("driver", DRIVERS)
def test_signals_in_every_phase_stop_the_arm_at_rest(tmp_path, driver, phase, signals):
    spec = {**PHASES[phase], "count": signals, "gap": 20}
    out = run_probe(tmp_path, config_file(tmp_path, driver), probe={"signals": spec})
    assert [e["phase"] for e in out.report["events"]][:1] == [phase]
    assert len([e for e in out.report["events"] if e["what"] == "signal"]) == signals
    assert_stopped(out, 130, "stopped by SIGINT")
    if phase == "trial":
        # The interrupted trial's file ends with how the arm was braked after its last tick.
        brake = read_trial(out.run_dir / "trial-0000.mcap").brake
        assert brake is not None and brake["at_rest"] and not brake["damped"]
        assert "stopped by SIGINT" in brake["why"]
        assert max(brake["speed_before"]) > 0.5 > REST > max(brake["speed_released"])


def test_a_third_signal_turns_the_brake_into_a_damped_stop(tmp_path):
    spec = {"phase": "trial", "after": 500, "count": 3, "gap": 20}
    out = run_probe(tmp_path, config_file(tmp_path, "sim"), probe={"signals": spec})
    assert out.code == 130, out.stderr
    stops = out.run_json()["stops"]
    assert stops[0]["damped"] and stops[0]["phase"] == "trial"
    # Damping alone lets a vertical arm sink, but it is let go at rest or at the logged bound.
    released = max(out.released_speeds())
    assert released < max(REST, max(stops[-1]["speed_released"]) + 0.01)
    assert "damped stop" in out.stderr


@pytest.mark.parametrize("signals", [1, 2, 3, 4])
def test_each_signal_is_acknowledged_and_the_stop_lines_agree(tmp_path, signals):
    """What a person pressing Ctrl-C reads: each signal acknowledged at once, and the trial's
    line and the run's last line saying how the arm really ended (never "braked to rest" for a
    stop that let the arm go moving)."""
    spec = {"phase": "trial", "after": 500, "count": signals, "gap": 20}
    out = run_probe(tmp_path, config_file(tmp_path, "sim"), probe={"signals": spec}, json=False)
    assert out.code == 130, out.stderr
    lines = out.stderr.splitlines()
    heard = [line for line in lines if line.startswith("malc: SIGINT: ")]
    expected = [
        "malc: SIGINT: stopping: the trial ends at the next tick and the arm is braked to rest "
        "(2 more signals: a damped stop instead)",
        "malc: SIGINT: counted (2): the brake goes on to rest",
        "malc: SIGINT: counted (3): immediate damped stop; the arm is no longer held against "
        "gravity",
        "malc: SIGINT: counted (4): the damped stop goes on, to rest or its time bound",
    ]
    assert heard == expected[:signals]
    stops = out.run_json()["stops"]
    trial_stop, last_stop = stops[0], stops[-1]
    (trial_line,) = [line for line in lines if line.startswith("trial   0")]
    (last_line,) = [line for line in lines if line.startswith("malc: stopped by SIGINT")]

    def outcome(stop: dict) -> str:
        kind = "damped" if stop["damped"] else "braked"
        if stop["at_rest"]:
            return f"{kind} to rest"
        return f"{kind}, released NOT at rest after {stop['duration_s']:.2f} s"

    assert trial_line.endswith(f": {outcome(trial_stop)}, not learned from"), trial_line
    assert re.fullmatch(rf"malc: stopped by SIGINT after 1 trial: the arm was "
                        rf"{re.escape(outcome(last_stop))}; logs in \S+", last_line), last_line
    assert trial_stop["damped"] == (signals >= 3)
    for stop in stops:
        if not stop["at_rest"]:
            assert "braked to rest" not in out.stderr.replace("is braked to rest (", "")


# -- driver faults on the CAN motors ------------------------------------------------------------

def test_watchdog_damps_the_silent_motor_and_brakes_the_others(tmp_path):
    probe = {"silence": {"phase": "trial", "after": 500, "motor": 2}}
    out = run_probe(tmp_path, config_file(tmp_path, "can"), probe=probe)
    assert_stopped(out, 3, ": 6 consecutive replies missed (watchdog")
    assert re.search(r"motor 2 on malc-emulator:\S+: 6 consecutive", out.final["reason"])
    first = out.run_json()["stops"][0]
    assert first["lost_joints"] == ["elbow"] and first["speed_released"][1] is None
    # The healthy shoulder braked to rest; the silent elbow was damped for the whole bound.
    assert first["speed_released"][0] < REST
    assert first["duration_s"] >= 3.0


def test_motor_error_brakes_the_healthy_motor(tmp_path):
    extra = """
    [driver.mit_can.faults]
    error_motor = 2
    error_code = 2
    error_after = 5300
    """
    out = run_probe(tmp_path, config_file(tmp_path, "can", extra))
    # The faulted controller let its own motor go at once (nothing can command it); the host
    # released the healthy shoulder, whose speed the stop logged, not at rest while the free
    # elbow swings on it.
    by_firmware = [e for e in out.report["released"] if e["by"] == "firmware fault"]
    assert [e["motor"] for e in by_firmware] == [2]
    stops = out.run_json()["stops"]
    bound = max(REST, stops[-1]["speed_released"][0] + 0.03)
    assert_stopped(out, 3, ": over-current", bound=bound)
    assert re.search(r"motor 2 on malc-emulator:\S+: over-current", out.final["reason"])
    assert stops[0]["lost_joints"] == ["elbow"]
    assert "over-current" in read_trial(out.run_dir / "trial-0000.mcap").brake["why"]


@pytest.mark.parametrize("driver", DRIVERS)
def test_end_of_run_at_the_trial_limit_brakes_before_disabling(tmp_path, driver):
    # Not converged by then (CAN needs 9 trials; the sim arm gets a tolerance it cannot meet):
    # the run ends at its limit, with the arm where trial 2 left it.
    extra = "[learning]\ntolerance_deg = 0.001\n" if driver == "sim" else ""
    out = run_probe(tmp_path, config_file(tmp_path, driver, extra), "--trials", "3")
    assert out.code == 0, out.stderr
    assert max(out.released_speeds()) < REST
    (stop,) = out.run_json()["stops"]
    assert stop["phase"] == "end" and stop["at_rest"] and stop["trial"] == 2
    if driver == "can":
        # The CAN arm is still swinging at the end of trial 2 (0.84 rad/s before this brake).
        assert max(stop["speed_before"]) > 0.5


# -- the log writer -----------------------------------------------------------------------------

@pytest.mark.parametrize("driver", DRIVERS)
def test_a_killed_writer_brakes_the_arm_and_exits_3(tmp_path, driver):
    probe = {"kill_writer": {"phase": "trial", "after": 300}}
    out = run_probe(tmp_path, config_file(tmp_path, driver), probe=probe)
    assert_stopped(out, 3, "log writer process died")
    trial = out.lines[0]
    assert trial["trial"] == 0 and trial["aborted"]  # the trial's summary is not lost
    assert trial["ticks"] < 1001  # stopped during the trial, not at its end
    assert out.run_json()["faults"][0]["phase"] == "trial"


REALTIME_SIM = """
[loop]
clock = "realtime"
overrun_budget = 100000
"""


@pytest.mark.parametrize("change", ["readonly", "remove"])
def test_a_folder_gone_read_only_or_removed_is_noticed_within_the_flush_bound(tmp_path, change):
    # Real time: the writer flushes every 0.2 s and checks its file and folder each time. The
    # run is unprivileged in a user namespace, so a read-only folder is read-only to it.
    if shutil.which("unshare") is None or subprocess.run(
            ["unshare", "--user", "true"], capture_output=True).returncode != 0:
        pytest.skip("no unprivileged user namespaces on this host")
    probe = {"folder": {"phase": "trial", "after": 200, "do": change}}
    out = run_probe(tmp_path, config_file(tmp_path, "sim", REALTIME_SIM), probe=probe,
                    wrapper=("unshare", "--user"), fast=False)
    why = "no longer writable" if change == "readonly" else "was deleted"
    assert out.code == 3, out.stderr
    assert "Traceback" not in out.stderr
    assert why in out.final["reason"] and f"malc: aborted: {out.final['reason']}" in out.stderr
    assert max(out.released_speeds()) < REST
    trial = out.lines[0]
    # Noticed during the trial: within 0.25 s of flushes and 50 ms polls after the change (at
    # 1 kHz a tick is a millisecond; twice that for a loaded machine).
    assert trial["aborted"] and 200 < trial["ticks"] < 200 + 600
    if change == "readonly":
        os.chmod(out.run_dir, 0o755)
        assert (out.run_dir / "trial-0000.mcap.part").stat().st_size > 0  # what was written


def _tmpfs_available() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=64k t /mnt"],
                           capture_output=True)
    return probe.returncode == 0


@pytest.mark.parametrize("driver", DRIVERS)
def test_a_full_disk_brakes_the_arm_exits_3_and_says_why(tmp_path, driver):
    if not _tmpfs_available():
        pytest.skip("cannot mount a small tmpfs here (needs user and mount namespaces)")
    disk = tmp_path / "disk"
    kept = tmp_path / "kept"
    disk.mkdir()
    kept.mkdir()
    # Real time on the sim arm, so that the disk fills while the trial runs; lockstep on CAN.
    extra = REALTIME_SIM if driver == "sim" else ""
    config = config_file(tmp_path, driver, extra)
    report = tmp_path / "report.json"
    fast = "--fast" if driver == "can" else ""
    script = (
        f"mount -t tmpfs -o size=160k tmpfs {disk} && "
        f"{sys.executable} {PROBE} {report} run {config} --no-status --json {fast} "
        f"--logs {disk}; "
        f"code=$?; cp -a {disk}/. {kept}/; exit $code"
    )
    done = subprocess.run(["unshare", "-rm", "sh", "-c", script], capture_output=True,
                          text=True, timeout=600, env={**os.environ, "MALC_PROBE": "{}"})
    lines = [orjson.loads(x) for x in done.stdout.splitlines() if x.startswith("{")]
    out = Outcome(done.returncode, lines, done.stderr, orjson.loads(report.read_bytes()), kept)
    assert out.code == 3, out.stderr
    assert "Traceback" not in out.stderr
    assert "No space left on device" in out.final["reason"]
    assert f"malc: aborted: {out.final['reason']}" in out.stderr
    assert max(out.released_speeds()) < REST
    # Trial 0's summary is printed although its file is cut. In real time the disk fills while
    # the trial runs, which it aborts; in lockstep the trial may be over before the writer fails.
    trial = out.lines[0]
    assert trial["trial"] == 0
    assert "No space left on device" in (trial["abort_reason"] or "No space left on device")
    assert trial["aborted"] or driver == "can"
    # What the disk took is still readable: the cut trial replays from its complete chunks.
    run = read_run(out.run_dir, allow_empty=True)
    assert [t.trial for t in run.trials] == [0] and run.trials[0].recovered


def new_parts(logs: Path, seen: set[int]) -> set[int]:
    """Inodes of trial 0's ``.part`` files not seen before (a resume renames the old one)."""
    found = set()
    for part in logs.glob("*/trial-0000.mcap.part"):
        try:
            found.add(part.stat().st_ino)
        except FileNotFoundError:
            pass
    return found - seen


def part_size(logs: Path, inodes: set[int]) -> int:
    """The size of trial 0's ``.part`` among ``inodes`` (0 once it is gone)."""
    for part in logs.glob("*/trial-0000.mcap.part"):
        try:
            info = part.stat()
        except FileNotFoundError:
            continue
        if info.st_ino in inodes:
            return info.st_size
    return 0


def test_a_trial_killed_twice_keeps_both_kills_and_resumes(tmp_path):
    """SIGKILL mid-trial, resume, SIGKILL in the same trial again, resume: both kills kept."""
    config = config_file(tmp_path, "sim", REALTIME_SIM)
    logs = tmp_path / "logs"
    seen: set[int] = set()  # inodes of the .part files killed so far
    for attempt in range(2):
        args = [str(config), "--logs", str(logs)] if attempt == 0 else [
            "--resume", str(next(logs.iterdir()))]
        process = subprocess.Popen([sys.executable, "-m", "runtime", "run", *args, "--no-status"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        try:
            # Wait for this process's own trial 0 (a resume first keeps the killed one's file).
            deadline = time.monotonic() + 60
            while not (parts := new_parts(logs, seen)):
                assert time.monotonic() < deadline and process.poll() is None
                time.sleep(0.05)
            seen.update(parts)
            # Killed as soon as trial 0 has rows on disk: inside it however slow the host is
            # (a real-time trial only gets longer on a loaded host).
            while part_size(logs, parts) < 20_000:
                assert time.monotonic() < deadline and process.poll() is None
                time.sleep(0.01)
            process.send_signal(signal.SIGKILL)
            process.wait(timeout=30)
        finally:
            if process.poll() is None:
                process.kill()
                process.wait()
    (run_dir,) = logs.iterdir()
    resumed = subprocess.run(
        [sys.executable, "-m", "runtime", "run", "--resume", str(run_dir), "--no-status",
         "--fast", "--trials", "1", "--json"], capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    names = sorted(p.name for p in run_dir.iterdir() if p.name.startswith("trial-"))
    assert names == ["trial-0000.interrupted-2.mcap", "trial-0000.interrupted.mcap",
                     "trial-0000.mcap"]
    run = read_run(run_dir)
    assert [t.trial for t in run.interrupted] == [0, 0]
    assert all(0 < t.record.ticks_done < 1001 for t in run.interrupted)


# -- the closing disable ------------------------------------------------------------------------


@pytest.mark.parametrize("driver", DRIVERS)
def test_a_fault_in_the_closing_disable_keeps_the_runs_result_and_exits_3(tmp_path, driver):
    """A good run whose motors fault while being disabled: exit 3 with the fault as the
    reason, the trials, the convergence and the summaries played kept in the final line."""
    why = "the motors did not acknowledge the disable"
    out = run_probe(tmp_path, config_file(tmp_path, driver), "--trials", "2",
                    probe={"disable_fault": why})
    assert out.code == 3, out.stderr
    assert "Traceback" not in out.stderr
    trials = [line for line in out.lines if "trial" in line]
    assert [t["trial"] for t in trials] == [0, 1]
    final = out.final
    assert final["exit_code"] == 3 and final["reason"] == why
    assert final["trials"] == 2
    assert final["converged"] == trials[-1]["converged"]
    assert f"malc: aborted: {why}" in out.stderr
    assert out.released_speeds() and max(out.released_speeds()) < REST


# -- driver faults on the emulated CiA 402 drives ------------------------------------------------

CIA402 = (resources.files("runtime.config") / "packaged" / "cia402-emulated.toml").read_text(
    encoding="utf-8")
# The enable's walk, the reset move and the settle take about 4,390 SYNCs of the packaged
# cia402-emulated run (lockstep, so the same every time): a fault after 4,900 lands in the middle
# of trial 0. If the sequencer's reset timing changes, the faults land elsewhere (the tests say).
MID_TRIAL = 4900


def cia402_config(tmp_path: Path, extra: str = "") -> Path:
    """The packaged cia402-emulated run on a bus of its own, with ``extra`` TOML appended."""
    text = CIA402.replace('channel = "malc-cia402-emulated"', f'channel = "f-{uuid.uuid4().hex}"')
    path = tmp_path / f"cia402-{uuid.uuid4().hex[:6]}.toml"
    path.write_text(text + "\n" + textwrap.dedent(extra), encoding="utf-8")
    return path


def assert_cia402_fault(out: Outcome, pattern: str, *, bound: float = REST) -> dict:
    """Exit 3 in trial 0, its reason (matching ``pattern``) in the final line, on stderr, in
    the trial's summary and log and in run.json; the drives the host let go slower than
    ``bound`` at the plant; the first stop's record. The record names node, joint and code."""
    assert_stopped(out, 3, "cia402-can: node 2 (joint elbow) on malc-emulator:", bound=bound)
    assert re.search(pattern, out.final["reason"]), out.final["reason"]
    (trial,) = [t for t in out.lines[:-1] if t["aborted"]]
    assert trial["trial"] == 0 and 0 < trial["ticks"] < 1001, trial  # mid-trial
    assert re.search(pattern, trial["abort_reason"]), trial["abort_reason"]
    assert re.search(pattern, read_trial(out.run_dir / "trial-0000.mcap").brake["why"])
    released = [e for e in out.report["released"] if e["by"] == "host"]
    assert {e["motor"] for e in released} >= {1}, released  # the healthy shoulder's drive
    return out.run_json()["stops"][0]


def test_cia402_emcy_mid_trial_brakes_the_healthy_drive(tmp_path):
    extra = f"""
    [driver.cia402_can.faults]
    error_node = 2
    error_code = 0x2310
    error_after = {MID_TRIAL}
    """
    out = run_probe(tmp_path, cia402_config(tmp_path, extra))
    # The faulted drive's own fault reaction holds its joint, then powers it off (FAULT);
    # the host brakes the shoulder, whose speed the stop logged, not at rest while the free
    # elbow swings on it.
    by_drive = [e for e in out.report["released"] if e["by"] == "drive fault"]
    assert [e["motor"] for e in by_drive] == [2]
    bound = max(REST, out.run_json()["stops"][-1]["speed_released"][0] + 0.03)
    first = assert_cia402_fault(
        out, r"EMCY 0x2310 \(continuous over-current\), error register 0x03 \(generic, "
             r"current\)$", bound=bound)
    assert first["lost_joints"] == ["elbow"]


def test_cia402_fault_bit_without_emcy_is_read_from_the_statusword(tmp_path):
    extra = f"""
    [driver.cia402_can.faults]
    error_node = 2
    error_code = 0x4310
    error_after = {MID_TRIAL}
    error_emcy = false
    """
    out = run_probe(tmp_path, cia402_config(tmp_path, extra))
    bound = max(REST, out.run_json()["stops"][-1]["speed_released"][0] + 0.03)
    first = assert_cia402_fault(
        out, r"FAULT REACTION ACTIVE \(statusword 0x023F\), error code 0x4310 \(excess "
             r"temperature of the drive\) in 0x603F \(error code\)$", bound=bound)
    assert first["lost_joints"] == ["elbow"]


def test_cia402_heartbeat_lost_quick_stops_that_drive_and_brakes_the_other(tmp_path):
    extra = f"""
    [driver.cia402_can.faults]
    heartbeat_node = 2
    heartbeat_after = {MID_TRIAL - 300}
    """
    out = run_probe(tmp_path, cia402_config(tmp_path, extra))
    # The drive still hears the bus: the driver's quick stop makes it hold its joint itself,
    # and both drives are let go at rest.
    first = assert_cia402_fault(out, r": heartbeat lost: none for \d+ ticks and \d+ ms "
                                     r"\(heartbeat_timeout_ms = 100\)$")
    assert first["lost_joints"] == ["elbow"]
    states = {e["motor"]: e["state"] for e in out.report["released"] if e["by"] == "host"}
    assert states == {1: "OPERATION ENABLED", 2: "QUICK STOP ACTIVE"}, states


def test_cia402_silent_drive_trips_the_tpdo_watchdog(tmp_path):
    extra = f"""
    [driver.cia402_can.faults]
    silent_node = 2
    silent_after = {MID_TRIAL}
    """
    out = run_probe(tmp_path, cia402_config(tmp_path, extra))
    # Deaf and mute, the drive stops itself as it would on losing its master (its own quick
    # stop); the host brakes the shoulder and lets it go at rest.
    first = assert_cia402_fault(out, r": 6 consecutive SYNCs without its TPDOs \(watchdog, "
                                     r"max_missed = 5\)$")
    assert first["lost_joints"] == ["elbow"]
