"""The process factor with the dynamic parameters as a variable (identification, estimation/identify/dynamics_graph.py).

The variable ``THETA`` holds ``z = ln(theta / theta_start)`` (n,) of the parameters of
estimation/identify/dynamics.py's PARAMETERS (chamber mass and damping, valve flow coefficient, orifice
radius and slider edge, heat coefficients): dimensionless, of order 0.1, well scaled beside the states'
graph units. The factor is :func:`estimation.factors.custom.process_factor`'s valve branch (Eq. 19-21,
the Gauss-Markov disturbance, the gyro bias walk; same rows, same noise) with two differences: the
kernels' parameter record is the one of theta, and the valve input of the step is the mean of
``models.valve.input_for_voltage_kernel`` over the interval's command voltages (the static valve map, Eq. 5-8), so that
the valve parameters act. Its Jacobian wrt the states is the step kernel's exact one; wrt ``z`` it is
central differences over records built once per value of ``z`` (:class:`ParameterRecords`) and shared
by every factor of a linearisation (a record costs ~0.5 ms to build, a residual ~3 us).
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
from numba import njit

from estimation.factors import process_kernels
from estimation.factors.custom import Context
from estimation.factors.keys import DIM, M_PER_UNIT, PA_PER_UNIT, SB, SP, SW, SX, W_TO_LENGTH_RATE, S
from models import system
from models.valve import input_for_voltage_kernel

THETA = gtsam.symbol("d", 0)
DZ = 1e-4  # central-difference step in z (a relative change of 1e-4 of each parameter)
_I3 = np.eye(3)


def _noise(sigmas) -> gtsam.noiseModel.Diagonal:
    return gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))


class ParameterRecords:
    """The kernels' records (models/kernel_params.py) at z and at its central-difference neighbours, one
    stack (1 + 2 n,) per value of z (the last one kept): entry 0 at z, entries 1 + 2j and 2 + 2j at
    ``z +- DZ e_j``. ``record_of_z(z)`` builds one record (shape (1,)); n = the size of z."""

    def __init__(self, record_of_z: Callable[[np.ndarray], np.ndarray], n: int):
        self.record_of_z = record_of_z
        self.n = n
        self._key: bytes | None = None
        self._stack: np.ndarray | None = None

    def stack(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        if z.shape != (self.n,):
            raise ValueError(f"z must have {self.n} values, got shape {z.shape}")
        key = z.tobytes()
        if key != self._key or self._stack is None:
            points = [z]
            for j in range(self.n):
                step = np.zeros(self.n)
                step[j] = DZ
                points += [z + step, z - step]
            self._stack = np.concatenate([self.record_of_z(p) for p in points])
            self._key = key
        return self._stack


@njit(cache=True, error_model="numpy")
def interval_inputs_kernel(volts, counts, kp_array, out):
    """The mean valve input of each interval (n, 3) [m^2] from its voltage samples ``volts[k, :counts[k]]``
    (n, m, 3) [V] (:func:`models.valve.input_for_voltage_kernel` per sample, then the mean: the map is nonlinear)."""
    kp = kp_array[0]
    for k in range(volts.shape[0]):
        for i in range(3):
            acc = 0.0
            for j in range(counts[k]):
                acc += input_for_voltage_kernel(volts[k, j, i], kp)
            out[k, i] = acc / counts[k]


@njit(cache=True, error_model="numpy")
def parametric_residual(p0, x0, p1, x1, volts, count, dt_s, substeps, pa_per_unit, m_per_unit, w_scale,
                        with_jacobian, kp_stack, dz, r, h_p0, h_x0, h_z):
    """The valve-driven rows (9) of the process factor with the records ``kp_stack`` (:class:`ParameterRecords`)
    and the input the mean of models.valve.input_for_voltage_kernel over ``volts[:count]`` (m, 3) [V]: fills r (9,)
    and, if with_jacobian, dr/dp(k) (9, 3), dr/dx(k) (9, 9) (exact) and dr/dz (9, N) (central differences)."""
    u = np.empty((1, 3))
    counts = np.array([count])
    vv = volts.reshape((1, volts.shape[0], 3))
    interval_inputs_kernel(vv, counts, kp_stack[0:1], u)
    process_kernels.dynamics_residual(p0, x0, p1, x1, u[0], dt_s, substeps, pa_per_unit, m_per_unit, w_scale,
                                      with_jacobian, kp_stack[0:1], r, h_p0, h_x0)
    if with_jacobian:
        rp, rm, unused = np.empty(9), np.empty(9), np.empty((0, 0))
        for j in range(h_z.shape[1]):
            plus, minus = kp_stack[1 + 2 * j:2 + 2 * j], kp_stack[2 + 2 * j:3 + 2 * j]
            interval_inputs_kernel(vv, counts, plus, u)
            process_kernels.dynamics_residual(p0, x0, p1, x1, u[0], dt_s, substeps, pa_per_unit, m_per_unit,
                                              w_scale, False, plus, rp, unused, unused)
            interval_inputs_kernel(vv, counts, minus, u)
            process_kernels.dynamics_residual(p0, x0, p1, x1, u[0], dt_s, substeps, pa_per_unit, m_per_unit,
                                              w_scale, False, minus, rm, unused, unused)
            for a in range(9):
                h_z[a, j] = (rp[a] - rm[a]) / (2.0 * dz)


def parametric_process_factor(ctx: Context, records: ParameterRecords, k: int, volts_v: np.ndarray,
                              model_sigma_scale: float = 1.0) -> gtsam.CustomFactor:
    """The process model from S(k) to S(k+1) with the parameters THETA (15 rows, graph units): rows 0-8
    Eq. 19-21 over the step driven by the command voltages ``volts_v`` (m, 3) [V] sampled in the interval
    (:func:`parametric_residual`), rows 9-11 the disturbance's Gauss-Markov step, rows 12-14 the gyro bias
    walk, as custom.process_factor; noise ``ctx.noise.process_step``, its rows 0-8 (what Eq. 19-21 miss)
    scaled by ``model_sigma_scale``."""
    volts = np.ascontiguousarray(volts_v, dtype=float)
    if volts.ndim != 2 or volts.shape[1] != 3 or volts.shape[0] < 1 or not np.all(np.isfinite(volts)):
        raise ValueError(f"volts_v must be (m >= 1, 3) finite voltages, got shape {volts.shape}")
    dt, phi = ctx.dt_s, ctx.noise.disturbance_phi
    ks0, ks1 = S(k), S(k + 1)
    n = records.n
    r, h_p0, h_x0, h_z9 = np.empty(DIM), np.empty((9, 3)), np.empty((9, 9)), np.empty((9, n))
    h0, h1, hz = np.zeros((DIM, DIM)), np.eye(DIM), np.zeros((DIM, n))
    h0[SW, SW], h0[SB, SB] = -phi * _I3, -_I3

    def error(this, values, H):
        s0, s1 = values.atVector(ks0), values.atVector(ks1)
        jac = H is not None
        parametric_residual(s0[SP], s0[SX], s1[SP], s1[SX], volts, volts.shape[0], dt, system.SUBSTEPS,
                            PA_PER_UNIT, M_PER_UNIT, W_TO_LENGTH_RATE, jac, records.stack(values.atVector(THETA)),
                            DZ, r[:9], h_p0, h_x0, h_z9)
        r[SW] = s1[SW] - phi * s0[SW]
        r[SB] = s1[SB] - s0[SB]
        if jac:
            h0[:9, SP], h0[:9, SX], hz[:9] = h_p0, h_x0, h_z9
            H[0], H[1], H[2] = h0, h1, hz
        return r

    sigmas = np.array(ctx.noise.process_step)
    sigmas[:9] *= model_sigma_scale
    return gtsam.CustomFactor(_noise(sigmas), [ks0, ks1, THETA], error)


def parameter_prior(n: int, sigma_z: float) -> gtsam.PriorFactorVector:
    """A weak prior ``z = 0`` (the start) on the n parameters, standard deviation ``sigma_z`` each (ln units)."""
    return gtsam.PriorFactorVector(THETA, np.zeros(n), _noise(np.full(n, sigma_z)))
