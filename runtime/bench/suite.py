"""Benchmarks: ratios measured side by side in one run, never timed tests.

Sections (each a function returning a dict of plain numbers):

- ``loop``: the real-time loop with the sim driver at the configured rate against a bare loop
  with the same wait strategy (sleep then spin) and no work: lateness p50/p99/p99.9/max,
  overruns, and per-tick work time.
- ``tick_cost``: the runtime's own per-tick work, with a driver that does nothing (lockstep, so
  nothing waits): the loop's bookkeeping, safety check and record writes, excluding PyBullet.
- ``lockstep``: ticks per second of the lockstep loop with the sim driver, against bare
  PyBullet stepping of the same arm (the same substeps and impedance law written as plainly as
  PyBullet allows, and ``stepSimulation`` alone).
- ``logging`` and ``status``: the real-time loop with MCAP logging (or Zenoh status) on and
  off, side by side; ``cell``: the same with the status a client of a ``malc router`` and the
  ROS 2 publisher on (``runtime.bench.ros2_path``).
- ``can``: per-tick round trip through python-can's virtual bus with 2 and 6 emulated motors.
- ``can_process``: the same path with the emulated motors in a process of their own on
  ``malc-local`` buses, beside the same motors in the driver's process, and the driver's own
  CPU per tick (``runtime.bench.can_process``).
- ``tick_cost_7``, ``lockstep_7``: the same two on a 7-joint arm (the packaged ``iiwa``, upright
  with gravity), and ``learning_update_7``: the learning update's time between trials (model
  inverse dynamics, filter, checks) for a 10 s trial at 1 kHz on that arm, with the URDF model's
  share of it.

``TARGETS`` are the figures malc promises (runtime/bench/BENCH.md's table) and ``verdicts``
judges a run's results against them. A real-time figure that misses its target is compared with
the bare loop measured beside it: when the bare loop, which does nothing, misses it too, the
host's stalls set the number, not malc, and the verdict says so.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.sim.config import SimConfig
from runtime.bench.kit import (
    NullDriver,
    bare_lateness,
    bench_config,
    bench_driver,
    hold_trial,
    lateness_stats,
    limits_of,
    loop_player,
)
from runtime.config import RunConfig, load_config
from runtime.control.hardware import arm_description
from runtime.control.loop import LockstepClock, Loop, realtime_section
from runtime.control.safety import SafetyMonitor
from runtime.trial import Record

__all__ = [
    "TARGETS",
    "NullDriver",
    "bare_lateness",
    "bench_config",
    "hold_trial",
    "lateness_stats",
    "limits_of",
    "loop_player",
    "verdicts",
]


@dataclass(frozen=True)
class Target:
    """A promised figure: ``results[section][key...] <op> bound`` (``key`` dotted)."""

    section: str
    key: str
    what: str
    op: str  # "<", "<=" or ">="
    bound: float
    unit: str = ""
    bare_key: str | None = None  # the same figure of the bare loop, measured beside it
    why: str = ""  # what in malc sets the figure: said when it misses on a host that was quiet

    def met(self, value: float) -> bool:
        if self.op == "<":
            return value < self.bound
        if self.op == "<=":
            return value <= self.bound
        return value >= self.bound


_OWN_WORK = "the runtime's own work per tick (loop, safety checks, record) grew: a regression"
_EMULATED = ("the emulated motors answer from threads of this process, which share its CPUs "
             "and the GIL with the driver; real motors answer on the wire")

TARGETS = (
    Target("tick_cost", "runtime_per_tick_us",
           "runtime's own work per tick, 2 joints (null driver)", "<", 15.0, "us",
           why=_OWN_WORK),
    Target("lockstep", "ratio_vs_bare_impedance",
           "lockstep ticks/s against bare PyBullet with the impedance law", ">=", 0.5,
           why="the sim driver's tick around PyBullet grew: a regression"),
    Target("lockstep", "ratio_vs_step_only",
           "lockstep ticks/s against bare stepSimulation alone", ">=", 0.5,
           why="the sim driver applies the motor's impedance law at each physics substep (a "
           "state read and a torque write), which bare stepping does not; substeps = 1 halves "
           "the tick"),
    Target("loop", "sim.lateness_p99_us", "real-time loop lateness p99, sim driver", "<", 20.0,
           "us", bare_key="bare.lateness_p99_us",
           why="the bare loop beside it met the target: the sim driver's tick made it late"),
    Target("loop", "sim.overruns", "real-time loop overruns, sim driver", "<=", 0.0,
           bare_key="bare.overruns",
           why="the bare loop beside it met the target: the sim driver's tick made it late"),
    Target("logging", "p99_delta_us", "MCAP logging on minus off, lateness p99", "<", 5.0, "us",
           why="the log writer process disturbed the loop"),
    Target("status", "p99_delta_us_median",
           "Zenoh status on minus off, lateness p99 (median of rounds)", "<", 5.0, "us",
           why="the status thread disturbed the loop"),
    Target("cell", "p99_delta_us_median",
           "router link and ROS 2 publisher on minus off, lateness p99 (median of rounds)", "<",
           5.0, "us", why="the router link or the ROS 2 publisher's thread disturbed the loop"),
    Target("can", "motors_2.round_trip_us.p99",
           "CAN round trip p99, 2 motors, within the reply deadline", "<", 600.0, "us",
           why=_EMULATED),
    Target("can", "motors_6.round_trip_us.p99",
           "CAN round trip p99, 6 motors, within the reply deadline", "<", 600.0, "us",
           why=_EMULATED),
    Target("can", "motors_7_buses_2.round_trip_us.p99",
           "CAN round trip p99, 7 motors on 2 buses, within the reply deadline", "<", 600.0,
           "us", why=_EMULATED),
    *(target
      for case, what in (("mit_2", "2 MIT motors"), ("mit_7_buses_2", "7 MIT motors on 2 buses"),
                         ("cia402_2", "2 CiA 402 axes"))
      for target in (
          Target("can_process", f"{case}.own_process.round_trip_us.p99",
                 f"CAN round trip p99, {what}, motors in their own process", "<", 600.0, "us",
                 why="the local bus between the processes, or the emulated motors' process, "
                 "answered late"),
          Target("can_process", f"{case}.own_process.missed_fraction",
                 f"CAN missed replies, {what}, motors in their own process", "<", 0.001,
                 why="replies missed their tick's deadline on the local bus"),
      )),
    Target("tick_cost_7", "runtime_per_tick_us",
           "runtime's own work per tick, 7 joints (null driver)", "<", 15.0, "us",
           why=_OWN_WORK),
    Target("lockstep_7", "ratio_vs_bare_impedance",
           "lockstep ticks/s against bare PyBullet with the impedance law, 7 joints", ">=", 0.5,
           why="the sim driver's tick around PyBullet grew: a regression"),
    Target("learning_update_7", "update_s",
           "learning update between trials, 7 joints, 10 s at 1 kHz", "<", 1.0, "s",
           why="the learning update grew (the URDF model's inverse dynamics is most of it)"),
)

BUSY = 1.0
"""A host whose load average was above this many runnable tasks per CPU while a section ran was
busy with other work: a figure that missed there says so rather than blame malc."""


def _lookup(results: dict[str, Any], section: str, key: str) -> float | None:
    value: Any = results.get(section)
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            return None
        value = value[part]
    return float(value) if isinstance(value, int | float) else None


def verdicts(results: dict[str, Any]) -> list[dict[str, Any]]:
    """Each target of ``TARGETS`` whose section ran: the figure, its value, met or not, and for
    one not met who missed it, ``blame`` (``host`` or ``malc``), and why in one line."""
    found = []
    host = results.get("host", {})
    cpus = int(host.get("cpus") or os.cpu_count() or 1)
    for target in TARGETS:
        value = _lookup(results, target.section, target.key)
        if value is None:
            continue
        met = target.met(value)
        note, blame = "", None
        load = host.get("load", {}).get(target.section)
        if not met and target.bare_key is not None:
            bare = _lookup(results, target.section, target.bare_key)
            if bare is not None and not target.met(bare):
                note = (f"the bare loop, which does nothing, misses it too ({bare:.4g}"
                        f"{' ' + target.unit if target.unit else ''}): the host's stalls")
                blame = "host"
        if not met and blame is None and load is not None and load > BUSY * cpus:
            note = (f"the host was busy: load average {load:.1f} on {cpus} CPUs while it ran "
                    f"(other work took the CPU); measure again on a quiet host")
            blame = "host"
        if not met and blame is None:
            note, blame = target.why, "malc"
        found.append({
            "section": target.section,
            "key": target.key,
            "figure": target.what,
            "target": f"{target.op} {target.bound:g}",
            "unit": target.unit,
            "value": value,
            "met": met,
            "blame": blame,
            "note": note,
        })
    return found


def seven_joint_config() -> RunConfig:
    """The packaged 7-joint ``iiwa``, without status or logs: the 7-joint figures' arm."""
    return load_config("iiwa").replace(**{"status.enabled": False, "logs.enabled": False})


def bench_learning_update(config: RunConfig, seconds: float = 10.0, rounds: int = 3) -> dict:
    """The ``mac`` update for a trial of ``seconds`` at the loop rate (the paper's path on every
    joint), from a record that missed the path by a smooth error: its best time of ``rounds``,
    and the URDF model's inverse dynamics over the same trial alone."""
    from runtime.arm.models import make_model
    from runtime.learning import make_learner
    from runtime.paths.tasks import paper_path

    desired = paper_path(seconds, config.loop.rate_hz, config.joints)
    model = make_model(config)
    learner = make_learner(config, desired, model=model)
    plan = learner.first_plan()
    record = Record.allocate(plan, desired)
    bump = 0.01 * np.sin(np.pi * desired.t / desired.t[-1])[:, None]
    record.q[:] = desired.q - bump
    record.qd[:] = desired.qd
    record.tau[:] = plan.tau_ff
    record.progress[0] = plan.ticks
    update, dynamics = [], []
    for _ in range(rounds):
        start = time.perf_counter()
        learner.update(record)
        update.append(time.perf_counter() - start)
        start = time.perf_counter()
        model.inverse_dynamics(desired.q, desired.qd, desired.qdd)
        dynamics.append(time.perf_counter() - start)
    return {
        "joints": config.joints,
        "ticks": int(plan.ticks),
        "update_s": min(update),
        "model_inverse_dynamics_s": min(dynamics),
        "per_tick_us": min(update) / plan.ticks * 1e6,
    }


def lockstep_loop(config: RunConfig, seconds: float, driver_kind: str) -> tuple[Record, float]:
    """Play a hold plan through the lockstep loop; the record and the wall seconds it took."""
    period = round(1e9 / config.loop.rate_hz)
    plan, desired = hold_trial(config, seconds)
    with bench_driver(config, driver_kind) as driver:
        loop = Loop(driver, LockstepClock(), period, overrun_budget=10**9)
        safety = SafetyMonitor(driver.limits, envelope=1.0, joint_names=driver.joint_names)
        record = Record.allocate(plan, desired)
        start = time.perf_counter()
        loop.play(record, safety)
        elapsed = time.perf_counter() - start
    if not record.complete:
        raise RuntimeError(f"bench trial ended early: {record.abort_reason}")
    return record, elapsed


def bench_loop(config: RunConfig, seconds: float, rounds: int = 6) -> dict:
    """The real-time loop with the sim driver against the bare loop, ``seconds`` each side.

    The two alternate in ``rounds`` stretches (bare, sim, sim, bare, ...) so that a shared
    machine's drifting load hits both alike; ``p99_delta_us_median`` is the median over rounds
    of the per-round difference, the number least moved by a stall of the whole machine.
    """
    period = round(1e9 / config.loop.rate_hz)
    ticks = max(2, round(seconds / rounds * config.loop.rate_hz))
    lateness: dict[str, list[np.ndarray]] = {"bare": [], "sim": []}
    with loop_player(config, "sim") as play:
        for r in range(rounds):
            for side in ("bare", "sim") if r % 2 == 0 else ("sim", "bare"):
                with realtime_section(config.loop.realtime_priority, config.loop.cpu):
                    if side == "bare":
                        late = bare_lateness(config, ticks)
                    else:
                        record = Record.allocate(*hold_trial(config, ticks / config.loop.rate_hz))
                        play(record)
                        late = record.lateness_ns[: record.ticks_done].copy()
                lateness[side].append(late)
    per_round = [
        (np.percentile(s, 99) - np.percentile(b, 99)) / 1e3
        for b, s in zip(lateness["bare"], lateness["sim"], strict=True)
    ]
    bare = lateness_stats(np.concatenate(lateness["bare"]), period)
    sim = lateness_stats(np.concatenate(lateness["sim"]), period)
    return {
        "seconds_each": seconds,
        "rounds": rounds,
        "rate_hz": config.loop.rate_hz,
        "bare": bare,
        "sim": sim,
        "p99_delta_us": sim["lateness_p99_us"] - bare["lateness_p99_us"],
        "p99_delta_us_median": float(np.median(per_round)),
    }


def bench_tick_cost(config: RunConfig, ticks: int = 20_000) -> dict:
    """The runtime's own per-tick work: the lockstep loop with a driver that does nothing."""
    seconds = ticks / config.loop.rate_hz
    _, elapsed = lockstep_loop(config, seconds, "null")
    record, elapsed_sim = lockstep_loop(config, seconds, "sim")
    return {
        "ticks": record.ticks_done,
        "runtime_per_tick_us": elapsed / record.ticks_done * 1e6,
        "sim_per_tick_us": elapsed_sim / record.ticks_done * 1e6,
    }


def bare_pybullet(config: RunConfig, ticks: int) -> dict:
    """PyBullet stepping of the same arm without malc: ticks per second two ways."""
    from drivers.sim import physics
    from drivers.urdf import pybullet_tools

    sim = config.driver.table_settings("sim", SimConfig)
    arm = physics.PyBulletArm(arm_description(config), sim)
    try:
        p, body, client = pybullet_tools.pybullet, arm.body, arm.client
        joints = list(arm.joint_indices)
        steps = arm.substeps
        kp = np.asarray(config.learning.kp, float)
        kd = np.asarray(config.learning.kd, float)
        start = time.perf_counter()
        for _ in range(ticks * steps):
            p.stepSimulation(physicsClientId=client)
        step_only = time.perf_counter() - start
        start = time.perf_counter()
        for _ in range(ticks):
            for _ in range(steps):
                states = p.getJointStates(body, joints, physicsClientId=client)
                tau = [
                    -kp[j] * states[j][0] - kd[j] * states[j][1] for j in range(len(joints))
                ]
                p.setJointMotorControlArray(
                    body, joints, p.TORQUE_CONTROL, forces=tau, physicsClientId=client
                )
                p.stepSimulation(physicsClientId=client)
        impedance = time.perf_counter() - start
    finally:
        arm.close()
    return {
        "substeps": steps,
        "step_only_ticks_per_s": ticks / step_only,
        "impedance_ticks_per_s": ticks / impedance,
    }


def bench_lockstep(config: RunConfig, ticks: int) -> dict:
    seconds = ticks / config.loop.rate_hz
    record, elapsed = lockstep_loop(config, seconds, "sim")
    bare = bare_pybullet(config, ticks)
    malc = record.ticks_done / elapsed
    return {
        "ticks": record.ticks_done,
        "malc_lockstep_ticks_per_s": malc,
        **{f"bare_{k}": v for k, v in bare.items()},
        "ratio_vs_bare_impedance": malc / bare["impedance_ticks_per_s"],
        "ratio_vs_step_only": malc / bare["step_only_ticks_per_s"],
    }


def bench_logging(config: RunConfig, seconds: float, rounds: int = 4) -> dict:
    """The real-time loop with the sim driver, MCAP logging off and on, interleaved."""
    from runtime.bench.log_writer import logging_overhead_probe

    with loop_player(config, "sim") as play:
        return logging_overhead_probe(config, seconds / (2 * rounds), rounds, play=play)


def bench_status(config: RunConfig, seconds: float, rounds: int = 4) -> dict:
    """The real-time loop with the sim driver, Zenoh status and telemetry off and on,
    interleaved, with a ``malc monitor`` process subscribed."""
    from runtime.bench.status_path import status_probe

    with loop_player(config, "sim") as play:
        return status_probe(
            seconds,
            rounds,
            config.loop.rate_hz,
            config.status.telemetry_hz,
            priority=config.loop.realtime_priority,
            cpu=config.loop.cpu,
            play=play,
        )


def bench_cell(config: RunConfig, seconds: float, rounds: int = 4) -> dict:
    """The real-time loop with the sim driver, the daemon's status a client of a ``malc
    router`` with the ROS 2 publisher on, off and on, interleaved, a monitor and a ROS 2
    subscriber behind the router."""
    from runtime.bench.ros2_path import cell_probe

    with loop_player(config, "sim") as play:
        return cell_probe(seconds, rounds, config.loop.rate_hz, config.status.telemetry_hz,
                          priority=config.loop.realtime_priority, cpu=config.loop.cpu, play=play)


def bench_foxglove(config: RunConfig, seconds: float, rounds: int = 4) -> dict:
    """The real-time loop with the sim driver, the Foxglove live view off and on, interleaved,
    with a Foxglove WebSocket client subscribed to every channel."""
    from runtime.bench.foxglove_view import foxglove_probe

    with loop_player(config, "sim") as play:
        return foxglove_probe(seconds, rounds, config=config, play=play)
