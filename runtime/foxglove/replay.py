"""``malc replay RUN --foxglove[=[HOST:]PORT]``: a logged run in the Foxglove app, at its pace.

The run's trials are streamed through the live view (``runtime.foxglove.live.LiveView``) as
``malc run --foxglove`` streamed them: each trial's rows advance along its plan's own time
(``plan.t``), sampled at the live rate, with the logged gaps between trials (clipped as
``malc replay --publish`` clips them: ``runtime.status.replay``), then the trial's logged
summary. The messages are the logged ones with their times moved to the replay's clock (tick 0
of each trial at the moment it is replayed), so Foxglove's live plots run forward as they did.
With ``--publish`` the run's Zenoh status goes out at the same time, from the same replay.

Before the first trial the replay waits for a Foxglove client to subscribe (``--wait S``: at most
S seconds, then it plays anyway), so the app sees the run from its beginning; it says each client
that connects and, at the end, who watched. ``--loop`` plays the run again and again until
Ctrl-C.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from typing import Any

from runtime.errors import EXIT_INTERRUPTED, EXIT_OK
from runtime.status.replay import RunLike, gaps_s, replay_trial, trial_state
from runtime.trial import Record, TrialSummary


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


def serve_run(run_log: RunLike, address: str | None, *, zenoh: bool = False,
              wait: float | None = None, loop: bool = False) -> int:
    """Serve ``run_log`` to the Foxglove app at ``address`` (and over Zenoh with ``zenoh``).

    It waits for a client to subscribe first, at most ``wait`` seconds (None: until one does;
    then it plays anyway), says each client that connects, plays the run (again and again with
    ``loop``, until Ctrl-C: exit 130) and ends saying who watched.
    """
    from runtime.foxglove.live import StatusFanout, open_live_view

    config = run_log.config
    run_id = str(run_log.run_json.get("run_id", "?"))
    total = sum(gaps_s(run_log.trials)) + sum(
        float(t.record.plan.t[max(t.record.ticks_done - 1, 0)]) for t in run_log.trials)
    status = None
    passes = 0
    with open_live_view(config, address, name=f"malc replay {run_id}") as view:
        view.on_client = lambda client: say(f"Foxglove client {client} connected")
        try:
            if zenoh:
                from runtime.status.publisher import StatusPublisher

                status = StatusPublisher(config.status, config.arm.name, extra={"replay": True})
            say(f"serving run {run_id} to Foxglove at {view.url}, {len(run_log.trials)} "
                f"trial(s), about {total:.1f} s{' a pass, again until Ctrl-C' if loop else ''}")
            if not view.wait_for_client(0):
                limit = "" if wait is None else f" (at most {wait:g} s)"
                say(f"waiting for a client{limit}: in the Foxglove app, Open connection, "
                    f"Foxglove WebSocket, {view.url}; Ctrl-C ends")
                if not view.wait_for_client(wait):
                    say(f"no client within {wait:g} s: playing anyway")
            fanout = StatusFanout(status, view)
            while True:
                passes += 1
                replay_run(run_log, fanout)
                if not loop:
                    break
                say(f"pass {passes} played; again from the start")
            say(f"played run {run_id}{f' {passes} times' if passes > 1 else ''}, watched by "
                f"{view.watchers()}")
            return EXIT_OK
        except KeyboardInterrupt:
            say(f"stopped after {passes - 1 if passes else 0} whole pass(es), watched by "
                f"{view.watchers()}")
            return EXIT_INTERRUPTED
        finally:
            if status is not None:
                status.close()


def say(text: str) -> None:
    """A replay's line for the person watching, on stderr (stdout is the trial table's)."""
    print(f"replay: {text}", file=sys.stderr, flush=True)
