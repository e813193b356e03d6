"""The discrete PID: no derivative kick, the derivative filter, conditional integration against windup."""

from __future__ import annotations

import numpy as np
import pytest

from controllers.pid import PID, PidGains, PressurePI
from models.params import default


def test_reference_step_gives_no_derivative_kick():
    c = PID(PidGains(2.0, 1.0, 0.5, 10.0), 0.01, -100.0, 100.0)
    assert c.update(0.0, 0.0) == 0.0
    u = c.update(1.0, 0.0)  # the reference jumps, the measurement does not
    assert u == pytest.approx(2.0)  # Kp e, the integral of the previous tick (0): no derivative term


def test_filtered_derivative_of_a_measurement_ramp():
    kp, td, n, dt = 2.0, 0.5, 10.0, 0.001
    c = PID(PidGains(kp, float("inf"), td, n), dt, -1e9, 1e9)
    slope = 3.0
    for k in range(3000):  # 3 s = 60 filter time constants td / n
        u = c.update(0.0, slope * k * dt)
    # u = Kp (e + D) with e = -y and D -> -Td y' (first order filter td/n, its lag td/n in the error term)
    assert c.derivative == pytest.approx(-kp * td * slope, rel=1e-9)
    assert u == pytest.approx(-kp * slope * 2999 * dt - kp * td * slope, rel=1e-9)


def _first_order_run(anti_windup: bool):
    """y' = (u - y) / 0.2 with u in [0, 1]; the reference asks for 1.5 (beyond reach) for 3 s, then 0.5."""
    dt = 0.001
    c = PID(PidGains(1.0, 0.2), dt, 0.0, 1.0, anti_windup)
    y, ys = 0.0, []
    for k in range(8000):
        r = 1.5 if k < 3000 else 0.5
        u = c.update(r, y)
        y += dt * (u - y) / 0.2
        ys.append(y)
    return np.array(ys)


def _recovery_s(y, t):
    """Time after the return (t = 3 s) from which y stays within 0.02 of 0.5."""
    outside = np.flatnonzero(np.abs(y - 0.5) > 0.02)
    return t[outside[-1]] - 3.0


def test_conditional_integration_recovers_where_a_plain_integrator_winds_up():
    t = np.arange(8000) * 0.001
    guarded, plain = _first_order_run(True), _first_order_run(False)
    assert _recovery_s(guarded, t) < 1.0
    # the plain integrator wound up over the 3 s beyond reach: the output stays saturated, y stays at 1
    assert _recovery_s(plain, t) > 2.0
    assert np.min(plain[(t >= 3.0) & (t < 4.5)]) > 0.9


def test_hold_stops_the_integral_in_the_held_direction_only():
    c = PID(PidGains(1.0, 0.1), 0.01, -10.0, 10.0)
    c.update(1.0, 0.0, hold=1)
    assert c.integral == 0.0  # the downstream loop cannot go higher: do not integrate upwards
    c.update(-1.0, 0.0, hold=1)
    assert c.integral == pytest.approx(-0.1)  # unwinding is allowed


def test_pressure_pi_clips_at_the_valve_and_reports_saturation():
    params = default()
    pi = PressurePI(PidGains(3e-12, 0.1), params, 0.001)
    p = np.full(3, 2e5)
    out = pi.command(p + np.array([1e3, 1e6, -1e6]), np.zeros(3), p, np.full(3, 0.147), np.zeros(3))
    limit = params.valve.max_input_m2
    assert out.input_m2[0] == pytest.approx(3e-12 * 1e3)
    assert out.input_m2[1] == limit and out.input_m2[2] == -limit
    np.testing.assert_array_equal(out.saturation, [0, 1, -1])
    with pytest.raises(ValueError):
        PressurePI(PidGains(1.0, 1.0, 0.1), params, 0.001)
