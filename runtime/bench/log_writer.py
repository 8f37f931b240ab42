"""What logging costs: the loop's lateness with and without a RunLogger, the writer's CPU time,
its throughput and the file size per trial.

``logging_overhead_probe`` isolates the logging path: a 1 kHz sleep-then-spin loop in the real-time
section (as ``runtime.control.loop``) that fills a Record's rows and advances its progress counter,
with the record in plain memory (logging off) or in a RunLogger's shared memory (on), alternating so
that drifting machine load hits both alike; ``malc bench`` runs it through the sim driver.

Run: ``python -m runtime.bench.log_writer [SECONDS] [REPEATS]`` (prints JSON).
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from runtime.bench.kit import lateness_stats, loop_player
from runtime.config import RunConfig, load_config
from runtime.control.loop import realtime_section
from runtime.logs.channels import EVERY_TICK
from runtime.logs.messages import TF_EVERY
from runtime.logs.writer import RunLogger
from runtime.trial import DesiredPath, Plan, Record, TrialSummary


def probe_trial(config: RunConfig, seconds: float) -> tuple[Plan, DesiredPath]:
    """A path with non-trivial floats on every joint (realistic JSON and compression sizes)."""
    rate = config.loop.rate_hz
    ticks = int(round(seconds * rate)) + 1
    t = np.arange(ticks) / rate
    n = config.joints
    phase = np.arange(n)
    q = np.sin(2 * np.pi * 0.5 * t[:, None] + phase) * 0.8
    qd = np.cos(2 * np.pi * 0.5 * t[:, None] + phase) * 2.5
    qdd = -q * (np.pi**2)
    desired = DesiredPath(t=t, q=q, qd=qd, qdd=qdd)
    plan = Plan(0, t, q.copy(), qd.copy(), qdd * 0.05, np.asarray(config.learning.kp, float),
                np.asarray(config.learning.kd, float))
    return plan, desired


def logging_overhead_probe(
    config: RunConfig | None = None,
    seconds: float = 1.0,
    repeats: int = 3,
    *,
    play: Callable[[Record], None] | None = None,
) -> dict[str, Any]:
    """Lateness off/on (interleaved), writer CPU per trial second, throughput, file size.

    ``play`` plays a record in real time (``runtime.bench.suite.loop_player``); by default the real
    loop with a driver that does nothing, so that only the logging path differs.
    """
    config = config or load_config()
    if play is None:
        with loop_player(config, "null") as null_play:
            return logging_overhead_probe(config, seconds, repeats, play=null_play)
    period_ns = round(1e9 / config.loop.rate_hz)
    plan, desired = probe_trial(config, seconds)
    lateness: dict[str, list[np.ndarray]] = {"off": [], "on": []}
    cpu = 0.0
    sizes = []
    with tempfile.TemporaryDirectory() as tmp:
        with RunLogger(Path(tmp), "probe", config, list(config.arm.joints)) as logger:
            trial = 0
            for _ in range(repeats):
                for mode in ("off", "on"):
                    if mode == "on":
                        record = logger.begin_trial(trial, plan, desired, {"probe": "on"})
                        cpu0 = logger.writer_cpu_seconds()
                    else:
                        record = Record.allocate(plan, desired)
                    with realtime_section(config.loop.realtime_priority, config.loop.cpu):
                        play(record)
                    if mode == "on":
                        path = logger.end_trial(record, _summary(record, config, trial))
                        cpu += logger.writer_cpu_seconds() - cpu0
                        sizes.append(path.stat().st_size)
                        trial += 1
                    lateness[mode].append(record.lateness_ns.copy())
            throughput = _throughput(logger, trial, config)
    off = lateness_stats(np.concatenate(lateness["off"]), period_ns)
    on = lateness_stats(np.concatenate(lateness["on"]), period_ns)
    return {
        "trial_seconds": seconds,
        "repeats": repeats,
        "joints": config.joints,
        "rate_hz": config.loop.rate_hz,
        "off": off,
        "on": on,
        "p99_delta_us": on["lateness_p99_us"] - off["lateness_p99_us"],
        # Per trial, so that one disturbed trial (another process on the CPU) is visible as such.
        "trial_p99_us": {mode: [float(np.percentile(x, 99) / 1e3) for x in runs]
                         for mode, runs in lateness.items()},
        "file_bytes_per_trial": float(np.mean(sizes)),
        "file_bytes_per_s": float(np.mean(sizes)) / seconds,
        "writer_cpu_fraction": cpu / (seconds * repeats),
        **throughput,
    }


def _summary(record: Record, config: RunConfig, trial: int) -> TrialSummary:
    """The bench trial's summary, as a run's trial file carries one."""
    return TrialSummary.of(record, run_id="bench", arm=config.arm.name, trial=trial,
                           law=config.learning.law, tolerance=config.learning.tolerance)


def _throughput(logger: RunLogger, trial: int, config: RunConfig, seconds: float = 20.0
                ) -> dict[str, float]:
    """Rows handed over all at once: how fast the writer turns ticks into a finished file."""
    plan, desired = probe_trial(config, seconds)
    record = logger.begin_trial(trial, plan, desired, {"probe": "throughput"})
    record.q[:] = desired.q
    record.qd[:] = desired.qd
    record.tau[:] = desired.qdd
    record.actual_ns[:] = record.scheduled_ns[:] = np.arange(plan.ticks) * 1_000_000
    start = time.perf_counter()
    record.progress[0] = plan.ticks
    logger.end_trial(record, _summary(record, config, trial))
    elapsed = time.perf_counter() - start
    # Messages per tick: every per-tick channel, and /tf on every TF_EVERY-th tick.
    per_tick = len(EVERY_TICK) + (1 / TF_EVERY if logger.robot is not None else 0)
    return {"throughput_ticks_per_s": plan.ticks / elapsed,
            "throughput_messages_per_s": plan.ticks * per_tick / elapsed}


if __name__ == "__main__":
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 1.0
    repeats = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    print(orjson.dumps(logging_overhead_probe(seconds=seconds, repeats=repeats),
                       option=orjson.OPT_INDENT_2).decode())
