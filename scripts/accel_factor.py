"""Does the accelerometer's gravity direction help the batch smoother? (issue 14 item 7; measured: no.)

The experiment: ``/imu/accel``'s ``up = f / |f|`` as a second tilt measurement, the factor of
estimation/factors/custom.py ``tilt_factor`` (Eq. 12, 48-49, with the estimated mounting) with its own
sigma, beside the AHRS orientation. Gravity only: the specific force ``f = imu_R_tip base_R_tip^T
(a + g0 e_z)`` (models/imu.py) is taken at ``a = 0`` and the tip's acceleration is left to the sigma.
Samples with ``| |f| - g0 | > 0.2 g0`` are dropped. The library has no such factor: this script adds
the factors to the batch problem (a :class:`BatchGraph` whose ``gtsam_factors`` carries them) and
solves it chunk by chunk as ``smooth`` does. It prints, per sigma, spa evaluate's mean marker error
vs the camera and vs the truth [mm] and the mean length NEES, and the tilt the tip's own acceleration
gives ``f`` on the truth (the error the gravity-only model leaves).

    python -m spa simulate validation-sine --duration 60 --seed 1 -o /tmp/accel/v60.mcap
    PYTHONPATH=. python scripts/accel_factor.py /tmp/accel/v60.mcap --sigma-deg 0.5 1 2 4 8

Measured (that log, batch, mean marker error vs camera / vs truth [mm], mean length NEES): off 0.590 /
0.505 / 7.94; sigma 0.5 deg 0.645 / 0.561 / 14.7; 1 deg 0.614 / 0.527 / 10.6; 2 deg 0.597 / 0.512 / 8.7;
8 deg 0.590 / 0.506 / 8.0. Worse at every sigma: the tip's acceleration tilts ``f`` by 1.44 deg rms
(5.0 max), slow and correlated with the motion, the same error the AHRS (fed by this accelerometer)
carries low-passed. With ``--oracle-dynamics`` (the truth's dynamic part taken off, the bound of a
factor with the full model): 0.579 / 0.497 / 11.6 at 0.5 deg, 0.585 / 0.501 / 8.1 at 2 deg: at most
0.011 mm, with a worse NEES.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from estimation.estimate import Estimate
from estimation.evaluation import metrics
from estimation.factors import custom as fac
from estimation.factors.graph import TOPICS, Measurements
from estimation.solvers.smoother import BatchGraph, SmootherOptions, chunk_bounds
from models import imu, orientation, pcc
from models.params import STANDARD_GRAVITY_M_S2
from spa.io.reader import read_log

ACCEL_TOPIC = "/imu/accel"
NORM_GATE = 0.2  # a specific force further than this fraction from g0 carries no tilt


def accel_ups(channels, dynamic=None) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (M,) and unit ``f / |f|`` (M, 3), IMU frame, of the gated accelerometer samples; with
    ``dynamic`` (times (T,), (T, 3) [m/s^2]), that part of ``f`` (interpolated) taken off first."""
    s = channels[ACCEL_TOPIC]
    f = np.column_stack([s.fields[f"linear_acceleration_m_s2.{a}"] for a in "xyz"])
    if dynamic is not None:
        f = f - np.column_stack([np.interp(s.sample_time_s, dynamic[0], dynamic[1][:, i]) for i in range(3)])
    norm = np.linalg.norm(f, axis=1)
    g0 = STANDARD_GRAVITY_M_S2
    ok = np.isfinite(norm) & np.isfinite(s.sample_time_s) & (np.abs(norm - g0) <= NORM_GATE * g0)
    return s.sample_time_s[ok], f[ok] / norm[ok, None]


class AccelBatchGraph(BatchGraph):
    """The batch problem plus one accelerometer tilt factor per sample (sigma ``sigma_rad`` per axis)."""

    def __init__(self, meas, params, options, t_s, ups, sigma_rad: float):
        super().__init__(meas, params, options)
        b = self.builder
        ctx = dataclasses.replace(b.ctx, noise=dataclasses.replace(b.ctx.noise, tilt=sigma_rad))
        k, tau = b.grid.locate(t_s)
        keep = np.flatnonzero((k >= 0) & (k < self.n - 1))
        keep = keep[np.argsort(k[keep], kind="stable")]  # by interval, for gtsam_factors' search
        self.accel_k = k[keep]
        self.accel = [fac.tilt_factor(ctx, int(ki), float(ti), u, b.huber_k, b.estimate_mount)
                      for ki, ti, u in zip(k[keep], tau[keep], ups[keep], strict=True)]

    def gtsam_factors(self, lo: int, hi: int) -> list:
        a, b = np.searchsorted(self.accel_k, lo), np.searchsorted(self.accel_k, hi - 1)
        return super().gtsam_factors(lo, hi) + self.accel[a:b]


def solve(batch: BatchGraph, options: SmootherOptions) -> Estimate:
    """Every chunk of the batch problem, as estimation.solvers.smoother.smooth does (one at a time)."""
    n = batch.n
    est = Estimate("batch", batch.times, np.empty((n, 9)), np.empty((n, 9, 9)),
                   {name: np.empty((n, 3)) for name in ("gyro_bias_rad_s", "disturbance_m_s2", "imu_mounting_rad")})
    for chunk in chunk_bounds(n, batch.builder.grid.dt_s, options):
        part = batch.kept(chunk, batch.solve(chunk[0], chunk[1]))
        kept = slice(chunk[2], chunk[3])
        est.x[kept], est.cov[kept] = part.x, part.cov
        for name, values in part.extra.items():
            est.extra[name][kept] = values
    return est


def truth_dynamics(truth, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The truth's times (T,), the part of its specific force due to the tip's acceleration (T, 3)
    [m/s^2] and the angle [deg] it tilts the specific force by."""
    t = truth.sample_time_s
    c = pcc.config_matrix(p.geometry)
    q, qd = truth.fields["length_m"] @ c.T, truth.fields["length_rate_m_s"] @ c.T
    r = orientation.imu_R_tip(p.geometry)
    f0 = imu.specific_force(q, np.zeros_like(q), np.zeros_like(q), r)
    f1 = imu.specific_force(q, qd, np.gradient(qd, t, axis=0), r)
    cos = np.sum(f0 * f1, axis=1) / np.linalg.norm(f0, axis=1) / np.linalg.norm(f1, axis=1)
    return t, f1 - f0, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log")
    ap.add_argument("--sigma-deg", type=float, nargs="+", default=[1.0], help="accelerometer tilt sigmas [deg/axis]")
    ap.add_argument("--oracle-dynamics", action="store_true",
                    help="take the truth's tip-acceleration part off f first: the bound on what a factor with "
                         "the full model (l'' from the states) could gain")
    args = ap.parse_args()
    data = read_log(args.log)
    p = data.params()
    meas = Measurements.from_channels(data.channels, p)
    truth, camera = data.channels.get("/truth/state"), data.channels.get(TOPICS["camera"])
    if args.oracle_dynamics and truth is None:
        ap.error("--oracle-dynamics needs a log with /truth/state")
    dynamic = None
    if truth is not None:
        t_truth, f_dyn, d = truth_dynamics(truth, p)
        dynamic = (t_truth, f_dyn) if args.oracle_dynamics else None
        print(f"tilt of f by the tip's acceleration (truth): rms {np.sqrt(np.mean(d ** 2)):.2f}, "
              f"p95 {np.percentile(d, 95):.2f}, max {d.max():.2f} deg")
    t_s, ups = accel_ups(data.channels, dynamic)
    print(f"{len(t_s)} accel samples kept{', the truth dynamics taken off' if dynamic is not None else ''}")
    options = SmootherOptions()
    print(f"{'accel sigma [deg]':>18s} {'vs camera':>10s} {'vs truth':>9s} {'NEES length':>12s}")
    for sigma in [None, *args.sigma_deg]:
        batch = (BatchGraph(meas, p, options) if sigma is None
                 else AccelBatchGraph(meas, p, options, t_s, ups, float(np.radians(sigma))))
        m = metrics.evaluate(camera, truth, [solve(batch, options)], p)["methods"]["batch"]
        vs_truth = m["marker_error_vs_truth_mm"]["mean"] if truth is not None else float("nan")
        nees = m["nees"]["length"]["mean"] if truth is not None else float("nan")
        print(f"{'off' if sigma is None else f'{sigma:g}':>18s} {m['marker_error_mm']['mean']:10.3f} "
              f"{vs_truth:9.3f} {nees:12.2f}")


if __name__ == "__main__":
    main()
