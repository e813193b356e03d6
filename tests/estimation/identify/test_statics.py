"""The joint least squares over holds (estimation/identify/statics.py) and the hold finder (holds.py)."""

import dataclasses

import numpy as np
import pytest

from estimation.factors.graph import Measurements
from estimation.identify import holds as hold_finder
from estimation.identify import statics
from estimation.identify.holds import Hold
from models import chamber, orientation, params, pcc
from models.series import Series

NOMINAL = params.default()
LEVELS = [1.03e5, 1.2e5, 1.32e5, 1.49e5, 1.6e5, 1.68e5, 1.83e5, 1.96e5, 2.09e5, 2.23e5, 2.36e5, 2.49e5, 2.62e5,
          2.75e5, 3.02e5, 3.28e5]


def _pressures() -> np.ndarray:
    rows = [[lv] * 3 for lv in LEVELS]
    for i in range(3):
        for lv in (1.5e5, 1.8e5, 2.1e5, 2.5e5):
            single, pair = [1.2e5] * 3, [lv] * 3
            single[i], pair[i] = lv, 1.2e5
            rows += [single, pair]
    return np.array(rows)


def _truth() -> params.Params:
    """Off the nominal as the twin's truth is: stiffness scales, geometry, mounting and a camera pose."""
    table = tuple(tuple(v * s for v in row) for row, s in zip(NOMINAL.chamber.stiffness_pa, (1.02, 0.98, 1.01),
                                                                strict=True))
    geo = dataclasses.replace(NOMINAL.geometry, l0_m=0.1402, chamber_distance_m=(0.0086, 0.0084, 0.0085),
                              marker_offset_m=0.0148, imu_mounting_rpy_deg=(1.3, -0.2, 30.4),
                              camera_base_rpy_deg=(0.3, -0.2, 1.0), camera_base_translation_m=(0.001, -0.002, 0.0))
    return NOMINAL.replace(chamber=dataclasses.replace(NOMINAL.chamber, stiffness_pa=table), geometry=geo)


def _holds(truth: params.Params, coupling_n_m: float = 0.0, camera=True, imu=True) -> list[Hold]:
    """Noise-free holds predicted by the identification's own model from ``truth``."""
    p = _pressures()
    q = pcc.q_from_lengths(statics.rest_lengths(p, truth, coupling_n_m, statics.tip_weight_n(truth)), truth.geometry)
    marker = pcc.marker_position(q, truth.geometry)
    up = orientation.tilt_with_jacobian(q[:, 1:], orientation.imu_R_tip(truth.geometry))[0]
    return [Hold(float(k), k + 1.0, p[k], marker[k] if camera else None, 100 if camera else 0,
                 up[k] if imu else None, 40 if imu else 0) for k in range(len(p))]


def test_rest_lengths_balance_the_forces():
    p = _pressures()
    np.testing.assert_array_equal(statics.rest_lengths(p, NOMINAL, 0.0), chamber.static_length(p, NOMINAL))
    l_m = statics.rest_lengths(p, NOMINAL, 60.0)
    area, l0 = NOMINAL.chamber.area_m2, NOMINAL.geometry.l0_m
    s_pa = chamber.stiffness((l_m - l0) / l0, NOMINAL.chamber)
    force = area * (p - NOMINAL.gas.atmosphere_pa) - 2 * area * s_pa + 60.0 * (l_m.sum(1, keepdims=True) - 3 * l_m)
    assert np.max(np.abs(force)) < 1e-9
    assert np.max(np.abs(l_m - chamber.static_length(p, NOMINAL))) > 1e-4  # the coupling matters in bending


def test_a_model_equals_truth_log_carries_no_tip_weight():
    """Its twin ran without the end plate's weight (models/twin/bench.py ``effective_twin``): none is fitted."""
    exact = dataclasses.replace(NOMINAL, twin=dataclasses.replace(NOMINAL.twin, model_equals_truth=True))
    assert statics.tip_weight_n(exact) == 0.0 and statics.tip_weight_n(NOMINAL) > 0.0


def test_rest_lengths_carry_the_tip_weight():
    """With the weight W the rest lengths balance ``-W dz_E/dl`` (dz_E/dl by central differences of
    z_E(A^-1 l), Eq. 12-13), and the common-mode holds are shorter on average by W / 3 over the chambers'
    stiffness (the three curves differ, so the weight also bends them a little: the mean, not each one)."""
    p, weight_n = _pressures(), statics.tip_weight_n(NOMINAL)
    assert weight_n == pytest.approx(0.02 * 9.80665)
    l_m = statics.rest_lengths(p, NOMINAL, 60.0, weight_n)
    area, l0, geo = NOMINAL.chamber.area_m2, NOMINAL.geometry.l0_m, NOMINAL.geometry
    z_e = lambda lengths: pcc.end_effector_position(pcc.q_from_lengths(lengths, geo), geo)[..., 2]  # noqa: E731
    dz_dl = np.stack([(z_e(l_m + 1e-6 * e) - z_e(l_m - 1e-6 * e)) / 2e-6 for e in np.eye(3)], axis=-1)
    s_pa = chamber.stiffness((l_m - l0) / l0, NOMINAL.chamber)
    force = (area * (p - NOMINAL.gas.atmosphere_pa) - 2 * area * s_pa + 60.0 * (l_m.sum(1, keepdims=True) - 3 * l_m)
             - weight_n * dz_dl)
    assert np.max(np.abs(force)) < 1e-7
    straight = np.ptp(p, axis=1) == 0
    no_weight = statics.rest_lengths(p, NOMINAL, 60.0)
    _, s_d_eps = chamber.stiffness_with_derivative((l_m - l0) / l0, NOMINAL.chamber)
    np.testing.assert_allclose((no_weight - l_m)[straight].mean(axis=1),
                               (weight_n / 3 / (2 * area * s_d_eps / l0))[straight].mean(axis=1), rtol=0.05)


def test_recovers_its_own_model_exactly():
    truth = _truth()
    fit = statics.fit_holds(_holds(truth, coupling_n_m=40.0), NOMINAL, {"stiffness", "geometry", "mounting"})
    geo, want = fit.params.geometry, truth.geometry
    assert abs(geo.l0_m - want.l0_m) < 1e-7
    np.testing.assert_allclose(geo.chamber_distance_m, want.chamber_distance_m, atol=1e-7)
    assert abs(geo.marker_offset_m - want.marker_offset_m) < 1e-7
    np.testing.assert_allclose(geo.imu_mounting_rpy_deg, want.imu_mounting_rpy_deg, atol=1e-4)
    np.testing.assert_allclose(geo.camera_base_rpy_deg, want.camera_base_rpy_deg, atol=1e-4)
    np.testing.assert_allclose(geo.camera_base_translation_m, want.camera_base_translation_m, atol=1e-7)
    got, ref = np.asarray(fit.params.chamber.stiffness_pa), np.asarray(truth.chamber.stiffness_pa)
    on = np.asarray(NOMINAL.chamber.stiffness_strain) > 0
    np.testing.assert_allclose(got[:, on], ref[:, on], rtol=1e-4)
    assert fit.nuisance["coupling_n_m"][0] == pytest.approx(40.0, rel=1e-4)
    assert np.nanmax(np.abs(fit.marker_residual_mm)) < 1e-5
    assert {i.key for i in fit.identified} >= {"chamber.stiffness_pa", "geometry.l0_m", "geometry.imu_mounting_rpy_deg",
                                               "geometry.camera_base_rpy_deg", "geometry.neutral_axis_offset_m"}


def test_without_camera_the_geometry_is_kept_and_said():
    truth = _truth()
    fit = statics.fit_holds(_holds(truth, camera=False), NOMINAL, {"stiffness", "geometry", "mounting"})
    assert any(m.startswith("geometry: not identified") for m in fit.messages)
    assert fit.params.geometry.l0_m == NOMINAL.geometry.l0_m
    keys = {i.key for i in fit.identified}
    assert "chamber.stiffness_pa" in keys and "geometry.imu_mounting_rpy_deg" in keys and "geometry.l0_m" not in keys
    assert "IMU bending only" in next(i.source for i in fit.identified if i.key == "chamber.stiffness_pa")


def test_a_chamber_never_pressurised_keeps_its_curve():
    """Chamber 3 held at 1.2e5 Pa in every hold but the common-mode staircase's: its curve and distance kept."""
    truth = _truth()
    holds = [h for h in _holds(truth) if h.pressure_pa[2] == 1.2e5 or np.ptp(h.pressure_pa) == 0]
    p = np.array([h.pressure_pa for h in holds])
    silent = [dataclasses.replace(h, pressure_pa=np.array([*h.pressure_pa[:2], 1.2e5])) for h in holds]
    fit = statics.fit_holds(silent, NOMINAL, {"stiffness", "geometry", "mounting"})
    assert p[:, 2].max() > 3e5  # the staircase was there before chamber 3 was silenced
    assert any(m.startswith("chamber 3: never pressurised") for m in fit.messages)
    assert any(m.startswith("stiffness, geometry: not identified from the holds: fewer than 3") for m in fit.messages)
    assert fit.params == NOMINAL and fit.identified == []  # the mounting is left to the smoother


def test_a_chamber_never_pressurised_keeps_its_curve_from_the_imu_alone():
    """Without the camera the common-mode check does not stop the fit: chamber 3's scale and shape are pinned
    at the start (they once ran off to a non-finite table), the others identified from the IMU's bending."""
    silent = [dataclasses.replace(h, pressure_pa=np.array([*h.pressure_pa[:2], 1.2e5]))
              for h in _holds(_truth(), camera=False)]
    fit = statics.fit_holds(silent, NOMINAL, {"stiffness", "mounting"})
    assert any(m.startswith("chamber 3: never pressurised") for m in fit.messages)
    got = np.asarray(fit.params.chamber.stiffness_pa)
    np.testing.assert_array_equal(got[2], np.asarray(NOMINAL.chamber.stiffness_pa)[2])
    assert not np.allclose(got[:2], np.asarray(NOMINAL.chamber.stiffness_pa)[:2])
    assert np.all(fit.stiffness_std_pa[2] == 0.0)


def test_holds_are_found_after_the_settling():
    t = np.arange(0.0, 9.0, 1e-3)
    level = np.where(t < 3.0, 1.2e5, np.where(t < 6.0, 1.8e5, 1.5e5))
    noise = np.random.default_rng(0).normal(0.0, 700.0, (t.size, 3))
    pressure = Series(t, t, {"chamber_pa": level[:, None] + noise})
    t_cam = np.arange(0.0, 9.0, 0.01)
    marker = {f"position_m.{a}": np.full(t_cam.size, v) for a, v in zip("xyz", (0, 0, 0.16), strict=True)}
    camera = Series(t_cam, t_cam, marker)
    meas = Measurements.from_channels({"/bench/pressure": pressure, "/camera/marker": camera}, NOMINAL)
    found = hold_finder.find_holds(meas)
    assert [round(h.t_from_s, 2) for h in found] == [1.5, 4.5, 7.5]
    np.testing.assert_allclose([h.pressure_pa[0] for h in found], [1.2e5, 1.8e5, 1.5e5], rtol=2e-3)
    assert found[0].up_imu is None and found[0].marker_samples == 151


BIAS_M_S2 = np.array([0.025, -0.018, 0.012])  # ~2.5 mg, 1.8 mg, 1.2 mg: within the datasheet's +-3 mg


def _with_accel(holds: list[Hold], truth: params.Params, bias_m_s2=BIAS_M_S2) -> list[Hold]:
    """The holds with the raw accelerometer's mean reading: ``g0 up + b`` of the true up, and the fused up
    tilted onto it (an accelerometer-aided fusion at rest aligns its up with the measured specific force)."""
    out = []
    for h in holds:
        force = statics.resting_specific_force(h.up_imu[None], bias_m_s2)[0]
        out.append(dataclasses.replace(h, up_imu=force / np.linalg.norm(force), accel_m_s2=force, accel_samples=900))
    return out


def test_the_accelerometer_separates_the_mounting_from_its_bias():
    """Known answer: holds at the scenario's poses with the accelerometer's reading ``g0 up + b``. A bias turns
    the measured up by a rotation that changes with the pose, a mounting by a fixed one: the fit recovers the
    physical mounting, the bias and the geometry (the fused up, tilted by the bias, is not used)."""
    truth = _truth()
    fit = statics.fit_holds(_with_accel(_holds(truth, coupling_n_m=40.0), truth), NOMINAL,
                            {"stiffness", "geometry", "mounting"})
    geo, want = fit.params.geometry, truth.geometry
    np.testing.assert_allclose(geo.imu_mounting_rpy_deg, want.imu_mounting_rpy_deg, atol=1e-4)
    # within 2 ug: the datasheet prior on the bias (+-3 mg) pulls it by ~1e-3 of itself
    np.testing.assert_allclose(fit.params.sensors.imu.accel_bias_m_s2, BIAS_M_S2, atol=2e-5)
    assert abs(geo.l0_m - want.l0_m) < 1e-7 and abs(geo.marker_offset_m - want.marker_offset_m) < 1e-7
    bias = next(i for i in fit.identified if i.key == statics.ACCEL_BIAS_KEY)
    assert "/imu/accel" in bias.source and len(bias.std) == 3 and "accel_bias_x_m_s2" not in fit.nuisance
    assert "raw accelerometer" in next(i.source for i in fit.identified if i.key == "geometry.l0_m")
    assert not any(m.startswith("accelerometer bias") for m in fit.messages)


def test_without_the_accelerometer_the_mounting_is_the_effective_one_and_said():
    """The fallback (a log without /imu/accel): the fused up only, tilted by the bias. The mounting fitted is
    then the effective one (``orientation.fused_imu_R_tip`` of the true mounting and bias, within the bias
    tilt's change over the poses), not the physical one, and the output says so."""
    truth = _truth()
    holds = [dataclasses.replace(h, accel_m_s2=None, accel_samples=0) for h in _with_accel(_holds(truth), truth)]
    fit = statics.fit_holds(holds, NOMINAL, {"stiffness", "geometry", "mounting"})
    assert any(m.startswith("accelerometer bias: not identified: the log has no /imu/accel") for m in fit.messages)
    assert statics.ACCEL_BIAS_KEY not in {i.key for i in fit.identified}
    assert fit.params.sensors.imu.accel_bias_m_s2 == NOMINAL.sensors.imu.accel_bias_m_s2
    got = np.asarray(fit.params.geometry.imu_mounting_rpy_deg)
    biased = dataclasses.replace(NOMINAL.sensors.imu, accel_bias_m_s2=tuple(BIAS_M_S2))
    effective = np.degrees(orientation.rpy_from_matrix(orientation.fused_imu_R_tip(truth.geometry, biased)))
    physical = np.asarray(truth.geometry.imu_mounting_rpy_deg)
    assert np.max(np.abs(got - physical)) > 0.1  # the bias's ~0.2 deg tilt
    assert np.max(np.abs(got[:2] - np.asarray(effective)[:2])) < 0.02


def test_holds_average_the_raw_accelerometer():
    t = np.arange(0.0, 6.0, 1e-3)
    level = np.where(t < 3.0, 1.2e5, 1.8e5)
    pressure = Series(t, t, {"chamber_pa": np.repeat(level[:, None], 3, axis=1)})
    t_acc = np.arange(2.5e-3, 6.0, 5e-3)  # between the pressure bins' edges
    reading = np.where((t_acc < 3.0)[:, None], [0.1, 0.0, 9.8], [0.0, 0.2, 9.7])
    reading[400] = np.nan  # at 2.0025 s, in the first hold: dropped, not averaged
    accel = Series(t_acc, t_acc, {f"linear_acceleration_m_s2.{a}": reading[:, k] for k, a in enumerate("xyz")})
    channels = {"/bench/pressure": pressure, hold_finder.ACCEL_TOPIC: accel}
    found = hold_finder.find_holds(Measurements.from_channels(channels, NOMINAL), hold_finder.accel_record(channels))
    np.testing.assert_allclose([h.accel_m_s2 for h in found], [[0.1, 0.0, 9.8], [0.0, 0.2, 9.7]])
    assert [h.accel_samples for h in found] == [299, 300]
    assert hold_finder.accel_record({"/bench/pressure": pressure}) is None
    assert all(h.accel_m_s2 is None for h in hold_finder.find_holds(Measurements.from_channels(channels, NOMINAL)))
