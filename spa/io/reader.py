"""Reading logs: :func:`read_log`, which walks every record (all CRCs checked) and salvages a
damaged log: a bad message is skipped, a bad chunk is skipped, reading resumes at the next intact
chunk after a corrupt or cut record, a damaged attachment is dropped; ``LogData.damage`` says what
was found and how many messages were kept (the count of what is returned).

In memory a channel is a :class:`models.series.Series`: ``sample_time_s`` is the message's
``timestamp`` (when the sensor sampled), ``arrival_time_s`` is the MCAP ``log_time`` (when the sample
reached the bench computer). JSON has no NaN: ``null`` reads back as NaN. Threads decompress and
parse the next chunks while one is read.
"""

from __future__ import annotations

import collections
import concurrent.futures
import os
import struct
import zlib
from collections.abc import Callable, Iterable

import numpy as np
from mcap.opcode import Opcode
from mcap.records import Attachment, DataEnd, Footer, Metadata, Schema
from mcap.records import Channel as McapChannel

from spa.io.codec import ChannelReader, parse_batch
from spa.io.container import (
    CORRUPT,
    HEADER_SIZE,
    KNOWN_OPCODES,
    LOOKAHEAD,
    MAGIC,
    MESSAGE_HEADER,
    THREADS,
    Damage,
    chunk_offsets,
    chunk_payload,
    data_stream,
    gc_paused,
    message_records,
    record_name,
)
from spa.io.data import LogData, LogError
from spa.io.salvage import DamageReport, next_intact_chunk
from spa.io.schemas import SCHEMA_TEXTS, expected_fields, schema_for_topic


def open_chunk(path: str, body, templates: dict[int, tuple]) -> tuple[bytes, tuple | None, dict]:
    """A chunk record's content (size and CRC checked); if that is message records only, their
    table (channel ids, log times, data bounds) and, for the channels in ``templates``, the numbers
    of their messages (None if one does not fit). Thread-safe: runs ahead of the reader."""
    payload = chunk_payload(path, body)
    buf = np.frombuffer(payload, np.uint8)
    table = np.empty((4, len(payload) // HEADER_SIZE + 1), np.int64)
    n = message_records(buf, *table)
    if n < 0:
        return payload, None, {}
    ids, _, starts, ends = rows = tuple(table[:, :n])
    parsed = {}
    for channel_id, template in templates.items():
        mine = np.flatnonzero(ids == channel_id)
        if mine.size:
            parsed[channel_id] = parse_batch(buf, starts[mine], ends[mine], template)
    return payload, rows, parsed


class LogReader:
    """The records of a log in memory, read in file order into a :class:`ChannelReader` per wanted
    channel, with the metadata, the attachments and a :class:`DamageReport`."""

    def __init__(self, path: str, data: bytes, wanted: Callable[[str], bool]) -> None:
        self.path, self.data, self.wanted = path, data, wanted
        self.schemas: dict[int, Schema] = {}
        self.readers: dict[int, ChannelReader] = {}
        self.skipped: set[int] = set()
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.loose: list[bytes] = []
        self.chunks: dict[int, concurrent.futures.Future] = {}  # by offset: chunks being opened
        self.report = DamageReport()

    def run(self) -> None:
        """Read every record into the channel readers; damage goes to :attr:`report`.

        Threads open (:func:`open_chunk`) the next :data:`LOOKAHEAD` chunks while one is read.
        Messages outside chunks are collected and decoded together at the next other record."""
        data, size, view = self.data, len(self.data), memoryview(self.data)
        pos = len(MAGIC)
        ahead = collections.deque(chunk_offsets(data, pos))
        with concurrent.futures.ThreadPoolExecutor(max_workers=THREADS) as pool:
            while True:
                problem = None
                if pos + 9 > size:
                    problem = f"log truncated at byte {pos} of {size} (the writer did not finish)"
                else:
                    opcode, length = struct.unpack_from("<BQ", data, pos)
                    end = pos + 9 + length
                    if end > size:
                        problem = (f"log truncated at byte {pos} of {size} (a record runs past the end of the file: "
                                   f"cut off, or its length is corrupt)")
                    elif opcode not in KNOWN_OPCODES and opcode < 0x80:  # 0x80-0xff are user records, skipped
                        problem = f"log corrupt at byte {pos} of {size} ({record_name(opcode)}: not a record)"
                if problem:
                    self._flush_loose()
                    resume = next_intact_chunk(self.path, data, pos + 1)
                    if resume is None:
                        self.report.add(problem)
                        return
                    self.report.add(f"{problem}, resumed at the intact chunk at byte {resume}")
                    pos = resume
                    ahead = collections.deque(chunk_offsets(data, pos))
                    continue
                if opcode == Opcode.MESSAGE:
                    self.loose.append(data[pos:end])
                    pos = end
                    continue
                self._flush_loose()
                try:
                    if opcode == Opcode.DATA_END:
                        self._data_end(pos, DataEnd.read(data_stream(view[pos + 9:end])))
                        return
                    if opcode == Opcode.FOOTER:
                        self.report.add(f"log has no data end record (footer at byte {pos} of {size})")
                        return
                    if opcode == Opcode.CHUNK:
                        self._messages(*self._opened(pool, ahead, pos))
                    else:
                        self._record(opcode, pos, view[pos + 9:end])
                except CORRUPT as exc:
                    self.report.add(f"{record_name(opcode)} at byte {pos} of {size} skipped "
                                    f"({str(exc) or type(exc).__name__})")
                pos = end

    def _opened(self, pool, ahead: collections.deque, pos: int) -> tuple:
        """:func:`open_chunk` of the chunk at ``pos``, by a thread that was given it ahead; the
        next chunks in ``ahead`` go to threads (with the templates known so far)."""
        templates = {i: t for i, r in self.readers.items() if (t := r.parse_template) is not None}
        while ahead and len(self.chunks) <= LOOKAHEAD:
            at = ahead.popleft()
            if at >= pos:
                self.chunks[at] = pool.submit(open_chunk, self.path, self._body(at), templates)
        job = self.chunks.pop(pos, None)
        return job.result() if job else open_chunk(self.path, self._body(pos), templates)

    def _body(self, pos: int) -> memoryview:
        return memoryview(self.data)[pos + 9:pos + 9 + struct.unpack_from("<Q", self.data, pos + 1)[0]]

    def _flush_loose(self) -> None:
        if self.loose:
            records, self.loose = b"".join(self.loose), []
            try:
                self._messages(records)
            except CORRUPT as exc:
                self.report.add(f"messages outside chunks skipped ({exc})")

    def _data_end(self, pos: int, record: DataEnd) -> None:
        data, size = self.data, len(self.data)
        if self.report.problems:
            pass  # the data section CRC covers the damage already reported
        elif record.data_section_crc and record.data_section_crc != zlib.crc32(memoryview(data)[:pos]):
            self.report.add("data section CRC mismatch (a record outside the chunks is corrupt; the chunks' own "
                            "CRCs are valid)")
        footer_pos = size - len(MAGIC) - 29
        problem = None
        if footer_pos < pos or data[-len(MAGIC):] != MAGIC or data[footer_pos] != Opcode.FOOTER:
            problem = "summary or footer missing or truncated"
        else:
            footer = Footer.read(data_stream(data[footer_pos + 9:footer_pos + 29]))
            covered = memoryview(data)[footer.summary_start or footer_pos:footer_pos + 25]
            if footer.summary_crc and footer.summary_crc != zlib.crc32(covered):
                problem = "summary CRC mismatch"
        if problem:
            self.report.add(f"log damaged after the data section ({problem})")

    def _record(self, opcode: int, pos: int, body: memoryview) -> None:
        if opcode == Opcode.ATTACHMENT:
            if struct.unpack_from("<I", body, len(body) - 4)[0] not in (0, zlib.crc32(body[:-4])):
                try:
                    name = repr(Attachment.read(data_stream(body)).name)
                except CORRUPT:
                    name = "(name unreadable)"
                self.report.add(f"attachment {name} at byte {pos} dropped (CRC mismatch)")
                return
            attachment = Attachment.read(data_stream(body))
            self.attachments[attachment.name] = attachment.data
        else:
            self._inline_record(opcode, body)

    def log_data(self) -> LogData:
        """What was read: the channels (a spa channel whose fields do not match its schema is a
        LogError; a foreign channel whose messages cannot be read is skipped and reported) and the
        damage, with the counts of what is returned."""
        channels, schemas = {}, {}
        for r in self.readers.values():
            try:
                series = r.series()
            except LogError as exc:
                if r.schema_name in SCHEMA_TEXTS:
                    raise LogError(f"{self.path}: {exc}") from None
                self.report.add(f"channel {r.topic} ({r.schema_name or 'no schema'}) skipped: {exc}")
                continue
            if r.schema_name in SCHEMA_TEXTS:
                try:
                    expected_fields(r.topic, r.schema_name, series)
                except ValueError as exc:
                    raise LogError(f"{self.path}: {exc}") from None
            if r.skipped:
                self.report.add(f"{r.skipped} messages on {r.topic} skipped ({r.skip_reason})")
            channels[r.topic], schemas[r.topic] = series, r.schema_name
        kept = sum(len(s) for s in channels.values())
        last_s = max((float(s.arrival_time_s.max()) for s in channels.values() if len(s)), default=0.0)
        return LogData(path=self.path, channels=channels, schemas=schemas, metadata=self.metadata,
                       attachments=self.attachments, damage=self.report.text(kept, last_s),
                       file_size_bytes=len(self.data))

    def _inline_record(self, opcode: int, body) -> None:
        """Schema, channel and metadata records (outside chunks or inside them); others are skipped."""
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(data_stream(body))
            self.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            self.add_channel(McapChannel.read(data_stream(body)))
        elif opcode == Opcode.METADATA:
            record = Metadata.read(data_stream(body))
            self.metadata[record.name] = record.metadata

    def add_channel(self, channel: McapChannel) -> None:
        """A channel record: a reader for it if it is wanted (its schema record must come first)."""
        if channel.id in self.readers or channel.id in self.skipped:
            return
        if not self.wanted(channel.topic):
            self.skipped.add(channel.id)
            return
        schema = self.schemas.get(channel.schema_id)
        schema_name = schema.name if schema else ""
        expected = schema_for_topic(channel.topic)
        if expected is not None and schema_name != expected:
            raise LogError(f"{self.path}: channel {channel.topic} has schema {schema_name!r}; spa expects {expected}")
        if any(r.topic == channel.topic for r in self.readers.values()):
            raise LogError(f"{self.path}: two channels have the topic {channel.topic}")
        if channel.message_encoding != "json":
            raise LogError(f"{self.path}: channel {channel.topic} has message encoding "
                           f"{channel.message_encoding!r}; spa reads JSON channels only")
        self.readers[channel.id] = ChannelReader(channel.topic, schema_name)

    def read_chunk(self, body) -> None:
        """Decode one chunk record's content into the channel readers (a CORRUPT error if damaged)."""
        templates = {i: t for i, r in self.readers.items() if (t := r.parse_template) is not None}
        self._messages(*open_chunk(self.path, body, templates))

    def _message_table(self, payload: bytes, buf: np.ndarray) -> tuple[np.ndarray, ...]:
        """Channel ids, log times and data bounds of the message records in a run of records that
        holds others too (read on the way), or is damaged."""
        found, pos, size = [], 0, len(payload)
        unpack = struct.Struct("<BQ").unpack_from
        while pos < size:
            opcode, length = unpack(payload, pos)
            if pos + 9 + length > size:
                raise Damage("a record runs past the end of its chunk")
            if opcode == Opcode.MESSAGE:
                found.append(pos)
            else:
                self._inline_record(opcode, payload[pos + 9:pos + 9 + length])
            pos += 9 + length
        offsets = np.asarray(found, dtype=np.int64)
        if np.any(offsets + HEADER_SIZE > size):
            raise Damage("a message record is too short")
        header = buf[offsets[:, None] + np.arange(HEADER_SIZE)].view(MESSAGE_HEADER).ravel()
        if np.any(header["length"] < HEADER_SIZE - 9):
            raise Damage("a message record is too short")
        return (header["channel_id"].astype(np.int64), header["log_time"].astype(np.int64), offsets + HEADER_SIZE,
                offsets + 9 + header["length"].astype(np.int64))

    def _messages(self, payload: bytes, table: tuple | None = None, parsed: dict | None = None) -> None:
        """Decode a run of records (a chunk's content), a batch per channel; ``table`` and
        ``parsed`` as :func:`open_chunk` found them (if None: the run has other records too)."""
        buf = np.frombuffer(payload, np.uint8)
        ids, log_ns, starts, ends = table if table is not None else self._message_table(payload, buf)
        if not ids.size:
            return
        present = np.unique(ids).tolist()
        unknown = set(present) - set(self.readers) - self.skipped
        if unknown:
            raise Damage(f"messages on unknown channel ids {sorted(unknown)}")
        for channel_id in present:
            if channel_id in self.readers:
                mine = np.flatnonzero(ids == channel_id)
                done = (parsed[channel_id],) if parsed and channel_id in parsed else ()
                self.readers[channel_id].add(payload, buf, starts[mine], ends[mine], log_ns[mine], done)



def open_log(path) -> tuple:
    """``(file, size)`` of an MCAP file open for reading; LogError if it is missing, empty or not MCAP."""
    path = os.fspath(path)
    try:
        fh = open(path, "rb")
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, not an MCAP log") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({(exc.strerror or str(exc)).lower()})") from None
    size = os.fstat(fh.fileno()).st_size
    head = fh.read(len(MAGIC))
    fh.seek(0)
    if head != MAGIC:
        fh.close()
        if not head:
            raise LogError(f"{path}: empty file, not an MCAP log")
        if len(head) < len(MAGIC) and MAGIC.startswith(head):
            raise LogError(f"{path}: truncated to {len(head)} bytes")
        raise LogError(f"{path}: not an MCAP file")
    return fh, size


def read_log(path, topics: Iterable[str] | None = None, topic_prefix: str | None = None) -> LogData:
    """Read an MCAP log (all CRCs checked); only the channels in ``topics`` / under ``topic_prefix``.

    Each channel comes back in log (arrival) order with float arrays per field (strings for text
    fields). A damaged log is salvaged (every intact chunk, every message that reads) and ``damage``
    says what was skipped and how many messages were kept; a file that is missing, empty or not
    MCAP, or a spa channel whose messages do not match its schema, raises LogError.
    """
    path = os.fspath(path)
    fh, _ = open_log(path)
    with fh:
        try:
            data = fh.read()
        except OSError as exc:
            raise LogError(f"{path}: cannot read ({(exc.strerror or str(exc)).lower()})") from None
    topic_set = None if topics is None else set(topics)

    def wanted(topic: str) -> bool:
        return (topic_set is None or topic in topic_set) and (topic_prefix is None or topic.startswith(topic_prefix))

    reader = LogReader(path, data, wanted)
    with gc_paused():
        reader.run()
        return reader.log_data()


