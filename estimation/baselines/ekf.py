"""An extended Kalman filter on the estimator's models: what a user would otherwise write.

An EKF over ``(p, l, l', w, b_gyro)`` on the estimator's grid: the process model of Eq. 19-21 with the
disturbance process (the same discretisation and noise as the factor graph, models/system.py's
step kernels) and the pressure, tilt and gyro models of
estimation/factors/custom.py. A sample taken at ``t`` in ``(t_k, t_k+1]`` is applied at state k+1, with
the lengths carried back to ``t`` to first order (``l(t) = l - (t_k+1 - t) l'``). It is causal: each
state uses only samples taken up to it.

The filter's core (``kalman_predict``, ``kalman_update``: F, Q, H, R and the Joseph form) knows nothing of
the actuator; ``EkfModel`` holds the actuator's process and measurement models with their Jacobians,
each a function of the state alone so that tests can check them against central differences.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from estimation.estimate import Estimate
from estimation.factors import keys
from estimation.factors.graph import Grid, Measurements, interval_inputs, values_of
from estimation.solvers.smoother import initial_guess
from models import orientation, pcc, system
from models.params import Params

DIM = 15  # (p [Pa] 3, l [m] 3, l' [m/s] 3, w [m/s^2] 3, b_gyro [rad/s] 3)


def kalman_predict(cov: np.ndarray, f: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Covariance (n, n) after a step with transition Jacobian ``f`` (n, n) and process noise ``q`` (n, n)."""
    return f @ cov @ f.T + q


def kalman_update(x: np.ndarray, cov: np.ndarray, h: np.ndarray, residual: np.ndarray,
                  r_var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(state (n,), covariance (n, n)) after measurements with Jacobian ``h`` (m, n), ``residual`` = z - h(x)
    (m,) and independent noise variances ``r_var`` (m,); the covariance in the Joseph form."""
    r = np.diag(r_var)
    s_mat = h @ cov @ h.T + r
    gain = np.linalg.solve(s_mat, h @ cov).T
    i_kh = np.eye(x.size) - gain @ h
    return x + gain @ residual, i_kh @ cov @ i_kh.T + gain @ r @ gain.T


@dataclass(frozen=True)
class EkfModel:
    """The EKF's models over the state ``x`` (15,) in SI units (``DIM``), each returning its Jacobian.

    A measurement model returns ``(residual = z - h(x), H = dh/dx)``; ``back_s`` [s] is how long before
    the state's time the sample was taken (the lengths are carried back by ``back_s * l'``).
    """

    dt_s: float
    params: Params
    phi_w: float  # disturbance decay per step, exp(-dt / tau)
    c_kappa: np.ndarray  # (2, 3) lengths [m] -> curvature (kappa_x, kappa_y) [1/m]: rows of the inverse of Eq. 13
    imu_R_tip: np.ndarray  # (3, 3) tip frame -> IMU frame

    @classmethod
    def from_params(cls, params: Params, dt_s: float) -> EkfModel:
        geom = params.geometry
        return cls(dt_s, params, float(np.exp(-dt_s / params.estimator.disturbance_time_s)),
                   pcc.config_matrix(geom)[1:], orientation.imu_R_tip(geom))

    def process(self, xs: np.ndarray, u_m2: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """(next state (15,), F (15, 15)) over one step: Eq. 19-21 (pressures held without valve input
        ``u_m2`` (3,) [m^2]), the disturbance ``w`` integrated into l and l' and decaying, the bias held."""
        dt = self.dt_s
        f = np.eye(DIM)
        if u_m2 is None:
            x9, f[:9, :9] = _mechanics_step(xs[:9], dt, self.params)
        else:
            x9, f[:9, :9], _ = system.step_with_jacobian(xs[:9], u_m2, dt, self.params)
        w = xs[9:12]
        x9[3:6] += 0.5 * dt * dt * w
        x9[6:9] += dt * w
        f[3:6, 9:12], f[6:9, 9:12], f[9:12, 9:12] = 0.5 * dt * dt * np.eye(3), dt * np.eye(3), self.phi_w * np.eye(3)
        return np.concatenate([x9, self.phi_w * w, xs[12:]]), f

    def pressure(self, xs: np.ndarray, z_pa: np.ndarray, back_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Chamber pressures ``z_pa`` (3,) [Pa] (the state's own, not carried back): residual (3,), H (3, 15)."""
        h = np.zeros((3, DIM))
        h[:, :3] = np.eye(3)
        return z_pa - xs[:3], h

    def tilt(self, xs: np.ndarray, q_xyzw: np.ndarray, back_s: float) -> tuple[np.ndarray, np.ndarray]:
        """IMU orientation ``q_xyzw`` (4,): the up direction's residual in its tangent basis (2,) [rad], H (2, 15)."""
        up_meas = orientation.up_from_quaternion(q_xyzw)
        up, up_d_k = orientation.tilt_with_jacobian(self.c_kappa @ (xs[3:6] - back_s * xs[6:9]), self.imu_R_tip)
        e = orientation.tangent_basis(up_meas).T
        h = np.zeros((2, DIM))
        j = e @ up_d_k @ self.c_kappa
        h[:, 3:6], h[:, 6:9] = j, -back_s * j
        return -(e @ (up - up_meas)), h

    def gyro(self, xs: np.ndarray, z_rad_s: np.ndarray, back_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Gyro rates ``z_rad_s`` (3,) [rad/s] = body angular velocity of the PCC arc + bias: residual, H (3, 15)."""
        m = self.imu_R_tip
        om, om_k, om_kd = pcc.body_angular_velocity_with_jacobian(self.c_kappa @ (xs[3:6] - back_s * xs[6:9]),
                                                                  self.c_kappa @ xs[6:9])
        h = np.zeros((3, DIM))
        jl = m @ om_k @ self.c_kappa
        h[:, 3:6], h[:, 6:9], h[:, 12:] = jl, m @ om_kd @ self.c_kappa - back_s * jl, np.eye(3)
        return z_rad_s - (m @ om + xs[12:]), h


def ekf(meas: Measurements, params: Params, progress: Callable[[float], object] | None = None) -> Estimate:
    """Extended Kalman filter over the pressure record's span on the estimator grid (causal)."""
    t_first, t_last = meas.time_span()
    grid = Grid(t_first, 1.0 / params.estimator.rate_hz)
    dt = grid.dt_s
    n = grid.states_until(t_last)
    times = grid.time(np.arange(n))
    u = interval_inputs(meas.series.get("valve"), grid, n - 1)
    est, sens = params.estimator, params.sensors
    model = EkfModel.from_params(params, dt)

    # Samples by the state they are applied at (k+1 for t in (t_k, t_k+1]).
    def by_state(kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        if not meas.has(kind):
            return None
        s = meas.series[kind]
        k = grid.states_at(s.sample_time_s)
        ok = (k >= 0) & (k < n)
        return k[ok], s.sample_time_s[ok], values_of(kind, s)[ok]

    streams = {kind: by_state(kind) for kind in ("pressure", "imu", "gyro")}
    cursor = {kind: 0 for kind in streams}
    measure = {"pressure": model.pressure, "imu": model.tilt, "gyro": model.gyro}
    noise_var = {"pressure": np.full(3, sens.pressure.noise_pa**2),
                 "imu": np.full(2, np.radians(sens.imu.orientation_noise_deg)**2),
                 "gyro": np.full(3, sens.imu.gyro_noise_rad_s**2)}

    q_proc = np.diag(np.concatenate([
        np.full(3, est.pressure_process_pa_sqrt_s**2 * dt), np.full(3, est.length_process_m_sqrt_s**2 * dt),
        np.full(3, est.rate_process_m_s_sqrt_s**2 * dt), np.full(3, est.disturbance_m_s2**2 * (1 - model.phi_w**2)),
        np.full(3, np.radians(est.gyro_bias_walk_deg_s_sqrt_s)**2 * dt)]))
    xs = np.concatenate([keys.to_si(initial_guess(meas, times[:1], params)[0]), np.zeros(6)])
    cov = np.diag(np.concatenate([np.full(3, 1e3**2), np.full(3, 2e-3**2), np.full(3, 0.05**2),
                                  np.full(3, est.disturbance_m_s2**2),
                                  np.full(3, np.radians(sens.imu.gyro_bias_deg_s)**2)]))
    out_x = np.empty((n, 9))
    out_cov = np.empty((n, 9, 9))
    out_b = np.empty((n, 3))
    for k in range(n):
        if k > 0:
            xs, f = model.process(xs, None if u is None else u[k - 1])
            cov = kalman_predict(cov, f, q_proc)
        rows_h, rows_r, rows_var = [], [], []
        for kind, stream in streams.items():
            if stream is None:
                continue
            ks, ts, vals = stream
            i0 = cursor[kind]
            i1 = int(np.searchsorted(ks, k, side="right")) if i0 < ks.size and ks[i0] <= k else i0
            cursor[kind] = i1
            for i in range(i0, i1):
                residual, h = measure[kind](xs, vals[i], times[k] - ts[i])
                rows_h.append(h)
                rows_r.append(residual)
                rows_var.append(noise_var[kind])
        if rows_h:
            xs, cov = kalman_update(xs, cov, np.vstack(rows_h), np.concatenate(rows_r), np.concatenate(rows_var))
        out_x[k], out_cov[k], out_b[k] = xs[:9], cov[:9, :9], xs[12:]
        if progress is not None and k % 2000 == 0:
            progress(k / n)
    return Estimate("ekf", times, out_x, out_cov, {"gyro_bias_rad_s": out_b})


def _mechanics_step(x9: np.ndarray, dt: float, params: Params) -> tuple[np.ndarray, np.ndarray]:
    """The EKF's process model without valve data: pressures held, mechanics of Eq. 21."""
    y, y_d_y, y_d_p0, y_d_p1 = system.step_length_with_jacobian(x9[3:], x9[:3], x9[:3], dt, params)
    f = np.eye(9)
    f[3:, 3:] = y_d_y
    f[3:, :3] = y_d_p0 + y_d_p1
    return np.concatenate([x9[:3], y]), f
