"""The emulated CiA 402 drive: canopen's ``LocalNode`` plus what a drive adds to it.

``LocalNode`` (canopen) is the node's SDO server, NMT slave (and heartbeat producer), EMCY
producer, PDO codecs and object dictionary, loaded from the drive's EDS: someone else's
implementation of CiA 301. ``EmulatedDrive`` adds what a drive does and ``LocalNode`` leaves out:

- received RPDOs are written into its object dictionary (a PDO callback, ``set_data``), and act
  at the next SYNC (the drive reads 0x6040 and 0x6071 from its dictionary there);
- a SYNC is answered with its synchronous TPDOs, filled from the dictionary (``transmit``);
- a PDO mapping the master writes is re-read from the dictionary (``read``) before the next
  frame is handled, and checked as it is written (an object that cannot be mapped, or a PDO
  longer than 64 bits, is an SDO abort);
- the CiA 402 state machine, as the tables of ``drivers.can.cia402.objects``: the statusword
  0x6041 from the controlword 0x6040, quick stop (0x605A) and fault reaction (0x605E) as the
  drive's own stop (it holds the position where the stop began with its own loop, gains
  ``hold_kp``/``hold_kd``, and the torque it was giving then), cyclic synchronous torque (0x6060
  = 10, the only mode it takes);
- EMCY (error code, error register 0x1001, 0x603F) and heartbeat production, and fault injection
  (``DriveFaults`` and the ``set_*`` methods): a fault with or without its EMCY, a warning EMCY,
  the heartbeat lost, the drive gone silent, dropped TPDOs.

``DriveBus`` holds one bus's drives on one canopen ``Network`` and plays them against a
``BusView`` of the emulator's shared arm (``drivers.can.emulator.SharedArm``, the MIT
emulator's physics: one arm behind every bus, each drive geared to its joint by the config's
mapping the other way round). Two modes, as the MIT emulator's:

- ``lockstep``: the arm steps one period at each SYNC, once every bus has had its SYNC; the
  TPDOs sent at a SYNC carry the state before that step (what a drive samples at the SYNC),
  and the torque received before a SYNC acts from that SYNC for one period. Deterministic.
- ``realtime``: the arm steps on the bus's own clock; a SYNC samples the state and latches the
  received torque, which then acts until the next SYNC.

Served in process (``drivers.can.emulator.bus``'s ``malc-emulator`` interface: ``connect``,
``handle``, ``start``, ``stop``), a frame the host sends is handled before its ``send`` returns
(every answer queued), and frames other nodes put on python-can's ``virtual`` bus of the same
channel (a test's canopen ``RemoteNode``) are handled too, in order. On a bus of its own
(``malc emulate``) a thread reads it.

Not emulated: the NMT reset's restore of the dictionary (a reset only reboots the NMT state
machine: boot-up, then PRE-OPERATIONAL), event-driven TPDOs, the SYNC counter, 0x6007 (losing the
master is a quick stop), modes other than CST.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import can
import numpy as np

from drivers.base import ArmDescription
from drivers.can.cia402.config import Cia402Config, DriveFaults, joint_mapping
from drivers.can.cia402.dictionary import DriveFile, DriveUnits, drive_files, load_dictionary
from drivers.can.cia402.objects import (
    CONTROLWORD,
    CST,
    CW_FAULT_RESET_BIT,
    EMCY_BASE,
    ERROR_CODE,
    ERROR_REGISTER,
    FAULT,
    FAULT_REACTION_ACTIVE,
    FAULT_REACTION_OPTION,
    FAULT_RESET,
    HEARTBEAT_BASE,
    MAX_TORQUE,
    MODES_DISPLAY,
    MODES_OF_OPERATION,
    NMT_ID,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_NODE,
    OPERATION_ENABLED,
    POSITION_ACTUAL,
    POSITION_ENCODER_RESOLUTION,
    POWERED,
    QUICK_STOP_ACTIVE,
    QUICK_STOP_OPTION,
    RATED_TORQUE,
    READY_TO_SWITCH_ON,
    RPDO_COMM,
    RPDO_MAP,
    SDO_TX_BASE,
    STATES,
    STATUSWORD,
    SW_FOLLOWS_COMMAND,
    SW_QUICK_STOP,
    SW_REMOTE,
    SW_TARGET_REACHED,
    SW_VOLTAGE_ENABLED,
    SW_WARNING,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    SYNC_ID,
    TARGET_TORQUE,
    TORQUE_ACTUAL,
    TPDO_COMM,
    TPDO_MAP,
    TRANSITIONS,
    TWO_PI,
    VELOCITY_ACTUAL,
    VELOCITY_ENCODER_RESOLUTION,
    command_of,
)
from drivers.can.emulator import Plant, SharedArm

MODES = ("lockstep", "realtime")
STANDSTILL_RAD_S = 0.02
"""The drive's own stop is over when its shaft turns slower than this (rad/s) for
``STANDSTILL_SYNCS`` SYNCs, or after ``STOP_TIMEOUT_S``."""
STANDSTILL_SYNCS = 2
STOP_TIMEOUT_S = 1.0
POLL_S = 0.01
"""In process: how often frames of other nodes on the channel are looked for."""

_I16 = struct.Struct("<h")
_U16 = struct.Struct("<H")
_I32 = struct.Struct("<i")
_U8 = struct.Struct("<B")
_I8 = struct.Struct("<b")
_U32 = struct.Struct("<I")

# The error register 0x1001's class bit for an error code's class (CiA 301 table 47).
_REGISTER_CLASS = {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10, 0x6: 0x20}


def error_register_for(code: int) -> int:
    """The error register 0x1001 a drive reports with error code ``code``: generic, and the
    code's class (current, voltage, temperature, communication, device profile)."""
    return 0x01 | _REGISTER_CLASS.get(code >> 12, 0)


@dataclass
class DriveStats:
    """What the emulated drives did, for tests and reports."""

    syncs: int = 0
    rpdos: int = 0
    tpdos: int = 0
    dropped: int = 0
    emcys: int = 0
    sdo_requests: int = 0
    ticks: int = 0  # plant periods advanced by this bus
    cpu_s: float = 0.0  # CPU time spent handling the host's frames in its thread (in process)


class EmulatedDrive:
    """One CiA 402 drive: a canopen ``LocalNode`` and its state machine (module docstring).

    ``units`` are the drive's as commissioned: written into its dictionary (0x608F, 0x6090,
    0x6076, 0x6072) over the EDS's defaults, as a DCF would set them.
    """

    def __init__(self, node_id: int, eds: str, units: DriveUnits) -> None:
        import canopen

        self.node_id = int(node_id)
        self.units = units
        od = load_dictionary(eds, self.node_id, f"emulated drive {node_id}")
        self.node = canopen.LocalNode(self.node_id, od)
        self.od = od
        self.state = SWITCH_ON_DISABLED  # after the automatic transitions 0 and 1 at power-up
        self.transitions: list[int] = []  # the standard's numbers, in the order taken
        self._last_controlword = 0
        self._dirty: set[tuple[str, int]] = set()  # PDOs whose configuration was written
        self._subscribed: dict[tuple[str, int], int] = {}  # PDO -> COB-ID it listens on
        self.error_code = 0
        self.warning = False
        self.silent = False
        self.heartbeat_lost = False
        self._stop_syncs = 0  # SYNCs in the present quick stop or fault reaction
        self._still = 0
        self.halted = False  # the present quick stop is done (statusword bit 10)
        self.hold = 0.0  # shaft position the drive's own stop holds, rad
        self.hold_torque = 0.0  # and the torque it keeps from before the stop (N m at the shaft)
        self._tpdo_counters: dict[int, int] = {}
        set_u32 = self.node.set_data
        set_u32(POSITION_ENCODER_RESOLUTION, 1, _U32.pack(round(units.position_per_rev)))
        set_u32(POSITION_ENCODER_RESOLUTION, 2, _U32.pack(1))
        if VELOCITY_ENCODER_RESOLUTION in od:
            set_u32(VELOCITY_ENCODER_RESOLUTION, 1, _U32.pack(round(units.velocity_per_rev_s)))
            set_u32(VELOCITY_ENCODER_RESOLUTION, 2, _U32.pack(1))
        set_u32(RATED_TORQUE, 0, _U32.pack(round(units.rated_torque * 1000.0)))
        self.node.set_data(MAX_TORQUE, 0, _U16.pack(units.max_permille))
        self.node.add_write_callback(self._on_write)

    # -- the dictionary ----------------------------------------------------------------------

    def value(self, index: int, subindex: int = 0) -> int:
        """An integer object of the dictionary, decoded by canopen's variable."""
        obj: Any = self.node.sdo[index]
        return int(obj[subindex].raw if subindex else obj.raw)

    def _pdos(self, kind: str) -> dict[int, Any]:
        """The node's RPDO or TPDO maps by number (canopen's ``PdoMaps``)."""
        pdos = self.node.rpdo if kind == "rpdo" else self.node.tpdo
        return dict(pdos.map or {})

    def _raw(self, index: int, fmt: struct.Struct) -> int:
        value: int = fmt.unpack(self.node.get_data(index, 0))[0]
        return value

    def _set(self, index: int, fmt: struct.Struct, value: int) -> None:
        self.node.data_store.setdefault(index, {})[0] = fmt.pack(value)

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        """A write to the dictionary (SDO or RPDO), before canopen stores it: refuse what the
        drive cannot take (SDO abort), note PDO configuration to re-read."""
        from canopen.sdo import SdoAbortedError

        if index == MODES_OF_OPERATION:
            if _I8.unpack(data)[0] not in (0, CST):
                raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
            self.node.data_store.setdefault(MODES_DISPLAY, {})[0] = bytes(data)  # at once
        for kind, comm, mapping in (("rpdo", RPDO_COMM, RPDO_MAP), ("tpdo", TPDO_COMM, TPDO_MAP)):
            if comm <= index < comm + 0x200:
                self._dirty.add((kind, index - comm + 1))
            elif mapping <= index < mapping + 0x200:
                if subindex > 0:
                    self._check_entry(_U32.unpack(data)[0], kind == "rpdo")
                else:
                    self._check_length(kind, index, data[0])
                self._dirty.add((kind, index - mapping + 1))

    def _check_entry(self, entry: int, receive: bool) -> None:
        from canopen.sdo import SdoAbortedError

        index, subindex, bits = entry >> 16, entry >> 8 & 0xFF, entry & 0xFF
        if not index:
            return
        try:
            var = self.node._find_object(index, subindex)
        except SdoAbortedError:
            raise SdoAbortedError(0x06040041) from None  # cannot be mapped
        writable = "w" in var.access_type
        if not var.pdo_mappable or len(var) != bits or (receive and not writable):
            raise SdoAbortedError(0x06040041)

    def _check_length(self, kind: str, index: int, count: int) -> None:
        from canopen.sdo import SdoAbortedError

        bits = 0
        for sub in range(1, count + 1):
            try:
                entry = _U32.unpack(self.node.get_data(index, sub))[0]
            except SdoAbortedError:
                raise SdoAbortedError(0x06040042) from None
            bits += entry & 0xFF
        if bits > 64:
            raise SdoAbortedError(0x06040042)  # PDO length exceeded

    def refresh_pdos(self) -> None:
        """Re-read the PDO configuration the master wrote (canopen's ``read``, from the
        dictionary), and listen on the RPDOs' COB-IDs it now names."""
        network = self.node.network
        for kind, number in sorted(self._dirty):
            pdo = self._pdos(kind).get(number)
            if pdo is None:
                continue
            old = self._subscribed.pop((kind, number), None)
            if old is not None and old in network.subscribers and (
                    pdo.on_message in network.subscribers[old]):
                network.unsubscribe(old, pdo.on_message)
            pdo.read()  # subscribes an enabled PDO's COB-ID (canopen)
            if pdo.enabled:
                self._subscribed[(kind, number)] = pdo.cob_id
            if kind == "rpdo" and self._on_rpdo not in pdo.callbacks:
                pdo.add_callback(self._on_rpdo)
        self._dirty.clear()

    def start(self) -> None:
        """Power-up: the PDOs of the EDS read, boot-up, PRE-OPERATIONAL (heartbeat from 0x1017)."""
        self._dirty = {(kind, n) for kind in ("rpdo", "tpdo") for n in self._pdos(kind)}
        self.refresh_pdos()
        self.boot()

    def boot(self) -> None:
        self.node.nmt.send_command(NMT_RESET_NODE)  # INITIALISING: the boot-up message
        self.node.nmt.send_command(NMT_PRE_OPERATIONAL)  # heartbeat starts from 0x1017
        if self.heartbeat_lost or self.silent:
            self.node.nmt.stop_heartbeat()

    def _on_rpdo(self, pdo: Any) -> None:
        """A received RPDO into the dictionary (it acts at the next SYNC)."""
        if self.silent or self.node.nmt.state != "OPERATIONAL":
            return
        for var in pdo.map:
            if var.length:
                self.node.set_data(var.index, var.subindex, var.get_data())

    # -- the state machine, at each SYNC -------------------------------------------------------

    @property
    def statusword(self) -> int:
        """The statusword 0x6041 of the present state."""
        bits = STATES[self.state][1] | SW_REMOTE
        if self.state != QUICK_STOP_ACTIVE:
            bits |= SW_QUICK_STOP
        if self.state in POWERED or self.state in (READY_TO_SWITCH_ON, SWITCHED_ON):
            bits |= SW_VOLTAGE_ENABLED
        if self.warning:
            bits |= SW_WARNING
        if self.state == OPERATION_ENABLED and self._raw(MODES_OF_OPERATION, _I8) == CST:
            bits |= SW_FOLLOWS_COMMAND
        if self.state == QUICK_STOP_ACTIVE and self.halted:
            bits |= SW_TARGET_REACHED
        return bits

    def _go(self, state: str, number: int) -> None:
        self.state = state
        self.transitions.append(number)
        self._stop_syncs = 0
        self._still = 0
        self.halted = False

    def step_state(self, q_m: float) -> None:
        """The SYNC's transition: the fault, the controlword's command (the value the last RPDO
        or SDO wrote), the automatic ends of the drive's own stops. ``q_m``: the shaft angle
        now (where a stop that begins holds)."""
        if self.state == OPERATION_ENABLED:
            # A stop that begins now holds here, with the torque the drive was giving (its
            # position loop's integrator had settled there): an arm at rest stays at rest.
            self.hold, self.hold_torque = q_m, self.torque_command()
        if self.error_code and self.state not in (FAULT, FAULT_REACTION_ACTIVE):
            self._go(FAULT_REACTION_ACTIVE, 13)
            return
        controlword = self._raw(CONTROLWORD, _U16)
        rising = controlword & CW_FAULT_RESET_BIT and not (
            self._last_controlword & CW_FAULT_RESET_BIT)
        self._last_controlword = controlword
        if self.state == OPERATION_ENABLED and (
                self.silent or self.node.nmt.state != "OPERATIONAL"):
            # The master gone (NMT left OPERATIONAL, or the drive hears nothing): the abort
            # connection option 0x6007 of a quick stop.
            self._go(QUICK_STOP_ACTIVE, 11)
            return
        if rising and self.state == FAULT:
            self.error_code = 0
            self._set(ERROR_CODE, _U16, 0)
            self.node.data_store.setdefault(ERROR_REGISTER, {})[0] = b"\x00"
            self.node.emcy.reset()
            self._go(*TRANSITIONS[(FAULT, FAULT_RESET)])
            return
        command = command_of(controlword)
        if command is None:
            return
        if self.state == QUICK_STOP_ACTIVE and command == "enable operation" and (
                not 5 <= self._raw(QUICK_STOP_OPTION, _I16) <= 8):
            return
        found = TRANSITIONS.get((self.state, command))
        if found is not None:
            if found[0] == QUICK_STOP_ACTIVE and self._raw(QUICK_STOP_OPTION, _I16) == 0:
                self._go(SWITCH_ON_DISABLED, 12)  # option 0: the drive function disabled
                return
            self._go(*found)

    def end_stops(self, qd_m: float, period: float) -> None:
        """A quick stop or fault reaction is over at standstill (or its time bound): the fault
        reaction ends in FAULT, the quick stop in SWITCH ON DISABLED (option codes 1..4) or
        holding in QUICK STOP ACTIVE with bit 10 set (5..8)."""
        if self.state not in (QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
            return
        self._stop_syncs += 1
        self._still = self._still + 1 if abs(qd_m) < STANDSTILL_RAD_S else 0
        done = self._still >= STANDSTILL_SYNCS or self._stop_syncs * period >= STOP_TIMEOUT_S
        if self.state == FAULT_REACTION_ACTIVE:
            if done or self._raw(FAULT_REACTION_OPTION, _I16) == 0:
                self._go(FAULT, 14)
        elif done and 1 <= self._raw(QUICK_STOP_OPTION, _I16) <= 4:
            self._go(SWITCH_ON_DISABLED, 12)
        elif done:
            self.halted = True  # options 5..8: the drive holds in QUICK STOP ACTIVE

    def torque_command(self) -> float:
        """The torque the power stage gives from this SYNC on (N m at the shaft), in
        OPERATION ENABLED: the target torque within the max torque 0x6072."""
        top = self._raw(MAX_TORQUE, _U16)
        permille = max(-top, min(top, self._raw(TARGET_TORQUE, _I16)))
        return permille * self.units.rated_torque / 1000.0

    def sample(self, q_m: float, qd_m: float, tau_m: float) -> None:
        """The actual values at this SYNC into the dictionary (what the TPDOs carry)."""
        u = self.units
        counts = round(q_m / TWO_PI * u.position_per_rev)
        self._set(POSITION_ACTUAL, _I32, (counts + 2**31) % 2**32 - 2**31)  # the counter wraps
        velocity = round(qd_m / TWO_PI * u.velocity_per_rev_s)
        self._set(VELOCITY_ACTUAL, _I32, max(-(2**31), min(2**31 - 1, velocity)))
        torque = round(tau_m / u.rated_torque * 1000.0)
        self._set(TORQUE_ACTUAL, _I16, max(-32768, min(32767, torque)))
        self._set(STATUSWORD, _U16, self.statusword)
        self._set(MODES_DISPLAY, _I8, self._raw(MODES_OF_OPERATION, _I8))
        self._set(ERROR_CODE, _U16, self.error_code)

    def transmit_tpdos(self, dropped: Callable[[], bool], stats: DriveStats) -> None:
        """The synchronous TPDOs (transmission type 1..240: every n-th SYNC), filled from the
        dictionary and sent, unless ``dropped()`` says this one is lost."""
        for number, pdo in self._pdos("tpdo").items():
            if not pdo.enabled or pdo.trans_type is None or not 1 <= pdo.trans_type <= 240:
                continue
            count = self._tpdo_counters.get(number, 0) + 1
            self._tpdo_counters[number] = count
            if count % pdo.trans_type:
                continue
            for var in pdo.map:
                if var.length:
                    var.set_data(self.node.get_data(var.index, var.subindex))
            if dropped():
                stats.dropped += 1
                continue
            pdo.transmit()
            stats.tpdos += 1

    # -- faults ------------------------------------------------------------------------------

    def fault(self, code: int, *, emcy: bool = True) -> None:
        """The drive faults with ``code`` (0x603F, 0x1001), announced by an EMCY if ``emcy``."""
        self.error_code = int(code)
        register = error_register_for(code)
        self.node.data_store.setdefault(ERROR_REGISTER, {})[0] = bytes((register,))
        self._set(ERROR_CODE, _U16, self.error_code)
        if emcy and not self.silent:
            self.node.emcy.send(self.error_code, register)

    def warn(self, code: int) -> None:
        """A warning EMCY: the drive goes on (statusword bit 7)."""
        self.warning = True
        if not self.silent:
            self.node.emcy.send(int(code), error_register_for(code))

    def lose_heartbeat(self) -> None:
        self.heartbeat_lost = True
        self.node.nmt.stop_heartbeat()

    def go_silent(self) -> None:
        self.silent = True
        self.node.nmt.stop_heartbeat()


class _Outlet(can.BusABC):
    """The drives' side of the bus for canopen's ``Network``: what it sends goes to ``send``
    of the ``DriveBus`` (the host's queue in process, else the real bus)."""

    def __init__(self, deliver: Callable[[can.Message], None]) -> None:
        self._out = deliver
        self.channel_info = "emulated CiA 402 drives"
        super().__init__(channel="emulated CiA 402 drives")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._out(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if timeout:
            time.sleep(min(timeout, 0.01))
        return None, False


class DriveBus:
    """One bus's emulated drives in front of ``plant`` (a ``BusView`` of the shared arm, in
    the drives' terms). See the module docstring.

    ``bus``: a python-can bus of its own (``malc emulate``; the drives shut it down in
    ``stop``), or None in process (``connect``; ``channel`` is then the ``virtual`` channel
    other nodes join). ``hold_kp``, ``hold_kd``: the drives' own stop's gains at the shaft.
    """

    def __init__(
        self,
        bus: can.BusABC | None,
        drives: Sequence[EmulatedDrive],
        plant: Any,
        *,
        mode: str = "lockstep",
        channel: str = "",
        hold_kp: Sequence[float] = (),
        hold_kd: Sequence[float] = (),
        faults: DriveFaults | None = None,
    ) -> None:
        import canopen

        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        self.bus = bus
        self.channel = channel
        self.drives = list(drives)
        self.plant = plant
        self.mode = mode
        self.period = float(plant.period)
        n = len(self.drives)
        self._index = {d.node_id: k for k, d in enumerate(self.drives)}
        self._deliver: Callable[[can.Message], None] | None = None
        self._outlet = _Outlet(self._send)
        self.network = canopen.Network(self._outlet)
        for drive in self.drives:
            self.network[drive.node_id] = drive.node
        self.network.subscribe(SYNC_ID, self._on_sync)
        self.network.subscribe(NMT_ID, self._on_nmt)
        self._own = {base + d.node_id for d in self.drives
                     for base in (EMCY_BASE, SDO_TX_BASE, HEARTBEAT_BASE, 0x180, 0x280, 0x380,
                                  0x480)}
        self.hold_kp = np.array(list(hold_kp) or [0.0] * n, float)
        self.hold_kd = np.array(list(hold_kd) or [0.0] * n, float)
        # The plant's command in the drives' terms, rows q_ref, qd_ref, kp, kd, tau_ff.
        self._command = np.zeros((5, n))
        self._q = np.zeros(n)
        self._qd = np.zeros(n)
        self._tau = np.zeros(n)
        faults = faults or DriveFaults()
        self._faults = faults
        self._rng = np.random.default_rng(faults.seed)
        self._drop = faults.drop
        self.stats = DriveStats()
        self.error: BaseException | None = None
        self._lock = threading.RLock()
        self._running = threading.Event()
        self._threads: list[threading.Thread] = []
        self._tap: can.BusABC | None = None
        self._started = False
        plant.read(self._q, self._qd, self._tau)

    # -- lifecycle ---------------------------------------------------------------------------

    def connect(self, deliver: Callable[[can.Message], None]) -> None:
        """Serve in process: frames the drives send go to ``deliver`` (the host's end)."""
        if self.bus is not None:
            raise ValueError("these drives answer on a bus of their own")
        self._deliver = deliver

    def start(self) -> DriveBus:
        """Power the drives up and start answering (module docstring)."""
        with self._lock:
            for drive in self.drives:
                drive.start()
        self._started = True
        self._running.set()
        if self.bus is not None:
            self._spawn(self._run_bus, "bus")
        elif self.channel:
            self._tap = can.Bus(interface="virtual", channel=self.channel)
            self._spawn(self._run_tap, "tap")
        if self.mode == "realtime":
            self._spawn(self._run_clock, "clock")
        return self

    def _spawn(self, target: Callable[[], None], what: str) -> None:
        thread = threading.Thread(target=self._guard(target), daemon=True,
                                  name=f"cia402-drives-{what}")
        self._threads.append(thread)
        thread.start()

    def _guard(self, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except BaseException as exc:  # noqa: BLE001 - reported to the host, not lost
                self.error = exc
        return run

    def stop(self) -> None:
        """Stop the threads and heartbeats, shut the bus down, close the plant. Twice is fine."""
        self._started = False
        self._running.clear()
        for thread in self._threads:
            thread.join(timeout=5.0)
        self._threads.clear()
        with self._lock:
            for drive in self.drives:
                drive.node.nmt.stop_heartbeat()
        try:
            for bus in (self._tap, self.bus, self._outlet):
                if bus is not None:
                    bus.shutdown()
            self._tap = None
        finally:
            self.plant.close()

    def __enter__(self) -> DriveBus:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        return self._started and self.error is None and all(t.is_alive() for t in self._threads)

    # -- frames ------------------------------------------------------------------------------

    def handle(self, msg: can.Message) -> None:
        """In process: a frame from the host, handled (with anything other nodes sent before
        it, in order) before this returns. The frame itself is read from the channel's tap,
        where the host's end has put it; without a tap it is handled directly. The CPU time
        it takes, in the host's thread, is counted (``stats.cpu_s``): the host's own is the
        rest."""
        began = time.thread_time()
        if self._tap is None:
            with self._lock:
                self._dispatch(msg)
        else:
            self._drain()
        self.stats.cpu_s += time.thread_time() - began

    def _drain(self) -> None:
        assert self._tap is not None
        with self._lock:
            while (msg := self._tap.recv(timeout=0.0)) is not None:
                self._dispatch(msg)

    def _run_tap(self) -> None:
        while self._running.is_set():
            self._drain()
            time.sleep(POLL_S)

    def _run_bus(self) -> None:
        assert self.bus is not None
        while self._running.is_set():
            msg = self.bus.recv(timeout=0.05)
            if msg is not None:
                with self._lock:
                    self._dispatch(msg)

    def _dispatch(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        can_id = msg.arbitration_id
        if can_id in self._own:
            return  # the drives' own frames, seen again on the channel
        if 0x600 < can_id < 0x680:
            drive = self._index.get(can_id - 0x600)
            if drive is None or self.drives[drive].silent:
                return
            self.stats.sdo_requests += 1
        elif 0x200 <= can_id < 0x580:
            drive = self._index.get(can_id & 0x7F)
            if drive is None or self.drives[drive].silent:
                return
            self.stats.rpdos += 1
        for drive_ in self.drives:
            if drive_._dirty:
                drive_.refresh_pdos()
        self.network.notify(can_id, msg.data, msg.timestamp)

    def _send(self, msg: can.Message) -> None:
        node = msg.arbitration_id & 0x7F
        k = self._index.get(node)
        if k is not None and self.drives[k].silent:
            return
        if self._deliver is not None:
            self._deliver(msg)
        else:
            assert self.bus is not None
            self.bus.send(msg, timeout=0.1)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """After canopen's NMT slave took a command: a reset reboots (boot-up, PRE-OP)."""
        for drive in self.drives:
            if drive.node.nmt.state == "INITIALISING" and not drive.silent:
                drive.boot()

    # -- SYNC --------------------------------------------------------------------------------

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Each drive samples, transits and answers; then the plant takes the new torques
        (lockstep: the arm steps once every bus had its SYNC)."""
        self.stats.syncs += 1
        self._inject(self.stats.syncs)
        self.plant.read(self._q, self._qd, self._tau)
        c = self._command
        for k, drive in enumerate(self.drives):
            if drive.node.nmt.state not in ("OPERATIONAL", "PRE-OPERATIONAL"):
                continue
            q_m, qd_m = float(self._q[k]), float(self._qd[k])
            if drive.node.nmt.state == "OPERATIONAL" or drive.state in POWERED:
                drive.end_stops(qd_m, self.period)
                drive.step_state(q_m)
            drive.sample(q_m, qd_m, float(self._tau[k]))
            if drive.node.nmt.state == "OPERATIONAL" and not drive.silent:
                drive.transmit_tpdos(self._dropped, self.stats)
            if drive.state == OPERATION_ENABLED:
                c[:, k] = (q_m, 0.0, 0.0, 0.0, drive.torque_command())
            elif drive.state in (QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE):
                c[:, k] = (drive.hold, 0.0, self.hold_kp[k], self.hold_kd[k], drive.hold_torque)
            else:
                c[:, k] = 0.0  # power stage off: the joint is free
        if self.mode == "lockstep":
            self.plant.step(c[0], c[1], c[2], c[3], c[4])
            self.stats.ticks += 1
            submit = getattr(self.plant, "submit", None)
            if submit is not None:
                submit(self)

    def _stepped(self) -> None:
        """Lockstep on a shared arm: the arm stepped (the TPDOs went at the SYNC, before it)."""

    def _dropped(self) -> bool:
        return bool(self._drop) and float(self._rng.random()) < self._drop

    def _inject(self, syncs: int) -> None:
        f = self._faults
        for node, after, act in (
            (f.error_node, f.error_after, lambda d: d.fault(f.error_code, emcy=f.error_emcy)),
            (f.warning_node, f.warning_after, lambda d: d.warn(f.warning_code)),
            (f.heartbeat_node, f.heartbeat_after, EmulatedDrive.lose_heartbeat),
            (f.silent_node, f.silent_after, EmulatedDrive.go_silent),
        ):
            if node and node in self._index and syncs == max(after, 1):
                act(self.drives[self._index[node]])

    def _run_clock(self) -> None:
        """Real time: the plant steps every period with the torques of the last SYNC."""
        period = self.period
        clock = time.monotonic
        next_step = clock() + period
        while self._running.is_set():
            now = clock()
            if now >= next_step:
                with self._lock:
                    c = self._command
                    self.plant.step(c[0], c[1], c[2], c[3], c[4])
                    self.stats.ticks += 1
                next_step += period
                if now - next_step > 10 * period:
                    next_step = now + period  # fell far behind (the machine stalled): resync
                continue
            time.sleep(min(next_step - now, period))

    # -- controls (thread-safe) --------------------------------------------------------------

    def drive(self, node_id: int) -> EmulatedDrive:
        return self.drives[self._index[node_id]]

    def set_fault(self, node_id: int, code: int, *, emcy: bool = True) -> None:
        """Fault drive ``node_id`` with ``code`` now (at the next SYNC it leaves its state)."""
        with self._lock:
            self.drive(node_id).fault(code, emcy=emcy)

    def set_warning(self, node_id: int, code: int) -> None:
        with self._lock:
            self.drive(node_id).warn(code)

    def set_heartbeat_lost(self, node_id: int) -> None:
        with self._lock:
            self.drive(node_id).lose_heartbeat()

    def set_silent(self, node_id: int) -> None:
        with self._lock:
            self.drive(node_id).go_silent()

    def set_drop(self, fraction: float) -> None:
        with self._lock:
            self._drop = float(fraction)

    def set_state(self, q: Sequence[float], qd: Sequence[float] | None = None) -> None:
        """Put this bus's joints at shaft positions ``q`` (rad) and velocities ``qd``."""
        with self._lock:
            rest = np.zeros(len(self.drives)) if qd is None else np.asarray(qd, float)
            self.plant.reset_state(np.asarray(q, float), rest)
            self.plant.read(self._q, self._qd, self._tau)

    @property
    def arm(self) -> Any:
        """The shared arm behind the plant view (``SharedArm``), or None for a plain plant."""
        return getattr(self.plant, "arm", None)


# -- building the emulated drives of a config ---------------------------------------------------

def shared_arm(settings: Cia402Config, plant: Plant, joints: int, *,
               mode: str | None = None) -> SharedArm:
    """The arm behind every bus of ``settings``, with its joint mapping (``SharedArm``)."""
    joints_of, start = [], 0
    for bus in settings.bus_list():
        joints_of.append(slice(start, start + len(bus.node_ids)))
        start += len(bus.node_ids)
    return SharedArm(plant, joint_mapping(settings, joints), joints_of,
                     mode=mode or settings.emulator_mode)


def drive_bus_for(
    settings: Cia402Config,
    files: Sequence[DriveFile],
    arm: SharedArm,
    b: int,
    bus: can.BusABC | None,
    *,
    damping: Sequence[float] = (),
    channel: str = "",
    mode: str | None = None,
) -> DriveBus:
    """The emulated drives of bus ``b`` (from 0) of ``settings``, in front of ``arm``: each
    drive commissioned with its file's units; its own stop's gains (``emulator_hold_kp``,
    ``emulator_hold_kd``, else 0 and ``damping``) turned to its shaft through the gear."""
    view = arm.views[b]
    joints = view.joints
    n = arm.mapping.joints
    kp = settings.per_joint("emulator_hold_kp", n, 0.0)
    kd = settings.per_joint("emulator_hold_kd", n, 1.0)
    if not settings.emulator_hold_kd and damping:
        kd = [float(x) for x in damping]
    gain = arm.mapping.gain
    config = settings.bus_list()[b]
    drives = [EmulatedDrive(node, files[j].path, files[j].units)
              for node, j in zip(config.node_ids, range(joints.start, joints.stop), strict=True)]
    faults = settings.faults if settings.faults.bus in (0, b + 1) else None
    return DriveBus(
        bus, drives, view, mode=mode or settings.emulator_mode, channel=channel,
        hold_kp=[kp[j] * gain[j] for j in range(joints.start, joints.stop)],
        hold_kd=[kd[j] * gain[j] for j in range(joints.start, joints.stop)],
        faults=faults,
    )


def torque_limits(settings: Cia402Config, files: Sequence[DriveFile]) -> list[float]:
    """Each joint's torque at most (N m): its drive's max torque through its gear, the
    emulated plant's clamp."""
    gear = settings.per_joint("gear_ratio", len(files), 1.0)
    return [f.units.max_torque * g for f, g in zip(files, gear, strict=True)]


def serve_drives(
    settings: Cia402Config,
    arm: ArmDescription,
    make_plant: Callable[[list[float]], Plant],
) -> Cia402Config:
    """Serve every bus of ``settings`` in process (``drivers.can.emulator.bus``) with emulated
    drives, one arm behind all of them (``make_plant(torque_limits)``, built afresh when the
    driver opens its buses again); the settings for the driver: the same, on interface
    ``malc-emulator``. Nothing runs until the driver opens a bus."""
    import dataclasses
    import functools

    from drivers.can.emulator.bus import serve

    files = drive_files(settings, arm.joints)
    limits = torque_limits(settings, files)
    lock = threading.Lock()
    current: list[SharedArm] = []
    opened: set[int] = set()
    buses = settings.bus_list()

    def member(b: int) -> DriveBus:
        with lock:
            # A bus opened again (the driver reopened), or the arm closed: a fresh arm.
            if not current or current[0].closed or b in opened:
                current[:] = [shared_arm(settings, make_plant(limits), arm.joints)]
                opened.clear()
            opened.add(b)
            return drive_bus_for(settings, files, current[0], b, None, damping=arm.damping,
                                 channel=buses[b].channel)

    for b, bus in enumerate(buses):
        serve(bus.channel, functools.partial(member, b))
    if not settings.buses:
        return dataclasses.replace(settings, interface="malc-emulator")
    return dataclasses.replace(settings, buses=[
        dataclasses.replace(bus, interface="malc-emulator") for bus in settings.buses])


def drives_on_buses(
    settings: Cia402Config,
    arm: ArmDescription,
    make_plant: Callable[[list[float]], Plant],
    buses: Sequence[can.BusABC],
) -> list[DriveBus]:
    """The emulated drives of every bus of ``settings`` on the open ``buses`` (their own, one
    per bus in the config's order: ``malc emulate``), in real time, one arm behind all of them;
    not started. Each ``DriveBus`` shuts its bus down in ``stop``."""
    files = drive_files(settings, arm.joints)
    if len(buses) != len(settings.bus_list()):
        raise ValueError(f"{len(buses)} buses given, the config has {len(settings.bus_list())}")
    shared = shared_arm(settings, make_plant(torque_limits(settings, files)), arm.joints,
                        mode="realtime")
    return [drive_bus_for(settings, files, shared, b, bus, damping=arm.damping, mode="realtime")
            for b, bus in enumerate(buses)]
