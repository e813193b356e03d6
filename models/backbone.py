"""A backbone beyond PCC: a chain of constant-curvature pieces whose curvature varies along the arc, and the
gravity statics of an upright actuator that sets that variation from the PCC bend (issue 12, item 1).

Shape. The backbone of arc length ``l_a`` is ``n`` equal pieces, piece j a PCC arc (Eq. 12) with its own
bending vector ``beta_j`` [rad] in the frame at its start; the frames compose, ``base_R_tip = R(beta_1) ...
R(beta_n)``. The pieces sample a bend density along ``u = s / l_a`` in [0, 1],

    beta_j = int_{u_j}^{u_j+1} (kappa + sum_m c_m psi_m(u)) du,     psi_1 = 1/2 - u,  psi_2 = 6 (u - 1/2)^2 - 1/2,

so ``kappa = sum_j beta_j`` stays the PCC bending vector of ``q = (l_a, kappa_x, kappa_y)`` and the shape
coordinates ``c`` (modes, 2) [rad] add zero-mean modes: ``c_1`` is how much more the base bends than the tip
(the density at s = 0 minus that at s = l_a, times l_a: an affine curvature), ``c_2`` a quadratic one. With
``c = 0`` the chain is the PCC arc of q exactly (n equal pieces of one arc). With ``pieces = modes + 1`` the
modes span every zero-sum set of piece bends: a free few-piece constant-strain backbone.

Chamber lengths. Each piece obeys Eq. 13 in its own frame (the chamber lines are fixed in the pieces' frames,
which are PCC end frames, Exp((-ky, kx, 0)), no twist added), so over the chain ``l_i = l_a - d_i (cos sigma_i
kappa_x + sin sigma_i kappa_y)`` with ``kappa = sum_j beta_j``: Eq. 13 and its inverse (Eq. 24-27) hold
unchanged, and the chamber lengths fix q but say nothing about c. (The Cosserat twin's lengths are the same
relation to first order in shear and twist: models/twin/cosserat.py, "Chamber lines".)

Gravity statics (:func:`gravity_coordinates`). Upright base, gravity along -z of (CF)0, a rod of line density
``mu`` [kg/m] and a tip mass ``m_t`` [kg] (the end plate, ``d_E`` up the tip axis). The weight above s bends the
rod by ``B^-1 M(s)`` with ``M`` the weight times the horizontal lever; to first order in the bend the lever of
the PCC arc from s to s' is ``kappa (s'^2 - s^2) / (2 l_a)``, so

    M(s) = g kappa [mu (l_a - s)^2 (l_a + 2 s) / (6 l_a) + m_t ((l_a^2 - s^2) / (2 l_a) + d_E)].

Its mean over the arc is absorbed by the chamber lengths (they fix ``kappa``; ``d_E`` only adds to the mean),
and its projection on the modes gives ``c_m = g l_a B^-1 kappa (mu l_a^2 alpha_m + m_t l_a beta_m)`` with
``alpha = (1/5, 0)``, ``beta = (1/2, -1/12)`` (:data:`LOAD_WEIGHTS`), ``B`` (2, 2) [N m^2] the bending
stiffness in the (kappa_x, kappa_y) axes. First order in the load: the extra bend does not move the levers.

Kernels: :func:`chain_kernel` (pose and point of a chain with Jacobians) and :func:`shape_kernel` (in q and c);
the numpy functions loop them. The marker is seen through :func:`models.pcc.camera_point` (Eq. 45-46).

Measured (scripts/shape_floor.py, true chamber lengths, Cosserat twin, validation-sine 60 s, seeds 1-2): the
statics take the marker floor from PCC's 1.66 mm to 0.40 mm mean; two free coordinates (2 pieces) to 0.02 mm.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from numba import njit

from models import pcc
from models.params import Geometry

MAX_MODES = 2
# Projections of the load profiles on the modes: alpha_m = int f_mu psi_m / int psi_m^2 with
# f_mu = (1 - u)^2 (1 + 2 u) / 6, beta_m the same with f_t = (1 - u^2) / 2 (checked in tests/models/test_backbone.py).
LOAD_WEIGHTS = np.array([[1.0 / 5.0, 0.5], [0.0, -1.0 / 12.0]])


@dataclass(frozen=True)
class Backbone:
    """A backbone shape: ``pieces`` equal constant-curvature pieces, ``modes`` (0..2) shape modes (module doc)."""

    pieces: int
    modes: int

    def __post_init__(self) -> None:
        if not 0 <= self.modes <= MAX_MODES or self.pieces < max(1, self.modes + 1):
            raise ValueError(f"backbone: need 0 <= modes <= {MAX_MODES} and pieces >= modes + 1 "
                             f"(got pieces = {self.pieces}, modes = {self.modes})")


#: The estimator's shape beyond PCC (issue 12): 2 pieces, one bend mode (c: 2 numbers), scripts/shape_floor.py.
TWO_PIECE = Backbone(2, 1)


@dataclass(frozen=True)
class Load:
    """The gravity load of an upright actuator: line density [kg/m], tip mass [kg] at ``d_E`` (the geometry's),
    gravity [m/s^2] along -z of (CF)0, bending stiffness ``B`` [N m^2] (2, 2) in the (kappa_x, kappa_y) axes."""

    line_density_kg_m: float
    tip_mass_kg: float
    gravity_m_s2: float
    bend_stiffness_n_m2: np.ndarray


def _mode_integral(m: int, u: float) -> float:
    """``int_0^u psi_m``."""
    if m == 0:
        return u
    if m == 1:
        return 0.5 * u - 0.5 * u * u
    return 2.0 * (u - 0.5) ** 3 - 0.5 * u + 0.25


@functools.lru_cache(maxsize=16)
def piece_weights(shape: Backbone) -> np.ndarray:
    """``W`` (pieces, 1 + modes): ``beta_j = W[j, 0] kappa + sum_m W[j, m] c_m`` (the modes over each piece)."""
    edges = np.linspace(0.0, 1.0, shape.pieces + 1)
    w = np.array([[_mode_integral(m, edges[j + 1]) - _mode_integral(m, edges[j]) for m in range(shape.modes + 1)]
                  for j in range(shape.pieces)])
    w.flags.writeable = False
    return w


@njit(cache=True, inline="always")
def chain_work_size(n):
    """Length of the float scratch (caller-owned, reused) that :func:`chain_kernel` needs for ``n`` pieces."""
    return 12 * (n + 1) + 15 * n + 36


@njit(cache=True, inline="always")
def shape_work_size(n):
    """Length of the float scratch that :func:`shape_kernel` needs for ``n`` pieces."""
    return chain_work_size(n) + 14 * n + 3


@njit(cache=True)
def chain_kernel(la, beta, offset_m, work, p, r, p_D_la, p_D_beta, w_D_beta):
    """Pose of a chain of ``n`` equal PCC pieces of total length ``la`` [m], bending vectors ``beta`` (n, 2) [rad].

    Fills ``p`` (3,) [m], in (CF)0, the point ``offset_m`` [m] up the tip z axis; ``r`` (3, 3) ``base_R_tip``;
    ``p_D_la`` (3,); ``p_D_beta`` (3, n, 2) [m/rad]; ``w_D_beta`` (3, n, 2) the tip rotation's body-frame
    Jacobian (``dR = R [w_D_beta dbeta]x``); ``work`` a float scratch of :func:`chain_work_size` (no allocation
    here: the kernel runs inside the estimator's factors). Piece j: Eq. 12 by :func:`models.pcc.rotation_kernel` and
    :func:`models.pcc.point_kernel`, its body-frame rotation Jacobian ``J_r(rho)`` by
    :func:`models.pcc.body_rate_kernel`; turning piece j turns the rest of the chain about its end.
    """
    n = beta.shape[0]
    piece = la / n
    o1, o2, o3, o4 = 9 * (n + 1), 12 * (n + 1), 12 * (n + 1) + 9 * n, 12 * (n + 1) + 15 * n
    rots, origins = work[:o1].reshape((n + 1, 3, 3)), work[o1:o2].reshape((n + 1, 3))
    local_d, local_w = work[o2:o3].reshape((n, 3, 3)), work[o3:o4].reshape((n, 3, 2))
    ri, pi = work[o4:o4 + 9].reshape((3, 3)), work[o4 + 9:o4 + 12]
    omega, w_k = work[o4 + 12:o4 + 15], work[o4 + 15:o4 + 21].reshape((3, 2))
    v, turn, own = work[o4 + 21:o4 + 24], work[o4 + 24:o4 + 30].reshape((3, 2)), work[o4 + 30:o4 + 36].reshape((3, 2))
    for a in range(3):
        origins[0, a] = 0.0
        for b in range(3):
            rots[0, a, b] = 1.0 if a == b else 0.0
    for k in range(n):
        pcc.rotation_kernel(beta[k, 0], beta[k, 1], ri)
        pcc.point_kernel(piece, beta[k, 0], beta[k, 1], 0.0, pi, local_d[k])
        pcc.body_rate_kernel(beta[k, 0], beta[k, 1], 0.0, 0.0, omega, w_k, local_w[k])
        for a in range(3):
            origins[k + 1, a] = origins[k, a] + rots[k, a, 0] * pi[0] + rots[k, a, 1] * pi[1] + rots[k, a, 2] * pi[2]
            for b in range(3):
                rots[k + 1, a, b] = rots[k, a, 0] * ri[0, b] + rots[k, a, 1] * ri[1, b] + rots[k, a, 2] * ri[2, b]
    for a in range(3):
        for b in range(3):
            r[a, b] = rots[n, a, b]
        p[a] = origins[n, a] + offset_m * r[a, 2]
        p_D_la[a] = 0.0
    for k in range(n):
        for a in range(3):
            v[a] = p[a] - origins[k + 1, a]  # end of piece k to the point, (CF)0
            p_D_la[a] += (rots[k, a, 0] * local_d[k, 0, 0] + rots[k, a, 1] * local_d[k, 1, 0]
                          + rots[k, a, 2] * local_d[k, 2, 0]) / n
            for j in range(2):  # (CF)0 turn per dbeta_k of everything after piece k, and piece k's own point
                turn[a, j] = (rots[k + 1, a, 0] * local_w[k, 0, j] + rots[k + 1, a, 1] * local_w[k, 1, j]
                              + rots[k + 1, a, 2] * local_w[k, 2, j])
                own[a, j] = (rots[k, a, 0] * local_d[k, 0, j + 1] + rots[k, a, 1] * local_d[k, 1, j + 1]
                             + rots[k, a, 2] * local_d[k, 2, j + 1])
        for j in range(2):
            p_D_beta[0, k, j] = own[0, j] + turn[1, j] * v[2] - turn[2, j] * v[1]
            p_D_beta[1, k, j] = own[1, j] + turn[2, j] * v[0] - turn[0, j] * v[2]
            p_D_beta[2, k, j] = own[2, j] + turn[0, j] * v[1] - turn[1, j] * v[0]
            for a in range(3):  # body frame: r' turn
                w_D_beta[a, k, j] = r[0, a] * turn[0, j] + r[1, a] * turn[1, j] + r[2, a] * turn[2, j]


@njit(cache=True, inline="always")
def _to_shape_coordinates(weights, d_beta, d_q, d_c):
    """A Jacobian in the pieces' bends, ``d_beta`` (3, n, 2), in the shape's coordinates: fill the kappa columns
    ``d_q[:, 1:]`` (3, 3) and ``d_c`` (3, modes, 2) through ``beta_j = W[j, 0] kappa + sum_m W[j, m] c_m``
    (:func:`piece_weights`); the caller fills ``d_q[:, 0]``."""
    n, modes = weights.shape[0], weights.shape[1] - 1
    for a in range(3):
        for j in range(2):
            d_q[a, 1 + j] = 0.0
            for m in range(modes):
                d_c[a, m, j] = 0.0
            for k in range(n):
                d_q[a, 1 + j] += weights[k, 0] * d_beta[a, k, j]
                for m in range(modes):
                    d_c[a, m, j] += weights[k, m + 1] * d_beta[a, k, j]


@njit(cache=True)
def shape_kernel(la, kx, ky, c, weights, offset_m, work, p, r, p_D_q, p_D_c, w_D_q, w_D_c):
    """:func:`chain_kernel` in the shape's coordinates: ``q = (la [m], kx, ky [rad])``, ``c`` (modes, 2) [rad],
    ``weights`` (pieces, 1 + modes) of :func:`piece_weights`, ``work`` a float scratch of :func:`shape_work_size`.
    Fills ``p`` (3,), ``r`` (3, 3), ``p_D_q`` (3, 3),
    ``p_D_c`` (3, modes, 2), ``w_D_q`` (3, 3) (column l_a zero) and ``w_D_c`` (3, modes, 2)."""
    n, modes = weights.shape[0], weights.shape[1] - 1
    o1, o2, o3, o4 = 2 * n, 2 * n + 3, 8 * n + 3, 14 * n + 3
    beta, p_D_la = work[:o1].reshape((n, 2)), work[o1:o2]
    p_D_beta, w_D_beta = work[o2:o3].reshape((3, n, 2)), work[o3:o4].reshape((3, n, 2))
    for k in range(n):
        beta[k, 0], beta[k, 1] = weights[k, 0] * kx, weights[k, 0] * ky
        for m in range(modes):
            beta[k, 0] += weights[k, m + 1] * c[m, 0]
            beta[k, 1] += weights[k, m + 1] * c[m, 1]
    chain_kernel(la, beta, offset_m, work[o4:], p, r, p_D_la, p_D_beta, w_D_beta)
    _to_shape_coordinates(weights, p_D_beta, p_D_q, p_D_c)
    _to_shape_coordinates(weights, w_D_beta, w_D_q, w_D_c)
    for a in range(3):
        p_D_q[a, 0], w_D_q[a, 0] = p_D_la[a], 0.0


@njit(cache=True)
def chain_body_rate_kernel(beta, beta_dot, omega, omega_D_beta, omega_D_beta_dot):
    """Body rate of the tip frame of a chain of PCC pieces: fill ``omega`` (3,) [rad/s] (in the tip frame) from the
    pieces' bending vectors ``beta`` (n, 2) [rad] and their rates ``beta_dot`` (n, 2) [rad/s], with ``omega_D_beta``
    (3, n, 2) [1/s] and ``omega_D_beta_dot`` (3, n, 2) [-].

    ``base_R_tip = R_1 ... R_n`` with ``R_j = Exp(rho_j)`` (Eq. 12 per piece): the body rate of piece j in its own
    end frame is ``w_j = J_r(rho_j) rho_j'`` (:func:`models.pcc.body_rate_kernel`), and the rates add up along
    the chain, ``v_j = R_j^T v_(j-1) + w_j``, ``omega = v_n``. So ``d omega / d beta_j' = T_j^T dw_j/dbeta_j'`` and
    ``d omega / d beta_j = T_j^T ([R_j^T v_(j-1)]x J_j + dw_j/dbeta_j)`` with ``T_j = R_(j+1) ... R_n`` and ``J_j``
    piece j's body-frame rotation Jacobian (``dR_j = R_j [J_j dbeta_j]x``). One piece: the PCC body rate.
    """
    n = beta.shape[0]
    rots = np.empty((n + 1, 3, 3))  # prefix products R_1 ... R_j
    ri, v, u = np.empty((3, 3)), np.zeros(3), np.empty(3)
    w, w_k, w_kd = np.empty(3), np.empty((3, 2)), np.empty((3, 2))
    own, own_d = np.empty((n, 3, 2)), np.empty((n, 3, 2))  # d v_j / d beta_j, d beta_j', in frame j
    for a in range(3):
        for b in range(3):
            rots[0, a, b] = 1.0 if a == b else 0.0
    for k in range(n):
        pcc.rotation_kernel(beta[k, 0], beta[k, 1], ri)
        pcc.body_rate_kernel(beta[k, 0], beta[k, 1], beta_dot[k, 0], beta_dot[k, 1], w, w_k, w_kd)
        for a in range(3):  # u = R_k^T v_(k-1)
            u[a] = ri[0, a] * v[0] + ri[1, a] * v[1] + ri[2, a] * v[2]
        for j in range(2):  # [u]x J_k + dw/dbeta, with J_k = dw/dbeta' (the body-frame rotation Jacobian)
            own[k, 0, j] = u[1] * w_kd[2, j] - u[2] * w_kd[1, j] + w_k[0, j]
            own[k, 1, j] = u[2] * w_kd[0, j] - u[0] * w_kd[2, j] + w_k[1, j]
            own[k, 2, j] = u[0] * w_kd[1, j] - u[1] * w_kd[0, j] + w_k[2, j]
            for a in range(3):
                own_d[k, a, j] = w_kd[a, j]
        for a in range(3):
            v[a] = u[a] + w[a]
            for b in range(3):
                rots[k + 1, a, b] = rots[k, a, 0] * ri[0, b] + rots[k, a, 1] * ri[1, b] + rots[k, a, 2] * ri[2, b]
    for a in range(3):
        omega[a] = v[a]
    for k in range(n):  # T_k^T = (R_1..R_n)^T (R_1..R_k)
        for a in range(3):
            for j in range(2):
                acc = acc_d = 0.0
                for b in range(3):
                    t_ab = rots[n, 0, a] * rots[k + 1, 0, b] + rots[n, 1, a] * rots[k + 1, 1, b] \
                        + rots[n, 2, a] * rots[k + 1, 2, b]
                    acc += t_ab * own[k, b, j]
                    acc_d += t_ab * own_d[k, b, j]
                omega_D_beta[a, k, j], omega_D_beta_dot[a, k, j] = acc, acc_d


@njit(cache=True)
def shape_body_rate_kernel(kx, ky, vx, vy, c, c_dot, weights, omega, omega_D_q, omega_D_qdot, omega_D_c, omega_D_cdot):
    """:func:`chain_body_rate_kernel` in the shape's coordinates: the tip's body rate ``omega`` (3,) [rad/s] from
    ``kappa = (kx, ky)`` [rad], its rate ``(vx, vy)`` [rad/s], ``c`` (modes, 2) [rad] and ``c_dot`` (modes, 2)
    [rad/s] (``weights`` of :func:`piece_weights`). Fills ``omega_D_q``, ``omega_D_qdot`` (3, 3) (columns l_a,
    kappa_x, kappa_y; the l_a column zero) and ``omega_D_c``, ``omega_D_cdot`` (3, modes, 2)."""
    n, modes = weights.shape[0], weights.shape[1] - 1
    beta, beta_dot = np.empty((n, 2)), np.empty((n, 2))
    for k in range(n):
        beta[k, 0], beta[k, 1] = weights[k, 0] * kx, weights[k, 0] * ky
        beta_dot[k, 0], beta_dot[k, 1] = weights[k, 0] * vx, weights[k, 0] * vy
        for m in range(modes):
            for j in range(2):
                beta[k, j] += weights[k, m + 1] * c[m, j]
                beta_dot[k, j] += weights[k, m + 1] * c_dot[m, j]
    o_b, o_bd = np.empty((3, n, 2)), np.empty((3, n, 2))
    chain_body_rate_kernel(beta, beta_dot, omega, o_b, o_bd)
    _to_shape_coordinates(weights, o_b, omega_D_q, omega_D_c)
    _to_shape_coordinates(weights, o_bd, omega_D_qdot, omega_D_cdot)
    for a in range(3):
        omega_D_q[a, 0] = omega_D_qdot[a, 0] = 0.0


@njit(cache=True)
def _shapes(q, c, weights, offset_m, p, r, p_D_q, p_D_c, w_D_q, w_D_c):
    work = np.empty(shape_work_size(weights.shape[0]))
    for i in range(q.shape[0]):
        shape_kernel(q[i, 0], q[i, 1], q[i, 2], c[i], weights, offset_m, work, p[i], r[i], p_D_q[i], p_D_c[i],
                     w_D_q[i], w_D_c[i])


@dataclass(frozen=True)
class Pose:
    """A point up the tip axis and the tip frame, with Jacobians (leading axes those of q): ``point`` (..., 3) [m],
    ``rotation`` (..., 3, 3) base_R_tip, ``point_D_q`` (..., 3, 3), ``point_D_c`` (..., 3, modes, 2),
    ``rotation_D_q`` (..., 3, 3) and ``rotation_D_c`` (..., 3, modes, 2) body-frame (``dR = R [w]x``)."""

    point: np.ndarray
    rotation: np.ndarray
    point_D_q: np.ndarray
    point_D_c: np.ndarray
    rotation_D_q: np.ndarray
    rotation_D_c: np.ndarray


def point_pose(q, c, shape: Backbone, offset_m: float = 0.0) -> Pose:
    """The point ``offset_m`` [m] up the tip z axis and the tip frame of the backbone ``shape`` at q (..., 3) and
    c (..., modes, 2) [rad]: ``offset_m = 0`` the tip (end of the bending part), ``d_E`` the end effector."""
    q = np.asarray(q, dtype=float)
    c = np.asarray(c, dtype=float)
    if c.shape[-2:] != (shape.modes, 2):
        raise ValueError(f"backbone: c must be (..., {shape.modes}, 2), got {c.shape}")
    lead = np.broadcast_shapes(q.shape[:-1], c.shape[:-2])
    m = shape.modes
    n = int(np.prod(lead, dtype=int))
    qf = np.ascontiguousarray(np.broadcast_to(q, lead + (3,)).reshape(n, 3))
    cf = np.ascontiguousarray(np.broadcast_to(c, lead + (m, 2)).reshape(n, m, 2))
    out = (np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 3)), np.empty((n, 3, m, 2)), np.empty((n, 3, 3)),
           np.empty((n, 3, m, 2)))
    _shapes(qf, cf, np.ascontiguousarray(piece_weights(shape)), float(offset_m), *out)
    p, r, p_q, p_c, w_q, w_c = (x.reshape(lead + x.shape[1:]) for x in out)
    return Pose(p, r, p_q, p_c, w_q, w_c)


def marker_pose(q, c, shape: Backbone, geometry: Geometry) -> Pose:
    """Eq. 45-46 on the backbone: ``cam_p_marker`` [m] ``d_mk`` up the tip axis, seen through
    :func:`models.pcc.camera_point`; its Jacobians in the camera frame; ``rotation`` stays ``base_R_tip``."""
    pose = point_pose(q, c, shape, geometry.marker_offset_m)
    lead, m = pose.point.shape[:-1], shape.modes
    base_D = np.concatenate([pose.point_D_q, pose.point_D_c.reshape(lead + (3, 2 * m))], axis=-1)
    cam_p, cam_D = pcc.camera_point(pose.point, geometry, base_D)
    assert cam_D is not None
    return Pose(cam_p, pose.rotation, cam_D[..., :3], cam_D[..., 3:].reshape(lead + (3, m, 2)), pose.rotation_D_q,
                pose.rotation_D_c)


def gravity_coordinates(q, load: Load, shape: Backbone) -> tuple[np.ndarray, np.ndarray]:
    """The statics' shape coordinates ``c`` (..., modes, 2) [rad] at q (..., 3), and ``c_D_q`` (..., modes, 2, 3).

    ``c_m = g l_a (mu l_a^2 alpha_m + m_t l_a beta_m) B^-1 kappa`` (module docstring: first order in the bend
    and in the load, the weight's lever on the PCC arc of q; :data:`LOAD_WEIGHTS`).
    """
    q = np.asarray(q, dtype=float)
    la, kappa = q[..., 0], q[..., 1:]
    mu, mt, g = load.line_density_kg_m, load.tip_mass_kg, load.gravity_m_s2
    b_inv = np.linalg.inv(np.asarray(load.bend_stiffness_n_m2, dtype=float))
    alpha, beta = LOAD_WEIGHTS[:shape.modes, 0], LOAD_WEIGHTS[:shape.modes, 1]
    gain = g * (mu * la[..., None] ** 3 * alpha + mt * la[..., None] ** 2 * beta)  # (..., modes) [N m^2]
    gain_D_la = g * (3.0 * mu * la[..., None] ** 2 * alpha + 2.0 * mt * la[..., None] * beta)
    direction = kappa @ b_inv.T  # B^-1 kappa (..., 2) [rad / (N m^2)]
    c = gain[..., None] * direction[..., None, :]
    c_D_q = np.empty(c.shape + (3,))
    c_D_q[..., 0] = gain_D_la[..., None] * direction[..., None, :]
    c_D_q[..., 1:] = gain[..., None, None] * b_inv
    return c, c_D_q
