"""Bench data in and out: the pipelines of ``spa import`` and ``spa export``.

``spa import`` converts once, and every command keeps reading one format: a ROS 2 bag (by a bench map,
:mod:`spa.io.ros2`) and/or an OptiTrack Motive take (:mod:`spa.io.motive`) become a native log, with
the actuator's parameters as its ``params.toml`` attachment, as the twin writes them. (Reading bags
directly in ``smooth``, ``evaluate`` and ``identify`` would put a map option and a second reader in
each of them, and the streamed smoother, the salvage of damaged logs and ``spa inspect`` would not
apply to bags; one converter keeps the bag's quirks in one place.)

``spa export`` writes what a log holds in the formats other tools read: TUM trajectories for evo
(``timestamp tx ty tz qx qy qz qw``), CSV with a header for spreadsheets, a ROS 2 bag of standard
messages, a Motive CSV of the camera.
"""

from __future__ import annotations

import io
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spa.pipeline import UsageError, check_outputs, estimate_params_name, history, read_input, warn

EXPORT_FORMATS = ("tum", "csv", "ros2", "motive")


@dataclass
class ImportResult:
    output: Path
    channels: dict[str, int]  # topic -> samples
    params_source: str


def _params(params_path):
    from models import params as model_params

    if params_path is None:
        return None
    return model_params.load(params_path)


def _params_toml(params) -> bytes:
    import tomli_w

    return tomli_w.dumps(params.to_dict()).encode()


def import_log(source: str | Path, output: str | Path, map_path: str | Path | None = None,
               motive: str | Path | None = None, rigid_body: str | None = None, time_offset_s: float = 0.0,
               params_path: str | Path | None = None) -> ImportResult:
    """Write a native log at ``output`` from ``source``: a ROS 2 bag read by the map at ``map_path``, or,
    without a map, a native log whose ``/camera/marker`` is replaced by (or given) the Motive take ``motive``.
    ``motive`` with a bag takes the camera from the take instead of the map. ``params_path``: the
    parameters attached as ``params.toml`` (a bag: else the defaults, with a warning; a native log: else
    its own). Nothing is written unless everything was read."""
    from models import params as model_params
    from spa import io as logs
    from spa.io.motive import read_motive
    from spa.io.ros2 import BenchMap, read_bag

    output, source = Path(output), Path(source)
    inputs = {"BAG": source, "--map": map_path, "--motive": motive, "--params": params_path}
    if source.is_dir():  # a bag directory: its storage files are inputs too
        inputs |= {f"BAG ({f.name})": f for f in source.iterdir() if f.is_file()}
    check_outputs({"-o": output}, inputs)
    if output.is_dir():
        raise UsageError(f"-o {output} is a directory; name the log file to write")
    if map_path is None and motive is None:
        raise UsageError("give --map MAP to import a ROS 2 bag, or --motive TAKE.csv to add a Motive take to a "
                         "native log")
    if motive is not None and rigid_body is None:
        raise UsageError("--motive needs --rigid-body NAME (the rigid body whose position is the marker)")
    if not np.isfinite(time_offset_s):
        raise UsageError(f"--time-offset must be a finite number of seconds, got {time_offset_s:g}")
    params = _params(params_path)
    record: dict[str, object] = {"input": str(source)}
    notes: list[str] = []  # warned once everything is read (an error is then the only line)
    if map_path is not None:
        bench_map = BenchMap.load(map_path)
        if params is None:
            notes.append("no --params: the default parameters are attached (give the actuator's with --params)")
            params = model_params.default()
        bag = read_bag(source, bench_map, params.gas.atmosphere_pa)
        notes += bag.notes
        channels = bag.channels
        schemas = {topic: schema for topic in channels if (schema := logs.schema_for_topic(topic))}
        metadata: dict[str, dict[str, str]] = {}
        attachments: dict[str, bytes] = {}
        record["map"] = str(map_path)
        replaced = "the map's [camera] position"
    else:
        log = logs.read_log(source)
        if log.damage:
            notes.append(log.damage)
        channels = {t: logs.writable(s)[0] for t, s in log.channels.items() if log.schemas[t] in logs.SCHEMAS}
        schemas = dict(log.schemas)
        metadata, attachments = history(log.metadata), dict(log.attachments)
        replaced = "the log's /camera/marker"
    if motive is not None:
        if "/camera/marker" in channels:
            notes.append(f"--motive: the camera of {motive} replaces {replaced}")
        take = read_motive(motive, str(rigid_body), time_offset_s)
        if take.dropped:
            notes.append(f"{motive}: {take.dropped} of {take.frames} frames have no position of {rigid_body!r} "
                         "(not tracked); they are skipped")
        channels["/camera/marker"], schemas["/camera/marker"] = take.series, "spa.MarkerPosition"
        record |= {"motive": str(motive), "rigid_body": str(rigid_body), "time_offset_s": time_offset_s}
    if params is not None:
        attachments["params.toml"] = _params_toml(params)
    if params_path is not None:
        params_source = str(params_path)
    elif map_path is not None:
        params_source = "defaults"
    elif "params.toml" in attachments:
        params_source = f"the input {source}"
    else:  # a native log without parameters stays without: say so rather than name a source it lacks
        params_source = "none"
        notes.append(f"{source} has no params.toml and no --params was given: the imported log has none either")
    record["params"] = params_source
    metadata |= logs.provenance("spa import", **record)
    logs.write_log(output, [logs.Channel(t, schemas[t], s) for t, s in channels.items()], metadata, attachments)
    for note in notes:
        warn(note)
    return ImportResult(output, {t: len(s) for t, s in channels.items()}, params_source)


# --- export ------------------------------------------------------------------------------------------

_TUM_FORMAT = ["%.9f"] + ["%.17g"] * 7
_IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


@dataclass
class Trajectory:
    """One exported trajectory: ``name`` (``<method>.marker``, ``camera.marker``, ``truth.tip``, ...),
    its frame, times (n,) [s], positions (n, 3) [m] and orientations (n, 4) (x, y, z, w) or None."""

    name: str
    frame: str
    t_s: np.ndarray
    position_m: np.ndarray
    orientation_xyzw: np.ndarray | None = None


@dataclass
class ExportResult:
    output: Path
    summary: str
    files: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


def tip_pose(arc_length_m, phi_rad, theta_rad) -> tuple[np.ndarray, np.ndarray]:
    """The PCC tip pose (Eq. 12) from the arc length and bending direction and angle: ``base_p_tip`` (n, 3) [m]
    and ``base_R_tip`` as unit quaternions (n, 4) (x, y, z, w)."""
    from models import orientation, pcc

    kappa = pcc.kappa_from_phi_theta(np.asarray(phi_rad, float), np.asarray(theta_rad, float))
    q = np.column_stack([np.asarray(arc_length_m, float), kappa])
    rotation, position = pcc.tip_pose(q)
    return position, orientation.quat_from_matrix(rotation)


def _tip(name: str, series) -> Trajectory:
    f = series.fields
    ok = np.isfinite(series.sample_time_s) & np.isfinite(f["arc_length_m"]) & np.isfinite(f["phi_rad"]) \
        & np.isfinite(f["theta_rad"])
    position, quat = tip_pose(f["arc_length_m"][ok], f["phi_rad"][ok], f["theta_rad"][ok])
    return Trajectory(f"{name}.tip", "base", series.sample_time_s[ok], position, quat)


def trajectories(log, methods: tuple[str, ...] | None = None, params_path=None) -> tuple[list[Trajectory], list[str]]:
    """Each estimate's marker (cam_p_marker from its lengths, Eq. 45-46, with the parameters it was made with,
    as ``spa evaluate`` scores it) and tip (base frame, from its arc length, phi and theta), the camera's
    marker and the truth's marker and tip where the log has them; and notes of what was not found."""
    from estimation.estimate import Estimate
    from estimation.evaluation import metrics
    from models import params as model_params

    override = _params(params_path)
    found = {m.group(1): s for t, s in log.channels.items() if (m := re.fullmatch(r"/estimate/(.+)/state", t))}
    if methods is not None:
        missing = [m for m in methods if m not in found]
        if missing:
            raise UsageError(f"--method: no estimate of {missing[0]!r} in {log.path} (found: "
                             f"{', '.join(found) or 'none'})")
        found = {m: found[m] for m in methods}
    out, notes = [], []
    fallback = log.params() if "params.toml" in log.attachments else None
    for method, series in found.items():
        attachment = estimate_params_name(method)
        params = override or (log.params(attachment) if attachment in log.attachments else fallback)
        if params is None:
            notes.append(f"{method}: no parameters in the log; its marker is placed with the default parameters")
            params = model_params.default()
        t_s, marker = metrics.marker_track(Estimate.from_series(method, series), params)
        out += [Trajectory(f"{method}.marker", "cam", t_s, marker), _tip(method, series)]
    camera = log.channels.get("/camera/marker")
    if camera is not None and len(camera):
        t_s, p = metrics.camera_samples(camera)
        out.append(Trajectory("camera.marker", "cam", t_s, p))
    else:
        notes.append("the log has no /camera/marker samples")
    truth = log.channels.get("/truth/state")
    if truth is not None and len(truth):
        p = truth.vector("marker_position_m")
        ok = np.isfinite(truth.sample_time_s) & np.all(np.isfinite(p), axis=1)
        out += [Trajectory("truth.marker", "cam", truth.sample_time_s[ok], p[ok]), _tip("truth", truth)]
    if not found:
        notes.append(f"{log.path} has no /estimate/<method>/state channel (run spa smooth first): only the "
                     "sensors' and the truth's trajectories are written")
    return out, notes


def _tum_text(tr: Trajectory) -> str:
    quat = tr.orientation_xyzw if tr.orientation_xyzw is not None else np.tile(_IDENTITY, (tr.t_s.size, 1))
    rows = np.column_stack([tr.t_s, tr.position_m, quat])
    buffer = io.StringIO()
    header = (f"{tr.name}: frame {tr.frame}, timestamp [s] tx ty tz [m] qx qy qz qw"
              + ("" if tr.orientation_xyzw is not None else " (identity: a marker has no orientation)"))
    np.savetxt(buffer, rows, fmt=_TUM_FORMAT, header=header)
    return buffer.getvalue()


def _csv_text(tr: Trajectory) -> str:
    prefix = f"{tr.frame}_p_{tr.name.split('.')[-1]}"
    names = ["time_s", f"{prefix}_x_m", f"{prefix}_y_m", f"{prefix}_z_m"]
    columns = [tr.t_s, tr.position_m]
    fmt = _TUM_FORMAT[:4]
    if tr.orientation_xyzw is not None:
        names += [f"{tr.frame}_R_{tr.name.split('.')[-1]}_q{a}" for a in "xyzw"]
        columns.append(tr.orientation_xyzw)
        fmt = _TUM_FORMAT
    buffer = io.StringIO()
    np.savetxt(buffer, np.column_stack(columns), fmt=fmt, delimiter=",", header=",".join(names), comments="")
    return buffer.getvalue()


def _write_files(files: dict[Path, str]) -> None:
    """Each file atomically (:func:`spa.io.writer.write_file`; only once all the texts are made)."""
    from spa.io.writer import write_file

    for path, text in files.items():
        try:
            write_file(path, text.encode("utf-8"))
        except OSError as exc:
            raise UsageError(f"cannot write {path}: {exc.strerror or exc}") from None


def export(log_path: str | Path, fmt: str, output: str | Path, methods: tuple[str, ...] | None = None,
           params_path: str | Path | None = None, rigid_body: str = "marker") -> ExportResult:
    """Write what ``log_path`` holds in ``fmt``: ``tum``/``csv`` (to the directory ``output``, a file per
    :func:`trajectories` entry: ``<name>.tum`` / ``<name>.csv``), ``ros2`` (a bag directory ``output``,
    :func:`spa.io.ros2.write_bag`) or ``motive`` (the camera as ``output``/camera.csv, rigid body
    ``rigid_body``, millimetres)."""
    from spa.io.motive import motive_text
    from spa.io.ros2 import write_bag

    if fmt not in EXPORT_FORMATS:
        raise UsageError(f"unknown format {fmt!r}; expected one of {', '.join(EXPORT_FORMATS)}")
    if methods is not None and not methods:
        raise UsageError("--method needs at least one method name, e.g. --method batch,fixed-lag")
    output, log_path = Path(output), Path(log_path)
    check_outputs({"-o": output}, {"LOG": log_path, "--params": params_path})
    if fmt != "ros2" and output.exists() and not output.is_dir():
        raise UsageError(f"-o {output} is a file; name a directory for the {fmt} files")
    log = read_input(log_path)
    if fmt == "ros2":
        bag = write_bag(output, log)
        return ExportResult(output, f"a ROS 2 bag (MCAP storage), {bag.messages} messages on {', '.join(bag.topics)}",
                            [output], bag.notes)
    if fmt == "motive":
        camera = log.channels.get("/camera/marker")
        if camera is None or not len(camera):
            raise UsageError(f"{log_path} has no /camera/marker samples to write as a Motive take")
        _write_files({output / "camera.csv": motive_text(camera, rigid_body)})
        return ExportResult(output, f"camera.csv, a Motive take of rigid body {rigid_body!r}, {len(camera)} frames",
                            [output / "camera.csv"])
    tracks, notes = trajectories(log, methods, params_path)
    if not tracks:
        raise UsageError(f"{log_path}: nothing to export as {fmt}: " + ("; ".join(notes) or "no estimate, no camera"))
    make = _tum_text if fmt == "tum" else _csv_text
    files = {output / f"{tr.name}.{fmt}": make(tr) for tr in tracks}
    _write_files(files)
    return ExportResult(output, ", ".join(p.name for p in files), list(files), notes)
