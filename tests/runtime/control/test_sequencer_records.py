"""What the sequencer records of a run, in process: its stops' accounts, its learning events, and
the fault a stop request carries.

``runtime/control/sequencer.py``, ``settle.py`` and ``stop.py`` are the specification. A stop's
account (``Brake``) goes to
``run.json``'s ``stops`` and is said in one line when the arm was not released at rest or the stop
was a damped one. A learning event (a fallback to the best plan, a refused plan that stops the run)
is said (but for a stop, which the run's fault path says), kept in ``run.json``'s
``learning_events`` and published with the last trial's summary, once. A stop request that is a
fault (a dead log writer) ends the run with exit 3 and a ``run`` fault in ``run.json``.
The command line tests (tests/runtime/learning/test_learning_runs.py, tests/faults/test_faults.py)
see the same through a subprocess; these see it where a mutation test can.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import orjson
import pytest

from runtime.arm.models import full_model, holding_torque, joint_inertia
from runtime.config import RunConfig, load_config
from runtime.control.hardware import build_driver
from runtime.control.loop import LockstepClock, Loop, RealTimeClock
from runtime.control.sequencer import Sequencer
from runtime.control.settle import SETTLE_CHUNK_S, SETTLE_MARGIN
from runtime.control.stop import REST_WINDOW_S, Brake
from runtime.errors import EXIT_SAFETY
from runtime.learning import make_learner
from runtime.logs import RunLogger
from runtime.paths import desired_path, motion
from runtime.trial import TrialSummary

PERIOD_NS = 1_000_000


class StatusRecorder:
    """Stands where ``runtime.status.StatusPublisher`` does; keeps the states published."""

    def __init__(self) -> None:
        self.states: list[tuple[str, TrialSummary | None]] = []
        self.fields: list[dict[str, object]] = []  # per message, beside its summary

    def publish_state(self, state: str, summary: TrialSummary | None = None,
                      **fields: object) -> None:
        self.states.append((state, summary))
        self.fields.append(fields)

    def start_telemetry(self, record: object) -> None:
        pass

    def stop_telemetry(self) -> None:
        pass


def sequencer(cfg: RunConfig, driver, **kwargs: object) -> Sequencer:
    desired = desired_path(cfg)
    loop = Loop(driver, LockstepClock(start_ns=0), PERIOD_NS,
                hold_gains=(np.asarray(cfg.reset.kp, float), np.asarray(cfg.reset.kd, float)))
    return Sequencer(cfg, driver, make_learner(cfg, desired), desired, loop=loop, run_id="test",
                     **kwargs)


def run_logged(tmp_path, cfg: RunConfig, setup=None, **run_kwargs: object):
    """One run of ``cfg`` on the lockstep sim with a log, a status and a notice list;
    ``setup(sequencer)`` before it starts."""
    notices: list[str] = []
    status = StatusRecorder()
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, logger=logger, status=status,
                            on_notice=notices.append)
            if setup is not None:
                setup(seq)
            result = seq.run(seq.learner.first_plan(), **run_kwargs)
        document = orjson.loads((logger.run_dir / "run.json").read_bytes())
    return result, document, notices, status


# -- a stop's account -----------------------------------------------------------------------


def test_a_brake_at_rest_is_described_in_one_line():
    brake = Brake(why="end of run", ticks=120, duration_s=0.12, speed_before=[0.5, 0.25],
                  speed_released=[0.0012345, 0.004], position_released=[0.1, 0.2], at_rest=True)
    assert brake.describe() == (
        "brake (end of run): released at rest after 0.12 s, fastest joint 0.004 rad/s")


def test_a_damped_stop_not_at_rest_names_the_lost_joints_and_the_note():
    brake = Brake(why="tick 5: motor 2: over-current", ticks=2000, duration_s=2.0,
                  speed_before=[0.5, None], speed_released=[0.31416, None],
                  position_released=[0.1, None], at_rest=False, damped=True,
                  lost_joints=["elbow"], note="elbow lost to the fault")
    assert brake.describe() == (
        "damped stop (tick 5: motor 2: over-current): released NOT at rest after 2.00 s, "
        "fastest joint 0.314 rad/s; lost: elbow (damped); elbow lost to the fault")


def test_a_stop_with_no_joint_known_says_its_speed_is_unknown():
    brake = Brake(why="stop", ticks=10, duration_s=0.01, speed_before=[None, None],
                  speed_released=[None, None], position_released=[None, None], at_rest=False,
                  lost_joints=["shoulder", "elbow"])
    assert brake.describe() == ("brake (stop): released NOT at rest after 0.01 s, fastest joint "
                                "unknown; lost: shoulder, elbow (damped)")


def test_a_stops_record_has_every_field_under_its_name():
    brake = Brake(why="stop", ticks=7, duration_s=0.007, speed_before=[1.0, 2.0],
                  speed_released=[0.01, None], position_released=[0.3, None], at_rest=False,
                  damped=True, lost_joints=["elbow"], note="why not",
                  joints=["shoulder", "elbow"], unmeasured_joints=["elbow"],
                  rest_velocity=[0.02, 0.0244], fault="motor 2 does not answer")
    assert brake.to_dict() == {
        "why": "stop", "ticks": 7, "duration_s": 0.007, "joints": ["shoulder", "elbow"],
        "speed_before": [1.0, 2.0], "speed_released": [0.01, None],
        "position_released": [0.3, None], "at_rest": False, "rest_velocity": [0.02, 0.0244],
        "damped": True, "lost_joints": ["elbow"], "unmeasured_joints": ["elbow"],
        "note": "why not", "fault": "motor 2 does not answer",
    }


def test_a_lost_joint_still_measured_is_named_with_its_speed_at_release():
    # The over-current case of issue 26: the shoulder's controller let it go, its replies still
    # carry its speed; the record names it and says how fast it was let go.
    brake = Brake(why="tick 500: motor 1: over-current", ticks=3050, duration_s=3.05,
                  speed_before=[1.99, 0.4], speed_released=[6.64, 0.01],
                  position_released=[-1.2, 0.3], at_rest=False, lost_joints=["shoulder"],
                  joints=["shoulder", "elbow"], rest_velocity=[0.0244, 0.0244])
    assert brake.describe() == (
        "brake (tick 500: motor 1: over-current): released NOT at rest after 3.05 s, fastest "
        "joint shoulder 6.64 rad/s; lost: shoulder (measured, damped)")
    assert brake.release_problem() == (
        "released NOT at rest after the 3.05 s stop (shoulder 6.64 rad/s)")


def test_a_joint_no_longer_measured_is_released_with_its_speed_unknown():
    brake = Brake(why="watchdog", ticks=3000, duration_s=3.0, speed_before=[1.0, None],
                  speed_released=[0.001, None], position_released=[0.2, None], at_rest=False,
                  lost_joints=["elbow"], joints=["shoulder", "elbow"],
                  unmeasured_joints=["elbow"], rest_velocity=[0.02, 0.02])
    assert brake.describe().endswith("fastest joint shoulder 0.001 rad/s; lost: elbow (not "
                                     "measured, damped)")
    assert brake.release_problem() == (
        "released NOT at rest after the 3.00 s stop (elbow not measured)")
    at_rest = dataclasses.replace(brake, at_rest=True, lost_joints=[], unmeasured_joints=[],
                                  speed_released=[0.001, 0.002])
    assert at_rest.release_problem() is None


# -- learning events ----------------------------------------------------------------------------
# The default arm holds gravity with about 3 degrees of set-point offset: a drift bound of one
# degree makes trial 1's learned plan a divergence (tests/runtime/learning/test_learning_runs.py).


def test_a_refused_plan_that_stops_the_run_is_recorded_published_and_not_said_twice(tmp_path):
    cfg = load_config("default").replace(**{
        "learning.max_drift_deg": 1.0, "learning.on_divergence": "stop"})
    result, document, notices, status = run_logged(tmp_path, cfg)
    assert result.exit_code == EXIT_SAFETY and result.trials == 1
    assert result.reason.startswith("learning diverged: the plan for trial 1 has ")
    (event,) = document["learning_events"]
    assert (event["trial"], event["event"], event["plan_from_trial"]) == (1, "stop", 0)
    assert event["reason"] == result.reason
    assert event["violation"]["what"] == "reference distance from the desired path"
    assert event["violation"]["high"] == 1.0 and event["violation"]["unit"] == "deg"
    # A stop is said by the run's own fault path, not as a learning notice.
    assert not any(text.startswith("trial 1: stop") for text in notices)
    assert {"trial": 1, "phase": "learning", "reason": result.reason}.items() <= {
        **document["faults"][-1]}.items()
    # Published once, with the event beside the summary: the next message has the summary only.
    names = [state for state, _ in status.states]
    k = names.index("learning")
    assert names[k + 1] == "learning" and status.states[k + 1][1].trial == 0
    with_event, after = status.fields[k + 1], status.fields[k + 2]
    assert with_event["learning_event"] == {key: event[key] for key in event if key != "time"}
    assert "learning_event" not in after
    assert status.states[-1] == ("aborted", result.summaries[-1])
    assert status.fields[-1] == {"aborted": True, "abort_reason": result.reason}
    assert result.converged is False and len(result.summaries) == 1


def test_a_fallback_to_the_best_plan_is_said_recorded_and_published(tmp_path):
    cfg = load_config("default").replace(**{"learning.max_drift_deg": 1.0})  # fallback
    result, document, notices, status = run_logged(
        tmp_path, cfg, max_trials=3, trials_requested=True, forever=True)
    assert result.trials == 3
    events = document["learning_events"]
    assert [(e["event"], e["trial"], e["plan_from_trial"]) for e in events] == [
        ("fallback", 1, 0), ("fallback", 2, 0)]
    fallbacks = [text for text in notices if ": fallback: " in text]
    assert fallbacks == [f"trial {e['trial']}: fallback: {e['reason']}" for e in events]
    assert events[0]["reason"].endswith("; trial 1 plays trial 0's plan instead "
                                        "(refused 1 of 3)")
    published = [fields["learning_event"] for (state, _), fields in
                 zip(status.states, status.fields, strict=True)
                 if state == "learning" and "learning_event" in fields]
    assert [p["trial"] for p in published] == [1, 2]


# -- a stop request that is a fault ------------------------------------------------------------


@pytest.mark.parametrize(("reason", "recorded"), [("log writer died", "log writer died"),
                                                ("", "fault")])
def test_a_fault_on_the_stop_flag_between_trials_exits_3_with_a_run_fault(
        tmp_path, reason, recorded):
    # A fault without words is still recorded, as "fault".
    cfg = load_config("default").replace(**{
        "arm.plane": "horizontal", "learning.tolerance_deg": 1e-6})

    def fault_after_the_trial(seq: Sequencer) -> None:
        seq.on_trial = lambda summary: seq.stop.set(reason, fault=True)

    result, document, notices, status = run_logged(tmp_path, cfg, fault_after_the_trial)
    assert result.exit_code == EXIT_SAFETY and result.converged is False
    assert result.reason == reason and result.trials == 1 and len(result.summaries) == 1
    run_faults = [f for f in document["faults"] if f["phase"] == "run"]
    assert [(f["trial"], f["reason"]) for f in run_faults] == [(0, recorded)]
    assert status.states[-1] == ("aborted", result.summaries[-1])


# -- before the first trial ---------------------------------------------------------------------


def test_a_trial_played_on_its_own_says_its_plan_is_the_learners_first():
    cfg = load_config("default")
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_notice=lambda text: None)
        assert seq.reset() is None
        _, summary = seq.play_trial(seq.learner.first_plan(), 0)
    assert (summary.plan_source, summary.plan_from_trial) == ("first", None)


def test_a_stop_before_the_first_trial_records_its_end_of_run_stop_for_trial_0(tmp_path):
    cfg = load_config("default")
    result, document, _, _ = run_logged(
        tmp_path, cfg, lambda seq: seq.stop.set("stopped by SIGINT", 2))
    assert result.trials == 0
    assert [(s["trial"], s["phase"]) for s in document["stops"]] == [(0, "end")]


# -- the settle's judgement -------------------------------------------------------------------


@pytest.mark.parametrize("trim", [False, True])
def test_the_settle_ends_at_the_first_chunk_whose_last_quarter_is_at_the_start_and_still(trim):
    # After the reset move, the settle holds in 20 ms chunks and judges each by the mean of
    # its last quarter (its first ticks carry what the chunk before left moving): the first
    # chunk whose last quarter is within settle_deg of the start and under settle_velocity
    # ends it, and no chunk before it passed. With the trim, that first chunk starts the wait
    # for rest, the trim and the wait after it (two waits of trim_chunks), and the first chunk
    # that passes after them ends it.
    cfg = load_config("default").replace(**{"arm.plane": "horizontal", "reset.trim": trim})
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_notice=lambda text: None)
        start = seq.desired.start
        driver.reset_state(start + 0.3, np.zeros(2))
        _, q_move, _, _ = motion.move_to(
            start + 0.3, np.zeros(2), start, np.asarray(cfg.reset.velocity),
            np.asarray(cfg.reset.acceleration), np.asarray(cfg.reset.jerk), cfg.loop.rate_hz)
        states: list[tuple[np.ndarray, np.ndarray]] = []
        read = driver._read

        def reading(q, qd, tau) -> None:
            read(q, qd, tau)
            states.append((q.copy(), qd.copy()))

        driver._read = reading
        assert seq.reset() is None
    chunk = round(SETTLE_CHUNK_S * cfg.loop.rate_hz)
    settle = states[1 + q_move.shape[0]:]  # after the reading the move starts from, and the move
    assert chunk == 20 and len(settle) % chunk == 0 and len(settle) > 2 * chunk
    tolerance = math.radians(cfg.reset.settle_deg)

    def settled(k: int) -> bool:
        tail = settle[k + chunk - chunk // 4: k + chunk]
        error = start - np.mean([q for q, _ in tail], axis=0)
        speed = np.abs(np.mean([qd for _, qd in tail], axis=0))
        return bool(np.all(np.abs(error) <= tolerance)
                    and np.all(speed <= cfg.reset.settle_velocity))

    verdicts = [settled(k) for k in range(0, len(settle), chunk)]
    assert verdicts[-1]
    if not trim:
        assert not any(verdicts[:-1])
        return
    first = verdicts.index(True)
    judged = first + 1 + 2 * seq.settle.trim_chunks  # the chunks after the waits
    assert len(verdicts) > judged and not any(verdicts[judged:-1])


def test_a_settle_that_times_out_away_from_zero_says_how_far_from_the_start_it_is():
    # A start away from 0 (the Cartesian iiwa's), a threshold nothing meets, 60 ms: the reason
    # gives the largest joint distance from the start, in degrees.
    cfg = load_config("iiwa-circle").replace(**{
        "reset.settle_deg": 1e-9, "reset.settle_timeout": 0.06})
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_notice=lambda text: None)
        reason = seq.reset()
        q = driver.read(seq.state).q.copy()
    start = seq.desired.start
    assert np.abs(start).max() > 1.0
    worst = math.degrees(np.abs(start - q).max())
    assert reason == (f"did not settle at the start state within 0.06 s (error {worst:.3g} deg, "
                      "threshold 1e-09 deg)")


# -- the settle's integrator gain --------------------------------------------------------------


def test_the_settle_gain_is_an_eighth_of_the_hold_stability_bound_per_chunk():
    cfg = load_config("default")
    with build_driver(cfg) as driver:
        seq = sequencer(cfg, driver, on_notice=lambda text: None)
        inertia = joint_inertia(seq.model, seq.desired.start)
    kd = np.asarray(cfg.reset.kd, float)
    expected = kd * SETTLE_CHUNK_S / (SETTLE_MARGIN * inertia)
    assert np.all(expected < 1.0)  # the default arm is well under the cap
    np.testing.assert_allclose(seq.settle.gain, expected, rtol=1e-12)


def test_the_settle_gain_is_capped_at_one_for_a_light_arm():
    # Light links: kd T / (8 I) above 1 on both joints; more than one would overcorrect.
    cfg = load_config("default").replace(**{"model.m1": 1e-4, "model.m2": 1e-4})
    with build_driver(cfg) as driver:
        seq = sequencer(cfg, driver, on_notice=lambda text: None)
        inertia = joint_inertia(seq.model, seq.desired.start)
    kd = np.asarray(cfg.reset.kd, float)
    assert np.all(kd * SETTLE_CHUNK_S / (SETTLE_MARGIN * inertia) > 1.0)
    assert seq.settle.gain.tolist() == [1.0, 1.0]


def test_the_monitors_use_the_configured_envelopes_and_torque_margin():
    cfg = load_config("default").replace(**{
        "safety.envelope_deg": 7.0, "safety.reset_envelope_deg": 25.0,
        "safety.torque_margin": 1.5})
    with build_driver(cfg) as driver:
        seq = sequencer(cfg, driver, on_notice=lambda text: None)
    torque = np.asarray(cfg.arm.limits.torque, float)
    assert seq.safety.envelope == pytest.approx(math.radians(7.0))
    assert seq.reset_safety.envelope == pytest.approx(math.radians(25.0))
    for monitor in (seq.safety, seq.reset_safety):
        np.testing.assert_allclose(monitor.tau_max, torque * 1.5 * 1.001)
        assert monitor.names == tuple(cfg.arm.joints)


def test_a_fault_or_stop_that_run_json_cannot_take_is_said_instead(tmp_path):
    # A settle no arm meets (a millionth of a degree in 20 ms) fails the first reset; run.json
    # is gone from the run folder by then: the fault is said, with why and the fault's reason.
    cfg = load_config("default").replace(**{
        "reset.settle_deg": 1e-6, "reset.settle_timeout": 0.02})
    notices: list[str] = []
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, logger=logger, on_notice=notices.append)
            (logger.run_dir / "run.json").unlink()
            result = seq.run(seq.learner.first_plan())
    assert result.exit_code == EXIT_SAFETY and result.reason.startswith("trial 0 reset: ")
    said = [text for text in notices if "cannot record the fault" in text]
    assert len(said) == 1 and said[0].endswith(": " + result.reason)
    assert said[0].startswith(str(logger.run_dir / "run.json"))
    # And the stops after it (the reset's, the end of run's), each said once, with what was not
    # recorded (how the arm was released), never an empty detail.
    stops = [text for text in notices if "cannot record the stop" in text]
    assert len(stops) == 2
    assert all(": brake (" in text and "released" in text for text in stops), stops


# -- the stop: where it holds, what it feeds forward, what it says -----------------------------


def recorded_brake(cfg: RunConfig, q0, qd0, bias_offset=(0.0, 0.0), refuse_at: int = 0,
                   setup=None, escalate_at: int = 0):
    """A brake_and_hold from ``(q0, qd0)`` on the sim arm, with the settle's integrator having
    found ``bias_offset`` at the start state (and ``setup(sequencer)`` before it; a driver
    that refuses the ``refuse_at``-th command, from 1; signals up to the third as the
    ``escalate_at``-th is sent); every command sent and the stop's record."""
    from runtime.errors import DriverFault

    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_notice=lambda text: None)
        seq.settle.hold_bias = (holding_torque(seq.model, seq.desired.start)
                                + np.asarray(bias_offset))
        driver.reset_state(np.asarray(q0, float), np.asarray(qd0, float))
        sent: list[tuple[np.ndarray, ...]] = []
        hook = driver._write

        def write(*cmd) -> None:
            if len(sent) + 1 == refuse_at:
                raise DriverFault("sim: motor gone")
            sent.append(tuple(np.array(x) for x in cmd))
            if len(sent) == escalate_at:
                while not seq.stop.escalation:
                    seq.stop.set("stopped by SIGINT", 2)
            hook(*cmd)

        driver._write = write
        if setup is not None:
            setup(seq)
        brake = seq.brake_and_hold("test")
    return sent, brake


def test_the_stop_holds_where_the_jerk_limited_brake_ends():
    cfg = load_config("default")
    q0, qd0 = np.array([0.3, -0.2]), np.array([0.8, -0.6])
    _, q_brake, _, _ = motion.brake(q0, qd0, np.asarray(cfg.safety.brake_acceleration),
                                    np.asarray(cfg.safety.brake_jerk), cfg.loop.rate_hz)
    sent, brake = recorded_brake(cfg, q0, qd0)
    assert brake.at_rest and not brake.damped and brake.note is None
    n = q_brake.shape[0]
    np.testing.assert_array_equal(np.array([c[0] for c in sent[:n]]), q_brake)
    # Every hold command after the brake: its last sample, at rest, held in whole rest windows
    # (REST_WINDOW_S: the arm must stay under the rest speed for all of one to be let go).
    holds = sent[n:]
    assert holds and all(np.array_equal(c[0], q_brake[-1]) for c in holds)
    assert all(np.array_equal(c[1], np.zeros(2)) for c in holds)
    window = round(REST_WINDOW_S * cfg.loop.rate_hz)
    assert window == 50 and len(holds) % window == 0 and brake.ticks == n + len(holds)
    # let go at the first window at rest, long before the bound
    assert len(holds) < cfg.safety.brake_timeout * cfg.loop.rate_hz / 4
    # the account: how fast it went at the start, where and how slowly it was let go
    assert brake.why == "test" and brake.lost_joints == []
    assert brake.duration_s == brake.ticks / cfg.loop.rate_hz
    assert brake.speed_before == pytest.approx(np.abs(qd0).tolist(), abs=1e-9)
    assert 0.0 <= min(brake.speed_released) <= max(brake.speed_released) <= cfg.safety.rest_velocity
    assert brake.position_released == pytest.approx(q_brake[-1].tolist(), abs=0.02)


def test_a_stop_is_called_stop_unless_said_otherwise():
    cfg = load_config("default")
    with build_driver(cfg) as driver:
        driver.enable()
        assert sequencer(cfg, driver, on_notice=lambda text: None).brake_and_hold().why == "stop"


def three_signals(seq: Sequencer) -> None:
    while not seq.stop.escalation:
        seq.stop.set("stopped by SIGINT", 2)


def test_an_escalated_stop_request_damps_at_once_without_the_brake():
    # Three signals: no ruckig brake, no stiffness; damping, from the first command, until the
    # arm is slower than HOLD_BELOW; then it is held where the damping left it.
    from runtime.control.stop import HOLD_BELOW

    cfg = load_config("default").replace(**{"arm.plane": "horizontal"})
    sent, brake = recorded_brake(cfg, [0.3, -0.2], [0.8, -0.6], setup=three_signals)
    assert brake.damped and sent
    soft = [k for k, c in enumerate(sent) if np.array_equal(c[2], np.zeros(2))]
    assert soft == list(range(len(soft))) and len(soft) % 50 == 0 and soft  # kp = 0 first
    kd = np.asarray(cfg.safety.damping_kd)
    assert all(np.array_equal(sent[k][3], kd) for k in soft)
    # No gravity in the horizontal plane: nothing to feed forward in the first chunk; later
    # ones add what the drift shows missing (against the motion).
    assert all(np.allclose(sent[k][4], 0.0, atol=1e-9) for k in range(50))
    held = sent[len(soft):]
    assert held and all(np.array_equal(c[2], cfg.reset.kp) for c in held)
    assert all(np.array_equal(c[0], held[0][0]) for c in held)  # where the damping left it
    # let go at the first 50 ms window at rest, before the bound
    assert brake.at_rest and len(sent) % 50 == 0
    assert len(sent) < cfg.safety.brake_timeout * cfg.loop.rate_hz / 2
    assert max(brake.speed_released) < HOLD_BELOW


def test_a_third_signal_holds_the_vertical_arms_weight_as_it_damps():
    # The vertical default arm, moving at the top of the path: the damped stop feeds forward
    # the torque that holds it where it is (the model's gravity there), so the arm slows under
    # the damping and never speeds up (a damped stop without it fell at 2.7 rad/s).
    cfg = load_config("default")
    q0, qd0 = np.array([0.37, 0.39]), np.array([1.26, 1.31])
    speeds: list[float] = []

    def watch(seq: Sequencer) -> None:
        three_signals(seq)
        step = seq.driver.arm.step

        def stepped(*cmd) -> None:
            step(*cmd)
            speeds.append(float(np.abs(seq.driver.arm._qd).max()))

        seq.driver.arm.step = stepped

    sent, brake = recorded_brake(cfg, q0, qd0, setup=watch)
    assert brake.damped and brake.at_rest
    assert max(speeds) <= float(np.abs(qd0).max()) + 1e-9
    damped = [c for c in sent if np.array_equal(c[2], np.zeros(2))]
    assert damped and all(np.all(np.abs(c[4]) > 0) for c in damped)  # the weight fed forward


def test_a_driver_that_refuses_the_damped_stop_ends_it_not_at_rest():
    cfg = load_config("default")
    sent, brake = recorded_brake(cfg, [0.3, -0.2], [0.8, -0.6], refuse_at=5,
                                 setup=three_signals)
    assert len(sent) == 4 and brake.ticks == 4 and brake.damped and not brake.at_rest
    assert brake.note == "the driver refused the damped stop: tick 4: sim: motor gone"


@pytest.mark.parametrize("qd0", [(0.8, -0.6), (0.0, 0.0)])
def test_a_driver_that_refuses_the_first_hold_command_leaves_the_arm_not_at_rest(qd0):
    # The brake's commands go out; the first of the hold is refused: the hold played no tick,
    # so nothing says the arm is at rest, even when it was still (qd0 = 0) and the tick's
    # reading before the refusal shows it at rest.
    cfg = load_config("default").replace(**{"arm.plane": "horizontal"})
    q0, qd0 = np.array([0.3, -0.2]), np.array(qd0)
    _, q_brake, _, _ = motion.brake(q0, qd0, np.asarray(cfg.safety.brake_acceleration),
                                    np.asarray(cfg.safety.brake_jerk), cfg.loop.rate_hz)
    sent, brake = recorded_brake(cfg, q0, qd0, refuse_at=q_brake.shape[0] + 1)
    assert len(sent) == q_brake.shape[0]
    assert not brake.at_rest and not brake.damped
    assert brake.note == "the driver refused the hold: tick 0: sim: motor gone"


@pytest.mark.parametrize("during", ["brake", "hold"])
def test_escalation_during_the_stop_cuts_it_short_and_damps(during):
    # A stop (one signal) brakes and holds; the third signal as the 10th command of the brake
    # (or of the hold) goes out ends it at the next tick (the loop's own hold in the tick it
    # stops, tests/runtime/control/test_loop_endings.py), and damping (kp = 0) follows at once.
    cfg = load_config("default")
    q0, qd0 = np.array([0.3, -0.2]), np.array([0.8, -0.6])
    _, q_brake, _, _ = motion.brake(q0, qd0, np.asarray(cfg.safety.brake_acceleration),
                                    np.asarray(cfg.safety.brake_jerk), cfg.loop.rate_hz)
    at = 10 if during == "brake" else q_brake.shape[0] + 10

    def one_signal(seq: Sequencer) -> None:
        seq.stop.set("stopped by SIGINT", 2)

    sent, brake = recorded_brake(cfg, q0, qd0, setup=one_signal, escalate_at=at)
    assert brake.damped
    # The stiff brake or hold up to the tick that stopped it, then damping (kp = 0) for at least
    # a chunk, until the arm is slow enough to be held where it is.
    assert all(np.any(c[2] != 0.0) for c in sent[:at + 1])
    assert all(np.array_equal(c[2], np.zeros(2)) for c in sent[at + 1:at + 51])
    assert len(sent) > at + 51
    assert np.array_equal(sent[at][1], np.zeros(2))  # the loop's hold: no velocity to follow


@pytest.mark.parametrize("damped", [False, True])
@pytest.mark.parametrize(("bound", "held"), [(0.100, 100), (0.101, 150)])
def test_a_hold_that_never_finds_rest_lasts_the_bound_in_whole_windows_then_releases(
        bound, held, damped):
    # A rest speed nothing reaches: 50 ms windows while the time held is under the bound
    # (100 ms: two; 101 ms: a third, started at 100 ms), then the release, said; the same for
    # the hold after the brake and for a damped stop (no brake).
    cfg = load_config("default").replace(**{
        "safety.rest_velocity": 1e-12, "safety.brake_timeout": bound})
    q0, qd0 = np.array([0.3, -0.2]), np.array([0.8, -0.6])
    _, q_brake, _, _ = motion.brake(q0, qd0, np.asarray(cfg.safety.brake_acceleration),
                                    np.asarray(cfg.safety.brake_jerk), cfg.loop.rate_hz)
    sent, brake = recorded_brake(cfg, q0, qd0, setup=three_signals if damped else None)
    assert len(sent) == (0 if damped else q_brake.shape[0]) + held == brake.ticks
    assert not brake.at_rest and brake.damped == damped
    assert brake.note == f"not at rest after the {bound:g} s hold: released at the bound"


def test_a_driver_that_refuses_the_brake_leaves_the_arm_not_at_rest():
    cfg = load_config("default")
    sent, brake = recorded_brake(cfg, [0.3, -0.2], [0.8, -0.6], refuse_at=5)
    assert len(sent) == 4 and brake.ticks == 4
    assert not brake.at_rest and not brake.damped
    assert brake.note == "the driver refused the brake: tick 4: sim: motor gone"


def test_a_stops_refused_real_time_request_is_noticed():
    # The stop asks for real time too (a CPU that does not exist: refused on any host).
    cfg = load_config("default").replace(**{
        "loop.clock": "realtime", "loop.cpu": 4096, "loop.realtime_priority": 0})
    notices: list[str] = []
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_notice=notices.append)
        seq.loop = Loop(driver, RealTimeClock(), PERIOD_NS, overrun_budget=2**62)
        seq.brake_and_hold()
    assert len(notices) == 1 and notices[0].startswith("CPU affinity refused")


def test_the_stop_feeds_forward_the_models_hold_there_plus_what_the_settle_found():
    cfg = load_config("default")
    q0, qd0 = np.array([0.4, 0.3]), np.array([0.2, 0.1])
    found = np.array([0.7, -0.3])  # what the settle's integrator added at the start state
    sent, _ = recorded_brake(cfg, q0, qd0, found)
    expected = holding_torque(full_model(cfg), q0) + found
    assert np.all(np.abs(expected) < np.asarray(cfg.arm.limits.torque))
    for command in sent:
        np.testing.assert_allclose(command[4], expected, rtol=0, atol=1e-12)


def test_the_stops_feedforward_is_clamped_to_the_torque_limit_each_way():
    cfg = load_config("default").replace(**{"arm.limits.torque": [5.0, 5.0]})
    found = np.array([-40.0, 40.0])  # drives the hold torque past the limit each way
    sent, _ = recorded_brake(cfg, [0.1, 0.1], [0.0, 0.0], found)
    assert all(np.array_equal(c[4], [-5.0, 5.0]) for c in sent)


def test_a_run_records_its_end_of_run_stop_and_says_nothing_of_a_release_at_rest(tmp_path):
    cfg = load_config("default").replace(**{"arm.plane": "horizontal"})
    result, document, notices, _ = run_logged(tmp_path, cfg)
    assert result.converged
    (stop,) = document["stops"]
    assert (stop["trial"], stop["phase"], stop["at_rest"], stop["damped"]) == (
        result.trials - 1, "end", True, False)
    assert stop["why"] == "end of run" and stop["ticks"] > 0
    assert not any("brake" in text or "released" in text for text in notices)


def test_a_release_not_at_rest_is_said_at_once_and_recorded(tmp_path):
    # A trial that leaves a tiny envelope while it moves, and a hold bound of 10 ms: its stop
    # cannot end at rest. Said at once (the end of run's stop, at rest by then, is not).
    cfg = load_config("default").replace(**{
        "safety.envelope_deg": 0.05, "safety.brake_timeout": 0.01})
    result, document, notices, _ = run_logged(tmp_path, cfg)
    assert result.exit_code == EXIT_SAFETY and "tracking error" in result.reason
    trial_stop, end_stop = document["stops"]
    assert (trial_stop["trial"], trial_stop["phase"]) == (0, "trial")
    assert not trial_stop["at_rest"] and not trial_stop["damped"]
    assert trial_stop["why"] == result.reason
    brake = Brake(**{k: v for k, v in trial_stop.items() if k not in ("time", "trial", "phase")})
    assert brake.describe() in notices
    assert brake.describe().startswith(f"brake ({result.reason}): released NOT at rest")
    assert end_stop["phase"] == "end"


def test_a_failed_reset_is_braked_and_its_stop_recorded_as_the_resets(tmp_path):
    cfg = load_config("default").replace(**{
        "reset.settle_deg": 1e-6, "reset.settle_timeout": 0.02})
    result, document, _, status = run_logged(tmp_path, cfg)
    assert result.exit_code == EXIT_SAFETY and result.trials == 0
    reset_stop, end_stop = document["stops"]
    assert (reset_stop["trial"], reset_stop["phase"]) == (0, "reset")
    assert result.reason == f"trial 0 reset: {reset_stop['why']}"
    assert reset_stop["why"].startswith("did not settle at the start state within 0.02 s")
    assert end_stop["phase"] == "end"
    assert [f["phase"] for f in document["faults"]] == ["reset"]
    assert status.states[-1] == ("aborted", None)
    assert status.fields[-1] == {"aborted": True, "abort_reason": result.reason}


def test_each_trials_can_frames_go_to_its_own_file_from_its_reset_on(tmp_path):
    can_lib = pytest.importorskip("can")
    from drivers.can.framelog import FrameLog

    cfg = load_config("can-emulated").replace(**{
        "driver.mit_can.channel": f"test-seqrec-{tmp_path.name}"})
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        driver = build_driver(cfg)
        frames = FrameLog(cfg.driver.settings.channel)
        driver.frame_log = frames
        with driver:
            driver.enable()
            logger.record_frames(frames, 0, ".log")
            seq = sequencer(cfg, driver, logger=logger, on_notice=lambda text: None)
            result = seq.run(seq.learner.first_plan(), max_trials=2, trials_requested=True)
        frames.close()
        run_dir = logger.run_dir
    assert result.trials == 2
    names = sorted(p.name for p in run_dir.glob("trial-*.can.log"))
    assert names == ["trial-0000.can.log", "trial-0001.can.log"]
    # Trial 1's file starts with its reset: commands to the motors, not the enable sequence.
    second = list(can_lib.LogReader(run_dir / "trial-0001.can.log"))
    assert len(second) > 2 * 1000
    enter = bytes.fromhex("FFFFFFFFFFFFFFFC")
    assert not any(bytes(m.data) == enter for m in second if not m.is_rx)


def test_a_stop_as_the_reset_ends_is_braked_and_recorded_as_stopped(tmp_path):
    # The signal comes after the settle's last check of the flag: the reset itself succeeded.
    cfg = load_config("default").replace(**{"arm.plane": "horizontal"})
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, logger=logger, on_notice=lambda text: None)
            reset = seq.reset

            def reset_then_signal() -> str | None:
                failure = reset()
                seq.stop.set("stopped by SIGINT", 2)
                return failure

            seq.reset = reset_then_signal
            result = seq.run(seq.learner.first_plan())
        document = orjson.loads((logger.run_dir / "run.json").read_bytes())
    assert result.reason == "stopped by SIGINT" and result.trials == 0
    reset_stop, end_stop = document["stops"]
    assert (reset_stop["trial"], reset_stop["phase"], reset_stop["why"]) == (0, "reset", "stopped")
    assert (end_stop["phase"], end_stop["why"]) == ("end", "end of run: stopped by SIGINT")


def test_a_fault_in_the_converged_trials_log_ends_the_run_as_a_fault_not_converged(tmp_path):
    # The log writer dies as the converging trial is written: the run stops through the fault
    # path (exit 3), not as converged.
    cfg = load_config("default").replace(**{"arm.plane": "horizontal"})
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_notice=lambda text: None)

        def on_trial(summary: dict) -> None:
            if summary.converged:
                seq.stop.set("log writer died", fault=True)

        seq.on_trial = on_trial
        result = seq.run(seq.learner.first_plan())
    assert result.summaries[-1].converged is True
    assert result.exit_code == EXIT_SAFETY and result.converged is False
    assert result.reason == "log writer died"


class TelemetryRecorder(StatusRecorder):
    """Also keeps each trial's record as the status telemetry is handed it."""

    def __init__(self) -> None:
        super().__init__()
        self.records: list = []

    def start_telemetry(self, record: object) -> None:
        self.records.append(record)


def test_a_trials_summary_carries_its_plans_peaks_and_drift_and_the_error_trend():
    # Trial 0 complete; trial 1 stopped by a signal at its 300th tick (not complete: no trend).
    cfg = load_config("default").replace(**{"learning.tolerance_deg": 1e-6})
    status = TelemetryRecorder()
    summaries: list[dict] = []
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, status=status, on_trial=summaries.append,
                        on_notice=lambda text: None)
        send, ticks = driver.send, [0]

        def send_then_stop(*cmd) -> None:
            send(*cmd)
            if len(status.records) == 2 and status.states[-1][0] == "running":
                ticks[0] += 1
                if ticks[0] == 300:
                    seq.stop.set("stopped by SIGTERM", 15)

        driver.send = send_then_stop
        seq.run(seq.learner.first_plan())
    assert len(summaries) == 2 and summaries[1].aborted
    for summary, record in zip(summaries, status.records, strict=True):
        plan = record.plan
        assert summary.peak_feedforward == np.abs(plan.tau_ff).max(axis=0).tolist()
        drift = np.abs(plan.q_ref - seq.desired.q).max(axis=0).tolist()
        assert summary.reference_drift == drift and len(drift) == 2
    assert summaries[0].error_ratio == 1.0  # the first trial is the best so far
    assert summaries[1].error_ratio is None
    assert max(summaries[1].reference_drift) > 0  # trial 1 plays a learned plan


def test_an_end_of_run_brake_that_fails_is_said_and_the_runs_result_kept():
    cfg = load_config("default").replace(**{"arm.plane": "horizontal"})
    notices: list[str] = []
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_notice=notices.append)

        def sensor_gone(state):
            raise RuntimeError("sensor gone")

        seq.on_trial = lambda summary: setattr(driver, "read", sensor_gone)
        result = seq.run(seq.learner.first_plan(), max_trials=1, trials_requested=True)
    assert result.exit_code == 0 and result.trials == 1
    assert notices == ["the end-of-run brake failed: RuntimeError: sensor gone"]


def test_a_rollback_after_a_disturbed_trial_is_said_and_recorded_without_a_violation(tmp_path):
    # From trial 1 on the arm is disturbed (its set-points pushed 0.2 rad off, as a payload
    # change would): trial 1 is far worse than trial 0, and one such trial is a rollback.
    cfg = load_config("default").replace(**{
        "arm.plane": "horizontal", "learning.rollback_after": 1})
    notices: list[str] = []
    status = TelemetryRecorder()
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, logger=logger, status=status,
                            on_notice=notices.append)
            send = driver.send

            def disturbed(q_ref, *rest) -> None:
                trial_running = len(status.records) >= 2 and status.states[-1][0] == "running"
                send(q_ref + 0.2 if trial_running else q_ref, *rest)

            driver.send = disturbed
            result = seq.run(seq.learner.first_plan(), max_trials=3, trials_requested=True,
                             forever=True)
        document = orjson.loads((logger.run_dir / "run.json").read_bytes())
    assert result.trials == 3
    (event,) = document["learning_events"]
    assert {k: v for k, v in event.items() if k != "time"} == {
        "trial": 2, "task": "task", "event": "rollback", "plan_from_trial": 0, "violation": None,
        "reason": "1 trials in a row worse than twice trial 0's error: back to its plan"}
    assert f"trial 2: rollback: {event['reason']}" in notices
    assert status.records[2].plan.equals(status.records[0].plan)  # trial 0's plan again


def test_an_aborted_trials_file_carries_the_stop_that_followed_it(tmp_path):
    from runtime.logs.reader import read_trial

    cfg = load_config("default").replace(**{"safety.envelope_deg": 0.05})
    result, document, _, _ = run_logged(tmp_path, cfg)
    assert result.exit_code == EXIT_SAFETY
    (path,) = (tmp_path / "run").glob("trial-0000.mcap")
    trial_stop = document["stops"][0]
    assert read_trial(path).brake == {k: v for k, v in trial_stop.items()
                                      if k not in ("time", "trial", "phase")}


# -- a trial's end: the tool's path error, a writer that dies as the trial is written ----------


def test_a_cartesian_trials_summary_carries_the_tools_path_error_in_millimetres():
    # The figure is the largest distance of the tool from the desired path by forward
    # kinematics of the trial's measured positions (runtime.paths.cartesian.ToolPathError).
    from runtime.paths.cartesian import ToolPathError

    cfg = load_config("iiwa-circle")
    status = TelemetryRecorder()
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, status=status, on_notice=lambda text: None)
        result = seq.run(seq.learner.first_plan(), max_trials=1, trials_requested=True)
    (summary,), (record,) = result.summaries, status.records
    tool_error = ToolPathError(cfg, seq.desired)
    try:
        expected = tool_error(record.q[: record.ticks_done])
    finally:
        tool_error.close()
    assert record.complete and 0.0 < expected < 100.0
    assert summary.tool_error_mm == pytest.approx(expected, rel=1e-12)


def test_a_joint_space_trials_summary_has_no_tool_error():
    cfg = load_config("default").replace(**{"learning.tolerance_deg": 1e-6})
    with build_driver(cfg) as driver:
        driver.enable()
        seq = sequencer(cfg, driver, on_notice=lambda text: None)
        result = seq.run(seq.learner.first_plan(), max_trials=1, trials_requested=True)
    assert "tool_error_mm" not in result.summaries[0].to_dict()  # no value: left out


class WriterKiller(StatusRecorder):
    """Kills the run's log writer (SIGKILL, by its PID) as the trial's last tick is played:
    the sequencer finds it dead when it writes the trial (``end_trial``)."""

    def __init__(self) -> None:
        super().__init__()
        self.logger: RunLogger | None = None

    def stop_telemetry(self) -> None:
        import os
        import signal

        assert self.logger is not None and self.logger.writer_pid is not None
        pid = self.logger.writer_pid
        os.kill(pid, signal.SIGKILL)
        self.logger._proc.wait()  # dead before the sequencer goes on


def test_a_writer_dead_as_the_trial_is_written_stops_the_run_as_a_fault_with_its_reason(
        tmp_path):
    # The logger is given no fault callback: the only way the run learns of the death is
    # end_trial's LogWriterError, which must stop it as a fault (exit 3) with that error's text.
    cfg = load_config("default").replace(**{
        "arm.plane": "horizontal", "learning.tolerance_deg": 1e-6})
    status = WriterKiller()
    with RunLogger(tmp_path, "run", cfg, list(cfg.arm.joints)) as logger:
        status.logger = logger
        with build_driver(cfg) as driver:
            driver.enable()
            seq = sequencer(cfg, driver, logger=logger, status=status,
                            on_notice=lambda text: None)
            result = seq.run(seq.learner.first_plan(), max_trials=5, trials_requested=True)
    assert result.exit_code == EXIT_SAFETY and result.trials == 1 and not result.converged
    assert result.reason.startswith("log writer") and "end_trial(0)" in result.reason


@pytest.mark.parametrize("silent", [(1,), (1, 2)])
def test_a_stop_with_joints_lost_to_a_motor_fault_names_them_and_holds_the_whole_bound(silent):
    # mit-can: motor 1 (or both) goes silent, the driver faults and loses its joint (it damps
    # that motor from then on); the stop holds what it still controls for the whole bound,
    # names the lost joints, and knows nothing of their speed or position.
    import uuid

    from drivers.base import JointCommand
    from runtime.errors import DriverFault

    cfg = load_config("can-emulated").replace(**{
        "driver.mit_can.channel": f"lost-{uuid.uuid4().hex[:8]}", "driver.mit_can.max_missed": 2,
        "driver.mit_can.max_late_fraction": 1.0, "safety.brake_timeout": 0.1,
        "arm.plane": "horizontal"})
    hold = JointCommand(np.zeros(2), np.zeros(2), np.array([50.0, 40.0]), np.array([3.0, 3.0]),
                        np.zeros(2))
    with build_driver(cfg) as driver:
        driver.enable()
        for motor in silent:
            driver.emulator.set_silent(motor)
        with pytest.raises(DriverFault):
            for _ in range(3):
                driver.write(hold)
        lost = tuple(m - 1 for m in silent)
        assert driver.lost_joints == lost
        brake = sequencer(cfg, driver, on_notice=lambda text: None).brake_and_hold("fault")
    names = [cfg.arm.joints[j] for j in lost]
    # Silent motors are not measured: the arm cannot be seen at rest, the hold lasts the bound.
    assert brake.lost_joints == brake.unmeasured_joints == names
    assert not brake.at_rest and brake.ticks >= 100
    assert brake.note == (
        f"{', '.join(names)} not measured (its motor does not answer): damped for the whole 0.1 s "
        "bound, then released; its speed then is unknown")
    for j in range(2):
        known = j not in lost
        assert (brake.speed_released[j] is not None) == known
        assert (brake.position_released[j] is not None) == known
