"""The paper's Sec. 5 experiments on the twin, printed as markdown tables (README "Closed loop").

    python scripts/control_experiments.py [--seed N] [--quick] [--only table2,table3,circles]

- Table 2: SMC and PI on ``pressure-steps`` (fixed-lag feedback for V and V'; metrics on the twin's true
  pressures), per step overshoot [Pa], rise [ms], settling 5 % [ms], control deviation [Pa], beside the paper's;
- Table 3: the length PIDs (over the SMC) on ``length-steps`` with fixed-lag feedback, beside the paper's;
- circles T = 200, 100, 5 s (one revolution each after the 5 s hold; T = 5 s: the scenario's four) with
  truth, static and fixed-lag feedback: mean and max distance of the camera marker to the desired path.

Every run is :func:`controllers.loop.run_loop` (what ``spa control`` runs) with measured estimator tick
times, or a fixed ``--tick-cost``; ``--quick`` shortens the runs (a smoke test, not the figures).
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from controllers import experiment, loop  # noqa: E402
from models.params import default  # noqa: E402

CIRCLES = {"circle-T200": 205.0, "circle-T100": 105.0, "circle-T5": None}  # one revolution after the hold


CIRCLE_NAMES, CIRCLE_DURATION_S = list(CIRCLES), None
TICK_COST_S = None  # --tick-cost: a fixed estimator tick cost instead of the measured one


def run(scenario, feedback, seed, duration=None, pressure_controller=None):
    params = default()
    wall = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the circles' clip warning: reported in the README
        r = loop.run_loop(scenario, params, seed, feedback, pressure_controller, duration, TICK_COST_S)
    channels = r.plant.channels() | experiment.control_channels(r, params)
    section = experiment.control_section(channels, feedback)
    ticks = r.tick_ms
    timing = (f"{np.median(ticks):.2f}/{np.percentile(ticks, 99):.2f} ms, {r.deadline_misses} misses"
              if ticks.size else "-")
    print(f"  {scenario} {feedback} {r.pressure_controller}: {time.perf_counter() - wall:.0f} s wall, feedback "
          f"ticks {timing}", file=sys.stderr)
    return section, r


def table2(seed, quick):
    print("### Table 2: pressure steps, SMC vs PI (fixed-lag feedback for V, V'; the twin's true pressures)\n")
    duration = 12.0 if quick else None
    for name in ("smc", "pi"):
        section, _ = run("pressure-steps", "fixed-lag", seed, duration, name)
        print(f"**{name.upper()}** (paper: {'SMC' if name == 'smc' else 'PID'})\n")
        print(experiment.format_control(section, name).split("\n", 2)[2] + "\n")


def table3(seed, quick):
    print("### Table 3: chamber length steps, PID over SMC, fixed-lag feedback (lengths of the twin's truth)\n")
    section, _ = run("length-steps", "fixed-lag", seed, 45.0 if quick else None)
    print(experiment.format_control(section).split("\n", 2)[2] + "\n")


def circles(seed, quick):
    print("### Circles: camera marker distance to the desired path [mm], mean / max\n")
    print("| scenario | truth | static | fixed-lag | fixed-lag max / static max | fixed-lag max / truth max |")
    print("|---|---|---|---|---|---|")
    for scenario in CIRCLE_NAMES:
        duration = 10.0 if quick else CIRCLE_DURATION_S or CIRCLES[scenario]
        got = {}
        for feedback in ("truth", "static", "fixed-lag"):
            got[feedback] = run(scenario, feedback, seed, duration)[0]["path_deviation_mm"]
        cells = [f"{got[f]['mean']:.2f} / {got[f]['max']:.2f}" for f in ("truth", "static", "fixed-lag")]
        ratio_static = got["fixed-lag"]["max"] / got["static"]["max"]
        ratio_truth = got["fixed-lag"]["max"] / got["truth"]["max"]
        print(f"| {scenario} | " + " | ".join(cells) + f" | {ratio_static:.2f} | {ratio_truth:.2f} |")
    print()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--quick", action="store_true", help="short runs (a smoke test)")
    ap.add_argument("--only", default="table2,table3,circles")
    ap.add_argument("--tick-cost", type=float, metavar="S", help="charge each estimator tick S seconds instead of "
                                                               "its measured compute time")
    ap.add_argument("--circles", default=",".join(CIRCLES), help="which circles (comma-separated)")
    ap.add_argument("--circle-duration", type=float, metavar="S", help="simulated seconds of each circle run "
                                                                     "(default: one revolution after the hold)")
    args = ap.parse_args()
    global TICK_COST_S, CIRCLE_NAMES, CIRCLE_DURATION_S
    TICK_COST_S, CIRCLE_DURATION_S = args.tick_cost, args.circle_duration
    CIRCLE_NAMES = [c.strip() for c in args.circles.split(",")]
    for name in args.only.split(","):
        {"table2": table2, "table3": table3, "circles": circles}[name.strip()](args.seed, args.quick)
    return 0


if __name__ == "__main__":
    sys.exit(main())
