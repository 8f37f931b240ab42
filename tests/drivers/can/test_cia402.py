"""The ``cia402-can`` driver and its emulated drive, checked against canopen's own implementation.

Nothing here decodes a frame or a state with malc's code: the packaged EDS is read (and written
back) by canopen's parser, the state machine's tables are compared with ``canopen.profiles.p402``,
the drives' object dictionaries are read after enable through canopen's SDO client (a
``BaseNode402`` on python-can's ``virtual`` bus of the same channel), and the frames on that bus
are decoded with canopen's PDO maps, read from the drives over SDO. The driver's law is checked
on those decoded frames: the torque each RPDO carries is the law on the state the TPDOs carried.
"""

from __future__ import annotations

import io
import math
import threading
import time
import uuid
from collections.abc import Iterator

import can
import canopen
import numpy as np
import pytest
from canopen.profiles.p402 import BaseNode402, State402

from drivers.base import JointCommand, JointState
from drivers.can.cia402 import objects
from drivers.can.cia402.dictionary import describe_drive, packaged_eds
from drivers.errors import ConfigError, DriverFault
from runtime.config import load_config
from runtime.control.hardware import build_driver

KP = np.array([100.0, 40.0])
KD = np.array([5.0, 2.0])
COUNTS = 131072  # the packaged drive's 0x608F
RATED = (20.0, 6.0)  # cia402-emulated's rated torques, N m


def cia402_config(**changes: object):
    channel = f"t-{uuid.uuid4().hex}"
    return load_config("cia402-emulated").replace(**{
        "driver.cia402_can.channel": channel, **changes}), channel


@pytest.fixture
def tapped() -> Iterator[tuple]:
    """An enabled driver of cia402-emulated (its arm in the horizontal plane), a tap on its
    channel (everything either end sends), and canopen master nodes of both drives on it."""
    config, channel = cia402_config(**{"arm.plane": "horizontal"})
    driver = build_driver(config)
    tap = can.Bus(interface="virtual", channel=channel)
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    try:
        driver.open()
        driver.enable()
        nodes = [network.add_node(BaseNode402(node, packaged_eds())) for node in (1, 2)]
        yield driver, tap, nodes
    finally:
        network.disconnect()
        tap.shutdown()
        driver.close()


def frames(tap: can.BusABC) -> list[can.Message]:
    found = []
    while (msg := tap.recv(timeout=0.0)) is not None:
        found.append(msg)
    return found


# -- the EDS and the tables, against canopen ----------------------------------------------------

def test_the_packaged_eds_is_read_and_written_back_by_canopen():
    od = canopen.import_od(packaged_eds(), 3)
    text = io.StringIO()
    canopen.export_od(od, text, doc_type="eds")
    again = canopen.import_od(_named(text), 3)
    for index in (0x1000, 0x1001, 0x1017, 0x603F, 0x6040, 0x6041, 0x6060, 0x6061, 0x6064,
                  0x606C, 0x6071, 0x6072, 0x6076, 0x6077, 0x6502):
        for dictionary in (od, again):
            var = dictionary[index]
            assert var.default == od[index].default, hex(index)
    for index in (0x603F, 0x6040, 0x6041, 0x6060, 0x6064, 0x606C, 0x6071, 0x6077):
        assert od[index].pdo_mappable, hex(index)
    assert od[0x1000].default & 0xFFFF == 0x0192 and od[0x6502].default & (1 << 9)
    assert od[0x1400][1].default == 0x203 and od[0x1800][1].default == 0x40000183  # $NODEID
    assert od[0x608F][1].default == COUNTS and od[0x608F][2].default == 1
    # canopen's LocalNode takes it, with four RPDOs and four TPDOs.
    node = canopen.LocalNode(3, od)
    assert len(node.rpdo.map) == 4 and len(node.tpdo.map) == 4


def _named(text: io.StringIO) -> io.StringIO:
    copy = io.StringIO(text.getvalue())
    copy.name = "again.eds"  # canopen picks the format by the name's suffix
    return copy


def test_the_state_machine_is_canopens():
    # Each state's statusword mask and bits are canopen's, and every transition canopen's master
    # commands goes where canopen says, from the controlword canopen would send.
    for state, (mask, bits) in objects.STATES.items():
        assert State402.SW_MASK[state] == (mask, bits)
    automatic = {("START", "NOT READY TO SWITCH ON"), ("NOT READY TO SWITCH ON",
                  "SWITCH ON DISABLED"), ("FAULT REACTION ACTIVE", "FAULT")}
    for (start, end), controlword in State402.TRANSITIONTABLE.items():
        if (start, end) in automatic:
            continue
        command = ("fault reset" if controlword & objects.CW_FAULT_RESET_BIT
                   else objects.command_of(controlword))
        assert objects.TRANSITIONS[(start, command)][0] == end, (start, end, hex(controlword))
        assert objects.CONTROLWORD_OF[command] == controlword


# -- the driver's checks before anything is sent ------------------------------------------------

def test_the_driver_is_registered_by_name_and_by_its_entry_point():
    from importlib.metadata import entry_points

    import drivers
    from drivers.can.cia402.driver import Cia402Driver

    (entry,) = [e for e in entry_points(group="malc.drivers") if e.name == "cia402-can"]
    assert entry.load() is drivers.get_driver("cia402-can") is Cia402Driver
    assert Cia402Driver.table_name() == "cia402_can"


def test_a_bus_over_its_budget_is_refused_naming_it():
    config = load_config("iiwa-cia402-emulated")
    build_driver(config)  # 2 + 2 + 2 + 1 fit at 1 kHz
    three = config.replace(**{"driver.cia402_can.buses": [
        {"channel": "a", "node_ids": [1, 2, 3]}, {"channel": "b", "node_ids": [4, 5]},
        {"channel": "c", "node_ids": [6, 7]}]})
    with pytest.raises(ConfigError, match=r"^driver\.cia402_can\.buses\[0\]: 3 drives at 1000 Hz "
                       r"load a 1e\+06 bit/s bus 110 % at worst-case bit stuffing \(91 % "
                       r"without\), above max_bus_load = 1; 2 fit"):
        build_driver(three)
    build_driver(three.replace(**{"driver.cia402_can.max_bus_load": 1.15}))


def test_a_drive_file_without_what_cst_needs_is_refused(tmp_path):
    text = open(packaged_eds(), encoding="utf-8").read()
    unmappable = tmp_path / "no-map.eds"
    unmappable.write_text(text.replace(
        "[6071]\nParameterName=Target torque\nObjectType=0x7\nDataType=0x0003\nAccessType=rww\n"
        "DefaultValue=0\nPDOMapping=1", "[6071]\nParameterName=Target torque\nObjectType=0x7\n"
        "DataType=0x0003\nAccessType=rww\nDefaultValue=0\nPDOMapping=0"), encoding="utf-8")
    with pytest.raises(ConfigError, match=r"^x: node 2's no-map.eds: 0x6071 \(target torque\) "
                       r"cannot be mapped to a PDO"):
        describe_drive(str(unmappable), 2, "x")
    no_cst = tmp_path / "no-cst.eds"
    no_cst.write_text(text.replace("DefaultValue=0x00000200", "DefaultValue=0x00000080"),
                      encoding="utf-8")
    with pytest.raises(ConfigError, match=r"no cyclic synchronous torque \(bit 9\)"):
        describe_drive(str(no_cst), 2, "x")
    geared = tmp_path / "geared.eds"
    geared.write_text(text.replace("ParameterName=Shaft revolutions\nObjectType=0x7\n"
                                   "DataType=0x0007\nAccessType=rw\nDefaultValue=1",
                                   "ParameterName=Shaft revolutions\nObjectType=0x7\n"
                                   "DataType=0x0007\nAccessType=rw\nDefaultValue=10", 1),
                      encoding="utf-8")
    with pytest.raises(ConfigError, match=r"sets 0x6091 \(gear ratio\) to 1/10"):
        describe_drive(str(geared), 2, "x")
    assert describe_drive(str(geared), 2, "x", position_resolution=4096.0).units.position_per_rev \
        == 4096.0
    # A DCF's ParameterValue (the drive as commissioned) before the EDS's DefaultValue.
    dcf = tmp_path / "commissioned.dcf"
    dcf.write_text(text.replace("ParameterName=Motor rated torque\nObjectType=0x7\n"
                                "DataType=0x0007\nAccessType=rw\nDefaultValue=10000",
                                "ParameterName=Motor rated torque\nObjectType=0x7\n"
                                "DataType=0x0007\nAccessType=rw\nDefaultValue=10000\n"
                                "ParameterValue=15000"), encoding="utf-8")
    units = describe_drive(str(dcf), 2, "x").units
    assert (units.rated_torque, units.max_torque) == (15.0, 45.0)  # 0x6072: 3000 per mille
    config, _ = cia402_config(**{"driver.cia402_can.eds": [str(tmp_path / "none.eds"), ""]})
    with pytest.raises(ConfigError, match=r"^driver\.cia402_can\.eds\[0\]: .*none.eds: no such "
                       r"file$"):
        build_driver(config)


# -- after enable, as canopen reads the drives ---------------------------------------------------

def test_after_enable_canopens_sdo_client_finds_what_the_driver_claims(tapped):
    driver, _, nodes = tapped
    assert driver.states == ("OPERATION ENABLED", "OPERATION ENABLED")
    limits = [round(60.0 / 20.0 * 1000), round(18.0 / 6.0 * 1000)]
    for node, limit, rated in zip(nodes, limits, RATED, strict=True):
        # canopen's reading of state and mode, over SDO (no TPDO was set up on this master).
        assert node.state == "OPERATION ENABLED"
        assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
        assert node.sdo[0x6060].raw == 10
        assert node.sdo[0x1017].raw == 20
        assert node.sdo[0x6072].raw == limit
        assert node.sdo[0x6076].raw == rated * 1000
        assert node.sdo[0x1006].raw == 1000
        node.tpdo.read()
        node.rpdo.read()
        mapped = {(kind, n): [(v.index, v.subindex, v.length) for v in pdo.map]
                  for kind, pdos in (("rpdo", node.rpdo), ("tpdo", node.tpdo))
                  for n, pdo in pdos.map.items() if pdo.enabled}
        assert mapped == {
            ("rpdo", 1): [(0x6040, 0, 16), (0x6071, 0, 16)],
            ("tpdo", 1): [(0x6041, 0, 16), (0x6064, 0, 32), (0x6077, 0, 16)],
            ("tpdo", 2): [(0x606C, 0, 32), (0x603F, 0, 16)],
        }
        for pdo in (node.rpdo[1], node.tpdo[1], node.tpdo[2]):
            assert pdo.trans_type == 1
        assert (node.rpdo[1].cob_id, node.tpdo[1].cob_id, node.tpdo[2].cob_id) == (
            0x200 + node.id, 0x180 + node.id, 0x280 + node.id)
    # The driver goes on after the master's visit.
    state = JointState.zeros(2)
    driver.read(state)
    driver.write(JointCommand(state.q.copy(), np.zeros(2), KP, KD, np.zeros(2)))
    assert driver.fault is None


def test_every_tick_on_the_wire_decoded_by_canopens_pdo_maps(tapped):
    """RPDOs, then the SYNC, then each drive's TPDOs; the RPDO's torque is the law (computed
    here) on the state the previous SYNC's TPDOs carried, decoded by canopen."""
    driver, tap, nodes = tapped
    for node in nodes:
        node.tpdo.read()
        node.rpdo.read()
    frames(tap)
    q_ref, qd_ref, tau_ff = np.array([0.05, -0.04]), np.array([0.2, -0.1]), np.array([3.0, 1.0])
    state = JointState.zeros(2)
    previous = None
    for _ in range(5):
        driver.read(state)
        driver.write(JointCommand(q_ref, qd_ref, KP, KD, tau_ff))
        tick = frames(tap)
        ids = [m.arbitration_id for m in tick if m.arbitration_id < 0x700]
        assert ids == [0x201, 0x202, 0x080, 0x181, 0x281, 0x182, 0x282], [hex(i) for i in ids]
        (sync,) = [m for m in tick if m.arbitration_id == 0x080]
        assert sync.dlc == 0 and not sync.is_extended_id and not sync.is_remote_frame
        decoded = {}
        for msg in tick:
            for node in nodes:
                for pdo in (node.rpdo[1], node.tpdo[1], node.tpdo[2]):
                    if msg.arbitration_id == pdo.cob_id:
                        assert len(msg.data) == len(pdo.data)
                        pdo.data = bytearray(msg.data)
                        decoded.update({(node.id, v.index): v.raw for v in pdo.map})
        if previous is not None:
            for j, node in enumerate((1, 2)):
                assert decoded[(node, 0x6040)] == 0x000F
                q = previous[(node, 0x6064)] * 2 * math.pi / COUNTS
                qd = previous[(node, 0x606C)] * 2 * math.pi / COUNTS
                tau = KP[j] * (q_ref[j] - q) + KD[j] * (qd_ref[j] - qd) + tau_ff[j]
                assert decoded[(node, 0x6071)] == round(tau / RATED[j] * 1000)
                # What the driver read is what canopen decoded.
                assert state.q[j] == pytest.approx(q, abs=1e-12)
                assert state.qd[j] == pytest.approx(qd, abs=1e-12)
                assert state.tau[j] == pytest.approx(
                    previous[(node, 0x6077)] * RATED[j] / 1000, abs=1e-12)
        for node in (1, 2):
            assert State402.SW_MASK["OPERATION ENABLED"][1] == decoded[(node, 0x6041)] & 0x6F
            assert decoded[(node, 0x603F)] == 0
        previous = decoded


def test_enable_and_disable_frame_by_frame(tmp_path):
    config, channel = cia402_config()
    driver = build_driver(config)
    tap = can.Bus(interface="virtual", channel=channel)
    try:
        with driver:
            driver.enable()
            enable = frames(tap)
            driver.disable()
            disable = frames(tap)
    finally:
        tap.shutdown()

    def nmt(seen: list[can.Message]) -> list[tuple[int, int]]:
        return [tuple(m.data) for m in seen if m.arbitration_id == 0]

    names = {v: k for k, v in canopen.nmt.NMT_COMMANDS.items()}
    assert [(names[c], n) for c, n in nmt(enable)] == [
        ("PRE-OPERATIONAL", 1), ("PRE-OPERATIONAL", 2), ("OPERATIONAL", 1), ("OPERATIONAL", 2)]
    assert [(names[c], n) for c, n in nmt(disable)] == [("PRE-OPERATIONAL", 1),
                                                         ("PRE-OPERATIONAL", 2)]
    # The walk: node 1's controlwords (RPDO1, decoded by canopen's map) at each SYNC, and the
    # states canopen reads in the statuswords its TPDO1 answered with.
    od = canopen.import_od(packaged_eds(), 1)
    rpdo, tpdo = _pdo_map(od, 0x1400, [(0x6040, 16), (0x6071, 16)]), _pdo_map(
        od, 0x1800, [(0x6041, 16), (0x6064, 32), (0x6077, 16)])

    def walk(seen: list[can.Message]) -> list[tuple[int, int, str]]:
        steps, word = [], None
        for msg in seen:
            if msg.arbitration_id == 0x201:
                rpdo.data = bytearray(msg.data)
                word, torque = rpdo[0].raw, rpdo[1].raw
                assert torque == 0
            elif msg.arbitration_id == 0x181:
                tpdo.data = bytearray(msg.data)
                state = next(s for s, (mask, bits) in State402.SW_MASK.items()
                             if tpdo[0].raw & mask == bits)
                steps.append((word, state))
        return [(w, s) for k, (w, s) in enumerate(steps) if k == 0 or steps[k - 1] != (w, s)]

    assert walk(enable) == [(0x0000, "SWITCH ON DISABLED"), (0x0006, "READY TO SWITCH ON"),
                            (0x0007, "SWITCHED ON"), (0x000F, "OPERATION ENABLED")]
    assert walk(disable) == [(0x0002, "QUICK STOP ACTIVE"), (0x0000, "SWITCH ON DISABLED")]


def _pdo_map(od, comm: int, entries: list[tuple[int, int]]):
    """A canopen PDO map of a node with ``entries`` (index, bits), without a bus."""
    node = canopen.RemoteNode(1, od)
    pdo = (node.rpdo if comm == 0x1400 else node.tpdo)[1]
    pdo.clear()
    for index, bits in entries:
        pdo.add_variable(index, 0, bits)
    return pdo


# -- units, mapping, faults ---------------------------------------------------------------------

def test_readings_are_the_plant_through_units_gear_and_direction():
    config, _ = cia402_config(**{
        "arm.plane": "horizontal", "driver.cia402_can.direction": [1, -1],
        "driver.cia402_can.gear_ratio": [1.0, 3.0], "driver.cia402_can.zero_offset": [0.0, 0.3],
        "driver.cia402_can.max_torque": [60.0, 6.0],
    })
    with build_driver(config) as driver:
        driver.enable()
        bus = driver.emulator
        state = JointState.zeros(2)
        last = None
        for _ in range(600):
            driver.read(state)
            plant_q, plant_qd, _ = bus.arm.joint_state()
            if last is not None:
                # The driver reads the state of the last SYNC: the plant's before its last step.
                assert np.allclose(state.q, last[0], atol=2 * math.pi / COUNTS * 3)
                assert np.allclose(state.qd, last[1], atol=2 * math.pi / COUNTS * 3)
            last = plant_q, plant_qd
            # Well damped (kd T / J about 0.05), to settle within the ticks.
            driver.write(JointCommand(np.array([0.1, 0.5]), np.zeros(2), KP, 4 * KD,
                                      np.zeros(2)))
        # The elbow drive turns the other way, three times as far, from its zero at 0.3 rad.
        shaft = bus.drive(2).value(0x6064) * 2 * math.pi / COUNTS
        assert shaft == pytest.approx(-3.0 * (plant_q[1] - 0.3), abs=1e-3)
        assert plant_q[1] == pytest.approx(0.5, abs=0.02)


def test_a_fault_is_raised_once_then_the_healthy_drive_is_still_commanded(tapped):
    driver, tap, nodes = tapped
    for node in nodes:
        node.rpdo.read()
    state = JointState.zeros(2)
    driver.read(state)
    hold = JointCommand(state.q.copy(), np.zeros(2), KP, KD, np.zeros(2))
    driver.write(hold)
    driver.emulator.set_fault(2, 0x3210)
    with pytest.raises(DriverFault) as caught:
        driver.write(hold)
    fault = caught.value
    assert (fault.motor_id, fault.joint, fault.code) == (2, 1, 0x3210)
    assert str(fault).endswith(": EMCY 0x3210 (DC link over-voltage), error register 0x05 "
                               "(generic, voltage)")
    assert driver.lost_joints == (1,)
    frames(tap)
    for _ in range(3):
        driver.write(hold)  # degraded: no second raise
    words = {}
    for msg in frames(tap):
        for node in nodes:
            if msg.arbitration_id == node.rpdo[1].cob_id:
                node.rpdo[1].data = bytearray(msg.data)
                words[node.id] = node.rpdo[1][0].raw
    assert words == {1: 0x000F, 2: 0x0002}  # the lost drive gets a quick stop
    assert nodes[1].state == "FAULT"
    assert nodes[1].sdo[0x603F].raw == 0x3210 and nodes[1].sdo[0x1001].raw == 0x05
    # Enabled again, the driver resets the fault (bit 7's rising edge) before its walk.
    driver.disable()
    frames(tap)
    driver.enable()
    resets = []
    for msg in frames(tap):
        if msg.arbitration_id == nodes[1].rpdo[1].cob_id:
            nodes[1].rpdo[1].data = bytearray(msg.data)
            resets.append(nodes[1].rpdo[1][0].raw)
    assert 0x0080 in resets and resets.index(0x0080) < resets.index(0x0006)
    assert driver.states == ("OPERATION ENABLED", "OPERATION ENABLED") and driver.fault is None
    assert nodes[1].sdo[0x603F].raw == 0


def test_the_drives_served_by_malc_emulate_in_real_time():
    """``malc emulate``'s serving (its own buses, the arm on the emulator's clock) driven by the
    driver with ``emulator = false``, real time on python-can's virtual bus, in one process."""
    from runtime.cli.emulate import serve_cia402

    config, channel = cia402_config(**{
        "arm.plane": "horizontal", "loop.clock": "realtime",
        "driver.cia402_can.emulator": False, "driver.cia402_can.reply_timeout_us": 20_000,
        "driver.cia402_can.max_late_fraction": 1.0})
    stop, ready = threading.Event(), threading.Event()
    served: list = []
    thread = threading.Thread(target=lambda: served.append(serve_cia402(
        config, [("virtual", channel, 1_000_000)], stop, on_ready=lambda d: ready.set())))
    thread.start()
    try:
        assert ready.wait(30)
        with build_driver(config) as driver:
            driver.enable()
            state = JointState.zeros(2)
            target = np.array([0.1, -0.1])
            for _ in range(400):
                driver.read(state)
                driver.write(JointCommand(target, np.zeros(2), KP, KD, np.zeros(2)))
                time.sleep(0.001)
            assert np.abs(state.q).max() > 0.02  # it moved toward the target
            assert driver.fault is None
    finally:
        stop.set()
        thread.join(30)
    (counts,) = served[0]
    assert counts["syncs"] >= 400 and counts["tpdos"] >= 2 * 2 * 400 - counts["dropped"]
    assert counts["ticks"] > 0  # the plant stepped on the emulator's clock


def test_malc_run_cia402_emulated_learns_the_default_task(tmp_path):
    """The acceptance: the default task through two emulated CST drives, lockstep, learned as
    through the MIT motors of can-emulated (same task, gains and reset; 9 trials each here)."""
    import subprocess
    import sys

    import orjson

    done = subprocess.run(
        [sys.executable, "-m", "runtime", "run", "cia402-emulated", "--fast", "--no-status",
         "--json", "--logs", str(tmp_path / "logs")],
        capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr
    lines = [orjson.loads(line) for line in done.stdout.splitlines() if line.startswith("{")]
    trials, run = lines[:-1], lines[-1]
    assert run["converged"] and trials[-1]["converged"] and len(trials) <= 12
    assert max(trials[-1]["max_error"]) <= math.radians(1.0)
    assert max(trials[-1]["max_error"]) < 0.5 * max(trials[0]["max_error"])
    assert sum(t["missed_replies"] for t in trials) == 0


@pytest.mark.parametrize("fault", ["warning", "heartbeat", "drop"])
def test_the_emulated_drives_fault_controls(fault):
    """A warning EMCY (the drive runs on), a heartbeat that stops, every TPDO dropped: each
    found by the driver within its bound and named (node, joint, code)."""
    config, _ = cia402_config(**{"arm.plane": "horizontal"})
    with build_driver(config) as driver:
        driver.enable()
        bus = driver.emulator
        state = JointState.zeros(2)
        driver.read(state)
        hold = JointCommand(state.q.copy(), np.zeros(2), KP, KD, np.zeros(2))
        {"warning": lambda: bus.set_warning(1, 0x4210),
         "heartbeat": lambda: bus.set_heartbeat_lost(2),
         "drop": lambda: bus.set_drop(1.0)}[fault]()
        began = time.monotonic()
        with pytest.raises(DriverFault) as caught:
            for _ in range(10_000):
                driver.write(hold)
                time.sleep(0.001 if fault == "heartbeat" else 0.0)
    problem = caught.value
    if fault == "warning":
        assert (problem.motor_id, problem.joint, problem.code) == (1, 0, 0x4210)
        assert "EMCY 0x4210 (excess temperature of the device), error register 0x09" in str(
            problem)
    elif fault == "heartbeat":
        assert (problem.motor_id, problem.joint, problem.code) == (2, 1, 0x8130)
        assert time.monotonic() - began >= 0.1  # not before heartbeat_timeout_ms
        assert "heartbeat lost" in str(problem)
    else:
        assert "6 consecutive SYNCs without its TPDOs (watchdog, max_missed = 5)" in str(problem)
        assert problem.joint == 0 and driver.missed_replies >= 12


def test_the_command_lines_bus_flags_apply_as_for_mit_can():
    import argparse

    from runtime.cli.run import with_bus_flags
    from runtime.errors import BadInput

    def flags(interface=None, channel=None, bitrate=None):
        return argparse.Namespace(interface=interface, channel=channel, bitrate=bitrate)

    one = with_bus_flags(load_config("cia402-emulated"), flags("socketcan", "can3", 500_000))
    assert (one.driver.settings.interface, one.driver.settings.channel,
            one.driver.settings.bitrate) == ("socketcan", "can3", 500_000)
    four = with_bus_flags(load_config("iiwa-cia402-emulated"), flags("socketcan", None, 500_000))
    assert {(b.interface, b.bitrate) for b in four.driver.settings.buses} == {
        ("socketcan", 500_000)}
    assert [b.channel for b in four.driver.settings.buses] == [
        f"malc-iiwa-cia402-{i}" for i in range(4)]
    with pytest.raises(BadInput, match=r"^--channel: the config has 4 buses"):
        with_bus_flags(load_config("iiwa-cia402-emulated"), flags(channel="can0"))
