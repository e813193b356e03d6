"""The twin log the CLI tests share (read-only: every test writes its outputs elsewhere)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.spa.cli_helpers import ok, spa


@pytest.fixture(scope="session")
def run_log(tmp_path_factory) -> Path:
    """2 s of validation-sine from the twin (every sensor, truth, visuals)."""
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    ok(spa("simulate", "validation-sine", "--duration", 2, "--seed", 1, "-o", path))
    return path
