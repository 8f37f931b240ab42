"""``malc check [CONFIG]``: validate without moving anything, and estimate convergence.

For a linear-plant document (a ``[linear_plant]`` table, e.g. the packaged ``paper-example-1``)
it prints the estimate of the paper's condition (14), ``rho = ||I - L PM S||`` on the lifted
system, and whether it is below 1. For a run configuration it validates every section, samples
the task (each task of a cycle, each reported on its own) and checks it against the arm's
limits (exactly what ``malc run`` does before the arm moves), builds the learner's first plan
and checks it against the plan bounds (``runtime.learning.guard``), and builds the law's lifted
learning map on the arm as the drivers drive it (``runtime.learning.convergence``): its
spectral radius (does the law converge, bounded for ever?) and its norm (does every trial
shrink the correction?).

It also builds the driver from the config without opening it (so the mit-can driver's checks
of motor ids, models and protocol ranges run) and checks the status endpoints.

``--limits`` stops before the learning map: the config, the task and the first plan against the
arm's limits (a URDF arm's from its URDF), in a second or two rather than the map's tens of
seconds.

Exit 0 when the config is valid and its law converges (for a linear plant, ``rho < 1``), 1 when
it does not (for a linear plant, when ``S`` does not contract), 2 for bad input, a task out of
the limits or a first plan out of bounds.
"""

from __future__ import annotations

import argparse
import math
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from runtime.config import config_from_dict, document_folder, read_config_document
from runtime.errors import EXIT_NOT_CONVERGED, EXIT_OK, BadInput

if TYPE_CHECKING:
    from runtime.control.preflight import TaskPreflight

DESCRIPTION = """\
Validate a config, sample its task and check it against the arm's limits, as
malc run does before anything moves; for a linear plant, estimate the paper's
condition (14).
"""

EPILOG = """\
examples:
  malc check my-arm.toml
  malc check my-arm.toml --limits   its limits only, no convergence estimate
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
                        help="the config, task and first plan against the arm's limits only: "
                        "no convergence estimate (seconds, not tens of seconds)")


def main(args: argparse.Namespace) -> int:
    data, source = read_config_document(args.config)
    from runtime.paper.condition import check_linear_plant, format_check, is_linear_plant

    if is_linear_plant(data):
        if getattr(args, "limits", False):
            raise BadInput(f"--limits: {source} is a linear plant, it has no arm limits")
        report = check_linear_plant(data, source)
        print(orjson.dumps(report).decode() if args.json else format_check(report))
        return EXIT_OK if report["contracts"] else EXIT_NOT_CONVERGED

    config = config_from_dict(data, source=source, base=document_folder(source))
    from runtime.control.preflight import preflight
    from runtime.learning.convergence import format_arm_check

    # What ``malc run`` checks before it opens anything, by the same function: every task, its
    # learner and first plan, the driver's own settings and capabilities, the endpoints.
    checked = preflight(config)
    cycle = len(checked.tasks) > 1
    estimate = not getattr(args, "limits", False)  # --limits: the limits only, no learning map
    tasks = {name: _task_report(task, cycle, args.compare, estimate)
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
    }
    if cycle:
        report.update(cycle=config.cycle_order, tasks=tasks)
    converges = all(task["learning_map"] is None or task["learning_map"]["converges"] is not False
                    for task in tasks.values())
    if args.json:
        print(orjson.dumps(report).decode())
        return EXIT_OK if converges else EXIT_NOT_CONVERGED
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
        if task["learning_map"] is None:
            continue
        for line in format_arm_check(task["learning_map"]):
            print(line)
    return EXIT_OK if converges else EXIT_NOT_CONVERGED


def _task_report(task: TaskPreflight, cycle: bool, compare: bool, estimate: bool
                 ) -> dict[str, Any]:
    """One task's part of the report: its path's length and demands, its first plan's peak,
    its law's learning map (``check_arm``; None without ``estimate``), and what a recorded
    path's file held."""
    from runtime.control.preflight import TaskRefused
    from runtime.learning.convergence import check_arm
    from runtime.paths.recorded import RecordedPath

    first = task.guard.first()
    if first.plan is None:
        where = f"task {task.name}: " if cycle else ""
        raise TaskRefused(f"{where}plan refused before anything moved: {first.reason}")
    config, desired = task.config, task.desired
    report = {
        "task": config.task.kind,
        "duration_s": float(desired.t[-1]),
        "ticks": desired.ticks,
        **task.demands,
        "first_plan_peak_tau_ff": np.abs(first.plan.tau_ff).max(axis=0).tolist(),
        "learning_map": check_arm(config, desired, task.learner, compare=compare)
        if estimate else None,
    }
    if isinstance(desired, RecordedPath):
        report["recording"] = {
            "file": desired.source, "samples": desired.samples,
            "sample_rate_hz": desired.sample_rate_hz,
            "cutoff_hz": config.task.recorded.cutoff_hz,
            "largest_change_deg": math.degrees(desired.change),
        }
    return report
