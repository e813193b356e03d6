"""Sliding-mode pressure control of the three chambers (Eq. 53-61), one boundary layer per chamber.

Per chamber, with the tracking error ``s = p - p_d`` (Eq. 55-56, n = 1) [Pa]:

    u = u_eq - xi sat(s / zeta)                                                    (Eq. 53)

``u = c_f A`` [m^2] is the signed valve input of models/valve.py (``u > 0`` fills from the supply, ``u < 0``
vents to the atmosphere). The equivalent control ``u_eq`` makes ``s' = 0`` (Eq. 57-58) for the model: it
inverts the same kernels the twin and the estimator run, never a copy of them:

1. the chamber (Eq. 20 = Eq. 14 with ``V = pi r_c^2 l``, Eq. 15, so ``V'/V = l'/l``):
   ``models.chamber.pressure_rate_with_jacobian`` is linear in the mass flow on each side of 0, with the
   heat coefficient alpha_in (filling) or alpha_out (venting); its value at zero flow is the drift
   ``-alpha p l'/l`` and its slope the gain ``R T alpha / V``. The required flow is
   ``mdot_eq = (p_d' - drift) / gain`` (Eq. 60), on the side of its own sign;
2. the tube (Eq. 9-11): the attenuation ``models.tube.attenuation`` of the previous tick's valve flow
   ``models.valve.mass_flow(u_prev, p)`` (the paper's ``u(t - tau)``); the delay is not inverted;
3. the valve (Eq. 1-4): ``models.valve.mass_flow(+-1 m^2, p)`` is the flow per unit input from the supply
   or to the atmosphere, so ``|u_eq| = |mdot_eq| / (phi |mass_flow(+-1, p)|)`` (Eq. 61), and the input goes to
   a voltage by ``controllers.actuation.command_voltage`` (Eq. 5-6 inverted, continuous at the dead band).

The feedback is the chamber lengths and length rates (V and V' of Eq. 15) of a state, the estimator's or
the truth's, and the measured (or estimated) pressures.

Boundary layer and chattering. ``sat`` instead of ``sign`` makes u continuous in s: inside ``|s| <= zeta``
it is a proportional law whose pole ``xi (dp'/du) / zeta`` [1/s] should stay under the Eq. 54 bandwidth
``2 pi f_c / 5`` (1257 1/s at 1 kHz). With u continuous, and :func:`controllers.actuation.command_voltage`
continuous through the valve's dead band, an input that hovers around 0 at a set point leaves the spool
inside the overlap instead of throwing it from one side of the dead band to the other.

Errata and readings of Eq. 53-61 (for design.md 3.3):

- Eq. 54 ``zeta = 2 pi f_c p~_max / 5`` has the unit Pa/s, but ``sat(s/zeta)`` needs Pa. It is read as
  Slotine's boundary layer ``zeta = lambda^(n-1) p~_max`` with the bandwidth ``lambda = 2 pi f_c / 5`` (the
  sampling-rate bound of Slotine and Li): for the paper's n = 1 (Eq. 56), ``zeta = p~_max``.
  :func:`boundary_layer_pa` takes n.
- Eq. 61 lacks the ``sqrt(T)`` of Eq. 1: ``c_f A = mdot sqrt(T) / (p_u Psi phi)``.
- Eq. 61 writes ``Psi(p_s, p_a)`` while Eq. 1 orders the arguments ``Psi(p_d, p_u)`` (Eq. 3 the other way):
  with the supply upstream it is Eq. 1's ``Psi(p_a, p_s)``, what ``models.valve.mass_flow`` evaluates.
- Eq. 61's ``phi(u(t - T), ...)`` and the text's ``u(t - tau)`` are the previous control sample; Eq. 10
  takes the flow and ``p_end = p_a``, so it is ``phi(mdot_v(u_prev, p_a), p_a)``.
- The numerator ``p_d' + alpha p_a V'/V`` uses the actual pressure p_a (not p_d), as Eq. 14 and 57 demand;
  this is what is implemented (the drift term of Eq. 20 at the measured pressure).
- Eq. 59 picks filling by ``p_d >= p_a``. That is the sign of the switching term, not of the required flow:
  a chamber that stretches while it is above its set point may still need inflow to hold it. The side of
  u_eq is picked by the sign of ``mdot_eq`` (Eq. 60) instead; the sign of the total u picks the reservoir.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.actuation import BLEND_FRACTION, command_voltage
from models import chamber, tube, valve
from models.params import Params

BANDWIDTH_DIVISOR = 5.0  # Eq. 54: lambda = 2 pi f_c / 5


@dataclass(frozen=True)
class SmcGains:
    """Gains of Eq. 53-54, one value or one per chamber.

    feasible_error_pa: ``p~_max`` of Eq. 54 [Pa]; max_gain_m2: ``xi`` of Eq. 53 [m^2] (at most the valve's
    largest input); control_rate_hz: ``f_c`` of Eq. 54 [Hz], the rate the controller is called at.
    """

    feasible_error_pa: float | tuple[float, float, float]
    max_gain_m2: float | tuple[float, float, float]
    control_rate_hz: float

    def check(self) -> None:
        for name in ("feasible_error_pa", "max_gain_m2", "control_rate_hz"):
            values = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
            if values.size not in (1, 3) or not np.all(np.isfinite(values) & (values > 0.0)):
                raise ValueError(f"SmcGains.{name} must be one or 3 positive numbers, got {getattr(self, name)}")


def boundary_layer_pa(feasible_error_pa, control_rate_hz: float, order: int = 1) -> np.ndarray:
    """Boundary-layer width ``zeta = lambda^(n-1) p~_max`` [Pa] with ``lambda = 2 pi f_c / 5`` (Eq. 54 read
    dimensionally, see the module docstring; Eq. 55's n = ``order``). For n = 1, ``zeta = p~_max``."""
    lam = 2.0 * math.pi * control_rate_hz / BANDWIDTH_DIVISOR
    return np.asarray(feasible_error_pa, dtype=float) * lam ** (order - 1)


@dataclass(frozen=True)
class PressureCommand:
    """One tick's output of a pressure controller, per chamber (3,).

    input_m2: signed ``u = c_f A`` after the valve's limits; voltage_v: the valve command;
    saturation: +1 where the controller asked for more filling than the valve passes, -1 for venting, 0
    elsewhere (a cascade's outer integrator stops on it); error_pa: ``p - p_d`` (the SMC's s).
    """

    input_m2: np.ndarray
    voltage_v: np.ndarray
    saturation: np.ndarray
    error_pa: np.ndarray


def saturate_input(u_m2: np.ndarray, params: Params, blend_input_m2: float) -> PressureCommand:
    """The command for a requested input u_m2 (3,): clipped to the valve, voltage, saturation sign."""
    limit = params.valve.max_input_m2
    saturation = np.where(u_m2 >= limit, 1, np.where(u_m2 <= -limit, -1, 0))
    u = np.clip(u_m2, -limit, limit)
    return PressureCommand(u, command_voltage(u, params.valve, blend_input_m2), saturation, np.zeros(3))


def equivalent_control(pressure_ref_rate_pa_s, pressure_pa, length_m, length_rate_m_s, previous_input_m2,
                       params: Params) -> np.ndarray:
    """``u_eq`` [m^2] (..., 3) that makes ``s' = 0`` (Eq. 57-61, both flow directions; module docstring).

    pressure_ref_rate_pa_s: ``p_d'`` [Pa/s]; pressure_pa: ``p_a`` [Pa]; length_m, length_rate_m_s: the
    chamber lengths [m] and rates [m/s] (V and V', Eq. 15); previous_input_m2: the last tick's input (for the
    tube attenuation, Eq. 10-11). Where the required flow cannot pass (filling at or above the supply,
    venting at or below the atmosphere) the valve's largest input on that side is returned.
    """
    p = np.asarray(pressure_pa, dtype=float)
    gas = params.gas
    # Eq. 20 at a flow of +0 (filling side) and -0 (venting side): the drift and the two gains R T alpha / V.
    side = np.array([0.0, -np.finfo(float).tiny]).reshape((2,) + (1,) * p.ndim)
    pdot, _, _, _, gain = chamber.pressure_rate_with_jacobian(p, length_m, length_rate_m_s, side, params)
    drift = pdot[0]
    need_pa_s = np.asarray(pressure_ref_rate_pa_s, dtype=float) - drift
    filling = need_pa_s >= 0.0
    mdot_eq = need_pa_s / np.where(filling, gain[0], gain[1])  # Eq. 60
    # Eq. 1-4 per unit input from the supply (+1 m^2) and to the atmosphere (-1 m^2), and the previous flow.
    flows = valve.mass_flow(np.stack([np.broadcast_to(previous_input_m2, p.shape), np.ones_like(p), -np.ones_like(p)]),
                            p, gas)
    phi = tube.attenuation(flows[0], p, gas, params.tube)  # Eq. 10-11 from u(t - tau)
    per_input = np.where(filling, flows[1], -flows[2])  # > 0 where the flow can pass on that side
    limit = params.valve.max_input_m2
    # no flow needed: 0; a flow that cannot pass on its side (per_input <= 0): the full opening
    magnitude = np.divide(np.abs(mdot_eq), phi * per_input, out=np.where(mdot_eq == 0.0, 0.0, np.inf),
                          where=per_input > 0.0)
    return np.where(filling, 1.0, -1.0) * np.minimum(magnitude, limit)


class SlidingModeController:
    """Eq. 53-61 for the three chambers; call :meth:`command` once per tick (at ``gains.control_rate_hz``).

    Holds the previous input (for the tube attenuation). ``blend_input_m2``: the dead-band blend of
    :func:`controllers.actuation.command_voltage` (default 1 % of the valve's largest input).
    """

    def __init__(self, gains: SmcGains, params: Params, blend_input_m2: float | None = None):
        gains.check()
        self.gains = gains
        self.params = params
        self.zeta_pa = np.broadcast_to(boundary_layer_pa(gains.feasible_error_pa, gains.control_rate_hz), (3,)).copy()
        self.xi_m2 = np.broadcast_to(np.asarray(gains.max_gain_m2, dtype=float), (3,)).copy()
        self.blend_input_m2 = BLEND_FRACTION * params.valve.max_input_m2 if blend_input_m2 is None else blend_input_m2
        self.previous_input_m2 = np.zeros(3)

    def reset(self) -> None:
        self.previous_input_m2 = np.zeros(3)

    def command(self, pressure_ref_pa, pressure_ref_rate_pa_s, pressure_pa, length_m, length_rate_m_s) -> PressureCommand:
        """The valve command for set points ``p_d`` [Pa] and rates ``p_d'`` [Pa/s], measured pressures
        ``p_a`` [Pa] and the feedback's lengths [m] and length rates [m/s]; all (3,)."""
        p = np.asarray(pressure_pa, dtype=float)
        s = p - np.asarray(pressure_ref_pa, dtype=float)  # Eq. 56
        u_eq = equivalent_control(pressure_ref_rate_pa_s, p, length_m, length_rate_m_s, self.previous_input_m2,
                                  self.params)
        u = u_eq - self.xi_m2 * np.clip(s / self.zeta_pa, -1.0, 1.0)  # Eq. 53
        out = saturate_input(u, self.params, self.blend_input_m2)
        self.previous_input_m2 = out.input_m2
        return PressureCommand(out.input_m2, out.voltage_v, out.saturation, s)
