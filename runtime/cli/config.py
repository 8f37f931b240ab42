"""``malc config [CONFIG]``: print a complete, commented configuration to start your own arm.

Every key of every section, with its value in CONFIG (a packaged name or a TOML path; the
packaged ``default`` when none is given) and one comment line above it: what the key does, its
unit, its range, whether it takes one entry per joint, and malc's default where CONFIG's value
differs. The text is made from the configuration sections themselves
(``runtime.config.spec.to_toml``), so it always names the keys the code reads, and it loads
back to exactly the configuration it was made from::

    malc config > my-arm.toml          # then edit my-arm.toml
    malc config can-emulated > my-can-arm.toml
    malc config my-arm.toml            # a file of your own, completed with every default

A linear-plant document (``paper-example-1``, for ``malc check``) describes no arm and is bad
input, exit 2.
"""

from __future__ import annotations

import argparse
import sys

from runtime.config import load_config
from runtime.errors import EXIT_OK


def main(args: argparse.Namespace) -> int:
    sys.stdout.write(load_config(args.config).to_toml())
    sys.stdout.flush()
    return EXIT_OK
