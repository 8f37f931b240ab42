"""CiA 402 over CANopen in numbers: objects, the drive's state machine, malc's PDOs, the bus budget.

No I/O. The driver (``drivers.can.cia402.driver``) and the emulated drive
(``drivers.can.cia402.drive``) read the same tables here, and the tests check them against
canopen's own (``canopen.profiles.p402``, its PDO codecs): a shared misunderstanding would
otherwise pass every test.

The state machine is data: ``STATES`` (each state's statusword mask and bits, CiA 402
table 30), ``COMMANDS`` (the controlword's commands, table 28, in the order they are decoded) and
``TRANSITIONS`` (state and command to the next state, with the standard's transition number).
The PDOs malc maps are ``RPDO1``, ``TPDO1`` and ``TPDO2`` (PROTOCOL.md, Objects);
``PdoCodec`` packs and unpacks one of them with ``struct``, per tick without allocating.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass

# -- CiA 301 communication objects ------------------------------------------------------------
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COMM_CYCLE_PERIOD = 0x1006
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018
RPDO_COMM = 0x1400
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00

# -- CiA 402 drive profile objects ------------------------------------------------------------
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
QUICK_STOP_OPTION = 0x605A
FAULT_REACTION_OPTION = 0x605E
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
VELOCITY_ACTUAL = 0x606C
TARGET_TORQUE = 0x6071
MAX_TORQUE = 0x6072
RATED_TORQUE = 0x6076
TORQUE_ACTUAL = 0x6077
POSITION_ENCODER_RESOLUTION = 0x608F
VELOCITY_ENCODER_RESOLUTION = 0x6090
GEAR_RATIO = 0x6091
FEED_CONSTANT = 0x6092
POSITION_FACTOR = 0x6093
SUPPORTED_DRIVE_MODES = 0x6502

NAMES = {
    DEVICE_TYPE: "device type", ERROR_REGISTER: "error register",
    COMM_CYCLE_PERIOD: "communication cycle period", PRODUCER_HEARTBEAT: "producer heartbeat",
    IDENTITY: "identity", ERROR_CODE: "error code", CONTROLWORD: "controlword",
    STATUSWORD: "statusword", QUICK_STOP_OPTION: "quick stop option code",
    FAULT_REACTION_OPTION: "fault reaction option code",
    MODES_OF_OPERATION: "modes of operation", MODES_DISPLAY: "modes of operation display",
    POSITION_ACTUAL: "position actual value", VELOCITY_ACTUAL: "velocity actual value",
    TARGET_TORQUE: "target torque", MAX_TORQUE: "max torque", RATED_TORQUE: "motor rated torque",
    TORQUE_ACTUAL: "torque actual value",
    POSITION_ENCODER_RESOLUTION: "position encoder resolution",
    VELOCITY_ENCODER_RESOLUTION: "velocity encoder resolution", GEAR_RATIO: "gear ratio",
    FEED_CONSTANT: "feed constant", POSITION_FACTOR: "position factor",
    SUPPORTED_DRIVE_MODES: "supported drive modes",
}


def object_name(index: int, subindex: int = 0) -> str:
    """``0x6041 (statusword)``, ``0x1A00:02``: an object as messages name it."""
    where = f"0x{index:04X}" + (f":{subindex:02X}" if subindex else "")
    if index in NAMES:
        return f"{where} ({NAMES[index]})"
    for base, kind in ((RPDO_COMM, "RPDO communication"), (RPDO_MAP, "RPDO mapping"),
                       (TPDO_COMM, "TPDO communication"), (TPDO_MAP, "TPDO mapping")):
        if base <= index < base + 0x200:
            return f"{where} ({kind} {index - base + 1})"
    return where


CST = 10
"""Modes of operation 0x6060: cyclic synchronous torque."""
CST_SUPPORTED = 1 << 9
"""Supported drive modes 0x6502: the CST bit."""
DEVICE_PROFILE_402 = 0x0192
"""Device type 0x1000, its low 16 bits: the CiA 402 drive profile."""

# -- COB-IDs of the pre-defined connection set (CiA 301) ---------------------------------------
NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
SDO_TX_BASE = 0x580  # server to client: the drive's answers
SDO_RX_BASE = 0x600  # client to server: requests to the drive
HEARTBEAT_BASE = 0x700

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82

HEARTBEAT_STATES = {0x00: "BOOT-UP", 0x04: "STOPPED", 0x05: "OPERATIONAL",
                    0x7F: "PRE-OPERATIONAL"}

# -- the CiA 402 state machine ----------------------------------------------------------------
NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY_TO_SWITCH_ON = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

STATES: dict[str, tuple[int, int]] = {
    NOT_READY: (0x4F, 0x00),
    SWITCH_ON_DISABLED: (0x4F, 0x40),
    READY_TO_SWITCH_ON: (0x6F, 0x21),
    SWITCHED_ON: (0x6F, 0x23),
    OPERATION_ENABLED: (0x6F, 0x27),
    QUICK_STOP_ACTIVE: (0x6F, 0x07),
    FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    FAULT: (0x4F, 0x08),
}
"""Each state's (mask, bits) in the statusword 0x6041 (CiA 402 table 30)."""

SW_READY = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # active low: 0 while a quick stop is active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9  # the controlword is obeyed (the drive is under the bus's control)
SW_TARGET_REACHED = 1 << 10  # in QUICK STOP ACTIVE: the stop is done, the drive holds
SW_FOLLOWS_COMMAND = 1 << 12  # CSP/CSV/CST: the drive follows the target value

# The controlword 0x6040's commands (CiA 402 table 28) as (mask, bits), decoded in this order;
# bit 7's rising edge is the fault reset, handled before the table.
SHUTDOWN = "shutdown"
SWITCH_ON = "switch on"  # also "disable operation" from OPERATION ENABLED
ENABLE_OPERATION = "enable operation"
QUICK_STOP = "quick stop"
DISABLE_VOLTAGE = "disable voltage"
FAULT_RESET = "fault reset"

COMMANDS: tuple[tuple[str, int, int], ...] = (
    (ENABLE_OPERATION, 0x8F, 0x0F),
    (SWITCH_ON, 0x8F, 0x07),
    (SHUTDOWN, 0x87, 0x06),
    (QUICK_STOP, 0x86, 0x02),
    (DISABLE_VOLTAGE, 0x82, 0x00),
)
CW_FAULT_RESET_BIT = 0x80

CONTROLWORD_OF = {
    SHUTDOWN: 0x0006, SWITCH_ON: 0x0007, ENABLE_OPERATION: 0x000F, QUICK_STOP: 0x0002,
    DISABLE_VOLTAGE: 0x0000, FAULT_RESET: 0x0080,
}
"""The controlword the driver sends for each command."""

TRANSITIONS: dict[tuple[str, str], tuple[str, int]] = {
    (SWITCH_ON_DISABLED, SHUTDOWN): (READY_TO_SWITCH_ON, 2),
    (READY_TO_SWITCH_ON, SWITCH_ON): (SWITCHED_ON, 3),
    (SWITCHED_ON, ENABLE_OPERATION): (OPERATION_ENABLED, 4),
    (OPERATION_ENABLED, SWITCH_ON): (SWITCHED_ON, 5),
    (SWITCHED_ON, SHUTDOWN): (READY_TO_SWITCH_ON, 6),
    (READY_TO_SWITCH_ON, QUICK_STOP): (SWITCH_ON_DISABLED, 7),
    (READY_TO_SWITCH_ON, DISABLE_VOLTAGE): (SWITCH_ON_DISABLED, 7),
    (OPERATION_ENABLED, SHUTDOWN): (READY_TO_SWITCH_ON, 8),
    (OPERATION_ENABLED, DISABLE_VOLTAGE): (SWITCH_ON_DISABLED, 9),
    (SWITCHED_ON, DISABLE_VOLTAGE): (SWITCH_ON_DISABLED, 10),
    (SWITCHED_ON, QUICK_STOP): (SWITCH_ON_DISABLED, 10),
    (OPERATION_ENABLED, QUICK_STOP): (QUICK_STOP_ACTIVE, 11),
    (QUICK_STOP_ACTIVE, DISABLE_VOLTAGE): (SWITCH_ON_DISABLED, 12),
    (QUICK_STOP_ACTIVE, ENABLE_OPERATION): (OPERATION_ENABLED, 16),  # option codes 5..8 only
    (FAULT, FAULT_RESET): (SWITCH_ON_DISABLED, 15),
}
"""Commanded transitions (CiA 402 figure 23); a pair not listed leaves the state as it is.
Automatic ones are the drive's: 0 and 1 at power-up, 12 when a quick stop is done (option
codes 1..4), 13 on a fault from any state, 14 when the fault reaction is done."""

POWERED = frozenset({OPERATION_ENABLED, QUICK_STOP_ACTIVE, FAULT_REACTION_ACTIVE})
"""States in which the drive's power stage drives the motor."""

WALK = (SHUTDOWN, SWITCH_ON, ENABLE_OPERATION)
"""The enable: SWITCH ON DISABLED -> READY TO SWITCH ON -> SWITCHED ON -> OPERATION ENABLED."""
WALK_TARGET = {SHUTDOWN: READY_TO_SWITCH_ON, SWITCH_ON: SWITCHED_ON,
               ENABLE_OPERATION: OPERATION_ENABLED}


def state_of(statusword: int) -> str:
    """The drive state a statusword reports (``"UNKNOWN"`` for none of table 30's)."""
    for state, (mask, bits) in STATES.items():
        if statusword & mask == bits:
            return state
    return "UNKNOWN"


def command_of(controlword: int) -> str | None:
    """The command a controlword gives (table 28), bit 7 aside; None for a reserved pattern."""
    for name, mask, bits in COMMANDS:
        if controlword & mask == bits:
            return name
    return None


# -- error codes (CiA 301 table 21, CiA 402 annex) ---------------------------------------------
ERROR_CLASSES: tuple[tuple[int, int, str], ...] = (
    (0x2310, 0xFFFF, "continuous over-current"),
    (0x2320, 0xFFFF, "short circuit at the motor side"),
    (0x3210, 0xFFFF, "DC link over-voltage"),
    (0x3220, 0xFFFF, "DC link under-voltage"),
    (0x4210, 0xFFFF, "excess temperature of the device"),
    (0x4310, 0xFFFF, "excess temperature of the drive"),
    (0x5441, 0xFFFF, "safe torque off"),
    (0x7305, 0xFFFF, "incremental sensor 1 fault"),
    (0x8130, 0xFFFF, "heartbeat or life guard error"),
    (0x8611, 0xFFFF, "following error"),
    (0x0000, 0xFF00, "error reset or no error"),
    (0x1000, 0xFF00, "generic error"),
    (0x2000, 0xF000, "current"),
    (0x3000, 0xF000, "voltage"),
    (0x4000, 0xF000, "temperature"),
    (0x5000, 0xFF00, "device hardware"),
    (0x6000, 0xF000, "device software"),
    (0x7000, 0xFF00, "additional modules"),
    (0x8000, 0xF000, "monitoring"),
    (0x9000, 0xFF00, "external error"),
    (0xF000, 0xFF00, "additional functions"),
    (0xFF00, 0xFF00, "device specific"),
)


def error_reason(code: int) -> str:
    """``0x2310 (continuous over-current)``: an error code as messages name it."""
    for value, mask, text in ERROR_CLASSES:
        if code & mask == value:
            return f"0x{code:04X} ({text})"
    return f"0x{code:04X}"


ERROR_REGISTER_BITS = ("generic", "current", "voltage", "temperature", "communication",
                       "device profile", "reserved", "manufacturer")


def register_reason(register: int) -> str:
    """``0x03 (generic, current)``: an error register 0x1001 as messages name it."""
    bits = [name for k, name in enumerate(ERROR_REGISTER_BITS) if register >> k & 1]
    return f"0x{register:02X} ({', '.join(bits) or 'none'})"


# -- the PDOs malc maps -----------------------------------------------------------------------

@dataclass(frozen=True)
class Mapped:
    """One object in a PDO: its index and subindex, size in bits and ``struct`` format."""

    index: int
    subindex: int
    bits: int
    fmt: str

    @property
    def entry(self) -> int:
        """The mapping entry 0x16xx/0x1Axx subindex n holds: index, subindex, length."""
        return self.index << 16 | self.subindex << 8 | self.bits


U16 = "H"
I16 = "h"
I32 = "i"
_BITS = {"H": 16, "h": 16, "i": 32, "I": 32, "b": 8, "B": 8}


def mapped(index: int, fmt: str, subindex: int = 0) -> Mapped:
    return Mapped(index, subindex, _BITS[fmt], fmt)


RPDO1 = (mapped(CONTROLWORD, U16), mapped(TARGET_TORQUE, I16))
"""Host to drive every tick: controlword, target torque (per mille of the rated torque)."""
TPDO1 = (mapped(STATUSWORD, U16), mapped(POSITION_ACTUAL, I32), mapped(TORQUE_ACTUAL, I16))
"""Drive to host at every SYNC: statusword, position, torque actual (per mille)."""
TPDO2 = (mapped(VELOCITY_ACTUAL, I32), mapped(ERROR_CODE, U16))
"""Drive to host at every SYNC: velocity, error code."""
OPTIONAL = frozenset({TORQUE_ACTUAL, ERROR_CODE})
"""Objects left out of the TPDOs where a drive's EDS does not let them be mapped."""

SYNCHRONOUS = 1
"""Transmission type 0x14xx/0x18xx sub 2: act on (RPDO) or send (TPDO) at every SYNC."""
PDO_DISABLED = 1 << 31
"""COB-ID bit 31: the PDO does not exist (is not sent, not received)."""


class PdoCodec:
    """One PDO's layout as a ``struct``: ``pack_into`` a frame's buffer, ``unpack`` a frame."""

    def __init__(self, layout: Sequence[Mapped]) -> None:
        self.layout = tuple(layout)
        self.indices = tuple(m.index for m in self.layout)
        self.struct = struct.Struct("<" + "".join(m.fmt for m in self.layout))
        self.size = self.struct.size
        if self.size > 8:
            raise ValueError(f"a PDO carries at most 8 bytes, this layout has {self.size}")

    def position(self, index: int) -> int:
        """Where ``index`` is in the layout, or -1 if it is not mapped."""
        return self.indices.index(index) if index in self.indices else -1


# -- the bus budget ---------------------------------------------------------------------------

def frame_bits(data_bytes: int, *, worst: bool = True) -> int:
    """Bits on the wire of a data frame with an 11-bit identifier and ``data_bytes`` bytes.

    47 + 8 n bits with interframe space; bit stuffing adds at most one bit per four of the
    34 + 8 n bits from the start of frame to the CRC: 111 and 135 bits for 8 bytes."""
    bits = 47 + 8 * data_bytes
    return bits + (34 + 8 * data_bytes - 1) // 4 if worst else bits


def bus_load(frame_bytes: Sequence[int], rate_hz: float, bitrate: float, *,
             heartbeats: int = 0, heartbeat_ms: float = 0.0, worst: bool = True) -> float:
    """The share of a bus (1.0: full) one tick's traffic takes at ``rate_hz``: a SYNC and the
    frames of ``frame_bytes`` bytes (every drive's RPDO and TPDOs), plus ``heartbeats`` drives'
    one-byte heartbeats every ``heartbeat_ms``."""
    bits = (frame_bits(0, worst=worst) + sum(frame_bits(n, worst=worst) for n in frame_bytes))
    load = bits * rate_hz
    if heartbeats and heartbeat_ms > 0:
        load += heartbeats * frame_bits(1, worst=worst) * 1000.0 / heartbeat_ms
    return load / bitrate


def axes_that_fit(per_axis: Sequence[int], rate_hz: float, bitrate: float, *,
                  heartbeat_ms: float = 0.0, limit: float = 1.0) -> int:
    """How many drives with frames of ``per_axis`` bytes one bus carries at ``rate_hz``
    within ``limit`` at worst-case bit stuffing."""
    axes = 0
    while axes < 127 and bus_load(list(per_axis) * (axes + 1), rate_hz, bitrate,
                                  heartbeats=axes + 1, heartbeat_ms=heartbeat_ms) <= limit:
        axes += 1
    return axes


TWO_PI = 2.0 * math.pi
