"""Learning laws: from one played trial (a Record) to the next trial's Plan, as a pure function.

The generic core is the paper's eqs. (5) to (7) on any state-space plant (Example 1's linear
plant and the arm alike): ``state_error`` ``e_k = xD - x_k``, ``learned_state``
``xL_{k+1} = base + S e_k``, ``mac_input`` ``u_{k+1} = g(xL_{k+1}, d/dt xL_{k+1})``, with
``time_derivative`` for ``d/dt``.

``Learner`` binds a law (``config.learning.law``) to a run's configuration and desired path:
``mac``, the paper's law on the arm (the learned reference as the motors' set-point, the model's
feedforward of it); ``norm-optimal``, the feedforward that minimises the model's predicted error
(``runtime.learning.norm_optimal``); ``arimoto-d`` and ``arimoto-pd`` (eq. 19), baselines. Around
``mac`` the terms that keep it bounded for ever on an arm the drivers drive: the Q-filter
(``zero_phase_lowpass``), the lead (``lead``), the start state's free response (``hold_modes``)
and the corrections the commanded torque cannot see
(``runtime.learning.lifted.invisible_corrections``). ``runtime/learning/LEARNING.md`` gives the
reasons, the literature and the measurements.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from runtime.arm.models import ArmModel, StateSpaceInverse, full_model, make_model, mass_matrix
from runtime.errors import BadInput, ConfigError
from runtime.trial import DesiredPath, Plan, Record

if TYPE_CHECKING:
    from runtime.config import RunConfig
    from runtime.learning.norm_optimal import NormOptimal

LAWS = ("mac", "norm-optimal", "arimoto-d", "arimoto-pd")
PAPERS_LAW = {
    "learning.learn_velocity": True,
    "learning.filter_hz": 0.0,
    "learning.lead_ticks": 0,
    "learning.start_response": False,
    "learning.project_null_space": False,
    "learning.xl0": "measured",
}
"""The paper's law as published, in malc's keys: what the paper's claims are about."""
FILTER_ORDER = 2  # Butterworth order; applied forwards and backwards, so order 4 in effect
EDGE_PERIODS = 2.0  # length of the filter's end extension, in periods of its cut-off


class RecordNotLearnable(BadInput):
    """A record the law must not learn from: incomplete, aborted, or not of this run's shape."""


# --- the generic core --------------------------------------------------------------------------


def time_derivative(x: np.ndarray, period: float) -> np.ndarray:
    """``d/dt x`` along axis 0 of samples ``period`` seconds apart (second order, ends too)."""
    rate: np.ndarray = np.gradient(x, period, axis=0, edge_order=2)
    return rate


def state_error(desired: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """Eq. (5): ``e_k = xD - x_k``."""
    error: np.ndarray = desired - measured
    return error


def learned_state(base: np.ndarray, error: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Eqs. (6)/(10): ``xL_{k+1} = base + S e_k`` with ``S = diag(s)`` over the state columns."""
    learned: np.ndarray = base + s * error
    return learned


def mac_input(model: StateSpaceInverse, learned: np.ndarray, period: float) -> np.ndarray:
    """Eq. (7): ``u_{k+1} = g(xL_{k+1}, d/dt xL_{k+1})`` over the whole trial."""
    return model.inverse(learned, time_derivative(learned, period))


def zero_phase_lowpass(signal: np.ndarray, cutoff_hz: float, rate_hz: float) -> np.ndarray:
    """A Butterworth low-pass run forwards and backwards along axis 0 (no phase lag).

    The ends are extended by ``EDGE_PERIODS`` periods of the cut-off (``_quadratic_extension``),
    so a smooth signal keeps its value, slope and curvature up to the trial's first and last
    samples (a quadratic passes exactly): the feedforward torque of the mac law is the
    curvature of the learned reference, and the usual odd reflection alone, which flips the
    curvature, would kick the arm at the ends.

    Raises ``ConfigError`` when the cut-off is not below the Nyquist rate or the trial is too
    short for the extension.
    """
    from scipy.signal import butter, sosfiltfilt  # imported only when a filter is configured

    nyquist = rate_hz / 2.0
    if not 0.0 < cutoff_hz < nyquist:
        raise ConfigError(
            f"learning.filter_hz: must be between 0 and the Nyquist rate {nyquist} Hz, "
            f"got {cutoff_hz}"
        )
    sos = butter(FILTER_ORDER, cutoff_hz / nyquist, output="sos")
    ticks = signal.shape[0]
    pad = math.ceil(EDGE_PERIODS * rate_hz / cutoff_hz)
    if 2 * pad >= ticks:
        raise ConfigError(
            f"learning.filter_hz: a trial of {ticks} ticks is too short to filter at "
            f"{cutoff_hz:g} Hz (it needs more than {2 * pad})"
        )
    flat = signal.reshape(ticks, -1)
    front = _quadratic_extension(flat[: pad + 1], pad)
    back = _quadratic_extension(flat[::-1][: pad + 1], pad)[::-1]
    extended = np.concatenate([front, flat, back])
    filtered = sosfiltfilt(sos, extended, axis=0, padtype=None)[pad : pad + ticks]
    result: np.ndarray = filtered.reshape(signal.shape)
    return result


def _quadratic_extension(head: np.ndarray, length: int) -> np.ndarray:
    """``length`` samples before ``head`` (samples 0, 1, ... of columns), continuing it.

    The extension is the best quadratic through ``head`` plus the point reflection of what is
    left over: the quadratic carries the slope and curvature on, the reflection carries any
    ripple on smoothly (value and slope continuous), so the filter sees no edge. (A mirror image
    of the rest would filter a spike at the edge better, but bends the rest's slope there:
    measured, it doubles the converged error of pure feedforward at the trial's end.)
    """
    k = np.arange(head.shape[0], dtype=float)
    scale = float(head.shape[0])  # well-conditioned powers of k
    basis = np.vander(k / scale, 3, increasing=True)
    coefficients, *_ = np.linalg.lstsq(basis, head, rcond=None)
    rest = head - basis @ coefficients
    before = np.arange(-length, 0, dtype=float) / scale
    mirrored = rest[length:0:-1]  # samples length .. 1, reflected to -length .. -1
    extension: np.ndarray = (
        np.vander(before, 3, increasing=True) @ coefficients + 2 * rest[:1] - mirrored
    )
    return extension


def lead(signal: np.ndarray, ticks: int) -> np.ndarray:
    """``signal`` advanced by ``ticks`` samples along axis 0: row ``i`` becomes row ``i + ticks``.

    The last ``ticks`` rows are zero: the commands there act on no sample of the trial (the
    record ends before they could show), so there is no error to attribute to them, and
    learning them from a repeated last sample would integrate an error they can never correct.
    """
    if ticks <= 0:
        return signal
    out = np.zeros_like(signal)
    out[: signal.shape[0] - ticks] = signal[ticks:]
    return out


def hold_modes(
    mass: np.ndarray, kp: np.ndarray, kd: np.ndarray, period: float, ticks: int
) -> np.ndarray:
    """The free motions of the modelled arm under its hold: ``M x'' + Kd x' + Kp x = 0``.

    ``mass`` (n, n): the model's mass matrix at the start, kg m^2; ``kp``, ``kd`` (n,): the
    plan's gains. Returns the joint positions of the ``2n`` homogeneous solutions at the
    ``ticks`` samples, shape (ticks, n, 2n): column ``c`` starts from the ``c``-th unit vector
    of ``(x(0), x'(0))``. With ``kp = kd = 0`` (pure feedforward) they are ``1`` and ``t``.

    They are what a start-state error makes of a trial on its own, whatever the plan: the
    law takes them out of the error it learns from (``Learner.start_response``).
    """
    from scipy.linalg import expm  # between trials only

    n = mass.shape[0]
    system = np.zeros((2 * n, 2 * n))
    system[:n, n:] = np.eye(n)
    system[n:, :n] = -np.linalg.solve(mass, np.diag(kp))
    system[n:, n:] = -np.linalg.solve(mass, np.diag(kd))
    step = expm(system * period)
    modes = np.empty((ticks, 2 * n, 2 * n))
    modes[0] = np.eye(2 * n)
    for i in range(1, ticks):
        modes[i] = step @ modes[i - 1]
    return np.ascontiguousarray(modes[:, :n, :])


# --- learners on Plan / Record arrays ----------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Learner:
    """A learning law bound to a run's configuration and desired path.

    ``update`` is a pure function of the record and this (frozen) configuration: the same record
    gives the same plan bit for bit, which is what replay verification and resume rely on.

    The robustness terms (``runtime/learning/LEARNING.md``, "Bounded for ever"): ``filter_hz`` is
    the Q-filter's cut-off on the learned correction (0 = none), ``lead_ticks`` the lead of the
    error over the command it corrects, ``null_space`` the corrections the commanded torque
    cannot see and how to take them out (``runtime.learning.lifted.invisible_corrections``; None:
    kept), and ``start_response`` the hold's free modes (``hold_modes``) through which the
    start-state error's free response is taken out of the error (None: learned, as the paper does).
    ``xl0`` is where the first update of pure feedforward starts, ``norm_optimal`` the solved
    update of that law.
    """

    law: str
    desired: DesiredPath
    model: ArmModel
    s: np.ndarray
    gamma_p: np.ndarray
    gamma_d: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    filter_hz: float = 0.0
    lead_ticks: int = 0
    null_space: tuple[np.ndarray, np.ndarray] | None = None
    learn_velocity: bool = False
    start_response: np.ndarray | None = None
    xl0: str = "desired"
    norm_optimal: NormOptimal | None = None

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
        return self._plan(0, d.q.copy(), d.qd.copy(), self._first_feedforward())

    def _first_feedforward(self) -> np.ndarray:
        d = self.desired
        return self.model.inverse_dynamics(d.q, d.qd, d.qdd)

    def update(self, record: Record, gain: np.ndarray | None = None) -> Plan:
        """The plan of trial ``record.plan.trial + 1`` from the played trial ``record``.

        ``gain``: per joint, the fraction of the configured learning gain to learn with (``S``
        of mac, ``gamma`` of Arimoto's laws, the step of the norm-optimal law); the guard
        (``runtime.learning.guard``) lowers it. None: the configured gain.

        Raises ``RecordNotLearnable`` (a ``ValueError``) for an aborted, interrupted or
        incomplete record, or one whose shape is not this run's.
        """
        self._check(record)
        scale = np.ones(self.joints) if gain is None else np.asarray(gain, dtype=float)
        if self.law == "mac":
            return self._mac_update(record, scale)
        if self.law == "norm-optimal":
            return self._norm_optimal_update(record, scale)
        return self._arimoto_update(record, scale)

    def _mac_update(self, record: Record, gain: np.ndarray) -> Plan:
        """The paper's law on the learned trajectory ``qL`` (``xL = (qL, d/dt qL)``).

        ``qL_{k+1} = qD + pin(Q(base - qD + S lead(e_k)))``. The base of eq. (6) is the plan's
        own reference ``q_ref``: the learned state the played input was computed from. Only
        with ``xl0 = "measured"``, after trial 0 of pure feedforward, is it the paper's
        ``xL_0 = x_0`` (the measured trajectory). Either way the first update of the paper's
        Example 2 starts from the trial ``u_0 = g(xD)`` made; from ``x_0`` it learns
        ``xL_1 = x_0 + S (xD - x_0)``, which is ``xD`` but for ``(1 - S) e_0``, so ``u_1`` is
        nearly ``u_0`` again and one trial is lost (18 updates to 1 degree instead of 17). With
        impedance gains the measured motion lies close to the set-point whatever the
        feedforward, and restarting from it would throw away the reference already learned.
        """
        plan, desired = record.plan, record.desired
        measured = plan.trial == 0 and self.pure_feedforward and self.xl0 == "measured"
        base = record.q if measured else plan.q_ref
        error = state_error(desired.q, record.q)
        if self.start_response is not None:
            error = error - self._start_response(error[0], state_error(desired.qd, record.qd)[0])
        error = lead(error, self.lead_ticks)
        s = self.s * gain
        correction = self._q_filter((base - desired.q) + s * error)
        if self.null_space is not None:
            correction = self._without_invisible(correction)
        # The period comes from the configured path: a record rebuilt from a log carries times
        # in integer ns, whose difference need not round to the same float.
        learned = desired.q + correction
        period = self.desired.period
        if self.learn_velocity:
            # The paper as published: the velocity half of xL learned on its own, from the
            # measured velocity error, with the same S (module docstring, point 3).
            base_rate = record.qd if measured else plan.qd_ref
            error_rate = lead(state_error(desired.qd, record.qd), self.lead_ticks)
            learned_rate = desired.qd + self._q_filter(
                (base_rate - desired.qd) + s * error_rate
            )
        else:
            learned_rate = time_derivative(learned, period)
        tau_ff = self.model.inverse_dynamics(
            learned, learned_rate, time_derivative(learned_rate, period)
        )
        return self._plan(plan.trial + 1, learned, learned_rate, tau_ff)

    def _norm_optimal_update(self, record: Record, gain: np.ndarray) -> Plan:
        """The norm-optimal step (``runtime.learning.norm_optimal``) on the feedforward; the
        reference stays ``xD``.

        ``tau_{k+1} = tau_0 + Q(tau_k - tau_0 + du)``, ``du = (G^T Q G + R)^-1 G^T Q e_k``, with
        ``e_k`` less the start-state error's free response when ``start_response`` is set.
        """
        assert self.norm_optimal is not None
        plan, desired = record.plan, record.desired
        error = state_error(desired.q, record.q)
        if self.start_response is not None:
            error = error - self._start_response(error[0], state_error(desired.qd, record.qd)[0])
        first = self._first_feedforward()
        step = gain * self.norm_optimal.step(error)
        tau_ff = first + self._q_filter(plan.tau_ff - first + step)
        return self._plan(plan.trial + 1, desired.q.copy(), desired.qd.copy(), tau_ff)

    def _arimoto_update(self, record: Record, gain: np.ndarray) -> Plan:
        """Eq. (19) (and its PD form) on the feedforward; the reference stays ``xD``.

        ``tau_{k+1} = tau_0 + Q(tau_k - tau_0 + gamma_d lead(e'_k) (+ gamma_p lead(e_k)))``.
        """
        plan, desired = record.plan, record.desired
        step = gain * self.gamma_d * lead(state_error(desired.qd, record.qd), self.lead_ticks)
        if self.law == "arimoto-pd":
            step = step + gain * self.gamma_p * lead(state_error(desired.q, record.q),
                                                     self.lead_ticks)
        first = self._first_feedforward()
        tau_ff = first + self._q_filter(plan.tau_ff - first + step)
        return self._plan(plan.trial + 1, desired.q.copy(), desired.qd.copy(), tau_ff)

    def _q_filter(self, correction: np.ndarray) -> np.ndarray:
        if self.filter_hz <= 0.0:
            return correction
        return zero_phase_lowpass(correction, self.filter_hz, 1.0 / self.desired.period)

    def _start_response(self, error: np.ndarray, error_rate: np.ndarray) -> np.ndarray:
        """The free response of the start-state error ``(e(0), e'(0))`` under the hold, (N+1, n).

        No command can act before ``t = 0``: what the start state alone makes of the error is
        the modelled arm's free motion from it (``hold_modes``), and learning it would only move
        the plan by an amount that changes from trial to trial with the settle.
        """
        assert self.start_response is not None
        response: np.ndarray = self.start_response @ np.concatenate([error, error_rate])
        return response

    def _without_invisible(self, correction: np.ndarray) -> np.ndarray:
        """``correction`` less its part in the commanded torque's null space.

        ``null_space = (basis, weights)`` (``runtime.learning.lifted.invisible_corrections``): the
        corrections the plan's torque cannot see, and the map from a correction to its part
        along them. Removing that part changes nothing the arm feels; keeping it would let the
        law drift along it for ever. The part removed is the one that leaves the correction with
        the least modelled feedforward, so the reference keeps the set-point offsets (gravity
        held by stiffness) a real motor can carry, instead of trading them for large
        feedforward torques that cancel against them.
        """
        assert self.null_space is not None
        basis, weights = self.null_space
        flat = correction.reshape(-1)
        visible: np.ndarray = (flat - basis @ (weights @ flat)).reshape(correction.shape)
        return visible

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


def make_learner(
    config: RunConfig,
    desired: DesiredPath,
    model: ArmModel | None = None,
    plant: ArmModel | None = None,
) -> Learner:
    """The learner ``config.learning.law`` asks for, on ``desired`` with ``make_model(config)``.

    ``model`` overrides the configured one (tests, or a model already built). ``plant``: the
    arm with every term, which the norm-optimal law's response is computed on (``model`` if
    that is given, else ``full_model(config)``; the run passes the one it built).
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
    if learning.lead_ticks >= desired.ticks:
        raise ConfigError(
            f"learning.lead_ticks: {learning.lead_ticks} is not shorter than the trial "
            f"({desired.ticks} ticks)"
        )
    if plant is None and model is not None:
        plant = model  # a model given is the best knowledge of the arm there is
    model = model if model is not None else make_model(config)
    kp, kd = per_joint("kp"), per_joint("kd")
    basis = response = norm_optimal = None
    if learning.start_response and learning.law in ("mac", "norm-optimal"):
        mass = mass_matrix(model, desired.start)
        if not np.all(np.linalg.eigvalsh((mass + mass.T) / 2) > 0):
            raise ConfigError(
                "learning.start_response: the model's mass matrix at the start is not "
                f"positive definite ({mass.tolist()} kg m^2)"
            )
        response = hold_modes(mass, kp, kd, desired.period, desired.ticks)
        response.setflags(write=False)
    if learning.learn_velocity and learning.project_null_space:
        raise ConfigError(
            "learning.project_null_space: needs learning.learn_velocity = false (a velocity "
            "learned on its own has a direction the arm cannot see at every tick)"
        )
    if learning.project_null_space and learning.law == "mac":
        from runtime.learning.lifted import invisible_corrections

        basis = invisible_corrections(model, desired.q, kp, kd, desired.period)
        for array in basis:
            array.setflags(write=False)
    if learning.law == "norm-optimal":
        if learning.lead_ticks:
            raise ConfigError(
                "learning.lead_ticks: the norm-optimal law models the drivers' hold itself; "
                f"it takes no lead (got {learning.lead_ticks})"
            )
        from runtime.learning.norm_optimal import NormOptimal, held_torque_response

        # The response G: the model with every term it has (gravity, Coriolis), which the
        # law's own inverse model may leave out.
        if plant is None:
            plant = full_model(config)
        a, b = held_torque_response(plant, desired, kp, kd, desired.period)
        norm_optimal = NormOptimal.build(a, b, per_joint("error_weight"),
                                         per_joint("torque_weight"))
    return Learner(
        law=learning.law,
        desired=desired,
        model=model,
        s=per_joint("s"),
        gamma_p=per_joint("gamma_p"),
        gamma_d=per_joint("gamma_d"),
        kp=kp,
        kd=kd,
        filter_hz=float(learning.filter_hz),
        lead_ticks=int(learning.lead_ticks),
        null_space=basis,
        learn_velocity=learning.learn_velocity,
        start_response=response,
        xl0=learning.xl0,
        norm_optimal=norm_optimal,
    )
