"""estimation/process_kernels.py against the numpy reference (models/system.py, valve.py, chamber.py):
values and Jacobians to 1e-12 relative on every branch of the valve flow, the pressure floors and the
stiffness table, for whole steps and through the dynamics and mechanics factors."""

import dataclasses

import gtsam
import numpy as np
import pytest

from estimation.factors import custom as fac
from estimation.factors import keys
from estimation.factors import process_kernels as pk
from models import chamber, params, system, valve
from models.twin.bench import stiffness_kernel

BASE = params.default()
# Every chamber with its own radius, mass and damping: a chamber-index mix-up cannot pass.
UNEVEN = BASE.replace(chamber=dataclasses.replace(BASE.chamber, radius_m=(0.0043, 0.0045, 0.0048),
                                                  mass_kg=(0.2, 0.25, 0.31), damping_ns_m=(6.0, 8.0, 11.0)))
PATM, PS = BASE.gas.atmosphere_pa, BASE.gas.supply_pa
UMAX = BASE.valve.max_input_m2
L0 = BASE.geometry.l0_m
BREAKS = np.asarray(BASE.chamber.stiffness_strain)
DT = 1.0 / BASE.estimator.rate_hz
RTOL = 1e-12
# Entries that cancel to near zero carry the rounding of the terms they come from (numpy's vectorised pow
# differs from libm's by an ulp, and e.g. dp_next/du ~ p_r - p near the reservoir amplifies it): those are
# held to CANCEL of the entry's largest magnitude over the batch instead.
CANCEL = 1e-14
R_CRIT = valve.critical_ratio(BASE.gas.heat_capacity_ratio)
R_TOP = 1.0 - valve.LAMINAR_RATIO


def assert_close(actual, reference):
    """Entry by entry to RTOL, or to CANCEL of the largest magnitude of that entry over the batch (axis 0)."""
    actual, reference = np.asarray(actual), np.asarray(reference)
    assert actual.shape == reference.shape
    bound = RTOL * np.abs(reference) + CANCEL * np.abs(reference).max(axis=0, keepdims=True)
    bad = ~(np.abs(actual - reference) <= bound)
    assert not bad.any(), f"{bad.sum()} entries differ, first at {np.argwhere(bad)[0]}: " \
        f"{actual[bad][0]!r} vs {reference[bad][0]!r}"


def gas_tuple(prm=BASE):
    return tuple(pk.constants(prm).gas)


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
# An atmosphere under the 1 Pa floor of valve.py: only there do the pressure floors change the flow.
VACUUM = BASE.replace(gas=dataclasses.replace(BASE.gas, atmosphere_pa=0.5))
VACUUM_PA = np.array([-1.0, 0.0, 0.2, 0.5, 0.9, 1.0, 1.5, 3.0, 1e3])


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


def table_lengths():
    """Lengths (m, 3) at every break, inside every spline segment and beyond both ends of the table."""
    mid = 0.5 * (BREAKS[1:] + BREAKS[:-1])
    eps = np.concatenate([[BREAKS[0] - 0.03, BREAKS[0] - 1e-9], BREAKS, mid, [BREAKS[-1] + 1e-9, BREAKS[-1] + 0.05]])
    eps = np.column_stack([eps, np.roll(eps, 5), np.roll(eps, 11)])
    return L0 * (1.0 + eps)


# --- the pieces --------------------------------------------------------------------------------------


def test_psi_every_branch():
    tiny = 1e-12
    r = np.array([0.0, 0.1, R_CRIT - tiny, R_CRIT, R_CRIT + tiny, 0.7, 0.95, R_TOP - tiny, R_TOP, R_TOP + tiny,
                  1.0 - 3e-4, 1.0 - 1e-9, 1.0, 1.0 + 1e-12, 1.5])
    psi, dpsi = valve._psi_and_derivative(r, BASE.gas, valve.LAMINAR_RATIO)
    got = np.array([pk._psi(ri, gas_tuple()) for ri in r])
    assert_close(got[:, 0], psi)
    assert_close(got[:, 1], dpsi)


def test_mass_flow_every_branch():
    p = np.array([b[0] for b in BRANCHES])
    u = np.array([b[1] for b in BRANCHES]) * UMAX
    reference = valve.mass_flow_with_jacobian(u, p, BASE.gas)
    got = np.array([pk._mass_flow(ui, pi, gas_tuple()) for ui, pi in zip(u, p)])
    for j in range(3):
        assert_close(got[:, j], reference[j])


def test_mass_flow_pressure_floors():
    p = np.repeat(VACUUM_PA, 2)
    u = np.tile([0.5, -0.5], VACUUM_PA.size) * UMAX
    reference = valve.mass_flow_with_jacobian(u, p, VACUUM.gas)
    got = np.array([pk._mass_flow(ui, pi, gas_tuple(VACUUM)) for ui, pi in zip(u, p)])
    for j in range(3):
        assert_close(got[:, j], reference[j])


@pytest.mark.parametrize("prm", [BASE, UNEVEN], ids=["default", "uneven"])
def test_stiffness_every_segment(prm):
    eps = chamber.strain(table_lengths(), L0)
    s, s_d_eps = chamber.stiffness_with_derivative(eps, prm.chamber)
    c = pk.constants(prm)
    got = np.array([[stiffness_kernel(i, e[i], c.breaks, c.coefs) for i in range(3)] for e in eps])
    assert_close(got[..., 0], s)
    assert_close(got[..., 1], s_d_eps)


# --- whole steps -------------------------------------------------------------------------------------


def check_steps(x, u, prm, substeps=system.SUBSTEPS):
    """The kernel state by state against the vectorised reference over all of them."""
    c = pk.constants(prm)
    ref_x, ref_f, ref_g = system.step_with_jacobian(x, u, DT, prm, substeps=substeps)
    got = [pk.step_with_jacobian(xi, ui, DT, c, substeps) for xi, ui in zip(x, u)]
    assert_close(np.array([g[0] for g in got]), ref_x)
    assert_close(np.array([g[1] for g in got]), ref_f)
    assert_close(np.array([g[2] for g in got]), ref_g)
    assert_close(np.array([pk.step(xi, ui, DT, c, substeps) for xi, ui in zip(x, u)]), ref_x)


@pytest.mark.parametrize("prm", [BASE, UNEVEN], ids=["default", "uneven"])
def test_step_on_every_valve_branch(prm):
    check_steps(*branch_states(), prm)


def test_step_at_the_pressure_floors():
    n = VACUUM_PA.size
    rng = np.random.default_rng(6)
    p = np.column_stack([VACUUM_PA, np.roll(VACUUM_PA, 3), np.roll(VACUUM_PA, 6)])
    x = np.column_stack([p, L0 * (1.0 + rng.uniform(0.0, 0.1, (n, 3))), rng.normal(0.0, 0.05, (n, 3))])
    check_steps(x, rng.choice([-1e-3, 1e-3], (n, 3)) * UMAX, VACUUM)


@pytest.mark.parametrize("prm", [BASE, UNEVEN], ids=["default", "uneven"])
def test_step_across_the_stiffness_table(prm):
    l = table_lengths()
    n = len(l)
    rng = np.random.default_rng(8)
    x = np.column_stack([rng.uniform(1.2e5, 3.5e5, (n, 3)), l, rng.normal(0.0, 0.05, (n, 3))])
    check_steps(x, rng.uniform(-1.0, 1.0, (n, 3)) * UMAX, prm)


@pytest.mark.parametrize("substeps", [1, 2, 3])
def test_step_random_states(substeps):
    check_steps(*random_states(np.random.default_rng(substeps), 300), UNEVEN, substeps)


def check_length_steps(y, p0, p1, prm, substeps=system.SUBSTEPS):
    c = pk.constants(prm)
    reference = system.step_length_with_jacobian(y, p0, p1, DT, prm, substeps=substeps)
    got = [pk.step_length_with_jacobian(yi, a, b, DT, c, substeps) for yi, a, b in zip(y, p0, p1)]
    for j in range(4):
        assert_close(np.array([g[j] for g in got]), reference[j])
    assert_close(np.array([pk.step_length(yi, a, b, DT, c, substeps) for yi, a, b in zip(y, p0, p1)]), reference[0])


@pytest.mark.parametrize("substeps", [1, 2, 3])
def test_step_length_random_states(substeps):
    rng = np.random.default_rng(20 + substeps)
    x, _ = random_states(rng, 300)
    p1 = x[:, :3] + rng.normal(0.0, 2e4, (300, 3))
    check_length_steps(x[:, 3:], x[:, :3], p1, UNEVEN, substeps)


def test_step_length_across_the_stiffness_table():
    l = table_lengths()
    n = len(l)
    rng = np.random.default_rng(9)
    y = np.column_stack([l, rng.normal(0.0, 0.05, (n, 3))])
    p0 = rng.uniform(0.9e5, 3.5e5, (n, 3))
    check_length_steps(y, p0, p0 + rng.normal(0.0, 3e4, (n, 3)), BASE)


def test_wrong_sizes_raise():
    c = pk.constants(BASE)
    with pytest.raises(ValueError, match="x must have shape"):
        pk.step(np.zeros(6), np.zeros(3), DT, c)
    with pytest.raises(ValueError, match="p_end_pa must have shape"):
        pk.step_length_with_jacobian(np.zeros(6), np.zeros(3), np.zeros(4), DT, c)
    three, six, nine = np.ones(3), np.ones(6), np.ones(9)
    with pytest.raises(ValueError, match="dynamics_residual"):
        pk.dynamics_residual(three, nine, three, nine, np.ones(2), DT, 2, 1e3, 1e-3, 1e3, True, *c, np.empty(9),
                             np.empty((9, 3)), np.empty((9, 9)))
    with pytest.raises(ValueError, match="mechanics_residual"):
        pk.mechanics_residual(three, three, three, six, DT, 2, 1e3, 1e-3, 1e3, True, *c, np.empty(6),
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
    for x0, ui in zip(x, u):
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
               ctx.noise.disturbance_phi, *ctx.process, s1)
    values = gtsam.Values()
    values.insert(keys.S(0), s0)
    values.insert(keys.S(1), s1)
    if not valve_record:
        np.testing.assert_array_equal(s1[keys.SP], s0[keys.SP])  # pressures held
    process = fac.process_factor(ctx, 0, u if valve_record else None)
    np.testing.assert_allclose(process.unwhitenedError(values), 0.0, atol=1e-9)
