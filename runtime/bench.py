"""Benchmarks: ratios measured side by side in one run, never timed tests.

Sections (each a function returning a dict of plain numbers):

- ``loop``: the real-time loop with the sim driver at the configured rate against a bare loop
  with the same wait strategy (sleep then spin) and no work: lateness p50/p99/p99.9/max,
  overruns, and per-tick work time.
- ``tick_cost``: the runtime's own per-tick work, with a driver that does nothing (lockstep, so
  nothing waits): the loop's bookkeeping, safety check and record writes, excluding PyBullet.
- ``lockstep``: ticks per second of the lockstep loop with the sim driver, against bare
  PyBullet stepping of the same arm (the same substeps and impedance law written as plainly as
  PyBullet allows, and ``stepSimulation`` alone).
- ``logging`` and ``status``: the real-time loop with MCAP logging (or Zenoh status) on and
  off, side by side.
- ``can``: per-tick round trip through python-can's virtual bus with 2 and 6 emulated motors.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from drivers.base import Driver, JointLimits
from runtime.config import RunConfig, load_config
from runtime.loop import LockstepClock, Loop, RealTimeClock, realtime_section
from runtime.safety import SafetyMonitor
from runtime.trial import DesiredPath, Plan, Record


class NullDriver(Driver):
    """A driver with no hardware: reads return the last command's set-point. For measuring."""

    name = "null"

    @classmethod
    def from_config(cls, config: RunConfig, *, gui: bool = False) -> NullDriver:
        return cls(tuple(config.arm.joints), limits_of(config), config.period)

    def _open(self) -> None:
        self._q = np.zeros(self.joints)

    def _enable(self) -> None:
        pass

    def _read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        q[:] = self._q

    def _write(self, q_ref, qd_ref, kp, kd, tau_ff) -> None:  # noqa: ANN001 - hook signature
        self._q = q_ref

    def _disable(self) -> None:
        pass

    def _close(self) -> None:
        pass


def limits_of(config: RunConfig) -> JointLimits:
    lim = config.arm.limits
    return JointLimits(
        np.asarray(lim.position_min, float),
        np.asarray(lim.position_max, float),
        np.asarray(lim.velocity, float),
        np.asarray(lim.torque, float),
    )


def bench_config() -> RunConfig:
    """The default arm, horizontal plane, holding its start pose: a steady load for timing."""
    return load_config("default").replace(**{"arm.plane": "horizontal", "status.enabled": False})


def hold_trial(config: RunConfig, seconds: float) -> tuple[Plan, DesiredPath]:
    """A plan that holds the start pose with the learning gains for ``seconds``."""
    n = config.joints
    ticks = max(2, round(seconds * config.loop.rate_hz))
    t = np.arange(ticks) * config.period
    zeros = np.zeros((ticks, n))
    kp = np.asarray(config.learning.kp, float)
    kd = np.asarray(config.learning.kd, float)
    plan = Plan(0, t, zeros.copy(), zeros.copy(), zeros.copy(), kp, kd)
    return plan, DesiredPath(t, zeros.copy(), zeros.copy(), zeros.copy())


def lateness_stats(lateness_ns: np.ndarray, period_ns: int) -> dict:
    late = np.asarray(lateness_ns, dtype=np.int64)
    p50, p99, p999 = np.percentile(late, [50, 99, 99.9])
    return {
        "ticks": int(late.size),
        "lateness_p50_us": float(p50) / 1e3,
        "lateness_p99_us": float(p99) / 1e3,
        "lateness_p999_us": float(p999) / 1e3,
        "lateness_max_us": float(late.max()) / 1e3,
        "overruns": int((late > period_ns).sum()),
    }


def bare_loop(config: RunConfig, seconds: float) -> dict:
    """The wait strategy alone: sleep then spin to each deadline, record lateness, no work."""
    period = round(1e9 / config.loop.rate_hz)
    clock = RealTimeClock(config.loop.spin_us * 1000)
    ticks = max(2, round(seconds * config.loop.rate_hz))
    late = np.zeros(ticks, np.int64)
    work = np.zeros(ticks, np.int64)
    now_ns = time.perf_counter_ns
    with realtime_section(config.loop.realtime_priority, config.loop.cpu):
        t0 = clock.now_ns() + period
        for i in range(ticks):
            deadline = t0 + i * period
            now = clock.wait_until(deadline)
            late[i] = now - deadline
            work[i] = now_ns() - now
    return {**lateness_stats(late, period), "work_p50_us": float(np.median(work)) / 1e3}


@contextlib.contextmanager
def _driver(config: RunConfig, kind: str) -> Iterator[Driver]:
    if kind == "null":
        driver: Driver = NullDriver.from_config(config)
    else:
        from drivers import get_driver

        driver = get_driver(kind).from_config(config)
    with driver:
        driver.enable()
        yield driver


def timed_loop(
    config: RunConfig,
    seconds: float,
    driver_kind: str = "sim",
    *,
    realtime: bool = True,
    around: Callable[[Record], contextlib.AbstractContextManager] | None = None,
) -> tuple[Record, float]:
    """Play a hold plan through the real loop; returns the record and wall seconds taken."""
    period = round(1e9 / config.loop.rate_hz)
    plan, desired = hold_trial(config, seconds)
    with _driver(config, driver_kind) as driver:
        clock = RealTimeClock(config.loop.spin_us * 1000) if realtime else LockstepClock()
        loop = Loop(driver, clock, period, overrun_budget=10**9)
        safety = SafetyMonitor(driver.limits, envelope=1.0, joint_names=driver.joint_names)
        record = Record.allocate(plan, desired)
        context = around(record) if around is not None else contextlib.nullcontext()
        with context:
            if realtime:
                with realtime_section(config.loop.realtime_priority, config.loop.cpu):
                    start = time.perf_counter()
                    loop.play(record, safety)
                    elapsed = time.perf_counter() - start
            else:
                start = time.perf_counter()
                loop.play(record, safety)
                elapsed = time.perf_counter() - start
    if not record.complete:
        raise RuntimeError(f"bench trial ended early: {record.abort_reason}")
    return record, elapsed


def realtime_stats(record: Record, period_ns: int) -> dict:
    return lateness_stats(record.lateness_ns[: record.ticks_done], period_ns)


def bench_loop(config: RunConfig, seconds: float) -> dict:
    """Real-time loop with the sim driver against the bare loop, side by side."""
    period = round(1e9 / config.loop.rate_hz)
    bare = bare_loop(config, seconds)
    record, _ = timed_loop(config, seconds, "sim")
    # Work per tick: from the wake-up (actual time) to the next wait; the tick's deadline
    # leaves ``period - work`` to spare, which is what the loop must never run out of.
    actual = record.actual_ns[: record.ticks_done]
    return {
        "seconds": seconds,
        "rate_hz": config.loop.rate_hz,
        "bare": bare,
        "sim": realtime_stats(record, period),
        "p99_ratio_sim_over_bare": _ratio(
            realtime_stats(record, period)["lateness_p99_us"], bare["lateness_p99_us"]
        ),
        "sim_tick_interval_p50_us": float(np.median(np.diff(actual))) / 1e3,
    }


def bench_tick_cost(config: RunConfig, ticks: int = 20_000) -> dict:
    """The runtime's own per-tick work: the lockstep loop with a driver that does nothing."""
    seconds = ticks / config.loop.rate_hz
    _, elapsed = timed_loop(config, seconds, "null", realtime=False)
    record, elapsed_sim = timed_loop(config, seconds, "sim", realtime=False)
    return {
        "ticks": record.ticks_done,
        "runtime_per_tick_us": elapsed / record.ticks_done * 1e6,
        "sim_per_tick_us": elapsed_sim / record.ticks_done * 1e6,
    }


def bare_pybullet(config: RunConfig, ticks: int) -> dict:
    """PyBullet stepping of the same arm without malc: ticks per second two ways."""
    from drivers.sim import physics

    arm = physics.PyBulletArm(config)
    try:
        p, body, client = physics.pybullet, arm.body, arm.client
        joints = list(arm.joint_indices)
        steps = arm.substeps
        kp = np.asarray(config.learning.kp, float)
        kd = np.asarray(config.learning.kd, float)
        start = time.perf_counter()
        for _ in range(ticks * steps):
            p.stepSimulation(physicsClientId=client)
        step_only = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(ticks):
            for _ in range(steps):
                states = p.getJointStates(body, joints, physicsClientId=client)
                tau = [
                    -kp[j] * states[j][0] - kd[j] * states[j][1] for j in range(len(joints))
                ]
                p.setJointMotorControlArray(
                    body, joints, p.TORQUE_CONTROL, forces=tau, physicsClientId=client
                )
                p.stepSimulation(physicsClientId=client)
        impedance = time.perf_counter() - start
    finally:
        arm.close()
    return {
        "substeps": steps,
        "step_only_ticks_per_s": ticks / step_only,
        "impedance_ticks_per_s": ticks / impedance,
    }


def bench_lockstep(config: RunConfig, ticks: int) -> dict:
    seconds = ticks / config.loop.rate_hz
    record, elapsed = timed_loop(config, seconds, "sim", realtime=False)
    bare = bare_pybullet(config, ticks)
    malc = record.ticks_done / elapsed
    return {
        "ticks": record.ticks_done,
        "malc_lockstep_ticks_per_s": malc,
        **{f"bare_{k}": v for k, v in bare.items()},
        "ratio_vs_bare_impedance": malc / bare["impedance_ticks_per_s"],
        "ratio_vs_step_only": malc / bare["step_only_ticks_per_s"],
    }


def bench_logging(config: RunConfig, seconds: float) -> dict:
    """Real-time loop with the sim driver, MCAP logging off then on."""
    from runtime.logs import RunLogger

    period = round(1e9 / config.loop.rate_hz)
    off, _ = timed_loop(config, seconds, "sim")
    with tempfile.TemporaryDirectory() as tmp:
        logger = RunLogger(Path(tmp), "bench", config, list(config.arm.joints))
        try:
            plan, desired = hold_trial(config, seconds)
            record = logger.begin_trial(0, plan, desired, {"bench": "logging"})
            with _driver(config, "sim") as driver:
                clock = RealTimeClock(config.loop.spin_us * 1000)
                loop = Loop(driver, clock, period, overrun_budget=10**9)
                with realtime_section(config.loop.realtime_priority, config.loop.cpu):
                    loop.play(record, None)
            path = logger.end_trial(record, {"trial": 0})
            size = path.stat().st_size
        finally:
            logger.close()
    on_stats = realtime_stats(record, period)
    off_stats = realtime_stats(off, period)
    return {
        "seconds": seconds,
        "off": off_stats,
        "on": on_stats,
        "p99_delta_us": on_stats["lateness_p99_us"] - off_stats["lateness_p99_us"],
        "file_bytes": size,
        "file_bytes_per_s": size / seconds,
    }


def bench_status(config: RunConfig, seconds: float, port: int) -> dict:
    """Real-time loop with the sim driver, Zenoh status and telemetry off then on."""
    from runtime.status.publisher import StatusPublisher

    period = round(1e9 / config.loop.rate_hz)
    status_config = config.replace(
        **{"status.listen": [f"tcp/127.0.0.1:{port}"], "status.enabled": True}
    ).status
    off, _ = timed_loop(config, seconds, "sim")
    publisher = StatusPublisher(status_config, "bench")

    @contextlib.contextmanager
    def telemetry(record: Record) -> Iterator[None]:
        publisher.publish_state("running")
        publisher.start_telemetry(record)
        try:
            yield
        finally:
            publisher.stop_telemetry()

    try:
        on, _ = timed_loop(config, seconds, "sim", around=telemetry)
    finally:
        publisher.close()
    on_stats, off_stats = realtime_stats(on, period), realtime_stats(off, period)
    return {
        "seconds": seconds,
        "off": off_stats,
        "on": on_stats,
        "p99_delta_us": on_stats["lateness_p99_us"] - off_stats["lateness_p99_us"],
    }


def _ratio(a: float, b: float) -> float | None:
    return a / b if b else None
