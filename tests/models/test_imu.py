"""The accelerometer kernel (models/imu.py) against finite differences of the PCC point position, the
second series against finite differences of the first, and the specific force's frame and gravity."""

import numpy as np
import pytest

from models import imu, orientation, params, pcc

GEOM = params.default().geometry


def trajectory(t, theta_scale):
    """A smooth configuration path q(t) (N, 3) with its analytic rate and acceleration: arc length and a
    bending vector turning and swelling (theta up to ``theta_scale`` [rad], through the series region)."""
    w1, w2 = 3.0, 5.0
    la = 0.14 + 0.004 * np.sin(w1 * t)
    la_d, la_dd = 0.004 * w1 * np.cos(w1 * t), -0.004 * w1 * w1 * np.sin(w1 * t)
    r, r_d = theta_scale * np.sin(w2 * t), theta_scale * w2 * np.cos(w2 * t)
    r_dd = -theta_scale * w2**2 * np.sin(w2 * t)
    c, s = np.cos(w1 * t), np.sin(w1 * t)
    kx, ky = r * c, r * s
    kx_d, ky_d = r_d * c - r * w1 * s, r_d * s + r * w1 * c
    kx_dd = r_dd * c - 2 * r_d * w1 * s - r * w1 * w1 * c
    ky_dd = r_dd * s + 2 * r_d * w1 * c - r * w1 * w1 * s
    return (np.stack([la, kx, ky], -1), np.stack([la_d, kx_d, ky_d], -1), np.stack([la_dd, kx_dd, ky_dd], -1))


@pytest.mark.parametrize("theta_scale", [0.05, 0.6])  # inside and outside the Taylor series
@pytest.mark.parametrize("offset_m", [0.0, 0.02])
def test_point_acceleration_is_the_second_difference_of_the_point(theta_scale, offset_m):
    t = np.linspace(0.0, 1.2, 37)
    h = 1e-4
    q, qd, qdd = trajectory(t, theta_scale)
    p = [pcc.point_position_with_jacobian(trajectory(t + d, theta_scale)[0], offset_m)[0] for d in (-h, 0.0, h)]
    fd = (p[0] - 2.0 * p[1] + p[2]) / h**2
    acc = imu.point_acceleration(q, qd, qdd, offset_m)
    assert np.abs(acc).max() > 0.1  # the motion is not trivial
    np.testing.assert_allclose(acc, fd, atol=2e-6 * np.abs(acc).max() + 1e-7)


def test_at_rest_the_accelerometer_reads_plus_g_along_the_world_up_in_the_imu_frame():
    rng = np.random.default_rng(3)
    q = np.column_stack([np.full(5, 0.14), rng.normal(0.0, 0.4, (5, 2))])
    imu_r_tip = orientation.imu_R_tip(GEOM)
    f = imu.specific_force(q, np.zeros_like(q), np.zeros_like(q), imu_r_tip)
    up_imu = pcc.rotation(q[:, 1:])[:, 2, :] @ imu_r_tip.T  # imu_R_tip base_R_tip^T e_z, row by row
    np.testing.assert_allclose(f, params.STANDARD_GRAVITY_M_S2 * up_imu, atol=1e-12)
    straight = imu.specific_force(np.array([[0.14, 0.0, 0.0]]), np.zeros((1, 3)), np.zeros((1, 3)), np.eye(3))
    np.testing.assert_allclose(straight, [[0.0, 0.0, params.STANDARD_GRAVITY_M_S2]], atol=1e-15)


def test_specific_force_is_the_tip_acceleration_minus_gravity_rotated_into_the_imu():
    t = np.linspace(0.0, 1.0, 11)
    q, qd, qdd = trajectory(t, 0.5)
    imu_r_tip = orientation.imu_R_tip(GEOM)
    a = imu.point_acceleration(q, qd, qdd) + np.array([0.0, 0.0, params.STANDARD_GRAVITY_M_S2])
    expected = np.einsum("ij,njk,nk->ni", imu_r_tip, np.swapaxes(pcc.rotation(q[:, 1:]), -1, -2), a)
    np.testing.assert_allclose(imu.specific_force(q, qd, qdd, imu_r_tip), expected, atol=1e-12)
