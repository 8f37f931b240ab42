"""The reset before each trial: a ruckig move back to the start state, then a settle hold.

The settle hold is what makes ILC's first assumption (the same initial state every trial) true
on a real arm: the arm holds xi0 with the reset gains while a static-error integrator adjusts
the hold torque every ``SETTLE_CHUNK_S``, so gravity and friction are taken up without an exact
model, until the start error and speed are under the configured thresholds.

The integrator's gain comes from the hold's stability margin. A joint of inertia ``I`` held by
``kp, kd`` with an integral gain ``ki`` is ``I s^3 + kd s^2 + kp s + ki``, stable only while
``ki < kd kp / I`` (Routh). The integrator runs at an eighth of that bound (``SETTLE_MARGIN``,
with the modelled inertia, which Table I's model underestimates by half): per chunk of ``T``
seconds, ``bias += g kp e`` with ``g = kd T / (8 I)``, capped at 1. Chunks are short (20 ms)
so that the sampled integrator adds little phase lag. A lightly damped hold (MIT motors allow
only kd <= 5) thus integrates slowly instead of winding up on its own oscillation.

The integrator stops where the error first crosses ``settle_deg``, so left alone every trial
would start at about the threshold, on the side it came from, and the threshold would be the
floor of the learned error (0.035 degrees on the default arm at ``settle_deg = 0.05``), and
the threshold is often met mid-swing, the hold still ringing. So once inside the threshold the
settle trims (``reset.trim``): it leaves the bias alone until the hold has come to rest (four of
its time constants ``2 I / kd``, twice over for the model's inertia), then the error left is
static, the bias the hold misses over its stiffness, and it goes in whole, ``bias += kp e``,
judged on the chunk's mean; the hold comes to rest again and must be inside the threshold once
more. A joint whose hold takes longer than ``TRIM_WAIT_S`` to come to rest (the Panda's wrist,
kd = 1 on 0.7 kg m^2) is left to the integrator.
"""

from __future__ import annotations

import math

import numpy as np

from runtime.arm.models import ArmModel, holding_torque, joint_inertia
from runtime.config import RunConfig
from runtime.control.player import Player
from runtime.control.safety import SafetyMonitor
from runtime.paths import motion
from runtime.trial import Record

SETTLE_CHUNK_S = 0.02
"""The settle holds in chunks this long (s); the integrator steps once per chunk."""
SETTLE_MARGIN = 8.0
"""The integrator's gain is this fraction of the hold's stability bound (Routh)."""
TRIM_WAIT_S = 1.0
"""The longest a joint's hold may take to come to rest for the settle to trim it, s."""


def trimmed(inertia: np.ndarray, kd: np.ndarray) -> tuple[np.ndarray, int]:
    """Which joints the settle trims, and how many chunks it waits for them to come to rest.

    ``inertia`` (kg m^2, the model's at the start) and the hold's ``kd`` (N m s/rad) per joint.
    A joint's hold comes to rest after its bias is trimmed in four time constants 2 I / kd,
    doubled for the model's inertia (Table I's is half the arm's). Joints slower than
    ``TRIM_WAIT_S`` are not trimmed (a lightly damped wrist rings for seconds); the wait is the
    slowest trimmed joint's, in chunks. ``runtime.control.prediction`` plays the same rule.
    """
    settling = 2.0 * 4.0 * 2.0 * inertia / np.maximum(kd, 1e-12)
    joints = (kd > 0) & (settling <= TRIM_WAIT_S)
    slowest = float(settling[joints].max(initial=0.0))
    return joints, math.ceil(slowest / SETTLE_CHUNK_S)


class Settle:
    """The reset move and the settle hold at the start state ``start`` (rad).

    ``model`` is the arm with every term (``runtime.arm.models.full_model``), built once per run.
    ``hold_bias`` (N m) is the hold's feedforward: the model's holding torque at the start,
    plus what the integrator has found the model misses; it is kept from one reset to the next,
    so later settles start where the last one ended. ``model_hold`` is the model's part.
    """

    def __init__(
        self, config: RunConfig, player: Player, start: np.ndarray, safety: SafetyMonitor,
        model: ArmModel,
    ) -> None:
        self.config = config
        self.player = player
        self.start = start
        self.safety = safety
        self.model = model
        self.model_hold = holding_torque(model, start)
        self.hold_bias = self.model_hold.copy()
        inertia = joint_inertia(model, start)
        kd = np.asarray(config.reset.kd, float)
        self.gain = np.minimum(1.0, kd * SETTLE_CHUNK_S / (SETTLE_MARGIN * inertia))
        self.trimmed_joints, self.trim_chunks = trimmed(inertia, kd)

    def reset(self) -> str | None:
        """Move to the start state and settle there. None on success, else why it failed."""
        cfg = self.config.reset
        state = self.player.current_state()
        _, q, qd, _ = motion.move_to(
            state.q.copy(),
            state.qd.copy(),
            self.start,
            np.asarray(cfg.velocity),
            np.asarray(cfg.acceleration),
            np.asarray(cfg.jerk),
            self.config.loop.rate_hz,
        )
        kp, kd = np.asarray(cfg.kp, float), np.asarray(cfg.kd, float)
        plan, path = self.player.hold_plan(q, qd, kp, kd, self.hold_bias)
        record = self.player.play(Record.allocate(plan, path), reference=q, safety=self.safety)
        if not record.complete:
            return f"reset move: {record.abort_reason}"
        return self.settle(kp)

    def settle(self, kp: np.ndarray) -> str | None:
        """Hold the start state with the reset gains until it is reached and still."""
        cfg = self.config.reset
        start = self.start
        ticks = max(2, round(SETTLE_CHUNK_S * self.config.loop.rate_hz))
        q_hold = np.broadcast_to(start, (ticks, start.shape[0])).copy()
        qd_hold = np.zeros_like(q_hold)
        kd = np.asarray(cfg.kd, float)
        tolerance = math.radians(cfg.settle_deg)
        tail = slice(-max(1, ticks // 4), None)
        chunks = math.ceil(cfg.settle_timeout / SETTLE_CHUNK_S)
        loop = self.player.loop
        # The trim (module docstring): 0 integrating, 1 coming to rest, 2 trimmed.
        stage = 0 if cfg.trim and self.trim_chunks else 2
        wait = 0
        # One real-time section for the whole hold: chunks follow each other without a gap.
        with self.player.section():
            for _ in range(chunks):
                plan, path = self.player.hold_plan(q_hold, qd_hold, kp, kd, self.hold_bias)
                record = Record.allocate(plan, path)
                loop.play(record, self.safety)
                if not record.complete:
                    return f"settle: {record.abort_reason}"
                if wait > 0:  # the hold coming to rest, its bias left alone
                    wait -= 1
                    if wait == 0 and stage == 1:
                        # At rest the error left is static: the bias the hold misses, over its
                        # stiffness. It goes in whole (nothing winds up at rest), judged on the
                        # chunk's mean, and the hold comes to rest once more.
                        static = start - record.q.mean(axis=0)
                        self.hold_bias = self.hold_bias + self.trimmed_joints * kp * static
                        stage, wait = 2, self.trim_chunks
                    continue
                # Judge the end of the chunk by its mean, so sensor noise cannot defeat it.
                error = start - record.q[tail].mean(axis=0)
                speed = np.abs(record.qd[tail].mean(axis=0))
                if np.all(np.abs(error) <= tolerance) and np.all(speed <= cfg.settle_velocity):
                    if stage == 2:
                        return None
                    # Inside the threshold, but perhaps mid-swing: let the hold come to rest
                    # before the trim.
                    stage, wait = 1, self.trim_chunks
                    continue
                # Integral action on the static error, at a gain the hold takes without
                # winding up (module docstring).
                self.hold_bias = self.hold_bias + self.gain * kp * error
        worst = float(np.degrees(np.abs(start - self.player.current_state().q).max()))
        return (
            f"did not settle at the start state within {cfg.settle_timeout:g} s "
            f"(error {worst:.3g} deg, threshold {cfg.settle_deg:g} deg)"
        )

    def bias_at(self, q: np.ndarray) -> np.ndarray:
        """The torque that holds the arm at rest at ``q``: the model's (gravity) there, plus what
        the integrator found the model misses at the start state (N m)."""
        model: np.ndarray = holding_torque(self.model, q)
        return model + (self.hold_bias - self.model_hold)
