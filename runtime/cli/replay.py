"""``malc replay PATH [--verify] [--drive DRIVER] [--publish] [--foxglove[=ADDR]] [--plots DIR]
[--json]``.

PATH is a run folder (``run.json`` and ``trial-NNNN.mcap`` files), one trial file, or a folder of
runs such as ``logs`` (then the run written last is replayed, and stderr says which). By default
a table of the trials (a table per task for a cycle of tasks): position error per joint
(degrees), converged, aborted and why, overruns, loop lateness. Unfinished ``.part`` files (a
killed run) are read up to their last complete chunk and marked as recovered.

- ``--verify`` recomputes every learning update from the logs, each task's with its own learner:
  a task's first trial's plan must be the learner's first plan (or the plan carried from an
  earlier run), and each later trial's plan the update of the last complete trial of the same
  task before it, on every tick played: bit for bit, or within ``VERIFY_TOLERANCE`` of each
  field's scale (another machine's BLAS kernel rounds differently), and it says which. Exit 1
  naming the first trial, field and tick outside the tolerance.
- ``--drive DRIVER`` plays each logged plan through the driver in lockstep from the logged start
  state and reports how far the new trajectory is from the logged one (degrees).
- ``--plots DIR`` writes PNG figures; ``--publish`` republishes the run's status over Zenoh.
- ``--foxglove[=[HOST:]PORT]`` serves the run to the Foxglove app at its real pace
  (``runtime.foxglove.replay``), with ``--publish`` over Zenoh at the same time: once a client
  has connected (``--wait S``: at most S seconds), again and again with ``--loop``.

Exit 0 when all is well, 1 when verification fails, 2 for unreadable files.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from runtime.errors import EXIT_NOT_CONVERGED, EXIT_OK, BadInput, DriverFault, LogFileError
from runtime.logs.reader import RunLog, TrialLog, read_run, read_run_json, read_trial
from runtime.trial import ABSENT, Plan, TrialSummary

if TYPE_CHECKING:
    from runtime.config import RunConfig
    from runtime.learning.guard import Decision


DESCRIPTION = """\
Read a logged run: a table of its trials (max and RMS tracking error per joint
in degrees, loop lateness in us). PATH is a run folder, one trial file, or a
folder of runs (its newest run is used, e.g. logs).
"""

EPILOG = """\
examples:
  malc replay logs                     the newest run in logs/
  malc replay logs/<run_id> --verify   recompute every learning update, bit for bit
  malc replay logs --plots fig/        tracking error, torque, paths per trial (PNG)
  malc replay logs --drive sim         play the logged plans through a driver again
  malc replay logs --foxglove          the run again in the Foxglove app, at its pace,
                                       once a client has connected
  malc replay logs --foxglove --loop   again and again, until Ctrl-C

exit 0 when all is well, 1 when --verify finds a difference, 2 for unreadable files
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc replay``'s arguments."""
    parser.add_argument("path", metavar="PATH", help="run folder, trial file or folder of runs")
    parser.add_argument("--verify", action="store_true",
                        help="recompute every learning update from the logs and compare")
    parser.add_argument("--drive", metavar="DRIVER",
                        help="play the logged plans through DRIVER in lockstep, report deviation")
    parser.add_argument("--publish", action="store_true",
                        help="republish the run's status over Zenoh at its real pace")
    parser.add_argument("--foxglove", nargs="?", const="", metavar="[HOST:]PORT",
                        help="serve the run to the Foxglove app at its real pace "
                        "(default 127.0.0.1:8765)")
    parser.add_argument("--wait", type=float, metavar="S",
                        help="--foxglove: wait at most S seconds for a client, then play anyway "
                        "(default: until one connects)")
    parser.add_argument("--loop", action="store_true",
                        help="--foxglove: play the run again and again, until Ctrl-C")
    parser.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    parser.add_argument("--json", action="store_true", help="JSON lines: one per trial, a last one")


@dataclass
class Mismatch:
    """The first place a logged plan differs from the recomputed one."""

    trial: int
    field: str
    tick: int
    source: str  # what the plan was recomputed from
    file: str

    def __str__(self) -> str:
        if self.field == "plan_source":
            return (f"trial {self.trial} ({self.file}): its summary names another source for "
                    f"its plan than the replayed run decides: {self.source}")
        where = "gains" if self.tick < 0 else f"tick {self.tick}"
        return (f"trial {self.trial} ({self.file}): logged plan differs from {self.source} "
                f"in {self.field} at {where}")


VERIFY_TOLERANCE = 1e-9
"""How far a recomputed plan may be from the logged one, per element, as a fraction of the
field's largest magnitude in the plan (``q_ref``, ``qd_ref``, ``tau_ff``; gains bit for bit).
The same machine recomputes every plan bit for bit; another BLAS kernel (another machine, or
``OPENBLAS_CORETYPE``) rounds the law's dense products differently, and the plans of a run then
differ by about 1e-11 of their scale (measured on paper-example-2, whose pure feedforward is
the most sensitive packaged case). A law that differs in earnest is far outside it."""


@dataclass
class Difference:
    """Where a recomputed plan is farthest from the logged one, as a fraction of the field's
    scale (``relative``)."""

    trial: int
    field: str
    tick: int
    relative: float


@dataclass
class Verification:
    checked: list[int] = field(default_factory=list)
    skipped: dict[int, str] = field(default_factory=dict)
    mismatch: Mismatch | None = None
    bit_for_bit: list[int] = field(default_factory=list)
    largest: Difference | None = None  # the largest difference within the tolerance

    @property
    def ok(self) -> bool:
        return self.mismatch is None

    @property
    def within_tolerance(self) -> list[int]:
        """The trials checked whose plan matched within the tolerance, not bit for bit."""
        return [k for k in self.checked if k not in self.bit_for_bit]


def newest_run(folder: Path) -> Path | None:
    """The run folder in ``folder`` (a folder of runs, like ``logs``) written last, or None.

    A folder's modification time moves whenever a file is created or renamed in it, so the run
    that finished its last trial file most recently wins (a resumed run included).
    """
    if not folder.is_dir() or (folder / "run.json").exists():
        return None
    runs = [d for d in folder.iterdir() if d.is_dir() and (d / "run.json").is_file()]
    if not runs:
        return None
    return max(runs, key=lambda d: (d.stat().st_mtime_ns, d.name))


def load(path: Path) -> tuple[RunLog | None, list[TrialLog], dict | None, RunConfig | None]:
    """The run (None for a lone file without ``run.json``), its trials, run.json and config."""
    if path.is_dir():
        run = read_run(path)
        for file, why in run.unreadable:
            # Never finished and unreadable: left out, so that the rest of the run replays.
            print(f"malc: {file.name}: unreadable, left out ({why})", file=sys.stderr)
        if not run.trials:
            raise LogFileError(f"{path}: no readable trial files in the run folder")
        return run, run.trials, run.run_json, run.config
    if not path.exists():
        raise LogFileError(f"{path}: no such file or run folder")
    trial = read_trial(path)
    if (path.parent / "run.json").is_file():
        document, config = read_run_json(path.parent)
        run = RunLog(run_dir=path.parent, run_json=document, config=config, trials=[trial])
        return run, [trial], document, config
    return None, [trial], None, None


# -- table ------------------------------------------------------------------------------------


def summary_for(trial: TrialLog, config: RunConfig | None, run_id: str) -> dict[str, Any]:
    """The logged ``malc.TrialSummary``, or one computed from the record for a recovered file
    (its task from its metadata)."""
    if trial.summary is not None:
        return trial.summary.to_dict()
    tolerance = config.learning.tolerance if config is not None else float(
        trial.metadata.get("tolerance_rad", "nan"))
    law = config.learning.law if config is not None else trial.metadata.get("law", "?")
    arm = config.arm.name if config is not None else "?"
    summary = TrialSummary.of(trial.record, run_id=run_id, arm=arm, trial=trial.trial, law=law,
                              tolerance=tolerance)
    summary.interrupted = True
    return summary.to_dict()


def _deg(values: list[float | None]) -> list[float]:
    return [math.degrees(v) if v is not None else math.nan for v in values]


def format_table(
    rows: list[dict[str, Any]], joint_names: list[str], *, realtime: bool = True
) -> str:
    """The trials as a table: tracking error per joint (deg), converged, loop timing (us, only
    for a real-time run: lockstep never waits), and how each trial ended."""
    width = max(9, *(len(n) for n in joint_names))
    group = width * len(joint_names) + len(joint_names) - 1
    names = " ".join(f"{n:>{width}}" for n in joint_names)
    head = [f"{'':>5} {'':>6}  {'max |qD - q| (deg)':^{group}}  {'rms of qD - q (deg)':^{group}}  "
            f"{'':>9}",
            f"{'trial':>5} {'ticks':>6}  {names}  {names}  {'converged':>9}"]
    if realtime:
        head[0] += f"  {'':>8}  {'lateness (us)':^26}"
        head[1] += f"  {'overruns':>8}  {'p50':>8} {'p99':>8} {'max':>8}"
    tool = any(r.get("tool_error_mm") is not None for r in rows)
    if tool:  # a Cartesian task: the tool's distance from its path
        head[0] += f"  {'tool':>8}"
        head[1] += f"  {'error mm':>8}"
    head[1] += "  ended"
    lines = [line.rstrip() for line in head]
    for r in rows:
        max_e = " ".join(f"{v:{width}.4f}" for v in _deg(r["max_error"]))
        rms_e = " ".join(f"{v:{width}.4f}" for v in _deg(r["rms_error"]))
        if r["recovered"]:
            ended = f"recovered from {Path(r['file']).name} (unfinished)"
        elif r["aborted"] and r.get("interrupted"):
            ended = f"stopped ({r['abort_reason']})"
        elif r["aborted"]:
            ended = f"aborted: {r['abort_reason']}"
        else:
            ended = "complete"
        if r.get("drive_max_deviation_deg") is not None:
            dev = ", ".join(f"{v:.4f}" for v in r["drive_max_deviation_deg"])
            ended += f"; re-driven: max deviation {dev} deg"
        converged = "yes" if r["converged"] else "no"
        line = f"{r['trial']:>5} {r['ticks']:>6}  {max_e}  {rms_e}  {converged:>9}"
        if realtime:
            late = " ".join(f"{r[k] / 1000:8.1f}" for k in
                            ("lateness_p50_ns", "lateness_p99_ns", "lateness_max_ns"))
            line += f"  {r['overruns']:>8}  {late}"
        if tool:
            value = r.get("tool_error_mm")
            line += f"  {value:8.3f}" if value is not None else f"  {'-':>8}"
        lines.append(f"{line}  {ended}")
    return "\n".join(lines)


# -- verification -----------------------------------------------------------------------------


def _played(plan: Plan, ticks: int) -> Plan:
    return Plan(plan.trial, plan.t[:ticks], plan.q_ref[:ticks], plan.qd_ref[:ticks],
                plan.tau_ff[:ticks], plan.kp, plan.kd)


def plan_difference(logged: Plan, expected: Plan) -> tuple[str, int, float] | None:
    """None when ``logged`` is ``expected`` bit for bit; else ``(field, tick, relative)``: the
    first element outside ``VERIFY_TOLERANCE`` (``relative`` inf for a shape or a gain that
    differs, nan for a NaN), or, when every one is within it, the largest difference."""
    if logged.first_difference(expected) is None:
        return None
    largest: tuple[str, int, float] = ("q_ref", 0, 0.0)
    for name in ("q_ref", "qd_ref", "tau_ff"):
        a, b = getattr(logged, name), getattr(expected, name)
        if a.shape != b.shape:
            return name, 0, math.inf
        scale = float(np.abs(b).max(initial=0.0)) or 1.0
        with np.errstate(invalid="ignore"):
            relative = np.abs(a - b).max(axis=1) / scale
        outside = np.flatnonzero(~(relative <= VERIFY_TOLERANCE))  # a NaN is outside
        if outside.size:
            tick = int(outside[0])
            return name, tick, float(relative[tick])
        tick = int(relative.argmax())
        if relative[tick] > largest[2]:
            largest = (name, tick, float(relative[tick]))
    for name in ("kp", "kd"):
        a, b = getattr(logged, name), getattr(expected, name)
        if a.shape != b.shape or np.any(a.view(np.uint64) != b.view(np.uint64)):
            return name, -1, math.inf
    return largest


def verify(trials: list[TrialLog], config: RunConfig,
           interrupted: list[TrialLog] | None = None,
           run_json: dict | None = None) -> Verification:
    """Recompute every trial's plan from the logs and compare it (played ticks): bit for bit,
    or within ``VERIFY_TOLERANCE``.

    Each plan is decided as the run decided it (``runtime.learning.guard.LearningGuard``, replayed
    over the logged trials in order): the learner's first plan, the update of the last complete
    trial, or, where the run kept, rolled back or fell back, the plan it says it played; a
    trial summary's ``plan_source`` must agree. ``interrupted`` (trials kept after a kill and
    re-run under the same number) must have played the same plan as their re-run, up to where
    they stopped. A run whose first plan was carried from an earlier run (``run_json``'s
    ``plans_from``) must have played that run's logged plan: it is compared with the earlier
    run's trial file where that is still there, and skipped (but learned on) where it is not.
    """
    from runtime.control.cycle import Cycle
    from runtime.learning import RecordNotLearnable, make_learner
    from runtime.learning.guard import make_guard
    from runtime.paths import desired_path

    result = Verification()
    if not trials:
        return result
    # Each task is learned on its own (``runtime.control.cycle``): its own learner and guard,
    # built as ``malc run`` builds them, from the configured task (a logged desired path is
    # only complete for the ticks its trial played), replayed over its own trials.
    cycle = Cycle(config.cycle_order)
    guards, paths = {}, {}
    for name in config.task_names:
        task = config.task_config(name)
        paths[name] = desired_path(task)
        guards[name] = make_guard(task, make_learner(task, paths[name]), paths[name],
                                  config.arm.joints)
    present = {t.trial for t in trials}
    # The plan each task's next trial must have (the sequencer and ``--resume`` never learn
    # from an aborted or incomplete trial).
    decisions: dict[str, Decision | None] = dict.fromkeys(guards)
    previous: int | None = None
    for log in trials:
        k = log.trial
        started = any(d is not None for d in decisions.values())
        if started and previous is not None and k > previous + 1:
            # The plan of trial k was learned from the one missing before it: not a mismatch.
            raise BadInput(f"--verify: trial {previous + 1} missing (no readable trial file of "
                           f"it in {log.path.parent}): the trials from {k} on cannot be "
                           "recomputed")
        previous = k
        name = log.task if log.task in guards else cycle.task_of(k)
        guard, desired = guards[name], paths[name]
        decision = decisions[name]
        if decision is None and all(i in present for i in range(k)
                                    if cycle.task_of(i) == name):
            decision, unchecked = _first_decision(guard, log, desired, run_json, name)
            if unchecked:
                result.skipped[k] = unchecked
        if decision is None:
            result.skipped[k] = "earlier trials are not in the log"
        elif decision.plan is not None:
            expected = decision.plan
            source = _described(decision)
            if k not in result.skipped:
                result.checked.append(k)
            logged_source = None if log.summary is None else log.summary.plan_source
            if logged_source is not ABSENT and logged_source is not None \
                    and logged_source != decision.source:
                result.mismatch = Mismatch(k, "plan_source", -1, source, log.path.name)
                return result
            exact = True
            for played in [log] + [t for t in interrupted or [] if t.trial == k]:
                ticks = played.record.ticks_done
                difference = plan_difference(_played(played.record.plan, ticks),
                                             _played(expected, ticks))
                if difference is None:
                    continue
                field_name, tick, relative = difference
                if not relative <= VERIFY_TOLERANCE:
                    result.mismatch = Mismatch(k, field_name, tick, source, played.path.name)
                    return result
                exact = False
                if result.largest is None or relative > result.largest.relative:
                    result.largest = Difference(k, field_name, tick, relative)
            if exact and k in result.checked:  # a carried plan not checked counts in neither
                result.bit_for_bit.append(k)
        if decision is not None and log.record.complete:
            guard.observe(k, log.record)
            try:
                decision = guard.decide(k, log.record, cycle.next_trial_of(k))
            except RecordNotLearnable:
                pass
        decisions[name] = decision
    return result


def _first_decision(guard: Any, log: TrialLog, desired: Any, run_json: dict | None,
                    task: str) -> tuple[Decision, str | None]:
    """A task's first plan: the learner's, or the one carried from an earlier run, read from
    that run's file; that file gone, the plan this run logged, not checked (and why, second)."""
    from runtime.learning.guard import Decision
    from runtime.logs.plans import carried_plan_of, reload_carried

    plans_from = (run_json or {}).get("plans_from")
    where = carried_plan_of(plans_from, task) if isinstance(plans_from, dict) else None
    if where is None:
        return guard.first(), None
    assert isinstance(plans_from, dict)
    run_id = str(plans_from.get("run_id", ""))
    plan = reload_carried(plans_from, task, desired)
    if plan is None:
        return (Decision(log.record.plan, "carried", where[1], from_run=run_id),
                f"its plan was carried from {where[0]}, which is no longer there")
    return guard.carried(plan, run_id, where[1]), None


LAW_VERSION = "0.2"
"""The malc version whose learning law ``--verify`` recomputes (major.minor): malc 0.2 made the
law bounded for ever (``runtime.learning``), so a run logged by 0.1 learned differently."""


def _same_law(document: dict | None, flag: str, path: Path) -> None:
    """Refuse to verify a run logged under another version of the learning law."""
    logged = str((document or {}).get("malc_version", LAW_VERSION))
    if ".".join(logged.split(".")[:2]) != LAW_VERSION:
        raise BadInput(
            f"{flag}: {path} was logged by malc {logged}, whose learning law differs from this "
            f"malc's ({LAW_VERSION}); it cannot be recomputed bit for bit"
        )


def _verified(verification: Verification) -> str:
    """How the plans matched, for the human line: bit for bit, or within the tolerance."""
    checked, exact = len(verification.checked), len(verification.bit_for_bit)
    if exact == checked:
        return f"{checked} plan(s) recomputed bit for bit"
    largest = verification.largest
    assert largest is not None
    return (f"{checked} plan(s) recomputed, {exact} bit for bit, {checked - exact} within the "
            f"tolerance ({VERIFY_TOLERANCE:g} of each field's scale; largest difference "
            f"{largest.relative:.2g}, in {largest.field} of trial {largest.trial} at tick "
            f"{largest.tick}: another machine's rounding)")


def _described(decision: Decision) -> str:
    """What a decided plan is, for a mismatch message."""
    if decision.source == "carried":  # only a carried decision names its run
        return f"trial {decision.from_trial} of run {decision.from_run}'s plan (carried)"
    return {
        "first": "the learner's first plan",
        "learned": f"the update of trial {decision.from_trial}",
        "kept": f"trial {decision.from_trial}'s plan, kept (deadband)",
        "rollback": f"trial {decision.from_trial}'s plan (rollback)",
        "fallback": f"trial {decision.from_trial}'s plan (fallback for a refused plan)",
    }[decision.source]


# -- driving ----------------------------------------------------------------------------------


def drive(trials: list[TrialLog], config: RunConfig, driver_name: str) -> dict[int, list[float]]:
    """Play each logged plan through ``driver_name`` in lockstep, through the run's own loop
    (``runtime.control.loop.Loop``: the same read-then-write order and write path as a run); max
    |q_new - q_logged| per joint, deg."""
    from runtime.control.hardware import build_driver
    from runtime.control.loop import LockstepClock, Loop
    from runtime.trial import DesiredPath, Plan, Record

    config = config.replace(**{"loop.clock": "lockstep", "driver.name": driver_name})
    deviation: dict[int, list[float]] = {}
    driver = build_driver(config)
    # No safety monitor and no overrun budget: the logged trial is played as it was, to the
    # tick it ended at, and compared.
    loop = Loop(driver, LockstepClock(), round(1e9 * config.period), overrun_budget=2**62)
    with driver:
        for log in trials:
            record, plan = log.record, log.record.plan
            ticks = record.ticks_done
            if ticks == 0:
                continue
            if hasattr(driver, "reset_state"):
                driver.reset_state(record.q[0], record.qd[0])
            driver.enable()
            logged = record.desired
            again = loop.play(Record.allocate(
                Plan(plan.trial, plan.t[:ticks], plan.q_ref[:ticks], plan.qd_ref[:ticks],
                     plan.tau_ff[:ticks].copy(), plan.kp, plan.kd),
                DesiredPath(logged.t[:ticks], logged.q[:ticks], logged.qd[:ticks],
                            logged.qdd[:ticks]),
            ))
            driver.disable()
            if again.aborted:
                raise DriverFault(f"replay --drive: trial {log.trial}: {again.abort_reason}")
            gap = np.abs(again.q[:ticks] - record.q[:ticks]).max(axis=0)
            deviation[log.trial] = [math.degrees(float(x)) for x in gap]
    return deviation


# -- plots ------------------------------------------------------------------------------------


def plots(
    trials: list[TrialLog],
    joint_names: list[str],
    folder: Path,
    *,
    tolerance: float | None = None,
    torque_limit: list[float] | None = None,
    realtime: bool = True,
    run_id: str = "",
) -> list[Path]:
    """The run's figures, written as PNG into ``folder``; returns the paths written.

    - ``tracking_error.png``: the tracking error ``qD - q`` against time, per joint and trial,
      with the tolerance band (deg).
    - ``torque.png``: each joint's torque against time per trial, with its limit (N m).
    - ``joint_paths.png``: the measured joint paths against the desired one (deg).
    - ``error_per_trial.png``: max ``|qD - q|`` per trial and joint, log scale, the tolerance.
    - ``lateness.png``: the loop's lateness histogram, for real-time runs only (a lockstep
      clock never waits, so its lateness is zero by construction).

    Trials are coloured along one sequential colour map, the first light and the last dark,
    with a colour bar; ``tolerance`` is in rad, ``torque_limit`` per joint in N m. Every title
    names the run (``run_id``), so a figure taken out of its folder still says what it shows;
    log axes carry enough labelled ticks to read a value off (``readable_log_ticks``).
    """
    from runtime.paper.figures import readable_log_ticks

    def titled(text: str) -> str:
        return f"run {run_id}: {text}" if run_id else text

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap, Normalize
    from matplotlib.ticker import MaxNLocator

    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LogFileError(f"--plots {folder}: cannot create ({exc.strerror})") from exc
    n = len(joint_names)
    index = [t.trial for t in trials]
    # viridis from yellow-green to dark violet: the last (best) trial is the darkest line.
    cmap = ListedColormap(plt.get_cmap("viridis_r")(np.linspace(0.12, 1.0, 256)))
    norm = Normalize(min(index), max(max(index), min(index) + 1))
    tol_deg = math.degrees(tolerance) if tolerance is not None else None
    written = []

    def per_trial(ax: Any, j: int, values: Any) -> None:
        """One line per trial of ``values(log)[:, j]`` against time; the last one on top."""
        for number, log in enumerate(trials):
            k = log.record.ticks_done
            last = number == len(trials) - 1
            ax.plot(log.record.plan.t[:k], values(log)[:k, j], color=cmap(norm(log.trial)),
                    lw=1.4 if last else 0.8, zorder=3 if last else 2)

    def trial_colorbar(fig: Any, axes: Any) -> None:
        bar = fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=axes, pad=0.01)
        bar.set_label("trial")
        bar.locator = MaxNLocator(integer=True)
        bar.update_ticks()

    def joint_panels(title: str) -> tuple[Any, Any]:
        fig, axes = plt.subplots(n, 1, figsize=(9, 2.4 * n + 0.8), sharex=True, squeeze=False,
                                 layout="constrained")
        fig.suptitle(titled(title))
        axes[-1, 0].set_xlabel("t (s)")
        return fig, axes[:, 0]

    fig, axes = joint_panels("Tracking error against time, per trial")
    for j, ax in enumerate(axes):
        per_trial(ax, j, lambda log: np.degrees(log.record.desired.q - log.record.q))
        if tol_deg is not None:
            for sign in (1, -1):
                ax.axhline(sign * tol_deg, color="crimson", ls="--", lw=1,
                           label=f"tolerance ±{tol_deg:g} deg" if sign > 0 else None)
            ax.legend(loc="best", fontsize=9)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylabel(f"{joint_names[j]}\nqD - q (deg)")
        ax.grid(alpha=0.3)
    trial_colorbar(fig, axes)
    written.append(_save(fig, folder / "tracking_error.png"))

    fig, axes = joint_panels("Joint torque against time, per trial, with the torque limit")
    for j, ax in enumerate(axes):
        per_trial(ax, j, lambda log: log.record.tau)
        if torque_limit is not None:
            limit = torque_limit[j]
            for sign in (1, -1):
                ax.axhline(sign * limit, color="crimson", ls="--", lw=1,
                           label=f"torque limit ±{limit:g} N m" if sign > 0 else None)
            ax.legend(loc="best", fontsize=9)
        ax.set_ylabel(f"{joint_names[j]}\ntau (N m)")
        ax.grid(alpha=0.3)
    trial_colorbar(fig, axes)
    written.append(_save(fig, folder / "torque.png"))

    fig, axes = joint_panels("Joint paths per trial against the desired path")
    desired = max(trials, key=lambda log: log.record.ticks_done).record.desired
    for j, ax in enumerate(axes):
        per_trial(ax, j, lambda log: np.degrees(log.record.q))
        ax.plot(desired.t, np.degrees(desired.q[:, j]), "k--", lw=1.2, label="desired qD",
                zorder=4)
        ax.set_ylabel(f"{joint_names[j]}\nq (deg)")
        ax.legend(loc="upper left", fontsize=9)
        ax.grid(alpha=0.3)
    trial_colorbar(fig, axes)
    written.append(_save(fig, folder / "joint_paths.png"))

    fig, ax = plt.subplots(figsize=(8, 4.5), layout="constrained")
    errors = np.array([np.degrees(t.record.max_error()) for t in trials])
    ended = np.array([not t.record.complete for t in trials])
    for j in range(n):
        (line,) = ax.semilogy(index, errors[:, j], "o-", ms=4, label=joint_names[j])
        if ended.any():
            ax.semilogy(np.asarray(index)[ended], errors[ended, j], "x", ms=9,
                        color=line.get_color())
    if ended.any():
        ax.plot([], [], "kx", ms=9, label="trial aborted or stopped")
    if tol_deg is not None:
        ax.axhline(tol_deg, color="crimson", ls="--", lw=1, label=f"tolerance {tol_deg:g} deg")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel("max |qD - q| over the trial (deg)")
    ax.set_title(titled("Maximum tracking error per trial"))
    readable_log_ticks(ax.yaxis)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=9)
    written.append(_save(fig, folder / "error_per_trial.png"))

    if realtime:
        period_us = trials[0].record.plan.t[1] * 1e6 if trials[0].record.plan.ticks > 1 else None
        late = np.concatenate([t.record.lateness_ns[: t.record.ticks_done] for t in trials]) / 1e3
        floor = 0.01  # us: the lateness axis is logarithmic; ticks on time count at its floor
        shown = np.maximum(late, floor)
        fig, ax = plt.subplots(figsize=(8, 4.5), layout="constrained")
        edges = np.geomspace(floor, max(float(shown.max(initial=1.0)), 10 * floor), 81)
        ax.hist(shown, bins=list(edges), log=True, color="steelblue")
        ax.set_xscale("log")
        p99 = float(np.percentile(late, 99)) if late.size else 0.0
        ax.axvline(max(p99, 0.01), color="k", ls=":", lw=1, label=f"p99 {p99:.3g} us")
        if period_us is not None:
            over = int((late > period_us).sum())
            ax.axvline(period_us, color="crimson", ls="--", lw=1,
                       label=f"one period, {period_us:g} us: overruns beyond it: {over}")
        ax.set_xlabel(f"lateness after the tick's deadline (us; {floor:g} and less at {floor:g})")
        ax.set_ylabel("ticks")
        ax.set_title(titled(f"Loop lateness over {late.size} ticks"))
        readable_log_ticks(ax.xaxis)
        readable_log_ticks(ax.yaxis)
        ax.legend(fontsize=9)
        written.append(_save(fig, folder / "lateness.png"))
    return written


def _save(fig: Any, path: Path) -> Path:
    import matplotlib.pyplot as plt

    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise LogFileError(f"--plots: cannot write {path} ({exc.strerror})") from exc
    finally:
        plt.close(fig)
    return path


# -- command ----------------------------------------------------------------------------------


def _logged_tolerance(trials: list[TrialLog]) -> float | None:
    """A lone trial file's tolerance from its ``malc.trial`` metadata, rad."""
    try:
        return float(trials[0].metadata["tolerance_rad"])
    except (KeyError, ValueError):
        return None


def _needs_config(config: RunConfig | None, option: str, path: Path) -> RunConfig:
    if config is None:
        raise LogFileError(f"{path}: {option} needs the run folder's run.json")
    return config


def main(args: argparse.Namespace) -> int:
    path = Path(args.path)
    wait = getattr(args, "wait", None)
    if (wait is not None or getattr(args, "loop", False)) and args.foxglove is None:
        raise BadInput(f"{'--wait' if wait is not None else '--loop'}: only with --foxglove")
    if wait is not None and not (math.isfinite(wait) and 0 <= wait <= 86400):
        raise BadInput(f"--wait: must be a number of seconds in [0, 86400], got {wait}")
    newest = newest_run(path)
    run, trials, document, config = load(newest or path)
    if newest is not None:
        print(f"malc replay: {newest} (the newest run in {path})", file=sys.stderr)
        path = newest
    run_id = (document or {}).get("run_id", path.stem)
    joint_names = (document or {}).get("joint_names") or orjson.loads(
        trials[0].layout.get("joint_names", "[]"))

    rows = []
    for log in trials:
        row = summary_for(log, config, run_id)
        row.update(task=log.task, file=str(log.path), recovered=log.recovered)
        rows.append(row)
    tasks = list(dict.fromkeys(row["task"] for row in rows))

    verification = None
    if args.verify:
        _same_law(document, "--verify", path)
        verification = verify(trials, _needs_config(config, "--verify", path),
                              run.interrupted if run is not None else None, document)
    if args.drive:
        deviation = drive(trials, _needs_config(config, "--drive", path), args.drive)
        for row in rows:
            row["drive_max_deviation_deg"] = deviation.get(row["trial"])
    # A lockstep clock never waits: its lateness is zero by construction and not worth showing.
    # A lone trial file has no run.json to say which clock ran it; its lateness does.
    realtime = (config.loop.clock == "realtime" if config is not None
                else any(bool(t.record.lateness_ns[: t.record.ticks_done].any()) for t in trials))
    figures = []
    if args.plots:
        tolerance = config.learning.tolerance if config is not None else _logged_tolerance(trials)
        figures = plots(
            trials, joint_names, Path(args.plots), tolerance=tolerance,
            torque_limit=list(config.arm.limits.torque) if config is not None else None,
            realtime=realtime, run_id=str(run_id),
        )
    exit_code = EXIT_OK if verification is None or verification.ok else EXIT_NOT_CONVERGED

    recovered = [r for r in rows if r["recovered"]]
    if args.json:
        for row in rows:
            print(orjson.dumps(row).decode())
        final: dict[str, Any] = {"run": run_id, "trials": len(rows), "path": str(path),
                                 "recovered": [r["trial"] for r in recovered],
                                 "unreadable": [str(f) for f, _ in (run.unreadable if run
                                                                    else [])]}
        if verification is not None:
            final["verified"] = verification.ok
            final["verified_trials"] = verification.checked
            final["bit_for_bit"] = verification.bit_for_bit
            final["within_tolerance"] = verification.within_tolerance
            final["tolerance"] = VERIFY_TOLERANCE
            largest = verification.largest
            final["largest_difference"] = None if largest is None else {
                "trial": largest.trial, "field": largest.field, "tick": largest.tick,
                "relative": largest.relative}
            final["mismatch"] = None if verification.mismatch is None else {
                "trial": verification.mismatch.trial, "field": verification.mismatch.field,
                "tick": verification.mismatch.tick, "file": verification.mismatch.file,
                "message": str(verification.mismatch)}
        if figures:
            final["plots"] = [str(p) for p in figures]
        final["exit_code"] = exit_code
        print(orjson.dumps(final).decode())
    else:
        of = f" of {len(tasks)} tasks ({', '.join(tasks)})" if len(tasks) > 1 else ""
        print(f"run {run_id}: {len(rows)} trial(s){of} in {path}")
        for r in recovered:
            print(f"note: {Path(r['file']).name} was never finished (killed run); "
                  f"recovered {r['ticks']} ticks from its complete chunks")
        for kept in run.interrupted if run is not None else []:
            print(f"note: {kept.path.name} holds the {kept.record.ticks_done} ticks of trial "
                  f"{kept.trial} recovered after a kill; the run resumed and re-ran it")
        if len(tasks) > 1:  # a cycle: each task's trials in a table of its own
            for name in tasks:
                own = [r for r in rows if r["task"] == name]
                print(f"task {name}: {len(own)} trial(s)")
                print(format_table(own, joint_names, realtime=realtime))
        else:
            print(format_table(rows, joint_names, realtime=realtime))
        if verification is not None:
            if verification.ok:
                print(f"verify: ok, {_verified(verification)}"
                      + (f"; skipped {sorted(verification.skipped)}" if verification.skipped
                         else ""))
            else:
                print(f"verify: FAILED: {verification.mismatch} (beyond the tolerance, "
                      f"{VERIFY_TOLERANCE:g} of the field's scale)")
        for figure in figures:
            print(f"plot: {figure}")

    if args.foxglove is not None:
        if run is None:
            raise LogFileError(f"{path}: --foxglove needs the run folder's run.json")
        from runtime.foxglove.replay import serve_run

        # With --publish too, the same replay drives Zenoh status alongside.
        served = serve_run(run, args.foxglove or None, zenoh=args.publish,
                           wait=getattr(args, "wait", None), loop=getattr(args, "loop", False))
        if served != EXIT_OK and exit_code == EXIT_OK:
            exit_code = served
    elif args.publish:
        try:
            from runtime.status.replay import publish_run
        except ImportError as exc:
            raise BadInput(f"--publish: Zenoh status is not available ({exc})") from exc
        if run is None:
            raise LogFileError(f"{path}: --publish needs the run folder's run.json")
        published = publish_run(run, args)
        if isinstance(published, int) and published != EXIT_OK and exit_code == EXIT_OK:
            exit_code = published
    return exit_code
