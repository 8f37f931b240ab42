"""A demonstration's file, as ``malc record`` writes it: joint positions against time.

Two forms, by the file's suffix, both read back by ``task.kind = "recorded"``
(``runtime/paths/recorded.py``):

- ``.csv``: a header ``time,<joint>,<joint>,...``, then one row per tick: the time in s from the
  first sample, each joint's position in rad (shortest round-trip decimal), in ``arm.joints``'
  order. Velocities and torques are left out: a spreadsheet, numpy or pandas read the motion
  as it is.
- ``.mcap``: ``/joint_states`` as ``foxglove.JointStates`` in JSON, as malc's trial files carry
  it (Foxglove's own schema, position, velocity and effort per joint, the wall clock's time),
  zstd chunks, and a ``malc.recording`` metadata record (arm, joints, rate, driver). Foxglove
  plots it; the mcap tools read it.

The file is written as ``<name>.part`` beside its name and renamed when the recording ends, so a
file under the name is always whole; a killed recorder leaves the ``.part`` with the rows
written so far (a CSV's every row but the last, an MCAP's complete chunks). An existing file is
never replaced.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO, Any

import numpy as np
import orjson

from runtime import __version__
from runtime.errors import BadInput
from runtime.logs import channels as ch
from runtime.logs.folder import create_exclusive, link_into_place

SUFFIXES = (".csv", ".mcap")
METADATA_RECORDING = "malc.recording"


class RecordingWriter:
    """Writes a recording's rows as they come (``append``); ``close`` puts the file in place.

    ``path`` must end in ``.csv`` or ``.mcap`` and not exist (``BadInput`` otherwise, before
    anything moves); ``joints`` are the arm's joint names in order; ``metadata`` goes into an
    MCAP file's ``malc.recording`` record (strings).
    """

    def __init__(self, path: Path, joints: list[str], metadata: dict[str, str]) -> None:
        self.path = Path(path)
        self.joints = list(joints)
        self.rows = 0
        self._t0: int | None = None
        suffix = self.path.suffix.lower()
        if suffix not in SUFFIXES:
            raise BadInput(f"OUT: {self.path.name}: the recording is a .csv or an .mcap file")
        if os.path.lexists(self.path):
            raise BadInput(f"OUT: {self.path} exists already; a recording is never written over")
        if not self.path.parent.is_dir():
            raise BadInput(f"OUT: {self.path.parent}: no such folder")
        self.part = self.path.with_name(self.path.name + ".part")
        try:
            fd = create_exclusive(self.part)
        except OSError as exc:
            raise BadInput(f"OUT: cannot create {self.part} ({exc.strerror})") from None
        self._stream: IO[bytes] = os.fdopen(fd, "wb")
        self._mcap: Any = None
        if suffix == ".csv":
            self._stream.write(("time," + ",".join(self.joints) + "\n").encode())
        else:
            from mcap.writer import CompressionType, Writer

            writer = Writer(self._stream, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"malc {__version__}")
            name = ch.SCHEMA_NAMES[ch.JOINT_STATES]
            schema = writer.register_schema(name=name, encoding=ch.SCHEMA_ENCODING,
                                            data=ch.schema_text(name))
            self._channel = writer.register_channel(
                topic=ch.JOINT_STATES, message_encoding=ch.MESSAGE_ENCODING, schema_id=schema)
            writer.add_metadata(METADATA_RECORDING, {"malc_version": __version__, **metadata})
            self._mcap = writer

    def append(self, time_ns: np.ndarray, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        """Rows ``(K,)`` of wall-clock times (ns) and ``(K, n)`` of measured positions (rad),
        velocities (rad/s) and torques (N m)."""
        if time_ns.shape[0] == 0:
            return
        if self._t0 is None:
            self._t0 = int(time_ns[0])
        if self._mcap is None:
            seconds = (time_ns - self._t0) / 1e9  # correctly rounded: 4.999, not 4.9990000000000006
            lines = [",".join([repr(float(s)), *(repr(float(x)) for x in row)])
                     for s, row in zip(seconds, q, strict=True)]
            self._stream.write(("\n".join(lines) + "\n").encode())
            self._stream.flush()
        else:
            for k in range(time_ns.shape[0]):
                stamp = int(time_ns[k])
                sec, nsec = divmod(stamp, 1_000_000_000)
                message = {"timestamp": {"sec": sec, "nsec": nsec}, "joints": [
                    {"name": name, "position": float(p), "velocity": float(v), "effort": float(e)}
                    for name, p, v, e in zip(self.joints, q[k], qd[k], tau[k], strict=True)]}
                self._mcap.add_message(self._channel, log_time=stamp, publish_time=stamp,
                                       data=orjson.dumps(message), sequence=self.rows + k)
        self.rows += time_ns.shape[0]

    def close(self) -> Path:
        """Finish the file and rename it to its name; its path. Once; not after ``abandon``."""
        if self._mcap is not None:
            self._mcap.finish()
        self._stream.flush()
        os.fsync(self._stream.fileno())
        self._stream.close()
        link_into_place(self.part, self.path)
        return self.path

    def abandon(self) -> None:
        """Close without finishing: the ``.part`` is left as it is (an error path)."""
        if not self._stream.closed:
            self._stream.close()
