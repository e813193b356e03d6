"""Parameter identification from a recorded log (Sec. 4: the paper identifies with a camera and PSO).

What is identified here is the IMU's mounting (Eq. 48), the parameter that biases every IMU-based
method most (up to ±0.5° per axis after a good identification, design 4.1): the batch smoother
estimates a mounting correction ``MOUNT`` together with the states, from the IMU's tilt, the gyro and
the pressure-driven dynamics (no camera needed). The result is a new parameter tree whose
``geometry.imu_mounting_rpy_deg`` includes the correction, for the online estimator and the baselines.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike

from estimation.factors.graph import MeasurementError, Measurements
from estimation.solvers.smoother import SmootherOptions, smooth
from models import orientation
from models.params import Params


@dataclasses.dataclass(frozen=True)
class Identification:
    params: Params  # the input parameters with the identified mounting
    mounting_correction_deg: np.ndarray  # (3,) rotation vector of the correction, IMU frame
    mounting_rpy_deg: np.ndarray  # (3,) the new imu_mounting_rpy_deg


def with_mounting_correction(params: Params, correction_rad: ArrayLike) -> Params:
    """``IMU_R_1 = Exp(correction) IMU_R_1,nominal`` (Eq. 48) written back as RPY angles."""
    r = orientation.small_rotation(np.asarray(correction_rad, dtype=float)) @ orientation.imu_R_tip(params.geometry)
    rpy = np.degrees(orientation.rpy_from_matrix(r))
    rpy_deg = (float(rpy[0]), float(rpy[1]), float(rpy[2]))
    geometry = dataclasses.replace(params.geometry, imu_mounting_rpy_deg=rpy_deg)
    return params.replace(geometry=geometry)


def identify_mounting(meas: Measurements, params: Params, progress=None) -> Identification:
    """The IMU mounting from a log with IMU orientation and gyro samples (and pressures)."""
    for kind, topic in (("imu", "/imu/orientation"), ("gyro", "/imu/gyro")):
        if not meas.has(kind):
            raise MeasurementError(f"identifying the IMU mounting needs {topic} samples; the log has none")
    est, _ = smooth(meas, params, SmootherOptions(chunk_s=1e9, covariance=False), progress)
    correction = est.extra["imu_mounting_rad"][-1]
    new = with_mounting_correction(params, correction)
    return Identification(new, np.degrees(correction), np.asarray(new.geometry.imu_mounting_rpy_deg))
