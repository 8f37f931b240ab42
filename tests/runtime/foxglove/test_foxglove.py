"""Foxglove: channels checked against Foxglove's own definitions, the arm in the file, the live
view over a real WebSocket client, the replay, the layout and the bench probe."""

from __future__ import annotations

import base64
import hashlib
import re
import signal
import socket
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import orjson
import pytest
from jsonschema import Draft202012Validator
from mcap.reader import make_reader

from runtime.arm.robot import load_robot, quaternion_product, rotate
from runtime.config import load_config
from runtime.foxglove.client import SUBPROTOCOL, FoxgloveClient
from runtime.logs import RunLogger
from runtime.logs import channels as ch
from runtime.logs.reader import read_trial
from tests.helpers.malc import ROOT

JOINTS = ["shoulder", "elbow"]


def foxglove_validator(schema_name: str) -> Draft202012Validator:
    """A validator for Foxglove's own published schema (the shipped file, whose bytes must be
    the published ones: SHA-256 from @foxglove/schemas 2.1.0, see runtime.logs.channels)."""
    data = ch.schema_text(schema_name)
    assert hashlib.sha256(data).hexdigest() == ch.FOXGLOVE_SCHEMAS[schema_name], schema_name
    document = orjson.loads(data)
    Draft202012Validator.check_schema(document)
    return Draft202012Validator(document)


def as_sdk_message(schema_name: str, message: dict) -> object:
    """The message built as foxglove-sdk's own message type (keyword arguments are the SDK's
    field names; a field it does not have, or of the wrong type, raises)."""
    from foxglove.messages import (
        FrameTransform,
        FrameTransforms,
        JointState,
        JointStates,
        Quaternion,
        Timestamp,
        Vector3,
    )

    def stamp(t: dict) -> Timestamp:
        return Timestamp(sec=t["sec"], nsec=t["nsec"])

    if schema_name == "foxglove.JointStates":
        return JointStates(timestamp=stamp(message["timestamp"]),
                           joints=[JointState(**j) for j in message["joints"]])
    if schema_name == "foxglove.FrameTransforms":
        return FrameTransforms(transforms=[FrameTransform(
            timestamp=stamp(t["timestamp"]), parent_frame_id=t["parent_frame_id"],
            child_frame_id=t["child_frame_id"], translation=Vector3(**t["translation"]),
            rotation=Quaternion(**t["rotation"])) for t in message["transforms"]])
    raise AssertionError(f"no SDK type for {schema_name}")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def malc(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "runtime", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)


def connect(url: str, proc: subprocess.Popen, timeout: float = 60.0) -> FoxgloveClient:
    """A client on ``url`` once the server listens (the process imports for a few seconds)."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            return FoxgloveClient(url, timeout=5.0)
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def logged_trial(tmp_path: Path, *, nan_tick: int | None = None) -> Path:
    """A trial file written by the RunLogger for the default arm (rows as the loop fills them)."""
    from tests.helpers.log_records import fill_rows, make_path, summary_of

    with RunLogger(tmp_path, "run", load_config(), JOINTS) as logger:
        plan, desired = make_path(ticks=301)
        record = logger.begin_trial(0, plan, desired, {"law": "mac"})
        fill_rows(record, 0, plan.ticks)
        if nan_tick is not None:
            record.q[nan_tick, 1] = np.nan
            record.tau[nan_tick, 0] = np.inf
        return logger.end_trial(record, summary_of(record, 0))


# -- the file -----------------------------------------------------------------------------------


def test_foxglove_channels_in_a_trial_file_are_valid_against_foxglove_own_definitions(tmp_path):
    path = logged_trial(tmp_path, nan_tick=7)
    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            if not schema.name.startswith("foxglove."):
                continue
            assert schema.encoding == "jsonschema"
            assert schema.data == ch.schema_text(schema.name), "Foxglove's file, as shipped"
            decoded = orjson.loads(message.data)
            foxglove_validator(schema.name).validate(decoded)
            assert as_sdk_message(schema.name, decoded).encode()
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts == {ch.JOINT_STATES: 301, ch.TF: 31}


def test_a_non_finite_sample_leaves_its_value_out_and_reads_back_as_nan(tmp_path):
    path = logged_trial(tmp_path, nan_tick=7)
    with open(path, "rb") as f:
        states = [orjson.loads(m.data) for _, _, m in
                  make_reader(f).iter_messages(topics=[ch.JOINT_STATES])]
    shoulder, elbow = states[7]["joints"]
    assert "position" not in elbow and "effort" not in shoulder
    assert {"position", "velocity", "effort"} <= set(states[8]["joints"][1])
    record = read_trial(path).record
    assert np.isnan(record.q[7, 1]) and np.isnan(record.tau[7, 0])
    assert np.isfinite(record.q[7, 0]) and np.isfinite(record.q[8]).all()


def test_ros_style_parallel_arrays_fail_foxglove_joint_states():
    """The layout malc wrote before (issue 13) is what Foxglove's schema rejects."""
    validator = foxglove_validator("foxglove.JointStates")
    ros_style = {"timestamp": {"sec": 1, "nsec": 2}, "name": JOINTS, "position": [0.1, 0.2],
                 "velocity": [0.0, 0.0], "effort": [1.0, 2.0]}
    assert not validator.is_valid(ros_style)
    assert not validator.is_valid({"timestamp": {"sec": 1, "nsec": 2},
                                   "joints": [{"name": "shoulder", "position": None}]})
    with pytest.raises(TypeError):
        as_sdk_message("foxglove.JointStates", {**ros_style, "joints": [{"name": "a", "q": 1.0}]})


def test_files_written_with_parallel_arrays_still_read_back(tmp_path):
    """Runs logged before the change replay and verify as before."""
    from mcap.writer import Writer

    path = logged_trial(tmp_path)
    old = tmp_path / "run" / "trial-0001.mcap"
    with open(path, "rb") as f, open(old, "wb") as out:
        reader = make_reader(f)
        summary = reader.get_summary()
        writer = Writer(out)
        writer.start()
        ids = {}
        for cid, c in summary.channels.items():
            s = summary.schemas[c.schema_id]
            ids[cid] = writer.register_channel(c.topic, c.message_encoding, writer.register_schema(
                s.name, s.encoding, s.data))
        for m in reader.iter_metadata():
            writer.add_metadata(m.name, m.metadata)
        for _, channel, message in reader.iter_messages():
            data = message.data
            if channel.topic == ch.JOINT_STATES:
                new = orjson.loads(data)
                data = orjson.dumps({"timestamp": new["timestamp"],
                                     **{key: [j[key] for j in new["joints"]]
                                        for key in ("name", "position", "velocity", "effort")}})
            writer.add_message(ids[channel.id], message.log_time, data, message.publish_time,
                               message.sequence)
        writer.finish()
    a, b = read_trial(path).record, read_trial(old).record
    for name in ("q", "qd", "tau"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


def test_trial_file_carries_the_urdf_and_the_links_transforms(tmp_path):
    path = logged_trial(tmp_path)
    with open(path, "rb") as f:
        reader = make_reader(f)
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        messages = {}
        for _, channel, message in reader.iter_messages(topics=[ch.ROBOT_DESCRIPTION, ch.TF]):
            messages.setdefault(channel.topic, []).append((message.log_time,
                                                           orjson.loads(message.data)))
    (log_time, description), = messages[ch.ROBOT_DESCRIPTION]
    robot = ET.fromstring(description["data"])
    assert robot.tag == "robot" and {j.get("name") for j in robot.iter("joint")} >= set(JOINTS)
    first_tf_time, first_tf = messages[ch.TF][0]
    assert log_time == first_tf_time, "the URDF is there from the file's first tick"
    frames = {(t["parent_frame_id"], t["child_frame_id"]) for t in first_tf["transforms"]}
    assert frames == {("world", "base"), ("base", "link1"), ("link1", "link2"),
                      ("link2", "tip")}, "static ones once, then the joints"
    later = {(t["parent_frame_id"], t["child_frame_id"]) for t in messages[ch.TF][1][1]
             ["transforms"]}
    assert later == {("base", "link1"), ("link1", "link2")}
    assert metadata[ch.METADATA_ROBOT]["root_link"] == "base"


@pytest.mark.parametrize(("mesh_mib", "carried"), [(10, True), (14, False)])
def test_a_urdf_is_carried_only_while_the_reader_can_read_its_chunk(tmp_path, capfd, mesh_mib,
                                                                      carried):
    """Embedded meshes make the URDF message large; a chunk larger than the reader's bound would
    make the trial unreadable, so such a URDF is left out (one line) and the trial reads back."""
    from tests.helpers.log_records import fill_rows, make_path, summary_of

    urdf = (ROOT / "drivers" / "sim" / "urdf" / "two_link.urdf").read_text()
    urdf = urdf.replace('<link name="link1">', '<link name="link1"><visual><geometry>'
                        '<mesh filename="link1.stl"/></geometry></visual>', 1)
    (tmp_path / "arm.urdf").write_text(urdf)
    # Random bytes: zstd cannot shrink them, and base64 makes them 4/3 as large.
    (tmp_path / "link1.stl").write_bytes(np.random.default_rng(0).bytes(mesh_mib << 20))
    config = load_config().replace(**{"driver.sim.urdf": str(tmp_path / "arm.urdf")})
    with RunLogger(tmp_path / "logs", "run", config, JOINTS) as logger:
        plan, desired = make_path(ticks=301)
        record = logger.begin_trial(0, plan, desired, {"law": "mac"})
        fill_rows(record, 0, plan.ticks)
        path = logger.end_trial(record, summary_of(record, 0))
    stderr = capfd.readouterr().err
    with open(path, "rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
        descriptions = [orjson.loads(m.data)["data"] for _, _, m in
                        reader.iter_messages(topics=[ch.ROBOT_DESCRIPTION])]
    assert read_trial(path).record.ticks_done == 301
    if carried:
        assert stderr == ""
        (description,) = descriptions
        assert len(description) > mesh_mib << 20 and "data:model/stl;base64," in description
    else:
        assert descriptions == [] and not topics & set(ch.ROBOT_CHANNELS)
        assert stderr.count("\n") == 1 and "carry no URDF" in stderr, stderr
        assert f"over the {ch.MAX_ROBOT_DESCRIPTION_BYTES / 2**20:g} MiB" in stderr


PYBULLET_ARMS = [("two_link", None, "vertical"), ("kuka_iiwa/model.urdf", 7, "horizontal"),
                 ("franka_panda/panda.urdf", 9, "vertical"),
                 ("franka_panda/panda.urdf", "locked", "vertical")]


@pytest.mark.parametrize(("name", "joints", "plane"), PYBULLET_ARMS)
def test_link_transforms_match_pybullet_forward_kinematics(name, joints, plane):
    """The /tf chain gives every link the pose PyBullet computes (the sim driver's arm), and
    the movable joints come in PyBullet's order."""
    import pybullet as pb
    import pybullet_data

    from drivers.urdf.pybullet_tools import base_orientation, packaged_urdf

    urdf = packaged_urdf() if name == "two_link" else Path(pybullet_data.getDataPath()) / name
    client = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(str(urdf), basePosition=(0, 0, 0),
                           baseOrientation=base_orientation(plane), useFixedBase=True,
                           physicsClientId=client)
        info = [pb.getJointInfo(body, j, physicsClientId=client)
                for j in range(pb.getNumJoints(body, physicsClientId=client))]
        movable = [i[0] for i in info if i[2] != pb.JOINT_FIXED]
        names = [info[j][1].decode() for j in movable]
        rng = np.random.default_rng(1)
        q = rng.uniform(-1.0, 1.0, len(movable))
        if "panda" in name:
            q[-2:] = [0.01, 0.03]  # the fingers are prismatic, 0 to 0.04 m
        if joints == "locked":
            # The arm's seven joints; the fingers locked (arm.locked), drawn where they are held.
            model = load_robot(urdf, names[:7], plane, dict(zip(names[7:], q[7:], strict=True)))
            assert model.joint_names == names[:7]
        else:
            model = load_robot(urdf, joints or len(movable), plane)
            assert model.joint_names == names
        for j, angle in zip(movable, q, strict=True):
            pb.resetJointState(body, j, angle, physicsClientId=client)
        played = q[:len(model.joint_names)]
        transforms = model.static_transforms(0) + model.joint_transforms(played[None], [0])[0]
        by_child = {t["child_frame_id"]: t for t in transforms}
        poses = {model.world_frame: (np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))}

        def pose(frame: str) -> tuple[np.ndarray, np.ndarray]:
            if frame not in poses:
                t = by_child[frame]
                p, r = pose(t["parent_frame_id"])
                xyz = np.array([t["translation"][k] for k in "xyz"])
                quat = np.array([t["rotation"][k] for k in "xyzw"])
                poses[frame] = (p + rotate(r, xyz), quaternion_product(r, quat))
            return poses[frame]

        for j, joint in enumerate(info):
            state = pb.getLinkState(body, j, computeForwardKinematics=True,
                                    physicsClientId=client)
            p, r = pose(joint[12].decode())
            assert np.allclose(p, state[4], atol=1e-6), joint[12]
            assert min(np.abs(r - state[5]).max(), np.abs(r + state[5]).max()) < 1e-6
    finally:
        pb.disconnect(client)


@pytest.mark.parametrize("name", ["kuka_iiwa/model.urdf", "franka_panda/panda.urdf"])
def test_meshes_are_embedded_as_data_urls_foxglove_can_load(name):
    """Every mesh of the display URDF is the file PyBullet loads, as a data: URL with the
    media type Foxglove's model loader reads; links with visuals keep no collision geometry."""
    import pybullet_data

    urdf = Path(pybullet_data.getDataPath()) / name
    original = ET.parse(urdf).getroot()
    joints = sum(j.get("type") != "fixed" for j in original.iter("joint"))
    model = load_robot(urdf, joints, "horizontal")
    assert model.missing_meshes == []
    display = ET.fromstring(model.display_urdf)
    expected = {}
    for link in original.iter("link"):
        for visual in link.iter("visual"):
            for mesh in visual.iter("mesh"):
                filename = mesh.get("filename").removeprefix("package://")
                expected.setdefault(link.get("name"), []).append(urdf.parent / filename)
    seen = {}
    for link in display.iter("link"):
        if link.findall("visual"):
            assert not link.findall("collision"), link.get("name")
        for mesh in link.iter("mesh"):
            match = re.fullmatch(r"data:([\w/.+-]+);base64,(.+)", mesh.get("filename"), re.S)
            assert match, mesh.get("filename")[:60]
            media_type, data = match.groups()
            seen.setdefault(link.get("name"), []).append((media_type, base64.b64decode(data)))
    assert seen.keys() == expected.keys()
    for link, files in expected.items():
        assert [(m, d) for m, d in seen[link]] == [
            ({".obj": "model/obj", ".stl": "model/stl"}[f.suffix], f.read_bytes()) for f in files]
    assert model.embedded_meshes == sum(len(v) for v in expected.values())


# -- live view ----------------------------------------------------------------------------------


def test_live_run_streams_joint_states_in_foxglove_layout_to_a_websocket_client(tmp_path):
    port = free_port()
    proc = malc("run", "--fast", "--forever", "--trials", "500", "--logs", str(tmp_path),
                f"--foxglove={port}", "--json")
    try:
        with connect(f"ws://127.0.0.1:{port}", proc) as client:
            assert client.subprotocol == SUBPROTOCOL
            advertised = client.wait_for_topics(ch.SCHEMA_NAMES)
            for topic, schema_name in ch.SCHEMA_NAMES.items():
                assert advertised[topic]["schemaName"] == schema_name
                assert advertised[topic]["encoding"] == "json"
                assert advertised[topic]["schema"].encode() == ch.schema_text(schema_name)
            client.subscribe([ch.JOINT_STATES, ch.ROBOT_DESCRIPTION, ch.TF, ch.TRIAL])
            validator = foxglove_validator("foxglove.JointStates")
            got: dict[str, list] = {}
            for topic, log_time, data in client.messages(timeout=30.0):
                got.setdefault(topic, []).append((log_time, orjson.loads(data)))
                if len(got.get(ch.JOINT_STATES, [])) >= 20 and len(got.get(ch.TRIAL, [])) >= 2:
                    break
            asset = client.fetch_asset("package://malc/robot.urdf")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err.decode()[-2000:]
    states = got[ch.JOINT_STATES]
    for log_time, message in states:
        validator.validate(message)
        as_sdk_message("foxglove.JointStates", message)
        assert [j["name"] for j in message["joints"]] == JOINTS
        stamp = message["timestamp"]
        assert stamp["sec"] * 10**9 + stamp["nsec"] == log_time
    assert [t for t, _ in states] == sorted(t for t, _ in states), "time runs forward"
    (_, description), = got[ch.ROBOT_DESCRIPTION][:1]
    assert ET.fromstring(description["data"]).get("name") == "two_link"
    assert asset.decode() == description["data"], "the same URDF as an asset"
    for _, message in got[ch.TF]:
        foxglove_validator("foxglove.FrameTransforms").validate(message)
    printed = {s["trial"]: s for s in (orjson.loads(line) for line in out.splitlines())
               if "max_error" in s}
    summary_schema = Draft202012Validator(orjson.loads(ch.schema_text("malc.TrialSummary")))
    assert got[ch.TRIAL]
    for _, summary in got[ch.TRIAL]:
        summary_schema.validate(summary)
        assert summary == printed[summary["trial"]], "the trial's own summary"
    assert "foxglove: live view at ws://127.0.0.1:" in err.decode()
    said = err.decode()
    assert re.search(r"^malc: foxglove: client \d+ connected$", said, re.M), said
    assert re.search(r"^malc: foxglove: watched by 1 client \(client \d+\)$", said, re.M), said


def test_live_view_next_to_zenoh_status(tmp_path):
    """--foxglove adds to Zenoh status: a monitor sees the run while the client watches it."""
    status_port, fox_port = free_port(), free_port()
    config = tmp_path / "arm.toml"
    config.write_text(f'[status]\nlisten = ["tcp/127.0.0.1:{status_port}"]\n'
                      '[loop]\nclock = "lockstep"\n')
    proc = malc("run", str(config), "--forever", "--trials", "500", "--logs", str(tmp_path),
                f"--foxglove={fox_port}")
    try:
        with connect(f"ws://127.0.0.1:{fox_port}", proc) as client:
            client.wait_for_topics([ch.JOINT_STATES])
            client.subscribe([ch.JOINT_STATES])
            assert next(client.messages(timeout=30.0))[0] == ch.JOINT_STATES
            monitor = malc("monitor", "--once", "--json", "--timeout", "3", "--connect",
                           f"tcp/127.0.0.1:{status_port}")
            out, err = monitor.communicate(timeout=60)
            assert next(client.messages(timeout=30.0))[0] == ch.JOINT_STATES, "still live"
        rows = [orjson.loads(line) for line in out.splitlines() if line.strip()]
        assert any(r.get("arm") == "arm1" for r in rows), (out, err)
    finally:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=60)
    assert proc.returncode == 130


def test_bad_foxglove_addresses_are_one_line_errors(tmp_path):
    for value in ("notaport", "1:2:3", "70000"):
        proc = malc("run", "--fast", "--no-status", "--logs", str(tmp_path), f"--foxglove={value}")
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, err
        assert err.decode().count("\n") == 1 and "--foxglove" in err.decode()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = malc("run", "--fast", "--no-status", "--logs", str(tmp_path / "x"),
                    f"--foxglove={port}")
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "Address already in use" in err.decode(), err
    assert not (tmp_path / "x").exists() or not any((tmp_path / "x").rglob("*.mcap"))


def test_replay_serves_a_logged_run_at_its_pace(tmp_path):
    run = malc("run", "--fast", "--no-status", "--trials", "2", "--logs", str(tmp_path), "--json")
    out, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    run_dir = Path(orjson.loads(out.splitlines()[-1])["log_dir"])
    logged = [read_trial(p) for p in sorted(run_dir.glob("trial-*.mcap"))]
    port = free_port()
    proc = malc("replay", str(run_dir), f"--foxglove={port}")
    try:
        with connect(f"ws://127.0.0.1:{port}", proc) as client:
            client.wait_for_topics([ch.JOINT_STATES, ch.TRIAL])
            started = time.time_ns()
            client.subscribe([ch.JOINT_STATES, ch.TRIAL])
            got: dict[str, list] = {}
            for topic, log_time, data in client.messages(timeout=20.0):
                got.setdefault(topic, []).append((log_time, orjson.loads(data)))
                if len(got.get(ch.TRIAL, [])) == 2:
                    break
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert [m for _, m in got[ch.TRIAL]] == [t.summary.to_dict() for t in logged], err
    states = got[ch.JOINT_STATES]
    # Each 1 s trial took about a second at 50 samples a second, stamped on the replay's clock.
    assert len(states) >= 50
    assert all(t >= started - 2 * 10**9 for t, _ in states)
    span = (states[-1][0] - states[0][0]) / 1e9
    assert 1.0 < span < 10.0, span
    positions = {tuple(j["position"] for j in m["joints"]) for _, m in states}
    logged_q = {tuple(row) for t in logged for row in t.record.q.tolist()}
    assert positions <= logged_q, "the logged values, only the times move"
    said = err.decode()
    assert re.search(r"^replay: Foxglove client (\d+) connected$", said, re.M), said
    client = re.search(r"client (\d+) connected", said).group(1)
    assert said.rstrip().endswith(f"watched by 1 client (client {client})"), said


def a_logged_run(tmp_path: Path, trials: int = 1) -> Path:
    run = malc("run", "--fast", "--no-status", "--trials", str(trials), "--logs",
               str(tmp_path), "--json")
    out, err = run.communicate(timeout=120)
    assert run.returncode == 0, err
    return Path(orjson.loads(out.splitlines()[-1])["log_dir"])


def test_replay_waits_for_a_client_before_it_plays(tmp_path):
    """Nobody connected for 3 s: the replay is still waiting (it says how to connect); the
    client that comes then sees the run from its first trial."""
    run_dir = a_logged_run(tmp_path)
    port = free_port()
    proc = malc("replay", str(run_dir), f"--foxglove={port}")
    try:
        time.sleep(3.0)
        assert proc.poll() is None, proc.communicate()
        with connect(f"ws://127.0.0.1:{port}", proc) as client:
            client.wait_for_topics([ch.TRIAL])
            client.subscribe([ch.TRIAL])
            (topic, _, data), = [next(client.messages(timeout=60.0))]
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, err
    assert topic == ch.TRIAL and orjson.loads(data)["trial"] == 0
    said = err.decode()
    assert (f"replay: waiting for a client: in the Foxglove app, Open connection, Foxglove "
            f"WebSocket, ws://127.0.0.1:{port}; Ctrl-C ends") in said


def test_replay_with_a_bounded_wait_plays_to_nobody_and_says_so(tmp_path):
    run_dir = a_logged_run(tmp_path)
    proc = malc("replay", str(run_dir), f"--foxglove={free_port()}", "--wait", "0.5")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    lines = err.decode().splitlines()
    assert "replay: no client within 0.5 s: playing anyway" in lines
    assert lines[-1].startswith("replay: played run ") and lines[-1].endswith(
        "watched by no client")


def test_replay_loop_plays_again_until_ctrl_c(tmp_path):
    run_dir = a_logged_run(tmp_path)
    port = free_port()
    proc = malc("replay", str(run_dir), f"--foxglove={port}", "--loop")
    try:
        with connect(f"ws://127.0.0.1:{port}", proc) as client:
            client.wait_for_topics([ch.TRIAL])
            client.subscribe([ch.TRIAL])
            summaries = []
            for _, _, data in client.messages(timeout=60.0):
                summaries.append(orjson.loads(data))
                if len(summaries) == 3:
                    break
            proc.send_signal(signal.SIGINT)
            out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert [s["trial"] for s in summaries] == [0, 0, 0]  # one trial, three passes
    said = err.decode()
    assert "replay: pass 1 played; again from the start" in said
    assert re.search(r"replay: stopped after \d+ whole pass\(es\), watched by 1 client", said)
    assert "Traceback" not in said


@pytest.mark.parametrize("flags", [["--wait", "3"], ["--loop"]])
def test_replay_wait_and_loop_are_for_foxglove(tmp_path, flags):
    proc = malc("replay", str(tmp_path), *flags)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and err.decode().count("\n") == 1
    assert "only with --foxglove" in err.decode()


def test_a_live_run_nobody_watched_says_so(tmp_path):
    proc = malc("run", "--fast", "--no-status", "--trials", "1", "--logs", str(tmp_path),
                f"--foxglove={free_port()}")
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert re.search(r"^malc: foxglove: no client connected during the run \(connect the app to "
                     r"ws://127\.0\.0\.1:\d+ while it runs; --forever keeps it running\)$",
                     err.decode(), re.M), err.decode()


# -- layout and bench ---------------------------------------------------------------------------


def _resolve(message: dict, path: str) -> object:
    """A layout message path's value in ``message`` (field, [k], {name=="x"} filter)."""
    value: object = message
    for field, index, name in re.findall(r'\.?(\w+)(?:\[(\d+|:)\])?(?:\{name=="(\w+)"\})?', path):
        if field.startswith("@"):
            continue
        value = value[field]  # type: ignore[index]
        if index and index != ":":
            value = value[int(index)]  # type: ignore[index]
        if name:
            (value,) = [v for v in value if v["name"] == name]  # type: ignore[union-attr]
    return value


def test_layout_refers_only_to_channels_and_fields_a_trial_file_has(tmp_path):
    from runtime.foxglove.layout import build_layout, packaged_layout

    proc = malc("foxglove-layout")
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    layout = orjson.loads(out)
    assert layout == orjson.loads(packaged_layout()), "the shipped file is the default arm's"
    assert orjson.loads(build_layout(load_config())) == layout
    text = out.decode()
    panels = re.findall(r'"panelType": "(\w+)"', text)
    assert {"ThreeDee", "Plot", "RawMessages"} <= set(panels)
    urdf_layer = re.search(r'"layerId": "foxglove.Urdf".*?"topic": "([^"]+)"', text, re.S)
    assert urdf_layer and urdf_layer.group(1) == ch.ROBOT_DESCRIPTION
    paths: list[str] = []

    def collect(node: object) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                if key in ("value", "topicPath", "xValuePath") and isinstance(value, str):
                    paths.append(value)
                collect(value)
        elif isinstance(node, list):
            for item in node:
                collect(item)

    collect(layout)
    assert len(paths) > 10 and all(p.startswith("/") for p in paths)
    path = logged_trial(tmp_path)
    last: dict[str, dict] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            last[channel.topic] = orjson.loads(message.data)
    for p in paths:
        topic = max((t for t in last if p == t or p.startswith(t + ".")), key=len)
        value = _resolve(last[topic], p[len(topic):].split(".@")[0])
        assert isinstance(value, (int, float, dict)), (p, value)


def test_foxglove_probe_measures_both_sides_with_a_client_subscribed():
    from runtime.bench.foxglove_view import foxglove_probe

    result = foxglove_probe(seconds=0.8, rounds=2)
    assert result["client_subscribed"]
    assert result["client_received"][ch.JOINT_STATES] > 0
    assert result["off"]["ticks"] == result["on"]["ticks"] >= 2 * 200
    assert result["sample_cost"]["sample_p50_us"] > 0


def test_live_view_keeps_to_its_own_sdk_context():
    """A server on the SDK's global context (another library in the same process) sees none of
    the live view's channels."""
    import foxglove

    from runtime.foxglove.live import LiveView

    view = LiveView(load_config(), "127.0.0.1", 0)
    other = foxglove.start_server(host="127.0.0.1", port=0)
    try:
        with FoxgloveClient(f"ws://127.0.0.1:{other.port}") as client:
            client._receive(0.5)
            assert ch.JOINT_STATES not in client.topics()
    finally:
        other.stop()
        view.close()
