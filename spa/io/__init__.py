"""MCAP log I/O, the only MCAP code in the project. The format is specified in ``logs/README.md``.

A log holds channels of JSON messages (``jsonschema`` schemas, zstd chunks, every index and the
summary), metadata records and attachments. Times are float seconds at this API and integer
nanoseconds only inside the package. Modules by role: :mod:`~spa.io.container` (MCAP records),
:mod:`~spa.io.codec` (the fast JSON codec), :mod:`~spa.io.writer`, :mod:`~spa.io.reader`,
:mod:`~spa.io.salvage`, :mod:`~spa.io.summary` (``spa inspect``), :mod:`~spa.io.stream` (windows),
:mod:`~spa.io.schemas` and :mod:`~spa.io.visuals` (Foxglove scenes and transforms).
"""

import models.numba_cache  # noqa: F401  (first: keys numba's cache on the sources before any kernel is compiled)
from spa.io.codec import writable
from spa.io.data import Channel, LogData, LogError, provenance
from spa.io.reader import read_log
from spa.io.schemas import SCHEMAS, schema_for_topic
from spa.io.stream import Window, iter_windows
from spa.io.summary import summarize, summarize_file
from spa.io.visuals import ARC_THICKNESS_M, MARKER_DIAMETER_M, arc_scene_update, frame_transforms
from spa.io.writer import LogWriter, write_log

__all__ = ["ARC_THICKNESS_M", "MARKER_DIAMETER_M", "SCHEMAS", "Channel", "LogData", "LogError", "LogWriter", "Window",
           "arc_scene_update", "frame_transforms", "iter_windows", "provenance", "read_log", "schema_for_topic",
           "summarize", "summarize_file", "writable", "write_log"]
