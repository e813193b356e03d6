"""What the twin's rod accelerations cost when asked tick by tick (models/twin/bench.py ``_accelerations_to``).

    python scripts/rod_accel_cost.py [--ticks 5000]

Calls ``BenchLoop._accelerations_to`` for every tick of a random record of N and of 2N ticks (the steppable
plant's way, with a rod: l'' by np.gradient of the recorded rates) and prints the wall time of each and
whether the result equals one np.gradient over all rows. Linear cost: the 2N run takes about twice the N one
(session 6 before the fix: 1.22 s and 4.55 s for 5000 and 10000 ticks; after: 0.32 s and 0.68 s, on a
loaded machine).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from models.twin import bench


def cost(n: int, seed: int = 0) -> tuple[float, bool]:
    loop = bench.BenchLoop.__new__(bench.BenchLoop)  # the record and the counters only: no rod is built
    loop.rec_x = np.random.default_rng(seed).standard_normal((n + 1, bench.STATE_SIZE))
    loop.accel, loop.rod = np.zeros((n + 1, 3)), object()
    loop._accel_rows, loop.ticks_run, loop.n_ticks, loop.tick_hz = 0, n, n, 1000.0
    start = time.perf_counter()
    for k in range(1, n + 1):
        loop._accelerations_to(k)
    elapsed = time.perf_counter() - start
    return elapsed, bool(np.array_equal(loop.accel, np.gradient(loop.rec_x[:, bench.LD:bench.LD + 3], 1e-3, axis=0)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=5000)
    n = parser.parse_args().ticks
    for m in (n, 2 * n):
        elapsed, same = cost(m)
        print(f"{m} ticks one at a time: {elapsed:.3f} s; equal to one np.gradient over all rows: {same}")


if __name__ == "__main__":
    main()
