"""Closed-loop quality: step-response metrics (Tables 2-3) and path deviation (Fig. 9-12). No plotting.

Per step of a reference (a jump at ``t_step`` from ``r0`` to ``r1``, height ``h = r1 - r0``) and channel,
over the window up to the next step (or the end of the record):

- overshoot: how far the response passes ``r1``, as a fraction of ``|h|`` (0 if it never passes);
- rise time: from the first time the response has covered 10 % of the step to the first time it has covered
  90 % [ms] (linear interpolation between samples);
- settling time: from ``t_step`` to the last time the response is outside ``r1 +- 5 % |h|`` [ms] (0 if it
  never leaves the band after the step, None if it is still outside at the end of the window);
- control deviation: mean ``|r1 - y|`` after the settling time, in the signal's unit (None if unsettled).

Path deviation: the distance of each marker sample to the desired path, a polyline through the desired
positions (``path_deviation``), or to the desired position at the same time (``tracking_deviation``);
summarised as mean, max, rmse and n, in mm for the ``spa evaluate --json`` output (:func:`control_report`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

RISE_LOW, RISE_HIGH = 0.1, 0.9
SETTLING_BAND = 0.05


@dataclass(frozen=True)
class StepMetrics:
    """One step of one channel (module docstring); times in ms, None where not defined."""

    t_s: float
    channel: str
    overshoot: float
    rise_time_ms: float | None
    settling_time_ms: float | None
    control_deviation: float | None
    unit: str
    height: float = float("nan")  # r1 - r0, in the unit (overshoot * |height| is the paper's absolute overshoot)


@dataclass(frozen=True)
class PathDeviation:
    """Distances [m] of n samples to a desired path: mean, max, rmse."""

    mean: float
    max: float
    rmse: float
    n: int

    def to_mm(self) -> dict:
        return {"mean": 1e3 * self.mean, "max": 1e3 * self.max, "rmse": 1e3 * self.rmse, "n": self.n}


def _first_crossing(t: np.ndarray, progress: np.ndarray, level: float) -> float | None:
    """First time the progress (0 at r0, 1 at r1) reaches ``level``, interpolated between samples."""
    above = np.flatnonzero(progress >= level)
    if above.size == 0:
        return None
    i = above[0]
    if i == 0:
        return float(t[0])
    f = (level - progress[i - 1]) / (progress[i] - progress[i - 1])
    return float(t[i - 1] + f * (t[i] - t[i - 1]))


def step_metrics(t_s, response, t_step_s: float, r0: float, r1: float, t_end_s: float, channel: str,
                 unit: str) -> StepMetrics:
    """Metrics of one step (module docstring) from samples ``response`` (N,) at times ``t_s`` (N,)."""
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(response, dtype=float)
    h = r1 - r0
    if h == 0.0:
        raise ValueError(f"step of channel {channel} at {t_step_s} s has zero height")
    inside = (t >= t_step_s) & (t < t_end_s)
    t, y = t[inside], y[inside]
    if t.size < 2:
        raise ValueError(f"step of channel {channel} at {t_step_s} s has fewer than 2 samples")
    progress = (y - r0) / h
    overshoot = max(float(np.max(progress)) - 1.0, 0.0)
    t10, t90 = _first_crossing(t, progress, RISE_LOW), _first_crossing(t, progress, RISE_HIGH)
    rise = None if t10 is None or t90 is None else 1e3 * (t90 - t10)
    outside = np.flatnonzero(np.abs(progress - 1.0) > SETTLING_BAND)
    settling = deviation = None
    if outside.size == 0:
        settling, settled_from = 0.0, 0
    elif outside[-1] < t.size - 1:
        i = outside[-1]
        # interpolate the band crossing between the last sample outside and the first inside
        e0, e1 = abs(progress[i] - 1.0), abs(progress[i + 1] - 1.0)
        f = (e0 - SETTLING_BAND) / (e0 - e1) if e0 != e1 else 1.0
        settling, settled_from = float(1e3 * (t[i] + f * (t[i + 1] - t[i]) - t_step_s)), i + 1
    if settling is not None:
        deviation = float(np.mean(np.abs(r1 - y[settled_from:])))
    return StepMetrics(float(t_step_s), channel, overshoot, rise, settling, deviation, unit, float(h))


def reference_steps(t_s, reference, min_height: float) -> list[tuple[int, int, float, float]]:
    """The jumps of a sampled reference (N, k): ``(sample index, channel, r0, r1)`` where a channel changes
    by more than ``min_height`` from one sample to the next, in time order."""
    r = np.asarray(reference, dtype=float)
    jumps = np.argwhere(np.abs(np.diff(r, axis=0)) > min_height)
    return [(int(i) + 1, int(j), float(r[i, j]), float(r[i + 1, j])) for i, j in jumps]


def steps_of_run(t_s, reference, response, channels, unit: str, min_height: float) -> list[StepMetrics]:
    """:func:`step_metrics` for every jump of the sampled reference (N, k) in the response (N, k)."""
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(response, dtype=float)
    found = reference_steps(t, reference, min_height)
    out = []
    for n, (i, j, r0, r1) in enumerate(found):
        later = [k for k, jj, *_ in found[n + 1:] if jj == j]
        t_end = t[later[0]] if later else np.inf
        out.append(step_metrics(t, y[:, j], t[i], r0, r1, t_end, channels[j], unit))
    return out


def _summary(d: np.ndarray) -> PathDeviation:
    d = d[np.isfinite(d)]
    if d.size == 0:
        return PathDeviation(float("nan"), float("nan"), float("nan"), 0)
    return PathDeviation(float(np.mean(d)), float(np.max(d)), float(np.sqrt(np.mean(d * d))), int(d.size))


def tracking_deviation(actual_m, desired_m) -> PathDeviation:
    """Distance of each sample (N, 3) [m] to the desired position at the same time (N, 3); NaN rows skipped."""
    return _summary(np.linalg.norm(np.asarray(actual_m, float) - np.asarray(desired_m, float), axis=-1))


def path_deviation(actual_m, desired_path_m, chunk: int = 512) -> PathDeviation:
    """Distance of each sample (N, 3) [m] to the polyline through ``desired_path_m`` (M, 3), M >= 2."""
    a = np.asarray(actual_m, dtype=float)
    path = np.asarray(desired_path_m, dtype=float)
    path = path[np.all(np.isfinite(path), axis=1)]
    if path.shape[0] < 2:
        raise ValueError("the desired path needs at least 2 finite points")
    start, seg = path[:-1], np.diff(path, axis=0)
    seg_len2 = np.maximum(np.einsum("ij,ij->i", seg, seg), np.finfo(float).tiny)
    d = np.empty(a.shape[0])
    for k in range(0, a.shape[0], chunk):
        rel = a[k:k + chunk, None, :] - start[None]                    # (n, M-1, 3)
        f = np.clip(np.einsum("nmj,mj->nm", rel, seg) / seg_len2, 0.0, 1.0)
        gap = rel - f[..., None] * seg[None]
        d[k:k + chunk] = np.sqrt(np.min(np.einsum("nmj,nmj->nm", gap, gap), axis=1))
    return _summary(d)


def control_report(feedback: str, steps: list[StepMetrics], path: PathDeviation | None) -> dict:
    """The ``"control"`` object of ``spa evaluate --json``."""
    return {"feedback": feedback,
            "path_deviation_mm": None if path is None else path.to_mm(),
            "steps": [asdict(s) for s in steps]}
