"""numba kernels of the process model: one step of Eq. 19-21 and of the pressure-driven mechanics (Eq. 21).

A scalar, per-chamber transcription of models/system.py (``step_with_jacobian``: RK4, ``SUBSTEPS``
substeps, input held over the step; ``step_length_with_jacobian``: pressure linear over the step; exact
chain-rule Jacobians through the stages) with valve.mass_flow_with_jacobian (Eq. 1-4 corrected, laminar
blend), chamber.pressure_rate_with_jacobian (Eq. 20 corrected) and chamber.length_acceleration_with_jacobian
(Eq. 21, the PCHIP stiffness of chamber.stiffness_table_arrays). The tube (``with_tube``) is not
transcribed. The models stay the reference: tests/estimation/test_process_kernels.py holds these to them.

Each chamber is a 3-state ODE ``z = (p, l, l')`` with a 3x3 Jacobian and two input columns (the input at
the start and at the end of the step). The mechanics run the same RK4 with the pressure slot frozen
(rate 0, no coupling) and the pressure as the input, so its (l, l') block is the 2-state step exactly.
Parameters come in as the float64 arrays of :class:`ProcessConstants`; outputs go into caller-owned arrays.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
from numba import njit
from numba.np.unsafe.ndarray import to_fixed_tuple

from models import chamber, system, valve
from models.twin.bench import stiffness_kernel
from models.params import Params

# Layout of ProcessConstants.gas.
_SUPPLY, _ATM, _INV_SQRT_T, _ALPHA_IN, _ALPHA_OUT, _ALPHA, _L0 = 0, 1, 2, 3, 4, 5, 6
_R_CRIT, _R_TOP, _PSI_CHOKED, _C_UNCHOKED, _LAM_A, _LAM_B = 7, 8, 9, 10, 11, 12
_E_2K, _E_K1K, _P_FLOOR = 13, 14, 15  # exponents 2/k, (k+1)/k
_N_GAS = 16
# Layout of a row of ProcessConstants.chamber.
_AREA, _MASS, _DAMPING, _RT_A = 0, 1, 2, 3
# Rate models of _rk4.
_VALVE, _LENGTH = 0, 1


class ProcessConstants(NamedTuple):
    """The process model's parameters as float64 arrays (built by :func:`constants`).

    gas (16,): pressures, heat coefficients, l0 and the flow-function constants (layout ``_SUPPLY`` ...);
    chamber (3, 4): per chamber area [m^2], mass [kg], damping [N s/m], R T / area [J/(kg m^2)];
    breaks (n,), coefs (3, n+1, 4): the stiffness curves (chamber.stiffness_table_arrays).
    """

    gas: np.ndarray
    chamber: np.ndarray
    breaks: np.ndarray
    coefs: np.ndarray


@functools.lru_cache(maxsize=16)
def constants(params: Params) -> ProcessConstants:
    """The :class:`ProcessConstants` of ``params`` (cached per Params; the arrays are read-only)."""
    gas, ch = params.gas, params.chamber
    k = gas.heat_capacity_ratio
    g = np.zeros(_N_GAS)
    g[_SUPPLY], g[_ATM] = gas.supply_pa, gas.atmosphere_pa
    g[_INV_SQRT_T] = 1.0 / math.sqrt(gas.temperature_k)
    g[_ALPHA_IN], g[_ALPHA_OUT], g[_ALPHA] = ch.alpha_in, ch.alpha_out, ch.alpha
    g[_L0] = params.geometry.l0_m
    g[_R_CRIT], g[_R_TOP] = valve.critical_ratio(k), 1.0 - valve.LAMINAR_RATIO
    g[_PSI_CHOKED] = math.sqrt(k / gas.gas_constant_j_kg_k * (2.0 / (k + 1.0)) ** ((k + 1.0) / (k - 1.0)))
    g[_C_UNCHOKED] = math.sqrt(2.0 * k / (gas.gas_constant_j_kg_k * (k - 1.0)))
    g[_E_2K], g[_E_K1K] = 2.0 / k, (k + 1.0) / k
    g[_P_FLOOR] = valve._P_FLOOR_PA
    lam = valve.LAMINAR_RATIO
    if lam > 0.0:  # the quadratic a s + b s^2 matching the unchoked value and slope at s = lam
        value, slope_r = _unchoked(g[_R_TOP], tuple(g))
        slope_s = -slope_r
        g[_LAM_A] = 2.0 * value / lam - slope_s
        g[_LAM_B] = (slope_s * lam - value) / lam**2
    per_chamber = np.column_stack([ch.area_m2, ch.mass_kg, ch.damping_ns_m,
                                   gas.gas_constant_j_kg_k * gas.temperature_k / ch.area_m2]).astype(float)
    g.flags.writeable = per_chamber.flags.writeable = False  # shared by every caller of the cache
    breaks, coefs = chamber.stiffness_table_arrays(ch)  # read-only, C-contiguous
    return ProcessConstants(g, per_chamber, breaks, coefs)


# --- rates of one chamber (gas: ProcessConstants.gas as a tuple, cham: a row of ProcessConstants.chamber) --


@njit(cache=True, error_model="numpy", inline="always")
def _unchoked(r, gas):
    """Unchoked Psi(r) of Eq. 3 (corrected) and dPsi/dr; ``r^(2/k - 1) = r^(2/k) / r`` saves two powers."""
    r_2k, r_k1k = r ** gas[_E_2K], r ** gas[_E_K1K]
    inner = r_2k - r_k1k
    if inner < 1e-300:
        inner = 1e-300
    root = np.sqrt(inner)
    d_inner = (gas[_E_2K] * r_2k - gas[_E_K1K] * r_k1k) / r
    return gas[_C_UNCHOKED] * root, gas[_C_UNCHOKED] * d_inner / (2.0 * root)


@njit(cache=True, error_model="numpy", inline="always")
def _psi(r, gas):
    """Psi(r) and dPsi/dr (valve._psi_and_derivative): choked, unchoked, laminar blend, 0 from r = 1."""
    if r > 1.0:
        return 0.0, 0.0
    if r > gas[_R_TOP]:  # laminar blend (r_top = 1 without it); at r = 1 the left limit of the slope
        s = 1.0 - r
        psi, dpsi = gas[_LAM_A] * s + gas[_LAM_B] * s * s, -(gas[_LAM_A] + 2.0 * gas[_LAM_B] * s)
    elif r <= gas[_R_CRIT]:
        psi, dpsi = gas[_PSI_CHOKED], 0.0
    else:
        psi, dpsi = _unchoked(r, gas)
    if r >= 1.0:
        psi = 0.0
    return psi, dpsi


@njit(cache=True, error_model="numpy", inline="always")
def _mass_flow(u, p, gas):
    """Signed valve mass flow into the chamber and its derivatives (valve.mass_flow_with_jacobian, Eq. 1).

    Returns (mdot [kg/s], dmdot/dp, dmdot/du); at u = 0 the supply side's derivative.
    """
    if u >= 0.0:
        p_res, side = gas[_SUPPLY], 1.0
    else:
        p_res, side = gas[_ATM], -1.0
    if p_res < gas[_P_FLOOR]:
        p_res = gas[_P_FLOOR]
    if p < gas[_P_FLOOR]:
        p = gas[_P_FLOOR]
    if p <= p_res:  # inflow: Q = p_r Psi(p / p_r)
        r = p / p_res
        psi, dpsi = _psi(r, gas)
        q, q_d_p = p_res * psi, dpsi
    else:  # outflow: Q = -p Psi(p_r / p)
        r = p_res / p
        psi, dpsi = _psi(r, gas)
        q, q_d_p = -p * psi, r * dpsi - psi
    magnitude = abs(u) * gas[_INV_SQRT_T]
    return magnitude * q, magnitude * q_d_p, side * gas[_INV_SQRT_T] * q


@njit(cache=True, error_model="numpy", inline="always")
def _acceleration(i, p, l, v, gas, cham, breaks, coefs):
    """l'' of chamber i (Eq. 21, chamber.length_acceleration_with_jacobian) and d/d(p, l, l')."""
    area, mass, damping, l0 = cham[_AREA], cham[_MASS], cham[_DAMPING], gas[_L0]
    s, s_d_eps = stiffness_kernel(i, (l - l0) / l0, breaks, coefs)
    acc = (area * (p - gas[_ATM]) - 2.0 * area * s - damping * v) / mass
    return acc, area / mass, -2.0 * area * s_d_eps / (l0 * mass), -damping / mass


@njit(cache=True, error_model="numpy", inline="always")
def _rates(model, i, z, w, gas, cham, breaks, coefs):
    """Chamber i at z = (p, l, l') and input w: (z' (3), dz'/dz (9, row-major 3x3), dz'/dw (3)).

    _VALVE: Eq. 20-21 driven by the valve input w = u [m^2] (system._chamber_rates). _LENGTH: Eq. 21
    driven by the pressure w [Pa] (system._length_rates); the pressure slot z[0] is frozen.
    """
    l, v = z[1], z[2]
    if model == _VALVE:
        p = z[0]
        mdot, m_d_p, m_d_u = _mass_flow(w, p, gas)
        heat = gas[_ALPHA_IN] if mdot >= 0.0 else gas[_ALPHA_OUT]
        flow_term = cham[_RT_A] * heat * mdot / l
        pdot = flow_term - gas[_ALPHA] * p * v / l
        pd_d_m = cham[_RT_A] * heat / l
        acc, a_d_p, a_d_l, a_d_v = _acceleration(i, p, l, v, gas, cham, breaks, coefs)
        jac = (-gas[_ALPHA] * v / l + pd_d_m * m_d_p, -pdot / l, -gas[_ALPHA] * p / l,
               0.0, 0.0, 1.0,
               a_d_p, a_d_l, a_d_v)
        return (pdot, v, acc), jac, (pd_d_m * m_d_u, 0.0, 0.0)
    acc, a_d_p, a_d_l, a_d_v = _acceleration(i, w, l, v, gas, cham, breaks, coefs)
    return (0.0, v, acc), (0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, a_d_l, a_d_v), (0.0, 0.0, a_d_p)


# --- RK4 of one chamber: vectors as 3-tuples, matrices as row-major tuples (3x3: 9, 3x2: 6) -----------

_ZERO3 = (0.0, 0.0, 0.0)
_ZERO6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_ZERO9 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_EYE9 = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


@njit(cache=True, error_model="numpy", inline="always")
def _lin3(x, c, y):
    """x + c y (3)."""
    return x[0] + c * y[0], x[1] + c * y[1], x[2] + c * y[2]


@njit(cache=True, error_model="numpy", inline="always")
def _lin6(x, c, y):
    """x + c y (6)."""
    return x[0] + c * y[0], x[1] + c * y[1], x[2] + c * y[2], x[3] + c * y[3], x[4] + c * y[4], x[5] + c * y[5]


@njit(cache=True, error_model="numpy", inline="always")
def _lin9(x, c, y):
    """x + c y (9)."""
    return (x[0] + c * y[0], x[1] + c * y[1], x[2] + c * y[2], x[3] + c * y[3], x[4] + c * y[4],
            x[5] + c * y[5], x[6] + c * y[6], x[7] + c * y[7], x[8] + c * y[8])


@njit(cache=True, error_model="numpy", inline="always")
def _mul33(a, b):
    """a @ b, both 3x3."""
    return (a[0] * b[0] + a[1] * b[3] + a[2] * b[6], a[0] * b[1] + a[1] * b[4] + a[2] * b[7],
            a[0] * b[2] + a[1] * b[5] + a[2] * b[8],
            a[3] * b[0] + a[4] * b[3] + a[5] * b[6], a[3] * b[1] + a[4] * b[4] + a[5] * b[7],
            a[3] * b[2] + a[4] * b[5] + a[5] * b[8],
            a[6] * b[0] + a[7] * b[3] + a[8] * b[6], a[6] * b[1] + a[7] * b[4] + a[8] * b[7],
            a[6] * b[2] + a[7] * b[5] + a[8] * b[8])


@njit(cache=True, error_model="numpy", inline="always")
def _mul32(a, b):
    """a @ b, a 3x3, b 3x2."""
    return (a[0] * b[0] + a[1] * b[2] + a[2] * b[4], a[0] * b[1] + a[1] * b[3] + a[2] * b[5],
            a[3] * b[0] + a[4] * b[2] + a[5] * b[4], a[3] * b[1] + a[4] * b[3] + a[5] * b[5],
            a[6] * b[0] + a[7] * b[2] + a[8] * b[4], a[6] * b[1] + a[7] * b[3] + a[8] * b[5])


@njit(cache=True, error_model="numpy")
def _rk4(model, i, z, w_start, w_end, dt_s, substeps, with_jacobian, gas, cham, breaks, coefs):
    """One RK4 step of chamber i (system._rk4), the input linear from w_start to w_end over the step.

    z = (p, l, l'). Returns (z_next, dz_next/dz (3x3), dz_next/d(w_start, w_end) (3x2)); the Jacobians are
    the identity and zero unless with_jacobian. Sums accumulate in the reference's order.
    """
    h = dt_s / substeps
    h6 = h / 6.0
    d_z, d_w = _EYE9, _ZERO6
    for step in range(substeps):
        s0, s1 = step / substeps, (step + 1) / substeps
        k, m, n = _ZERO3, _ZERO9, _ZERO6
        k_sum, m_sum, n_sum = _ZERO3, _ZERO9, _ZERO6
        for stage in range(4):
            if stage == 0:
                s, c, weight = s0, 0.0, 1.0
            elif stage < 3:
                s, c, weight = 0.5 * (s0 + s1), 0.5 * h, 2.0
            else:
                s, c, weight = s1, h, 1.0
            zs = z if stage == 0 else _lin3(z, c, k)
            k, jac, b = _rates(model, i, zs, w_start + s * (w_end - w_start), gas, cham, breaks, coefs)
            k_sum = _lin3(k_sum, weight, k)
            if with_jacobian:
                b_w = (b[0] * (1.0 - s), b[0] * s, b[1] * (1.0 - s), b[1] * s, b[2] * (1.0 - s), b[2] * s)
                if stage == 0:  # m1 = j1, n1 = b1
                    m, n = jac, b_w
                else:  # m = j (I + c m_prev), n = j (c n_prev) + b
                    m = _mul33(jac, _lin9(_EYE9, c, m))
                    n = _lin6(_mul32(jac, _lin6(_ZERO6, c, n)), 1.0, b_w)
                m_sum, n_sum = _lin9(m_sum, weight, m), _lin6(n_sum, weight, n)
        z = _lin3(z, h6, k_sum)
        if with_jacobian:  # local_z = I + h/6 m_sum: d_z <- local_z d_z, d_w <- local_z d_w + h/6 n_sum
            local_z = _lin9(_EYE9, h6, m_sum)
            d_z, d_w = _mul33(local_z, d_z), _lin6(_mul32(local_z, d_w), h6, n_sum)
    return z, d_z, d_w


# --- whole steps (SI) --------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _step_into(x, u, dt_s, substeps, with_jacobian, g, ch, breaks, coefs, x_next, f, gu):
    """Eq. 19-21 over one step, u held (system.step_with_jacobian).

    x (9,), u (3,) -> x_next (9,), F = dx_next/dx (9, 9), G = dx_next/du (9, 3) (F, G only if with_jacobian).
    """
    gas = to_fixed_tuple(g, _N_GAS)
    if with_jacobian:
        f[:, :] = 0.0
        gu[:, :] = 0.0
    for i in range(3):
        cham = (ch[i, 0], ch[i, 1], ch[i, 2], ch[i, 3])
        z, d_z, d_w = _rk4(_VALVE, i, (x[i], x[3 + i], x[6 + i]), u[i], u[i], dt_s, substeps, with_jacobian,
                           gas, cham, breaks, coefs)
        for a in range(3):
            x_next[3 * a + i] = z[a]
            if with_jacobian:
                for q in range(3):
                    f[3 * a + i, 3 * q + i] = d_z[3 * a + q]
                gu[3 * a + i, i] = d_w[2 * a] + d_w[2 * a + 1]


@njit(cache=True, error_model="numpy")
def _step_length_into(y, p_start, p_end, dt_s, substeps, with_jacobian, g, ch, breaks, coefs, y_next, f, g0, g1):
    """Eq. 21 over one step, pressure linear from p_start to p_end (system.step_length_with_jacobian).

    y (6,), pressures (3,) -> y_next (6,), dy_next/dy (6, 6), dy_next/dp_start, dy_next/dp_end (6, 3) (the
    Jacobians only if with_jacobian).
    """
    gas = to_fixed_tuple(g, _N_GAS)
    if with_jacobian:
        f[:, :] = 0.0
        g0[:, :] = 0.0
        g1[:, :] = 0.0
    for i in range(3):
        cham = (ch[i, 0], ch[i, 1], ch[i, 2], ch[i, 3])
        z, d_z, d_w = _rk4(_LENGTH, i, (0.0, y[i], y[3 + i]), p_start[i], p_end[i], dt_s, substeps,
                           with_jacobian, gas, cham, breaks, coefs)
        for a in range(2):  # rows and columns 1, 2 of the chamber's 3x3: (l, l')
            y_next[3 * a + i] = z[a + 1]
            if with_jacobian:
                for q in range(2):
                    f[3 * a + i, 3 * q + i] = d_z[3 * (a + 1) + q + 1]
                g0[3 * a + i, i] = d_w[2 * (a + 1)]
                g1[3 * a + i, i] = d_w[2 * (a + 1) + 1]


# --- factor residuals (graph units of estimation/keys.py) --------------------------------------------


@njit(cache=True, error_model="numpy")
def dynamics_residual(p0, x0, p1, x1, u, dt_s, substeps, pa_per_unit, m_per_unit, w_scale, with_jacobian,
                      g, ch, breaks, coefs, r, h_p0, h_x0):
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
    _step_into(x_si, u, dt_s, substeps, with_jacobian, g, ch, breaks, coefs, x_next, f, gu)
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
                       g, ch, breaks, coefs, r, h_p0, h_p1, h_x0):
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
    _step_length_into(y, p_start, p_end, dt_s, substeps, with_jacobian, g, ch, breaks, coefs, y_next, f, g0, g1)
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
def predict(s, u, valve, dt_s, substeps, pa_per_unit, m_per_unit, w_scale, phi_w, g, ch, breaks, coefs, out):
    """The mean of the process factors from S(k) = s (15,) in graph units: ``out`` = the S(k+1) at which
    the dynamics (``valve``, input u (3,) [m^2]) or the mechanics with the pressures held have zero
    residual, the disturbance decayed by ``phi_w`` and the gyro bias held."""
    zero, unused = np.zeros(12), np.empty((0, 0))
    if valve:
        r = np.empty(9)
        dynamics_residual(s[0:3], s[3:12], zero[0:3], zero[3:12], u, dt_s, substeps, pa_per_unit, m_per_unit,
                          w_scale, False, g, ch, breaks, coefs, r, unused, unused)
        for a in range(9):
            out[a] = -r[a]
    else:
        r = np.empty(6)
        mechanics_residual(s[0:3], s[0:3], s[3:12], zero[3:12], dt_s, substeps, pa_per_unit, m_per_unit, w_scale,
                           False, g, ch, breaks, coefs, r, unused, unused, unused)
        for a in range(3):
            out[a] = s[a]
        for a in range(6):
            out[3 + a] = -r[a]
    for a in range(3):
        out[9 + a] = phi_w * s[9 + a]
        out[12 + a] = s[12 + a]


# --- Python-facing helpers (SI, one state) -----------------------------------------------------------


def _vector(x, n: int, name: str) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=float)
    if x.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {x.shape}")
    return x


def step_with_jacobian(x, u_m2, dt_s: float, consts: ProcessConstants, substeps: int = system.SUBSTEPS):
    """One step of ``dt_s`` [s], u held (system.step_with_jacobian): ``(x_next (9,), F (9, 9), G (9, 3))``.

    x (9,) = (p [Pa], l [m], l' [m/s]), u_m2 (3,) signed; G at u = 0 is the supply side's derivative.
    """
    x_next, f, gu = np.empty(9), np.empty((9, 9)), np.empty((9, 3))
    _step_into(_vector(x, 9, "x"), _vector(u_m2, 3, "u_m2"), float(dt_s), substeps, True, *consts, x_next, f, gu)
    return x_next, f, gu


def step(x, u_m2, dt_s: float, consts: ProcessConstants, substeps: int = system.SUBSTEPS) -> np.ndarray:
    """One step of ``dt_s`` [s], u held (system.step): x_next (9,); see :func:`step_with_jacobian`."""
    x_next, unused = np.empty(9), np.empty((0, 0))
    _step_into(_vector(x, 9, "x"), _vector(u_m2, 3, "u_m2"), float(dt_s), substeps, False, *consts, x_next,
               unused, unused)
    return x_next


def step_length_with_jacobian(x_len, p_start_pa, p_end_pa, dt_s: float, consts: ProcessConstants,
                              substeps: int = system.SUBSTEPS):
    """One step of the mechanics, pressure linear over the step (system.step_length_with_jacobian).

    x_len (6,) = (l [m], l' [m/s]), pressures (3,) absolute [Pa]. Returns (y_next (6,), dy_next/dy (6, 6),
    dy_next/dp_start (6, 3), dy_next/dp_end (6, 3)).
    """
    y_next, f, g0, g1 = np.empty(6), np.empty((6, 6)), np.empty((6, 3)), np.empty((6, 3))
    _step_length_into(_vector(x_len, 6, "x_len"), _vector(p_start_pa, 3, "p_start_pa"),
                      _vector(p_end_pa, 3, "p_end_pa"), float(dt_s), substeps, True, *consts, y_next, f, g0, g1)
    return y_next, f, g0, g1


def step_length(x_len, p_start_pa, p_end_pa, dt_s: float, consts: ProcessConstants,
                substeps: int = system.SUBSTEPS) -> np.ndarray:
    """One step of the mechanics (system.step_length): y_next (6,); see :func:`step_length_with_jacobian`."""
    y_next, unused = np.empty(6), np.empty((0, 0))
    _step_length_into(_vector(x_len, 6, "x_len"), _vector(p_start_pa, 3, "p_start_pa"),
                      _vector(p_end_pa, 3, "p_end_pa"), float(dt_s), substeps, False, *consts, y_next,
                      unused, unused, unused)
    return y_next
