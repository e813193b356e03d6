"""Chamber pressure and length dynamics (Eq. 14-18, 20-21), the stiffness curve S(eps) (Eq. 52) and the
static pressure-length map (Eq. 40-42).

All chamber arrays are (..., 3), the last axis the chamber; SI units, absolute pressures. The strain of
every chamber refers to the unactuated length ``geometry.l0_m`` of the segment's central axis (Sec. 4.2.2).
Errata (design.md 3.3): Eq. 17 is ``eps = (l - l0)/l0``; the last term of Eq. 20 is ``alpha p l'/l``.

The augmented stiffness ``S(eps) = sigma w_c / r_c`` (Eq. 52) makes the material force
``F_sigma = 2 pi r_c^2 S(eps)`` (Eq. 17), so that ``p - p_atm = 2 S(eps)`` at rest. Each chamber's curve is
the monotone cubic (PCHIP) through its table ``chamber.stiffness_pa[i]`` over ``chamber.stiffness_strain``,
continued linearly with the end slopes outside the table. :func:`stiffness_table_arrays` exposes the
piecewise polynomial; :func:`stiffness_kernel` evaluates it. Eq. 20-21 and Eq. 52 are numba kernels
(``*_kernel``, scalars of chamber i, the parameter record ``kp`` of models/kernel_params.py) run by the
estimator (models/system.py) and the twin; the numpy functions are elementwise wrappers over them.
"""

from __future__ import annotations

import functools

import numpy as np
from numba import njit

from models import kernel_params
from models.params import Chamber, Params

_INVERSE_MAX_STEPS = 50
_ROUNDING = 8.0 * np.finfo(float).eps  # Newton stops at the rounding level of the cubic's terms


def strain(l_m, l0_m) -> np.ndarray:
    """Strain ``eps = (l - l0) / l0`` [-] (Eq. 17 corrected); l_m [m] any shape, l0_m [m]."""
    return (np.asarray(l_m, dtype=float) - l0_m) / l0_m


def volume(l_m, chamber: Chamber) -> np.ndarray:
    """Cylinder volume ``V = pi r_c^2 l`` [m^3] (Eq. 15); l_m (..., 3) [m]."""
    return chamber.area_m2 * np.asarray(l_m, dtype=float)


# --- stiffness lookup (Eq. 52) ----------------------------------------------------------------------


@functools.lru_cache(maxsize=32)
def _table(chamber: Chamber) -> tuple[np.ndarray, np.ndarray]:
    from scipy.interpolate import PchipInterpolator

    eps = np.asarray(chamber.stiffness_strain, dtype=float)
    s_pa = np.asarray(chamber.stiffness_pa, dtype=float)
    n = eps.size
    spline = PchipInterpolator(eps, s_pa, axis=1, extrapolate=False)
    slope = spline.derivative()
    coefs = np.zeros((3, n + 1, 4))
    coefs[:, 1:n, :] = spline.c[::-1].transpose(2, 1, 0)  # scipy: (power high->low, segment, chamber)
    coefs[:, 0, 0], coefs[:, 0, 1] = s_pa[:, 0], slope(eps[0])
    coefs[:, n, 0], coefs[:, n, 1] = s_pa[:, -1], slope(eps[-1])
    eps.flags.writeable = False
    coefs.flags.writeable = False
    return eps, coefs


def stiffness_table_arrays(chamber: Chamber) -> tuple[np.ndarray, np.ndarray]:
    """The stiffness curves as a piecewise cubic: ``(breaks (n,), coefs (3, n+1, 4))``, read-only.

    For chamber i and strain e: ``j = searchsorted(breaks, e, side="right")`` (0..n), ``t = e -
    breaks[max(j-1, 0)]``, ``S = c0 + c1 t + c2 t^2 + c3 t^3`` with ``coefs[i, j] = (c0, c1, c2, c3)``
    [Pa, Pa, Pa, Pa]. Piece 0 and piece n are the linear continuations below and above the table; pieces
    1..n-1 are the PCHIP cubics on ``[breaks[j-1], breaks[j])``. Built once per Chamber (cached).
    """
    return _table(chamber)


@njit(cache=True, error_model="numpy", inline="always")
def stiffness_kernel(i, eps, kp):
    """``S(eps)`` [Pa] and ``dS/deps`` [Pa] of chamber i (Eq. 52): the piecewise cubic of
    :func:`stiffness_table_arrays` (``kp.stiffness_breaks``, ``kp.stiffness_coefs``) at strain eps [-]."""
    breaks = kp.stiffness_breaks
    j = 0
    while j < breaks.size and breaks[j] <= eps:
        j += 1
    t = eps - breaks[max(j - 1, 0)]
    c0, c1 = kp.stiffness_coefs[i, j, 0], kp.stiffness_coefs[i, j, 1]
    c2, c3 = kp.stiffness_coefs[i, j, 2], kp.stiffness_coefs[i, j, 3]
    return c0 + t * (c1 + t * (c2 + t * c3)), c1 + t * (2.0 * c2 + 3.0 * t * c3)


@functools.lru_cache(maxsize=16)
def _chamber_record(chamber: Chamber):
    return kernel_params.record(chamber=chamber)[0]


def stiffness_with_derivative(eps, chamber: Chamber) -> tuple[np.ndarray, np.ndarray]:
    """``S(eps)`` [Pa] and ``dS/deps`` [Pa] per chamber (Eq. 52, :func:`stiffness_kernel`); eps (..., 3),
    chamber i uses curve i."""
    return kernel_params.elementwise(stiffness_kernel, _chamber_record(chamber), eps, outputs=2, per_chamber=True)


def stiffness(eps, chamber: Chamber) -> np.ndarray:
    """Augmented stiffness ``S(eps)`` [Pa] per chamber (Eq. 52); eps (..., 3)."""
    return stiffness_with_derivative(eps, chamber)[0]


@njit(cache=True, error_model="numpy", inline="always")
def strain_from_stiffness_kernel(i, s_pa, kp):
    """The inverse of Eq. 52 (the lookup of Eq. 41) for chamber i: ``(eps [-], dS/deps [Pa])`` with
    ``S_i(eps) = s_pa`` [Pa], on the piecewise cubic of :func:`stiffness_kernel` (``kp`` as there).

    The piece is the one whose knot values ``S(breaks[k]) = coefs[i, k + 1, 0]`` bracket s_pa (S is strictly
    increasing: the table is checked strictly monotone and PCHIP preserves that). Exact on the linear
    continuations; on a cubic piece, Newton from the piece's start tangent inside the piece's bracket with a
    bisection fallback, down to the rounding level of the cubic's terms. A NaN s_pa gives NaN.
    """
    breaks, coefs = kp.stiffness_breaks, kp.stiffness_coefs
    n = breaks.size
    j = 0
    while j < n and coefs[i, j + 1, 0] <= s_pa:
        j += 1
    c0, c1, c2, c3 = coefs[i, j, 0], coefs[i, j, 1], coefs[i, j, 2], coefs[i, j, 3]
    anchor = breaks[max(j - 1, 0)]
    linear_t = (s_pa - c0) / (c1 if c1 > 0.0 else 1.0)  # exact on the linear pieces, the start on the cubic ones
    if j == 0 or j == n:
        return anchor + linear_t, c1
    lo, hi = 0.0, breaks[j] - breaks[j - 1]
    t = min(max(linear_t, lo), hi)
    for _ in range(_INVERSE_MAX_STEPS):
        residual = c0 + t * (c1 + t * (c2 + t * c3)) - s_pa
        scale = abs(c0) + abs(t * c1) + abs(t * t * c2) + abs(t * t * t * c3) + abs(s_pa)
        if abs(residual) <= _ROUNDING * scale:
            break
        if residual > 0.0:
            hi = t
        else:
            lo = t
        slope = c1 + t * (2.0 * c2 + 3.0 * t * c3)
        newton = t - residual / slope if slope > 0.0 else lo
        t = newton if lo < newton < hi else 0.5 * (lo + hi)
    return anchor + t, c1 + t * (2.0 * c2 + 3.0 * t * c3)


@njit(cache=True, error_model="numpy")
def _strain_rows(s, kp, out):
    for r in range(s.shape[0]):
        for i in range(3):
            out[r, i] = strain_from_stiffness_kernel(i, s[r, i], kp)[0]


def strain_from_stiffness(s_pa, chamber: Chamber) -> np.ndarray:
    """The inverse ``eps = S^-1(S)`` [-] per chamber (the lookup of Eq. 41, :func:`strain_from_stiffness_kernel`);
    s_pa (..., 3) [Pa]."""
    s = np.asarray(s_pa, dtype=float)
    shape = np.broadcast_shapes(s.shape, (3,))
    rows = np.ascontiguousarray(np.broadcast_to(s, shape).reshape(-1, 3))
    out = np.empty_like(rows)
    _strain_rows(rows, _chamber_record(chamber), out)
    return out.reshape(shape)


# --- dynamics: Eq. 20-21 ----------------------------------------------------------------------------


@njit(cache=True, error_model="numpy", inline="always")
def pressure_rate_kernel(i, p, l, v, mdot, kp):
    """Pressure rate of chamber i (Eq. 20 corrected) and its partial derivatives.

    ``p' = R T / (pi r_c^2 l) (alpha_in mdot_in - alpha_out mdot_out) - alpha p l' / l`` with the signed
    valve flow split as ``mdot_in = max(mdot, 0)``, ``mdot_out = max(-mdot, 0)`` (the paper's split, kept
    exact: the heat coefficient switches at ``mdot = 0``, so ``dp'/dmdot`` jumps there from alpha_out to
    alpha_in; at ``mdot = 0`` the inflow side's value is returned).
    p [Pa], l [m], v = l' [m/s], mdot [kg/s] signed into the chamber. Returns (p' [Pa/s], dp'/dp [1/s],
    dp'/dl [Pa/(s m)], dp'/dl' [Pa/m], dp'/dmdot [Pa/kg]).
    """
    heat = kp.alpha_in if mdot >= 0.0 else kp.alpha_out
    flow_term = kp.rt_over_area[i] * heat * mdot / l
    pdot = flow_term - kp.alpha * p * v / l
    return pdot, -kp.alpha * v / l, -pdot / l, -kp.alpha * p / l, kp.rt_over_area[i] * heat / l


@njit(cache=True, error_model="numpy", inline="always")
def net_force_kernel(i, p, l, v, kp):
    """Net force on chamber i along its axis [N] (Eq. 16-18 in Eq. 21), ``pi r_c^2 (p - p_atm) - 2 pi r_c^2
    S(eps) - D l'`` with ``eps = (l - l0)/l0``; returns (force [N], S [Pa], dS/deps [Pa])."""
    l0, area = kp.l0_m, kp.area_m2[i]
    s, s_d_eps = stiffness_kernel(i, (l - l0) / l0, kp)
    return area * (p - kp.atmosphere_pa) - 2.0 * area * s - kp.damping_ns_m[i] * v, s, s_d_eps


@njit(cache=True, error_model="numpy", inline="always")
def length_acceleration_kernel(i, p, l, v, kp):
    """Length acceleration of chamber i (Eq. 21), ``l'' = F / M`` with F of :func:`net_force_kernel`.

    p [Pa], l [m], v = l' [m/s]. Returns (l'' [m/s^2], dl''/dp [m/(s^2 Pa)], dl''/dl [1/s^2], dl''/dl' [1/s]).
    """
    area, mass, damping = kp.area_m2[i], kp.mass_kg[i], kp.damping_ns_m[i]
    force, _, s_d_eps = net_force_kernel(i, p, l, v, kp)
    return force / mass, area / mass, -2.0 * area * s_d_eps / (kp.l0_m * mass), -damping / mass


def pressure_rate_with_jacobian(p_pa, l_m, ldot_m_s, mdot_in_kg_s, params: Params):
    """Chamber pressure rate (Eq. 20 corrected, :func:`pressure_rate_kernel`) and its partial derivatives,
    all (..., 3): (p' [Pa/s], dp'/dp [1/s], dp'/dl [Pa/(s m)], dp'/dl' [Pa/m], dp'/dmdot [Pa/kg]).

    p_pa [Pa], l_m [m], ldot_m_s [m/s], mdot_in_kg_s [kg/s] signed into the chamber.
    """
    return kernel_params.elementwise(pressure_rate_kernel, kernel_params.from_params(params)[0], p_pa, l_m,
                                     ldot_m_s, mdot_in_kg_s, outputs=5, per_chamber=True)


def pressure_rate(p_pa, l_m, ldot_m_s, mdot_in_kg_s, params: Params) -> np.ndarray:
    """Chamber pressure rate p' [Pa/s] (Eq. 20 corrected), (..., 3); see :func:`pressure_rate_with_jacobian`."""
    return pressure_rate_with_jacobian(p_pa, l_m, ldot_m_s, mdot_in_kg_s, params)[0]


def length_acceleration_with_jacobian(p_pa, l_m, ldot_m_s, params: Params):
    """Chamber length acceleration (Eq. 21 through Eq. 16-18, :func:`length_acceleration_kernel`) and its
    partials, all (..., 3): ``l'' = (pi r_c^2 (p - p_atm) - 2 pi r_c^2 S(eps) - D l') / M``.

    Returns (l'' [m/s^2], dl''/dp [m/(s^2 Pa)], dl''/dl [1/s^2], dl''/dl' [1/s]).
    """
    return kernel_params.elementwise(length_acceleration_kernel, kernel_params.from_params(params)[0], p_pa, l_m,
                                     ldot_m_s, outputs=4, per_chamber=True)


def length_acceleration(p_pa, l_m, ldot_m_s, params: Params) -> np.ndarray:
    """Chamber length acceleration l'' [m/s^2] (Eq. 21), (..., 3); see :func:`length_acceleration_with_jacobian`."""
    return length_acceleration_with_jacobian(p_pa, l_m, ldot_m_s, params)[0]


def static_length(p_pa, params: Params) -> np.ndarray:
    """Chamber length at rest for absolute pressure p_pa (..., 3) [Pa] (Eq. 40-42): [m], (..., 3).

    ``F_p = F_sigma`` gives ``S(eps) = (p - p_atm) / 2`` (Eq. 52), so ``l = (1 + S^-1((p - p_atm)/2)) l0``.
    """
    p_gauge = np.asarray(p_pa, dtype=float) - params.gas.atmosphere_pa
    return (1.0 + strain_from_stiffness(0.5 * p_gauge, params.chamber)) * params.geometry.l0_m


@njit(cache=True, error_model="numpy")
def _static_pressure_rows(l, ldot, kp, out_p, out_rate):
    for n in range(l.shape[0]):
        for i in range(3):
            s_pa, s_d_eps = stiffness_kernel(i, (l[n, i] - kp.l0_m) / kp.l0_m, kp)
            out_p[n, i] = kp.atmosphere_pa + 2.0 * s_pa
            out_rate[n, i] = 2.0 * s_d_eps / kp.l0_m * ldot[n, i]


def static_pressure_with_rate(length_m, length_rate_m_s, params: Params) -> tuple[np.ndarray, np.ndarray]:
    """Pressure [Pa] that holds ``length_m`` (..., 3) [m] at rest, ``p_atm + 2 S(eps)`` (Eq. 52 at rest, the
    inverse of :func:`static_length`), and its rate [Pa/s] for the length rate ``length_rate_m_s`` [m/s]
    (``2 S'(eps) l' / l0``): the feedforward of a length controller."""
    l, ldot = np.broadcast_arrays(np.asarray(length_m, dtype=float), np.asarray(length_rate_m_s, dtype=float))
    rows_l, rows_ldot = np.ascontiguousarray(l.reshape(-1, 3)), np.ascontiguousarray(ldot.reshape(-1, 3))
    p, rate = np.empty_like(rows_l), np.empty_like(rows_l)
    _static_pressure_rows(rows_l, rows_ldot, kernel_params.from_params(params)[0], p, rate)
    return p.reshape(l.shape), rate.reshape(l.shape)
