"""``malc check`` held against the arms no one tuned it on (issue 21): for each case its verdict
and its predicted rate per trial against what a lockstep ``malc run`` of the same config does.

The check and the run are separate processes reading the same TOML file; the run's figures come
from its ``--json`` trial summaries alone (``measured_rate`` is the figure ``rate_to_tolerance``
gives for the predicted trials, taken from the summaries). Tolerances: the verdict's class is the
same; the rate per trial down to the tolerance within 25 % (the issue's acceptance); the
updates to the tolerance within two, or 20 % (a trial just over or under the line moves the
count by one). ``runtime/learning/CHECK.md`` has the table these cases measured.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np
import pytest

from drivers.urdf.pybullet_tools import two_link_urdf_text
from runtime.config import load_config
from runtime.control.prediction import measured_rate

CLASS = {"converges": "converges", "drifts": "converges", "converges-slowly": "slow",
         "exceeds-tolerance": "diverges", "marginal": "diverges", "diverges": "diverges",
         "aborts": "diverges"}
"""The check's verdicts in the three a run shows: within the tolerance and staying there; not
within it yet in the trials predicted; not staying within it (or growing, or aborted)."""


@dataclass(frozen=True)
class Case:
    name: str
    base: str
    changes: dict
    trials: int  # the run's: past the predicted crossing, and far enough to see a turn away
    plant_masses: float | None = None  # the simulated two-link arm's links, kg (Table I: 2)


CASES = [
    Case("two-link", "default", {}, 8),
    Case("two-link-payload", "default", {"driver.sim.payload_kg": 1.0}, 16),
    # the soak's masses+30% and masses-30%: the plant, not the model, 30 % off Table I
    Case("masses+30%", "default", {}, 4, plant_masses=2.6),
    Case("masses-30%", "default", {}, 4, plant_masses=1.4),
    Case("paper-example-2", "paper-example-2", {}, 30),
    # its best-tracking variant: the reference drifts where the arm cannot feel it
    Case("paper-example-2-best", "paper-example-2", {"learning.project_null_space": False}, 24),
    Case("panda-payload", "panda", {"driver.sim.payload_kg": 1.0}, 16),
    Case("iiwa", "iiwa", {}, 6),
    Case("can-emulated", "can-emulated", {}, 12),
    # Through the soak's sensor noise: the two-link arm stays within its tolerance; the Panda's
    # wrist with 1 kg its model lacks scatters over it from trial to trial
    # (runtime/learning/LEARNING.md), which the check sees only with the noise in its trials.
    Case("two-link-noise", "default", {"driver.sim.noise_rad": 2e-4}, 8),
    Case("panda-payload-noise", "panda",
         {"driver.sim.payload_kg": 1.0, "driver.sim.noise_rad": 2e-4}, 30),
]


def run_verdict(worst: np.ndarray, tolerance: float) -> str:
    """The run's own class: within the tolerance from some trial on and every trial after it;
    never within it but falling (``slow``: each of the last five trials under the best of the
    five before them, which one noisy trial cannot fake); else not staying within it
    (``diverges``)."""
    within = np.flatnonzero(worst <= tolerance)
    if within.size == 0:
        last, before = worst[-5:], worst[:-5][-5:]
        if before.size == 0:
            return "slow" if last[-1] < last[0] else "diverges"
        return "slow" if last.max() < before.min() else "diverges"
    return "converges" if np.all(worst[within[0]:] <= tolerance) else "diverges"


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_the_check_predicts_the_run(malc, tmp_path, case):
    changes = dict(case.changes)
    if case.plant_masses is not None:
        urdf = tmp_path / "arm.urdf"
        urdf.write_text(two_link_urdf_text(case.plant_masses, case.plant_masses, 0.5))
        changes["driver.sim.urdf"] = str(urdf)
    config = load_config(case.base).replace(**changes) if changes else load_config(case.base)
    path = tmp_path / "case.toml"
    path.write_text(config.to_toml())
    tolerance = config.learning.tolerance

    checked = malc("check", str(path), "--json")
    assert checked.returncode in (0, 1), checked.stderr
    prediction = json.loads(checked.stdout)["prediction"]
    assert (checked.returncode == 0) == prediction["converges"]
    forecast = prediction["forecast"]

    ran = malc("run", str(path), "--fast", "--forever", "--trials", str(case.trials), "--json",
               "--no-status", "--logs", str(tmp_path / "logs"))
    assert ran.returncode in (0, 1), ran.stderr
    summaries = [json.loads(line) for line in ran.stdout.splitlines() if '"max_error"' in line]
    worst = np.array([max(s["max_error"]) for s in summaries])

    assert CLASS[prediction["verdict"]] == run_verdict(worst, tolerance), (
        prediction["verdict"], np.degrees(worst).round(4).tolist())

    rate = measured_rate(summaries, tolerance)
    assert (forecast["rate"] is None) == (rate is None)
    if rate is not None:
        assert forecast["rate"] == pytest.approx(rate, rel=0.25), (forecast["rate"], rate)
    reached = np.flatnonzero(worst <= tolerance)
    if forecast["to_tolerance"] is not None and reached.size:
        assert abs(forecast["to_tolerance"] - reached[0]) <= max(2, math.ceil(0.2 * reached[0]))


SLOW_LOAD = {"driver.sim.disturbance": [5.0, 2.0], "driver.sim.disturbance_period_s": 20.0,
             "learning.tolerance_deg": 0.1}
"""A load that turns in 20 s of simulated time: about five trials of the default arm (3.8 s of
the sim's time each: 1 s of motion, the reset move and the settle)."""


def test_the_check_follows_a_slow_load_trial_by_trial(malc, tmp_path):
    """The sim's slow load is a torque of the simulated time, which runs through the trials,
    the reset moves and the settles alike: the check keeps the same clock, so its trials meet
    the load the run's meet, and its error per trial is the run's (measured: 3.143 against
    3.155 degrees at trial 0, 0.497 against 0.516 at trial 12)."""
    path = tmp_path / "load.toml"
    path.write_text(load_config("default").replace(**SLOW_LOAD).to_toml())
    checked = malc("check", str(path), "--json")
    assert checked.returncode == 1, checked.stderr
    predicted = np.array(json.loads(checked.stdout)["prediction"]["forecast"]["worst_error"])
    trials = 15
    ran = malc("run", str(path), "--fast", "--forever", "--trials", str(trials), "--json",
               "--no-status", "--logs", str(tmp_path / "logs"))
    assert ran.returncode in (0, 1), ran.stderr
    worst = np.array([max(json.loads(line)["max_error"]) for line in ran.stdout.splitlines()
                      if '"max_error"' in line])
    assert worst.size == trials
    assert np.degrees(worst[1:]).min() > 0.2  # the load keeps the run out of its tolerance
    assert predicted[:trials] == pytest.approx(worst, rel=0.1), (
        np.degrees(predicted[:trials]).round(3).tolist(), np.degrees(worst).round(3).tolist())
