"""The README's Python API examples run as written (against a copy of logs/demo.mcap)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def api_examples() -> list[str]:
    text = (ROOT / "README.md").read_text()
    section = text.split("\n## Python API\n", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def test_the_readme_python_examples_run(tmp_path):
    examples = api_examples()
    assert len(examples) == 2
    (tmp_path / "logs").mkdir()
    shutil.copy(ROOT / "logs" / "demo.mcap", tmp_path / "logs" / "demo.mcap")
    outputs = []
    for code in examples:
        result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path,
                                env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=600)
        assert result.returncode == 0, result.stderr
        outputs.append(result.stdout)
    assert "x real time" in outputs[0] and (tmp_path / "demo.est.mcap").exists()
    match = re.search(r"t = ([\d.]+) s: lengths \[([\d. ]+)\] mm", outputs[1])
    assert match and float(match.group(1)) > 1.9
    assert all(140.0 < float(l) < 160.0 for l in match.group(2).split())  # chamber lengths near l0 = 140 mm
