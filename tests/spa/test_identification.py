"""spa/identification.py without the CLI: the commented parameters TOML and applying identified values."""

import dataclasses
import tomllib

import numpy as np
import pytest

from estimation.identify.result import Identified
from models import params
from spa import identification
from spa.pipeline import UsageError

NOMINAL = params.default()


def test_the_toml_has_every_key_and_marks_what_was_identified():
    table = [[v * 1.01 for v in row] for row in NOMINAL.chamber.stiffness_pa]
    found = [Identified("geometry.l0_m", 0.1412, 7e-5, "holds, camera"),
             Identified("chamber.stiffness_pa", table, [[1.0] * len(table[0])] * 3, "holds, PCHIP"),
             Identified("sensors.imu.latency_s", 0.02, None, "a nested key")]
    new = identification.apply(NOMINAL, found)
    text = identification.params_toml(new, found, ["header line"])
    assert params.from_dict(tomllib.loads(text)) == new  # complete and exact (repr floats)
    assert tomllib.loads(text).keys() == NOMINAL.to_dict().keys()
    lines = text.splitlines()
    assert lines[0] == "# header line"
    assert "l0_m = 0.1412  # identified: holds, camera; std 7e-05" in lines
    assert "stiffness_pa = [  # identified: holds, PCHIP" in lines
    assert "latency_s = 0.02  # identified: a nested key; std n/a" in lines
    assert new.geometry.l0_m == 0.1412 and new.sensors.imu.latency_s == 0.02


def test_an_identified_value_is_validated():
    bad = [[-v for v in row] for row in NOMINAL.chamber.stiffness_pa]
    with pytest.raises(params.ParamError, match="stiffness_pa must increase"):
        identification.apply(NOMINAL, [Identified("chamber.stiffness_pa", bad, None, "x")])


@pytest.mark.parametrize("text, message", [("", "--what: empty"), ("mounting,speed", "unknown 'speed'")])
def test_what_is_checked(text, message):
    with pytest.raises(UsageError, match=message):
        identification.parse_what(text)
    assert identification.parse_what("geometry, mounting,geometry") == ("geometry", "mounting")


def test_an_unknown_what_is_refused_by_the_api_too(tmp_path):
    with pytest.raises(UsageError, match="--what: unknown speed"):
        identification.identify(tmp_path / "missing.mcap", tmp_path / "p.toml", what=("mounting", "speed"))


def test_truth_comparison_in_the_keys_units():
    """Lengths in mm, angles in deg, the stiffness in % of the truth at the knots eps > 0."""
    from spa.report.identification import comparison

    table = tuple(tuple(1.01 * v for v in row) for row in NOMINAL.chamber.stiffness_pa)
    new = NOMINAL.replace(geometry=dataclasses.replace(NOMINAL.geometry, l0_m=NOMINAL.geometry.l0_m + 1e-4,
                                                       imu_mounting_rpy_deg=(1.02, -0.5, 30.0)),
                          chamber=dataclasses.replace(NOMINAL.chamber, stiffness_pa=table))
    found = [Identified(k, 0.0, None, "x") for k in ("geometry.l0_m", "geometry.imu_mounting_rpy_deg",
                                                     "chamber.stiffness_pa")]
    out = comparison(new, found, NOMINAL)
    assert out["l0_m [mm]"] == pytest.approx(0.1)
    np.testing.assert_allclose(out["imu_mounting_rpy_deg [deg]"], [0.02, 0.0, 0.0], atol=1e-9)
    on = np.asarray(NOMINAL.chamber.stiffness_strain) > 0
    np.testing.assert_allclose(out["stiffness_error_pct_of_truth"], np.ones((3, on.sum())), atol=1e-3)
