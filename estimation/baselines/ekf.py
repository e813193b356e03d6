"""An extended Kalman filter on the estimator's models: what a user would otherwise write.

An EKF over ``(p, l, l', w, b_gyro)`` on the estimator's grid: the process model of Eq. 19-21 with the
disturbance process (the same discretisation and noise as the factor graph, models/system.py's
step kernels) and the pressure, tilt and gyro models of
estimation/factors/custom.py. A sample taken at ``t`` in ``(t_k, t_k+1]`` is applied at state k+1, with
the lengths carried back to ``t`` to first order (``l(t) = l - (t_k+1 - t) l'``). It is causal: each
state uses only samples taken up to it.
"""


from __future__ import annotations

import numpy as np

from estimation.estimate import Estimate
from estimation.factors import keys
from estimation.factors.graph import Grid, MeasurementError, Measurements, interval_inputs, values_of
from estimation.solvers.smoother import initial_guess
from models import orientation, pcc, system
from models.params import Params


def ekf(meas: Measurements, params: Params, progress=None) -> Estimate:
    """Extended Kalman filter over the pressure record's span on the estimator grid (causal)."""
    t_first, t_last = meas.time_span()
    grid = Grid(t_first, 1.0 / params.estimator.rate_hz)
    dt = grid.dt_s
    n = grid.states_until(t_last)
    times = grid.time(np.arange(n))
    u = interval_inputs(meas.series.get("valve"), grid, n - 1)
    est, sens = params.estimator, params.sensors
    geom = params.geometry
    c_kappa = pcc.config_matrix(geom)[1:]
    m = orientation.imu_R_tip(geom)

    # Samples by the state they are applied at (k+1 for t in (t_k, t_k+1]).
    def by_state(kind):
        if not meas.has(kind):
            return None
        s = meas.series[kind]
        k = grid.states_at(s.sample_time_s)
        ok = (k >= 0) & (k < n)
        return k[ok], s.sample_time_s[ok], values_of(kind, s)[ok]

    streams = {kind: by_state(kind) for kind in ("pressure", "imu", "gyro")}
    cursor = {kind: 0 for kind in streams}

    phi_w = np.exp(-dt / est.disturbance_time_s)
    q_proc = np.diag(np.concatenate([
        np.full(3, est.pressure_process_pa_sqrt_s**2 * dt), np.full(3, est.length_process_m_sqrt_s**2 * dt),
        np.full(3, est.rate_process_m_s_sqrt_s**2 * dt), np.full(3, est.disturbance_m_s2**2 * (1 - phi_w**2)),
        np.full(3, np.radians(est.gyro_bias_walk_deg_s_sqrt_s)**2 * dt)]))
    f = np.eye(15)
    f[3:6, 9:12], f[6:9, 9:12], f[9:12, 9:12] = 0.5 * dt * dt * np.eye(3), dt * np.eye(3), phi_w * np.eye(3)
    xs = np.concatenate([keys.to_si(initial_guess(meas, times[:1], params)[0]), np.zeros(6)])
    cov = np.diag(np.concatenate([np.full(3, 1e3**2), np.full(3, 2e-3**2), np.full(3, 0.05**2),
                                  np.full(3, est.disturbance_m_s2**2),
                                  np.full(3, np.radians(sens.imu.gyro_bias_deg_s)**2)]))
    out_x = np.empty((n, 9))
    out_cov = np.empty((n, 9, 9))
    out_b = np.empty((n, 3))
    sig_o = np.radians(sens.imu.orientation_noise_deg)
    sig_g = sens.imu.gyro_noise_rad_s
    for k in range(n):
        if k > 0:
            if u is None:
                x9, f[:9, :9] = _mechanics_step(xs[:9], dt, params)
            else:
                x9, f[:9, :9], _ = system.step_with_jacobian(xs[:9], u[k - 1], dt, params)
            w = xs[9:12]
            x9[3:6] += 0.5 * dt * dt * w
            x9[6:9] += dt * w
            xs = np.concatenate([x9, phi_w * w, xs[12:]])
            cov = f @ cov @ f.T + q_proc
        rows_h, rows_r, rows_var = [], [], []
        for kind, stream in streams.items():
            if stream is None:
                continue
            ks, ts, vals = stream
            i0 = cursor[kind]
            i1 = np.searchsorted(ks, k, side="right") if i0 < ks.size and ks[i0] <= k else i0
            cursor[kind] = i1
            for i in range(i0, i1):
                back = times[k] - ts[i]
                l_t = xs[3:6] - back * xs[6:9]
                if kind == "pressure":
                    h = np.zeros((3, 15))
                    h[:, :3] = np.eye(3)
                    rows_h.append(h), rows_r.append(vals[i] - xs[:3]), rows_var.append(np.full(3, sens.pressure.noise_pa**2))
                elif kind == "imu":
                    up_meas = orientation.up_from_quaternion(vals[i])
                    up, up_d_k = orientation.tilt_with_jacobian(c_kappa @ l_t, m)
                    e = orientation.tangent_basis(up_meas).T
                    h = np.zeros((2, 15))
                    j = e @ up_d_k @ c_kappa
                    h[:, 3:6], h[:, 6:9] = j, -back * j
                    rows_h.append(h), rows_r.append(-(e @ (up - up_meas))), rows_var.append(np.full(2, sig_o**2))
                else:
                    om, om_k, om_kd = pcc.body_angular_velocity_with_jacobian(c_kappa @ l_t, c_kappa @ xs[6:9])
                    h = np.zeros((3, 15))
                    jl = m @ om_k @ c_kappa
                    h[:, 3:6], h[:, 6:9], h[:, 12:] = jl, m @ om_kd @ c_kappa - back * jl, np.eye(3)
                    rows_h.append(h), rows_r.append(vals[i] - (m @ om + xs[12:])), rows_var.append(np.full(3, sig_g**2))
        if rows_h:
            h = np.vstack(rows_h)
            s_mat = h @ cov @ h.T + np.diag(np.concatenate(rows_var))
            gain = np.linalg.solve(s_mat, h @ cov).T
            xs = xs + gain @ np.concatenate(rows_r)
            i_kh = np.eye(15) - gain @ h
            cov = i_kh @ cov @ i_kh.T + gain @ np.diag(np.concatenate(rows_var)) @ gain.T  # Joseph form
        out_x[k], out_cov[k], out_b[k] = xs[:9], cov[:9, :9], xs[12:]
        if progress is not None and k % 2000 == 0:
            progress(k / n)
    return Estimate("ekf", times, out_x, out_cov, {"gyro_bias_rad_s": out_b})


def _mechanics_step(x9, dt, params):
    """The EKF's process model without valve data: pressures held, mechanics of Eq. 21."""
    y, y_d_y, y_d_p0, y_d_p1 = system.step_length_with_jacobian(x9[3:], x9[:3], x9[:3], dt, params)
    f = np.eye(9)
    f[3:, 3:] = y_d_y
    f[3:, :3] = y_d_p0 + y_d_p1
    return np.concatenate([x9[:3], y]), f
