"""Variable keys, the state layout and the graph's units.

Per grid step k there is one variable ``S(k)`` of 15 numbers:

- ``p`` (3): chamber pressures in kPa (absolute);
- ``l`` (3): chamber lengths in mm, ``ld`` (3) their rates in mm/s;
- ``w`` (3): the unknown disturbance accelerations acting on them in m/s^2 (of order 1: in mm/s^2
  they shared a Cholesky block with the bias walk at a ~1e10 spread of scales, and iSAM2 found the
  first window's system indeterminate)
  (estimation.factors.custom.process_factor);
- ``b`` (3): the gyro bias in mrad/s, a slow random walk;

and one variable for the whole run, ``MOUNT``: the correction (3) in mrad of the IMU's mounting
(Eq. 48), a rotation vector in the IMU frame: ``IMU_R_1 = Exp(mount) IMU_R_1,nominal``.

One key per step rather than one per kind: iSAM2's cost grows with the number of variables, and the
fixed-lag window's p99 tick fell from ~8 ms to ~0.4 ms when three keys per step became one (measured
with C++ factors of the same shapes, 0.5 s window at 200 Hz).

The graph works in these well-scaled units (entries of order 1-1000, comparable whitened errors);
every interface outside ``estimation/`` is SI. :func:`to_si` / :func:`from_si` convert the 9-vector
``x = (p [Pa], l [m], l' [m/s])`` of models/system.py.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import ArrayLike

PA_PER_UNIT = 1.0e3  # graph pressure unit: kPa
M_PER_UNIT = 1.0e-3  # graph length unit: mm
RAD_S_PER_UNIT = 1.0e-3  # graph bias unit: mrad/s
RAD_PER_UNIT = 1.0e-3  # graph mounting unit: mrad
M_S2_PER_UNIT = 1.0  # graph disturbance unit: m/s^2
W_TO_LENGTH_RATE = M_S2_PER_UNIT / M_PER_UNIT  # graph length units per s^2 in one disturbance unit

DIM = 15
#: Slices of S(k): pressures, lengths, rates, disturbances, gyro bias.
SP, SL, SLD, SW, SB = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)
SX = slice(3, 12)  # (l, ld, w): the part the mechanics acts on

#: Diagonal map from graph units to SI for the 9-vector (p, l, l').
SI_PER_GRAPH = np.array([PA_PER_UNIT] * 3 + [M_PER_UNIT] * 6)


def S(k: int) -> int:
    return gtsam.symbol("s", k)


MOUNT = gtsam.symbol("m", 0)

#: The shape beyond PCC (``--shape two-piece``, estimation/factors/shape.py): per grid step one variable ``C(k)``
#: of ``CDIM`` numbers, the bend-mode coordinates ``c`` of models/backbone.py's TWO_PIECE in mrad (RAD_PER_UNIT).
#: A key of its own, so that the PCC graph keeps its 15-number state (and its speed) unchanged.
CDIM = 2


def C(k: int) -> int:
    return gtsam.symbol("c", k)


def to_si(s_graph: ArrayLike) -> np.ndarray:
    """(..., 9) SI state ``(p, l, l')`` from graph states S (..., 15)."""
    s_graph = np.asarray(s_graph, dtype=float)
    return s_graph[..., :9] * SI_PER_GRAPH


def from_si(x_si: ArrayLike, disturbance_m_s2: ArrayLike = 0.0, bias_rad_s: ArrayLike = 0.0) -> np.ndarray:
    """Graph states S (..., 15) from the SI state (..., 9), a disturbance and a gyro bias (..., 3)."""
    x_si = np.asarray(x_si, dtype=float)
    lead = x_si.shape[:-1] + (3,)
    w = np.broadcast_to(np.asarray(disturbance_m_s2, dtype=float), lead) / M_S2_PER_UNIT
    b = np.broadcast_to(np.asarray(bias_rad_s, dtype=float), lead) / RAD_S_PER_UNIT
    return np.concatenate([x_si / SI_PER_GRAPH, w, b], axis=-1)
