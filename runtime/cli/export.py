"""``malc export --ros2 RUN DIR``: a logged run as a rosbag2 bag (MCAP storage, CDR messages).

``runtime.ros2.export`` writes it; ROS 2's ``ros2 bag play DIR``, rosbags and the mcap tools read
it. RUN is a run folder or a folder of runs (its newest run); DIR must not exist yet. The
command declares its own arguments (``add_arguments``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

DESCRIPTION = """\
Write a logged run as a ROS 2 bag (rosbag2 directory: metadata.yaml and one MCAP
file, every message CDR-encoded): /joint_states, /malc/desired and /malc/command
as sensor_msgs/msg/JointState, /tf and /tf_static (tf2_msgs/msg/TFMessage),
/robot_description and /malc/trial (std_msgs/msg/String), each message the trial
files' own, at its logged time. `ros2 bag play DIR` replays it to ROS 2 tools.
"""

EPILOG = """\
examples:
  malc export --ros2 logs/<run_id> bags/arm1-run    one run
  malc export --ros2 logs bags/latest               the newest run in logs/

exit 0 when written, 2 for an unreadable run or a DIR that already exists
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """``malc export``'s arguments."""
    parser.add_argument("--ros2", action="store_true", required=True,
                        help="as a rosbag2 directory (MCAP storage, CDR): the only format yet")
    parser.add_argument("path", metavar="RUN", help="run folder, or a folder of runs")
    parser.add_argument("out", metavar="DIR", help="the bag directory to create")
    parser.add_argument("--json", action="store_true",
                        help="one JSON object on stdout: the bag, its topics and counts")


def main(args: argparse.Namespace) -> int:
    import orjson

    from runtime.cli.replay import newest_run
    from runtime.ros2.export import export_run

    path = Path(args.path)
    newest = newest_run(path)
    if newest is not None:
        print(f"malc export: {newest} (the newest run in {path})", file=sys.stderr)
        path = newest
    summary = export_run(path, Path(args.out), progress=lambda line: print(
        f"malc export: {line}", file=sys.stderr, flush=True))
    if args.json:
        print(orjson.dumps(summary).decode())
    else:
        counts = ", ".join(f"{topic} {n}" for topic, n in summary["messages"].items())
        print(f"bag {summary['bag']}: {summary['trials']} trial(s), {counts}")
    return 0
