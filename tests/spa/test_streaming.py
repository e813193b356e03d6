"""`spa smooth` (batch) streamed chunk by chunk writes what the whole-log path writes, to the bit.

The smoother's chunks are shortened (4 s) so that a 13 s twin log takes four chunks and the stream
four windows; the whole-log path is the same pipeline asked for two methods (batch and static), which
reads the log whole and runs ``smoother.smooth`` on it.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from estimation.solvers import smoother
from models.series import Series
from spa import io as logs
from spa import pipeline

CHUNK_S = 4.0
TIMES = ("batch_time_s", "static_time_s", "methods")  # what the two paths may differ in


@pytest.fixture(scope="module")
def twin_log(tmp_path_factory):
    path = tmp_path_factory.mktemp("stream") / "sine.mcap"
    pipeline.simulate("validation-sine", path, seed=1, duration_s=13.0)
    return path


@pytest.fixture
def short_chunks(monkeypatch):
    monkeypatch.setattr(smoother, "SmootherOptions", functools.partial(smoother.SmootherOptions, chunk_s=CHUNK_S))


def _both(log_path, tmp_path):
    """The streamed output and the whole-log output (with the static estimate too) of one log."""
    options = pipeline.SmoothOptions(warm_up=False)
    streamed = pipeline.smooth(log_path, options, tmp_path / "streamed.mcap")
    whole = pipeline.smooth(log_path, pipeline.SmoothOptions(("batch", "static"), warm_up=False),
                            tmp_path / "whole.mcap")
    return streamed, whole, logs.read_log(streamed.output), logs.read_log(whole.output)


def _assert_same_log(a: logs.LogData, b: logs.LogData) -> None:
    """``a`` holds what ``b`` holds, to the bit, but ``b``'s static estimate and the timings."""
    extra = {"/estimate/static/state", "/visual/estimate/static", "/estimate/static/tf"}
    assert list(a.channels) == [t for t in b.channels if t not in extra]
    for topic, series in a.channels.items():
        other = b.channels[topic]
        assert len(series) == len(other), topic
        np.testing.assert_array_equal(series.sample_time_s, other.sample_time_s, err_msg=topic)
        np.testing.assert_array_equal(series.arrival_time_s, other.arrival_time_s, err_msg=topic)
        assert set(series.fields) == set(other.fields), topic
        for name, values in series.fields.items():
            np.testing.assert_array_equal(values, other.fields[name], err_msg=f"{topic} {name}")
    assert a.attachments == {k: v for k, v in b.attachments.items() if k != "estimate_params.static.toml"}
    assert set(a.metadata) == set(b.metadata)
    for name, record in a.metadata.items():
        assert {k: v for k, v in record.items() if k not in TIMES} == \
               {k: v for k, v in b.metadata[name].items() if k not in TIMES}, name


def test_the_streamed_batch_writes_the_whole_log_result_to_the_bit(twin_log, tmp_path, short_chunks):
    streamed, whole, a, b = _both(twin_log, tmp_path)
    assert len(a.metadata["spa"]["batch_iterations"].split(",")) == 4  # four chunks
    assert streamed.estimates == {} and streamed.samples["batch"] == len(whole.estimates["batch"])
    assert (streamed.messages, streamed.rejected, streamed.span_s) == \
           (whole.messages - sum(len(b.channels[t]) for t in ("/estimate/static/state", "/visual/estimate/static",
                                                               "/estimate/static/tf")),
            whole.rejected, whole.span_s)
    _assert_same_log(a, b)


def test_samples_rejected_across_window_edges_are_counted_as_on_the_whole_log(twin_log, tmp_path, short_chunks):
    """NaNs, duplicates and out-of-order samples on both sides of a window edge (arrival 4 s after the
    first message): the cleaning continues across windows as over the whole log."""
    log = logs.read_log(twin_log)
    edge_s = min(float(s.arrival_time_s.min()) for s in log.channels.values() if len(s)) + CHUNK_S
    channels = []
    for topic, series in log.channels.items():
        if topic in ("/bench/pressure", "/bench/valve_command", "/imu/gyro"):
            i = int(np.searchsorted(series.arrival_time_s, edge_s))
            fields = {k: v.copy() for k, v in series.fields.items()}
            t = series.sample_time_s.copy()
            t[i] = t[i - 1]  # a duplicate, the first sample after the edge
            t[i + 2] = t[i - 3]  # out of order
            first = next(iter(fields))
            fields[first][i - 2] = np.nan
            series = Series(t, series.arrival_time_s, fields)
        channels.append(logs.Channel(topic, log.schemas[topic], series))
    damaged = tmp_path / "damaged.mcap"
    logs.write_log(damaged, channels, log.metadata, log.attachments)
    with pytest.warns(pipeline.SpaWarning):
        streamed, whole, a, b = _both(damaged, tmp_path)
    rejected = streamed.rejected["/bench/pressure"]
    assert (rejected["nan"], rejected["duplicate"], rejected["out_of_order"]) == (1, 1, 1)
    assert streamed.rejected == whole.rejected
    _assert_same_log(a, b)


def test_a_log_without_a_summary_is_smoothed_whole(twin_log, tmp_path):
    """A cut log (no summary section) cannot be streamed: the whole-log path salvages it."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(twin_log.read_bytes()[: twin_log.stat().st_size * 2 // 3])
    with pytest.warns(pipeline.SpaWarning):
        result = pipeline.smooth(cut, pipeline.SmoothOptions(warm_up=False), tmp_path / "cut.est.mcap")
    assert "batch" in result.estimates and result.samples["batch"] == len(result.estimates["batch"])


def test_inspect_reads_a_long_log_in_groups_of_channels_with_the_same_answer(twin_log, monkeypatch):
    from spa.io import summary

    whole = summary.summarize(logs.read_log(twin_log))
    monkeypatch.setattr(summary, "PASS_BYTES", 16 * 3000.0)  # a group per channel or two
    assert len(summary.channel_groups({"a": 2000, "b": 1000, "c": 4000})) == 2
    assert summary.summarize_file(twin_log) == whole
    assert pipeline.inspect(twin_log).to_dict() == whole


def test_a_channel_summary_in_place_counts_as_the_plain_formulas(monkeypatch):
    """Sorted and partitioned in place, in blocks: the gaps, disorder, duplicates (NaN times one value,
    as np.unique) and latencies of the plain whole-array formulas, on times with ties, NaNs and infs."""
    from spa.io import summary

    monkeypatch.setattr(summary, "_BLOCK", 7)
    rng = np.random.default_rng(0)
    for trial in range(300):
        n = int(rng.integers(2, 40))
        t = np.round(rng.uniform(0.0, 5.0, n), 1)
        t[rng.integers(0, n, trial % 4)] = np.nan
        t[rng.integers(0, n, trial % 3)] = np.inf * (1 - 2 * (trial % 2))
        latency = rng.uniform(0.0, 1.0, n)
        with np.errstate(invalid="ignore"):
            gaps = np.diff(np.sort(t))
            expected = {"largest_gap_s": float(gaps.max()), "non_monotonic": int(np.count_nonzero(np.diff(t) < 0)),
                        "duplicated": n - np.unique(t).size, "latency_median_s": float(np.median(latency)),
                        "latency_max_s": float(latency.max())}
            got = summary.channel_summary("x", t.copy(), latency.copy(), 0)
        np.testing.assert_equal({k: got[k] for k in expected}, expected, err_msg=str(t))
