"""The schemas of the log's channels: the ``spa.*`` message schemas (composed here from their
fields) and the official Foxglove ones (``foxglove/*.json``, vendored unmodified from
github.com/foxglove/foxglove-sdk ``schemas/jsonschema``, MIT licence in ``foxglove/LICENSE``).

A field kind: 0 = one number, k > 0 = a list of k numbers, "str" = a string, "xyz"/"xyzw" = an
object of named numbers (flattened to "name.x", ...), "*" = an optional object of any named numbers.
"""

from __future__ import annotations

import re
from importlib import resources

import numpy as np
import orjson

from models.series import Series

_TIME_DESCRIPTION = "Sample time: when the sensor sampled (or the time the state refers to)"
_STATE_FIELDS = (
    ("pressure_pa", 3, "Absolute chamber pressures p1, p2, p3 [Pa]"),
    ("length_m", 3, "Chamber lengths l1, l2, l3 [m]"),
    ("length_rate_m_s", 3, "Chamber length rates l'1, l'2, l'3 [m/s]"),
    ("arc_length_m", 0, "PCC arc length l_a of the neutral axis (Eq. 24) [m]"),
    ("phi_rad", 0, "PCC bending direction phi in [0, 2 pi) (Eq. 25) [rad]"),
    ("theta_rad", 0, "PCC bending angle theta >= 0 (Eq. 26-27) [rad]"),
    ("tip_position_m", "xyz", "Tip position base_p_tip in the base frame (CF)0, z up (Eq. 12) [m]"),
    ("marker_position_m", "xyz", "Marker position cam_p_marker in the camera frame (Eq. 45-46) [m]"),
)
_SPA_MESSAGES: dict[str, tuple[str, tuple]] = {
    "spa.Pressure": ("Pressures measured on the bench (absolute)", (
        ("chamber_pa", 3, "Absolute pressures in chambers 1, 2, 3 [Pa]"),
        ("supply_pa", 0, "Absolute supply pressure [Pa]"),
        ("atmosphere_pa", 0, "Absolute ambient pressure [Pa]"),
    )),
    "spa.ValveCommand": ("Commands sent to the three proportional valves", (
        ("input_m2", 3, "Valve input u = c_f A per chamber, signed: > 0 connects the supply, "
                        "< 0 connects the atmosphere [m^2]"),
        ("voltage_v", 3, "Command voltage per valve [V]"),
    )),
    "spa.ImuOrientation": ("Orientation from the IMU's on-chip fusion", (
        ("orientation", "xyzw", "world_R_imu as a unit quaternion (x, y, z, w); world z is up"),
    )),
    "spa.ImuGyro": ("Angular velocity measured by the IMU's gyroscope", (
        ("angular_velocity_rad_s", "xyz", "Angular velocity in the IMU frame [rad/s]"),
    )),
    "spa.ImuAccel": ("Specific force measured by the IMU's accelerometer", (
        ("linear_acceleration_m_s2", "xyz", "Specific force (acceleration minus gravity; +g up at rest) in the IMU "
                                            "frame [m/s^2]"),
    )),
    "spa.MarkerPosition": ("Marker position measured by the motion-capture camera", (
        ("position_m", "xyz", "Marker position cam_p_marker in the camera frame [m]"),
    )),
    "spa.ChamberState": ("True state of the digital twin (evaluation only)", _STATE_FIELDS + (
        ("gyro_bias_rad_s", 3, "True gyro bias in the IMU frame [rad/s]"),
    )),
    "spa.ChamberEstimate": ("Estimated chamber state with its uncertainty", _STATE_FIELDS + (
        ("covariance", 81, "9x9 covariance of x = (p1, p2, p3, l1, l2, l3, l'1, l'2, l'3) in SI units "
                           "(Pa, m, m/s), row-major"),
        ("marker_covariance_m2", 9, "3x3 covariance of marker_position_m, row-major [m^2]"),
        ("status", "*", "Estimator status: optional named numbers"),
    )),
    "spa.ControlReference": ("Set points of every loop level of a closed-loop run (spa control)", (
        ("kind", "str", "What the scenario sets: pressure [Pa absolute] or length [m] per chamber"),
        ("reference", 3, "The scenario's set points per chamber, clipped to the reachable range [Pa or m]"),
        ("reference_rate", 3, "Their rates [Pa/s or m/s] (0 at steps and where clipped)"),
        ("clipped", 3, "1 where the set point was clipped to the reachable range, else 0"),
        ("pressure_ref_pa", 3, "The pressure loop's set points: the length PIDs' outputs or the scenario's [Pa]"),
        ("marker_position_m", "xyz", "The camera marker position the set points put the actuator at (Eq. 13, "
                                     "45-46) [m]"),
    )),
}
FLAT_FIELDS: dict[str, tuple] = {name: fields for name, (_, fields) in _SPA_MESSAGES.items()}
FLAT_FIELDS["foxglove.FrameTransform"] = (
    ("parent_frame_id", "str", ""), ("child_frame_id", "str", ""),
    ("translation", "xyz", ""), ("rotation", "xyzw", ""),
)
SCENE = "foxglove.SceneUpdate"

_TOPIC_SCHEMAS = {
    "/bench/pressure": "spa.Pressure",
    "/bench/valve_command": "spa.ValveCommand",
    "/imu/orientation": "spa.ImuOrientation",
    "/imu/gyro": "spa.ImuGyro",
    "/imu/accel": "spa.ImuAccel",
    "/camera/marker": "spa.MarkerPosition",
    "/truth/state": "spa.ChamberState",
    "/visual/actuator": SCENE,
    "/tf": "foxglove.FrameTransform",
    "/visual/camera": SCENE,
    "/visual/frames/camera": "foxglove.FrameTransform",
    "/visual/frames/imu": "foxglove.FrameTransform",
    "/control/reference": "spa.ControlReference",
}
_TOPIC_PATTERNS = ((re.compile(r"/estimate/[^/]+/state"), "spa.ChamberEstimate"),
                   (re.compile(r"/estimate/[^/]+/tf"), "foxglove.FrameTransform"),
                   (re.compile(r"/visual/estimate/[^/]+"), SCENE))


def schema_for_topic(topic: str) -> str | None:
    """The schema name a well-known topic must use (``/estimate/<method>/state`` too), else None."""
    if topic in _TOPIC_SCHEMAS:
        return _TOPIC_SCHEMAS[topic]
    return next((name for pattern, name in _TOPIC_PATTERNS if pattern.fullmatch(topic)), None)


def _time_schema(description: str) -> dict:
    return {"type": "object", "title": "time",
            "properties": {"sec": {"type": "integer", "minimum": 0},
                           "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
            "description": description}


def _spa_schema(name: str, description: str, fields: tuple) -> dict:
    number = {"type": ["number", "null"], "description": "null stands for NaN"}
    props = {"timestamp": _time_schema(_TIME_DESCRIPTION)}
    required = ["timestamp"]
    for key, kind, text in fields:
        if kind == 0:
            props[key] = {**number, "description": text}
        elif isinstance(kind, int):
            props[key] = {"type": "array", "items": number, "minItems": kind, "maxItems": kind, "description": text}
        elif kind == "*":
            props[key] = {"type": "object", "additionalProperties": number, "description": text}
            continue
        else:
            props[key] = {"type": "object", "properties": {a: number for a in kind}, "required": list(kind),
                          "description": text}
        required.append(key)
    return {"title": name, "description": description, "type": "object", "properties": props, "required": required}


# The official Foxglove JSON schemas (foxglove-sdk, schemas/jsonschema/*.json), composed from their


def _foxglove_text(name: str) -> bytes:
    return resources.files(__name__).joinpath("foxglove", f"{name}.json").read_bytes()


FOXGLOVE_FILES = {"foxglove.SceneUpdate": "SceneUpdate", "foxglove.FrameTransform": "FrameTransform"}
# The schema texts a log embeds: the official Foxglove files byte for byte, the spa ones as compact JSON.
SCHEMA_TEXTS: dict[str, bytes] = {name: orjson.dumps(_spa_schema(name, text, fields))
                                  for name, (text, fields) in _SPA_MESSAGES.items()}
SCHEMA_TEXTS |= {name: _foxglove_text(file) for name, file in FOXGLOVE_FILES.items()}
SCHEMAS: dict[str, dict] = {name: orjson.loads(text) for name, text in SCHEMA_TEXTS.items()}


def check_schema(topic: str, schema_name: str) -> None:
    """Raise ValueError unless ``schema_name`` is known and the one ``topic`` must use (if any)."""
    expected = schema_for_topic(topic)
    if expected is not None and expected != schema_name:
        raise ValueError(f"{topic}: schema must be {expected}, got {schema_name}")
    if schema_name not in SCHEMA_TEXTS:
        raise ValueError(f"{topic}: unknown schema {schema_name!r} (known: {', '.join(sorted(SCHEMA_TEXTS))})")


def empty_fields(schema_name: str) -> dict[str, np.ndarray]:
    """The required fields of a schema with no samples (a channel without messages)."""
    if schema_name == SCENE:
        return {"arc_points_m": np.zeros((0, 0, 3)), "color_rgba": np.zeros((0, 4)), "entity_id": np.zeros(0, str),
                "frame_id": np.zeros(0, str)}
    out = {}
    for key, kind, _ in FLAT_FIELDS.get(schema_name, ()):
        if kind == "str":
            out[key] = np.zeros(0, str)
        elif kind in ("xyz", "xyzw"):
            out |= {f"{key}.{a}": np.zeros(0) for a in kind}
        elif kind != "*":
            out[key] = np.zeros((0, kind) if kind else 0)
    return out


def expected_fields(topic: str, schema_name: str, series: Series) -> None:
    """Raise ValueError unless ``series.fields`` are exactly what ``schema_name`` needs."""
    fields = series.fields
    n = len(series)
    shapes: dict[str, str | tuple[int | None, ...]]
    optional: dict[str, tuple[int | None, ...]]
    if schema_name == SCENE:
        shapes = {"arc_points_m": (n, None, 3), "color_rgba": (n, 4), "entity_id": "str", "frame_id": "str"}
        optional = {"marker_points_m": (n, None, 3)}
    elif schema_name in FLAT_FIELDS:
        shapes, optional = {}, {}
        for key, kind, _ in FLAT_FIELDS[schema_name]:
            if kind == "*":
                optional |= {name: (n,) for name in fields if name.startswith(key + ".") and name.count(".") == 1}
            elif isinstance(kind, str) and kind != "str":
                shapes |= {f"{key}.{a}": (n,) for a in kind}
            else:
                shapes[key] = "str" if kind == "str" else (n,) if kind == 0 else (n, kind)
    else:
        raise ValueError(f"{topic}: unknown schema {schema_name!r} (known: {', '.join(sorted(SCHEMAS))})")
    missing = sorted(set(shapes) - set(fields))
    unknown = sorted(set(fields) - set(shapes) - set(optional))
    if missing or unknown:
        raise ValueError(f"{topic}: {schema_name} fields do not match: missing {missing}, unknown {unknown}")
    for name, values in fields.items():
        shape = shapes[name] if name in shapes else optional[name]
        if isinstance(shape, str):  # "str"
            if values.ndim != 1 or values.dtype.kind not in "UO":
                raise ValueError(f"{topic}: field {name!r} must be ({n},) strings")
            continue
        if values.dtype.kind not in "biuf" or len(shape) != values.ndim or any(
                s is not None and s != v for s, v in zip(shape, values.shape, strict=True)):
            raise ValueError(f"{topic}: field {name!r} has shape {values.shape} {values.dtype}, expected {shape}")
        if values.dtype.kind == "f" and np.isinf(values).any():
            raise ValueError(f"{topic}: field {name!r} contains inf, which a JSON log cannot store")
