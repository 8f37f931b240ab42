"""Example 3: a driver of your own, through the driver contract, in a few dozen lines.

    python -m runtime.examples.03_write_a_driver

A driver fills six narrow hooks of ``drivers.base.Driver`` (``_open``, ``_enable``, ``_read``,
``_write``, ``_disable``, ``_close``); the base class owns the lifecycle, the torque clamp and
the per-tick arrays. This one drives ideal unit-inertia rotors with the MIT motor law
``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff``. A real one would talk to its hardware in
the same hooks, and register itself under the entry-point group ``malc.drivers`` (see
``tests/drivers/plugin_driver`` for a complete package with its own config table).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from drivers.base import ArmDescription, Driver, JointLimits, JointState


class UnitRotors(Driver):
    """Rotors of inertia 1 kg m^2, integrated once per control period (semi-implicit Euler)."""

    name = "unit-rotors"

    def __init__(self, arm: ArmDescription) -> None:
        super().__init__(arm.joint_names, arm.limits, arm.period_s)
        self._q = np.zeros(arm.joints)
        self._qd = np.zeros(arm.joints)
        self._tau = np.zeros(arm.joints)

    @classmethod
    def from_settings(cls, settings: Any, arm: ArmDescription, *, gui: bool = False) -> UnitRotors:
        """How the runtime's registry builds a driver: from its own settings (none here)."""
        return cls(arm)

    def _open(self) -> None:
        pass  # a real driver opens its bus here

    def _enable(self) -> None:
        pass  # ... and turns its motors on here

    def _read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        q[:], qd[:], tau[:] = self._q, self._qd, self._tau

    def _write(self, q_ref: np.ndarray, qd_ref: np.ndarray, kp: np.ndarray, kd: np.ndarray,
               tau_ff: np.ndarray) -> None:
        # tau_ff arrives clamped to the torque limit by the base class; the law's total too.
        tau = kp * (q_ref - self._q) + kd * (qd_ref - self._qd) + tau_ff
        np.clip(tau, -self.limits.torque, self.limits.torque, out=self._tau)
        self._qd += self._tau * self.period_s
        self._q += self._qd * self.period_s

    def _disable(self) -> None:
        self._tau[:] = 0.0  # safe: no torque

    def _close(self) -> None:
        pass


def main() -> int:
    limits = JointLimits(position_min=np.full(2, -3.0), position_max=np.full(2, 3.0),
                         velocity=np.full(2, 10.0), torque=np.full(2, 5.0))
    arm = ArmDescription(("shoulder", "elbow"), limits, 0.001)
    with UnitRotors(arm) as driver:  # open on entry; close (safe) on every way out
        driver.enable()
        target = np.array([0.5, -0.25])
        state = JointState.zeros(2)  # the arrays every read fills: nothing allocated per tick
        for _ in range(3000):  # three seconds at 1 kHz, holding the target with a PD law
            driver.send(target, np.zeros(2), np.full(2, 20.0), np.full(2, 9.0), np.zeros(2))
            driver.read(state)
        driver.disable()
    print(f"held at {np.round(state.q, 4).tolist()} rad (target {target.tolist()}), "
          f"speed {np.round(np.abs(state.qd).max(), 6)} rad/s")
    return 0 if np.allclose(state.q, target, atol=1e-3) else 1


if __name__ == "__main__":
    raise SystemExit(main())
