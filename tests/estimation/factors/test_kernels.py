"""The measurement-factor kernels against independent oracles: the IMU's up vector and body rate from
scipy's matrix exponential, the Jacobians by central differences of the kernels' own residuals, and the
Hermite weights reproducing cubics exactly."""

import numpy as np
import pytest
from scipy.linalg import expm

from estimation.factors import custom as fac
from estimation.factors import kernels
from estimation.factors import keys
from models import orientation, params, pcc
from models.series import hermite_interpolate

PARAMS = params.default()
CTX = fac.Context.create(PARAMS)
RNG = np.random.default_rng(5)
MOUNT_SCALE = 1e-3


def hat(w):
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def base_r_tip(kappa):
    """Eq. 12 as expm of rho = (-kappa_y, kappa_x, 0)."""
    return expm(hat([-kappa[1], kappa[0], 0.0]))


def central_diff(fun, x, h=1e-4):
    cols = []
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.stack(cols, axis=-1)


def states(theta):
    q = np.array([0.147, *pcc.kappa_from_phi_theta(2.3, theta)])
    s0 = keys.from_si(np.r_[[2e5] * 3, pcc.lengths_from_q(q, PARAMS.geometry), 0.004, -0.003, 0.001],
                      np.zeros(3), np.array([1e-3, -2e-3, 5e-4]))
    s1 = s0 + np.r_[np.zeros(3), 0.01, -0.02, 0.015, 0.1, 0.2, -0.1, np.zeros(6)]
    return s0, s1


THETAS = [0.0, 0.0999, 0.1001, 0.5]


def run_tilt(s0, s1, mount, w0l, w1l, basis_t, up_meas):
    r, h0, h1, hm = np.empty(2), np.empty((2, 15)), np.empty((2, 15)), np.empty((2, 3))
    kernels.tilt(s0, s1, mount, w0l, w1l, CTX.kappa_D_l, CTX.imu_R_tip, MOUNT_SCALE, basis_t, up_meas, r, h0, h1, hm)
    return r, h0, h1, hm


@pytest.mark.parametrize("theta", THETAS)
def test_tilt_kernel_against_expm_and_central_differences(theta):
    s0, s1 = states(theta)
    w0, w1 = fac.hermite_weights(0.4, CTX.dt_s)
    w0l, w1l = np.ascontiguousarray(w0[:3]), np.ascontiguousarray(w1[:3])
    up_meas = np.array([0.1, -0.2, 0.97]) / np.linalg.norm([0.1, -0.2, 0.97])
    basis_t = np.ascontiguousarray(orientation.tangent_basis(up_meas).T)
    mount = np.array([1.0, -2.0, 0.5])
    r, h0, h1, hm = run_tilt(s0, s1, mount, w0l, w1l, basis_t, up_meas)
    kappa = CTX.kappa_D_l @ (w0l @ s0 + w1l @ s1)
    up = expm(hat(mount * MOUNT_SCALE)) @ CTX.imu_R_tip @ base_r_tip(kappa).T @ [0.0, 0.0, 1.0]  # Eq. 12, 48-49
    np.testing.assert_allclose(r, basis_t @ (up - up_meas), atol=1e-15)
    res = lambda a, b, m: run_tilt(a, b, m, w0l, w1l, basis_t, up_meas)[0]  # noqa: E731
    np.testing.assert_allclose(h0, central_diff(lambda x: res(x, s1, mount), s0), atol=1e-9)
    np.testing.assert_allclose(h1, central_diff(lambda x: res(s0, x, mount), s1), atol=1e-9)
    np.testing.assert_allclose(hm, central_diff(lambda x: res(s0, s1, x), mount), atol=1e-9)


def run_gyro(s0, s1, mount, w0, w1, om_meas):
    r, h0, h1, hm = np.empty(3), np.empty((3, 15)), np.empty((3, 15)), np.empty((3, 3))
    kernels.gyro(s0, s1, s0[keys.SB], mount, w0, w1, CTX.kappa_D_l, CTX.imu_R_tip, keys.RAD_S_PER_UNIT, MOUNT_SCALE,
                 om_meas, r, h0, h1, hm)
    return r, h0, h1, hm


@pytest.mark.parametrize("theta", THETAS)
def test_gyro_kernel_against_expm_and_central_differences(theta):
    s0, s1 = states(theta)
    w0, w1 = fac.hermite_weights(0.7, CTX.dt_s)
    om_meas = np.array([0.01, -0.02, 0.003])
    mount = np.array([-3.0, 1.0, 2.0])
    r, h0, h1, hm = run_gyro(s0, s1, mount, w0, w1, om_meas)
    x = w0 @ s0 + w1 @ s1
    kappa, kappa_dot = CTX.kappa_D_l @ x[:3], CTX.kappa_D_l @ x[3:]  # kappa' [rad per graph time unit]
    h = 1e-6
    omega_hat = base_r_tip(kappa).T @ (base_r_tip(kappa + h * kappa_dot) - base_r_tip(kappa - h * kappa_dot)) / (2 * h)
    omega_tip = np.array([omega_hat[2, 1], omega_hat[0, 2], omega_hat[1, 0]])
    expected = expm(hat(mount * MOUNT_SCALE)) @ CTX.imu_R_tip @ omega_tip + s0[keys.SB] * keys.RAD_S_PER_UNIT - om_meas
    np.testing.assert_allclose(r, expected, atol=1e-9)
    # The bias block of H0 is set by the factor (the constant RAD_S_PER_UNIT I), not by the kernel.
    h0[:, keys.SB] += np.eye(3) * keys.RAD_S_PER_UNIT
    res = lambda a, b, m: run_gyro(a, b, m, w0, w1, om_meas)[0]  # noqa: E731
    np.testing.assert_allclose(h0, central_diff(lambda v: res(v, s1, mount), s0), atol=1e-8)
    np.testing.assert_allclose(h1, central_diff(lambda v: res(s0, v, mount), s1), atol=1e-8)
    np.testing.assert_allclose(hm, central_diff(lambda v: res(s0, s1, v), mount), atol=1e-9)


@pytest.mark.parametrize("tau", [0.0, 0.37, 0.999])
def test_hermite_kernel_reproduces_cubics_in_any_layout(tau):
    """The layout of estimation/solvers/chain.py (lengths at column 3, rates at 6): value and rate."""
    c = RNG.normal(size=(4, 3))
    pos = lambda t: c[0] + c[1] * t + c[2] * t**2 + c[3] * t**3  # noqa: E731
    vel = lambda t: c[1] + 2 * c[2] * t + 3 * c[3] * t**2  # noqa: E731
    t0, dt = 0.21, 0.005
    w0, w1 = np.zeros((6, 15)), np.zeros((6, 15))
    kernels.hermite_weights(tau, dt, 3, 6, w0, w1)
    junk = RNG.normal(size=3)
    x0 = np.r_[junk, pos(t0), vel(t0), junk, junk]
    x1 = np.r_[-junk, pos(t0 + dt), vel(t0 + dt), junk, -junk]
    np.testing.assert_allclose(w0 @ x0 + w1 @ x1, np.r_[pos(t0 + tau * dt), vel(t0 + tau * dt)], rtol=1e-10)


def test_hermite_interpolate_reproduces_cubics_of_a_record():
    """models.series.hermite_interpolate (the twin's dense record) is exact for cubics, at the ticks, between
    them and past the last one."""
    c = RNG.normal(size=(4, 2))
    pos = lambda t: c[0] + c[1] * t[:, None] + c[2] * t[:, None] ** 2 + c[3] * t[:, None] ** 3  # noqa: E731
    vel = lambda t: c[1] + 2 * c[2] * t[:, None] + 3 * c[3] * t[:, None] ** 2  # noqa: E731
    rate_hz = 50.0
    ticks = np.arange(11) / rate_hz
    t = np.r_[0.0, 0.013, 0.1, 0.187, 0.2, 0.203]
    np.testing.assert_allclose(hermite_interpolate(t, rate_hz, pos(ticks), vel(ticks)), pos(t), rtol=1e-12, atol=1e-14)
