"""``malc dbc [CONFIG] [--bus N]``: print the DBC of CONFIG's CAN motors (``drivers.can.dbc``).

A DBC describes one bus (its messages are keyed by CAN id, and two buses may use the same
ids): with several buses ``--bus N`` picks one, and without it the command is refused.
"""

from __future__ import annotations

import argparse
import sys

from drivers.can.dbc import DbcMotor, dbc_text
from runtime.cli.emulate import can_settings
from runtime.config import load_config
from runtime.errors import BadInput

DESCRIPTION = """\
Print a DBC database of CONFIG's mit-can motors (their ids, models and range
overrides): each motor's command and the multiplexed reply, in SI units, so
candump, cantools or SavvyCAN decode a bus trace or a trial's frame log.
"""

EPILOG = """\
examples:
  malc dbc can-emulated > arm.dbc
  python -m cantools decode arm.dbc < candump.log
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc dbc``'s arguments."""
    parser.add_argument("config", nargs="?", metavar="CONFIG",
                        help="TOML file or packaged config name (default: default)")
    parser.add_argument("--bus", type=int, metavar="N",
                        help="with several buses: the DBC of bus N (1, 2, ...; the same ids may "
                        "be on two buses, so one DBC per bus)")


def main(args: argparse.Namespace) -> int:
    config = load_config(args.config)
    can = can_settings(config)
    buses = can.bus_list()
    number = getattr(args, "bus", None)
    if number is None and len(buses) > 1:
        raise BadInput(f"dbc: the config has {len(buses)} buses ([[driver.mit_can.buses]]): "
                       "pass --bus N for one bus's DBC (1, 2, ...)")
    if number is not None and not 1 <= number <= len(buses):
        raise BadInput(f"--bus {number}: the config has {len(buses)} bus(es)")
    b = (number or 1) - 1
    start = sum(len(bus.motor_ids) for bus in buses[:b])
    stop = start + len(buses[b].motor_ids)
    if len(can.all_motor_ids()) != len(config.arm.joints):
        raise BadInput(f"driver.mit_can: {len(can.all_motor_ids())} motors for "
                       f"{len(config.arm.joints)} joints")
    motors = [
        DbcMotor(joint, motor_id, model, ranges)
        for joint, motor_id, model, ranges in zip(
            config.arm.joints[start:stop], buses[b].motor_ids, can.models[start:stop],
            can.motor_ranges()[start:stop], strict=True
        )
    ]
    try:
        text = dbc_text(
            motors, host_id=can.host_id, reply_length=can.reply_length, arm=config.arm.name
        )
    except ValueError as exc:
        raise BadInput(f"driver.mit_can: {exc}") from None
    sys.stdout.write(text)
    return 0
