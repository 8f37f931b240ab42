"""``foxglove_probe``: the 1 kHz loop's lateness with the Foxglove live view off and on.

As the status probe (``runtime.bench.status_path``): short off and on stretches of the same
real-time loop alternate (off, on, on, off, ...) so that a shared machine's drifting load hits both
sides alike, and the result compares lateness over all ticks of each side and the median over rounds
of the per-round p99 difference. A Foxglove WebSocket client (``runtime.foxglove.client``, in
its own process as the Foxglove app would be) is connected and subscribed to every channel, so
every sample is serialised and sent over loopback as in real use.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np
import orjson

from runtime.arm.robot import robot_for
from runtime.bench.kit import bench_config, hold_trial, lateness_stats, loop_player
from runtime.config import RunConfig
from runtime.control.loop import realtime_section
from runtime.foxglove.live import LIVE_HZ, LiveSampler, LiveView
from runtime.trial import Record


def sample_cost(config: RunConfig, ticks: int = 20_000, every: int = 20) -> dict[str, float]:
    """Microseconds per live sample (rows to JSON for every channel): the sampling thread's
    GIL hold per wake."""
    plan, desired = hold_trial(config, ticks * config.period)
    record = Record.allocate(plan, desired)
    sampler = LiveSampler(record, list(config.arm.joints),
                          [float(x) for x in config.arm.limits.torque], robot_for(config))
    costs = []
    for k in range(every, plan.ticks, every):
        record.progress[0] = k
        begin = time.perf_counter_ns()
        sampler.sample()
        costs.append(time.perf_counter_ns() - begin)
    p50, p99 = np.percentile(costs, [50, 99])
    return {"sample_p50_us": round(p50 / 1e3, 2), "sample_p99_us": round(p99 / 1e3, 2)}


def foxglove_probe(
    seconds: float = 8.0,
    rounds: int = 8,
    *,
    config: RunConfig | None = None,
    rate_hz: float = LIVE_HZ,
    client: bool = True,
    play: Callable[[Record], None] | None = None,
) -> dict:
    """Lateness with the live view off and on, ``seconds`` in all, interleaved in rounds.

    Returns ``off`` and ``on`` lateness statistics (us), ``p99_delta_us`` (on minus off),
    ``p99_delta_us_median`` (median over rounds of the per-round difference), whether a client
    was subscribed, the messages it received per topic, and ``sample_cost``.
    """
    config = config or bench_config()
    if play is None:
        with loop_player(config, "null") as null_play:
            return foxglove_probe(seconds, rounds, config=config, rate_hz=rate_hz,
                                  client=client, play=null_play)
    period_ns = round(1e9 / config.loop.rate_hz)
    stretch = max(2 * config.period, seconds / (2 * rounds))
    lateness: dict[bool, list[np.ndarray]] = {False: [], True: []}
    received: dict[str, int] = {}
    subscriber = None
    with LiveView(config, "127.0.0.1", 0, robot=robot_for(config), rate_hz=rate_hz) as view:
        if client:
            subscriber = subprocess.Popen(
                [sys.executable, "-m", "runtime.foxglove.client", view.url],
                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=os.environ.copy())
        try:
            deadline = time.monotonic() + 10.0
            while client and not view.clients_subscribed() and time.monotonic() < deadline:
                time.sleep(0.02)
            subscribed = view.clients_subscribed()
            for r in range(rounds):
                for on in ((False, True) if r % 2 == 0 else (True, False)):
                    plan, desired = hold_trial(config, stretch)
                    record = Record.allocate(plan, desired)
                    if on:
                        view.start_telemetry(record)
                    with realtime_section(config.loop.realtime_priority, config.loop.cpu):
                        play(record)
                    if on:
                        view.stop_telemetry()
                    lateness[on].append(record.lateness_ns.copy())
        finally:
            if subscriber is not None:
                subscriber.terminate()
                out, _ = subscriber.communicate(timeout=10)
                if out.strip():
                    received = orjson.loads(out.strip().splitlines()[-1])
    late_off, late_on = np.concatenate(lateness[False]), np.concatenate(lateness[True])
    per_round = [np.percentile(b, 99) - np.percentile(a, 99)
                 for a, b in zip(lateness[False], lateness[True], strict=True)]
    off_stats = lateness_stats(late_off, period_ns)
    on_stats = lateness_stats(late_on, period_ns)
    return {
        "seconds": seconds,
        "rounds": rounds,
        "rate_hz": config.loop.rate_hz,
        "live_hz": rate_hz,
        "client_subscribed": bool(subscribed),
        "client_received": received,
        "off": off_stats,
        "on": on_stats,
        "p99_delta_us": round(on_stats["lateness_p99_us"] - off_stats["lateness_p99_us"], 3),
        "p99_delta_us_median": round(float(np.median(per_round)) / 1e3, 3),
        "sample_cost": sample_cost(config),
    }
