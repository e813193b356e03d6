"""models/body.py: the chambers' coupling through the body against the potential it comes from."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from models import body, params, pcc

ROOT = Path(__file__).resolve().parents[2]
K_C = 60.0  # N/m


def potential(l_m, k_c=K_C):
    """``U_c = k_c/2 sum_{i<j} (l_i - l_j)^2`` [J], written out pair by pair (the oracle)."""
    return 0.5 * k_c * ((l_m[0] - l_m[1]) ** 2 + (l_m[0] - l_m[2]) ** 2 + (l_m[1] - l_m[2]) ** 2)


def lengths(rng):
    return 0.145 + 0.01 * rng.standard_normal(3)


def test_the_force_is_minus_the_gradient_of_the_potential():
    rng, h = np.random.default_rng(3), 1e-6
    for _ in range(5):
        l_m, out = lengths(rng), np.empty(3)
        body.coupling_force_kernel(l_m, K_C, out)
        grad = np.array([(potential(l_m + h * e) - potential(l_m - h * e)) / (2 * h) for e in np.eye(3)])
        np.testing.assert_allclose(out, -grad, rtol=1e-7, atol=1e-9)
        assert abs(out.sum()) < 1e-12  # internal forces: no net force on the segment


def test_forces_on_rows_are_the_kernel_row_by_row():
    l_m = np.stack([lengths(np.random.default_rng(s)) for s in range(4)])
    out = body.coupling_forces(l_m, K_C)
    for row, f in zip(l_m, out, strict=True):
        one = np.empty(3)
        body.coupling_force_kernel(row, K_C, one)
        np.testing.assert_array_equal(f, one)


def test_the_hessian_in_lengths_and_in_q_is_the_potential_s():
    rng, h = np.random.default_rng(4), 1e-4
    a = pcc.length_matrix(params.default().geometry)
    q0 = pcc.q_from_lengths(lengths(rng), params.default().geometry)
    numeric = np.empty((3, 3))
    for i, ei in enumerate(np.eye(3) * h):
        for j, ej in enumerate(np.eye(3) * h):
            numeric[i, j] = (potential(a @ (q0 + ei + ej)) - potential(a @ (q0 + ei - ej))
                             - potential(a @ (q0 - ei + ej)) + potential(a @ (q0 - ei - ej))) / (4 * h * h)
    np.testing.assert_allclose(body.coupling_hessian(a, K_C), numeric, rtol=1e-6, atol=1e-6 * K_C)
    # in the lengths (A = I) it is minus the force's Jacobian
    l_m, step = lengths(rng), 1e-6
    jac = np.empty((3, 3))
    for j, e in enumerate(np.eye(3) * step):
        plus, minus = np.empty(3), np.empty(3)
        body.coupling_force_kernel(l_m + e, K_C, plus)
        body.coupling_force_kernel(l_m - e, K_C, minus)
        jac[:, j] = (plus - minus) / (2 * step)
    np.testing.assert_allclose(body.coupling_hessian(np.eye(3), K_C), -jac, rtol=1e-7, atol=1e-7)


def test_the_twin_and_the_identification_hold_no_copy_of_the_coupling():
    """One source per equation: the PCC twin's force, the rod's rest-shape Hessian and the statics fit's
    Newton step all call models/body.py (each had its own formula until session 6)."""
    own_formula = re.compile(r"coupling_n_m \* \(|np\.ones\(\(3, 3\)\) - 3\.0 \* np\.eye\(3\)|for i, j in \(\(0, 1\)")
    for path in ("models/twin/bench.py", "models/twin/cosserat.py", "estimation/identify/statics.py"):
        source = (ROOT / path).read_text(encoding="utf-8")
        assert "body.coupling_" in source, path
        assert not own_formula.search(source), f"{path}: {own_formula.search(source).group(0)!r}"
