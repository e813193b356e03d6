"""What an accelerometer on the PCC tip measures: the specific force of the tip's motion and gravity.

An accelerometer reads the specific force ``f = imu_R_world (a - g)`` [m/s^2] in its own frame: the
acceleration ``a`` of its point minus the gravity vector ``g = (0, 0, -g0)`` of the gravity-aligned world
(``g0 = params.STANDARD_GRAVITY_M_S2``; at rest it reads ``+g0`` along its up axis). The base of the
actuator is fixed and upright (z against gravity, ``world_R_base = Rz(yaw)``), so in the base frame (CF)0

    f_imu = imu_R_tip base_R_tip^T (a_0 + g0 e_z),

with ``base_R_tip`` of Eq. 12 and ``imu_R_tip`` the mounting of Eq. 48 (models/orientation.py). The IMU
sits on the tip (the paper: "the orientation of the IMU is recorded at l_m = l_a", Sec. 3.2.2), the
point ``offset_m`` along the tip z axis of :func:`models.pcc.point_kernel` (0: the end of the PCC part).

Its acceleration is the second time derivative of that point (models/pcc.py, translation of Eq. 12 plus
``offset`` times the tip z axis), written with ``A = a(s)``, ``B = b(s)``, ``s = kx^2 + ky^2``:

    p = la (B kx, B ky, A) + h (A kx, A ky, 1 - B s),
    A' = A_s s',  A'' = A_ss s'^2 + A_s s'',   s' = 2 k.k',  s'' = 2 (k'.k' + k.k''),

and the products' second derivatives (``(x y)'' = x'' y + 2 x' y' + x y''``). ``A_ss``, ``B_ss`` are the
second derivatives in s of ``sin t / t`` and ``(1 - cos t) / t^2`` (:func:`models.pcc.second_series_coefficients`,
Taylor series at small theta like every PCC coefficient), so the straight pose is regular.

The configuration ``q = (l_a, kappa_x, kappa_y)`` and its rates come from the chamber lengths by the
linear map of Eq. 13 (``q = A^-1 l``, models/pcc.py), so ``q' = A^-1 l'`` and ``q'' = A^-1 l''``.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from models import pcc
from models.params import STANDARD_GRAVITY_M_S2


@njit(cache=True)
def point_acceleration_kernel(q, qd, qdd, offset_m, out):
    """Fill ``out`` (3,) [m/s^2] with the acceleration in (CF)0 of the point ``offset_m`` [m] along the
    tip z axis, for ``q = (l_a [m], kx, ky [rad])`` (3,), its rate ``qd`` and acceleration ``qdd`` (3,)
    (module docstring)."""
    la, kx, ky = q[0], q[1], q[2]
    lad, kxd, kyd = qd[0], qd[1], qd[2]
    ladd, kxdd, kydd = qdd[0], qdd[1], qdd[2]
    s = kx * kx + ky * ky
    sd = 2.0 * (kx * kxd + ky * kyd)
    sdd = 2.0 * (kxd * kxd + kyd * kyd + kx * kxdd + ky * kydd)
    a, b, _, a_s, b_s, _ = pcc.series_coefficients(s)
    a_ss, b_ss = pcc.second_series_coefficients(s)
    ad, bd = a_s * sd, b_s * sd
    add, bdd = a_ss * sd * sd + a_s * sdd, b_ss * sd * sd + b_s * sdd
    # u = B kappa_j, w = A kappa_j and their derivatives, per horizontal axis j
    h = offset_m
    for j in range(2):
        k, kd, kdd = (kx, kxd, kxdd) if j == 0 else (ky, kyd, kydd)
        u, ud, udd = b * k, bd * k + b * kd, bdd * k + 2.0 * bd * kd + b * kdd
        w_dd = add * k + 2.0 * ad * kd + a * kdd
        out[j] = ladd * u + 2.0 * lad * ud + la * udd + h * w_dd
    bs_dd = bdd * s + 2.0 * bd * sd + b * sdd
    out[2] = ladd * a + 2.0 * lad * ad + la * add - h * bs_dd


@njit(cache=True)
def specific_force_in_frame_kernel(base_r_tip, a_base, imu_r_tip, out):
    """Fill ``out`` (3,) [m/s^2] with the specific force in the IMU frame, ``imu_R_tip base_R_tip^T
    (a_base + g0 e_z)`` (module docstring), of the tip frame ``base_r_tip`` (3, 3) moving with the
    acceleration ``a_base`` (3,) [m/s^2] in (CF)0, the mounting ``imu_r_tip`` (3, 3) (Eq. 48)."""
    acc = a_base.copy()
    acc[2] += STANDARD_GRAVITY_M_S2
    tip = np.zeros(3)
    for i in range(3):
        for m in range(3):
            tip[i] += base_r_tip[m, i] * acc[m]
    for i in range(3):
        out[i] = imu_r_tip[i, 0] * tip[0] + imu_r_tip[i, 1] * tip[1] + imu_r_tip[i, 2] * tip[2]


@njit(cache=True)
def specific_force_kernel(q, qd, qdd, offset_m, imu_r_tip, out):
    """Fill ``out`` (3,) [m/s^2] with the specific force in the IMU frame of the PCC point (module
    docstring), for q, qd, qdd (3,) as in :func:`point_acceleration_kernel` and the mounting
    ``imu_r_tip`` (3, 3) (Eq. 48): :func:`specific_force_in_frame_kernel` of Eq. 12's rotation."""
    acc = np.empty(3)
    point_acceleration_kernel(q, qd, qdd, offset_m, acc)
    r = np.empty((3, 3))
    pcc.rotation_kernel(q[1], q[2], r)
    specific_force_in_frame_kernel(r, acc, imu_r_tip, out)


@njit(cache=True)
def _specific_forces_in_frame(base_r_tip, a_base, imu_r_tip, out):
    for i in range(a_base.shape[0]):
        specific_force_in_frame_kernel(base_r_tip[i], a_base[i], imu_r_tip, out[i])


def specific_force_in_frame(base_R_tip, a_base, imu_R_tip) -> np.ndarray:
    """Specific force [m/s^2] (N, 3) in the IMU frame (:func:`specific_force_in_frame_kernel` per row) of
    tip frames ``base_R_tip`` (N, 3, 3) with accelerations ``a_base`` (N, 3) [m/s^2], mounting (3, 3)."""
    a = _rows(a_base)
    out = np.empty(a.shape)
    _specific_forces_in_frame(np.ascontiguousarray(np.asarray(base_R_tip, dtype=float).reshape(-1, 3, 3)), a,
                              np.ascontiguousarray(imu_R_tip, dtype=float), out)
    return out


@njit(cache=True)
def _accelerations(q, qd, qdd, offset_m, out):
    for i in range(q.shape[0]):
        point_acceleration_kernel(q[i], qd[i], qdd[i], offset_m, out[i])


@njit(cache=True)
def _specific_forces(q, qd, qdd, offset_m, imu_r_tip, out):
    for i in range(q.shape[0]):
        specific_force_kernel(q[i], qd[i], qdd[i], offset_m, imu_r_tip, out[i])


def _rows(x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=float).reshape(-1, 3))


def point_acceleration(q, q_dot, q_ddot, offset_m: float = 0.0) -> np.ndarray:
    """Acceleration [m/s^2] (N, 3) in (CF)0 of the point ``offset_m`` [m] along the tip z axis, for
    q, q' and q'' (N, 3) (:func:`point_acceleration_kernel` per row)."""
    q, qd, qdd = _rows(q), _rows(q_dot), _rows(q_ddot)
    out = np.empty(q.shape)
    _accelerations(q, qd, qdd, float(offset_m), out)
    return out


def specific_force(q, q_dot, q_ddot, imu_R_tip, offset_m: float = 0.0) -> np.ndarray:
    """Specific force [m/s^2] (N, 3) in the IMU frame (:func:`specific_force_kernel` per row): q, q', q''
    (N, 3), the mounting ``imu_R_tip`` (3, 3) (Eq. 48), the IMU ``offset_m`` [m] along the tip z axis."""
    q, qd, qdd = _rows(q), _rows(q_dot), _rows(q_ddot)
    out = np.empty(q.shape)
    _specific_forces(q, qd, qdd, float(offset_m), np.ascontiguousarray(imu_R_tip, dtype=float), out)
    return out
