"""Proportional 5/3 valve: orifice mass flow (Eq. 1-4) and spool (Eq. 5-8).

The estimator's input is ``u = c_f A`` [m^2] per chamber, shape (..., 3), signed: ``u > 0`` connects the
supply ``gas.supply_pa`` to the chamber, ``u < 0`` connects the chamber to ``gas.atmosphere_pa``.

Errata (design.md 3.3): Eq. 3/4 use the exponents ``(k+1)/(k-1)`` and ``k/(k-1)``, so the critical ratio
is ``(2/(k+1))^(k/(k-1)) ~ 0.528`` for air. The unchoked branch of Eq. 3 is read as
``sqrt(2k/(R(k-1))) r^(1/k) sqrt(1 - r^((k-1)/k))`` (the printed outer root also covers ``r^(1/k)``, which
would make Psi jump at the critical ratio); with it Psi and dPsi/dr are continuous there.

Laminar blend: the unchoked Psi has an infinite slope as ``r = p_d/p_u -> 1`` (``~ sqrt(1 - r)``, Bernoulli
flow). For ``1 - r < laminar_ratio`` it is replaced by the quadratic ``a s + b s^2`` in ``s = 1 - r`` that
matches the value and slope at ``s = laminar_ratio``: flow linear in the pressure difference at small
differences (the laminar regime of a real orifice), Psi stays C1, monotone, and ``dPsi/dr`` finite. The
default ``LAMINAR_RATIO = 1e-3`` (100-400 Pa at the bench's pressures, under the sensors' noise) bounds
the open-valve pressure eigenvalue near equilibrium at ~460 1/s (see models/system.py).

Each equation is one numba kernel (``*_kernel``, scalars, the parameter record ``kp`` of
models/kernel_params.py), run by the estimator (models/system.py) and the twin alike; the numpy functions
are elementwise wrappers over them, for tests and offline use.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

from models import kernel_params
from models.params import Gas, Valve

LAMINAR_RATIO = 1.0e-3  # 1 - p_d/p_u under which the flow is laminar (linear in the pressure difference)
FRICTION_VELOCITY_M_S = 2.0e-3  # spool speed over which the Coulomb friction tanh saturates (Eq. 7)
P_FLOOR_PA = 1.0  # pressures in a ratio's denominator are floored here (non-physical states stay finite)
AREA_NEWTON_STEPS = 8  # Newton steps of voltage_for_input's inverse of Eq. 6


def critical_ratio(kappa: float) -> float:
    """Critical pressure ratio ``p_d/p_u = (2/(k+1))^(k/(k-1))`` (Eq. 4 corrected; 0.528 for air)."""
    return (2.0 / (kappa + 1.0)) ** (kappa / (kappa - 1.0))


# --- kernels: Eq. 1-4 -------------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", inline="always")
def psi_unchoked_kernel(r, kp):
    """Unchoked Psi(r) of Eq. 3 (corrected) [sqrt(kg K / J)] and dPsi/dr; ``r^(2/k - 1) = r^(2/k) / r``."""
    r_2k, r_k1k = r ** kp.exp_2_k, r ** kp.exp_k1_k
    inner = r_2k - r_k1k
    if inner < 1e-300:
        inner = 1e-300
    root = np.sqrt(inner)
    d_inner = (kp.exp_2_k * r_2k - kp.exp_k1_k * r_k1k) / r
    return kp.c_unchoked * root, kp.c_unchoked * d_inner / (2.0 * root)


@njit(cache=True, error_model="numpy", inline="always")
def psi_kernel(r, kp):
    """Psi(r = p_d/p_u) of Eq. 3-4 (corrected) with the laminar blend, and dPsi/dr: choked for r <= the
    critical ratio, unchoked above, the blend for ``1 - r < laminar_ratio``, 0 from r = 1 (at r = 1 the
    slope is the blend's left limit, above 1 it is 0)."""
    if r > 1.0:
        return 0.0, 0.0
    if r > kp.laminar_top_ratio:  # laminar blend (top = 1 without it)
        s = 1.0 - r
        psi, dpsi = kp.laminar_a * s + kp.laminar_b * s * s, -(kp.laminar_a + 2.0 * kp.laminar_b * s)
    elif r <= kp.critical_ratio:
        psi, dpsi = kp.psi_choked, 0.0
    else:
        psi, dpsi = psi_unchoked_kernel(r, kp)
    if r >= 1.0:
        psi = 0.0
    return psi, dpsi


@njit(cache=True, error_model="numpy", inline="always")
def mass_flow_kernel(u, p, temperature_k, kp):
    """Signed valve mass flow into a chamber (Eq. 1) and its derivatives.

    u [m^2] signed c_f A (``u >= 0``: from the supply, else to the atmosphere); p [Pa] absolute chamber
    pressure; temperature_k [K]: the chamber gas, whose sqrt(T) divides the outflow (the inflow comes at
    the supply temperature ``kp.temperature_k``; the estimator passes that for both). ``mdot = |u| (p_r
    Psi(p/p_r) / sqrt(T_s) - p Psi(p_r/p) / sqrt(T))``, one of the two terms 0. Returns (mdot [kg/s],
    dmdot/dp [kg/(s Pa)], dmdot/du [kg/(s m^2)]); at u = 0 the supply side's derivative.
    """
    if u >= 0.0:
        p_res, side = kp.supply_pa, 1.0
    else:
        p_res, side = kp.atmosphere_pa, -1.0
    if p_res < kp.p_floor_pa:
        p_res = kp.p_floor_pa
    if p < kp.p_floor_pa:
        p = kp.p_floor_pa
    if p <= p_res:  # inflow: Q = p_r Psi(p / p_r)
        r = p / p_res
        psi, dpsi = psi_kernel(r, kp)
        q, q_d_p = p_res * psi, dpsi
        inv_sqrt_t = kp.inv_sqrt_temperature
    else:  # outflow: Q = -p Psi(p_r / p)
        r = p_res / p
        psi, dpsi = psi_kernel(r, kp)
        q, q_d_p = -p * psi, r * dpsi - psi
        inv_sqrt_t = 1.0 / np.sqrt(temperature_k)
    magnitude = abs(u) * inv_sqrt_t
    return magnitude * q, magnitude * q_d_p, side * inv_sqrt_t * q


# --- kernels: the spool, Eq. 5-8 --------------------------------------------------------------------


@njit(cache=True, error_model="numpy", inline="always")
def orifice_area_kernel(x_e, kp):
    """Open area A(x_e) [m^2] of the orifice circle uncovered to depth x_e [m] (Eq. 6): 0 below 0, the
    segment ``(x - r) sqrt(2 r x - x^2) + r^2 arccos((r - x)/r)`` up to 2r, pi r^2 above."""
    r = kp.orifice_radius_m
    x = min(max(x_e, 0.0), 2.0 * r)
    return (x - r) * math.sqrt(max(2.0 * r * x - x * x, 0.0)) + r * r * math.acos((r - x) / r)


@njit(cache=True, error_model="numpy", inline="always")
def opening_kernel(x_s, kp):
    """Opening coordinate ``x_e = |x_s| - b/2 + r`` [m] of spool position x_s [m] (Eq. 5) on the side the
    spool moved to; negative in the dead band of the slider's overlap ``b/2 - r`` per side."""
    return abs(x_s) - kp.half_edge_m + kp.orifice_radius_m


@njit(cache=True, error_model="numpy", inline="always")
def input_from_spool_kernel(x_s, kp):
    """Signed input ``u = sign(x_s) c_f A(x_e)`` [m^2] of spool position x_s [m], with the opening
    coordinate x_e of Eq. 5 (:func:`opening_kernel`) and A of Eq. 6."""
    area = orifice_area_kernel(opening_kernel(x_s, kp), kp)
    sign = 1.0 if x_s > 0.0 else (-1.0 if x_s < 0.0 else 0.0)
    return sign * kp.flow_coefficient * area


@njit(cache=True, error_model="numpy", inline="always")
def spool_acceleration_kernel(x_s, v_s, voltage_v, kp):
    """Spool acceleration [m/s^2] of Eq. 7-8, ``m x'' = F_S - F_f - 2k x_s - d x'``: ``F_S = K/tau V``
    with V saturated at the command limit, ``F_f = F_c tanh(v / friction_velocity)`` (smoothed Coulomb)."""
    voltage = min(max(voltage_v, -kp.command_limit_v), kp.command_limit_v)
    force = (kp.force_gain_n_v * voltage - kp.spool_friction_n * math.tanh(v_s / kp.friction_velocity_m_s)
             - kp.spool_stiffness_n_m * x_s - kp.spool_damping_ns_m * v_s)
    return force / kp.spool_mass_kg


@njit(cache=True, error_model="numpy", inline="always")
def steady_voltage_kernel(x_s, kp):
    """Voltage [V] that holds the spool at rest at x_s [m], friction aside: Eq. 8 at rest, ``2k x_s = (K/tau)
    V``, with the gain ``K/tau = 2k (b/2 + r) / V_limit`` of :func:`spool_force_gain_n_v`, so ``V = x_s V_limit
    / (b/2 + r)``. The one statement of the steady spool map (linear: the spool position of a voltage V is
    ``V / steady_voltage_kernel(1, kp)``); Eq. 7-8's dynamic form is :func:`spool_acceleration_kernel`."""
    return x_s * kp.command_limit_v / (kp.half_edge_m + kp.orifice_radius_m)


@njit(cache=True, error_model="numpy", inline="always")
def input_for_voltage_kernel(voltage_v, kp):
    """Signed valve input ``u = c_f A`` [m^2] for a command voltage [V] with the spool at rest (the steady
    valve map; :func:`voltage_for_input_kernel` is its inverse).

    V saturated at the command limit, the spool where :func:`steady_voltage_kernel` holds it (Eq. 8 at
    rest), then Eq. 5-6 (:func:`input_from_spool_kernel`), dead band ``|x_s| < b/2 - r`` included.
    """
    v = min(max(voltage_v, -kp.command_limit_v), kp.command_limit_v)
    return input_from_spool_kernel(v / steady_voltage_kernel(1.0, kp), kp)


@njit(cache=True, error_model="numpy")
def voltage_for_input_kernel(u, kp):
    """Voltage [V] whose steady spool position (friction aside) gives ``c_f A = |u|`` on u's side (the
    inverse of Eq. 5-6 and the steady Eq. 8, :func:`input_for_voltage_kernel`): the opening x_e where Eq. 6
    gives ``|u| / c_f``, ``x_s = sign(u) (x_e + b/2 - r)`` (Eq. 5 inverted) and :func:`steady_voltage_kernel`;
    see voltage_for_input."""
    if u == 0.0:
        return 0.0
    r = kp.orifice_radius_m
    fraction = min(max(abs(u) / kp.max_input_m2, 0.0), 1.0)
    target = math.pi * min(fraction, 1.0 - fraction)  # phi(1 - a) = pi - phi(a)
    phi = np.cbrt(1.5 * target)  # phi - sin(2 phi)/2 = 2/3 phi^3 + O(phi^5)
    for _ in range(AREA_NEWTON_STEPS):
        slope = 2.0 * math.sin(phi) ** 2
        step = (phi - 0.5 * math.sin(2.0 * phi) - target) / slope if slope > 0.0 else 0.0
        phi = min(max(phi - step, 0.0), 0.5 * math.pi)
    if fraction > 0.5:
        phi = math.pi - phi
    x_s = r * (1.0 - math.cos(phi)) + kp.half_edge_m - r
    return steady_voltage_kernel((1.0 if u > 0.0 else -1.0) * x_s, kp)


@njit(cache=True, error_model="numpy")
def command_voltage_kernel(u, blend_input_m2, kp):
    """Voltage [V] for the signed input u [m^2], continuous through the dead band (a controller's command).

    :func:`voltage_for_input_kernel` puts the spool just past the slider's overlap for any ``u != 0``, so
    it jumps from ``-V_db`` to ``+V_db`` at ``u = 0`` (``V_db = V_limit (b/2 - r)/(b/2 + r)``, 0.38 V by
    default): a controller whose input hovers around 0 would throw the spool across the dead band every
    tick. Below ``blend_input_m2`` [m^2] (> 0) the voltage is scaled linearly down to 0, ``V(u) =
    V(sign(u) u_b) |u| / u_b``: continuous and monotone in u, an input that small leaves the spool inside
    the overlap (the valve closed), at the price of a dead zone of at most ``u_b`` in the realised input.
    u is clipped to ``+-max_input_m2`` first, so the voltage stays inside ``+-command_limit_v``.
    """
    limit = kp.max_input_m2
    u = min(max(u, -limit), limit)
    if abs(u) < blend_input_m2:
        edge = -blend_input_m2 if u < 0.0 else blend_input_m2
        return voltage_for_input_kernel(edge, kp) * (abs(u) / blend_input_m2)
    return voltage_for_input_kernel(u, kp)


# --- numpy wrappers (elementwise, broadcast) ----------------------------------------------------------


@functools.lru_cache(maxsize=16)
def _gas_record(gas: Gas, laminar_ratio: float):
    return kernel_params.record(gas, laminar_ratio=laminar_ratio)[0]


@functools.lru_cache(maxsize=16)
def _valve_record(valve: Valve):
    return kernel_params.record(valve=valve)[0]


def flow_function(pd_pa, pu_pa, gas: Gas, laminar_ratio: float = LAMINAR_RATIO) -> np.ndarray:
    """Flow function Psi(p_d, p_u) of Eq. 3 (corrected, see module docstring) [sqrt(kg K / J)].

    Choked (constant) for ``p_d/p_u <= critical_ratio``, unchoked above, laminar blend for
    ``1 - p_d/p_u < laminar_ratio`` (``laminar_ratio=0`` gives the paper's Psi exactly), and 0 for
    ``p_d >= p_u``: this function never gives reverse flow. Pressures absolute [Pa], broadcast.
    """
    kp = _gas_record(gas, laminar_ratio)
    r = np.asarray(pd_pa, dtype=float) / np.maximum(np.asarray(pu_pa, dtype=float), P_FLOOR_PA)
    return kernel_params.elementwise(psi_kernel, kp, r)


def mass_flow_with_jacobian(u_m2, p_pa, gas: Gas, laminar_ratio: float = LAMINAR_RATIO):
    """Signed mass flow into each chamber (Eq. 1) and its elementwise derivatives (:func:`mass_flow_kernel`
    with the gas at ``gas.temperature_k``).

    ``mdot = |u| / sqrt(T) * (p_r Psi(p, p_r) - p Psi(p_r, p))`` with the reservoir ``p_r = supply_pa`` for
    ``u >= 0`` and ``atmosphere_pa`` for ``u < 0`` (one of the two terms is 0). The orifice passes air both
    ways: a chamber above the supply empties into it, one below the atmosphere fills from it; the laminar
    blend keeps mdot C1 across ``p = p_r``. Exactly 0 at ``u = 0`` or ``p = p_r``.

    u_m2: (..., 3) signed ``c_f A`` [m^2]; p_pa: (..., 3) absolute chamber pressure [Pa].
    Returns (mdot [kg/s], dmdot/dp [kg/(s Pa)], dmdot/du [kg/(s m^2)]), each (..., 3). dmdot/du is
    discontinuous at ``u = 0`` (supply vs exhaust); there the supply side's (right) derivative is returned.
    """
    kp = _gas_record(gas, laminar_ratio)
    return kernel_params.elementwise(mass_flow_kernel, kp, u_m2, p_pa, gas.temperature_k, outputs=3)


def mass_flow(u_m2, p_pa, gas: Gas, laminar_ratio: float = LAMINAR_RATIO) -> np.ndarray:
    """Signed mass flow into each chamber [kg/s] (Eq. 1), (..., 3); see :func:`mass_flow_with_jacobian`."""
    return mass_flow_with_jacobian(u_m2, p_pa, gas, laminar_ratio)[0]


def spool_coordinate(x_s, valve: Valve) -> np.ndarray:
    """Opening coordinate ``x_e = |x_s| - b/2 + r`` [m] (Eq. 5, :func:`opening_kernel`) on the side the spool
    moved to.

    The 5/3 valve is symmetric: ``x_s > 0`` opens supply -> chamber, ``x_s < 0`` chamber -> exhaust.
    ``x_e < 0`` is the dead band of the slider's overlap ``b/2 - r`` per side.
    """
    return kernel_params.elementwise(opening_kernel, _valve_record(valve), x_s)


def orifice_area(x_e, valve: Valve) -> np.ndarray:
    """Open area A(x_e) [m^2] of the orifice uncovered to depth x_e [m] (Eq. 6, :func:`orifice_area_kernel`)."""
    return kernel_params.elementwise(orifice_area_kernel, _valve_record(valve), x_e)


def input_from_spool(x_s, valve: Valve) -> np.ndarray:
    """Static map spool position x_s [m] -> signed input ``u = sign(x_s) c_f A`` [m^2] (Eq. 5-6)."""
    return kernel_params.elementwise(input_from_spool_kernel, _valve_record(valve), x_s)


def spool_force_gain_n_v(valve: Valve) -> float:
    """Gain ``K/tau`` of Eq. 8 [N/V]: ``+command_limit_v`` holds the spool at full opening ``b/2 + r``."""
    full_open_m = valve.slider_edge_m / 2.0 + valve.orifice_radius_m
    return valve.spool_stiffness_n_m * full_open_m / valve.command_limit_v


def spool_acceleration(x_s, v_s, voltage_v, valve: Valve) -> np.ndarray:
    """Spool acceleration [m/s^2] of Eq. 7-8: ``m x'' = -F_f + F_S - 2k x_s - d x'``.

    x_s [m], v_s [m/s], voltage_v [V], broadcast. ``F_S = K/tau * V`` with the voltage saturated at
    ``+-command_limit_v`` (the amplifier's range) and the gain of :func:`spool_force_gain_n_v`.
    Coulomb friction is smoothed: ``F_f = spool_friction_n * tanh(v / FRICTION_VELOCITY_M_S)`` (a sign
    function would make the ODE discontinuous at rest; 2 mm/s is small against the ~0.1 m/s stroke speed).
    ``spool_stiffness_n_m`` is the paper's ``2k``.
    """
    return kernel_params.elementwise(spool_acceleration_kernel, _valve_record(valve), x_s, v_s, voltage_v)


def voltage_for_input(u_m2, valve: Valve) -> np.ndarray:
    """Voltage [V] whose steady spool position (friction aside) gives ``c_f A = |u|`` on u's side.

    Inverse of the static map: ``V = sign(u) x_s command_limit_v / (b/2 + r)`` with ``x_s`` just past the
    dead band where Eq. 6 gives ``|u|/c_f``; ``u = 0`` gives 0 V, ``|u| >= max_input_m2`` the limit.
    Eq. 6 in the segment's half angle phi, ``x_e = r (1 - cos phi)``, is ``A = r^2 (phi - sin(2 phi)/2)``;
    it is solved by Newton on the half of the circle nearer the edge (the other half by symmetry).
    """
    return kernel_params.elementwise(voltage_for_input_kernel, _valve_record(valve), u_m2)


def command_voltage(u_m2, valve: Valve, blend_input_m2: float) -> np.ndarray:
    """Voltage [V] for the signed input u_m2 (any shape) [m^2], continuous through the dead band below
    ``blend_input_m2`` [m^2] (:func:`command_voltage_kernel`)."""
    if not blend_input_m2 > 0.0:
        raise ValueError(f"blend_input_m2 must be > 0, got {blend_input_m2}")
    return kernel_params.elementwise(command_voltage_kernel, _valve_record(valve), u_m2, blend_input_m2)
