"""The online estimator a control loop calls every tick: a fixed-lag smoother over the same factors as
the batch smoother (estimation/graph.py), on ``gtsam.IncrementalFixedLagSmoother``.

Per tick the loop calls :meth:`FixedLagEstimator.push` for what arrived (each sample with its sensor
sample time) and then :meth:`FixedLagEstimator.estimate` with the current time. The estimate at "now"
is the newest grid state: the process model carries it across the latency of the newest samples, and
a late sample attaches to the past states around its sample time while they are in the window.

Speed (gtsam-notes 1, 4): the linearisation point is held for the smoother's lifetime (callbacks then
see it without a copy), thresholds are in the graph's well-scaled units, factor slots are reused; the
window is factored by Cholesky, by QR in its first window and while the pressure is stale, where
Cholesky fails (``FixedLagEstimator._smoother``), moved between the two without loss.
Faults: ``push`` refuses what is not a sample (an unknown sensor, a wrong number of values) and what
no sensor can report (NaN, a physically impossible value, a time far from the estimator's) with a
:class:`SampleError` before anything reaches GTSAM, counting the latter; duplicated, out-of-order and
too-old samples are rejected and counted. Every new state is determinate on its own (the process
factor connects all 15 of its numbers to the previous state), so a sensor that stops, or all of them,
leaves the estimator running on the model and the others (the covariance grows, ``status`` and the
estimate's ``live`` say which sensor is stale). A solver failure (``RuntimeError``, after which GTSAM's
smoother is broken for good) is survived by rebuilding the smoother from the last good estimate and
covariance; the rebuild cannot fail (it falls back to the weak start prior).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from estimation.estimate import Estimate
from estimation.factors import keys, process_kernels
from estimation.factors.custom import state_prior
from estimation.factors.graph import GraphBuilder, Measurements, Plausible, values_of
from estimation.solvers.smoother import start_sigmas
from models import chamber, pcc, system
from models.params import Geometry, Params
from models.series import Series

FUSED = ("pressure", "imu", "gyro")
# [s] states are marginalised in blocks this long (5 grid steps). Measured (30 s validation-sine, 0.5 s lag):
# p99 tick 5.2 ms marginalising every step, 0.81-0.96 ms every 0.025 s, 1.0-1.1 ms every 0.1 s, 2.2 ms
# every 0.5 s (the cost of one marginalisation grows faster than its block).
MARGINALIZE_EVERY_S = 0.025
ACCEPTED = FUSED + ("valve",)
WILDFIRE_THRESHOLD = 0.1  # [graph units] see FixedLagEstimator._start
VALUES = {"pressure": 3, "imu": 4, "gyro": 3, "valve": 3}  # numbers in one sample of each sensor
_SI_SCALE = np.outer(keys.SI_PER_GRAPH, keys.SI_PER_GRAPH)  # graph -> SI for a (9, 9) covariance


class SampleError(ValueError):
    """A pushed sample that is no sample (one line): nothing of it reached the estimator."""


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
    """The state at ``t_s`` and what the controllers need (SI). The PCC quantities are derived on
    first access, so a control loop that needs only lengths and volumes does not pay for them."""

    t_s: float
    x: np.ndarray  # (9,) p [Pa], l [m], l' [m/s]
    cov: np.ndarray | None  # (9, 9); None if not asked for
    gyro_bias_rad_s: np.ndarray  # (3,)
    volume_m3: np.ndarray  # (3,) Eq. 15
    volume_rate_m3_s: np.ndarray  # (3,) for the SMC (Eq. 57-61)
    live: dict[str, bool]
    age_s: dict[str, float]  # sample age of each sensor's newest sample (inf: none yet)
    rebuilds: int
    handovers: int = 0  # changes of the factorization between QR and Cholesky (no information lost)
    geometry: Geometry | None = field(repr=False, default=None)

    @property
    def length_m(self) -> np.ndarray:
        return self.x[3:6]

    @property
    def length_rate_m_s(self) -> np.ndarray:
        return self.x[6:9]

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


class FixedLagEstimator:
    n_ticks: int  # set by :func:`ticks`: the tick count of the log it runs over
    rejected_on_read: int  # set by :func:`ticks`: the samples the cleaning dropped
    def __init__(self, params: Params, t0_s: float, initial_x: np.ndarray, *, lag_s: float | None = None,
                 imu_model: str = "tilt", relinearize_threshold: float = 10.0):
        """An online estimator whose state grid starts at ``t0_s``.

        Args:
            params: the model and estimator parameters (``models.params.load``); the grid step is
                ``1 / params.estimator.rate_hz`` and the IMU mounting ``params.geometry.imu_mounting_rpy_deg``
                is taken as calibrated (``spa identify``).
            t0_s: the time [s] of the first grid state, on the clock of the samples' sample times
                (e.g. the first pressure sample's).
            initial_x: (9,) the state at ``t0_s`` in SI units: chamber pressures p [Pa], chamber lengths
                l [m], length rates l' [m/s]; e.g. the measured pressures, the static lengths
                ``models.chamber.static_length(p, params)`` and zero rates. It is a prior with the start
                sigmas of ``params.estimator``, so a rough guess converges within the first window.
            lag_s: the window [s] of past states kept and smoothed (default ``params.estimator.lag_s``);
                it must exceed two grid steps (ValueError).
            imu_model: the IMU factor: ``"tilt"`` (gravity direction) or ``"gamma"`` (the paper's tilt angles).
            relinearize_threshold: iSAM2's relinearisation threshold, in the graph's scaled units.
        """
        self.params = params
        # The IMU mounting is a calibration here (params.geometry.imu_mounting_rpy_deg, e.g. from the batch
        # smoother's estimate): a variable connected to every IMU factor would make iSAM2 re-eliminate
        # the whole window on every tick (measured: all ~300 variables, ~7 ms a tick).
        self.builder = GraphBuilder(params, t0_s, imu_model=imu_model, estimate_mount=False)
        self.grid = self.builder.grid
        self.lag_s = params.estimator.lag_s if lag_s is None else float(lag_s)
        if not self.lag_s > 2 * self.grid.dt_s:
            raise ValueError(f"lag_s must exceed two grid steps ({2 * self.grid.dt_s} s), got {self.lag_s}")
        self._threshold = relinearize_threshold
        self._block_steps = max(1, round(MARGINALIZE_EVERY_S / self.grid.dt_s))  # states marginalised at once
        self._lag_steps = math.floor(self.lag_s / self.grid.dt_s)
        self.status = {kind: SensorStatus() for kind in ACCEPTED}
        self._plausible = Plausible.from_params(params)
        # [s] A sample time more than this before the grid's origin or ahead of the newest state is no
        # time of this run: one such stamp would otherwise hold back every later sample of its sensor.
        self.max_lead_s = self.lag_s
        rates = {"pressure": params.sensors.pressure.rate_hz, "imu": params.sensors.imu.orientation_rate_hz,
                 "gyro": params.sensors.imu.gyro_rate_hz}
        latency = {"pressure": params.sensors.pressure.latency_s, "imu": params.sensors.imu.latency_s,
                   "gyro": params.sensors.imu.latency_s}
        # A sensor is stale when its newest sample is older than its latency plus five periods.
        self.stale_after_s = {k: latency[k] + 5.0 / rates[k] for k in FUSED}
        self._pending: dict[str, list[tuple[float, np.ndarray]]] = {k: [] for k in FUSED}
        self._commands: list[tuple[int, np.ndarray]] = []  # (interval, u [m^2])
        self.rebuilds = 0
        self.handovers = 0
        # The window runs on QR until this state, on Cholesky after it (see _smoother): a window and a
        # block of states past the start or a stale pressure, so that those states have left the window.
        self._window_steps = math.ceil(self.lag_s / self.grid.dt_s) + self._block_steps + 1
        self._qr_until_k = self._window_steps
        self.k = 0
        self._area = params.chamber.area_m2
        # The last good estimate and its covariance (graph units), for a restart.
        sigmas = start_sigmas(params)
        self._last_good = (keys.from_si(np.asarray(initial_x, dtype=float)), np.diag(sigmas**2))
        self._start(0, self._last_good[0], sigmas)

    # --- input -------------------------------------------------------------------------------------

    def push(self, kind: str, sample_time_s: float, value) -> bool:
        """Queue one sample (SI; IMU: quaternion x, y, z, w; valve: u [m^2]). False if rejected as
        duplicated, out of order or too late (counted in ``status``).

        Raises :class:`SampleError` (nothing queued) for an unknown sensor, a wrong number of values, and,
        counted, for a non-finite value or time, a physically impossible value
        (:class:`~estimation.factors.graph.Plausible`) or a time more than ``max_lead_s`` before the grid's
        origin or ahead of the newest state."""
        st = self.status.get(kind)
        if st is None:
            raise SampleError(f"unknown sensor {kind!r}; expected one of {ACCEPTED}")
        try:
            value = np.asarray(value, dtype=float).reshape(-1)
            t = float(sample_time_s)
        except (TypeError, ValueError):
            raise SampleError(f"{kind}: a sample is a time and {VALUES[kind]} numbers") from None
        if value.size != VALUES[kind]:
            raise SampleError(f"{kind}: a sample has {VALUES[kind]} values, got {value.size}")
        v = value.tolist()
        if not (math.isfinite(t) and all(map(math.isfinite, v))):
            st.rejected["nan"] += 1
            raise SampleError(f"{kind}: non-finite sample at t = {t!r} s")
        if not self._plausible.accepts(kind, v):
            st.rejected["implausible"] += 1
            raise SampleError(f"{kind}: physically impossible sample {v} at t = {t} s")
        newest_s = self.grid.t0_s + self.k * self.grid.dt_s
        if not self.grid.t0_s - self.max_lead_s <= t <= newest_s + self.max_lead_s:
            st.rejected["out_of_span"] += 1
            raise SampleError(f"{kind}: sample time {t} s is more than {self.max_lead_s} s outside the "
                              f"estimator's time line [{self.grid.t0_s}, {newest_s}] s")
        reason = None
        if t == st.newest_sample_s:
            reason = "duplicate"
        elif t < st.newest_sample_s:
            reason = "out_of_order"
        elif kind != "valve" and self.grid.interval(t) < self._oldest_k():
            reason = "too_late"
        if reason is not None:
            st.rejected[reason] += 1
            return False
        st.newest_sample_s = t
        st.accepted += 1
        if kind == "valve":
            self._commands.append((self.grid.interval(t), value))
        else:
            self._pending[kind].append((t, value))
        return True

    # --- the tick ----------------------------------------------------------------------------------

    def estimate(self, t_now_s: float, covariance: bool = True) -> OnlineEstimate:
        """Bring the states up to ``t_now_s``, fuse what arrived, and return the state at now (with its
        marginal covariance unless ``covariance=False``: ~0.09 ms of the ~0.55 ms tick)."""
        k_now = max(self.grid.state_at(t_now_s), self.k)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps: dict[int, float] = {}
        s_g = self._last_good[0]
        for k in range(self.k, k_now):
            u = self._input(k)
            s_g = self._predict(s_g, u)
            self._insert(values, stamps, k + 1, s_g)
            for f in self.builder.interval_factors(k, u):
                graph.add(f)
        self.k = k_now
        self._add_measurements(graph)
        if t_now_s - self.status["pressure"].newest_sample_s > self.stale_after_s["pressure"]:
            self._qr_until_k = self.k + self._window_steps
        try:
            self.smoother.update(graph, values, stamps)  # type: ignore[arg-type]  # gtsam stub: its Mapping key union rejects dict[int, float]
        except RuntimeError:
            self._rebuild(s_g)
        else:
            factorization = "QR" if self.k < self._qr_until_k else "CHOLESKY"
            if factorization != self._factorization:
                self._handover(factorization)
        return self._current(t_now_s, covariance)

    # --- internals ---------------------------------------------------------------------------------

    def _oldest_k(self) -> int:
        """The oldest state a new factor may touch: safely inside the window (one step of margin)."""
        return max(self.k - self._lag_steps + 2, self._k_start)

    def _input(self, k: int) -> np.ndarray | None:
        """The valve input over interval k: mean of its commands, else the newest earlier one (zero before
        the first); None when no valve command has been accepted (no valve record)."""
        if self.status["valve"].accepted == 0:
            return None
        cmds = self._commands
        before = 0
        while before < len(cmds) and cmds[before][0] < k:
            before += 1
        del cmds[:max(before - 1, 0)]  # of the commands before the interval, only the newest is needed
        inside = [u for j, u in cmds if j == k]
        if inside:
            return np.asarray(sum(inside)) / len(inside)
        return cmds[0][1] if cmds and cmds[0][0] < k else np.zeros(3)

    def _add_measurements(self, graph) -> None:
        """Factors for the pending samples whose interval is complete; too-old ones are counted."""
        oldest = self._oldest_k()
        for kind, pend in self._pending.items():
            if not pend:
                continue
            ready, keep = [], []
            for item in pend:
                k = self.grid.interval(item[0])
                if k < oldest:
                    self.status[kind].rejected["too_late"] += 1
                elif k < self.k:
                    ready.append(item)
                else:
                    keep.append(item)
            if ready:
                t = np.array([r[0] for r in ready])
                for _, f in self.builder.measurement_factors(kind, t, np.array([r[1] for r in ready])):
                    graph.add(f)
            self._pending[kind] = keep

    def _predict(self, s_g, u):
        """The process model over one step in graph units (the mean of the process factors)."""
        ctx, out = self.builder.ctx, np.empty(keys.DIM)
        process_kernels.predict(s_g, np.zeros(3) if u is None else u, u is not None, ctx.dt_s, system.SUBSTEPS,
                                keys.PA_PER_UNIT, keys.M_PER_UNIT, keys.W_TO_LENGTH_RATE, ctx.noise.disturbance_phi,
                                ctx.process, out)
        return out

    def _insert(self, values, stamps, k, s_g):
        # Timestamps are quantised to the marginalisation period: the smoother then marginalises a
        # block of states every period instead of one state every tick (each marginalisation forces a
        # re-elimination with ordering constraints). Blocks count steps from the grid's origin (integer
        # arithmetic): on Unix time the same states are marginalised together as from zero.
        values.insert(keys.S(k), s_g)
        stamps[keys.S(k)] = (k // self._block_steps) * self._block_steps * self.grid.dt_s

    def _thresholds(self) -> gtsam.ISAM2ThresholdMap:
        """Relinearisation thresholds per variable kind, in graph units, scaled by ``relinearize_threshold``
        (1 = a change that moves a prediction by a fraction of its sensor's noise)."""
        t = self._threshold
        out = gtsam.ISAM2ThresholdMap()
        for letter, vec in (("s", [0.5] * 3 + [0.02] * 3 + [2.0] * 3 + [0.2] * 3 + [0.5] * 3), ("m", [0.5] * 3)):
            out.insert((letter, t * np.asarray(vec)))
        return out

    def _smoother(self, factorization: str) -> None:
        """A new, empty smoother on ``factorization`` (``"QR"`` or ``"CHOLESKY"``).

        Cholesky is ~0.1 ms a tick faster than QR (median CPU time 0.73 vs 0.82 ms, both in one process
        over 20 s of validation-sine), but it works on the normal equations, whose condition number
        reaches ~1e12 (the window's Hessian in graph units, measured at the failures): its largest
        eigenvalue, ~1e8, is the gyro's pin on the differential length increments, its smallest, ~1e-5,
        the common length rate, which nothing but the model pins in the first ticks (the start prior of
        50 mm/s) and while the pressure is stale (the common mode then rests on the valve model alone).
        There GTSAM's ``choleskyPartial`` rejects a clique and the update throws (measured: a rebuild at
        0.016 s, and on every tick from 0.2 s into a 0.5 s pressure dropout on; with every sensor silent,
        none). QR factors the whitened Jacobian itself and runs through both, so the window runs on QR
        from the start and while the pressure is stale, and on Cholesky from one window after it is live
        again (``estimate``, ``_handover``)."""
        prm = gtsam.ISAM2Params()
        prm.setRelinearizeThreshold(self._thresholds())
        prm.setFactorization(factorization)
        # Back-substitution stops where a state's update changes by less than this (graph units): the
        # newest state comes from the root and is exact; older ones only feed the relinearisation check,
        # whose thresholds are 50x coarser. Measured: median tick -10 %, accuracy unchanged.
        gauss_newton = gtsam.ISAM2GaussNewtonParams()
        gauss_newton.setWildfireThreshold(WILDFIRE_THRESHOLD)
        prm.setOptimizationParams(gauss_newton)
        prm.findUnusedFactorSlots = True
        self.smoother = gtsam.IncrementalFixedLagSmoother(self.lag_s, prm)
        self._factorization = factorization

    def _start(self, k: int, s_g, sigmas) -> None:
        """A new smoother on QR whose first state is k, with priors from an estimate and its covariance."""
        self._smoother("QR")
        self._qr_until_k = max(self._qr_until_k, k + self._window_steps)
        self._k_start = k
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps: dict[int, float] = {}
        graph.add(state_prior(k, s_g, sigmas))
        self._insert(values, stamps, k, s_g)
        self.smoother.update(graph, values, stamps)  # type: ignore[arg-type]  # gtsam stub: its Mapping key union rejects dict[int, float]
        # Held for the smoother's life: callbacks then see this object, not a copy (gtsam-notes 1).
        self._lp = self.smoother.getLinearizationPoint()

    def _handover(self, factorization: str) -> None:
        """Move the window to a new smoother on ``factorization``: the same factors (the marginal of the
        states already gone included), linearisation point and timestamps, so nothing is lost; the new
        smoother's first update eliminates the whole window once (measured 22 ms on a loaded machine, once
        per change: at ~0.53 s, and twice per pressure dropout). Should Cholesky
        fail on it, the window goes to QR; should QR fail too, the estimator rebuilds."""
        old = self.smoother
        factors = old.getFactors()
        graph = gtsam.NonlinearFactorGraph()
        for i in range(factors.size()):
            if factors.exists(i):
                graph.add(factors.at(i))
        stamps = old.timestamps()
        values = gtsam.Values(old.getLinearizationPoint())
        self.handovers += 1
        for fact in [factorization] if factorization == "QR" else [factorization, "QR"]:
            self._smoother(fact)
            try:
                self.smoother.update(graph, values, stamps)  # type: ignore[arg-type]  # gtsam stub: its Mapping key union rejects dict[int, float]
            except RuntimeError:  # Cholesky found the window indeterminate after all: QR for a window more
                self._qr_until_k = self.k + self._window_steps
                continue
            self._lp = self.smoother.getLinearizationPoint()
            return
        self._rebuild(self._last_good[0])

    def _rebuild(self, s_g) -> None:
        """After a solver failure: a fresh smoother at the newest state, from the last good estimate
        propagated to it, with that estimate's standard deviations doubled (the failed update is lost),
        never tighter than a tenth of the start prior's nor wider than a thousand times it. Cannot fail:
        a prior on every number of one state is a determinate system; should even that fail (a
        non-finite estimate), the smoother restarts from the last good estimate on the start prior."""
        self.rebuilds += 1
        start = start_sigmas(self.params)
        sd = 2.0 * np.sqrt(np.abs(np.diag(self._last_good[1])))
        sd = np.clip(np.where(np.isfinite(sd), sd, start), 0.1 * start, 1e3 * start)
        if not np.all(np.isfinite(s_g)):
            s_g = self._last_good[0]
        try:
            self._start(self.k, s_g, sd)
        except RuntimeError:
            self._start(self.k, self._last_good[0], start)

    def _current(self, t_now_s: float, covariance: bool) -> OnlineEstimate:
        k = self.k
        sm = self.smoother
        s_g = sm.calculateEstimateVector(keys.S(k))
        x = keys.to_si(s_g)
        cov = None
        if covariance:
            cov_g = sm.marginalCovariance(keys.S(k))
            if np.isfinite(s_g).all() and np.isfinite(cov_g).all():
                self._last_good = (s_g, cov_g)
            with np.errstate(over="ignore"):  # an overflow is an infinite variance, not a warning
                cov = cov_g[:9, :9] * _SI_SCALE
        elif np.isfinite(s_g).all():
            self._last_good = (s_g, self._last_good[1])
        age, live = {}, {}
        for kind in FUSED:
            st = self.status[kind]
            st.age_s = age[kind] = t_now_s - st.newest_sample_s
            st.live = live[kind] = bool(age[kind] <= self.stale_after_s[kind])
        return OnlineEstimate(float(self.grid.time(k)), x, cov, s_g[keys.SB] * keys.RAD_S_PER_UNIT,
                              chamber.volume(x[3:6], self.params.chamber), self._area * x[6:9], live, age,
                              self.rebuilds, self.handovers, self.params.geometry)


def ticks(channels: dict[str, Series], params: Params, *, lag_s: float | None = None, imu_model: str = "tilt"):
    """Run a :class:`FixedLagEstimator` over a log as the control loop would: the log's samples, cleaned
    as every estimator's are (``Measurements.from_channels``), pushed in arrival order, one ``estimate``
    per grid step. Yields ``(estimator, estimate, tick_ms)`` per tick, where ``tick_ms`` is the compute
    time of the tick: the ``push`` of what arrived since the last one and the ``estimate``;
    ``estimator.n_ticks`` is the tick count, ``estimator.rejected_on_read`` what the cleaning dropped."""
    meas = Measurements.from_channels(channels, params)
    stream: list[tuple[float, float, str, np.ndarray]] = []  # (arrival, sample, kind, value) of the cleaned samples
    for kind in ACCEPTED:
        if meas.has(kind):
            s = meas.series[kind]
            stream += zip(s.arrival_time_s.tolist(), s.sample_time_s.tolist(), [kind] * len(s), values_of(kind, s),
                          strict=True)
    stream.sort(key=lambda e: e[0])
    first_pressure = meas.series["pressure"]
    t0 = float(first_pressure.arrival_time_s[0])
    p0 = values_of("pressure", first_pressure)[0]
    x0 = np.concatenate([p0, chamber.static_length(p0, params), np.zeros(3)])
    est = FixedLagEstimator(params, t0, x0, lag_s=lag_s, imu_model=imu_model)
    est.n_ticks = est.grid.interval(stream[-1][0]) + 1
    est.rejected_on_read = sum(r.total for r in meas.rejected.values())
    # The tick each sample has arrived by (on the grid's own arithmetic: exact on Unix time too).
    arrived_at = est.grid.states_at([e[0] for e in stream]).tolist()
    i = 0
    for j in range(est.n_ticks):
        t_now = float(est.grid.time(j))
        start = time.perf_counter()
        while i < len(stream) and arrived_at[i] <= j:
            _, ts, kind, v = stream[i]
            est.push(kind, ts, v)
            i += 1
        e = est.estimate(t_now)
        yield est, e, (time.perf_counter() - start) * 1e3


def replay(channels: dict[str, Series], params: Params, *, lag_s: float | None = None, imu_model: str = "tilt",
           progress=None, observer=None) -> Estimate:
    """What the estimator reported at each tick ("now") of :func:`ticks`, with the tick's compute time in
    ``extra['tick_ms']``. ``observer``: called after every tick with that tick's row as an Estimate of
    one state (a live view)."""
    rows = []
    for est, e, tick_ms in ticks(channels, params, lag_s=lag_s, imu_model=imu_model):
        rejected = est.rejected_on_read + sum(sum(st.rejected.values()) for st in est.status.values())
        rows.append((e.t_s, e.x, e.cov, e.gyro_bias_rad_s, tick_ms, [float(e.live[kind]) for kind in FUSED],
                     e.rebuilds, e.handovers, rejected))
        if observer is not None:
            observer(_estimate(rows[-1:]))
        if progress is not None and len(rows) % 1000 == 0:
            progress(len(rows) / est.n_ticks)
    return _estimate(rows)


def _estimate(rows: list[tuple]) -> Estimate:
    """The Estimate of :func:`replay`'s rows."""
    columns = (np.array(c, dtype=float) for c in zip(*rows, strict=True))
    t, x, cov, bias, tick, live, rebuilds, handovers, rejected = columns
    return Estimate("fixed-lag", t, x, cov, {"gyro_bias_rad_s": bias, "tick_ms": tick, "rebuilds": rebuilds,
                                             "handovers": handovers,
                                             "rejected_total": rejected}
                    | {f"{kind}_live": live[:, i] for i, kind in enumerate(FUSED)})
