"""The commands' shared helpers of spa/pipeline.py: one read-and-warn of an input log, one silent progress."""

from __future__ import annotations

import ast
import re
import warnings
from pathlib import Path

from spa import identification, pipeline
from tests.spa.cli_helpers import ROOT

READ_THEN_WARN = re.compile(r"read_log\([^)]*\)\n\s*if (\w+)\.damage:\n\s*warn\(\1\.damage\)")


def test_a_salvaged_input_warns_what_was_salvaged(run_log, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = run_log.read_bytes()
    cut.write_bytes(data[:len(data) // 2])  # no summary, no footer: salvaged
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        log = pipeline.read_input(cut)
    assert log.damage and [str(w.message) for w in caught if w.category is pipeline.SpaWarning] == [log.damage]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert pipeline.read_input(run_log).damage is None  # an intact log: no warning


def test_the_commands_share_one_read_and_warn_and_one_no_progress():
    """spa/pipeline.py, spa/identification.py and spa/exchange.py each had the read-then-warn lines, and
    pipeline.py and identification.py each a ``_no_progress``."""
    assert identification.identify.__defaults__ is not None
    assert pipeline.no_progress in identification.identify.__defaults__
    for path in sorted((ROOT / "spa").rglob("*.py")):
        source = path.read_text(encoding="utf-8")
        where = path.relative_to(ROOT)
        if where != Path("spa/pipeline.py"):
            assert not READ_THEN_WARN.search(source), f"{where}: its own read-and-warn (use pipeline.read_input)"
        names = {n.name for n in ast.walk(ast.parse(source)) if isinstance(n, ast.FunctionDef)}
        if where != Path("spa/pipeline.py"):
            assert not names & {"_no_progress", "no_progress"}, f"{where}: its own no_progress"

