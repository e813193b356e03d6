"""The IMU as the ICM-20948 measures: the on-chip fusion (models/twin/imu.py) against the ``ahrs`` package
and a constructed case with a known answer, and the twin's accelerometer and fused orientation."""

import dataclasses
import math

import numpy as np
import pytest
from ahrs.filters import Mahony

from models import orientation, params, pcc
from models.twin import bench, scenarios
from models.twin.imu import OnChipFusion

NOMINAL = params.default()
RATE_HZ = 225.0


def with_imu(p=NOMINAL, **changes):
    return p.replace(sensors=dataclasses.replace(p.sensors, imu=dataclasses.replace(p.sensors.imu, **changes)))


def test_the_fusion_is_the_ahrs_packages_mahony_filter():
    rng = np.random.default_rng(0)
    n = 600
    gyro = rng.normal(0.0, 0.5, (n, 3))
    accel = np.array([0.0, 0.0, params.STANDARD_GRAVITY_M_S2]) + rng.normal(0.0, 2.0, (n, 3))
    bias0 = np.array([0.01, -0.02, 0.005])
    q = np.array([0.9, 0.1, -0.2, 0.3]) / np.linalg.norm([0.9, 0.1, -0.2, 0.3])
    fusion = OnChipFusion(np.arange(n) / RATE_HZ, q, bias0, 1.5, 0.3, RATE_HZ)
    fusion.advance(gyro[:250], accel[:250])  # in two batches: the state carries over
    fusion.advance(gyro[250:], accel[250:])
    reference = Mahony(frequency=RATE_HZ, k_P=1.5, k_I=0.3, b0=bias0.copy())
    expected = []
    for g, a in zip(gyro, accel, strict=True):
        q = reference.updateIMU(q, g, a)
        expected.append(q)
    np.testing.assert_allclose(fusion.quat, np.array(expected), atol=1e-12)


@pytest.mark.parametrize("accel_m_s2", [1.0, 3.0])
def test_a_still_sensor_under_constant_horizontal_acceleration_tilts_to_atan_a_over_g(accel_m_s2):
    """Level, not rotating, accelerated along its x axis: the specific force is (a, 0, g), and the filter
    takes it for gravity: its up axis R^T e_z turns to f / |f|, a tilt of atan(a / g) about y."""
    n = int(15.0 * RATE_HZ)  # 15 time constants at k_P = 1 (k_I = 0: with it the same end, ~1 / k_I later)
    bias = np.array([2e-3, -1e-3, 5e-4])  # the gyro reads its bias only; the filter knows it
    fusion = OnChipFusion(np.arange(n) / RATE_HZ, [1.0, 0.0, 0.0, 0.0], bias, 1.0, 0.0, RATE_HZ)
    fusion.advance(np.tile(bias, (n, 1)), np.tile([accel_m_s2, 0.0, params.STANDARD_GRAVITY_M_S2], (n, 1)))
    r = orientation.matrix_from_quat(np.roll(fusion.quat, -1, axis=-1))
    up = r[:, 2, :]  # R^T e_z, the filter's up in the sensor frame
    tilt = np.arccos(np.clip(up[:, 2], -1.0, 1.0))
    expected = math.atan2(accel_m_s2, params.STANDARD_GRAVITY_M_S2)
    assert tilt[-1] == pytest.approx(expected, abs=1e-4)
    np.testing.assert_allclose(up[-1], np.array([accel_m_s2, 0.0, params.STANDARD_GRAVITY_M_S2]) / math.hypot(
        accel_m_s2, params.STANDARD_GRAVITY_M_S2), atol=1e-4)
    one_tau = tilt[int(RATE_HZ)]  # after 1 s = 1 / k_P: about 1 - 1/e of the way (its lag)
    assert 0.5 * expected < one_tau < 0.75 * expected


def held(duration_s=1.0):
    """At rest: closed valves at the start's pressures (no regulator stirring the pressure noise in)."""
    return scenarios.from_toml(f'name = "held"\nduration_s = {duration_s}\ndrive = "valve"\n'
                               'initial_pressure_pa = [2.0e5, 1.4e5, 1.2e5]\n'
                               '[input_m2]\nsteps = [[0.0, 0.0, 0.0, 0.0]]\n', "held")


def test_at_rest_the_accelerometer_reads_g_up_plus_its_bias():
    p = with_imu(accel_noise_density_ug_sqrt_hz=0.0)
    run = bench.simulate(held(), p, seed=4)
    a = run.channels["/imu/accel"].vector("linear_acceleration_m_s2")
    tr = run.channels["/truth/state"]
    kappa = tr.fields["theta_rad"][-1] * np.array([np.cos(tr.fields["phi_rad"][-1]), np.sin(tr.fields["phi_rad"][-1])])
    imu_r_tip = orientation.imu_R_tip(run.truth_params.geometry)
    up_imu = imu_r_tip @ pcc.rotation(kappa)[2, :]
    assert np.linalg.norm(kappa) > 0.1  # bent, so the reading is not along the IMU's z
    bias = a[-1] - params.STANDARD_GRAVITY_M_S2 * up_imu
    limit = p.sensors.imu.accel_bias_mg * 1e-3 * params.STANDARD_GRAVITY_M_S2
    assert np.all(np.abs(bias) <= limit * 1.001) and np.abs(bias).max() > 0.1 * limit
    assert np.ptp(a[-20:], axis=0).max() < 1e-6  # still: constant


def test_the_fused_orientation_errs_while_the_tip_moves_and_the_same_seed_gives_the_same_log():
    runs = [bench.simulate("validation-sine", p, seed=s, duration_s=6.0)
            for p, s in ((NOMINAL, 3), (NOMINAL, 3), (NOMINAL, 4), (with_imu(fusion="none"), 3))]
    for topic in ("/imu/orientation", "/imu/accel"):
        for name, v in runs[0].channels[topic].fields.items():
            np.testing.assert_array_equal(v, runs[1].channels[topic].fields[name], err_msg=name)
        assert not np.array_equal(runs[0].channels[topic].fields[name], runs[2].channels[topic].fields[name])

    def tilt_error_deg(run):
        s, tr = run.channels["/imu/orientation"], run.channels["/truth/state"]
        up_meas = orientation.matrix_from_quat(s.vector("orientation"))[:, 2, :]
        k = tr.fields["theta_rad"][:, None] * np.stack([np.cos(tr.fields["phi_rad"]), np.sin(tr.fields["phi_rad"])], -1)
        k = np.stack([np.interp(s.sample_time_s, tr.sample_time_s, k[:, j]) for j in range(2)], -1)
        up_true = pcc.rotation(k)[:, 2, :] @ orientation.imu_R_tip(run.truth_params.geometry).T
        return np.degrees(np.arccos(np.clip(np.sum(up_meas * up_true, axis=1), -1.0, 1.0)))

    fused, white = tilt_error_deg(runs[0]), tilt_error_deg(runs[3])
    # the fusion's errors are slow (lag and accelerations), white noise's are not: sample-to-sample change
    assert np.median(np.abs(np.diff(fused))) < 0.3 * np.median(np.abs(np.diff(white)))
    assert fused.max() > 0.1


def test_model_equals_truth_gives_the_estimators_sensor_model():
    p = bench.with_model_equals_truth(with_imu(accel_noise_density_ug_sqrt_hz=0.0))
    loop = bench.BenchLoop(held(0.2), p, seed=2, duration_s=0.2)
    assert loop.fusion is None
    np.testing.assert_array_equal(loop.accel_bias, np.zeros(3))


def test_the_accelerometer_bias_is_the_parameters_known_one_plus_its_draw():
    known = (0.02, -0.01, 0.03)
    loop = bench.BenchLoop(held(0.2), with_imu(accel_bias_mg=0.0, accel_bias_m_s2=known), seed=2, duration_s=0.2)
    np.testing.assert_array_equal(loop.accel_bias, known)
    drawn = bench.BenchLoop(held(0.2), NOMINAL, seed=2, duration_s=0.2).accel_bias
    both = bench.BenchLoop(held(0.2), with_imu(accel_bias_m_s2=known), seed=2, duration_s=0.2).accel_bias
    np.testing.assert_allclose(both, drawn + known, atol=1e-15)
