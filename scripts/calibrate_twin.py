"""The twin's calibration targets (issue 14 item 3): the paper's static inverse models on the twin.

    python scripts/calibrate_twin.py [--seeds 1 2 3] [--quick] [--params FILE] [--set sensors.imu.fusion_kp_rad_s=2]

- static-eq47 (Eq. 47 arc length, the paper's Sec. 3.2.2 validation) on ``validation-sine``, 60 s:
  paper 4.1 mm mean (sd 0.9), band 3-5.5 mm;
- static (the Sec. 3.1 static inverse model) during control: ``pcc-steps`` (the paper's Fig. 7-9 PCC
  configuration control, whose reconstruction it scored at 1.9 mm mean, sd 2.2) run closed loop by
  ``spa control`` with the static model itself as the length PIDs' feedback, as on the paper's bench,
  with the gains tuned for that feedback (``[controller] static_length_*``, controllers/tuning.py); the
  static model's own estimates scored: band 1.5-3 mm. (Until session 6 the length PIDs had only gains
  tuned on undelayed lengths, which limit-cycle on the static model's (8 Hz), so this ran with the truth
  as feedback and the static model run on its log by ``spa smooth``: ``--steps-feedback truth``.)

Every run goes through the CLI's pipelines (spa simulate / control, smooth, evaluate), seeded; each
target prints its per-seed means, their mean and spread, the band and PASS or MISS (the mean over the
seeds inside the band). A benchmark, not a unit test: it takes minutes (``--quick``: 20 s runs, one seed,
a smoke test, not the figures).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import tomllib
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from spa import pipeline  # noqa: E402

# (name, scenario, method, duration [s], paper's mean [mm], band [mm])
TARGETS = (
    ("static-eq47 on validation-sine", "validation-sine", "static-eq47", 60.0, 4.1, (3.0, 5.5)),
    ("static during control (pcc-steps)", "pcc-steps", "static", None, 1.9, (1.5, 3.0)),
)


def _toml_value(text: str):
    return tomllib.loads(f"v = {text}")["v"]


def params_file(base: str | None, settings: list[str], folder: Path) -> str | None:
    """The parameter file to run with: ``base`` with the ``--set KEY=VALUE`` overrides laid over it."""
    if not settings:
        return base
    table: dict = {}
    if base:
        with open(base, "rb") as fh:
            table = tomllib.load(fh)
    for item in settings:
        key, _, value = item.partition("=")
        *path, name = key.strip().split(".")
        node = table
        for part in path:
            node = node.setdefault(part, {})
        node[name] = _toml_value(value.strip())
    out = folder / "params.toml"
    out.write_text(_to_toml(table))
    return str(out)


def _to_toml(table: dict, prefix: str = "") -> str:
    plain = {k: v for k, v in table.items() if not isinstance(v, dict)}
    lines = [f"[{prefix}]"] if prefix and plain else []
    lines += [f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"' for k, v in plain.items()]
    text = "\n".join(lines) + ("\n" if lines else "")
    for k, v in table.items():
        if isinstance(v, dict):
            text += _to_toml(v, f"{prefix}.{k}" if prefix else k)
    return text


def marker_error_mm(scenario: str, method: str, seed: int, duration_s, params: str | None, folder: Path,
                    steps_feedback: str) -> float:
    """The mean marker error [mm] of ``method`` against the camera on one seeded run."""
    log = folder / f"{scenario}.{seed}.mcap"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the circles' clip warning, the truth estimate replaced: expected here
        if scenario == "pcc-steps":
            pipeline.control(scenario, steps_feedback, log, params, seed=seed, duration_s=duration_s, tick_cost_s=0.0)
        else:
            pipeline.simulate(scenario, log, params, seed=seed, duration_s=duration_s)
        if steps_feedback == method and scenario == "pcc-steps":
            scored = pipeline.evaluate(log, options=pipeline.EvaluateOptions(methods=(method,)))
        else:
            est = folder / f"{scenario}.{seed}.est.mcap"
            pipeline.smooth(log, pipeline.SmoothOptions(methods=(method,), warm_up=False), est, params)
            scored = pipeline.evaluate(log, [est], pipeline.EvaluateOptions(methods=(method,)))
    return float(scored.to_dict()["methods"][method]["marker_error_mm"]["mean"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--quick", action="store_true", help="20 s runs, the first seed only (a smoke test)")
    ap.add_argument("--params", help="nominal parameters TOML, laid over the defaults")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override one parameter, e.g. twin.end_effector_mass_kg=0.03 (repeatable)")
    ap.add_argument("--steps-feedback", default="static", choices=("truth", "static", "fixed-lag"),
                    help="what the controllers see on pcc-steps (default: truth; see the module docstring)")
    ap.add_argument("--only", help="comma-separated target numbers to run (1, 2)")
    args = ap.parse_args(argv)
    seeds = args.seeds[:1] if args.quick else args.seeds
    chosen = {int(i) for i in args.only.split(",")} if args.only else set(range(1, len(TARGETS) + 1))
    with tempfile.TemporaryDirectory(prefix="calibrate_twin.") as tmp:
        folder = Path(tmp)
        params = params_file(args.params, args.set, folder)
        print(f"parameters: {params or 'defaults'} {' '.join(args.set)}; seeds {seeds}"
              f"{'; --quick: 20 s runs (not the figures)' if args.quick else ''}")
        for number, (name, scenario, method, duration, paper, (lo, hi)) in enumerate(TARGETS, 1):
            if number not in chosen:
                continue
            wall = time.perf_counter()
            means = [marker_error_mm(scenario, method, s, 20.0 if args.quick else duration, params, folder,
                                     args.steps_feedback) for s in seeds]
            mean = statistics.fmean(means)
            spread = statistics.stdev(means) if len(means) > 1 else 0.0
            verdict = "PASS" if lo <= mean <= hi else "MISS"
            per_seed = ", ".join(f"{m:.3f}" for m in means)
            print(f"{number}. {name}: {mean:.3f} mm mean (seed sd {spread:.3f}; per seed {per_seed}); "
                  f"paper {paper} mm, band {lo}-{hi} mm: {verdict}  [{time.perf_counter() - wall:.0f} s]",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
