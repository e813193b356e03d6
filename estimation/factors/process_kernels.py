"""numba residuals of the process factor in graph units (estimation/keys.py): one step of Eq. 19-21 and of
the pressure-driven mechanics (Eq. 21), the disturbance acceleration held over the step.

The physics is models/system.py's step kernels (RK4, ``SUBSTEPS`` substeps, exact chain-rule Jacobians);
these wrappers only scale the graph units to SI and back and add the disturbance. ``kp_array`` is the
parameter record of models/kernel_params.py (``kernel_params.from_params(params)``, shape (1,)); outputs
go into caller-owned arrays.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from models import system

# --- factor residuals (graph units of estimation/keys.py) --------------------------------------------


@njit(cache=True, error_model="numpy")
def dynamics_residual(p0, x0, p1, x1, u, dt_s, substeps, pa_per_unit, m_per_unit, w_scale, with_jacobian,
                      kp_array, r, h_p0, h_x0):
    """The valve-driven rows of the process factor (estimation.factors.custom.process_factor) in graph units.

    The pressure parts ``p`` (3,) [kPa] and mechanical parts ``x = (l, l', w)`` (9,) [mm, mm/s, and w in
    units of ``w_scale`` mm/s^2] of S(k) and S(k+1), u (3,) [m^2]. With the disturbance acceleration
    ``w`` of S(k) held over the step, fills ``r = (p, l, l')(k+1) - step((p, l, l')(k), u) - (0, dt^2/2
    w, dt w)`` (9,) and, if with_jacobian, dr/dp(k) (9, 3) and dr/dx(k) (9, 9).
    """
    if p0.size != 3 or x0.size != 9 or p1.size != 3 or x1.size != 9 or u.size != 3:
        raise ValueError("dynamics_residual: P and u need 3 values, X 9")
    scale_in = np.empty(9)
    scale_in[:3], scale_in[3:] = pa_per_unit, m_per_unit
    x_si, x_next, f, gu = np.empty(9), np.empty(9), np.empty((9, 9)), np.empty((9, 3))
    x_si[:3], x_si[3:] = p0, x0[:6]
    for a in range(9):
        x_si[a] *= scale_in[a]
    system.step_kernel(system.VALVE, x_si, u, dt_s, substeps, with_jacobian, kp_array[0], x_next, f, gu)
    half_dt2, dt_w = 0.5 * dt_s * dt_s * w_scale, dt_s * w_scale
    for a in range(9):
        scale_out = 1.0 / scale_in[a]
        r[a] = (p1[a] if a < 3 else x1[a - 3]) - x_next[a] * scale_out
        if with_jacobian:
            for q in range(9):
                jac = -(scale_out * f[a, q] * scale_in[q])
                if q < 3:
                    h_p0[a, q] = jac
                else:
                    h_x0[a, q - 3] = jac
            for q in range(3):
                h_x0[a, 6 + q] = 0.0
    for c in range(3):
        r[3 + c] -= half_dt2 * x0[6 + c]
        r[6 + c] -= dt_w * x0[6 + c]
        if with_jacobian:
            h_x0[3 + c, 6 + c] = -half_dt2
            h_x0[6 + c, 6 + c] = -dt_w


@njit(cache=True, error_model="numpy")
def mechanics_residual(p0, p1, x0, x1, dt_s, substeps, pa_per_unit, m_per_unit, w_scale, with_jacobian,
                       kp_array, r, h_p0, h_p1, h_x0):
    """The mechanics rows of the process factor without a valve record (estimation.factors.custom.process_factor).

    The pressure parts p(k), p(k+1) (3,) [kPa] and mechanical parts x(k), x(k+1) (9,) [mm, mm/s, and w
    in units of ``w_scale`` mm/s^2] of S. With the disturbance ``w`` of x(k) held over the step, fills
    ``r = (l, l')(k+1) - step_length((l, l')(k), p(k), p(k+1)) - (dt^2/2 w, dt w)`` (6,) and, if
    with_jacobian, dr/dp(k), dr/dp(k+1) (6, 3) and dr/dx(k) (6, 9).
    """
    if p0.size != 3 or p1.size != 3 or x0.size != 9 or x1.size != 9:
        raise ValueError("mechanics_residual: P needs 3 values, X 9")
    y, p_start, p_end = x0[:6] * m_per_unit, p0 * pa_per_unit, p1 * pa_per_unit
    y_next, f, g0, g1 = np.empty(6), np.empty((6, 6)), np.empty((6, 3)), np.empty((6, 3))
    system.step_length_kernel(y, p_start, p_end, dt_s, substeps, with_jacobian, kp_array[0], y_next, f, g0,
                              g1)
    p_scale = pa_per_unit / m_per_unit
    half_dt2, dt_w = 0.5 * dt_s * dt_s * w_scale, dt_s * w_scale
    for a in range(6):
        r[a] = x1[a] - y_next[a] / m_per_unit
        if with_jacobian:
            for q in range(3):
                h_p0[a, q] = -g0[a, q] * p_scale
                h_p1[a, q] = -g1[a, q] * p_scale
            for q in range(6):
                h_x0[a, q] = -f[a, q]
            for q in range(3):
                h_x0[a, 6 + q] = 0.0
    for c in range(3):
        r[c] -= half_dt2 * x0[6 + c]
        r[3 + c] -= dt_w * x0[6 + c]
        if with_jacobian:
            h_x0[c, 6 + c] = -half_dt2
            h_x0[3 + c, 6 + c] = -dt_w


@njit(cache=True, error_model="numpy")
def predict(s, u, valve, dt_s, substeps, pa_per_unit, m_per_unit, w_scale, phi_w, kp_array, out):
    """The mean of the process factors from S(k) = s (15,) in graph units: ``out`` = the S(k+1) at which
    the dynamics (``valve``, input u (3,) [m^2]) or the mechanics with the pressures held have zero
    residual, the disturbance decayed by ``phi_w`` and the gyro bias held."""
    zero, unused = np.zeros(12), np.empty((0, 0))
    if valve:
        r = np.empty(9)
        dynamics_residual(s[0:3], s[3:12], zero[0:3], zero[3:12], u, dt_s, substeps, pa_per_unit, m_per_unit,
                          w_scale, False, kp_array, r, unused, unused)
        for a in range(9):
            out[a] = -r[a]
    else:
        r = np.empty(6)
        mechanics_residual(s[0:3], s[0:3], s[3:12], zero[3:12], dt_s, substeps, pa_per_unit, m_per_unit, w_scale,
                           False, kp_array, r, unused, unused, unused)
        for a in range(3):
            out[a] = s[a]
        for a in range(6):
            out[3 + a] = -r[a]
    for a in range(3):
        out[9 + a] = phi_w * s[9 + a]
        out[12 + a] = s[12 + a]
