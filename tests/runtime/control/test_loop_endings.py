"""How a trial ends in the loop, to the command: stop requests, faults and the hold after them.

``runtime/control/loop.py`` is the specification. A stop request names its reason once (a later
request only counts; a fault takes precedence over a signal's reason); the run's third signal
escalates a brake. A trial ended by a stop request that is a fault is aborted (the run exits 3),
by a signal interrupted (130). A driver fault in a tick is answered in the same tick by one
hold command (the measured position, no velocity, the hold gains, the row's feedforward), so
the healthy joints are held until the caller brakes; a fault in the hold after a trial already
ended is not answered by another.
"""

from __future__ import annotations

import math
import signal

import numpy as np

from drivers.base import JointLimits
from runtime.bench.suite import NullDriver, bench_config, hold_trial
from runtime.control.loop import ESCALATE_AT_SIGNALS, LockstepClock, Loop, StopFlag
from runtime.control.safety import SafetyMonitor
from runtime.errors import DriverFault
from runtime.trial import Record

PERIOD = 1_000_000
HOLD = (np.array([30.0, 20.0]), np.array([2.0, 1.5]))


def limits(torque: float = 10.0) -> JointLimits:
    return JointLimits(np.full(2, -1.0), np.full(2, 1.0), np.full(2, 2.0), np.full(2, torque))


class Motors(NullDriver):
    """A driver whose measured state moves on every read (so "where the arm is now" differs
    from any earlier sample), that keeps every command it was sent, and whose ``fail_at``-th
    write (0-based) raises a DriverFault after it was sent, as a bus driver finds a fault in the
    replies to the commands it has just sent."""

    def __init__(self, fail_at: int | None = None, torque: float = 10.0,
                 fail_on_hold: bool = False) -> None:
        super().__init__(("a", "b"), limits(torque), 1e-3)
        self.fail_at, self.fail_on_hold = fail_at, fail_on_hold
        self.sent: list[tuple[np.ndarray, ...]] = []
        self.readings: list[tuple[np.ndarray, ...]] = []

    def _read(self, q, qd, tau) -> None:
        k = len(self.readings) + 1
        q[:] = (0.001 * k, -0.002 * k)
        qd[:] = (0.01 * k, 0.02)
        tau[:] = (0.5, -0.5)
        self.readings.append((q.copy(), qd.copy(), tau.copy()))

    def _write(self, q_ref, qd_ref, kp, kd, tau_ff) -> None:
        self.sent.append(tuple(np.array(x, copy=True) for x in (q_ref, qd_ref, kp, kd, tau_ff)))
        if len(self.sent) - 1 == self.fail_at:
            raise DriverFault("motor 2: over-current", motor_id=2)
        if self.fail_on_hold and np.array_equal(kp, HOLD[0]):
            raise DriverFault("motor 1: 6 consecutive replies missed (watchdog)", motor_id=1)


def trial(seconds: float = 0.05) -> Record:
    plan, desired = hold_trial(bench_config(), seconds)
    plan.tau_ff[:] = np.linspace(0.1, 0.9, plan.ticks)[:, None] * (1.0, -1.0)  # rows differ
    return Record.allocate(plan, desired)


# -- stop requests ------------------------------------------------------------------------------


def test_only_requests_with_a_signal_count_as_signals_one_each():
    stop = StopFlag()
    stop.set("log writer died", fault=True)
    assert stop.signals == 0
    stop.set("stopped by SIGINT", signal.SIGINT)
    assert stop.signals == 1
    stop.set("stopped by SIGINT", signal.SIGINT)
    stop.set("stopped by SIGTERM", signal.SIGTERM)
    assert stop.signals == 3


def test_the_first_signal_names_the_stop_and_later_signals_do_not_replace_it():
    stop = StopFlag()
    stop.set("stopped by SIGINT", signal.SIGINT)
    stop.set("stopped by SIGTERM", signal.SIGTERM)
    assert (stop.reason, stop.signal, stop.fault) == ("stopped by SIGINT", signal.SIGINT, False)


def test_a_fault_replaces_a_signals_reason_but_not_an_earlier_fault():
    stop = StopFlag()
    stop.set("stopped by SIGINT", signal.SIGINT)
    stop.set("log writer died", fault=True)
    assert (stop.reason, stop.signal, stop.fault) == ("log writer died", None, True)
    stop.set("disk full", fault=True)
    stop.set("stopped by SIGTERM", signal.SIGTERM)
    assert (stop.reason, stop.fault) == ("log writer died", True)


def test_a_first_fault_is_kept_by_a_second_fault():
    stop = StopFlag()
    stop.set("log writer died", fault=True)
    stop.set("disk full", fault=True)
    assert stop.reason == "log writer died"


def test_the_brake_escalates_at_the_third_signal_exactly():
    stop = StopFlag()
    assert ESCALATE_AT_SIGNALS == 3
    for n in range(1, ESCALATE_AT_SIGNALS):
        stop.set("stopped by SIGINT", signal.SIGINT)
        assert not stop.escalation, n
    stop.set("stopped by SIGINT", signal.SIGINT)
    assert stop.escalation
    assert stop.escalation.reason == "3 signals: immediate damped stop"


def test_a_stop_request_that_is_a_fault_aborts_the_trial_not_interrupts_it():
    stop = StopFlag()
    stop.set("log writer died", fault=True)
    with Motors() as driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=0), PERIOD, stop=stop).play(trial())
    assert record.aborted is True and not record.interrupted
    assert record.abort_reason == "tick 0: log writer died"


def test_a_signal_interrupts_the_trial_not_aborts_it():
    stop = StopFlag()
    stop.set("stopped by SIGTERM", signal.SIGTERM)
    with Motors() as driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=0), PERIOD, stop=stop).play(trial())
    assert record.interrupted and not record.aborted


# -- a driver fault and the hold in the same tick -----------------------------------------------


def test_a_driver_fault_is_answered_in_the_same_tick_by_one_hold_where_the_arm_is_now():
    k = 7
    record = trial()
    with Motors(fail_at=k) as driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=0), PERIOD, hold_gains=HOLD).play(record)
    assert record.aborted and record.abort_reason == f"tick {k}: motor 2: over-current"
    # Rows 0..k sent (row k's replies carried the fault), then exactly one hold.
    assert len(driver.sent) == k + 2
    q_ref, qd_ref, kp, kd, tau_ff = driver.sent[-1]
    # Held where the driver measures the arm after the fault: one reading more than the rows.
    assert len(driver.readings) == k + 2
    assert np.array_equal(q_ref, driver.readings[-1][0])
    assert not np.array_equal(q_ref, record.q[k])
    assert np.array_equal(qd_ref, np.zeros(2))
    assert np.array_equal(kp, HOLD[0]) and np.array_equal(kd, HOLD[1])
    assert np.array_equal(tau_ff, record.plan.tau_ff[k])


def test_without_hold_gains_a_driver_fault_ends_the_trial_with_no_command_after_it():
    k = 4
    with Motors(fail_at=k) as driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=0), PERIOD).play(trial())
    assert record.aborted and record.abort_reason == f"tick {k}: motor 2: over-current"
    assert len(driver.sent) == k + 1 and len(driver.readings) == k + 1


def test_a_fault_in_the_hold_after_a_safety_abort_is_not_answered_by_another_hold():
    record = trial(0.1)
    record.plan.q_ref[:] = np.linspace(0, 2.0, record.plan.ticks)[:, None]
    monitor = SafetyMonitor(limits(), envelope=math.radians(0.5), joint_names=("a", "b"))
    with Motors(fail_on_hold=True) as driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=0), PERIOD, hold_gains=HOLD).play(
            record, monitor)
    assert record.aborted and "tracking error" in record.abort_reason
    holds = [cmd for cmd in driver.sent if np.array_equal(cmd[2], HOLD[0])]
    assert len(holds) == 1 and driver.sent[-1] is holds[0]
    assert len(driver.readings) == record.ticks_done  # no reading for a second hold


def test_the_record_keeps_the_plan_as_sent_with_its_feedforward_within_the_limit():
    record = trial(0.02)
    record.plan.tau_ff[:, 0] = 50.0
    record.plan.tau_ff[:, 1] = -50.0
    with Motors(torque=4.0) as driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=0), PERIOD).play(record)
    assert record.complete
    # The record's plan is what the log shows as the command: what the motors were sent.
    assert np.all(record.plan.tau_ff[:, 0] == 4.0) and np.all(record.plan.tau_ff[:, 1] == -4.0)
