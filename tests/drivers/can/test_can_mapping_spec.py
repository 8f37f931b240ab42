"""The joint <-> motor mapping (``drivers.can.mapping``) as a specification, formula by formula.

Per joint: direction ``d`` (+1 or -1), gear ``g`` (motor turns per joint turn), zero offset ``o``
(the joint angle at the motor's zero). ``q = d q_m / g + o``, ``qd = d qd_m / g``, ``tau = d g
tau_m``; the other way ``q_m = d g (q - o)``, ``qd_m = d g qd``, ``tau_m = d tau / g``, gains
``/ g^2``. Every joint of these mappings differs in all three, so a formula that used the wrong
joint's factor, dropped the offset or the gear, or inverted one shows in some number below.
"""

from __future__ import annotations

import numpy as np
import pytest

from drivers.can.config import MitCanConfig
from drivers.can.mapping import JointMapping

D = [1.0, -1.0, -1.0]
OFF = [0.25, -0.1, 0.4]
G = [2.0, 3.0, 9.0]


def mapping() -> JointMapping:
    return JointMapping(D, OFF, G)


def test_the_factors_per_joint():
    m = mapping()
    assert m.joints == 3 and not m.identity
    assert np.allclose(m.per_gear, [0.5, -1 / 3, -1 / 9])
    assert np.allclose(m.times_gear, [2.0, -3.0, -9.0])
    assert np.allclose(m.gain, [1 / 4, 1 / 9, 1 / 81])
    assert m.direction.dtype == float and m.zero_offset.tolist() == OFF
    assert m.gear_ratio.tolist() == G


@pytest.mark.parametrize(
    ("direction", "offset", "gear"),
    [
        ([1, 1], [0.0, 0.0], [1.0, 1.0]),
        ([1.0, 1.0], [0.0, 0.0], [1.0, 1.0]),
    ],
)
def test_the_identity_is_recognised(direction, offset, gear):
    assert JointMapping(direction, offset, gear).identity is True


@pytest.mark.parametrize(
    ("direction", "offset", "gear"),
    [
        ([1, -1], [0.0, 0.0], [1.0, 1.0]),  # a reversed joint only
        ([1, 1], [0.0, 0.1], [1.0, 1.0]),  # an offset only
        ([1, 1], [0.0, 0.0], [1.0, 2.0]),  # a gear only
        ([-1, -1], [0.0, 0.0], [1.0, 1.0]),
    ],
)
def test_any_one_of_direction_offset_or_gear_makes_it_not_the_identity(direction, offset, gear):
    m = JointMapping(direction, offset, gear)
    assert m.identity is False


@pytest.mark.parametrize(
    ("direction", "offset", "gear", "message"),
    [
        ([1, 1], [0.0], [1.0, 1.0], "one entry per joint"),
        ([1, 1], [0.0, 0.0], [1.0], "one entry per joint"),
        ([1, 1], [0.0, 0.0, 0.0], [1.0, 1.0], "one entry per joint"),
        ([1, 1], [0.0, 0.0], [1.0, 1.0, 1.0], "one entry per joint"),
        ([1, 0], [0.0, 0.0], [1.0, 1.0], r"direction must be \+1 or -1"),
        ([1, 2], [0.0, 0.0], [1.0, 1.0], r"direction must be \+1 or -1"),
        ([1, -0.5], [0.0, 0.0], [1.0, 1.0], r"direction must be \+1 or -1"),
        ([1, 1], [0.0, 0.0], [1.0, 0.0], "gear_ratio > 0"),
        ([1, 1], [0.0, 0.0], [-2.0, 1.0], "gear_ratio > 0"),
    ],
)
def test_a_malformed_mapping_is_refused(direction, offset, gear, message):
    with pytest.raises(ValueError, match=message):
        JointMapping(direction, offset, gear)


def test_the_refusals_name_all_three_keys():
    with pytest.raises(ValueError) as length:
        JointMapping([1], [0.0, 0.0], [1.0])
    assert str(length.value) == (
        "direction, zero_offset and gear_ratio need one entry per joint")
    with pytest.raises(ValueError) as value:
        JointMapping([1], [0.0], [0.0])
    assert str(value.value) == (
        "direction must be +1 or -1 and gear_ratio > 0 on every joint")


def test_of_settings_empty_lists_are_the_identity_and_given_lists_are_used():
    plain = JointMapping.of(MitCanConfig(motor_ids=[1, 2, 3], models=["AK80-9"] * 3), 3)
    assert plain.identity and plain.joints == 3
    assert plain.direction.tolist() == [1.0] * 3 and plain.zero_offset.tolist() == [0.0] * 3
    assert plain.gear_ratio.tolist() == [1.0] * 3
    given = JointMapping.of(
        MitCanConfig(motor_ids=[1, 2, 3], models=["AK80-9"] * 3, direction=D,
                     zero_offset=OFF, gear_ratio=G), 3)
    assert given.direction.tolist() == D and given.zero_offset.tolist() == OFF
    assert given.gear_ratio.tolist() == G
    # Only one key given: the others are the identity's, one per joint.
    gear_only = JointMapping.of(
        MitCanConfig(motor_ids=[1, 2], models=["AK80-9"] * 2, gear_ratio=[2.0, 3.0]), 2)
    assert gear_only.direction.tolist() == [1.0, 1.0]
    assert gear_only.zero_offset.tolist() == [0.0, 0.0]
    assert gear_only.gear_ratio.tolist() == [2.0, 3.0]


def test_to_motor_gives_each_row_in_motor_terms():
    m = mapping()
    q = np.array([1.25, 0.9, -0.6])
    qd = np.array([0.5, -1.0, 0.2])
    kp = np.array([40.0, 90.0, 810.0])
    kd = np.array([4.0, 9.0, 81.0])
    tau = np.array([2.0, -6.0, 18.0])
    out = m.to_motor(q, qd, kp, kd, tau)
    assert out.shape == (5, 3)
    np.testing.assert_allclose(out[0], [2.0, -3.0, 9.0])  # d g (q - o)
    np.testing.assert_allclose(out[1], [1.0, 3.0, -1.8])  # d g qd
    np.testing.assert_allclose(out[2], [10.0, 10.0, 10.0])  # kp / g^2
    np.testing.assert_allclose(out[3], [1.0, 1.0, 1.0])  # kd / g^2
    np.testing.assert_allclose(out[4], [1.0, 2.0, -2.0])  # d tau / g
    # The inputs are left as they were (the work is in the mapping's own buffer).
    assert q.tolist() == [1.25, 0.9, -0.6] and tau.tolist() == [2.0, -6.0, 18.0]


def test_joint_state_of_each_joints_reply():
    m = mapping()
    # q = d q_m / g + o, qd = d qd_m / g, tau = d g tau_m
    assert m.joint_state(0, 2.0, 1.0, 1.0) == pytest.approx((1.25, 0.5, 2.0))
    assert m.joint_state(1, -3.0, 3.0, 2.0) == pytest.approx((0.9, -1.0, -6.0))
    assert m.joint_state(2, 9.0, -1.8, -2.0) == pytest.approx((-0.6, 0.2, 18.0))
    assert all(isinstance(x, float) for x in m.joint_state(2, 9.0, -1.8, -2.0))


def test_to_joint_command_of_all_joints_is_to_motor_inverted():
    m = mapping()
    joint = np.array([[1.25, 0.9, -0.6], [0.5, -1.0, 0.2], [40.0, 90.0, 810.0],
                      [4.0, 9.0, 81.0], [2.0, -6.0, 18.0]])
    motor = m.to_motor(*joint).copy()
    back = np.full((5, 3), np.nan)
    m.to_joint_command(*motor, back)
    np.testing.assert_allclose(back, joint)


def test_to_joint_command_of_a_slice_writes_only_those_joints():
    m = mapping()
    back = np.full((5, 3), 7.0)
    # Joints 1 and 2 (the second bus's motors): their motor command only.
    p, v, kp_m, kd_m, t_m = (np.array(x) for x in (
        [-3.0, 9.0], [3.0, -1.8], [10.0, 10.0], [1.0, 1.0], [2.0, -2.0]))
    m.to_joint_command(p, v, kp_m, kd_m, t_m, back, slice(1, 3))
    np.testing.assert_allclose(back[:, 0], [7.0] * 5)
    np.testing.assert_allclose(back[:, 1:], [[0.9, -0.6], [-1.0, 0.2], [90.0, 810.0],
                                             [9.0, 81.0], [-6.0, 18.0]])
    # Joint 0 alone uses joint 0's factors, not the first of the slice's.
    m.to_joint_command(np.array([2.0]), np.array([1.0]), np.array([10.0]), np.array([1.0]),
                       np.array([1.0]), back, slice(0, 1))
    np.testing.assert_allclose(back[:, 0], [1.25, 0.5, 40.0, 4.0, 2.0])


def test_to_motor_state_of_all_joints_and_of_a_slice():
    m = mapping()
    q = np.array([1.25, 0.9, -0.6])
    qd = np.array([0.5, -1.0, 0.2])
    tau = np.array([2.0, -6.0, 18.0])
    q_m, qd_m, tau_m = np.zeros(3), np.zeros(3), np.zeros(3)
    m.to_motor_state(q, qd, tau, q_m, qd_m, tau_m)
    np.testing.assert_allclose(q_m, [2.0, -3.0, 9.0])
    np.testing.assert_allclose(qd_m, [1.0, 3.0, -1.8])
    np.testing.assert_allclose(tau_m, [1.0, 2.0, -2.0])
    two = [np.zeros(2) for _ in range(3)]
    m.to_motor_state(q, qd, tau, *two, joints=slice(1, 3))
    np.testing.assert_allclose(two[0], [-3.0, 9.0])
    np.testing.assert_allclose(two[1], [3.0, -1.8])
    np.testing.assert_allclose(two[2], [2.0, -2.0])
    assert q.tolist() == [1.25, 0.9, -0.6]  # the joints' state is read, not changed


def test_to_joint_position_of_all_joints_and_of_a_slice():
    m = mapping()
    np.testing.assert_allclose(m.to_joint_position(np.array([2.0, -3.0, 9.0])),
                               [1.25, 0.9, -0.6])
    np.testing.assert_allclose(m.to_joint_position(np.array([9.0]), slice(2, 3)), [-0.6])
    np.testing.assert_allclose(m.to_joint_position(np.array([2.0, -3.0]), slice(0, 2)),
                               [1.25, 0.9])
