"""The dynamic parameters as a variable of the batch factor graph, smoothed jointly with the states.

One graph holds every chosen step response (estimation/identify/dynamics.py's Steps) as a chain of grid
states of the batch smoother (estimation/solvers/smoother.py's BatchGraph: its start prior, mounting
prior and measurement factors, the camera fused), and one variable ``THETA`` (estimation/factors/
parametric.py) shared by every step's process factors, which replace the smoother's: Eq. 19-21 driven by
the command voltages through the static valve map, with the parameters of THETA. A weak prior keeps THETA
determinate where the steps do not pin it (``PRIOR_SIGMA_Z``: a factor e either way at one standard
deviation). Several logs are laid on one time line, each shifted past the previous one's end, so that
their states' keys differ. Gauss-Newton/LM from Python on Python-owned values (gtsam-notes 1); the
parameters' standard deviations from THETA's marginal covariance (GTSAM's QR).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np

from estimation.factors import keys
from estimation.factors.graph import Grid, Measurements
from estimation.factors.parametric import THETA, ParameterRecords, parameter_prior, parametric_process_factor
from estimation.identify import dynamics
from estimation.solvers.smoother import BatchGraph, SmootherOptions, gauss_newton
from models.params import Params
from models.series import Series

PRIOR_SIGMA_Z = 1.0  # weak prior on ln(theta / start)
# The process noise of Eq. 19-21's rows relative to the estimator's (params.estimator), which covers the
# model's errors at the nominal parameters. Measured on the identification run, seed 1, 12 steps, held-out
# step responses (mean marker error, start 4.06 mm): 1.0 -> 6.77 mm, 0.3 -> 4.72 mm, 0.1 -> 4.17 mm.
MODEL_SIGMA_SCALE = 0.1
MAX_ITERATIONS = 30
RELATIVE_TOLERANCE = 1e-5
LOG_GAP_S = 10.0  # logs on one time line: each starts this long after the previous one's end
MARGIN_S = 1.0  # the samples of a step's window reach this far outside it (BatchGraph's first guess)


@dataclass(frozen=True)
class GraphFit:
    theta: np.ndarray  # (n_theta,) SI
    std: np.ndarray  # (n_theta,) SI, first order from ln(theta)'s marginal covariance
    z_covariance: np.ndarray  # (n_theta, n_theta) of ln(theta / start)
    iterations: int
    initial_error: float
    final_error: float


def _shifted(meas: Measurements, offset_s: float, lo_s: float, hi_s: float) -> Measurements:
    """The samples of ``meas`` with sample times in [lo_s, hi_s], their times moved by offset_s."""
    out = {}
    for kind, s in meas.series.items():
        inside = (s.sample_time_s >= lo_s) & (s.sample_time_s <= hi_s)
        w = s.select(inside)
        out[kind] = Series(w.sample_time_s + offset_s, w.arrival_time_s + offset_s, w.fields)
    return Measurements(out)


def build(meas_list: Sequence[Measurements], steps: dynamics.Steps, params: Params,
          model_sigma_scale: float = MODEL_SIGMA_SCALE
          ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """The graph of the chosen steps and its first guess (the states of BatchGraph's, THETA at the start)."""
    theta0 = dynamics.theta_of(params)
    records = ParameterRecords(lambda z: dynamics.record_of(dynamics.with_theta(params, theta0 * np.exp(z))),
                               dynamics.n_theta(params))
    offsets, t_next = [], 0.0
    for meas in meas_list:
        first, last = meas.time_span()
        offsets.append(t_next - first)
        t_next += last - first + LOG_GAP_S
    dt = steps.dt_s
    grid = Grid(0.0, dt)
    n_total = grid.states_until(t_next)
    opts = SmootherOptions(solver="gtsam", fuse_camera=True, covariance=False)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(parameter_prior(dynamics.n_theta(params), PRIOR_SIGMA_Z))
    values.insert(THETA, np.zeros(dynamics.n_theta(params)))
    values.insert(keys.MOUNT, np.zeros(3))
    n = steps.volts.shape[1]
    for s in range(len(steps)):
        li = int(steps.source[s])
        meas, off = meas_list[li], offsets[li]
        a = grid.state_at(steps.t0_s[s] + off)
        b = a + n + 1
        t_a, t_b = float(grid.time(a)), float(grid.time(b - 1))
        window = _shifted(meas, off, t_a - off - MARGIN_S, t_b - off + MARGIN_S)
        batch = BatchGraph(window, params, opts, grid=(0.0, n_total), states=(a, b))
        factors = batch.gtsam_factors(a, b)
        # [start prior, mounting prior, measurements]: the shared mounting's prior once, not per step
        for f in factors[:1] + factors[2:] if s else factors:
            graph.add(f)
        for k in range(a, b):
            values.insert(keys.S(k), batch.s0[k - a])
        v_t, volts = dynamics.voltages_of(window)
        for k, v in zip(range(a, b - 1), dynamics.interval_voltages(v_t, volts, grid.time(np.arange(a, b))),
                        strict=True):
            graph.add(parametric_process_factor(batch.builder.ctx, records, k, v, model_sigma_scale))
    return graph, values


def solve(meas_list: Sequence[Measurements], steps: dynamics.Steps, params: Params,
          progress: Callable[[float, float], None] | None = None,
          model_sigma_scale: float = MODEL_SIGMA_SCALE) -> GraphFit:
    """THETA and the states of the chosen steps jointly; THETA's marginal covariance as the std."""
    graph, values = build(meas_list, steps, params, model_sigma_scale)
    if progress is not None:
        progress(0.0, graph.error(values))
    values, report = gauss_newton(graph, values, MAX_ITERATIONS, RELATIVE_TOLERANCE)
    tree: Any = report.bayes_tree  # the last undamped step's QR Bayes tree, else one made here
    if tree is None:
        tree = graph.linearize(values).eliminateMultifrontal(None, gtsam.EliminateQR)
    cov = np.asarray(tree.marginalCovariance(THETA))
    z = values.atVector(THETA)
    theta = dynamics.theta_of(params) * np.exp(z)
    if progress is not None:
        progress(1.0, report.final_error)
    std = theta * np.sqrt(np.clip(np.diag(cov), 0.0, math.inf))
    return GraphFit(theta, std, cov, report.iterations, report.initial_error, report.final_error)
