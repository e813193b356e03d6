"""The PCC kernels against independent oracles: scipy's matrix exponential for the rotation, numerical
integration of the arc for the positions, integral representations of the series coefficients, the
paper's Eq. 12 in phi/theta at moderate theta, and central differences for every Jacobian."""

import math

import numpy as np
import pytest

from models import params, pcc
from tests.helpers import central_diff, pcc_rotation_oracle

GEOM = params.default().geometry
RNG = np.random.default_rng(7)


def eq12(phi, theta, la):
    """The paper's Eq. 12 written out in phi/theta (reference; singular at theta = 0)."""
    c, s, ct, st = np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta)
    r = np.array([[c * c * ct + s * s, s * c * (ct - 1), c * st],
                  [s * c * (ct - 1), s * s * ct + c * c, s * st],
                  [-c * st, -s * st, ct]])
    t = np.array([c * (1 - ct), s * (1 - ct), st]) * la / theta
    return r, t


def point_oracle(q, offset):
    """The backbone integrated: ``int_0^l_a R(kappa sigma / l_a) e_z dsigma + offset R(kappa) e_z``
    (Gauss-Legendre, 24 nodes: exact to rounding for this analytic integrand)."""
    la, kappa = q[0], np.asarray(q[1:])
    nodes, weights = np.polynomial.legendre.leggauss(24)
    frac = 0.5 * (nodes + 1.0)
    p = sum(0.5 * la * w * pcc_rotation_oracle(f * kappa)[:, 2] for f, w in zip(frac, weights, strict=True))
    return p + offset * pcc_rotation_oracle(kappa)[:, 2]


def coefficient_oracle(n, s):
    """``f_n(s) = int_0^1 (1-u)^n/n! cos(u t) du`` (t = sqrt s) and ``df_n/ds``: f_0 = a, f_1 = b, f_2 = c
    (integration by parts), with no cancellation at any s."""
    t = math.sqrt(s)
    nodes, weights = np.polynomial.legendre.leggauss(40)  # exact to rounding: analytic integrands on [0, 1]
    u, w = 0.5 * (nodes + 1.0), 0.5 * weights
    kernel = w * (1.0 - u) ** n / math.factorial(n)
    # d cos(u t)/ds = -u sin(u t) / (2 t) = -u^2 sinc(u t) / 2
    return float(np.sum(kernel * np.cos(u * t))), float(np.sum(kernel * -0.5 * u * u * np.sinc(u * t / np.pi)))


# theta on both sides of the series switch (0.1 rad), at 0 and large.
THETAS = [0.0, 1e-7, 0.03, 0.0999, 0.1001, 0.5, 1.2]


@pytest.mark.parametrize("theta", THETAS + [0.1 * (1 - 1e-12), 0.1 * (1 + 1e-12), 2.5])
def test_series_coefficients_against_their_integrals(theta):
    """a, b, c and their s-derivatives on both sides of the switch between series and closed form."""
    s = theta**2
    got = pcc.series_coefficients(s)
    for n in range(3):
        value, deriv = coefficient_oracle(n, s)
        assert got[n] == pytest.approx(value, rel=1e-13, abs=1e-16), f"f_{n}"
        # The closed-form derivatives cancel: just above the switch dc/ds = -(da/ds + c)/s carries ~5e-11
        # relative (measured), the series below it ~1e-14.
        rel = 1e-13 if s < pcc.SERIES_BELOW_RAD**2 else 1e-10
        assert got[3 + n] == pytest.approx(deriv, rel=rel, abs=1e-16), f"df_{n}/ds"
    np.testing.assert_array_equal(np.array(pcc.coefficients(np.array([s, s]))).T, [got, got])


@pytest.mark.parametrize("theta", [t for t in THETAS if t > 1e-3])  # Eq. 12 itself cancels badly below
def test_rotation_and_translation_equal_eq12(theta):
    for phi in (0.0, 0.7, 2.5, 4.0):
        kappa = pcc.kappa_from_phi_theta(phi, theta)
        q = np.array([0.145, *kappa])
        r, t = pcc.tip_pose(q)
        r_ref, t_ref = eq12(phi, theta, 0.145)
        np.testing.assert_allclose(r, r_ref, atol=1e-13)
        np.testing.assert_allclose(t, t_ref, atol=1e-13)


@pytest.mark.parametrize("theta", THETAS)
def test_rotation_is_exp_of_bending_vector(theta):
    for phi in (0.0, 1.1, 3.9):
        kappa = pcc.kappa_from_phi_theta(phi, theta)
        np.testing.assert_allclose(pcc.rotation(kappa), pcc_rotation_oracle(kappa), atol=1e-14)


@pytest.mark.parametrize("theta", THETAS)
@pytest.mark.parametrize("offset", [0.0, 0.025])
def test_point_position_is_the_integrated_arc(theta, offset):
    """Eq. 12's translation and the points along the tip z axis (Eq. 46) against the integrated backbone."""
    for phi in (0.4, 2.8):
        q = np.array([0.146, *pcc.kappa_from_phi_theta(phi, theta)])
        np.testing.assert_allclose(pcc.point_position_with_jacobian(q, offset)[0], point_oracle(q, offset),
                                   atol=1e-15)


def test_straight_pose():
    r, t = pcc.tip_pose(np.array([0.14, 0.0, 0.0]))
    np.testing.assert_array_equal(r, np.eye(3))
    np.testing.assert_allclose(t, [0, 0, 0.14])


def test_lengths_and_q_invert_each_other_and_match_eq13():
    q = np.array([0.146, 0.2, -0.35])
    l = pcc.lengths_from_q(q, GEOM)
    phi, theta = pcc.phi_theta(q[1:])
    expected = q[0] - GEOM.d_m * np.cos(GEOM.sigma_rad - phi) * theta  # Eq. 13
    np.testing.assert_allclose(l, expected, atol=1e-15)
    np.testing.assert_allclose(pcc.q_from_lengths(l, GEOM), q, atol=1e-15)


def test_equal_lengths_are_straight():
    q = pcc.q_from_lengths(np.full(3, 0.147), GEOM)
    np.testing.assert_allclose(q, [0.147, 0, 0], atol=1e-15)


def test_phi_theta_round_trip_and_range():
    phi = np.array([0.0, 1.0, 3.0, 5.0, 6.28])
    kappa = pcc.kappa_from_phi_theta(phi, 0.4)
    phi2, theta2 = pcc.phi_theta(kappa)
    np.testing.assert_allclose(phi2, phi, atol=1e-14)
    np.testing.assert_allclose(theta2, 0.4)
    assert pcc.phi_theta(np.array([0.0, 0.0]))[0] == 0.0
    assert pcc.phi_theta(np.array([1.0, -1e-300]))[0] < 2 * np.pi


@pytest.mark.parametrize("theta", THETAS)
@pytest.mark.parametrize("offset", [0.0, 0.025])
def test_point_position_jacobian(theta, offset):
    q = np.array([0.146, *pcc.kappa_from_phi_theta(2.2, theta)])
    _, jac = pcc.point_position_with_jacobian(q, offset)
    num = central_diff(lambda x: pcc.point_position_with_jacobian(x, offset)[0], q, h=1e-6)
    np.testing.assert_allclose(jac, num, atol=1e-8)


def test_marker_is_tip_plus_offset_along_tip_z():
    q = np.array([0.148, 0.3, 0.1])
    r, t = pcc.tip_pose(q)
    expected = t + r[:, 2] * GEOM.marker_offset_m + [0, 0, GEOM.camera_top_offset_m]
    np.testing.assert_allclose(pcc.marker_position(q, GEOM), expected, atol=1e-15)


def test_marker_through_the_camera_to_base_transform():
    """cam_p = cam_R_0 (0_p + d_top e_z) + t with cam_R_0 = Rz Ry Rx (Eq. 22 order), and its Jacobian."""
    import dataclasses

    from models import orientation

    geom = dataclasses.replace(GEOM, camera_base_rpy_deg=(2.0, -3.0, 40.0),
                               camera_base_translation_m=(0.01, -0.02, 0.3), camera_top_offset_m=0.004)
    q = np.array([0.148, 0.3, 0.1])
    r = orientation.rpy_matrix(*np.radians([2.0, -3.0, 40.0]))
    p0 = pcc.point_position_with_jacobian(q, geom.marker_offset_m)[0] + [0, 0, 0.004]
    p, jac = pcc.marker_position_with_jacobian(q, geom)
    np.testing.assert_allclose(p, r @ p0 + [0.01, -0.02, 0.3], atol=1e-15)
    num = central_diff(lambda x: pcc.marker_position(x, geom), q, h=1e-6)
    np.testing.assert_allclose(jac, num, atol=1e-8)


def test_arc_points_start_at_base_and_end_at_tip():
    """Eq. 28: the point at arc fraction f is the arc (f l_a, f kappa), checked against the integral."""
    q = np.array([0.15, 0.25, -0.1])
    pts = pcc.arc_points(q, GEOM, n=9)
    assert pts.shape == (10, 3)
    np.testing.assert_allclose(pts[0], 0, atol=1e-15)
    np.testing.assert_allclose(pts[3], point_oracle(q * 3 / 8, 0.0), atol=1e-15)
    np.testing.assert_allclose(pts[8], pcc.tip_pose(q)[1])
    np.testing.assert_allclose(pts[9], pcc.end_effector_position(q, GEOM))
    seg = np.linalg.norm(np.diff(pts[:9], axis=0), axis=1)  # equal chords on a circle
    np.testing.assert_allclose(seg, seg[0], rtol=1e-12)


@pytest.mark.parametrize("theta", THETAS)
def test_body_angular_velocity_equals_finite_difference_of_rotation(theta):
    """omega^ = R^T R' with R = expm (the oracle), differenced along kappa' in time."""
    kappa0 = pcc.kappa_from_phi_theta(0.8, theta)
    kdot = np.array([0.3, -0.7])
    h = 1e-6
    r_m, r_p = pcc_rotation_oracle(kappa0 - h * kdot), pcc_rotation_oracle(kappa0 + h * kdot)
    omega_hat = pcc_rotation_oracle(kappa0).T @ (r_p - r_m) / (2 * h)
    omega = pcc.body_angular_velocity(kappa0, kdot)
    np.testing.assert_allclose(omega, [omega_hat[2, 1], omega_hat[0, 2], omega_hat[1, 0]], atol=1e-8)


@pytest.mark.parametrize("theta", THETAS)
def test_body_angular_velocity_jacobians(theta):
    kappa = pcc.kappa_from_phi_theta(4.1, theta)
    kdot = np.array([-0.4, 0.9])
    _, w_k, w_kd = pcc.body_angular_velocity_with_jacobian(kappa, kdot)
    fd_k = central_diff(lambda k: pcc.body_angular_velocity(k, kdot), kappa, h=1e-6)
    fd_kd = central_diff(lambda v: pcc.body_angular_velocity(kappa, v), kdot, h=1e-6)
    np.testing.assert_allclose(w_k, fd_k, atol=1e-8)
    np.testing.assert_allclose(w_kd, fd_kd, atol=1e-8)


def test_vectorised_equals_elementwise():
    q = np.column_stack([0.14 + 0.01 * RNG.random(20), RNG.normal(0, 0.3, (20, 2))])
    q[0, 1:] = 0.0
    kd = RNG.normal(0, 1, (20, 2))
    p, jac = pcc.point_position_with_jacobian(q, 0.02)
    om, wk, wkd = pcc.body_angular_velocity_with_jacobian(q[:, 1:], kd)
    rot = pcc.rotation(q[:, 1:])
    for i in range(20):
        p_i, jac_i = pcc.point_position_with_jacobian(q[i], 0.02)
        np.testing.assert_array_equal(p[i], p_i)
        np.testing.assert_array_equal(jac[i], jac_i)
        np.testing.assert_array_equal(rot[i], pcc.rotation(q[i, 1:]))
        om_i, wk_i, wkd_i = pcc.body_angular_velocity_with_jacobian(q[i, 1:], kd[i])
        np.testing.assert_array_equal(om[i], om_i)
        np.testing.assert_array_equal(wk[i], wk_i)
        np.testing.assert_array_equal(wkd[i], wkd_i)


def test_neutral_axis_eq47():
    np.testing.assert_allclose(pcc.neutral_axis_arc_length(0.5, GEOM),
                               GEOM.l0_m + 0.5 * GEOM.neutral_axis_offset_m)


def test_second_series_is_the_derivative_of_the_first():
    for s in [0.0, 1e-4, 0.0099, 0.0101, 0.3, 2.0]:
        h = 1e-6
        a_s = [pcc.coefficients(s + d)[3] for d in (-h, h)] if s > 0 else [pcc.coefficients(d)[3] for d in (0.0, h)]
        b_s = [pcc.coefficients(s + d)[4] for d in (-h, h)] if s > 0 else [pcc.coefficients(d)[4] for d in (0.0, h)]
        step = 2 * h if s > 0 else h
        a_ss, b_ss = pcc.second_series_coefficients(s)
        assert a_ss == pytest.approx(float(a_s[1] - a_s[0]) / step, rel=2e-4, abs=1e-9)
        assert b_ss == pytest.approx(float(b_s[1] - b_s[0]) / step, rel=2e-4, abs=1e-9)


def test_second_series_is_the_sum_of_the_exact_taylor_terms_below_the_switch():
    """The Taylor branch against the series summed to 12 terms: ``a = sum (-1)^n s^n / (2n+1)!``, ``b = sum
    (-1)^n s^n / (2n+2)!``, so ``a_ss = sum n (n-1) (-1)^n s^(n-2) / (2n+1)!`` (and b alike). Just under
    the switch every kept term counts (the s^3 one is 3e-11 relative)."""
    for s in (0.0099, 0.005, 1e-4, 0.0):
        for got, first in zip(pcc.second_series_coefficients(s), (1, 2), strict=True):
            want = math.fsum(n * (n - 1) * (-1) ** n * s ** (n - 2) / math.factorial(2 * n + first)
                             for n in range(2, 14))
            assert got == pytest.approx(want, rel=2e-14, abs=0.0)
