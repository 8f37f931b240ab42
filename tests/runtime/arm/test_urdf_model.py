"""The URDF model: PyBullet inverse dynamics agrees with runtime/paper/PAPER.md's two-link arm."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from drivers.urdf.pybullet_tools import packaged_urdf, two_link_urdf_text
from runtime.arm.models import GRAVITY, TwoLinkArm, make_model
from runtime.arm.urdf_model import UrdfArm
from runtime.config import RunConfig
from runtime.errors import BadInput, ConfigError

rng = np.random.default_rng(11)
Q, QD, QDD = (rng.uniform(-3, 3, (200, 2)) for _ in range(3))


def config(plane: str = "vertical", urdf: str = "two_link", **model: float) -> RunConfig:
    changes = {"arm.plane": plane, "model.kind": "urdf", "model.urdf": urdf}
    changes.update({f"model.{k}": v for k, v in model.items()})
    return RunConfig().replace(**changes)


def paper_arm(plane: str, m1: float, m2: float, l: float, inertia_only: bool = False):  # noqa: E741
    gravity = GRAVITY if plane == "vertical" else 0.0
    return TwoLinkArm(m1, m2, l, gravity=gravity, inertia_only=inertia_only)


@pytest.mark.parametrize("plane", ["vertical", "horizontal"])
@pytest.mark.parametrize("inertia_only", [False, True])
def test_packaged_urdf_with_modelled_parameters_matches_the_equations(plane, inertia_only):
    # Table I's modelled values (the config defaults) replace the packaged arm's true ones.
    with UrdfArm(config(plane), inertia_only=inertia_only) as model:
        tau = model.inverse_dynamics(Q, QD, QDD)
    expected = paper_arm(plane, 1.5, 1.5, 0.4, inertia_only).inverse_dynamics(Q, QD, QDD)
    np.testing.assert_allclose(tau, expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("plane", ["vertical", "horizontal"])
def test_packaged_urdf_with_true_parameters_is_the_true_arm(plane):
    with UrdfArm(config(plane, packaged_urdf().as_posix(), m1=2.0, m2=2.0, l=0.5)) as model:
        tau = model.inverse_dynamics(Q, QD, QDD)
    expected = paper_arm(plane, 2.0, 2.0, 0.5).inverse_dynamics(Q, QD, QDD)
    np.testing.assert_allclose(tau, expected, rtol=1e-10, atol=1e-10)
    assert np.abs(expected).max() > 5  # the comparison is not of near-zero numbers


def test_other_urdfs_keep_their_own_parameters(tmp_path):
    path = tmp_path / "heavy.urdf"
    path.write_text(two_link_urdf_text(3.0, 1.0, 0.6), encoding="utf-8")
    # m1, m2, l of the config are for the packaged arm only: here they are ignored.
    with UrdfArm(config("vertical", str(path), m1=1.5, m2=1.5, l=0.4)) as model:
        tau = model.inverse_dynamics(Q, QD, QDD)
    expected = paper_arm("vertical", 3.0, 1.0, 0.6).inverse_dynamics(Q, QD, QDD)
    np.testing.assert_allclose(tau, expected, rtol=1e-10, atol=1e-10)


def test_one_sample_and_a_trial_share_the_api():
    with UrdfArm(config()) as model:
        one = model.inverse_dynamics(Q[0], QD[0], QDD[0])
        many = model.inverse_dynamics(Q, QD, QDD)
    assert one.shape == (2,) and many.shape == Q.shape
    np.testing.assert_array_equal(one, many[0])


def test_make_model_builds_the_urdf_model():
    model = make_model(config("horizontal"))
    try:
        assert isinstance(model, UrdfArm)
        assert model.joints == 2
    finally:
        model.close()


def test_bad_inputs_are_one_line_errors(tmp_path):
    with pytest.raises(ConfigError, match="model.urdf: no such URDF file"):
        UrdfArm(config(urdf=str(tmp_path / "missing.urdf")))
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link", encoding="utf-8")
    with pytest.raises(ConfigError, match="model.urdf"):
        UrdfArm(config(urdf=str(broken)))
    # Built around the validation on purpose: UrdfArm's own check of the joint count.
    three = dataclasses.replace(config(), arm=dataclasses.replace(config().arm,
                                                                  joints=["a", "b", "c"]))
    with pytest.raises(ConfigError, match="movable joints"):
        UrdfArm(three)
    with UrdfArm(config()) as model, pytest.raises(BadInput, match="share a shape"):
        model.inverse_dynamics(Q, QD[:5], QDD)
    model.close()  # twice is fine
