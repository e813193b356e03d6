"""Ten minutes (or --duration S) of a simulated log through one fixed-lag estimator, tick by tick at
200 Hz as a control loop would: per minute the resident memory, the tick's median, p99 and maximum,
and the rebuild count. Usage: .venv/bin/python scripts/soak_fixed_lag.py [--duration 600] [--seed 2]"""

import argparse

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
    args = ap.parse_args()
    p = params.default()
    channels = bench.simulate("validation-sine", p, seed=args.seed, duration_s=args.duration).channels
    segment = []
    for est, e, tick_ms in fixed_lag.ticks(channels, p):
        segment.append(tick_ms)
        if len(segment) == int(60.0 / est.grid.dt_s) or e.t_s >= est.grid.time(est.n_ticks - 1):
            seg = np.array(segment)
            print(f"t={e.t_s - est.grid.t0_s:6.1f} s  ticks={seg.size}  rss={rss_mb():.1f} MB  "
                  f"tick median={np.median(seg):.3f} "
                  f"p99={np.percentile(seg, 99):.3f} max={seg.max():.2f} ms  rebuilds={e.rebuilds}", flush=True)
            segment = []


if __name__ == "__main__":
    main()
