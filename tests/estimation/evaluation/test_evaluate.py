"""Evaluation against synthetic logs built here: exact statistics of known offsets, the association rule
(latency, max time difference, no bridged gaps), truth-based errors in closed form, NEES consistency of
correctly sized, correlated and overconfident errors (the tables, plots and report: tests/spa/report)."""

import dataclasses
import math

import numpy as np
import pytest

from estimation.estimate import Estimate
from estimation.evaluation.metrics import (
    ASSOCIATION,
    EvaluateOptions,
    EvaluationError,
    evaluate,
    integrated_time,
    interpolate,
    nearest_pairs,
    nees,
)
from models import params, pcc
from models.series import Series

PARAMS = params.default()
GEOM = PARAMS.geometry
MARKER_Z0_M = GEOM.marker_offset_m + GEOM.camera_top_offset_m


def camera_of(t_s, p_m) -> Series:
    t_s = np.asarray(t_s, float)
    return Series(t_s, t_s.copy(), {f"position_m.{a}": p_m[:, i] for i, a in enumerate("xyz")})


def upright(name, t_s, speed_m_s=0.02, l_start_m=0.145, cov=None) -> Estimate:
    """All three chambers extending together: the marker moves on a straight vertical line, linear in time."""
    t_s = np.asarray(t_s, float)
    l = (l_start_m + speed_m_s * t_s)[:, None].repeat(3, axis=1)
    x = np.hstack([np.full_like(l, 2.0e5), l, np.full_like(l, speed_m_s)])
    return Estimate(name, t_s, x, np.full((t_s.size, 9, 9), np.nan) if cov is None else cov)


def upright_marker(t_s, speed_m_s=0.02, l_start_m=0.145) -> np.ndarray:
    t_s = np.asarray(t_s, float)
    return np.column_stack([0 * t_s, 0 * t_s, l_start_m + speed_m_s * t_s + MARKER_Z0_M])


T_EST = np.arange(0.0, 1.2, 0.005)
T_CAM = 0.0025 + np.arange(0.0, 1.0, 0.01)  # 100 camera samples between estimate samples


# --- marker error against the camera ------------------------------------------------------------------


def test_known_offsets_give_exact_statistics():
    offsets_mm = np.array([[1.0, 0, 0], [0, -2.0, 0], [0, 0, 3.0], [4.0, 0, 0]])
    off = np.tile(offsets_mm, (T_CAM.size // 4, 1))
    result = evaluate(camera_of(T_CAM, upright_marker(T_CAM) + off * 1e-3), None, [upright("ekf", T_EST)], PARAMS)
    m = result["methods"]["ekf"]
    s = m["marker_error_mm"]
    assert s["n"] == T_CAM.size == result["camera_samples"]
    d = np.array([1.0, 2.0, 3.0, 4.0])
    assert s["mean"] == pytest.approx(2.5, abs=1e-9)
    assert s["median"] == pytest.approx(2.5, abs=1e-9)
    assert s["rmse"] == pytest.approx(math.sqrt(7.5), abs=1e-9)
    assert s["std"] == pytest.approx(math.sqrt(np.mean((d - 2.5) ** 2)), abs=1e-9)
    assert (s["min"], s["max"]) == (pytest.approx(1.0, abs=1e-9), pytest.approx(4.0, abs=1e-9))
    for i, axis in enumerate("xyz"):
        e = -offsets_mm[:, i]  # estimate - camera
        a = m["marker_error_axis_mm"][axis]
        assert a["mean"] == pytest.approx(e.mean(), abs=1e-9)
        assert a["rmse"] == pytest.approx(math.sqrt(np.mean(e * e)), abs=1e-9)
        assert a["std"] == pytest.approx(e.std(), abs=1e-9)
    assert m["associated"] == {"n": 100, "fraction": 1.0, "span_s": [T_CAM[0], T_CAM[-1]]}
    assert m["length_error_mm"] is None and m["nees"] is None


def test_each_method_is_scored_with_its_own_parameters():
    """An upright marker 3 mm higher in one method's geometry: exactly 3 mm of error for it, none for the other."""
    raised = PARAMS.replace(geometry=dataclasses.replace(GEOM, marker_offset_m=GEOM.marker_offset_m + 3e-3))
    camera = camera_of(T_CAM, upright_marker(T_CAM))
    result = evaluate(camera, None, [upright("ekf", T_EST), upright("batch", T_EST)], PARAMS,
                      method_params={"batch": raised})
    assert result["methods"]["ekf"]["marker_error_mm"]["max"] == pytest.approx(0.0, abs=1e-9)
    assert result["methods"]["batch"]["marker_error_axis_mm"]["z"]["mean"] == pytest.approx(3.0, abs=1e-9)


def test_latency_offset_is_subtracted_from_the_camera_times():
    latency_s, speed = 0.008, 0.02
    camera = camera_of(T_CAM + latency_s, upright_marker(T_CAM, speed))  # stamped late by the latency
    options = EvaluateOptions(camera_latency_s=latency_s)
    right = evaluate(camera, None, [upright("batch", T_EST, speed)], PARAMS, options)
    assert right["methods"]["batch"]["marker_error_mm"]["max"] < 1e-9
    wrong = evaluate(camera, None, [upright("batch", T_EST, speed)], PARAMS)["methods"]["batch"]["marker_error_mm"]
    assert wrong["min"] == pytest.approx(speed * latency_s * 1e3, rel=1e-9)
    assert wrong["max"] == pytest.approx(speed * latency_s * 1e3, rel=1e-9)
    sparse = upright("static", T_CAM[::2], speed)  # on every other camera time: the nearest sample is exact
    near = evaluate(camera, None, [sparse], PARAMS, options)["methods"]["static"]["marker_error_nearest_mm"]
    assert near["n"] == T_CAM[::2].size and near["max"] < 1e-9


def test_max_time_difference_limits_the_association():
    sparse = upright("static", np.arange(0.0, 1.2, 0.03))  # 30 ms apart
    camera = camera_of(T_CAM, upright_marker(T_CAM))
    dense = upright("ekf", T_EST)
    wide = evaluate(camera, None, [sparse, dense], PARAMS, EvaluateOptions(max_time_difference_s=0.0151))
    assert wide["methods"]["static"]["marker_error_mm"]["n"] == T_CAM.size
    assert wide["methods"]["static"]["marker_error_mm"]["max"] < 1e-9  # linear interpolation of a linear path
    narrow = evaluate(camera, None, [sparse, dense], PARAMS, EvaluateOptions(max_time_difference_s=0.0149))
    assert narrow["methods"]["static"]["marker_error_mm"] == {
        "rmse": None, "mean": None, "median": None, "std": None, "min": None, "max": None, "n": 0}
    assert narrow["methods"]["ekf"]["marker_error_mm"]["n"] == T_CAM.size


def test_gaps_and_nan_rows_are_not_bridged():
    est = upright("fixed-lag", T_EST)
    keep = (T_EST <= 0.4 + 1e-9) | (T_EST >= 0.6 - 1e-9)
    est = Estimate(est.method, est.t_s[keep], est.x[keep], est.cov[keep])
    est.x[(est.t_s > 0.801) & (est.t_s < 0.899), 3:6] = np.nan  # NaN rows: one more gap, (0.8, 0.9)
    p = upright_marker(T_CAM)
    in_gap = ((T_CAM > 0.4) & (T_CAM < 0.6)) | ((T_CAM > 0.8) & (T_CAM < 0.9))
    p[in_gap] += 0.05  # what the camera sees in the gaps is far from anything the estimate says
    s = evaluate(camera_of(T_CAM, p), None, [est], PARAMS)["methods"]["fixed-lag"]["marker_error_mm"]
    assert s["n"] == T_CAM.size - in_gap.sum()
    assert s["max"] < 1e-9


def test_interpolate_keeps_a_query_on_the_last_sample_before_a_gap():
    t_ref = np.array([0.0, 0.01, 0.02, 0.5, 0.51])
    mask, v = interpolate(np.array([0.02, 0.015, 0.3, 0.51, 0.52, -0.001]), t_ref, 10.0 * t_ref, 0.01)
    assert mask.tolist() == [True, True, False, True, False, False]
    assert v == pytest.approx([0.2, 0.15, 5.1])


def test_methods_are_ordered_static_to_batch_then_the_others():
    camera = camera_of(T_CAM, upright_marker(T_CAM))
    names = ["mine", "batch", "static", "fixed-lag", "ekf", "static-eq47", "also-mine"]
    result = evaluate(camera, None, [upright(n, T_EST) for n in names], PARAMS)
    assert list(result["methods"]) == ["static", "static-eq47", "ekf", "fixed-lag", "batch", "mine", "also-mine"]


@pytest.mark.parametrize("camera, estimates, options, message", [
    (None, [upright("ekf", T_EST)], EvaluateOptions(), "no /camera/marker samples"),
    (camera_of([], np.zeros((0, 3))), [upright("ekf", T_EST)], EvaluateOptions(), "no /camera/marker samples"),
    (Series(T_CAM, T_CAM, {"x": T_CAM}), [upright("ekf", T_EST)], EvaluateOptions(), "position_m"),
    (camera_of(T_CAM, upright_marker(T_CAM)), [], EvaluateOptions(), "no estimates"),
    (camera_of(T_CAM, upright_marker(T_CAM)), [upright("ekf", T_EST)] * 2, EvaluateOptions(), "both named 'ekf'"),
    (camera_of(T_CAM, upright_marker(T_CAM)), [upright("ekf", T_EST + 5.0)], EvaluateOptions(), "do not overlap"),
    (camera_of(T_CAM, upright_marker(T_CAM)), [upright("ekf", T_EST[::-1])], EvaluateOptions(), "not strictly"),
    (camera_of(T_CAM, upright_marker(T_CAM)), [upright("ekf", T_EST)], EvaluateOptions(max_time_difference_s=0),
     "max_time_difference_s"),
])
def test_bad_input_is_a_one_line_evaluation_error(camera, estimates, options, message):
    with pytest.raises(EvaluationError, match=message) as info:
        evaluate(camera, None, estimates, PARAMS, options)
    assert "\n" not in str(info.value)


def test_truth_without_a_field_is_an_evaluation_error():
    truth = Series(T_EST, T_EST, {"length_m": np.zeros((T_EST.size, 3))})
    with pytest.raises(EvaluationError, match="lacks the field 'pressure_pa'"):
        evaluate(camera_of(T_CAM, upright_marker(T_CAM)), truth, [upright("ekf", T_EST)], PARAMS)


# --- against the truth ---------------------------------------------------------------------------------


def bending_q(t_s, phi0_rad=-0.3):
    """A bending path whose theta crosses 2 deg and whose phi crosses the 0 = 2 pi wrap."""
    theta = np.radians(0.5 + 10.0 * t_s / t_s[-1])
    phi = phi0_rad + 0.6 * t_s / t_s[-1]
    return np.column_stack([0.146 + 0.004 * t_s, pcc.kappa_from_phi_theta(phi, theta)])


def truth_of(t_s, q, rate_m_s=None, pressure_pa=None) -> Series:
    l = pcc.lengths_from_q(q, GEOM)
    phi, theta = pcc.phi_theta(q[:, 1:])
    rate = np.gradient(l, t_s, axis=0) if rate_m_s is None else rate_m_s
    p = np.full_like(l, 2.0e5) if pressure_pa is None else pressure_pa
    fields = {"pressure_pa": p, "length_m": l, "length_rate_m_s": rate, "arc_length_m": q[:, 0],
              "phi_rad": phi, "theta_rad": theta, "gyro_bias_rad_s": np.zeros_like(l)}
    for name, arr in (("tip_position_m", pcc.tip_pose(q)[1]), ("marker_position_m", pcc.marker_position(q, GEOM))):
        fields.update({f"{name}.{a}": arr[:, i] for i, a in enumerate("xyz")})
    return Series(t_s, t_s.copy(), fields)


def estimate_of(name, t_s, q, cov=None) -> Estimate:
    l = pcc.lengths_from_q(q, GEOM)
    x = np.hstack([np.full_like(l, 2.0e5), l, np.gradient(l, t_s, axis=0)])
    return Estimate(name, t_s, x, np.full((t_s.size, 9, 9), np.nan) if cov is None else cov)


def test_constant_length_offsets_against_a_coarser_truth():
    t_truth = np.arange(0.0, 1.2, 0.01)
    t_est = np.arange(0.0, 1.2, 0.005)[1:-1]
    truth_q = np.column_stack([0.146 + 0.004 * t_truth, 0.1 + 0.05 * t_truth, -0.2 + 0.1 * t_truth])
    est_q = np.column_stack([0.146 + 0.004 * t_est, 0.1 + 0.05 * t_est, -0.2 + 0.1 * t_est])
    offsets_m = np.array([1.0e-3, -2.0e-3, 3.0e-3])
    est = estimate_of("batch", t_est, est_q)
    est.x[:, 3:6] += offsets_m  # lengths are linear in time: interpolating the truth is exact
    camera = camera_of(T_CAM, pcc.marker_position(bending_q(T_CAM), GEOM))
    le = evaluate(camera, truth_of(t_truth, truth_q), [est], PARAMS)["methods"]["batch"]["length_error_mm"]
    for i, off in enumerate(offsets_m * 1e3):
        c = le[f"chamber_{i + 1}"]
        assert c["rmse"] == pytest.approx(abs(off), abs=1e-9) and c["mean_abs"] == pytest.approx(abs(off), abs=1e-9)
        assert c["mean"] == pytest.approx(off, abs=1e-9) and c["n"] == t_est.size
    assert le["overall"]["rmse"] == pytest.approx(math.sqrt(14.0 / 3.0), abs=1e-9)
    assert le["overall"]["mean_abs"] == pytest.approx(2.0, abs=1e-9)
    arc_mm = (pcc.config_matrix(GEOM) @ offsets_m)[0] * 1e3
    assert le["arc_length"]["mean"] == pytest.approx(arc_mm, abs=1e-9)
    assert le["arc_length"]["std"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("dphi_deg", [0.0, 1.0, -1.5])
def test_angle_errors_phi_wrapped_and_only_where_bent(dphi_deg):
    t = np.arange(0.0, 2.0, 0.005)
    q = bending_q(t)
    phi, theta = pcc.phi_theta(q[:, 1:])
    est_q = np.column_stack([q[:, 0], pcc.kappa_from_phi_theta(phi + math.radians(dphi_deg), theta)])
    camera = camera_of(T_CAM, pcc.marker_position(bending_q(T_CAM), GEOM))
    ae = evaluate(camera, truth_of(t, q), [estimate_of("ekf", t, est_q)], PARAMS)["methods"]["ekf"]["angle_error_deg"]
    assert ((phi < 0.1) | (phi > 6.2)).any() and (phi > 3.0).any()  # the path crosses the wrap
    assert ae["phi"]["n"] == np.count_nonzero(theta > math.radians(2.0)) < t.size
    assert ae["phi"]["mean"] == pytest.approx(dphi_deg, abs=1e-9)
    assert ae["phi"]["max_abs"] == pytest.approx(abs(dphi_deg), abs=1e-9)
    assert ae["theta"]["max_abs"] == pytest.approx(0.0, abs=1e-9)
    assert ae["theta"]["n"] == t.size


# --- the marker against the truth, and at the estimate's own times --------------------------------------


def test_marker_error_against_the_truth_is_free_of_the_camera_noise():
    """An estimate exactly on the truth, a camera with 0.2 mm noise per axis: ~0.32 mm against the camera, zero
    against the truth; 3 mm of marker offset in the estimate's geometry: exactly 3 mm against the truth."""
    def q_of(t):  # bending_q's path, on one time scale for every sampling
        return np.column_stack([0.146 + 0.004 * t, pcc.kappa_from_phi_theta(-0.3 + 0.3 * t, np.radians(0.5 + 5 * t))])

    t = np.arange(0.0, 2.0, 0.005)
    t_cam = 0.0025 + np.arange(0.0, 1.99, 0.01)
    noise = np.random.default_rng(3).normal(0.0, 2e-4, (t_cam.size, 3))
    camera = camera_of(t_cam, pcc.marker_position(q_of(t_cam), GEOM) + noise)
    t_truth = np.arange(0.0, 2.0, 0.001)
    raised = PARAMS.replace(geometry=dataclasses.replace(GEOM, marker_offset_m=GEOM.marker_offset_m + 3e-3))
    result = evaluate(camera, truth_of(t_truth, q_of(t_truth)),
                      [estimate_of("ekf", t, q_of(t)), estimate_of("batch", t, q_of(t))], PARAMS,
                      method_params={"batch": raised})
    ekf, batch = result["methods"]["ekf"], result["methods"]["batch"]
    assert ekf["marker_error_mm"]["mean"] == pytest.approx(0.32, abs=0.03)
    for field in ("marker_error_vs_truth_mm", "marker_error_vs_truth_at_estimate_times_mm"):
        assert ekf[field]["max"] < 2e-4  # the chord of the bending path between 5 ms samples: ~0.1 um
        assert batch[field]["mean"] == pytest.approx(3.0, abs=2e-3) and batch[field]["std"] < 1e-3
    assert ekf["marker_error_vs_truth_mm"]["n"] == ekf["marker_error_mm"]["n"] == t_cam.size
    assert ekf["marker_error_vs_truth_at_estimate_times_mm"]["n"] == t.size
    assert set(result["association"]) == set(ASSOCIATION) and all(f in ekf for f in ASSOCIATION)


def test_without_a_truth_marker_the_truth_fields_are_none():
    camera = camera_of(T_CAM, upright_marker(T_CAM))
    no_truth = evaluate(camera, None, [upright("ekf", T_EST)], PARAMS)["methods"]["ekf"]
    truth = truth_of(T_EST, bending_q(T_EST))
    for name in [k for k in truth.fields if k.startswith("marker_position_m")]:
        del truth.fields[name]
    old_truth = evaluate(camera, truth, [upright("ekf", T_EST)], PARAMS)["methods"]["ekf"]
    for m in (no_truth, old_truth):
        assert m["marker_error_vs_truth_mm"] is None and m["marker_error_vs_truth_at_estimate_times_mm"] is None
        assert m["marker_error_nearest_mm"]["n"] == T_CAM.size
    assert old_truth["length_error_mm"] is not None


def test_a_sparse_estimate_is_scored_at_its_own_times_as_evo_associates():
    """A 50 Hz estimate exact at its samples on a curved path: interpolating it between them at the camera
    times errs by the chord; the nearest-sample association (camera every 10 ms, on every estimate time)
    and the truth at the estimate times see no error."""
    t_est = np.arange(0.0, 2.0, 0.02)
    t_cam = np.arange(0.0, 2.0, 0.01)
    omega = 2 * np.pi * 2.0  # fast bending: a visible chord at 20 ms

    def q_of(t):
        return np.column_stack([0.146 + 0 * t, pcc.kappa_from_phi_theta(omega * t, np.radians(15.0) + 0 * t)])

    camera = camera_of(t_cam, pcc.marker_position(q_of(t_cam), GEOM))
    t_truth = np.arange(0.0, 2.0, 0.0005)
    result = evaluate(camera, truth_of(t_truth, q_of(t_truth)), [estimate_of("static", t_est, q_of(t_est))], PARAMS)
    m = result["methods"]["static"]
    assert m["marker_error_mm"]["mean"] > 0.05 and m["marker_error_vs_truth_mm"]["mean"] > 0.05
    assert m["marker_error_nearest_mm"]["n"] == t_est.size  # the estimate is the shorter series: it drives
    assert m["marker_error_nearest_mm"]["max"] < 1e-9
    assert m["marker_error_vs_truth_at_estimate_times_mm"]["max"] < 2e-3  # the truth's own 0.5 ms chord


def test_nearest_pairs_is_evos_matching_time_indices():
    rng = np.random.default_rng(4)
    t_short = np.sort(rng.uniform(0.0, 1.0, 40))
    t_long = np.sort(rng.uniform(0.1, 0.9, 300))
    i_short, i_long = nearest_pairs(t_short, t_long, 0.003)
    want_short, want_long = [], []
    for i, t in enumerate(t_short):  # evo.core.sync.matching_time_indices, written out
        diffs = np.abs(t_long - t)
        j = int(np.argmin(diffs))
        if diffs[j] <= 0.003:
            want_short.append(i)
            want_long.append(j)
    assert i_short.tolist() == want_short and i_long.tolist() == want_long and 0 < len(want_short) < t_short.size


# --- NEES ---------------------------------------------------------------------------------------------


def test_nees_closed_form_across_unit_scales_and_bad_covariances():
    err = np.array([[1.0e4, 1.0e-5], [2.0, 3.0], [1.0, 1.0], [1.0, 1.0]])
    cov = np.array([np.diag([1.0e8, 1.0e-10]), [[4.0, 0.0], [0.0, 9.0]],
                    [[1.0, 2.0], [2.0, 1.0]], np.full((2, 2), np.nan)])  # not positive definite; unknown
    value = nees(err, cov)
    assert value[:2] == pytest.approx([2.0, 2.0], rel=1e-12)
    assert np.isnan(value[2:]).all()
    corr = np.array([[[2.0, 1.0], [1.0, 2.0]]])
    e = np.array([1.0, -1.0])
    assert nees(e[None], corr)[0] == pytest.approx(e @ np.linalg.solve(corr[0], e))


@pytest.mark.parametrize("a", [0.0, 0.9])
def test_integrated_time_of_an_ar1_series(a):
    rng = np.random.default_rng(3)
    n = 200_000
    z = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = z[0]
    for k in range(1, n):  # AR(1): tau = (1 + a) / (1 - a)
        x[k] = a * x[k - 1] + math.sqrt(1 - a * a) * z[k]
    assert integrated_time(x) == pytest.approx((1 + a) / (1 - a), rel=0.1)


def gaussian_errors(n, cov, rng, a=0.0):
    """n errors (n, d) with marginal covariance ``cov`` and AR(1) correlation ``a`` between neighbours."""
    chol = np.linalg.cholesky(cov)
    z = rng.standard_normal((n, cov.shape[0])) @ chol.T
    e = np.empty_like(z)
    e[0] = z[0]
    for k in range(1, n):
        e[k] = a * e[k - 1] + math.sqrt(1 - a * a) * z[k]
    return e


def nees_case(rng, cov_scale, a=0.0, seconds=20.0):
    """An estimate = truth + Gaussian errors of covariance P, reporting ``cov_scale * P``."""
    t = np.arange(0.0, seconds, 0.005)
    q = bending_q(t)
    truth = truth_of(t, q, rate_m_s=np.zeros((t.size, 3)))
    sd = np.array([2e3, 2e3, 2e3, 1e-4, 1e-4, 1e-4, 2e-3, 2e-3, 2e-3])  # Pa, m, m/s: very different scales
    m = rng.standard_normal((9, 9))
    spd = m @ m.T + 9 * np.eye(9)
    corr = spd / np.sqrt(np.outer(np.diag(spd), np.diag(spd)))
    p_true = corr * np.outer(sd, sd)
    f = truth.fields
    x = np.hstack([f["pressure_pa"], f["length_m"], f["length_rate_m_s"]]) + gaussian_errors(t.size, p_true, rng, a)
    est = Estimate("fixed-lag", t, x, np.broadcast_to(cov_scale * p_true, (t.size, 9, 9)).copy())
    camera = camera_of(t[::2], pcc.marker_position(q[::2], GEOM))
    return evaluate(camera, truth, [est], PARAMS)["methods"]["fixed-lag"]["nees"]


def test_nees_of_correctly_sized_white_errors_is_consistent():
    result = nees_case(np.random.default_rng(5), 1.0)
    for kind, d in (("length", 3), ("state", 9)):
        s = result[kind]
        assert s["dof"] == d and s["n"] == 4000
        assert s["consistent"] is True
        assert s["mean"] == pytest.approx(d, rel=0.08)
        assert s["fraction_in_sample_band"] == pytest.approx(0.95, abs=0.02)
        assert s["decorrelation_time_s"] == pytest.approx(0.005, rel=0.3)
        assert s["mean_band"][0] < d < s["mean_band"][1]


def test_nees_of_correlated_errors_uses_a_band_from_independent_samples():
    s = nees_case(np.random.default_rng(6), 1.0, a=0.97)["length"]
    tau = (1 + 0.97**2) / (1 - 0.97**2)  # NEES of AR(1) Gaussian errors: autocorrelation a^(2k)
    assert s["decorrelation_time_s"] == pytest.approx(0.005 * tau, rel=0.35)
    assert s["independent_samples"] < s["n"] / 10
    assert s["consistent"] is True


def test_samples_without_a_positive_definite_covariance_are_counted_not_hidden():
    t = np.arange(0.0, 2.0, 0.005)
    q = bending_q(t)
    cov = np.broadcast_to(np.diag([1e6] * 3 + [1e-8] * 3 + [1e-6] * 3), (t.size, 9, 9)).copy()
    cov[:10, 3, 4] = cov[:10, 4, 3] = 2e-8  # |correlation| 2: not a covariance
    cov[10:15, 5, 5] = -1e-8
    cov[15:20] = np.nan  # unknown: not counted
    est = estimate_of("ekf", t, q, cov)
    camera = camera_of(T_CAM, pcc.marker_position(bending_q(T_CAM), GEOM))
    s = evaluate(camera, truth_of(t, q), [est], PARAMS)["methods"]["ekf"]["nees"]["length"]
    assert s["not_positive_definite"] == 15 and s["n"] == t.size - 20


def test_nees_of_overconfident_errors_is_not_consistent():
    result = nees_case(np.random.default_rng(7), 0.25)  # reports half the true standard deviation
    for kind, d in (("length", 3), ("state", 9)):
        assert result[kind]["consistent"] is False
        assert result[kind]["mean"] == pytest.approx(4 * d, rel=0.1)


def test_each_method_s_marker_track_is_computed_once(monkeypatch):
    """The camera pairs, the nearest pairs and both truth comparisons share one marker track per method
    (it was computed three times: Eq. 45-46 over every estimate row, thrice)."""
    from estimation.evaluation import metrics

    calls: list[str] = []
    real = metrics.marker_track

    def counted(est, p):
        calls.append(est.method)
        return real(est, p)

    monkeypatch.setattr(metrics, "marker_track", counted)
    t = np.arange(0.0, 1.2, 0.01)
    q = bending_q(t)
    result = evaluate(camera_of(T_CAM, pcc.marker_position(bending_q(T_CAM), GEOM)), truth_of(t, q),
                      [estimate_of("ekf", t, q), estimate_of("batch", t, q)], PARAMS)
    assert sorted(calls) == ["batch", "ekf"]
    own = result["methods"]["batch"]["marker_error_vs_truth_at_estimate_times_mm"]
    assert own["n"] == t.size and own["max"] == pytest.approx(0.0, abs=1e-9)
