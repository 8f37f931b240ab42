"""``malc check [CONFIG]``: validate without moving anything, and predict the run.

For a linear-plant document (a ``[linear_plant]`` table, e.g. the packaged ``paper-example-1``)
it prints the estimate of the paper's condition (14), ``rho = ||I - L PM S||`` on the lifted
system, and whether it is below 1. For a run configuration it checks what ``malc run`` checks
before the arm moves (``runtime.control.preflight``: every section, the task against the arm's
limits, every hold's discrete-time stability, the learner's first plan against the plan bounds, the
driver's own settings, the status endpoints), then predicts the run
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

import numpy as np
import orjson

from runtime.config import config_from_dict, document_folder, read_config_document
from runtime.errors import EXIT_NOT_CONVERGED, EXIT_OK, BadInput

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
    from runtime.control.preflight import TaskRefused, preflight

    # What ``malc run`` checks before it opens anything, by the same function: the task, the
    # holds, the learner and its first plan, the driver's settings and capabilities, endpoints.
    checked = preflight(config)
    desired, demands, learner = checked.desired, checked.demands, checked.learner
    first = checked.guard.first()
    if first.plan is None:
        raise TaskRefused(f"plan refused before anything moved: {first.reason}")
    plan = first.plan
    report = {
        "config": source,
        "valid": True,
        "arm": config.arm.name,
        "driver": config.driver.name,
        "plane": config.arm.plane,
        "task": config.task.kind,
        "duration_s": float(desired.t[-1]),
        "ticks": desired.ticks,
        "law": config.learning.law,
        "model": config.model.kind,
        "tolerance_deg": config.learning.tolerance_deg,
        **demands,
        "torque_limit": list(config.arm.limits.torque),
        "first_plan_peak_tau_ff": np.abs(plan.tau_ff).max(axis=0).tolist(),
        "holds": checked.holds.to_dict(),
        "prediction": None,
    }
    if not getattr(args, "limits", False):
        from runtime.control.prediction import check_arm
        from runtime.learning.guard import make_guard

        names = config.arm.joints
        report["prediction"] = check_arm(
            config, desired, learner, lambda: make_guard(config, learner, desired, names),
            compare=args.compare, plant=checked.plant, model=checked.model,
            capabilities=checked.driver.capabilities(),
        )
    prediction = report["prediction"]
    converges = prediction is None or prediction["converges"]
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
    )
    print(
        f"  task {config.task.kind}: {desired.t[-1]:.3f} s, {desired.ticks} ticks; "
        f"law {config.learning.law}, model {config.model.kind}, "
        f"tolerance {config.learning.tolerance_deg:g} deg"
    )
    limits = config.arm.limits
    print(row("position min", list(limits.position_min), "deg", 180 / math.pi))
    print(row("position max", list(limits.position_max), "deg", 180 / math.pi))
    print(row("peak position", demands["peak_position"], "deg", 180 / math.pi))
    print(row("velocity limit", list(limits.velocity), "rad/s"))
    print(row("peak velocity", demands["peak_velocity"], "rad/s"))
    print(row("peak torque (model)", demands["peak_torque"], "N m"))
    print(row("torque limit", list(config.arm.limits.torque), "N m"))
    print(row("first plan peak tau_ff", report["first_plan_peak_tau_ff"], "N m"))
    print("  the task and the first plan are within the arm's limits; nothing moved")
    for line in _hold_lines(report["holds"], names):
        print(line)
    if prediction is not None:
        from runtime.control.prediction import format_arm_check

        for line in format_arm_check(prediction, config.learning.tolerance_deg):
            print(line)
    return code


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
