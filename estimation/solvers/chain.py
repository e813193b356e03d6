"""Gauss-Newton for the batch smoother on the chain's own structure: the same factors, linearised by
the same numba kernels, solved as a block-tridiagonal system.

Every factor of the batch graph joins at most two consecutive states ``S(k), S(k+1)`` and the IMU
mounting ``MOUNT`` (estimation/graph.py), so the normal equations are block tridiagonal (15 x 15
blocks) with a 3-column border. One Gauss-Newton step is then a block Cholesky sweep along the chain
and a 3 x 3 Schur complement for the mounting (O(n), 8 us a state), where GTSAM's multifrontal QR on
the same graph costs ~50 us a state and every CustomFactor callback another ~10 us (measured, see
docs/design-notes.md). The factors are the ones of estimation/factors.py:

- the hot kinds (the process factor, pressure, tilt, gyro) are evaluated here in bulk by the kernels
  their CustomFactors call (process_kernels.dynamics_residual / mechanics_residual, kernels.tilt,
  kernels.gyro; the process factor's linear rows and the pressure in closed form) with the same noise
  (``Context.noise``) and the same Huber weighting as GTSAM's ``noiseModel.Robust``;
- every other factor (the priors, the gamma and marker factors) is a GTSAM factor linearised by GTSAM.

tests/estimation/test_chain.py checks the assembled normal equations against GTSAM's ``linearize()``
of the same graph, and the solution and marginals against the GTSAM QR solver of estimation/smoother.py.

Conditioning: GTSAM's Cholesky reports this system indeterminate (smoother.py); the block Cholesky
here works on the same normal equations without a pivot threshold and, when a block is not positive
definite, the step is retried with Levenberg-Marquardt damping. The checks against QR above bound what
that costs in accuracy.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numba import njit

from estimation.factors import kernels
from estimation.factors import keys
from estimation.factors import process_kernels
from estimation.factors.custom import Context
from estimation.factors.keys import DIM, M_PER_UNIT, PA_PER_UNIT, RAD_PER_UNIT, RAD_S_PER_UNIT, W_TO_LENGTH_RATE
from models import orientation, system

_NM = 3  # the mounting's dimension


# --- the problem of one chunk in arrays ----------------------------------------------------------------


@dataclass
class Samples:
    """The samples of one sensor on the grid: interval ``k`` (m,), fraction ``tau`` (m,), values (m, d)."""

    k: np.ndarray
    tau: np.ndarray
    values: np.ndarray

    def within(self, lo: int, hi: int) -> "Samples":
        """The samples whose interval lies in [lo, hi - 1), re-indexed from lo."""
        a, b = np.searchsorted(self.k, lo), np.searchsorted(self.k, hi - 1)
        return Samples(self.k[a:b] - lo, self.tau[a:b], self.values[a:b])

    @classmethod
    def empty(cls, d: int) -> "Samples":
        return cls(np.zeros(0, np.int64), np.zeros(0), np.zeros((0, d)))


@dataclass
class Problem:
    """One chunk of the batch graph: states ``0 .. n-1``, the hot factors as arrays and the rest as GTSAM
    factors. Values are in graph units; ``u`` (n-1, 3) [m^2] or None (no valve record)."""

    ctx: Context
    n: int
    u: np.ndarray | None
    pressure: Samples  # values kPa (m, 3)
    tilt: Samples  # values: measured up vector (m, 3)
    gyro: Samples  # values: rad/s (m, 3)
    others: list  # GTSAM factors on S(lo + i) and MOUNT
    lo: int = 0  # the grid index of state 0 (the keys of ``others``)
    with_mount: bool = True
    huber_k: float = -1.0  # < 0: no robust loss

    def __post_init__(self):
        noise = self.ctx.noise
        # The linear walks of (p [no valve record only], w, b): phi and sigma per column of S.
        self.walk_phi = np.r_[np.ones(3), np.full(3, noise.disturbance_phi), np.ones(3)]
        self.walk_sig = np.r_[noise.process[:3], np.full(3, noise.disturbance), np.full(3, noise.bias_walk)]
        basis = np.empty((len(self.tilt.k), 2, 3))
        for i, up in enumerate(self.tilt.values):
            orientation.tangent_basis_t(up, basis[i])
        self.tilt_basis = basis
        self.other_keys = sorted({key for f in self.others for key in f.keys()})


@dataclass
class Normal:
    """The Gauss-Newton normal equations ``H dx = -g`` of a chunk: diagonal blocks D (n, 15, 15), blocks
    B (n-1, 15, 15) of ``H[k, k+1]``, the mounting border C (n, 15, 3) and M (3, 3), gradients g (n, 15)
    and gm (3,)."""

    d: np.ndarray
    b: np.ndarray
    c: np.ndarray
    m: np.ndarray
    g: np.ndarray
    gm: np.ndarray


# --- kernels -----------------------------------------------------------------------------------------


@njit(cache=True)
def _huber(r, huber_k):
    """GTSAM's Robust(Huber) on a whitened residual r: (the square root of its weight, its loss)."""
    e = np.sqrt(np.sum(r * r))
    if huber_k < 0.0 or e <= huber_k:
        return 1.0, 0.5 * e * e
    return np.sqrt(huber_k / e), huber_k * (e - 0.5 * huber_k)


@njit(cache=True)
def _add(k, r, j0, j1, jm, d, b, c, m, g, gm):
    """Add one whitened factor on S(k), S(k+1) (and MOUNT) to the normal equations: rows r (q,),
    Jacobians j0, j1 (q, 15), jm (q, 3). Columns that are zero in every row are skipped."""
    q = r.size
    a0 = np.empty(DIM, np.int64)
    a1 = np.empty(DIM, np.int64)
    n0 = n1 = 0
    for col in range(DIM):
        nz0 = nz1 = False
        for i in range(q):
            nz0 = nz0 or j0[i, col] != 0.0
            nz1 = nz1 or j1[i, col] != 0.0
        if nz0:
            a0[n0] = col
            n0 += 1
        if nz1:
            a1[n1] = col
            n1 += 1
    has_m = False
    for i in range(q):
        for col in range(_NM):
            has_m = has_m or jm[i, col] != 0.0
    for i in range(q):
        ri = r[i]
        for x in range(n0):
            ca = a0[x]
            va = j0[i, ca]
            g[k, ca] += va * ri
            for y in range(n0):
                d[k, ca, a0[y]] += va * j0[i, a0[y]]
            for y in range(n1):
                b[k, ca, a1[y]] += va * j1[i, a1[y]]
            if has_m:
                for y in range(_NM):
                    c[k, ca, y] += va * jm[i, y]
        for x in range(n1):
            ca = a1[x]
            va = j1[i, ca]
            g[k + 1, ca] += va * ri
            for y in range(n1):
                d[k + 1, ca, a1[y]] += va * j1[i, a1[y]]
            if has_m:
                for y in range(_NM):
                    c[k + 1, ca, y] += va * jm[i, y]
        if has_m:
            for x in range(_NM):
                gm[x] += jm[i, x] * ri
                for y in range(_NM):
                    m[x, y] += jm[i, x] * jm[i, y]


@njit(cache=True, inline="always")
def _add_pair(k, col0, col1, a0, a1, r, w, d, b, g):
    """Add one unwhitened row ``a0 S(k)[col0] + a1 S(k+1)[col1] = r`` of weight w (1 / sigma^2)."""
    d[k, col0, col0] += a0 * a0 * w
    b[k, col0, col1] += a0 * a1 * w
    d[k + 1, col1, col1] += a1 * a1 * w
    g[k, col0] += a0 * r * w
    g[k + 1, col1] += a1 * r * w


@njit(cache=True, nogil=True)
def _process(s, u, valve, dt, sig_dyn, walk_phi, walk_sig, kp_array, d, b, c, m, g, gm):
    """The process factors of every interval (dynamics, or mechanics and the pressure walk; the slow
    states): their error, and their part of the normal equations."""
    n = s.shape[0]
    err = 0.0
    rows = 9 if valve else 6
    jm = np.zeros((rows, _NM))
    r, hp0, hp1, hx0 = np.empty(rows), np.empty((rows, 3)), np.empty((rows, 3)), np.empty((rows, 9))
    j0, j1 = np.zeros((rows, DIM)), np.zeros((rows, DIM))
    first = 0 if valve else 3  # the rows' first column in S(k+1): p for the dynamics, l for the mechanics
    for k in range(n - 1):
        s0, s1 = s[k], s[k + 1]
        if valve:
            process_kernels.dynamics_residual(s0[0:3], s0[3:12], s1[0:3], s1[3:12], u[k], dt, system.SUBSTEPS,
                                              PA_PER_UNIT, M_PER_UNIT, W_TO_LENGTH_RATE, True, kp_array, r, hp0,
                                              hx0)
        else:
            process_kernels.mechanics_residual(s0[0:3], s1[0:3], s0[3:12], s1[3:12], dt, system.SUBSTEPS,
                                               PA_PER_UNIT, M_PER_UNIT, W_TO_LENGTH_RATE, True, kp_array, r,
                                               hp0, hp1, hx0)
        for i in range(rows):
            inv = 1.0 / sig_dyn[first + i]
            r[i] *= inv
            err += 0.5 * r[i] * r[i]
            for a in range(3):
                j0[i, a] = hp0[i, a] * inv
                if not valve:
                    j1[i, a] = hp1[i, a] * inv
            for a in range(9):
                j0[i, 3 + a] = hx0[i, a] * inv
            j1[i, first + i] = inv
        _add(k, r, j0, j1, jm, d, b, c, m, g, gm)
        # The walks: one row per column of S (p without a valve record, w, b), S(k+1) - phi S(k).
        for i in range(3 if valve else 0, 9):
            col = i if i < 3 else i + 6
            w = 1.0 / (walk_sig[i] * walk_sig[i])
            res = s1[col] - walk_phi[i] * s0[col]
            err += 0.5 * res * res * w
            _add_pair(k, col, col, -walk_phi[i], 1.0, res, w, d, b, g)
    return err


@njit(cache=True, nogil=True)
def _pressure(s, k_of, tau, z, sig, d, b, c, m, g, gm):
    """Pressure samples: ``(1 - tau) p(k) + tau p(k+1) - z`` per chamber (linear; added directly)."""
    err = 0.0
    w = 1.0 / (sig * sig)
    for i in range(k_of.size):
        k, t = k_of[i], tau[i]
        for ch in range(3):
            r = (1.0 - t) * s[k, ch] + t * s[k + 1, ch] - z[i, ch]
            err += 0.5 * r * r * w
            _add_pair(k, ch, ch, 1.0 - t, t, r, w, d, b, g)
    return err


@njit(cache=True, nogil=True)
def _imu(s, mount, k_of, tau, values, basis, tilt, dt, kappa_d_l, imu_r_tip, sig, huber_k, d, b, c, m, g, gm):
    """Tilt (``tilt``, values: measured up vectors, ``basis`` (m, 2, 3) their tangent bases) or gyro
    samples (values: rad/s; ``basis`` unused) with their Huber weight; the gyro bias is that of S(k)."""
    q = 2 if tilt else 3
    err = 0.0
    r, h0, h1, hm = np.empty(q), np.empty((q, DIM)), np.empty((q, DIM)), np.empty((q, _NM))
    w0, w1 = np.zeros((6, DIM)), np.zeros((6, DIM))
    inv = 1.0 / sig
    for i in range(k_of.size):
        k = k_of[i]
        kernels.hermite_weights(tau[i], dt, 3, 6, w0, w1)  # only the (l, l') columns are ever non-zero
        if tilt:
            kernels.tilt(s[k], s[k + 1], mount, w0[:3], w1[:3], kappa_d_l, imu_r_tip, RAD_PER_UNIT, basis[i],
                         values[i], r, h0, h1, hm)
        else:
            kernels.gyro(s[k], s[k + 1], s[k, 12:15], mount, w0, w1, kappa_d_l, imu_r_tip, RAD_S_PER_UNIT,
                         RAD_PER_UNIT, values[i], r, h0, h1, hm)
            for a in range(3):
                h0[a, 12 + a] += RAD_S_PER_UNIT
        for a in range(q):
            r[a] *= inv
        sw, loss = _huber(r, huber_k)
        err += loss
        scale = sw * inv
        for a in range(q):
            r[a] *= sw
            for col in range(DIM):
                h0[a, col] *= scale
                h1[a, col] *= scale
            for col in range(_NM):
                hm[a, col] *= scale
        _add(k, r, h0, h1, hm, d, b, c, m, g, gm)
    return err


@njit(cache=True)
def _lower_solve(l_mat, rhs):
    """``L^-1 rhs`` for lower-triangular L (p, p), rhs (p, q) (row by row: the inner loops are contiguous)."""
    p, q = rhs.shape
    out = rhs.copy()
    for i in range(p):
        for t in range(i):
            lit = l_mat[i, t]
            for j in range(q):
                out[i, j] -= lit * out[t, j]
        inv = 1.0 / l_mat[i, i]
        for j in range(q):
            out[i, j] *= inv
    return out


@njit(cache=True)
def _upper_solve(l_mat, rhs):
    """``L^-T rhs`` for lower-triangular L (p, p), rhs (p, q)."""
    p, q = rhs.shape
    out = rhs.copy()
    for i in range(p - 1, -1, -1):
        inv = 1.0 / l_mat[i, i]
        for j in range(q):
            out[i, j] *= inv
        for t in range(i):
            lit = l_mat[i, t]
            for j in range(q):
                out[t, j] -= lit * out[i, j]
    return out


@njit(cache=True)
def _cholesky(a):
    """Lower Cholesky factor of a (p, p); ``ok`` False if a is not numerically positive definite."""
    p = a.shape[0]
    l_mat = np.zeros((p, p))
    for j in range(p):
        acc = a[j, j]
        for t in range(j):
            acc -= l_mat[j, t] * l_mat[j, t]
        if not acc > 0.0:
            return l_mat, False
        l_mat[j, j] = np.sqrt(acc)
        for i in range(j + 1, p):
            acc = a[i, j]
            for t in range(j):
                acc -= l_mat[i, t] * l_mat[j, t]
            l_mat[i, j] = acc / l_mat[j, j]
    return l_mat, True


@njit(cache=True, nogil=True)
def _solve(d, b, c, m, g, gm, lam, with_mount):
    """Solve ``(H + lam I) dx = -g`` (with the mounting border) by block Cholesky along the chain.

    Returns ``ok`` (False if a block is not positive definite), dx (n, 15), dm (3,) and the factors
    for :func:`_covariance`: the blocks' Cholesky factors lf (n, 15, 15), ``e[k] = L[k+1, k]``
    (n-1, 15, 15), ``y[k] = (A^-1 C)[k]`` (n, 15, 3) and the inverse Schur complement of the mounting.
    """
    n = d.shape[0]
    nm = _NM if with_mount else 0
    lf = np.zeros((n, DIM, DIM))
    e = np.zeros((max(n - 1, 0), DIM, DIM))
    z = np.empty((n, DIM, 1 + nm))  # forward-substituted [-g | C]
    eye = np.eye(DIM)
    for k in range(n):
        a = d[k] + lam * eye
        rhs = np.empty((DIM, 1 + nm))
        rhs[:, 0] = -g[k]
        rhs[:, 1:] = c[k, :, :nm]
        if k > 0:
            a -= e[k - 1] @ e[k - 1].T
            rhs -= e[k - 1] @ z[k - 1]
        lk, ok = _cholesky(a)
        if not ok:
            return False, np.zeros((n, DIM)), np.zeros(_NM), lf, e, np.zeros((n, DIM, nm)), np.zeros((nm, nm))
        lf[k] = lk
        z[k] = _lower_solve(lk, rhs)
        if k < n - 1:
            e[k] = _lower_solve(lk, np.ascontiguousarray(b[k])).T
    sol = np.empty((n, DIM, 1 + nm))  # A^-1 [-g | C]
    sol[n - 1] = _upper_solve(lf[n - 1], z[n - 1])
    for k in range(n - 2, -1, -1):
        sol[k] = _upper_solve(lf[k], z[k] - np.ascontiguousarray(e[k].T) @ sol[k + 1])
    y = np.ascontiguousarray(sol[:, :, 1:])
    dm = np.zeros(_NM)
    s_inv = np.zeros((nm, nm))
    if with_mount:
        schur = m + lam * np.eye(_NM)
        rhs_m = -gm.copy()
        for k in range(n):
            ck = np.ascontiguousarray(c[k].T)
            schur -= ck @ y[k]
            rhs_m -= ck @ np.ascontiguousarray(sol[k, :, 0])
        s_inv = np.linalg.inv(schur)
        dm = s_inv @ rhs_m
    dx = np.empty((n, DIM))
    for k in range(n):
        dx[k] = sol[k, :, 0] - y[k] @ dm
    return True, dx, dm, lf, e, y, s_inv


@njit(cache=True)
def _sandwich(l_mat, mid):
    """``L^-T mid L^-1`` for lower-triangular L and symmetric mid (p, p)."""
    return _upper_solve(l_mat, np.ascontiguousarray(_upper_solve(l_mat, mid).T))


@njit(cache=True, nogil=True)
def _covariance(lf, e, y, s_inv, with_mount):
    """Marginal covariance (n, 15, 15) of each state from :func:`_solve`'s factors, the mounting
    marginalised: ``(A^-1)[k, k] + y[k] S^-1 y[k]^T``, with the diagonal blocks of A^-1 by the backward
    recursion ``P[k] = L_k^-T (I + L[k+1, k]^T P[k+1] L[k+1, k]) L_k^-1``."""
    n = lf.shape[0]
    cov = np.empty((n, DIM, DIM))
    cov[n - 1] = _sandwich(lf[n - 1], np.eye(DIM))
    for k in range(n - 2, -1, -1):
        ek = e[k]
        cov[k] = _sandwich(lf[k], np.eye(DIM) + ek.T @ cov[k + 1] @ ek)
    if with_mount:
        for k in range(n):
            cov[k] += y[k] @ s_inv @ y[k].T
    return cov


# --- Python side -------------------------------------------------------------------------------------


def _others_values(problem: Problem, s: np.ndarray, mount: np.ndarray) -> gtsam.Values:
    """The values the GTSAM-side factors need."""
    values = gtsam.Values()
    for key in problem.other_keys:
        values.insert(key, mount if key == keys.MOUNT else s[gtsam.Symbol(key).index() - problem.lo])
    return values


def linearize(problem: Problem, s: np.ndarray, mount: np.ndarray) -> tuple[float, Normal]:
    """The error and the normal equations at (s, mount)."""
    n = problem.n
    normal = Normal(np.zeros((n, DIM, DIM)), np.zeros((max(n - 1, 0), DIM, DIM)), np.zeros((n, DIM, _NM)),
                    np.zeros((_NM, _NM)), np.zeros((n, DIM)), np.zeros(_NM))
    p, ctx = problem, problem.ctx
    out = (normal.d, normal.b, normal.c, normal.m, normal.g, normal.gm)
    m_eff = mount if p.with_mount else np.zeros(_NM)
    u = p.u if p.u is not None else np.zeros((max(p.n - 1, 0), 3))
    err = _process(s, u, p.u is not None, ctx.dt_s, ctx.noise.process, p.walk_phi, p.walk_sig, ctx.process, *out)
    err += _pressure(s, p.pressure.k, p.pressure.tau, p.pressure.values, ctx.noise.pressure, *out)
    err += _imu(s, m_eff, p.tilt.k, p.tilt.tau, p.tilt.values, p.tilt_basis, True, ctx.dt_s, ctx.kappa_D_l,
                ctx.imu_R_tip, ctx.noise.tilt, p.huber_k, *out)
    err += _imu(s, m_eff, p.gyro.k, p.gyro.tau, p.gyro.values, p.tilt_basis, False, ctx.dt_s, ctx.kappa_D_l,
                ctx.imu_R_tip, ctx.noise.gyro, p.huber_k, *out)
    if p.others:
        graph = gtsam.NonlinearFactorGraph()
        for f in p.others:
            graph.add(f)
        values = _others_values(p, s, mount)
        err += graph.error(values)
        _add_gaussian(graph.linearize(values), p, normal)
    return float(err), normal


def _add_gaussian(lin: gtsam.GaussianFactorGraph, p: Problem, normal: Normal) -> None:
    """Add GTSAM-linearised factors (whitened Jacobians) on states and MOUNT to the normal equations."""
    for i in range(lin.size()):
        f = lin.at(i)
        a, rhs = f.jacobian()
        q = a.shape[0]
        j = {}
        col = 0
        for key in f.keys():
            dim = keys.DIM if key != keys.MOUNT else _NM
            j[key] = a[:, col:col + dim]
            col += dim
        state_keys = sorted(gtsam.Symbol(key).index() - p.lo for key in j if key != keys.MOUNT)
        k = state_keys[0] if state_keys else 0
        if len(state_keys) > 2 or (len(state_keys) == 2 and state_keys[1] != k + 1):
            raise ValueError("chain: a factor joins states that are not consecutive")
        k = min(k, p.n - 2) if p.n > 1 else 0
        j0 = np.zeros((q, DIM))
        j1 = np.zeros((q, DIM))
        for key, block in j.items():
            if key == keys.MOUNT:
                continue
            (j0 if gtsam.Symbol(key).index() - p.lo == k else j1)[:] = block
        jm = j.get(keys.MOUNT, np.zeros((q, _NM)))
        _add(k, np.ascontiguousarray(-rhs), j0, j1, np.ascontiguousarray(jm), normal.d, normal.b, normal.c,
             normal.m, normal.g, normal.gm)


class Damping:
    """The Levenberg-Marquardt schedule of both batch solvers (here and smoother.gauss_newton): Gauss-
    Newton steps while they lower the error; after a step that does not, ``lam I`` is added to the
    normal equations and grown tenfold per failure, and shrunk tenfold per success back to zero."""

    def __init__(self) -> None:
        self.lam = 0.0

    def accept(self) -> None:
        self.lam = self.lam / 10.0 if self.lam > 1e-6 else 0.0

    def reject(self) -> bool:
        """Grow the damping; False when it is hopeless (the caller stops)."""
        self.lam = max(self.lam * 10.0, 1e-3)
        return self.lam <= 1e8


def converged(err: float, new: float, relative_tolerance: float) -> bool:
    """An accepted step's error decrease is below ``relative_tolerance`` of the error."""
    return err - new <= relative_tolerance * max(err, 1e-12)


@dataclass
class ChainReport:
    iterations: int
    initial_error: float
    final_error: float


def gauss_newton(problem: Problem, s0: np.ndarray, mount0: np.ndarray, max_iterations: int,
                 relative_tolerance: float, covariance: bool):
    """Minimise the chunk's error from (s0, mount0) as estimation.solvers.smoother.gauss_newton does (the same
    stopping rule and damping). Returns (s, mount, cov (n, 15, 15) or None, ChainReport); the covariance
    is that of the last accepted step's linearisation, as the GTSAM solver's Bayes tree."""
    s, mount = np.array(s0, dtype=float), np.array(mount0, dtype=float)
    err0, normal = linearize(problem, s, mount)
    err, damping, it, factors = err0, Damping(), 0, None
    for it in range(1, max_iterations + 1):
        ok, dx, dm, *step_factors = _solve(normal.d, normal.b, normal.c, normal.m, normal.g, normal.gm,
                                           damping.lam, problem.with_mount)
        # The candidate is linearised at once: its error decides, and an accepted step needs it next.
        new, new_normal = linearize(problem, s + dx, mount + dm) if ok else (np.inf, None)
        if new <= err:
            done = converged(err, new, relative_tolerance)
            s, mount, err, normal = s + dx, mount + dm, new, new_normal
            factors = step_factors if damping.lam == 0.0 else None
            damping.accept()
            if done:
                break
        elif not damping.reject():
            break
    cov = None
    if covariance:
        if factors is None:  # the last step was damped: factorise at the solution
            ok, _, _, *factors = _solve(normal.d, normal.b, normal.c, normal.m, normal.g, normal.gm, 0.0,
                                        problem.with_mount)
            if not ok:
                raise np.linalg.LinAlgError("chain: the information matrix at the solution is not positive definite")
        cov = _covariance(*factors, problem.with_mount)
    return s, mount, cov, ChainReport(it, err0, err)
