"""``malc bench [--json] [--quick] [--section NAME] [--soak [--soak-trials N] [--soak-case NAME]]``.

The runtime's paths side by side.

``--soak`` runs instead the learning law's long runs (``runtime.bench.soak``): N trials (1000 by
default) in lockstep on every packaged two-link arm and on plants unlike their model, a table of
how each converged and stayed; ``--soak-case NAME`` (repeatable) runs the cases named instead,
the packaged 7-joint arms among them.


Every comparison is measured in the same run, one right after the other, so the ratios hold on
a shared machine where absolute numbers drift. ``--quick`` runs each part for a few seconds
(a smoke check); the default runs the real-time loop for 60 s as the targets state
(runtime/bench/BENCH.md).
``--section NAME`` (repeatable) runs only the sections named.

After the sections come the verdicts: every figure with a target (``runtime.bench.suite.TARGETS``),
its value, and whether it met the target; then every figure not met on a line of its own, saying
who missed it and why: the host (the bare loop beside a real-time figure missed too, or the load
average was above the CPUs while its section ran) or malc (what in malc sets that figure).
``--json`` prints one object with every number, the host's CPUs and load per section, and a
``verdicts`` list. Exit 0 once the measurements ran: a missed target is a finding, not a
failure of the command.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import Any

import orjson

from runtime.bench import suite as bench

DESCRIPTION = """\
Measure each path side by side in one run, and judge every figure against its
target.
"""

EPILOG = """\
examples:
  malc bench --quick    a few seconds per part
  malc bench --json     every number, and the verdicts
  malc bench --section can_process   only the CAN path with the motors in their
                        own process, beside the same motors in the driver's
  malc bench --soak     1000 lockstep trials on each two-link case (default, waypoints,
                        can-emulated, paper-example-2, the perturbed plants)
  malc bench --soak --soak-case panda --soak-trials 200
                        a 7-joint arm, by name (not in the default set: 1000 of its
                        trials take about an hour)
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc bench``'s arguments."""
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    parser.add_argument("--quick", action="store_true", help="short runs (seconds, not minutes)")
    parser.add_argument("--section", action="append", metavar="NAME",
                        help="run only this section (repeatable): a name as the output heads "
                        "it, e.g. can_process")
    parser.add_argument("--soak", action="store_true",
                        help="the learning law's long runs instead: the packaged two-link arms "
                        "and plants unlike their model, N trials each in lockstep")
    parser.add_argument("--soak-trials", type=int, metavar="N",
                        help="--soak: trials per case (default 1000)")
    parser.add_argument("--soak-case", action="append", metavar="NAME",
                        help="--soak: run this case instead of the default set (repeatable); "
                        "the 7-joint iiwa, panda and iiwa-circle run only when named")


def main(args: argparse.Namespace) -> int:
    if getattr(args, "soak", False):
        return _soak(args)
    given = [flag for flag, name in (("--soak-case", "soak_case"), ("--soak-trials", "soak_trials"))
             if getattr(args, name, None) is not None]
    if given:
        from runtime.errors import BadInput

        # Without --soak they would be ignored, and the whole bench run instead.
        raise BadInput(f"{', '.join(given)}: only with --soak")
    config = bench.bench_config()
    seven = bench.seven_joint_config()
    if args.quick:
        loop_s, side_s, ticks, can_s = 3.0, 2.0, 3000, 2.0
    else:
        loop_s, side_s, ticks, can_s = 60.0, 20.0, 20000, 10.0
    sections = {
        "tick_cost": lambda: bench.bench_tick_cost(config, ticks),
        "lockstep": lambda: bench.bench_lockstep(config, ticks),
        "loop": lambda: bench.bench_loop(config, loop_s),
        "logging": lambda: bench.bench_logging(config, side_s),
        "status": lambda: bench.bench_status(config, side_s),
        "cell": lambda: bench.bench_cell(config, side_s),
        "foxglove": lambda: bench.bench_foxglove(config, side_s),
        "can": lambda: _can(can_s),
        "can_process": lambda: _can_process(can_s, config),
        "tick_cost_7": lambda: bench.bench_tick_cost(seven, ticks),
        "lockstep_7": lambda: bench.bench_lockstep(seven, ticks),
        "learning_update_7": lambda: bench.bench_learning_update(seven, rounds=1 if args.quick
                                                                 else 3),
    }
    chosen = getattr(args, "section", None) or list(sections)
    unknown = [name for name in chosen if name not in sections]
    if unknown:
        from runtime.errors import BadInput

        raise BadInput(f"--section: no section {unknown[0]!r} (known: {', '.join(sections)})")
    results: dict[str, Any] = {"quick": bool(args.quick)}
    host: dict[str, Any] = {"cpus": len(os.sched_getaffinity(0)), "load": {}}
    for name in chosen:
        run = sections[name]
        print(f"malc bench: {name} ...", file=sys.stderr, flush=True)
        before = os.getloadavg()[0]
        results[name] = run()
        # The busier of the section's ends (a 1-minute average lags the load it measures).
        host["load"][name] = max(before, os.getloadavg()[0])
        if not args.json:
            print(format_section(name, results[name]), flush=True)
    results["host"] = host
    results["verdicts"] = bench.verdicts(results)
    if args.json:
        print(orjson.dumps(results, option=orjson.OPT_SERIALIZE_NUMPY, default=float).decode())
    else:
        print(format_verdicts(results["verdicts"]))
    return 0


def _soak(args: argparse.Namespace) -> int:
    """``--soak``: the long runs of ``runtime.bench.soak``, a line per case as each ends."""
    from runtime.bench.soak import DEFAULT_TRIALS, cases_named, format_soak, meets_acceptance, soak
    from runtime.errors import BadInput

    trials = args.soak_trials or DEFAULT_TRIALS
    if trials < 1:
        raise BadInput(f"--soak-trials: must be at least 1, got {trials}")
    cases = cases_named(args.soak_case) if getattr(args, "soak_case", None) else None

    def progress(result: dict[str, Any]) -> None:
        verdict = "meets" if meets_acceptance(result) else "does NOT meet"
        print(f"malc bench: soak {result['case']}: {result['trials']} trials, worst after "
              f"trial 12 {result['worst_after_deg']} deg: {verdict} the acceptance",
              file=sys.stderr, flush=True)

    print(f"malc bench: soak, {trials} trials per case in lockstep ...", file=sys.stderr,
          flush=True)
    results = soak(trials, cases, on_result=progress)
    for result in results:
        result["meets_acceptance"] = meets_acceptance(result)
    if args.json:
        print(orjson.dumps({"soak": results, "trials": trials}).decode())
    else:
        print(format_soak(results))
    return 0


def format_verdicts(verdicts: list[dict[str, Any]]) -> str:
    """The targets as a table: figure, target, measured value, met or not met; then each one
    not met on a line of its own: who missed it (the host or malc) and why."""
    width = max(len(v["figure"]) for v in verdicts) if verdicts else 10
    lines = ["verdicts:", f"  {'figure':<{width}}  {'target':>12}  {'measured':>12}  verdict"]
    missed = [v for v in verdicts if not v["met"]]
    for v in verdicts:
        unit = f" {v['unit']}" if v["unit"] else ""
        verdict = "met" if v["met"] else f"NOT MET ({v.get('blame') or 'malc'})"
        lines.append(f"  {v['figure']:<{width}}  {v['target'] + unit:>12}  "
                     f"{_fmt(v['value']) + unit:>12}  {verdict}")
    lines.append(f"{len(verdicts) - len(missed)} of {len(verdicts)} met"
                 + (":" if missed else ""))
    for v in missed:
        lines.append(f"  NOT MET ({v.get('blame') or 'malc'}): {v['figure']}: {v['note']}")
    return "\n".join(lines)


def _can(seconds: float) -> dict[str, Any]:
    from runtime.bench.can_path import bench_can

    # One after the other in one run: 2 and 6 motors on one bus, the 7-joint arm's 7 motors on
    # two (4 + 3, iiwa-can-emulated's layout).
    results = {f"motors_{n}": bench_can(n, seconds) for n in (2, 6)}
    results["motors_7_buses_2"] = bench_can(7, seconds, buses=2)
    return results


def _can_process(seconds: float, config: Any) -> dict[str, Any]:
    from runtime.bench.can_process import bench_can_process

    # The motors in their own process beside the same motors in the driver's, alternating;
    # the loop scheduled as malc run schedules it.
    return bench_can_process(seconds, priority=config.loop.realtime_priority,
                             cpu=config.loop.cpu)


def format_section(name: str, data: object, indent: str = "  ") -> str:
    lines = [f"{name}:"]

    def walk(obj: object, prefix: str) -> None:
        if isinstance(obj, dict):
            for key, value in obj.items():
                if isinstance(value, dict):
                    lines.append(f"{prefix}{key}:")
                    walk(value, prefix + indent)
                else:
                    lines.append(f"{prefix}{key:<32} {_fmt(value)}")

    walk(data, indent)
    return "\n".join(lines)


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)
