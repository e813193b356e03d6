"""The coupling of the three chambers through the shared silicone body (design 4.1), the one copy.

The chambers share one body, which resists bending: the potential ``U_c = k_c/2 sum_{i<j} (l_i - l_j)^2``
[J] with ``k_c`` = ``[twin] coupling_n_m`` [N/m] and ``l`` (3,) the chamber lengths [m]. Its force on
chamber i is ``F_c,i = -dU_c/dl_i = k_c sum_j (l_j - l_i) = k_c (l_1 + l_2 + l_3 - 3 l_i)`` [N]
(:func:`coupling_force_kernel`), and its Hessian in any coordinates ``q`` with ``l = A q`` (A (3, n);
``A = I`` for the lengths, ``A`` of Eq. 13 for ``q = (l_a, kappa_x, kappa_y)``) is
``sum_{i<j} k_c (a_i - a_j)(a_i - a_j)'`` (:func:`coupling_hessian`; ``-dF_c/dl`` for ``A = I``).

The paper has no such term (it calls it one of the "unknown disturbances", Sec. 1); the twin's truth adds it
(models/twin/bench.py on the lengths, models/twin/cosserat.py in the rod's rest shape) and the
identification's statics fit (estimation/identify/statics.py) fits ``k_c`` as a nuisance. It lives in
``models/``, not ``models/twin/``, because the identification uses it and the estimation never imports
the twin.
"""

from __future__ import annotations

import numpy as np
from numba import njit

PAIRS = ((0, 1), (0, 2), (1, 2))  # the chamber pairs i < j of U_c


@njit(cache=True)
def coupling_force_kernel(l_m, coupling_n_m, out):
    """``out[i] = F_c,i = k_c (l_1 + l_2 + l_3 - 3 l_i)`` [N] for lengths ``l_m`` (3,) [m], ``k_c`` [N/m]."""
    l_sum = l_m[0] + l_m[1] + l_m[2]
    for i in range(3):
        out[i] = coupling_n_m * (l_sum - 3.0 * l_m[i])


@njit(cache=True)
def coupling_forces(l_m, coupling_n_m):
    """:func:`coupling_force_kernel` on every row of ``l_m`` (H, 3) [m]: the forces (H, 3) [N]."""
    out = np.empty_like(l_m)
    for h in range(l_m.shape[0]):
        coupling_force_kernel(l_m[h], coupling_n_m, out[h])
    return out


def coupling_hessian(length_map, coupling_n_m: float) -> np.ndarray:
    """The Hessian (n, n) of ``U_c`` in ``q`` where ``l = A q``, ``A`` = ``length_map`` (3, n): ``sum_{i<j}
    k_c (a_i - a_j)(a_i - a_j)'`` [N/m in q units]. With ``A = I`` it is ``-dF_c/dl = k_c (3 I - 1 1')``."""
    a = np.asarray(length_map, dtype=float)
    out = np.zeros((a.shape[1], a.shape[1]))
    for i, j in PAIRS:
        row = a[i] - a[j]
        out += coupling_n_m * np.outer(row, row)
    return out
