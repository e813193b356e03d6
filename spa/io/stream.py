"""Reading a log a piece at a time, through its summary section (chunk indexes): the chunks one
by one (:class:`ChunkStream`, what ``spa inspect`` reads) or the channels in time windows
(:func:`iter_windows`), with memory bounded by a window, not the file.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Generator, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import SeekingReader
from mcap.records import ChunkIndex

from models.series import Series
from spa.io.container import CORRUPT
from spa.io.data import LogError
from spa.io.reader import LogReader, open_log

_DATA_END_BYTES = 13  # opcode, length, data section CRC


class ChunkStream:
    """An MCAP log with a summary section, opened to read chunk by chunk: its channels (those
    ``wanted``), statistics, metadata and attachment sizes from the summary; :meth:`decode` gives
    one chunk's messages. LogError if the file is not a log or has no readable summary."""

    def __init__(self, path, wanted=lambda topic: True) -> None:
        self.path = os.fspath(path)
        self.fh, self.file_size_bytes = open_log(self.path)
        try:
            seeking = SeekingReader(self.fh, validate_crcs=True)
            summary = seeking.get_summary()
            self.metadata = {m.name: dict(m.metadata) for m in seeking.iter_metadata()} if summary else {}
        except (*CORRUPT, McapError, EOFError, OSError) as exc:  # OSError: a file too short to seek its footer
            self.close()
            raise LogError(f"{self.path}: the summary section cannot be read ({exc})") from None
        if summary is None or summary.statistics is None:
            self.close()
            raise LogError(f"{self.path}: the log has no summary section (cut off: read_log salvages it)")
        self.summary = summary
        self.reader = LogReader(self.path, b"", wanted)
        self.reader.schemas.update(summary.schemas)
        for channel_id in sorted(summary.channels):
            self.reader.add_channel(summary.channels[channel_id])
        self.chunk_indexes: list[ChunkIndex] = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self.attachment_sizes = {a.name: a.data_size for a in sorted(summary.attachment_indexes,
                                                                        key=lambda a: a.offset)}
        self.schemas = {r.topic: r.schema_name for r in self.reader.readers.values()}

    def close(self) -> None:
        self.fh.close()

    def __enter__(self) -> ChunkStream:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _read(self, offset: int, length: int) -> bytes:
        self.fh.seek(offset)
        data = self.fh.read(length)
        if len(data) != length:
            raise LogError(f"{self.path}: the chunk index points past the end of the file")
        return data

    def decode(self, index: ChunkIndex) -> dict[str, Series]:
        """The messages of one chunk, per wanted channel (CORRUPT errors if it is damaged)."""
        record = self._read(index.chunk_start_offset, index.chunk_length)
        self.reader.read_chunk(memoryview(record)[9:])
        return {r.topic: r.take() for r in self.reader.readers.values()}

    def decode_all_checked(self) -> Iterator[dict[str, Series]]:
        """:meth:`decode` of every chunk in file order, reading the whole data section in order to
        check its CRC too; a LogError at the first damage (a chunk, or the data section CRC)."""
        crc, pos = 0, 0
        data_end = self.summary_start() - _DATA_END_BYTES
        for index in self.chunk_indexes:
            crc = zlib.crc32(self._read(pos, index.chunk_start_offset - pos), crc)
            record = self._read(index.chunk_start_offset, index.chunk_length)
            crc = zlib.crc32(record, crc)
            pos = index.chunk_start_offset + index.chunk_length
            try:
                self.reader.read_chunk(memoryview(record)[9:])
            except CORRUPT as exc:
                raise LogError(f"chunk at byte {index.chunk_start_offset} is damaged ({exc})") from None
            yield {r.topic: r.take() for r in self.reader.readers.values()}
        crc = zlib.crc32(self._read(pos, data_end - pos), crc)
        stored = int.from_bytes(self._read(data_end + 9, 4), "little")
        if stored and stored != crc:
            raise LogError("data section CRC mismatch")

    def attachments(self) -> dict[str, bytes]:
        """The attachments, by the summary's attachment indexes (LogError if one is damaged)."""
        try:
            self.fh.seek(0)
            return {a.name: a.data for a in SeekingReader(self.fh, validate_crcs=True).iter_attachments()}
        except (*CORRUPT, McapError, EOFError) as exc:
            raise LogError(f"{self.path}: an attachment cannot be read ({exc})") from None

    def summary_start(self) -> int:
        footer = self._read(self.file_size_bytes - 8 - 20, 8)
        return int.from_bytes(footer, "little")


def concat(parts: list[Series]) -> Series:
    """One series of ``parts`` (at least one) in order."""
    if len(parts) == 1:
        return parts[0]
    return Series(np.concatenate([p.sample_time_s for p in parts]), np.concatenate([p.arrival_time_s for p in parts]),
                  {k: np.concatenate([p.fields[k] for p in parts]) for k in parts[0].fields})


@dataclass
class Window:
    """The messages of a log that arrived in [start_s, end_s) (log time), per channel, in log
    order, as :func:`spa.io.read_log` gives them (a channel without messages in the window has the
    fields its messages had so far, else the schema's); ``damage``: the chunks skipped, or None."""

    start_s: float
    end_s: float
    channels: dict[str, Series]
    damage: str | None


def iter_windows(path, window_s: float, overlap_s: float = 0.0, topics: Iterable[str] | None = None
                 ) -> Generator[Window, None, None]:
    """The log's channels in windows of arrival (log) time: window k holds the messages that
    arrived in [t0 + k window_s - overlap_s, t0 + (k + 1) window_s), t0 the first message's time
    (the first window starts at t0), until the last message. Only the chunks that overlap a
    window are read (by the chunk indexes) and only those kept for the next window. A damaged
    chunk is skipped and named in the window's ``damage``; a log without a summary section is a
    LogError (:func:`spa.io.read_log` salvages it)."""
    if not (np.isfinite(window_s) and window_s > 0) or not (np.isfinite(overlap_s) and 0 <= overlap_s):
        raise ValueError(f"window_s must be > 0 and overlap_s >= 0, got {window_s!r}, {overlap_s!r}")
    topic_set = None if topics is None else set(topics)
    with ChunkStream(path, lambda topic: topic_set is None or topic in topic_set) as stream:
        indexes = stream.chunk_indexes
        if not indexes:
            return
        first_ns = min(c.message_start_time for c in indexes)
        last_ns = max(c.message_end_time for c in indexes)
        decoded: dict[int, tuple[ChunkIndex, dict[str, Series] | None, str | None]] = {}
        no_samples: dict[str, Series] = {}  # per channel its fields without samples, once it had some
        k = 0
        while True:
            start_ns = first_ns + round((k * window_s - (overlap_s if k else 0.0)) * 1e9)
            end_ns = first_ns + round((k + 1) * window_s * 1e9)
            if start_ns > last_ns:
                return
            decoded = {at: entry for at, entry in decoded.items() if entry[0].message_end_time >= start_ns}
            for index in indexes:
                if index.chunk_start_offset not in decoded and index.message_start_time < end_ns \
                        and index.message_end_time >= start_ns:
                    try:
                        decoded[index.chunk_start_offset] = (index, stream.decode(index), None)
                    except CORRUPT as exc:
                        decoded[index.chunk_start_offset] = (
                            index, None, f"chunk at byte {index.chunk_start_offset} skipped ({exc})")
            used = [decoded[at] for at in sorted(decoded)
                    if decoded[at][0].message_start_time < end_ns and decoded[at][0].message_end_time >= start_ns]
            channels = {}
            for topic in stream.schemas:
                found = [parts[topic] for _, parts, _ in used if parts is not None and len(parts[topic])]
                if found and topic not in no_samples:
                    no_samples[topic] = found[0].select(slice(0, 0))
                whole = concat(found) if found else no_samples[topic] if topic in no_samples else _empty(stream, topic)
                arrival_ns = np.rint(whole.arrival_time_s * 1e9)
                channels[topic] = whole.select((arrival_ns >= start_ns) & (arrival_ns < end_ns))
            problems = [problem for _, _, problem in used if problem]
            yield Window(start_ns / 1e9, end_ns / 1e9, channels, "; ".join(problems) or None)
            k += 1


def _empty(stream: ChunkStream, topic: str) -> Series:
    reader = next(r for r in stream.reader.readers.values() if r.topic == topic)
    return reader.take()
