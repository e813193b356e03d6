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


_BLOCK = 1 << 20  # elements of the temporaries of a channel's summary


def channel_summary(schema_name: str, t: np.ndarray, latency: np.ndarray, nan_samples: int) -> dict:
    """A channel's line: ``t`` its sample times in log order, ``latency`` arrival - sample time; both
    the summary's own (sorted and partitioned in place: its temporaries are a few MB, not the channel)."""
    n = t.size
    out: dict = {"schema": schema_name, "count": n}
    if n == 0:
        return out | dict.fromkeys(_KEYS)
    non_monotonic = int(np.count_nonzero(t[1:] < t[:-1]))
    t.sort()
    span = float(t[-1] - t[0])
    gaps = [np.max(t[a + 1:b + 1] - t[a:b]) for a, b in ((a, min(a + _BLOCK, n - 1)) for a in range(0, n - 1, _BLOCK))]
    nans = int(np.count_nonzero(np.isnan(t[-1:]))) and int(np.count_nonzero(np.isnan(t)))
    distinct = 1 + int(np.count_nonzero(t[1:] != t[:-1])) - max(nans - 1, 0)  # np.unique: NaNs are one value
    latency_max = float(latency.max())
    return out | {
        "rate_hz": (n - 1) / span if span > 0 else None,
        "first_sample_time_s": float(t[0]),
        "last_sample_time_s": float(t[-1]),
        "largest_gap_s": float(np.max(gaps)) if n > 1 else None,
        "non_monotonic": non_monotonic,
        "duplicated": n - distinct,
        "nan_samples": nan_samples,
        "latency_median_s": float(np.median(latency, overwrite_input=True)),
        "latency_max_s": latency_max,
    }


def summarize(log: LogData) -> dict:
    """What ``spa inspect`` shows: per channel counts, rates, gaps, time order, NaNs and latency
    (arrival - sample time), plus metadata, attachments (name -> bytes) and damage. JSON-ready."""
    channels = {topic: channel_summary(log.schemas[topic], s.sample_time_s.copy(), s.arrival_time_s - s.sample_time_s,
                                        int(_nan_rows(s).sum())) for topic, s in log.channels.items()}
    return {"path": log.path, "file_size_bytes": log.file_size_bytes, "damage": log.damage,
            "message_count": sum(c["count"] for c in channels.values()), "channels": channels,
            "metadata": log.metadata, "attachments": {name: len(data) for name, data in log.attachments.items()}}


class _Growing:
    """A float array filled in order: ``capacity`` up front, doubled if more come."""

    def __init__(self, capacity: int) -> None:
        self.data, self.size = np.empty(capacity), 0

    def extend(self, values: np.ndarray) -> None:
        end = self.size + values.size
        if end > self.data.size:
            grown = np.empty(max(end, 2 * self.data.size))
            grown[:self.size] = self.data[:self.size]
            self.data = grown
        self.data[self.size:end] = values
        self.size = end

    def values(self) -> np.ndarray:
        return self.data[:self.size]


#: What one read of the chunks keeps [bytes]: a log with more messages is read once per group of channels.
PASS_BYTES = 64e6
_BYTES_PER_MESSAGE = 16  # a sample time and a latency


def channel_groups(expected: dict[str, int]) -> list[list[str]]:
    """The channels in order, in groups of at most :data:`PASS_BYTES` of kept times (a larger channel alone)."""
    groups: list[list[str]] = [[]]
    size = 0
    for topic, count in expected.items():
        if groups[-1] and size + count * _BYTES_PER_MESSAGE > PASS_BYTES:
            groups.append([])
            size = 0
        groups[-1].append(topic)
        size += count * _BYTES_PER_MESSAGE
    return groups


def _summarize_channels(path, topics: list[str], expected: dict[str, int]) -> dict:
    """The summary lines of ``topics``, from one read of the chunks (LogError at the first damage)."""
    from spa.io.stream import ChunkStream

    wanted = set(topics)
    with ChunkStream(path, lambda topic: topic in wanted) as stream:
        # One array per channel, sized by the summary's statistics: the chunks' own small arrays come and
        # go, and a heap pinned by many small kept arrays (what a list of per-chunk parts makes) is not.
        times = {topic: _Growing(expected[topic]) for topic in stream.schemas}
        latencies = {topic: _Growing(expected[topic]) for topic in stream.schemas}
        nans = dict.fromkeys(stream.schemas, 0)
        for parts in stream.decode_all_checked():
            for topic, series in parts.items():
                times[topic].extend(series.sample_time_s)
                latencies[topic].extend(series.arrival_time_s - series.sample_time_s)
                nans[topic] += int(_nan_rows(series).sum())
        return {topic: channel_summary(schema, times.pop(topic).values(), latencies.pop(topic).values(), nans[topic])
                for topic, schema in stream.schemas.items()}


def summarize_file(path) -> dict:
    """:func:`summarize` of the log at ``path`` without reading it whole: metadata, attachments and
    channels from the summary section, the rest from the chunks read one at a time (and the data
    section CRC checked on the way), once per group of channels that keeps at most
    :data:`PASS_BYTES`. A damaged log, or one without a summary, is read whole and salvaged by
    :func:`spa.io.read_log` (the same answer, at the memory of the whole file)."""
    from spa.io.reader import read_log
    from spa.io.stream import ChunkStream

    try:
        stream = ChunkStream(path)
    except LogError:
        return summarize(read_log(path))
    with stream:
        statistics = stream.summary.statistics
        if statistics is None:  # ChunkStream refuses such a log: a None here is a bug
            raise LogError(f"{path}: the summary has no statistics record")
        counts = statistics.channel_message_counts
        ids = {r.topic: i for i, r in stream.reader.readers.items()}
        expected = {topic: counts.get(ids[topic], 0) for topic in stream.schemas}
        found: dict = {}
        try:
            for group in channel_groups(expected):
                found |= _summarize_channels(path, group, expected)
        except LogError:
            return summarize(read_log(path))
        channels = {topic: found[topic] for topic in stream.schemas}
        return {"path": stream.path, "file_size_bytes": stream.file_size_bytes, "damage": None,
                "message_count": sum(c["count"] for c in channels.values()), "channels": channels,
                "metadata": stream.metadata, "attachments": dict(stream.attachment_sizes)}
