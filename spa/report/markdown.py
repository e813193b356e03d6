"""The markdown report of an evaluation result."""

from __future__ import annotations

import os
from pathlib import Path

from estimation.evaluation.metrics import EvaluationError
from models.params import Params
from spa.report.tables import (
    TRUTH_HEADER,
    association,
    data_line,
    fmt,
    marker_header,
    marker_rows,
    md_table,
    own_times_header,
    own_times_rows,
    own_times_title,
    truth_rows,
)

#: The last line of every report: an existing file with it may be written over (``spa evaluate --report``).
REPORT_MARK = "<!-- written by spa evaluate -->"

MAX_DIFFERENCES = 12  # parameters listed per method before "and N more"


def _flat(record: dict, prefix: str = "") -> dict:
    out: dict = {}
    for key, value in record.items():
        if isinstance(value, dict):
            out |= _flat(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out


def _value(value) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    if isinstance(value, list):
        return "[" + ", ".join(_value(v) for v in value) + "]"
    return str(value)


def parameter_lines(parameters: dict[str, tuple[str, Params]]) -> list[str]:
    """One bullet per method: where its parameters came from and every value that differs from the defaults
    (``models.params.default()``); methods with the same source and values share a bullet."""
    from models import params as model_params

    default = _flat(model_params.default().to_dict())
    groups: dict[tuple[str, str], list[str]] = {}
    for method, (source, params) in parameters.items():
        mine = _flat(params.to_dict())
        diff = [f"`{k}` = {_value(mine.get(k))} (default {_value(default.get(k))})"
                for k in sorted(default.keys() | mine.keys()) if mine.get(k) != default.get(k)]
        if len(diff) > MAX_DIFFERENCES:
            diff = diff[:MAX_DIFFERENCES] + [f"and {len(diff) - MAX_DIFFERENCES} more"]
        groups.setdefault((source, "; ".join(diff)), []).append(method)
    return [f"- {', '.join(methods)}: {source}; " + (f"differs from the defaults: {diff}." if diff else
                                                     "the defaults (no value differs).")
            for (source, diff), methods in groups.items()]


def write_report(result: dict, path, plot_paths: list[Path], title: str = "Estimation accuracy",
                 parameters: dict[str, tuple[str, Params]] | None = None) -> None:
    """A markdown report at ``path``: the data, the parameters each method was scored with (``parameters``:
    method -> (where they came from, Params); omitted if None), the marker-error tables, the paper's figures
    beside ours, the truth-based table and the plots (linked relative to the report). Written atomically (a
    temporary file beside it, then a rename), ending in :data:`REPORT_MARK`."""
    path = Path(path)
    o = result["options"]
    axis_rows = [[n] + [fmt(m["marker_error_axis_mm"][a][k]) for a in "xyz" for k in ("rmse", "mean", "std")]
                 for n, m in result["methods"].items()]
    truth = f"/truth/state, {result['truth_samples']} samples" if result["truth_samples"] else "none (not a twin log)"
    lines = [f"# {title}", "", "## Data", "",
             f"- {data_line(result)}.",
             f"- Truth: {truth}.",
             "- Association: the estimate's marker interpolated at each camera sample; "
             f"{association(o['max_time_difference_s'])}.", ""]
    if parameters:
        lines += ["## Parameters", "",
                  "Each method is scored with the parameters it was made with (its marker comes from their geometry):",
                  "", *parameter_lines(parameters), ""]
    truth_note = (" The truth columns: the same instants against the twin's noise-free marker, free of the camera's "
                  "own noise, which puts a floor under the camera columns."
                  if any(m.get("marker_error_vs_truth_mm") for m in result["methods"].values()) else "")
    lines += ["## Marker error [mm]", "",
             f"The estimate interpolated at each camera sample time.{truth_note}", "",
             md_table(marker_header(result), marker_rows(result)), "",
             own_times_title(result)[0].upper() + own_times_title(result)[1:] + ":", "",
             md_table(own_times_header(result), own_times_rows(result)), "",
             "Per axis (estimate - camera; rmse / mean / std):", "",
             md_table(["method"] + [f"{a} {k}" for a in "xyz" for k in ("rmse", "mean", "std")], axis_rows), "",
             "## The paper's figures beside ours", "",
             "The paper reports mean and standard deviation of the marker error of the static inverse model with "
             "the IMU against the camera (its only estimator).", ""]
    paper_rows = [[f"paper, {p['source']}", p["experiment"], p["method"], fmt(p["mean_mm"], 1), fmt(p["std_mm"], 1)]
                  for p in result["paper"].values()]
    ours = [["ours", title, n, fmt(m["marker_error_mm"]["mean"], 2), fmt(m["marker_error_mm"]["std"], 2)]
            for n, m in result["methods"].items()]
    lines += [md_table(["source", "experiment", "method", "mean mm", "sd mm"], paper_rows + ours), ""]
    truth_table = truth_rows(result)
    if truth_table:
        conf = round(o["confidence"] * 100)
        lines += ["## Against the twin's truth", "",
                  f"Length, arc-length (l_a) and angle errors at the estimate times; phi only where the true theta > "
                  f"{o['phi_min_theta_deg']:g} deg. NEES of the 3 lengths (d = 3) and of the 9 states (d = 9): mean "
                  f"[{conf} % band of the mean, from samples thinned by the NEES decorrelation time]; "
                  "ok = mean inside.", "",
                  md_table(TRUTH_HEADER, truth_table), ""]
        nees_rows = [[n, kind, str(s["n"]), fmt(s["decorrelation_time_s"], 3), str(s["independent_samples"]),
                      fmt(s["fraction_in_sample_band"], 3), str(s["not_positive_definite"])]
                     for n, m in result["methods"].items() if m["nees"]
                     for kind, s in m["nees"].items() if s]
        if nees_rows:
            lines += [md_table(["method", "NEES of", "samples", "decorrelation s", "independent",
                                 f"fraction in per-sample {conf} % band", "covariance not pos. def."], nees_rows), ""]
    if plot_paths:
        lines += ["## Plots", ""]
        for p in plot_paths:
            rel = Path(os.path.relpath(Path(p).resolve(), path.resolve().parent)).as_posix()
            lines += [f"![{Path(p).stem.replace('_', ' ')}]({rel})", ""]
    lines += [REPORT_MARK, ""]
    from spa.io.writer import write_file

    try:
        write_file(path, "\n".join(lines).encode("utf-8"))
    except OSError as exc:
        raise EvaluationError(f"{path}: cannot write the report ({exc.strerror or exc})") from None
