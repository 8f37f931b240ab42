"""The emulated motors in a process of their own: ``malc emulate`` serving the ``mit-can``
driver of another process over ``malc-local`` (hardware in the loop across processes).

In lockstep the run through the other process is the in-process run, bit for bit (the same
physics, commands and replies; dropped replies drawn from the same seed); in real time it
converges as a real-time run does. Every test has its own channels, and stops the processes
it starts by their PID.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.base import JointCommand, JointState
from drivers.can.config import MitCanConfig
from drivers.can.emulator import MotorEmulator, RotorPlant, SharedArm
from drivers.can.mapping import JointMapping
from drivers.can.mit import ENTER_MOTOR_MODE, pack_command
from runtime.config import load_config
from runtime.control.hardware import build_driver
from runtime.paths import desired_path
from tests.helpers.can_runs import malc_run


def tag() -> str:
    return uuid.uuid4().hex[:10]


def write_config(tmp_path: Path, name: str = "can-emulated", **changes: object) -> Path:
    """A packaged config with ``changes``, written out (``malc config``'s TOML), on channels of
    its own."""
    if name == "iiwa-can-emulated":
        changes.setdefault("driver.mit_can.buses", [
            {"channel": f"iw-{tag()}", "motor_ids": [1, 2, 3, 4]},
            {"channel": f"iw-{tag()}", "motor_ids": [1, 2, 3]}])
    else:
        changes.setdefault("driver.mit_can.channel", f"ce-{tag()}")
    path = tmp_path / f"{name}-{tag()}.toml"
    path.write_text(load_config(name).replace(**changes).to_toml(), encoding="utf-8")
    return path


@contextlib.contextmanager
def emulating(config: Path | str, *args: str) -> Iterator[tuple[subprocess.Popen, list[str]]]:
    """``malc emulate config args`` until it says how to drive it; its two first lines. Stopped
    with SIGINT at the end (killed if that does not stop it), by its PID."""
    proc = subprocess.Popen([sys.executable, "-m", "runtime", "emulate", str(config), *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        lines = [proc.stderr.readline(), proc.stderr.readline()]
        assert "drive them with" in lines[1], "".join(lines) + proc.stderr.read()
        yield proc, lines
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(30)


def without_run_ids(lines: list[dict]) -> list[dict]:
    return [{k: v for k, v in line.items() if k not in ("run_id", "run", "log_dir")}
            for line in lines]


# -- lockstep: the same run as in process ---------------------------------------------------------


def test_a_lockstep_run_through_malc_emulate_is_the_in_process_run_bit_for_bit(tmp_path):
    """5 % of replies dropped (seeded) by the emulator in the other process, counted by the
    driver in this one, and the trials' errors equal to the last bit."""
    config = write_config(tmp_path, **{"driver.mit_can.faults.drop": 0.05,
                                       "driver.mit_can.faults.seed": 3})
    code, in_process, err = malc_run(tmp_path, str(config), "--trials", "3")
    assert code == 0, err
    with emulating(config) as (proc, lines):
        assert "lockstep" in lines[0] and "malc-local:ce-" in lines[0]
        assert lines[1].strip() == (
            f"malc emulate: drive them with: malc run {config} --interface malc-local")
        code, across, err = malc_run(tmp_path, str(config), "--interface", "malc-local",
                                     "--trials", "3")
        assert proc.poll() is None  # serves on after the run left
    assert code == 0, err
    assert "driver mit-can on malc-local:ce-" in err
    assert without_run_ids(across) == without_run_ids(in_process)
    trials = across[:-1]
    assert len(trials) == 3 and max(trials[-1]["max_error"]) < max(trials[0]["max_error"])
    assert sum(t["missed_replies"] for t in trials) >= 0.03 * 2 * 1001 * 3


def test_seven_motors_on_two_buses_read_the_same_states_through_another_process(tmp_path):
    """The iiwa's 7 geared, mapped motors on 2 buses, one arm behind both in the emulator's
    process: 400 ticks of the same commands give the same states as the in-process emulator."""
    config = write_config(tmp_path, "iiwa-can-emulated")
    cfg = load_config(str(config))
    start = desired_path(cfg).start.tolist()
    ticks = 400

    def states(driver) -> np.ndarray:
        seen = np.zeros((ticks, 7))
        state = JointState.zeros(7)
        kp = np.asarray(cfg.reset.kp, float)
        kd = np.asarray(cfg.reset.kd, float)
        with driver:
            driver.enable()
            for k in range(ticks):
                target = np.asarray(start) + 0.1 * np.sin(2 * np.pi * k / ticks)
                driver.write(JointCommand(target, np.zeros(7), kp, kd, np.zeros(7)))
                driver.read(state)
                seen[k] = state.q
            assert driver.missed_replies == 0
        return seen

    in_process = states(build_driver(cfg, start=start))
    across_cfg = cfg.replace(**{"driver.mit_can.emulator": False, "driver.mit_can.buses": [
        {"interface": "malc-local", "channel": bus.channel, "motor_ids": bus.motor_ids}
        for bus in cfg.driver.settings.buses]})
    with emulating(config) as (_, lines):
        assert lines[0].count("malc-local:iw-") == 2
        across = states(build_driver(across_cfg, start=start))
    np.testing.assert_array_equal(across, in_process)
    assert np.ptp(across, axis=0).max() > 0.05  # the arm moved


def test_a_silent_motor_in_the_other_process_aborts_the_run_naming_it(tmp_path):
    config = write_config(tmp_path, **{"driver.mit_can.faults.silent": [2]})
    channel = load_config(str(config)).driver.settings.channel
    with emulating(config):
        code, lines, err = malc_run(tmp_path, str(config), "--interface", "malc-local")
    assert code == 3
    assert f"motor 2 (id 0x002) on malc-local:{channel} does not answer" in err
    assert "Traceback" not in err and lines[-1]["trials"] == 0


def test_a_lockstep_run_against_motors_on_their_own_clock_is_refused_in_one_line(tmp_path):
    config = write_config(tmp_path)
    channel = load_config(str(config)).driver.settings.channel
    with emulating(config, "--mode", "realtime", "--priority", "0") as (_, lines):
        assert "real time at 1000 Hz, normal scheduling" in lines[0]
        assert lines[1].strip().endswith('(with loop.clock = "realtime" in the config)')
        code, _, err = malc_run(tmp_path, str(config), "--interface", "malc-local", "--fast")
    assert code == 2
    assert err.strip().splitlines()[-1] == (
        f"malc: error: loop.clock: 'lockstep' on malc-local:{channel}, whose motors run on "
        "their own clock (malc emulate --mode realtime): serve them with --mode lockstep, or "
        "run with loop.clock = 'realtime'")


# -- real time ------------------------------------------------------------------------------------


def test_a_real_time_run_converges_through_the_other_process(tmp_path):
    """The emulator on its own clock in its own process, the loop at 1 kHz in this one: the
    first trial tracks as a real-time run does (the lockstep run's first trial errs 19.3 and
    13.8 deg). A loaded host is allowed its missed replies and late ticks, and its stalls
    between trials. malc sends no command between a trial's last tick and the reset's first
    (it logs and learns then); on a loaded host that gap can pass the emulated firmware's
    100 ms command timeout, whose zeroed command lets the vertical arm fall, most likely what a
    CI run met ("trial 1 reset: reset move: tick 1: shoulder: tracking error 0.6236 outside
    envelope": 0.6 rad is a quarter second of falling, and the reset is planned from the last
    reply before it). With the timeout off the motors hold their last command, as firmware
    without one does."""
    config = write_config(tmp_path, **{
        "loop.clock": "realtime", "driver.mit_can.emulator_mode": "realtime",
        "loop.overrun_budget": 100_000, "driver.mit_can.max_missed": 1000,
        "driver.mit_can.max_late_fraction": 1.0, "driver.mit_can.command_timeout_ms": 0})
    with emulating(config) as (_, lines):
        assert "real time at 1000 Hz" in lines[0]
        code, out, err = malc_run(tmp_path, str(config), "--interface", "malc-local",
                                  "--trials", "2")
    assert code == 0, err
    trials = out[:-1]
    assert len(trials) == 2 and not any(t["aborted"] for t in trials)
    assert all(np.degrees(e) < 25.0 for e in trials[0]["max_error"]), trials[0]["max_error"]
    assert trials[0]["missed_replies"] < 0.2 * 2 * trials[0]["ticks"]


def test_a_real_time_arm_is_parked_while_no_motor_is_in_motor_mode():
    """``malc emulate``'s real-time arm (``SharedArm(park=True)``) holds still, at rest, where
    it is while nobody drives it, and moves as soon as a motor enters motor mode."""
    channel = f"pk-{tag()}"
    plant = RotorPlant(1, 1e-3, inertia=0.01)
    plant.reset_state(np.array([0.3]), np.array([2.0]))  # moving when the host goes away
    arm = SharedArm(plant, JointMapping.of(MitCanConfig(), 1), [slice(0, 1)], mode="realtime",
                    park=True)
    emulator = MotorEmulator(can.Bus(interface="virtual", channel=channel), [1], ["AK80-9"],
                             arm.views[0], mode="realtime", command_timeout_s=0)
    host = can.Bus(interface="virtual", channel=channel)
    with emulator:
        try:
            time.sleep(0.2)
            q, qd, _ = arm.joint_state()
            assert arm.parked and arm.ticks > 0
            assert q[0] == 0.3 and qd[0] == 0.0
            host.send(can.Message(arbitration_id=1, data=ENTER_MOTOR_MODE, is_extended_id=False))
            host.send(can.Message(arbitration_id=1, data=pack_command(1.0, 0, 20, 1, 0, "AK80-9"),
                                  is_extended_id=False))
            end = time.monotonic() + 30
            while arm.joint_state()[0][0] < 0.9 and time.monotonic() < end:
                time.sleep(0.01)
            assert not arm.parked and arm.joint_state()[0][0] >= 0.9
        finally:
            host.shutdown()


# -- the command ----------------------------------------------------------------------------------


def test_emulate_stops_cleanly_on_sigint_and_names_what_it_served(tmp_path):
    config = write_config(tmp_path, "iiwa-can-emulated")
    with emulating(config) as (proc, lines):
        channels = [bus.channel for bus in load_config(str(config)).driver.settings.buses]
        assert lines[0].startswith(
            f"malc emulate: motors 1 (AK10-9), 2 (AK10-9), 3 (AK80-9), 4 (AK80-9) on "
            f"malc-local:{channels[0]}; motors 1 (AK60-6), 2 (AK60-6), 3 (AK80-6) on "
            f"malc-local:{channels[1]}, replies on 0x000, lockstep")
        assert lines[1].strip() == (
            f"malc emulate: drive them with: malc run {config} --interface malc-local")
        bus = can.Bus(interface="malc-local", channel=channels[1])
        try:
            assert [lockstep for *_, lockstep in bus.nodes] == [True]  # the emulator's node
        finally:
            bus.shutdown()
        proc.send_signal(signal.SIGINT)
        rest = proc.stderr.read()
        assert proc.wait(30) == 130
    assert rest.startswith("malc emulate: stopped after 0 ticks")
    assert "Traceback" not in rest


@pytest.mark.parametrize("args, message", [
    (["--mode", "lockstep", "--interface", "socketcan"],
     "emulate: --mode lockstep needs interface malc-local on every bus, not socketcan:vcan0"),
    (["--priority", "120"], "emulate: --priority: 120 is outside 0..99"),
    (["--channel", "bad/name"], "emulate: cannot open CAN bus malc-local:bad/name: malc-local: "
                                "channel 'bad/name': use 1-64 letters"),
])
def test_bad_emulate_input_is_one_line_and_exit_2(malc, args, message):
    done = malc("emulate", "can-emulated", *args, timeout=120)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"malc: error: {message}"), done.stderr


def test_the_emulator_process_outlives_runs_and_a_killed_run_leaves_it_serving(tmp_path):
    config = write_config(tmp_path)
    cfg = load_config(str(config)).replace(**{
        "driver.mit_can.emulator": False, "driver.mit_can.interface": "malc-local"})
    code = ("import sys, can\n"
            "bus = can.Bus(interface='malc-local', channel=sys.argv[1])\n"
            "bus.send(can.Message(arbitration_id=1, data=bytes(8), is_extended_id=False))\n"
            "print('sent', flush=True)\n"
            "sys.stdin.readline()\n")
    with emulating(config) as (proc, _):
        killed = subprocess.Popen([sys.executable, "-c", code, cfg.driver.settings.channel],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            assert killed.stdout.readline().strip() == "sent"
        finally:
            os.kill(killed.pid, signal.SIGKILL)
            killed.wait(30)
        with build_driver(cfg) as driver:
            driver.enable()  # every motor answers: the killed node's leaving broke nothing
            assert driver.missed_replies == 0
        assert proc.poll() is None
