"""The ``[driver.sim]`` configuration section (no PyBullet import here)."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.settings import spec


@dataclass(frozen=True)
class SimConfig:
    """PyBullet arm settings.

    ``urdf`` empty means the packaged two-link arm with Table I's true values. The optional plant
    differences (friction, payload, noise) let a user test the learner against a plant its model
    does not describe.
    """

    urdf: str = spec(
        "", path=True,
        help="URDF of the simulated arm (a path relative to this file, or pybullet_data/<path>); "
        "empty: the packaged two-link arm",
    )
    substeps: int = spec(
        4, min=1, max=100, help="physics steps per control tick; the impedance law runs at each"
    )
    friction: list[float] = spec(
        [0.0, 0.0], min=0.0, unit="N m s/rad", per_joint=True,
        help="viscous joint friction the model lacks",
    )
    coulomb: list[float] = spec(
        [0.0, 0.0], min=0.0, unit="N m", per_joint=True,
        help="Coulomb joint friction (with stiction)",
    )
    payload_kg: float = spec(
        0.0, min=0.0, max=50.0, unit="kg",
        help="point mass the model does not know, on payload_link",
    )
    payload_link: str = spec(
        "", help="the link carrying payload_kg; empty: the two-link arm's tip, or a URDF arm's "
        "last arm joint's child link"
    )
    start: list[float] = spec(
        [], unit="rad", help="joint positions the simulated arm starts at; empty: the task's start"
    )
    noise_rad: float = spec(
        0.0, min=0.0, max=0.1, unit="rad", help="standard deviation of position-sensor noise"
    )
    noise_seed: int = spec(0, min=0, help="seed of the sensor noise")
