"""The ``sim`` driver: a PyBullet arm behind the driver interface.

Each ``write`` advances the physics by one control period (``substeps`` physics steps, the
impedance law applied at each), which is what both clocks need: lockstep plays ticks back to
back, real time waits for the next deadline between writes. The arm starts at rest at
``q = 0`` when opened; the sequencer moves it to the task's start (or tests call
``reset_state``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from drivers.base import ArmDescription, Driver, DriverCapabilities
from drivers.errors import ConfigError, DriverFault
from drivers.sim.config import SimConfig
from drivers.sim.hand import read_hand_script
from drivers.sim.physics import PyBulletArm


class SimDriver(Driver):
    """The paper's two-link arm (or any URDF arm) simulated in PyBullet, DIRECT or GUI.

    Its settings are ``[driver.sim]`` (``SimConfig``). It carries any gain, and torques up to
    the arm's torque limit (the motor law's clamp).
    """

    name = "sim"
    settings_type = SimConfig

    def __init__(
        self, arm: ArmDescription, settings: SimConfig | None = None, *, gui: bool = False
    ) -> None:
        super().__init__(arm.joint_names, arm.limits, arm.period_s)
        self.description = arm
        self.settings = SimConfig() if settings is None else settings
        for key in ("friction", "coulomb", "disturbance"):
            if len(getattr(self.settings, key)) != arm.joints:
                raise ConfigError(
                    f"driver.sim.{key}: needs one entry per joint ({arm.joints}), "
                    f"got {len(getattr(self.settings, key))}"
                )
        if self.settings.hand:
            # A script that is not one is bad input now, before the driver opens.
            read_hand_script(Path(self.settings.hand).expanduser(), arm.joint_names)
        self.gui = gui
        self.arm: PyBulletArm | None = None

    @classmethod
    def from_settings(cls, settings: Any, arm: ArmDescription, *, gui: bool = False) -> SimDriver:
        return cls(arm, settings, gui=gui)

    def capabilities(self) -> DriverCapabilities:
        """Any gain and torque; and hand guiding: a simulated motor applies ``kp = 0`` and a
        gravity feedforward as asked, and a hand (``driver.sim.hand``, or the mouse in
        ``--gui``) moves the arm."""
        return DriverCapabilities.unbounded(self.joints, f"driver {self.name}", hand_guiding=True)

    def reset_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Put the simulated arm at ``q`` (rad), ``qd`` (rad/s) at once (tests, sim starts)."""
        if self.arm is None:
            raise DriverFault(f"{self.name}: reset_state() before open()")
        self.arm.reset_state(np.asarray(q, dtype=float), np.asarray(qd, dtype=float))

    # -- hooks ------------------------------------------------------------------------------

    def _open(self) -> None:
        self.arm = PyBulletArm(self.description, self.settings, gui=self.gui)
    def _enable(self) -> None:
        # A simulated motor has no mode to enter; the arm only moves when commanded.
        if self.arm is None:
            raise DriverFault(f"{self.name}: no simulation to enable")

    def _read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        if self.arm is None:
            raise DriverFault(f"{self.name}: read() while closed")
        self.arm.read(q, qd, tau)

    def _write(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        self.arm.step(q_ref, qd_ref, kp, kd, tau_ff)  # type: ignore[union-attr]

    def _disable(self) -> None:
        # PyBullet's TORQUE_CONTROL holds for one physics step only, so a disabled sim applies
        # zero torque by construction: there is no stored command to clear, only the reading.
        if self.arm is not None:
            self.arm.release()

    def _close(self) -> None:
        if self.arm is not None:
            arm, self.arm = self.arm, None
            arm.close()
