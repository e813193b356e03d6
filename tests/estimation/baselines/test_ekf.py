"""The EKF baseline: its core against the closed-form Kalman filter, its Jacobians against central differences."""

from __future__ import annotations

import numpy as np
import pytest

from estimation.baselines.ekf import DIM, EkfModel, kalman_predict, kalman_update
from models import params as params_mod


def _textbook_kf(x, cov, f, q, h, r, zs):
    """The Kalman filter as in the textbooks (standard covariance update), one step per measurement."""
    xs, covs = [], []
    for z in zs:
        x, cov = f @ x, f @ cov @ f.T + q
        gain = cov @ h.T @ np.linalg.inv(h @ cov @ h.T + r)
        x, cov = x + gain @ (z - h @ x), (np.eye(x.size) - gain @ h) @ cov
        xs.append(x), covs.append(cov)
    return np.array(xs), np.array(covs)


def test_the_core_is_the_kalman_filter_on_a_linear_gaussian_model():
    rng = np.random.default_rng(3)
    n, m, steps = 5, 3, 60
    f = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    f *= 0.98 / max(abs(np.linalg.eigvals(f)))
    a = rng.standard_normal((n, n))
    q = 0.05 * a @ a.T + 0.01 * np.eye(n)
    h = rng.standard_normal((m, n))
    r_var = rng.uniform(0.1, 1.0, m)
    x_true, zs = rng.standard_normal(n), []
    for _ in range(steps):
        x_true = f @ x_true + np.linalg.cholesky(q) @ rng.standard_normal(n)
        zs.append(h @ x_true + np.sqrt(r_var) * rng.standard_normal(m))
    x0, cov0 = np.zeros(n), 4.0 * np.eye(n)
    want_x, want_cov = _textbook_kf(x0, cov0, f, q, h, np.diag(r_var), zs)

    x, cov = x0, cov0
    for k, z in enumerate(zs):
        x, cov = f @ x, kalman_predict(cov, f, q)
        x, cov = kalman_update(x, cov, h, z - h @ x, r_var)
        np.testing.assert_allclose(x, want_x[k], rtol=0, atol=1e-10)
        np.testing.assert_allclose(cov, want_cov[k], rtol=0, atol=1e-10)
    assert np.trace(cov) < 0.5 * np.trace(cov0)  # the measurements informed the state


def test_the_core_stacks_measurements_like_sequential_updates():
    """Rows applied together equal the same rows applied one after the other (independent noise)."""
    rng = np.random.default_rng(4)
    n = 4
    a = rng.standard_normal((n, n))
    x, cov = rng.standard_normal(n), a @ a.T + np.eye(n)
    h, z, r_var = rng.standard_normal((3, n)), rng.standard_normal(3), np.array([0.5, 1.0, 2.0])
    x_all, cov_all = kalman_update(x, cov, h, z - h @ x, r_var)
    x_seq, cov_seq = x, cov
    for i in range(3):
        x_seq, cov_seq = kalman_update(x_seq, cov_seq, h[i:i + 1], z[i:i + 1] - h[i:i + 1] @ x_seq, r_var[i:i + 1])
    np.testing.assert_allclose(x_all, x_seq, atol=1e-12)
    np.testing.assert_allclose(cov_all, cov_seq, atol=1e-12)


# A plausible state (p [Pa], l [m], l' [m/s], w [m/s^2], b [rad/s]) and the step of each coordinate
# for the central differences.
STEP = np.concatenate([np.full(3, 1.0), np.full(3, 1e-7), np.full(3, 1e-6), np.full(3, 1e-5), np.full(3, 1e-7)])


@pytest.fixture(scope="module")
def model():
    return EkfModel.from_params(params_mod.default(), 1.0 / 200.0)


@pytest.fixture(params=[0, 1, 2])
def state(request):
    rng = np.random.default_rng(10 + request.param)
    return np.concatenate([rng.uniform(1.3e5, 3.5e5, 3), 0.14 + rng.uniform(0.002, 0.02, 3),
                           rng.uniform(-0.02, 0.02, 3), rng.uniform(-0.5, 0.5, 3), rng.uniform(-2e-3, 2e-3, 3)])


def _central(fun, x):
    """d fun / d x (len(fun(x)), 15) by central differences with the steps ``STEP``."""
    cols = []
    for i in range(DIM):
        e = np.zeros(DIM)
        e[i] = STEP[i]
        cols.append((fun(x + e) - fun(x - e)) / (2 * STEP[i]))
    return np.stack(cols, axis=1)


def _assert_jacobian(analytic, numeric, rtol=1e-6):
    """Entry by entry, each as the change over one ``STEP`` of its input, within ``rtol`` of the largest
    entry of its row (a row holds one unit; the finite differences agree to ~1e-9 here)."""
    assert analytic.shape == numeric.shape
    a, d = analytic * STEP, numeric * STEP
    tol = rtol * np.abs(d).max(axis=1, keepdims=True)
    bad = np.argwhere(np.abs(a - d) > tol)
    assert not bad.size, f"entries (row, column) {bad[:6].tolist()}: analytic {analytic[tuple(bad[0])]:.6g}, " \
                         f"central differences {numeric[tuple(bad[0])]:.6g}"


@pytest.mark.parametrize("u_m2", [None, np.array([1.2e-7, -0.8e-7, 0.5e-7])], ids=["no-valve", "valve"])
def test_process_jacobian_incl_disturbance_and_bias_columns(model, state, u_m2):
    _, f = model.process(state, u_m2)
    _assert_jacobian(f, _central(lambda x: model.process(x, u_m2)[0], state))


def test_pressure_jacobian(model, state):
    z = state[:3] + 500.0
    _, h = model.pressure(state, z, 0.004)
    _assert_jacobian(h, -_central(lambda x: model.pressure(x, z, 0.004)[0], state))


# A unit quaternion (x, y, z, w) of a small tilt: the measured orientation.
Q_MEAS = np.array([0.02, -0.01, 0.3, 0.95]) / np.linalg.norm([0.02, -0.01, 0.3, 0.95])


@pytest.mark.parametrize("back_s", [0.0, 0.004])
def test_tilt_jacobian(model, state, back_s):
    _, h = model.tilt(state, Q_MEAS, back_s)
    _assert_jacobian(h, -_central(lambda x: model.tilt(x, Q_MEAS, back_s)[0], state))


@pytest.mark.parametrize("back_s", [0.0, 0.004])
def test_gyro_jacobian_incl_bias_columns(model, state, back_s):
    z = np.array([0.05, -0.02, 0.01])
    _, h = model.gyro(state, z, back_s)
    _assert_jacobian(h, -_central(lambda x: model.gyro(x, z, back_s)[0], state))
