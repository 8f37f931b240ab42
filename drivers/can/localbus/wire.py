"""What ``malc-local`` nodes send each other: one SOCK_SEQPACKET message per item, little-endian.

::

    frame   b"F" flags:u8 dlc:u8 length:u8 id:u32 seq:u64 timestamp:f64 overruns:u32 data
    ack     b"A" count:u64                   a lockstep node handled that many frames of this
                                             connection
    hello   b"H" version:u8 flags:u8 pid:u32 name       first message of a new connection
    wake    b"W"                             from a node to itself: a frame is waiting

Frame flags: 1 extended id, 2 remote, 4 error, 8 CAN FD, 16 bit rate switch, 32 error state
indicator, 64 unsequenced. ``seq`` numbers the frames of a channel in the one order every node
sees them; an unsequenced frame (sent without the bus: one of two nodes, or past a bus held too
long) carries the number of the last frame placed when it was sent, and goes after it;
``timestamp`` is when it went on the bus (the sender's ``time.time()``); ``overruns`` counts
the frames the sender could not give this node since the last one it did (its queue was full).
Hello flags: 1 lockstep, 2 receives its own frames.
"""

from __future__ import annotations

import struct

import can

VERSION = 1
FRAME = ord("F")
ACK = ord("A")
HELLO = ord("H")
WAKE = ord("W")

EXTENDED, REMOTE, ERROR, FD, BRS, ESI, UNSEQUENCED = 1, 2, 4, 8, 16, 32, 64
HELLO_LOCKSTEP, HELLO_OWN = 1, 2

FRAME_HEADER = struct.Struct("<BBBBIQdI")
ACK_FORMAT = struct.Struct("<BQ")
HELLO_HEADER = struct.Struct("<BBBI")
MAX_MESSAGE = FRAME_HEADER.size + 64
WAKE_MESSAGE = bytes((WAKE,))
OVERRUNS_OFFSET = FRAME_HEADER.size - 4


def frame_flags(msg: can.Message) -> int:
    return (
        (EXTENDED if msg.is_extended_id else 0)
        | (REMOTE if msg.is_remote_frame else 0)
        | (ERROR if msg.is_error_frame else 0)
        | (FD if msg.is_fd else 0)
        | (BRS if msg.bitrate_switch else 0)
        | (ESI if msg.error_state_indicator else 0)
    )


def pack_frame(msg: can.Message, data: bytes, seq: int, timestamp: float,
               sequenced: bool = True) -> bytes:
    """A frame's message with ``overruns`` 0 (``with_overruns`` for a receiver that lost some)."""
    flags = frame_flags(msg) | (0 if sequenced else UNSEQUENCED)
    return FRAME_HEADER.pack(FRAME, flags, msg.dlc, len(data), msg.arbitration_id, seq,
                             timestamp, 0) + data


def with_overruns(message: bytes, overruns: int) -> bytes:
    out = bytearray(message)
    struct.pack_into("<I", out, OVERRUNS_OFFSET, min(overruns, 0xFFFFFFFF))
    return bytes(out)


def unpack_frame(
    message: bytes, channel: str, *, is_rx: bool = True
) -> tuple[can.Message, int, bool, int]:
    """``(message, seq, sequenced, overruns)``; ``ValueError`` if it is not a whole frame."""
    if len(message) < FRAME_HEADER.size:
        raise ValueError("short frame")
    _, flags, dlc, length, arbitration_id, seq, timestamp, overruns = (
        FRAME_HEADER.unpack_from(message))
    data = message[FRAME_HEADER.size:]
    if len(data) != length:
        raise ValueError("frame length does not match its data")
    msg = can.Message(
        timestamp=timestamp,
        arbitration_id=arbitration_id,
        is_extended_id=bool(flags & EXTENDED),
        is_remote_frame=bool(flags & REMOTE),
        is_error_frame=bool(flags & ERROR),
        is_fd=bool(flags & FD),
        bitrate_switch=bool(flags & BRS),
        error_state_indicator=bool(flags & ESI),
        channel=channel,
        dlc=dlc,
        data=data,
        is_rx=is_rx,
    )
    return msg, seq, not flags & UNSEQUENCED, overruns


def pack_ack(count: int) -> bytes:
    return ACK_FORMAT.pack(ACK, count)


def unpack_ack(message: bytes) -> int:
    return int(ACK_FORMAT.unpack_from(message)[1])


def pack_hello(pid: int, name: str, lockstep: bool, own: bool) -> bytes:
    flags = (HELLO_LOCKSTEP if lockstep else 0) | (HELLO_OWN if own else 0)
    return HELLO_HEADER.pack(HELLO, VERSION, flags, pid) + name.encode()


def unpack_hello(message: bytes) -> tuple[int, str, bool, bool]:
    """``(pid, name, lockstep, own)``; ``ValueError`` if it is not a hello of this version."""
    if len(message) < HELLO_HEADER.size or message[0] != HELLO:
        raise ValueError("not a hello")
    _, version, flags, pid = HELLO_HEADER.unpack_from(message)
    if version != VERSION:
        raise ValueError(f"malc-local version {version}, this is {VERSION}")
    return (int(pid), message[HELLO_HEADER.size:].decode(errors="replace"),
            bool(flags & HELLO_LOCKSTEP), bool(flags & HELLO_OWN))
