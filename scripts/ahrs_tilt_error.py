"""Measure the twin's fused-orientation tilt error: its standard deviation and correlation time, to decide
whether the estimators need more than the white ``[sensors.imu] orientation_noise_deg`` (0.4 deg).

The AHRS's error as a tilt ``e`` (2,) [rad] of the measured up direction in the IMU frame,
``up_meas = Exp((e_x, e_y, 0)) up_true``. Per scenario and seed this script runs the twin (open-loop
scenarios) twice with the same seed: once with the on-chip fusion (``fusion = "mahony"``, the default) and
once with ``fusion = "none"`` and ``orientation_noise_deg = 0`` (the orientation channel is then the true
IMU orientation at the same sample times; the seeded streams of the other channels are the same).
``e = (up_true x up_meas)_xy`` per 40 Hz sample. It prints, per axis: the std [deg], the mean [deg], and
the correlation time [s] as the lag where the autocorrelation first falls below 1/e, and as the
integral of the autocorrelation up to its first zero (equal for a first-order Gauss-Markov process).

On the bench (no truth): the camera's marker gives the tip pose through Eq. 45 (two or three markers on
the tip give its orientation; one marker and the PCC model give the tilt through Eq. 12). Record the
AHRS quaternion beside it during a validation-sine run, take ``e`` against that reference the same way,
and read std and correlation time off its autocorrelation (the camera's own tilt noise, ~0.1 deg for
markers 30 mm apart at 0.2 mm, adds to the std in quadrature and only at lag 0).

    PYTHONPATH=. python scripts/ahrs_tilt_error.py --duration 60 --seeds 1 2 3 --scenarios validation-sine

Measured (validation-sine, 60 s, seeds 1-3, default parameters, 2026-12): std 0.097-0.117 deg per axis,
mean -0.152 to +0.132 deg (constant over a run: the accelerometer's bias, ``accel_bias_mg``), correlation
time 0.60-0.65 s (1/e) and 0.47-0.52 s (integral), white part 0.026-0.028 deg. The closed-loop scenarios
(pcc-steps, length-steps, the circles) are refused by ``simulate``; their tilt error is not measured here.
On fast-sweep (40 s, seed 1) the chirp's shaking drives it to 1.0 / 1.6 deg std (means -0.8 / +1.2 deg),
correlated over 6-9 s: there the fused orientation is biased for seconds.
The correlated part is a quarter of the white 0.4 deg the estimators assume: a first-order Gauss-Markov
tilt state with these figures (0.1 deg, 0.6 s) in every estimator was built and measured in session 5
and not kept (docs/design-notes.md, "The AHRS's tilt error"): batch NEES(l) 7.95 -> 6.50, still out of
its band; the fixed-lag and the EKF 3-4 % worse with the nominal mounting, 0.2-1 % better with an
identified one; the state 15 -> 17 numbers. What is left of the NEES is a constant bend
(scripts/nees_split.py), which no 0.6 s process absorbs.
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from models import orientation
from models import params as params_module
from models.twin.bench import simulate

TOPIC = "/imu/orientation"


def ups(run) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (N,) and measured up directions (N, 3), IMU frame, of a run's orientation channel."""
    s = run.channels[TOPIC]
    q = np.column_stack([s.fields[f"orientation.{a}"] for a in "xyzw"])
    return s.sample_time_s, orientation.up_from_quaternion(q)


def correlation_time(x: np.ndarray, dt_s: float) -> tuple[float, float, float]:
    """(lag where the autocorrelation of x (N,) first falls below 1/e, its integral to the first zero) [s],
    and the white fraction of the variance: 1 - the autocorrelation of lags 1-4 extrapolated to lag 0
    (a log-linear fit; a white component shows only at lag 0)."""
    x = x - x.mean()
    n = x.size
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    acf /= acf[0]
    below = np.flatnonzero(acf < np.exp(-1.0))
    zero = np.flatnonzero(acf <= 0.0)
    end = int(zero[0]) if zero.size else n
    slope, intercept = np.polyfit(np.arange(1, 5), np.log(acf[1:5]), 1)
    return (float(below[0] * dt_s) if below.size else float("nan"), float(np.trapezoid(acf[:end]) * dt_s),
            float(1.0 - np.exp(intercept)))


def tilt_error(scenario: str, seed: int, duration_s: float, params) -> tuple[np.ndarray, float]:
    """The AHRS tilt error e (N, 2) [rad] and the orientation sample period [s] of one run."""
    fused = simulate(scenario, params, seed, duration_s)
    imu_true = dataclasses.replace(params.sensors.imu, fusion="none", orientation_noise_deg=0.0)
    truth = simulate(scenario, params.replace(sensors=dataclasses.replace(params.sensors, imu=imu_true)), seed,
                     duration_s)
    t_f, up_f = ups(fused)
    t_t, up_t = ups(truth)
    if t_f.shape != t_t.shape or not np.allclose(t_f, t_t):
        raise SystemExit("the two runs' orientation sample times differ: the comparison needs the same clock")
    e = np.cross(up_t, up_f)[:, :2]
    return e, float(np.median(np.diff(t_f)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["validation-sine", "fast-sweep"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[1])
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    params = params_module.load()
    print("scenario          seed  axis  std[deg]  mean[deg]  tau_1/e[s]  tau_int[s]  white_std[deg]")
    for scenario in args.scenarios:
        for seed in args.seeds:
            e, dt = tilt_error(scenario, seed, args.duration, params)
            for axis in range(2):
                t_e, t_int, white = correlation_time(e[:, axis], dt)
                std = e[:, axis].std()
                print(f"{scenario:16s}  {seed:4d}  {'xy'[axis]:>4s}  {np.degrees(std):8.3f}  "
                      f"{np.degrees(e[:, axis].mean()):9.3f}  {t_e:10.2f}  {t_int:10.2f}  "
                      f"{np.degrees(std * np.sqrt(max(white, 0.0))):14.3f}")


if __name__ == "__main__":
    main()
