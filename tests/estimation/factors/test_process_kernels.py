"""estimation/factors/process_kernels.py: the graph-unit residuals of the process factor around models/system.py's
step kernels (the physics itself is tested in tests/models/test_system.py against solve_ivp and finite
differences): the scaling to graph units, the held disturbance, the Jacobians against central differences
in graph units, and the factors and predict built on them."""

import dataclasses

import gtsam
import numpy as np
import pytest

from estimation.factors import custom as fac
from estimation.factors import keys
from estimation.factors import process_kernels as pk
from models import kernel_params, params, system
from tests.helpers import central_diff

BASE = params.default()
# Every chamber with its own radius, mass and damping: a chamber-index mix-up cannot pass.
UNEVEN = BASE.replace(chamber=dataclasses.replace(BASE.chamber, radius_m=(0.0043, 0.0045, 0.0048),
                                                  mass_kg=(0.2, 0.25, 0.31), damping_ns_m=(6.0, 8.0, 11.0)))
PATM, PS = BASE.gas.atmosphere_pa, BASE.gas.supply_pa
UMAX = BASE.valve.max_input_m2
L0 = BASE.geometry.l0_m
DT = 1.0 / BASE.estimator.rate_hz
RTOL = 1e-12
# Entries that cancel to near zero carry the rounding of the terms they come from (numpy's vectorised pow
# differs from libm's by an ulp, and e.g. dp_next/du ~ p_r - p near the reservoir amplifies it): those are
# held to CANCEL of the entry's largest magnitude over the batch instead.
CANCEL = 1e-14


def assert_close(actual, reference):
    """Entry by entry to RTOL, or to CANCEL of the largest magnitude of that entry over the batch (axis 0)."""
    actual, reference = np.asarray(actual), np.asarray(reference)
    assert actual.shape == reference.shape
    bound = RTOL * np.abs(reference) + CANCEL * np.abs(reference).max(axis=0, keepdims=True)
    bad = ~(np.abs(actual - reference) <= bound)
    assert not bad.any(), f"{bad.sum()} entries differ, first at {np.argwhere(bad)[0]}: " \
        f"{actual[bad][0]!r} vs {reference[bad][0]!r}"


# Per chamber (pressure [Pa], u / UMAX): every branch of the valve flow and the pressure floor.
BRANCHES = [
    (1.5e5, 1.0), (3.0e5, 0.6), (PS * (1 - 5e-4), 0.8),  # fill: choked, unchoked, laminar
    (PS * (1 + 5e-4), 0.7), (PS * 1.3, 0.5), (PS * 2.5, 0.3),  # above supply: laminar, unchoked, choked reverse
    (3.0e5, -1.0), (1.5e5, -0.4), (PATM * (1 + 5e-4), -0.9),  # exhaust: choked, unchoked, laminar
    (PATM * (1 - 5e-4), -0.9), (0.8e5, -0.5), (0.4e5, -0.2),  # below atmosphere: laminar, unchoked, choked
    (PS, 0.5), (PATM, -0.5),  # exactly at the reservoir
    (2.0e5, 0.0), (PS * 1.2, 0.0), (0.9e5, 0.0),  # closed
    (0.5, 1e-4), (-50.0, -1e-4), (0.0, 1e-4),  # non-physical pressures
]
def branch_states():
    """(x (n, 9), u (n, 3)): the BRANCHES spread over the three chambers, strains inside the table."""
    rng = np.random.default_rng(5)
    n = len(BRANCHES)
    p = np.array([b[0] for b in BRANCHES])
    u = np.array([b[1] for b in BRANCHES]) * UMAX
    order = [np.arange(n), np.roll(np.arange(n), 7), np.roll(np.arange(n), 13)]
    l = L0 * (1.0 + rng.uniform(0.0, 0.1, (n, 3)))
    v = rng.normal(0.0, 0.05, (n, 3))
    return np.column_stack([p[order].T, l, v]), u[order].T


def random_states(rng, n):
    """(x (n, 9), u (n, 3)): pressures from below the atmosphere to above the supply, strains below, inside
    and above the stiffness table, inputs of both signs and some zero."""
    p = rng.uniform(0.3e5, 6e5, (n, 3))
    l = L0 * (1.0 + rng.uniform(-0.06, 0.2, (n, 3)))
    v = rng.normal(0.0, 0.1, (n, 3))
    u = rng.uniform(-1.0, 1.0, (n, 3)) * UMAX
    u[rng.random((n, 3)) < 0.15] = 0.0
    return np.column_stack([p, l, v]), u


# --- the residuals in graph units ---------------------------------------------------------------------


def graph_state(rng, x_si):
    """(p (3,) [kPa], x (9,) = (l, l', w) in graph units) of an SI state x_si (9,) with a random w."""
    s = keys.from_si(x_si, rng.normal(0.0, 0.5, 3))
    return s[keys.SP].copy(), s[keys.SX].copy()


def dynamics(p0, x0, p1, x1, u, jac=True, prm=UNEVEN):
    r, h_p0, h_x0 = np.empty(9), np.empty((9, 3)), np.empty((9, 9))
    pk.dynamics_residual(p0, x0, p1, x1, u, DT, system.SUBSTEPS, keys.PA_PER_UNIT, keys.M_PER_UNIT,
                         keys.W_TO_LENGTH_RATE, jac, kernel_params.from_params(prm), r, h_p0, h_x0)
    return r, h_p0, h_x0


def mechanics(p0, p1, x0, x1, jac=True, prm=UNEVEN):
    r, h_p0, h_p1, h_x0 = np.empty(6), np.empty((6, 3)), np.empty((6, 3)), np.empty((6, 9))
    pk.mechanics_residual(p0, p1, x0, x1, DT, system.SUBSTEPS, keys.PA_PER_UNIT, keys.M_PER_UNIT,
                          keys.W_TO_LENGTH_RATE, jac, kernel_params.from_params(prm), r, h_p0, h_p1, h_x0)
    return r, h_p0, h_p1, h_x0


# Central-difference steps in graph units: p [kPa], l [mm], l' [mm/s], w.
H_P, H_X = np.full(3, 1e-3), np.r_[np.full(3, 1e-4), np.full(3, 1e-3), np.full(3, 1e-2)]


def test_dynamics_residual_is_the_scaled_si_step_minus_the_held_disturbance():
    rng = np.random.default_rng(21)
    x, u = random_states(rng, 30)
    for x_si, ui in zip(x, u, strict=True):
        p0, x0 = graph_state(rng, x_si)
        p1, x1 = p0 + rng.normal(0.0, 1.0, 3), x0 + rng.normal(0.0, 0.1, 9)
        r, _, _ = dynamics(p0, x0, p1, x1, ui)
        x_next = system.step(x_si, ui, DT, UNEVEN)
        w = x0[6:] * keys.W_TO_LENGTH_RATE  # [mm/s^2]
        expected = np.r_[p1 - x_next[:3] / keys.PA_PER_UNIT,
                         x1[:3] - x_next[3:6] / keys.M_PER_UNIT - 0.5 * DT**2 * w,
                         x1[3:6] - x_next[6:] / keys.M_PER_UNIT - DT * w]
        np.testing.assert_allclose(r, expected, rtol=1e-12, atol=1e-9)
        assert np.array_equal(dynamics(p0, x0, p1, x1, ui, jac=False)[0], r)


def test_dynamics_residual_jacobians_match_central_differences():
    rng = np.random.default_rng(22)
    x, u = branch_states()
    # Off the kinks a central difference straddles: the 1 Pa floor, and p = p_r where mdot changes sign and
    # the heat coefficient of Eq. 20 switches (alpha_in / alpha_out).
    p = x[:, :3]
    physical = ((p > 10.0) & (p != PS) & (p != PATM)).all(axis=1)
    for x_si, ui in zip(x[physical], u[physical], strict=True):
        p0, x0 = graph_state(rng, x_si)
        assert_dynamics_jacobians(p0, x0, p0 + 0.5, x0 + 0.05, ui)


def assert_dynamics_jacobians(p0, x0, p1, x1, ui):
    """The dynamics residual's Jacobians wrt p0 and x0 against central differences."""
    _, h_p0, h_x0 = dynamics(p0, x0, p1, x1, ui)
    fd_p = central_diff(lambda q: dynamics(q, x0, p1, x1, ui, False)[0], p0, H_P)
    fd_x = central_diff(lambda q: dynamics(p0, q, p1, x1, ui, False)[0], x0, H_X)
    np.testing.assert_allclose(h_p0, fd_p, rtol=1e-5, atol=1e-6 * np.abs(fd_p).max())
    np.testing.assert_allclose(h_x0, fd_x, rtol=1e-5, atol=1e-6 * np.abs(fd_x).max())


def test_mechanics_residual_and_jacobians_in_graph_units():
    rng = np.random.default_rng(23)
    x, _ = random_states(rng, 20)
    for x_si in x:
        p0, x0 = graph_state(rng, x_si)
        p1, x1 = p0 + rng.normal(0.0, 20.0, 3), x0 + rng.normal(0.0, 0.1, 9)
        r, h_p0, h_p1, h_x0 = mechanics(p0, p1, x0, x1)
        y = system.step_length(x_si[3:], p0 * keys.PA_PER_UNIT, p1 * keys.PA_PER_UNIT, DT, UNEVEN)
        w = x0[6:] * keys.W_TO_LENGTH_RATE
        expected = np.r_[x1[:3] - y[:3] / keys.M_PER_UNIT - 0.5 * DT**2 * w, x1[3:6] - y[3:] / keys.M_PER_UNIT - DT * w]
        np.testing.assert_allclose(r, expected, rtol=1e-12, atol=1e-9)
        assert_mechanics_jacobians(p0, p1, x0, x1, (h_p0, h_p1, h_x0))


def assert_mechanics_jacobians(p0, p1, x0, x1, jacobians):
    """The mechanics residual's Jacobians (wrt p0, p1, x0) against central differences."""
    for got, fd in zip(jacobians, (central_diff(lambda q: mechanics(q, p1, x0, x1, False)[0], p0, H_P),
                                   central_diff(lambda q: mechanics(p0, q, x0, x1, False)[0], p1, H_P),
                                   central_diff(lambda q: mechanics(p0, p1, q, x1, False)[0], x0, H_X)), strict=True):
        np.testing.assert_allclose(got, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_wrong_sizes_raise():
    c = kernel_params.from_params(BASE)
    three, six, nine = np.ones(3), np.ones(6), np.ones(9)
    with pytest.raises(ValueError, match="dynamics_residual"):
        pk.dynamics_residual(three, nine, three, nine, np.ones(2), DT, 2, 1e3, 1e-3, 1e3, True, c, np.empty(9),
                             np.empty((9, 3)), np.empty((9, 9)))
    with pytest.raises(ValueError, match="mechanics_residual"):
        pk.mechanics_residual(three, three, three, six, DT, 2, 1e3, 1e-3, 1e3, True, c, np.empty(6),
                              np.empty((6, 3)), np.empty((6, 3)), np.empty((6, 9)))


# --- through the factors -----------------------------------------------------------------------------


def values_for(x0, x1):
    v = gtsam.Values()
    for k, x in ((0, x0), (1, x1)):
        v.insert(keys.S(k), keys.from_si(x))
    return v


def factor_error(factor, values):
    """(unwhitened error, [H_i]) and the error of the H-less path."""
    h = gtsam.JacobianVector([np.empty((0, 0))] * len(factor.keys()))
    e = factor.unwhitenedError(values, h)
    return e, list(h), factor.unwhitenedError(values)


def test_process_factor_with_valve_input_is_the_scaled_step():
    ctx = fac.Context.create(UNEVEN)
    x, u = branch_states()
    rng = np.random.default_rng(12)
    scale_in, scale_out = keys.SI_PER_GRAPH, 1.0 / keys.SI_PER_GRAPH
    for x0, ui in zip(x, u, strict=True):
        x1 = x0 * (1.0 + 1e-3 * rng.normal(size=9))
        e, h, e_plain = factor_error(fac.process_factor(ctx, 0, ui), values_for(x0, x1))
        e, e_plain = e[:9], e_plain[:9]
        x_next, f_d_x, _ = system.step_with_jacobian(x0, ui, ctx.dt_s, UNEVEN)
        x1_graph = keys.from_si(x1)[:9]
        assert_close(e, x1_graph - x_next * scale_out)
        assert np.array_equal(e_plain, e)
        jac = -(scale_out[:, None] * f_d_x * scale_in[None, :])
        assert_close(h[0][:9, :9], jac)
        assert np.array_equal(h[1][:9, :9], np.eye(9)) and not h[1][:9, 9:].any()


def test_process_factor_without_valve_record_is_the_scaled_step():
    ctx = fac.Context.create(UNEVEN)
    x, _ = random_states(np.random.default_rng(13), 40)
    rng = np.random.default_rng(14)
    for x0 in x:
        x1 = x0 * (1.0 + 1e-3 * rng.normal(size=9))
        e, h, e_plain = factor_error(fac.process_factor(ctx, 0, None), values_for(x0, x1))
        e, e_plain = e[3:9], e_plain[3:9]
        y, y_d_y, y_d_p0, y_d_p1 = system.step_length_with_jacobian(x0[3:], x0[:3], x1[:3], ctx.dt_s, UNEVEN)
        assert_close(e, x1[3:] / keys.M_PER_UNIT - y / keys.M_PER_UNIT)
        assert np.array_equal(e_plain, e)
        p_scale = keys.PA_PER_UNIT / keys.M_PER_UNIT
        assert_close(h[0][3:9, :3], -y_d_p0 * p_scale)
        assert_close(h[1][3:9, :3], -y_d_p1 * p_scale)
        assert_close(h[0][3:9, 3:9], -y_d_y)
        assert np.array_equal(h[1][3:9, 3:9], np.eye(6)) and not h[1][3:9, 9:].any()


@pytest.mark.parametrize("valve_record", [True, False])
def test_predict_is_the_zero_residual_state_of_the_process_factors(valve_record):
    ctx = fac.Context.create(BASE)
    x0 = np.r_[1.9e5, 1.6e5, 2.2e5, 0.151, 0.148, 0.153, 0.004, -0.006, 0.002]
    s0 = keys.from_si(x0, np.array([0.3, -0.2, 0.1]), np.array([1e-3, -2e-3, 5e-4]))
    u = np.array([2e-8, -1e-8, 0.5e-8])
    s1 = np.empty(keys.DIM)
    pk.predict(s0, u, valve_record, DT, system.SUBSTEPS, keys.PA_PER_UNIT, keys.M_PER_UNIT, keys.W_TO_LENGTH_RATE,
               ctx.noise.disturbance_phi, ctx.process, s1)
    values = gtsam.Values()
    values.insert(keys.S(0), s0)
    values.insert(keys.S(1), s1)
    if not valve_record:
        np.testing.assert_array_equal(s1[keys.SP], s0[keys.SP])  # pressures held
    process = fac.process_factor(ctx, 0, u if valve_record else None)
    np.testing.assert_allclose(process.unwhitenedError(values), 0.0, atol=1e-9)


MODAL = UNEVEN.replace(chamber=dataclasses.replace(UNEVEN.chamber, dynamics="modal", axial_mass_kg=0.02,
                                                   bending_mass_kg=0.4, axial_damping_ns_m=1.5,
                                                   bending_damping_ns_m=12.0))


def assert_modal_jacobians(p0, x0, p1, x1, ui):
    _, h_p0, h_x0 = dynamics(p0, x0, p1, x1, ui, prm=MODAL)
    fd_p = central_diff(lambda q: dynamics(q, x0, p1, x1, ui, False, MODAL)[0], p0, H_P)
    fd_x = central_diff(lambda q: dynamics(p0, q, p1, x1, ui, False, MODAL)[0], x0, H_X)
    np.testing.assert_allclose(h_p0, fd_p, rtol=1e-5, atol=1e-6 * np.abs(fd_p).max())
    np.testing.assert_allclose(h_x0, fd_x, rtol=1e-5, atol=1e-6 * np.abs(fd_x).max())
    got = mechanics(p0, p1, x0, x1, prm=MODAL)[1:]
    fds = (central_diff(lambda q: mechanics(q, p1, x0, x1, False, MODAL)[0], p0, H_P),
           central_diff(lambda q: mechanics(p0, q, x0, x1, False, MODAL)[0], p1, H_P),
           central_diff(lambda q: mechanics(p0, p1, q, x1, False, MODAL)[0], x0, H_X))
    for g, fd in zip(got, fds, strict=True):
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * np.abs(fd).max())


def test_residual_jacobians_with_modal_dynamics_match_central_differences():
    rng = np.random.default_rng(24)
    x, u = random_states(rng, 12)
    for x_si, ui in zip(x, u, strict=True):
        p0, x0 = graph_state(rng, x_si)
        assert_modal_jacobians(p0, x0, p0 + 0.5, x0 + 0.05, ui)
