"""Issue 9 as a user meets it: no command writes over its input, bad options are one line with the
accepted range, broken sample times are an error, a failing method loses no other, and an estimate is
scored with its own parameters and only against its own run. Each bad case: exit status, the one-line
message, and every input's sha256 unchanged."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

from models.series import Series
from spa import io as logs
from tests.spa.cli_helpers import ok, rewrite, spa


def sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def refused(args, inputs, message: str, code: int = 2):
    """Run ``spa *args``: exit ``code``, one stderr line starting ``spa: error: `` containing ``message``,
    and every path of ``inputs`` byte for byte as before."""
    before = {p: sha(p) for p in inputs}
    result = spa(*args)
    assert result.returncode == code, result.stderr
    assert len(result.stderr.splitlines()) == 1 and result.stderr.startswith("spa: error: "), result.stderr
    assert message in result.stderr and "Traceback" not in result.stderr
    assert {p: sha(p) for p in inputs} == before
    return result


@pytest.fixture(scope="module")
def est(run_log, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("est") / "run.est.mcap"
    ok(spa("smooth", run_log, "--method", "static", "-o", path))
    return path


@pytest.fixture
def params_file(tmp_path) -> Path:
    path = tmp_path / "p.toml"
    path.write_text("[estimator]\nrate_hz = 100.0\n")
    return path


# --- outputs that are inputs ------------------------------------------------------------------------


def test_identify_output_equal_to_the_log_is_refused(run_log):
    refused(("identify", run_log, "-o", run_log), [run_log], "-o is the same file as the input LOG")


def test_evaluate_report_equal_to_an_input_is_refused_even_with_force(run_log, est):
    refused(("evaluate", run_log, est, "--report", est), [run_log, est], "--report is the same file as the input")
    refused(("evaluate", run_log, est, "--report", run_log, "--force"), [run_log, est],
            "--report is the same file as the input")


def test_evaluate_plots_dir_at_an_input_is_refused(run_log, est):
    refused(("evaluate", run_log, est, "--plots", run_log), [run_log, est], "--plots is the same file as the input LOG")


@pytest.mark.parametrize("command", ["simulate", "smooth"])
def test_output_equal_to_params_is_refused(run_log, params_file, command):
    first = ("validation-sine", "--duration", 1) if command == "simulate" else (run_log,)
    refused((command, *first, "--params", params_file, "-o", params_file), [run_log, params_file],
            "-o is the same file as the input --params")


@pytest.mark.parametrize("link", ["symlink", "hardlink"])
def test_smooth_output_linked_to_the_log_is_refused(run_log, tmp_path, link):
    alias = tmp_path / "alias.mcap"
    (os.symlink if link == "symlink" else os.link)(run_log, alias)
    refused(("smooth", run_log, "--method", "static", "-o", alias), [run_log], "-o is the same file as the input LOG")


def test_report_replaces_only_a_previous_report_unless_forced(run_log, est, tmp_path):
    notes = tmp_path / "notes.md"
    notes.write_text("my own notes\n")
    refused(("evaluate", run_log, est, "--report", notes), [run_log, est, notes], "not a report of spa evaluate")
    report = tmp_path / "report.md"
    ok(spa("evaluate", run_log, est, "--report", report))
    first = report.read_text()
    ok(spa("evaluate", run_log, est, "--report", report))  # our own report: replaced
    assert report.read_text() == first
    ok(spa("evaluate", run_log, est, "--report", notes, "--force"))
    assert notes.read_text().startswith("# Estimation accuracy")


# --- option ranges and broken data ------------------------------------------------------------------


@pytest.mark.parametrize("args, message", [
    (("simulate", "validation-sine", "--duration", "1e9"), "--duration must be in (0, "),
    (("smooth", "RUN", "--rate", "1"), "--rate must be in [40, 1000] Hz"),
    (("smooth", "RUN", "--rate", "1e6"), "--rate must be in [40, 1000] Hz"),
    (("smooth", "RUN", "--method", "fixed-lag", "--lag", "0.005"), "--lag must exceed two grid steps (> 0.01 s"),
    (("smooth", "RUN", "--method", "bogus"), "argument --method: invalid choice"),
])
def test_options_out_of_range_are_one_line_with_the_range(run_log, tmp_path, args, message):
    out = tmp_path / "out.mcap"
    refused([run_log if a == "RUN" else a for a in args] + ["-o", out], [run_log], message)
    assert not out.exists()


def test_a_channel_that_lost_most_samples_is_an_error_naming_it(run_log, tmp_path):
    def reversed_times(topic, s):
        if topic != "/bench/pressure":
            return s
        return Series(s.sample_time_s[::-1].copy(), s.arrival_time_s, s.fields)

    broken = rewrite(run_log, tmp_path / "reversed.mcap", reversed_times)
    n = len(logs.read_log(broken).channels["/bench/pressure"])
    refused(("smooth", broken, "--method", "ekf", "-o", tmp_path / "o.mcap"), [broken],
            f"/bench/pressure: {n - 1} of {n} samples rejected (0 NaN, 0 duplicated, {n - 1} out of order)")


def test_a_pressure_record_too_short_to_estimate_is_an_error(run_log, tmp_path):
    short = rewrite(run_log, tmp_path / "short.mcap", lambda topic, s: s.select(np.arange(len(s)) < 2)
                    if topic == "/bench/pressure" else s)
    refused(("smooth", short, "--method", "ekf", "-o", tmp_path / "o.mcap"), [short],
            "/bench/pressure: 2 usable samples over 0.001 s give 1 grid states at 200 Hz; at least 10 are needed")


def test_a_failing_method_is_reported_and_the_others_are_written(run_log, tmp_path, monkeypatch, capsys):
    from estimation.baselines import ekf
    from spa import cli

    def broken(*args, **kwargs):
        raise RuntimeError("the filter diverged")

    monkeypatch.setattr(ekf, "ekf", broken)
    out = tmp_path / "all.mcap"
    assert cli.main(["smooth", str(run_log), "--method", "all", "-o", str(out)]) == 1
    err = capsys.readouterr().err
    assert "spa: error: ekf failed: RuntimeError: the filter diverged (the other methods are written)" in err
    written = logs.read_log(out)
    assert {t for t in written.channels if t.startswith("/estimate/")} == {
        f"/estimate/{m}/{kind}" for m in ("static", "static-eq47", "fixed-lag", "batch") for kind in ("state", "tf")}
    assert written.metadata["spa"]["failed"] == "ekf"


# --- run identity and the estimate's own parameters ----------------------------------------------------


def test_the_same_inputs_give_the_same_file_and_run_id(run_log, tmp_path):
    again = tmp_path / "again.mcap"
    result = ok(spa("simulate", "validation-sine", "--duration", 2, "--seed", 1, "-o", again))
    assert sha(again) == sha(run_log)
    run_id = logs.read_log(run_log).metadata["spa"]["run_id"]
    assert f"(run {run_id})" in result.stdout and len(run_id) == 16
    other = tmp_path / "other.mcap"
    ok(spa("simulate", "validation-sine", "--duration", 2, "--seed", 2, "-o", other))
    assert logs.read_log(other).metadata["spa"]["run_id"] != run_id


def test_an_estimate_of_another_run_is_refused(run_log, tmp_path):
    other = tmp_path / "other.mcap"
    ok(spa("simulate", "validation-sine", "--duration", 2, "--seed", 2, "-o", other))
    other_est = tmp_path / "other.est.mcap"
    ok(spa("smooth", other, "--method", "static", "-o", other_est))
    refused(("evaluate", run_log, other_est), [run_log, other_est], f"{other_est}: an estimate of run ")


def test_each_estimate_is_scored_with_the_parameters_it_was_made_with(run_log, est, tmp_path):
    moved = tmp_path / "moved_marker.toml"
    moved.write_text("[geometry]\nmarker_offset_m = 0.05\n")
    made = tmp_path / "moved.est.mcap"
    ok(spa("smooth", run_log, "--method", "static", "--params", moved, "-o", made))
    own = json.loads(ok(spa("evaluate", run_log, made, "--json")).stdout)["methods"]["static"]["marker_error_mm"]
    nominal = json.loads(ok(spa("evaluate", run_log, est, "--json")).stdout)["methods"]["static"]["marker_error_mm"]
    forced = spa("evaluate", run_log, made, "--json", "--params", moved)
    assert forced.returncode == 0
    assert json.loads(forced.stdout)["methods"]["static"]["marker_error_mm"] == own
    assert forced.stderr == ""  # the same parameters: nothing to warn about
    told = ok(spa("evaluate", run_log, est, "--json", "--params", moved))
    assert told.stderr.splitlines() == [f"spa: warning: static: scored with --params {moved}, not the parameters it "
                                        "was made with"]
    assert abs(own["mean"] - nominal["mean"]) > 1.0  # a marker 0.05 m off its nominal place is not scored as nominal


@pytest.mark.parametrize("sec", [-5, 10**12])
def test_a_sample_stamped_where_no_log_can_hold_it_is_rejected_and_not_copied(tmp_path, sec):
    """Another writer's log may stamp a sample at -5 s or 1e12 s: the estimators reject it as outside the
    log's span, and the output (which cannot hold such a time) leaves it out, with a warning each."""
    import json

    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as fh:
        writer = Writer(fh)
        writer.start()
        channel = writer.register_channel("/bench/pressure", "json", writer.register_schema("spa.Pressure",
                                                                                             "jsonschema", b"{}"))
        for k in range(400):
            stamp = {"sec": sec, "nsec": 0} if k == 100 else {"sec": 1 + k // 1000, "nsec": (k % 1000) * 10**6}
            message = {"timestamp": stamp, "chamber_pa": [2e5, 2.1e5, 1.9e5], "supply_pa": 4e5,
                       "atmosphere_pa": 101325.0}
            writer.add_message(channel, log_time=10**9 + k * 10**6, data=json.dumps(message).encode(),
                               publish_time=10**9 + k * 10**6)
        writer.finish()
    before = sha(path)
    out = tmp_path / "out.mcap"
    result = spa("smooth", path, "--method", "ekf", "-o", out)
    assert result.returncode == 0, result.stderr
    assert "1 outside the log's time span" in result.stderr
    assert "/bench/pressure: 1 samples stamped outside the times a log can hold are not copied" in result.stderr
    assert "Traceback" not in result.stderr and sha(path) == before
    assert len(logs.read_log(out).channels["/bench/pressure"]) == 399


def test_a_ragged_stiffness_table_is_one_line(tmp_path):
    params = tmp_path / "ragged.toml"
    params.write_text("[chamber]\nstiffness_pa = [[1.0, 2.0], [1.0, 2.0, 3.0], [1.0]]\n")
    refused(("simulate", "validation-sine", "--duration", 1, "--params", params, "-o", tmp_path / "o.mcap"), [params],
            "[chamber]: stiffness_pa must be 3 rows of 17 values (one per stiffness_strain), got rows of [2, 3, 1]")
