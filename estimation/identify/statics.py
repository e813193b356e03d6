"""Stiffness curves (Eq. 52), geometry (Eq. 13, 45-47) and IMU mounting (Eq. 48) from settled holds.

One joint weighted least squares (``scipy.optimize.least_squares``, covariance from its Jacobian) over
the holds of :mod:`estimation.identify.holds`. Per hold h the model predicts, from the hold's measured
pressures and the parameters,

1. the chamber lengths at rest ``l_h``: ``A (p - p_atm) - 2 A S_i(eps_i) + k_c sum_j (l_j - l_i) + Q_i(l) = 0``
   (Eq. 16-18 at rest, ``eps = (l - l0)/l0``). The coupling term is the body's bending stiffness between
   the chambers, a nuisance the estimator's model lacks: without it d_i comes out 6-7 % (0.5-0.6 mm) too
   large on the twin, reduced chi-square 150 instead of 1.2 (seed 101). ``Q = -W dz_E/dl`` is the tip
   weight W (end plate, marker, IMU), the real load the actuator carries (:func:`models.pcc.weight_forces`):
   W = ``[twin] end_effector_mass_kg`` g, the parameters' one key for that mass, which a user weighs
   (the holds cannot separate it: on the straight pose it is a stiffness offset ``W / (6 A)`` at every
   strain but ``eps = 0``, in bending a negative share of ``k_c``). Without it the identified S is that
   offset (2-3 % at eps = 0.005-0.01, 0.5 % at 0.14) stiffer than the truth, ``k_c`` 29 N/m instead of 60
   (seed 101) and d_i up to 0.1 mm off (seeds 101-105); with it S is the truth's curve, ``k_c`` 60.4 +- 0.5 N/m;
2. ``q_h = A^-1 l_h`` (Eq. 13 with ``d_i``, ``sigma_i``);
3. the camera marker ``cam_p_marker(q_h)`` (Eq. 45-46 through :func:`models.pcc.marker_position`, with
   ``d_mk`` and the camera-to-base transform ``camera_base_rpy_deg``, ``camera_base_translation_m``);
   the chamber angles stay at Eq. 44 (below);
4. the IMU's tilt: where the hold has the raw accelerometer (``/imu/accel``), its mean reading
   ``g0 up + b`` (:func:`resting_specific_force`, models/imu.py at rest; ``up = imu_R_1 base_R_1(kappa_h)^T
   e_z``, Eq. 12, 48-49, :func:`models.orientation.tilt_with_jacobian`) with the accelerometer's constant
   bias ``b`` (3 nuisance parameters, a prior of the datasheet's spread ``accel_bias_mg / sqrt(3)``), all
   three components; else (older logs) the fused orientation's up direction, compared in the tangent
   plane of the measured one.

Why a least squares over holds and not the batch factor graph with parameter variables: at rest the
dynamics (Eq. 20-21) carry no information beyond Eq. 52 at rest, the holds' means are sufficient
statistics of the settled samples (white sensor noise), and the problem has ~60 parameters over ~50
holds: a dense problem that least squares solves in seconds, with the covariance ``(J^T J)^-1 s^2``
(``s^2`` the reduced chi-square, so unmodelled effects widen the standard deviations).

Stiffness parametrisation: ``S_ij = c_i N_ij (1 + delta_ij)`` over the table's knots (N the starting
table); ``c_i`` free, ``delta_ij`` free at the knots ``eps_j > 0`` with a prior of ``SHAPE_PRIOR`` (a
knot no hold reaches keeps the starting shape, scaled), bounded so that the table stays strictly
increasing (PCHIP then keeps S monotone). ``S(0) = 0`` (the definition of ``l0``), and
the compression knots (``eps < 0``, never reached: ``p >= p_atm``) follow the scale ``c_i``.
A starting table 20 % off is a scale, which the prior does not hold back.

Observability (the parameters that trade off, and what separates them):

- ``l0`` and the stiffness: only through ``S(0) = 0``, which the vented hold (``p ~ p_atm``, ``l ~ l0``)
  pins; without it ``l0`` is carried by the steep low-strain end of the curve;
- ``d_i`` and the stiffness scale: a bending hold fixes ``d_i (k_s + 3 k_c)`` (``k_s = 2 A S'/l0``); the
  common-mode holds (all chambers at one pressure, no bending) fix ``S`` without ``d_i``, and
  ``S'`` changes with the strain, which separates ``d_i`` from the coupling ``k_c``;
- ``d_mk``, ``l0`` and the camera's translation along the base axis: on a straight actuator only their
  sum is seen; bending gives ``l_a / 2 + d_mk`` (the marker's sideways move per bending) and
  ``l_a + d_mk`` (its height), which separates ``l0`` and ``d_mk`` once the base's height in the camera
  frame is known. With it free only the second-order drop ``l_a / 6 + d_mk / 2`` separates the three
  (0.19 mm std for l0 measured), so the translation's z stays ``d_top`` (Eq. 45: calibrated, e.g. with
  a marker on the base plate) and its x, y and the rotation are identified;
- the chamber angles ``sigma_i`` and the camera's and the IMU's yaw: one rotation about the base axis
  (``sigma_1`` defines the base x axis), weakly observed (fitting ``sigma_2, sigma_3`` measured a std of
  0.5 deg and a bias of 2.4 deg on the twin): the angles are kept at Eq. 44;
- ``d_E`` (the end effector, Eq. 12 ^1T_E): no sensor sees it; kept;
- the tip weight W: taken from the parameters (item 1), not identified;
- the IMU mounting and the accelerometer's bias ``b``: a mounting rotation turns the up direction by the
  same rotation at every pose, a bias adds the same vector, whose share across the up direction changes
  with the pose; its share along it is the reading's magnitude against ``g0``. Over the bending holds
  the raw accelerometer separates them (seed 101: mounting 0.008 deg, bias 0.09 mg off; fit std 0.004 deg,
  0.05 mg). Fitted on the reading's direction only, ``b`` along the up direction is a scale of the tilt's
  change with the pose, the very change that splits ``l0`` from ``d_mk`` (l0's std 0.16 mm instead of
  0.011 mm, seed 101): the magnitude is fitted too, with the models' ``g0`` (standard gravity). A bench
  whose local gravity differs from it by ``dg`` (up to +-0.26 %) or an accelerometer with a scale error
  sees a tilt scale error of that size (~0.1 mm on l0 per 0.1 %: the 0.16 mm above at the prior's 0.17 %);
  the twin has neither. The mounting
  identified is the physical one, written with ``b`` (``sensors.imu.accel_bias_m_s2``): the estimators
  use the fused orientation, which at rest aligns its up with the reading, and turn it by ``b``
  (:func:`models.orientation.fused_imu_R_tip`);
- without ``/imu/accel`` (the fused orientation only; said in the messages): the fusion's tilt carries the
  bias's tilt like a mounting rotation (0.17 deg at 3 mg), so the mounting identified is the effective one
  (within 0.01 deg on the twin, up to 0.14 deg from the physical one), and its slow tilt errors that change
  with the pose bias the split of ``l0`` and ``d_mk`` (worst over seeds 101-105: 0.27 mm, the fit's std
  0.04 mm; 0.066 mm with the white-noise IMU ``fusion = "none"``); the raw accelerometer has neither.

Without camera, the IMU sees the bending only: the differential strains ``(l_i - l_j) / d`` against
the pressures. Then the geometry (``l0``, ``d_i``, ``d_mk``, the camera) is not identified (kept), the
coupling ``k_c`` cannot be told from the stiffness (the identified ``S`` is the bending-effective one,
stiffer by ``3 k_c l0 / (2 A)`` in slope), and the common-mode extension is not observed.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from estimation.identify.holds import Hold
from estimation.identify.result import Identified
from models import body, chamber, orientation, pcc
from models.params import STANDARD_GRAVITY_M_S2, Params

SHAPE_PRIOR = 0.05  # std of the stiffness knots' relative deviation from the starting shape [-]
SHAPE_BOUND = 0.45  # the deviation's bound, in units of the table's smallest relative knot step (monotone)
MIN_PRESSURE_SPAN_PA = 2.0e4  # a chamber whose holds span less was never pressurised
COMMON_MODE_BAND_PA = 2.0e3  # a hold is common-mode if its three pressures are this close
MIN_COMMON_MODE_LEVELS = 3  # distinct common-mode levels (MIN_PRESSURE_SPAN_PA apart) the geometry needs
_NEWTON_STEPS = 30
_WEIGHT_STEP_M = 1e-6  # central-difference step of the tip weight's Jacobian in Newton [m]


@dataclass(frozen=True)
class Block:
    key: str  # dotted TOML key (or "stiffness.*", "nuisance.*")
    size: int
    scale: float  # the vector's unit in the key's unit (mm -> m: 1e-3)
    index: tuple[int, ...] | None = None  # the free components of a vector key (None: all)


@dataclass(frozen=True)
class StaticFit:
    """What :func:`fit_holds` gives back."""

    identified: list[Identified]
    params: Params  # the input parameters with the identified values
    holds: list[Hold]
    marker_residual_mm: np.ndarray  # (H, 3), NaN without camera
    tilt_residual_deg: np.ndarray  # (H, 2), NaN without IMU
    nuisance: dict[str, tuple[float, float]]  # name -> (value, std)
    reduced_chi2: float
    messages: list[str]  # what could not be identified, and why
    stiffness_std_pa: np.ndarray  # (3, n) per table entry (0 where not identified)


def tip_weight_n(params: Params) -> float:
    """The weight [N] the tip carries (end plate, marker, IMU): ``end_effector_mass_kg g`` (module docstring);
    0 for a ``model_equals_truth`` log, whose twin ran without it (models/twin/bench.py ``effective_twin``)."""
    if params.twin.model_equals_truth:
        return 0.0
    return params.twin.end_effector_mass_kg * STANDARD_GRAVITY_M_S2


def rest_lengths(pressure_pa: np.ndarray, params: Params, coupling_n_m: float, weight_n: float = 0.0) -> np.ndarray:
    """Chamber lengths at rest (H, 3) [m] for pressures (H, 3) [Pa abs]: Eq. 16-18 at rest with the body
    coupling ``k_c sum_j (l_j - l_i)`` [N] and the tip weight ``weight_n`` [N] (:func:`models.pcc.weight_forces`;
    Newton from :func:`models.chamber.static_length`; the weight's Jacobian by central differences)."""
    l_m = chamber.static_length(pressure_pa, params)
    if coupling_n_m == 0.0 and weight_n == 0.0:
        return l_m
    area, l0 = params.chamber.area_m2, params.geometry.l0_m
    p_gauge = pressure_pa - params.gas.atmosphere_pa
    coupling = -body.coupling_hessian(np.eye(3), coupling_n_m)  # dF_c/dl, symmetric (models/body.py)
    for _ in range(_NEWTON_STEPS):
        s_pa, s_d_eps = chamber.stiffness_with_derivative((l_m - l0) / l0, params.chamber)
        force = area * p_gauge - 2.0 * area * s_pa + body.coupling_forces(l_m, coupling_n_m)
        jac = coupling[None] - np.einsum("hi,ij->hij", chamber.spring_rate_kernel(area, s_d_eps, l0), np.eye(3))
        if weight_n != 0.0:
            force = force + pcc.weight_forces(l_m, params.geometry, weight_n)
            for j, dl in enumerate(np.eye(3) * _WEIGHT_STEP_M):
                jac[:, :, j] += (pcc.weight_forces(l_m + dl, params.geometry, weight_n)
                                 - pcc.weight_forces(l_m - dl, params.geometry, weight_n)) / (2.0 * _WEIGHT_STEP_M)
        step = np.linalg.solve(jac, force[..., None])[..., 0]
        l_m = l_m - step
        if np.max(np.abs(step)) < 1e-13:
            break
    return l_m


class _Model:
    """The parameter vector <-> Params, and the residuals of the holds."""

    def __init__(self, holds: list[Hold], params: Params, free: list[Block], shape_knots: np.ndarray):
        self.holds, self.params, self.free = holds, params, free
        self.shape_knots = shape_knots  # (K,) indices of the knots with a free shape
        self.p = np.array([h.pressure_pa for h in holds])
        cam_noise, imu_noise = params.sensors.camera.noise_m, np.radians(params.sensors.imu.orientation_noise_deg)
        self.cam_rows = [i for i, h in enumerate(holds) if h.marker_m is not None]
        self.marker = np.array([holds[i].marker_m for i in self.cam_rows]).reshape(-1, 3)
        self.cam_sigma = np.array([cam_noise / np.sqrt(holds[i].marker_samples) for i in self.cam_rows])
        # the tilt per hold: the raw accelerometer's specific force where the hold has it, else the fused up
        self.acc_rows = [i for i, h in enumerate(holds) if h.accel_m_s2 is not None]
        self.imu_rows = [i for i, h in enumerate(holds) if h.up_imu is not None and h.accel_m_s2 is None]
        self.tilt_rows = self.imu_rows + self.acc_rows
        self.force = np.array([holds[i].accel_m_s2 for i in self.acc_rows]).reshape(-1, 3)
        acc_noise = params.sensors.imu.accel_noise_at(params.sensors.imu.gyro_rate_hz)
        self.acc_sigma = np.array([acc_noise / np.sqrt(holds[i].accel_samples) for i in self.acc_rows])
        self.up = np.array([holds[i].up_imu for i in self.imu_rows]).reshape(-1, 3)
        self.up_basis = orientation.tangent_basis(self.up) if len(self.up) else np.zeros((0, 3, 2))
        self.imu_sigma = np.array([imu_noise / np.sqrt(holds[i].imu_samples) for i in self.imu_rows])
        self.bias_sigma = accel_bias_sigma_m_s2(params)
        self.offsets = np.cumsum([0] + [b.size for b in free])
        self.nominal_table = np.asarray(params.chamber.stiffness_pa, dtype=float)
        self.tip_weight_n = tip_weight_n(params)

    def x0(self) -> np.ndarray:
        return np.concatenate([self._start(b) for b in self.free])

    def _start(self, b: Block) -> np.ndarray:
        if b.key == "stiffness.log_scale":
            return np.zeros(3)
        if b.key == "stiffness.shape":
            return np.zeros(b.size)
        if b.key in ("nuisance.coupling_n_m", "nuisance.accel_bias_m_s2"):
            return np.zeros(b.size)
        section, name = b.key.split(".")
        value = np.atleast_1d(np.asarray(getattr(getattr(self.params, section), name), dtype=float))
        return (value if b.index is None else value[list(b.index)]) / b.scale

    def blocks(self, x) -> dict[str, np.ndarray]:
        return {b.key: x[self.offsets[i]:self.offsets[i + 1]] for i, b in enumerate(self.free)}

    def table(self, x) -> np.ndarray:
        v = self.blocks(x)
        scale = np.exp(v.get("stiffness.log_scale", np.zeros(3)))
        shape = np.ones_like(self.nominal_table)
        if "stiffness.shape" in v:
            shape[:, self.shape_knots] += v["stiffness.shape"].reshape(3, -1)
        return self.nominal_table * scale[:, None] * shape

    def build(self, x) -> tuple[Params, float]:
        v = self.blocks(x)
        geo, ch = self.params.geometry, self.params.chamber
        changes: dict[str, Any] = {}
        for b in self.free:
            section, name = b.key.split(".")
            if section != "geometry":
                continue
            value = v[b.key] * b.scale
            if b.index is not None:
                full = np.asarray(getattr(geo, name), dtype=float).copy()
                full[list(b.index)] = value
                value = full
            changes[name] = tuple(float(a) for a in value) if isinstance(getattr(geo, name), tuple) else float(value[0])
        geo = dataclasses.replace(geo, **changes)
        table = tuple(tuple(float(s) for s in row) for row in self.table(x))
        params = self.params.replace(geometry=geo, chamber=dataclasses.replace(ch, stiffness_pa=table))
        return params, float(v["nuisance.coupling_n_m"][0]) if "nuisance.coupling_n_m" in v else 0.0

    def predict(self, x):
        params, coupling = self.build(x)
        q = pcc.q_from_lengths(rest_lengths(self.p, params, coupling, self.tip_weight_n), params.geometry)
        marker = pcc.marker_position(q[self.cam_rows], params.geometry)
        up = orientation.tilt_with_jacobian(q[self.tilt_rows, 1:], orientation.imu_R_tip(params.geometry))[0]
        force = resting_specific_force(up[len(self.imu_rows):],
                                       self.blocks(x).get("nuisance.accel_bias_m_s2", np.zeros(3)))
        return q, marker, up[:len(self.imu_rows)], force

    def residuals(self, x) -> np.ndarray:
        _, marker, up, force = self.predict(x)
        r_cam = ((marker - self.marker) / self.cam_sigma[:, None]).ravel()
        r_imu = (np.einsum("hk,hkj->hj", up - self.up, self.up_basis) / self.imu_sigma[:, None]).ravel()
        r_acc = ((force - self.force) / self.acc_sigma[:, None]).ravel()
        v = self.blocks(x)
        shape = v.get("stiffness.shape", np.zeros(0)) / SHAPE_PRIOR
        bias = v.get("nuisance.accel_bias_m_s2", np.zeros(0)) / self.bias_sigma if self.bias_sigma > 0 else np.zeros(0)
        return np.concatenate([r_cam, r_imu, r_acc, shape, bias])


GEOMETRY_BLOCKS = (Block("geometry.l0_m", 1, 1e-3), Block("geometry.chamber_distance_m", 3, 1e-3),
                   Block("geometry.marker_offset_m", 1, 1e-3),
                   Block("geometry.camera_base_rpy_deg", 3, 1.0),
                   Block("geometry.camera_base_translation_m", 2, 1e-3, (0, 1)))
MOUNTING_BLOCK = Block("geometry.imu_mounting_rpy_deg", 3, 1.0)
ACCEL_BIAS_BLOCK = Block("nuisance.accel_bias_m_s2", 3, 1.0)
ACCEL_BIAS_KEY = "sensors.imu.accel_bias_m_s2"


def resting_specific_force(up_imu: np.ndarray, bias_m_s2: np.ndarray) -> np.ndarray:
    """The accelerometer's reading at rest (H, 3) [m/s^2]: the specific force ``g0 up_imu`` (models/imu.py
    with ``a = 0``; ``up_imu`` (H, 3) unit, Eq. 48-49) plus its constant bias ``bias_m_s2`` (3,)."""
    return STANDARD_GRAVITY_M_S2 * np.asarray(up_imu, dtype=float) + np.asarray(bias_m_s2, dtype=float)


def accel_bias_sigma_m_s2(params: Params) -> float:
    """The prior std [m/s^2] of the accelerometer's bias per axis: ``accel_bias_mg`` as the half-width of a
    uniform spread (``/ sqrt(3)``); 0 (no bias fitted) for a sensor without one."""
    return params.sensors.imu.accel_bias_mg * 1e-3 * STANDARD_GRAVITY_M_S2 / np.sqrt(3.0)


def fit_holds(holds: list[Hold], params: Params, what: set[str]) -> StaticFit:
    """Identify ``what`` (a subset of {"stiffness", "geometry", "mounting"}) from the holds.

    The geometry needs the camera; the mounting needs the IMU; the stiffness needs either (with the
    camera it is the full curve, with the IMU alone the bending-effective one, module docstring). What
    the holds cannot give is left at the input value with a line in ``messages``. Without the common-mode
    staircase nothing is fitted (measured in session 3 on the first 30 s of the scenario, steps of chambers
    1 and 2 alone: d_1 0.9 mm and S_1 5 % off; a stiffness scale over the kept geometry, or the mounting
    over the kept stiffness and geometry, made validation-sine worse than the nominal).
    """
    messages: list[str] = []
    has_cam = any(h.marker_m is not None for h in holds)
    has_accel = any(h.accel_m_s2 is not None for h in holds)
    has_imu = has_accel or any(h.up_imu is not None for h in holds)
    if not has_cam and "geometry" in what:
        messages.append("geometry: not identified: the log has no /camera/marker samples in its holds "
                        "(the IMU sees the bending, not the extension: l0, d_i, d_mk and the camera pose are kept)")
        what = what - {"geometry"}
    if has_cam and common_mode_levels(holds) < MIN_COMMON_MODE_LEVELS:
        messages.append(f"stiffness, geometry: not identified from the holds: fewer than {MIN_COMMON_MODE_LEVELS} "
                        "common-mode pressure levels (all chambers at one pressure): without them the chamber "
                        "distances d_i and the stiffness scale trade off; kept, and the mounting left to the batch "
                        "smoother (run the whole identification scenario)")
        what = what - {"stiffness", "geometry", "mounting"}
    if not has_imu and "mounting" in what:
        messages.append("mounting: not identified from the holds: the log has no /imu/orientation samples in them")
        what = what - {"mounting"}
    if has_imu and not has_accel and "mounting" in what:
        messages.append("accelerometer bias: not identified: the log has no /imu/accel samples in its holds; the "
                        "tilt is the fused orientation's, so the mounting is the effective one (the physical one "
                        "turned by the bias's tilt) and l0, d_mk carry the fusion's tilt errors (up to 0.3 mm)")
    if not has_cam and not has_imu:
        messages.append("stiffness: not identified: the holds have neither camera nor IMU samples")
        what = what - {"stiffness"}
    p = np.array([h.pressure_pa for h in holds])
    span = p.max(axis=0) - p.min(axis=0)
    silent = [i for i in range(3) if span[i] < MIN_PRESSURE_SPAN_PA]
    for i in silent:
        messages.append(f"chamber {i + 1}: never pressurised in the holds (pressure span {span[i]:.0f} Pa < "
                        f"{MIN_PRESSURE_SPAN_PA:.0f} Pa): its stiffness curve and distance are kept")
    free: list[Block] = []
    eps = np.asarray(params.chamber.stiffness_strain, dtype=float)
    shape_knots = np.flatnonzero(eps > 0.0)
    if "stiffness" in what:
        free += [Block("stiffness.log_scale", 3, 1.0), Block("stiffness.shape", 3 * shape_knots.size, 1.0)]
    if "geometry" in what:
        free += list(GEOMETRY_BLOCKS)
    if has_cam and what & {"stiffness", "geometry"}:
        free.append(Block("nuisance.coupling_n_m", 1, 1.0))
    if "mounting" in what:
        free.append(MOUNTING_BLOCK)
    if has_accel and accel_bias_sigma_m_s2(params) > 0.0 and free:
        free.append(ACCEL_BIAS_BLOCK)
    if not free:
        return StaticFit([], params, holds, np.full((len(holds), 3), np.nan), np.full((len(holds), 2), np.nan),
                         {}, float("nan"), messages, np.zeros_like(np.asarray(params.chamber.stiffness_pa)))
    model = _Model(holds, params, free, shape_knots)
    x0 = model.x0()
    # a silent chamber's stiffness scale and shape stay at the start (the holds do not see them)
    k = shape_knots.size
    pinned = [model.offsets[i] + c for i, b in enumerate(free) if b.key == "stiffness.log_scale" for c in silent]
    pinned += [model.offsets[i] + c * k + j for i, b in enumerate(free) if b.key == "stiffness.shape"
               for c in silent for j in range(k)]
    free_idx = np.setdiff1d(np.arange(x0.size), pinned)
    lower, upper = _bounds(model, x0)
    # Two stages: the starting shape first (a start far off, e.g. l0 5 mm, moves every strain), then all.
    shape_idx = np.concatenate([np.arange(model.offsets[i], model.offsets[i + 1])
                                for i, b in enumerate(free) if b.key == "stiffness.shape"] or [np.zeros(0, int)])
    stages = (np.setdiff1d(free_idx, shape_idx), free_idx) if shape_idx.size else (free_idx,)
    for idx in stages:
        def residuals(z, idx=idx, start=x0):
            x = start.copy()
            x[idx] = z
            return model.residuals(x)

        sol = least_squares(residuals, x0[idx], bounds=(lower[idx], upper[idx]), method="trf", x_scale="jac",
                            xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
        x0 = x0.copy()
        x0[idx] = sol.x
    chi2 = float(2.0 * sol.cost / max(sol.fun.size - free_idx.size, 1))
    cov = np.zeros((x0.size, x0.size))  # a pinned entry: no variance
    cov[np.ix_(free_idx, free_idx)] = np.linalg.pinv(sol.jac.T @ sol.jac) * max(chi2, 1.0)
    return _result(model, x0, cov, chi2, messages, what)


def common_mode_levels(holds: list[Hold]) -> int:
    """The number of distinct pressure levels (``MIN_PRESSURE_SPAN_PA`` apart) of the common-mode holds."""
    levels = sorted(float(np.mean(h.pressure_pa)) for h in holds if np.ptp(h.pressure_pa) <= COMMON_MODE_BAND_PA)
    count, last = 0, -np.inf
    for level in levels:
        if level - last >= MIN_PRESSURE_SPAN_PA:
            count, last = count + 1, level
    return count


def _bounds(model: _Model, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the vector: the knots' shape deviations within ``SHAPE_BOUND`` of the smallest relative step
    between neighbouring knots of the starting table, so that the identified table stays strictly increasing
    (``(1 + b) / (1 - b) < 1 + r`` for ``b = SHAPE_BOUND r``); everything else free."""
    lower, upper = np.full(x0.size, -np.inf), np.full(x0.size, np.inf)
    for i, b in enumerate(model.free):
        if b.key == "stiffness.shape":
            knots = model.nominal_table[:, model.shape_knots]
            steps = np.min(knots[:, 1:] / knots[:, :-1] - 1.0) if knots.shape[1] > 1 else 1.0
            bound = min(0.25, SHAPE_BOUND * float(steps))
            lower[model.offsets[i]:model.offsets[i + 1]] = -bound
            upper[model.offsets[i]:model.offsets[i + 1]] = bound
    return lower, upper


def _result(model: _Model, x, cov, chi2: float, messages: list[str], what: set[str]) -> StaticFit:
    params, coupling = model.build(x)
    q, marker, up, force = model.predict(x)
    n = len(model.holds)
    marker_res = np.full((n, 3), np.nan)
    marker_res[model.cam_rows] = 1e3 * (marker - model.marker)
    tilt_res = np.full((n, 2), np.nan)  # the fused up's, or the accelerometer's direction's
    tilt_res[model.imu_rows] = np.degrees(np.einsum("hk,hkj->hj", up - model.up, model.up_basis))
    if model.acc_rows:
        unit = model.force / np.linalg.norm(model.force, axis=1, keepdims=True)
        tilt_res[model.acc_rows] = np.degrees(np.einsum("hk,hkj->hj", force - model.force,
                                                        orientation.tangent_basis(unit))) / STANDARD_GRAVITY_M_S2
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    blocks_std = model.blocks(std)
    imu_kind = " and IMU (raw accelerometer)" if model.acc_rows else " and IMU (fused orientation)" if model.imu_rows \
        else ""
    source_cam = f"{n} settled holds, camera{imu_kind}, joint least squares"
    identified: list[Identified] = []
    table_std = np.zeros_like(model.nominal_table)
    if "stiffness" in what:
        table_std = _table_std(model, x, cov)
        kind = "camera" if model.cam_rows else "IMU bending only (common mode unobserved)"
        identified.append(Identified("chamber.stiffness_pa", [list(map(float, r)) for r in params.chamber.stiffness_pa],
                                     [list(map(float, r)) for r in table_std],
                                     f"{n} settled holds, {kind}, PCHIP knots"))
    for b in model.free:
        section, name = b.key.split(".")
        if section != "geometry":
            continue
        value = getattr(params.geometry, name)
        s = blocks_std[b.key] * b.scale
        if b.index is not None:
            full = np.zeros(len(value))
            full[list(b.index)] = s
            s = full
        ident_std = float(s[0]) if not isinstance(value, tuple) else [float(a) for a in s]
        ident_value = value if not isinstance(value, tuple) else [float(a) for a in value]
        note = {"chamber_angle_deg": " (sigma_1 fixed: it defines the base x axis)",
                "camera_base_translation_m": " (z fixed: d_top, Eq. 45, the base's height in the camera frame)"
                }.get(name, "")
        identified.append(Identified(b.key, ident_value, ident_std, source_cam + note))
    nuisance = {}
    if "nuisance.coupling_n_m" in blocks_std:
        nuisance["coupling_n_m"] = (coupling, float(blocks_std["nuisance.coupling_n_m"][0]))
    if "nuisance.accel_bias_m_s2" in blocks_std:
        bias, bias_std = model.blocks(x)["nuisance.accel_bias_m_s2"], blocks_std["nuisance.accel_bias_m_s2"]
        if "mounting" in what:  # the estimators turn the fused tilt by it (models/orientation.py fused_imu_R_tip)
            identified.append(Identified(ACCEL_BIAS_KEY, [float(b) for b in bias], [float(b) for b in bias_std],
                                         f"{len(model.acc_rows)} settled holds' mean /imu/accel, with the mounting"))
            params = params.replace(sensors=dataclasses.replace(params.sensors, imu=dataclasses.replace(
                params.sensors.imu, accel_bias_m_s2=(float(bias[0]), float(bias[1]), float(bias[2])))))
        else:
            for axis, b, s_b in zip("xyz", bias, bias_std, strict=True):
                nuisance[f"accel_bias_{axis}_m_s2"] = (float(b), float(s_b))
    if "geometry" in what:
        d_n, d_n_std = neutral_axis_offset(q, params.geometry.l0_m)
        params = params.replace(geometry=dataclasses.replace(params.geometry, neutral_axis_offset_m=d_n))
        identified.append(Identified("geometry.neutral_axis_offset_m", d_n, d_n_std,
                                     f"Eq. 47 least squares over the {n} holds' identified (theta, l_a)"))
        messages.append("geometry.end_effector_offset_m: kept (no sensor sees the end effector)")
    return StaticFit(identified, params, model.holds, marker_res, tilt_res, nuisance, chi2, messages, table_std)


def _table_std(model: _Model, x, cov) -> np.ndarray:
    """Std (3, n) [Pa] of every table entry from the covariance of the vector (``S = c N (1 + delta)``)."""
    table = model.table(x)
    out = np.zeros_like(table)
    idx = {b.key: np.arange(model.offsets[i], model.offsets[i + 1]) for i, b in enumerate(model.free)}
    k = model.shape_knots.size
    shape = model.blocks(x).get("stiffness.shape", np.zeros(3 * k)).reshape(3, k)
    for c in range(3):
        for j in range(table.shape[1]):
            grad = np.zeros(x.size)
            grad[idx["stiffness.log_scale"][c]] = table[c, j]
            pos = np.flatnonzero(model.shape_knots == j)
            if pos.size and "stiffness.shape" in idx:
                grad[idx["stiffness.shape"][c * k + pos[0]]] = table[c, j] / (1.0 + shape[c, pos[0]])
            out[c, j] = np.sqrt(max(grad @ cov @ grad, 0.0))
    return out


def neutral_axis_offset(q: np.ndarray, l0_m: float) -> tuple[float, float]:
    """Eq. 47, ``l_a = l0 + d_n theta``: d_n [m] and its std by least squares over configurations q (H, 3)."""
    theta = np.hypot(q[:, 1], q[:, 2])
    y = q[:, 0] - l0_m
    denom = float(theta @ theta)
    if denom <= 0.0:
        return 0.0, float("inf")
    d_n = float(theta @ y) / denom
    dof = max(theta.size - 1, 1)
    return d_n, float(np.sqrt(np.sum((y - d_n * theta) ** 2) / dof / denom))
