"""The mit-can driver on several CAN buses, and the joint mapping between motors and joints.

Real parts only: the driver, python-can's ``virtual`` buses tapped by python-can listeners, the
motor emulator as a python-can bus of its own with one PyBullet arm behind every bus, python-
can's own log reader for the frame log, and ``malc run`` as a subprocess.
"""

from __future__ import annotations

import io
import select
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import orjson
import pytest

from drivers.base import JointState
from drivers.can.config import CanBusConfig, MitCanConfig
from drivers.can.driver import resolve_bus, with_bus_override
from drivers.can.framelog import FrameLog
from drivers.can.mapping import JointMapping
from drivers.can.mit import ENTER_MOTOR_MODE, EXIT_MOTOR_MODE, pack_command, resolve_model
from drivers.errors import BadInput, ConfigError, DriverFault
from runtime.cli.emulate import buses_of, serve_buses
from runtime.config import config_from_dict, load_config
from runtime.control.hardware import build_driver
from tests.helpers.can_buses import HOST_ID, MAPPED, hold, two_buses

# -- the configuration ------------------------------------------------------------------------


def parse(mit_can: dict, joints: int = 2) -> MitCanConfig:
    """``[driver.mit_can]`` as a config file on an arm of ``joints`` joints (2: can-emulated's,
    7: the iiwa's) would give it."""
    data = load_config("iiwa-can-emulated" if joints == 7 else "can-emulated").to_dict()
    data["driver"]["mit_can"] = {"models": "AK80-9", **mit_can}
    return config_from_dict(data, prefix=False).driver.settings


def test_a_bus_list_parses_and_its_joints_are_the_buses_motors_in_order():
    mc = parse({"buses": [
        {"interface": "socketcan", "channel": "can0", "bitrate": 1_000_000,
         "motor_ids": [1, 2, 3, 4]},
        {"channel": "can1", "motor_ids": [1, 2, 3]},
    ], "gear_ratio": 2.0, "direction": -1}, joints=7)
    assert mc.bus_list() == [CanBusConfig("socketcan", "can0", 1_000_000, [1, 2, 3, 4]),
                             CanBusConfig("", "can1", 0, [1, 2, 3])]
    assert mc.all_motor_ids() == [1, 2, 3, 4, 1, 2, 3]
    assert mc.gear_ratio == [2.0] * 7 and mc.direction == [-1] * 7  # scalars: every joint
    # the one-bus keys are still the one-bus form
    one = parse({"channel": "can0", "motor_ids": [5, 6]})
    assert one.bus_list() == [CanBusConfig("", "can0", 0, [5, 6])]
    # the config template (malc config) carries the list and reads back
    cfg = load_config("iiwa-can-emulated")
    import tomllib

    again = config_from_dict(tomllib.loads(cfg.to_toml()))
    assert again.driver.settings == cfg.driver.settings


@pytest.mark.parametrize(("mit_can", "message"), [
    ({"channel": "can0", "buses": [{"channel": "can1", "motor_ids": [1, 2]}]},
     r"^driver.mit_can.channel: give the bus in \[\[driver.mit_can.buses\]\] or at the top "
     r"of \[driver.mit_can\], not both$"),
    ({"motor_ids": [3, 4], "buses": [{"channel": "can1", "motor_ids": [1, 2]}]},
     r"^driver.mit_can.motor_ids: give the bus in "),
    ({"direction": [1, 0]}, r"^driver.mit_can.direction\[1\]: must be 1 or -1, got 0$"),
    ({"gear_ratio": [1.0, 0.0]}, r"^driver.mit_can.gear_ratio\[1\]: must be > 0"),
    ({"buses": [{"channel": "x", "motor_ids": [1, 1]}]}, None),
])
def test_bad_bus_lists_are_one_line_errors(mit_can, message):
    if message is None:  # refused when the driver is built: ids unique on a bus
        cfg = load_config("can-emulated").replace(**{
            "driver.mit_can.interface": "", "driver.mit_can.channel": "",
            "driver.mit_can.bitrate": 0, "driver.mit_can.buses": mit_can["buses"]})
        with pytest.raises(ConfigError, match=r"^driver.mit_can.buses\[0\].motor_ids: must be "
                                              r"unique on a bus, got \[1, 1\]$"):
            build_driver(cfg)
        return
    with pytest.raises(ConfigError, match=message) as error:
        parse(mit_can)
    assert "\n" not in str(error.value)


def test_driver_refuses_what_the_buses_cannot_carry():
    cfg, channels = two_buses()
    # one motor per joint over all the buses
    three = cfg.replace(**{"driver.mit_can.buses": [
        {"channel": channels[0], "motor_ids": [1, 2]}, {"channel": channels[1], "motor_ids": [1]}]})
    with pytest.raises(ConfigError, match=r"^driver.mit_can.buses\[\].motor_ids: needs one entry "
                                          r"per joint \(2\), got 3 over 2 buses$"):
        build_driver(three)
    # low bytes collide on one bus: replies carry only the low byte
    low = cfg.replace(**{"driver.mit_can.buses": [
        {"channel": channels[0], "motor_ids": [1, 0x101]}, {"channel": channels[1],
                                                            "motor_ids": []}]})
    with pytest.raises(ConfigError, match=r"^driver.mit_can.buses\[0\].motor_ids: replies carry"):
        build_driver(low)
    # two buses on one channel
    same = cfg.replace(**{"driver.mit_can.buses": [
        {"channel": channels[0], "motor_ids": [1]}, {"channel": channels[0], "motor_ids": [1]}]})
    with pytest.raises(ConfigError, match=r"^driver.mit_can.buses\[1\].channel: bus-a-\w+ is also "
                                          r"bus 0's; each bus needs its own channel$"):
        build_driver(same)
    # a gear that puts a joint's limits beyond its motor's position field
    far = cfg.replace(**{"driver.mit_can.gear_ratio": [1.0, 8.0]})
    with pytest.raises(ConfigError, match=r"^driver.mit_can.gear_ratio\[1\]: joint elbow's "
                                          r"limits .* at motor AK80-9, whose position field "
                                          r"carries \[-12.5, 12.5\]$"):
        build_driver(far)
    # gains: checked in joint terms, through the gear
    geared = build_driver(cfg.replace(**{"driver.mit_can.gear_ratio": [1.0, 2.0]}))
    caps = geared.capabilities()
    ak80 = resolve_model("AK80-9")
    assert caps.kd_max[1] == ak80.kd_max * 4 and caps.kp_max[1] == ak80.kp_max * 4
    assert caps.torque_max[1] == ak80.t_max * 2 and caps.carrier[1] == "motor AK80-9 at gear 2"


def test_emulated_buses_get_distinct_channels_and_command_line_flags_apply_to_every_bus():
    mc = MitCanConfig(buses=[CanBusConfig(motor_ids=[1]), CanBusConfig(motor_ids=[1])])
    assert [b.channel for b in resolve_bus(mc).buses] == ["malc0", "malc1"]
    both = with_bus_override(mc, interface="socketcan", bitrate=500_000)
    assert [(b.interface, b.bitrate) for b in both.buses] == [("socketcan", 500_000)] * 2
    with pytest.raises(BadInput, match=r"^--channel: the config has 2 buses "):
        with_bus_override(mc, channel="can0")
    one = with_bus_override(MitCanConfig(), channel="can7")
    assert one.channel == "can7" and one.buses == []


def test_malc_run_refuses_channel_with_several_buses(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "runtime", "run", "iiwa-can-emulated", "--fast", "--no-status",
         "--trials", "1", "--logs", str(tmp_path), "--channel", "can0"],
        capture_output=True, text=True, timeout=120,
    )
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        "malc: error: --channel: the config has 2 buses ([[driver.mit_can.buses]]); name each "
        "bus's channel there"]


# -- the mapping, both ways -------------------------------------------------------------------


def test_mapping_formulas_invert():
    m = JointMapping([1, -1, -1], [0.0, 0.1, -0.3], [1.0, 2.0, 9.0])
    q, qd, kp, kd, tau = (np.array(x) for x in (
        [0.2, 0.5, -1.0], [0.1, -0.4, 2.0], [10.0, 40.0, 810.0], [1.0, 8.0, 81.0],
        [1.0, -2.0, 9.0]))
    p, v, kp_m, kd_m, t = m.to_motor(q, qd, kp, kd, tau).copy()
    assert np.allclose(p, [0.2, -0.8, 6.3]) and np.allclose(v, [0.1, 0.8, -18.0])
    assert np.allclose(kp_m, [10.0, 10.0, 10.0]) and np.allclose(kd_m, [1.0, 2.0, 1.0])
    assert np.allclose(t, [1.0, 1.0, -1.0])
    back = np.zeros((5, 3))
    m.to_joint_command(p, v, kp_m, kd_m, t, back)
    assert np.allclose(back, [q, qd, kp, kd, tau])
    assert np.allclose([m.joint_state(1, -0.8, 0.8, 1.0)], [(0.5, -0.4, -2.0)])


def test_a_joint_driven_to_half_a_radian_reads_it_back_and_its_motor_sees_minus_0_8():
    # elbow: direction -1, gear 2, zero offset 0.1: q_motor = -1 * 2 * (0.5 - 0.1) = -0.8 rad
    cfg, _ = two_buses(MAPPED)
    driver = build_driver(cfg)
    state = JointState.zeros(2)
    with driver:
        driver.enable()
        for _ in range(3000):
            driver.write(hold((0.0, 0.5)))
        driver.read(state)
        first, second = driver.emulators
        assert first is not None and second is not None and first is not second
        motor_q = second.plant_state()[0][0]
        p_des, _, kp_m, kd_m, _ = second.command_of(1)
        joint_q = second.plant.arm.joint_state()[0]
        driver.disable()
    assert abs(state.q[1] - 0.5) < 0.01, state.q
    assert abs(motor_q + 0.8) < 0.02, motor_q
    assert abs(p_des + 0.8) < 1e-3  # the command the motor decoded, in its own terms
    assert abs(kp_m - 40.0 / 4) < 0.2 and abs(kd_m - 8.0 / 4) < 0.01  # gains / g^2
    assert abs(joint_q[1] - state.q[1]) < 1e-3  # the arm itself is where the driver says
    assert abs(state.q[0]) < 0.01  # the unmapped shoulder stays at 0


def test_torque_maps_through_direction_and_gear():
    # A pure feedforward against a clamped-free joint: the motor is asked for tau / (d g) and
    # the driver reads back the joint's torque, d g tau_m.
    cfg, _ = two_buses(MAPPED)
    driver = build_driver(cfg)
    state = JointState.zeros(2)
    with driver:
        driver.enable()
        driver.write(hold((0.0, 0.0), kp=(50.0, 0.0), kd=(3.0, 0.0), tau=(0.0, 3.0)))
        driver.write(hold((0.0, 0.0), kp=(50.0, 0.0), kd=(3.0, 0.0), tau=(0.0, 3.0)))
        driver.read(state)
        t_motor = driver.emulators[1].command_of(1)[4]
        driver.disable()
    assert abs(t_motor - (-1.5)) < 0.01  # 3 N m at the joint: -1.5 N m at the motor
    assert abs(state.tau[1] - 3.0) < 0.03, state.tau
    assert state.qd[1] > 0.0  # and the joint turns the way its torque says


def test_the_same_motor_id_on_two_buses_is_two_motors():
    cfg, channels = two_buses()
    taps = [can.Bus(interface="virtual", channel=c) for c in channels]
    try:
        driver = build_driver(cfg)
        with driver:
            driver.enable()
            for tap in taps:
                while tap.recv(0.0) is not None:
                    pass
            driver.write(hold((0.3, -0.2)))
            seen = []
            for tap in taps:
                seen.append([m for m in iter(lambda t=tap: t.recv(0.0), None)])
            driver.disable()
    finally:
        for tap in taps:
            tap.shutdown()
    ranges = [resolve_model("AK10-9"), resolve_model("AK80-9")]
    for b, frames in enumerate(seen):
        sent = [bytes(m.data) for m in frames if m.arbitration_id == 1]
        replies = [m for m in frames if m.arbitration_id == HOST_ID]
        q = (0.3, -0.2)[b]
        kp, kd = (50.0, 40.0)[b], (3.0, 8.0)[b]
        assert sent == [pack_command(q, 0.0, kp, kd, 0.0, ranges[b])], b
        assert len(replies) == 1 and replies[0].data[0] == 1


# -- faults name the bus -----------------------------------------------------------------------


def test_a_silent_motor_on_the_second_bus_is_named_with_its_bus():
    cfg, channels = two_buses(**{"max_missed": 3})
    driver = build_driver(cfg)
    with driver:
        driver.enable()
        driver.emulators[1].set_silent(1)
        with pytest.raises(DriverFault) as fault:
            for _ in range(10):
                driver.write(hold((0.0, 0.0)))
        assert driver.lost_joints == (1,)
    assert str(fault.value) == (
        f"mit-can: motor 1 on malc-emulator:{channels[1]}: 4 consecutive replies missed "
        "(watchdog, max_missed = 3)")
    assert (fault.value.motor_id, fault.value.joint) == (1, 1)


def test_a_motor_silent_from_the_start_is_named_with_its_bus():
    cfg, channels = two_buses(**{"faults": {"silent": [1], "bus": 2}})
    with pytest.raises(DriverFault, match=rf"^mit-can: motor 1 \(id 0x001\) on "
                                          rf"malc-emulator:{channels[1]} does not answer$"):
        with build_driver(cfg) as driver:
            driver.enable()


# -- enable and disable, byte for byte on both buses ------------------------------------------


def test_enable_and_disable_are_byte_exact_on_both_buses():
    cfg, channels = two_buses(MAPPED, **{"host_id": HOST_ID})
    damping = [2.0, 4.0]  # joint terms: the elbow's motor gets 4 / 2^2 = 1
    cfg = cfg.replace(**{"safety.damping_kd": damping})
    taps = [can.Bus(interface="virtual", channel=c) for c in channels]
    models = ["AK10-9", "AK80-9"]
    try:
        with build_driver(cfg) as driver:
            driver.enable()
            enabled = [list(iter(lambda t=t: t.recv(0.0), None)) for t in taps]
            driver.disable()
            disabled = [list(iter(lambda t=t: t.recv(0.0), None)) for t in taps]
    finally:
        for tap in taps:
            tap.shutdown()
    for b in range(2):
        zero = pack_command(0, 0, 0, 0, 0, models[b])
        damp = pack_command(0, 0, 0, (2.0, 1.0)[b], 0, models[b])
        for frames, script in ((enabled[b], [zero, ENTER_MOTOR_MODE, zero]),
                               (disabled[b], [damp, EXIT_MOTOR_MODE, zero])):
            sent = [bytes(m.data) for m in frames if m.arbitration_id == 1]
            answered = [m.data[0] for m in frames if m.arbitration_id == HOST_ID]
            assert sent == script, (b, [s.hex() for s in sent])
            assert answered == [1, 1, 1]  # each round answered on its own bus
            # command, then its reply: the rounds do not overlap on a bus
            assert [m.arbitration_id for m in frames] == [1, HOST_ID] * 3


# -- the frame log ----------------------------------------------------------------------------


def test_the_frame_log_records_both_buses_and_python_can_reads_it_back(tmp_path):
    cfg, channels = two_buses()
    driver = build_driver(cfg)
    log = FrameLog("can")
    driver.frame_log = log
    path = tmp_path / "frames.log"
    log.rotate(path.open("w"), path.name)
    try:
        with driver:
            driver.enable()
            for _ in range(5):
                driver.write(hold((0.0, 0.0)))
            driver.disable()
    finally:
        log.close()
    read = list(can.LogReader(str(path)))
    by_channel = {c: [m for m in read if m.channel == c] for c in channels}
    assert sorted({m.channel for m in read}) == sorted(channels)
    for c in channels:
        frames = by_channel[c]
        # 3 enable rounds, 5 ticks, 3 disable rounds (and 3 more when the driver closes, which
        # puts the motors safe whatever state they were left in): a command and a reply each
        assert len(frames) in (2 * 11, 2 * 14), (c, len(frames))
        assert [m.is_rx for m in frames] == [False, True] * (len(frames) // 2)
        assert bytes(frames[2].data) == ENTER_MOTOR_MODE


# -- the emulator serves several buses to another driver ---------------------------------------


def test_serve_buses_answers_a_driver_on_several_buses_with_one_arm():
    # malc emulate's serving loop, in process on virtual buses, against a driver that does not
    # start an emulator: one arm, real time, two buses.
    cfg, channels = two_buses(MAPPED, **{
        "emulator": False, "reply_timeout_us": 100_000, "enable_timeout_ms": 5_000,
        "max_missed": 1000, "max_late_fraction": 1.0, "command_timeout_ms": 0})
    cfg = cfg.replace(**{"driver.mit_can.buses": [
        {"interface": "virtual", "channel": c, "motor_ids": [1]} for c in channels]})
    buses = [("virtual", c, 1_000_000) for c in channels]
    stop, ready = threading.Event(), threading.Event()
    found: list = []

    def on_ready(emulators):
        found.extend(emulators)
        ready.set()

    server = threading.Thread(target=serve_buses, args=(cfg, buses, stop),
                              kwargs={"on_ready": on_ready})
    server.start()
    try:
        assert ready.wait(30)
        state = JointState.zeros(2)
        with build_driver(cfg) as driver:
            driver.enable()
            # The emulator keeps its own clock: command until the arm is there (or 20 s).
            end = time.monotonic() + 20.0
            while time.monotonic() < end:
                driver.write(hold((0.2, 0.5)))
                driver.read(state)
                if abs(state.q[0] - 0.2) < 0.01 and abs(state.q[1] - 0.5) < 0.01:
                    break
                time.sleep(0.001)
            driver.disable()
        assert found[0].plant is not found[1].plant and found[0].plant.arm is found[1].plant.arm
    finally:
        stop.set()
        server.join(30)
    assert abs(state.q[0] - 0.2) < 0.01 and abs(state.q[1] - 0.5) < 0.01, state.q


def test_emulate_picks_a_bus_per_config_bus_and_refuses_channel():
    cfg = load_config("iiwa-can-emulated")
    # malc-local on the config's own channels (the ones a run with --interface malc-local
    # opens); another interface on vcan<i>.
    assert buses_of(cfg, None, None) == [("malc-local", "malc-iiwa-can0", 1_000_000),
                                         ("malc-local", "malc-iiwa-can1", 1_000_000)]
    assert buses_of(cfg, "socketcan", None) == [("socketcan", "vcan0", 1_000_000),
                                                ("socketcan", "vcan1", 1_000_000)]
    assert buses_of(cfg, "virtual", None, 500_000) == [("virtual", "vcan0", 500_000),
                                                      ("virtual", "vcan1", 500_000)]
    with pytest.raises(BadInput, match=r"^emulate: --channel: the config has 2 buses"):
        buses_of(cfg, None, "can0")


# -- the packaged 7-joint arm on two buses ----------------------------------------------------


def test_iiwa_can_emulated_learns_through_seven_motors_on_two_buses(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "runtime", "run", "iiwa-can-emulated", "--fast", "--no-status",
         "--forever", "--trials", "3", "--json", "--logs", str(tmp_path)],  # it converges at 1
        capture_output=True, text=True, timeout=600,
    )
    assert done.returncode == 0, done.stderr
    lines = [orjson.loads(line) for line in io.StringIO(done.stdout)]
    trials, final = lines[:-1], lines[-1]
    assert len(trials) == 3 and not any(t["aborted"] for t in trials)
    worst = [float(np.degrees(max(t["max_error"]))) for t in trials]
    assert worst[0] < 2.0 and worst[1] < 0.3 and worst[2] < 0.1, worst
    assert final["exit_code"] == 0
    assert "malc-emulator:malc-iiwa-can0, malc-emulator:malc-iiwa-can1" in done.stderr
    assert Path(final["log_dir"]).is_dir()


# -- waiting on several buses at once (select) ------------------------------------------------


class SocketPairBus(can.BusABC):
    """A python-can bus over one end of a local datagram socket pair: a bus with a descriptor,
    as socketcan has, for the driver's ``select`` over several buses where no vcan exists.
    Frames are ``id (4 bytes) | data``; ``channel`` names a pair opened with ``pair``."""

    ends: dict[str, socket.socket] = {}

    @classmethod
    def pair(cls, name: str) -> str:
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        cls.ends[f"{name}-host"], cls.ends[f"{name}-motors"] = a, b
        return name

    def __init__(self, channel: str, **kwargs: object) -> None:
        self.sock = self.ends.pop(str(channel))
        self.channel_info = f"socket pair {channel}"
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sock.send(msg.arbitration_id.to_bytes(4, "big") + bytes(msg.data))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        ready, _, _ = select.select([self.sock], [], [], timeout)
        if not ready:
            return None, False
        raw = self.sock.recv(64)
        return can.Message(arbitration_id=int.from_bytes(raw[:4], "big"), data=raw[4:],
                           is_extended_id=False, timestamp=time.time()), False

    def fileno(self) -> int:
        return self.sock.fileno()

    def shutdown(self) -> None:
        self.sock.close()
        super().shutdown()


def test_buses_with_descriptors_are_waited_on_together(monkeypatch):
    from drivers.can.emulator import MotorEmulator, RotorPlant

    # Registered as an installed package's can.interface entry point would be (python-can
    # reads entry points once, at import).
    monkeypatch.setitem(can.interfaces.BACKENDS, "malc-test-pair",
                        (SocketPairBus.__module__, "SocketPairBus"))
    monkeypatch.setattr(can.util, "VALID_INTERFACES",
                        can.util.VALID_INTERFACES | {"malc-test-pair"})
    tag = uuid.uuid4().hex[:8]
    names = [SocketPairBus.pair(f"a-{tag}"), SocketPairBus.pair(f"b-{tag}")]
    cfg, _ = two_buses(**{
        "emulator": False, "reply_timeout_us": 100_000, "enable_timeout_ms": 5_000,
        "max_missed": 1000, "max_late_fraction": 1.0, "command_timeout_ms": 0})
    cfg = cfg.replace(**{"driver.mit_can.buses": [
        {"interface": "malc-test-pair", "channel": f"{n}-host", "motor_ids": [1]}
        for n in names]})
    emulators = [
        MotorEmulator(SocketPairBus(f"{n}-motors"), [1], ["AK80-9"], RotorPlant(1, 0.001),
                      mode="realtime", command_timeout_s=0.0).start()
        for n in names
    ]
    try:
        driver = build_driver(cfg)
        state = JointState.zeros(2)
        with driver:
            assert driver._selectable  # both buses have descriptors: one select() over them
            driver.enable()
            end = time.monotonic() + 20.0
            while time.monotonic() < end:
                driver.write(hold((0.3, -0.2), kp=(20.0, 20.0), kd=(1.0, 1.0)))
                driver.read(state)
                if abs(state.q[0] - 0.3) < 0.01 and abs(state.q[1] + 0.2) < 0.01:
                    break
                time.sleep(0.001)
            driver.disable()
            assert driver.missed_replies == 0
    finally:
        for emulator in emulators:
            emulator.stop()
    assert abs(state.q[0] - 0.3) < 0.01 and abs(state.q[1] + 0.2) < 0.01, state.q


def test_malc_dbc_gives_one_bus_of_several():
    import cantools

    def dbc(*args):
        return subprocess.run([sys.executable, "-m", "runtime", "dbc", "iiwa-can-emulated",
                               *args], capture_output=True, text=True, timeout=60)

    refused = dbc()
    assert refused.returncode == 2 and refused.stderr.strip().splitlines() == [
        "malc: error: dbc: the config has 2 buses ([[driver.mit_can.buses]]): pass --bus N for "
        "one bus's DBC (1, 2, ...)"]
    second = dbc("--bus", "2")
    assert second.returncode == 0, second.stderr
    db = cantools.database.load_string(second.stdout, database_format="dbc")
    commands = sorted(m.frame_id for m in db.messages if m.name.startswith("Command"))
    assert commands == [1, 2, 3]  # bus 2's motors: joints 5-7, AK60-6, AK60-6, AK80-6
    torque = db.get_message_by_frame_id(3).get_signal_by_name("Torque_3")
    assert (torque.minimum, torque.maximum) == (-12.0, 12.0)  # the AK80-6's own range
    assert dbc("--bus", "3").returncode == 2
