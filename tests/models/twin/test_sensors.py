import dataclasses
import math

import numpy as np
import pytest

from models import orientation, params, pcc
from models.series import Series
from models.twin import sensors

P = params.default()
IMU, CAM, PRESSURE = P.sensors.imu, P.sensors.camera, P.sensors.pressure


def rng(seed=0):
    return np.random.default_rng(seed)


def test_sample_times_cover_the_duration_on_the_clock():
    t = sensors.sample_times(2.0, 40.0)
    assert t.size == 81 and t[0] == 0.0 and t[-1] == pytest.approx(2.0)
    t = sensors.sample_times(2.0, 40.0, phase_s=0.01)
    assert t.size == 80 and t[0] == 0.01 and t[-1] <= 2.0
    np.testing.assert_allclose(np.diff(t), 0.025)


def test_arrival_times_are_late_within_the_jitter_and_in_order():
    t = sensors.sample_times(100.0, 200.0)
    arrival = sensors.arrival_times(t, 0.015, 0.003, rng())
    delay = arrival - t
    assert np.all(np.diff(arrival) >= 0.0)
    assert delay.min() >= 0.012 - 1e-12 and delay.max() <= 0.018 + 1e-12
    assert abs(delay.mean() - 0.015) < 1e-4 and abs(delay.std() - 0.003 / math.sqrt(3)) < 1e-4
    np.testing.assert_array_equal(sensors.arrival_times(t, 0.01, 0.0, rng()), t + 0.01)
    # A jitter larger than the period would reorder samples: arrivals are held in order instead.
    arrival = sensors.arrival_times(t, 0.02, 0.02, rng())
    assert np.all(np.diff(arrival) >= 0.0) and np.all(arrival >= t)


def test_random_walk_variance_grows_linearly():
    walks = sensors.random_walk(201, 0.01, 0.5, rng(), start=1.0, dims=4000)
    assert walks.shape == (201, 4000)
    np.testing.assert_array_equal(walks[0], 1.0)
    np.testing.assert_allclose(walks[-1].var(), 0.25 * 2.0, rtol=0.06)
    np.testing.assert_allclose(walks[100].var(), 0.25 * 1.0, rtol=0.06)


def test_remove_windows_drops_exactly_the_half_open_windows():
    t = np.arange(0.0, 1.0, 0.1)
    s = Series(t, t + 0.5, {"v": np.arange(t.size)})
    out = sensors.remove_windows(s, [(0.2, 0.4), (0.75, math.inf)])
    np.testing.assert_array_equal(out.fields["v"], [0, 1, 4, 5, 6, 7])
    np.testing.assert_array_equal(out.arrival_time_s, t[[0, 1, 4, 5, 6, 7]] + 0.5)


def test_pressure_adds_the_noise_to_every_sensor():
    t = sensors.sample_times(10.0, 1000.0)
    truth = np.full((t.size, 3), 2.0e5)
    noise = sensors.draw_pressure_noise(t.size, PRESSURE, rng())
    s = sensors.pressure(t, truth, noise, P.gas, PRESSURE)
    np.testing.assert_array_equal(s.fields["chamber_pa"], truth + noise[:, :3])
    np.testing.assert_array_equal(s.fields["supply_pa"], P.gas.supply_pa + noise[:, 3])
    np.testing.assert_array_equal(s.fields["atmosphere_pa"], P.gas.atmosphere_pa + noise[:, 4])
    np.testing.assert_allclose(noise.std(axis=0), PRESSURE.noise_pa, rtol=0.03)
    np.testing.assert_array_equal(s.arrival_time_s, t + PRESSURE.latency_s)


def test_imu_orientation_without_noise_is_yawed_pcc_rotation_times_mounting():
    imu = dataclasses.replace(IMU, orientation_noise_deg=0.0)
    t = np.arange(50) / 40.0
    kappa = rng().normal(0.0, 0.4, (t.size, 2))
    base_r_tip = pcc.rotation(kappa)
    imu_r_tip = orientation.rpy_matrix(0.02, -0.01, 0.5)
    yaw = rng(1).uniform(-3, 3, t.size)
    s = sensors.imu_orientation(t, base_r_tip, imu_r_tip, yaw, imu, rng())
    world_r_imu = orientation.matrix_from_quat(s.vector("orientation"))
    np.testing.assert_allclose(world_r_imu @ imu_r_tip, orientation.rot_z(yaw) @ base_r_tip, atol=1e-12)
    assert np.all(s.arrival_time_s >= t)


def test_imu_orientation_noise_is_a_small_rotation_of_the_given_size():
    t = np.arange(20000) / 40.0
    eye = np.broadcast_to(np.eye(3), (t.size, 3, 3))
    s = sensors.imu_orientation(t, eye, np.eye(3), np.zeros(t.size), IMU, rng())
    q = s.vector("orientation")
    rotvec = 2.0 * q[:, :3]  # small angles: q ~ (w/2, 1)
    np.testing.assert_allclose(rotvec.std(axis=0), math.radians(IMU.orientation_noise_deg), rtol=0.03)


def test_gyro_is_the_rate_in_the_imu_frame_plus_bias_and_noise():
    t = np.arange(20000) / 200.0
    omega_tip = rng().normal(0.0, 1.0, (t.size, 3))
    imu_r_tip = orientation.rpy_matrix(0.3, -0.2, 1.0)
    bias = np.tile([0.01, -0.02, 0.005], (t.size, 1))
    quiet = dataclasses.replace(IMU, gyro_noise_density_deg_s_sqrt_hz=0.0)
    s = sensors.gyro(t, omega_tip, imu_r_tip, bias, quiet, rng())
    expected = np.einsum("ij,nj->ni", imu_r_tip, omega_tip) + bias
    np.testing.assert_allclose(s.vector("angular_velocity_rad_s"), expected, atol=1e-14)
    noisy = sensors.gyro(t, omega_tip, imu_r_tip, bias, IMU, rng())
    residual = noisy.vector("angular_velocity_rad_s") - expected
    np.testing.assert_allclose(residual.std(axis=0), IMU.gyro_noise_rad_s, rtol=0.03)
    assert IMU.gyro_noise_rad_s == pytest.approx(math.radians(0.015) * math.sqrt(100.0))


def test_gyro_bias_starts_inside_its_bound_and_walks():
    b = sensors.gyro_bias(100001, 0.001, IMU, rng())
    assert np.all(np.abs(b[0]) <= math.radians(IMU.gyro_bias_deg_s))
    steps = np.diff(b, axis=0)
    np.testing.assert_allclose(steps.std(axis=0), math.radians(IMU.gyro_bias_walk_deg_s_sqrt_s) * math.sqrt(0.001),
                               rtol=0.03)
    np.testing.assert_array_equal(sensors.gyro_bias(10, 0.001, IMU, rng(), enabled=False), 0.0)


def test_occlusions_have_the_configured_rate_and_length():
    cam = dataclasses.replace(CAM, dropout_rate_hz=0.5, dropout_duration_s=0.2)
    windows = np.array(sensors.occlusions(20000.0, cam, rng()))
    lengths = windows[:, 1] - windows[:, 0]
    gaps = windows[1:, 0] - windows[:-1, 1]
    assert np.all(gaps > 0.0)
    np.testing.assert_allclose(lengths.mean(), 0.2, rtol=0.05)
    np.testing.assert_allclose(gaps.mean(), 1.0 / 0.5, rtol=0.05)
    assert sensors.occlusions(100.0, dataclasses.replace(cam, dropout_rate_hz=0.0), rng()) == []


def test_camera_marker_adds_noise_and_drops_the_occluded_samples():
    t = sensors.sample_times(600.0, 100.0)
    truth = np.tile([0.01, -0.02, 0.15], (t.size, 1))
    s = sensors.camera_marker(t, truth, CAM, rng())
    windows = sensors.occlusions(float(t[-1]), CAM, rng_after_noise(t.size))
    occluded = np.zeros(t.size, bool)
    for a, b in windows:
        occluded |= (t >= a) & (t < b)
    np.testing.assert_array_equal(s.sample_time_s, t[~occluded])
    assert occluded.any()
    np.testing.assert_allclose((s.vector("position_m") - truth[~occluded]).std(axis=0), CAM.noise_m, rtol=0.03)
    np.testing.assert_array_equal(s.arrival_time_s, s.sample_time_s + CAM.latency_s)


def rng_after_noise(n):
    """The generator of the camera test after camera_marker's noise draw (the occlusions come next)."""
    g = rng()
    g.normal(0.0, CAM.noise_m, (n, 3))
    return g


def test_rows_matmul_gives_each_row_the_same_bits_in_any_batch():
    rows = rng().normal(size=(257, 3))
    matrix = orientation.rpy_matrix(0.3, -0.2, 1.0).T
    whole = sensors.rows_matmul(rows, matrix)
    np.testing.assert_array_equal(whole, rows @ matrix)
    for size in (1, 2, 3, 5):
        parts = np.concatenate([sensors.rows_matmul(rows[i:i + size], matrix) for i in range(0, len(rows), size)])
        np.testing.assert_array_equal(parts, whole)


def test_the_sensor_fields_are_pure_functions_of_the_truth_and_the_draws():
    t = sensors.sample_times(1.0, 200.0, phase_s=0.002)
    omega = rng(1).normal(size=(t.size, 3))
    bias = rng(2).normal(size=(t.size, 3))
    noise, arrival = sensors.draw_gyro(t, IMU, rng())
    series = sensors.gyro(t, omega, np.eye(3), bias, IMU, rng())
    np.testing.assert_array_equal(series.arrival_time_s, arrival)
    in_parts = [sensors.gyro_fields(omega[i:i + 7], np.eye(3), bias[i:i + 7], noise[i:i + 7])
                for i in range(0, t.size, 7)]
    for name, values in series.fields.items():
        np.testing.assert_array_equal(np.concatenate([p[name] for p in in_parts]), values)
