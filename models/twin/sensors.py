"""The bench's sensors: sample clocks, noise, bias, latency and dropouts (design 4.2).

Each function turns truth values at the sensor's sample times into a :class:`~models.series.Series`
with the field names of the log schema (design 6, logs/README.md). Every random draw comes from the
``numpy.random.Generator`` the caller passes. Times are float seconds; ``arrival = sample + latency``.

- pressure: 3 chambers + supply + atmosphere, white noise, fixed latency (one EtherCAT cycle);
- IMU orientation (on-chip fusion): ``world_R_imu = Rz(yaw) base_R_tip tip_R_imu Exp(n)`` with a
  gravity-aligned world whose yaw is a drifting magnetic heading, noise ``n`` a small rotation;
- gyro: ``imu_R_tip omega_tip + bias + n`` in the IMU frame (Eq. 48 mounting);
- camera: ``cam_p_marker + n`` (Eq. 45-46) with occlusion dropouts (Poisson starts, exponential lengths);
- the IMU's two channels travel the same bus: latency ``latency_s`` with uniform jitter
  ``+-latency_jitter_s``, arrivals kept in order (a later sample never overtakes an earlier one).
"""

from __future__ import annotations

import math

import numpy as np

from models import orientation
from models.params import Camera, Gas, Imu, PressureSensor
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


def vector_fields(prefix: str, values) -> dict[str, np.ndarray]:
    """``{prefix.x: .., prefix.y: .., prefix.z: ..}`` from (N, 3) values."""
    values = np.asarray(values, dtype=float)
    return {f"{prefix}.{a}": values[:, i] for i, a in enumerate(_AXES)}


def remove_windows(series: Series, windows) -> Series:
    """The samples whose sample time is in none of the ``[start, end)`` windows."""
    keep = np.ones(len(series), dtype=bool)
    for start, end in windows:
        keep &= ~((series.sample_time_s >= start) & (series.sample_time_s < end))
    return series.select(keep)


# --- pressure and valve command: the bench computer's 1 kHz loop -------------------------------------


def draw_pressure_noise(n: int, sensor: PressureSensor, rng: np.random.Generator) -> np.ndarray:
    """White noise [Pa] (n, 5) for the 5 pressure sensors: chambers 1-3, supply, atmosphere."""
    return rng.normal(0.0, sensor.noise_pa, (n, 5))


def pressure(sample_time_s, chamber_pa, noise_pa, gas: Gas, sensor: PressureSensor) -> Series:
    """``/bench/pressure``: chambers (N, 3), supply and atmosphere (N,) [Pa absolute] plus ``noise_pa`` (N, 5).

    The supply and the atmosphere are constant in the twin (``gas``); latency is fixed (``latency_s``).
    """
    t = np.asarray(sample_time_s, dtype=float)
    noise = np.asarray(noise_pa, dtype=float)
    return Series(t, t + sensor.latency_s, {
        "chamber_pa": np.asarray(chamber_pa, dtype=float) + noise[:, :3],
        "supply_pa": gas.supply_pa + noise[:, 3],
        "atmosphere_pa": gas.atmosphere_pa + noise[:, 4],
    })


def valve_command(sample_time_s, input_m2, voltage_v) -> Series:
    """``/bench/valve_command``: the commanded input u [m^2] (N, 3) and the valve voltage [V] (N, 3)."""
    t = np.asarray(sample_time_s, dtype=float)
    return Series(t, t.copy(), {"input_m2": np.asarray(input_m2, dtype=float),
                                "voltage_v": np.asarray(voltage_v, dtype=float)})


# --- IMU ----------------------------------------------------------------------------------------------


def imu_orientation(sample_time_s, base_R_tip, imu_R_tip, yaw_rad, imu: Imu, rng: np.random.Generator) -> Series:
    """``/imu/orientation``: ``world_R_imu`` as a quaternion (x, y, z, w).

    ``world_R_imu = Rz(yaw) base_R_tip imu_R_tip^T Exp(n)``, n ~ N(0, orientation_noise_deg^2) per IMU
    axis (Eq. 48-49: ``world_R_tip = world_R_imu imu_R_tip``). base_R_tip (N, 3, 3); imu_R_tip (3, 3)
    the true mounting; yaw_rad (N,) the heading of the base in the magnetic world frame.
    """
    t = np.asarray(sample_time_s, dtype=float)
    noise = orientation.small_rotation(rng.normal(0.0, math.radians(imu.orientation_noise_deg), (t.size, 3)))
    world_r_imu = orientation.rot_z(yaw_rad) @ np.asarray(base_R_tip) @ np.asarray(imu_R_tip).T @ noise
    quat = orientation.quat_from_matrix(world_r_imu)
    arrival = arrival_times(t, imu.latency_s, imu.latency_jitter_s, rng)
    return Series(t, arrival, {f"orientation.{a}": quat[:, i] for i, a in enumerate(("x", "y", "z", "w"))})


def gyro(sample_time_s, omega_tip_rad_s, imu_R_tip, bias_rad_s, imu: Imu, rng: np.random.Generator) -> Series:
    """``/imu/gyro``: ``imu_R_tip omega_tip + bias + n`` [rad/s] in the IMU frame.

    omega_tip_rad_s (N, 3): angular velocity of (CF)1 in (CF)1; bias_rad_s (N, 3); n white with the
    standard deviation ``imu.gyro_noise_rad_s`` (density times sqrt(rate / 2)).
    """
    t = np.asarray(sample_time_s, dtype=float)
    omega = np.asarray(omega_tip_rad_s, dtype=float) @ np.asarray(imu_R_tip).T
    omega = omega + np.asarray(bias_rad_s, dtype=float) + rng.normal(0.0, imu.gyro_noise_rad_s, (t.size, 3))
    arrival = arrival_times(t, imu.latency_s, imu.latency_jitter_s, rng)
    return Series(t, arrival, vector_fields("angular_velocity_rad_s", omega))


def gyro_bias(n: int, dt_s: float, imu: Imu, rng: np.random.Generator, enabled: bool = True) -> np.ndarray:
    """Gyro bias [rad/s] (n, 3) on a clock of step ``dt_s``: uniform within ``+-gyro_bias_deg_s`` per axis,
    then a random walk ``gyro_bias_walk_deg_s_sqrt_s``. All zero if not ``enabled`` (model = truth)."""
    if not enabled:
        return np.zeros((n, 3))
    start = rng.uniform(-1.0, 1.0, 3) * math.radians(imu.gyro_bias_deg_s)
    return random_walk(n, dt_s, math.radians(imu.gyro_bias_walk_deg_s_sqrt_s), rng, start, dims=3)


# --- camera -------------------------------------------------------------------------------------------


def occlusions(duration_s: float, camera: Camera, rng: np.random.Generator) -> list[tuple[float, float]]:
    """Occlusion windows ``[start, end)`` [s]: Poisson starts at ``dropout_rate_hz``, exponential lengths
    with mean ``dropout_duration_s``."""
    windows = []
    if camera.dropout_rate_hz <= 0.0 or camera.dropout_duration_s <= 0.0:
        return windows
    t = rng.exponential(1.0 / camera.dropout_rate_hz)
    while t < duration_s:
        length = rng.exponential(camera.dropout_duration_s)
        windows.append((t, t + length))
        t += length + rng.exponential(1.0 / camera.dropout_rate_hz)
    return windows


def camera_marker(sample_time_s, cam_p_marker, camera: Camera, rng: np.random.Generator) -> Series:
    """``/camera/marker``: ``cam_p_marker`` [m] (N, 3) plus white noise ``noise_m`` per axis, with occlusions."""
    t = np.asarray(sample_time_s, dtype=float)
    position = np.asarray(cam_p_marker, dtype=float) + rng.normal(0.0, camera.noise_m, (t.size, 3))
    series = Series(t, t + camera.latency_s, vector_fields("position_m", position))
    duration = float(t[-1]) if t.size else 0.0
    return remove_windows(series, occlusions(duration, camera, rng))
