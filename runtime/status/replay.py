"""``malc replay RUN --publish``: a logged run's status and telemetry, again, at its real pace.

The run is republished under its own arm name and status configuration (``run.json``), so a
monitor that watched the arm live sees the replay the same way; every status message carries
``"replay": true``. For each trial, in order:

- ``resetting`` for the logged gap since the previous trial (from the loop's ``actual_ns``,
  clipped to ``[0, MAX_GAP_S]``: a resumed run's hours-long gap is not replayed);
- ``running`` while the trial's rows are replayed at the plan's own pace (``plan.t``), telemetry
  sampled from them at ``status.telemetry_hz`` by the same sampler the daemon uses;
- the trial's end with its logged ``malc.TrialSummary``: ``aborted``, ``converged`` or
  ``learning``; a trial never finished (a recovered file) ends ``stopped`` with a summary
  computed from its rows.

Then ``stopped`` with the last summary, and the liveliness token goes. Before the first state
the replay waits up to ``LEAD_IN_S`` for a first peer (a monitor) to connect, so a monitor
started just before or after it sees the run from its beginning.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from typing import Any, Protocol

import numpy as np

from runtime.config import RunConfig
from runtime.errors import EXIT_OK
from runtime.status.publisher import StatusPublisher
from runtime.trial import Record, TrialSummary

MAX_GAP_S = 5.0
LEAD_IN_S = 2.0  # at most this long for a first monitor to connect before the run starts
FIRST_RESET_S = 0.2
STEP_S = 0.005  # how often the replayed progress advances; well above the telemetry rate


class TrialLike(Protocol):
    trial: int
    summary: TrialSummary | None
    record: Record


class RunLike(Protocol):
    """What ``publish_run`` needs of ``runtime.logs.reader.RunLog``."""

    run_json: dict
    config: RunConfig
    trials: list[Any]


def trial_state(summary: TrialSummary, finished: bool) -> str:
    """The state a trial ended in, as the sequencer published it."""
    if not finished:
        return "stopped"
    if summary.aborted:
        return "aborted"
    return "converged" if summary.converged else "learning"


def gaps_s(trials: list[TrialLike]) -> list[float]:
    """Seconds of reset before each trial: the logged gap, clipped; ``FIRST_RESET_S`` first."""
    gaps = [FIRST_RESET_S] if trials else []
    for before, after in zip(trials, trials[1:], strict=False):
        done = before.record.ticks_done
        end = int(before.record.actual_ns[done - 1]) if done else 0
        start = int(after.record.actual_ns[0]) if after.record.ticks_done else 0
        gap = (start - end) * 1e-9 if end > 0 and start > 0 else FIRST_RESET_S
        gaps.append(min(max(gap, 0.0), MAX_GAP_S))
    return gaps


def replay_trial(publisher: StatusPublisher, record: Record) -> None:
    """Advance a copy of ``record``'s progress along ``plan.t`` in real time, telemetry on."""
    done = record.ticks_done
    t = record.plan.t[:done]
    view = dataclasses.replace(record, progress=np.zeros(1, dtype=np.int64))
    publisher.start_telemetry(view)
    try:
        start = time.monotonic()
        while True:
            elapsed = time.monotonic() - start + float(t[0]) if done else 0.0
            # Rows whose time has come: t[i] <= elapsed.
            view.progress[0] = int(np.searchsorted(t, elapsed, side="right"))
            if view.progress[0] >= done:
                break
            time.sleep(STEP_S)
    finally:
        publisher.stop_telemetry()


def publish_run(run_log: RunLike, args: argparse.Namespace | None = None) -> int:
    """Republish ``run_log`` over Zenoh at its real pace; 0 when done.

    ``args`` is the ``malc replay`` command's namespace; nothing in it changes the publishing.

    Raises ``BadInput`` if the run's status session cannot open (its port is taken, for
    instance by the arm's live daemon). Ctrl-C stops it after publishing ``stopped``.
    """
    config = run_log.config
    run_id = str(run_log.run_json.get("run_id", "?"))
    trials = list(run_log.trials)
    gaps = gaps_s(trials)
    total = sum(gaps) + sum(float(tr.record.plan.t[max(tr.record.ticks_done - 1, 0)])
                            for tr in trials)
    endpoints = ", ".join(config.status.listen + config.status.connect)
    with StatusPublisher(config.status, config.arm.name, extra={"replay": True}) as publisher:
        print(f"replay: publishing run {run_id} as {config.status.key_prefix}/"
              f"{config.arm.name} on {endpoints}, {len(trials)} trial(s), about {total:.1f} s",
              file=sys.stderr)
        publisher.wait_for_peer(LEAD_IN_S)
        last: TrialSummary | None = None
        try:
            publisher.publish_state("idle")
            for trial, gap in zip(trials, gaps, strict=True):
                publisher.publish_state("resetting")
                time.sleep(gap)
                publisher.publish_state("running")
                replay_trial(publisher, trial.record)
                last = trial.summary if trial.summary is not None else TrialSummary.of(
                    trial.record, run_id=run_id, arm=config.arm.name, trial=trial.trial,
                    law=config.learning.law, tolerance=config.learning.tolerance)
                publisher.publish_state(trial_state(last, trial.summary is not None), last)
        finally:
            publisher.publish_state("stopped", last)
    return EXIT_OK
