"""``status_probe``: the 1 kHz loop's lateness with status and telemetry off and on, interleaved.

A shared machine's load drifts over seconds, so one "off" run followed by one "on" run mostly
measures the drift. The probe alternates short off and on stretches (off, on, on, off, ...) of
the same loop, the real-time clock's sleep-then-spin wait and the garbage collector frozen, and
compares lateness over all the ticks of each side and the median over rounds of the per-round
p99 difference. The loop's per-tick work is a row copy, so only the status path differs.

With ``subscriber=True`` a ``malc monitor`` process is connected, so every put is serialised and
sent over loopback as in real use (with nobody subscribed zenoh drops puts early).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from runtime.bench.kit import bench_config, lateness_stats, loop_player
from runtime.config import StatusConfig
from runtime.control.loop import realtime_section
from runtime.status.publisher import StatusPublisher, TelemetrySampler
from runtime.trial import DesiredPath, Plan, Record


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _hold_record(ticks: int, period: float) -> Record:
    t = np.arange(ticks) * period
    q = np.zeros((ticks, 2))
    plan = Plan(0, t, q, q, q, np.zeros(2), np.zeros(2))
    return Record.allocate(plan, DesiredPath(t, q, q, q))


def sample_cost(ticks: int = 100_000, every: int = 20) -> dict[str, float]:
    """Microseconds per telemetry sample (sampler plus JSON): the telemetry thread's GIL hold."""
    record = _hold_record(ticks, 1e-3)
    sampler = TelemetrySampler(record, "probe")
    costs = []
    for k in range(every, ticks, every):
        record.progress[0] = k
        begin = time.perf_counter_ns()
        sampler.sample()
        costs.append(time.perf_counter_ns() - begin)
    p50, p99 = np.percentile(costs, [50, 99])
    return {"sample_p50_us": round(p50 / 1e3, 2), "sample_p99_us": round(p99 / 1e3, 2)}


def status_probe(
    seconds: float = 8.0,
    rounds: int = 8,
    rate_hz: float = 1000.0,
    telemetry_hz: float = 50.0,
    *,
    subscriber: bool = True,
    priority: int = 50,
    cpu: int = -1,
    spin_us: int = 200,
    play: Callable[[Record], None] | None = None,
) -> dict:
    """Lateness of a ``rate_hz`` loop with status off and on, ``seconds`` in all, interleaved.

    Returns plain numbers: ``off`` and ``on`` lateness statistics (us) over all their ticks,
    ``p99_delta_us`` (on minus off), ``p99_delta_us_median`` (median over rounds of the
    per-round difference), whether the telemetry had a subscriber, and ``sample_cost``.
    """
    if play is None:
        config = bench_config().replace(**{"loop.rate_hz": rate_hz, "loop.spin_us": spin_us})
        with loop_player(config, "null") as null_play:
            return status_probe(seconds, rounds, rate_hz, telemetry_hz, subscriber=subscriber,
                                priority=priority, cpu=cpu, spin_us=spin_us, play=null_play)
    period_ns = round(1e9 / rate_hz)
    ticks = max(2, int(seconds / (2 * rounds) * rate_hz))
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    status_config = StatusConfig(listen=[endpoint], telemetry_hz=telemetry_hz)
    lateness: dict[bool, list[np.ndarray]] = {False: [], True: []}
    monitor = None
    with StatusPublisher(status_config, "probe") as publisher:
        if subscriber:
            monitor = subprocess.Popen(
                [sys.executable, "-m", "runtime", "monitor", "--json", "--connect", endpoint],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=os.environ.copy())
        try:
            matched = subscriber and publisher.wait_for_peer(10.0)
            deadline = time.monotonic() + 5.0
            while matched and not publisher.telemetry_subscribed():
                if time.monotonic() > deadline:
                    matched = False
                time.sleep(0.01)
            for r in range(rounds):
                for on in ((False, True) if r % 2 == 0 else (True, False)):
                    record = _hold_record(ticks, period_ns * 1e-9)
                    if on:
                        publisher.publish_state("running")
                        publisher.start_telemetry(record)
                    with realtime_section(priority, cpu):
                        play(record)
                    if on:
                        publisher.stop_telemetry()
                        publisher.publish_state("learning")
                    lateness[on].append(record.lateness_ns.copy())
        finally:
            if monitor is not None:
                monitor.terminate()
                monitor.wait(timeout=10)
    off_ns, on_ns = np.concatenate(lateness[False]), np.concatenate(lateness[True])
    per_round = [
        np.percentile(b, 99) - np.percentile(a, 99)
        for a, b in zip(lateness[False], lateness[True], strict=True)
    ]
    off_stats, on_stats = lateness_stats(off_ns, period_ns), lateness_stats(on_ns, period_ns)
    return {
        "seconds": seconds,
        "rounds": rounds,
        "rate_hz": rate_hz,
        "telemetry_hz": telemetry_hz,
        "subscriber": bool(matched),
        "off": off_stats,
        "on": on_stats,
        "p99_delta_us": round(on_stats["lateness_p99_us"] - off_stats["lateness_p99_us"], 3),
        "p99_delta_us_median": round(float(np.median(per_round)) / 1e3, 3),
        "sample_cost": sample_cost(),
    }
