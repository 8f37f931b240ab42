"""``malc run``: learn the task on an arm, trial after trial.

Everything that can be wrong with the input (config, task limits, log folder, status session)
is found before the driver is opened; from then on every path out brakes the arm to rest (the
sequencer's last stop), closes the driver and finishes the logs. A fault after the arm has moved
(a dead log writer, a full disk, a hardware fault) is exit 3: its reason is printed first, before
anything else can fail, and the final ``--json`` line is printed on every path.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import textwrap
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np
import orjson

from drivers import get_driver
from drivers.base import DriverState
from runtime.cli import EXIT_CODES, take_signals
from runtime.config import RunConfig, load_config, packaged_configs
from runtime.control.cycle import Cycle, TaskRun
from runtime.control.hardware import check_lockstep_buses
from runtime.control.loop import (
    ESCALATE_AT_SIGNALS,
    LockstepClock,
    Loop,
    RealTimeClock,
    StopFlag,
)
from runtime.control.preflight import TaskRefused, preflight
from runtime.control.sequencer import RunResult, Sequencer, trial_metadata
from runtime.errors import (
    EXIT_INTERRUPTED,
    EXIT_SAFETY,
    BadInput,
    DriverFault,
    LogFileError,
    MalcError,
)
from runtime.learning.guard import Decision
from runtime.logs.folder import RunFolderLock
from runtime.trial import ABSENT, Brake, TrialSummary

if TYPE_CHECKING:
    from drivers.base import Driver
    from runtime.logs.plans import CarriedPlan
    from runtime.logs.reader import RunLog, TrialLog
    from runtime.trial import DesiredPath


DESCRIPTION = """\
Learn the task on an arm: reset, settle, play a trial, learn, repeat until the
max tracking error is within learning.tolerance_deg on every joint.
"""


RUN_EPILOG = """\
CONFIG is a TOML file or a packaged config: {packaged}.
Progress goes to stderr: a header line (arm, joints, driver, clock, log folder),
then a line per trial with the max tracking error per joint in degrees. With --json,
stdout carries one JSON object per trial (the malc.TrialSummary fields: errors in
rad, times in ns) and a last one for the run.

examples:
  malc run                               the default arm in real time at 1 kHz
  malc run --fast --no-status            lockstep (deterministic), no Zenoh status
  malc run paper-example-2 --fast        the paper's own setting: 18 trials (17 updates)
  malc run my-arm.toml --forever --json  a daemon: keep learning until SIGTERM
  malc run --resume logs/<run_id>        continue a stopped or killed run
  malc run my-arm.toml --plans-from logs start from what the newest run learned

""" + EXIT_CODES


def _epilog() -> str:
    """``malc run --help``'s epilog, naming every packaged config that describes an arm (the
    package's own list: ``paper-example-1`` is a linear plant, for ``malc check``)."""
    names = [name for name in packaged_configs() if name != "paper-example-1"]
    listed = textwrap.fill(", ".join(names), width=80, break_on_hyphens=False,
                           initial_indent=" " * len("CONFIG is a TOML file or a packaged config: "))
    return RUN_EPILOG.format(packaged=listed.strip())


EPILOG = _epilog()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc run``'s arguments."""
    parser.add_argument("config", nargs="?", metavar="CONFIG",
                        help="TOML file or packaged config name (default: default)")
    parser.add_argument("--driver",
                        help="driver: sim, mit-can, or a plug-in's (overrides driver.name)")
    parser.add_argument("--fast", action="store_true",
                        help="lockstep clock: no waiting, deterministic (loop.clock = lockstep)")
    parser.add_argument("--trials", type=int, metavar="N",
                        help="stop after N trials (of each task, in a cycle of tasks), exit 0 "
                        "(default: learning.max_trials, exit 1)")
    parser.add_argument("--logs", metavar="DIR", help="folder for run logs (default: logs/)")
    parser.add_argument("--resume", metavar="RUN_DIR",
                        help="continue a logged run from its last complete trial")
    parser.add_argument("--forever", action="store_true",
                        help="keep learning after convergence, until a signal or --trials")
    parser.add_argument("--plans-from", metavar="RUN",
                        help="start each task from the best plan of an earlier run of the same "
                        "arm and task: a run folder, or a folder of runs (its newest with every "
                        "task); overrides learning.plans_from")
    parser.add_argument("--no-status", action="store_true",
                        help="no Zenoh status (frees the status port, tcp/127.0.0.1:7447)")
    parser.add_argument("--foxglove", nargs="?", const="", metavar="[HOST:]PORT",
                        help="live view for the Foxglove app (default 127.0.0.1:8765); write "
                        "--foxglove=PORT, or put CONFIG first")
    parser.add_argument("--gui", action="store_true", help="open the PyBullet window (sim driver)")
    parser.add_argument("--interface", metavar="NAME",
                        help="mit-can, cia402-can: python-can interface, e.g. socketcan, or "
                        "malc-local for malc emulate's motors (overrides the driver's interface "
                        "and sets emulator = false; unset: python-can's own configuration)")
    parser.add_argument("--channel", metavar="NAME",
                        help="mit-can: python-can channel, e.g. can0 (driver.mit_can.channel; "
                        "one bus only)")
    parser.add_argument("--bitrate", type=int, metavar="BIT/S",
                        help="mit-can: bus bit rate (driver.mit_can.bitrate)")
    parser.add_argument("--json", action="store_true",
                        help="JSON lines on stdout: one per trial, a last one for the run")


def configure(args: argparse.Namespace) -> RunConfig:
    """The run's configuration: the file or packaged name, then the command line's overrides."""
    config = load_config(args.config)
    changes: dict[str, object] = {}
    if args.driver:
        get_driver(args.driver)  # an unknown driver is bad input before anything else
        changes["driver.name"] = args.driver
    if args.fast:
        changes["loop.clock"] = "lockstep"
    if args.logs:
        changes["logs.dir"] = args.logs
    if args.no_status:
        changes["status.enabled"] = False
    config = config.replace(**changes) if changes else config
    return with_bus_flags(config, args)


def with_bus_flags(config: RunConfig, args: argparse.Namespace) -> RunConfig:
    """``--interface``, ``--channel``, ``--bitrate`` over ``[driver.mit_can]`` or
    ``[driver.cia402_can]`` (also on a resumed run: the arm may be on another adapter now).
    ``--interface`` names the bus to drive, so the in-process emulator is off (``emulator =
    false``) unless it is ``malc-emulator``, the emulator's own."""
    bus = {key: value for key in ("interface", "channel", "bitrate")
           if (value := getattr(args, key, None)) is not None}
    if not bus:
        return config
    if config.driver.name == "cia402-can":
        return cia402_bus_flags(config, bus)
    if config.driver.name != "mit-can":
        flags = ", ".join(f"--{key}" for key in bus)
        raise BadInput(f"{flags}: only for the mit-can driver (driver.name is "
                       f"{config.driver.name!r})")
    import dataclasses

    from drivers.can.driver import with_bus_override

    mc = with_bus_override(config.driver.settings, **bus)  # several buses: see its docstring
    emulated = {} if bus.get("interface", "malc-emulator") == "malc-emulator" else {
        "driver.mit_can.emulator": False}
    if not mc.buses:
        return config.replace(**{f"driver.mit_can.{key}": value for key, value in bus.items()},
                              **emulated)
    return config.replace(**{"driver.mit_can.buses": [dataclasses.asdict(b) for b in mc.buses]},
                          **emulated)


def cia402_bus_flags(config: RunConfig, bus: dict[str, Any]) -> RunConfig:
    """The bus flags over ``[driver.cia402_can]``, as mit-can's: on its one bus, or with several
    ``--interface`` and ``--bitrate`` on every bus and ``--channel`` refused."""
    import dataclasses

    settings = config.driver.settings
    emulated = {} if bus.get("interface", "malc-emulator") == "malc-emulator" else {
        "driver.cia402_can.emulator": False}
    if not settings.buses:
        return config.replace(**{f"driver.cia402_can.{key}": value for key, value in bus.items()},
                              **emulated)
    if "channel" in bus:
        raise BadInput(f"--channel: the config has {len(settings.buses)} buses "
                       "([[driver.cia402_can.buses]]); name each bus's channel there")
    return config.replace(**{"driver.cia402_can.buses": [
        {**dataclasses.asdict(b), **bus} for b in settings.buses]}, **emulated)


def new_run_id(root: Path, arm: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_id = f"{stamp}-{arm}"
    suffix = 1
    while (root / run_id).exists():
        suffix += 1
        run_id = f"{stamp}-{arm}-{suffix}"
    return run_id


class Progress:
    """What a run tells its user: human lines on stderr, or JSON lines on stdout.

    ``start`` prints the header line (what runs where, and where its logs go); ``trial`` one
    line per trial (max tracking error per joint in degrees; loop timing in real time), or its
    ``malc.TrialSummary`` as a JSON line; ``done`` the last line. A reader that goes away (a
    closed stdout or stderr: ``malc run --json | head -1``) stops the run as a signal would:
    the trial is stopped safely, the logs are finished, and the run exits 130.
    """

    def __init__(self, json_lines: bool, tolerance: float) -> None:
        self.json = json_lines
        self.tolerance_deg = math.degrees(tolerance)
        self.joint_names: list[str] = []
        self.first_trial = 0  # a resumed run's first trial number
        self.realtime = True
        self.period_ms = 1.0
        self.overrun_budget = 0
        self.stop: StopFlag | None = None
        self.closed: str | None = None  # "stdout" or "stderr" once its reader has gone
        self.trials = 0  # trials reported so far
        self.cycle = False  # a cycle of several tasks: each trial's line names its task
        self.stops: list[Brake] = []  # the sequencer's account of each stop (Sequencer.stops)
        self.fault_told = False
        self._overruns_explained = False

    # -- output that survives its reader going away ---------------------------------------------

    def _write(self, stream: TextIO, text: str) -> None:
        name = "stdout" if stream is sys.stdout else "stderr"
        if self.closed == name:
            return
        try:
            if self.json and stream is sys.stdout:
                stream.buffer.write(text.encode())
            else:
                stream.write(text)
            stream.flush()
        except BrokenPipeError:
            self._reader_gone(name, stream)

    def _reader_gone(self, name: str, stream: TextIO) -> None:
        self.closed = name
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, stream.fileno())  # nothing later, the last flush included, fails
        finally:
            os.close(devnull)
        if self.stop is not None and not self.stop:
            self.stop.set(f"{name} closed", signal.SIGPIPE)

    def _say(self, text: str) -> None:
        self._write(sys.stderr, text + "\n")

    # -- the run's lines --------------------------------------------------------------------------

    def start(
        self, config: RunConfig, run_id: str, log_dir: Path | None, stop: StopFlag,
        first_trial: int = 0,
        bus: str = "",
    ) -> None:
        """The header line: arm, joints, driver (and its bus), clock and rate, learning, logs,
        status."""
        self.stop = stop
        self.first_trial = first_trial
        self.joint_names = list(config.arm.joints)
        self.realtime = config.loop.clock == "realtime"
        self.period_ms = 1e3 / config.loop.rate_hz
        self.overrun_budget = config.loop.overrun_budget
        self.tolerance_deg = config.learning.tolerance_deg
        self.cycle = len(config.task_names) > 1
        clock = "real time" if self.realtime else "lockstep (no waiting)"
        status = ", ".join(config.status.listen or config.status.connect
                           ) if config.status.enabled else "off"
        resumed = f", resuming at trial {first_trial}" if first_trial else ""
        cycle = f", cycle of {', '.join(config.cycle_order)}" if self.cycle else ""
        self._say(
            f"malc run {run_id}{resumed}: arm {config.arm.name} "
            f"({len(self.joint_names)} joints: {', '.join(self.joint_names)}){cycle}, "
            f"driver {config.driver.name}{f' on {bus}' if bus else ''}, {clock} at "
            f"{config.loop.rate_hz:g} Hz, "
            f"law {config.learning.law}, tolerance {self.tolerance_deg:g} deg; "
            f"logs {str(log_dir) + '/' if log_dir else 'off'}; status {status}"
        )

    def trial(self, summary: TrialSummary) -> None:
        self.trials += 1
        if self.json:
            self._write(sys.stdout, orjson.dumps(summary.to_dict()).decode() + "\n")
            return
        names = self.joint_names or [f"joint {j}" for j in range(len(summary.max_error))]
        errors = "  ".join(
            f"{name} {math.degrees(e):.3f}" if e is not None else f"{name} -"
            for name, e in zip(names, summary.max_error, strict=True)
        )
        line = f"trial {summary.trial:3d}  max |e| deg: {errors}"
        if self.cycle:  # the task and its own trial's index: each task converges on its own
            line = (f"trial {summary.trial:3d}  {summary.task} {summary.task_trial}  "
                    f"max |e| deg: {errors}")
        line += f"  (tolerance {self.tolerance_deg:g})"
        if summary.tool_error_mm not in (None, ABSENT):
            line += f"  tool path error {summary.tool_error_mm:.3f} mm"
        if summary.plan_source in ("fallback", "rollback"):
            line += f"  plan: trial {summary.plan_from_trial}'s ({summary.plan_source})"
        gain = summary.learning_gain
        if gain not in (None, ABSENT) and min(gain) < 1.0:
            lowered = ", ".join(f"{name} {g:g}" for name, g in zip(names, gain, strict=True)
                                if g < 1.0)
            line += f"  learning gain {lowered}"
        if self.realtime:
            line += (
                f"  late p99 {summary.lateness_p99_ns / 1e3:.1f} us"
                f", max {summary.lateness_max_ns / 1e3:.0f} us"
                f"  overruns {summary.overruns}"
            )
        if summary.missed_replies:
            line += f"  missed replies {summary.missed_replies}"
        if summary.converged:
            line += "  converged"
        elif summary.aborted and self.stop:
            tick = summary.abort_tick
            at = f" at tick {tick}" if tick not in (None, ABSENT) else ""
            # The trial's own stop (logged before its summary): how the arm really ended.
            how = self.stops[-1].outcome() if self.stops else "stopped"
            line += f"  {self.stop.reason}{at}: {how}, not learned from"
        elif summary.aborted:
            line += f"  aborted: {summary.abort_reason}"
        self._say(line)
        if self.realtime and summary.overruns and not self._overruns_explained:
            self._overruns_explained = True
            self._say(
                f"malc: note: an overrun is a tick that began over one period "
                f"({self.period_ms:g} ms) late: the host took the CPU away (shared and virtual "
                f"machines stall for tens of ms). It counts +1, every 100 good ticks -1; above "
                f"loop.overrun_budget ({self.overrun_budget}) the trial aborts. --fast never "
                f"overruns."
            )

    def notice(self, text: str) -> None:
        self._say(f"malc: {text}")

    def fault(self, reason: str | None) -> None:
        """Say why the run aborted, at once: nothing that follows may hide it."""
        if not self.fault_told:
            self.fault_told = True
            self._say(f"malc: aborted: {reason}")

    def done(self, result: RunResult, run_id: str, log_dir: str | None) -> int:
        """The run's last line; returns its exit code (130 when a reader went away)."""
        exit_code = EXIT_INTERRUPTED if self.closed else result.exit_code
        reason = f"{self.closed} closed" if self.closed else result.reason
        if self.json:
            line = {
                "run": run_id,
                "trials": result.trials,
                "converged": result.converged,
                "converged_at": result.convergence.get("converged_at"),
                "trials_outside_since": result.convergence.get("trials_outside_since"),
                "log_dir": log_dir,
                "exit_code": exit_code,
                "reason": reason if exit_code else None,
                "release": _release(result.release),
            }
            self._write(sys.stdout, orjson.dumps(line).decode() + "\n")
            if exit_code == EXIT_SAFETY:
                # A fault is never only in a JSON field: say it where people look, too.
                self.fault(reason)
            elif self.closed:
                self._say(f"malc: stopped after {_trials(result.trials)}: {reason}; "
                          f"logs in {log_dir}")
            return exit_code
        if exit_code == EXIT_INTERRUPTED:
            # The run's last stop is the one before the motors were let go.
            verdict = reason or "stopped"
            why = f": the arm was {self.stops[-1].outcome()}" if self.stops else ""
        else:
            verdict = {
                0: "converged" if result.converged else "done",
                1: "not converged",
                3: "aborted",
            }.get(exit_code, "ended")
            why = f" ({reason})" if reason and exit_code else ""
            at = result.convergence.get("converged_at")
            last = self.first_trial + result.trials - 1
            if exit_code == 0 and at is not None and last > at:
                # Learning went on past convergence (--forever): say how it held.
                outside = result.convergence.get("trials_outside_since") or 0
                why = (f" (converged at trial {at}; since then {outside} of "
                       f"{_trials(last - at)} outside the tolerance)")
        where = f"; logs in {log_dir}" if log_dir else ""
        self._say(f"malc: {verdict} after {_trials(result.trials)}{why}{where}")
        return exit_code


def _release(last: Brake | None) -> dict[str, Any] | None:
    """How the arm was let go, for the final line: at rest or not, and each joint's speed then
    (rad/s; null for a joint no longer measured), the joints lost to a fault."""
    if last is None:
        return None
    return {"at_rest": last.at_rest, "joints": last.joints, "speed": last.speed_released,
            "lost_joints": last.lost_joints, "unmeasured_joints": last.unmeasured_joints}


def _trials(n: int) -> str:
    return f"{n} trial" if n == 1 else f"{n} trials"


#: ``runtime.cli`` leaves SIGINT and SIGTERM blocked for this command until its own handlers
#: are in (``install_signal_handlers``): the driver's and the status's modules are imported
#: before that, and a Ctrl-C must not raise inside an import (``runtime.__main__``).
TAKES_SIGNALS = True


def install_signal_handlers(stop: StopFlag) -> None:
    def handler(signum: int, frame: object) -> None:
        stop.set(f"stopped by {signal.Signals(signum).name}", signum)
        acknowledge(signal.Signals(signum).name, stop.signals)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    take_signals()  # a signal pending since start-up stops the run now, through the stop


def acknowledge(name: str, count: int) -> None:
    """Say at once that signal number ``count`` of the run was heard, and what it does.

    Written with ``os.write``: a handler runs between two bytecodes of the main thread, maybe
    inside a ``print`` of its own, which a buffered write would enter again."""
    if count == 1:
        text = ("stopping: the trial ends at the next tick and the arm is braked to rest "
                f"({ESCALATE_AT_SIGNALS - 1} more signals: a damped stop instead)")
    elif count < ESCALATE_AT_SIGNALS:
        text = f"counted ({count}): the brake goes on to rest"
    elif count == ESCALATE_AT_SIGNALS:
        text = (f"counted ({count}): immediate damped stop, holding the arm's weight without "
                "stiffness")
    else:
        text = f"counted ({count}): the damped stop goes on, to rest or its time bound"
    try:
        os.write(2, f"malc: {name}: {text}\n".encode())
    except OSError:
        pass  # stderr's reader has gone: the stop goes on regardless


def main(args: argparse.Namespace) -> int:
    lock: list[RunFolderLock] = []  # a resume's lock on its run folder, from before any change
    try:
        return run(args, lock)
    finally:
        for held in lock:
            held.release()


def lock_and_resume(
    run_dir: Path, lock: list[RunFolderLock], progress: Progress
) -> tuple[RunLog, int, TrialLog | None]:
    """Lock a run folder, then find where its run goes on (``resume_point``)."""
    from runtime.logs import resume_point

    if not run_dir.is_dir():
        raise LogFileError(f"{run_dir}: no such run folder")
    lock.append(RunFolderLock(run_dir))
    run_log, next_trial, last = resume_point(run_dir)
    for path, why in run_log.unreadable:
        progress.notice(f"{path.name}: unreadable, kept aside and left out ({why})")
    return run_log, next_trial, last


def check_resume(run_log: RunLog, config: RunConfig, run_id: str, tasks: dict[str, TaskRun],
                 cycle: Cycle) -> None:
    """``run.json`` must describe the trials already logged: same learning parameters, joints,
    task (the cycle's at the trial's index) and ticks, so a resumed run learns on as the run
    did (not under defaults or an edited configuration)."""
    source = f"{run_log.run_dir}/run.json"
    for log in [*run_log.trials, *run_log.interrupted]:
        name = cycle.task_of(log.trial)
        expected = trial_metadata(config, run_id, log.trial, task=name)
        desired = tasks[name].desired
        for key, value in expected.items():
            # Which plan a trial played is its own, not the configuration's.
            if key in ("trial", "run_id", "plan_source", "plan_from_trial", "plan_from_run",
                       "task_trial", "hold_bias") or key not in log.metadata:
                continue
            if log.metadata[key] != value:
                raise LogFileError(
                    f"{source} does not match {log.path.name}: {key} is {value} there and "
                    f"{log.metadata[key]} in the trial; not resuming under another configuration"
                )
        names = log.layout.get("joint_names")
        if names is not None and orjson.loads(names) != list(config.arm.joints):
            raise LogFileError(f"{source} does not match {log.path.name}: joint names differ")
        ticks = log.layout.get("ticks")
        if ticks is not None and int(ticks) != desired.ticks:
            raise LogFileError(
                f"{source} does not match {log.path.name}: {ticks} ticks in the trial, "
                f"{desired.ticks} by run.json's task {name}"
                if len(tasks) > 1 else
                f"{source} does not match {log.path.name}: {ticks} ticks in the trial, "
                f"{desired.ticks} by run.json's task"
            )


def carry(
    args: argparse.Namespace, config: RunConfig, paths: dict[str, DesiredPath],
    progress: Progress,
) -> dict[str, CarriedPlan]:
    """The plans this run's tasks start from, carried from an earlier run (``--plans-from``,
    else ``learning.plans_from``; ``runtime.logs.plans``); empty: the learner's first plans."""
    from runtime.logs.plans import carry_plans, newest_run, source_run

    given = getattr(args, "plans_from", None)
    flag = "--plans-from" if given else "learning.plans_from:"
    where = given or config.learning.plans_from
    if not where:
        return {}
    names = list(paths)
    if where == "newest" and not given:
        folder = Path(config.logs.dir).expanduser()
        source = newest_run(folder, config.arm.name, names) if folder.is_dir() else None
        if source is None:
            progress.notice(f"learning.plans_from: no earlier run of arm {config.arm.name} in "
                            f"{folder} with a complete trial of every task: starting from the "
                            "first plans")
            return {}
    else:
        source = source_run(Path(where).expanduser(), config.arm.name, names, flag)
    carried = carry_plans(source, config, paths, flag)
    for plan in carried.values():
        progress.notice(
            f"{'task ' + plan.task + ': ' if len(carried) > 1 else ''}starting from the plan of "
            f"trial {plan.trial} of run {plan.run_id} ({plan.file}: max |e| "
            f"{math.degrees(plan.error):.4g} deg)")
    return carried


def run_fields(
    config: RunConfig, paths: dict[str, DesiredPath], carried: dict[str, CarriedPlan]
) -> dict[str, Any]:
    """What ``run.json`` says of the run's tasks: each one's plan basis and its hash
    (``runtime.learning.basis``), and where the first plans came from (``plans_from``)."""
    from runtime.learning.basis import basis_hash, plan_basis

    tasks = {}
    for name, desired in paths.items():
        basis = plan_basis(config, desired)
        tasks[name] = {"plan_basis": basis, "plan_hash": basis_hash(basis)}
    fields: dict[str, Any] = {"tasks": tasks}
    if carried:
        first = next(iter(carried.values()))
        fields["plans_from"] = {"run": str(first.run_dir.resolve()), "run_id": first.run_id,
                                "tasks": {n: c.describe() for n, c in carried.items()}}
    return fields


def resumed_decisions(
    run_log: RunLog, tasks: dict[str, TaskRun], cycle: Cycle, first_trial: int
) -> dict[str, Decision]:
    """Each task's next plan, decided as the run would have decided it: its guard's watch
    replayed over its own logged trials (``LearningGuard.restore``). A plan keeps its learner's
    own trial number (the first plan is trial 0, which the mac law's first update depends on);
    the file index goes on from ``first_trial``. A task whose first plan was carried from an
    earlier run and that has no complete trial yet reads that plan again from there. Each
    task's settle starts from the hold torque its last logged trial started from."""
    from runtime.logs.plans import (
        carried_plan_of,
        logged_hold_bias,
        reload_carried,
        reload_hold_bias,
    )

    plans_from = run_log.run_json.get("plans_from")
    decisions = {}
    for name, task in tasks.items():
        own = [t for t in run_log.trials if t.task == name]
        trials = [(t.trial, t.record) for t in own]
        if own:
            task.hold_bias = logged_hold_bias(own[-1].metadata, len(task.desired.start))
        start = None
        where = carried_plan_of(plans_from, name) if isinstance(plans_from, dict) else None
        if where is not None and not any(record.complete for _, record in trials):
            assert isinstance(plans_from, dict)
            plan = reload_carried(plans_from, name, task.desired)
            if plan is None:
                raise LogFileError(f"{run_log.run_dir}: task {name}'s first plan came from "
                                   f"{where[0]}, which is no longer there, and no trial of it "
                                   "has completed: not resuming")
            start = task.guard.carried(plan, str(plans_from.get("run_id", "")), where[1])
            if not own:  # its settle, too, starts where the carried trial's had got to
                task.hold_bias = reload_hold_bias(plans_from, name, len(task.desired.start))
        # The plan is for the task's next trial from here on.
        upcoming = next(k for k in range(first_trial, first_trial + len(cycle) + 1)
                        if cycle.task_of(k) == name)
        decisions[name] = task.guard.restore(trials, start,
                                             upcoming if len(tasks) > 1 else None)
    return decisions


def run(args: argparse.Namespace, lock: list[RunFolderLock]) -> int:
    progress = Progress(args.json, 0.0)
    resume = None
    if args.trials is not None and args.trials < 1:
        raise BadInput(f"--trials: must be at least 1, got {args.trials}")
    if args.resume:
        given = [flag for flag, value in (("CONFIG", args.config), ("--driver", args.driver),
                                          ("--logs", args.logs),
                                          ("--plans-from", getattr(args, "plans_from", None)))
                 if value]
        if given:
            raise BadInput(
                f"--resume continues a run with its logged configuration and folder; "
                f"{', '.join(given)} cannot be given with it"
            )
        run_log, next_trial, last = lock_and_resume(Path(args.resume).expanduser(), lock,
                                                    progress)
        config = run_log.config
        if args.fast:
            config = config.replace(**{"loop.clock": "lockstep"})
        if args.no_status:
            config = config.replace(**{"status.enabled": False})
        config = with_bus_flags(config, args)
        resume = (run_log, next_trial, last)
    else:
        config = configure(args)
    progress.tolerance_deg = math.degrees(config.learning.tolerance)

    checked = preflight(config, gui=getattr(args, "gui", False))
    driver = checked.driver
    paths = {name: task.desired for name, task in checked.tasks.items()}
    if config.logs.can_frames != "off":
        if not driver.records_frames:
            raise BadInput(f"logs.can_frames: driver {config.driver.name!r} has no CAN bus "
                           "to record (the CAN drivers have)")
        if not config.logs.enabled:
            raise BadInput("logs.can_frames: needs logs.enabled (the frame logs go beside the "
                           "trial files)")

    if resume is not None:
        run_log, first_trial, _ = resume
        run_dir = Path(run_log.run_dir)
        root, run_id = run_dir.parent, run_dir.name
    else:
        root = Path(config.logs.dir).expanduser()
        run_id = new_run_id(root, config.arm.name)
        first_trial = 0

    stop = StopFlag()
    rate = config.loop.rate_hz
    period_ns = round(1e9 / rate)
    clock = (
        RealTimeClock(config.loop.spin_us * 1000)
        if config.loop.clock == "realtime"
        else LockstepClock()
    )
    hold_gains = (np.asarray(config.reset.kp, float), np.asarray(config.reset.kd, float))
    loop = Loop(
        driver,
        clock,
        period_ns,
        overrun_budget=config.loop.overrun_budget,
        stop=stop,
        hold_gains=hold_gains,
    )
    # Each task's own learning state (runtime.control.cycle); the sequencer iterates them.
    tasks = {name: TaskRun(name, task.config, task.desired, task.learner, task.guard)
             for name, task in checked.tasks.items()}
    cycle = Cycle(config.cycle_order)
    carried: dict[str, CarriedPlan] = {}
    if resume is not None:
        check_resume(resume[0], config, run_id, tasks, cycle)
        decisions = resumed_decisions(resume[0], tasks, cycle, first_trial)
    else:
        carried = carry(args, config, paths, progress)
        decisions = {
            name: task.guard.first() if name not in carried else task.guard.carried(
                carried[name].plan, carried[name].run_id, carried[name].trial)
            for name, task in tasks.items()}
        for name, plan in carried.items():  # and where its settle had got to at its start
            tasks[name].hold_bias = plan.hold_bias
    for name, decision in decisions.items():
        if decision.plan is None:
            # Nothing has moved: a first plan out of bounds is the task's or the model's fault.
            where = f"task {name}: " if len(decisions) > 1 else ""
            raise TaskRefused(f"{where}plan refused before anything moved: {decision.reason}")
        tasks[name].take(decision)

    install_signal_handlers(stop)  # a signal from here on stops the run cleanly (exit 130)
    frames = None
    if config.logs.can_frames != "off":
        from drivers.can.framelog import FrameLog

        # Given to the driver before it opens: the buses it opens record through it, the
        # enable sequence's frames included.
        frames = FrameLog(driver.settings.channel,  # type: ignore[attr-defined]
                          on_fault=lambda why: stop.set(why, fault=True))
        driver.frame_log = frames  # records_frames: checked above
    notes = open_driver(driver)
    status: Any = None  # Zenoh status, the Foxglove live view, or both (StatusFanout)
    live: Any = None
    logger = None
    try:
        if config.status.enabled:
            from runtime.status.publisher import open_status

            status = open_status(config.status, config.arm.name, required=True)
        if config.ros2.enabled:
            from runtime.ros2.publisher import open_ros2

            status = open_ros2(config, status)  # the arm on ROS 2, on the status session
        if args.foxglove is not None:
            from runtime.foxglove.live import StatusFanout, open_live_view

            live = open_live_view(config, args.foxglove or None)
            live.on_client = lambda client: progress.notice(f"foxglove: client {client} "
                                                            f"connected")
            progress.notice(f"foxglove: live view at {live.url} (in the Foxglove app: Open "
                            f"connection, Foxglove WebSocket, that URL)")
            status = StatusFanout(status, live)
        if config.logs.enabled:
            from runtime.logs import RunLogger

            try:
                root.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise BadInput(f"--logs {root}: cannot create ({exc.strerror})") from exc
            logger = RunLogger(
                root, run_id, config, list(config.arm.joints), resume=resume is not None,
                lock=lock[0] if lock else None,
                on_fault=lambda why: stop.set(why, fault=True),
            )
            if frames is not None:
                logger.record_frames(frames, first_trial, "." + config.logs.can_frames)
        if logger is not None and resume is None:
            logger.record_run_fields(run_fields(config, paths, carried))
        sequencer = Sequencer(
            config, driver, loop=loop, run_id=run_id, logger=logger, status=status,
            on_trial=progress.trial, on_notice=progress.notice, model=checked.model,
            tasks=list(tasks.values()),
        )
        progress.stops = sequencer.stops
        progress.start(config, run_id, logger.run_dir if logger else None, stop, first_trial,
                       bus=driver.bus_name)
        for note in notes:  # below the header, which stays the run's first line
            progress.notice(note)
        result = drive(driver, sequencer, first_trial, args, progress)
        if live is not None:
            progress.notice(f"foxglove: watched by {live.watchers()}" if live.clients else
                            f"foxglove: no client connected during the run (connect the app to "
                            f"{live.url} while it runs; --forever keeps it running)")
    finally:
        for part in (logger, status):
            if part is not None:
                try:
                    part.close()
                except Exception as exc:  # noqa: BLE001 - the run's own result comes first
                    progress.notice(f"closing {type(part).__name__}: {exc}")
        if driver.state is not DriverState.CLOSED:
            driver.close()  # opened, then something else refused the run before it moved
        # The arm is at rest and the logs are closed: the result is decided, and a signal from
        # now on (a Ctrl-C a moment too late) must not turn it into a death by signal.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    log_dir = str(logger.run_dir) if logger is not None else None
    return progress.done(result, run_id, log_dir)


def open_driver(driver: Driver) -> list[str]:
    """Open the driver's hardware (a CAN bus, the simulation) before anything else is set up:
    a bus that cannot open is a setup error (exit 2, the checks to try in its one line), said
    before a log folder is made or a header printed. Nothing has been sent to the arm yet.
    What the run must say about the buses opened (an emulated bus named like a real one)."""
    try:
        driver.open()
    except DriverFault as exc:
        raise BadInput(str(exc)) from exc
    channels = driver.emulated_channels()
    if not channels:
        return []
    return [f"note: driver.{driver.table_name()}.emulator = true: the motors on channel "
            f"{', '.join(channels)} are EMULATED in this process (interface malc-emulator); "
            f"nothing is sent on a real CAN bus (emulator = false drives real motors)"]


def drive(
    driver: Driver, sequencer: Sequencer, first_trial: int, args: argparse.Namespace,
    progress: Progress,
) -> RunResult:
    """Enable the driver, run the sequencer, disable: the part of a run where the arm moves.
    Every task's first plan is its ``TaskRun``'s already.

    The sequencer brakes the arm to rest on every path out of ``run``, exceptions included;
    an error that leaves it is then a fault (exit 3), said at once.
    """
    result: RunResult | None = None
    try:
        # Leaving the ``with`` closes the driver on every path, which leaves the arm safe.
        with driver:
            check_lockstep_buses(sequencer.config, driver)
            driver.enable()
            try:
                result = sequencer.run(
                    first_trial=first_trial,
                    max_trials=args.trials,
                    trials_requested=args.trials is not None,
                    forever=args.forever,
                )
            except (MalcError, OSError) as exc:
                reason = str(exc) if not isinstance(exc, OSError) or exc.filename is None \
                    else f"{exc.filename}: {exc.strerror}"
                progress.fault(reason)
                result = RunResult(EXIT_SAFETY, progress.trials, False, [], reason,
                                   release=sequencer.last_stop)
            if result.exit_code == EXIT_SAFETY:
                progress.fault(result.reason)
            driver.disable()
    except DriverFault as exc:
        progress.fault(str(exc))
        if result is None:
            result = RunResult(EXIT_SAFETY, progress.trials, False, [], str(exc),
                               release=sequencer.last_stop)
        elif result.exit_code != EXIT_SAFETY:
            # The run itself ended well and its trials stand (converged or not); the fault in
            # letting the motors go is the run's exit code and reason. How the last stop let
            # the arm go stays in the final line.
            result = RunResult(EXIT_SAFETY, result.trials, result.converged, result.summaries,
                               str(exc), release=result.release)
        # else: the run had already stopped for a fault; its first reason is kept.
    return result
