"""Joint <-> motor: direction, zero offset and an external gear between a motor and its joint.

Per joint ``j``, with ``d`` its direction (+1 or -1), ``g`` its gear ratio (motor turns per joint
turn, a reduction after the motor's own output) and ``o`` its zero offset (the joint angle at
the motor's zero, rad)::

    q   = d q_m / g + o        q_m   = d g (q - o)
    qd  = d qd_m / g           qd_m  = d g qd
    tau = d g tau_m            tau_m = d tau / g
                               kp_m  = kp / g^2,   kd_m = kd / g^2

The gains follow from the motor's law: ``tau_m = kp_m (p_des - q_m) + ...`` seen at the joint is
``d g tau_m = kp_m g^2 (q_des - q) + ...``. The driver uses ``to_motor`` on every command and
``joint_state`` on every reply; the emulator (which plays motors geared to the joints) uses the
same mapping the other way round, so a wrong sign, offset or gear in either shows as a wrong
arm. A frictionless, rigid gear: what the motor's current limit allows, times ``g``, is the
joint's torque range.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from drivers.can.config import MitCanConfig


class JointMapping:
    """The mapping of ``n`` joints (module docstring); arrays are per joint, in joint order."""

    def __init__(
        self,
        direction: Sequence[float],
        zero_offset: Sequence[float],
        gear_ratio: Sequence[float],
    ) -> None:
        self.direction = np.array(direction, dtype=float)
        self.zero_offset = np.array(zero_offset, dtype=float)
        self.gear_ratio = np.array(gear_ratio, dtype=float)
        n = self.direction.size
        if self.zero_offset.size != n or self.gear_ratio.size != n:
            raise ValueError("direction, zero_offset and gear_ratio need one entry per joint")
        if not np.all(np.isin(self.direction, (-1.0, 1.0))) or not np.all(self.gear_ratio > 0):
            raise ValueError("direction must be +1 or -1 and gear_ratio > 0 on every joint")
        self.joints = n
        self.identity = bool(
            np.all(self.direction == 1) and np.all(self.zero_offset == 0)
            and np.all(self.gear_ratio == 1)
        )
        # Factors: motor -> joint for position and velocity (d / g), joint -> motor (d g), gains.
        self.per_gear = self.direction / self.gear_ratio
        self.times_gear = self.direction * self.gear_ratio
        self.gain = 1.0 / self.gear_ratio**2
        # Per-reply work is plain Python on floats (cheaper than numpy scalars).
        self._per_gear = self.per_gear.tolist()
        self._times_gear = self.times_gear.tolist()
        self._offset = self.zero_offset.tolist()
        self._work = np.zeros((5, n))

    @classmethod
    def of(cls, settings: MitCanConfig, joints: int) -> JointMapping:
        """``[driver.mit_can]``'s mapping of ``joints`` joints (an empty list: the identity on
        that key; a list of another length is the caller's ``check_settings`` to refuse)."""
        return cls(
            settings.direction or [1.0] * joints,
            settings.zero_offset or [0.0] * joints,
            settings.gear_ratio or [1.0] * joints,
        )

    # -- driver: joint commands to motor commands --------------------------------------------

    def to_motor(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> np.ndarray:
        """The motors' ``(p, v, kp, kd, t)`` rows for a joint command (a buffer reused per
        call: read it before the next call)."""
        out = self._work
        np.subtract(q_ref, self.zero_offset, out=out[0])
        np.multiply(out[0], self.times_gear, out=out[0])
        np.multiply(qd_ref, self.times_gear, out=out[1])
        np.multiply(kp, self.gain, out=out[2])
        np.multiply(kd, self.gain, out=out[3])
        np.divide(tau_ff, self.times_gear, out=out[4])
        return out

    def joint_state(self, j: int, q_m: float, qd_m: float, tau_m: float) -> tuple[float, float,
                                                                                float]:
        """Joint ``j``'s ``(q, qd, tau)`` from its motor's (one reply)."""
        per_gear = self._per_gear[j]
        return (per_gear * q_m + self._offset[j], per_gear * qd_m,
                self._times_gear[j] * tau_m)

    # -- emulator: motor commands to the joints, joint state to the motors -------------------

    def to_joint_command(
        self,
        p: np.ndarray,
        v: np.ndarray,
        kp_m: np.ndarray,
        kd_m: np.ndarray,
        t_m: np.ndarray,
        out: np.ndarray,
        joints: slice = slice(None),
    ) -> None:
        """The motors' law seen at the joints (``out``: rows q_ref, qd_ref, kp, kd, tau_ff of
        ``joints``)."""
        per_gear = self.per_gear[joints]
        times_gear = self.times_gear[joints]
        gain = self.gain[joints]
        np.multiply(p, per_gear, out=out[0, joints])
        np.add(out[0, joints], self.zero_offset[joints], out=out[0, joints])
        np.multiply(v, per_gear, out=out[1, joints])
        np.divide(kp_m, gain, out=out[2, joints])
        np.divide(kd_m, gain, out=out[3, joints])
        np.multiply(t_m, times_gear, out=out[4, joints])

    def to_motor_state(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        tau: np.ndarray,
        q_m: np.ndarray,
        qd_m: np.ndarray,
        tau_m: np.ndarray,
        joints: slice = slice(None),
    ) -> None:
        """The motors' ``(q_m, qd_m, tau_m)`` of the joints' state (``joints`` of it)."""
        np.subtract(q[joints], self.zero_offset[joints], out=q_m)
        np.multiply(q_m, self.times_gear[joints], out=q_m)
        np.multiply(qd[joints], self.times_gear[joints], out=qd_m)
        np.divide(tau[joints], self.times_gear[joints], out=tau_m)

    def to_joint_position(self, q_m: np.ndarray, joints: slice = slice(None)) -> np.ndarray:
        return q_m * self.per_gear[joints] + self.zero_offset[joints]
