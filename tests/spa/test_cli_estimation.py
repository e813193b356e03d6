"""`spa smooth`, `spa evaluate` and `spa bench` as a user runs them (subprocesses), on short twin logs."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from models.series import Series
from spa import io as logs
from tests.spa.cli_helpers import ok, rewrite, spa

METHODS = ("static", "static-eq47", "ekf", "fixed-lag", "batch")
STATS = {"rmse", "mean", "median", "std", "min", "max", "n"}


@pytest.fixture(scope="session")
def smoothed(run_log, tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    out = tmp_path_factory.mktemp("smoothed") / "all.est.mcap"
    return out, ok(spa("smooth", run_log, "--method", "all", "-o", out))


def assert_carries_input(run_log: Path, out: Path, methods) -> logs.LogData:
    """The output has every input channel unchanged, plus an estimate, a visual and a tip frame per method, and
    the sensors' drawing."""
    src, dst = logs.read_log(run_log), logs.read_log(out)
    new = {t for m in methods for t in (f"/estimate/{m}/state", f"/visual/estimate/{m}", f"/estimate/{m}/tf")}
    new |= {"/visual/camera", "/visual/frames/camera", "/visual/frames/imu"}
    assert set(dst.channels) == set(src.channels) | new
    for topic, series in src.channels.items():
        copy = dst.channels[topic]
        np.testing.assert_array_equal(copy.sample_time_s, series.sample_time_s)
        np.testing.assert_array_equal(copy.arrival_time_s, series.arrival_time_s)
        for name, values in series.fields.items():
            np.testing.assert_array_equal(copy.fields[name], values)
    assert dst.attachments == src.attachments | {f"estimate_params.{m}.toml":
                                                 dst.attachments[f"estimate_params.{m}.toml"] for m in methods}
    for m in methods:  # the parameters each estimate was made with: here the log's, at the grid rate used
        assert dst.params(f"estimate_params.{m}.toml").geometry == src.params().geometry
    assert dst.metadata["spa.1"] == src.metadata["spa"]
    assert dst.metadata["spa"]["run_id"] == src.metadata["spa"]["run_id"]
    assert dst.metadata["spa"]["created_by"] == "spa smooth"
    assert dst.metadata["spa"]["methods"] == ",".join(methods)
    for m in methods:
        assert dst.schemas[f"/estimate/{m}/state"] == "spa.ChamberEstimate"
        assert dst.schemas[f"/visual/estimate/{m}"] == "foxglove.SceneUpdate"
        lengths = dst.channels[f"/estimate/{m}/state"].fields["length_m"]
        assert len(lengths) > 0 and np.all(np.abs(lengths - 0.145) < 0.02)  # chamber lengths near l0 = 0.14 m
    return dst


@pytest.mark.parametrize("method", METHODS)
def test_smooth_one_method(run_log, tmp_path, method):
    out = tmp_path / "out.mcap"
    result = ok(spa("smooth", run_log, "--method", method, "-o", out))
    warm_up, first = result.stdout.splitlines()[:2]
    assert warm_up.startswith("warm-up: ") and first.startswith(f"{method}: ")
    assert "x real time" in result.stdout and f"wrote {out}" in result.stdout
    dst = assert_carries_input(run_log, out, [method])
    if method == "batch":
        assert int(dst.metadata["spa"]["batch_iterations"]) >= 1


def test_smooth_all(run_log, smoothed):
    out, result = smoothed
    assert [line.split(":")[0] for line in result.stdout.splitlines()[:6]] == ["warm-up", *METHODS]
    assert result.stderr == ""
    visual = logs.read_log(out).channels
    colours = {tuple(visual[f"/visual/estimate/{m}"].fields["color_rgba"][0]) for m in METHODS}
    assert len(colours) == len(METHODS) and tuple(visual["/visual/actuator"].fields["color_rgba"][0]) not in colours
    assert set(np.round(np.diff(visual["/visual/estimate/batch"].sample_time_s), 6)) == {0.02}  # 50 Hz
    assert_carries_input(run_log, out, METHODS)


def test_smooth_default_output_rate_and_params(run_log, tmp_path):
    log = tmp_path / "copy.mcap"
    log.write_bytes(run_log.read_bytes())
    params = tmp_path / "params.toml"
    params.write_text("[estimator]\nrate_hz = 50.0\n")
    ok(spa("smooth", log, "--method", "ekf", "--params", params, "--rate", 100))
    dst = logs.read_log(tmp_path / "copy.est.mcap")
    assert dst.metadata["spa"]["rate_hz"] == "100.0" and dst.metadata["spa"]["params"] == str(params)
    assert np.allclose(np.diff(dst.channels["/estimate/ekf/state"].sample_time_s), 0.01)


def test_smooth_reports_rejected_samples(run_log, tmp_path):
    def corrupt(topic, s):
        t, f = s.sample_time_s.copy(), {k: v.copy() for k, v in s.fields.items()}
        if topic == "/bench/pressure":
            f["chamber_pa"][10, 0] = np.nan
            f["chamber_pa"][20] = np.nan
        elif topic == "/imu/orientation":
            t[50] = t[49]  # a duplicated sample time
        elif topic == "/imu/gyro":
            t[100] = t[98] - 1e-4  # older than an earlier sample
        return Series(t, s.arrival_time_s, f)

    log = rewrite(run_log, tmp_path / "corrupt.mcap", corrupt)
    result = ok(spa("smooth", log, "--method", "ekf"))
    assert result.stderr.splitlines() == [
        "spa: warning: /bench/pressure: 2 samples rejected (2 NaN, 0 duplicated, 0 out of order)",
        "spa: warning: /imu/orientation: 1 samples rejected (0 NaN, 1 duplicated, 0 out of order)",
        "spa: warning: /imu/gyro: 1 samples rejected (0 NaN, 0 duplicated, 1 out of order)"]
    record = logs.read_log(tmp_path / "corrupt.est.mcap").metadata["spa"]
    assert record["rejected /bench/pressure"] == "nan=2 implausible=0 out_of_span=0 duplicate=0 out_of_order=0"
    assert record["rejected /imu/gyro"] == "nan=0 implausible=0 out_of_span=0 duplicate=0 out_of_order=1"


def test_a_file_too_short_for_a_footer_is_one_line(run_log, tmp_path):
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(run_log.read_bytes()[:8])
    for args in (("inspect", stub), ("smooth", stub, "-o", tmp_path / "e.mcap")):
        result = spa(*args)
        assert "Traceback" not in result.stderr and result.returncode in (0, 2), result.stderr


def test_smooth_salvages_a_truncated_log(run_log, tmp_path):
    data = run_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    result = ok(spa("smooth", cut, "--method", "ekf"))
    assert len(result.stderr.splitlines()) == 1 and result.stderr.startswith("spa: warning: log truncated at byte")
    salvaged = logs.read_log(cut).channels["/bench/pressure"]
    out = logs.read_log(tmp_path / "cut.est.mcap")
    assert len(out.channels["/bench/pressure"]) == len(salvaged) > 0
    last_s = out.channels["/estimate/ekf/state"].sample_time_s[-1]
    assert last_s == pytest.approx(salvaged.sample_time_s.max(), abs=0.01)


def test_smooth_without_imu_is_degraded_and_static_needs_it(run_log, tmp_path):
    log = rewrite(run_log, tmp_path / "no_imu.mcap", drop=("/imu/orientation", "/imu/gyro"))
    result = ok(spa("smooth", log, "--method", "batch"))
    assert result.stderr.splitlines() == ["spa: warning: the log has no IMU samples (/imu/orientation, /imu/gyro): "
                                          "the estimate is degraded to pressure + dynamics (lengths from the "
                                          "stiffness curve, no bending information)"]
    assert "/estimate/batch/state" in logs.read_log(tmp_path / "no_imu.est.mcap").channels
    result = spa("smooth", log, "--method", "static", "-o", tmp_path / "static.mcap")
    assert result.returncode == 2 and not (tmp_path / "static.mcap").exists()
    assert result.stderr.splitlines() == ["spa: error: static: the static inverse model needs /imu/orientation "
                                          "samples; the log has none"]


@pytest.mark.parametrize("case", ["missing", "not-mcap", "no-pressure", "rate-0", "unknown-param", "short-lag",
                                  "shape-gamma"])
def test_smooth_bad_input_is_one_line_and_no_output(run_log, tmp_path, case):
    log, extra = run_log, []
    if case == "missing":
        log = tmp_path / "missing.mcap"
    elif case == "not-mcap":
        log = tmp_path / "notes.mcap"
        log.write_text("just some text\n")
    elif case == "no-pressure":
        log = rewrite(run_log, tmp_path / "no_pressure.mcap", drop=("/bench/pressure",))
    elif case == "rate-0":
        extra = ["--rate", "0"]
    elif case == "unknown-param":
        (tmp_path / "p.toml").write_text("[estimator]\nrate_hz = 100.0\nwindow_s = 2.0\n")
        extra = ["--params", tmp_path / "p.toml"]
    elif case == "shape-gamma":
        extra = ["--shape", "two-piece", "--imu-model", "gamma"]
    else:
        extra = ["--method", "fixed-lag", "--lag", "0.004"]
    out = tmp_path / "out" / "est.mcap"
    result = spa("smooth", log, "-o", out, *extra)
    assert result.returncode == 2 and result.stdout == ""
    assert len(result.stderr.splitlines()) == 1 and result.stderr.startswith("spa: error: ")
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "out").exists()
    expected = {"missing": "no such file", "not-mcap": "not an MCAP file", "no-pressure": "/bench/pressure",
                "rate-0": "--rate must be > 0 Hz, got 0", "unknown-param": "unknown key 'window_s'",
                "short-lag": "must exceed two grid steps",
                "shape-gamma": "--shape two-piece has the tilt IMU factor only"}[case]
    assert expected in result.stderr


def test_evaluate_json(run_log, smoothed):
    out, _ = smoothed
    result = ok(spa("evaluate", run_log, out, "--json"))
    methods = json.loads(result.stdout)["methods"]
    assert list(methods) == list(METHODS)
    for m in methods.values():
        assert set(m["marker_error_mm"]) == STATS and m["marker_error_mm"]["n"] > 150
        assert 0 < m["marker_error_mm"]["mean"] < 10.0  # mm, on a 2 s log
    assert methods["batch"]["nees"] is not None and methods["static"]["nees"] is None
    for m in methods.values():  # a twin log: the truth's marker too, and the nearest-sample association
        for field in ("marker_error_vs_truth_mm", "marker_error_nearest_mm",
                      "marker_error_vs_truth_at_estimate_times_mm"):
            assert set(m[field]) == STATS and m[field]["n"] > 60  # the 40 Hz static ones: 80 samples in 2 s
        assert m["marker_error_vs_truth_mm"]["n"] == m["marker_error_mm"]["n"]
    assert methods["static"]["marker_error_nearest_mm"]["n"] < methods["batch"]["marker_error_nearest_mm"]["n"]


def test_evaluate_table_plots_report_and_method_filter(smoothed, tmp_path):
    out, _ = smoothed
    report = tmp_path / "report" / "r.md"
    result = ok(spa("evaluate", out, "--methods", "batch,ekf", "--plots", tmp_path / "plots", "--report", report))
    rows = [line.split()[0] for line in result.stdout.splitlines() if line.startswith(("batch", "ekf", "static"))]
    assert rows == ["ekf", "batch"] * 3  # the marker table, the one at the estimate's own times, the truth table
    assert "marker error against the camera [mm]" in result.stdout
    assert (tmp_path / "plots" / "marker_error.png").stat().st_size > 0
    text = report.read_text()
    assert text.startswith("# Estimation accuracy: validation-sine, 2.0 s, seed 1")
    assert "](../plots/marker_error.png)" in text
    assert "- ekf, batch: its estimate_params.<method>.toml attachment in all.est.mcap; the defaults" in text


def test_evaluate_later_file_wins(run_log, smoothed, tmp_path):
    out, _ = smoothed

    def shifted(topic, s):
        return Series(s.sample_time_s, s.arrival_time_s, {**s.fields, "length_m": s.fields["length_m"] + 2e-3})

    other = tmp_path / "other.mcap"
    log = logs.read_log(out, topics=["/estimate/batch/state"])
    logs.write_log(other, [logs.Channel("/estimate/batch/state", "spa.ChamberEstimate",
                                        shifted("", log.channels["/estimate/batch/state"]))])
    first = json.loads(ok(spa("evaluate", run_log, out, "--json", "--methods", "batch")).stdout)
    result = ok(spa("evaluate", run_log, out, other, "--json", "--methods", "batch"))
    assert result.stderr.splitlines() == [f"spa: warning: {other}: no run_id; cannot check that it is an estimate of "
                                          f"{run_log}",
                                          f"spa: warning: batch: the estimate in {other} replaces the one in {out}"]
    later = json.loads(result.stdout)
    mean_mm = [r["methods"]["batch"]["marker_error_mm"]["mean"] for r in (first, later)]
    assert mean_mm[1] > mean_mm[0] + 1


@pytest.mark.parametrize("case", ["no-camera", "no-estimates", "unknown-method"])
def test_evaluate_bad_input_is_one_line(run_log, smoothed, tmp_path, case):
    out, _ = smoothed
    if case == "no-camera":
        args = [rewrite(out, tmp_path / "no_camera.mcap", drop=("/camera/marker",))]
    elif case == "no-estimates":
        args = [run_log]
    else:
        args = [run_log, out, "--methods", "batch,kalman"]
    result = spa("evaluate", *args, "--plots", tmp_path / "plots")
    assert result.returncode == 2 and result.stdout == "" and "Traceback" not in result.stderr
    expected = {"no-camera": "spa: error: the log has no /camera/marker samples",
                "no-estimates": "spa: error: no /estimate/<method>/state channel in",
                "unknown-method": "spa: error: --methods: no estimate of 'kalman'"}[case]
    assert len(result.stderr.splitlines()) == 1 and result.stderr.startswith(expected)
    assert not (tmp_path / "plots").exists()


def test_metadata_history_is_shifted():
    from spa.pipeline import history as _history

    assert _history({"spa": {"a": "1"}, "spa.1": {"b": "2"}, "extra": {"c": "3"}}) == {
        "spa.1": {"a": "1"}, "spa.2": {"b": "2"}, "extra": {"c": "3"}}


def test_bench_json_keys():
    result = ok(spa("bench", "--json", "--twin-duration", 1, "--offline-duration", 3, "--online-duration", 2))
    out = json.loads(result.stdout)
    for key in ("online_tick_ms", "online_tick_ms_2s"):
        assert set(out[key]) == {"median", "p99", "max", "n"} and 195 <= out[key]["n"] <= 201  # 1 s after warm-up
        assert 0 < out[key]["median"] <= out[key]["p99"] <= out[key]["max"]
    assert out["offline_realtime_factor"] > 0 and out["twin_realtime_factor"] > 0
    assert out["offline"]["duration_s"] == pytest.approx(3.0) and out["online_rss_mb"]["after"] > 0
    closed = out["closed_loop"]
    assert set(closed["tick_ms"]) == {"median", "p99", "max"} and 0 < closed["ticks"] <= 401  # 200 Hz at most: a
    # tick that overruns its period delays the next (real-time semantics), so a loaded machine runs fewer
    assert closed["duration_s"] == pytest.approx(2.0) and 0 <= closed["deadline_misses"] <= closed["ticks"]


def test_identify_writes_a_parameter_file_the_estimators_accept(run_log, tmp_path):
    out = tmp_path / "identified.toml"
    result = ok(spa("identify", run_log, "-o", out))
    assert "imu_mounting_rpy_deg" in result.stdout
    assert "no settled holds in the logs" in result.stdout  # a 2 s sine: the mounting by the smoother
    from models import params

    identified = params.load(out)
    assert identified.geometry.imu_mounting_rpy_deg != params.default().geometry.imu_mounting_rpy_deg
    assert identified.chamber == params.default().chamber
    ok(spa("smooth", run_log, "--method", "static", "--params", out, "-o", tmp_path / "cal.mcap"))


def test_identify_bad_input(run_log, tmp_path):
    no_imu = rewrite(run_log, tmp_path / "no_imu.mcap", drop=("/imu/gyro",))
    for args in (("identify", tmp_path / "missing.mcap", "-o", tmp_path / "a.toml"),
                 ("identify", no_imu, "-o", tmp_path / "b.toml")):
        result = spa(*args)
        assert result.returncode == 2 and "Traceback" not in result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "b.toml").exists()
