"""Step and path metrics on constructed signals with known answers."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from controllers import metrics


def _second_order(t, zeta, wn):
    wd = wn * math.sqrt(1.0 - zeta**2)
    return 1.0 - np.exp(-zeta * wn * t) / math.sqrt(1.0 - zeta**2) * np.sin(wd * t + math.acos(zeta))


@pytest.mark.parametrize("zeta", [0.2, 0.5, 0.7])
def test_second_order_step_has_the_closed_form_overshoot_rise_and_settling(zeta):
    wn = 20.0
    wd = wn * math.sqrt(1.0 - zeta**2)
    t = np.arange(0.0, 3.0, 1e-5)
    y = 2.0 + 3.0 * _second_order(t, zeta, wn)  # from 2 to 5: height 3
    m = metrics.step_metrics(t + 1.0, y, 1.0, 2.0, 5.0, np.inf, "x", "u")
    assert m.overshoot == pytest.approx(math.exp(-zeta * math.pi / math.sqrt(1.0 - zeta**2)), rel=1e-4)
    f = lambda tt, level: _second_order(tt, zeta, wn) - level  # noqa: E731
    t_peak = math.pi / wd
    rise = brentq(f, 0.0, t_peak, args=(0.9,)) - brentq(f, 0.0, t_peak, args=(0.1,))
    assert m.rise_time_ms == pytest.approx(1e3 * rise, abs=1e-3)
    # settling: the extrema are at k pi / wd with |y - 1| = exp(-zeta wn t_k); the last one outside 5 %
    # (k = 0: the overshoot stays inside the band, the response settles when it first reaches 95 %)
    k = max([0] + [k for k in range(1, 200) if math.exp(-zeta * wn * k * math.pi / wd) > 0.05])
    sign = 1.0 if k % 2 else -1.0  # odd k: above 1
    t_settle = brentq(lambda tt: sign * (_second_order(tt, zeta, wn) - 1.0) - 0.05, k * math.pi / wd,
                      (k + 1) * math.pi / wd)
    assert m.settling_time_ms == pytest.approx(1e3 * t_settle, abs=1e-2)
    after = t >= t_settle
    assert m.control_deviation == pytest.approx(np.mean(np.abs(5.0 - y[after])), rel=1e-3)
    assert m.unit == "u" and m.channel == "x" and m.t_s == 1.0


def test_falling_step_and_unsettled_window():
    t = np.linspace(0.0, 1.0, 1001)
    y = 10.0 - 4.0 * (1.0 - np.exp(-t / 0.1))  # 10 -> 6, first order, no overshoot
    m = metrics.step_metrics(t, y, 0.0, 10.0, 6.0, np.inf, "l1", "m")
    assert m.overshoot == 0.0
    assert m.rise_time_ms == pytest.approx(1e3 * 0.1 * math.log(9.0), abs=0.5)
    assert m.settling_time_ms == pytest.approx(1e3 * 0.1 * math.log(20.0), abs=0.5)
    stuck = metrics.step_metrics(t, np.full_like(t, 10.0), 0.0, 10.0, 6.0, np.inf, "l1", "m")
    assert stuck.rise_time_ms is None and stuck.settling_time_ms is None and stuck.control_deviation is None


def test_steps_of_run_finds_every_jump_and_windows_them():
    t = np.arange(0.0, 4.0, 1e-3)
    r = np.where(t < 1.0, 0.0, np.where(t < 2.5, 1.0, -1.0))[:, None] * np.array([1.0, 2.0])
    y = r.copy()
    found = metrics.steps_of_run(t, r, y, ("a", "b"), "Pa", 1e-6)
    assert [(s.t_s, s.channel) for s in found] == [(1.0, "a"), (1.0, "b"), (2.5, "a"), (2.5, "b")]
    assert all(s.overshoot == 0.0 and s.settling_time_ms == 0.0 and s.control_deviation == 0.0 for s in found)


def test_path_deviation_to_a_circle_and_the_json_report():
    phi = np.linspace(0.0, 2 * math.pi, 721)
    circle = np.stack([0.03 * np.cos(phi), 0.03 * np.sin(phi), np.full_like(phi, 0.15)], axis=1)
    rng = np.random.default_rng(1)
    ang = rng.uniform(0.0, 2 * math.pi, 500)
    radial = rng.uniform(-0.002, 0.002, 500)
    lift = rng.uniform(-0.001, 0.001, 500)
    pts = np.stack([(0.03 + radial) * np.cos(ang), (0.03 + radial) * np.sin(ang), 0.15 + lift], axis=1)
    dev = metrics.path_deviation(pts, circle)
    exact = np.hypot(radial, lift)
    assert dev.n == 500
    assert dev.mean == pytest.approx(np.mean(exact), abs=1e-6)  # chord error of 0.5 deg segments ~ 1e-6 m
    assert dev.max == pytest.approx(np.max(exact), abs=1e-6)
    track = metrics.tracking_deviation(pts, pts + np.array([0.0, 0.0, 0.001]))
    assert (track.mean, track.max, track.rmse, track.n) == pytest.approx((0.001, 0.001, 0.001, 500))
    step = metrics.StepMetrics(5.0, "p1", 0.1, 20.0, 40.0, 12.0, "Pa", 3.5e4)
    report = json.loads(json.dumps(metrics.control_report("truth", [step], dev)))
    assert set(report) == {"feedback", "path_deviation_mm", "steps"}
    assert set(report["path_deviation_mm"]) == {"mean", "max", "rmse", "n"}
    assert report["path_deviation_mm"]["mean"] == pytest.approx(1e3 * dev.mean)
    assert report["steps"][0] == {"t_s": 5.0, "channel": "p1", "overshoot": 0.1, "rise_time_ms": 20.0,
                                  "settling_time_ms": 40.0, "control_deviation": 12.0, "unit": "Pa",
                                  "height": 3.5e4}
