"""The ``[driver.sim]`` configuration section (no PyBullet import here)."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.settings import spec


@dataclass(frozen=True)
class SimConfig:
    """PyBullet arm settings.

    ``urdf`` empty means the packaged two-link arm with Table I's true values. The optional plant
    differences (friction, payload, noise) let a user test the learner against a plant its model
    does not describe. ``hand`` is a person's hand on the arm for ``malc record``: a joint-space
    spring and damper (``hand_kp``, ``hand_kd``) pulling each joint along a script, which the
    motors do not measure (``drivers/sim/physics.py``).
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
    disturbance: list[float] = spec(
        [0.0, 0.0], min=0.0, unit="N m", per_joint=True,
        help="amplitude of a slow torque on each joint the model does not know: "
        "A sin(2 pi t / disturbance_period_s), t the simulated time (a drifting load)",
    )
    disturbance_period_s: float = spec(
        600.0, min=0.0, exclusive_min=True, unit="s", help="period of that torque"
    )
    noise_rad: float = spec(
        0.0, min=0.0, max=0.1, unit="rad", help="standard deviation of position-sensor noise"
    )
    noise_seed: int = spec(0, min=0, help="seed of the sensor noise")
    hand: str = spec(
        "", path=True, help="a scripted hand that moves the arm (malc record without a person): "
        "a CSV of time (s) and joint positions (rad), a column per joint; empty: none",
    )
    hand_kp: list[float] = spec(
        [100.0, 100.0], min=0.0, unit="N m/rad", per_joint=True,
        help="the hand's grip: its stiffness towards the script's positions",
    )
    hand_kd: list[float] = spec(
        [5.0, 5.0], min=0.0, unit="N m s/rad", per_joint=True,
        help="the hand's grip: its damping towards the script's velocities",
    )
