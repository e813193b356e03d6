"""`spa control` as a user runs it: a closed-loop log that `spa evaluate` scores with its control section."""

from __future__ import annotations

import json

from spa import io
from tests.spa.cli_helpers import spa


def test_control_writes_a_log_that_evaluate_scores(tmp_path):
    out = tmp_path / "steps.mcap"
    result = spa("control", "pressure-steps", "--feedback", "fixed-lag", "--duration", "6", "--tick-cost", "0.0008",
                 "--seed", "2", "-o", out)
    assert result.returncode == 0, result.stderr
    assert "0 deadline misses" in result.stdout
    log = io.read_log(out)
    simulate_topics = {"/bench/pressure", "/bench/valve_command", "/imu/orientation", "/imu/gyro", "/imu/accel",
                       "/camera/marker", "/truth/state", "/visual/actuator", "/tf"}
    assert simulate_topics | {"/control/reference", "/estimate/fixed-lag/state"} == set(log.channels)
    assert {"params.toml", "truth_params.toml", "scenario.toml"} == set(log.attachments)
    record = log.metadata["spa"]
    assert (record["created_by"], record["feedback"], record["pressure_controller"]) == ("spa control", "fixed-lag",
                                                                                         "smc")
    ref = log.channels["/control/reference"]
    assert len(ref) == 6001 and set(ref.fields["kind"]) == {"pressure"}
    evaluated = spa("evaluate", out, "--json")
    assert evaluated.returncode == 0, evaluated.stderr
    control = json.loads(evaluated.stdout)["control"]
    assert control["feedback"] == "fixed-lag" and control["path_deviation_mm"] is None
    assert [(s["t_s"], s["channel"]) for s in control["steps"]] == [(5.0, "p1"), (5.0, "p2"), (5.0, "p3")]
    table = spa("evaluate", out)
    assert "paper (Table 2)" in table.stdout and "5218, 92, 275, 117" in table.stdout


def test_control_refuses_what_it_cannot_run(tmp_path):
    result = spa("control", "validation-sine", "--feedback", "truth", "-o", tmp_path / "x.mcap")
    assert result.returncode == 2 and "not closed-loop" in result.stderr
    result = spa("simulate", "circle-T5", "-o", tmp_path / "x.mcap")
    assert result.returncode == 2 and "spa control circle-T5 --feedback" in result.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_control_with_ekf_feedback(tmp_path):
    out = tmp_path / "circle.ekf.mcap"
    result = spa("control", "circle-T5", "--feedback", "ekf", "--duration", "2", "--tick-cost", "0.0003", "-o", out)
    assert result.returncode == 0, result.stderr
    assert "0 deadline misses" in result.stdout and "ekf feedback" in result.stdout
    log = io.read_log(out)
    assert log.metadata["spa"]["feedback"] == "ekf" and len(log.channels["/estimate/ekf/state"]) > 350
