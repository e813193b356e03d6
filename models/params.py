"""Parameters of the bench, the actuator, the sensors, the twin and the estimator.

One frozen dataclass tree, loaded from TOML. Unknown keys, wrong types and non-physical values are
errors (:class:`ParamError`, one line naming the file, the table and the key). Units are SI and are
written into every name (``_m``, ``_pa``, ``_s``, ``_deg``); pressures are absolute unless the name
says ``_gauge``.

The defaults live in one place, ``models/data/default_params.toml``, which says where each comes from
(the paper, a datasheet, or chosen to reproduce the paper's figures); a user file is laid over it, so
the dataclasses here have no defaults of their own.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.errors import SpaError

DEFAULT_PARAMS_PATH = Path(__file__).with_name("data") / "default_params.toml"

Vec3 = tuple[float, float, float]
FUSIONS = ("mahony", "none")  # [sensors.imu] fusion: the on-chip AHRS, or the true orientation plus white noise
# Standard gravity g0 [m/s^2], exact by definition (3rd CGPM, 1901; ISO 80000-3): the one value of g for the
# twin's weights, the accelerometer's specific force (models/imu.py) and the unit of its datasheet figures
# (ug, mg). The bench's local gravity (latitude, height) differs from it by < 0.3 %, under every sensor spec.
STANDARD_GRAVITY_M_S2 = 9.80665


class ParamError(SpaError, ValueError):
    """A parameter file or value that cannot be used: the message is one line for the user."""


def _require(ok: bool, where: str, message: str) -> None:
    if not ok:
        raise ParamError(f"{where}: {message}")


def _positive(where: str, name: str, values) -> None:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    _require(bool(np.all(np.isfinite(arr)) and np.all(arr > 0)), where, f"{name} must be > 0, got {values}")


def _nonneg(where: str, name: str, values) -> None:
    arr = np.atleast_1d(np.asarray(values, dtype=float))
    _require(bool(np.all(np.isfinite(arr)) and np.all(arr >= 0)), where, f"{name} must be >= 0, got {values}")


@dataclass(frozen=True)
class Gas:
    """Air and the pressure levels of the bench (Eq. 1-4, 14)."""

    gas_constant_j_kg_k: float
    heat_capacity_ratio: float
    temperature_k: float
    atmosphere_pa: float
    supply_pa: float

    def check(self, where: str) -> None:
        _positive(where, "gas_constant_j_kg_k/temperature_k/atmosphere_pa",
                  [self.gas_constant_j_kg_k, self.temperature_k, self.atmosphere_pa])
        _require(self.heat_capacity_ratio > 1.0, where,
                 f"heat_capacity_ratio must be > 1, got {self.heat_capacity_ratio}")
        _require(self.supply_pa > self.atmosphere_pa, where,
                 f"supply_pa ({self.supply_pa}) must exceed atmosphere_pa ({self.atmosphere_pa})")


@dataclass(frozen=True)
class Geometry:
    """PCC segment geometry (Eq. 12-13, 28, 44-48)."""

    l0_m: float
    chamber_distance_m: Vec3
    chamber_angle_deg: Vec3
    end_effector_offset_m: float
    marker_offset_m: float
    camera_top_offset_m: float
    neutral_axis_offset_m: float
    imu_mounting_rpy_deg: Vec3
    camera_base_rpy_deg: Vec3
    camera_base_translation_m: Vec3

    def check(self, where: str) -> None:
        _positive(where, "l0_m", self.l0_m)
        _positive(where, "chamber_distance_m", self.chamber_distance_m)
        _nonneg(where, "end_effector_offset_m", self.end_effector_offset_m)
        _nonneg(where, "marker_offset_m", self.marker_offset_m)
        _require(all(math.isfinite(a) for a in self.chamber_angle_deg), where, "chamber_angle_deg must be finite")
        _require(all(math.isfinite(a) for a in (*self.camera_base_rpy_deg, *self.camera_base_translation_m)), where,
                 "camera_base_rpy_deg/camera_base_translation_m must be finite")
        s = np.deg2rad(self.chamber_angle_deg)
        d = np.asarray(self.chamber_distance_m)
        # The map (l_a, kappa) -> l (Eq. 13) must be invertible.
        m = np.column_stack([np.ones(3), -d * np.cos(s), -d * np.sin(s)])
        _require(abs(np.linalg.det(m)) > 1e-12, where, "chamber_angle_deg/chamber_distance_m make Eq. 13 singular")

    @property
    def sigma_rad(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.chamber_angle_deg, dtype=float))

    @property
    def d_m(self) -> np.ndarray:
        return np.asarray(self.chamber_distance_m, dtype=float)


@dataclass(frozen=True)
class Valve:
    """Proportional 5/3 valve (Eq. 1-8). The estimator's input is u = c_f A [m^2], signed."""

    flow_coefficient: float
    orifice_radius_m: float
    slider_edge_m: float
    spool_mass_kg: float
    spool_stiffness_n_m: float
    spool_damping_ns_m: float
    spool_friction_n: float
    command_limit_v: float

    def check(self, where: str) -> None:
        _positive(where, "flow_coefficient/orifice_radius_m/slider_edge_m/spool_*",
                  [self.flow_coefficient, self.orifice_radius_m, self.slider_edge_m, self.spool_mass_kg,
                   self.spool_stiffness_n_m, self.spool_damping_ns_m, self.command_limit_v])
        _require(self.flow_coefficient <= 1.0, where, f"flow_coefficient must be <= 1, got {self.flow_coefficient}")
        _nonneg(where, "spool_friction_n", self.spool_friction_n)

    @property
    def max_input_m2(self) -> float:
        """The largest |u| = c_f * pi r^2 (Eq. 6 fully open)."""
        return self.flow_coefficient * math.pi * self.orifice_radius_m**2


@dataclass(frozen=True)
class Tube:
    """Tube between valve and chamber (Eq. 9-11)."""

    length_m: float
    diameter_m: float
    sonic_speed_m_s: float
    sutherland_b: float
    sutherland_s_k: float

    def check(self, where: str) -> None:
        _positive(where, "tube values", [self.length_m, self.diameter_m, self.sonic_speed_m_s,
                                          self.sutherland_b, self.sutherland_s_k])


DYNAMICS = ("lumped", "modal")  # [chamber] dynamics: the mass and damping of Eq. 18 per chamber, or per mode


@dataclass(frozen=True)
class Chamber:
    """Three chambers (Eq. 14-21) with the augmented stiffness lookup S(eps) (Eq. 52).

    ``stiffness_pa[i][j]`` is S of chamber i at strain ``stiffness_strain[j]``. ``dynamics`` picks the mass
    and damping of Eq. 18 (models/chamber.py mode_matrices): "lumped", one ``mass_kg``/``damping_ns_m`` per
    chamber; "modal", one mass and damping for the common-mode extension (``axial_*``) and one for the two
    bending modes (``bending_*``).
    """

    radius_m: Vec3
    dynamics: str
    mass_kg: Vec3
    damping_ns_m: Vec3
    axial_mass_kg: float
    bending_mass_kg: float
    axial_damping_ns_m: float
    bending_damping_ns_m: float
    alpha_in: float
    alpha_out: float
    alpha: float
    stiffness_strain: tuple[float, ...]
    stiffness_pa: tuple[tuple[float, ...], ...]

    def check(self, where: str) -> None:
        _positive(where, "radius_m/mass_kg/damping_ns_m", [*self.radius_m, *self.mass_kg, *self.damping_ns_m])
        _require(self.dynamics in DYNAMICS, where,
                 f"dynamics must be one of {', '.join(DYNAMICS)}, got {self.dynamics!r}")
        _positive(where, "axial_mass_kg/bending_mass_kg/axial_damping_ns_m/bending_damping_ns_m",
                  [self.axial_mass_kg, self.bending_mass_kg, self.axial_damping_ns_m, self.bending_damping_ns_m])
        _positive(where, "alpha_in/alpha_out/alpha", [self.alpha_in, self.alpha_out, self.alpha])
        eps = np.asarray(self.stiffness_strain, dtype=float)
        _require(eps.ndim == 1 and eps.size >= 3, where, "stiffness_strain needs at least 3 values")
        _require(bool(np.all(np.diff(eps) > 0)), where, "stiffness_strain must increase strictly")
        rows = [len(row) for row in self.stiffness_pa]
        _require(len(rows) == 3 and rows == [eps.size] * 3, where,
                 f"stiffness_pa must be 3 rows of {eps.size} values (one per stiffness_strain), got rows of {rows}")
        s = np.asarray(self.stiffness_pa, dtype=float)
        _require(bool(np.all(np.isfinite(s)) and np.all(np.diff(s, axis=1) > 0)), where,
                 "stiffness_pa must increase strictly with strain (S(eps) is inverted in Eq. 41)")
        _require(eps[0] <= 0.0 <= eps[-1], where, "stiffness_strain must contain 0")

    @property
    def area_m2(self) -> np.ndarray:
        return math.pi * np.asarray(self.radius_m, dtype=float) ** 2


@dataclass(frozen=True)
class PressureSensor:
    rate_hz: float
    noise_pa: float
    latency_s: float

    def check(self, where: str) -> None:
        _positive(where, "rate_hz", self.rate_hz)
        _nonneg(where, "noise_pa/latency_s", [self.noise_pa, self.latency_s])


@dataclass(frozen=True)
class Imu:
    orientation_rate_hz: float
    orientation_noise_deg: float
    yaw_drift_deg_sqrt_s: float
    gyro_rate_hz: float
    gyro_noise_density_deg_s_sqrt_hz: float
    gyro_bias_deg_s: float
    gyro_bias_walk_deg_s_sqrt_s: float
    latency_s: float
    latency_jitter_s: float
    accel_noise_density_ug_sqrt_hz: float
    accel_bias_mg: float
    accel_bias_m_s2: Vec3
    fusion: str
    fusion_rate_hz: float
    fusion_kp_rad_s: float
    fusion_ki_rad_s2: float

    def check(self, where: str) -> None:
        _positive(where, "orientation_rate_hz/gyro_rate_hz/fusion_rate_hz",
                  [self.orientation_rate_hz, self.gyro_rate_hz, self.fusion_rate_hz])
        _nonneg(where, "noise, drift, bias, latency and fusion gain values",
                [self.orientation_noise_deg, self.yaw_drift_deg_sqrt_s, self.gyro_noise_density_deg_s_sqrt_hz,
                 self.gyro_bias_deg_s, self.gyro_bias_walk_deg_s_sqrt_s, self.latency_s, self.latency_jitter_s,
                 self.accel_noise_density_ug_sqrt_hz, self.accel_bias_mg, self.fusion_kp_rad_s,
                 self.fusion_ki_rad_s2])
        _require(self.fusion in FUSIONS, where, f"fusion must be one of {', '.join(FUSIONS)}, got {self.fusion!r}")
        _require(all(math.isfinite(b) and abs(b) < STANDARD_GRAVITY_M_S2 for b in self.accel_bias_m_s2), where,
                 f"accel_bias_m_s2 must be finite and below g0 per axis, got {self.accel_bias_m_s2}")

    def gyro_noise_at(self, rate_hz: float) -> float:
        """White-noise standard deviation [rad/s] of one gyro sample at ``rate_hz``: density * sqrt(rate / 2)."""
        return math.radians(self.gyro_noise_density_deg_s_sqrt_hz) * math.sqrt(rate_hz / 2.0)

    def accel_noise_at(self, rate_hz: float) -> float:
        """White-noise standard deviation [m/s^2] of one accelerometer sample at ``rate_hz`` (as the gyro's)."""
        return self.accel_noise_density_ug_sqrt_hz * 1e-6 * STANDARD_GRAVITY_M_S2 * math.sqrt(rate_hz / 2.0)

    @property
    def gyro_noise_rad_s(self) -> float:
        """White-noise standard deviation of one gyro sample at ``gyro_rate_hz``."""
        return self.gyro_noise_at(self.gyro_rate_hz)


@dataclass(frozen=True)
class Camera:
    rate_hz: float
    noise_m: float
    latency_s: float
    dropout_rate_hz: float
    dropout_duration_s: float

    def check(self, where: str) -> None:
        _positive(where, "rate_hz", self.rate_hz)
        _nonneg(where, "noise_m/latency_s/dropout_*",
                [self.noise_m, self.latency_s, self.dropout_rate_hz, self.dropout_duration_s])


@dataclass(frozen=True)
class Sensors:
    pressure: PressureSensor
    imu: Imu
    camera: Camera


MECHANICS = ("pcc", "cosserat")  # the twin's truth mechanics ([twin] mechanics)


@dataclass(frozen=True)
class Twin:
    """What the twin's truth has beyond the estimator's model (design 4.1). Each extra can be off.

    ``model_equals_truth`` switches every extra and every deviation off at once.
    """

    model_equals_truth: bool
    spool_dynamics: bool
    tube_delay: bool
    coupling_n_m: float
    hysteresis_fraction: float
    hysteresis_time_s: float
    end_effector_mass_kg: float
    heat_exchange_time_s: float
    stiffness_spread: float
    geometry_spread_m: float
    imu_mounting_spread_deg: float
    integration_rate_hz: float
    regulator_kp_m2_pa: float
    regulator_ki_m2_pa_s: float
    # The truth's mechanics: "pcc" (Eq. 18 on the chamber lengths, PCC shape) or "cosserat" (a PyElastica rod
    # driven by the chamber pressures, models/twin/cosserat.py) with the rod's own parameters.
    mechanics: str
    rod_elements: int
    rod_radius_m: float
    rod_density_kg_m3: float
    rod_time_step_s: float
    rod_damping_1_s: float

    def check(self, where: str) -> None:
        _require(self.mechanics in MECHANICS, where, f"mechanics must be one of {', '.join(MECHANICS)}, "
                 f"got {self.mechanics!r}")
        _require(self.rod_elements >= 4, where, f"rod_elements must be >= 4, got {self.rod_elements}")
        _positive(where, "rod_radius_m/rod_density_kg_m3/rod_time_step_s",
                  [self.rod_radius_m, self.rod_density_kg_m3, self.rod_time_step_s])
        _nonneg(where, "rod_damping_1_s", self.rod_damping_1_s)
        _nonneg(where, "coupling/hysteresis/mass/heat exchange/spread values",
                [self.coupling_n_m, self.hysteresis_fraction, self.hysteresis_time_s, self.end_effector_mass_kg,
                 self.heat_exchange_time_s, self.stiffness_spread, self.geometry_spread_m,
                 self.imu_mounting_spread_deg])
        _require(self.stiffness_spread < 0.5, where, "stiffness_spread must be < 0.5")
        _positive(where, "integration_rate_hz/regulator_kp_m2_pa", [self.integration_rate_hz, self.regulator_kp_m2_pa])
        _nonneg(where, "regulator_ki_m2_pa_s", self.regulator_ki_m2_pa_s)


@dataclass(frozen=True)
class Estimator:
    """The factor graph's grid and noise (design 5)."""

    rate_hz: float
    lag_s: float
    pressure_process_pa_sqrt_s: float
    length_process_m_sqrt_s: float
    rate_process_m_s_sqrt_s: float
    gyro_bias_walk_deg_s_sqrt_s: float
    disturbance_m_s2: float
    disturbance_time_s: float
    imu_mounting_sigma_deg: float
    huber_k: float
    # The two-piece shape (``spa smooth --shape two-piece``, estimation/factors/shape.py): the gravity statics of
    # models/backbone.py (line density, one bending stiffness, a gain on it) as the prior of the shape state.
    shape_line_density_kg_m: float
    shape_bend_stiffness_n_m2: float
    shape_statics_gain: float
    shape_prior_sigma_rad: float
    shape_walk_rad_sqrt_s: float

    def check(self, where: str) -> None:
        _positive(where, "estimator values",
                  [self.rate_hz, self.lag_s, self.pressure_process_pa_sqrt_s, self.length_process_m_sqrt_s,
                   self.rate_process_m_s_sqrt_s, self.gyro_bias_walk_deg_s_sqrt_s, self.disturbance_m_s2,
                   self.disturbance_time_s, self.imu_mounting_sigma_deg, self.huber_k,
                   self.shape_bend_stiffness_n_m2, self.shape_prior_sigma_rad, self.shape_walk_rad_sqrt_s])
        _nonneg(where, "shape_line_density_kg_m/shape_statics_gain",
                [self.shape_line_density_kg_m, self.shape_statics_gain])


@dataclass(frozen=True)
class Controller:
    """The closed loop's gains (Sec. 5, Fig. 1; controllers/), SI.

    rate_hz: the control rate f_c (Eq. 54); smc_feasible_error_pa: ``p~_max`` of Eq. 54 [Pa] (the boundary
    layer for n = 1); smc_max_gain_m2: ``xi`` of Eq. 53 [m^2] (at most the valve's largest input);
    pi_kp_m2_pa [m^2/Pa], pi_ti_s [s]: the PI pressure baseline of Table 2; length_kp_pa_m [Pa/m],
    length_ti_s, length_td_s [s]: the three chambers' length PIDs (Sec. 5.2, controllers/tuning.py) on
    lengths at the control rate (the truth, the estimators' "now"); static_length_*: the same PIDs tuned for
    the static model's lengths (the IMU's 40 Hz behind its latency: ``spa control --feedback static``);
    derivative_filter: N of the derivative low pass ``Td / N``; valve_blend_input_m2: the dead-band blend
    of ``models.valve.command_voltage_kernel`` [m^2].
    """

    rate_hz: float
    smc_feasible_error_pa: float
    smc_max_gain_m2: float
    pi_kp_m2_pa: float
    pi_ti_s: float
    length_kp_pa_m: tuple[float, float, float]
    length_ti_s: tuple[float, float, float]
    length_td_s: tuple[float, float, float]
    static_length_kp_pa_m: tuple[float, float, float]
    static_length_ti_s: tuple[float, float, float]
    static_length_td_s: tuple[float, float, float]
    derivative_filter: float
    valve_blend_input_m2: float

    def check(self, where: str) -> None:
        _positive(where, "controller values",
                  [self.rate_hz, self.smc_feasible_error_pa, self.smc_max_gain_m2, self.pi_kp_m2_pa, self.pi_ti_s,
                   *self.length_kp_pa_m, *self.length_ti_s, *self.static_length_kp_pa_m, *self.static_length_ti_s,
                   self.derivative_filter, self.valve_blend_input_m2])
        _nonneg(where, "length_td_s", [*self.length_td_s, *self.static_length_td_s])


@dataclass(frozen=True)
class Params:
    gas: Gas
    geometry: Geometry
    valve: Valve
    tube: Tube
    chamber: Chamber
    sensors: Sensors
    twin: Twin
    estimator: Estimator
    controller: Controller

    def replace(self, **changes) -> Params:
        """A copy with some sections replaced: ``p.replace(geometry=g)``."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        """Plain nested dict (lists for tuples): TOML-writable, and stored in every log."""
        return _to_plain(self)


# --- loading -------------------------------------------------------------------------------------


def _to_plain(obj):
    if dataclasses.is_dataclass(obj):
        return {f.name: _to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, tuple):
        return [_to_plain(v) for v in obj]
    return obj


def _convert(value, tp, where: str):
    """Convert a TOML value to the annotated type ``tp``, or raise ParamError."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        _require(isinstance(value, dict), where, f"expected a table, got {type(value).__name__}")
        return build(tp, value, where)
    if tp is bool:
        _require(isinstance(value, bool), where, f"expected true or false, got {value!r}")
        return value
    if tp is float:
        _require(isinstance(value, (int, float)) and not isinstance(value, bool), where,
                 f"expected a number, got {value!r}")
        _require(math.isfinite(float(value)), where, f"expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        _require(isinstance(value, int) and not isinstance(value, bool), where, f"expected an integer, got {value!r}")
        return value
    if tp is str:
        _require(isinstance(value, str), where, f"expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        _require(isinstance(value, list), where, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        _require(len(value) == len(args), where, f"expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True)))
    raise TypeError(f"unsupported annotation {tp}")  # a programming error in the tree, not user input


def build(cls, table: dict, where: str = ""):
    """Build dataclass ``cls`` from a (partial) TOML table; missing keys take the defaults."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        known = ", ".join(sorted(names))
        raise ParamError(f"{where or 'top level'}: unknown key {unknown[0]!r} (known: {known})")
    kwargs = {k: _convert(v, hints[k], f"{where}.{k}" if where else k) for k, v in table.items()}
    obj = cls(**kwargs)
    check = getattr(obj, "check", None)
    if check is not None:
        check(f"[{where}]" if where else "[top level]")
    return obj


def _merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for k, v in override.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ParamError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ParamError(f"{path}: is a directory, not a parameter file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ParamError(f"{path}: not valid TOML ({exc})") from None
    except OSError as exc:
        raise ParamError(f"{path}: cannot read ({exc.strerror})") from None


def from_dict(table: dict, source: str = "parameters") -> Params:
    """Params from a nested dict laid over the defaults (the form stored in logs)."""
    try:
        return build(Params, _merge(_read_toml(DEFAULT_PARAMS_PATH), table))
    except ParamError as exc:
        raise ParamError(f"{source}: {exc}") from None


def load(path: str | Path | None = None) -> Params:
    """The default parameters, or those of ``path`` laid over the defaults (a partial file is fine)."""
    if path is None:
        return from_dict({}, str(DEFAULT_PARAMS_PATH))
    return from_dict(_read_toml(Path(path)), str(path))


@functools.lru_cache(maxsize=1)
def default() -> Params:
    """The bundled default parameters (cached: Params is immutable)."""
    return load(None)
