"""The numba kernels against the numpy model functions they transcribe (models/ is the reference)."""

import numpy as np
import pytest

from estimation.factors import custom as fac
from estimation.factors import kernels
from estimation.factors import keys
from models import orientation, params, pcc

PARAMS = params.default()
CTX = fac.Context.create(PARAMS)
RNG = np.random.default_rng(5)


@pytest.mark.parametrize("theta", [0.0, 1e-5, 0.0999, 0.1001, 0.6])
def test_coefficients_match_pcc(theta):
    np.testing.assert_allclose(kernels.coefficients(theta**2), [float(v) for v in pcc._coefficients(theta**2)],
                               rtol=1e-13, atol=1e-16)


@pytest.mark.parametrize("d", [np.zeros(3), np.array([1e-4, -2e-4, 3e-5]), np.array([0.2, -0.1, 0.3])])
def test_exp_and_left_jacobian(d):
    rot, jl = kernels.exp_and_left_jacobian(d)
    np.testing.assert_allclose(rot, orientation.small_rotation(d), atol=1e-15)
    v = np.array([0.3, -0.5, 0.8])
    h = 1e-7
    num = np.column_stack([(orientation.small_rotation(d + h * e) @ v - orientation.small_rotation(d - h * e) @ v)
                           / (2 * h) for e in np.eye(3)])
    u = rot @ v
    ux = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    np.testing.assert_allclose(-ux @ jl, num, atol=1e-7)


def states():
    s0 = keys.from_si(np.r_[[2e5] * 3, pcc.lengths_from_q([0.147, 0.3, -0.2], PARAMS.geometry), 0.004, -0.003, 0.001])
    s1 = s0 + np.r_[np.zeros(3), 0.01, -0.02, 0.015, 0.1, 0.2, -0.1, np.zeros(6)]
    return s0, s1


def test_tilt_kernel_matches_the_models():
    s0, s1 = states()
    w0, w1 = fac.hermite_weights(0.4, CTX.dt_s)
    w0l, w1l = np.ascontiguousarray(w0[:3]), np.ascontiguousarray(w1[:3])
    up_meas = np.array([0.1, -0.2, 0.97]) / np.linalg.norm([0.1, -0.2, 0.97])
    basis_t = np.ascontiguousarray(orientation.tangent_basis(up_meas).T)
    mount = np.array([1.0, -2.0, 0.5])
    r, h0, h1, hm = np.empty(2), np.empty((2, 15)), np.empty((2, 15)), np.empty((2, 3))
    kernels.tilt(s0, s1, mount, w0l, w1l, CTX.kappa_D_l, CTX.imu_R_tip, 1e-3, basis_t, up_meas, r, h0, h1, hm)
    l = w0l @ s0 + w1l @ s1
    up, up_d_k = orientation.tilt_with_jacobian(CTX.kappa_D_l @ l, CTX.imu_R_tip)
    rot = orientation.small_rotation(mount * 1e-3)
    np.testing.assert_allclose(r, basis_t @ (rot @ up - up_meas), atol=1e-15)
    np.testing.assert_allclose(h0, basis_t @ rot @ up_d_k @ CTX.kappa_D_l @ w0l, atol=1e-13)


def test_gyro_kernel_matches_the_models():
    s0, s1 = states()
    w0, w1 = fac.hermite_weights(0.7, CTX.dt_s)
    r, h0, h1, hm = np.empty(3), np.empty((3, 15)), np.empty((3, 15)), np.empty((3, 3))
    om_meas = np.array([0.01, -0.02, 0.003])
    kernels.gyro(s0, s1, s0[keys.SB], np.zeros(3), w0, w1, CTX.kappa_D_l, CTX.imu_R_tip, 1e-3, 1e-3, om_meas,
                 r, h0, h1, hm)
    x = w0 @ s0 + w1 @ s1
    om, om_k, om_kd = pcc.body_angular_velocity_with_jacobian(CTX.kappa_D_l @ x[:3], CTX.kappa_D_l @ x[3:])
    np.testing.assert_allclose(r, CTX.imu_R_tip @ om + s0[keys.SB] * 1e-3 - om_meas, atol=1e-15)
    j = np.hstack([CTX.imu_R_tip @ om_k @ CTX.kappa_D_l, CTX.imu_R_tip @ om_kd @ CTX.kappa_D_l])
    np.testing.assert_allclose(h1, j @ w1, atol=1e-13)


@pytest.mark.parametrize("tau", [0.0, 0.37, 0.999])
def test_hermite_kernel_matches_the_numpy_weights(tau):
    w0, w1 = np.zeros((6, 15)), np.zeros((6, 15))
    kernels.hermite_weights(tau, CTX.dt_s, keys.SL.start, keys.SLD.start, w0, w1)
    ref0, ref1 = fac.hermite_weights(tau, CTX.dt_s)
    np.testing.assert_allclose(w0, ref0, rtol=1e-15, atol=0)
    np.testing.assert_allclose(w1, ref1, rtol=1e-15, atol=0)


@pytest.mark.parametrize("u", [[0.0, 0.0, 1.0], [0.3, -0.2, 0.93], [-0.6, 0.5, -0.2]])
def test_tangent_basis_kernel_matches_the_model(u):
    u = np.asarray(u) / np.linalg.norm(u)
    out = np.empty((2, 3))
    kernels.tangent_basis_t(u, out)
    np.testing.assert_allclose(out, orientation.tangent_basis(u).T, rtol=1e-15, atol=1e-16)
