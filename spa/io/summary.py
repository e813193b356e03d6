"""``spa inspect``: per channel counts, rates, gaps, time order, NaNs and latency.

:func:`summarize_file` takes what it can from the MCAP summary section (statistics, channels,
attachment and metadata indexes, chunk indexes) and reads the chunks one at a time for the rest,
so its memory is one chunk plus 16 bytes per message (the sample times and latencies whose
largest gap, duplicates and median need all of them), not the file. :func:`summarize` gives the
same from a :class:`LogData` already read.
"""

from __future__ import annotations

import numpy as np

from models.series import Series
from spa.io.data import LogData, LogError

_KEYS = ("rate_hz", "first_sample_time_s", "last_sample_time_s", "largest_gap_s", "non_monotonic", "duplicated",
         "nan_samples", "latency_median_s", "latency_max_s")


def _nan_rows(series: Series) -> np.ndarray:
    n = len(series)
    nan = np.zeros(n, dtype=bool)
    for values in series.fields.values():
        if values.dtype.kind == "f" and n:
            nan |= np.isnan(values.reshape(n, -1)).any(axis=1)
    return nan


def _channel_summary(schema_name: str, t: np.ndarray, latency: np.ndarray, nan_samples: int) -> dict:
    """A channel's line: ``t`` its sample times in log order, ``latency`` arrival - sample time."""
    n = t.size
    out: dict = {"schema": schema_name, "count": n}
    if n == 0:
        return out | dict.fromkeys(_KEYS)
    ordered = np.sort(t)
    span = float(ordered[-1] - ordered[0])
    return out | {
        "rate_hz": (n - 1) / span if span > 0 else None,
        "first_sample_time_s": float(ordered[0]),
        "last_sample_time_s": float(ordered[-1]),
        "largest_gap_s": float(np.diff(ordered).max()) if n > 1 else None,
        "non_monotonic": int(np.count_nonzero(np.diff(t) < 0)),
        "duplicated": int(n - np.unique(t).size),
        "nan_samples": nan_samples,
        "latency_median_s": float(np.median(latency)),
        "latency_max_s": float(latency.max()),
    }


def summarize(log: LogData) -> dict:
    """What ``spa inspect`` shows: per channel counts, rates, gaps, time order, NaNs and latency
    (arrival - sample time), plus metadata, attachments (name -> bytes) and damage. JSON-ready."""
    channels = {topic: _channel_summary(log.schemas[topic], s.sample_time_s, s.arrival_time_s - s.sample_time_s,
                                        int(_nan_rows(s).sum())) for topic, s in log.channels.items()}
    return {"path": log.path, "file_size_bytes": log.file_size_bytes, "damage": log.damage,
            "message_count": sum(c["count"] for c in channels.values()), "channels": channels,
            "metadata": log.metadata, "attachments": {name: len(data) for name, data in log.attachments.items()}}


def summarize_file(path) -> dict:
    """:func:`summarize` of the log at ``path`` without reading it whole: metadata, attachments and
    channels from the summary section, the rest from the chunks read one at a time (and the data
    section CRC checked on the way). A damaged log, or one without a summary, is read whole and
    salvaged by :func:`spa.io.read_log` (the same answer, at the memory of the whole file)."""
    from spa.io.reader import read_log
    from spa.io.stream import ChunkStream

    try:
        stream = ChunkStream(path)
    except LogError:
        return summarize(read_log(path))
    with stream:
        times: dict[str, list] = {topic: [] for topic in stream.schemas}
        latencies: dict[str, list] = {topic: [] for topic in stream.schemas}
        nans = dict.fromkeys(stream.schemas, 0)
        try:
            for parts in stream.decode_all_checked():
                for topic, series in parts.items():
                    times[topic].append(series.sample_time_s)
                    latencies[topic].append(series.arrival_time_s - series.sample_time_s)
                    nans[topic] += int(_nan_rows(series).sum())
        except LogError:
            return summarize(read_log(path))
        channels = {topic: _channel_summary(schema, np.concatenate(times[topic] or [np.zeros(0)]),
                                            np.concatenate(latencies[topic] or [np.zeros(0)]), nans[topic])
                    for topic, schema in stream.schemas.items()}
        return {"path": stream.path, "file_size_bytes": stream.file_size_bytes, "damage": None,
                "message_count": sum(c["count"] for c in channels.values()), "channels": channels,
                "metadata": stream.metadata, "attachments": dict(stream.attachment_sizes)}
