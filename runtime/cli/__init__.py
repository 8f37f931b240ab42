"""The ``malc`` command line: one parser, one module per command under ``runtime.cli``.

Exit codes (runtime/DESIGN.md, Command line): 0 done, 1 not converged, 2 bad input, 3 safety
abort or hardware fault, 130 stopped by a signal or a closed stdout after a clean stop. Bad input
is one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import textwrap
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn

from runtime import __version__
from runtime.errors import EXIT_BAD_INPUT, EXIT_INTERRUPTED, MalcError


class _Parser(argparse.ArgumentParser):
    """argparse, with usage errors as one line and exit code 2, and help texts kept as written."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", argparse.RawDescriptionHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"malc: error: {message}\n")


EXIT_CODES = """\
exit codes:
  0    done: converged, or the requested trials ran
  1    not converged within the trials allowed (replay --verify: a plan differs)
  2    bad input (config, arguments, files): one line on stderr, nothing moved
  3    safety abort or hardware fault: the arm was stopped, the trial logged
  130  stopped by SIGINT/SIGTERM or a closed stdout, after a clean stop
"""

DESCRIPTION = """\
Iterative learning control runtime for robot arms: the model-algorithmic law
xL += S e, u = g(xL, d/dt xL) on a simulated arm or MIT-protocol motors on CAN.

start here:
  malc run --fast                  learn the default task on the simulated arm, no waiting
  malc config > my-arm.toml        every config key with its default, unit and range
  malc <command> --help            what a command does, with examples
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
  malc run paper-example-2 --fast        the paper's own setting: 26 trials
  malc run my-arm.toml --forever --json  a daemon: keep learning until SIGTERM
  malc run --resume logs/<run_id>        continue a stopped or killed run
  malc run my-arm.toml --plans-from logs start from what the newest run learned

""" + EXIT_CODES


def run_epilog() -> str:
    """``malc run --help``'s epilog, naming every packaged config that describes an arm (the
    package's own list: ``paper-example-1`` is a linear plant, for ``malc check``)."""
    # The folder itself, not runtime.config.packaged_configs: building the parser imports
    # nothing heavy (``malc -V`` answers at once).
    folder = Path(__file__).resolve().parent.parent / "config" / "packaged"
    names = sorted(p.stem for p in folder.glob("*.toml") if p.stem != "paper-example-1")
    listed = textwrap.fill(", ".join(names), width=80, break_on_hyphens=False,
                           initial_indent=" " * len("CONFIG is a TOML file or a packaged config: "))
    return RUN_EPILOG.format(packaged=listed.strip())


def _wrap(text: str) -> str:
    """A description paragraph wrapped as argparse would (the formatter keeps text as given)."""
    return textwrap.fill(text, width=80)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="malc", description=DESCRIPTION, epilog=EXIT_CODES)
    parser.add_argument("-V", "--version", action="version", version=f"malc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="COMMAND")

    run = sub.add_parser(
        "run", help="learn the task on an arm, trial after trial",
        description=_wrap(
            "Learn the task on an arm: reset, settle, play a trial, learn, repeat "
            "until the max tracking error is within learning.tolerance_deg on every joint."
        ),
        epilog=run_epilog(),
    )
    run.add_argument("config", nargs="?", metavar="CONFIG",
                     help="TOML file or packaged config name (default: default)")
    run.add_argument("--driver",
                     help="driver: sim, mit-can, or a plug-in's (overrides driver.name)")
    run.add_argument("--fast", action="store_true",
                     help="lockstep clock: no waiting, deterministic (loop.clock = lockstep)")
    run.add_argument("--trials", type=int, metavar="N",
                     help="stop after N trials (of each task, in a cycle of tasks), exit 0 "
                     "(default: learning.max_trials, exit 1)")
    run.add_argument("--logs", metavar="DIR", help="folder for run logs (default: logs/)")
    run.add_argument("--resume", metavar="RUN_DIR",
                     help="continue a logged run from its last complete trial")
    run.add_argument("--forever", action="store_true",
                     help="keep learning after convergence, until a signal or --trials")
    run.add_argument("--plans-from", metavar="RUN",
                     help="start each task from the best plan of an earlier run of the same "
                     "arm and task: a run folder, or a folder of runs (its newest with every "
                     "task); overrides learning.plans_from")
    run.add_argument("--no-status", action="store_true",
                     help="no Zenoh status (frees the status port, tcp/127.0.0.1:7447)")
    run.add_argument("--foxglove", nargs="?", const="", metavar="[HOST:]PORT",
                     help="live view for the Foxglove app (default 127.0.0.1:8765); write "
                     "--foxglove=PORT, or put CONFIG first")
    run.add_argument("--gui", action="store_true", help="open the PyBullet window (sim driver)")
    run.add_argument("--interface", metavar="NAME",
                     help="mit-can, cia402-can: python-can interface, e.g. socketcan, or "
                     "malc-local for malc emulate's motors (overrides the driver's interface and "
                     "sets emulator = false; unset: python-can's own configuration)")
    run.add_argument("--channel", metavar="NAME",
                     help="mit-can: python-can channel, e.g. can0 (driver.mit_can.channel; "
                     "one bus only)")
    run.add_argument("--bitrate", type=int, metavar="BIT/S",
                     help="mit-can: bus bit rate (driver.mit_can.bitrate)")
    run.add_argument("--json", action="store_true",
                     help="JSON lines on stdout: one per trial, a last one for the run")

    config = sub.add_parser(
        "config", help="print a complete, commented config to start your own arm",
        description=_wrap(
            "Print CONFIG complete: every key with its value, under one comment line "
            "saying what it does, its unit and range, and malc's default where the value differs. "
            "The output loads back to exactly CONFIG."
        ),
        epilog="examples:\n"
        "  malc config > my-arm.toml                 start your own arm from the default\n"
        "  malc config can-emulated > my-can.toml    start from MIT motors on CAN\n"
        "  malc config --driver mit-can              the default with [driver.mit_can]'s keys\n"
        "  malc config my-arm.toml                   your file, completed with every default\n",
    )
    config.add_argument("config", nargs="?", metavar="CONFIG",
                        help="TOML file or packaged config name (default: default)")
    config.add_argument("--driver", metavar="NAME",
                        help="switch to driver NAME (sim, mit-can, a plug-in's) and print its "
                        "table; says on stderr which gains it cannot carry")

    paper = sub.add_parser(
        "paper", help="reproduce the paper's two examples",
        description=_wrap(
            "Run the paper's Example 1 (a linear time-varying plant, MAC against "
            "Arimoto's law) and Example 2 (the two-link arm, MAC), printing the max absolute error "
            "per component and iteration beside the paper's claims (runtime/paper/PAPER.md)."
        ),
        epilog="examples:\n"
        "  malc paper                    both examples, a table per example and law\n"
        "  malc paper --example 2 --json\n"
        "  malc paper --figures fig/     also the paper's Figs. 1, 2 and 4 as PNG\n\n"
        "exit 0 when every MAC run meets its tolerance, else 1\n",
    )
    paper.add_argument("--example", type=int, choices=(1, 2), help="only this example")
    paper.add_argument("--json", action="store_true", help="one JSON object on stdout")
    paper.add_argument("--figures", metavar="DIR", help="write PNG figures into DIR")
    paper.add_argument("--iterations", type=int, metavar="N",
                       help="run Example 2 for N updates, on past its tolerance")

    replay = sub.add_parser(
        "replay", help="read, verify, re-drive, plot or republish a logged run",
        description=_wrap(
            "Read a logged run: a table of its trials (max and RMS tracking error "
            "per joint in degrees, loop lateness in us). PATH is a run folder, one trial file, or "
            "a folder of runs (its newest run is used, e.g. logs)."
        ),
        epilog="examples:\n"
        "  malc replay logs                     the newest run in logs/\n"
        "  malc replay logs/<run_id> --verify   recompute every learning update, bit for bit\n"
        "  malc replay logs --plots fig/        tracking error, torque, paths per trial (PNG)\n"
        "  malc replay logs --drive sim         play the logged plans through a driver again\n"
        "  malc replay logs --foxglove          the run again in the Foxglove app, at its pace,\n"
        "                                       once a client has connected\n"
        "  malc replay logs --foxglove --loop   again and again, until Ctrl-C\n\n"
        "exit 0 when all is well, 1 when --verify finds a difference, 2 for unreadable files\n",
    )
    replay.add_argument("path", metavar="PATH", help="run folder, trial file or folder of runs")
    replay.add_argument("--verify", action="store_true",
                        help="recompute every learning update from the logs and compare")
    replay.add_argument("--drive", metavar="DRIVER",
                        help="play the logged plans through DRIVER in lockstep, report deviation")
    replay.add_argument("--publish", action="store_true",
                        help="republish the run's status over Zenoh at its real pace")
    replay.add_argument("--foxglove", nargs="?", const="", metavar="[HOST:]PORT",
                        help="serve the run to the Foxglove app at its real pace "
                        "(default 127.0.0.1:8765)")
    replay.add_argument("--wait", type=float, metavar="S",
                        help="--foxglove: wait at most S seconds for a client, then play anyway "
                        "(default: until one connects)")
    replay.add_argument("--loop", action="store_true",
                        help="--foxglove: play the run again and again, until Ctrl-C")
    replay.add_argument("--plots", metavar="DIR", help="write PNG figures into DIR")
    replay.add_argument("--json", action="store_true", help="JSON lines: one per trial, a last one")

    monitor = sub.add_parser(
        "monitor", help="watch the arms' status over Zenoh",
        description=_wrap(
            "Show one row per arm: state, trial, max error per joint (deg), converged, "
            "lateness p99 (us), overruns, alive or gone. Connects to 127.0.0.1 ports 7447-7456 "
            "unless --connect is given."
        ),
        epilog="examples:\n"
        "  malc monitor                     live, until Ctrl-C\n"
        "  malc monitor --once --timeout 30 the picture once an arm answers (waits up to\n"
        "                                   30 s for a daemon to start); exit 1 if none does\n"
        "  malc monitor --connect tcp/10.0.0.7:7447 --json\n"
        "  malc monitor --connect tcp/127.0.0.1:7447 --connect tcp/10.0.0.8:7447\n"
        "                                   every arm of a cell, through its two routers\n"
        "  malc monitor --connect tls/10.0.0.7:7447 --zenoh-config tls.json5\n",
    )
    monitor.add_argument("--once", action="store_true", help="print the current picture, exit")
    monitor.add_argument("--json", action="store_true", help="JSON lines, one per arm")
    monitor.add_argument("--connect", metavar="ENDPOINT", action="append",
                         help="Zenoh endpoint to connect to (repeatable)")
    monitor.add_argument("--timeout", type=float, default=1.0, metavar="S",
                         help="--once: seconds to wait for an arm to answer, asking again "
                         "until one does (default 1)")
    monitor.add_argument("--zenoh-config", metavar="FILE",
                         help="a Zenoh configuration file (JSON5) for the session: TLS, user "
                         "and password")

    # Commands that declare their own arguments (the layout the CLI is moving to).
    from runtime.cli import export as export_command
    from runtime.cli import record as record_command
    from runtime.cli import router as router_command

    router_command.add_parser(sub)
    export_command.add_parser(sub)
    record_command.add_parser(sub)

    emulate = sub.add_parser(
        "emulate", help="emulate the arm's MIT motors on CAN buses, in a process of their own",
        description=_wrap(
            "Answer on CAN buses as the arm's MIT-protocol motors would "
            "(drivers/can/PROTOCOL.md), the PyBullet arm behind them, until SIGINT or SIGTERM; "
            "a malc run of the same config with --interface then drives them from another "
            "process. The buses are malc-local (drivers/can/localbus/LOCAL_BUS.md: between the "
            "processes of this host) unless the config or --interface names another. A config "
            "with several buses is served on all of them, one arm behind every bus "
            "(--interface and --bitrate apply to each; --channel is refused)."
        ),
        epilog="examples:\n"
        "  malc emulate can-emulated               # then: malc run can-emulated "
        "--interface malc-local\n"
        "  malc emulate iiwa-can-emulated          # its two buses, one arm behind them\n"
        "  malc emulate can-emulated --mode realtime   # for a run with loop.clock = "
        "\"realtime\"\n"
        "  malc emulate can-emulated --interface socketcan --channel vcan0   # Linux vcan\n",
    )
    emulate.add_argument("config", nargs="?", metavar="CONFIG",
                         help="TOML file or packaged config name (default: default)")
    emulate.add_argument("--interface", metavar="NAME",
                         help="python-can interface (default: the config's, python-can's "
                         "configuration, else malc-local)")
    emulate.add_argument("--channel", metavar="NAME",
                         help="python-can channel (default: the config's, python-can's, "
                         "else malc0, or vcan0 for another interface; one bus only)")
    emulate.add_argument("--bitrate", type=int, metavar="BIT/S",
                         help="bus bit rate (default: the config's, python-can's, else 1000000)")
    emulate.add_argument("--mode", choices=("lockstep", "realtime"),
                         help="lockstep: the arm steps when every command is in (malc-local "
                         "only; for a lockstep run, --fast); realtime: its own clock "
                         "(default: the config's emulator_mode on malc-local, else realtime)")
    emulate.add_argument("--priority", type=int, metavar="N",
                         help="SCHED_FIFO priority of the emulator, on the CPUs the loop does "
                         "not use (default: in real time the config's loop.realtime_priority, "
                         "in lockstep 0: normal scheduling)")

    check = sub.add_parser(
        "check", help="validate a config and estimate convergence (14)",
        description=_wrap(
            "Validate a config, sample its task and check it against the arm's limits, "
            "as malc run does before anything moves; for a linear plant, estimate the paper's "
            "condition (14)."
        ),
        epilog="examples:\n"
        "  malc check my-arm.toml\n"
        "  malc check my-arm.toml --limits   its limits only, no convergence estimate\n"
        "  malc check paper-example-1    rho = ||I - L PM S|| for the paper's Example 1\n",
    )
    check.add_argument("config", nargs="?", metavar="CONFIG",
                       help="TOML file or packaged config name (default: default)")
    check.add_argument("--json", action="store_true", help="one JSON object on stdout")
    check.add_argument("--compare", action="store_true",
                       help="also the paper's law as published, on the same arm (slower)")
    check.add_argument("--limits", action="store_true",
                       help="the config, task and first plan against the arm's limits only: "
                       "no convergence estimate (seconds, not tens of seconds)")

    layout = sub.add_parser(
        "foxglove-layout", help="print the Foxglove layout for an arm",
        description=_wrap(
            "Print a Foxglove layout (JSON) for CONFIG's arm: the 3D arm, desired against "
            "measured per joint, tracking error, torque with its limit, loop lateness and the "
            "trial summaries. Import it in the Foxglove app (Layouts, Import from file)."
        ),
        epilog="example:\n  malc foxglove-layout > malc.json\n",
    )
    layout.add_argument("config", nargs="?", metavar="CONFIG",
                        help="TOML file or packaged config name (default: default)")

    dbc = sub.add_parser(
        "dbc", help="print a DBC of the arm's CAN motors",
        description=_wrap(
            "Print a DBC database of CONFIG's mit-can motors (their ids, models and range "
            "overrides): each motor's command and the multiplexed reply, in SI units, so "
            "candump, cantools or SavvyCAN decode a bus trace or a trial's frame log."
        ),
        epilog="examples:\n  malc dbc can-emulated > arm.dbc\n"
        "  python -m cantools decode arm.dbc < candump.log\n",
    )
    dbc.add_argument("config", nargs="?", metavar="CONFIG",
                     help="TOML file or packaged config name (default: default)")
    dbc.add_argument("--bus", type=int, metavar="N",
                     help="with several buses: the DBC of bus N (1, 2, ...; the same ids may "
                     "be on two buses, so one DBC per bus)")

    bench = sub.add_parser(
        "bench", help="measure the loop, logging, status and CAN paths",
        description=_wrap(
            "Measure each path side by side in one run, and judge every figure "
            "against its target."
        ),
        epilog="examples:\n"
        "  malc bench --quick    a few seconds per part\n"
        "  malc bench --json     every number, and the verdicts\n"
        "  malc bench --section can_process   only the CAN path with the motors in their\n"
        "                        own process, beside the same motors in the driver's\n"
        "  malc bench --soak     1000 lockstep trials on each two-link case (default, waypoints,\n"
        "                        can-emulated, paper-example-2, the perturbed plants)\n"
        "  malc bench --soak --soak-case panda --soak-trials 200\n"
        "                        a 7-joint arm, by name (not in the default set: 1000 of its\n"
        "                        trials take about an hour)\n",
    )
    bench.add_argument("--json", action="store_true", help="one JSON object on stdout")
    bench.add_argument("--quick", action="store_true", help="short runs (seconds, not minutes)")
    bench.add_argument("--section", action="append", metavar="NAME",
                       help="run only this section (repeatable): a name as the output heads "
                       "it, e.g. can_process")
    bench.add_argument("--soak", action="store_true",
                       help="the learning law's long runs instead: the packaged two-link arms "
                       "and plants unlike their model, N trials each in lockstep")
    bench.add_argument("--soak-trials", type=int, metavar="N",
                       help="--soak: trials per case (default 1000)")
    bench.add_argument("--soak-case", action="append", metavar="NAME",
                       help="--soak: run this case instead of the default set (repeatable); "
                       "the 7-joint iiwa, panda and iiwa-circle run only when named")
    return parser


PATH_LIKE = ("config", "path", "driver", "logs", "resume", "drive", "plots", "figures", "out",
             "plans_from")


_interrupts: list[int] = []


def _interrupt(signum: int, frame: object) -> None:
    # Remembered as well as raised: a KeyboardInterrupt raised inside an import machinery
    # callback is printed and swallowed by Python, and the Ctrl-C would be lost.
    _interrupts.append(signum)
    raise KeyboardInterrupt


def interrupted_early() -> bool:
    """Whether a Ctrl-C reached the CLI's own handler (before a command installed its own)."""
    return bool(_interrupts)


def main(argv: Sequence[str] | None = None) -> int:
    try:
        # Ctrl-C and SIGTERM are a KeyboardInterrupt from here on, so every command ends on
        # either with exit 130 (commands that move an arm install their own handlers); before,
        # ``runtime.__main__`` ends the process quietly.
        for signum in (signal.SIGINT, signal.SIGTERM):
            if signal.getsignal(signum) is not signal.SIG_IGN:
                signal.signal(signum, _interrupt)
        return _main(argv)
    except KeyboardInterrupt:
        print("malc: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception:
        if not _interrupts:
            raise
        # An import that Ctrl-C cut fails with another error (ImportError, RuntimeError).
        print("malc: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    for name in PATH_LIKE:
        if getattr(args, name, None) == "":
            parser.error(f"{name.replace('_', '-')}: must not be empty")
    module = importlib.import_module(f"runtime.cli.{args.command.replace('-', '_')}")
    if _interrupts:
        raise KeyboardInterrupt
    try:
        code = int(module.main(args))
        sys.stdout.flush()  # here, where a closed stdout is caught, not at the interpreter's exit
        return code
    except MalcError as exc:
        print(f"malc: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except BrokenPipeError:
        # The reader of stdout went away (``malc replay logs --json | head -1``): stop quietly,
        # as a SIGPIPE would. ``malc run`` stops its arm itself before it gets here.
        stdout_closed()
        return EXIT_INTERRUPTED
    except OSError as exc:
        if exc.filename is None:
            raise
        # A path the operating system refuses (too long, not a folder, ...) is bad input.
        print(f"malc: error: {exc.filename}: {exc.strerror}", file=sys.stderr)
        return EXIT_BAD_INPUT


def stdout_closed() -> None:
    """Point stdout at /dev/null, so that nothing written later (the interpreter's last flush
    included) fails again on the closed pipe."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, sys.stdout.fileno())
    finally:
        os.close(devnull)


if __name__ == "__main__":
    sys.exit(main())
