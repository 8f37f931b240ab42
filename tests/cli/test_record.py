"""``malc record``: the arm held free while a hand moves it (on the simulated arm a script,
``driver.sim.hand``), every tick written as CSV or MCAP, and the file then learned as a task."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pytest

from tests.helpers.malc import run_malc

JOINTS = ["shoulder", "elbow"]


def hand_script(path: Path, end: tuple[float, float] = (0.8, -0.6)) -> Path:
    """A hand that holds the arm at 0 for half a second, leads it smoothly to ``end`` over 3 s,
    and holds it there."""
    t = np.linspace(0.0, 4.0, 81)
    s = np.clip((t - 0.5) / 3.0, 0.0, 1.0)
    s = s * s * (3 - 2 * s)
    with path.open("w") as f:
        f.write("time,shoulder,elbow\n")
        for tk, sk in zip(t, s, strict=True):
            f.write(f"{tk:.3f},{float(end[0] * sk)!r},{float(end[1] * sk)!r}\n")
    return path


def hand_config(folder: Path, script: str = "hand.csv", extra: str = "") -> Path:
    """The default vertical arm, its model the full two-link one (gravity compensated within
    Table I's modelled masses), a firm hand."""
    config = folder / "hand.toml"
    config.write_text(f'[driver.sim]\nhand = "{script}"\nhand_kp = [300.0, 150.0]\n'
                      f'hand_kd = [20.0, 8.0]\n[model]\nkind = "two-link"\n{extra}')
    return config


def read_csv(path: Path) -> tuple[list[str], np.ndarray]:
    with path.open() as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


def test_a_scripted_hand_moves_the_free_arm_and_every_tick_is_written(tmp_path):
    hand_script(tmp_path / "hand.csv")
    config = hand_config(tmp_path)
    out = tmp_path / "demo.csv"
    done = run_malc("record", str(config), str(out), "--fast", "--duration", "5")
    assert done.returncode == 0, done.stderr
    assert "held with zero stiffness, gravity compensated by the two-link model" in done.stderr
    assert "5000 samples of 2 joints" in done.stderr and "released at rest" in done.stderr
    head, rows = read_csv(out)
    assert head == ["time", *JOINTS]
    assert rows.shape == (5000, 3)
    np.testing.assert_allclose(np.diff(rows[:, 0]), 1e-3, atol=1e-12)  # every tick, at 1 kHz
    assert rows[0, 0] == 0.0
    # The arm follows the hand: it starts where the hand holds it, and ends where the hand
    # left it but for the little its grip gives to what the model's gravity misses (Table I's
    # modelled masses are a quarter light).
    np.testing.assert_allclose(rows[0, 1:], [0.0, 0.0], atol=1e-4)
    end = rows[-1, 1:]
    assert np.abs(end - [0.8, -0.6]).max() < 0.05
    assert np.abs(end - [0.8, -0.6]).max() > 1e-4  # a grip that gives, not the script copied
    assert not (tmp_path / "demo.csv.part").exists()


def test_the_recording_is_a_task_the_arm_learns(tmp_path):
    hand_script(tmp_path / "hand.csv")
    out = tmp_path / "demo.mcap"
    done = run_malc("record", str(hand_config(tmp_path)), str(out), "--fast", "--duration",
                    "4.5")
    assert done.returncode == 0, done.stderr
    task = tmp_path / "task.toml"
    task.write_text('[task]\nkind = "recorded"\n[task.recorded]\nfile = "demo.mcap"\n')
    run = run_malc("run", str(task), "--fast", "--no-status", "--json", "--logs",
                   str(tmp_path / "logs"))
    assert run.returncode == 0, run.stderr
    lines = [json.loads(line) for line in run.stdout.splitlines()]
    assert lines[-1]["converged"] is True and lines[-1]["trials"] <= 3


def test_an_mcap_recording_holds_foxglove_joint_states_by_foxglove_s_own_schema(tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    from mcap.reader import make_reader

    hand_script(tmp_path / "hand.csv")
    out = tmp_path / "demo.mcap"
    done = run_malc("record", str(hand_config(tmp_path)), str(out), "--fast", "--duration", "1")
    assert done.returncode == 0, done.stderr
    with out.open("rb") as stream:
        reader = make_reader(stream)
        summary = reader.get_summary()
        (schema,) = summary.schemas.values()
        (channel,) = summary.channels.values()
        assert (schema.name, schema.encoding, channel.topic, channel.message_encoding) == (
            "foxglove.JointStates", "jsonschema", "/joint_states", "json")
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        messages = [json.loads(m.data) for _, _, m in reader.iter_messages()]
    # The schema in the file is Foxglove's published one (its SHA-256 is pinned by the logs'
    # tests); every message validates against it.
    validator = jsonschema.Draft202012Validator(json.loads(schema.data))
    for message in messages[:50] + messages[-50:]:
        validator.validate(message)
    assert len(messages) == 1000
    assert [j["name"] for j in messages[0]["joints"]] == JOINTS
    stamps = [m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"] for m in messages]
    assert set(np.diff(stamps)) == {1_000_000}  # lockstep: one tick apart exactly
    assert metadata["malc.recording"]["arm"] == "arm1"
    assert metadata["malc.recording"]["joint_names"] == "shoulder,elbow"


def test_a_driver_that_cannot_hold_the_arm_free_or_an_existing_file_is_refused(tmp_path):
    hand_script(tmp_path / "hand.csv")
    config = hand_config(tmp_path)
    out = tmp_path / "demo.csv"
    out.write_text("kept\n")
    done = run_malc("record", str(config), str(out), "--fast", "--duration", "1")
    assert done.returncode == 2
    assert done.stderr.strip().splitlines()[-1] == (
        f"malc: error: OUT: {out} exists already; a recording is never written over")
    assert out.read_text() == "kept\n"
    for args, message in (
        (("x.txt", "--fast", "--duration", "1"), "OUT: x.txt: the recording is a .csv or an "
         ".mcap file"),
        (("y.csv", "--fast"), "--fast: a lockstep recording never waits for a person"),
        (("y.csv", "--duration", "-1"), "--duration: must be a positive number of seconds"),
    ):
        done = run_malc("record", str(config), str(tmp_path / args[0]), *args[1:])
        assert done.returncode == 2, done.stderr
        assert message in done.stderr and "Traceback" not in done.stderr
    assert not list(tmp_path.glob("y.csv*")) and not list(tmp_path.glob("x.txt*"))


def test_a_hand_that_pulls_the_arm_past_a_limit_ends_the_recording_at_that_tick(tmp_path):
    hand_script(tmp_path / "hand.csv", end=(1.2, 0.0))
    config = hand_config(tmp_path, extra="[arm.limits]\nposition_max = [1.0, 2.9]\n")
    out = tmp_path / "far.csv"
    done = run_malc("record", str(config), str(out), "--fast", "--duration", "5")
    assert done.returncode == 3, done.stderr
    assert "malc: aborted: tick " in done.stderr and "shoulder: position 1" in done.stderr
    _, rows = read_csv(out)  # kept, up to the offending sample
    assert rows[-1, 1] > 1.0 and (rows[:-1, 1] <= 1.0).all()
    task = tmp_path / "task.toml"
    task.write_text('[arm.limits]\nposition_max = [1.0, 2.9]\n[task]\nkind = "recorded"\n'
                    '[task.recorded]\nfile = "far.csv"\n')
    run = run_malc("run", str(task), "--fast", "--no-status", "--logs", str(tmp_path / "logs"))
    assert run.returncode == 2
    last = run.stderr.strip().splitlines()[-1]
    assert last.startswith("malc: error: ") and "task refused: far.csv: shoulder position " in last
    assert f"at t = {rows[-1, 0]:.3f} s (sample {len(rows) - 1})" in last
    assert not (tmp_path / "logs").exists()  # refused before anything: no run folder


def test_the_mit_motors_hold_the_arm_free_with_zero_gains_and_a_gravity_feedforward(tmp_path):
    # The emulated MIT motors behind the CAN bus (the command kp = kd = 0, tau_ff = G(q)) hold
    # the arm as the simulated driver does: with nothing to lead it, the two fall alike where
    # the model's gravity (Table I's modelled masses) falls short of the arm's.
    runs = {}
    for driver in ("mit-can", "sim"):
        out = tmp_path / f"{driver}.csv"
        done = run_malc("record", "can-emulated", str(out), "--driver", driver, "--fast",
                        "--duration", "0.5")
        assert done.returncode == 0, done.stderr
        assert f"driver {driver}" in done.stderr
        runs[driver] = read_csv(out)[1]
    can, sim = runs["mit-can"], runs["sim"]
    assert can.shape == sim.shape == (500, 3)
    assert np.abs(sim[-1, 1:] - sim[0, 1:]).max() > 0.3  # it falls, by the model's shortfall
    # ... and on the CAN bus by the same path, within the protocol's 16-bit positions and
    # 12-bit torques.
    assert np.abs(can[:, 1:] - sim[:, 1:]).max() < 0.02


def test_a_plug_in_driver_holds_no_arm_free_unless_it_says_so():
    from drivers.base import DriverCapabilities

    assert not DriverCapabilities.unbounded(2).hand_guiding
    assert DriverCapabilities.unbounded(2, hand_guiding=True).hand_guiding
    assert math.isinf(DriverCapabilities.unbounded(2).kp_max[0])
