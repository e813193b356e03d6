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

import math
import time

import gtsam
import numpy as np
from numba import njit

from estimation.estimate import SHAPE_EXTRA, Estimate
from estimation.factors import keys, process_kernels
from estimation.factors.custom import state_prior
from estimation.factors.graph import GraphBuilder, Measurements, values_of
from estimation.factors.shape import shape_prior
from estimation.online.stream import (  # SampleError re-exported: the loop and the tests know it as fixed_lag's
    ACCEPTED,
    FUSED,
    OnlineEstimate,
    SampleError,  # noqa: F401
    SampleGate,
    SensorStatus,
    ValveCommands,
    checked_now,
    checked_start,
)
from estimation.solvers.smoother import start_sigmas
from models import chamber, system
from models.params import Params
from models.series import Series

# [s] states are marginalised in blocks this long (5 grid steps). Measured (30 s validation-sine, 0.5 s lag):
# p99 tick 5.2 ms marginalising every step, 0.81-0.96 ms every 0.025 s, 1.0-1.1 ms every 0.1 s, 2.2 ms
# every 0.5 s (the cost of one marginalisation grows faster than its block).
MARGINALIZE_EVERY_S = 0.025
WILDFIRE_THRESHOLD = 0.1  # [graph units] see FixedLagEstimator._start
_SI_SCALE = np.outer(keys.SI_PER_GRAPH, keys.SI_PER_GRAPH)  # graph -> SI for a (9, 9) covariance
#: The parts of a tick whose CPU time ``FixedLagEstimator.part_cpu_ns`` adds up (scripts/soak_fixed_lag.py).
PARTS = ("push", "extend", "measurements", "update", "current", "handover")


@njit(cache=True)
def _readout(s_g, cov_g, si_per_graph, si_scale, x, cov):
    """The SI state ``x`` (9,) of a graph state ``s_g`` (15,) (``keys.to_si``) and, unless ``cov_g`` is
    empty, the SI covariance ``cov`` (9, 9) of its graph covariance (15, 15) (an overflow is an infinite
    variance); True if both are finite. One compiled call in place of six numpy ones: ~30 us of a tick on
    a loaded machine, where each numpy call runs from a cold cache after the smoother's update."""
    finite = True
    for i in range(s_g.size):
        finite = finite and math.isfinite(s_g[i])
    for i in range(9):
        x[i] = s_g[i] * si_per_graph[i]
    if cov_g.size:
        for i in range(cov_g.shape[0]):
            for j in range(cov_g.shape[1]):
                finite = finite and math.isfinite(cov_g[i, j])
        for i in range(9):
            for j in range(9):
                cov[i, j] = cov_g[i, j] * si_scale[i, j]
    return finite


class FixedLagEstimator:
    n_ticks: int  # set by :func:`ticks`: the tick count of the log it runs over
    rejected_on_read: int  # set by :func:`ticks`: the samples the cleaning dropped
    def __init__(self, params: Params, t0_s: float, initial_x: np.ndarray, *, lag_s: float | None = None,
                 imu_model: str = "tilt", relinearize_threshold: float = 10.0, shape: str = "pcc"):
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
            shape: ``"pcc"`` or ``"two-piece"`` (a shape state C(k) per step, estimation/factors/shape.py; its
                newest value is :attr:`shape_c_rad`).
        """
        t0_s, initial_x = checked_start(t0_s, initial_x)
        self.params = params
        # The IMU mounting is a calibration here (params.geometry.imu_mounting_rpy_deg, e.g. from the batch
        # smoother's estimate): a variable connected to every IMU factor would make iSAM2 re-eliminate
        # the whole window on every tick (measured: all ~300 variables, ~7 ms a tick).
        self.builder = GraphBuilder(params, t0_s, imu_model=imu_model, estimate_mount=False, shape=shape)
        #: The newest state's shape coordinates c (2,) [rad] (the two-piece shape; None for PCC).
        self.shape_c_rad: np.ndarray | None = None
        self.grid = self.builder.grid
        self.lag_s = params.estimator.lag_s if lag_s is None else float(lag_s)
        if not self.lag_s > 2 * self.grid.dt_s:
            raise ValueError(f"lag_s must exceed two grid steps ({2 * self.grid.dt_s} s), got {self.lag_s}")
        self._threshold = relinearize_threshold
        self._block_steps = max(1, round(MARGINALIZE_EVERY_S / self.grid.dt_s))  # states marginalised at once
        self._lag_steps = math.floor(self.lag_s / self.grid.dt_s)
        # A sample time more than the window before the grid's origin or ahead of the newest state is no
        # time of this run: one such stamp would otherwise hold back every later sample of its sensor.
        self.gate = SampleGate(params, self.grid, max_lead_s=self.lag_s)
        self.status: dict[str, SensorStatus] = self.gate.status
        self.stale_after_s = self.gate.stale_after_s
        self._pending: dict[str, list[tuple[int, float, np.ndarray]]] = {k: [] for k in FUSED}  # (interval, t, z)
        self._commands = ValveCommands()
        self.rebuilds = 0
        self.handovers = 0
        # The window runs on QR until this state, on Cholesky after it (see _smoother): a window and a
        # block of states past the start or a stale pressure, so that those states have left the window.
        self._window_steps = math.ceil(self.lag_s / self.grid.dt_s) + self._block_steps + 1
        self._qr_until_k = self._window_steps
        self.k = 0
        self._no_cov = np.empty((0, 0))
        #: Set to a dict to have each tick's CPU time [ns] added up per part of :data:`PARTS`.
        self.part_cpu_ns: dict[str, int] | None = None
        # The last good estimate and its covariance (graph units), for a restart.
        sigmas = start_sigmas(params)
        self._last_good = (keys.from_si(np.asarray(initial_x, dtype=float)), np.diag(sigmas**2))
        self._c_good = self.builder.shape_guess(self._last_good[0]) if self.builder.shape is not None else None
        self._start(0, self._last_good[0], sigmas)

    # --- input -------------------------------------------------------------------------------------

    def push(self, kind: str, sample_time_s: float, value) -> bool:
        """Queue one sample (SI; IMU: quaternion x, y, z, w; valve: u [m^2]). False if rejected as
        duplicated, out of order or too late (counted in ``status``).

        Raises :class:`SampleError` (nothing queued) for an unknown sensor, a wrong number of values, and,
        counted, for a non-finite value or time, a physically impossible value
        (:class:`~estimation.factors.graph.Plausible`) or a time more than the window before the grid's
        origin or ahead of the newest state (estimation/online/stream.py)."""
        cpu = self.part_cpu_ns
        if cpu is not None:
            start = time.thread_time_ns()
        accepted = self.gate.admit_into(kind, sample_time_s, value, self._commands, self._pending)
        if cpu is not None:
            cpu["push"] = cpu.get("push", 0) + time.thread_time_ns() - start
        return accepted

    # --- the tick ----------------------------------------------------------------------------------

    def estimate(self, t_now_s: float, covariance: bool = True) -> OnlineEstimate:
        """Bring the states up to ``t_now_s``, fuse what arrived, and return the state at now (with its
        marginal covariance unless ``covariance=False``: ~0.09 ms of the ~0.55 ms tick)."""
        cpu = self.part_cpu_ns
        lap = time.thread_time_ns() if cpu is not None else 0
        k_now = max(self.grid.state_at(checked_now(t_now_s)), self.k)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps: dict[int, float] = {}
        s_g = self._last_good[0]
        for k in range(self.k, k_now):
            u = self._input(k)
            s_g = self._predict(s_g, u)
            self._insert(values, stamps, k + 1, s_g)
            for f in self.builder.interval_factors(k, u):
                graph.add(f)
        self.k = self.gate.newest_k = k_now
        self.gate.oldest_k = self._oldest_k()
        if cpu is not None:
            lap = _lap(cpu, "extend", lap)
        self._add_measurements(graph)
        if cpu is not None:
            lap = _lap(cpu, "measurements", lap)
        if t_now_s - self.status["pressure"].newest_sample_s > self.stale_after_s["pressure"]:
            self._qr_until_k = self.k + self._window_steps
        try:
            self.smoother.update(graph, values, stamps)  # type: ignore[arg-type]  # gtsam stub: its Mapping key union rejects dict[int, float]
        except RuntimeError:
            self._rebuild(s_g)
        else:
            factorization = "QR" if self.k < self._qr_until_k else "CHOLESKY"
            if factorization != self._factorization:
                if cpu is not None:
                    lap = _lap(cpu, "update", lap)
                self._handover(factorization)
                if cpu is not None:
                    lap = _lap(cpu, "handover", lap)
        if cpu is not None:
            lap = _lap(cpu, "update", lap)
        out = self._current(t_now_s, covariance)
        if cpu is not None:
            _lap(cpu, "current", lap)
        return out

    # --- internals ---------------------------------------------------------------------------------

    def _oldest_k(self) -> int:
        """The oldest state a new factor may touch: safely inside the window (one step of margin)."""
        return max(self.k - self._lag_steps + 2, self._k_start)

    def _input(self, k: int) -> np.ndarray | None:
        """The valve input over interval k (``ValveCommands.over``)."""
        return self._commands.over(k, self.status["valve"].accepted > 0)

    def _add_measurements(self, graph) -> None:
        """Factors for the pending samples whose interval is complete; too-old ones are counted."""
        oldest, k_now = self.gate.oldest_k, self.k
        for kind, pend in self._pending.items():
            if not pend:
                continue
            ready, keep = [], []
            for item in pend:
                if item[0] < oldest:
                    self.status[kind].rejected["too_late"] += 1
                elif item[0] < k_now:
                    ready.append(item)
                else:
                    keep.append(item)
            if ready:
                t = np.array([r[1] for r in ready])
                for _, f in self.builder.measurement_factors(kind, t, np.array([r[2] for r in ready])):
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
        if self._c_good is not None:  # the shape's walk: its newest estimate carried on
            values.insert(keys.C(k), self._c_good)
            stamps[keys.C(k)] = stamps[keys.S(k)]

    def _thresholds(self) -> gtsam.ISAM2ThresholdMap:
        """Relinearisation thresholds per variable kind, in graph units, scaled by ``relinearize_threshold``
        (1 = a change that moves a prediction by a fraction of its sensor's noise)."""
        t = self._threshold
        out = gtsam.ISAM2ThresholdMap()
        for letter, vec in (("s", [0.5] * 3 + [0.02] * 3 + [2.0] * 3 + [0.2] * 3 + [0.5] * 3), ("m", [0.5] * 3),
                            ("c", [1.0] * keys.CDIM)):  # c [mrad]: 1 mrad moves the marker by ~0.01 mm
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
        self.gate.oldest_k = self._oldest_k()
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        stamps: dict[int, float] = {}
        graph.add(state_prior(k, s_g, sigmas))
        if self._c_good is not None:
            shape = self.builder.shape
            assert shape is not None
            graph.add(shape_prior(k, self._c_good, shape.prior_sigma))
            for f in self.builder.start_factors(k):
                graph.add(f)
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
        cov_g = sm.marginalCovariance(keys.S(k)) if covariance else self._no_cov
        x, cov = np.empty(9), np.empty((9, 9)) if covariance else self._no_cov
        c_g = sm.calculateEstimateVector(keys.C(k)) if self._c_good is not None else None
        if _readout(s_g, cov_g, keys.SI_PER_GRAPH, _SI_SCALE, x, cov):
            self._last_good = (s_g, cov_g if covariance else self._last_good[1])
            if c_g is not None and np.all(np.isfinite(c_g)):
                self._c_good = c_g
                self.shape_c_rad = c_g * keys.RAD_PER_UNIT
        live, age = self.gate.liveness(t_now_s)
        return OnlineEstimate(self.grid.t0_s + k * self.grid.dt_s, x, cov if covariance else None,
                              s_g[keys.SB] * keys.RAD_S_PER_UNIT, live, age, self.rebuilds, self.handovers,
                              self.params.geometry, self.params.chamber)


def _lap(cpu: dict[str, int], part: str, since_ns: int) -> int:
    """Add the CPU time since ``since_ns`` to ``cpu[part]``; the time now."""
    now = time.thread_time_ns()
    cpu[part] = cpu.get(part, 0) + now - since_ns
    return now


def ticks(channels: dict[str, Series], params: Params, *, lag_s: float | None = None, imu_model: str = "tilt",
          shape: str = "pcc"):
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
    est = FixedLagEstimator(params, t0, x0, lag_s=lag_s, imu_model=imu_model, shape=shape)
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
           progress=None, observer=None, shape: str = "pcc") -> Estimate:
    """What the estimator reported at each tick ("now") of :func:`ticks`, with the tick's compute time in
    ``extra['tick_ms']`` (and the shape's c in ``extra[SHAPE_EXTRA]`` with ``shape="two-piece"``). ``observer``:
    called after every tick with that tick's row as an Estimate of one state (a live view)."""
    rows = []
    for est, e, tick_ms in ticks(channels, params, lag_s=lag_s, imu_model=imu_model, shape=shape):
        rejected = est.rejected_on_read + sum(sum(st.rejected.values()) for st in est.status.values())
        rows.append((e.t_s, e.x, e.cov, e.gyro_bias_rad_s, tick_ms, [float(e.live[kind]) for kind in FUSED],
                     e.rebuilds, e.handovers, rejected) + (() if est.shape_c_rad is None else (est.shape_c_rad,)))
        if observer is not None:
            observer(_estimate(rows[-1:]))
        if progress is not None and len(rows) % 1000 == 0:
            progress(len(rows) / est.n_ticks)
    return _estimate(rows)


def _estimate(rows: list[tuple]) -> Estimate:
    """The Estimate of :func:`replay`'s rows."""
    columns = [np.array(c, dtype=float) for c in zip(*rows, strict=True)]
    t, x, cov, bias, tick, live, rebuilds, handovers, rejected = columns[:9]
    shape = {SHAPE_EXTRA: columns[9]} if len(columns) > 9 else {}
    return Estimate("fixed-lag", t, x, cov, {"gyro_bias_rad_s": bias, "tick_ms": tick, "rebuilds": rebuilds,
                                             "handovers": handovers,
                                             "rejected_total": rejected}
                    | {f"{kind}_live": live[:, i] for i, kind in enumerate(FUSED)} | shape)
