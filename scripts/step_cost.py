"""The cost of one process-model step with its Jacobians (models/system.py step_kernel, step_length_kernel),
lumped and modal: microseconds per step over 20000 random states (run on a quiet machine for a figure).

Usage (from the repository root): PYTHONPATH=. .venv/bin/python scripts/step_cost.py
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from models import kernel_params, params, system


def per_step_us(prm: params.Params, n: int = 20000, repeats: int = 5) -> tuple[float, float]:
    """The best of ``repeats`` (us per valve step, us per pressure-driven step), both with Jacobians."""
    rng = np.random.default_rng(0)
    kp = kernel_params.from_params(prm)
    x = np.column_stack([rng.uniform(1.2e5, 3e5, (n, 3)), rng.uniform(0.14, 0.155, (n, 3)),
                         rng.normal(0, 0.05, (n, 3))])
    u = rng.normal(0.0, 1e-7, (n, 3))
    xn, f, g = np.empty((n, 9)), np.empty((n, 9, 9)), np.empty((n, 9, 3))
    y, p = np.ascontiguousarray(x[:, 3:]), np.ascontiguousarray(x[:, :3])
    yn, f6, g0, g1 = np.empty((n, 6)), np.empty((n, 6, 6)), np.empty((n, 6, 3)), np.empty((n, 6, 3))
    best = [np.inf, np.inf]
    for _ in range(repeats):
        t = time.perf_counter()
        system._step_many(system.VALVE, x, u, 0.005, system.SUBSTEPS, kp, xn, f, g)
        best[0] = min(best[0], (time.perf_counter() - t) / n * 1e6)
        t = time.perf_counter()
        system._step_length_many(y, p, p, 0.005, system.SUBSTEPS, kp, yn, f6, g0, g1)
        best[1] = min(best[1], (time.perf_counter() - t) / n * 1e6)
    return best[0], best[1]


def main() -> None:
    base = params.default()
    modal = base.replace(chamber=dataclasses.replace(base.chamber, dynamics="modal", axial_mass_kg=0.02))
    for name, prm in (("lumped", base), ("modal", modal)):
        valve_us, length_us = per_step_us(prm)
        print(f"{name:6s}: step_kernel {valve_us:.2f} us, step_length_kernel {length_us:.2f} us (with Jacobians)")


if __name__ == "__main__":
    main()
