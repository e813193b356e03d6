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
