"""The backbone kernels (models/backbone.py) against independent oracles: the PCC kernels at c = 0 and at zero
load, central differences for every Jacobian, a planar curve of affine curvature integrated numerically, quadrature
of the load profiles, and a planar elastica (upright rod, rest curvature, own weight and tip mass) solved by fixed
point on a fine grid for the statics."""

import numpy as np
import pytest
from scipy import integrate
from scipy.spatial.transform import Rotation

from models import backbone, params, pcc
from tests.helpers import central_diff

GEOM = params.default().geometry
RNG = np.random.default_rng(11)
SHAPES = [backbone.Backbone(1, 0), backbone.Backbone(2, 1), backbone.Backbone(3, 2), backbone.Backbone(8, 1),
          backbone.Backbone(8, 2)]
Q_CASES = [np.array([0.14, 0.0, 0.0]), np.array([0.15, 1e-9, -2e-9]), np.array([0.15, 0.04, 0.03]),
           np.array([0.16, 0.5, -0.3]), np.array([0.13, -0.9, 0.6])]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("q", Q_CASES)
def test_reduces_to_pcc_at_zero_coordinates(shape, q):
    c = np.zeros((shape.modes, 2))
    for offset in (0.0, GEOM.end_effector_offset_m, 0.03):
        pose = backbone.point_pose(q, c, shape, offset)
        p, p_q = pcc.point_position_with_jacobian(q, offset)
        np.testing.assert_allclose(pose.point, p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pose.point_D_q, p_q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(pose.rotation, pcc.rotation(q[1:]), rtol=0, atol=1e-12)
    marker = backbone.marker_pose(q, c, shape, GEOM)
    p, p_q = pcc.marker_position_with_jacobian(q, GEOM)
    np.testing.assert_allclose(marker.point, p, rtol=0, atol=1e-12)
    np.testing.assert_allclose(marker.point_D_q, p_q, rtol=0, atol=1e-12)


def _load(scale=1.0, stiffness=0.012):
    return backbone.Load(0.515 * scale, 0.02 * scale, 9.81, np.array([[stiffness, 1e-4], [1e-4, 1.1 * stiffness]]))


@pytest.mark.parametrize("shape", [backbone.Backbone(2, 1), backbone.Backbone(8, 2)])
def test_zero_load_gives_pcc(shape):
    q = np.array([[0.15, 0.4, -0.2], [0.14, 0.0, 0.0], [0.16, -0.7, 0.5]])
    c, c_q = backbone.gravity_coordinates(q, _load(scale=0.0), shape)
    assert np.all(c == 0.0) and np.all(c_q == 0.0)
    np.testing.assert_allclose(backbone.marker_pose(q, c, shape, GEOM).point, pcc.marker_position(q, GEOM), rtol=0,
                               atol=1e-12)


def _rotation_diff(fun, x, h):
    """Body-frame central differences of a rotation-valued function: ``Log(R(x)' R(x +- h e_i)) / 2h``."""
    r0 = fun(x)
    cols = []
    for i in range(x.size):
        e = np.zeros_like(x)
        e.flat[i] = h
        plus = Rotation.from_matrix(r0.T @ fun(x + e)).as_rotvec()
        minus = Rotation.from_matrix(r0.T @ fun(x - e)).as_rotvec()
        cols.append((plus - minus) / (2 * h))
    return np.column_stack(cols)


@pytest.mark.parametrize("shape", SHAPES[1:])
@pytest.mark.parametrize("q", Q_CASES[1:])
def test_jacobians_against_central_differences(shape, q):
    c = 0.1 * RNG.standard_normal((shape.modes, 2))
    offset = GEOM.marker_offset_m
    pose = backbone.point_pose(q, c, shape, offset)
    np.testing.assert_allclose(pose.point_D_q, central_diff(lambda x: backbone.point_pose(x, c, shape, offset).point,
                                                            q, 1e-6), rtol=0, atol=1e-8)
    p_c = central_diff(lambda x: backbone.point_pose(q, x.reshape(c.shape), shape, offset).point, c.ravel(), 1e-6)
    np.testing.assert_allclose(pose.point_D_c.reshape(3, -1), p_c, rtol=0, atol=1e-8)
    w_q = _rotation_diff(lambda x: backbone.point_pose(x, c, shape).rotation, q, 1e-6)
    np.testing.assert_allclose(pose.rotation_D_q, w_q, rtol=0, atol=1e-8)
    w_c = _rotation_diff(lambda x: backbone.point_pose(q, x.reshape(c.shape), shape).rotation, c.ravel(), 1e-6)
    np.testing.assert_allclose(pose.rotation_D_c.reshape(3, -1), w_c, rtol=0, atol=1e-8)
    marker = backbone.marker_pose(q, c, shape, GEOM)
    m_c = central_diff(lambda x: backbone.marker_pose(q, x.reshape(c.shape), shape, GEOM).point, c.ravel(), 1e-6)
    np.testing.assert_allclose(marker.point_D_c.reshape(3, -1), m_c, rtol=0, atol=1e-8)


@pytest.mark.parametrize("shape", [backbone.Backbone(2, 1), backbone.Backbone(8, 2)])
def test_statics_jacobian_against_central_differences(shape):
    load = _load()
    for q in Q_CASES[1:]:
        _, c_q = backbone.gravity_coordinates(q, load, shape)
        fd = central_diff(lambda x: backbone.gravity_coordinates(x, load, shape)[0].ravel(), q, 1e-6)
        np.testing.assert_allclose(c_q.reshape(-1, 3), fd, rtol=0, atol=1e-9)


def test_piece_weights_keep_the_bend_and_span_the_pieces():
    for shape in SHAPES:
        w = backbone.piece_weights(shape)
        np.testing.assert_allclose(w.sum(axis=0), np.eye(1, shape.modes + 1)[0], rtol=0, atol=1e-15)
    # 3 pieces, 2 modes: every zero-sum set of piece bends; 2 pieces, 1 mode: beta = kappa / 2 +- c / 8.
    assert np.linalg.matrix_rank(backbone.piece_weights(backbone.Backbone(3, 2))) == 3
    np.testing.assert_allclose(backbone.piece_weights(backbone.Backbone(2, 1)), [[0.5, 0.125], [0.5, -0.125]],
                               rtol=0, atol=1e-15)


def test_load_weights_are_the_profiles_projections():
    modes = [lambda u: 0.5 - u, lambda u: 6 * (u - 0.5) ** 2 - 0.5]
    profiles = [lambda u: (1 - u) ** 2 * (1 + 2 * u) / 6, lambda u: (1 - u * u) / 2]
    for m, psi in enumerate(modes):
        norm = integrate.quad(lambda u, psi=psi: psi(u) ** 2, 0, 1)[0]
        for k, f in enumerate(profiles):
            value = integrate.quad(lambda u, f=f, psi=psi: f(u) * psi(u), 0, 1)[0] / norm
            assert backbone.LOAD_WEIGHTS[m, k] == pytest.approx(value, abs=1e-14)


def test_affine_curvature_matches_the_integrated_planar_curve():
    """Bend density (kappa + c (1/2 - u)) / l_a in the x-z plane: tangent angle phi(s), x = int sin phi,
    z = int cos phi; n pieces sample it (each piece's bend exact) to O(n^-2): 4.5e-8 m at n = 256."""
    la, kappa, c = 0.15, 0.6, 0.25
    s = np.linspace(0.0, la, 20001)
    u = s / la
    phi = (kappa * u + c * (0.5 * u - 0.5 * u * u))
    x = integrate.cumulative_trapezoid(np.sin(phi), s, initial=0.0)[-1]
    z = integrate.cumulative_trapezoid(np.cos(phi), s, initial=0.0)[-1]
    offset = 0.02
    expected = np.array([x + offset * np.sin(phi[-1]), 0.0, z + offset * np.cos(phi[-1])])
    errors = []
    for n in (128, 256):
        pose = backbone.point_pose([la, kappa, 0.0], [[c, 0.0]], backbone.Backbone(n, 1), offset)
        errors.append(np.linalg.norm(pose.point - expected))
        np.testing.assert_allclose(Rotation.from_matrix(pose.rotation).as_rotvec(), [0.0, kappa, 0.0], rtol=0,
                                   atol=1e-12)
    assert errors[1] < 1e-7
    assert 3.5 < errors[0] / errors[1] < 4.5


def _elastica_tip(la, rest_bend, load: backbone.Load, d_e, n=4001, iterations=200):
    """Planar elastica of an upright rod bending toward +x under gravity: tangent angle phi(s) from z,
    phi' = rest_bend / la + M(s) / B, M(s) = g [int_s^la mu (x(s') - x(s)) ds' + m_t (x(la) + d_e sin phi(la) - x(s))].
    Returns (total bend phi(la), the tip (3,) [m])."""
    s = np.linspace(0.0, la, n)
    b = load.bend_stiffness_n_m2[0, 0]
    phi = rest_bend * s / la
    for _ in range(iterations):
        x = integrate.cumulative_trapezoid(np.sin(phi), s, initial=0.0)
        rod = _above(load.line_density_kg_m * x, s) - load.line_density_kg_m * (la - s) * x
        moment = load.gravity_m_s2 * (rod + load.tip_mass_kg * (x[-1] + d_e * np.sin(phi[-1]) - x))
        phi_new = rest_bend * s / la + integrate.cumulative_trapezoid(moment / b, s, initial=0.0)
        if np.max(np.abs(phi_new - phi)) < 1e-15:
            break
        phi = phi_new
    x = integrate.cumulative_trapezoid(np.sin(phi), s, initial=0.0)
    z = integrate.cumulative_trapezoid(np.cos(phi), s, initial=0.0)
    return phi[-1], np.array([x[-1], 0.0, z[-1]])


def _above(f, s):
    """``int_s^L f``, on the grid."""
    total = integrate.cumulative_trapezoid(f, s, initial=0.0)
    return total[-1] - total


@pytest.mark.parametrize("scale", [0.05, 0.2])
def test_statics_matches_the_elastica_for_small_loads(scale):
    """The statics' affine mode takes the tip to the elastica's to first order in bend and load: with the
    total bend from the elastica (what the chamber lengths give), the backbone's tip error is a fraction of PCC's
    that falls with the load (second order; measured 0.0044 at scale 0.05, 0.018 at 0.2 with 64 pieces), down to
    the pieces' own floor (8 pieces: ~0.016 of PCC's error)."""
    la, d_e = 0.14, GEOM.end_effector_offset_m
    load = backbone.Load(0.515 * scale, 0.02 * scale, 9.81, 0.012 * np.eye(2))  # the twin's rod and plate, scaled
    bend, tip = _elastica_tip(la, 0.1, load, d_e)
    q = np.array([la, bend, 0.0])
    pcc_error = np.linalg.norm(pcc.point_position_with_jacobian(q, 0.0)[0] - tip)
    assert pcc_error > 4e-4 * scale
    for pieces, bound in ((64, 0.12 * scale), (8, 0.04)):
        shape = backbone.Backbone(pieces, 1)
        c, _ = backbone.gravity_coordinates(q, load, shape)
        assert np.linalg.norm(backbone.point_pose(q, c, shape).point - tip) < bound * pcc_error


def test_bad_input_is_one_clear_error():
    with pytest.raises(ValueError, match="pieces >= modes"):
        backbone.Backbone(2, 2)
    with pytest.raises(ValueError, match="modes <= 2"):
        backbone.Backbone(8, 3)
    with pytest.raises(ValueError, match=r"c must be \(\.\.\., 1, 2\)"):
        backbone.point_pose([0.15, 0.1, 0.0], np.zeros((2, 2)), backbone.Backbone(2, 1))
