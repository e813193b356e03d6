"""The twin's Cosserat-rod mechanics (models/twin/cosserat.py, ``[twin] mechanics = "cosserat"``)."""

import dataclasses
import sys

import numpy as np
import pytest

pytest.importorskip("elastica")

from models import chamber, pcc  # noqa: E402
from models import params as model_params  # noqa: E402
from models.params import ParamError  # noqa: E402
from models.twin import bench, cosserat, plant  # noqa: E402

NOMINAL = model_params.default()
# A uniform bend toward chamber 1's opposite side (~0.6 rad), within the supply.
BEND_PA = np.array([2.4e5, 1.5e5, 1.7e5])


def twin(**changes):
    return dataclasses.replace(NOMINAL.twin, mechanics="cosserat", **changes)


def with_twin(**changes):
    return NOMINAL.replace(twin=twin(**changes))


def free_lengths(pressure_pa):
    """l_i* = l0 (1 + S^-1(p_i / 2)) by the static model's inverse (models/chamber.py)."""
    eps = chamber.strain_from_stiffness((np.asarray(pressure_pa) - NOMINAL.gas.atmosphere_pa) / 2, NOMINAL.chamber)
    return NOMINAL.geometry.l0_m * (1.0 + eps)


def test_rest_free_strains_hold_half_the_gauge_pressure():
    for p in ([1.01325e5] * 3, BEND_PA, [3.9e5, 0.8e5, 1.2e5]):
        eps = cosserat.rest_configuration(p, NOMINAL, 0.0)[2]
        gauge = np.asarray(p) - NOMINAL.gas.atmosphere_pa
        np.testing.assert_allclose(chamber.stiffness(eps, NOMINAL.chamber), gauge / 2, rtol=1e-12, atol=1e-9)


def test_straight_rod_chamber_lines_are_its_length():
    """Equal pressures under gravity with the end plate: the rod stays straight (and sags), and each chamber
    line is as long as the centreline."""
    equal = NOMINAL.gas.atmosphere_pa + 2.0 * chamber.stiffness(np.full(3, 0.04), NOMINAL.chamber)  # eps* = 0.04
    rod = cosserat.Rod(NOMINAL, twin(), equal, model_params.STANDARD_GRAVITY_M_S2)
    np.testing.assert_allclose(rod.chamber_length_m, rod.arc_length_m, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rod.tip_position()[:2], 0.0, atol=1e-9)
    assert rod.arc_length_m < NOMINAL.geometry.l0_m * 1.04 - 1e-5  # the weight shortens it
    np.testing.assert_allclose(rod.tip_rotation, np.eye(3), atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("coupling_n_m", [0.0, 60.0])
def test_weightless_slow_uniform_bend_is_the_pcc_arc(coupling_n_m):
    """Gravity 0, no end plate, pressures ramped in 0.6 s and held 0.4 s, damped beyond critical (the static
    answer does not depend on the damping): the tip is the PCC tip of the rod's own chamber lengths, and
    (without coupling) of the free lengths S^-1(p / 2).

    Tolerance 0.1 mm: the discretisation puts the nodes on chords as long as the arc's segments, ~L (theta /
    n)^2 / 24 = 7 um here, and the ramp's dynamic residual after the hold is measured below 1 um; 0.1 mm is the
    camera's noise scale, far below the millimetres gravity moves the tip (test below).
    """
    tw = twin(end_effector_mass_kg=0.0, coupling_n_m=coupling_n_m, rod_damping_1_s=40.0)
    p0 = np.full(3, 1.9e5)
    rod = cosserat.Rod(NOMINAL, tw, p0, 0.0)
    for k in range(1000):
        f = min(k / 600.0, 1.0)
        rod.advance(p0 + (BEND_PA - p0) * 0.5 * (1.0 - np.cos(np.pi * f)), 1e-3)
    q_own = pcc.q_from_lengths(rod.chamber_length_m, NOMINAL.geometry)
    rot_own, tip_own = pcc.tip_pose(q_own)
    assert q_own[1] ** 2 + q_own[2] ** 2 > 0.5**2  # a real bend
    np.testing.assert_allclose(rod.tip_position(), tip_own, rtol=0, atol=1e-4)
    np.testing.assert_allclose(rod.tip_rotation, rot_own, rtol=0, atol=1e-4)
    q_rest = cosserat.rest_configuration(BEND_PA, NOMINAL, coupling_n_m)[0]
    np.testing.assert_allclose(q_own, q_rest, rtol=0, atol=1e-5)  # [m, rad]: the hold leaves ~2e-6 rad
    if coupling_n_m == 0.0:
        np.testing.assert_allclose(rod.chamber_length_m, free_lengths(BEND_PA), rtol=0, atol=1e-6)
        np.testing.assert_allclose(rod.tip_position(), pcc.tip_pose(pcc.q_from_lengths(free_lengths(BEND_PA),
                                                                                       NOMINAL.geometry))[1], atol=1e-4)


def test_gravity_and_the_end_plate_bend_the_rod_off_the_arc():
    """Under gravity the bent rod sags: its tip leaves the PCC tip of its own chamber lengths by millimetres,
    and the end plate's weight d_E above the tip bends it further (out along the bend, here +x)."""
    rod = cosserat.Rod(NOMINAL, twin(), BEND_PA, model_params.STANDARD_GRAVITY_M_S2)
    tip_own = pcc.tip_pose(pcc.q_from_lengths(rod.chamber_length_m, NOMINAL.geometry))[1]
    gap = np.linalg.norm(rod.tip_position() - tip_own)
    assert 0.5e-3 < gap < 10e-3
    assert rod.tip_position()[2] < tip_own[2]  # downward
    at_tip = NOMINAL.replace(geometry=dataclasses.replace(NOMINAL.geometry, end_effector_offset_m=0.0))
    rod_at_tip = cosserat.Rod(at_tip, twin(), BEND_PA, model_params.STANDARD_GRAVITY_M_S2)
    # the plate's moment W d_E sin(theta) ~ 1e-3 N m on a ~0.4 N m/rad bending stiffness: ~0.2 mm at the tip
    assert rod.tip_position()[0] > rod_at_tip.tip_position()[0] + 5e-5


@pytest.mark.slow
def test_cosserat_twin_is_seeded_and_differs_from_pcc():
    params = with_twin()
    runs = [bench.simulate("validation-sine", params, 4, duration_s=0.25) for _ in range(2)]
    pcc_run = bench.simulate("validation-sine", NOMINAL, 4, duration_s=0.25)
    for topic in bench.TOPICS:
        a, b = runs[0].channels[topic], runs[1].channels[topic]
        np.testing.assert_array_equal(a.sample_time_s, b.sample_time_s)
        for name in a.fields:
            np.testing.assert_array_equal(a.fields[name], b.fields[name], err_msg=f"{topic} {name}")
    truth, truth_pcc = runs[0].channels["/truth/state"].fields, pcc_run.channels["/truth/state"].fields
    assert np.max(np.abs(truth["marker_position_m.z"] - truth_pcc["marker_position_m.z"])) > 1e-5
    # the truth's marker is d_mk along the tip's z axis from the tip (Eq. 46), the tip angles that axis's
    tip = np.column_stack([truth[f"tip_position_m.{a}"] for a in "xyz"])
    marker = np.column_stack([truth[f"marker_position_m.{a}"] for a in "xyz"])
    z_axis = (marker - tip) / runs[0].truth_params.geometry.marker_offset_m
    np.testing.assert_allclose(np.linalg.norm(z_axis, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(np.arccos(np.clip(z_axis[:, 2], -1, 1)), truth["theta_rad"], atol=1e-9)


def test_missing_pyelastica_is_a_one_line_param_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "elastica", None)
    with pytest.raises(ParamError, match=r"pip install \.\[cosserat\]"):
        cosserat.Rod(NOMINAL, twin(), BEND_PA, model_params.STANDARD_GRAVITY_M_S2)


def test_mechanics_switch_is_checked_and_off_with_model_equals_truth():
    with pytest.raises(ParamError, match="mechanics must be one of pcc, cosserat"):
        model_params.from_dict({"twin": {"mechanics": "fem"}})
    assert model_params.from_dict({"twin": {"mechanics": "cosserat"}}).twin.mechanics == "cosserat"
    assert bench.effective_twin(bench.with_model_equals_truth(with_twin())).mechanics == "pcc"
    with pytest.raises(ParamError, match="closed-loop plant runs the PCC twin only"):
        plant.Plant(with_twin(), 0, duration_s=0.1)


def test_the_marker_of_a_pcc_tip_frame_is_the_pcc_marker_with_any_camera_pose():
    """cosserat.marker_position on a PCC arc's tip frame equals models.pcc's marker (Eq. 45-46), camera
    pose included (the one camera_pose of models/pcc.py)."""
    geo = dataclasses.replace(NOMINAL.geometry, camera_base_rpy_deg=(3.0, -2.0, 40.0),
                              camera_base_translation_m=(0.01, -0.02, 0.3), camera_top_offset_m=0.005)
    q = np.array([[0.145, 3.0, -1.5], [0.15, 0.0, 0.0], [0.148, -2.0, 4.0]])
    rot, pos = pcc.tip_pose(q)
    np.testing.assert_allclose(cosserat.marker_position(rot, pos, geo), pcc.marker_position(q, geo), atol=1e-12)
