"""What the benchmarks share: a driver that does nothing, the bench's arm, hold plans, the
lateness statistics, and a player of plans through the loop.

``runtime.bench.suite`` (the sections and their verdicts) and the logging, status and Foxglove
benchmarks next to the code they measure (``runtime.bench.log_writer``,
``runtime.bench.status_path``, ``runtime.bench.foxglove_view``) all use these; keeping them here,
apart from ``runtime.bench.suite``, keeps the packages free of import cycles.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from drivers.base import ArmDescription, Driver, JointLimits
from runtime.config import RunConfig, load_config
from runtime.control.hardware import arm_description
from runtime.control.loop import Loop, RealTimeClock
from runtime.trial import DesiredPath, Plan, Record


class NullDriver(Driver):
    """A driver with no hardware: reads return the last command's set-point. For measuring."""

    name = "null"

    @classmethod
    def from_settings(cls, settings: Any, arm: ArmDescription, *, gui: bool = False) -> NullDriver:
        return cls(arm.joint_names, arm.limits, arm.period_s)

    def _open(self) -> None:
        self._q = np.zeros(self.joints)

    def _enable(self) -> None:
        pass

    def _read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        q[:] = self._q

    def _write(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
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


def bare_lateness(config: RunConfig, ticks: int) -> np.ndarray:
    """The wait strategy alone: sleep then spin to each deadline, no work; lateness in ns."""
    period = round(1e9 / config.loop.rate_hz)
    clock = RealTimeClock(config.loop.spin_us * 1000)
    late = np.zeros(ticks, np.int64)
    t0 = clock.now_ns() + period
    for i in range(ticks):
        deadline = t0 + i * period
        late[i] = clock.wait_until(deadline) - deadline
    return late


@contextlib.contextmanager
def bench_driver(config: RunConfig, kind: str) -> Iterator[Driver]:
    if kind == "null":
        driver: Driver = NullDriver.from_settings(None, arm_description(config))
    else:
        from runtime.control.hardware import build_driver

        driver = build_driver(config.replace(**{"driver.name": kind}))
    with driver:
        driver.enable()
        yield driver


@contextlib.contextmanager
def loop_player(config: RunConfig, driver_kind: str = "sim") -> Iterator[Callable[[Record], None]]:
    """A function that plays a record through the real loop and a driver, in real time.

    The loop, logging and status benchmarks all play through it, so each off/on comparison is
    the runtime's own loop with the arm's driver. The caller enters the real-time section.
    """
    period = round(1e9 / config.loop.rate_hz)
    with bench_driver(config, driver_kind) as driver:
        clock = RealTimeClock(config.loop.spin_us * 1000)
        loop = Loop(driver, clock, period, overrun_budget=10**9)

        def play(record: Record) -> None:
            loop.play(record, None)

        yield play
