"""Accuracy of estimates against the camera and the twin's truth: the metrics (the tables, plots and
markdown report are in ``spa.report``; nothing here imports matplotlib).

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

Against the truth and at the estimate's own times (:data:`ASSOCIATION` names each field's rule, and the
result carries it). Where the truth has its noise-free ``marker_position_m``, the marker error is also taken
against it, at the same instants as against the camera (``marker_error_vs_truth_mm``), and at every estimate
sample time (``..._at_estimate_times_mm``): near the camera's noise floor (~0.32 mm mean for 0.2 mm per
axis) these still separate methods. Beside the interpolation, ``marker_error_nearest_mm`` associates as evo
does (nearest sample within ``max_time_difference_s``, the shorter series driving): a sparse estimate is
then scored at its own samples, not through the line between them.

NEES. ``e^T P^-1 e`` of the chamber lengths (d = 3) and, where the full covariance is finite, of the
9-vector ``(p, l, l')`` (d = 9), against the truth at the estimate times. Consecutive 200 Hz samples
are strongly correlated, so the band of the MEAN NEES is not ``chi2(N d)/N``: the samples are
thinned to ``N_ind = floor(N / tau)`` independent ones, with ``tau`` the integrated autocorrelation
time of the NEES series (Sokal's automatic window, ``M >= 5 tau(M)``; the estimator emcee uses), and
the band is ``chi2(N_ind d)/N_ind``. The mean itself is taken over all N samples (it is no less exact
than the mean of a thinned subset, so the band stays honest). ``consistent`` = mean inside that band.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from scipy import stats

from estimation.estimate import Estimate
from models import pcc
from models.errors import SpaError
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

#: What each marker-error field of a method compares, and at which times (the ``"association"`` of the result).
ASSOCIATION = {
    "marker_error_mm": "estimate - camera at each camera sample time t_cam: the estimate linearly interpolated at "
                       "t_cam - camera_latency_s between samples at most 2 max_time_difference_s apart",
    "marker_error_vs_truth_mm": "estimate - truth at the same instants as marker_error_mm (t_cam - camera_latency_s "
                                "of the associated camera samples): both interpolated there; None without truth",
    "marker_error_nearest_mm": "estimate - camera as evo associates them (evo.core.sync.associate_trajectories): "
                               "each sample of the shorter series paired with the nearest sample of the other "
                               "within max_time_difference_s, nothing interpolated; for an estimate sparser than "
                               "the camera (the 40 Hz static ones) this scores it at its own sample times",
    "marker_error_vs_truth_at_estimate_times_mm": "estimate - truth at every usable estimate sample time (the "
                                                  "truth interpolated there); None without truth",
}

_TRUTH_FIELDS = ("pressure_pa", "length_m", "length_rate_m_s", "arc_length_m", "phi_rad", "theta_rad")


class EvaluationError(SpaError, ValueError):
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


def usable_rows(est: Estimate) -> np.ndarray:
    """Rows of ``est`` with finite time and lengths, after checking the times increase."""
    ok = np.isfinite(est.t_s) & np.all(np.isfinite(est.length_m), axis=1)
    if np.any(np.diff(est.t_s[ok]) <= 0):
        raise EvaluationError(f"estimate {est.method!r}: sample times are not strictly increasing")
    return ok


def camera_samples(camera: Series | None) -> tuple[np.ndarray, np.ndarray]:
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


def marker_track(est: Estimate, params: Params) -> tuple[np.ndarray, np.ndarray]:
    """The usable estimate times (n,) [s] and cam_p_marker (n, 3) [m] there (Eq. 45-46)."""
    ok = usable_rows(est)
    if est.shape_coordinates() is None:
        return est.t_s[ok], pcc.marker_position(est.q(params)[ok], params.geometry)
    return est.t_s[ok], est.marker_with_covariance(params)[0][ok]  # the two-piece shape's (Eq. 45-46)


def marker_pairs(t_cam, p_cam, track: tuple[np.ndarray, np.ndarray], options: EvaluateOptions):
    """Camera times, camera positions and the estimate's positions (all [s], [m]) of the associated samples;
    ``track`` is the estimate's :func:`marker_track`."""
    mask, p_est = interpolate(t_cam - options.camera_latency_s, *track, options.max_time_difference_s)
    return t_cam[mask], p_cam[mask], p_est


def nearest_pairs(t_short_s, t_long_s, max_time_difference_s: float) -> tuple[np.ndarray, np.ndarray]:
    """evo's ``matching_time_indices`` (evo.core.sync): each time of ``t_short_s`` (K,) paired with the
    nearest of the increasing ``t_long_s`` (M,) if at most ``max_time_difference_s`` away; the indices
    ``(i_short, i_long)`` of the pairs (no interpolation; a long sample may serve two short ones)."""
    t_short_s, t_long_s = np.asarray(t_short_s, float), np.asarray(t_long_s, float)
    if not (t_short_s.size and t_long_s.size):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    right = np.clip(np.searchsorted(t_long_s, t_short_s), 1, max(t_long_s.size - 1, 1))
    left = right - 1
    right = np.minimum(right, t_long_s.size - 1)
    nearest = np.where(np.abs(t_long_s[right] - t_short_s) < np.abs(t_short_s - t_long_s[left]), right, left)
    ok = np.abs(t_long_s[nearest] - t_short_s) <= max_time_difference_s
    return np.flatnonzero(ok), nearest[ok]


def nearest_marker_pairs(t_cam, p_cam, track: tuple[np.ndarray, np.ndarray], options: EvaluateOptions):
    """evo's ``associate_trajectories``: each sample of the shorter of (estimate, camera) with the nearest
    sample of the other within ``max_time_difference_s`` (camera times less ``camera_latency_s``); the camera
    times, camera positions and the estimate's (not interpolated) positions of the pairs. ``track`` is the
    estimate's :func:`marker_track`."""
    t_est, p_est = track
    t_ref = t_cam - options.camera_latency_s
    if t_est.size < t_ref.size:
        i_est, i_cam = nearest_pairs(t_est, t_ref, options.max_time_difference_s)
    else:
        i_cam, i_est = nearest_pairs(t_ref, t_est, options.max_time_difference_s)
    return t_cam[i_cam], p_cam[i_cam], p_est[i_est]


def truth_marker(truth: Series | None) -> tuple[np.ndarray, np.ndarray] | None:
    """The truth's times (n,) [s] and noise-free cam_p_marker (n, 3) [m]; None without truth or without
    the field ``marker_position_m`` (older logs)."""
    if truth is None:
        return None
    try:
        return truth.sample_time_s, truth.vector("marker_position_m")
    except KeyError:
        return None


def check_truth(truth: Series | None) -> Series | None:
    if truth is None or len(truth) == 0:
        return None
    missing = [f for f in _TRUTH_FIELDS if f not in truth.fields]
    if missing:
        raise EvaluationError(f"the /truth/state channel lacks the field {missing[0]!r}")
    if np.any(np.diff(truth.sample_time_s) <= 0):
        raise EvaluationError("the /truth/state sample times are not strictly increasing")
    return truth


def truth_pairs(truth: Series, est: Estimate, options: EvaluateOptions):
    """The estimate's usable rows with truth, and the truth there: ``(rows (n,), x_true (n, 9), kappa_true (n, 2),
    arc_true (n,))``."""
    f = truth.fields
    kappa = pcc.kappa_from_phi_theta(f["phi_rad"], f["theta_rad"])
    packed = np.column_stack([f["pressure_pa"], f["length_m"], f["length_rate_m_s"], kappa, f["arc_length_m"]])
    rows = np.flatnonzero(usable_rows(est))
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
    rows, x_true, kappa_true, arc_true = truth_pairs(truth, est, options)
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
             options: EvaluateOptions = EvaluateOptions(), method_params: dict[str, Params] | None = None) -> dict:
    """Every method's marker error against the camera and, where ``truth`` is given, its length, angle and
    arc-length errors and NEES (module docstring: association, NEES band). Each estimate's marker comes
    from the geometry of ``method_params[method]`` (the parameters it was made with), else ``params``.

    Returns a JSON-serialisable dict, undefined numbers None: ``camera_samples``, ``camera_span_s``,
    ``truth_samples``, ``options``, ``paper`` (:data:`PAPER`) and ``methods`` (ordered as
    :data:`METHOD_ORDER`, then the others as given), each with ``samples``, ``span_s``, ``associated``
    (n, fraction of the camera samples, span), ``marker_error_mm`` (rmse, mean, median, std, min, max, n),
    ``marker_error_axis_mm`` (x/y/z: rmse, mean, std of estimate - camera), ``marker_error_nearest_mm``,
    ``marker_error_vs_truth_mm`` and ``marker_error_vs_truth_at_estimate_times_mm`` (the statistics of
    ``marker_error_mm``; :data:`ASSOCIATION`, also the result's ``association``) and, None without truth,
    ``length_error_mm`` (chamber_1..3, overall, arc_length), ``angle_error_deg`` (theta, phi) and ``nees``
    (length, state; None for a method without covariance).
    """
    options.check()
    t_cam, p_cam = camera_samples(camera)
    truth = check_truth(truth)
    if not estimates:
        raise EvaluationError("no estimates to evaluate: give a log with /estimate/<method>/state channels")
    for est in estimates:
        if est.x.shape != (len(est), 9) or est.cov.shape != (len(est), 9, 9):
            raise EvaluationError(f"estimate {est.method!r}: x {est.x.shape} and cov {est.cov.shape} do not match "
                                  f"{len(est)} samples of 9 states")
    true_marker = truth_marker(truth)
    methods: dict[str, dict[str, Any]] = {}
    for est in _ordered(estimates):
        est_params = (method_params or {}).get(est.method, params)
        track = marker_track(est, est_params)  # once per method: the three comparisons below share it
        t, cam, at = marker_pairs(t_cam, p_cam, track, options)
        err_mm = (at - cam) * 1e3
        entry = {
            "samples": len(est), "span_s": _span(est.t_s[np.isfinite(est.t_s)]),
            "associated": {"n": int(t.size), "fraction": t.size / t_cam.size, "span_s": _span(t)},
            "marker_error_mm": _distance_stats(np.linalg.norm(err_mm, axis=1)),
            "marker_error_axis_mm": {a: {k: v for k, v in _signed_stats(err_mm[:, i]).items()
                                         if k in ("rmse", "mean", "std")} for i, a in enumerate("xyz")},
            "length_error_mm": None, "angle_error_deg": None, "nees": None,
        }
        t_near, cam_near, at_near = nearest_marker_pairs(t_cam, p_cam, track, options)
        entry["marker_error_nearest_mm"] = _distance_stats(np.linalg.norm(at_near - cam_near, axis=1) * 1e3)
        entry["marker_error_vs_truth_mm"] = entry["marker_error_vs_truth_at_estimate_times_mm"] = None
        if true_marker is not None:
            # The same instants as marker_error_mm: the estimate at t_cam - latency, the truth there.
            mask, true_at = interpolate(t - options.camera_latency_s, *true_marker, options.max_time_difference_s)
            entry["marker_error_vs_truth_mm"] = _distance_stats(np.linalg.norm(at[mask] - true_at, axis=1) * 1e3)
            t_own, p_own = track
            mask, true_at = interpolate(t_own, *true_marker, options.max_time_difference_s)
            entry["marker_error_vs_truth_at_estimate_times_mm"] = _distance_stats(
                np.linalg.norm(p_own[mask] - true_at, axis=1) * 1e3)
        if truth is not None:
            entry.update(_truth_metrics(truth, est, est_params, options))
        methods[est.method] = entry
    if not any(m["associated"]["n"] for m in methods.values()):
        raise EvaluationError(f"no camera sample lies within {options.max_time_difference_s} s of an estimate: "
                              "the camera and the estimates do not overlap in time")
    return {"camera_samples": int(t_cam.size), "camera_span_s": _span(t_cam),
            "truth_samples": 0 if truth is None else len(truth), "options": asdict(options),
            "association": ASSOCIATION, "methods": methods, "paper": PAPER}
