"""`spa identify` as a user runs it (subprocesses): the identification scenario, and logs that lack
holds, the camera or a chamber's pressure."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

from models import params
from spa import io as logs
from tests.spa.cli_helpers import ok, rewrite, spa

NOMINAL = params.default()


@pytest.fixture(scope="module")
def ident_log(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("ident") / "ident.mcap"
    ok(spa("simulate", "identification", "--seed", 7, "-o", path))
    return path


@pytest.fixture(scope="module")
def short_log(tmp_path_factory) -> Path:
    """The first 60 s: chambers 1 and 2 stepped, chamber 3 never pressurised."""
    path = tmp_path_factory.mktemp("short") / "short.mcap"
    ok(spa("simulate", "identification", "--seed", 7, "--duration", 60, "-o", path))
    return path


@pytest.mark.slow
def test_identifies_the_twin_within_its_uncertainty(ident_log, tmp_path):
    out, report, far = tmp_path / "identified.toml", tmp_path / "report", tmp_path / "far.toml"
    stiffer = [[1.2 * v for v in row] for row in NOMINAL.chamber.stiffness_pa]
    far.write_text(f"[geometry]\nl0_m = {NOMINAL.geometry.l0_m + 0.005}\n[chamber]\nstiffness_pa = {stiffer}\n")
    ok(spa("identify", ident_log, "-o", out, "--report", report, "--params", far))  # 5 mm and 20 % off
    text = out.read_text()
    assert "# identified:" not in next(x for x in text.splitlines() if x.startswith("mass_kg ="))  # not asked
    for key in ("l0_m", "chamber_distance_m", "marker_offset_m", "imu_mounting_rpy_deg", "camera_base_rpy_deg"):
        line = next(x for x in text.splitlines() if x.startswith(key + " ="))
        assert "# identified:" in line and "std" in line
    got = params.load(out)  # a complete, valid parameter file
    assert tomllib.loads(text).keys() == NOMINAL.to_dict().keys()
    truth = logs.read_log(ident_log).params("truth_params.toml")
    # the tilt from the raw accelerometer: l0, d_mk and the physical mounting within the targets
    # (with the fused orientation alone l0 was up to 0.27 mm and the mounting 0.14 deg off, seeds 101-105)
    assert abs(got.geometry.l0_m - truth.geometry.l0_m) < 5e-5
    assert abs(got.geometry.marker_offset_m - truth.geometry.marker_offset_m) < 5e-5
    np.testing.assert_allclose(got.geometry.chamber_distance_m, truth.geometry.chamber_distance_m, atol=5e-5)
    np.testing.assert_allclose(got.geometry.imu_mounting_rpy_deg, truth.geometry.imu_mounting_rpy_deg, atol=0.05)
    assert "# identified:" in next(x for x in text.splitlines() if x.startswith("accel_bias_m_s2 ="))
    np.testing.assert_allclose(got.geometry.camera_base_rpy_deg, 0.0, atol=0.1)
    # the batch smoother's prior on its mounting correction at the identified mounting's own std
    line = next(x for x in text.splitlines() if x.startswith("imu_mounting_rpy_deg ="))
    std = max(float(v) for v in line.split("std [")[1].rstrip("]").split(","))
    assert got.estimator.imu_mounting_sigma_deg == pytest.approx(std, rel=1e-2) and std < 0.05
    on = np.asarray(NOMINAL.chamber.stiffness_strain) >= 0.01
    err = np.asarray(got.chamber.stiffness_pa)[:, on] / np.asarray(truth.chamber.stiffness_pa)[:, on] - 1.0
    assert np.max(np.abs(err)) < 0.015  # the nominal is up to 3 % off
    summary = json.loads((report / "report.json").read_text())
    assert summary["holds"] == 52 and summary["reduced_chi2"] < 3.0
    assert (report / "stiffness.png").stat().st_size > 0 and (report / "residuals.png").stat().st_size > 0


@pytest.mark.slow
def test_without_camera_the_geometry_is_not_identified_and_said(ident_log, tmp_path):
    no_cam = rewrite(ident_log, tmp_path / "no_cam.mcap", drop=("/camera/marker",))
    out = tmp_path / "p.toml"
    result = ok(spa("identify", no_cam, "-o", out, "--what", "stiffness,geometry,mounting"))
    assert "not identified: geometry: not identified: the log has no /camera/marker" in result.stdout
    got = params.load(out)
    assert got.geometry.l0_m == NOMINAL.geometry.l0_m
    assert got.chamber.stiffness_pa != NOMINAL.chamber.stiffness_pa
    assert got.geometry.imu_mounting_rpy_deg != NOMINAL.geometry.imu_mounting_rpy_deg


@pytest.mark.slow
def test_a_chamber_never_pressurised_is_said_and_the_rest_identified(short_log, tmp_path):
    out = tmp_path / "p.toml"
    result = ok(spa("identify", short_log, "-o", out))
    assert "chamber 3: never pressurised" in result.stdout
    assert "stiffness, geometry: not identified from the holds: fewer than 3 common-mode" in result.stdout
    got = params.load(out)
    assert got.chamber == NOMINAL.chamber and got.geometry.l0_m == NOMINAL.geometry.l0_m
    line = next(x for x in out.read_text().splitlines() if x.startswith("imu_mounting_rpy_deg ="))
    assert "batch smoother's mounting correction" in line  # no staircase: the mounting as without holds
    assert got.estimator == NOMINAL.estimator  # no std: the smoother's prior on the mounting stays nominal


def test_bad_what_is_one_line(run_log, tmp_path):
    result = spa("identify", run_log, "-o", tmp_path / "p.toml", "--what", "stiffness,colour")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [
        "spa: error: --what: unknown 'colour' (choose from stiffness,geometry,mounting,dynamics)"]
    assert not (tmp_path / "p.toml").exists()


def test_only_stiffness_asked_from_a_log_without_holds_is_an_error(run_log, tmp_path):
    result = spa("identify", run_log, "-o", tmp_path / "p.toml", "--what", "stiffness")
    assert result.returncode == 2 and "settled holds in the logs" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_report_over_an_input_is_refused(run_log, tmp_path):
    log = tmp_path / "report.md"
    log.write_bytes(run_log.read_bytes())
    result = spa("identify", log, "-o", tmp_path / "p.toml", "--report", tmp_path)
    assert result.returncode == 2 and "--report report.md is the same file as the input LOG" in result.stderr
    assert log.read_bytes() == run_log.read_bytes() and not (tmp_path / "p.toml").exists()


def test_an_output_inside_its_own_report_or_a_report_over_a_file_is_refused(run_log, tmp_path):
    inside = spa("identify", run_log, "-o", tmp_path / "rep" / "report.md", "--report", tmp_path / "rep")
    assert inside.returncode == 2 and "the report in" in inside.stderr and "would overwrite it" in inside.stderr
    taken = tmp_path / "taken"
    taken.write_text("x")
    over = spa("identify", run_log, "-o", tmp_path / "p.toml", "--report", taken)
    assert over.returncode == 2
    assert over.stderr.strip().splitlines() == [f"spa: error: --report {taken}: not a directory"]
    assert taken.read_text() == "x" and not (tmp_path / "p.toml").exists() and not (tmp_path / "rep").exists()


@pytest.mark.slow
def test_dynamics_when_asked_with_its_report(short_log, tmp_path):
    out, report = tmp_path / "dyn.toml", tmp_path / "report"
    ok(spa("identify", short_log, "--what", "dynamics", "--dynamics-evaluations", 24, "-o", out, "--report", report))
    lines = out.read_text().splitlines()
    for key in ("mass_kg", "damping_ns_m", "flow_coefficient"):
        assert "# identified: global search, CMA-ES" in next(x for x in lines if x.startswith(key + " ="))
    summary = json.loads((report / "report.json").read_text())["dynamics"]
    assert summary["method"] == "cma" and summary["cost_after"] <= summary["cost_before"] and summary["steps"] > 0
    assert (report / "step_fits.png").stat().st_size > 0


@pytest.mark.parametrize("flags", [("--seed", -1), ("--dynamics-evaluations", 0)])
def test_dynamics_options_are_checked(short_log, tmp_path, flags):
    result = spa("identify", short_log, "--what", "dynamics", *flags, "-o", tmp_path / "x.toml")
    assert result.returncode == 2 and result.stderr.startswith("spa: error: ") and "Traceback" not in result.stderr
    assert not (tmp_path / "x.toml").exists()


def test_a_log_given_twice_is_read_once(run_log, tmp_path):
    """The same file twice (or a copy of the same run) would count its holds twice and shrink every std by
    sqrt(2): read once, with a one-line warning each."""
    copy = tmp_path / "copy.mcap"
    copy.write_bytes(run_log.read_bytes())
    out = tmp_path / "p.toml"
    result = ok(spa("identify", run_log, run_log, copy, "-o", out, "--what", "mounting"))
    warnings = [x for x in result.stderr.splitlines() if "read once" in x]
    assert warnings == [f"spa: warning: LOG {run_log}: the same file as {run_log}; read once",
                        f"spa: warning: LOG {copy}: a copy of {run_log} (run "
                        f"{warnings[1].split('(run ')[1].split(')')[0]}); read once"]
    assert out.read_text().splitlines()[0].startswith(f"# spa identify {run_log} (parameters:")


@pytest.mark.slow
def test_modal_dynamics_when_asked_are_written_as_modal(short_log, tmp_path):
    out, report = tmp_path / "dyn.toml", tmp_path / "report"
    ok(spa("identify", short_log, "--what", "dynamics", "--dynamics", "modal", "--dynamics-evaluations", 24, "-o", out,
           "--report", report))
    lines = out.read_text().splitlines()
    assert next(x for x in lines if x.startswith("dynamics =")).startswith('dynamics = "modal"  # identified')
    for key in ("axial_mass_kg", "bending_mass_kg", "axial_damping_ns_m", "bending_damping_ns_m"):
        assert "# identified: global search, CMA-ES" in next(x for x in lines if x.startswith(key + " ="))
    assert "# identified" not in next(x for x in lines if x.startswith("mass_kg ="))  # the lumped ones not fitted
    assert params.load(out).chamber.dynamics == "modal"
    assert "chamber.dynamics" in json.loads((report / "report.json").read_text())["identified"]


def test_dynamics_model_without_dynamics_is_refused(short_log, tmp_path):
    result = spa("identify", short_log, "--what", "stiffness", "--dynamics", "modal", "-o", tmp_path / "x.toml")
    assert result.returncode == 2 and result.stderr.strip() == (
        "spa: error: --dynamics: the mass and damping to fit; it needs --what ...,dynamics")
    assert not (tmp_path / "x.toml").exists()
