"""The ``sim`` driver: a PyBullet arm behind the driver interface.

Each ``write`` advances the physics by one control period (``substeps`` physics steps, the
impedance law applied at each), which is what both clocks need: lockstep plays ticks back to
back, real time waits for the next deadline between writes. The arm starts at rest at
``q = 0`` when opened; the sequencer moves it to the task's start (or tests call
``reset_state``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drivers.base import Driver, JointLimits
from drivers.sim.physics import PyBulletArm
from runtime.errors import DriverFault

if TYPE_CHECKING:
    from runtime.config import RunConfig


class SimDriver(Driver):
    """The paper's two-link arm (or any URDF arm) simulated in PyBullet, DIRECT or GUI."""

    name = "sim"

    def __init__(self, config: RunConfig, *, gui: bool = False) -> None:
        lim = config.arm.limits
        limits = JointLimits(
            position_min=np.array(lim.position_min, dtype=float),
            position_max=np.array(lim.position_max, dtype=float),
            velocity=np.array(lim.velocity, dtype=float),
            torque=np.array(lim.torque, dtype=float),
        )
        super().__init__(tuple(config.arm.joints), limits, config.period)
        self.config = config
        self.gui = gui
        self.arm: PyBulletArm | None = None

    @classmethod
    def from_config(cls, config: RunConfig, *, gui: bool = False) -> SimDriver:
        return cls(config, gui=gui)

    def reset_state(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Put the simulated arm at ``q`` (rad), ``qd`` (rad/s) at once (tests, sim starts)."""
        if self.arm is None:
            raise DriverFault(f"{self.name}: reset_state() before open()")
        self.arm.reset_state(np.asarray(q, dtype=float), np.asarray(qd, dtype=float))

    # -- hooks ------------------------------------------------------------------------------

    def _open(self) -> None:
        self.arm = PyBulletArm(self.config, gui=self.gui)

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
