"""Peak memory of ``spa smooth`` (batch) and ``spa inspect`` against the length of the log.

    python scripts/memory_scaling.py --durations 60 600 3600 --dir /tmp/scale [--json out.json]

Simulates validation-sine logs (seed 1) of each duration into ``--dir`` (a log already there is reused;
its simulation's peak memory is reported only when it is made here), then runs, each in its own process,
``spa smooth LOG`` (the batch smoother, streamed) and ``spa inspect LOG``, and prints each command's
wall time and peak resident memory (``ru_maxrss`` of that child, by ``os.wait4``). A measurement, not a
test: the figures depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path


def measure(args: list[str]) -> dict:
    """Run ``python -m spa ARGS`` in a child: its wall time [s], peak RSS [MB] and exit status."""
    start = time.perf_counter()
    child = subprocess.Popen([sys.executable, "-m", "spa", *args], stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    return {"command": "spa " + " ".join(args), "wall_s": round(time.perf_counter() - start, 2),
            "peak_rss_mb": round(usage.ru_maxrss / 1024, 1), "exit": child.returncode}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", type=float, nargs="+", default=[60.0, 600.0, 3600.0])
    parser.add_argument("--dir", type=Path, default=Path("/tmp/spa-scale"))
    parser.add_argument("--json", type=Path, help="write the figures as JSON here too")
    args = parser.parse_args()
    args.dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for duration in args.durations:
        log = args.dir / f"sine{duration:g}.mcap"
        if not log.exists():
            rows.append(measure(["simulate", "validation-sine", "--duration", f"{duration:g}", "--seed", "1",
                                 "-o", str(log)]))
        rows.append(measure(["smooth", str(log), "-o", str(args.dir / f"sine{duration:g}.est.mcap")]))
        rows.append(measure(["inspect", str(log)]))
        for row in rows[-2:]:
            row |= {"log_s": duration, "log_mb": round(log.stat().st_size / 1e6, 1)}
    width = max(len(r["command"]) for r in rows)
    print(f"{'command':{width}s}  {'wall s':>8s}  {'peak MB':>8s}  exit")
    for r in rows:
        print(f"{r['command']:{width}s}  {r['wall_s']:8.1f}  {r['peak_rss_mb']:8.1f}  {r['exit']}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0 if all(r["exit"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
