"""The estimator's process model: ``x' = f(x, u)`` (Eq. 19-21) and its fixed-step discretisation.

State ``x = (p1, p2, p3, l1, l2, l3, l'1, l'2, l'3)`` (..., 9) [Pa absolute, m, m/s]; the paper's Eq. 19
orders it ``(p, l', l)``, ours is ``(p, l, l')``. Input ``u = c_f A`` (..., 3) [m^2], signed (models/valve.py).
The valve acts at once (no spool, Sec. 2.4.1) and, unless ``with_tube``, the tube is neglected (Sec. 2.2);
``with_tube=True`` scales the valve flow by the attenuation of Eq. 10 (no delay). The chambers are
independent, so every Jacobian is block diagonal over the chamber index.

Discretisation: classical RK4, ``SUBSTEPS = 2`` substeps per step, input held over the step (zero-order
hold; :func:`step_length_with_jacobian` holds the pressure first-order instead), Jacobians by the exact
chain rule through the stages. The fastest mode is the open valve near equal pressures, inside the laminar
blend of models/valve.py: ~ -460 1/s at the smallest volume, so ``|lambda h| ~ 1.2`` for h = 2.5 ms (RK4 is
stable to 2.78; its amplification stays positive, so no sign flips). Measured at dt = 5 ms against
``solve_ivp`` (DOP853, rtol 1e-10) over full-open valve steps and sine inputs from atmosphere (0.3 MPa, 28
mm, 0.3 m/s excursions): max errors 0.23 Pa, 36 nm, 2.3 um/s (one substep: 5 Pa, 0.6 um, 41 um/s); the
pressure-driven mechanics under a 3 Hz, +-70 kPa sine: 0.22 um, 21 um/s (order ~3.3: the stiffness
spline is C1, not C2, at its breaks).

The program runs the numba kernels here (:func:`step_kernel`, :func:`step_length_kernel`: one step of
all three chambers, exact Jacobians; models/kernel_params.py's record ``kp``); each chamber is a 3-state
ODE ``z = (p, l, l')`` with a 3x3 Jacobian and two input columns (the input at the start and at the end
of the step). The mechanics run the same RK4 with the pressure slot frozen (rate 0, no coupling) and the
pressure as the input, so its (l, l') block is the 2-state step exactly. The numpy functions (any leading
axes) loop the kernels.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from models import chamber, kernel_params, tube, valve
from models.params import Params

SUBSTEPS = 2
# Rate models of rates_kernel: the valve-driven chamber (without, with the tube), the pressure-driven mechanics.
VALVE, VALVE_TUBE, LENGTH = 0, 1, 2


@njit(cache=True, error_model="numpy", inline="always")
def rates_kernel(model, i, z, w, kp):
    """Chamber i at z = (p, l, l') [Pa, m, m/s] and input w: (z' (3), dz'/dz (9, row-major 3x3), dz'/dw (3)).

    VALVE: Eq. 20-21 driven by the valve input w = u [m^2] (Eq. 1, the gas at ``kp.temperature_k``);
    VALVE_TUBE: the same with the valve flow attenuated by the tube (Eq. 9-10, no delay); LENGTH: Eq. 21
    driven by the pressure w [Pa], the pressure slot z[0] frozen (rate 0).
    """
    l, v = z[1], z[2]
    if model == LENGTH:
        acc, a_d_p, a_d_l, a_d_v = chamber.length_acceleration_kernel(i, w, l, v, kp)
        return (0.0, v, acc), (0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, a_d_l, a_d_v), (0.0, 0.0, a_d_p)
    p = z[0]
    mdot, m_d_p, m_d_u = valve.mass_flow_kernel(w, p, kp.temperature_k, kp)
    if model == VALVE_TUBE:
        mdot, t_d_m, t_d_p = tube.attenuated_flow_kernel(mdot, p, kp)
        m_d_p, m_d_u = t_d_m * m_d_p + t_d_p, t_d_m * m_d_u
    pdot, pd_d_p, pd_d_l, pd_d_v, pd_d_m = chamber.pressure_rate_kernel(i, p, l, v, mdot, kp)
    acc, a_d_p, a_d_l, a_d_v = chamber.length_acceleration_kernel(i, p, l, v, kp)
    jac = (pd_d_p + pd_d_m * m_d_p, pd_d_l, pd_d_v,
           0.0, 0.0, 1.0,
           a_d_p, a_d_l, a_d_v)
    return (pdot, v, acc), jac, (pd_d_m * m_d_u, 0.0, 0.0)


@njit(cache=True, error_model="numpy")
def _rates_many(model, x, w, kp_array, xdot, a, b):
    """rates_kernel of every chamber of every row: x (N, 9) or (N, 6) for LENGTH, w (N, 3); fills xdot
    like x, a = dxdot/dx (N, n, n), b = dxdot/dw (N, n, 3)."""
    kp = kp_array[0]
    a[:] = 0.0
    b[:] = 0.0
    kinds = 2 if model == LENGTH else 3
    for row in range(x.shape[0]):
        for i in range(3):
            if model == LENGTH:
                z = (0.0, x[row, i], x[row, 3 + i])
            else:
                z = (x[row, i], x[row, 3 + i], x[row, 6 + i])
            zdot, jac, bw = rates_kernel(model, i, z, w[row, i], kp)
            first = 3 - kinds  # LENGTH drops the frozen pressure slot
            for m in range(kinds):
                xdot[row, 3 * m + i] = zdot[first + m]
                b[row, 3 * m + i, i] = bw[first + m]
                for q in range(kinds):
                    a[row, 3 * m + i, 3 * q + i] = jac[3 * (first + m) + first + q]


@njit(cache=True, error_model="numpy")
def _step_one(model, x, u, dt_s, substeps, kp_array, x_next, f, gu):
    step_kernel(model, x, u, dt_s, substeps, True, kp_array[0], x_next, f, gu)


@njit(cache=True, error_model="numpy")
def _step_length_one(y, p_start, p_end, dt_s, substeps, kp_array, y_next, f, g0, g1):
    step_length_kernel(y, p_start, p_end, dt_s, substeps, True, kp_array[0], y_next, f, g0, g1)


@njit(cache=True, error_model="numpy")
def _step_many(model, x, u, dt_s, substeps, kp_array, x_next, f, gu):
    kp = kp_array[0]
    for row in range(x.shape[0]):
        step_kernel(model, x[row], u[row], dt_s, substeps, True, kp, x_next[row], f[row], gu[row])


@njit(cache=True, error_model="numpy")
def _step_length_many(y, p_start, p_end, dt_s, substeps, kp_array, y_next, f, g0, g1):
    kp = kp_array[0]
    for row in range(y.shape[0]):
        step_length_kernel(y[row], p_start[row], p_end[row], dt_s, substeps, True, kp, y_next[row], f[row],
                           g0[row], g1[row])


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
def rk4_kernel(model, i, z, w_start, w_end, dt_s, substeps, with_jacobian, kp):
    """One RK4 step of chamber i (Eq. 19-21), the input w linear from w_start to w_end over the step.

    z = (p, l, l'). Returns (z_next, dz_next/dz (3x3), dz_next/d(w_start, w_end) (3x2)); the Jacobians are
    the identity and zero unless with_jacobian; ``model`` as :func:`rates_kernel`.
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
            k, jac, b = rates_kernel(model, i, zs, w_start + s * (w_end - w_start), kp)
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


# --- whole steps of the three chambers (SI) -------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def step_kernel(model, x, u, dt_s, substeps, with_jacobian, kp, x_next, f, gu):
    """Eq. 19-21 over one step, u held (``model`` VALVE, or VALVE_TUBE with the tube's attenuation).

    x (9,), u (3,) -> x_next (9,), F = dx_next/dx (9, 9), G = dx_next/du (9, 3) (F, G only if with_jacobian).
    """
    if with_jacobian:
        f[:, :] = 0.0
        gu[:, :] = 0.0
    for i in range(3):
        z, d_z, d_w = rk4_kernel(model, i, (x[i], x[3 + i], x[6 + i]), u[i], u[i], dt_s, substeps, with_jacobian,
                           kp)
        for a in range(3):
            x_next[3 * a + i] = z[a]
            if with_jacobian:
                for q in range(3):
                    f[3 * a + i, 3 * q + i] = d_z[3 * a + q]
                gu[3 * a + i, i] = d_w[2 * a] + d_w[2 * a + 1]


@njit(cache=True, error_model="numpy")
def step_length_kernel(y, p_start, p_end, dt_s, substeps, with_jacobian, kp, y_next, f, g0, g1):
    """Eq. 21 over one step, pressure linear from p_start to p_end.

    y (6,), pressures (3,) -> y_next (6,), dy_next/dy (6, 6), dy_next/dp_start, dy_next/dp_end (6, 3) (the
    Jacobians only if with_jacobian).
    """
    if with_jacobian:
        f[:, :] = 0.0
        g0[:, :] = 0.0
        g1[:, :] = 0.0
    for i in range(3):
        z, d_z, d_w = rk4_kernel(LENGTH, i, (0.0, y[i], y[3 + i]), p_start[i], p_end[i], dt_s, substeps,
                           with_jacobian, kp)
        for a in range(2):  # rows and columns 1, 2 of the chamber's 3x3: (l, l')
            y_next[3 * a + i] = z[a + 1]
            if with_jacobian:
                for q in range(2):
                    f[3 * a + i, 3 * q + i] = d_z[3 * (a + 1) + q + 1]
                g0[3 * a + i, i] = d_w[2 * (a + 1)]
                g1[3 * a + i, i] = d_w[2 * (a + 1) + 1]



# --- numpy wrappers (any leading axes) ----------------------------------------------------------------


def _rows(*arrays_in):
    """Broadcast the leading axes of (..., k) arrays: (lead shape, [(N, k) C-contiguous copies])."""
    arrays = [np.asarray(a, dtype=float) for a in arrays_in]
    lead = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
    rows = [np.ascontiguousarray(np.broadcast_to(a, lead + a.shape[-1:]).reshape(-1, a.shape[-1])) for a in arrays]
    return lead, rows


def _model(with_tube: bool) -> int:
    return VALVE_TUBE if with_tube else VALVE


def f_with_jacobian(x, u_m2, params: Params, with_tube: bool = False):
    """``x' = f(x, u)`` (Eq. 19-21) with ``A = dx'/dx`` (..., 9, 9) and ``B = dx'/du`` (..., 9, 3).

    x (..., 9), u_m2 (..., 3), leading axes broadcast. B at ``u = 0`` is the supply side's (right)
    derivative (models/valve.py).
    """
    lead, (x, u) = _rows(x, u_m2)
    n = x.shape[0]
    xdot, a, b = np.empty((n, 9)), np.empty((n, 9, 9)), np.empty((n, 9, 3))
    _rates_many(_model(with_tube), x, u, kernel_params.from_params(params), xdot, a, b)
    return xdot.reshape(lead + (9,)), a.reshape(lead + (9, 9)), b.reshape(lead + (9, 3))


def f(x, u_m2, params: Params, with_tube: bool = False) -> np.ndarray:
    """``x' = f(x, u)`` (Eq. 19-21): (p', l', l'') (..., 9) in [Pa/s, m/s, m/s^2]."""
    return f_with_jacobian(x, u_m2, params, with_tube)[0]


def step_with_jacobian(x, u_m2, dt_s: float, params: Params, with_tube: bool = False,
                       substeps: int = SUBSTEPS):
    """One step of ``dt_s`` [s] with u held (:func:`step_kernel`): ``(x_next (..., 9), F = dx_next/dx
    (..., 9, 9), G = dx_next/du (..., 9, 3))``; G at u = 0 is the supply side's derivative."""
    x, u = np.asarray(x, dtype=float), np.asarray(u_m2, dtype=float)
    if x.shape == (9,) and u.shape == (3,):  # one state (the EKF's step): no broadcasting
        x_next, f_, g = np.empty(9), np.empty((9, 9)), np.empty((9, 3))
        _step_one(_model(with_tube), x, u, float(dt_s), substeps, kernel_params.from_params(params), x_next, f_, g)
        return x_next, f_, g
    lead, (x, u) = _rows(x, u)
    n = x.shape[0]
    x_next, f_, g = np.empty((n, 9)), np.empty((n, 9, 9)), np.empty((n, 9, 3))
    _step_many(_model(with_tube), x, u, float(dt_s), substeps, kernel_params.from_params(params), x_next, f_, g)
    return x_next.reshape(lead + (9,)), f_.reshape(lead + (9, 9)), g.reshape(lead + (9, 3))


def step(x, u_m2, dt_s: float, params: Params, with_tube: bool = False, substeps: int = SUBSTEPS) -> np.ndarray:
    """One step of ``dt_s`` [s] with u held (RK4, ``substeps`` substeps): x_next (..., 9)."""
    return step_with_jacobian(x, u_m2, dt_s, params, with_tube, substeps)[0]


# --- pressure-driven mechanics (logs without valve commands) -----------------------------------------


def f_length_with_jacobian(x_len, p_pa, params: Params):
    """Mechanics driven by given pressures (Eq. 21): ``y' = (l', l'')`` for ``y = (l1..3, l'1..3)``.

    x_len (..., 6) [m, m/s], p_pa (..., 3) absolute [Pa]. Returns (y' (..., 6), dy'/dy (..., 6, 6),
    dy'/dp (..., 6, 3)).
    """
    lead, (y, p) = _rows(x_len, p_pa)
    n = y.shape[0]
    ydot, a, b = np.empty((n, 6)), np.empty((n, 6, 6)), np.empty((n, 6, 3))
    _rates_many(LENGTH, y, p, kernel_params.from_params(params), ydot, a, b)
    return ydot.reshape(lead + (6,)), a.reshape(lead + (6, 6)), b.reshape(lead + (6, 3))


def f_length(x_len, p_pa, params: Params) -> np.ndarray:
    """``(l', l'')`` (..., 6) driven by pressures p_pa (..., 3); see :func:`f_length_with_jacobian`."""
    return f_length_with_jacobian(x_len, p_pa, params)[0]


def step_length_with_jacobian(x_len, p_start_pa, p_end_pa, dt_s: float, params: Params,
                              substeps: int = SUBSTEPS):
    """One RK4 step of the mechanics with the pressure linear from p_start_pa to p_end_pa over the step
    (:func:`step_length_kernel`). x_len (..., 6), pressures (..., 3). Returns (y_next (..., 6),
    dy_next/dy (..., 6, 6), dy_next/dp_start (..., 6, 3), dy_next/dp_end (..., 6, 3)).
    """
    y, p0, p1 = (np.asarray(a, dtype=float) for a in (x_len, p_start_pa, p_end_pa))
    if y.shape == (6,) and p0.shape == p1.shape == (3,):  # one state (the EKF's step): no broadcasting
        y_next, f_, g0, g1 = np.empty(6), np.empty((6, 6)), np.empty((6, 3)), np.empty((6, 3))
        _step_length_one(y, p0, p1, float(dt_s), substeps, kernel_params.from_params(params), y_next, f_, g0, g1)
        return y_next, f_, g0, g1
    lead, (y, p0, p1) = _rows(y, p0, p1)
    n = y.shape[0]
    y_next, f_, g0, g1 = np.empty((n, 6)), np.empty((n, 6, 6)), np.empty((n, 6, 3)), np.empty((n, 6, 3))
    _step_length_many(y, p0, p1, float(dt_s), substeps, kernel_params.from_params(params), y_next, f_, g0, g1)
    return (y_next.reshape(lead + (6,)), f_.reshape(lead + (6, 6)), g0.reshape(lead + (6, 3)),
            g1.reshape(lead + (6, 3)))


def step_length(x_len, p_start_pa, p_end_pa, dt_s: float, params: Params, substeps: int = SUBSTEPS) -> np.ndarray:
    """One step of the pressure-driven mechanics: y_next (..., 6); see :func:`step_length_with_jacobian`."""
    return step_length_with_jacobian(x_len, p_start_pa, p_end_pa, dt_s, params, substeps)[0]
