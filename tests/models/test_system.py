import dataclasses

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from models import chamber, params, system, valve
from tests.helpers import central_diff

P = params.default()
PATM, PS = P.gas.atmosphere_pa, P.gas.supply_pa
L0 = P.geometry.l0_m
UMAX = P.valve.max_input_m2
DT = 0.005
H_X = np.r_[[1.0] * 3, [1e-7] * 3, [1e-6] * 3]  # central-difference steps per state kind


def state(p, l, v):
    return np.concatenate([np.broadcast_to(p, 3), np.broadcast_to(l, 3), np.broadcast_to(v, 3)]).astype(float)


def assert_jacobian(analytic, numeric, rtol=1e-6):
    scale = np.abs(numeric).max(axis=-1, keepdims=True) + 1e-30  # per row
    assert np.all(np.abs(analytic - numeric) <= rtol * scale)


# States on every valve branch: (pressures, input) — per chamber a different branch.
CASES = {
    "fill choked / fill unchoked / closed": (np.array([1.5e5, 3.0e5, 2.0e5]), np.array([1.0, 0.6, 0.0])),
    "exhaust choked / exhaust unchoked / laminar": (np.array([3.0e5, 1.5e5, PS * (1 - 3e-4)]),
                                                    np.array([-1.0, -0.4, 0.8])),
    "laminar exhaust both sides / reverse": (np.array([PATM * (1 + 3e-4), PATM * (1 - 3e-4), PS * 1.1]),
                                             np.array([-0.9, -0.9, 0.5])),
}


@pytest.mark.parametrize("with_tube", [False, True])
@pytest.mark.parametrize("name", list(CASES))
def test_f_jacobians_match_central_differences(name, with_tube):
    p, u_fraction = CASES[name]
    x = state(p, [0.139, 0.15, 0.162], [0.05, -0.08, 0.0])
    u = u_fraction * UMAX
    xdot, a, b = system.f_with_jacobian(x, u, P, with_tube=with_tube)
    assert a.shape == (9, 9) and b.shape == (9, 3)
    assert_jacobian(a, central_diff(lambda xx: system.f(xx, u, P, with_tube=with_tube), x, H_X))
    closed = u == 0.0  # at u = 0 B is the right derivative: compare with a forward difference there
    hu = 1e-4 * UMAX
    numeric_b = central_diff(lambda uu: system.f(x, uu, P, with_tube=with_tube), u, np.full(3, hu))
    hu = 1e-8 * UMAX  # small: the tube's loss grows like |mdot|^(3/4) from zero flow
    forward = (system.f(x, u + hu * closed, P, with_tube=with_tube) - xdot) / hu
    numeric_b[:, closed] = forward[:, None]
    assert_jacobian(b, numeric_b, rtol=1e-5)


def test_f_is_eq_19_to_21_in_our_state_order():
    x = state([1.7e5, 2.4e5, 1.2e5], [0.141, 0.15, 0.145], [0.01, -0.02, 0.03])
    u = np.array([0.3, -0.7, 0.0]) * UMAX
    xdot = system.f(x, u, P)
    mdot = valve.mass_flow(u, x[:3], P.gas)
    assert np.allclose(xdot[:3], chamber.pressure_rate(x[:3], x[3:6], x[6:], mdot, P), rtol=1e-14)
    assert np.array_equal(xdot[3:6], x[6:])
    assert np.allclose(xdot[6:], chamber.length_acceleration(x[:3], x[3:6], x[6:], P), rtol=1e-14)


def test_tube_only_attenuates_the_flow():
    x = state([1.5e5, 3.5e5, 2.0e5], L0, 0.0)
    u = np.array([1.0, -1.0, 0.0]) * UMAX
    plain, tubed = system.f(x, u, P), system.f(x, u, P, with_tube=True)
    assert np.all(np.abs(tubed[:2]) < np.abs(plain[:2])) and np.all(np.abs(tubed[:2]) > 0.95 * np.abs(plain[:2]))
    assert tubed[2] == plain[2] and np.array_equal(tubed[3:], plain[3:])


def test_step_jacobians_match_central_differences():
    x = state([1.6e5, 3.2e5, PS * (1 - 2e-4)], [0.1405, 0.152, 0.165], [0.1, -0.05, 0.0])  # no l on a break
    u = np.array([0.8, -0.5, 1.0]) * UMAX
    x_next, f_mat, g_mat = system.step_with_jacobian(x, u, DT, P)
    assert np.allclose(x_next, system.step(x, u, DT, P), rtol=1e-15)
    assert_jacobian(f_mat, central_diff(lambda xx: system.step(xx, u, DT, P), x, H_X))
    assert_jacobian(g_mat, central_diff(lambda uu: system.step(x, uu, DT, P), u, np.full(3, 1e-4 * UMAX)), 1e-5)


def test_length_model_jacobians_match_central_differences():
    y = np.r_[0.139, 0.15, 0.17, 0.05, -0.1, 0.0]  # the last chamber beyond the stiffness table
    p0, p1 = np.array([1.6e5, 2.4e5, 3.8e5]), np.array([1.9e5, 2.2e5, 4.0e5])
    hy, hp = H_X[3:], np.ones(3)
    ydot, a, b = system.f_length_with_jacobian(y, p0, P)
    assert np.allclose(ydot, system.f(np.r_[p0, y], np.zeros(3), P)[3:], rtol=1e-14)
    assert_jacobian(a, central_diff(lambda yy: system.f_length(yy, p0, P), y, hy))
    assert_jacobian(b, central_diff(lambda pp: system.f_length(y, pp, P), p0, hp))
    y_next, f_mat, g0, g1 = system.step_length_with_jacobian(y, p0, p1, DT, P)
    assert_jacobian(f_mat, central_diff(lambda yy: system.step_length(yy, p0, p1, DT, P), y, hy))
    assert_jacobian(g0, central_diff(lambda pp: system.step_length(y, pp, p1, DT, P), p0, hp))
    assert_jacobian(g1, central_diff(lambda pp: system.step_length(y, p0, pp, DT, P), p1, hp))


def test_vectorised_equals_elementwise_and_broadcasts():
    rng = np.random.default_rng(7)
    x = np.column_stack([rng.uniform(1.1e5, 3.8e5, (5, 3)), rng.uniform(0.139, 0.16, (5, 3)),
                         rng.uniform(-0.1, 0.1, (5, 3))])
    u = rng.uniform(-UMAX, UMAX, (5, 3))
    batch = system.step_with_jacobian(x, u, DT, P)
    for k in range(5):
        for b, s in zip(batch, system.step_with_jacobian(x[k], u[k], DT, P), strict=True):
            assert np.allclose(b[k], s, rtol=1e-13, atol=0)
    shared = system.f_with_jacobian(x, u[0], P)  # one input for every state
    assert shared[2].shape == (5, 9, 3)
    assert np.allclose(shared[0][3], system.f(x[3], u[0], P), rtol=1e-14)


def test_closed_valve_conserves_p_l_alpha_under_motion():
    # u = 0: p' = -alpha p l'/l, so p l^alpha is an invariant of the exact flow.
    x = state([1.8e5, 2.5e5, 1.3e5], [0.141, 0.152, 0.139], [0.15, -0.1, 0.05])
    invariant = lambda xx: xx[:3] * xx[3:6] ** P.chamber.alpha  # noqa: E731
    start = invariant(x)
    lengths = []
    for _ in range(100):
        x = system.step(x, np.zeros(3), DT, P)
        lengths.append(x[3:6])
    assert np.ptp(lengths, axis=0).min() > 1e-3  # it did move
    assert np.allclose(invariant(x), start, rtol=1e-7)  # measured 1.4e-8 (RK4 error); Eq. 20 as printed: O(1)
    # With alpha = 1 (isothermal) the mass p V / (R T) is conserved.
    iso = P.replace(chamber=dataclasses.replace(P.chamber, alpha=1.0))
    x = state([1.8e5, 2.5e5, 1.3e5], [0.141, 0.152, 0.139], [0.15, -0.1, 0.05])
    mass = lambda xx: xx[:3] * chamber.volume(xx[3:6], iso.chamber)  # noqa: E731
    m0 = mass(x)
    for _ in range(100):
        x = system.step(x, np.zeros(3), DT, iso)
    assert np.allclose(mass(x), m0, rtol=1e-7)


def test_static_equilibrium_is_a_fixed_point():
    p = np.array([1.8e5, 2.5e5, 3.9e5])
    x = np.r_[p, chamber.static_length(p, P), np.zeros(3)]
    xdot = system.f(x, np.zeros(3), P)
    assert np.all(xdot[:6] == 0.0) and np.allclose(xdot[6:], 0.0, atol=1e-9)
    assert np.allclose(system.step(x, np.zeros(3), DT, P), x, rtol=1e-13, atol=1e-12)


def held_input_rate(_t, y, u, params_):
    """dx/dt (Eq. 21) with the input held: the right-hand side solve_ivp integrates."""
    return system.f(y, u, params_)


def reference_trajectory(x0, inputs, dt, params_):
    """solve_ivp (DOP853, rtol 1e-10) over each zero-order-hold interval."""
    out, x = [x0], x0
    atol = np.r_[[1e-4] * 3, [1e-12] * 3, [1e-11] * 3]
    for u in inputs:
        sol = solve_ivp(held_input_rate, (0.0, dt), x, args=(u, params_), method="DOP853", rtol=1e-10, atol=atol)
        x = sol.y[:, -1]
        out.append(x)
    return np.array(out)


def discrete_trajectory(x0, inputs, dt, params_):
    out, x = [x0], x0
    for u in inputs:
        x = system.step(x, u, dt, params_)
        out.append(x)
    return np.array(out)


def test_open_valve_near_equilibrium_is_stable_at_the_grid_step():
    # The stiffest mode: full opening near equal pressures (laminar blend), at mechanical rest. The
    # pressure gap decays ~100x in 20 ms (then the gas follows the slow mechanics) and the steps agree
    # with the fine reference (measured: within 0.6 Pa of a 200 Pa gap).
    p_res = np.array([PS, PATM, PATM])
    x = np.r_[p_res * (1 + np.array([-5e-4, 5e-4, -5e-4])), chamber.static_length(p_res, P), np.zeros(3)]
    inputs = np.tile(np.array([1.0, -1.0, -1.0]) * UMAX, (10, 1))
    discrete, ref = discrete_trajectory(x, inputs, DT, P), reference_trajectory(x, inputs, DT, P)
    gap = np.abs(discrete[:, :3] - p_res)
    assert np.all(gap[4] < 0.01 * gap[0]) and np.all(gap[1:] < 0.3 * gap[0])
    assert np.all(np.abs(discrete[:, :3] - ref[:, :3]) < 0.01 * gap[0])


@pytest.mark.parametrize("scenario", ["valve step", "sine"])
def test_step_matches_a_fine_reference_at_5_ms(scenario):
    # Measured (0.6 s, 2 substeps): max errors 0.23 Pa, 36 nm, 2.3 um/s (valve step);
    # 0.045 Pa, 35 nm, 1.8 um/s (sine). Tolerances ~5-10x that.
    t = np.arange(120) * DT
    if scenario == "valve step":
        inputs = np.where(t[:, None] < 0.3, 1.0, -1.0) * UMAX * np.array([1.0, 0.5, 0.2])
    else:
        inputs = UMAX * np.sin(2 * np.pi * t[:, None] / 0.6 + np.array([0.0, 2.1, 4.2]))
    x0 = state(PATM, L0, 0.0)
    ref = reference_trajectory(x0, inputs, DT, P)
    err = np.abs(discrete_trajectory(x0, inputs, DT, P) - ref)
    assert np.ptp(ref[:, 0]) > 1e5 and np.ptp(ref[:, 3]) > 0.01  # a large excursion was tested
    assert err[:, :3].max() < 2.0 and err[:, 3:6].max() < 2e-7 and err[:, 6:].max() < 2e-5


def step_metrics(t, y, y_start, y_end):
    """(overshoot fraction, 10-90 % rise time, 5 % settling time) of a step from y_start to y_end."""
    yn = (y - y_start) / (y_end - y_start)
    rise = t[np.argmax(yn >= 0.9)] - t[np.argmax(yn >= 0.1)]
    outside = np.nonzero(np.abs(yn - 1.0) > 0.05)[0]
    return yn.max() - 1.0, rise, t[outside.max() + 1]


def test_full_open_valve_step_response():
    # Measured: pressure rise (10-90 %) 0.19 s, settles (5 %) 0.24 s; length overshoot 0.7 %, settles 0.25 s.
    x = state(PATM, L0, 0.0)
    xs = [x]
    for _ in range(300):
        x = system.step(x, np.full(3, UMAX), DT, P)
        xs.append(x)
    xs, t = np.array(xs), np.arange(301) * DT
    l_end = chamber.static_length(np.full(3, PS), P)
    assert np.allclose(xs[-1, :3], PS, rtol=1e-9) and np.allclose(xs[-1, 3:6], l_end, rtol=1e-6)
    p_over, p_rise, p_settle = step_metrics(t, xs[:, 0], PATM, PS)
    assert p_over < 1e-3 and 0.1 < p_rise < 0.3 and p_settle < 0.4
    l_over, _, l_settle = step_metrics(t, xs[:, 3], L0, l_end[0])
    assert 0.0 < l_over < 0.03 and l_settle < 1.0


def test_pressure_step_response_of_the_length():
    # 1.8e5 -> 2.5e5 Pa (Table 3's 0.144 -> 0.151 m). Measured: overshoot 34 % (2.5 mm), 5 % settling 0.165 s.
    l_a, l_b = (chamber.static_length(np.full(3, p), P) for p in (1.8e5, 2.5e5))
    y, p = np.r_[l_a, np.zeros(3)], np.full(3, 2.5e5)
    ys = [y]
    for _ in range(200):
        y = system.step_length(y, p, p, DT, P)
        ys.append(y)
    ys, t = np.array(ys), np.arange(201) * DT
    over, rise, settle = step_metrics(t, ys[:, 0], l_a[0], l_b[0])
    assert 0.2 < over < 0.5 and rise < 0.1 and 0.1 < settle < 1.0
    assert np.allclose(ys[-1, :3], l_b, atol=1e-5)


def ramped_length_rate(s, y, p0, p1):
    """The length dynamics with the pressure linear from p0 to p1 over one step (s in [0, DT])."""
    return system.f_length(y, p0 + (p1 - p0) * s / DT, P)


def test_step_length_matches_a_fine_reference_with_ramped_pressure():
    # The pressure is linear in time over each step (first-order hold between the grid's pressures).
    t = np.arange(61) * DT
    pressures = 1.8e5 + 0.7e5 * np.sin(2 * np.pi * t[:, None] / 0.3 + np.array([0.0, 1.0, 2.0]))
    y = ref = np.r_[chamber.static_length(pressures[0], P), np.zeros(3)]
    worst = 0.0
    for k in range(60):
        p0, p1 = pressures[k], pressures[k + 1]
        ref = solve_ivp(ramped_length_rate, (0.0, DT), ref, args=(p0, p1), method="DOP853", rtol=1e-10,
                        atol=1e-13).y[:, -1]
        y = system.step_length(y, p0, p1, DT, P)
        worst = max(worst, np.abs(y - ref)[:3].max() / 1e-6, np.abs(y - ref)[3:].max() / 1e-4)
    assert worst < 1.0  # measured: 0.22 um and 21 um/s (speeds up to 0.2 m/s)


MODAL = P.replace(chamber=dataclasses.replace(P.chamber, dynamics="modal", axial_mass_kg=0.02, bending_mass_kg=0.4,
                                              axial_damping_ns_m=1.5, bending_damping_ns_m=12.0))


def test_modal_step_jacobians_match_central_differences():
    x = state([1.6e5, 3.2e5, PS * (1 - 2e-4)], [0.1405, 0.152, 0.165], [0.1, -0.05, 0.0])
    u = np.array([0.8, -0.5, 1.0]) * UMAX
    x_next, f_mat, g_mat = system.step_with_jacobian(x, u, DT, MODAL)
    assert np.abs(f_mat[6, 4]) > 1e-3 * np.abs(f_mat[6, 3])  # coupled: chamber 1's rate moves with l_2
    assert_jacobian(f_mat, central_diff(lambda xx: system.step(xx, u, DT, MODAL), x, H_X))
    assert_jacobian(g_mat, central_diff(lambda uu: system.step(x, uu, DT, MODAL), u, np.full(3, 1e-4 * UMAX)), 1e-5)
    y, p0, p1 = x[3:], np.array([1.6e5, 2.4e5, 3.8e5]), np.array([1.9e5, 2.2e5, 4.0e5])
    _, f6, g0, g1 = system.step_length_with_jacobian(y, p0, p1, DT, MODAL)
    assert_jacobian(f6, central_diff(lambda yy: system.step_length(yy, p0, p1, DT, MODAL), y, H_X[3:]))
    assert_jacobian(g0, central_diff(lambda pp: system.step_length(y, pp, p1, DT, MODAL), p0, np.ones(3)))
    assert_jacobian(g1, central_diff(lambda pp: system.step_length(y, p0, pp, DT, MODAL), p1, np.ones(3)))


def test_modal_step_with_equal_modes_is_the_lumped_step():
    equal = P.replace(chamber=dataclasses.replace(P.chamber, dynamics="modal", axial_mass_kg=0.3, bending_mass_kg=0.3,
                                                  axial_damping_ns_m=6.0, bending_damping_ns_m=6.0))
    lumped = P.replace(chamber=dataclasses.replace(P.chamber, mass_kg=(0.3, 0.3, 0.3), damping_ns_m=(6.0, 6.0, 6.0)))
    x = state([1.6e5, 3.2e5, 2.2e5], [0.1405, 0.152, 0.165], [0.1, -0.05, 0.0])
    u = np.array([0.8, -0.5, 0.2]) * UMAX
    for a, b in zip(system.step_with_jacobian(x, u, DT, equal), system.step_with_jacobian(x, u, DT, lumped),
                    strict=True):
        assert np.allclose(a, b, rtol=1e-12, atol=1e-12 * np.abs(b).max())
