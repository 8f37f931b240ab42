"""The fixed-rate loop: clocks, lateness and overrun accounting, aborts, stop flag, safety."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import JointLimits
from runtime.bench.suite import NullDriver, bench_config, hold_trial
from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.control.loop import LockstepClock, Loop, RealTimeClock, StopFlag
from runtime.control.safety import SafetyMonitor
from runtime.errors import DriverFault
from runtime.trial import Record

PERIOD = 1_000_000


def limits(n: int = 2) -> JointLimits:
    return JointLimits(np.full(n, -1.0), np.full(n, 1.0), np.full(n, 2.0), np.full(n, 10.0))


class LateClock(LockstepClock):
    """Simulated time that wakes late by ``late_ns`` on every ``every``-th tick (deterministic)."""

    def __init__(self, every: int, late_ns: int) -> None:
        super().__init__(start_ns=0)
        self.every, self.late_ns, self.ticks = every, late_ns, 0

    def wait_until(self, deadline_ns: int) -> int:
        self.ticks += 1
        woke = super().wait_until(deadline_ns)
        return woke + (self.late_ns if self.ticks % self.every == 0 else 0)


class FaultyDriver(NullDriver):
    def __init__(self, *args, fail_at: int, **kwargs):
        super().__init__(*args, **kwargs)
        self.fail_at, self.ticks = fail_at, 0

    def _read(self, q, qd, tau) -> None:
        self.ticks += 1
        if self.ticks > self.fail_at:
            raise DriverFault("motor 2: over-current")
        super()._read(q, qd, tau)


def _record(seconds: float = 0.2) -> Record:
    plan, desired = hold_trial(bench_config(), seconds)
    return Record.allocate(plan, desired)


def test_lockstep_clock_meets_every_deadline_exactly():
    clock = LockstepClock(start_ns=1000)
    assert clock.wait_until(5000) == 5000
    assert clock.wait_until(4000) == 5000  # time never runs backwards


def test_realtime_clock_wakes_at_or_after_the_deadline():
    clock = RealTimeClock(spin_ns=200_000)
    lateness = []
    for _ in range(5):
        deadline = clock.now_ns() + 3_000_000
        woke = clock.wait_until(deadline)
        assert woke >= deadline  # never early, whatever the host does
        lateness.append(woke - deadline)
    # Within two periods; the best of five, since a virtual machine's host can stall any one
    # wait for tens of milliseconds (that is the host, not the clock: malc bench measures it).
    assert min(lateness) < 2_000_000, lateness


def test_lockstep_loop_fills_every_row_with_zero_lateness():
    driver = NullDriver(("a", "b"), limits(), 1e-3)
    with driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=0), PERIOD).play(_record())
    assert record.complete
    assert record.ticks_done == record.plan.ticks
    assert np.all(record.lateness_ns == 0)
    assert np.all(np.diff(record.scheduled_ns) == PERIOD)
    assert record.overruns() == 0


def test_realtime_loop_keeps_the_period_and_counts_lateness_in_integer_ns():
    driver = NullDriver(("a", "b"), limits(), 1e-3)
    with driver:
        driver.enable()
        # No overrun budget: a loaded host overruns, and what is tested here is the schedule
        # and its accounting, not the host (malc bench measures how late a host wakes).
        record = Loop(driver, RealTimeClock(), PERIOD, overrun_budget=2**62).play(_record(0.2))
    assert record.complete
    assert record.lateness_ns.dtype == np.int64
    assert np.all(record.lateness_ns >= 0)
    assert np.all(record.actual_ns - record.scheduled_ns == record.lateness_ns)
    # Deadlines are a grid of periods, re-anchored only after an overrun (a stalled machine).
    steps = np.diff(record.scheduled_ns)
    assert np.all(steps[~record.overrun[:-1]] == PERIOD)
    assert np.all(steps[record.overrun[:-1]] >= PERIOD)


def test_overruns_are_counted_and_the_leaky_counter_aborts():
    driver = NullDriver(("a", "b"), limits(), 1e-3)
    with driver:
        driver.enable()
        loop = Loop(driver, LateClock(every=5, late_ns=2 * PERIOD), PERIOD, overrun_budget=3)
        record = loop.play(_record(0.5))
    assert record.aborted
    assert record.abort_reason == "tick 19: overrun budget exceeded (4)"
    assert record.overruns() == 4
    assert record.ticks_done == 20
    assert record.lateness_ns[4] == 2 * PERIOD and record.overrun[4]


def test_isolated_overruns_leak_away_without_abort():
    driver = NullDriver(("a", "b"), limits(), 1e-3)
    with driver:
        driver.enable()
        loop = Loop(driver, LateClock(every=150, late_ns=3 * PERIOD), PERIOD, overrun_budget=1)
        record = loop.play(_record(0.8))
    assert record.complete, record.abort_reason
    assert record.overruns() == 5  # counted, but 100 good ticks after each leak it away


def test_after_a_stall_missed_rows_are_not_played_back_to_back():
    driver = NullDriver(("a", "b"), limits(), 1e-3)
    with driver:
        driver.enable()
        loop = Loop(driver, LateClock(every=50, late_ns=30 * PERIOD), PERIOD, overrun_budget=5)
        record = loop.play(_record(0.2))
    assert record.complete, record.abort_reason
    assert record.overruns() == 4  # one per stall, not one per missed period
    steps = np.diff(record.actual_ns)
    assert steps.min() >= PERIOD  # the grid moved on: no catch-up burst after a stall


def test_an_abort_holds_the_arm_where_it_was_measured():
    hold_kp, hold_kd = np.array([50.0, 20.0]), np.array([3.0, 1.0])
    config = load_config("default").replace(**{"arm.plane": "horizontal"})
    plan, desired = hold_trial(config, 0.3)
    plan.q_ref[:] = np.linspace(0, 0.5, plan.ticks)[:, None]  # a set-point running away
    with build_driver(config) as driver:
        driver.enable()
        sent = []
        write = driver.send
        driver.send = lambda *cmd: (sent.append(cmd), write(*cmd))
        monitor = SafetyMonitor(driver.limits, envelope=math.radians(2), joint_names=("a", "b"))
        loop = Loop(driver, LockstepClock(), PERIOD, hold_gains=(hold_kp, hold_kd))
        record = loop.play(Record.allocate(plan, desired), monitor)
    assert record.aborted and "tracking error" in record.abort_reason
    k = record.ticks_done - 1
    q_ref, qd_ref, kp, kd, _ = sent[-1]
    assert len(sent) == record.ticks_done  # rows 0..k-1, then the hold in place of row k
    assert np.array_equal(q_ref, record.q[k]) and np.all(qd_ref == 0)
    assert np.array_equal(kp, hold_kp) and np.array_equal(kd, hold_kd)


def test_a_late_tick_within_the_period_is_not_an_overrun():
    driver = NullDriver(("a", "b"), limits(), 1e-3)
    with driver:
        driver.enable()
        loop = Loop(driver, LateClock(every=2, late_ns=PERIOD), PERIOD, overrun_budget=1)
        record = loop.play(_record(0.1))
    assert record.complete and record.overruns() == 0
    assert record.lateness_ns.max() == PERIOD


def test_driver_fault_ends_the_trial_with_its_reason():
    driver = FaultyDriver(("a", "b"), limits(), 1e-3, fail_at=10)
    with driver:
        driver.enable()
        record = Loop(driver, LockstepClock(), PERIOD).play(_record())
    assert record.aborted and record.ticks_done == 10
    assert record.abort_reason == "tick 10: motor 2: over-current"


def test_stop_flag_interrupts_at_the_next_tick():
    stop = StopFlag()
    stop.set("stopped by SIGTERM", 15)
    driver = NullDriver(("a", "b"), limits(), 1e-3)
    with driver:
        driver.enable()
        record = Loop(driver, LockstepClock(), PERIOD, stop=stop).play(_record())
    assert record.interrupted and not record.complete
    assert record.ticks_done == 1  # the sample of the tick that saw the flag is kept
    assert "SIGTERM" in record.abort_reason


def test_feedforward_is_clamped_to_the_torque_limit_on_the_arm():
    config = load_config("default").replace(**{"arm.plane": "horizontal"})
    plan, desired = hold_trial(config, 0.05)
    plan.kp[:] = 0
    plan.kd[:] = 0
    plan.tau_ff[:] = 1000.0
    with build_driver(config) as driver:
        driver.enable()
        record = Loop(driver, LockstepClock(), PERIOD).play(Record.allocate(plan, desired))
    assert np.allclose(record.tau[1:], config.arm.limits.torque, rtol=1e-6)


def test_lockstep_sim_trials_are_deterministic():
    config = load_config("default")
    plan, desired = hold_trial(config, 0.3)
    records = []
    for _ in range(2):
        with build_driver(config) as driver:
            driver.enable()
            loop = Loop(driver, LockstepClock(start_ns=0), PERIOD)
            records.append(loop.play(Record.allocate(plan, desired)))
    assert np.array_equal(records[0].q, records[1].q)
    assert np.array_equal(records[0].tau, records[1].tau)


@pytest.mark.parametrize(
    ("q", "qd", "tau", "ref", "expected"),
    [
        ([0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], None),
        ([1.5, 0.0], [0.0, 0.0], [0.0, 0.0], [1.5, 0.0], "a: position 1.5 outside [-1, 1] rad"),
        ([0.0, 0.0], [0.0, -3.0], [0.0, 0.0], [0.0, 0.0], "b: velocity -3 outside +-2 rad/s"),
        ([0.0, 0.0], [0.0, 0.0], [11.0, 0.0], [0.0, 0.0], "a: torque 11 outside +-10.01 N m"),
        ([0.0, 0.2], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], "b: tracking error -0.2 outside"),
        ([math.nan, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0], "a: non-finite position"),
    ],
)
def test_safety_monitor_names_the_joint_and_the_limit(q, qd, tau, ref, expected):
    monitor = SafetyMonitor(limits(), envelope=math.radians(10), joint_names=("a", "b"))
    reason = monitor.check(*(np.asarray(x, float) for x in (q, qd, tau, ref)))
    if expected is None:
        assert reason is None
    else:
        assert reason is not None and reason.startswith(expected)


def test_a_fault_in_the_hold_after_a_safety_abort_keeps_the_safety_reason():
    # Position limit at 0.25 rad, a set-point running out through it: the safety monitor ends
    # the trial; the hold the loop then writes faults. The trial's reason is the first one.
    driver = NullDriver(("a", "b"), limits(), 1e-3)
    record = _record()
    record.plan.q_ref[:] = np.linspace(0, 2.0, record.plan.ticks)[:, None]
    lim = JointLimits(np.full(2, -0.25), np.full(2, 0.25), np.full(2, 2.0), np.full(2, 10.0))
    monitor = SafetyMonitor(lim, envelope=10.0, joint_names=("a", "b"))
    hold = (np.full(2, 5.0), np.full(2, 1.0))
    with driver:
        driver.enable()
        loop = Loop(driver, LockstepClock(), PERIOD, hold_gains=hold)
        played = []

        def write_then_fail(*command):
            played.append(command)
            if not (command[2] == hold[0]).all():
                return NullDriver._write(driver, *command)
            raise DriverFault("motor 1: 6 consecutive replies missed (watchdog)", motor_id=1)

        driver._write = write_then_fail
        record = loop.play(record, monitor)
    assert record.aborted
    assert "position" in record.abort_reason and "watchdog" not in record.abort_reason
    assert (played[-1][2] == hold[0]).all()  # the hold was written, and refused
