"""Accuracy of estimates against the camera and the twin's truth: metrics, plots, a markdown report.

Design 1, job 3 (``spa evaluate``): the marker position error of each method against ``/camera/marker``
in the style of evo (rmse, mean, median, std, min, max, n; std is the population std, as in evo), with
the paper's figures beside ours; and, where the log has ``/truth/state`` (twin logs only), chamber-length,
angle and arc-length errors and the consistency of the estimated covariances (NEES, design 8).

Association. Each camera sample taken at ``t_cam`` is compared with the estimate's marker position
(Eq. 45-46 from the estimated lengths) linearly interpolated at ``t_cam - camera_latency_s``. It is
compared only if it lies between two consecutive usable estimate samples at most
``2 max_time_difference_s`` apart: then the nearest estimate sample is within
``max_time_difference_s``, no gap is bridged, and nothing is extrapolated beyond an estimate's ends.
Estimate rows with non-finite lengths are not usable (they open a gap). The truth is interpolated to
the estimate times by the same rule (its ``phi``/``theta`` through the bending vector, so the phi
wrap at 0 = 2 pi does not smear).

NEES. ``e^T P^-1 e`` of the chamber lengths (d = 3) and, where the full covariance is finite, of the
9-vector ``(p, l, l')`` (d = 9), against the truth at the estimate times. Consecutive 200 Hz samples
are strongly correlated, so the band of the MEAN NEES is not ``chi2(N d)/N``: the samples are
thinned to ``N_ind = floor(N / tau)`` independent ones, with ``tau`` the integrated autocorrelation
time of the NEES series (Sokal's automatic window, ``M >= 5 tau(M)``; the estimator emcee uses), and
the band is ``chi2(N_ind d)/N_ind``. The mean itself is taken over all N samples (it is no less exact
than the mean of a thinned subset, so the band stays honest). ``consistent`` = mean inside that band.
"""

from __future__ import annotations

import io
import itertools
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from estimation.estimate import Estimate
from models import pcc
from models.params import Params
from models.series import Series

METHOD_ORDER = ("static", "static-eq47", "ekf", "fixed-lag", "batch")

# The paper's marker errors against the camera (static inverse model with the IMU, Sec. 3.1).
PAPER = {
    "identification": {"experiment": "identification (pressure steps)", "scenario": "identification",
                       "method": "static inverse + IMU", "mean_mm": 1.6, "std_mm": 0.9,
                       "source": "Sec. 4.2.2"},
    "validation": {"experiment": "validation (sine pressures)", "scenario": "validation-sine",
                   "method": "static inverse + IMU", "mean_mm": 4.1, "std_mm": 0.9,
                   "source": "Sec. 4.2.2, Fig. 3"},
    "controller_test": {"experiment": "controller test (PCC steps), reconstruction vs camera",
                        "scenario": "pcc-steps", "method": "static inverse + IMU", "mean_mm": 1.9,
                        "std_mm": 2.2, "source": "Sec. 5.2, Fig. 9"},
    "controller_test_conclusion": {"experiment": "the same, as the conclusion quotes it", "scenario": "pcc-steps",
                                   "method": "static inverse + IMU", "mean_mm": 2.2, "std_mm": 1.9,
                                   "source": "Sec. 6 (mean and sd swapped against Sec. 5.2)"},
}

_COLOURS = {"static": "#d62728", "static-eq47": "#ff7f0e", "ekf": "#9467bd", "fixed-lag": "#1f77b4",
            "batch": "#2ca02c"}
_MORE_COLOURS = ("#8c564b", "#e377c2", "#17becf", "#bcbd22", "#7f7f7f")
_TRUTH_FIELDS = ("pressure_pa", "length_m", "length_rate_m_s", "arc_length_m", "phi_rad", "theta_rad")


class EvaluationError(ValueError):
    """Input that cannot be evaluated: the message is one line for the user."""


@dataclass(frozen=True)
class EvaluateOptions:
    """How samples are associated and judged (the result records them)."""

    max_time_difference_s: float = 0.02  # nearest estimate sample at most this far from a camera sample
    camera_latency_s: float = 0.0  # subtracted from the camera sample times before association
    phi_min_theta_deg: float = 2.0  # phi errors only where the true theta exceeds this
    confidence: float = 0.95  # of the NEES bands

    def check(self) -> None:
        if not (math.isfinite(self.max_time_difference_s) and self.max_time_difference_s > 0):
            raise EvaluationError(f"max_time_difference_s must be > 0, got {self.max_time_difference_s}")
        if not math.isfinite(self.camera_latency_s):
            raise EvaluationError(f"camera_latency_s must be finite, got {self.camera_latency_s}")
        if not (math.isfinite(self.phi_min_theta_deg) and self.phi_min_theta_deg >= 0):
            raise EvaluationError(f"phi_min_theta_deg must be >= 0, got {self.phi_min_theta_deg}")
        if not 0 < self.confidence < 1:
            raise EvaluationError(f"confidence must be in (0, 1), got {self.confidence}")


# --- association ------------------------------------------------------------------------------------


def interpolate(t_query_s, t_ref_s, values, max_time_difference_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``values`` (M, ...) sampled at strictly increasing ``t_ref_s`` (M,), linearly interpolated at
    ``t_query_s`` (K,): ``(mask (K,), values (mask.sum(), ...))``. A query is kept only inside an
    interval between neighbours at most ``2 max_time_difference_s`` long (module docstring)."""
    t_query_s, t_ref_s = np.asarray(t_query_s, float), np.asarray(t_ref_s, float)
    values = np.asarray(values, float)
    if t_ref_s.size < 2:
        return np.zeros(t_query_s.size, bool), values[:0]

    def bracket(side):
        lo = np.clip(np.searchsorted(t_ref_s, t_query_s, side=side), 1, t_ref_s.size - 1) - 1
        t_lo, t_hi = t_ref_s[lo], t_ref_s[lo + 1]
        return lo, (t_query_s >= t_lo) & (t_query_s <= t_hi) & (t_hi - t_lo <= 2.0 * max_time_difference_s)

    # A query on a sample time belongs to both intervals beside it; either may be the short one.
    lo_right, ok_right = bracket("right")
    lo_left, ok_left = bracket("left")
    mask = ok_right | ok_left
    lo = np.where(ok_right, lo_right, lo_left)[mask]
    w = (t_query_s[mask] - t_ref_s[lo]) / (t_ref_s[lo + 1] - t_ref_s[lo])
    w = w.reshape((-1,) + (1,) * (values.ndim - 1))
    return mask, (1.0 - w) * values[lo] + w * values[lo + 1]


def _usable(est: Estimate) -> np.ndarray:
    """Rows of ``est`` with finite time and lengths, after checking the times increase."""
    ok = np.isfinite(est.t_s) & np.all(np.isfinite(est.length_m), axis=1)
    if np.any(np.diff(est.t_s[ok]) <= 0):
        raise EvaluationError(f"estimate {est.method!r}: sample times are not strictly increasing")
    return ok


def _camera(camera: Series | None) -> tuple[np.ndarray, np.ndarray]:
    """Finite camera samples: times (K,) [s] and cam_p_marker (K, 3) [m]."""
    if camera is None or len(camera) == 0:
        raise EvaluationError("the log has no /camera/marker samples: nothing to compare the estimates with")
    try:
        p = camera.vector("position_m")
    except KeyError:
        raise EvaluationError("the /camera/marker channel has no position_m.x/.y/.z fields") from None
    ok = np.isfinite(camera.sample_time_s) & np.all(np.isfinite(p), axis=1)
    if not ok.any():
        raise EvaluationError("the log's /camera/marker samples are all non-finite: nothing to compare with")
    return camera.sample_time_s[ok], p[ok]


def _marker_track(est: Estimate, params: Params) -> tuple[np.ndarray, np.ndarray]:
    """The usable estimate times (n,) [s] and cam_p_marker (n, 3) [m] there (Eq. 45-46)."""
    ok = _usable(est)
    return est.t_s[ok], pcc.marker_position(est.q(params)[ok], params.geometry)


def _marker_pairs(t_cam, p_cam, est: Estimate, params: Params, options: EvaluateOptions):
    """Camera times, camera positions and the estimate's positions (all [s], [m]) of the associated samples."""
    mask, p_est = interpolate(t_cam - options.camera_latency_s, *_marker_track(est, params),
                              options.max_time_difference_s)
    return t_cam[mask], p_cam[mask], p_est


def _check_truth(truth: Series | None) -> Series | None:
    if truth is None or len(truth) == 0:
        return None
    missing = [f for f in _TRUTH_FIELDS if f not in truth.fields]
    if missing:
        raise EvaluationError(f"the /truth/state channel lacks the field {missing[0]!r}")
    if np.any(np.diff(truth.sample_time_s) <= 0):
        raise EvaluationError("the /truth/state sample times are not strictly increasing")
    return truth


def _truth_pairs(truth: Series, est: Estimate, options: EvaluateOptions):
    """The estimate's usable rows with truth, and the truth there: ``(rows (n,), x_true (n, 9), kappa_true (n, 2),
    arc_true (n,))``."""
    f = truth.fields
    kappa = pcc.kappa_from_phi_theta(f["phi_rad"], f["theta_rad"])
    packed = np.column_stack([f["pressure_pa"], f["length_m"], f["length_rate_m_s"], kappa, f["arc_length_m"]])
    rows = np.flatnonzero(_usable(est))
    mask, at = interpolate(est.t_s[rows], truth.sample_time_s, packed, options.max_time_difference_s)
    return rows[mask], at[:, :9], at[:, 9:11], at[:, 11]


# --- statistics -------------------------------------------------------------------------------------


def _num(value) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


def _distance_stats(d) -> dict:
    """evo's statistics of non-negative errors (population std)."""
    d = np.asarray(d, float)
    if d.size == 0:
        return {"rmse": None, "mean": None, "median": None, "std": None, "min": None, "max": None, "n": 0}
    return {"rmse": _num(np.sqrt(np.mean(d * d))), "mean": _num(d.mean()), "median": _num(np.median(d)),
            "std": _num(d.std()), "min": _num(d.min()), "max": _num(d.max()), "n": int(d.size)}


def _signed_stats(e) -> dict:
    """rmse, mean (signed), std, mean |e|, max |e| and n of signed errors."""
    e = np.asarray(e, float)
    if e.size == 0:
        return {"rmse": None, "mean": None, "std": None, "mean_abs": None, "max_abs": None, "n": 0}
    a = np.abs(e)
    return {"rmse": _num(np.sqrt(np.mean(e * e))), "mean": _num(e.mean()), "std": _num(e.std()),
            "mean_abs": _num(a.mean()), "max_abs": _num(a.max()), "n": int(e.size)}


def nees(error, cov) -> np.ndarray:
    """``e^T P^-1 e`` (N,) for errors (N, d) and covariances (N, d, d); NaN where P is not finite or not
    positive definite. Solved on the correlation matrix, since the units differ by orders (Pa, m)."""
    error, cov = np.asarray(error, float), np.asarray(cov, float)
    out = np.full(error.shape[0], np.nan)
    var = np.diagonal(cov, axis1=-2, axis2=-1)
    ok = np.all(np.isfinite(error), axis=1) & np.all(np.isfinite(cov), axis=(1, 2)) & np.all(var > 0, axis=1)
    if not ok.any():
        return out
    sd = np.sqrt(var[ok])
    corr = cov[ok] / (sd[:, :, None] * sd[:, None, :])
    w, v = np.linalg.eigh(corr)
    y = np.einsum("nij,ni->nj", v, error[ok] / sd)
    value = np.sum(y * y / np.where(w > 0, w, 1.0), axis=1)
    out[np.flatnonzero(ok)] = np.where(w.min(axis=1) > 1e-12, value, np.nan)
    return out


def integrated_time(x, window_factor: float = 5.0) -> float:
    """Integrated autocorrelation time [samples] ``tau = 1 + 2 sum_k rho_k`` of the series x (N,), summed up
    to Sokal's automatic window, the smallest M with ``M >= window_factor tau(M)``; at least 1."""
    x = np.asarray(x, float) - np.mean(x)
    n = x.size
    if n < 2 or not np.any(x):
        return 1.0
    size = 1 << (2 * n - 1).bit_length()
    f = np.fft.rfft(x, size)
    acf = np.fft.irfft(f * np.conj(f), size)[:n]
    taus = 2.0 * np.cumsum(acf / acf[0]) - 1.0
    inside = np.arange(n) >= window_factor * taus
    return max(1.0, float(taus[np.argmax(inside) if inside.any() else n - 1]))


def _nees_summary(error, cov, t_s, confidence: float) -> dict | None:
    """Mean NEES of errors (n, d) with covariances (n, d, d) at times t_s (n,), its band and the verdict;
    None if no sample has a usable covariance."""
    values = nees(error, cov)
    ok = np.isfinite(values)
    rejected = int(np.count_nonzero(np.all(np.isfinite(cov), axis=(1, 2)) & ~ok))
    values, t_s, dof = values[ok], t_s[ok], error.shape[1]
    if values.size == 0:
        return None
    tail = (1.0 - confidence) / 2.0
    tau = integrated_time(values)
    n_ind = max(1, int(values.size / tau))
    mean = float(values.mean())
    lo, hi = stats.chi2.ppf([tail, 1.0 - tail], n_ind * dof) / n_ind
    s_lo, s_hi = stats.chi2.ppf([tail, 1.0 - tail], dof)
    dt = float(np.median(np.diff(t_s))) if t_s.size > 1 else 0.0
    return {"dof": dof, "n": int(values.size), "mean": _num(mean), "median": _num(np.median(values)),
            "decorrelation_time_s": _num(tau * dt), "independent_samples": n_ind,
            "mean_band": [_num(lo), _num(hi)], "consistent": bool(lo <= mean <= hi),
            "sample_band": [_num(s_lo), _num(s_hi)],
            "fraction_in_sample_band": _num(np.mean((values >= s_lo) & (values <= s_hi))),
            "not_positive_definite": rejected}


def _truth_metrics(truth: Series, est: Estimate, params: Params, options: EvaluateOptions) -> dict:
    rows, x_true, kappa_true, arc_true = _truth_pairs(truth, est, options)
    q = est.q(params)[rows]
    dl_mm = (est.length_m[rows] - x_true[:, 3:6]) * 1e3
    length = {f"chamber_{i + 1}": _signed_stats(dl_mm[:, i]) for i in range(3)}
    length["overall"] = _signed_stats(dl_mm.ravel())
    length["arc_length"] = _signed_stats((q[:, 0] - arc_true) * 1e3)
    phi, theta = pcc.phi_theta(q[:, 1:])
    phi_true, theta_true = pcc.phi_theta(kappa_true)
    bent = theta_true > math.radians(options.phi_min_theta_deg)
    dphi = np.mod(phi[bent] - phi_true[bent] + np.pi, 2.0 * np.pi) - np.pi
    angle = {"theta": _signed_stats(np.degrees(theta - theta_true)), "phi": _signed_stats(np.degrees(dphi)),
             "phi_min_theta_deg": options.phi_min_theta_deg}
    result = {"length_error_mm": length, "angle_error_deg": angle, "nees": None}
    cov = est.cov[rows]
    err = est.x[rows] - x_true
    t = est.t_s[rows]
    length_nees = _nees_summary(err[:, 3:6], cov[:, 3:6, 3:6], t, options.confidence)
    if length_nees is not None:
        result["nees"] = {"length": length_nees, "state": _nees_summary(err, cov, t, options.confidence)}
    return result


def _ordered(estimates: list[Estimate]) -> list[Estimate]:
    names = [e.method for e in estimates]
    for name in names:
        if names.count(name) > 1:
            raise EvaluationError(f"two estimates are both named {name!r}")
    rank = {m: i for i, m in enumerate(METHOD_ORDER)}
    return sorted(estimates, key=lambda e: (rank.get(e.method, len(rank)), names.index(e.method)))


def _span(t) -> list[float] | None:
    return [float(t[0]), float(t[-1])] if len(t) else None


def evaluate(camera: Series | None, truth: Series | None, estimates: list[Estimate], params: Params,
             options: EvaluateOptions = EvaluateOptions()) -> dict:
    """Every method's marker error against the camera and, where ``truth`` is given, its length, angle and
    arc-length errors and NEES (module docstring: association, NEES band).

    Returns a JSON-serialisable dict, undefined numbers None: ``camera_samples``, ``camera_span_s``,
    ``truth_samples``, ``options``, ``paper`` (:data:`PAPER`) and ``methods`` (ordered as
    :data:`METHOD_ORDER`, then the others as given), each with ``samples``, ``span_s``, ``associated``
    (n, fraction of the camera samples, span), ``marker_error_mm`` (rmse, mean, median, std, min, max, n),
    ``marker_error_axis_mm`` (x/y/z: rmse, mean, std of estimate - camera) and, None without truth,
    ``length_error_mm`` (chamber_1..3, overall, arc_length), ``angle_error_deg`` (theta, phi) and ``nees``
    (length, state; None for a method without covariance).
    """
    options.check()
    t_cam, p_cam = _camera(camera)
    truth = _check_truth(truth)
    if not estimates:
        raise EvaluationError("no estimates to evaluate: give a log with /estimate/<method>/state channels")
    for est in estimates:
        if est.x.shape != (len(est), 9) or est.cov.shape != (len(est), 9, 9):
            raise EvaluationError(f"estimate {est.method!r}: x {est.x.shape} and cov {est.cov.shape} do not match "
                                  f"{len(est)} samples of 9 states")
    methods = {}
    for est in _ordered(estimates):
        t, cam, at = _marker_pairs(t_cam, p_cam, est, params, options)
        err_mm = (at - cam) * 1e3
        entry = {
            "samples": len(est), "span_s": _span(est.t_s[np.isfinite(est.t_s)]),
            "associated": {"n": int(t.size), "fraction": t.size / t_cam.size, "span_s": _span(t)},
            "marker_error_mm": _distance_stats(np.linalg.norm(err_mm, axis=1)),
            "marker_error_axis_mm": {a: {k: v for k, v in _signed_stats(err_mm[:, i]).items()
                                         if k in ("rmse", "mean", "std")} for i, a in enumerate("xyz")},
            "length_error_mm": None, "angle_error_deg": None, "nees": None,
        }
        if truth is not None:
            entry.update(_truth_metrics(truth, est, params, options))
        methods[est.method] = entry
    if not any(m["associated"]["n"] for m in methods.values()):
        raise EvaluationError(f"no camera sample lies within {options.max_time_difference_s} s of an estimate: "
                              "the camera and the estimates do not overlap in time")
    return {"camera_samples": int(t_cam.size), "camera_span_s": _span(t_cam),
            "truth_samples": 0 if truth is None else len(truth), "options": asdict(options),
            "methods": methods, "paper": PAPER}


# --- tables ------------------------------------------------------------------------------------------


def _fmt(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}f}"


def _band(summary: dict) -> str:
    lo, hi = summary["mean_band"]
    return f"{_fmt(summary['mean'], 2)} [{_fmt(lo, 2)}, {_fmt(hi, 2)}]"


_STATS = ("rmse", "mean", "median", "std", "min", "max", "n")


def _marker_rows(result: dict) -> list[list[str]]:
    return [[name] + [_fmt(m["marker_error_mm"][k]) for k in _STATS] for name, m in result["methods"].items()]


def _truth_rows(result: dict) -> list[list[str]]:
    rows = []
    for name, m in result["methods"].items():
        if m["length_error_mm"] is None:
            continue
        le, ae, ne = m["length_error_mm"], m["angle_error_deg"], m["nees"] or {}
        length, state = ne.get("length"), ne.get("state")
        rows.append([name, *(_fmt(le[f"chamber_{i}"]["rmse"]) for i in (1, 2, 3)), _fmt(le["overall"]["rmse"]),
                     _fmt(le["overall"]["mean_abs"]), _fmt(le["arc_length"]["rmse"]), _fmt(ae["theta"]["rmse"], 2),
                     _fmt(ae["phi"]["rmse"], 2), _band(length) if length else "-",
                     _fmt(length["consistent"]) if length else "-", _band(state) if state else "-",
                     _fmt(state["consistent"]) if state else "-"])
    return rows


_TRUTH_HEADER = ["method", "l1 rmse mm", "l2 rmse mm", "l3 rmse mm", "l rmse mm", "l mean abs mm", "l_a rmse mm",
                 "theta rmse deg", "phi rmse deg", "NEES(l) mean [band]", "ok", "NEES(x) mean [band]", "ok"]


def _text_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths)))
             for r in [header, *rows]]
    return "\n".join(lines)


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return cell == "-"
    return True


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table; columns of numbers are right-aligned."""
    align = ["---:" if rows and all(_is_number(r[i]) for r in rows) else ":---" for i in range(len(header))]
    return "\n".join(["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in [header, align, *rows]])


def _data_line(result: dict) -> str:
    t0, t1 = result["camera_span_s"]
    o = result["options"]
    return (f"{result['camera_samples']} camera samples over {t0:.2f}-{t1:.2f} s ({t1 - t0:.1f} s); camera latency "
            f"{o['camera_latency_s'] * 1e3:.1f} ms subtracted; estimates within "
            f"{o['max_time_difference_s'] * 1e3:.0f} ms")


def format_table(result: dict) -> str:
    """The human-readable tables ``spa evaluate`` prints."""
    parts = [_data_line(result), "", "marker error against the camera [mm]",
             _text_table(["method", *_STATS], _marker_rows(result))]
    truth_rows = _truth_rows(result)
    if truth_rows:
        conf = round(result["options"]["confidence"] * 100)
        parts += ["", f"against the twin's truth (NEES: mean [{conf} % band of the mean], d = 3 lengths, 9 states)",
                  _text_table(_TRUTH_HEADER, truth_rows)]
    return "\n".join(parts)


# --- plots -------------------------------------------------------------------------------------------


def _colours(names) -> dict[str, str]:
    """The fixed colour of each known method; the others in turn from a second palette."""
    extra = itertools.cycle(_MORE_COLOURS)
    return {n: _COLOURS[n] if n in _COLOURS else next(extra) for n in names}


_PLOT_BINS = 500  # a 10-inch plot at 100 dpi is ~850 pixels wide


def _envelope(y) -> np.ndarray:
    """Indices of the samples of ``y`` (n,) at the minimum and maximum of each of ``_PLOT_BINS`` bins, in
    order: the line looks the same as with every sample, at a fraction of the points and file size."""
    n = y.size
    width = -(-n // _PLOT_BINS)
    if width <= 2:
        return np.arange(n)
    bins = -(-n // width)
    padded = np.concatenate([y, np.full(bins * width - n, y[-1])]).reshape(bins, width)
    start = np.arange(bins) * width
    picks = np.concatenate([start + np.argmin(padded, axis=1), start + np.argmax(padded, axis=1), [0, n - 1]])
    return np.unique(np.minimum(picks, n - 1))


def _with_breaks(t, y, max_gap_s: float):
    """t, y (n,) or (n, k) for plotting: ~2-4 ``_PLOT_BINS`` points at most (the envelope for (n,), every m-th
    sample for (n, k)), and a NaN row at every gap longer than ``max_gap_s``, so lines do not bridge it."""
    t, y = np.asarray(t, float), np.asarray(y, float)
    if not t.size:
        return t, y
    gap_after = np.flatnonzero(np.diff(t) > max_gap_s)
    keep = _envelope(y) if y.ndim == 1 else np.arange(0, t.size, max(1, t.size // (4 * _PLOT_BINS)))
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


def write_plots(result: dict, camera: Series | None, truth: Series | None, estimates: list[Estimate],
                params: Params, out_dir) -> list[Path]:
    """PNG plots of the evaluation in ``out_dir`` (created): marker error over time, x/y/z against the camera,
    a box plot of the error, the path from above and, with truth, the chamber-length error over time."""
    options = EvaluateOptions(**result["options"])
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        raise EvaluationError(f"{out}: exists and is not a directory") from None
    except OSError as exc:
        raise EvaluationError(f"{out}: cannot create the plot directory ({exc.strerror})") from None
    t_cam, p_cam = _camera(camera)
    truth = _check_truth(truth)
    by_name = {e.method: e for e in estimates}
    names = [n for n in result["methods"] if n in by_name]
    colour = _colours(names)
    gap_s = max(2.0 * options.max_time_difference_s, 3.0 * float(np.median(np.diff(t_cam))) if t_cam.size > 1 else 0)
    est_gap_s = 2.0 * options.max_time_difference_s
    tracks = {n: _marker_track(by_name[n], params) for n in names}
    pairs = {n: _marker_pairs(t_cam, p_cam, by_name[n], params, options) for n in names}
    errors_mm = {n: np.linalg.norm(at - cam, axis=1) * 1e3 for n, (_, cam, at) in pairs.items()}
    paths = []

    fig, (ax,) = _figure()
    for n in names:
        ax.plot(*_with_breaks(pairs[n][0], errors_mm[n], gap_s), lw=0.8, color=colour[n],
                label=f"{n} (mean {_fmt(result['methods'][n]['marker_error_mm']['mean'], 2)} mm)")
    ax.set(xlabel="camera sample time [s]", ylabel="marker error [mm]", ylim=(0, None))
    ax.grid(alpha=0.3)
    _head(fig, ax, "Marker position error against the camera")
    paths.append(_save(fig, out / "marker_error.png"))

    fig, axes = _figure(3, 2.4)
    for i, (ax, axis) in enumerate(zip(axes, "xyz")):
        ax.plot(*_with_breaks(t_cam, p_cam[:, i] * 1e3, gap_s), lw=1.0, color="black", label="camera", zorder=5)
        for n in names:
            t, marker = tracks[n]
            ax.plot(*_with_breaks(t, marker[:, i] * 1e3, est_gap_s), lw=0.8, color=colour[n], label=n)
        ax.set_ylabel(f"{axis} [mm]")
        ax.grid(alpha=0.3)
    _head(fig, axes[0], "Marker position, camera frame")
    axes[-1].set_xlabel("time [s]")
    paths.append(_save(fig, out / "marker_xyz.png"))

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
    paths.append(_save(fig, out / "marker_error_box.png"))

    fig, (ax,) = _figure(height=6.5, width=7.5)
    ax.plot(*_with_breaks(t_cam, p_cam[:, :2] * 1e3, gap_s)[1].T, lw=1.0, color="black", label="camera", zorder=5)
    for n in names:
        t, marker = tracks[n]
        ax.plot(*_with_breaks(t, marker[:, :2] * 1e3, est_gap_s)[1].T, lw=0.8, color=colour[n], label=n)
    ax.set(xlabel="x [mm]", ylabel="y [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    _head(fig, ax, "Marker path seen from above (camera frame)")
    paths.append(_save(fig, out / "path_xy.png"))

    if truth is not None:
        fig, axes = _figure(3, 2.4)
        for n in names:
            est = by_name[n]
            rows, x_true, _, _ = _truth_pairs(truth, est, options)
            dl_mm = (est.length_m[rows] - x_true[:, 3:6]) * 1e3
            for i, ax in enumerate(axes):
                ax.plot(*_with_breaks(est.t_s[rows], dl_mm[:, i], est_gap_s), lw=0.8, color=colour[n], label=n)
        for i, ax in enumerate(axes):
            ax.axhline(0.0, color="black", lw=0.6)
            ax.set_ylabel(f"l{i + 1} error [mm]")
            ax.grid(alpha=0.3)
        _head(fig, axes[0], "Chamber length error against the twin's truth (estimate - truth)")
        axes[-1].set_xlabel("time [s]")
        paths.append(_save(fig, out / "length_error.png"))
    return paths


# --- report ------------------------------------------------------------------------------------------


def write_report(result: dict, path, plot_paths: list[Path], title: str = "Estimation accuracy") -> None:
    """A markdown report at ``path``: the data, the marker-error table, the paper's figures beside ours, the
    truth-based table and the plots (linked relative to the report)."""
    path = Path(path)
    o = result["options"]
    axis_rows = [[n] + [_fmt(m["marker_error_axis_mm"][a][k]) for a in "xyz" for k in ("rmse", "mean", "std")]
                 for n, m in result["methods"].items()]
    truth = f"/truth/state, {result['truth_samples']} samples" if result["truth_samples"] else "none (not a twin log)"
    lines = [f"# {title}", "", "## Data", "",
             f"- {_data_line(result)}.",
             f"- Truth: {truth}.",
             "- Association: the estimate's marker interpolated at each camera sample, only between estimate samples "
             f"at most {2 * o['max_time_difference_s'] * 1e3:.0f} ms apart (gaps are not bridged).", "",
             "## Marker error against the camera [mm]", "",
             _md_table(["method", *_STATS], _marker_rows(result)), "",
             "Per axis (estimate - camera; rmse / mean / std):", "",
             _md_table(["method"] + [f"{a} {k}" for a in "xyz" for k in ("rmse", "mean", "std")], axis_rows), "",
             "## The paper's figures beside ours", "",
             "The paper reports mean and standard deviation of the marker error of the static inverse model with "
             "the IMU against the camera (its only estimator).", ""]
    paper_rows = [[f"paper, {p['source']}", p["experiment"], p["method"], _fmt(p["mean_mm"], 1), _fmt(p["std_mm"], 1)]
                  for p in result["paper"].values()]
    ours = [["ours", title, n, _fmt(m["marker_error_mm"]["mean"], 2), _fmt(m["marker_error_mm"]["std"], 2)]
            for n, m in result["methods"].items()]
    lines += [_md_table(["source", "experiment", "method", "mean mm", "sd mm"], paper_rows + ours), ""]
    truth_rows = _truth_rows(result)
    if truth_rows:
        conf = round(o["confidence"] * 100)
        lines += ["## Against the twin's truth", "",
                  f"Length, arc-length (l_a) and angle errors at the estimate times; phi only where the true theta > "
                  f"{o['phi_min_theta_deg']:g} deg. NEES of the 3 lengths (d = 3) and of the 9 states (d = 9): mean "
                  f"[{conf} % band of the mean, from samples thinned by the NEES decorrelation time]; "
                  "ok = mean inside.", "",
                  _md_table(_TRUTH_HEADER, truth_rows), ""]
        nees_rows = [[n, kind, str(s["n"]), _fmt(s["decorrelation_time_s"], 3), str(s["independent_samples"]),
                      _fmt(s["fraction_in_sample_band"], 3), str(s["not_positive_definite"])]
                     for n, m in result["methods"].items() if m["nees"]
                     for kind, s in m["nees"].items() if s]
        if nees_rows:
            lines += [_md_table(["method", "NEES of", "samples", "decorrelation s", "independent",
                                 f"fraction in per-sample {conf} % band", "covariance not pos. def."], nees_rows), ""]
    if plot_paths:
        lines += ["## Plots", ""]
        for p in plot_paths:
            rel = Path(os.path.relpath(Path(p).resolve(), path.resolve().parent)).as_posix()
            lines += [f"![{Path(p).stem.replace('_', ' ')}]({rel})", ""]
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("\n".join(lines), encoding="utf-8")
    except OSError as exc:
        raise EvaluationError(f"{path}: cannot write the report ({exc.strerror or exc})") from None
