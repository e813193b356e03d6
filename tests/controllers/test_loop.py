"""The closed loop against the twin (controllers/loop.py): determinism, the estimator's timing, faults."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from controllers import experiment, loop
from models.params import default
from models.twin.scenarios import ScenarioError

TICK_COST_S = 8e-4  # a fixed estimator tick cost: reproducible runs


@pytest.fixture(scope="module")
def params():
    return default()


def _run(params, scenario, feedback, duration, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return loop.run_loop(scenario, params, 3, feedback, duration_s=duration, **kw)


def _deviation(run, params, start_s):
    channels = run.plant.channels()
    cam = channels["/camera/marker"]
    keep = cam.sample_time_s >= start_s
    actual = np.stack([cam.fields[f"position_m.{a}"] for a in "xyz"], axis=1)[keep]
    desired = loop.desired_marker_m(run.set_points, params)
    idx = np.searchsorted(run.t_s, cam.sample_time_s[keep])
    return np.linalg.norm(actual - desired[idx], axis=1)


def test_same_seed_same_closed_loop_log_with_truth_feedback(params):
    a, b = (_run(params, "circle-T5", "truth", 1.0) for _ in range(2))
    np.testing.assert_array_equal(a.input_m2, b.input_m2)
    ca, cb = a.plant.channels(), b.plant.channels()
    for topic in ca:
        for name, value in ca[topic].fields.items():
            np.testing.assert_array_equal(value, cb[topic].fields[name], err_msg=f"{topic} {name}")


def test_fixed_lag_feedback_is_reproducible_with_a_fixed_tick_cost(params):
    a, b = (_run(params, "circle-T5", "fixed-lag", 1.0, tick_cost_s=TICK_COST_S) for _ in range(2))
    np.testing.assert_array_equal(a.input_m2, b.input_m2)
    np.testing.assert_array_equal(a.feedback["x"], b.feedback["x"])


def test_a_slow_estimator_delays_the_command_and_misses_its_deadlines(params):
    fast = _run(params, "circle-T5", "fixed-lag", 0.6, tick_cost_s=TICK_COST_S)
    slow = _run(params, "circle-T5", "fixed-lag", 0.6, tick_cost_s=0.012)  # > the 5 ms grid period
    assert fast.deadline_misses == 0 and slow.deadline_misses == slow.tick_ms.size > 0
    # a result is first used at the first control tick at or after its tick's start plus its cost
    for r, cost in ((fast, TICK_COST_S), (slow, 0.012)):
        lag = r.feedback["applied_s"] - r.feedback["started_s"]
        assert np.all(lag >= cost - 1e-9) and np.all(lag < cost + 1e-3)
    # busy: the slow estimator ticks less often than its grid
    assert slow.tick_ms.size < 0.5 * fast.tick_ms.size
    finite = np.isfinite(fast.feedback_age_s)
    assert np.all(fast.feedback_age_s[finite] <= 5e-3 + TICK_COST_S + 1e-3)


def test_static_feedback_tracks_from_the_imu(params):
    r = _run(params, "circle-T5", "static", 2.0, tick_cost_s=1e-4)
    truth = r.plant.channels()["/truth/state"]
    t, x = r.feedback["t_s"], r.feedback["x"].reshape(-1, 9)
    assert 60 <= t.size <= 81  # one result per IMU sample (40 Hz)
    true_l = np.stack([np.interp(t, truth.sample_time_s, truth.fields["length_m"][:, i]) for i in range(3)], axis=1)
    assert np.max(np.abs(x[t > 1.0, 3:6] - true_l[t > 1.0])) < 3e-3


def _hold_ripple_m(run, start_s, end_s):
    """Peak-to-peak of the true chamber lengths [m] over ``start_s..end_s`` of a hold (the worst chamber)."""
    truth = run.plant.channels()["/truth/state"]
    keep = (truth.sample_time_s >= start_s) & (truth.sample_time_s <= end_s)
    return float(np.max(np.ptp(truth.fields["length_m"][keep], axis=0)))


def test_static_feedback_holds_a_step_with_its_own_gains_and_limit_cycles_with_the_undelayed_ones(params):
    """pcc-steps' first hold (theta = 15 deg from 5 s): the static model's own gains (tuned on its 40 Hz,
    late lengths) settle; the gains tuned on undelayed lengths limit-cycle on the same feedback (8 Hz)."""
    from dataclasses import replace

    c = params.controller
    undelayed = replace(params, controller=replace(c, static_length_kp_pa_m=c.length_kp_pa_m,
                                                   static_length_ti_s=c.length_ti_s, static_length_td_s=c.length_td_s))
    own = _hold_ripple_m(_run(params, "pcc-steps", "static", 8.0, tick_cost_s=1e-4), 7.0, 8.0)
    cycling = _hold_ripple_m(_run(undelayed, "pcc-steps", "static", 8.0, tick_cost_s=1e-4), 7.0, 8.0)
    assert own < 0.3e-3 < cycling, (own, cycling)  # measured: 0.15 mm (sensor noise through the loop), 1.10 mm


@pytest.mark.parametrize("feedback", ["fixed-lag", "ekf"])
def test_imu_dropout_during_a_circle(params, feedback):
    """2 s without IMU samples in the circle: the loop runs on on pressures and the process model, the
    estimator's status says the IMU is stale, the marker stays near its path."""
    dropout = (6.0, 2.0)
    r = _run(params, "circle-T5", feedback, 10.0, tick_cost_s=TICK_COST_S,
             events=[(0.0, lambda plant: plant.add_fault("imu", *dropout))])
    t, live = r.feedback["t_s"], r.feedback["imu_live"]
    inside = (t > dropout[0] + 0.3) & (t < sum(dropout))
    assert inside.sum() > 300 and np.all(live[inside] == 0.0)  # ticking on, and saying so
    assert np.all(live[(t > sum(dropout) + 0.3)] == 1.0)
    assert np.all(np.isfinite(r.input_m2))
    during = _deviation(r, params, dropout[0])[: int(100 * dropout[1])]
    after = _deviation(r, params, sum(dropout) + 1.0)
    # bounded: fixed-lag measured max 3.9 mm (mean 1.3) against 1.5 mm (0.7) without the dropout; 1.3 mm after
    # it. The EKF: 7.4 mm during, 6.3 mm after, against 7.9 mm (mean 2.5) from 6 s and 4.6 mm from 9 s
    # without the dropout: the EKF's own error in this loop, not the dropout's.
    print(f"{feedback}: deviation during the dropout max {np.max(during) * 1e3:.2f} mm, "
          f"after {np.max(after) * 1e3:.2f} mm")
    bound_during, bound_after = {"fixed-lag": (0.008, 0.003), "ekf": (0.010, 0.008)}[feedback]
    assert np.max(during) < bound_during
    assert np.max(after) < bound_after


@pytest.mark.parametrize("feedback", ["fixed-lag", "ekf"])
def test_nan_and_late_samples_are_rejected_and_the_loop_runs_on(params, feedback):
    def faults(plant):
        plant.corrupt("/imu/orientation", 0.5)
        plant.corrupt("/bench/pressure", 0.6)
        plant.delay("/imu/orientation", 0.7, 0.8)  # arrives when its states have left the window

    r = _run(params, "circle-T5", feedback, 2.0, tick_cost_s=TICK_COST_S, events=[(0.0, faults)])
    assert r.status["imu"]["rejected"]["nan"] == 1 and r.status["pressure"]["rejected"]["nan"] == 1
    assert r.status["imu"]["rejected"]["out_of_order"] + r.status["imu"]["rejected"]["too_late"] == 1
    assert np.all(np.isfinite(r.input_m2)) and np.all(np.isfinite(r.feedback["x"]))


@pytest.mark.parametrize("feedback", ["fixed-lag", "ekf"])
def test_a_pressure_sensor_late_to_start_queues_only_what_the_estimator_can_use(params, feedback):
    """No pressure sample for the first 0.5 s: the valves stay closed, the estimator starts on the first
    one, and of the 0.5 s of IMU and gyro samples before it only the newest of each is kept (the estimator refuses
    older ones as too late: the queue held all of them, ~20 IMU and ~100 gyro, before the fix)."""
    r = _run(params, "circle-T5", feedback, 1.0, tick_cost_s=TICK_COST_S,
             events=[(0.0, lambda plant: plant.add_fault("pressure", 0.0, 0.5))])
    assert np.all(r.input_m2[r.t_s < 0.5] == 0.0) and r.feedback["t_s"][0] >= 0.5
    assert np.all(r.pressure_stale[r.t_s < 0.5]) and not np.any(r.pressure_stale[r.t_s > 0.52])
    for kind, in_flight in (("imu", 1), ("gyro", 5)):  # the newest kept, and those in flight at the start
        late = r.status[kind]["rejected"]
        assert late["too_late"] + late["out_of_span"] <= in_flight, (kind, late)


def test_a_pressure_dropout_runs_the_pressure_loop_on_the_fixed_lag_estimators_pressure(params):
    """2 s without pressure samples in the circle: the SMC runs on the estimator's pressure (the valve model
    and the IMU), flagged, and the chambers stay near their references (on the last sample, before the
    fix, they did not: measured below)."""
    dropout = (4.0, 2.0)
    r = _run(params, "circle-T5", "fixed-lag", 7.0, tick_cost_s=TICK_COST_S,
             events=[(0.0, lambda plant: plant.add_fault("pressure", *dropout))])
    t = r.t_s
    inside = (t > dropout[0] + loop.PRESSURE_TIMEOUT_S + 2e-3) & (t < sum(dropout))
    assert np.all(r.pressure_stale[inside]) and not np.any(r.pressure_stale[(t > 0.1) & (t < dropout[0])])
    assert not np.any(r.pressure_stale[t > sum(dropout) + 0.01])
    truth = r.plant.channels()["/truth/state"]
    p_true = np.stack([np.interp(t, truth.sample_time_s, truth.fields["pressure_pa"][:, i]) for i in range(3)], 1)
    during = np.abs(p_true - r.pressure_ref_pa)[inside]
    deviation = _deviation(r, params, dropout[0])[: int(100 * dropout[1])]
    print(f"fixed-lag: |p - p_ref| during the dropout mean {during.mean():.0f} Pa, max {during.max():.0f} Pa; "
          f"marker deviation max {np.max(deviation) * 1e3:.2f} mm")
    # measured: mean 1.9 kPa, max 16.5 kPa, the marker 2.5 mm; on the last sample (before the fix) mean
    # 15.5 kPa, max 96.8 kPa (a chamber driven to 2.09e5 Pa against a 1.83e5 Pa peak reference)
    assert np.mean(during) < 5e3 and np.max(during) < 4e4 and np.max(deviation) < 0.006


@pytest.mark.parametrize("feedback", ["static", "ekf"])
def test_a_pressure_dropout_with_static_or_ekf_feedback_holds_the_valves_closed(params, feedback):
    """No pressure of their own to trust (the EKF's drifts without the sensor: loop.py's docstring)."""
    dropout = (1.0, 0.5)
    r = _run(params, "circle-T5", feedback, 2.0, tick_cost_s=1e-4 if feedback == "static" else TICK_COST_S,
             events=[(0.0, lambda plant: plant.add_fault("pressure", *dropout))])
    t = r.t_s
    inside = (t > dropout[0] + loop.PRESSURE_TIMEOUT_S + 2e-3) & (t < sum(dropout))
    assert np.all(r.pressure_stale[inside]) and np.all(r.input_m2[inside] == 0.0)
    assert np.any(r.input_m2[t > sum(dropout) + 0.1] != 0.0)


def test_supply_pressure_drop(params):
    """The supply falls to 2.0e5 Pa at 6 s under the 2.15e5 Pa set point: the SMC opens fully (saturated,
    no NaN) and the chambers settle at the new supply; at the next falling step it tracks again."""
    r = _run(params, "pressure-steps", "truth", 12.0,
             events=[(6.0, lambda plant: plant.set_supply_pressure(2.0e5))])
    t = r.t_s
    limit = params.valve.max_input_m2
    late = (t > 8.0) & (t < 10.0)
    assert np.all(r.input_m2[late] > 0.999 * limit)
    p = r.plant.channels()["/bench/pressure"]
    at_9 = p.fields["chamber_pa"][np.searchsorted(p.sample_time_s, 9.5)]
    assert np.all(np.abs(at_9 - 2.0e5) < 3e3)
    at_12 = p.fields["chamber_pa"][-1]
    assert np.all(np.abs(at_12 - 1.8e5) < 3e3)  # the 10 s step down to 1.8e5 is reachable again


def test_a_reference_outside_the_workspace_is_clipped_with_one_warning(params):
    with pytest.warns(RuntimeWarning, match="leave the reachable range") as caught:
        r = loop.run_loop("circle-T5", params, 3, "truth", duration_s=0.5)
    assert len([w for w in caught if "reachable" in str(w.message)]) == 1
    assert r.set_points.clipped.any()
    assert np.all(np.isfinite(r.pressure_ref_pa))
    gas = params.gas
    assert np.all((r.pressure_ref_pa >= gas.atmosphere_pa) & (r.pressure_ref_pa <= gas.supply_pa))


def test_bad_feedback_and_open_loop_scenarios_are_refused(params):
    with pytest.raises(ScenarioError, match="feedback"):
        loop.run_loop("circle-T5", params, 0, "oracle", duration_s=0.1)
    with pytest.raises(ScenarioError, match="not closed-loop"):
        loop.run_loop("validation-sine", params, 0, "truth", duration_s=0.1)


def test_control_section_of_a_pressure_step(params):
    r = _run(params, "pressure-steps", "truth", 7.0)
    section = experiment.control_section(r.plant.channels() | experiment.control_channels(r, params), "truth")
    assert section["path_deviation_mm"] is None
    steps = section["steps"]
    assert [s["channel"] for s in steps] == ["p1", "p2", "p3"] and all(s["t_s"] == 5.0 for s in steps)
    for s in steps:
        assert s["height"] == pytest.approx(3.5e4) and s["settling_time_ms"] is not None
        # inside the boundary layer (3 kPa); the pressure noise alone gives ~560 Pa
        assert 0.0 < s["rise_time_ms"] < 300.0 and s["control_deviation"] < 3e3


def test_smc_on_the_twin_with_model_equals_truth_stays_in_its_boundary_layer(params):
    """The twin's truth with the estimator's model and parameters: after each step's approach, the SMC's
    s = p - p_d stays inside zeta (its equivalent control carries the rest); the twin's spool and tube
    delays are all that is left between model and plant."""
    from models.twin import bench

    exact = bench.with_model_equals_truth(params)
    r = _run(exact, "pressure-steps", "truth", 12.0)
    truth = r.plant.channels()["/truth/state"]
    zeta = exact.controller.smc_feasible_error_pa
    for start, end in ((0.2, 5.0), (5.2, 10.0), (10.2, 12.0)):  # 200 ms for the approach at full opening
        keep = (truth.sample_time_s >= start) & (truth.sample_time_s < end)
        ref = np.interp(truth.sample_time_s[keep], r.t_s, r.set_points.value[:, 0])
        s = truth.fields["pressure_pa"][keep] - ref[:, None]
        assert np.max(np.abs(s)) < zeta, (start, np.max(np.abs(s)))
