"""A cycle of tasks in one run, in-process on the lockstep sim: each task learns from its own
trials only, converges on its own, and the arm moves between tasks only where one ends away from
the next one's start (observed at the simulated arm, not from the record)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from runtime.config import PLAIN_TASK, config_from_dict, load_config
from runtime.control.cycle import Cycle, TaskRun, continues
from runtime.control.loop import LockstepClock, Loop
from runtime.control.preflight import preflight
from runtime.control.sequencer import Sequencer
from runtime.errors import EXIT_NOT_CONVERGED, EXIT_OK

PERIOD_NS = 1_000_000

# The horizontal two-link arm (quick resets), three paths of their own lengths: "out" ends
# where "back" begins, "back" ends at home but "swing" starts away from it (a reset move), and
# "swing" ends where "out" begins.
CELL = """
cycle = ["out", "back", "swing"]

[arm]
plane = "horizontal"

[tasks.out]
kind = "waypoints"
[tasks.out.waypoints]
points = [[0.0, 0.0], [0.8, -0.6]]
velocity = 2.0
acceleration = 8.0
jerk = 80.0

[tasks.back]
kind = "waypoints"
[tasks.back.waypoints]
points = [[0.8, -0.6], [0.4, 0.2], [0.0, 0.0]]
velocity = 2.0
acceleration = 8.0
jerk = 80.0

[tasks.swing]
kind = "waypoints"
[tasks.swing.waypoints]
points = [[0.3, 0.9], [-0.2, 0.4], [0.0, 0.0]]
velocity = 2.0
acceleration = 8.0
jerk = 80.0

[learning]
kp = [400.0, 150.0]
kd = [30.0, 10.0]
tolerance_deg = 0.5
"""


def cell(**changes: object):
    config = config_from_dict(tomllib.loads(CELL), source="cell")
    return config.replace(**changes) if changes else config


class Cell:
    """A cycle's sequencer as ``malc run`` wires it (preflight, one TaskRun per task), with the
    simulated arm's every sensed position kept and the ticks where each trial began and ended."""

    def __init__(self, config) -> None:
        checked = preflight(config)
        self.driver = checked.driver
        self.tasks = [TaskRun(name, task.config, task.desired, task.learner, task.guard)
                      for name, task in checked.tasks.items()]
        for task in self.tasks:
            task.take(task.guard.first())
        self.q: list[np.ndarray] = []
        self.began: list[int] = []
        self.ended: list[int] = []
        self.summaries: list = []
        self.published: list[tuple[str, str | None]] = []  # (state, its summary's task)
        self.telemetry: list[tuple[int, str]] = []  # (trial, task) of each trial's telemetry
        self.config, self.model = config, checked.model

    def run(self, **kwargs: object):
        with self.driver as driver:
            driver.enable()
            read = driver.read_into

            def sensed(q, qd, tau):
                read(q, qd, tau)
                self.q.append(q.copy())

            driver.read_into = sensed  # type: ignore[method-assign]  # the plant's every reading
            loop = Loop(driver, LockstepClock(start_ns=0), PERIOD_NS,
                        hold_gains=(np.asarray(self.config.reset.kp, float),
                                    np.asarray(self.config.reset.kd, float)))
            seq = Sequencer(self.config, driver, loop=loop, run_id="cell", tasks=self.tasks,
                            model=self.model, status=self, on_trial=self._ended,
                            on_notice=lambda text: None)
            return seq.run(**kwargs)

    def _ended(self, summary) -> None:
        self.summaries.append(summary)
        self.ended.append(len(self.q))

    # where the status publisher stands: "running" is said as a trial begins
    def publish_state(self, state, summary=None, **fields) -> None:
        if state == "running":
            self.began.append(len(self.q))
        self.published.append((state, None if summary is None else summary.task))

    def start_telemetry(self, record) -> None:
        self.telemetry.append((record.extra["trial"], record.extra["task"]))

    def stop_telemetry(self) -> None:
        pass


def worst(summary) -> float:
    return max(summary.max_error)


def test_trial_k_plays_the_cycles_task_k_mod_len_and_counts_each_tasks_own_trials():
    cycle = Cycle(["pick", "place", "pick", "return"])
    assert [cycle.task_of(k) for k in range(6)] == ["pick", "place", "pick", "return", "pick",
                                                   "place"]
    # pick's own trials are 0, 2, 4, 6, ...: trial 4 is its third
    assert [cycle.task_trial(k) for k in (0, 2, 4, 6)] == [0, 1, 2, 3]
    assert [cycle.task_trial(k) for k in (1, 5)] == [0, 1]
    assert cycle.next_trial_of(2) == 4 and cycle.next_trial_of(3) == 7
    with pytest.raises(ValueError):
        Cycle([])


def test_a_plain_task_is_a_cycle_of_one_named_task():
    config = load_config("default")
    assert config.cycle_order == [PLAIN_TASK] and config.task_names == [PLAIN_TASK]
    assert config.task_config(PLAIN_TASK) is config
    assert config.to_dict().get("tasks") is None and "cycle" not in config.to_dict()


def test_each_task_learns_from_its_own_trials_only_and_the_budget_is_each_tasks():
    config = cell(**{"learning.tolerance_deg": 1e-6})  # never converges: the budget ends it
    run = Cell(config)
    result = run.run(max_trials=3)
    assert result.exit_code == EXIT_NOT_CONVERGED and result.trials == 9
    summaries = run.summaries
    assert [s.task for s in summaries] == ["out", "back", "swing"] * 3
    assert [s.task_trial for s in summaries] == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    # The status after each trial, and the telemetry during it, name the task.
    learning = [task for state, task in run.published if state == "learning"]
    assert learning == [s.task for s in summaries[:6]]  # the last three are learned no more
    assert run.telemetry == [(s.trial, s.task) for s in summaries]
    # A task's plan is learned from its own last trial, three trials back, not the one before.
    assert [s.plan_source for s in summaries[:3]] == ["first"] * 3
    assert [s.plan_from_trial for s in summaries[3:]] == [0, 1, 2, 3, 4, 5]
    # Each task's own path: its ticks, and its error falls under its own learning.
    ticks = {s.task: s.ticks for s in summaries}
    assert len(set(ticks.values())) == 3
    for name in ("out", "back", "swing"):
        own = [s for s in summaries if s.task == name]
        assert {s.ticks for s in own} == {ticks[name]}
        assert worst(own[-1]) < worst(own[0]) / 3, name


def test_the_run_converges_when_every_task_has_not_at_the_first_task_that_does():
    run = Cell(cell())
    result = run.run()
    assert result.exit_code == EXIT_OK and result.converged
    summaries = run.summaries
    last = {s.task: s for s in summaries}
    assert all(s.converged for s in last.values())
    # At no earlier trial had every task's last trial converged.
    seen: dict[str, bool] = {}
    for s in summaries[:-1]:
        seen[s.task] = s.converged
        assert not (len(seen) == 3 and all(seen.values()))
    assert len(summaries) >= 3


def test_the_arm_moves_between_tasks_only_where_one_ends_away_from_the_next_ones_start():
    config = cell(**{"learning.tolerance_deg": 1e-6})
    run = Cell(config)
    run.run(max_trials=2)
    tasks = {task.name: task for task in run.tasks}
    within = math.radians(config.reset.settle_deg)
    assert continues(tasks["out"], tasks["back"], within)
    assert continues(tasks["swing"], tasks["out"], within)
    assert not continues(tasks["back"], tasks["swing"], within)
    names = [s.task for s in run.summaries]
    for k in range(1, len(names)):
        between = np.array(run.q[run.ended[k - 1]:run.began[k]])
        start = tasks[names[k]].desired.start
        # Every reset ends settled at the next task's start.
        assert np.max(np.abs(between[-1] - start)) < math.radians(2 * config.reset.settle_deg)
        travel = np.max(np.abs(between - between[0]), axis=0)
        if names[k] == "swing":  # from home to its start at [0.3, 0.9]: the reset's move
            assert travel[1] > 0.8, travel
        else:  # where the task before ended: it only settles, within its tracking error
            assert np.max(travel) < math.radians(3), (names[k], travel)


def test_a_cycles_recorded_task_finds_its_file_beside_the_config(tmp_path, monkeypatch):
    from runtime.config import load_config as load
    from runtime.paths import desired_path

    back = desired_path(cell().task_config("back"))
    folder = tmp_path / "cell"
    folder.mkdir()
    rows = ["time,shoulder,elbow"] + [f"{t!r},{q[0]!r},{q[1]!r}" for t, q in
                                      zip(back.t[::4].tolist(), back.q[::4].tolist(), strict=True)]
    (folder / "back.csv").write_text("\n".join(rows) + "\n")
    text = CELL.replace('[tasks.back]\nkind = "waypoints"\n[tasks.back.waypoints]\n'
                        'points = [[0.8, -0.6], [0.4, 0.2], [0.0, 0.0]]',
                        '[tasks.back]\nkind = "recorded"\n[tasks.back.recorded]\n'
                        'file = "back.csv"\ncutoff_hz = 30.0\n[tasks.back.waypoints]')
    (folder / "cell.toml").write_text(text)
    monkeypatch.chdir(tmp_path)  # not the config's folder
    config = load(str(folder / "cell.toml"))
    assert config.tasks["back"].recorded.file == str(folder / "back.csv")
    recorded = desired_path(config.task_config("back"))
    # The demonstrated path is the waypoints' one, smoothed: the same start and end.
    assert np.allclose(recorded.start, back.start, atol=1e-6)
    assert np.allclose(recorded.q[-1], back.q[-1], atol=1e-6)
    # It begins where "out" ends (a micro-radian off, the smoothing's): no reset move before it.
    out, demo = (TaskRun(n, config, desired_path(config.task_config(n)), None, None)  # type: ignore[arg-type]
                 for n in ("out", "back"))
    assert 0 < np.max(np.abs(out.desired.q[-1] - demo.desired.start)) < 1e-5
    assert continues(out, demo, math.radians(config.reset.settle_deg))


def test_a_carried_tasks_settle_starts_from_the_hold_torque_its_earlier_run_had_learned():
    config = cell(**{"arm.plane": "vertical"})  # gravity: a hold torque that matters
    run = Cell(config)
    learned = np.array([3.5, -1.25])
    run.tasks[1].hold_bias = learned  # "back", as --plans-from and --resume set it
    with run.driver as driver:
        loop = Loop(driver, LockstepClock(start_ns=0), PERIOD_NS,
                    hold_gains=(np.asarray(config.reset.kp, float),
                                np.asarray(config.reset.kd, float)))
        seq = Sequencer(config, driver, loop=loop, run_id="cell", tasks=run.tasks,
                        model=run.model, on_notice=lambda text: None)
    settles = {name: task.settle for name, task in seq.tasks.items()}
    np.testing.assert_array_equal(settles["back"].hold_bias, learned)
    assert settles["back"].hold_bias is not learned  # its own copy, to integrate on
    # the others start from the model's holding torque at their own start
    np.testing.assert_array_equal(settles["out"].hold_bias, settles["out"].model_hold)
