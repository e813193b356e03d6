"""Time series of sensor samples: the in-memory form of one log channel.

A :class:`Series` holds N samples with two clocks: ``sample_time_s`` (when the sensor sampled) and
``arrival_time_s`` (when the sample reached the bench computer; in a log this is MCAP ``log_time``).
``fields`` maps message field names to arrays whose first axis is N. Nested message objects use dotted
names (``"orientation.x"``); a list of numbers in a message is one ``(N, k)`` array.

Interpolation between samples is the cubic Hermite kernel :func:`hermite_basis` (the one copy: the
estimator attaches measurements between grid states with it, the twin samples its dense record with it).
It lives here, with the time series, rather than in models/pcc.py: it is a property of sampled signals,
not of the kinematics.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit


@njit(cache=True)
def hermite_basis(tau):
    """The cubic Hermite basis at ``tau`` in [0, 1] (scalar) and its derivatives in tau:
    ``(h00, h10, h01, h11, d00, d10, d01, d11)``.

    ``x(t_k + tau dt) = h00 x_k + h10 dt x'_k + h01 x_(k+1) + h11 dt x'_(k+1)`` and
    ``x'(t) = (d00 x_k + d01 x_(k+1)) / dt + d10 x'_k + d11 x'_(k+1)``: exact for cubics in t.
    """
    t2 = tau * tau
    t3 = t2 * tau
    return (2 * t3 - 3 * t2 + 1, t3 - 2 * t2 + tau, -2 * t3 + 3 * t2, t3 - t2,
            6 * t2 - 6 * tau, 3 * t2 - 4 * tau + 1, -6 * t2 + 6 * tau, 3 * t2 - 2 * tau)


@njit(cache=True)
def _hermite_all(pos, values, slopes, dt_s, out):
    n = values.shape[0]
    for m in range(pos.size):
        i = min(max(int(np.floor(pos[m])), 0), n - 2)
        h00, h10, h01, h11, _, _, _, _ = hermite_basis(pos[m] - i)
        for j in range(values.shape[1]):
            out[m, j] = h00 * values[i, j] + h10 * dt_s * slopes[i, j] + h01 * values[i + 1, j] \
                + h11 * dt_s * slopes[i + 1, j]


def hermite_interpolate(t_s, rate_hz: float, values, slopes) -> np.ndarray:
    """Cubic Hermite interpolation (:func:`hermite_basis`) at times ``t_s`` (M,) [s] of ``values`` (N, k)
    sampled at ``rate_hz`` from t = 0 with time derivatives ``slopes`` (N, k) [unit/s]; (M, k).

    Times outside the record extrapolate the first or last interval's cubic.
    """
    values = np.ascontiguousarray(values, dtype=float)
    slopes = np.ascontiguousarray(slopes, dtype=float)
    pos = np.ascontiguousarray(np.asarray(t_s, dtype=float).reshape(-1) * rate_hz)
    out = np.empty((pos.size, values.shape[1]))
    _hermite_all(pos, values, slopes, 1.0 / rate_hz, out)
    return out


@dataclass
class Series:
    sample_time_s: np.ndarray
    arrival_time_s: np.ndarray
    fields: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.sample_time_s = np.asarray(self.sample_time_s, dtype=float).reshape(-1)
        self.arrival_time_s = np.asarray(self.arrival_time_s, dtype=float).reshape(-1)
        n = self.sample_time_s.size
        if self.arrival_time_s.size != n:
            raise ValueError(f"arrival_time_s has {self.arrival_time_s.size} samples, sample_time_s {n}")
        for name, values in self.fields.items():
            values = np.asarray(values)
            if values.shape[:1] != (n,):
                raise ValueError(f"field {name!r} has shape {values.shape}, expected ({n}, ...)")
            self.fields[name] = values

    def __len__(self) -> int:
        return self.sample_time_s.size

    def select(self, mask_or_index) -> "Series":
        """The samples picked by a boolean mask or an index array, in that order."""
        return Series(self.sample_time_s[mask_or_index], self.arrival_time_s[mask_or_index],
                      {k: v[mask_or_index] for k, v in self.fields.items()})

    def vector(self, prefix: str) -> np.ndarray:
        """Fields ``prefix.x``, ``prefix.y``, ``prefix.z`` (and ``.w`` if present) stacked as (N, 3|4)."""
        axes = [a for a in ("x", "y", "z", "w") if f"{prefix}.{a}" in self.fields]
        if not axes:
            raise KeyError(prefix)
        return np.stack([self.fields[f"{prefix}.{a}"] for a in axes], axis=-1).astype(float)
