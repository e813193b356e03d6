"""The SMC's pieces against the forward kernels: the equivalent control zeroes s' (Eq. 57-61), the boundary
layer (Eq. 54), the command path through the valve's dead band."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controllers import smc
from models import chamber, tube, valve
from models.params import default


def _forward_pressure_rate(u, u_prev, p, l, ldot, params):
    """p' of the model (Eq. 1-4, 10-11, 20) for input u, with the tube attenuation of the previous input."""
    phi = tube.attenuation(valve.mass_flow(u_prev, p, params.gas), p, params.gas, params.tube)
    return chamber.pressure_rate(p, l, ldot, phi * valve.mass_flow(u, p, params.gas), params)


@pytest.mark.parametrize("seed", range(4))
def test_equivalent_control_makes_the_pressure_follow_its_reference_rate(seed):
    params = default()
    rng = np.random.default_rng(seed)
    n = 200
    p = rng.uniform(1.2e5, 3.5e5, (n, 3))
    l = rng.uniform(0.141, 0.16, (n, 3))
    ldot = rng.uniform(-0.05, 0.05, (n, 3))
    rate = rng.uniform(-4e5, 4e5, (n, 3))  # filling and venting, with and against the chamber's motion
    u_prev = rng.uniform(-1.0, 1.0, (n, 3)) * params.valve.max_input_m2
    u_eq = smc.equivalent_control(rate, p, l, ldot, u_prev, params)
    feasible = np.abs(u_eq) < params.valve.max_input_m2
    assert feasible.mean() > 0.5 and (u_eq[feasible] < 0).any() and (u_eq[feasible] > 0).any()
    pdot = _forward_pressure_rate(u_eq, u_prev, p, l, ldot, params)
    np.testing.assert_allclose(pdot[feasible], rate[feasible], rtol=1e-9, atol=1e-6)
    # beyond the valve: the full opening on the side of the required flow, which falls short of the rate
    short = ~feasible
    assert np.all(np.abs(u_eq[short]) == params.valve.max_input_m2)
    assert np.all(np.sign(u_eq[short]) * (rate[short] - pdot[short]) > 0.0)


def test_equivalent_control_where_the_flow_cannot_pass():
    params = default()
    gas = params.gas
    l, ldot = np.full(3, 0.15), np.zeros(3)
    p = np.array([gas.supply_pa + 1e3, gas.atmosphere_pa, 2e5])
    u = smc.equivalent_control(np.array([1e4, -1e4, 0.0]), p, l, ldot, np.zeros(3), params)
    limit = params.valve.max_input_m2
    assert u[0] == limit and u[1] == -limit and u[2] == 0.0
    # no flow needed is no input, also where the flow could not pass
    assert np.all(smc.equivalent_control(np.zeros(3), p, l, ldot, np.zeros(3), params) == 0.0)


def test_boundary_layer_reads_eq54_dimensionally():
    assert smc.boundary_layer_pa(3000.0, 1000.0) == pytest.approx(3000.0)  # n = 1: zeta = p~_max
    assert smc.boundary_layer_pa(3000.0, 1000.0, order=2) == pytest.approx(2 * math.pi * 1000.0 / 5 * 3000.0)


def test_command_inside_the_boundary_layer_and_saturated():
    params = default()
    c = smc.SlidingModeController(smc.SmcGains(3000.0, params.valve.max_input_m2, 1000.0), params)
    p, l, ldot = np.full(3, 2e5), np.full(3, 0.147), np.zeros(3)
    out = c.command(p + np.array([1500.0, -1e5, 1e5]), np.zeros(3), p, l, ldot)
    limit = params.valve.max_input_m2
    assert out.input_m2[0] == pytest.approx(0.5 * limit)  # u_eq = 0 at rest: -xi s / zeta with s = -1500
    assert out.input_m2[1] == -limit and out.input_m2[2] == limit
    np.testing.assert_array_equal(out.saturation, [0, -1, 1])
    np.testing.assert_allclose(out.error_pa, [-1500.0, 1e5, -1e5])
    assert np.all(np.abs(out.voltage_v) <= params.valve.command_limit_v)
    np.testing.assert_array_equal(c.previous_input_m2, out.input_m2)


def test_voltage_is_continuous_through_the_dead_band():
    params = default()
    v = params.valve
    blend = 0.01 * v.max_input_m2
    dead_band_v = float(valve.voltage_for_input(1e-30, v))
    assert dead_band_v > 0.3  # the raw inverse jumps by 2 V_db at u = 0
    u = np.linspace(-3 * blend, 3 * blend, 6001)
    volts = valve.command_voltage(u, v, blend)
    assert np.all(np.diff(volts) > 0.0)  # monotone
    assert np.max(np.abs(np.diff(volts))) < 0.01 * dead_band_v  # no jump anywhere
    far = np.abs(u) >= blend
    np.testing.assert_allclose(volts[far], valve.voltage_for_input(u[far], v))
    # an input hovering around 0 (noise at a set point) keeps the spool inside the overlap: |V| < V_db
    noisy = 0.5 * blend * np.sin(np.arange(1.0, 101.0))
    assert np.max(np.abs(valve.command_voltage(noisy, v, blend))) < dead_band_v
    assert np.all(np.abs(valve.voltage_for_input(noisy, v)) >= dead_band_v)
