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

``--driver NAME`` switches CONFIG to driver NAME first (as ``malc run --driver NAME`` would), so
the text has that driver's table, every key documented; when CONFIG's gains or torque limit are
beyond what the driver's motors carry, stderr says which, once, and where to start from instead
(``runtime.control.hardware.check_capabilities``: what ``malc run`` would refuse).

A linear-plant document (``paper-example-1``, for ``malc check``) describes no arm and is bad
input, exit 2.
"""

from __future__ import annotations

import argparse
import sys

from runtime.config import load_config
from runtime.errors import EXIT_OK, ConfigError

DESCRIPTION = """\
Print CONFIG complete: every key with its value, under one comment line saying
what it does, its unit and range, and malc's default where the value differs.
The output loads back to exactly CONFIG.
"""

EPILOG = """\
examples:
  malc config > my-arm.toml                 start your own arm from the default
  malc config can-emulated > my-can.toml    start from MIT motors on CAN
  malc config --driver mit-can              the default with [driver.mit_can]'s keys
  malc config my-arm.toml                   your file, completed with every default
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc config``'s arguments."""
    parser.add_argument("config", nargs="?", metavar="CONFIG",
                        help="TOML file or packaged config name (default: default)")
    parser.add_argument("--driver", metavar="NAME",
                        help="switch to driver NAME (sim, mit-can, a plug-in's) and print its "
                        "table; says on stderr which gains it cannot carry")


def main(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    driver = getattr(args, "driver", None)
    if driver:
        from drivers import get_driver

        get_driver(driver)  # an unknown driver is bad input, before anything is printed
        config = config.replace(**{"driver.name": driver})
    sys.stdout.write(config.to_toml())
    sys.stdout.flush()
    if driver:
        from runtime.control.hardware import check_driver

        try:
            check_driver(config)
        except ConfigError as exc:
            print(f"malc config: note: as printed, malc run would refuse it: {exc}",
                  file=sys.stderr)
    return EXIT_OK
