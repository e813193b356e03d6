"""``spa identify``: an actuator's parameters from its own logs (Sec. 4.1), written as a full parameter TOML.

    from spa import identification
    result = identification.identify(["ident.mcap"], "identified.toml", report_dir="build/ident")

What is identified (``what``, default: what the logs support):

- ``stiffness``, ``geometry``, ``mounting`` from the settled holds (:mod:`estimation.identify.holds`,
  :mod:`estimation.identify.statics`: one joint least squares, camera and IMU); the mounting of a log
  without holds, or without the common-mode staircase the stiffness and the geometry need, by the
  batch smoother (:mod:`estimation.identify.mounting`, IMU and gyro);
- ``dynamics`` (asked for only: a global search of minutes) from the step responses by
  :mod:`estimation.identify.dynamics`: CMA-ES, differential evolution or the factor graph
  (``dynamics_method``), on the parameters with the stiffness and geometry identified first.

The output is every key of the parameters (a complete file for ``--params``), each identified value
with a trailing comment: where it came from and its standard deviation. What cannot be identified
from the logs is said (``IdentifyResult.messages``) and the rest is identified. The twin's truth
(the logs' ``truth_params.toml`` attachment) is read only by the report, for comparison.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from estimation.factors.graph import MeasurementError, Measurements
from estimation.identify import holds as hold_finder
from estimation.identify import statics
from estimation.identify.result import Identified
from models import params as model_params
from models.errors import SpaError
from models.params import Params
from spa.pipeline import Progress, UsageError, check_outputs, no_progress, read_input, smoothing_params, warn

WHAT = ("stiffness", "geometry", "mounting", "dynamics")
DEFAULT_WHAT = ("stiffness", "geometry", "mounting")  # dynamics only when asked (minutes of global search)
DYNAMICS_METHODS = ("cma", "de", "graph")
MIN_HOLDS = 5  # fewer settled holds identify nothing from the holds (the mounting then by the smoother)


@dataclass(frozen=True)
class IdentifyResult:
    output: Path
    params: Params  # the input parameters with the identified values
    identified: list[Identified]
    messages: list[str]  # what could not be identified, and why
    params_source: str
    report: Path | None = None
    holds: int = 0
    nuisance: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"output": str(self.output), "params_source": self.params_source, "holds": self.holds,
                "identified": [dataclasses.asdict(i) for i in self.identified], "messages": self.messages,
                "nuisance": {k: {"value": v, "std": s} for k, (v, s) in self.nuisance.items()},
                "report": None if self.report is None else str(self.report)}


def parse_what(text: str | None) -> tuple[str, ...] | None:
    """``--what a,b``: a tuple of WHAT entries (None for the default); UsageError on an unknown one."""
    if text is None:
        return None
    names = tuple(dict.fromkeys(w.strip() for w in text.split(",") if w.strip()))
    unknown = [w for w in names if w not in WHAT]
    if unknown or not names:
        problem = f"unknown {unknown[0]!r}" if unknown else "empty"
        raise UsageError(f"--what: {problem} (choose from {','.join(WHAT)})")
    return names


def identify(log_paths, output, params_path=None, what: tuple[str, ...] | None = None, report_dir=None,
             progress: Progress = no_progress, dynamics_method: str = "cma", seed: int = 0,
             dynamics_evaluations: int = 2000, dynamics_model: str | None = None) -> IdentifyResult:
    """Identify ``what`` (default DEFAULT_WHAT) from the logs and write the full parameter TOML to ``output``
    (and a report); ``dynamics_method``, ``seed`` and ``dynamics_evaluations``: the dynamics' search
    (DYNAMICS_METHODS; the global searches' seed and cost evaluations); ``dynamics_model`` "lumped" or
    "modal": the mass and damping fitted (default: the parameters' ``[chamber] dynamics``; the modal fit
    starts from the parameters' modal keys)."""

    if dynamics_method not in DYNAMICS_METHODS:
        raise UsageError(f"--dynamics-method: {dynamics_method!r} is not one of {', '.join(DYNAMICS_METHODS)}")
    if dynamics_model not in (None, *model_params.DYNAMICS):
        raise UsageError(f"--dynamics: {dynamics_model!r} is not one of {', '.join(model_params.DYNAMICS)}")
    if dynamics_model is not None and "dynamics" not in (what or ()):
        raise UsageError("--dynamics: the mass and damping to fit; it needs --what ...,dynamics")
    if seed < 0 or dynamics_evaluations < 1:
        raise UsageError(f"--seed must be >= 0 and --dynamics-evaluations >= 1 (got {seed}, {dynamics_evaluations})")

    unknown = sorted(set(what or ()) - set(WHAT))
    if unknown:
        raise UsageError(f"--what: unknown {', '.join(unknown)} (choose from {','.join(WHAT)})")
    log_paths = [Path(p) for p in ([log_paths] if isinstance(log_paths, (str, Path)) else log_paths)]
    output = Path(output)
    inputs = {f"LOG {p}": p for p in log_paths} | {"--params": params_path}
    check_outputs({"-o": output}, inputs)
    if report_dir is not None:
        from spa.report.identification import REPORT_FILES

        report_dir = Path(report_dir)
        if report_dir.exists() and not report_dir.is_dir():
            raise UsageError(f"--report {report_dir}: not a directory")
        reports = {f"--report {name}": report_dir / name for name in REPORT_FILES}
        if any(output.resolve() == path.resolve() for path in reports.values()):
            raise UsageError(f"-o {output}: the report in {report_dir} would overwrite it (choose another)")
        check_outputs(reports, inputs)
    log_paths = _distinct_files(log_paths)
    log_paths, logs = _distinct_runs(log_paths, [read_input(path) for path in log_paths])
    params, source = smoothing_params(logs[0], params_path, None, None, ())
    measurements = [Measurements.from_channels(log.channels, params) for log in logs]
    found = [h for m, log in zip(measurements, logs, strict=True)
             for h in hold_finder.find_holds(m, hold_finder.accel_record(log.channels))]
    messages: list[str] = []
    wanted = set(what if what is not None else DEFAULT_WHAT)
    if len(found) < MIN_HOLDS:
        if wanted & {"stiffness", "geometry"}:
            messages.append(f"stiffness, geometry: not identified: {len(found) or 'no'} settled holds in the logs, "
                            f"{MIN_HOLDS} needed (every chamber's pressure within {hold_finder.HOLD_BAND_PA:.0f} Pa "
                            f"for >= {hold_finder.SETTLE_S + hold_finder.MIN_SETTLED_S:g} s; run the identification "
                            "scenario)")
        found = []
    identified: list[Identified] = []
    fit = None
    static_what = wanted & {"stiffness", "geometry", "mounting"}
    if found and static_what:
        progress("identify", 0.0)
        fit = statics.fit_holds(found, params, static_what)
        identified += fit.identified
        messages += fit.messages
        progress("identify", 0.5)
    if "mounting" in wanted and not any(i.key == "geometry.imu_mounting_rpy_deg" for i in identified):
        identified += _mounting_by_smoother(measurements[0], params, messages, progress)
    dynamics_fit = None
    if "dynamics" in wanted:
        start = apply(params, identified)
        model = dynamics_model or start.chamber.dynamics
        start = start.replace(chamber=dataclasses.replace(start.chamber, dynamics=model))
        dynamics_fit = _dynamics(measurements, start, messages, progress,
                                 method=dynamics_method, seed=seed, max_evaluations=dynamics_evaluations)
        if dynamics_fit is not None:
            identified += dynamics_fit.identified
            if model != params.chamber.dynamics:  # the file says which mass and damping were fitted
                identified.append(Identified("chamber.dynamics", model, None, f"spa identify --dynamics {model}"))
    identified += _mounting_prior(identified)
    if not identified:
        raise UsageError("nothing could be identified from " + ", ".join(map(str, log_paths)) + ": "
                         + "; ".join(messages))
    new = apply(params, identified)
    header = [f"spa identify {' '.join(map(str, log_paths))} (parameters: {source})",
              f"{len(found)} settled holds; identified: {', '.join(i.key for i in identified)}"]
    header += [f"not identified: {m}" for m in messages]
    from spa.pipeline import write_text

    write_text(output, params_toml(new, identified, header))
    nuisance = fit.nuisance if fit is not None else {}
    report = None
    if report_dir is not None:
        from spa.report import identification as report_module

        truth = _truth(logs)
        report = report_module.write(Path(report_dir), params, new, identified, fit, truth, messages, dynamics_fit)
    progress("identify", 1.0)
    return IdentifyResult(output, new, identified, messages, source, report, len(found), nuisance)


def _distinct_files(paths: list[Path]) -> list[Path]:
    """``paths`` without a file given twice (the same file under two names too), with a warning: its holds
    would count twice and shrink every standard deviation by sqrt(2)."""
    out: list[Path] = []
    for path in paths:
        twin = next((p for p in out if p.exists() and path.exists() and p.samefile(path)), None)
        if twin is not None:
            warn(f"LOG {path}: the same file as {twin}; read once")
            continue
        out.append(path)
    return out


def _distinct_runs(paths: list[Path], logs: list) -> tuple[list[Path], list]:
    """The logs without a second copy of one recorded run (the same ``run_id``), with a warning."""
    from spa.pipeline import log_run_id

    keep: dict[str, Path] = {}
    out_paths, out_logs = [], []
    for path, log in zip(paths, logs, strict=True):
        run = log_run_id(log)
        if run is not None and run in keep:
            warn(f"LOG {path}: a copy of {keep[run]} (run {run}); read once")
            continue
        if run is not None:
            keep[run] = path
        out_paths.append(path)
        out_logs.append(log)
    return out_paths, out_logs


def _mounting_by_smoother(meas: Measurements, params: Params, messages: list[str], progress) -> list[Identified]:
    from estimation.identify.mounting import identify_mounting

    try:
        result = identify_mounting(meas, params, lambda done: progress("identify", 0.5 + 0.5 * done))
    except MeasurementError as exc:
        messages.append(f"mounting: not identified: {exc}")
        return []
    return [Identified("geometry.imu_mounting_rpy_deg", [float(a) for a in result.mounting_rpy_deg], None,
                       "batch smoother's mounting correction (IMU tilt and gyro, no holds)")]


def _mounting_prior(identified: list[Identified]) -> list[Identified]:
    """The batch smoother's prior on its mounting correction (``[estimator] imu_mounting_sigma_deg``) at the
    identified mounting's own std, where the fit gives one: left at the nominal 0.5 deg, the smoother moves
    an identified mounting by ~0.2 deg into what the mounting and a constant bend cannot tell apart (60 s
    validation-sine seed 1 with the parameters of the identification scenario, seed 1: batch 0.543 mm
    against the camera, NEES(l) 6.7; at the std, 0.386 mm, NEES(l) 2.54; design-notes "Identification")."""
    mount = next((i for i in identified if i.key == "geometry.imu_mounting_rpy_deg"), None)
    if mount is None or mount.std is None:
        return []
    return [Identified("estimator.imu_mounting_sigma_deg", float(np.max(mount.std)), None,
                       "the identified mounting's largest std: the batch smoother's prior on its correction")]


def _dynamics(measurements: list[Measurements], params: Params, messages: list[str], progress: Progress,
              **options):
    """The dynamics' :class:`estimation.identify.dynamics.DynamicsFit` (None, said in ``messages``, where the
    logs give no step responses)."""
    from estimation.identify.dynamics import identify_dynamics

    try:
        return identify_dynamics(measurements, params, progress=lambda fraction, _cost: progress(
            "identify dynamics", fraction), **options)
    except (MeasurementError, RuntimeError) as exc:  # RuntimeError: GTSAM's indeterminant system (graph)
        messages.append(f"dynamics: not identified: {exc}")
        return None


def _truth(logs) -> Params | None:
    """The twin's truth parameters of the first log that has them (``truth_params.toml``), for the report."""
    for log in logs:
        if "truth_params.toml" in log.attachments:
            try:
                return log.params("truth_params.toml")
            except SpaError:
                return None
    return None


def apply(params: Params, identified: list[Identified]) -> Params:
    """``params`` with the identified values (validated as a parameter file is)."""
    table = params.to_dict()
    for item in identified:
        *path, key = item.key.split(".")
        node = table
        for name in path:
            node = node[name]
        node[key] = item.value
    return model_params.from_dict(table, "identified parameters")


# --- the TOML, with comments ------------------------------------------------------------------------


def _number(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float) and not math.isfinite(v):
        raise SpaError(f"identification gave a non-finite parameter ({v}); nothing written")
    return repr(float(v)) if isinstance(v, float) else repr(v)


def _value(v) -> str:
    if isinstance(v, list):
        return "[" + ", ".join(_value(a) for a in v) + "]"
    if isinstance(v, str):
        return json.dumps(v)
    return _number(v)


def _std_text(std) -> str:
    if std is None:
        return "std n/a"
    arr = np.asarray(std, dtype=float)
    return "std " + (f"{float(arr):.3g}" if arr.ndim == 0 else "[" + ", ".join(f"{a:.3g}" for a in arr.ravel()) + "]")


def params_toml(params: Params, identified: list[Identified], header: list[str]) -> str:
    """Every key of ``params`` as TOML; each identified key with ``# identified: <source>; std ...``."""
    marks = {i.key: i for i in identified}
    lines = [f"# {h}" for h in header]

    def table(name: str, values: dict) -> None:
        lines.append("")
        lines.append(f"[{name}]")
        subtables = []
        for key, v in values.items():
            if isinstance(v, dict):
                subtables.append((f"{name}.{key}", v))
                continue
            mark = marks.get(f"{name}.{key}")
            if mark is not None and isinstance(v, list) and v and isinstance(v[0], list):
                lines.append(f"{key} = [  # identified: {mark.source}")
                stds: list = mark.std if isinstance(mark.std, list) else [None] * len(v)
                lines.extend(f"  {_value(row)},  # {_std_text(s)}" for row, s in zip(v, stds, strict=True))
                lines.append("]")
                continue
            text = f"{key} = {_value(v)}"
            if mark is not None:
                text += f"  # identified: {mark.source}; {_std_text(mark.std)}"
            lines.append(text)
        for sub_name, sub in subtables:
            table(sub_name, sub)

    for name, values in params.to_dict().items():
        table(name, values)
    return "\n".join(lines) + "\n"
