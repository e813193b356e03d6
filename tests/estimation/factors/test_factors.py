"""Every custom factor: shapes first (an unfilled or misshapen H crashes the interpreter), zero error at
the truth, the Jacobian through ``linearize()`` against central differences, and a tiny graph that
recovers the truth."""

import dataclasses

import gtsam
import numpy as np
import pytest

from estimation.factors import custom as fac
from estimation.factors import keys
from estimation.factors.graph import Grid
from estimation.solvers.smoother import gauss_newton
from models import orientation, params, pcc, system

PARAMS = params.default()
CTX = fac.Context.create(PARAMS)
DT = CTX.dt_s
RNG = np.random.default_rng(11)


def state_pair(theta=0.4):
    """Two consecutive graph states (P, X) one step apart, on a true trajectory of the model."""
    l_a = 0.147
    q = np.array([l_a, *pcc.kappa_from_phi_theta(1.2, theta)])
    l = pcc.lengths_from_q(q, PARAMS.geometry)
    x0 = np.concatenate([[1.9e5, 1.6e5, 2.2e5], l, [0.004, -0.006, 0.002]])
    u = np.array([2e-8, -1e-8, 0.5e-8])
    x1 = system.step(x0, u, DT, PARAMS)
    return x0, x1, u


def values_for(x0, x1, w=(0.0, 0.0)):
    """Graph values of two states (disturbance in m/s^2, the bias BIAS_MRAD_S) and the mounting correction."""
    v = gtsam.Values()
    for k, x in ((0, x0), (1, x1)):
        v.insert(keys.S(k), keys.from_si(x, w[k], BIAS_MRAD_S * 1e-3))
    v.insert(keys.MOUNT, MOUNT_MRAD)
    return v


MOUNT_MRAD = np.array([2.0, -3.0, 5.0])
BIAS_MRAD_S = np.array([1.0, -2.0, 0.5])
R_MOUNT = orientation.small_rotation(MOUNT_MRAD * 1e-3)


def check_jacobian(factor, values, rtol=1e-5, atol=1e-7):
    """Shapes via unwhitenedError, then the whitened Jacobian of linearize() against central differences
    of the whitened error (the points used keep robust weights at 1)."""
    ks = list(factor.keys())
    h = gtsam.JacobianVector([np.empty((0, 0))] * len(ks))
    e = factor.unwhitenedError(values, h)
    assert e.shape == (factor.dim(),)
    for i, key in enumerate(ks):
        assert h[i].shape == (factor.dim(), values.atVector(key).size), f"H[{i}] has shape {h[i].shape}"
    lin = factor.linearize(values)
    a, b = lin.jacobian()
    whitened = lambda vals: factor.whitenedError(vals)  # noqa: E731
    np.testing.assert_allclose(-b, whitened(values), rtol=1e-9, atol=1e-12)
    cols = []
    for key in ks:
        dim = values.atVector(key).size
        for j in range(dim):
            step = 1e-5 * max(1.0, abs(values.atVector(key)[j]))
            vec = np.zeros(dim)
            vec[j] = step
            dp, dm = gtsam.VectorValues(), gtsam.VectorValues()
            for other in ks:
                n_o = values.atVector(other).size
                dp.insert(other, vec if other == key else np.zeros(n_o))
                dm.insert(other, -vec if other == key else np.zeros(n_o))
            cols.append((whitened(values.retract(dp)) - whitened(values.retract(dm))) / (2 * step))
    numeric = np.column_stack(cols)
    np.testing.assert_allclose(a, numeric, rtol=rtol, atol=atol * max(1.0, np.abs(numeric).max()))


@pytest.mark.parametrize("theta", [0.0, 0.05, 0.4])
def test_process_factor_with_valve_input(theta):
    x0, x1, u = state_pair(theta)
    f = fac.process_factor(CTX, 0, u)
    v = values_for(x0, x1)
    assert f.dim() == keys.DIM
    np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-9)
    check_jacobian(f, values_for(x0, x1 + 1e-4 * RNG.normal(size=9) * keys.SI_PER_GRAPH, w=(0.3, -0.2)))


@pytest.mark.parametrize("theta", [0.0, 0.4])
def test_process_factor_without_valve_record(theta):
    x0, x1, _ = state_pair(theta)
    y1 = system.step_length(x0[3:], x0[:3], x1[:3], DT, PARAMS)
    x1 = np.concatenate([x1[:3], y1])
    f = fac.process_factor(CTX, 0, None)
    residual = f.unwhitenedError(values_for(x0, x1))
    np.testing.assert_allclose(residual[3:], 0.0, atol=1e-9)
    np.testing.assert_allclose(residual[:3], (x1[:3] - x0[:3]) / keys.PA_PER_UNIT, rtol=1e-12)  # the walk
    check_jacobian(f, values_for(x0, x1, w=(0.3, -0.2)))


def test_process_factor_with_disturbance():
    """A disturbance acceleration w held over the step moves l by dt^2/2 w and l' by dt w."""
    x0, x1, u = state_pair(0.3)
    w = np.array([0.5, -1.0, 2.0])  # m/s^2
    phi = CTX.noise.disturbance_phi
    shifted = x1 + np.r_[np.zeros(3), 0.5 * DT**2 * w, DT * w]
    f = fac.process_factor(CTX, 0, u)
    v = values_for(x0, shifted, w=(w, phi * w))
    np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-9)
    check_jacobian(f, v)
    m = fac.process_factor(CTX, 0, None)
    y1 = system.step_length(x0[3:], x0[:3], x0[:3], DT, PARAMS) + np.r_[0.5 * DT**2 * w, DT * w]
    v = values_for(x0, np.concatenate([x0[:3], y1]), w=(w, phi * w))
    np.testing.assert_allclose(m.unwhitenedError(v), 0.0, atol=1e-9)
    check_jacobian(m, v)


def test_process_factor_has_the_gauss_markov_step_and_the_bias_walk():
    est = PARAMS.estimator
    phi = np.exp(-DT / est.disturbance_time_s)
    x0, x1, u = state_pair()
    f = fac.process_factor(CTX, 0, u)
    w0 = np.array([1.0, -0.5, 0.2])
    x1 = x1 + np.r_[np.zeros(3), 0.5 * DT**2 * w0, DT * w0]  # the step of Eq. 21 with w0 held
    base = f.error(values_for(x0, x1, w=(w0, phi * w0)))
    assert base < 1e-12
    sigma = est.disturbance_m_s2 * np.sqrt(1 - phi**2)  # m/s^2
    v = values_for(x0, x1, w=(w0, phi * w0 + np.array([sigma, 0, 0])))
    np.testing.assert_allclose(f.error(v) - base, 0.5, rtol=1e-6)  # one standard deviation off
    sig_b = np.radians(est.gyro_bias_walk_deg_s_sqrt_s) * 1e3 * np.sqrt(DT)  # mrad/s
    v = gtsam.Values()
    v.insert(keys.S(0), keys.from_si(x0, w0, [1e-3, 0, 0]))
    v.insert(keys.S(1), keys.from_si(x1, phi * w0, [1e-3 + 2 * sig_b * 1e-3, 0, 0]))
    np.testing.assert_allclose(f.error(v) - base, 2.0, rtol=1e-6)  # the bias moved by two standard deviations


@pytest.mark.parametrize("tau", [0.0, 0.37, 0.999])
@pytest.mark.parametrize("theta", [0.0, 0.08, 0.5])
def test_tilt_and_gamma_factors(tau, theta):
    x0, x1, _ = state_pair(theta)
    w0, w1 = fac.hermite_weights(tau, DT)
    l_t = (w0 @ keys.from_si(x0) + w1 @ keys.from_si(x1))[:3] * keys.M_PER_UNIT
    kappa = pcc.q_from_lengths(l_t, PARAMS.geometry)[1:]
    up = R_MOUNT @ orientation.tilt_with_jacobian(kappa, CTX.imu_R_tip)[0]
    v = values_for(x0, x1)
    f = fac.tilt_factor(CTX, 0, tau, up, huber_k=1.345)
    np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-12)
    tilted = orientation.small_rotation(np.array([0.002, -0.001, 0.0])) @ up
    check_jacobian(fac.tilt_factor(CTX, 0, tau, tilted, huber_k=None), v)
    gamma, _ = orientation.gamma_from_up_with_jacobian(up)
    g = fac.gamma_factor(CTX, 0, tau, gamma, huber_k=1.345)
    np.testing.assert_allclose(g.unwhitenedError(v), 0.0, atol=1e-12)
    check_jacobian(fac.gamma_factor(CTX, 0, tau, gamma + 0.003, huber_k=None), v)


@pytest.mark.parametrize("tau", [0.0, 0.6])
@pytest.mark.parametrize("theta", [0.0, 0.09, 0.45])
def test_gyro_factor(tau, theta):
    x0, x1, _ = state_pair(theta)
    w0, w1 = fac.hermite_weights(tau, DT)
    xt = (w0 @ keys.from_si(x0) + w1 @ keys.from_si(x1)) * keys.M_PER_UNIT
    c = pcc.config_matrix(PARAMS.geometry)[1:]
    bias = np.array([1.0, -2.0, 0.5])
    omega = R_MOUNT @ CTX.imu_R_tip @ pcc.body_angular_velocity(c @ xt[:3], c @ xt[3:]) + bias * keys.RAD_S_PER_UNIT
    v = values_for(x0, x1, bias)
    f = fac.gyro_factor(CTX, 0, tau, omega, huber_k=1.345)
    np.testing.assert_allclose(f.unwhitenedError(v), 0.0, atol=1e-12)
    check_jacobian(fac.gyro_factor(CTX, 0, tau, omega + 1e-3, huber_k=None), v)


@pytest.mark.parametrize("tau", [0.0, 0.5])
def test_marker_factor(tau):
    x0, x1, _ = state_pair(0.3)
    w0, w1 = fac.hermite_weights(tau, DT)
    l_t = (w0 @ keys.from_si(x0) + w1 @ keys.from_si(x1))[:3] * keys.M_PER_UNIT
    marker = pcc.marker_position(pcc.q_from_lengths(l_t, PARAMS.geometry), PARAMS.geometry)
    v = values_for(x0, x1)
    np.testing.assert_allclose(fac.marker_factor(CTX, 0, tau, marker, 1.345).unwhitenedError(v), 0.0, atol=1e-9)
    check_jacobian(fac.marker_factor(CTX, 0, tau, marker + 1e-4, None), v)


def test_pressure_factor_is_exact_interpolation():
    x0, x1, _ = state_pair()
    tau = np.array([0.0, 0.2, 0.8])
    z = (1 - tau)[:, None] * x0[:3] + tau[:, None] * x1[:3]
    f = fac.pressure_factor(CTX, 0, tau, z)
    v = values_for(x0, x1)
    assert f.error(v) < 1e-20
    # Off the truth: the linearisation is the exact interpolation, whitened by the sensor noise.
    off = values_for(x0, x1 + 100.0 * np.r_[np.ones(3), np.zeros(6)])
    a, b = f.linearize(off).jacobian()
    sigma = PARAMS.sensors.pressure.noise_pa / keys.PA_PER_UNIT
    pick = np.eye(3, keys.DIM)
    expected = np.hstack([np.kron((1 - tau)[:, None], pick), np.kron(tau[:, None], pick)]) / sigma
    np.testing.assert_allclose(a, expected, rtol=1e-12)
    np.testing.assert_allclose(-b, np.kron(tau, np.full(3, 0.1)) / sigma, rtol=1e-9)


def test_hermite_weights_interpolate_cubics_exactly():
    c = RNG.normal(size=(4, 3))
    pos = lambda t: c[0] + c[1] * t + c[2] * t**2 + c[3] * t**3  # noqa: E731
    vel = lambda t: c[1] + 2 * c[2] * t + 3 * c[3] * t**2  # noqa: E731
    t0, dt, tau = 0.3, 0.005, 0.37
    w0, w1 = fac.hermite_weights(tau, dt)
    other = RNG.normal(size=3)  # pressures, disturbances and bias do not enter the interpolation
    xt = (w0 @ np.r_[other, pos(t0), vel(t0), other, other]
          + w1 @ np.r_[-other, pos(t0 + dt), vel(t0 + dt), other, -other])
    np.testing.assert_allclose(xt, np.r_[pos(t0 + tau * dt), vel(t0 + tau * dt)], rtol=1e-10)


def test_tiny_graph_recovers_the_truth():
    """10 steps of the model, pressure + tilt + gyro samples, a perturbed start: Gauss-Newton returns
    the true states."""
    n = 10
    u = np.array([3e-8, -2e-8, 1e-8])
    x = [np.concatenate([[1.9e5, 1.5e5, 2.1e5],
                         pcc.lengths_from_q([0.146, 0.25, -0.1], PARAMS.geometry), np.zeros(3)])]
    for _ in range(n - 1):
        x.append(system.step(x[-1], u, DT, PARAMS))
    x = np.array(x)
    bias = np.array([3.0, -1.0, 2.0])
    c = pcc.config_matrix(PARAMS.geometry)[1:]
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    s_true = keys.from_si(x, 0.0, bias * 1e-3)
    graph.add(fac.state_prior(0, s_true[0], np.repeat([1.0, 0.5, 5.0, 0.5, 10.0], 3)))
    for k in range(n):
        values.insert(keys.S(k), s_true[k] + np.r_[RNG.normal(0, 2.0, 3), RNG.normal(0, 0.3, 6), np.zeros(3),
                                                   np.ones(3)])
        kappa = c @ x[k, 3:6]
        up = R_MOUNT @ orientation.tilt_with_jacobian(kappa, CTX.imu_R_tip)[0]
        omega = R_MOUNT @ CTX.imu_R_tip @ pcc.body_angular_velocity(kappa, c @ x[k, 6:9]) + bias * 1e-3
        if k < n - 1:
            graph.add(fac.tilt_factor(CTX, k, 0.0, up, 1.345))
            graph.add(fac.gyro_factor(CTX, k, 0.0, omega, 1.345))
            graph.add(fac.pressure_factor(CTX, k, np.array([0.0]), x[k, :3][None]))
            graph.add(fac.process_factor(CTX, k, u))
    graph.add(gtsam.PriorFactorVector(keys.MOUNT, MOUNT_MRAD, gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    values.insert(keys.MOUNT, MOUNT_MRAD + 0.5)
    solved, report = gauss_newton(graph, values, 20, 1e-12)
    assert report.final_error < 1e-6
    for k in range(n - 1):
        np.testing.assert_allclose(solved.atVector(keys.S(k))[keys.SL], s_true[k][keys.SL], atol=1e-4)  # 0.1 um
        np.testing.assert_allclose(solved.atVector(keys.S(k))[keys.SP], s_true[k][keys.SP], atol=1e-4)


def test_grid_locate():
    g = Grid(1.0, 0.005)
    k, tau = g.locate(np.array([1.0, 1.0025, 1.005, 1.0074999]))
    np.testing.assert_array_equal(k, [0, 0, 1, 1])
    np.testing.assert_allclose(tau, [0, 0.5, 0, 0.49998], atol=1e-6)


MODAL = PARAMS.replace(chamber=dataclasses.replace(PARAMS.chamber, dynamics="modal", axial_mass_kg=0.02,
                                                   bending_mass_kg=0.4, axial_damping_ns_m=1.5,
                                                   bending_damping_ns_m=12.0))


@pytest.mark.parametrize("valve", [True, False])
def test_process_factor_with_modal_dynamics_linearizes_to_its_jacobian(valve):
    """The modal mass and damping couple the chambers' mechanics: the full (not block-diagonal) Jacobian
    through linearize()."""
    ctx = fac.Context.create(MODAL)
    x0, _, u = state_pair(0.4)
    x1 = system.step(x0, u, DT, MODAL) if valve else np.r_[x0[:3], system.step_length(x0[3:], x0[:3], x0[:3], DT,
                                                                                         MODAL)]
    f = fac.process_factor(ctx, 0, u if valve else None)
    np.testing.assert_allclose(f.unwhitenedError(values_for(x0, x1))[3:9], 0.0, atol=1e-9)
    h = gtsam.JacobianVector([np.empty((0, 0))] * 2)
    f.unwhitenedError(values_for(x0, x1), h)
    assert np.abs(h[0][6, 4]) > 1e-3 * np.abs(h[0][6, 3])  # chamber 1's l'' moves with chamber 2's l
    check_jacobian(f, values_for(x0, x1 + 1e-4 * RNG.normal(size=9) * keys.SI_PER_GRAPH, w=(0.3, -0.2)))
