"""The tables, PNG plots and markdown report of an evaluation result, on a synthetic bending path; and
that the metrics themselves import no matplotlib."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from estimation.estimate import Estimate
from estimation.evaluation.metrics import EvaluationError, evaluate
from models import params, pcc
from models.series import Series
from spa.report.markdown import REPORT_MARK, write_report
from spa.report.plots import PLOT_BINS, PLOT_NAMES, moving_mean, on_scale, with_breaks, write_plots
from spa.report.tables import format_table

ROOT = Path(__file__).resolve().parents[3]
PARAMS = params.default()
GEOM = PARAMS.geometry


def camera_of(t_s, p_m) -> Series:
    return Series(t_s, t_s.copy(), {f"position_m.{a}": p_m[:, i] for i, a in enumerate("xyz")})


def truth_of(t_s, q) -> Series:
    length = pcc.lengths_from_q(q, GEOM)
    phi, theta = pcc.phi_theta(q[:, 1:])
    fields = {"pressure_pa": np.full_like(length, 2.0e5), "length_m": length,
              "length_rate_m_s": np.gradient(length, t_s, axis=0), "arc_length_m": q[:, 0], "phi_rad": phi,
              "theta_rad": theta}
    fields |= {f"marker_position_m.{a}": v for a, v in zip("xyz", pcc.marker_position(q, GEOM).T, strict=True)}
    return Series(t_s, t_s.copy(), fields)


def estimate_of(name, t_s, q, length_error_m) -> Estimate:
    length = pcc.lengths_from_q(q, GEOM) + length_error_m
    x = np.hstack([np.full_like(length, 2.0e5), length, np.gradient(length, t_s, axis=0)])
    return Estimate(name, t_s, x, np.full((t_s.size, 9, 9), np.nan))


def bending(t_s) -> np.ndarray:
    return np.column_stack([0.147 + 0.003 * np.sin(t_s),
                            pcc.kappa_from_phi_theta(2 * np.pi * t_s / 5, np.radians(20.0))])


@pytest.fixture(scope="module")
def twin_like():
    """30 s of a bending path: camera with noise and a dropout, truth, and five methods (static-eq47 ten times
    worse than static)."""
    rng = np.random.default_rng(1)
    t = np.arange(0.0, 30.0, 0.005)
    t_cam = 0.003 + np.arange(0.0, 29.99, 0.01)
    keep = ~((t_cam > 12.0) & (t_cam < 12.4))
    cam = pcc.marker_position(bending(t_cam[keep]), GEOM)
    camera = camera_of(t_cam[keep], cam + rng.normal(0.0, 2e-4, cam.shape))
    ests = []
    for name, step, sd_m in (("static", 5, 5e-4), ("static-eq47", 5, 5e-3), ("ekf", 1, 3e-4), ("fixed-lag", 1, 2e-4),
                             ("batch", 1, 1.5e-4)):
        ts = t[::step]
        e = estimate_of(name, ts, bending(ts), rng.normal(0.0, sd_m, (ts.size, 3)))
        if not name.startswith("static"):
            e.cov[:] = np.diag([1e6] * 3 + [sd_m**2] * 3 + [1e-4] * 3)
        ests.append(e)
    return camera, truth_of(t, bending(t)), ests


def test_result_tables_plots_and_report(twin_like, tmp_path):
    camera, truth, ests = twin_like
    result = evaluate(camera, truth, ests, PARAMS)
    json.dumps(result, allow_nan=False)
    table = format_table(result)
    for name in ("static", "ekf", "fixed-lag", "batch", "NEES(l)"):
        assert name in table
    batch_rmse = f"{result['methods']['batch']['marker_error_mm']['rmse']:.3f}"
    assert batch_rmse in next(line for line in table.splitlines() if line.startswith("batch"))

    paths = write_plots(result, camera, truth, ests, PARAMS, tmp_path / "plots")
    assert [p.name for p in paths] == list(PLOT_NAMES)
    for p in paths:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and 5_000 < len(data) < 250_000

    report = tmp_path / "report.md"
    identified = PARAMS.replace(geometry=dataclasses.replace(GEOM, imu_mounting_rpy_deg=(1.5, -0.25, 30.0)))
    parameters = {e.method: ("the defaults", PARAMS) for e in ests} | {"batch": ("--params ident.toml", identified)}
    write_report(result, report, paths, title="validation-sine, seed 1", parameters=parameters)
    text = report.read_text()
    assert text.startswith("# validation-sine, seed 1\n") and text.endswith(f"\n{REPORT_MARK}\n")
    for needle in ("![marker error](plots/marker_error.png)", "| batch |", "4.1", "Against the twin's truth",
                   "| paper, Sec. 4.2.2, Fig. 3 | validation (sine pressures) | static inverse + IMU | 4.1 | 0.9 |",
                   f"| batch | {batch_rmse} |", "## Parameters",
                   "- static, static-eq47, ekf, fixed-lag: the defaults; the defaults (no value differs).",
                   "- batch: --params ident.toml; differs from the defaults: `geometry.imu_mounting_rpy_deg` = "
                   "[1.5, -0.25, 30] (default [1, -0.5, 30])."):
        assert needle in text
    truth_mean = f"{result['methods']['batch']['marker_error_vs_truth_mm']['mean']:.3f}"
    assert f"| batch | {batch_rmse} |" in text and truth_mean in next(
        line for line in text.splitlines() if line.startswith(f"| batch | {batch_rmse} |"))


def test_the_truth_marker_and_the_own_times_are_in_the_table(twin_like):
    camera, truth, ests = twin_like
    table = format_table(evaluate(camera, truth, ests, PARAMS)).splitlines()
    header = next(line for line in table if line.startswith("method") and "truth mean" in line)
    assert header.endswith("truth mean  truth rmse")
    own = next(i for i, line in enumerate(table) if "as evo associates them" in line)
    assert "camera nearest n" in table[own + 1] and "truth at estimate times n" in table[own + 1]
    static = next(line for line in table[own:] if line.startswith("static "))
    assert static.split()[1] == str(evaluate(camera, truth, ests, PARAMS)["methods"]["static"]
                                    ["marker_error_nearest_mm"]["n"])


def test_one_method_far_worse_does_not_set_the_shared_scale():
    assert on_scale({"static": 0.11, "static-eq47": 4.7, "ekf": 0.15, "batch": 0.16}) == (
        ["static", "ekf", "batch"], ["static-eq47"])
    assert on_scale({"ekf": 0.2, "batch": 0.1}) == (["ekf", "batch"], [])


def test_moving_mean_over_a_time_window():
    t = np.array([0.0, 0.1, 0.2, 0.3, 1.0])
    y = np.array([1.0, 2.0, 3.0, 4.0, 10.0])
    np.testing.assert_allclose(moving_mean(t, y, 0.25), [1.5, 2.0, 3.0, 3.5, 10.0])


def test_plotted_lines_keep_the_envelope_and_break_only_at_gaps():
    t = np.concatenate([np.arange(0.0, 100.0, 0.005), 101.0 + np.arange(0.0, 50.0, 0.005)])  # one 1 s gap
    y = np.random.default_rng(2).standard_normal(t.size)
    tp, yp = with_breaks(t, y, 0.04)
    assert np.isnan(tp).sum() == 1 and tp.size < 2 * 3 * PLOT_BINS
    gap = np.flatnonzero(np.isnan(tp))[0]
    assert (tp[gap - 1], tp[gap + 1]) == (t[19999], 101.0)
    assert (np.nanmin(yp), np.nanmax(yp)) == (y.min(), y.max())
    assert np.all(np.diff(tp[:gap]) > 0) and np.all(np.diff(tp[gap + 1:]) > 0)


def test_no_truth_means_no_truth_plot_or_table(twin_like, tmp_path):
    camera, _, ests = twin_like
    result = evaluate(camera, None, ests[1:2], PARAMS)
    paths = write_plots(result, camera, None, ests[1:2], PARAMS, tmp_path)
    assert [p.name for p in paths] == list(PLOT_NAMES[:4])
    write_report(result, tmp_path / "r.md", paths)
    assert "twin's truth" not in (tmp_path / "r.md").read_text().replace("none (not a twin log)", "")
    assert "NEES" not in format_table(result)


def test_plot_directory_that_is_a_file_is_an_evaluation_error(twin_like, tmp_path):
    camera, _, ests = twin_like
    result = evaluate(camera, None, ests[1:2], PARAMS)
    (tmp_path / "f").write_text("")
    with pytest.raises(EvaluationError, match="not a directory"):
        write_plots(result, camera, None, ests[1:2], PARAMS, tmp_path / "f")


def test_the_metrics_import_no_matplotlib():
    code = "import sys, estimation.evaluation.metrics; sys.exit('matplotlib' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code], cwd=ROOT).returncode == 0
