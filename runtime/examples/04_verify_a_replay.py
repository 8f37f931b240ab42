"""Example 4: recompute every learning update of a logged run and compare it bit for bit.

    python -m runtime.examples.04_verify_a_replay RUN_DIR

The learning update is a pure function of the trial just played and the configuration, so a
run's trial files carry everything needed to check it: trial k's record and the run's
``run.json`` must give exactly the plan trial k + 1 played. ``malc replay RUN --verify`` does
this; here the same from Python, through the learner itself.
"""

from __future__ import annotations

import sys

import numpy as np

from runtime.learning import RecordNotLearnable, make_learner
from runtime.logs.reader import read_run
from runtime.paths import desired_path


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m runtime.examples.04_verify_a_replay RUN_DIR", file=sys.stderr)
        return 2
    run = read_run(argv[0])
    learner = make_learner(run.config, desired_path(run.config))
    checked = differ = 0
    for played, logged in zip(run.trials, run.trials[1:], strict=False):
        if logged.summary is not None and logged.summary.plan_source != "learned":
            continue  # a kept, rolled-back or fallback plan is not the update of the last trial
        try:
            plan = learner.update(played.record)
        except RecordNotLearnable as exc:
            print(f"  trial {played.trial}: {exc}")
            continue
        checked += 1
        same = all(np.array_equal(getattr(plan, name), getattr(logged.record.plan, name))
                   for name in ("q_ref", "qd_ref", "tau_ff"))
        differ += not same
        print(f"  trial {logged.trial}'s plan from trial {played.trial}: "
              f"{'bit for bit' if same else 'DIFFERS'}")
    print(f"{checked} update(s) recomputed, {differ} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
