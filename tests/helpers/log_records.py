"""A trial's plan and desired path, rows filled as the loop would, and its summary."""

from __future__ import annotations

import numpy as np

from runtime.trial import DesiredPath, Plan, Record, TrialSummary

JOINTS = ["shoulder", "elbow"]


def make_path(ticks: int = 1001, seed: int = 0) -> tuple[Plan, DesiredPath]:
    """A desired path and a plan whose floats use every bit (no round decimals to hide behind)."""
    rng = np.random.default_rng(seed)
    t = np.arange(ticks) * 1e-3
    q = np.column_stack([np.sin(3 * t), np.cos(2 * t)]) + rng.normal(0, 1e-3, (ticks, 2))
    desired = DesiredPath(t=t, q=q, qd=rng.normal(size=(ticks, 2)), qdd=rng.normal(size=(ticks, 2)))
    plan = Plan(
        trial=0, t=t, q_ref=q + rng.normal(0, 1e-4, q.shape), qd_ref=rng.normal(size=q.shape),
        tau_ff=rng.normal(0, 5, q.shape), kp=np.array([200.0, 60.0]), kd=np.array([30.0, 10.0]),
    )
    return plan, desired


def fill_rows(record: Record, start: int, stop: int, seed: int = 1, t0_ns: int = 10**18) -> None:
    """What the loop does per tick, vectorised: rows first, then the progress counter."""
    rng = np.random.default_rng(seed)
    rows = slice(start, stop)
    k = stop - start
    record.q[rows] = record.desired.q[rows] + rng.normal(0, 1e-3, (k, 2))
    record.qd[rows] = rng.normal(size=(k, 2))
    record.tau[rows] = rng.normal(0, 3, (k, 2))
    ticks = np.arange(start, stop, dtype=np.int64)
    record.scheduled_ns[rows] = t0_ns + ticks * 1_000_000
    record.lateness_ns[rows] = rng.integers(0, 50_000, k)
    record.actual_ns[rows] = record.scheduled_ns[rows] + record.lateness_ns[rows]
    record.overrun[rows] = rng.random(k) < 0.01
    record.progress[0] = stop


def summary_of(record: Record, trial: int) -> TrialSummary:
    return TrialSummary.of(record, run_id="r", arm="arm1", trial=trial, law="mac",
                           tolerance=0.01)
