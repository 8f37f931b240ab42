"""The paper's convergence condition (14) estimated for linear plants, before anything moves.

A linear-plant config is a TOML file with one top-level ``[linear_plant]`` table::

    [linear_plant]
    duration = 1.0          # T, s
    rate_hz = 1000.0        # samples of the lifted system
    tolerance = 0.005       # eps, in the state's units
    s = [0.6, 0.6]          # diagonal of S, one per state
    x0 = [0.0, 0.0]         # xi0 (optional, zero by default)
    bandwidth_hz = 10.0     # errors checked: reachable, band-limited below this (optional)
    A  = [A0, A1, ...]      # A(t) = A0 + A1 t + ..., each Ai a list of rows (n x n)
    B  = [B0, ...]          # n x m
    AM = [...]              # the model (eq. 17)
    BM = [...]

``runtime/config/packaged/paper-example-1.toml`` is the paper's Example 1.

The estimate. Lifted over the trial's samples, one learning iteration maps the error
``e_k = xD - x_k`` to ``e_{k+1} = (I - L PM S) e_k`` (the proof of Theorem 1), with ``L`` the
sampled zero-initial-state response (eq. 11, the same RK4 and first-order hold as the examples'
plants) and ``PM`` the sampled inverse model (eq. 13, with the learner's own ``d/dt``). The
report's ``rho`` is the norm of ``I - L PM S`` (Euclidean over the samples, the discrete L2 norm
in time) on the errors a trial can actually have, and ``spectral_radius`` its asymptotic rate per
iteration. "Can actually have" means two restrictions, both needed for a meaningful number:

- reachable: every trial starts at ``xi0``, so ``e_k`` lies in the range of ``L`` (for Example 1,
  ``e^1`` is the integral of ``e^2``). On inconsistent vectors no input acts and the norm is >= 1
  whatever ``S`` is;
- smooth: inputs alternating at the sampling rate are invisible to the sampled plant (the hold
  averages them out, the central difference ignores them), so the full lifted operator always
  has eigenvalues near 1. The law, fed smooth errors, never excites them. The check uses the
  responses to the cosine inputs below ``bandwidth_hz``.

``L`` is applied only to those few inputs, never built in full: a check takes milliseconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.arm.models import LinearTimeVaryingInverse, PolynomialMatrix
from runtime.errors import ConfigError
from runtime.learning import time_derivative
from runtime.paper.plants import Hold, LinearTimeVaryingPlant
from runtime.paths.tasks import sample_times

TABLE = "linear_plant"
MAX_SAMPLES = 5000
REQUIRED = ("duration", "rate_hz", "tolerance", "s", "A", "B", "AM", "BM")
OPTIONAL = ("x0", "bandwidth_hz")
DEFAULT_BANDWIDTH_HZ = 10.0
MAX_MODES = 400
MAX_RESPONSE_VALUES = 20_000_000
"""Largest number of values the check's plant responses may hold (samples x states x modes x
inputs, 160 MB of floats): beyond it a linear plant is refused with one line, not allocated."""


@dataclass(frozen=True)
class LinearPlantSpec:
    """A validated ``[linear_plant]`` table: true plant, model, ``S`` and the sampling."""

    A: PolynomialMatrix
    B: PolynomialMatrix
    AM: PolynomialMatrix
    BM: PolynomialMatrix
    s: np.ndarray
    x0: np.ndarray
    duration: float
    rate_hz: float
    tolerance: float
    bandwidth_hz: float
    source: str

    @property
    def t(self) -> np.ndarray:
        return sample_times(self.duration, self.rate_hz)

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def states(self) -> int:
        return self.A.shape[0]


def is_linear_plant(data: dict) -> bool:
    """True when a parsed TOML document is a linear-plant config (a ``[linear_plant]`` table)."""
    return isinstance(data, dict) and TABLE in data


def linear_plant_data(name_or_path: str) -> dict | None:
    """The parsed TOML of a config path or packaged name if it is a linear-plant config.

    None when it exists but is a run config (for ``malc check`` to check it as one); a missing
    file or invalid TOML is a ``ConfigError``, as for a run config: the document is read by the
    one loader (``runtime.config.read_config_document``). An unknown packaged name is None.
    Example: ``linear_plant_data("paper-example-1")``.
    """
    from runtime.config import packaged_configs, read_config_document

    path = Path(name_or_path)
    if not (path.suffix == ".toml" or path.exists()) and name_or_path not in packaged_configs():
        return None
    data, _ = read_config_document(name_or_path)
    return data if is_linear_plant(data) else None


def _number(table: dict, key: str, source: str, positive: bool = True) -> float:
    value = table[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{source}: {TABLE}.{key}: must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise ConfigError(f"{source}: {TABLE}.{key}: must be > 0, got {value}")
    return float(value)


def _matrix(table: dict, key: str, source: str, shape: tuple[int | None, int | None]) -> Any:
    raw = table[key]
    try:
        coefficients = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(
            f"{source}: {TABLE}.{key}: must be a list of equally sized numeric matrices"
        ) from None
    if coefficients.ndim != 3:
        raise ConfigError(
            f"{source}: {TABLE}.{key}: must be a list over powers of t of matrices (rows of "
            f"numbers), got an array of {coefficients.ndim} dimensions"
        )
    for axis, want in enumerate(shape, start=1):
        if want is not None and coefficients.shape[axis] != want:
            rows, cols = ("any" if size is None else size for size in shape)
            raise ConfigError(
                f"{source}: {TABLE}.{key}: matrices must be {rows} x {cols}, "
                f"got {coefficients.shape[1]} x {coefficients.shape[2]}"
            )
    try:
        return PolynomialMatrix(coefficients)
    except ConfigError as exc:
        raise ConfigError(f"{source}: {TABLE}.{key}: {exc}") from None


def parse_linear_plant(data: dict | None, source: str = "<dict>") -> LinearPlantSpec:
    """Validate a parsed linear-plant config into a ``LinearPlantSpec`` (``ConfigError``)."""
    if not is_linear_plant(data or {}):
        raise ConfigError(f"{source}: not a linear-plant config (no [{TABLE}] table)")
    assert data is not None
    unknown = sorted(set(data) - {TABLE})
    if unknown:
        raise ConfigError(f"{source}: {unknown[0]}: unknown table beside [{TABLE}]")
    table = data[TABLE]
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: {TABLE}: must be a table")
    for key in sorted(table):
        if key not in REQUIRED + OPTIONAL:
            raise ConfigError(
                f"{source}: {TABLE}.{key}: unknown key (known: {', '.join(REQUIRED + OPTIONAL)})"
            )
    for key in REQUIRED:
        if key not in table:
            raise ConfigError(f"{source}: {TABLE}.{key}: missing")
    A = _matrix(table, "A", source, (None, None))
    n = A.shape[0]
    if A.shape != (n, n):
        raise ConfigError(f"{source}: {TABLE}.A: matrices must be square, got {A.shape}")
    B = _matrix(table, "B", source, (n, None))
    m = B.shape[1]
    AM = _matrix(table, "AM", source, (n, n))
    BM = _matrix(table, "BM", source, (n, m))
    s = _vector(table, "s", source, n)
    if np.any(s <= 0) or np.any(s > 1):
        raise ConfigError(f"{source}: {TABLE}.s: entries must be in (0, 1] (Remark 3)")
    x0 = _vector(table, "x0", source, n) if "x0" in table else np.zeros(n)
    spec = LinearPlantSpec(
        A=A,
        B=B,
        AM=AM,
        BM=BM,
        s=s,
        x0=x0,
        duration=_number(table, "duration", source),
        rate_hz=_number(table, "rate_hz", source),
        tolerance=_number(table, "tolerance", source),
        bandwidth_hz=(
            _number(table, "bandwidth_hz", source)
            if "bandwidth_hz" in table
            else DEFAULT_BANDWIDTH_HZ
        ),
        source=source,
    )
    if spec.bandwidth_hz >= spec.rate_hz / 2:
        raise ConfigError(
            f"{source}: {TABLE}.bandwidth_hz: must be below the Nyquist rate {spec.rate_hz / 2}"
        )
    spec.t  # noqa: B018 - validates duration against rate (at least two periods)
    samples = spec.duration * spec.rate_hz
    if samples > MAX_SAMPLES:
        raise ConfigError(
            f"{source}: {TABLE}: duration x rate_hz = {samples:.3g} samples; the lifted system "
            f"is checked on at most {MAX_SAMPLES} (its matrix grows with the square)"
        )
    inputs = spec.B.shape[1]
    modes = min(MAX_MODES, int(2 * spec.bandwidth_hz * spec.t[-1]) + 1)
    values = spec.t.shape[0] * spec.states * modes * inputs
    if values > MAX_RESPONSE_VALUES:
        raise ConfigError(
            f"{source}: {TABLE}: {spec.states} states and {inputs} inputs over "
            f"{spec.t.shape[0]} samples and {modes} modes is {values:.3g} values to simulate; "
            f"the check takes at most {MAX_RESPONSE_VALUES:.0e} (fewer states, inputs or "
            "samples, or a lower bandwidth_hz)"
        )
    return spec


def _vector(table: dict, key: str, source: str, n: int) -> np.ndarray:
    raw = table[key]
    if (
        not isinstance(raw, list)
        or len(raw) != n
        or not all(
            isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in raw
        )
    ):
        raise ConfigError(f"{source}: {TABLE}.{key}: must be a list of {n} finite numbers")
    return np.asarray(raw, dtype=np.float64)


def check_linear_plant(data: dict, source: str = "<dict>") -> dict:
    """Estimate condition (14) for a linear-plant config; the report ``format_check`` prints.

    Returns ``source``, ``rho`` (the norm of ``I - L PM S`` on reachable, band-limited errors),
    ``contracts`` (``rho < 1``: every iteration shrinks the error), ``spectral_radius`` (the
    asymptotic contraction per iteration; below 1 the law converges even if ``rho >= 1``),
    ``converges``, and the sampling used (``ticks``, ``rate_hz``, ``bandwidth_hz``, ``modes``),
    all for the input interpolated between samples as the paper's continuous input is; and
    ``zero_order_hold``: the same four figures with the input held for each sample, as a driver
    holds its commands.
    """
    spec = parse_linear_plant(data, source)
    report = {"source": source, **_lifted_condition(spec, "first-order", source)}
    held = _lifted_condition(spec, "zero-order", source)
    report["zero_order_hold"] = {key: held[key] for key in
                                 ("rho", "contracts", "spectral_radius", "converges")}
    return report


def _lifted_condition(spec: LinearPlantSpec, hold: Hold, source: str) -> dict:
    """``rho`` and the spectral radius of ``I - L PM S`` with the plant's input under ``hold``."""
    t, dt = spec.t, spec.period
    span = t[-1]
    plant = LinearTimeVaryingPlant(spec.A, spec.B, hold=hold)
    inverse = LinearTimeVaryingInverse.from_polynomials(spec.AM, spec.BM, t)
    m = spec.B.shape[1]
    modes = min(MAX_MODES, int(2 * spec.bandwidth_hz * span) + 1)
    # Smooth inputs: cosines of frequency j / (2 T) Hz, j < modes, on every input channel.
    cosines = np.cos(np.pi * np.outer(t / span, np.arange(modes)))  # (ticks, modes)
    # One input channel per batch column: column j m + c drives channel c with cosine j.
    inputs = np.einsum("tj,cd->tjcd", cosines, np.eye(m)).reshape(t.shape[0], modes * m, m)
    responses = plant.simulate(t, inputs)  # L (zero initial state) on each smooth input
    ticks, _, n = responses.shape
    lifted = _lift(responses)
    basis, r = np.linalg.qr(lifted)
    keep = np.abs(np.diag(r)) > 1e-9 * np.abs(np.diag(r)).max()
    basis = basis[:, keep]  # orthonormal basis of the reachable, smooth errors
    if basis.shape[1] == 0:
        raise ConfigError(f"{source}: no input reaches the state (B is zero): nothing to learn")
    errors = _unlift(basis, ticks, n)  # (ticks, n, k)
    scaled = spec.s[None, :, None] * errors
    corrections = inverse.inverse(scaled, time_derivative(scaled, dt))  # (ticks, m, k) = PM S e
    learned = plant.simulate(t, corrections.transpose(0, 2, 1))  # L PM S e
    image = basis - _lift(learned)  # (I - L PM S) e for each basis column
    rho = float(np.linalg.norm(image, 2))
    spectral_radius = float(np.abs(np.linalg.eigvals(basis.T @ image)).max())
    return {
        "rho": rho,
        "contracts": bool(rho < 1.0),
        "spectral_radius": spectral_radius,
        "converges": bool(spectral_radius < 1.0),
        "s": [float(v) for v in spec.s],
        "ticks": int(ticks),
        "rate_hz": spec.rate_hz,
        "bandwidth_hz": spec.bandwidth_hz,
        "modes": int(basis.shape[1]),
    }


def _lift(x: np.ndarray) -> np.ndarray:
    """(ticks, batch, n) trajectories to lifted columns (ticks * n, batch), time-major."""
    ticks, batch, n = x.shape
    return x.transpose(0, 2, 1).reshape(ticks * n, batch)


def _unlift(columns: np.ndarray, ticks: int, n: int) -> np.ndarray:
    return columns.reshape(ticks, n, columns.shape[1])


def format_check(report: dict) -> str:
    """The human report of ``check_linear_plant``: the estimate and whether it is below 1."""
    verdict = (
        "below 1: every iteration contracts the error"
        if report["contracts"]
        else "not below 1: the error need not shrink every iteration"
    )
    rate = "converges" if report["converges"] else "does NOT converge (asymptotic rate >= 1)"
    s = ", ".join(f"{v:g}" for v in report["s"])
    held = report["zero_order_hold"]
    held_rate = "converges" if held["converges"] else "does NOT converge"
    return "\n".join(
        [
            f"{report['source']}: linear plant, S = diag({s})",
            f"  condition (14): rho = ||I - L PM S|| = {report['rho']:.4f}, {verdict}",
            f"  asymptotic rate per iteration (spectral radius) = "
            f"{report['spectral_radius']:.4f}: {rate}",
            f"  with the input held for each sample, as a driver holds it: rho = "
            f"{held['rho']:.4f}, spectral radius {held['spectral_radius']:.4f}: {held_rate}",
            f"  lifted over {report['ticks']} samples at {report['rate_hz']:g} Hz, "
            f"{report['modes']} reachable error modes below {report['bandwidth_hz']:g} Hz; "
            "the input interpolated between samples, as the paper's is continuous",
        ]
    )
