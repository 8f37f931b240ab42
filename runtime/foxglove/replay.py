"""``malc replay RUN --foxglove[=[HOST:]PORT]``: a logged run in the Foxglove app, at its pace.

The run's trials are streamed through the live view (``runtime.foxglove.live.LiveView``) as
``malc run --foxglove`` streamed them: each trial's rows advance along its plan's own time
(``plan.t``), sampled at the live rate, with the logged gaps between trials (clipped as
``malc replay --publish`` clips them: ``runtime.status.replay``), then the trial's logged
summary. The messages are the logged ones with their times moved to the replay's clock (tick 0
of each trial at the moment it is replayed), so Foxglove's live plots run forward as they did.
With ``--publish`` the run's Zenoh status goes out at the same time, from the same replay.

Before the first trial the replay waits up to ``LEAD_IN_S`` for a Foxglove client to subscribe,
so an app connected just after the command starts sees the run from its beginning.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Any

from runtime.errors import EXIT_OK
from runtime.status.replay import RunLike, gaps_s, replay_trial, trial_state
from runtime.trial import Record, TrialSummary

LEAD_IN_S = 5.0


def restamped(record: Record, start_ns: int) -> Record:
    """A copy of ``record`` whose tick times are moved so that tick 0 is at ``start_ns``."""
    done = record.ticks_done
    if done == 0:
        return record
    shift = int(start_ns) - int(record.actual_ns[0])
    return dataclasses.replace(record, actual_ns=record.actual_ns + shift,
                               scheduled_ns=record.scheduled_ns + shift)


def replay_run(run_log: RunLike, publisher: Any) -> int:
    """Replay ``run_log``'s trials through ``publisher`` (a status interface) at their pace."""
    config = run_log.config
    run_id = str(run_log.run_json.get("run_id", "?"))
    trials = list(run_log.trials)
    last: TrialSummary | None = None
    try:
        publisher.publish_state("idle")
        for trial, gap in zip(trials, gaps_s(trials), strict=True):
            publisher.publish_state("resetting")
            time.sleep(gap)
            publisher.publish_state("running")
            replay_trial(publisher, restamped(trial.record, time.time_ns()))
            last = trial.summary if trial.summary is not None else TrialSummary.of(
                trial.record, run_id=run_id, arm=config.arm.name, trial=trial.trial,
                law=config.learning.law, tolerance=config.learning.tolerance)
            publisher.publish_state(trial_state(last, trial.summary is not None), last)
    finally:
        publisher.publish_state("stopped", last)
    return EXIT_OK


def serve_run(run_log: RunLike, address: str | None, *, zenoh: bool = False) -> int:
    """Serve ``run_log`` to the Foxglove app at ``address`` (and over Zenoh with ``zenoh``)."""
    from runtime.foxglove.live import StatusFanout, open_live_view

    config = run_log.config
    run_id = str(run_log.run_json.get("run_id", "?"))
    total = sum(gaps_s(run_log.trials)) + sum(
        float(t.record.plan.t[max(t.record.ticks_done - 1, 0)]) for t in run_log.trials)
    status = None
    with open_live_view(config, address, name=f"malc replay {run_id}") as view:
        try:
            if zenoh:
                from runtime.status.publisher import StatusPublisher

                status = StatusPublisher(config.status, config.arm.name, extra={"replay": True})
            print(f"replay: serving run {run_id} to Foxglove at {view.url}, "
                  f"{len(run_log.trials)} trial(s), about {total:.1f} s", file=sys.stderr,
                  flush=True)
            deadline = time.monotonic() + LEAD_IN_S
            while not view.clients_subscribed() and time.monotonic() < deadline:
                time.sleep(0.05)
            return replay_run(run_log, StatusFanout(status, view))
        finally:
            if status is not None:
                status.close()
