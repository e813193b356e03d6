"""The MCAP container: record framing, chunk records, message indexes and CRCs, shared by the
writer, the reader and the salvage. Every record but messages and chunks uses the mcap package's
record classes; the files are ordinary MCAP files that any reader (mcap, Foxglove) opens.
"""

from __future__ import annotations

import contextlib
import gc
import io
import itertools
import os
import struct
import threading
import zlib

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from numba import njit

from spa.io.data import LogError

MAGIC = b"\x89MCAP0\r\n"
CHUNK_BYTES = 1 << 20
WINDOW_RECORDS = 1 << 16  # messages serialised at a time; their chunks compress while the next are made
LOOKAHEAD = 4  # chunks opened by threads ahead of the reader
THREADS = min(4, os.cpu_count() or 1)  # that compress chunks while messages are made, or open them while read
MESSAGE_HEADER = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
                            ("log_time", "<u8"), ("publish_time", "<u8")])  # 31 bytes, packed
HEADER_SIZE = MESSAGE_HEADER.itemsize
CHUNK_HEADER = struct.Struct("<BQQQQII4sQ")  # opcode, length, start/end time, size, CRC, "zstd", data length


def message_indexes(channel_ids: np.ndarray, log_ns: np.ndarray, offsets: np.ndarray) -> tuple[bytes, dict]:
    """The message index records of a chunk's messages (in record order), one per channel in id
    order, and where each starts in those bytes."""
    by_channel = np.argsort(channel_ids, kind="stable")
    ids = channel_ids[by_channel]
    entries = np.column_stack([log_ns, offsets]).astype("<u8")[by_channel]
    cuts = [0] + (np.flatnonzero(np.diff(ids)) + 1).tolist() + [ids.size]
    records, starts, length = [], {}, 0
    for lo, hi in itertools.pairwise(cuts):
        data = entries[lo:hi].tobytes()
        records.append(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(data), int(ids[lo]), len(data)) + data)
        starts[int(ids[lo])] = length
        length += len(records[-1])
    return b"".join(records), starts


def record_bytes(*records) -> bytes:
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    return builder.end()


class Sink:
    """The file being written: its offset and the CRC of everything written so far."""

    def __init__(self, fh) -> None:
        self.fh, self.offset, self.crc = fh, 0, 0

    def write(self, data: bytes) -> None:
        self.fh.write(data)
        self.offset += len(data)
        self.crc = zlib.crc32(data, self.crc)


def media_type(name: str) -> str:
    return {".toml": "application/toml", ".json": "application/json", ".txt": "text/plain"}.get(
        os.path.splitext(name)[1], "application/octet-stream")


class Damage(Exception):
    """The log is damaged at this point; what was read before it is kept."""


@contextlib.contextmanager
def gc_paused():
    """Decoding creates millions of acyclic objects; the garbage collector's passes over them
    would take a third of the time."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def record_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"record {opcode:#04x}"


KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
CORRUPT = (Damage, struct.error, ValueError, UnicodeDecodeError, IndexError, zstandard.ZstdError, McapError)


def data_stream(body) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


# Messages are parsed by numba against a template of their channel (its first message, numbers


@njit(cache=True, nogil=True)
def message_records(buf, channel_id, log_time, starts, ends):
    """Fill the channel id, log time and data bounds of each message record in ``buf`` (a chunk's
    content); return their count, or -1 if ``buf`` holds anything but whole message records."""
    pos, n, size = np.int64(0), 0, buf.size
    while pos < size:
        if size - pos < 31 or buf[pos] != 0x05:
            return -1
        length, time = np.int64(0), np.int64(0)
        for b in range(8):
            length |= np.int64(buf[pos + 1 + b]) << (8 * b)
            time |= np.int64(buf[pos + 15 + b]) << (8 * b)
        if length < 22 or length > size - pos - 9:
            return -1
        channel_id[n] = np.int64(buf[pos + 9]) | (np.int64(buf[pos + 10]) << 8)
        log_time[n] = time
        starts[n], ends[n] = pos + 31, pos + 9 + length
        pos += 9 + length
        n += 1
    return n


_decompressors = threading.local()


def chunk_payload(path: str, body) -> bytes:
    """The content of a chunk record ``body`` (size and CRC checked; Damage if not).
    Thread-safe."""
    _, _, size, crc, name_length = struct.unpack_from("<QQQII", body)
    compression = str(body[32:32 + name_length], "utf-8")
    (data_length,) = struct.unpack_from("<Q", body, 32 + name_length)
    compressed = body[40 + name_length:40 + name_length + data_length]
    if len(compressed) != data_length:
        raise Damage("chunk data runs past its record")
    if compression == "zstd":
        if not hasattr(_decompressors, "zstd"):
            _decompressors.zstd = zstandard.ZstdDecompressor()
        payload = _decompressors.zstd.decompress(compressed, max_output_size=size)
    elif compression == "":
        payload = bytes(compressed)
    else:
        raise LogError(f"{path}: chunk compression {compression!r} is not supported")
    if len(payload) != size:
        raise Damage("chunk size mismatch")
    if crc and zlib.crc32(payload) != crc:
        raise Damage("chunk CRC mismatch")
    return payload


def chunk_offsets(data: bytes, pos: int) -> list[int]:
    """Where the chunk records are, following the record lengths from ``pos`` to the data end (or
    as far as they lead: the reader finds any damage itself)."""
    found = []
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == Opcode.DATA_END or pos + 9 + length > len(data):
            break
        if opcode == Opcode.CHUNK:
            found.append(pos)
        pos += 9 + length
    return found
