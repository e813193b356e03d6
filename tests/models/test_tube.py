import math

import numpy as np
import pytest

from models import params, tube, valve

P = params.default()
GAS, TUBE = P.gas, P.tube
MDOT_FULL = valve.mass_flow(P.valve.max_input_m2, 1.5e5, GAS)  # choked fill at full opening [kg/s]


def test_transport_delay_is_length_over_sonic_speed():
    assert tube.transport_delay_s(TUBE) == pytest.approx(0.5 / 343.0, rel=1e-15)


def test_sutherland_viscosity_of_air():
    assert tube.viscosity_pa_s(GAS, TUBE) == pytest.approx(1.81e-5, rel=0.02)  # air at 20 C


def test_friction_resistance_is_blasius():
    # dp/dx = f rho v^2 / (2 d), f = 0.316 Re^(-1/4); R_t = (dp/dx) / v. Any density: it cancels.
    rho = 3.0
    d, mu = TUBE.diameter_m, tube.viscosity_pa_s(GAS, TUBE)
    for mdot in (1e-5, MDOT_FULL, -MDOT_FULL):
        v = abs(mdot) / (rho * math.pi * d**2 / 4)
        re = rho * v * d / mu
        expected = 0.316 * re**-0.25 * rho * v**2 / (2 * d) / v
        assert tube.friction_resistance(mdot, GAS, TUBE) == pytest.approx(expected, rel=1e-12)
    assert tube.friction_resistance(0.0, GAS, TUBE) == 0.0


def test_attenuation_bounds_and_trends():
    assert tube.attenuation(0.0, 2e5, GAS, TUBE) == 1.0
    phi = tube.attenuation(MDOT_FULL, 2e5, GAS, TUBE)
    assert 0.95 < phi < 1.0  # "short and wide tubes": small loss (Sec. 2.2)
    assert tube.attenuation(-MDOT_FULL, 2e5, GAS, TUBE) == phi
    assert tube.attenuation(2 * MDOT_FULL, 2e5, GAS, TUBE) < phi < tube.attenuation(MDOT_FULL, 3e5, GAS, TUBE)
    rt = tube.friction_resistance(MDOT_FULL, GAS, TUBE)
    exponent = rt * GAS.gas_constant_j_kg_k * GAS.temperature_k * TUBE.length_m / (2 * 2e5 * TUBE.sonic_speed_m_s)
    assert phi == pytest.approx(math.exp(-exponent), rel=1e-14)


@pytest.mark.parametrize("mdot", [-MDOT_FULL, -1e-6, 1e-6, 0.3 * MDOT_FULL, MDOT_FULL])
@pytest.mark.parametrize("p_end", [1.2e5, 3.5e5])
def test_attenuated_flow_jacobian_matches_central_differences(mdot, p_end):
    flow, f_D_m, f_D_p = tube.attenuated_flow_with_jacobian(mdot, p_end, GAS, TUBE)
    assert flow == pytest.approx(tube.attenuation(mdot, p_end, GAS, TUBE) * mdot, rel=1e-15)
    hm, hp = 1e-4 * abs(mdot), 1.0
    fun = lambda m, p: tube.attenuated_flow_with_jacobian(m, p, GAS, TUBE)[0]  # noqa: E731
    assert f_D_m == pytest.approx((fun(mdot + hm, p_end) - fun(mdot - hm, p_end)) / (2 * hm), rel=1e-7)
    assert f_D_p == pytest.approx((fun(mdot, p_end + hp) - fun(mdot, p_end - hp)) / (2 * hp), rel=1e-6)


def test_attenuated_flow_derivative_is_one_at_zero_flow():
    _, f_D_m, f_D_p = tube.attenuated_flow_with_jacobian(np.zeros(3), np.full(3, 2e5), GAS, TUBE)
    assert np.all(f_D_m == 1.0) and np.all(f_D_p == 0.0)


def test_vectorised_equals_elementwise():
    rng = np.random.default_rng(5)
    m = rng.uniform(-MDOT_FULL, MDOT_FULL, (6, 3))
    p = rng.uniform(1e5, 4e5, (6, 3))
    batch = tube.attenuated_flow_with_jacobian(m, p, GAS, TUBE)
    for idx in np.ndindex(m.shape):
        for b, s in zip(batch, tube.attenuated_flow_with_jacobian(m[idx], p[idx], GAS, TUBE), strict=True):
            assert b[idx] == pytest.approx(s, rel=1e-14, abs=0)
