import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import quad

from models import kernel_params, params, valve

P = params.default()
GAS, VALVE = P.gas, P.valve
K, R = GAS.heat_capacity_ratio, GAS.gas_constant_j_kg_k
PS, PATM = GAS.supply_pa, GAS.atmosphere_pa
UMAX = VALVE.max_input_m2
DELTA = valve.LAMINAR_RATIO
PSI_CHOKED = math.sqrt(K / R * (2 / (K + 1)) ** ((K + 1) / (K - 1)))


def psi_textbook(r):
    """Unchoked Psi (Richer and Hurmuzlu 2000a), no blend."""
    return math.sqrt(2 * K / (R * (K - 1))) * r ** (1 / K) * math.sqrt(1 - r ** ((K - 1) / K))


def central(fun, x, h):
    return (fun(x + h) - fun(x - h)) / (2 * h)


def test_critical_ratio_is_0528_for_air():
    assert valve.critical_ratio(1.4) == pytest.approx((2 / 2.4) ** 3.5, rel=1e-15)
    assert valve.critical_ratio(1.4) == pytest.approx(0.5283, abs=1e-4)


@pytest.mark.parametrize("r", [0.0, 0.1, 0.3, 0.5, 0.528])
def test_choked_branch_is_constant(r):
    assert valve.flow_function(r * 3e5, 3e5, GAS) == pytest.approx(PSI_CHOKED, rel=1e-14)


@pytest.mark.parametrize("r", [0.55, 0.7, 0.9, 0.99, 0.998])
def test_unchoked_branch_matches_closed_form(r):
    assert valve.flow_function(r * 2e5, 2e5, GAS) == pytest.approx(psi_textbook(r), rel=1e-13)


def test_without_blend_is_the_paper_up_to_equal_pressures():
    for r in (0.9995, 0.99999):
        assert valve.flow_function(r, 1.0, GAS, laminar_ratio=0.0) == pytest.approx(psi_textbook(r), rel=1e-12)


def test_choked_and_unchoked_meet_at_the_critical_ratio_with_equal_slopes():
    rc = valve.critical_ratio(K)
    below, above = valve.flow_function(rc - 1e-12, 1.0, GAS), valve.flow_function(rc + 1e-12, 1.0, GAS)
    assert above == pytest.approx(below, rel=1e-10)
    assert psi_textbook(rc) == pytest.approx(PSI_CHOKED, rel=1e-13)
    slope_above = (valve.flow_function(rc + 2e-6, 1.0, GAS) - above) / 2e-6
    assert abs(slope_above) < 1e-6  # dPsi/dr = 0 at the critical ratio: C1


def test_no_flow_through_the_function_for_pd_at_or_above_pu():
    assert np.all(valve.flow_function(np.array([2e5, 2.5e5, 9e5]), 2e5, GAS) == 0.0)


def test_laminar_blend_is_c1_monotone_and_linear_at_zero():
    r_edge = 1 - DELTA
    h = 1e-9
    inside, outside = valve.flow_function(r_edge + h, 1.0, GAS), valve.flow_function(r_edge - h, 1.0, GAS)
    assert inside == pytest.approx(outside, rel=1e-6)
    slope_in = central(lambda r: valve.flow_function(r, 1.0, GAS), r_edge + DELTA * 1e-5, DELTA * 1e-6)
    slope_out = central(lambda r: valve.flow_function(r, 1.0, GAS), r_edge - DELTA * 1e-5, DELTA * 1e-6)
    assert slope_in == pytest.approx(slope_out, rel=1e-4)
    r = np.linspace(r_edge, 1.0, 1001)
    assert np.all(np.diff(valve.flow_function(r, 1.0, GAS)) < 0)
    s = np.array([1e-10, 1e-9])  # Psi ~ a s: linear in the pressure difference
    psi = valve.flow_function(1 - s, 1.0, GAS)
    assert psi[1] / psi[0] == pytest.approx(10.0, rel=1e-5)


def test_mass_flow_closed_form_choked_fill_and_exhaust():
    p = np.array([1.5e5, 3.0e5, 3.0e5])
    u = np.array([UMAX, -UMAX, 0.0])
    mdot = valve.mass_flow(u, p, GAS)
    sqrt_t = math.sqrt(GAS.temperature_k)
    assert mdot[0] == pytest.approx(UMAX * PS * PSI_CHOKED / sqrt_t, rel=1e-14)  # 1.5e5/4e5 < 0.528
    assert mdot[1] == pytest.approx(-UMAX * 3e5 * PSI_CHOKED / sqrt_t, rel=1e-14)  # 101325/3e5 < 0.528
    assert mdot[2] == 0.0


def test_zero_flow_at_equal_pressures_and_reverse_flow_beyond():
    u = np.array([UMAX, -UMAX])
    assert np.all(valve.mass_flow(u, np.array([PS, PATM]), GAS) == 0.0)
    above, below = valve.mass_flow(u, np.array([PS * 1.2, PATM * 0.9]), GAS)
    assert above < 0.0 < below  # a chamber above the supply empties into it; below the atmosphere fills


def test_orifice_flow_is_antisymmetric():
    # Flow supply -> chamber at p equals minus the flow chamber -> "supply" with the roles swapped.
    for p in (2.0e5, 3.9e5, 3.999e5):
        q_in = valve.mass_flow(UMAX, p, GAS)
        swapped = dataclasses.replace(GAS, supply_pa=p)
        q_out = valve.mass_flow(UMAX, PS, swapped)
        assert q_in == pytest.approx(-q_out, rel=1e-13)


# One state per branch: (u sign, chamber pressure) for supply and exhaust, both flow directions.
BRANCHES = {
    "supply choked": (1, 1.5e5),
    "supply unchoked": (1, 3.0e5),
    "supply laminar in": (1, PS * (1 - 0.5 * DELTA)),
    "supply laminar out": (1, PS * (1 + 0.5 * DELTA)),
    "supply reverse unchoked": (1, 4.6e5),
    "exhaust choked": (-1, 3.0e5),
    "exhaust unchoked": (-1, 1.5e5),
    "exhaust laminar out": (-1, PATM * (1 + 0.5 * DELTA)),
    "exhaust laminar in": (-1, PATM * (1 - 0.5 * DELTA)),
    "exhaust reverse unchoked": (-1, 0.8e5),
}


@pytest.mark.parametrize("name", list(BRANCHES))
def test_mass_flow_jacobian_matches_central_differences(name):
    sign, p = BRANCHES[name]
    u = sign * 0.6 * UMAX
    mdot, m_D_p, m_D_u = valve.mass_flow_with_jacobian(u, p, GAS)
    hp = 1e-4 * DELTA * p
    assert m_D_p == pytest.approx(central(lambda q: valve.mass_flow(u, q, GAS), p, hp), rel=1e-6)
    assert m_D_u == pytest.approx(central(lambda v: valve.mass_flow(v, p, GAS), u, 1e-3 * UMAX), rel=1e-9)
    assert mdot == pytest.approx(m_D_u * u, rel=1e-14)  # linear in u on one side


def test_jacobian_is_continuous_and_finite_across_equal_pressures():
    for u, p_res in ((UMAX, PS), (-UMAX, PATM)):
        p = p_res * (1 + np.linspace(-3 * DELTA, 3 * DELTA, 2001))
        _, m_D_p, _ = valve.mass_flow_with_jacobian(u, p, GAS)
        assert np.all(np.isfinite(m_D_p)) and np.all(m_D_p < 0)
        left = valve.mass_flow_with_jacobian(u, p_res * (1 - 1e-12), GAS)[1]
        right = valve.mass_flow_with_jacobian(u, p_res * (1 + 1e-12), GAS)[1]
        at = valve.mass_flow_with_jacobian(u, p_res, GAS)[1]
        assert left == pytest.approx(right, rel=1e-6) and at == pytest.approx(left, rel=1e-6)
        # The steepest slope is the laminar one at equal pressures: a = 2 Psi(d)/d - Psi'(d) ~ 1.5 sqrt(2/R/d)
        assert np.max(np.abs(m_D_p)) == pytest.approx(abs(left), rel=1e-6)
        assert abs(left) < 1.6 * math.sqrt(2 / R / DELTA) * UMAX / math.sqrt(GAS.temperature_k)


def test_input_derivative_at_zero_is_the_supply_side():
    p = 2e5
    right = (valve.mass_flow(1e-3 * UMAX, p, GAS) - valve.mass_flow(0.0, p, GAS)) / (1e-3 * UMAX)
    assert valve.mass_flow_with_jacobian(0.0, p, GAS)[2] == pytest.approx(right, rel=1e-12)


def test_mass_flow_vectorised_equals_elementwise():
    rng = np.random.default_rng(3)
    u = rng.uniform(-UMAX, UMAX, (4, 5, 3))
    p = rng.uniform(0.9e5, 4.5e5, (4, 5, 3))
    batch = valve.mass_flow_with_jacobian(u, p, GAS)
    for idx in np.ndindex(u.shape):
        single = valve.mass_flow_with_jacobian(u[idx], p[idx], GAS)
        for b, s in zip(batch, single, strict=True):
            assert b[idx] == pytest.approx(s, rel=1e-13, abs=0)


# --- spool ------------------------------------------------------------------------------------------

RO, B_EDGE = VALVE.orifice_radius_m, VALVE.slider_edge_m


def test_spool_coordinate_is_eq5_on_both_sides():
    x = np.array([-3e-4, 0.0, 1e-4, 4e-4])
    assert np.allclose(valve.spool_coordinate(x, VALVE), np.abs(x) - B_EDGE / 2 + RO, rtol=0, atol=1e-18)


def test_orifice_area_branches_and_segment_integral():
    assert valve.orifice_area(-1e-5, VALVE) == 0.0
    assert valve.orifice_area(2.5 * RO, VALVE) == pytest.approx(math.pi * RO**2, rel=1e-14)
    assert valve.orifice_area(RO, VALVE) == pytest.approx(0.5 * math.pi * RO**2, rel=1e-14)
    for x_e in (0.1 * RO, 0.7 * RO, 1.6 * RO):
        chord = lambda y: 2 * math.sqrt(max(RO**2 - (RO - y) ** 2, 0.0))  # noqa: E731
        assert valve.orifice_area(x_e, VALVE) == pytest.approx(quad(chord, 0, x_e, epsabs=0)[0], rel=1e-9)


def test_input_from_spool_dead_band_symmetry_and_full_opening():
    overlap = B_EDGE / 2 - RO
    assert np.all(valve.input_from_spool(np.array([-0.99 * overlap, 0.0, 0.99 * overlap]), VALVE) == 0.0)
    x = np.linspace(-6e-4, 6e-4, 101)
    assert np.allclose(valve.input_from_spool(x, VALVE), -valve.input_from_spool(-x, VALVE), rtol=0, atol=1e-22)
    assert valve.input_from_spool(B_EDGE / 2 + RO, VALVE) == pytest.approx(UMAX, rel=1e-14)
    assert np.all(np.diff(valve.input_from_spool(x, VALVE)) >= 0)


def test_spool_steady_state_at_the_command_limit_is_full_opening():
    x_full = B_EDGE / 2 + RO
    assert valve.spool_acceleration(x_full, 0.0, VALVE.command_limit_v, VALVE) == pytest.approx(0.0, abs=1e-9)
    assert valve.spool_acceleration(x_full, 0.0, 3 * VALVE.command_limit_v, VALVE) == pytest.approx(0.0, abs=1e-9)
    assert valve.spool_acceleration(-x_full, 0.0, -VALVE.command_limit_v, VALVE) == pytest.approx(0.0, abs=1e-9)


def test_spool_friction_opposes_motion_and_saturates():
    v = np.array([-1.0, -1e-3, 1e-3, 1.0])
    acc = valve.spool_acceleration(0.0, v, 0.0, VALVE)
    friction = -(acc * VALVE.spool_mass_kg + VALVE.spool_damping_ns_m * v)
    assert np.all(np.sign(friction) == np.sign(v))
    assert friction[-1] == pytest.approx(VALVE.spool_friction_n, rel=1e-12)
    assert friction[2] == pytest.approx(VALVE.spool_friction_n * math.tanh(1e-3 / valve.FRICTION_VELOCITY_M_S))


@pytest.mark.parametrize("fraction", [1e-6, 0.01, 0.2, 0.5, 0.77, 0.999, 1.0])
def test_voltage_for_input_inverts_the_steady_state(fraction):
    gain = valve.spool_force_gain_n_v(VALVE) / VALVE.spool_stiffness_n_m  # steady x_s per volt
    for sign in (1.0, -1.0):
        u = sign * fraction * UMAX
        voltage = valve.voltage_for_input(u, VALVE)
        assert abs(voltage) <= VALVE.command_limit_v * (1 + 1e-12)
        assert valve.input_from_spool(voltage * gain, VALVE) == pytest.approx(u, rel=1e-9)


def test_voltage_for_input_zero_and_saturation():
    v = valve.voltage_for_input(np.array([0.0, 2 * UMAX, -5 * UMAX]), VALVE)
    assert v.tolist() == [0.0, VALVE.command_limit_v, -VALVE.command_limit_v]
    # The dead band: the smallest opening needs the overlap's voltage.
    overlap_v = (B_EDGE / 2 - RO) / (B_EDGE / 2 + RO) * VALVE.command_limit_v
    assert valve.voltage_for_input(1e-20, VALVE) == pytest.approx(overlap_v, rel=1e-3)


def test_outflow_uses_the_chamber_gas_temperature_inflow_the_supply_temperature():
    kp = kernel_params.from_params(params.default())[0]
    t_s = GAS.temperature_k
    for u, p in ((0.5 * UMAX, 1.5e5), (-0.5 * UMAX, 3.0e5), (0.5 * UMAX, 1.2 * GAS.supply_pa)):
        base = valve.mass_flow(u, p, GAS)
        hot = valve.mass_flow_kernel(u, p, 360.0, kp)
        single = valve.mass_flow_with_jacobian(u, p, GAS)
        assert valve.mass_flow_kernel(u, p, t_s, kp) == tuple(np.asarray(single).tolist())
        scale = math.sqrt(t_s / 360.0) if base < 0.0 else 1.0  # Eq. 1: 1/sqrt(T) of the upstream gas
        np.testing.assert_allclose(hot, np.asarray(valve.mass_flow_with_jacobian(u, p, GAS)) * scale, rtol=1e-14)


def closed_form_mass_flow(u, p):
    """Eq. 1 with the textbook Psi (choked/unchoked, no blend) at the gas temperature, both directions."""
    p_res = PS if u >= 0 else PATM
    up, down = (p_res, p) if p <= p_res else (p, p_res)
    r = down / up
    psi = PSI_CHOKED if r <= valve.critical_ratio(K) else psi_textbook(r)
    return abs(u) * math.copysign(1.0, p_res - p) * up * psi / math.sqrt(GAS.temperature_k)


@pytest.mark.parametrize("side", [1, -1])
@pytest.mark.parametrize("boundary", ["critical", "laminar"])
def test_mass_flow_on_both_sides_of_every_branch_boundary(side, boundary):
    """Inflow and outflow, supply and exhaust, just below and above the critical ratio and the laminar edge:
    the closed form (outside the blend) and central differences of the flow (inside each branch)."""
    r_edge = valve.critical_ratio(K) if boundary == "critical" else 1.0 - DELTA
    u = side * 0.7 * UMAX
    p_res = PS if side > 0 else PATM
    gap = 1e-4 if boundary == "critical" else 0.05 * DELTA
    for r in (r_edge - gap, r_edge + gap):
        for p in (r * p_res, p_res / r):  # inflow (p below the reservoir), outflow
            mdot, m_D_p, _ = valve.mass_flow_with_jacobian(u, p, GAS)
            if r <= r_edge:
                assert mdot == pytest.approx(closed_form_mass_flow(u, p), rel=1e-13)
            h = 1e-3 * gap * p  # stays inside the branch
            assert m_D_p == pytest.approx(central(lambda q: valve.mass_flow(u, q, GAS), p, h), rel=1e-6)


def test_mass_flow_at_equal_pressures_is_zero_with_the_laminar_slope():
    """r = 1: no flow, and the slope is the blend's (value and slope of the unchoked Psi at 1 - DELTA)."""
    s = DELTA
    value, slope_s = psi_textbook(1 - s), -central(psi_textbook, 1 - s, 1e-9)
    a = 2 * value / s - slope_s  # a s + b s^2 through (s, value) with slope slope_s at s
    for u, p_res in ((0.7 * UMAX, PS), (-0.7 * UMAX, PATM)):
        mdot, m_D_p, _ = valve.mass_flow_with_jacobian(u, p_res, GAS)
        assert mdot == 0.0
        assert m_D_p == pytest.approx(-abs(u) * a / math.sqrt(GAS.temperature_k), rel=1e-6)


def test_input_for_voltage_inverts_voltage_for_input_and_saturates():
    kp = kernel_params.from_params(P)[0]
    u_max = P.valve.max_input_m2
    for u in np.concatenate([np.linspace(-u_max, u_max, 41), [1e-3 * u_max, -0.3 * u_max]]):
        volts = valve.voltage_for_input_kernel(u, kp)
        assert valve.input_for_voltage_kernel(volts, kp) == pytest.approx(u, rel=1e-9, abs=1e-12 * u_max)
    assert valve.input_for_voltage_kernel(10 * P.valve.command_limit_v, kp) == pytest.approx(u_max, rel=1e-12)
    dead_band_v = P.valve.command_limit_v * (P.valve.slider_edge_m / 2 - P.valve.orifice_radius_m) / (
        P.valve.slider_edge_m / 2 + P.valve.orifice_radius_m)
    assert valve.input_for_voltage_kernel(0.99 * dead_band_v, kp) == 0.0
    assert valve.input_for_voltage_kernel(-1.01 * dead_band_v, kp) < 0.0


def test_the_steady_spool_map_is_one_statement():
    """Eq. 8 at rest: the voltage of :func:`valve.steady_voltage_kernel` holds the spool still at x_s (for a
    valve off the defaults too), and the steady map and its inverse read the same statement: a record whose
    force gain alone is off (the forward map used to read it, the inverse did not) keeps them inverse."""
    other = dataclasses.replace(VALVE, spool_stiffness_n_m=2.7 * VALVE.spool_stiffness_n_m,
                                slider_edge_m=1.3 * VALVE.slider_edge_m, command_limit_v=7.0)
    for v in (VALVE, other):
        kp = kernel_params.record(valve=v)[0]
        for x_s in (-0.9, -0.2, 0.0, 0.4, 1.0):
            x = x_s * (v.slider_edge_m / 2 + v.orifice_radius_m)
            volts = valve.steady_voltage_kernel(x, kp)
            assert valve.spool_acceleration_kernel(x, 0.0, volts, kp) == pytest.approx(0.0, abs=1e-9)
    kp = kernel_params.from_params(P)[0].copy()
    kp["force_gain_n_v"] *= 1.01
    for u in (-0.6 * UMAX, 0.05 * UMAX, 0.9 * UMAX):
        assert valve.input_for_voltage_kernel(valve.voltage_for_input_kernel(u, kp), kp) == pytest.approx(u, rel=1e-9)


def test_spool_coordinate_is_the_kernel_s():
    kp = kernel_params.record(valve=VALVE)[0]
    for x in (-3e-4, 0.0, 1e-4, 4e-4):
        assert valve.spool_coordinate(x, VALVE) == valve.opening_kernel(x, kp)
