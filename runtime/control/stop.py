"""The stop: bring the arm to rest and hold it there before the motors are released.

One rule: the motors are released only at rest, or after a bounded time that is logged as such.
The stop runs after every abort, stop and fault, and at the end of every run, converged or not,
so ``disable()`` always finds the arm at rest or the run says it did not:

    braking:  a jerk-limited ruckig stop from the measured state (``safety.brake_acceleration``
              and ``brake_jerk``), with the reset gains and the torque that holds the arm where
              the stop begins (``Settle.bias_at``)
    holding:  hold where the stop ended, in ``REST_WINDOW_S`` chunks, until the arm is at rest
              over a whole chunk (``at_rest``, below), or ``safety.brake_timeout`` has passed
    released: the caller may disable the motors; the stop's record (``Brake``) says how the
              arm was, and goes to ``run.json`` and, for a trial, into the trial's file

At rest means what the sensors can tell (``Stop.at_rest``): over a whole chunk, every joint
measured (none of the driver's ``unmeasured_joints``), every velocity reading within the rest
speed (``safety.rest_velocity``, raised to one count of the driver's velocity reading where that
is coarser: ``DriverCapabilities.velocity_resolution``), and the position, which a motor
resolves much more finely than its speed, moved no more than the rest speed allows over the
chunk plus one position count (the means of its first and last quarters, so sensor noise cannot
defeat it). On ``mit-can`` a velocity reading alone cannot tell 0.0366 rad/s from rest: the
position over 50 ms can (one count, 0.38 mrad, is 0.008 rad/s over the chunk).

A joint the driver lost to a fault but still measures (an MIT motor reporting an error code
still answers with its state) is watched like the others: the hold lasts while it moves, up to
the bound, and its speed at release is recorded. A joint the driver no longer measures (a silent
motor) cannot be seen at rest: the hold then lasts the whole bound, and its speed is unknown.

Signals during a stop never cut it short: the stop plays through a loop whose stop flag is the
run's ``escalation``, which no handler sets; the third signal of a run turns it into an
immediate damped stop: ``kp = 0``, ``kd = safety.damping_kd``, no set-point, and as feedforward
the torque that holds the arm where it is, refreshed every chunk, so a vertical arm is slowed by
the damping and does not fall; held until at rest or the same time bound. That torque is the
model's gravity torque there plus what the model misses of the arm's weight: when the stop
begins with the arm slow (a third signal during a brake or hold, or the run's last stop after
one), what the motors were applying just before, less what went into moving the arm (the
model's inverse dynamics for the measured motion), is the arm's weight as it is; else what the
settle found. A drift integrator takes up what is left (``Stop._weight_missed``).

Every tick of a stop is played into a ``StopRecord``: the trial file's while one is open (the
log writer streams it behind the loop, on the trial's channels), else one of the stop's own.
"""

from __future__ import annotations

import numpy as np

from runtime.arm.models import holding_torque, joint_inertia
from runtime.config import RunConfig
from runtime.control.loop import Escalation, NeverStop
from runtime.control.player import Player
from runtime.control.settle import Settle
from runtime.paths import motion
from runtime.trial import (
    BRAKE,
    DAMPED,
    HOLD,
    REST_WINDOW_S,
    Brake,
    DesiredPath,
    Plan,
    Record,
    StopRecord,
)

HOLD_BELOW = 0.1
"""rad/s: the damped stop holds the arm where it is (reset gains, the torque it found) once every
joint is slower than this."""
DRIFT_MARGIN = 2.0
"""The damped stop's drift integrator runs at ``kd T / (DRIFT_MARGIN I)`` per chunk
(``Stop._weight_missed``): 4 would be critically damped for the modelled inertia; 2 takes up
what the weight estimate missed twice as fast, ringing a little (damping ratio 0.7 on the
model, less on an arm heavier than it)."""
WEIGHT_FROM_TORQUE_BELOW = 1.0
"""rad/s: a damped stop that begins with every joint slower than this takes the arm's weight
from the torque the motors were applying (``Stop._weight_measured``), not from the model."""
WEIGHT_WINDOW_S = 0.025
"""s: the ticks before a damped stop whose torque and acceleration give the arm's weight."""

__all__ = ["REST_WINDOW_S", "Brake", "Stop", "stop_capacity"]


def stop_capacity(config: RunConfig, stops: int = 1) -> int:
    """Ticks ``stops`` stops of this configuration can take at most (``StopRecord.ticks_for``):
    the size of a trial file's stop record (the trial's stop and the run's last: 2)."""
    safety = config.safety
    return StopRecord.ticks_for(config.loop.rate_hz, safety.brake_timeout,
                                list(config.arm.limits.velocity),
                                list(safety.brake_acceleration), list(safety.brake_jerk), stops)


class Stop:
    """The stop of the module docstring, through ``player``, holding with ``settle``'s bias."""

    def __init__(self, config: RunConfig, player: Player, settle: Settle) -> None:
        self.config = config
        self.player = player
        self.settle = settle
        driver = player.driver
        capabilities = driver.capabilities()
        n = driver.joints
        self.velocity_step = np.array([capabilities.velocity_step(j) for j in range(n)])
        self.position_step = np.array([capabilities.position_step(j) for j in range(n)])
        rest = float(config.safety.rest_velocity)
        # A speed below one count of the velocity reading cannot be told from zero.
        self.rest_velocity = np.maximum(rest, self.velocity_step)
        self._own: StopRecord | None = None
        # What the damped stop found the model misses of the arm's weight, kept for the next.
        self._missed = np.zeros(n)

    def notices(self) -> list[str]:
        """What the stop changed of its configuration, said once per run: a rest speed below
        what the driver's velocity reading resolves, raised to it."""
        rest = self.config.safety.rest_velocity
        raised = [j for j in range(self.player.driver.joints) if self.rest_velocity[j] > rest]
        if not raised:
            return []
        names = self.player.driver.joint_names
        carrier = self.player.driver.capabilities().carrier
        which = ", ".join(f"{names[j]} ({carrier[j]}: {self.rest_velocity[j]:.3g} rad/s a count)"
                          for j in raised)
        return [f"safety.rest_velocity = {rest:g} rad/s is finer than the velocity reading of "
                f"{which}: the stop's rest test uses one count there"]

    def brake_and_hold(
        self, why: str = "stop", *, record: StopRecord | None = None, kind: int = 0,
        hold_s: float | None = None,
    ) -> Brake:
        """Bring the arm to rest and hold it there: the stop of the module docstring.

        Its ticks go into ``record`` (a trial file's, as stop ``kind``: 0 the trial's, 1 the
        run's last), else into a record of the stop's own; ``hold_s`` bounds the hold instead
        of ``safety.brake_timeout`` (the run's last stop after one that used up the bound).
        Returns the stop's account; the motors may be released when it returns. Never raises
        for what the arm or the driver does: a driver that refuses commands ends the stop
        early, with the reason in ``note``.
        """
        safety = self.config.safety
        rate = self.config.loop.rate_hz
        driver, loop = self.player.driver, self.player.loop
        n = driver.joints
        tape = record if record is not None else self._scratch()
        bound = safety.brake_timeout if hold_s is None else hold_s
        hold_limit = max(1, round(bound * rate))
        chunk = max(2, round(REST_WINDOW_S * rate))
        escalation = loop.stop.escalation
        first = self.player.current_state()
        before = (first.q.copy(), first.qd.copy())
        unmeasured_before = set(driver.unmeasured_joints)
        finite = bool(np.all(np.isfinite(first.q)) and np.all(np.isfinite(first.qd)))
        damped = bool(escalation) or not finite
        ticks = 0
        held = 0
        at_rest = False
        note = None if finite else "non-finite state: damped stop"
        refused = False
        fault: str | None = None  # the driver's fault that ended the stop early

        def play(plan: Plan, path: DesiredPath, phase: int,
                 flag: Escalation | NeverStop) -> tuple[Record, int]:
            """One part of the stop, played into the record; it and the ticks it played."""
            nonlocal ticks
            part = tape.part(plan, path, phase, kind)
            loop.play(part, stop=flag)
            done = tape.commit(part)
            ticks += done
            return part, done

        # One real-time section for the whole stop: the chunks follow each other without a gap.
        with self.player.section() as report:
            self.player.realtime_notice(report)
            if not damped:
                bias = self._feedforward(before[0])
                plan, path, q_end = self._brake_plan(first.q, first.qd, bias)
                last, done = play(plan, path, BRAKE, escalation)
                if last.aborted:
                    note = f"the driver refused the brake: {last.abort_reason}"
                    fault = last.abort_reason
                    refused = True
                damped = last.interrupted
                while not (damped or refused) and held < hold_limit:
                    plan, path = self._hold_plan(q_end, chunk, bias)
                    last, done = play(plan, path, HOLD, escalation)
                    held += done
                    if last.aborted:
                        note = f"the driver refused the hold: {last.abort_reason}"
                        fault = last.abort_reason
                        refused = True
                    damped = last.interrupted
                    at_rest = self.at_rest(last.q[:done], last.qd[:done])
                    if at_rest:
                        break
            if damped and not refused:
                held = 0
                # The weight the model misses: from the motors' torque just before, when slow.
                recent = (last.q[:done], last.qd[:done], last.tau[:done]) if ticks else None
                missed = self._weight_measured(recent)
                holding: tuple[np.ndarray, np.ndarray] | None = None  # where, with what torque
                while held < hold_limit:
                    if holding is None:
                        plan, path = self._damping_plan(chunk, missed)
                        last, done = play(plan, path, DAMPED, NeverStop())
                    else:
                        plan, path = self._hold_plan(holding[0], chunk, holding[1])
                        last, done = play(plan, path, HOLD, NeverStop())
                    held += done
                    if last.aborted:
                        note = f"the driver refused the damped stop: {last.abort_reason}"
                        fault = last.abort_reason
                        break
                    q, qd = last.q[:done], last.qd[:done]
                    at_rest = self.at_rest(q, qd)
                    if at_rest or holding is not None:
                        if at_rest:
                            break
                        continue
                    missed = self._weight_missed(missed, q, qd)
                    if self._slow(qd):
                        # Damped nearly still: held where it is, as after a brake.
                        here = self.player.current_state().q.copy()
                        holding = (here, plan.tau_ff[-1].copy())
                self._missed = missed
        end = self.player.current_state()
        lost = set(driver.lost_joints)
        unmeasured = set(driver.unmeasured_joints)
        names = driver.joint_names
        if note is None:
            note = self._note(at_rest, lost, unmeasured, bound)
        if tape.overflowed and record is not None:
            extra = (f"the trial file's record of the stop ends after {tape.ticks} ticks (it was "
                     f"sized for {tape.capacity})")
            note = f"{note}; {extra}" if note else extra

        def known(values: np.ndarray, hidden: set[int]) -> list[float | None]:
            return [None if j in hidden else float(values[j]) for j in range(n)]

        return Brake(
            why=why,
            ticks=ticks,
            duration_s=ticks / rate,
            speed_before=known(np.abs(before[1]), unmeasured_before),
            speed_released=known(np.abs(end.qd), unmeasured),
            position_released=known(end.q, unmeasured),
            at_rest=at_rest,
            damped=damped,
            lost_joints=[names[j] for j in sorted(lost)],
            note=note,
            joints=list(names),
            unmeasured_joints=[names[j] for j in sorted(unmeasured)],
            rest_velocity=[float(x) for x in self.rest_velocity],
            fault=fault,
        )

    def _note(
        self, at_rest: bool, lost: set[int], unmeasured: set[int], bound: float
    ) -> str | None:
        """Why the arm was let go as it was, for the record (None: at rest, nothing lost)."""
        names = self.player.driver.joint_names

        def listed(joints: set[int]) -> str:
            return ", ".join(names[j] for j in sorted(joints))

        if unmeasured:
            return (f"{listed(unmeasured)} not measured (its motor does not answer): damped for "
                    f"the whole {bound:g} s bound, then released; its speed then is unknown")
        if at_rest:
            return (f"{listed(lost)} lost to the fault, measured at rest with the others"
                    if lost else None)
        if lost:
            return (f"{listed(lost)} lost to the fault and still moving (measured): the others "
                    f"held for the whole {bound:g} s bound, then released")
        return f"not at rest after the {bound:g} s hold: released at the bound"

    def at_rest(self, q: np.ndarray, qd: np.ndarray) -> bool:
        """Whether a chunk of measured states ``q``, ``qd`` (ticks x joints) shows the arm at
        rest as the sensors can tell it (module docstring): no joint unmeasured, every speed
        reading within its rest speed, every position still within its rest speed over the
        chunk plus one count."""
        driver = self.player.driver
        ticks = q.shape[0]
        if ticks < 2 or driver.unmeasured_joints:
            return False
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
            return False
        if not np.all(np.abs(qd) <= self.rest_velocity):
            return False
        quarter = max(1, ticks // 4)
        drift = np.abs(q[-quarter:].mean(axis=0) - q[:quarter].mean(axis=0))
        seconds = (ticks - quarter) / self.config.loop.rate_hz
        allowed = self.config.safety.rest_velocity * seconds + self.position_step
        return bool(np.all(drift <= allowed))

    def _slow(self, qd: np.ndarray) -> bool:
        """Whether the damped stop may hold the arm where it is: every joint measured and,
        over the last quarter of the chunk, slower than ``HOLD_BELOW``."""
        if self.player.driver.unmeasured_joints or qd.shape[0] == 0:
            return False
        tail = qd[-max(1, qd.shape[0] // 4):]
        return bool(np.all(np.isfinite(tail)) and np.all(np.abs(tail) <= HOLD_BELOW))

    def _scratch(self) -> StopRecord:
        """The stop's own record (no trial file open), made once: the stop's ticks are kept
        for the rest test only."""
        if self._own is None:
            self._own = StopRecord.allocate(stop_capacity(self.config), self.player.driver.joints)
        self._own.committed[0] = 0
        self._own.overflowed = False
        return self._own

    def _brake_plan(
        self, q0: np.ndarray, qd0: np.ndarray, bias: np.ndarray
    ) -> tuple[Plan, DesiredPath, np.ndarray]:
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
        return plan, path, q[-1].copy()

    def _hold_plan(
        self, q_hold: np.ndarray, ticks: int, bias: np.ndarray
    ) -> tuple[Plan, DesiredPath]:
        cfg = self.config.reset
        q = np.broadcast_to(q_hold, (ticks, q_hold.shape[0])).copy()
        kp, kd = np.asarray(cfg.kp, float), np.asarray(cfg.kd, float)
        return self.player.hold_plan(q, np.zeros_like(q), kp, kd, bias)

    def _feedforward(self, q: np.ndarray) -> np.ndarray:
        """The torque that holds the arm at rest at ``q`` (``Settle.bias_at``), within the
        torque limit; the settle's own bias where the model gives no finite value there. The
        hold's stiffness takes up the rest."""
        tau = self.settle.bias_at(q)
        if not np.all(np.isfinite(tau)):
            return self.settle.hold_bias
        limit = self.player.driver.limits.torque
        return np.clip(tau, -limit, limit)

    def _damping_plan(self, ticks: int, missed: np.ndarray) -> tuple[Plan, DesiredPath]:
        """Damping with the arm's weight held: no stiffness, no set-point to follow, and as
        feedforward the torque that holds the arm where it is now plus ``missed`` (zero where
        the state is not finite)."""
        n = self.player.driver.joints
        state = self.player.current_state()
        here = np.nan_to_num(state.q)
        q = np.broadcast_to(here, (ticks, n)).copy()
        kd = np.asarray(self.config.safety.damping_kd, float)
        if np.all(np.isfinite(state.q)):
            limit = self.player.driver.limits.torque
            weight = np.clip(self._feedforward(here) + missed, -limit, limit)
        else:
            weight = np.zeros(n)
        return self.player.hold_plan(q, np.zeros_like(q), np.zeros(n), kd, weight)

    def _weight_measured(
        self, recent: tuple[np.ndarray, np.ndarray, np.ndarray] | None
    ) -> np.ndarray:
        """What the model's holding torque misses of the arm's weight, from the ticks ``recent``
        (``q``, ``qd``, ``tau``: ticks x joints) just before a damped stop, or from the driver's
        latest reading (None): the measured torque less what the model says moved the arm (its
        inverse dynamics for the measured motion, less its holding torque), less the holding
        torque the stop uses. Only when every joint is measured, finite and slower than
        ``WEIGHT_FROM_TORQUE_BELOW`` (than ``HOLD_BELOW`` for a single reading, which shows no
        acceleration); else what the last damped stop found (zero at first)."""
        if self.player.driver.unmeasured_joints:
            return self._missed
        if recent is None or recent[0].shape[0] < 2:
            # One reading cannot tell the weight from what accelerates the arm: only when still.
            state = self.player.current_state()
            q, qd, tau = state.q[None, :], state.qd[None, :], state.tau[None, :]
            if not np.all(np.abs(qd) <= HOLD_BELOW):
                return self._missed
        else:
            window = max(1, round(WEIGHT_WINDOW_S * self.config.loop.rate_hz))
            q, qd, tau = (a[-window:] for a in recent)
        if not all(np.all(np.isfinite(a)) for a in (q, qd, tau)):
            return self._missed
        if not np.all(np.abs(qd) <= WEIGHT_FROM_TORQUE_BELOW):
            return self._missed
        seconds = (qd.shape[0] - 1) / self.config.loop.rate_hz
        acceleration = (qd[-1] - qd[0]) / seconds if seconds > 0 else np.zeros(qd.shape[1])
        here, speed = q.mean(axis=0), qd.mean(axis=0)
        # What moved the arm: the model's torque for that motion less its holding torque.
        model = self.settle.model
        moving = (model.inverse_dynamics(here[None, :], speed[None, :], acceleration[None, :])[0]
                  - holding_torque(model, here))
        weight = tau.mean(axis=0) - moving
        if not np.all(np.isfinite(weight)):
            return self._missed
        return weight - self._feedforward(here)

    def _weight_missed(self, missed: np.ndarray, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """What the damped stop's feedforward still misses of the arm's weight (the model's
        gravity is not the arm's), found from how the arm drifted over the last chunk.

        Under damping ``kd`` alone a steady drift ``v`` is a torque ``kd v`` the feedforward
        lacks. Adding ``g kd v`` per chunk of ``T`` seconds is a stiffness ``g kd / T`` on the
        drift; a joint of inertia ``I`` with damping ``kd`` and that stiffness is critically
        damped at ``g = kd T / (4 I)``. The gain is ``kd T / (DRIFT_MARGIN I)`` with the
        modelled inertia, capped at 1."""
        if qd.shape[0] == 0 or not (np.all(np.isfinite(qd)) and np.all(np.isfinite(q))):
            return missed
        kd = np.asarray(self.config.safety.damping_kd, float)
        seconds = qd.shape[0] / self.config.loop.rate_hz
        inertia = joint_inertia(self.settle.model, q[-1])
        if not np.all(np.isfinite(inertia)) or not np.all(inertia > 0):
            return missed
        gain = np.minimum(1.0, kd * seconds / (DRIFT_MARGIN * inertia))
        return missed - gain * kd * qd.mean(axis=0)
