"""ROS 2 over Zenoh: what a plain zenoh session sees of ``[ros2]``, byte for byte.

The expected keys, tokens and attachment are written here from rmw_zenoh's formats (its
design and source, FACTS in runtime/status/CELL.md), not from ``runtime.ros2.rmw``; payloads
are decoded by rosbags and compared with mcap_ros2's encoding of the same message.
"""

from __future__ import annotations

import json
import struct
import threading
import time

import numpy as np
import pytest
import xxhash
import zenoh
import zenoh.ext

from runtime.config import load_config
from runtime.errors import ConfigError
from runtime.ros2.publisher import Ros2Status
from runtime.status.publisher import StatusPublisher
from runtime.status.router import Router
from tests.helpers.malc import run_malc
from tests.helpers.status_records import make_record
from tests.helpers.zenoh_sessions import free_port, loopback, plain_session, wait_for

JOINT_STATE_HASH = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
DIAGNOSTICS_HASH = "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e"
QOS = "::,10:,:,:,,"  # reliable, volatile, keep last 10: every other field rmw_zenoh's default


def rosbags_store():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def expected_gid(token: str) -> bytes:
    """XXH3-128 of the token; rmw_zenoh copies its low 64 bits, then its high 64 bits, each in
    the machine's (little-endian) order. ``digest()`` is XXH3's canonical big-endian form."""
    digest = xxhash.xxh3_128(token.encode()).digest()
    return digest[8:][::-1] + digest[:8][::-1]


class Seen:
    """Every data sample and liveliness change a plain session sees under ``keys``."""

    def __init__(self, session: zenoh.Session, data: str, tokens: str) -> None:
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self.tokens: dict[str, bool] = {}
        self._lock = threading.Lock()
        self.subscribers = [
            session.declare_subscriber(data, self._sample),
            session.liveliness().declare_subscriber(tokens, self._token, history=True),
        ]

    def _sample(self, sample: zenoh.Sample) -> None:
        attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
        with self._lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), attachment))

    def _token(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.tokens[str(sample.key_expr)] = sample.kind == zenoh.SampleKind.PUT

    def on(self, key: str) -> list[tuple[bytes, bytes | None]]:
        with self._lock:
            return [(p, a) for k, p, a in self.samples if k == key]

    def close(self) -> None:
        for subscriber in self.subscribers:
            subscriber.undeclare()


def ros2_config(port: int, **ros2):
    return load_config("default").replace(**{
        "arm.name": "arm1", "status.listen": [loopback(port)], "status.telemetry_hz": 50.0,
        "ros2.enabled": True, **{f"ros2.{k}": v for k, v in ros2.items()}})


def test_joint_states_and_diagnostics_are_rmw_zenohs_bytes_exactly():
    from mcap_ros2._dynamic import serialize_dynamic

    port = free_port()
    config = ros2_config(port)
    store = rosbags_store()
    with Ros2Status(config, StatusPublisher(config.status, "arm1")) as ros:
        zid = str(ros.session.zid())
        watcher = plain_session([loopback(port)])
        seen = Seen(watcher, "0/**", "@ros2_lv/**")
        try:
            node = f"@ros2_lv/0/{zid}/0/0/NN/%/%/malc_arm1"
            joint_token = (f"@ros2_lv/0/{zid}/0/1/MP/%/%/malc_arm1/%joint_states/"
                           f"sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_HASH}/{QOS}")
            diag_token = (f"@ros2_lv/0/{zid}/0/2/MP/%/%/malc_arm1/%diagnostics/"
                          f"diagnostic_msgs::msg::dds_::DiagnosticArray_/{DIAGNOSTICS_HASH}/{QOS}")
            wait_for(lambda: len(seen.tokens) == 3)
            assert seen.tokens == {node: True, joint_token: True, diag_token: True}

            time.sleep(0.2)  # the subscriber's declaration reaches the daemon
            record = make_record(1001, trial=2)
            record.q[:] = record.desired.q - 0.01
            record.qd[:] = 0.5
            record.tau[:, 0], record.tau[:, 1] = 1.25, np.nan  # a fault sample: NaN is kept
            record.actual_ns[:] = 1_700_000_000_000_000_000 + np.arange(1001) * 1_000_000
            ros.start_telemetry(record)
            for k in (100, 400, 1001):
                record.progress[0] = k
                time.sleep(0.06)
            ros.stop_telemetry()
            ros.publish_state("learning", trial=2, max_error=[0.01, 0.02], converged=False)
            joint_key = ("0/joint_states/sensor_msgs::msg::dds_::JointState_/" + JOINT_STATE_HASH)
            diag_key = "0/diagnostics/diagnostic_msgs::msg::dds_::DiagnosticArray_/" + (
                DIAGNOSTICS_HASH)
            wait_for(lambda: seen.on(joint_key) and any(
                b"trial" in p for p, _ in seen.on(diag_key)))
        finally:
            seen.close()
            watcher.close()
    assert {k for k, _, _ in seen.samples} == {joint_key, diag_key}

    joints = seen.on(joint_key)
    sequences = []
    for payload, attachment in joints:
        assert attachment is not None and len(attachment) == 33
        sequence, source_ns, length, gid = struct.unpack("<qqB16s", attachment)
        assert (length, gid) == (16, expected_gid(joint_token))
        assert abs(source_ns - time.time_ns()) < 60e9
        # zenoh's own deserializer reads it as zenoh-cpp's serializer wrote it.
        assert zenoh.ext.z_deserialize(
            tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes], zenoh.ZBytes(attachment)) == (
            sequence, source_ns, gid)
        sequences.append(sequence)
        assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian, no options
    assert sequences == list(range(1, len(joints) + 1))
    last = store.deserialize_cdr(joints[-1][0], "sensor_msgs/msg/JointState")
    assert last.name == ["shoulder", "elbow"]
    assert last.header.stamp.sec * 10**9 + last.header.stamp.nanosec == record.actual_ns[1000]
    assert last.position.tolist() == record.q[1000].tolist()
    assert last.velocity.tolist() == [0.5, 0.5]
    assert last.effort[0] == 1.25 and np.isnan(last.effort[1])
    # The same message encoded by mcap_ros2 from its text definition: the same bytes.
    msgdef, _ = store.generate_msgdef("sensor_msgs/msg/JointState", ros_version=2)
    again = serialize_dynamic("sensor_msgs/JointState", msgdef)["sensor_msgs/JointState"]({
        "header": {"stamp": {"sec": last.header.stamp.sec,
                             "nanosec": last.header.stamp.nanosec}, "frame_id": ""},
        "name": last.name, "position": last.position.tolist(),
        "velocity": last.velocity.tolist(), "effort": last.effort.tolist()})
    assert bytes(again) == joints[-1][0]

    ends = [store.deserialize_cdr(p, "diagnostic_msgs/msg/DiagnosticArray")
            for p, _ in seen.on(diag_key)]
    (status,) = ends[-1].status
    assert status.name == "malc: arm1" and status.hardware_id == "arm1" and status.level == 0
    values = {v.key: v.value for v in status.values}
    assert values["state"] == "learning" and values["trial"] == "2"
    assert json.loads(values["max_error"]) == [0.01, 0.02]
    assert status.message.startswith("learning, trial 2, max error 0.573 1.15 deg")
    diag_attachments = [struct.unpack("<qqB16s", a)[3] for _, a in seen.on(diag_key)]
    assert set(diag_attachments) == {expected_gid(diag_token)}


def test_a_namespace_domain_and_node_name_and_the_tokens_go_on_close():
    port = free_port()
    config = ros2_config(port, domain_id=42, namespace="/cell1/left", node_name="arm_driver")
    ros = Ros2Status(config, StatusPublisher(config.status, "arm1"))
    watcher = plain_session([loopback(port)])
    seen = Seen(watcher, "42/**", "@ros2_lv/**")
    try:
        zid = str(ros.session.zid())
        wait_for(lambda: len(seen.tokens) == 3)
        base = f"@ros2_lv/42/{zid}/0"
        assert set(seen.tokens) == {
            f"{base}/0/NN/%/%cell1%left/arm_driver",
            f"{base}/1/MP/%/%cell1%left/arm_driver/%cell1%left%joint_states/"
            f"sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_HASH}/{QOS}",
            f"{base}/2/MP/%/%cell1%left/arm_driver/%diagnostics/"
            f"diagnostic_msgs::msg::dds_::DiagnosticArray_/{DIAGNOSTICS_HASH}/{QOS}",
        }
        record = make_record(101)
        record.progress[0] = 101
        time.sleep(0.2)
        ros.start_telemetry(record)
        ros.stop_telemetry()
        key = f"42/cell1/left/joint_states/sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_HASH}"
        wait_for(lambda: seen.on(key))
        ros.close()
        ros.close()
        wait_for(lambda: not any(seen.tokens.values()))
    finally:
        ros.close()
        seen.close()
        watcher.close()


@pytest.mark.parametrize("key, value", [("ros2.namespace", "cell1"), ("ros2.namespace", "/a/"),
                                        ("ros2.namespace", "/1a"), ("ros2.node_name", "a-b"),
                                        ("ros2.domain_id", 300)])
def test_bad_ros2_names_are_config_errors(key, value):
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        load_config("default").replace(**{key: value})


def test_a_client_daemon_reaches_a_ros2_peer_through_the_router():
    """An rmw_zenoh node is a peer of its router; the daemon a client of the same router."""
    endpoint = loopback(free_port())
    with Router([endpoint]):
        config = load_config("default").replace(**{
            "status.listen": [], "status.connect": [endpoint], "ros2.enabled": True})
        with Ros2Status(config, StatusPublisher(config.status, "arm1")) as ros:
            ros2_node = plain_session([endpoint])  # a peer listening nowhere, like the tests'
            seen = Seen(ros2_node, "0/joint_states/**", "@ros2_lv/0/**")
            try:
                wait_for(lambda: len(seen.tokens) == 3)
                time.sleep(0.2)
                record = make_record(101)
                record.progress[0] = 101
                ros.start_telemetry(record)
                ros.stop_telemetry()
                wait_for(lambda: seen.samples)
            finally:
                seen.close()
                ros2_node.close()


def test_malc_run_with_ros2_on_publishes_joint_states_and_trial_summaries(tmp_path):
    port = free_port()
    watch_port = free_port()
    config = tmp_path / "ros2.toml"
    config.write_text(f'[status]\nlisten = ["{loopback(port)}"]\n'
                      f'connect = ["{loopback(watch_port)}"]\n'
                      "[task]\nduration = 0.5\n[ros2]\nenabled = true\n")
    from tests.helpers.status_records import listening_plain_session

    session = listening_plain_session(watch_port)
    seen = Seen(session, "0/**", "@ros2_lv/**")
    try:
        result = run_malc("run", str(config), "--trials", "2", "--json",
                          "--logs", str(tmp_path / "logs"), timeout=300)
        assert result.returncode == 0, result.stderr
        wait_for(lambda: any(b"trial 1, max error" in p for _, p, _ in seen.samples))
    finally:
        seen.close()
        session.close()
    store = rosbags_store()
    joints = [store.deserialize_cdr(p, "sensor_msgs/msg/JointState")
              for k, p, _ in seen.samples if k.startswith("0/joint_states/")]
    assert joints and all(j.name == ["shoulder", "elbow"] for j in joints)
    # Real time at 50 Hz over two 0.5 s trials: at most 25 a trial, fewer on a loaded host.
    assert 4 <= len(joints) <= 52
    diags = [store.deserialize_cdr(p, "diagnostic_msgs/msg/DiagnosticArray")
             for k, p, _ in seen.samples if k.startswith("0/diagnostics/")]
    states = [{v.key: v.value for v in d.status[0].values}["state"] for d in diags]
    assert {"idle", "resetting", "running"} <= set(states) and states[-1] in (
        "learning", "converged")
    ends = [d.status[0] for d in diags if "ticks" in {v.key for v in d.status[0].values}]
    assert {json.loads({v.key: v.value for v in e.values}["trial"]) for e in ends} == {0, 1}
    # Every token went with the daemon.
    assert seen.tokens and not any(seen.tokens.values())


def test_cell_probe_measures_both_sides_through_a_router_with_both_subscribers():
    from runtime.bench.ros2_path import cell_probe

    result = cell_probe(seconds=1.0, rounds=2, priority=0)
    assert result["subscribers_matched"] is True  # a monitor and a ROS 2 peer, via the router
    for side in ("off", "on"):
        stats = result[side]
        assert stats["ticks"] == 500, stats
        assert 0 <= stats["lateness_p50_us"] < 1000, stats
    delta = result["on"]["lateness_p99_us"] - result["off"]["lateness_p99_us"]
    assert result["p99_delta_us"] == pytest.approx(delta, abs=1e-3)
    # Building and encoding one JointState holds the GIL for microseconds, not for a tick.
    assert 0 < result["joint_state_cost"]["sample_p50_us"] < 500
