"""Run configuration: TOML, validated in full before anything moves.

A CONFIG argument is a TOML path or the name of a packaged config
(``runtime/config/packaged/*.toml``). A file only needs the keys it changes: everything else takes
the defaults below, which are the packaged ``default`` run (simulated two-link arm, vertical plane,
the paper's Example 2 path, inertia-only model of eq. 25, ``mac`` with impedance gains, real time at
1 kHz).

Unknown keys, wrong types and out-of-range values are one-line ``ConfigError`` messages naming
the key; lists given per joint must have one entry per joint, and a single number stands for
that value on every joint. With ``arm.urdf`` the URDF fills in what is not given: the joints,
the locked joints, the limits, ``plane = "3d"``, the plant and the model (``_expand_urdf_arm``,
reading the file without PyBullet). Both happen on the TOML document before it is parsed, so
what they fill in is validated like what the user wrote and ``malc config`` prints it. The
sections a run does not use (another driver's, another task's) are not validated.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import json
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar, get_type_hints

from drivers.base import GRAVITY
from drivers.settings import describe, parse_section, path_keys, spec, to_toml, toml_value
from drivers.urdf.files import UrdfError, UrdfInfo, names_a_file, read_urdf, resolve_urdf_path
from runtime.errors import ConfigError, MalcError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar("T", bound="DataclassInstance")


@dataclass(frozen=True)
class LimitsConfig:
    """Joint limits that the task, the learner and the safety monitor all respect."""

    position_min: list[float] = spec(
        [-2.9, -2.9], unit="rad", help="lowest joint position; a trial aborts below it"
    )
    position_max: list[float] = spec(
        [2.9, 2.9], unit="rad", help="highest joint position; a trial aborts above it"
    )
    velocity: list[float] = spec(
        [8.0, 8.0], min=0.0, exclusive_min=True, unit="rad/s",
        help="joint speed limit; a trial aborts above it",
    )
    torque: list[float] = spec(
        [60.0, 18.0], min=0.0, exclusive_min=True, unit="N m",
        help="torque limit: drivers clamp to it, a trial aborts above it",
    )


@dataclass(frozen=True)
class ArmConfig:
    """The arm: its name, its URDF and joints in the driver's order, gravity, its limits.

    With ``urdf`` set, the joints default to the URDF's movable ones, the limits to its
    ``<limit>`` tags, the plane to ``3d``, the simulated plant and the model to the same file.
    """

    name: str = spec("arm1", help="names the log folder and the status keys: 1-64 of A-Za-z0-9_.-")
    urdf: str = spec(
        "", path=True, help="the arm's URDF (a path relative to this file, or "
        "pybullet_data/<path>); empty: the two-link arm",
    )
    joints: list[str] = spec(
        ["shoulder", "elbow"], help="joint names; their number sets every per-joint list's length"
    )
    locked: dict[str, float] = spec(
        {}, unit="rad or m", help="movable URDF joints not in arm.joints, held at these "
        "positions; one not named is held at the position nearest 0 within its limits",
    )
    plane: Literal["vertical", "horizontal", "3d"] = spec(
        "vertical", help="the two-link arm's plane: vertical: gravity acts on the links; "
        "horizontal: no gravity torque; 3d: a URDF arm upright at the origin, arm.gravity",
    )
    gravity: list[float] = spec(
        [0.0, 0.0, -9.81], length=3, unit="m/s^2",
        help="plane = 3d: gravity in the world frame, where the URDF's base sits unrotated",
    )
    limits: LimitsConfig = field(default_factory=LimitsConfig)

    def gravity_vector(self) -> tuple[float, float, float]:
        """Gravity in the world frame, m/s^2: ``gravity`` for a 3-D arm, else straight down
        (the two-link arm's plane is set by turning its base, ``drivers.urdf.pybullet_tools``)."""
        if self.plane == "3d":
            x, y, z = (float(v) for v in self.gravity)
            return (x, y, z)
        return (0.0, 0.0, -GRAVITY)


@dataclass(frozen=True)
class DriverConfig:
    """Which driver plays the trials; the driver reads its own table, ``[driver.<table>]``.

    The table is the driver's business: the registry finds the driver by ``name``
    (``drivers.get_driver``: built-in, or a package's ``malc.drivers`` entry point), and the
    driver's ``settings_type`` parses its table (``settings``; its defaults where the file has
    none). The other drivers' tables are kept as written (``tables``) and not validated beyond
    being tables: a file may carry the settings of several drivers and pick one.
    """

    name: str = spec("sim", help="sim (PyBullet arm), mit-can (MIT motors on CAN), or a plug-in's")
    settings: Any = None
    tables: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.settings is None:
            object.__setattr__(self, "settings", driver_settings(self.name, None))

    @property
    def table(self) -> str:
        """The selected driver's table under ``[driver]``."""
        from drivers import get_driver

        return get_driver(self.name).table_name()

    def table_settings(self, table: str, settings_type: type[T]) -> T:
        """Another table of ``[driver]`` parsed as ``settings_type`` (the selected driver's own
        settings when ``table`` is its table): e.g. the CAN emulator's plant, ``[driver.sim]``."""
        if table == self.table and isinstance(self.settings, settings_type):
            return self.settings
        return parse_section(settings_type, self.tables.get(table, {}), f"driver.{table}")

    def to_dict(self) -> dict[str, Any]:
        """The section as a TOML table: ``name``, the driver's table, the others as written."""
        data: dict[str, Any] = {"name": self.name, **copy.deepcopy(self.tables)}
        if dataclasses.is_dataclass(self.settings) and not isinstance(self.settings, type):
            data[self.table] = dataclasses.asdict(self.settings)
        return data


def driver_settings(name: str, table: Any, where: str = "") -> Any:
    """The settings of driver ``name`` from its table (None: the driver's defaults).

    An unknown driver is a ``BadInput``; a table the driver's ``settings_type`` refuses is a
    ``ConfigError`` naming the key.
    """
    from drivers import get_driver

    driver = get_driver(name)
    where = where or f"driver.{driver.table_name()}"
    if driver.settings_type is None:
        if table:
            raise ConfigError(f"{where}: driver {name!r} takes no settings")
        return None
    return parse_section(driver.settings_type, {} if table is None else table, where)


def _misspelt_table(key: str, table: str) -> bool:
    """Whether ``key`` is no known driver's table but close to ``table`` (``mit-can``,
    ``mitcan`` for ``mit_can``)."""
    from drivers import driver_names, get_driver

    tables = set()
    for known in driver_names():
        try:
            tables.add(get_driver(known).table_name())
        except MalcError:
            continue  # a plug-in that does not load is not this table's concern
    if key in tables:
        return False
    squash = key.lower().replace("-", "_")
    return squash == table or bool(difflib.get_close_matches(squash, [table], cutoff=0.75))


def parse_driver_section(data: Any) -> DriverConfig:
    """``[driver]``: the name, looked up in the registry, then the driver's own table."""
    if not isinstance(data, dict):
        raise ConfigError(f"driver: must be a table, got {type(data).__name__}")
    name = data.get("name", "sim")
    if not isinstance(name, str):
        raise ConfigError(f"driver.name: must be a string, got {type(name).__name__}")
    from drivers import get_driver

    table = get_driver(name).table_name()
    tables: dict[str, Any] = {}
    for key, value in data.items():
        if key == "name":
            continue
        if not isinstance(value, dict):
            near = "; did you mean driver.name?" if difflib.get_close_matches(
                key, ["name"], cutoff=0.6) else ""
            raise ConfigError(
                f"driver.{key}: unknown key{near} (known: name, and one table per driver, "
                f"[driver.{table}] for {name!r})"
            )
        if key != table and _misspelt_table(key, table):
            # Another driver's table is kept unchecked; a near miss of this driver's own would
            # be ignored silently, and the run would take the driver's defaults.
            raise ConfigError(f"driver.{key}: not a driver's table; did you mean "
                              f"[driver.{table}] (driver {name!r})?")
        if key != table:
            tables[key] = value
    settings = driver_settings(name, data.get(table), f"driver.{table}")
    return DriverConfig(name=name, settings=settings, tables=tables)


@dataclass(frozen=True)
class WaypointsConfig:
    """Joint waypoints turned by ruckig into a time-optimal, jerk-limited desired path."""

    points: list[list[float]] = spec(
        [[0.0, 0.0], [0.8, -0.6], [0.3, 0.9], [0.0, 0.0]], unit="rad",
        help="joint positions to pass through, one list per waypoint; at rest at first and last",
    )
    pass_through: bool = spec(
        False, help="cross the intermediate waypoints in motion (chained ruckig segments with "
        "crossing velocities); false: stop at each",
    )
    velocity: list[float] = spec(
        [2.0, 2.0], min=0.0, exclusive_min=True, unit="rad/s", help="the path's speed limit"
    )
    acceleration: list[float] = spec(
        [8.0, 8.0], min=0.0, exclusive_min=True, unit="rad/s^2",
        help="the path's acceleration limit",
    )
    jerk: list[float] = spec(
        [80.0, 80.0], min=0.0, exclusive_min=True, unit="rad/s^3", help="the path's jerk limit"
    )


@dataclass(frozen=True)
class CartesianConfig:
    """A path of the tool in Cartesian space, turned into joint space by PyBullet's inverse
    kinematics (``runtime/paths/cartesian.py``) and checked against the limits before anything
    moves.

    The path starts from the tool's position at ``start`` (the arm's joint positions), at rest,
    and follows a line or a circle with a smooth (quintic) timing of ``task.duration``.
    """

    tool_link: str = spec("", help="the URDF link whose origin follows the path")
    start: list[float] = spec([], unit="rad", help="joint positions where the path starts")
    shape: Literal["line", "circle"] = spec(
        "line", help="line: from the start by offset; circle: a full turn back to the start"
    )
    offset: list[float] = spec(
        [0.0, 0.2, 0.0], length=3, unit="m", help="line: the end point less the start point"
    )
    radius: float = spec(0.1, min=0.0, exclusive_min=True, max=10.0, unit="m",
                         help="circle: its radius")
    normal: list[float] = spec(
        [1.0, 0.0, 0.0], length=3, help="circle: the normal of its plane (world frame)"
    )
    ik_iterations: int = spec(
        20, min=1, max=1000, help="inverse kinematics: most Newton steps per sample"
    )


@dataclass(frozen=True)
class RecordedConfig:
    """A demonstrated path: joint positions against time from a CSV or an MCAP file, resampled to
    the loop's rate and smoothed (``runtime/paths/recorded.py``), at rest at both ends.

    The smoothing is a zero-phase Butterworth low-pass (4th order, run forwards and backwards)
    at ``cutoff_hz``: it keeps the motion and takes out what the feedforward must not follow
    (sensor noise, a hand's tremor at 8-12 Hz, the corners of a sparse recording).
    """

    file: str = spec(
        "", path=True, help="the recording: a .csv (a time column in s, then one column per "
        "joint, rad, named by arm.joints) or an .mcap (joint states); a path relative to this file",
    )
    topic: str = spec(
        "/joint_states", help="mcap: the topic of the joint states (foxglove.JointStates or "
        "sensor_msgs/msg/JointState)",
    )
    cutoff_hz: float = spec(
        5.0, min=0.0, exclusive_min=True, max=100.0, unit="Hz",
        help="the smoothing's cut-off: the path keeps what moves slower than this",
    )


@dataclass(frozen=True)
class TaskConfig:
    """The desired path xD: ``paper`` (eq. 23 on every joint), ``waypoints`` (a ruckig path),
    ``cartesian`` (a tool path through inverse kinematics) or ``recorded`` (a demonstrated
    path from a file)."""

    kind: Literal["paper", "waypoints", "cartesian", "recorded"] = spec(
        "paper", help="paper: eq. 23, 0 to 47.7 deg on every joint; waypoints: "
        "[task.waypoints]; cartesian: [task.cartesian]; recorded: [task.recorded]",
    )
    duration: float = spec(
        1.0, min=0.0, exclusive_min=True, max=600.0, unit="s",
        help="length of the paper and cartesian tasks (a waypoint path takes the time ruckig "
        "needs)",
    )
    waypoints: WaypointsConfig = field(default_factory=WaypointsConfig)
    cartesian: CartesianConfig = field(default_factory=CartesianConfig)
    recorded: RecordedConfig = field(default_factory=RecordedConfig)


@dataclass(frozen=True)
class LoopConfig:
    """The fixed-rate loop: its rate, its clock, and what it asks of the operating system."""

    rate_hz: float = spec(
        1000.0, min=1.0, max=20_000.0, unit="Hz", help="control rate: one plan row per tick"
    )
    clock: Literal["realtime", "lockstep"] = spec(
        "realtime", help="realtime: wait for each deadline; lockstep: never wait (like --fast)"
    )
    spin_us: int = spec(
        200, min=0, max=100_000, unit="us",
        help="sleep until this long before each deadline, then spin",
    )
    realtime_priority: int = spec(
        50, min=0, max=99, help="SCHED_FIFO priority asked for the loop; 0: do not ask"
    )
    cpu: int = spec(-1, min=-1, help="CPU to pin the loop to; -1: the last CPU")
    overrun_budget: int = spec(
        20, min=1,
        help="overruns (ticks > 1 period late) count +1, 100 good ticks -1; abort above this",
    )


@dataclass(frozen=True)
class ModelConfig:
    """The model ``g`` the learner inverts, with the *modelled* parameters (Table I)."""

    kind: Literal["two-link-inertia", "two-link", "urdf", "urdf-inertia"] = spec(
        "two-link-inertia",
        help="two-link-inertia: eq. 25; two-link: with Coriolis and gravity; urdf: any arm's "
        "inverse dynamics; urdf-inertia: its M(q) qdd only",
    )
    # Bounded to what an arm can be, so the model's arithmetic cannot overflow (l**2 of 1e308).
    m1: float = spec(
        1.5, min=0.0, exclusive_min=True, max=1e4, unit="kg", help="modelled mass of link 1"
    )
    m2: float = spec(
        1.5, min=0.0, exclusive_min=True, max=1e4, unit="kg", help="modelled mass of link 2"
    )
    l: float = spec(  # noqa: E741 - the paper's symbol
        0.4, min=0.0, exclusive_min=True, max=100.0, unit="m", help="modelled length of each link"
    )
    urdf: str = spec(
        "", path=True,
        help="kind = urdf: the URDF with the modelled masses and lengths (a path relative to "
        "this file); empty: arm.urdf",
    )
    scale: float = spec(
        1.0, min=0.0, exclusive_min=True, max=100.0,
        help="kind = urdf: every link's mass and inertia of the model times this (robustness)",
    )
    payload_kg: float = spec(
        0.0, min=0.0, max=50.0, unit="kg", help="kind = urdf: a point mass the model knows of"
    )
    payload_link: str = spec(
        "", help="the link carrying model.payload_kg; empty: the last arm joint's child link"
    )


@dataclass(frozen=True)
class LearningConfig:
    """The learning law, its gains, and when a run has converged."""

    law: Literal["mac", "norm-optimal", "arimoto-d", "arimoto-pd"] = spec(
        "mac", help="mac: the paper's law (eqs. 5-7); norm-optimal: the feedforward that "
        "minimises the model's predicted error (runtime/learning/LEARNING.md); arimoto-d (eq. 19), "
        "arimoto-pd: baselines"
    )
    s: list[float] = spec(
        [0.95, 0.95], min=0.0, exclusive_min=True, max=1.0,
        help="learning gain S on the last trial's error, xL += S e",
    )
    gamma_p: list[float] = spec(
        [0.0, 0.0], min=0.0, unit="N m/rad", help="arimoto-pd: torque step per unit of error e"
    )
    gamma_d: list[float] = spec(
        [0.5, 0.5], min=0.0, unit="N m s/rad", help="arimoto-d, -pd: torque step per unit of de/dt"
    )
    error_weight: list[float] = spec(
        [1.0, 1.0], min=0.0, exclusive_min=True, unit="1/rad^2",
        help="norm-optimal: Q, the weight of each joint's squared error per tick",
    )
    torque_weight: list[float] = spec(
        [1e-8, 1e-8], min=0.0, exclusive_min=True, unit="1/(N m)^2",
        help="norm-optimal: R, the weight of each joint's squared torque change per tick; "
        "sqrt(R/Q) is the error, rad, that 1 N m of change is worth",
    )
    kp: list[float] = spec(
        [400.0, 150.0], min=0.0, unit="N m/rad",
        help="motor stiffness on the learned reference; kp = kd = 0: the paper exactly",
    )
    kd: list[float] = spec(
        [30.0, 10.0], min=0.0, unit="N m s/rad", help="motor damping on the learned reference"
    )
    filter_hz: float = spec(
        30.0, min=0.0, unit="Hz",
        help="Q-filter: zero-phase low-pass on the learned correction itself; 0: off",
    )
    lead_ticks: int = spec(
        0, min=0, unit="ticks", help="lead of the error over the command it corrects"
    )
    learn_velocity: bool = spec(
        False, help="mac: learn qdL from the measured velocity error too (the paper as "
        "published), rather than qdL = d/dt qL",
    )
    start_response: bool = spec(
        True, help="mac: learn the error less the start-state error's free response"
    )
    xl0: Literal["desired", "measured"] = spec(
        "desired", help="mac, pure feedforward: xL_0 of eq. (10), where trial 0's update starts: "
        "desired: the path u_0 = g(xD) came from; measured: the motion u_0 made (the paper as "
        "published, whose first update then moves the plan by only 1 - S of the error)",
    )
    project_null_space: bool = spec(
        True, help="mac: remove the corrections the commanded torque cannot see"
    )
    tolerance_deg: float = spec(
        1.0, min=0.0, exclusive_min=True, unit="deg",
        help="converged when max |e| is within this on every joint",
    )
    max_trials: int = spec(
        30, min=1, max=100_000, help="trials (of each task, in a cycle) before a run gives up "
        "(exit 1); --trials overrides"
    )
    max_drift_deg: float = spec(
        30.0, min=0.0, exclusive_min=True, unit="deg",
        help="a plan whose reference is farther than this from the desired path is refused",
    )
    on_divergence: Literal["fallback", "stop"] = spec(
        "fallback",
        help="a refused plan: fallback plays the best plan so far instead; stop ends the run",
    )
    settled_gain: float = spec(
        0.1, min=0.0, exclusive_min=True, max=1.0,
        help="once the run has converged and a joint's error stops falling, its learning gain "
        "falls as 1/(1 + m) over the m trials since, down to this fraction of it (the plan then "
        "averages the noise of about 1/settled_gain trials); back to 1 when the joint leaves "
        "the tolerance or twice its best error; 1: off",
    )
    fallback_limit: int = spec(
        3, min=0, max=1000,
        help="refused plans in a row the fallback replays the best plan for; one more lowers "
        "the refused joint's learning gain by half, and below 1/16 of it the run stops (exit 3)",
    )
    rollback_after: int = spec(
        5, min=0, max=100_000,
        help="trials in a row outside the tolerance and over twice the best trial's error "
        "before the run goes back to the best plan; 0: never",
    )
    deadband: float = spec(
        0.0, min=0.0, max=1.0,
        help="keep the plan while max |e| is within this fraction of the tolerance; 0: learn "
        "every trial",
    )
    plans_from: str = spec(
        "", help="start each task from the best plan of an earlier run of this arm and task: a "
        "run folder, or a folder of runs (its newest with every task), relative to this file; "
        "\"newest\": the newest under logs.dir, if any; empty: the first plans (--plans-from)",
    )

    @property
    def tolerance(self) -> float:
        """Convergence tolerance in rad."""
        return math.radians(self.tolerance_deg)


@dataclass(frozen=True)
class SafetyConfig:
    """Limits checked on every tick besides the arm's: a violation aborts the trial (exit 3)."""

    envelope_deg: float = spec(
        30.0, min=0.0, exclusive_min=True, unit="deg",
        help="largest tracking error |qD - q| during a trial",
    )
    reset_envelope_deg: float = spec(
        20.0, min=0.0, exclusive_min=True, unit="deg",
        help="largest error from the reset move and the settle hold",
    )
    torque_margin: float = spec(
        1.0, min=1.0, help="abort when |tau| exceeds this times arm.limits.torque"
    )
    # The stop (runtime.control.sequencer): brake, hold until at rest, release.
    brake_acceleration: list[float] = spec(
        [10.0, 10.0], min=0.0, exclusive_min=True, unit="rad/s^2",
        help="the brake's deceleration limit (a ruckig stop from the measured state)",
    )
    brake_jerk: list[float] = spec(
        [200.0, 200.0], min=0.0, exclusive_min=True, unit="rad/s^3", help="the brake's jerk limit"
    )
    rest_velocity: float = spec(
        0.02, min=0.0, exclusive_min=True, unit="rad/s",
        help="at rest when every joint stays below this for 50 ms",
    )
    brake_timeout: float = spec(
        3.0, min=0.0, exclusive_min=True, max=60.0, unit="s",
        help="longest hold after the brake before the motors are released anyway (logged)",
    )
    damping_kd: list[float] = spec(
        [5.0, 2.0], min=0.0, exclusive_min=True, unit="N m s/rad",
        help="damping of the damped stop and of lost motors (kp = 0)",
    )


@dataclass(frozen=True)
class ResetConfig:
    """The ruckig move back to the start state, and the settle check before each trial."""

    velocity: list[float] = spec(
        [1.5, 1.5], min=0.0, exclusive_min=True, unit="rad/s", help="reset move's speed limit"
    )
    acceleration: list[float] = spec(
        [6.0, 6.0], min=0.0, exclusive_min=True, unit="rad/s^2",
        help="reset move's acceleration limit",
    )
    jerk: list[float] = spec(
        [60.0, 60.0], min=0.0, exclusive_min=True, unit="rad/s^3", help="reset move's jerk limit"
    )
    kp: list[float] = spec(
        [400.0, 150.0], min=0.0, exclusive_min=True, unit="N m/rad",
        help="stiffness of the reset move, the settle hold and the stop",
    )
    kd: list[float] = spec(
        [30.0, 10.0], min=0.0, unit="N m s/rad", help="damping of the reset move, hold and stop"
    )
    settle_deg: float = spec(
        0.05, min=0.0, exclusive_min=True, unit="deg",
        help="a trial starts once every joint is this close to the start position",
    )
    trim: bool = spec(
        True, help="once within settle_deg and at rest, put the hold's whole static error into "
        "its bias and settle again: the trial starts well inside the threshold, not at it",
    )
    settle_velocity: float = spec(
        0.01, min=0.0, exclusive_min=True, unit="rad/s",
        help="... and no joint moves faster than this",
    )
    settle_timeout: float = spec(
        10.0, min=0.0, exclusive_min=True, max=3600.0, unit="s",
        help="abort (exit 3) if not settled by then",
    )


@dataclass(frozen=True)
class LogsConfig:
    """The MCAP log of every trial."""

    enabled: bool = spec(True, help="write run.json and one MCAP file per trial")
    dir: str = spec(
        "logs", help="folder of the runs, relative to the working folder as --logs is; each run "
        "writes <dir>/<run_id>/",
    )
    can_frames: Literal["off", "log", "asc", "trc"] = spec(
        "off",
        help="mit-can: every CAN frame of each trial in trial-NNNN.can.<format> beside its "
             "MCAP file; log: candump's format (python-can, can-utils), asc: Vector's, "
             "trc: PEAK's",
    )


@dataclass(frozen=True)
class StatusConfig:
    """Zenoh status: loopback only unless endpoints are configured."""

    enabled: bool = spec(True, help="publish status and telemetry over Zenoh (--no-status: off)")
    listen: list[str] = spec(
        ["tcp/127.0.0.1:7447"], help="Zenoh endpoints to listen on; one free port per arm"
    )
    connect: list[str] = spec(
        [], help="Zenoh endpoints to connect to (a router, a monitor); with listen = [] the "
        "daemon is a client of these routers (the first reachable, the next on failover)")
    zenoh_config: str = spec(
        "", path=True, help="a Zenoh configuration file (JSON5, a path relative to this file) "
        "the session starts from: TLS, user and password; malc's own keys (mode, endpoints, "
        "scouting, lease) override it")
    key_prefix: str = spec("malc", help="keys are <key_prefix>/<arm.name>/status, ...")
    lease_ms: int = spec(
        1000, min=100, max=600_000, unit="ms", help="a hung daemon shows as gone after this"
    )
    telemetry_hz: float = spec(
        50.0, min=0.0, max=1000.0, unit="Hz", help="live samples while a trial runs; 0: none"
    )


@dataclass(frozen=True)
class Ros2Config:
    """ROS 2 sees the arm: /joint_states and /diagnostics as rmw_zenoh publishes them."""

    enabled: bool = spec(False, help="publish /joint_states and the trial summaries (/diagnostics)"
                         " for ROS 2 nodes on rmw_zenoh, over the status session")
    domain_id: int = spec(0, min=0, max=232, help="ROS_DOMAIN_ID of the ROS 2 graph to join")
    namespace: str = spec("", help="ROS namespace of the node and its topics, e.g. /cell1; "
                          "empty: the root namespace")
    node_name: str = spec("", help="ROS node name; empty: malc_<arm.name> (characters ROS does "
                          "not allow become _)")


@dataclass(frozen=True)
class RunConfig:
    """A whole run: the arm, its driver, the task (or a cycle of tasks), the loop, the model and
    the learning law."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    driver: DriverConfig = field(default_factory=DriverConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    cycle: list[str] = spec(
        [], help="the order the tasks of [tasks.<name>] play in, repeated; empty: the order "
        "they are written in (a plain [task] is a cycle of one)",
    )
    tasks: dict[str, TaskConfig] = spec(
        {}, help="a cycle's tasks by name, [tasks.<name>] tables each what [task] is; empty: the "
        "one [task]",
    )
    loop: LoopConfig = field(default_factory=LoopConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    learning: LearningConfig = field(default_factory=LearningConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    reset: ResetConfig = field(default_factory=ResetConfig)
    logs: LogsConfig = field(default_factory=LogsConfig)
    status: StatusConfig = field(default_factory=StatusConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)
    source: str = "default"

    @property
    def joints(self) -> int:
        return len(self.arm.joints)

    @property
    def period(self) -> float:
        """Control period in seconds."""
        return 1.0 / self.loop.rate_hz

    @property
    def cycle_order(self) -> list[str]:
        """The tasks' names in the order they play, repeated run after run: the ``cycle``; for
        a plain ``[task]``, ``[PLAIN_TASK]``. Trial ``k`` plays ``cycle_order[k % len]``."""
        return list(self.cycle) if self.tasks else [PLAIN_TASK]

    @property
    def task_names(self) -> list[str]:
        """Each task's name once, in the cycle's order of first appearance."""
        return list(dict.fromkeys(self.cycle_order))

    def task_config(self, name: str) -> RunConfig:
        """This configuration with task ``name`` as its ``[task]`` and no cycle: what everything
        that works on one task (its path, its learner, its checks) takes."""
        if not self.tasks:
            if name != PLAIN_TASK:
                raise ConfigError(f"task {name!r}: the configuration has one task, {PLAIN_TASK!r}")
            return self
        if name not in self.tasks:
            raise ConfigError(f"task {name!r}: not one of the cycle's ({', '.join(self.tasks)})")
        return dataclasses.replace(self, task=self.tasks[name], cycle=[], tasks={})

    def replace(self, **changes: Any) -> RunConfig:
        """A validated copy with dotted keys changed: ``replace(**{"loop.clock": "lockstep"})``.

        The changes are applied to the configuration as a TOML document and the document is
        validated again as a whole, as a file with those values would be: a bad value is the
        same ``ConfigError`` (``driver.name`` changed picks the new driver's table, defaults
        where there is none). ``source`` (not a key) renames where the configuration came from.
        """
        source = changes.pop("source", self.source)
        data = self.to_dict()
        for dotted, value in changes.items():
            *parents, key = dotted.split(".")
            table = data
            for part in parents:
                inner = table.setdefault(part, {})
                if not isinstance(inner, dict):
                    raise ConfigError(f"{dotted}: {part} is not a table")
                table = inner
            table[key] = copy.deepcopy(value)
        return config_from_dict(data, source=source, prefix=False)

    def to_dict(self) -> dict[str, Any]:
        """The configuration as a TOML document (what ``config_from_dict`` reads back): a
        cycle's tasks under ``tasks`` (and no ``task``), or the one ``task``."""
        data: dict[str, Any] = {
            f.name: dataclasses.asdict(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name not in ("driver", "source", "cycle", "tasks")
        }
        data["driver"] = self.driver.to_dict()
        if self.tasks:
            del data["task"]
            data["cycle"] = list(self.cycle)
            data["tasks"] = {name: dataclasses.asdict(task) for name, task in self.tasks.items()}
        return {"arm": data.pop("arm"), "driver": data.pop("driver"), **data}

    def to_toml(self) -> str:
        """This configuration as a complete TOML document (``malc config``): every key under a
        comment saying what it does, its unit and range, and its default where the value differs.
        ``config_from_dict(tomllib.loads(text))`` gives this configuration back.
        """
        defaults = RunConfig()
        exclude = ("source", "driver", "cycle", "tasks") + (("task",) if self.tasks else ())
        body = to_toml(self, per_joint=PER_JOINT, defaults=defaults, exclude=exclude)
        head = TEMPLATE_HEADER.format(source=self.source)
        if self.tasks:  # a key of the document's root: before every table
            cycle = next(f for f in dataclasses.fields(self) if f.name == "cycle")
            head += f"# {describe(cycle, list[str])}\ncycle = {toml_value(self.cycle)}\n\n"
            per_joint = {f"tasks.{name}.waypoints": PER_JOINT["task.waypoints"]
                         for name in self.tasks}
            body += "".join("\n\n" + to_toml(task, f"tasks.{name}", per_joint=per_joint,
                                               defaults=TaskConfig())
                            for name, task in self.tasks.items())
        return head + body + "\n\n" + self._driver_toml()

    def _driver_toml(self) -> str:
        """``[driver]``: the name, the driver's own table documented by its settings type, the
        other drivers' tables as written."""
        driver = self.driver
        name_field = next(f for f in dataclasses.fields(DriverConfig) if f.name == "name")
        doc = (DriverConfig.__doc__ or "").strip().split("\n\n")[0].replace("``", "`")
        head = ["[driver]"] + [f"# {line.strip()}" for line in doc.splitlines()]
        default_name = name_field.default if driver.name != name_field.default else None
        comment = describe(name_field, str, default=default_name)
        from drivers import driver_names

        others = [name for name in driver_names() if name != driver.name]
        if others:
            # Only the selected driver's table is printed: say how to see the others'.
            head.append("# another driver's keys: " + ", ".join(
                f"`malc config --driver {name}`" for name in others))
        head.append(f"# {comment}\nname = {json.dumps(driver.name)}")
        parts = ["\n".join(head)]
        if dataclasses.is_dataclass(driver.settings) and not isinstance(driver.settings, type):
            default = driver_settings(driver.name, None)
            parts.append(to_toml(driver.settings, f"driver.{driver.table}", defaults=default))
        used = dict(_driver_tables({"name": driver.name}))
        for table, value in driver.tables.items():
            parts.append(_raw_toml(f"driver.{table}", value, used.get(table)))
        return "\n\n".join(parts) + "\n"


def _raw_toml(where: str, table: dict[str, Any], settings_type: Any = None) -> str:
    """A table of another driver as written (not this run's driver: not validated), or, with
    ``settings_type``, one the selected driver also reads (the CAN emulator's arm,
    ``[driver.sim]``): as written too, each key under its field's comment."""
    fields = {}
    if settings_type is not None:
        hints = get_type_hints(settings_type)
        fields = {f.name: describe(f, hints[f.name]) for f in dataclasses.fields(settings_type)}
    keys = [f"# {fields.get(k, 'as written')}\n{k} = {toml_value(v)}" if fields
            else f"{k} = {toml_value(v)}" for k, v in table.items() if not isinstance(v, dict)]
    note = ("# read by the selected driver too (the CAN emulator's arm): kept as written"
            if fields else "# not the selected driver's table: kept as written, not checked")
    head = [f"[{where}]", note]
    parts = ["\n".join(head + keys)]
    parts += [_raw_toml(f"{where}.{k}", v) for k, v in table.items() if isinstance(v, dict)]
    return "\n\n".join(parts)


TEMPLATE_HEADER = """\
# malc run configuration {source!r}, complete: every key with its value (`malc config`).
# A file needs only the keys it changes; the others take malc's defaults. Units are SI (rad,
# rad/s, N m, s) unless the comment says otherwise. "one per joint": one entry per arm.joints.
# Only the driver section that driver.name picks is used. A relative file path (arm.urdf,
# model.urdf, driver.sim.urdf, status.zenoh_config, a drive's eds, a recorded task's file) is
# relative to the folder of the file that names it.
#
#   malc check FILE    validate this file and its task against the limits; nothing moves
#   malc run FILE      run it

"""

ARM_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")
PLAIN_TASK = "task"
"""The name of a configuration's one ``[task]`` (a cycle of one), as files and status name it."""
# ROS 2 names (design article "Topic and Service name mapping"): tokens of letters, digits and
# underscores, none starting with a digit, no "__".
ROS_NAME = re.compile(r"(?!.*__)[A-Za-z_][A-Za-z0-9_]{0,254}")
ROS_NAMESPACE = re.compile(r"(?!.*__)(/[A-Za-z_][A-Za-z0-9_]*)*")

PER_JOINT = {
    "arm.limits": ("position_min", "position_max", "velocity", "torque"),
    "task.waypoints": ("velocity", "acceleration", "jerk"),
    "learning": ("s", "gamma_p", "gamma_d", "error_weight", "torque_weight", "kp", "kd"),
    "reset": ("velocity", "acceleration", "jerk", "kp", "kd"),
    "safety": ("brake_acceleration", "brake_jerk", "damping_kd"),
}


def validate(config: RunConfig) -> RunConfig:
    """Checks across sections: per-joint list lengths, limits that make sense."""
    n = config.joints
    if not ARM_NAME.fullmatch(config.arm.name) or config.arm.name in (".", ".."):
        raise ConfigError(
            f"arm.name: {config.arm.name[:40]!r} must be 1-64 letters, digits, '_', '-' or '.'"
            " (it names the log folder and the status keys)"
        )
    if n < 1:
        raise ConfigError("arm.joints: at least one joint is needed")
    if len(set(config.arm.joints)) != n:
        raise ConfigError("arm.joints: joint names must be unique")
    for i, joint in enumerate(config.arm.joints):
        # A name is what the logs, the status and Foxglove show a joint by.
        if not joint.strip():
            raise ConfigError(f"arm.joints[{i}]: a joint name must not be empty")
    for section, keys in PER_JOINT.items():
        if not _selected(config, section):
            continue  # a section the run does not use is not validated (it may be for later)
        obj: Any = config
        for part in section.split("."):
            obj = getattr(obj, part)
        for key in keys:
            if len(getattr(obj, key)) != n:
                hint = ""
                if n != RunConfig().joints and getattr(obj, key) == _default(section, key):
                    hint = " or one for all (the default is the two-link arm's)"
                raise ConfigError(
                    f"{section}.{key}: needs one entry per joint ({n}){hint}, "
                    f"got {len(getattr(obj, key))}"
                )
    limits = config.arm.limits
    for j in range(n):
        if not limits.position_min[j] < limits.position_max[j]:
            raise ConfigError(f"arm.limits.position_min[{j}]: must be below position_max[{j}]")
    check_position_units(config)
    if config.tasks:
        validate_cycle(config)
    else:
        validate_task(config, config.task, "task")
    if not ROS_NAMESPACE.fullmatch(config.ros2.namespace):
        raise ConfigError(f"ros2.namespace: {config.ros2.namespace[:40]!r} is not a ROS namespace "
                          "(empty, or /name/name...: letters, digits and _, not starting with a "
                          "digit)")
    if config.ros2.node_name and not ROS_NAME.fullmatch(config.ros2.node_name):
        raise ConfigError(f"ros2.node_name: {config.ros2.node_name[:40]!r} is not a ROS node name "
                          "(letters, digits and _, not starting with a digit)")
    # driver.sim.start and a 3-D plane's URDF are the sim driver's to check (drivers/sim)
    if config.model.kind.startswith("two-link") and n != 2:
        raise ConfigError(f"model.kind: {config.model.kind!r} needs exactly 2 joints, got {n}")
    if config.model.kind.startswith("urdf") and not config.model.urdf:
        raise ConfigError(f"model.urdf: a URDF path is needed for model.kind = "
                          f"{config.model.kind!r} (or set arm.urdf)")
    return config


def validate_task(config: RunConfig, task: TaskConfig, where: str) -> None:
    """The checks of one task (``where``: ``task``, or ``tasks.<name>``) against the arm."""
    n = config.joints
    if task.kind == "waypoints":
        for key in PER_JOINT["task.waypoints"]:
            if len(getattr(task.waypoints, key)) != n:
                hint = ""
                if n != RunConfig().joints and getattr(task.waypoints, key) == _default(
                        "task.waypoints", key):
                    hint = " or one for all (the default is the two-link arm's)"
                raise ConfigError(f"{where}.waypoints.{key}: needs one entry per joint ({n})"
                                  f"{hint}, got {len(getattr(task.waypoints, key))}")
        for i, point in enumerate(task.waypoints.points):
            if len(point) != n:
                raise ConfigError(
                    f"{where}.waypoints.points[{i}]: needs one entry per joint ({n}), "
                    f"got {len(point)}"
                )
        if len(task.waypoints.points) < 2:
            raise ConfigError(f"{where}.waypoints.points: at least two waypoints are needed")
    if task.kind == "cartesian":
        cart = task.cartesian
        if len(cart.start) != n:
            raise ConfigError(
                f"{where}.cartesian.start: needs one entry per joint ({n}), got {len(cart.start)}"
            )
        if not cart.tool_link:
            raise ConfigError(f"{where}.cartesian.tool_link: a link of the arm's URDF is needed")
        if cart.shape == "circle" and not any(cart.normal):
            raise ConfigError(f"{where}.cartesian.normal: must not be zero")
    if task.kind == "recorded":
        recorded = task.recorded
        if not recorded.file:
            raise ConfigError(f"{where}.recorded.file: a recording (.csv or .mcap) is needed")
        if not recorded.cutoff_hz < config.loop.rate_hz / 2:
            raise ConfigError(f"{where}.recorded.cutoff_hz: must be below the Nyquist rate "
                              f"{config.loop.rate_hz / 2:g} Hz, got {recorded.cutoff_hz:g}")


TASK_NAME = re.compile(r"[A-Za-z0-9_.-]{1,64}")


def validate_cycle(config: RunConfig) -> None:
    """A cycle's tasks: names fit for files and keys, every task in the cycle and every name in
    the cycle a task, each task checked as ``[task]`` is."""
    for name, task in config.tasks.items():
        if not TASK_NAME.fullmatch(name) or name in (".", ".."):
            raise ConfigError(f"tasks.{name[:40]}: a task's name is 1-64 letters, digits, '_', "
                              "'-' or '.' (it names the task in files and status)")
        validate_task(config, task, f"tasks.{name}")
    for i, name in enumerate(config.cycle):
        if name not in config.tasks:
            raise ConfigError(f"cycle[{i}]: no task {name!r} (tasks: {', '.join(config.tasks)})")
    idle = [name for name in config.tasks if name not in config.cycle]
    if idle:
        raise ConfigError(f"tasks.{idle[0]}: not in cycle ({', '.join(config.cycle)}): a task "
                          "that never plays")


TURN = 2 * math.pi
"""A revolute joint's position limits beyond one turn either way are a unit mistake."""


def check_position_units(config: RunConfig) -> None:
    """Refuse position limits a unit mistake would produce: beyond one turn (2 pi rad) on a
    revolute joint (the two-link arm's, a URDF's ``revolute`` ones), or beyond the URDF's own
    ``<limit>``; where the value read as degrees would fit, the error asks whether it is.

    ``continuous`` joints may turn further (their limits are the config's own), prismatic ones
    are in metres: only the URDF's limits bound those.
    """
    joints: list[Any] = [None] * config.joints
    urdf = ""
    if config.arm.urdf:
        info = urdf_info(config.arm.urdf, "arm.urdf")
        joints = [info.joint(name) for name in config.arm.joints]
        urdf = info.path.name
    limits = config.arm.limits
    for j, joint in enumerate(joints):
        kind = joint.type if joint is not None else "revolute"
        for key, value in (("position_min", limits.position_min[j]),
                           ("position_max", limits.position_max[j])):
            where = f"arm.limits.{key}[{j}]"
            bound, what = math.inf, ""
            if kind == "revolute":
                bound, what = TURN, "a revolute joint's turn (2 pi = 6.283 rad)"
            if joint is not None and kind in ("revolute", "prismatic"):
                own = joint.lower if key == "position_min" else joint.upper
                if (value < own - 1e-9) if key == "position_min" else (value > own + 1e-9):
                    unit = "m" if kind == "prismatic" else "rad"
                    raise ConfigError(
                        f"{where}: {value:g} {unit} is beyond {joint.name}'s own limit in {urdf} "
                        f"({own:.4g} {unit}){_degrees_hint(value, abs(own), kind)}; leave the "
                        f"key out to take the URDF's"
                    )
            if abs(value) > bound + 1e-9:
                raise ConfigError(f"{where}: {value:g} rad is beyond {what}"
                                  f"{_degrees_hint(value, bound, kind)}")


def _degrees_hint(value: float, bound: float, kind: str) -> str:
    """``: degrees typed into radians? ...`` when ``value`` is more than a turn in rad and read
    as degrees is within ``bound``."""
    if kind == "prismatic" or abs(value) <= TURN or abs(math.radians(value)) > bound + 1e-9:
        return ""
    return (f": degrees typed into radians? ({value:g} deg = {math.radians(value):.4g} rad; "
            f"the config's angles are in rad)")


def _default(section: str, key: str) -> Any:
    obj: Any = RunConfig()
    for part in section.split("."):
        obj = getattr(obj, part)
    return getattr(obj, key)


def _selected(config: RunConfig, section: str) -> bool:
    """Whether the per-joint checks of ``validate`` look at ``section``: not a task's, which
    ``validate_task`` checks for the task's own kind (the other drivers' tables are not parsed
    at all, ``DriverConfig``)."""
    return section != "task.waypoints"


# -- a URDF arm's defaults, and scalars for per-joint lists -------------------------------------
#
# These work on the TOML document before it is parsed, so that what they fill in is validated
# like anything the user wrote, and ``malc config`` prints the result: a complete config.


def _table(data: dict[str, Any], dotted: str) -> dict[str, Any] | None:
    """The sub-table ``dotted`` of ``data``, made if absent; None if something else is there."""
    table: Any = data
    for part in dotted.split("."):
        if not isinstance(table, dict):
            return None
        table = table.setdefault(part, {})
    return table if isinstance(table, dict) else None


_URDF_CACHE: dict[tuple[str, float], UrdfInfo] = {}


def urdf_info(name: str, where: str) -> UrdfInfo:
    """The joints and links of the URDF a config names (read once per file and version)."""
    if "\x00" in name:
        # Read before the sections' own checks (the URDF fills them in): the same refusal.
        raise ConfigError(f"{where}: must not contain a NUL byte")
    try:
        path = resolve_urdf_path(name, where)
        key = (str(path.resolve()), path.stat().st_mtime)
        if key not in _URDF_CACHE:
            _URDF_CACHE[key] = read_urdf(path)
        return _URDF_CACHE[key]
    except (UrdfError, OSError) as exc:
        raise ConfigError(str(exc)) from None


def _names(joints: Any) -> list[str] | None:
    if isinstance(joints, list) and all(isinstance(x, str) for x in joints):
        return list(joints)
    return None


def _expand_urdf_arm(data: dict[str, Any]) -> None:
    """Fill a URDF arm's joints, locked joints, plane, limits, plant and model from ``arm.urdf``."""
    arm = _table(data, "arm")
    if arm is None or not isinstance(arm.get("urdf"), str) or not arm["urdf"]:
        return
    name = arm["urdf"]
    info = urdf_info(name, "arm.urdf")
    movable = {j.name: j for j in info.movable}
    listing = ", ".join(movable) or "none"
    if not movable:
        raise ConfigError(f"arm.urdf: {info.path.name} has no movable joint")
    locked_raw = arm.get("locked", {})
    if isinstance(locked_raw, dict):
        for joint in locked_raw:
            if joint not in movable:
                raise ConfigError(f"arm.locked.{joint}: not a movable joint of {info.path.name} "
                                  f"(movable: {listing})")
    else:
        locked_raw = {}
    if "joints" not in arm:
        arm["joints"] = [j for j in movable if j not in locked_raw]
    joints = _names(arm["joints"])
    if joints is None:
        return  # parse_section says what is wrong with it
    for i, joint in enumerate(joints):
        if joint not in movable:
            raise ConfigError(f"arm.joints[{i}]: {joint!r} is not a movable joint of "
                              f"{info.path.name} (movable: {listing})")
        if joint in locked_raw:
            raise ConfigError(f"arm.locked.{joint}: is one of arm.joints, it cannot be locked")
    arm["locked"] = {
        j: locked_raw.get(j, movable[j].clamp(0.0)) for j in movable if j not in joints
    }
    arm.setdefault("plane", "3d")
    limits = _table(data, "arm.limits")
    chosen = [movable[j] for j in joints]
    if limits is not None:
        limits.setdefault("position_min", [j.lower for j in chosen])
        limits.setdefault("position_max", [j.upper for j in chosen])
        if all(j.velocity > 0 for j in chosen):
            limits.setdefault("velocity", [j.velocity for j in chosen])
        if all(j.effort > 0 for j in chosen):
            limits.setdefault("torque", [j.effort for j in chosen])
    sim = _table(data, "driver.sim")
    if sim is not None:
        sim.setdefault("urdf", name)
    model = _table(data, "model")
    if model is not None:
        model.setdefault("kind", "urdf")
        if isinstance(model["kind"], str) and model["kind"].startswith("urdf"):
            model.setdefault("urdf", name)
    # link names, checked against the file that has to carry them
    tasks = data.get("tasks")
    cycle = [f"tasks.{task}" for task in tasks] if isinstance(tasks, dict) else []
    links = (("driver.sim", "payload_link", sim.get("urdf") if sim else name),
             ("model", "payload_link", model.get("urdf") if model else name),
             *((f"{task}.cartesian", "tool_link", name) for task in ["task", *cycle]))
    for where, key, file in links:
        table = _table(data, where)
        link = table.get(key) if table is not None else None
        if not isinstance(link, str) or not link or not isinstance(file, str) or not file:
            continue
        linked = urdf_info(file, f"{where}.urdf")
        if link not in linked.links:
            raise ConfigError(f"{where}.{key}: {linked.path.name} has no link {link!r} (links: "
                              f"{', '.join(linked.links)})")


# Per-joint keys whose default is not the same on every joint have no meaning on another arm;
# these take another key's value there (the reset holds with the learning's gains, the damped
# stop damps with the reset's damping).
_DEFAULT_FROM = {
    ("reset", "kp"): ("learning", "kp"),
    ("reset", "kd"): ("learning", "kd"),
    ("safety", "damping_kd"): ("reset", "kd"),
}


def _broadcast(data: dict[str, Any]) -> None:
    """A scalar given for a per-joint list means that value on every joint; a per-joint list
    left out on an arm of other than two joints takes its default's value on every joint.

    The driver tables parsed as settings (``_driver_tables``) are treated alike, their per-joint
    keys being the fields their settings type marks ``per_joint``."""
    arm = data.get("arm")
    joints = _names(arm.get("joints")) if isinstance(arm, dict) else None
    defaults = RunConfig()
    n = len(joints) if joints is not None else defaults.joints
    for section, keys in PER_JOINT.items():
        table = _table(data, section)
        if table is None:
            continue
        default_section: Any = defaults
        for part in section.split("."):
            default_section = getattr(default_section, part)
        for key in keys:
            default = getattr(default_section, key)
            if _broadcast_key(table, key, default, n) or key in table or len(default) == n:
                continue
            source = _DEFAULT_FROM.get((section, key))
            if source is not None:
                other = _table(data, source[0])
                value = other.get(source[1]) if other is not None else None
                if isinstance(value, list) and len(value) == n and all(
                    isinstance(x, int | float) and not isinstance(x, bool) and x > 0
                    for x in value
                ):
                    table[key] = list(value)
    tasks = data.get("tasks")
    waypoints = defaults.task.waypoints
    for task in tasks.values() if isinstance(tasks, dict) else ():
        table = _table(task, "waypoints") if isinstance(task, dict) else None
        for key in PER_JOINT["task.waypoints"] if table is not None else ():
            _broadcast_key(table, key, getattr(waypoints, key), n)  # type: ignore[arg-type]
    driver = data.get("driver", {})
    if not isinstance(driver, dict):
        return  # parse_driver_section says what is wrong with it
    for name, settings_type in _driver_tables(driver):
        given = driver.get(name, {})
        if not isinstance(given, dict):
            continue
        table = dict(given)
        default_settings = settings_type()
        for f in dataclasses.fields(settings_type):
            if f.metadata.get("per_joint"):
                _broadcast_key(table, f.name, getattr(default_settings, f.name), n)
        if table or name in driver:
            data.setdefault("driver", driver)[name] = table


def _broadcast_key(table: dict[str, Any], key: str, default: list[Any], n: int) -> bool:
    """A scalar at ``key`` made a list of ``n``; a missing key whose default is one value on
    every joint but not ``n`` long made that value ``n`` times. True if ``key`` was changed."""
    raw = table.get(key)
    if isinstance(raw, int | float | str) and not isinstance(raw, bool):
        table[key] = [raw] * n
        return True
    if raw is None and len(default) != n and len(set(default)) == 1:
        table[key] = [default[0]] * n
        return True
    return False


def _driver_tables(driver: dict[str, Any]) -> list[tuple[str, type[Any]]]:
    """The ``[driver]`` tables a run parses as settings, with their settings types: the
    selected driver's, and for ``mit-can`` and ``cia402-can`` the ``sim`` table of their
    in-process emulator's arm."""
    from drivers import get_driver

    name = driver.get("name", DriverConfig.name)
    if not isinstance(name, str):
        return []
    try:
        selected = get_driver(name)
    except MalcError:
        return []  # parse_driver_section says what is wrong with it
    found = [selected]
    if selected.emulated_arm:
        found.append(get_driver(selected.emulated_arm))
    return [(d.table_name(), d.settings_type) for d in found
            if isinstance(d.settings_type, type) and dataclasses.is_dataclass(d.settings_type)]


def packaged_configs() -> list[str]:
    """Names of the configs shipped in the package."""
    root = resources.files("runtime.config") / "packaged"
    return sorted(p.name.removesuffix(".toml") for p in root.iterdir() if p.name.endswith(".toml"))


def read_config_document(name_or_path: str | None = None) -> tuple[dict[str, Any], str]:
    """The parsed TOML of a config path or packaged name, and where it came from."""
    name = name_or_path or "default"
    path = Path(name)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError(f"{name}: no such config file")
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{name}: cannot read ({exc})") from exc
        source = str(path)
    else:
        resource = resources.files("runtime.config") / "packaged" / f"{name}.toml"
        if not resource.is_file():
            raise ConfigError(
                f"{name}: not a config file nor a packaged config "
                f"(packaged: {', '.join(packaged_configs())})"
            )
        text = resource.read_text(encoding="utf-8")
        source = name
    try:
        return tomllib.loads(text.removeprefix("\ufeff")), source
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{source}: not valid TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(f"{source}: not valid TOML: nested too deeply") from None


def load_config(name_or_path: str | None = None) -> RunConfig:
    """Load, validate and return a run configuration (packaged name or TOML path)."""
    data, source = read_config_document(name_or_path)
    return config_from_dict(data, source=source, base=document_folder(source))


def document_folder(source: str) -> Path:
    """The folder the relative paths of a config document are relative to: the file's own
    folder (``source`` as ``read_config_document`` names it), or the packaged configs'."""
    path = Path(source)
    if path.suffix == ".toml" or path.exists():
        return path.expanduser().absolute().parent
    return Path(str(resources.files("runtime.config") / "packaged"))


def resolve_paths(data: dict[str, Any], base: Path) -> None:
    """Make the document's relative file paths (the keys declared ``spec(path=True)``: the
    arm's, the model's and the simulated plant's URDF, a plug-in driver's files) absolute, taken
    relative to ``base``, the config file's folder; a file that is not there is an error saying
    relative to what. Only the sections a run parses are looked at (the selected driver's tables,
    ``_driver_tables``)."""
    hints = get_type_hints(RunConfig)
    sections: list[tuple[str, dict[str, Any], type[Any]]] = [
        (name, data[name], hints[name]) for name in hints
        if name not in ("driver", "source", "tasks") and isinstance(data.get(name), dict)
    ]
    tasks = data.get("tasks")
    if isinstance(tasks, dict):  # a cycle's tasks, each a [task]
        sections += [(f"tasks.{name}", table, TaskConfig) for name, table in tasks.items()
                     if isinstance(table, dict)]
    driver = data.get("driver")
    if isinstance(driver, dict):
        for name, settings_type in _driver_tables(driver):
            if isinstance(driver.get(name), dict):
                sections.append((f"driver.{name}", driver[name], settings_type))
    for where, table, section_type in sections:
        for key_path in path_keys(section_type):
            inner: Any = table
            for part in key_path[:-1]:
                inner = inner.get(part) if isinstance(inner, dict) else None
            if not isinstance(inner, dict):
                continue
            key = ".".join((where, *key_path))
            if key_path[-1] not in inner:
                continue
            value = inner[key_path[-1]]
            if isinstance(value, list):  # one file per joint (a drive's EDS)
                inner[key_path[-1]] = [_resolved(v, base, f"{key}[{i}]")
                                       for i, v in enumerate(value)]
            else:
                inner[key_path[-1]] = _resolved(value, base, key)


def _resolved(value: Any, base: Path, key: str) -> Any:
    """``value`` made absolute against ``base`` if it is a relative file path (else as it is:
    parse_section says what is wrong with a non-string); a missing file is a ``ConfigError``."""
    if not isinstance(value, str) or not names_a_file(value) or "\x00" in value:
        return value
    path = Path(value).expanduser()
    if path.is_absolute():
        return value
    full = Path(os.path.normpath(base / path))
    if not full.exists():
        raise ConfigError(f"{key}: no such file: {value} (relative to the config file's "
                          f"folder, {base})")
    return str(full)


def _cycle_document(data: dict[str, Any]) -> None:
    """A cycle's document: ``[tasks.<name>]`` tables and ``cycle`` (the tables' order when left
    out), never beside a plain ``[task]``."""
    tasks, cycle = data.get("tasks"), data.get("cycle")
    if tasks is None:
        if cycle is not None:
            raise ConfigError("cycle: names tasks of [tasks.<name>] tables, and there are none "
                              "(a plain [task] needs no cycle)")
        return
    if "task" in data:
        raise ConfigError("task: give either one [task] or [tasks.<name>] tables (a cycle), not "
                          "both")
    if not isinstance(tasks, dict) or not tasks:
        raise ConfigError("tasks: must be tables of tasks, [tasks.<name>], one at least")
    if cycle is None or cycle == []:
        data["cycle"] = list(tasks)


def _resolve_plans_from(data: dict[str, Any], base: Path) -> None:
    """``learning.plans_from``, a folder, relative to the config file's folder like the file
    paths, but not required to exist yet (it is looked at when the run starts: a daemon's
    folder of runs may not exist before its first run); ``newest`` names no folder."""
    learning = data.get("learning")
    value = learning.get("plans_from") if isinstance(learning, dict) else None
    if not isinstance(value, str) or value in ("", "newest") or "\x00" in value:
        return
    path = Path(value).expanduser()
    if not path.is_absolute():
        learning["plans_from"] = os.path.normpath(base / path)  # type: ignore[index]


def config_from_dict(
    data: dict[str, Any], source: str = "<dict>", *, prefix: bool = True,
    base: Path | None = None,
) -> RunConfig:
    """Validate a parsed TOML document into a RunConfig.

    ``[driver]`` is parsed after the registry lookup of ``driver.name`` (``DriverConfig``).
    Errors name the key, after ``source`` unless ``prefix`` is false. ``base`` is the folder
    the document's relative file paths are relative to (``document_folder``: the config file's);
    without it they stay as written, relative to the working folder.
    """
    try:
        if not isinstance(data, dict):
            raise ConfigError(f"must be a table, got {type(data).__name__}")
        if "linear_plant" in data:
            raise ConfigError(
                "describes a linear plant (for `malc check`), not an arm: it cannot be run"
            )
        if "source" in data:
            raise ConfigError("source: unknown key")
        data = copy.deepcopy(data)
        _cycle_document(data)
        if base is not None:
            resolve_paths(data, base)
            _resolve_plans_from(data, base)
        _expand_urdf_arm(data)
        _broadcast(data)
        rest = {k: v for k, v in data.items() if k != "driver"}
        driver = parse_driver_section(data.get("driver", {}))
        config = parse_section(RunConfig, rest, "")
        if config.tasks:  # code that knows one task sees the cycle's first
            config = dataclasses.replace(config, task=config.tasks[config.cycle[0]])
        return validate(dataclasses.replace(config, driver=driver, source=source))
    except ConfigError as exc:
        if not prefix:
            raise
        raise ConfigError(f"{source}: {exc}") from None
