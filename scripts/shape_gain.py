"""Identify the two-piece shape's statics gain (``[estimator] shape_statics_gain``, issue 12) from a log with a camera.

The gravity statics (models/backbone.py, ``gravity_coordinates``) predict the bend-mode coordinates c from the PCC
configuration q, the body's line density, the tip mass and one bending stiffness (``[estimator] shape_*``); the
IMU hardly sees c (the two-piece tip frame stays within 0.05 deg of PCC's, scripts/shape_floor.py) and the chamber
lengths not at all, so only a camera can say how much of that sag the actuator has. This script runs the batch
smoother (PCC; its lengths do not depend on c) on the log, and fits the one scale on the statics' c that minimises
the mean squared marker error against the camera (Eq. 45-46 on the two-piece backbone) at the camera's sample
times. On the PCC twin it fits to ~0 (its actuator does not sag), on the Cosserat twin to ~1.

    python scripts/shape_gain.py LOG [--params P.toml]

It prints the ``[estimator]`` line to add to P.toml (run ``spa identify`` first and pass its output as ``--params``:
the stiffness, geometry and camera pose identified with PCC, then the gain on them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy import optimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from estimation.estimate import Estimate  # noqa: E402
from estimation.factors.graph import Measurements  # noqa: E402
from estimation.factors.shape import ShapeContext  # noqa: E402
from estimation.solvers.smoother import SmootherOptions, smooth  # noqa: E402
from models import backbone, pcc  # noqa: E402
from models import params as model_params  # noqa: E402
from spa.io import read_log  # noqa: E402


def fit_gain(est: Estimate, cam_t_s: np.ndarray, cam_p_m: np.ndarray, params) -> tuple[float, float, float]:
    """(gain, mean marker error [mm] at gain 0 (PCC), at the fitted gain) against the camera samples."""
    geo = params.geometry
    inside = (cam_t_s >= est.t_s[0]) & (cam_t_s <= est.t_s[-1])
    t, cam = cam_t_s[inside], cam_p_m[inside]
    l = np.column_stack([np.interp(t, est.t_s, est.length_m[:, i]) for i in range(3)])
    q = pcc.q_from_lengths(l, geo)
    load = ShapeContext.create(params, 1.0 / params.estimator.rate_hz).load
    c_star = backbone.gravity_coordinates(q, load, backbone.TWO_PIECE)[0]  # gain 1

    def errors(gain: float) -> np.ndarray:
        return np.linalg.norm(backbone.marker_pose(q, gain * c_star, backbone.TWO_PIECE, geo).point - cam, axis=1)

    best = optimize.minimize_scalar(lambda g: float(np.mean(errors(g) ** 2)), bounds=(0.0, 5.0), method="bounded",
                                    options={"xatol": 1e-3})
    return float(best.x), float(errors(0.0).mean() * 1e3), float(errors(best.x).mean() * 1e3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("log", type=Path)
    parser.add_argument("--params", type=Path, help="parameters TOML laid over the defaults (default: the log's)")
    args = parser.parse_args()
    log = read_log(args.log)
    params = model_params.load(args.params) if args.params else log.params()
    meas = Measurements.from_channels(log.channels, params)
    est, _ = smooth(meas, params, SmootherOptions(covariance=False))
    camera = log.channels["/camera/marker"]
    gain, pcc_mm, fitted_mm = fit_gain(est, camera.sample_time_s, camera.vector("position_m"), params)
    print(f"shape_statics_gain = {gain:.3f}  (marker vs camera, batch lengths: PCC {pcc_mm:.3f} mm, two-piece "
          f"statics at this gain {fitted_mm:.3f} mm)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
