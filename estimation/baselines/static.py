"""The paper's static inverse model as a baseline estimator (Eq. 32-43, models/reconstruction.py).

At every IMU sample, as the paper runs it (40 Hz), with the pressures of the same instant. It has no
memory, no covariance and no use for the gyro.
"""

from __future__ import annotations

import numpy as np

from estimation.estimate import Estimate
from estimation.factors.graph import MeasurementError, Measurements, values_of
from models import reconstruction
from models.params import Params


def static_inverse(meas: Measurements, params: Params, arc_length: str = "pressure") -> Estimate:
    """The paper's reconstruction at the IMU samples (times = IMU sample times)."""
    if not meas.has("imu"):
        raise MeasurementError("the static inverse model needs /imu/orientation samples; the log has none")
    imu = meas.series["imu"]
    ps = meas.series["pressure"]
    pv = values_of("pressure", ps)
    t = imu.sample_time_s
    p = np.column_stack([np.interp(t, ps.sample_time_s, pv[:, i]) for i in range(3)])
    rec = reconstruction.static_inverse(values_of("imu", imu), p, params, arc_length)
    x = np.hstack([p, rec.length_m, np.full((t.size, 3), np.nan)])
    name = "static" if arc_length == "pressure" else "static-eq47"
    return Estimate(name, t.copy(), x, np.full((t.size, 9, 9), np.nan))
