"""Example 2: read a run's trials back, with malc's reader and with the mcap library's own.

    python -m runtime.examples.02_read_a_trial RUN_DIR

``runtime.logs.reader.read_run`` gives each trial's arrays back as the loop recorded them
(``record.q``, ``record.plan.q_ref``, ... in rad, ``record.actual_ns`` in ns) and its summary as a
``TrialSummary``; a trial file is also plain MCAP with JSON messages, which any MCAP reader
(here the ``mcap`` package's) and Foxglove read without malc.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from mcap.reader import make_reader

from runtime.logs.reader import read_run


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m runtime.examples.02_read_a_trial RUN_DIR", file=sys.stderr)
        return 2
    run = read_run(argv[0])
    print(f"run {run.run_json['run_id']}: {len(run.trials)} trials of {run.config.arm.name}")
    for trial in run.trials:
        record = trial.record
        error = record.error  # qD - q over the ticks played, rad
        worst = math.degrees(abs(error).max()) if error.size else float("nan")
        state = trial.summary.converged if trial.summary is not None else "unfinished"
        print(f"  trial {trial.trial}: {record.ticks_done} ticks, max |e| {worst:.3f} deg, "
              f"converged: {state}")
    # The same first trial through the mcap library alone: the summary channel's JSON.
    with Path(run.trials[0].path).open("rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(topics=["/malc/trial"]):
            summary = json.loads(message.data)
            print(f"  {channel.topic} of trial {summary['trial']}: max_error "
                  f"{[round(e, 5) for e in summary['max_error']]} rad")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
