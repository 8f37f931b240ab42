"""The CAN path with the emulated motors in a process of their own, beside the same motors in
the driver's process: ``malc bench``'s ``can_process`` section.

Each case of ``CASES`` (a driver and its motors per bus: 2 MIT motors on one bus, 7 on two,
2 CiA 402 axes on one) is run at 1 kHz in alternating stretches, so a shared host's drifting
load hits every side alike:

- ``in_process``: the motors' emulators as threads of the driver's process, on python-can's
  ``virtual`` buses (the ``can`` section's path: they share the interpreter lock);
- ``own_process``: the same emulators in a process of their own on ``malc-local`` buses,
  scheduled as ``malc emulate`` schedules them (SCHED_FIFO at the loop's priority, off the
  loop's CPU, where the host allows it);
- ``own_process_normal``: the same at normal priority (a host that refuses SCHED_FIFO);
- ``bare``: the loop's wait alone, no work (the host's own lateness).

The driver's loop runs as ``malc run``'s does (``realtime_section``: SCHED_FIFO where allowed,
pinned, the collector frozen; sleep then spin to each deadline). Per tick: the round trip (all
commands sent, every reply in or the deadline), the loop's lateness, and the driver's own CPU
time for that exchange (``time.thread_time_ns`` around ``send``); per stretch, the emulators'
CPU per tick (their process's, or in process every thread's but the loop's). With the host's
load average before and after, since a loaded 2-core host shows the host, not malc.

``RIGS`` says how to bench a driver by its name: its driver on given buses, and its emulated
motors on open python-can buses. A case whose driver has no rig is reported as skipped.

The own-process motors are ``python -m runtime.bench.can_process`` (``serve``): it opens the
buses, starts the rig's emulators, prints a JSON line when they answer, then answers ``mark``
lines on stdin with its CPU time, and stops at the end of its stdin.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np
import orjson

from drivers.base import ArmDescription, Driver, JointLimits
from drivers.can.cia402.config import Cia402Bus, Cia402Config
from drivers.can.cia402.dictionary import drive_files
from drivers.can.cia402.drive import DriveBus, drives_on_buses
from drivers.can.cia402.driver import Cia402Driver
from drivers.can.cia402.objects import bus_load as cia402_load
from drivers.can.config import CanBusConfig, MitCanConfig
from drivers.can.driver import MitCanDriver
from drivers.can.emulator import MotorEmulator, RotorPlant
from runtime.bench.can_path import ENABLE_TIMEOUT_MS, _percentiles_us, bus_load
from runtime.control.hardware import emulator_scheduling
from runtime.control.loop import RealTimeClock, realtime_section

LOCAL = "malc-local"
SPIN_NS = 200_000
MODES = ("in_process", "own_process", "own_process_normal")


@dataclass(frozen=True)
class CanRig:
    """How to bench one CAN driver.

    ``driver(counts, buses, period)``: the driver for ``counts[b]`` motors on bus ``b``, each
    bus ``(interface, channel)``, at ``period`` s, measuring (never aborting on missed
    replies). ``motors(counts, buses, period)``: the emulated motors on the open python-can
    ``buses``, real time, each a context manager that starts them and stops them (and shuts
    its bus down).
    """

    driver: Callable[[Sequence[int], Sequence[tuple[str, str]], float], Driver]
    motors: Callable[[Sequence[int], Sequence[can.BusABC], float],
                     Sequence[contextlib.AbstractContextManager[Any]]]
    bus_load: Callable[[int, float], tuple[float, float]] = bus_load


def bench_arm(joints: int, period: float) -> ArmDescription:
    """``joints`` joints within 3 rad, 10 rad/s and 18 N m, at ``period`` s."""
    limits = JointLimits(np.full(joints, -3.0), np.full(joints, 3.0), np.full(joints, 10.0),
                         np.full(joints, 18.0))
    return ArmDescription(tuple(f"joint{j + 1}" for j in range(joints)), limits, period)


def mit_driver(counts: Sequence[int], buses: Sequence[tuple[str, str]], period: float) -> Driver:
    """The ``mit-can`` driver as the ``can`` section benches it: AK80-9 motors numbered from 1
    on every bus, the reply deadline 0.6 of the period."""
    motors = sum(counts)
    configs = [CanBusConfig(interface, channel, 0, list(range(1, n + 1)))
               for (interface, channel), n in zip(buses, counts, strict=True)]
    one = len(configs) == 1
    settings = MitCanConfig(
        interface=configs[0].interface if one else "",
        channel=configs[0].channel if one else "",
        motor_ids=configs[0].motor_ids if one else [1, 2],
        buses=[] if one else configs,
        models=["AK80-9"] * motors,
        emulator=False,
        enable_timeout_ms=ENABLE_TIMEOUT_MS,
        reply_timeout_us=int(0.6 * period * 1e6),
        max_missed=1_000_000,
        max_late_fraction=1.0,
    )
    return MitCanDriver(bench_arm(motors, period), settings)


def mit_motors(counts: Sequence[int], buses: Sequence[can.BusABC],
               period: float) -> list[MotorEmulator]:
    """One real-time MIT emulator per bus, an independent rotor behind each motor (the bus
    path is measured, not the physics)."""
    return [
        MotorEmulator(bus, list(range(1, n + 1)), ["AK80-9"] * n,
                      RotorPlant(n, period, inertia=0.01, torque_limit=18.0),
                      mode="realtime", command_timeout_s=0.1)
        for bus, n in zip(buses, counts, strict=True)
    ]


def cia402_settings(counts: Sequence[int], buses: Sequence[tuple[str, str]],
                    period: float) -> Cia402Config:
    """Drives numbered from 1 on every bus, each the packaged generic CST drive (20 N m rated,
    18 N m at most), as the bench's driver and its emulated drives both see them: measuring,
    never aborting on missed or late TPDOs nor on a heartbeat a loaded host sends late."""
    configs = [Cia402Bus(interface, channel, 0, list(range(1, n + 1)))
               for (interface, channel), n in zip(buses, counts, strict=True)]
    one = len(configs) == 1
    joints = sum(counts)
    return Cia402Config(
        interface=configs[0].interface if one else "",
        channel=configs[0].channel if one else "",
        node_ids=configs[0].node_ids if one else [1, 2],
        buses=[] if one else configs,
        eds=[""] * joints,
        rated_torque=[20.0] * joints,
        max_torque=[18.0] * joints,
        emulator=False,
        # The drives' own stop holds each rotor where it stops: a rotor has no weight for the
        # stop's held torque to carry, so with damping alone it would coast on that torque.
        emulator_hold_kp=[20.0] * joints,
        emulator_hold_kd=[1.0] * joints,
        enable_timeout_ms=ENABLE_TIMEOUT_MS,
        reply_timeout_us=int(0.6 * period * 1e6),
        heartbeat_timeout_ms=60_000,
        max_missed=1_000_000,
        max_late_fraction=1.0,
    )


def cia402_driver(counts: Sequence[int], buses: Sequence[tuple[str, str]],
                  period: float) -> Driver:
    """The ``cia402-can`` driver on the bench's drives (``cia402_settings``): SYNC, each axis's
    RPDO and its two TPDOs per tick, the TPDOs' deadline 0.6 of the period."""
    return Cia402Driver(bench_arm(sum(counts), period), cia402_settings(counts, buses, period))


def cia402_drives(counts: Sequence[int], buses: Sequence[can.BusABC],
                  period: float) -> list[DriveBus]:
    """The emulated drives (canopen's ``LocalNode`` each) of every bus, in real time, an
    independent rotor behind each drive, as ``malc emulate`` serves them."""
    settings = cia402_settings(counts, [("", "")] * len(counts), period)
    joints = sum(counts)

    def rotors(limits: list[float]) -> RotorPlant:
        return RotorPlant(joints, period, inertia=0.01, torque_limit=limits)

    return drives_on_buses(settings, bench_arm(joints, period), rotors, buses)


def cia402_bus_load(drives: int, rate_hz: float) -> tuple[float, float]:
    """A SYNC and each drive's RPDO1, TPDO1 and TPDO2 per tick, and each drive's heartbeat
    (``drivers/can/cia402/PROTOCOL.md``, the bus budget), as ``cia402_settings`` has them."""
    settings = cia402_settings([1], [("", "")], 1.0 / rate_hz)
    (file,) = drive_files(settings, 1)
    low, high = (cia402_load(file.frame_bytes() * drives, rate_hz, 1e6, heartbeats=drives,
                             heartbeat_ms=settings.heartbeat_ms, worst=worst)
                 for worst in (False, True))
    return low, high


RIGS: dict[str, CanRig] = {"mit-can": CanRig(mit_driver, mit_motors),
                           "cia402-can": CanRig(cia402_driver, cia402_drives, cia402_bus_load)}
"""The drivers the section can bench, by name."""

CASES: tuple[tuple[str, str, tuple[int, ...]], ...] = (
    ("mit_2", "mit-can", (2,)),
    ("mit_7_buses_2", "mit-can", (4, 3)),
    ("cia402_2", "cia402-can", (2,)),
)
"""``(name, driver, motors per bus)``: the cases of the issue's acceptance."""


# -- the motors ------------------------------------------------------------------------------


class Motors:
    """Where a stretch's motors run; ``cpu_s()`` is their CPU time so far."""

    channels: list[tuple[str, str]]
    scheduling: str

    def cpu_s(self) -> float:
        raise NotImplementedError


class InProcess(Motors):
    """The emulators as threads here, on python-can's virtual buses."""

    def __init__(self, rig: CanRig, counts: Sequence[int], period: float) -> None:
        stem = f"bench-{uuid.uuid4().hex[:12]}"
        self.channels = [("virtual", f"{stem}-{b}") for b in range(len(counts))]
        self.scheduling = "threads of the driver's process"
        buses = [can.Bus(interface="virtual", channel=c) for _, c in self.channels]
        self._stack = contextlib.ExitStack()
        for motor in rig.motors(counts, buses, period):
            self._stack.enter_context(motor)
        self.loop_cpu = 0.0  # the loop thread's share of the process's CPU, set by the bench

    def cpu_s(self) -> float:
        return time.process_time() - self.loop_cpu

    def close(self) -> None:
        self._stack.close()


class OwnProcess(Motors):
    """The emulators in ``python -m runtime.bench.can_process``, on malc-local buses."""

    def __init__(self, driver: str, counts: Sequence[int], period: float, priority: int,
                 loop_cpu: int) -> None:
        stem = f"bench-{uuid.uuid4().hex[:12]}"
        self.channels = [(LOCAL, f"{stem}-{b}") for b in range(len(counts))]
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "runtime.bench.can_process", "--driver", driver,
             "--counts", ",".join(map(str, counts)),
             "--channels", ",".join(c for _, c in self.channels), "--period", repr(period),
             "--priority", str(priority), "--loop-cpu", str(loop_cpu)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        assert self._proc.stdin is not None and self._proc.stdout is not None
        line = self._proc.stdout.readline()
        if not line:
            self._proc.wait(30)
            raise RuntimeError(f"the bench's motor process ended ({self._proc.returncode})")
        self.scheduling = str(orjson.loads(line)["scheduling"])

    def cpu_s(self) -> float:
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._proc.stdin.write("mark\n")
        self._proc.stdin.flush()
        return float(orjson.loads(self._proc.stdout.readline())["cpu_s"])

    def close(self) -> None:
        assert self._proc.stdin is not None
        with contextlib.suppress(OSError):
            self._proc.stdin.close()
        try:
            self._proc.wait(30)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(30)


def serve(driver: str, counts: Sequence[int], channels: Sequence[str], period: float,
          priority: int, loop_cpu: int) -> None:
    """The own-process motors (module docstring)."""
    scheduling = emulator_scheduling(priority, loop_cpu)
    buses = [can.Bus(interface=LOCAL, channel=c) for c in channels]
    with contextlib.ExitStack() as stack:
        for motor in RIGS[driver].motors(counts, buses, period):
            stack.enter_context(motor)
        print(orjson.dumps({"ready": True, "scheduling": scheduling}).decode(), flush=True)
        for line in sys.stdin:
            if line.strip() == "mark":
                print(orjson.dumps({"cpu_s": time.process_time()}).decode(), flush=True)


# -- the loop ---------------------------------------------------------------------------------


@dataclass
class Stretch:
    """One stretch of ticks: per tick round trip, lateness and driver CPU (ns), the counts."""

    round_trip: np.ndarray
    lateness: np.ndarray
    driver_cpu: np.ndarray
    missed: int
    late: int
    emulator_cpu_s: float
    scheduling: str
    loop: str


def drive(driver: Driver, motors: Motors, ticks: int, rate_hz: float, priority: int,
          cpu: int) -> Stretch:
    """``ticks`` ticks of a slow sine on every joint through ``driver`` (open and enabled), in
    the runtime's real-time section."""
    n = driver.joints
    q, qd, tau = np.zeros(n), np.zeros(n), np.zeros(n)
    q_ref, qd_ref, tau_ff = np.zeros(n), np.zeros(n), np.zeros(n)
    kp, kd = np.full(n, 20.0), np.full(n, 0.5)
    round_trip = np.zeros(ticks, np.int64)
    lateness = np.zeros(ticks, np.int64)
    driver_cpu = np.zeros(ticks, np.int64)
    period = 1.0 / rate_hz
    period_ns = round(1e9 / rate_hz)
    clock = RealTimeClock(SPIN_NS)
    missed = driver.missed_replies
    late = int(getattr(driver, "late_replies", 0))
    with realtime_section(priority, cpu) as report:
        emulators_before = motors.cpu_s()
        loop_before = time.thread_time()
        start = clock.now_ns() + period_ns
        for i in range(ticks):
            deadline = start + i * period_ns
            now = clock.wait_until(deadline)
            lateness[i] = now - deadline
            driver.read_into(q, qd, tau)
            q_ref[:] = 0.2 * math.sin(2 * math.pi * i * period)
            t0 = time.perf_counter_ns()
            c0 = time.thread_time_ns()
            driver.send(q_ref, qd_ref, kp, kd, tau_ff)
            driver_cpu[i] = time.thread_time_ns() - c0
            round_trip[i] = time.perf_counter_ns() - t0
        if isinstance(motors, InProcess):
            motors.loop_cpu += time.thread_time() - loop_before
        emulator_cpu = motors.cpu_s() - emulators_before
    loop = "SCHED_FIFO" if report.fifo else "normal scheduling"
    if report.cpu is not None:
        loop += f", CPU {report.cpu}"
    return Stretch(round_trip, lateness, driver_cpu, driver.missed_replies - missed,
                   int(getattr(driver, "late_replies", 0)) - late, emulator_cpu,
                   motors.scheduling, loop)


def run_stretch(name: str, mode: str, counts: Sequence[int], ticks: int, rate_hz: float,
                priority: int, cpu: int) -> Stretch:
    """The motors of ``mode`` started, the driver opened and enabled on them, ``ticks`` ticks,
    everything stopped again."""
    rig = RIGS[name]
    period = 1.0 / rate_hz
    motors: InProcess | OwnProcess
    if mode == "in_process":
        motors = InProcess(rig, counts, period)
    else:
        motors = OwnProcess(name, counts, period, priority if mode == "own_process" else 0,
                            cpu)
    try:
        with rig.driver(counts, motors.channels, period) as driver:
            driver.enable()
            return drive(driver, motors, ticks, rate_hz, priority, cpu)
    finally:
        motors.close()


def _cpu_us(values_ns: np.ndarray) -> dict[str, float]:
    return {**_percentiles_us(values_ns),
            "mean": round(float(values_ns.mean()) / 1e3, 2) if values_ns.size else 0.0}


def summary(parts: list[Stretch], motors: int) -> dict[str, Any]:
    round_trip = np.concatenate([p.round_trip for p in parts])
    ticks = int(round_trip.size)
    missed = sum(p.missed for p in parts)
    return {
        "ticks": ticks,
        "round_trip_us": _percentiles_us(round_trip),
        "lateness_us": _percentiles_us(np.concatenate([p.lateness for p in parts])),
        "missed_replies": missed,
        "missed_fraction": round(missed / (ticks * motors), 6) if ticks else 0.0,
        "late_replies": sum(p.late for p in parts),
        "driver_cpu_per_tick_us": _cpu_us(np.concatenate([p.driver_cpu for p in parts])),
        "emulator_cpu_per_tick_us": round(sum(p.emulator_cpu_s for p in parts) / ticks * 1e6,
                                          2) if ticks else 0.0,
        "emulators": parts[0].scheduling,
        "loop": parts[0].loop,
    }


def bench_can_process(
    seconds: float,
    *,
    rounds: int = 2,
    rate_hz: float = 1000.0,
    cases: Sequence[tuple[str, str, tuple[int, ...]]] = CASES,
    priority: int = 50,
    cpu: int = -1,
) -> dict[str, Any]:
    """Every case of ``cases`` for ``seconds`` per side, in ``rounds`` alternating stretches
    (module docstring). ``priority`` and ``cpu``: the loop's (``loop.realtime_priority``,
    ``loop.cpu``); the own-process motors ask the same priority on the other CPUs."""
    from runtime.bench.kit import bare_lateness, lateness_stats
    from runtime.config import load_config

    ticks = max(10, round(seconds / rounds * rate_hz))
    period_ns = round(1e9 / rate_hz)
    bare_config = load_config("default").replace(**{"loop.rate_hz": rate_hz})
    results: dict[str, Any] = {
        "rate_hz": rate_hz, "seconds_each": seconds, "rounds": rounds,
        "cpus": os.cpu_count(), "load_average_before": [round(x, 2) for x in os.getloadavg()],
    }
    for case, name, counts in cases:
        if name not in RIGS:
            results[case] = {"driver": name, "skipped": f"no bench rig for driver {name!r} "
                                                        "(runtime.bench.can_process.RIGS)"}
            continue
        parts: dict[str, list[Stretch]] = {mode: [] for mode in MODES}
        bare: list[np.ndarray] = []
        for r in range(rounds):
            for mode in MODES if r % 2 == 0 else tuple(reversed(MODES)):
                parts[mode].append(run_stretch(name, mode, counts, ticks, rate_hz, priority,
                                               cpu))
            with realtime_section(priority, cpu):
                bare.append(bare_lateness(bare_config, ticks))
        motors = sum(counts)
        found: dict[str, Any] = {
            "driver": name, "buses": list(counts), "motors": motors,
            **{mode: summary(parts[mode], motors) for mode in MODES},
            "bare": lateness_stats(np.concatenate(bare), period_ns),
            "bus_load_1mbit": dict(zip(("min", "max"), (round(x, 3) for x in RIGS[name].bus_load(
                max(counts), rate_hz)), strict=True)),
        }
        inside = found["in_process"]["round_trip_us"]["p99"]
        found["p99_own_vs_in_process"] = round(
            found["own_process"]["round_trip_us"]["p99"] / inside, 3) if inside else None
        results[case] = found
    results["load_average_after"] = [round(x, 2) for x in os.getloadavg()]
    return results


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m runtime.bench.can_process",
                                     description="the CAN bench's own-process motors")
    parser.add_argument("--driver", required=True, choices=sorted(RIGS))
    parser.add_argument("--counts", required=True)
    parser.add_argument("--channels", required=True)
    parser.add_argument("--period", type=float, required=True)
    parser.add_argument("--priority", type=int, default=0)
    parser.add_argument("--loop-cpu", type=int, default=-1)
    args = parser.parse_args(argv)
    serve(args.driver, [int(c) for c in args.counts.split(",")], args.channels.split(","),
          args.period, args.priority, args.loop_cpu)


if __name__ == "__main__":
    main()
