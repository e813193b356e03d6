"""Settled pressure holds of an identification log (Sec. 4.1: the stiffness and the geometry are
identified from steady states).

A hold is a stretch where every chamber's measured pressure stays within ``HOLD_BAND_PA`` of the
stretch's running mean for at least ``SETTLE_S + MIN_SETTLED_S``; its first ``SETTLE_S`` are dropped
(the chamber oscillation, ~0.2 s, the viscoelastic relaxation, 0.3 s, and the gas temperature, 0.4 s on
the twin, die out), and the rest is averaged: the pressures, the camera marker (Eq. 45-46) and the IMU's
up direction ``world_R_imu^T e_z`` (Eq. 49, independent of the IMU's untrusted yaw).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.factors.graph import Measurements, values_of
from models import orientation
from models.series import Series

ACCEL_TOPIC = "/imu/accel"
ACCEL_FIELD = "linear_acceleration_m_s2"

BIN_S = 0.05  # pressure averaging bin [s]
HOLD_BAND_PA = 2000.0  # a hold's bins stay this close to its running mean [Pa] (3x the bin noise + drift)
SETTLE_S = 1.5  # dropped at the start of a hold [s]
MIN_SETTLED_S = 0.5  # shortest settled part kept [s]


@dataclass(frozen=True)
class Hold:
    """One settled hold: means over ``[t_from_s, t_to_s]`` of the log's sample times."""

    t_from_s: float
    t_to_s: float
    pressure_pa: np.ndarray  # (3,) absolute
    marker_m: np.ndarray | None  # (3,) cam_p_marker, None without camera samples in the hold
    marker_samples: int
    up_imu: np.ndarray | None  # (3,) unit, the up direction in the IMU frame, None without IMU samples
    imu_samples: int
    accel_m_s2: np.ndarray | None = None  # (3,) mean specific force in the IMU frame, None without /imu/accel
    accel_samples: int = 0


def _segments(t_s: np.ndarray, p_pa: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) [s] of the stretches whose pressure bins stay within the band of their running mean."""
    edges = np.arange(t_s[0], t_s[-1] + BIN_S, BIN_S)
    idx = np.searchsorted(t_s, edges)
    out, start, total, count = [], None, np.zeros(3), 0
    for b in range(edges.size - 1):
        a, z = idx[b], idx[b + 1]
        if z <= a:
            continue
        mean = p_pa[a:z].mean(axis=0)
        if start is not None and np.all(np.abs(mean - total / count) <= HOLD_BAND_PA):
            total, count = total + mean, count + 1
            continue
        if start is not None:
            out.append((start, edges[b]))
        start, total, count = edges[b], mean.copy(), 1
    if start is not None:
        out.append((start, edges[-1]))
    return out


def accel_record(channels: dict[str, Series]) -> tuple[np.ndarray, np.ndarray] | None:
    """The log's ``/imu/accel`` samples as (times (N,) [s], specific force (N, 3) [m/s^2]), the rows with a
    finite time and value only; None where the log has none (older logs: the fit then uses the fused
    orientation alone, :func:`estimation.identify.statics.fit_holds`)."""
    series = channels.get(ACCEL_TOPIC)
    if series is None or not len(series) or not all(f"{ACCEL_FIELD}.{a}" in series.fields for a in "xyz"):
        return None
    t = np.asarray(series.sample_time_s, dtype=float)
    v = np.column_stack([np.asarray(series.fields[f"{ACCEL_FIELD}.{a}"], dtype=float) for a in "xyz"])
    ok = np.isfinite(t) & np.all(np.isfinite(v), axis=1)
    return (t[ok], v[ok]) if np.any(ok) else None


def find_holds(meas: Measurements, accel: tuple[np.ndarray, np.ndarray] | None = None) -> list[Hold]:
    """The settled holds of one log's measurements (needs pressure; camera and IMU where present) and its
    raw accelerometer ``accel`` (:func:`accel_record`, None: the holds carry no specific force)."""
    pressure = meas.series["pressure"]
    t_p, p = pressure.sample_time_s, values_of("pressure", pressure)
    if t_p.size < 2:
        return []
    cam = (meas.series["camera"].sample_time_s, values_of("camera", meas.series["camera"])) \
        if meas.has("camera") else None
    imu = (meas.series["imu"].sample_time_s, orientation.up_from_quaternion(values_of("imu", meas.series["imu"]))) \
        if meas.has("imu") else None
    holds = []
    for start, end in _segments(t_p, p):
        t0 = start + SETTLE_S
        if end - t0 < MIN_SETTLED_S:
            continue
        inside = (t_p >= t0) & (t_p <= end)
        marker, n_cam = _mean_in(cam, t0, end)
        up, n_imu = _mean_in(imu, t0, end)
        if up is not None:
            up = up / np.linalg.norm(up)
        force, n_acc = _mean_in(accel, t0, end)
        holds.append(Hold(float(t0), float(end), p[inside].mean(axis=0), marker, n_cam, up, n_imu, force, n_acc))
    return holds


def _mean_in(record, t0: float, t1: float) -> tuple[np.ndarray | None, int]:
    if record is None:
        return None, 0
    t, v = record
    inside = (t >= t0) & (t <= t1)
    n = int(np.count_nonzero(inside))
    return (v[inside].mean(axis=0), n) if n else (None, 0)
