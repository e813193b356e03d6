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

Eq. 18's mass and damping are matrices (:func:`mode_matrices`): the paper's one M and D per chamber
(``[chamber] dynamics = "lumped"``, diagonal) or one mass and damping per mode, the axial (common-mode
extension) and the two bending modes (``"modal"``); :func:`length_acceleration_kernel` takes the three
chambers at once.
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
def spring_rate_kernel(area_m2, s_d_eps_pa, l0_m):
    """The spring rate of a chamber's material force, ``dF_sigma/dl = 2 A S'(eps) / l0`` [N/m] (Eq. 17 with
    Eq. 52: ``F_sigma = 2 A S(eps)``, ``eps = (l - l0)/l0``). area_m2 [m^2], s_d_eps_pa = dS/deps [Pa],
    l0_m [m]: scalars in numba, or numpy arrays (broadcast) from Python."""
    return 2.0 * area_m2 * s_d_eps_pa / l0_m


@njit(cache=True, error_model="numpy", inline="always")
def net_force_kernel(i, p, l, kp):
    """The pressure force minus the material force of chamber i along its axis (Eq. 16-17 in Eq. 18),
    ``f = pi r_c^2 (p - p_atm) - 2 pi r_c^2 S(eps)``, ``eps = (l - l0)/l0``: p [Pa], l [m]. Returns (f [N],
    the spring rate ``-df/dl`` [N/m] of :func:`spring_rate_kernel`). The damping is the mass's
    (:func:`length_acceleration_kernel`)."""
    l0, area = kp.l0_m, kp.area_m2[i]
    s, s_d_eps = stiffness_kernel(i, (l - l0) / l0, kp)
    return area * (p - kp.atmosphere_pa) - 2.0 * area * s, spring_rate_kernel(area, s_d_eps, l0)


def modal_basis() -> np.ndarray:
    """``Phi`` (3, 3), orthonormal columns: the axial mode (1, 1, 1)/sqrt3 (common-mode extension) and two
    bending modes (2, -1, -1)/sqrt6, (0, 1, -1)/sqrt2 (any orthonormal pair of the plane orthogonal to the
    axial mode gives the same matrices: the two bending modes share one mass and damping)."""
    return np.column_stack([np.ones(3) / np.sqrt(3.0), np.array([2.0, -1.0, -1.0]) / np.sqrt(6.0),
                            np.array([0.0, 1.0, -1.0]) / np.sqrt(2.0)])


def mode_matrices(chamber_params: Chamber) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mass of Eq. 18 as a matrix ``M`` [kg], its inverse [1/kg] and the damping ``D`` [N s/m], all (3, 3)
    symmetric, for ``chamber.dynamics``: "lumped", ``diag(mass_kg)``, ``diag(damping_ns_m)`` (the paper's one
    M and D per chamber); "modal", ``Phi diag(m) Phi'`` and ``Phi diag(d) Phi'`` with ``m = (axial_mass_kg,
    bending_mass_kg, bending_mass_kg)``, d likewise, Phi of :func:`modal_basis`. The lumped model with equal
    masses and dampings is the modal one with ``m_axial = m_bending``, ``d_axial = d_bending``."""
    ch = chamber_params
    if ch.dynamics == "modal":
        phi = modal_basis()
        m = np.array([ch.axial_mass_kg, ch.bending_mass_kg, ch.bending_mass_kg])
        d = np.array([ch.axial_damping_ns_m, ch.bending_damping_ns_m, ch.bending_damping_ns_m])
        return (phi * m) @ phi.T, (phi / m) @ phi.T, (phi * d) @ phi.T
    m, d = np.asarray(ch.mass_kg, dtype=float), np.asarray(ch.damping_ns_m, dtype=float)
    return np.diag(m), np.diag(1.0 / m), np.diag(d)


@njit(cache=True, error_model="numpy")
def length_acceleration_kernel(p, l, v, extra_n, kp, acc, d_p, d_l, d_v):
    """Length accelerations of the three chambers (Eq. 18/21) with the mass and damping as matrices:
    ``l'' = M^-1 (f + extra - D l')``, f (3,) the net forces of :func:`net_force_kernel`.

    ``M^-1 = kp.inverse_mass_1_kg`` and ``D = kp.damping_matrix_ns_m`` (3, 3) of :func:`mode_matrices`: diagonal
    for the lumped model (each chamber its own Eq. 18), ``Phi diag(1/m) Phi'`` and ``Phi diag(d) Phi'`` for
    the modal one (axial and bending modes apart). p (3,) [Pa], l (3,) [m], v = l' (3,) [m/s], extra_n (3,)
    [N] forces the model does not have (the twin's coupling, hysteresis, tip weight; zeros for the
    estimator). Fills acc (3,) [m/s^2] and the partials (3, 3): ``d_p = M^-1 diag(A)`` [m/(s^2 Pa)],
    ``d_l = -M^-1 diag(k)`` [1/s^2] (k the spring rates), ``d_v = -M^-1 D`` [1/s]; ``dl''/d extra = M^-1``.
    """
    minv, damp = kp.inverse_mass_1_kg, kp.damping_matrix_ns_m
    f0, k0 = net_force_kernel(0, p[0], l[0], kp)
    f1, k1 = net_force_kernel(1, p[1], l[1], kp)
    f2, k2 = net_force_kernel(2, p[2], l[2], kp)
    r0 = f0 + extra_n[0] - (damp[0, 0] * v[0] + damp[0, 1] * v[1] + damp[0, 2] * v[2])
    r1 = f1 + extra_n[1] - (damp[1, 0] * v[0] + damp[1, 1] * v[1] + damp[1, 2] * v[2])
    r2 = f2 + extra_n[2] - (damp[2, 0] * v[0] + damp[2, 1] * v[1] + damp[2, 2] * v[2])
    for a in range(3):
        m0, m1, m2 = minv[a, 0], minv[a, 1], minv[a, 2]
        acc[a] = m0 * r0 + m1 * r1 + m2 * r2
        d_p[a, 0], d_p[a, 1], d_p[a, 2] = m0 * kp.area_m2[0], m1 * kp.area_m2[1], m2 * kp.area_m2[2]
        d_l[a, 0], d_l[a, 1], d_l[a, 2] = -m0 * k0, -m1 * k1, -m2 * k2
        for b in range(3):
            d_v[a, b] = -(m0 * damp[0, b] + m1 * damp[1, b] + m2 * damp[2, b])


@njit(cache=True, error_model="numpy")
def _acceleration_rows(p, l, v, kp, acc, d_p, d_l, d_v):
    zero = np.zeros(3)
    for r in range(p.shape[0]):
        length_acceleration_kernel(p[r], l[r], v[r], zero, kp, acc[r], d_p[r], d_l[r], d_v[r])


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
    """Chamber length accelerations (Eq. 18/21 through Eq. 16-17, :func:`length_acceleration_kernel`) and
    their partials: ``l'' = M^-1 (pi r_c^2 (p - p_atm) - 2 pi r_c^2 S(eps) - D l')`` (M, D of
    :func:`mode_matrices`). p_pa, l_m, ldot_m_s (..., 3), leading axes broadcast.

    Returns (l'' (..., 3) [m/s^2], dl''/dp (..., 3, 3) [m/(s^2 Pa)], dl''/dl [1/s^2], dl''/dl' [1/s]), row a
    the chamber accelerated, column b the chamber varied (diagonal for the lumped model).
    """
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (p_pa, l_m, ldot_m_s)))
    lead = arrays[0].shape[:-1]
    p, l, v = (np.ascontiguousarray(a.reshape(-1, 3)) for a in arrays)
    acc, d_p, d_l, d_v = np.empty_like(p), np.empty(p.shape + (3,)), np.empty(p.shape + (3,)), np.empty(p.shape + (3,))
    _acceleration_rows(p, l, v, kernel_params.from_params(params)[0], acc, d_p, d_l, d_v)
    return acc.reshape(lead + (3,)), d_p.reshape(lead + (3, 3)), d_l.reshape(lead + (3, 3)), d_v.reshape(lead + (3, 3))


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
