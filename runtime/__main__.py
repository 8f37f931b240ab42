"""``python -m runtime`` and the ``malc`` command: the CLI, with Ctrl-C handled from the start.

Until ``runtime.cli.main`` takes over, a Ctrl-C (SIGINT) or SIGTERM ends the process quietly
with exit code 130: nothing is open yet while the command's modules are still being imported,
and a traceback of an interrupted import helps nobody. A command that a signal ended before it
took signals over itself also ends without the interpreter's teardown: an extension module whose
import was cut (PyBullet, numpy) can crash in it.

Before this module runs at all, Python starts (``site``, the standard library): a Ctrl-C there
is Python's, a "Fatal Python error: init_import_site" with a traceback. The ``malc`` command is
therefore a launcher (``runtime/cli/malc``) that starts this entry point (``malc-python``) with
SIGINT and SIGTERM blocked: a signal that comes during Python's start-up stays pending.
``python -m runtime`` blocks them here, at its first line.

They stay blocked while malc imports its modules, and ``runtime.cli.main`` unblocks them once
the command's own handlers are in (``runtime.cli``): a pending signal then ends malc quietly
with 130. Never during an import: a Python exception raised by a signal handler in the middle
of an extension module's initialisation can leave it half made, and some crash on that
(orjson's, cut by a KeyboardInterrupt while it looks up the types it serialises: SIGSEGV).
Threads started while they are blocked keep them blocked, so a signal is only ever handled by
the main thread once it has unblocked them.

Once the command has returned its exit code, the result is final: the arm is stopped and the
logs are closed. A signal that arrives after that (a Ctrl-C a moment too late) is ignored, so it
cannot turn a decided exit code into a death by signal. Python's own teardown would otherwise
put SIGINT back to the system default, and a Ctrl-C there kills the process with -2 and no word.
"""

import os
import signal
import sys


def _interrupted_early(signum: int, frame: object) -> None:
    os.write(2, b"malc: interrupted\n")
    os._exit(130)


def main() -> int:
    # Blocked until the command takes them (module docstring); the launcher has already.
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
    for early in (signal.SIGINT, signal.SIGTERM):
        signal.signal(early, _interrupted_early)
    from runtime import cli

    code = cli.main()
    for late in (signal.SIGINT, signal.SIGTERM):
        signal.signal(late, signal.SIG_IGN)
    if cli.interrupted_early():
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


if __name__ == "__main__":
    sys.exit(main())
