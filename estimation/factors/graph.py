"""Measurement records -> factors on a uniform state grid. One code path for the batch smoother and the
online fixed-lag estimator: they differ only in which samples and intervals they ask for.

Records are cleaned on the way in (:func:`clean`): samples with a NaN, a duplicated sample time or a
sample time older than an earlier sample of the same sensor (in arrival order) are dropped and counted,
never silently and never with a crash.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from estimation.factors import custom as fac
from models import orientation
from models.params import Params
from models.series import Series
from models.errors import SpaError

TOPICS = {
    "pressure": "/bench/pressure",
    "valve": "/bench/valve_command",
    "imu": "/imu/orientation",
    "gyro": "/imu/gyro",
    "camera": "/camera/marker",
}
#: The values each sensor's samples carry (field names of the log format).
VALUE_FIELDS = {
    "pressure": ("chamber_pa",),
    "valve": ("input_m2",),
    "imu": ("orientation.x", "orientation.y", "orientation.z", "orientation.w"),
    "gyro": ("angular_velocity_rad_s.x", "angular_velocity_rad_s.y", "angular_velocity_rad_s.z"),
    "camera": ("position_m.x", "position_m.y", "position_m.z"),
}
IMU_MODELS = ("tilt", "gamma")
_ON_GRID = 1e-9  # [grid steps] a time this close below a grid time belongs to it


class MeasurementError(SpaError, ValueError):
    """Measurements the estimator cannot work with (a missing channel, no samples): one line."""


@dataclass
class Rejected:
    """Samples dropped from one channel, by reason."""

    nan: int = 0
    duplicate: int = 0
    out_of_order: int = 0

    @property
    def total(self) -> int:
        return self.nan + self.duplicate + self.out_of_order


def values_of(kind: str, series: Series) -> np.ndarray:
    """The samples' values as one (N, k) float array (pressure: the 3 chambers; IMU: x, y, z, w)."""
    cols = [np.asarray(series.fields[f], dtype=float).reshape(len(series), -1) for f in VALUE_FIELDS[kind]]
    return np.hstack(cols)


def clean(kind: str, series: Series) -> tuple[Series, Rejected]:
    """Drop samples with a non-finite value, a duplicated or an out-of-order sample time (arrival order)."""
    rej = Rejected()
    finite = np.all(np.isfinite(values_of(kind, series)), axis=1) & np.isfinite(series.sample_time_s)
    rej.nan = int(np.count_nonzero(~finite))
    s = series.select(finite)
    t = s.sample_time_s
    prev_max = np.maximum.accumulate(np.concatenate([[-np.inf], t[:-1]])) if t.size else t
    rej.duplicate = int(np.count_nonzero(t == prev_max))
    rej.out_of_order = int(np.count_nonzero(t < prev_max))
    return s.select(t > prev_max), rej


@dataclass
class Measurements:
    """Cleaned sensor records (SI, sample-time ordered) and what was dropped from each."""

    series: dict[str, Series]
    rejected: dict[str, Rejected] = field(default_factory=dict)

    @classmethod
    def from_channels(cls, channels: dict[str, Series], require=("pressure",)) -> "Measurements":
        out, rejected = {}, {}
        for kind, topic in TOPICS.items():
            if topic in channels and len(channels[topic]):
                out[kind], rejected[kind] = clean(kind, channels[topic])
        for kind in require:
            if kind not in out or not len(out[kind]):
                raise MeasurementError(f"the log has no usable {TOPICS[kind]} samples, which the estimator needs")
        return cls(out, rejected)

    def has(self, kind: str) -> bool:
        return kind in self.series and len(self.series[kind]) > 0

    def time_span(self) -> tuple[float, float]:
        """First and last sample time of the pressure record (the estimator's time line)."""
        t = self.series["pressure"].sample_time_s
        return float(t[0]), float(t[-1])


@dataclass(frozen=True)
class Grid:
    """States at ``t_k = t0 + k dt``."""

    t0_s: float
    dt_s: float

    def time(self, k) -> np.ndarray:
        return self.t0_s + np.asarray(k) * self.dt_s

    def states_until(self, t_last_s: float) -> int:
        """How many states are needed so that every time in [t0, t_last_s] lies inside an interval."""
        return self.interval(t_last_s) + 2

    def interval(self, t_s: float) -> int:
        """The interval index of one time (as :meth:`locate`, without numpy's per-call cost)."""
        return math.floor((t_s - self.t0_s) / self.dt_s + _ON_GRID)

    def locate(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Interval index ``k`` (int) and fraction ``tau`` in [0, 1) of each time (..,)."""
        x = (np.asarray(t_s, dtype=float) - self.t0_s) / self.dt_s
        k = np.floor(x + _ON_GRID).astype(np.int64)
        return k, np.clip(x - k, 0.0, 1.0 - 1e-12)


class GraphBuilder:
    """Makes the factors of design 5 from measurement records, for any range of grid intervals."""

    def __init__(self, params: Params, t0_s: float, *, imu_model: str = "tilt", fuse_camera: bool = False,
                 estimate_mount: bool = True):
        if imu_model not in IMU_MODELS:
            raise ValueError(f"imu_model must be one of {IMU_MODELS}, got {imu_model!r}")
        self.params = params
        self.ctx = fac.Context.create(params)
        self.grid = Grid(t0_s, self.ctx.dt_s)
        self.imu_model = imu_model
        self.fuse_camera = fuse_camera
        self.estimate_mount = estimate_mount  # the IMU mounting correction as a variable (MOUNT)
        self.huber_k = params.estimator.huber_k

    def interval_factors(self, k: int, u_m2: np.ndarray | None) -> list:
        """The process factor from state k to k+1: valve-driven with the input ``u_m2`` (3,) [m^2], or
        driven by the pressures when ``u_m2`` is None (no valve record)."""
        return [fac.process_factor(self.ctx, k, u_m2)]

    def measurement_factors(self, kind: str, t_s: np.ndarray, values: np.ndarray) -> list[tuple[int, object]]:
        """Factors for samples of one sensor, as ``(k, factor)``: each needs states k and k+1.

        Pressure samples of one interval share one (linear) factor; the others are one factor each.
        """
        k, tau = self.grid.locate(t_s)
        if kind == "pressure":
            edges = [0, *(np.flatnonzero(k[1:] != k[:-1]) + 1).tolist(), k.size]
            return [(int(k[a]), fac.pressure_factor(self.ctx, int(k[a]), tau[a:b], values[a:b]))
                    for a, b in zip(edges[:-1], edges[1:]) if b > a]
        if kind == "imu":
            ups = orientation.up_from_quaternion(values)
            if self.imu_model == "tilt":
                return [(int(ki), fac.tilt_factor(self.ctx, int(ki), float(ti), u, self.huber_k, self.estimate_mount))
                        for ki, ti, u in zip(k, tau, ups)]
            gammas, _ = orientation.gamma_from_up_with_jacobian(ups)
            return [(int(ki), fac.gamma_factor(self.ctx, int(ki), float(ti), g, self.huber_k, self.estimate_mount))
                    for ki, ti, g in zip(k, tau, gammas)]
        if kind == "gyro":
            return [(int(ki), fac.gyro_factor(self.ctx, int(ki), float(ti), w, self.huber_k, self.estimate_mount))
                    for ki, ti, w in zip(k, tau, values)]
        if kind == "camera":
            return [(int(ki), fac.marker_factor(self.ctx, int(ki), float(ti), p, self.huber_k))
                    for ki, ti, p in zip(k, tau, values)]
        raise ValueError(f"no factor for {kind!r}")

    def fused_kinds(self) -> tuple[str, ...]:
        return ("pressure", "imu", "gyro") + (("camera",) if self.fuse_camera else ())


def interval_inputs(valve: Series | None, grid: Grid, n_intervals: int) -> np.ndarray | None:
    """Valve input (n_intervals, 3) [m^2] per grid interval: the mean of the commands sampled in it, or
    the last earlier command (zero-order hold; zero before the first). None without a valve record."""
    if valve is None or not len(valve):
        return None
    u = values_of("valve", valve)
    t = valve.sample_time_s
    edges = grid.time(np.arange(n_intervals + 1))
    first = np.searchsorted(t, edges[:-1], side="left")
    last = np.searchsorted(t, edges[1:], side="left")
    csum = np.vstack([np.zeros((1, 3)), np.cumsum(u, axis=0)])
    count = (last - first)[:, None]
    mean = (csum[last] - csum[first]) / np.maximum(count, 1)
    held = u[np.clip(first - 1, 0, None)] * (first > 0)[:, None]
    return np.where(count > 0, mean, held)
