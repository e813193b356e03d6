"""spa.io: exact round trips, standard MCAP (read back with the mcap package), the embedded
schemas, salvage of damaged logs, and one-line errors for files that are not logs."""

from __future__ import annotations

import json
import os
import struct

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from models.series import Series
from spa import io
from spa.io import codec, writer
from spa.io.codec import as_written, written

ATTACHMENTS = {"params.toml": b"[gas]\nsupply_pa = 400000.0\n", "scenario.toml": b'name = "test"\n'}  # as in conftest


def _ns(t):
    return np.rint(np.asarray(t) * 1e9).astype(np.int64)


def _assert_series_equal(got: Series, want: Series) -> None:
    """``got`` is ``want`` as written: each field at the precision the log holds it with (codec.as_written)."""
    want = as_written(want)
    assert np.array_equal(_ns(got.sample_time_s), _ns(want.sample_time_s))
    assert np.array_equal(_ns(got.arrival_time_s), _ns(want.arrival_time_s))
    assert set(got.fields) == set(want.fields)
    for name, values in want.fields.items():
        assert got.fields[name].shape == values.shape, name
        assert np.array_equal(got.fields[name], values, equal_nan=values.dtype.kind == "f"), name


def _original(channels) -> dict[str, Series]:
    return {c.topic: c.series for c in channels}


def _total(channels) -> int:
    return sum(len(c.series) for c in channels)


def _chunk_offsets(path) -> list[int]:
    with open(path, "rb") as fh:
        return sorted(c.chunk_start_offset for c in make_reader(fh).get_summary().chunk_indexes)


def _damaged_copy(tmp_path, source, edit) -> str:
    data = bytearray(open(source, "rb").read())
    data = edit(data)
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    return str(path)


def _assert_prefix(log: io.LogData, channels) -> int:
    """Every salvaged channel is the first part of what was written; returns the salvaged count."""
    salvaged = 0
    for c in channels:
        got = log.channels.get(c.topic)
        n = 0 if got is None else len(got)
        if n:
            _assert_series_equal(got, c.series.select(np.arange(n)))
        salvaged += n
    return salvaged


# --- round trip ----------------------------------------------------------------------------------


def test_round_trip_is_exact_for_every_channel_kind(synthetic_log):
    path, channels = synthetic_log
    log = io.read_log(path)
    assert log.damage is None
    assert log.file_size_bytes == os.path.getsize(path)
    assert list(log.channels) == [c.topic for c in channels]
    for c in channels:
        assert log.schemas[c.topic] == c.schema_name
        _assert_series_equal(log.channels[c.topic], c.series)
    assert log.metadata == {"spa": {"created_by": "tests", "seed": "0"}, "extra": {"note": "ünïcode ok"}}
    assert log.attachments == ATTACHMENTS


def test_nan_is_written_as_null_and_read_back_as_nan(synthetic_log):
    path, channels = synthetic_log
    pressure = _original(channels)["/bench/pressure"]
    with open(path, "rb") as fh:
        messages = [m for _, _, m in make_reader(fh).iter_messages(topics=["/bench/pressure"])]
    nan_row = int(np.flatnonzero(np.isnan(pressure.fields["chamber_pa"]).any(axis=1))[0])
    assert json.loads(messages[nan_row].data)["chamber_pa"][1] is None
    assert np.isnan(io.read_log(path).channels["/bench/pressure"].fields["chamber_pa"][nan_row, 1])


def test_the_mcap_package_reads_the_log_with_crcs_and_indexes(synthetic_log):
    path, channels = synthetic_log
    original = _original(channels)
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary.statistics.message_count == _total(channels)
        assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert all(c.message_index_offsets for c in summary.chunk_indexes)
        assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} == {
            c.topic: c.schema_name for c in channels}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert sorted(a.name for a in reader.iter_attachments()) == sorted(ATTACHMENTS)
        assert sorted(m.name for m in reader.iter_metadata()) == ["extra", "spa"]
        log_times, seen = [], {c.topic: 0 for c in channels}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            series, i = original[channel.topic], seen[channel.topic]
            stamp = json.loads(message.data)
            stamp = stamp["entities"][0]["timestamp"] if "entities" in stamp else stamp["timestamp"]
            assert stamp["sec"] * 10**9 + stamp["nsec"] == _ns(series.sample_time_s[i]) == message.publish_time
            assert message.log_time == _ns(series.arrival_time_s[i])
            seen[channel.topic] += 1
            log_times.append(message.log_time)
    assert seen == {c.topic: len(c.series) for c in channels}
    assert np.all(np.diff(log_times) >= 0), "one stream, merged by arrival time"


def _validate(value, schema: dict, where: str = "$") -> None:
    """The subset of JSON Schema our schemas use: type, properties, required, items, bounds, oneOf."""
    if "oneOf" in schema:
        assert value in [option["const"] for option in schema["oneOf"]], where
        return
    types = schema["type"] if isinstance(schema["type"], list) else [schema["type"]]
    python = {"object": dict, "array": list, "string": str, "boolean": bool, "integer": int, "number": (int, float),
              "null": type(None)}
    assert any(isinstance(value, python[t]) and (t == "boolean" or not isinstance(value, bool)) for t in types), \
        f"{where}: {value!r} is not {types}"
    if isinstance(value, dict):
        assert set(schema.get("required", [])) <= set(value), f"{where}: missing {schema['required']}"
        for key, item in value.items():
            sub = schema.get("properties", {}).get(key, schema.get("additionalProperties"))
            assert sub, f"{where}.{key} is not in the schema"
            _validate(item, sub, f"{where}.{key}")
    elif isinstance(value, list):
        assert schema.get("minItems", 0) <= len(value) <= schema.get("maxItems", len(value)), where
        for i, item in enumerate(value):
            _validate(item, schema["items"], f"{where}[{i}]")
    elif isinstance(value, (int, float)) and not isinstance(value, bool):
        assert schema.get("minimum", value) <= value <= schema.get("maximum", value), where


def test_every_message_conforms_to_its_embedded_schema(synthetic_log):
    path, _ = synthetic_log
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            assert json.loads(schema.data) == io.SCHEMAS[schema.name]
            _validate(json.loads(message.data), io.SCHEMAS[schema.name], channel.topic)


def test_foxglove_schemas_are_the_official_ones():
    scene, tf = io.SCHEMAS["foxglove.SceneUpdate"], io.SCHEMAS["foxglove.FrameTransform"]
    assert scene["title"] == "foxglove.SceneUpdate" and scene["required"] == ["deletions", "entities"]
    entity = scene["properties"]["entities"]["items"]
    assert entity["title"] == "foxglove.SceneEntity"
    assert entity["required"] == ["timestamp", "frame_id", "id", "lifetime", "frame_locked", "metadata", "arrows",
                                  "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models"]
    line = entity["properties"]["lines"]["items"]
    assert line["required"] == ["type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"]
    assert [o["title"] for o in line["properties"]["type"]["oneOf"]] == ["LINE_STRIP", "LINE_LOOP", "LINE_LIST"]
    assert entity["properties"]["spheres"]["items"]["required"] == ["pose", "size", "color"]
    assert entity["properties"]["timestamp"]["properties"]["nsec"] == {"type": "integer", "minimum": 0,
                                                                       "maximum": 999999999}
    assert tf["required"] == ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"]
    assert tf["properties"]["rotation"]["title"] == "foxglove.Quaternion"
    assert tf["properties"]["rotation"]["required"] == ["x", "y", "z", "w"]


def test_schema_for_topic():
    assert io.schema_for_topic("/bench/pressure") == "spa.Pressure"
    assert io.schema_for_topic("/estimate/fixed_lag/state") == "spa.ChamberEstimate"
    assert io.schema_for_topic("/visual/estimate/batch") == "foxglove.SceneUpdate"
    assert io.schema_for_topic("/estimate/a/b/state") is None
    assert io.schema_for_topic("/my/topic") is None


def test_channels_are_merged_by_arrival_time_and_read_back_in_that_order(tmp_path):
    sample = np.array([0.0, 0.1, 0.2, 0.3])
    arrival = np.array([0.5, 0.15, 0.25, 0.15])  # not in arrival order
    gyro = Series(sample, arrival, {f"angular_velocity_rad_s.{a}": sample + i for i, a in enumerate("xyz")})
    path = tmp_path / "order.mcap"
    io.write_log(path, [io.Channel("/imu/gyro", "spa.ImuGyro", gyro)])
    got = io.read_log(path).channels["/imu/gyro"]
    order = np.argsort(arrival, kind="stable")
    _assert_series_equal(got, gyro.select(order))


def test_topic_selection(synthetic_log):
    path, channels = synthetic_log
    log = io.read_log(path, topics=["/imu/gyro", "/tf", "/nope"])
    assert sorted(log.channels) == ["/imu/gyro", "/tf"]
    _assert_series_equal(log.channels["/tf"], _original(channels)["/tf"])
    assert sorted(io.read_log(path, topic_prefix="/visual/").channels) == ["/visual/actuator",
                                                                             "/visual/estimate/fixed_lag"]
    assert list(io.read_log(path, topics=["/imu/gyro"], topic_prefix="/visual/").channels) == []


def test_empty_channel_keeps_its_fields(tmp_path):
    empty = Series(np.zeros(0), np.zeros(0), {"chamber_pa": np.zeros((0, 3)), "supply_pa": np.zeros(0),
                                              "atmosphere_pa": np.zeros(0)})
    path = tmp_path / "empty.mcap"
    io.write_log(path, [io.Channel("/bench/pressure", "spa.Pressure", empty)])
    log = io.read_log(path)
    assert log.damage is None
    _assert_series_equal(log.channels["/bench/pressure"], empty)


def test_progress_reports_every_message(tmp_path, make_synthetic_channels):
    channels = make_synthetic_channels(duration_s=3.0)
    done = []
    io.write_log(tmp_path / "p.mcap", channels, progress=done.append)
    assert len(done) > 1 and sum(done) == _total(channels)


def _other_writer_log(path, rows: list[bytes], chunking: bool = True, compression=None) -> None:
    """A /camera/marker log of these messages, written by the mcap package's Writer."""
    from mcap.writer import CompressionType, Writer

    with open(path, "wb") as fh:
        writer = Writer(fh, use_chunking=chunking, chunk_size=200, compression=compression or CompressionType.ZSTD)
        writer.start()
        schema = writer.register_schema("spa.MarkerPosition", "jsonschema", b"{}")
        channel = writer.register_channel("/camera/marker", "json", schema)
        for k, row in enumerate(rows):
            writer.add_message(channel, log_time=2 * 10**9 + k, data=row, publish_time=0)
        writer.finish()


@pytest.mark.parametrize("chunking, compression", [(True, "ZSTD"), (True, "NONE"), (False, "NONE")])
def test_logs_from_the_mcap_writer_are_read_chunked_or_not(tmp_path, chunking, compression):
    """Schema and channel records inside chunks, and messages outside chunks, as other writers do."""
    from mcap.writer import CompressionType

    rows = [{"timestamp": {"sec": 1, "nsec": k}, "position_m": {"x": 0.1 * k, "y": None, "z": -1.0}} for k in range(5)]
    path = tmp_path / "other.mcap"
    _other_writer_log(path, [json.dumps(row).encode() for row in rows], chunking, CompressionType[compression])
    log = io.read_log(path)
    assert log.damage is None
    marker = log.channels["/camera/marker"]
    assert np.array_equal(_ns(marker.sample_time_s), 10**9 + np.arange(5))
    assert np.array_equal(_ns(marker.arrival_time_s), 2 * 10**9 + np.arange(5))
    assert np.allclose(marker.fields["position_m.x"], 0.1 * np.arange(5))
    assert np.isnan(marker.fields["position_m.y"]).all()


def test_lz4_chunks_are_a_log_error(tmp_path):
    from mcap.writer import CompressionType

    path = tmp_path / "lz4.mcap"
    _other_writer_log(path, [b'{"timestamp": {"sec": 1, "nsec": 0}, "position_m": {"x": 1, "y": 2, "z": 3}}'],
                      compression=CompressionType.LZ4)
    with pytest.raises(io.LogError, match="chunk compression 'lz4' is not supported"):
        io.read_log(path)


@pytest.mark.parametrize("shift", [0, 9])  # 9: the first message has a boolean where a number goes
def test_messages_in_any_json_form_read_as_json_says(tmp_path, shift):
    """Numbers the fast parser declines (subnormal, 21 digits, 1e23), other spellings, whitespace,
    key order and booleans change from message to message: every value is what JSON says."""
    numbers = ["5e-324", "123456789012345678901", "1e23", "1E+5", "-0.0", "2.5e-7", "17", "0.1", "null", "true",
               "false", "1.7976931348623157e308", "2.2250738585072014e-308", "100e-2"]
    rows = []
    for k in range(2 * len(numbers)):
        x, y, z = (numbers[(k + shift + i) % len(numbers)] for i in (0, 3, 7))
        stamp = f'"timestamp":{{"sec":1,"nsec":{k}}}'
        position = (f'"position_m":{{"x":{x},"y":{y},"z":{z}}}' if k % 3
                    else f'"position_m": {{"z": {z}, "x": {x}, "y": {y}}}')
        rows.append(("{" + (f"{stamp},{position}" if k % 2 else f"{position}, {stamp}") + "}").encode())
    path = tmp_path / "forms.mcap"
    _other_writer_log(path, rows)
    marker = io.read_log(path).channels["/camera/marker"]
    want = np.array([[float(np.nan if v is None else v) for v in (p["x"], p["y"], p["z"])]
                     for p in (json.loads(r)["position_m"] for r in rows)])
    got = marker.vector("position_m")
    assert np.array_equal(got.view(np.uint64), want.view(np.uint64)), "bit for bit, NaN and -0.0 too"
    assert np.array_equal(_ns(marker.sample_time_s), 10**9 + np.arange(len(rows)))


def test_booleans_read_as_numbers(tmp_path):
    """JSON booleans where numbers go read as 1 and 0 (as decoding them does), also in every message."""
    rows = [b'{"timestamp":{"sec":0,"nsec":%d},"position_m":{"x":true,"y":%d.5,"z":false}}' % (k, k) for k in range(9)]
    path = tmp_path / "booleans.mcap"
    _other_writer_log(path, rows)
    position = io.read_log(path).channels["/camera/marker"].vector("position_m")
    assert np.array_equal(position, np.column_stack([np.ones(9), np.arange(9) + 0.5, np.zeros(9)]))


def test_a_message_that_is_not_an_object_is_a_log_error(tmp_path):
    path = tmp_path / "list.mcap"
    _other_writer_log(path, [b"[1, 2, 3]"])
    with pytest.raises(io.LogError, match="/camera/marker: messages do not fit the spa.MarkerPosition layout"):
        io.read_log(path)


def test_params_attachment(tmp_path, synthetic_log):
    path, _ = synthetic_log
    log = io.read_log(path)
    assert log.params().gas.supply_pa == 400000.0
    with pytest.raises(io.LogError, match="no attachment 'truth_params.toml'"):
        log.params("truth_params.toml")


def test_summarize(synthetic_log):
    path, channels = synthetic_log
    summary = io.summarize(io.read_log(path))
    json.dumps(summary)  # JSON-ready
    assert summary["message_count"] == _total(channels)
    assert summary["attachments"] == {name: len(data) for name, data in ATTACHMENTS.items()}
    pressure = summary["channels"]["/bench/pressure"]
    assert pressure["schema"] == "spa.Pressure" and pressure["count"] == 2000
    assert pressure["rate_hz"] == pytest.approx(1000.0)
    assert pressure["first_sample_time_s"] == 0.0 and pressure["last_sample_time_s"] == pytest.approx(1.999)
    assert pressure["nan_samples"] == 1 and pressure["non_monotonic"] == 0 and pressure["duplicated"] == 0
    assert pressure["latency_median_s"] == pytest.approx(0.001) == pressure["latency_max_s"]
    assert summary["channels"]["/imu/orientation"]["non_monotonic"] > 0  # latency jitter > period
    assert summary["channels"]["/camera/marker"]["largest_gap_s"] == pytest.approx(0.22, abs=1e-9)  # dropout 0.5-0.7 s


def test_summarize_counts_duplicated_sample_times(tmp_path):
    t = np.array([0.0, 0.1, 0.1, 0.2])
    gyro = Series(t, t + 0.01, {f"angular_velocity_rad_s.{a}": np.zeros(4) for a in "xyz"})
    path = tmp_path / "dup.mcap"
    io.write_log(path, [io.Channel("/imu/gyro", "spa.ImuGyro", gyro)])
    c = io.summarize(io.read_log(path))["channels"]["/imu/gyro"]
    assert c["duplicated"] == 1 and c["non_monotonic"] == 0 and c["largest_gap_s"] == pytest.approx(0.1)


# --- the fast paths: exact numbers, templates, threads ------------------------------------------


def _parse(token: bytes) -> tuple[bool, float]:
    """Whether the message parser takes ``token`` as the one number of a message ``[token]``, and its value."""
    message = b"[" + token + b"]"
    values = np.empty((1, 1))
    fits = codec.parse_messages(np.frombuffer(message, np.uint8), np.array([0], np.uint64),
                                np.array([len(message)], np.uint64), np.frombuffer(b"[]", np.uint8),
                                np.array([0, 1, 2], np.uint64), values)
    return fits, values[0, 0]


def test_the_number_parser_is_exact_where_it_does_not_decline():
    rng = np.random.default_rng(3)
    doubles = rng.integers(0, 2**64, 20000, dtype=np.uint64).view(np.float64)  # every exponent, both signs
    doubles = np.concatenate([doubles[np.isfinite(doubles)], rng.normal(size=4000) * 1e5, rng.random(4000) * 1e-9,
                              rng.integers(0, 10**9, 2000).astype(float)])
    tokens = [orjson.dumps(v) for v in doubles.tolist()] + [repr(v).encode() for v in doubles[::4].tolist()] + [
        b"%.16e" % v for v in doubles[::4].tolist()]
    fits = 0
    for token in tokens:
        ok, value = _parse(token)
        if ok:
            assert np.float64(value).view(np.uint64) == np.float64(float(token)).view(np.uint64), token
        fits += ok
    assert fits > 0.99 * len(tokens)


@pytest.mark.parametrize("token, value", [
    (b"0", 0.0), (b"-0.0", -0.0), (b"17", 17.0), (b"1E+5", 1e5), (b"100e-2", 1.0), (b"0.000000000000000000001", 1e-21),
    (b"9007199254740991", 2.0**53 - 1), (b"1.7976931348623157e308", 1.7976931348623157e308),
    (b"2.2250738585072014e-308", 2.2250738585072014e-308), (b"-1.2596860498834577e-9", -1.2596860498834577e-9)])
def test_number_forms(token, value):
    ok, got = _parse(token)
    assert ok and np.float64(got).view(np.uint64) == np.float64(value).view(np.uint64)


@pytest.mark.parametrize("token", [b"01", b"1.", b".5", b"-", b"+1", b"1e", b"1e+", b"nul", b"0x10", b"true",
                                   b"123456789012345678901", b"5e-324", b"1e400", b"9007199254740993"])
def test_numbers_the_parser_declines(token):
    """Not JSON, too many digits, subnormal, out of range, a tie between two floats: orjson decodes those."""
    assert not _parse(token)[0]


def test_null_is_nan():
    ok, value = _parse(b"null")
    assert ok and np.isnan(value)


def test_every_float_round_trips_bit_for_bit(tmp_path):
    rng = np.random.default_rng(4)
    doubles = rng.integers(0, 2**64, (3000, 3), dtype=np.uint64).view(np.float64)
    doubles[~np.isfinite(doubles)] = np.nan
    doubles[0] = [5e-324, -0.0, 2.0**53 + 2]
    t = np.arange(len(doubles)) * 1e-3
    # A field written at full precision (the set points, of either unit), and one rounded (a pressure: 0.01 Pa).
    reference = Series(t, t, {"kind": np.full(t.size, "pressure"), "reference": doubles, "reference_rate": doubles,
                              "clipped": np.zeros((t.size, 3)), "pressure_ref_pa": doubles}
                       | {f"marker_position_m.{a}": t.copy() for a in "xyz"})
    path = tmp_path / "floats.mcap"
    io.write_log(path, [io.Channel("/control/reference", "spa.ControlReference", reference)])
    got = io.read_log(path).channels["/control/reference"]
    nan = np.isnan(doubles)
    for name, want in (("reference", doubles), ("pressure_ref_pa", written("pressure_ref_pa", doubles))):
        assert np.array_equal(np.isnan(got.fields[name]), nan)
        assert np.array_equal(got.fields[name][~nan].view(np.uint64), want[~nan].view(np.uint64)), name
    assert np.array_equal(written("pressure_ref_pa", np.array([5e-324, 0.125, 1e300, 101325.0049])),
                          [0.0, 0.12, 1e300, 101325.0])


def test_strings_with_json_escapes_round_trip(tmp_path):
    t = np.arange(3) * 0.02
    parent, child = 'a,"b\\c]', "ünï\tcode\u0001"
    tf = io.frame_transforms(t, np.ones((3, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)), parent, child)
    path = tmp_path / "strings.mcap"
    io.write_log(path, [io.Channel("/tf", "foxglove.FrameTransform", tf)])
    got = io.read_log(path).channels["/tf"]
    assert got.fields["parent_frame_id"].tolist() == [parent] * 3
    assert got.fields["child_frame_id"].tolist() == [child] * 3


def test_many_windows_and_chunks_write_the_same_log_every_time(tmp_path, monkeypatch, make_synthetic_channels):
    """Messages made a few at a time into small chunks, compressed and read by threads: the same
    bytes on every write, exact on reading, ordinary MCAP."""
    monkeypatch.setattr(writer, "WINDOW_RECORDS", 97)
    monkeypatch.setattr(writer, "CHUNK_BYTES", 4096)
    channels = make_synthetic_channels(duration_s=0.5)
    first, second = tmp_path / "first.mcap", tmp_path / "second.mcap"
    io.write_log(first, channels)
    io.write_log(second, channels)
    assert first.read_bytes() == second.read_bytes()
    log = io.read_log(first)
    assert log.damage is None
    for c in channels:
        _assert_series_equal(log.channels[c.topic], c.series)
    with open(first, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        assert len(reader.get_summary().chunk_indexes) > 50
        assert sum(1 for _ in reader.iter_messages()) == _total(channels)


# --- what write_log refuses ----------------------------------------------------------------------


def _pressure(n=3, **changes) -> Series:
    fields = {"chamber_pa": np.full((n, 3), 2e5), "supply_pa": np.full(n, 4e5), "atmosphere_pa": np.full(n, 1e5)}
    fields.update(changes)
    return Series(np.arange(n) * 1e-3, np.arange(n) * 1e-3, {k: v for k, v in fields.items() if v is not None})


@pytest.mark.parametrize("channel, message", [
    (io.Channel("/bench/pressure", "spa.Pressure", _pressure(extra=np.zeros(3))), "unknown \\['extra'\\]"),
    (io.Channel("/bench/pressure", "spa.Pressure", _pressure(supply_pa=None)), "missing \\['supply_pa'\\]"),
    (io.Channel("/bench/pressure", "spa.Pressure", _pressure(chamber_pa=np.zeros((3, 2)))), "shape"),
    (io.Channel("/bench/pressure", "spa.Pressure", _pressure(supply_pa=np.array([1.0, np.inf, 2.0]))), "inf"),
    (io.Channel("/bench/pressure", "spa.ImuGyro", _pressure()), "schema must be spa.Pressure"),
    (io.Channel("/other", "spa.Nothing", _pressure()), "unknown schema"),
])
def test_write_log_rejects_fields_that_do_not_match_the_schema(tmp_path, channel, message):
    path = tmp_path / "bad.mcap"
    with pytest.raises(ValueError, match=message):
        io.write_log(path, [channel])
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("t_s", [-1.0, 1e12, np.nan])
def test_write_log_rejects_times_the_format_cannot_hold(tmp_path, t_s):
    bad = _pressure()
    bad.sample_time_s[0] = t_s
    with pytest.raises(io.LogError, match=r"sample_time_s: 1 times outside \[0, 9.223e\+09\) s"):
        io.write_log(tmp_path / "bad.mcap", [io.Channel("/bench/pressure", "spa.Pressure", bad)])
    assert list(tmp_path.iterdir()) == []


def test_unwritable_path_is_a_log_error_and_leaves_nothing(tmp_path):
    (tmp_path / "file").write_text("not a directory")
    channel = io.Channel("/bench/pressure", "spa.Pressure", _pressure())
    with pytest.raises(io.LogError, match=r"^cannot write .*file/run.mcap: not a directory$"):
        io.write_log(tmp_path / "file" / "run.mcap", [channel])
    (tmp_path / "dir.mcap").mkdir()
    with pytest.raises(io.LogError, match="cannot write .*dir.mcap: is a directory"):
        io.write_log(tmp_path / "dir.mcap", [channel])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir.mcap", "file"]


def test_write_creates_missing_directories(tmp_path):
    path = tmp_path / "a" / "b" / "run.mcap"
    io.write_log(path, [io.Channel("/bench/pressure", "spa.Pressure", _pressure())])
    assert io.read_log(path).damage is None and sorted(os.listdir(path.parent)) == ["run.mcap"]


# --- files that are not (whole) logs -------------------------------------------------------------


def test_not_a_log_is_a_clear_log_error(tmp_path):
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "text.mcap").write_text("hello, this is not MCAP\n")
    (tmp_path / "short.mcap").write_bytes(b"\x89MCA")
    for name, message in [("missing.mcap", "no such file"), ("empty.mcap", "empty file, not an MCAP log"),
                          ("text.mcap", "not an MCAP file"), ("short.mcap", "truncated to 4 bytes"),
                          (".", "is a directory")]:
        with pytest.raises(io.LogError, match=message) as info:
            io.read_log(tmp_path / name)
        assert "\n" not in str(info.value) and str(tmp_path) in str(info.value)


def _messages_in_chunk(path, k: int) -> int:
    with open(path, "rb") as fh:
        chunk = [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)][k]
    return sum(isinstance(r, Message) for r in breakup_chunk(chunk))


def test_truncated_log_is_salvaged_up_to_the_cut(tmp_path, synthetic_log):
    source, channels = synthetic_log
    second = _chunk_offsets(source)[1]
    cut = second + 1000  # inside the second chunk
    log = io.read_log(_damaged_copy(tmp_path, source, lambda d: d[:cut]))
    salvaged = _assert_prefix(log, channels)
    assert salvaged == _messages_in_chunk(source, 0)
    assert log.damage.startswith(f"log truncated at byte {second} of {cut}")
    last = max(s.arrival_time_s.max() for s in log.channels.values() if len(s))
    assert log.damage.endswith(f"salvaged {salvaged} messages up to t={last:.3f} s")
    assert log.attachments == ATTACHMENTS and log.metadata  # written before the messages


def test_cut_in_the_summary_keeps_every_message(tmp_path, synthetic_log):
    source, channels = synthetic_log
    log = io.read_log(_damaged_copy(tmp_path, source, lambda d: d[:-20]))
    assert log.damage.startswith("log damaged after the data section (summary or footer missing or truncated)")
    assert f"salvaged {_total(channels)} messages" in log.damage
    assert _assert_prefix(log, channels) == _total(channels)


def test_corrupt_chunk_data_skips_that_chunk_only(tmp_path, synthetic_log):
    source, channels = synthetic_log
    second = _chunk_offsets(source)[1]

    def scramble(data):
        data[second + 200:second + 260] = bytes(60)
        return data

    log = io.read_log(_damaged_copy(tmp_path, source, scramble))
    assert log.damage.startswith(f"chunk at byte {second} of {os.path.getsize(source)} skipped (")
    salvaged = sum(len(s) for s in log.channels.values())
    assert salvaged == _total(channels) - _messages_in_chunk(source, 1)
    assert f"salvaged {salvaged} messages" in log.damage


def test_bad_chunk_crc_is_damage(tmp_path, synthetic_log):
    source, channels = synthetic_log
    second = _chunk_offsets(source)[1]

    def flip_crc(data):
        crc_at = second + 9 + 24  # opcode, length, start time, end time, uncompressed size
        data[crc_at:crc_at + 4] = struct.pack("<I", struct.unpack_from("<I", data, crc_at)[0] ^ 1)
        return data

    log = io.read_log(_damaged_copy(tmp_path, source, flip_crc))
    assert f"chunk at byte {second} of {os.path.getsize(source)} skipped (chunk CRC mismatch)" in log.damage
    assert sum(len(s) for s in log.channels.values()) == _total(channels) - _messages_in_chunk(source, 1)


def test_a_wrong_message_index_is_only_a_hint(tmp_path, synthetic_log):
    """A corrupt message index does not change what is read; the data section CRC reports it."""
    source, channels = synthetic_log
    with open(source, "rb") as fh:
        chunk = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)[0]
    index_at = min(chunk.message_index_offsets.values())

    def shift_offset(data):
        entry = index_at + 15 + 8  # first entry's offset
        data[entry:entry + 8] = struct.pack("<Q", struct.unpack_from("<Q", data, entry)[0] + 3)
        return data

    log = io.read_log(_damaged_copy(tmp_path, source, shift_offset))
    assert log.damage.startswith("data section CRC mismatch")
    assert _assert_prefix(log, channels) == _total(channels)


def test_flipped_record_opcode_is_damage_not_a_silent_skip(tmp_path, synthetic_log):
    source, channels = synthetic_log
    second = _chunk_offsets(source)[1]

    def flip(data):
        data[second] = 0x50  # an opcode the spec reserves
        return data

    log = io.read_log(_damaged_copy(tmp_path, source, flip))
    assert log.damage.startswith(f"log corrupt at byte {second}") and "not a record" in log.damage


def test_builders_check_shapes():
    with pytest.raises(ValueError, match="arc_points_m has shape"):
        io.arc_scene_update(np.zeros(2), np.zeros((2, 5)), "a", "base", (1, 1, 1, 1))
    tf = io.frame_transforms([0.0], [[1.0, 2.0, 3.0]], [[0, 0, 0, 1]], "base", "tip")
    assert tf.fields["parent_frame_id"].tolist() == ["base"] and tf.vector("translation").tolist() == [[1, 2, 3]]


def test_provenance_names_the_versions():
    record = io.provenance("tests", seed=3)["spa"]
    assert record["created_by"] == "tests" and record["seed"] == "3"
    assert {"spa_version", "python", "numpy", "gtsam", "mcap"} <= set(record)
    assert all(isinstance(v, str) for v in record.values())


def test_the_foxglove_schema_texts_are_the_vendored_official_files(synthetic_log):
    from importlib import resources

    folder = resources.files("spa.io.schemas").joinpath("foxglove")
    assert "MIT License" in folder.joinpath("LICENSE").read_text()
    path, _ = synthetic_log
    with open(path, "rb") as fh:
        schemas = {s.name: s.data for s in make_reader(fh).get_summary().schemas.values()}
    for name, file in (("foxglove.SceneUpdate", "SceneUpdate.json"),
                       ("foxglove.FrameTransform", "FrameTransform.json")):
        assert schemas[name] == folder.joinpath(file).read_bytes()


def test_messages_validate_against_their_schemas_by_jsonschema(synthetic_log):
    jsonschema = pytest.importorskip("jsonschema")
    path, _ = synthetic_log
    validators, checked = {}, {}
    with open(path, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            if checked.get(channel.topic, 0) >= 40:
                continue
            if schema.name not in validators:
                text = json.loads(schema.data)
                validators[schema.name] = jsonschema.validators.validator_for(text)(text)
            validators[schema.name].validate(json.loads(message.data))
            checked[channel.topic] = checked.get(channel.topic, 0) + 1
    assert set(checked) == {c for c in io.read_log(path).channels} and min(checked.values()) == 40
