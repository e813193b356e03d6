"""GTSAM factors: thin adapters over the model functions of models/.

Every factor works in the graph units of :mod:`estimation.factors.keys`. A measurement taken at time
``t = t_k + tau dt`` (0 <= tau < 1) between grid states k and k+1 is attached *at its sample time*:
``(l, l')(t)`` is the cubic Hermite interpolant of the two states (exact for cubic motion, linear in
the states), and pressures are interpolated linearly. Each CustomFactor callback unpacks the values,
calls one model function, fills every ``H[i]`` (an unfilled ``H`` crashes the interpreter, see
gtsam-notes 2) and returns the unwhitened residual.

Linear measurements (pressure) and random walks are C++ factors: ``LinearContainerFactor`` around a
``JacobianFactor`` linearised at zero is exact for vector variables and costs ~2 us to linearise.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import gtsam
import numpy as np

from estimation.factors import kernels, process_kernels
from estimation.factors.keys import (
    DIM,
    M_PER_UNIT,
    M_S2_PER_UNIT,
    MOUNT,
    PA_PER_UNIT,
    RAD_PER_UNIT,
    RAD_S_PER_UNIT,
    SB,
    SL,
    SLD,
    SP,
    SW,
    SX,
    W_TO_LENGTH_RATE,
    S,
)
from models import kernel_params, orientation, pcc, system
from models.params import Params

_I3 = np.eye(3)




def hermite_weights(tau: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``(W0, W1)`` (6, 15): ``(l, l')(t_k + tau dt) = W0 S(k) + W1 S(k+1)`` (cubic Hermite, per chamber;
    the numba kernel kernels.hermite_weights, ~1 us)."""
    w0, w1 = np.zeros((6, DIM)), np.zeros((6, DIM))
    kernels.hermite_weights(float(tau), float(dt_s), SL.start, SLD.start, w0, w1)
    return w0, w1


def _diagonal(sigmas) -> gtsam.noiseModel.Diagonal:
    return _noise(tuple(float(v) for v in np.ravel(sigmas)), None)


def _robust_diagonal(sigmas, huber_k: float | None):
    """Diagonal noise, Huber-robust unless ``huber_k`` is None."""
    return _noise(tuple(float(v) for v in np.ravel(sigmas)), huber_k)


@functools.lru_cache(maxsize=256)
def _noise(sigmas: tuple, huber_k: float | None):
    """Noise models are immutable in GTSAM: one per distinct setting, shared by all factors."""
    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas))
    if huber_k is None:
        return base
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber_k), base)


@dataclass(frozen=True)
class Noise:
    """The standard deviation of every factor's residual, graph units (the process ones per grid step)."""

    process: np.ndarray  # (9,) p, l, l' over one step (Eq. 19-21 integrated)
    process_step: np.ndarray  # (15,) the rows of the process factor: process, then w and b
    disturbance_phi: float  # Gauss-Markov factor of w over one step
    disturbance: float  # its innovation per step
    bias_walk: float  # gyro bias walk per step
    pressure: float  # one pressure sample
    tilt: float  # [rad] per tilt axis
    gyro: float  # [rad/s] per axis
    camera: float  # one marker coordinate
    mounting: float  # prior of the mounting correction, per axis

    @classmethod
    def create(cls, params: Params, dt_s: float) -> Noise:
        est, sen, sq = params.estimator, params.sensors, np.sqrt(dt_s)
        phi = float(np.exp(-dt_s / est.disturbance_time_s))
        process = np.repeat([est.pressure_process_pa_sqrt_s / PA_PER_UNIT, est.length_process_m_sqrt_s / M_PER_UNIT,
                             est.rate_process_m_s_sqrt_s / M_PER_UNIT], 3) * sq
        disturbance = est.disturbance_m_s2 / M_S2_PER_UNIT * float(np.sqrt(1.0 - phi * phi))
        bias_walk = float(np.radians(est.gyro_bias_walk_deg_s_sqrt_s) / RAD_S_PER_UNIT * sq)
        step = np.r_[process, np.full(3, disturbance), np.full(3, bias_walk)]
        process.flags.writeable = step.flags.writeable = False
        return cls(process, step, phi, disturbance, bias_walk,
                   sen.pressure.noise_pa / PA_PER_UNIT, float(np.radians(sen.imu.orientation_noise_deg)),
                   sen.imu.gyro_noise_rad_s, sen.camera.noise_m / M_PER_UNIT,
                   float(np.radians(est.imu_mounting_sigma_deg) / RAD_PER_UNIT))


@dataclass(frozen=True)
class Context:
    """What every factor needs, computed once per estimator: the grid and the fixed matrices."""

    params: Params
    dt_s: float
    kappa_D_l: np.ndarray  # (2, 3) rad per graph length unit
    q_D_l: np.ndarray  # (3, 3) SI q per graph length unit
    imu_R_tip: np.ndarray  # (3, 3) the fused orientation's: mounting and accelerometer bias (fused_imu_R_tip)
    process: np.ndarray  # models/kernel_params.py's record, shape (1,)
    noise: Noise

    @classmethod
    def create(cls, params: Params) -> Context:
        q_d_l = pcc.config_matrix(params.geometry) * M_PER_UNIT
        dt = 1.0 / params.estimator.rate_hz
        imu_r_tip = orientation.fused_imu_R_tip(params.geometry, params.sensors.imu)
        return cls(params, dt, np.ascontiguousarray(q_d_l[1:]), q_d_l, np.ascontiguousarray(imu_r_tip),
                   kernel_params.from_params(params), Noise.create(params, dt))


# --- dynamics ----------------------------------------------------------------------------------------


def process_factor(ctx: Context, k: int, u_m2: np.ndarray | None) -> gtsam.CustomFactor:
    """The process model of the whole state from step k to k+1, one factor (15 rows, graph units):

    - rows 0-8, with the valve input ``u_m2`` (3,) [m^2] held over the step: Eq. 19-21,
      ``(p, l, l')(k+1) - step((p, l, l', w)(k), u)`` (``system.step_with_jacobian``, numba twin in
      process_kernels, plus the disturbance ``w`` held over the step);
      for logs without valve commands (``u_m2`` None): a random walk of the pressures (rows 0-2) and
      Eq. 21 driven by the pressures, linear over the step (rows 3-8);
    - rows 9-11: the chambers' unknown disturbance accelerations ``w`` as a Gauss-Markov process,
      ``w(k+1) = exp(-dt / tau) w(k) + n``, stationary standard deviation ``disturbance_m_s2``. What the
      paper calls "unknown disturbances" (Sec. 1: coupling of the chambers through the body,
      hysteresis, the tip mass) acts on Eq. 21 as slowly varying forces; the IMU and gyro observe their
      bending part, and the process keeps their unobservable common part near zero, with an honest
      covariance;
    - rows 12-14: the gyro bias as a random walk (``gyro_bias_walk_deg_s_sqrt_s``).

    One factor rather than one per part: each factor costs an online tick ~50 us (measured).
    Noise: ``ctx.noise`` (the process noise of ``params.estimator`` integrated over one step).
    """
    dt, consts, noise = ctx.dt_s, ctx.process, ctx.noise
    phi = noise.disturbance_phi
    valve = u_m2 is not None
    u = np.asarray(u_m2 if valve else np.zeros(3), dtype=float).copy()
    ks0, ks1 = S(k), S(k + 1)
    r, h_p0, h_p1, h_x0 = np.empty(DIM), np.empty((9, 3)), np.empty((6, 3)), np.empty((9, 9))
    h0, h1 = np.zeros((DIM, DIM)), np.eye(DIM)
    h0[SW, SW], h0[SB, SB] = -phi * _I3, -_I3
    if not valve:
        h0[SP, SP] = -_I3
    r_p, r_x, r_w, r_b = r[:3], r[3:9], r[SW], r[SB]

    def error(this, values, H):
        s0, s1 = values.atVector(ks0), values.atVector(ks1)
        jac = H is not None
        if valve:
            process_kernels.dynamics_residual(s0[SP], s0[SX], s1[SP], s1[SX], u, dt, system.SUBSTEPS, PA_PER_UNIT,
                                              M_PER_UNIT, W_TO_LENGTH_RATE, jac, consts, r[:9], h_p0, h_x0)
        else:
            r_p[:] = s1[SP] - s0[SP]
            process_kernels.mechanics_residual(s0[SP], s1[SP], s0[SX], s1[SX], dt, system.SUBSTEPS, PA_PER_UNIT,
                                               M_PER_UNIT, W_TO_LENGTH_RATE, jac, consts, r_x, h_p0[:6], h_p1,
                                               h_x0[:6])
        r_w[:] = s1[SW] - phi * s0[SW]
        r_b[:] = s1[SB] - s0[SB]
        if jac:
            if valve:
                h0[:9, SP], h0[:9, SX] = h_p0, h_x0
            else:
                h0[3:9, SP], h0[3:9, SX], h1[3:9, SP] = h_p0[:6], h_x0[:6], h_p1
            H[0], H[1] = h0, h1
        return r

    return gtsam.CustomFactor(_diagonal(noise.process_step), [ks0, ks1], error)


# --- measurements ------------------------------------------------------------------------------------


def _linear(keys_blocks: list[tuple[int, np.ndarray]], b: np.ndarray, noise) -> gtsam.LinearContainerFactor:
    """An exactly linear factor ``sum_i A_i x_i - b`` on vector variables (linearised at zero)."""
    args = []
    zero = gtsam.Values()
    for key, a in keys_blocks:
        args += [key, a]
        zero.insert(key, np.zeros(a.shape[1]))
    # The stub lists 1-3 (key, A) pairs as separate overloads, which *args cannot match.
    factor = gtsam.JacobianFactor(*args, b, noise)  # type: ignore[call-overload]
    return gtsam.LinearContainerFactor(factor, zero)


def pressure_factor(ctx: Context, k: int, tau: np.ndarray, chamber_pa: np.ndarray) -> gtsam.LinearContainerFactor:
    """Pressure samples (n, 3) [Pa] taken at ``t_k + tau dt`` (n,): ``(1 - tau) p(k) + tau p(k+1) = z``."""
    tau = np.asarray(tau, dtype=float)
    n = tau.size
    rows, cols = _pressure_entries(n)
    a0, a1 = np.zeros((3 * n, DIM)), np.zeros((3 * n, DIM))
    a0[rows, cols], a1[rows, cols] = np.repeat(1.0 - tau, 3), np.repeat(tau, 3)
    return _linear([(S(k), a0), (S(k + 1), a1)], np.asarray(chamber_pa, float).reshape(-1) / PA_PER_UNIT,
                   _pressure_noise(ctx.noise.pressure, n))


@functools.lru_cache(maxsize=64)
def _pressure_entries(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of each pressure's entry in the (3 n, 15) blocks of :func:`pressure_factor`."""
    return np.arange(3 * n), np.tile(np.arange(SP.start, SP.stop), n)


@functools.lru_cache(maxsize=64)
def _pressure_noise(sigma: float, n: int):
    return _diagonal(np.full(3 * n, sigma))


def _imu_keys(k: int, with_mount: bool) -> list[int]:
    """The keys of an IMU factor on the step k -> k+1: S(k), S(k+1) and, if estimated, MOUNT."""
    return [S(k), S(k + 1), MOUNT] if with_mount else [S(k), S(k + 1)]


def _set_imu_jacobians(H, h0: np.ndarray, h1: np.ndarray, hm: np.ndarray, with_mount: bool) -> None:
    """Fill a CustomFactor's ``H`` from a kernel's Jacobians wrt S(k), S(k+1) and MOUNT (if a key)."""
    H[0], H[1] = h0, h1
    if with_mount:
        H[2] = hm


def tilt_factor(ctx: Context, k: int, tau: float, up_measured: np.ndarray, huber_k: float | None,
                with_mount: bool = True) -> gtsam.CustomFactor:
    """IMU orientation as the direction of gravity (Eq. 12, 48-49): 2-D, yaw-free.

    ``up = Exp(mount) IMU_R_1 base_R_tip(kappa(t))^T e_z`` with the mounting correction ``MOUNT``.
    Residual: ``E^T (up - up_measured)`` [rad] with ``E`` an orthonormal basis of the tangent plane at
    the measured direction (orientation.tangent_basis): the tilt error, free of any chart singularity.
    ``kappa(t)`` comes from the Hermite-interpolated lengths (Eq. 13 inverted). Without ``with_mount``
    the mounting is taken as calibrated (no ``MOUNT`` key, zero correction).
    """
    w0, w1 = hermite_weights(tau, ctx.dt_s)
    w0l, w1l = w0[:3], w1[:3]
    up_meas = np.asarray(up_measured, dtype=float)
    zero = np.zeros(3)
    basis_t = np.empty((2, 3))
    orientation.tangent_basis_t(up_meas, basis_t)
    kappa_d_l, imu_r_tip = ctx.kappa_D_l, ctx.imu_R_tip
    kx0, kx1 = S(k), S(k + 1)
    r, h0, h1, hm = np.empty(2), np.empty((2, DIM)), np.empty((2, DIM)), np.empty((2, 3))

    def error(this, values, H):
        mount = values.atVector(MOUNT) if with_mount else zero
        kernels.tilt(values.atVector(kx0), values.atVector(kx1), mount, w0l, w1l, kappa_d_l,
                     imu_r_tip, RAD_PER_UNIT, basis_t, up_meas, r, h0, h1, hm)
        if H is not None:
            _set_imu_jacobians(H, h0, h1, hm, with_mount)
        return r

    return gtsam.CustomFactor(_robust_diagonal([ctx.noise.tilt] * 2, huber_k), _imu_keys(k, with_mount), error)


def gamma_factor(ctx: Context, k: int, tau: float, gamma_measured: np.ndarray, huber_k: float | None,
                 with_mount: bool = True) -> gtsam.CustomFactor:
    """IMU orientation as the paper's tilt angles ``(gamma_x, gamma_y)`` of ``world_R_imu`` (Eq. 29-31).

    The same information as :func:`tilt_factor` in the RPY chart (singular at 90 deg pitch, far outside
    the actuator's range). Residual [rad], wrapped to (-pi, pi].
    """
    w0, w1 = hermite_weights(tau, ctx.dt_s)
    w0l, w1l = w0[:3], w1[:3]
    g_meas = np.asarray(gamma_measured, dtype=float)
    kappa_d_l, imu_r_tip = ctx.kappa_D_l, ctx.imu_R_tip
    kx0, kx1 = S(k), S(k + 1)

    def error(this, values, H):
        l = w0l @ values.atVector(kx0) + w1l @ values.atVector(kx1)
        up_tip, up_d_kappa = orientation.tilt_with_jacobian(kappa_d_l @ l, imu_r_tip)
        mount = values.atVector(MOUNT) * RAD_PER_UNIT if with_mount else np.zeros(3)
        rot, up, up_d_mount = orientation.rotate_with_jacobian(mount, up_tip)
        gamma, gamma_d_up = orientation.gamma_from_up_with_jacobian(up)
        if H is not None:
            j = gamma_d_up @ rot @ up_d_kappa @ kappa_d_l
            H[0], H[1] = j @ w0l, j @ w1l
            if with_mount:
                H[2] = gamma_d_up @ up_d_mount * RAD_PER_UNIT
        return np.angle(np.exp(1j * (gamma - g_meas)))

    return gtsam.CustomFactor(_robust_diagonal([ctx.noise.tilt] * 2, huber_k), _imu_keys(k, with_mount), error)


def gyro_factor(ctx: Context, k: int, tau: float, omega_measured: np.ndarray, huber_k: float | None,
                with_mount: bool = True) -> gtsam.CustomFactor:
    """Gyro: ``Exp(mount) IMU_R_1 omega_tip(kappa, kappa') + bias - omega_measured`` [rad/s] (3).

    ``omega_tip`` is the body rate of the PCC tip frame (pcc.body_angular_velocity) from the
    interpolated lengths and rates; the bias is that of S(k) (held over the step).
    """
    w0, w1 = hermite_weights(tau, ctx.dt_s)
    om_meas = np.asarray(omega_measured, dtype=float)
    kappa_d_l, imu_r_tip = ctx.kappa_D_l, ctx.imu_R_tip
    kx0, kx1 = S(k), S(k + 1)
    bias_d_b = _I3 * RAD_S_PER_UNIT
    r, h0, h1, hm = np.empty(3), np.empty((3, DIM)), np.empty((3, DIM)), np.empty((3, 3))
    zero = np.zeros(3)

    def error(this, values, H):
        mount = values.atVector(MOUNT) if with_mount else zero
        s0 = values.atVector(kx0)
        kernels.gyro(s0, values.atVector(kx1), s0[SB], mount, w0, w1, kappa_d_l, imu_r_tip, RAD_S_PER_UNIT,
                     RAD_PER_UNIT, om_meas, r, h0, h1, hm)
        if H is not None:
            h0[:, SB] += bias_d_b
            _set_imu_jacobians(H, h0, h1, hm, with_mount)
        return r

    return gtsam.CustomFactor(_robust_diagonal([ctx.noise.gyro] * 3, huber_k), _imu_keys(k, with_mount), error)


def marker_factor(ctx: Context, k: int, tau: float, cam_p_marker_m: np.ndarray,
                  huber_k: float | None) -> gtsam.CustomFactor:
    """Camera marker (Eq. 45-46) [mm]: for identification only, never fused when judged by the camera."""
    w0, w1 = hermite_weights(tau, ctx.dt_s)
    w0l, w1l = w0[:3], w1[:3]
    meas = np.asarray(cam_p_marker_m, dtype=float)
    q_d_l, geom = ctx.q_D_l, ctx.params.geometry
    kx0, kx1 = S(k), S(k + 1)

    def error(this, values, H):
        l = w0l @ values.atVector(kx0) + w1l @ values.atVector(kx1)
        p, p_d_q = pcc.marker_position_with_jacobian(q_d_l @ l, geom)
        if H is not None:
            j = p_d_q @ q_d_l / M_PER_UNIT
            H[0], H[1] = j @ w0l, j @ w1l
        return (p - meas) / M_PER_UNIT

    return gtsam.CustomFactor(_robust_diagonal([ctx.noise.camera] * 3, huber_k), [kx0, kx1], error)


# --- priors ------------------------------------------------------------------------------------------


def mounting_prior(ctx: Context) -> gtsam.PriorFactorVector:
    """The IMU mounting correction: zero, within what the identification left (``imu_mounting_sigma_deg``)."""
    return gtsam.PriorFactorVector(MOUNT, np.zeros(3), _diagonal([ctx.noise.mounting] * 3))


def state_prior(k: int, s_graph, sigmas) -> gtsam.PriorFactorVector:
    """A prior on S(k) (graph units)."""
    return gtsam.PriorFactorVector(S(k), np.asarray(s_graph, float), _diagonal(sigmas))
