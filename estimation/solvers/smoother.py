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
depend on the cut. :func:`solve_chunk` solves one chunk from a window of the log's measurements, as
:func:`smooth` does on the whole log, to the bit: ``spa smooth`` streams a log through it. Marginal
covariances are those of the last Gauss-Newton step's linearisation.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field

import gtsam
import numpy as np

from estimation.estimate import SHAPE_EXTRA, Estimate
from estimation.factors import keys
from estimation.factors.custom import mounting_prior, state_prior
from estimation.factors.graph import GraphBuilder, Grid, Measurements, interval_inputs, values_of
from estimation.solvers import chain
from models import chamber, orientation, reconstruction
from models.params import Params

SOLVERS = ("chain", "gtsam")


@dataclass(frozen=True)
class SmootherOptions:
    chunk_s: float = 60.0
    overlap_s: float = 2.0
    max_iterations: int = 15
    # measured (120 s validation-sine): 3 iterations, not 4 at 1e-4; the states move by < 0.02 sd
    relative_tolerance: float = 1e-3
    covariance: bool = True
    imu_model: str = "tilt"
    fuse_camera: bool = False
    solver: str = "chain"  # estimation/chain.py; "gtsam": GTSAM's QR on the same factors (the reference)
    threads: int | None = None  # chunks solved at once (chain solver); None: one per CPU
    # "two-piece": the backbone beyond PCC with a shape state per step (estimation/factors/shape.py); its graph
    # runs on the "gtsam" solver (the chain solver's blocks are the 15-number state's).
    shape: str = "pcc"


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
    for it in range(1, max_iterations + 1):  # noqa: B007 (the count is read after the loop)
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


def chunk_bounds(n_states: int, dt_s: float, opts: SmootherOptions) -> list[tuple[int, int, int, int]]:
    """(lo, hi, keep_lo, keep_hi): solve states [lo, hi), keep [keep_lo, keep_hi)."""
    size = max(int(round(opts.chunk_s / dt_s)), 2)
    pad = int(round(opts.overlap_s / dt_s))
    out = []
    for keep_lo in range(0, n_states, size):
        keep_hi = min(keep_lo + size, n_states)
        out.append((max(keep_lo - pad, 0), min(keep_hi + pad, n_states), keep_lo, keep_hi))
    return out


#: The samples a chunk's first guess interpolates reach this far outside its states [s].
GUESS_MARGIN_S = 1.0


def chunk_states(chunk: tuple[int, int, int, int], n_states: int) -> tuple[int, int]:
    """The states [a, b) whose first guess a chunk needs: its own and one beyond each end (the
    rates' central differences), within the grid."""
    lo, hi, _, _ = chunk
    return max(lo - 1, 0), min(hi + 1, n_states)


def chunk_sample_span(chunk: tuple[int, int, int, int], n_states: int, grid: Grid) -> tuple[float, float]:
    """The sample times [s] a chunk's measurements must cover (:func:`solve_chunk`): its states'
    (:func:`chunk_states`) widened by :data:`GUESS_MARGIN_S` so that the first guess interpolates
    between the same samples as on the whole log."""
    a, b = chunk_states(chunk, n_states)
    return float(grid.time(a)) - GUESS_MARGIN_S, float(grid.time(b - 1)) + GUESS_MARGIN_S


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

    def __init__(self, meas: Measurements, params: Params, options: SmootherOptions,
                 grid: tuple[float, int] | None = None, states: tuple[int, int] | None = None,
                 valve_sum_before_m2: np.ndarray | None = None):
        """``grid``: (t0_s, n_states) of the whole log's grid when ``meas`` holds a window of it (default:
        the span of ``meas``' pressure record); ``states``: the states [a, b) to make the first guess
        and the valve inputs of (default: all); ``valve_sum_before_m2``: as in :func:`interval_inputs`."""
        if options.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {SOLVERS}, got {options.solver!r}")
        self.options = options
        t0_s, n_states = grid if grid is not None else (meas.time_span()[0], None)
        self.builder = GraphBuilder(params, t0_s, imu_model=options.imu_model, fuse_camera=options.fuse_camera,
                                    shape=options.shape)
        self.solver = options.solver if self.builder.shape is None else "gtsam"
        self.n = n_states if n_states is not None else self.builder.grid.states_until(meas.time_span()[1])
        self.first, last = states or (0, self.n)
        self.times = self.builder.grid.time(np.arange(self.first, last))  # of states [first, last)
        self.u = interval_inputs(meas.series.get("valve"), self.builder.grid, last - 1, self.first,
                                 valve_sum_before_m2)
        self.s0 = initial_guess(meas, self.times, params)
        self.sig_start = start_sigmas(params)
        tilt = ("imu",) if options.imu_model == "tilt" else ()
        in_bulk = () if self.solver == "gtsam" else ("pressure", "gyro") + tilt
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
        priors = [state_prior(lo, self.s0[lo - self.first], self.sig_start), mounting_prior(self.builder.ctx)]
        return priors + self.builder.start_factors(lo) + self._located[a:b]

    def chain_problem(self, lo: int, hi: int) -> chain.Problem:
        b, f = self.builder, self.first
        bulk = self.bulk
        return chain.Problem(b.ctx, hi - lo, None if self.u is None else self.u[lo - f:hi - 1 - f],
                             pressure=bulk["pressure"].within(lo, hi), tilt=bulk["imu"].within(lo, hi),
                             gyro=bulk["gyro"].within(lo, hi), others=self.gtsam_factors(lo, hi), lo=lo,
                             with_mount=b.estimate_mount, huber_k=-1.0 if b.huber_k is None else b.huber_k)

    def gtsam_graph(self, lo: int, hi: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
        """The GTSAM graph of states [lo, hi) (all its factors with the "gtsam" solver) at the first guess."""
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        for f in self.gtsam_factors(lo, hi):
            graph.add(f)
        values.insert(keys.MOUNT, np.zeros(3))
        for k in range(lo, hi):
            values.insert(keys.S(k), self.s0[k - self.first])
        if self.builder.shape is not None:
            for k, c in zip(range(lo, hi), self.builder.shape_guess(self.s0[lo - self.first:hi - self.first]),
                            strict=True):
                values.insert(keys.C(k), c)
        for k in range(lo, hi - 1):
            for f in self.builder.interval_factors(k, None if self.u is None else self.u[k - self.first]):
                graph.add(f)
        return graph, values

    def solve(self, lo: int, hi: int):
        """States [lo, hi): (s (hi - lo, 15), mount (3,), covariances (hi - lo, 15, 15) or None, report,
        shape coordinates (hi - lo, 2) or None), graph units."""
        opts = self.options
        if self.solver == "chain":
            return (*chain.gauss_newton(self.chain_problem(lo, hi), self.s0[lo - self.first:hi - self.first],
                                        np.zeros(3), opts.max_iterations, opts.relative_tolerance, opts.covariance),
                    None)
        graph, values = self.gtsam_graph(lo, hi)
        values, report = gauss_newton(graph, values, opts.max_iterations, opts.relative_tolerance)
        s = np.array([values.atVector(keys.S(k)) for k in range(lo, hi)])
        cov = _marginals(graph, values, lo, hi, report.bayes_tree) if opts.covariance else None
        c = np.array([values.atVector(keys.C(k)) for k in range(lo, hi)]) if self.builder.shape is not None else None
        return s, values.atVector(keys.MOUNT), cov, report, c

    def kept(self, chunk: tuple[int, int, int, int], solution) -> Estimate:
        """The estimate (SI) of a chunk's kept states [keep_lo, keep_hi) from :meth:`solve` of [lo, hi)."""
        lo, _, keep_lo, keep_hi = chunk
        s, mount, cov, _, c = solution
        keep = slice(keep_lo - lo, keep_hi - lo)
        n = keep_hi - keep_lo
        est_cov = np.full((n, 9, 9), np.nan)
        if cov is not None:
            est_cov[:] = cov[keep, :9, :9] * np.outer(keys.SI_PER_GRAPH, keys.SI_PER_GRAPH)
        extra = {"gyro_bias_rad_s": s[keep, keys.SB] * keys.RAD_S_PER_UNIT,
                 "disturbance_m_s2": s[keep, keys.SW] * keys.M_S2_PER_UNIT,
                 "imu_mounting_rad": np.repeat((mount * keys.RAD_PER_UNIT)[None, :], n, axis=0)}
        if c is not None:
            extra[SHAPE_EXTRA] = c[keep] * keys.RAD_PER_UNIT
        times = self.times[keep_lo - self.first:keep_hi - self.first]
        return Estimate("batch", times, keys.to_si(s[keep]), est_cov, extra)


def solve_chunk(meas: Measurements, params: Params, options: SmootherOptions, grid: tuple[float, int],
                chunk: tuple[int, int, int, int], valve_sum_before_m2: np.ndarray | None = None
                ) -> tuple[Estimate, SolveReport]:
    """One chunk of :func:`smooth` (:func:`chunk_bounds` of the whole log's grid ``(t0_s, n_states)``)
    from ``meas``, a window of the log's cleaned measurements holding the samples of
    :func:`chunk_sample_span` and one beyond each end, and ``valve_sum_before_m2``, the running sum of
    the valve commands before the window's first (:func:`interval_inputs`): the estimate of its kept
    states and the solver's report, those of :func:`smooth` on the whole log to the bit."""
    batch = BatchGraph(meas, params, options, grid, chunk_states(chunk, grid[1]), valve_sum_before_m2)
    solution = batch.solve(chunk[0], chunk[1])
    return batch.kept(chunk, solution), solution[3]


def smooth(meas: Measurements, params: Params, options: SmootherOptions = SmootherOptions(),
           progress=None) -> tuple[Estimate, list]:
    """The batch estimate of every grid state over the pressure record's span."""
    batch = BatchGraph(meas, params, options)
    n = batch.n
    est = Estimate("batch", batch.times, np.empty((n, 9)), np.empty((n, 9, 9)),
                   {name: np.empty((n, 3)) for name in ("gyro_bias_rad_s", "disturbance_m_s2", "imu_mounting_rad")})
    if batch.builder.shape is not None:
        est.extra[SHAPE_EXTRA] = np.empty((n, keys.CDIM))
    chunks = chunk_bounds(n, batch.builder.grid.dt_s, options)
    reports = [None] * len(chunks)
    # The chain solver's kernels release the GIL: chunks are solved on every core (GTSAM's are not).
    workers = 1 if batch.solver == "gtsam" else max(1, min(options.threads or os.cpu_count() or 1, len(chunks)))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        jobs = {pool.submit(batch.solve, lo, hi): ci for ci, (lo, hi, _, _) in enumerate(chunks)}
        for done, job in enumerate(as_completed(jobs), start=1):
            ci = jobs[job]
            solution = job.result()
            part, reports[ci] = batch.kept(chunks[ci], solution), solution[3]
            kept = slice(chunks[ci][2], chunks[ci][3])
            est.x[kept], est.cov[kept] = part.x, part.cov
            for name, values in part.extra.items():
                est.extra[name][kept] = values
            if progress is not None:
                progress(done / len(chunks))
    return est, reports
