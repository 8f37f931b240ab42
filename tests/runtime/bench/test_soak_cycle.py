"""The soak's figures for a cycle of tasks: each task counted in its own trials, the case's the
slowest and the largest of them (``runtime.bench.soak.summarise``)."""

from __future__ import annotations

import math

from runtime.bench.soak import format_soak, summarise


def summary(trial: int, task: str, task_trial: int, worst_deg: float) -> dict:
    return {"trial": trial, "task": task, "task_trial": task_trial,
            "max_error": [math.radians(worst_deg), 0.0], "peak_feedforward": [1.0, 1.0],
            "saturated": False, "plan_source": "learned", "aborted": False}


def test_a_cycle_is_counted_in_each_tasks_own_trials():
    # Two tasks in turn for 16 cycles: "a" under 0.1 deg from its own trial 3 (run trial 6),
    # "b" from its own trial 5 (run trial 11); "b" has one bad trial after its 12th.
    rows = []
    for cycle in range(16):
        rows.append(summary(2 * cycle, "a", cycle, 2.0 if cycle < 3 else 0.05))
        b = 2.0 if cycle < 5 else 0.05
        rows.append(summary(2 * cycle + 1, "b", cycle, 0.3 if cycle == 14 else b))
    result = summarise(rows, [10.0, 10.0])
    assert result["tasks"]["a"]["trials_to_0.1deg"] == 3
    assert result["tasks"]["b"]["trials_to_0.1deg"] == 5
    assert result["trials_to_0.1deg"] == 5 and result["trials"] == 32
    assert math.isclose(result["tasks"]["a"]["worst_after_deg"], 0.05)
    assert math.isclose(result["worst_after_deg"], 0.3)
    text = format_soak([{**result, "case": "cell", "exit_code": 0, "reason": None,
                         "error": None}])
    assert [line.split()[0] for line in text.splitlines()[1:4]] == ["cell", "a", "b"]


def test_a_plain_task_is_counted_as_it_always_was():
    rows = [summary(k, "task", k, 2.0 if k < 4 else 0.05) for k in range(20)]
    result = summarise(rows, [10.0, 10.0])
    assert result["trials_to_0.1deg"] == 4 and "tasks" not in result
    # a run of malc 0.2: no task in its summaries
    old = [{k: v for k, v in row.items() if k not in ("task", "task_trial")} for row in rows]
    assert summarise(old, [10.0, 10.0]) == result
