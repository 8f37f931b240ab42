"""The ``[driver.sim]`` configuration section (no PyBullet import here)."""

from __future__ import annotations

from dataclasses import dataclass

from runtime.configschema import spec


@dataclass(frozen=True)
class SimConfig:
    """PyBullet arm settings.

    ``urdf`` empty means the packaged two-link arm with Table I's true values. The optional plant
    differences (friction, payload, noise) let a user test the learner against a plant its model
    does not describe.
    """

    urdf: str = ""
    substeps: int = spec(4, min=1, max=100, help="physics steps per control tick")
    friction: list[float] = spec([0.0, 0.0], min=0.0, help="viscous joint friction, N m s/rad")
    coulomb: list[float] = spec([0.0, 0.0], min=0.0, help="Coulomb joint friction, N m")
    payload_kg: float = spec(0.0, min=0.0, max=50.0, help="point mass at the tip, kg")
    noise_rad: float = spec(0.0, min=0.0, max=0.1, help="std of position sensor noise, rad")
    noise_seed: int = spec(0, min=0)
