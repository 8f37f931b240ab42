"""Example 1: learn the paper's path on the simulated arm, from Python.

    python -m runtime.examples.01_run_a_simulated_arm     (or python runtime/examples/01_...)

What ``malc run --fast --no-status --logs off`` does, in the API's own pieces: a configuration
(a packaged one, with one key changed), the checks before anything moves (``preflight``: the
desired path, the learner and its guard, the driver, the arm's model), a lockstep loop, and the
sequencer that resets, settles, plays, learns and repeats. Each trial's summary arrives as a
``runtime.trial.TrialSummary``.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.config import load_config
from runtime.control.loop import LockstepClock, Loop
from runtime.control.preflight import preflight
from runtime.control.sequencer import Sequencer
from runtime.trial import TrialSummary


def main() -> int:
    # The default arm (two links, vertical, the paper's Example 2 path), lockstep: no waiting.
    config = load_config("default").replace(**{"loop.clock": "lockstep"})
    checked = preflight(config)  # nothing has moved; a refusal is a one-line BadInput
    driver = checked.driver
    hold = (np.asarray(config.reset.kp, float), np.asarray(config.reset.kd, float))
    loop = Loop(driver, LockstepClock(), round(1e9 / config.loop.rate_hz), hold_gains=hold)

    def report(summary: TrialSummary) -> None:
        worst = max(math.degrees(e) for e in summary.max_error if e is not None)
        print(f"trial {summary.trial}: max |e| {worst:.3f} deg"
              f"{'  converged' if summary.converged else ''}")

    with driver:  # closing the driver leaves the arm safe, on every path out
        driver.enable()
        sequencer = Sequencer(config, driver, checked.learner, checked.desired, loop=loop,
                              run_id="example-1", guard=checked.guard, model=checked.model,
                              on_trial=report)
        first = checked.guard.first().plan
        assert first is not None, "the first plan is checked against the limits by preflight"
        result = sequencer.run(first, max_trials=10)  # ends at rest, through the stop
        driver.disable()
    print(f"exit code {result.exit_code}: {'converged' if result.converged else 'not converged'}"
          f" after {result.trials} trials")
    return result.exit_code


if __name__ == "__main__":
    raise SystemExit(main())
