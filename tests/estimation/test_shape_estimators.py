"""The two-piece shape (``--shape two-piece``) in the batch and fixed-lag estimators, on short twin runs: it runs,
carries c, reduces to PCC where the statics gain is 0, and its estimate reads back with its marker."""

import dataclasses

import numpy as np
import pytest

from estimation.estimate import SHAPE_EXTRA, Estimate
from estimation.factors.graph import GraphBuilder, Measurements
from estimation.online import fixed_lag
from estimation.solvers import smoother
from models import params
from models.twin import bench, scenarios

PARAMS = params.default()
IDEAL = bench.with_model_equals_truth(PARAMS)
NO_SAG = IDEAL.replace(estimator=dataclasses.replace(IDEAL.estimator, shape_statics_gain=0.0))


@pytest.fixture(scope="module")
def run():
    sc = dataclasses.replace(scenarios.load("validation-sine"), duration_s=2.0)
    return bench.simulate(sc, IDEAL, seed=3)


def _marker_error_mm(est, run, skip_s=0.5):
    """Mean marker error [mm] against the twin's noise-free truth marker, after ``skip_s``."""
    truth = run.channels["/truth/state"]
    t = truth.sample_time_s
    ok = (t > est.t_s[0] + skip_s) & (t < est.t_s[-1])
    p = est.marker_with_covariance(IDEAL)[0]
    pi = np.column_stack([np.interp(t[ok], est.t_s, p[:, i]) for i in range(3)])
    return float(np.linalg.norm(pi - truth.vector("marker_position_m")[ok], axis=1).mean() * 1e3)


def test_the_two_piece_batch_without_sag_is_as_good_as_the_pcc_batch(run):
    """On the PCC twin (the gain identified at 0) the shape state stays near 0 and the marker is as good as PCC's."""
    meas = Measurements.from_channels(run.channels, NO_SAG)
    pcc_est, _ = smoother.smooth(meas, NO_SAG, smoother.SmootherOptions(covariance=False, solver="gtsam"))
    two, _ = smoother.smooth(meas, NO_SAG, smoother.SmootherOptions(covariance=False, shape="two-piece"))
    c = two.shape_coordinates()
    assert c is not None and c.shape == (len(two), 1, 2)
    pcc_mm, two_mm = _marker_error_mm(pcc_est, run), _marker_error_mm(two, run)
    print(f"c rms {np.sqrt(np.mean(c**2)):.4f} rad; marker vs truth: pcc {pcc_mm:.4f} mm, two-piece {two_mm:.4f} mm")
    assert np.sqrt(np.mean(c**2)) < 0.01  # rad: the prior holds it near 0 (the IMU sees c at second order)
    assert two_mm < 1.05 * pcc_mm + 0.01


def test_the_two_piece_batch_follows_the_statics_and_reads_back(run):
    meas = Measurements.from_channels(run.channels, IDEAL)
    est, _ = smoother.smooth(meas, IDEAL, smoother.SmootherOptions(shape="two-piece"))
    builder = GraphBuilder(IDEAL, est.t_s[0], shape="two-piece")
    from estimation.factors import keys

    statics = builder.shape_guess(keys.from_si(est.x)) * keys.RAD_PER_UNIT
    c = est.shape_coordinates()[:, 0]
    assert np.abs(statics).max() > 2e-3  # the sine bends it: the statics sag by mrad
    assert np.abs(c - statics).max() < 0.5 * np.abs(statics).max()  # nothing else sees c: the prior's
    back = Estimate.from_series("batch", est.to_series(IDEAL))
    np.testing.assert_allclose(back.shape_coordinates(), est.shape_coordinates())
    np.testing.assert_allclose(back.marker_with_covariance(IDEAL)[0], est.marker_with_covariance(IDEAL)[0])
    with pytest.raises(ValueError, match="tilt IMU factor only"):
        smoother.smooth(meas, IDEAL, smoother.SmootherOptions(shape="two-piece", imu_model="gamma"))


def test_the_two_piece_fixed_lag_runs_and_carries_c(run):
    est = fixed_lag.replay(run.channels, IDEAL, shape="two-piece")
    c = est.extra[SHAPE_EXTRA]
    assert c.shape == (len(est), 2) and np.all(np.isfinite(c)) and np.all(np.isfinite(est.x))
    assert est.extra["rebuilds"][-1] == 0
    pcc_est = fixed_lag.replay(run.channels, IDEAL)
    assert SHAPE_EXTRA not in pcc_est.extra
    # The lengths barely depend on the shape (the IMU sees c at second order): measured 0.074 mm from PCC's.
    assert np.abs(est.length_m - pcc_est.length_m)[len(est) // 2:].max() < 1.5e-4
