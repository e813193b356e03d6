"""spa.io.writer.write_file: the one atomic write of a whole file (texts, reports, exports)."""

from __future__ import annotations

import os
import re

import pytest

from spa.io import writer
from tests.spa.cli_helpers import ROOT


def test_writes_the_bytes_with_open_s_mode_and_makes_the_folders(tmp_path):
    path = tmp_path / "a" / "b" / "out.txt"
    writer.write_file(path, b"one\ntwo\n")
    assert path.read_bytes() == b"one\ntwo\n"
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask  # as open() makes it, not mkstemp's 0600
    writer.write_file(path, b"three")
    assert path.read_bytes() == b"three" and os.listdir(path.parent) == ["out.txt"]


def test_a_failed_rename_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = tmp_path / "out.txt"
    path.write_bytes(b"old")

    def refuse(src, dst):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(writer.os, "replace", refuse)
    with pytest.raises(PermissionError):
        writer.write_file(path, b"new")
    assert path.read_bytes() == b"old" and os.listdir(tmp_path) == ["out.txt"]
    with pytest.raises(NotADirectoryError):
        writer.write_file(path / "under", b"x")


def test_no_other_module_of_spa_writes_a_whole_file_its_own_way():
    """spa/pipeline.py, spa/report/markdown.py and spa/exchange.py each had a temporary-then-rename write
    (two with a pid-named temporary that a stop signal left behind)."""
    own = re.compile(r"os\.replace\(|\.tmp\{os\.getpid\(\)\}|tempfile\.mkstemp\(")
    allowed = {"spa/io/writer.py", "spa/io/ros2.py"}  # the one write; a bag is a directory, renamed whole
    for path in sorted((ROOT / "spa").rglob("*.py")):
        where = path.relative_to(ROOT).as_posix()
        if where not in allowed:
            assert not own.search(path.read_text(encoding="utf-8")), where


def test_reports_and_plots_are_written_the_one_way_too(tmp_path):
    """spa identify's report.md/report.json were written by Path.write_text and its plots (and the dynamics
    plot) by savefig to the path: a failure left a partial file or traced back. Now each goes through
    write_file (plots by spa.report.plots.save_png), and a failure is one line."""
    from matplotlib.figure import Figure

    from estimation.evaluation.metrics import EvaluationError
    from spa.report.plots import save_png

    direct = re.compile(r"\.write_text\(|\.write_bytes\(|savefig\((?!buffer)")
    for path in sorted((ROOT / "spa").rglob("*.py")):
        where = path.relative_to(ROOT).as_posix()
        if where not in {"spa/live.py", "spa/io/live.py"}:
            assert not direct.search(path.read_text(encoding="utf-8")), where
    fig = Figure(figsize=(2, 2))
    fig.add_subplot().plot([0, 1], [0, 1])
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    with pytest.raises(EvaluationError, match="cannot write the plot"):
        save_png(fig, blocker / "plot.png")
    assert save_png(fig, tmp_path / "p.png", dpi=50, quantize=False).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(os.listdir(tmp_path)) == ["afile", "p.png"]
