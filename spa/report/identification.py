"""The report of ``spa identify --report DIR``: ``report.md``, ``report.json`` and PNG plots.

- ``stiffness.png``: the S(eps) curves per chamber as in the paper's Fig. 4 (identified, with its
  2-sigma band, the starting table and, where the log carries it, the twin's truth; the truth plus the
  tip weight's offset ``m g / (6 A)`` is the effective curve of a model without the tip weight, what
  the identification gave before it carried the weight, and what the estimators' models, which still
  lack the weight, would want at low strain);
- ``residuals.png``: the fit's residuals per hold (camera marker [mm], IMU tilt [deg]).

The truth is read here only, for comparison; the identification never sees it.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from estimation.evaluation.metrics import EvaluationError
from models import chamber
from models.params import STANDARD_GRAVITY_M_S2, Params
from spa.report.plots import save_png

REPORT_FILES = ("report.md", "report.json", "stiffness.png", "residuals.png", "step_fits.png")


def tip_weight_offset_pa(truth: Params) -> np.ndarray:
    """The twin's tip weight as a stiffness offset per chamber [Pa] (3,): ``m g / 3`` per chamber over
    ``2 A`` (the straight pose, where ``dz_E/dl_i = 1/3``)."""
    return truth.twin.end_effector_mass_kg * STANDARD_GRAVITY_M_S2 / 3.0 / (2.0 * truth.chamber.area_m2)


def effective_truth_table(truth: Params) -> np.ndarray:
    """The truth's stiffness table plus the tip weight's offset at every knot but ``eps <= 0`` (3, n) [Pa]."""
    table = np.asarray(truth.chamber.stiffness_pa, dtype=float)
    eps = np.asarray(truth.chamber.stiffness_strain, dtype=float)
    return table + np.where(eps > 0.0, 1.0, 0.0)[None, :] * tip_weight_offset_pa(truth)[:, None]


def comparison(new: Params, identified, truth: Params | None) -> dict:
    """Identified minus truth per key (the stiffness in % of the truth at the knots eps > 0, lengths in mm)."""
    if truth is None:
        return {}
    out = {}
    for item in identified:
        section, key = item.key.split(".", 1)
        if section not in ("geometry", "chamber") or key == "neutral_axis_offset_m":  # d_n: no truth (Eq. 47 fit)
            continue
        if isinstance(item.value, str):  # chamber.dynamics: which mass and damping, not a number
            continue
        got, want = np.asarray(getattr(getattr(new, section), key), dtype=float), \
            np.asarray(getattr(getattr(truth, section), key), dtype=float)
        if key == "stiffness_pa":
            eps = np.asarray(new.chamber.stiffness_strain)
            on = eps > 0.0
            out["stiffness_error_pct_of_truth"] = (100.0 * (got[:, on] / want[:, on] - 1.0)).round(3).tolist()
        else:
            if key.endswith("_m"):
                out[key + " [mm]"] = np.round(1e3 * (got - want), 4).tolist()
            else:
                out[key + (" [deg]" if key.endswith("_deg") else "")] = np.round(got - want, 6).tolist()
    return out


def write(out_dir: Path, start: Params, new: Params, identified, fit, truth: Params | None, messages,
          dynamics_fit=None) -> Path:
    """report.md, report.json and the plots of an identification (the holds' ``fit``, the ``dynamics_fit``:
    each None where not run) in ``out_dir``; ``truth`` (the twin's) for comparison only."""
    out_dir.mkdir(parents=True, exist_ok=True)
    compare = comparison(new, identified, truth)
    summary: dict[str, object] = {
        "identified": {i.key: {"value": i.value, "std": i.std, "source": i.source} for i in identified},
        "messages": list(messages), "truth_comparison": compare}
    lines = ["# spa identify report", ""]
    lines += [f"- {i.key}: {_short(i.value)} (std {_short(i.std)}); {i.source}" for i in identified]
    lines += ["", "Not identified:", ""] + [f"- {m}" for m in messages] if messages else []
    if fit is not None:
        summary |= {"holds": len(fit.holds), "reduced_chi2": fit.reduced_chi2,
                    "nuisance": {k: {"value": v, "std": s} for k, (v, s) in fit.nuisance.items()},
                    "marker_residual_rms_mm": _rms(fit.marker_residual_mm),
                    "tilt_residual_rms_deg": _rms(fit.tilt_residual_deg)}
        lines += ["", f"{len(fit.holds)} settled holds; reduced chi-square {fit.reduced_chi2:.3f}; marker residual "
                  f"rms {_short(summary['marker_residual_rms_mm'])} mm, "
                  f"tilt {_short(summary['tilt_residual_rms_deg'])} deg",
                  ""]
        for k, (v, s) in fit.nuisance.items():
            lines.append(f"- nuisance {k} (the body's bending stiffness between the chambers; not a model "
                         f"parameter): {v:.3f} +- {s:.3f}")
        _plot_stiffness(out_dir / "stiffness.png", start, new, fit, truth)
        _plot_residuals(out_dir / "residuals.png", fit)
        lines += ["", "![stiffness](stiffness.png)", "", "![residuals](residuals.png)"]
    if dynamics_fit is not None:
        from spa.report.dynamics_plot import plot_step_fits

        summary |= {"dynamics": {"method": dynamics_fit.method, "cost_before": dynamics_fit.initial_cost,
                                 "cost_after": dynamics_fit.cost, "evaluations": dynamics_fit.evaluations,
                                 "steps": len(dynamics_fit.fits), "wall_s": dynamics_fit.wall_s}}
        plot_step_fits(dynamics_fit, out_dir / "step_fits.png")
        lines += ["", f"Dynamics ({dynamics_fit.method}): {len(dynamics_fit.fits)} step responses, cost (Eq. 51 + "
                  f"pressure) {dynamics_fit.initial_cost:.4g} -> {dynamics_fit.cost:.4g} in "
                  f"{dynamics_fit.evaluations} evaluations, {dynamics_fit.wall_s:.0f} s", "",
                  "![step responses](step_fits.png)"]
    if compare:
        lines += ["", "Against the twin's truth (truth_params.toml; for comparison only):", ""]
        lines += [f"- {k}: {v}" for k, v in compare.items()]
    _write(out_dir / "report.json", json.dumps(summary, indent=2, default=float) + "\n")
    path = out_dir / "report.md"
    _write(path, "\n".join(lines) + "\n")
    return path


def _write(path: Path, text: str) -> None:
    """``text`` to ``path`` atomically (:func:`spa.io.writer.write_file`); one line if it cannot."""
    from spa.io.writer import write_file

    try:
        write_file(path, text.encode("utf-8"))
    except OSError as exc:
        raise EvaluationError(f"{path}: cannot write the report ({exc.strerror or exc})") from None


def _rms(values) -> list[float] | None:
    v = np.asarray(values, dtype=float)
    ok = np.all(np.isfinite(v), axis=1)
    return np.sqrt(np.mean(v[ok] ** 2, axis=0)).round(4).tolist() if ok.any() else None


def _short(v) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, str):  # a choice (chamber.dynamics)
        return v
    arr = np.asarray(v, dtype=float)
    if arr.ndim == 0:
        return f"{float(arr):.6g}"
    if arr.ndim > 1:
        return f"table {arr.shape}"
    return "[" + ", ".join(f"{a:.6g}" for a in arr) + "]"


def _curve(table, start: Params, eps):
    """S(eps) (n, 3) [Pa] of a table on the starting parameters' strains (PCHIP, models/chamber.py)."""
    rows = tuple(tuple(float(v) for v in row) for row in table)
    return chamber.stiffness(np.repeat(eps[:, None], 3, axis=1), dataclasses.replace(start.chamber, stiffness_pa=rows))


def _plot_stiffness(path: Path, start: Params, new: Params, fit, truth: Params | None) -> None:
    from matplotlib.figure import Figure

    knots = np.asarray(new.chamber.stiffness_strain)
    eps = np.linspace(0.0, knots[-1], 300)
    fig = Figure(figsize=(12, 7), constrained_layout=True)
    grid = fig.subplots(2, 3, sharex=True)
    axes, lower = grid[0], grid[1]
    ident = np.asarray(new.chamber.stiffness_pa)
    curves = {"identified": _curve(ident, start, eps),
              "start": _curve(np.asarray(start.chamber.stiffness_pa), start, eps)}
    if truth is not None:
        curves["truth"] = _curve(np.asarray(truth.chamber.stiffness_pa), start, eps)
        curves["truth + tip weight"] = _curve(effective_truth_table(truth), start, eps)
    for i, ax in enumerate(axes):
        ax.plot(1e2 * eps, 1e-3 * curves["identified"][:, i], color="C0", label="identified")
        ax.fill_between(1e2 * knots, 1e-3 * (ident[i] - 2 * fit.stiffness_std_pa[i]),
                        1e-3 * (ident[i] + 2 * fit.stiffness_std_pa[i]), color="C0", alpha=0.25, label="2 sigma")
        ax.plot(1e2 * eps, 1e-3 * curves["start"][:, i], "--", color="0.5", label="start")
        if truth is not None:
            ax.plot(1e2 * eps, 1e-3 * curves["truth"][:, i], ":", color="C2", label="truth")
            ax.plot(1e2 * eps, 1e-3 * curves["truth + tip weight"][:, i], "-.", color="C3", lw=0.8,
                    label="truth + tip weight")
        ax.set_title(f"chamber {i + 1}")
        ax.set_xlabel("strain eps [%]")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("S(eps) [kPa] (Eq. 52)")
    axes[0].legend(fontsize=7)
    on = knots > 0.0
    refs = {"start": np.asarray(start.chamber.stiffness_pa)} if truth is None else \
        {"truth": np.asarray(truth.chamber.stiffness_pa), "truth + tip weight": effective_truth_table(truth)}
    for i, ax in enumerate(lower):
        for k, (name, ref) in enumerate(refs.items()):
            ax.errorbar(1e2 * knots[on] + 0.15 * k, 100.0 * (ident[i, on] / ref[i, on] - 1.0),
                        yerr=200.0 * fit.stiffness_std_pa[i, on] / ref[i, on], fmt="o", ms=3, capsize=2,
                        label=f"identified vs {name} (2 sigma)")
        ax.axhspan(-0.5, 0.5, color="0.85", zorder=0)
        ax.set_xlabel("strain eps [%]")
        ax.grid(alpha=0.3)
    lower[0].set_ylabel("S error at the knots [%]")
    lower[0].legend(fontsize=7)
    save_png(fig, path, dpi=110, quantize=False)


def _plot_residuals(path: Path, fit) -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 5), constrained_layout=True)
    ax1, ax2 = fig.subplots(2, 1, sharex=True)
    n = np.arange(len(fit.holds))
    for k, axis in enumerate("xyz"):
        ax1.plot(n, 1e3 * fit.marker_residual_mm[:, k], ".-", label=axis)
    ax1.set_ylabel("marker residual [um]")
    ax1.legend(fontsize=7)
    for k in range(2):
        ax2.plot(n, fit.tilt_residual_deg[:, k], ".-", label=f"tilt {k + 1}")
    ax2.set_ylabel("IMU tilt residual [deg]")
    ax2.set_xlabel("hold")
    ax2.legend(fontsize=7)
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
    save_png(fig, path, dpi=110, quantize=False)
