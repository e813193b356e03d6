"""Shared fixtures: a small synthetic log with every channel kind (no twin needed)."""

from __future__ import annotations

import numpy as np
import pytest

from models.series import Series


def _stream(rng, rate_hz: float, duration_s: float, latency_s: float, jitter_s: float = 0.0):
    """Sample times on a grid and arrival times after a jittered latency, in arrival order."""
    sample = np.arange(int(duration_s * rate_hz)) / rate_hz
    arrival = sample + latency_s + jitter_s * rng.random(sample.size)
    order = np.argsort(arrival, kind="stable")
    return sample[order], arrival[order]


def _synthetic_channels(duration_s: float = 2.0, seed: int = 0) -> list:
    """Every channel kind of the log format, with NaNs, gaps and out-of-order sample times."""
    from spa import io

    rng = np.random.default_rng(seed)
    out = []

    t, a = _stream(rng, 1000.0, duration_s, 0.001)
    chamber = 2.0e5 + 3.0e4 * rng.standard_normal((t.size, 3))
    chamber[5, 1] = np.nan
    out.append(io.Channel("/bench/pressure", "spa.Pressure", Series(t, a, {
        "chamber_pa": chamber, "supply_pa": 4.0e5 + rng.standard_normal(t.size),
        "atmosphere_pa": np.full(t.size, 101325.0)})))

    t, a = _stream(rng, 200.0, duration_s, 0.0)
    out.append(io.Channel("/bench/valve_command", "spa.ValveCommand", Series(t, a, {
        "input_m2": 1e-7 * rng.standard_normal((t.size, 3)), "voltage_v": rng.uniform(-10, 10, (t.size, 3))})))

    t, a = _stream(rng, 40.0, duration_s, 0.015, jitter_s=0.05)  # jitter > period: sample order not monotonic
    q = rng.standard_normal((t.size, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    out.append(io.Channel("/imu/orientation", "spa.ImuOrientation", Series(t, a, {
        f"orientation.{c}": q[:, i] for i, c in enumerate("xyzw")})))

    t, a = _stream(rng, 200.0, duration_s, 0.015, jitter_s=0.003)
    w = 0.1 * rng.standard_normal((t.size, 3))
    out.append(io.Channel("/imu/gyro", "spa.ImuGyro", Series(t, a, {
        f"angular_velocity_rad_s.{c}": w[:, i] for i, c in enumerate("xyz")})))

    t, a = _stream(rng, 100.0, duration_s, 0.008)
    visible = (t < 0.5) | (t > 0.7)  # a dropout
    t, a = t[visible], a[visible]
    p = 0.01 * rng.standard_normal((t.size, 3))
    p[3] = np.nan
    out.append(io.Channel("/camera/marker", "spa.MarkerPosition", Series(t, a, {
        f"position_m.{c}": p[:, i] for i, c in enumerate("xyz")})))

    t, a = _stream(rng, 200.0, duration_s, 0.0)
    state = {"pressure_pa": 2e5 + rng.standard_normal((t.size, 3)), "length_m": 0.14 + 1e-3 * rng.random((t.size, 3)),
             "length_rate_m_s": 1e-2 * rng.standard_normal((t.size, 3)), "arc_length_m": 0.14 + 1e-3 * rng.random(t.size),
             "phi_rad": rng.uniform(0, 2 * np.pi, t.size), "theta_rad": rng.uniform(0, 0.5, t.size)}
    state |= {f"{k}.{c}": 0.1 * rng.standard_normal(t.size) for k in ("tip_position_m", "marker_position_m")
              for c in "xyz"}
    out.append(io.Channel("/truth/state", "spa.ChamberState", Series(t, a, state | {
        "gyro_bias_rad_s": 1e-3 * rng.standard_normal((t.size, 3))})))
    estimate = {k: v + 1e-3 for k, v in state.items()}
    estimate |= {"covariance": rng.random((t.size, 81)), "marker_covariance_m2": rng.random((t.size, 9)),
                 "status.iterations": rng.integers(1, 5, t.size).astype(float), "status.converged": np.ones(t.size)}
    out.append(io.Channel("/estimate/fixed_lag/state", "spa.ChamberEstimate", Series(t, a + 0.002, estimate)))

    t = np.arange(int(duration_s * 50)) / 50.0
    arc = rng.standard_normal((t.size, 8, 3)) * 0.05
    out.append(io.Channel("/visual/actuator", "foxglove.SceneUpdate", io.arc_scene_update(
        t, arc, "actuator", "base", (0.1, 0.7, 0.2, 1.0), marker_points_m=arc[:, -1:, :])))
    out.append(io.Channel("/visual/estimate/fixed_lag", "foxglove.SceneUpdate", io.arc_scene_update(
        t, arc + 0.001, "fixed_lag", "base", (0.9, 0.3, 0.1, 0.8))))
    rotation = np.tile([0.0, 0.0, 0.0, 1.0], (t.size, 1))
    out.append(io.Channel("/tf", "foxglove.FrameTransform", io.frame_transforms(
        t, arc[:, -1, :], rotation, "base", "tip")))
    return out


SYNTHETIC_METADATA = {"spa": {"created_by": "tests", "seed": "0"}, "extra": {"note": "ünïcode ok"}}
SYNTHETIC_ATTACHMENTS = {"params.toml": b"[gas]\nsupply_pa = 400000.0\n", "scenario.toml": b'name = "test"\n'}


@pytest.fixture(scope="session")
def make_synthetic_channels():
    """The builder ``(duration_s=2.0, seed=0) -> list[spa.io.io.Channel]``."""
    return _synthetic_channels


@pytest.fixture(scope="session")
def synthetic_log(tmp_path_factory):
    """(path, channels) of a 2-second synthetic log with metadata and attachments, written once."""
    from spa import io

    channels = _synthetic_channels()
    path = tmp_path_factory.mktemp("logs") / "synthetic.mcap"
    io.write_log(path, channels, SYNTHETIC_METADATA, SYNTHETIC_ATTACHMENTS)
    return path, channels


def pytest_addoption(parser):
    parser.addoption("--update-golden", action="store_true",
                     help="rewrite the golden files in tests/data/golden/ from this run instead of comparing")


@pytest.fixture
def update_golden(request) -> bool:
    """True under ``pytest --update-golden``: golden tests rewrite their files instead of comparing."""
    return bool(request.config.getoption("--update-golden"))
