"""The loop's bookkeeping to the count: the leaky overrun counter, the grid after a stall, the
feedforward clamp, the clocks' times and the real-time clock's sleep-then-spin.

``runtime/control/loop.py``'s docstring is the specification: a tick later than one period is an
overrun; the counter goes up by one per overrun and down by one per ``OVERRUN_LEAK_TICKS``
consecutive good ticks; above the budget the trial aborts. These tests put overruns at chosen
ticks (a simulated clock, so nothing depends on the host) where one count more or less, or one
good tick more or less, changes the outcome.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.base import JointLimits
from runtime.bench.suite import NullDriver, bench_config, hold_trial
from runtime.control.loop import OVERRUN_LEAK_TICKS, LockstepClock, Loop, RealTimeClock, StopFlag
from runtime.control.safety import SafetyMonitor
from runtime.trial import Record

PERIOD = 1_000_000
LATE = 2 * PERIOD  # an overrun: later than one period


class OverrunsAt(LockstepClock):
    """Simulated time that wakes ``LATE`` ns late at the given tick indices only."""

    def __init__(self, ticks: set[int]) -> None:
        super().__init__(start_ns=0)
        self.late_ticks, self.tick = ticks, 0

    def wait_until(self, deadline_ns: int) -> int:
        woke = super().wait_until(deadline_ns)
        late = LATE if self.tick in self.late_ticks else 0
        self.tick += 1
        return woke + late


class Recorder(NullDriver):
    """A null driver that keeps every command written to it."""

    def __init__(self, torque: float = 10.0) -> None:
        limits = JointLimits(np.full(2, -1.0), np.full(2, 1.0), np.full(2, 2.0),
                             np.full(2, torque))
        super().__init__(("a", "b"), limits, 1e-3)
        self.sent: list[tuple[np.ndarray, ...]] = []

    def _write(self, q_ref, qd_ref, kp, kd, tau_ff) -> None:
        self.sent.append(tuple(np.array(x, copy=True) for x in (q_ref, qd_ref, kp, kd, tau_ff)))
        super()._write(q_ref, qd_ref, kp, kd, tau_ff)


def play(late_ticks: set[int], budget: int, seconds: float = 0.6) -> Record:
    plan, desired = hold_trial(bench_config(), seconds)
    with Recorder() as driver:
        driver.enable()
        loop = Loop(driver, OverrunsAt(late_ticks), PERIOD, overrun_budget=budget)
        return loop.play(Record.allocate(plan, desired))


def test_one_overrun_leaks_away_after_exactly_the_leak_interval_of_good_ticks():
    # Budget 1: an overrun, then OVERRUN_LEAK_TICKS good ticks, then an overrun: 1, 0, 1.
    record = play({10, 11 + OVERRUN_LEAK_TICKS}, budget=1)
    assert record.complete, record.abort_reason
    # One good tick fewer and the first has not leaked yet: 1, 2 > 1.
    record = play({10, 10 + OVERRUN_LEAK_TICKS}, budget=1)
    assert record.abort_reason == f"tick {10 + OVERRUN_LEAK_TICKS}: overrun budget exceeded (2)"


def test_the_counter_leaks_one_per_interval_and_the_interval_starts_again():
    # Two overruns (2), one interval of good ticks (1), one good tick short of a second
    # interval (still 1), then two overruns: 2 and 3 > 2 aborts.
    a = 10
    b = a + 2 + OVERRUN_LEAK_TICKS + OVERRUN_LEAK_TICKS - 1
    record = play({a, a + 1, b, b + 1}, budget=2, seconds=0.5)
    assert record.abort_reason == f"tick {b + 1}: overrun budget exceeded (3)"
    # With the second interval complete the counter is at 0 before them: 1, 2, no abort.
    record = play({a, a + 1, b + 1, b + 2}, budget=2, seconds=0.5)
    assert record.complete, record.abort_reason
    assert record.overruns() == 4


def test_the_default_overrun_budget_is_twenty():
    plan, desired = hold_trial(bench_config(), 0.1)
    with Recorder() as driver:
        driver.enable()
        loop = Loop(driver, OverrunsAt(set(range(100))), PERIOD)
        record = loop.play(Record.allocate(plan, desired))
    assert record.abort_reason == "tick 20: overrun budget exceeded (21)"


def test_after_a_stall_the_grid_continues_one_period_after_the_late_tick():
    record = play({30}, budget=5, seconds=0.1)
    assert record.complete
    assert record.actual_ns[30] == record.scheduled_ns[30] + LATE
    # Re-anchored at the late tick: the next deadline is one period after it woke.
    assert record.scheduled_ns[31] == record.actual_ns[30] + PERIOD
    assert np.all(np.diff(record.scheduled_ns[31:]) == PERIOD)
    assert np.all(np.diff(record.scheduled_ns[:31]) == PERIOD)


def test_the_loop_clamps_the_feedforward_to_the_drivers_torque_limit_both_ways():
    plan, desired = hold_trial(bench_config(), 0.01)
    plan.tau_ff[:, 0] = 1000.0
    plan.tau_ff[:, 1] = -1000.0
    with Recorder(torque=7.0) as driver:
        driver.enable()
        Loop(driver, LockstepClock(start_ns=0), PERIOD).play(Record.allocate(plan, desired))
    sent = np.array([cmd[4] for cmd in driver.sent])
    assert sent.shape == (plan.ticks, 2)
    assert np.all(sent[:, 0] == 7.0) and np.all(sent[:, 1] == -7.0)


def test_lockstep_times_are_the_simulated_clock_exactly():
    plan, desired = hold_trial(bench_config(), 0.01)
    with Recorder() as driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=5_000), PERIOD).play(
            Record.allocate(plan, desired)
        )
    expected = 5_000 + PERIOD * np.arange(1, plan.ticks + 1)
    assert np.array_equal(record.scheduled_ns, expected)
    assert np.array_equal(record.actual_ns, expected)
    # A trial that ran to its end has no reason and got exactly one command per tick.
    assert record.complete and record.abort_reason is None
    assert len(driver.sent) == plan.ticks


def test_the_envelope_is_checked_against_the_reference_given_not_the_desired_path():
    plan, desired = hold_trial(bench_config(), 0.05)  # holds 0; the null arm stays at 0
    reference = np.zeros_like(desired.q)
    reference[20:, 1] = 0.3  # a reference that leaves the arm behind from tick 20
    monitor = SafetyMonitor(Recorder().limits, envelope=0.1, joint_names=("a", "b"))
    with Recorder() as driver:
        driver.enable()
        loop = Loop(driver, LockstepClock(start_ns=0), PERIOD)
        held = loop.play(Record.allocate(plan, desired), monitor)
        record = loop.play(Record.allocate(plan, desired), monitor, reference)
    assert held.complete, held.abort_reason
    assert record.abort_reason == "tick 20: b: tracking error 0.3 outside envelope +-5.73 deg"


def test_real_time_stamps_are_wall_clock_nanoseconds():
    plan, desired = hold_trial(bench_config(), 0.01)
    with Recorder() as driver:
        driver.enable()
        before = time.time_ns()
        record = Loop(driver, RealTimeClock(), PERIOD).play(Record.allocate(plan, desired))
        after = time.time_ns()
    # Within the run's own span of the wall clock (plus a millisecond for the offset's drift).
    assert before - 1_000_000 <= record.scheduled_ns[0] <= record.actual_ns[-1] <= after + 1_000_000


def test_the_real_time_clock_sleeps_until_spin_ns_before_the_deadline(monkeypatch):
    slept: list[float] = []
    real_sleep = time.sleep
    monkeypatch.setattr(time, "sleep", lambda s: (slept.append(s), real_sleep(s))[1])
    clock = RealTimeClock(spin_ns=300_000)
    deadline = clock.now_ns() + 5_000_000
    woke = clock.wait_until(deadline)
    assert woke >= deadline
    (asked,) = slept
    assert 1e-3 < asked <= 4.7e-3  # at most 5 ms less the 0.3 ms it spins
    slept.clear()
    clock.wait_until(clock.now_ns() + 100_000)  # closer than spin_ns: no sleep at all, spin
    assert slept == []


def test_a_stop_flag_is_false_until_set_and_keeps_why_and_which_signal():
    stop = StopFlag()
    assert not stop and stop.reason is None and stop.signal is None
    stop.set("stopped by SIGTERM", 15)
    assert stop and stop.reason == "stopped by SIGTERM" and stop.signal == 15


def test_a_monitor_without_joint_names_names_joints_by_index():
    limits = JointLimits(np.full(3, -1.0), np.full(3, 1.0), np.full(3, 2.0), np.full(3, 10.0))
    monitor = SafetyMonitor(limits, envelope=1.0)
    zeros = np.zeros(3)
    q = np.array([0.0, 0.0, 1.5])
    assert monitor.check(q, zeros, zeros, q) == "joint 2: position 1.5 outside [-1, 1] rad"


@pytest.mark.parametrize("budget", [0, 3])
def test_a_budget_of_b_allows_b_overruns_and_aborts_on_the_next(budget):
    late = set(range(5, 5 + budget + 1))
    record = play(late, budget=budget, seconds=0.1)
    assert record.abort_reason == f"tick {5 + budget}: overrun budget exceeded ({budget + 1})"
    assert record.ticks_done == 5 + budget + 1
