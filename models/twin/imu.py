"""The ICM-20948's on-chip 6-axis fusion: a Mahony complementary filter on the raw gyro and accelerometer.

The chip's orientation output is not the true orientation plus noise: a fusion algorithm integrates the
gyro (with its bias) and pulls the tilt toward the measured specific force, which is gravity only at
rest. While the tip accelerates the filter tilts toward ``a - g`` (a still sensor under a constant
horizontal acceleration ``a`` settles at the tilt ``atan(a / g)``), and its correction lags by about
``1 / k_P``. The DMP's algorithm is not published; the twin runs the explicit complementary filter of
Mahony, Hamel & Pflimlin (2008, IEEE TAC 53(5), Eq. 32 / 48), in the form of the ``ahrs`` package
(``ahrs.filters.Mahony.updateIMU``, version 0.4.0), ported to numba so that the twin stays fast (the
package's Python loop costs about 1 s per simulated minute at 225 Hz; this one about 2 ms). A test
checks the port against the package sample by sample.

One update with gyro ``w`` [rad/s] and accelerometer ``f`` [m/s^2] (IMU frame), ``q`` = world_R_imu
(w, x, y, z), time step ``dt`` [s]:

    v = R(q)^T e_z,  e = (f / |f|) x v,  b <- b - k_I e dt,
    q <- normalise(q + 0.5 q (x) (0, w - b + k_P e) dt).

``b`` is the filter's gyro bias estimate (``k_I``): the DMP calibrates its gyro at rest.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def mahony_kernel(q, bias, gyro_rad_s, accel_m_s2, dt_s, kp_rad_s, ki_rad_s2, out):
    """Run the Mahony update (module docstring) over every row: ``q`` (4,) (w, x, y, z) and ``bias`` (3,)
    [rad/s] are the filter state, updated in place; gyro_rad_s, accel_m_s2 (N, 3) in the IMU frame;
    ``out`` (N, 4) receives the quaternion after each sample. A zero gyro row leaves the state (as
    ``ahrs`` does); a zero accelerometer row skips the correction."""
    for n in range(gyro_rad_s.shape[0]):
        gx, gy, gz = gyro_rad_s[n, 0], gyro_rad_s[n, 1], gyro_rad_s[n, 2]
        if gx == 0.0 and gy == 0.0 and gz == 0.0:
            out[n] = q
            continue
        w, x, y, z = q[0], q[1], q[2], q[3]
        fx, fy, fz = accel_m_s2[n, 0], accel_m_s2[n, 1], accel_m_s2[n, 2]
        f_norm = math.sqrt(fx * fx + fy * fy + fz * fz)
        if f_norm > 0.0:
            fx, fy, fz = fx / f_norm, fy / f_norm, fz / f_norm
            vx, vy, vz = 2.0 * (x * z - w * y), 2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)
            ex, ey, ez = fy * vz - fz * vy, fz * vx - fx * vz, fx * vy - fy * vx
            bias[0] -= ki_rad_s2 * ex * dt_s
            bias[1] -= ki_rad_s2 * ey * dt_s
            bias[2] -= ki_rad_s2 * ez * dt_s
            gx += kp_rad_s * ex - bias[0]
            gy += kp_rad_s * ey - bias[1]
            gz += kp_rad_s * ez - bias[2]
        h = 0.5 * dt_s
        w, x, y, z = (w - h * (x * gx + y * gy + z * gz), x + h * (w * gx + y * gz - z * gy),
                      y + h * (w * gy - x * gz + z * gx), z + h * (w * gz + x * gy - y * gx))
        norm = math.sqrt(w * w + x * x + y * y + z * z)
        q[0], q[1], q[2], q[3] = w / norm, x / norm, y / norm, z / norm
        out[n] = q


class OnChipFusion:
    """The fusion's state through a run: its own sample clock ``sample_time_s`` (N,) [s], the quaternions
    after each sample (``quat`` (N, 4), w x y z, world_R_imu of the filter's world frame), filled in
    order by :meth:`advance`. ``q0`` (4,) and ``bias0_rad_s`` (3,) are the state before the first sample
    (the chip has run at rest before the log starts: orientation and gyro bias converged)."""

    def __init__(self, sample_time_s, q0, bias0_rad_s, kp_rad_s: float, ki_rad_s2: float, rate_hz: float):
        self.sample_time_s = np.asarray(sample_time_s, dtype=float)
        self.quat = np.zeros((self.sample_time_s.size, 4))
        self.done = 0
        self._q0 = np.array(q0, dtype=float)
        self._q, self._bias = self._q0.copy(), np.array(bias0_rad_s, dtype=float)
        self._gains = (1.0 / rate_hz, float(kp_rad_s), float(ki_rad_s2))

    def count_at(self, t_s) -> np.ndarray:
        """How many filter samples have a time ``<= t_s`` (array of times [s])."""
        return np.searchsorted(self.sample_time_s, np.asarray(t_s, dtype=float), side="right")

    def output(self, count) -> np.ndarray:
        """The quaternions (N, 4) after the first ``count`` (N,) samples (``q0`` for 0); all fed already."""
        count = np.asarray(count, dtype=int)
        if count.size and int(count.max()) > self.done:
            raise ValueError(f"fusion output after {int(count.max())} samples asked, {self.done} fed")
        return np.where((count > 0)[:, None], self.quat[np.maximum(count - 1, 0)], self._q0)

    def advance(self, gyro_rad_s, accel_m_s2) -> None:
        """Feed the next samples (after ``done``): gyro [rad/s] and accelerometer [m/s^2] (M, 3)."""
        m = np.asarray(gyro_rad_s).shape[0]
        out = self.quat[self.done:self.done + m]
        mahony_kernel(self._q, self._bias, np.ascontiguousarray(gyro_rad_s, dtype=float),
                      np.ascontiguousarray(accel_m_s2, dtype=float), *self._gains, out)
        self.done += m
