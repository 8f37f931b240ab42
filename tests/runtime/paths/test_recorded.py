"""A demonstrated path as the task: CSV and MCAP files (Foxglove's joint states as malc writes them,
ROS 2's JointState in CDR as the mcap library's ROS 2 support writes it), resampled, smoothed, at
rest at both ends, and refused before anything moves with the sample that breaks a limit."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from runtime.config import load_config
from runtime.control.preflight import check_task
from runtime.errors import BadInput, ConfigError
from runtime.paths import desired_path
from runtime.paths.recorded import REST_RAD, RecordedPath, RecordingRefused, read_recording
from tests.helpers.malc import run_malc

JOINTS = ["shoulder", "elbow"]


def waypoint_path():
    return desired_path(load_config("waypoints"))


def write_csv(path: Path, t: np.ndarray, q: np.ndarray, header: list[str] | None = JOINTS,
              time_name: str = "time") -> Path:
    lines = [] if header is None else [",".join([time_name, *header])]
    lines += [",".join(repr(float(x)) for x in (tk, *row)) for tk, row in zip(t, q, strict=True)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def recorded_config(tmp_path: Path, file: str, **keys: object):
    table = "".join(f"{k} = {v!r}\n".replace("'", '"') for k, v in keys.items())
    config = tmp_path / "recorded.toml"
    config.write_text(f'[task]\nkind = "recorded"\n[task.recorded]\nfile = "{file}"\n{table}')
    return load_config(str(config))


def test_a_csv_of_a_path_becomes_that_path_smoothed_and_at_rest_at_both_ends(tmp_path):
    d = waypoint_path()
    every = 4  # the file at 250 Hz, the loop at 1 kHz
    write_csv(tmp_path / "demo.csv", d.t[::every], d.q[::every])
    config = recorded_config(tmp_path, "demo.csv", cutoff_hz=20.0)
    path = desired_path(config)
    assert isinstance(path, RecordedPath) and path.period == pytest.approx(1e-3)
    # At rest at both ends, exactly, and hardly moving next to them (the filter's tails trimmed).
    assert not path.qd[[0, -1]].any() and not path.qdd[[0, -1]].any()
    assert np.abs(path.qd[1]).max() < 1e-3 and np.abs(path.qd[-2]).max() < 1e-3
    # The same motion: aligned by the path's offset in the recording, within the smoothing's
    # rounding of the jerk-limited corners (a few hundredths of a degree at 20 Hz).
    start = round(-path.offset_s * 1000)
    assert start >= 0
    aligned = path.q[start : start + d.ticks]
    assert aligned.shape == d.q.shape
    assert math.degrees(np.abs(aligned - d.q).max()) < 0.05
    np.testing.assert_allclose(path.qd[start : start + d.ticks], d.qd, atol=0.02)
    # The velocity and acceleration are the smoothed position's: consistent, no noise on them.
    np.testing.assert_allclose(np.gradient(path.q, 1e-3, axis=0)[1:-1], path.qd[1:-1], atol=1e-3)
    assert np.abs(path.qdd).max() < 1.2 * np.abs(d.qdd).max()
    assert path.samples == len(d.t[::every]) and path.sample_rate_hz == pytest.approx(250.0)
    # What was trimmed moved less than a micro-radian: the path's first sample is within that
    # of the recording's first.
    assert np.abs(path.q[0] - d.q[0]).max() <= REST_RAD
    check_task(config, path)  # within the limits


def test_noise_is_smoothed_out_of_the_acceleration(tmp_path):
    d = waypoint_path()
    rng = np.random.default_rng(3)
    noisy = d.q + rng.normal(0.0, 2e-4, d.q.shape)  # an encoder's noise, 1 kHz
    write_csv(tmp_path / "noisy.csv", d.t, noisy)
    write_csv(tmp_path / "clean.csv", d.t, d.q)
    path = desired_path(recorded_config(tmp_path, "noisy.csv"))  # the default 5 Hz
    clean = desired_path(recorded_config(tmp_path, "clean.csv"))
    raw = np.gradient(np.gradient(noisy, 1e-3, axis=0), 1e-3, axis=0)
    assert np.abs(raw).max() > 100  # differentiated twice, the noise is hundreds of rad/s^2
    # Smoothed, what the noise leaves on the acceleration is a small fraction of the path's 8.
    # The two paths trim their rest differently (the noise moves from the first sample on):
    # compared at the same times of the recording.
    shift = round((clean.offset_s - path.offset_s) * 1000)
    assert shift >= 0
    rows = min(path.ticks - shift, clean.ticks)
    assert np.abs(path.qdd[shift : shift + rows] - clean.qdd[:rows]).max() < 0.1


def test_columns_are_found_by_name_and_a_file_without_header_is_in_joint_order(tmp_path):
    t = np.linspace(0.0, 2.0, 401)
    q = np.column_stack([0.3 * np.sin(np.pi * t / 2) ** 2, -0.2 * np.sin(np.pi * t / 2) ** 2])
    lines = ["# a comment line", "elbow,t_s,extra,shoulder"]
    lines += [f"{float(b)!r},{float(a)!r},7,{float(c)!r}"
              for a, b, c in zip(t, q[:, 1], q[:, 0], strict=True)]
    (tmp_path / "shuffled.csv").write_text("\n".join(lines))
    # The time is the first column whatever its name: here it is not, so the header is refused.
    with pytest.raises(RecordingRefused, match="no column for elbow"):
        read_recording(tmp_path / "shuffled.csv", JOINTS)
    lines[1] = "t_s,elbow,extra,shoulder"
    lines[2:] = [f"{float(a)!r},{float(b)!r},7,{float(c)!r}"
                 for a, b, c in zip(t, q[:, 1], q[:, 0], strict=True)]
    (tmp_path / "shuffled.csv").write_text("\n".join(lines))
    recording = read_recording(tmp_path / "shuffled.csv", JOINTS)
    np.testing.assert_array_equal(recording.q, q)
    write_csv(tmp_path / "bare.csv", t + 100.0, q, header=None)
    bare = read_recording(tmp_path / "bare.csv", JOINTS)
    np.testing.assert_array_equal(bare.q, q)
    assert bare.t0 == 100.0 and bare.t[0] == 0.0  # messages name the file's own times


@pytest.mark.parametrize(("text", "message"), [
    ("time,shoulder\n0,0\n1,0\n", "header has no column for elbow"),
    ("time,shoulder,elbow\n0,0,0\n0.5,0.1,nan\n1,0,0\n", "line 3: elbow is 'nan'"),
    ("time,shoulder,elbow\n0,0,0\n0.5,x,0\n", "line 3: shoulder is 'x'"),
    ("time,shoulder,elbow\n0,0,0\n0.5,0.1,0\n0.5,0.2,0\n", "sample 2 at t = 0.5 s does not come "
     "after sample 1"),
    ("0,0\n1,0\n", "no header and 2 columns"),
    ("time,shoulder,elbow\n0,0,0\n", "holds 1 sample"),
])
def test_a_file_that_is_not_a_recording_is_one_line_naming_where(tmp_path, text, message):
    (tmp_path / "bad.csv").write_text(text)
    with pytest.raises(RecordingRefused, match=message) as caught:
        read_recording(tmp_path / "bad.csv", JOINTS)
    assert "\n" not in str(caught.value)


def test_a_sample_outside_the_position_window_is_refused_by_its_time_and_joint(tmp_path):
    t = np.linspace(0.0, 2.0, 201)
    q = np.column_stack([0.5 * np.sin(np.pi * t / 2) ** 2, np.zeros_like(t)])
    q[120, 1] = 3.0  # past the elbow's 2.9 rad
    write_csv(tmp_path / "far.csv", t, q)
    with pytest.raises(RecordingRefused) as caught:
        desired_path(recorded_config(tmp_path, "far.csv"))
    assert str(caught.value) == (
        "task refused: far.csv: elbow position 3 rad at t = 1.200 s (sample 120) leaves the "
        "limit [-2.9, 2.9] rad")


def test_a_motion_too_fast_is_refused_at_its_time_in_the_recording(tmp_path):
    t = np.linspace(10.0, 12.0, 2001)  # the file's own clock starts at 10 s
    s = np.clip((t - 10.5) / 0.25, 0.0, 1.0)
    q = np.column_stack([2.4 * s * s * (3 - 2 * s), np.zeros_like(t)])  # 14 rad/s at its peak
    write_csv(tmp_path / "fast.csv", t, q)
    with pytest.raises(RecordingRefused) as caught:
        desired_path(recorded_config(tmp_path, "fast.csv", cutoff_hz=20.0))
    text = str(caught.value)
    assert text.startswith("task refused: fast.csv: shoulder velocity (smoothed) ")
    at = float(text.split(" at t = ")[1].split(" s ")[0])
    assert 10.5 < at < 10.75 and text.endswith("leaves the limit [-8, 8] rad/s")


def test_a_torque_the_path_needs_beyond_the_limit_names_its_time_in_the_file(tmp_path):
    t = np.linspace(0.0, 3.0, 3001)
    s = np.clip((t - 1.0) / 1.0, 0.0, 1.0)
    q = np.column_stack([1.5 * s * s * (3 - 2 * s), np.zeros_like(t)])
    write_csv(tmp_path / "heavy.csv", t, q)
    config = recorded_config(tmp_path, "heavy.csv").replace(**{
        "arm.limits.torque": [10.0, 18.0]})  # the vertical arm's shoulder holds 13 N m and more
    with pytest.raises(BadInput, match=r"task refused: shoulder torque .* N m at t = .* s \(t = "
                       r".* s in heavy.csv\) leaves the limit \[-10, 10\] N m"):
        check_task(config, desired_path(config))


def test_a_recording_too_sparse_for_its_cutoff_or_with_a_gap_is_refused(tmp_path):
    t = np.linspace(0.0, 4.0, 41)  # 10 Hz
    q = np.column_stack([0.3 * np.sin(np.pi * t / 4) ** 2, np.zeros_like(t)])
    write_csv(tmp_path / "sparse.csv", t, q)
    with pytest.raises(ConfigError, match=r"sampled at 10 Hz, too sparse to smooth at 5 Hz"):
        desired_path(recorded_config(tmp_path, "sparse.csv"))
    assert desired_path(recorded_config(tmp_path, "sparse.csv", cutoff_hz=2.0)).ticks > 4000
    t = np.concatenate([np.linspace(0.0, 1.0, 101), np.linspace(1.5, 3.0, 151)])
    q = np.column_stack([0.1 * t, np.zeros_like(t)])
    write_csv(tmp_path / "gap.csv", t, q)
    with pytest.raises(RecordingRefused, match=r"no sample for 0.500 s after t = 1.000 s"):
        desired_path(recorded_config(tmp_path, "gap.csv"))


def test_the_file_is_found_beside_the_config_not_in_the_working_folder(tmp_path, monkeypatch):
    d = waypoint_path()
    folder = tmp_path / "cell"
    folder.mkdir()
    write_csv(folder / "demo.csv", d.t[::10], d.q[::10])
    (folder / "task.toml").write_text('[task]\nkind = "recorded"\n[task.recorded]\n'
                                      'file = "demo.csv"\n')
    monkeypatch.chdir(tmp_path)
    config = load_config("cell/task.toml")
    assert config.task.recorded.file == str(folder / "demo.csv")  # absolute, as run.json keeps it
    assert desired_path(config).ticks > d.ticks
    (folder / "demo.csv").unlink()
    with pytest.raises(ConfigError, match=r"task\.recorded\.file: no such file: demo\.csv "
                       r"\(relative to the config file's folder, .*cell\)"):
        load_config("cell/task.toml")


def test_a_malc_trial_file_is_a_recording_of_its_measured_joint_states(tmp_path):
    logs = tmp_path / "logs"
    done = run_malc("run", "waypoints", "--fast", "--no-status", "--trials", "1", "--logs",
                    str(logs))
    assert done.returncode == 0, done.stderr
    from runtime.logs import read_trial

    (trial,) = list(logs.glob("*/trial-0000.mcap"))
    record = read_trial(trial).record
    recording = read_recording(trial, JOINTS)
    np.testing.assert_array_equal(recording.q, record.q)  # the measured positions, bit for bit
    stamps = (record.actual_ns - record.actual_ns[0]) / 1e9
    np.testing.assert_allclose(recording.t, stamps, atol=1e-12)  # at the ticks' own times
    path = desired_path(recorded_config(tmp_path, str(trial), cutoff_hz=20.0))
    start = round(-path.offset_s * 1000)
    assert math.degrees(np.abs(path.q[start : start + record.ticks_done] - record.q).max()) < 0.1


def test_ros2_joint_states_in_cdr_are_read_by_name(tmp_path):
    from mcap_ros2.writer import Writer as Ros2Writer

    schema_text = "std_msgs/Header header\nstring[] name\nfloat64[] position\n" \
        "float64[] velocity\nfloat64[] effort\n" \
        "================================================================================\n" \
        "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n" \
        "================================================================================\n" \
        "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    t = np.arange(0.0, 2.0, 0.002)
    q = np.column_stack([0.4 * np.sin(np.pi * t / 2) ** 2, -0.3 * np.sin(np.pi * t / 2) ** 2])
    start_ns = 1_700_000_000_123_456_789
    with (tmp_path / "ros.mcap").open("wb") as stream:
        writer = Ros2Writer(stream)
        schema = writer.register_msgdef("sensor_msgs/msg/JointState", schema_text)
        for k, (tk, row) in enumerate(zip(t, q, strict=True)):
            ns = start_ns + round(tk * 1e9)
            message = {
                "header": {"stamp": {"sec": ns // 10**9, "nanosec": ns % 10**9},
                           "frame_id": ""},
                "name": ["elbow", "wrist", "shoulder"],  # another order, and a joint not ours
                "position": [float(row[1]), 9.0, float(row[0])], "velocity": [], "effort": [],
            }
            writer.write_message("/arm/joint_states", schema, message, log_time=ns + 5_000_000,
                                 publish_time=ns, sequence=k)
        writer.finish()
    recording = read_recording(tmp_path / "ros.mcap", JOINTS, "/arm/joint_states")
    np.testing.assert_array_equal(recording.q, q)
    np.testing.assert_allclose(recording.t, t, atol=1e-9)  # the stamps, not the log times
    with pytest.raises(RecordingRefused, match="has no messages on /joint_states"):
        read_recording(tmp_path / "ros.mcap", JOINTS)


def test_malc_check_says_where_the_recording_came_from(tmp_path):
    d = waypoint_path()
    # There and back twice: over 4000 ticks of 2 joints, so the check's learning map is built on
    # the motion's first second only (a test, not a soak).
    t = np.concatenate([d.t, d.t[1:] + d.t[-1]])[::2]
    q = np.concatenate([d.q, d.q[1:]])[::2]
    write_csv(tmp_path / "demo.csv", t, q)
    (tmp_path / "task.toml").write_text('[task]\nkind = "recorded"\n[task.recorded]\n'
                                        'file = "demo.csv"\n')
    done = run_malc("check", str(tmp_path / "task.toml"), "--json")
    assert done.returncode == 0, done.stderr
    import json

    report = json.loads(done.stdout)
    assert report["task"] == "recorded"
    assert report["recording"]["file"] == "demo.csv"
    assert report["recording"]["samples"] == len(t)
    assert report["recording"]["sample_rate_hz"] == pytest.approx(500.0)
    assert 0 < report["recording"]["largest_change_deg"] < 1.0


def worst_errors(stdout: str) -> list[float]:
    import json

    return [math.degrees(max(line["max_error"])) for line in map(json.loads, stdout.splitlines())
            if "max_error" in line]


def test_a_recorded_path_is_learned_like_the_same_path_given_as_waypoints(tmp_path):
    """The packaged waypoint task, and the same motion recorded: as a CSV of its path at 250 Hz,
    and as the MCAP file of a trial of that run (the measured joint states). The cut-off is
    above the jerk-limited path's own content (30 Hz), as for any machine's motion. Each is
    learned as the waypoints are: the same trial errors within 10 % while the learning is above
    the floor the settle leaves (trials 0 and 1; below 0.1 degree the start state's spread
    within reset.settle_deg decides), and the tolerance at the same trial."""
    logs = tmp_path / "logs"
    args = ("--fast", "--no-status", "--forever", "--trials", "4", "--json")
    waypoints = run_malc("run", "waypoints", *args, "--logs", str(logs / "wp"))
    assert waypoints.returncode == 0, waypoints.stderr
    d = waypoint_path()
    write_csv(tmp_path / "wp.csv", d.t[::4], d.q[::4])
    (trial,) = list((logs / "wp").glob("*/trial-0003.mcap"))
    reference = worst_errors(waypoints.stdout)
    for name, file in (("csv", tmp_path / "wp.csv"), ("mcap", trial)):
        config = tmp_path / f"{name}.toml"
        config.write_text(f'[task]\nkind = "recorded"\n[task.recorded]\nfile = "{file}"\n'
                          "cutoff_hz = 30.0\n")
        done = run_malc("run", str(config), *args, "--logs", str(logs / name))
        assert done.returncode == 0, done.stderr
        errors = worst_errors(done.stdout)
        for k in (0, 1):
            assert errors[k] == pytest.approx(reference[k], rel=0.10), (name, k, errors,
                                                                        reference)
        assert [e < 1.0 for e in errors] == [e < 1.0 for e in reference]  # tolerance 1 deg
