"""Writing logs: :func:`write_log` (a whole log at once) and :class:`LogWriter` (a log written as
its data comes: open, add batches of channel samples, close). Messages are merged by arrival time
and cut into zstd chunks by threads while the next are made; a log is written under a unique
temporary name in its directory and renamed over ``path`` when complete (an atomic
``os.replace``), so a failed, interrupted or concurrent write never leaves a partial or mixed file.
"""

from __future__ import annotations

import collections
import concurrent.futures
import os
import signal
import struct
import tempfile
import threading
import zlib
from collections.abc import Callable, Iterable
from types import FrameType

import numpy as np
import zstandard
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    ChunkIndex,
    DataEnd,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.records import Channel as McapChannel

from models.series import Series
from spa.io.codec import Encoder, fill_records, window_inputs
from spa.io.container import (
    CHUNK_BYTES,
    CHUNK_HEADER,
    MAGIC,
    MESSAGE_HEADER,
    THREADS,
    WINDOW_RECORDS,
    Sink,
    media_type,
    message_indexes,
    record_bytes,
)
from spa.io.data import Channel, LogError, version
from spa.io.schemas import SCHEMA_TEXTS, check_schema

_compressors = threading.local()


def _window_chunks(inputs: tuple, header: np.ndarray) -> list[tuple]:
    """A thread's job: the records of a window (:func:`window_inputs`) cut into chunks of about
    :data:`CHUNK_BYTES`, each as (CRC, zstd data, size, its records' headers, its message index
    records, where each of those starts)."""
    if not hasattr(_compressors, "zstd"):  # one per thread: they are not thread-safe
        _compressors.zstd = zstandard.ZstdCompressor(level=1)
    (template, header_bytes, literals, literal_ends, first_slot, text, cursor, kind), capacity = inputs
    out = np.empty(capacity, np.uint8)
    record_start = np.empty(header.size + 1, np.uint64)
    fill_records(template, header_bytes, literals, literal_ends, first_slot, text, cursor, kind, out, record_start)
    starts = record_start.astype(np.int64)
    bounds = (np.flatnonzero(np.diff(starts[:-1] // CHUNK_BYTES)) + 1).tolist()
    chunks = []
    for a, b in zip([0] + bounds, bounds + [header.size], strict=True):
        payload = out[starts[a]:starts[b]]
        indexes = message_indexes(header["channel_id"][a:b], header["log_time"][a:b], starts[a:b] - starts[a])
        crc = zlib.crc32(payload.data)
        chunks.append((crc, _compressors.zstd.compress(payload), payload.size, header[a:b], *indexes))
    return chunks


# --- the temporary file -----------------------------------------------------------------------------

_live_temporaries: set[str] = set()
_previous_handlers: dict[int, Callable[[int, FrameType | None], object] | int | None] = {}
_STOP_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP") if hasattr(signal, name))
_creating: list[int] = []  # non-empty while a temporary file is made and registered: a stop signal waits
_deferred: list[int] = []  # the stop signals that came meanwhile


def _remove_temporaries_and_stop(signum, frame) -> None:
    """SIGTERM or SIGHUP during a write: remove the temporary files, then do what the signal did before.
    One that comes while a temporary file is made and registered is handled right after."""
    if _creating:
        _deferred.append(signum)
        return
    for temporary in list(_live_temporaries):
        _remove(temporary)
    _live_temporaries.clear()
    previous = _previous_handlers.get(signum, signal.SIG_DFL)
    _restore_handlers()
    if callable(previous):
        previous(signum, frame)
    elif previous == signal.SIG_DFL:
        os.kill(os.getpid(), signum)


def _restore_handlers() -> None:
    for signum, previous in _previous_handlers.items():
        signal.signal(signum, previous)
    _previous_handlers.clear()


def _remove(path: str) -> None:
    try:
        os.remove(path)
    except FileNotFoundError:
        pass


class _Replacement:
    """A new file beside ``path`` under a unique name (``tempfile.mkstemp``): :meth:`commit` renames
    it over ``path`` (atomic), :meth:`discard` removes it; SIGTERM and SIGHUP remove it too (the
    handlers are set while a temporary file exists, from the main thread)."""

    def __init__(self, path: str) -> None:
        self.path = path
        parent = os.path.dirname(path)
        if parent and not os.path.exists(parent):
            os.makedirs(parent, exist_ok=True)
        main = threading.current_thread() is threading.main_thread()
        # The handlers go in before the file exists: blocking the signals in this thread does not keep
        # another one (numpy's, numba's) from taking a stop signal with the default action, which ended the
        # process between the file's creation and the handlers' (a .partial left: a CI flake).
        _creating.append(1)
        try:
            if not _live_temporaries and main:
                for signum in _STOP_SIGNALS:
                    if signal.getsignal(signum) != signal.SIG_IGN:  # an ignored signal (nohup) stays ignored
                        _previous_handlers[signum] = signal.signal(signum, _remove_temporaries_and_stop)
            try:
                fd, self.temporary = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".partial",
                                                      dir=parent or ".")
            except BaseException:
                if not _live_temporaries:
                    _restore_handlers()
                raise
            _live_temporaries.add(self.temporary)
        finally:
            _creating.pop()
        if _deferred and not _creating:
            _remove_temporaries_and_stop(_deferred.pop(), None)
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # as open() would make it, not mkstemp's 0600
        self.fh = os.fdopen(fd, "wb")

    def _forget(self) -> None:
        _live_temporaries.discard(self.temporary)
        if not _live_temporaries:
            _restore_handlers()

    def commit(self) -> None:
        self.fh.close()
        os.replace(self.temporary, self.path)
        self._forget()

    def discard(self) -> None:
        self.fh.close()
        _remove(self.temporary)
        self._forget()


def write_file(path, data: bytes) -> None:
    """``data`` as the file ``path``, atomically: written to a unique temporary file beside it (removed on
    failure, SIGTERM and SIGHUP), then renamed over ``path``; its folders are made. The one atomic write of a
    whole file (the commands' texts, the reports, the exports); logs go through :class:`LogWriter`. An
    OSError is raised as it comes (after the temporary file is removed), for the caller's one-line message."""
    replacement = _Replacement(os.fspath(path))
    try:
        replacement.fh.write(data)
        replacement.commit()
    except BaseException:
        replacement.discard()
        raise


def _os_error(path: str, exc: OSError) -> LogError:
    return LogError(f"cannot write {path}: {(exc.strerror or str(exc)).lower()}")


# --- the writer ---------------------------------------------------------------------------------------


def _check_records(metadata: dict, attachments: dict) -> None:
    for name, record in metadata.items():
        if not all(isinstance(v, str) for v in (name, *record, *record.values())):
            raise ValueError(f"metadata {name!r}: names, keys and values must be strings")
    for name, data in attachments.items():
        if not isinstance(data, (bytes, bytearray)):
            raise ValueError(f"attachment {name!r} must be bytes, got {type(data).__name__}")


class LogWriter:
    """An MCAP log written incrementally: the channels ``(topic, schema_name)`` declared up front,
    then :meth:`add` batches of samples as they come (each batch merged by arrival time into its own
    chunks), and :meth:`close` writes the summary and indexes and puts the file at ``path``. As a
    context manager it closes, or on an exception discards the file. Memory holds one batch.

    ``progress(n)`` is called with the number of messages just written (``tqdm.update`` fits).
    Fields that do not match the schema raise ValueError; a path that cannot be written, LogError.
    """

    def __init__(self, path, channels: Iterable[tuple[str, str]], metadata: dict[str, dict[str, str]] | None = None,
                 attachments: dict[str, bytes] | None = None, progress: Callable[[int], object] | None = None) -> None:
        self.path = os.fspath(path)
        self.channels = [tuple(c) for c in channels]
        self.metadata, self.attachments, self.progress = metadata or {}, attachments or {}, progress
        topics = [topic for topic, _ in self.channels]
        if len(set(topics)) != len(topics):
            raise ValueError(f"duplicate topics in {topics}")
        for topic, schema_name in self.channels:
            check_schema(topic, schema_name)
        _check_records(self.metadata, self.attachments)
        self.counts = [0] * len(self.channels)
        self.first_ns: int | None = None
        self.last_ns: int | None = None
        self.chunk_indexes: list[ChunkIndex] = []
        try:
            self._file = _Replacement(self.path)
        except OSError as exc:
            raise _os_error(self.path, exc) from None
        self._guarded(self._write_head)

    def _guarded(self, write: Callable[[], None]) -> None:
        """Run ``write``; on any error discard the file (an OSError becomes a LogError)."""
        try:
            write()
        except BaseException as exc:
            self.discard()
            if isinstance(exc, OSError):
                raise _os_error(self.path, exc) from None
            raise

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(self, kind, value, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self.discard()

    def _write_head(self) -> None:
        sink = self.sink = Sink(self._file.fh)
        sink.write(MAGIC)
        sink.write(record_bytes(Header(profile="", library=f"spa-estimation {version('spa-estimation')}")))
        schema_ids: dict[str, int] = {}
        for _, schema_name in self.channels:
            schema_ids.setdefault(schema_name, len(schema_ids) + 1)
        self.schemas = [Schema(id=i, name=name, encoding="jsonschema", data=SCHEMA_TEXTS[name])
                        for name, i in schema_ids.items()]
        self.mcap_channels = [McapChannel(id=i + 1, topic=topic, message_encoding="json", metadata={},
                                          schema_id=schema_ids[schema_name])
                              for i, (topic, schema_name) in enumerate(self.channels)]
        sink.write(record_bytes(*self.schemas, *self.mcap_channels))
        self.metadata_indexes: list[MetadataIndex] = []
        self.attachment_indexes: list[AttachmentIndex] = []
        self._write_metadata(self.metadata)
        for name, data in self.attachments.items():
            start = sink.offset
            attachment = Attachment(create_time=0, log_time=0, name=name, media_type=media_type(name),
                                    data=bytes(data))
            sink.write(record_bytes(attachment))
            self.attachment_indexes.append(AttachmentIndex(
                offset=start, length=sink.offset - start, log_time=0, create_time=0, data_size=len(data), name=name,
                media_type=attachment.media_type))

    def add(self, batch: dict[str, Series]) -> None:
        """Write a batch: ``topic -> Series`` of new samples for some of the declared channels."""
        unknown = sorted(set(batch) - {topic for topic, _ in self.channels})
        if unknown:
            raise ValueError(f"topics {unknown} were not declared when the log was opened")
        encoders = [Encoder.of(Channel(topic, schema_name, batch[topic])) if topic in batch
                    else Encoder.empty(schema_name) for topic, schema_name in self.channels]
        self._guarded(lambda: self._write_encoders(encoders))

    def _write_encoders(self, encoders: list[Encoder]) -> None:
        self.chunk_indexes += _write_chunks(self.sink, encoders, self.counts, self.progress)
        for i, e in enumerate(encoders):
            if e.arrival_ns.size:
                self.counts[i] += e.arrival_ns.size
                first, last = int(e.arrival_ns.min()), int(e.arrival_ns.max())
                self.first_ns = first if self.first_ns is None else min(self.first_ns, first)
                self.last_ns = last if self.last_ns is None else max(self.last_ns, last)

    def _write_metadata(self, metadata: dict[str, dict[str, str]]) -> None:
        for name, record in metadata.items():
            start = self.sink.offset
            self.sink.write(record_bytes(Metadata(name=name, metadata=dict(record))))
            self.metadata_indexes.append(MetadataIndex(offset=start, length=self.sink.offset - start, name=name))

    def close(self, metadata: dict[str, dict[str, str]] | None = None) -> None:
        """Write ``metadata`` (records known only at the end, after the data: a log cut before its end
        loses them), the data end, the summary (statistics, chunk, attachment and metadata indexes) and
        the footer, and put the log at ``path``."""
        late = metadata or {}
        _check_records(late, {})
        if set(late) & set(self.metadata):
            raise ValueError(f"metadata {sorted(set(late) & set(self.metadata))} was written when the log was opened")

        def finish() -> None:
            self._write_metadata(late)
            self.metadata = self.metadata | late
            self._write_tail()
            self._file.commit()

        self._guarded(finish)

    def discard(self) -> None:
        """Remove the unfinished log (``path`` is not touched)."""
        self._file.discard()

    def _write_tail(self) -> None:
        sink = self.sink
        sink.write(record_bytes(DataEnd(data_section_crc=sink.crc)))
        counts = {c.id: n for c, n in zip(self.mcap_channels, self.counts, strict=True) if n}
        statistics = Statistics(
            message_count=sum(self.counts), schema_count=len(self.schemas), channel_count=len(self.mcap_channels),
            attachment_count=len(self.attachments), metadata_count=len(self.metadata),
            chunk_count=len(self.chunk_indexes), message_start_time=self.first_ns or 0,
            message_end_time=self.last_ns or 0, channel_message_counts=counts)
        groups: list[tuple[int, list]] = [(Opcode.SCHEMA, self.schemas), (Opcode.CHANNEL, self.mcap_channels),
                  (Opcode.STATISTICS, [statistics]), (Opcode.CHUNK_INDEX, self.chunk_indexes),
                  (Opcode.ATTACHMENT_INDEX, self.attachment_indexes), (Opcode.METADATA_INDEX, self.metadata_indexes)]
        summary_start = sink.offset
        parts: list[bytes] = []
        offsets: list[SummaryOffset] = []
        for opcode, records in groups:
            if records:
                data = record_bytes(*records)
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + sum(map(len, parts)),
                                             group_length=len(data)))
                parts.append(data)
        summary_offset_start = summary_start + sum(map(len, parts))
        summary = b"".join(parts) + record_bytes(*offsets)
        footer = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
        sink.write(summary)
        sink.write(footer + struct.pack("<I", zlib.crc32(footer, zlib.crc32(summary))))
        sink.write(MAGIC)


def write_log(path, channels: Iterable[Channel], metadata: dict[str, dict[str, str]] | None = None,
              attachments: dict[str, bytes] | None = None, progress: Callable[[int], object] | None = None) -> None:
    """Write an MCAP log: the channels merged into one stream by arrival time (stable), then indexes.

    The channels are checked before anything is written; the log is written under a unique
    temporary name and renamed to ``path`` (see :class:`LogWriter`, of which this is one batch).
    ``progress(n)`` is called with the number of messages just written (``tqdm.update`` fits).
    Fields that do not match the schema raise ValueError; a path that cannot be written, LogError.
    """
    channels = list(channels)
    topics = [c.topic for c in channels]
    if len(set(topics)) != len(topics):
        raise ValueError(f"duplicate topics in {topics}")
    _check_records(metadata or {}, attachments or {})
    encoders = [Encoder.of(c) for c in channels]
    with LogWriter(path, [(c.topic, c.schema_name) for c in channels], metadata, attachments, progress) as writer:
        writer._guarded(lambda: writer._write_encoders(encoders))


def _write_chunks(sink: Sink, encoders: list[Encoder], sequence_start: list[int], progress) -> list[ChunkIndex]:
    """All messages merged by arrival time (ties keep the channel order, then the series order), in
    chunks of about :data:`CHUNK_BYTES`, each followed by its message indexes. The messages are
    made :data:`WINDOW_RECORDS` at a time (a window's last chunk may be shorter) while threads
    compress the chunks of the windows before. ``sequence_start``: each channel's first sequence
    number (the messages it had before)."""
    counts = [e.arrival_ns.size for e in encoders]
    log_ns = np.concatenate([e.arrival_ns for e in encoders] or [np.zeros(0, np.int64)])
    order = np.argsort(log_ns, kind="stable")
    channel = np.repeat(np.arange(len(encoders)), counts)[order]
    position = np.empty(order.size, np.int64)  # of each channel's samples in the merged stream
    position[order] = np.arange(order.size)
    firsts = np.cumsum([0] + counts)
    header = np.zeros(order.size, MESSAGE_HEADER)
    header["opcode"] = Opcode.MESSAGE
    header["channel_id"] = channel + 1
    header["sequence"] = np.concatenate([e.sequence + s for e, s in zip(encoders, sequence_start, strict=True)]
                                        or [np.zeros(0)]).astype(np.int64)[order]
    header["log_time"] = log_ns[order]
    header["publish_time"] = np.concatenate([e.sample_ns for e in encoders] or [np.zeros(0)]).astype(np.int64)[order]

    chunk_indexes: list[ChunkIndex] = []

    def write(chunks: list[tuple]) -> None:
        for crc, compressed, size, rows, indexes, index_offsets in chunks:
            start, first, last = sink.offset, int(rows["log_time"][0]), int(rows["log_time"][-1])
            sink.write(CHUNK_HEADER.pack(Opcode.CHUNK, CHUNK_HEADER.size - 9 + len(compressed), first, last, size,
                                          crc, 4, b"zstd", len(compressed)))
            sink.write(compressed)
            chunk_length = sink.offset - start
            index_offsets = {k: sink.offset + v for k, v in index_offsets.items()}
            sink.write(indexes)
            chunk_indexes.append(ChunkIndex(
                message_start_time=first, message_end_time=last, chunk_start_offset=start, chunk_length=chunk_length,
                message_index_offsets=index_offsets, message_index_length=len(indexes), compression="zstd",
                compressed_size=len(compressed), uncompressed_size=size))
            if progress is not None:
                progress(rows.size)

    with concurrent.futures.ThreadPoolExecutor(max_workers=THREADS) as pool:
        pending: collections.deque = collections.deque()
        for lo in range(0, order.size, WINDOW_RECORDS):
            hi = min(lo + WINDOW_RECORDS, order.size)
            rows = [slice(*np.searchsorted(position[a:b], [lo, hi]).tolist())
                    for a, b in zip(firsts[:-1], firsts[1:], strict=True)]
            inputs = window_inputs(encoders, rows, channel[lo:hi], header[lo:hi])
            pending.append(pool.submit(_window_chunks, inputs, header[lo:hi]))
            while pending and (pending[0].done() or len(pending) > 2 * THREADS):
                write(pending.popleft().result())
        while pending:
            write(pending.popleft().result())
    return chunk_indexes
