import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from models import params
from models.twin import bench, plant, scenarios, sensors
from models.twin.scenarios import ScenarioError

NOMINAL = params.default()
ROOT = Path(__file__).resolve().parents[3]
VALVE = scenarios.from_dict({
    "name": "valve-steps", "duration_s": 1.5, "drive": "valve", "initial_pressure_pa": [1.6e5, 1.5e5, 1.7e5],
    "input_m2": {"steps": [[0.0, 6e-8, -6e-8, 0.0], [0.7, -1e-7, 1.2e-7, 4e-8]]},
    "faults": [{"sensor": "imu", "kind": "dropout", "start_s": 0.4, "duration_s": 0.3},
               {"sensor": "camera", "kind": "stop", "start_s": 1.2}]})


def drive(p: plant.Plant, scenario, regulated: bool):
    """Step the plant through the scenario's program (as simulate's ticks see it) and one last command;
    returns [(tick time when delivered, Arrival)]."""
    t_tick = sensors.sample_times(p.duration_s, NOMINAL.sensors.pressure.rate_hz)
    program = scenario.reference("pressure_pa" if regulated else "input_m2", t_tick)
    got = []
    for k in range(p.n_ticks + 1):
        arrivals = p.step_regulated(program[k]) if regulated else p.step(program[k])
        got += [(p.t_s, a) for a in arrivals]
    assert p.done
    return got


def assert_same_channels(expected: dict, actual: dict):
    assert list(actual) == list(expected)
    for topic, s in expected.items():
        c = actual[topic]
        np.testing.assert_array_equal(c.sample_time_s, s.sample_time_s, err_msg=topic)
        np.testing.assert_array_equal(c.arrival_time_s, s.arrival_time_s, err_msg=topic)
        assert list(c.fields) == list(s.fields), topic
        for name in s.fields:
            np.testing.assert_array_equal(c.fields[name], s.fields[name], err_msg=f"{topic} {name}")


def assert_delivered_on_time(got, channels: dict, t_tick):
    """Every sample of the sensor channels that arrives by the end is delivered once, at the first tick at or
    after its arrival (the valve command of tick k by the step that issues it, at t_k+1), with its values."""
    for topic in plant.DELIVERED:
        s = channels[topic]
        if topic != "/bench/valve_command":
            s = s.select(s.arrival_time_s <= t_tick[-1])
        mine = [(now, a) for now, a in got if a.topic == topic]
        assert len(mine) == len(s), topic
        sample = np.array([a.sample_time_s for _, a in mine])
        arrival = np.array([a.arrival_time_s for _, a in mine])
        now = np.array([n for n, _ in mine])
        order = np.argsort(sample, kind="stable")
        np.testing.assert_array_equal(sample[order], s.sample_time_s)
        np.testing.assert_array_equal(arrival[order], s.arrival_time_s)
        if topic == "/bench/valve_command":
            np.testing.assert_array_equal(now[:-1], t_tick[1:])
            continue
        first = t_tick[np.searchsorted(t_tick, arrival, side="left")]
        np.testing.assert_array_equal(now, first, err_msg=topic)
        assert np.all(now >= arrival)
        for name, values in s.fields.items():
            np.testing.assert_array_equal(np.array([a.fields[name] for _, a in mine])[order], values)


@pytest.mark.parametrize("model_equals_truth", [False, True])
def test_a_regulated_plant_reproduces_simulate_to_the_bit(model_equals_truth):
    p_nominal = bench.with_model_equals_truth(NOMINAL) if model_equals_truth else NOMINAL
    scenario = scenarios.load("validation-sine")
    expected = bench.simulate(scenario, p_nominal, seed=1, duration_s=2.0).channels
    p = plant.Plant(p_nominal, 1, 2.0, scenario)
    got = drive(p, scenario, regulated=True)
    channels = p.channels()
    assert_same_channels(expected, channels)
    assert_delivered_on_time(got, channels, sensors.sample_times(2.0, 1000.0))


def test_an_open_loop_plant_with_faults_reproduces_simulate_to_the_bit():
    expected = bench.simulate(VALVE, NOMINAL, seed=4).channels
    p = plant.Plant(NOMINAL, 4, scenario=VALVE)
    got = drive(p, VALVE, regulated=False)
    assert_same_channels(expected, p.channels())
    assert_delivered_on_time(got, p.channels(), sensors.sample_times(VALVE.duration_s, 1000.0))
    imu = np.array([a.sample_time_s for _, a in got if a.topic == "/imu/orientation"])
    assert imu.size and not np.any((imu >= 0.4) & (imu < 0.7))


def test_truth_is_the_state_reached():
    p = plant.Plant(NOMINAL, 2, 0.5, initial_pressure_pa=[1.5e5, 1.5e5, 1.5e5])
    rest = p.truth()
    np.testing.assert_allclose(rest.pressure_pa, 1.5e5)
    np.testing.assert_allclose(rest.length_rate_m_s, 0.0, atol=1e-12)
    for _ in range(p.n_ticks):
        p.step([1e-7, -5e-8, 0.0])
    truth = p.truth()
    assert truth.t_s == pytest.approx(0.5)
    assert truth.pressure_pa[0] > 1.6e5 > 1.45e5 > truth.pressure_pa[1]
    channel = p.channels()["/truth/state"]
    for name in ("pressure_pa", "length_m", "length_rate_m_s"):
        np.testing.assert_allclose(getattr(truth, name), channel.fields[name][-1], rtol=0, atol=1e-12)
    assert truth.theta_rad == pytest.approx(channel.fields["theta_rad"][-1], abs=1e-12)
    np.testing.assert_allclose(truth.tip_position_m, channel.vector("tip_position_m")[-1], atol=1e-12)
    np.testing.assert_allclose(truth.marker_position_m, channel.vector("marker_position_m")[-1], atol=1e-12)
    assert truth.theta_rad > 0.05


def test_a_supply_drop_limits_the_chambers_and_shows_on_the_supply_sensor():
    p = plant.Plant(NOMINAL, 0, 1.5, initial_pressure_pa=[1.5e5, 1.5e5, 1.5e5])
    supply = []
    for k in range(p.n_ticks):
        if k == 500:
            p.set_supply_pressure(1.8e5)
        supply += [(a.sample_time_s, a.fields["supply_pa"]) for a in p.step_regulated([2.5e5, 1.5e5, 1.5e5])
                   if a.topic == "/bench/pressure"]
    t, s = np.array(supply).T
    noise = 4.0 * NOMINAL.sensors.pressure.noise_pa
    assert np.all(np.abs(s[t < 0.5] - NOMINAL.gas.supply_pa) < noise) and np.all(np.abs(s[t >= 0.5] - 1.8e5) < noise)
    chamber = p.channels()["/truth/state"].fields["pressure_pa"][:, 0]
    assert chamber[100] > 2.3e5  # tracking the reference on the full supply, then vented into the new one
    assert abs(p.truth().pressure_pa[0] - 1.8e5) < 1e3
    with pytest.raises(ScenarioError, match="supply"):
        p.set_supply_pressure(float("nan"))


def test_an_imu_dropout_a_nan_and_a_late_sample():
    p = plant.Plant(NOMINAL, 3, 4.0, initial_pressure_pa=[1.9e5, 1.9e5, 1.9e5])
    got = []
    for k in range(p.n_ticks):
        if k == 100:
            p.add_fault("imu", 1.0, 2.0)
            nan_t = p.corrupt("/bench/pressure", 0.5)
            late_t = p.delay("/imu/gyro", 0.3, 0.05)
        got += [(p.t_s, a) for a in p.step([2e-8, -2e-8, 0.0])]
    imu = [a for _, a in got if a.topic in ("/imu/orientation", "/imu/gyro")]
    times = np.array([a.sample_time_s for a in imu])
    assert not np.any((times >= 1.0) & (times < 3.0))
    assert np.any(times >= 3.0) and np.any(times < 1.0)
    quaternions = np.array([a.vector("orientation") for a in imu if a.topic == "/imu/orientation"])
    assert quaternions.shape[1] == 4 and np.allclose(np.linalg.norm(quaternions, axis=1), 1.0)
    assert p.scenario.faults[-1] == scenarios.Fault("imu", "dropout", 1.0, 2.0)
    nan = [a for _, a in got if a.topic == "/bench/pressure" and a.sample_time_s == nan_t]
    assert len(nan) == 1 and np.all(np.isnan(nan[0].fields["chamber_pa"]))
    assert np.sum(np.isnan(p.channels()["/bench/pressure"].fields["chamber_pa"][:, 0])) == 1
    gyro = [(now, a) for now, a in got if a.topic == "/imu/gyro"]
    index = [a.sample_time_s for _, a in gyro].index(late_t)
    now, late = gyro[index]
    assert late.arrival_time_s - late_t > 0.05 + 0.012 - 1e-12 and now >= late.arrival_time_s > now - 1e-3
    assert gyro[index - 1][1].sample_time_s > late_t  # overtaken by later samples
    t_tick = sensors.sample_times(4.0, 1000.0)
    others = [(now, a) for now, a in gyro if a is not late]
    np.testing.assert_array_equal([now for now, _ in others],
                                  t_tick[np.searchsorted(t_tick, [a.arrival_time_s for _, a in others])])
    assert p.channels()["/imu/gyro"].arrival_time_s[p.channels()["/imu/gyro"].sample_time_s == late_t] == late.arrival_time_s


def test_bad_inputs_raise_clear_errors():
    p = plant.Plant(NOMINAL, 0, 0.002, initial_pressure_pa=[1.2e5, 1.2e5, 1.2e5])
    with pytest.raises(ValueError, match="u_m2"):
        p.step([1e-8, 0.0])
    with pytest.raises(ValueError, match="p_ref_pa"):
        p.step_regulated([1e5, math.inf, 1e5])
    for _ in range(3):
        p.step([0.0, 0.0, 0.0])
    with pytest.raises(ScenarioError, match="over"):
        p.step([0.0, 0.0, 0.0])
    with pytest.raises(ScenarioError, match="duration_s"):
        plant.Plant(NOMINAL, 0)
    with pytest.raises(ValueError, match="deliver"):
        plant.Plant(NOMINAL, 0, 1.0, deliver=("/truth/state",))
    with pytest.raises(ScenarioError, match="fault sensor"):
        plant.Plant(NOMINAL, 0, 1.0).add_fault("lidar", 0.0)


def test_a_plant_log_reads_back_in_spa_smooth(tmp_path):
    from spa import io as logs

    scenario = scenarios.load("validation-sine")
    p = plant.Plant(NOMINAL, 1, 1.0, scenario)
    drive(p, scenario, regulated=True)
    run = p.run()
    channels = [logs.Channel(topic, logs.schema_for_topic(topic), s) for topic, s in run.channels.items()]
    log = tmp_path / "plant.mcap"
    logs.write_log(log, channels, logs.provenance("test_plant", seed=run.seed),
                   {"scenario.toml": run.scenario_toml.encode()})
    out = tmp_path / "plant.est.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    result = subprocess.run([sys.executable, "-m", "spa", "smooth", str(log), "--method", "static", "-o", str(out)],
                            capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert result.returncode == 0, result.stderr
    estimate = logs.read_log(out).channels["/estimate/static/state"]
    assert len(estimate) == len(run.channels["/imu/orientation"]) == 40
    truth = run.channels["/truth/state"]
    true_length = np.stack([np.interp(estimate.sample_time_s, truth.sample_time_s, truth.fields["length_m"][:, i])
                            for i in range(3)], axis=1)
    error = np.abs(estimate.fields["length_m"] - true_length)
    assert np.all(error < 5e-3)


def test_the_start_is_at_rest_at_the_given_pressures_or_the_scenarios():
    p = plant.Plant(NOMINAL, 0, 0.1, initial_pressure_pa=[1.3e5, 1.4e5, 1.5e5])
    np.testing.assert_allclose(p.truth().pressure_pa, [1.3e5, 1.4e5, 1.5e5])
    np.testing.assert_allclose(plant.Plant(NOMINAL, 0, 0.1).truth().pressure_pa, NOMINAL.gas.atmosphere_pa)
    np.testing.assert_allclose(plant.Plant(NOMINAL, 0, scenario=VALVE).truth().pressure_pa, VALVE.initial_pressure_pa)
    with pytest.raises(ScenarioError, match="not both"):
        plant.Plant(NOMINAL, 0, scenario=VALVE, initial_pressure_pa=[1.3e5, 1.4e5, 1.5e5])
