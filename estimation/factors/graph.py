"""Measurement records -> factors on a uniform state grid. One code path for the batch smoother and the
online fixed-lag estimator: they differ only in which samples and intervals they ask for.

Records are cleaned on the way in (:func:`clean`): samples with a NaN, a physically impossible value
(:class:`Plausible`), a sample or arrival time far outside the log's span (:func:`log_span`), a
duplicated sample time or a sample time older than an earlier sample of the same sensor (in arrival
order) are dropped and counted, never silently and never with a crash.

Grid arithmetic is relative to the grid's origin: a log stamped on Unix time (t0 ~ 1.8e9 s, where a
float64 resolves only ~0.24 us) locates its samples as one stamped from zero does (:class:`Grid`).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from estimation.factors import custom as fac
from estimation.factors import shape as shape_fac
from models import orientation
from models.errors import SpaError
from models.params import Params
from models.series import Series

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
_ON_GRID = 1e-9  # [grid steps] a time this close below a grid time belongs to it (at least; see Grid)
GYRO_FULL_SCALE_RAD_S = math.radians(2000.0)  # the widest full scale of MEMS gyros: a larger rate is no reading
#: A sample or arrival time further than this outside the bulk of the pressure samples' times is no
#: time of the log: (seconds, fraction of the bulk's span), the larger of the two.
SPAN_MARGIN = (1.0, 0.05)
_BULK_QUANTILES = (0.01, 0.99)  # the bulk of the pressure samples' times


class MeasurementError(SpaError, ValueError):
    """Measurements the estimator cannot work with (a missing channel, no samples): one line."""


@dataclass
class Rejected:
    """Samples dropped from one channel, by reason: a non-finite value or time, a physically impossible
    value (:class:`Plausible`), a time outside the log's span, a duplicated or an out-of-order time."""

    nan: int = 0
    implausible: int = 0
    out_of_span: int = 0
    duplicate: int = 0
    out_of_order: int = 0

    @property
    def total(self) -> int:
        return self.nan + self.implausible + self.out_of_span + self.duplicate + self.out_of_order


@dataclass(frozen=True)
class Plausible:
    """What a sensor can physically report, from the parameters: absolute chamber pressures between a
    quarter of the atmosphere and twice the supply (the chambers fill from the supply and vent to the
    atmosphere), IMU quaternions of norm 0.5-2 (unit quaternions; zero carries no orientation), gyro
    rates within a MEMS full scale, valve inputs within twice the fully open orifice (Eq. 6), marker
    positions within 10 m of the camera."""

    pressure_pa: tuple[float, float]
    quaternion_norm: tuple[float, float]
    gyro_rad_s: float
    valve_m2: float
    camera_m: float

    @property
    def _bound(self) -> dict[str, float]:
        return {"gyro": self.gyro_rad_s, "valve": self.valve_m2, "camera": self.camera_m}

    @classmethod
    def from_params(cls, params: Params) -> Plausible:
        gas = params.gas
        return cls((0.25 * gas.atmosphere_pa, 2.0 * gas.supply_pa), (0.5, 2.0), GYRO_FULL_SCALE_RAD_S,
                   2.0 * params.valve.max_input_m2, 10.0)

    def mask(self, kind: str, values: np.ndarray) -> np.ndarray:
        """(N,) True where a sample's values (N, k) (finite) are physically possible."""
        if kind == "pressure":
            lo, hi = self.pressure_pa
            return np.all((values > lo) & (values < hi), axis=1)
        if kind == "imu":
            lo, hi = self.quaternion_norm
            n2 = np.sum(values * values, axis=1)
            return (n2 > lo * lo) & (n2 < hi * hi)
        return np.all(np.abs(values) <= self._bound[kind], axis=1)

    def accepts(self, kind: str, values: list[float]) -> bool:
        """:meth:`mask` for one sample, by scalar arithmetic (the online ``push``)."""
        if kind == "pressure":
            lo, hi = self.pressure_pa
            return all(lo < v < hi for v in values)
        if kind == "imu":
            lo, hi = self.quaternion_norm
            return lo * lo < sum(v * v for v in values) < hi * hi
        bound = self._bound[kind]
        return all(abs(v) <= bound for v in values)


def values_of(kind: str, series: Series) -> np.ndarray:
    """The samples' values as one (N, k) float array (pressure: the 3 chambers; IMU: x, y, z, w)."""
    cols = [np.asarray(series.fields[f], dtype=float).reshape(len(series), -1) for f in VALUE_FIELDS[kind]]
    return np.hstack(cols)


def usable_pressure_times(pressure: Series, plausible: Plausible) -> np.ndarray:
    """The sample times of the pressure samples with a finite time and finite, plausible values."""
    v = values_of("pressure", pressure)
    t = pressure.sample_time_s
    ok = np.isfinite(t) & np.all(np.isfinite(v), axis=1)
    ok[ok] = plausible.mask("pressure", v[ok])
    return t[ok]


def log_span(pressure: Series, plausible: Plausible) -> tuple[float, float]:
    """The times a sample of this log may carry: the bulk of the pressure samples' times (finite and
    plausible ones), widened by :data:`SPAN_MARGIN`. A stray stamp (1e12 s, -5 s) lies outside."""
    return span_of(usable_pressure_times(pressure, plausible))


def span_of(usable_time_s: np.ndarray) -> tuple[float, float]:
    """:func:`log_span` from the :func:`usable_pressure_times` of the log (in any order)."""
    if not usable_time_s.size:
        raise MeasurementError(f"the log has no usable {TOPICS['pressure']} samples, which the estimator needs")
    lo, hi = np.quantile(usable_time_s, _BULK_QUANTILES)
    margin = max(SPAN_MARGIN[0], SPAN_MARGIN[1] * (hi - lo))
    return float(lo - margin), float(hi + margin)


def clean(kind: str, series: Series, plausible: Plausible,
          span_s: tuple[float, float] = (-math.inf, math.inf)) -> tuple[Series, Rejected]:
    """Drop samples with a non-finite value or time, a physically impossible value, a sample or arrival
    time outside ``span_s``, a duplicated or an out-of-order sample time (arrival order), and count them."""
    rej = Rejected()
    v = values_of(kind, series)
    finite = np.all(np.isfinite(v), axis=1) & np.isfinite(series.sample_time_s)
    rej.nan = int(np.count_nonzero(~finite))
    possible = finite.copy()
    possible[finite] = plausible.mask(kind, v[finite])
    rej.implausible = int(np.count_nonzero(finite & ~possible))
    lo, hi = span_s
    inside = possible & (series.sample_time_s >= lo) & (series.sample_time_s <= hi)
    inside &= (series.arrival_time_s >= lo) & (series.arrival_time_s <= hi)
    rej.out_of_span = int(np.count_nonzero(possible & ~inside))
    s = series.select(inside)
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
    def from_channels(cls, channels: dict[str, Series], params: Params, require=("pressure",)) -> Measurements:
        """Every known channel, cleaned (:func:`clean`) against the parameters' plausible values and the
        span of the pressure record (:func:`log_span`)."""
        out, rejected = {}, {}
        plausible = Plausible.from_params(params)
        pressure = channels.get(TOPICS["pressure"])
        span = log_span(pressure, plausible) if pressure is not None and len(pressure) else (-math.inf, math.inf)
        for kind, topic in TOPICS.items():
            if topic in channels and len(channels[topic]):
                out[kind], rejected[kind] = clean(kind, channels[topic], plausible, span)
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
    """States at ``t_k = t0 + k dt``.

    Times are located relative to ``t0``; a time within ``on_grid`` steps below a grid time belongs to
    it, where ``on_grid`` covers the float64 resolution of the log's times (8 ulp at twice ``|t0|``: at
    t0 = 1.765e9 s, 3.8 us = 8e-4 steps of 5 ms; at t0 < 1000 s, 1e-9 steps). So ``t0 + j dt``, however
    it was rounded, is state ``j``, and a grid on Unix time has one state per tick."""

    t0_s: float
    dt_s: float
    on_grid: float = field(init=False, repr=False)  # [steps]

    def __post_init__(self):
        resolution_s = 8.0 * math.ulp(2.0 * max(abs(self.t0_s), 1.0))
        object.__setattr__(self, "on_grid", max(_ON_GRID, resolution_s / self.dt_s))

    def time(self, k) -> np.ndarray:
        return self.t0_s + np.asarray(k) * self.dt_s

    def state_at(self, t_s: float) -> int:
        """The first state at or after ``t_s`` (the state a sample at ``t_s`` is applied at by a filter)."""
        return math.ceil((t_s - self.t0_s) / self.dt_s - self.on_grid)

    def states_at(self, t_s) -> np.ndarray:
        """:meth:`state_at` of each time (..,)."""
        return np.ceil((np.asarray(t_s, dtype=float) - self.t0_s) / self.dt_s - self.on_grid).astype(np.int64)

    def states_until(self, t_last_s: float) -> int:
        """How many states are needed so that every time in [t0, t_last_s] lies inside an interval."""
        return self.interval(t_last_s) + 2

    def interval(self, t_s: float) -> int:
        """The interval index of one time (as :meth:`locate`, without numpy's per-call cost)."""
        return math.floor((t_s - self.t0_s) / self.dt_s + self.on_grid)

    def locate(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Interval index ``k`` (int) and fraction ``tau`` in [0, 1) of each time (..,)."""
        x = (np.asarray(t_s, dtype=float) - self.t0_s) / self.dt_s
        k = np.floor(x + self.on_grid).astype(np.int64)
        return k, np.clip(x - k, 0.0, 1.0 - 1e-12)


class GraphBuilder:
    """Makes the factors of design 5 from measurement records, for any range of grid intervals."""

    def __init__(self, params: Params, t0_s: float, *, imu_model: str = "tilt", fuse_camera: bool = False,
                 estimate_mount: bool = True, shape: str = "pcc"):
        if imu_model not in IMU_MODELS:
            raise ValueError(f"imu_model must be one of {IMU_MODELS}, got {imu_model!r}")
        if shape not in shape_fac.SHAPES:
            raise ValueError(f"shape must be one of {shape_fac.SHAPES}, got {shape!r}")
        if shape != "pcc" and imu_model != "tilt":
            raise ValueError(f"the {shape} shape has the tilt IMU factor only (imu_model 'tilt', got {imu_model!r})")
        self.params = params
        self.ctx = fac.Context.create(params)
        self.grid = Grid(t0_s, self.ctx.dt_s)
        self.imu_model = imu_model
        self.fuse_camera = fuse_camera
        self.estimate_mount = estimate_mount  # the IMU mounting correction as a variable (MOUNT)
        self.huber_k = params.estimator.huber_k
        # The shape beyond PCC (estimation/factors/shape.py): a variable C(k) per state, None for PCC.
        self.shape = shape_fac.ShapeContext.create(params, self.ctx.dt_s) if shape != "pcc" else None

    def interval_factors(self, k: int, u_m2: np.ndarray | None) -> list:
        """The process factor from state k to k+1: valve-driven with the input ``u_m2`` (3,) [m^2], or
        driven by the pressures when ``u_m2`` is None (no valve record); with a shape state, its walk from
        k to k+1 and the statics prior of C(k+1)."""
        out: list = [fac.process_factor(self.ctx, k, u_m2)]
        if self.shape is not None:
            out += [shape_fac.walk(self.shape, k), shape_fac.statics_prior(self.ctx, self.shape, k + 1)]
        return out

    def start_factors(self, k: int) -> list:
        """The factors of a first state k beyond its state prior: the statics prior of C(k) with a shape state."""
        return [] if self.shape is None else [shape_fac.statics_prior(self.ctx, self.shape, k)]

    def shape_guess(self, s_graph: np.ndarray) -> np.ndarray:
        """A first guess of C for states S (..., 15) (graph units): the statics' mean (the shape state only)."""
        assert self.shape is not None
        return self.shape.statics(np.asarray(s_graph)[..., 3:6] @ self.ctx.q_D_l.T)[0]

    def measurement_factors(self, kind: str, t_s: np.ndarray, values: np.ndarray) -> list[tuple[int, object]]:
        """Factors for samples of one sensor, as ``(k, factor)``: each needs states k and k+1.

        Pressure samples of one interval share one (linear) factor; the others are one factor each.
        """
        k, tau = self.grid.locate(t_s)
        if kind == "pressure":
            edges = [0, *(np.flatnonzero(k[1:] != k[:-1]) + 1).tolist(), k.size]
            return [(int(k[a]), fac.pressure_factor(self.ctx, int(k[a]), tau[a:b], values[a:b]))
                    for a, b in itertools.pairwise(edges) if b > a]
        if self.shape is not None and kind in ("imu", "gyro", "camera"):
            return self._shape_factors(kind, k, tau, values)
        if kind == "imu":
            ups = orientation.up_from_quaternion(values)
            if self.imu_model == "tilt":
                return [(int(ki), fac.tilt_factor(self.ctx, int(ki), float(ti), u, self.huber_k, self.estimate_mount))
                        for ki, ti, u in zip(k, tau, ups, strict=True)]
            gammas, _ = orientation.gamma_from_up_with_jacobian(ups)
            return [(int(ki), fac.gamma_factor(self.ctx, int(ki), float(ti), g, self.huber_k, self.estimate_mount))
                    for ki, ti, g in zip(k, tau, gammas, strict=True)]
        if kind == "gyro":
            return [(int(ki), fac.gyro_factor(self.ctx, int(ki), float(ti), w, self.huber_k, self.estimate_mount))
                    for ki, ti, w in zip(k, tau, values, strict=True)]
        if kind == "camera":
            return [(int(ki), fac.marker_factor(self.ctx, int(ki), float(ti), p, self.huber_k))
                    for ki, ti, p in zip(k, tau, values, strict=True)]
        raise ValueError(f"no factor for {kind!r}")

    def _shape_factors(self, kind: str, k: np.ndarray, tau: np.ndarray, values: np.ndarray) -> list[tuple[int, object]]:
        """The IMU, gyro and camera factors through the shape's kernels (estimation/factors/shape.py)."""
        ctx, sh, huber, mount = self.ctx, self.shape, self.huber_k, self.estimate_mount
        assert sh is not None
        if kind == "imu":
            return [(int(ki), shape_fac.tilt_factor(ctx, sh, int(ki), float(ti), u, huber, mount))
                    for ki, ti, u in zip(k, tau, orientation.up_from_quaternion(values), strict=True)]
        if kind == "gyro":
            return [(int(ki), shape_fac.gyro_factor(ctx, sh, int(ki), float(ti), w, huber, mount))
                    for ki, ti, w in zip(k, tau, values, strict=True)]
        return [(int(ki), shape_fac.marker_factor(ctx, sh, int(ki), float(ti), p, huber))
                for ki, ti, p in zip(k, tau, values, strict=True)]

    def fused_kinds(self) -> tuple[str, ...]:
        return ("pressure", "imu", "gyro") + (("camera",) if self.fuse_camera else ())


def interval_inputs(valve: Series | None, grid: Grid, n_intervals: int, first_interval: int = 0,
                    sum_before_m2: np.ndarray | None = None) -> np.ndarray | None:
    """Valve input (n_intervals - first_interval, 3) [m^2] per grid interval [first_interval, n_intervals):
    the mean of the commands sampled in it (:meth:`Grid.interval`: a command on a grid time starts the
    interval), or the last earlier command (zero-order hold; zero before the first). None without a
    valve record. ``valve`` may be a window of the record from one command before ``first_interval``
    on; ``sum_before_m2`` (3,), the running sum of the record's commands before the window's first,
    makes its means those of the whole record to the bit."""
    if valve is None or not len(valve):
        return None
    u = values_of("valve", valve)
    # Command j is in interval floor(x_j) (Grid.interval); relative to t0, so exact on Unix time too.
    x = (valve.sample_time_s - grid.t0_s) / grid.dt_s + grid.on_grid
    first = np.searchsorted(x, np.arange(first_interval, n_intervals), side="left")
    last = np.searchsorted(x, np.arange(first_interval + 1, n_intervals + 1), side="left")
    before = np.zeros((1, 3)) if sum_before_m2 is None else np.reshape(sum_before_m2, (1, 3))
    csum = np.cumsum(np.vstack([before, u]), axis=0)
    count = (last - first)[:, None]
    mean = (csum[last] - csum[first]) / np.maximum(count, 1)
    held = u[np.clip(first - 1, 0, None)] * (first > 0)[:, None]
    return np.where(count > 0, mean, held)
