import dataclasses
import math

import numpy as np
import pytest

from models import chamber, orientation, params, pcc, system, tube, valve
from models.params import ParamError
from models.twin import bench, scenarios
from models.twin.bench import HYST, LD, STATE_SIZE, TEMP, VS, XS, L, P
from models.twin.scenarios import ScenarioError

NOMINAL = params.default()
RNG = np.random.default_rng(11)
ALL_OFF = dict(spool_dynamics=False, tube_delay=False, coupling_n_m=0.0, hysteresis_fraction=0.0,
               end_effector_mass_kg=0.0, heat_exchange_time_s=0.0, stiffness_spread=0.0, geometry_spread_m=0.0,
               imu_mounting_spread_deg=0.0)
EXTRAS = dict(spool_dynamics=True, tube_delay=True, coupling_n_m=60.0, hysteresis_fraction=0.04,
              end_effector_mass_kg=0.02, heat_exchange_time_s=0.4, stiffness_spread=0.03,
              geometry_spread_m=2e-4)


def twin(p=NOMINAL, **changes):
    return p.replace(twin=dataclasses.replace(p.twin, **changes))


def sensor(p, kind, **changes):
    s = p.sensors
    return p.replace(sensors=dataclasses.replace(s, **{kind: dataclasses.replace(getattr(s, kind), **changes)}))


# The sensors quiet, the orientation the true one (fusion "none": the estimators' sensor model, no noise).
QUIET = sensor(sensor(sensor(NOMINAL, "pressure", noise_pa=0.0), "camera", noise_m=0.0, dropout_rate_hz=0.0),
               "imu", orientation_noise_deg=0.0, gyro_noise_density_deg_s_sqrt_hz=0.0, fusion="none")

PULSE = scenarios.from_toml("""
name = "pulse"
duration_s = 0.6
drive = "valve"
initial_pressure_pa = [1.5e5, 1.6e5, 1.7e5]
[input_m2]
steps = [[0.0, 0.0, 0.0, 0.0], [0.1, 1.2e-7, -0.8e-7, 0.4e-7], [0.14, 0.0, 0.0, 0.0], [0.3, -0.5e-7, 1e-7, 0.0]]
""", "pulse")


def pressure_scenario(steps, duration_s, faults=""):
    rows = ", ".join(f"[{t}, {a}, {b}, {c}]" for t, a, b, c in steps)
    return scenarios.from_toml(f'name = "steps"\nduration_s = {duration_s}\ndrive = "pressure"\n'
                               f'[pressure_pa]\nsteps = [{rows}]\n{faults}', "steps")


def random_state(p=NOMINAL):
    x = np.zeros(STATE_SIZE)
    x[P:P + 3] = RNG.uniform(0.9e5, 4.3e5, 3)  # also above the supply and below the atmosphere
    x[L:L + 3] = RNG.uniform(0.136, 0.16, 3)  # also outside the stiffness table
    x[LD:LD + 3] = RNG.normal(0.0, 0.05, 3)
    x[TEMP:TEMP + 3] = p.gas.temperature_k
    return x


# --- the truth right-hand side ----------------------------------------------------------------------


def test_model_equals_truth_derivative_is_system_f():
    p = bench.with_model_equals_truth(NOMINAL)
    umax = p.valve.max_input_m2
    for k in range(300):
        x = random_state(p)
        u = RNG.uniform(-umax, umax, 3)
        if k % 4 == 0:
            u[k % 3] = 0.0
        if k % 5 == 0:  # laminar blend: close to the reservoir pressure
            x[P] = p.gas.supply_pa * (1.0 - RNG.uniform(0.0, 2e-3))
            u[0] = abs(u[0])
        d = bench.truth_derivative(x, u, p)
        np.testing.assert_allclose(d[:9], system.f(x[:9], u, p), rtol=1e-9, atol=0.0)
        np.testing.assert_array_equal(d[9:], 0.0)


def test_spool_dynamics_follow_eq_7_8_and_open_the_orifice():
    p = twin(bench.with_model_equals_truth(NOMINAL), model_equals_truth=False, **{**ALL_OFF, "spool_dynamics": True})
    x = random_state()
    x[XS:XS + 3], x[VS:VS + 3] = [3e-4, -1e-4, 1e-5], [0.05, -0.01, 0.0]
    volts = np.array([4.0, -12.0, 0.5])
    d = bench.truth_derivative(x, volts, p)
    np.testing.assert_allclose(d[XS:XS + 3], x[VS:VS + 3])
    np.testing.assert_allclose(d[VS:VS + 3], valve.spool_acceleration(x[XS:XS + 3], x[VS:VS + 3], volts, p.valve),
                               rtol=1e-12)
    u = valve.input_from_spool(x[XS:XS + 3], p.valve)
    np.testing.assert_allclose(d[:9], system.f(x[:9], u, p), rtol=1e-9)
    assert u[2] == 0.0  # inside the dead band of the overlap


def test_tube_attenuates_the_delayed_flow():
    p = twin(NOMINAL, **{**ALL_OFF, "tube_delay": True})
    x = random_state()
    arrived = np.array([1e-4, -5e-5, 0.0])
    d = bench.truth_derivative(x, np.zeros(3), p, mdot_arrived=arrived)
    flow = tube.attenuated_flow_with_jacobian(arrived, x[P:P + 3], p.gas, p.tube)[0]
    assert 0.9 < flow[0] / arrived[0] < 1.0
    expected = chamber.pressure_rate(x[P:P + 3], x[L:L + 3], x[LD:LD + 3], flow, p)
    np.testing.assert_allclose(d[P:P + 3], expected, rtol=1e-12)


def test_heat_exchange_conserves_mass_and_is_adiabatic_without_exchange():
    gas = NOMINAL.gas
    area = NOMINAL.chamber.area_m2
    for tau in (0.4, 1e12):
        p = twin(NOMINAL, **{**ALL_OFF, "heat_exchange_time_s": tau})
        x = random_state()
        x[TEMP:TEMP + 3] = [300.0, 280.0, 293.15]
        u = np.array([1e-7, -1e-7, 0.0])
        d = bench.truth_derivative(x, u, p)
        pr, l, v, temp = x[P:P + 3], x[L:L + 3], x[LD:LD + 3], x[TEMP:TEMP + 3]
        mass_rate = (d[P:P + 3] * area * l + pr * area * v - pr * area * l * d[TEMP:TEMP + 3] / temp) / (
            gas.gas_constant_j_kg_k * temp)
        # Eq. 1: the inflow at the supply temperature, the outflow at the chamber's: 1/sqrt(T) scales it.
        flows = valve.mass_flow(u, pr, gas)
        flows *= np.where(flows < 0.0, np.sqrt(gas.temperature_k / temp), 1.0)
        np.testing.assert_allclose(mass_rate, flows, rtol=1e-10, atol=1e-16)
    # No flow, no exchange: adiabatic, p V^k and T V^(k-1) constant.
    k = gas.heat_capacity_ratio
    np.testing.assert_allclose(d[P + 2] / pr[2], -k * v[2] / l[2], rtol=1e-9)
    np.testing.assert_allclose(d[TEMP + 2] / temp[2], -(k - 1.0) * v[2] / l[2], rtol=1e-9)
    # At rest with closed valves the gas relaxes to the wall temperature in tau.
    p = twin(NOMINAL, **{**ALL_OFF, "heat_exchange_time_s": 0.4})
    x[LD:LD + 3] = 0.0
    d = bench.truth_derivative(x, np.zeros(3), p)
    np.testing.assert_allclose(d[TEMP:TEMP + 3], (gas.temperature_k - x[TEMP:TEMP + 3]) / 0.4, rtol=1e-12)


def test_hysteresis_coupling_and_tip_weight_forces():
    base = twin(NOMINAL, **ALL_OFF)
    x = random_state()
    x[HYST:HYST + 3] = [0.1, -0.2, 0.05]
    d0 = bench.truth_derivative(x, np.zeros(3), base)
    mass = np.asarray(NOMINAL.chamber.mass_kg)
    l, v = x[L:L + 3], x[LD:LD + 3]

    d = bench.truth_derivative(x, np.zeros(3), twin(base, hysteresis_fraction=0.04, hysteresis_time_s=0.3))
    _, ds = chamber.stiffness_with_derivative(chamber.strain(l, NOMINAL.geometry.l0_m), NOMINAL.chamber)
    stiffness_slope = 2.0 * NOMINAL.chamber.area_m2 * ds / NOMINAL.geometry.l0_m
    np.testing.assert_allclose(d[HYST:HYST + 3], 0.04 * stiffness_slope * v - x[HYST:HYST + 3] / 0.3, rtol=1e-12)
    np.testing.assert_allclose((d - d0)[LD:LD + 3], -x[HYST:HYST + 3] / mass, rtol=1e-9)

    d = bench.truth_derivative(x, np.zeros(3), twin(base, coupling_n_m=60.0))
    np.testing.assert_allclose((d - d0)[LD:LD + 3], 60.0 * (l.sum() - 3.0 * l) / mass, rtol=1e-8)

    weight = 0.02 * params.STANDARD_GRAVITY_M_S2
    for theta in (0.0, 0.05, 0.0999, 0.1001, 0.5):  # both sides of the series switch
        q = np.array([0.145, theta * math.cos(1.0), theta * math.sin(1.0)])
        x[L:L + 3] = pcc.lengths_from_q(q, NOMINAL.geometry)
        d0 = bench.truth_derivative(x, np.zeros(3), base)
        d = bench.truth_derivative(x, np.zeros(3), twin(base, end_effector_mass_kg=0.02))

        def height(lengths):
            return pcc.end_effector_position(pcc.q_from_lengths(lengths, NOMINAL.geometry), NOMINAL.geometry)[2]

        h = 1e-7
        grad = np.array([(height(x[L:L + 3] + h * e) - height(x[L:L + 3] - h * e)) / (2 * h) for e in np.eye(3)])
        np.testing.assert_allclose((d - d0)[LD:LD + 3] * mass, -weight * grad, rtol=1e-6, atol=1e-9)


# --- parameters ---------------------------------------------------------------------------------------


def test_truth_params_deviate_within_the_spreads():
    for seed in range(5):
        truth = bench.truth_params(NOMINAL, seed)
        nonzero = np.asarray(NOMINAL.chamber.stiffness_strain) != 0.0
        truth_k, nominal_k = np.asarray(truth.chamber.stiffness_pa), np.asarray(NOMINAL.chamber.stiffness_pa)
        ratio = truth_k[:, nonzero] / nominal_k[:, nonzero]
        assert np.allclose(ratio, ratio[:, :1]) and np.all(np.abs(ratio - 1.0) <= NOMINAL.twin.stiffness_spread)
        assert not np.allclose(ratio, 1.0)
        g, n = truth.geometry, NOMINAL.geometry
        deltas = [g.l0_m - n.l0_m, g.end_effector_offset_m - n.end_effector_offset_m,
                  g.marker_offset_m - n.marker_offset_m, *np.subtract(g.chamber_distance_m, n.chamber_distance_m)]
        assert 0 < max(map(abs, deltas)) <= NOMINAL.twin.geometry_spread_m
        mount = np.subtract(g.imu_mounting_rpy_deg, n.imu_mounting_rpy_deg)
        assert 0 < np.abs(mount).max() <= NOMINAL.twin.imu_mounting_spread_deg
    assert bench.truth_params(NOMINAL, 1) == bench.truth_params(NOMINAL, 1) != bench.truth_params(NOMINAL, 2)
    exact = bench.with_model_equals_truth(NOMINAL)
    assert bench.truth_params(exact, 3) == exact
    assert bench.effective_twin(exact).coupling_n_m == 0.0 and not bench.effective_twin(exact).spool_dynamics
    with pytest.raises(ParamError, match="seed"):
        bench.truth_params(NOMINAL, -1)


# --- runs -------------------------------------------------------------------------------------------


def truth_lengths(run):
    return run.channels["/truth/state"].fields["length_m"]


def test_each_extra_changes_the_truth_and_nothing_when_off():
    off = twin(NOMINAL, **ALL_OFF)
    reference = truth_lengths(bench.simulate(PULSE, off, seed=5))
    exact = truth_lengths(bench.simulate(PULSE, bench.with_model_equals_truth(NOMINAL), seed=5))
    np.testing.assert_array_equal(reference, exact)
    for name, value in EXTRAS.items():
        changed = truth_lengths(bench.simulate(PULSE, twin(off, **{name: value}), seed=5))
        assert np.max(np.abs(changed - reference)) > 1e-6, name


def test_determinism_and_seed_dependence():
    a = bench.simulate("validation-sine", NOMINAL, seed=3, duration_s=1.0)
    b = bench.simulate("validation-sine", NOMINAL, seed=3, duration_s=1.0)
    c = bench.simulate("validation-sine", NOMINAL, seed=4, duration_s=1.0)
    assert a.channels.keys() == {"/bench/pressure", "/bench/valve_command", "/imu/orientation", "/imu/gyro",
                                 "/imu/accel", "/camera/marker", "/truth/state"}
    for topic, sa in a.channels.items():
        sb, sc = b.channels[topic], c.channels[topic]
        np.testing.assert_array_equal(sa.sample_time_s, sb.sample_time_s)
        np.testing.assert_array_equal(sa.arrival_time_s, sb.arrival_time_s)
        for name, values in sa.fields.items():
            np.testing.assert_array_equal(values, sb.fields[name])
        differs = [len(sc) != len(sa) or not np.array_equal(v, sc.fields[k]) for k, v in sa.fields.items()]
        assert any(differs), topic
    assert a.truth_params == b.truth_params != c.truth_params
    assert a.scenario_toml == scenarios.load("validation-sine").to_toml()
    assert a.seed == 3 and a.duration_s == 1.0 and a.realtime_factor > 0 and a.nominal_params is NOMINAL


def test_channel_rates_counts_and_fields():
    p = sensor(NOMINAL, "camera", dropout_rate_hz=0.0)
    run = bench.simulate("validation-sine", p, seed=1, duration_s=2.0)
    rates = {"/bench/pressure": 1000.0, "/bench/valve_command": 1000.0, "/imu/orientation": 40.0,
             "/imu/gyro": 200.0, "/imu/accel": 200.0, "/camera/marker": 100.0, "/truth/state": 200.0}
    for topic, rate in rates.items():
        t = run.channels[topic].sample_time_s
        np.testing.assert_allclose(np.diff(t), 1.0 / rate, rtol=1e-9)
        assert 0.0 <= t[0] < 1.0 / rate and t[-1] <= 2.0 + 1e-12 < t[-1] + 1.0 / rate, topic
    assert len(run.channels["/bench/pressure"]) == 2001 and len(run.channels["/truth/state"]) == 401
    ch = run.channels
    assert ch["/bench/pressure"].fields["chamber_pa"].shape == (2001, 3)
    assert set(ch["/bench/pressure"].fields) == {"chamber_pa", "supply_pa", "atmosphere_pa"}
    assert set(ch["/bench/valve_command"].fields) == {"input_m2", "voltage_v"}
    assert set(ch["/imu/orientation"].fields) == {f"orientation.{a}" for a in "xyzw"}
    assert set(ch["/imu/gyro"].fields) == {f"angular_velocity_rad_s.{a}" for a in "xyz"}
    assert set(ch["/imu/accel"].fields) == {f"linear_acceleration_m_s2.{a}" for a in "xyz"}
    assert set(ch["/camera/marker"].fields) == {f"position_m.{a}" for a in "xyz"}
    assert set(ch["/truth/state"].fields) == {
        "pressure_pa", "length_m", "length_rate_m_s", "arc_length_m", "phi_rad", "theta_rad", "gyro_bias_rad_s",
        *(f"{k}.{a}" for k in ("tip_position_m", "marker_position_m") for a in "xyz")}
    # The bench's pressure samples are the truth plus noise; the commands respect the valve.
    truth_p = ch["/truth/state"].fields["pressure_pa"]
    noise = ch["/bench/pressure"].fields["chamber_pa"][::5] - truth_p
    assert abs(noise.std() - p.sensors.pressure.noise_pa) < 0.1 * p.sensors.pressure.noise_pa
    cmd = ch["/bench/valve_command"].fields
    assert np.all(np.abs(cmd["input_m2"]) <= p.valve.max_input_m2)
    np.testing.assert_allclose(cmd["voltage_v"], valve.voltage_for_input(cmd["input_m2"], p.valve), atol=1e-12)
    bias = ch["/truth/state"].fields["gyro_bias_rad_s"]
    assert np.all(np.abs(bias[0]) <= math.radians(p.sensors.imu.gyro_bias_deg_s)) and np.any(bias != 0.0)


def test_latencies_match_the_parameters():
    run = bench.simulate("validation-sine", NOMINAL, seed=2, duration_s=4.0)
    imu, cam = NOMINAL.sensors.imu, NOMINAL.sensors.camera
    for topic in ("/imu/orientation", "/imu/gyro"):
        s = run.channels[topic]
        delay = s.arrival_time_s - s.sample_time_s
        assert np.all(np.diff(s.arrival_time_s) >= 0.0)
        assert delay.min() >= imu.latency_s - imu.latency_jitter_s - 1e-12
        assert delay.max() <= imu.latency_s + imu.latency_jitter_s + 1e-12
        assert abs(delay.mean() - imu.latency_s) < 0.4 * imu.latency_jitter_s
    gyro_delay = run.channels["/imu/gyro"].arrival_time_s - run.channels["/imu/gyro"].sample_time_s
    assert gyro_delay.std() > 0.4 * imu.latency_jitter_s
    for topic, latency in (("/bench/pressure", NOMINAL.sensors.pressure.latency_s), ("/camera/marker", cam.latency_s),
                           ("/bench/valve_command", 0.0), ("/truth/state", 0.0)):
        s = run.channels[topic]
        np.testing.assert_allclose(s.arrival_time_s - s.sample_time_s, latency, atol=1e-12)


def test_faults_remove_exactly_their_windows():
    steps = [(0.0, 1.5e5, 1.5e5, 1.5e5), (0.5, 2.0e5, 1.5e5, 1.8e5)]
    faults = ('[[faults]]\nsensor = "imu"\nkind = "dropout"\nstart_s = 0.3\nduration_s = 0.4\n'
              '[[faults]]\nsensor = "gyro"\nkind = "dropout"\nstart_s = 1.2\nduration_s = 0.1\n'
              '[[faults]]\nsensor = "camera"\nkind = "stop"\nstart_s = 1.5\n'
              '[[faults]]\nsensor = "pressure"\nkind = "dropout"\nstart_s = 0.9\nduration_s = 0.05\n')
    clean = bench.simulate(pressure_scenario(steps, 2.0), NOMINAL, seed=0)
    faulty = bench.simulate(pressure_scenario(steps, 2.0, faults), NOMINAL, seed=0)
    windows = {"/imu/orientation": [(0.3, 0.3 + 0.4)], "/imu/gyro": [(0.3, 0.3 + 0.4), (1.2, 1.2 + 0.1)],
               "/camera/marker": [(1.5, math.inf)], "/bench/pressure": [(0.9, 0.9 + 0.05)],
               "/bench/valve_command": [], "/truth/state": []}
    for topic, spans in windows.items():
        t = clean.channels[topic].sample_time_s
        keep = np.ones(t.size, bool)
        for a, b in spans:
            keep &= ~((t >= a) & (t < b))
        assert (~keep).any() or not spans, topic
        expected = clean.channels[topic].select(keep)
        got = faulty.channels[topic]
        np.testing.assert_array_equal(got.sample_time_s, expected.sample_time_s)
        for name, values in expected.fields.items():
            np.testing.assert_array_equal(got.fields[name], values)


def test_the_bench_starts_at_rest_without_a_transient():
    run = bench.simulate(pressure_scenario([(0.0, 1.9e5, 2.1e5, 1.7e5)], 1.0), QUIET, seed=0)
    lengths = truth_lengths(run)
    np.testing.assert_allclose(lengths, lengths[:1].repeat(len(lengths), 0), atol=1e-10)
    np.testing.assert_array_equal(run.channels["/bench/valve_command"].fields["input_m2"], 0.0)


def test_static_length_is_reached_when_model_equals_truth():
    p = bench.with_model_equals_truth(NOMINAL)
    run = bench.simulate(pressure_scenario([(0.0, 1.5e5, 1.5e5, 1.5e5), (0.2, 2.2e5, 1.8e5, 2.45e5)], 3.0), p, seed=0)
    tr = run.channels["/truth/state"]
    last = tr.sample_time_s > 2.5
    pressure = tr.fields["pressure_pa"][last].mean(axis=0)
    np.testing.assert_allclose(pressure, [2.2e5, 1.8e5, 2.45e5], atol=300.0)
    np.testing.assert_allclose(tr.fields["length_m"][last].mean(axis=0), chamber.static_length(pressure, p), atol=1e-4)


def test_the_pressure_regulator_settles_identification_steps():
    run = bench.simulate("identification", NOMINAL, seed=0, duration_s=36.0)
    tr = run.channels["/truth/state"]
    t, p, l = tr.sample_time_s, tr.fields["pressure_pa"][:, 0], tr.fields["length_m"][:, 0]
    ref = run.scenario.reference("pressure_pa", t)[:, 0]
    for start in (6.0, 12.0, 18.0, 24.0, 30.0):
        before = ref[np.searchsorted(t, start) - 1]
        hold = (t >= start) & (t < start + 6.0)
        step = ref[hold][0] - before
        error = p[hold] - ref[hold][0]
        assert np.max(error * np.sign(step)) < 0.25 * abs(step)  # overshoot
        settled = t[hold] - start > 0.8  # 5 % settling (the paper's PI: < 0.75 s, Table 2)
        assert np.max(np.abs(error[settled])) < 0.05 * abs(step)
        assert l[hold][t[hold] - start > 2.0].std() < 2e-5  # the oscillation has died


def test_imu_orientation_is_the_pcc_rotation_times_the_mounting_up_to_yaw():
    run = bench.simulate("validation-sine", QUIET, seed=6, duration_s=3.0)
    s, tr = run.channels["/imu/orientation"], run.channels["/truth/state"]
    world_r_imu = orientation.matrix_from_quat(s.vector("orientation"))
    kappa_truth = tr.fields["theta_rad"][:, None] * np.stack([np.cos(tr.fields["phi_rad"]),
                                                              np.sin(tr.fields["phi_rad"])], axis=-1)
    kappa = np.stack([np.interp(s.sample_time_s, tr.sample_time_s, kappa_truth[:, j]) for j in range(2)], axis=-1)
    imu_r_tip = orientation.imu_R_tip(run.truth_params.geometry)
    yawed = world_r_imu @ imu_r_tip @ np.swapaxes(pcc.rotation(kappa), -1, -2)  # = Rz(yaw)
    np.testing.assert_allclose(yawed[:, 2, 2], 1.0, atol=1e-7)
    np.testing.assert_allclose(yawed[:, 2, :2], 0.0, atol=2e-5)
    np.testing.assert_allclose(yawed[:, :2, 2], 0.0, atol=2e-5)
    assert np.ptp(np.arctan2(yawed[:, 1, 0], yawed[:, 0, 0])) > 0.0  # the heading drifts
    assert run.truth_params.geometry.imu_mounting_rpy_deg != NOMINAL.geometry.imu_mounting_rpy_deg


def test_gyro_matches_the_finite_difference_of_the_orientation():
    p = sensor(QUIET, "imu", orientation_rate_hz=200.0, gyro_bias_deg_s=0.0, gyro_bias_walk_deg_s_sqrt_s=0.0,
               yaw_drift_deg_sqrt_s=0.0)
    run = bench.simulate("validation-sine", p, seed=7, duration_s=4.0)
    r = orientation.matrix_from_quat(run.channels["/imu/orientation"].vector("orientation"))
    gyro = run.channels["/imu/gyro"]
    np.testing.assert_array_equal(gyro.sample_time_s, run.channels["/imu/orientation"].sample_time_s)
    delta = np.swapaxes(r[:-1], -1, -2) @ r[1:]
    skew = 0.5 * (delta - np.swapaxes(delta, -1, -2))
    omega_fd = np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], axis=-1) * 200.0
    w = gyro.vector("angular_velocity_rad_s")
    omega_mid = 0.5 * (w[:-1] + w[1:])
    assert np.abs(omega_mid).max() > 0.2
    np.testing.assert_allclose(omega_fd, omega_mid, atol=2e-3 * np.abs(omega_mid).max())


def test_validation_sine_reaches_the_target_bending_and_tip_speed():
    run = bench.simulate("validation-sine", NOMINAL, seed=0)
    tr = run.channels["/truth/state"]
    theta_deg = np.degrees(tr.fields["theta_rad"])
    speed_mm_s = 1e3 * np.linalg.norm(np.gradient(tr.vector("tip_position_m"), tr.sample_time_s, axis=0), axis=1)
    assert 26.0 <= theta_deg.max() <= 34.0
    assert 35.0 <= speed_mm_s.max() <= 50.0
    error = tr.fields["pressure_pa"] - run.scenario.reference("pressure_pa", tr.sample_time_s)
    assert np.sqrt(np.mean(error**2)) < 1000.0


def test_closed_loop_scenarios_are_refused_with_a_clear_message():
    with pytest.raises(ScenarioError) as err:
        bench.simulate("length-steps", NOMINAL, seed=0)
    assert str(err.value) == ("scenario 'length-steps' is closed-loop (controller 'pid-length'): run it with "
                              "`spa control length-steps --feedback truth|static|fixed-lag`")


def test_bad_inputs_raise_specific_errors():
    with pytest.raises(ScenarioError, match="unknown scenario"):
        bench.simulate("no-such-scenario", NOMINAL, seed=0)
    with pytest.raises(ScenarioError,
                       match=r"steps: pressure_pa: value 500000 .* outside \[atmosphere_pa, supply_pa\]"):
        bench.simulate(pressure_scenario([(0.0, 1.5e5, 5e5, 1.5e5)], 1.0), NOMINAL, seed=0)
    with pytest.raises(ScenarioError, match="duration_s"):
        bench.simulate(PULSE, NOMINAL, seed=0, duration_s=-1.0)
    with pytest.raises(ParamError, match="whole multiple"):
        bench.simulate(PULSE, twin(NOMINAL, integration_rate_hz=2500.0), seed=0)
    with pytest.raises(ParamError, match="seed"):
        bench.simulate(PULSE, NOMINAL, seed=1.5)


def test_progress_is_reported_up_to_one():
    seen = []
    bench.simulate(PULSE, NOMINAL, seed=0, duration_s=2.5, progress=seen.append)
    assert seen == sorted(seen) and seen[-1] == 1.0 and len(seen) == 3


def test_rod_length_accelerations_asked_tick_by_tick_touch_each_row_once():
    """With the Cosserat rod, l'' is np.gradient of the recorded rates. Asked one tick at a time (the
    steppable plant's way) it used to redo every row on each call (quadratic in the log: 1.2 s for 5000
    ticks, 4.5 s for 10000, loaded machine); now a call redoes only the last row done (one-sided until its
    neighbour came) and the result stays that of one np.gradient over all rows, bit for bit."""
    n = 200
    loop = bench.BenchLoop.__new__(bench.BenchLoop)  # only the record and the counters: no rod is built
    loop.rec_x = np.random.default_rng(5).standard_normal((n + 1, STATE_SIZE))
    loop.accel, loop.rod = np.zeros((n + 1, 3)), object()
    loop._accel_rows, loop.ticks_run, loop.n_ticks, loop.tick_hz = 0, n, n, 1000.0
    full = np.gradient(loop.rec_x[:, LD:LD + 3], 1e-3, axis=0)
    for k in range(1, n + 1):
        loop._accelerations_to(k)
        if k == 100:
            loop.accel[:99] = np.nan  # rows done for good: a later call must not write them again
    assert np.isnan(loop.accel[:99]).all()
    np.testing.assert_array_equal(loop.accel[99:], full[99:])
