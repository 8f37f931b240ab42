"""``python -m runtime`` and the ``malc`` command: the CLI, with Ctrl-C handled from the start.

Until ``runtime.cli.main`` takes over, a Ctrl-C (SIGINT) or a SIGTERM ends the process quietly
with exit code 130: nothing is open yet while the command's modules are still being imported,
and a traceback of an interrupted import helps nobody. A command that a Ctrl-C ended before it
took signals over itself also ends without the interpreter's teardown: an extension module
whose import was cut (PyBullet, numpy) can crash in it.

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
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, _interrupted_early)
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
