"""The CAN path's benchmark: a fixed-rate loop through the virtual bus to a real-time emulator.

``bench_can(motors, seconds)`` runs the ``mit-can`` driver at 1 kHz (the runtime's real-time
clock: sleep, then spin to the deadline; garbage collection frozen) against the motor emulator
in real-time mode in the same process, on python-can's ``virtual`` bus (or several: one
emulator thread per bus), one motor per joint and an independent rotor behind each
(``RotorPlant``: the bus path is measured, not the physics).

It reports per tick the round trip (all commands sent, every reply received, ns), the loop's
lateness, the missed and late replies, and the load the same traffic would put on a real
1 Mbit/s bus (drivers/can/PROTOCOL.md: an 8-byte standard frame is 111 bits without stuffing,
135 worst case; a motor costs a command and a reply per tick).
"""

from __future__ import annotations

import contextlib
import gc
import math
import time
import uuid

import can
import numpy as np

from drivers.base import ArmDescription, JointLimits
from drivers.can.config import CanBusConfig, MitCanConfig
from drivers.can.driver import MitCanDriver
from drivers.can.emulator import MotorEmulator, RotorPlant
from runtime.control.loop import RealTimeClock

FRAME_BITS_MIN = 111
FRAME_BITS_MAX = 135
FRAMES_PER_MOTOR = 2
ENABLE_TIMEOUT_MS = 5000


def bus_load(motors: int, rate_hz: float, bitrate: float = 1e6) -> tuple[float, float]:
    """Fraction of a bus the traffic takes: (without stuffing, worst-case stuffing)."""
    frames = motors * FRAMES_PER_MOTOR * rate_hz
    return frames * FRAME_BITS_MIN / bitrate, frames * FRAME_BITS_MAX / bitrate


def max_rate_hz(motors: int, bitrate: float = 1e6) -> float:
    """The tick rate at which ``motors`` fill the bus at worst-case stuffing (100 % load)."""
    return bitrate / (motors * FRAMES_PER_MOTOR * FRAME_BITS_MAX)


def _percentiles_us(values_ns: np.ndarray) -> dict[str, float]:
    if values_ns.size == 0:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    p50, p99 = np.percentile(values_ns, [50, 99])
    return {
        "p50": round(float(p50) / 1e3, 2),
        "p99": round(float(p99) / 1e3, 2),
        "max": round(float(values_ns.max()) / 1e3, 2),
    }


def split_motors(motors: int, buses: int) -> list[int]:
    """``motors`` spread over ``buses`` as evenly as they go, the first buses carrying one
    more (7 on 2: 4 + 3)."""
    if buses < 1 or motors < buses:
        raise ValueError("bench_can: needs at least one bus and one motor per bus")
    return [motors // buses + (1 if b < motors % buses else 0) for b in range(buses)]


def bench_can(motors: int, seconds: float, *, rate_hz: float = 1000.0, buses: int = 1) -> dict:
    """Run ``motors`` motors at ``rate_hz`` for ``seconds`` in real time; the measurements.

    ``buses``: the motors spread over that many virtual buses (``split_motors``), each bus with
    its own emulator thread, numbering its motors from 1 (the same ids on every bus); the
    driver sends on all buses, then collects from all (``drivers.can.driver``).

    Keys: ``motors``, ``buses``, ``rate_hz``, ``ticks``, ``round_trip_us`` and ``lateness_us``
    (p50, p99, max), ``missed_replies``, ``missed_fraction``, ``late_replies``,
    ``bus_load_1mbit`` (``min`` without stuffing, ``max`` worst case, fractions of the busiest
    bus), ``fits_one_bus`` (all motors on one bus: worst case at most 100 %),
    ``buses_needed``, ``max_rate_hz_one_bus``.
    """
    if motors < 1 or seconds <= 0:
        raise ValueError("bench_can: needs at least one motor and a positive duration")
    per_bus = split_motors(motors, buses)
    stem = f"malc-bench-{uuid.uuid4().hex}"
    channels = [f"{stem}-{b}" for b in range(buses)]
    models = ["AK80-9"] * motors
    period = 1.0 / rate_hz
    bus_configs = [CanBusConfig("virtual", channel, 0, list(range(1, count + 1)))
                   for channel, count in zip(channels, per_bus, strict=True)]
    one = bus_configs[0]
    settings = MitCanConfig(
        interface="virtual" if buses == 1 else "",
        channel=one.channel if buses == 1 else "",
        motor_ids=one.motor_ids if buses == 1 else [1, 2],
        buses=[] if buses == 1 else bus_configs,
        models=models,
        emulator=False,
        # Enabling is not what is measured: at a rate the emulator thread cannot keep up with,
        # it answers late, and the default 100 ms would fail the bench before its first tick.
        enable_timeout_ms=ENABLE_TIMEOUT_MS,
        reply_timeout_us=int(0.6 * period * 1e6),
        max_missed=1_000_000,  # measure misses, do not abort on them:
        max_late_fraction=1.0,  # nor on the share of late or lost replies
    )
    limits = JointLimits(
        position_min=np.full(motors, -3.0),
        position_max=np.full(motors, 3.0),
        velocity=np.full(motors, 10.0),
        torque=np.full(motors, 18.0),
    )
    emulators = [
        MotorEmulator(
            can.Bus(interface="virtual", channel=config.channel),
            config.motor_ids,
            ["AK80-9"] * len(config.motor_ids),
            RotorPlant(len(config.motor_ids), period, inertia=0.01, torque_limit=18.0),
            mode="realtime",
            command_timeout_s=0.1,
        )
        for config in bus_configs
    ]
    arm = ArmDescription(tuple(f"joint{j + 1}" for j in range(motors)), limits, period)
    driver = MitCanDriver(arm, settings)
    ticks = max(1, int(seconds * rate_hz))
    round_trip = np.zeros(ticks, dtype=np.int64)
    lateness = np.zeros(ticks, dtype=np.int64)
    q = np.zeros(motors)
    qd = np.zeros(motors)
    tau = np.zeros(motors)
    q_ref = np.zeros(motors)
    qd_ref = np.zeros(motors)
    kp = np.full(motors, 20.0)
    kd = np.full(motors, 0.5)
    tau_ff = np.zeros(motors)
    clock = RealTimeClock(200_000)
    period_ns = round(1e9 / rate_hz)
    with contextlib.ExitStack() as running:
        for emulator in emulators:
            running.enter_context(emulator)
        running.enter_context(driver)
        driver.enable()
        missed_before = driver.missed_replies
        late_before = driver.late_replies
        gc.collect()
        gc.freeze()
        gc.disable()
        try:
            start = clock.now_ns() + period_ns
            for i in range(ticks):
                deadline = start + i * period_ns
                now = clock.wait_until(deadline)
                lateness[i] = now - deadline
                driver.read_into(q, qd, tau)
                q_ref[:] = 0.2 * math.sin(2 * math.pi * i * period)
                t0 = time.perf_counter_ns()
                driver.send(q_ref, qd_ref, kp, kd, tau_ff)
                round_trip[i] = time.perf_counter_ns() - t0
        finally:
            gc.enable()
            gc.unfreeze()
        missed = driver.missed_replies - missed_before
        late = driver.late_replies - late_before
    load_min, load_max = bus_load(max(per_bus), rate_hz)
    one_bus_max = bus_load(motors, rate_hz)[1]
    return {
        "motors": motors,
        "buses": buses,
        "rate_hz": rate_hz,
        "ticks": ticks,
        "round_trip_us": _percentiles_us(round_trip),
        "lateness_us": _percentiles_us(lateness),
        "missed_replies": int(missed),
        "missed_fraction": round(missed / (ticks * motors), 5),
        "late_replies": int(late),
        "bus_load_1mbit": {"min": round(load_min, 3), "max": round(load_max, 3)},
        "fits_one_bus": one_bus_max <= 1.0,
        "buses_needed": math.ceil(one_bus_max - 1e-9),
        "max_rate_hz_one_bus": round(max_rate_hz(motors), 1),
    }
