"""The parameter record of the numba kernels: one structured-array layout, built from Params in one place.

Every pneumatic and chamber kernel (models/valve.py, tube.py, chamber.py, system.py, the twin's) takes the
record ``kp`` = ``record(...)[0]``, a numpy structured scalar whose fields are read by name
(``kp.supply_pa``, ``kp.area_m2[i]``). A structured array crosses the numba boundary as one array (a
NamedTuple of the same fields costs ~3 us more per call, a structref ~0.7 us), so the record replaces
the positional float vectors at no cost. The estimator, the twin and the controllers build it with
:func:`from_params`; the numpy wrappers of models/ build the sections they are given (the others stay 0).

Fields (SI): gas ``supply_pa, atmosphere_pa, temperature_k, inv_sqrt_temperature`` [1/sqrt(K)],
``gas_constant_j_kg_k, heat_capacity_ratio, p_floor_pa`` (pressures in a ratio's denominator are floored
there); the flow function of Eq. 3-4 (models/valve.py) ``critical_ratio, laminar_top_ratio`` (1 - the
laminar ratio), ``psi_choked, c_unchoked`` [sqrt(kg K / J)], ``laminar_a, laminar_b`` (the blend
``a s + b s^2``), ``exp_2_k, exp_k1_k`` (2/k, (k+1)/k); chamber (3,) ``area_m2, rt_over_area`` [J/(kg m^2)],
the mass and damping of Eq. 18 as (3, 3) matrices ``mass_matrix_kg, inverse_mass_1_kg, damping_matrix_ns_m``
(chamber.mode_matrices: diagonal when lumped) and ``alpha_in, alpha_out, alpha, l0_m``, the stiffness curves
``stiffness_breaks (n,), stiffness_coefs (3, n+1, 4)`` (chamber.stiffness_table_arrays); valve (Eq. 5-8)
``flow_coefficient, orifice_radius_m, half_edge_m, max_input_m2, command_limit_v, spool_mass_kg,
spool_stiffness_n_m, spool_damping_ns_m, spool_friction_n, friction_velocity_m_s, force_gain_n_v``; tube
(Eq. 10-11) ``tube_exponent_coef`` (the attenuation exponent is ``coef |mdot|^(3/4) / p_end``).
"""

from __future__ import annotations

import functools
import math

import numpy as np

from models.params import Chamber, Gas, Geometry, Params, Tube, Valve

_SCALARS = ("supply_pa", "atmosphere_pa", "temperature_k", "inv_sqrt_temperature", "gas_constant_j_kg_k",
            "heat_capacity_ratio", "p_floor_pa",
            "critical_ratio", "laminar_top_ratio", "psi_choked", "c_unchoked", "laminar_a", "laminar_b",
            "exp_2_k", "exp_k1_k",
            "alpha_in", "alpha_out", "alpha", "l0_m",
            "flow_coefficient", "orifice_radius_m", "half_edge_m", "max_input_m2", "command_limit_v",
            "spool_mass_kg", "spool_stiffness_n_m", "spool_damping_ns_m", "spool_friction_n",
            "friction_velocity_m_s", "force_gain_n_v",
            "tube_exponent_coef")
_PER_CHAMBER = ("area_m2", "rt_over_area")
_MATRICES = ("mass_matrix_kg", "inverse_mass_1_kg", "damping_matrix_ns_m")


@functools.lru_cache(maxsize=8)
def dtype(n_breaks: int) -> np.dtype:
    """The record's dtype for stiffness tables of ``n_breaks`` strains (aligned, C layout)."""
    fields: list[tuple] = [(name, "f8") for name in _SCALARS] + [(name, "f8", (3,)) for name in _PER_CHAMBER]
    fields += [(name, "f8", (3, 3)) for name in _MATRICES]
    fields += [("stiffness_breaks", "f8", (n_breaks,)), ("stiffness_coefs", "f8", (3, n_breaks + 1, 4))]
    return np.dtype(fields, align=True)


def record(gas: Gas | None = None, chamber: Chamber | None = None, geometry: Geometry | None = None,
           valve: Valve | None = None, tube: Tube | None = None,
           laminar_ratio: float | None = None) -> np.ndarray:
    """The record (shape (1,), read-only) with the sections of the given parameter groups filled.

    ``rt_over_area`` needs ``gas`` and ``chamber``, ``tube`` needs ``gas`` (viscosity, R T); ``laminar_ratio``
    defaults to valve.LAMINAR_RATIO. Raises ValueError for one outside ``[0, 1 - critical_ratio)``.
    """
    from models import chamber as chamber_model
    from models import tube as tube_model  # the models import this module for their wrappers
    from models import valve as valve_model

    if laminar_ratio is None:
        laminar_ratio = valve_model.LAMINAR_RATIO
    n = 3 if chamber is None else len(chamber.stiffness_strain)
    rec = np.zeros(1, dtype=dtype(n))
    r = rec[0]
    if gas is not None:
        k, r_gas = gas.heat_capacity_ratio, gas.gas_constant_j_kg_k
        r["supply_pa"], r["atmosphere_pa"], r["temperature_k"] = gas.supply_pa, gas.atmosphere_pa, gas.temperature_k
        r["inv_sqrt_temperature"] = 1.0 / math.sqrt(gas.temperature_k)
        r["gas_constant_j_kg_k"], r["heat_capacity_ratio"], r["p_floor_pa"] = r_gas, k, valve_model.P_FLOOR_PA
        r_crit = valve_model.critical_ratio(k)
        if not 0.0 <= laminar_ratio < 1.0 - r_crit:
            raise ValueError(f"laminar_ratio must be in [0, {1.0 - r_crit:.3f}), got {laminar_ratio}")
        r["critical_ratio"], r["laminar_top_ratio"] = r_crit, 1.0 - laminar_ratio
        r["psi_choked"] = math.sqrt(k / r_gas * (2.0 / (k + 1.0)) ** ((k + 1.0) / (k - 1.0)))
        r["c_unchoked"] = math.sqrt(2.0 * k / (r_gas * (k - 1.0)))
        r["exp_2_k"], r["exp_k1_k"] = 2.0 / k, (k + 1.0) / k
        if laminar_ratio > 0.0:  # the quadratic a s + b s^2 matching the unchoked value and slope at s = lam
            value, slope_r = valve_model.psi_unchoked_kernel(r["laminar_top_ratio"], r)
            slope_s = -slope_r
            r["laminar_a"] = 2.0 * value / laminar_ratio - slope_s
            r["laminar_b"] = (slope_s * laminar_ratio - value) / laminar_ratio**2
    if chamber is not None:
        r["area_m2"] = chamber.area_m2
        r["mass_matrix_kg"], r["inverse_mass_1_kg"], r["damping_matrix_ns_m"] = chamber_model.mode_matrices(chamber)
        if gas is not None:
            r["rt_over_area"] = gas.gas_constant_j_kg_k * gas.temperature_k / chamber.area_m2
        r["alpha_in"], r["alpha_out"], r["alpha"] = chamber.alpha_in, chamber.alpha_out, chamber.alpha
        r["stiffness_breaks"], r["stiffness_coefs"] = chamber_model.stiffness_table_arrays(chamber)
    if geometry is not None:
        r["l0_m"] = geometry.l0_m
    if valve is not None:
        r["flow_coefficient"], r["orifice_radius_m"] = valve.flow_coefficient, valve.orifice_radius_m
        r["half_edge_m"], r["max_input_m2"] = valve.slider_edge_m / 2.0, valve.max_input_m2
        r["command_limit_v"], r["spool_mass_kg"] = valve.command_limit_v, valve.spool_mass_kg
        r["spool_stiffness_n_m"], r["spool_damping_ns_m"] = valve.spool_stiffness_n_m, valve.spool_damping_ns_m
        r["spool_friction_n"], r["friction_velocity_m_s"] = valve.spool_friction_n, valve_model.FRICTION_VELOCITY_M_S
        r["force_gain_n_v"] = valve_model.spool_force_gain_n_v(valve)
    if tube is not None:  # Eq. 10-11: R_t R T l / (2 p c) = coef |mdot|^(3/4) / p
        if gas is None:
            raise ValueError("kernel_params.record: the tube section needs gas (viscosity, R T)")
        r["tube_exponent_coef"] = (tube_model.friction_resistance(1.0, gas, tube) * gas.gas_constant_j_kg_k
                                   * gas.temperature_k * tube.length_m / (2.0 * tube.sonic_speed_m_s))
    rec.flags.writeable = False
    return rec


_BY_IDENTITY: dict[int, tuple[Params, np.ndarray]] = {}  # the last few Params objects (hashing one costs ~5 us)


@functools.lru_cache(maxsize=16)
def _from_equal_params(params: Params) -> np.ndarray:
    return record(params.gas, params.chamber, params.geometry, params.valve, params.tube)


def from_params(params: Params) -> np.ndarray:
    """The kernels' record (shape (1,), read-only) of ``params``, every section filled; cached per Params."""
    hit = _BY_IDENTITY.get(id(params))
    if hit is not None and hit[0] is params:
        return hit[1]
    rec = _from_equal_params(params)
    if len(_BY_IDENTITY) >= 16:
        _BY_IDENTITY.pop(next(iter(_BY_IDENTITY)))
    _BY_IDENTITY[id(params)] = (params, rec)  # holds params, so its id is not reused while listed
    return rec


def elementwise(kernel, kp, *arrays, outputs: int = 1, per_chamber: bool = False):
    """The numpy face of a scalar kernel: ``kernel(*scalars, kp)`` (``kernel(i, *scalars, kp)`` with
    ``per_chamber``, chamber i the last axis of (..., 3) arrays) over the broadcast arrays. Returns the
    kernel's first ``outputs`` results as float arrays of the broadcast shape (one array if outputs == 1)."""
    shapes = [np.asarray(a, dtype=float) for a in arrays] + ([np.zeros(3)] if per_chamber else [])
    arrays = np.broadcast_arrays(*shapes)[:len(arrays)]
    out = np.empty((outputs,) + arrays[0].shape)
    for index in np.ndindex(arrays[0].shape):
        scalars = tuple(float(a[index]) for a in arrays)
        value = kernel(index[-1], *scalars, kp) if per_chamber else kernel(*scalars, kp)
        out[(slice(None),) + index] = value[:outputs] if isinstance(value, tuple) else value
    return tuple(out) if outputs > 1 else out[0]
