"""The streaming API: the log in time windows (only the overlapping chunks read), the incremental
writer, and the summary from the summary section (what `spa inspect` shows)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from models.series import Series
from spa import io
from spa.io import stream


def _assert_same(got: Series, want: Series) -> None:
    assert np.array_equal(got.sample_time_s, want.sample_time_s)
    assert np.array_equal(got.arrival_time_s, want.arrival_time_s)
    assert set(got.fields) == set(want.fields)
    for name, values in want.fields.items():
        assert np.array_equal(got.fields[name], values, equal_nan=values.dtype.kind == "f"), name


@pytest.mark.parametrize("window_s, overlap_s", [(0.25, 0.0), (0.3, 0.1), (5.0, 0.0)])
def test_windows_hold_what_read_log_gives_in_that_time(damaged_logs, window_s, overlap_s):
    whole = io.read_log(damaged_logs.source)
    windows = list(io.iter_windows(damaged_logs.source, window_s, overlap_s))
    first = min(s.arrival_time_s.min() for s in whole.channels.values() if len(s))
    assert windows[0].start_s == pytest.approx(first) and all(w.damage is None for w in windows)
    for k, w in enumerate(windows):
        assert w.end_s - w.start_s == pytest.approx(window_s + (overlap_s if k else 0.0))
        for topic, series in whole.channels.items():
            arrival_ns = np.rint(series.arrival_time_s * 1e9)
            inside = (arrival_ns >= round(w.start_s * 1e9)) & (arrival_ns < round(w.end_s * 1e9))
            _assert_same(w.channels[topic], series.select(inside))
    last = max(s.arrival_time_s.max() for s in whole.channels.values())
    assert windows[-1].end_s > last >= windows[-1].start_s
    if overlap_s == 0:  # every message in exactly one window
        assert sum(len(s) for w in windows for s in w.channels.values()) == damaged_logs.total


def test_windows_read_only_the_chunks_they_overlap(damaged_logs, monkeypatch):
    read = []
    decode = stream.ChunkStream.decode

    def counting(self, index):
        read.append(index.chunk_start_offset)
        return decode(self, index)

    monkeypatch.setattr(stream.ChunkStream, "decode", counting)
    windows = io.iter_windows(damaged_logs.source, 0.2)
    next(windows)
    chunks = len(damaged_logs.chunks())
    assert 0 < len(read) < chunks / 3
    list(windows)
    assert sorted(read) == sorted(set(read)) and len(read) == chunks  # each chunk decoded once


def test_windows_of_chosen_topics_and_bad_arguments(damaged_logs):
    window = next(io.iter_windows(damaged_logs.source, 1.0, topics=["/imu/gyro"]))
    assert list(window.channels) == ["/imu/gyro"]
    with pytest.raises(ValueError, match="window_s must be > 0"):
        next(io.iter_windows(damaged_logs.source, 0.0))


def test_a_log_without_summary_is_a_log_error_for_windows(damaged_logs):
    cut = damaged_logs.edit_bytes(lambda d: d[:len(d) // 2], name="cut.mcap")
    with pytest.raises(io.LogError, match="summary section"):
        next(io.iter_windows(cut, 1.0))


def test_the_incremental_writer_writes_what_write_log_writes(tmp_path, make_synthetic_channels):
    channels = make_synthetic_channels()
    whole = tmp_path / "whole.mcap"
    io.write_log(whole, channels, {"spa": {"created_by": "tests"}}, {"a.txt": b"x"})
    path = tmp_path / "batches.mcap"
    cuts = [0.0, 0.7, 1.3, 10.0]
    with io.LogWriter(path, [(c.topic, c.schema_name) for c in channels], {"spa": {"created_by": "tests"}},
                      {"a.txt": b"x"}) as writer:
        for lo, hi in itertools.pairwise(cuts):
            batch = {c.topic: c.series.select((c.series.arrival_time_s >= lo) & (c.series.arrival_time_s < hi))
                     for c in channels}
            writer.add({topic: s for topic, s in batch.items() if len(s)})
    got, want = io.read_log(path), io.read_log(whole)
    assert got.damage is None and got.metadata == want.metadata and got.attachments == want.attachments
    for topic, series in want.channels.items():
        _assert_same(got.channels[topic], series)
    assert io.summarize_file(path)["channels"] == io.summarize_file(whole)["channels"]


def test_the_incremental_writer_checks_its_input_and_discards_on_error(tmp_path):
    with pytest.raises(ValueError, match="schema must be spa.ImuGyro"):
        io.LogWriter(tmp_path / "x.mcap", [("/imu/gyro", "spa.Pressure")])
    t = np.arange(3) / 10
    with pytest.raises(ValueError, match="not declared"):
        with io.LogWriter(tmp_path / "x.mcap", [("/imu/gyro", "spa.ImuGyro")]) as writer:
            writer.add({"/imu/gyro": Series(t, t, {f"angular_velocity_rad_s.{a}": t for a in "xyz"})})
            writer.add({"/imu/other": Series(t, t, {})})
    assert list(tmp_path.iterdir()) == []


def test_summarize_file_equals_summarize_of_the_whole_log(synthetic_log, damaged_logs):
    for path in (synthetic_log[0], damaged_logs.source):
        assert io.summarize_file(path) == io.summarize(io.read_log(path))


def test_summarize_file_of_a_damaged_log_is_the_salvage(damaged_logs):
    at = damaged_logs.chunks()[4][0]

    def scramble(data):
        data[at + 100:at + 140] = bytes(40)
        return data

    path = damaged_logs.edit_bytes(scramble, name="scrambled.mcap")
    summary = io.summarize_file(path)
    assert summary == io.summarize(io.read_log(path)) and summary["damage"].startswith(f"chunk at byte {at}")


def test_summarize_file_sees_a_damaged_metadata_record(damaged_logs):
    """Outside the chunks, only the data section CRC sees it."""
    data = damaged_logs.source.read_bytes()
    at = data.index(b"created_by")

    def flip(d):
        d[at] ^= 0x20
        return d

    path = damaged_logs.edit_bytes(flip, name="metadata.mcap")
    summary = io.summarize_file(path)
    assert summary == io.summarize(io.read_log(path)) and summary["damage"].startswith("data section CRC mismatch")
