"""``malc foxglove-layout [CONFIG]``: print the Foxglove layout JSON for the arm of CONFIG.

``malc foxglove-layout > malc.json``, then import ``malc.json`` in the Foxglove app (Layouts,
Import from file). See ``runtime.foxglove.layout`` for its panels.
"""

from __future__ import annotations

import argparse
import sys

from runtime.config import load_config
from runtime.foxglove.layout import build_layout


def main(args: argparse.Namespace) -> int:
    sys.stdout.write(build_layout(load_config(args.config)) + "\n")
    return 0
