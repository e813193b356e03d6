"""``spa import`` and ``spa export`` as a user runs them: a twin log through a ROS 2 bag and a Motive take
gives the same estimates and figures; a TUM export scores as ``spa evaluate`` does; bad input is one line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from spa import io as logs
from tests.spa.cli_helpers import ROOT, ok, spa
from tests.spa.io.test_exchange_formats import MOTIVE_TAKE, write_bag

EXAMPLE_MAP = ROOT / "docs" / "examples" / "bench-map.toml"
NOT_COMPARED = {"status.tick_ms"}  # the fixed-lag's wall-clock tick time


def fails(result, *phrases: str) -> str:
    """A one-line ``spa: error`` with exit 2, no traceback; the line."""
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("spa: error: "), result.stderr
    for phrase in phrases:
        assert phrase in lines[0], lines[0]
    return lines[0]


def nothing_written(directory: Path, output: Path) -> None:
    assert not output.exists()
    assert not [p.name for p in directory.iterdir() if p.name.endswith(".partial")]


@pytest.fixture(scope="module")
def round_trip(tmp_path_factory) -> dict[str, Path]:
    """The brief's twin log (validation-sine, 5 s, seed 1), its bag and Motive take, the imported log, and
    both smoothed with every method."""
    d = tmp_path_factory.mktemp("round_trip")
    paths = {name: d / name for name in ("native.mcap", "bag", "motive", "params.toml", "imported.mcap",
                                         "native.est.mcap", "imported.est.mcap")}
    ok(spa("simulate", "validation-sine", "--duration", 5, "--seed", 1, "-o", paths["native.mcap"]))
    paths["params.toml"].write_bytes(logs.read_log(paths["native.mcap"]).attachments["params.toml"])
    ok(spa("export", paths["native.mcap"], "--format", "ros2", "-o", paths["bag"]))
    ok(spa("export", paths["native.mcap"], "--format", "motive", "--rigid-body", "tip-marker", "-o", paths["motive"]))
    imported = ok(spa("import", paths["bag"], "--map", EXAMPLE_MAP, "--motive", paths["motive"] / "camera.csv",
                      "--rigid-body", "tip-marker", "--params", paths["params.toml"], "-o", paths["imported.mcap"]))
    assert "the camera of" in imported.stderr and "replaces the map's [camera] position" in imported.stderr
    for log in ("native", "imported"):
        ok(spa("smooth", paths[f"{log}.mcap"], "--method", "all", "-o", paths[f"{log}.est.mcap"]))
    return paths


@pytest.mark.slow
def test_a_twin_log_through_a_bag_and_a_motive_take_gives_the_same_estimates(round_trip):
    native, imported = (logs.read_log(round_trip[f"{k}.est.mcap"]) for k in ("native", "imported"))
    estimates = sorted(t for t in native.channels if t.startswith("/estimate/"))
    assert len(estimates) == 10 and estimates == sorted(t for t in imported.channels if t.startswith("/estimate/"))
    # (per method its /state and its /tf frame tree)
    assert "/truth/state" in native.channels and "/truth/state" not in imported.channels  # a bag has no truth
    for topic in estimates:
        a, b = native.channels[topic], imported.channels[topic]
        assert np.array_equal(a.sample_time_s, b.sample_time_s), topic
        for name in sorted(set(a.fields) - NOT_COMPARED):
            x, y = np.asarray(a.fields[name]), np.asarray(b.fields[name])
            same = np.array_equal(x, y) if x.dtype.kind in "USO" else \
                np.allclose(x, y, rtol=1e-9, atol=0, equal_nan=True)
            assert same, (topic, name)
    camera_a, camera_b = native.channels["/camera/marker"], imported.channels["/camera/marker"]
    assert np.array_equal(camera_a.sample_time_s, camera_b.sample_time_s)
    assert np.allclose(camera_a.vector("position_m"), camera_b.vector("position_m"), rtol=1e-15, atol=0)


def _leaves(tree, prefix: str = "") -> dict[str, float]:
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in _leaves(sub, f"{prefix}.{key}").items()}
    if isinstance(tree, list):
        return {k: v for i, sub in enumerate(tree) for k, v in _leaves(sub, f"{prefix}[{i}]").items()}
    return {prefix: tree}


@pytest.mark.slow
def test_and_spa_evaluate_the_same_figures(round_trip):
    a, b = (json.loads(ok(spa("evaluate", round_trip[f"{k}.est.mcap"], "--json")).stdout)
            for k in ("native", "imported"))
    assert sorted(a["methods"]) == sorted(b["methods"])
    for method in a["methods"]:
        for part in ("marker_error_mm", "marker_error_axis_mm", "associated"):
            expected, got = _leaves(a["methods"][method][part]), _leaves(b["methods"][method][part])
            assert expected == pytest.approx(got, rel=1e-9, abs=0), (method, part)
    assert a["methods"]["batch"]["marker_error_mm"]["n"] == 500


def _read_tum(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rows = np.loadtxt(path, comments="#", ndmin=2)
    return rows[:, 0], rows[:, 1:4], rows[:, 4:8]


def _associated_errors_m(t_cam, p_cam, t_est, p_est, latency_s: float, max_dt_s: float) -> np.ndarray:
    """spa evaluate's rule, written out: the estimate at t_cam - latency, linearly between the two estimate
    samples around it, only if those are at most 2 max_dt apart (either interval, at a sample time)."""
    errors = []
    for t, p in zip(t_cam - latency_s, p_cam, strict=True):
        for i in {int(np.searchsorted(t_est, t, "right")) - 1, int(np.searchsorted(t_est, t, "left")) - 1}:
            if 0 <= i < t_est.size - 1 and t_est[i] <= t <= t_est[i + 1] and t_est[i + 1] - t_est[i] <= 2 * max_dt_s:
                w = (t - t_est[i]) / (t_est[i + 1] - t_est[i])
                errors.append(np.linalg.norm(p - ((1 - w) * p_est[i] + w * p_est[i + 1])))
                break
    return np.asarray(errors)


@pytest.mark.slow
def test_a_tum_export_scores_as_spa_evaluate(round_trip, tmp_path):
    est = round_trip["native.est.mcap"]
    ok(spa("export", est, "--format", "tum", "-o", tmp_path))
    names = sorted(p.name for p in tmp_path.glob("*.tum"))
    assert names == sorted([f"{m}.{k}.tum" for m in ("static", "static-eq47", "ekf", "fixed-lag", "batch")
                            for k in ("marker", "tip")] + ["camera.marker.tum", "truth.marker.tum", "truth.tip.tum"])
    latency_s = 0.004
    figures = json.loads(ok(spa("evaluate", est, "--json", "--camera-latency", latency_s)).stdout)
    t_cam, p_cam, q_cam = _read_tum(tmp_path / "camera.marker.tum")
    assert np.all(q_cam == [0, 0, 0, 1])  # a marker has no orientation
    for method, scored in figures["methods"].items():
        t_est, p_est, _ = _read_tum(tmp_path / f"{method}.marker.tum")
        errors_mm = 1e3 * _associated_errors_m(t_cam, p_cam, t_est, p_est, latency_s, 0.02)
        expected = scored["marker_error_mm"]
        assert errors_mm.size == expected["n"] > 400, method
        assert errors_mm.mean() == pytest.approx(expected["mean"], rel=1e-9), method
        assert np.sqrt(np.mean(errors_mm ** 2)) == pytest.approx(expected["rmse"], rel=1e-9), method
    # the tip: the estimate's own tip position, and a unit quaternion whose z axis is the PCC tangent
    log = logs.read_log(est)
    batch = log.channels["/estimate/batch/state"]
    t_tip, p_tip, q_tip = _read_tum(tmp_path / "batch.tip.tum")
    assert np.array_equal(t_tip, batch.sample_time_s)
    assert np.allclose(p_tip, batch.vector("tip_position_m"), rtol=0, atol=1e-9)  # positions are written to 1 nm
    assert np.allclose(np.linalg.norm(q_tip, axis=1), 1.0)
    x, y, z, w = q_tip.T
    tip_z = np.column_stack([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)])  # base_R_tip e_z
    phi, theta = batch.fields["phi_rad"], batch.fields["theta_rad"]
    tangent = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])
    assert np.allclose(tip_z, tangent, rtol=0, atol=1e-9)  # the PCC tip tangent, bent by theta towards phi


def test_a_csv_export_has_a_header_with_units_and_frames(run_log, tmp_path):
    ok(spa("export", run_log, "--format", "csv", "-o", tmp_path))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["camera.marker.csv", "truth.marker.csv", "truth.tip.csv"]
    head = (tmp_path / "truth.tip.csv").read_text().splitlines()[0]
    assert head == ("time_s,base_p_tip_x_m,base_p_tip_y_m,base_p_tip_z_m,base_R_tip_qx,base_R_tip_qy,base_R_tip_qz,"
                    "base_R_tip_qw")
    camera = np.loadtxt(tmp_path / "camera.marker.csv", delimiter=",", skiprows=1)
    native = logs.read_log(run_log).channels["/camera/marker"]
    assert np.array_equal(camera[:, 1:], native.vector("position_m"))


# --- bad input ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def small_bag(run_log, tmp_path_factory) -> Path:
    bag = tmp_path_factory.mktemp("small") / "bag"
    ok(spa("export", run_log, "--format", "ros2", "-o", bag))
    return bag


def _map(tmp_path: Path, old: str, new: str) -> Path:
    text = EXAMPLE_MAP.read_text()
    assert old in text
    path = tmp_path / "map.toml"
    path.write_text(text.replace(old, new))
    return path


def test_a_topic_the_map_names_but_the_bag_lacks(small_bag, tmp_path):
    bench_map = _map(tmp_path, 'topic = "/imu/gyro"', 'topic = "/imu/rates"')
    out = tmp_path / "out.mcap"
    fails(spa("import", small_bag, "--map", bench_map, "-o", out),
          "topic /imu/rates (the map's [imu] angular_velocity) is not in the bag", "/imu/gyro")
    nothing_written(tmp_path, out)


@pytest.mark.parametrize(("old", "new", "phrase"), [
    ('orientation = { topic = "/imu/orientation"', 'orientation = { topic = "/bench/chamber1/pressure"',
     "topic /bench/chamber1/pressure (sensor_msgs/msg/FluidPressure) does not fit the map's [imu] orientation "
     "(field 'orientation'): no field 'orientation'"),
    ('{ topic = "/mocap/marker/pose", field = "pose.position" }',
     '{ topic = "/imu/orientation", field = "orientation" }',
     "(sensor_msgs/msg/Imu) does not fit the map's [camera] position (field 'orientation'): expected 3 numbers, "
     "got a geometry_msgs/msg/Quaternion"),
    ('field = "data[3:6]"', 'field = "data[3:9]"', "has 6 numbers, the map reads [3:9]"),
])
def test_a_message_type_that_does_not_fit(small_bag, tmp_path, old, new, phrase):
    out = tmp_path / "out.mcap"
    fails(spa("import", small_bag, "--map", _map(tmp_path, old, new), "-o", out), phrase)
    nothing_written(tmp_path, out)


def test_an_empty_bag_and_a_file_that_is_no_bag(tmp_path):
    bag = write_bag(tmp_path / "empty", {"/bench/chamber1/pressure": ("sensor_msgs/msg/FluidPressure", [])})
    out = tmp_path / "out.mcap"
    fails(spa("import", bag, "--map", EXAMPLE_MAP, "-o", out), "the bag has no messages")
    (tmp_path / "notes.txt").write_text("not a bag")
    fails(spa("import", tmp_path / "notes.txt", "--map", EXAMPLE_MAP, "-o", out), "not a readable ROS 2 bag")
    fails(spa("import", tmp_path / "missing", "--map", EXAMPLE_MAP, "-o", out), "no such bag")
    nothing_written(tmp_path, out)


def test_a_motive_take_without_the_rigid_body(run_log, tmp_path):
    take = tmp_path / "take.csv"
    take.write_text(MOTIVE_TAKE, newline="")
    out = tmp_path / "out.mcap"
    fails(spa("import", run_log, "--motive", take, "--rigid-body", "marker", "-o", out),
          "no rigid body 'marker'", "(rigid bodies: Base, Tip)")
    fails(spa("import", run_log, "--motive", take, "-o", out), "--motive needs --rigid-body")
    nothing_written(tmp_path, out)


def test_a_motive_take_with_dropped_frames_warns_with_counts_and_skips_them(run_log, tmp_path):
    take = tmp_path / "take.csv"
    take.write_text(MOTIVE_TAKE, newline="")
    out = tmp_path / "out.mcap"
    result = ok(spa("import", run_log, "--motive", take, "--rigid-body", "Tip", "--time-offset", 0.5, "-o", out))
    warnings = [line for line in result.stderr.splitlines() if line.startswith("spa: warning: ")]
    assert any(re.search(r"1 of 4 frames have no position of 'Tip' \(not tracked\); they are skipped", w)
               for w in warnings), result.stderr
    assert any("replaces the log's /camera/marker" in w for w in warnings)
    log = logs.read_log(out)
    assert np.allclose(log.channels["/camera/marker"].sample_time_s, [0.5, 0.516667, 0.525])
    native = logs.read_log(run_log)
    assert sorted(log.channels) == sorted(native.channels) and log.attachments == native.attachments
    assert log.metadata["spa"]["created_by"] == "spa import" and "spa.1" in log.metadata


def test_an_export_bag_is_never_written_over(run_log, small_bag, tmp_path):
    fails(spa("export", run_log, "--format", "ros2", "-o", small_bag), "exists")
    fails(spa("export", run_log, "--format", "tum", "--method", "batch", "-o", tmp_path),
          "--method: no estimate of 'batch'")


def test_an_import_never_writes_over_its_bag_or_an_unwritable_export(run_log, small_bag, tmp_path):
    storage = next(f for f in small_bag.iterdir() if f.suffix == ".mcap")
    before = storage.read_bytes()
    fails(spa("import", small_bag, "--map", EXAMPLE_MAP, "-o", storage), "same file as the input BAG")
    assert storage.read_bytes() == before
    blocker = tmp_path / "afile"
    blocker.write_text("x")
    for fmt in ("tum", "ros2"):  # -o under a file: one line, not a traceback
        fails(spa("export", run_log, "--format", fmt, "-o", blocker / "sub"), "cannot write")


def test_an_export_with_nothing_to_write_or_no_method_is_one_line(run_log, tmp_path):
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(run_log.read_bytes()[:8])  # no camera, no estimate
    empty = spa("export", stub, "--format", "csv", "-o", tmp_path / "none")
    assert empty.returncode == 2 and "nothing to export as csv" in empty.stderr.strip().splitlines()[-1]
    assert not (tmp_path / "none").exists()
    no_method = spa("export", run_log, "--format", "tum", "--method", ",", "-o", tmp_path / "d")
    assert no_method.returncode == 2 and "--method needs at least one method name" in no_method.stderr
    assert "Traceback" not in empty.stderr + no_method.stderr and not (tmp_path / "d").exists()


def test_a_motive_import_names_the_source_of_params_toml(run_log, tmp_path):
    """The provenance and the summary line say where params.toml came from; a native log without one gave
    'params.toml from the input's' for an attachment that was not there."""
    take = tmp_path / "take.csv"
    take.write_text(MOTIVE_TAKE, newline="")
    with_params = ok(spa("import", run_log, "--motive", take, "--rigid-body", "Tip", "-o", tmp_path / "a.mcap"))
    assert f"params.toml from the input {run_log}" in with_params.stdout
    assert logs.read_log(tmp_path / "a.mcap").metadata["spa"]["params"] == f"the input {run_log}"
    native = logs.read_log(run_log)
    bare = tmp_path / "bare.mcap"
    logs.write_log(bare, [logs.Channel(t, native.schemas[t], logs.writable(s)[0]) for t, s in native.channels.items()
                          if native.schemas[t] in logs.SCHEMAS], native.metadata, {})
    result = ok(spa("import", bare, "--motive", take, "--rigid-body", "Tip", "-o", tmp_path / "b.mcap"))
    assert "no params.toml" in result.stdout and "params.toml from" not in result.stdout
    assert any("has no params.toml and no --params was given" in line for line in result.stderr.splitlines())
    out = logs.read_log(tmp_path / "b.mcap")
    assert out.metadata["spa"]["params"] == "none" and "params.toml" not in out.attachments
