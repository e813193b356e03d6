"""The dynamic parameters from the step responses of an identification run (Sec. 4.1, Eq. 51): the chamber
mass and damping (Eq. 18), the valve's flow coefficient, orifice radius and slider edge (the dead band,
Eq. 1-6) and the heat coefficients (Eq. 14).

The step responses are simulated with the estimator's own process model (models/system.py's RK4 step
kernel, Eq. 19-21, the kernels' parameter record of models/kernel_params.py), driven by the log's
measured valve *voltages* through the valve's static map: the spool at rest under the command (Eq. 7-8
with the accelerations, the velocity and the friction zero: ``x_s = (K/tau) V / 2k``), the opening
coordinate (Eq. 5) and the orifice area (Eq. 6), ``u = c_f A``. That map is where the valve parameters
act: the log's ``input_m2`` is the controller's wish, the voltage is what drove the valve. Each step
starts from rest at the measured pressures (the lengths of Eq. 40-42 for them, zero rates), a little
before the first command that opens a valve past ``STEP_COMMAND_FRACTION`` of its range after a quiet
``QUIET_S``; it runs ``window_s``.

Two ways, side by side (:func:`identify_dynamics`):

- ``"cma"`` / ``"de"``: the paper's global search (it used particle swarm) with a maintained optimizer,
  CMA-ES (``cma``) or scipy's differential evolution, on the cost :func:`cost`: Eq. 51's marker term
  ``mean(|e| |e_xy|)`` (the Euclidean marker error weighted by its xy part, the bending) over the camera
  samples, over the camera's noise squared, on the marker's displacement from rest before the step (the
  static offset is the stiffness and geometry identifications' to remove), plus the mean squared pressure
  error over the pressure sensor's noise squared (the valve and heat parameters act on the pressures
  first; Eq. 51 alone is a geometry fit). The search runs in ``z = ln(value / start)`` within a factor
  ``SEARCH_FACTOR`` either way, from the start; it returns the best point it evaluated.
- ``"graph"``: the parameters as one variable of the batch factor graph, smoothed jointly with the
  states (estimation/identify/dynamics_graph.py), with their marginal covariance as the std.

The twin's truth has physics the model lacks (spool dynamics, tube, coupling, hysteresis, heat
exchange): what is identified is the model's *effective* parameters, the ones whose predicted step
response matches the bench best. c_f, alpha_in and alpha_out act on the pressures nearly as the products
``c_f alpha_in`` (filling) and ``c_f alpha_out`` (venting): their split rests on the orifice shape and the
rate term ``alpha p l'/l``, weakly; the graph's covariance says how weakly.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numba import njit

from estimation.factors.graph import MeasurementError, Measurements, values_of
from estimation.factors.parametric import interval_inputs_kernel
from estimation.identify.result import Identified
from models import chamber, kernel_params, pcc, system
from models.params import Params

_VALVE_AND_HEAT = (("valve.flow_coefficient", 1), ("valve.orifice_radius_m", 1), ("valve.slider_edge_m", 1),
                   ("chamber.alpha_in", 1), ("chamber.alpha_out", 1), ("chamber.alpha", 1))
#: The identified parameters: (dotted TOML key, number of values), in the order of the vector theta, for the
#: lumped mass and damping of Eq. 18 (``[chamber] dynamics = "lumped"``)...
PARAMETERS: tuple[tuple[str, int], ...] = (("chamber.mass_kg", 3), ("chamber.damping_ns_m", 3)) + _VALVE_AND_HEAT
#: ...and for the modal ones (``dynamics = "modal"``: the axial and the bending mode's mass and damping).
MODAL_PARAMETERS: tuple[tuple[str, int], ...] = (
    ("chamber.axial_mass_kg", 1), ("chamber.bending_mass_kg", 1), ("chamber.axial_damping_ns_m", 1),
    ("chamber.bending_damping_ns_m", 1)) + _VALVE_AND_HEAT
N_THETA = sum(n for _, n in PARAMETERS)  # the lumped model's; n_theta(params) in general
METHODS = ("cma", "de", "graph")
STEP_COMMAND_FRACTION = 0.4  # a step opens a valve past this fraction of the command range...
QUIET_S = 0.5  # ...after every command stayed below it this long
LEAD_S = 0.1  # a step's simulation starts this long before its first large command
WINDOW_S = 1.0  # and runs this long (the chamber oscillation of Fig. 6 has died out by then)
SEARCH_FACTOR = 3.0  # the global search looks within start / 3 .. start * 3 per parameter...
# ...but for the modal masses and dampings within a factor 100: a rod's axial and bending modes are far from the
# lumped model's one mass (the Cosserat twin: axial ~31 Hz, bending ~2 Hz against the lumped 7 Hz, masses
# ~0.013 and ~2.8 kg against 0.25; its damping is proportional to the mass).
MODAL_SEARCH_FACTOR = 100.0


def parameters(params: Params) -> tuple[tuple[str, int], ...]:
    """The identified parameters for ``params.chamber.dynamics``: PARAMETERS or MODAL_PARAMETERS."""
    return MODAL_PARAMETERS if params.chamber.dynamics == "modal" else PARAMETERS


def n_theta(params: Params) -> int:
    """The size of theta for ``params.chamber.dynamics``."""
    return sum(n for _, n in parameters(params))


def theta_of(params: Params) -> np.ndarray:
    """The identified parameters of ``params`` as the vector theta (n_theta,), SI, in :func:`parameters`' order."""
    values: list[float] = []
    for key, n in parameters(params):
        section, name = key.split(".")
        value = getattr(getattr(params, section), name)
        values += [float(v) for v in value] if n > 1 else [float(value)]
    return np.array(values, dtype=float)


def with_theta(params: Params, theta) -> Params:
    """``params`` with the identified parameters (:func:`parameters`) set from theta (n_theta,) [SI]."""
    t = [float(v) for v in np.asarray(theta, dtype=float)]
    changes: dict[str, dict] = {}
    i = 0
    for key, n in parameters(params):
        section, name = key.split(".")
        changes.setdefault(section, {})[name] = tuple(t[i:i + n]) if n > 1 else t[i]
        i += n
    return params.replace(**{section: dataclasses.replace(getattr(params, section), **values)
                             for section, values in changes.items()})


def record_of(params: Params) -> np.ndarray:
    """The kernels' parameter record (shape (1,)) of ``params``, built fresh (kernel_params.record)."""
    return kernel_params.record(params.gas, params.chamber, params.geometry, params.valve, params.tube)


def identified_records(theta, std, source: str, params: Params) -> list[Identified]:
    """theta (n_theta,) and its std (n_theta,) or None as one Identified per TOML key of :func:`parameters`
    (lists per chamber)."""
    out, i = [], 0
    for key, n in parameters(params):
        value = [float(v) for v in theta[i:i + n]]
        sd = None if std is None else [float(v) for v in std[i:i + n]]
        out.append(Identified(key, value if n > 1 else value[0], None if sd is None else (sd if n > 1 else sd[0]),
                              source))
        i += n
    return out


# --- the model's step response -----------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def simulate_kernel(x0, volts, counts, dt_s, substeps, kp_array, out_x):
    """Step responses of Eq. 19-21 (system.step_kernel, VALVE) from x0 (S, 9) [SI] driven by the voltage
    samples (S, n, m, 3) [V] of each interval (``counts`` (S, n) of them): the states (S, n + 1, 9)."""
    kp = kp_array[0]
    n = volts.shape[1]
    u = np.empty((n, 3))
    x, x_next, f, g = np.empty(9), np.empty(9), np.empty((9, 9)), np.empty((9, 3))
    for s in range(x0.shape[0]):
        interval_inputs_kernel(volts[s], counts[s], kp_array, u)
        x[:] = x0[s]
        out_x[s, 0] = x
        for k in range(n):
            system.step_kernel(system.VALVE, x, u[k], dt_s, substeps, False, kp, x_next, f, g)
            x[:] = x_next
            out_x[s, k + 1] = x


@dataclass(frozen=True)
class Steps:
    """The step responses of one or more logs, laid out for :func:`simulate_kernel` (S steps of n intervals).

    ``t0_s`` (S,) start of each step's grid [s, log time] and ``source`` (S,) the log's index in the list;
    ``dt_s`` the grid step; ``volts`` (S, n, m, 3) [V] the voltage samples of each interval (padded; an
    interval without a sample holds the last earlier one), ``counts`` (S, n); ``pressure_pa`` (S, n + 1, 3)
    measured, at the grid times; ``x0`` (S, 9) the start at rest; the camera samples ``cam_k``, ``cam_tau``
    (S, c) (interval and fraction), ``cam_m`` (S, c, 3) [m], ``cam_w`` (S, c) 1 for a sample, 0 for padding;
    ``cam_m0`` (S, 3) [m] the marker at rest before the step (the mean of the samples before its onset; a
    step without one, a camera dropout, has no camera samples).
    """

    t0_s: np.ndarray
    source: np.ndarray
    dt_s: float
    volts: np.ndarray
    counts: np.ndarray
    pressure_pa: np.ndarray
    x0: np.ndarray
    cam_k: np.ndarray
    cam_tau: np.ndarray
    cam_m: np.ndarray
    cam_w: np.ndarray
    cam_m0: np.ndarray

    def __len__(self) -> int:
        return self.t0_s.size

    def times(self, s: int) -> np.ndarray:
        return self.t0_s[s] + self.dt_s * np.arange(self.volts.shape[1] + 1)

    def select(self, mask) -> Steps:
        """The steps picked by a boolean mask or index array."""
        return Steps(**{f.name: (getattr(self, f.name) if f.name == "dt_s" else getattr(self, f.name)[mask])
                        for f in dataclasses.fields(self)})


def step_onsets(time_s: np.ndarray, voltage_v: np.ndarray, command_limit_v: float) -> np.ndarray:
    """Times [s] of the commands that open a valve past STEP_COMMAND_FRACTION of its range after every
    command stayed below that for QUIET_S: the steps of an identification run."""
    large = np.any(np.abs(voltage_v) > STEP_COMMAND_FRACTION * command_limit_v, axis=1)
    onsets, last_large = [], -math.inf
    for t in time_s[large]:
        if t - last_large > QUIET_S:
            onsets.append(t)
        last_large = t
    return np.asarray(onsets, dtype=float)


def interval_voltages(time_s: np.ndarray, voltage_v: np.ndarray, edges_s: np.ndarray) -> list[np.ndarray]:
    """The command voltages (m, 3) [V] sampled in each interval [edges_s[k], edges_s[k+1]) (n + 1 edges);
    an interval without a sample gets the last earlier one (zero-order hold), the first sample if none."""
    first = np.searchsorted(time_s, edges_s[:-1], side="left")
    last = np.searchsorted(time_s, edges_s[1:], side="left")
    return [voltage_v[a:b] if b > a else voltage_v[max(a - 1, 0):max(a, 1)] for a, b in zip(first, last, strict=True)]


def voltages_of(meas: Measurements) -> tuple[np.ndarray, np.ndarray]:
    """The valve record's sample times (N,) [s] and command voltages (N, 3) [V]."""
    vs = meas.series["valve"]
    return vs.sample_time_s, np.asarray(vs.fields["voltage_v"], dtype=float).reshape(-1, 3)


def check_measurements(meas: Measurements) -> None:
    for kind in ("pressure", "valve", "camera"):
        if not meas.has(kind):
            raise MeasurementError(f"identifying the dynamics needs {kind} samples (the step responses, the valve "
                                   "commands that drove them and the camera marker); the log has none")
    if "voltage_v" not in meas.series["valve"].fields:
        raise MeasurementError("identifying the dynamics needs the valve command voltages (voltage_v); "
                               "the log's valve commands have none")


def steps_of(meas_list: Sequence[Measurements], params: Params, window_s: float = WINDOW_S,
             time_range_s: tuple[float, float] = (-math.inf, math.inf)) -> Steps:
    """The step responses of every log in ``meas_list`` whose step starts inside ``time_range_s`` (log time).
    Raises MeasurementError for a log without pressures, valve voltages or camera, or without any step."""
    if not window_s > 0.0:
        raise ValueError(f"window_s must be > 0, got {window_s}")
    dt = 1.0 / params.estimator.rate_hz
    n = int(round(window_s / dt))
    rows: dict[str, list] = {name: [] for name in ("t0", "src", "volts", "counts", "p", "x0", "cam", "m0")}
    for index, meas in enumerate(meas_list):
        check_measurements(meas)
        ps, cs = meas.series["pressure"], meas.series["camera"]
        v_t, volts = voltages_of(meas)
        p_t, p_v = ps.sample_time_s, values_of("pressure", ps)
        c_t, c_v = cs.sample_time_s, values_of("camera", cs)
        for onset in step_onsets(v_t, volts, params.valve.command_limit_v):
            t0 = onset - LEAD_S
            if not time_range_s[0] <= t0 < time_range_s[1] or t0 < p_t[0] or t0 + n * dt > p_t[-1]:
                continue
            edges = t0 + dt * np.arange(n + 1)
            rows["t0"].append(t0)
            rows["src"].append(index)
            rows["volts"].append(interval_voltages(v_t, volts, edges))
            rows["p"].append(np.column_stack([np.interp(edges, p_t, p_v[:, i]) for i in range(3)]))
            rest = (p_t >= t0 - 0.02) & (p_t <= t0)
            p0 = p_v[rest].mean(axis=0) if np.any(rest) else rows["p"][-1][0]
            rows["x0"].append(np.r_[p0, chamber.static_length(p0, params), np.zeros(3)])
            inside = (c_t >= edges[0]) & (c_t < edges[-1])
            before = inside & (c_t < onset)
            if np.any(before):
                rows["cam"].append(((c_t[inside] - t0) / dt, c_v[inside]))
                rows["m0"].append(c_v[before].mean(axis=0))
            else:  # the camera dropped out at rest: no marker at rest to measure the step response from
                rows["cam"].append((np.zeros(0), np.zeros((0, 3))))
                rows["m0"].append(np.zeros(3))
    if not rows["t0"]:
        raise MeasurementError("identifying the dynamics needs step responses (a valve opened past "
                               f"{STEP_COMMAND_FRACTION:.0%} of its range after {QUIET_S} s quiet); the log has none")
    m = max(len(v) for step in rows["volts"] for v in step)
    s_count = len(rows["t0"])
    volts_arr, counts = np.zeros((s_count, n, m, 3)), np.zeros((s_count, n), dtype=np.int64)
    for s, step in enumerate(rows["volts"]):
        for k, v in enumerate(step):
            volts_arr[s, k, :len(v)], counts[s, k] = v, len(v)
    c = max(max(len(x) for x, _ in rows["cam"]), 1)
    cam_k, cam_tau = np.zeros((s_count, c), dtype=np.int64), np.zeros((s_count, c))
    cam_m, cam_w = np.zeros((s_count, c, 3)), np.zeros((s_count, c))
    for s, (x, pos) in enumerate(rows["cam"]):
        k = np.minimum(np.floor(x).astype(np.int64), n - 1)
        cam_k[s, :k.size], cam_tau[s, :k.size], cam_m[s, :k.size], cam_w[s, :k.size] = k, x - k, pos, 1.0
    return Steps(np.asarray(rows["t0"]), np.asarray(rows["src"]), dt, volts_arr, counts, np.asarray(rows["p"]),
                 np.asarray(rows["x0"]), cam_k, cam_tau, cam_m, cam_w, np.asarray(rows["m0"]))


def simulate(steps: Steps, params: Params, record: np.ndarray | None = None) -> np.ndarray:
    """The model's step responses (S, n + 1, 9) [SI] (:func:`simulate_kernel`)."""
    out = np.empty((len(steps), steps.volts.shape[1] + 1, 9))
    simulate_kernel(steps.x0, steps.volts, steps.counts, steps.dt_s, system.SUBSTEPS,
                    record_of(params) if record is None else record, out)
    return out


def marker_at(x: np.ndarray, k: np.ndarray, tau: np.ndarray, params: Params) -> np.ndarray:
    """The marker (Eq. 45-46) [m] (..., 3) of the states x (S, n + 1, 9) interpolated linearly at interval k,
    fraction tau (S, c)."""
    rows = np.arange(x.shape[0])[:, None]
    l = (1.0 - tau)[..., None] * x[rows, k, 3:6] + tau[..., None] * x[rows, k + 1, 3:6]
    return pcc.marker_position(pcc.q_from_lengths(l, params.geometry), params.geometry)


def predicted_markers(steps: Steps, params: Params) -> tuple[np.ndarray, np.ndarray]:
    """The grid times (S, n + 1) [s, log time] and the marker (S, n + 1, 3) [m] (Eq. 45-46) of the step
    responses predicted with ``params``."""
    x = simulate(steps, params)
    times = steps.t0_s[:, None] + steps.dt_s * np.arange(x.shape[1])
    return times, pcc.marker_position(pcc.q_from_lengths(x[..., 3:6], params.geometry), params.geometry)


def marker_displacement_error(x: np.ndarray, steps: Steps, params: Params) -> np.ndarray:
    """(S, c, 3) [m], zero at padding: the predicted marker's displacement from its start at rest minus the
    camera's from the marker at rest before the step. The step response, not the static offset that the
    stiffness and geometry leave (and the twin's coupling, hysteresis and tip mass, which the model lacks):
    a constant offset in the cost would pull the dynamic parameters to make up for it."""
    return (predicted_displacement(x, steps, params) - (steps.cam_m - steps.cam_m0[:, None])) * steps.cam_w[..., None]


def predicted_displacement(x: np.ndarray, steps: Steps, params: Params) -> np.ndarray:
    """(S, c, 3) [m]: the predicted marker at the camera samples' times minus the marker at the start x0."""
    geom = params.geometry
    m0 = pcc.marker_position(pcc.q_from_lengths(steps.x0[:, 3:6], geom), geom)
    return marker_at(x, steps.cam_k, steps.cam_tau, params) - m0[:, None]


@dataclass(frozen=True)
class Residuals:
    """What :func:`cost` is made of: the pressure (S, n + 1, 3) [Pa] and marker (S, c, 3) [m] errors of the
    predicted step responses (zero at padding), and the cost."""

    pressure_pa: np.ndarray
    marker_m: np.ndarray
    cost: float


def residuals(steps: Steps, params: Params, record: np.ndarray | None = None) -> Residuals:
    """Errors of the step responses predicted with ``params`` and the cost (Eq. 51 with a pressure term):
    ``mean(|e_m| |e_m,xy|) / sigma_camera^2 + mean(|e_p|^2) / sigma_pressure^2`` (sensor noises of params),
    e_m the marker displacement error of :func:`marker_displacement_error`."""
    x = simulate(steps, params, record)
    e_p = x[..., 0:3] - steps.pressure_pa
    e_m = marker_displacement_error(x, steps, params)
    n_cam = max(float(steps.cam_w.sum()), 1.0)
    eq51 = float(np.sum(np.linalg.norm(e_m, axis=-1) * np.linalg.norm(e_m[..., :2], axis=-1))) / n_cam
    sen = params.sensors
    pressure = float(np.mean(np.sum(e_p * e_p, axis=-1)))
    c = eq51 / sen.camera.noise_m**2 + pressure / sen.pressure.noise_pa**2
    return Residuals(e_p, e_m, c if math.isfinite(c) else math.inf)


def cost(steps: Steps, params: Params) -> float:
    """The cost of :func:`residuals`."""
    return residuals(steps, params).cost


# --- the fit ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepFit:
    """One step response for a report plot: grid times (n + 1,) [s, log time], measured and predicted
    pressures (n + 1, 3) [Pa], camera times (c,) and the measured and predicted marker displacements from
    rest before the step (c, 3) [m] (:func:`marker_displacement_error`)."""

    source: int
    t_s: np.ndarray
    pressure_measured_pa: np.ndarray
    pressure_predicted_pa: np.ndarray
    camera_t_s: np.ndarray
    marker_measured_m: np.ndarray
    marker_predicted_m: np.ndarray


@dataclass(frozen=True)
class DynamicsFit:
    """What :func:`identify_dynamics` gives back: the identified records, the parameters with them, the
    cost before and after, the step-response fits, the evaluations made and the wall-clock time."""

    method: str
    identified: list[Identified]
    params: Params
    theta: np.ndarray  # (n_theta,) SI
    std: np.ndarray | None  # (n_theta,) SI
    initial_cost: float
    cost: float
    fits: list[StepFit]
    evaluations: int
    wall_s: float


def step_fits(steps: Steps, params: Params) -> list[StepFit]:
    """The measured and predicted step responses of ``steps`` with ``params``."""
    x = simulate(steps, params)
    marker = predicted_displacement(x, steps, params)
    out = []
    for s in range(len(steps)):
        valid = steps.cam_w[s] > 0
        t = steps.times(s)
        cam_t = steps.t0_s[s] + steps.dt_s * (steps.cam_k[s, valid] + steps.cam_tau[s, valid])
        out.append(StepFit(int(steps.source[s]), t, steps.pressure_pa[s], x[s, :, 0:3], cam_t,
                           steps.cam_m[s, valid] - steps.cam_m0[s], marker[s, valid]))
    return out


def _search_factors(params: Params) -> np.ndarray:
    """Per entry of theta: SEARCH_FACTOR, or MODAL_SEARCH_FACTOR for the modal masses and dampings."""
    modal = {key for key, _ in MODAL_PARAMETERS[:4]}
    return np.concatenate([np.full(n, MODAL_SEARCH_FACTOR if key in modal else SEARCH_FACTOR)
                           for key, n in parameters(params)])


def search_bounds(params: Params) -> tuple[np.ndarray, np.ndarray]:
    """Search bounds in z = ln(theta / theta0) (theta0 of ``params``): :func:`_search_factors` either way, c_f
    at most 1."""
    layout = parameters(params)
    hi = np.log(_search_factors(params))
    keys = [key for key, n in layout for _ in range(n)]
    c_f = keys.index("valve.flow_coefficient")
    hi[c_f] = min(hi[c_f], math.log(1.0 / theta_of(params)[c_f]))
    return -np.log(_search_factors(params)), hi


def _global_search(steps: Steps, params: Params, method: str, seed: int, max_evaluations: int,
                   progress: Callable[[float, float], None] | None) -> tuple[np.ndarray, int]:
    """z of the best point the global search evaluated (the start included) and the evaluations made."""
    theta0 = theta_of(params)
    n_z = theta0.size
    lo, hi = search_bounds(params)
    count = [0]
    best: list = [math.inf, np.zeros(n_z)]

    def objective(z) -> float:
        count[0] += 1
        z = np.clip(np.asarray(z, dtype=float), lo, hi)
        c = cost(steps, with_theta(params, theta0 * np.exp(z)))
        if c < best[0]:
            best[0], best[1] = c, z.copy()
        if progress is not None and count[0] % 50 == 0:
            progress(min(count[0] / max_evaluations, 1.0), best[0])
        return c

    objective(np.zeros(n_z))

    if method == "cma":
        import cma

        opts = {"bounds": [lo.tolist(), hi.tolist()], "seed": seed + 1, "maxfevals": max_evaluations,
                "verbose": -9, "tolfun": 1e-6,
                "CMA_stds": np.log(_search_factors(params)) / math.log(SEARCH_FACTOR)}  # steps ~ each one's range
        es = cma.CMAEvolutionStrategy(np.zeros(n_z), 0.3, opts)
        es.optimize(objective)
    else:
        from scipy.optimize import differential_evolution

        popsize = 10
        differential_evolution(objective, list(zip(lo, hi, strict=True)), seed=seed, popsize=popsize,
                               maxiter=max(max_evaluations // (popsize * n_z) - 1, 1), tol=1e-6, polish=False,
                               init="sobol", x0=np.zeros(n_z))
    if progress is not None:
        progress(1.0, best[0])
    return best[1], count[0]


def identify_dynamics(meas_list: Sequence[Measurements], params: Params, method: str = "cma", seed: int = 0,
                      progress: Callable[[float, float], None] | None = None, *, max_evaluations: int = 2000,
                      window_s: float = WINDOW_S, time_range_s: tuple[float, float] = (-math.inf, math.inf),
                      graph_steps: int | None = None) -> DynamicsFit:
    """The dynamic parameters (PARAMETERS) from the step responses of ``meas_list``, starting at ``params``.

    ``method``: ``"cma"`` or ``"de"`` (the global search on :func:`cost`, seeded by ``seed``, at most
    ``max_evaluations`` costs) or ``"graph"`` (the factor graph, dynamics_graph.py, on ``graph_steps``
    steps spread over the logs, all by default). ``progress(fraction, best_cost)`` is called as it goes.
    ``time_range_s``: only the steps starting inside it (log time), e.g. to hold a part out.
    Raises MeasurementError for a log that cannot give step responses, ValueError for a bad argument.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if max_evaluations < 1 or (graph_steps is not None and graph_steps < 1):
        raise ValueError(f"max_evaluations and graph_steps must be >= 1, got {max_evaluations}, {graph_steps}")
    if not meas_list:
        raise MeasurementError("identifying the dynamics needs at least one log")
    start = time.perf_counter()
    steps = steps_of(meas_list, params, window_s, time_range_s)
    theta0 = theta_of(params)
    initial = cost(steps, params)
    described = f"{len(steps)} step responses of {len(meas_list)} log(s), {window_s:g} s each"
    if method == "graph":
        from estimation.identify import dynamics_graph

        chosen = steps if graph_steps is None else steps.select(_spread(len(steps), graph_steps))
        solved = dynamics_graph.solve(meas_list, chosen, params, progress)
        theta, std, evaluations = solved.theta, solved.std, solved.iterations  # Gauss-Newton iterations
        source = (f"factor graph (batch smoother, parameters as a variable, marginal covariance) on {len(chosen)} of "
                  f"the {described}, camera fused")
    else:
        z, evaluations = _global_search(steps, params, method, int(seed), max_evaluations, progress)
        theta, std = theta0 * np.exp(z), None
        name = "CMA-ES (cma)" if method == "cma" else "differential evolution (scipy)"
        source = (f"global search, {name}, seed {seed}, {evaluations} evaluations, on Eq. 51 + pressure cost of "
                  f"the {described}")
    new = with_theta(params, theta)
    return DynamicsFit(method, identified_records(theta, std, source, params), new, theta, std, initial,
                       cost(steps, new),
                       step_fits(steps, new), int(evaluations), time.perf_counter() - start)


def _spread(n: int, k: int) -> np.ndarray:
    """k indices spread evenly over range(n) (all of them if k >= n)."""
    if k < 1:
        raise ValueError(f"graph_steps must be >= 1, got {k}")
    return np.unique(np.linspace(0, n - 1, min(k, n)).round().astype(int))
