"""Logs from other writers that crashed the reader (issue 9): each reads, or is one clear LogError."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.writer import Writer

from spa import io


def _marker(k: int) -> dict:
    return {"timestamp": {"sec": 1, "nsec": k}, "position_m": {"x": 0.1 * k, "y": 0.0, "z": -1.0}}


def _pressure(k: int, chamber=(2e5, 2e5, 2e5)) -> dict:
    return {"timestamp": {"sec": 1, "nsec": k}, "chamber_pa": list(chamber), "supply_pa": 4e5, "atmosphere_pa": 1e5}


def _log(path, channels: list[tuple[str, str, list[dict]]]) -> str:
    """A log by the mcap package's writer: per channel (topic, schema name, messages)."""
    with open(path, "wb") as fh:
        writer = Writer(fh, chunk_size=4096)
        writer.start()
        ids = []
        for topic, schema_name, _ in channels:
            schema = writer.register_schema(schema_name, "jsonschema", b"{}")
            ids.append(writer.register_channel(topic, "json", schema))
        for k in range(10):
            for channel_id, (_, _, messages) in zip(ids, channels, strict=True):
                if k < len(messages):
                    writer.add_message(channel_id, log_time=2 * 10**9 + k, data=json.dumps(messages[k]).encode(),
                                       publish_time=0)
        writer.finish()
    return str(path)


def _one_line_error(path, match: str) -> str:
    with pytest.raises(io.LogError, match=match) as info:
        io.read_log(path)
    assert "\n" not in str(info.value)
    return str(info.value)


def test_a_foreign_channel_that_cannot_be_read_is_skipped_and_named(tmp_path):
    joints = [{"names": ["a", "b"], "joints": [{"x": 1.0}, {"x": 2.0}]}] * 10
    path = _log(tmp_path / "foreign.mcap", [("/camera/marker", "spa.MarkerPosition", [_marker(k) for k in range(10)]),
                                             ("/robot/joints", "acme.Joints", joints)])
    log = io.read_log(path)
    assert list(log.channels) == ["/camera/marker"] and len(log.channels["/camera/marker"]) == 10
    assert log.damage.startswith("channel /robot/joints (acme.Joints) skipped: /robot/joints: messages do not fit")
    assert log.damage.endswith("salvaged 10 messages up to t=2.000 s")


def test_a_foreign_channel_of_numbers_is_read_as_json_says(tmp_path):
    path = _log(tmp_path / "foreign.mcap", [("/acme/temperature", "acme.Temperature",
                                             [{"timestamp": {"sec": 2, "nsec": k}, "kelvin": 300.0 + k}
                                              for k in range(10)])])
    log = io.read_log(path)
    assert log.damage is None and np.array_equal(log.channels["/acme/temperature"].fields["kelvin"],
                                                 300.0 + np.arange(10))


def test_a_field_missing_from_every_message_is_a_log_error(tmp_path):
    messages = [{"timestamp": {"sec": 1, "nsec": k}} for k in range(10)]
    path = _log(tmp_path / "missing.mcap", [("/camera/marker", "spa.MarkerPosition", messages)])
    _one_line_error(path, r"/camera/marker: spa.MarkerPosition fields do not match: missing \['position_m.x', ")


def test_a_chamber_array_of_two_values_is_a_log_error(tmp_path):
    messages = [_pressure(k, chamber=(2e5, 2e5)) for k in range(10)]
    path = _log(tmp_path / "two.mcap", [("/bench/pressure", "spa.Pressure", messages)])
    _one_line_error(path, r"/bench/pressure: field 'chamber_pa' has shape \(10, 2\)")


@pytest.mark.parametrize("topic, schema_name", [("/visual/actuator", "foxglove.SceneUpdate"),
                                                 ("/visual/estimate/ekf", "foxglove.SceneUpdate"),
                                                 ("/tf", "foxglove.FrameTransform")])
def test_a_visual_channel_without_messages_reads_and_writes_back(tmp_path, topic, schema_name):
    path = _log(tmp_path / "empty.mcap", [("/camera/marker", "spa.MarkerPosition", [_marker(k) for k in range(10)]),
                                           (topic, schema_name, [])])
    log = io.read_log(path)
    assert log.damage is None and len(log.channels[topic]) == 0
    assert io.summarize(log)["channels"][topic]["count"] == 0
    again = tmp_path / "again.mcap"
    io.write_log(again, [io.Channel(t, log.schemas[t], s) for t, s in log.channels.items()])
    assert len(io.read_log(again).channels[topic]) == 0


def test_a_topic_with_another_schema_is_a_log_error(tmp_path):
    path = _log(tmp_path / "mismatch.mcap", [("/imu/gyro", "spa.Pressure", [_pressure(k) for k in range(10)])])
    _one_line_error(path, r"channel /imu/gyro has schema 'spa.Pressure'; spa expects spa.ImuGyro$")


@pytest.mark.parametrize("sec", [10**12, -5])
def test_timestamps_far_out_are_returned_as_they_are(tmp_path, sec):
    """The reader returns what the log says; rejecting such times is the estimator's check
    (estimation/factors/graph.py: sample times must be finite and within the log's span)."""
    messages = [{**_marker(k), "timestamp": {"sec": sec, "nsec": k}} for k in range(10)]
    path = _log(tmp_path / "far.mcap", [("/camera/marker", "spa.MarkerPosition", messages)])
    marker = io.read_log(path).channels["/camera/marker"]
    assert np.array_equal(marker.sample_time_s, sec + np.arange(10) / 1e9)
