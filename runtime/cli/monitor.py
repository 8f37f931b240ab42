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
