import dataclasses
import math

import numpy as np
import pytest
from scipy.interpolate import PchipInterpolator

from models import chamber, kernel_params, params

P = params.default()
CH, L0 = P.chamber, P.geometry.l0_m
PATM = P.gas.atmosphere_pa
EPS_TABLE = np.asarray(CH.stiffness_strain)
S_TABLE = np.asarray(CH.stiffness_pa)  # (3, n)
AREA = math.pi * np.asarray(CH.radius_m) ** 2
RT = P.gas.gas_constant_j_kg_k * P.gas.temperature_k


def three(value):
    return np.full(3, float(value))


def test_strain_and_volume_closed_form():
    assert chamber.strain(0.147, 0.140) == pytest.approx(0.05, rel=1e-13)
    l = np.array([0.14, 0.15, 0.16])
    assert np.allclose(chamber.volume(l, CH), math.pi * 0.0045**2 * l, rtol=1e-15, atol=0)


def test_stiffness_interpolates_the_table_and_matches_scipy_pchip():
    for j, e in enumerate(EPS_TABLE):
        assert np.allclose(chamber.stiffness(three(e), CH), S_TABLE[:, j], rtol=1e-13, atol=1e-9)
    eps = np.linspace(EPS_TABLE[0], EPS_TABLE[-1], 997)
    reference = PchipInterpolator(EPS_TABLE, S_TABLE, axis=1)(eps).T
    assert np.allclose(chamber.stiffness(np.repeat(eps[:, None], 3, 1), CH), reference, rtol=1e-12, atol=1e-8)


def test_stiffness_is_monotone_and_extrapolates_linearly_with_the_end_slopes():
    eps = np.linspace(-0.1, 0.3, 4001)
    s, s_D_eps = chamber.stiffness_with_derivative(np.repeat(eps[:, None], 3, 1), CH)
    assert np.all(np.diff(s, axis=0) > 0) and np.all(s_D_eps > 0)
    slope = PchipInterpolator(EPS_TABLE, S_TABLE, axis=1).derivative()
    for end, j, d in ((EPS_TABLE[-1], -1, 0.05), (EPS_TABLE[0], 0, -0.03)):
        expected = S_TABLE[:, j] + slope(end) * d
        assert np.allclose(chamber.stiffness(three(end + d), CH), expected, rtol=1e-12)
        assert np.allclose(chamber.stiffness_with_derivative(three(end + d), CH)[1], slope(end), rtol=1e-12)


# Every piece: the two linear continuations and the midpoint of every spline segment.
PIECE_POINTS = np.concatenate([[EPS_TABLE[0] - 0.01], 0.5 * (EPS_TABLE[1:] + EPS_TABLE[:-1]), [EPS_TABLE[-1] + 0.02]])


@pytest.mark.parametrize("e", PIECE_POINTS)
def test_stiffness_derivative_matches_central_differences_on_every_piece(e):
    h = 1e-7
    _, s_D_eps = chamber.stiffness_with_derivative(three(e), CH)
    numeric = (chamber.stiffness(three(e + h), CH) - chamber.stiffness(three(e - h), CH)) / (2 * h)
    assert np.allclose(s_D_eps, numeric, rtol=1e-7)


@pytest.mark.parametrize("e", EPS_TABLE)
def test_stiffness_is_c1_at_every_break(e):
    h = 1e-10
    (s_lo, d_lo), (s_hi, d_hi) = (chamber.stiffness_with_derivative(three(e + k), CH) for k in (-h, h))
    assert np.allclose(s_lo, s_hi, rtol=1e-8, atol=1e-3)
    assert np.allclose(d_lo, d_hi, rtol=1e-6)


def test_table_arrays_evaluate_the_same_curve_by_the_documented_recipe():
    breaks, coefs = chamber.stiffness_table_arrays(CH)
    n = EPS_TABLE.size
    assert breaks.shape == (n,) and coefs.shape == (3, n + 1, 4)
    assert not breaks.flags.writeable and not coefs.flags.writeable
    for e in np.linspace(-0.05, 0.2, 53):
        j = int(np.searchsorted(breaks, e, side="right"))
        t = e - breaks[max(j - 1, 0)]
        recipe = [sum(coefs[i, j, k] * t**k for k in range(4)) for i in range(3)]
        assert np.allclose(chamber.stiffness(three(e), CH), recipe, rtol=1e-13, atol=1e-9)


def test_table_is_cached_per_chamber_and_follows_a_new_table():
    assert chamber.stiffness_table_arrays(CH)[1] is chamber.stiffness_table_arrays(CH)[1]
    stiffer = dataclasses.replace(CH, stiffness_pa=tuple(tuple(2 * v for v in row) for row in CH.stiffness_pa))
    assert np.allclose(chamber.stiffness(three(0.05), stiffer), 2 * chamber.stiffness(three(0.05), CH), rtol=1e-13)


def test_strain_from_stiffness_inverts_to_rounding_on_and_off_the_table():
    eps = np.repeat(np.linspace(-0.06, 0.25, 3001)[:, None], 3, 1)
    eps = np.concatenate([eps, np.repeat(EPS_TABLE[:, None], 3, 1)])  # the breaks themselves
    s = chamber.stiffness(eps, CH)
    back = chamber.strain_from_stiffness(s, CH)
    assert np.allclose(back, eps, rtol=0, atol=1e-14)
    big = np.abs(s) > 100.0
    assert np.all(np.abs(chamber.stiffness(back, CH) - s)[big] <= 1e-12 * np.abs(s)[big])


def test_strain_from_stiffness_kernel_gives_the_slope_at_its_strain_and_nan_for_nan():
    kp = kernel_params.record(chamber=CH)[0]
    for i in range(3):
        for s_pa in (-9e4, 0.0, 3.3e4, 1.2e5, 4e5):
            eps, slope = chamber.strain_from_stiffness_kernel(i, s_pa, kp)
            want = chamber.stiffness_with_derivative(three(eps), CH)
            assert want[0][i] == pytest.approx(s_pa, rel=1e-12, abs=1e-9)
            assert slope == pytest.approx(want[1][i], rel=1e-12)
    assert np.all(np.isnan(chamber.strain_from_stiffness(np.full(3, np.nan), CH)))


def test_strain_from_stiffness_vectorised_equals_elementwise():
    rng = np.random.default_rng(11)
    s = rng.uniform(-8e4, 1.6e5, (7, 3))
    batch = chamber.strain_from_stiffness(s, CH)
    for k in range(7):
        assert np.allclose(batch[k], chamber.strain_from_stiffness(s[k], CH), rtol=0, atol=1e-16)


def test_pressure_rate_closed_form():
    l, p = three(0.15), three(2e5)
    mdot = np.array([1e-4, -1e-4, 0.0])
    pdot = chamber.pressure_rate(p, l, three(0.0), mdot, P)
    assert pdot[0] == pytest.approx(RT / (AREA[0] * 0.15) * CH.alpha_in * 1e-4, rel=1e-14)
    assert pdot[1] == pytest.approx(-RT / (AREA[1] * 0.15) * CH.alpha_out * 1e-4, rel=1e-14)
    assert pdot[2] == 0.0
    moving = chamber.pressure_rate(p, l, three(0.03), np.zeros(3), P)  # Eq. 20 corrected: -alpha p l'/l
    assert np.allclose(moving, -CH.alpha * 2e5 * 0.03 / 0.15, rtol=1e-14)


@pytest.mark.parametrize("mdot", [-3e-5, 2e-5])  # both sides of the in/out split
def test_pressure_rate_jacobian_matches_central_differences(mdot):
    args = [three(2.2e5), three(0.148), three(-0.04), three(mdot)]
    out = chamber.pressure_rate_with_jacobian(*args, P)
    steps = [1.0, 1e-7, 1e-6, 1e-9]
    for k, h in enumerate(steps):
        hi = [a + h if i == k else a for i, a in enumerate(args)]
        lo = [a - h if i == k else a for i, a in enumerate(args)]
        numeric = (chamber.pressure_rate(*hi, P) - chamber.pressure_rate(*lo, P)) / (2 * h)
        assert np.allclose(out[k + 1], numeric, rtol=1e-7)


def _numeric_jacobians(p, l, v, prm, h=(1.0, 1e-7, 1e-6)):
    """Central differences of l'' wrt p, l, l' (3, 3) each, column b the chamber varied."""
    out = []
    for k, step in enumerate(h):
        jac = np.empty((3, 3))
        for b in range(3):
            d = np.zeros(3)
            d[b] = step
            hi = [a + d if i == k else a for i, a in enumerate((p, l, v))]
            lo = [a - d if i == k else a for i, a in enumerate((p, l, v))]
            jac[:, b] = (chamber.length_acceleration(*hi, prm) - chamber.length_acceleration(*lo, prm)) / (2 * step)
        out.append(jac)
    return out


PLV = np.array([1.5e5, 2e5, 2.5e5]), np.array([0.139, 0.146, 0.16]), np.array([0.1, 0.0, -0.2])


def modal(prm, m_axial, m_bending, d_axial, d_bending):
    return prm.replace(chamber=dataclasses.replace(prm.chamber, dynamics="modal", axial_mass_kg=m_axial,
                                                   bending_mass_kg=m_bending, axial_damping_ns_m=d_axial,
                                                   bending_damping_ns_m=d_bending))


def test_length_acceleration_closed_form_and_jacobian():
    p, l, v = PLV
    s = chamber.stiffness(chamber.strain(l, L0), CH)
    expected = (AREA * (p - PATM) - 2 * AREA * s - np.asarray(CH.damping_ns_m) * v) / np.asarray(CH.mass_kg)
    out = chamber.length_acceleration_with_jacobian(p, l, v, P)
    assert np.allclose(out[0], expected, rtol=1e-13)
    for analytic, numeric in zip(out[1:], _numeric_jacobians(p, l, v, P), strict=True):
        assert np.allclose(analytic, numeric, rtol=1e-7, atol=1e-12 * np.abs(numeric).max())
        assert np.count_nonzero(analytic - np.diag(np.diag(analytic))) == 0  # lumped: chambers independent


def test_modal_dynamics_with_equal_modes_is_the_lumped_model():
    p, l, v = PLV
    for m, d in ((0.25, 8.0), (0.31, 5.5)):
        lumped = P.replace(chamber=dataclasses.replace(CH, mass_kg=(m, m, m), damping_ns_m=(d, d, d)))
        a = chamber.length_acceleration_with_jacobian(p, l, v, lumped)
        b = chamber.length_acceleration_with_jacobian(p, l, v, modal(P, m, m, d, d))
        for x, y in zip(a, b, strict=True):
            assert np.allclose(x, y, rtol=1e-12, atol=1e-12 * np.abs(x).max())


def test_modal_dynamics_closed_form_and_jacobian():
    p, l, v = PLV
    prm = modal(P, 0.02, 0.3, 3.0, 9.0)
    phi = chamber.modal_basis()
    assert np.allclose(phi.T @ phi, np.eye(3), atol=1e-15) and np.allclose(phi[:, 0], 1 / np.sqrt(3))
    force = AREA * (p - PATM) - 2 * AREA * chamber.stiffness(chamber.strain(l, L0), CH)
    m, d = np.array([0.02, 0.3, 0.3]), np.array([3.0, 9.0, 9.0])
    expected = phi @ np.diag(1 / m) @ phi.T @ (force - phi @ np.diag(d) @ phi.T @ v)
    out = chamber.length_acceleration_with_jacobian(p, l, v, prm)
    assert np.allclose(out[0], expected, rtol=1e-12)
    for analytic, numeric in zip(out[1:], _numeric_jacobians(p, l, v, prm), strict=True):
        assert np.allclose(analytic, numeric, rtol=1e-6, atol=1e-9 * np.abs(numeric).max())


def test_a_pure_axial_force_excites_only_the_axial_mode():
    prm = modal(P, 0.02, 0.3, 3.0, 9.0)
    phi = chamber.modal_basis()
    l = np.full(3, 0.141)
    p = chamber.static_pressure_with_rate(l, np.zeros(3), prm)[0]
    p_axial = p + 1.0 / AREA  # 1 N more on every chamber: a force (1, 1, 1) N, sqrt(3) N on the axial mode
    acc = chamber.length_acceleration(p_axial, l, np.zeros(3), prm)
    modes = phi.T @ acc
    assert modes[0] == pytest.approx(np.sqrt(3) / 0.02, rel=1e-9)
    assert np.allclose(modes[1:], 0.0, atol=1e-9 * abs(modes[0]))
    v_bend = 0.05 * phi[:, 1]  # a bending rate damps only the bending mode, with the bending damping
    acc = chamber.length_acceleration(p, l, v_bend, prm)
    assert np.allclose(phi.T @ acc, [0.0, -9.0 * 0.05 / 0.3, 0.0], atol=1e-9)


def test_spring_rate_is_the_net_forces_slope():
    l, h = np.array([0.139, 0.146, 0.16]), 1e-7
    rate = chamber.spring_rate_kernel(AREA, chamber.stiffness_with_derivative(chamber.strain(l, L0), CH)[1], L0)
    p = np.full(3, 2e5)
    numeric = -(chamber.length_acceleration(p, l + h, np.zeros(3), P)
                - chamber.length_acceleration(p, l - h, np.zeros(3), P)) / (2 * h) * np.asarray(CH.mass_kg)
    assert np.allclose(rate, numeric, rtol=1e-7)


def test_static_length_at_the_papers_operating_points():
    l = chamber.static_length(np.array([[1.8e5] * 3, [2.5e5] * 3]), P)
    assert l[0, 0] == pytest.approx(0.144, abs=5e-4)
    assert l[1, 0] == pytest.approx(0.151, abs=5e-4)
    assert np.allclose(chamber.static_length(three(PATM), P), L0, rtol=1e-15)


def test_static_length_is_the_rest_point_of_the_dynamics():
    p = np.array([1.3e5, 2.1e5, 3.9e5])  # the last one beyond the table (linear continuation)
    l = chamber.static_length(p, P)
    assert np.allclose(chamber.length_acceleration(p, l, np.zeros(3), P), 0.0, atol=1e-9)
    assert np.allclose(chamber.stiffness(chamber.strain(l, L0), CH), (p - PATM) / 2, rtol=1e-12)
