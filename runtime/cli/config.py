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
