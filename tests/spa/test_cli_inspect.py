"""`spa inspect` as a user runs it (a subprocess): the summary, and one line on stderr for bad input."""

from __future__ import annotations

import json

import pytest

from tests.spa.cli_helpers import spa


def test_inspect_json(synthetic_log):
    path, channels = synthetic_log
    result = spa("inspect", path, "--json")
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    summary = json.loads(result.stdout)
    assert summary["damage"] is None
    assert summary["message_count"] == sum(len(c.series) for c in channels)
    assert {t: c["count"] for t, c in summary["channels"].items()} == {c.topic: len(c.series) for c in channels}
    assert summary["channels"]["/tf"]["schema"] == "foxglove.FrameTransform"
    assert summary["metadata"]["spa"]["created_by"] == "tests"
    assert set(summary["attachments"]) == {"params.toml", "scenario.toml"}


def test_inspect_table(synthetic_log):
    path, channels = synthetic_log
    result = spa("inspect", path)
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[0].startswith(f"{path}: ") and f"{sum(len(c.series) for c in channels)} messages" in lines[0]
    rows = {line.split()[0]: line.split() for line in lines[1:] if line.startswith("/")}
    assert set(rows) == {c.topic for c in channels}
    assert rows["/bench/pressure"][1:4] == ["spa.Pressure", "2000", "1000.0"]
    assert "metadata spa: created_by=tests, seed=0" in lines
    assert "attachments: params.toml (27 bytes), scenario.toml (14 bytes)" in lines


def test_salvaged_log_warns_and_succeeds(tmp_path, synthetic_log):
    path, _ = synthetic_log
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = spa("inspect", cut, "--json")
    assert result.returncode == 0
    assert len(result.stderr.splitlines()) == 1 and result.stderr.startswith("spa: warning: log truncated at byte")
    assert json.loads(result.stdout)["damage"] in result.stderr


@pytest.mark.parametrize("name, content, message", [
    ("missing.mcap", None, "no such file"),
    ("empty.mcap", b"", "empty file, not an MCAP log"),
    ("notes.mcap", b"just some text\n", "not an MCAP file"),
    ("folder", "dir", "is a directory, not an MCAP log"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, name, content, message):
    path = tmp_path / name
    if content == "dir":
        path.mkdir()
    elif content is not None:
        path.write_bytes(content)
    result = spa("inspect", path)
    assert result.returncode == 2
    assert result.stdout == ""
    assert result.stderr.splitlines() == [f"spa: error: {path}: {message}"]
    assert "Traceback" not in result.stderr


def test_missing_subcommand_or_argument_is_one_line_and_exit_2():
    for args in ((), ("inspect",), ("inspect", "a.mcap", "--bogus"), ("smooth", "a.mcap", "--rate", "fast")):
        result = spa(*args)
        assert result.returncode == 2 and "Traceback" not in result.stderr and result.stdout == ""
        assert len(result.stderr.splitlines()) == 1 and result.stderr.startswith("spa: error: ")
        assert result.stderr.rstrip().endswith("--help)")
    assert "usage: spa" in spa("inspect", "--help").stdout


def test_user_errors_are_spa_errors():
    from estimation.evaluation.metrics import EvaluationError
    from estimation.factors.graph import MeasurementError
    from models.errors import SpaError
    from models.params import ParamError
    from models.twin.scenarios import ScenarioError
    from spa import cli
    from spa.bench import BenchmarkError
    from spa.io import LogError

    for cls in (LogError, ParamError, ScenarioError, MeasurementError, EvaluationError, BenchmarkError, cli.UsageError):
        assert issubclass(cls, SpaError), cls
    assert not issubclass(ValueError, SpaError) and not issubclass(KeyError, SpaError)
