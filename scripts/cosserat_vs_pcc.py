"""The Cosserat twin against PCC on validation-sine (issue 14 item 2; models/twin/cosserat.py).

Measures, for ``[twin] mechanics = "cosserat"`` (seed and window from the options, default seed 1, 20-60 s):

1. shape: every 10 ms, the largest distance of the rod's centreline nodes from the PCC arc of the rod's own
   chamber-line lengths (Eq. 13, 24-27, 28 with the truth geometry), and the rod's tip against that arc's tip;
2. the same pressure program on the PCC twin: its truth tip and marker against the Cosserat twin's;
3. the PCC floor: the true chamber lengths pushed through PCC (truth geometry, Eq. 45-46) against the camera
   and against the noise-free truth marker;
4. with ``--methods``: every estimator on the Cosserat log against the camera (``spa simulate --mechanics
   cosserat``, ``spa smooth --method all``, ``spa evaluate --json``), mean marker error in mm.

Also the CPU time of both twins (process time: less sensitive to a loaded machine than the wall clock).
Run from the repository root:
    python scripts/cosserat_vs_pcc.py [--seed 1] [--start 20] [--duration 60] [--methods DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from models import params as model_params  # noqa: E402
from models import pcc  # noqa: E402
from models.twin import bench  # noqa: E402
from models.twin import scenarios as scenario_files  # noqa: E402

SCENARIO = "validation-sine"
SHAPE_EVERY_S = 0.01
ARC_POINTS = 2001  # the PCC arc sampled every ~0.07 mm for the closest-point distance


def _stats_mm(values_m) -> str:
    v = np.asarray(values_m) * 1e3
    return f"mean {v.mean():.3f} max {v.max():.3f} mm (n = {v.size})"


def _vectors(fields: dict, prefix: str) -> np.ndarray:
    return np.column_stack([fields[f"{prefix}.{a}"] for a in "xyz"])


def shape_run(params, seed: int, start_s: float, duration_s: float):
    """The Cosserat twin tick by tick: (centreline deviations [m], tip gaps [m], loop, CPU [s])."""
    cpu = time.process_time()
    loop = bench.BenchLoop(scenario_files.load(SCENARIO), params, seed, duration_s)
    geo, every = loop.truth.geometry, int(round(SHAPE_EVERY_S * loop.tick_hz))
    fractions = np.linspace(0.0, 1.0, ARC_POINTS)
    deviation, tip_gap = [], []
    for k1 in range(every, loop.n_ticks + 1, every):
        loop.run(k1)
        if k1 / loop.tick_hz < start_s:
            continue
        rod = loop.rod
        q = pcc.q_from_lengths(rod.chamber_length_m, geo)
        arc = pcc.point_position_with_jacobian(q * fractions[:, None], 0.0)[0]
        nodes = rod.centreline()
        gaps = np.linalg.norm(nodes[:, None, :] - arc[None, :, :], axis=2).min(axis=1)
        deviation.append(gaps.max())
        tip_gap.append(np.linalg.norm(rod.tip_position() - pcc.tip_pose(q)[1]))
    loop.run(loop.n_ticks + 1)
    return np.array(deviation), np.array(tip_gap), loop, time.process_time() - cpu


def pcc_floor(loop, start_s: float) -> dict[str, np.ndarray]:
    """Marker errors [m] of the true chamber lengths through PCC against the camera and the truth marker."""
    geo = loop.truth.geometry
    truth, camera = loop.channel("/truth/state"), loop.channel("/camera/marker")
    t_cam = camera.sample_time_s
    lengths = np.column_stack([np.interp(t_cam, truth.sample_time_s, truth.fields["length_m"][:, i])
                               for i in range(3)])
    marker_cam = pcc.marker_position(pcc.q_from_lengths(lengths, geo), geo)
    marker_truth = pcc.marker_position(pcc.q_from_lengths(truth.fields["length_m"], geo), geo)
    in_cam, in_truth = t_cam >= start_s, truth.sample_time_s >= start_s
    return {
        "camera (whole run)": np.linalg.norm(marker_cam - _vectors(camera.fields, "position_m"), axis=1),
        "camera (window)": np.linalg.norm(marker_cam - _vectors(camera.fields, "position_m"), axis=1)[in_cam],
        "truth marker (window)": np.linalg.norm(marker_truth - _vectors(truth.fields, "marker_position_m"),
                                                axis=1)[in_truth],
    }


def methods(out_dir: Path, seed: int, duration_s: float) -> dict[str, float]:
    """Mean marker error [mm] of every method on a Cosserat log against the camera (the CLI, as the README)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    log, est = out_dir / "validation-sine-cosserat.mcap", out_dir / "validation-sine-cosserat.est.mcap"
    spa = [sys.executable, "-m", "spa"]
    if not log.exists():
        subprocess.run(spa + ["simulate", SCENARIO, "--mechanics", "cosserat", "--seed", str(seed), "--duration",
                              f"{duration_s:g}", "-o", str(log)], check=True)
    subprocess.run(spa + ["smooth", str(log), "--method", "all", "-o", str(est)], check=True)
    result = subprocess.run(spa + ["evaluate", str(log), str(est), "--json"], check=True, capture_output=True,
                            text=True)
    report = json.loads(result.stdout)
    return {name: m["marker_error_mm"]["mean"] for name, m in report["methods"].items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--start", type=float, default=20.0, help="window start [s] of the shape figures")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--methods", type=Path, metavar="DIR", help="also run every estimator on a Cosserat log")
    args = parser.parse_args()
    nominal = model_params.default()
    cosserat = nominal.replace(twin=dataclasses.replace(nominal.twin, mechanics="cosserat"))

    deviation, tip_gap, loop, cpu_cos = shape_run(cosserat, args.seed, args.start, args.duration)
    print(f"{SCENARIO}, seed {args.seed}, window {args.start:g}-{args.duration:g} s")
    print(f"cosserat twin: {args.duration / cpu_cos:.2f}x real time in CPU time ({cpu_cos:.1f} s, rod built and "
          f"settled, shape sampling included)")
    print(f"centreline vs the PCC arc of its own chamber lengths: largest node distance {_stats_mm(deviation)}")
    print(f"tip vs that arc's tip: {_stats_mm(tip_gap)}")

    bench.simulate(SCENARIO, nominal, args.seed, duration_s=0.05)  # compile or load the kernels first
    cpu = time.process_time()
    pcc_run = bench.simulate(SCENARIO, nominal, args.seed, duration_s=args.duration)
    cpu_pcc = time.process_time() - cpu
    print(f"pcc twin: {args.duration / cpu_pcc:.1f}x real time in CPU time ({cpu_pcc:.2f} s); the rod is "
          f"{cpu_cos / cpu_pcc:.0f}x slower")
    cos_truth, pcc_truth = loop.channel("/truth/state"), pcc_run.channels["/truth/state"]
    window = cos_truth.sample_time_s >= args.start
    for prefix in ("tip_position_m", "marker_position_m"):
        gap = np.linalg.norm(_vectors(cos_truth.fields, prefix) - _vectors(pcc_truth.fields, prefix), axis=1)
        print(f"same pressure program, cosserat vs pcc twin, {prefix}: {_stats_mm(gap[window])}")
    dp = np.abs(cos_truth.fields["pressure_pa"] - pcc_truth.fields["pressure_pa"])[window]
    print(f"  (their chamber pressures differ by mean {dp.mean():.0f} Pa, max {dp.max():.0f} Pa)")

    for what, errors in pcc_floor(loop, args.start).items():
        print(f"PCC floor (true lengths through PCC) vs {what}: {_stats_mm(errors)}")

    if args.methods is not None:
        for name, mean_mm in methods(args.methods, args.seed, args.duration).items():
            print(f"method {name}: mean marker error {mean_mm:.3f} mm (cosserat log, whole run, vs camera)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
