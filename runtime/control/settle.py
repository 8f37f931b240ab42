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
        # One real-time section for the whole hold: chunks follow each other without a gap.
        with self.player.section():
            for _ in range(chunks):
                plan, path = self.player.hold_plan(q_hold, qd_hold, kp, kd, self.hold_bias)
                record = Record.allocate(plan, path)
                loop.play(record, self.safety)
                if not record.complete:
                    return f"settle: {record.abort_reason}"
                # Judge the end of the chunk by its mean, so sensor noise cannot defeat it.
                error = start - record.q[tail].mean(axis=0)
                speed = np.abs(record.qd[tail].mean(axis=0))
                if np.all(np.abs(error) <= tolerance) and np.all(speed <= cfg.settle_velocity):
                    return None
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
