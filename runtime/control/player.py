"""Playing motions through the loop: a trial's plan, or a move, hold or brake made on the spot.

The settle (``runtime.control.settle``), the stop (``runtime.control.stop``) and the trials
(``runtime.control.sequencer``) all play through one ``Player``: it asks for the configured
clock's real-time section around each play (and says once if the system refused it), builds the
plan of a motion that is not a trial (a path held with given gains and a feedforward, clamped to
the torque limit as the driver will send it), and reads the arm's state.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import numpy as np

from drivers.base import Driver, JointState
from runtime.config import RunConfig
from runtime.control.loop import Loop, realtime_section
from runtime.control.safety import SafetyMonitor
from runtime.trial import DesiredPath, Plan, Record


class Player:
    """The loop, its real-time section and the driver, for whoever moves the arm."""

    def __init__(
        self, config: RunConfig, driver: Driver, loop: Loop, on_notice: Callable[[str], None]
    ) -> None:
        self.config = config
        self.driver = driver
        self.loop = loop
        self.on_notice = on_notice
        self.state = JointState.zeros(driver.joints)
        self._notice_given = False

    def section(self) -> contextlib.AbstractContextManager:
        """The real-time section for the configured clock (nothing to ask for in lockstep)."""
        if not self.loop.clock.realtime:
            return contextlib.nullcontext(None)
        return realtime_section(self.config.loop.realtime_priority, self.config.loop.cpu)

    def realtime_notice(self, report: object) -> None:
        """Say once per run what the system refused of the real-time section (its notice)."""
        notice = getattr(report, "notice", None)
        if notice and not self._notice_given:
            self._notice_given = True
            self.on_notice(notice)

    def play(
        self,
        record: Record,
        reference: np.ndarray | None = None,
        safety: SafetyMonitor | None = None,
    ) -> Record:
        """Play ``record``'s plan in a real-time section of its own (``Loop.play``)."""
        with self.section() as report:
            self.realtime_notice(report)
            return self.loop.play(record, safety, reference)

    def hold_plan(
        self, q: np.ndarray, qd: np.ndarray, kp: np.ndarray, kd: np.ndarray, bias: np.ndarray
    ) -> tuple[Plan, DesiredPath]:
        """The plan that follows ``(q, qd)`` (rad, rad/s, one row per tick) with gains ``kp``,
        ``kd`` and the constant feedforward ``bias`` (N m), as sent (clamped to the torque
        limit); and the path as its desired one."""
        t = np.arange(q.shape[0]) * self.config.period
        tau = np.broadcast_to(bias, q.shape).copy()
        plan = Plan(trial=-1, t=t, q_ref=q, qd_ref=qd, tau_ff=tau, kp=kp, kd=kd)
        plan.clamp_feedforward(self.driver.limits.torque)  # the command as sent
        return plan, DesiredPath(t=t, q=q, qd=qd, qdd=np.zeros_like(q))

    def current_state(self) -> JointState:
        """The driver's latest measurement (its own arrays, refilled on every call)."""
        return self.driver.read(self.state)
