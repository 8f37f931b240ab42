"""The raw frame log, read back by python-can's own readers (the formats are python-can's)."""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import time
import uuid

import can
import pytest

from drivers.can.framelog import FrameLog, RecordingBus
from drivers.can.mit import ENTER_MOTOR_MODE, EXIT_MOTOR_MODE
from runtime.cli.dbc import main as dbc_main
from tests.helpers.can_runs import can_config, malc_run


def buses():
    channel = f"framelog-{uuid.uuid4().hex[:8]}"
    inner = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    peer = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    return channel, inner, peer


@pytest.mark.parametrize("suffix", [".log", ".asc"])
def test_every_frame_sent_and_received_is_in_the_trial_it_happened_in(tmp_path, suffix):
    channel, inner, peer = buses()
    log = FrameLog(channel)
    bus = RecordingBus(inner, log)
    files = [tmp_path / f"trial-{k:04d}.can{suffix}" for k in range(2)]
    try:
        log.rotate(open(files[0], "w", encoding="ascii"), files[0].name)
        command = can.Message(arbitration_id=1, data=bytes(8), is_extended_id=False)
        for k in range(3):
            command.data[0] = k  # the driver reuses its messages: the log keeps what was sent
            bus.send(command)
            peer.send(can.Message(arbitration_id=0, data=bytes([1, k, 0, 0, 0, 0]),
                                  is_extended_id=False))
            reply = bus.recv(timeout=1.0)
            assert reply is not None and reply.data[1] == k
        log.rotate(open(files[1], "w", encoding="ascii"), files[1].name)
        bus.send(can.Message(arbitration_id=0x7F0, data=bytes.fromhex("FFFFFFFFFFFFFFFC"),
                             is_extended_id=False))
    finally:
        bus.shutdown()
        log.close()
        peer.shutdown()
    assert log.fault is None and log.frames == 7
    first = list(can.LogReader(files[0]))
    assert [(m.arbitration_id, m.is_rx, bytes(m.data)) for m in first] == [
        (i, rx, data) for k in range(3) for i, rx, data in (
            (1, False, bytes([k]) + bytes(7)), (0, True, bytes([1, k, 0, 0, 0, 0])))
    ]
    times = [m.timestamp for m in first]
    assert times == sorted(times)
    if suffix == ".log":  # candump's absolute times (ASC counts from the file's start)
        assert abs(times[0] - time.time()) < 60
    (special,) = can.LogReader(files[1])
    assert special.arbitration_id == 0x7F0 and bytes(special.data).hex() == "fffffffffffffffc"
    if suffix == ".log":  # candump's own line, channel included
        assert files[1].read_text().split()[1:] == [channel, "7F0#FFFFFFFFFFFFFFFC", "T"]


def test_a_format_python_can_cannot_write_here_is_refused_at_once(tmp_path):
    log = FrameLog("can0")
    try:
        with open(tmp_path / "x.mf4", "w") as file, pytest.raises(ValueError, match="mf4"):
            log.rotate(file, "x.mf4")
    finally:
        log.close()


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full on this host")
def test_a_full_disk_is_reported_once_and_the_sender_goes_on():
    faults = []
    channel, inner, peer = buses()
    log = FrameLog(channel, on_fault=faults.append)
    bus = RecordingBus(inner, log)
    try:
        log.rotate(open("/dev/full", "w", encoding="ascii", buffering=1), "full.log")
        for _ in range(50):
            bus.send(can.Message(arbitration_id=1, data=bytes(8), is_extended_id=False))
        assert peer.recv(timeout=1.0) is not None  # the frames still go out
    finally:
        bus.shutdown()
        log.close()
        peer.shutdown()
    assert len(faults) == 1 and "No space left on device" in faults[0]
    assert log.fault == faults[0]


def test_a_run_writes_every_trials_frames_beside_its_file_readable_by_python_can(tmp_path):
    config = can_config(tmp_path, '[logs]\ncan_frames = "log"\n')
    code, lines, stderr = malc_run(tmp_path, str(config), "--fast", "--trials", "2")
    assert code == 0, stderr
    (run_dir,) = (tmp_path / "logs").iterdir()
    assert sorted(p.name for p in run_dir.glob("trial-*")) == [
        "trial-0000.can.log", "trial-0000.mcap", "trial-0001.can.log", "trial-0001.mcap"]
    first, last = (list(can.LogReader(run_dir / f"trial-{k:04d}.can.log")) for k in (0, 1))
    sent = [m for m in first if not m.is_rx]
    # The run's first frames are the enable sequence, motor by motor: a zero command (what the
    # motor will hold), then ENTER_MOTOR_MODE.
    zero = bytes.fromhex("7FFF7FF0000007FF")
    assert [(m.arbitration_id, bytes(m.data)) for m in sent[:4]] == [
        (1, zero), (2, zero), (1, ENTER_MOTOR_MODE), (2, ENTER_MOTOR_MODE)]
    # Every tick of each trial sent one command to each motor, and the replies came back.
    ticks = [line["ticks"] for line in lines if "trial" in line]
    for frames, n in ((first, ticks[0]), (last, ticks[1])):
        commands = [m for m in frames if not m.is_rx and m.arbitration_id == 1]
        replies = [m for m in frames if m.is_rx and m.arbitration_id == 0]
        assert len(commands) > n and len(replies) > 2 * n
    # The last file ends with the release: exit motor mode, then the zero command, per motor.
    tail = [(m.arbitration_id, bytes(m.data)) for m in last if not m.is_rx][-4:]
    assert tail == [(1, EXIT_MOTOR_MODE), (2, EXIT_MOTOR_MODE), (1, zero), (2, zero)]
    # And the DBC that malc dbc writes for this config decodes every reply in it.
    cantools = pytest.importorskip("cantools")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        dbc_main(argparse.Namespace(config=str(config)))
    db = cantools.database.load_string(out.getvalue(), database_format="dbc")
    for m in last:
        if m.is_rx:
            decoded = db.decode_message(m.arbitration_id, bytes(m.data))
            motor = decoded["MotorId"]
            assert abs(decoded[f"Position_{motor}"]) < 3.2


def test_a_frame_log_needs_a_can_driver_and_logs(tmp_path):
    sim = tmp_path / "sim.toml"
    sim.write_text('[logs]\ncan_frames = "log"\n')
    code, _, stderr = malc_run(tmp_path, str(sim), "--fast", "--trials", "1")
    assert code == 2 and stderr.strip().splitlines() == [
        "malc: error: logs.can_frames: driver 'sim' has no CAN bus to record "
        "(the CAN drivers have)"]
    config = can_config(tmp_path, '[logs]\ncan_frames = "log"\nenabled = false\n')
    code, _, stderr = malc_run(tmp_path, str(config), "--fast", "--trials", "1")
    assert code == 2 and "logs.can_frames: needs logs.enabled" in stderr


def test_a_recorded_bus_is_still_the_emulators_for_drills():
    # Fault drills reach the emulator through the driver (driver.emulator.set_silent, ...):
    # the recording bus in between must not hide it.
    from runtime.config import load_config
    from runtime.control.hardware import build_driver

    config = load_config("can-emulated").replace(
        **{"driver.mit_can.channel": f"drill-{uuid.uuid4().hex[:8]}"})
    driver = build_driver(config)
    log = FrameLog("drill")
    driver.frame_log = log
    try:
        with driver:
            assert isinstance(driver.can_buses[0], RecordingBus) and driver.emulator is not None
    finally:
        log.close()
