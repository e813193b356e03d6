import math

import numpy as np
import pytest

from models.twin import scenarios
from models.twin.scenarios import ScenarioError

BUILT_IN = ("identification", "validation-sine", "pressure-steps", "length-steps", "pcc-steps", "circle-T200",
            "circle-T100", "circle-T5", "fast-sweep")

VALVE = """
name = "pulse"
duration_s = 2.0
drive = "valve"
[input_m2]
steps = [[0.0, 0.0, 0.0, 0.0], [0.5, 1e-7, 0.0, -1e-7]]
"""


def top(line: str) -> str:
    """VALVE with a top-level line added (before its tables)."""
    return VALVE.replace('drive = "valve"', f'drive = "valve"\n{line}')


def toml_of(body: str, drive: str = "pressure", extra: str = "") -> str:
    return f'name = "t"\nduration_s = 10.0\ndrive = "{drive}"\n{extra}\n{body}'


def test_built_ins_are_all_there_and_round_trip():
    assert set(scenarios.builtin_names()) == set(BUILT_IN)
    for name in BUILT_IN:
        sc = scenarios.load(name)
        assert sc.name == name and sc.description
        again = scenarios.from_toml(sc.to_toml(), "again")
        assert again.to_dict() == sc.to_dict()
        t = np.linspace(0.0, sc.duration_s, 777)
        for key in sc.programs:
            np.testing.assert_array_equal(again.reference(key, t), sc.reference(key, t))


def test_steps_hold_and_ramps_interpolate():
    sc = scenarios.from_toml(toml_of("[pressure_pa]\nsteps = [[0.0, 1e5, 2e5, 3e5], [2.0, 4e5, 5e5, 6e5]]\n"
                                     "ramps = [[4.0, 0.0, 0.0, 0.0], [6.0, 1e4, 2e4, 3e4]]\n"))
    v = sc.reference("pressure_pa", np.array([0.0, 1.999, 2.0, 5.0, 9.0]))
    np.testing.assert_allclose(v, [[1e5, 2e5, 3e5], [1e5, 2e5, 3e5], [4e5, 5e5, 6e5],
                                   [4.05e5, 5.1e5, 6.15e5], [4.1e5, 5.2e5, 6.3e5]])
    assert sc.reference("pressure_pa", np.zeros((2, 5))).shape == (2, 5, 3)


def test_single_sine_is_the_closed_form():
    sc = scenarios.from_toml(toml_of("[pressure_pa]\n[[pressure_pa.sine]]\noffset = 2e5\namplitude = [1e4, 2e4, 3e4]\n"
                                     "period_s = 4.0\nphase_deg = [0.0, 120.0, 240.0]\n"))
    t = np.linspace(0.0, 10.0, 101)
    phase = np.deg2rad([0.0, 120.0, 240.0])
    expected = 2e5 + np.array([1e4, 2e4, 3e4]) * np.sin(2 * np.pi * t[:, None] / 4.0 + phase)
    np.testing.assert_allclose(sc.reference("pressure_pa", t), expected, rtol=1e-12)


def test_sine_segments_blend_smoothly_and_integrate_the_frequency():
    body = ("[theta_deg]\n[[theta_deg.sine]]\noffset = 20.0\namplitude = 5.0\nperiod_s = 2.0\n"
            "[[theta_deg.sine]]\nstart_s = 4.0\nblend_s = 2.0\noffset = 10.0\namplitude = 5.0\nperiod_s = 0.5\n"
            "[phi_deg]\nsteps = [[0.0, 0.0]]\n[arc_length_m]\nsteps = [[0.0, 0.15]]\n")
    sc = scenarios.from_toml(toml_of(body, "closed-loop", 'controller = "pid-length"'))
    t = np.arange(0.0, 10.0, 1e-4)
    v = sc.reference("theta_deg", t)[:, 0]
    # Continuous with bounded slope everywhere (a jump would show as one huge difference).
    slope = np.abs(np.diff(v)) / 1e-4
    assert slope.max() < 2 * np.pi * 5.0 / 0.5 * 1.5 + 10.0
    # Before the blend: the first segment; after it: the second one's offset and period.
    before, after = t < 4.0, t > 6.0
    assert abs(v[before].mean() - 20.0) < 0.05 and abs(v[after].mean() - 10.0) < 0.05
    crossings = t[after][1:][np.diff(np.sign(v[after] - 10.0)) > 0]
    np.testing.assert_allclose(np.diff(crossings), 0.5, atol=2e-4)
    # The phase is the integral of the blended frequency (smoothstep from 1/2 Hz to 2 Hz over [4, 6] s).
    s = np.clip((t - 4.0) / 2.0, 0.0, 1.0)
    freq = 0.5 + 1.5 * s * s * (3.0 - 2.0 * s)
    cycles = np.concatenate([[0.0], np.cumsum(0.5 * (freq[1:] + freq[:-1]) * np.diff(t))])
    offset = 20.0 - 10.0 * s * s * (3.0 - 2.0 * s)
    np.testing.assert_allclose(v, offset + 5.0 * np.sin(2 * np.pi * cycles), atol=1e-6)


def test_first_sine_fades_in_from_zero():
    sc = scenarios.from_toml(toml_of("[pressure_pa]\nsteps = [[0.0, 2e5, 2e5, 2e5]]\n[[pressure_pa.sine]]\n"
                                     "start_s = 1.0\nblend_s = 2.0\namplitude = 1e4\nperiod_s = 1.0\n"))
    v = sc.reference("pressure_pa", np.array([0.0, 0.99, 1.0, 3.25]))[:, 0]
    np.testing.assert_allclose(v[:3], 2e5)
    np.testing.assert_allclose(v[3], 2e5 + 1e4 * np.sin(2 * np.pi * 2.25), rtol=1e-12)


def test_validation_sine_is_phase_shifted_over_many_operating_points():
    sc = scenarios.load("validation-sine")
    assert sc.drive == "pressure" and sc.duration_s == 60.0
    segments = sc.programs["pressure_pa"].sines
    assert len(segments) >= 5
    for seg in segments:
        assert np.allclose(np.diff(seg.phase_deg), 120.0)
        assert all(2.0 <= p <= 6.0 for p in seg.period_s)
    assert len({s.offset for s in segments}) >= 4 and len({s.amplitude for s in segments}) >= 4
    assert np.all(np.diff([s.start_s for s in segments]) == 10.0)


def test_identification_steps_each_chamber_and_each_pair():
    sc = scenarios.load("identification")
    rows = np.asarray(sc.programs["pressure_pa"].steps)
    assert np.all(np.diff(rows[:, 0]) >= 3.0)
    p = rows[:, 1:]
    raised = {tuple(np.flatnonzero(r > 1.2e5 + 1.0)) for r in p if np.ptp(r) > 0}
    assert {(0,), (1,), (2,), (0, 1), (1, 2), (0, 2)} <= raised
    levels = {float(v) for v in p.ravel()}
    assert len(levels) >= 5


def test_identification_spans_the_stiffness_table():
    """A vented hold (S(0) = 0: the length is l0) and a common-mode level at every knot eps > 0 of the
    nominal table, p = p_atm + 2 S(eps) (Eq. 52 at rest), for the stiffness identification."""
    from models import params

    nominal = params.default()
    rows = np.asarray(scenarios.load("identification").programs["pressure_pa"].steps)[:, 1:]
    common = rows[np.ptp(rows, axis=1) == 0, 0]
    assert common.min() < nominal.gas.atmosphere_pa + 2e3
    eps = np.asarray(nominal.chamber.stiffness_strain)
    knots = nominal.gas.atmosphere_pa + 2 * np.asarray(nominal.chamber.stiffness_pa)[0][eps > 0]
    assert np.all(np.min(np.abs(common[None, :] - knots[:, None]), axis=1) < 1.5e3)


def test_closed_loop_scenarios_describe_the_papers_experiments():
    ps = scenarios.load("pressure-steps")
    assert ps.controller == "smc"
    p = ps.reference("pressure_pa", np.arange(0.5, 40.0, 5.0))[:, 0]
    assert set(np.round(p, -3)) == {1.8e5, 2.15e5, 2.5e5}
    ls = scenarios.load("length-steps")
    assert ls.controller == "pid-length"
    np.testing.assert_allclose(ls.reference("length_m", [10.0, 30.0, 50.0, 70.0, 90.0])[:, 0],
                               [0.144, 0.151, 0.144, 0.151, 0.144])
    pcc_steps = scenarios.load("pcc-steps")
    t = np.arange(7.0, pcc_steps.duration_s, 4.0)
    phi = pcc_steps.reference("phi_deg", t)[:, 0]
    theta = pcc_steps.reference("theta_deg", t)[:, 0]
    for th in (15.0, 25.0):
        assert sorted(phi[theta == th]) == [30.0 * k for k in range(12)]
    np.testing.assert_allclose(pcc_steps.reference("arc_length_m", t), 0.15)
    for period in (200.0, 100.0, 5.0):
        circle = scenarios.load(f"circle-T{period:g}")
        t = np.linspace(10.0, circle.duration_s, 50)
        phi = circle.reference("phi_deg", t)[:, 0]
        np.testing.assert_allclose(np.diff(phi) / np.diff(t), 360.0 / period)
        np.testing.assert_allclose(circle.reference("theta_deg", t), 25.0)
        np.testing.assert_allclose(circle.reference("arc_length_m", t), 0.1402)
        assert circle.closed_loop and circle.controller == "pid-length"


def test_faults_parse_and_map_to_sensors():
    sc = scenarios.from_toml(VALVE + '[[faults]]\nsensor = "imu"\nkind = "dropout"\nstart_s = 0.5\nduration_s = 0.25\n'
                             '[[faults]]\nsensor = "camera"\nkind = "stop"\nstart_s = 1.0\n')
    imu, cam = sc.faults
    assert imu.end_s == 0.75 and math.isinf(cam.end_s)
    np.testing.assert_array_equal(imu.covers([0.49, 0.5, 0.7, 0.75]), [False, True, True, False])
    assert sc.faults_of("gyro") == (imu,) and sc.faults_of("imu_orientation") == (imu,)
    assert sc.faults_of("camera") == (cam,) and sc.faults_of("pressure") == ()
    assert scenarios.from_toml(sc.to_toml()).faults == sc.faults


def test_user_file_by_path(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text(VALVE)
    sc = scenarios.load(path)
    assert sc.name == "pulse" and sc.source == str(path)
    assert scenarios.load(str(path)).to_dict() == sc.to_dict()


@pytest.mark.parametrize("text, key", [
    (top("colour = 1"), "colour"),
    (VALVE.replace("steps", "stepz"), "input_m2.stepz"),
    (VALVE.replace('duration_s = 2.0', 'duration_s = "2"'), "duration_s"),
    (VALVE.replace('duration_s = 2.0', 'duration_s = -2.0'), "duration_s"),
    (VALVE.replace('drive = "valve"', 'drive = "magic"'), "drive"),
    (VALVE.replace('drive = "valve"', 'drive = "closed-loop"'), "controller"),
    (top('controller = "smc"'), "controller"),
    (VALVE.replace("[0.5,", "[0.0,"), "input_m2.steps[1]"),
    (VALVE.replace("[0.5,", "[5.0,"), "input_m2.steps[1]"),
    (VALVE.replace("[[0.0, 0.0, 0.0, 0.0], ", "["), "input_m2.steps[0]"),
    (VALVE.replace("1e-7, 0.0, -1e-7", "1e-7, 0.0"), "input_m2.steps[1]"),
    (VALVE.replace("1e-7, 0.0, -1e-7", "1e-7, true, -1e-7"), "input_m2.steps[1]"),
    (VALVE.replace("[input_m2]", "[pressure_pa]"), "pressure_pa"),
    (toml_of("[pressure_pa]\nsteps = [[0.0, 1e5, -1.0, 1e5]]\n"), "pressure_pa"),
    (toml_of("[pressure_pa]\n[[pressure_pa.sine]]\noffset = 2e5\namplitude = 1e4\nperiod_s = 0.0\n"),
     "pressure_pa.sine[0].period_s[0]"),
    (toml_of("[pressure_pa]\n[[pressure_pa.sine]]\noffset = 2e5\namplitude = [1e4, 1e4]\nperiod_s = 1.0\n"),
     "pressure_pa.sine[0].amplitude"),
    (toml_of("[pressure_pa]\n[[pressure_pa.sine]]\noffset = 2e5\nperiod_s = 1.0\n"), "pressure_pa.sine[0].amplitude"),
    (toml_of("[pressure_pa]\n[[pressure_pa.sine]]\noffset = 2e5\namplitude = 1.0\nperiod_s = 1.0\nblend_s = 3.0\n"
             "[[pressure_pa.sine]]\nstart_s = 2.0\noffset = 2e5\namplitude = 1.0\nperiod_s = 1.0\n"),
     "pressure_pa.sine[1].start_s"),
    (toml_of("[pressure_pa]\n"), "pressure_pa"),
    (toml_of('[phi_deg]\nsteps = [[0.0, 0.0]]\n[theta_deg]\nsteps = [[0.0, -5.0]]\n'
             '[arc_length_m]\nsteps = [[0.0, 0.15]]\n',
             "closed-loop", 'controller = "pid-length"'), "theta_deg"),
    (toml_of('[phi_deg]\nsteps = [[0.0, 0.0]]\n', "closed-loop", 'controller = "pid-length"'), "phi_deg"),
    (VALVE + '[[faults]]\nsensor = "lidar"\nkind = "stop"\nstart_s = 1.0\n', "faults[0].sensor"),
    (VALVE + '[[faults]]\nsensor = "imu"\nkind = "dropout"\nstart_s = 1.0\n', "faults[0].duration_s"),
    (VALVE + '[[faults]]\nsensor = "imu"\nkind = "stop"\nstart_s = 1.0\nduration_s = 1.0\n', "faults[0].duration_s"),
    (VALVE + '[[faults]]\nsensor = "imu"\nkind = "dropout"\nstart_s = 1.0\nduration_s = 0.0\n', "faults[0].duration_s"),
    (VALVE + '[[faults]]\nsensor = "imu"\nkind = "stop"\nstart_s = 9.0\n', "faults[0].start_s"),
    (top("initial_pressure_pa = [1e5, 0.0, 1e5]"), "initial_pressure_pa[1]"),
])
def test_bad_scenarios_raise_one_line_naming_the_file_and_key(text, key):
    with pytest.raises(ScenarioError) as err:
        scenarios.from_toml(text, "user.toml")
    message = str(err.value)
    assert message.startswith(f"user.toml: {key}:"), message
    assert "\n" not in message


def test_not_toml_unknown_name_missing_file_and_missing_program(tmp_path):
    with pytest.raises(ScenarioError, match="user.toml: not valid TOML"):
        scenarios.from_toml("name = ", "user.toml")
    with pytest.raises(ScenarioError, match="unknown scenario 'nope' .*validation-sine"):
        scenarios.load("nope")
    with pytest.raises(ScenarioError, match="no such file"):
        scenarios.load(tmp_path / "missing.toml")
    with pytest.raises(ScenarioError, match="is a directory"):
        scenarios.load(str(tmp_path) + "/")
    with pytest.raises(ScenarioError, match=r"has no \[pressure_pa\] program"):
        scenarios.from_toml(VALVE).reference("pressure_pa", 0.0)
    assert issubclass(ScenarioError, ValueError)
