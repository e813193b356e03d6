"""The shape floor: how close each backbone model gets to the truth marker with the TRUE chamber lengths (issue 12,
first step; models/backbone.py).

For each log (Cosserat twin: validation-sine 60 s and a fast run; PCC twin: validation-sine 60 s, the check that a
candidate reduces to PCC there), every /truth/state sample gives q = A^-1 l (Eq. 24-27, truth geometry) from the
true chamber lengths, and the marker (Eq. 45-46 through the truth camera pose) of:

- ``pcc``: the PCC arc of q (the floor the issue measures; scripts/cosserat_vs_pcc.py);
- ``statics affine|quadratic``: the 8-piece backbone with the gravity statics' shape coordinates
  (:func:`models.backbone.gravity_coordinates`): line density and tip mass of the truth's ``[twin]`` rod and end
  plate, ``B = l0 H_kk`` the bending stiffness the Cosserat twin gives the rod at the TRUE pressures (its Hessian
  of Eq. 16-17 in q, models/twin/cosserat.py); ``B fixed`` uses one B for the run (the median of B(p)), the way an
  estimator with identified parameters would;
- ``fit ...``: the shape coordinates fitted per sample (Levenberg-Marquardt) to the truth tip point and marker
  (6 residuals, both in m: the tip pose as a camera plus an IMU would see it), the lower bound a state could reach
  with that shape: 2 pieces (2 extra coordinates), 3 pieces (4), 8-piece affine (2), quadratic (4);
  ``fit 2-piece (marker)`` fits to the marker alone.

Prints a table of mean / max marker error [mm] against the noise-free truth marker, the statics' mean |c|, and
the cost of one kernel evaluation (marker, tip frame and Jacobians) inside numba.
Measured (seed 1; seed 2 within 0.02 mm of every mean), mean / max mm from t = 2 s:

    shape model                    validation-sine cosserat   fast-sine cosserat   validation-sine pcc
    pcc                            1.658 / 3.412              5.680 / 12.31        0 / 0
    statics affine, B(p)           0.395 / 0.726              4.302 / 10.94        1.241 / 2.573
    statics affine, B fixed        0.410 / 0.833              4.306 / 11.00        1.315 / 2.470
    statics quadratic, B(p)        0.395 / 0.725              4.302 / 10.94        1.241 / 2.573
    statics 2-piece, gain fitted   0.404 / 0.820 (x1.37)      4.200 / 9.55 (x3.0)  0 / 0 (x0.00)
    fit 2-piece (2 coordinates)    0.022 / 0.078              0.051 / 0.107        0 / 0
    fit 2-piece, marker only       0.022 / 0.077              0.026 / 0.048        0 / 0
    fit affine (2)                 0.024 / 0.083              0.062 / 0.130        0 / 0
    fit 3-piece / quadratic (4)    0.000 / 0.002              0.019 / 0.060        0 / 0

The first-order statics takes the validation-sine floor to 0.24x PCC's (the quadratic mode adds nothing; one B
for the run costs 0.015 mm); what is left is the rod's dynamics (the fitted shapes bend out of the plane of kappa,
0.03 rad mean, which statics cannot), and on the fast run the dynamics dominate (statics 0.74x). On the PCC twin
the statics' predicted sag is an error (1.2-1.3 mm) unless its gain is identified (it fits to 0 there). The
2-piece shape's tip frame stays within 0.05 deg mean (0.2 max) of PCC's R(kappa) on validation-sine, 0.56 deg mean
(1.4 max) on the fast run.

Run from the repository root (simulates the logs it does not find in DIR, ~2-4 min for the Cosserat runs):
    python scripts/shape_floor.py [--logs DIR] [--seed 1] [--start 2]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from scipy import optimize

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models import backbone, pcc  # noqa: E402
from models.params import STANDARD_GRAVITY_M_S2  # noqa: E402
from models.twin import cosserat  # noqa: E402
from spa.io import read_log  # noqa: E402

FAST_SINE_TOML = """\
# A fast run for scripts/shape_floor.py: the validation sine's 120 deg phase-shifted pressures at a fixed mean and
# amplitude, the period shortened 2 -> 1 -> 0.6 -> 0.4 s (0.5 -> 2.5 Hz, through the Cosserat rod's 2.1 Hz bending
# mode), so the rod's inertia bends it away from its statics.
name = "fast-sine"
description = "120 deg phase-shifted pressure sines, 1.95e5 +- 2.5e4 Pa, period 2, 1, 0.6, 0.4 s (0.5-2.5 Hz)"
duration_s = 24.0
drive = "pressure"

[pressure_pa]
steps = [[0.0, 1.95e5, 1.95e5, 1.95e5]]
""" + "".join(f"""
[[pressure_pa.sine]]
start_s = {start}
blend_s = {blend}
offset = 0.0
amplitude = 2.5e4
period_s = {period}
phase_deg = [0.0, 120.0, 240.0]
""" for start, blend, period in ((0.0, 2.0, 2.0), (8.0, 1.0, 1.0), (14.0, 1.0, 0.6), (19.0, 1.0, 0.4)))

# name -> (scenario, mechanics, duration [s]).
RUNS = {
    "validation-sine cosserat": ("validation-sine", "cosserat", 60.0),
    "fast-sine cosserat": ("fast-sine.toml", "cosserat", 24.0),
    "validation-sine pcc": ("validation-sine", "pcc", 60.0),
}
AFFINE, QUADRATIC, TWO_PIECE = backbone.Backbone(8, 1), backbone.Backbone(8, 2), backbone.Backbone(2, 1)
FITS = {"fit 2-piece": TWO_PIECE, "fit 3-piece": backbone.Backbone(3, 2), "fit affine": AFFINE,
        "fit quadratic": QUADRATIC}
LM_STEPS = 40


def _log_path(logs: Path, name: str, seed: int) -> Path:
    scenario, mechanics, duration = RUNS[name]
    path = logs / f"{name.replace(' ', '-')}-seed{seed}.mcap"
    if not path.exists():
        logs.mkdir(parents=True, exist_ok=True)
        if scenario.endswith(".toml"):
            (logs / scenario).write_text(FAST_SINE_TOML)
            scenario = str(logs / scenario)
        subprocess.run([sys.executable, "-m", "spa", "simulate", scenario, "--mechanics", mechanics, "--seed",
                        str(seed), "--duration", f"{duration:g}", "-o", str(path)], check=True)
    return path


def _vectors(fields: dict, prefix: str) -> np.ndarray:
    return np.column_stack([fields[f"{prefix}.{a}"] for a in "xyz"])


def load_for(truth, pressure_pa) -> tuple[list[backbone.Load], backbone.Load]:
    """The gravity load per sample (B at the true pressures) and with one B (their median) for the run."""
    twin, geo = truth.twin, truth.geometry
    line_density = twin.rod_density_kg_m3 * np.pi * twin.rod_radius_m**2
    eps, stiff = None, []
    for p in pressure_pa:
        _, hess, eps = cosserat.rest_configuration(p, truth, twin.coupling_n_m, eps)
        stiff.append(geo.l0_m * hess[1:, 1:])
    stiff_arr = np.array(stiff)

    def make(b) -> backbone.Load:
        return backbone.Load(line_density, twin.end_effector_mass_kg, STANDARD_GRAVITY_M_S2, b)

    return [make(b) for b in stiff_arr], make(np.median(stiff_arr, axis=0))


def statics_coordinates(q, loads: list[backbone.Load], shape: backbone.Backbone) -> np.ndarray:
    return np.array([backbone.gravity_coordinates(qi, load, shape)[0] for qi, load in zip(q, loads, strict=True)])


def _residuals(q, c, tip_m, marker_m, shape, geometry, marker_only):
    n, m = q.shape[0], shape.modes
    mk = backbone.marker_pose(q, c, shape, geometry)
    res, jac = [mk.point - marker_m], [mk.point_D_c.reshape(n, 3, 2 * m)]
    if not marker_only:
        tip = backbone.point_pose(q, c, shape)
        res.append(tip.point - tip_m)
        jac.append(tip.point_D_c.reshape(n, 3, 2 * m))
    return np.concatenate(res, axis=1), np.concatenate(jac, axis=1)


def fit_coordinates(q, tip_m, marker_m, shape: backbone.Backbone, geometry, marker_only: bool = False) -> np.ndarray:
    """Per sample, the shape coordinates c (N, modes, 2) that best fit the tip point (CF)0 and the camera marker
    (Levenberg-Marquardt per sample, from c = 0)."""
    n, m = q.shape[0], shape.modes
    c, lam = np.zeros((n, m, 2)), np.full(n, 1e-3)
    r, j = _residuals(q, c, tip_m, marker_m, shape, geometry, marker_only)
    cost = np.sum(r * r, axis=1)
    for _ in range(LM_STEPS):
        normal = np.einsum("nri,nrj->nij", j, j)
        diag = np.einsum("nii->ni", normal)
        damped = normal + lam[:, None, None] * (diag[:, :, None] * np.eye(2 * m))
        step = np.linalg.solve(damped, np.einsum("nri,nr->ni", j, r)[..., None])[..., 0]
        trial = c - step.reshape(n, m, 2)
        r_t, j_t = _residuals(q, trial, tip_m, marker_m, shape, geometry, marker_only)
        cost_t = np.sum(r_t * r_t, axis=1)
        better = cost_t < cost
        c[better], r[better], j[better], cost[better] = trial[better], r_t[better], j_t[better], cost_t[better]
        lam = np.where(better, np.maximum(lam / 3.0, 1e-9), lam * 10.0)
    return c


def fitted_gain(q, c, marker_m, shape: backbone.Backbone, geometry) -> float:
    """The one scale on the statics' c that minimises the run's mean squared marker error (an identified 1/B)."""
    def cost(gain: float) -> float:
        marker = backbone.marker_pose(q, gain * c, shape, geometry).point
        return float(np.mean(np.sum((marker - marker_m) ** 2, axis=1)))

    return float(optimize.minimize_scalar(cost, bounds=(-2.0, 10.0), method="bounded", options={"xatol": 1e-4}).x)


def _errors_mm(marker_m, truth_m) -> np.ndarray:
    return np.linalg.norm(marker_m - truth_m, axis=1) * 1e3


def _mean_c(c) -> str:
    return f" [{np.linalg.norm(c[:, 0], axis=1).mean():.3f}]"


def evaluate(path: Path, start_s: float) -> tuple[dict[str, tuple[np.ndarray, str]], np.ndarray]:
    """Shape model -> (marker errors [mm] per sample, a note: mean |c_1| [rad] or the fitted gain) on one log, and
    the angle [deg] between the tip frame of the 2-piece shape fitted to the marker and PCC's R(kappa) per sample."""
    log = read_log(path, topics=["/truth/state"])
    truth, series = log.params("truth_params.toml"), log.channels["/truth/state"]
    keep = series.sample_time_s >= start_s
    fields = {k: np.asarray(v)[keep] for k, v in series.fields.items()}
    geo = truth.geometry
    q = pcc.q_from_lengths(fields["length_m"], geo)
    marker_t, tip_t = _vectors(fields, "marker_position_m"), _vectors(fields, "tip_position_m")
    out = {"pcc": (_errors_mm(pcc.marker_position(q, geo), marker_t), "")}
    loads, fixed = load_for(truth, fields["pressure_pa"])
    for label, shape, per in (("affine, B(p)", AFFINE, loads), ("affine, B fixed", AFFINE, None),
                              ("quadratic, B(p)", QUADRATIC, loads), ("2-piece, B fixed", TWO_PIECE, None)):
        c = statics_coordinates(q, [fixed] * q.shape[0] if per is None else per, shape)
        marker = backbone.marker_pose(q, c, shape, geo).point
        out[f"statics {label}"] = (_errors_mm(marker, marker_t), _mean_c(c))
    c_statics = statics_coordinates(q, [fixed] * q.shape[0], TWO_PIECE)
    gain = fitted_gain(q, c_statics, marker_t, TWO_PIECE, geo)
    marker = backbone.marker_pose(q, gain * c_statics, TWO_PIECE, geo).point
    out["statics 2-piece, gain fitted"] = (_errors_mm(marker, marker_t), f" [x{gain:.2f}]")
    for label, shape in FITS.items():
        c = fit_coordinates(q, tip_t, marker_t, shape, geo)
        out[label] = (_errors_mm(backbone.marker_pose(q, c, shape, geo).point, marker_t), _mean_c(c))
    c = fit_coordinates(q, tip_t, marker_t, TWO_PIECE, geo, marker_only=True)
    pose = backbone.marker_pose(q, c, TWO_PIECE, geo)
    out["fit 2-piece (marker)"] = (_errors_mm(pose.point, marker_t), _mean_c(c))
    turn = np.einsum("nba,nbc->nac", pcc.rotation(q[:, 1:]), pose.rotation)  # what an IMU factor on PCC would miss
    tilt_deg = np.degrees(np.arccos(np.clip(0.5 * (np.trace(turn, axis1=1, axis2=2) - 1.0), -1.0, 1.0)))
    return out, tilt_deg


def kernel_cost_us(shape: backbone.Backbone, n: int = 20000) -> float:
    """One marker pose with its Jacobians, inside numba (the loop of :func:`backbone.point_pose`), in us."""
    q = np.tile([0.15, 0.3, -0.2], (n, 1))
    c = np.full((n, shape.modes, 2), 0.05)
    backbone.point_pose(q[:2], c[:2], shape, 0.015)
    t0 = time.perf_counter()
    backbone.point_pose(q, c, shape, 0.015)
    return (time.perf_counter() - t0) / n * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=Path, default=Path("build/shape-floor"),
                        help="where the logs are, or go (default build/shape-floor, git-ignored)")
    parser.add_argument("--start", type=float, default=2.0, help="skip the samples before this time [s]")
    parser.add_argument("--seed", type=int, default=1, help="the twin's seed (default 1, as the README's figures)")
    args = parser.parse_args()
    evaluated = {name: evaluate(_log_path(args.logs, name, args.seed), args.start) for name in RUNS}
    results = {name: table for name, (table, _) in evaluated.items()}
    names = list(next(iter(results.values())))
    print(f"seed {args.seed}: marker error vs the noise-free truth marker, true chamber lengths, from t = "
          f"{args.start:g} s (mean / max mm; [mean norm of c_1, rad] or [the fitted gain])")
    print(f"{'shape model':32s}" + "".join(f"{run:>34s}" for run in results))
    for name in names:
        row = f"{name:32s}"
        for run in results.values():
            err, note = run[name]
            row += f"{f'{err.mean():.3f} / {err.max():.3f}{note}':>34s}"
        print(row)
    print("2-piece (marker fit) tip frame vs PCC's R(kappa): " + "; ".join(
        f"{name} mean {tilt.mean():.4f} max {tilt.max():.4f} deg" for name, (_, tilt) in evaluated.items()))
    print("kernel cost (marker, tip frame, Jacobians; in numba): "
          + ", ".join(f"{s.pieces} pieces {s.modes} modes {kernel_cost_us(s):.2f} us"
                      for s in (*FITS.values(),)) + f"; pcc {pcc_cost_us():.3f} us")
    return 0


def pcc_cost_us(n: int = 20000) -> float:
    q = np.tile([0.15, 0.3, -0.2], (n, 1))
    pcc.point_position_with_jacobian(q[:2], 0.015)
    t0 = time.perf_counter()
    pcc.point_position_with_jacobian(q, 0.015)
    return (time.perf_counter() - t0) / n * 1e6


if __name__ == "__main__":
    sys.exit(main())
