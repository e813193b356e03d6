"""The digital twin of the test bench (design 4): truth physics, the bench's pressure loop, sensors.

Truth physics = the estimator's model (Eq. 14-21 with the valve flow of Eq. 1-6, models/system.py) plus
the extras of design 4.1, each switched by ``params.twin`` (``model_equals_truth`` turns all off):

- spool dynamics (``spool_dynamics``): the command u becomes a voltage ``valve.voltage_for_input``, the
  spool follows Eq. 7-8 (saturated voltage, smoothed Coulomb friction) and the orifice opens by
  ``valve.input_from_spool`` (Eq. 5-6: dead band of the slider overlap);
- tube (``tube_delay``): the valve flow reaches the chamber ``l / c_sonic`` later, attenuated by Eq. 10-11,
  ``mdot_in(t) = phi(mdot_v, p) mdot_v(t - l/c)`` (Eq. 9);
- coupling through the body (``coupling_n_m`` = k_c): ``F_c,i = k_c sum_j (l_j - l_i)``, the force of the
  potential ``k_c/2 sum_{i<j} (l_i - l_j)^2`` that resists bending (models/body.py);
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
  gyro bias and its random walk, accelerometer bias (models/twin/sensors.py);
- the IMU's on-chip fusion (``[sensors.imu] fusion``, models/twin/imu.py): run on the chip's own raw gyro
  and accelerometer samples (specific force of the tip's motion, models/imu.py), so /imu/orientation has
  the filter's tilt errors while the tip accelerates and its lag; ``model_equals_truth`` replaces it by
  the estimators' sensor model (true orientation plus white noise) and zeroes the accelerometer bias.

Mechanics (``twin.mechanics``): "pcc" is the above (Eq. 18 on the lengths, with coupling, hysteresis and tip
weight; PCC shape); "cosserat" replaces Eq. 18 and the PCC shape by a Cosserat rod driven by the pressures
(models/twin/cosserat.py): the pneumatics stay in ``_run``, the rod's chamber-line lengths come back every tick.

Numerics: the truth right-hand side and the integration loop are numba kernels on the shared physics
kernels (models/valve.py, tube.py, chamber.py; the records of models/kernel_params.py and TWIN_DTYPE),
fixed-step RK4 at ``twin.integration_rate_hz``; the bench's PI pressure regulator runs inside the loop at
the pressure sensor rate on the noisy measured pressure (one sensor latency old), with saturation at
``+-max_input_m2`` and conditional-integration anti-windup. The tube's delay buffer holds the valve
flow at every step start and is read by linear interpolation (a delay under one step acts as one step).
The dense truth record (every regulator tick) is sampled by the sensor models (cubic Hermite between
ticks, models/twin/sensors.py) with every random draw made before the run: :class:`BenchLoop` runs the
loop tick by tick, :func:`simulate` all at once and samples afterwards, the steppable plant
(models/twin/plant.py) one tick a step and samples as the samples arrive, with the same numbers.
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

from models import body, chamber, imu, kernel_params, orientation, pcc, tube, valve
from models.params import STANDARD_GRAVITY_M_S2, ParamError, Params, Twin
from models.series import Series, hermite_interpolate
from models.twin import scenarios as scenario_files
from models.twin import sensors
from models.twin.imu import OnChipFusion
from models.twin.scenarios import Scenario, ScenarioError

# Truth state, flat: the estimator's x = (p, l, l') first, then the twin's own states (3 each).
P, L, LD, TEMP, HYST, XS, VS = 0, 3, 6, 9, 12, 15, 18
STATE_SIZE = 21

# Layout of TwinRecord.gravity (passed to pcc.weight_forces_kernel in _rhs): the end effector's weight [N]
# and offset d_E [m].
G_EE_WEIGHT, G_D_E = 0, 1

# The twin's own parameters on top of models/kernel_params.py's record (the extras of the module docstring).
TWIN_DTYPE = np.dtype([("spool_on", "f8"), ("tube_on", "f8"), ("heat_exchange_time_s", "f8"),
                       ("coupling_n_m", "f8"), ("hysteresis_fraction", "f8"), ("hysteresis_time_s", "f8"),
                       ("gravity", "f8", (2,)), ("config_matrix", "f8", (3, 3)), ("rod_on", "f8")], align=True)

# Random streams (one Generator each, seeded by (seed, stream)): adding a draw to one leaves the others.
(STREAM_TRUTH, STREAM_GYRO_BIAS, STREAM_PRESSURE, STREAM_IMU_ORIENTATION, STREAM_GYRO, STREAM_CAMERA,
 STREAM_HEADING, STREAM_CLOCKS, STREAM_ACCEL, STREAM_FUSION) = range(10)



def _rng(seed: int, stream: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream]))


# --- numba kernels -------------------------------------------------------------------------------------


@numba.njit(cache=True)
def _valve_flows(x, drive, kp, tw, out):
    """Valve mass flows [kg/s] (3,) at the valve for state x and drive (voltage or input, see _rhs)."""
    for i in range(3):
        u = valve.input_from_spool_kernel(x[XS + i], kp) if tw.spool_on > 0.0 else drive[i]
        out[i] = valve.mass_flow_kernel(u, x[P + i], x[TEMP + i], kp)[0]


@numba.njit(cache=True, inline="always")
def _heat_exchange_rates(i, p, l, v, temp, mdot, kp, tw):
    """(p' [Pa/s], T' [K/s]) of chamber i with polytropic heat exchange (module docstring; replaces Eq. 20):
    p [Pa], l [m], v = l' [m/s], temp [K] the chamber gas, mdot [kg/s] signed into the chamber."""
    kappa, r_gas, t_supply = kp.heat_capacity_ratio, kp.gas_constant_j_kg_k, kp.temperature_k
    m_in, m_out = max(mdot, 0.0), max(-mdot, 0.0)
    vol = kp.area_m2[i] * l
    pdot = (kappa * r_gas / vol * (m_in * t_supply - m_out * temp) - kappa * p * v / l
            + p * (t_supply - temp) / (temp * tw.heat_exchange_time_s))
    return pdot, temp * (pdot / p + v / l - r_gas * temp * (m_in - m_out) / (p * vol))


@numba.njit(cache=True)
def _rhs(x, drive, mdot_arrived, kp, tw, out):
    """Truth derivative ``out = x'`` (layout P, L, LD, TEMP, HYST, XS, VS; module docstring).

    drive (3,): the valve voltage [V] with spool dynamics, else the valve input u [m^2]. mdot_arrived (3,):
    the delayed valve flow reaching the chambers [kg/s] (used only with the tube on). kp: the record of
    models/kernel_params.py, tw: a TWIN_DTYPE record.
    """
    grav, extra = np.zeros(3), np.zeros(3)
    if tw.gravity[G_EE_WEIGHT] > 0.0 and tw.rod_on == 0.0:  # the rod carries its own weight
        pcc.weight_forces_kernel(x[L:L + 3], tw.gravity[G_EE_WEIGHT], tw.gravity[G_D_E], tw.config_matrix, grav)
    couple = np.empty(3)
    body.coupling_force_kernel(x[L:L + 3], tw.coupling_n_m, couple)
    for i in range(3):
        p, l, v, temp = x[P + i], x[L + i], x[LD + i], x[TEMP + i]
        if tw.spool_on > 0.0:
            x_s, v_s = x[XS + i], x[VS + i]
            out[XS + i], out[VS + i] = v_s, valve.spool_acceleration_kernel(x_s, v_s, drive[i], kp)
            u = valve.input_from_spool_kernel(x_s, kp)
        else:
            out[XS + i], out[VS + i] = 0.0, 0.0
            u = drive[i]
        if tw.tube_on > 0.0:
            mdot = tube.attenuated_flow_kernel(mdot_arrived[i], p, kp)[0]
        else:
            mdot = valve.mass_flow_kernel(u, p, temp, kp)[0]
        if tw.heat_exchange_time_s > 0.0:
            pdot, out[TEMP + i] = _heat_exchange_rates(i, p, l, v, temp, mdot, kp, tw)
        else:
            pdot = chamber.pressure_rate_kernel(i, p, l, v, mdot, kp)[0]
            out[TEMP + i] = 0.0
        out[P + i] = pdot
        out[L + i] = v
        if tw.rod_on > 0.0:  # the Cosserat rod moves the lengths (BenchLoop._run_rod): its rate held in a tick
            out[LD + i], out[HYST + i] = 0.0, 0.0
            continue
        extra[i] = couple[i] + grav[i]
        if tw.hysteresis_fraction > 0.0:
            extra[i] -= x[HYST + i]
            out[HYST + i] = (tw.hysteresis_fraction * chamber.net_force_kernel(i, p, l, kp)[1] * v
                             - x[HYST + i] / tw.hysteresis_time_s)
        else:
            out[HYST + i] = 0.0
    if tw.rod_on == 0.0:  # Eq. 18 with the extra forces, the model's mass and damping
        d = np.empty((3, 3, 3))
        chamber.length_acceleration_kernel(x[P:P + 3], x[L:L + 3], x[LD:LD + 3], extra, kp, out[LD:LD + 3], d[0],
                                           d[1], d[2])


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
def _run(k0, k1, n_ticks, x, integral, sub, h, delay_steps, regulate, program, p_noise, lag, kp_gain, ki_gain,
         kp_array, tw_array, hist, rec_x, rec_u, rec_v):
    """Ticks k0..k1-1 of the bench loop; x (state) and integral (PI states) are updated in place.

    At tick k: record the truth, run the PI regulator on the pressure measured ``lag`` ticks ago (or take
    the open-loop input), turn the input into a voltage, then ``sub`` RK4 steps of h with it held
    (no integration after the last tick ``n_ticks``). ``hist`` holds the valve flow at every step start.
    """
    k1s, k2s, k3s, k4s, xs = np.empty(STATE_SIZE), np.empty(STATE_SIZE), np.empty(STATE_SIZE), \
        np.empty(STATE_SIZE), np.empty(STATE_SIZE)
    u, drive, arrived = np.empty(3), np.empty(3), np.zeros(3)
    kp, tw = kp_array[0], tw_array[0]
    umax, dt_tick = kp.max_input_m2, sub * h
    tube_on = tw.tube_on > 0.0
    for k in range(k0, k1):
        rec_x[k] = x
        for i in range(3):
            if regulate:
                j = max(k - lag, 0)
                e = program[k, i] - (rec_x[j, P + i] + p_noise[j, i])
                u_lin = kp_gain * e + integral[i]
                u[i] = min(max(u_lin, -umax), umax)
                if u[i] == u_lin or e * u_lin < 0.0:
                    integral[i] = min(max(integral[i] + ki_gain * e * dt_tick, -umax), umax)
            else:
                u[i] = min(max(program[k, i], -umax), umax)
            rec_u[k, i] = u[i]
            rec_v[k, i] = valve.voltage_for_input_kernel(u[i], kp)
            drive[i] = rec_v[k, i] if tw.spool_on > 0.0 else u[i]
        if k >= n_ticks:
            continue
        for s in range(sub):
            n = k * sub + s
            _valve_flows(x, drive, kp, tw, hist[n])
            cur = hist[:n + 1]
            if tube_on:
                _delayed(cur, n - delay_steps, arrived)
            _rhs(x, drive, arrived, kp, tw, k1s)
            for m in range(STATE_SIZE):
                xs[m] = x[m] + 0.5 * h * k1s[m]
            if tube_on:
                _delayed(cur, n + 0.5 - delay_steps, arrived)
            _rhs(xs, drive, arrived, kp, tw, k2s)
            for m in range(STATE_SIZE):
                xs[m] = x[m] + 0.5 * h * k2s[m]
            _rhs(xs, drive, arrived, kp, tw, k3s)
            for m in range(STATE_SIZE):
                xs[m] = x[m] + h * k3s[m]
            if tube_on:
                _delayed(cur, n + 1.0 - delay_steps, arrived)
            _rhs(xs, drive, arrived, kp, tw, k4s)
            for m in range(STATE_SIZE):
                x[m] += h / 6.0 * (k1s[m] + 2.0 * k2s[m] + 2.0 * k3s[m] + k4s[m])


@numba.njit(cache=True)
def _length_accelerations(rec_x, kp_array, tw_array, out):
    """l'' (N, 3) of recorded states (the mechanics do not depend on the valve: drive and arrived flow 0)."""
    d, zero = np.empty(STATE_SIZE), np.zeros(3)
    for k in range(rec_x.shape[0]):
        _rhs(rec_x[k], zero, zero, kp_array[0], tw_array[0], d)
        out[k] = d[LD:LD + 3]


# --- parameters -------------------------------------------------------------------------------------


def effective_twin(params: Params) -> Twin:
    """``params.twin`` with every extra and deviation off if ``model_equals_truth``."""
    tw = params.twin
    if not tw.model_equals_truth:
        return tw
    return dataclasses.replace(tw, mechanics="pcc", spool_dynamics=False, tube_delay=False, coupling_n_m=0.0,
                               hysteresis_fraction=0.0, end_effector_mass_kg=0.0, heat_exchange_time_s=0.0,
                               stiffness_spread=0.0, geometry_spread_m=0.0, imu_mounting_spread_deg=0.0)


def with_model_equals_truth(params: Params) -> Params:
    """The ``--model-equals-truth`` switch: the same parameters with ``twin.model_equals_truth = true``."""
    return params.replace(twin=dataclasses.replace(params.twin, model_equals_truth=True))


def _vec3(values) -> tuple[float, float, float]:
    """Three numbers as a Geometry vector."""
    x, y, z = (float(v) for v in values)
    return x, y, z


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
        chamber_distance_m=_vec3(d + e for d, e in zip(geo.chamber_distance_m, dg[1:4], strict=True)),
        end_effector_offset_m=max(geo.end_effector_offset_m + dg[4], 0.0),
        marker_offset_m=max(geo.marker_offset_m + dg[5], 0.0),
        imu_mounting_rpy_deg=_vec3(a + e for a, e in zip(geo.imu_mounting_rpy_deg, mount, strict=True)))
    return nominal.replace(chamber=dataclasses.replace(ch, stiffness_pa=stiffness), geometry=geometry)


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ParamError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _records(truth: Params, twin: Twin) -> tuple[np.ndarray, np.ndarray]:
    """(kp, tw): models/kernel_params.py's record of the truth parameters and the twin's TWIN_DTYPE record."""
    if twin.hysteresis_fraction > 0.0 and twin.hysteresis_time_s <= 0.0:
        raise ParamError("[twin]: hysteresis_time_s must be > 0 when hysteresis_fraction > 0")
    tw = np.zeros(1, dtype=TWIN_DTYPE)
    r = tw[0]
    r["spool_on"], r["tube_on"] = float(twin.spool_dynamics), float(twin.tube_delay)
    r["heat_exchange_time_s"], r["coupling_n_m"] = twin.heat_exchange_time_s, twin.coupling_n_m
    r["hysteresis_fraction"], r["hysteresis_time_s"] = twin.hysteresis_fraction, twin.hysteresis_time_s
    r["gravity"] = (twin.end_effector_mass_kg * STANDARD_GRAVITY_M_S2, truth.geometry.end_effector_offset_m)
    r["config_matrix"] = pcc.config_matrix(truth.geometry)
    r["rod_on"] = float(twin.mechanics == "cosserat")
    tw.flags.writeable = False
    return kernel_params.from_params(truth), tw


def truth_derivative(x, drive, params: Params, mdot_arrived=None) -> np.ndarray:
    """The truth's ``x'`` (21,) for state x (21,) (layout ``P, L, LD, TEMP, HYST, XS, VS``) and drive (3,).

    ``params`` are the truth parameters; its ``twin`` picks the extras. drive: the valve voltage [V] with
    spool dynamics, else the input u [m^2]; mdot_arrived (3,) [kg/s]: the delayed valve flow (tube on).
    With ``model_equals_truth`` the first 9 entries are ``models.system.f(x[:9], u, params)``.
    """
    kp, tw = _records(params, effective_twin(params))
    out = np.empty(STATE_SIZE)
    arrived = np.zeros(3) if mdot_arrived is None else np.asarray(mdot_arrived, dtype=float)
    _rhs(np.asarray(x, dtype=float), np.asarray(drive, dtype=float), arrived, kp[0], tw[0], out)
    return out


def rest_state(pressure_pa, params: Params) -> np.ndarray:
    """Truth state (21,) at rest with chamber pressures ``pressure_pa`` (3,) [Pa] and closed valves.

    Solves the truth's mechanics (coupling and tip weight included) for the lengths, starting from
    ``models.chamber.static_length``; gas at the wall temperature, no hysteresis force, spools centred.
    """
    p = np.asarray(pressure_pa, dtype=float)
    kp, tw = _records(params, effective_twin(params))
    x = np.zeros(STATE_SIZE)
    x[P:P + 3], x[TEMP:TEMP + 3] = p, params.gas.temperature_k
    out, zero = np.empty(STATE_SIZE), np.zeros(3)

    def residual(l_m):
        x[L:L + 3] = l_m
        _rhs(x, zero, zero, kp[0], tw[0], out)
        return kp[0]["mass_matrix_kg"] @ out[LD:LD + 3]  # force balance [N]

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
    cam_p_marker), gyro_bias_rad_s (N, 3); with ``twin.mechanics = "cosserat"`` the lengths are the rod's
    chamber lines and arc/phi/theta/tip the rod's tip frame (:meth:`BenchLoop._rod_fields`).
    ``realtime_factor``: simulated over wall-clock seconds.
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
                            f"run it with `spa control {scenario.name} --feedback truth|static|fixed-lag`")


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


# The channels of a run in log order; the sensors' names in the scenario faults (Scenario.faults_of).
TOPICS = ("/bench/pressure", "/bench/valve_command", "/imu/orientation", "/imu/gyro", "/imu/accel",
          "/camera/marker", "/truth/state")
TOPIC_SENSORS = {"/bench/pressure": "pressure", "/imu/orientation": "imu_orientation", "/imu/gyro": "gyro",
                 "/imu/accel": "accel", "/camera/marker": "camera"}


@dataclass
class Clock:
    """The samples of one channel in a run, known before the run: sample and arrival times [s] (N,);
    ``keep`` (N,) False where an occlusion or a fault removes the sample; ``need`` (N,): the number of
    ticks the loop must have run (:attr:`BenchLoop.ticks_run`) before the sample can be computed."""

    sample_time_s: np.ndarray
    arrival_time_s: np.ndarray
    keep: np.ndarray
    need: np.ndarray


class BenchLoop:
    """One twin run tick by tick: the bench's loop (the ``_run`` kernel) with its dense truth record, and
    every random draw of the sensors made up front from the seeded streams.

    :func:`simulate` runs every tick, then samples every channel at once; the steppable plant
    (models/twin/plant.py) runs one tick a step and samples each channel as its samples come due. Both
    take the sensor values from :meth:`fields`, a pure function of the record at the sample times, so
    they give the same numbers. ``program`` (N + 1, 3) holds each tick's pressure reference or valve
    input (the scenario's, for an open-loop scenario; a stepped caller writes row k before tick k).
    ``rec_x[k]`` is the truth at tick k, written once the loop reaches it; the rows after it are zero.
    """

    def __init__(self, scenario: Scenario, params: Params, seed: int, duration_s: float):
        seed = _check_seed(seed)
        if not (math.isfinite(duration_s) and duration_s > 0.0):
            raise ScenarioError(f"{scenario.source}: duration_s: must be > 0, got {duration_s!r}")
        self.scenario, self.params, self.seed, self.duration_s = scenario, params, seed, float(duration_s)
        twin = self.twin = effective_twin(params)
        truth = self.truth = truth_params(params, seed)
        psens = params.sensors.pressure
        self.tick_hz = tick_hz = psens.rate_hz
        sub = int(round(twin.integration_rate_hz / tick_hz))
        if sub < 1 or abs(sub * tick_hz - twin.integration_rate_hz) > 1e-6 * twin.integration_rate_hz:
            raise ParamError(f"[twin] integration_rate_hz ({twin.integration_rate_hz:g}) must be a whole multiple "
                             f"of [sensors.pressure] rate_hz ({tick_hz:g}), the bench loop's rate")
        h = 1.0 / twin.integration_rate_hz
        self.t_tick = sensors.sample_times(self.duration_s, tick_hz)
        self.n_ticks = n_ticks = self.t_tick.size - 1
        if scenario.closed_loop:
            self.regulate, self.program = False, np.zeros((n_ticks + 1, 3))
        else:
            self.regulate, self.program = _program_at_ticks(scenario, params, self.t_tick)
        if scenario.initial_pressure_pa is not None:
            p0 = np.asarray(scenario.initial_pressure_pa)
        else:
            p0 = self.program[0] if self.regulate else np.full(3, params.gas.atmosphere_pa)
        self.x = rest_state(p0, truth)
        self.rod = self.tips = None  # twin.mechanics = "cosserat": the rod and its tip at every tick
        if twin.mechanics == "cosserat":
            from models.twin import cosserat  # PyElastica only when asked for

            self.rod = cosserat.Rod(truth, twin, p0, STANDARD_GRAVITY_M_S2)
            self.x[L:L + 3], self.x[LD:LD + 3] = self.rod.chamber_length_m, self.rod.chamber_rate_m_s
            self.tips = cosserat.TipRecord(n_ticks + 1, tick_hz)
            self.tips.store(0, self.rod)
        kp, tw = _records(truth, twin)
        self.kp = kp.copy()  # writable: the plant may change the supply pressure mid-run
        tw_open = tw.copy()
        tw_open["tube_on"] = 0.0  # the arrived flow does not enter the mechanics
        self._accel_records = (self.kp, tw_open)
        self.p_noise = sensors.draw_pressure_noise(n_ticks + 1, psens, _rng(seed, STREAM_PRESSURE))
        self.rec_x = np.zeros((n_ticks + 1, STATE_SIZE))
        self.rec_u, self.rec_v = np.zeros((n_ticks + 1, 3)), np.zeros((n_ticks + 1, 3))
        self.rec_x[0] = self.x
        self.supply_pa = np.full(n_ticks + 1, params.gas.supply_pa)  # the supply at every tick [Pa]
        self.accel = np.zeros((n_ticks + 1, 3))  # l'' of the recorded rows, computed as samples need them
        self._accel_rows = 0
        self.ticks_run = 0
        self.integral = np.zeros(3)
        lag = int(math.ceil(psens.latency_s * tick_hz - 1e-9))
        self._before_regulate = (n_ticks, self.x, self.integral, sub, h, tube.transport_delay_s(truth.tube) / h)
        self._after_regulate = (self.program, self.p_noise, lag, twin.regulator_kp_m2_pa, twin.regulator_ki_m2_pa_s,
                                self.kp, tw, np.zeros((n_ticks * sub + 1, 3)),
                                self.rec_x, self.rec_u, self.rec_v)
        self._draw_sensors()

    def _draw_sensors(self) -> None:
        """Every sensor draw of the run, stream by stream in the order of the sensor models."""
        params, seed, duration, tick_hz = self.params, self.seed, self.duration_s, self.tick_hz
        psens, imu, cam = params.sensors.pressure, params.sensors.imu, params.sensors.camera
        n = self.t_tick.size
        geo = self.truth.geometry
        self.config_m = pcc.config_matrix(geo)
        self.imu_r_tip = orientation.imu_R_tip(geo)
        deviations = not params.twin.model_equals_truth
        self.bias = sensors.gyro_bias(n, 1.0 / tick_hz, imu, _rng(seed, STREAM_GYRO_BIAS), enabled=deviations)
        heading = _rng(seed, STREAM_HEADING)
        self.yaw = sensors.random_walk(n, 1.0 / tick_hz, math.radians(imu.yaw_drift_deg_sqrt_s), heading,
                                       start=heading.uniform(0.0, 2.0 * math.pi))
        clocks = _rng(seed, STREAM_CLOCKS)
        imu_phase = clocks.uniform(0.0, 1.0 / max(imu.orientation_rate_hz, imu.gyro_rate_hz))
        cam_phase = clocks.uniform(0.0, 1.0 / cam.rate_hz)
        t_or = sensors.sample_times(duration, imu.orientation_rate_hz, imu_phase)
        self.orientation_noise, or_arrival = sensors.draw_imu_orientation(t_or, imu, _rng(seed, STREAM_IMU_ORIENTATION))
        t_gy = sensors.sample_times(duration, imu.gyro_rate_hz, imu_phase)
        self.gyro_noise, gy_arrival = sensors.draw_gyro(t_gy, imu, _rng(seed, STREAM_GYRO))
        self.accel_bias, self.accel_noise = sensors.draw_accel(t_gy.size, imu, _rng(seed, STREAM_ACCEL), deviations)
        self.fusion: OnChipFusion | None = None  # None: the orientation is the truth plus white noise
        if imu.fusion != "none" and deviations:
            self.fusion, self.fusion_noise = self._fusion(duration, imu_phase)
        t_cam = sensors.sample_times(duration, cam.rate_hz, cam_phase)
        self.camera_noise, occluded = sensors.draw_camera(t_cam, cam, _rng(seed, STREAM_CAMERA))
        t_tr = sensors.sample_times(duration, params.estimator.rate_hz)
        ticks = np.arange(n)
        self.clocks = {
            "/bench/pressure": self._clock(self.t_tick, self.t_tick + psens.latency_s, ticks),
            "/bench/valve_command": self._clock(self.t_tick, self.t_tick.copy(), ticks + 1),
            "/imu/orientation": self._clock(t_or, or_arrival),
            "/imu/gyro": self._clock(t_gy, gy_arrival),
            "/imu/accel": self._clock(t_gy, gy_arrival.copy()),  # read with the gyro, in the same packet
            "/camera/marker": self._clock(t_cam, t_cam + cam.latency_s, windows=occluded),
            "/truth/state": self._clock(t_tr, t_tr.copy()),
        }
        for topic in TOPIC_SENSORS:
            self._remove_faults(topic)

    def _fusion(self, duration_s: float, phase_s: float) -> tuple[OnChipFusion, tuple[np.ndarray, np.ndarray]]:
        """The on-chip fusion on its clock (the IMU's phase, ``fusion_rate_hz``), started at the truth's rest
        orientation (the PCC tip's, or the rod's) with the true gyro bias (it ran at rest before the log), and
        its raw sensors' noise."""
        imu_p = self.params.sensors.imu
        t = sensors.sample_times(duration_s, imu_p.fusion_rate_hz, phase_s)
        noise = sensors.draw_fusion_noise(t.size, imu_p, _rng(self.seed, STREAM_FUSION))
        base_r_tip = (pcc.rotation(self.config_m[1:] @ self.rec_x[0, L:L + 3]) if self.tips is None
                      else self.tips.rotation[0])
        base_r_imu = base_r_tip @ self.imu_r_tip.T
        q0 = orientation.quat_from_matrix(base_r_imu[None])[0]  # x, y, z, w; the filter's is w, x, y, z
        fusion = OnChipFusion(t, np.roll(q0, 1), self.bias[0], imu_p.fusion_kp_rad_s, imu_p.fusion_ki_rad_s2,
                              imu_p.fusion_rate_hz)
        return fusion, noise

    def _motion_at(self, t_s):
        """q, q', q'' (N, 3) at sample times (Hermite on lengths and rates, l'' linear between ticks)."""
        q, qd = self._config_at(t_s, rates=True)
        return q, qd, sensors.rows_matmul(_linear(t_s, self.tick_hz, self.accel), self.config_m.T)

    def _tip_rate_and_force(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """The tip's angular velocity in (CF)1 [rad/s] and the specific force in the IMU frame [m/s^2] (N, 3)
        at sample times: of the PCC truth (models/imu.py), or of the Cosserat rod's tip frame
        (:func:`models.imu.specific_force_in_frame` of the rod's tip motion)."""
        if self.tips is None:
            q, qd, qdd = self._motion_at(t_s)
            return pcc.body_angular_velocity(q[:, 1:], qd[:, 1:]), imu.specific_force(q, qd, qdd, self.imu_r_tip)
        force = imu.specific_force_in_frame(self.tips.rotation_at(t_s), self.tips.acceleration_at(t_s), self.imu_r_tip)
        return self.tips.body_rate_at(t_s), force

    def _imu_readings(self, t_s, gyro_noise, accel_noise) -> tuple[np.ndarray, np.ndarray]:
        """The raw gyro [rad/s] and accelerometer [m/s^2] readings (N, 3) at sample times, given their noise."""
        omega, force = self._tip_rate_and_force(t_s)
        gyro = sensors.gyro_reading(omega, self.imu_r_tip, _linear(t_s, self.tick_hz, self.bias), gyro_noise)
        return gyro, force + self.accel_bias + accel_noise

    def _fused_orientation(self, fu: OnChipFusion, t_s) -> np.ndarray:
        """base_R_imu (N, 3, 3) of the fusion's latest output at or before each sample time, the filter run
        on as far as the last one needs."""
        count = fu.count_at(t_s)
        end = int(count.max()) if count.size else fu.done
        if end > fu.done:
            rows = slice(fu.done, end)
            fu.advance(*self._imu_readings(fu.sample_time_s[rows], self.fusion_noise[0][rows],
                                           self.fusion_noise[1][rows]))
        return orientation.matrix_from_quat(np.roll(fu.output(count), -1, axis=-1))  # w, x, y, z -> x, y, z, w

    def _clock(self, t_s, arrival_s, need=None, windows=()) -> Clock:
        """A channel's clock; ``need`` defaults to the ticks an interpolated sample needs: both ends of its
        tick interval (one at a tick time: the last is multiplied by 0 and may still be the zero row)."""
        if need is None:
            need = np.ceil(np.asarray(t_s) * self.tick_hz).astype(int)
        return Clock(t_s, arrival_s, sensors.outside_windows(t_s, windows), need)

    def _remove_faults(self, topic: str) -> None:
        """Drop the samples of ``topic`` inside the windows of the scenario's faults of its sensor."""
        windows = [(f.start_s, f.end_s) for f in self.scenario.faults_of(TOPIC_SENSORS[topic])]
        clock = self.clocks[topic]
        clock.keep &= sensors.outside_windows(clock.sample_time_s, windows)

    def run(self, k1: int, regulate: bool | None = None) -> None:
        """Run ticks ``ticks_run .. k1 - 1`` (the scenario's drive, or ``regulate``: the PI regulator on
        ``program`` as pressure references, else ``program`` as valve inputs); then ``rec_x[k1]`` holds the
        state reached. ParamError if the truth diverged."""
        k0 = self.ticks_run  # _run's arguments, those before and after ``regulate`` bound at construction
        regulate = self.regulate if regulate is None else regulate
        if self.rod is None:
            _run(k0, k1, *self._before_regulate, regulate, *self._after_regulate)
        else:
            self._run_rod(k0, k1, regulate)
        self.ticks_run = k1
        if k1 <= self.n_ticks:
            self.rec_x[k1] = self.x
        if not math.isfinite(float(self.x.sum())):
            raise ParamError(f"the twin's truth diverged before t = {k1 / self.tick_hz:.3f} s (integration_rate_hz "
                             f"{self.twin.integration_rate_hz:g} too low for these parameters?)")

    def _run_rod(self, k0: int, k1: int, regulate: bool) -> None:
        """Ticks k0..k1-1 with the Cosserat rod (models/twin/cosserat.py), coupled at the tick rate: the
        pneumatics of a tick (``_run``) with the lengths moving at the rod's rate, then the rod over the tick
        under the tick's mean pressure; its chamber-line lengths and rates go back into the state."""
        x, dt_s, rod, tips = self.x, 1.0 / self.tick_hz, self.rod, self.tips
        assert rod is not None and tips is not None
        for k in range(k0, k1):
            p_start = x[P:P + 3].copy()
            _run(k, k + 1, *self._before_regulate, regulate, *self._after_regulate)
            if k >= self.n_ticks:
                continue
            rod.advance(0.5 * (p_start + x[P:P + 3]), dt_s)
            x[L:L + 3], x[LD:LD + 3] = rod.chamber_length_m, rod.chamber_rate_m_s
            tips.store(k + 1, rod)

    def _accelerations_to(self, row: int) -> None:
        """``accel`` up to ``row`` (l'' of the recorded states; the mechanics do not depend on the valve).

        With the rod, l'' is np.gradient of the rod's rates (central differences, one-sided at the ends): the
        rows from the last one done (one-sided then) are redone from a slice that starts one row before it, so
        each call costs its new rows (linear in the log, not quadratic) and the values are those of one
        np.gradient over all rows, bit for bit (each row reads only its neighbours)."""
        a, b = self._accel_rows, min(row, self.ticks_run, self.n_ticks) + 1
        if b > a and self.rod is not None:
            if b == 1:
                self.accel[:1] = 0.0
            else:
                start, redo = max(a - 2, 0), max(a - 1, 0)
                rates = self.rec_x[start:b, LD:LD + 3]
                self.accel[redo:b] = np.gradient(rates, 1.0 / self.tick_hz, axis=0)[redo - start:]
            self._accel_rows = b
        elif b > a:
            _length_accelerations(self.rec_x[a:b], *self._accel_records, self.accel[a:b])
            self._accel_rows = b

    def _config_at(self, t_s, rates: bool = False):
        """q (and q' if ``rates``) (N, 3) at sample times (Hermite on lengths and rates)."""
        if t_s.size:
            self._accelerations_to(int(math.ceil(float(t_s[-1]) * self.tick_hz)))
        lengths = self.rec_x[:, L:L + 3]
        rate = self.rec_x[:, LD:LD + 3]
        q = sensors.rows_matmul(hermite_interpolate(t_s, self.tick_hz, lengths, rate), self.config_m.T)
        if not rates:
            return q
        return q, sensors.rows_matmul(hermite_interpolate(t_s, self.tick_hz, rate, self.accel), self.config_m.T)

    def fields(self, topic: str, index) -> dict[str, np.ndarray]:
        """The values of the samples ``index`` (sorted int array or slice) of ``topic``: a pure function of the record
        at their sample times and of the draws. Each needs ``ticks_run >= clocks[topic].need``."""
        tick_hz, geo = self.tick_hz, self.truth.geometry
        t = self.clocks[topic].sample_time_s[index]
        if topic == "/bench/pressure":
            return sensors.pressure_fields(self.rec_x[index, P:P + 3], self.p_noise[index], self.params.gas,
                                           self.supply_pa[index])
        if topic == "/bench/valve_command":
            return sensors.valve_command_fields(self.rec_u[index], self.rec_v[index])
        if topic == "/imu/gyro":
            if self.tips is not None:
                omega = self.tips.body_rate_at(t)
            else:
                q, qd = self._config_at(t, rates=True)
                omega = pcc.body_angular_velocity(q[:, 1:], qd[:, 1:])
            return sensors.gyro_fields(omega, self.imu_r_tip, _linear(t, tick_hz, self.bias), self.gyro_noise[index])
        if topic == "/imu/accel":
            return sensors.accel_fields(self._tip_rate_and_force(t)[1], self.accel_bias, self.accel_noise[index])
        if topic == "/imu/orientation" and self.fusion is not None:
            return sensors.fused_orientation_fields(self._fused_orientation(self.fusion, t),
                                                    _linear(t, tick_hz, self.yaw))
        if self.tips is not None:
            return self._rod_fields(topic, index, t)
        q = self._config_at(t)
        if topic == "/imu/orientation":
            return sensors.imu_orientation_fields(pcc.rotation(q[:, 1:]), self.imu_r_tip, _linear(t, tick_hz, self.yaw),
                                                  self.orientation_noise[index])
        if topic == "/camera/marker":
            return sensors.camera_fields(pcc.marker_position(q, geo), self.camera_noise[index])
        phi, theta = pcc.phi_theta(q[:, 1:])
        return {
            "pressure_pa": _linear(t, tick_hz, self.rec_x[:, P:P + 3]),
            "length_m": hermite_interpolate(t, tick_hz, self.rec_x[:, L:L + 3], self.rec_x[:, LD:LD + 3]),
            "length_rate_m_s": hermite_interpolate(t, tick_hz, self.rec_x[:, LD:LD + 3], self.accel),
            "arc_length_m": q[:, 0], "phi_rad": phi, "theta_rad": theta,
            **sensors.vector_fields("tip_position_m", pcc.tip_pose(q)[1]),
            **sensors.vector_fields("marker_position_m", pcc.marker_position(q, geo)),
            "gyro_bias_rad_s": _linear(t, tick_hz, self.bias),
        }

    def _rod_fields(self, topic: str, index, t) -> dict[str, np.ndarray]:
        """:meth:`fields` of the IMU orientation, the camera and the truth from the Cosserat rod's tip frame:
        the PCC fields of ``/truth/state`` are the tip's (arc_length_m the centreline's length, phi/theta the
        direction and angle of the tip's z axis, tip_position_m the rod's last node)."""
        from models.twin import cosserat

        tick_hz, geo, tips = self.tick_hz, self.truth.geometry, self.tips
        assert tips is not None
        rot = tips.rotation_at(t)
        if topic == "/imu/orientation":
            return sensors.imu_orientation_fields(rot, self.imu_r_tip, _linear(t, tick_hz, self.yaw),
                                                  self.orientation_noise[index])
        tip = tips.position_at(t)
        marker = cosserat.marker_position(rot, tip, geo)
        if topic == "/camera/marker":
            return sensors.camera_fields(marker, self.camera_noise[index])
        if t.size:
            self._accelerations_to(int(math.ceil(float(t[-1]) * tick_hz)))
        phi, theta = cosserat.tip_angles(rot)
        return {
            "pressure_pa": _linear(t, tick_hz, self.rec_x[:, P:P + 3]),
            "length_m": hermite_interpolate(t, tick_hz, self.rec_x[:, L:L + 3], self.rec_x[:, LD:LD + 3]),
            "length_rate_m_s": hermite_interpolate(t, tick_hz, self.rec_x[:, LD:LD + 3], self.accel),
            "arc_length_m": tips.arc_length_at(t), "phi_rad": phi, "theta_rad": theta,
            **sensors.vector_fields("tip_position_m", tip),
            **sensors.vector_fields("marker_position_m", marker),
            "gyro_bias_rad_s": _linear(t, tick_hz, self.bias),
        }

    def channel(self, topic: str) -> Series:
        """The kept samples of ``topic`` that can be computed now, as a Series."""
        clock = self.clocks[topic]
        n = int(np.searchsorted(clock.need, self.ticks_run, side="right"))
        index = slice(0, n) if clock.keep[:n].all() else np.flatnonzero(clock.keep[:n])
        return Series(clock.sample_time_s[index], clock.arrival_time_s[index], self.fields(topic, index))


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
    loop = BenchLoop(scenario, params, seed, scenario.duration_s if duration_s is None else float(duration_s))
    n_ticks, chunk = loop.n_ticks, max(1, int(round(loop.tick_hz)))
    for k0 in range(0, n_ticks + 1, chunk):
        k1 = min(k0 + chunk, n_ticks + 1)
        loop.run(k1)
        if progress is not None:
            progress(k1 / (n_ticks + 1))
    channels = {topic: loop.channel(topic) for topic in TOPICS}
    wall = time.perf_counter() - wall_start
    return BenchRun(channels, scenario, scenario.to_toml(), params, loop.truth, loop.seed, loop.duration_s,
                    loop.duration_s / wall)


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
