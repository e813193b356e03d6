"""The real-time loop of the paper's Fig. 1 against the digital twin (models/twin/plant.py), at 1 kHz.

Per control tick k (``t_k = k / params.controller.rate_hz``):

1. the samples that arrived by ``t_k`` (each with its latency, as :class:`~models.twin.plant.Plant` delivers
   them) go to the feedback source;
2. the feedback source ticks when it is due (below) and its result becomes usable ``c`` later, ``c`` its
   compute time;
3. the controllers compute the command from the reference at ``t_k`` and the newest usable feedback:
   the scenario's pressure set points through the SMC or PI, or its length set points through the
   cascade (controllers/cascade.py);
4. the plant runs the tick with that valve input and returns what arrived by ``t_{k+1}``.

Feedback (:data:`FEEDBACKS`), the chamber lengths and length rates (V and V' of Eq. 15) the controllers see:

- ``truth``: the twin's true state at ``t_k`` (``Plant.truth``), pressures included, at no cost: the
  oracle bound;
- ``static``: the paper's static inverse model (models/reconstruction.py ``static_inverse``, Eq. 32-43) on
  each new IMU orientation sample with the newest pressures; it gives lengths only, so the length rate is
  the difference of successive static lengths over their sample times, low-passed with a time constant of
  :data:`STATIC_RATE_TIME_CONSTANT_S` (first order, exact discretisation for the sample spacing). The
  length PIDs tuned on the undelayed plant (``T_u`` ~85 ms) limit-cycle on it: its lengths reach the
  controllers ~22 ms after the truth (the 40 Hz hold, the AHRS and the latencies), ~90 deg at 12 Hz, more
  than the rule's phase margin (pcc-steps, seed 0: l_1 at 8 Hz, 0.37 mm, the input's std 48 % of full
  scale). So the static feedback has its own length gains (``[controller] static_length_*``), the same
  rule on the plant as this feedback sees it (controllers/tuning.py ``feedback_timing``: sampled at the
  IMU's rate, its latency late; ``K_u`` ~7e6 Pa/m, ``T_u`` ~131 ms), as the paper tuned its PIDs on
  the bench with this feedback in the loop;
- ``fixed-lag``: estimation/online/fixed_lag.py's FixedLagEstimator, pushed every arrived sample (pressure,
  IMU orientation, gyro and the loop's own valve commands), ticked at its grid rate
  (``params.estimator.rate_hz``), its lengths and rates at "now" (the newest grid state, predicted across
  the sensors' latency);
- ``ekf``: estimation/baselines/ekf.py's EkfEstimator (the EKF a user would otherwise write), pushed and
  ticked the same way.

The pressure loop needs the chamber pressures at 1 kHz: with ``static`` and estimator feedback they
are the newest measured pressure samples (1 kHz, 1 ms latency), as on the bench. A pressure sensor that
stops (no finite sample newer than :data:`PRESSURE_TIMEOUT_S`) must not leave the SMC on its last sample
(an inlet opened against a frozen pressure fills the chamber to the supply; measured on circle-T5 with a
2 s dropout: |p - p_ref| mean 15.5 kPa, max 96.8 kPa). With ``fixed-lag`` feedback the pressure loop
switches to the estimator's pressure, which runs on the valve model (the loop's own commands) and the
IMU (mean 1.9 kPa, max 16.5 kPa, the marker within 2.5 mm of its path), and back at the next sample.
The static model has no pressure of its own, and the EKF's pressure without the sensor drifts (mean
12.2 kPa, max 126 kPa, the marker 37 mm off): with ``static`` and ``ekf`` feedback the valves close
(hold: the chambers keep their gas) until the sensor is back. Either way the tick is flagged in
``LoopRun.pressure_stale``.

The estimator's compute time makes the run honest. Each feedback tick is timed with ``perf_counter``
(or charged a fixed ``tick_cost_s``, for a reproducible run): a tick that starts at ``t_k`` and costs
``c`` delivers its result at ``t_k + c``, so it is first used at the first control tick at or after that;
the source is busy until then (one estimator thread: a tick due while it is busy starts at the first
control tick after it is free, with everything that arrived by then). A deadline miss is a tick that
finishes after its scheduled time plus its period (5 ms for the estimators, the IMU period for
the static model). The truth feedback costs nothing. The plant and the controllers themselves run in
simulated time (their compute time is not charged: the SMC and three PIDs take ~12 us a tick, timeit).

The plant's valve driver turns the commanded input into a voltage itself (``valve.voltage_for_input``, as
``spa simulate`` does); the controllers' dead-band blend (models/valve.py command_voltage_kernel) gives the
voltage they would send, which is what the command log's ``voltage_v`` records on the bench, but the
twin's spool is driven by the input (models/twin/bench.py has no voltage drive).

No feedback yet (before the first estimate is usable): the valves stay closed.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controllers.cascade import LengthCascade
from controllers.pid import PressurePI
from controllers.references import Reference, SetPoints
from controllers.smc import SlidingModeController
from estimation.baselines.ekf import EkfEstimator
from estimation.online.fixed_lag import FixedLagEstimator
from estimation.online.stream import SampleError
from models import chamber, pcc, reconstruction
from models.params import Params
from models.twin.plant import Plant
from models.twin.scenarios import Scenario, ScenarioError

FEEDBACKS = ("truth", "static", "fixed-lag", "ekf")
PRESSURE_CONTROLLERS = ("smc", "pi")
STATIC_RATE_TIME_CONSTANT_S = 0.05  # [chosen] low pass of the static model's differenced length rate (2 IMU periods)
PRESSURE_TIMEOUT_S = 0.01  # [chosen] a pressure sample older than this (10 sensor periods) is stale
_PUSHED = {"/bench/pressure": ("pressure", ("chamber_pa",)),
           "/imu/orientation": ("imu", ("orientation.x", "orientation.y", "orientation.z", "orientation.w")),
           "/imu/gyro": ("gyro", ("angular_velocity_rad_s.x", "angular_velocity_rad_s.y", "angular_velocity_rad_s.z")),
           "/bench/valve_command": ("valve", ("input_m2",))}


def _value(arrival, names) -> np.ndarray:
    return np.hstack([np.atleast_1d(np.asarray(arrival.fields[n], dtype=float)) for n in names])


@dataclass
class LoopRun:
    """A closed-loop run. Per control tick (N,): ``t_s``, the set points (``set_points``, sampled at the
    ticks), the pressure references of the inner loop ``pressure_ref_pa`` (N, 3) [Pa], the commands
    ``input_m2`` and ``voltage_v`` (N, 3), ``feedback_age_s`` (N,) (the tick's time minus the time the
    feedback's state refers to; inf before the first). ``feedback``: one row per feedback result the
    controllers used, ``t_s`` (state time), ``x`` (9,), ``started_s`` (when its tick started),
    ``applied_s`` (first control tick using it),
    ``tick_ms`` (its compute time, 0 for truth), ``imu_live``. ``pressure_stale`` (N,) bool: the newest
    pressure sample was older than :data:`PRESSURE_TIMEOUT_S` (the estimator's pressure was used, or with
    static feedback the valves were held closed; module docstring). ``plant``: the twin after the run (its
    ``run()`` is the log ``spa simulate`` writes). ``deadline_misses``: feedback ticks finished past their
    period; ``tick_ms``: every feedback tick's compute time."""

    feedback_name: str
    pressure_controller: str
    plant: Plant
    t_s: np.ndarray
    set_points: SetPoints
    pressure_ref_pa: np.ndarray
    input_m2: np.ndarray
    voltage_v: np.ndarray
    feedback_age_s: np.ndarray
    feedback: dict = field(default_factory=dict)
    tick_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    deadline_misses: int = 0
    status: dict = field(default_factory=dict)
    pressure_stale: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))


class _Timed:
    """One feedback thread: ticks timed (or charged ``tick_cost_s``), results usable once computed."""

    def __init__(self, period_s: float, tick_cost_s: float | None):
        self.period_s, self.tick_cost_s = period_s, tick_cost_s
        self.busy_until_s = -math.inf
        self.pending: list[tuple] = []  # (ready, start, state time, x, ms, imu live)
        self.tick_ms: list[float] = []
        self.misses = 0

    def run(self, scheduled_s: float, start_s: float, compute) -> None:
        wall = time.perf_counter()
        t_state, x, imu_live = compute()
        cost = time.perf_counter() - wall if self.tick_cost_s is None else self.tick_cost_s
        ready = start_s + cost
        self.busy_until_s = ready
        self.tick_ms.append(1e3 * cost)
        if ready > scheduled_s + self.period_s:
            self.misses += 1
        self.pending.append((ready, start_s, t_state, x, 1e3 * cost, imu_live))

    def usable(self, now_s: float):
        """The newest result ready by ``now_s`` (older ready ones are dropped), or None."""
        best = None
        while self.pending and self.pending[0][0] <= now_s + 1e-9:  # ready at a tick's time: that tick
            best = self.pending.pop(0)
        return best


class _StaticFeedback:
    """The paper's static inverse model (Eq. 32-43) on each new IMU sample, the rate by a filtered difference."""

    runs_on_model_pressure = False  # a stale pressure sensor closes the valves (module docstring)

    def __init__(self, params: Params, tick_cost_s: float | None):
        self.params = params
        self.timer = _Timed(1.0 / params.sensors.imu.orientation_rate_hz, tick_cost_s)
        self.pressure_pa: np.ndarray | None = None
        self.imu: tuple[float, np.ndarray] | None = None
        self.new_imu = False
        self.previous: tuple[float, np.ndarray] | None = None
        self.rate_m_s = np.zeros(3)

    def push(self, kind: str, sample_time_s: float, value: np.ndarray) -> None:
        if not np.all(np.isfinite(value)):
            return  # a NaN sample is dropped (the newest good one stays in use)
        if kind == "pressure":
            self.pressure_pa = value
        elif kind == "imu" and (self.imu is None or sample_time_s > self.imu[0]):
            self.imu, self.new_imu = (sample_time_s, value), True

    def tick(self, now_s: float) -> None:
        imu = self.imu  # set whenever new_imu is
        if not (self.new_imu and imu is not None and self.pressure_pa is not None
                and self.timer.busy_until_s <= now_s):
            return
        self.new_imu = False
        self.timer.run(imu[0], now_s, self._compute)

    def _compute(self):
        imu, pressure_pa = self.imu, self.pressure_pa
        if imu is None or pressure_pa is None:
            raise RuntimeError("static feedback computed before its first IMU and pressure samples")
        t, quat = imu
        lengths = reconstruction.static_inverse(quat[None, :], pressure_pa[None, :], self.params).length_m[0]
        if self.previous is not None and t > self.previous[0]:
            dt = t - self.previous[0]
            raw = (lengths - self.previous[1]) / dt
            self.rate_m_s += (1.0 - math.exp(-dt / STATIC_RATE_TIME_CONSTANT_S)) * (raw - self.rate_m_s)
        self.previous = (t, lengths)
        return t, np.concatenate([pressure_pa, lengths, self.rate_m_s]), True


class _EstimatorFeedback:
    """An online estimator (``estimator_type``: FixedLagEstimator, EkfEstimator) pushed every arrival,
    ticked on its grid."""

    estimator_type: type[FixedLagEstimator] | type[EkfEstimator]
    runs_on_model_pressure: bool  # with the pressure sensor stale: its pressure (True) or the valves closed

    def __init__(self, params: Params, tick_cost_s: float | None):
        self.params = params
        self.timer = _Timed(1.0 / params.estimator.rate_hz, tick_cost_s)
        _warm_up(params, self.estimator_type)
        self.estimator: FixedLagEstimator | EkfEstimator | None = None
        self.inbox: list[tuple[str, float, np.ndarray]] = []
        self.waiting: dict[str, tuple[float, np.ndarray]] = {}  # before the start: the newest sample per kind
        self.next_due_s = -math.inf

    def push(self, kind: str, sample_time_s: float, value: np.ndarray) -> None:
        """Queue a sample for the next tick. Before the estimator starts (no finite pressure yet) only the
        newest finite one of each kind is kept: the estimator starts at the tick's time, refuses fused
        samples from before it as too late and holds the newest valve command over its first interval, so
        nothing older is of use (and a pressure sensor that is late to start cannot grow the queue). A
        non-finite sample before the start is dropped uncounted (there is no estimator to count it yet)."""
        if self.estimator is not None:
            self.inbox.append((kind, sample_time_s, value))
        elif np.all(np.isfinite(value)) and sample_time_s >= self.waiting.get(kind, (-math.inf,))[0]:
            self.waiting[kind] = (sample_time_s, value)

    def tick(self, now_s: float) -> None:
        if self.estimator is None:
            first = self.waiting.get("pressure")
            if first is None:
                return
            p0 = first[1]
            x0 = np.concatenate([p0, chamber.static_length(p0, self.params), np.zeros(3)])
            self.estimator = self.estimator_type(self.params, now_s, x0)
            self.next_due_s = now_s
            self.inbox = [(kind, t, v) for kind, (t, v) in self.waiting.items()]
            self.waiting.clear()
        if now_s + 1e-12 < self.next_due_s or self.timer.busy_until_s > now_s:
            return
        scheduled = self.next_due_s
        self.timer.run(scheduled, now_s, lambda: self._compute(now_s))
        grid = self.estimator.grid
        self.next_due_s = grid.t0_s + (self.estimator.k + 1) * grid.dt_s  # the grid state after the newest

    def _compute(self, now_s: float):
        est = self.estimator
        if est is None:
            raise RuntimeError("estimator feedback computed before its estimator started")
        for kind, t, v in self.inbox:
            try:
                est.push(kind, t, v)
            except SampleError:
                pass  # a NaN or impossible sample: counted in the estimator's status, nothing else happens
        self.inbox.clear()
        e = est.estimate(now_s, covariance=False)
        return e.t_s, e.x, e.live["imu"]


class _FixedLagFeedback(_EstimatorFeedback):
    estimator_type = FixedLagEstimator
    runs_on_model_pressure = True  # a stale pressure sensor: the estimator's pressure (module docstring)


class _EkfFeedback(_EstimatorFeedback):
    estimator_type = EkfEstimator
    runs_on_model_pressure = False  # its pressure drifts without the sensor (module docstring)


def _warm_up(params: Params, estimator_type: type[FixedLagEstimator] | type[EkfEstimator]) -> None:
    """A throwaway estimator's first ticks, before the loop starts: compiling the kernels (seconds, once
    per process) is not a tick's cost, as a real controller starts after its estimator is loaded."""
    p0 = np.full(3, params.gas.atmosphere_pa)
    est = estimator_type(params, 0.0, np.concatenate([p0, chamber.static_length(p0, params), np.zeros(3)]))
    dt = est.grid.dt_s
    for j in range(1, 6):
        t = j * dt - 1e-3
        est.push("pressure", t, p0)
        est.push("valve", t, np.zeros(3))
        est.push("imu", t, np.array([0.0, 0.0, 0.0, 1.0]))
        est.push("gyro", t, np.zeros(3))
        est.estimate(j * dt, covariance=False)


def run_loop(scenario: Scenario | str | Path, params: Params, seed: int, feedback: str,
             pressure_controller: str | None = None, duration_s: float | None = None,
             tick_cost_s: float | None = None, events=(), progress=None, observer=None) -> LoopRun:
    """Run the closed-loop ``scenario`` (object, built-in name or path) on the twin (``params`` nominal, the
    truth drawn by ``seed``) with ``feedback`` (:data:`FEEDBACKS`) and the pressure controller
    ``pressure_controller`` ("smc", "pi"; default: the scenario's for a pressure scenario, else the SMC).

    tick_cost_s: charge every feedback tick this compute time [s] instead of the measured one (a
    reproducible run). events: ``(t_s, fn)`` pairs, ``fn(plant)`` called before the first tick at or after
    ``t_s`` (faults). progress: called with the fraction done. observer: called after every control tick
    as ``observer(plant, arrivals, feedback)``: the samples the tick's step returned (:class:`Arrival`) and
    the feedback result the tick first applied (``(t_s, x, started_s, applied_s, tick_ms, imu_live)``, or None).
    """
    if feedback not in FEEDBACKS:
        raise ScenarioError(f"feedback: expected one of {', '.join(FEEDBACKS)}, got {feedback!r}")
    if tick_cost_s is not None and not (math.isfinite(tick_cost_s) and tick_cost_s >= 0.0):
        raise ScenarioError(f"tick_cost_s must be >= 0, got {tick_cost_s!r}")
    plant = Plant(params, seed, duration_s, scenario=scenario)
    reference = Reference(plant.scenario, params)
    if pressure_controller is None:
        pressure_controller = plant.scenario.controller if reference.kind == "pressure" else "smc"
    if pressure_controller not in PRESSURE_CONTROLLERS:
        raise ScenarioError(f"pressure controller: expected smc or pi, got {pressure_controller!r}")
    rate_hz = params.controller.rate_hz
    n = int(round(plant.duration_s * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    sp = reference(t)
    controller: SlidingModeController | PressurePI | LengthCascade
    if reference.kind == "pressure":
        controller = (SlidingModeController if pressure_controller == "smc" else PressurePI).from_params(params)
    else:
        controller = LengthCascade.from_params(params, pressure_controller, feedback)
    sources: dict[str, type[_StaticFeedback] | type[_EstimatorFeedback]] = {
        "static": _StaticFeedback, "fixed-lag": _FixedLagFeedback, "ekf": _EkfFeedback}
    source_type = sources.get(feedback)
    source = None if source_type is None else source_type(params, tick_cost_s)
    events = sorted(events, key=lambda e: e[0])
    p_ref, inputs, volts = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
    age = np.full(n, np.inf)
    stale = np.zeros(n, dtype=bool)
    rows: dict[str, list] = {"t_s": [], "x": [], "started_s": [], "applied_s": [], "tick_ms": [], "imu_live": []}
    x_fb, t_fb = None, -math.inf
    pressure_pa, pressure_t = None, -math.inf
    arrivals: list = []
    closed = np.zeros(3)
    for k in range(n):
        now = t[k]
        while events and events[0][0] <= now + 1e-12:
            events.pop(0)[1](plant)
        for a in arrivals:
            kind_names = _PUSHED.get(a.topic)
            if kind_names is None:
                continue
            kind, names = kind_names
            value = _value(a, names)
            if kind == "pressure" and np.all(np.isfinite(value)) and a.sample_time_s > pressure_t:
                pressure_pa, pressure_t = value, a.sample_time_s
            if source is not None:
                source.push(kind, a.sample_time_s, value)
        applied = None
        if source is None:
            truth = plant.truth()
            x_fb, t_fb = np.concatenate([truth.pressure_pa, truth.length_m, truth.length_rate_m_s]), now
            applied = (now, x_fb, now, now, 0.0, True)
        else:
            source.tick(now)
            got = source.timer.usable(now)
            if got is not None:
                _, started, t_fb, x_fb, ms, live = got
                applied = (t_fb, x_fb, started, now, ms, live)
        if applied is not None:
            _append(rows, *applied)
        stale[k] = source is not None and now - pressure_t > PRESSURE_TIMEOUT_S
        if x_fb is None or stale[k] and not (source is not None and source.runs_on_model_pressure):
            u, v, pr = closed, closed, np.full(3, np.nan)
        else:
            p = x_fb[:3] if source is None or stale[k] else pressure_pa  # stale: the estimator's pressure
            if not isinstance(controller, LengthCascade):  # reference.kind == "pressure"
                out = controller.command(sp.value[k], sp.rate[k], p, x_fb[3:6], x_fb[6:9])
                pr = sp.value[k]
            else:
                c = controller.command(sp.value[k], sp.feedforward_pa[k], sp.feedforward_rate_pa_s[k], p, x_fb[3:6],
                                       x_fb[6:9])
                out, pr = c.valve, c.pressure_ref_pa
            u, v = out.input_m2, out.voltage_v
            age[k] = now - t_fb
        p_ref[k], inputs[k], volts[k] = pr, u, v
        arrivals = plant.step(u)
        if observer is not None:
            observer(plant, arrivals, applied)
        if progress is not None and k % 1000 == 0:
            progress(k / n)
    timer = None if source is None else source.timer
    fb = {key: np.asarray(val, dtype=float) for key, val in rows.items()}
    status: dict[str, object] = {}
    if isinstance(source, _EstimatorFeedback) and source.estimator is not None:
        status = {kind: {"accepted": st.accepted, "rejected": dict(st.rejected)}
                  for kind, st in source.estimator.status.items()}
        status["rebuilds"] = source.estimator.rebuilds
    return LoopRun(feedback, pressure_controller, plant, t, sp, p_ref, inputs, volts, age, fb,
                   np.asarray([] if timer is None else timer.tick_ms), 0 if timer is None else timer.misses, status,
                   stale)


def _append(rows, t_s, x, started_s, applied_s, ms, live) -> None:
    rows["t_s"].append(t_s)
    rows["x"].append(x)
    rows["started_s"].append(started_s)
    rows["applied_s"].append(applied_s)
    rows["tick_ms"].append(ms)
    rows["imu_live"].append(float(live))


def desired_marker_m(set_points: SetPoints, params: Params) -> np.ndarray:
    """The camera marker position [m] (N, 3) that the length set points (N, 3) put it at (Eq. 13 inverted,
    Eq. 24-27, the marker of Eq. 45-46 in the camera frame, nominal geometry); for pressure set points, the
    lengths those pressures hold at rest (Eq. 40-42)."""
    lengths = set_points.value if set_points.kind == "length" else chamber.static_length(set_points.value, params)
    return pcc.marker_position(pcc.q_from_lengths(lengths, params.geometry), params.geometry)
