"""The report's step-response plot of a dynamics identification: measured against predicted, per chamber.

matplotlib is imported inside the function; `spa identify`'s
report calls :func:`plot_step_fits`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from estimation.identify.dynamics import DynamicsFit
from spa.report.plots import save_png


def _stepped_chamber(fit) -> int:
    """The chamber whose pressure moved most in a step response."""
    p = fit.pressure_measured_pa
    return int(np.argmax(np.ptp(p, axis=0)))


def plot_step_fits(fit: DynamicsFit, path: str | Path, max_steps_per_chamber: int = 4) -> Path:
    """One column per chamber: the pressure (top) and the marker's distance from its start (bottom) of the
    steps that moved that chamber most (up to ``max_steps_per_chamber``), measured (dots) against predicted
    (line), time from each step's start. Writes a PNG to ``path``; returns it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True, squeeze=False)
    by_chamber: dict[int, list] = {0: [], 1: [], 2: []}
    for f in fit.fits:
        by_chamber[_stepped_chamber(f)].append(f)
    for i in range(3):
        top, bottom = axes[0, i], axes[1, i]
        for j, f in enumerate(by_chamber[i][:max_steps_per_chamber]):
            color = f"C{j}"
            t = f.t_s - f.t_s[0]
            top.plot(t, f.pressure_measured_pa[:, i] / 1e3, ".", ms=2, color=color)
            top.plot(t, f.pressure_predicted_pa[:, i] / 1e3, "-", lw=1, color=color)
            if f.camera_t_s.size:
                tc = f.camera_t_s - f.t_s[0]
                bottom.plot(tc, np.linalg.norm(f.marker_measured_m, axis=1) * 1e3, ".", ms=3, color=color)
                bottom.plot(tc, np.linalg.norm(f.marker_predicted_m, axis=1) * 1e3, "-", lw=1, color=color)
        top.set_title(f"chamber {i + 1}: {len(by_chamber[i])} steps")
        top.set_ylabel("pressure [kPa]")
        bottom.set_ylabel("marker moved from rest [mm]")
        bottom.set_xlabel("time from step start [s]")
        for ax in (top, bottom):
            ax.grid(alpha=0.3)
    fig.suptitle(f"dynamics ({fit.method}): measured (dots) vs predicted (lines); cost {fit.initial_cost:.1f} -> "
                 f"{fit.cost:.1f}")
    fig.tight_layout()
    try:
        save_png(fig, path, dpi=110, quantize=False)
    finally:
        plt.close(fig)
    return path
