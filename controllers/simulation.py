"""Closed loops against the estimator's own model as the plant (``models.system.step``, model = truth, no
twin extras): what the controllers' tests and the Ziegler-Nichols experiment on the model run. The loop
against the twin (``spa control``) is built on the same controller interfaces.

The plant is ``models.system.step`` with the tube's attenuation (``with_tube=True``: the SMC inverts it) and
the input held over each tick; the feedback is the plant's own state (perfect feedback: pressure, length
and length rate), read at the start of the tick.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controllers.cascade import LengthCascade
from controllers.pid import PressurePI
from controllers.references import SetPoints
from controllers.smc import SlidingModeController
from models import chamber, system
from models.params import Params


@dataclass(frozen=True)
class ClosedLoopRun:
    """Ticks ``t_s`` (N,), the plant state at each tick ``x`` (N, 9), the inputs ``input_m2`` and voltages
    ``voltage_v`` (N, 3) applied from that tick on, the pressure references (N, 3) and inner errors (N, 3)."""

    t_s: np.ndarray
    x: np.ndarray
    input_m2: np.ndarray
    voltage_v: np.ndarray
    pressure_ref_pa: np.ndarray
    error_pa: np.ndarray


def rest_state(pressure_pa, params: Params) -> np.ndarray:
    """Model state (9,) at rest at the chamber pressures (3,) [Pa]: lengths from Eq. 40-42."""
    p = np.asarray(pressure_pa, dtype=float)
    return np.concatenate([p, chamber.static_length(p, params), np.zeros(3)])


def run(controller: SlidingModeController | PressurePI | LengthCascade, set_points: SetPoints, x0,
        params: Params) -> ClosedLoopRun:
    """Run ``controller`` over the ticks ``set_points.t_s`` (uniform) from the model state ``x0`` (9,).

    A pressure controller gets ``set_points`` of kind "pressure", a :class:`LengthCascade` of kind "length".
    """
    t = set_points.t_s
    dt = float(t[1] - t[0])
    cascade = isinstance(controller, LengthCascade)
    if cascade != (set_points.kind == "length"):
        raise ValueError(f"{type(controller).__name__} cannot track {set_points.kind} set points")
    n = t.size
    xs, us, vs = np.empty((n, 9)), np.empty((n, 3)), np.empty((n, 3))
    refs, errs = np.empty((n, 3)), np.empty((n, 3))
    x = np.asarray(x0, dtype=float).copy()
    for k in range(n):
        p, l, ldot = x[:3], x[3:6], x[6:9]
        if isinstance(controller, LengthCascade):
            out = controller.command(set_points.value[k], set_points.feedforward_pa[k],
                                     set_points.feedforward_rate_pa_s[k], p, l, ldot)
            valve, refs[k] = out.valve, out.pressure_ref_pa
        else:
            valve = controller.command(set_points.value[k], set_points.rate[k], p, l, ldot)
            refs[k] = set_points.value[k]
        xs[k], us[k], vs[k], errs[k] = x, valve.input_m2, valve.voltage_v, valve.error_pa
        x = system.step(x, valve.input_m2, dt, params, with_tube=True)
    return ClosedLoopRun(t, xs, us, vs, refs, errs)


def length_plant(params: Params, chamber_index: int, length_m: float, make_inner, dt_s: float,
                 sample_period_s: float = 0.0, latency_s: float = 0.0):
    """The plant of chamber ``chamber_index`` for the Ziegler-Nichols experiment (controllers/tuning.py).

    Input: the deviation [Pa] of that chamber's pressure reference from the static pressure that holds
    ``length_m`` [m] (the others hold it unchanged); output: its length [m] after each tick of ``dt_s``.
    The reference is clipped to ``[atmosphere_pa, supply_pa]`` and tracked by ``make_inner()`` (a fresh SMC
    or PI per run) on the model plant, from rest at that length.

    The output is the length as the feedback delivers it: sampled every ``sample_period_s`` [s] (0: every
    tick) and seen ``latency_s`` [s] later, held in between: the static inverse model's lengths come from
    the IMU orientation at 40 Hz behind its latency (controllers/loop.py ``static``), the undelayed model
    (both 0) is the truth feedback's.
    """
    if sample_period_s < 0.0 or latency_s < 0.0:
        raise ValueError(f"sample_period_s and latency_s must be >= 0, got {sample_period_s}, {latency_s}")
    p_op = chamber.static_pressure_with_rate(np.full(3, length_m), np.zeros(3), params)[0]
    gas = params.gas
    zero = np.zeros(3)
    every = max(1, int(round(sample_period_s / dt_s)))  # ticks between feedback samples
    behind = int(round(latency_s / dt_s))  # ticks from a sample to its use

    def make():
        inner = make_inner()
        state = {"x": rest_state(p_op, params)}
        y0 = float(state["x"][3 + chamber_index])
        lengths = [y0]  # the true length after each tick; [0]: at rest

        def step(dp_pa: float) -> float:
            x = state["x"]
            ref = p_op.copy()
            ref[chamber_index] = min(max(p_op[chamber_index] + dp_pa, gas.atmosphere_pa), gas.supply_pa)
            valve = inner.command(ref, zero, x[:3], x[3:6], x[6:9])
            state["x"] = system.step(x, valve.input_m2, dt_s, params, with_tube=True)
            lengths.append(float(state["x"][3 + chamber_index]))
            seen = len(lengths) - 1 - behind  # the newest tick whose sample has arrived
            return lengths[max(0, seen - seen % every)] if seen > 0 else y0

        return step, y0

    return make
