"""Dynamics identification (estimation/identify/dynamics.py, dynamics_graph.py, estimation/factors/parametric.py):
the static valve map against models/valve.py's inverse, the parametric process factor against the
smoother's process factor and its Jacobian through ``linearize()``, the step detection and bad input, and
recovery on a twin whose truth is the model (``model_equals_truth``): the global search and the graph,
with the graph's covariance."""

import dataclasses
from pathlib import Path

import gtsam
import numpy as np
import pytest

from estimation.factors import custom as fac
from estimation.factors import keys, parametric
from estimation.factors.graph import MeasurementError, Measurements
from estimation.identify import dynamics, dynamics_graph
from models import params, pcc, system, valve
from models.twin import bench
from spa.report import dynamics_plot

PARAMS = params.default()
EXACT = bench.with_model_equals_truth(PARAMS)
# One step per chamber up and back down, 1.5 s holds: 6 step responses in 9.5 s.
SCENARIO = """name = "steps"
description = "one step per chamber"
duration_s = 9.5
drive = "pressure"
[pressure_pa]
steps = [[0.0, 1.2e5, 1.2e5, 1.2e5], [0.75, 2.1e5, 1.2e5, 1.2e5], [2.25, 1.2e5, 1.2e5, 1.2e5],
         [3.75, 1.2e5, 2.1e5, 1.2e5], [5.25, 1.2e5, 1.2e5, 1.2e5], [6.75, 1.2e5, 1.2e5, 2.1e5],
         [8.25, 1.2e5, 1.2e5, 1.2e5]]
"""
OFF = np.array([1.3, 1.3, 1.3, 0.7, 0.7, 0.7, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])  # mass, damping 30 % off


@pytest.fixture(scope="module")
def exact_meas(tmp_path_factory) -> Measurements:
    path = tmp_path_factory.mktemp("scenario") / "steps.toml"
    path.write_text(SCENARIO)
    run = bench.simulate(path, EXACT, seed=3)
    return Measurements.from_channels(run.channels, EXACT)


def test_valve_map_inverts_voltage_for_input():
    """Eq. 7-8 at rest then Eq. 5-6 give back the input whose voltage models/valve.py computed; inside the
    dead band the valve is shut."""
    u = np.array([1e-7, -4e-8, 3e-9, -1.2e-9, 1.4e-7])
    volts = valve.voltage_for_input(u, PARAMS.valve)
    out = np.empty((u.size, 3))
    grid = np.repeat(volts[:, None, None], 3, axis=2)  # (n, 1, 3): one sample per interval
    parametric.interval_inputs_kernel(grid, np.ones(u.size, dtype=np.int64), dynamics.record_of(PARAMS), out)
    np.testing.assert_allclose(out[:, 0], u, rtol=1e-6)
    dead_v = 0.9 * (PARAMS.valve.slider_edge_m / 2 - PARAMS.valve.orifice_radius_m) * 10.0 / (
        PARAMS.valve.slider_edge_m / 2 + PARAMS.valve.orifice_radius_m)
    parametric.interval_inputs_kernel(np.full((1, 1, 3), dead_v), np.ones(1, dtype=np.int64),
                                      dynamics.record_of(PARAMS), out[:1])
    assert np.all(out[0] == 0.0)


def _values(z):
    q = np.array([0.146, 0.05, -0.03])
    l = pcc.lengths_from_q(q, PARAMS.geometry)
    x0 = np.concatenate([[1.9e5, 1.6e5, 2.2e5], l, [0.004, -0.006, 0.002]])
    x1 = system.step(x0, np.array([2e-8, -1e-8, 0.5e-8]), 0.005, PARAMS) + 1e-4 * np.r_[1e3, 1e3, 1e3, np.ones(6)]
    v = gtsam.Values()
    v.insert(keys.S(0), keys.from_si(x0, [0.1, -0.2, 0.05], [1e-3, -2e-3, 5e-4]))
    v.insert(keys.S(1), keys.from_si(x1, [0.12, -0.1, 0.0], [1e-3, -2e-3, 5e-4]))
    v.insert(parametric.THETA, np.asarray(z, dtype=float))
    return v


VOLTS = np.array([[6.0, -3.0, 1.5], [6.4, -3.3, 1.2], [5.8, -2.7, 1.7], [6.1, -3.1, 1.4], [6.2, -2.9, 1.6]])


def _factor(scale=1.0):
    records = parametric.ParameterRecords(
        lambda z: dynamics.record_of(dynamics.with_theta(PARAMS, dynamics.theta_of(PARAMS) * np.exp(z))),
        dynamics.N_THETA)
    return parametric.parametric_process_factor(fac.Context.create(PARAMS), records, 0, VOLTS, scale)


def _oracle_error(values):
    """The smoother's own process factor with the parameters of THETA and the mean of models/valve.py's
    static map (input_from_spool at the spool's rest position) over the voltages."""
    theta = dynamics.theta_of(PARAMS) * np.exp(values.atVector(parametric.THETA))
    p = dynamics.with_theta(PARAMS, theta)
    va = p.valve
    x_s = VOLTS * (va.slider_edge_m / 2 + va.orifice_radius_m) / va.command_limit_v  # Eq. 8 at rest
    u = valve.input_from_spool(x_s, va).mean(axis=0)
    return fac.process_factor(fac.Context.create(p), 0, u).unwhitenedError(values)


def test_parametric_factor_is_the_process_factor_with_theta():
    z = np.linspace(-0.2, 0.25, dynamics.N_THETA)
    values = _values(z)
    np.testing.assert_allclose(_factor().unwhitenedError(values), _oracle_error(values), rtol=1e-10, atol=1e-9)


def test_parametric_factor_jacobian_through_linearize():
    """Shapes first (an unfilled H segfaults), then every block of linearize() against central differences
    of the oracle's whitened error (THETA's block too: an independent path through the parameters)."""
    z = np.linspace(-0.2, 0.25, dynamics.N_THETA)
    values = _values(z)
    factor = _factor()
    ks = list(factor.keys())
    h = gtsam.JacobianVector([np.empty((0, 0))] * len(ks))
    factor.unwhitenedError(values, h)
    for i, key in enumerate(ks):
        assert h[i].shape == (factor.dim(), values.atVector(key).size)
    a, b = factor.linearize(values).jacobian()
    sigmas = np.array(fac.Noise.create(PARAMS, 0.005).process_step)
    np.testing.assert_allclose(-b, factor.unwhitenedError(values) / sigmas, rtol=1e-9)
    cols = []
    for key in ks:
        dim = values.atVector(key).size
        for j in range(dim):
            step = 1e-5 * max(1.0, abs(values.atVector(key)[j]))
            dp, dm = gtsam.VectorValues(), gtsam.VectorValues()
            for other in ks:
                vec = np.zeros(values.atVector(other).size)
                if other == key:
                    vec[j] = step
                dp.insert(other, vec)
                dm.insert(other, -vec)
            cols.append((_oracle_error(values.retract(dp)) - _oracle_error(values.retract(dm))) / (2 * step) / sigmas)
    numeric = np.column_stack(cols)
    np.testing.assert_allclose(a, numeric, rtol=1e-4, atol=1e-6 * np.abs(numeric).max())


def test_steps_are_found_and_bad_input_is_refused(exact_meas):
    steps = dynamics.steps_of([exact_meas], EXACT)
    assert len(steps) == 6
    np.testing.assert_allclose(steps.t0_s + dynamics.LEAD_S, [0.75, 2.25, 3.75, 5.25, 6.75, 8.25], atol=0.02)
    assert np.all(steps.cam_w.sum(axis=1) > 50)
    cam = exact_meas.series["camera"]
    dropout = (cam.sample_time_s > 0.5) & (cam.sample_time_s < 0.8)  # the camera blind at rest before step 1
    blind = Measurements(exact_meas.series | {"camera": cam.select(~dropout)})
    blind_steps = dynamics.steps_of([blind], EXACT)
    assert blind_steps.cam_w[0].sum() == 0 and np.all(blind_steps.cam_w[1:].sum(axis=1) > 50)
    no_camera = Measurements({k: v for k, v in exact_meas.series.items() if k != "camera"})
    with pytest.raises(MeasurementError, match="camera"):
        dynamics.identify_dynamics([no_camera], EXACT)
    first = exact_meas.series["pressure"].sample_time_s[0]
    quiet = Measurements({k: v.select(v.sample_time_s < first + 0.6) for k, v in exact_meas.series.items()})
    with pytest.raises(MeasurementError, match="step responses"):
        dynamics.identify_dynamics([quiet], EXACT)
    with pytest.raises(ValueError, match="method"):
        dynamics.identify_dynamics([exact_meas], EXACT, method="pso")
    with pytest.raises(ValueError, match="seed"):
        dynamics.identify_dynamics([exact_meas], EXACT, seed=-1)
    for bad in ({"max_evaluations": 0}, {"graph_steps": 0}):  # before the step responses are simulated
        with pytest.raises(ValueError, match="must be >= 1"):
            dynamics.identify_dynamics([quiet], EXACT, **bad)


def test_cost_is_least_at_the_truth(exact_meas):
    steps = dynamics.steps_of([exact_meas], EXACT)
    at_truth = dynamics.cost(steps, EXACT)
    theta = dynamics.theta_of(EXACT)
    for off in (OFF, 1.0 / OFF):
        assert dynamics.cost(steps, dynamics.with_theta(EXACT, theta * off)) > 1.5 * at_truth


def _records_are_the_parameters(records, params_with_them) -> None:
    """Each record's value is the value at its TOML key of the parameters the fit returns (with_theta: the
    other mapping of theta), so the records' order and with_theta's agree."""
    table = params_with_them.to_dict()
    for record in records:
        section, name = record.key.split(".")
        got = table[section][name]
        assert record.value == pytest.approx(list(got) if isinstance(got, (list, tuple)) else got), record.key


def test_identified_records_follow_with_theta():
    theta = dynamics.theta_of(PARAMS) * np.exp(np.linspace(-0.3, 0.3, dynamics.N_THETA))
    _records_are_the_parameters(dynamics.identified_records(theta, None, "test", PARAMS),
                                dynamics.with_theta(PARAMS, theta))


@pytest.mark.slow
def test_global_search_recovers_the_step_responses(exact_meas, tmp_path: Path):
    """Model = truth, mass and damping 30 % off: CMA-ES brings the cost down to the truth's (the same step
    responses: within 1500 evaluations mass trades with the valve and heat parameters on one step per
    chamber; 4000 bring them within 2 %, measured), the marker's step response within the camera noise."""
    start = dynamics.with_theta(EXACT, dynamics.theta_of(EXACT) * OFF)
    steps = dynamics.steps_of([exact_meas], EXACT)
    truth_cost = dynamics.cost(steps, EXACT)
    fit = dynamics.identify_dynamics([exact_meas], start, "cma", seed=1, max_evaluations=1500)
    assert fit.cost < 1.05 * truth_cost < 0.5 * fit.initial_cost
    e_m = dynamics.residuals(steps, fit.params).marker_m
    rms_m = np.sqrt(np.sum(e_m**2) / steps.cam_w.sum())
    assert rms_m < 2.0 * PARAMS.sensors.camera.noise_m * np.sqrt(3)
    assert [r.key for r in fit.identified] == [k for k, _ in dynamics.PARAMETERS]
    _records_are_the_parameters(fit.identified, fit.params)
    assert fit.identified[0].std is None and "CMA-ES" in fit.identified[0].source
    png = dynamics_plot.plot_step_fits(fit, tmp_path / "steps.png")
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize("method", ["cma", "de"])
def test_global_search_is_seeded(exact_meas, method):
    start = dynamics.with_theta(EXACT, dynamics.theta_of(EXACT) * OFF)
    fits = [dynamics.identify_dynamics([exact_meas], start, method, seed=2, max_evaluations=150) for _ in range(2)]
    np.testing.assert_array_equal(fits[0].theta, fits[1].theta)
    assert fits[0].cost <= fits[0].initial_cost  # the best point evaluated, the start included


@pytest.mark.slow
def test_graph_recovers_the_model_with_an_honest_covariance(exact_meas):
    """Model = truth, mass and damping 30 % off, the up-step of each chamber, the estimator's process noise:
    the graph brings them within 3 standard deviations of the truth, with standard deviations under 15 %
    (the prior's: 100 %); the covariance is symmetric positive definite and no parameter is more uncertain
    than its prior."""
    start = dynamics.with_theta(EXACT, dynamics.theta_of(EXACT) * OFF)
    steps = dynamics.steps_of([exact_meas], start).select([0, 2, 4])
    fit = dynamics_graph.solve([exact_meas], steps, start, model_sigma_scale=1.0)
    truth = dynamics.theta_of(EXACT)
    z_error = np.log(fit.theta / truth)
    z_std = np.sqrt(np.diag(fit.z_covariance))
    assert np.all(np.abs(z_error[:6]) < 3.0 * z_std[:6]), (z_error[:6], z_std[:6])
    assert np.all(z_std[:6] < 0.15)
    np.testing.assert_allclose(fit.z_covariance, fit.z_covariance.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(fit.z_covariance) > 0.0)
    assert np.all(z_std <= dynamics_graph.PRIOR_SIGMA_Z * (1 + 1e-9))
    # the SI std against the truth (it was asserted equal to theta * z_std, the formula solve() computes it by)
    assert np.all(np.abs(fit.theta[:6] - truth[:6]) < 3.0 * fit.std[:6]), (fit.theta[:6] - truth[:6], fit.std[:6])
    assert np.all(fit.std[:6] < 0.15 * truth[:6])


MODAL = EXACT.replace(chamber=dataclasses.replace(EXACT.chamber, dynamics="modal", axial_mass_kg=0.05,
                                                  bending_mass_kg=0.3, axial_damping_ns_m=2.0,
                                                  bending_damping_ns_m=9.0))


def test_modal_parameters_round_trip_and_search_wider():
    theta = dynamics.theta_of(MODAL)
    assert [k for k, _ in dynamics.parameters(MODAL)][:4] == [
        "chamber.axial_mass_kg", "chamber.bending_mass_kg", "chamber.axial_damping_ns_m",
        "chamber.bending_damping_ns_m"]
    assert theta.size == dynamics.n_theta(MODAL) == 10 and theta[:4].tolist() == [0.05, 0.3, 2.0, 9.0]
    back = dynamics.with_theta(MODAL, theta * 1.5)
    assert back.chamber.bending_damping_ns_m == pytest.approx(13.5) and back.valve.flow_coefficient == pytest.approx(
        1.5 * MODAL.valve.flow_coefficient)
    lo, hi = dynamics.search_bounds(MODAL)
    assert hi[0] == pytest.approx(np.log(dynamics.MODAL_SEARCH_FACTOR)) and hi[5] == pytest.approx(np.log(3.0))
    assert hi[4] == pytest.approx(min(np.log(3.0), -np.log(MODAL.valve.flow_coefficient)))  # c_f at most 1
    records = dynamics.identified_records(theta, None, "test", MODAL)
    assert [r.key for r in records] == [k for k, _ in dynamics.MODAL_PARAMETERS]


def test_modal_cost_is_least_at_the_modal_truth(exact_meas):
    """The twin's truth is lumped (0.25 kg, 8 N s/m per chamber): the modal model with equal modes is it,
    and moving either mode's mass or damping away costs."""
    equal = MODAL.replace(chamber=dataclasses.replace(MODAL.chamber, axial_mass_kg=0.25, bending_mass_kg=0.25,
                                                      axial_damping_ns_m=8.0, bending_damping_ns_m=8.0))
    steps = dynamics.steps_of([exact_meas], equal)
    at_truth = dynamics.cost(steps, equal)
    assert at_truth == pytest.approx(dynamics.cost(steps, EXACT), rel=1e-9)
    theta = dynamics.theta_of(equal)
    for j in (1, 3):  # the bending mass and damping: the step responses' bend (Eq. 51 weights the xy error)
        for factor in (0.6, 1.6):
            off = theta.copy()
            off[j] *= factor
            assert dynamics.cost(steps, dynamics.with_theta(equal, off)) > 1.2 * at_truth
