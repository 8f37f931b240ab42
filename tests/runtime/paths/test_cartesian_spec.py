"""A Cartesian trial's ``tool_error_mm`` against a geometry computed here, not by malc.

``malc run`` plays one trial of the iiwa's tool circle; the trial file is read with the mcap
library, and the tool's positions are computed in this test by PyBullet's forward kinematics of
the arm's URDF: where the measured joint positions put the tool, and where the desired joint
positions do (which must lie on the configured circle). The largest distance between the two, in
millimetres, is what the summary must report.
"""

from __future__ import annotations

import math
import subprocess
import sys
from importlib import resources
from pathlib import Path

import numpy as np
import orjson
import pybullet
import pybullet_data
import pytest
from mcap.reader import make_reader

TOOL = "lbr_iiwa_link_7"
RADIUS = 0.15


def trial_messages(path: Path) -> dict[str, list[dict]]:
    with open(path, "rb") as stream:
        out: dict[str, list[dict]] = {}
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append(orjson.loads(message.data))
    return out


class Kinematics:
    """The iiwa's URDF in a PyBullet client of this test: the tool link's world position."""

    def __init__(self) -> None:
        self.client = pybullet.connect(pybullet.DIRECT)
        urdf = Path(pybullet_data.getDataPath()) / "kuka_iiwa" / "model.urdf"
        self.body = pybullet.loadURDF(str(urdf), useFixedBase=True, physicsClientId=self.client)
        self.index = {}
        for j in range(pybullet.getNumJoints(self.body, physicsClientId=self.client)):
            info = pybullet.getJointInfo(self.body, j, physicsClientId=self.client)
            self.index[info[1].decode()] = j
            if info[12].decode() == TOOL:
                self.tool = j

    def tool_position(self, names: list[str], q: list[float]) -> np.ndarray:
        for name, value in zip(names, q, strict=True):
            pybullet.resetJointState(self.body, self.index[name], value,
                                     physicsClientId=self.client)
        state = pybullet.getLinkState(self.body, self.tool, computeForwardKinematics=True,
                                      physicsClientId=self.client)
        return np.array(state[4])

    def close(self) -> None:
        pybullet.disconnect(self.client)


def test_a_cartesian_trials_tool_error_is_the_tools_distance_from_its_path_in_mm(tmp_path):
    packaged = resources.files("runtime.config") / "packaged" / "iiwa-circle.toml"
    config = tmp_path / "circle.toml"
    # Half the packaged duration: the same circle, faster, half the ticks to compute.
    config.write_text(packaged.read_text(encoding="utf-8").replace(
        "duration = 4.0", "duration = 2.0"), encoding="utf-8")
    logs = tmp_path / "logs"
    done = subprocess.run(
        [sys.executable, "-m", "runtime", "run", str(config), "--fast", "--no-status",
         "--trials", "1", "--json", "--logs", str(logs)],
        capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    summary = orjson.loads(done.stdout.splitlines()[0])
    (trial,) = logs.glob("*/trial-0000.mcap")
    messages = trial_messages(trial)
    assert messages["/malc/trial"][0]["tool_error_mm"] == summary["tool_error_mm"]

    kinematics = Kinematics()
    try:
        desired = np.array([kinematics.tool_position(
            [f"lbr_iiwa_joint_{k}" for k in range(1, 8)], m["q"])
            for m in sorted(messages["/malc/desired"], key=lambda m: m["tick"])])
        measured = np.array([kinematics.tool_position(
            [j["name"] for j in m["joints"]], [j["position"] for j in m["joints"]])
            for m in messages["/joint_states"]])
    finally:
        kinematics.close()
    assert len(measured) == len(desired) == summary["ticks"] == 2001

    # The desired tool path is the configured circle: radius 0.15 m, in the horizontal plane,
    # half way round at half time (the timing law is symmetric), back at its start at the end.
    centre = (desired[0] + desired[1000]) / 2
    assert math.dist(desired[0], desired[1000]) == pytest.approx(2 * RADIUS, abs=2e-4)
    assert np.abs(np.linalg.norm(desired - centre, axis=1) - RADIUS).max() < 2e-4
    assert np.abs(desired[:, 2] - desired[0, 2]).max() < 2e-4
    assert math.dist(desired[-1], desired[0]) < 1e-4

    expected_mm = float(np.linalg.norm(measured - desired, axis=1).max() * 1000.0)
    assert expected_mm > 1.0  # a first trial: an error worth measuring
    assert summary["tool_error_mm"] == pytest.approx(expected_mm, rel=1e-6, abs=1e-3)
