"""``malc check --limits``: the config, the task and the first plan against the arm's limits,
without the learning map's convergence estimate."""

from __future__ import annotations

import json
import math

import pytest


def test_limits_only_checks_the_urdf_arm_against_its_urdf(malc):
    result = malc("check", "iiwa", "--limits")
    assert result.returncode == 0, result.stderr
    out = result.stdout
    assert out.startswith("iiwa: valid\n")
    assert "learning map" not in out and "spectral radius" not in out
    # the URDF's own limits, in degrees: lbr_iiwa_joint_2 is +-120 deg (2.094 rad)
    (position_max,) = [line for line in out.splitlines() if "position max" in line]
    assert "lbr_iiwa_joint_2  120.000" in position_max
    assert "the task and the first plan are within the arm's limits; nothing moved" in out


def test_limits_only_as_json_has_no_learning_map(malc):
    result = malc("check", "default", "--limits", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["valid"] is True and report["learning_map"] is None
    assert report["peak_position"] == pytest.approx([math.radians(47.7)] * 2, abs=1e-3)


def test_limits_only_refuses_what_check_refuses(malc, tmp_path):
    path = tmp_path / "arm.toml"
    path.write_text("[arm.limits]\nposition_max = [170, 170]\n")
    result = malc("check", str(path), "--limits")
    assert result.returncode == 2 and "degrees typed into radians?" in result.stderr
    assert malc("check", "paper-example-1", "--limits").returncode == 2
