"""Piecewise constant curvature (PCC) kinematics in the singularity-free bending-vector form.

The segment's configuration is ``q = (l_a, kappa_x, kappa_y)`` [m, rad, rad] with the bending vector
``kappa = theta (cos phi, sin phi)``. Eq. 13 is linear in it,

    l_i = l_a - d_i (cos sigma_i kappa_x + sin sigma_i kappa_y),

so ``l = A q`` with a fixed 3x3 matrix (Eq. 24-27 are its inverse written in phi/theta). The PCC rotation
of Eq. 12 is ``Exp(rho)`` with ``rho = (-kappa_y, kappa_x, 0)``; written out,

    R = [[1 - b kx^2, -b kx ky,   a kx ],
         [-b kx ky,   1 - b ky^2, a ky ],
         [-a kx,      -a ky,      1 - b s]],     s = theta^2 = kx^2 + ky^2,

with ``a = sin(theta)/theta`` and ``b = (1 - cos theta)/theta^2``; the translation is
``l_a (b kx, b ky, a)``. Every coefficient is an entire function of ``s``, evaluated by its Taylor series
for small theta, so nothing is singular at the straight pose (the phi singularity of the paper's Fig. 8
is a property of the phi/theta chart, which here is an output only; design 3.1).

Each equation lives once, as a numba kernel on scalars that writes into caller-owned arrays
(:func:`series_coefficients`, :func:`rotation_kernel`, :func:`point_kernel`, :func:`body_rate_kernel`):
the twin, the estimator's factor kernels and the controllers call these. The numpy functions below are
thin wrappers that loop a kernel over the leading axes.

Shapes of the numpy functions: ``q`` and ``l`` are (..., 3), ``kappa`` is (..., 2); leading axes broadcast.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

from models.params import Geometry

SERIES_BELOW_RAD = 0.1  # theta [rad] under which the Taylor series replace the closed forms
_SERIES_BELOW_S = SERIES_BELOW_RAD**2

# Taylor coefficients in s = theta^2 of a = sin(t)/t, b = (1-cos t)/t^2, c = (t - sin t)/t^3 (to s^4:
# the first omitted term is below 1e-16 relative for theta < 0.1; a and b to s^5, for their second
# derivatives in s, whose s^3 term is the s^5 one of a and b).
_A0, _A1, _A2, _A3, _A4, _A5 = 1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800
_B0, _B1, _B2, _B3, _B4, _B5 = 1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800, -1 / 479001600
_C0, _C1, _C2, _C3, _C4 = 1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800


@njit(cache=True, inline="always")
def series_coefficients(s):
    """``(a, b, c, da/ds, db/ds, dc/ds)`` at ``s = theta^2`` [rad^2] (scalars), the PCC/SO(3) series

    ``a = sin t / t``, ``b = (1 - cos t) / t^2``, ``c = (t - sin t) / t^3`` (Eq. 12 in the bending-vector
    form, design 3.1): Taylor series in s below ``SERIES_BELOW_RAD``, closed forms above.
    """
    if s < _SERIES_BELOW_S:
        a = _A0 + s * (_A1 + s * (_A2 + s * (_A3 + s * _A4)))
        b = _B0 + s * (_B1 + s * (_B2 + s * (_B3 + s * _B4)))
        c = _C0 + s * (_C1 + s * (_C2 + s * (_C3 + s * _C4)))
        da = _A1 + s * (2.0 * _A2 + s * (3.0 * _A3 + s * 4.0 * _A4))
        db = _B1 + s * (2.0 * _B2 + s * (3.0 * _B3 + s * 4.0 * _B4))
        dc = _C1 + s * (2.0 * _C2 + s * (3.0 * _C3 + s * 4.0 * _C4))
        return a, b, c, da, db, dc
    t = math.sqrt(s)
    sn, cs = math.sin(t), math.cos(t)
    a = sn / t
    b = (1.0 - cs) / s
    c = (1.0 - a) / s
    da = (t * cs - sn) / (2.0 * t * s)
    db = (t * sn - 2.0 * (1.0 - cs)) / (2.0 * s * s)
    dc = -(da + c) / s
    return a, b, c, da, db, dc


@njit(cache=True, inline="always")
def second_series_coefficients(s):
    """``(d2a/ds2, d2b/ds2)`` at ``s = theta^2`` [rad^2] of ``a = sin t / t`` and ``b = (1 - cos t) / t^2``
    (for the acceleration of an arc point, models/imu.py). Closed forms (from ``a_s = (cos t - a) / (2 s)``,
    ``b_s = (a - 2 b) / (2 s)``): ``a_ss = -(a + 6 a_s) / (4 s)``, ``b_ss = (a_s - 4 b_s) / (2 s)``; the
    Taylor series below ``SERIES_BELOW_RAD`` as in :func:`series_coefficients`."""
    if s < _SERIES_BELOW_S:
        return (2.0 * _A2 + s * (6.0 * _A3 + s * (12.0 * _A4 + s * 20.0 * _A5)),
                2.0 * _B2 + s * (6.0 * _B3 + s * (12.0 * _B4 + s * 20.0 * _B5)))
    a, _, _, da, db, _ = series_coefficients(s)
    return -(a + 6.0 * da) / (4.0 * s), (da - 4.0 * db) / (2.0 * s)


@njit(cache=True)
def rotation_kernel(kx, ky, r):
    """Eq. 12: fill ``r`` (3, 3) with ``base_R_tip = Exp((-kappa_y, kappa_x, 0))`` for kappa [rad]."""
    s = kx * kx + ky * ky
    a, b, _, _, _, _ = series_coefficients(s)
    r[0, 0], r[0, 1], r[0, 2] = 1.0 - b * kx * kx, -b * kx * ky, a * kx
    r[1, 0], r[1, 1], r[1, 2] = -b * kx * ky, 1.0 - b * ky * ky, a * ky
    r[2, 0], r[2, 1], r[2, 2] = -a * kx, -a * ky, 1.0 - b * s


@njit(cache=True)
def point_kernel(la, kx, ky, offset_m, p, p_D_q):
    """Fill ``p`` (3,) [m], in (CF)0, with the point ``offset_m`` [m] along the tip z axis of the arc
    ``q = (la [m], kx, ky [rad])``, and ``p_D_q`` (3, 3) [m/m, m/rad], columns (l_a, kappa_x, kappa_y).

    ``p = la (b kx, b ky, a) + offset (a kx, a ky, 1 - b s)``: the translation of Eq. 12 plus
    ``offset`` times the tip z axis (third column of Eq. 12): ``d_E`` gives the end effector (^1T_E),
    ``d_mk`` the marker (Eq. 46); the point at arc fraction f is ``(f la, f kx, f ky)`` (Eq. 28).
    """
    s = kx * kx + ky * ky
    a, b, _, da, db, _ = series_coefficients(s)
    h = offset_m
    p[0] = la * b * kx + h * a * kx
    p[1] = la * b * ky + h * a * ky
    p[2] = la * a + h * (1.0 - b * s)
    p_D_q[0, 0], p_D_q[1, 0], p_D_q[2, 0] = b * kx, b * ky, a
    # d/dkappa_j of (b kx, b ky, a) and of (a kx, a ky, 1 - b s), with ds/dkappa_j = 2 kappa_j.
    for j in range(1, 3):
        two_k = 2.0 * (kx if j == 1 else ky)
        ex, ey = (1.0, 0.0) if j == 1 else (0.0, 1.0)
        p_D_q[0, j] = la * (db * two_k * kx + b * ex) + h * (da * two_k * kx + a * ex)
        p_D_q[1, j] = la * (db * two_k * ky + b * ey) + h * (da * two_k * ky + a * ey)
        p_D_q[2, j] = la * (da * two_k) + h * (-(db * s + b) * two_k)


@njit(cache=True, inline="always")
def body_rate_kernel(kx, ky, vx, vy, omega, omega_D_kappa, omega_D_kappa_dot):
    """Angular velocity of (CF)1 in (CF)1 from the bending vector and its rate: fill ``omega`` (3,)
    [rad/s], ``omega_D_kappa`` (3, 2) [1/s] and ``omega_D_kappa_dot`` (3, 2) [-].

    With ``base_R_tip = Exp(rho)`` (Eq. 12), ``rho = (-kappa_y, kappa_x, 0)``, the body rate is
    ``J_r(rho) rho'`` (right Jacobian of SO(3)):
    ``omega = (-a ky' - c ky (k.k'), a kx' + c kx (k.k'), -b (kx ky' - ky kx'))``.
    """
    s = kx * kx + ky * ky
    a, b, c, da, db, dc = series_coefficients(s)
    dot = kx * vx + ky * vy
    cross = kx * vy - ky * vx
    omega[0], omega[1], omega[2] = -a * vy - c * ky * dot, a * vx + c * kx * dot, -b * cross
    omega_D_kappa_dot[0, 0], omega_D_kappa_dot[0, 1] = -c * kx * ky, -a - c * ky * ky
    omega_D_kappa_dot[1, 0], omega_D_kappa_dot[1, 1] = a + c * kx * kx, c * kx * ky
    omega_D_kappa_dot[2, 0], omega_D_kappa_dot[2, 1] = b * ky, -b * kx
    omega_D_kappa[0, 0] = -da * 2 * kx * vy - dc * 2 * kx * ky * dot - c * ky * vx
    omega_D_kappa[0, 1] = -da * 2 * ky * vy - dc * 2 * ky * ky * dot - c * (dot + ky * vy)
    omega_D_kappa[1, 0] = da * 2 * kx * vx + dc * 2 * kx * kx * dot + c * (dot + kx * vx)
    omega_D_kappa[1, 1] = da * 2 * ky * vx + dc * 2 * ky * kx * dot + c * kx * vy
    omega_D_kappa[2, 0] = -db * 2 * kx * cross - b * vy
    omega_D_kappa[2, 1] = -db * 2 * ky * cross + b * vx


# --- loops of the kernels over the leading axes (the numpy wrappers' engine) ------------------------


@njit(cache=True)
def _coefficients_all(s, out):
    for i in range(s.size):
        out[0, i], out[1, i], out[2, i], out[3, i], out[4, i], out[5, i] = series_coefficients(s[i])


@njit(cache=True)
def _rotations(kappa, out):
    for i in range(kappa.shape[0]):
        rotation_kernel(kappa[i, 0], kappa[i, 1], out[i])


@njit(cache=True)
def _points(q, offset_m, p, p_D_q):
    for i in range(q.shape[0]):
        point_kernel(q[i, 0], q[i, 1], q[i, 2], offset_m[i], p[i], p_D_q[i])


@njit(cache=True)
def _body_rates(kappa, kappa_dot, omega, omega_D_kappa, omega_D_kappa_dot):
    for i in range(kappa.shape[0]):
        body_rate_kernel(kappa[i, 0], kappa[i, 1], kappa_dot[i, 0], kappa_dot[i, 1], omega[i], omega_D_kappa[i],
                         omega_D_kappa_dot[i])


def _flat(x, shape, width):
    """``x`` broadcast to ``shape + (width,)`` as a contiguous float (N, width) array."""
    return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), shape + (width,)).reshape(-1, width))


def coefficients(s) -> tuple[np.ndarray, ...]:
    """``(a, b, c, da/ds, db/ds, dc/ds)``, arrays like ``s = theta^2`` [rad^2] (:func:`series_coefficients`)."""
    s = np.asarray(s, dtype=float)
    out = np.empty((6, s.size))
    _coefficients_all(np.ascontiguousarray(s.reshape(-1)), out)
    return tuple(out[i].reshape(s.shape) for i in range(6))


# --- configuration space: Eq. 13, 24-27 -------------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _length_matrix(geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    sigma, d = geometry.sigma_rad, geometry.d_m
    a = np.column_stack([np.ones(3), -d * np.cos(sigma), -d * np.sin(sigma)])
    a.flags.writeable = False
    a_inv = np.linalg.inv(a)
    a_inv.flags.writeable = False
    return a, a_inv


def length_matrix(geometry: Geometry) -> np.ndarray:
    """``l_D_q`` (3, 3): chamber lengths ``l = A q`` (Eq. 13 in the bending-vector form)."""
    return _length_matrix(geometry)[0]


def config_matrix(geometry: Geometry) -> np.ndarray:
    """``q_D_l`` (3, 3): ``q = A^-1 l``, the inverse of Eq. 13 (Eq. 24-27 without the phi chart)."""
    return _length_matrix(geometry)[1]


def lengths_from_q(q, geometry: Geometry) -> np.ndarray:
    """Chamber lengths [m] (..., 3) from ``q = (l_a, kappa_x, kappa_y)`` (..., 3) (Eq. 13)."""
    return np.asarray(q, dtype=float) @ length_matrix(geometry).T


def q_from_lengths(l_m, geometry: Geometry) -> np.ndarray:
    """``q = (l_a [m], kappa_x, kappa_y [rad])`` (..., 3) from chamber lengths (..., 3) (Eq. 24-27)."""
    return np.asarray(l_m, dtype=float) @ config_matrix(geometry).T


def phi_theta(kappa) -> tuple[np.ndarray, np.ndarray]:
    """Bending direction ``phi`` in [0, 2 pi) and angle ``theta`` >= 0 [rad] from kappa (..., 2).

    At the straight pose phi is undefined; 0 is returned there (the paper's Fig. 8 shows the same
    convention in its measurements).
    """
    kappa = np.asarray(kappa, dtype=float)
    phi = np.mod(np.arctan2(kappa[..., 1], kappa[..., 0]), 2.0 * np.pi)
    return np.where(phi >= 2.0 * np.pi, 0.0, phi), np.hypot(kappa[..., 0], kappa[..., 1])


def kappa_from_phi_theta(phi_rad, theta_rad) -> np.ndarray:
    """Bending vector (..., 2) [rad] from ``phi``, ``theta`` [rad]."""
    phi_rad, theta_rad = np.broadcast_arrays(np.asarray(phi_rad, float), np.asarray(theta_rad, float))
    return np.stack([theta_rad * np.cos(phi_rad), theta_rad * np.sin(phi_rad)], axis=-1)


def neutral_axis_arc_length(theta_rad, geometry: Geometry) -> np.ndarray:
    """Eq. 47: ``l_a = l0 + d_n theta`` [m], the paper's arc-length model for the FRA."""
    return geometry.l0_m + geometry.neutral_axis_offset_m * np.asarray(theta_rad, dtype=float)


# --- pose: Eq. 12, 28, 45-46 -------------------------------------------------------------------------


def rotation(kappa) -> np.ndarray:
    """``base_R_tip`` (..., 3, 3) of the PCC end (CF)1, Eq. 12 (= Exp((-kappa_y, kappa_x, 0))), kappa [rad]."""
    kappa = np.asarray(kappa, dtype=float)
    shape = kappa.shape[:-1]
    r = np.empty(shape + (3, 3))
    _rotations(_flat(kappa, shape, 2), r.reshape(-1, 3, 3))
    return r


def point_position_with_jacobian(q, offset_m) -> tuple[np.ndarray, np.ndarray]:
    """Position [m] (..., 3) in (CF)0 of the point ``offset_m`` [m] along the tip z axis, and ``p_D_q``.

    ``offset_m = 0`` is the end of the PCC part (translation of Eq. 12); ``d_E`` gives the end
    effector and ``d_mk`` the marker (Eq. 46). ``p_D_q`` is (..., 3, 3), columns (l_a, kappa_x, kappa_y).
    :func:`point_kernel` per point.
    """
    q = np.asarray(q, dtype=float)
    offset = np.asarray(offset_m, dtype=float)
    shape = np.broadcast_shapes(q.shape[:-1], offset.shape)
    p, jac = np.empty(shape + (3,)), np.empty(shape + (3, 3))
    _points(_flat(q, shape, 3), _flat(offset[..., None], shape, 1)[:, 0].copy(), p.reshape(-1, 3),
            jac.reshape(-1, 3, 3))
    return p, jac


def tip_pose(q) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 12: ``(base_R_tip (..., 3, 3), base_p_tip (..., 3) [m])`` of the PCC end (CF)1."""
    q = np.asarray(q, dtype=float)
    return rotation(q[..., 1:]), point_position_with_jacobian(q, 0.0)[0]


@njit(cache=True)
def weight_forces_kernel(l_m, weight_n, d_e_m, q_D_l, out):
    """Generalised forces [N] ``out`` (3,) of a weight W = ``weight_n`` [N] at the end effector (``d_E`` =
    ``d_e_m`` [m] along the tip axis, ^1T_E of Eq. 12) on the chamber lengths ``l_m`` (3,) [m], the base
    upright (z up): ``Q = -W dz_E/dl = -W dz_E/dq q_D_l``, with ``q = q_D_l l`` (Eq. 13, ``q_D_l`` =
    :func:`config_matrix`) and ``z_E = l_a a - d_E (b s - 1)`` in this module's series coefficients
    (``s = kappa^2``), so ``dz_E/dl_a = a`` and ``dz_E/dkappa = 2 (l_a a' - d_E (b' s + b)) kappa``."""
    la = q_D_l[0, 0] * l_m[0] + q_D_l[0, 1] * l_m[1] + q_D_l[0, 2] * l_m[2]
    kx = q_D_l[1, 0] * l_m[0] + q_D_l[1, 1] * l_m[1] + q_D_l[1, 2] * l_m[2]
    ky = q_D_l[2, 0] * l_m[0] + q_D_l[2, 1] * l_m[1] + q_D_l[2, 2] * l_m[2]
    s = kx * kx + ky * ky
    a, b, _, da, db, _ = series_coefficients(s)
    per_kappa = 2.0 * (la * da - d_e_m * (db * s + b))
    dz_q0, dz_q1, dz_q2 = a, per_kappa * kx, per_kappa * ky
    for i in range(3):
        out[i] = -weight_n * (dz_q0 * q_D_l[0, i] + dz_q1 * q_D_l[1, i] + dz_q2 * q_D_l[2, i])


def weight_forces(l_m, geometry: Geometry, weight_n: float) -> np.ndarray:
    """:func:`weight_forces_kernel` over lengths (..., 3) [m]: the forces (..., 3) [N]."""
    l_m = np.asarray(l_m, dtype=float)
    rows = np.ascontiguousarray(l_m.reshape(-1, 3))
    out = np.empty_like(rows)
    q_D_l = np.ascontiguousarray(config_matrix(geometry), dtype=float)
    for r in range(rows.shape[0]):
        weight_forces_kernel(rows[r], float(weight_n), float(geometry.end_effector_offset_m), q_D_l, out[r])
    return out.reshape(l_m.shape)


def end_effector_position(q, geometry: Geometry) -> np.ndarray:
    """End effector [m] (..., 3) in (CF)0: ``d_E`` along the tip z axis (Sec. 2.3.1, ^1T_E)."""
    return point_position_with_jacobian(q, geometry.end_effector_offset_m)[0]


@functools.lru_cache(maxsize=16)
def _camera_pose(geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    from models.orientation import rpy_matrix  # (orientation imports this module)

    r = rpy_matrix(*np.deg2rad(geometry.camera_base_rpy_deg))  # Eq. 22
    t = r @ np.array([0.0, 0.0, geometry.camera_top_offset_m]) + np.asarray(geometry.camera_base_translation_m)
    r.flags.writeable = False
    t.flags.writeable = False
    return r, t


def camera_pose(geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """``(cam_R_0 (3, 3), cam_t_0 (3,) [m])``: the base frame (CF)0 in the camera frame, ``cam_p = cam_R_0 0_p +
    cam_t_0``. Eq. 45 has ``cam_R_0 = I`` and ``cam_t_0 = (0, 0, d_top)``; beyond it ``cam_R_0 = Rz Ry Rx`` of
    ``camera_base_rpy_deg`` and ``cam_t_0 = cam_R_0 (0, 0, d_top) + camera_base_translation_m``."""
    return _camera_pose(geometry)


def camera_point(base_p, geometry: Geometry, base_D=None) -> tuple[np.ndarray, np.ndarray | None]:
    """Eq. 45: a point ``base_p`` (..., 3) [m] of (CF)0 in the camera frame, ``cam_R_0 base_p + cam_t_0``
    (:func:`camera_pose`), and its Jacobian ``base_D`` (..., 3, k) in any k coordinates turned into the camera
    frame (None without one). The one composition of the camera's view: the PCC marker here, the backbone's
    (models/backbone.py) and the Cosserat twin's (models/twin/cosserat.py) call it."""
    cam_r_0, cam_t_0 = _camera_pose(geometry)
    cam_p = np.asarray(base_p, dtype=float) @ cam_r_0.T + cam_t_0
    return cam_p, None if base_D is None else np.einsum("ab,...bk->...ak", cam_r_0, base_D)


def marker_position_with_jacobian(q, geometry: Geometry) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 45-46: ``cam_p_marker`` [m] (..., 3) and its ``p_D_q`` (..., 3, 3).

    The marker sits ``d_mk`` along the z axis of (CF)1 (Eq. 46); the camera sees it through
    :func:`camera_point` (Eq. 45: ``cam_R_0 = I``, ``cam_r_top = (0, 0, d_top)`` by default).
    """
    p, jac = point_position_with_jacobian(q, geometry.marker_offset_m)
    cam_p, cam_jac = camera_point(p, geometry, jac)
    assert cam_jac is not None
    return cam_p, cam_jac


def marker_position(q, geometry: Geometry) -> np.ndarray:
    """Eq. 45-46: ``cam_p_marker`` [m] (..., 3)."""
    return marker_position_with_jacobian(q, geometry)[0]


def arc_points(q, geometry: Geometry, n: int = 16) -> np.ndarray:
    """Points (..., n + 1, 3) [m] in (CF)0 along the backbone for drawing the actuator.

    ``n`` points on the PCC arc from the base to the tip (Eq. 28: the point at arc length ``f l_a`` has
    bending ``f kappa``) and the end effector as the last point.
    """
    q = np.asarray(q, dtype=float)
    frac = np.linspace(0.0, 1.0, n)
    qf = q[..., None, :] * frac[:, None]
    arc = point_position_with_jacobian(qf, 0.0)[0]
    tip = end_effector_position(q, geometry)[..., None, :]
    return np.concatenate([arc, tip], axis=-2)


# --- velocity --------------------------------------------------------------------------------------


def body_angular_velocity_with_jacobian(kappa, kappa_dot) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angular velocity [rad/s] (..., 3) of (CF)1 in (CF)1, and its Jacobians (..., 3, 2).

    :func:`body_rate_kernel` per sample, kappa [rad] (..., 2), kappa_dot [rad/s] (..., 2).
    Returns ``(omega, omega_D_kappa, omega_D_kappa_dot)``.
    """
    kappa, kd = np.asarray(kappa, dtype=float), np.asarray(kappa_dot, dtype=float)
    shape = np.broadcast_shapes(kappa.shape[:-1], kd.shape[:-1])
    omega, w_k, w_kd = np.empty(shape + (3,)), np.empty(shape + (3, 2)), np.empty(shape + (3, 2))
    _body_rates(_flat(kappa, shape, 2), _flat(kd, shape, 2), omega.reshape(-1, 3), w_k.reshape(-1, 3, 2),
                w_kd.reshape(-1, 3, 2))
    return omega, w_k, w_kd


def body_angular_velocity(kappa, kappa_dot) -> np.ndarray:
    """Angular velocity [rad/s] (..., 3) of (CF)1 expressed in (CF)1 (see the ``_with_jacobian`` twin)."""
    return body_angular_velocity_with_jacobian(kappa, kappa_dot)[0]
