"""One library function per ``spa`` command: what a command does, for a Python user in three lines.

    from spa import pipeline
    result = pipeline.smooth("run.mcap", pipeline.SmoothOptions(methods=("batch", "ekf")))
    print(result.estimates["batch"].length_m, result.output)

Each function takes plain arguments (paths, :class:`~models.params.Params`, an options dataclass) and
returns a result dataclass; ``to_dict()`` gives the JSON the README documents for the command.
``spa.cli`` only parses the command line and prints. Bad input raises a
:class:`~models.errors.SpaError` (one line); what the user should know but that does not stop the run
is a :class:`SpaWarning` (``warnings.warn``). ``progress(stage, fraction_done)`` is called as work
proceeds (``fraction_done`` in [0, 1]).

No lost data: no command writes over one of its inputs (:func:`check_outputs`: the same file by
``os.path.samefile``, so symlinks and hard links count); a report is written atomically and only over
a previous report of ``spa evaluate`` (or with ``force``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import math
import os
import re
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from models.errors import SpaError

Progress = Callable[[str, float], None]

#: The methods of ``spa smooth`` (``all`` runs them in this order) and their colours in Foxglove.
SMOOTH_METHODS = ("static", "static-eq47", "ekf", "fixed-lag", "batch")
ESTIMATE_RGBA = {"static": (0.84, 0.15, 0.16, 0.9), "static-eq47": (1.0, 0.5, 0.05, 0.9),
                 "ekf": (0.58, 0.40, 0.74, 0.9), "fixed-lag": (0.12, 0.47, 0.71, 0.9), "batch": (0.0, 0.8, 0.9, 0.9)}
VISUAL_RATE_HZ = 50.0
ARC_POINTS = 16
TRUTH_RGBA = (0.2, 0.7, 0.3, 1.0)

#: Memory a simulation needs per simulated second [bytes]: the channel arrays of validation-sine are
#: 0.2 MB/s (measured, 40 s run); five times that for the twin's working arrays and the writer's copies.
SIMULATE_BYTES_PER_S = 1.0e6
#: The warm-up (numba kernels compiled or loaded from their cache) runs each method on this much data.
WARMUP_S = 1.0
#: A smoothing run needs at least this many grid states.
MIN_GRID_STATES = 10

if TYPE_CHECKING:
    import numpy as np

    from estimation.factors.graph import Grid
    from models.params import Params


class UsageError(SpaError):
    """Bad input that argparse cannot see (an option's range, an output that is an input): one line."""


class SpaWarning(UserWarning):
    """Something the user should know that does not stop the command (``spa: warning: ...``)."""


def warn(message: str) -> None:
    warnings.warn(message, SpaWarning, stacklevel=2)


def no_progress(stage: str, fraction: float) -> None:
    """The default ``progress`` of every command (spa/identification.py's too): nothing."""


# --- no lost data -----------------------------------------------------------------------------------


def check_outputs(outputs: dict[str, str | Path | None], inputs: dict[str, str | Path | None]) -> None:
    """Refuse an output that is one of the inputs (same file by ``os.path.samefile``: symlinks and hard
    links included). ``outputs`` and ``inputs`` map what the user called them (``-o``, ``--params``) to paths."""
    for out_name, out in outputs.items():
        if out is None or not os.path.exists(out):
            continue
        for in_name, src in inputs.items():
            if src is not None and os.path.exists(src) and os.path.samefile(out, src):
                raise UsageError(f"{out}: {out_name} is the same file as the input {in_name} ({src}); "
                                 f"choose another {out_name}")


def _write_text(path: Path, text: str) -> None:
    """Write ``text`` atomically (:func:`spa.io.writer.write_file`); a UsageError (one line) if it cannot."""
    from spa.io.writer import write_file

    try:
        write_file(path, text.encode("utf-8"))
    except OSError as exc:
        raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None


write_text = _write_text  # the same for the commands' own modules (spa/identification.py)


def read_input(path):
    """``spa.io.read_log`` of a command's input; a salvaged log warns what was salvaged (every command's
    read-and-warn: spa/identification.py and spa/exchange.py read through it too)."""
    from spa.io import read_log

    log = read_log(path)
    if log.damage:
        warn(log.damage)
    return log


def _load_params(path):
    from models import params as model_params

    return model_params.load(path)


def _params_toml(params) -> bytes:
    import tomli_w

    return tomli_w.dumps(params.to_dict()).encode()


# --- run identity -----------------------------------------------------------------------------------

_SPA_RECORD = re.compile(r"spa(?:\.(\d+))?")


def run_id(scenario_toml: str, seed: int, duration_s: float, params) -> str:
    """The identity of a simulated run: a hash of the scenario, seed, duration and nominal parameters
    (the same inputs give the same id, and the same file)."""
    text = "\n".join([scenario_toml, str(int(seed)), repr(float(duration_s)), _params_toml(params).decode()])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def log_run_id(log) -> str | None:
    """The ``run_id`` of the newest ``spa`` / ``spa.N`` metadata record that has one, else None."""
    names = sorted((n for n in log.metadata if _SPA_RECORD.fullmatch(n)), key=lambda n: int(n[4:] or 0))
    return next((log.metadata[n]["run_id"] for n in names if "run_id" in log.metadata[n]), None)


def history(metadata: dict[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    """The input's metadata for a derived file: ``spa`` (who wrote the input) becomes ``spa.1``,
    ``spa.N`` becomes ``spa.N+1``, other records are unchanged; the new ``spa`` record is the caller's."""
    out = {}
    for name, record in metadata.items():
        match = _SPA_RECORD.fullmatch(name)
        out[f"spa.{int(match.group(1) or 0) + 1}" if match else name] = record
    return out


# --- visuals ----------------------------------------------------------------------------------------


def _visual_samples(sample_time_s, rate_hz: float = VISUAL_RATE_HZ, after_s: float | None = None):
    """Indices of the first sample in each 1/rate_hz slot of sorted sample times (``after_s``: the time
    of the sample before these, whose slot is taken)."""
    import numpy as np

    slot = np.floor(np.asarray(sample_time_s) * rate_hz + 1e-9).astype(np.int64)
    first = True if after_s is None else bool(slot.size) and slot[0] != math.floor(after_s * rate_hz + 1e-9)
    return np.flatnonzero(np.r_[first, slot[1:] != slot[:-1]][:slot.size])


def arc_channel(topic: str, entity_id: str, color_rgba, state, geometry, after_s: float | None = None):
    """A ``foxglove.SceneUpdate`` channel of the actuator's backbone from a state series with
    ``length_m`` (truth or estimate), at :data:`VISUAL_RATE_HZ` (``after_s``: as in a series that
    continues one whose last sample was at ``after_s``)."""
    from models import pcc
    from spa.io import Channel, arc_scene_update

    keep = _visual_samples(state.sample_time_s, after_s=after_s)
    q = pcc.q_from_lengths(state.fields["length_m"][keep], geometry)
    arc = pcc.arc_points(q, geometry, ARC_POINTS)
    return Channel(topic, "foxglove.SceneUpdate", arc_scene_update(state.sample_time_s[keep], arc, entity_id, "base",
                                                                   color_rgba))


def tip_transform_channel(state, geometry, child: str = "tip", topic: str = "/tf", after_s: float | None = None):
    """``topic``: base_T_``child`` (the PCC end, Eq. 12) from a state series with ``length_m`` (the truth's
    ``tip`` on ``/tf``, an estimate's ``<method>/tip``), at the visual rate (``after_s`` as in
    :func:`arc_channel`)."""
    from models import orientation, pcc
    from spa.io import Channel, frame_transforms

    keep = _visual_samples(state.sample_time_s, after_s=after_s)
    base_r_tip, base_p_tip = pcc.tip_pose(pcc.q_from_lengths(state.fields["length_m"][keep], geometry))
    series = frame_transforms(state.sample_time_s[keep], base_p_tip, orientation.quat_from_matrix(base_r_tip),
                              "base", child)
    return Channel(topic, "foxglove.FrameTransform", series)


def estimate_visual_channels(method: str, series, geometry, after_s: float | None = None) -> list:
    """An estimate's drawing, at the visual rate (``after_s`` as in :func:`arc_channel`): its backbone
    ``/visual/estimate/<method>`` and its frame ``/estimate/<method>/tf`` (base -> ``<method>/tip``)."""
    return [arc_channel(f"/visual/estimate/{method}", method, ESTIMATE_RGBA[method], series, geometry, after_s),
            tip_transform_channel(series, geometry, f"{method}/tip", f"/estimate/{method}/tf", after_s)]


def estimate_visual_topics(method: str) -> list[tuple[str, str]]:
    """The channels of :func:`estimate_visual_channels`: (topic, schema)."""
    return [(f"/visual/estimate/{method}", "foxglove.SceneUpdate"),
            (f"/estimate/{method}/tf", "foxglove.FrameTransform")]


#: What :func:`sensor_visual_channels` writes.
SENSOR_VISUALS = {"/visual/camera": "foxglove.SceneUpdate", "/visual/frames/camera": "foxglove.FrameTransform",
                  "/visual/frames/imu": "foxglove.FrameTransform"}
CAMERA_RGBA = (1.0, 1.0, 1.0, 0.9)


def sensor_visual_channels(channels, geometry) -> list:
    """The sensors in the 3D scene (a bench log has no truth to draw), one message per sample of the log's
    ``channels`` (topic -> Series): ``/visual/camera``, the camera's marker as a sphere in frame ``camera``,
    with ``/visual/frames/camera``, base -> ``camera`` (Eq. 45: cam_R_0 = I, the base at ``(0, 0, d_top)`` in
    the camera frame); ``/visual/frames/imu``, base -> ``imu``: the measured world_R_imu (its world's z is up
    as the base's, its heading is the fusion's), drawn at the tip's rest position (0, 0, l0) as the IMU
    measures no position."""
    import numpy as np

    from models.series import Series
    from spa.io import Channel, arc_scene_update, frame_transforms

    def frames(source, translation, rotation, child: str):
        n = len(source)
        t = frame_transforms(source.sample_time_s, np.broadcast_to(translation, (n, 3)),
                             np.broadcast_to(rotation, (n, 4)), "base", child)
        return Channel(f"/visual/frames/{child}", SENSOR_VISUALS[f"/visual/frames/{child}"],
                       Series(source.sample_time_s, source.arrival_time_s, t.fields))

    out = []
    camera = channels.get("/camera/marker")
    if camera is not None and len(camera):
        marker = camera.vector("position_m")[:, None, :]
        scene = arc_scene_update(camera.sample_time_s, marker, "camera", "camera", CAMERA_RGBA, marker)
        out += [Channel("/visual/camera", SENSOR_VISUALS["/visual/camera"],
                        Series(camera.sample_time_s, camera.arrival_time_s, scene.fields)),
                frames(camera, [0.0, 0.0, -geometry.camera_top_offset_m], [0.0, 0.0, 0.0, 1.0], "camera")]
    imu = channels.get("/imu/orientation")
    if imu is not None and len(imu):
        out.append(frames(imu, [0.0, 0.0, geometry.l0_m], imu.vector("orientation"), "imu"))
    return out


def estimate_channel(est, params):
    """The ``/estimate/<method>/state`` channel of an :class:`~estimation.estimate.Estimate`."""
    from estimation.estimate import topic
    from spa.io import Channel

    return Channel(topic(est.method), "spa.ChamberEstimate", est.to_series(params))


def estimate_params_name(method: str) -> str:
    """The attachment holding the parameters an estimate was made with."""
    return f"estimate_params.{method}.toml"


# --- spa simulate -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class SimulateResult:
    output: Path
    duration_s: float
    messages: int
    run_id: str


def max_simulate_duration_s() -> float:
    """The longest simulation half this machine's memory holds (:data:`SIMULATE_BYTES_PER_S`)."""
    memory: float
    try:
        memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        memory = 8e9
    return math.floor(memory / 2 / SIMULATE_BYTES_PER_S / 100) * 100


def simulate(scenario: str | Path, output: str | Path | None = None, params_path: str | Path | None = None, *,
             seed: int = 0, duration_s: float | None = None, model_equals_truth: bool = False,
             mechanics: str | None = None, progress: Progress = no_progress) -> SimulateResult:
    """The digital twin on ``scenario`` (a built-in name or a TOML file) -> an MCAP log at ``output``
    (default ``<scenario>.mcap``) with sensors, truth, visuals, ``params.toml``, ``truth_params.toml``,
    ``scenario.toml`` and a ``spa`` metadata record with the run's :func:`run_id`. ``mechanics`` overrides
    ``[twin] mechanics`` ("pcc" or "cosserat")."""
    from models import params as model_params
    from models.twin import bench
    from spa import io as logs

    output = Path(output or f"{Path(scenario).stem}.mcap")
    check_outputs({"-o": output}, {"--params": params_path, "SCENARIO": scenario})
    limit_s = max_simulate_duration_s()
    if duration_s is not None and not (math.isfinite(duration_s) and 0 < duration_s <= limit_s):
        raise UsageError(f"--duration must be in (0, {limit_s:g}] s (the memory of this machine at "
                         f"~{SIMULATE_BYTES_PER_S / 1e6:g} MB per simulated second), got {duration_s:g}")
    nominal = model_params.load(params_path)
    if mechanics is not None:  # --mechanics: the twin's truth mechanics over the parameter file's
        nominal = nominal.replace(twin=dataclasses.replace(nominal.twin, mechanics=mechanics))
    if model_equals_truth:
        nominal = bench.with_model_equals_truth(nominal)
    run = bench.simulate(scenario, nominal, seed, duration_s, progress=lambda done: progress("simulating", done))
    identity = run_id(run.scenario_toml, run.seed, run.duration_s, run.nominal_params)
    metadata = logs.provenance("spa simulate", scenario=run.scenario.name, seed=run.seed, duration_s=run.duration_s,
                               model_equals_truth=str(model_equals_truth).lower(), run_id=identity)
    messages = _write_twin_log(output, run, metadata)
    return SimulateResult(output, run.duration_s, messages, identity)


def known_schema(topic: str) -> str:
    """The schema of a well-known ``topic`` (:func:`spa.io.schema_for_topic`); a ValueError for any other."""
    from spa import io as logs

    schema = logs.schema_for_topic(topic)
    if schema is None:
        raise ValueError(f"{topic}: not a well-known topic, so no schema to write it with")
    return schema


def _write_twin_log(output: Path, run, metadata: dict, extra: dict | None = None) -> int:
    """A twin run (``models.twin.bench.BenchRun``) as ``spa simulate`` writes it, plus the ``extra``
    channels (topic -> Series); returns the number of messages."""
    from spa import io as logs

    channels = [logs.Channel(topic, known_schema(topic), series)
                for topic, series in (run.channels | (extra or {})).items()]
    truth = run.channels["/truth/state"]
    channels += [arc_channel("/visual/actuator", "actuator", TRUTH_RGBA, truth, run.truth_params.geometry),
                 tip_transform_channel(truth, run.truth_params.geometry)]
    attachments = {"params.toml": _params_toml(run.nominal_params), "truth_params.toml": _params_toml(run.truth_params),
                   "scenario.toml": run.scenario_toml.encode()}
    logs.write_log(output, channels, metadata, attachments)
    return sum(len(c.series) for c in channels)


# --- spa control ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ControlResult:
    output: Path
    duration_s: float
    messages: int
    feedback: str
    pressure_controller: str
    tick_ms: dict | None  # the feedback ticks' compute time: median, p99, max [ms] (None for truth feedback)
    deadline_misses: int
    run_id: str

    def to_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(self).items()}


def control(scenario: str | Path, feedback: str, output: str | Path | None = None,
            params_path: str | Path | None = None, *, pressure_controller: str | None = None, seed: int = 0,
            duration_s: float | None = None, tick_cost_s: float | None = None, live_port: int | None = None,
            progress: Progress = no_progress) -> ControlResult:
    """The closed loop of Fig. 1 on the twin (controllers/loop.py) for the closed-loop ``scenario`` with
    ``feedback`` ("truth", "static", "fixed-lag", "ekf") -> an MCAP log at ``output`` (default
    ``<scenario>.<feedback>.mcap``) with everything ``simulate`` writes plus ``/control/reference`` and
    ``/estimate/<feedback>/state`` (controllers/experiment.py). ``tick_cost_s``: charge each feedback tick
    this compute time instead of the measured one (a reproducible run). ``live_port``: serve the run's
    channels to Foxglove on this port while it runs (spa/live.py; 0: a free port)."""
    import numpy as np

    from controllers import experiment, loop
    from models import params as model_params
    from spa import io as logs
    from spa import live

    output = Path(output or f"{Path(scenario).stem}.{feedback}.mcap")
    check_outputs({"-o": output}, {"--params": params_path, "SCENARIO": scenario})
    limit_s = max_simulate_duration_s()
    if duration_s is not None and not (math.isfinite(duration_s) and 0 < duration_s <= limit_s):
        raise UsageError(f"--duration must be in (0, {limit_s:g}] s, got {duration_s:g}")
    if tick_cost_s is not None and not (math.isfinite(tick_cost_s) and tick_cost_s >= 0):
        raise UsageError(f"--tick-cost must be >= 0 s, got {tick_cost_s:g}")
    nominal = model_params.load(params_path)
    view = live.loop_view(live_port, nominal, feedback, seed)
    with view as observer, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RuntimeWarning)
        run = loop.run_loop(scenario, nominal, seed, feedback, pressure_controller, duration_s, tick_cost_s,
                            progress=lambda done: progress("closed loop", done), observer=observer)
    for w in caught:
        warn(str(w.message))
    ticks = run.tick_ms
    tick_ms = None if not ticks.size else {"median": float(np.median(ticks)), "p99": float(np.percentile(ticks, 99)),
                                           "max": float(np.max(ticks))}
    twin = run.plant.run()
    identity = run_id(twin.scenario_toml, twin.seed, twin.duration_s, twin.nominal_params)
    timing = {} if tick_ms is None else {"tick_ms_median": f"{tick_ms['median']:.3f}",
                                         "tick_ms_p99": f"{tick_ms['p99']:.3f}"}
    metadata = logs.provenance("spa control", scenario=twin.scenario.name, seed=twin.seed, duration_s=twin.duration_s,
                               feedback=feedback, pressure_controller=run.pressure_controller,
                               tick_cost_s="measured" if tick_cost_s is None else tick_cost_s,
                               deadline_misses=run.deadline_misses, run_id=identity, **timing)
    messages = _write_twin_log(output, twin, metadata, experiment.control_channels(run, nominal))
    return ControlResult(output, twin.duration_s, messages, feedback, run.pressure_controller, tick_ms,
                         run.deadline_misses, identity)


# --- spa inspect ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class InspectResult:
    summary: dict  # spa.io.summarize: the JSON of ``spa inspect --json``

    def to_dict(self) -> dict:
        return self.summary


def inspect(path: str | Path) -> InspectResult:
    """Channels, rates, gaps, latency, metadata and attachments of a log (``spa inspect``), read chunk by
    chunk (:func:`spa.io.summarize_file`); a salvaged log warns."""
    from spa.io import summarize_file

    summary = summarize_file(path)
    if summary["damage"]:
        warn(summary["damage"])
    return InspectResult(summary)


# --- spa smooth -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SmoothOptions:
    """What ``spa smooth`` runs: methods (of :data:`SMOOTH_METHODS`), the grid rate and fixed-lag window
    (None: the parameters'), the IMU factor, whether a failing method stops the others, and the warm-up."""

    methods: tuple[str, ...] = ("batch",)
    rate_hz: float | None = None
    lag_s: float | None = None
    imu_model: str = "tilt"
    keep_going: bool = False  # a method that raises is reported in SmoothResult.failed, the others written
    warm_up: bool = True  # run each method on WARMUP_S of data first, outside the timing
    live_port: int | None = None  # serve the fixed-lag replay to Foxglove on this port (spa/live.py; 0: a free one)
    shape: str = "pcc"  # batch and fixed-lag: "pcc" or "two-piece" (estimation/factors/shape.py); the others stay PCC


@dataclass
class SmoothResult:
    output: Path
    estimates: dict  # method -> Estimate; a streamed run (:func:`smooth`) holds none: read them from ``output``
    wall_s: dict[str, float]  # method -> wall time [s], warm-up excluded
    span_s: float  # of the pressure record
    warmup_s: float  # numba compilation / cache loading, not in wall_s
    rejected: dict[str, dict[str, int]]  # topic -> {"nan", "implausible", "out_of_span", "duplicate", "out_of_order"}
    failed: dict[str, str] = field(default_factory=dict)  # method -> one-line message
    params_source: str = ""
    run_id: str | None = None
    messages: int = 0
    channels: int = 0
    samples: dict[str, int] = field(default_factory=dict)  # method -> estimated states written

    def realtime_factor(self, method: str) -> float:
        return self.span_s / self.wall_s[method]


def smoothing_params(log, params_path, rate_hz: float | None, lag_s: float | None, methods: tuple[str, ...]):
    """The estimators' parameters and their source: ``params_path``, else the log's ``params.toml``,
    else the defaults (with a warning); ``rate_hz`` and ``lag_s`` laid over them, checked."""
    from models import params as model_params

    if params_path is not None:
        params, source = _load_params(params_path), str(params_path)
    elif "params.toml" in log.attachments:
        params, source = log.params(), "the log's params.toml"
    else:
        warn(f"{log.path}: the log has no params.toml attachment; using the default parameters")
        params, source = model_params.default(), "defaults"
    est = params.estimator
    est = dataclasses.replace(est, rate_hz=rate_hz or est.rate_hz, lag_s=lag_s or est.lag_s)
    sensors = params.sensors
    low, high = sensors.imu.orientation_rate_hz, sensors.pressure.rate_hz
    if not low <= est.rate_hz <= high:
        raise UsageError(f"--rate must be in [{low:g}, {high:g}] Hz (the grid must resolve the {low:g} Hz IMU; "
                         f"a step shorter than the {high:g} Hz pressure samples carries no measurement), "
                         f"got {est.rate_hz:g}")
    if "fixed-lag" in methods and not est.lag_s > 2.0 / est.rate_hz:
        raise UsageError(f"--lag must exceed two grid steps (> {2.0 / est.rate_hz:g} s at {est.rate_hz:g} Hz), "
                         f"got {est.lag_s:g} s")
    return params.replace(estimator=est), source


def _copyable(topic: str, series):
    """An input channel as the output can hold it: samples stamped at times the log format cannot
    hold (negative, or past 2^63 ns: only another writer's log has them; the estimators reject them
    as outside the log's span) are left out, with a warning."""
    from spa import io as logs

    series, dropped = logs.writable(series)
    if dropped:
        warn(f"{topic}: {dropped} samples stamped outside the times a log can hold are not copied to the output")
    return series


def _check_samples(totals: dict[str, int], rejected_of: dict, pressure_kept: int, span_s: tuple[float, float],
                   rate_hz: float) -> dict[str, dict[str, int]]:
    """The rejected counts per topic (a warning each); an error where what survives cannot be estimated
    from: a channel that lost most of its samples, or a pressure record shorter than a few grid steps
    (the pressure is checked first: every other channel's span is the pressure's). ``totals``: the
    messages per topic; ``rejected_of``: kind -> :class:`~estimation.factors.graph.Rejected`;
    ``pressure_kept`` and ``span_s``: the cleaned pressure record's samples and first and last time."""
    from estimation.factors.graph import TOPICS

    rejected = {}
    for kind in sorted(rejected_of, key=lambda k: k != "pressure"):
        rej, topic = rejected_of[kind], TOPICS[kind]
        total = totals[topic]
        rejected[topic] = {"nan": rej.nan, "implausible": rej.implausible, "out_of_span": rej.out_of_span,
                           "duplicate": rej.duplicate, "out_of_order": rej.out_of_order}
        if rej.total:
            impossible = (f"{rej.implausible} physically impossible, " if rej.implausible else "") + (
                f"{rej.out_of_span} outside the log's time span, " if rej.out_of_span else "")
            counts = f"{rej.nan} NaN, {impossible}{rej.duplicate} duplicated, {rej.out_of_order} out of order"
            if 2 * rej.total > total:
                raise UsageError(f"{topic}: {rej.total} of {total} samples rejected ({counts}): too few left to "
                                 "estimate from; are the sample times broken?")
            warn(f"{topic}: {rej.total} samples rejected ({counts})")
        if kind == "pressure":
            t_first, t_last = span_s
            states = int((t_last - t_first) * rate_hz) + 1
            if states < MIN_GRID_STATES:
                raise UsageError(f"{topic}: {pressure_kept} usable samples over "
                                 f"{t_last - t_first:g} s give {states} grid states at {rate_hz:g} Hz; "
                                 f"at least {MIN_GRID_STATES} are needed")
    return rejected


def _runnable(has: Callable[[str], bool], methods: tuple[str, ...], named: bool) -> tuple[str, ...]:
    """The methods that can run on measurements with samples of the kinds ``has`` says: without an IMU
    the static inverse model cannot (an error if it was asked for by name, skipped otherwise); warn
    when the estimate is degraded."""
    from estimation.factors.graph import MeasurementError

    if has("imu"):
        return methods
    static = [m for m in methods if m.startswith("static")]
    if static and named:
        raise MeasurementError(f"{static[0]}: the static inverse model needs /imu/orientation samples; "
                               "the log has none")
    runnable = tuple(m for m in methods if not m.startswith("static"))
    skipped = "; the static inverse methods are skipped" if runnable != methods else ""
    if has("gyro"):
        warn(f"the log has no /imu/orientation samples: no absolute tilt, the bending rests on the pressures, "
             f"the dynamics and the gyro's rates{skipped}")
    else:
        warn(f"the log has no IMU samples (/imu/orientation, /imu/gyro): the estimate is degraded to pressure + "
             f"dynamics (lengths from the stiffness curve, no bending information){skipped}")
    return runnable


def _shape_record(shape: str) -> dict[str, str]:
    """The ``spa`` record's entry for a shape beyond PCC (none for PCC: its output is unchanged)."""
    return {} if shape == "pcc" else {"shape": f"{shape} (batch, fixed-lag)"}


def estimate(method: str, channels, meas, params, imu_model: str = "tilt", progress=None, observer=None,
             shape: str = "pcc"):
    """Run one method of :data:`SMOOTH_METHODS`: its Estimate and what the ``spa`` record says about it.
    ``channels`` (the log's, for the fixed-lag replay in arrival order) and ``meas`` (cleaned) are the same data;
    ``observer``: the fixed-lag replay's (a live view); ``shape``: batch's and fixed-lag's (the others: PCC)."""
    if method == "batch":
        from estimation.solvers.smoother import SmootherOptions
        from estimation.solvers.smoother import smooth as batch_smooth

        est, reports = batch_smooth(meas, params, SmootherOptions(imu_model=imu_model, shape=shape), progress)
        return est, {"batch_iterations": ",".join(str(r.iterations) for r in reports)}
    if method == "ekf":
        from estimation.baselines.ekf import ekf

        return ekf(meas, params, progress), {}
    if method == "fixed-lag":
        from estimation.online.fixed_lag import replay

        est = replay(channels, params, imu_model=imu_model, progress=progress, observer=observer, shape=shape)
        return est, {"fixed_lag_rebuilds": str(int(est.extra["rebuilds"][-1]))}
    if method in ("static", "static-eq47"):
        from estimation.baselines.static import static_inverse

        return static_inverse(meas, params, "pressure" if method == "static" else "neutral-axis"), {}
    raise UsageError(f"unknown method {method!r}; expected one of {', '.join(SMOOTH_METHODS)}")


def _warm_up(channels, methods, params, imu_model: str, shape: str = "pcc") -> float:
    """Run each method on the first :data:`WARMUP_S` of the log's ``channels``, so that numba compiles
    its kernels (or loads them from the cache) before the timing; the wall time [s]."""
    from estimation.factors.graph import Measurements

    start = time.perf_counter()
    t0 = min(float(s.arrival_time_s.min()) for s in channels.values() if len(s))
    head = {name: s.select(s.arrival_time_s < t0 + WARMUP_S) for name, s in channels.items()}
    try:
        meas = Measurements.from_channels(head, params)
    except SpaError:  # too little data at the start: the run itself says what is wrong
        return time.perf_counter() - start
    for method in methods:
        try:
            estimate(method, head, meas, params, imu_model, shape=shape)
        except Exception:  # noqa: BLE001 - the timed run raises it again, and reports it
            continue
    return time.perf_counter() - start


def smooth(log_path: str | Path, options: SmoothOptions = SmoothOptions(), output: str | Path | None = None,
           params_path: str | Path | None = None, progress: Progress = no_progress) -> SmoothResult:
    """Estimate the states of a log with each method of ``options``; write them, with everything the log
    held, to ``output`` (default ``<log stem>.est.mcap`` beside it): per method ``/estimate/<method>/state``,
    ``/visual/estimate/<method>`` and the attachment ``estimate_params.<method>.toml`` (the parameters used).
    The input's ``spa`` record becomes ``spa.1``; the new one carries the input's ``run_id``."""
    from estimation.estimate import topic
    from estimation.factors.graph import Measurements
    from spa import io as logs
    from spa import live

    methods = tuple(options.methods)
    unknown = [m for m in methods if m not in SMOOTH_METHODS]
    if not methods or unknown:
        raise UsageError(f"unknown method {unknown[0] if unknown else ''!r}; expected some of "
                         f"{', '.join(SMOOTH_METHODS)}")
    if options.live_port is not None and "fixed-lag" not in methods:
        raise UsageError("--live serves the fixed-lag replay: give --method fixed-lag (or all)")
    for name, value, unit in (("--rate", options.rate_hz, "Hz"), ("--lag", options.lag_s, "s")):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise UsageError(f"{name} must be > 0 {unit}, got {value:g}")
    if options.shape not in ("pcc", "two-piece"):
        raise UsageError(f"unknown shape {options.shape!r}; expected pcc or two-piece")
    if options.shape != "pcc" and options.imu_model != "tilt":
        raise UsageError(f"--shape {options.shape} has the tilt IMU factor only: drop --imu-model {options.imu_model}")
    log_path = Path(log_path)
    output = Path(output) if output else log_path.with_name(f"{log_path.stem}.est.mcap")
    check_outputs({"-o": output}, {"LOG": log_path, "--params": params_path})
    if methods == ("batch",):
        streamed = _smooth_streamed(log_path, options, output, params_path, progress)
        if streamed is not None:
            return streamed
    log = read_input(log_path)
    params, source = smoothing_params(log, params_path, options.rate_hz, options.lag_s, methods)
    meas = Measurements.from_channels(log.channels, params)
    rejected = _check_samples({name: len(series) for name, series in log.channels.items()}, meas.rejected,
                              len(meas.series["pressure"]), meas.time_span(), params.estimator.rate_hz)
    methods = _runnable(meas.has, methods, named=len(methods) == 1)
    t_first, t_last = meas.time_span()
    identity = log_run_id(log)
    warmup_s = _warm_up(log.channels, methods, params, options.imu_model, options.shape) if options.warm_up else 0.0

    record = {"input": str(log_path), "rate_hz": params.estimator.rate_hz, "lag_s": params.estimator.lag_s,
              "imu_model": options.imu_model, "params": source} | _shape_record(options.shape)
    record |= {f"rejected {name}": " ".join(f"{k}={v}" for k, v in counts.items()) for name, counts in rejected.items()}
    estimates, wall_s, failed = {}, {}, {}
    for method in methods:
        start = time.perf_counter()
        view = live.replay_view(options.live_port if method == "fixed-lag" else None, log, params)
        try:
            with view as observer:
                est, info = estimate(method, log.channels, meas, params, options.imu_model,
                                     lambda done, m=method: progress(m, done), observer, options.shape)
        except Exception as exc:  # noqa: BLE001 - with keep_going a failing method must not lose the others
            if not options.keep_going:
                raise
            failed[method] = " ".join(f"{type(exc).__name__}: {exc}".split())
            continue
        wall_s[method] = time.perf_counter() - start
        estimates[method] = est
        record |= info | {f"{method}_time_s": f"{wall_s[method]:.3f}"}
    if not estimates:
        raise SpaError(f"every method failed: {'; '.join(f'{m}: {msg}' for m, msg in failed.items())}")
    record["methods"] = ",".join(estimates)
    if failed:
        record["failed"] = ",".join(failed)
    if identity is not None:
        record["run_id"] = identity

    for method in estimates:
        if topic(method) in log.channels:
            warn(f"{method}: the input's {topic(method)} is replaced by the new estimate")
    new_topics = set(SENSOR_VISUALS) | {t for m in estimates for t, _ in [(topic(m), ""), *estimate_visual_topics(m)]}
    channels = []
    for name, series in log.channels.items():
        schema = log.schemas[name]
        if name in new_topics:
            continue
        if schema not in logs.SCHEMAS:
            warn(f"{name}: schema {schema!r} is not one spa can write; the channel is not copied")
        else:
            channels.append(logs.Channel(name, schema, _copyable(name, series)))
    for method, est in estimates.items():
        channel = estimate_channel(est, params)
        channels += [channel, *estimate_visual_channels(method, channel.series, params.geometry)]
    channels += sensor_visual_channels(log.channels, params.geometry)
    attachments = dict(log.attachments) | {estimate_params_name(m): _params_toml(params) for m in estimates}
    metadata = history(log.metadata) | logs.provenance("spa smooth", **record)
    count = sum(len(c.series) for c in channels)
    written = [0]

    def wrote(n: int) -> None:
        written[0] += n
        progress("writing", written[0] / count)

    logs.write_log(output, channels, metadata, attachments, progress=wrote)
    return SmoothResult(output, estimates, wall_s, t_last - t_first, warmup_s, rejected, failed, source, identity,
                        count, len(channels), {m: len(est) for m, est in estimates.items()})


#: A streamed chunk is solved once the log has been read this far [s of arrival time] past the last
#: sample time it needs: a sample that arrives later than that after being taken is not in its window.
STREAM_LATENCY_S = 1.0


class _CleanedStream:
    """A log's sensor channels cleaned as they are read, window by window, as
    :meth:`~estimation.factors.graph.Measurements.from_channels` cleans the whole log: the samples
    kept so far (trimmed of those no chunk needs any more), the rejected counts and the messages."""

    def __init__(self, params, span_s: tuple[float, float]):
        import numpy as np

        from estimation.factors.graph import Plausible

        self.plausible, self.span_s = Plausible.from_params(params), span_s
        self.kept: dict = {}  # kind -> Series, the cleaned samples not yet trimmed
        self.rejected: dict = {}  # kind -> Rejected, of the whole log so far
        self.kept_count: dict[str, int] = {}
        self.totals: dict[str, int] = {}  # topic -> messages so far
        self.valve_sum_m2 = np.zeros(3)  # the running sum of the valve commands trimmed (interval_inputs)

    def add(self, channels) -> None:
        from estimation.factors.graph import TOPICS, Rejected, clean
        from spa.io.stream import concat

        for kind, name in TOPICS.items():
            raw = channels.get(name)
            if raw is None:
                continue
            self.totals[name] = self.totals.get(name, 0) + len(raw)
            if not len(raw):
                continue
            before = self.kept.get(kind)
            last = before.select(slice(-1, None)) if before is not None and len(before) else None
            # The last sample kept so far goes first: the duplicate and order checks continue across windows.
            cleaned, rej = clean(kind, raw if last is None else concat([last, raw]), self.plausible, self.span_s)
            new = cleaned if last is None else cleaned.select(slice(1, None))
            total = self.rejected.setdefault(kind, Rejected())
            for reason in dataclasses.fields(Rejected):
                setattr(total, reason.name, getattr(total, reason.name) + getattr(rej, reason.name))
            self.kept_count[kind] = self.kept_count.get(kind, 0) + len(new)
            self.kept[kind] = new if before is None else concat([before, new])

    def has(self, kind: str) -> bool:
        return self.kept_count.get(kind, 0) > 0

    def last_pressure_s(self) -> float | None:
        pressure = self.kept.get("pressure")
        return float(pressure.sample_time_s[-1]) if pressure is not None and len(pressure) else None

    def _first(self, kind: str, t_s: float) -> int:
        """The index of the last sample kept before ``t_s`` (or the first)."""
        import numpy as np

        return max(int(np.searchsorted(self.kept[kind].sample_time_s, t_s)) - 1, 0)

    def _valve_sum_to(self, a: int) -> np.ndarray:
        """The running sum of the valve commands before the ``a``-th one kept (summed in order)."""
        import numpy as np

        from estimation.factors.graph import values_of

        if a == 0:
            return self.valve_sum_m2
        u = values_of("valve", self.kept["valve"].select(slice(0, a)))
        return np.cumsum(np.vstack([self.valve_sum_m2, u]), axis=0)[-1]

    def window(self, t_from_s: float, t_to_s: float):
        """The Measurements of the samples in [t_from_s, t_to_s] and one beyond each end, and the
        running sum of the valve commands before the window's (for ``solve_chunk``)."""
        import numpy as np

        from estimation.factors.graph import Measurements

        out, valve_sum = {}, None
        for kind, series in self.kept.items():
            a = self._first(kind, t_from_s)
            out[kind] = series.select(slice(a, int(np.searchsorted(series.sample_time_s, t_to_s, side="right")) + 1))
            if kind == "valve":
                valve_sum = self._valve_sum_to(a)
        return Measurements(out), valve_sum

    def trim(self, t_from_s: float) -> None:
        """Forget the samples before ``t_from_s`` but the last one before it."""
        for kind, series in self.kept.items():
            a = self._first(kind, t_from_s)
            if kind == "valve":
                self.valve_sum_m2 = self._valve_sum_to(a)
            self.kept[kind] = series.select(slice(a, None))


def _log_head(log_path: Path):
    """The log's schemas, metadata and attachments (a LogData without channels) from its summary
    section, or None if it has none that can be read (the whole-log path salvages such a log)."""
    from spa import io as logs
    from spa.io.stream import ChunkStream

    try:
        with ChunkStream(log_path) as stream:
            return logs.LogData(stream.path, {}, dict(stream.schemas), stream.metadata, stream.attachments(), None,
                                stream.file_size_bytes)
    except logs.LogError:
        return None


def _smooth_streamed(log_path: Path, options: SmoothOptions, output: Path, params_path, progress: Progress
                     ) -> SmoothResult | None:
    """:func:`smooth` with the batch method alone, reading, solving and writing the log a smoother chunk
    at a time (:func:`estimation.solvers.smoother.solve_chunk`), so that memory holds a few chunks'
    windows, not the log; the output reads back as the whole-log path writes it. Two passes: the
    usable pressure times first (8 bytes a sample: the log's span, :func:`~estimation.factors.graph.span_of`),
    then the windows. None if the log has no readable summary section."""
    import collections
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from estimation.estimate import topic
    from estimation.factors.graph import TOPICS, GraphBuilder, Plausible, span_of, usable_pressure_times
    from estimation.solvers import smoother
    from spa import io as logs

    log = _log_head(log_path)
    if log is None:
        return None
    params, source = smoothing_params(log, params_path, options.rate_hz, options.lag_s, ("batch",))
    opts = smoother.SmootherOptions(imu_model=options.imu_model, shape=options.shape)
    identity = log_run_id(log)
    warmup_s = 0.0
    if options.warm_up:
        with contextlib.closing(logs.iter_windows(log_path, WARMUP_S)) as head:
            first = next(head, None)
        warmup_s = (_warm_up(first.channels, ("batch",), params, options.imu_model, options.shape)
                    if first is not None else 0.0)

    start = time.perf_counter()
    plausible = Plausible.from_params(params)
    usable_parts = [usable_pressure_times(w.channels[TOPICS["pressure"]], plausible)
                    for w in logs.iter_windows(log_path, opts.chunk_s, topics=[TOPICS["pressure"]])
                    if TOPICS["pressure"] in w.channels]
    usable = np.concatenate(usable_parts or [np.zeros(0)])
    del usable_parts
    span_s = span_of(usable)
    t_begin_s, t_end_s = float(usable.min()), float(usable.max())
    del usable

    method, est_topic = "batch", topic("batch")
    if est_topic in log.schemas:
        warn(f"{method}: the input's {est_topic} is replaced by the new estimate")
    drawn = estimate_visual_topics(method)
    copied = []
    for name, schema in log.schemas.items():
        if name == est_topic or name in dict(drawn) or name in SENSOR_VISUALS:
            continue
        if schema not in logs.SCHEMAS:
            warn(f"{name}: schema {schema!r} is not one spa can write; the channel is not copied")
        else:
            copied.append((name, schema))
    attachments = dict(log.attachments) | {estimate_params_name(method): _params_toml(params)}
    declared = copied + [(est_topic, "spa.ChamberEstimate"), *drawn, *SENSOR_VISUALS.items()]

    cleaned = _CleanedStream(params, span_s)
    grid: Grid | None = None
    reports: list = []
    samples, damage = 0, set()
    after_s = None  # the last estimate time written (the visual's slots continue from it)
    # The chain solver's kernels release the GIL: chunks are solved on every core, one window each in flight.
    # (The two-piece shape's graph runs on GTSAM, whose callbacks hold the GIL: one chunk at a time.)
    workers = 1 if options.shape != "pcc" else max(1, opts.threads or os.cpu_count() or 1)
    pending: collections.deque = collections.deque()

    writer = logs.LogWriter(output, declared, history(log.metadata), attachments)

    def write_done(in_flight: int) -> None:
        """Write the estimates of the chunks solved, in order, until at most ``in_flight`` are pending."""
        nonlocal samples, after_s
        while pending and (len(pending) > in_flight or pending[0].done()):
            est, report = pending.popleft().result()
            reports.append(report)
            series = est.to_series(params)
            writer.add({est_topic: series} | {c.topic: c.series for c in estimate_visual_channels(
                method, series, params.geometry, after_s)})
            samples, after_s = samples + len(est), float(est.t_s[-1])

    def submit_ready(pool, grid: Grid, n_states: int, read_to_s: float, final: bool) -> None:
        """Solve the next chunks whose samples are all read (every one if ``final``)."""
        bounds = smoother.chunk_bounds(n_states, grid.dt_s, opts)
        while len(reports) + len(pending) < len(bounds):
            chunk = bounds[len(reports) + len(pending)]
            t_from, t_to = smoother.chunk_sample_span(chunk, n_states, grid)
            # hi < n_states: the chunk is the same on any longer grid (the log's, once read).
            if not final and not (chunk[1] < n_states and t_to + STREAM_LATENCY_S <= read_to_s):
                return
            meas, valve_sum = cleaned.window(t_from, t_to)
            pending.append(pool.submit(smoother.solve_chunk, meas, params, opts, (grid.t0_s, n_states), chunk,
                                       valve_sum))
            following = len(reports) + len(pending)
            if following < len(bounds):
                cleaned.trim(smoother.chunk_sample_span(bounds[following], n_states, grid)[0])
            write_done(workers)

    try:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for window in logs.iter_windows(log_path, opts.chunk_s):
                if window.damage and window.damage not in damage:
                    damage.add(window.damage)
                    warn(f"{log_path}: {window.damage}")
                writer.add({name: _copyable(name, window.channels[name]) for name, _ in copied
                            if name in window.channels}
                           | {c.topic: c.series for c in sensor_visual_channels(window.channels, params.geometry)})
                cleaned.add(window.channels)
                last_s = cleaned.last_pressure_s()
                if last_s is not None:
                    if grid is None:
                        grid = GraphBuilder(params, float(cleaned.kept["pressure"].sample_time_s[0])).grid
                    submit_ready(pool, grid, grid.states_until(last_s), window.end_s, final=False)
                write_done(workers)
                progress(method, min(1.0, max(0.0, (window.end_s - t_begin_s) / max(t_end_s - t_begin_s, 1e-9))))
            if grid is None:
                span_of(np.zeros(0))  # no pressure sample survived: the error of the whole-log path
                raise AssertionError("span_of raises on a log without usable pressure samples")
            t_first, t_last = grid.t0_s, cleaned.last_pressure_s()
            if t_last is None:
                raise AssertionError("the cleaned pressure record lost its last sample to a trim")
            rejected_of = {kind: cleaned.rejected[kind] for kind in TOPICS if kind in cleaned.rejected}
            rejected = _check_samples(cleaned.totals, rejected_of, cleaned.kept_count["pressure"], (t_first, t_last),
                                      params.estimator.rate_hz)
            _runnable(cleaned.has, (method,), named=True)
            submit_ready(pool, grid, grid.states_until(t_last), math.inf, final=True)
            write_done(0)
    except BaseException:
        writer.discard()
        raise
    wall_s = time.perf_counter() - start
    record = {"input": str(log_path), "rate_hz": params.estimator.rate_hz, "lag_s": params.estimator.lag_s,
              "imu_model": options.imu_model, "params": source} | _shape_record(options.shape)
    record |= {f"rejected {name}": " ".join(f"{k}={v}" for k, v in counts.items()) for name, counts in rejected.items()}
    record |= {"batch_iterations": ",".join(str(r.iterations) for r in reports), f"{method}_time_s": f"{wall_s:.3f}",
               "methods": method}
    if identity is not None:
        record["run_id"] = identity
    writer.close(logs.provenance("spa smooth", **record))
    return SmoothResult(output, {}, {method: wall_s}, t_last - t_first, warmup_s, rejected, {}, source, identity,
                        sum(writer.counts), len(declared), {method: samples})


# --- spa evaluate -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class EvaluateOptions:
    """``max_dt_s`` and ``camera_latency_s`` as in :class:`estimation.evaluation.metrics.EvaluateOptions`
    (None: its defaults); ``methods``: only these; ``force``: write the report over any file but an input."""

    max_dt_s: float | None = None
    camera_latency_s: float | None = None
    methods: tuple[str, ...] | None = None
    force: bool = False


@dataclass
class EvaluateResult:
    result: dict  # estimation.evaluation.metrics.evaluate: the documented JSON of ``spa evaluate --json``
    plots: list[Path]
    plot_dir: Path | None
    report: Path | None

    def to_dict(self) -> dict:
        return self.result


def _run_title(files) -> str:
    """What was run, from the newest ``spa``/``spa.N`` metadata record that names a scenario."""
    for log in files:
        names = sorted((n for n in log.metadata if _SPA_RECORD.fullmatch(n)), key=lambda n: int(n[4:] or 0))
        for name in names:
            rec = log.metadata[name]
            if "scenario" in rec:
                return f"{rec['scenario']}, {rec.get('duration_s', '?')} s, seed {rec.get('seed', '?')}"
    return Path(files[0].path).name


def _first_channel(files, name: str):
    """The channel ``name`` of the first log that has samples on it, else None."""
    return next((f.channels[name] for f in files if name in f.channels and len(f.channels[name])), None)


def _check_identity(files) -> None:
    """Every estimate file must be of the log's run (``run_id``); a log without one: a warning."""
    log, others = files[0], files[1:]
    identity = log_run_id(log)
    if identity is None:
        if others:
            warn(f"{log.path}: the log has no run_id; cannot check that the estimate files are of this run")
        return
    for f in others:
        other = log_run_id(f)
        if other is None:
            warn(f"{f.path}: no run_id; cannot check that it is an estimate of {log.path}")
        elif other != identity:
            raise UsageError(f"{f.path}: an estimate of run {other}, but {log.path} is run {identity}: "
                             "not an estimate of this log")


def _report_target(path: Path, force: bool) -> None:
    """A report is written over an existing file only if that is a previous report of ours, or ``force``."""
    if force or not path.exists():
        return
    from spa.report.markdown import REPORT_MARK

    try:
        ours = path.is_file() and REPORT_MARK in path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        ours = False
    if not ours:
        raise UsageError(f"{path}: exists and is not a report of spa evaluate; remove it, choose another "
                         "--report, or give --force")


def evaluate(log_path: str | Path, estimate_paths=(), options: EvaluateOptions = EvaluateOptions(),
             params_path: str | Path | None = None, plot_dir: str | Path | None = None,
             report: str | Path | None = None) -> EvaluateResult:
    """The marker error of every estimate in ``log_path`` and ``estimate_paths`` against the camera (and
    the truth), each scored with the parameters it was made with (its file's ``estimate_params.<method>.toml``;
    ``params_path`` overrides them, with a warning); estimate files of another run are refused. Optional
    PNG plots in ``plot_dir`` and a markdown report at ``report`` (plots beside it unless ``plot_dir``)."""
    from estimation.estimate import Estimate
    from estimation.evaluation import metrics
    from models import params as model_params
    from spa.report.markdown import write_report
    from spa.report.plots import write_plots

    if options.max_dt_s is not None and not (math.isfinite(options.max_dt_s) and options.max_dt_s > 0):
        raise UsageError(f"--max-dt must be > 0 s, got {options.max_dt_s:g}")
    if options.camera_latency_s is not None and not math.isfinite(options.camera_latency_s):
        raise UsageError(f"--camera-latency must be a finite number of seconds, got {options.camera_latency_s:g}")
    if options.methods is not None and not options.methods:
        raise UsageError("--methods needs at least one method name, e.g. --methods batch,fixed-lag")
    paths = [Path(log_path), *map(Path, estimate_paths)]
    report = Path(report) if report else None
    plot_dir = Path(plot_dir) if plot_dir else report.parent if report else None
    inputs = {("LOG" if i == 0 else f"ESTIMATE_FILES[{i}]"): p for i, p in enumerate(paths)} | {"--params": params_path}
    check_outputs({"--report": report, "--plots": plot_dir}, inputs)
    if plot_dir is not None:
        from spa.report.plots import PLOT_NAMES

        check_outputs({f"--plots ({name})": plot_dir / name for name in PLOT_NAMES}, inputs)
    if report is not None:
        _report_target(report, options.force)
    given = {"max_time_difference_s": options.max_dt_s, "camera_latency_s": options.camera_latency_s}
    metric_options = metrics.EvaluateOptions(**{k: v for k, v in given.items() if v is not None})
    override = _load_params(params_path) if params_path else None
    files = [read_input(p) for p in paths]
    _check_identity(files)

    estimates: dict[str, Estimate] = {}
    source: dict[str, str] = {}
    own: dict[str, Params | None] = {}
    for log in files:
        for name, series in log.channels.items():
            match = re.fullmatch(r"/estimate/(.+)/state", name)
            if match is None:
                continue
            method = match.group(1)
            if method in estimates:
                warn(f"{method}: the estimate in {log.path} replaces the one in {source[method]}")
            estimates[method], source[method] = Estimate.from_series(method, series), log.path
            attachment = estimate_params_name(method)
            own[method] = log.params(attachment) if attachment in log.attachments else None
    if not estimates:
        raise UsageError(f"no /estimate/<method>/state channel in {', '.join(f.path for f in files)}: "
                         "run spa smooth first")
    if options.methods is not None:
        missing = [m for m in options.methods if m not in estimates]
        if missing:
            raise UsageError(f"--methods: no estimate of {missing[0]!r} (found: {', '.join(estimates)})")
        estimates = {m: estimates[m] for m in options.methods}
    with_params = next((f for f in files if "params.toml" in f.attachments), None)
    fallback = with_params.params() if with_params else None
    method_params, params_source = {}, {}
    for method in estimates:
        if override is not None:
            mine = own[method]
            if mine is not None and mine.to_dict() != override.to_dict():
                warn(f"{method}: scored with --params {params_path}, not the parameters it was made with")
            method_params[method], params_source[method] = override, f"--params {params_path}"
        elif own[method] is not None:
            method_params[method] = own[method]
            params_source[method] = f"its {estimate_params_name('<method>')} attachment in {Path(source[method]).name}"
        else:
            if fallback is None:
                warn(f"{method}: no parameters in the logs; scored with the default parameters")
            method_params[method] = fallback or model_params.default()
            params_source[method] = f"params.toml of {Path(with_params.path).name}" if with_params else "the defaults"
    first = next(iter(method_params.values()))

    camera, truth = _first_channel(files, "/camera/marker"), _first_channel(files, "/truth/state")
    ests = list(estimates.values())
    result = metrics.evaluate(camera, truth, ests, first, metric_options, method_params=method_params)
    control = _control_section(files)
    if control is not None:
        result["control"] = control
    plots = write_plots(result, camera, truth, ests, first, plot_dir, method_params=method_params) \
        if plot_dir else []
    if report is not None:
        write_report(result, report, plots, title=f"Estimation accuracy: {_run_title(files)}",
                     parameters={m: (params_source[m], method_params[m]) for m in result["methods"]})
    return EvaluateResult(result, plots, plot_dir, report)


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


@dataclass(frozen=True)
class BenchResult:
    result: dict  # spa.bench.run: the documented JSON of ``spa bench --json``

    def to_dict(self) -> dict:
        return self.result


def bench(twin_s: float, offline_s: float, online_s: float, seed: int = 0,
          progress: Progress = no_progress) -> BenchResult:
    """The speed benchmarks of ``spa bench`` (:func:`spa.bench.run`); ``progress(stage, 0)`` as each starts."""
    from spa import bench as benchmark

    return BenchResult(benchmark.run(twin_s, offline_s, online_s, seed, progress=lambda stage: progress(stage, 0.0)))
