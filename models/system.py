"""The estimator's process model: ``x' = f(x, u)`` (Eq. 19-21) and its fixed-step discretisation.

State ``x = (p1, p2, p3, l1, l2, l3, l'1, l'2, l'3)`` (..., 9) [Pa absolute, m, m/s]; the paper's Eq. 19
orders it ``(p, l', l)``, ours is ``(p, l, l')``. Input ``u = c_f A`` (..., 3) [m^2], signed (models/valve.py).
The valve acts at once (no spool, Sec. 2.4.1) and, unless ``with_tube``, the tube is neglected (Sec. 2.2);
``with_tube=True`` scales the valve flow by the attenuation of Eq. 10 (no delay). The chambers' pneumatics
are independent; their mechanics couple through the mass and damping matrices of Eq. 18
(models/chamber.py mode_matrices: diagonal for the lumped model, the axial and bending modes apart for
the modal one), so the Jacobians are full in the acceleration rows.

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
all three chambers, exact Jacobians; models/kernel_params.py's record ``kp``): the 9-state ODE with a 9x9
Jacobian and input columns for the input at the start and at the end of the step. The mechanics run the
same RK4 with the pressure slots frozen (rate 0) and the pressure as the input, so its (l, l') block is
the 6-state step exactly. The numpy functions (any leading axes) loop the kernels.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from models import chamber, kernel_params, tube, valve
from models.params import Params

SUBSTEPS = 2
# Rate models of rates_kernel: the valve-driven chamber (without, with the tube), the pressure-driven mechanics.
VALVE, VALVE_TUBE, LENGTH = 0, 1, 2


@njit(cache=True, error_model="numpy")
def rates_kernel(model, x, w, kp, xdot, jac, b):
    """The three chambers at x = (p, l, l') (9,) [Pa, m, m/s] and input w (3,): fills x' (9,), jac = dx'/dx
    (9, 9) and b = dx'/dw (9, 3).

    VALVE: Eq. 20-21 driven by the valve input w = u [m^2] (Eq. 1, the gas at ``kp.temperature_k``);
    VALVE_TUBE: the same with the valve flow attenuated by the tube (Eq. 9-10, no delay); LENGTH: Eq. 18/21
    driven by the pressure w [Pa], the pressure slots of x unused and frozen (rate 0). The pressure rows
    are diagonal per chamber (Eq. 20), the acceleration rows those of chamber.length_acceleration_kernel
    (coupled through the modal mass and damping, diagonal when lumped).
    """
    jac[:, :] = 0.0
    b[:, :] = 0.0
    for i in range(3):
        xdot[3 + i] = x[6 + i]
        jac[3 + i, 6 + i] = 1.0
        if model == LENGTH:
            xdot[i] = 0.0
            continue
        p, l, v = x[i], x[3 + i], x[6 + i]
        mdot, m_d_p, m_d_u = valve.mass_flow_kernel(w[i], p, kp.temperature_k, kp)
        if model == VALVE_TUBE:
            mdot, t_d_m, t_d_p = tube.attenuated_flow_kernel(mdot, p, kp)
            m_d_p, m_d_u = t_d_m * m_d_p + t_d_p, t_d_m * m_d_u
        pdot, pd_d_p, pd_d_l, pd_d_v, pd_d_m = chamber.pressure_rate_kernel(i, p, l, v, mdot, kp)
        xdot[i] = pdot
        jac[i, i], jac[i, 3 + i], jac[i, 6 + i] = pd_d_p + pd_d_m * m_d_p, pd_d_l, pd_d_v
        b[i, i] = pd_d_m * m_d_u
    pressure = w if model == LENGTH else x[0:3]
    d_p = b[6:9, :] if model == LENGTH else jac[6:9, 0:3]
    chamber.length_acceleration_kernel(pressure, x[3:6], x[6:9], np.zeros(3), kp, xdot[6:9], d_p, jac[6:9, 3:6],
                                       jac[6:9, 6:9])


@njit(cache=True, error_model="numpy")
def _rates_many(model, x, w, kp_array, xdot, a, b):
    """rates_kernel of every row: x (N, 9) or (N, 6) = (l, l') for LENGTH, w (N, 3); fills xdot like x,
    a = dxdot/dx (N, n, n), b = dxdot/dw (N, n, 3)."""
    kp = kp_array[0]
    first = 3 if model == LENGTH else 0  # LENGTH drops the frozen pressure slots
    z, zdot, jac, bw = np.zeros(9), np.empty(9), np.empty((9, 9)), np.empty((9, 3))
    for row in range(x.shape[0]):
        z[first:] = x[row]
        rates_kernel(model, z, w[row], kp, zdot, jac, bw)
        xdot[row] = zdot[first:]
        a[row] = jac[first:, first:]
        b[row] = bw[first:]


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


# --- RK4 of the three chambers ------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", inline="always")
def _rate_jacobian_times(jac, m, c, add, out):
    """``out = jac @ (c m) + add`` for a Jacobian of rates_kernel's pattern (9, 9) and m (9, q): the pressure
    rows diagonal per chamber, the length rows the identity on l', the acceleration rows full."""
    for col in range(m.shape[1]):
        for i in range(3):
            out[i, col] = c * (jac[i, i] * m[i, col] + jac[i, 3 + i] * m[3 + i, col]
                               + jac[i, 6 + i] * m[6 + i, col]) + add[i, col]
            out[3 + i, col] = c * m[6 + i, col] + add[3 + i, col]
        for a in range(6, 9):
            acc = 0.0
            for q in range(9):
                acc += jac[a, q] * m[q, col]
            out[a, col] = c * acc + add[a, col]


@njit(cache=True, error_model="numpy", inline="always")
def _times_plus(a, m, add, out):
    """``out = a @ m + add`` (dense; out must not alias m)."""
    for r in range(a.shape[0]):
        for col in range(m.shape[1]):
            acc = add[r, col]
            for q in range(a.shape[1]):
                acc += a[r, q] * m[q, col]
            out[r, col] = acc


@njit(cache=True, error_model="numpy")
def rk4_kernel(model, x, w_start, w_end, dt_s, substeps, with_jacobian, kp, x_next, d_x, d_w):
    """One RK4 step of the three chambers (Eq. 19-21), the input w (3,) linear from w_start to w_end.

    x = (p, l, l') (9,). Fills x_next (9,) and, if with_jacobian, ``d_x = dx_next/dx`` (9, 9) and ``d_w =
    dx_next/d(w_start, w_end)`` (9, 6); ``model`` as :func:`rates_kernel`. The Jacobians are the exact chain
    rule through the stages: per stage ``m = J (I + c m_prev)``, ``n = J (c n_prev) + B dw/d(w_start,
    w_end)``, per substep ``dx <- (I + h/6 sum m) dx``, ``dw <- (I + h/6 sum m) dw + h/6 sum n``.
    """
    h = dt_s / substeps
    h6 = h / 6.0
    z, zs, k, k_sum = x.copy(), np.empty(9), np.empty(9), np.empty(9)
    jac, b, w = np.empty((9, 9)), np.empty((9, 3)), np.empty(3)
    m, m_new, m_sum = np.zeros((9, 9)), np.empty((9, 9)), np.empty((9, 9))
    n, n_new, n_sum, b_w = np.zeros((9, 6)), np.empty((9, 6)), np.empty((9, 6)), np.empty((9, 6))
    local, tmp_x, tmp_w = np.empty((9, 9)), np.empty((9, 9)), np.empty((9, 6))
    eye, zero_x = np.eye(9), np.zeros((9, 9))
    if with_jacobian:
        d_x[:, :] = eye
        d_w[:, :] = 0.0
    for step in range(substeps):
        s0, s1 = step / substeps, (step + 1) / substeps
        k_sum[:] = 0.0
        m_sum[:, :] = 0.0
        n_sum[:, :] = 0.0
        for stage in range(4):
            if stage == 0:
                s, c, weight = s0, 0.0, 1.0
            elif stage < 3:
                s, c, weight = 0.5 * (s0 + s1), 0.5 * h, 2.0
            else:
                s, c, weight = s1, h, 1.0
            for a in range(9):
                zs[a] = z[a] + c * k[a] if stage > 0 else z[a]
            for i in range(3):
                w[i] = w_start[i] + s * (w_end[i] - w_start[i])
            rates_kernel(model, zs, w, kp, k, jac, b)
            for a in range(9):
                k_sum[a] += weight * k[a]
            if with_jacobian:
                for a in range(9):
                    for i in range(3):
                        b_w[a, i], b_w[a, 3 + i] = b[a, i] * (1.0 - s), b[a, i] * s
                if stage == 0:  # m1 = J, n1 = B_w
                    m_new[:, :] = jac
                    n_new[:, :] = b_w
                else:  # m = J (I + c m_prev) = J + J (c m_prev), n = J (c n_prev) + B_w
                    _rate_jacobian_times(jac, m, c, jac, m_new)
                    _rate_jacobian_times(jac, n, c, b_w, n_new)
                m[:, :] = m_new
                n[:, :] = n_new
                for a in range(9):
                    for q in range(9):
                        m_sum[a, q] += weight * m[a, q]
                    for q in range(6):
                        n_sum[a, q] += weight * n[a, q]
        for a in range(9):
            z[a] += h6 * k_sum[a]
        if with_jacobian:
            for a in range(9):
                for q in range(9):
                    local[a, q] = eye[a, q] + h6 * m_sum[a, q]
                for q in range(6):
                    n_sum[a, q] *= h6
            if step == 0:
                d_x[:, :] = local
                d_w[:, :] = n_sum
            else:
                _times_plus(local, d_x, zero_x, tmp_x)
                _times_plus(local, d_w, n_sum, tmp_w)
                d_x[:, :] = tmp_x
                d_w[:, :] = tmp_w
    x_next[:] = z


# --- whole steps of the three chambers (SI) -------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def step_kernel(model, x, u, dt_s, substeps, with_jacobian, kp, x_next, f, gu):
    """Eq. 19-21 over one step, u held (``model`` VALVE, or VALVE_TUBE with the tube's attenuation).

    x (9,), u (3,) -> x_next (9,), F = dx_next/dx (9, 9), G = dx_next/du (9, 3) (F, G only if with_jacobian).
    """
    d_w = np.empty((9, 6))
    rk4_kernel(model, x, u, u, dt_s, substeps, with_jacobian, kp, x_next, f, d_w)
    if with_jacobian:
        for a in range(9):
            for i in range(3):
                gu[a, i] = d_w[a, i] + d_w[a, 3 + i]


@njit(cache=True, error_model="numpy")
def step_length_kernel(y, p_start, p_end, dt_s, substeps, with_jacobian, kp, y_next, f, g0, g1):
    """Eq. 18/21 over one step, pressure linear from p_start to p_end.

    y = (l, l') (6,), pressures (3,) -> y_next (6,), dy_next/dy (6, 6), dy_next/dp_start, dy_next/dp_end
    (6, 3) (the Jacobians only if with_jacobian): the (l, l') rows of the 9-state step with the pressure
    slots frozen.
    """
    x, x_next, d_x, d_w = np.zeros(9), np.empty(9), np.empty((9, 9)), np.empty((9, 6))
    x[3:] = y
    rk4_kernel(LENGTH, x, p_start, p_end, dt_s, substeps, with_jacobian, kp, x_next, d_x, d_w)
    y_next[:] = x_next[3:]
    if with_jacobian:
        f[:, :] = d_x[3:, 3:]
        g0[:, :] = d_w[3:, :3]
        g1[:, :] = d_w[3:, 3:]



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
