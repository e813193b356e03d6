"""The shape beyond PCC in the factor graph (issue 12; ``spa smooth --shape two-piece``).

The backbone is models/backbone.py's :data:`~models.backbone.TWO_PIECE`: two constant-curvature pieces whose bends
differ by the mode coordinates ``c`` (2) [rad]; the chamber lengths fix the PCC coordinates ``q`` as before (Eq. 13
holds per piece) and say nothing about ``c``. Per grid step a variable ``C(k)`` (keys.CDIM, mrad) carries c, with

- the gravity statics as its prior (:func:`statics_prior`): ``c(k) = gain c*(q(k)) + n``, ``c*`` of
  :func:`models.backbone.gravity_coordinates` (the body's line density ``shape_line_density_kg_m``, the end plate's
  mass ``[twin] end_effector_mass_kg`` as in the statics identification, one bending stiffness
  ``shape_bend_stiffness_n_m2``, the gain ``shape_statics_gain``), standard deviation ``shape_prior_sigma_rad``;
- a random walk between steps (:func:`walk`, ``shape_walk_rad_sqrt_s``). Together they are a first-order
  Gauss-Markov process about the statics (the walk's variance per step against the prior's);

and the sensors that see the tip's frame through the backbone's kernels instead of PCC's: the tilt (Eq. 12, 48-49,
the tip frame of :func:`models.backbone.shape_kernel`), the gyro (the chain's body rate,
:func:`models.backbone.shape_body_rate_kernel`, with ``c'`` from the two states) and the camera marker (Eq. 45-46,
:func:`models.backbone.marker_pose`). ``c(t)`` between grid states is linear in tau, ``c'`` their difference over
dt. The paper's gamma chart stays PCC-only (GraphBuilder refuses it with this shape).

Each factor is a CustomFactor over a numba kernel that fills every Jacobian (tests/estimation/factors/
test_shape.py: against gtsam's numerical derivatives through ``linearize()``).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numba import njit

from estimation.factors import kernels
from estimation.factors.keys import CDIM, DIM, M_PER_UNIT, MOUNT, RAD_PER_UNIT, RAD_S_PER_UNIT, SB, C, S
from models import backbone, orientation
from models.orientation import mat_mul, mat_vec
from models.params import STANDARD_GRAVITY_M_S2, Params

SHAPES = ("pcc", "two-piece")
_SHAPE = backbone.TWO_PIECE
_I2 = np.eye(CDIM)


@dataclass(frozen=True)
class ShapeContext:
    """What the shape factors need, once per estimator: the piece weights, the statics' load and the noise."""

    weights: np.ndarray  # (2, 2) models.backbone.piece_weights
    load: backbone.Load
    gain: float
    prior_sigma: float  # [graph units] per coordinate
    walk_sigma: float  # [graph units] per coordinate and grid step

    @classmethod
    def create(cls, params: Params, dt_s: float) -> ShapeContext:
        est = params.estimator
        load = backbone.Load(est.shape_line_density_kg_m, params.twin.end_effector_mass_kg, STANDARD_GRAVITY_M_S2,
                             est.shape_bend_stiffness_n_m2 * np.eye(2))
        return cls(np.ascontiguousarray(backbone.piece_weights(_SHAPE)), load, float(est.shape_statics_gain),
                   est.shape_prior_sigma_rad / RAD_PER_UNIT, est.shape_walk_rad_sqrt_s * np.sqrt(dt_s) / RAD_PER_UNIT)

    def statics(self, q_si: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The prior's mean ``gain c*(q)`` (..., 2) [graph units] at q (..., 3) (SI) and its ``D_q`` (..., 2, 3)."""
        c, c_d_q = backbone.gravity_coordinates(q_si, self.load, _SHAPE)
        scale = self.gain / RAD_PER_UNIT
        return c[..., 0, :] * scale, c_d_q[..., 0, :, :] * scale


def _noise(sigma: float, n: int, huber_k: float | None = None):
    base = gtsam.noiseModel.Diagonal.Sigmas(np.full(n, float(sigma)))
    if huber_k is None:
        return base
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), base)


# --- kernels -------------------------------------------------------------------------------------------


@njit(cache=True)
def tilt_kernel(x0, x1, c0, c1, tau, mount, w0l, w1l, q_d_l, weights, m, c_scale, mount_scale, basis_t, up_meas, r,
                h0, h1, hc0, hc1, hm):
    """Tilt factor on the backbone: ``up = Exp(mount_scale mount) m R(q, c)^T e_z`` (Eq. 12 per piece, 48-49),
    residual ``r = E^T (up - up_meas)`` (2,) as :func:`estimation.factors.kernels.tilt`; ``q = q_d_l l`` with the
    Hermite-interpolated lengths, ``c = c_scale ((1 - tau) c0 + tau c1)`` [rad]. Fills r, h0, h1 (2, 15) for S(k),
    S(k+1), hc0, hc1 (2, 2) for C(k), C(k+1) and hm (2, 3) for the mounting correction."""
    l = mat_vec(w0l, x0) + mat_vec(w1l, x1)
    q = mat_vec(q_d_l, l)
    c = np.empty((1, 2))
    for j in range(2):
        c[0, j] = c_scale * ((1.0 - tau) * c0[j] + tau * c1[j])
    n = weights.shape[0]
    work = np.empty(backbone.shape_work_size(n))
    p, rot_t = np.empty(3), np.empty((3, 3))
    p_q, p_c, w_q, w_c = np.empty((3, 3)), np.empty((3, 1, 2)), np.empty((3, 3)), np.empty((3, 1, 2))
    backbone.shape_kernel(q[0], q[1], q[2], c, weights, 0.0, work, p, rot_t, p_q, p_c, w_q, w_c)
    u = np.empty(3)
    for a in range(3):
        u[a] = rot_t[2, a]  # R^T e_z
    ux = np.zeros((3, 3))  # d(R^T e_z) = [u]x w for dR = R [w]x
    ux[0, 1], ux[0, 2], ux[1, 2] = -u[2], u[1], -u[0]
    ux[1, 0], ux[2, 0], ux[2, 1] = u[2], -u[1], u[0]
    rot, up, up_d_mount = orientation.rotate_with_jacobian(mount * mount_scale, mat_vec(m, u))
    for i in range(2):
        r[i] = basis_t[i, 0] * (up[0] - up_meas[0]) + basis_t[i, 1] * (up[1] - up_meas[1]) \
            + basis_t[i, 2] * (up[2] - up_meas[2])
    front = mat_mul(basis_t, mat_mul(mat_mul(rot, m), ux))  # (2, 3) per body-frame turn
    j_l = mat_mul(mat_mul(front, w_q), q_d_l)
    h0[:, :] = mat_mul(j_l, w0l)
    h1[:, :] = mat_mul(j_l, w1l)
    j_c = mat_mul(front, np.ascontiguousarray(w_c.reshape(3, 2))) * c_scale
    hc0[:, :] = j_c * (1.0 - tau)
    hc1[:, :] = j_c * tau
    hm[:, :] = mat_mul(basis_t, up_d_mount) * mount_scale


@njit(cache=True)
def gyro_kernel(x0, x1, c0, c1, tau, dt, bias, mount, w0, w1, kappa_d_l, weights, m, c_scale, bias_scale,
                mount_scale, om_meas, r, h0, h1, hc0, hc1, hm):
    """Gyro factor on the backbone: ``Exp(mount_scale mount) m omega(kappa, kappa', c, c') + bias_scale bias -
    om_meas`` (3,), omega the chain's body rate (models.backbone.shape_body_rate_kernel) at the Hermite-interpolated
    lengths and rates, ``c = c_scale ((1 - tau) c0 + tau c1)``, ``c' = c_scale (c1 - c0) / dt``. Fills r, h0, h1
    (3, 15) (the bias block is set by the factor), hc0, hc1 (3, 2) and hm (3, 3)."""
    x = mat_vec(w0, x0) + mat_vec(w1, x1)
    kx = kappa_d_l[0, 0] * x[0] + kappa_d_l[0, 1] * x[1] + kappa_d_l[0, 2] * x[2]
    ky = kappa_d_l[1, 0] * x[0] + kappa_d_l[1, 1] * x[1] + kappa_d_l[1, 2] * x[2]
    vx = kappa_d_l[0, 0] * x[3] + kappa_d_l[0, 1] * x[4] + kappa_d_l[0, 2] * x[5]
    vy = kappa_d_l[1, 0] * x[3] + kappa_d_l[1, 1] * x[4] + kappa_d_l[1, 2] * x[5]
    c, cd = np.empty((1, 2)), np.empty((1, 2))
    for j in range(2):
        c[0, j] = c_scale * ((1.0 - tau) * c0[j] + tau * c1[j])
        cd[0, j] = c_scale * (c1[j] - c0[j]) / dt
    om = np.empty(3)
    o_q, o_qd, o_c, o_cd = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 1, 2)), np.empty((3, 1, 2))
    backbone.shape_body_rate_kernel(kx, ky, vx, vy, c, cd, weights, om, o_q, o_qd, o_c, o_cd)
    rot, om_imu, om_d_mount = orientation.rotate_with_jacobian(mount * mount_scale, mat_vec(m, om))
    for i in range(3):
        r[i] = om_imu[i] + bias[i] * bias_scale - om_meas[i]
    rm = mat_mul(rot, m)
    j_x = np.empty((3, 6))
    j_x[:, :3] = mat_mul(mat_mul(rm, np.ascontiguousarray(o_q[:, 1:])), kappa_d_l)
    j_x[:, 3:] = mat_mul(mat_mul(rm, np.ascontiguousarray(o_qd[:, 1:])), kappa_d_l)
    h0[:, :] = mat_mul(j_x, w0)
    h1[:, :] = mat_mul(j_x, w1)
    jc = mat_mul(rm, np.ascontiguousarray(o_c.reshape(3, 2))) * c_scale
    jcd = mat_mul(rm, np.ascontiguousarray(o_cd.reshape(3, 2))) * (c_scale / dt)
    hc0[:, :] = jc * (1.0 - tau) - jcd
    hc1[:, :] = jc * tau + jcd
    hm[:, :] = om_d_mount * mount_scale


# --- factors -------------------------------------------------------------------------------------------


def _weights(tau: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    w0, w1 = np.zeros((6, DIM)), np.zeros((6, DIM))
    kernels.hermite_weights(float(tau), float(dt_s), 3, 6, w0, w1)
    return w0, w1


def _imu_keys(k: int, with_mount: bool) -> list[int]:
    return [S(k), S(k + 1), C(k), C(k + 1)] + ([MOUNT] if with_mount else [])


def statics_prior(ctx, sctx: ShapeContext, k: int) -> gtsam.CustomFactor:
    """``c(k) - gain c*(q(l(k)))`` [graph units] (2): the gravity statics as the prior of C(k) (module doc)."""
    ks, kc = S(k), C(k)
    q_d_l = ctx.q_D_l
    h_s = np.zeros((CDIM, DIM))

    def error(this, values, H):
        l = values.atVector(ks)[3:6]
        mean, mean_d_q = sctx.statics(q_d_l @ l)
        if H is not None:
            h_s[:, 3:6] = -mean_d_q @ q_d_l
            H[0], H[1] = h_s, _I2
        return values.atVector(kc) - mean

    return gtsam.CustomFactor(_noise(sctx.prior_sigma, CDIM), [ks, kc], error)


def walk(sctx: ShapeContext, k: int) -> gtsam.BetweenFactorVector:
    """``c(k+1) - c(k)`` (2): the shape's random walk over one grid step (C++, exact)."""
    return gtsam.BetweenFactorVector(C(k), C(k + 1), np.zeros(CDIM), _noise(sctx.walk_sigma, CDIM))


def tilt_factor(ctx, sctx: ShapeContext, k: int, tau: float, up_measured: np.ndarray, huber_k: float | None,
                with_mount: bool = True) -> gtsam.CustomFactor:
    """The IMU's gravity direction (estimation.factors.custom.tilt_factor) through the backbone: :func:`tilt_kernel`."""
    w0, w1 = _weights(tau, ctx.dt_s)
    w0l, w1l = np.ascontiguousarray(w0[:3]), np.ascontiguousarray(w1[:3])
    up_meas = np.asarray(up_measured, dtype=float)
    basis_t = np.empty((2, 3))
    orientation.tangent_basis_t(up_meas, basis_t)
    zero = np.zeros(3)
    q_d_l, m, wts = np.ascontiguousarray(ctx.q_D_l), ctx.imu_R_tip, sctx.weights
    tau = float(tau)
    r, h0, h1, hc0, hc1, hm = (np.empty((2,)), np.empty((2, DIM)), np.empty((2, DIM)), np.empty((2, 2)),
                               np.empty((2, 2)), np.empty((2, 3)))
    keys_ = _imu_keys(k, with_mount)

    def error(this, values, H):
        mount = values.atVector(MOUNT) if with_mount else zero
        tilt_kernel(values.atVector(keys_[0]), values.atVector(keys_[1]), values.atVector(keys_[2]),
                    values.atVector(keys_[3]), tau, mount, w0l, w1l, q_d_l, wts, m, RAD_PER_UNIT, RAD_PER_UNIT,
                    basis_t, up_meas, r, h0, h1, hc0, hc1, hm)
        if H is not None:
            H[0], H[1], H[2], H[3] = h0, h1, hc0, hc1
            if with_mount:
                H[4] = hm
        return r

    return gtsam.CustomFactor(_noise(ctx.noise.tilt, 2, huber_k), keys_, error)


def gyro_factor(ctx, sctx: ShapeContext, k: int, tau: float, omega_measured: np.ndarray, huber_k: float | None,
                with_mount: bool = True) -> gtsam.CustomFactor:
    """The gyro (estimation.factors.custom.gyro_factor) on the chain's body rate: :func:`gyro_kernel`."""
    w0, w1 = _weights(tau, ctx.dt_s)
    om_meas = np.asarray(omega_measured, dtype=float)
    zero = np.zeros(3)
    kappa_d_l, m, wts, dt = ctx.kappa_D_l, ctx.imu_R_tip, sctx.weights, ctx.dt_s
    tau = float(tau)
    bias_d_b = np.eye(3) * RAD_S_PER_UNIT
    r, h0, h1, hc0, hc1, hm = (np.empty((3,)), np.empty((3, DIM)), np.empty((3, DIM)), np.empty((3, 2)),
                               np.empty((3, 2)), np.empty((3, 3)))
    keys_ = _imu_keys(k, with_mount)

    def error(this, values, H):
        mount = values.atVector(MOUNT) if with_mount else zero
        s0 = values.atVector(keys_[0])
        gyro_kernel(s0, values.atVector(keys_[1]), values.atVector(keys_[2]), values.atVector(keys_[3]), tau, dt,
                    s0[SB], mount, w0, w1, kappa_d_l, wts, m, RAD_PER_UNIT, RAD_S_PER_UNIT, RAD_PER_UNIT, om_meas,
                    r, h0, h1, hc0, hc1, hm)
        if H is not None:
            h0[:, SB] += bias_d_b
            H[0], H[1], H[2], H[3] = h0, h1, hc0, hc1
            if with_mount:
                H[4] = hm
        return r

    return gtsam.CustomFactor(_noise(ctx.noise.gyro, 3, huber_k), keys_, error)


def marker_factor(ctx, sctx: ShapeContext, k: int, tau: float, cam_p_marker_m: np.ndarray,
                  huber_k: float | None) -> gtsam.CustomFactor:
    """The camera marker (Eq. 45-46) [mm] on the backbone (models.backbone.marker_pose): identification only."""
    w0, w1 = _weights(tau, ctx.dt_s)
    w0l, w1l = w0[:3], w1[:3]
    meas = np.asarray(cam_p_marker_m, dtype=float)
    q_d_l, geom = ctx.q_D_l, ctx.params.geometry
    keys_ = _imu_keys(k, False)
    tau = float(tau)

    def error(this, values, H):
        l = w0l @ values.atVector(keys_[0]) + w1l @ values.atVector(keys_[1])
        c = ((1.0 - tau) * values.atVector(keys_[2]) + tau * values.atVector(keys_[3])) * RAD_PER_UNIT
        pose = backbone.marker_pose(q_d_l @ l, c.reshape(1, 2), _SHAPE, geom)
        if H is not None:
            j = pose.point_D_q @ q_d_l / M_PER_UNIT
            jc = pose.point_D_c.reshape(3, 2) * (RAD_PER_UNIT / M_PER_UNIT)
            H[0], H[1], H[2], H[3] = j @ w0l, j @ w1l, jc * (1.0 - tau), jc * tau
        return (pose.point - meas) / M_PER_UNIT

    return gtsam.CustomFactor(_noise(ctx.noise.camera, 3, huber_k), keys_, error)


def shape_prior(k: int, c_graph, sigma: float) -> gtsam.PriorFactorVector:
    """A prior on C(k) (graph units): where a fixed-lag window (re)starts."""
    return gtsam.PriorFactorVector(C(k), np.asarray(c_graph, float), _noise(sigma, CDIM))
