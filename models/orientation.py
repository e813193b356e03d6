"""Orientation: RPY angles (Eq. 22, 29-30), the IMU's mounting (Eq. 48-49), and the IMU's tilt.

The IMU's fused orientation is ``world_R_imu`` with a gravity-aligned world frame whose yaw is
referenced to a drifting magnetic heading, so only its tilt (the direction of gravity in the IMU frame)
is trusted. With the base upright (z against gravity) and ``world_R_base = Rz(yaw)``:

    world_R_imu = Rz(yaw) base_R_tip(kappa) tip_R_imu,      up_imu = world_R_imu^T e_z,

and ``up_imu = imu_R_tip (-a kx, -a ky, 1 - b s)`` (the last row of Eq. 12, see models/pcc.py), which
does not depend on the yaw. Quaternions are (x, y, z, w), Hamilton, as in Foxglove.

The maps the estimator linearises are numba kernels on scalars writing into caller-owned arrays
(:func:`rpy_kernel`, :func:`up_tip_kernel`, :func:`tangent_basis_t`, :func:`gamma_kernel`,
:func:`exp_and_left_jacobian`, :func:`rotate_with_jacobian`), called by the twin, the factor kernels
(estimation/factors/kernels.py) and the numpy wrappers below.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from models import pcc
from models.params import STANDARD_GRAVITY_M_S2, Geometry, Imu


@njit(cache=True, inline="always")
def mat_mul(a, b):
    """``a @ b`` (n, q) by loops: numba's ``@`` calls BLAS, whose per-call cost dominates at these sizes
    (measured: the gyro factor kernel takes 1.4 us with these, 2.6 us with ``@``)."""
    n, p = a.shape
    q = b.shape[1]
    out = np.zeros((n, q))
    for i in range(n):
        for t in range(p):
            ait = a[i, t]
            if ait != 0.0:
                for j in range(q):
                    out[i, j] += ait * b[t, j]
    return out


@njit(cache=True, inline="always")
def mat_vec(a, v):
    """``a @ v`` (n,) by loops (see :func:`mat_mul`)."""
    n, p = a.shape
    out = np.zeros(n)
    for i in range(n):
        for t in range(p):
            out[i] += a[i, t] * v[t]
    return out


@njit(cache=True)
def rpy_kernel(gx, gy, gz, r):
    """Eq. 22: fill ``r`` (3, 3) with ``Rz(gamma_z) Ry(gamma_y) Rx(gamma_x)`` for angles [rad]."""
    cx, sx, cy, sy, cz, sz = np.cos(gx), np.sin(gx), np.cos(gy), np.sin(gy), np.cos(gz), np.sin(gz)
    r[0, 0], r[0, 1], r[0, 2] = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
    r[1, 0], r[1, 1], r[1, 2] = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
    r[2, 0], r[2, 1], r[2, 2] = -sy, cy * sx, cy * cx


@njit(cache=True, inline="always")
def up_tip_kernel(kx, ky, up, up_D_kappa):
    """Gravity's opposite in the tip frame (CF)1 for kappa [rad]: fill ``up`` (3,) [-] with
    ``base_R_tip(kappa)^T e_z = (-a kx, -a ky, 1 - b s)`` (the last row of Eq. 12) and ``up_D_kappa``
    (3, 2) [1/rad]."""
    s = kx * kx + ky * ky
    a, b, _, da, db, _ = pcc.series_coefficients(s)
    up[0], up[1], up[2] = -a * kx, -a * ky, 1.0 - b * s
    up_D_kappa[0, 0], up_D_kappa[0, 1] = -a - 2.0 * da * kx * kx, -2.0 * da * kx * ky
    up_D_kappa[1, 0], up_D_kappa[1, 1] = -2.0 * da * kx * ky, -a - 2.0 * da * ky * ky
    up_D_kappa[2, 0], up_D_kappa[2, 1] = -2.0 * kx * (db * s + b), -2.0 * ky * (db * s + b)


@njit(cache=True)
def tangent_basis_t(u, out):
    """Fill ``out`` (2, 3) with an orthonormal basis (as rows) of the plane normal to the unit vector
    ``u`` (3,): the derivative of the map from the z axis, continuous for ``u_z > -1``."""
    k = 1.0 / (1.0 + u[2])
    out[0, 0], out[0, 1], out[0, 2] = 1.0 - k * u[0] * u[0], -k * u[0] * u[1], -u[0]
    out[1, 0], out[1, 1], out[1, 2] = -k * u[0] * u[1], 1.0 - k * u[1] * u[1], -u[1]


@njit(cache=True)
def gamma_kernel(up, gamma, gamma_D_up):
    """The paper's tilt angles (Eq. 29-30): fill ``gamma`` (2,) = ``(gamma_x, gamma_y)`` [rad] of
    ``up`` = ``R^T e_z`` (3,) and ``gamma_D_up`` (2, 3).

    ``up = (-sin gy, cos gy sin gx, cos gy cos gx)`` for ``R = Rz Ry Rx`` (Eq. 22), so
    ``gy = atan2(-up_x, |up_yz|)`` and ``gx = atan2(up_y, up_z)``.
    """
    x, y, z = up[0], up[1], up[2]
    ryz2 = y * y + z * z
    ryz = np.sqrt(ryz2)
    n2 = ryz2 + x * x
    gamma[0], gamma[1] = np.arctan2(y, z), np.arctan2(-x, ryz)
    gamma_D_up[0, 0], gamma_D_up[0, 1], gamma_D_up[0, 2] = 0.0, z / ryz2, -y / ryz2
    gamma_D_up[1, 0] = -ryz / n2
    gamma_D_up[1, 1], gamma_D_up[1, 2] = x * y / (ryz * n2), x * z / (ryz * n2)


@njit(cache=True, inline="always")
def exp_and_left_jacobian(d):
    """``Exp(d)`` and the left Jacobian ``J_l(d)`` (3, 3) of SO(3) for a rotation vector d (3,) [rad]:
    ``I + a K + b K^2`` and ``I + b K + c K^2`` with ``K = [d]x`` (Rodrigues; series of models/pcc.py)."""
    s = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    a, b, c, _, _, _ = pcc.series_coefficients(s)
    k = np.zeros((3, 3))
    k[0, 1], k[0, 2], k[1, 2] = -d[2], d[1], -d[0]
    k[1, 0], k[2, 0], k[2, 1] = d[2], -d[1], d[0]
    k2 = mat_mul(k, k)
    return np.eye(3) + a * k + b * k2, np.eye(3) + b * k + c * k2


@njit(cache=True, inline="always")
def rotate_with_jacobian(d, v):
    """``(Exp(d), u = Exp(d) v, u_D_d = -[u]x J_l(d))`` for d (3,) [rad] and v (3,): a vector turned by
    a small rotation (the IMU mounting correction of Eq. 48-49) and its derivative in d."""
    rot, jl = exp_and_left_jacobian(d)
    u = mat_vec(rot, v)
    ux = np.zeros((3, 3))
    ux[0, 1], ux[0, 2], ux[1, 2] = -u[2], u[1], -u[0]
    ux[1, 0], ux[2, 0], ux[2, 1] = u[2], -u[1], u[0]
    return rot, u, -mat_mul(ux, jl)


# --- loops of the kernels over the leading axes (the numpy wrappers' engine) ------------------------


@njit(cache=True)
def _rpy_all(g, out):
    for i in range(g.shape[0]):
        rpy_kernel(g[i, 0], g[i, 1], g[i, 2], out[i])


@njit(cache=True)
def _up_tip_all(kappa, up, up_D_kappa):
    for i in range(kappa.shape[0]):
        up_tip_kernel(kappa[i, 0], kappa[i, 1], up[i], up_D_kappa[i])


@njit(cache=True)
def _tangent_bases_t(u, out):
    for i in range(u.shape[0]):
        tangent_basis_t(u[i], out[i])


@njit(cache=True)
def _gamma_all(up, gamma, gamma_D_up):
    for i in range(up.shape[0]):
        gamma_kernel(up[i], gamma[i], gamma_D_up[i])


@njit(cache=True)
def _exp_all(w, out):
    for i in range(w.shape[0]):
        out[i] = exp_and_left_jacobian(w[i])[0]


def _rows(x, width):
    """``x`` (..., width) as a contiguous float (N, width) array."""
    return np.ascontiguousarray(np.asarray(x, dtype=float).reshape(-1, width))


def rpy_matrix(gamma_x, gamma_y, gamma_z) -> np.ndarray:
    """Eq. 22: ``R = Rz(gamma_z) Ry(gamma_y) Rx(gamma_x)`` (..., 3, 3) from angles [rad] (:func:`rpy_kernel`)."""
    gx, gy, gz = np.broadcast_arrays(*(np.asarray(g, dtype=float) for g in (gamma_x, gamma_y, gamma_z)))
    r = np.empty(gx.shape + (3, 3))
    _rpy_all(_rows(np.stack([gx, gy, gz], axis=-1), 3), r.reshape(-1, 3, 3))
    return r


def rpy_from_matrix(r) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 29-30 (and ``gamma_z = atan2(r21, r11)``): RPY angles [rad] of ``r`` (..., 3, 3).

    ``gamma_x = 0`` where ``cos(gamma_y) = 0`` (Eq. 30's convention). Dividing Eq. 30's arguments by
    ``cos(gamma_y) > 0`` does not change atan2, so it is left out.
    """
    r = np.asarray(r, dtype=float)
    gy = np.arctan2(-r[..., 2, 0], np.hypot(r[..., 0, 0], r[..., 1, 0]))
    degenerate = np.hypot(r[..., 2, 1], r[..., 2, 2]) < 1e-12
    gx = np.where(degenerate, 0.0, np.arctan2(r[..., 2, 1], r[..., 2, 2]))
    gz = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return gx, gy, gz


def pcc_yaw(gamma_x, gamma_y) -> np.ndarray:
    """Eq. 35: the yaw [rad] that makes the RPY rotation PCC-shaped (``r12 = r21``, Eq. 33-34)."""
    gx, gy = np.asarray(gamma_x, dtype=float), np.asarray(gamma_y, dtype=float)
    return np.arctan2(np.sin(gx) * np.sin(gy), np.cos(gy) + np.cos(gx))


def phi_theta_from_rpy(gamma_x, gamma_y) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 35-39: bending direction ``phi_m`` in [0, 2 pi) and angle ``theta_m`` [rad] from the tilt.

    Errata (design 3.3): Eq. 37 is shifted by pi into [0, 2 pi) and wrapped, so 2 pi maps to 0.
    """
    gx, gy = np.asarray(gamma_x, dtype=float), np.asarray(gamma_y, dtype=float)
    gz = pcc_yaw(gx, gy)
    cx, sx, cy, sy, cz, sz = np.cos(gx), np.sin(gx), np.cos(gy), np.sin(gy), np.cos(gz), np.sin(gz)
    phi = np.mod(np.arctan2(cy * sx, -sy) + np.pi, 2.0 * np.pi)  # Eq. 37
    phi = np.where(phi >= 2.0 * np.pi, 0.0, phi)
    r13, r23 = cz * sy * cx + sz * sx, sz * sy * cx - cz * sx
    theta = np.abs(np.arctan2(r13 * np.cos(phi) + r23 * np.sin(phi), cy * cx))  # Eq. 38-39
    return phi, theta


def imu_R_tip(geometry: Geometry) -> np.ndarray:
    """Eq. 48: ``IMU_R_1`` (3, 3), built from ``imu_mounting_rpy_deg`` = (roll x, pitch y, yaw z)."""
    gx, gy, gz = np.deg2rad(geometry.imu_mounting_rpy_deg)
    return rpy_matrix(gx, gy, gz)


def fused_imu_R_tip(geometry: Geometry, imu: Imu) -> np.ndarray:
    """The rotation (3, 3) from the tip frame to the frame whose tilt the IMU's fused orientation reports:
    ``Exp(w) IMU_R_1`` (Eq. 48), ``w`` the rotation that turns the straight pose's up ``u = IMU_R_1 e_z``
    onto the direction of the resting specific force ``g0 u + b`` (``b = accel_bias_m_s2``, models/imu.py).
    At rest an accelerometer-aided fusion (models/twin/imu.py) aligns its up with that direction, so a
    known accelerometer bias tilts the fused orientation like a mounting rotation (by ``|b_perp| / g0``,
    0.17 deg at 3 mg; over the bending poses it changes by ``|b| theta / g0``, 0.03 deg at 10 deg);
    ``IMU_R_1`` itself for ``fusion = "none"`` (the orientation is the true one plus noise) or a zero bias."""
    r = imu_R_tip(geometry)
    bias = np.asarray(imu.accel_bias_m_s2, dtype=float)
    if imu.fusion == "none" or not np.any(bias):
        return r
    u = r[:, 2]
    f = STANDARD_GRAVITY_M_S2 * u + bias
    axis = np.cross(u, f)
    angle = np.arctan2(np.linalg.norm(axis), float(u @ f))
    return small_rotation(axis / max(np.linalg.norm(axis), 1e-300) * angle) @ r


def tilt_with_jacobian(kappa, imu_r_tip) -> tuple[np.ndarray, np.ndarray]:
    """Gravity's opposite in the IMU frame, ``up_imu`` (..., 3), and ``up_D_kappa`` (..., 3, 2) [1/rad].

    ``up_imu = imu_R_tip base_R_tip(kappa)^T e_z`` (Eq. 12, 49; :func:`up_tip_kernel`); unit length;
    independent of yaw. kappa [rad] (..., 2), imu_r_tip (3, 3) (Eq. 48).
    """
    kappa = np.asarray(kappa, dtype=float)
    shape = kappa.shape[:-1]
    up_tip, d_tip = np.empty(shape + (3,)), np.empty(shape + (3, 2))
    _up_tip_all(_rows(kappa, 2), up_tip.reshape(-1, 3), d_tip.reshape(-1, 3, 2))
    m = np.asarray(imu_r_tip, dtype=float)
    return up_tip @ np.swapaxes(m, -1, -2), m @ d_tip


def up_from_quaternion(quat_xyzw) -> np.ndarray:
    """``world_R_imu^T e_z`` (..., 3): the measured up direction in the IMU frame."""
    return np.swapaxes(matrix_from_quat(quat_xyzw), -1, -2)[..., :, 2]


def tangent_basis(u) -> np.ndarray:
    """An orthonormal basis (..., 3, 2) of the plane normal to the unit vectors ``u`` (..., 3).

    Continuous for all ``u`` with ``u_z > -1`` (:func:`tangent_basis_t`, transposed).
    """
    u = np.asarray(u, dtype=float)
    out_t = np.empty(u.shape[:-1] + (2, 3))
    _tangent_bases_t(_rows(u, 3), out_t.reshape(-1, 2, 3))
    return np.swapaxes(out_t, -1, -2)


def gamma_from_up_with_jacobian(up) -> tuple[np.ndarray, np.ndarray]:
    """The paper's tilt angles ``(gamma_x, gamma_y)`` [rad] (..., 2) from ``up_imu`` (..., 3) (Eq. 29-30),
    and their Jacobian (..., 2, 3) (:func:`gamma_kernel`)."""
    up = np.asarray(up, dtype=float)
    shape = up.shape[:-1]
    gamma, jac = np.empty(shape + (2,)), np.empty(shape + (2, 3))
    _gamma_all(_rows(up, 3), gamma.reshape(-1, 2), jac.reshape(-1, 2, 3))
    return gamma, jac


def matrix_from_quat(quat_xyzw) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from unit quaternions (..., 4) ordered (x, y, z, w)."""
    q = np.asarray(quat_xyzw, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    r[..., 1, 0], r[..., 1, 1], r[..., 1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    r[..., 2, 0], r[..., 2, 1], r[..., 2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    return r


def quat_from_matrix(r) -> np.ndarray:
    """Unit quaternions (..., 4) (x, y, z, w) with w >= 0 from rotation matrices (..., 3, 3).

    Shepperd's method: the largest of the four squared components picks the well-conditioned formula.
    """
    r = np.asarray(r, dtype=float)
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    trace = m00 + m11 + m22
    cand = np.stack([1 + 2 * m00 - trace, 1 + 2 * m11 - trace, 1 + 2 * m22 - trace, 1 + trace], axis=-1)
    best = np.argmax(cand, axis=-1)
    q = np.empty(r.shape[:-2] + (4,))
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s21, s02, s10 = r[..., 2, 1] + r[..., 1, 2], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 0] + r[..., 0, 1]
    rows = {
        0: (cand[..., 0], s10, s02, d21),
        1: (s10, cand[..., 1], s21, d02),
        2: (s02, s21, cand[..., 2], d10),
        3: (d21, d02, d10, cand[..., 3]),
    }
    for k, comps in rows.items():
        sel = best == k
        if np.any(sel):
            scale = 0.5 / np.sqrt(cand[..., k][sel])
            for j in range(4):
                q[..., j][sel] = comps[j][sel] * scale
    q *= np.where(q[..., 3:4] < 0, -1.0, 1.0)
    return q


def small_rotation(rotvec) -> np.ndarray:
    """``Exp(rotvec)`` (..., 3, 3) for rotation vectors (..., 3) [rad] (:func:`exp_and_left_jacobian`)."""
    w = np.asarray(rotvec, dtype=float)
    r = np.empty(w.shape[:-1] + (3, 3))
    _exp_all(_rows(w, 3), r.reshape(-1, 3, 3))
    return r


def rot_z(angle_rad) -> np.ndarray:
    """Rotation (..., 3, 3) about z by ``angle_rad``."""
    a = np.asarray(angle_rad, dtype=float)
    zero = np.zeros_like(a)
    return rpy_matrix(zero, zero, a)
