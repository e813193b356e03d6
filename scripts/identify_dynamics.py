"""Identify the dynamic parameters (chamber M, D; valve c_f, r, b; heat alpha_in/out/alpha) from twin
identification logs by the global search and the factor graph, side by side, and judge them.

Each log is cut in two: the steps starting before ``--train-until`` identify, the later ones are held
out. The judge (the only place the truth is read): the held-out step responses predicted with the
identified parameters against the truth marker (/truth/state marker_position_m), mean error in mm, beside
the same with the starting parameters; then the recovered values beside the log's truth_params.toml.

Usage (from the repository root):
  .venv/bin/python scripts/identify_dynamics.py --seeds 1 2 3 4 5            # spa simulate identification --seed S
  .venv/bin/python scripts/identify_dynamics.py run.mcap --far-off           # mass, damping, c_f 20-50 % off
  [--methods cma,de,graph] [--max-evaluations 2000] [--graph-steps 12] [--static-from-truth] [--plots DIR]
  [--dynamics lumped|modal]                                                 # the mass and damping fitted
  [--start-params statics.toml]   # start from these (e.g. `spa identify --what stiffness,geometry,mounting`)
  [--write-params DIR]            # write the identified parameters (DIR/<log>-<method>-<model>.toml)

``--static-from-truth`` gives the identification (and the prediction) the truth's stiffness curves and
geometry: a stand-in for the stiffness and geometry identifications that run before this one in
`spa identify`, so that the dynamics are judged apart from the static errors those leave.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from estimation.factors.graph import Measurements
from estimation.identify import dynamics
from models.params import Params

FAR_OFF = {"chamber.mass_kg": 1.4, "chamber.damping_ns_m": 0.6, "valve.flow_coefficient": 0.7,
           "chamber.axial_mass_kg": 1.4, "chamber.bending_mass_kg": 1.4, "chamber.axial_damping_ns_m": 0.6,
           "chamber.bending_damping_ns_m": 0.6}


def far_off(params: Params) -> Params:
    """The start 20-50 % off: mass x1.4, damping x0.6, flow coefficient x0.7."""
    theta, i = dynamics.theta_of(params), 0
    for key, n in dynamics.parameters(params):
        theta[i:i + n] *= FAR_OFF.get(key, 1.0)
        i += n
    return dynamics.with_theta(params, theta)


def with_static_of(params: Params, truth: Params) -> Params:
    """``params`` with the stiffness curves and geometry of ``truth``."""
    ch = dataclasses.replace(params.chamber, stiffness_pa=truth.chamber.stiffness_pa)
    return params.replace(chamber=ch, geometry=truth.geometry)


def held_out_error_mm(steps: dynamics.Steps, params: Params, truth_state) -> tuple[float, float]:
    """Mean distance [mm] of the predicted held-out markers from the truth marker at the grid times: of the
    step responses (the displacement from rest at each step's start) and of the absolute positions (with
    the static offset the model's stiffness, geometry and missing coupling, hysteresis and tip mass leave)."""
    t, marker = dynamics.predicted_markers(steps, params)
    tt = truth_state.sample_time_s
    truth = np.stack([np.interp(t, tt, np.asarray(truth_state.fields[f"marker_position_m.{a}"], dtype=float))
                      for a in "xyz"], axis=-1)
    moved = (marker - marker[:, :1]) - (truth - truth[:, :1])
    return (float(np.mean(np.linalg.norm(moved, axis=-1))) * 1e3,
            float(np.mean(np.linalg.norm(marker - truth, axis=-1))) * 1e3)


def as_model(params: Params, model: str) -> Params:
    """``params`` with ``[chamber] dynamics = model``; a lumped file made modal takes its modal masses and
    dampings from the chambers' mean mass and damping (for the truth: the twin's PCC mechanics is lumped)."""
    ch = params.chamber
    if model == ch.dynamics:
        return params
    m, d = float(np.mean(ch.mass_kg)), float(np.mean(ch.damping_ns_m))
    modal = dict(axial_mass_kg=m, bending_mass_kg=m, axial_damping_ns_m=d, bending_damping_ns_m=d)
    return params.replace(chamber=dataclasses.replace(ch, dynamics=model, **(modal if model == "modal" else {})))


def fmt(value) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(f"{v:.4g}" for v in value) + "]"
    return f"{value:.4g}"


def logs_for(args, tmp: Path) -> list[Path]:
    paths = [Path(p) for p in args.logs]
    if args.seeds:
        from spa import pipeline

        for seed in args.seeds:
            path = tmp / f"identification-{seed}.mcap"
            pipeline.simulate("identification", path, seed=seed, model_equals_truth=args.model_equals_truth)
            paths.append(path)
    return paths


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("logs", nargs="*", help="twin identification logs (MCAP)")
    ap.add_argument("--seeds", type=int, nargs="*", default=[], help="simulate `spa simulate identification --seed S`")
    ap.add_argument("--model-equals-truth", action="store_true", help="with --seeds: the twin's truth = the model")
    ap.add_argument("--methods", default="cma,de,graph")
    ap.add_argument("--far-off", action="store_true", help="start with mass, damping, c_f 20-50 %% off")
    ap.add_argument("--static-from-truth", action="store_true", help="the truth's stiffness and geometry (see above)")
    ap.add_argument("--train-until", type=float, default=54.0, help="steps after this [s] are held out")
    ap.add_argument("--window", type=float, default=dynamics.WINDOW_S, help="step response length [s]")
    ap.add_argument("--max-evaluations", type=int, default=2000)
    ap.add_argument("--graph-steps", type=int, default=12, help="steps in the factor graph (spread over the log)")
    ap.add_argument("--seed", type=int, default=0, help="the global search's seed")
    ap.add_argument("--plots", type=Path, default=None, help="write the step-response plots here")
    ap.add_argument("--dynamics", choices=("lumped", "modal"), default="lumped",
                    help="fit one mass and damping per chamber or per axial and bending mode")
    ap.add_argument("--start-params", type=Path, default=None,
                    help="start from these parameters (e.g. the statics `spa identify` found) instead of the log's")
    ap.add_argument("--write-params", type=Path, default=None, help="write the identified parameter files here")
    args = ap.parse_args()
    methods = [m for m in args.methods.split(",") if m]
    from spa.io import read_log

    summary: dict[str, list[tuple[float, ...]]] = {m: [] for m in methods}
    with tempfile.TemporaryDirectory() as tmp:
        paths = logs_for(args, Path(tmp))
        if not paths:
            ap.error("give logs or --seeds")
        for path in paths:
            log = read_log(path)
            nominal, truth = log.params("params.toml"), log.params("truth_params.toml")
            if args.start_params is not None:
                from models import params as model_params

                nominal = model_params.load(args.start_params)
            nominal = as_model(nominal, args.dynamics)
            start = far_off(nominal) if args.far_off else nominal
            if args.static_from_truth:
                start = with_static_of(start, truth)
            meas = Measurements.from_channels(log.channels, nominal)
            held_out = dynamics.steps_of([meas], start, args.window, (args.train_until, np.inf))
            truth_state = log.channels["/truth/state"]
            before = held_out_error_mm(held_out, start, truth_state)
            print(f"== {path.name}: {len(held_out)} held-out steps; held-out marker error with the start "
                  f"parameters: step response {before[0]:.3f} mm, absolute {before[1]:.3f} mm", flush=True)
            for method in methods:
                t0 = time.perf_counter()

                def progress(fraction, best, t0=t0, method=method):
                    print(f"   {method}: {fraction:4.0%} best cost {best:.1f} ({time.perf_counter() - t0:.0f} s)",
                          file=sys.stderr, flush=True)

                fit = dynamics.identify_dynamics([meas], start, method, seed=args.seed, progress=progress,
                                                 max_evaluations=args.max_evaluations, window_s=args.window,
                                                 time_range_s=(-np.inf, args.train_until),
                                                 graph_steps=args.graph_steps)
                after = held_out_error_mm(held_out, fit.params, truth_state)
                summary[method].append((*before, *after, fit.wall_s))
                print(f"-- {method}: train cost {fit.initial_cost:.1f} -> {fit.cost:.1f}, {fit.evaluations} "
                      f"{'iterations' if method == 'graph' else 'evaluations'}, {fit.wall_s:.1f} s wall; held-out "
                      f"marker error: step response {before[0]:.3f} -> {after[0]:.3f} mm, absolute {before[1]:.3f} "
                      f"-> {after[1]:.3f} mm")
                truth_m = as_model(truth, args.dynamics)
                truth_theta = dynamics.identified_records(dynamics.theta_of(truth_m), None, "truth", truth_m)
                for rec, tru in zip(fit.identified, truth_theta, strict=True):
                    sd = "" if rec.std is None else f" +- {fmt(rec.std)}"
                    print(f"   {rec.key:26s} {fmt(rec.value)}{sd}   (truth {fmt(tru.value)})")
                if args.write_params is not None:
                    from spa.identification import params_toml
                    from spa.pipeline import write_text

                    args.write_params.mkdir(parents=True, exist_ok=True)
                    out = args.write_params / f"{path.stem}-{method}-{args.dynamics}.toml"
                    write_text(out, params_toml(fit.params, fit.identified, [
                        f"scripts/identify_dynamics.py {path} --dynamics {args.dynamics} (start: "
                        f"{args.start_params or 'the log parameters'}; steps before {args.train_until:g} s)"]))
                    print(f"   wrote {out}")
                if args.plots is not None:
                    from spa.report import dynamics_plot

                    args.plots.mkdir(parents=True, exist_ok=True)
                    dynamics_plot.plot_step_fits(fit, args.plots / f"{path.stem}-{method}-{args.dynamics}.png")
    print("== summary: held-out marker error [mm], start -> identified (mean over logs; max), wall [s]")
    for method, rows in summary.items():
        if rows:
            a = np.array(rows)
            print(f"   {method:6s} step response {a[:, 0].mean():.3f} -> {a[:, 2].mean():.3f} "
                  f"(max {a[:, 2].max():.3f}); absolute {a[:, 1].mean():.3f} -> {a[:, 3].mean():.3f}; "
                  f"wall {a[:, 4].mean():.1f} s; "
                  "step response per log: " + ", ".join(f"{r[2]:.3f}" for r in rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
