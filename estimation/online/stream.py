"""What every online estimator shares (the fixed-lag smoother, estimation/online/fixed_lag.py, and the
steppable EKF, estimation/baselines/ekf.py): the checks of a pushed sample, each sensor's status, and
the estimate at "now" a control loop reads.

A pushed sample is refused with a :class:`SampleError` (nothing of it is kept) when it is no sample (an
unknown sensor, a wrong number of values) or no sensor can have reported it (a non-finite value or
time, a physically impossible value, :class:`~estimation.factors.graph.Plausible`, a time more than
``max_lead_s`` before the grid's origin or ahead of the newest state), counting the latter; it is
rejected and counted (``push`` returns False) when duplicated, out of order or too late for the
estimator. A sensor is live while its newest sample is newer than its latency plus five periods.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import numpy as np

from estimation.factors.graph import Grid, Plausible
from models import chamber, pcc
from models.params import Chamber, Geometry, Params

FUSED = ("pressure", "imu", "gyro")
ACCEPTED = FUSED + ("valve",)
VALUES = {"pressure": 3, "imu": 4, "gyro": 3, "valve": 3}  # numbers in one sample of each sensor


class SampleError(ValueError):
    """A pushed sample that is no sample (one line): nothing of it reached the estimator."""


def checked_start(t0_s, initial_x) -> tuple[float, np.ndarray]:
    """An online estimator's start, checked before anything is built: ``t0_s`` [s] finite and
    ``initial_x`` (9,) finite SI ``(p [Pa], l [m], l' [m/s])``; a ValueError (one line) otherwise."""
    t0 = float(t0_s)
    x0 = np.array(initial_x, dtype=float)
    if not math.isfinite(t0) or x0.shape != (9,) or not np.all(np.isfinite(x0)):
        raise ValueError(f"an online estimator starts at a finite time with a finite (9,) state; got t0_s={t0_s!r}, "
                         f"initial_x of shape {x0.shape}")
    return t0, x0


def checked_now(t_now_s) -> float:
    """The time an estimate is asked for, finite (a :class:`SampleError` otherwise: a broken clock)."""
    t = float(t_now_s)
    if not math.isfinite(t):
        raise SampleError(f"estimate: the time must be finite, got {t_now_s!r}")
    return t


@dataclass
class SensorStatus:
    """What the estimator knows of one sensor: its newest sample, the samples accepted and rejected (by
    reason), and at the last ``estimate`` whether it was live (a sample newer than its latency plus five
    periods) and the age of its newest sample."""

    newest_sample_s: float = -np.inf
    accepted: int = 0
    rejected: dict[str, int] = field(default_factory=lambda: {
        "nan": 0, "implausible": 0, "out_of_span": 0, "duplicate": 0, "out_of_order": 0, "too_late": 0})
    live: bool = False
    age_s: float = math.inf


@dataclass
class OnlineEstimate:
    """The state at ``t_s`` and what the controllers need (SI). The volumes and PCC quantities are derived
    on first access, so a control loop that needs only lengths and rates does not pay for them."""

    t_s: float
    x: np.ndarray  # (9,) p [Pa], l [m], l' [m/s]
    cov: np.ndarray | None  # (9, 9); None if not asked for
    gyro_bias_rad_s: np.ndarray  # (3,)
    live: dict[str, bool]
    age_s: dict[str, float]  # sample age of each sensor's newest sample (inf: none yet)
    rebuilds: int
    handovers: int = 0  # changes of the factorization between QR and Cholesky (no information lost)
    geometry: Geometry | None = field(repr=False, default=None)
    chamber: Chamber | None = field(repr=False, default=None)

    @property
    def length_m(self) -> np.ndarray:
        return self.x[3:6]

    @property
    def length_rate_m_s(self) -> np.ndarray:
        return self.x[6:9]

    @functools.cached_property
    def volume_m3(self) -> np.ndarray:
        """(3,) chamber volumes (Eq. 15)."""
        return chamber.volume(self.x[3:6], self._chamber())

    @functools.cached_property
    def volume_rate_m3_s(self) -> np.ndarray:
        """(3,) their rates (Eq. 15 differentiated), for the SMC (Eq. 57-61)."""
        return chamber.volume(self.x[6:9], self._chamber())

    def _chamber(self) -> Chamber:
        if self.chamber is None:
            raise ValueError("OnlineEstimate volumes need the chamber parameters, which this estimate was made without")
        return self.chamber

    @functools.cached_property
    def q(self) -> np.ndarray:
        """(l_a [m], kappa_x, kappa_y [rad]) (Eq. 24-27)."""
        if self.geometry is None:
            raise ValueError("OnlineEstimate.q needs the actuator geometry, which this estimate was made without")
        return pcc.q_from_lengths(self.x[3:6], self.geometry)

    @property
    def phi_rad(self) -> float:
        return float(pcc.phi_theta(self.q[1:])[0])

    @property
    def theta_rad(self) -> float:
        return float(pcc.phi_theta(self.q[1:])[1])

    @functools.cached_property
    def tip_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(base_R_tip (3, 3), base_p_tip (3,) [m]) (Eq. 12)."""
        return pcc.tip_pose(self.q)


class SampleGate:
    """The checks of a pushed sample and the sensors' status (module docstring), on an estimator's grid.

    The estimator keeps ``newest_k`` (its newest state) and ``oldest_k`` (the oldest interval a fused
    sample may still fall in: older ones are too late) up to date."""

    def __init__(self, params: Params, grid: Grid, max_lead_s: float):
        self.grid = grid
        self.max_lead_s = max_lead_s  # [s]
        self.status = {kind: SensorStatus() for kind in ACCEPTED}
        self.plausible = Plausible.from_params(params)
        rates = {"pressure": params.sensors.pressure.rate_hz, "imu": params.sensors.imu.orientation_rate_hz,
                 "gyro": params.sensors.imu.gyro_rate_hz}
        latency = {"pressure": params.sensors.pressure.latency_s, "imu": params.sensors.imu.latency_s,
                   "gyro": params.sensors.imu.latency_s}
        self.stale_after_s = {k: latency[k] + 5.0 / rates[k] for k in FUSED}
        self.newest_k = 0
        self.oldest_k = 0

    def admit(self, kind: str, sample_time_s: float, value) -> tuple[int, float, np.ndarray] | None:
        """``(interval k, t [s], values (n,))`` of an accepted sample, None if rejected as duplicated, out
        of order or too late (counted); :class:`SampleError` for what is no sample (module docstring)."""
        st = self.status.get(kind)
        if st is None:
            raise SampleError(f"unknown sensor {kind!r}; expected one of {ACCEPTED}")
        n = VALUES[kind]
        try:
            value = np.array(value, dtype=float).reshape(-1)  # a copy: the caller may reuse its buffer
            t = float(sample_time_s)
        except (TypeError, ValueError):
            raise SampleError(f"{kind}: a sample is a time and {n} numbers") from None
        if value.size != n:
            raise SampleError(f"{kind}: a sample has {n} values, got {value.size}")
        v = value.tolist()
        if not (math.isfinite(t) and all(map(math.isfinite, v))):
            st.rejected["nan"] += 1
            raise SampleError(f"{kind}: non-finite sample at t = {t!r} s")
        if not self.plausible.accepts(kind, v):
            st.rejected["implausible"] += 1
            raise SampleError(f"{kind}: physically impossible sample {v} at t = {t} s")
        grid = self.grid
        newest_s = grid.t0_s + self.newest_k * grid.dt_s
        if not grid.t0_s - self.max_lead_s <= t <= newest_s + self.max_lead_s:
            st.rejected["out_of_span"] += 1
            raise SampleError(f"{kind}: sample time {t} s is more than {self.max_lead_s} s outside the "
                              f"estimator's time line [{grid.t0_s}, {newest_s}] s")
        k = grid.interval(t)
        reason = None
        if t == st.newest_sample_s:
            reason = "duplicate"
        elif t < st.newest_sample_s:
            reason = "out_of_order"
        elif kind != "valve" and k < self.oldest_k:
            reason = "too_late"
        if reason is not None:
            st.rejected[reason] += 1
            return None
        st.newest_sample_s = t
        st.accepted += 1
        return k, t, value

    def admit_into(self, kind: str, sample_time_s: float, value, commands: ValveCommands,
                   pending: dict[str, list[tuple[int, float, np.ndarray]]]) -> bool:
        """:meth:`admit`, then the accepted sample filed: a valve command into ``commands``, a fused sample
        into ``pending[kind]``; True if accepted (the estimators' ``push``)."""
        sample = self.admit(kind, sample_time_s, value)
        if sample is None:
            return False
        if kind == "valve":
            commands.add(sample[0], sample[2])
        else:
            pending[kind].append(sample)
        return True

    def liveness(self, t_now_s: float) -> tuple[dict[str, bool], dict[str, float]]:
        """Each fused sensor's liveness and sample age at ``t_now_s`` (also kept in ``status``)."""
        age, live = {}, {}
        for kind in FUSED:
            st = self.status[kind]
            st.age_s = age[kind] = t_now_s - st.newest_sample_s
            st.live = live[kind] = age[kind] <= self.stale_after_s[kind]
        return live, age


class ValveCommands:
    """The valve commands an online estimator was pushed, by grid interval, and the input over one."""

    def __init__(self):
        self._commands: list[tuple[int, np.ndarray]] = []  # (interval, u [m^2]) in push order

    def add(self, k: int, u_m2: np.ndarray) -> None:
        self._commands.append((k, u_m2))

    def over(self, k: int, any_accepted: bool) -> np.ndarray | None:
        """The valve input (3,) [m^2] over interval k: the mean of its commands, else the newest earlier one
        (zero before the first), as ``estimation.factors.graph.interval_inputs`` offline; None when no
        command was ever accepted (``any_accepted`` False: a log without valve record). Commands before
        k but the newest are forgotten (intervals are asked for in order)."""
        if not any_accepted:
            return None
        cmds = self._commands
        before = 0
        while before < len(cmds) and cmds[before][0] < k:
            before += 1
        del cmds[:max(before - 1, 0)]
        inside = [u for j, u in cmds if j == k]
        if inside:
            return np.asarray(sum(inside)) / len(inside)
        return cmds[0][1] if cmds and cmds[0][0] < k else np.zeros(3)
