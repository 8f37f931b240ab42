"""Status over Zenoh, checked from the outside with plain zenoh sessions on loopback."""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import pytest
import zenoh

from runtime.config import StatusConfig
from runtime.control.loop import realtime_section
from runtime.errors import BadInput
from runtime.status.publisher import STATES, NullStatus, StatusPublisher, open_status
from runtime.status.session import LOCAL_ENDPOINTS, daemon_config, monitor_config, open_session
from runtime.trial import Record, TrialSummary
from tests.helpers.malc import run_malc
from tests.helpers.status_records import listening_plain_session, make_record
from tests.helpers.zenoh_sessions import (
    LOOPBACK_HEX,
    daemon,
    free_port,
    listening_sockets,
    loopback,
    plain_session,
    wait_for,
)

SUMMARY_FIELDS = {
    "run_id", "arm", "trial", "law", "ticks", "max_error", "rms_error", "converged", "aborted",
    "abort_reason", "overruns", "lateness_p50_ns", "lateness_p99_ns", "lateness_max_ns",
    "missed_replies",
}




def play(record: Record, error: np.ndarray, rate_hz: float = 1000.0) -> None:
    """Fill the record row by row at ``rate_hz`` like the loop does, advancing progress last."""
    start = time.perf_counter()
    for i in range(record.plan.ticks):
        record.q[i] = record.desired.q[i] - error[i]
        record.lateness_ns[i] = 1000 + i
        record.progress[0] = i + 1
        while time.perf_counter() < start + (i + 1) / rate_hz:
            time.sleep(0.0002)


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def publisher(port: int):
    with StatusPublisher(StatusConfig(listen=[loopback(port)]), "arm1") as pub:
        yield pub


@pytest.fixture
def watcher(publisher, port: int):
    """A plain zenoh session connected to the publisher's port (opened after it listens)."""
    session = plain_session([loopback(port)])
    yield session
    session.close()


@contextmanager
def watching(port: int) -> Iterator[zenoh.Session]:
    session = plain_session([loopback(port)])
    try:
        yield session
    finally:
        session.close()


def collect(session: zenoh.Session, key: str) -> tuple[list[tuple[str, dict]], object]:
    got: list[tuple[str, dict]] = []
    lock = threading.Lock()

    def on_sample(sample: zenoh.Sample) -> None:
        with lock:
            got.append((str(sample.key_expr), json.loads(sample.payload.to_bytes())))

    return got, session.declare_subscriber(key, on_sample)


def declared(publisher: StatusPublisher, watcher: zenoh.Session) -> None:
    """Return once the publisher knows ``watcher``'s subscribers declared so far.

    A declaration takes its time to reach the publisher, and what is published before it
    arrives is not delivered: rather than sleeping for a time a loaded host may exceed, a
    subscriber declared last (declarations travel in order on the session's link) is waited
    for with a status published until it arrives."""
    got, sub = collect(watcher, "malc/arm1/status")
    try:
        wait_for(lambda: publisher.publish_state("idle") or got, timeout=60.0)
    finally:
        sub.undeclare()


def test_status_reaches_a_plain_zenoh_subscriber_with_the_documented_fields(publisher, watcher):
    got, sub = collect(watcher, "malc/**")
    declared(publisher, watcher)
    record = make_record(101)
    record.q[:] = record.desired.q - 0.01
    record.progress[0] = 101
    summary = TrialSummary.of(record, run_id="r1", arm="arm1", trial=0, law="mac", tolerance=0.1)
    publisher.publish_state("running")
    publisher.publish_state("learning", summary)
    publisher.publish_state("resetting")

    def published() -> list[tuple[str, dict]]:  # without the idle ones sent to find out
        return [(key, message) for key, message in list(got) if message["state"] != "idle"]

    wait_for(lambda: len(published()) >= 3)
    sub.undeclare()
    assert [key for key, _ in published()] == ["malc/arm1/status"] * 3
    running, learning, resetting = (message for _, message in published())
    assert running["arm"] == "arm1" and running["state"] == "running"
    assert abs(running["time_ns"] - time.time_ns()) < 5e9
    assert SUMMARY_FIELDS <= learning.keys()
    assert learning["state"] == "learning" and learning["trial"] == 0
    assert learning["max_error"] == pytest.approx([0.01, 0.01])
    assert learning["converged"] is True
    # The last trial's fields stay in every later status until the next trial ends.
    assert resetting["state"] == "resetting"
    assert {k: resetting[k] for k in SUMMARY_FIELDS} == {k: learning[k] for k in SUMMARY_FIELDS}
    assert resetting["time_ns"] >= learning["time_ns"] >= running["time_ns"]


def test_the_queryable_answers_the_latest_status(publisher, watcher):
    def ask() -> list[dict]:
        return [json.loads(r.ok.payload.to_bytes()) for r in watcher.get("malc/*/status",
                                                                        timeout=2.0)]

    assert [m["state"] for m in ask()] == ["idle"]  # before anything was published
    record = make_record(11, trial=7)
    record.progress[0] = 11
    publisher.publish_state("converged", TrialSummary.of(
        record, run_id="r1", arm="arm1", trial=7, law="mac", tolerance=0.1))
    publisher.publish_state("stopped")
    (latest,) = ask()
    assert latest["arm"] == "arm1" and latest["state"] == "stopped" and latest["trial"] == 7


def test_telemetry_is_decimated_and_tracks_the_trial(port):
    config = StatusConfig(listen=[loopback(port)], telemetry_hz=50.0)
    with StatusPublisher(config, "arm1") as publisher, watching(port) as watcher:
        got, sub = collect(watcher, "malc/arm1/telemetry")
        declared(publisher, watcher)
        record = make_record(1001, trial=4)
        error = np.c_[np.linspace(0, 0.03, 1001), np.full(1001, -0.002)]
        error[500, 1] = 0.05  # one spike: the running maximum must catch it
        publisher.start_telemetry(record)
        play(record, error)
        publisher.stop_telemetry()
        wait_for(lambda: got and got[-1][1]["tick"] == 1000)
        sub.undeclare()
    samples = [message for _, message in got]
    # 1 s at 50 Hz; a loaded machine may wake late, never more often.
    assert 25 <= len(samples) <= 52
    ticks = [s["tick"] for s in samples]
    assert ticks == sorted(set(ticks))
    last = samples[-1]
    assert last["trial"] == 4 and last["ticks"] == 1001 and last["t"] == pytest.approx(1.0)
    assert last["max_error"] == pytest.approx([0.03, 0.05])
    assert last["error"] == pytest.approx(error[1000])
    assert last["q_desired"] == pytest.approx(record.desired.q[1000])
    assert last["lateness_max_ns"] == 2000
    assert {"q", "qd", "tau", "time_ns", "overruns", "arm"} <= last.keys()
    assert len(json.dumps(last)) < 1000
    # What a plain subscriber received is the Telemetry type's schema, exactly its fields.
    from jsonschema import Draft202012Validator

    from runtime.schema import field_names, json_schema
    from runtime.status.telemetry import Telemetry

    validator = Draft202012Validator({**json_schema(Telemetry), "additionalProperties": False})
    for sample in samples:
        validator.validate(sample)
        assert tuple(sample) == field_names(Telemetry)


def kind(sample: zenoh.Sample) -> str:
    return "PUT" if sample.kind == zenoh.SampleKind.PUT else "DELETE"


def test_the_token_goes_when_the_daemon_process_is_killed(port):
    events: list[tuple[str, str]] = []
    with daemon("arm9", port) as process, watching(port) as watcher:
        sub = watcher.liveliness().declare_subscriber(
            "malc/*/alive", lambda s: events.append((str(s.key_expr), kind(s))), history=True)
        wait_for(lambda: ("malc/arm9/alive", "PUT") in events)
        process.send_signal(signal.SIGKILL)
        seconds = wait_for(lambda: ("malc/arm9/alive", "DELETE") in events, timeout=3.0)
        sub.undeclare()
    assert seconds < 1.0


def test_a_hung_daemon_is_gone_after_the_lease(port):
    events: list[str] = []
    with daemon("arm8", port) as process, watching(port) as watcher:
        sub = watcher.liveliness().declare_subscriber(
            "malc/*/alive", lambda s: events.append(kind(s)), history=True)
        wait_for(lambda: "PUT" in events)
        process.send_signal(signal.SIGSTOP)  # alive but silent: only the 1 s lease can tell
        seconds = wait_for(lambda: "DELETE" in events, timeout=5.0)
        process.send_signal(signal.SIGKILL)
        sub.undeclare()
    assert 0.5 < seconds < 3.0


def test_close_withdraws_the_token_and_can_be_called_twice(port):
    publisher = StatusPublisher(StatusConfig(listen=[loopback(port)]), "arm2")
    watcher = plain_session([loopback(port)])

    def tokens() -> list[str]:
        return [str(r.ok.key_expr) for r in watcher.liveliness().get("malc/*/alive", timeout=1.0)]

    try:
        assert tokens() == ["malc/arm2/alive"]
        publisher.close()
        publisher.close()
        publisher.publish_state("stopped")  # after close: remembered, not sent, no error
        wait_for(lambda: tokens() == [])
    finally:
        publisher.close()
        watcher.close()


def test_key_prefix_is_configurable(port):
    config = StatusConfig(listen=[loopback(port)], key_prefix="cell7/malc")
    with StatusPublisher(config, "arm1") as publisher, watching(port) as watcher:
        publisher.publish_state("idle")
        replies = list(watcher.get("cell7/malc/arm1/status", timeout=2.0))
    assert [json.loads(r.ok.payload.to_bytes())["state"] for r in replies] == ["idle"]


def test_a_taken_port_is_one_line_of_bad_input(port, capsys):
    with socket.socket() as holder:  # something that is not zenoh holds the port
        holder.bind(("127.0.0.1", port))
        holder.listen()
        config = StatusConfig(listen=[loopback(port)])
        with pytest.raises(BadInput, match="in use") as raised:
            StatusPublisher(config, "arm1")
        assert "\n" not in str(raised.value) and ".rs" not in str(raised.value)
        with pytest.raises(BadInput):
            open_status(config, "arm1", required=True)
        status = open_status(config, "arm1", required=False)
        assert isinstance(status, NullStatus)
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "without status" in err


def test_a_second_daemon_on_the_same_port_is_refused(publisher, port):
    with pytest.raises(BadInput, match="own status.listen port"):
        StatusPublisher(StatusConfig(listen=[loopback(port)]), "arm2")


@pytest.mark.parametrize("endpoint", ["127.0.0.1:7447", "tcp/not an address", "tcp/1.2.3.4:99999"])
def test_a_bad_endpoint_is_bad_input(endpoint):
    with pytest.raises(BadInput):
        StatusPublisher(StatusConfig(listen=[endpoint]), "arm1")


@pytest.mark.parametrize("arm", ["a/b*", "arm?", "a#1"])
def test_an_arm_name_that_is_no_key_is_bad_input(arm, port):
    with pytest.raises(BadInput, match="arm.name"):
        StatusPublisher(StatusConfig(listen=[loopback(port)]), arm)


def test_null_status_does_nothing_but_checks_states():
    status = open_status(StatusConfig(enabled=False), "arm1", required=True)
    assert isinstance(status, NullStatus)
    record = make_record(11)
    for state in STATES:
        status.publish_state(state, TrialSummary.of(
            record, run_id="r1", arm="arm1", trial=0, law="mac", tolerance=0.1), note="a field")
    status.start_telemetry(record)
    status.stop_telemetry()
    status.close()
    status.close()
    with pytest.raises(ValueError):
        status.publish_state("flying")


def test_sessions_open_no_socket_beyond_loopback(port):
    before = set(listening_sockets())
    with StatusPublisher(StatusConfig(listen=[loopback(port)]), "arm1"):
        opened = set(listening_sockets()) - before
        assert {(p, n) for p, _, n in opened} == {("tcp", port)}
        assert all(address in LOOPBACK_HEX for _, address, _ in opened)
    monitor = open_session(monitor_config([loopback(port)]), "monitor")
    try:
        assert set(listening_sockets()) - before == set()  # the monitor listens nowhere
    finally:
        monitor.close()


def test_the_defaults_are_loopback_with_scouting_off():
    config = daemon_config(StatusConfig())
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("scouting/gossip/enabled")) is False
    assert json.loads(config.get_json("transport/link/tx/lease")) == 1000
    assert json.loads(config.get_json("mode")) == "peer"
    monitor = monitor_config(None)
    assert json.loads(monitor.get_json("listen/endpoints")) == []
    connect = json.loads(monitor.get_json("connect/endpoints"))
    assert connect == LOCAL_ENDPOINTS and all(e.startswith("tcp/127.0.0.1:") for e in connect)


def test_telemetry_runs_with_normal_scheduling_even_if_started_in_the_realtime_section(port):
    with StatusPublisher(StatusConfig(listen=[loopback(port)]), "arm1") as publisher:
        cpus = os.sched_getaffinity(0)
        with realtime_section(priority=10, cpu=-1) as report:
            record = make_record(1001)
            publisher.start_telemetry(record)
            (thread,) = [t for t in threading.enumerate() if t.name == "malc-telemetry-arm1"]

            def settled() -> bool:
                return (os.sched_getscheduler(thread.native_id) == os.SCHED_OTHER
                        and os.sched_getaffinity(thread.native_id) == cpus)

            wait_for(settled, timeout=2.0)
            publisher.stop_telemetry()
        if not report.fifo and report.cpu is None:
            pytest.skip("neither SCHED_FIFO nor CPU affinity permitted here: nothing to undo")




def test_malc_run_is_seen_by_a_plain_zenoh_subscriber(tmp_path):
    watch_port, run_port = free_port(), free_port()
    config = tmp_path / "status.toml"
    config.write_text(f'[status]\nlisten = ["{loopback(run_port)}"]\n'
                      f'connect = ["{loopback(watch_port)}"]\n')
    session = listening_plain_session(watch_port)
    try:
        got, sub = collect(session, "malc/**")
        result = run_malc("run", str(config), "--fast", "--trials", "2", "--json",
                          "--logs", str(tmp_path / "logs"), timeout=300)
        assert result.returncode in (0, 1), result.stderr
        last = json.loads(result.stdout.splitlines()[-1])
        wait_for(lambda: any(m.get("trial") == last["trials"] - 1 and "ticks" in m
                             for _, m in got))
        sub.undeclare()
    finally:
        session.close()
    status = [m for key, m in got if key == "malc/arm1/status"]
    states = [m["state"] for m in status]
    assert {"resetting", "running"} <= set(states) and set(states) <= set(STATES)
    ends = [m for m in status if "ticks" in m]
    assert [m["trial"] for m in ends][-1] == 1
    assert all(SUMMARY_FIELDS <= m.keys() and m["run_id"] == last["run"] for m in ends)
    assert any(key == "malc/arm1/telemetry" for key, _ in got)


def test_malc_run_with_a_taken_status_port_exits_2_before_anything_moves(tmp_path, port):
    config = tmp_path / "status.toml"
    config.write_text(f'[status]\nlisten = ["{loopback(port)}"]\n')
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", port))
        holder.listen()
        result = run_malc("run", str(config), "--fast", "--logs", str(tmp_path / "logs"),
                          timeout=120)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "in use" in result.stderr
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


def test_status_probe_measures_both_sides_with_a_real_subscriber():
    from runtime.bench.status_path import status_probe

    result = status_probe(seconds=1.0, rounds=2, priority=0)
    assert result["subscriber"] is True  # a malc monitor process was connected and matched
    # 1 s over 2 rounds of off and on: 250 ticks per play, two plays per side.
    for side in ("off", "on"):
        stats = result[side]
        assert stats["ticks"] == 500, stats
        # The real-time clock never wakes before a deadline (lateness >= 0), and the loop
        # really waited: a lateness of a whole period at the median would be a broken clock.
        assert stats["lateness_p50_us"] >= 0 and stats["lateness_p50_us"] < 1000, stats
    delta = result["on"]["lateness_p99_us"] - result["off"]["lateness_p99_us"]
    assert result["p99_delta_us"] == pytest.approx(delta, abs=1e-3)
    # One telemetry sample holds the GIL for microseconds, not for a tick.
    assert 0 < result["sample_cost"]["sample_p50_us"] < 200


def test_learning_events_and_the_error_trend_reach_a_plain_zenoh_subscriber(tmp_path):
    """A refused plan and its fallback (runtime.learning.guard) are published, with the trial
    summary."""
    watch_port, run_port = free_port(), free_port()
    config = tmp_path / "status.toml"
    config.write_text(f'[status]\nlisten = ["{loopback(run_port)}"]\n'
                      f'connect = ["{loopback(watch_port)}"]\n'
                      "[learning]\nmax_drift_deg = 1.0\n")
    session = listening_plain_session(watch_port)
    try:
        got, sub = collect(session, "malc/**")
        result = run_malc("run", str(config), "--fast", "--json", "--forever", "--trials", "3",
                          "--logs", str(tmp_path / "logs"), timeout=300)
        assert result.returncode == 0, result.stderr
        wait_for(lambda: any(m.get("trial") == 2 and "ticks" in m for _, m in got))
        sub.undeclare()
    finally:
        session.close()
    status = [m for key, m in got if key == "malc/arm1/status"]
    events = [m for m in status if "learning_event" in m]
    assert [(m["learning_event"]["event"], m["learning_event"]["trial"]) for m in events] == [
        ("fallback", 1), ("fallback", 2)]
    assert all(m["state"] == "learning" and "max_error" in m for m in events)
    ends = [m for m in status if "ticks" in m]
    trend = {"plan_source", "plan_from_trial", "best_trial", "worse_trials", "error_ratio",
             "saturated", "saturated_ticks", "peak_feedforward", "reference_drift"}
    assert trend <= ends[-1].keys() and ends[-1]["plan_source"] == "fallback"
