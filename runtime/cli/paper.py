"""``malc paper [--example 1|2] [--json] [--figures DIR]``: reproduce the paper's examples.

The method and the two examples, with the OCR faults of the source corrected, are in
``runtime/paper/PAPER.md``.

Human output is one table per example and law on stdout, printed row by row as the iterations
run (so it is also the progress): the maximum absolute error of each state component per
iteration k, marked where it is within the tolerance, then the iteration at which the tolerance
is met with the paper's claim beside it. Each number is printed once. Example 1's states have
no unit in the paper; Example 2's are joint angles in rad. ``--json`` prints one object
``{"examples": [...]}`` (runtime/DESIGN.md, Command line) and nothing else on stdout; its
``zero_order_hold`` list holds the same runs under the drivers' hold, and malc's default law on
Example 2. Then both holds side by side. ``--iterations N`` runs Example 2 on for N updates
past its tolerance, to show what each law does once it has converged. Exit 0 when every MAC
run met its tolerance under the paper's hold, else 1.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from runtime.errors import EXIT_NOT_CONVERGED, EXIT_OK
from runtime.paper.examples import ExampleResult, run_examples

COLUMN = 22


DESCRIPTION = """\
Run the paper's Example 1 (a linear time-varying plant, MAC against Arimoto's
law) and Example 2 (the two-link arm, MAC), printing the max absolute error per
component and iteration beside the paper's claims (runtime/paper/PAPER.md).
"""

EPILOG = """\
examples:
  malc paper                    both examples, a table per example and law
  malc paper --example 2 --json
  malc paper --figures fig/     also the paper's Figs. 1, 2 and 4 as PNG

exit 0 when every MAC run meets its tolerance, else 1
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc paper``'s arguments."""
    parser.add_argument("--example", type=int, choices=(1, 2), help="only this example")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout")
    parser.add_argument("--figures", metavar="DIR", help="write PNG figures into DIR")
    parser.add_argument("--iterations", type=int, metavar="N",
                        help="run Example 2 for N updates, on past its tolerance")


def unit(result: ExampleResult) -> str:
    """The unit of the example's state components (Example 1's are plain numbers)."""
    return "rad" if result.example == 2 else ""


def tolerance_text(result: ExampleResult) -> str:
    if result.example == 2:
        return f"{result.tolerance:.4g} rad ({math.degrees(result.tolerance):.3g} deg)"
    return f"{result.tolerance:.4g}"


def table_head(result: ExampleResult) -> str:
    """The title and column heads of one example and law's table."""
    suffix = f" ({unit(result)})" if unit(result) else ""
    heads = "".join(f"{'max |e| ' + c + suffix:>{COLUMN}}" for c in result.components)
    return (f"Example {result.example}, law {result.law}, tolerance {tolerance_text(result)}\n"
            f"{'k':>4}{heads}")


def table_row(result: ExampleResult, k: int) -> str:
    errors = result.max_abs_error[k]
    within = "  within tolerance" if max(errors) <= result.tolerance else ""
    return f"{k:4d}" + "".join(f"{e:{COLUMN}.3e}" for e in errors) + within


def table_foot(result: ExampleResult) -> str:
    """Where the tolerance was met, and the paper's claim beside it."""
    met = result.iterations_to_tolerance
    ran = len(result.max_abs_error) - 1
    outcome = (f"tolerance met at iteration {met}" if met is not None
               else f"tolerance not met in {ran} iterations")
    return f"  {outcome}\n  the paper: {result.paper_claim}"


def format_result(result: ExampleResult) -> str:
    """The whole table of one example and law, as ``malc paper`` prints it."""
    rows = [table_row(result, k) for k in range(len(result.max_abs_error))]
    return "\n".join([table_head(result), *rows, table_foot(result)])


class TablePrinter:
    """Prints each example's table on stdout one row per iteration, as the iterations run."""

    def __init__(self) -> None:
        self.current: ExampleResult | None = None

    def __call__(self, result: ExampleResult, k: int) -> None:
        if result is not self.current:
            self.finish()
            print(table_head(result), flush=True)
            self.current = result
        print(table_row(result, k), flush=True)

    def finish(self) -> None:
        if self.current is not None:
            print(table_foot(self.current) + "\n", flush=True)
            self.current = None


def _outcome(result: ExampleResult) -> str:
    met = result.iterations_to_tolerance
    last = ", ".join(f"{c} {e:.2g}" for c, e in
                     zip(result.components, result.max_abs_error[-1], strict=True))
    ran = len(result.max_abs_error) - 1
    reached = f"within tolerance at {met}" if met is not None else "never within tolerance"
    return f"{reached}; after {ran}: {last}"


def format_holds(first: list[ExampleResult], zero: list[ExampleResult]) -> str:
    """Both holds side by side: where each met its tolerance, and its error at the end."""
    lines = ["Both holds: the first-order hold is the paper's continuous input, the zero-order "
             "hold is what the drivers apply (a command held for its tick)"]
    for a in first:
        b = next(r for r in zero if (r.example, r.law, r.settings) == (a.example, a.law,
                                                                         a.settings))
        lines.append(f"  Example {a.example}, {a.law}, the paper's law")
        lines.append(f"    first-order hold: {_outcome(a)}")
        lines.append(f"    zero-order hold:  {_outcome(b)}")
    for b in zero:
        if b.settings == "malc":
            lines.append(f"  Example {b.example}, {b.law}, malc's default law")
            lines.append(f"    zero-order hold:  {_outcome(b)}")
    unit = " (Example 2 in rad)" if any(r.example == 2 for r in first) else ""
    lines.append(f"  errors are max |e| per component{unit}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    if args.figures:
        from runtime.paper.figures import prepare_folder

        prepare_folder(args.figures)  # a bad folder fails at once, not after the runs
    printer = None if args.json else TablePrinter()
    iterations = getattr(args, "iterations", None)
    results = run_examples(args.example, progress=printer, iterations=iterations)
    if printer is not None:
        printer.finish()
    held = run_examples(args.example, hold="zero-order", iterations=iterations)
    if not args.json:
        print(format_holds(results, held), flush=True)
    if args.figures:
        from runtime.paper.figures import write_figures

        paths = write_figures(results, args.figures)
        if not args.json:
            print(f"figures: {', '.join(str(p) for p in paths)}", file=sys.stderr)
    if args.json:
        print(json.dumps({"examples": [r.to_json() for r in results],
                          "zero_order_hold": [r.to_json() for r in held]}))
    mac_met = all(r.iterations_to_tolerance is not None for r in results if r.law == "mac")
    return EXIT_OK if mac_met else EXIT_NOT_CONVERGED
