"""The ``spa`` command line (design §7): argparse subcommands behind one error boundary.

Subcommands are thin: parse, call ``models`` / ``estimation``, print. Heavy imports happen inside
them, so ``spa --help`` stays fast. An exception of a class named in :data:`USER_ERRORS` is the
user's doing: it prints one line ``spa: error: <message>`` and exits 2, never a traceback.
Ctrl-C exits 130. A salvaged (damaged) log prints ``spa: warning: ...`` and the command goes on.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import re
import sys
import time
from pathlib import Path


class UsageError(Exception):
    """Bad command-line input that argparse cannot see: one line for the user."""


# User-facing exception classes as "module.Class" (matched along the raised exception's MRO, so
# checking needs no import). A module with its own user-error class adds its name here.
USER_ERRORS: set[str] = {
    "spa.cli.UsageError",
    "models.params.ParamError",
    "models.twin.scenarios.ScenarioError",
    "spa.io.data.LogError",
    "estimation.factors.graph.MeasurementError",
    "estimation.evaluation.metrics.EvaluationError",
    "spa.bench.BenchmarkError",
}

VISUAL_RATE_HZ = 50.0
ARC_POINTS = 16
TRUTH_RGBA = (0.2, 0.7, 0.3, 1.0)
#: The methods of ``spa smooth`` (``--method all`` runs them in this order) and their colours in Foxglove.
SMOOTH_METHODS = ("static", "static-eq47", "ekf", "fixed-lag", "batch")
ESTIMATE_RGBA = {"static": (0.84, 0.15, 0.16, 0.9), "static-eq47": (1.0, 0.5, 0.05, 0.9),
                 "ekf": (0.58, 0.40, 0.74, 0.9), "fixed-lag": (0.12, 0.47, 0.71, 0.9), "batch": (0.0, 0.8, 0.9, 0.9)}


def is_user_error(exc: BaseException) -> bool:
    return any(f"{cls.__module__}.{cls.__qualname__}" in USER_ERRORS for cls in type(exc).__mro__)


def _warn(message: str) -> None:
    print(f"spa: warning: {message}", file=sys.stderr)


@contextlib.contextmanager
def _progress_bar(desc: str):
    """A tqdm bar on a terminal (stderr; off otherwise), as a callback taking the fraction done."""
    from tqdm import tqdm

    with tqdm(total=100, desc=desc, unit="%", disable=None, leave=False) as bar:
        yield lambda done: bar.update(round(100 * done) - bar.n)


def _positive(option: str, value: float | None, unit: str) -> None:
    if value is not None and not (math.isfinite(value) and value > 0):
        raise UsageError(f"{option} must be > 0 {unit}, got {value:g}")


def read_log(path, **selection):
    """``spa.io.logs.read_log`` for a subcommand: a salvaged log warns on stderr."""
    from spa.io import logs

    log = logs.read_log(path, **selection)
    if log.damage:
        _warn(log.damage)
    return log


# --- visuals ----------------------------------------------------------------------------------------


def _visual_samples(sample_time_s, rate_hz: float = VISUAL_RATE_HZ):
    """Indices of the first sample in each 1/rate_hz slot of sorted sample times."""
    import numpy as np

    slot = np.floor(np.asarray(sample_time_s) * rate_hz + 1e-9).astype(np.int64)
    return np.flatnonzero(np.r_[True, slot[1:] != slot[:-1]][:slot.size])


def arc_channel(topic: str, entity_id: str, color_rgba, state, geometry):
    """A ``foxglove.SceneUpdate`` channel of the actuator's backbone from a state series with
    ``length_m`` (truth or estimate), at :data:`VISUAL_RATE_HZ`."""
    from spa.io import logs
    from models import pcc

    keep = _visual_samples(state.sample_time_s)
    q = pcc.q_from_lengths(state.fields["length_m"][keep], geometry)
    arc = pcc.arc_points(q, geometry, ARC_POINTS)
    series = logs.arc_scene_update(state.sample_time_s[keep], arc, entity_id, "base", color_rgba)
    return logs.Channel(topic, "foxglove.SceneUpdate", series)


def tip_transform_channel(state, geometry):
    """``/tf``: base_T_tip (PCC end, Eq. 12) from a state series with ``length_m``, at the visual rate."""
    from spa.io import logs
    from models import orientation, pcc

    keep = _visual_samples(state.sample_time_s)
    base_r_tip, base_p_tip = pcc.tip_pose(pcc.q_from_lengths(state.fields["length_m"][keep], geometry))
    series = logs.frame_transforms(state.sample_time_s[keep], base_p_tip, orientation.quat_from_matrix(base_r_tip),
                                   "base", "tip")
    return logs.Channel("/tf", "foxglove.FrameTransform", series)


# --- subcommands ------------------------------------------------------------------------------------


def _write_run_log(output, run, metadata, extra: dict | None = None):
    """Write the twin's run (``models.twin.bench.BenchRun``) as ``spa simulate`` does, plus ``extra``
    channels (topic -> Series); returns the channels written."""
    import tomli_w

    from spa.io import logs

    channels = [logs.Channel(topic, logs.schema_for_topic(topic), series)
                for topic, series in (run.channels | (extra or {})).items()]
    truth = run.channels["/truth/state"]
    channels += [arc_channel("/visual/actuator", "actuator", TRUTH_RGBA, truth, run.truth_params.geometry),
                 tip_transform_channel(truth, run.truth_params.geometry)]
    attachments = {"params.toml": tomli_w.dumps(run.nominal_params.to_dict()).encode(),
                   "truth_params.toml": tomli_w.dumps(run.truth_params.to_dict()).encode(),
                   "scenario.toml": run.scenario_toml.encode()}
    logs.write_log(output, channels, metadata, attachments)
    return channels


def _simulate(args: argparse.Namespace) -> int:
    from spa.io import logs
    from models.twin import bench
    from models import params as model_params

    nominal = model_params.load(args.params)
    if args.model_equals_truth:
        nominal = bench.with_model_equals_truth(nominal)
    output = args.output or f"{Path(args.scenario).stem}.mcap"
    with _progress_bar("simulating") as progress:
        run = bench.simulate(args.scenario, nominal, args.seed, args.duration, progress=progress)
    channels = _write_run_log(output, run, logs.provenance(
        "spa simulate", scenario=run.scenario.name, seed=run.seed, duration_s=run.duration_s,
        model_equals_truth=str(args.model_equals_truth).lower()))
    count = sum(len(c.series) for c in channels)
    print(f"wrote {output}: {run.duration_s:g} s simulated, {count} messages")
    return 0


def _control(args: argparse.Namespace) -> int:
    import warnings

    import numpy as np

    from controllers import experiment, loop
    from models import params as model_params
    from spa.io import logs

    _positive("--duration", args.duration, "s")
    if args.feedback == "ekf":
        raise UsageError("--feedback ekf: the EKF (estimation/baselines/ekf.py) filters a whole log in sample-time "
                         "order and cannot yet be stepped online; use truth, static or fixed-lag")
    nominal = model_params.load(args.params)
    output = args.output or f"{Path(args.scenario).stem}.{args.feedback}.mcap"
    with _progress_bar(f"control ({args.feedback})") as progress, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        run = loop.run_loop(args.scenario, nominal, args.seed, args.feedback, args.pressure_controller, args.duration,
                            progress=progress)
    for w in caught:
        _warn(str(w.message))
    ticks = run.tick_ms
    timing = {} if not ticks.size else {"tick_ms_median": f"{np.median(ticks):.3f}",
                                        "tick_ms_p99": f"{np.percentile(ticks, 99):.3f}"}
    bench_run = run.plant.run()
    metadata = logs.provenance("spa control", scenario=bench_run.scenario.name, seed=bench_run.seed,
                               duration_s=bench_run.duration_s, feedback=args.feedback,
                               pressure_controller=run.pressure_controller, deadline_misses=run.deadline_misses,
                               **timing)
    channels = _write_run_log(output, bench_run, metadata, experiment.control_channels(run, nominal))
    count = sum(len(c.series) for c in channels)
    timing_text = "" if not ticks.size else (f"; feedback ticks: median {timing['tick_ms_median']} ms, p99 "
                                             f"{timing['tick_ms_p99']} ms, {run.deadline_misses} deadline misses")
    print(f"wrote {output}: {bench_run.duration_s:g} s closed loop ({args.feedback} feedback, "
          f"{run.pressure_controller} pressure control), {count} messages{timing_text}")
    return 0


def _inspect(args: argparse.Namespace) -> int:
    from spa.io import logs

    summary = logs.summarize(read_log(args.file))
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def format_summary(summary: dict) -> str:
    """The human-readable form of :func:`spa.io.logs.summarize`."""

    def num(value, scale=1.0, digits=1) -> str:
        return "-" if value is None else f"{value * scale:.{digits}f}"

    header = ("channel", "schema", "count", "rate Hz", "first s", "last s", "max gap ms", "latency ms med/max",
              "non-mono", "dup", "NaN")
    rows = [header]
    for topic, c in summary["channels"].items():
        rows.append((topic, c["schema"], str(c["count"]), num(c["rate_hz"]), num(c["first_sample_time_s"], digits=3),
                     num(c["last_sample_time_s"], digits=3), num(c["largest_gap_s"], 1e3),
                     f"{num(c['latency_median_s'], 1e3)}/{num(c['latency_max_s'], 1e3)}",
                     num(c["non_monotonic"], digits=0), num(c["duplicated"], digits=0), num(c["nan_samples"], digits=0)))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = [f"{summary['path']}: {summary['file_size_bytes'] / 1e6:.2f} MB, {summary['message_count']} messages, "
             f"{len(summary['channels'])} channels", ""]
    for row in rows:
        cells = [cell.ljust(w) if i < 2 else cell.rjust(w) for i, (cell, w) in enumerate(zip(row, widths))]
        lines.append("  ".join(cells).rstrip())
    lines.append("")
    for name, record in summary["metadata"].items():
        lines.append(f"metadata {name}: " + ", ".join(f"{k}={v}" for k, v in record.items()))
    attachments = ", ".join(f"{name} ({size} bytes)" for name, size in summary["attachments"].items())
    lines.append(f"attachments: {attachments or 'none'}")
    if summary["damage"]:
        lines.append(f"damage: {summary['damage']}")
    return "\n".join(lines)


# --- spa smooth -------------------------------------------------------------------------------------


def _smoothing_params(log, given, args: argparse.Namespace, methods: tuple[str, ...]):
    """The estimators' parameters and their source: ``--params``, else the log's ``params.toml``, else
    the defaults (with a warning); ``--rate`` and ``--lag`` laid over them."""
    from models import params as model_params

    if given is not None:
        params, source = given, str(args.params)
    elif "params.toml" in log.attachments:
        params, source = log.params(), "the log's params.toml"
    else:
        _warn(f"{log.path}: the log has no params.toml attachment; using the default parameters")
        params, source = model_params.default(), "defaults"
    est = params.estimator
    est = dataclasses.replace(est, rate_hz=args.rate or est.rate_hz, lag_s=args.lag or est.lag_s)
    if "fixed-lag" in methods and not est.lag_s > 2.0 / est.rate_hz:
        raise UsageError(f"the fixed-lag window ({est.lag_s:g} s) must exceed two grid steps "
                         f"({2.0 / est.rate_hz:g} s at {est.rate_hz:g} Hz)")
    return params.replace(estimator=est), source


def _check_imu(meas, method: str, methods: tuple[str, ...]) -> tuple[str, ...]:
    """The methods that can run on ``meas``: without an IMU the static inverse model cannot (an error
    if asked for by name, skipped with ``all``); warn when the estimate is degraded."""
    from estimation.factors.graph import MeasurementError

    if meas.has("imu"):
        return methods
    if method.startswith("static"):
        raise MeasurementError(f"{method}: the static inverse model needs /imu/orientation samples; the log has none")
    runnable = tuple(m for m in methods if not m.startswith("static"))
    skipped = "; the static inverse methods are skipped" if runnable != methods else ""
    if meas.has("gyro"):
        _warn(f"the log has no /imu/orientation samples: no absolute tilt, the bending rests on the pressures, "
              f"the dynamics and the gyro's rates{skipped}")
    else:
        _warn(f"the log has no IMU samples (/imu/orientation, /imu/gyro): the estimate is degraded to pressure + "
              f"dynamics (lengths from the stiffness curve, no bending information){skipped}")
    return runnable


def _estimate(method: str, log, meas, params, imu_model: str, progress):
    """Run one method: its Estimate and what the ``spa`` metadata record says about the run."""
    if method == "batch":
        from estimation.solvers.smoother import SmootherOptions, smooth

        est, reports = smooth(meas, params, SmootherOptions(imu_model=imu_model), progress)
        return est, {"batch_iterations": ",".join(str(r.iterations) for r in reports)}
    if method == "ekf":
        from estimation.baselines.ekf import ekf

        return ekf(meas, params, progress), {}
    if method == "fixed-lag":
        from estimation.online.fixed_lag import replay

        est = replay(log.channels, params, imu_model=imu_model, progress=progress)
        return est, {"fixed_lag_rebuilds": str(int(est.extra["rebuilds"][-1]))}
    from estimation.baselines.static import static_inverse

    return static_inverse(meas, params, "pressure" if method == "static" else "neutral-axis"), {}


def _history(metadata: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    """The input's metadata for a derived file: ``spa`` (who wrote the input) becomes ``spa.1``,
    ``spa.N`` becomes ``spa.N+1``, other records are unchanged; the new ``spa`` record is the caller's."""
    out = {}
    for name, record in metadata.items():
        match = re.fullmatch(r"spa(?:\.(\d+))?", name)
        out[f"spa.{int(match.group(1) or 0) + 1}" if match else name] = record
    return out


def _smooth(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from spa.io import logs
    from spa.bench import estimate_channel
    from estimation.estimate import topic
    from estimation.factors.graph import TOPICS, Measurements
    from models import params as model_params

    _positive("--rate", args.rate, "Hz")
    _positive("--lag", args.lag, "s")
    methods = SMOOTH_METHODS if args.method == "all" else (args.method,)
    log_path = Path(args.log)
    output = Path(args.output) if args.output else log_path.with_name(f"{log_path.stem}.est.mcap")
    if output.resolve() == log_path.resolve():
        raise UsageError(f"{output}: the output would overwrite the input log; choose another -o")
    given = model_params.load(args.params) if args.params else None
    log = read_log(log_path)
    params, params_source = _smoothing_params(log, given, args, methods)
    meas = Measurements.from_channels(log.channels, params)
    for kind, rej in meas.rejected.items():
        if rej.total:
            impossible = (f"{rej.implausible} physically impossible, " if rej.implausible else "") + (
                f"{rej.out_of_span} outside the log's time span, " if rej.out_of_span else "")
            _warn(f"{TOPICS[kind]}: {rej.total} samples rejected ({rej.nan} NaN, {impossible}{rej.duplicate} "
                  f"duplicated, {rej.out_of_order} out of order)")
    methods = _check_imu(meas, args.method, methods)

    t_first, t_last = meas.time_span()
    record = {"input": str(log_path), "methods": ",".join(methods), "rate_hz": params.estimator.rate_hz,
              "lag_s": params.estimator.lag_s, "imu_model": args.imu_model, "params": params_source}
    record |= {f"rejected {TOPICS[kind]}": f"nan={r.nan} implausible={r.implausible} out_of_span={r.out_of_span} "
                                           f"duplicate={r.duplicate} out_of_order={r.out_of_order}"
               for kind, r in meas.rejected.items()}
    estimates = []
    for method in methods:
        start = time.perf_counter()
        with _progress_bar(method) as progress:
            est, info = _estimate(method, log, meas, params, args.imu_model, progress)
        wall_s = time.perf_counter() - start
        estimates.append(est)
        record |= info | {f"{method}_time_s": f"{wall_s:.3f}"}
        print(f"{method}: {len(est)} samples over {t_last - t_first:.1f} s in {wall_s:.2f} s "
              f"({(t_last - t_first) / wall_s:.1f}x real time)")

    for method in methods:
        if topic(method) in log.channels:
            _warn(f"{method}: the input's {topic(method)} is replaced by the new estimate")
    new_topics = {topic(m) for m in methods} | {f"/visual/estimate/{m}" for m in methods}
    channels = []
    for name, series in log.channels.items():
        schema = log.schemas[name]
        if name in new_topics:
            continue
        if schema not in logs.SCHEMAS:
            _warn(f"{name}: schema {schema!r} is not one spa can write; the channel is not copied")
        else:
            channels.append(logs.Channel(name, schema, series))
    for est in estimates:
        channel = estimate_channel(est, params)
        channels += [channel, arc_channel(f"/visual/estimate/{est.method}", est.method, ESTIMATE_RGBA[est.method],
                                          channel.series, params.geometry)]
    metadata = _history(log.metadata) | logs.provenance("spa smooth", **record)
    count = sum(len(c.series) for c in channels)
    with tqdm(total=count, desc="writing", unit="msg", unit_scale=True, disable=None, leave=False) as bar:
        logs.write_log(output, channels, metadata, log.attachments, progress=bar.update)
    print(f"wrote {output}: {count} messages, {len(channels)} channels")
    return 0


# --- spa evaluate -----------------------------------------------------------------------------------


def _first_channel(files, name: str):
    """The channel ``name`` of the first log that has samples on it, else None."""
    return next((f.channels[name] for f in files if name in f.channels and len(f.channels[name])), None)


def _run_title(files) -> str:
    """What was run, from the newest ``spa``/``spa.N`` metadata record that names a scenario."""
    for log in files:
        names = sorted((n for n in log.metadata if re.fullmatch(r"spa(\.\d+)?", n)), key=lambda n: int(n[4:] or 0))
        for name in names:
            rec = log.metadata[name]
            if "scenario" in rec:
                return f"{rec['scenario']}, {rec.get('duration_s', '?')} s, seed {rec.get('seed', '?')}"
    return Path(files[0].path).name


def _evaluate(args: argparse.Namespace) -> int:
    from estimation.evaluation import metrics as ev
    from estimation.estimate import Estimate
    from models import params as model_params

    _positive("--max-dt", args.max_dt, "s")
    if args.camera_latency is not None and not math.isfinite(args.camera_latency):
        raise UsageError(f"--camera-latency must be a finite number of seconds, got {args.camera_latency:g}")
    given = {"max_time_difference_s": args.max_dt, "camera_latency_s": args.camera_latency}
    options = ev.EvaluateOptions(**{k: v for k, v in given.items() if v is not None})
    wanted = None
    if args.methods is not None:
        wanted = [m.strip() for m in args.methods.split(",") if m.strip()]
        if not wanted:
            raise UsageError("--methods needs at least one method name, e.g. --methods batch,fixed-lag")
    params = model_params.load(args.params) if args.params else None
    files = [read_log(path) for path in (args.log, *args.estimates)]

    estimates, source = {}, {}
    for log in files:
        for name, series in log.channels.items():
            match = re.fullmatch(r"/estimate/(.+)/state", name)
            if match is None:
                continue
            method = match.group(1)
            if method in estimates:
                _warn(f"{method}: the estimate in {log.path} replaces the one in {source[method]}")
            estimates[method], source[method] = Estimate.from_series(method, series), log.path
    if not estimates:
        raise UsageError(f"no /estimate/<method>/state channel in {', '.join(f.path for f in files)}: "
                         "run spa smooth first")
    if wanted is not None:
        missing = [m for m in wanted if m not in estimates]
        if missing:
            raise UsageError(f"--methods: no estimate of {missing[0]!r} (found: {', '.join(estimates)})")
        estimates = {m: estimates[m] for m in wanted}
    if params is None:
        with_params = next((f for f in files if "params.toml" in f.attachments), None)
        if with_params is None:
            _warn("no params.toml attachment in the logs; using the default parameters")
        params = with_params.params() if with_params else model_params.default()

    camera, truth = _first_channel(files, "/camera/marker"), _first_channel(files, "/truth/state")
    result = ev.evaluate(camera, truth, list(estimates.values()), params, options)
    control = _control_section(files)
    if control is not None:
        result["control"] = control
    plot_dir = Path(args.plots) if args.plots else Path(args.report).parent if args.report else None
    plots = ev.write_plots(result, camera, truth, list(estimates.values()), params, plot_dir) if plot_dir else []
    if args.report:
        ev.write_report(result, args.report, plots, title=f"Estimation accuracy: {_run_title(files)}")
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(ev.format_table(result))
    if control is not None:
        from controllers.experiment import format_control

        print("\n" + format_control(control, control.get("pressure_controller")))
    if plots:
        print(f"\nwrote {len(plots)} plots to {plot_dir}")
    if args.report:
        print(f"wrote the report {args.report}")
    return 0


def _control_section(files) -> dict | None:
    """The ``"control"`` section of a ``spa control`` log (controllers/experiment.py), else None."""
    from controllers import experiment

    log = next((f for f in files if experiment.REFERENCE_TOPIC in f.channels), None)
    if log is None:
        return None
    record = log.metadata.get("spa", {})
    channels = {name: series for f in reversed(files) for name, series in f.channels.items()}
    section = experiment.control_section(channels, record.get("feedback", "unknown"))
    return section | {"pressure_controller": record.get("pressure_controller")}


# --- spa bench --------------------------------------------------------------------------------------


def _identify(args: argparse.Namespace) -> int:
    """``spa identify``: the IMU mounting (Eq. 48) from a log, written into a parameter file."""
    import numpy as np
    import tomli_w

    from estimation.factors.graph import Measurements
    from estimation.identify.mounting import identify_mounting
    from models import params as model_params

    log_path, output = Path(args.log), Path(args.output)
    given = model_params.load(args.params) if args.params else None
    log = read_log(log_path)
    params, source = _smoothing_params(log, given, args, ())
    with _progress_bar("identify") as progress:
        result = identify_mounting(Measurements.from_channels(log.channels, params), params, progress)
    text = (f"# spa identify {log_path} (parameters: {source})\n"
            f"# IMU mounting corrected by {np.round(result.mounting_correction_deg, 3).tolist()} deg "
            f"(rotation vector, IMU frame)\n" + tomli_w.dumps(result.params.to_dict()))
    try:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(text)
    except OSError as exc:
        raise UsageError(f"cannot write {output}: {exc.strerror}") from None
    print(f"wrote {output}: imu_mounting_rpy_deg = {np.round(result.mounting_rpy_deg, 3).tolist()} "
          f"(was {list(params.geometry.imu_mounting_rpy_deg)})")
    return 0


def _bench(args: argparse.Namespace) -> int:
    import itertools

    from tqdm import tqdm

    from spa import bench as benchmark

    durations = dict(benchmark.QUICK if args.quick else benchmark.FULL)
    for key, value in (("twin_s", args.twin_duration), ("offline_s", args.offline_duration),
                       ("online_s", args.online_duration)):
        if value is not None:
            durations[key] = value
    done = itertools.count()
    with tqdm(total=6, desc="bench", unit="stage", disable=None, leave=False) as bar:
        def stage(name: str) -> None:
            bar.n = next(done)
            bar.set_description(name)

        result = benchmark.run(**durations, seed=args.seed, progress=stage)
    print(json.dumps(result, indent=2) if args.json else benchmark.format_result(result))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="spa", description="State estimation for soft pneumatic actuators.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = commands.add_parser("simulate", help="run the digital twin on a scenario and write an MCAP log")
    p.add_argument("scenario", metavar="SCENARIO", help="built-in scenario name or scenario TOML file")
    p.add_argument("-o", "--output", metavar="FILE", help="output log (default: <scenario>.mcap)")
    p.add_argument("--params", metavar="FILE", help="nominal parameters TOML, laid over the defaults")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default: 0)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the scenario's)")
    p.add_argument("--model-equals-truth", action="store_true",
                   help="the twin's truth uses exactly the nominal parameters and the estimator's physics")
    p.set_defaults(run=_simulate)

    p = commands.add_parser("control", help="run a closed-loop scenario on the twin with the controllers of "
                                            "Fig. 1 (SMC/PI pressure, PID length) and write an MCAP log")
    p.add_argument("scenario", metavar="SCENARIO", help="closed-loop scenario: built-in name or scenario TOML file")
    p.add_argument("--feedback", required=True, choices=("truth", "static", "fixed-lag", "ekf"),
                   help="what the controllers see: the twin's truth, the static inverse model on the IMU, or the "
                        "fixed-lag estimator")
    p.add_argument("--pressure-controller", choices=("smc", "pi"),
                   help="pressure loop (default: the scenario's controller, the SMC under the length PIDs)")
    p.add_argument("-o", "--output", metavar="FILE", help="output log (default: <scenario>.<feedback>.mcap)")
    p.add_argument("--params", metavar="P", help="nominal parameters TOML, laid over the defaults")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (default: 0)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds (default: the scenario's)")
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
    p.set_defaults(run=_smooth)

    p = commands.add_parser("evaluate", help="marker error of estimates against the camera (and the twin's truth)")
    p.add_argument("log", metavar="LOG", help="MCAP log with /camera/marker (and /truth/state)")
    p.add_argument("estimates", nargs="*", metavar="ESTIMATE_FILES",
                   help="more logs with /estimate/<method>/state channels (a later file's method wins)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plots", metavar="DIR", help="write PNG plots to DIR")
    p.add_argument("--report", metavar="FILE.md", help="write a markdown report (plots in DIR, else next to it)")
    p.add_argument("--max-dt", type=float, metavar="S",
                   help="a camera sample is compared only if an estimate sample lies within S (default 0.02)")
    p.add_argument("--camera-latency", type=float, metavar="S",
                   help="subtracted from the camera sample times before association (default 0)")
    p.add_argument("--methods", metavar="A,B", help="evaluate only these methods (comma-separated)")
    p.add_argument("--params", metavar="P", help="parameters TOML for the marker geometry (default: the log's)")
    p.set_defaults(run=_evaluate)

    p = commands.add_parser("identify", help="identify the IMU mounting (Eq. 48) from a log; write a parameter file")
    p.add_argument("log", metavar="LOG", help="MCAP log with /bench/pressure, /imu/orientation and /imu/gyro")
    p.add_argument("-o", "--output", metavar="FILE", required=True, help="parameter TOML to write")
    p.add_argument("--params", metavar="P", help="parameters TOML laid over the defaults (default: the log's)")
    p.set_defaults(run=_identify, rate=None, lag=None)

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
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print("spa: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `spa inspect run.mcap | head`: stop quietly
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    except Exception as exc:
        if not is_user_error(exc):
            raise
        message = " ".join(str(exc).split()) or type(exc).__name__
        print(f"spa: error: {message}", file=sys.stderr)
        return 2
