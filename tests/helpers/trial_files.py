"""Trial files changed as a damaged or tampered log would be, through the mcap library."""

from __future__ import annotations

from pathlib import Path

import orjson
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer


def alter_command(src: Path, dst: Path, tick: int | None, field: str = "tau_ff",
                  remove: bool = False, topic: str = "/malc/command") -> None:
    """Copy a trial file, changing one joint's ``field`` at ``tick`` by one ulp-ish step (or
    removing the field from that tick's message; ``tick=None``: from every ``topic`` message)."""
    with open(src, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        metadata = list(reader.iter_metadata())
        messages = list(reader.iter_messages(log_time_order=False))
    with open(dst, "wb") as out:
        writer = Writer(out, compression=CompressionType.ZSTD)
        writer.start()
        schema_ids = {s.id: writer.register_schema(s.name, s.encoding, s.data)
                      for s in summary.schemas.values()}
        channel_ids = {c.id: writer.register_channel(c.topic, c.message_encoding,
                                                     schema_ids[c.schema_id])
                       for c in summary.channels.values()}
        for m in metadata:
            writer.add_metadata(m.name, m.metadata)
        for _, channel, message in messages:
            data = message.data
            if channel.topic == topic:
                body = orjson.loads(data)
                if tick is None or body["tick"] == tick:
                    if remove:
                        del body[field]
                    else:
                        body[field][1] = body[field][1] * (1 + 1e-12)
                    data = orjson.dumps(body)
            writer.add_message(channel_ids[channel.id], message.log_time, data,
                               message.publish_time, message.sequence)
        writer.finish()
