"""The learning gain and Q-filter the prediction says work best: ``malc check CONFIG --tune``.

On an arm no one tuned the configured law can level off over its tolerance: on the Panda with
an unmodelled 1 kg payload and 2e-4 rad of sensor noise, the mac law at S = 0.95 with a 30 Hz
Q-filter learns each trial's noise into corrections that ring the lightly damped wrist through
the arm's coupled inertia, and the error scatters between 0.1 and 0.7 degrees. A lower learning
gain averages the noise over more trials; a lower Q-filter cut-off keeps the corrections' high
frequencies, and their torques, out. Both slow the way down and a cut-off too low cannot follow
the motion (the Panda's sixth joint then levels at 0.2 degrees), so the best pair is the arm's
own, and the check's prediction (``runtime.control.prediction``) is what can find it before
anything moves.

``tune_learning`` plays the same predicted run (the same plant, hold, settle, slow load and
sensor noise, drawn from the same seed, with the run's own guard) for each pair of a fraction
of the configured ``learning.s`` (``GAIN_FACTORS``; the mac law only: the other laws have no
S) and a ``learning.filter_hz`` (``cutoffs``), and ranks them by what a user asks of a run: to stay
within the tolerance, soonest; else the lowest level over the last trials. The figures are
predictions, as good as the check's plant (``runtime/learning/CHECK.md``, "Tuning").
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from runtime.errors import ConfigError

if TYPE_CHECKING:
    from drivers.base import DriverCapabilities
    from runtime.arm.models import ArmModel
    from runtime.config import RunConfig
    from runtime.control.prediction import Forecast
    from runtime.learning import Learner
    from runtime.trial import DesiredPath

GAIN_FACTORS = (1.0, 1.0 / 2.0, 1.0 / 3.0)
"""Fractions of the configured ``learning.s`` tried: the gain's effect on noise is the number of
trials it averages over, about 2/S - 1, so each step is a real difference (1, 3 and 5 trials at
S = 0.95), where a finer grid would rank the noise of single predictions."""

CUTOFF_FACTORS = (1.0, 1.0 / 2.0, 1.0 / 3.0, 1.0 / 6.0)
"""Fractions of the configured ``learning.filter_hz`` tried (30 Hz: 30, 15, 10 and 5 Hz)."""

UNFILTERED_CUTOFFS = (30.0, 10.0, 5.0)
"""The cut-offs tried besides none when the configured Q-filter is off."""

LEVEL_TRIALS = 10
"""The level a variant settles at: its worst error over this many last predicted trials."""

MARGIN = 0.8
"""A pair that levels off over the tolerance is called better than the configured one only below
this fraction of the configured pair's level: one prediction's noise moves a level by about
a tenth, and a change of settings should be worth making."""


def cutoffs(configured: float) -> list[float]:
    """The ``learning.filter_hz`` values tried, the configured one first (0: the filter off)."""
    if configured <= 0:
        return [0.0, *UNFILTERED_CUTOFFS]
    return [configured * f for f in CUTOFF_FACTORS]


@dataclass
class Variant:
    """One pair tried and what its predicted run does."""

    gain_factor: float
    s: list[float]
    filter_hz: float
    configured: bool  # the config's own pair
    worst: list[float] | None = None  # rad, the worst joint's max error per predicted trial
    level: float | None = None  # rad, the worst of the last LEVEL_TRIALS trials
    low: float | None = None  # rad, the best of those
    to_tolerance: int | None = None  # updates to the tolerance, None: not in the trials
    within: bool = False  # the last LEVEL_TRIALS trials all within the tolerance
    events: int = 0  # the guard's rollbacks, fallbacks and lowered gains
    abort: str | None = None  # the first predicted trial that crosses a safety limit, and why
    refused: str | None = None  # why the pair cannot be run (a cut-off the trial is too short for)
    seconds: float = 0.0

    def rank(self) -> tuple[float, ...]:
        """Sort key, best first: runnable, no abort, within the tolerance soonest, then the
        lowest level; the configured pair first among equals (a change must earn its place)."""
        if self.refused is not None or self.level is None:
            return (3.0, math.inf, math.inf, 1.0)
        if self.abort is not None:
            return (2.0, self.level, math.inf, 1.0)
        tie = 0.0 if self.configured else 1.0
        if self.within:
            to = math.inf if self.to_tolerance is None else float(self.to_tolerance)
            return (0.0, to, self.level, tie)
        return (1.0, self.level, math.inf, tie)

    def to_dict(self) -> dict[str, Any]:
        return {
            "gain_factor": self.gain_factor, "s": self.s, "filter_hz": self.filter_hz,
            "configured": self.configured, "worst_error": self.worst, "level": self.level,
            "low": self.low, "to_tolerance": self.to_tolerance, "within": self.within,
            "events": self.events, "abort": self.abort, "refused": self.refused,
            "seconds": self.seconds,
        }


def tune_learning(
    config: RunConfig,
    desired: DesiredPath,
    learner: Learner,
    *,
    plant: tuple[Any, np.ndarray | None, str],
    model: ArmModel | None = None,
    capabilities: DriverCapabilities | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Every pair of gain and cut-off predicted on the same arm, ranked (the module docstring).

    ``plant`` is ``plant_for(config)``, ``model`` the configured full model and ``capabilities``
    the driver's (``Preflight.plant``, ``.model``, ``.driver``); ``learner`` the run's own, of
    which each variant is a copy with another ``s`` and ``filter_hz`` (the rest of its set-up,
    the null space and the start response, does not depend on them). ``progress`` gets a line
    per variant.
    """
    from runtime.control.prediction import (
        FORECAST_TRIALS,
        Settle,
        forecast,
        sensor_noise,
        slow_load,
    )
    from runtime.learning.convergence import driver_hold, linear_arm
    from runtime.learning.guard import make_guard
    from runtime.learning.laws import zero_phase_lowpass

    started = time.perf_counter()
    plant_model, friction, _ = plant
    hold = driver_hold(config, capabilities)
    arm = linear_arm(plant_model, desired, friction)
    trials = min(FORECAST_TRIALS, config.learning.max_trials)
    # One settle, with the noise at its seed, copied for each variant: every variant's trials
    # start from the same settle and read through the same noise draws as far as they go alike.
    template = Settle(config, plant_model, friction, desired, hold, model, sensor_noise(config),
                      slow_load(config))
    names = list(config.arm.joints)
    configured_s = np.asarray(learner.s, dtype=float)
    hz_tried = cutoffs(learner.filter_hz)
    has_s = learner.law == "mac"
    variants = [
        Variant(factor, [float(x) for x in configured_s * factor] if has_s else [], float(hz),
                configured=factor == 1.0 and hz == hz_tried[0])
        for factor in (GAIN_FACTORS if has_s else (1.0,))
        for hz in hz_tried
    ]
    for number, variant in enumerate(variants, 1):
        begun = time.perf_counter()
        try:
            if variant.filter_hz > 0:  # refused as make_learner refuses it: too short a trial
                zero_phase_lowpass(np.zeros((desired.ticks, 1)), variant.filter_hz,
                                   1 / desired.period)
        except ConfigError as refused:
            variant.refused = str(refused).split(": ", 1)[-1]
        else:
            gains = np.asarray(variant.s) if has_s else learner.s
            gains.setflags(write=False)
            tried = dataclasses.replace(learner, s=gains, filter_hz=variant.filter_hz)
            settle = copy.deepcopy(template)
            guard = make_guard(config, tried, desired, names)
            _judge(variant, forecast(config, tried, guard, arm, hold, settle, trials),
                   config.learning.tolerance)
        variant.seconds = time.perf_counter() - begun
        if progress is not None:
            progress(f"tuning {number}/{len(variants)}: {_pair(variant)}: {_level(variant)} "
                     f"({variant.seconds:.1f} s)")
    ranked = sorted(variants, key=Variant.rank)
    best = ranked[0]
    configured = next(v for v in variants if v.configured)
    return {
        "variants": [v.to_dict() for v in variants],
        "best": best.to_dict(),
        "configured": configured.to_dict(),
        "better": _better(best, configured),
        "tolerance_deg": config.learning.tolerance_deg,
        "trials": trials,
        "level_trials": LEVEL_TRIALS,
        "seconds": time.perf_counter() - started,
    }


def _judge(variant: Variant, predicted: Forecast, tolerance: float) -> None:
    """Fill ``variant``'s figures from its predicted run."""
    worst = predicted.worst()
    last = worst[-LEVEL_TRIALS:]
    variant.worst = worst.tolist()
    variant.level, variant.low = float(last.max()), float(last.min())
    variant.to_tolerance = predicted.to_tolerance()
    variant.within = variant.level <= tolerance
    variant.events = sum(t.event is not None for t in predicted.trials)
    aborted = [t for t in predicted.trials if t.abort is not None]
    if aborted:
        variant.abort = f"trial {aborted[0].trial}: {aborted[0].abort}"


def _better(best: Variant, configured: Variant) -> bool:
    """Whether ``best`` is worth the change from ``configured`` (``MARGIN``)."""
    if best is configured or best.level is None:
        return False
    if best.abort is not None:
        return False
    if configured.level is None or configured.abort is not None:
        return True
    if best.within and not configured.within:
        return True
    if best.within:
        return (best.to_tolerance is not None and configured.to_tolerance is not None
                and best.to_tolerance < configured.to_tolerance)
    return not configured.within and best.level < MARGIN * configured.level


def _pair(v: Variant) -> str:
    """The pair in a line's words; a law without S (``s`` empty) by its cut-off alone."""
    hz = f"{v.filter_hz:.3g} Hz" if v.filter_hz > 0 else "no Q-filter"
    if not v.s:
        return hz
    return f"S x{_fraction(v.gain_factor)} ({_gains(v.s)}), {hz}"


def _fraction(factor: float) -> str:
    return "1" if factor == 1.0 else f"1/{round(1 / factor)}"


def _gains(s: list[float]) -> str:
    unique = sorted(set(round(x, 4) for x in s))
    return f"{unique[0]:.3g}" if len(unique) == 1 else "/".join(f"{x:.3g}" for x in s)


def _level(v: Variant) -> str:
    if v.refused is not None:
        return f"not tried ({v.refused})"
    if v.abort is not None:
        return f"ABORTS in {v.abort}"
    assert v.level is not None and v.low is not None
    text = f"{math.degrees(v.low):.3g}-{math.degrees(v.level):.3g} deg"
    if v.within:
        text += (f", within the tolerance after {v.to_tolerance} "
                 f"update{'s' if v.to_tolerance != 1 else ''}")
    if v.events:
        text += f"; the guard stepped in {v.events} time{'s' if v.events != 1 else ''}"
    return text


def format_tuning(report: dict[str, Any]) -> list[str]:
    """The tuning's lines for ``malc check`` (indented): each pair, the best, and the TOML."""
    variants = [_from_dict(v) for v in report["variants"]]
    lines = [f"  tuning: the same prediction for each learning gain and Q-filter "
             f"({len(variants)} pairs, {report['seconds']:.0f} s); the worst joint's max error "
             f"over the last {report['level_trials']} of {report['trials']} predicted trials:"]
    for v in variants:
        mark = "  (configured)" if v.configured else ""
        lines.append(f"    {_pair(v):<36} {_level(v)}{mark}")
    best = _from_dict(report["best"])
    if not report["better"]:
        lines.append("    best: the configured gain and Q-filter")
        return lines
    lines.append(f"    best: {_pair(best)}; in the config:")
    lines.append("      [learning]")
    if best.gain_factor != 1.0:
        unique = sorted(set(round(x, 4) for x in best.s))
        value = f"{unique[0]:g}" if len(unique) == 1 else "[" + ", ".join(
            f"{round(x, 4):g}" for x in best.s) + "]"
        lines.append(f"      s = {value}")
    if best.filter_hz != report["configured"]["filter_hz"]:
        lines.append(f"      filter_hz = {best.filter_hz:.4g}")
    return lines


def _from_dict(d: dict[str, Any]) -> Variant:
    return Variant(d["gain_factor"], d["s"], d["filter_hz"], d["configured"], d["worst_error"],
                   d["level"], d["low"], d["to_tolerance"], d["within"], d["events"],
                   d["abort"], d["refused"], d["seconds"])
