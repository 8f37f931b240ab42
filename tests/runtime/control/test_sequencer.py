"""The trial sequencer's contract, in-process on the lockstep sim: how a run ends, and what it says.

``Sequencer.run`` is what ``malc run`` exit codes, status states, the trial log's metadata and
``run.json``'s faults come from (runtime/DESIGN.md: exit codes 0, 1, 3, 130; states ``idle``,
``resetting``, ``running``, ``learning``, ``converged``, ``aborted``, ``stopped``). The command
line tests see the same through a subprocess; these see it where a mutation test can too.
"""

from __future__ import annotations

import math
import re

import numpy as np
import orjson
import pytest

from drivers.sim.driver import SimDriver
from runtime.bench.suite import NullDriver, limits_of
from runtime.config import RunConfig, load_config
from runtime.control.hardware import build_driver
from runtime.control.loop import LockstepClock, Loop, RealTimeClock
from runtime.control.sequencer import Sequencer
from runtime.errors import EXIT_INTERRUPTED, EXIT_NOT_CONVERGED, EXIT_OK, EXIT_SAFETY
from runtime.learning import make_learner
from runtime.logs import RunLogger
from runtime.logs.reader import read_trial
from runtime.paths import desired_path
from runtime.trial import Record, TrialSummary

PERIOD_NS = 1_000_000


class StatusRecorder:
    """Stands where ``runtime.status.StatusPublisher`` does; keeps what the sequencer told it."""

    def __init__(self) -> None:
        self.states: list[tuple[str, TrialSummary | None]] = []
        self.fields: list[dict[str, object]] = []  # per message, beside its summary
        self.telemetry: list[str] = []
        self.records: list[Record] = []

    def publish_state(self, state: str, summary: TrialSummary | None = None,
                      **fields: object) -> None:
        self.states.append((state, summary))
        self.fields.append(fields)

    def start_telemetry(self, record: Record) -> None:
        self.telemetry.append("start")
        self.records.append(record)

    def stop_telemetry(self) -> None:
        self.telemetry.append("stop")

    @property
    def names(self) -> list[str]:
        return [state for state, _ in self.states]


def config(**changes: object) -> RunConfig:
    # The horizontal plane: no gravity to settle against, so resets are quick.
    base = load_config("default").replace(**{"arm.plane": "horizontal"})
    return base.replace(**changes) if changes else base


def sequencer(cfg: RunConfig, driver: SimDriver, **kwargs: object) -> Sequencer:
    desired = desired_path(cfg)
    loop = Loop(driver, LockstepClock(start_ns=0), PERIOD_NS,
                hold_gains=(np.asarray(cfg.reset.kp, float), np.asarray(cfg.reset.kd, float)))
    return Sequencer(cfg, driver, make_learner(cfg, desired), desired, loop=loop, run_id="test",
                     on_notice=lambda text: None, **kwargs)


def run(cfg: RunConfig, **kwargs: object):
    status = StatusRecorder()
    trials: list[dict] = []
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, status=status, on_trial=trials.append)
        result = seq.run(seq.learner.first_plan(), **kwargs)
    return result, status, trials


def test_a_run_that_converges_exits_0_after_the_converged_trial():
    # 0.57 deg after the first trial, 0.08 after the second: converged at trial 1.
    result, status, trials = run(config(**{"learning.tolerance_deg": 0.1}))
    assert result.exit_code == EXIT_OK and result.converged and result.reason is None
    assert result.trials == len(result.summaries) == len(trials) >= 2
    assert result.summaries == trials  # every trial reported as it ended
    assert [s.trial for s in trials] == list(range(len(trials)))
    assert [s.converged for s in trials] == [False] * (len(trials) - 1) + [True]
    per_trial = ["resetting", "running", "learning"]
    assert status.names == (
        ["idle"] + per_trial * (len(trials) - 1) + ["resetting", "running", "converged"]
    )
    assert status.states[-1][1] == trials[-1]  # the converged state carries its summary
    learned = [summary for state, summary in status.states if state == "learning"]
    assert learned == trials[:-1]  # and so does every learning state
    assert status.telemetry == ["start", "stop"] * len(trials)  # live samples while running
    # Telemetry reads the trial's own record as the loop fills it.
    assert all(isinstance(r, Record) and r.complete for r in status.records)
    assert [r.plan.trial for r in status.records] == list(range(len(trials)))
    assert {(s.run_id, s.arm, s.law) for s in trials} == {("test", "arm1", "mac")}


def test_the_trial_budget_ends_a_run_that_has_not_converged_with_exit_1():
    cfg = config(**{"learning.tolerance_deg": 1e-6})
    result, status, trials = run(cfg, max_trials=2)
    assert result.exit_code == EXIT_NOT_CONVERGED and not result.converged
    assert result.trials == 2 and len(trials) == 2
    assert result.reason == "trial limit reached" and result.summaries == trials
    assert status.names[-1] == "stopped" and status.states[-1][1] == trials[-1]


def test_the_configured_budget_applies_when_none_is_given():
    cfg = config(**{"learning.tolerance_deg": 1e-6, "learning.max_trials": 3})
    result, status, trials = run(cfg)
    assert result.exit_code == EXIT_NOT_CONVERGED and result.trials == 3
    assert result.summaries == trials and status.states[-1] == ("stopped", trials[-1])


def test_requested_trials_that_all_ran_exit_0_converged_or_not():
    cfg = config(**{"learning.tolerance_deg": 1e-6})
    result, _, _ = run(cfg, max_trials=2, trials_requested=True)
    assert result.exit_code == EXIT_OK and result.trials == 2 and not result.converged


def test_forever_keeps_learning_after_convergence_until_the_requested_trials():
    cfg = config(**{"learning.tolerance_deg": 90.0})  # converged from the first trial on
    result, status, trials = run(cfg, max_trials=3, trials_requested=True, forever=True)
    assert [s.converged for s in trials] == [True, True, True]
    assert result.exit_code == EXIT_OK and result.trials == 3 and result.converged
    assert "converged" not in status.names  # it never stopped there
    # Learning is published for the plans that were played next: after the last requested
    # trial no plan follows, so nothing is learned from it.
    assert status.names.count("learning") == 2


def test_forever_is_not_stopped_by_the_configured_budget():
    cfg = config(**{"learning.tolerance_deg": 90.0, "learning.max_trials": 2})
    played: list[dict] = []

    def stop_after_three(summary: dict) -> None:
        played.append(summary)
        if len(played) == 3:
            seq.stop.set("stopped by test")

    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_trial=stop_after_three)
        result = seq.run(seq.learner.first_plan(), forever=True)
    assert result.trials == 3 and result.exit_code == EXIT_INTERRUPTED


def test_first_trial_numbers_the_trials_of_a_resumed_run():
    cfg = config(**{"learning.tolerance_deg": 1e-6})
    result, _, trials = run(cfg, first_trial=7, max_trials=2)
    assert [s.trial for s in trials] == [7, 8] and result.trials == 2


def test_a_stop_before_the_run_plays_nothing_and_exits_130():
    cfg = config()
    status = StatusRecorder()
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, status=status)
        seq.stop.set("stopped by SIGTERM", 15)
        result = seq.run(seq.learner.first_plan())
    assert result.exit_code == EXIT_INTERRUPTED and result.trials == 0
    assert result.converged is False  # a bool: the final JSON line's "converged"
    assert result.reason == "stopped by SIGTERM" and result.summaries == []
    assert status.names == ["idle", "stopped"]


def test_a_stop_between_trials_ends_the_run_after_the_trial_that_finished():
    cfg = config(**{"learning.tolerance_deg": 1e-6})
    trials: list[dict] = []
    status = StatusRecorder()

    def stop_after_the_first(summary: dict) -> None:
        trials.append(summary)
        seq.stop.set("stopped by SIGINT", 2)

    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, status=status, on_trial=stop_after_the_first)
        result = seq.run(seq.learner.first_plan())
    assert result.exit_code == EXIT_INTERRUPTED and result.trials == 1
    assert result.converged is False
    assert result.summaries == trials and not trials[0].aborted
    assert result.reason == "stopped by SIGINT"
    assert status.names[-1] == "stopped" and status.states[-1][1] == trials[0]


def test_a_trial_that_leaves_its_envelope_ends_the_run_with_exit_3_and_is_logged(tmp_path):
    cfg = config(**{"safety.envelope_deg": 0.5, "arm.plane": "vertical"})
    status = StatusRecorder()
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, status=status, logger=logger)
            result = seq.run(seq.learner.first_plan())
            state = driver.read(seq.state)
        run_json = orjson.loads((logger.run_dir / "run.json").read_bytes())
    assert result.exit_code == EXIT_SAFETY and result.converged is False
    assert result.trials == 1  # no learning, no next trial after an abort
    assert "learning" not in status.names
    summary = result.summaries[0]
    assert summary.aborted and summary.abort_reason == result.reason
    assert "tracking error" in result.reason and "envelope +-0.5 deg" in result.reason
    assert result.reason.split(": ")[1] in cfg.arm.joints  # names the joint
    assert status.names[-1] == "aborted" and status.states[-1][1] == summary
    assert run_json["faults"] == [
        {**run_json["faults"][0], "trial": 0, "phase": "trial", "reason": result.reason}
    ]
    back = read_trial(tmp_path / "run" / "trial-0000.mcap")
    assert back.record.aborted and back.record.abort_reason == result.reason
    assert np.all(np.abs(state.qd) < 0.05)  # braked to rest and held before the log closed


def test_a_failed_reset_exits_3_before_any_trial_and_is_listed_in_run_json(tmp_path):
    cfg = config(**{"arm.plane": "vertical", "arm.limits.torque": [10.0, 18.0],
                    "safety.reset_envelope_deg": 5.0})
    status = StatusRecorder()
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, status=status, logger=logger)
            sent: list[np.ndarray] = []
            write = driver.send
            driver.send = lambda *cmd: (sent.append(cmd[0].copy()), write(*cmd))
            result = seq.run(seq.learner.first_plan(), first_trial=4)
        run_json = orjson.loads((logger.run_dir / "run.json").read_bytes())
    assert result.exit_code == EXIT_SAFETY and result.trials == 0
    assert result.converged is False
    # Braked and held where the arm sagged to (the settle held the start state): the brake's
    # half second of hold after the failure, not just the loop's one hold command.
    away = [q for q in sent if np.abs(q - seq.desired.start).max() > math.radians(4)]
    assert len(away) > 500
    assert result.reason.startswith("trial 4 reset: ")
    # The shoulder cannot hold the vertical arm with 10 N m: it is let go falling, and the run
    # says so after the reset's fault.
    fell = result.reason.split("; ")[-1]
    assert re.fullmatch(r"released NOT at rest after the [\d.]+ s stop \(shoulder [\d.]+ rad/s\)",
                        fell), result.reason
    reset_fault = result.reason.removesuffix(f"; {fell}")
    assert [(f["trial"], f["phase"], f["reason"]) for f in run_json["faults"]] == [
        (4, "reset", reset_fault), (4, "end", fell)
    ]
    assert status.names == ["idle", "resetting", "aborted"]
    assert status.states[-1][1] is None
    assert status.fields[-1] == {"aborted": True, "abort_reason": reset_fault}
    assert not list(tmp_path.glob("run/trial-*"))  # no trial file for a trial never played


def test_every_trial_file_carries_the_learning_configuration(tmp_path):
    cfg = config(**{"learning.tolerance_deg": 1e-6, "learning.filter_hz": 20.0})
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, logger=logger)
            seq.run(seq.learner.first_plan(), max_trials=2)
    lc, model = cfg.learning, cfg.model
    for trial in (0, 1):
        metadata = read_trial(tmp_path / "run" / f"trial-{trial:04d}.mcap").metadata
        # The settle's hold torque at the start, N m per joint: what a carried run starts from.
        hold_bias = orjson.loads(metadata.pop("hold_bias"))
        assert len(hold_bias) == 2 and all(math.isfinite(x) for x in hold_bias)
        assert metadata == {
            "trial": str(trial),
            # A plain [task] is a cycle of one, named "task": each trial is its own task's.
            "task": "task",
            "task_trial": str(trial),
            "law": lc.law,
            "s": repr(lc.s),
            "kp": repr(lc.kp),
            "kd": repr(lc.kd),
            "gamma_p": repr(lc.gamma_p),
            "gamma_d": repr(lc.gamma_d),
            "filter_hz": "20.0",
            "tolerance_rad": repr(math.radians(1e-6)),
            "model": model.kind,
            "model_parameters": repr({"m1": model.m1, "m2": model.m2, "l": model.l}),
            "rate_hz": repr(cfg.loop.rate_hz),
            "run_id": "test",
            # Where the trial's plan came from: the first plan, then the one learned from the
            # trial before.
            "plan_source": "first" if trial == 0 else "learned",
            "plan_from_trial": "None" if trial == 0 else str(trial - 1),
        }


@pytest.mark.parametrize("plane", ["horizontal", "vertical"])
def test_each_trial_starts_settled_at_the_start_state(plane):
    cfg = config(**{"arm.plane": plane, "learning.tolerance_deg": 1e-6})
    starts = []
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver)
        seq.on_trial = lambda summary: None
        plan = seq.learner.first_plan()
        for trial in range(2):
            assert seq.reset() is None
            state = driver.read(seq.state)
            starts.append(state.q.copy())
            assert np.all(np.abs(state.qd) <= cfg.reset.settle_velocity * 2)
            record, _ = seq.play_trial(plan, trial)
            plan = seq.learner.update(record)
    tolerance = math.radians(cfg.reset.settle_deg) * 2
    for q in starts:
        assert np.all(np.abs(q - seq.desired.start) <= tolerance)


def test_the_trim_starts_each_trial_well_inside_the_settle_threshold():
    """Without the trim the settle stops where the start error first crosses its threshold,
    often mid-swing: trials start at about the threshold, which becomes the learned error's
    floor. With it the hold comes to rest and its static error goes into the bias: the start
    is a tenth of the threshold or better, seen at the plant (the simulation's own state)."""
    worst = {}
    for trim in (False, True):
        cfg = config(**{"arm.plane": "vertical", "reset.trim": trim})
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver)
            seq.on_trial = lambda summary: None
            plan, errors = seq.learner.first_plan(), []
            for trial in range(2):
                assert seq.reset() is None
                errors.append(np.abs(driver.arm._q - seq.desired.start).max())
                record, _ = seq.play_trial(plan, trial)
                plan = seq.learner.update(record)
        worst[trim] = math.degrees(max(errors))
    threshold = config().reset.settle_deg
    assert worst[False] > 0.2 * threshold  # deg: the threshold's own size
    assert worst[True] < 0.1 * threshold, worst


class BrokenSensor(NullDriver):
    """A null arm whose velocity reading is NaN on one joint; keeps every command written."""

    def __init__(self, cfg: RunConfig) -> None:
        super().__init__(tuple(cfg.arm.joints), limits_of(cfg), cfg.period)
        self.commands: list[tuple[np.ndarray, ...]] = []

    def _read(self, q, qd, tau) -> None:
        super()._read(q, qd, tau)
        qd[:] = 0.0
        qd[1] = math.nan

    def _write(self, q_ref, qd_ref, kp, kd, tau_ff) -> None:
        self.commands.append(tuple(np.array(x, float) for x in (q_ref, qd_ref, kp, kd, tau_ff)))
        super()._write(q_ref, qd_ref, kp, kd, tau_ff)


def test_no_brake_is_planned_from_a_non_finite_state_only_damping_is_commanded():
    # A brake planned from a NaN velocity would command NaN set-points. The stop is a damped
    # one instead (kp = 0, kd = safety.damping_kd, no set-point speed, no feedforward), and a
    # NaN speed is never seen at rest, so it lasts the whole bound and says why.
    cfg = config(**{"safety.brake_timeout": 0.2, "safety.damping_kd": [4.0, 1.5]})
    with BrokenSensor(cfg) as driver:
        driver.enable()
        brake = sequencer(cfg, driver).brake_and_hold("abort")
    assert len(driver.commands) == brake.ticks == 200
    for q_ref, qd_ref, kp, kd, tau_ff in driver.commands:
        assert np.all(np.isfinite(q_ref))
        assert np.array_equal(qd_ref, [0.0, 0.0]) and np.array_equal(kp, [0.0, 0.0])
        assert np.array_equal(kd, [4.0, 1.5]) and np.array_equal(tau_ff, [0.0, 0.0])
    assert brake.damped and not brake.at_rest
    assert brake.note == "non-finite state: damped stop"
    assert brake.why == "abort" and brake.duration_s == pytest.approx(0.2)


def test_a_stop_during_a_trial_ends_it_there_and_the_run_exits_130():
    cfg = config(**{"learning.tolerance_deg": 1e-6})
    status = StatusRecorder()
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, status=status)
        write = driver.send
        ticks = [0]

        def write_then_stop(*cmd) -> None:
            write(*cmd)
            if status.names[-1] == "running":
                ticks[0] += 1
                if ticks[0] == 300:
                    seq.stop.set("stopped by SIGTERM", 15)

        driver.send = write_then_stop
        result = seq.run(seq.learner.first_plan())
    assert result.exit_code == EXIT_INTERRUPTED and result.converged is False
    assert result.reason == "stopped by SIGTERM"
    (summary,) = result.summaries
    assert summary.aborted is True and summary.ticks == 301
    assert status.names[-2:] == ["running", "stopped"] and status.states[-1][1] == summary


def test_a_settle_that_times_out_says_how_far_the_arm_is_in_degrees():
    # A threshold no arm sagging under gravity meets, and a 60 ms budget: three chunks of hold.
    cfg = config(**{
        "arm.plane": "vertical", "reset.settle_deg": 1e-9, "reset.settle_timeout": 0.06,
    })
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver)
        reason = seq.reset()
        q = driver.read(seq.state).q.copy()
    worst = math.degrees(np.abs(seq.desired.start - q).max())
    assert reason == (
        f"did not settle at the start state within 0.06 s (error {worst:.3g} deg, "
        "threshold 1e-09 deg)"
    )


def test_a_refused_real_time_request_is_noticed_once_and_the_run_goes_on():
    # A CPU that does not exist: the affinity request is refused on any host, so the notice is
    # certain (SCHED_FIFO alone may be granted, to root).
    cfg = config(**{"loop.clock": "realtime", "loop.cpu": 4096, "loop.realtime_priority": 0})
    notices: list[str] = []
    with build_driver(cfg) as driver:
        driver.enable()
        desired = desired_path(cfg)
        # No overrun budget: the subject is the notice, not how often a loaded host overruns.
        loop = Loop(driver, RealTimeClock(), PERIOD_NS, overrun_budget=2**62)
        seq = Sequencer(cfg, driver, make_learner(cfg, desired), desired, loop=loop,
                        run_id="test", on_notice=notices.append)
        assert seq.reset() is None and seq.reset() is None
    assert len(notices) == 1
    assert notices[0].startswith("CPU affinity refused")
    assert notices[0].endswith(": running with normal scheduling")


def test_without_a_notice_callback_notices_go_to_stderr(capsys):
    cfg = config()
    with build_driver(cfg) as driver:
        desired = desired_path(cfg)
        loop = Loop(driver, LockstepClock(start_ns=0), PERIOD_NS)
        seq = Sequencer(cfg, driver, make_learner(cfg, desired), desired, loop=loop,
                        run_id="test")
        seq.on_notice("SCHED_FIFO refused")
    assert capsys.readouterr().err == "malc: SCHED_FIFO refused\n"


def test_a_stop_during_the_reset_ends_the_run_before_the_trial_with_exit_130():
    cfg = config()
    status = StatusRecorder()
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, status=status)
        driver.reset_state(seq.desired.start + np.array([0.5, 0.0]), np.zeros(2))
        write = driver.send
        ticks = [0]

        def write_then_stop(*cmd) -> None:
            write(*cmd)
            ticks[0] += 1
            if ticks[0] == 50:
                seq.stop.set("stopped by SIGINT", 2)

        driver.send = write_then_stop
        result = seq.run(seq.learner.first_plan())
    assert result.exit_code == EXIT_INTERRUPTED and result.converged is False
    assert result.trials == 0 and result.reason == "stopped by SIGINT"
    assert status.names == ["idle", "resetting", "stopped"]


def test_the_logged_command_is_the_command_sent_also_for_a_plan_beyond_the_limit(tmp_path):
    # A plan whose feedforward exceeds the torque limit on part of the trial (a plan the guard
    # would refuse from the learner; played here directly): the file's /malc/command and the
    # record's plan show the clamped command, row for row what the driver was given.
    cfg = config()
    limit = np.asarray(cfg.arm.limits.torque)
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, logger=logger)
            plan = seq.learner.first_plan()
            plan.tau_ff[100:200] = 3.0 * limit
            plan.tau_ff[300:310] = -2.0 * limit
            seq.reset()
            sent: list[np.ndarray] = []
            hook = driver._write
            driver._write = lambda *cmd: (sent.append(cmd[4].copy()), hook(*cmd))
            record, _ = seq.play_trial(plan, 0)
        path = logger.run_dir / "trial-0000.mcap"
        assert path.exists()
    assert record.complete
    logged = read_trial(path).record.plan.tau_ff
    assert np.abs(logged).max(axis=0).tolist() == limit.tolist()
    np.testing.assert_array_equal(logged[100:200], np.broadcast_to(limit, (100, 2)))
    np.testing.assert_array_equal(logged[300:310], np.broadcast_to(-limit, (10, 2)))
    # The trial's rows, as the driver's hook received them (the brake after it comes later).
    np.testing.assert_array_equal(np.array(sent[:record.ticks_done]), logged[:record.ticks_done])
