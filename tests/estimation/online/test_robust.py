"""The online estimator never dies: ``push`` refuses what is not a sample, the fixed-lag runs through
sensor dropouts (the covariance grows, the status says which sensor is stale, no rebuild), starts
without a rebuild, survives a wrong chamber mass; every estimator works on Unix time and drops
physically impossible samples and stray stamps (counted)."""

import dataclasses

import numpy as np
import pytest

from estimation.baselines.ekf import EkfEstimator, ekf
from estimation.factors import keys
from estimation.factors.graph import TOPICS, Grid, Measurements
from estimation.online import fixed_lag
from estimation.online.stream import SampleGate
from estimation.solvers import smoother
from models import chamber, params
from models.series import Series
from models.twin import bench, scenarios
from tests.helpers import FailingSmoother

PARAMS = params.default()
DROPOUT_START_S = 2.0
AFTER_S = 3.0  # of log after each dropout


def sine_run(duration_s: float, seed: int = 1):
    sc = dataclasses.replace(scenarios.load("validation-sine"), duration_s=duration_s, faults=())
    return bench.simulate(sc, PARAMS, seed=seed)


def start_estimator(run, p=PARAMS) -> fixed_lag.FixedLagEstimator:
    pr = run.channels[TOPICS["pressure"]]
    p0 = pr.fields["chamber_pa"][0]
    x0 = np.concatenate([p0, chamber.static_length(p0, p), np.zeros(3)])
    return fixed_lag.FixedLagEstimator(p, float(pr.arrival_time_s[0]), x0)


def length_error_mm(est, run) -> tuple[np.ndarray, np.ndarray]:
    """Times and the norm of the length error (mm) against the twin's truth at the estimate's times."""
    truth = run.channels["/truth/state"]
    t = est.t_s
    ok = (t > truth.sample_time_s[0]) & (t < truth.sample_time_s[-1])
    li = np.column_stack([np.interp(t[ok], truth.sample_time_s, truth.fields["length_m"][:, i]) for i in range(3)])
    return t[ok], np.linalg.norm(est.x[ok, 3:6] - li, axis=1) * 1e3


def without(channels: dict, topics, start_s: float, duration_s: float) -> dict:
    """The channels with the samples of ``topics`` taken in [start_s, start_s + duration_s) deleted."""
    out = dict(channels)
    for topic in topics:
        s = out[topic]
        out[topic] = s.select(~((s.sample_time_s >= start_s) & (s.sample_time_s < start_s + duration_s)))
    return out


# --- push ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def short_run():
    return sine_run(2.0)


def test_push_refuses_what_is_not_a_sample_and_the_estimator_goes_on(short_run):
    est = start_estimator(short_run)
    t0, dt = est.grid.t0_s, est.grid.dt_s
    for j in range(1, 21):
        est.estimate(t0 + j * dt)
    now = t0 + 20 * dt
    bad = [("thermometer", now, [1.0]),
           ("pressure", now, [2e5]), ("pressure", now, [2e5, 2e5]), ("pressure", now, [2e5] * 4),
           ("imu", now, [0.0, 0.0, 1.0]), ("gyro", now, np.zeros((2, 3))), ("valve", now, "open"),
           ("pressure", now, [2e5, np.nan, 2e5]), ("gyro", now, [0.0, np.inf, 0.0]), ("pressure", np.nan, [2e5] * 3),
           ("pressure", now, [1e30, 2e5, 2e5]), ("pressure", now, [-1e5, 2e5, 2e5]), ("pressure", now, [0.0] * 3),
           ("imu", now, [0.0] * 4), ("gyro", now, [100.0, 0.0, 0.0]), ("valve", now, [1.0, 0.0, 0.0]),
           ("pressure", now + 2.0, [2e5] * 3), ("pressure", 1e12, [2e5] * 3), ("pressure", t0 - 5.0, [2e5] * 3),
           ("pressure", now, None)]
    for kind, t, v in bad:
        with pytest.raises(fixed_lag.SampleError) as info:
            est.push(kind, t, v)
        assert isinstance(info.value, ValueError) and "\n" not in str(info.value)
    rej = est.status["pressure"].rejected
    assert (rej["nan"], rej["implausible"], rej["out_of_span"]) == (2, 3, 3)
    assert est.status["imu"].rejected["implausible"] == 1 and est.status["pressure"].accepted == 0
    # The estimator works on: the run's samples are accepted and fused, the estimate is finite.
    streams = [(s.arrival_time_s[i], s.sample_time_s[i], kind, v)
               for kind in fixed_lag.ACCEPTED for s in [short_run.channels[TOPICS[kind]]]
               for i, v in enumerate(fixed_lag.values_of(kind, s))]
    streams.sort(key=lambda e: e[0])
    i = 0
    for j in range(21, 300):
        t_now = t0 + j * dt
        while i < len(streams) and streams[i][0] <= t_now:
            est.push(*streams[i][2:3], streams[i][1], streams[i][3])
            i += 1
        e = est.estimate(t_now)
    assert est.status["pressure"].accepted > 100 and all(e.live.values()) and e.rebuilds == 0
    assert np.all(np.isfinite(e.x)) and np.all(np.isfinite(e.cov))


# --- dropouts ---------------------------------------------------------------------------------------

DROPOUTS = {  # name: (deleted topics, duration [s])
    "pressure 0.5 s": ([TOPICS["pressure"]], 0.5),
    "pressure 2 s": ([TOPICS["pressure"]], 2.0),
    "pressure 10 s": ([TOPICS["pressure"]], 10.0),
    "imu 10 s": ([TOPICS["imu"], TOPICS["gyro"]], 10.0),
    "all 2 s": ([TOPICS[k] for k in ("pressure", "imu", "gyro", "valve")], 2.0),
}
STALE = {"pressure": TOPICS["pressure"], "imu": TOPICS["imu"], "gyro": TOPICS["gyro"]}


@pytest.fixture(scope="module")
def long_run():
    return sine_run(DROPOUT_START_S + 10.0 + AFTER_S)


def recovery_s(t, err, start_s, end_s) -> float:
    """Time after ``end_s`` from which the error stays within 1.5x its steady level (its 95th percentile
    over the 1.5 s before the dropout) plus 0.1 mm."""
    steady = np.percentile(err[(t > start_s - 1.5) & (t < start_s)], 95)
    after = t >= end_s
    above = np.flatnonzero(err[after] > 1.5 * steady + 0.1)
    return 0.0 if above.size == 0 else float(t[after][above[-1]] - end_s + (t[1] - t[0]))


@pytest.mark.parametrize("name", list(DROPOUTS))
def test_fixed_lag_runs_through_a_dropout(long_run, name):
    topics, duration = DROPOUTS[name]
    t_first = long_run.channels[TOPICS["pressure"]].sample_time_s[0]
    start, end = t_first + DROPOUT_START_S, t_first + DROPOUT_START_S + duration
    run = dataclasses.replace(long_run, channels=without(long_run.channels, topics, start, duration))
    est = fixed_lag.replay(run.channels, PARAMS)
    t = est.t_s
    assert np.all(np.isfinite(est.x)) and np.all(np.isfinite(est.cov)) and np.all(np.diff(t) > 0)
    assert est.extra["rebuilds"][-1] == 0
    # Cholesky after the first window; QR from when the pressure goes stale until a window after it is back
    # (the log's last pressure sample comes before its last tick: leave out its end).
    assert est.extra["handovers"][t < t[-1] - 0.2][-1] == (3 if TOPICS["pressure"] in topics else 1)
    for kind, topic in STALE.items():
        live = est.extra[f"{kind}_live"]
        inside = (t > start + 0.2) & (t < end)
        assert not live[inside].any() if topic in topics else live[inside].all(), kind
        assert live[(t > end + 0.3) & (t < t[-1] - 0.2)].all() and live[(t > start - 1.0) & (t < start)].all(), kind
    sd = np.sqrt(est.cov[:, 3, 3] + est.cov[:, 4, 4] + est.cov[:, 5, 5])
    before = sd[(t > start - 0.5) & (t < start)].mean()
    late_in = sd[(t > end - 0.1) & (t < end)].mean()
    assert late_in > 1.2 * before
    te, err = length_error_mm(est, run)
    rec = recovery_s(te, err, start, end)
    worst = err[(te > start) & (te < end)].max()
    print(f"{name}: sd {before * 1e3:.3f} -> {late_in * 1e3:.3f} mm, max error in {worst:.2f} mm, recovery {rec:.3f} s")
    assert rec < 1.0


def test_fixed_lag_starts_without_a_rebuild():
    run = sine_run(2.0, seed=1)
    rebuilds = [e.rebuilds for _, e, _ in fixed_lag.ticks(run.channels, PARAMS)]
    assert len(rebuilds) > 350 and max(rebuilds) == 0


def test_a_handover_between_factorizations_loses_nothing(short_run):
    """The window moved to a new smoother (as between QR and Cholesky) gives the same newest state and
    covariance, and the estimator goes on from it."""
    est = start_estimator(short_run)
    t0, dt = est.grid.t0_s, est.grid.dt_s
    streams = sorted(((s.arrival_time_s[i], s.sample_time_s[i], kind, v)
                      for kind in fixed_lag.ACCEPTED for s in [short_run.channels[TOPICS[kind]]]
                      for i, v in enumerate(fixed_lag.values_of(kind, s))), key=lambda e: e[0])
    i = 0
    for j in range(1, 300):
        t_now = t0 + j * dt
        while i < len(streams) and streams[i][0] <= t_now:
            est.push(streams[i][2], streams[i][1], streams[i][3])
            i += 1
        e = est.estimate(t_now)
        if j in (60, 250):  # on QR (the start-up) to Cholesky, and back
            handovers = est.handovers
            est._handover("CHOLESKY" if j == 60 else "QR")
            assert est.handovers == handovers + 1
            x_g = est.smoother.calculateEstimateVector(keys.S(est.k))
            sd = np.sqrt(np.diag(est.smoother.marginalCovariance(keys.S(est.k))[:9, :9])) * keys.SI_PER_GRAPH
            sd_before = np.sqrt(np.diag(e.cov))
            print(f"handover at tick {j}: x moves by {np.max(np.abs(keys.to_si(x_g) - e.x) / sd_before):.1e} sd, "
                  f"the sd by {np.max(np.abs(sd / sd_before - 1)):.1e} (relative)")
            assert np.max(np.abs(keys.to_si(x_g) - e.x) / sd_before) < 1e-6
            np.testing.assert_allclose(sd, sd_before, rtol=1e-6)
    assert e.rebuilds == 0 and all(e.live.values()) and np.all(np.isfinite(e.cov))


def test_a_wrong_chamber_mass_is_survived_with_finite_covariances():
    run = sine_run(20.0, seed=1)
    heavy = dataclasses.replace(PARAMS, chamber=dataclasses.replace(PARAMS.chamber, mass_kg=(1.37, 1.37, 1.37)))
    est = fixed_lag.replay(run.channels, heavy)
    assert np.all(np.isfinite(est.x)) and np.all(np.isfinite(est.cov))
    print(f"mass 1.37 kg: fixed-lag rebuilds {est.extra['rebuilds'][-1]:.0f}")
    batch, _ = smoother.smooth(Measurements.from_channels(run.channels, heavy), heavy)
    assert np.all(np.isfinite(batch.x)) and np.all(np.isfinite(batch.cov))


# --- time and garbage, every estimator ----------------------------------------------------------

UNIX_S = 1.765e9


def shifted(channels: dict, by_s: float) -> dict:
    return {name: Series(s.sample_time_s + by_s, s.arrival_time_s + by_s, s.fields) for name, s in channels.items()}


def all_estimates(channels: dict, p=PARAMS) -> dict:
    meas = Measurements.from_channels(channels, p)
    return {"batch": smoother.smooth(meas, p)[0], "ekf": ekf(meas, p), "fixed-lag": fixed_lag.replay(channels, p)}


def test_unix_time_gives_the_same_estimates(short_run):
    base = all_estimates(short_run.channels)
    unix = all_estimates(shifted(short_run.channels, UNIX_S))
    for method, est in unix.items():
        ref = base[method]
        assert np.all(np.diff(est.t_s) > 0) and len(est) == len(ref), method
        np.testing.assert_allclose(est.t_s - UNIX_S, ref.t_s, atol=1e-6, err_msg=method)
        # The log's times themselves are rounded to 0.24 us at 1.8e9 s: pressures and lengths agree to
        # ~1e-7 relative, the rates (which pass through zero) to ~1e-4 of their standard deviation.
        rel = float(np.max(np.abs(est.x[:, :6] - ref.x[:, :6]) / np.abs(ref.x[:, :6])))
        sd, sd_ref = np.sqrt(np.diagonal(est.cov, axis1=1, axis2=2)), np.sqrt(np.diagonal(ref.cov, axis1=1, axis2=2))
        rate_in_sd = float(np.max(np.abs(est.x[:, 6:] - ref.x[:, 6:]) / sd_ref[:, 6:]))
        rel_sd = float(np.max(np.abs(sd - sd_ref) / sd_ref))
        print(f"{method}: Unix time changes p, l by {rel:.1e} (relative), l' by {rate_in_sd:.1e} sd, "
              f"the sd by {rel_sd:.1e}")
        assert rel < 2e-6 and rate_in_sd < 1e-3 and rel_sd < 1e-4, method


def garbage(channels: dict) -> dict:
    """1e30 Pa, a zero and a negative pressure, two zero quaternions, stamps at 1e12 s and -5 s."""
    out = dict(channels)
    pr = out[TOPICS["pressure"]]
    p = pr.fields["chamber_pa"].copy()
    p[100:110, 0] = 1e30
    p[200, 1], p[201, 2] = 0.0, -3e4
    t, a = pr.sample_time_s.copy(), pr.arrival_time_s.copy()
    t[300], a[300] = 1e12, 1e12
    t[400] = -5.0
    out[TOPICS["pressure"]] = Series(t, a, pr.fields | {"chamber_pa": p})
    imu = out[TOPICS["imu"]]
    q = {k: v.copy() for k, v in imu.fields.items()}
    for axis in "xyzw":
        q[f"orientation.{axis}"][[10, 20]] = 0.0
    out[TOPICS["imu"]] = Series(imu.sample_time_s, imu.arrival_time_s, q)
    return out


def test_impossible_samples_are_rejected_and_counted_and_every_estimator_runs(short_run):
    channels = garbage(short_run.channels)
    rej = Measurements.from_channels(channels, PARAMS).rejected
    assert (rej["pressure"].implausible, rej["pressure"].out_of_span, rej["imu"].implausible) == (12, 2, 2)
    assert rej["pressure"].total == 14 and rej["gyro"].total == 0
    clean = all_estimates(short_run.channels)
    for method, est in all_estimates(channels).items():
        assert np.all(np.isfinite(est.x)) and np.all(np.isfinite(est.cov)), method
        assert len(est) == len(clean[method]) and np.all(np.abs(est.x[:, 3:6] - 0.15) < 0.1), method
        if method == "fixed-lag":
            assert est.extra["rejected_total"][-1] >= 16


def test_the_rebuild_cannot_fail_even_from_a_broken_last_estimate(short_run):
    est = start_estimator(short_run)
    t0, dt = est.grid.t0_s, est.grid.dt_s
    for j in range(1, 30):
        before = est.estimate(t0 + j * dt)
    # A last good covariance that overflowed and a propagated state that is NaN: the rebuild falls back
    # to finite priors and the last finite state.
    est._last_good = (est._last_good[0], np.full((15, 15), np.inf))
    est.smoother = FailingSmoother(est.smoother)
    est._predict = lambda s_g, u: np.full(15, np.nan)
    after = est.estimate(t0 + 30 * dt)
    del est._predict
    assert after.rebuilds == 1 and np.all(np.isfinite(after.x)) and np.all(np.isfinite(after.cov))
    assert np.allclose(after.x[3:6], before.x[3:6], atol=1e-3)
    for j in range(31, 60):
        e = est.estimate(t0 + j * dt)
    assert e.rebuilds == 1 and np.all(np.isfinite(e.x))


@pytest.mark.parametrize("estimator", [fixed_lag.FixedLagEstimator, EkfEstimator])
def test_a_bad_start_or_clock_is_one_clear_error(estimator):
    """The start is checked before anything is built, the time an estimate is asked for too."""
    p = params.default()
    x0 = np.concatenate([np.full(3, 1.5e5), chamber.static_length(np.full(3, 1.5e5), p), np.zeros(3)])
    for t0, x in ((0.0, x0[:8]), (float("nan"), x0), (0.0, np.r_[x0[:8], np.inf])):
        with pytest.raises(ValueError, match="starts at a finite time with a finite"):
            estimator(p, t0, x)
    est = estimator(p, 0.0, x0)
    with pytest.raises(fixed_lag.SampleError, match="must be finite"):
        est.estimate(float("nan"))


def test_an_admitted_sample_is_a_copy_of_the_callers_buffer():
    """Both estimators keep admitted samples until their next estimate: a loop reusing its buffer must not
    change them (estimation/online/stream.py ``SampleGate.admit``)."""
    p = params.default()
    gate = SampleGate(p, Grid(0.0, 1.0 / p.estimator.rate_hz), max_lead_s=p.estimator.lag_s)
    buf = np.full(3, 1.5e5)
    _, _, kept = gate.admit("pressure", 0.001, buf)
    buf[:] = 1.9e5
    np.testing.assert_array_equal(kept, 1.5e5)
