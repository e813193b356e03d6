"""The paper's static inverse measurement model (Sec. 3.1, Eq. 32-43; Eq. 47-49 for the IMU).

From one IMU orientation and the chamber pressures at the same instant, with no memory:

1. ``world_R_tip = world_R_imu IMU_R_1`` (Eq. 49, the IMU's mounting of Eq. 48);
2. the tilt angles ``gamma_x, gamma_y`` of that rotation (Eq. 29-30; its yaw is not trusted);
3. ``phi_m, theta_m`` from the tilt (Eq. 35-39);
4. the arc length ``l_a``, which the orientation cannot give: either from the pressures through the
   inverse stiffness curve (Eq. 40-42: static chamber lengths, then Eq. 24-27) or from the neutral-axis
   model ``l_a = l0 + d_n theta`` (Eq. 47);
5. ``theta = theta_m l_a / l_m`` (Eq. 43; the IMU sits at the tip, ``l_m = l_a``, so ``theta = theta_m``),
   and the chamber lengths from Eq. 13.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from models import chamber, orientation, pcc
from models.params import Params

ARC_LENGTH_MODELS = ("pressure", "neutral-axis")


@dataclass(frozen=True)
class StaticEstimate:
    """Reconstructed configuration of N samples (arrays with leading shape (N,))."""

    length_m: np.ndarray  # (N, 3) chamber lengths
    q: np.ndarray  # (N, 3) (l_a [m], kappa_x, kappa_y [rad])
    phi_rad: np.ndarray  # (N,) in [0, 2 pi)
    theta_rad: np.ndarray  # (N,)


def static_inverse(quat_xyzw: ArrayLike, pressure_pa: ArrayLike, params: Params,
                   arc_length: str = "pressure") -> StaticEstimate:
    """Eq. 32-43: chamber lengths from IMU orientations (N, 4) (x, y, z, w) and pressures (N, 3) [Pa abs].

    ``arc_length`` picks step 4 of the module docstring: ``"pressure"`` (Eq. 40-42 and 27) or
    ``"neutral-axis"`` (Eq. 47).
    """
    if arc_length not in ARC_LENGTH_MODELS:
        raise ValueError(f"arc_length must be one of {ARC_LENGTH_MODELS}, got {arc_length!r}")
    geom = params.geometry
    # Eq. 49, the mounting as the fused orientation sees it (a known accelerometer bias tilts it)
    world_r_tip = orientation.matrix_from_quat(quat_xyzw) @ orientation.fused_imu_R_tip(geom, params.sensors.imu)
    gamma_x, gamma_y, _ = orientation.rpy_from_matrix(world_r_tip)  # Eq. 29-30
    phi, theta_m = orientation.phi_theta_from_rpy(gamma_x, gamma_y)  # Eq. 35-39
    if arc_length == "pressure":
        l_static = chamber.static_length(np.asarray(pressure_pa, dtype=float), params)  # Eq. 40-42
        l_a = pcc.q_from_lengths(l_static, geom)[..., 0]  # Eq. 24-27
    else:
        l_a = pcc.neutral_axis_arc_length(theta_m, geom)  # Eq. 47
    theta = theta_m  # Eq. 43 with l_m = l_a
    q = np.concatenate([l_a[..., None], pcc.kappa_from_phi_theta(phi, theta)], axis=-1)
    return StaticEstimate(pcc.lengths_from_q(q, geom), q, phi, theta)  # Eq. 13
