"""Where the fixed-lag window buys accuracy: the marker error at "now" and at lags behind it, against the
EKF (offline, samples at their sample time; and stepped online on arrival) and the batch smoother, on
the twin's truth marker (/truth/state marker_position_m, noise-free) and on the camera.

Usage: .venv/bin/python scripts/fixed_lag_at_lag.py [--scenario validation-sine|circle-T5] [--duration 60] [--seed 1]
(circle-T5 is closed-loop: run with truth feedback, its log then estimated like any other)."""

from __future__ import annotations

import argparse
import dataclasses
import warnings

import numpy as np

from estimation.baselines.ekf import EkfEstimator, ekf
from estimation.estimate import Estimate
from estimation.evaluation import metrics
from estimation.factors import keys
from estimation.factors.graph import TOPICS, Measurements, values_of
from estimation.online import fixed_lag
from estimation.solvers.smoother import smooth
from models import chamber, params
from models.twin import bench

LAGS = (0, 1, 3, 5, 10, 20, 50, 90)  # grid steps behind the newest state


def run_of(scenario: str, p, seed: int, duration_s: float) -> bench.BenchRun:
    if scenario.startswith("circle"):
        from controllers import loop

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            return loop.run_loop(scenario, p, seed, "truth", duration_s=duration_s).plant.run()
    return bench.simulate(scenario, p, seed, duration_s=duration_s)


def fixed_lag_lagged(channels: dict, p) -> dict[int, Estimate]:
    """The fixed-lag replay's state at each lag behind the newest, read every tick."""
    rows: dict[int, list] = {d: [] for d in LAGS}
    for est, _, _ in fixed_lag.ticks(channels, p):
        for d in LAGS:
            k = est.k - d
            if k >= max(0, est.gate.oldest_k):
                s_g = est.smoother.calculateEstimateVector(keys.S(k))
                rows[d].append((float(est.grid.time(k)), keys.to_si(s_g)))
    nan = np.full((9, 9), np.nan)
    return {d: Estimate(f"fixed-lag -{d}", np.array([r[0] for r in rs]), np.array([r[1] for r in rs]),
                        np.repeat(nan[None], len(rs), axis=0)) for d, rs in rows.items()}


def ekf_on_arrival(channels: dict, p) -> Estimate:
    """The EKF stepped online as the control loop runs it: each sample pushed when it arrives."""
    meas = Measurements.from_channels(channels, p)
    stream = sorted((t_a, t_s, kind, v) for kind in ("pressure", "imu", "gyro", "valve") if meas.has(kind)
                    for s in [meas.series[kind]]
                    for t_a, t_s, v in zip(s.arrival_time_s, s.sample_time_s, values_of(kind, s), strict=True))
    t0 = float(meas.series["pressure"].arrival_time_s[0])
    p0 = values_of("pressure", meas.series["pressure"])[0]
    est = EkfEstimator(p, t0, np.concatenate([p0, chamber.static_length(p0, p), np.zeros(3)]))
    i, rows = 0, []
    for j in range(est.grid.interval(stream[-1][0]) + 1):
        t_now = float(est.grid.time(j))
        while i < len(stream) and stream[i][0] <= t_now:
            est.push(stream[i][2], stream[i][1], stream[i][3])
            i += 1
        e = est.estimate(t_now)
        rows.append((e.t_s, e.x, e.cov))
    return Estimate("ekf online", np.array([r[0] for r in rows]), np.array([r[1] for r in rows]),
                    np.array([r[2] for r in rows]))


def errors_mm(est: Estimate, truth, camera, p, t_from_s: float) -> tuple[float, float]:
    """Mean marker error [mm] against the truth marker and against the camera, from ``t_from_s`` on."""
    t, m = metrics.marker_track(est, p)
    keep = t >= t_from_s
    t, m = t[keep], m[keep]
    tm = truth.vector("marker_position_m")
    true_m = np.column_stack([np.interp(t, truth.sample_time_s, tm[:, i]) for i in range(3)])
    vs_truth = float(np.mean(np.linalg.norm(m - true_m, axis=1))) * 1e3
    t_cam, p_cam = metrics.camera_samples(camera)
    ok = (t_cam >= t[0]) & (t_cam <= t[-1])
    est_cam = np.column_stack([np.interp(t_cam[ok], t, m[:, i]) for i in range(3)])
    return vs_truth, float(np.mean(np.linalg.norm(est_cam - p_cam[ok], axis=1))) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="validation-sine")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--wildfire", type=float, help="the fixed-lag's back-substitution threshold "
                    f"(default {fixed_lag.WILDFIRE_THRESHOLD}; 0: every state's estimate brought up to date)")
    ap.add_argument("--only-fixed-lag", action="store_true")
    ap.add_argument("--mount", choices=("nominal", "truth"), default="nominal",
                    help="the IMU mounting the fixed-lag and the EKF take as calibrated: the nominal one (as "
                         "spa smooth) or the twin's true one (a perfect spa identify); the batch estimates it")
    args = ap.parse_args()
    if args.wildfire is not None:
        fixed_lag.WILDFIRE_THRESHOLD = args.wildfire
    p = params.default()
    run = run_of(args.scenario, p, args.seed, args.duration)
    channels = run.channels
    p_cal = p if args.mount == "nominal" else p.replace(geometry=dataclasses.replace(
        p.geometry, imu_mounting_rpy_deg=run.truth_params.geometry.imu_mounting_rpy_deg))
    truth, camera = channels["/truth/state"], channels[TOPICS["camera"]]
    meas = Measurements.from_channels(channels, p)
    t_from = float(meas.series["pressure"].sample_time_s[0]) + 2.0
    estimates = {} if args.only_fixed_lag else {
        "batch": smooth(meas, p)[0], "ekf (offline, at sample time)": ekf(meas, p_cal),
        "ekf online (on arrival)": ekf_on_arrival(channels, p_cal)}
    lagged = fixed_lag_lagged(channels, p_cal)
    estimates |= {f"fixed-lag now-{d * 5} ms": e for d, e in lagged.items()}
    print(f"{args.scenario}, {args.duration:g} s, seed {args.seed}, fixed-lag wildfire threshold "
          f"{fixed_lag.WILDFIRE_THRESHOLD:g}, {args.mount} IMU mounting: mean marker error [mm] from 2 s on")
    print(f"{'estimate':34s} {'truth':>7s} {'camera':>7s}")
    for name, est in estimates.items():
        vs_truth, vs_cam = errors_mm(est, truth, camera, p, t_from)
        print(f"{name:34s} {vs_truth:7.3f} {vs_cam:7.3f}")


if __name__ == "__main__":
    main()
