"""``malc paper [--example 1|2] [--json] [--figures DIR]``: reproduce the paper's examples.

Human output: a line per iteration on stderr while the examples run, then on stdout for each
example and law the table of the maximum absolute error per component and iteration, the
iteration at which the tolerance is met, and the paper's claim beside it. ``--json`` prints one
object ``{"examples": [...]}`` (DESIGN.md). Exit 0 when every MAC run met its tolerance, else 1.
"""

from __future__ import annotations

import argparse
import json
import sys

from runtime.errors import EXIT_NOT_CONVERGED, EXIT_OK
from runtime.paper.examples import ExampleResult, run_examples


def _progress(result: ExampleResult, k: int) -> None:
    pairs = zip(result.components, result.max_abs_error[k], strict=True)
    errors = ", ".join(f"{name} {e:.3g}" for name, e in pairs)
    print(
        f"example {result.example} {result.law}: iteration {k}: max |e| {errors}",
        file=sys.stderr,
        flush=True,
    )


def format_result(result: ExampleResult) -> str:
    """The table of one example and law, with the tolerance met and the paper's claim."""
    header = "  k  " + "".join(f"{'max |e| ' + c:>18}" for c in result.components)
    lines = [
        f"Example {result.example}, law {result.law} (tolerance {result.tolerance:.4g})",
        header,
    ]
    for k, errors in enumerate(result.max_abs_error):
        within = "  within" if max(errors) <= result.tolerance else ""
        lines.append(f"{k:3d}  " + "".join(f"{e:18.3e}" for e in errors) + within)
    met = result.iterations_to_tolerance
    ran, last = len(result.max_abs_error) - 1, max(result.max_abs_error[-1])
    lines.append(
        f"  tolerance met at iteration: {met}"
        if met is not None
        else f"  tolerance not met in {ran} iterations (max |e| {last:.3g} at the last)"
    )
    lines.append(f"  paper: {result.paper_claim}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.figures:
        from runtime.paper.figures import prepare_folder

        prepare_folder(args.figures)  # a bad folder fails at once, not after the runs
    results = run_examples(args.example, progress=None if args.json else _progress)
    if args.figures:
        from runtime.paper.figures import write_figures

        paths = write_figures(results, args.figures)
        if not args.json:
            print(f"figures: {', '.join(str(p) for p in paths)}", file=sys.stderr)
    if args.json:
        print(json.dumps({"examples": [r.to_json() for r in results]}))
    else:
        print("\n\n".join(format_result(r) for r in results))
    mac_met = all(r.iterations_to_tolerance is not None for r in results if r.law == "mac")
    return EXIT_OK if mac_met else EXIT_NOT_CONVERGED
