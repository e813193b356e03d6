"""numba kernels for the hot factor math (gtsam-notes 3: numpy on tiny arrays costs ~100 us a factor).

Each kernel is the scalar transcription of a model function in models/ and is tested against it
(tests/estimation/test_kernels.py, and through the factors in test_factors.py): the models stay the reference, these only make it fast. Kernels
write into caller-owned output arrays, so a factor allocates its buffers once.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_SMALL_S = 0.1**2  # theta^2 under which the series are used (as models/pcc.py)


@njit(cache=True)
def coefficients(s):
    """``a, b, c`` of models/pcc.py and their derivatives in ``s = theta^2``."""
    if s < _SMALL_S:
        a = 1.0 + s * (-1 / 6 + s * (1 / 120 + s * (-1 / 5040 + s / 362880)))
        b = 0.5 + s * (-1 / 24 + s * (1 / 720 + s * (-1 / 40320 + s / 3628800)))
        c = 1 / 6 + s * (-1 / 120 + s * (1 / 5040 + s * (-1 / 362880 + s / 39916800)))
        da = -1 / 6 + s * (2 / 120 + s * (-3 / 5040 + s * 4 / 362880))
        db = -1 / 24 + s * (2 / 720 + s * (-3 / 40320 + s * 4 / 3628800))
        dc = -1 / 120 + s * (2 / 5040 + s * (-3 / 362880 + s * 4 / 39916800))
        return a, b, c, da, db, dc
    t = np.sqrt(s)
    sn, cs = np.sin(t), np.cos(t)
    a = sn / t
    b = (1.0 - cs) / s
    c = (1.0 - a) / s
    da = (t * cs - sn) / (2.0 * t * s)
    db = (t * sn - 2.0 * (1.0 - cs)) / (2.0 * s * s)
    dc = -(da + c) / s
    return a, b, c, da, db, dc


@njit(cache=True, inline="always")
def _mm(a, b):
    """``a @ b`` by loops: numba's ``@`` calls BLAS, whose per-call cost dominates at these sizes
    (measured: the gyro kernel takes 1.4 us with these, 2.6 us with ``@``)."""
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
def _mv(a, v):
    """``a @ v`` by loops."""
    n, p = a.shape
    out = np.zeros(n)
    for i in range(n):
        for t in range(p):
            out[i] += a[i, t] * v[t]
    return out


@njit(cache=True)
def hermite_weights(tau, dt_s, l0, v0, w0, w1):
    """Fill ``w0, w1`` (6, n), zeroed by the caller, with the cubic Hermite weights of
    estimation.factors.custom.hermite_weights; ``l0`` and ``v0`` are the columns of the first length and rate."""
    t2 = tau * tau
    t3 = t2 * tau
    h00, h10, h01, h11 = 2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + tau, -2 * t3 + 3 * t2, t3 - t2
    d00, d10, d01, d11 = 6 * t2 - 6 * tau, 3 * t2 - 4 * tau + 1, -6 * t2 + 6 * tau, 3 * t2 - 2 * tau
    for i in range(3):
        w0[i, l0 + i], w0[i, v0 + i], w0[i + 3, l0 + i], w0[i + 3, v0 + i] = h00, h10 * dt_s, d00 / dt_s, d10
        w1[i, l0 + i], w1[i, v0 + i], w1[i + 3, l0 + i], w1[i + 3, v0 + i] = h01, h11 * dt_s, d01 / dt_s, d11


@njit(cache=True)
def tangent_basis_t(u, out):
    """``out`` (2, 3): the transpose of models.orientation.tangent_basis(u) for a unit vector u (3,)."""
    k = 1.0 / (1.0 + u[2])
    out[0, 0], out[0, 1], out[0, 2] = 1.0 - k * u[0] * u[0], -k * u[0] * u[1], -u[0]
    out[1, 0], out[1, 1], out[1, 2] = -k * u[0] * u[1], 1.0 - k * u[1] * u[1], -u[1]


@njit(cache=True)
def exp_and_left_jacobian(d):
    """``Exp(d)`` and the left Jacobian ``J_l(d)`` (3, 3) of SO(3) for a rotation vector d (3,) [rad]."""
    s = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    a, b, c, _, _, _ = coefficients(s)
    k = np.zeros((3, 3))
    k[0, 1], k[0, 2], k[1, 2] = -d[2], d[1], -d[0]
    k[1, 0], k[2, 0], k[2, 1] = d[2], -d[1], d[0]
    k2 = _mm(k, k)
    return np.eye(3) + a * k + b * k2, np.eye(3) + b * k + c * k2


@njit(cache=True)
def _rotate_with_jacobian(d, v):
    """``Exp(d) v`` and its derivative in d: ``-[Exp(d) v]x J_l(d)`` (3, 3)."""
    rot, jl = exp_and_left_jacobian(d)
    u = _mv(rot, v)
    ux = np.zeros((3, 3))
    ux[0, 1], ux[0, 2], ux[1, 2] = -u[2], u[1], -u[0]
    ux[1, 0], ux[2, 0], ux[2, 1] = u[2], -u[1], u[0]
    return rot, u, -_mm(ux, jl)


@njit(cache=True)
def tilt(x0, x1, mount, w0l, w1l, kappa_d_l, m, mount_scale, basis_t, up_meas, r, h0, h1, hm):
    """Tilt factor (estimation.factors.custom.tilt_factor): residual r (2,); H for S(k), S(k+1) (2, 15) and for
    the mounting correction (2, 3). ``up = Exp(mount_scale mount) m up_tip(kappa)``."""
    l = _mv(w0l, x0) + _mv(w1l, x1)
    kx = kappa_d_l[0, 0] * l[0] + kappa_d_l[0, 1] * l[1] + kappa_d_l[0, 2] * l[2]
    ky = kappa_d_l[1, 0] * l[0] + kappa_d_l[1, 1] * l[1] + kappa_d_l[1, 2] * l[2]
    s = kx * kx + ky * ky
    a, b, _, da, db, _ = coefficients(s)
    up_tip = np.array([-a * kx, -a * ky, 1.0 - b * s])
    d_tip = np.empty((3, 2))
    d_tip[0, 0], d_tip[0, 1] = -a - 2.0 * da * kx * kx, -2.0 * da * kx * ky
    d_tip[1, 0], d_tip[1, 1] = -2.0 * da * kx * ky, -a - 2.0 * da * ky * ky
    d_tip[2, 0], d_tip[2, 1] = -2.0 * kx * (db * s + b), -2.0 * ky * (db * s + b)
    rot, up, up_d_mount = _rotate_with_jacobian(mount * mount_scale, _mv(m, up_tip))
    for i in range(2):
        r[i] = basis_t[i, 0] * (up[0] - up_meas[0]) + basis_t[i, 1] * (up[1] - up_meas[1]) \
            + basis_t[i, 2] * (up[2] - up_meas[2])
    j = _mm(_mm(basis_t, _mm(_mm(rot, m), d_tip)), kappa_d_l)
    h0[:, :] = _mm(j, w0l)
    h1[:, :] = _mm(j, w1l)
    hm[:, :] = _mm(basis_t, up_d_mount) * mount_scale


@njit(cache=True)
def gyro(x0, x1, bias, mount, w0, w1, kappa_d_l, m, bias_scale, mount_scale, om_meas, r, h0, h1, hm):
    """Gyro factor (estimation.factors.custom.gyro_factor): residual r (3,); H for S(k), S(k+1) (3, 15) and the
    mounting correction (3, 3). ``omega_imu = Exp(mount_scale mount) m omega_tip + bias_scale bias``.

    The bias block of H is the constant ``bias_scale I`` and is set by the factor.
    """
    x = _mv(w0, x0) + _mv(w1, x1)
    kx = kappa_d_l[0, 0] * x[0] + kappa_d_l[0, 1] * x[1] + kappa_d_l[0, 2] * x[2]
    ky = kappa_d_l[1, 0] * x[0] + kappa_d_l[1, 1] * x[1] + kappa_d_l[1, 2] * x[2]
    vx = kappa_d_l[0, 0] * x[3] + kappa_d_l[0, 1] * x[4] + kappa_d_l[0, 2] * x[5]
    vy = kappa_d_l[1, 0] * x[3] + kappa_d_l[1, 1] * x[4] + kappa_d_l[1, 2] * x[5]
    s = kx * kx + ky * ky
    a, b, c, da, db, dc = coefficients(s)
    dot = kx * vx + ky * vy
    cross = kx * vy - ky * vx
    om = np.array([-a * vy - c * ky * dot, a * vx + c * kx * dot, -b * cross])
    w_k = np.empty((3, 2))
    w_kd = np.empty((3, 2))
    w_kd[0, 0], w_kd[0, 1] = -c * kx * ky, -a - c * ky * ky
    w_kd[1, 0], w_kd[1, 1] = a + c * kx * kx, c * kx * ky
    w_kd[2, 0], w_kd[2, 1] = b * ky, -b * kx
    w_k[0, 0] = -da * 2 * kx * vy - dc * 2 * kx * ky * dot - c * ky * vx
    w_k[0, 1] = -da * 2 * ky * vy - dc * 2 * ky * ky * dot - c * (dot + ky * vy)
    w_k[1, 0] = da * 2 * kx * vx + dc * 2 * kx * kx * dot + c * (dot + kx * vx)
    w_k[1, 1] = da * 2 * ky * vx + dc * 2 * ky * kx * dot + c * kx * vy
    w_k[2, 0] = -db * 2 * kx * cross - b * vy
    w_k[2, 1] = -db * 2 * ky * cross + b * vx
    rot, om_imu, om_d_mount = _rotate_with_jacobian(mount * mount_scale, _mv(m, om))
    for i in range(3):
        r[i] = om_imu[i] + bias[i] * bias_scale - om_meas[i]
    rm = _mm(rot, m)
    j = np.empty((3, 6))
    j[:, :3] = _mm(_mm(rm, w_k), kappa_d_l)
    j[:, 3:] = _mm(_mm(rm, w_kd), kappa_d_l)
    h0[:, :] = _mm(j, w0)
    h1[:, :] = _mm(j, w1)
    hm[:, :] = om_d_mount * mount_scale
