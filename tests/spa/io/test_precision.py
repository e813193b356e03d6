"""Numbers are written with the precision their source has (codec.written): the texts, the values read back,
the smaller file; a log written at full precision (as before) reads as it did."""

from __future__ import annotations

import json

import numpy as np
from mcap.reader import make_reader

from models.series import Series
from spa import io
from spa.io import codec


def _log(tmp_path, name: str) -> tuple:
    rng = np.random.default_rng(3)
    t = np.arange(500) * 1e-3
    pressure = Series(t, t, {"chamber_pa": 2e5 + 700.0 * rng.standard_normal((500, 3)),
                             "supply_pa": np.full(500, 4.0e5 + 1 / 3), "atmosphere_pa": np.full(500, 101325.123456)})
    marker = Series(t, t + 0.008, {f"position_m.{a}": 0.1 * rng.standard_normal(500) for a in "xyz"})
    path = tmp_path / name
    io.write_log(path, [io.Channel("/bench/pressure", "spa.Pressure", pressure),
                        io.Channel("/camera/marker", "spa.MarkerPosition", marker)])
    return path, pressure, marker


def _decimals(number) -> int:
    text = repr(float(number))
    assert "e" not in text, text
    return len(text.split(".")[1].rstrip("0"))


def test_pressures_to_0_01_pa_and_positions_to_1_nm(tmp_path):
    path, pressure, marker = _log(tmp_path, "rounded.mcap")
    with open(path, "rb") as fh:
        messages = {c.topic: json.loads(m.data) for _, c, m in make_reader(fh).iter_messages()}
    assert max(map(_decimals, messages["/bench/pressure"]["chamber_pa"])) <= 2
    assert messages["/bench/pressure"]["atmosphere_pa"] == 101325.12
    assert max(_decimals(v) for v in messages["/camera/marker"]["position_m"].values()) <= 9
    log = io.read_log(path)
    got = log.channels["/bench/pressure"].fields["chamber_pa"]
    np.testing.assert_array_equal(got, np.round(pressure.fields["chamber_pa"], 2))
    assert np.max(np.abs(got - pressure.fields["chamber_pa"])) <= 0.005
    position = log.channels["/camera/marker"].vector("position_m")
    assert np.max(np.abs(position - marker.vector("position_m"))) <= 5e-10


def test_covariances_as_float32_and_status_as_it_is():
    cov = np.array([[1.0 / 3.0, 2.5e-7, np.nan]])
    assert codec.written("covariance", cov).dtype == np.float32
    status = np.array([1.0 / 3.0])
    assert codec.written("status", status) is status
    assert codec.written("reference", status) is status
    np.testing.assert_array_equal(codec.written("input_m2", np.array([1.2345678901234567e-8])), [1.2345679e-8])
    np.testing.assert_array_equal(codec.written("voltage_v", np.array([1.23456789])), [1.234568])
    np.testing.assert_array_equal(codec.written("orientation", np.array([0.12345678912345])), [0.123456789])


def test_the_rounded_log_is_smaller_and_a_full_precision_log_reads_as_before(tmp_path, monkeypatch):
    rounded, _, _ = _log(tmp_path, "rounded.mcap")
    monkeypatch.setattr(codec, "written", lambda name, values: values)  # the writer before: 17 digits
    full, pressure, marker = _log(tmp_path, "full.mcap")
    monkeypatch.undo()
    assert rounded.stat().st_size < 0.8 * full.stat().st_size
    log = io.read_log(full)
    np.testing.assert_array_equal(log.channels["/bench/pressure"].fields["chamber_pa"], pressure.fields["chamber_pa"])
    np.testing.assert_array_equal(log.channels["/camera/marker"].vector("position_m"), marker.vector("position_m"))
