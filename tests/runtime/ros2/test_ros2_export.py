"""``malc export --ros2``: a real run's bag, read back by rosbags' AnyReader and by mcap_ros2's
decoder, every message compared with the trial files' own (read with the mcap library)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import orjson
import pytest

from tests.helpers.malc import run_malc

TOPICS = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/malc/desired": "sensor_msgs/msg/JointState",
    "/malc/command": "sensor_msgs/msg/JointState",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/tf_static": "tf2_msgs/msg/TFMessage",
    "/robot_description": "std_msgs/msg/String",
    "/malc/trial": "std_msgs/msg/String",
}
NAMES = ["shoulder", "elbow"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    logs = tmp_path_factory.mktemp("export") / "logs"
    ran = run_malc("run", "--fast", "--trials", "2", "--no-status", "--json", "--logs", str(logs),
                   timeout=300)
    assert ran.returncode == 0, ran.stderr
    return Path(json.loads(ran.stdout.splitlines()[-1])["log_dir"])


def stamp(header) -> int:
    return header.stamp.sec * 10**9 + header.stamp.nanosec


def rows(msg) -> dict:
    """A decoded JointState as plain lists (rosbags gives arrays, mcap_ros2 lists)."""
    return {"t": stamp(msg.header), "name": list(msg.name),
            **{k: [float(x) for x in getattr(msg, k)] for k in ("position", "velocity", "effort")}}


def transforms(msg) -> list[tuple]:
    return [(stamp(t.header), t.header.frame_id, t.child_frame_id,
             (t.transform.translation.x, t.transform.translation.y, t.transform.translation.z),
             (t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z,
              t.transform.rotation.w)) for t in msg.transforms]


def plain(topic: str, msg) -> object:
    if TOPICS[topic].endswith("JointState"):
        return rows(msg)
    if TOPICS[topic].endswith("TFMessage"):
        return transforms(msg)
    return msg.data


def file_expectation(run: Path) -> dict[str, list[tuple[int, object]]]:
    """What the bag must hold, from the trial files' JSON messages (the mcap library reads)."""
    from mcap.reader import make_reader

    def ns(s: dict) -> int:
        return s["sec"] * 10**9 + s["nsec"]

    def nan(values: list) -> list[float]:
        return [float("nan") if v is None else float(v) for v in values]

    def frames(message: dict) -> list[tuple]:
        return [(ns(t["timestamp"]), t["parent_frame_id"], t["child_frame_id"],
                 tuple(float(t["translation"][k]) for k in "xyz"),
                 tuple(float(t["rotation"][k]) for k in "xyzw")) for t in message["transforms"]]

    expected: dict[str, list[tuple[int, object]]] = {topic: [] for topic in TOPICS}
    for path in sorted(run.glob("trial-*.mcap")):
        tfs = []
        with open(path, "rb") as stream:
            for _, channel, message in make_reader(stream).iter_messages():
                topic, t, data = channel.topic, message.log_time, message.data
                if topic not in TOPICS:
                    continue
                if topic == "/joint_states":
                    m = orjson.loads(data)
                    by = {j["name"]: j for j in m["joints"]}
                    value: object = {"t": ns(m["timestamp"]), "name": NAMES, **{
                        k: [float(by[n].get(k, np.nan)) for n in NAMES]
                        for k in ("position", "velocity", "effort")}}
                elif topic == "/malc/desired":
                    m = orjson.loads(data)
                    value = {"t": m["time_ns"], "name": NAMES, "position": nan(m["q"]),
                             "velocity": nan(m["qd"]), "effort": []}
                elif topic == "/malc/command":
                    m = orjson.loads(data)
                    value = {"t": m["time_ns"], "name": NAMES, "position": nan(m["q_ref"]),
                             "velocity": nan(m["qd_ref"]), "effort": nan(m["tau_ff"])}
                elif topic == "/tf":
                    value = frames(orjson.loads(data))
                    tfs.append((t, value))
                elif topic == "/robot_description":
                    value = orjson.loads(data)["data"]
                else:
                    value = data.decode()
                expected[topic].append((t, value))
        # The first /tf's transforms whose frames the second does not move are the static ones.
        (t0, first), (_, second) = tfs[0], tfs[1]
        moved = {child for _, _, child, _, _ in second}
        expected["/tf_static"].append((t0, [f for f in first if f[2] not in moved]))
    return expected


def assert_same(got: dict, expected: dict) -> None:
    for topic in TOPICS:
        assert len(got[topic]) == len(expected[topic]), topic
        for (t_got, v_got), (t_exp, v_exp) in zip(got[topic], expected[topic], strict=True):
            assert t_got == t_exp, topic
            if isinstance(v_exp, dict):
                assert v_got["t"] == v_exp["t"] and v_got["name"] == v_exp["name"], topic
                for key in ("position", "velocity", "effort"):
                    np.testing.assert_array_equal(v_got[key], v_exp[key], err_msg=topic)
            else:
                assert v_got == v_exp, topic


def test_the_bag_reads_back_in_rosbags_and_mcap_ros2_message_for_message(run_dir, tmp_path):
    out = tmp_path / "bag"
    result = run_malc("export", "--ros2", str(run_dir), str(out), "--json", timeout=300)
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout)
    expected = file_expectation(run_dir)
    assert summary["messages"] == {topic: len(v) for topic, v in expected.items()}
    assert all(expected[topic] for topic in TOPICS)
    assert summary["trials"] == 2 and len(expected["/robot_description"]) == 2
    assert all(static for _, static in expected["/tf_static"])  # world -> the root link at least
    assert sorted(p.name for p in out.iterdir()) == ["bag.mcap", "metadata.yaml"]

    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    got: dict[str, list] = {topic: [] for topic in TOPICS}
    with AnyReader([out], default_typestore=store) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        for connection, t, raw in reader.messages():
            got[connection.topic].append((t, plain(connection.topic,
                                                   reader.deserialize(raw, connection.msgtype))))
    assert_same(got, expected)

    from ruamel.yaml import YAML

    document = YAML(typ="safe").load((out / "metadata.yaml").read_text())
    metadata = document["rosbag2_bagfile_information"]
    assert metadata["version"] == 9 and metadata["storage_identifier"] == "mcap"
    for entry in metadata["topics_with_message_count"]:
        meta = entry["topic_metadata"]
        assert meta["serialization_format"] == "cdr"
        assert meta["type_description_hash"] == store.hash_rihs01(meta["type"])
        durability = meta["offered_qos_profiles"][0]["durability"]
        latched = meta["name"] in ("/tf_static", "/robot_description")
        assert durability == ("transient_local" if latched else "volatile")

    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    got = {topic: [] for topic in TOPICS}
    with open(out / "bag.mcap", "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            got[channel.topic].append((message.log_time, plain(channel.topic, decoded)))
    assert_same(got, expected)


def test_an_existing_dir_is_refused_and_kept(run_dir, tmp_path):
    out = tmp_path / "bag"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    result = run_malc("export", "--ros2", str(run_dir), str(out), timeout=120)
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert "already exists" in result.stderr
    assert [p.name for p in out.iterdir()] == ["keep.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["bag"]  # no partial bag left beside it


def test_a_folder_that_is_no_run_is_one_line_and_exit_2(tmp_path):
    result = run_malc("export", "--ros2", str(tmp_path), str(tmp_path / "bag"), timeout=120)
    assert result.returncode == 2 and result.stderr.count("\n") == 1
    assert not (tmp_path / "bag").exists()
