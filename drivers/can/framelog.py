"""The raw frame log: every CAN frame the driver sends and receives, in candump's log format.

A user's CAN tools read it as they read any bus trace: ``python -m can.player``, python-can's
``can.LogReader``, ``canplayer`` and ``log2asc`` of can-utils, cantools with ``malc dbc``'s
database. The format is python-can's ``CanutilsLogWriter`` (``candump -L``: one line per frame,
``(seconds.micros) channel ID#DATA``, ``R`` marking a frame that was received), picked by python-
can's own ``can.Logger`` from the file's suffix, so ``.asc``, ``.blf`` or ``.trc`` work as well.

:class:`RecordingBus` is a python-can bus around the driver's bus: what goes through ``send`` and
``recv`` is handed, as a few immutable values, to a queue, and a writer thread turns them into
``can.Message`` objects and lines. The tick path pays a tuple and a queue put per frame, not the
formatting or the file. ``rotate`` starts the next file at a frame's boundary (one file per trial,
beside its MCAP file); the caller opens the file, so the run folder's rules (no symlinks followed,
never an existing file overwritten) stay the runtime's. A failing write (a full disk) is reported
once through ``on_fault`` and stops the recording, never the loop's thread.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

import can

# Queue items: a frame (timestamp, id, data, is_rx, is_extended, is_error, is_remote, dlc,
# channel), a file to rotate to, or None (stop).
_Frame = tuple[float, int, bytes, bool, bool, bool, bool, int, str]

# python-can's writers that take an open text file, by the suffix ``can.Logger`` knows them by.
WRITERS: dict[str, Any] = {
    ".log": can.CanutilsLogWriter, ".asc": can.ASCWriter, ".trc": can.TRCWriter,
}


def frame_log_format(name: str) -> str:
    """The suffix of ``name`` if python-can writes that format here, else a ``ValueError``."""
    suffix = "." + name.rsplit(".", 1)[-1].lower() if "." in name else ""
    if suffix not in WRITERS:
        raise ValueError(
            f"frame log {name}: unknown format {suffix or '(no suffix)'} "
            f"(known: {', '.join(WRITERS)})"
        )
    return suffix


class FrameLog:
    """A writer thread behind a queue: frames in, candump lines out, one file at a time."""

    def __init__(self, channel: str, *, on_fault: Callable[[str], None] | None = None) -> None:
        # candump's line is split on blanks: a channel name must not contain any.
        self.channel = "_".join(str(channel).split()) or "can"
        self.frames = 0  # written so far, over every file
        self.fault: str | None = None
        self._on_fault = on_fault
        self._queue: queue.SimpleQueue[_Frame | tuple[str, TextIO, str] | None] = (
            queue.SimpleQueue()
        )
        self._thread = threading.Thread(target=self._run, name="malc-frame-log", daemon=True)
        self._thread.start()

    def record(
        self,
        msg: can.Message,
        is_rx: bool,
        timestamp: float | None = None,
        channel: str | None = None,
    ) -> None:
        """Queue one frame; its data is copied, so the caller may reuse the message.

        ``timestamp``: when it went out (a sent frame; default now); a received frame keeps the
        bus's own time stamp. ``channel``: the bus it was on (default the log's ``channel``):
        an arm on several buses records them all in one log, each frame with its channel."""
        if timestamp is None:
            timestamp = msg.timestamp if is_rx and msg.timestamp else time.time()
        self._queue.put((
            timestamp,
            msg.arbitration_id, bytes(msg.data), is_rx, msg.is_extended_id,
            msg.is_error_frame, msg.is_remote_frame, msg.dlc, channel or self.channel,
        ))

    def rotate(self, file: TextIO, name: str) -> None:
        """Write the frames queued from now on to ``file`` (opened for text writing; ``name``
        picks the format by its suffix, as ``can.Logger`` does). The log closes it."""
        frame_log_format(name)
        self._queue.put(("rotate", file, name))

    def close(self, timeout: float = 5.0) -> None:
        """Write what is queued, close the file, stop the thread."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join(timeout)

    def _run(self) -> None:
        writer: Any = None
        try:
            while (item := self._queue.get()) is not None:
                if len(item) == 3:
                    _, file, name = item
                    if writer is not None:
                        writer.stop()
                    if self.fault is not None:
                        file.close()  # recording stopped at the fault; say so once, not per file
                        writer = None
                    else:
                        writer = _writer_for(file, name, self.channel)
                    continue
                if writer is None:
                    continue  # frames before the first file, or after a fault
                t, arbitration_id, data, is_rx, extended, error, remote, dlc, channel = item
                try:
                    writer.on_message_received(can.Message(
                        timestamp=t, arbitration_id=arbitration_id, data=data, is_rx=is_rx,
                        is_extended_id=extended, is_error_frame=error, is_remote_frame=remote,
                        dlc=dlc, channel=channel,
                    ))
                    self.frames += 1
                except (OSError, ValueError) as exc:
                    self._failed(f"frame log: {exc}")
                    self._stop_quietly(writer)
                    writer = None
        finally:
            if writer is not None:
                self._stop_quietly(writer)

    def _stop_quietly(self, writer: Any) -> None:
        try:
            writer.stop()
        except (OSError, ValueError) as exc:
            self._failed(f"frame log: {exc}")
        return None

    def _failed(self, why: str) -> None:
        if self.fault is None:
            self.fault = why
            if self._on_fault is not None:
                self._on_fault(why)


def _writer_for(file: TextIO, name: str, channel: str) -> Any:
    """python-can's writer for ``name``'s suffix, writing to the already open ``file``."""
    suffix = frame_log_format(name)
    if suffix == ".log":
        return WRITERS[suffix](file, channel=channel)
    return WRITERS[suffix](file)


class RecordingBus(can.BusABC):
    """A python-can bus that passes everything to ``bus`` and records it in ``log``, as frames
    of ``channel`` (default the log's)."""

    def __init__(
        self, bus: can.BusABC, log: FrameLog, channel: str | None = None, **kwargs: Any
    ) -> None:
        self.bus = bus
        self.log = log
        # candump's line is split on blanks: a channel name must not contain any.
        self.log_channel = "_".join(str(channel).split()) if channel else log.channel
        super().__init__(channel=getattr(bus, "channel_info", log.channel), **kwargs)
        self.channel_info = f"recording {getattr(bus, 'channel_info', log.channel)}"

    def fileno(self) -> int:
        return int(self.bus.fileno())

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        # Stamped before it goes: a bus that answers at once (the emulator in lockstep) stamps
        # its reply inside send, and the log must show the command first.
        sent_at = time.time()
        self.bus.send(msg, timeout)
        self.log.record(msg, is_rx=False, timestamp=sent_at,
                        channel=self.log_channel)  # only what the bus took

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # Everything the inner bus delivers (after its own filters) is recorded; filters set on
        # this bus are python-can's software filters, applied after (False: not yet filtered).
        msg = self.bus.recv(timeout)
        if msg is not None:
            self.log.record(msg, is_rx=True, channel=self.log_channel)
        return msg, False

    def shutdown(self) -> None:
        try:
            self.bus.shutdown()
        finally:
            super().shutdown()
