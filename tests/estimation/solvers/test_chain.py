"""The chain solver against GTSAM on the same graph: the normal equations it assembles against GTSAM's
``linearize()``, its solution and marginals against GTSAM's QR solver, and its block Cholesky."""

import dataclasses

import gtsam
import numpy as np
import pytest

from estimation.solvers import chain
from estimation.factors import keys
from estimation.solvers import smoother
from estimation.factors.graph import TOPICS, Measurements
from models import params
from models.twin import bench
from models.twin import scenarios

PARAMS = params.default()


@pytest.fixture(scope="module")
def run():
    sc = dataclasses.replace(scenarios.load("validation-sine"), duration_s=3.0)
    return bench.simulate(sc, PARAMS, seed=5)


def measurements(run, valve=True):
    channels = dict(run.channels)
    if not valve:
        del channels[TOPICS["valve"]]
    return Measurements.from_channels(channels, PARAMS)


def dense_normal(normal: chain.Normal, with_mount=True) -> tuple[np.ndarray, np.ndarray]:
    """H (15 n + 3, 15 n + 3) and g of chain.Normal, states first, the mounting last."""
    n = normal.d.shape[0]
    size = keys.DIM * n + 3
    h, g = np.zeros((size, size)), np.zeros(size)
    for k in range(n):
        sl = slice(keys.DIM * k, keys.DIM * (k + 1))
        h[sl, sl] = normal.d[k]
        h[sl, -3:] = normal.c[k]
        h[-3:, sl] = normal.c[k].T
        g[sl] = normal.g[k]
        if k < n - 1:
            nxt = slice(keys.DIM * (k + 1), keys.DIM * (k + 2))
            h[sl, nxt] = normal.b[k]
            h[nxt, sl] = normal.b[k].T
    h[-3:, -3:], g[-3:] = normal.m, normal.gm
    return h, g


CASES = {
    "valve, tilt": ({"imu_model": "tilt"}, True),
    "no valve record": ({"imu_model": "tilt"}, False),
    "gamma, camera fused (GTSAM-side factors)": ({"imu_model": "gamma", "fuse_camera": True}, True),
}


@pytest.mark.parametrize("case", CASES)
def test_normal_equations_are_gtsams_linearization(run, case):
    opts, valve = CASES[case]
    meas = measurements(run, valve)
    lo, hi = 100, 180
    batch = smoother.BatchGraph(meas, PARAMS, smoother.SmootherOptions(solver="chain", **opts))
    reference = smoother.BatchGraph(meas, PARAMS, smoother.SmootherOptions(solver="gtsam", **opts))
    graph, values = reference.gtsam_graph(lo, hi)
    # Off the first guess, with a mounting correction that puts the tilt samples beyond the Huber knee.
    rng = np.random.default_rng(2)
    s = batch.s0[lo:hi] + rng.normal(scale=0.02, size=(hi - lo, keys.DIM))
    mount = np.array([30.0, -20.0, 10.0])
    for i, k in enumerate(range(lo, hi)):
        values.update(keys.S(k), s[i])
    values.update(keys.MOUNT, mount)
    problem = batch.chain_problem(lo, hi)
    err, normal = chain.linearize(problem, s, mount)
    np.testing.assert_allclose(err, graph.error(values), rtol=1e-10)
    ordering = gtsam.Ordering()
    for k in range(lo, hi):
        ordering.push_back(keys.S(k))
    ordering.push_back(keys.MOUNT)
    h_ref, eta_ref = graph.linearize(values).hessian(ordering)
    h, g = dense_normal(normal)
    scale = np.abs(h_ref).max()
    np.testing.assert_allclose(h, h_ref, rtol=1e-9, atol=1e-12 * scale)
    np.testing.assert_allclose(-g, eta_ref, rtol=1e-9, atol=1e-12 * np.abs(eta_ref).max())


@pytest.mark.parametrize("valve", [True, False])
def test_solution_and_marginals_are_gtsams(run, valve):
    meas = measurements(run, valve)
    opts = smoother.SmootherOptions(chunk_s=1.0, overlap_s=0.25)
    est, reports = smoother.smooth(meas, PARAMS, opts)
    ref, ref_reports = smoother.smooth(meas, PARAMS, dataclasses.replace(opts, solver="gtsam"))
    assert len(reports) == len(ref_reports) == 4
    for r, q in zip(reports, ref_reports):
        assert r.iterations == q.iterations
        assert r.final_error == pytest.approx(q.final_error, rel=1e-9)
    np.testing.assert_allclose(est.x[:, :3], ref.x[:, :3], atol=1e-6)  # Pa
    np.testing.assert_allclose(est.x[:, 3:6], ref.x[:, 3:6], atol=1e-9)  # m
    np.testing.assert_allclose(est.x[:, 6:], ref.x[:, 6:], atol=1e-9)  # m/s
    np.testing.assert_allclose(est.extra["imu_mounting_rad"], ref.extra["imu_mounting_rad"], atol=1e-9)
    sd, sd_ref = (np.sqrt(np.einsum("kii->ki", e.cov)) for e in (est, ref))
    np.testing.assert_allclose(sd, sd_ref, rtol=1e-5)


def test_threads_do_not_change_the_result(run):
    meas = measurements(run)
    one, _ = smoother.smooth(meas, PARAMS, smoother.SmootherOptions(chunk_s=1.0, overlap_s=0.25, threads=1))
    two, _ = smoother.smooth(meas, PARAMS, smoother.SmootherOptions(chunk_s=1.0, overlap_s=0.25, threads=2))
    np.testing.assert_array_equal(one.x, two.x)
    np.testing.assert_array_equal(one.cov, two.cov)


def test_block_cholesky_solves_and_inverts_a_bordered_block_tridiagonal_system():
    rng = np.random.default_rng(4)
    n, dim = 5, keys.DIM
    j = rng.normal(size=(40 * n, dim * n + 3))
    for k in range(n):  # keep only the chain's structure: rows on (k, k+1) and the mounting
        rows = slice(40 * k, 40 * (k + 1))
        mask = np.zeros(dim * n + 3, bool)
        mask[dim * k:dim * min(k + 2, n)] = True
        mask[-3:] = True
        j[rows, ~mask] = 0.0
    h = j.T @ j
    g = rng.normal(size=dim * n + 3)
    d = np.array([h[dim * k:dim * (k + 1), dim * k:dim * (k + 1)] for k in range(n)])
    b = np.array([h[dim * k:dim * (k + 1), dim * (k + 1):dim * (k + 2)] for k in range(n - 1)])
    c = np.array([h[dim * k:dim * (k + 1), -3:] for k in range(n)])
    ok, dx, dm, *factors = chain._solve(d, b, c, h[-3:, -3:], g[:-3].reshape(n, dim), g[-3:], 0.0, True)
    assert ok
    expected = np.linalg.solve(h, -g)
    np.testing.assert_allclose(np.r_[dx.ravel(), dm], expected, rtol=1e-8, atol=1e-10)
    cov = chain._covariance(*factors, True)
    full = np.linalg.inv(h)
    for k in range(n):
        np.testing.assert_allclose(cov[k], full[dim * k:dim * (k + 1), dim * k:dim * (k + 1)], rtol=1e-8, atol=1e-12)


def test_a_singular_block_is_reported_and_damping_recovers():
    d = np.zeros((2, keys.DIM, keys.DIM))  # no information at all
    b = np.zeros((1, keys.DIM, keys.DIM))
    c = np.zeros((2, keys.DIM, 3))
    g = np.ones((2, keys.DIM))
    ok, *_ = chain._solve(d, b, c, np.eye(3), g, np.zeros(3), 0.0, True)
    assert not ok
    ok, dx, *_ = chain._solve(d, b, c, np.eye(3), g, np.zeros(3), 2.0, True)
    assert ok
    np.testing.assert_allclose(dx, -0.5)
