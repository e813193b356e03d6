"""Closed loops against the estimator's own model as the plant (model = truth, perfect feedback)."""

from __future__ import annotations

import numpy as np
import pytest

from controllers import metrics, references, simulation, smc, tuning
from controllers.cascade import LengthCascade
from controllers.pid import PressurePI
from models import chamber
from models.params import default
from models.twin import scenarios

DT = 1e-3


def _set_points(t, kind, value, rate=None, params=None):
    rate = np.zeros_like(value) if rate is None else rate
    if kind == "pressure":
        return references.SetPoints(t, kind, value, rate, value, rate, np.zeros(value.shape, bool))
    ff, ff_rate = chamber.static_pressure_with_rate(value, rate, params)
    return references.SetPoints(t, kind, value, rate, ff, ff_rate, np.zeros(value.shape, bool))


def _smc(params):
    return smc.SlidingModeController.from_params(params)


@pytest.fixture(scope="module")
def params():
    return default()


@pytest.fixture(scope="module")
def pressure_step(params):
    t = np.arange(0.0, 0.35, DT)
    value = np.where(t < 0.05, 1.8e5, 2.5e5)[:, None] * np.ones(3)
    sp = _set_points(t, "pressure", value)
    return sp, simulation.run(_smc(params), sp, simulation.rest_state(value[0], params), params)


def test_smc_stays_in_its_boundary_layer_after_reaching_it(params, pressure_step):
    sp, run = pressure_step
    zeta = params.controller.smc_feasible_error_pa
    s = run.x[:, :3] - sp.value
    after_step = sp.t_s >= 0.05
    for i in range(3):
        inside = np.flatnonzero(after_step & (np.abs(s[:, i]) <= zeta))
        assert inside.size and sp.t_s[inside[0]] < 0.15  # reached within 100 ms (valves full open)
        assert np.all(np.abs(s[inside[0]:, i]) <= zeta)
    assert np.all(np.abs(s[-1]) < 0.01 * zeta)
    np.testing.assert_array_equal(run.error_pa, s)


def test_same_inputs_same_outputs(params, pressure_step):
    sp, run = pressure_step
    again = simulation.run(_smc(params), sp, run.x[0], params)
    np.testing.assert_array_equal(again.x, run.x)
    np.testing.assert_array_equal(again.voltage_v, run.voltage_v)


def test_smc_tracks_a_ramp_with_the_chamber_moving(params):
    """Inside the layer the error is what the model's inversion misses: p_d' and the V' term (Eq. 61)."""
    t = np.arange(0.0, 0.6, DT)
    ramp = (t > 0.1) & (t < 0.5)
    value = np.clip(1.8e5 + 7e4 * (t - 0.1) / 0.4, 1.8e5, 2.5e5)[:, None] * np.ones(3)
    rate = np.where(ramp, 7e4 / 0.4, 0.0)[:, None] * np.ones(3)
    sp = _set_points(t, "pressure", value, rate)
    run = simulation.run(_smc(params), sp, simulation.rest_state(value[0], params), params)
    assert np.max(np.abs(run.x[:, 6:9])) > 0.01  # the chambers stretch at > 10 mm/s: V'/V matters
    s = run.x[:, :3] - value
    assert np.max(np.abs(s[t > 0.15])) < 30.0  # 1 % of the 3 kPa layer


@pytest.fixture(scope="module")
def table2(params):
    """Table 2's schedule (pressure-steps) at 10x speed: 0.5 s per step, every step settles within it."""
    ref = references.Reference(scenarios.load("pressure-steps"), params)
    t = np.arange(0.0, 4.0, DT)
    sp = ref(10.0 * t)
    sp = references.SetPoints(t, sp.kind, sp.value, sp.rate, sp.feedforward_pa, sp.feedforward_rate_pa_s,
                              sp.clipped)
    x0 = simulation.rest_state(sp.value[0], params)
    out = {}
    for name, controller in (("smc", _smc(params)), ("pi", PressurePI(tuning.pi_gains(params.controller), params, DT))):
        run = simulation.run(controller, sp, x0, params)
        out[name] = metrics.steps_of_run(t, sp.value, run.x[:, :3], ref.channels, "Pa", 1e3)
    return out


def test_smc_overshoots_less_than_the_pi_at_every_table2_step(table2):
    smc_steps, pi_steps = table2["smc"], table2["pi"]
    assert len(smc_steps) == len(pi_steps) == 21  # 7 steps x 3 chambers
    for a, b in zip(smc_steps, pi_steps, strict=True):
        assert (a.t_s, a.channel) == (b.t_s, b.channel)
        assert a.overshoot < b.overshoot, (a, b)
        assert a.settling_time_ms is not None and b.settling_time_ms is not None
        assert a.settling_time_ms < b.settling_time_ms
        print(f"t={10 * a.t_s:4.0f} s {a.channel}: overshoot SMC {a.overshoot:.4f} PI {b.overshoot:.4f}, "
              f"rise {a.rise_time_ms:.0f}/{b.rise_time_ms:.0f} ms, settling {a.settling_time_ms:.0f}/"
              f"{b.settling_time_ms:.0f} ms, deviation {a.control_deviation:.0f}/{b.control_deviation:.0f} Pa")


def _length_run(params, value, anti_windup=True):
    t = np.arange(value.shape[0]) * DT
    sp = _set_points(t, "length", value, params=params)
    cascade = LengthCascade(tuning.length_gains(params.controller), _smc(params), params, DT, anti_windup)
    x0 = simulation.rest_state(sp.feedforward_pa[0], params)
    return sp, simulation.run(cascade, sp, x0, params)


def test_length_step_settles_within_a_second(params):
    t = np.arange(0.0, 1.1, DT)
    value = np.where(t < 0.1, 0.144, 0.151)[:, None] * np.ones(3)
    sp, run = _length_run(params, value)
    steps = metrics.steps_of_run(t, value, run.x[:, 3:6], ("l1", "l2", "l3"), "m", 1e-4)
    assert len(steps) == 3
    for m in steps:
        print(m)
        assert m.settling_time_ms is not None and m.settling_time_ms < 1000.0
        assert m.control_deviation < 0.05e-3
    lo, hi = params.gas.atmosphere_pa, params.gas.supply_pa
    assert np.all((run.pressure_ref_pa >= lo) & (run.pressure_ref_pa <= hi))


def test_cascade_anti_windup_recovers_from_an_unreachable_length(params):
    """0.175 m needs more than the supply from 0.1 s to 0.6 s; before and after, 0.147 m."""
    t = np.arange(0.0, 1.3, DT)
    value = np.where((t >= 0.1) & (t < 0.6), 0.175, 0.147)[:, None] * np.ones(3)
    assert references.reachable_lengths(params)[1].max() < 0.175
    back = t >= 0.6
    errors = {}
    for guarded in (True, False):
        _, run = _length_run(params, value, guarded)
        errors[guarded] = run.x[:, 3:6] - value
    late = t >= 1.1
    assert np.max(np.abs(errors[True][late])) < 0.05e-3  # back at the set point within 0.5 s (measured 0.47 s)
    # the plain integrator wound up against the supply: it holds the supply pressure ~0.25 s after the
    # return, then swings ~6 mm below the set point (windup overshoot); the guarded one passes < 1 mm below
    assert np.max(np.abs(errors[False][late])) > 1e-3
    assert np.min(errors[False][back]) < -2e-3
    assert np.min(errors[True][back]) > -1e-3
