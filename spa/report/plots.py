"""PNG plots of an evaluation result (matplotlib, imported lazily)."""

from __future__ import annotations

import io
import itertools
from pathlib import Path

import numpy as np

from estimation.estimate import Estimate
from estimation.evaluation import metrics as ev
from estimation.evaluation.metrics import EvaluateOptions, EvaluationError
from models.params import Params
from models.series import Series
from spa.report.tables import fmt

_COLOURS = {"static": "#d62728", "static-eq47": "#ff7f0e", "ekf": "#9467bd", "fixed-lag": "#1f77b4",
            "batch": "#2ca02c"}
_MORE_COLOURS = ("#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")


def _colours(names) -> dict[str, str]:
    """The fixed colour of each known method; the others in turn from a second palette."""
    extra = itertools.cycle(_MORE_COLOURS)
    return {n: _COLOURS[n] if n in _COLOURS else next(extra) for n in names}


PLOT_BINS = 500  # a 10-inch plot at 100 dpi is ~850 pixels wide


def _envelope(y) -> np.ndarray:
    """Indices of the samples of ``y`` (n,) at the minimum and maximum of each of ``PLOT_BINS`` bins, in
    order: the line looks the same as with every sample, at a fraction of the points and file size."""
    n = y.size
    width = -(-n // PLOT_BINS)
    if width <= 2:
        return np.arange(n)
    bins = -(-n // width)
    padded = np.concatenate([y, np.full(bins * width - n, y[-1])]).reshape(bins, width)
    start = np.arange(bins) * width
    picks = np.concatenate([start + np.argmin(padded, axis=1), start + np.argmax(padded, axis=1), [0, n - 1]])
    return np.unique(np.minimum(picks, n - 1))


def with_breaks(t, y, max_gap_s: float):
    """t, y (n,) or (n, k) for plotting: ~2-4 ``PLOT_BINS`` points at most (the envelope for (n,), every m-th
    sample for (n, k)), and a NaN row at every gap longer than ``max_gap_s``, so lines do not bridge it."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if not t.size:
        return t, y
    gap_after = np.flatnonzero(np.diff(t) > max_gap_s)
    keep = _envelope(y) if y.ndim == 1 else np.arange(0, t.size, max(1, t.size // (4 * PLOT_BINS)))
    keep = np.union1d(keep, np.concatenate([gap_after, gap_after + 1, [t.size - 1]]))  # both sides of a gap
    cut = np.flatnonzero(np.isin(keep[:-1], gap_after)) + 1
    return np.insert(t[keep], cut, np.nan), np.insert(y[keep], cut, np.nan, axis=0)


def _figure(rows: int = 1, height: float = 3.6, width: float = 10.0):
    """A figure with ``rows`` stacked axes sharing x, each ``height`` inches tall."""
    from matplotlib.figure import Figure  # lazy: matplotlib is heavy; Figure needs no pyplot or backend state

    fig = Figure(figsize=(width, height * rows), dpi=100, layout="constrained")
    return fig, fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]


def _head(fig, ax, title: str) -> None:
    """Title and, from ``ax``'s lines, one legend right of the axes (never over the data)."""
    fig.suptitle(title)
    if ax is not None:
        handles, labels = ax.get_legend_handles_labels()
        ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, frameon=False)


def _save(fig, path: Path) -> Path:
    """The figure as a 64-colour PNG (a third of the size of the RGBA one, the same to the eye)."""
    from PIL import Image  # matplotlib's own dependency

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    image = Image.open(buffer).convert("RGB").quantize(64, dither=Image.Dither.NONE)
    try:
        image.save(path, format="PNG", optimize=True)
    except OSError as exc:
        raise EvaluationError(f"{path}: cannot write the plot ({exc.strerror or exc})") from None
    return path


#: The files :func:`write_plots` writes (the last only with truth).
PLOT_NAMES = ("marker_error.png", "marker_xyz.png", "marker_error_box.png", "path_xy.png", "length_error.png")


def write_plots(result: dict, camera: Series | None, truth: Series | None, estimates: list[Estimate],
                params: Params, out_dir, method_params: dict[str, Params] | None = None) -> list[Path]:
    """PNG plots of the evaluation in ``out_dir`` (created): marker error over time, x/y/z against the camera,
    a box plot of the error, the path from above and, with truth, the chamber-length error over time. Each
    method's marker comes from ``method_params[method]``, else ``params`` (as in ``evaluate``)."""
    options = EvaluateOptions(**result["options"])
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise EvaluationError(f"{out}: exists and is not a directory") from None
    except OSError as exc:
        raise EvaluationError(f"{out}: cannot create the plot directory ({exc.strerror})") from None
    t_cam, p_cam = ev.camera_samples(camera)
    truth = ev.check_truth(truth)
    by_name = {e.method: e for e in estimates}
    names = [n for n in result["methods"] if n in by_name]
    colour = _colours(names)
    gap_s = max(2.0 * options.max_time_difference_s, 3.0 * float(np.median(np.diff(t_cam))) if t_cam.size > 1 else 0)
    est_gap_s = 2.0 * options.max_time_difference_s
    est_params = {n: (method_params or {}).get(n, params) for n in names}
    tracks = {n: ev.marker_track(by_name[n], est_params[n]) for n in names}
    pairs = {n: ev.marker_pairs(t_cam, p_cam, by_name[n], est_params[n], options) for n in names}
    errors_mm = {n: np.linalg.norm(at - cam, axis=1) * 1e3 for n, (_, cam, at) in pairs.items()}
    paths = []

    fig, (ax,) = _figure()
    for n in names:
        ax.plot(*with_breaks(pairs[n][0], errors_mm[n], gap_s), lw=0.8, color=colour[n],
                label=f"{n} (mean {fmt(result['methods'][n]['marker_error_mm']['mean'], 2)} mm)")
    ax.set(xlabel="camera sample time [s]", ylabel="marker error [mm]", ylim=(0, None))
    ax.grid(alpha=0.3)
    _head(fig, ax, "Marker position error against the camera")
    paths.append(_save(fig, out / PLOT_NAMES[0]))

    fig, axes = _figure(3, 2.4)
    for i, (ax, axis) in enumerate(zip(axes, "xyz")):
        ax.plot(*with_breaks(t_cam, p_cam[:, i] * 1e3, gap_s), lw=1.0, color="black", label="camera", zorder=5)
        for n in names:
            t, marker = tracks[n]
            ax.plot(*with_breaks(t, marker[:, i] * 1e3, est_gap_s), lw=0.8, color=colour[n], label=n)
        ax.set_ylabel(f"{axis} [mm]")
        ax.grid(alpha=0.3)
    _head(fig, axes[0], "Marker position, camera frame")
    axes[-1].set_xlabel("time [s]")
    paths.append(_save(fig, out / PLOT_NAMES[1]))

    fig, (ax,) = _figure(height=3.8)
    shown = [n for n in names if errors_mm[n].size]
    box = ax.boxplot([errors_mm[n] for n in shown], whis=(5, 95), showfliers=False, showmeans=True,
                     patch_artist=True, tick_labels=shown, medianprops={"color": "black"},
                     meanprops={"marker": "D", "markerfacecolor": "white", "markeredgecolor": "black"})
    for patch, n in zip(box["boxes"], shown):
        patch.set(facecolor=colour[n], alpha=0.6)
    ax.set(ylabel="marker error [mm]", ylim=(0, None))
    ax.grid(alpha=0.3, axis="y")
    _head(fig, None, "Marker error per method (box: quartiles, whiskers: 5-95 %, diamond: mean)")
    paths.append(_save(fig, out / PLOT_NAMES[2]))

    fig, (ax,) = _figure(height=6.5, width=7.5)
    ax.plot(*with_breaks(t_cam, p_cam[:, :2] * 1e3, gap_s)[1].T, lw=1.0, color="black", label="camera", zorder=5)
    for n in names:
        t, marker = tracks[n]
        ax.plot(*with_breaks(t, marker[:, :2] * 1e3, est_gap_s)[1].T, lw=0.8, color=colour[n], label=n)
    ax.set(xlabel="x [mm]", ylabel="y [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    _head(fig, ax, "Marker path seen from above (camera frame)")
    paths.append(_save(fig, out / PLOT_NAMES[3]))

    if truth is not None:
        fig, axes = _figure(3, 2.4)
        for n in names:
            est = by_name[n]
            rows, x_true, _, _ = ev.truth_pairs(truth, est, options)
            dl_mm = (est.length_m[rows] - x_true[:, 3:6]) * 1e3
            for i, ax in enumerate(axes):
                ax.plot(*with_breaks(est.t_s[rows], dl_mm[:, i], est_gap_s), lw=0.8, color=colour[n], label=n)
        for i, ax in enumerate(axes):
            ax.axhline(0.0, color="black", lw=0.6)
            ax.set_ylabel(f"l{i + 1} error [mm]")
            ax.grid(alpha=0.3)
        _head(fig, axes[0], "Chamber length error against the twin's truth (estimate - truth)")
        axes[-1].set_xlabel("time [s]")
        paths.append(_save(fig, out / PLOT_NAMES[4]))
    return paths
