"""The messages of every channel, built from rows of a trial's Record (DESIGN.md, Logs).

One builder serves the writer process (every tick, into the trial file) and the live view
(``malc run --foxglove``: decimated rows, over Foxglove's WebSocket), so both carry exactly the
same messages. Per tick, in this order:

- ``/joint_states`` (``foxglove.JointStates``, Foxglove's own layout): ``timestamp`` ``{sec,
  nsec}`` and ``joints``, one ``{name, position, velocity, effort}`` per joint. Foxglove's
  schema types the values as numbers and makes them optional, so a non-finite value (a fault
  sample the loop kept) is left out of its joint's entry rather than written as ``null``;
  ``runtime.logs.reader`` reads a missing value back as NaN.
- ``/malc/command``, ``/malc/desired``, ``/malc/timing``: malc's own channels.
- ``/malc/tracking`` (``malc.Tracking``): the tracking error ``qD - q`` and the torque limit per
  joint, so that Foxglove's plots can draw the error and the torque against its limit.
- ``/tf`` (``foxglove.FrameTransforms``), on every ``tf_every``-th tick and the trial's last
  tick: the links' transforms for the measured angles; the first one also carries the static
  transforms (``runtime.arm.robot``).
- ``/malc/phase`` (``malc.Phase``), before the other messages of a tick where the phase changes:
  ``trial`` at tick 0, then, for a trial that ended early, the parts of the stop that follows
  it, whose ticks come after the trial's on every channel above, numbered on from them, with
  the stop's own set-points, gains and desired path (``StopRows``).

malc's own messages are encoded by their record types (``runtime.logs.records``: exactly the
type's fields, in order, at the cost of a dict literal); Foxglove's are built here in
Foxglove's layout.

Once per trial file, before its first tick: ``/robot_description`` (``std_msgs/String``) with
the arm's URDF, meshes embedded, if that message fits ``channels.MAX_ROBOT_DESCRIPTION_BYTES``
(``oversized_description``). Log and publish times are the tick's ``actual_ns``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import orjson

from runtime.logs import channels as ch
from runtime.logs.records import DesiredState, JointCommand, LoopTiming, Phase, Tracking
from runtime.trial import PHASES, TRIAL

if TYPE_CHECKING:
    from runtime.arm.robot import RobotModel

_dumps = orjson.dumps

#: /tf on every 10th tick: 100 Hz at 1 kHz, smoother than a screen refreshes; the arm's
#: angles themselves are in /joint_states at every tick.
TF_EVERY = 10

Message = tuple[str, int, bytes, int]  # topic, time (ns), JSON, sequence (tick index)


def _finite(*arrays: np.ndarray) -> bool:
    return all(bool(np.isfinite(a).all()) for a in arrays)


def _joint_entries(names: Sequence[str], q: list, qd: list, tau: list,
                   finite: bool) -> list[dict[str, Any]]:
    if finite:
        return [{"name": n, "position": p, "velocity": v, "effort": e}
                for n, p, v, e in zip(names, q, qd, tau, strict=True)]
    joints = []
    for n, p, v, e in zip(names, q, qd, tau, strict=True):
        joint: dict[str, Any] = {"name": n}
        for key, value in (("position", p), ("velocity", v), ("effort", e)):
            if np.isfinite(value):
                joint[key] = value
        joints.append(joint)
    return joints


def robot_description(robot: RobotModel) -> bytes:
    """The ``/robot_description`` message of ``robot``: its display URDF, meshes embedded."""
    return _dumps({"data": robot.display_urdf})


def oversized_description(robot: RobotModel) -> str | None:
    """Why ``robot``'s ``/robot_description`` cannot go into a trial file (too large for the
    chunk bound the reader keeps: ``channels.MAX_ROBOT_DESCRIPTION_BYTES``), or None."""
    size = len(robot_description(robot))
    if size <= ch.MAX_ROBOT_DESCRIPTION_BYTES:
        return None
    return (f"{robot.source.name} with its meshes embedded is {size / 2**20:.1f} MiB, over the "
            f"{ch.MAX_ROBOT_DESCRIPTION_BYTES / 2**20:g} MiB a trial file carries (smaller "
            f"meshes would fit)")


class TrialMessages:
    """Builds one trial's messages from its rows (see the module docstring).

    Parameters
    ----------
    joint_names
        ``/joint_states`` names, in joint order.
    kp, kd
        The plan's gains (constant over a trial).
    tau_limit
        The torque limit per joint, N m.
    ticks
        Ticks in the trial (the last one always carries ``/tf``).
    robot
        The arm's display model, or None: no ``/robot_description`` and no ``/tf``.
    tf_every
        ``/tf`` on every ``tf_every``-th tick.
    """

    def __init__(
        self,
        joint_names: Sequence[str],
        kp: Sequence[float],
        kd: Sequence[float],
        tau_limit: Sequence[float],
        ticks: int,
        robot: RobotModel | None = None,
        tf_every: int = TF_EVERY,
    ) -> None:
        self.names = list(joint_names)
        self.kp = [float(x) for x in kp]
        self.kd = [float(x) for x in kd]
        self.tau_limit = [float(x) for x in tau_limit]
        self.ticks = int(ticks)
        self.robot = robot
        self.tf_every = max(1, int(tf_every))
        self.description_sent = False
        self.static_sent = False
        self.phase: tuple[int, int] | None = None  # the last (phase, stop) sent on /malc/phase

    # -- once per file ------------------------------------------------------------------------

    def robot_description(self) -> bytes | None:
        """The ``/robot_description`` message (None without a robot model)."""
        if self.robot is None:
            return None
        return robot_description(self.robot)

    def static_tf(self, time_ns: int) -> bytes | None:
        """A ``/tf`` message with only the static transforms (None without a robot model)."""
        if self.robot is None:
            return None
        return _dumps({"transforms": self.robot.static_transforms(time_ns)})

    # -- per tick -----------------------------------------------------------------------------

    def rows(
        self,
        a: int,
        b: int,
        measured: Mapping[str, np.ndarray],
        plan: Mapping[str, np.ndarray],
        desired: Mapping[str, np.ndarray],
        only: Sequence[int] | None = None,
        *,
        first_tick: int = 0,
        phases: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Iterator[Message]:
        """The messages of ticks ``a`` to ``b - 1`` (or of the ticks in ``only``, which lie in
        that range), in tick order and, within a tick, in the module docstring's order.

        ``measured`` holds the Record's ``q``, ``qd``, ``tau``, ``scheduled_ns``,
        ``actual_ns``, ``lateness_ns``, ``overrun``; ``plan`` its ``t``, ``q_ref``, ``qd_ref``,
        ``tau_ff`` (and ``kp``, ``kd`` per tick, where the gains change: a stop's); ``desired``
        its ``t``, ``q``, ``qd``, ``qdd`` (``qdd`` may be left out). Row ``i`` of the arrays is
        tick ``first_tick + i``; ``phases`` the rows' phase and stop (``StopRecord.phase`` and
        ``stop``), None for the trial's own rows.
        """
        if b <= a:
            return
        index = np.arange(a, b) if only is None else np.asarray(only, dtype=np.int64)
        sel = index if only is not None else slice(a, b)
        # Slices first, then lists: one pass through numpy per array, not per element.
        q_rows, qd_rows, tau_rows = measured["q"][sel], measured["qd"][sel], measured["tau"][sel]
        finite = _finite(q_rows, qd_rows, tau_rows)
        actual = measured["actual_ns"][sel].tolist()
        scheduled = measured["scheduled_ns"][sel].tolist()
        lateness = measured["lateness_ns"][sel].tolist()
        overrun = measured["overrun"][sel].tolist()
        q, qd, tau = q_rows.tolist(), qd_rows.tolist(), tau_rows.tolist()
        plan_t, q_ref = plan["t"][sel].tolist(), plan["q_ref"][sel].tolist()
        qd_ref, tau_ff = plan["qd_ref"][sel].tolist(), plan["tau_ff"][sel].tolist()
        desired_q_rows = desired["q"][sel]
        desired_t, desired_q = desired["t"][sel].tolist(), desired_q_rows.tolist()
        desired_qd = desired["qd"][sel].tolist()
        desired_qdd = desired["qdd"][sel].tolist() if "qdd" in desired else [None] * len(actual)
        error = (desired_q_rows - q_rows).tolist()
        ticks = (index + first_tick).tolist()
        per_tick_gains = plan["kp"].ndim == 2 if "kp" in plan else False
        if per_tick_gains:
            kp_rows, kd_rows = plan["kp"][sel].tolist(), plan["kd"][sel].tolist()
        if phases is not None:
            phase_rows, stop_rows = phases[0][sel].tolist(), phases[1][sel].tolist()

        tf_rows: dict[int, list[dict[str, Any]]] = {}
        if self.robot is not None:
            last = self.ticks - 1
            wanted = [k for k, i in enumerate(ticks) if i % self.tf_every == 0 or i == last]
            if wanted:
                transforms = self.robot.joint_transforms(
                    q_rows[wanted], [actual[k] for k in wanted])
                tf_rows = dict(zip(wanted, transforms, strict=True))

        names, kp, kd, limit = self.names, self.kp, self.kd, self.tau_limit
        encode_command, encode_desired = JointCommand.encode, DesiredState.encode
        encode_timing, encode_tracking = LoopTiming.encode, Tracking.encode
        encode_phase = Phase.encode
        for k, i in enumerate(ticks):
            t_ns = actual[k]
            if not self.description_sent:
                self.description_sent = True
                description = self.robot_description()
                if description is not None:
                    yield ch.ROBOT_DESCRIPTION, t_ns, description, 0
            now = (TRIAL, 0) if phases is None else (phase_rows[k], stop_rows[k])
            if now != self.phase:
                self.phase = now
                stop = None if now[0] == TRIAL else ("trial", "end")[now[1]]
                yield ch.PHASE, t_ns, encode_phase(
                    tick=i, time_ns=t_ns, phase=PHASES[now[0]], stop=stop), i
            if per_tick_gains:
                kp, kd = kp_rows[k], kd_rows[k]
            sec, nsec = divmod(t_ns, 1_000_000_000)
            yield ch.JOINT_STATES, t_ns, _dumps({
                "timestamp": {"sec": sec, "nsec": nsec},
                "joints": _joint_entries(names, q[k], qd[k], tau[k], finite),
            }), i
            yield ch.COMMAND, t_ns, encode_command(
                tick=i, time_ns=t_ns, t=plan_t[k], q_ref=q_ref[k], qd_ref=qd_ref[k], kp=kp,
                kd=kd, tau_ff=tau_ff[k]), i
            yield ch.DESIRED, t_ns, encode_desired(
                tick=i, time_ns=t_ns, t=desired_t[k], q=desired_q[k], qd=desired_qd[k],
                qdd=desired_qdd[k]), i
            yield ch.TIMING, t_ns, encode_timing(
                tick=i, scheduled_ns=scheduled[k], actual_ns=t_ns, lateness_ns=lateness[k],
                overrun=overrun[k]), i
            yield ch.TRACKING, t_ns, encode_tracking(
                tick=i, time_ns=t_ns, error=error[k], tau_limit=limit), i
            row = tf_rows.get(k)
            if row is not None:
                if not self.static_sent:
                    self.static_sent = True
                    row = self.robot.static_transforms(t_ns) + row  # type: ignore[union-attr]
                yield ch.TF, t_ns, _dumps({"transforms": row}), i
