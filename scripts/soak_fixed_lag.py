"""Ten minutes (or --duration S) of a simulated log through one fixed-lag estimator, tick by tick at
200 Hz as a control loop would: per minute (or --every S) the resident memory, the tick's median, p99 and
maximum, the rebuild count, and with --breakdown each part's CPU time per tick (mean / p99 [ms]: push,
extend = new states and process factors, measurements = their factors, update = the smoother, current =
the read-out with the covariance, handover), CPU time being what a loaded machine leaves comparable.
Usage: .venv/bin/python scripts/soak_fixed_lag.py [--duration 600] [--seed 2] [--rate 200] [--breakdown]"""

import argparse
import dataclasses

import numpy as np

from estimation.online import fixed_lag
from models import params
from models.twin import bench


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096 / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=600.0)
    ap.add_argument("--seed", type=int, default=2)
    ap.add_argument("--rate", type=float, default=200.0, help="grid rate [Hz] (spa bench: 200)")
    ap.add_argument("--every", type=float, default=60.0, help="seconds of log per printed segment")
    ap.add_argument("--breakdown", action="store_true", help="CPU time per part of the tick")
    args = ap.parse_args()
    p = params.default()
    p = p.replace(estimator=dataclasses.replace(p.estimator, rate_hz=args.rate))
    channels = bench.simulate("validation-sine", p, seed=args.seed, duration_s=args.duration).channels
    segment, parts = [], []
    for est, e, tick_ms in fixed_lag.ticks(channels, p):
        if args.breakdown:
            if est.part_cpu_ns is not None:
                parts.append([est.part_cpu_ns.get(part, 0) / 1e6 for part in fixed_lag.PARTS])
            est.part_cpu_ns = {}  # this tick's pushes come before its estimate: collected from the next on
        segment.append(tick_ms)
        if len(segment) == int(args.every / est.grid.dt_s) or e.t_s >= est.grid.time(est.n_ticks - 1):
            seg = np.array(segment)
            print(f"t={e.t_s - est.grid.t0_s:6.1f} s  ticks={seg.size}  rss={rss_mb():.1f} MB  "
                  f"tick median={np.median(seg):.3f} "
                  f"p99={np.percentile(seg, 99):.3f} max={seg.max():.2f} ms  rebuilds={e.rebuilds}", flush=True)
            if parts:
                cpu = np.array(parts)
                total = cpu.sum(axis=1)
                print("  CPU per tick, mean / p99 [ms]: " + "  ".join(
                    f"{name} {cpu[:, i].mean():.3f}/{np.percentile(cpu[:, i], 99):.3f}"
                    for i, name in enumerate(fixed_lag.PARTS)) + f"  total {total.mean():.3f}/"
                      f"{np.percentile(total, 99):.3f}", flush=True)
            segment, parts = [], []


if __name__ == "__main__":
    main()
