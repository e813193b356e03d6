"""The digital twin of the test bench (design 4): truth physics, the bench's pressure loop, sensors.

Truth physics = the estimator's model (Eq. 14-21 with the valve flow of Eq. 1-6, models/system.py) plus
the extras of design 4.1, each switched by ``params.twin`` (``model_equals_truth`` turns all off):

- spool dynamics (``spool_dynamics``): the command u becomes a voltage ``valve.voltage_for_input``, the
  spool follows Eq. 7-8 (saturated voltage, smoothed Coulomb friction) and the orifice opens by
  ``valve.input_from_spool`` (Eq. 5-6: dead band of the slider overlap);
- tube (``tube_delay``): the valve flow reaches the chamber ``l / c_sonic`` later, attenuated by Eq. 10-11,
  ``mdot_in(t) = phi(mdot_v, p) mdot_v(t - l/c)`` (Eq. 9);
- coupling through the body (``coupling_n_m`` = k_c): ``F_c,i = k_c sum_j (l_j - l_i)``, the force of the
  potential ``k_c/2 sum_{i<j} (l_i - l_j)^2`` that resists bending;
- viscoelastic hysteresis (``hysteresis_fraction`` = h, ``hysteresis_time_s`` = tau): a Maxwell element
  in parallel with the stiffness, ``z' = h dF_sigma/dl l' - z / tau``, force ``-z``: under fast motion
  it adds the share h to the stiffness force, at rest it relaxes (the static curve stays S(eps));
- the end-effector mass m under gravity (``end_effector_mass_kg``): generalised forces
  ``Q = -m g dz_E/dl`` from ``z_E(q) = l_a a(s) + d_E (1 - b(s) s)`` (Eq. 12 and ^1T_E, models/pcc.py;
  ``q = A^-1 l``, Eq. 13), so ``dz_E/dl = dz_E/dq A^-1`` with
  ``dz_E/dkappa = 2 kappa (l_a a'(s) - d_E (b'(s) s + b(s)))``, series near theta = 0;
- polytropic heat exchange (``heat_exchange_time_s`` = tau_h > 0; 0 keeps the fixed alphas of Eq. 20):
  gas temperature T per chamber, inflow at the supply temperature T_s = ``gas.temperature_k``, walls at
  the same temperature, outflow from the orifice at the chamber's T (Eq. 1 with sqrt(T)),
  ``p' = k R / V (mdot_in T_s - mdot_out T) - k p l'/l + p (T_s - T) / (T tau_h)`` and
  ``T' = T (p'/p + l'/l - R T (mdot_in - mdot_out) / (p V))`` (energy and mass balance of an ideal gas,
  ``c_v = R/(k-1)``; without flow and motion T relaxes to the wall in tau_h);
- truth parameters off the nominal ones (:func:`truth_params`): stiffness curves, geometry, IMU mounting;
  gyro bias and its random walk (models/sensors.py).

Numerics: the truth right-hand side and the integration loop are numba kernels over flat arrays,
fixed-step RK4 at ``twin.integration_rate_hz``; the bench's PI pressure regulator runs inside the loop at
the pressure sensor rate on the noisy measured pressure (one sensor latency old), with saturation at
``+-max_input_m2`` and conditional-integration anti-windup. The tube's delay buffer holds the valve
flow at every step start and is read by linear interpolation (a delay under one step acts as one step).
The dense truth record (every regulator tick) is sampled afterwards by the sensor models (cubic Hermite
between ticks).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from scipy.optimize import root

from models import chamber, orientation, pcc, tube, valve
from models.twin import sensors
from models.params import ParamError, Params, Twin
from models.twin.scenarios import Scenario, ScenarioError
from models.twin import scenarios as scenario_files
from models.series import Series, hermite_interpolate

GRAVITY_M_S2 = 9.81

# Truth state, flat: the estimator's x = (p, l, l') first, then the twin's own states (3 each).
P, L, LD, TEMP, HYST, XS, VS = 0, 3, 6, 9, 12, 15, 18
STATE_SIZE = 21

# Global parameter vector of the kernels.
(G_GAS_R, G_KAPPA, G_T_GAS, G_P_ATM, G_P_SUPPLY, G_ALPHA_IN, G_ALPHA_OUT, G_ALPHA,
 G_PSI_CHOKED, G_C_UNCHOKED, G_R_CRIT, G_R_TOP, G_LAM_A, G_LAM_B,
 G_CF, G_R_ORIFICE, G_HALF_EDGE, G_SPOOL_MASS, G_SPOOL_K, G_SPOOL_D, G_SPOOL_FRICTION, G_FRICTION_V,
 G_V_LIMIT, G_FORCE_GAIN, G_MAX_INPUT,
 G_SPOOL_ON, G_TUBE_ON, G_TUBE_COEF, G_HEAT_TAU, G_COUPLING, G_HYST_FRAC, G_HYST_TAU, G_EE_WEIGHT,
 G_L0, G_D_E, G_SIZE) = range(36)
# Per-chamber parameter columns.
C_AREA, C_MASS, C_DAMPING = range(3)

# Random streams (one Generator each, seeded by (seed, stream)): adding a draw to one leaves the others.
(STREAM_TRUTH, STREAM_GYRO_BIAS, STREAM_PRESSURE, STREAM_IMU_ORIENTATION, STREAM_GYRO, STREAM_CAMERA,
 STREAM_HEADING, STREAM_CLOCKS) = range(8)

_AREA_NEWTON_STEPS = valve._AREA_NEWTON_STEPS


def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


# --- numba kernels -------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _psi_unchoked(r, kappa, c_unchoked):
    """Unchoked branch of Psi (Eq. 3 as models/valve.py) and its derivative dPsi/dr."""
    inner = max(r ** (2.0 / kappa) - r ** ((kappa + 1.0) / kappa), 1e-300)
    root_ = math.sqrt(inner)
    d_inner = (2.0 / kappa) * r ** (2.0 / kappa - 1.0) - ((kappa + 1.0) / kappa) * r ** (1.0 / kappa)
    return c_unchoked * root_, c_unchoked * d_inner / (2.0 * root_)


@numba.njit(cache=True)
def _psi(r, g):
    """Psi(r = p_d/p_u) of models.valve.flow_function: choked, unchoked, laminar blend, 0 for r >= 1."""
    if r >= 1.0:
        return 0.0
    if r <= g[G_R_CRIT]:
        return g[G_PSI_CHOKED]
    if r > g[G_R_TOP]:
        s = 1.0 - r
        return g[G_LAM_A] * s + g[G_LAM_B] * s * s
    return _psi_unchoked(r, g[G_KAPPA], g[G_C_UNCHOKED])[0]


@numba.njit(cache=True)
def _valve_flow(u, p, temp, g):
    """Signed mass flow into a chamber [kg/s] (Eq. 1, models.valve.mass_flow) with the chamber gas at temp."""
    p_res = max(g[G_P_SUPPLY] if u >= 0.0 else g[G_P_ATM], 1.0)
    pp = max(p, 1.0)
    inflow = p_res * _psi(pp / p_res, g) / math.sqrt(g[G_T_GAS])
    outflow = pp * _psi(p_res / pp, g) / math.sqrt(temp)
    return abs(u) * (inflow - outflow)


@numba.njit(cache=True)
def _input_from_spool(x_s, g):
    """models.valve.input_from_spool: signed c_f A [m^2] of spool position x_s [m] (Eq. 5-6)."""
    r = g[G_R_ORIFICE]
    x = min(max(abs(x_s) - g[G_HALF_EDGE] + r, 0.0), 2.0 * r)
    area = (x - r) * math.sqrt(max(2.0 * r * x - x * x, 0.0)) + r * r * math.acos((r - x) / r)
    sign = 1.0 if x_s > 0.0 else (-1.0 if x_s < 0.0 else 0.0)
    return sign * g[G_CF] * area


@numba.njit(cache=True)
def _voltage_for_input(u, g):
    """models.valve.voltage_for_input: the voltage whose steady spool position gives |u| on u's side."""
    if u == 0.0:
        return 0.0
    r = g[G_R_ORIFICE]
    fraction = min(max(abs(u) / g[G_MAX_INPUT], 0.0), 1.0)
    target = math.pi * min(fraction, 1.0 - fraction)
    phi = np.cbrt(1.5 * target)
    for _ in range(_AREA_NEWTON_STEPS):
        slope = 2.0 * math.sin(phi) ** 2
        step = (phi - 0.5 * math.sin(2.0 * phi) - target) / slope if slope > 0.0 else 0.0
        phi = min(max(phi - step, 0.0), 0.5 * math.pi)
    if fraction > 0.5:
        phi = math.pi - phi
    x_s = r * (1.0 - math.cos(phi)) + g[G_HALF_EDGE] - r
    return (1.0 if u > 0.0 else -1.0) * x_s * g[G_V_LIMIT] / (g[G_HALF_EDGE] + r)


@numba.njit(cache=True, inline="always")
def stiffness_kernel(i, eps, breaks, coefs):
    """S(eps) [Pa] and dS/deps of chamber i (Eq. 52) from models.chamber.stiffness_table_arrays:
    the numba twin of chamber.stiffness_with_derivative, shared with the estimator's kernels."""
    j = 0
    while j < breaks.size and breaks[j] <= eps:
        j += 1
    t = eps - breaks[max(j - 1, 0)]
    c0, c1, c2, c3 = coefs[i, j, 0], coefs[i, j, 1], coefs[i, j, 2], coefs[i, j, 3]
    return c0 + t * (c1 + t * (c2 + t * c3)), c1 + t * (2.0 * c2 + 3.0 * t * c3)


@numba.njit(cache=True)
def _gravity_forces(l, g, ainv, out):
    """Generalised forces [N] of the end-effector weight on the chamber lengths, ``-W dz_E/dl``."""
    la = ainv[0, 0] * l[0] + ainv[0, 1] * l[1] + ainv[0, 2] * l[2]
    kx = ainv[1, 0] * l[0] + ainv[1, 1] * l[1] + ainv[1, 2] * l[2]
    ky = ainv[2, 0] * l[0] + ainv[2, 1] * l[1] + ainv[2, 2] * l[2]
    s = kx * kx + ky * ky
    a, b, _, da, db, _ = pcc.series_coefficients(s)
    w = g[G_EE_WEIGHT]
    per_kappa = 2.0 * (la * da - g[G_D_E] * (db * s + b))
    dz_q0, dz_q1, dz_q2 = a, per_kappa * kx, per_kappa * ky
    for i in range(3):
        out[i] = -w * (dz_q0 * ainv[0, i] + dz_q1 * ainv[1, i] + dz_q2 * ainv[2, i])


@numba.njit(cache=True)
def _valve_flows(x, drive, g, out):
    """Valve mass flows [kg/s] (3,) at the valve for state x and drive (voltage or input, see _rhs)."""
    for i in range(3):
        u = _input_from_spool(x[XS + i], g) if g[G_SPOOL_ON] > 0.0 else drive[i]
        out[i] = _valve_flow(u, x[P + i], x[TEMP + i], g)


@numba.njit(cache=True)
def _rhs(x, drive, mdot_arrived, g, ch, ainv, breaks, coefs, out):
    """Truth derivative ``out = x'`` (layout P, L, LD, TEMP, HYST, XS, VS; module docstring).

    drive (3,): the valve voltage [V] with spool dynamics, else the valve input u [m^2]. mdot_arrived (3,):
    the delayed valve flow reaching the chambers [kg/s] (used only with the tube on).
    """
    grav = np.zeros(3)
    if g[G_EE_WEIGHT] > 0.0:
        _gravity_forces(x[L:L + 3], g, ainv, grav)
    l_sum = x[L] + x[L + 1] + x[L + 2]
    for i in range(3):
        p, l, v, temp = x[P + i], x[L + i], x[LD + i], x[TEMP + i]
        area = ch[i, C_AREA]
        if g[G_SPOOL_ON] > 0.0:
            x_s, v_s = x[XS + i], x[VS + i]
            force = (g[G_FORCE_GAIN] * min(max(drive[i], -g[G_V_LIMIT]), g[G_V_LIMIT])
                     - g[G_SPOOL_FRICTION] * math.tanh(v_s / g[G_FRICTION_V]) - g[G_SPOOL_K] * x_s
                     - g[G_SPOOL_D] * v_s)
            out[XS + i], out[VS + i] = v_s, force / g[G_SPOOL_MASS]
            u = _input_from_spool(x_s, g)
        else:
            out[XS + i], out[VS + i] = 0.0, 0.0
            u = drive[i]
        if g[G_TUBE_ON] > 0.0:
            m_v = mdot_arrived[i]
            mdot = math.exp(-g[G_TUBE_COEF] * abs(m_v) ** 0.75 / p) * m_v
        else:
            mdot = _valve_flow(u, p, temp, g)
        if g[G_HEAT_TAU] > 0.0:
            m_in, m_out = max(mdot, 0.0), max(-mdot, 0.0)
            vol = area * l
            pdot = (g[G_KAPPA] * g[G_GAS_R] / vol * (m_in * g[G_T_GAS] - m_out * temp) - g[G_KAPPA] * p * v / l
                    + p * (g[G_T_GAS] - temp) / (temp * g[G_HEAT_TAU]))
            out[TEMP + i] = temp * (pdot / p + v / l - g[G_GAS_R] * temp * (m_in - m_out) / (p * vol))
        else:
            heat = g[G_ALPHA_IN] if mdot >= 0.0 else g[G_ALPHA_OUT]
            pdot = g[G_GAS_R] * g[G_T_GAS] / area * heat * mdot / l - g[G_ALPHA] * p * v / l
            out[TEMP + i] = 0.0
        out[P + i] = pdot
        s, s_d_eps = stiffness_kernel(i, (l - g[G_L0]) / g[G_L0], breaks, coefs)
        force = area * (p - g[G_P_ATM]) - 2.0 * area * s - ch[i, C_DAMPING] * v
        if g[G_HYST_FRAC] > 0.0:
            force -= x[HYST + i]
            out[HYST + i] = g[G_HYST_FRAC] * 2.0 * area * s_d_eps / g[G_L0] * v - x[HYST + i] / g[G_HYST_TAU]
        else:
            out[HYST + i] = 0.0
        force += g[G_COUPLING] * (l_sum - 3.0 * l) + grav[i]
        out[L + i] = v
        out[LD + i] = force / ch[i, C_MASS]


@numba.njit(cache=True)
def _delayed(hist, step_time, out):
    """Valve flows at fractional step ``step_time`` from ``hist`` (one row per step; 0 before the start)."""
    newest = hist.shape[0] - 1
    if step_time >= newest:
        out[:] = hist[newest]
        return
    if step_time <= -1.0:
        out[:] = 0.0
        return
    i0 = int(math.floor(step_time))
    f = step_time - i0
    for i in range(3):
        before = hist[i0, i] if i0 >= 0 else 0.0
        out[i] = before * (1.0 - f) + hist[i0 + 1, i] * f


@numba.njit(cache=True)
def _run(k0, k1, n_ticks, x, integral, sub, h, delay_steps, regulate, program, p_noise, lag, kp, ki,
         g, ch, ainv, breaks, coefs, hist, rec_x, rec_u, rec_v):
    """Ticks k0..k1-1 of the bench loop; x (state) and integral (PI states) are updated in place.

    At tick k: record the truth, run the PI regulator on the pressure measured ``lag`` ticks ago (or take
    the open-loop input), turn the input into a voltage, then ``sub`` RK4 steps of h with it held
    (no integration after the last tick ``n_ticks``). ``hist`` holds the valve flow at every step start.
    """
    k1s, k2s, k3s, k4s, xs = np.empty(STATE_SIZE), np.empty(STATE_SIZE), np.empty(STATE_SIZE), \
        np.empty(STATE_SIZE), np.empty(STATE_SIZE)
    u, drive, arrived = np.empty(3), np.empty(3), np.zeros(3)
    umax, dt_tick = g[G_MAX_INPUT], sub * h
    tube_on = g[G_TUBE_ON] > 0.0
    for k in range(k0, k1):
        rec_x[k] = x
        for i in range(3):
            if regulate:
                j = max(k - lag, 0)
                e = program[k, i] - (rec_x[j, P + i] + p_noise[j, i])
                u_lin = kp * e + integral[i]
                u[i] = min(max(u_lin, -umax), umax)
                if u[i] == u_lin or e * u_lin < 0.0:
                    integral[i] = min(max(integral[i] + ki * e * dt_tick, -umax), umax)
            else:
                u[i] = min(max(program[k, i], -umax), umax)
            rec_u[k, i] = u[i]
            rec_v[k, i] = _voltage_for_input(u[i], g)
            drive[i] = rec_v[k, i] if g[G_SPOOL_ON] > 0.0 else u[i]
        if k >= n_ticks:
            continue
        for s in range(sub):
            n = k * sub + s
            _valve_flows(x, drive, g, hist[n])
            cur = hist[:n + 1]
            if tube_on:
                _delayed(cur, n - delay_steps, arrived)
            _rhs(x, drive, arrived, g, ch, ainv, breaks, coefs, k1s)
            for m in range(STATE_SIZE):
                xs[m] = x[m] + 0.5 * h * k1s[m]
            if tube_on:
                _delayed(cur, n + 0.5 - delay_steps, arrived)
            _rhs(xs, drive, arrived, g, ch, ainv, breaks, coefs, k2s)
            for m in range(STATE_SIZE):
                xs[m] = x[m] + 0.5 * h * k2s[m]
            _rhs(xs, drive, arrived, g, ch, ainv, breaks, coefs, k3s)
            for m in range(STATE_SIZE):
                xs[m] = x[m] + h * k3s[m]
            if tube_on:
                _delayed(cur, n + 1.0 - delay_steps, arrived)
            _rhs(xs, drive, arrived, g, ch, ainv, breaks, coefs, k4s)
            for m in range(STATE_SIZE):
                x[m] += h / 6.0 * (k1s[m] + 2.0 * k2s[m] + 2.0 * k3s[m] + k4s[m])


@numba.njit(cache=True)
def _length_accelerations(rec_x, g, ch, ainv, breaks, coefs, out):
    """l'' (N, 3) of recorded states (the mechanics do not depend on the valve, so the drive is 0)."""
    d, zero = np.empty(STATE_SIZE), np.zeros(3)
    g_open = g.copy()
    g_open[G_TUBE_ON] = 0.0
    for k in range(rec_x.shape[0]):
        _rhs(rec_x[k], zero, zero, g_open, ch, ainv, breaks, coefs, d)
        out[k] = d[LD:LD + 3]


# --- parameters -------------------------------------------------------------------------------------


def effective_twin(params: Params) -> Twin:
    """``params.twin`` with every extra and deviation off if ``model_equals_truth``."""
    tw = params.twin
    if not tw.model_equals_truth:
        return tw
    return dataclasses.replace(tw, spool_dynamics=False, tube_delay=False, coupling_n_m=0.0,
                               hysteresis_fraction=0.0, end_effector_mass_kg=0.0, heat_exchange_time_s=0.0,
                               stiffness_spread=0.0, geometry_spread_m=0.0, imu_mounting_spread_deg=0.0)


def with_model_equals_truth(params: Params) -> Params:
    """The ``--model-equals-truth`` switch: the same parameters with ``twin.model_equals_truth = true``."""
    return params.replace(twin=dataclasses.replace(params.twin, model_equals_truth=True))


def truth_params(nominal: Params, seed: int) -> Params:
    """The twin's truth parameters, drawn from ``seed`` (design 4.1); the estimators only see ``nominal``.

    Per chamber the stiffness curve is scaled by ``1 + U(-1, 1) stiffness_spread``; ``l0_m``, each
    ``chamber_distance_m``, ``end_effector_offset_m`` and ``marker_offset_m`` move by
    ``U(-1, 1) geometry_spread_m``; each IMU mounting angle by ``U(-1, 1) imu_mounting_spread_deg``.
    With ``model_equals_truth`` the nominal parameters are returned.
    """
    tw = effective_twin(nominal)
    rng = _rng(_check_seed(seed), STREAM_TRUTH)
    scale = 1.0 + tw.stiffness_spread * rng.uniform(-1.0, 1.0, 3)
    dg = tw.geometry_spread_m * rng.uniform(-1.0, 1.0, 6)
    mount = tw.imu_mounting_spread_deg * rng.uniform(-1.0, 1.0, 3)
    if tw.model_equals_truth:
        return nominal
    ch, geo = nominal.chamber, nominal.geometry
    stiffness = tuple(tuple(float(v) * float(scale[i]) for v in row) for i, row in enumerate(ch.stiffness_pa))
    geometry = dataclasses.replace(
        geo, l0_m=geo.l0_m + dg[0],
        chamber_distance_m=tuple(float(d + e) for d, e in zip(geo.chamber_distance_m, dg[1:4])),
        end_effector_offset_m=max(geo.end_effector_offset_m + dg[4], 0.0),
        marker_offset_m=max(geo.marker_offset_m + dg[5], 0.0),
        imu_mounting_rpy_deg=tuple(float(a + e) for a, e in zip(geo.imu_mounting_rpy_deg, mount)))
    return nominal.replace(chamber=dataclasses.replace(ch, stiffness_pa=stiffness), geometry=geometry)


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParamError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _kernel_params(truth: Params, twin: Twin):
    """(g, ch, ainv, breaks, coefs) arrays of the kernels for the truth parameters and the twin's extras."""
    gas, vl, tb, geo = truth.gas, truth.valve, truth.tube, truth.geometry
    k, r_gas = gas.heat_capacity_ratio, gas.gas_constant_j_kg_k
    g = np.zeros(G_SIZE)
    g[G_GAS_R], g[G_KAPPA], g[G_T_GAS] = r_gas, k, gas.temperature_k
    g[G_P_ATM], g[G_P_SUPPLY] = gas.atmosphere_pa, gas.supply_pa
    g[G_ALPHA_IN], g[G_ALPHA_OUT], g[G_ALPHA] = truth.chamber.alpha_in, truth.chamber.alpha_out, truth.chamber.alpha
    g[G_C_UNCHOKED] = math.sqrt(2.0 * k / (r_gas * (k - 1.0)))
    g[G_PSI_CHOKED] = math.sqrt(k / r_gas * (2.0 / (k + 1.0)) ** ((k + 1.0) / (k - 1.0)))
    g[G_R_CRIT] = valve.critical_ratio(k)
    laminar = valve.LAMINAR_RATIO
    g[G_R_TOP] = 1.0 - laminar
    if laminar > 0.0:  # the quadratic in s = 1 - r matching value and slope (models/valve.py)
        value, slope_r = _psi_unchoked(g[G_R_TOP], k, g[G_C_UNCHOKED])
        g[G_LAM_A] = 2.0 * value / laminar + slope_r
        g[G_LAM_B] = (-slope_r * laminar - value) / laminar**2
    g[G_CF], g[G_R_ORIFICE], g[G_HALF_EDGE] = vl.flow_coefficient, vl.orifice_radius_m, vl.slider_edge_m / 2.0
    g[G_SPOOL_MASS], g[G_SPOOL_K], g[G_SPOOL_D] = vl.spool_mass_kg, vl.spool_stiffness_n_m, vl.spool_damping_ns_m
    g[G_SPOOL_FRICTION], g[G_FRICTION_V] = vl.spool_friction_n, valve.FRICTION_VELOCITY_M_S
    g[G_V_LIMIT], g[G_FORCE_GAIN], g[G_MAX_INPUT] = vl.command_limit_v, valve.spool_force_gain_n_v(vl), vl.max_input_m2
    g[G_SPOOL_ON] = float(twin.spool_dynamics)
    g[G_TUBE_ON] = float(twin.tube_delay)
    # Eq. 10-11: exponent = coef |mdot|^(3/4) / p_end (models/tube.py).
    d = tb.diameter_m
    g[G_TUBE_COEF] = (0.158 / d**2 * tube.viscosity_pa_s(gas, tb) ** 0.25 * (4.0 / (math.pi * d)) ** 0.75
                      * r_gas * gas.temperature_k * tb.length_m / (2.0 * tb.sonic_speed_m_s))
    g[G_HEAT_TAU] = twin.heat_exchange_time_s
    g[G_COUPLING], g[G_HYST_FRAC], g[G_HYST_TAU] = twin.coupling_n_m, twin.hysteresis_fraction, twin.hysteresis_time_s
    if twin.hysteresis_fraction > 0.0 and twin.hysteresis_time_s <= 0.0:
        raise ParamError("[twin]: hysteresis_time_s must be > 0 when hysteresis_fraction > 0")
    g[G_EE_WEIGHT] = twin.end_effector_mass_kg * GRAVITY_M_S2
    g[G_L0], g[G_D_E] = geo.l0_m, geo.end_effector_offset_m
    ch = np.column_stack([truth.chamber.area_m2, truth.chamber.mass_kg, truth.chamber.damping_ns_m])
    breaks, coefs = chamber.stiffness_table_arrays(truth.chamber)
    return g, ch, np.ascontiguousarray(pcc.config_matrix(geo)), np.ascontiguousarray(breaks), \
        np.ascontiguousarray(coefs)


def truth_derivative(x, drive, params: Params, mdot_arrived=None) -> np.ndarray:
    """The truth's ``x'`` (21,) for state x (21,) (layout ``P, L, LD, TEMP, HYST, XS, VS``) and drive (3,).

    ``params`` are the truth parameters; its ``twin`` picks the extras. drive: the valve voltage [V] with
    spool dynamics, else the input u [m^2]; mdot_arrived (3,) [kg/s]: the delayed valve flow (tube on).
    With ``model_equals_truth`` the first 9 entries are ``models.system.f(x[:9], u, params)``.
    """
    g, ch, ainv, breaks, coefs = _kernel_params(params, effective_twin(params))
    out = np.empty(STATE_SIZE)
    arrived = np.zeros(3) if mdot_arrived is None else np.asarray(mdot_arrived, dtype=float)
    _rhs(np.asarray(x, dtype=float), np.asarray(drive, dtype=float), arrived, g, ch, ainv, breaks, coefs, out)
    return out


def rest_state(pressure_pa, params: Params) -> np.ndarray:
    """Truth state (21,) at rest with chamber pressures ``pressure_pa`` (3,) [Pa] and closed valves.

    Solves the truth's mechanics (coupling and tip weight included) for the lengths, starting from
    ``models.chamber.static_length``; gas at the wall temperature, no hysteresis force, spools centred.
    """
    p = np.asarray(pressure_pa, dtype=float)
    g, ch, ainv, breaks, coefs = _kernel_params(params, effective_twin(params))
    x = np.zeros(STATE_SIZE)
    x[P:P + 3], x[TEMP:TEMP + 3] = p, params.gas.temperature_k
    out, zero = np.empty(STATE_SIZE), np.zeros(3)

    def residual(l_m):
        x[L:L + 3] = l_m
        _rhs(x, zero, zero, g, ch, ainv, breaks, coefs, out)
        return out[LD:LD + 3] * ch[:, C_MASS]  # force balance [N]

    sol = root(residual, chamber.static_length(p, params), tol=1e-14)
    x[L:L + 3] = sol.x
    if np.max(np.abs(residual(sol.x))) > 1e-9:  # [N]; root's own flag also fails at machine precision
        raise ParamError(f"no rest state of the truth at pressures {p.tolist()} Pa ({sol.message})")
    return x


# --- the run ------------------------------------------------------------------------------------------


@dataclass
class BenchRun:
    """One twin run: the log channels keyed by topic (design 6, logs/README.md) and what made them.

    ``/bench/pressure`` (chamber_pa (N, 3), supply_pa, atmosphere_pa) and ``/bench/valve_command``
    (input_m2, voltage_v (N, 3)) at the pressure sensor rate on the bench clock; ``/imu/orientation``
    (orientation.x/y/z/w, world_R_imu), ``/imu/gyro`` (angular_velocity_rad_s.x/y/z, IMU frame) and
    ``/camera/marker`` (position_m.x/y/z, cam_p_marker) on their own clocks (random phase); ``/truth/state``
    at ``estimator.rate_hz``: pressure_pa, length_m, length_rate_m_s (N, 3), arc_length_m, phi_rad,
    theta_rad, tip_position_m.x/y/z (end of the PCC part, (CF)1), marker_position_m.x/y/z (noise-free
    cam_p_marker), gyro_bias_rad_s (N, 3). ``realtime_factor``: simulated over wall-clock seconds.
    """

    channels: dict[str, Series]
    scenario: Scenario
    scenario_toml: str
    nominal_params: Params
    truth_params: Params
    seed: int
    duration_s: float
    realtime_factor: float


def _refuse_closed_loop(scenario: Scenario) -> None:
    if scenario.closed_loop:
        raise ScenarioError(f"scenario '{scenario.name}' is closed-loop (controller '{scenario.controller}'): "
                            f"run it with `spa control` (the controllers are not part of this release)")


def _program_at_ticks(scenario: Scenario, params: Params, t_s: np.ndarray) -> tuple[bool, np.ndarray]:
    """(regulate, values (N, 3)): pressure references or open-loop valve inputs, checked against params."""
    if scenario.drive == "pressure":
        values = scenario.reference("pressure_pa", t_s)
        lo, hi, what = params.gas.atmosphere_pa, params.gas.supply_pa, "[atmosphere_pa, supply_pa]"
        key = "pressure_pa"
    else:
        values = scenario.reference("input_m2", t_s)
        hi = params.valve.max_input_m2
        lo, what, key = -hi, "[-max_input_m2, max_input_m2]", "input_m2"
    bad = (values < lo) | (values > hi)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ScenarioError(f"{scenario.source}: {key}: value {values[i, j]:.6g} (component {j + 1}) at "
                            f"t = {t_s[i]:.3f} s is outside {what} = [{lo:.6g}, {hi:.6g}] of the parameters")
    return scenario.drive == "pressure", np.ascontiguousarray(values)


def _linear(t_s, rate_hz, values):
    pos = np.asarray(t_s) * rate_hz
    i = np.clip(np.floor(pos).astype(int), 0, values.shape[0] - 2)
    f = (pos - i).reshape((-1,) + (1,) * (values.ndim - 1))
    return (1.0 - f) * values[i] + f * values[i + 1]


def simulate(scenario: Scenario | str | Path, params: Params, seed: int, duration_s: float | None = None,
             progress=None) -> BenchRun:
    """Run the twin on ``scenario`` (object, built-in name or path) with nominal ``params`` and ``seed``.

    ``duration_s`` overrides the scenario's (programs hold their last values); ``progress(fraction)`` is
    called about once per simulated second. Closed-loop scenarios are refused (ScenarioError).
    """
    wall_start = time.perf_counter()
    if not isinstance(scenario, Scenario):
        scenario = scenario_files.load(scenario)
    _refuse_closed_loop(scenario)
    seed = _check_seed(seed)
    duration = scenario.duration_s if duration_s is None else float(duration_s)
    if not (math.isfinite(duration) and duration > 0.0):
        raise ScenarioError(f"{scenario.source}: duration_s: must be > 0, got {duration_s!r}")
    twin = effective_twin(params)
    truth = truth_params(params, seed)
    psens = params.sensors.pressure
    tick_hz = psens.rate_hz
    sub = int(round(twin.integration_rate_hz / tick_hz))
    if sub < 1 or abs(sub * tick_hz - twin.integration_rate_hz) > 1e-6 * twin.integration_rate_hz:
        raise ParamError(f"[twin] integration_rate_hz ({twin.integration_rate_hz:g}) must be a whole multiple "
                         f"of [sensors.pressure] rate_hz ({tick_hz:g}), the bench loop's rate")
    h = 1.0 / twin.integration_rate_hz
    t_tick = sensors.sample_times(duration, tick_hz)
    n_ticks = t_tick.size - 1
    regulate, program = _program_at_ticks(scenario, params, t_tick)

    if scenario.initial_pressure_pa is not None:
        p0 = np.asarray(scenario.initial_pressure_pa)
    else:
        p0 = program[0] if regulate else np.full(3, params.gas.atmosphere_pa)
    x = rest_state(p0, truth)
    g, ch, ainv, breaks, coefs = _kernel_params(truth, twin)
    p_noise = sensors.draw_pressure_noise(n_ticks + 1, psens, _rng(seed, STREAM_PRESSURE))
    lag = int(math.ceil(psens.latency_s * tick_hz - 1e-9))
    rec_x = np.empty((n_ticks + 1, STATE_SIZE))
    rec_u, rec_v = np.empty((n_ticks + 1, 3)), np.empty((n_ticks + 1, 3))
    hist = np.zeros((n_ticks * sub + 1, 3))
    integral = np.zeros(3)
    delay_steps = tube.transport_delay_s(truth.tube) / h
    chunk = max(1, int(round(tick_hz)))
    for k0 in range(0, n_ticks + 1, chunk):
        k1 = min(k0 + chunk, n_ticks + 1)
        _run(k0, k1, n_ticks, x, integral, sub, h, delay_steps, regulate, program, p_noise, lag,
             twin.regulator_kp_m2_pa, twin.regulator_ki_m2_pa_s, g, ch, ainv, breaks, coefs, hist, rec_x, rec_u, rec_v)
        if not np.all(np.isfinite(x)):
            raise ParamError(f"the twin's truth diverged before t = {k1 / tick_hz:.3f} s (integration_rate_hz "
                             f"{twin.integration_rate_hz:g} too low for these parameters?)")
        if progress is not None:
            progress(k1 / (n_ticks + 1))

    channels = _sensor_channels(scenario, params, truth, seed, duration, t_tick, rec_x, rec_u, rec_v, p_noise,
                                (g, ch, ainv, breaks, coefs))
    wall = time.perf_counter() - wall_start
    return BenchRun(channels, scenario, scenario.to_toml(), params, truth, seed, duration, duration / wall)


def _sensor_channels(scenario, params, truth, seed, duration, t_tick, rec_x, rec_u, rec_v, p_noise,
                     kernel) -> dict[str, Series]:
    """Sample the sensors from the dense truth record (vectorised) and apply the scenario's faults."""
    psens, imu, cam = params.sensors.pressure, params.sensors.imu, params.sensors.camera
    tick_hz = psens.rate_hz
    n = t_tick.size
    geo = truth.geometry
    accel = np.empty((n, 3))
    _length_accelerations(rec_x, *kernel, accel)
    lengths, rates = rec_x[:, L:L + 3], rec_x[:, LD:LD + 3]
    config_m = pcc.config_matrix(geo)
    imu_r_tip = orientation.imu_R_tip(geo)
    deviations = not params.twin.model_equals_truth
    bias = sensors.gyro_bias(n, 1.0 / tick_hz, imu, _rng(seed, STREAM_GYRO_BIAS), enabled=deviations)
    heading = _rng(seed, STREAM_HEADING)
    yaw = sensors.random_walk(n, 1.0 / tick_hz, math.radians(imu.yaw_drift_deg_sqrt_s), heading,
                              start=heading.uniform(0.0, 2.0 * math.pi))
    clocks = _rng(seed, STREAM_CLOCKS)
    imu_phase = clocks.uniform(0.0, 1.0 / max(imu.orientation_rate_hz, imu.gyro_rate_hz))
    cam_phase = clocks.uniform(0.0, 1.0 / cam.rate_hz)

    def config_at(t_s):
        """q and q' at sample times (Hermite on lengths and rates)."""
        l = hermite_interpolate(t_s, tick_hz, lengths, rates)
        v = hermite_interpolate(t_s, tick_hz, rates, accel)
        return l @ config_m.T, v @ config_m.T

    channels: dict[str, Series] = {}
    channels["/bench/pressure"] = sensors.pressure(t_tick, rec_x[:, P:P + 3], p_noise, params.gas, psens)
    channels["/bench/valve_command"] = sensors.valve_command(t_tick, rec_u, rec_v)

    t_or = sensors.sample_times(duration, imu.orientation_rate_hz, imu_phase)
    q_or, _ = config_at(t_or)
    channels["/imu/orientation"] = sensors.imu_orientation(
        t_or, pcc.rotation(q_or[:, 1:]), imu_r_tip, _linear(t_or, tick_hz, yaw), imu,
        _rng(seed, STREAM_IMU_ORIENTATION))

    t_gy = sensors.sample_times(duration, imu.gyro_rate_hz, imu_phase)
    q_gy, qd_gy = config_at(t_gy)
    omega = pcc.body_angular_velocity(q_gy[:, 1:], qd_gy[:, 1:])
    channels["/imu/gyro"] = sensors.gyro(t_gy, omega, imu_r_tip, _linear(t_gy, tick_hz, bias), imu,
                                         _rng(seed, STREAM_GYRO))

    t_cam = sensors.sample_times(duration, cam.rate_hz, cam_phase)
    q_cam, _ = config_at(t_cam)
    channels["/camera/marker"] = sensors.camera_marker(t_cam, pcc.marker_position(q_cam, geo), cam,
                                                       _rng(seed, STREAM_CAMERA))

    t_tr = sensors.sample_times(duration, params.estimator.rate_hz)
    q_tr, _ = config_at(t_tr)
    phi, theta = pcc.phi_theta(q_tr[:, 1:])
    channels["/truth/state"] = Series(t_tr, t_tr.copy(), {
        "pressure_pa": _linear(t_tr, tick_hz, rec_x[:, P:P + 3]),
        "length_m": hermite_interpolate(t_tr, tick_hz, lengths, rates),
        "length_rate_m_s": hermite_interpolate(t_tr, tick_hz, rates, accel),
        "arc_length_m": q_tr[:, 0], "phi_rad": phi, "theta_rad": theta,
        **sensors.vector_fields("tip_position_m", pcc.tip_pose(q_tr)[1]),
        **sensors.vector_fields("marker_position_m", pcc.marker_position(q_tr, geo)),
        "gyro_bias_rad_s": _linear(t_tr, tick_hz, bias),
    })

    for topic, sensor in (("/bench/pressure", "pressure"), ("/imu/orientation", "imu_orientation"),
                          ("/imu/gyro", "gyro"), ("/camera/marker", "camera")):
        windows = [(f.start_s, f.end_s) for f in scenario.faults_of(sensor)]
        if windows:
            channels[topic] = sensors.remove_windows(channels[topic], windows)
    return channels


def measure_realtime_factor(duration_s: float = 60.0, seed: int = 0) -> float:
    """Simulated seconds per wall-clock second of ``validation-sine`` with the default parameters.

    A short run first compiles (or loads) the numba kernels, so the figure is the steady-state speed of
    a whole ``simulate`` call (integration and sensors).
    """
    from models import params as params_module

    nominal = params_module.default()
    simulate("validation-sine", nominal, seed, duration_s=0.05)
    start = time.perf_counter()
    simulate("validation-sine", nominal, seed, duration_s=duration_s)
    return duration_s / (time.perf_counter() - start)
