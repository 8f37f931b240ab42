"""A third-party driver package, installed through its entry point, runs ``malc run`` end to end.

``tests/drivers/plugin_driver`` is a package of its own (its own ``pyproject.toml``, a
``malc.drivers`` entry point, its own ``[driver.example_rotors]`` table). The fixture installs it
with pip into a folder of its own (not into malc's environment) and the runs put that folder on
``PYTHONPATH``, which is how Python finds an installed distribution's entry points.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers.malc import ROOT, run_malc

PLUGIN = ROOT / "tests" / "drivers" / "plugin_driver"


@pytest.fixture(scope="module")
def plugin_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    target = tmp_path_factory.mktemp("site")
    done = subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
         str(PLUGIN)],
        capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr
    return target


def run(plugin_path: Path, tmp_path: Path, toml: str, *args: str) -> subprocess.CompletedProcess:
    path = tmp_path / "rotors.toml"
    path.write_text(toml)
    env = {"PYTHONPATH": os.pathsep.join([str(plugin_path), str(ROOT)])}
    return run_malc("run", str(path), "--fast", "--no-status", "--json",
                    "--logs", str(tmp_path / "logs"), *args, env=env)


ROTORS = """
[arm]
plane = "horizontal"

[driver]
name = "example-rotors"

[driver.example_rotors]
inertia = [0.45, 0.08]
friction = 0.01

[learning]
# Soft motors, so the learned reference has work to do.
kp = [20.0, 8.0]
kd = [1.0, 0.4]
"""


def test_the_plugin_driver_runs_malc_run_end_to_end_with_its_own_table(plugin_path, tmp_path):
    done = run(plugin_path, tmp_path, ROTORS, "--trials", "3")
    assert done.returncode in (0, 1), done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    final = lines[-1]
    assert final["trials"] == 3, final
    trials = [line for line in lines if "trial" in line]
    assert [t["trial"] for t in trials] == [0, 1, 2]
    assert all(t["ticks"] == 1001 and not t["aborted"] for t in trials), trials
    # The rotors moved along the path: a tracking error of a few degrees, not zero, not wild.
    assert all(0.0 < max(t["max_error"]) < 0.5 for t in trials), trials
    (run_dir,) = (tmp_path / "logs").iterdir()
    assert len(list(run_dir.glob("trial-*.mcap"))) == 3
    logged = json.loads((run_dir / "run.json").read_text())["config"]["driver"]
    assert logged["name"] == "example-rotors"
    assert logged["example_rotors"]["inertia"] == [0.45, 0.08]
    assert logged["example_rotors"]["friction"] == 0.01


def test_the_plugin_tables_keys_are_checked_by_the_plugins_settings_type(plugin_path, tmp_path):
    table = ROTORS.replace("friction = 0.01", "substeps = 0")
    done = run(plugin_path, tmp_path, table)
    assert done.returncode == 2 and done.stdout == ""
    assert "driver.example_rotors.substeps: must be >= 1, got 0" in done.stderr
    unknown = run(plugin_path, tmp_path, ROTORS.replace("friction = 0.01", "mass = 1.0"))
    assert unknown.returncode == 2
    assert "driver.example_rotors.mass: unknown key" in unknown.stderr


def test_gains_beyond_what_the_plugin_carries_are_refused_before_anything_moves(
    plugin_path, tmp_path
):
    done = run(plugin_path, tmp_path, ROTORS.replace("friction = 0.01", "kd_max = 20.0"))
    assert done.returncode == 2 and done.stdout == ""
    assert ("reset.kd[0]: 30 exceeds the range of example rotor motor (0..20); "
            "the motor takes no more") in done.stderr
    assert not (tmp_path / "logs").exists()


def test_an_unselected_drivers_table_is_not_validated(plugin_path, tmp_path):
    other = ROTORS.replace('name = "example-rotors"', 'name = "sim"').replace(
        "friction = 0.01", "not_a_key = 1")
    done = run(plugin_path, tmp_path, other, "--trials", "1")
    assert done.returncode in (0, 1), done.stderr
    assert json.loads(done.stdout.splitlines()[-1])["trials"] == 1
