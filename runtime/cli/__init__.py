"""The ``malc`` command line: one parser, one module per command under ``runtime.cli``, each
declaring its own arguments (``COMMANDS``).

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
from collections.abc import Sequence
from types import ModuleType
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

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        # argparse drops a "--" value as the end of options, so ``--resume=--`` would give an
        # empty list to an option that takes one value, and be ignored: refused instead.
        if action.option_strings and action.nargs is None and arg_strings in (["--"], []):
            self.error(f"{'/'.join(action.option_strings)}: expected one value, got "
                       f"{' '.join(arg_strings) or 'none'}")
        return super()._get_values(action, arg_strings)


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

COMMANDS = {
    "run": "learn the task on an arm, trial after trial",
    "config": "print a complete, commented config to start your own arm",
    "paper": "reproduce the paper's two examples",
    "replay": "read, verify, re-drive, plot or republish a logged run",
    "monitor": "watch the arms' status over Zenoh",
    "router": "run a Zenoh router for a cell of arms",
    "export": "write a logged run in another tool's format (a ROS 2 bag)",
    "emulate": "emulate the arm's MIT motors on CAN buses, in a process of their own",
    "check": "validate a config and predict its run (14)",
    "foxglove-layout": "print the Foxglove layout for an arm",
    "dbc": "print a DBC of the arm's CAN motors",
    "bench": "measure the loop, logging, status and CAN paths",
    "record": "hold the arm free while a person moves it, write the motion",
}
"""Every command and its line in ``malc --help``. Each is the module ``runtime.cli.<command>``
(``-`` as ``_``), which declares its own arguments: ``DESCRIPTION``, ``EPILOG`` and
``add_arguments(parser)``, beside its ``main(args)``."""


def command_module(name: str) -> ModuleType:
    """The module of command ``name`` (imported on first use: only the command given is)."""
    return importlib.import_module(f"runtime.cli.{name.replace('-', '_')}")


def build_parser(commands: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``malc`` parser with the arguments of ``commands`` (default: every command).

    ``main`` asks for the command given only, as pip does: a command's module imports what it
    runs with (numpy, PyBullet, Zenoh), and ``malc -V``, ``malc --help`` and another command
    need none of it. The others are listed with their line of help."""
    declared = COMMANDS if commands is None else commands
    parser = _Parser(prog="malc", description=DESCRIPTION, epilog=EXIT_CODES)
    parser.add_argument("-V", "--version", action="version", version=f"malc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser,
                                metavar="COMMAND")
    for name, help_line in COMMANDS.items():
        if name not in declared:
            sub.add_parser(name, help=help_line)
            continue
        module = command_module(name)
        module.add_arguments(sub.add_parser(
            name, help=help_line, description=module.DESCRIPTION, epilog=module.EPILOG))
    return parser


def command_named(argv: Sequence[str]) -> list[str]:
    """The command ``argv`` names (its first word that is no option), as a list of one; none
    for ``malc``, ``malc -V`` or ``malc --help``, and for a word that is no command (the
    parser then says which commands there are)."""
    word = next((w for w in argv if not w.startswith("-")), None)
    return [word] if word in COMMANDS else []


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


#: Kept blocked while a command's modules are imported (``runtime.__main__`` says why).
STARTUP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})


def take_signals() -> None:
    """Unblock SIGINT and SIGTERM: the command's handlers are in. A signal pending since start-up
    is handled now, by them."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STARTUP_SIGNALS)


def main(argv: Sequence[str] | None = None) -> int:
    # Blocked while the command's modules are imported, then unblocked: by ``_main`` for most
    # commands, by the command itself for one that takes signals over (``TAKES_SIGNALS``: its
    # own handlers, after its imports), so a Ctrl-C never raises inside an import.
    held = signal.pthread_sigmask(signal.SIG_BLOCK, STARTUP_SIGNALS)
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
    finally:
        # As the caller had them (blocked under ``runtime.__main__``, which ends the process).
        signal.pthread_sigmask(signal.SIG_SETMASK, held)


def _main(argv: Sequence[str] | None) -> int:
    words = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(command_named(words))
    args = parser.parse_args(words)
    for name in PATH_LIKE:
        if getattr(args, name, None) == "":
            parser.error(f"{name.replace('_', '-')}: must not be empty")
    module = command_module(args.command)
    if not getattr(module, "TAKES_SIGNALS", False):
        take_signals()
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
