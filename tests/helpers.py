"""Shared by the tests: central differences, the rotation of Eq. 12 by scipy's expm, a failing smoother."""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm


def central_diff(fun, x, h):
    """Central differences of ``fun`` wrt every entry of the 1-D ``x``, step ``h`` (a scalar or one step per
    entry): the derivative wrt x[j] is the last axis' entry j, so (m, n) for fun -> (m,), (3, 3, n) for 3x3."""
    x = np.asarray(x, dtype=float)
    steps = np.broadcast_to(np.asarray(h, dtype=float), x.shape)
    cols = []
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = steps[j]
        cols.append((fun(x + e) - fun(x - e)) / (2 * steps[j]))
    return np.stack(cols, axis=-1)


def hat(w):
    """The skew-symmetric matrix of w: hat(w) @ v = w x v."""
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])


def pcc_rotation_oracle(kappa):
    """Eq. 12 as the exponential of the bending vector's rotation, rho = (-kappa_y, kappa_x, 0)."""
    return expm(hat([-kappa[1], kappa[0], 0.0]))


class FailingSmoother:
    """Stands in for GTSAM's smoother: its update raises as an indeterminant system does."""

    def __init__(self, real):
        self.real = real

    def update(self, *args):
        raise RuntimeError("Indeterminant linear system detected")

    def __getattr__(self, name):
        return getattr(self.real, name)
