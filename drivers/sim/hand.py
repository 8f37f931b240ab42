"""A scripted hand on the simulated arm: what moves it while ``malc record`` holds it free.

A person teaching a motion holds the arm and leads it; the motors hold it with zero stiffness
and compensate gravity, so it goes where it is led. On the simulated arm the person is a
script: a CSV of time (s) and joint positions (rad), its joints named in a header (in any
order) or, without one, in the arm's order. The hand pulls each joint towards the script's
position and velocity at the simulation's time (from when the arm was opened) through a spring
and a damper, ``tau = hand_kp (q_hand - q) + hand_kd (qd_hand - qd)``, a grip that gives a
little as a hand's does, so the recording shows what the arm did, not the script. Before the
script's first time the hand holds its first position, after the last its last. The motors do
not measure the hand's torque, as they do not measure friction.

A joint-space grip, rather than a force on one link, because a script written in joint
positions is what a user has at hand (a path of another arm, waypoints): a force at the tool
would leave a redundant arm's elbow free to fall where the model's gravity is off. In the
PyBullet window (``--gui``) a person can also drag the arm with the mouse, PyBullet's own
picking.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from drivers.errors import ConfigError


def read_hand_script(path: Path, joints: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """The script's times (K,) and positions (K, n) in ``joints``' order; ``ConfigError`` naming
    ``driver.sim.hand`` for a file that is not one."""
    where = "driver.sim.hand"
    if not path.is_file():
        raise ConfigError(f"{where}: no such file: {path}")
    try:
        with path.open(encoding="utf-8-sig", newline="") as stream:
            rows = [[cell.strip() for cell in row] for row in csv.reader(stream)
                    if row and not row[0].lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: cannot read {path} ({exc})") from None
    if not rows:
        raise ConfigError(f"{where}: {path.name} has no rows")
    columns = list(range(len(joints) + 1))
    if not _numeric(rows[0]):
        head, rows = rows[0], rows[1:]
        missing = [j for j in joints if j not in head[1:]]
        if missing:
            raise ConfigError(f"{where}: {path.name}'s header has no column for {missing[0]}")
        columns = [0, *(head.index(j, 1) for j in joints)]
    values = []
    for number, row in enumerate(rows, start=1):
        try:
            values.append([float(row[c]) for c in columns])
        except (ValueError, IndexError):
            raise ConfigError(f"{where}: {path.name} row {number}: needs the time and one "
                              f"finite position per joint ({len(joints)})") from None
    table = np.asarray(values, dtype=float)
    if table.shape[0] < 2 or not np.all(np.isfinite(table)) or np.any(np.diff(table[:, 0]) <= 0):
        raise ConfigError(f"{where}: {path.name} needs two or more rows of finite numbers at "
                          "rising times")
    return table[:, 0], table[:, 1:]


def _numeric(row: list[str]) -> bool:
    try:
        return all(math.isfinite(float(cell)) for cell in row)
    except ValueError:
        return False


class Hand:
    """The script as the simulation reads it: its target position and velocity at a time."""

    def __init__(self, t: np.ndarray, q: np.ndarray, kp: list[float], kd: list[float]) -> None:
        self.t = t
        self.q = q
        self.qd = np.gradient(q, t, axis=0)
        self.kp = [float(x) for x in kp]
        self.kd = [float(x) for x in kd]

    def target(self, time_s: float) -> tuple[list[float], list[float]]:
        """The script's positions and velocities at ``time_s``, held before and after it."""
        if not self.t[0] < time_s < self.t[-1]:
            k = 0 if time_s <= self.t[0] else -1
            return self.q[k].tolist(), [0.0] * self.q.shape[1]
        q = [float(np.interp(time_s, self.t, column)) for column in self.q.T]
        qd = [float(np.interp(time_s, self.t, column)) for column in self.qd.T]
        return q, qd
