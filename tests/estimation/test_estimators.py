"""The estimators on short twin runs: accuracy when model = truth, sensor dropouts, bad samples, the
online estimator's faults (late data, a stopped sensor, a solver failure)."""

import dataclasses

import numpy as np
import pytest

from estimation.baselines.static import static_inverse
from estimation.online import fixed_lag
from estimation.solvers import smoother
from estimation.factors.graph import TOPICS, MeasurementError, Measurements, interval_inputs, values_of
from models import params
from models.twin import bench
from models.twin import scenarios
from models.series import Series

PARAMS = params.default()
IDEAL = bench.with_model_equals_truth(PARAMS)


def sine(duration_s, faults=()):
    sc = scenarios.load("validation-sine")
    return dataclasses.replace(sc, duration_s=duration_s, faults=tuple(faults))


@pytest.fixture(scope="module")
def ideal_run():
    return bench.simulate(sine(4.0), IDEAL, seed=3)


@pytest.fixture(scope="module")
def dropout_run():
    fault = scenarios.Fault(sensor="imu", kind="dropout", start_s=2.0, duration_s=2.0)
    return bench.simulate(sine(6.0, [fault]), PARAMS, seed=4)


def length_rmse_mm(est, run, skip_s=0.5):
    truth = run.channels["/truth/state"]
    t = truth.sample_time_s
    ok = (t > est.t_s[0] + skip_s) & (t < est.t_s[-1])
    li = np.column_stack([np.interp(t[ok], est.t_s, est.x[:, 3 + i]) for i in range(3)])
    return float(np.sqrt(np.mean((li - truth.fields["length_m"][ok]) ** 2)) * 1e3)


def test_batch_recovers_the_truth_when_model_equals_truth(ideal_run):
    meas = Measurements.from_channels(ideal_run.channels, IDEAL)
    est, reports = smoother.smooth(meas, IDEAL, smoother.SmootherOptions(covariance=False))
    assert reports[0].final_error < reports[0].initial_error
    batch_mm = length_rmse_mm(est, ideal_run)
    assert batch_mm < 0.05  # measured 31 um on this 4 s run
    assert length_rmse_mm(static_inverse(meas, IDEAL), ideal_run) > 1.5 * batch_mm


def test_batch_through_an_imu_dropout_goes_on_and_its_covariance_grows(dropout_run):
    meas = Measurements.from_channels(dropout_run.channels, IDEAL)
    imu_t = meas.series["imu"].sample_time_s
    assert not np.any((imu_t > 2.1) & (imu_t < 3.9))  # the fault removed them
    est, _ = smoother.smooth(meas, PARAMS, smoother.SmootherOptions(chunk_s=10.0))
    assert np.all(np.isfinite(est.x))
    sd = np.sqrt(est.cov[:, 3, 3] + est.cov[:, 4, 4] + est.cov[:, 5, 5])
    t = est.t_s - est.t_s[0]
    inside, outside = sd[(t > 2.8) & (t < 3.2)].mean(), sd[(t > 4.8) & (t < 5.2)].mean()
    assert inside > 1.5 * outside
    assert length_rmse_mm(est, dropout_run) < 1.0


def test_fixed_lag_through_an_imu_dropout_says_stale_and_grows(dropout_run):
    est = fixed_lag.replay(dropout_run.channels, PARAMS)
    t = est.t_s - est.t_s[0]
    live = est.extra["imu_live"]
    assert live[(t > 1.0) & (t < 1.9)].all() and not live[(t > 2.5) & (t < 3.9)].any() and live[t > 4.5].all()
    sd = np.sqrt(est.cov[:, 3, 3])
    assert sd[(t > 3.7) & (t < 3.9)].mean() > 1.5 * sd[(t > 1.5) & (t < 1.9)].mean()
    assert np.all(np.isfinite(est.x))


def test_missing_pressure_is_a_clear_error(ideal_run):
    channels = {k: v for k, v in ideal_run.channels.items() if k != "/bench/pressure"}
    with pytest.raises(MeasurementError, match="/bench/pressure"):
        Measurements.from_channels(channels, IDEAL)
    with pytest.raises(MeasurementError, match="/bench/pressure"):
        fixed_lag.replay(channels, IDEAL)


def test_without_imu_the_batch_degrades_to_pressure_and_dynamics(ideal_run):
    channels = {k: v for k, v in ideal_run.channels.items() if not k.startswith("/imu/")}
    meas = Measurements.from_channels(channels, IDEAL)
    est, _ = smoother.smooth(meas, IDEAL, smoother.SmootherOptions(covariance=False))
    assert np.all(np.isfinite(est.x)) and length_rmse_mm(est, ideal_run) < 0.5
    with pytest.raises(MeasurementError, match="/imu/orientation"):
        static_inverse(meas, IDEAL)


def corrupted(series: Series) -> Series:
    """Three NaN samples, two duplicated sample times and one out-of-order sample."""
    t = series.sample_time_s.copy()
    fields = {k: v.astype(float).copy() for k, v in series.fields.items()}
    next(iter(fields.values()))[[5, 6, 7]] = np.nan
    t[20] = t[19]
    t[31] = t[30]
    t[40] = t[35]
    return Series(t, series.arrival_time_s, fields)


def test_bad_samples_are_dropped_and_counted(ideal_run):
    channels = dict(ideal_run.channels)
    channels["/imu/orientation"] = corrupted(channels["/imu/orientation"])
    meas = Measurements.from_channels(channels, IDEAL)
    rej = meas.rejected["imu"]
    assert (rej.nan, rej.duplicate, rej.out_of_order) == (3, 2, 1)
    assert len(meas.series["imu"]) == len(ideal_run.channels["/imu/orientation"]) - 6
    est = fixed_lag.replay(channels, IDEAL)
    assert est.extra["rejected_total"][-1] >= 6 and np.all(np.isfinite(est.x))


def start_estimator(run, p=IDEAL):
    pr = run.channels["/bench/pressure"]
    p0 = pr.fields["chamber_pa"][0]
    from models import chamber

    x0 = np.concatenate([p0, chamber.static_length(p0, p), np.zeros(3)])
    return fixed_lag.FixedLagEstimator(p, float(pr.arrival_time_s[0]), x0)


def test_online_late_sample_attaches_and_too_late_is_rejected(ideal_run):
    est = start_estimator(ideal_run)
    imu = ideal_run.channels["/imu/orientation"]
    q = np.column_stack([imu.fields[f"orientation.{a}"] for a in "xyzw"])
    t0 = est.grid.t0_s
    for j in range(1, 121):  # 0.6 s
        est.estimate(t0 + j * est.grid.dt_s)
    now = t0 + 120 * est.grid.dt_s
    i = int(np.searchsorted(imu.sample_time_s, now - 0.05))  # a sample 50 ms old
    assert est.push("imu", imu.sample_time_s[i], q[i])
    assert len(est._pending["imu"]) == 1
    est.estimate(now + est.grid.dt_s)
    assert est._pending["imu"] == [] and est.status["imu"].rejected["too_late"] == 0
    assert not est.push("imu", now - 1.0, q[0])  # older than the window and than the last sample
    assert not est.push("imu", imu.sample_time_s[i], q[i])  # duplicate
    with pytest.raises(fixed_lag.SampleError, match="non-finite"):
        est.push("imu", imu.sample_time_s[i] + 0.01, np.full(4, np.nan))
    assert est.status["imu"].rejected["duplicate"] == 1 and est.status["imu"].rejected["nan"] == 1


class FailingSmoother:
    """Stands in for GTSAM's smoother: its update raises as an indeterminant system does."""

    def __init__(self, real):
        self.real = real

    def update(self, *args):
        raise RuntimeError("Indeterminant linear system detected")

    def __getattr__(self, name):
        return getattr(self.real, name)


def test_online_survives_a_solver_failure(ideal_run):
    est = start_estimator(ideal_run)
    t0, dt = est.grid.t0_s, est.grid.dt_s
    for j in range(1, 40):
        before = est.estimate(t0 + j * dt)
    est.smoother = FailingSmoother(est.smoother)
    after = est.estimate(t0 + 40 * dt)
    assert after.rebuilds == before.rebuilds + 1 and not isinstance(est.smoother, FailingSmoother)
    assert np.allclose(after.x[3:6], before.x[3:6], atol=1e-4)  # continues from the last good estimate
    assert np.all(np.diag(after.cov)[3:6] >= np.diag(before.cov)[3:6])
    for j in range(41, 60):
        nxt = est.estimate(t0 + j * dt)
    assert np.all(np.isfinite(nxt.x)) and nxt.rebuilds == after.rebuilds


def test_online_valve_input_is_the_batch_interval_input(ideal_run):
    valve = ideal_run.channels[TOPICS["valve"]]
    est = fixed_lag.FixedLagEstimator(PARAMS, 0.0, np.r_[np.full(3, 2e5), np.full(3, 0.15), np.zeros(3)])
    n = 40
    u_batch = interval_inputs(valve, est.grid, n)
    cmds = values_of("valve", valve)
    i = 0
    for k in range(n):
        while i < len(valve) and valve.sample_time_s[i] < est.grid.time(k + 1):
            est.push("valve", valve.sample_time_s[i], cmds[i])
            i += 1
        np.testing.assert_allclose(est._input(k), u_batch[k], rtol=1e-12, atol=1e-24)
