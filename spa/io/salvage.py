"""Salvage of damaged logs: where reading goes on after damage. A record that is not one (a
corrupt opcode or length, a cut) is passed by resynchronising on the next intact chunk: a chunk
opcode whose record fits in the file and whose content decompresses to its size with its CRC.
"""

from __future__ import annotations

import struct

from mcap.opcode import Opcode

from spa.io.container import CORRUPT, chunk_payload
from spa.io.data import LogError

_CHUNK_OPCODE = bytes([Opcode.CHUNK])
_MIN_CHUNK_BODY = 40  # start and end time, size, CRC, empty compression name, data length


def next_intact_chunk(path: str, data: bytes, start: int) -> int | None:
    """The offset of the first intact chunk record at or after ``start`` (one with a CRC: a chunk
    without one cannot be told from noise), or None."""
    view, size = memoryview(data), len(data)
    pos = start
    while True:
        pos = data.find(_CHUNK_OPCODE, pos)
        if pos < 0 or pos + 9 + _MIN_CHUNK_BODY > size:
            return None
        (length,) = struct.unpack_from("<Q", data, pos + 1)
        if _MIN_CHUNK_BODY <= length <= size - pos - 9 and struct.unpack_from("<I", data, pos + 9 + 24)[0]:
            try:
                chunk_payload(path, view[pos + 9:pos + 9 + length])
                return pos
            except (*CORRUPT, LogError):
                pass
        pos += 1


class DamageReport:
    """What a salvage found: the problems in file order, and what they cost."""

    def __init__(self) -> None:
        self.problems: list[str] = []

    def add(self, problem: str) -> None:
        self.problems.append(problem)

    def text(self, kept: int, last_log_time_s: float) -> str | None:
        """None if nothing was found, else the problems and what was kept (``kept`` messages, the
        last at log time ``last_log_time_s``): the counts are those of what the reader returns."""
        if not self.problems:
            return None
        what = "; ".join(self.problems)
        if not kept:
            return f"{what}: no messages salvaged"
        return f"{what}: salvaged {kept} messages up to t={last_log_time_s:.3f} s"
