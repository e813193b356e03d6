"""Foxglove without truth: ``spa smooth`` on a bench-like log (no ``/truth/state``, ``/tf``, ``/visual/actuator``)
writes a frame tree from each estimate, the camera's marker and the IMU's frame, every message valid by the
vendored official schemas."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from mcap.reader import make_reader

from estimation.estimate import Estimate
from models import orientation, pcc
from models.params import load
from models.series import Series
from spa import io
from spa.io.schemas import SCHEMAS
from tests.spa.cli_helpers import ok, rewrite, spa

TRUTH = ("/truth/state", "/tf", "/visual/actuator")


@pytest.fixture(scope="module")
def bench_estimates(run_log, tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    bench = rewrite(run_log, d / "bench.mcap", drop=TRUTH)
    out = d / "bench.est.mcap"
    ok(spa("smooth", bench, "--method", "all", "-o", out))
    return bench, out


def test_each_estimate_has_its_tip_frame(bench_estimates):
    _, out = bench_estimates
    log = io.read_log(out)
    params = log.params()
    assert not set(TRUTH) & set(log.channels)
    for method in ("static", "static-eq47", "ekf", "fixed-lag", "batch"):
        state, tf = log.channels[f"/estimate/{method}/state"], log.channels[f"/estimate/{method}/tf"]
        assert set(tf.fields["parent_frame_id"]) == {"base"} and set(tf.fields["child_frame_id"]) == {f"{method}/tip"}
        at = np.searchsorted(state.sample_time_s, tf.sample_time_s)
        assert np.array_equal(state.sample_time_s[at], tf.sample_time_s)
        # the frame's origin is the estimate's tip (Eq. 12), its rotation base_R_tip of the same state
        np.testing.assert_allclose(tf.vector("translation"), state.vector("tip_position_m")[at], atol=2e-9)
        est = Estimate.from_series(method, state.select(at))
        base_r_tip = pcc.tip_pose(est.q(params))[0]
        # (here from the lengths as written, to 1 nm: ~1e-7 rad over the chambers' ~1 cm spacing)
        np.testing.assert_allclose(orientation.matrix_from_quat(tf.vector("rotation")), base_r_tip, atol=1e-6)
        # 50 Hz at most: the first state in each 20 ms slot
        slots = np.floor(tf.sample_time_s * 50.0 + 1e-9)
        assert np.all(np.diff(slots) >= 1)


def test_the_camera_marker_and_the_imu_frame_are_drawn(bench_estimates):
    bench, out = bench_estimates
    log, source = io.read_log(out), io.read_log(bench)
    geometry = log.params().geometry
    camera = source.channels["/camera/marker"]
    scene = log.channels["/visual/camera"]
    np.testing.assert_array_equal(scene.sample_time_s, camera.sample_time_s)
    assert set(scene.fields["frame_id"]) == {"camera"}
    np.testing.assert_array_equal(scene.fields["marker_points_m"][:, 0], camera.vector("position_m"))
    frames = log.channels["/visual/frames/camera"]
    assert set(frames.fields["child_frame_id"]) == {"camera"} and len(frames) == len(camera)
    np.testing.assert_array_equal(frames.vector("translation"),
                                  np.tile([0.0, 0.0, -geometry.camera_top_offset_m], (len(frames), 1)))
    imu, drawn = source.channels["/imu/orientation"], log.channels["/visual/frames/imu"]
    assert set(drawn.fields["child_frame_id"]) == {"imu"}
    np.testing.assert_array_equal(drawn.vector("rotation"), imu.vector("orientation"))
    np.testing.assert_array_equal(drawn.arrival_time_s, imu.arrival_time_s)


def test_every_drawn_message_is_valid_by_the_official_schema(bench_estimates):
    jsonschema = pytest.importorskip("jsonschema")
    _, out = bench_estimates
    topics = ["/visual/camera", "/visual/frames/camera", "/visual/frames/imu", "/estimate/batch/tf",
              "/visual/estimate/batch"]
    seen = set()
    with open(out, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages(topics=topics):
            if channel.topic in seen:
                continue
            seen.add(channel.topic)
            assert schema.name.startswith("foxglove.")
            jsonschema.validate(json.loads(message.data), SCHEMAS[schema.name])
    assert seen == set(topics)


def test_the_camera_frame_puts_the_marker_where_eq_45_has_it():
    from spa import pipeline

    geometry = dataclasses.replace(load(None).geometry, camera_top_offset_m=0.02)  # the default d_top is 0
    q = np.array([[0.145, 3.0, -2.0]])  # l_a [m], kappa [1/m]
    cam_p_marker = pcc.marker_position(q, geometry)
    base_p_marker = pcc.point_position_with_jacobian(q, geometry.marker_offset_m)[0]
    t = np.zeros(1)
    camera = Series(t, t, {f"position_m.{a}": cam_p_marker[:, i] for i, a in enumerate("xyz")})
    drawn = {c.topic: c.series for c in pipeline.sensor_visual_channels({"/camera/marker": camera}, geometry)}
    base_p_camera = drawn["/visual/frames/camera"].vector("translation")
    np.testing.assert_allclose(base_p_camera + drawn["/visual/camera"].fields["marker_points_m"][:, 0], base_p_marker,
                               atol=1e-12)
