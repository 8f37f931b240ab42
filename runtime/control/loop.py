"""The fixed-rate loop: plays a Plan row by row through a Driver and fills a Record.

Two clocks sit behind one interface:

- ``RealTimeClock``: sleeps until ``spin_ns`` before each deadline, then spins on
  ``time.perf_counter_ns`` (FACTS.md: sleeping straight to the deadline is 100-300 us late; sleep
  then spin is sub-microsecond at p99). ``realtime_section`` freezes the garbage collector for
  the trial and asks for SCHED_FIFO and a CPU of its own, with a one-line notice when refused.
- ``LockstepClock``: never waits. Each tick advances the simulation by one period (the driver's
  ``write`` steps the physics), so a trial runs as fast as the machine can and is deterministic.

Per tick: wait for the deadline, read the state into the record's row, check safety, write the
plan's row ``i``, advance ``record.progress``. Nothing on this path logs, prints, publishes or
grows a container; other threads and processes read the record's rows behind ``progress``.

Lateness is ``actual - scheduled`` in integer nanoseconds. A tick later than one period is an
overrun; a leaky counter (+1 per overrun, -1 per ``OVERRUN_LEAK_TICKS`` good ticks) above the
configured budget aborts the trial.
"""

from __future__ import annotations

import contextlib
import gc
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from drivers.base import Driver
from runtime.control.safety import SafetyMonitor
from runtime.errors import DriverFault
from runtime.trial import Record

OVERRUN_LEAK_TICKS = 100


ESCALATE_AT_SIGNALS = 3
"""The signal of a run that turns a brake in progress into an immediate damped stop."""


class StopFlag:
    """A request to stop the run, set by a signal handler or another thread.

    The loop checks it once per tick. The first request names the reason (and the signal, if
    one sent it); later requests only count, so a second Ctrl-C can neither clear nor replace
    the first. A request with ``fault=True`` (a dead log writer) is a fault, not an operator's
    stop: the trial ends as aborted, the run exits 3; it takes precedence over a signal's reason.

    Nothing ever clears the flag: the brake that follows a stop plays through a loop whose stop
    flag is ``escalation``, which only the ``ESCALATE_AT_SIGNALS``-th signal sets, so further
    signals cannot cut the brake short.
    """

    __slots__ = ("reason", "signal", "fault", "signals", "escalation")

    def __init__(self) -> None:
        self.signal: int | None = None
        self.reason: str | None = None
        self.fault = False
        self.signals = 0  # signals received so far (requests with a signal number)
        self.escalation = Escalation(self)

    def set(self, reason: str, signum: int | None = None, *, fault: bool = False) -> None:
        if signum is not None:
            self.signals += 1
        if self.reason is None or (fault and not self.fault):
            self.reason = reason
            self.signal = signum
            self.fault = fault

    def __bool__(self) -> bool:
        return self.reason is not None


class Escalation:
    """The stop flag of a brake: true once the run has had ``ESCALATE_AT_SIGNALS`` signals.

    No handler sets it; it reads the run's signal count, so an operator who keeps pressing
    Ctrl-C gets an immediate damped stop instead of the jerk-limited brake, never a release.
    """

    __slots__ = ("_flag",)
    fault = False

    def __init__(self, flag: StopFlag) -> None:
        self._flag = flag

    @property
    def reason(self) -> str:
        return f"{ESCALATE_AT_SIGNALS} signals: immediate damped stop"

    def __bool__(self) -> bool:
        return self._flag.signals >= ESCALATE_AT_SIGNALS


class NeverStop:
    """A stop flag nothing can set: for the damped stop, which only its time bound ends."""

    __slots__ = ()
    reason = None
    fault = False

    def __bool__(self) -> bool:
        return False


class Clock:
    """Base of the two clocks: ``now_ns`` and ``wait_until(deadline_ns) -> actual_ns``."""

    realtime = False

    def now_ns(self) -> int:
        raise NotImplementedError

    def wait_until(self, deadline_ns: int) -> int:
        raise NotImplementedError

    def epoch_offset_ns(self) -> int:
        """Add to this clock's times to get wall-clock (Unix epoch) nanoseconds."""
        return 0


class RealTimeClock(Clock):
    """Sleep until ``spin_ns`` before the deadline, then spin (monotonic perf counter)."""

    realtime = True

    def __init__(self, spin_ns: int = 200_000) -> None:
        self.spin_ns = int(spin_ns)

    def now_ns(self) -> int:
        return time.perf_counter_ns()

    def wait_until(self, deadline_ns: int) -> int:
        clock = time.perf_counter_ns
        remaining = deadline_ns - clock() - self.spin_ns
        if remaining > 0:
            time.sleep(remaining * 1e-9)
        now = clock()
        while now < deadline_ns:
            now = clock()
        return now

    def epoch_offset_ns(self) -> int:
        return time.time_ns() - time.perf_counter_ns()


class LockstepClock(Clock):
    """Simulated time: every deadline is met exactly, nothing waits."""

    def __init__(self, start_ns: int | None = None) -> None:
        self._now = time.time_ns() if start_ns is None else int(start_ns)

    def now_ns(self) -> int:
        return self._now

    def wait_until(self, deadline_ns: int) -> int:
        if deadline_ns > self._now:
            self._now = deadline_ns
        return self._now


@dataclass
class RealtimeReport:
    """What ``realtime_section`` obtained from the operating system."""

    fifo: bool = False
    cpu: int | None = None
    notice: str | None = None


@contextlib.contextmanager
def realtime_section(priority: int = 50, cpu: int = -1) -> Iterator[RealtimeReport]:
    """Freeze the GC and ask for SCHED_FIFO and one CPU for the calling thread, then restore.

    Threads started inside the section inherit its policy, so start helper threads (log writer,
    status) before entering it.
    """
    report = RealtimeReport()
    notices = []
    old_affinity = None
    old_policy = None
    if hasattr(os, "sched_setaffinity"):
        try:
            old_affinity = os.sched_getaffinity(0)
            cpus = sorted(old_affinity)
            target = cpus[-1] if cpu < 0 else cpu
            if len(cpus) > 1 or cpu >= 0:
                os.sched_setaffinity(0, {target})
                report.cpu = target
        except (OSError, ValueError) as exc:
            notices.append(f"CPU affinity refused ({getattr(exc, 'strerror', None) or exc})")
            old_affinity = None
    if priority > 0 and hasattr(os, "sched_setscheduler"):
        try:
            old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            report.fifo = True
        except (OSError, AttributeError) as exc:
            notices.append(f"SCHED_FIFO refused ({getattr(exc, 'strerror', None) or exc})")
            old_policy = None
    if notices:
        report.notice = "; ".join(notices) + ": running with normal scheduling"
    gc_was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield report
    finally:
        if gc_was_enabled:
            gc.enable()
        gc.unfreeze()
        if old_policy is not None:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, old_policy[0], old_policy[1])
        if old_affinity is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, old_affinity)


class Loop:
    """Plays plans through one driver at ``period_ns`` on one clock.

    ``hold_gains = (kp, kd)``: when a trial is aborted or stopped, the tick that found it sends
    one more command at once, holding the measured position with these gains and the row's
    feedforward, so the arm is held (not left on the last set-point of a trial gone wrong)
    until the caller brakes it.
    """

    def __init__(
        self,
        driver: Driver,
        clock: Clock,
        period_ns: int,
        *,
        overrun_budget: int = 20,
        stop: StopFlag | None = None,
        hold_gains: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> None:
        self.driver = driver
        self.clock = clock
        self.period_ns = int(period_ns)
        self.overrun_budget = int(overrun_budget)
        self.stop = stop if stop is not None else StopFlag()
        self.hold_gains = hold_gains

    def play(
        self,
        record: Record,
        safety: SafetyMonitor | None = None,
        reference: np.ndarray | None = None,
        *,
        stop: StopFlag | Escalation | NeverStop | None = None,
    ) -> Record:
        """Play ``record.plan`` tick by tick into ``record``; return it with how it ended.

        ``reference`` (default: the desired path) is what the tracking-error envelope compares
        the measured position with. A safety violation, driver fault, overrun budget or stop
        flag ends the trial at that tick: ``record.aborted``/``interrupted`` and
        ``abort_reason`` say why (a fault on the stop flag aborts, a signal interrupts),
        ``record.progress`` how far it got (the tick that found a violation is kept, so the log
        shows the offending sample). Nothing is raised.

        After an overrun the deadline grid is re-anchored at the late tick: the rows missed
        during a stall are played at the period, never back to back to catch up, so a stall
        costs one overrun, not one per missed period.

        ``stop`` replaces the loop's own stop flag for this play (the brake's ``escalation``).
        """
        plan = record.plan
        driver = self.driver
        clock = self.clock
        stop = self.stop if stop is None else stop
        period = self.period_ns
        budget = self.overrun_budget
        ref = record.desired.q if reference is None else reference
        q_rec, qd_rec, tau_rec = record.q, record.qd, record.tau
        sched_rec, actual_rec = record.scheduled_ns, record.actual_ns
        late_rec, over_rec = record.lateness_ns, record.overrun
        progress = record.progress
        # The plan is the command sent: its feedforward within the torque limit (plans are
        # clamped when they are built, so this changes nothing for them; the driver's ``send``
        # clamps every tick as well, for any caller).
        q_ref, qd_ref, tau_ff = plan.q_ref, plan.qd_ref, plan.clamp_feedforward(
            driver.limits.torque).tau_ff
        kp, kd = plan.kp, plan.kd
        read = driver.read_into
        write = driver.send
        check = safety.check if safety is not None else None
        missed_before = driver.missed_replies
        offset = clock.epoch_offset_ns()
        leaky = 0
        good = 0
        t0 = clock.now_ns() + period
        ticks = plan.ticks
        i = 0
        ended: str | None = None
        try:
            for i in range(ticks):
                deadline = t0 + i * period
                now = clock.wait_until(deadline)
                late = now - deadline
                sched_rec[i] = deadline + offset
                actual_rec[i] = now + offset
                late_rec[i] = late
                q_i = q_rec[i]
                read(q_i, qd_rec[i], tau_rec[i])
                if check is not None:
                    ended = check(q_i, qd_rec[i], tau_rec[i], ref[i])
                    if ended is not None:
                        record.aborted = True
                        break
                if stop:
                    ended = stop.reason
                    if stop.fault:
                        record.aborted = True
                    else:
                        record.interrupted = True
                    break
                write(q_ref[i], qd_ref[i], kp, kd, tau_ff[i])
                if late > period:
                    over_rec[i] = True
                    leaky += 1
                    good = 0
                    t0 = now - i * period
                    if leaky > budget:
                        ended = f"overrun budget exceeded ({leaky})"
                        record.aborted = True
                        break
                else:
                    good += 1
                    if good >= OVERRUN_LEAK_TICKS and leaky:
                        leaky -= 1
                        good = 0
                progress[0] = i + 1
            if ended is not None:
                progress[0] = i + 1
                record.abort_reason = f"tick {i}: {ended}"
                record.abort_tick = i
                if self.hold_gains is not None:
                    write(q_rec[i], np.zeros_like(q_rec[i]), *self.hold_gains, tau_ff[i])
        except DriverFault as exc:
            record.aborted = True
            if record.abort_reason is None:
                record.abort_reason = f"tick {i}: {exc}"
                record.abort_tick = i
            # else the fault came in the hold after the trial had already ended (a safety limit,
            # a stop): the first reason is the trial's, and the driver's own ``fault`` keeps the
            # second for whoever brakes next.
            if self.hold_gains is not None and ended is None:
                # A driver that faulted keeps commanding what it can (drivers.base): hold the
                # healthy joints where they are, in this same tick, until the caller brakes.
                q_now, qd_now, tau_now = (np.empty(plan.joints) for _ in range(3))
                try:
                    read(q_now, qd_now, tau_now)
                    write(q_now, np.zeros_like(q_now), *self.hold_gains, tau_ff[i])
                except DriverFault:
                    pass
        record.missed_replies = driver.missed_replies - missed_before
        return record
