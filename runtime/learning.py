"""Learning laws: from one played trial (a Record) to the next trial's Plan, as a pure function.

Generic core (the paper's eqs. 5 to 7 on any state-space plant, shared by Example 1's linear
plant and the arm):

    e_k      = xD - x_k                                   (5)   state_error
    xL_{k+1} = base + S e_k                               (6)   learned_state
    u_{k+1}  = g(xL_{k+1}, d/dt xL_{k+1}; lambdaM)        (7)   mac_input

``d/dt xL`` is ``time_derivative``: second-order central differences inside the trial and
second-order one-sided differences at its two ends (``np.gradient(..., edge_order=2)``). Why:
the paper's path starts and stops with a non-zero acceleration (eq. 23: ``thetaddot(0) = 5``,
``thetaddot(T) = -5`` rad/s^2, where the feedforward jumps), and ``xL``'s derivative feeds the
model directly, so the ends need the same order of accuracy as the inside. The second-order rule
is exact for eq. (23)'s quadratic desired velocity and ``O(dt^2)`` for the measured part, and it
uses only the record (no closed form of ``xD`` inside the law, so any task works). Measured at
1 kHz: Example 2 below 1 degree after 18 iterations (paper: 17), Example 1 within 0.005 after 4
(paper: 5); first-order ends or a backward difference give the same counts at this rate (errors
differ by 1e-4 rad at most), so the choice is about staying accurate at lower rates, not tuning.

On the arm, ``x = (q, qd)`` and the learned velocity ``qdL`` is learned from the *measured*
velocity error as the paper's state error says (``S`` acts on both halves of ``e``), then
``qddL = d/dt qdL``. For an accurately measured arm ``qdL = d/dt qL`` to ``O(dt^2)``.

Laws (``config.learning.law``):

- ``mac``: the paper's law. Plan: ``q_ref = qL``, ``qd_ref = qdL``, ``tau_ff = g(xL, d/dt xL)``
  and the configured ``kp, kd``. Trial 0: ``xL = xD`` and ``tau_ff = g(qD, qdD, qddD)`` with the
  closed-form ``qddD`` (the paper's ``tau_0 = DM(thetaD) thetaddotD``, eq. 26).
- ``arimoto-d`` (eq. 19): ``tau_ff_{k+1} = tau_ff_k + gamma_d d/dt e_k``, with ``d/dt e = qdD - qd``
  measured; ``arimoto-pd`` adds ``gamma_p e_k``. Reference ``(qD, qdD)``, same first plan as mac.

An optional zero-phase low-pass filter (``learning.filter_hz``, 0 = off) smooths each update's
change along time before it is applied: the change of the reference ``xL_{k+1} - xL_k`` (for
the open-loop trial 0 that includes ``x_0 - xD``, so measurement ripple in ``x_0`` is filtered
too) or the Arimoto increment. Zero-phase (forwards and backwards) so it delays nothing, which
an update computed between trials over the whole trial can afford.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from runtime.errors import BadInput, ConfigError
from runtime.models import ArmModel, ArmStateSpace, StateSpaceInverse, make_model
from runtime.trial import DesiredPath, Plan, Record

if TYPE_CHECKING:
    from runtime.config import RunConfig

LAWS = ("mac", "arimoto-d", "arimoto-pd")
FILTER_ORDER = 2  # Butterworth order; applied forwards and backwards, so order 4 in effect


class RecordNotLearnable(BadInput):
    """A record the law must not learn from: incomplete, aborted, or not of this run's shape."""


# --- the generic core --------------------------------------------------------------------------


def time_derivative(x: np.ndarray, period: float) -> np.ndarray:
    """``d/dt x`` along axis 0 of samples ``period`` seconds apart (second order, ends too)."""
    return np.gradient(x, period, axis=0, edge_order=2)


def state_error(desired: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Eq. (5): ``e_k = xD - x_k``."""
    return desired - measured


def learned_state(base: np.ndarray, error: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Eqs. (6)/(10): ``xL_{k+1} = base + S e_k`` with ``S = diag(s)`` over the state columns."""
    return base + s * error


def mac_input(model: StateSpaceInverse, learned: np.ndarray, period: float) -> np.ndarray:
    """Eq. (7): ``u_{k+1} = g(xL_{k+1}, d/dt xL_{k+1})`` over the whole trial."""
    return model.inverse(learned, time_derivative(learned, period))


def zero_phase_lowpass(signal: np.ndarray, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """A Butterworth low-pass run forwards and backwards along axis 0 (no phase lag).

    Raises ``ConfigError`` when the cut-off is not below the Nyquist rate or the trial is too
    short for the filter's edge padding.
    """
    from scipy.signal import butter, sosfiltfilt  # imported only when a filter is configured

    nyquist = rate_hz / 2.0
    if not 0.0 < cutoff_hz < nyquist:
        raise ConfigError(
            f"learning.filter_hz: must be between 0 and the Nyquist rate {nyquist} Hz, "
            f"got {cutoff_hz}"
        )
    sos = butter(FILTER_ORDER, cutoff_hz / nyquist, output="sos")
    padlen = 3 * (2 * sos.shape[0] + 1)
    if signal.shape[0] <= padlen:
        raise ConfigError(
            f"learning.filter_hz: a trial of {signal.shape[0]} ticks is too short to filter"
        )
    return sosfiltfilt(sos, signal, axis=0)


# --- learners on Plan / Record arrays ----------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Learner:
    """A learning law bound to a run's configuration and desired path.

    ``update`` is a pure function of the record and this (frozen) configuration: the same record
    gives the same plan bit for bit, which is what replay verification and resume rely on.
    """

    law: str
    desired: DesiredPath
    model: ArmModel
    s: np.ndarray
    gamma_p: np.ndarray
    gamma_d: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    filter_hz: float

    @property
    def joints(self) -> int:
        return self.desired.joints

    @property
    def pure_feedforward(self) -> bool:
        """True when the plan's gains are all zero: the paper's open-loop input exactly."""
        return not (np.any(self.kp) or np.any(self.kd))

    def first_plan(self) -> Plan:
        """Trial 0: reference ``xD`` and ``tau_ff = g(qD, qdD, qddD)`` (eq. 26)."""
        d = self.desired
        tau_ff = self.model.inverse_dynamics(d.q, d.qd, d.qdd)
        return self._plan(0, d.q.copy(), d.qd.copy(), tau_ff)

    def update(self, record: Record) -> Plan:
        """The plan of trial ``record.plan.trial + 1`` from the played trial ``record``.

        Raises ``RecordNotLearnable`` (a ``ValueError``) for an aborted, interrupted or
        incomplete record, or one whose shape is not this run's.
        """
        self._check(record)
        if self.law == "mac":
            return self._mac_update(record)
        return self._arimoto_update(record)

    def _mac_update(self, record: Record) -> Plan:
        """The paper's law on ``x = (q, qd)``.

        The base of eq. (6) is the paper's ``xL_0 = x_0`` (the measured trajectory) only when
        the played trial was trial 0 *and* the gains are zero: then the arm moved under the
        input alone and its measured motion is what ``g`` produced on the true plant, exactly
        the paper. Otherwise the base is the plan's own reference ``(q_ref, qd_ref)``: with
        impedance gains the arm tracks the set-point, so the measured motion lies close to it
        whatever the feedforward; restarting from the measurement would throw away the reference
        already learned (``xL_1 = x_0 + S e_0`` is hardly past ``x_0 ~ xD``) and stall learning.
        """
        plan, desired = record.plan, record.desired
        n = self.joints
        measured = np.hstack([record.q, record.qd])
        target = np.hstack([desired.q, desired.qd])
        reference = np.hstack([plan.q_ref, plan.qd_ref])
        step = np.concatenate([self.s, self.s]) * state_error(target, measured)
        if plan.trial == 0 and self.pure_feedforward:
            # base = x_0, written as the played reference plus the change, so that the optional
            # filter acts on the whole change of the reference (x_0's own ripple included).
            step = (measured - reference) + step
        learned = learned_state(reference, self._filtered(step), 1.0)
        # The period comes from the configured path: a record rebuilt from a log carries times
        # in integer ns, whose difference need not round to the same float.
        tau_ff = mac_input(ArmStateSpace(self.model, n), learned, self.desired.period)
        return self._plan(plan.trial + 1, learned[:, :n], learned[:, n:], tau_ff)

    def _arimoto_update(self, record: Record) -> Plan:
        """Eq. (19) (and its PD form) on the feedforward; the reference stays ``xD``."""
        plan, desired = record.plan, record.desired
        step = self.gamma_d * state_error(desired.qd, record.qd)
        if self.law == "arimoto-pd":
            step = step + self.gamma_p * state_error(desired.q, record.q)
        tau_ff = plan.tau_ff + self._filtered(step)
        return self._plan(plan.trial + 1, desired.q.copy(), desired.qd.copy(), tau_ff)

    def _filtered(self, step: np.ndarray) -> np.ndarray:
        if self.filter_hz <= 0.0:
            return step
        return zero_phase_lowpass(step, self.filter_hz, 1.0 / self.desired.period)

    def _plan(self, trial: int, q_ref: np.ndarray, qd_ref: np.ndarray, tau_ff: np.ndarray) -> Plan:
        return Plan(
            trial=trial,
            t=self.desired.t,
            q_ref=np.ascontiguousarray(q_ref, dtype=np.float64),
            qd_ref=np.ascontiguousarray(qd_ref, dtype=np.float64),
            tau_ff=np.ascontiguousarray(tau_ff, dtype=np.float64),
            kp=self.kp.copy(),
            kd=self.kd.copy(),
        )

    def _check(self, record: Record) -> None:
        if record.aborted:
            raise RecordNotLearnable(
                f"trial {record.plan.trial} aborted ({record.abort_reason}): not learned from"
            )
        if not record.complete:
            raise RecordNotLearnable(
                f"trial {record.plan.trial} is incomplete "
                f"({record.ticks_done} of {record.plan.ticks} ticks): not learned from"
            )
        expected = self.desired.q.shape
        for name in ("q", "qd"):
            shape = getattr(record, name).shape
            if shape != expected:
                raise RecordNotLearnable(f"record.{name}: shape {shape}, this run needs {expected}")
        if record.plan.q_ref.shape != expected or record.desired.q.shape != expected:
            raise RecordNotLearnable(f"record.plan: not shaped {expected} like this run's path")
        for name in ("q", "qd"):
            if not np.all(np.isfinite(getattr(record, name))):
                raise RecordNotLearnable(f"record.{name}: non-finite measurements")


def make_learner(config: RunConfig, desired: DesiredPath, model: ArmModel | None = None) -> Learner:
    """The learner ``config.learning.law`` asks for, on ``desired`` with ``make_model(config)``.

    ``model`` overrides the configured one (tests, or a model already built).
    """
    learning = config.learning
    if learning.law not in LAWS:
        raise ConfigError(f"learning.law: must be one of {', '.join(LAWS)}, got {learning.law!r}")
    n = desired.joints
    if n != config.joints:
        raise ConfigError(f"task: the desired path has {n} joints, the arm {config.joints}")

    def per_joint(name: str) -> np.ndarray:
        values = np.asarray(getattr(learning, name), dtype=np.float64)
        if values.shape != (n,):
            raise ConfigError(f"learning.{name}: needs one entry per joint ({n})")
        values.setflags(write=False)
        return values

    if learning.filter_hz > 0.0:
        zero_phase_lowpass(np.zeros((desired.ticks, 1)), learning.filter_hz, 1 / desired.period)
    return Learner(
        law=learning.law,
        desired=desired,
        model=model if model is not None else make_model(config),
        s=per_joint("s"),
        gamma_p=per_joint("gamma_p"),
        gamma_d=per_joint("gamma_d"),
        kp=per_joint("kp"),
        kd=per_joint("kd"),
        filter_hz=float(learning.filter_hz),
    )
