"""Hand guiding: the arm held with zero stiffness and its gravity compensated, so a person can
move it, its motion recorded (``malc record``).

Per tick, on the run's clock and rate: read the state, check it against the limits (position
window, speed, torque; there is no path to track), and send ``kp = 0``, ``kd = damping`` and the
feedforward that holds the arm where it is measured, ``tau_ff = G(q)`` by the configured model
(its full form, gravity included), within the torque limit. The arm then weighs nothing and
goes where it is led; a model's gravity error is felt as a weight the person carries. The rows
go to ``sink`` a chunk at a time (``CHUNK_S``), from a thread of their own so that writing never
delays a tick.

The driver must say it can (``DriverCapabilities.hand_guiding``); a limit broken ends the
recording at that tick, and whoever called brakes the arm (``runtime.control.stop``).
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.base import Driver
from runtime.control.loop import Loop
from runtime.control.safety import SafetyMonitor
from runtime.errors import DriverFault

CHUNK_S = 0.1
"""Rows are handed to the sink this often (s of the recording)."""

Sink = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], None]
"""``sink(time_ns, q, qd, tau)``: wall-clock times (K,) in ns, joint rows (K, n)."""


@dataclass
class FreeDriveResult:
    """How the hold ended: ticks played, and the reason when not by its time or a stop."""

    ticks: int
    aborted: bool = False
    interrupted: bool = False
    reason: str | None = None
    overruns: int = 0


class FreeDrive:
    """The hand-guiding hold of the module docstring.

    ``gravity(q)`` is the torque (n,) that holds the arm at rest at ``q`` (N m); ``damping``
    the motors' ``kd`` per joint (N m s/rad; zero: the arm moves as freely as it can).
    """

    def __init__(
        self,
        driver: Driver,
        loop: Loop,
        gravity: Callable[[np.ndarray], np.ndarray],
        damping: np.ndarray,
        safety: SafetyMonitor,
    ) -> None:
        caps = driver.capabilities()
        if not caps.hand_guiding:
            from runtime.errors import BadInput

            raise BadInput(f"driver {driver.name!r} cannot hold the arm with zero stiffness and "
                           "gravity compensation (its capabilities say no hand_guiding)")
        self.driver = driver
        self.loop = loop
        self.gravity = gravity
        self.damping = np.asarray(damping, dtype=float)
        self.safety = safety

    def run(self, sink: Sink, ticks: int | None = None) -> FreeDriveResult:
        """Hold the arm free for ``ticks`` ticks (None: until the loop's stop flag), every row to
        ``sink``. Never raises for what the arm does: the result says how it ended."""
        driver, loop = self.driver, self.loop
        n = driver.joints
        clock, period, stop = loop.clock, loop.period_ns, loop.stop
        chunk = max(1, round(CHUNK_S * 1e9 / period))
        rows: queue.Queue[tuple[np.ndarray, ...] | None] = queue.Queue()
        failed: list[BaseException] = []

        def write() -> None:
            while (item := rows.get()) is not None:
                try:
                    sink(*item)
                except BaseException as exc:  # noqa: BLE001 - reported to the loop below
                    failed.append(exc)
                    return

        writer = threading.Thread(target=write, name="malc-record-writer", daemon=True)
        writer.start()
        times = np.zeros(chunk, dtype=np.int64)
        q, qd, tau = (np.zeros((chunk, n)) for _ in range(3))
        zeros = np.zeros(n)
        low, high = -driver.limits.torque, driver.limits.torque
        offset = clock.epoch_offset_ns()
        result = FreeDriveResult(0)
        i = 0
        t0 = clock.now_ns() + period
        try:
            while ticks is None or result.ticks < ticks:
                deadline = t0 + result.ticks * period
                now = clock.wait_until(deadline)
                if now - deadline > period:
                    result.overruns += 1
                    t0 = now - result.ticks * period  # no catching up after a stall
                times[i] = now + offset
                driver.read_into(q[i], qd[i], tau[i])
                why = self.safety.check(q[i], qd[i], tau[i], q[i])
                if why is not None:
                    result.aborted, result.reason = True, f"tick {result.ticks}: {why}"
                    i += 1
                    break
                if stop:
                    result.interrupted, result.reason = not stop.fault, stop.reason
                    result.aborted = bool(stop.fault)
                    break
                if failed:
                    result.aborted = True
                    result.reason = f"writing the recording: {failed[0]}"
                    break
                hold = np.clip(self.gravity(q[i]), low, high)
                driver.send(q[i], zeros, zeros, self.damping, hold)
                result.ticks += 1
                i += 1
                if i == chunk:
                    rows.put((times.copy(), q.copy(), qd.copy(), tau.copy()))
                    i = 0
        except DriverFault as exc:
            result.aborted, result.reason = True, f"tick {result.ticks}: {exc}"
        finally:
            if i:
                rows.put((times[:i].copy(), q[:i].copy(), qd[:i].copy(), tau[:i].copy()))
            rows.put(None)
            writer.join()
        if failed and not result.aborted:
            result.aborted, result.reason = True, f"writing the recording: {failed[0]}"
        return result
