import numpy as np
import pytest
from scipy.linalg import expm

from models import chamber, orientation, params, pcc, reconstruction

PARAMS = params.default()
GEOM = PARAMS.geometry


def imu_quaternion(l_m, yaw_rad=0.7):
    """What an ideal IMU reports for chamber lengths l (N, 3): Rz(yaw) base_R_tip tip_R_imu (Eq. 48-49)."""
    kappa = pcc.q_from_lengths(l_m, GEOM)[..., 1:]
    base_r_tip = np.stack([expm([[0, 0, kx], [0, 0, ky], [-kx, -ky, 0]]) for kx, ky in kappa])  # Eq. 12
    r = orientation.rot_z(yaw_rad) @ base_r_tip @ orientation.imu_R_tip(GEOM).T
    return orientation.quat_from_matrix(r)


def test_static_equilibrium_is_recovered_exactly():
    p = np.array([[1.8e5, 2.5e5, 2.1e5], [2.2e5, 1.5e5, 1.9e5], [2.0e5, 2.0e5, 2.0e5]])
    l = chamber.static_length(p, PARAMS)
    rec = reconstruction.static_inverse(imu_quaternion(l), p, PARAMS)
    np.testing.assert_allclose(rec.length_m, l, atol=1e-9)
    np.testing.assert_allclose(rec.q, pcc.q_from_lengths(l, GEOM), atol=1e-9)


def test_a_known_accelerometer_bias_turns_the_mounting_the_static_model_reads_through():
    """With a known bias the fused orientation reports the tip through fused_imu_R_tip (the estimators'
    mounting): the static model recovers the lengths through it, and is off by the bias' tilt without it."""
    import dataclasses

    imu = dataclasses.replace(PARAMS.sensors.imu, accel_bias_m_s2=(0.02, -0.015, 0.01))  # ~2.5 mg sideways
    biased = PARAMS.replace(sensors=dataclasses.replace(PARAMS.sensors, imu=imu))
    p = np.array([[1.8e5, 2.5e5, 2.1e5], [2.2e5, 1.5e5, 1.9e5]])
    l = chamber.static_length(p, PARAMS)
    kappa = pcc.q_from_lengths(l, GEOM)[..., 1:]
    fused_r = orientation.fused_imu_R_tip(GEOM, imu)
    quat = orientation.quat_from_matrix(np.stack([expm([[0, 0, kx], [0, 0, ky], [-kx, -ky, 0]]) @ fused_r.T
                                                  for kx, ky in kappa]))
    np.testing.assert_allclose(reconstruction.static_inverse(quat, p, biased).length_m, l, atol=1e-9)
    assert np.max(np.abs(reconstruction.static_inverse(quat, p, PARAMS).length_m - l)) > 2e-5


def test_yaw_does_not_matter():
    p = np.array([[1.9e5, 2.4e5, 1.6e5]])
    l = chamber.static_length(p, PARAMS)
    a = reconstruction.static_inverse(imu_quaternion(l, 0.0), p, PARAMS)
    b = reconstruction.static_inverse(imu_quaternion(l, 2.9), p, PARAMS)
    np.testing.assert_allclose(a.length_m, b.length_m, atol=1e-12)


def test_neutral_axis_variant_uses_eq47():
    p = np.array([[1.9e5, 2.4e5, 1.6e5]])
    l = chamber.static_length(p, PARAMS)
    rec = reconstruction.static_inverse(imu_quaternion(l), p, PARAMS, arc_length="neutral-axis")
    np.testing.assert_allclose(rec.q[:, 0], GEOM.l0_m + GEOM.neutral_axis_offset_m * rec.theta_rad)
    np.testing.assert_allclose(rec.q[:, 1:], pcc.q_from_lengths(l, GEOM)[:, 1:], atol=1e-12)


def test_unknown_arc_length_model():
    with pytest.raises(ValueError, match="arc_length"):
        reconstruction.static_inverse(np.array([[0, 0, 0, 1.0]]), np.full((1, 3), 2e5), PARAMS, "magic")


def test_static_inverse_on_the_twin_in_steady_state_when_model_equals_truth():
    """Where the identification holds have settled, the reconstruction is within 0.1 mm (rms) of the
    twin's truth; per sample it carries the sensors' noise (700 Pa ~ 0.07 mm, 0.4 deg), and its mean
    error - what the paper's averaging per stage keeps (Sec. 4.2.2) - is at the micrometre level."""
    from models.twin import bench

    ideal = bench.with_model_equals_truth(PARAMS)
    run = bench.simulate("identification", ideal, seed=2, duration_s=12.0)
    imu, pr, truth = (run.channels[t] for t in ("/imu/orientation", "/bench/pressure", "/truth/state"))
    t = imu.sample_time_s
    q = np.column_stack([imu.fields[f"orientation.{a}"] for a in "xyzw"])
    p = np.column_stack([np.interp(t, pr.sample_time_s, pr.fields["chamber_pa"][:, i]) for i in range(3)])
    rec = reconstruction.static_inverse(q, p, ideal)
    l_true = np.column_stack([np.interp(t, truth.sample_time_s, truth.fields["length_m"][:, i]) for i in range(3)])
    rate = np.abs(np.column_stack([np.interp(t, truth.sample_time_s, truth.fields["length_rate_m_s"][:, i])
                                   for i in range(3)])).max(axis=1)
    settled = rate < 1e-4  # 0.1 mm/s: the oscillation has died
    assert settled.sum() > 50
    err = rec.length_m[settled] - l_true[settled]
    assert np.sqrt(np.mean(err**2)) < 1e-4
    assert np.all(np.abs(err.mean(axis=0)) < 2e-5)
