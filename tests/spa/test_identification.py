"""spa/identification.py without the CLI: the commented parameters TOML and applying identified values."""

import tomllib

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
