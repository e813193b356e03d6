"""The orientation kernels against independent oracles (scipy's expm, the RPY angles of Eq. 22) and
central differences for every Jacobian."""

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

from models import orientation as ori
from models import params, pcc
from tests.helpers import central_diff, hat, pcc_rotation_oracle

GEOM = params.default().geometry
RNG = np.random.default_rng(3)


def test_rpy_matrix_is_rz_ry_rx_and_round_trips():
    gx, gy, gz = 0.3, -0.5, 2.0
    rx, ry, rz = (expm(hat(g * e)) for g, e in zip((gx, gy, gz), np.eye(3), strict=True))
    np.testing.assert_allclose(ori.rpy_matrix(gx, gy, gz), rz @ ry @ rx, atol=1e-15)
    np.testing.assert_allclose(ori.rpy_matrix([gx, 0.0], [gy, 0.0], [gz, 0.0]), [rz @ ry @ rx, np.eye(3)], atol=1e-15)
    np.testing.assert_allclose(ori.rpy_from_matrix(ori.rpy_matrix(gx, gy, gz)), (gx, gy, gz), atol=1e-14)


def test_rpy_degenerate_pitch_sets_roll_zero():
    r = ori.rpy_matrix(0.0, np.pi / 2, 0.3)
    gx, gy, _ = ori.rpy_from_matrix(r)
    assert gx == 0.0 and np.isclose(gy, np.pi / 2)


@pytest.mark.parametrize("phi", [0.0, 0.5, 1.9, 3.2, 4.4, 6.0])
@pytest.mark.parametrize("theta", [0.05, 0.3, 0.6])
def test_static_inverse_eq35_39_recovers_phi_theta(phi, theta):
    r = pcc.rotation(pcc.kappa_from_phi_theta(phi, theta))
    yaw = ori.rot_z(1.3)  # the IMU's unknown heading: Eq. 35-39 must not depend on it
    gx, gy, _ = ori.rpy_from_matrix(yaw @ r)
    phi_m, theta_m = ori.phi_theta_from_rpy(gx, gy)
    assert np.isclose(theta_m, theta, atol=1e-12)
    assert np.isclose(np.angle(np.exp(1j * (phi_m - phi))), 0.0, atol=1e-12)
    assert 0.0 <= phi_m < 2 * np.pi


def test_pcc_yaw_makes_r12_equal_r21():
    gx, gy = 0.2, -0.4
    r = ori.rpy_matrix(gx, gy, ori.pcc_yaw(gx, gy))
    assert np.isclose(r[0, 1], r[1, 0], atol=1e-15)


@pytest.mark.parametrize("theta", [0.0, 1e-6, 0.0999, 0.1001, 0.7])
def test_tilt_matches_rotation_and_jacobian(theta):
    kappa = pcc.kappa_from_phi_theta(2.0, theta)
    m = ori.imu_R_tip(GEOM)
    up, jac = ori.tilt_with_jacobian(kappa, m)
    world_r_imu = expm(hat([0, 0, 0.9])) @ pcc_rotation_oracle(kappa) @ m.T
    np.testing.assert_allclose(up, world_r_imu.T @ [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(jac, central_diff(lambda k: ori.tilt_with_jacobian(k, m)[0], kappa, h=1e-6), atol=1e-8)


def test_quaternion_round_trip_all_branches():
    rot = ori.small_rotation(RNG.normal(0, 1.5, (200, 3)))
    rot[0] = np.diag([1.0, -1, -1])  # pi about x: w = 0
    rot[1] = np.diag([-1.0, 1, -1])
    rot[2] = np.diag([-1.0, -1, 1])
    q = ori.quat_from_matrix(rot)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(ori.matrix_from_quat(q), rot, atol=1e-13)
    np.testing.assert_allclose(ori.quat_from_matrix(np.eye(3)), [0, 0, 0, 1])


def test_small_rotation_is_expm():
    w = np.array([[0.0, 0, 0], [1e-9, 0, 0], [0.05, 0.02, -0.06], [0.3, -0.2, 1.0]])
    np.testing.assert_allclose(ori.small_rotation(w), [expm(hat(v)) for v in w], atol=1e-15)


@pytest.mark.parametrize("d", [np.zeros(3), np.array([1e-4, -2e-4, 3e-5]), np.array([0.2, -0.1, 0.3])])
def test_rotate_with_jacobian_against_expm(d):
    """Exp(d) v and its derivative -[Exp(d) v]x J_l(d) (the mounting correction of the IMU factors)."""
    v = np.array([0.3, -0.5, 0.8])
    rot, u, u_d_d = ori.rotate_with_jacobian(d, v)
    np.testing.assert_allclose(rot, expm(hat(d)), atol=1e-15)
    np.testing.assert_allclose(u, expm(hat(d)) @ v, atol=1e-15)
    np.testing.assert_allclose(u_d_d, central_diff(lambda x: expm(hat(x)) @ v, d, h=1e-6), atol=1e-9)
    # J_l(d) = int_0^1 Exp(s d) ds (the left Jacobian's definition), by Gauss-Legendre.
    nodes, weights = np.polynomial.legendre.leggauss(20)
    jl = sum(0.5 * w * expm(hat(0.5 * (x + 1) * d)) for x, w in zip(nodes, weights, strict=True))
    np.testing.assert_allclose(ori.exp_and_left_jacobian(d)[1], jl, atol=1e-15)


def test_up_from_quaternion():
    r = ori.rpy_matrix(0.1, 0.2, 0.3)
    np.testing.assert_allclose(ori.up_from_quaternion(ori.quat_from_matrix(r)), r.T @ [0, 0, 1], atol=1e-15)


def test_tangent_basis_is_orthonormal_and_normal():
    u = RNG.normal(size=(50, 3))
    u[:, 2] = np.abs(u[:, 2])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    b = ori.tangent_basis(u)
    np.testing.assert_allclose(np.einsum("nij,nik->njk", b, b), np.broadcast_to(np.eye(2), (50, 2, 2)), atol=1e-13)
    np.testing.assert_allclose(np.einsum("ni,nij->nj", u, b), 0, atol=1e-13)
    np.testing.assert_array_equal(ori.tangent_basis([0.0, 0.0, 1.0]), np.eye(3, 2))
    for i in (0, 17):
        out = np.empty((2, 3))
        ori.tangent_basis_t(u[i], out)
        np.testing.assert_array_equal(out, b[i].T)


def test_gamma_from_up_and_jacobian():
    gx, gy = 0.25, -0.4
    up = ori.rpy_matrix(gx, gy, 1.0).T @ [0, 0, 1]
    g, jac = ori.gamma_from_up_with_jacobian(up)
    np.testing.assert_allclose(g, [gx, gy], atol=1e-14)
    fd = central_diff(lambda u: ori.gamma_from_up_with_jacobian(u)[0], up, h=1e-6)
    np.testing.assert_allclose(jac, fd, atol=1e-8)
    g2, jac2 = ori.gamma_from_up_with_jacobian(np.stack([up, up[::-1]]))
    np.testing.assert_array_equal(g2[0], g)
    np.testing.assert_array_equal(jac2[0], jac)
    np.testing.assert_array_equal(g2[1], ori.gamma_from_up_with_jacobian(up[::-1])[0])


def test_the_fused_orientations_frame_turns_the_mounting_onto_the_resting_specific_force():
    """``fused_imu_R_tip``: at the straight pose its up is the direction of ``g0 u + b`` (what an accelerometer-
    aided fusion aligns with at rest), by the smallest rotation (its axis normal to u); the mounting itself
    without a bias or without the fusion."""
    imu = params.default().sensors.imu
    bias = np.array([0.03, -0.02, 0.05])
    biased = dataclasses.replace(imu, accel_bias_m_s2=tuple(bias))
    mount = ori.imu_R_tip(GEOM)
    got = ori.fused_imu_R_tip(GEOM, biased)
    force = params.STANDARD_GRAVITY_M_S2 * mount[:, 2] + bias
    np.testing.assert_allclose(got[:, 2], force / np.linalg.norm(force), atol=1e-14)
    turn = got @ mount.T
    axis = np.array([turn[2, 1] - turn[1, 2], turn[0, 2] - turn[2, 0], turn[1, 0] - turn[0, 1]])
    assert abs(axis @ mount[:, 2]) < 1e-12 and np.linalg.norm(axis) > 1e-3
    np.testing.assert_array_equal(ori.fused_imu_R_tip(GEOM, imu), mount)
    np.testing.assert_array_equal(ori.fused_imu_R_tip(GEOM, dataclasses.replace(biased, fusion="none")), mount)
