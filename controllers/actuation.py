"""From a valve input to the valve's voltage, shared by every pressure controller (SMC and PI).

The controllers compute the signed input ``u = c_f A`` [m^2] of the estimator's model (models/valve.py); the
bench takes a voltage. ``models.valve.voltage_for_input`` inverts the static spool map (Eq. 5-8): it puts the
spool just past the slider's overlap for any ``u != 0``, so it jumps from ``-V_db`` to ``+V_db`` at ``u = 0``
(``V_db = command_limit (b/2 - r)/(b/2 + r)``, 0.38 V by default). A controller whose input hovers around 0
(pressure noise at a set point) would then throw the spool across the dead band every tick: the flow would
chatter between filling and venting.

:func:`command_voltage` removes the jump: below ``blend_input_m2`` the voltage is scaled linearly down to 0,
``V(u) = V(sign(u) u_b) |u| / u_b``, so it is continuous and monotone in u. An input that small leaves the spool
inside the overlap (the valve closed) instead of at its edge. The price is a dead zone of at most ``u_b`` in
the input the valve realises, which the controllers' feedback absorbs.
"""

from __future__ import annotations

import numpy as np

from models import valve
from models.params import Valve

BLEND_FRACTION = 0.01  # default u_b as a fraction of the valve's largest input


def command_voltage(u_m2, valve_params: Valve, blend_input_m2: float) -> np.ndarray:
    """Voltage [V] (..., 3) for the signed input u_m2 (..., 3) [m^2], continuous through the dead band.

    ``|u| >= blend_input_m2``: :func:`models.valve.voltage_for_input` (Eq. 5-6 inverted, static spool of
    Eq. 7-8); below it, that voltage at ``sign(u) blend_input_m2`` scaled by ``|u| / blend_input_m2``.
    The input is clipped to ``+-max_input_m2`` first, so the voltage stays inside ``+-command_limit_v``.
    """
    if not blend_input_m2 > 0.0:
        raise ValueError(f"blend_input_m2 must be > 0, got {blend_input_m2}")
    limit = valve_params.max_input_m2
    u = np.clip(np.asarray(u_m2, dtype=float), -limit, limit)
    small = np.abs(u) < blend_input_m2
    at = np.where(small, np.where(u < 0.0, -blend_input_m2, blend_input_m2), u)
    scale = np.where(small, np.abs(u) / blend_input_m2, 1.0)
    return valve.voltage_for_input(at, valve_params) * scale
