"""An example malc driver from a package of its own: independent rotors, no PyBullet.

Each joint is a rotor of inertia ``inertia`` (kg m^2) with viscous friction ``friction``
(N m s/rad), driven by the MIT motor law ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff``
at every substep, clamped to the motor's ``torque_max`` and to the arm's torque limit. It
depends on the driver contract only (``drivers.base``, ``drivers.errors``, ``drivers.settings``)
and brings its own table::

    [driver]
    name = "example-rotors"

    [driver.example_rotors]
    inertia = [0.05, 0.02]

It states what it carries (``capabilities``): kp up to ``kp_max``, kd up to ``kd_max``, torque up
to ``torque_max``, so the runtime refuses a learner or reset gain beyond them before the run.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.base import ArmDescription, Driver, DriverCapabilities
from drivers.errors import ConfigError, DriverFault
from drivers.settings import spec


@dataclass(frozen=True)
class RotorSettings:
    """Rotors behind MIT-law motors, one per joint."""

    inertia: list[float] = spec(
        [0.05, 0.02], min=0.0, exclusive_min=True, unit="kg m^2", per_joint=True,
        help="each rotor's inertia",
    )
    friction: float = spec(0.0, min=0.0, unit="N m s/rad", help="viscous friction of every rotor")
    substeps: int = spec(4, min=1, max=100, help="integration steps per control period")
    kp_max: float = spec(1000.0, min=0.0, unit="N m/rad", help="largest stiffness a motor takes")
    kd_max: float = spec(50.0, min=0.0, unit="N m s/rad", help="largest damping a motor takes")
    torque_max: float = spec(100.0, min=0.0, unit="N m", help="each motor's torque range")


class RotorDriver(Driver):
    """Independent rotors (see the module docstring)."""

    name = "example-rotors"
    settings_type = RotorSettings

    def __init__(self, arm: ArmDescription, settings: RotorSettings) -> None:
        super().__init__(arm.joint_names, arm.limits, arm.period_s)
        if len(settings.inertia) != arm.joints:
            raise ConfigError(
                f"driver.example_rotors.inertia: needs one entry per joint ({arm.joints}), "
                f"got {len(settings.inertia)}"
            )
        self.settings = settings
        self._inv_inertia = 1.0 / np.asarray(settings.inertia, float)
        self._limit = np.minimum(arm.limits.torque, settings.torque_max)
        self._dt = arm.period_s / settings.substeps
        self._q = np.zeros(arm.joints)
        self._qd = np.zeros(arm.joints)
        self._tau = np.zeros(arm.joints)
        self._open_now = False

    @classmethod
    def from_settings(cls, settings: Any, arm: ArmDescription, *, gui: bool = False) -> RotorDriver:
        return cls(arm, settings)

    def capabilities(self) -> DriverCapabilities:
        n = self.joints
        s = self.settings
        return DriverCapabilities(
            (s.kp_max,) * n, (s.kd_max,) * n, (s.torque_max,) * n,
            ("example rotor motor",) * n, "the motor takes no more",
        )

    def _open(self) -> None:
        self._q[:] = 0.0
        self._qd[:] = 0.0
        self._tau[:] = 0.0
        self._open_now = True

    def _enable(self) -> None:
        if not self._open_now:
            raise DriverFault("example-rotors: enable() before open()")

    def _read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        q[:] = self._q
        qd[:] = self._qd
        tau[:] = self._tau

    def _write(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        if not (np.isfinite(q_ref).all() and np.isfinite(tau_ff).all()):
            raise DriverFault("example-rotors: command not finite")
        q, qd, friction = self._q, self._qd, self.settings.friction
        for _ in range(self.settings.substeps):
            tau = kp * (q_ref - q) + kd * (qd_ref - qd) + tau_ff
            np.clip(tau, -self._limit, self._limit, out=tau)
            qd += (tau - friction * qd) * self._inv_inertia * self._dt
            q += qd * self._dt
            self._tau[:] = tau

    def _disable(self) -> None:
        self._tau[:] = 0.0

    def _close(self) -> None:
        self._open_now = False
