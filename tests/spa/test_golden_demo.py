"""Golden files of the bundled demo log (``make demo-log``): its per-channel counts and every estimator's errors.

A change that moves any of these numbers fails here; when the change is intended, rewrite the files with
``pytest tests/spa/test_golden_demo.py --update-golden`` and commit them with the change.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from spa import io as logs
from spa.cli import main

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "tests" / "data" / "golden"
DEMO_LOG = ROOT / "logs" / "demo.mcap"
DEMO_ARGS = ["validation-sine", "--duration", "20", "--seed", "1"]  # the Makefile's demo-log target
DIGITS = 6  # the evaluation's figures are kept to 1e-6 (mm, deg, s)
# NEES comes from the batch's marginal covariances, which GTSAM's multithreaded (TBB) elimination sums in
# an order that varies from run to run: measured 7.442929 / 7.442938 / 7.442975 for one median (6e-6
# relative) on one machine, the estimates themselves identical. They are kept to a relative 1e-4.
NEES_RELATIVE = 1e-4


def _rounded(value):
    """``value`` (nested JSON) with every float rounded to ``DIGITS`` decimals."""
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    if isinstance(value, float) and math.isfinite(value):
        return round(value, DIGITS)
    return value


def _differences(got, want, where="") -> list[str]:
    """Where ``got`` and ``want`` differ: floats by more than 1e-6 (a rounding flip; NEES by a relative
    NEES_RELATIVE), all else exactly."""
    if isinstance(want, dict) and isinstance(got, dict):
        out = [f"{where}.{k}: missing" for k in want.keys() - got.keys()]
        out += [f"{where}.{k}: not in the golden file" for k in got.keys() - want.keys()]
        return out + [d for k in want.keys() & got.keys() for d in _differences(got[k], want[k], f"{where}.{k}")]
    if isinstance(want, list) and isinstance(got, list) and len(want) == len(got):
        return [d for i, (g, w) in enumerate(zip(got, want, strict=True)) for d in _differences(g, w, f"{where}[{i}]")]
    if isinstance(want, float) and isinstance(got, float):
        tolerance = max(1.01 * 10.0**-DIGITS, NEES_RELATIVE * abs(want) if ".nees." in where else 0.0)
        return [] if abs(got - want) <= tolerance else [f"{where}: {got!r} (golden {want!r})"]
    return [] if got == want else [f"{where}: {got!r} (golden {want!r})"]


def _check(name: str, got: dict, update: bool) -> None:
    path = GOLDEN / name
    if update:
        path.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        return
    differences = _differences(got, json.loads(path.read_text()))
    assert not differences, f"{path} differs (pytest --update-golden rewrites it):\n" + "\n".join(differences[:20])


def _counts(path: Path) -> dict:
    summary = logs.summarize(logs.read_log(path))
    return {"message_count": summary["message_count"],
            "channels": {name: c["count"] for name, c in summary["channels"].items()}}


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    """The demo log regenerated, its estimates by every method and their evaluation (``spa evaluate --json``)."""
    out = tmp_path_factory.mktemp("golden")
    log, est = out / "demo.mcap", out / "demo.est.mcap"
    assert main(["simulate", *DEMO_ARGS, "-o", str(log)]) == 0
    assert main(["smooth", str(log), "--method", "all", "-o", str(est)]) == 0
    return log, est


@pytest.mark.slow
def test_demo_log_channel_counts(demo_run, update_golden):
    log, _ = demo_run
    counts = _counts(log)
    _check("demo_counts.json", counts, update_golden)
    assert _counts(DEMO_LOG) == counts, "logs/demo.mcap is not what make demo-log writes: run make demo-log"


@pytest.mark.slow
def test_demo_log_estimator_errors(demo_run, update_golden, capsys):
    log, est = demo_run
    capsys.readouterr()
    assert main(["evaluate", str(log), str(est), "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    result.pop("paper")  # the paper's figures: constants, not results
    assert set(result["methods"]) == {"static", "static-eq47", "ekf", "fixed-lag", "batch"}
    _check("demo_evaluate.json", _rounded(result), update_golden)
