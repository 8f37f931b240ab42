"""``malc monitor``: the picture of several arms, live and once, from real daemon processes."""

from __future__ import annotations

import argparse
import io
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from runtime.config import StatusConfig, load_config
from runtime.logs.reader import RunLog, TrialLog
from runtime.status.monitor import (
    JOIN_S,
    LOSS_WINDOW_S,
    REJOIN_S,
    ChangePrinter,
    Picture,
    format_router,
    format_row,
    main_monitor,
    monitor_session,
    watch,
)
from runtime.status.publisher import StatusPublisher
from runtime.status.replay import publish_run
from runtime.trial import TrialSummary
from tests.helpers.malc import run_malc
from tests.helpers.status_records import listening_plain_session, make_record
from tests.helpers.zenoh_sessions import SUMMARY, daemon, free_port, loopback, wait_for


def test_once_json_sees_two_arms_at_once():
    ports = free_port(), free_port()
    with daemon("left", ports[0]), daemon("right", ports[1], {**SUMMARY, "converged": True}):
        result = run_malc("monitor", "--once", "--json", "--connect", loopback(ports[0]),
                          "--connect", loopback(ports[1]), "--timeout", "3", timeout=30)
    assert result.returncode == 0, result.stderr
    rows = [json.loads(line) for line in result.stdout.splitlines()]
    assert [r["arm"] for r in rows] == ["left", "right"]
    for row in rows:
        assert row["alive"] is True and row["state"] == "learning" and row["trial"] == 3
        assert row["max_error_deg"] == pytest.approx([0.573, 1.146], abs=1e-3)
        assert row["lateness_p99_us"] == 2.5 and row["overruns"] == 2
        assert 0 <= row["age_s"] < 30
    assert [r["converged"] for r in rows] == [False, True]


def test_once_prints_a_table_for_people():
    port = free_port()
    with daemon("arm1", port, {**SUMMARY, "task": "pick"}):
        result = run_malc("monitor", "--once", "--connect", loopback(port), timeout=30)
    assert result.returncode == 0, result.stderr
    header, row = result.stdout.splitlines()
    assert header.split()[:4] == ["ARM", "STATE", "TASK", "TRIAL"]
    assert row.split()[:7] == ["arm1", "learning", "pick", "3", "0.573", "1.146", "no"]
    assert "alive" in row


def test_once_with_nothing_there_exits_1_in_one_line_that_says_what_to_do():
    port = free_port()
    result = run_malc("monitor", "--once", "--connect", loopback(port), "--timeout", "0.3",
                      timeout=30)
    assert result.returncode == 1
    assert result.stdout == "" and result.stderr.count("\n") == 1
    assert result.stderr == (
        f"malc monitor: no arm answered on {loopback(port)} within 0.3 s: start one (malc run "
        f"CONFIG; its first line names its status endpoint), give a daemon that is starting "
        f"longer (--timeout S), or name another endpoint (--connect tcp/HOST:PORT)\n")


# A daemon that is slow to start: its port opens seconds after it was started (a ``malc run``
# sets up its arm first), then it learns.
SLOW_DAEMON = """
import json, sys, time
from runtime.config import StatusConfig
from runtime.status.publisher import StatusPublisher
arm, endpoint, summary = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
time.sleep(3.0)
publisher = StatusPublisher(StatusConfig(listen=[endpoint], lease_ms=1000), arm)
publisher.publish_state("learning", {**summary, "arm": arm})
sys.stdin.read()
publisher.close()
"""


def test_once_waits_for_a_daemon_that_starts_after_it():
    """The tour's race: the daemon takes seconds to start, the monitor is asked at once. Here
    the daemon's port opens 5 s after the monitor started (later on a loaded host); ``--once``
    keeps trying its endpoint and returns once the daemon answers, not at its timeout."""
    port = free_port()
    began = time.monotonic()
    monitor = subprocess.Popen(
        [sys.executable, "-m", "runtime", "monitor", "--once", "--json", "--connect",
         loopback(port), "--timeout", "120"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    slow = None
    try:
        time.sleep(2.0)
        slow = subprocess.Popen(
            [sys.executable, "-c", SLOW_DAEMON, "late", loopback(port), json.dumps(SUMMARY)],
            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        stdout, stderr = monitor.communicate(timeout=110)
    finally:
        for process in (monitor, slow):
            if process is not None and process.poll() is None:
                process.kill()
                process.wait()
    assert monitor.returncode == 0, stderr
    (row,) = [json.loads(line) for line in stdout.splitlines()]
    assert row["arm"] == "late" and row["state"] in ("idle", "learning") and row["alive"]
    assert time.monotonic() - began < 100  # it answered once the daemon did


def test_the_monitor_asks_again_for_a_port_not_up_yet_every_second_at_most():
    from runtime.status.session import monitor_config

    retry = json.loads(monitor_config(None).get_json("connect/retry"))
    assert retry["period_max_ms"] <= 1000 and retry["period_init_ms"] <= retry["period_max_ms"]


@pytest.mark.parametrize("args", [["--connect", "localhost:7447"], ["--timeout", "0"]])
def test_bad_arguments_exit_2_in_one_line(args):
    result = run_malc("monitor", "--once", *args, timeout=30)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr


class JsonLines:
    """The JSON lines a process prints, read by a thread (a buffered pipe defeats select)."""

    def __init__(self, process: subprocess.Popen) -> None:
        self.lines: queue.Queue[dict] = queue.Queue()
        self.thread = threading.Thread(target=self._read, args=(process.stdout,), daemon=True)
        self.thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.put(json.loads(line))

    def until(self, condition, timeout: float = 10.0) -> list[dict]:
        """Lines until ``condition(lines)`` holds (AssertionError after ``timeout``)."""
        got: list[dict] = []
        deadline = time.monotonic() + timeout
        while not condition(got):
            try:
                got.append(self.lines.get(timeout=max(deadline - time.monotonic(), 0.001)))
            except queue.Empty:
                raise AssertionError(f"monitor said only {got}") from None
        return got


def test_live_monitor_shows_a_killed_daemon_gone_within_a_second():
    ports = free_port(), free_port()
    with daemon("arm1", ports[0]) as first, daemon("arm2", ports[1]):
        monitor = subprocess.Popen(
            [sys.executable, "-m", "runtime", "monitor", "--json",
             "--connect", loopback(ports[0]), "--connect", loopback(ports[1])],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=os.environ.copy(),
        )
        try:
            def seen(lines, arm, alive):
                return any(r["arm"] == arm and r["alive"] is alive and r["state"] for r in lines)

            output = JsonLines(monitor)
            output.until(lambda ls: seen(ls, "arm1", True) and seen(ls, "arm2", True))
            first.send_signal(signal.SIGKILL)
            killed = time.monotonic()
            lines = output.until(lambda ls: seen(ls, "arm1", False))
            assert time.monotonic() - killed < 1.5
            assert not seen(lines, "arm2", False)  # the other arm is unaffected
            monitor.send_signal(signal.SIGTERM)
            assert monitor.wait(timeout=10) == 130
        finally:
            if monitor.poll() is None:
                monitor.kill()
            monitor.wait(timeout=10)
            monitor.stdout.close()
            monitor.stderr.close()


def test_watch_follows_states_and_telemetry_of_a_running_trial():
    port = free_port()
    config = StatusConfig(listen=[loopback(port)], telemetry_hz=100.0)
    out = io.StringIO()
    stop = threading.Event()
    with StatusPublisher(config, "arm1") as publisher, monitor_session([loopback(port)]) as s:
        picture = Picture()
        thread = threading.Thread(
            target=watch, args=(s, picture, out), kwargs={"as_json": True, "until": stop.is_set})
        thread.start()
        try:
            wait_for(lambda: "arm1" in picture.arms and picture.arms["arm1"].alive)
            record = make_record(1001, trial=5)
            record.q[:] = record.desired.q - 0.01
            publisher.publish_state("running", trial=4, max_error=[0.1, 0.2])
            publisher.start_telemetry(record)
            record.progress[0] = 500
            wait_for(lambda: '"tick": 499' in out.getvalue())  # printed at the next redraw
            publisher.stop_telemetry()
        finally:
            stop.set()
            thread.join(timeout=5)
    rows = [json.loads(line) for line in out.getvalue().splitlines()]
    running = [r for r in rows if r["state"] == "running"]
    assert running and running[-1]["trial"] == 4
    assert running[-1]["max_error_deg"] == pytest.approx([5.730, 11.459], abs=1e-3)
    live = running[-1]["running"]
    assert live["trial"] == 5 and live["tick"] == 499 and live["ticks"] == 1001
    assert live["max_error_deg"] == pytest.approx([0.573, 0.573], abs=1e-3)
    assert "running 49%" in format_row(running[-1])


def test_rows_say_gone_replay_and_unknowns():
    picture = Picture()
    now = time.time_ns()
    message = {"arm": "a", "state": "stopped", "time_ns": now - 2_000_000_000, "replay": True}
    picture.on_status("malc/a/status", json.dumps(message).encode())
    picture.on_status("other/a/status", b"{}")  # not under the prefix: ignored
    picture.on_status("malc/b/status", b"not json")  # ignored, no crash
    (row,) = picture.rows(now)
    assert row["alive"] is False and row["age_s"] == 2.0 and row["trial"] is None
    cells = format_row(row).split()
    assert cells[:3] == ["a", "stopped", "(replay)"] and "gone" in cells and "-" in cells


def test_telemetry_is_read_as_its_type_and_a_message_missing_a_field_is_heard_not_shown():
    from runtime.status.telemetry import Telemetry

    picture = Picture()
    now = time.time_ns()
    picture.on_status("malc/a/status", json.dumps(
        {"arm": "a", "state": "running", "time_ns": now, "trial": 2}).encode())
    sample = Telemetry.encode(
        arm="a", trial=3, task="place", tick=99, ticks=200, t=0.099, time_ns=now, q=[0.0],
        qd=[0.0],
        tau=[0.0], q_desired=[0.0], error=[0.0], max_error=[0.01], overruns=0,
        lateness_max_ns=0)
    picture.on_telemetry("malc/a/telemetry", sample, now)
    (row,) = picture.rows(now)
    assert row["running"] == {"trial": 3, "task": "place", "tick": 99, "ticks": 200,
                              "max_error_deg": [0.573]}
    # The task playing now, though the last ended trial (its row's) was another's.
    assert format_row(row).split()[1:4] == ["running", "50%", "place"]
    partial = json.loads(sample)
    del partial["ticks"]  # not malc's telemetry: the progress it shows stays the last good one
    partial["tick"] = 150
    picture.on_telemetry("malc/a/telemetry", json.dumps(partial).encode(), now + 10**9)
    (row,) = picture.rows(now + 10**9)
    assert row["running"]["tick"] == 99 and row["age_s"] == 0.0


def test_a_trial_aborted_before_its_first_tick_shows_its_unknown_error_as_a_dash():
    """Its summary's max_error is null per joint (no tick, no error): the row says so."""
    picture = Picture()
    now = time.time_ns()
    picture.on_status("malc/a/status", json.dumps(
        {"arm": "a", "state": "aborted", "time_ns": now, "trial": 0,
         "max_error": [None, 0.01]}).encode())
    (row,) = picture.rows(now)
    assert row["max_error_deg"] == [None, 0.573]
    assert format_row(row).split()[4:6] == ["-", "0.573"]


def test_main_monitor_once_in_process_counts_arms():
    port = free_port()
    with daemon("solo", port):
        out = io.StringIO()
        assert main_monitor([loopback(port)], once=True, as_json=True, timeout=3.0, out=out) == 0
    assert [json.loads(line)["arm"] for line in out.getvalue().splitlines()] == ["solo"]


def test_replay_publish_republishes_a_logged_run_at_its_real_pace(tmp_path):
    """A hand-built RunLog of two 0.3 s trials 0.4 s apart, the second never finished."""
    listen, replay_port = free_port(), free_port()
    config = load_config("default").replace(**{
        "arm.name": "arm7",
        "status.listen": [loopback(replay_port)],
        "status.connect": [loopback(listen)],  # the replay connects to the watcher below
        "status.telemetry_hz": 50.0,
    })
    trials = []
    start_ns = 1_000_000_000_000
    for index in range(2):
        record = make_record(301, trial=index)
        record.q[:] = record.desired.q - 0.01 * (index + 1)
        record.actual_ns[:] = start_ns + np.arange(301) * 1_000_000
        record.progress[0] = 301 if index == 0 else 200  # trial 1 was cut short
        start_ns = int(record.actual_ns[-1]) + 400_000_000
        summary = TrialSummary.of(record, run_id="r7", arm="arm7", trial=index, law="mac",
                                  tolerance=0.1) if index == 0 else None
        trials.append(TrialLog(path=tmp_path / f"trial-{index:04d}.mcap", trial=index,
                               summary=summary, metadata={}, record=record,
                               recovered=summary is None))
    run = RunLog(run_dir=tmp_path, run_json={"run_id": "r7"}, config=config, trials=trials)

    got: list[tuple[float, str, dict]] = []
    watcher = listening_plain_session(listen)
    try:
        sub = watcher.declare_subscriber("malc/arm7/*", lambda s: got.append(
            (time.monotonic(), str(s.key_expr), json.loads(s.payload.to_bytes()))))
        began = time.monotonic()
        assert publish_run(run, argparse.Namespace(json=False)) == 0
        took = time.monotonic() - began
        # Every status and the cut trial's last telemetry sample in: the two keys are not
        # ordered (telemetry goes at a lower priority, so the final status can overtake it).
        wait_for(lambda: [m.get("state") for _, _, m in got].count("stopped") == 2
                 and any(m.get("trial") == 1 and m.get("tick") == 199 for _, _, m in got))
        sub.undeclare()
    finally:
        watcher.close()
    status = [(t, m) for t, key, m in got if key.endswith("/status")]
    telemetry = [m for _, key, m in got if key.endswith("/telemetry")]
    assert [m["state"] for _, m in status] == [
        "idle", "resetting", "running", "converged", "resetting", "running", "stopped", "stopped"]
    assert all(m["replay"] is True and m["arm"] == "arm7" for _, m in status)
    assert status[3][1]["trial"] == 0 and status[3][1]["max_error"] == pytest.approx([0.01] * 2)
    assert status[6][1]["trial"] == 1 and status[6][1]["ticks"] == 200
    # Real pace: 0.2 s lead reset, 0.3 s trial, 0.4 s logged gap, 0.2 s of the cut trial.
    assert 1.0 < took < 3.5
    assert status[5][0] - status[4][0] == pytest.approx(0.4, abs=0.15)  # the logged gap
    assert status[3][0] - status[2][0] == pytest.approx(0.3, abs=0.15)  # trial 0 at its pace
    # 0.5 s of trials at 50 Hz, each trial's samples ending on its last logged row.
    assert 15 <= len(telemetry) <= 30
    ends = {m["trial"]: m["tick"] for m in telemetry}
    assert ends == {0: 300, 1: 199}


def test_once_json_sees_two_malc_runs_at_once(tmp_path):
    """Two real-time ``malc run`` processes, each arm on its own port, one monitor for both."""
    ports = {"left": free_port(), "right": free_port()}
    runs = []
    try:
        for arm, port in ports.items():
            config = tmp_path / f"{arm}.toml"
            config.write_text(f'[arm]\nname = "{arm}"\n[status]\nlisten = ["{loopback(port)}"]\n'
                              f'[logs]\ndir = "{tmp_path / "logs"}"\n')
            runs.append(subprocess.Popen(
                [sys.executable, "-m", "runtime", "run", str(config), "--forever"],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True))
        connect = [a for port in ports.values() for a in ("--connect", loopback(port))]

        def both_running() -> list[dict] | None:
            result = run_malc("monitor", "--once", "--json", *connect, timeout=30)
            rows = [json.loads(line) for line in result.stdout.splitlines()]
            alive = {r["arm"] for r in rows if r["alive"] and r["state"] is not None}
            return rows if alive == set(ports) else None

        deadline = time.monotonic() + 60
        rows = both_running()
        while rows is None and time.monotonic() < deadline:
            assert all(run.poll() is None for run in runs), [r.stderr.read() for r in runs]
            time.sleep(0.5)
            rows = both_running()
        assert rows is not None, "the monitor never saw both arms"
        assert [r["arm"] for r in rows] == ["left", "right"]
        assert all(r["state"] in ("idle", "resetting", "running", "learning", "converged")
                   for r in rows)
        for run in runs:
            run.send_signal(signal.SIGTERM)  # a clean stop: the trial ends, the log finishes
        assert [run.wait(timeout=60) for run in runs] == [130, 130]
    finally:
        for run in runs:
            if run.poll() is None:
                run.kill()
            run.wait(timeout=30)
            run.stderr.close()


def test_malc_replay_publish_of_a_real_run(tmp_path):
    watch_port, replay_port = free_port(), free_port()
    config = tmp_path / "run.toml"
    config.write_text(f'[status]\nlisten = ["{loopback(replay_port)}"]\n'
                      f'connect = ["{loopback(watch_port)}"]\n')
    ran = run_malc("run", str(config), "--fast", "--trials", "2", "--no-status", "--json",
                   "--logs", str(tmp_path / "logs"), timeout=300)
    assert ran.returncode == 0, ran.stderr
    log_dir = json.loads(ran.stdout.splitlines()[-1])["log_dir"]

    got: list[dict] = []
    watcher = listening_plain_session(watch_port)
    try:
        sub = watcher.declare_subscriber(
            "malc/arm1/status", lambda s: got.append(json.loads(s.payload.to_bytes())))
        replayed = run_malc("replay", log_dir, "--publish", timeout=120)
        assert replayed.returncode == 0, replayed.stderr
        wait_for(lambda: got and got[-1]["state"] == "stopped")
        sub.undeclare()
    finally:
        watcher.close()
    ends = [m for m in got if m["state"] in ("learning", "converged", "aborted")]
    assert [m["trial"] for m in ends] == [0, 1]
    assert all(m["replay"] is True for m in got)
    logged = [json.loads(line) for line in ran.stdout.splitlines()[:-1]]
    assert [m["max_error"] for m in ends] == [m["max_error"] for m in logged]


def test_replay_of_a_run_without_trials_publishes_idle_then_stopped():
    watch_port = free_port()
    config = load_config("default").replace(**{
        "status.listen": [loopback(free_port())], "status.connect": [loopback(watch_port)]})
    run = RunLog(run_dir=None, run_json={"run_id": "empty"}, config=config, trials=[])
    got: list[str] = []
    watcher = listening_plain_session(watch_port)
    try:
        sub = watcher.declare_subscriber(
            "malc/arm1/status", lambda s: got.append(json.loads(s.payload.to_bytes())["state"]))
        assert publish_run(run, None) == 0
        wait_for(lambda: got == ["idle", "stopped"])
        sub.undeclare()
    finally:
        watcher.close()


def test_arms_behind_a_lost_router_show_lost_then_alive_or_after_rejoin_s_gone():
    picture = Picture()
    picture.on_router("z1", True, "tcp/127.0.0.1:7447")
    for arm in ("a", "b", "c"):
        picture.on_alive(f"malc/{arm}/alive", True)
        picture.on_status(f"malc/{arm}/status", json.dumps(
            {"arm": arm, "state": "learning", "time_ns": time.time_ns()}).encode())
    picture.on_alive("malc/c/alive", False)  # a daemon that died, its router up: gone
    time.sleep(0.6)  # well apart from the router's loss below
    picture.on_alive("malc/a/alive", False)  # went a moment before the router's own event
    picture.on_router("z1", False)
    picture.on_alive("malc/b/alive", False)
    rows = {r["arm"]: r for r in picture.rows()}
    assert {arm: r["alive"] for arm, r in rows.items()} == {"a": None, "b": None, "c": False}
    assert rows["a"]["state"] == "learning"  # the last status is kept
    assert "lost" in format_row(rows["a"]) and "gone" in format_row(rows["c"])
    (router,) = picture.router_rows()
    assert router == {"router": "tcp/127.0.0.1:7447", "zid": "z1", "connected": False}
    assert "LOST" in format_router(router)
    picture.expire(time.monotonic() + 2 * REJOIN_S)  # no router up: nothing can be judged
    assert picture.arms["a"].alive is None
    # Restarted on its endpoint (a new zid): one row, connected; a comes back, b never does.
    picture.on_router("z2", True, "tcp/127.0.0.1:7447")
    picture.on_alive("malc/a/alive", True)
    assert picture.router_rows() == [
        {"router": "tcp/127.0.0.1:7447", "zid": "z2", "connected": True}]
    picture.expire()
    assert (picture.arms["a"].alive, picture.arms["b"].alive) == (True, None)
    picture.expire(time.monotonic() + REJOIN_S + 0.1)
    assert (picture.arms["a"].alive, picture.arms["b"].alive) == (True, False)


def test_the_log_never_prints_gone_for_arms_whose_tokens_went_just_before_their_router():
    """The tokens of a router's arms can go a redraw before the router's own event."""
    picture = Picture()
    printer = ChangePrinter(as_json=True)
    picture.on_router("z1", True, "tcp/127.0.0.1:7447")
    for arm in ("a", "b"):
        picture.on_alive(f"malc/{arm}/alive", True)
        picture.on_status(f"malc/{arm}/status", json.dumps(
            {"arm": arm, "state": "learning", "time_ns": time.time_ns()}).encode())
    assert [json.loads(line).get("alive") for line in printer.lines(picture)] == [
        None, True, True]  # the router's line, then both arms
    picture.on_alive("malc/a/alive", False)
    picture.on_alive("malc/b/alive", False)
    assert printer.lines(picture) == []  # a redraw between the tokens and the router's event
    picture.on_router("z1", False)
    printed = [json.loads(line) for line in printer.lines(picture)]
    assert [(p.get("arm"), p.get("alive"), p.get("connected")) for p in printed] == [
        (None, None, False), ("a", None, None), ("b", None, None)]


def test_the_log_prints_a_daemon_that_died_with_its_router_up_gone_after_the_loss_window():
    picture = Picture()
    printer = ChangePrinter(as_json=False)
    picture.on_router("z1", True, "tcp/127.0.0.1:7447")
    picture.on_alive("malc/a/alive", True)
    picture.on_status("malc/a/status", json.dumps(
        {"arm": "a", "state": "learning", "time_ns": time.time_ns()}).encode())
    assert len(printer.lines(picture)) == 2
    picture.on_alive("malc/a/alive", False)
    assert printer.lines(picture) == []
    (line,) = printer.lines(picture, time.monotonic() + LOSS_WINDOW_S)
    assert line.startswith("a ") and "gone" in line
    assert printer.lines(picture, time.monotonic() + LOSS_WINDOW_S) == []  # printed once


def test_the_log_waits_for_the_token_of_an_arm_first_heard_of_by_its_status():
    """A joining monitor gets the cached statuses and the tokens on separate keys, any order."""
    picture = Picture()
    printer = ChangePrinter(as_json=True)
    for arm in ("a", "b"):
        picture.on_status(f"malc/{arm}/status", json.dumps(
            {"arm": arm, "state": "learning", "time_ns": time.time_ns()}).encode())
    assert printer.lines(picture) == []
    picture.on_alive("malc/a/alive", True)
    assert [json.loads(line)["arm"] for line in printer.lines(picture)] == ["a"]
    # b's token never comes (its daemon died; its status was a router's cache): gone.
    (line,) = printer.lines(picture, time.monotonic() + JOIN_S)
    assert json.loads(line)["arm"] == "b" and json.loads(line)["alive"] is False


def test_a_status_from_a_publishers_cache_ages_from_when_it_was_sent():
    picture = Picture()
    now = time.time_ns()
    picture.on_status("malc/a/status", json.dumps(
        {"arm": "a", "state": "idle", "time_ns": now - 30 * 10**9}).encode(), now)
    picture.on_status("malc/b/status", json.dumps(
        {"arm": "b", "state": "idle", "time_ns": now - 10**8}).encode(), now)
    ages = {r["arm"]: r["age_s"] for r in picture.rows(now)}
    assert ages == {"a": 30.0, "b": 0.0}
