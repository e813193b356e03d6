"""The bench's sensors: sample clocks, noise, bias, latency and dropouts (design 4.2).

Each sensor is split in two: ``draw_*`` makes every random draw of a run up front (noise, arrival
jitter, occlusions; from the ``numpy.random.Generator`` the caller passes), and ``*_fields`` is a pure
function of the truth at the sample times and those draws, giving the field names of the log schema
(design 6, logs/README.md). The twin's whole-run sampling and the steppable plant (models/twin/plant.py)
apply the same pure functions, the one to all samples at once, the other per batch as the samples
arrive, so both give the same numbers. The functions named after a sensor (``imu_orientation``, ...)
do both at once and return a :class:`~models.series.Series`. Times are float seconds;
``arrival = sample + latency``.

- pressure: 3 chambers + supply + atmosphere, white noise, fixed latency (one EtherCAT cycle);
- IMU orientation with ``fusion = "none"``: ``world_R_imu = Rz(yaw) base_R_tip tip_R_imu Exp(n)`` with a
  gravity-aligned world whose yaw is a drifting magnetic heading, noise ``n`` a small rotation;
- IMU orientation with the on-chip fusion (``fusion = "mahony"``, the default): ``world_R_imu = Rz(yaw)
  base_R_imu_fused``, the 6-axis filter of models/twin/imu.py run on the raw gyro and accelerometer at
  ``fusion_rate_hz`` (its own noise draws), its latest output at each 40 Hz sample; the noise rotation
  ``Exp(n)`` is the estimators' sensor model, used with ``fusion = "none"`` only;
- gyro: ``imu_R_tip omega_tip + bias + n`` in the IMU frame (Eq. 48 mounting);
- accelerometer: the specific force ``imu_R_tip base_R_tip^T (a + g0 e_z)`` (models/imu.py) ``+ bias + n``,
  bias constant per axis (a calibrated offset), sampled with the gyro (same packet, same arrivals);
- camera: ``cam_p_marker + n`` (Eq. 45-46) with occlusion dropouts (Poisson starts, exponential lengths);
- the IMU's two channels travel the same bus: latency ``latency_s`` with uniform jitter
  ``+-latency_jitter_s``, arrivals kept in order (a later sample never overtakes an earlier one).
"""

from __future__ import annotations

import math

import numpy as np

from models import orientation
from models.params import STANDARD_GRAVITY_M_S2, Camera, Gas, Imu, PressureSensor
from models.series import Series

_AXES = ("x", "y", "z")


def sample_times(duration_s: float, rate_hz: float, phase_s: float = 0.0) -> np.ndarray:
    """Sample clock ``phase_s + k / rate_hz`` for every k with a time in ``[0, duration_s]`` [s]."""
    n = int(math.floor((duration_s - phase_s) * rate_hz + 1e-9)) + 1
    return phase_s + np.arange(max(n, 0)) / rate_hz


def arrival_times(sample_time_s, latency_s: float, jitter_s: float, rng: np.random.Generator) -> np.ndarray:
    """Arrival times [s]: ``sample + latency + U(-jitter, +jitter)``, never before the sample, in order."""
    t = np.asarray(sample_time_s, dtype=float)
    delay = latency_s + (rng.uniform(-jitter_s, jitter_s, t.shape) if jitter_s > 0 else 0.0)
    return np.maximum.accumulate(t + np.maximum(delay, 0.0))


def random_walk(n: int, dt_s: float, sigma_per_sqrt_s: float, rng: np.random.Generator,
                start=0.0, dims: int | None = None) -> np.ndarray:
    """Brownian path of ``n`` samples ``dt_s`` apart, increments ``N(0, sigma^2 dt)``: (n,) or (n, dims)."""
    shape = (n,) if dims is None else (n, dims)
    steps = rng.normal(0.0, sigma_per_sqrt_s * math.sqrt(dt_s), shape)
    steps[0] = 0.0
    return np.asarray(start) + np.cumsum(steps, axis=0)


def rows_matmul(rows, matrix) -> np.ndarray:
    """``rows @ matrix`` for rows (N, k), the same bits for every N: numpy hands a single row to BLAS
    gemv, whose rounding differs from gemm's, so one row is multiplied as two."""
    rows = np.asarray(rows, dtype=float)
    if rows.shape[0] == 1:
        return (np.concatenate([rows, rows]) @ matrix)[:1]
    return rows @ matrix


def vector_fields(prefix: str, values) -> dict[str, np.ndarray]:
    """``{prefix.x: .., prefix.y: .., prefix.z: ..}`` from (N, 3) values."""
    values = np.asarray(values, dtype=float)
    return {f"{prefix}.{a}": values[:, i] for i, a in enumerate(_AXES)}


def outside_windows(sample_time_s, windows) -> np.ndarray:
    """Boolean mask (N,): the sample times in none of the ``[start, end)`` windows."""
    t = np.asarray(sample_time_s, dtype=float)
    keep = np.ones(t.shape, dtype=bool)
    for start, end in windows:
        keep &= ~((t >= start) & (t < end))
    return keep


def remove_windows(series: Series, windows) -> Series:
    """The samples whose sample time is in none of the ``[start, end)`` windows."""
    return series.select(outside_windows(series.sample_time_s, windows))


# --- pressure and valve command: the bench computer's 1 kHz loop -------------------------------------


def draw_pressure_noise(n: int, sensor: PressureSensor, rng: np.random.Generator) -> np.ndarray:
    """White noise [Pa] (n, 5) for the 5 pressure sensors: chambers 1-3, supply, atmosphere."""
    return rng.normal(0.0, sensor.noise_pa, (n, 5))


def pressure_fields(chamber_pa, noise_pa, gas: Gas, supply_pa=None) -> dict[str, np.ndarray]:
    """``/bench/pressure`` fields: chambers (N, 3), supply and atmosphere (N,) [Pa absolute] plus
    ``noise_pa`` (N, 5). The supply is ``gas.supply_pa`` unless ``supply_pa`` (N,) gives it per sample
    (a supply pressure drop); the atmosphere is constant."""
    noise = np.asarray(noise_pa, dtype=float)
    supply = gas.supply_pa if supply_pa is None else np.asarray(supply_pa, dtype=float)
    return {"chamber_pa": np.asarray(chamber_pa, dtype=float) + noise[:, :3],
            "supply_pa": supply + noise[:, 3],
            "atmosphere_pa": gas.atmosphere_pa + noise[:, 4]}


def pressure(sample_time_s, chamber_pa, noise_pa, gas: Gas, sensor: PressureSensor) -> Series:
    """``/bench/pressure`` (:func:`pressure_fields`) with the fixed latency ``sensor.latency_s``."""
    t = np.asarray(sample_time_s, dtype=float)
    return Series(t, t + sensor.latency_s, pressure_fields(chamber_pa, noise_pa, gas))


def valve_command_fields(input_m2, voltage_v) -> dict[str, np.ndarray]:
    """``/bench/valve_command`` fields: the commanded input u [m^2] (N, 3) and the valve voltage [V] (N, 3)."""
    return {"input_m2": np.asarray(input_m2, dtype=float), "voltage_v": np.asarray(voltage_v, dtype=float)}


# --- IMU ----------------------------------------------------------------------------------------------


def draw_imu_orientation(sample_time_s, imu: Imu, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The draws of ``/imu/orientation``: the noise rotations ``Exp(n)`` (N, 3, 3), n ~ N(0,
    orientation_noise_deg^2) per IMU axis, then the arrival times (N,) [s] (latency with jitter)."""
    t = np.asarray(sample_time_s, dtype=float)
    noise = orientation.small_rotation(rng.normal(0.0, math.radians(imu.orientation_noise_deg), (t.size, 3)))
    return noise, arrival_times(t, imu.latency_s, imu.latency_jitter_s, rng)


def imu_orientation_fields(base_R_tip, imu_R_tip, yaw_rad, noise_rotation) -> dict[str, np.ndarray]:
    """``/imu/orientation`` fields: ``world_R_imu`` as a quaternion (x, y, z, w).

    ``world_R_imu = Rz(yaw) base_R_tip imu_R_tip^T Exp(n)`` (Eq. 48-49: ``world_R_tip = world_R_imu
    imu_R_tip``). base_R_tip (N, 3, 3); imu_R_tip (3, 3) the true mounting; yaw_rad (N,) the heading of
    the base in the magnetic world frame; noise_rotation (N, 3, 3) from :func:`draw_imu_orientation`.
    """
    return fused_orientation_fields(np.asarray(base_R_tip) @ np.asarray(imu_R_tip).T @ noise_rotation, yaw_rad)


def fused_orientation_fields(base_R_imu, yaw_rad) -> dict[str, np.ndarray]:
    """``/imu/orientation`` fields ``world_R_imu = Rz(yaw) base_R_imu`` as a quaternion (x, y, z, w), for
    base_R_imu (N, 3, 3) (the fusion's estimate, or the truth with noise) and the heading yaw_rad (N,)."""
    quat = orientation.quat_from_matrix(orientation.rot_z(yaw_rad) @ np.asarray(base_R_imu))
    return {f"orientation.{a}": quat[:, i] for i, a in enumerate(("x", "y", "z", "w"))}


def imu_orientation(sample_time_s, base_R_tip, imu_R_tip, yaw_rad, imu: Imu, rng: np.random.Generator) -> Series:
    """``/imu/orientation`` (:func:`imu_orientation_fields`) with the draws of :func:`draw_imu_orientation`."""
    noise, arrival = draw_imu_orientation(sample_time_s, imu, rng)
    return Series(sample_time_s, arrival, imu_orientation_fields(base_R_tip, imu_R_tip, yaw_rad, noise))


def draw_gyro(sample_time_s, imu: Imu, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The draws of ``/imu/gyro``: white noise (N, 3) [rad/s] with the standard deviation
    ``imu.gyro_noise_rad_s`` (density times sqrt(rate / 2)), then the arrival times (N,) [s]."""
    t = np.asarray(sample_time_s, dtype=float)
    noise = rng.normal(0.0, imu.gyro_noise_rad_s, (t.size, 3))
    return noise, arrival_times(t, imu.latency_s, imu.latency_jitter_s, rng)


def gyro_fields(omega_tip_rad_s, imu_R_tip, bias_rad_s, noise_rad_s) -> dict[str, np.ndarray]:
    """``/imu/gyro`` fields: ``imu_R_tip omega_tip + bias + n`` [rad/s] in the IMU frame.

    omega_tip_rad_s (N, 3): angular velocity of (CF)1 in (CF)1; bias_rad_s (N, 3); noise_rad_s (N, 3)
    from :func:`draw_gyro`.
    """
    return vector_fields("angular_velocity_rad_s", gyro_reading(omega_tip_rad_s, imu_R_tip, bias_rad_s, noise_rad_s))


def gyro_reading(omega_tip_rad_s, imu_R_tip, bias_rad_s, noise_rad_s) -> np.ndarray:
    """The gyro's reading ``imu_R_tip omega_tip + bias + n`` (N, 3) [rad/s] (:func:`gyro_fields`)."""
    omega = rows_matmul(omega_tip_rad_s, np.asarray(imu_R_tip).T)
    return omega + np.asarray(bias_rad_s, dtype=float) + noise_rad_s


def gyro(sample_time_s, omega_tip_rad_s, imu_R_tip, bias_rad_s, imu: Imu, rng: np.random.Generator) -> Series:
    """``/imu/gyro`` (:func:`gyro_fields`) with the draws of :func:`draw_gyro`."""
    noise, arrival = draw_gyro(sample_time_s, imu, rng)
    return Series(sample_time_s, arrival, gyro_fields(omega_tip_rad_s, imu_R_tip, bias_rad_s, noise))


def gyro_bias(n: int, dt_s: float, imu: Imu, rng: np.random.Generator, enabled: bool = True) -> np.ndarray:
    """Gyro bias [rad/s] (n, 3) on a clock of step ``dt_s``: uniform within ``+-gyro_bias_deg_s`` per axis,
    then a random walk ``gyro_bias_walk_deg_s_sqrt_s``. All zero if not ``enabled`` (model = truth)."""
    if not enabled:
        return np.zeros((n, 3))
    start = rng.uniform(-1.0, 1.0, 3) * math.radians(imu.gyro_bias_deg_s)
    return random_walk(n, dt_s, math.radians(imu.gyro_bias_walk_deg_s_sqrt_s), rng, start, dims=3)


def draw_accel(n: int, imu: Imu, rng: np.random.Generator, enabled: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """The draws of ``/imu/accel``: the bias (3,) [m/s^2], ``accel_bias_m_s2`` plus a draw uniform within
    ``+-accel_bias_mg`` per axis (zero if not ``enabled``: model = truth), then white noise (n, 3) [m/s^2] at
    ``gyro_rate_hz``."""
    bias = np.asarray(imu.accel_bias_m_s2, dtype=float) \
        + rng.uniform(-1.0, 1.0, 3) * imu.accel_bias_mg * 1e-3 * STANDARD_GRAVITY_M_S2
    noise = rng.normal(0.0, imu.accel_noise_at(imu.gyro_rate_hz), (n, 3))
    return (bias if enabled else np.zeros(3)), noise


def accel_fields(specific_force_m_s2, bias_m_s2, noise_m_s2) -> dict[str, np.ndarray]:
    """``/imu/accel`` fields: the specific force (N, 3) [m/s^2] in the IMU frame (models/imu.py) plus the
    bias (3,) and the noise (N, 3) of :func:`draw_accel`."""
    return vector_fields("linear_acceleration_m_s2", np.asarray(specific_force_m_s2, dtype=float)
                         + np.asarray(bias_m_s2, dtype=float) + noise_m_s2)


def draw_fusion_noise(n: int, imu: Imu, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The white noise of the raw gyro [rad/s] and accelerometer [m/s^2] samples (n, 3) each that the
    on-chip fusion reads at ``fusion_rate_hz`` (drawn apart from the 200 Hz channels': the chip reads its
    sensors at its own rate)."""
    return (rng.normal(0.0, imu.gyro_noise_at(imu.fusion_rate_hz), (n, 3)),
            rng.normal(0.0, imu.accel_noise_at(imu.fusion_rate_hz), (n, 3)))


# --- camera -------------------------------------------------------------------------------------------


def occlusions(duration_s: float, camera: Camera, rng: np.random.Generator) -> list[tuple[float, float]]:
    """Occlusion windows ``[start, end)`` [s]: Poisson starts at ``dropout_rate_hz``, exponential lengths
    with mean ``dropout_duration_s``."""
    windows: list[tuple[float, float]] = []
    if camera.dropout_rate_hz <= 0.0 or camera.dropout_duration_s <= 0.0:
        return windows
    t = rng.exponential(1.0 / camera.dropout_rate_hz)
    while t < duration_s:
        length = rng.exponential(camera.dropout_duration_s)
        windows.append((t, t + length))
        t += length + rng.exponential(1.0 / camera.dropout_rate_hz)
    return windows


def draw_camera(sample_time_s, camera: Camera, rng: np.random.Generator) -> tuple[np.ndarray, list]:
    """The draws of ``/camera/marker``: white noise (N, 3) [m] of ``noise_m`` per axis, then the
    occlusion windows (:func:`occlusions`) up to the last sample time."""
    t = np.asarray(sample_time_s, dtype=float)
    noise = rng.normal(0.0, camera.noise_m, (t.size, 3))
    return noise, occlusions(float(t[-1]) if t.size else 0.0, camera, rng)


def camera_fields(cam_p_marker, noise_m) -> dict[str, np.ndarray]:
    """``/camera/marker`` fields: ``cam_p_marker`` [m] (N, 3) plus the noise of :func:`draw_camera`."""
    return vector_fields("position_m", np.asarray(cam_p_marker, dtype=float) + noise_m)


def camera_marker(sample_time_s, cam_p_marker, camera: Camera, rng: np.random.Generator) -> Series:
    """``/camera/marker`` (:func:`camera_fields`), latency ``camera.latency_s``, the occluded samples removed."""
    t = np.asarray(sample_time_s, dtype=float)
    noise, windows = draw_camera(t, camera, rng)
    return remove_windows(Series(t, t + camera.latency_s, camera_fields(cam_p_marker, noise)), windows)
