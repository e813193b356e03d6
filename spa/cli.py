"""The ``spa`` command line (design §7): argparse subcommands over :mod:`spa.pipeline`, one error boundary.

Subcommands only parse, call one pipeline function and print. Heavy imports happen inside them, so
``spa --help`` stays fast. A :class:`~models.errors.SpaError` is the user's doing: it prints one line
``spa: error: <message>`` and exits 2, never a traceback; so does an argparse error (``--help`` shows
the usage). Ctrl-C exits 130. A :class:`~spa.pipeline.SpaWarning` prints ``spa: warning: ...`` and the
command goes on.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

from models.errors import SpaError
from spa.pipeline import SMOOTH_METHODS, SpaWarning, UsageError

__all__ = ["UsageError", "build_parser", "main"]


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line ``spa: error: ...`` and exit 2."""

    def error(self, message: str):
        print(f"spa: error: {message} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


class _Bars:
    """``progress(stage, fraction)`` as one tqdm bar per stage on a terminal (stderr; off otherwise)."""

    def __init__(self):
        self.stage, self.bar = None, None

    def __call__(self, stage: str, fraction: float) -> None:
        from tqdm import tqdm

        bar = self.bar  # None exactly when stage is (none yet, or closed)
        if stage != self.stage or bar is None:
            self.close()
            bar = tqdm(total=100, desc=stage, unit="%", disable=None, leave=False)
            self.stage, self.bar = stage, bar
        bar.update(max(0, round(100 * fraction) - bar.n))

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        self.stage, self.bar = None, None

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    if issubclass(category, SpaWarning):
        print(f"spa: warning: {message}", file=sys.stderr)
    else:
        sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))


# --- subcommands ------------------------------------------------------------------------------------


def _simulate(args: argparse.Namespace) -> int:
    from spa import pipeline

    with _Bars() as bars:
        run = pipeline.simulate(args.scenario, args.output, args.params, seed=args.seed, duration_s=args.duration,
                                model_equals_truth=args.model_equals_truth, mechanics=args.mechanics,
                                progress=bars)
    print(f"wrote {run.output}: {run.duration_s:g} s simulated, {run.messages} messages (run {run.run_id})")
    return 0


def _control(args: argparse.Namespace) -> int:
    """``spa control``: a closed-loop scenario on the twin with the controllers of Fig. 1."""
    from spa import pipeline

    with _Bars() as bars:
        r = pipeline.control(args.scenario, args.feedback, args.output, args.params,
                             pressure_controller=args.pressure_controller, seed=args.seed, duration_s=args.duration,
                             tick_cost_s=args.tick_cost, live_port=_live_port(args), progress=bars)
    timing = "" if r.tick_ms is None else (f"; feedback ticks median {r.tick_ms['median']:.3f} ms, p99 "
                                           f"{r.tick_ms['p99']:.3f} ms, {r.deadline_misses} deadline misses")
    print(f"wrote {r.output}: {r.duration_s:g} s closed loop ({r.feedback} feedback, {r.pressure_controller} "
          f"pressure control), {r.messages} messages{timing}")
    return 0


def _live_port(args: argparse.Namespace) -> int | None:
    """The port of ``--live`` (``--live-port`` alone implies it), None without a live view."""
    from spa.io.live import DEFAULT_PORT

    if args.live_port is not None:
        return args.live_port
    return DEFAULT_PORT if args.live else None


def _add_live(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--live", action="store_true", help=f"serve {what} to Foxglove while it runs (Foxglove "
                                                       "WebSocket, ws://127.0.0.1:8765)")
    p.add_argument("--live-port", type=int, metavar="N", help="port of the live view (default 8765; 0: a free one)")


def _inspect(args: argparse.Namespace) -> int:
    from spa import pipeline

    summary = pipeline.inspect(args.file).to_dict()
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def format_summary(summary: dict) -> str:
    """The human-readable form of :func:`spa.io.summarize`."""

    def num(value, scale=1.0, digits=1) -> str:
        return "-" if value is None else f"{value * scale:.{digits}f}"

    header = ("channel", "schema", "count", "rate Hz", "first s", "last s", "max gap ms", "latency ms med/max",
              "non-mono", "dup", "NaN")
    rows = [header]
    for topic, c in summary["channels"].items():
        rows.append((topic, c["schema"], str(c["count"]), num(c["rate_hz"]), num(c["first_sample_time_s"], digits=3),
                     num(c["last_sample_time_s"], digits=3), num(c["largest_gap_s"], 1e3),
                     f"{num(c['latency_median_s'], 1e3)}/{num(c['latency_max_s'], 1e3)}",
                     num(c["non_monotonic"], digits=0), num(c["duplicated"], digits=0),
                     num(c["nan_samples"], digits=0)))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = [f"{summary['path']}: {summary['file_size_bytes'] / 1e6:.2f} MB, {summary['message_count']} messages, "
             f"{len(summary['channels'])} channels", ""]
    for row in rows:
        cells = [cell.ljust(w) if i < 2 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths, strict=True))]
        lines.append("  ".join(cells).rstrip())
    lines.append("")
    for name, record in summary["metadata"].items():
        lines.append(f"metadata {name}: " + ", ".join(f"{k}={v}" for k, v in record.items()))
    attachments = ", ".join(f"{name} ({size} bytes)" for name, size in summary["attachments"].items())
    lines.append(f"attachments: {attachments or 'none'}")
    if summary["damage"]:
        lines.append(f"damage: {summary['damage']}")
    return "\n".join(lines)


# --- spa smooth, evaluate, identify, bench ---------------------------------------------------------


def _smooth(args: argparse.Namespace) -> int:
    from spa import pipeline

    methods = SMOOTH_METHODS if args.method == "all" else (args.method,)
    options = pipeline.SmoothOptions(methods, args.rate, args.lag, args.imu_model, keep_going=len(methods) > 1,
                                     live_port=_live_port(args), shape=args.shape)
    with _Bars() as bars:
        result = pipeline.smooth(args.log, options, args.output, args.params, progress=bars)
    if result.warmup_s:
        print(f"warm-up: {result.warmup_s:.1f} s on the first {pipeline.WARMUP_S:g} s of the log (numba compiles "
              "the kernels on a first run, ~1 min, and loads them after; not in the times below)")
    for method, samples in result.samples.items():
        print(f"{method}: {samples} samples over {result.span_s:.1f} s in {result.wall_s[method]:.2f} s "
              f"({result.realtime_factor(method):.1f}x real time)")
    print(f"wrote {result.output}: {result.messages} messages, {result.channels} channels")
    for method, message in result.failed.items():
        print(f"spa: error: {method} failed: {message} (the other methods are written)", file=sys.stderr)
    return 1 if result.failed else 0


def _evaluate(args: argparse.Namespace) -> int:
    from spa import pipeline
    from spa.report.tables import format_table

    methods = None
    if args.methods is not None:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
    options = pipeline.EvaluateOptions(args.max_dt, args.camera_latency, methods, args.force)
    out = pipeline.evaluate(args.log, args.estimates, options, args.params, args.plots, args.report)
    if args.json:
        print(json.dumps(out.to_dict(), indent=2))
        return 0
    print(format_table(out.result))
    if out.plots:
        print(f"\nwrote {len(out.plots)} plots to {out.plot_dir}")
    if out.report:
        print(f"wrote the report {out.report}")
    return 0


def _identify(args: argparse.Namespace) -> int:
    """``spa identify``: stiffness, geometry, mounting (and dynamics) from logs, written into a parameter file."""
    from spa import identification

    what = identification.parse_what(args.what)
    with _Bars() as bars:
        result = identification.identify(args.log, args.output, args.params, what, args.report, progress=bars,
                                         dynamics_method=args.dynamics_method, seed=args.seed,
                                         dynamics_evaluations=args.dynamics_evaluations, dynamics_model=args.dynamics)
    for message in result.messages:
        print(f"not identified: {message}")
    print(f"wrote {result.output}: {', '.join(i.key for i in result.identified)} from {result.holds} settled holds"
          + (f"; report {result.report}" if result.report else ""))
    return 0


def _import(args: argparse.Namespace) -> int:
    """``spa import``: a ROS 2 bag (by a bench map) and/or a Motive take into a native log."""
    from spa import exchange

    r = exchange.import_log(args.source, args.output, args.map, args.motive, args.rigid_body, args.time_offset,
                            args.params)
    counts = ", ".join(f"{topic} {n}" for topic, n in r.channels.items())
    print(f"wrote {r.output}: {counts} samples; "
          + ("no params.toml" if r.params_source == "none" else f"params.toml from {r.params_source}"))
    return 0


def _export(args: argparse.Namespace) -> int:
    """``spa export``: trajectories as TUM or CSV files, the sensors as a ROS 2 bag, the camera as Motive CSV."""
    from spa import exchange

    methods = None if args.method is None else tuple(m.strip() for m in args.method.split(",") if m.strip())
    r = exchange.export(args.log, args.format, args.output, methods, args.params, args.rigid_body)
    for note in r.notes:
        print(f"note: {note}", file=sys.stderr)
    print(f"wrote {r.output}: {r.summary}")
    return 0


def _bench(args: argparse.Namespace) -> int:
    from spa import bench as benchmark
    from spa import pipeline

    durations = dict(benchmark.QUICK if args.quick else benchmark.FULL)
    for key, value in (("twin_s", args.twin_duration), ("offline_s", args.offline_duration),
                       ("online_s", args.online_duration)):
        if value is not None:
            durations[key] = value
    with _Bars() as bars:
        result = pipeline.bench(**durations, seed=args.seed, progress=bars).to_dict()
    print(json.dumps(result, indent=2) if args.json else benchmark.format_result(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from spa.report.tables import association

    parser = Parser(prog="spa", description="State estimation for soft pneumatic actuators.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = commands.add_parser("simulate", help="run the digital twin on a scenario and write an MCAP log")
    p.add_argument("scenario", metavar="SCENARIO", help="built-in scenario name or scenario TOML file")
    p.add_argument("-o", "--output", metavar="FILE", help="output log (default: <scenario>.mcap)")
    p.add_argument("--params", metavar="FILE", help="nominal parameters TOML, laid over the defaults")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default: 0)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the scenario's)")
    p.add_argument("--model-equals-truth", action="store_true",
                   help="the twin's truth uses exactly the nominal parameters and the estimator's physics")
    p.add_argument("--mechanics", choices=("pcc", "cosserat"),
                   help="the truth's mechanics over [twin] mechanics: pcc (fast) or a Cosserat rod (needs .[cosserat])")
    p.set_defaults(run=_simulate)

    p = commands.add_parser("control", help="run a closed-loop scenario on the twin with the controllers of "
                                            "Fig. 1 (SMC/PI pressure, PID length) and write an MCAP log")
    p.add_argument("scenario", metavar="SCENARIO", help="closed-loop scenario: built-in name or scenario TOML file")
    p.add_argument("--feedback", required=True, choices=("truth", "static", "fixed-lag", "ekf"),
                   help="what the controllers see: the twin's truth, the static inverse model on the IMU, the "
                        "fixed-lag estimator or the EKF, both stepped online")
    p.add_argument("--pressure-controller", choices=("smc", "pi"),
                   help="pressure loop (default: the scenario's controller; the SMC under the length PIDs)")
    p.add_argument("-o", "--output", metavar="FILE", help="output log (default: <scenario>.<feedback>.mcap)")
    p.add_argument("--params", metavar="P", help="nominal parameters TOML, laid over the defaults")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default: 0)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the scenario's)")
    p.add_argument("--tick-cost", type=float, metavar="S", help="charge every estimator tick S seconds instead of "
                                                               "its measured compute time (a reproducible run)")
    _add_live(p, "the sensors, the feedback estimate and the truth")
    p.set_defaults(run=_control)

    p = commands.add_parser("inspect", help="summarise an MCAP log: channels, rates, gaps, latency, metadata")
    p.add_argument("file", metavar="FILE", help="MCAP log")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(run=_inspect)

    p = commands.add_parser("smooth", help="estimate the states of a log; write them with the input as MCAP")
    p.add_argument("log", metavar="LOG", help="MCAP log with /bench/pressure (and IMU, valve commands)")
    p.add_argument("-o", "--output", metavar="OUT", help="output log (default: <log stem>.est.mcap next to LOG)")
    p.add_argument("--method", choices=(*SMOOTH_METHODS, "all"), default="batch",
                   help="estimator: batch smoother (default), static inverse model (arc length from the pressures "
                        "or Eq. 47), EKF, fixed-lag replay, or all of them")
    p.add_argument("--params", metavar="P", help="parameters TOML laid over the defaults (default: the log's "
                                                 "params.toml attachment)")
    p.add_argument("--rate", type=float, metavar="HZ", help="state grid rate (default: estimator.rate_hz)")
    p.add_argument("--lag", type=float, metavar="S", help="fixed-lag window (default: estimator.lag_s)")
    p.add_argument("--imu-model", choices=("tilt", "gamma"), default="tilt",
                   help="IMU factor of batch and fixed-lag: gravity direction (default) or the paper's gamma_x/y")
    p.add_argument("--shape", choices=("pcc", "two-piece"), default="pcc",
                   help="backbone of batch and fixed-lag: one constant-curvature arc (default; the static and EKF "
                        "methods are always PCC) or two pieces with a bend-mode state c whose prior is the gravity "
                        "statics ([estimator] shape_*; tilt IMU model only; the batch then runs on GTSAM's solver, "
                        "slower)")
    _add_live(p, "the fixed-lag replay (its estimate and the log's channels)")
    p.set_defaults(run=_smooth)

    p = commands.add_parser("evaluate", help="marker error of estimates against the camera (and the twin's truth)")
    p.add_argument("log", metavar="LOG", help="MCAP log with /camera/marker (and /truth/state)")
    p.add_argument("estimates", nargs="*", metavar="ESTIMATE_FILES",
                   help="more logs with /estimate/<method>/state channels (a later file's method wins)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plots", metavar="DIR", help="write PNG plots to DIR")
    p.add_argument("--report", metavar="FILE.md",
                   help="write a markdown report (plots in DIR, else next to it); an existing file is replaced only "
                        "if it is a report of spa evaluate (else give --force)")
    p.add_argument("--force", action="store_true",
                   help="replace an existing --report file of any kind (never an input)")
    p.add_argument("--max-dt", type=float, metavar="S",
                   help=f"{association()}; also the largest time difference of the nearest-sample (evo) "
                        "association (default max-dt 0.02 s)")
    p.add_argument("--camera-latency", type=float, metavar="S",
                   help="subtracted from the camera sample times before association (default 0)")
    p.add_argument("--methods", metavar="A,B", help="evaluate only these methods (comma-separated)")
    p.add_argument("--params", metavar="P", help="parameters TOML for the marker geometry (default: the log's)")
    p.set_defaults(run=_evaluate)

    p = commands.add_parser("identify", help="identify stiffness, geometry, IMU mounting (and dynamics) from logs; "
                                             "write a full parameter file")
    p.add_argument("log", metavar="LOG", nargs="+", help="MCAP logs (the identification scenario: settled holds, "
                                                         "camera, IMU); a log without holds gives the mounting")
    p.add_argument("-o", "--output", metavar="FILE", required=True, help="parameter TOML to write")
    p.add_argument("--what", metavar="LIST", help="comma list of stiffness,geometry,mounting,dynamics "
                                                  "(default: stiffness,geometry,mounting where the logs support "
                                                  "them; dynamics, a search of minutes, only when asked)")
    p.add_argument("--dynamics-method", choices=("cma", "de", "graph"), default="cma",
                   help="the dynamics' fit: CMA-ES or differential evolution on Eq. 51, or the factor graph "
                        "(default cma)")
    p.add_argument("--dynamics", choices=("lumped", "modal"), default=None,
                   help="the mass and damping of Eq. 18 to fit: one per chamber (lumped) or one per axial and "
                        "bending mode (modal; written as [chamber] dynamics = \"modal\"); default: the "
                        "parameters' [chamber] dynamics")
    p.add_argument("--seed", type=int, default=0, help="the dynamics' global search seed (default 0)")
    p.add_argument("--dynamics-evaluations", type=int, default=2000, metavar="N",
                   help="the global search's cost evaluations (default 2000: ~100 s per log)")
    p.add_argument("--report", metavar="DIR", help="write report.md, report.json and plots here")
    p.add_argument("--params", metavar="P", help="parameters TOML laid over the defaults (default: the log's)")
    p.set_defaults(run=_identify, rate=None, lag=None)

    p = commands.add_parser("import", help="a ROS 2 bag (by a bench map) and/or an OptiTrack Motive CSV take "
                                           "into a native MCAP log")
    p.add_argument("source", metavar="BAG", help="ROS 2 bag (directory or .mcap/.db3 file) with --map; without "
                                                  "--map a native log to add the --motive camera to")
    p.add_argument("--map", metavar="MAP.toml", help="bench map: the topic and field of each channel "
                                                     "(docs/examples/bench-map.toml)")
    p.add_argument("--motive", metavar="TAKE.csv", help="Motive CSV export: the camera channel from a rigid body")
    p.add_argument("--rigid-body", metavar="NAME", help="the rigid body of --motive whose position is the marker")
    p.add_argument("--time-offset", type=float, default=0.0, metavar="S",
                   help="bench time of the Motive take's time 0 (default 0)")
    p.add_argument("--params", metavar="P", help="the actuator's parameters TOML, attached as params.toml")
    p.add_argument("-o", "--output", metavar="OUT", required=True, help="native log to write")
    p.set_defaults(run=_import)

    p = commands.add_parser("export", help="trajectories as TUM (evo) or CSV files, the sensors as a ROS 2 bag, "
                                           "the camera as a Motive CSV")
    p.add_argument("log", metavar="LOG", help="MCAP log (an estimate file of spa smooth for the estimates)")
    p.add_argument("--format", required=True, choices=("tum", "csv", "ros2", "motive"),
                   help="tum/csv: each method's marker (camera frame) and tip (base frame), the camera's and the "
                        "truth's, a file each; ros2: a bag of the sensor channels; motive: the camera as a take")
    p.add_argument("--method", metavar="M[,N]", help="export only these methods (default: every estimate)")
    p.add_argument("--params", metavar="P", help="parameters TOML for the marker geometry (default: each "
                                                 "estimate's own, as spa evaluate)")
    p.add_argument("--rigid-body", default="marker", metavar="NAME", help="rigid body name of --format motive")
    p.add_argument("-o", "--output", metavar="DIR", required=True,
                   help="output directory (ros2: the bag directory, which must not exist)")
    p.set_defaults(run=_export)

    p = commands.add_parser("bench", help="real-time factors of the twin and the smoother, fixed-lag tick latency")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--quick", action="store_true", help="short runs for a smoke test: 10 s twin, 60 s offline log, "
                                                        "20 s online (default 60 s, 600 s, 60 s)")
    p.add_argument("--twin-duration", type=float, metavar="S", help="simulated seconds of the twin run")
    p.add_argument("--offline-duration", type=float, metavar="S", help="length of the offline log")
    p.add_argument("--online-duration", type=float, metavar="S", help="seconds of data replayed online")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default: 0)")
    p.set_defaults(run=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with warnings.catch_warnings():
        warnings.simplefilter("always", SpaWarning)
        warnings.showwarning = _show_warning
        try:
            return args.run(args)
        except KeyboardInterrupt:
            print("spa: interrupted", file=sys.stderr)
            return 130
        except BrokenPipeError:  # e.g. `spa inspect run.mcap | head`: stop quietly
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 141
        except SpaError as exc:
            message = " ".join(str(exc).split()) or type(exc).__name__
            print(f"spa: error: {message}", file=sys.stderr)
            return 2
