"""The runtime's side of the driver boundary: a run configuration turned into a driver.

A driver knows its own settings and the arm it is told of (``drivers.base.ArmDescription``),
never the run configuration. This module is where the two meet:

- ``arm_description(config)``: the arm, in the driver contract's terms (joints, limits, rate,
  plane, the damping of a lost motor);
- ``build_driver(config)``: the registry lookup of ``driver.name``, the driver's settings
  prepared by the driver itself (``Driver.prepare``: buses resolved, emulated hardware served
  in front of ``sim_plant``'s arm when the driver's ``emulated_arm`` is the sim's), the driver
  built from them and the arm, then ``check_capabilities``: the learner's, the reset's and the
  stop's gains and the torque limit against what the driver says it can carry. No I/O on the
  arm: ``malc check`` and ``malc run`` both call it before anything moves;
- the arm behind emulated motors or drives (``sim_plant``, ``emulator_plant``: the simulated
  arm of ``[driver.sim]`` with the motors' own torque ranges as its clamp) and the scheduling
  a process of emulated motors asks for (``emulator_scheduling``).

No driver is named here: what differs between drivers is what their classes say
(``starting_config``, ``emulated_arm``, ``prepare``, ``capabilities``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import numpy as np

from drivers import get_driver
from drivers.base import ArmDescription, Driver, DriverCapabilities, JointLimits
from runtime.config import RunConfig
from runtime.errors import ConfigError

if TYPE_CHECKING:
    from drivers.can.config import MitCanConfig
    from drivers.can.emulator import Plant


def arm_description(config: RunConfig, start: Sequence[float] = ()) -> ArmDescription:
    """The arm a driver is told of: joints, limits, control period, plane, lost-motor damping,
    a URDF arm's locked joints and gravity, and ``start``, the task's first pose (where a
    simulated arm is placed: ``run`` and ``check`` pass the desired path's start)."""
    lim = config.arm.limits
    limits = JointLimits(
        position_min=np.array(lim.position_min, dtype=float),
        position_max=np.array(lim.position_max, dtype=float),
        velocity=np.array(lim.velocity, dtype=float),
        torque=np.array(lim.torque, dtype=float),
    )
    return ArmDescription(
        joint_names=tuple(config.arm.joints),
        limits=limits,
        period_s=config.period,
        plane=config.arm.plane,
        name=config.arm.name,
        damping=tuple(float(k) for k in config.safety.damping_kd),
        locked=tuple((name, float(q)) for name, q in config.arm.locked.items()),
        gravity=config.arm.gravity_vector(),
        start=tuple(float(q) for q in start),
    )


def check_capabilities(config: RunConfig, caps: DriverCapabilities) -> None:
    """Refuse gains and torques the driver cannot carry, every key at once (exit 2).

    The learner's and the reset's ``kp``/``kd`` (the reset's gains are also the settle hold's
    and the stop's), the stop's ``damping_kd`` and the arm's torque limit. One line names every
    value beyond its range, what carries it (``caps.carrier``: the motor model), why
    (``caps.reason``), and where to start from: a config switched to another driver
    (``--driver mit-can`` on the default) typically carries gains the motors cannot.
    """
    problems = capability_problems(config, caps)
    if not problems:
        return
    start = get_driver(config.driver.name).starting_config
    where = (f"lower them, or start from a config made for these motors: "
             f"malc config {start} > my-{start.split('-')[0]}.toml" if start else "lower them")
    raise ConfigError(f"{', '.join(problems)}; {caps.reason}; {where}")


def capability_problems(config: RunConfig, caps: DriverCapabilities) -> list[str]:
    """Each gain or torque of ``config`` beyond what ``caps`` carries, as ``key[j]: value
    exceeds the range of <carrier> (<range>)``."""
    problems = []
    for section in ("learning", "reset"):
        gains = getattr(config, section)
        for key, top in (("kp", caps.kp_max), ("kd", caps.kd_max)):
            for j, value in enumerate(getattr(gains, key)):
                if value > top[j]:
                    problems.append(f"{section}.{key}[{j}]: {value:g} exceeds the range of "
                                    f"{caps.carrier[j]} (0..{top[j]:g})")
    for j, value in enumerate(config.safety.damping_kd):
        if value > caps.kd_max[j]:
            problems.append(f"safety.damping_kd[{j}]: {value:g} exceeds the range of "
                            f"{caps.carrier[j]} (0..{caps.kd_max[j]:g})")
    for j, value in enumerate(config.arm.limits.torque):
        if value > caps.torque_max[j]:
            problems.append(f"arm.limits.torque[{j}]: {value:g} N m exceeds the range of "
                            f"{caps.carrier[j]} (+-{caps.torque_max[j]:g} N m)")
    return problems


def emulator_plant(
    config: RunConfig, mc: MitCanConfig, start: Sequence[float] = ()
) -> Callable[[], Plant]:
    """What builds the CAN emulator's physics: the arm of ``[driver.sim]`` (its URDF, friction,
    payload) clamped, joint by joint, to its motor's torque range through its gear (``t_max``
    times ``gear_ratio``), not to the controller's limits."""
    from drivers.can.emulator import plant_torque

    make = sim_plant(config, start)
    return lambda: make(plant_torque(mc))


def sim_plant(config: RunConfig, start: Sequence[float] = ()) -> Callable[[Sequence[float]],
                                                                          Plant]:
    """What builds the arm of ``[driver.sim]`` behind emulated motors or drives, clamped to
    the given torque per joint (theirs, through their gears)."""
    from drivers.sim.config import SimConfig

    sim = config.driver.table_settings("sim", SimConfig)
    arm = arm_description(config, start)

    def make(torque: Sequence[float]) -> Plant:
        from drivers.sim.physics import PyBulletArm

        return PyBulletArm(arm, sim, torque_limit=list(torque))

    return make


def emulator_scheduling(priority: int, loop_cpu: int = -1) -> str:
    """Ask SCHED_FIFO ``priority`` for this thread and the emulator threads it starts next
    (they inherit it), on the CPUs other than the loop's (``loop.cpu``, -1: the last), so
    replies are not queued behind a busy host's other work nor behind the loop's own spin;
    what was obtained, for the ready line. 0: neither (normal scheduling, any CPU). For a
    process that emulates motors (``malc emulate``, the CAN bench's own-process motors).

    The garbage collector stays on: the process serves for days, and only its threads'
    waits (no spinning) run at that priority."""

    said: list[str] = []
    if priority <= 0:
        return "normal scheduling"
    if hasattr(os, "sched_setaffinity"):
        try:
            cpus = sorted(os.sched_getaffinity(0))
            loop = cpus[-1] if loop_cpu < 0 else loop_cpu
            others = [c for c in cpus if c != loop]
            if others and len(cpus) > 1:
                os.sched_setaffinity(0, others)
                said.append(f"CPU {','.join(map(str, others))}")
        except (OSError, ValueError) as exc:
            said.append(f"CPU affinity refused ({getattr(exc, 'strerror', None) or exc})")
    if hasattr(os, "sched_setscheduler"):
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            said.insert(0, f"SCHED_FIFO {priority}")
        except OSError as exc:
            said.insert(0, f"SCHED_FIFO refused ({exc.strerror or exc}): normal scheduling")
    return ", ".join(said) or "normal scheduling"


def check_lockstep_buses(config: RunConfig, driver: Driver) -> None:
    """A lockstep loop needs motors that step with it. On a ``malc-local`` bus with motors on
    it (another process's), one of them must be a lockstep node (``malc emulate`` in
    lockstep): else they run on their own clock and a loop that does not wait would outrun
    them. A ``ConfigError`` naming the bus, before the driver enables (exit 2)."""
    if config.loop.clock != "lockstep":
        return
    from drivers.can.localbus import LocalBus

    for bus in getattr(driver, "can_buses", ()):
        inner = getattr(bus, "bus", bus)  # the frame log's RecordingBus wraps the bus
        if isinstance(inner, LocalBus) and inner.nodes and not any(
                lockstep for *_, lockstep in inner.nodes):
            raise ConfigError(
                f"loop.clock: 'lockstep' on malc-local:{inner.channel_name}, whose motors run "
                "on their own clock (malc emulate --mode realtime): serve them with --mode "
                "lockstep, or run with loop.clock = 'realtime'"
            )


def check_driver(config: RunConfig) -> None:
    """What ``build_driver`` checks of the driver's settings and capabilities, without serving
    an emulator or resolving a bus (``malc config --driver``: nothing is opened or started)."""
    cls = get_driver(config.driver.name)
    driver = cls.from_settings(config.driver.settings, arm_description(config))
    check_capabilities(config, driver.capabilities())


def build_driver(
    config: RunConfig, *, gui: bool = False, start: Sequence[float] = ()
) -> Driver:
    """The driver ``config`` names, built from its own settings and checked (no I/O yet);
    ``start`` is the task's first pose (``arm_description``)."""
    cls = get_driver(config.driver.name)
    arm = arm_description(config, start)
    settings = cls.prepare(
        config.driver.settings, arm, lockstep=config.loop.clock == "lockstep",
        make_plant=sim_plant(config, start) if cls.emulated_arm == "sim" else None)
    driver: Driver = cls.from_settings(settings, arm, gui=gui)
    if driver.joints != config.joints:
        raise ConfigError(
            f"driver {config.driver.name!r} drives {driver.joints} joints, "
            f"arm.joints names {config.joints}"
        )
    check_capabilities(config, driver.capabilities())
    return driver
