"""Sliding-mode pressure control of the three chambers (Eq. 53-61), one boundary layer per chamber.

Per chamber, with the tracking error ``s = p - p_d`` (Eq. 55-56, n = 1) [Pa]:

    u = u_eq - xi sat(s / zeta)                                                    (Eq. 53)

``u = c_f A`` [m^2] is the signed valve input of models/valve.py (``u > 0`` fills from the supply, ``u < 0``
vents to the atmosphere). The equivalent control ``u_eq`` makes ``s' = 0`` (Eq. 57-58) for the model: it
inverts the same kernels the twin and the estimator run, never a copy of them:

1. the chamber (Eq. 20 = Eq. 14 with ``V = pi r_c^2 l``, Eq. 15, so ``V'/V = l'/l``):
   ``models.chamber.pressure_rate_kernel`` is linear in the mass flow on each side of 0, with the
   heat coefficient alpha_in (filling) or alpha_out (venting); its value at zero flow is the drift
   ``-alpha p l'/l`` and its slope the gain ``R T alpha / V``. The required flow is
   ``mdot_eq = (p_d' - drift) / gain`` (Eq. 60), on the side of its own sign;
2. the tube (Eq. 9-11): the attenuation ``models.tube.attenuation_kernel`` of the previous tick's valve flow
   ``models.valve.mass_flow_kernel(u_prev, p)`` (the paper's ``u(t - tau)``); the delay is not inverted;
3. the valve (Eq. 1-4): ``models.valve.mass_flow_kernel(+-1 m^2, p)`` is the flow per unit input from the supply
   or to the atmosphere, so ``|u_eq| = |mdot_eq| / (phi |mass_flow(+-1, p)|)`` (Eq. 61), and the input goes to
   a voltage by ``models.valve.command_voltage_kernel`` (Eq. 5-6 inverted, continuous at the dead band).

The feedback is the chamber lengths and length rates (V and V' of Eq. 15) of a state, the estimator's or
the truth's, and the measured (or estimated) pressures.

Speed: one tick of the three chambers is one numba call (:func:`smc_tick_kernel`) on the parameter record
``kp`` of models/kernel_params.py, ~3 us; the numpy :func:`equivalent_control` is the same kernel
elementwise, for tests.

Boundary layer and chattering. ``sat`` instead of ``sign`` makes u continuous in s: inside ``|s| <= zeta``
it is a proportional law whose pole ``xi (dp'/du) / zeta`` [1/s] should stay under the Eq. 54 bandwidth
``2 pi f_c / 5`` (1257 1/s at 1 kHz). With u continuous, and :func:`models.valve.command_voltage_kernel`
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
from numba import njit

from models import chamber, kernel_params, tube, valve
from models.params import Params

BANDWIDTH_DIVISOR = 5.0  # Eq. 54: lambda = 2 pi f_c / 5
_VENTING = -np.finfo(float).tiny  # a flow of -0: the venting side of Eq. 20's heat coefficient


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


@njit(cache=True, error_model="numpy", inline="always")
def saturate_kernel(u, blend_input_m2, kp):
    """A requested input u [m^2] clipped to the valve: (input [m^2], voltage [V], saturation sign)."""
    limit = kp.max_input_m2
    saturation = 1.0 if u >= limit else (-1.0 if u <= -limit else 0.0)
    u = min(max(u, -limit), limit)
    return u, valve.command_voltage_kernel(u, blend_input_m2, kp), saturation


@njit(cache=True, error_model="numpy")
def saturate_rows_kernel(u, blend_input_m2, kp, out):
    """:func:`saturate_kernel` for the three chambers of ``u`` (3,): ``out`` (4, 3) gets input, voltage,
    saturation (row 3, the error, is left to the caller)."""
    for i in range(3):
        out[0, i], out[1, i], out[2, i] = saturate_kernel(u[i], blend_input_m2, kp)


@njit(cache=True, error_model="numpy", inline="always")
def equivalent_control_kernel(i, pressure_ref_rate, p, l, ldot, u_prev, kp):
    """``u_eq`` [m^2] of chamber i that makes ``s' = 0`` (Eq. 57-61, module docstring); see
    :func:`equivalent_control`."""
    # Eq. 20 at a flow of +0 (filling side) and -0 (venting side): the drift and the two gains R T alpha / V.
    drift, _, _, _, gain_in = chamber.pressure_rate_kernel(i, p, l, ldot, 0.0, kp)
    gain_out = chamber.pressure_rate_kernel(i, p, l, ldot, _VENTING, kp)[4]
    need = pressure_ref_rate - drift
    filling = need >= 0.0
    mdot_eq = need / (gain_in if filling else gain_out)  # Eq. 60
    t_k = kp.temperature_k
    phi = tube.attenuation_kernel(valve.mass_flow_kernel(u_prev, p, t_k, kp)[0], p, kp)[0]  # Eq. 10-11, u(t - tau)
    # Eq. 1-4 per unit input from the supply (+1 m^2) or to the atmosphere (-1 m^2): > 0 where it can pass
    per_input = valve.mass_flow_kernel(1.0, p, t_k, kp)[0] if filling else -valve.mass_flow_kernel(-1.0, p, t_k, kp)[0]
    if mdot_eq == 0.0:
        magnitude = 0.0  # no flow needed: no input, also where no flow could pass
    elif per_input > 0.0:
        magnitude = abs(mdot_eq) / (phi * per_input)  # Eq. 61
    else:
        magnitude = np.inf  # the flow cannot pass on its side: the full opening
    return (1.0 if filling else -1.0) * min(magnitude, kp.max_input_m2)


@njit(cache=True, error_model="numpy")
def smc_tick_kernel(p_ref, p_ref_rate, p, l, ldot, u_prev, zeta, xi, blend_input_m2, kp, out):
    """One tick of Eq. 53-61 for the three chambers, all (3,) SI (see :meth:`SlidingModeController.command`);
    zeta [Pa], xi [m^2] per chamber. ``out`` (4, 3): input [m^2], voltage [V], saturation, error s [Pa]."""
    for i in range(3):
        s = p[i] - p_ref[i]  # Eq. 56
        u_eq = equivalent_control_kernel(i, p_ref_rate[i], p[i], l[i], ldot[i], u_prev[i], kp)
        u = u_eq - xi[i] * min(max(s / zeta[i], -1.0), 1.0)  # Eq. 53
        out[0, i], out[1, i], out[2, i] = saturate_kernel(u, blend_input_m2, kp)
        out[3, i] = s


def _vector(value) -> np.ndarray:
    return np.ascontiguousarray(value, dtype=float)


def saturate_input(u_m2, params: Params, blend_input_m2: float) -> PressureCommand:
    """The command for a requested input u_m2 (3,): clipped to the valve, voltage, saturation sign."""
    out = np.zeros((4, 3))
    saturate_rows_kernel(_vector(u_m2), blend_input_m2, kernel_params.from_params(params)[0], out)
    return PressureCommand(out[0], out[1], out[2], out[3])


def equivalent_control(pressure_ref_rate_pa_s, pressure_pa, length_m, length_rate_m_s, previous_input_m2,
                       params: Params) -> np.ndarray:
    """``u_eq`` [m^2] (..., 3) that makes ``s' = 0`` (Eq. 57-61, both flow directions; module docstring).

    pressure_ref_rate_pa_s: ``p_d'`` [Pa/s]; pressure_pa: ``p_a`` [Pa]; length_m, length_rate_m_s: the
    chamber lengths [m] and rates [m/s] (V and V', Eq. 15); previous_input_m2: the last tick's input (for the
    tube attenuation, Eq. 10-11). Where the required flow cannot pass (filling at or above the supply,
    venting at or below the atmosphere) the valve's largest input on that side is returned.
    """
    return kernel_params.elementwise(equivalent_control_kernel, kernel_params.from_params(params)[0],
                                     pressure_ref_rate_pa_s, pressure_pa, length_m, length_rate_m_s,
                                     previous_input_m2, per_chamber=True)


class SlidingModeController:
    """Eq. 53-61 for the three chambers; call :meth:`command` once per tick (at ``gains.control_rate_hz``).

    Holds the previous input (for the tube attenuation). ``blend_input_m2``: the dead-band blend of
    :func:`models.valve.command_voltage_kernel` (default ``params.controller.valve_blend_input_m2``).
    """

    def __init__(self, gains: SmcGains, params: Params, blend_input_m2: float | None = None):
        gains.check()
        self.gains = gains
        self.params = params
        self.kp = kernel_params.from_params(params)[0]
        self.zeta_pa = np.broadcast_to(boundary_layer_pa(gains.feasible_error_pa, gains.control_rate_hz), (3,)).copy()
        self.xi_m2 = np.broadcast_to(np.asarray(gains.max_gain_m2, dtype=float), (3,)).copy()
        self.blend_input_m2 = params.controller.valve_blend_input_m2 if blend_input_m2 is None else blend_input_m2
        if not self.blend_input_m2 > 0.0:
            raise ValueError(f"blend_input_m2 must be > 0, got {self.blend_input_m2}")
        self.previous_input_m2 = np.zeros(3)

    @classmethod
    def from_params(cls, params: Params) -> SlidingModeController:
        """The SMC of the parameters' ``[controller]`` table."""
        c = params.controller
        return cls(SmcGains(c.smc_feasible_error_pa, c.smc_max_gain_m2, c.rate_hz), params)

    def reset(self) -> None:
        self.previous_input_m2 = np.zeros(3)

    def command(self, pressure_ref_pa, pressure_ref_rate_pa_s, pressure_pa, length_m,
                length_rate_m_s) -> PressureCommand:
        """The valve command for set points ``p_d`` [Pa] and rates ``p_d'`` [Pa/s], measured pressures
        ``p_a`` [Pa] and the feedback's lengths [m] and length rates [m/s]; all (3,)."""
        out = np.empty((4, 3))
        smc_tick_kernel(_vector(pressure_ref_pa), _vector(pressure_ref_rate_pa_s), _vector(pressure_pa),
                        _vector(length_m), _vector(length_rate_m_s), self.previous_input_m2, self.zeta_pa,
                        self.xi_m2, self.blend_input_m2, self.kp, out)
        self.previous_input_m2 = out[0]
        return PressureCommand(out[0], out[1], out[2], out[3])
