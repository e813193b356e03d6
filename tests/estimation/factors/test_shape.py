"""The shape factors of estimation/factors/shape.py (``--shape two-piece``): shapes of every H, zero error at the
truth, every Jacobian of ``linearize()`` against gtsam.utils.numerical_derivative, the PCC factors at c = 0, and a
tiny graph that recovers c from the camera."""

import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from estimation.factors import custom as fac
from estimation.factors import keys
from estimation.factors import shape as sh
from models import backbone, orientation, params, pcc, system

PARAMS = params.default()
CTX = fac.Context.create(PARAMS)
SCTX = sh.ShapeContext.create(PARAMS, CTX.dt_s)
DT = CTX.dt_s
MOUNT_MRAD = np.array([2.0, -3.0, 5.0])
BIAS_MRAD_S = np.array([1.0, -2.0, 0.5])
R_MOUNT = orientation.small_rotation(MOUNT_MRAD * 1e-3)
C0_MRAD, C1_MRAD = np.array([30.0, -12.0]), np.array([34.0, -9.0])


def state_pair(theta=0.4):
    q = np.array([0.147, *pcc.kappa_from_phi_theta(1.2, theta)])
    x0 = np.concatenate([[1.9e5, 1.6e5, 2.2e5], pcc.lengths_from_q(q, PARAMS.geometry), [0.004, -0.006, 0.002]])
    return x0, system.step(x0, np.array([2e-8, -1e-8, 0.5e-8]), DT, PARAMS)


def values_for(x0, x1, c0=C0_MRAD, c1=C1_MRAD):
    v = gtsam.Values()
    for k, x, c in ((0, x0, c0), (1, x1, c1)):
        v.insert(keys.S(k), keys.from_si(x, 0.0, BIAS_MRAD_S * 1e-3))
        v.insert(keys.C(k), np.asarray(c, float))
    v.insert(keys.MOUNT, MOUNT_MRAD)
    return v


def check_jacobian(factor, values, rtol=1e-5, atol=1e-7):
    """Shapes via unwhitenedError, then each whitened block of linearize() against numericalDerivative11 of the
    whitened error in that key (vector keys: retract is addition)."""
    ks = list(factor.keys())
    h = gtsam.JacobianVector([np.empty((0, 0))] * len(ks))
    assert factor.unwhitenedError(values, h).shape == (factor.dim(),)
    for i, key in enumerate(ks):
        assert h[i].shape == (factor.dim(), values.atVector(key).size), f"H[{i}] has shape {h[i].shape}"
    a, b = factor.linearize(values).jacobian()
    np.testing.assert_allclose(-b, factor.whitenedError(values), rtol=1e-9, atol=1e-12)
    col = 0
    for key in ks:
        x = values.atVector(key)

        def err(xi, key=key):
            v = gtsam.Values(values)
            v.update(key, xi)
            return factor.whitenedError(v)

        numeric = numericalDerivative11(err, x, 1e-5 * max(1.0, float(np.abs(x).max())))
        block = a[:, col:col + x.size]
        np.testing.assert_allclose(block, numeric, rtol=rtol, atol=atol * max(1.0, np.abs(numeric).max()),
                                   err_msg=f"key {gtsam.Symbol(key).string()}")
        col += x.size


def _at(tau, x0, x1):
    """Lengths and rates (SI) at tau, and c [rad]."""
    w0, w1 = fac.hermite_weights(tau, DT)
    xt = (w0 @ keys.from_si(x0) + w1 @ keys.from_si(x1)) * keys.M_PER_UNIT
    c = ((1 - tau) * C0_MRAD + tau * C1_MRAD) * 1e-3
    return xt[:3], xt[3:], c


@pytest.mark.parametrize("tau", [0.0, 0.37, 0.999])
@pytest.mark.parametrize("theta", [0.0, 0.08, 0.5])
def test_tilt_factor(tau, theta):
    x0, x1 = state_pair(theta)
    l, _, c = _at(tau, x0, x1)
    rot = backbone.point_pose(pcc.q_from_lengths(l, PARAMS.geometry), c.reshape(1, 2), backbone.TWO_PIECE).rotation
    up = R_MOUNT @ CTX.imu_R_tip @ rot[2]
    v = values_for(x0, x1)
    np.testing.assert_allclose(sh.tilt_factor(CTX, SCTX, 0, tau, up, 1.345).unwhitenedError(v), 0.0, atol=1e-12)
    tilted = orientation.small_rotation(np.array([0.002, -0.001, 0.0])) @ up
    check_jacobian(sh.tilt_factor(CTX, SCTX, 0, tau, tilted, None), v)
    check_jacobian(sh.tilt_factor(CTX, SCTX, 0, tau, tilted, None, with_mount=False), v)


@pytest.mark.parametrize("tau", [0.0, 0.6])
@pytest.mark.parametrize("theta", [0.0, 0.09, 0.45])
def test_gyro_factor(tau, theta):
    x0, x1 = state_pair(theta)
    l, ld, c = _at(tau, x0, x1)
    q, qd = pcc.q_from_lengths(l, PARAMS.geometry), pcc.q_from_lengths(ld, PARAMS.geometry)
    # The body rate by differentiating the backbone's rotation along (q + t q', c + t c'): R^T dR/dt = [omega]x.
    cd = (C1_MRAD - C0_MRAD) * 1e-3 / DT
    h = 1e-6
    rot = [backbone.point_pose(q + s * qd, (c + s * cd).reshape(1, 2), backbone.TWO_PIECE).rotation for s in (-h, h)]
    mid = backbone.point_pose(q, c.reshape(1, 2), backbone.TWO_PIECE).rotation
    skew = mid.T @ (rot[1] - rot[0]) / (2 * h)
    omega_tip = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
    omega = R_MOUNT @ CTX.imu_R_tip @ omega_tip + BIAS_MRAD_S * 1e-3
    v = values_for(x0, x1)
    np.testing.assert_allclose(sh.gyro_factor(CTX, SCTX, 0, tau, omega, 1.345).unwhitenedError(v), 0.0, atol=1e-7)
    check_jacobian(sh.gyro_factor(CTX, SCTX, 0, tau, omega + 1e-3, None), v)


@pytest.mark.parametrize("tau", [0.0, 0.5])
def test_marker_factor(tau):
    x0, x1 = state_pair(0.3)
    l, _, c = _at(tau, x0, x1)
    marker = backbone.marker_pose(pcc.q_from_lengths(l, PARAMS.geometry), c.reshape(1, 2), backbone.TWO_PIECE,
                                  PARAMS.geometry).point
    v = values_for(x0, x1)
    np.testing.assert_allclose(sh.marker_factor(CTX, SCTX, 0, tau, marker, 1.345).unwhitenedError(v), 0.0,
                               atol=1e-9)
    check_jacobian(sh.marker_factor(CTX, SCTX, 0, tau, marker + 1e-4, None), v)


def test_statics_prior():
    x0, x1 = state_pair(0.4)
    v = values_for(x0, x1)
    q = pcc.q_from_lengths(x0[3:6], PARAMS.geometry)
    c_star = backbone.gravity_coordinates(q, SCTX.load, backbone.TWO_PIECE)[0][0] * PARAMS.estimator.shape_statics_gain
    f = sh.statics_prior(CTX, SCTX, 0)
    np.testing.assert_allclose(f.unwhitenedError(v), C0_MRAD - c_star * 1e3, rtol=1e-12)
    assert np.abs(c_star).max() > 1e-3  # the statics bend a 0.4 rad arc by mrad, not nothing
    check_jacobian(f, v)


@pytest.mark.parametrize("tau", [0.0, 0.6])
def test_at_c_zero_the_factors_are_the_pcc_ones(tau):
    """With c = 0 the backbone is the PCC arc: the tilt and gyro residuals and their state Jacobians are PCC's."""
    x0, x1 = state_pair(0.35)
    v = values_for(x0, x1, np.zeros(2), np.zeros(2))
    up = orientation.small_rotation(np.array([0.01, 0.02, 0.0])) @ np.array([0.0, 0.0, 1.0])
    omega = np.array([0.1, -0.2, 0.05])
    for ours, theirs in ((sh.tilt_factor(CTX, SCTX, 0, tau, up, None), fac.tilt_factor(CTX, 0, tau, up, None)),
                         (sh.gyro_factor(CTX, SCTX, 0, tau, omega, None), fac.gyro_factor(CTX, 0, tau, omega, None))):
        np.testing.assert_allclose(ours.unwhitenedError(v), theirs.unwhitenedError(v), atol=1e-12)
        a, _ = ours.linearize(v).jacobian()
        b, _ = theirs.linearize(v).jacobian()
        d = keys.DIM
        np.testing.assert_allclose(a[:, :2 * d], b[:, :2 * d], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a[:, -3:], b[:, -3:], rtol=1e-9, atol=1e-9)


def test_tiny_graph_recovers_c_from_the_camera():
    """Known states (tight priors), a noise-free camera marker per step from a true c, c started at the statics
    and a wide statics prior (the camera alone sees c: 0.3 mm at 30 mrad): the marker, walk and statics factors give
    back the true c."""
    n = 6
    sctx = dataclasses.replace(SCTX, prior_sigma=1e4)
    x0, _ = state_pair(0.4)
    xs = [x0]
    for _ in range(n - 1):
        xs.append(system.step(xs[-1], np.array([2e-8, -1e-8, 0.5e-8]), DT, PARAMS))
    c_true = np.array([25.0, -15.0])  # mrad, far from the statics'
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k, x in enumerate(xs):
        s = keys.from_si(x)
        graph.add(fac.state_prior(k, s, np.full(keys.DIM, 1e-6)))
        values.insert(keys.S(k), s)
        values.insert(keys.C(k), sctx.statics(pcc.q_from_lengths(x[3:6], PARAMS.geometry))[0])
        graph.add(sh.statics_prior(CTX, sctx, k))
        if k < n - 1:
            graph.add(sh.walk(sctx, k))
            marker = backbone.marker_pose(pcc.q_from_lengths(x[3:6], PARAMS.geometry), c_true.reshape(1, 2) * 1e-3,
                                          backbone.TWO_PIECE, PARAMS.geometry).point
            graph.add(sh.marker_factor(CTX, sctx, k, 0.0, marker, None))
    start = graph.error(values)
    for _ in range(10):
        values = values.retract(graph.linearize(values).optimize())
    assert graph.error(values) < 1e-5 * start  # what is left: the wide prior and the walk
    for k in range(n):
        np.testing.assert_allclose(values.atVector(keys.C(k)), c_true, atol=0.05)  # mrad
