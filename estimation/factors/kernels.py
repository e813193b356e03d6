"""numba kernels of the measurement factors (gtsam-notes 3: numpy on tiny arrays costs ~100 us a factor).

Each kernel composes the model kernels (models/pcc.py, models/orientation.py, models/series.py: the one
copy of each equation) with the graph's state layout and units; none re-derives the maths. Kernels
write into caller-owned output arrays, so a factor allocates its buffers once. Tested against central
differences and through the factors' ``linearize()`` (tests/estimation/factors/).
"""

from __future__ import annotations

import numpy as np
from numba import njit

from models import orientation, pcc
from models.orientation import mat_mul, mat_vec
from models.series import hermite_basis


@njit(cache=True)
def hermite_weights(tau, dt_s, l0, v0, w0, w1):
    """Fill ``w0, w1`` (6, n), zeroed by the caller, so that ``(l, l')(t_k + tau dt) = w0 S(k) + w1 S(k+1)``
    (cubic Hermite per chamber, models.series.hermite_basis); ``l0`` and ``v0`` are the columns of the
    first length and rate in the state, ``dt_s`` [s] the grid step."""
    h00, h10, h01, h11, d00, d10, d01, d11 = hermite_basis(tau)
    for i in range(3):
        w0[i, l0 + i], w0[i, v0 + i], w0[i + 3, l0 + i], w0[i + 3, v0 + i] = h00, h10 * dt_s, d00 / dt_s, d10
        w1[i, l0 + i], w1[i, v0 + i], w1[i + 3, l0 + i], w1[i + 3, v0 + i] = h01, h11 * dt_s, d01 / dt_s, d11


@njit(cache=True)
def tilt(x0, x1, mount, w0l, w1l, kappa_d_l, m, mount_scale, basis_t, up_meas, r, h0, h1, hm):
    """Tilt factor (estimation.factors.custom.tilt_factor): residual r (2,); H for S(k), S(k+1) (2, 15) and for
    the mounting correction (2, 3). ``up = Exp(mount_scale mount) m up_tip(kappa)`` (Eq. 12, 48-49)."""
    l = mat_vec(w0l, x0) + mat_vec(w1l, x1)
    kx = kappa_d_l[0, 0] * l[0] + kappa_d_l[0, 1] * l[1] + kappa_d_l[0, 2] * l[2]
    ky = kappa_d_l[1, 0] * l[0] + kappa_d_l[1, 1] * l[1] + kappa_d_l[1, 2] * l[2]
    up_tip, d_tip = np.empty(3), np.empty((3, 2))
    orientation.up_tip_kernel(kx, ky, up_tip, d_tip)
    rot, up, up_d_mount = orientation.rotate_with_jacobian(mount * mount_scale, mat_vec(m, up_tip))
    for i in range(2):
        r[i] = basis_t[i, 0] * (up[0] - up_meas[0]) + basis_t[i, 1] * (up[1] - up_meas[1]) \
            + basis_t[i, 2] * (up[2] - up_meas[2])
    j = mat_mul(mat_mul(basis_t, mat_mul(mat_mul(rot, m), d_tip)), kappa_d_l)
    h0[:, :] = mat_mul(j, w0l)
    h1[:, :] = mat_mul(j, w1l)
    hm[:, :] = mat_mul(basis_t, up_d_mount) * mount_scale


@njit(cache=True)
def gyro(x0, x1, bias, mount, w0, w1, kappa_d_l, m, bias_scale, mount_scale, om_meas, r, h0, h1, hm):
    """Gyro factor (estimation.factors.custom.gyro_factor): residual r (3,); H for S(k), S(k+1) (3, 15) and the
    mounting correction (3, 3). ``omega_imu = Exp(mount_scale mount) m omega_tip + bias_scale bias``
    (omega_tip: models.pcc.body_rate_kernel).

    The bias block of H is the constant ``bias_scale I`` and is set by the factor.
    """
    x = mat_vec(w0, x0) + mat_vec(w1, x1)
    kx = kappa_d_l[0, 0] * x[0] + kappa_d_l[0, 1] * x[1] + kappa_d_l[0, 2] * x[2]
    ky = kappa_d_l[1, 0] * x[0] + kappa_d_l[1, 1] * x[1] + kappa_d_l[1, 2] * x[2]
    vx = kappa_d_l[0, 0] * x[3] + kappa_d_l[0, 1] * x[4] + kappa_d_l[0, 2] * x[5]
    vy = kappa_d_l[1, 0] * x[3] + kappa_d_l[1, 1] * x[4] + kappa_d_l[1, 2] * x[5]
    om, w_k, w_kd = np.empty(3), np.empty((3, 2)), np.empty((3, 2))
    pcc.body_rate_kernel(kx, ky, vx, vy, om, w_k, w_kd)
    rot, om_imu, om_d_mount = orientation.rotate_with_jacobian(mount * mount_scale, mat_vec(m, om))
    for i in range(3):
        r[i] = om_imu[i] + bias[i] * bias_scale - om_meas[i]
    rm = mat_mul(rot, m)
    j = np.empty((3, 6))
    j[:, :3] = mat_mul(mat_mul(rm, w_k), kappa_d_l)
    j[:, 3:] = mat_mul(mat_mul(rm, w_kd), kappa_d_l)
    h0[:, :] = mat_mul(j, w0)
    h1[:, :] = mat_mul(j, w1)
    hm[:, :] = om_d_mount * mount_scale
