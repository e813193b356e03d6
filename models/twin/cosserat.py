"""Cosserat-rod mechanics for the twin's truth (``[twin] mechanics = "cosserat"``), on PyElastica.

The actuator's backbone is a Cosserat rod (PyElastica's ``CosseratRod``: stretch, shear, bending and twist,
with mass and rotary inertia), upright along z from a clamped base at the origin of (CF)0, under gravity,
with the end plate (``[twin] end_effector_mass_kg``) on its last node. The chamber pressures drive it through
its rest (intrinsic) strain; the pneumatics of Eq. 1-17 stay in the twin's numba loop (models/twin/bench.py),
which takes the lengths of the rod's chamber lines back into the chamber volumes (Eq. 15) every tick.

Drive. Each chamber's pressure gives its free strain ``eps_i*`` by ``S(eps_i*) = (p_i - p_atm) / 2`` (Eq. 52 at
rest: ``models.chamber.strain_from_stiffness_kernel``, the static model's inverse), so the
free lengths ``l_i* = l0 (1 + eps_i*)``. About them the chambers' elastic energy is, to second order,
``1/2 sum_i k_i (l_i - l_i*)^2`` with ``k_i = 2 pi r_c^2 S'(eps_i*) / l0`` (Eq. 16-17), and the body's coupling
adds ``k_c/2 sum_{i<j} (l_i - l_j)^2`` (the PCC twin's ``coupling_n_m``). With ``l = A q`` (Eq. 13) this is
``1/2 (A q - l*)' K (A q - l*) + 1/2 q' C q``, minimal at ``q_rest = (A' K A + C)^-1 A' K l*`` (``= A^-1 l*``
without coupling), with Hessian ``H = A' K A + C``. The rod takes the PCC arc of ``q_rest`` (Eq. 24-27) as its
rest shape: rest stretch ``l_a / l0 - 1`` and rest curvature ``(-kappa_y, kappa_x, 0) / l0`` in the material
frame (d1 = x, d2 = y at the base), the same along the rod; its axial stiffness ``EA = l0 H_00`` and bending
matrix ``B = l0 T H_kk T'`` (``T`` turns (kappa_x, kappa_y) into the material axes) match H, so a weightless
rod at rest is exactly the PCC arc of the free lengths, and gravity, the rod's mass and the end plate's
weight and inertia make it deviate. The axial-bending cross terms ``H_0k`` (zero for equal slopes) are not
representable in the rod's diagonal constitutive law and are left out; shear and twist stiffness follow from
``E = EA / (pi r^2)`` with Poisson ratio 0.5 (PyElastica's default for soft rods). The Maxwell hysteresis of
the PCC twin has no counterpart here; damping is PyElastica's analytical linear damper (``rod_damping_1_s``).

Ends. PyElastica clamps the first element's frame, at the element's centre; so that the rod's frame at s = 0
is the base frame, the clamp turns that element by half an element of the rest curvature. Likewise the tip
frame is the last element's frame turned by half of the last curvature, and the tip is the last node.

Chamber lines. Chamber i runs at ``r_i = d_i (cos sigma_i, sin sigma_i, 0)`` in the material frame; its length
is ``l_i = sum_e l_e + (W x r_i)_z`` with the element lengths ``l_e`` and ``W`` the sum of the rod's relative
rotation vectors from the base frame to the tip frame (first order in the shear and twist; exact for an arc,
where it is Eq. 13).

Time. The rod advances in ``ceil(tick / rod_time_step_s)`` equal PositionVerlet steps per bench tick with
the rest strain of the tick's mean pressure; the lengths and their rates (over the last step) return to the
pneumatics at the tick rate (1 kHz; the fastest driven mode, the axial one near 30 Hz, is sampled 30 times a
period). PyElastica is imported only when a rod is built (``pip install .[cosserat]``).

Measured with the default parameters (72 g body, 20 g end plate): the bending mode at 2.1 Hz with damping
ratio ~0.35 and the axial one at ~31 Hz (step 2.2 -> 2.4e5 Pa on chamber 1); on validation-sine (seed 1,
20-60 s) the centreline leaves the PCC arc of its own chamber lengths by 1.4 mm mean, 3.1 mm max (largest at
the tip); the twin runs at ~1.35x real time in CPU time, ~86x the PCC twin's (scripts/cosserat_vs_pcc.py).
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
from scipy.spatial.transform import Rotation

from models import body, chamber, kernel_params, orientation, pcc
from models.params import Geometry, ParamError, Params, Twin
from models.series import hermite_interpolate

_SETTLE_DECAYS = 10.0  # the rod settles before t = 0 for this many damping time constants 1 / rod_damping_1_s
_SETTLE_MAX_S = 2.0


def _elastica() -> Any:
    try:
        import elastica
    except ImportError:
        raise ParamError('[twin] mechanics = "cosserat" needs PyElastica: pip install .[cosserat]') from None
    return elastica


@numba.njit(cache=True)
def _free_strains(gauge_pa, kp, eps, slope):
    """Fill the free strains ``eps`` (3,) [-], ``S_i(eps_i) = gauge_pa[i] / 2`` (Eq. 52 at rest), and the slopes
    ``slope`` (3,) [Pa] ``S_i'(eps_i)`` (models/chamber.py strain_from_stiffness_kernel)."""
    for i in range(3):
        eps[i], slope[i] = chamber.strain_from_stiffness_kernel(i, 0.5 * gauge_pa[i], kp)


@numba.njit(cache=True)
def _log_so3(r, out):
    """Rotation vector [rad] (3,) of the rotation matrix r (3, 3), angles below pi."""
    cos_t = min(max(0.5 * (r[0, 0] + r[1, 1] + r[2, 2] - 1.0), -1.0), 1.0)
    t = math.acos(cos_t)
    f = 0.5 + t * t / 12.0 if t < 1e-4 else 0.5 * t / math.sin(t)
    out[0], out[1], out[2] = f * (r[2, 1] - r[1, 2]), f * (r[0, 2] - r[2, 0]), f * (r[1, 0] - r[0, 1])


@numba.njit(cache=True)
def _shape_kernel(x, q, base_w, offsets, lengths_out, tip_r):
    """The rod's chamber-line lengths and tip frame (module docstring).

    x (3, n+1) node positions [m], q (3, 3, n) PyElastica directors (rows d1, d2, d3: ``Q_e = R_e'``), base_w
    (3,) [rad] the clamp's half-element turn, offsets (3, 3) the chamber lines ``r_i`` (rows, material frame,
    [m]). Fills lengths_out (4,) [m] = (l_1, l_2, l_3, centreline length) and tip_r (3, 3) = base_R_tip.
    """
    n = q.shape[2]
    arc = 0.0
    for e in range(n):
        dx, dy, dz = x[0, e + 1] - x[0, e], x[1, e + 1] - x[1, e], x[2, e + 1] - x[2, e]
        arc += math.sqrt(dx * dx + dy * dy + dz * dz)
    w_sum = base_w.copy()
    rel, w = np.empty((3, 3)), np.empty(3)
    for v in range(n - 1):
        for a in range(3):
            for b in range(3):
                rel[a, b] = q[a, 0, v] * q[b, 0, v + 1] + q[a, 1, v] * q[b, 1, v + 1] + q[a, 2, v] * q[b, 2, v + 1]
        _log_so3(rel, w)  # R_v' R_{v+1} = Q_v Q_{v+1}': the turn between neighbouring elements, material frame
        w_sum += w
    half = 0.5 * w
    w_sum += half
    for i in range(3):
        lengths_out[i] = arc + w_sum[0] * offsets[i, 1] - w_sum[1] * offsets[i, 0]
    lengths_out[3] = arc
    turn, _ = orientation.exp_and_left_jacobian(half)
    for a in range(3):
        for b in range(3):
            tip_r[a, b] = q[0, a, n - 1] * turn[0, b] + q[1, a, n - 1] * turn[1, b] + q[2, a, n - 1] * turn[2, b]


def chamber_offsets(geometry: Geometry) -> np.ndarray:
    """The chamber lines ``r_i = d_i (cos sigma_i, sin sigma_i, 0)`` (3, 3) [m] in the rod's material frame."""
    sigma, d = geometry.sigma_rad, geometry.d_m
    return np.column_stack([d * np.cos(sigma), d * np.sin(sigma), np.zeros(3)])


def rest_configuration(pressure_pa, truth: Params, coupling_n_m: float):
    """``(q_rest (3,), H (3, 3), eps* (3,))``: the rest PCC configuration the pressures give the rod, the
    Hessian of the elastic energy in q there, and the free strains (module docstring; pressures absolute [Pa])."""
    kp = kernel_params.from_params(truth)[0]
    eps, slope = np.empty(3), np.empty(3)
    _free_strains(np.asarray(pressure_pa, dtype=float) - truth.gas.atmosphere_pa, kp, eps, slope)
    return _rest_from_strains(eps, slope, truth.geometry, truth.chamber.area_m2,
                              body.coupling_hessian(pcc.length_matrix(truth.geometry), coupling_n_m)) + (eps,)


def _rest_from_strains(eps, slope, geometry: Geometry, area_m2, coupling):
    a, l0 = pcc.length_matrix(geometry), geometry.l0_m
    k = chamber.spring_rate_kernel(np.asarray(area_m2, dtype=float), slope, l0)
    hess = a.T @ (k[:, None] * a) + coupling
    return np.linalg.solve(hess, a.T @ (k * l0 * (1.0 + eps))), hess


_T = np.array([[0.0, -1.0], [1.0, 0.0]])  # (kappa_x, kappa_y) -> the material bending axes (d1, d2)


class Rod:
    """The twin's Cosserat rod: built at rest under ``pressure_pa`` (3,) [Pa] and settled under gravity.

    ``truth`` are the truth parameters (geometry, stiffness curves), ``twin`` the ``[twin]`` section (rod
    keys, end-plate mass, coupling), ``gravity_m_s2`` the gravity along -z. :meth:`advance` moves it on;
    :attr:`chamber_length_m`, :attr:`chamber_rate_m_s`, :attr:`tip_rotation`, :meth:`tip_position`,
    :meth:`tip_velocity`, :meth:`centreline` read it.
    """

    def __init__(self, truth: Params, twin: Twin, pressure_pa, gravity_m_s2: float):
        ea = _elastica()
        geo = truth.geometry
        self._kp = kernel_params.from_params(truth)[0]
        self._geometry, self._area = geo, truth.chamber.area_m2
        self._atmosphere = truth.gas.atmosphere_pa
        self._coupling = body.coupling_hessian(pcc.length_matrix(geo), twin.coupling_n_m)
        self._offsets = np.ascontiguousarray(chamber_offsets(geo))
        self._l0, n = geo.l0_m, twin.rod_elements
        self._eps, self._slope = np.empty(3), np.empty(3)
        q_rest, hess = self._rest(pressure_pa)
        radius = twin.rod_radius_m
        youngs = geo.l0_m * hess[0, 0] / (math.pi * radius**2)
        self._sim = sim = _system_class(ea)()
        self._rod = rod = ea.CosseratRod.straight_rod(
            n, np.zeros(3), np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), geo.l0_m, radius,
            twin.rod_density_kg_m3, youngs_modulus=youngs)
        sim.append(rod)
        self._base_w = np.zeros(3)
        self._clamp = clamp = np.zeros((3, 3))
        sim.constrain(rod).using(_clamp_class(ea), clamp=clamp)
        if gravity_m_s2 > 0.0:
            sim.add_forcing_to(rod).using(ea.GravityForces, acc_gravity=np.array([0.0, 0.0, -gravity_m_s2]))
        plate_kg, d_e = twin.end_effector_mass_kg, geo.end_effector_offset_m
        if plate_kg > 0.0 and gravity_m_s2 > 0.0 and d_e > 0.0:
            sim.add_forcing_to(rod).using(_plate_torque_class(ea), weight_n=plate_kg * gravity_m_s2, offset_m=d_e)
        self._dt = twin.rod_time_step_s
        if twin.rod_damping_1_s > 0.0:
            sim.dampen(rod).using(ea.AnalyticalLinearDamper, uniform_damping_constant=twin.rod_damping_1_s,
                                  time_step=self._dt)
        sim.finalize()
        if plate_kg > 0.0:  # the end plate: a disk of the rod's radius, d_E above the tip (parallel axes)
            rod.mass[-1] += plate_kg
            j = rod.mass_second_moment_of_inertia[:, :, -1]
            j += plate_kg * np.diag([radius**2 / 4.0 + d_e**2, radius**2 / 4.0 + d_e**2, radius**2 / 2.0])
            rod.inv_mass_second_moment_of_inertia[:, :, -1] = np.linalg.inv(j)
        self._stepper = ea.PositionVerlet()
        self._time = 0.0
        self._shape = np.empty(4)
        self.tip_rotation = np.eye(3)
        self._apply_rest(q_rest, hess)
        nodes, centres = np.arange(n + 1) / n, (np.arange(n) + 0.5) / n  # start on the rest arc (Eq. 28)
        rod.position_collection[:] = pcc.point_position_with_jacobian(q_rest * nodes[:, None], 0.0)[0].T
        rod.director_collection[:] = np.moveaxis(pcc.rotation(q_rest[1:] * centres[:, None]).transpose(0, 2, 1), 0, 2)
        self._settle(twin)
        self.chamber_length_m = self._shape[:3].copy()
        self.chamber_rate_m_s = np.zeros(3)

    # --- drive -------------------------------------------------------------------------------------------

    def _rest(self, pressure_pa):
        _free_strains(np.asarray(pressure_pa, dtype=float) - self._atmosphere, self._kp, self._eps, self._slope)
        return _rest_from_strains(self._eps, self._slope, self._geometry, self._area, self._coupling)

    def _apply_rest(self, q_rest, hess) -> None:
        rod, l0 = self._rod, self._l0
        kappa = np.array([-q_rest[2], q_rest[1], 0.0]) / l0  # material frame, per rest length
        rod.rest_sigma[2, :] = q_rest[0] / l0 - 1.0
        rod.rest_kappa[:] = kappa[:, None]
        rod.shear_matrix[2, 2, :] = l0 * hess[0, 0]
        rod.bend_matrix[:2, :2, :] = (l0 * _T @ hess[1:, 1:] @ _T.T)[:, :, None]
        self._base_w = kappa * (0.5 * rod.rest_lengths[0])
        self._clamp[:] = Rotation.from_rotvec(self._base_w).as_matrix().T

    def _step(self, n: int, dt: float) -> None:
        for _ in range(n):
            self._time = self._stepper.step(self._sim, self._time, dt)

    def _read(self) -> None:
        rod = self._rod
        _shape_kernel(rod.position_collection, rod.director_collection, self._base_w, self._offsets, self._shape,
                      self.tip_rotation)

    def _settle(self, twin: Twin) -> None:
        settle_s = min(_SETTLE_DECAYS / twin.rod_damping_1_s, _SETTLE_MAX_S) if twin.rod_damping_1_s > 0.0 else 0.0
        self._step(int(math.ceil(settle_s / self._dt)), self._dt)
        self._read()
        if not np.all(np.isfinite(self._shape)):
            raise ParamError(f"the Cosserat rod diverged while settling: [twin] rod_time_step_s "
                             f"({self._dt:g}) too large for rod_elements = {twin.rod_elements}?")

    def advance(self, pressure_pa, duration_s: float) -> None:
        """Move the rod on by ``duration_s`` [s] under the rest strain of ``pressure_pa`` (3,) [Pa], in equal
        steps no longer than ``rod_time_step_s``; then update the chamber lengths, their rates (over the last
        step) and the tip frame. ParamError if the rod diverged."""
        self._apply_rest(*self._rest(pressure_pa))
        n = max(1, int(math.ceil(duration_s / self._dt - 1e-9)))
        dt = duration_s / n
        self._step(n - 1, dt)
        self._read()
        before = self._shape[:3].copy()
        self._step(1, dt)
        self._read()
        if not np.all(np.isfinite(self._shape)):
            raise ParamError(f"the Cosserat rod diverged at t = {self._time:.4f} s of rod time ([twin] "
                             f"rod_time_step_s = {self._dt:g} too large?)")
        self.chamber_length_m = self._shape[:3].copy()
        self.chamber_rate_m_s = (self.chamber_length_m - before) / dt

    # --- read-outs ---------------------------------------------------------------------------------------

    @property
    def free_strain(self) -> np.ndarray:
        """The chambers' free strains eps* (3,) [-] of the last drive."""
        return self._eps.copy()

    @property
    def arc_length_m(self) -> float:
        """The centreline's length [m] (sum of the element lengths)."""
        return float(self._shape[3])

    def tip_position(self) -> np.ndarray:
        """The tip (last node) [m] (3,) in (CF)0."""
        return self._rod.position_collection[:, -1].copy()

    def tip_velocity(self) -> np.ndarray:
        """The tip's velocity [m/s] (3,) in (CF)0."""
        return self._rod.velocity_collection[:, -1].copy()

    def centreline(self) -> np.ndarray:
        """The node positions (n + 1, 3) [m] in (CF)0, base to tip."""
        return self._rod.position_collection.T.copy()


def _system_class(ea: Any):
    class _System(ea.BaseSystemCollection, ea.Constraints, ea.Forcing, ea.Damping):
        """PyElastica's simulator with boundary conditions, forcing and damping."""

    return _System


def _clamp_class(ea: Any):
    class _Clamp(ea.ConstraintBase):
        """The base: node 0 at the origin, element 0's directors ``clamp`` (updated by the Rod), at rest."""

        def __init__(self, clamp, **kwargs):
            super().__init__(**kwargs)
            self._clamp = clamp

        def constrain_values(self, system, time) -> None:
            system.position_collection[:, 0] = 0.0
            system.director_collection[:, :, 0] = self._clamp

        def constrain_rates(self, system, time) -> None:
            system.velocity_collection[:, 0] = 0.0
            system.omega_collection[:, 0] = 0.0

    return _Clamp


def _plate_torque_class(ea: Any):
    class _PlateTorque(ea.NoForces):
        """The end plate's weight acts ``offset_m`` above the tip along its axis d3: the torque
        ``(offset d3) x (-W e_z)`` on the last element (its weight itself is in the last node's mass)."""

        def __init__(self, weight_n: float, offset_m: float):
            super().__init__()
            self._weight, self._offset = weight_n, offset_m

        def apply_torques(self, system, time=0.0) -> None:
            q = system.director_collection[:, :, -1]
            d3 = q[2]
            torque = self._offset * self._weight * np.array([-d3[1], d3[0], 0.0])  # (h d3) x (0, 0, -W)
            system.external_torques[:, -1] += q @ torque

    return _PlateTorque


class TipRecord:
    """The rod's tip at every bench tick (rows 0..n): position, velocity [m, m/s] (n+1, 3), rotation
    ``base_R_tip`` (n+1, 3, 3) and the centreline length [m] (n+1,), with their values at sample times."""

    def __init__(self, rows: int, tick_hz: float):
        self.tick_hz = tick_hz
        self.position_m, self.velocity_m_s = np.zeros((rows, 3)), np.zeros((rows, 3))
        self.rotation = np.tile(np.eye(3), (rows, 1, 1))
        self.arc_length_m = np.zeros(rows)

    def store(self, k: int, rod: Rod) -> None:
        self.position_m[k], self.velocity_m_s[k] = rod.tip_position(), rod.tip_velocity()
        self.rotation[k], self.arc_length_m[k] = rod.tip_rotation, rod.arc_length_m

    def _interval(self, t_s):
        pos = np.asarray(t_s, dtype=float) * self.tick_hz
        i = np.clip(np.floor(pos).astype(int), 0, self.rotation.shape[0] - 2)
        return i, pos - i

    def rotation_at(self, t_s) -> np.ndarray:
        """``base_R_tip`` (N, 3, 3) at times t_s [s]: geodesic between the neighbouring ticks."""
        i, f = self._interval(t_s)
        if not i.size:
            return np.zeros((0, 3, 3))
        r0 = Rotation.from_matrix(self.rotation[i])
        step = (r0.inv() * Rotation.from_matrix(self.rotation[i + 1])).as_rotvec()
        return (r0 * Rotation.from_rotvec(step * f[:, None])).as_matrix()

    def position_at(self, t_s) -> np.ndarray:
        """The tip (N, 3) [m] at times t_s [s] (cubic Hermite on positions and velocities)."""
        return hermite_interpolate(t_s, self.tick_hz, self.position_m, self.velocity_m_s)

    def arc_length_at(self, t_s) -> np.ndarray:
        i, f = self._interval(t_s)
        return (1.0 - f) * self.arc_length_m[i] + f * self.arc_length_m[i + 1]

    def acceleration_at(self, t_s) -> np.ndarray:
        """The tip's acceleration in (CF)0 [m/s^2] (N, 3) at t_s [s]: the stored velocities' differences
        at each interval's midpoint, linear between midpoints."""
        t_s = np.asarray(t_s, dtype=float)
        mid = np.diff(self.velocity_m_s, axis=0) * self.tick_hz
        t_mid = (np.arange(mid.shape[0]) + 0.5) / self.tick_hz
        return np.column_stack([np.interp(t_s, t_mid, mid[:, a]) for a in range(3)])

    def body_rate_at(self, t_s) -> np.ndarray:
        """Angular velocity of the tip frame in the tip frame [rad/s] (N, 3) at t_s [s]: ``Log(R_k' R_{k+1})``
        times the tick rate at each interval's midpoint, linear between midpoints."""
        t_s = np.asarray(t_s, dtype=float)
        r = Rotation.from_matrix(self.rotation)
        mid = (r[:-1].inv() * r[1:]).as_rotvec() * self.tick_hz
        t_mid = (np.arange(mid.shape[0]) + 0.5) / self.tick_hz
        return np.column_stack([np.interp(t_s, t_mid, mid[:, a]) for a in range(3)])


def tip_angles(base_r_tip) -> tuple[np.ndarray, np.ndarray]:
    """``(phi in [0, 2 pi), theta >= 0)`` [rad] of a tip frame (..., 3, 3): the direction and angle of its z
    axis from the base's, the PCC angles of the tip (Eq. 12: z axis ``(a kx, a ky, 1 - b s)``)."""
    z = np.asarray(base_r_tip)[..., :, 2]
    return pcc.phi_theta(_bending_vector(z))


def _bending_vector(z) -> np.ndarray:
    """The PCC bending vector theta (cos phi, sin phi) (..., 2) whose tip z axis is z (..., 3)."""
    horizontal = np.hypot(z[..., 0], z[..., 1])
    theta = np.arctan2(horizontal, z[..., 2])
    scale = np.where(horizontal > 0.0, theta / np.where(horizontal > 0.0, horizontal, 1.0), 1.0)
    return np.stack([z[..., 0] * scale, z[..., 1] * scale], axis=-1)


def marker_position(base_r_tip, base_p_tip, geometry: Geometry) -> np.ndarray:
    """Eq. 45-46 for any tip frame: ``cam_p_marker = cam_R_0 (base_p_tip + d_mk z_tip) + cam_t_0`` [m] (N, 3),
    base_r_tip (N, 3, 3), base_p_tip (N, 3) [m], seen through :func:`models.pcc.camera_point`."""
    return pcc.camera_point(np.asarray(base_p_tip) + geometry.marker_offset_m * np.asarray(base_r_tip)[:, :, 2],
                            geometry)[0]
