"""The paper's closed-loop references (Sec. 5, Tables 2-3, Fig. 5-12) as per-chamber set points.

The references are the twin's closed-loop scenarios (models/data/scenarios/*.toml, design.md 4.3), read
through their public ``Scenario.programs``, never a second copy of the schedules:

- ``pressure-steps`` (controller ``smc`` or ``pi``): ``[pressure_pa]``, Table 2 / Fig. 5;
- ``length-steps`` (``pid-length``): ``[length_m]``, Table 3 / Fig. 6;
- ``pcc-steps``, ``circle-T200``, ``circle-T100``, ``circle-T5`` (``pid-length``): ``[phi_deg]``,
  ``[theta_deg]``, ``[arc_length_m]``, mapped to chamber lengths by Eq. 13 (``models.pcc.lengths_from_q``
  in the bending-vector form ``kappa = theta (cos phi, sin phi)``).

Reachability. A chamber can neither go below the atmosphere (no vacuum, Sec. 5.2) nor above the supply.
Pressure set points are clipped to ``[atmosphere_pa, supply_pa]``; length set points to the lengths that
those pressures hold at rest, ``models.chamber.static_length`` (Eq. 40-42), per chamber. A clipped set
point is reachable, so no integrator winds up on it; the clip is reported once per reference with a
warning (the circle references at ``l_a = 0.1402 m`` need ``l < l0`` on one side: the paper's Fig. 7 shows
the same). Each length set point carries its static feedforward pressure ``p_atm + 2 S(eps)`` (Eq. 52 at
rest, the inverse of ``static_length``) and that pressure's rate for the cascade (controllers/cascade.py).

Rates. Steps contribute nothing (a step's rate is a Dirac the controllers cannot use); ramps and sine
segments are differentiated by central differences of the programs without their steps.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from models import chamber, pcc
from models.params import Params
from models.twin.scenarios import Program, Scenario, ScenarioError

_RATE_STEP_S = 1.0e-4  # central-difference step of the smooth parts
_PCC = ("phi_deg", "theta_deg", "arc_length_m")


@dataclass(frozen=True)
class SetPoints:
    """Set points at times ``t_s`` (N,), per chamber (N, 3), in SI.

    kind: "pressure" (value [Pa]) or "length" (value [m]); rate: its rate [unit/s]; feedforward_pa,
    feedforward_rate_pa_s: the static pressure that holds the value at rest and its rate (= value and rate
    for pressures); clipped: where the reference asked for more than the actuator reaches.
    """

    t_s: np.ndarray
    kind: str
    value: np.ndarray
    rate: np.ndarray
    feedforward_pa: np.ndarray
    feedforward_rate_pa_s: np.ndarray
    clipped: np.ndarray

    @property
    def unit(self) -> str:
        return "Pa" if self.kind == "pressure" else "m"


def reachable_lengths(params: Params) -> tuple[np.ndarray, np.ndarray]:
    """Per chamber (3,) the shortest and longest length [m] held at rest between the atmosphere and the
    supply (``models.chamber.static_length``, Eq. 40-42)."""
    gas = params.gas
    return (chamber.static_length(np.full(3, gas.atmosphere_pa), params),
            chamber.static_length(np.full(3, gas.supply_pa), params))


def _value_and_rate(program: Program, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    smooth = Program(program.size, ramps=program.ramps, sines=program.sines)
    if not (smooth.ramps or smooth.sines):
        return program(t), np.zeros(t.shape + (program.size,))
    rate = (smooth(t + _RATE_STEP_S) - smooth(t - _RATE_STEP_S)) / (2.0 * _RATE_STEP_S)
    return program(t), rate


class Reference:
    """The set points of a closed-loop scenario for the parameters ``params`` (module docstring).

    Call it on an array of times (vectorised: sample the whole run once, not per tick).
    """

    def __init__(self, scenario: Scenario, params: Params):
        if not scenario.closed_loop:
            raise ScenarioError(f"{scenario.source}: scenario '{scenario.name}' is not closed-loop "
                                f"(drive = {scenario.drive!r}): it has no set points")
        self.scenario, self.params = scenario, params
        self.kind = "pressure" if scenario.controller in ("smc", "pi") else "length"
        self._warned = False

    @property
    def channels(self) -> tuple[str, str, str]:
        """Metric channel names of the three chambers: ``p1..p3`` or ``l1..l3``."""
        letter = "p" if self.kind == "pressure" else "l"
        return (f"{letter}1", f"{letter}2", f"{letter}3")

    def step_times(self) -> np.ndarray:
        """Times [s] > 0 at which a step of any program changes a set point (sorted, unique)."""
        times = {row[0] for prog in self.scenario.programs.values() for row in prog.steps if row[0] > 0.0}
        return np.array(sorted(times))

    def _raw(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        programs = self.scenario.programs
        if self.kind == "pressure":
            return _value_and_rate(programs["pressure_pa"], t)
        if "length_m" in programs:
            return _value_and_rate(programs["length_m"], t)
        (phi, phi_rate), (theta, theta_rate), (arc, arc_rate) = (
            _value_and_rate(programs[k], t) for k in _PCC)
        phi, phi_rate = np.deg2rad(phi[..., 0]), np.deg2rad(phi_rate[..., 0])
        theta, theta_rate = np.deg2rad(theta[..., 0]), np.deg2rad(theta_rate[..., 0])
        c, s = np.cos(phi), np.sin(phi)
        q = np.stack([arc[..., 0], theta * c, theta * s], axis=-1)
        q_rate = np.stack([arc_rate[..., 0], theta_rate * c - theta * s * phi_rate,
                           theta_rate * s + theta * c * phi_rate], axis=-1)
        geometry = self.params.geometry
        return pcc.lengths_from_q(q, geometry), pcc.lengths_from_q(q_rate, geometry)  # Eq. 13 (linear in q)

    def __call__(self, t_s) -> SetPoints:
        t = np.asarray(t_s, dtype=float)
        value, rate = self._raw(t)
        gas = self.params.gas
        if self.kind == "pressure":
            lo, hi = np.full(3, gas.atmosphere_pa), np.full(3, gas.supply_pa)
        else:
            lo, hi = reachable_lengths(self.params)
        clipped = (value < lo) | (value > hi)
        value = np.clip(value, lo, hi)
        rate = np.where(clipped, 0.0, rate)
        if clipped.any() and not self._warned:
            self._warned = True
            chambers = sorted({int(j) + 1 for j in np.argwhere(clipped)[:, -1]})
            warnings.warn(f"scenario '{self.scenario.name}': the set points of chamber(s) {chambers} leave the "
                          f"reachable range (no vacuum, nothing above the supply) on {clipped.mean():.1%} of the "
                          f"samples; they are clipped to it", RuntimeWarning, stacklevel=2)
        if self.kind == "pressure":
            return SetPoints(t, self.kind, value, rate, value, rate, clipped)
        feedforward, feedforward_rate = chamber.static_pressure_with_rate(value, rate, self.params)
        return SetPoints(t, self.kind, value, rate, feedforward, feedforward_rate, clipped)
