"""``malc check [CONFIG]``: validate without moving anything, and predict the run.

For a linear-plant document (a ``[linear_plant]`` table, e.g. the packaged ``paper-example-1``)
it prints the estimate of the paper's condition (14), ``rho = ||I - L PM S||`` on the lifted
system, and whether it is below 1. For a run configuration it checks what ``malc run`` checks
before the arm moves (``runtime.control.preflight``: every section, the task against the arm's
limits (each task of a cycle, each reported on its own), every hold's discrete-time stability,
the learner's first plan against the plan bounds, the driver's own settings, the status
endpoints), then predicts the run
(``runtime.control.prediction``): its trials on the arm as the driver drives it, the error's rate
per trial, the torque against the limit, and the learning map's spectral radius
(``runtime/learning/CHECK.md``). ``--limits`` stops after the checks.

Exit 0 when the config is valid and the run is predicted to converge (for a linear plant,
``rho < 1``), 1 when it is not (for a linear plant, when ``S`` does not contract), 2 for bad
input, a task out of the limits, an unstable hold or a first plan out of bounds.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from runtime.config import config_from_dict, document_folder, read_config_document
from runtime.errors import EXIT_NOT_CONVERGED, EXIT_OK, BadInput

if TYPE_CHECKING:
    from runtime.control.preflight import Preflight, TaskPreflight

DESCRIPTION = """\
Validate a config, sample its task and check it against the arm's limits and
every hold's discrete-time stability, as malc run does before anything moves;
then predict the run: its trials on the arm linearised as the driver drives it
(the error per trial, its rate, the torque against the limit) and the learning
map's spectral radius. For a linear plant, estimate the paper's condition (14).
"""

EPILOG = """\
examples:
  malc check my-arm.toml
  malc check my-arm.toml --limits   the limits and the holds only: no prediction
  malc check my-arm.toml --tune     also the learning gain and Q-filter predicted best
  malc check paper-example-1    rho = ||I - L PM S|| for the paper's Example 1
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc check``'s arguments."""
    parser.add_argument("config", nargs="?", metavar="CONFIG",
                        help="TOML file or packaged config name (default: default)")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    parser.add_argument("--compare", action="store_true",
                        help="also the paper's law as published, on the same arm (slower)")
    parser.add_argument("--limits", action="store_true",
                        help="the config, the task, the holds and the first plan against the "
                        "arm's limits only: no prediction of the run (seconds, not tens of "
                        "seconds)")
    parser.add_argument("--tune", action="store_true",
                        help="also predict the run with lower learning gains and Q-filter "
                        "cut-offs, and name the best pair (a prediction each: a minute on a "
                        "7-joint arm)")


def main(args: argparse.Namespace) -> int:
    data, source = read_config_document(args.config)
    from runtime.paper.condition import check_linear_plant, format_check, is_linear_plant

    tune = getattr(args, "tune", False)
    if tune and getattr(args, "limits", False):
        raise BadInput("--tune: predicts the run, which --limits leaves out; give one of them")
    if is_linear_plant(data):
        if getattr(args, "limits", False):
            raise BadInput(f"--limits: {source} is a linear plant, it has no arm limits")
        if tune:
            raise BadInput(f"--tune: {source} is a linear plant (the paper's condition), it "
                           "has no run to predict")
        report = check_linear_plant(data, source)
        print(orjson.dumps(report).decode() if args.json else format_check(report))
        return EXIT_OK if report["contracts"] else EXIT_NOT_CONVERGED

    config = config_from_dict(data, source=source, base=document_folder(source))
    from runtime.control.preflight import preflight

    # What ``malc run`` checks before it opens anything, by the same function: every task, the
    # holds, the learners and their first plans, the driver's settings and capabilities, the
    # endpoints.
    checked = preflight(config)
    cycle = len(checked.tasks) > 1
    predict = not getattr(args, "limits", False)  # --limits: the checks only, no prediction
    tasks = {name: _task_report(checked, task, cycle, args.compare, predict, tune)
             for name, task in checked.tasks.items()}
    report = {
        "config": source,
        "valid": True,
        "arm": config.arm.name,
        "driver": config.driver.name,
        "plane": config.arm.plane,
        "law": config.learning.law,
        "model": config.model.kind,
        "tolerance_deg": config.learning.tolerance_deg,
        "torque_limit": list(config.arm.limits.torque),
        # the first task's (a plain [task]'s) figures at the top, as they always were
        **tasks[config.cycle_order[0]],
        "holds": checked.holds.to_dict(),
    }
    if cycle:
        report.update(cycle=config.cycle_order, tasks=tasks)
    converges = all(task["prediction"] is None or task["prediction"]["converges"]
                    for task in tasks.values())
    code = EXIT_OK if converges else EXIT_NOT_CONVERGED
    if args.json:
        print(orjson.dumps(report, option=orjson.OPT_SERIALIZE_NUMPY).decode())
        return code
    names = config.arm.joints

    def row(label: str, values: list[float], unit: str, scale: float = 1.0) -> str:
        cells = "  ".join(f"{n} {v * scale:8.3f}" for n, v in zip(names, values, strict=True))
        return f"  {label:<24}{cells} {unit}"

    print(f"{source}: valid")
    print(
        f"  arm {config.arm.name} ({config.arm.plane} plane), driver {config.driver.name}, "
        f"{config.loop.rate_hz:g} Hz {config.loop.clock}"
        + (f"; a cycle of {', '.join(config.cycle_order)}" if cycle else "")
    )
    limits = config.arm.limits
    for name, task in tasks.items():
        which = f"task {name} ({task['task']})" if cycle else f"task {task['task']}"
        print(
            f"  {which}: {task['duration_s']:.3f} s, {task['ticks']} ticks; "
            f"law {config.learning.law}, model {config.model.kind}, "
            f"tolerance {config.learning.tolerance_deg:g} deg"
        )
        if "recording" in task:
            rec = task["recording"]
            print(f"  recorded in {rec['file']}: {rec['samples']} samples at "
                  f"{rec['sample_rate_hz']:.4g} Hz, smoothed at {rec['cutoff_hz']:g} Hz (the "
                  f"smoothing moved a position by {rec['largest_change_deg']:.3g} deg at most)")
        print(row("position min", list(limits.position_min), "deg", 180 / math.pi))
        print(row("position max", list(limits.position_max), "deg", 180 / math.pi))
        print(row("peak position", task["peak_position"], "deg", 180 / math.pi))
        print(row("velocity limit", list(limits.velocity), "rad/s"))
        print(row("peak velocity", task["peak_velocity"], "rad/s"))
        print(row("peak torque (model)", task["peak_torque"], "N m"))
        print(row("torque limit", list(config.arm.limits.torque), "N m"))
        print(row("first plan peak tau_ff", task["first_plan_peak_tau_ff"], "N m"))
        print(f"  the task{' ' + name if cycle else ''} and the first plan are within the arm's "
              "limits; nothing moved")
        if name == config.cycle_order[0]:
            for line in _hold_lines(report["holds"], names):
                print(line)
        if task["prediction"] is None:
            continue
        from runtime.control.prediction import format_arm_check

        for line in format_arm_check(task["prediction"], config.learning.tolerance_deg):
            print(line)
        if task.get("tuning") is not None:
            from runtime.control.tuning import format_tuning

            for line in format_tuning(task["tuning"]):
                print(line)
    return code


def _task_report(checked: Preflight, task: TaskPreflight, cycle: bool, compare: bool,
                 predict: bool, tune: bool = False) -> dict[str, Any]:
    """One task's part of the report: its path's length and demands, its first plan's peak,
    the run's prediction on it (``runtime.control.prediction.check_arm``; None without
    ``predict``), with ``tune`` the gains and cut-offs tried (``runtime.control.tuning``), and
    what a recorded path's file held."""
    from runtime.control.preflight import TaskRefused
    from runtime.learning.guard import make_guard
    from runtime.paths.recorded import RecordedPath

    first = task.guard.first()
    if first.plan is None:
        where = f"task {task.name}: " if cycle else ""
        raise TaskRefused(f"{where}plan refused before anything moved: {first.reason}")
    config, desired, learner = task.config, task.desired, task.learner
    prediction = None
    if predict:
        from runtime.control.prediction import check_arm

        names = config.arm.joints
        prediction = check_arm(
            config, desired, learner, lambda: make_guard(config, learner, desired, names),
            compare=compare, plant=checked.plant, model=checked.model,
            capabilities=checked.driver.capabilities(),
        )
    tuning = None
    if tune:
        from runtime.control.tuning import tune_learning

        where = f"task {task.name}: " if cycle else ""
        tuning = tune_learning(
            config, desired, learner, plant=checked.plant, model=checked.model,
            capabilities=checked.driver.capabilities(),
            progress=lambda line: print(f"malc check: {where}{line}", file=sys.stderr,
                                        flush=True),
        )
    report = {
        "task": config.task.kind,
        "duration_s": float(desired.t[-1]),
        "ticks": desired.ticks,
        **task.demands,
        "first_plan_peak_tau_ff": np.abs(first.plan.tau_ff).max(axis=0).tolist(),
        "prediction": prediction,
        "tuning": tuning,
    }
    if isinstance(desired, RecordedPath):
        report["recording"] = {
            "file": desired.source, "samples": desired.samples,
            "sample_rate_hz": desired.sample_rate_hz,
            "cutoff_hz": config.task.recorded.cutoff_hz,
            "largest_change_deg": math.degrees(desired.change),
        }
    return report


def _hold_lines(holds: dict, names: list[str]) -> list[str]:
    """One line for the holds: stable, with the joint closest to its edge; or why not known."""
    integration = holds["integration"]
    if integration is None:
        return ["  holds: not checked (the driver's inner loop is its own)"]
    closest = None
    for hold, found in holds["holds"].items():
        for joint in found["joints"]:
            share = joint["kd"] / joint["kd_max_alone"] if joint["kd_max_alone"] > 0 else math.inf
            if closest is None or share > closest[0]:
                closest = (share, hold, joint)
    line = f"  holds stable at {integration['what']}"
    if closest is not None:
        share, hold, joint = closest
        line += (f"; the closest to its edge: {joint['joint']} kd {joint['kd']:g} of "
                 f"{joint['kd_max_alone']:.3g} N m s/rad ({hold}, inertia "
                 f"{joint['inertia']:.3g} kg m^2)")
    return [line]
