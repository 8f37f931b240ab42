"""The stop: bring the arm to rest and hold it there before the motors are released.

One rule: the motors are released only at rest, or after a bounded time that is logged as such.
The stop runs after every abort, stop and fault, and at the end of every run, converged or not,
so ``disable()`` always finds the arm at rest:

    braking:  a jerk-limited ruckig stop from the measured state (``safety.brake_acceleration``
              and ``brake_jerk``), with the reset gains and the torque that holds the arm where
              the stop begins (``Settle.bias_at``)
    holding:  hold where the stop ended, in ``REST_WINDOW_S`` chunks, until every joint the
              driver still controls stays under ``safety.rest_velocity`` for a whole chunk (at
              rest), or ``safety.brake_timeout`` has passed
    released: the caller may disable the motors; the stop's record (``Brake``) says how the
              arm was, and goes to ``run.json`` and, for a trial, into the trial's file

Signals during a stop never cut it short: the stop plays through a loop whose stop flag is the
run's ``escalation``, which no handler sets; the third signal of a run turns it into an immediate
damped stop (``kp = 0``, ``kd = safety.damping_kd``, no set-point), held until at rest or the
same time bound. Joints the driver lost to a fault (``Driver.lost_joints``) are damped by the
driver; they cannot be seen at rest, so the hold then lasts the whole bound.
"""

from __future__ import annotations

import numpy as np

from runtime.config import RunConfig
from runtime.control.loop import NeverStop
from runtime.control.player import Player
from runtime.control.settle import Settle
from runtime.paths import motion
from runtime.trial import Brake, Record

REST_WINDOW_S = 0.05
"""A stop's hold is played in chunks this long; at rest when a whole chunk is below the speed."""

__all__ = ["REST_WINDOW_S", "Brake", "Stop"]


class Stop:
    """The stop of the module docstring, through ``player``, holding with ``settle``'s bias."""

    def __init__(self, config: RunConfig, player: Player, settle: Settle) -> None:
        self.config = config
        self.player = player
        self.settle = settle

    def brake_and_hold(self, why: str = "stop") -> Brake:
        """Bring the arm to rest and hold it there: the stop of the module docstring.

        Returns the stop's record; the motors may be released when it returns. Never raises for
        what the arm or the driver does: a driver that refuses commands ends the stop early,
        with the reason in ``note``.
        """
        safety = self.config.safety
        rate = self.config.loop.rate_hz
        driver, loop = self.player.driver, self.player.loop
        n = driver.joints
        hold_limit = max(1, round(safety.brake_timeout * rate))
        chunk = max(2, round(REST_WINDOW_S * rate))
        escalation = loop.stop.escalation
        first = self.player.current_state()
        before = (first.q.copy(), first.qd.copy())
        finite = bool(np.all(np.isfinite(first.q)) and np.all(np.isfinite(first.qd)))
        damped = bool(escalation) or not finite
        ticks = 0
        held = 0
        at_rest, lost = False, set(driver.lost_joints)
        note = None if finite else "non-finite state: damped stop"
        last: Record | None = None
        # One real-time section for the whole stop: the chunks follow each other without a gap.
        with self.player.section() as report:
            self.player.realtime_notice(report)
            if not damped:
                bias = self._feedforward(before[0])
                brake, q_end = self._brake_record(first.q, first.qd, bias)
                last = loop.play(brake, stop=escalation)
                ticks += last.ticks_done
                if last.aborted:
                    note = f"the driver refused the brake: {last.abort_reason}"
                damped = last.interrupted
                while not (damped or last.aborted) and held < hold_limit:
                    last = loop.play(self._hold_record(q_end, chunk, bias), stop=escalation)
                    ticks += last.ticks_done
                    held += last.ticks_done
                    if last.aborted:
                        note = f"the driver refused the hold: {last.abort_reason}"
                    damped = last.interrupted
                    at_rest, lost = self._at_rest(last)
                    if at_rest and not lost:
                        break
            if damped and not (last is not None and last.aborted):
                held = 0
                while held < hold_limit:
                    last = loop.play(self._damping_record(chunk), stop=NeverStop())
                    ticks += last.ticks_done
                    held += last.ticks_done
                    if last.aborted:
                        note = f"the driver refused the damped stop: {last.abort_reason}"
                        break
                    at_rest, lost = self._at_rest(last)
                    if at_rest and not lost:
                        break
        end = self.player.current_state()
        lost = set(driver.lost_joints)
        names = driver.joint_names
        if note is None and not at_rest:
            note = f"not at rest after the {safety.brake_timeout:g} s hold: released at the bound"
        elif note is None and lost:
            note = (f"{', '.join(names[j] for j in sorted(lost))} lost to the fault: damped for "
                    f"the whole {safety.brake_timeout:g} s bound, then released")

        def known(values: np.ndarray) -> list[float | None]:
            return [None if j in lost else float(values[j]) for j in range(n)]

        return Brake(
            why=why,
            ticks=ticks,
            duration_s=ticks / rate,
            speed_before=known(np.abs(before[1])),
            speed_released=known(np.abs(end.qd)),
            position_released=known(end.q),
            at_rest=at_rest,
            damped=damped,
            lost_joints=[names[j] for j in sorted(lost)],
            note=note,
        )

    def _brake_record(
        self, q0: np.ndarray, qd0: np.ndarray, bias: np.ndarray
    ) -> tuple[Record, np.ndarray]:
        """The jerk-limited ruckig stop from ``(q0, qd0)`` with the reset gains and the
        feedforward ``bias``; and where it ends."""
        cfg = self.config.reset
        _, q, qd, _ = motion.brake(
            q0.copy(),
            qd0.copy(),
            np.asarray(self.config.safety.brake_acceleration),
            np.asarray(self.config.safety.brake_jerk),
            self.config.loop.rate_hz,
        )
        kp, kd = np.asarray(cfg.kp, float), np.asarray(cfg.kd, float)
        plan, path = self.player.hold_plan(q, qd, kp, kd, bias)
        return Record.allocate(plan, path), q[-1].copy()

    def _hold_record(self, q_hold: np.ndarray, ticks: int, bias: np.ndarray) -> Record:
        cfg = self.config.reset
        q = np.broadcast_to(q_hold, (ticks, q_hold.shape[0])).copy()
        kp, kd = np.asarray(cfg.kp, float), np.asarray(cfg.kd, float)
        plan, path = self.player.hold_plan(q, np.zeros_like(q), kp, kd, bias)
        return Record.allocate(plan, path)

    def _feedforward(self, q: np.ndarray) -> np.ndarray:
        """The torque that holds the arm at rest at ``q``, where a stop begins
        (``Settle.bias_at``), within the torque limit; the settle's own bias where the model
        gives no finite value there. The hold's stiffness takes up the rest."""
        tau = self.settle.bias_at(q)
        if not np.all(np.isfinite(tau)):
            return self.settle.hold_bias
        limit = self.player.driver.limits.torque
        return np.clip(tau, -limit, limit)

    def _damping_record(self, ticks: int) -> Record:
        """Pure damping: no set-point to follow, no stiffness, no feedforward."""
        n = self.player.driver.joints
        state = self.player.current_state()
        q = np.broadcast_to(np.nan_to_num(state.q), (ticks, n)).copy()
        kd = np.asarray(self.config.safety.damping_kd, float)
        plan, path = self.player.hold_plan(q, np.zeros_like(q), np.zeros(n), kd, np.zeros(n))
        return Record.allocate(plan, path)

    def _at_rest(self, record: Record) -> tuple[bool, set[int]]:
        """Whether every joint the driver still controls stayed under the rest speed on every
        tick of the chunk just played; and the joints it lost (their readings are stale)."""
        driver = self.player.driver
        lost = set(driver.lost_joints)
        joints = [j for j in range(driver.joints) if j not in lost]
        done = record.ticks_done
        if done == 0 or not joints:
            return not joints, lost
        speeds = record.qd[:done][:, joints]
        return bool(np.all(np.abs(speeds) <= self.config.safety.rest_velocity)), lost
