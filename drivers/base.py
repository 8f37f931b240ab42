"""The driver contract: the types a driver and the runtime share, and the base class.

A driver depends on this contract only (``drivers.base``, ``drivers.errors``,
``drivers.settings``, and ``drivers.urdf.pybullet_tools`` for PyBullet arms), never on the runtime:
it is built from its own settings (``settings_type``, the ``[driver.<table>]`` of a run file,
parsed after the registry found the driver) and an ``ArmDescription`` (joints, limits, rate,
plane), and it says what it can carry (``capabilities``: gain and torque ranges) so that the
runtime checks the learner's and the reset's gains against them before anything moves.

A driver plays per-joint commands ``(q_ref, qd_ref, kp, kd, tau_ff)``, the MIT motor's own
command, and applies ``tau = kp (q_ref - q) + kd (qd_ref - qd) + tau_ff`` at its own inner rate,
clamped to the torque limit. It reports the measured state ``(q, qd, tau)``.

Lifecycle::

    open() -> enable() -> { read(), write() } per tick -> disable() -> close()

``close()`` may be called twice, also after an exception, and always leaves the arm safe
(disabled: zero torque, or damping where the hardware offers it). The context manager opens on
entry and closes on exit. Subclasses fill the narrow hooks ``_open``, ``_enable``, ``_read``,
``_write``, ``_disable``, ``_close``; they never need to repeat the lifecycle bookkeeping.

A fault (a silent motor, an error code) is raised by the ``write`` that found it, and the driver
then keeps commanding what it still can, so the caller can brake the arm through it: ``fault``
says why, ``lost_joints`` which joints it no longer controls (the driver damps them itself, or
asks the drive to stop them), and ``unmeasured_joints`` which of those it no longer measures
either. The two differ: a motor that stops answering is lost and unmeasured (its last reading is
kept, stale), while a motor whose controller reports an error but still answers (an MIT reply
with an error code carries its position, speed and torque; a CiA 402 drive in FAULT still sends
its TPDOs) is lost but measured: ``read`` gives its true state, so the caller sees a lost joint
still moving and can say how fast it was let go. Later writes do not raise the same fault again.
Only a driver that can command nothing at all any more (its bus is gone) raises on every write.

What a reading can resolve is a capability too: ``DriverCapabilities.velocity_resolution`` and
``position_resolution`` (one count of the sensor's field at each joint, through its gear; 0 for
an exact simulation), so that the caller never asks a reading for a speed finer than it carries
(the stop's rest test, ``runtime.control.stop``).

One path in, one path out, per tick: ``send`` (``write`` is the same for a ``JointCommand``)
refuses a command unless the driver is enabled and clamps the feedforward to the torque limit
before the hook sees it; ``read_into`` (``read`` for a ``JointState``) fills the caller's
arrays. Per-tick calls do not allocate: they fill and read preallocated arrays.
"""

from __future__ import annotations

import enum
import math
import warnings
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np

from drivers.errors import DriverFault

try:  # the clip ufunc itself: a third of np.clip's per-call cost on a handful of joints
    from numpy._core.umath import clip as _clip  # type: ignore[attr-defined]
except ImportError:  # numpy < 2
    from numpy.core.umath import clip as _clip  # type: ignore[no-redef]

GRAVITY = 9.81
"""Standard gravity, m/s^2: the simulated arms' and the runtime's models' one value."""


class JointCommand(NamedTuple):
    """One tick's command, arrays of shape (n,): rad, rad/s, N m/rad, N m s/rad, N m."""

    q_ref: np.ndarray
    qd_ref: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    tau_ff: np.ndarray

    @classmethod
    def zeros(cls, n: int) -> JointCommand:
        return cls(*(np.zeros(n) for _ in range(5)))


class JointState(NamedTuple):
    """Measured state, arrays of shape (n,): position rad, velocity rad/s, torque N m."""

    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray

    @classmethod
    def zeros(cls, n: int) -> JointState:
        return cls(np.zeros(n), np.zeros(n), np.zeros(n))


@dataclass(frozen=True)
class JointLimits:
    """Per-joint limits: position window (rad), speed (rad/s), torque (N m)."""

    position_min: np.ndarray
    position_max: np.ndarray
    velocity: np.ndarray
    torque: np.ndarray

    @property
    def joints(self) -> int:
        return int(self.torque.shape[0])


@dataclass(frozen=True)
class ArmDescription:
    """What a driver is told of the arm, in no runtime type.

    ``joint_names`` in the driver's order, ``limits`` (the controller's), ``period_s`` (the
    control period: one ``write`` per period), ``plane`` (``"vertical"``: gravity acts in the
    plane of motion; ``"horizontal"``: no gravity torque; ``"3d"``: a URDF arm upright, with
    ``gravity``), ``name`` (the arm's, for messages), ``damping`` (N m s/rad per joint, or empty:
    the damping a driver applies, with ``kp = 0``, to joints it lost and before it releases the
    arm, where its hardware can).

    For arms described by a URDF: ``locked`` (the file's other movable joints, a gripper's
    fingers, and the positions they are held at, rad or m), ``gravity`` (m/s^2 in the world
    frame, for ``plane = "3d"``) and ``start`` (the joint positions the task starts at, where a
    simulated arm is placed unless its own settings say otherwise; empty: q = 0 moved inside the
    position limits). A driver of real hardware has no use for ``start``: the arm is where it is.
    """

    joint_names: tuple[str, ...]
    limits: JointLimits
    period_s: float
    plane: str = "vertical"
    name: str = "arm"
    damping: tuple[float, ...] = ()
    locked: tuple[tuple[str, float], ...] = ()
    gravity: tuple[float, float, float] = (0.0, 0.0, -GRAVITY)
    start: tuple[float, ...] = ()

    @property
    def joints(self) -> int:
        return len(self.joint_names)


@dataclass(frozen=True)
class DriverCapabilities:
    """What a driver can carry, per joint: ``kp`` in ``0..kp_max``, ``kd`` in ``0..kd_max``,
    ``|tau_ff|`` up to ``torque_max`` (``inf``: no bound of the driver's own).

    ``carrier`` names what sets each joint's bounds (``"motor AK10-9"``) and ``reason`` says why
    a value beyond them is refused; the runtime's message names the key, the value and both.

    Where the impedance law runs, for a model of the loop (``malc check``): ``law_at_drive``
    True (the default) means at the motor or simulation, at its own inner rate on its own
    measurement, as the MIT motors do; False means in the driver, once per control period on
    the latest feedback, its torque then held for the period (cyclic synchronous torque).
    ``control_delay_periods`` is how many periods the state the law acts on (the one ``read``
    returns) is older than the start of the period its torque acts over: 0 for a law at the
    drive; 1 for ``cia402-can`` (the TPDOs of SYNC k carry the state at k, the torque computed
    from it goes out before SYNC k + 1 and acts from k + 1 to k + 2).

    ``hand_guiding``: the driver can hold the arm with zero stiffness while a feedforward
    torque compensates gravity (``kp = 0``, the torque the model says holds the arm at the
    measured position), so that a person can move it by hand (``malc record``). The MIT
    motors can (their command with ``kp = kd = 0`` is pure torque), so can CiA 402 drives in
    cyclic synchronous torque and the simulated arm; a driver says so, it is False unless it
    does.

    What the readings resolve, per joint at the joint (through its gear): ``velocity_resolution``
    (rad/s) and ``position_resolution`` (rad), one count of the field that carries each; 0 where
    the reading is exact (a simulation), and empty for a driver that does not say (taken as 0).
    A speed below one velocity count cannot be told from zero by a reading: ``mit-can``'s AK
    velocity field is 100 rad/s over 4095 counts (0.0244 rad/s a count) on an AK80-9, and the
    firmware truncates, so true speeds from -0.0122 up to 0.0366 rad/s read as -0.0122 or
    0.0122 (``drivers/can/PROTOCOL.md``).
    """

    kp_max: tuple[float, ...]
    kd_max: tuple[float, ...]
    torque_max: tuple[float, ...]
    carrier: tuple[str, ...]
    reason: str = "the driver cannot carry it"
    control_delay_periods: int = 0
    law_at_drive: bool = True
    hand_guiding: bool = False
    velocity_resolution: tuple[float, ...] = ()
    position_resolution: tuple[float, ...] = ()

    @classmethod
    def unbounded(
        cls, joints: int, carrier: str = "the driver", *, hand_guiding: bool = False
    ) -> DriverCapabilities:
        inf = (math.inf,) * joints
        return cls(inf, inf, inf, (carrier,) * joints, hand_guiding=hand_guiding)

    def velocity_step(self, joint: int) -> float:
        """One count of joint ``joint``'s velocity reading, rad/s (0: exact or not said)."""
        return float(self.velocity_resolution[joint]) if self.velocity_resolution else 0.0

    def position_step(self, joint: int) -> float:
        """One count of joint ``joint``'s position reading, rad (0: exact or not said)."""
        return float(self.position_resolution[joint]) if self.position_resolution else 0.0


class DriverState(enum.Enum):
    CLOSED = "closed"
    OPEN = "open"
    ENABLED = "enabled"


class Driver(ABC):
    """Base class of every driver. See the module docstring for the lifecycle."""

    name: ClassVar[str] = "driver"
    #: The frozen dataclass (built with ``drivers.settings.spec``) of the driver's table, or
    #: None for a driver without settings. Its defaults are the driver's defaults.
    settings_type: ClassVar[type[Any] | None] = None
    #: The driver's table in a run file, ``[driver.<table>]``; "" means the name with "-" as "_".
    table: ClassVar[str] = ""
    #: Whether the driver can record every raw frame it sends and receives: set ``frame_log``
    #: (a ``drivers.can.framelog.FrameLog``) before ``open``. The CAN drivers can.
    records_frames: ClassVar[bool] = False
    frame_log: Any = None
    #: A packaged config whose gains this driver's hardware carries, for the error that refuses
    #: gains it cannot (``malc config <starting_config>``); "" for none.
    starting_config: ClassVar[str] = ""
    #: The driver whose table describes the arm behind this driver's emulated hardware (the CAN
    #: drivers' emulated motors move a simulated arm of ``[driver.sim]``); "" for none.
    emulated_arm: ClassVar[str] = ""

    @property
    def bus_name(self) -> str:
        """The bus the driver talks on, as the run's header names it ("" for none)."""
        return ""

    def __init__(self, joint_names: tuple[str, ...], limits: JointLimits, period_s: float):
        if limits.joints != len(joint_names):
            raise ValueError("limits and joint names disagree on the number of joints")
        self.joint_names = tuple(joint_names)
        self.limits = limits
        self.period_s = float(period_s)
        self._state = DriverState.CLOSED
        self._enabled = False  # state is ENABLED: one attribute test per tick in ``send``
        self._tau_clamped = np.zeros(len(joint_names))
        self._tau_low = -np.asarray(limits.torque, dtype=float)
        self._tau_high = np.asarray(limits.torque, dtype=float)

    # -- construction -----------------------------------------------------------------------

    @classmethod
    def table_name(cls) -> str:
        """The key of the driver's table under ``[driver]``."""
        return cls.table or cls.name.replace("-", "_")

    @classmethod
    @abstractmethod
    def from_settings(cls, settings: Any, arm: ArmDescription, *, gui: bool = False) -> Driver:
        """Build the driver from its own settings (an instance of ``settings_type``, or None)
        and the arm; no I/O yet. Settings the driver cannot use are a ``ConfigError`` naming the
        key (``driver.<table>.<key>: ...``)."""

    @classmethod
    def prepare(
        cls,
        settings: Any,
        arm: ArmDescription,
        *,
        lockstep: bool,
        make_plant: Callable[[list[float]], Any] | None,
    ) -> Any:
        """The settings to build the driver from, once before it opens: what they leave to the
        host (python-can's own configuration) read, and the driver's emulated hardware served
        in this process when they ask for it. ``make_plant(torque_limits)`` builds the arm of
        the ``emulated_arm`` driver's table behind it (None when the driver has none);
        ``lockstep``: the loop does not wait for a clock. Settings that cannot work together
        are a ``ConfigError`` naming the key. Default: the settings as they are."""
        return settings

    def emulated_channels(self) -> list[str]:
        """Channels named like a real bus (``can0``) on which this driver's hardware is
        emulated in this process, which a run says loudly (default: none)."""
        return []

    def capabilities(self) -> DriverCapabilities:
        """The gains and torques this driver can carry (default: no bounds of its own)."""
        return DriverCapabilities.unbounded(self.joints, f"driver {self.name}")

    @property
    def joints(self) -> int:
        return len(self.joint_names)

    @property
    def state(self) -> DriverState:
        """Where the driver is in its lifecycle (module docstring)."""
        return self._state

    @state.setter
    def state(self, value: DriverState) -> None:
        self._state = value
        self._enabled = value is DriverState.ENABLED

    @property
    def missed_replies(self) -> int:
        """Replies the hardware failed to deliver so far (0 for drivers without replies)."""
        return 0

    @property
    def fault(self) -> str | None:
        """Why the driver left normal operation since ``enable()``; None while healthy."""
        return None

    @property
    def lost_joints(self) -> tuple[int, ...]:
        """Joints the driver no longer controls after a fault (damped or stopped by the driver;
        still measured unless also in ``unmeasured_joints``)."""
        return ()

    @property
    def unmeasured_joints(self) -> tuple[int, ...]:
        """Lost joints the driver no longer measures either: their motor does not answer, so
        ``read`` keeps their last state (stale). A lost joint not in here is measured: its
        readings are fresh although the driver cannot command it."""
        return ()

    # -- lifecycle --------------------------------------------------------------------------

    def open(self) -> Driver:
        if self.state is DriverState.CLOSED:
            self._open()
            self.state = DriverState.OPEN
        return self

    def enable(self) -> None:
        if self.state is DriverState.CLOSED:
            raise DriverFault(f"{self.name}: enable() before open()")
        if self.state is DriverState.OPEN:
            try:
                self._enable()
            except BaseException:
                self._safe_disable()
                raise
            self.state = DriverState.ENABLED

    def disable(self) -> None:
        """Command the arm safe (zero torque or damping). Idempotent."""
        if self.state is DriverState.ENABLED:
            self.state = DriverState.OPEN
            self._disable()

    def close(self) -> None:
        """Disable if needed and release the hardware. May be called twice; never raises twice."""
        if self.state is DriverState.CLOSED:
            return
        try:
            self._safe_disable()
        finally:
            self.state = DriverState.CLOSED
            self._close()

    def _safe_disable(self) -> None:
        # Disabling is attempted even when a previous hook failed, so the arm is never left
        # with a live torque command.
        try:
            self._disable()
        finally:
            if self.state is DriverState.ENABLED:
                self.state = DriverState.OPEN

    def __enter__(self) -> Driver:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        if getattr(self, "_state", DriverState.CLOSED) is not DriverState.CLOSED:
            warnings.warn(
                f"{type(self).__name__} was never closed; closing it now",
                ResourceWarning,
                stacklevel=1,
            )
            try:
                self.close()
            except Exception:  # noqa: BLE001 - finaliser must not raise
                pass

    # -- per tick ---------------------------------------------------------------------------

    def read(self, out: JointState) -> JointState:
        """Fill ``out`` with the latest measured state and return it (``read_into``)."""
        self.read_into(out.q, out.qd, out.tau)
        return out

    def read_into(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        """Fill the given arrays (e.g. a record's rows) with the latest measured state."""
        self._read(q, qd, tau)

    def write(self, cmd: JointCommand) -> None:
        """Send one tick's command (``send``)."""
        self.send(cmd.q_ref, cmd.qd_ref, cmd.kp, cmd.kd, cmd.tau_ff)

    def send(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        """Send one tick's command, the only way a command reaches a driver's hook: refused
        unless enabled, the feedforward torque clamped to the torque limit (into a buffer of the
        driver's: the caller's arrays are not changed)."""
        if not self._enabled:
            raise DriverFault(f"{self.name}: write() while {self.state.value}")
        self._write(q_ref, qd_ref, kp, kd,
                    _clip(tau_ff, self._tau_low, self._tau_high, out=self._tau_clamped))

    # -- hooks ------------------------------------------------------------------------------

    @abstractmethod
    def _open(self) -> None:
        """Connect to the hardware or start the simulation."""

    @abstractmethod
    def _enable(self) -> None:
        """Make the arm accept commands (e.g. enter motor mode after a zero command)."""

    @abstractmethod
    def _read(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        """Fill the arrays in place with the latest state. Raise DriverFault on a fault."""

    @abstractmethod
    def _write(
        self,
        q_ref: np.ndarray,
        qd_ref: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        tau_ff: np.ndarray,
    ) -> None:
        """Send one tick's command (and, for lockstep simulations, advance one period)."""

    @abstractmethod
    def _disable(self) -> None:
        """Leave the arm safe. Must be idempotent and must not assume ``_enable`` succeeded."""

    @abstractmethod
    def _close(self) -> None:
        """Release the hardware or simulation."""
