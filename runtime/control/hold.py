"""Whether each joint's hold is stable in discrete time, checked before anything moves.

A driver does not apply the impedance law ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff``
continuously: the ``sim`` driver (and the CAN emulator's arm behind its motors) applies it at
every physics step of PyBullet's semi-implicit Euler, from the state at the start of the step;
an MIT motor computes it at its own inner rate from sampled position and velocity and holds the
torque until the next sample. Either way the hold is a discrete system, and a damping that is
large against a joint's inertia makes it unstable however well it would damp in continuous
time: an xArm6's last joint (7.97e-5 kg m^2) with ``kd = 1`` at the sim's 0.25 ms step grows by
a factor of about 2 every step and reaches 20 rad/s in three ticks.

The exact regions (one joint of inertia ``m``, step ``h``, ``a = h kd / m``, ``b = h^2 kp / m``;
``runtime/learning/CHECK.md`` derives them):

- semi-implicit Euler (the sim): stable if and only if ``b > 0``, ``a > 0`` and ``2 a + b < 4``,
  so ``kd < 2 m / h - h kp / 2``;
- a sampled PD with the torque held (an MIT motor's inner loop): ``b > 0`` and ``b / 2 < a < 2``,
  so ``h kp / 2 < kd < 2 m / h``;
- the same law computed on a state one step old (the ``cia402-can`` driver's law, once per
  control period on the last SYNC's state, ``control_delay_periods = 1``): about half the
  damping, ``kd < m / h`` for a small ``kp``; found on the map, with no closed form kept.

An arm's joints are coupled through its mass matrix ``M(q)``, so the check takes the coupled map
of one step, ``x+ = Phi(q) x`` for the state ``x = (q, qd)``, at the start of the task and along
its path, and its spectral radius at the worst pose; the largest stable gain of a joint is found
on that coupled map (bisection, the other gains as configured), and a joint's inertia is the
diagonal of ``M`` where it is smallest. Every hold the run uses is checked: the trial's (the
learner's ``kp, kd``), the reset move's, the settle's and the brake's (``reset.kp, kd``) and the
damped stop's (``kp = 0``, ``safety.damping_kd``); the sim's viscous joint friction, applied at
every step like ``kd``, counts as damping. Gravity's and the velocity terms' gradients are left
out: at the step's rate they are small beside ``kp`` and ``kd``.

A hold is refused when its free motion grows faster than ``GROWTH_PER_S`` (it doubles within a
second): slower growth (a sampled stiffness with next to no damping, 1.6 % per second on the
default arm) is what any friction of a real joint absorbs, and refusing it would refuse
``kd = 0``. The message gives the largest stable gain and, with ``MARGIN``, the value to use.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from runtime.errors import ConfigError
from runtime.learning.convergence import HoldIntegration, integration_for

if TYPE_CHECKING:
    from drivers.base import DriverCapabilities
    from runtime.arm.models import ArmModel
    from runtime.config import RunConfig
    from runtime.trial import DesiredPath

GROWTH_PER_S = 2.0
"""A hold whose free motion grows by more than this factor in one second is refused."""

MARGIN = 2.0
"""The factor under the largest stable gain a refusal suggests: the URDF's or the model's
inertia is a guess (a tool, a cable, a motor's rotor change it), and a hold near the edge of
its region rings at the step's rate for a long time before it decays."""

EDGE = 1.0 + 1e-9
"""A one-joint map of at most this spectral radius is stable (``_delayed_bounds``)."""

POSES = 200
"""Poses along the path at which the coupled map is taken (the start among them)."""


def step_map(
    mass: np.ndarray, kp: np.ndarray, kd: np.ndarray, integration: HoldIntegration
) -> np.ndarray:
    """The hold's map over one step, ``(dq, dqd)+ = Phi (dq, dqd)``, at each pose.

    ``mass`` (poses, n, n) kg m^2; ``kp`` (n,) N m/rad and ``kd`` (n,) N m s/rad (or (..., n) for
    several gain sets at once, broadcast against the poses). Returns (..., 2n, 2n).
    """
    h = integration.step
    n = mass.shape[-1]
    inverse = np.linalg.inv(mass)
    stiffness = inverse * np.asarray(kp)[..., None, :]  # M^-1 Kp
    damping = inverse * np.asarray(kd)[..., None, :]  # M^-1 Kd
    eye = np.broadcast_to(np.eye(n), stiffness.shape)
    # The velocity's update is the same for both: qd+ = qd - h M^-1 (Kp q + Kd qd).
    v_q, v_v = -h * stiffness, eye - h * damping
    if integration.kind == "semi-implicit-euler":
        # q+ = q + h qd+ (PyBullet integrates the position with the new velocity)
        q_q, q_v = eye + h * v_q, h * v_v
    else:
        # the torque held over the step on a rigid body: q+ = q + h qd + h^2/2 qdd
        q_q, q_v = eye - 0.5 * h * h * stiffness, h * eye - 0.5 * h * h * damping
    top = np.concatenate([q_q, q_v], axis=-1)
    bottom = np.concatenate([v_q, v_v], axis=-1)
    phi: np.ndarray = np.concatenate([top, bottom], axis=-2)
    if not integration.delay:
        return phi
    # The law acts on the state ``delay`` steps old: the state stacked with its past, the
    # gains' part of ``phi`` (``phi`` less the free motion) moved onto the oldest.
    m = 2 * n
    free = np.zeros_like(phi)
    free[..., :n, :n] = free[..., n:, n:] = eye
    free[..., :n, n:] = h * eye
    law = phi - free
    size = m * (integration.delay + 1)
    delayed = np.zeros((*phi.shape[:-2], size, size))
    delayed[..., :m, :m] = free
    delayed[..., :m, size - m:] += law
    for k in range(integration.delay):  # the past shifts down one step
        delayed[..., (k + 1) * m:(k + 2) * m, k * m:(k + 1) * m] = np.eye(m)
    return delayed


def spectral_radii(phi: np.ndarray) -> np.ndarray:
    """The spectral radius of each map in ``phi`` (..., m, m)."""
    radii: np.ndarray = np.abs(np.linalg.eigvals(phi)).max(axis=-1)
    return radii


def single_joint_bounds(
    inertia: float, kp: float, integration: HoldIntegration
) -> tuple[float, float]:
    """The stable range ``(kd_min, kd_max)`` of one joint's damping, closed form.

    ``kd_min`` is 0 for the sim (any positive damping) and ``h kp / 2`` for a sampled PD;
    ``kd_max`` is ``2 m / h - h kp / 2`` and ``2 m / h`` (module docstring).
    """
    h = integration.step
    if integration.delay:
        return _delayed_bounds(inertia, kp, integration)
    if integration.kind == "semi-implicit-euler":
        return 0.0, 2.0 * inertia / h - h * kp / 2.0
    return h * kp / 2.0, 2.0 * inertia / h


def _delayed_bounds(
    inertia: float, kp: float, integration: HoldIntegration
) -> tuple[float, float]:
    """The stable range of one joint's damping on a delayed law, found on its map: the most
    stable damping on a log grid up to four times the undelayed edge, then each edge by
    bisection; ``(0, 0)`` when no damping is stable. Without stiffness the position's own
    eigenvalue is 1 whatever the damping (the hold does not pull back, nor does it grow), so
    "stable" is a radius at most 1 to rounding."""
    mass, gain = np.array([[[inertia]]]), np.array([kp])

    def radius(kd: float) -> float:
        return float(spectral_radii(step_map(mass, gain, np.array([kd]), integration))[0])

    top = 8.0 * inertia / integration.step
    grid = np.geomspace(top * 1e-9, top, 200)
    radii = np.array([radius(kd) for kd in grid])
    best = int(radii.argmin())
    if radii[best] > EDGE:
        return 0.0, 0.0

    def edge(stable: float, unstable: float) -> float:
        for _ in range(60):
            middle = 0.5 * (stable + unstable)
            if radius(middle) <= EDGE:
                stable = middle
            else:
                unstable = middle
        return stable

    low = edge(float(grid[best]), 0.0) if radius(0.0) > EDGE else 0.0
    return low, edge(float(grid[best]), top)


@dataclass(frozen=True)
class UnstableHold:
    """One joint of one hold outside its stable region."""

    hold: str  # "learning", "reset" or "damped stop"
    joint: str
    key: str  # the config key of the gain to change, e.g. "learning.kd[5]"
    gain: str  # "kd" or "kp"
    value: float
    largest: float  # the largest stable value of this gain, the others as configured
    inertia: float  # the joint's smallest diagonal of M along the path, kg m^2
    growth_per_step: float

    @property
    def suggested(self) -> float:
        return self.largest / MARGIN

    def describe(self, where: str) -> str:
        """One line: the key, the joint, its inertia, the gain and the largest stable gain."""
        unit = "N m s/rad" if self.gain == "kd" else "N m/rad"
        return (
            f"{self.key}: the {self.hold} hold of {self.joint} is unstable at {where}: "
            f"{self.gain} {self.value:g} {unit} against its inertia {self.inertia:.3g} kg m^2 "
            f"grows x{self.growth_per_step:.3g} per step; the largest stable {self.gain} is "
            f"{self.largest:.3g} {unit}, use at most {self.suggested:.3g} (a margin of "
            f"{MARGIN:g})"
        )


@dataclass
class HoldReport:
    """Every hold's worst growth per step, and the joints outside their region."""

    integration: HoldIntegration | None
    holds: dict[str, dict] = field(default_factory=dict)
    unstable: list[UnstableHold] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {
            "integration": None if self.integration is None else {
                "kind": self.integration.kind, "step_s": self.integration.step,
                "what": self.integration.what, "delay_steps": self.integration.delay},
            "holds": self.holds,
            "unstable": [vars(u) | {"suggested": u.suggested} for u in self.unstable],
        }


class HoldUnstable(ConfigError):
    """A hold the driver's integration makes unstable: refused before anything moves."""


def hold_gains(config: RunConfig) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """The holds a run uses: name -> (config section of the gains, kp, kd)."""
    learning, reset, safety = config.learning, config.reset, config.safety
    return {
        "learning": ("learning", np.asarray(learning.kp, float), np.asarray(learning.kd, float)),
        "reset": ("reset", np.asarray(reset.kp, float), np.asarray(reset.kd, float)),
        "damped stop": ("safety", np.zeros(config.joints), np.asarray(safety.damping_kd, float)),
    }


def poses(desired: DesiredPath, count: int = POSES) -> np.ndarray:
    """The start and up to ``count`` poses evenly along the path, (k, n)."""
    ticks = desired.ticks
    index = np.unique(np.linspace(0, ticks - 1, min(count, ticks)).round().astype(int))
    picked: np.ndarray = desired.q[index]
    return picked


def mass_matrices(model: ArmModel, q: np.ndarray) -> np.ndarray:
    """Mass matrices (k, n, n) at poses ``q`` (k, n) by inverse dynamics, batched."""
    k, n = q.shape
    stacked_q = np.tile(q, (n + 1, 1))
    qdd = np.zeros_like(stacked_q)
    for j in range(n):
        qdd[(j + 1) * k:(j + 2) * k, j] = 1.0
    tau = model.inverse_dynamics(stacked_q, np.zeros_like(stacked_q), qdd).reshape(n + 1, k, n)
    mass: np.ndarray = np.moveaxis(tau[1:] - tau[:1], 0, -1)  # [k, row, column]
    return mass


def check_holds(
    config: RunConfig,
    desired: DesiredPath,
    plant: ArmModel,
    friction: np.ndarray | None = None,
    capabilities: DriverCapabilities | None = None,
) -> HoldReport:
    """Each hold's stability on ``plant`` along ``desired`` for ``config``'s driver.

    ``plant``: the arm the driver moves (``runtime.learning.convergence.plant_for``);
    ``friction``: its viscous joint friction, N m s/rad, applied at every step like ``kd``;
    ``capabilities``: the built driver's, which say where its law runs (``integration_for``).
    """
    integration = integration_for(config, capabilities)
    report = HoldReport(integration)
    if integration is None:
        return report
    masses = mass_matrices(plant, poses(desired))
    if not np.all(np.linalg.eigvalsh((masses + np.swapaxes(masses, -1, -2)) / 2) > 0):
        raise ConfigError("the arm's mass matrix is not positive definite along the path: "
                          "check the URDF's inertias")
    inertia = np.diagonal(masses, axis1=-2, axis2=-1).min(axis=0)
    viscous = np.zeros(config.joints) if friction is None else np.asarray(friction, float)
    limit = GROWTH_PER_S ** integration.step
    names = list(config.arm.joints)
    for hold, (section, kp, kd) in hold_gains(config).items():
        radius = _worst_radius(masses, kp, kd + viscous, integration)
        report.holds[hold] = {
            "growth_per_step": radius, "stable": radius <= limit,
            "joints": [{"joint": name, "inertia": float(inertia[j]), "kp": float(kp[j]),
                        "kd": float(kd[j]),
                        "kd_max_alone": float(single_joint_bounds(
                            float(inertia[j]), float(kp[j]), integration)[1] - viscous[j])}
                       for j, name in enumerate(names)],
        }
        if radius <= limit:
            continue
        kd_key = f"{section}.{'damping_kd' if hold == 'damped stop' else 'kd'}"
        before = len(report.unstable)
        for j, name in enumerate(names):
            found = _largest_stable(masses, kp, kd, viscous, j, integration, limit,
                                    float(inertia[j]))
            if found is None:
                continue
            gain, largest = found
            key = kd_key if gain == "kd" else f"{section}.{gain}"
            report.unstable.append(UnstableHold(
                hold=hold, joint=name, key=f"{key}[{j}]", gain=gain,
                value=float(kd[j] if gain == "kd" else kp[j]), largest=largest,
                inertia=float(inertia[j]), growth_per_step=radius,
            ))
        if len(report.unstable) == before:
            # No one joint's gain alone makes it stable (several are past their edge): each
            # joint past its own edge, or the nearest to it, with the edge it has alone.
            alone = [joint["kd_max_alone"] for joint in report.holds[hold]["joints"]]
            share = [kd[j] / max(alone[j], 1e-300) for j in range(len(names))]
            past = [j for j in range(len(names)) if share[j] >= 1.0] or [int(np.argmax(share))]
            for j in past:
                report.unstable.append(UnstableHold(
                    hold=hold, joint=names[j], key=f"{kd_key}[{j}]", gain="kd",
                    value=float(kd[j]), largest=float(max(alone[j], 0.0)),
                    inertia=float(inertia[j]), growth_per_step=radius,
                ))
    return report


def _worst_radius(
    masses: np.ndarray, kp: np.ndarray, damping: np.ndarray, integration: HoldIntegration
) -> float:
    return float(spectral_radii(step_map(masses, kp, damping, integration)).max())


def _largest_stable(
    masses: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
    viscous: np.ndarray,
    j: int,
    integration: HoldIntegration,
    limit: float,
    inertia: float,
) -> tuple[str, float] | None:
    """The gain of joint ``j`` (``kd``, else ``kp``) whose lowering alone makes the hold stable,
    and its largest stable value on the coupled map (bisection, every other gain as
    configured); None when neither does (another joint's gain is the cause)."""
    for gain in ("kd", "kp"):
        current = float((kd if gain == "kd" else kp)[j])
        low_kd, high_kd = single_joint_bounds(inertia, float(kp[j]), integration)
        # Start inside the joint's own region (near its lower edge, where the coupling
        # matters least); a kp search starts at no stiffness.
        start = low_kd + 0.01 * (high_kd - low_kd) if gain == "kd" else 0.0
        if current <= start or (gain == "kd" and high_kd <= low_kd):
            continue

        def stable(value: float, gain: str = gain) -> bool:
            kp_, kd_ = kp.copy(), kd.copy()
            (kd_ if gain == "kd" else kp_)[j] = value
            return _worst_radius(masses, kp_, kd_ + viscous, integration) <= limit

        if not stable(start):
            continue
        low, high = start, current
        while high - low > 1e-9 * high:
            middle = 0.5 * (low + high)
            if stable(middle):
                low = middle
            else:
                high = middle
        return gain, low
    return None


def refuse_unstable(report: HoldReport) -> None:
    """Raise ``HoldUnstable`` (exit 2, one line) for the worst unstable hold in ``report``,
    naming the other keys that need the same change."""
    if not report.unstable:
        return
    worst = max(report.unstable, key=lambda u: u.value / max(u.largest, 1e-300))
    others = [u.key for u in report.unstable if u is not worst]
    more = f" (so are {', '.join(others)})" if others else ""
    where = report.integration.what if report.integration is not None else "the driver"
    raise HoldUnstable(worst.describe(where) + more)
