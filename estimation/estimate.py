"""The estimate every method produces, its derived quantities, and its log channel.

An :class:`Estimate` is N states ``x = (p [Pa], l [m], l' [m/s])`` at times ``t_s`` with their 9x9
covariances (SI; NaN where a method has none). Derived on demand: the PCC configuration, ``phi``,
``theta``, ``l_a``, the tip and marker positions (Eq. 12, 45-46) and the marker covariance
(first-order propagation through Eq. 46).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models import backbone, pcc
from models.params import Params
from models.series import Series

#: The extra of an estimate on the two-piece shape (``--shape two-piece``): its coordinates c (N, 2) [rad] of
#: models/backbone.py's TWO_PIECE; written as the status fields ``shape_c_rad_0``, ``shape_c_rad_1``.
SHAPE_EXTRA = "shape_c_rad"


@dataclass
class Estimate:
    method: str
    t_s: np.ndarray  # (N,)
    x: np.ndarray  # (N, 9) SI
    cov: np.ndarray  # (N, 9, 9) SI, NaN if unknown
    extra: dict[str, np.ndarray] = field(default_factory=dict)  # (N, ...) status fields, numbers only

    def __len__(self) -> int:
        return self.t_s.size

    @property
    def length_m(self) -> np.ndarray:
        return self.x[:, 3:6]

    def q(self, params: Params) -> np.ndarray:
        return pcc.q_from_lengths(self.length_m, params.geometry)

    def shape_coordinates(self) -> np.ndarray | None:
        """The two-piece shape's c (N, 1, 2) [rad] (models.backbone.TWO_PIECE), None for a PCC estimate."""
        if SHAPE_EXTRA in self.extra:
            c = np.asarray(self.extra[SHAPE_EXTRA], dtype=float)
        elif f"{SHAPE_EXTRA}_0" in self.extra:  # read back from the status fields
            c = np.column_stack([self.extra[f"{SHAPE_EXTRA}_{i}"] for i in range(2)]).astype(float)
        else:
            return None
        return c.reshape(len(self), 1, 2)

    def marker_with_covariance(self, params: Params) -> tuple[np.ndarray, np.ndarray]:
        """cam_p_marker (N, 3) [m] and its covariance (N, 3, 3) [m^2] from the length covariance (Eq. 45-46 on
        PCC, or on the two-piece backbone with the estimate's c; c's own variance is not in it)."""
        geom = params.geometry
        c = self.shape_coordinates()
        if c is None:
            p, p_d_q = pcc.marker_position_with_jacobian(self.q(params), geom)
        else:
            pose = backbone.marker_pose(self.q(params), c, backbone.TWO_PIECE, geom)
            p, p_d_q = pose.point, pose.point_D_q
        j = p_d_q @ pcc.config_matrix(geom)
        cov_l = self.cov[:, 3:6, 3:6]
        return p, j @ cov_l @ np.swapaxes(j, -1, -2)

    def to_series(self, params: Params) -> Series:
        """The ``/estimate/<method>/state`` channel (sample time = arrival time = ``t_s``)."""
        q = self.q(params)
        phi, theta = pcc.phi_theta(q[:, 1:])
        c = self.shape_coordinates()
        tip = pcc.tip_pose(q)[1] if c is None else backbone.point_pose(q, c, backbone.TWO_PIECE).point
        marker, marker_cov = self.marker_with_covariance(params)
        fields = {
            "pressure_pa": self.x[:, :3],
            "length_m": self.x[:, 3:6],
            "length_rate_m_s": self.x[:, 6:9],
            "arc_length_m": q[:, 0],
            "phi_rad": phi,
            "theta_rad": theta,
            "covariance": self.cov.reshape(len(self), 81),
            "marker_covariance_m2": marker_cov.reshape(len(self), 9),
        }
        for name, arr in (("tip_position_m", tip), ("marker_position_m", marker)):
            for i, axis in enumerate("xyz"):
                fields[f"{name}.{axis}"] = arr[:, i]
        # The schema's status fields are single numbers: an (N, k) extra becomes ``<name>_0 .. <name>_k-1``.
        for name, values in self.extra.items():
            values = np.asarray(values, dtype=float).reshape(len(self), -1)
            if values.shape[1] == 1:
                fields[f"status.{name}"] = values[:, 0]
            else:
                fields.update({f"status.{name}_{i}": v for i, v in enumerate(values.T)})
        return Series(self.t_s, self.t_s, fields)

    @classmethod
    def from_series(cls, method: str, series: Series) -> Estimate:
        """Read back an ``/estimate/<method>/state`` channel."""
        f = series.fields
        x = np.hstack([f["pressure_pa"], f["length_m"], f["length_rate_m_s"]]).astype(float)
        cov = np.asarray(f["covariance"], dtype=float).reshape(-1, 9, 9)
        extra = {k.split(".", 1)[1]: v for k, v in f.items() if k.startswith("status.")}
        return cls(method, series.sample_time_s.copy(), x, cov, extra)


def topic(method: str) -> str:
    return f"/estimate/{method}/state"
