"""The exception tree of malc, and the exit code each one maps to.

::

    MalcError                       exit 1 unless a subclass says otherwise
    ├── BadInput (ValueError)       exit 2: configuration, arguments, files
    │   ├── ConfigError
    │   └── LogFileError
    └── DriverFault (RuntimeError)  exit 3: hardware fault, silent motor, watchdog, error code

A safety limit is not an exception: the loop ends the trial with the reason in its record
(``Record.aborted``, ``abort_reason``), the sequencer brakes the arm and the run exits 3.
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_NOT_CONVERGED = 1
EXIT_BAD_INPUT = 2
EXIT_SAFETY = 3
EXIT_INTERRUPTED = 130


class MalcError(Exception):
    """Root of malc's own errors."""

    exit_code = EXIT_NOT_CONVERGED


class BadInput(MalcError, ValueError):
    """Bad configuration, arguments or files: one line for the user, exit 2."""

    exit_code = EXIT_BAD_INPUT


class ConfigError(BadInput):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


class LogFileError(BadInput):
    """A log file or run folder cannot be read."""


class DriverFault(MalcError, RuntimeError):
    """The hardware (or its emulator) failed: missed replies, error code, silent motor."""

    exit_code = EXIT_SAFETY
