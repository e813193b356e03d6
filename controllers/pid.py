"""Discrete PID controllers: the PI pressure baseline (Table 2's "PID", design.md 3.3) and the chamber-length
PID of Sec. 5.2, one object per chamber (the chambers differ: Sec. 5.2).

Law (parallel form, the integral kept in output units), at the fixed tick ``dt_s``::

    e = r - y
    v = feedforward + Kp e + I + D
    u = clip(v, output_min, output_max)
    I <- I + Kp dt / Ti e            (conditional integration, below)
    D <- a D - Kp Td / (Tf + dt) (y - y_prev),   a = Tf / (Tf + dt),   Tf = Td / N

- Derivative on the measurement, not on the error: a set-point step gives no derivative kick. It is
  filtered by a first-order low pass of time constant ``Td / N`` (backward Euler, stable for any dt).
- Anti-windup by conditional integration (clamping): the integral does not move in a direction that
  pushes the output further into a limit (``v > output_max`` with ``e > 0`` or ``v < output_min`` with
  ``e < 0``), nor in the direction a downstream loop reports as saturated (``hold = +1``: the inner loop
  cannot raise its output any further, ``-1``: any lower). Chosen over back-calculation because it needs no
  tracking time constant and stops the integral exactly, also for the saturation of an inner loop that
  this controller's output does not see.
- Scalar Python floats: three of these cost less per tick than one vectorised numpy call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.smc import PressureCommand, saturate_input
from models.params import Params

DERIVATIVE_FILTER = 10.0  # N of the derivative low pass Td / N (the usual 8-20)


@dataclass(frozen=True)
class PidGains:
    """Gains of one PID: ``kp`` [output unit / input unit], ``ti_s`` (inf: no integral), ``td_s`` (0: no
    derivative) [s], ``derivative_filter`` N [-] (derivative low pass ``td_s / N``)."""

    kp: float
    ti_s: float = math.inf
    td_s: float = 0.0
    derivative_filter: float = DERIVATIVE_FILTER

    def check(self) -> None:
        ok = (math.isfinite(self.kp) and self.kp > 0.0 and self.ti_s > 0.0 and math.isfinite(self.td_s)
              and self.td_s >= 0.0 and math.isfinite(self.derivative_filter) and self.derivative_filter > 0.0)
        if not ok:
            raise ValueError(f"PID gains need kp > 0, ti_s > 0, td_s >= 0, derivative_filter > 0: got {self}")


class PID:
    """One discrete PID (module docstring). ``anti_windup=False`` gives the plain integrator (for tests)."""

    def __init__(self, gains: PidGains, dt_s: float, output_min: float, output_max: float,
                 anti_windup: bool = True):
        gains.check()
        if not (dt_s > 0.0 and output_min < output_max):
            raise ValueError(f"PID needs dt_s > 0 and output_min < output_max, got {dt_s}, {output_min}, {output_max}")
        self.gains, self.dt_s = gains, dt_s
        self.output_min, self.output_max = output_min, output_max
        self.anti_windup = anti_windup
        self._ki_dt = gains.kp * dt_s / gains.ti_s  # 0 for ti_s = inf
        tf = gains.td_s / gains.derivative_filter
        self._d_pole = tf / (tf + dt_s)
        self._d_gain = gains.kp * gains.td_s / (tf + dt_s)
        self.integral = 0.0
        self.derivative = 0.0
        self.previous_measurement: float | None = None
        self.saturation = 0  # +1 / -1 when the last output was clipped at output_max / output_min

    def reset(self, integral: float = 0.0, measurement: float | None = None) -> None:
        """Start again with this integral (in output units, e.g. the output of a bumpless start)."""
        self.integral, self.derivative = integral, 0.0
        self.previous_measurement, self.saturation = measurement, 0

    def update(self, reference: float, measurement: float, feedforward: float = 0.0, hold: int = 0) -> float:
        """The output for this tick; ``hold``: the saturation sign of a downstream loop (module docstring)."""
        e = reference - measurement
        if self.previous_measurement is not None:
            self.derivative = self._d_pole * self.derivative - self._d_gain * (measurement - self.previous_measurement)
        self.previous_measurement = measurement
        v = feedforward + self.gains.kp * e + self.integral + self.derivative
        u = min(max(v, self.output_min), self.output_max)
        self.saturation = 1 if v > self.output_max else (-1 if v < self.output_min else 0)
        push = 1 if e > 0.0 else (-1 if e < 0.0 else 0)
        if not self.anti_windup or push == 0 or (push != self.saturation and push != hold):
            self.integral += self._ki_dt * e
        return u


class PressurePI:
    """The PI pressure baseline of Table 2 for the three chambers: one :class:`PID` each, output the valve
    input ``u`` [m^2] within the valve's limits, the same command path as the SMC (same interface)."""

    def __init__(self, gains: list[PidGains] | PidGains, params: Params, dt_s: float,
                 blend_input_m2: float | None = None, anti_windup: bool = True):
        per_chamber = gains if isinstance(gains, list) else [gains] * 3
        if len(per_chamber) != 3 or any(g.td_s != 0.0 for g in per_chamber):
            raise ValueError("PressurePI takes 3 PI gains (td_s = 0)")
        limit = params.valve.max_input_m2
        self.params = params
        self.loops = [PID(g, dt_s, -limit, limit, anti_windup) for g in per_chamber]
        self.blend_input_m2 = params.controller.valve_blend_input_m2 if blend_input_m2 is None else blend_input_m2

    @classmethod
    def from_params(cls, params: Params) -> PressurePI:
        """The PI of the parameters' ``[controller]`` table, ticking at its ``rate_hz``."""
        c = params.controller
        return cls(PidGains(c.pi_kp_m2_pa, c.pi_ti_s), params, 1.0 / c.rate_hz)

    def reset(self) -> None:
        for loop in self.loops:
            loop.reset()

    def command(self, pressure_ref_pa, pressure_ref_rate_pa_s, pressure_pa, length_m,
                length_rate_m_s) -> PressureCommand:
        """As :meth:`controllers.smc.SlidingModeController.command`; the PI uses only the pressures."""
        u = np.array([loop.update(float(r), float(y))
                      for loop, r, y in zip(self.loops, pressure_ref_pa, pressure_pa, strict=True)])
        out = saturate_input(u, self.params, self.blend_input_m2)
        saturation = np.array([loop.saturation for loop in self.loops])
        return PressureCommand(out.input_m2, out.voltage_v, saturation,
                               np.asarray(pressure_pa, dtype=float) - np.asarray(pressure_ref_pa, dtype=float))
