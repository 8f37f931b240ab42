"""What a run will do, predicted before anything moves: ``malc check CONFIG`` for a run config.

The check plays the run's trials on the arm the driver moves, linearised along the desired path
and held per tick as the driver holds its commands (``runtime.learning.convergence``), with the
run's own learner and guard making every plan (``Learner.update`` through ``LearningGuard.decide``,
so any law the learner has is predicted as it is, with its fallbacks and rollbacks), each trial
from where the reset move and the settle before it leave the arm (``Settle``, as the sequencer
plays them): the start error that the law learns from and that sets the error's floor. Each
predicted trial gives its error per joint, the torque it asks of each motor against the limit
(the prediction clamps it where the driver would), and whether a safety limit would end it.

From the predicted errors the check gives what a user sees: the error's contraction per trial
up to the tolerance (``rate_to_tolerance``, the same figure ``measured_rate`` takes from a run's
trial summaries, so the two are held against each other as they are), the trials it takes,
and where the error settles.
Then the ``mac`` law's learning map, linearised about the last predicted plan's learned
reference, gives the rate for ever after (its spectral radius) and tells directions the arm
cannot feel (a plan drifting without an error) from a divergence. ``runtime/learning/CHECK.md`` says
what is modelled and what is not.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.learning.convergence import (
    DriverHold,
    HeldArm,
    LinearArm,
    Spectrum,
    driver_hold,
    held_arm,
    learning_map,
    linear_arm,
    map_spectrum,
    plant_for,
    spectrum_summary,
    substep_matrices,
    verdict,
)
from runtime.trial import Plan, Record

if TYPE_CHECKING:
    from drivers.base import DriverCapabilities
    from drivers.sim.config import SimConfig
    from runtime.arm.models import ArmModel
    from runtime.config import RunConfig
    from runtime.learning import Learner
    from runtime.learning.guard import LearningGuard
    from runtime.trial import DesiredPath

FORECAST_TRIALS = 30
"""Trials the check plays at most (fewer when ``learning.max_trials`` is lower): enough to see
a law reach its tolerance, and a joint that turns away from it afterwards."""

GROWING = 1.05
"""The error is growing again when the last trials' worst error rises by more than this factor
per trial (its trend over ``2 TREND_TRIALS`` trials) while outside the tolerance."""

TREND_TRIALS = 5

LEVEL = 0.9
"""With sensor noise or a slow load, an error outside the tolerance whose trend falls by less
than this factor per trial has levelled off there: the floor of what changes from trial to
trial, not a slow convergence."""

HORIZON = 10_000
"""A divergence slower than this many trials (from where the error settles to the tolerance)
is reported, not held against the run: a direction growing x1.00001 per trial on the xArm6's
last joint would take 200,000 trials, weeks of a daemon's learning, to show."""

STEADY = 0.01
"""The prediction stops early once the worst error of ``TREND_TRIALS`` trials in a row, all
within the tolerance, differs by less than this fraction: the run has levelled off (a joint
that turns away from the tolerance does so within a few trials of reaching it, as on the
Panda with a payload, and the learning map covers what grows more slowly)."""


@dataclass
class SensorNoise:
    """The position-sensor noise of the simulated arm (``[driver.sim] noise_rad``, its seed),
    added to every position the predicted run reads: the law learns from it and the settle
    judges the start through it, as on the arm. The noise is not the arm's: its draws are not
    the run's, only its law (Gaussian, the standard deviation configured)."""

    std: float  # rad
    rng: np.random.Generator

    def draw(self, shape: tuple[int, ...]) -> np.ndarray:
        drawn: np.ndarray = self.std * self.rng.standard_normal(shape)
        return drawn


def simulated_arm(config: RunConfig) -> SimConfig | None:
    """The ``[driver.sim]`` settings of the arm the driver moves, or None for real hardware:
    the sim driver's, and those of the arm behind motors emulated in front of it."""
    from runtime.learning.convergence import emulates_sim

    if not (config.driver.name == "sim" or emulates_sim(config)):
        return None
    from drivers.sim.config import SimConfig

    return config.driver.table_settings("sim", SimConfig)


def sensor_noise(config: RunConfig) -> SensorNoise | None:
    """The noise the driver's arm reads its positions with (``simulated_arm``), or None."""
    sim = simulated_arm(config)
    if sim is None or sim.noise_rad <= 0:
        return None
    return SensorNoise(float(sim.noise_rad), np.random.default_rng(sim.noise_seed))


@dataclass(frozen=True)
class SlowLoad:
    """The simulated arm's slow load (``[driver.sim] disturbance``): ``A sin(2 pi t / T)`` on
    each joint, ``t`` the simulated time since the sim started, evaluated at the start of each
    tick and held over it, an outside torque the motor does not report
    (``drivers.sim.physics.PyBulletArm.step``). The sim's clock runs through every tick it
    steps: the trials, the reset moves and the settles, so the check keeps the same clock
    (``Settle.elapsed``)."""

    amplitude: np.ndarray  # N m, per joint
    period_s: float

    def at(self, start: float, ticks: int, dt: float) -> np.ndarray:
        """The load over ``ticks`` ticks of ``dt`` from the simulated time ``start``, (ticks, n)."""
        t = start + dt * np.arange(ticks)
        load: np.ndarray = np.sin(2.0 * math.pi * t / self.period_s)[:, None] * self.amplitude
        return load


def slow_load(config: RunConfig) -> SlowLoad | None:
    """The slow load on the driver's arm (``simulated_arm``'s ``disturbance``), or None."""
    sim = simulated_arm(config)
    if sim is None:
        return None
    amplitude = np.asarray(sim.disturbance, dtype=float)
    if not np.any(amplitude):
        return None
    return SlowLoad(amplitude, float(sim.disturbance_period_s))


@dataclass
class PredictedTrial:
    """One predicted trial: its error and torques per joint, and how the run goes on."""

    trial: int
    max_error: np.ndarray  # rad, per joint
    peak_torque: np.ndarray  # N m, per joint: the largest torque the motor law asks
    saturated_ticks: np.ndarray  # per joint: ticks at the torque limit (clamped)
    plan_source: str
    abort: str | None = None  # a safety limit that would end the trial (the run: exit 3)
    event: str | None = None  # the guard's rollback, fallback or stop after this trial


@dataclass
class Forecast:
    """The predicted trials of a run, in order."""

    trials: list[PredictedTrial]
    tolerance: float  # rad
    torque_limit: np.ndarray
    last_plan: Plan
    seconds: float = 0.0
    noisy: bool = False  # read through sensor noise (``SensorNoise``)
    loaded: bool = False  # under a slow load that changes from trial to trial (``SlowLoad``)

    def worst(self) -> np.ndarray:
        """The worst joint's max error per trial, rad."""
        return np.array([float(t.max_error.max()) for t in self.trials])

    def to_tolerance(self) -> int | None:
        """The first trial within the tolerance on every joint, or None."""
        return first_within(self.worst(), self.tolerance)

    def rate(self) -> float | None:
        return rate_to_tolerance(self.worst(), self.tolerance)

    def trend(self) -> float | None:
        """The worst error's factor per trial over the last ``2 TREND_TRIALS`` trials: the
        least-squares slope of its logarithm (noise in one trial does not make a trend), or
        None with fewer trials."""
        worst = self.worst()[-2 * TREND_TRIALS:]
        if worst.size <= TREND_TRIALS or not np.all(worst > 0):
            return None
        slope = np.polyfit(np.arange(worst.size, dtype=float), np.log(worst), 1)[0]
        return float(np.exp(slope))

    def growing(self) -> float | None:
        """The worst error's growth per trial (``trend``), if it is growing outside the
        tolerance (``GROWING``), else None. Read through noise or under a slow load, a fitted
        trend over a scatter is no growth unless the last ``TREND_TRIALS`` trials are all over
        the ``TREND_TRIALS`` before them (a scatter of 0.12-0.79 degrees fits x1.06 per trial
        by chance)."""
        growth = self.trend()
        worst = self.worst()
        if growth is None or worst[-1] <= self.tolerance or growth <= GROWING:
            return None
        if self.noisy or self.loaded:
            last, before = worst[-TREND_TRIALS:], worst[-2 * TREND_TRIALS:-TREND_TRIALS]
            if last.min() <= before.max():
                return None
        return growth

    def levelled(self) -> bool:
        """Read through noise or under a slow load (what changes from trial to trial), outside
        the tolerance and no longer falling (``LEVEL``)."""
        trend = self.trend()
        return ((self.noisy or self.loaded) and trend is not None and trend >= LEVEL
                and self.worst()[-1] > self.tolerance)

    def saturating(self) -> list[int]:
        return [t.trial for t in self.trials if t.saturated_ticks.any()]

    def _settled(self) -> int | None:
        """The first trial of the second half once within the tolerance, or None."""
        end = self.to_tolerance()
        if end is None:
            return None
        return max(end, len(self.trials) // 2)

    def floor(self) -> float:
        """Where the error settles: the worst error over the second half of the trials, once
        within the tolerance (inf if never)."""
        first = self._settled()
        return math.inf if first is None else float(self.worst()[first:].max())

    def floor_at(self) -> tuple[int, int] | None:
        """The trial and the joint of ``floor``."""
        first = self._settled()
        if first is None:
            return None
        errors = np.array([t.max_error for t in self.trials[first:]])
        trial, joint = np.unravel_index(int(errors.argmax()), errors.shape)
        return first + int(trial), int(joint)


def first_within(worst: np.ndarray, tolerance: float) -> int | None:
    """The index of the first entry of ``worst`` at or under ``tolerance``, or None."""
    within = np.flatnonzero(np.asarray(worst) <= tolerance)
    return int(within[0]) if within.size else None


def rate_to_tolerance(worst: np.ndarray, tolerance: float) -> float | None:
    """The worst error's contraction per trial from trial 0 down to ``tolerance``.

    The geometric mean per trial, with the trial at which the error crosses the tolerance
    taken between the two trials around it (log-linear), so that a trial just over or just
    under the line does not change the figure by a whole trial; over every trial given when
    the error never comes within it. None for fewer than two trials or a trial 0 within it.

    This is what a user sees ("error x0.58 per trial, 1 deg after 4 updates"), the figure
    ``malc check`` predicts and ``measured_rate`` measures alike.
    """
    worst = np.asarray(worst, dtype=float)
    end = first_within(worst, tolerance)
    if end == 0 or worst.size < 2 or not worst[0] > 0:
        return None
    if end is None:
        return float((worst[-1] / worst[0]) ** (1.0 / (worst.size - 1)))
    above, below = worst[end - 1], worst[end]
    crossing = end - 1.0
    if below > 0 and above > below:
        crossing += math.log(above / tolerance) / math.log(above / below)
    else:
        crossing = float(end)
    return float((tolerance / worst[0]) ** (1.0 / crossing))


def measured_rate(summaries: list[dict[str, Any]], tolerance: float) -> float | None:
    """``rate_to_tolerance`` of a run's trial summaries (``malc run --json`` lines)."""
    worst = np.array([max(s["max_error"]) for s in summaries if "max_error" in s])
    return rate_to_tolerance(worst, tolerance)


# --- playing the trials on the held arm ---------------------------------------------------------


@dataclass(eq=False)
class Player:
    """Plays a plan on the linearised arm as the driver would: the command held per tick, the
    torque clamped at the limit, the state read as the driver reads it."""

    arm: LinearArm
    held: HeldArm
    hold: DriverHold
    kp: np.ndarray
    kd: np.ndarray
    limit: np.ndarray
    _substep: tuple[np.ndarray, np.ndarray] | None = field(default=None, init=False)

    def deviation(self, plan: Plan) -> np.ndarray:
        """The plan's command less the command that keeps the arm on the path, (ticks, 3n)."""
        d = self.arm.desired
        return np.concatenate(
            [plan.q_ref - d.q, plan.qd_ref - d.qd, plan.tau_ff - self.arm.torque], axis=1)

    def torque(self, states: np.ndarray, command: np.ndarray) -> np.ndarray:
        """The motor law's torque at each tick's state, before the clamp, (ticks, n)."""
        n = self.kp.shape[0]
        law: np.ndarray = (self.arm.torque + self.kp * (command[:, :n] - states[:, :n])
                           + self.kd * (command[:, n:2 * n] - states[:, n:]) + command[:, 2 * n:])
        return law

    def play(
        self, plan: Plan, start: np.ndarray, load: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The states of the ticks (ticks, 2n) from the start deviation ``start`` (2n,), the
        torque the law asks at them (ticks, n) and the torque applied (clamped at the limit).
        ``load`` (ticks, n) is an outside torque on the joints (``SlowLoad``): it moves the arm
        and is in neither the law's torque nor the motor's."""
        command = self.deviation(plan)
        n = self.kp.shape[0]
        driven = command
        if load is not None:
            driven = command.copy()
            driven[:, 2 * n:] += load
        states = self.held.trajectory(driven[:, :, None], start[:, None])[:, :, 0]
        asked = self.torque(states, command)
        if np.all(np.abs(asked) <= self.limit):
            return states, asked, asked
        return self.clamped(command, start, load)

    def clamped(
        self, command: np.ndarray, start: np.ndarray, load: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The trial tick by tick with the torque clamped at every inner step, as the sim's
        motor law and an MIT motor's current limit clamp it: (states, asked, applied), with
        the outside ``load`` (``play``) added after the clamp."""
        if self._substep is None:
            zero = np.zeros_like(self.kp)
            self._substep = substep_matrices(self.arm, zero, zero, self.hold.integration)
        open_a, open_b = self._substep  # the arm without the motor law: torque in, motion out
        arm, held, kp, kd, limit = self.arm, self.held, self.kp, self.kd, self.limit
        ticks, n = arm.torque.shape
        states = np.zeros((ticks, 2 * n))
        asked = np.zeros((ticks, n))
        applied = np.zeros((ticks, n))
        x = start.astype(float)
        for i in range(ticks):
            states[i] = x
            c = command[i]
            tau = arm.torque[i] + kp * (c[:n] - x[:n]) + kd * (c[n:2 * n] - x[n:]) + c[2 * n:]
            asked[i] = tau
            applied[i] = np.clip(tau, -limit, limit)
            if i == ticks - 1:
                break
            outside = 0.0 if load is None else load[i]
            if np.all(np.abs(tau) < 0.9 * limit):
                if load is not None:
                    c = c.copy()
                    c[2 * n:] += outside
                x = held.a[i] @ x + held.b[i] @ c
                continue
            # Near or at the limit: every inner step with its own clamped torque.
            torque_in = np.zeros(3 * n)
            for _ in range(self.hold.substeps):
                tau = arm.torque[i] + kp * (c[:n] - x[:n]) + kd * (c[n:2 * n] - x[n:]) + c[2 * n:]
                torque_in[2 * n:] = np.clip(tau, -limit, limit) - arm.torque[i] + outside
                x = open_a[i] @ x + open_b[i] @ torque_in
        return states, asked, applied


def _steady(predicted: list[PredictedTrial], config: RunConfig) -> bool:
    """True when the last ``TREND_TRIALS`` trials are within the tolerance and level
    (``STEADY``), with no rollback or fallback among them."""
    recent = predicted[-TREND_TRIALS:]
    if len(recent) < TREND_TRIALS or any(t.event for t in recent):
        return False
    worst = np.array([float(t.max_error.max()) for t in recent])
    return bool(worst.max() <= config.learning.tolerance
                and worst.max() - worst.min() <= STEADY * worst.max())


def _abort_reason(
    config: RunConfig, desired: DesiredPath, states: np.ndarray, names: list[str]
) -> str | None:
    """The first safety limit the predicted trial would cross (``runtime.control.safety``'s checks
    of the position window, the speed limit and the tracking envelope), or None."""
    n = desired.joints
    q = desired.q + states[:, :n]
    qd = desired.qd + states[:, n:]
    limits = config.arm.limits
    envelope = math.radians(config.safety.envelope_deg)
    checks = (
        ("position", q, np.asarray(limits.position_min), np.asarray(limits.position_max), "rad"),
        ("velocity", qd, -np.asarray(limits.velocity), np.asarray(limits.velocity), "rad/s"),
        ("tracking error", np.degrees(desired.q - q), -math.degrees(envelope),
         math.degrees(envelope), "deg"),
    )
    first: tuple[int, str] | None = None
    for what, values, low, high, unit in checks:
        bad = ~((values >= low) & (values <= high))
        if bad.any():
            tick, joint = (int(x) for x in np.argwhere(bad)[0])
            if first is None or tick < first[0]:
                value = float(values[tick, joint])
                first = (tick, f"tick {tick}: {names[joint]}: {what} {value:.4g} {unit} outside "
                               f"[{np.broadcast_to(low, (n,))[joint]:.4g}, "
                               f"{np.broadcast_to(high, (n,))[joint]:.4g}]")
    return None if first is None else first[1]


class Settle:
    """The reset move and the settle hold before each trial, on the arm linearised along them.

    As the sequencer does (``runtime.control.settle``): a ruckig move from where the trial ended
    to the start, played with the reset gains and the hold torque as its only feedforward, then
    the hold at the start in chunks of ``SETTLE_CHUNK_S``, its torque corrected after each
    chunk by the static-error integrator, until the chunk's tail is within ``settle_deg`` and
    ``settle_velocity``; the hold torque carries over from one trial to the next. What the
    settle leaves is each trial's start state: the start error the law learns from.

    ``elapsed`` is the simulated time the driver's arm has stepped, s: the settle's own ticks,
    and the trials' (the forecast adds them), which a ``SlowLoad`` is evaluated at.
    """

    def __init__(self, config: RunConfig, plant: ArmModel, friction: np.ndarray | None,
                 desired: DesiredPath, hold: DriverHold, model: ArmModel | None = None,
                 noise: SensorNoise | None = None, load: SlowLoad | None = None) -> None:
        from runtime.arm.models import full_model, holding_torque, joint_inertia
        from runtime.control.settle import SETTLE_CHUNK_S, SETTLE_MARGIN, trimmed
        from runtime.paths import motion
        from runtime.trial import DesiredPath as Path

        # The settle's own guesses come from the configured model (``model``, the run's
        # ``Preflight.model``), not from the plant: the run does not know the plant.
        model = model if model is not None else full_model(config)

        reset = config.reset
        self.kp, self.kd = np.asarray(reset.kp, float), np.asarray(reset.kd, float)
        self.start = desired.start
        self.band = math.radians(reset.settle_deg)
        self.speed = reset.settle_velocity
        self.chunk = max(2, round(SETTLE_CHUNK_S * config.loop.rate_hz))
        self.chunks = math.ceil(reset.settle_timeout / SETTLE_CHUNK_S)
        self.bias = holding_torque(model, self.start)
        inertia = joint_inertia(model, self.start)
        self.gain = np.minimum(1.0, self.kd * SETTLE_CHUNK_S / (SETTLE_MARGIN * inertia))
        self.trimmed_joints, self.trim_chunks = trimmed(inertia, self.kd)
        self.trim = reset.trim
        self.noise = noise
        self.load = load
        self.elapsed = 0.0
        self.dt = config.period
        self.limit = np.asarray(config.arm.limits.torque, dtype=float)
        n = desired.joints
        # The move from the path's end at rest to its start, as the sequencer plans it.
        _, q, qd, qdd = motion.move_to(desired.q[-1], np.zeros(n), self.start,
                                       np.asarray(reset.velocity), np.asarray(reset.acceleration),
                                       np.asarray(reset.jerk), config.loop.rate_hz)
        t = np.arange(q.shape[0]) * config.period
        self.move: HeldArm | None = None  # none when the path ends where it starts
        if q.shape[0] >= 3:
            moving = linear_arm(plant, Path(t, q, qd, qdd), friction)
            self.move = held_arm(moving, self.kp, self.kd, hold)
            self.move_torque = moving.torque
        still = np.broadcast_to(self.start, (2, n)).copy()
        at_start = linear_arm(plant, Path(t[:2], still, np.zeros_like(still),
                                          np.zeros_like(still)), friction)
        self.hold_torque = at_start.torque[0]
        held = held_arm(at_start, self.kp, self.kd, hold)
        self.a, self.b = held.a[0], held.b[0]

    def first(self) -> np.ndarray:
        """The start state (deviation from the path's start, 2n) of the first trial: the
        simulated arm is placed at rest at the start, and held there until settled."""
        return self._hold(np.zeros(2 * self.kp.shape[0]))

    def after(self, ended: np.ndarray) -> np.ndarray:
        """The start state (deviation from the path's start, 2n) after a trial that ended at
        the state ``ended`` (deviation from the path's end, 2n)."""
        n = self.kp.shape[0]
        x = ended.copy()
        if self.move is not None:
            # The move: its set-point and the hold torque, against the torque it needs.
            command = np.zeros((self.move.ticks, 3 * n, 1))
            command[:, 2 * n :, 0] = (np.clip(self.bias, -self.limit, self.limit)
                                      - self.move_torque)
            if self.load is not None:
                command[:, 2 * n:, 0] += self.load.at(self.elapsed, self.move.ticks, self.dt)
            x = self.move.trajectory(command, ended[:, None])[-1, :, 0]
            self.elapsed += self.move.ticks * self.dt
        return self._hold(x)

    def _hold(self, x: np.ndarray) -> np.ndarray:
        """The settle hold from the deviation ``x`` at the start: chunk by chunk until within
        the band (or the timeout, where the run would stop; the check plays on from there),
        with the trim once inside it, as ``runtime.control.settle.Settle.settle`` does: the
        hold left to come to rest, its mean static error over the stiffness added to the bias
        of the trimmed joints, the hold left to rest again and judged once more."""
        n = self.kp.shape[0]
        tail_from = self.chunk - max(1, self.chunk // 4)
        # The trim's stage: 0 integrating, 1 coming to rest, 2 trimmed (or no trim).
        stage = 0 if self.trim and self.trim_chunks else 2
        wait = 0
        for _ in range(self.chunks):
            c = np.concatenate([np.zeros(2 * n),
                                np.clip(self.bias, -self.limit, self.limit) - self.hold_torque])
            if self.load is not None:  # slow: held over a chunk
                c[2 * n:] += self.load.at(self.elapsed, 1, self.dt)[0]
            self.elapsed += self.chunk * self.dt
            states = []
            for _ in range(self.chunk):
                x = self.a @ x + self.b @ c
                states.append(x)
            # What the settle reads: the positions through the sensor's noise, if any.
            read = np.array(states)
            if self.noise is not None:
                read[:, :n] += self.noise.draw((self.chunk, n))
            if wait > 0:
                wait -= 1
                if wait == 0 and stage == 1:
                    static = -np.mean(read, axis=0)[:n]
                    self.bias = self.bias + self.trimmed_joints * self.kp * static
                    stage, wait = 2, self.trim_chunks
                continue
            mean = np.mean(read[tail_from:], axis=0)
            error = -mean[:n]
            if np.all(np.abs(error) <= self.band) and np.all(np.abs(mean[n:]) <= self.speed):
                if stage == 2:
                    return x
                stage, wait = 1, self.trim_chunks
                continue
            self.bias = self.bias + self.gain * self.kp * error
        return x


def forecast(
    config: RunConfig,
    learner: Learner,
    guard: LearningGuard,
    arm: LinearArm,
    hold: DriverHold,
    settle: Settle,
    trials: int = FORECAST_TRIALS,
) -> Forecast:
    """The run's first ``trials`` trials on ``arm``, each from the start ``settle`` leaves,
    planned by ``guard`` around ``learner``; the positions read through the settle's sensor
    noise and the arm under its slow load, if it has them (the settle and the trials meet the
    same ones, as on the arm). ``guard`` is consumed (its watch sees the predicted trials):
    pass a fresh one."""
    started = time.perf_counter()
    desired = learner.desired
    limit = np.asarray(config.arm.limits.torque, dtype=float)
    names = list(config.arm.joints)
    held = held_arm(arm, learner.kp, learner.kd, hold)
    player = Player(arm, held, hold, np.asarray(learner.kp, float),
                     np.asarray(learner.kd, float), limit)
    decision = guard.first()
    plan = decision.plan
    if plan is None:
        raise ValueError(f"the first plan is refused: {decision.reason}")
    last = plan
    predicted: list[PredictedTrial] = []
    source = "first"
    n = desired.joints
    ended = np.zeros(2 * n)
    for trial in range(trials):
        if plan is None:
            break
        plan.clamp_feedforward(limit)  # as the sequencer plays it
        start = settle.first() if trial == 0 else settle.after(ended)
        load = None
        if settle.load is not None:
            load = settle.load.at(settle.elapsed, desired.ticks, settle.dt)
        settle.elapsed += desired.ticks * settle.dt
        states, asked, applied = player.play(plan, start, load)
        ended = states[-1]
        read = held.read(states)
        record = Record.allocate(plan, desired)
        record.q[:] = desired.q + read[:, :n]
        if settle.noise is not None:
            record.q += settle.noise.draw(record.q.shape)
        record.qd[:] = desired.qd + read[:, n:]
        record.tau[:] = held.read(applied)
        record.progress[0] = desired.ticks
        abort = _abort_reason(config, desired, states, names)
        saturated = (np.abs(asked) >= limit).sum(axis=0)
        predicted.append(PredictedTrial(trial, record.max_error(), np.abs(asked).max(axis=0),
                                        saturated, source, abort))
        last = plan
        if abort is not None or trial == trials - 1 or _steady(predicted, config):
            break
        guard.observe(trial, record)
        decision = guard.decide(trial, record)
        predicted[-1].event = decision.event
        plan, source = decision.plan, decision.source
        if plan is not None:
            last = plan
    return Forecast(predicted, config.learning.tolerance, limit, last,
                    noisy=settle.noise is not None, loaded=settle.load is not None,
                    seconds=time.perf_counter() - started)


# --- malc check's learning part -----------------------------------------------------------------


def check_arm(
    config: RunConfig,
    desired: DesiredPath,
    learner: Learner,
    guards: Callable[[], LearningGuard],
    *,
    compare: bool = False,
    plant: tuple[Any, np.ndarray | None, str] | None = None,
    model: ArmModel | None = None,
    capabilities: DriverCapabilities | None = None,
) -> dict:
    """The predicted trials and, for the ``mac`` law, the learning map's spectrum, as a report.

    ``guards`` makes a fresh guard around ``learner`` for each prediction (the module
    docstring); ``plant`` is ``plant_for(config)``, ``model`` the configured full model and
    ``capabilities`` the driver's (``Preflight.plant``, ``.model``, ``.driver``) when the caller
    has them.
    Each predicted trial starts where the reset and the settle before it leave the arm
    (``Settle``): the start error the run's law learns from, and what sets its floor.
    With ``compare`` the map of the paper's law as published is added (``papers_law``).
    """
    started = time.perf_counter()
    plant_model, friction, what = plant if plant is not None else plant_for(config)
    hold = driver_hold(config, capabilities)
    arm = linear_arm(plant_model, desired, friction)
    trials = min(FORECAST_TRIALS, config.learning.max_trials)
    n = desired.joints
    settle = Settle(config, plant_model, friction, desired, hold, model, sensor_noise(config),
                    slow_load(config))
    predicted = forecast(config, learner, guards(), arm, hold, settle, trials)
    names = list(config.arm.joints)
    report: dict[str, Any] = {
        "law": learner.law,
        "ticks": desired.ticks,
        "joints": n,
        "plant": what,
        "hold": hold.what,
        "delay_ticks": hold.delay_ticks,
        "forecast": _forecast_summary(predicted, config, names),
    }
    spectrum: Spectrum | None = None
    if learner.law == "mac":
        # Drift: a direction that, grown to the largest distance a plan may have from the
        # path (learning.max_drift_deg), still makes an error under the tolerance.
        invisible = config.learning.tolerance / math.radians(config.learning.max_drift_deg)
        held = held_arm(arm, learner.kp, learner.kd, hold)
        about = predicted.last_plan.q_ref
        spectrum = map_spectrum(learning_map(learner, held, about), invisible)
        report["map"] = spectrum_summary(spectrum, names)
        if compare:
            from runtime.learning import PAPERS_LAW, make_learner

            papers = make_learner(config.replace(**PAPERS_LAW), desired, learner.model)
            baseline = map_spectrum(learning_map(papers, held, about), invisible)
            report["papers_law"] = spectrum_summary(baseline, names)
    else:
        report["map"] = None
    report["verdict"] = overall_verdict(predicted, spectrum)
    report["slow_growth_trials"] = slow_growth(predicted, spectrum)
    report["converges"] = report["verdict"] in ("converges", "drifts")
    report["seconds"] = time.perf_counter() - started
    return report


def overall_verdict(predicted: Forecast, spectrum: Spectrum | None) -> str:
    """One word for the run ahead (``runtime/learning/CHECK.md``, Verdicts): ``aborts`` (a predicted
    trial crosses a safety limit), ``diverges``, ``marginal``, ``exceeds-tolerance`` (within
    the tolerance once, then out of it again), ``converges-slowly`` (not within it in the
    trials predicted), ``drifts`` (converges; the plan moves along what the arm cannot feel)
    or ``converges``."""
    if any(t.abort for t in predicted.trials):
        return "aborts"
    found = verdict(spectrum) if spectrum is not None else None
    if found == "marginal":
        return found
    if found == "diverges" and slow_growth(predicted, spectrum) is None:
        return found
    if predicted.growing() is not None:
        return "diverges"
    if predicted.to_tolerance() is None:
        if predicted.levelled():
            return "exceeds-tolerance"  # the noise's floor is above the tolerance
        return "marginal" if found is None else "converges-slowly"
    if predicted.floor() > predicted.tolerance:
        return "exceeds-tolerance"
    if spectrum is not None and spectrum.drift is not None:
        return "drifts"
    return "converges"


def slow_growth(predicted: Forecast, spectrum: Spectrum | None) -> float | None:
    """The trials a divergence the arm feels would take to grow from where the predicted error
    settles to the tolerance, if more than ``HORIZON``; None for none, or a faster one."""
    if spectrum is None or verdict(spectrum) != "diverges":
        return None
    floor = predicted.floor()
    rho = spectrum.rho_felt
    if rho is None or not 0 < floor < predicted.tolerance:
        return None
    trials = math.log(predicted.tolerance / floor) / math.log(rho)
    return trials if trials > HORIZON else None


def _forecast_summary(predicted: Forecast, config: RunConfig, names: list[str]) -> dict:
    floor = predicted.floor()
    where = predicted.floor_at()
    return {
        "trials": [
            {"trial": t.trial, "max_error": t.max_error.tolist(),
             "peak_torque": t.peak_torque.tolist(),
             "saturated_ticks": [int(x) for x in t.saturated_ticks], "plan_source": t.plan_source,
             "abort": t.abort, "event": t.event}
            for t in predicted.trials
        ],
        "worst_error": predicted.worst().tolist(),
        "to_tolerance": predicted.to_tolerance(),
        "rate": predicted.rate(),
        "growing": predicted.growing(),
        "levelled": predicted.levelled(),
        "driven_by": [what for what, on in (("sensor noise", predicted.noisy),
                                            ("slow load", predicted.loaded)) if on],
        "floor": floor if math.isfinite(floor) else None,
        "floor_trial": None if where is None else where[0],
        "floor_joint": None if where is None else names[where[1]],
        "settle_deg": config.reset.settle_deg,
        "settle_velocity": config.reset.settle_velocity,
        "saturating_trials": predicted.saturating(),
        "torque_limit": predicted.torque_limit.tolist(),
        "joints": names,
        "seconds": predicted.seconds,
    }


def format_arm_check(report: dict, tolerance_deg: float) -> list[str]:
    """The report's lines for ``malc check`` (indented)."""
    f = report["forecast"]
    names = f["joints"]
    lines = [
        f"  plant: {report['plant']}",
        f"  hold: {report['hold']}",
        f"  predicted trials ({report['law']} law on the arm linearised along the path, the "
        "run's own learner and guard):",
    ]
    worst = np.degrees(f["worst_error"])
    shown = " ".join(f"{e:.3g}" for e in worst[:12]) + (" ..." if worst.size > 12 else "")
    lines.append(f"    max error per trial, deg: {shown}")
    end, rate = f["to_tolerance"], f["rate"]
    if end is not None and end > 0:
        lines.append(f"    error x{rate:.2f} per trial: within {tolerance_deg:g} deg after "
                     f"{end} update{'s' if end != 1 else ''}")
    elif end == 0:
        lines.append(f"    within {tolerance_deg:g} deg from the first trial")
    elif rate is not None:
        lines.append(f"    error x{rate:.2f} per trial: not within {tolerance_deg:g} deg in "
                     f"{len(f['trials'])} trials")
    if f.get("levelled"):
        recent = np.degrees(f["worst_error"][-2 * TREND_TRIALS:])
        driven = " and ".join({"sensor noise": "through the sensor's noise",
                               "slow load": "under the slow load"}[what]
                              for what in f["driven_by"])
        lines.append(f"    {driven} the error levels off over the tolerance: "
                     f"{recent.min():.3g}-{recent.max():.3g} deg over the last "
                     f"{recent.size} trials")
    if f["growing"] is not None:
        last = f["trials"][-1]["max_error"]
        lines.append(f"    GROWS: x{f['growing']:.3g} per trial over the last {2 * TREND_TRIALS} "
                     f"trials ({names[int(np.argmax(last))]} worst)")
    lines.extend(_event_lines(f["trials"], "    "))
    for t in f["trials"]:
        if t["abort"]:
            lines.append(f"    trial {t['trial']} ABORTS: {t['abort']} (the run would exit 3)")
    lines.extend(_torque_lines(f, names))
    lines.extend(_floor_lines(f, tolerance_deg))
    spectrum = report.get("map")
    if spectrum is not None:
        lines.extend(_map_lines(spectrum, report))
        if report.get("papers_law") is not None:
            papers = report["papers_law"]
            rho = papers["rho_felt"] if papers["rho_felt"] is not None else papers["rho"]
            lines.append(f"    the paper's law as published (no Q-filter, lead or projection): "
                         f"rho = {rho:.5f}, {papers['verdict']}")
    else:
        lines.append(f"  learning map: built for the mac law only (law {report['law']}); the "
                     "predicted trials are the law's own")
    lines.append(f"  verdict: {VERDICTS[report['verdict']]} ({report['seconds']:.1f} s)")
    return lines


VERDICTS = {
    "converges": "converges",
    "drifts": "converges (the plan drifts where the arm cannot feel it)",
    "converges-slowly": "converges, but not within the tolerance in the trials predicted",
    "exceeds-tolerance": "does NOT stay within the tolerance",
    "marginal": "MARGINAL: an error the law never corrects",
    "diverges": "DIVERGES",
    "aborts": "a trial ABORTS (exit 3)",
}


def _floor_lines(f: dict, tolerance_deg: float) -> list[str]:
    floor = f["floor"]
    if floor is None:
        return []
    degrees = math.degrees(floor)
    start = (f"each trial starts where the settle leaves it (within {f['settle_deg']:g} deg, "
             f"{f['settle_velocity']:g} rad/s)")
    if degrees <= tolerance_deg:
        return [f"    {start}: the error settles at up to {degrees:.3g} deg"]
    over = (f"    OVER the tolerance again: up to {degrees:.3g} deg on {f['floor_joint']} "
            f"(trial {f['floor_trial']}); ")
    driven = f.get("driven_by") or []
    if driven:  # what changes from trial to trial, which a law learning the last trial leaves
        what = " and ".join({"sensor noise": "reads other noise",
                             "slow load": "meets another load"}[d] for d in driven)
        return [over + f"each trial {what} than the last one, which the law learned"]
    return [over + f"{start}, and the law amplifies that start error"]


def _event_lines(trials: list[dict], indent: str) -> list[str]:
    """The guard's rollbacks and fallbacks, a line per kind, with the trials after which."""
    kinds: dict[str, list[int]] = {}
    for t in trials:
        if t["event"]:
            kinds.setdefault(t["event"], []).append(t["trial"])
    lines = []
    for event, after in kinds.items():
        listed = ", ".join(str(a) for a in after[:6]) + (", ..." if len(after) > 6 else "")
        lines.append(f"{indent}{event} after trial{'s' if len(after) > 1 else ''} {listed} "
                     f"({len(after)} in all; the run's guard)")
    return lines
def _torque_lines(f: dict, names: list[str]) -> list[str]:
    limit = np.asarray(f["torque_limit"])
    peaks = np.array([t["peak_torque"] for t in f["trials"]])
    share = peaks / limit
    worst_trial, worst_joint = np.unravel_index(int(np.argmax(share)), share.shape)
    peak = peaks[worst_trial, worst_joint]
    where = (f"{names[worst_joint]} {peak:.3g} of {limit[worst_joint]:g} N m "
             f"(trial {worst_trial})")
    saturating = f["saturating_trials"]
    if not saturating:
        return [f"    torque within the limits in every predicted trial: at most {where}"]
    span = (f"trial {saturating[0]}" if len(saturating) == 1
            else f"{len(saturating)} trials ({saturating[0]} to {saturating[-1]})")
    return [f"    SATURATES in {span}: {where}; predicted with the torque clamped as the "
            "driver clamps it"]


def _map_lines(spectrum: dict, report: dict) -> list[str]:
    rho = spectrum["rho_felt"]
    rho = spectrum["rho"] if rho is None else rho
    lines = [f"  learning map of the {report['law']} law about the last predicted plan "
             f"({report['ticks']} ticks x {report['joints']} joints):"]
    text = {
        "converges": f"converges: bounded for ever, x{rho:.3g} per trial once the error is small",
        "marginal": "marginal: an error the law never corrects",
        "diverges": "DIVERGES: the error grows without bound"
        + (f" on {', '.join(spectrum['diverging_joints'])}" if spectrum["diverging_joints"]
           else ""),
    }[spectrum["verdict"]]
    lines.append(f"    spectral radius on what the arm feels: {rho:.5f}: {text}")
    slow = report.get("slow_growth_trials")
    if slow is not None:
        lines.append(f"    so slowly that from where the error settles it would reach the "
                     f"tolerance after about {slow:,.0f} trials (not held against the run)")
    if spectrum["drift"] is not None:
        lines.append(
            f"    drift: x{spectrum['drift']:.6f} per trial along corrections the arm cannot feel "
            "(even at learning.max_drift_deg from the path their error stays under the "
            "tolerance): the plan moves, the error does not; not a divergence")
    return lines
