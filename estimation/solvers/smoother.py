"""Offline batch smoothing of a whole log: Gauss-Newton/LM driven from Python over overlapping chunks.

Two solvers, one graph (:class:`BatchGraph`, from the GraphBuilder the online estimator uses too):

- ``chain`` (default, estimation/chain.py): the normal equations assembled by the factors' own numba
  kernels and solved along the chain by block Cholesky; chunks run on every core (600 s of log in
  4.5-5.0 s on 2 cores, `spa bench`).
- ``gtsam`` (the reference): the same factors as GTSAM factors, linearised by GTSAM and solved by
  multifrontal QR. GTSAM's own optimizers copy the whole ``Values`` on every CustomFactor callback
  (gtsam-notes 1), so the iterations run here on a Python-owned ``Values``: linearise, solve, retract,
  with Levenberg-Marquardt damping (a ``sqrt(lambda) I`` prior per variable) only when a step does not
  lower the error. QR, not GTSAM's Cholesky: the gyro pins the chambers' differential rates some 1e4
  times more tightly than the dynamics pin their common rate, the normal equations' condition number
  reaches ~1e13 and GTSAM's Cholesky reports an indeterminate system (measured on a 10 s
  validation-sine log). The chain solver agrees with it to 1e-6 mm and 1e-6 in the standard deviations
  (tests/estimation/test_chain.py).

Long logs are cut into overlapping chunks; each chunk's edges are discarded, so the result does not
depend on the cut. Marginal covariances are those of the last Gauss-Newton step's linearisation.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field

import gtsam
import numpy as np

from estimation.solvers import chain
from estimation.factors import keys
from estimation.estimate import Estimate
from estimation.factors.custom import mounting_prior, state_prior
from estimation.factors.graph import GraphBuilder, Measurements, interval_inputs, values_of
from models import chamber, orientation, reconstruction
from models.params import Params


SOLVERS = ("chain", "gtsam")


@dataclass(frozen=True)
class SmootherOptions:
    chunk_s: float = 60.0
    overlap_s: float = 2.0
    max_iterations: int = 15
    relative_tolerance: float = 1e-3  # measured (120 s validation-sine): 3 iterations, not 4 at 1e-4; the states move by < 0.02 sd
    covariance: bool = True
    imu_model: str = "tilt"
    fuse_camera: bool = False
    solver: str = "chain"  # estimation/chain.py; "gtsam": GTSAM's QR on the same factors (the reference)
    threads: int | None = None  # chunks solved at once (chain solver); None: one per CPU


@dataclass
class SolveReport:
    iterations: int
    initial_error: float
    final_error: float
    bayes_tree: object = field(default=None, repr=False)  # QR Bayes tree of the last accepted step


def start_sigmas(params: Params) -> np.ndarray:
    """Standard deviations (15,) of a weak prior that only fixes where an estimate starts (graph units)."""
    sig_w = params.estimator.disturbance_m_s2 / keys.M_S2_PER_UNIT
    sig_b = np.radians(params.sensors.imu.gyro_bias_deg_s) / keys.RAD_S_PER_UNIT
    return np.repeat([10.0, 2.0, 50.0, sig_w, sig_b], 3)  # kPa, mm, mm/s, m/s^2, mrad/s


def initial_guess(meas: Measurements, grid_times: np.ndarray, params: Params) -> np.ndarray:
    """A drift-free first guess on the grid (graph units): pressures interpolated from the samples,
    lengths from the static inverse model (Eq. 32-43) at the IMU samples, or from the static lengths
    (Eq. 40-42) without an IMU; rates by differences; zero disturbance and gyro bias. (N, 15)."""
    ps = meas.series["pressure"]
    pv = values_of("pressure", ps)
    p = np.column_stack([np.interp(grid_times, ps.sample_time_s, pv[:, i]) for i in range(3)])
    if meas.has("imu"):
        imu = meas.series["imu"]
        p_at_imu = np.column_stack([np.interp(imu.sample_time_s, ps.sample_time_s, pv[:, i]) for i in range(3)])
        static = reconstruction.static_inverse(values_of("imu", imu), p_at_imu, params)
        l = np.column_stack([np.interp(grid_times, imu.sample_time_s, static.length_m[:, i]) for i in range(3)])
    else:
        l = chamber.static_length(p, params)
    ld = np.gradient(l, grid_times, axis=0) if grid_times.size > 1 else np.zeros_like(l)
    return keys.from_si(np.hstack([p, l, ld]))


def gauss_newton(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
                 relative_tolerance: float) -> tuple[gtsam.Values, SolveReport]:
    """Minimise ``graph`` from ``values``: Gauss-Newton steps, LM damping when a step fails."""
    err0 = err = graph.error(values)
    damping, it, last_tree = chain.Damping(), 0, None
    for it in range(1, max_iterations + 1):
        lin = graph.linearize(values)
        if damping.lam > 0.0:
            for key in values.keys():
                dim = values.atVector(key).size
                lin.push_back(gtsam.JacobianFactor(key, np.sqrt(damping.lam) * np.eye(dim), np.zeros(dim),
                                                   gtsam.noiseModel.Unit.Create(dim)))
        tree = lin.eliminateMultifrontal(None, gtsam.EliminateQR)
        candidate = values.retract(tree.optimize())
        new = graph.error(candidate)
        if new <= err:
            done = chain.converged(err, new, relative_tolerance)
            values, err, last_tree = candidate, new, (tree if damping.lam == 0.0 else None)
            damping.accept()
            if done:
                break
        elif not damping.reject():
            break
    return values, SolveReport(it, err0, err, last_tree)


def _chunks(n_states: int, dt_s: float, opts: SmootherOptions) -> list[tuple[int, int, int, int]]:
    """(lo, hi, keep_lo, keep_hi): solve states [lo, hi), keep [keep_lo, keep_hi)."""
    size = max(int(round(opts.chunk_s / dt_s)), 2)
    pad = int(round(opts.overlap_s / dt_s))
    out = []
    for keep_lo in range(0, n_states, size):
        keep_hi = min(keep_lo + size, n_states)
        out.append((max(keep_lo - pad, 0), min(keep_hi + pad, n_states), keep_lo, keep_hi))
    return out


def _marginals(graph, values, lo: int, hi: int, tree=None) -> np.ndarray:
    """Marginal covariance of each state (hi - lo, 15, 15), graph units, from a QR Bayes tree: the last
    Gauss-Newton step's (linearised one converged step before the solution) or one made here."""
    if tree is None:
        tree = graph.linearize(values).eliminateMultifrontal(None, gtsam.EliminateQR)
    return np.array([tree.marginalCovariance(keys.S(k)) for k in range(lo, hi)])


def _samples(builder: GraphBuilder, meas: Measurements, kind: str) -> chain.Samples:
    """A sensor's samples located on the grid, in what the chain solver's kernels take."""
    if not meas.has(kind):
        return chain.Samples.empty(3)
    s = meas.series[kind]
    k, tau = builder.grid.locate(s.sample_time_s)
    v = values_of(kind, s)
    if kind == "pressure":
        v = v / keys.PA_PER_UNIT
    elif kind == "imu":
        v = orientation.up_from_quaternion(v)
    return chain.Samples(k, tau, np.ascontiguousarray(v))


class BatchGraph:
    """A log's batch problem: the grid, the first guess, and the factors of any range of states, for
    either solver. With the chain solver the hot kinds (chain.py) stay arrays; every other factor is
    made once as a GTSAM factor, with the interval it needs."""

    BULK = ("pressure", "imu", "gyro")  # chain.Problem's sample arrays, in its order

    def __init__(self, meas: Measurements, params: Params, options: SmootherOptions):
        if options.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {options.solver!r}")
        self.options = options
        t_first, t_last = meas.time_span()
        self.builder = GraphBuilder(params, t_first, imu_model=options.imu_model, fuse_camera=options.fuse_camera)
        self.n = self.builder.grid.states_until(t_last)
        self.times = self.builder.grid.time(np.arange(self.n))
        self.u = interval_inputs(meas.series.get("valve"), self.builder.grid, self.n - 1)
        self.s0 = initial_guess(meas, self.times, params)
        self.sig_start = start_sigmas(params)
        in_bulk = () if options.solver == "gtsam" else ("pressure", "gyro") + (("imu",) if options.imu_model == "tilt" else ())
        self.bulk = {kind: _samples(self.builder, meas, kind) if kind in in_bulk else chain.Samples.empty(3)
                     for kind in self.BULK}
        located = []
        for kind in self.builder.fused_kinds():
            if meas.has(kind) and kind not in in_bulk:
                s = meas.series[kind]
                located += self.builder.measurement_factors(kind, s.sample_time_s, values_of(kind, s))
        located.sort(key=lambda kf: kf[0])
        self._located = [f for _, f in located]
        self._k_of = np.array([k for k, _ in located], dtype=np.int64)

    def gtsam_factors(self, lo: int, hi: int) -> list:
        """The start prior at lo, the mounting prior and the GTSAM-made measurement factors in [lo, hi)."""
        a, b = np.searchsorted(self._k_of, lo), np.searchsorted(self._k_of, hi - 1)
        return [state_prior(lo, self.s0[lo], self.sig_start), mounting_prior(self.builder.ctx)] + self._located[a:b]

    def chain_problem(self, lo: int, hi: int) -> chain.Problem:
        b = self.builder
        return chain.Problem(b.ctx, hi - lo, None if self.u is None else self.u[lo:hi - 1],
                             *(self.bulk[kind].within(lo, hi) for kind in self.BULK), self.gtsam_factors(lo, hi),
                             lo=lo, with_mount=b.estimate_mount, huber_k=-1.0 if b.huber_k is None else b.huber_k)

    def gtsam_graph(self, lo: int, hi: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The GTSAM graph of states [lo, hi) (all its factors with the "gtsam" solver) at the first guess."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for f in self.gtsam_factors(lo, hi):
            graph.add(f)
        values.insert(keys.MOUNT, np.zeros(3))
        for k in range(lo, hi):
            values.insert(keys.S(k), self.s0[k])
        for k in range(lo, hi - 1):
            for f in self.builder.interval_factors(k, None if self.u is None else self.u[k]):
                graph.add(f)
        return graph, values

    def solve(self, lo: int, hi: int):
        """States [lo, hi): (s (hi - lo, 15), mount (3,), covariances (hi - lo, 15, 15) or None, report),
        graph units."""
        opts = self.options
        if opts.solver == "chain":
            return chain.gauss_newton(self.chain_problem(lo, hi), self.s0[lo:hi], np.zeros(3), opts.max_iterations,
                                      opts.relative_tolerance, opts.covariance)
        graph, values = self.gtsam_graph(lo, hi)
        values, report = gauss_newton(graph, values, opts.max_iterations, opts.relative_tolerance)
        s = np.array([values.atVector(keys.S(k)) for k in range(lo, hi)])
        cov = _marginals(graph, values, lo, hi, report.bayes_tree) if opts.covariance else None
        return s, values.atVector(keys.MOUNT), cov, report


def smooth(meas: Measurements, params: Params, options: SmootherOptions = SmootherOptions(),
           progress=None) -> tuple[Estimate, list]:
    """The batch estimate of every grid state over the pressure record's span."""
    batch = BatchGraph(meas, params, options)
    n, grid = batch.n, batch.builder.grid
    est_x = np.empty((n, 9))
    est_cov = np.full((n, 9, 9), np.nan)
    est_bias = np.empty((n, 3))
    est_w = np.empty((n, 3))
    est_mount = np.empty((n, 3))
    chunks = _chunks(n, grid.dt_s, options)
    reports = [None] * len(chunks)
    # The chain solver's kernels release the GIL: chunks are solved on every core (GTSAM's are not).
    workers = 1 if options.solver == "gtsam" else max(1, min(options.threads or os.cpu_count() or 1, len(chunks)))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        jobs = {pool.submit(batch.solve, lo, hi): ci for ci, (lo, hi, _, _) in enumerate(chunks)}
        for done, job in enumerate(as_completed(jobs), start=1):
            ci = jobs[job]
            lo, _, keep_lo, keep_hi = chunks[ci]
            s, mount, cov, reports[ci] = job.result()
            keep = slice(keep_lo - lo, keep_hi - lo)
            est_x[keep_lo:keep_hi] = keys.to_si(s[keep])
            est_w[keep_lo:keep_hi] = s[keep, keys.SW] * keys.M_S2_PER_UNIT
            est_bias[keep_lo:keep_hi] = s[keep, keys.SB] * keys.RAD_S_PER_UNIT
            est_mount[keep_lo:keep_hi] = mount * keys.RAD_PER_UNIT
            if cov is not None:
                est_cov[keep_lo:keep_hi] = cov[keep, :9, :9] * np.outer(keys.SI_PER_GRAPH, keys.SI_PER_GRAPH)
            if progress is not None:
                progress(done / len(chunks))
    est = Estimate("batch", batch.times, est_x, est_cov, {"gyro_bias_rad_s": est_bias, "disturbance_m_s2": est_w,
                                                  "imu_mounting_rad": est_mount})
    return est, reports
