"""``cell_probe``: the 1 kHz loop's lateness with a cell's status path off and on, interleaved.

The cell's daemon: a ``malc router`` process, the daemon's status session a client of it, the
ROS 2 publisher (``runtime.ros2.publisher``) on the same session, and two subscribers in
processes of their own through the router: ``malc monitor`` (status and telemetry) and a
plain zenoh peer subscribed to the ROS 2 keys, as an rmw_zenoh node would be. "On" is a trial
with telemetry and /joint_states at the status rate, every put routed; "off" the same loop
with neither. Stretches alternate (off, on, on, off, ...) as ``runtime.bench.status_path`` does, so
the host's drift hits both sides; the figure is the median over rounds of the per-round p99
difference.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
import typing
from collections.abc import Callable

import numpy as np
import zenoh

from runtime.bench.kit import bench_config, lateness_stats, loop_player
from runtime.bench.status_path import _free_port, _hold_record
from runtime.config import load_config
from runtime.control.loop import realtime_section
from runtime.ros2.publisher import Ros2Status
from runtime.status.publisher import StatusPublisher
from runtime.trial import Record

# A ROS 2 node's subscription, as plain zenoh: a peer of the router counting /joint_states.
ROS2_SUBSCRIBER = """
import json, sys, time, zenoh
config = zenoh.Config()
for key, value in {"mode": "peer", "connect/endpoints": [sys.argv[1]], "listen/endpoints": [],
                   "scouting/multicast/enabled": False, "scouting/gossip/enabled": False}.items():
    config.insert_json5(key, json.dumps(value))
session = zenoh.open(config)
subscriber = session.declare_subscriber("*/**/sensor_msgs::msg::dds_::JointState_/*",
                                        lambda sample: None)
sys.stdin.read()
"""


def cell_probe(
    seconds: float = 8.0,
    rounds: int = 8,
    rate_hz: float = 1000.0,
    telemetry_hz: float = 50.0,
    *,
    priority: int = 50,
    cpu: int = -1,
    spin_us: int = 200,
    play: Callable[[Record], None] | None = None,
) -> dict:
    """Lateness of a ``rate_hz`` loop with the cell's status path off and on, interleaved.

    Returns ``off`` and ``on`` lateness statistics (us), ``p99_delta_us`` (on minus off),
    ``p99_delta_us_median`` (median of the per-round differences), and whether the monitor
    and the ROS 2 subscriber were matched through the router.
    """
    if play is None:
        config = bench_config().replace(**{"loop.rate_hz": rate_hz, "loop.spin_us": spin_us})
        with loop_player(config, "null") as null_play:
            return cell_probe(seconds, rounds, rate_hz, telemetry_hz, priority=priority, cpu=cpu,
                              spin_us=spin_us, play=null_play)
    period_ns = round(1e9 / rate_hz)
    ticks = max(2, int(seconds / (2 * rounds) * rate_hz))
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    env = os.environ.copy()
    children: list[subprocess.Popen] = []
    lateness: dict[bool, list[np.ndarray]] = {False: [], True: []}
    try:
        router = subprocess.Popen([sys.executable, "-m", "runtime", "router", "--listen",
                                   endpoint], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                  text=True, env=env)
        children.append(router)
        assert router.stderr is not None
        router.stderr.readline()  # "malc router: ... routing on ...": up
        config = load_config("default").replace(**{
            "arm.name": "probe", "status.listen": [], "status.connect": [endpoint],
            "status.telemetry_hz": telemetry_hz, "ros2.enabled": True})
        with Ros2Status(config, StatusPublisher(config.status, "probe")) as status:
            children.append(subprocess.Popen(
                [sys.executable, "-m", "runtime", "monitor", "--json", "--connect", endpoint],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
            children.append(subprocess.Popen(
                [sys.executable, "-c", ROS2_SUBSCRIBER, endpoint], stdin=subprocess.PIPE,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env))
            matched = _wait_matched(status, 20.0)
            for r in range(rounds):
                for on in ((False, True) if r % 2 == 0 else (True, False)):
                    record = _hold_record(ticks, period_ns * 1e-9)
                    if on:
                        status.publish_state("running")
                        status.start_telemetry(record)
                    with realtime_section(priority, cpu):
                        play(record)
                    if on:
                        status.stop_telemetry()
                        status.publish_state("learning")
                    lateness[on].append(record.lateness_ns.copy())
    finally:
        for child in reversed(children):
            child.terminate()
            child.wait(timeout=10)
    off_ns, on_ns = np.concatenate(lateness[False]), np.concatenate(lateness[True])
    per_round = [np.percentile(b, 99) - np.percentile(a, 99)
                 for a, b in zip(lateness[False], lateness[True], strict=True)]
    off_stats, on_stats = lateness_stats(off_ns, period_ns), lateness_stats(on_ns, period_ns)
    return {
        "seconds": seconds,
        "rounds": rounds,
        "rate_hz": rate_hz,
        "telemetry_hz": telemetry_hz,
        "subscribers_matched": matched,
        "off": off_stats,
        "on": on_stats,
        "p99_delta_us": round(on_stats["lateness_p99_us"] - off_stats["lateness_p99_us"], 3),
        "p99_delta_us_median": round(float(np.median(per_round)) / 1e3, 3),
        "joint_state_cost": joint_state_cost(),
    }


def joint_state_cost(samples: int = 2000) -> dict[str, float]:
    """Microseconds to build and CDR-encode one /joint_states message of a 2-joint row: what
    the ROS 2 bridge's thread holds the GIL for per sample (the put itself is zenoh's)."""
    from runtime.ros2 import messages as ros

    record = _hold_record(samples, 1e-3)
    names = ["shoulder", "elbow"]
    costs = []
    for i in range(samples):
        begin = time.perf_counter_ns()
        ros.encode(ros.joint_state(int(record.actual_ns[i]), names, record.q[i], record.qd[i],
                                   record.tau[i]), ros.JOINT_STATE)
        costs.append(time.perf_counter_ns() - begin)
    p50, p99 = np.percentile(costs, [50, 99])
    return {"sample_p50_us": round(float(p50) / 1e3, 2),
            "sample_p99_us": round(float(p99) / 1e3, 2)}


def _wait_matched(status: Ros2Status, timeout: float) -> bool:
    """Whether the monitor's telemetry subscriber and the ROS 2 subscriber both matched."""
    inner = status.inner
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        # zenoh 1.10's stub types the property as bool; it returns a MatchingStatus.
        ros = typing.cast(zenoh.MatchingStatus,
                          status.joint_states.publisher.matching_status).matching
        if ros and inner.telemetry_subscribed():
            return True
        time.sleep(0.05)
    return False
