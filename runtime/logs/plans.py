"""Learning kept across runs: the best plan of each task of an earlier run, carried into a new one.

A daemon that restarts (a new run) would otherwise start again from the model's first plan and
pay the first trials' errors every time. ``malc run --plans-from RUN`` (``learning.plans_from``)
starts each task from the plan of the earlier run's best trial of that task instead: its
complete trial with the smallest worst-joint error, as the guard's watch would keep it
(``runtime.learning.guard.LearningWatch``), read back bit for bit from that trial's file
(``/malc/command``).

- RUN is a run folder, or a folder of runs: then its newest run of the same arm
  (``arm.name``) that has a complete trial of every task (newest by the folder's modification
  time, as ``malc replay`` takes a folder's newest run). ``learning.plans_from = "newest"`` is
  the newest such run under ``logs.dir``, and none at all (a daemon's first start) starts from
  the first plans, with one line saying so.
- A plan is carried only to the problem it was learned for: the earlier run's basis of that task
  (``run.json``'s ``tasks.<name>.plan_basis``, ``runtime.learning.basis``; for a run logged
  before malc kept it, made from its configuration and the trial's logged desired path) must
  equal this run's. A difference is one line naming what differs, exit 2, before anything moves.
- Only finished trial files are read (``trial-NNNN.mcap``); what a killed run left unfinished
  is not a candidate. Each file's trial summary is read through the MCAP index, without the
  file's ticks; only the best trial's file is read whole (``runtime.logs.reader.read_trial``).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from runtime.errors import BadInput, LogFileError
from runtime.learning.basis import basis_difference, plan_basis
from runtime.logs import channels as ch
from runtime.logs.folder import read_regular
from runtime.logs.reader import task_name
from runtime.logs.writer import RUN_JSON, RUN_JSON_LIMIT
from runtime.trial import DesiredPath, Plan, TrialSummary

if TYPE_CHECKING:
    from runtime.config import RunConfig
    from runtime.logs.reader import TrialLog

_FINISHED = re.compile(r"^trial-(\d{4,})\.mcap$")


@dataclass(frozen=True)
class CarriedPlan:
    """The plan a task of this run starts from: trial ``trial`` (file ``file``) of the earlier
    run ``run_id`` in ``run_dir``, whose worst joint's error was ``error`` (rad), and the hold
    torque that trial's settle had learned at the task's start (``hold_bias``, N m; None for a
    file of malc 0.2, which did not log it)."""

    task: str
    plan: Plan
    run_id: str
    run_dir: Path
    trial: int
    file: str
    error: float
    hold_bias: np.ndarray | None = None

    def describe(self) -> dict[str, Any]:
        """What ``run.json`` keeps of it."""
        return {"trial": self.trial, "file": self.file, "max_error": self.error}


@dataclass(frozen=True)
class _Trial:
    path: Path
    trial: int
    task: str
    error: float


def _run_document(run_dir: Path) -> dict[str, Any]:
    try:
        document = orjson.loads(read_regular(run_dir / RUN_JSON, RUN_JSON_LIMIT))
    except (OSError, orjson.JSONDecodeError, LogFileError) as exc:
        raise BadInput(f"{run_dir}: not a run folder ({exc})") from None
    if not isinstance(document, dict) or not isinstance(document.get("config"), dict):
        raise BadInput(f"{run_dir}/{RUN_JSON}: not a malc run.json")
    return document


def complete_trials(run_dir: Path) -> list[_Trial]:
    """Every finished trial of a run that completed (every tick, no abort, no stop), with its
    task and its worst joint's error, read from the trial summaries through the MCAP index."""
    from mcap.reader import make_reader

    found = []
    for entry in sorted(run_dir.iterdir()):
        match = _FINISHED.match(entry.name)
        if match is None or entry.is_symlink() or not entry.is_file():
            continue
        try:
            with entry.open("rb") as stream:
                reader = make_reader(stream)
                metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                messages = [m for _, _, m in reader.iter_messages(topics=[ch.TRIAL])]
            summary = TrialSummary.from_dict(orjson.loads(messages[-1].data)) if messages \
                else None
            ticks = int(metadata.get(ch.METADATA_LAYOUT, {}).get("ticks", -1))
        except Exception:  # noqa: BLE001 - an unreadable file is no candidate; read_trial says why
            continue
        if summary is None or summary.aborted or summary.interrupted is True \
                or summary.ticks != ticks or any(e is None for e in summary.max_error):
            continue
        errors = [float(e) for e in summary.max_error if e is not None]
        found.append(_Trial(entry, int(match.group(1)),
                            task_name(summary, metadata.get(ch.METADATA_TRIAL, {})),
                            max(errors)))
    return found


def best_trials(run_dir: Path) -> dict[str, _Trial]:
    """Per task, the complete trial with the smallest worst-joint error (the earliest of equal
    ones, as the guard's watch keeps it)."""
    best: dict[str, _Trial] = {}
    for trial in complete_trials(run_dir):
        if trial.task not in best or trial.error < best[trial.task].error:
            best[trial.task] = trial
    return best


def newest_run(folder: Path, arm: str, tasks: list[str]) -> Path | None:
    """The newest run folder in ``folder`` of arm ``arm`` with a complete trial of every task
    in ``tasks``, or None."""
    runs = []
    for entry in folder.iterdir():
        if not entry.is_dir() or entry.is_symlink() or not (entry / RUN_JSON).is_file():
            continue
        try:
            document = _run_document(entry)
        except BadInput:
            continue
        if (document["config"].get("arm") or {}).get("name") == arm:
            runs.append(entry)
    for run in sorted(runs, key=lambda d: (d.stat().st_mtime_ns, d.name), reverse=True):
        if set(tasks) <= set(best_trials(run)):
            return run
    return None


def source_run(path: Path, arm: str, tasks: list[str], flag: str) -> Path:
    """The run ``path`` names (``flag`` says where it was given, for the message): the run
    folder itself, or a folder of runs' newest run of ``arm`` with every task."""
    if (path / RUN_JSON).is_file():
        return path
    if not path.is_dir():
        raise BadInput(f"{flag} {path}: no such run folder")
    found = newest_run(path, arm, tasks)
    if found is None:
        which = f"every task ({', '.join(tasks)})" if len(tasks) > 1 else "its task"
        raise BadInput(f"{flag} {path}: no run of arm {arm} there with a complete trial of "
                       f"{which}")
    return found


def carry_plans(
    source: Path, config: RunConfig, paths: dict[str, DesiredPath], flag: str
) -> dict[str, CarriedPlan]:
    """The plan each task in ``paths`` (name -> this run's desired path) starts from: the best
    trial's of the same task in run ``source``, checked against this run's basis. One-line
    ``BadInput`` for a task the run does not have complete, or learned on another basis."""
    from runtime.logs.reader import read_trial

    document = _run_document(source)
    run_id = str(document.get("run_id", source.name))
    best = best_trials(source)
    kept = document.get("tasks") if isinstance(document.get("tasks"), dict) else {}
    carried = {}
    for name, desired in paths.items():
        trial = best.get(name)
        if trial is None:
            tasks = ", ".join(sorted(best)) or "none"
            raise BadInput(f"{flag} {source}: no complete trial of task {name} to carry "
                           f"(complete there: {tasks})")
        log = read_trial(trial.path)
        here = plan_basis(config, desired)
        there = (kept.get(name) or {}).get("plan_basis") if isinstance(kept, dict) else None
        if there is None:  # a run logged before malc kept the basis: from what it logged
            from runtime.config import config_from_dict

            logged = config_from_dict(document["config"], source=str(source))
            there = plan_basis(logged, log.record.desired)
        difference = basis_difference(there, here)
        if difference is not None:
            raise BadInput(f"{flag} {source}: task {name}'s plan was learned for another "
                           f"problem: {difference}")
        plan = log.record.plan
        carried[name] = CarriedPlan(
            task=name,
            plan=Plan(trial=plan.trial, t=desired.t, q_ref=plan.q_ref.copy(),
                      qd_ref=plan.qd_ref.copy(), tau_ff=plan.tau_ff.copy(),
                      kp=plan.kp.copy(), kd=plan.kd.copy()),
            run_id=run_id, run_dir=source, trial=trial.trial, file=trial.path.name,
            error=trial.error, hold_bias=logged_hold_bias(log.metadata, len(desired.start)),
        )
    return carried


def logged_hold_bias(metadata: dict[str, str], joints: int) -> np.ndarray | None:
    """The settle's hold torque a trial started from, as its ``malc.trial`` metadata logs it
    (``hold_bias``), or None when it is not there or not one finite number per joint."""
    try:
        values = np.asarray(orjson.loads(metadata.get("hold_bias", "null")), float)
    except (orjson.JSONDecodeError, TypeError, ValueError):
        return None
    if values.shape != (joints,) or not np.all(np.isfinite(values)):
        return None
    return values


def carried_plan_of(plans_from: dict[str, Any], task: str) -> tuple[Path, int] | None:
    """Where run.json's ``plans_from`` says task ``task``'s first plan came from: the earlier
    run's trial file and its trial, or None."""
    entry = (plans_from.get("tasks") or {}).get(task)
    run = plans_from.get("run")
    if not isinstance(entry, dict) or not isinstance(run, str):
        return None
    return Path(run) / str(entry.get("file", "")), int(entry.get("trial", -1))


def reload_carried(plans_from: dict[str, Any], task: str, desired: DesiredPath) -> Plan | None:
    """The carried plan of ``task`` read again from the earlier run's file (``--resume``,
    ``replay --verify``), or None when that file is no longer there."""
    carried = _reload(plans_from, task)
    if carried is None:
        return None
    plan = carried.record.plan
    return Plan(trial=plan.trial, t=desired.t, q_ref=plan.q_ref.copy(), qd_ref=plan.qd_ref.copy(),
                tau_ff=plan.tau_ff.copy(), kp=plan.kp.copy(), kd=plan.kd.copy())


def reload_hold_bias(plans_from: dict[str, Any], task: str, joints: int) -> np.ndarray | None:
    """The hold torque the carried plan's trial started from, read again from the earlier
    run's file (``--resume`` of a task none of whose trials completed), or None."""
    carried = _reload(plans_from, task)
    return None if carried is None else logged_hold_bias(carried.metadata, joints)


def _reload(plans_from: dict[str, Any], task: str) -> TrialLog | None:
    from runtime.logs.reader import read_trial

    where = carried_plan_of(plans_from, task)
    if where is None or not os.path.isfile(where[0]):
        return None
    return read_trial(where[0])
