"""What ``--live`` costs the closed loop (issue 13: the p99 tick with it within 10 % of without).

    python scripts/live_cost.py [--pairs 3] [--duration 30]

Runs ``spa control circle-T5 --feedback fixed-lag --duration D --seed 1`` (its estimator ticks timed by
the wall clock: ``--tick-cost`` would charge them a fixed cost and hide the view's) alternately without and with
``--live-port 0``, the latter with a Foxglove client (tests/spa/test_live.py's, in this process' thread)
subscribed to every channel and reading until the server closes; prints the feedback tick's median and
p99 [ms] that ``spa control`` reports (wall clock: run it on a quiet machine), per run and their means.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.spa.test_live import FoxgloveClient  # noqa: E402

TICKS = re.compile(r"feedback ticks median ([\d.]+) ms, p99 ([\d.]+) ms")


def run(duration_s: float, live: bool, folder: Path) -> tuple[float, float]:
    args = [sys.executable, "-m", "spa", "control", "circle-T5", "--feedback", "fixed-lag", "--duration",
            str(duration_s), "--seed", "1", "-o", str(folder / f"c{int(live)}.mcap")]
    if not live:
        out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    else:
        proc = subprocess.Popen([*args, "--live-port", "0"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None
        port = next(int(m.group(1)) for line in proc.stderr
                    if (m := re.search(r"live view at ws://127\.0\.0\.1:(\d+)", line)))
        client = FoxgloveClient(port)
        channels = client.subscribe_all({"/estimate/fixed-lag/state"})
        reader = threading.Thread(target=client.messages, args=(channels,), daemon=True)
        reader.start()
        out, _ = proc.communicate(timeout=600)
        reader.join(timeout=10)
    match = TICKS.search(out)
    assert match, out
    return float(match.group(1)), float(match.group(2))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    result: dict[bool, list[tuple[float, float]]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.pairs):
            for live in (False, True):
                median, p99 = run(args.duration, live, Path(tmp))
                result[live].append((median, p99))
                print(f"{'on ' if live else 'off'}: median {median:.3f} ms, p99 {p99:.3f} ms", flush=True)
    for live in (False, True):
        med = statistics.mean(m for m, _ in result[live])
        p99 = statistics.mean(p for _, p in result[live])
        print(f"live {'on ' if live else 'off'}: mean of medians {med:.3f} ms, mean p99 {p99:.3f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
