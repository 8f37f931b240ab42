"""``malc monitor [--once] [--json] [--connect ENDPOINT]... [--timeout S] [--zenoh-config FILE]``.

Watch the arms. Without ``--connect`` the monitor connects to 127.0.0.1 ports 7447 to 7456, one
per arm on this host (``runtime.status.session``); ``--connect ROUTER`` (repeatable) watches every
arm a cell's routers know. ``--once`` waits until an arm answers with its status (asking again
every quarter second, so a daemon still starting is waited for), prints the picture and exits 0,
or 1 when no arm answered within ``--timeout`` seconds, with what to do about it. The live view
runs until Ctrl-C or SIGTERM (exit 130).
"""

from __future__ import annotations

import argparse
import math

from runtime.errors import EXIT_INTERRUPTED, BadInput
from runtime.status.monitor import main_monitor
from runtime.status.session import check_endpoint

MAX_TIMEOUT_S = 3600.0  # --once waits at most this long (inf would wait forever)


DESCRIPTION = """\
Show one row per arm: state, trial, max error per joint (deg), converged,
lateness p99 (us), overruns, alive or gone. Connects to 127.0.0.1 ports
7447-7456 unless --connect is given.
"""

EPILOG = """\
examples:
  malc monitor                     live, until Ctrl-C
  malc monitor --once --timeout 30 the picture once an arm answers (waits up to
                                   30 s for a daemon to start); exit 1 if none does
  malc monitor --connect tcp/10.0.0.7:7447 --json
  malc monitor --connect tcp/127.0.0.1:7447 --connect tcp/10.0.0.8:7447
                                   every arm of a cell, through its two routers
  malc monitor --connect tls/10.0.0.7:7447 --zenoh-config tls.json5
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc monitor``'s arguments."""
    parser.add_argument("--once", action="store_true", help="print the current picture, exit")
    parser.add_argument("--json", action="store_true", help="JSON lines, one per arm")
    parser.add_argument("--connect", metavar="ENDPOINT", action="append",
                        help="Zenoh endpoint to connect to (repeatable)")
    parser.add_argument("--timeout", type=float, default=1.0, metavar="S",
                        help="--once: seconds to wait for an arm to answer, asking again "
                        "until one does (default 1)")
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="a Zenoh configuration file (JSON5) for the session: TLS, user "
                        "and password")


def main(args: argparse.Namespace) -> int:
    connect = [check_endpoint(e, "--connect") for e in (args.connect or [])]
    if not (math.isfinite(args.timeout) and 0 < args.timeout <= MAX_TIMEOUT_S):
        raise BadInput(
            f"--timeout: must be a number of seconds in (0, {MAX_TIMEOUT_S:g}], got {args.timeout}"
        )
    try:
        return main_monitor(connect or None, once=args.once, as_json=args.json,
                            timeout=args.timeout, zenoh_config=args.zenoh_config or "")
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
