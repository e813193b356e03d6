"""Salvage keeps every intact chunk and every message that reads, and its counts are those of what
it returns (issue 9): a bad message, a garbage body, a corrupt chunk, a corrupt record length or
opcode, a damaged attachment, each in the middle of a log of many chunks."""

from __future__ import annotations

import struct

import numpy as np

from spa import io

from .conftest import salvaged_count


def _by_topic(log) -> dict[str, int]:
    return {topic: len(s) for topic, s in log.channels.items()}


def _written(damaged) -> dict[str, int]:
    return {c.topic: len(c.series) for c in damaged.channels}


def test_the_source_log_has_many_chunks_and_reads_whole(damaged_logs):
    assert len(damaged_logs.chunks()) >= 20
    assert io.read_log(damaged_logs.source).damage is None


def test_a_nan_token_skips_that_message_only(damaged_logs):
    def nan_in_one(topic, k, data):
        return data.replace(b'"supply_pa":', b'"supply_pa":NaN,"x":', 1) if (topic, k) == ("/bench/pressure", 1000) \
            else data

    log = io.read_log(damaged_logs.rewrite(nan_in_one))
    assert "1 messages on /bench/pressure skipped (JSONDecodeError" in log.damage
    assert salvaged_count(log) == damaged_logs.total - 1
    written = _written(damaged_logs)
    assert _by_topic(log) == {**written, "/bench/pressure": written["/bench/pressure"] - 1}


def test_a_garbage_body_skips_that_message_only(damaged_logs):
    log = io.read_log(damaged_logs.rewrite(
        lambda topic, k, data: b"\x00\xffgarbage" if (topic, k) == ("/imu/gyro", 250) else data))
    assert "1 messages on /imu/gyro skipped (JSONDecodeError" in log.damage
    assert salvaged_count(log) == damaged_logs.total - 1


def test_a_message_that_does_not_fit_its_channel_is_skipped(damaged_logs):
    def short(topic, k, data):
        return data.replace(b'"chamber_pa":[', b'"chamber_pa":[1.0,', 1) if (topic, k) == ("/bench/pressure", 700) \
            else data

    log = io.read_log(damaged_logs.rewrite(short))
    assert "1 messages on /bench/pressure skipped" in log.damage and salvaged_count(log) == damaged_logs.total - 1


def test_a_corrupt_chunk_in_the_middle_loses_that_chunk_only(damaged_logs):
    chunks = damaged_logs.chunks()
    at, count = chunks[len(chunks) // 2]

    def scramble(data):
        data[at + 200:at + 260] = bytes(60)
        return data

    log = io.read_log(damaged_logs.edit_bytes(scramble))
    assert log.damage.startswith(f"chunk at byte {at} of ") and "skipped" in log.damage
    assert salvaged_count(log) == damaged_logs.total - count
    assert log.attachments and log.metadata


def test_a_corrupt_chunk_length_resumes_at_the_next_intact_chunk(damaged_logs):
    chunks = damaged_logs.chunks()
    (at, count), (after, _) = chunks[len(chunks) // 2], chunks[len(chunks) // 2 + 1]

    def huge_length(data):
        data[at + 1:at + 9] = struct.pack("<Q", 2**40)
        return data

    log = io.read_log(damaged_logs.edit_bytes(huge_length))
    assert log.damage.startswith(f"log truncated at byte {at} of ")
    assert f"resumed at the intact chunk at byte {after}" in log.damage
    assert salvaged_count(log) == damaged_logs.total - count


def test_a_flipped_opcode_resumes_at_the_next_intact_chunk(damaged_logs):
    chunks = damaged_logs.chunks()
    at, count = chunks[3]

    def flip(data):
        data[at] = 0x50  # an opcode the spec reserves
        return data

    log = io.read_log(damaged_logs.edit_bytes(flip))
    assert log.damage.startswith(f"log corrupt at byte {at} of ") and "not a record" in log.damage
    assert salvaged_count(log) == damaged_logs.total - count


def test_a_damaged_attachment_is_dropped_and_every_message_kept(damaged_logs):
    data = damaged_logs.source.read_bytes()
    at = data.index(b"supply_pa = 400000.0")

    def flip_bit(d):
        d[at + 3] ^= 0x01
        return d

    log = io.read_log(damaged_logs.edit_bytes(flip_bit))
    assert "attachment 'params.toml' at byte" in log.damage and "dropped (CRC mismatch)" in log.damage
    assert set(log.attachments) == {"scenario.toml"}
    assert salvaged_count(log) == damaged_logs.total
    assert _by_topic(log) == _written(damaged_logs)


def test_a_cut_log_keeps_the_chunks_before_the_cut(damaged_logs):
    chunks = damaged_logs.chunks()
    at = chunks[5][0]
    log = io.read_log(damaged_logs.edit_bytes(lambda d: d[:at + 100]))
    assert log.damage.startswith(f"log truncated at byte {at} of {at + 100}")
    assert salvaged_count(log) == sum(count for _, count in chunks[:5])


def test_salvaged_messages_are_the_written_ones(damaged_logs):
    chunks = damaged_logs.chunks()
    at, _ = chunks[7]

    def scramble(data):
        data[at + 100:at + 140] = bytes(40)
        return data

    log = io.read_log(damaged_logs.edit_bytes(scramble))
    written = {c.topic: c.series for c in damaged_logs.channels}
    for topic, series in log.channels.items():
        sent = np.rint(written[topic].arrival_time_s * 1e9)
        got = np.rint(series.arrival_time_s * 1e9)
        assert np.isin(got, sent).all() and np.all(np.diff(got) >= 0), topic
