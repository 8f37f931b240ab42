"""The fault matrix: every way a run can be stopped, on the sim arm, the emulated CAN motors and
the emulated CiA 402 drives, observed at the plant.

Each case is a whole ``malc run`` through ``tests/helpers/fault_probe.py``, which delivers the
fault at a given phase, trial and command count (real signals, a motor's firmware error or
silence, a killed writer, a folder made read-only or removed) and watches the plant itself, not
malc: the PyBullet arm's joint speeds at every step, when each fault came, and when the driver
let the motors go. Every case asserts what the plant did against what malc recorded: released at
rest within the driver's resolution (the rest speed plus one count of its velocity reading), or
the run says it was not (exit 3, "released NOT at rest" and each joint's speed in its reason),
and the record's speeds at release within one protocol count of the plant's (exact on the sim).

The cases that need nothing but a process of their own are played in two batches side by side
(the probe's ``--batch``: one interpreter start-up for many runs), once per test session, for
the tests selected: a case's run is observed by every test that names it. A run with two
signals also observes the one-signal stop (the first signal stops the run, the second is counted
during the brake), so one signal has a case of its own only mid-trial, where its file is read.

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
import threading
import time
import uuid
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import orjson
import pytest

from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.logs.reader import read_run, read_trial
from tests.helpers.malc import ROOT

PROBE = ROOT / "tests" / "helpers" / "fault_probe.py"
REST = 0.05  # rad/s: a release at rest, as the plant shows it, is slower than this
WEIGHT_MISSED = 0.1  # rad/s: how much faster a damped stop may let the arm go than at its start
PACKAGED = resources.files("runtime.config") / "packaged"
TEXTS = {name: (PACKAGED / f"{config}.toml").read_text(encoding="utf-8") for name, config in (
    ("can", "can-emulated"), ("cia402", "cia402-emulated"))}
CHANNELS = {"can": 'channel = "malc-can-emulated"', "cia402": 'channel = "malc-cia402-emulated"'}
DRIVERS = ("sim", "can")


def config_file(tmp_path: Path, driver: str, extra: str = "") -> Path:
    """The default sim run, or the packaged can-emulated or cia402-emulated run on a bus of its
    own, with ``extra`` TOML appended."""
    text = "" if driver == "sim" else TEXTS[driver].replace(
        CHANNELS[driver], f'channel = "f-{uuid.uuid4().hex}"')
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
    config: Path | None = None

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
        """The plant's joint speeds when the host let the motors go (rad/s), of the motors the
        host still drove."""
        speeds: list[float] = []
        for entry in self.report["released"]:
            if entry.get("by", "host") != "host":
                continue
            value = entry["speed"]
            speeds.extend(value if isinstance(value, list) else [value])
        return speeds

    def plant_at_release(self) -> list[float]:
        """Every joint's speed at the plant when the driver began to let the arm go (rad/s)."""
        release = self.report["plant"]["at_release"]
        assert release is not None, "the driver was never disabled"
        return release["speed"]

    def plant_read_at_release(self, j: int, count: float) -> tuple[float, float]:
        """The speeds of joint ``j`` a reading at the release can show (rad/s): the plant's then
        or one control period before (a driver's last reading is of the state before its last
        command's step; a CiA 402 drive's TPDO is one SYNC old), widened by one ``count`` of
        the reading."""
        release = self.report["plant"]["at_release"]
        speeds = [release["speed"][j]]
        if release.get("speed_step_before") is not None:
            speeds.append(release["speed_step_before"][j])
        return min(speeds) - count - 1e-9, max(speeds) + count + 1e-9

    def events(self, what: str) -> list[dict]:
        return [e for e in self.report["events"] if e["what"] == what]


def _outcome(code: int, stdout: str, stderr: str, report: Path, logs: Path,
             config: Path | None = None) -> Outcome:
    lines = [orjson.loads(line) for line in stdout.splitlines() if line.startswith("{")]
    data = orjson.loads(report.read_bytes()) if report.exists() else {
        "released": [], "events": [], "plant": {"at_release": None}}
    return Outcome(code, lines, stderr, data, logs, config)


def run_probe(tmp_path: Path, config: Path, *args: str, probe: dict | None = None,
              wrapper: tuple[str, ...] = (), logs: Path | None = None, fast: bool = True,
              timeout: float = 600, json: bool = True) -> Outcome:
    """One case in a process of its own (for the cases that need one: a wrapper, real time;
    ``json``: with ``--json``)."""
    logs = logs or tmp_path / "logs"
    report = tmp_path / f"report-{uuid.uuid4().hex[:6]}.json"
    env = {**os.environ, "MALC_PROBE": orjson.dumps(probe or {}).decode()}
    done = subprocess.run(
        [*wrapper, sys.executable, str(PROBE), str(report), "run", str(config), "--no-status",
         *(["--json"] if json else []), "--logs", str(logs), *(["--fast"] if fast else []),
         *args],
        capture_output=True, text=True, timeout=timeout, env=env,
    )
    return _outcome(done.returncode, done.stdout, done.stderr, report, logs, config)


# -- the cases ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    """A run of the matrix: its driver (``sim``, ``can`` (mit-can), ``cia402``), the probe's
    plan, the run's extra arguments and config TOML."""

    name: str
    driver: str
    plan: dict = field(default_factory=dict, hash=False)
    args: tuple[str, ...] = ()
    extra: str = ""


PHASES = {
    "reset": {"phase": "reset", "after": 200},  # the ruckig move back to the start
    "settle": {"phase": "settle", "after": 5},  # the hold at the start state
    "trial": {"phase": "trial", "after": 500},  # mid-trial, at the path's top speed
    "learning": {"phase": "learning", "after": 0},  # the update after trial 0
    "end": {"phase": "end", "after": 20},  # in the run's last stop, after its trial limit
}
# The end of a run: after its trial limit (the CAN arm still swings at the end of trial 2).
END_TRIALS = {"sim": ("--trials", "1"), "can": ("--trials", "3")}


def _signal_case(driver: str, phase: str, count: int) -> Case:
    spec = {**PHASES[phase], "count": count, "gap": 20}
    args = END_TRIALS[driver] if phase == "end" else ()
    return Case(f"signals{count}-{driver}-{phase}", driver, {"signals": spec}, args)


SIGNAL_CASES = [_signal_case(d, p, c) for d in DRIVERS for p in PHASES for c in (2, 3)]
ONE_SIGNAL = [_signal_case(d, "trial", 1) for d in DRIVERS]


def _error(phase: str, trial: int, after: int, motor: int, code: int) -> dict:
    return {"error": {"phase": phase, "trial": trial, "after": after, "motor": motor,
                      "code": code}}


def _silence(phase: str, trial: int, after: int, motor: int = 2) -> dict:
    return {"silence": {"phase": phase, "trial": trial, "after": after, "motor": motor}}


# The emulated MIT motors' faults (drivers.can.emulator.motors): a firmware error code (the
# controller lets its motor go and ignores commands; its replies still carry its state), a
# silent motor, and replies dropped, corrupted or late, in every phase they can meet.
MOTOR_CASES = [
    Case("overcurrent-shoulder-reset", "can", _error("reset", 1, 200, 1, 2)),
    Case("overcurrent-shoulder-settle", "can", _error("settle", 1, 5, 1, 2)),
    # Issue 26's case: over-current on the shoulder at tick 500 of trial 2, the arm at speed.
    Case("overcurrent-shoulder-trial", "can", _error("trial", 2, 500, 1, 2)),
    Case("encoder-shoulder-trial", "can", _error("trial", 2, 500, 1, 5)),
    Case("overcurrent-elbow-trial", "can", _error("trial", 0, 500, 2, 2)),
    Case("overcurrent-shoulder-end", "can", _error("end", 0, 20, 1, 2), ("--trials", "1")),
    Case("silent-elbow-reset", "can", _silence("reset", 0, 200)),
    Case("silent-elbow-trial", "can", _silence("trial", 0, 500)),
    Case("silent-elbow-end", "can", _silence("end", 0, 20), ("--trials", "1")),
    Case("dropped-replies", "can", extra="[driver.mit_can.faults]\ndrop = 0.3\nseed = 3\n"),
    Case("corrupt-replies", "can", extra="[driver.mit_can.faults]\ncorrupt = 0.3\nseed = 3\n"),
    Case("late-replies", "can", extra="[driver.mit_can.faults]\ndelay = 0.3\nseed = 3\n"),
]

# The enable's walk, the reset move and the settle take about 4,390 SYNCs of the packaged
# cia402-emulated run (lockstep, so the same every time): a fault after 4,900 lands in the middle
# of trial 0. If the sequencer's reset timing changes, the faults land elsewhere (the tests say).
MID_TRIAL = 4900
CIA402_CASES = [
    Case("cia402-emcy", "cia402", extra=f"""
    [driver.cia402_can.faults]
    error_node = 2
    error_code = 0x2310
    error_after = {MID_TRIAL}
    """),
    Case("cia402-statusword", "cia402", extra=f"""
    [driver.cia402_can.faults]
    error_node = 2
    error_code = 0x4310
    error_after = {MID_TRIAL}
    error_emcy = false
    """),
    Case("cia402-heartbeat", "cia402", extra=f"""
    [driver.cia402_can.faults]
    heartbeat_node = 2
    heartbeat_after = {MID_TRIAL - 300}
    """),
    Case("cia402-silent", "cia402", extra=f"""
    [driver.cia402_can.faults]
    silent_node = 2
    silent_after = {MID_TRIAL}
    """),
    Case("cia402-emcy-reset", "cia402", _error("reset", 0, 200, 2, 0x2310)),
]

OTHER_CASES = [
    *(Case(f"killed-writer-{d}", d, {"kill_writer": {"phase": "trial", "after": 300}})
      for d in DRIVERS),
    *(Case(f"disable-fault-{d}", d, {"disable_fault": "the motors did not acknowledge the "
                                                      "disable"}, ("--trials", "2"))
      for d in DRIVERS),
]
ALL_CASES = {c.name: c for c in [*SIGNAL_CASES, *ONE_SIGNAL, *MOTOR_CASES, *CIA402_CASES,
                                 *OTHER_CASES]}


class Matrix:
    """The outcomes of the cases the selected tests name, played on first use."""

    def __init__(self, folder: Path, wanted: list[str]) -> None:
        self.folder = folder
        self.wanted = [name for name in ALL_CASES if name in set(wanted)]
        self.outcomes: dict[str, Outcome] = {}
        self._played = False

    def __getitem__(self, name: str) -> Outcome:
        if not self._played:
            self._play()
        return self.outcomes[name]

    def _play(self) -> None:
        self._played = True
        specs: list[dict] = []
        where: dict[str, tuple[Path, Path, Path, Path, Path]] = {}
        for name in self.wanted:
            case = ALL_CASES[name]
            home = self.folder / name
            home.mkdir()
            config = config_file(home, case.driver, case.extra)
            files = (home / "report.json", home / "stdout", home / "stderr", home / "logs",
                     config)
            where[name] = files
            specs.append({
                "report": str(files[0]), "stdout": str(files[1]), "stderr": str(files[2]),
                "plan": case.plan, "argv": ["run", str(config), "--no-status", "--json",
                                            "--logs", str(files[3]), "--fast", *case.args]})
        # Two batches side by side (the hosts these run on have two cores), alternating so
        # each gets its share of the slow CAN cases.
        batches = [specs[0::2], specs[1::2]]
        threads = [threading.Thread(target=self._batch, args=(k, batch))
                   for k, batch in enumerate(batches) if batch]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        for name, (report, stdout, stderr, logs, config) in where.items():
            data = orjson.loads(report.read_bytes()) if report.exists() else {}
            code = data.get("exit_code")
            self.outcomes[name] = _outcome(
                code if isinstance(code, int) else -1,
                stdout.read_text() if stdout.exists() else "",
                stderr.read_text() if stderr.exists() else "", report, logs, config)

    def _batch(self, k: int, specs: list[dict]) -> None:
        path = self.folder / f"batch-{k}.json"
        path.write_bytes(orjson.dumps(specs))
        subprocess.run([sys.executable, str(PROBE), "--batch", str(path)], timeout=3600,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def matrix(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Matrix:
    wanted = []
    for item in request.session.items:
        callspec = getattr(item, "callspec", None)
        if item.module is request.module and callspec is not None and "case" in callspec.params:
            wanted.append(callspec.params["case"])
    return Matrix(tmp_path_factory.mktemp("fault-matrix"), wanted)


# -- what every case must show -------------------------------------------------------------------

def counts_of(out: Outcome) -> list[float]:
    """One count of each joint's velocity reading (rad/s), as the run's driver says (0 on the
    simulated arm, whose readings are exact)."""
    assert out.config is not None
    caps = build_driver(load_config(str(out.config))).capabilities()
    return [caps.velocity_step(j) for j in range(len(caps.carrier))]


def assert_release_observed(out: Outcome, *, codes: tuple[int, ...]) -> dict:
    """The observation every case is judged by (module docstring); the run's last stop.

    ``codes``: the exit codes the case may end with when the arm was let go at rest."""
    assert "Traceback" not in out.stderr, out.stderr
    assert out.lines and out.final["exit_code"] == out.code, (out.code, out.stderr)
    plant = out.plant_at_release()
    release = out.final["release"]
    last = out.run_json()["stops"][-1]
    assert last["phase"] == "end"
    assert release["speed"] == last["speed_released"]
    assert release["at_rest"] == last["at_rest"]
    counts = counts_of(out)
    for j, recorded in enumerate(last["speed_released"]):
        if recorded is None:
            assert last["joints"][j] in last["unmeasured_joints"]
            continue
        # The record is the driver's last reading: the plant's speed within one count.
        low, high = out.plant_read_at_release(j, counts[j])
        assert low <= recorded <= high, (j, recorded, out.report["plant"]["at_release"], counts)
    if last["at_rest"]:
        assert out.code in codes, out.stderr
        assert not last["unmeasured_joints"]
        for j, speed in enumerate(plant):
            assert speed <= last["rest_velocity"][j] + counts[j] + 1e-9, (plant, last)
        assert max(plant) < REST
    else:
        assert out.code == 3, out.stderr
        reason = out.final["reason"]
        assert "released NOT at rest" in reason
        assert f"malc: aborted: {reason}" in out.stderr
        for j, name in enumerate(last["joints"]):
            speed = last["speed_released"][j]
            if speed is not None and speed > last["rest_velocity"][j]:
                assert f"{name} {speed:.3g} rad/s" in reason, (name, reason)
            if speed is None:
                assert f"{name} not measured" in reason
    return last


def assert_reason_logged(out: Outcome, reason: str) -> None:
    assert reason in (out.final["reason"] or ""), out.final
    document = out.run_json()
    logged = [s["why"] for s in document.get("stops", [])]
    logged += [f["reason"] for f in document.get("faults", [])]
    assert any(reason in text for text in logged), logged


# -- signals: two and three, in every phase; one mid-trial ----------------------------------------

@pytest.mark.parametrize("case", [c.name for c in SIGNAL_CASES + ONE_SIGNAL])
def test_signals_in_every_phase_stop_the_arm_at_rest(matrix, case):
    out = matrix[case]
    spec = ALL_CASES[case].plan["signals"]
    sent = out.events("signal")
    assert len(sent) == spec["count"] and sent[0]["phase"] == spec["phase"], out.report["events"]
    # At the end of a run its result is decided: the signals are counted, the stop goes on.
    codes = (0,) if spec["phase"] == "end" else (130,)
    last = assert_release_observed(out, codes=codes)
    if spec["phase"] != "end":
        assert_reason_logged(out, "stopped by SIGINT")
    assert last["at_rest"], (last, out.stderr)
    stops = out.run_json()["stops"]
    if spec["count"] == 3:
        # The third signal turns the stop in progress into a damped stop, which holds the
        # arm's weight (without it the vertical arm fell at 2.7-2.9 rad/s): the plant moves no
        # faster after it than at the signal, but for what the weight taken from the motors'
        # torque misses (its motion is subtracted with Table I's model, lighter than the arm)
        # until the drift integrator has it.
        third = out.report["plant"]["at_event"][2]
        assert max(third["max_after"]) <= max(third["speed"]) + WEIGHT_MISSED, third
        assert any(s["damped"] for s in stops)
        assert "damped stop" in out.stderr
    else:
        assert not any(s["damped"] for s in stops)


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
        "malc: SIGINT: counted (3): immediate damped stop, holding the arm's weight without "
        "stiffness",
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


@pytest.mark.parametrize("case", [c.name for c in ONE_SIGNAL])
def test_a_stopped_trials_file_holds_its_stop_through_to_the_release(matrix, case):
    """Read with the mcap library's own reader, not malc's: after the trial's ticks, the stop's
    on the same channels, marked on /malc/phase, through to the last tick before the release,
    whose /joint_states sample is the arm at rest as the plant was let go."""
    from mcap.reader import make_reader

    out = matrix[case]
    path = out.run_dir / "trial-0000.mcap"
    joint_states, phases = [], []
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            if channel.topic == "/joint_states":
                joint_states.append(orjson.loads(message.data))
            elif channel.topic == "/malc/phase":
                phases.append(orjson.loads(message.data))
    summary = out.lines[0]
    trial_ticks = summary["ticks"]
    brake = read_trial(path).brake
    release = read_trial(path).release
    assert [(p["tick"], p["phase"], p["stop"]) for p in phases][:2] == [
        (0, "trial", None), (trial_ticks, "brake", "trial")]
    assert phases[-1]["stop"] == "end" and {p["phase"] for p in phases} <= {
        "trial", "brake", "hold"}
    assert len(joint_states) == trial_ticks + brake["ticks"] + release["ticks"]
    velocity = [[j["velocity"] for j in m["joints"]] for m in joint_states]
    # The brake begins at the stop's first tick, as fast as the arm went.
    assert max(abs(v) for v in velocity[trial_ticks]) > 0.5
    counts = counts_of(out)
    for j, speed in enumerate(velocity[-1]):
        low, high = out.plant_read_at_release(j, counts[j])
        assert low <= abs(speed) <= high, (j, speed, out.report["plant"]["at_release"])
        assert abs(speed) <= release["rest_velocity"][j]
    # malc's reader keeps the trial's ticks apart from the stop's: learning sees the trial only.
    log = read_trial(path)
    assert log.record.ticks_done == trial_ticks
    assert log.stop is not None and log.stop.ticks == brake["ticks"] + release["ticks"]
    assert log.stop.first_tick == trial_ticks
    assert brake["at_rest"] and not brake["damped"] and "stopped by SIGINT" in brake["why"]
    assert max(brake["speed_before"]) > 0.5 > REST > max(brake["speed_released"])


# -- the motors' own faults -----------------------------------------------------------------------

@pytest.mark.parametrize("case", [c.name for c in MOTOR_CASES + CIA402_CASES])
def test_a_motor_fault_stops_the_arm_and_says_how_it_was_let_go(matrix, case):
    out = matrix[case]
    assert out.code == 3, out.stderr
    reason = out.final["reason"]
    if case.endswith("-replies") and out.final["release"] is None:
        # Replies lost or corrupted from the first frame: the enable's handshake already fails,
        # before any motor is commanded; said so. The motors that had entered motor mode are
        # let go within the enable's milliseconds, the arm only beginning to sag.
        assert "does not answer" in reason and out.final["trials"] == 0, reason
        assert f"malc: aborted: {reason}" in out.stderr and "Traceback" not in out.stderr
        assert max(out.released_speeds(), default=0.0) < 2 * REST
        return
    last = assert_release_observed(out, codes=(3,))
    assert f"malc: aborted: {reason}" in out.stderr
    first = out.run_json()["stops"][0]
    if "silent" in case:
        # A silent motor is lost and not measured: its speed is unknown, said, never guessed.
        assert first["lost_joints"] == first["unmeasured_joints"] == ["elbow"]
        assert first["speed_released"][1] is None and not last["at_rest"]
        assert re.search(r"(watchdog|without its TPDOs)", reason), reason
    elif case.startswith(("overcurrent", "encoder", "cia402-emcy", "cia402-statusword",
                          "cia402-heartbeat")):
        joint = "shoulder" if "shoulder" in case else "elbow"
        assert first["lost_joints"] == [joint] and first["unmeasured_joints"] == []
        j = first["joints"].index(joint)
        # A lost joint still answering is measured: its speed at release recorded, not null.
        assert first["speed_released"][j] is not None and last["speed_released"][j] is not None
    else:
        # Replies dropped, corrupted or late: the state was stale on too many ticks; a motor
        # whose replies were missing then is lost and not measured, the others are braked.
        assert "missed their deadline" in reason
        assert set(first["lost_joints"]) >= set(first["unmeasured_joints"])


@pytest.mark.parametrize("case", ["overcurrent-shoulder-trial", "encoder-shoulder-trial"])
def test_a_shoulder_its_controller_let_go_mid_trial_is_measured_to_the_release(matrix, case):
    # Issue 26: the controller in error ignores commands and the shoulder swings free on the
    # vertical arm; the motor still answers with its state, so the run records and says how
    # fast the shoulder was moving when the motors were let go, within a count of the plant.
    out = matrix[case]
    code = {"overcurrent": "over-current", "encoder": "encoder"}[case.split("-")[0]]
    assert re.search(rf"tick \d+: mit-can: motor 1 on \S+: {code}", out.final["reason"])
    assert max(out.report["plant"]["max_after"]) > 3.0  # it swung, commands or not
    last = out.run_json()["stops"][-1]
    shoulder = last["speed_released"][0]
    low, high = out.plant_read_at_release(0, counts_of(out)[0])
    assert shoulder is not None and low <= shoulder <= high, (shoulder, low, high)
    if not last["at_rest"]:
        assert f"shoulder {shoulder:.3g} rad/s" in out.final["reason"]
    described = [line for line in out.stderr.splitlines() if line.startswith("malc: brake (")]
    assert described and all("shoulder (measured, damped)" in line for line in described)
    # Its controller let it go at once (by its firmware), whatever the host sent.
    by_firmware = [e for e in out.report["released"] if e["by"] == "firmware fault"]
    assert [e["motor"] for e in by_firmware] == [1]


# -- the log writer -------------------------------------------------------------------------------

@pytest.mark.parametrize("case", [f"killed-writer-{d}" for d in DRIVERS])
def test_a_killed_writer_brakes_the_arm_and_exits_3(matrix, case):
    out = matrix[case]
    assert out.code == 3, out.stderr
    assert_reason_logged(out, "log writer process died")
    assert_release_observed(out, codes=(3,))
    assert f"malc: aborted: {out.final['reason']}" in out.stderr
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
    out = _outcome(done.returncode, done.stdout, done.stderr, report, kept, config)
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
    # Said with what could not be recorded, never an empty detail.
    for line in out.stderr.splitlines():
        if "cannot record the" in line:
            assert not line.rstrip().endswith(":"), line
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


# -- the closing disable --------------------------------------------------------------------------

@pytest.mark.parametrize("case", [f"disable-fault-{d}" for d in DRIVERS])
def test_a_fault_in_the_closing_disable_keeps_the_runs_result_and_exits_3(matrix, case):
    """A good run whose motors fault while being disabled: exit 3 with the fault as the
    reason, the trials, the convergence and the summaries played kept in the final line."""
    why = "the motors did not acknowledge the disable"
    out = matrix[case]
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
    assert final["release"]["at_rest"]

