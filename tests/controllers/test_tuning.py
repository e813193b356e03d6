"""Ziegler-Nichols: the rule table, the ultimate-gain experiment on K/(s+1)^3 (K_u = 8, w_u = sqrt(3)),
and the [controller] TOML table."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
from scipy.linalg import expm

from controllers import tuning
from controllers.pid import PidGains
from models import params as params_module
from models.params import default


def _third_order_lag(dt_s: float):
    """ZOH discretisation of 1/(s+1)^3 (controllable canonical form): a plant factory for the experiment."""
    a = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -3.0, -3.0]])
    b = np.array([0.0, 0.0, 1.0])
    m = expm(np.block([[a, b[:, None]], [np.zeros((1, 4))]]) * dt_s)
    ad, bd = m[:3, :3], m[:3, 3]

    def make():
        state = {"x": np.zeros(3)}

        def step(u: float) -> float:
            state["x"] = ad @ state["x"] + bd * u
            return float(state["x"][0])

        return step, 0.0

    return make


def test_classic_rules_and_the_table():
    g = tuning.ziegler_nichols(8.0, 4.0)
    assert (g.kp, g.ti_s, g.td_s) == pytest.approx((4.8, 2.0, 0.5))
    pi = tuning.ziegler_nichols(8.0, 4.0, "pi")
    assert (pi.kp, pi.ti_s, pi.td_s) == pytest.approx((3.6, 4.0 / 1.2, 0.0))
    assert tuning.ziegler_nichols(8.0, 4.0, "p").ti_s == math.inf
    with pytest.raises(ValueError, match="unknown Ziegler-Nichols rule"):
        tuning.ziegler_nichols(8.0, 4.0, "tyreus")
    with pytest.raises(ValueError):
        tuning.ziegler_nichols(-1.0, 4.0)


def test_ultimate_gain_experiment_on_the_textbook_plant():
    dt = 0.002
    result = tuning.ultimate_gain(_third_order_lag(dt), dt, 60.0, 1.0, 2.0, 20.0, rel_tol=0.005)
    # closed form for the continuous plant: K_u = 8, T_u = 2 pi / sqrt(3); the ZOH adds dt/2 of delay
    # (0.1 deg of phase at w_u), which lowers K_u by ~0.3 %
    assert result.gain == pytest.approx(8.0, rel=0.01)
    assert result.period_s == pytest.approx(2.0 * math.pi / math.sqrt(3.0), rel=0.01)
    assert result.growth == pytest.approx(1.0, abs=0.05)
    with pytest.raises(ValueError, match="does not give a growing"):
        tuning.ultimate_gain(_third_order_lag(dt), dt, 60.0, 1.0, 2.0, 4.0)


def test_controller_table_round_trips_through_toml():
    base = default().controller
    gains = tuning.with_length_gains(base, [PidGains(3e7, 0.03, 0.008), PidGains(2.9e7, 0.031, 0.0079),
                                            PidGains(3.1e7, 0.029, 0.0081)])
    table = tomllib.loads(tuning.controller_toml(gains))
    back = params_module.from_dict(table).controller
    assert back == gains
    assert tuning.length_gains(back)[1] == PidGains(2.9e7, 0.031, 0.0079, 10.0)
    with pytest.raises(params_module.ParamError, match="unknown key 'bogus'"):
        params_module.from_dict({"controller": table["controller"] | {"bogus": 1.0}})
    with pytest.raises(params_module.ParamError, match="must be > 0"):
        params_module.from_dict({"controller": table["controller"] | {"length_ti_s": [0.03, 0.0, 0.03]}})


@pytest.mark.parametrize("feedback, k_u, t_u", [
    ("truth", (1.930e7, 1.930e7, 1.956e7), (0.0845, 0.0851, 0.0836)),
    ("static", (7.041e6, 6.916e6, 7.041e6), (0.1314, 0.1374, 0.1313)),
])
def test_default_length_gains_are_the_rule_on_the_measured_ultimate_gains(feedback, k_u, t_u):
    """The TOML's length gains (per feedback) are its comment's K_u, T_u through the "some-overshoot" rule."""
    expected = [tuning.ziegler_nichols(k, t, tuning.DEFAULT_RULE) for k, t in zip(k_u, t_u, strict=True)]
    for got, want in zip(tuning.length_gains(default().controller, feedback), expected, strict=True):
        # the comment's 4 digits
        assert (got.kp, got.ti_s, got.td_s) == pytest.approx((want.kp, want.ti_s, want.td_s), rel=2e-3)


def test_the_static_feedbacks_plant_sees_the_length_sampled_and_late():
    """length_plant with the static model's timing returns the undelayed plant's length sampled every
    period and seen a latency later (held in between), for the same inputs."""
    from controllers.simulation import length_plant
    from controllers.smc import SlidingModeController

    params, dt = default(), 1e-3
    inner = lambda: SlidingModeController.from_params(params)  # noqa: E731
    period_s, latency_s = tuning.feedback_timing(params, "static")
    assert (period_s, latency_s) == (1.0 / params.sensors.imu.orientation_rate_hz, params.sensors.imu.latency_s)
    assert tuning.feedback_timing(params, "truth") == (0.0, 0.0)
    with pytest.raises(ValueError, match="unknown feedback"):
        tuning.feedback_timing(params, "camera")
    inputs = 2e4 * np.sin(np.arange(120) * 0.2)
    step, y0 = length_plant(params, 1, 0.1475, inner, dt)()
    true = np.array([y0] + [step(u) for u in inputs])  # true[k]: after k ticks
    step, seen0 = length_plant(params, 1, 0.1475, inner, dt, period_s, latency_s)()
    seen = np.array([step(u) for u in inputs])
    assert seen0 == y0
    every, behind = round(period_s / dt), round(latency_s / dt)
    for k in range(1, inputs.size + 1):  # after k ticks, the sample of tick j <= k - behind, j a multiple of every
        j = max(0, k - behind)
        assert seen[k - 1] == true[j - j % every], k
    assert np.ptp(seen) > 0.0
