"""The damaged-log generator: a small log with many chunks written in the test, then rewritten
(by the mcap package's writer, so every CRC is valid) or edited byte by byte."""

from __future__ import annotations

import re

import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer


class DamagedLogs:
    """``source``: a 2 s synthetic log in chunks of about 16 kB; ``channels`` what it holds."""

    def __init__(self, directory, source, channels) -> None:
        self.directory, self.source, self.channels = directory, source, channels
        self.total = sum(len(c.series) for c in channels)

    def chunks(self) -> list[tuple[int, int]]:
        """(offset, message count) of each chunk, in file order."""
        with open(self.source, "rb") as fh:
            offsets = sorted(c.chunk_start_offset for c in make_reader(fh).get_summary().chunk_indexes)
        with open(self.source, "rb") as fh:
            counts = [sum(isinstance(r, Message) for r in breakup_chunk(record))
                      for record in StreamReader(fh, emit_chunks=True).records if isinstance(record, Chunk)]
        return list(zip(offsets, counts, strict=True))

    def edit_bytes(self, edit, name: str = "damaged.mcap") -> str:
        """A copy of the log with ``edit(bytearray)`` applied to its bytes."""
        data = bytearray(self.source.read_bytes())
        path = self.directory / name
        path.write_bytes(bytes(edit(data)))
        return str(path)

    def rewrite(self, edit, name: str = "rewritten.mcap") -> str:
        """The log written again by the mcap package with every message's data passed through
        ``edit(topic, k, data) -> data`` (k counts the topic's messages in log order); CRCs are valid."""
        path = self.directory / name
        with open(self.source, "rb") as fh, open(path, "wb") as out:
            reader = make_reader(fh)
            writer = Writer(out, chunk_size=16384, compression=CompressionType.ZSTD)
            writer.start()
            schema_ids, channel_ids, seen = {}, {}, {}
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                k = seen[channel.topic] = seen.get(channel.topic, -1) + 1
                if schema.id not in schema_ids:
                    schema_ids[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                if channel.id not in channel_ids:
                    channel_ids[channel.id] = writer.register_channel(channel.topic, channel.message_encoding,
                                                                      schema_ids[schema.id])
                writer.add_message(channel_ids[channel.id], log_time=message.log_time,
                                   data=edit(channel.topic, k, message.data), publish_time=message.publish_time,
                                   sequence=message.sequence)
            writer.finish()
        return str(path)


_SALVAGED = re.compile(r"salvaged (\d+) messages up to t=([0-9.]+) s$")


def salvaged_count(log) -> int:
    """The count the damage report gives, checked against what the log returned."""
    match = _SALVAGED.search(log.damage)
    assert match, log.damage
    returned = sum(len(s) for s in log.channels.values())
    last = max(float(s.arrival_time_s.max()) for s in log.channels.values() if len(s))
    assert int(match.group(1)) == returned and match.group(2) == f"{last:.3f}", log.damage
    return returned


@pytest.fixture(scope="session")
def damaged_logs(tmp_path_factory, make_synthetic_channels):
    from spa import io
    from spa.io import writer

    directory = tmp_path_factory.mktemp("damaged")
    channels = make_synthetic_channels()
    saved = writer.CHUNK_BYTES
    writer.CHUNK_BYTES = 16384
    try:
        source = directory / "source.mcap"
        io.write_log(source, channels, {"spa": {"created_by": "tests"}},
                     {"params.toml": b"[gas]\nsupply_pa = 400000.0\n", "scenario.toml": b'name = "test"\n'})
    finally:
        writer.CHUNK_BYTES = saved
    return DamagedLogs(directory, source, channels)
