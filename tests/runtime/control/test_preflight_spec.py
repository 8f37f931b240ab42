"""``runtime.control.preflight``: what ``malc run`` and ``malc check`` refuse before anything
moves, and what they hand on.

The task's path against each limit, with the first tick and joint that leaves it named in one
line; the torque judged by the full model (gravity included), with the demands reported; the
status endpoints; and the whole preflight's parts, none of them opened.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import DriverState
from runtime.arm.models import full_model
from runtime.config import load_config
from runtime.control.preflight import (
    Preflight,
    TaskRefused,
    check_status_endpoints,
    check_task,
    preflight,
    torque_estimate,
)
from runtime.errors import BadInput
from runtime.paths import desired_path
from runtime.trial import DesiredPath

CONFIG = load_config("default")
DESIRED = desired_path(CONFIG)


def shifted(ticks: int, joint: int, what: str, value: float) -> DesiredPath:
    """The default path with one sample of ``what`` (q or qd) of ``joint`` set to ``value``."""
    q, qd = DESIRED.q.copy(), DESIRED.qd.copy()
    {"q": q, "qd": qd}[what][ticks, joint] = value
    return DesiredPath(DESIRED.t, q, qd, DESIRED.qdd)


def test_the_torque_estimate_is_the_full_models_inverse_dynamics():
    expected = full_model(CONFIG).inverse_dynamics(DESIRED.q, DESIRED.qd, DESIRED.qdd)
    assert np.array_equal(torque_estimate(CONFIG, DESIRED), expected)
    assert np.abs(expected).max() > 1.0  # gravity in the vertical plane: far from zero


def test_a_task_within_the_limits_reports_its_peak_demands():
    demands = check_task(CONFIG, DESIRED)
    assert demands == {
        "peak_position": np.abs(DESIRED.q).max(axis=0).tolist(),
        "peak_velocity": np.abs(DESIRED.qd).max(axis=0).tolist(),
        "peak_torque": np.abs(torque_estimate(CONFIG, DESIRED)).max(axis=0).tolist(),
    }


@pytest.mark.parametrize(("what", "joint", "value", "says"), [
    ("q", 1, 3.0, "task refused: elbow position 3 rad at t = 0.250 s leaves the limit "
                  "[-2.9, 2.9] rad"),
    ("q", 0, -3.0, "task refused: shoulder position -3 rad at t = 0.250 s leaves the limit "
                   "[-2.9, 2.9] rad"),
    ("qd", 0, 8.5, "task refused: shoulder velocity 8.5 rad/s at t = 0.250 s leaves the limit "
                   "[-8, 8] rad/s"),
    ("qd", 1, -8.5, "task refused: elbow velocity -8.5 rad/s at t = 0.250 s leaves the limit "
                    "[-8, 8] rad/s"),
    ("q", 1, math.nan, "task refused: elbow position nan rad at t = 0.250 s leaves the limit "
                       "[-2.9, 2.9] rad"),
])
def test_the_first_sample_out_of_a_limit_is_named(what, joint, value, says):
    desired = shifted(250, joint, what, value)
    with pytest.raises(TaskRefused) as refused:
        check_task(CONFIG, desired)
    assert str(refused.value) == says
    assert isinstance(refused.value, BadInput) and refused.value.exit_code == 2


def test_a_sample_at_a_limit_is_within_it_and_the_earliest_tick_is_named():
    limit = CONFIG.arm.limits.velocity[0]
    check_task(CONFIG, shifted(10, 0, "qd", limit))
    check_task(CONFIG, shifted(10, 0, "qd", -limit))
    q = DESIRED.q.copy()
    q[400, 0] = q[300, 1] = 3.5
    with pytest.raises(TaskRefused, match=r"^task refused: elbow position 3.5 rad at t = 0.300"):
        check_task(CONFIG, DesiredPath(DESIRED.t, q, DESIRED.qd, DESIRED.qdd))
    q[300, 0] = 3.5  # the same tick on both joints: the first joint
    with pytest.raises(TaskRefused, match=r"^task refused: shoulder position"):
        check_task(CONFIG, DesiredPath(DESIRED.t, q, DESIRED.qd, DESIRED.qdd))


def test_the_torque_limit_is_judged_with_gravity():
    peak = np.abs(torque_estimate(CONFIG, DESIRED)).max(axis=0)
    lower = CONFIG.replace(**{"arm.limits.torque": [float(peak[0]) * 0.99, 18.0]})
    with pytest.raises(TaskRefused) as refused:
        check_task(lower, DESIRED)
    assert str(refused.value).startswith("task refused: shoulder torque ")
    assert str(refused.value).endswith(f"leaves the limit [{-peak[0] * 0.99:g}, "
                                       f"{peak[0] * 0.99:g}] N m")
    check_task(CONFIG.replace(**{"arm.limits.torque": [float(peak[0]), 18.0]}), DESIRED)


def test_status_endpoints_are_checked_only_when_status_is_on():
    bad = CONFIG.replace(**{"status.connect": ["tcp/127.0.0.1:7447", "nonsense"]})
    with pytest.raises(BadInput) as refused:
        check_status_endpoints(bad)
    assert str(refused.value).startswith("status.connect[1]: 'nonsense' is not a zenoh endpoint")
    listen = CONFIG.replace(**{"status.listen": ["tcp/127.0.0.1:7447", "127.0.0.1:7448"]})
    with pytest.raises(BadInput, match=r"^status.listen\[1\]: .127.0.0.1:7448."):
        check_status_endpoints(listen)
    check_status_endpoints(bad.replace(**{"status.enabled": False}))
    check_status_endpoints(CONFIG)


def test_the_preflight_builds_every_part_and_opens_nothing():
    checked = preflight(CONFIG)
    assert isinstance(checked, Preflight)
    assert np.array_equal(checked.desired.q, DESIRED.q)
    assert checked.demands == check_task(CONFIG, DESIRED)
    assert checked.learner.law == CONFIG.learning.law
    assert checked.guard.first().plan is not None
    assert checked.driver.state is DriverState.CLOSED
    assert checked.driver.joint_names == tuple(CONFIG.arm.joints)


@pytest.mark.parametrize(("changes", "says"), [
    ({"arm.limits.velocity": [1.0, 1.0]}, "task refused: shoulder velocity"),
    ({"learning.kd": [30.0, 6.0], "driver.name": "mit-can"}, "learning.kd[0]: 30 exceeds"),
    ({"status.connect": ["nonsense"]}, "status.connect[0]: 'nonsense'"),
])
def test_the_preflight_refuses_in_one_line_before_anything_moves(changes, says):
    with pytest.raises(BadInput) as refused:
        preflight(CONFIG.replace(**changes))
    assert str(refused.value).startswith(says) and "\n" not in str(refused.value)
