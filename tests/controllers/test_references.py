"""The paper's references read from the closed-loop scenarios, mapped by Eq. 13, clipped once."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from controllers import references
from models import chamber, pcc
from models.params import default
from models.twin import scenarios


def test_table2_pressure_schedule():
    ref = references.Reference(scenarios.load("pressure-steps"), default())
    assert ref.kind == "pressure" and ref.channels == ("p1", "p2", "p3")
    assert list(ref.step_times()) == [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0]
    sp = ref(np.array([1.0, 6.0, 11.0, 16.0, 21.0, 26.0, 31.0, 36.0]))
    assert sp.value[:, 0] == pytest.approx([1.8e5, 2.15e5, 1.8e5, 2.5e5, 1.8e5, 2.15e5, 2.5e5, 1.8e5])
    assert np.all(sp.rate == 0.0) and not sp.clipped.any() and sp.unit == "Pa"
    np.testing.assert_array_equal(sp.feedforward_pa, sp.value)


def test_length_steps_carry_their_static_pressure():
    params = default()
    ref = references.Reference(scenarios.load("length-steps"), params)
    sp = ref(np.array([10.0, 30.0]))
    assert sp.value[:, 0] == pytest.approx([0.144, 0.151])
    # the feedforward holds the length at rest: static_length inverts it
    np.testing.assert_allclose(chamber.static_length(sp.feedforward_pa, params), sp.value, atol=1e-12)
    assert 1.7e5 < sp.feedforward_pa[0, 0] < 1.9e5 and 2.4e5 < sp.feedforward_pa[1, 0] < 2.6e5


def test_pcc_steps_map_by_eq13():
    params = default()
    ref = references.Reference(scenarios.load("pcc-steps"), params)
    sp = ref(np.array([2.0, 10.0, 62.0]))  # straight; theta 15 phi 30; theta 25 phi 60
    expected_q = np.array([[0.15, 0.0, 0.0],
                           [0.15, *np.deg2rad(15.0) * np.array([np.cos(np.pi / 6), np.sin(np.pi / 6)])],
                           [0.15, *np.deg2rad(25.0) * np.array([np.cos(np.pi / 3), np.sin(np.pi / 3)])]])
    np.testing.assert_allclose(sp.value, pcc.lengths_from_q(expected_q, params.geometry), atol=1e-15)
    np.testing.assert_allclose(pcc.q_from_lengths(sp.value, params.geometry), expected_q, atol=1e-12)
    assert 9.0 in ref.step_times() and 53.0 in ref.step_times()


def test_circle_rate_and_clip_warns_once():
    params = default()
    ref = references.Reference(scenarios.load("circle-T5"), params)
    t = np.arange(5.0, 10.0, 1e-3)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sp = ref(t)
        ref(t)
    assert len(caught) == 1 and "clipped" in str(caught[0].message)
    lo, hi = references.reachable_lengths(params)
    assert sp.clipped.any()  # l_a = 0.1402 m with theta 25 deg needs l < l0 on one side (no vacuum)
    assert np.all(sp.value >= lo - 1e-15) and np.all(sp.value <= hi + 1e-15)
    assert np.all(sp.feedforward_pa >= params.gas.atmosphere_pa - 1e-6)
    # the rate of the unclipped set points is the time derivative of the set points
    free = ~(sp.clipped[:-2] | sp.clipped[1:-1] | sp.clipped[2:])
    numeric = (sp.value[2:] - sp.value[:-2]) / 2e-3
    np.testing.assert_allclose(sp.rate[1:-1][free], numeric[free], atol=1e-6)
    np.testing.assert_allclose(sp.feedforward_rate_pa_s[1:-1][free],
                               ((sp.feedforward_pa[2:] - sp.feedforward_pa[:-2]) / 2e-3)[free], rtol=2e-3, atol=1.0)
    assert np.all(sp.rate[sp.clipped] == 0.0)


def test_open_loop_scenario_is_refused():
    with pytest.raises(scenarios.ScenarioError, match="not closed-loop"):
        references.Reference(scenarios.load("validation-sine"), default())
