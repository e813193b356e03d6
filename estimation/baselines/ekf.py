"""An extended Kalman filter on the estimator's models: what a user would otherwise write.

An EKF over ``(p, l, l', w, b_gyro)`` on the estimator's grid: the process model of Eq. 19-21 with the
disturbance process (the same discretisation and noise as the factor graph, models/system.py's
step kernels) and the pressure, tilt and gyro models of
estimation/factors/custom.py. A sample taken at ``t`` in ``(t_k, t_k+1]`` is applied at state k+1, with
the lengths carried back to ``t`` to first order (``l(t) = l - (t_k+1 - t) l'``). It is causal: each
state uses only samples taken up to it.

The filter's core (``kalman_predict``, ``kalman_update``: F, Q, H, R and the Joseph form) knows nothing of
the actuator; ``EkfModel`` holds the actuator's process and measurement models with their Jacobians,
each a function of the state alone so that tests can check them against central differences;
``EkfFilter`` is the filter's state and its two steps on those models.

Two ways to run it: :func:`ekf` over a whole log in sample-time order (offline, what ``spa smooth``
reports), and :class:`EkfEstimator`, stepped online with the fixed-lag estimator's interface
(``push`` what arrived, ``estimate`` at "now", estimation/online/stream.py's checks and sensor status):
there a sample that arrives after its state was passed (the IMU's latency) is applied at the newest
state, carried back to its sample time to first order like any other. A sensor that stops leaves the
filter predicting on the model and the others.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from estimation.estimate import Estimate
from estimation.factors import keys
from estimation.factors.graph import Grid, Measurements, interval_inputs, values_of
from estimation.online.stream import (
    FUSED,
    OnlineEstimate,
    SampleGate,
    SensorStatus,
    ValveCommands,
    checked_now,
    checked_start,
)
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
    imu_R_tip: np.ndarray  # (3, 3) tip frame -> the fused orientation's IMU frame (orientation.fused_imu_R_tip)

    @classmethod
    def from_params(cls, params: Params, dt_s: float) -> EkfModel:
        geom = params.geometry
        return cls(dt_s, params, float(np.exp(-dt_s / params.estimator.disturbance_time_s)),
                   pcc.config_matrix(geom)[1:], orientation.fused_imu_R_tip(geom, params.sensors.imu))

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


class EkfFilter:
    """The filter's state ``x`` (15,) and covariance (15, 15) in SI units on ``EkfModel``, its process
    noise per step and the measurement noise variances of ``params``; :meth:`predict` and :meth:`update`."""

    def __init__(self, params: Params, dt_s: float, x0: np.ndarray):
        est, sens = params.estimator, params.sensors
        self.model = model = EkfModel.from_params(params, dt_s)
        self.q_proc = np.diag(np.concatenate([
            np.full(3, est.pressure_process_pa_sqrt_s**2 * dt_s), np.full(3, est.length_process_m_sqrt_s**2 * dt_s),
            np.full(3, est.rate_process_m_s_sqrt_s**2 * dt_s),
            np.full(3, est.disturbance_m_s2**2 * (1 - model.phi_w**2)),
            np.full(3, np.radians(est.gyro_bias_walk_deg_s_sqrt_s)**2 * dt_s)]))
        self.measure = {"pressure": model.pressure, "imu": model.tilt, "gyro": model.gyro}
        self.noise_var = {"pressure": np.full(3, sens.pressure.noise_pa**2),
                          "imu": np.full(2, np.radians(sens.imu.orientation_noise_deg)**2),
                          "gyro": np.full(3, sens.imu.gyro_noise_rad_s**2)}
        self.x = np.asarray(x0, dtype=float)
        self.cov = self.initial_covariance(params)

    @staticmethod
    def initial_covariance(params: Params) -> np.ndarray:
        """The start covariance (15, 15): 1 kPa, 2 mm, 50 mm/s, the disturbance's and the gyro bias's own."""
        return np.diag(np.concatenate([np.full(3, 1e3**2), np.full(3, 2e-3**2), np.full(3, 0.05**2),
                                       np.full(3, params.estimator.disturbance_m_s2**2),
                                       np.full(3, np.radians(params.sensors.imu.gyro_bias_deg_s)**2)]))

    def predict(self, u_m2: np.ndarray | None) -> None:
        """One grid step with the valve input ``u_m2`` (3,) [m^2] held over it (None: no valve record)."""
        self.x, f = self.model.process(self.x, u_m2)
        self.cov = kalman_predict(self.cov, f, self.q_proc)

    def update(self, t_state_s: float, samples: list[tuple[str, float, np.ndarray]]) -> None:
        """One update with every sample ``(kind, t [s], values)`` (in this order), each carried back from
        the state's time ``t_state_s`` to its own (``EkfModel``); none: nothing happens."""
        rows_h, rows_r, rows_var = [], [], []
        for kind, t, value in samples:
            residual, h = self.measure[kind](self.x, value, t_state_s - t)
            rows_h.append(h)
            rows_r.append(residual)
            rows_var.append(self.noise_var[kind])
        if rows_h:
            self.x, self.cov = kalman_update(self.x, self.cov, np.vstack(rows_h), np.concatenate(rows_r),
                                             np.concatenate(rows_var))


def ekf(meas: Measurements, params: Params, progress: Callable[[float], object] | None = None) -> Estimate:
    """Extended Kalman filter over the pressure record's span on the estimator grid (causal)."""
    t_first, t_last = meas.time_span()
    grid = Grid(t_first, 1.0 / params.estimator.rate_hz)
    n = grid.states_until(t_last)
    times = grid.time(np.arange(n))
    u = interval_inputs(meas.series.get("valve"), grid, n - 1)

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
    filt = EkfFilter(params, grid.dt_s, np.concatenate([keys.to_si(initial_guess(meas, times[:1], params)[0]),
                                                        np.zeros(6)]))
    out_x = np.empty((n, 9))
    out_cov = np.empty((n, 9, 9))
    out_b = np.empty((n, 3))
    for k in range(n):
        if k > 0:
            filt.predict(None if u is None else u[k - 1])
        samples = []
        for kind, stream in streams.items():
            if stream is None:
                continue
            ks, ts, vals = stream
            i0 = cursor[kind]
            i1 = int(np.searchsorted(ks, k, side="right")) if i0 < ks.size and ks[i0] <= k else i0
            cursor[kind] = i1
            samples += [(kind, ts[i], vals[i]) for i in range(i0, i1)]
        filt.update(times[k], samples)
        out_x[k], out_cov[k], out_b[k] = filt.x[:9], filt.cov[:9, :9], filt.x[12:]
        if progress is not None and k % 2000 == 0:
            progress(k / n)
    return Estimate("ekf", times, out_x, out_cov, {"gyro_bias_rad_s": out_b})


class EkfEstimator:
    """:class:`EkfFilter` stepped online, with the interface of the fixed-lag estimator
    (estimation/online/fixed_lag.py ``FixedLagEstimator``): ``push`` each sample as it arrives (checked and
    counted as there, estimation/online/stream.py; a sample more than ``params.estimator.lag_s`` older
    than the newest state is too late), then ``estimate`` at the current time.

    ``estimate`` predicts the state grid up to the first state at or after now; each new state takes the
    samples of its interval, and the samples that arrived after their state was passed (latency) are
    applied at the newest state, carried back to their sample time. Should the filter ever turn
    non-finite, it restarts from the last finite state on the start covariance (counted in ``rebuilds``).
    """

    def __init__(self, params: Params, t0_s: float, initial_x: np.ndarray):
        """``t0_s`` [s]: the first grid state's time; ``initial_x`` (9,): the state there, SI (p [Pa],
        l [m], l' [m/s]), as for ``FixedLagEstimator``; the disturbance and gyro bias start at zero."""
        t0_s, initial_x = checked_start(t0_s, initial_x)
        self.params = params
        self.grid = Grid(t0_s, 1.0 / params.estimator.rate_hz)
        self.gate = SampleGate(params, self.grid, max_lead_s=params.estimator.lag_s)
        self.status: dict[str, SensorStatus] = self.gate.status
        self._late_steps = math.floor(params.estimator.lag_s / self.grid.dt_s)
        self.gate.oldest_k = -self._late_steps
        self.filter = EkfFilter(params, self.grid.dt_s, np.concatenate([initial_x, np.zeros(6)]))
        self._pending: dict[str, list[tuple[int, float, np.ndarray]]] = {kind: [] for kind in FUSED}
        self._commands = ValveCommands()
        self._last_good = self.filter.x.copy()
        self.k = 0
        self.rebuilds = 0

    def push(self, kind: str, sample_time_s: float, value: object) -> bool:
        """Queue one sample (SI; IMU: quaternion x, y, z, w; valve: u [m^2]); False if rejected as
        duplicated, out of order or too late; :class:`~estimation.online.stream.SampleError` for what is
        no sample (``FixedLagEstimator.push``)."""
        return self.gate.admit_into(kind, sample_time_s, value, self._commands, self._pending)

    def estimate(self, t_now_s: float, covariance: bool = True) -> OnlineEstimate:
        """Predict up to ``t_now_s``, fuse what arrived, and return the state at now (the first grid state
        at or after it), with its covariance unless ``covariance=False``."""
        filt, grid = self.filter, self.grid
        k_now = max(grid.state_at(checked_now(t_now_s)), self.k)
        for k in range(self.k, k_now + 1):
            if k > self.k:
                filt.predict(self._commands.over(k - 1, self.status["valve"].accepted > 0))
            try:
                filt.update(grid.t0_s + k * grid.dt_s, self._due(k))
            except np.linalg.LinAlgError:  # a singular innovation: as a non-finite state, rebuilt
                filt.x = np.full_like(filt.x, np.nan)
            if not (np.all(np.isfinite(filt.x)) and np.all(np.isfinite(filt.cov))):
                self.rebuilds += 1
                filt.x, filt.cov = self._last_good.copy(), filt.initial_covariance(self.params)
            self._last_good = filt.x.copy()
        self.k = self.gate.newest_k = k_now
        self.gate.oldest_k = k_now - self._late_steps
        live, age = self.gate.liveness(t_now_s)
        x = filt.x
        return OnlineEstimate(grid.t0_s + k_now * grid.dt_s, x[:9].copy(), filt.cov[:9, :9].copy() if covariance
                              else None, x[12:].copy(), live, age, self.rebuilds, 0, self.params.geometry,
                              self.params.chamber)

    def _due(self, k: int) -> list[tuple[str, float, np.ndarray]]:
        """The pending samples taken by state k's time (``Grid.state_at`` <= k), by sensor, oldest first."""
        out = []
        for kind, pend in self._pending.items():
            n = 0
            while n < len(pend) and self.grid.state_at(pend[n][1]) <= k:
                n += 1
            out += [(kind, t, v) for _, t, v in pend[:n]]
            del pend[:n]
        return out


def _mechanics_step(x9: np.ndarray, dt: float, params: Params) -> tuple[np.ndarray, np.ndarray]:
    """The EKF's process model without valve data: pressures held, mechanics of Eq. 21."""
    y, y_d_y, y_d_p0, y_d_p1 = system.step_length_with_jacobian(x9[3:], x9[:3], x9[:3], dt, params)
    f = np.eye(9)
    f[3:, 3:] = y_d_y
    f[3:, :3] = y_d_p0 + y_d_p1
    return np.concatenate([x9[:3], y]), f
