import numpy as np
import pytest

from estimation.identify import mounting as identify
from estimation.factors.graph import MeasurementError, Measurements
from models import orientation, params
from models.twin import bench

PARAMS = params.default()


def rotation_angle_deg(a, b):
    r = a.T @ b
    return np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))


def test_identified_mounting_is_closer_to_the_truth():
    run = bench.simulate("identification", PARAMS, seed=1, duration_s=20.0)
    result = identify.identify_mounting(Measurements.from_channels(run.channels, PARAMS), PARAMS)
    truth = orientation.imu_R_tip(run.truth_params.geometry)
    before = rotation_angle_deg(orientation.imu_R_tip(PARAMS.geometry), truth)
    after = rotation_angle_deg(orientation.imu_R_tip(result.params.geometry), truth)
    assert before > 0.3  # the twin's mounting error for this seed
    assert after < 0.5 * before


def test_correction_round_trips_through_rpy():
    corr = np.radians([0.3, -0.2, 0.1])
    new = identify.with_mounting_correction(PARAMS, corr)
    expected = orientation.small_rotation(corr) @ orientation.imu_R_tip(PARAMS.geometry)
    np.testing.assert_allclose(orientation.imu_R_tip(new.geometry), expected, atol=1e-12)


def test_needs_the_imu():
    run = bench.simulate("identification", PARAMS, seed=1, duration_s=1.0)
    channels = {k: v for k, v in run.channels.items() if k != "/imu/gyro"}
    with pytest.raises(MeasurementError, match="/imu/gyro"):
        identify.identify_mounting(Measurements.from_channels(channels, PARAMS), PARAMS)
