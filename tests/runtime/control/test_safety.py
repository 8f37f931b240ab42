"""Safety as a specification: what aborts, what does not, and what is refused before it moves.

- every measured channel (position, velocity, torque) of every joint aborts on a non-finite value,
  and the reason says which joint, which channel, and that the value was not finite;
- the edges of every window are inside it (a value on the limit is allowed, the next float beyond
  it is not), for position, velocity, torque and the tracking-error envelope;
- a reset (the ruckig move back to the start, and the settle hold there) that leaves its envelope
  aborts as soon as it does, and the envelope is read in degrees;
- a task whose path the model says needs more torque than the arm's limits is refused with a
  one-line reason and exit code 2, before a driver is opened or a log folder is written.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import JointLimits
from drivers.sim.driver import SimDriver
from runtime.bench.suite import NullDriver, bench_config, hold_trial
from runtime.config import RunConfig, load_config
from runtime.control.hardware import build_driver
from runtime.control.loop import LockstepClock, Loop
from runtime.control.preflight import TaskRefused, check_task
from runtime.control.safety import SafetyMonitor
from runtime.control.sequencer import Sequencer
from runtime.errors import EXIT_BAD_INPUT, EXIT_SAFETY
from runtime.learning import make_learner
from runtime.paths import desired_path
from runtime.trial import Record

PERIOD_NS = 1_000_000
NAMES = ("a", "b")
CHANNELS = ("position", "velocity", "torque")


def limits() -> JointLimits:
    """Position [-1, 1] rad, speed 2 rad/s, torque 10 N m on both joints."""
    return JointLimits(np.full(2, -1.0), np.full(2, 1.0), np.full(2, 2.0), np.full(2, 10.0))


def monitor(envelope_deg: float = 10.0, torque_margin: float = 1.0) -> SafetyMonitor:
    return SafetyMonitor(
        limits(), math.radians(envelope_deg), torque_margin=torque_margin, joint_names=NAMES
    )


def check(m: SafetyMonitor, q=(0.0, 0.0), qd=(0.0, 0.0), tau=(0.0, 0.0), ref=None) -> str | None:
    ref = q if ref is None else ref
    return m.check(*(np.asarray(x, float) for x in (q, qd, tau, ref)))


def sample(channel: str, joint: int, value: float) -> dict[str, list[float]]:
    """A safe tick (at rest on the reference) with one channel of one joint set to ``value``."""
    tick = {"q": [0.0, 0.0], "qd": [0.0, 0.0], "tau": [0.0, 0.0]}
    key = {"position": "q", "velocity": "qd", "torque": "tau"}[channel]
    tick[key][joint] = value
    return tick


# -- non-finite measurements ------------------------------------------------------------------


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("joint", [0, 1])
@pytest.mark.parametrize("channel", CHANNELS)
def test_a_non_finite_value_in_any_measured_channel_aborts_naming_it(channel, joint, value):
    tick = sample(channel, joint, value)
    # The reference is the healthy position, so only the channel under test is wrong.
    reason = check(monitor(), tick["q"], tick["qd"], tick["tau"], ref=[0.0, 0.0])
    assert reason == f"{NAMES[joint]}: non-finite {channel} ({value})"


def test_a_non_finite_reference_aborts_as_a_tracking_error():
    reason = check(monitor(), ref=[0.0, math.nan])
    assert reason == "b: non-finite tracking error (nan)"


class SensorFault(NullDriver):
    """A driver whose sensor reports ``value`` on one channel of one joint from tick ``at`` on."""

    def __init__(self, channel: str, joint: int, value: float, at: int) -> None:
        super().__init__(NAMES, limits(), 1e-3)
        self.channel, self.joint, self.value, self.at = channel, joint, value, at
        self.reads = 0

    def _read(self, q, qd, tau) -> None:
        super()._read(q, qd, tau)
        qd[:] = 0.0
        tau[:] = 0.0
        if self.reads >= self.at:
            {"position": q, "velocity": qd, "torque": tau}[self.channel][self.joint] = self.value
        self.reads += 1


@pytest.mark.parametrize("channel", CHANNELS)
def test_a_nan_from_the_driver_ends_the_trial_at_that_tick_with_the_reason(channel):
    plan, desired = hold_trial(bench_config(), 0.1)
    driver = SensorFault(channel, 1, math.nan, at=37)
    with driver:
        driver.enable()
        record = Loop(driver, LockstepClock(start_ns=0), PERIOD_NS).play(
            Record.allocate(plan, desired), monitor()
        )
    assert record.abort_reason == f"tick 37: b: non-finite {channel} (nan)"
    assert record.aborted and not record.complete
    assert record.ticks_done == 38  # the offending sample is kept for the log


# -- the edges of every window are inside it --------------------------------------------------


def test_the_position_window_edges_are_inside_and_the_next_float_is_outside():
    m = monitor()
    for joint in (0, 1):
        for edge in (-1.0, 1.0):
            q = [0.0, 0.0]
            q[joint] = edge
            assert check(m, q) is None, f"{NAMES[joint]} at {edge} rad is inside [-1, 1]"
            q[joint] = math.nextafter(edge, 2 * edge)
            reason = check(m, q)
            assert reason is not None and reason.startswith(
                f"{NAMES[joint]}: position {q[joint]:.4g} outside [-1, 1] rad"
            )


def test_the_speed_limit_is_inside_and_the_next_float_is_outside():
    m = monitor()
    for joint in (0, 1):
        for edge in (-2.0, 2.0):
            assert check(m, qd=sample("velocity", joint, edge)["qd"]) is None
            beyond = math.nextafter(edge, 2 * edge)
            reason = check(m, qd=sample("velocity", joint, beyond)["qd"])
            assert reason is not None and reason.startswith(f"{NAMES[joint]}: velocity")
            assert reason.endswith("outside +-2 rad/s")


@pytest.mark.parametrize("margin", [1.0, 1.5])
def test_the_torque_limit_times_its_margin_is_inside_and_the_next_float_is_outside(margin):
    # The measured torque may exceed the limit by the margin and one part in a thousand (a
    # driver's rounding and CAN quantisation after it clamped the command).
    m = monitor(torque_margin=margin)
    edge = 10.0 * margin * 1.001
    for joint in (0, 1):
        for sign in (-1.0, 1.0):
            assert check(m, tau=sample("torque", joint, sign * edge)["tau"]) is None
            beyond = math.nextafter(sign * edge, sign * 2 * edge)
            reason = check(m, tau=sample("torque", joint, beyond)["tau"])
            assert reason is not None and reason.startswith(f"{NAMES[joint]}: torque")
    assert check(m, tau=[10.0 * margin * 1.002, 0.0]) is not None


def test_the_tracking_envelope_edge_is_inside_and_the_next_float_is_outside():
    m = monitor(envelope_deg=10.0)
    env = math.radians(10.0)
    for joint in (0, 1):
        for sign in (-1.0, 1.0):
            ref = [0.0, 0.0]
            ref[joint] = sign * env  # error = ref - q = exactly the envelope
            assert check(m, ref=ref) is None
            ref[joint] = math.nextafter(sign * env, sign * 2 * env)
            reason = check(m, ref=ref)
            assert reason is not None and reason.startswith(f"{NAMES[joint]}: tracking error")
            assert reason.endswith("outside envelope +-10 deg")


def test_every_limit_is_checked_on_every_joint_independently():
    m = monitor()
    assert check(m, [0.9, -0.9], [1.9, -1.9], [9.9, -9.9], ref=[0.8, -0.8]) is None
    assert check(m, [0.0, 1.2]).startswith("b: position")
    assert check(m, qd=[0.0, -2.5]).startswith("b: velocity")
    assert check(m, tau=[0.0, 12.0]).startswith("b: torque")
    assert check(m, q=[0.0, 0.5], ref=[0.0, 0.0]).startswith("b: tracking error")


# -- the reset's envelope, in degrees ---------------------------------------------------------


def sequencer(config: RunConfig, driver: SimDriver) -> Sequencer:
    desired = desired_path(config)
    loop = Loop(driver, LockstepClock(start_ns=0), PERIOD_NS)
    return Sequencer(config, driver, make_learner(config, desired), desired, loop=loop,
                     run_id="test", on_notice=lambda text: None)


def envelope_exit(reason: str | None, where: str, envelope_deg: float) -> float:
    """The tracking error (rad) of a reason ``'<where>: tick k: shoulder: tracking error e
    outside envelope +-X deg'``, after checking that it names the envelope in degrees."""
    assert reason is not None, f"the {where} left its {envelope_deg:g} deg envelope unnoticed"
    head, _, tail = reason.partition(": shoulder: tracking error ")
    assert head.startswith(f"{where}: tick "), reason
    error, _, limit = tail.partition(" outside ")
    assert limit == f"envelope +-{envelope_deg:g} deg", reason
    return float(error)


@pytest.mark.parametrize("envelope_deg", [3.0, 6.0])
def test_a_reset_move_the_arm_cannot_follow_aborts_where_it_leaves_the_envelope(envelope_deg):
    # Motors too weak for the reset move (2 N m against a 6 rad/s^2 ruckig move of a 1.3 kg m^2
    # arm): the arm lags the move further every tick, and the envelope is in degrees (as
    # radians it would be 3 or 6 rad, and the lag would never reach it).
    config = load_config("default").replace(**{
        "arm.plane": "horizontal",
        "arm.limits.torque": [2.0, 2.0],
        "safety.reset_envelope_deg": envelope_deg,
    })
    with build_driver(config) as driver:
        driver.enable()
        seq = sequencer(config, driver)
        driver.reset_state(seq.desired.start + np.array([1.0, 0.0]), np.zeros(2))
        error = envelope_exit(seq.reset(), "reset move", envelope_deg)
    # Aborted on the first tick outside, not later: the lag grows by well under 1 mrad a tick.
    assert math.radians(envelope_deg) < abs(error) < math.radians(envelope_deg) + 2e-3


@pytest.mark.parametrize("envelope_deg", [3.0, 6.0])
def test_a_settle_hold_the_arm_sags_out_of_aborts_where_it_leaves_the_envelope(envelope_deg):
    # The arm starts at rest at the start state, level in the vertical plane, and its shoulder
    # motor (10 N m) cannot hold it against gravity (about 20 N m): it sags during the hold.
    config = load_config("default").replace(**{
        "arm.limits.torque": [10.0, 18.0],
        "safety.reset_envelope_deg": envelope_deg,
    })
    with build_driver(config) as driver:
        driver.enable()
        error = envelope_exit(sequencer(config, driver).reset(), "settle", envelope_deg)
    assert math.radians(envelope_deg) < abs(error) < math.radians(envelope_deg) + 2e-3


def test_a_reset_that_leaves_its_envelope_ends_the_run_before_any_trial():
    config = load_config("default").replace(**{
        "arm.limits.torque": [10.0, 18.0],
        "safety.reset_envelope_deg": 5.0,
    })
    with build_driver(config) as driver:
        driver.enable()
        seq = sequencer(config, driver)
        result = seq.run(seq.learner.first_plan())
        state = driver.read(seq.state)
    assert result.exit_code == EXIT_SAFETY
    assert result.trials == 0 and result.summaries == []  # nothing played, nothing learned
    assert result.reason.startswith("trial 0 reset: ")
    assert "shoulder: tracking error" in result.reason
    # The reset's reason first; a release not at rest after it is said after it (the stop's).
    assert result.reason.split("; ")[0].endswith("outside envelope +-5 deg")
    assert np.all(np.isfinite(state.q))


# -- a task the arm cannot do is refused before anything moves --------------------------------


def peak_torque(config: RunConfig) -> list[float]:
    return check_task(config, desired_path(config))["peak_torque"]


def test_a_task_needing_more_torque_than_the_limit_is_refused_naming_the_joint():
    config = load_config("default")
    peak = peak_torque(config)
    assert peak[0] > 10.0  # the vertical arm's shoulder carries gravity along the path
    for joint, name in enumerate(config.arm.joints):
        torque = list(config.arm.limits.torque)
        torque[joint] = peak[joint]  # exactly the peak: the edge is inside
        at_peak = config.replace(**{"arm.limits.torque": torque})
        assert peak_torque(at_peak) == peak
        torque[joint] = peak[joint] * (1 - 1e-6)
        short = config.replace(**{"arm.limits.torque": torque})
        with pytest.raises(TaskRefused, match=rf"^task refused: {name} torque -?\d") as refused:
            check_task(short, desired_path(short))
        assert refused.value.exit_code == EXIT_BAD_INPUT
        assert "N m at t = " in str(refused.value)


def test_the_torque_refusal_uses_the_full_model_with_gravity():
    # The learner's model is inertia-only (eq. 25); the refusal must not be: the horizontal
    # arm on the same path needs far less torque than the vertical one.
    vertical = load_config("default")
    horizontal = vertical.replace(**{"arm.plane": "horizontal"})
    assert peak_torque(horizontal)[0] < 0.8 * peak_torque(vertical)[0]


def test_malc_run_refuses_a_task_beyond_the_torque_limit_before_moving(malc, tmp_path):
    config = tmp_path / "weak.toml"
    config.write_text("[arm.limits]\ntorque = [10.0, 18.0]\n")
    logs = tmp_path / "logs"
    result = malc("run", str(config), "--fast", "--no-status", "--logs", str(logs))
    assert result.returncode == EXIT_BAD_INPUT, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "task refused: shoulder torque" in lines[0], result.stderr
    assert "Traceback" not in result.stderr
    assert not logs.exists()  # no driver opened, no trial played, nothing written
    checked = malc("check", str(config))
    assert checked.returncode == EXIT_BAD_INPUT
    assert "task refused: shoulder torque" in checked.stderr
