"""The EKF stepped online (EkfEstimator): the offline EKF's numbers when every sample is on time, late
samples applied at the newest state, the fixed-lag estimator's checks on push, and a stopped sensor
never stops it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from estimation.baselines.ekf import EkfEstimator, ekf
from estimation.factors import keys
from estimation.factors.graph import Measurements, values_of
from estimation.online.stream import SampleError
from estimation.solvers.smoother import initial_guess
from models import params
from models.twin import bench, scenarios

PARAMS = params.default()


@pytest.fixture(scope="module")
def run():
    sc = dataclasses.replace(scenarios.load("validation-sine"), duration_s=6.0, faults=())
    return bench.simulate(sc, PARAMS, seed=1)


def _stream(meas: Measurements, clock: str) -> list[tuple[float, float, str, np.ndarray]]:
    """(time pushed, sample time, kind, value) of every cleaned sample, by the push time: the sample time
    (``clock="sample"``, no latency) or the arrival time."""
    out = []
    for kind in ("pressure", "imu", "gyro", "valve"):
        s = meas.series[kind]
        pushed = s.sample_time_s if clock == "sample" else s.arrival_time_s
        out += zip(pushed.tolist(), s.sample_time_s.tolist(), [kind] * len(s), values_of(kind, s), strict=True)
    return sorted(out, key=lambda e: e[0])


def _step(est: EkfEstimator, stream, times, drop=lambda kind, t: False):
    i, rows = 0, []
    for t_now in times:
        while i < len(stream) and stream[i][0] <= t_now:
            if not drop(stream[i][2], stream[i][1]):
                est.push(stream[i][2], stream[i][1], stream[i][3])
            i += 1
        rows.append(est.estimate(t_now))
    return rows


def test_stepped_with_every_sample_on_time_it_is_the_offline_ekf(run):
    meas = Measurements.from_channels(run.channels, PARAMS)
    offline = ekf(meas, PARAMS)
    est = EkfEstimator(PARAMS, offline.t_s[0], keys.to_si(initial_guess(meas, offline.t_s[:1], PARAMS)[0]))
    rows = _step(est, _stream(meas, "sample"), offline.t_s)
    np.testing.assert_array_equal([e.t_s for e in rows], offline.t_s)
    x = np.array([e.x for e in rows])
    # Equal but for the valve input's mean over an interval (a running sum offline, a sum online): 1e-10.
    np.testing.assert_allclose(x, offline.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.array([e.cov for e in rows]), offline.cov, rtol=1e-7, atol=1e-20)


def test_late_samples_are_applied_at_the_newest_state_and_the_estimate_tracks(run):
    """Pushed on arrival (the IMU 15 ms late): every sample is used, the lengths stay within 1 mm."""
    meas = Measurements.from_channels(run.channels, PARAMS)
    t0 = float(meas.series["pressure"].arrival_time_s[0])
    p0 = values_of("pressure", meas.series["pressure"])[0]
    est = EkfEstimator(PARAMS, t0, np.concatenate([p0, np.full(3, 0.15), np.zeros(3)]))
    times = t0 + np.arange(1, 1100) * est.grid.dt_s
    rows = _step(est, _stream(meas, "arrival"), times)
    assert all(sum(st.rejected.values()) == 0 for st in est.status.values())
    assert est.status["imu"].accepted == np.count_nonzero(meas.series["imu"].arrival_time_s <= times[-1])
    truth = run.channels["/truth/state"]
    t = np.array([e.t_s for e in rows])
    true_l = np.column_stack([np.interp(t, truth.sample_time_s, truth.fields["length_m"][:, i]) for i in range(3)])
    err_mm = np.abs(np.array([e.x[3:6] for e in rows]) - true_l)[t > t0 + 1.0] * 1e3
    print(f"online EKF, samples on arrival: length error mean {err_mm.mean():.3f}, max {err_mm.max():.3f} mm")
    assert err_mm.max() < 1.0 and all(rows[-1].live.values())


def test_push_refuses_what_is_not_a_sample_and_a_stopped_sensor_never_stops_it(run):
    meas = Measurements.from_channels(run.channels, PARAMS)
    t0 = float(meas.series["pressure"].arrival_time_s[0])
    p0 = values_of("pressure", meas.series["pressure"])[0]
    est = EkfEstimator(PARAMS, t0, np.concatenate([p0, np.full(3, 0.15), np.zeros(3)]))
    now = t0 + 0.1
    est.estimate(now)
    for kind, t, v in [("thermometer", now, [1.0]), ("pressure", now, [2e5] * 2), ("pressure", now, [np.nan] * 3),
                       ("pressure", now, [1e30] * 3), ("imu", now, [0.0] * 4), ("pressure", now + 5.0, [2e5] * 3)]:
        with pytest.raises(SampleError):
            est.push(kind, t, v)
    assert est.status["pressure"].rejected["nan"] == 1 and est.status["pressure"].rejected["out_of_span"] == 1
    # Every sensor silent from 2 s to 4 s: the filter predicts on, the sensors are stale, the variance grows.
    gap = (t0 + 2.0, t0 + 4.0)
    times = t0 + np.arange(21, 1100) * est.grid.dt_s
    rows = _step(est, _stream(meas, "arrival"), times, drop=lambda kind, t: gap[0] <= t < gap[1])
    t = np.array([e.t_s for e in rows])
    x = np.array([e.x for e in rows])
    var_l = np.array([np.trace(e.cov[3:6, 3:6]) for e in rows])
    inside = (t > gap[0] + 0.2) & (t < gap[1])
    assert np.all(np.isfinite(x)) and rows[-1].rebuilds == 0
    assert not any(e.live["imu"] or e.live["pressure"] for e, i in zip(rows, inside, strict=True) if i)
    assert var_l[inside][-1] > 2.0 * var_l[(t > gap[0] - 0.5) & (t < gap[0])].mean()
    assert all(rows[-1].live.values()) and var_l[-1] < var_l[inside][-1]


@pytest.mark.parametrize("break_it", ["nan", "singular"])
def test_a_broken_update_is_rebuilt_not_raised(run, monkeypatch, break_it):
    """A non-finite covariance, or an update whose innovation is singular (LinAlgError), rebuilds the filter
    at its last good state instead of stopping it."""
    meas = Measurements.from_channels(run.channels, PARAMS)
    t0 = float(meas.series["pressure"].arrival_time_s[0])
    p0 = values_of("pressure", meas.series["pressure"])[0]
    est = EkfEstimator(PARAMS, t0, np.concatenate([p0, np.full(3, 0.15), np.zeros(3)]))
    est.estimate(t0 + 0.1)
    if break_it == "nan":
        est.filter.cov[0, 0] = np.nan
    else:
        def singular(*args, **kwargs):
            raise np.linalg.LinAlgError("singular")
        monkeypatch.setattr(est.filter, "update", singular)
    e = est.estimate(t0 + 0.2)
    assert e.rebuilds >= 1 and np.all(np.isfinite(e.x)) and np.all(np.isfinite(e.cov))
