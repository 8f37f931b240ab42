"""``malc router [--listen ENDPOINT]... [--connect ENDPOINT]... [--zenoh-config FILE]``.

Run a Zenoh router for a cell of arms (``runtime.status.router``) until SIGINT or SIGTERM
(exit 130). Loopback ``tcp/127.0.0.1:7447`` unless ``--listen`` says otherwise; a taken port or a
bad endpoint is one line and exit 2. The command declares its own arguments (``add_arguments``).
"""

from __future__ import annotations

import argparse

from runtime.errors import EXIT_INTERRUPTED

DESCRIPTION = """\
Run a Zenoh router for a cell of arms: daemons with status.listen = [] and
status.connect = ["<this router>"] are its clients, and `malc monitor --connect
<this router>` sees every arm it knows. Loopback only unless --listen says
otherwise; multicast and gossip scouting off; its admin space is read-only
(health: get @/<zid>/router). Runs until Ctrl-C or SIGTERM (exit 130).
"""

EPILOG = """\
examples:
  malc router                                   on tcp/127.0.0.1:7447
  malc router --listen tcp/10.0.0.7:7447        the cell's network
  malc router --listen tcp/10.0.0.8:7447 --connect tcp/10.0.0.7:7447
                                                a second router, linked to the first
  malc router --listen tls/10.0.0.7:7447 --zenoh-config router-tls.json5
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc router``'s arguments."""
    parser.add_argument("--listen", metavar="ENDPOINT", action="append",
                        help="endpoint to listen on (repeatable; default tcp/127.0.0.1:7447)")
    parser.add_argument("--connect", metavar="ENDPOINT", action="append",
                        help="another router to link to (repeatable)")
    parser.add_argument("--zenoh-config", metavar="FILE",
                        help="a Zenoh configuration file (JSON5): TLS certificates, the "
                        "user/password dictionary")
    parser.add_argument("--lease-ms", type=int, default=1000, metavar="MS",
                        help="link lease: a hung session is dropped after this (default 1000)")


def main(args: argparse.Namespace) -> int:
    from runtime.errors import BadInput
    from runtime.status.router import DEFAULT_LISTEN, run_router

    if not 100 <= args.lease_ms <= 600_000:
        raise BadInput(f"--lease-ms: must be 100 to 600000, got {args.lease_ms}")
    try:
        run_router(args.listen or DEFAULT_LISTEN, args.connect or [],
                   zenoh_config=args.zenoh_config or "", lease_ms=args.lease_ms)
    except KeyboardInterrupt:
        pass
    return EXIT_INTERRUPTED
