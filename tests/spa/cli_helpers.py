"""Running ``spa`` as a user does (a subprocess from the repository root), and rewriting a log."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from spa import io as logs

ROOT = Path(__file__).resolve().parents[2]


def spa(*args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "spa", *map(str, args)], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=300)


def ok(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, result.stderr
    assert "Traceback" not in result.stderr
    return result


def rewrite(source: Path, target: Path, change=None, drop=()) -> Path:
    """Copy a log, without the channels in ``drop`` and with ``change(topic, series)`` applied."""
    log = logs.read_log(source)
    channels = [logs.Channel(t, log.schemas[t], change(t, s) if change else s)
                for t, s in log.channels.items() if t not in drop]
    logs.write_log(target, channels, log.metadata, log.attachments)
    return target
