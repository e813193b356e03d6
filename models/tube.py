"""Tube between valve and chamber: transport delay and friction attenuation (Eq. 9-11).

``mdot_in(t) = phi * mdot_v(t - l / c_sonic)`` (Eq. 9). Errata: the exponent of Eq. 10 is negative
(design.md 3.3), so ``phi <= 1``, and it is ``-R_t R T l / (2 p_end c_sonic)`` (Richer and Hurmuzlu 2000a):
the printed ``l/d`` leaves a factor 1/m in the exponent (R_t of Eq. 11 is in kg/(m^3 s)), and with it the
bench's 0.5 m x 4 mm tube would pass under 1 % of the flow instead of ~98 %.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numba import njit

from models import kernel_params
from models.params import Gas, Tube


def transport_delay_s(tube: Tube) -> float:
    """Transport delay ``l / c_sonic`` [s] (Eq. 9)."""
    return tube.length_m / tube.sonic_speed_m_s


def viscosity_pa_s(gas: Gas, tube: Tube) -> float:
    """Dynamic viscosity of the gas, Sutherland ``B T^(3/2) / (T + S)`` [Pa s] (inside Eq. 11)."""
    t = gas.temperature_k
    return tube.sutherland_b * t**1.5 / (t + tube.sutherland_s_k)


def friction_resistance(mdot_kg_s, gas: Gas, tube: Tube) -> np.ndarray:
    """Turbulent (Blasius) friction resistance R_t [kg/(m^3 s) = Pa s/m^2] of Eq. 11; any shape.

    ``R_t = 0.158 / d^2 * mu^(1/4) * (4 |mdot| / (pi d))^(3/4)``: the pressure gradient per flow speed.
    """
    d = tube.diameter_m
    mass_flux = 4.0 * np.abs(np.asarray(mdot_kg_s, dtype=float)) / (math.pi * d)
    return 0.158 / d**2 * viscosity_pa_s(gas, tube) ** 0.25 * mass_flux**0.75


@njit(cache=True, error_model="numpy", inline="always")
def attenuation_kernel(mdot, p_end, kp):
    """Attenuation ``phi = exp(-E)`` in (0, 1] and its exponent ``E = R_t R T l / (2 p_end c_sonic) =
    coef |mdot|^(3/4) / p_end`` (Eq. 10 corrected, R_t of Eq. 11); mdot [kg/s] (sign ignored), p_end [Pa]."""
    e = kp.tube_exponent_coef * abs(mdot) ** 0.75 / p_end
    return np.exp(-e), e


@njit(cache=True, error_model="numpy", inline="always")
def attenuated_flow_kernel(mdot, p_end, kp):
    """``phi mdot`` [kg/s] (Eq. 9 without the delay, phi of :func:`attenuation_kernel`) and its derivatives.

    mdot [kg/s] the valve flow (signed), p_end [Pa] absolute at the chamber end. Returns (phi mdot,
    d(phi mdot)/dmdot = phi (1 - 3/4 E) (1 at zero flow), d(phi mdot)/dp_end = phi mdot E / p_end).
    """
    phi, e = attenuation_kernel(mdot, p_end, kp)
    return phi * mdot, phi * (1.0 - 0.75 * e), phi * mdot * e / p_end


@functools.lru_cache(maxsize=16)
def _tube_record(gas: Gas, tube: Tube):
    return kernel_params.record(gas, tube=tube)[0]


def attenuation(mdot_kg_s, p_end_pa, gas: Gas, tube: Tube) -> np.ndarray:
    """Attenuation ``phi = exp(-R_t R T l / (2 p_end c_sonic))`` in (0, 1] (Eq. 10 corrected, see module;
    :func:`attenuation_kernel`). mdot_kg_s: valve mass flow [kg/s] (sign ignored); p_end_pa: absolute
    pressure at the tube's chamber end [Pa]; broadcast. phi = 1 at zero flow.
    """
    return kernel_params.elementwise(attenuation_kernel, _tube_record(gas, tube), mdot_kg_s, p_end_pa)


def attenuated_flow_with_jacobian(mdot_kg_s, p_end_pa, gas: Gas, tube: Tube):
    """``phi * mdot`` [kg/s] (Eq. 9 without the delay) and its derivatives wrt mdot and p_end
    (:func:`attenuated_flow_kernel`): three arrays of the broadcast shape."""
    return kernel_params.elementwise(attenuated_flow_kernel, _tube_record(gas, tube), mdot_kg_s, p_end_pa,
                                     outputs=3)
