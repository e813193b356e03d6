"""Where the batch smoother's length NEES comes from: its common part (the mean chamber length, which the
IMU does not see) and its bending part (the two curvatures, which the tilt pins), and how much of the
bending error is a constant over the run.

The length error and covariance of each grid state are mapped through Eq. 13 (``q = C l``, models/pcc.py
``config_matrix``) to ``(l_mean, kappa_x, kappa_y)``; the NEES of the first (1 dof) and of the last two
(2 dof) are printed with the error's rms, mean and the estimate's standard deviation. A bending NEES far
above 2 whose error is mostly its mean is a constant tilt that the mounting estimate has not absorbed.

    python -m spa simulate validation-sine --duration 60 --seed 1 -o /tmp/v60.mcap
    PYTHONPATH=. python scripts/nees_split.py /tmp/v60.mcap [--orientation-noise-deg 0.4 2.0]

Measured (that log, default parameters, 2026-12): NEES(l) 8.05 = common 0.56 + bending 7.48; bending
error rms 4.4 / 4.1 mrad, of which the mean is -3.8 / -3.6 mrad, the rest 1.1 / 1.9 mrad (std about a fit
on the true bending) against an estimated sd of 2.5 mrad. With the parameters of ``spa identify`` on the
whole identification scenario (seed 1), whose mounting prior is the identified std, the batch's NEES(l)
is 2.54, in its band (README, "Accuracy").
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from estimation.factors.graph import Measurements
from estimation.solvers.smoother import smooth
from models import params as params_module
from models import pcc
from spa.io.reader import read_log

EDGE_STATES = 200  # states left out at each end (the start prior and the last samples)


def split(log, p) -> str:
    """One line: the NEES split of the batch estimate of ``log`` with parameters ``p``."""
    truth = log.channels["/truth/state"]
    lengths = np.asarray(truth.fields["length_m"], float).reshape(len(truth), 3)
    est, _ = smooth(Measurements.from_channels(log.channels, p), p)
    true_l = np.column_stack([np.interp(est.t_s, truth.sample_time_s, lengths[:, i]) for i in range(3)])
    ok = slice(EDGE_STATES, -EDGE_STATES)
    err, cov = (est.x[:, 3:6] - true_l)[ok], est.cov[ok, 3:6, 3:6]
    c = pcc.config_matrix(p.geometry)
    eq, cq = err @ c.T, c @ cov @ c.T
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(cov), err).mean()
    common = (eq[:, 0] ** 2 / cq[:, 0, 0]).mean()
    bend = np.einsum("ni,nij,nj->n", eq[:, 1:], np.linalg.inv(cq[:, 1:, 1:]), eq[:, 1:]).mean()
    kt = (true_l[ok] @ c.T)[:, 1:]
    rest = [np.std(eq[:, 1 + a] - np.polyval(np.polyfit(kt[:, a], eq[:, 1 + a], 1), kt[:, a])) for a in range(2)]
    mrad = lambda v: " / ".join(f"{1e3 * x:.1f}" for x in v)  # noqa: E731
    return (f"NEES(l) {nees:.2f} = common {common:.2f} (1 dof) + bending {bend:.2f} (2 dof); bending error rms "
            f"{mrad(np.sqrt((eq[:, 1:] ** 2).mean(0)))} mrad, mean {mrad(eq[:, 1:].mean(0))}, rest {mrad(rest)}, "
            f"estimated sd {mrad(np.sqrt(cq[:, [1, 2], [1, 2]].mean(0)))}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("log")
    ap.add_argument("--orientation-noise-deg", nargs="+", type=float, default=[])
    args = ap.parse_args()
    log = read_log(args.log)
    p = params_module.load()
    print(f"[sensors.imu] orientation_noise_deg {p.sensors.imu.orientation_noise_deg}: {split(log, p)}")
    for sigma in args.orientation_noise_deg:
        imu = dataclasses.replace(p.sensors.imu, orientation_noise_deg=sigma)
        p_sigma = p.replace(sensors=dataclasses.replace(p.sensors, imu=imu))
        print(f"orientation_noise_deg {sigma}: {split(log, p_sigma)}")


if __name__ == "__main__":
    main()
