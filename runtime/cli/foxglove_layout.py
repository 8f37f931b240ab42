"""``malc foxglove-layout [CONFIG]``: print the Foxglove layout JSON for the arm of CONFIG.

``malc foxglove-layout > malc.json``, then import ``malc.json`` in the Foxglove app (Layouts,
Import from file). See ``runtime.foxglove.layout`` for its panels.
"""

from __future__ import annotations

import argparse
import sys

from runtime.config import load_config
from runtime.foxglove.layout import build_layout

DESCRIPTION = """\
Print a Foxglove layout (JSON) for CONFIG's arm: the 3D arm, desired against
measured per joint, tracking error, torque with its limit, loop lateness and the
trial summaries. Import it in the Foxglove app (Layouts, Import from file).
"""

EPILOG = """\
example:
  malc foxglove-layout > malc.json
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc foxglove-layout``'s arguments."""
    parser.add_argument("config", nargs="?", metavar="CONFIG",
                        help="TOML file or packaged config name (default: default)")


def main(args: argparse.Namespace) -> int:
    sys.stdout.write(build_layout(load_config(args.config)) + "\n")
    return 0
