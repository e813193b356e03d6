"""What ``--live`` costs the closed loop (issue 13: the closed-loop p99 tick with it within 10 % of without).

    python scripts/live_cost.py [--pairs 3] [--duration 30]

Runs ``spa control circle-T5 --feedback fixed-lag --duration D --seed 1`` (its estimator ticks timed by
the wall clock: ``--tick-cost`` would charge them a fixed cost and hide the view's) alternately without and with
``--live-port 0``, the latter with a Foxglove client (tests/spa/test_live.py's) subscribed to every channel and
reading until the server closes, in a process of its own and a session of its own, as a viewer application
would be (in the run's session, Linux's autogroups would share that session's CPU between the client and the
loop on a loaded machine). Per run it prints
the feedback tick's median and p99 [ms] by the wall clock that ``spa control`` reports (the issue's figure: run
it on a quiet machine), the loop thread's CPU time per feedback tick (``time.thread_time`` around each tick's
compute: what the view cannot take from the loop but by sharing the interpreter), and with the view the loop's
hand-off per flush (``LoopFeed.flush``: the arrays made, pickled and written to the view's pipe); then the
means over the runs of each kind.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TICKS = re.compile(r"feedback ticks median ([\d.]+) ms, p99 ([\d.]+) ms")
MEASURED = "live_cost: "


def measured_control(argv: list[str]) -> int:
    """``spa control ARGV`` in this process, with the loop thread's CPU time per feedback tick and the hand-off
    per flush recorded and printed as one JSON line after spa's own output."""
    from controllers import loop
    from spa import cli, live

    cpu_ms: list[float] = []
    handoff_ms: list[float] = []
    run = loop._Timed.run
    flush = live.LoopFeed.flush

    def timed_run(self, scheduled_s, start_s, compute):
        def measured():
            start = time.thread_time()
            out = compute()
            cpu_ms.append(1e3 * (time.thread_time() - start))
            return out
        return run(self, scheduled_s, start_s, measured)

    def timed_flush(self, wait_s: float = 0.0):
        start = time.perf_counter()
        flush(self, wait_s)
        if not wait_s:  # the last one may wait for room: the loop is done by then
            handoff_ms.append(1e3 * (time.perf_counter() - start))

    loop._Timed.run = timed_run
    live.LoopFeed.flush = timed_flush
    code = cli.main(argv)

    def quantiles(values: list[float]) -> list[float] | None:
        return [float(np.median(values)), float(np.percentile(values, 99)), float(np.max(values))] if values else None

    print(MEASURED + json.dumps({"cpu_ms": quantiles(cpu_ms), "handoff_ms": quantiles(handoff_ms)}), flush=True)
    return code


def read_all(port: int) -> int:
    """A Foxglove client subscribed to every channel of the live view on ``port``, reading until it closes."""
    from tests.spa.test_live import FoxgloveClient

    client = FoxgloveClient(port)
    client.messages(client.subscribe_all({"/estimate/fixed-lag/state"}))
    return 0


def run(duration_s: float, live: bool, folder: Path) -> dict:
    args = [sys.executable, __file__, "--measure", "control", "circle-T5", "--feedback", "fixed-lag", "--duration",
            str(duration_s), "--seed", "1", "-o", str(folder / f"c{int(live)}.mcap")]
    if not live:
        out = subprocess.run(args, cwd=ROOT, capture_output=True, text=True, check=True).stdout
    else:
        proc = subprocess.Popen([*args, "--live-port", "0"], cwd=ROOT, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        assert proc.stderr is not None
        port = next(int(m.group(1)) for line in proc.stderr
                    if (m := re.search(r"live view at ws://127\.0\.0\.1:(\d+)", line)))
        client = subprocess.Popen([sys.executable, __file__, "--client", str(port)], cwd=ROOT, start_new_session=True)
        out, err = proc.communicate(timeout=600)
        client.wait(timeout=60)
        if "warning: the live view" in err:
            print("  " + "\n  ".join(line for line in err.splitlines() if "live view" in line), flush=True)
    match = TICKS.search(out)
    assert match, out
    measured = json.loads(next(line for line in out.splitlines() if line.startswith(MEASURED))[len(MEASURED):])
    return {"median": float(match.group(1)), "p99": float(match.group(2))} | measured


def main() -> int:
    if sys.argv[1:2] == ["--measure"]:
        return measured_control(sys.argv[2:])
    if sys.argv[1:2] == ["--client"]:
        return read_all(int(sys.argv[2]))
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=3)
    ap.add_argument("--duration", type=float, default=30.0)
    args = ap.parse_args()
    result: dict[bool, list[dict]] = {False: [], True: []}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.pairs):
            for live in (False, True):
                r = run(args.duration, live, Path(tmp))
                result[live].append(r)
                handoff = ("" if r["handoff_ms"] is None else
                           f"; hand-off per flush median {r['handoff_ms'][0]:.3f} ms, max {r['handoff_ms'][2]:.3f} ms")
                print(f"{'on ' if live else 'off'}: wall median {r['median']:.3f} ms, p99 {r['p99']:.3f} ms; loop "
                      f"thread CPU median {r['cpu_ms'][0]:.3f} ms, p99 {r['cpu_ms'][1]:.3f} ms{handoff}", flush=True)
    for live in (False, True):
        runs = result[live]
        print(f"live {'on ' if live else 'off'}: mean of wall medians {statistics.mean(r['median'] for r in runs):.3f} "
              f"ms, mean wall p99 {statistics.mean(r['p99'] for r in runs):.3f} ms; mean loop thread CPU p99 "
              f"{statistics.mean(r['cpu_ms'][1] for r in runs):.3f} ms")
    off, on = (statistics.mean(r["p99"] for r in result[live]) for live in (False, True))
    print(f"wall p99 on/off: {on / off:.3f} (issue 13: within 10 %, <= 1.100)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
