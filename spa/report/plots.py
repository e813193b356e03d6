"""PNG plots of an evaluation result (matplotlib, imported lazily)."""

from __future__ import annotations

import io
import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from estimation.estimate import Estimate
from estimation.evaluation import metrics as ev
from estimation.evaluation.metrics import EvaluateOptions, EvaluationError
from models.params import Params
from models.series import Series
from spa.report.tables import fmt

# Okabe & Ito's colour-blind-safe palette (Color Universal Design); one colour per method in every plot.
_COLOURS = {"static": "#E69F00", "static-eq47": "#CC79A7", "ekf": "#D55E00", "fixed-lag": "#0072B2",
            "batch": "#009E73"}
_MORE_COLOURS = ("#56B4E9", "#F0E442", "#000000")
CAMERA_COLOUR = "#9a9a9a"  # the measurement: light grey, drawn under the estimates
TRUTH_COLOUR = "#000000"  # the noise-free truth: a thin black line
SMOOTH_S = 0.5  # [s] the moving mean of the marker error and NEES over time
SCALE_RATIO = 4.0  # a method whose rms error is above this times the median method's gets left out of a shared scale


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


def _log_y(ax) -> None:
    """A log y-axis labelled in plain numbers (0.2, 0.5, 1, 2, not 2 x 10^-1)."""
    from matplotlib.ticker import FuncFormatter, LogLocator

    ax.set_yscale("log")
    plain = FuncFormatter(lambda v, _: f"{v:g}")
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_locator(LogLocator(base=10.0, subs=(2.0, 3.0, 5.0)))
    ax.yaxis.set_minor_formatter(plain)
    ax.tick_params(axis="y", which="minor", labelsize=7)


def save_png(fig, path: Path, dpi: float | None = None, quantize: bool = True) -> Path:
    """The figure as a PNG at ``path``, written atomically (:func:`spa.io.writer.write_file`: no partial plot
    is left); ``quantize``: 256 colours (a third of the size of the RGBA one, the same to the eye; fewer colours
    merge the shaded bands of different methods). Every report's plots are saved here; a one-line
    EvaluationError if the file cannot be written."""
    from spa.io.writer import write_file

    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    data = buffer.getvalue()
    if quantize:
        from PIL import Image  # matplotlib's own dependency

        image = Image.open(io.BytesIO(data)).convert("RGB").quantize(256, dither=Image.Dither.NONE)
        buffer = io.BytesIO()
        image.save(buffer, format="PNG", optimize=True)
        data = buffer.getvalue()
    try:
        write_file(path, data)
    except OSError as exc:
        raise EvaluationError(f"{path}: cannot write the plot ({exc.strerror or exc})") from None
    return path



def moving_mean(t_s, y, window_s: float) -> np.ndarray:
    """The mean of ``y`` (n,) over the samples within ``window_s / 2`` of each sample time ``t_s`` (n,)."""
    t_s, y = np.asarray(t_s, float), np.asarray(y, float)
    csum = np.concatenate([[0.0], np.cumsum(y)])
    lo = np.searchsorted(t_s, t_s - 0.5 * window_s, side="left")
    hi = np.searchsorted(t_s, t_s + 0.5 * window_s, side="right")
    return (csum[hi] - csum[lo]) / (hi - lo)


def on_scale(rms: dict[str, float]) -> tuple[list[str], list[str]]:
    """(kept, left out): the methods whose rms is at most :data:`SCALE_RATIO` times the median method's, so
    that one method many times worse than the others does not set a shared y-scale for them."""
    finite = [v for v in rms.values() if np.isfinite(v)]
    if not finite:
        return list(rms), []
    limit = SCALE_RATIO * float(np.median(finite))
    kept = [n for n, v in rms.items() if np.isfinite(v) and v <= limit]
    return kept, [n for n in rms if n not in kept]


def _left_out_note(left_out: list[str], rms: dict[str, float], unit: str) -> str:
    if not left_out:
        return ""
    return "; not shown (off this scale): " + ", ".join(f"{n} (rms {fmt(rms[n], 2)} {unit})" for n in left_out)


@dataclass
class ErrorTrack:
    """One method's signed error against the truth: times (n,) [s], error (n, k) and its standard deviation
    (n, k) from the estimate's covariance (None where the method has none), in the plotted unit."""

    t_s: np.ndarray
    error: np.ndarray
    sd: np.ndarray | None


def _error_grid(tracks: dict[str, ErrorTrack], colour, labels: list[str], unit: str, title: str, gap_s: float):
    """Rows = methods (on one scale, :func:`on_scale`), columns = components: the error and, where the method has
    a covariance, its +-2 sigma band (shaded); one y-scale for all panels."""
    rms = {n: float(np.sqrt(np.mean(tr.error**2))) if tr.error.size else np.nan for n, tr in tracks.items()}
    kept, left_out = on_scale(rms)
    kept = [n for n in kept if tracks[n].error.size]
    fig = _grid_figure(len(kept), len(labels))
    axes = fig.axes
    for r, n in enumerate(kept):
        tr = tracks[n]
        for c, label in enumerate(labels):
            ax = axes[r * len(labels) + c]
            if tr.sd is not None:
                tb, band = with_breaks(tr.t_s, 2.0 * tr.sd[:, c:c + 1], gap_s)
                ax.fill_between(tb, -band[:, 0], band[:, 0], color=colour[n], alpha=0.25, lw=0)
                for sign in (-1.0, 1.0):  # the edges over the error line, which may hide the shading
                    ax.plot(tb, sign * band[:, 0], lw=0.7, ls="--", color="0.15", zorder=4,
                            label="+-2 sigma (estimate's covariance)" if sign > 0 else None)
            ax.plot(*with_breaks(tr.t_s, tr.error[:, c], gap_s), lw=0.6, color=colour[n],
                    label=f"{n}: rms {fmt(float(np.sqrt(np.mean(tr.error[:, c] ** 2))), 3)} {unit}")
            ax.axhline(0.0, color="black", lw=0.5)
            ax.grid(alpha=0.3)
            ax.legend(loc="upper right", fontsize=7, framealpha=0.8)
            if r == 0:
                ax.set_title(label, fontsize=9)
            if c == 0:
                ax.set_ylabel(f"{n}\n[{unit}]")
            if r == len(kept) - 1:
                ax.set_xlabel("time [s]")
    # The scale of the bulk: a start-up transient (the first second's wide sigma) must not flatten the rest.
    reach = [float(np.nanpercentile(np.abs(tracks[n].error), 99.5)) for n in kept]
    for n in kept:
        sd = tracks[n].sd
        if sd is not None and np.any(np.isfinite(sd)):
            reach.append(float(np.nanpercentile(2.0 * sd, 99.5)))
    if reach and np.isfinite(max(reach)) and max(reach) > 0:
        axes[0].set_ylim(-1.15 * max(reach), 1.15 * max(reach))
    fig.suptitle(title + _left_out_note(left_out, rms, unit), fontsize=10)
    return fig


def _grid_figure(rows: int, cols: int):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(4.0 * cols, 1.9 * max(rows, 1) + 0.6), dpi=100, layout="constrained")
    fig.subplots(max(rows, 1), cols, sharex=True, sharey=True, squeeze=False)
    return fig


#: The files :func:`write_plots` writes (the last five only with truth; marker_error_xyz.png needs its
#: marker_position_m, the NEES plot a method with a covariance).
PLOT_NAMES = ("marker_error.png", "marker_xyz.png", "marker_error_box.png", "path_xy.png", "marker_error_xyz.png",
              "length_error.png", "pressure_error.png", "length_rate_error.png", "nees.png")


def write_plots(result: dict, camera: Series | None, truth: Series | None, estimates: list[Estimate],
                params: Params, out_dir, method_params: dict[str, Params] | None = None) -> list[Path]:
    """PNG plots of the evaluation in ``out_dir`` (created), each method in the same colour in every plot:
    marker error over time (log scale, moving mean; against the camera and the truth), x/y/z against the
    camera, a box plot of the error, the path from above and, with truth, the marker, chamber-length,
    pressure and length-rate errors with each estimate's +-2 sigma band, and the NEES over time against its
    chi-square band. Each method's marker comes from ``method_params[method]``, else ``params`` (as in
    ``evaluate``)."""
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
    true_marker = ev.truth_marker(truth)
    by_name = {e.method: e for e in estimates}
    names = [n for n in result["methods"] if n in by_name]
    colour = _colours(names)
    gap_s = max(2.0 * options.max_time_difference_s, 3.0 * float(np.median(np.diff(t_cam))) if t_cam.size > 1 else 0)
    est_gap_s = 2.0 * options.max_time_difference_s
    est_params = {n: (method_params or {}).get(n, params) for n in names}
    tracks = {n: ev.marker_track(by_name[n], est_params[n]) for n in names}
    pairs = {n: ev.marker_pairs(t_cam, p_cam, tracks[n], options) for n in names}
    errors_mm = {n: np.linalg.norm(at - cam, axis=1) * 1e3 for n, (_, cam, at) in pairs.items()}
    truth_errors_mm: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    if true_marker is not None:
        for n in names:
            t, marker = tracks[n]
            mask, at = ev.interpolate(t, *true_marker, options.max_time_difference_s)
            truth_errors_mm[n] = (t[mask], np.linalg.norm(marker[mask] - at, axis=1) * 1e3)
    paths = [_marker_error_plot(result, names, colour, pairs, errors_mm, truth_errors_mm, gap_s, est_gap_s,
                                out / PLOT_NAMES[0])]

    fig, axes = _figure(3, 2.4)
    for i, (ax, axis) in enumerate(zip(axes, "xyz", strict=True)):
        ax.plot(*with_breaks(t_cam, p_cam[:, i] * 1e3, gap_s), lw=2.5, color=CAMERA_COLOUR, label="camera", zorder=1)
        if true_marker is not None:
            ax.plot(*with_breaks(true_marker[0], true_marker[1][:, i] * 1e3, est_gap_s), lw=0.6, ls="--",
                    color=TRUTH_COLOUR, label="truth", zorder=4)
        for n in names:
            t, marker = tracks[n]
            ax.plot(*with_breaks(t, marker[:, i] * 1e3, est_gap_s), lw=0.8, color=colour[n], label=n, zorder=3)
        ax.set_ylabel(f"{axis} [mm]")
        ax.grid(alpha=0.3)
    _head(fig, axes[0], "Marker position, camera frame (the errors: marker_error_xyz.png)")
    axes[-1].set_xlabel("time [s]")
    paths.append(save_png(fig, out / PLOT_NAMES[1]))

    paths.append(_box_plot(names, colour, errors_mm, truth_errors_mm, out / PLOT_NAMES[2]))

    fig, (ax,) = _figure(height=6.5, width=7.5)
    ax.plot(*with_breaks(t_cam, p_cam[:, :2] * 1e3, gap_s)[1].T, lw=2.5, color=CAMERA_COLOUR, label="camera",
            zorder=1)
    if true_marker is not None:
        ax.plot(*with_breaks(true_marker[0], true_marker[1][:, :2] * 1e3, est_gap_s)[1].T, lw=0.6, ls="--",
                color=TRUTH_COLOUR, label="truth", zorder=4)
    for n in names:
        t, marker = tracks[n]
        ax.plot(*with_breaks(t, marker[:, :2] * 1e3, est_gap_s)[1].T, lw=0.8, color=colour[n], label=n, zorder=3)
    ax.set(xlabel="x [mm]", ylabel="y [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    _head(fig, ax, "Marker path seen from above (camera frame)")
    paths.append(save_png(fig, out / PLOT_NAMES[3]))

    if truth is None:
        return paths
    if true_marker is not None:
        marker_tracks = {}
        for n in names:
            t, marker = tracks[n]
            mask, at = ev.interpolate(t, *true_marker, options.max_time_difference_s)
            cov = by_name[n].marker_with_covariance(est_params[n])[1][ev.usable_rows(by_name[n])][mask]
            marker_tracks[n] = ErrorTrack(t[mask], (marker[mask] - at) * 1e3, _sd(cov, 1e3))
        paths.append(save_png(_error_grid(marker_tracks, colour, ["x", "y", "z"], "mm",
                                       "Marker position error against the truth (estimate - truth), camera frame",
                                       est_gap_s), out / PLOT_NAMES[4]))
    state = {}
    for n in names:
        est = by_name[n]
        rows, x_true, _, _ = ev.truth_pairs(truth, est, options)
        state[n] = (est.t_s[rows], est.x[rows] - x_true, est.cov[rows])
    for name, part, scale, unit, what in ((PLOT_NAMES[5], slice(3, 6), 1e3, "mm", "Chamber length"),
                                          (PLOT_NAMES[6], slice(0, 3), 1e-3, "kPa", "Chamber pressure"),
                                          (PLOT_NAMES[7], slice(6, 9), 1e3, "mm/s", "Chamber length rate")):
        err_tracks = {n: ErrorTrack(t, e[:, part] * scale, _sd(c[:, part, part], scale))
                      for n, (t, e, c) in state.items() if np.all(np.isfinite(e[:, part]))}
        if err_tracks:
            labels = [f"chamber {i}" for i in (1, 2, 3)]
            paths.append(save_png(_error_grid(err_tracks, colour, labels, unit,
                                           f"{what} error against the twin's truth (estimate - truth)", est_gap_s),
                               out / name))
    nees_plot = _nees_plot(result, names, colour, state, est_gap_s)
    if nees_plot is not None:
        paths.append(save_png(nees_plot, out / PLOT_NAMES[8]))
    return paths


def _sd(cov, scale: float) -> np.ndarray | None:
    """The standard deviations (n, k) of covariances (n, k, k) times ``scale``; None if none is finite."""
    var = np.diagonal(cov, axis1=-2, axis2=-1)
    if not np.any(np.isfinite(var)):
        return None
    return np.sqrt(np.where(var > 0, var, np.nan)) * scale


def _marker_error_plot(result, names, colour, pairs, errors_mm, truth_errors_mm, gap_s, est_gap_s, path):
    """The marker error over time, log scale, as a moving mean: against the camera and (with it) the truth."""
    panels = [("camera", {n: (pairs[n][0], errors_mm[n]) for n in names}, "marker_error_mm", gap_s)]
    if truth_errors_mm:
        panels.append(("truth", truth_errors_mm, "marker_error_vs_truth_at_estimate_times_mm", est_gap_s))
    fig, axes = _figure(len(panels), 3.2)
    for ax, (what, series, field, gap) in zip(axes, panels, strict=True):
        for n in names:
            t, e = series[n]
            if e.size:
                ax.plot(*with_breaks(t, moving_mean(t, e, SMOOTH_S), gap), lw=1.2, color=colour[n],
                        label=f"{n} (mean {fmt(result['methods'][n][field]['mean'], 3)} mm)")
        _log_y(ax)
        ax.set_ylabel(f"against the {what} [mm]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, frameon=False,
                  title=f"against the {what}", title_fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"Marker position error, {SMOOTH_S:g} s moving mean (log scale)")
    return save_png(fig, path)


def _box_plot(names, colour, errors_mm, truth_errors_mm, path):
    """Boxes of the marker error per method on a log scale: against the camera (filled) and the truth (hatched)."""
    fig, (ax,) = _figure(height=4.2)
    shown = [n for n in names if errors_mm[n].size]
    groups: list[tuple[str, dict, dict]] = [("camera", errors_mm, {"alpha": 0.7})]
    if truth_errors_mm:
        groups.append(("truth", {n: truth_errors_mm[n][1] for n in shown}, {"alpha": 0.3, "hatch": "///"}))
    width = 0.8 / len(groups)
    for g, (what, errors, style) in enumerate(groups):
        data = [np.maximum(errors[n], 1e-4) for n in shown]  # a zero error has no place on a log axis
        pos = np.arange(len(shown)) + (g - (len(groups) - 1) / 2) * width
        box = ax.boxplot(data, positions=pos, widths=0.9 * width, whis=(5, 95), showfliers=False, showmeans=True,
                         patch_artist=True, medianprops={"color": "black"},
                         meanprops={"marker": "D", "markerfacecolor": "white", "markeredgecolor": "black"})
        for patch, n in zip(box["boxes"], shown, strict=True):
            patch.set(facecolor=colour[n], **style)
        box["boxes"][0].set_label(f"against the {what}")
    ax.set_xticks(np.arange(len(shown)), shown)
    _log_y(ax)
    ax.set(ylabel="marker error [mm]")
    ax.grid(alpha=0.3, axis="y", which="both")
    if len(groups) > 1:
        ax.legend(loc="upper right", fontsize=8)
    _head(fig, None, "Marker error per method, log scale (box: quartiles, whiskers: 5-95 %, diamond: mean)")
    return save_png(fig, path)


def _nees_plot(result, names, colour, state, gap_s):
    """NEES of the lengths (d = 3) and of the state (d = 9) over time: each method's moving mean, the
    chi-square 95 % band of one sample (grey) and its expectation d (dashed); log scale."""
    with_cov = [n for n in names if (result["methods"][n]["nees"] or {}).get("length")]
    if not with_cov:
        return None
    fig, axes = _figure(2, 3.0)
    tail = (1.0 - result["options"]["confidence"]) / 2.0
    for ax, (kind, part, dof, what) in zip(axes, (("length", slice(3, 6), 3, "3 lengths"),
                                                  ("state", slice(0, 9), 9, "9 states (p, l, l')")), strict=True):
        lo, hi = stats.chi2.ppf([tail, 1.0 - tail], dof)
        ax.axhspan(lo, hi, color="0.85", lw=0, label=f"one sample's {round(100 * (1 - 2 * tail))} % band")
        ax.axhline(dof, color="black", ls="--", lw=0.8, label=f"expectation d = {dof}")
        for n in with_cov:
            summary = result["methods"][n]["nees"].get(kind)
            if not summary:
                continue
            t, e, c = state[n]
            values = ev.nees(e[:, part], c[:, part, part])
            ok = np.isfinite(values)
            b_lo, b_hi = summary["mean_band"]
            ax.plot(*with_breaks(t[ok], moving_mean(t[ok], values[ok], SMOOTH_S), gap_s), lw=1.0, color=colour[n],
                    label=f"{n}: mean {fmt(summary['mean'], 2)} [{fmt(b_lo, 2)}, {fmt(b_hi, 2)}] "
                          f"{'ok' if summary['consistent'] else 'outside'}")
        _log_y(ax)
        ax.set_ylabel(f"NEES, d = {dof} [-]")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=8, frameon=False,
                  title=f"{what}; mean [band of the mean]",
                  title_fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"NEES against the twin's truth, {SMOOTH_S:g} s moving mean (log scale)")
    return fig
