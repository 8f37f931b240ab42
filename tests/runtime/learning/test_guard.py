"""The guards on learning: plan bounds, the error watch, and the decisions they make."""

from __future__ import annotations

import math

import numpy as np
import pytest

from runtime.arm.models import TwoLinkArm
from runtime.config import load_config
from runtime.learning import make_learner
from runtime.learning.guard import (
    LearningGuard,
    LearningWatch,
    PlanBounds,
    make_guard,
    saturated_ticks,
)
from runtime.paper.plants import TwoLinkPlant
from runtime.paths.tasks import paper_path
from runtime.trial import Plan, Record

DESIRED = paper_path(1.0, 1000.0, 2)
NAMES = ("shoulder", "elbow")
TRUE_VERTICAL = TwoLinkArm(2.0, 2.0, 0.5, gravity=9.81)


def bounds(max_drift_deg: float = 30.0) -> PlanBounds:
    return PlanBounds([-2.9, -2.9], [2.9, 2.9], [8.0, 8.0], [60.0, 18.0], DESIRED,
                      math.radians(max_drift_deg), NAMES)


def plan_like(kp: float = 400.0, kd: float = 30.0) -> Plan:
    n = DESIRED.joints
    return Plan(trial=1, t=DESIRED.t, q_ref=DESIRED.q.copy(), qd_ref=DESIRED.qd.copy(),
                tau_ff=np.full_like(DESIRED.q, 1.0), kp=np.full(n, kp), kd=np.full(n, kd))


def play(plan: Plan, config, start_error_deg: float = 0.0) -> Record:
    plant = TwoLinkPlant(TRUE_VERTICAL, hold="zero-order",
                         torque_limit=tuple(config.arm.limits.torque))
    q0 = DESIRED.start + np.radians(start_error_deg)
    q, qd, tau = plant.simulate(DESIRED.t, plan.tau_ff, plan.q_ref, plan.qd_ref, plan.kp,
                                plan.kd, q0)
    record = Record.allocate(plan, DESIRED)
    record.q[:], record.qd[:], record.tau[:] = q, qd, tau
    record.progress[0] = plan.ticks
    return record


def test_a_plan_within_its_bounds_passes():
    assert bounds().check(plan_like(), 1) is None


@pytest.mark.parametrize(
    ("field", "tick", "joint", "value", "what"),
    [
        ("tau_ff", 300, 1, 18.5, "feedforward torque"),
        ("tau_ff", 10, 0, np.nan, "feedforward torque"),
        ("q_ref", 700, 0, 3.0, "reference position"),
        ("qd_ref", 5, 1, -8.2, "reference velocity"),
        ("q_ref", 999, 1, None, "reference distance from the desired path"),
    ],
)
def test_the_first_sample_out_of_bounds_is_named(field, tick, joint, value, what):
    plan = plan_like()
    array = getattr(plan, field)
    array[tick, joint] = DESIRED.q[tick, joint] + math.radians(31) if value is None else value
    violation = bounds().check(plan, 7)
    assert violation is not None
    assert (violation.trial, violation.joint, violation.tick, violation.what) == (
        7, NAMES[joint], tick, what)
    text = str(violation)
    assert text.startswith("learning diverged: the plan for trial 7 has ")
    assert f"(tick {tick})" in text and NAMES[joint] in text


def test_a_violation_reads_in_its_own_units_and_as_a_record():
    plan = plan_like()
    plan.q_ref[999, 1] = DESIRED.q[999, 1] + math.radians(31.0)
    drift = bounds().check(plan, 7)
    # The drift reads in degrees, its bounds too (the config's max_drift_deg).
    assert (drift.unit, drift.value) == ("deg", pytest.approx(31.0))
    assert (drift.low, drift.high) == (pytest.approx(-30.0), pytest.approx(30.0))
    assert drift.to_dict() == {
        "trial": 7, "joint": "elbow", "tick": 999, "time_s": float(DESIRED.t[999]),
        "what": "reference distance from the desired path", "value": drift.value,
        "low": drift.low, "high": drift.high, "unit": "deg",
    }
    plan = plan_like()
    plan.qd_ref[5, 1] = -8.2
    speed = bounds().check(plan, 7)
    assert (speed.unit, speed.value, speed.low, speed.high) == ("rad/s", -8.2, -8.0, 8.0)
    assert str(speed).endswith("-8.2 rad/s at t = 0.005 s (tick 5), outside [-8, 8] rad/s")


def test_the_bounds_edges_are_inside():
    plan = plan_like()
    plan.tau_ff[:, 1] = 18.0  # exactly the limit
    plan.q_ref[:, 0] = np.minimum(DESIRED.q[:, 0] + math.radians(30.0) * (1 - 1e-12), 2.9)
    assert bounds().check(plan, 1) is None


def test_a_reference_without_gains_is_no_set_point_and_is_not_bounded():
    """Pure feedforward: the learned reference is the model's path, twice as far, say."""
    plan = plan_like(kp=0.0, kd=0.0)
    plan.q_ref[:] = 2.5 * DESIRED.q
    plan.qd_ref[:] = 9.0
    assert bounds().check(plan, 1) is None
    plan.tau_ff[500, 0] = 61.0
    assert bounds().check(plan, 1).what == "feedforward torque"


def test_saturated_ticks_count_the_ticks_at_the_limit_per_joint():
    tau = np.zeros((10, 2))
    tau[2:5, 0] = 60.0
    tau[7, 1] = -17.99  # within one part in a thousand: a clamped report
    tau[8, 1] = -17.9
    assert saturated_ticks(tau, np.array([60.0, 18.0]), 10) == [3, 1]
    assert saturated_ticks(tau, np.array([60.0, 18.0]), 4) == [2, 0]
    tau[9, 1] = 0.999 * 18.0  # the edge of the margin counts
    assert saturated_ticks(tau, np.array([60.0, 18.0]), 10) == [3, 2]


def test_the_watch_keeps_the_best_trial_and_counts_worse_ones():
    watch = LearningWatch(tolerance=math.radians(1.0), rollback_after=3, deadband=0.0)
    plans = [plan_like() for _ in range(8)]
    errors_deg = [3.0, 0.5, 0.6, 2.5, 2.6, 0.8, 2.2, 3.0]
    for k, (plan, error) in enumerate(zip(plans, errors_deg, strict=True)):
        watch.observe(k, plan, math.radians(error))
        if k == 2:
            # Not worse: inside the tolerance, however much above the best.
            assert (watch.best_trial, watch.worse) == (1, 0)
        if k == 4:
            assert watch.worse == 2 and not watch.rollback_due
    # 2.5 and 2.6 were worse, 0.8 reset the count, 2.2 and 3.0 count again.
    assert watch.best_trial == 1 and watch.best_plan is plans[1]
    assert watch.worse == 2 and not watch.rollback_due
    watch.observe(8, plan_like(), math.radians(1.5))
    assert watch.rollback_due
    assert watch.error_ratio() == pytest.approx(1.5 / 0.5)


def test_the_watch_s_edges_an_equal_trial_is_not_better_twice_the_best_is_not_worse():
    watch = LearningWatch(tolerance=0.01, rollback_after=2, deadband=0.0)
    first, second = plan_like(), plan_like()
    watch.observe(0, first, 0.1)
    watch.observe(1, second, 0.1)
    assert (watch.best_trial, watch.best_plan) == (0, first)  # the earlier of two equals
    watch.observe(2, plan_like(), 2 * 0.1)
    assert watch.worse == 0
    watch.observe(3, plan_like(), 0.2000001)
    assert watch.worse == 1


def test_the_deadband_is_a_fraction_of_the_tolerance():
    watch = LearningWatch(tolerance=math.radians(1.0), rollback_after=0, deadband=0.5)
    assert not watch.in_deadband and watch.error_ratio() is None  # before any trial
    watch.observe(0, plan_like(), math.radians(0.6))
    assert not watch.in_deadband
    watch.observe(1, plan_like(), math.radians(0.5))
    assert watch.in_deadband
    assert not LearningWatch(math.radians(1.0), 0, 0.0).in_deadband


def guard_for(**changes) -> tuple[LearningGuard, object]:
    config = load_config("default").replace(**changes)
    learner = make_learner(config, DESIRED)
    return make_guard(config, learner, DESIRED, NAMES), config


def test_decisions_learn_keep_roll_back_and_fall_back():
    guard, config = guard_for(**{"learning.rollback_after": 2, "learning.deadband": 0.05})
    first = guard.first()
    assert first.source == "first" and first.plan is not None
    record = play(first.plan, config)
    guard.observe(0, record)
    learned = guard.decide(0, record)
    assert (learned.source, learned.from_trial, learned.event) == ("learned", 0, None)
    assert not learned.plan.equals(first.plan)
    # Two worse trials in a row (as if the error had grown past twice the best trial's, 3.6
    # degrees): back to the best plan.
    worse = play(learned.plan, config)
    worse.q[:] -= math.radians(10.0)
    for k in (1, 2):
        guard.observe(k, worse)
    rollback = guard.decide(2, worse)
    assert (rollback.source, rollback.from_trial, rollback.event) == ("rollback", 0, "rollback")
    assert rollback.plan is first.plan and guard.watch.worse == 0
    assert rollback.reason == "2 trials in a row worse than twice trial 0's error: back to its plan"
    # Within the deadband the plan is kept as it is.
    good = play(learned.plan, config)
    good.q[:] = DESIRED.q
    guard.observe(3, good)
    kept = guard.decide(3, good)
    assert kept.source == "kept" and kept.plan is learned.plan


def test_a_refused_plan_is_replaced_by_the_best_or_stops_the_run():
    for on_divergence, source in (("fallback", "fallback"), ("stop", "learned")):
        # The default arm needs about 3 degrees of set-point offset to hold gravity.
        guard, config = guard_for(**{"learning.max_drift_deg": 1.0,
                                     "learning.on_divergence": on_divergence})
        first = guard.first()
        record = play(first.plan, config)
        guard.observe(0, record)
        decision = guard.decide(0, record)
        assert decision.violation is not None
        assert decision.violation.what == "reference distance from the desired path"
        assert decision.source == source
        if on_divergence == "fallback":
            assert decision.plan is first.plan and decision.event == "fallback"
            assert decision.from_trial == 0
            assert decision.reason.endswith("; trial 1 plays trial 0's plan instead "
                                            "(refused 1 of 3)")
        else:
            assert decision.plan is None and decision.event == "stop"
            assert decision.reason.startswith("learning diverged: the plan for trial 1 has ")


def test_the_fallback_is_bounded_then_lowers_the_gain_then_stops():
    """A refused plan is replaced by the best plan ``fallback_limit`` times in a row; the next
    refusal halves the refused joint's learning gain and learns again from the same trial (a
    plan that passes is learned with it from then on); at 1/16 of the gain the run stops."""
    # The default arm holds gravity with set-point offsets of 3.47 and 2.55 degrees after one
    # update at the full gain: a 3-degree bound refuses the shoulder's, half its gain passes.
    guard, config = guard_for(**{"learning.max_drift_deg": 3.0, "learning.fallback_limit": 2})
    first = guard.first()
    record = play(first.plan, config)
    decisions = []
    for k in range(3):
        guard.observe(k, record)
        decisions.append(guard.decide(k, record))
    assert [d.event for d in decisions] == ["fallback", "fallback", "gain"]
    assert [d.source for d in decisions] == ["fallback", "fallback", "learned"]
    lowered = decisions[-1]
    assert lowered.gain == [0.5, 1.0] and guard.gain.tolist() == [0.5, 1.0]
    assert lowered.violation.joint == "shoulder"
    assert "learning gain lowered to shoulder 0.5 of its configured value" in lowered.reason
    assert guard.bounds.check(lowered.plan, 3) is None
    np.testing.assert_array_equal(lowered.plan.q_ref,
                                  guard.learner.update(record, np.array([0.5, 1.0])).q_ref)
    # The next update learns at the lowered gain, without a refusal.
    guard.observe(3, record)
    assert guard.decide(3, record).gain == [0.5, 1.0]
    # A bound no gain meets: two fallbacks, then the gain halved down to 1/16, then a stop.
    guard, config = guard_for(**{"learning.max_drift_deg": 0.05, "learning.fallback_limit": 2})
    record = play(guard.first().plan, config)
    events = []
    for k in range(3):
        guard.observe(k, record)
        events.append(guard.decide(k, record))
    assert [(d.event, d.plan is None) for d in events] == [
        ("fallback", False), ("fallback", False), ("stop", True)]
    assert guard.gain.min() == 1 / 16
    assert "still with shoulder's learning gain at 0.0625 of its configured value" in \
        events[-1].reason


def with_errors(record: Record, degrees: tuple[float, float]) -> Record:
    """``record`` with its measured motion replaced by the path less a constant per joint."""
    again = Record.allocate(record.plan, DESIRED)
    again.q[:] = DESIRED.q - np.radians(degrees)
    again.qd[:] = DESIRED.qd
    again.progress[0] = record.plan.ticks
    return again


def test_a_joint_whose_error_keeps_growing_is_answered_on_that_joint():
    """The elbow's error grows three trials in a row to over twice its best while the shoulder
    converges: the elbow's learning gain is halved (from what it learned with, the falling
    gain included), the best plan is played, and the event carries the numbers."""
    guard, config = guard_for(**{"learning.tolerance_deg": 0.1})
    record = play(guard.first().plan, config)
    plans = []
    errors = [(3.0, 2.0), (0.5, 0.4), (0.16, 0.1), (0.08, 0.12), (0.05, 0.15), (0.03, 0.25)]
    for k, degrees in enumerate(errors):
        guard.observe(k, with_errors(record, degrees))
        decision = guard.decide(k, with_errors(record, degrees))
        plans.append(decision)
        if k < len(errors) - 1:
            assert decision.event is None, k
    answer = plans[-1]
    assert (answer.event, answer.source, answer.from_trial) == ("gain", "rollback", 3)
    assert answer.plan is guard.watch.best_plan
    assert guard.lowered.tolist() == [1.0, 0.5] and answer.gain == [1.0, 0.5]
    divergence = answer.violation.to_dict()
    assert divergence["joint"] == "elbow" and divergence["growing_trials"] == 3
    assert divergence["error_deg"] == pytest.approx(0.25)
    assert divergence["best_deg"] == pytest.approx(0.1) and divergence["gain"] == 0.5
    assert answer.reason.startswith("elbow's error grew in 3 trials in a row, to 0.25 deg")
    assert answer.reason.endswith("learning gain lowered to elbow 0.5 of its configured "
                                  "value; trial 6 plays trial 3's plan")


def diverged_elbow() -> tuple[LearningGuard, Record]:
    """A guard that has just answered the elbow's growing error (as in the test above): the
    elbow's gain halved, the next trial (6) to play trial 3's plan again; and its record."""
    guard, config = guard_for(**{"learning.tolerance_deg": 0.1})
    record = play(guard.first().plan, config)
    errors = [(3.0, 2.0), (0.5, 0.4), (0.16, 0.1), (0.08, 0.12), (0.05, 0.15), (0.03, 0.25)]
    for k, degrees in enumerate(errors):
        guard.observe(k, with_errors(record, degrees))
        answer = guard.decide(k, with_errors(record, degrees))
    assert (answer.event, answer.from_trial) == ("gain", 3) and answer.gain == [1.0, 0.5]
    replay = Record.allocate(answer.plan, DESIRED)
    replay.progress[0] = answer.plan.ticks
    return guard, replay


def test_a_best_plan_that_gives_its_error_again_keeps_the_lowered_gain():
    """Trial 3's plan played again gives trial 3's errors: the law, not the plant, grew the
    elbow's error, so its gain stays halved and trial 3 stays the best."""
    guard, replay = diverged_elbow()
    replay.q[:], replay.qd[:] = DESIRED.q - np.radians((0.08, 0.12)), DESIRED.qd
    guard.observe(6, replay)
    after = guard.decide(6, replay)
    assert guard.watch.best_trial == 3 and guard.lowered.tolist() == [1.0, 0.5]
    assert after.source == "learned" and after.gain[1] <= 0.5


def test_a_best_plan_that_no_longer_gives_its_error_is_measured_again_and_learning_resumes():
    """Trial 3's plan played again misses by 0.3 degrees where it missed by 0.12: the plant has
    changed since (a slow load), the plan is stale. That trial is the best now, each joint's
    best its error now, the elbow's gain back to whole, and the next plan is learned from it,
    not trial 3's played again for ever while the error grows with the load."""
    guard, replay = diverged_elbow()
    replay.q[:], replay.qd[:] = DESIRED.q - np.radians((0.05, 0.3)), DESIRED.qd
    guard.observe(6, replay)
    assert (guard.watch.best_trial, guard.watch.best_plan) == (6, replay.plan)
    assert guard.watch.best_error == pytest.approx(math.radians(0.3))
    assert np.degrees(guard.joints.best).tolist() == pytest.approx([0.05, 0.3])
    assert guard.lowered.tolist() == [1.0, 1.0] and guard.watch.worse == 0
    after = guard.decide(6, replay)
    assert (after.source, after.from_trial, after.event) == ("learned", 6, None)
    assert after.gain == [1.0, 1.0]
    # The next trial, learned, is held against the best measured now: no rollback to trial 3.
    learned = with_errors(replay, (0.04, 0.2))
    guard.observe(7, learned)
    assert guard.decide(7, learned).source == "learned" and guard.watch.best_trial == 7


def test_the_learning_gain_falls_once_a_joint_stops_improving_and_returns_when_it_must():
    """Once the run has converged, 1 / (1 + m) after m trials in which a joint's error did not
    fall by a tenth, down to settled_gain; the whole gain again once the error is over twice
    the joint's best."""
    guard, config = guard_for(**{"learning.settled_gain": 0.3})
    record = play(guard.first().plan, config)
    gains = []
    for k, degrees in enumerate([(3.0, 2.0), (0.5, 0.4), (0.16, 0.38), (0.08, 0.37),
                                 (0.04, 0.36), (0.038, 0.37), (0.037, 0.9)]):
        guard.observe(k, with_errors(record, degrees))
        gains.append(guard.decide(k, with_errors(record, degrees)).gain)
    assert gains == [[1.0, 1.0], [1.0, 1.0], [1.0, 0.5], [1.0, pytest.approx(1 / 3)],
                     [1.0, 0.3], [0.5, 0.3], [pytest.approx(1 / 3), 1.0]]


def test_a_falling_gain_takes_the_sensor_noise_out_of_the_plan():
    """With 2e-4 rad of sensor noise, a law learning every trial's whole error puts each
    trial's noise into the next plan; the falling gain averages it out. The arm's own error
    (the plant's, not the noisy measurement) falls below 0.02 degrees."""
    rng = np.random.default_rng(5)
    true_error = {}
    for settled_gain in (1.0, 0.1):
        guard, config = guard_for(**{"learning.settled_gain": settled_gain})
        plan, errors = guard.first().plan, []
        for k in range(30):
            record = play(plan, config, start_error_deg=float(rng.uniform(-2e-3, 2e-3)))
            errors.append(np.degrees(record.max_error().max()))
            record.q[:] += rng.normal(0.0, 2e-4, record.q.shape)
            guard.observe(k, record)
            plan = guard.decide(k, record).plan
        true_error[settled_gain] = max(errors[-10:])
    assert true_error[0.1] < 0.02 < true_error[1.0], true_error


def test_a_first_plan_out_of_bounds_is_refused():
    guard, _ = guard_for(**{"arm.limits.torque": [3.0, 18.0]})  # the first plan asks 4.2 N m
    decision = guard.first()
    assert decision.plan is None and decision.violation.what == "feedforward torque"
    assert (decision.source, decision.event, decision.violation.trial) == ("first", "stop", 0)
    assert decision.reason == str(decision.violation)
    assert decision.reason.startswith("learning diverged: the plan for trial 0 has shoulder ")


@pytest.mark.parametrize("worse_trials", [(3, 4), (3, 4, 5)])
def test_restore_decides_as_the_run_did(worse_trials):
    """Replaying the watch over a run's trials gives the plan the run would have played next,
    after every prefix of the run (as ``--resume`` would meet it). A rolled-back trial that is
    worse still (trial 5, the best plan played again) is measured again as the best: the plant
    changed, not the law, and learning goes on from it."""
    changes = {"learning.rollback_after": 2, "learning.tolerance_deg": 1e-6}
    live, config = guard_for(**changes)
    plan, history, seen = live.first().plan, [], []
    for k in range(7):
        record = play(plan, config, start_error_deg=0.03 * (k % 2))
        if k in worse_trials:
            record.q[:] -= math.radians(5.0)  # two worse trials: a rollback after trial 4
        history.append((k, record))
        live.observe(k, record)
        decision = live.decide(k, record)
        seen.append((decision, live.watch.best_trial, live.watch.worse))
        plan = decision.plan
    assert seen[4][0].source == "rollback"
    if worse_trials == (3, 4):
        assert seen[-1][0].source == "learned"
    else:
        assert (seen[5][0].source, seen[5][0].from_trial, seen[5][1:]) == ("learned", 5, (5, 0))
    for m in range(1, len(history) + 1):
        replayed, _ = guard_for(**changes)
        again = replayed.restore(history[:m])
        decision, best, worse = seen[m - 1]
        assert (again.source, again.from_trial) == (decision.source, decision.from_trial), m
        assert again.plan.equals(decision.plan), m
        assert (replayed.watch.best_trial, replayed.watch.worse) == (best, worse), m
