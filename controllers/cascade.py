"""The paper's Fig. 1 cascade for the chamber lengths (Sec. 5.2, design.md 5b), per chamber:

    length PID  ->  pressure reference in [atmosphere, supply]  ->  SMC or PI  ->  valve command

The length PID adds its correction to the static feedforward of the reference (the pressure that holds the
set length at rest, Eq. 40-42 through the stiffness S, from :mod:`controllers.references`). Its output is
clipped to what the valves can reach, ``[atmosphere_pa, supply_pa]``, and its integral stops (conditional
integration, :mod:`controllers.pid`) both when that clip acts and when the inner pressure controller
reported its valve saturated in the same direction on the previous tick (one tick late: the inner loop
runs after the outer one).

The inner loop's ``p_d'`` is the rate of the feedforward (smooth, from the reference); the PID's own
correction is not differentiated (it carries the feedback's noise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.pid import PID, PidGains, PressurePI
from controllers.smc import PressureCommand, SlidingModeController
from models.params import Params


@dataclass(frozen=True)
class CascadeCommand:
    """One tick of the cascade: the clipped pressure references (3,) [Pa] and the valve command."""

    pressure_ref_pa: np.ndarray
    valve: PressureCommand


class LengthCascade:
    """Three length PIDs (``gains``: one :class:`PidGains` per chamber, [Pa/m], s) over a pressure
    controller (:class:`SlidingModeController` or :class:`PressurePI`), ticking every ``dt_s``."""

    def __init__(self, gains: list[PidGains], pressure_controller: SlidingModeController | PressurePI,
                 params: Params, dt_s: float, anti_windup: bool = True):
        if len(gains) != 3:
            raise ValueError(f"LengthCascade needs one PidGains per chamber, got {len(gains)}")
        gas = params.gas
        self.loops = [PID(g, dt_s, gas.atmosphere_pa, gas.supply_pa, anti_windup) for g in gains]
        self.inner = pressure_controller
        self._inner_saturation = [0, 0, 0]

    @classmethod
    def from_params(cls, params: Params, pressure_controller: str = "smc", feedback: str = "truth") -> LengthCascade:
        """The cascade of the parameters' ``[controller]`` table over the SMC (``"smc"``) or the PI (``"pi"``),
        with the length gains for ``feedback`` (controllers.tuning.length_gains)."""
        from controllers.tuning import length_gains

        inners: dict[str, type[SlidingModeController] | type[PressurePI]] = {"smc": SlidingModeController,
                                                                           "pi": PressurePI}
        inner = inners.get(pressure_controller)
        if inner is None:
            raise ValueError(f"pressure controller: expected smc or pi, got {pressure_controller!r}")
        return cls(length_gains(params.controller, feedback), inner.from_params(params), params,
                   1.0 / params.controller.rate_hz)

    def reset(self) -> None:
        for loop in self.loops:
            loop.reset()
        self.inner.reset()
        self._inner_saturation = [0, 0, 0]

    def command(self, length_ref_m, feedforward_pa, feedforward_rate_pa_s, pressure_pa, length_m,
                length_rate_m_s) -> CascadeCommand:
        """The valve command for length set points (3,) [m] with their static feedforward pressures [Pa]
        and its rates [Pa/s], from measured pressures [Pa] and the feedback's lengths [m] and rates [m/s]."""
        p_ref = np.array([loop.update(float(r), float(y), float(ff), hold)
                          for loop, r, y, ff, hold in zip(self.loops, length_ref_m, length_m, feedforward_pa,
                                                          self._inner_saturation, strict=True)])
        valve = self.inner.command(p_ref, feedforward_rate_pa_s, pressure_pa, length_m, length_rate_m_s)
        self._inner_saturation = valve.saturation.tolist()
        return CascadeCommand(p_ref, valve)
