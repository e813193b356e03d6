"""Ziegler-Nichols tuning of the chamber-length PIDs (Sec. 5.2: one per chamber, the chambers differ), and
the gains of every controller as one ``[controller]`` TOML table.

Method: the ultimate-gain experiment (Ziegler and Nichols 1942, the closed-loop method), not the reaction
curve. A chamber driven by its pressure reference (inner SMC or PI loop closed) is a lightly damped mass on
a spring (Eq. 21: ~7 Hz, damping ratio ~0.3) behind the fast pressure loop: its open-loop step response
overshoots and rings, so it has no S-shaped curve with an inflection tangent, and the reaction-curve
table (made for overdamped, dead-time dominated plants) has nothing to read. The same resonance gives the
loop's phase -180 deg at a finite frequency just above it, where a proportional loop oscillates: the
ultimate-gain experiment reads ``K_u`` and ``T_u`` there, and it runs on the closed loop, so the chamber
stays around its operating point during the experiment (the open-loop step would drift on the stiffness
curve's nonlinearity).

:func:`ultimate_gain` runs the experiment on any plant given as a callable (the model here, the twin in
``spa control``): proportional loops of increasing gain, bisected (in log gain) between one whose
oscillation decays and one whose oscillation grows; ``T_u`` is the mean period of the last (near-sustained)
oscillation. :func:`ziegler_nichols` is the rule table, a pure function.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace

import numpy as np
import tomli_w

from controllers.pid import PidGains
from controllers.simulation import length_plant
from models.params import Controller, Params

# Ziegler-Nichols ultimate-gain rules: (Kp / K_u, Ti / T_u, Td / T_u); Ti = inf: no integral.
RULES = {
    "classic": (0.6, 0.5, 0.125),          # Ziegler and Nichols (1942): quarter-amplitude decay
    "pi": (0.45, 1.0 / 1.2, 0.0),
    "p": (0.5, math.inf, 0.0),
    "some-overshoot": (0.33, 0.5, 1.0 / 3.0),   # the usual less aggressive variants of the table
    "no-overshoot": (0.2, 0.5, 1.0 / 3.0),
}

# A plant for the experiment: ``make_plant()`` returns a fresh ``(step, y0)``: ``step(u)`` applies the input
# deviation u (from the operating point) for one tick and returns the output y after it; y0 is the output at
# the operating point.
PlantFactory = Callable[[], tuple[Callable[[float], float], float]]


@dataclass(frozen=True)
class UltimateGain:
    """``K_u`` [input unit / output unit] and ``T_u`` [s] of a proportional loop at its stability limit;
    ``growth``: the amplitude ratio (late over early) of that last run (1 = sustained)."""

    gain: float
    period_s: float
    growth: float


def ziegler_nichols(ultimate_gain_value: float, ultimate_period_s: float, rule: str = "classic",
                    derivative_filter: float | None = None) -> PidGains:
    """The Ziegler-Nichols table (:data:`RULES`): PID gains from ``K_u`` and ``T_u`` [s].

    Classic: ``Kp = 0.6 K_u, Ti = T_u / 2, Td = T_u / 8``.
    """
    if rule not in RULES:
        raise ValueError(f"unknown Ziegler-Nichols rule {rule!r} (known: {', '.join(RULES)})")
    if not (ultimate_gain_value > 0.0 and ultimate_period_s > 0.0):
        raise ValueError(f"K_u and T_u must be > 0, got {ultimate_gain_value}, {ultimate_period_s}")
    kp, ti, td = RULES[rule]
    extra = {} if derivative_filter is None else {"derivative_filter": derivative_filter}
    return PidGains(kp * ultimate_gain_value, ti * ultimate_period_s, td * ultimate_period_s, **extra)


def _proportional_run(make_plant: PlantFactory, gain: float, offset: float, ticks: int) -> np.ndarray:
    step, y0 = make_plant()
    r = y0 + offset
    y = np.empty(ticks)
    yk = y0
    for k in range(ticks):
        yk = step(gain * (r - yk))
        if not math.isfinite(yk):
            y[k:] = np.inf
            break
        y[k] = yk
    return y


def _growth(y: np.ndarray) -> float:
    """Peak-to-peak amplitude of the last quarter over that of the second quarter of the run."""
    if not np.all(np.isfinite(y)):
        return math.inf
    q = y.size // 4
    early, late = y[q:2 * q], y[3 * q:]
    spread_early = float(np.ptp(early))
    return math.inf if spread_early == 0.0 else float(np.ptp(late)) / spread_early


def _period(y: np.ndarray, dt_s: float) -> float:
    tail = y[y.size // 2:]
    centred = tail - tail.mean()
    ups = np.flatnonzero((centred[:-1] < 0.0) & (centred[1:] >= 0.0))
    if ups.size < 2:
        return math.nan
    # interpolated upward zero crossings
    times = (ups + centred[ups] / (centred[ups] - centred[ups + 1])) * dt_s
    return float(np.mean(np.diff(times)))


def ultimate_gain(make_plant: PlantFactory, dt_s: float, duration_s: float, offset: float,
                  gain_low: float, gain_high: float, rel_tol: float = 0.01, max_runs: int = 40) -> UltimateGain:
    """The ultimate-gain experiment (module docstring) on the plant of ``make_plant``.

    Each run starts the plant fresh and closes ``u = K (y0 + offset - y)`` for ``duration_s`` [s] at ticks
    of ``dt_s`` [s] (give several oscillation periods). ``gain_low`` must give a decaying oscillation and
    ``gain_high`` a growing one; the bracket is bisected in log gain to ``rel_tol``.
    """
    ticks = int(round(duration_s / dt_s))
    if ticks < 40:
        raise ValueError(f"duration_s / dt_s = {ticks} ticks: too few for the experiment")
    if not 0.0 < gain_low < gain_high:
        raise ValueError(f"need 0 < gain_low < gain_high, got {gain_low}, {gain_high}")
    y = _proportional_run(make_plant, gain_low, offset, ticks)
    growth = _growth(y)
    if growth >= 1.0:
        raise ValueError(f"gain_low = {gain_low:g} does not give a decaying oscillation")
    if _growth(_proportional_run(make_plant, gain_high, offset, ticks)) <= 1.0:
        raise ValueError(f"gain_high = {gain_high:g} does not give a growing oscillation")
    lo, hi = gain_low, gain_high
    for _ in range(max_runs):  # y, growth: the run at lo, the highest gain known to decay
        if hi / lo - 1.0 <= rel_tol:
            break
        mid = math.sqrt(lo * hi)
        y_mid = _proportional_run(make_plant, mid, offset, ticks)
        growth_mid = _growth(y_mid)
        if growth_mid < 1.0:
            lo, y, growth = mid, y_mid, growth_mid
        else:
            hi = mid
    return UltimateGain(math.sqrt(lo * hi), _period(y, dt_s), growth)


FEEDBACK_TIMING = ("truth", "static")  # the feedback a tuning is for: undelayed, or the IMU's 40 Hz behind its latency


def feedback_timing(params: Params, feedback: str) -> tuple[float, float]:
    """``(sample_period_s, latency_s)`` of the lengths the length PIDs see with ``feedback``: the truth's
    every tick, the static model's once per IMU orientation sample, its latency later (the estimators'
    lengths are predicted to "now" at 200 Hz: tune those as ``truth``)."""
    if feedback not in FEEDBACK_TIMING:
        raise ValueError(f"unknown feedback {feedback!r} for tuning (known: {', '.join(FEEDBACK_TIMING)})")
    if feedback == "truth":
        return 0.0, 0.0
    imu = params.sensors.imu
    return 1.0 / imu.orientation_rate_hz, imu.latency_s


def tune_on_model(params: Params, make_inner, rule: str = "some-overshoot", length_m: float = 0.1475,
                  dt_s: float = 1e-3, feedback: str = "truth") -> list[tuple[UltimateGain, PidGains]]:
    """The experiment on the model plant (controllers.simulation.length_plant), chamber by chamber, with the
    inner pressure controller ``make_inner()`` and the lengths as ``feedback`` delivers them
    (:func:`feedback_timing`): ``(K_u, T_u)`` and the rule's gains per chamber. A 2 um offset keeps the
    valves unsaturated (the small-signal K_u); the runs hold ~10 periods (0.6 s undelayed, 1.5 s behind the
    static model's delay, whose T_u is longer). ~1 min each undelayed."""
    period_s, latency_s = feedback_timing(params, feedback)
    delayed = period_s > 0.0 or latency_s > 0.0
    # the bracket: a delay lowers K_u below the undelayed ~1.9e7; too high a gain saturates the valves
    # within the longer run, a sustained (not growing) oscillation
    duration_s, gain_low, gain_high = (1.5, 1e6, 1e7) if delayed else (0.6, 1e7, 3e8)
    out = []
    for i in range(3):
        plant = length_plant(params, i, length_m, make_inner, dt_s, period_s, latency_s)
        u = ultimate_gain(plant, dt_s, duration_s, 2e-6, gain_low, gain_high, rel_tol=0.02)
        out.append((u, ziegler_nichols(u.gain, u.period_s, rule)))
    return out


# --- the [controller] table ---------------------------------------------------------------------------


DEFAULT_RULE = "some-overshoot"  # the rule of the default length gains (models/data/default_params.toml)


def length_gains(controller: Controller, feedback: str = "truth") -> list[PidGains]:
    """The three chambers' length PIDs of a ``[controller]`` table for ``feedback``: ``static`` has its own
    (tuned on its sampled, late lengths: :func:`feedback_timing`), every other feedback the control-rate
    ones."""
    kp, ti, td = ((controller.static_length_kp_pa_m, controller.static_length_ti_s, controller.static_length_td_s)
                  if feedback == "static" else
                  (controller.length_kp_pa_m, controller.length_ti_s, controller.length_td_s))
    return [PidGains(k, i, d, controller.derivative_filter) for k, i, d in zip(kp, ti, td, strict=True)]


def pi_gains(controller: Controller) -> PidGains:
    """The PI pressure baseline of a ``[controller]`` table."""
    return PidGains(controller.pi_kp_m2_pa, controller.pi_ti_s)


def with_length_gains(base: Controller, gains: list[PidGains], feedback: str = "truth") -> Controller:
    """``base`` with the three chambers' length PIDs for ``feedback`` (:func:`length_gains`) replaced by
    ``gains`` (e.g. from :func:`ziegler_nichols`)."""
    if len(gains) != 3:
        raise ValueError(f"with_length_gains needs one PidGains per chamber, got {len(gains)}")
    a, b, c = gains
    kp, ti, td = (a.kp, b.kp, c.kp), (a.ti_s, b.ti_s, c.ti_s), (a.td_s, b.td_s, c.td_s)
    if feedback == "static":
        return replace(base, static_length_kp_pa_m=kp, static_length_ti_s=ti, static_length_td_s=td)
    return replace(base, length_kp_pa_m=kp, length_ti_s=ti, length_td_s=td)


def controller_toml(controller: Controller) -> str:
    """The ``[controller]`` table as TOML text, for a parameter file (models.params.load reads it back)."""
    return tomli_w.dumps({"controller": {k: (list(v) if isinstance(v, tuple) else v)
                                         for k, v in asdict(controller).items()}})


def tune_to_toml(params_path=None, rule: str = DEFAULT_RULE, feedback: str = "truth") -> str:
    """Rerun the experiment of :func:`tune_on_model` for the parameters at ``params_path`` (default: the
    bundled ones) with the SMC inner loop and the lengths as ``feedback`` delivers them, and return their
    ``[controller]`` table with the new length gains (a comment line gives K_u and T_u): paste it into the
    parameter file. ~3 min."""
    from controllers.smc import SlidingModeController
    from models import params as model_params

    params = model_params.load(params_path)
    found = tune_on_model(params, lambda: SlidingModeController.from_params(params), rule, feedback=feedback)
    k_u = " / ".join(f"{u.gain:.4g}" for u, _ in found)
    t_u = " / ".join(f"{1e3 * u.period_s:.4g}" for u, _ in found)
    head = (f"# Ziegler-Nichols '{rule}' on the model plant, lengths as {feedback} feedback delivers them: "
            f"K_u = {k_u} Pa/m, T_u = {t_u} ms\n")
    return head + controller_toml(with_length_gains(params.controller, [g for _, g in found], feedback))
