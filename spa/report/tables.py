"""The text and markdown tables of an evaluation result (:func:`estimation.evaluation.metrics.evaluate`)."""

from __future__ import annotations


def fmt(value, digits: int = 3) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "NO"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}f}"


def _band(summary: dict) -> str:
    lo, hi = summary["mean_band"]
    return f"{fmt(summary['mean'], 2)} [{fmt(lo, 2)}, {fmt(hi, 2)}]"


STATS = ("rmse", "mean", "median", "std", "min", "max", "n")


def _has_truth_marker(result: dict) -> bool:
    return any(m.get("marker_error_vs_truth_mm") for m in result["methods"].values())


def _mean_rmse(stats: dict | None) -> list[str]:
    return [fmt(stats["mean"]), fmt(stats["rmse"])] if stats else ["-", "-"]


def marker_header(result: dict) -> list[str]:
    """The marker table's header: the camera statistics, then (with a truth marker) the truth's at the same times."""
    return ["method", *STATS] + (["truth mean", "truth rmse"] if _has_truth_marker(result) else [])


def marker_rows(result: dict) -> list[list[str]]:
    """Per method: ``marker_error_mm`` (against the camera, interpolated at the camera times) and, with a truth
    marker, ``marker_error_vs_truth_mm`` (mean, rmse) at the same instants."""
    truth = _has_truth_marker(result)
    return [[name] + [fmt(m["marker_error_mm"][k]) for k in STATS]
            + (_mean_rmse(m.get("marker_error_vs_truth_mm")) if truth else [])
            for name, m in result["methods"].items()]


def own_times_header(result: dict) -> list[str]:
    return ["method", "camera nearest n", "mean", "rmse"] + (
        ["truth at estimate times n", "mean", "rmse"] if _has_truth_marker(result) else [])


def own_times_rows(result: dict) -> list[list[str]]:
    """Per method: ``marker_error_nearest_mm`` (evo's association with the camera) and, with a truth marker,
    ``marker_error_vs_truth_at_estimate_times_mm`` (n, mean, rmse)."""
    truth = _has_truth_marker(result)
    rows = []
    for name, m in result["methods"].items():
        near = m.get("marker_error_nearest_mm")
        row = [name, fmt(near["n"]) if near else "-", *_mean_rmse(near)]
        if truth:
            own = m.get("marker_error_vs_truth_at_estimate_times_mm")
            row += [fmt(own["n"]) if own else "-", *_mean_rmse(own)]
        rows.append(row)
    return rows


def own_times_title(result: dict) -> str:
    ms = result["options"]["max_time_difference_s"] * 1e3
    truth = ", and against the truth at every estimate sample time" if _has_truth_marker(result) else ""
    return (f"marker error without interpolating the estimate [mm]: against the camera as evo associates them "
            f"(each sample of the shorter series with the nearest of the other within max-dt = {ms:.0f} ms; a "
            f"40 Hz estimate is scored at its own sample times){truth}")


def truth_rows(result: dict) -> list[list[str]]:
    rows = []
    for name, m in result["methods"].items():
        if m["length_error_mm"] is None:
            continue
        le, ae, ne = m["length_error_mm"], m["angle_error_deg"], m["nees"] or {}
        length, state = ne.get("length"), ne.get("state")
        rows.append([name, *(fmt(le[f"chamber_{i}"]["rmse"]) for i in (1, 2, 3)), fmt(le["overall"]["rmse"]),
                     fmt(le["overall"]["mean_abs"]), fmt(le["arc_length"]["rmse"]), fmt(ae["theta"]["rmse"], 2),
                     fmt(ae["phi"]["rmse"], 2), _band(length) if length else "-",
                     fmt(length["consistent"]) if length else "-", _band(state) if state else "-",
                     fmt(state["consistent"]) if state else "-"])
    return rows


TRUTH_HEADER = ["method", "l1 rmse mm", "l2 rmse mm", "l3 rmse mm", "l rmse mm", "l mean abs mm", "l_a rmse mm",
                 "theta rmse deg", "phi rmse deg", "NEES(l) mean [band]", "ok", "NEES(x) mean [band]", "ok"]


def _text_table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
             for r in [header, *rows]]
    return "\n".join(lines)


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return cell == "-"
    return True


def md_table(header: list[str], rows: list[list[str]]) -> str:
    """A markdown table; columns of numbers are right-aligned."""
    align = ["---:" if rows and all(_is_number(r[i]) for r in rows) else ":---" for i in range(len(header))]
    return "\n".join(["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in [header, align, *rows]])


def association(max_time_difference_s: float | None = None) -> str:
    """What ``--max-dt`` means, in the one wording of the README, ``--help``, the table and the report."""
    if max_time_difference_s is None:
        return ("a camera sample is compared only between estimate samples at most 2 x max-dt apart (the nearest "
                "within max-dt; gaps are not bridged)")
    ms = max_time_difference_s * 1e3
    return (f"a camera sample is compared only between estimate samples at most 2 x max-dt = {2 * ms:.0f} ms apart "
            f"(the nearest within max-dt = {ms:.0f} ms; gaps are not bridged)")


def data_line(result: dict) -> str:
    t0, t1 = result["camera_span_s"]
    o = result["options"]
    return (f"{result['camera_samples']} camera samples over {t0:.2f}-{t1:.2f} s ({t1 - t0:.1f} s); camera latency "
            f"{o['camera_latency_s'] * 1e3:.1f} ms subtracted; {association(o['max_time_difference_s'])}")


def format_table(result: dict) -> str:
    """The human-readable tables ``spa evaluate`` prints."""
    truth = "; truth: against the twin's noise-free marker at the same times" if _has_truth_marker(result) else ""
    parts = [data_line(result), "", f"marker error against the camera [mm], the estimate interpolated at the camera "
             f"times{truth}", _text_table(marker_header(result), marker_rows(result)), "",
             own_times_title(result), _text_table(own_times_header(result), own_times_rows(result))]
    truth_table = truth_rows(result)
    if truth_table:
        conf = round(result["options"]["confidence"] * 100)
        parts += ["", f"against the twin's truth (NEES: mean [{conf} % band of the mean], d = 3 lengths, 9 states)",
                  _text_table(TRUTH_HEADER, truth_table)]
    if result.get("control") is not None:
        from controllers.experiment import format_control

        parts += ["", format_control(result["control"], result["control"].get("pressure_controller"))]
    return "\n".join(parts)
