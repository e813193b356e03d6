"""MCAP logs: the only MCAP code in the project. The format is specified in ``logs/README.md``.

A log holds channels of JSON messages (``jsonschema`` schemas, zstd chunks, every index and the
summary), metadata records and attachments. In memory a channel is a :class:`models.series.Series`:
``sample_time_s`` is the message's ``timestamp`` (when the sensor sampled), ``arrival_time_s`` is the
MCAP ``log_time`` (when the sample reached the bench computer). Times are float seconds at this API
and integer nanoseconds only inside this module.

JSON has no NaN: a NaN value is written as ``null`` and ``null`` reads back as NaN. Infinities cannot
be stored and are rejected.

Messages are written and read in bulk, by numba kernels, because the mcap package's per-message
``Writer`` and reader are far too slow for a 10-minute log. Writing serialises each field of a
channel with one ``orjson`` call and interleaves those texts with the channel's JSON literals into
the records; threads compress the chunks. Reading parses each channel's messages against a template
(its first message with the numbers cut out), converting the numbers exactly; messages that do not
fit it are decoded by orjson. Threads decompress and parse the next chunks. Every other record uses
the mcap package's record classes, and the files are ordinary MCAP files that any reader (mcap,
Foxglove) opens.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import gc
import io
import math
import operator
import os
import platform
import re
import struct
import threading
import tomllib
import zlib
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import orjson
import zstandard
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, ChunkIndex, DataEnd, Footer, Header, Metadata, MetadataIndex,
                          Schema, Statistics, SummaryOffset)
from mcap.records import Channel as McapChannel
from numba import njit

from models.series import Series
from models.errors import SpaError


class LogError(SpaError):
    """A log that cannot be read or written: the message is one line for the user."""


@dataclass
class Channel:
    """One channel to write: ``series`` fields must match the schema (see :func:`schema_for_topic`)."""

    topic: str
    schema_name: str
    series: Series


@dataclass
class LogData:
    """What :func:`read_log` found. ``damage`` is None for an intact log, else what was salvaged."""

    path: str
    channels: dict[str, Series]
    schemas: dict[str, str]
    metadata: dict[str, dict[str, str]]
    attachments: dict[str, bytes]
    damage: str | None
    file_size_bytes: int

    def params(self, name: str = "params.toml"):
        """The :class:`models.params.Params` stored in attachment ``name`` (laid over the defaults)."""
        from models import params as model_params

        if name not in self.attachments:
            raise LogError(f"{self.path}: the log has no attachment {name!r}")
        try:
            table = tomllib.loads(self.attachments[name].decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise LogError(f"{self.path}: attachment {name!r} is not valid TOML ({exc})") from None
        return model_params.from_dict(table, source=f"{self.path}:{name}")


# --- schemas --------------------------------------------------------------------------------------
# A field kind: 0 = one number, k > 0 = a list of k numbers, "str" = a string, "xyz"/"xyzw" = an
# object of named numbers (flattened to "name.x", ...), "*" = an optional object of any named numbers.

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
}
_FLAT_FIELDS: dict[str, tuple] = {name: fields for name, (_, fields) in _SPA_MESSAGES.items()}
_FLAT_FIELDS["foxglove.FrameTransform"] = (
    ("parent_frame_id", "str", ""), ("child_frame_id", "str", ""),
    ("translation", "xyz", ""), ("rotation", "xyzw", ""),
)
_SCENE = "foxglove.SceneUpdate"

_TOPIC_SCHEMAS = {
    "/bench/pressure": "spa.Pressure",
    "/bench/valve_command": "spa.ValveCommand",
    "/imu/orientation": "spa.ImuOrientation",
    "/imu/gyro": "spa.ImuGyro",
    "/camera/marker": "spa.MarkerPosition",
    "/truth/state": "spa.ChamberState",
    "/visual/actuator": _SCENE,
    "/tf": "foxglove.FrameTransform",
}
_TOPIC_PATTERNS = ((re.compile(r"/estimate/[^/]+/state"), "spa.ChamberEstimate"),
                   (re.compile(r"/visual/estimate/[^/]+"), _SCENE))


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
# repeated parts. The optional top-level "message_id"/"lineage" of the newest SceneUpdate are left out.
def _fox_vector(title: str, item: str, axes: str, description: str) -> dict:
    return {"title": title, "description": description, "type": "object",
            "properties": {a: {"type": "number", "description": f"{a} {item}"} for a in axes},
            "required": list(axes)}


def _fox_vector3(description: str) -> dict:
    return _fox_vector("foxglove.Vector3", "coordinate length", "xyz", description)


def _fox_quaternion(description: str) -> dict:
    return _fox_vector("foxglove.Quaternion", "value", "xyzw", description)


def _fox_point3() -> dict:
    return _fox_vector("foxglove.Point3", "coordinate position", "xyz", "A point representing a position in 3D space")


def _fox_color(description: str) -> dict:
    names = ("Red", "Green", "Blue", "Alpha")
    return {"title": "foxglove.Color", "description": description, "type": "object",
            "properties": {k: {"type": "number", "description": f"{n} value between 0 and 1"}
                           for k, n in zip("rgba", names)},
            "required": list("rgba")}


def _fox_pose(description: str) -> dict:
    return {"title": "foxglove.Pose", "description": description, "type": "object",
            "properties": {"position": _fox_vector3("Point denoting position in 3D space"),
                           "orientation": _fox_quaternion("Quaternion denoting orientation in 3D space")},
            "required": ["position", "orientation"]}


def _fox_object(title: str, description: str, properties: dict) -> dict:
    return {"title": title, "description": description, "type": "object", "properties": properties,
            "required": list(properties)}


def _fox_array(items: dict, description: str) -> dict:
    return {"type": "array", "items": items, "description": description}


def _fox(type_: str, description: str) -> dict:
    return {"type": type_, "description": description}


def _fox_enum(title: str, description: str, options: tuple) -> dict:
    return {"title": title, "description": description,
            "oneOf": [{"title": n, "const": i, "description": d} for i, (n, d) in enumerate(options)]}


def _fox_indices() -> dict:
    return _fox_array({"type": "integer", "minimum": 0},
                      "Indices into the `points` and `colors` attribute arrays, which can be used to avoid "
                      "duplicating attribute data.\n\nIf omitted or empty, indexing will not be used. This default "
                      "behavior is equivalent to specifying [0, 1, ..., N-1] for the indices (where N is the "
                      "number of `points` provided).")


def _foxglove_scene_update() -> dict:
    rgba = _fox_color("A color in RGBA format")
    entity = _fox_object("foxglove.SceneEntity", "A visual element in a 3D scene. An entity may be composed of "
                         "multiple primitives which all share the same frame of reference.", {
        "timestamp": _time_schema("Timestamp of the entity"),
        "frame_id": _fox("string", "Frame of reference"),
        "id": _fox("string", "Identifier for the entity. A entity will replace any prior entity on the same topic "
                             "with the same `id`."),
        "lifetime": {"type": "object", "title": "duration",
                     "properties": {"sec": {"type": "integer"},
                                    "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
                     "description": "Length of time (relative to `timestamp`) after which the entity should be "
                                    "automatically removed. Zero value indicates the entity should remain visible "
                                    "until it is replaced or deleted."},
        "frame_locked": _fox("boolean", "Whether the entity should keep its location in the fixed frame (false) or "
                                        "follow the frame specified in `frame_id` as it moves relative to the fixed "
                                        "frame (true)"),
        "metadata": _fox_array(_fox_object("foxglove.KeyValuePair", "A key with its associated value", {
            "key": _fox("string", "Key"), "value": _fox("string", "Value")}),
            "Additional user-provided metadata associated with the entity. Keys must be unique."),
        "arrows": _fox_array(_fox_object("foxglove.ArrowPrimitive", "A primitive representing an arrow", {
            "pose": _fox_pose("Position of the arrow's tail and orientation of the arrow. Identity orientation "
                              "means the arrow points in the +x direction."),
            "shaft_length": _fox("number", "Length of the arrow shaft"),
            "shaft_diameter": _fox("number", "Diameter of the arrow shaft"),
            "head_length": _fox("number", "Length of the arrow head"),
            "head_diameter": _fox("number", "Diameter of the arrow head"),
            "color": _fox_color("Color of the arrow")}), "Arrow primitives"),
        "cubes": _fox_array(_fox_object("foxglove.CubePrimitive", "A primitive representing a cube or rectangular "
                                        "prism", {
            "pose": _fox_pose("Position of the center of the cube and orientation of the cube"),
            "size": _fox_vector3("Size of the cube along each axis"),
            "color": _fox_color("Color of the cube")}), "Cube primitives"),
        "spheres": _fox_array(_fox_object("foxglove.SpherePrimitive", "A primitive representing a sphere or "
                                          "ellipsoid", {
            "pose": _fox_pose("Position of the center of the sphere and orientation of the sphere"),
            "size": _fox_vector3("Size (diameter) of the sphere along each axis"),
            "color": _fox_color("Color of the sphere")}), "Sphere primitives"),
        "cylinders": _fox_array(_fox_object("foxglove.CylinderPrimitive", "A primitive representing a cylinder, "
                                            "elliptic cylinder, or truncated cone", {
            "pose": _fox_pose("Position of the center of the cylinder and orientation of the cylinder. The flat "
                              "face(s) are perpendicular to the z-axis."),
            "size": _fox_vector3("Size of the cylinder's bounding box"),
            "bottom_scale": _fox("number", "0-1, ratio of the diameter of the cylinder's bottom face (min z) to the "
                                           "bottom of the bounding box"),
            "top_scale": _fox("number", "0-1, ratio of the diameter of the cylinder's top face (max z) to the top "
                                        "of the bounding box"),
            "color": _fox_color("Color of the cylinder")}), "Cylinder primitives"),
        "lines": _fox_array(_fox_object("foxglove.LinePrimitive", "A primitive representing a series of points "
                                        "connected by lines", {
            "type": _fox_enum("foxglove.LineType", "Drawing primitive to use for lines", (
                ("LINE_STRIP", "Connected line segments: 0-1, 1-2, ..., (n-1)-n"),
                ("LINE_LOOP", "Closed polygon: 0-1, 1-2, ..., (n-1)-n, n-0"),
                ("LINE_LIST", "Individual line segments: 0-1, 2-3, 4-5, ..."))),
            "pose": _fox_pose("Origin of lines relative to reference frame"),
            "thickness": _fox("number", "Line thickness"),
            "scale_invariant": _fox("boolean", "Indicates whether `thickness` is a fixed size in screen pixels "
                                               "(true), or specified in world coordinates and scales with distance "
                                               "from the camera (false)"),
            "points": _fox_array(_fox_point3(), "Points along the line"),
            "color": _fox_color("Solid color to use for the whole line. Ignored if `colors` is non-empty."),
            "colors": _fox_array(rgba, "Per-point colors (if non-empty, must have the same length as `points`)."),
            "indices": _fox_indices()}), "Line primitives"),
        "triangles": _fox_array(_fox_object("foxglove.TriangleListPrimitive", "A primitive representing a set of "
                                            "triangles or a surface tiled by triangles", {
            "pose": _fox_pose("Origin of triangles relative to reference frame"),
            "points": _fox_array(_fox_point3(), "Vertices to use for triangles, interpreted as a list of triples "
                                                "(0-1-2, 3-4-5, ...)"),
            "color": _fox_color("Solid color to use for the whole shape. Ignored if `colors` is non-empty."),
            "colors": _fox_array(rgba, "Per-vertex colors (if specified, must have the same length as `points`)."),
            "indices": _fox_indices()}), "Triangle list primitives"),
        "texts": _fox_array(_fox_object("foxglove.TextPrimitive", "A primitive representing a text label", {
            "pose": _fox_pose("Position of the center of the text box and orientation of the text. Identity "
                              "orientation means the text is oriented in the xy-plane and flows from -x to +x."),
            "billboard": _fox("boolean", "Whether the text should respect `pose.orientation` (false) or always face "
                                         "the camera (true)"),
            "font_size": _fox("number", "Font size (height of one line of text)"),
            "scale_invariant": _fox("boolean", "Indicates whether `font_size` is a fixed size in screen pixels "
                                               "(true), or specified in world coordinates and scales with distance "
                                               "from the camera (false)"),
            "color": _fox_color("Color of the text"),
            "text": _fox("string", "Text")}), "Text primitives"),
        "models": _fox_array(_fox_object("foxglove.ModelPrimitive", "A primitive representing a 3D model file "
                                         "loaded from an external URL or embedded data", {
            "pose": _fox_pose("Origin of model relative to reference frame"),
            "scale": _fox_vector3("Scale factor to apply to the model along each axis"),
            "color": _fox_color("Solid color to use for the whole model if `override_color` is true."),
            "override_color": _fox("boolean", "Whether to use the color specified in `color` instead of any "
                                              "materials embedded in the original model."),
            "url": _fox("string", "URL pointing to model file. One of `url` or `data` should be non-empty."),
            "media_type": _fox("string", "[Media type](https://developer.mozilla.org/en-US/docs/Web/HTTP/Basics_of_"
                                         "HTTP/MIME_types) of embedded model (e.g. `model/gltf-binary`). Required if "
                                         "`data` is provided instead of `url`. Overrides the inferred media type if "
                                         "`url` is provided."),
            "data": {"type": "string", "contentEncoding": "base64",
                     "description": "Embedded model. One of `url` or `data` should be non-empty. If `data` is "
                                    "non-empty, `media_type` must be set to indicate the type of the data."}}),
            "Model primitives"),
    })
    deletion = _fox_object("foxglove.SceneEntityDeletion", "Command to remove previously published entities", {
        "timestamp": _time_schema("Timestamp of the deletion. Only matching entities earlier than this timestamp "
                                  "will be deleted."),
        "type": _fox_enum("foxglove.SceneEntityDeletionType", "Type of deletion action to perform", (
            ("MATCHING_ID", "Delete the existing entity on the same topic that has the provided `id`"),
            ("ALL", "Delete all existing entities on the same topic"))),
        "id": _fox("string", "Identifier which must match if `type` is `MATCHING_ID`.")})
    return _fox_top("foxglove.SceneUpdate", "An update to the entities displayed in a 3D scene", {
        "deletions": _fox_array(deletion, "Scene entities to delete"),
        "entities": _fox_array(entity, "Scene entities to add or replace")})


def _foxglove_frame_transform() -> dict:
    return _fox_top("foxglove.FrameTransform", "A transform between two reference frames in 3D space. The transform "
                    "defines the position and orientation of a child frame within a parent frame. Foxglove applies "
                    "the translation first and then the rotation.\n\nExamples:\n\nExample 1: With translation (x=1, "
                    "y=0, z=0) and identity rotation (x=0, y=0, z=0, w=1), a point at (x=0, y=0, z=0) in the child "
                    "frame maps to (x=1, y=0, z=0) in the parent frame.\n\nExample 2: With translation (x=1, y=2, "
                    "z=0) and a 90-degree rotation around the z-axis (x=0, y=0, z=0.707, w=0.707), a point at (x=1, "
                    "y=0, z=0) in the child frame maps to (x=-1, y=3, z=0) in the parent frame.", {
        "timestamp": _time_schema("Timestamp of transform"),
        "parent_frame_id": _fox("string", "Name of the parent frame"),
        "child_frame_id": _fox("string", "Name of the child frame"),
        "translation": _fox_vector3("Translation component of the transform, representing the position of the "
                                    "child frame's origin in the parent frame."),
        "rotation": _fox_quaternion("Rotation component of the transform, representing the orientation of the "
                                    "child frame in the parent frame")})


def _fox_top(title: str, description: str, properties: dict) -> dict:
    return {"title": title, "description": description,
            "$comment": "Generated by https://github.com/foxglove/foxglove-sdk", "type": "object",
            "properties": properties, "required": list(properties)}


SCHEMAS: dict[str, dict] = {name: _spa_schema(name, text, fields) for name, (text, fields) in _SPA_MESSAGES.items()}
SCHEMAS[_SCENE] = _foxglove_scene_update()
SCHEMAS["foxglove.FrameTransform"] = _foxglove_frame_transform()


# --- visual builders ------------------------------------------------------------------------------

ARC_THICKNESS_M = 0.004
MARKER_DIAMETER_M = 0.008


def arc_scene_update(sample_time_s, arc_points_m, entity_id: str, frame_id: str, color_rgba,
                     marker_points_m=None) -> Series:
    """A ``foxglove.SceneUpdate`` series: per sample one entity with the arc as a line strip.

    ``arc_points_m`` (N, n, 3) in ``frame_id``; ``marker_points_m`` (N, m, 3), drawn as spheres of
    :data:`MARKER_DIAMETER_M`; ``color_rgba`` 4 values in [0, 1]. Arrival time = sample time.
    """
    t = np.asarray(sample_time_s, dtype=float).reshape(-1)
    n = t.size
    arc = np.asarray(arc_points_m, dtype=float)
    if arc.ndim != 3 or arc.shape[0] != n or arc.shape[2] != 3:
        raise ValueError(f"arc_points_m has shape {arc.shape}, expected ({n}, n, 3)")
    fields = {"arc_points_m": arc,
              "color_rgba": np.broadcast_to(np.asarray(color_rgba, dtype=float), (n, 4)).copy(),
              "entity_id": np.full(n, entity_id), "frame_id": np.full(n, frame_id)}
    if marker_points_m is not None:
        fields["marker_points_m"] = np.asarray(marker_points_m, dtype=float).reshape(n, -1, 3)
    return Series(t, t, fields)


def frame_transforms(sample_time_s, translation, rotation_xyzw, parent: str, child: str) -> Series:
    """A ``foxglove.FrameTransform`` series: ``parent_T_child`` from translation (N, 3) [m] and
    rotation (N, 4) as a quaternion (x, y, z, w). Arrival time = sample time."""
    t = np.asarray(sample_time_s, dtype=float).reshape(-1)
    n = t.size
    p = np.asarray(translation, dtype=float).reshape(n, 3)
    q = np.asarray(rotation_xyzw, dtype=float).reshape(n, 4)
    fields = {"parent_frame_id": np.full(n, parent), "child_frame_id": np.full(n, child)}
    fields |= {f"translation.{a}": p[:, i] for i, a in enumerate("xyz")}
    fields |= {f"rotation.{a}": q[:, i] for i, a in enumerate("xyzw")}
    return Series(t, t, fields)


# --- metadata -------------------------------------------------------------------------------------


def _version(package: str) -> str:
    try:
        return importlib_metadata.version(package)
    except importlib_metadata.PackageNotFoundError:
        return "not installed"


def provenance(created_by: str, **extra: object) -> dict[str, dict[str, str]]:
    """The ``spa`` metadata record: who wrote the log, ``extra`` (seed, scenario, ...) and versions."""
    record = {"created_by": created_by, **{k: str(v) for k, v in extra.items()},
              "spa_version": _version("spa-estimation"), "python": platform.python_version(),
              "numpy": _version("numpy"), "gtsam": _version("gtsam"), "mcap": _version("mcap")}
    return {"spa": record}


# --- writing --------------------------------------------------------------------------------------

_MAGIC = b"\x89MCAP0\r\n"
_CHUNK_BYTES = 1 << 20
_WINDOW_RECORDS = 1 << 16  # messages serialised at a time; their chunks compress while the next are made
_LOOKAHEAD = 4  # chunks opened by threads ahead of the reader
_THREADS = min(4, os.cpu_count() or 1)  # that compress chunks while messages are made, or open them while read
_NS = 1_000_000_000
_MESSAGE_HEADER = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
                            ("log_time", "<u8"), ("publish_time", "<u8")])  # 31 bytes, packed
_HEADER_SIZE = _MESSAGE_HEADER.itemsize
_CHUNK_HEADER = struct.Struct("<BQQQQII4sQ")  # opcode, length, start/end time, size, CRC, "zstd", data length
_NUMBER, _ROW, _STRING = 0, 1, 2  # slot kinds: JSON text "[a,b]", "[[a,b],[c,d]]" or '["a","b"]'


def _to_ns(t_s: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(t_s)) or np.any(t_s < 0):
        raise ValueError(f"{what} must be finite and >= 0")
    return np.rint(t_s * 1e9).astype(np.int64)


def _expected_fields(topic: str, schema_name: str, series: Series) -> None:
    """Raise ValueError unless ``series.fields`` are exactly what ``schema_name`` needs."""
    fields = series.fields
    n = len(series)
    if schema_name == _SCENE:
        shapes = {"arc_points_m": (n, None, 3), "color_rgba": (n, 4), "entity_id": "str", "frame_id": "str"}
        optional = {"marker_points_m": (n, None, 3)}
    elif schema_name in _FLAT_FIELDS:
        shapes, optional = {}, {}
        for key, kind, _ in _FLAT_FIELDS[schema_name]:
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
        shape = shapes.get(name, optional.get(name))
        if shape == "str":
            if values.ndim != 1 or values.dtype.kind not in "UO":
                raise ValueError(f"{topic}: field {name!r} must be ({n},) strings")
            continue
        if values.dtype.kind not in "biuf" or len(shape) != values.ndim or any(
                s is not None and s != v for s, v in zip(shape, values.shape)):
            raise ValueError(f"{topic}: field {name!r} has shape {values.shape} {values.dtype}, expected {shape}")
        if values.dtype.kind == "f" and np.isinf(values).any():
            raise ValueError(f"{topic}: field {name!r} contains inf, which a JSON log cannot store")


class _Template:
    """Messages of one channel: JSON literals interleaved with slots, each slot a column of values
    serialised by one orjson call, which :func:`_fill_records` interleaves (no Python object per
    message)."""

    def __init__(self) -> None:
        self.literals: list[bytes] = [b""]  # one more than slots
        self.columns: list[bytes] = []
        self.kinds: list[int] = []

    def literal(self, json_text: str) -> None:
        self.literals[-1] += json_text.encode()

    def _slot(self, text: bytes, kind: int) -> None:
        self.columns.append(text)
        self.kinds.append(kind)
        self.literals.append(b"")

    def numbers(self, values: np.ndarray, brackets: bool = False) -> None:
        """One number per row from (N,), or a list of k numbers per row from (N, k). NaN -> null."""
        values = np.ascontiguousarray(values, dtype=np.float64 if values.dtype.kind == "f" else None)
        self.literal("[" if brackets else "")
        self._slot(orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY), _NUMBER if values.ndim == 1 else _ROW)
        self.literal("]" if brackets else "")

    def strings(self, values: np.ndarray) -> None:
        self._slot(orjson.dumps(values.astype(str).tolist()), _STRING)

    def vector(self, columns, axes: str) -> None:
        for i, axis in enumerate(axes):
            self.literal(("{" if i == 0 else ",") + f'"{axis}":')
            self.numbers(columns[i])
        self.literal("}")


@njit(cache=True, nogil=True)
def _fill_records(template, header, literals, literal_ends, first_slot, text, cursor, kind, out, record_start):
    """Write message record ``j``: ``header[j]`` (31 bytes, its length set here) and the message of
    template ``t = template[j]``, i.e. its literals (``literals`` cut at ``literal_ends``, literal
    ``s + t`` before slot ``s``) interleaved with the next value of each of its slots
    ``first_slot[t] .. first_slot[t + 1] - 1``: copied from ``text`` at ``cursor[s]``, which then
    moves past the value and its separator. ``record_start`` gets the records' offsets and the end.
    Offsets are uint64 (numba checks signed indexes for wraparound: 2x slower)."""
    one, p = np.uint64(1), np.uint64(0)
    for j in range(template.size):
        record_start[j] = p
        for b in range(np.uint64(31)):
            out[p + b] = header[j, b]
        q = p + np.uint64(31)
        t = template[j]
        last = first_slot[t + one]
        for s in range(first_slot[t], last + one):
            for b in range(literal_ends[s + t], literal_ends[s + t + one]):
                out[q] = literals[b]
                q += one
            if s == last:
                break
            c = cursor[s]
            if kind[s] == _STRING:  # '"' ... '"' with backslash escapes, then ',' or ']'
                out[q] = 34
                q += one
                c += one
                while text[c] != 34:
                    if text[c] == 92:
                        out[q] = 92
                        q += one
                        c += one
                    out[q] = text[c]
                    q += one
                    c += one
                out[q] = 34
                q += one
                c += np.uint64(2)
            elif kind[s] == _NUMBER:  # up to ',' or ']'
                ch = text[c]
                while ch != 44 and ch != 93:
                    out[q] = ch
                    q += one
                    c += one
                    ch = text[c]
                c += one
            else:  # a row: up to ']', then past "],["
                ch = text[c]
                while ch != 93:
                    out[q] = ch
                    q += one
                    c += one
                    ch = text[c]
                c += np.uint64(3)
            cursor[s] = c
        length = q - p - np.uint64(9)
        for b in range(np.uint64(8)):
            out[p + one + b] = (length >> (np.uint64(8) * b)) & np.uint64(0xFF)
        p = q
    record_start[template.size] = p


def _key(name: str) -> str:
    return orjson.dumps(name).decode() + ":"


def _flat_messages(schema_name: str, fields: dict[str, np.ndarray], t: _Template) -> None:
    for key, kind, _ in _FLAT_FIELDS[schema_name]:
        if kind == "*":
            names = [name for name in fields if name.startswith(key + ".")]
            if names:
                t.literal("," + _key(key))
                for i, name in enumerate(names):
                    t.literal(("{" if i == 0 else ",") + _key(name[len(key) + 1:]))
                    t.numbers(fields[name])
                t.literal("}")
            continue
        t.literal("," + _key(key))
        if kind == "str":
            t.strings(fields[key])
        elif isinstance(kind, str):
            t.vector([fields[f"{key}.{a}"] for a in kind], kind)
        else:
            t.numbers(fields[key], brackets=kind > 0)
    t.literal("}")


def _scene_messages(fields: dict[str, np.ndarray], t: _Template) -> None:
    """One entity per message: the arc as a LINE_STRIP, the markers as spheres (Foxglove schema)."""
    color, arc = fields["color_rgba"], fields["arc_points_m"]
    markers = fields.get("marker_points_m", np.zeros((len(arc), 0, 3)))
    identity = '{"x":0.0,"y":0.0,"z":0.0,"w":1.0}'
    size = orjson.dumps(dict.fromkeys("xyz", MARKER_DIAMETER_M)).decode()
    t.literal(',"frame_id":')
    t.strings(fields["frame_id"])
    t.literal(',"id":')
    t.strings(fields["entity_id"])
    t.literal(',"lifetime":{"sec":0,"nsec":0},"frame_locked":false,"metadata":[],"arrows":[],"cubes":[],"spheres":[')
    for j in range(markers.shape[1]):
        t.literal(("," if j else "") + '{"pose":{"position":')
        t.vector(markers[:, j].T, "xyz")
        t.literal(f',"orientation":{identity}}},"size":{size},"color":')
        t.vector(color.T, "rgba")
        t.literal("}")
    t.literal(f'],"cylinders":[],"lines":[{{"type":0,"pose":{{"position":{{"x":0.0,"y":0.0,"z":0.0}},'
              f'"orientation":{identity}}},"thickness":{ARC_THICKNESS_M},"scale_invariant":false,"points":[')
    for i in range(arc.shape[1]):
        t.literal("," if i else "")
        t.vector(arc[:, i].T, "xyz")
    t.literal('],"color":')
    t.vector(color.T, "rgba")
    t.literal(',"colors":[],"indices":[]}],"triangles":[],"texts":[],"models":[]}]}')


@dataclass
class _Encoder:
    """One channel to write, validated, its samples in arrival order (ties in series order)."""

    schema_name: str
    fields: dict[str, np.ndarray]
    sample_ns: np.ndarray
    arrival_ns: np.ndarray
    sequence: np.ndarray  # each sample's index in the series as given

    @classmethod
    def of(cls, channel: Channel) -> "_Encoder":
        series = channel.series
        expected = schema_for_topic(channel.topic)
        if expected is not None and expected != channel.schema_name:
            raise ValueError(f"{channel.topic}: schema must be {expected}, got {channel.schema_name}")
        _expected_fields(channel.topic, channel.schema_name, series)
        sample_ns = _to_ns(series.sample_time_s, f"{channel.topic}: sample_time_s")
        arrival_ns = _to_ns(series.arrival_time_s, f"{channel.topic}: arrival_time_s")
        if np.all(arrival_ns[1:] >= arrival_ns[:-1]):
            return cls(channel.schema_name, series.fields, sample_ns, arrival_ns, np.arange(len(series)))
        order = np.argsort(arrival_ns, kind="stable")
        return cls(channel.schema_name, {k: v[order] for k, v in series.fields.items()}, sample_ns[order],
                   arrival_ns[order], order)

    def template(self, rows: slice) -> _Template:
        """The messages of samples ``rows``."""
        t = _Template()
        sec, nsec = np.divmod(self.sample_ns[rows], _NS)
        fields = {k: v[rows] for k, v in self.fields.items()}
        scene = self.schema_name == _SCENE
        t.literal('{"deletions":[],"entities":[{"timestamp":{"sec":' if scene else '{"timestamp":{"sec":')
        t.numbers(sec)
        t.literal(',"nsec":')
        t.numbers(nsec)
        t.literal("}")
        if scene:
            _scene_messages(fields, t)
        else:
            _flat_messages(self.schema_name, fields, t)
        return t


def _window_inputs(encoders: list[_Encoder], rows: list[slice], channel: np.ndarray, header: np.ndarray) -> tuple:
    """The arguments of :func:`_fill_records` but the outputs, and the bytes those need, for the
    samples ``rows`` of each channel; ``channel`` and ``header`` are their records' channel indexes
    and headers (lengths unset), in record order."""
    active = [i for i, r in enumerate(rows) if r.stop > r.start]
    templates = [encoders[i].template(rows[i]) for i in active]
    template_of = np.zeros(len(encoders), np.uint64)
    template_of[active] = np.arange(len(active))
    columns = [c for t in templates for c in t.columns]
    kinds = np.array([k for t in templates for k in t.kinds], np.int64)
    cursor = np.cumsum([0] + [len(c) for c in columns[:-1]], dtype=np.uint64) + np.where(kinds == _ROW, 2, 1).astype(
        np.uint64)
    literals = [lit for t in templates for lit in t.literals]
    literal_bytes = sum(sum(map(len, t.literals)) * (rows[i].stop - rows[i].start) for t, i in zip(templates, active))
    return ((template_of[channel], header.view(np.uint8).reshape(-1, _HEADER_SIZE),
             np.frombuffer(b"".join(literals), np.uint8), np.cumsum([0] + list(map(len, literals)), dtype=np.uint64),
             np.cumsum([0] + [len(t.columns) for t in templates], dtype=np.uint64),
             np.frombuffer(b"".join(columns), np.uint8), cursor, kinds),
            header.size * _HEADER_SIZE + literal_bytes + sum(map(len, columns)))


def _message_indexes(channel_ids: np.ndarray, log_ns: np.ndarray, offsets: np.ndarray) -> tuple[bytes, dict]:
    """The message index records of a chunk's messages (in record order), one per channel in id
    order, and where each starts in those bytes."""
    by_channel = np.argsort(channel_ids, kind="stable")
    ids = channel_ids[by_channel]
    entries = np.column_stack([log_ns, offsets]).astype("<u8")[by_channel]
    cuts = [0] + (np.flatnonzero(np.diff(ids)) + 1).tolist() + [ids.size]
    records, starts, length = [], {}, 0
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        data = entries[lo:hi].tobytes()
        records.append(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(data), int(ids[lo]), len(data)) + data)
        starts[int(ids[lo])] = length
        length += len(records[-1])
    return b"".join(records), starts


_compressors = threading.local()


def _window_chunks(inputs: tuple, header: np.ndarray) -> list[tuple]:
    """A thread's job: the records of a window (:func:`_window_inputs`) cut into chunks of about
    :data:`_CHUNK_BYTES`, each as (CRC, zstd data, size, its records' headers, its message index
    records, where each of those starts)."""
    if not hasattr(_compressors, "zstd"):  # one per thread: they are not thread-safe
        _compressors.zstd = zstandard.ZstdCompressor(level=1)
    arguments, capacity = inputs
    out = np.empty(capacity, np.uint8)
    record_start = np.empty(header.size + 1, np.uint64)
    _fill_records(*arguments, out, record_start)
    starts = record_start.astype(np.int64)
    bounds = (np.flatnonzero(np.diff(starts[:-1] // _CHUNK_BYTES)) + 1).tolist()
    chunks = []
    for a, b in zip([0] + bounds, bounds + [header.size]):
        payload = out[starts[a]:starts[b]]
        indexes = _message_indexes(header["channel_id"][a:b], header["log_time"][a:b], starts[a:b] - starts[a])
        chunks.append((zlib.crc32(payload), _compressors.zstd.compress(payload), payload.size, header[a:b], *indexes))
    return chunks


def _record(*records) -> bytes:
    builder = RecordBuilder()
    for record in records:
        record.write(builder)
    return builder.end()


class _Sink:
    """The file being written: its offset and the CRC of everything written so far."""

    def __init__(self, fh) -> None:
        self.fh, self.offset, self.crc = fh, 0, 0

    def write(self, data: bytes) -> None:
        self.fh.write(data)
        self.offset += len(data)
        self.crc = zlib.crc32(data, self.crc)


def _media_type(name: str) -> str:
    return {".toml": "application/toml", ".json": "application/json", ".txt": "text/plain"}.get(
        os.path.splitext(name)[1], "application/octet-stream")


def write_log(path, channels: Iterable[Channel], metadata: dict[str, dict[str, str]] | None = None,
              attachments: dict[str, bytes] | None = None, progress: Callable[[int], object] | None = None) -> None:
    """Write an MCAP log: the channels merged into one stream by arrival time (stable), then indexes.

    Writes ``path + ".partial"`` and renames it, so a failed write never leaves a complete-looking
    file. ``progress(n)`` is called with the number of messages just written (``tqdm.update`` fits).
    Fields that do not match the schema raise ValueError; a path that cannot be written, LogError.
    """
    channels = list(channels)
    metadata = metadata or {}
    attachments = attachments or {}
    topics = [c.topic for c in channels]
    if len(set(topics)) != len(topics):
        raise ValueError(f"duplicate topics in {topics}")
    for name, record in metadata.items():
        if not all(isinstance(v, str) for v in (name, *record, *record.values())):
            raise ValueError(f"metadata {name!r}: names, keys and values must be strings")
    for name, data in attachments.items():
        if not isinstance(data, (bytes, bytearray)):
            raise ValueError(f"attachment {name!r} must be bytes, got {type(data).__name__}")
    encoders = [_Encoder.of(c) for c in channels]

    path = os.fspath(path)
    partial = path + ".partial"
    try:
        parent = os.path.dirname(path)
        if parent and not os.path.exists(parent):
            os.makedirs(parent)
        with open(partial, "wb") as fh:
            _write_mcap(_Sink(fh), channels, encoders, metadata, attachments, progress)
        os.replace(partial, path)
    except BaseException as exc:
        if os.path.exists(partial):
            os.remove(partial)
        if isinstance(exc, OSError):
            reason = (exc.strerror or str(exc)).lower()
            raise LogError(f"cannot write {path}: {reason}") from None
        raise


def _write_mcap(sink: _Sink, channels, encoders: list[_Encoder], metadata, attachments, progress) -> None:
    sink.write(_MAGIC)
    sink.write(_record(Header(profile="", library=f"spa-estimation {_version('spa-estimation')}")))
    schema_ids: dict[str, int] = {}
    for c in channels:
        schema_ids.setdefault(c.schema_name, len(schema_ids) + 1)
    schemas = [Schema(id=i, name=name, encoding="jsonschema", data=orjson.dumps(SCHEMAS[name]))
               for name, i in schema_ids.items()]
    mcap_channels = [McapChannel(id=i + 1, topic=c.topic, message_encoding="json", metadata={},
                                 schema_id=schema_ids[c.schema_name]) for i, c in enumerate(channels)]
    sink.write(_record(*schemas, *mcap_channels))

    metadata_indexes, attachment_indexes = [], []
    for name, record in metadata.items():
        start = sink.offset
        sink.write(_record(Metadata(name=name, metadata=dict(record))))
        metadata_indexes.append(MetadataIndex(offset=start, length=sink.offset - start, name=name))
    for name, data in attachments.items():
        start = sink.offset
        attachment = Attachment(create_time=0, log_time=0, name=name, media_type=_media_type(name), data=bytes(data))
        sink.write(_record(attachment))
        attachment_indexes.append(AttachmentIndex(offset=start, length=sink.offset - start, log_time=0, create_time=0,
                                                  data_size=len(data), name=name, media_type=attachment.media_type))

    chunk_indexes = _write_chunks(sink, encoders, progress)
    sink.write(_record(DataEnd(data_section_crc=sink.crc)))

    log_ns = np.concatenate([e.arrival_ns for e in encoders]) if encoders else np.zeros(0, np.int64)
    counts = {c.id: e.arrival_ns.size for c, e in zip(mcap_channels, encoders) if e.arrival_ns.size}
    statistics = Statistics(
        message_count=log_ns.size, schema_count=len(schemas), channel_count=len(mcap_channels),
        attachment_count=len(attachments), metadata_count=len(metadata), chunk_count=len(chunk_indexes),
        message_start_time=int(log_ns.min()) if log_ns.size else 0,
        message_end_time=int(log_ns.max()) if log_ns.size else 0, channel_message_counts=counts)
    groups = [(Opcode.SCHEMA, schemas), (Opcode.CHANNEL, mcap_channels), (Opcode.STATISTICS, [statistics]),
              (Opcode.CHUNK_INDEX, chunk_indexes), (Opcode.ATTACHMENT_INDEX, attachment_indexes),
              (Opcode.METADATA_INDEX, metadata_indexes)]
    summary_start = sink.offset
    parts, offsets = [], []
    for opcode, records in groups:
        if records:
            data = _record(*records)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + sum(map(len, parts)),
                                         group_length=len(data)))
            parts.append(data)
    summary_offset_start = summary_start + sum(map(len, parts))
    summary = b"".join(parts) + _record(*offsets)
    footer = struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start)
    sink.write(summary)
    sink.write(footer + struct.pack("<I", zlib.crc32(footer, zlib.crc32(summary))))
    sink.write(_MAGIC)


def _write_chunks(sink: _Sink, encoders: list[_Encoder], progress) -> list[ChunkIndex]:
    """All messages merged by arrival time (ties keep the channel order, then the series order), in
    chunks of about :data:`_CHUNK_BYTES`, each followed by its message indexes. The messages are
    made :data:`_WINDOW_RECORDS` at a time (a window's last chunk may be shorter) while threads
    compress the chunks of the windows before."""
    counts = [e.arrival_ns.size for e in encoders]
    log_ns = np.concatenate([e.arrival_ns for e in encoders] or [np.zeros(0, np.int64)])
    order = np.argsort(log_ns, kind="stable")
    channel = np.repeat(np.arange(len(encoders)), counts)[order]
    position = np.empty(order.size, np.int64)  # of each channel's samples in the merged stream
    position[order] = np.arange(order.size)
    firsts = np.cumsum([0] + counts)
    header = np.zeros(order.size, _MESSAGE_HEADER)
    header["opcode"] = Opcode.MESSAGE
    header["channel_id"] = channel + 1
    header["sequence"] = np.concatenate([e.sequence for e in encoders] or [[]]).astype(np.int64)[order]
    header["log_time"] = log_ns[order]
    header["publish_time"] = np.concatenate([e.sample_ns for e in encoders] or [[]]).astype(np.int64)[order]

    chunk_indexes: list[ChunkIndex] = []

    def write(chunks: list[tuple]) -> None:
        for crc, compressed, size, rows, indexes, index_offsets in chunks:
            start, first, last = sink.offset, int(rows["log_time"][0]), int(rows["log_time"][-1])
            sink.write(_CHUNK_HEADER.pack(Opcode.CHUNK, _CHUNK_HEADER.size - 9 + len(compressed), first, last, size,
                                          crc, 4, b"zstd", len(compressed)))
            sink.write(compressed)
            chunk_length = sink.offset - start
            index_offsets = {k: sink.offset + v for k, v in index_offsets.items()}
            sink.write(indexes)
            chunk_indexes.append(ChunkIndex(
                message_start_time=first, message_end_time=last, chunk_start_offset=start, chunk_length=chunk_length,
                message_index_offsets=index_offsets, message_index_length=len(indexes), compression="zstd",
                compressed_size=len(compressed), uncompressed_size=size))
            if progress is not None:
                progress(rows.size)

    with concurrent.futures.ThreadPoolExecutor(max_workers=_THREADS) as pool:
        pending: collections.deque = collections.deque()
        for lo in range(0, order.size, _WINDOW_RECORDS):
            hi = min(lo + _WINDOW_RECORDS, order.size)
            rows = [slice(*np.searchsorted(position[a:b], [lo, hi]).tolist()) for a, b in zip(firsts[:-1], firsts[1:])]
            inputs = _window_inputs(encoders, rows, channel[lo:hi], header[lo:hi])
            pending.append(pool.submit(_window_chunks, inputs, header[lo:hi]))
            while pending and (pending[0].done() or len(pending) > 2 * _THREADS):
                write(pending.popleft().result())
        while pending:
            write(pending.popleft().result())
    return chunk_indexes


# --- reading --------------------------------------------------------------------------------------


class _Damage(Exception):
    """The log is damaged at this point; what was read before it is kept."""


@contextlib.contextmanager
def _gc_paused():
    """Decoding creates millions of acyclic objects; the garbage collector's passes over them
    would take a third of the time."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _record_name(opcode: int) -> str:
    try:
        return Opcode(opcode).name.lower().replace("_", " ")
    except ValueError:
        return f"record {opcode:#04x}"


_KNOWN_OPCODES = frozenset(int(op) for op in Opcode)
_CORRUPT = (_Damage, struct.error, ValueError, UnicodeDecodeError, IndexError, zstandard.ZstdError, McapError)


def _stream(body) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


# Messages are parsed by numba against a template of their channel (its first message, numbers
# cut out), converting the numbers exactly; a batch with any message that does not fit is decoded
# by orjson instead. Constants are uint64 where numba must not mix signed and unsigned integers.

def _powers_of_ten() -> tuple[np.ndarray, np.ndarray]:
    """10**e for e = -348 .. 347 as 128-bit mantissas (top bit set, rounded down): high, low 64 bits."""
    mantissas = []
    for e in range(-348, 348):
        if e >= 0:
            v = 10**e
            mantissas.append(v << (128 - v.bit_length()) if v.bit_length() <= 128 else v >> (v.bit_length() - 128))
        else:
            mantissas.append((1 << (127 + (10**-e).bit_length())) // 10**-e)
    return (np.array([m >> 64 for m in mantissas], np.uint64),
            np.array([m & (2**64 - 1) for m in mantissas], np.uint64))


_POW10_HIGH, _POW10_LOW = _powers_of_ten()
_POW10_EXACT = np.array([float(10**k) for k in range(23)])  # exactly representable
_EXACT_MAX = np.uint64(2**53)
_TOP_BIT = np.uint64(2**63)
_LOW32, _LOW9 = np.uint64(2**32 - 1), np.uint64(2**9 - 1)
_U0, _U1, _U3, _U9, _U10, _U32, _U48, _U53, _U63 = (np.uint64(k) for k in (0, 1, 3, 9, 10, 32, 48, 53, 63))


@njit(cache=True)
def _mul_64(a, b):
    """The 128-bit product of two uint64 as (high, low) 64 bits."""
    a_lo, a_hi, b_lo, b_hi = a & _LOW32, a >> _U32, b & _LOW32, b >> _U32
    lo_lo, hi_lo, lo_hi = a_lo * b_lo, a_hi * b_lo, a_lo * b_hi
    cross = (lo_lo >> _U32) + (hi_lo & _LOW32) + lo_hi
    return a_hi * b_hi + (hi_lo >> _U32) + (cross >> _U32), (cross << _U32) | (lo_lo & _LOW32)


@njit(cache=True)
def _decimal_to_float(mantissa, exponent):
    """``mantissa * 10**exponent`` (uint64, int) correctly rounded, and whether it was found:
    Clinger's fast path (one exact float operation), else the Eisel-Lemire algorithm (D. Lemire,
    "Number parsing at a gigabyte per second", 2021), which gives up on the rare cases it cannot
    decide (ties, subnormals, overflow)."""
    if mantissa == _U0:
        return 0.0, True
    while mantissa % _U10 == _U0:  # "2.50000e3" is 25e2: more often one exact operation
        mantissa //= _U10
        exponent += 1
    if mantissa <= _EXACT_MAX and -22 <= exponent <= 22:
        value = float(mantissa)
        return (value * _POW10_EXACT[exponent] if exponent >= 0 else value / _POW10_EXACT[-exponent]), True
    if exponent < -348 or exponent > 347:
        return 0.0, False
    shift = 0
    for step in (32, 16, 8, 4, 2, 1):  # normalise: top bit set
        if mantissa >> np.uint64(64 - step) == _U0:
            mantissa <<= np.uint64(step)
            shift += step
    hi, lo = _mul_64(mantissa, _POW10_HIGH[exponent + 348])
    if (hi & _LOW9) == _LOW9 and lo + mantissa < mantissa:  # the low half of 10**e may carry
        more_hi, more_lo = _mul_64(mantissa, _POW10_LOW[exponent + 348])
        merged_lo = lo + more_hi
        if merged_lo < lo:
            hi += _U1
        if (hi & _LOW9) == _LOW9 and merged_lo + _U1 == _U0 and more_lo + mantissa < mantissa:
            return 0.0, False
        lo = merged_lo
    top = hi >> _U63
    bits = hi >> (top + _U9)  # 54 bits
    binary_exponent = ((217706 * exponent) >> 16) + 1086 - shift + np.int64(top)
    if lo == _U0 and (hi & _LOW9) == _U0 and (bits & _U3) == _U1:  # halfway between two floats
        return 0.0, False
    bits = (bits + (bits & _U1)) >> _U1
    if bits >> _U53 != _U0:
        bits >>= _U1
        binary_exponent += 1
    if binary_exponent <= 0 or binary_exponent >= 0x7FF:
        return 0.0, False
    return math.ldexp(float(bits), binary_exponent - 1075), True


@njit(cache=True)
def _json_number(buf, p, end):
    """The JSON number (``null``: NaN) at ``buf[p:end]``, the offset after it, and False if there is
    none or it has more than 19 significant digits or :func:`_decimal_to_float` gives up. Offsets
    are uint64 (numba checks signed indexes for wraparound: slower)."""
    one = np.uint64(1)
    if end - p >= np.uint64(4) and buf[p] == 110 and buf[p + one] == 117 and buf[p + np.uint64(2)] == 108 \
            and buf[p + np.uint64(3)] == 108:
        return np.nan, p + np.uint64(4), True
    negative = p < end and buf[p] == 45
    if negative:
        p += one
    mantissa, digits, first = _U0, 0, p
    while p < end and np.uint64(buf[p]) - _U48 <= _U9:  # digits; leading zeros are not significant
        mantissa = mantissa * _U10 + (np.uint64(buf[p]) - _U48)
        digits += mantissa != _U0
        p += one
    if p == first or (buf[first] == 48 and p - first > one):  # no digit, or a leading zero
        return 0.0, p, False
    exponent = 0
    if p < end and buf[p] == 46:
        p += one
        fraction = p
        while p < end and np.uint64(buf[p]) - _U48 <= _U9:
            mantissa = mantissa * _U10 + (np.uint64(buf[p]) - _U48)
            digits += mantissa != _U0
            p += one
        if p == fraction:
            return 0.0, p, False
        exponent = -np.int64(p - fraction)
    if digits > 19:  # the mantissa overflowed
        return 0.0, p, False
    if p < end and (buf[p] == 101 or buf[p] == 69):
        p += one
        sign = 1
        if p < end and (buf[p] == 43 or buf[p] == 45):
            sign = 1 if buf[p] == 43 else -1
            p += one
        if p == end or np.uint64(buf[p]) - _U48 > _U9:
            return 0.0, p, False
        written = 0
        while p < end and np.uint64(buf[p]) - _U48 <= _U9:
            written = min(written * 10 + buf[p] - 48, 100000)
            p += one
        exponent += sign * written
    value, found = _decimal_to_float(mantissa, exponent)
    return (-value if negative else value), p, found


@njit(cache=True, nogil=True)
def _parse_messages(buf, starts, ends, literals, literal_ends, values):
    """Fill ``values[i, k]`` with number ``k`` of message ``i`` (``buf[starts[i]:ends[i]]``) if every
    message is its template: the literals (``literals`` cut at ``literal_ends``) with a number
    between each two. False at the first message that is not (or a number :func:`_json_number`
    does not convert)."""
    slots = literal_ends.size - 2
    for i in range(starts.size):
        p, end = starts[i], ends[i]
        for k in range(slots + 1):
            a, b = literal_ends[k], literal_ends[k + 1]
            if end - p < b - a:
                return False
            differ = 0
            for j in range(a, b):
                differ |= buf[p + j - a] ^ literals[j]
            if differ:
                return False
            p += b - a
            if k == slots:
                break
            values[i, k], p, found = _json_number(buf, p, end)
            if not found:
                return False
        if p != end:
            return False
    return True


@njit(cache=True, nogil=True)
def _message_records(buf, channel_id, log_time, starts, ends):
    """Fill the channel id, log time and data bounds of each message record in ``buf`` (a chunk's
    content); return their count, or -1 if ``buf`` holds anything but whole message records."""
    pos, n, size = 0, 0, buf.size
    while pos < size:
        if size - pos < 31 or buf[pos] != 0x05:
            return -1
        length, time = 0, 0
        for b in range(8):
            length |= np.int64(buf[pos + 1 + b]) << (8 * b)
            time |= np.int64(buf[pos + 15 + b]) << (8 * b)
        if length < 22 or length > size - pos - 9:
            return -1
        channel_id[n] = np.int64(buf[pos + 9]) | (np.int64(buf[pos + 10]) << 8)
        log_time[n] = time
        starts[n], ends[n] = pos + 31, pos + 9 + length
        pos += 9 + length
        n += 1
    return n


def _parse_batch(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, template: tuple) -> np.ndarray | None:
    """The numbers of messages ``buf[starts[i]:ends[i]]`` by their template, None if one does not fit."""
    literals, literal_ends = template[:2]
    values = np.empty((starts.size, literal_ends.size - 2))
    fits = _parse_messages(buf, starts.astype(np.uint64), ends.astype(np.uint64), literals, literal_ends, values)
    return values if fits else None


_decompressors = threading.local()


def _open_chunk(path: str, body: memoryview, templates: dict[int, tuple]) -> tuple[bytes, tuple | None, dict]:
    """A chunk record's content (size and CRC checked); if that is message records only, their
    table (channel ids, log times, data bounds) and, for the channels in ``templates``, the numbers
    of their messages (None if one does not fit). Thread-safe: runs ahead of the reader."""
    _, _, size, crc, name_length = struct.unpack_from("<QQQII", body)
    compression = str(body[32:32 + name_length], "utf-8")
    (data_length,) = struct.unpack_from("<Q", body, 32 + name_length)
    compressed = body[40 + name_length:40 + name_length + data_length]
    if len(compressed) != data_length:
        raise _Damage("chunk data runs past its record")
    if compression == "zstd":
        if not hasattr(_decompressors, "zstd"):
            _decompressors.zstd = zstandard.ZstdDecompressor()
        payload = _decompressors.zstd.decompress(compressed, max_output_size=size)
    elif compression == "":
        payload = bytes(compressed)
    else:
        raise LogError(f"{path}: chunk compression {compression!r} is not supported")
    if len(payload) != size:
        raise _Damage("chunk size mismatch")
    if crc and zlib.crc32(payload) != crc:
        raise _Damage("chunk CRC mismatch")
    buf = np.frombuffer(payload, np.uint8)
    table = np.empty((4, len(payload) // _HEADER_SIZE + 1), np.int64)
    n = _message_records(buf, *table)
    if n < 0:
        return payload, None, {}
    ids, _, starts, ends = table = tuple(table[:, :n])
    parsed = {}
    for channel_id, template in templates.items():
        mine = np.flatnonzero(ids == channel_id)
        if mine.size:
            parsed[channel_id] = _parse_batch(buf, starts[mine], ends[mine], template)
    return payload, table, parsed


def _chunk_offsets(data: bytes, pos: int) -> list[int]:
    """Where the chunk records are, following the record lengths from ``pos`` to the data end (or
    as far as they lead: the reader finds any damage itself)."""
    found = []
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == Opcode.DATA_END or pos + 9 + length > len(data):
            break
        if opcode == Opcode.CHUNK:
            found.append(pos)
        pos += 9 + length
    return found


_NUMBER_TOKEN = re.compile(rb'"(?:[^"\\]|\\.)*"|(-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?|null)')
_AFTER_VALUE = b",}] \t\r\n"


def _layout(message: dict) -> dict:
    """The shape of a message: key -> "num" | "list" | "str" | the layout of a nested object."""
    if not isinstance(message, dict):
        raise TypeError("a message is not a JSON object")
    out: dict = {}
    for key, value in message.items():
        if isinstance(value, dict):
            out[key] = _layout(value)
        elif isinstance(value, str):
            out[key] = "str"
        elif isinstance(value, list) and all(v is None or isinstance(v, (int, float)) for v in value):
            out[key] = "list"
        elif value is None or isinstance(value, (int, float)):
            out[key] = "num"
        else:
            raise TypeError(f"field {key!r} is a list of objects")
    return out


def _columns(values: list, layout: dict, prefix: str, out: dict[str, np.ndarray]) -> None:
    """Flatten ``values`` (one dict per message) into ``out``: dotted field name -> array.
    One ``itemgetter`` pass per object level; objects of plain numbers convert as one table."""
    keys = list(layout)
    if not keys:
        return
    get = operator.itemgetter(*keys)
    if all(kind == "num" for kind in layout.values()):
        table = np.array(list(map(get, values)), dtype=float).reshape(len(values), len(keys))
        out |= {prefix + key: table[:, i] for i, key in enumerate(keys)}
        return
    columns = zip(*map(get, values)) if len(keys) > 1 else [list(map(get, values))]
    for key, column in zip(keys, columns):
        kind = layout[key]
        if isinstance(kind, dict):
            _columns(column, kind, f"{prefix}{key}.", out)
            continue
        array = np.array(column, dtype=str if kind == "str" else float)
        if array.ndim != (2 if kind == "list" else 1):
            raise ValueError(f"field {prefix}{key!r} changes its shape")
        out[prefix + key] = array


def _decode_scene(messages: list[dict], spheres: bool) -> dict[str, np.ndarray]:
    entities = []
    for m in messages:
        if len(m["entities"]) != 1 or len(m["entities"][0]["lines"]) != 1:
            raise TypeError("only SceneUpdates with one entity and one line (as written by spa) can be read")
        entities.append(m["entities"][0])
    lines = [e["lines"][0] for e in entities]
    xyz, position = operator.itemgetter("x", "y", "z"), operator.itemgetter("pose")
    stamps = np.array(list(map(operator.itemgetter("sec", "nsec"), [e["timestamp"] for e in entities])), float)
    fields = {"timestamp.sec": stamps[:, 0], "timestamp.nsec": stamps[:, 1],
              "arc_points_m": np.array([list(map(xyz, ln["points"])) for ln in lines], float),
              "color_rgba": np.array(list(map(operator.itemgetter("r", "g", "b", "a"),
                                              map(operator.itemgetter("color"), lines))), float),
              "entity_id": np.array([e["id"] for e in entities], str),
              "frame_id": np.array([e["frame_id"] for e in entities], str)}
    if spheres:
        fields["marker_points_m"] = np.array(
            [[xyz(p["position"]) for p in map(position, e["spheres"])] for e in entities], float)
    if fields["arc_points_m"].ndim != 3 or fields.get("marker_points_m", np.zeros((0, 0, 3))).ndim != 3:
        raise ValueError("the number of points changes between messages")
    return fields


class _ChannelReader:
    """Collects one channel's messages, a batch (its messages in one chunk) at a time: parsed
    against the channel's template (:meth:`_template`) into a table of numbers, or decoded."""

    def __init__(self, topic: str, schema_name: str) -> None:
        self.topic, self.schema_name = topic, schema_name
        self.layout = None
        self.template: tuple | None | bool = None  # (literals, literal_ends, field -> slots or string); False: none
        self.batches: list[tuple[np.ndarray, np.ndarray | dict]] = []

    def _decode(self, messages: list[dict]) -> dict[str, np.ndarray]:
        """The fields of decoded messages, ``timestamp.sec`` and ``.nsec`` included."""
        if self.schema_name == _SCENE:
            if self.layout is None:
                self.layout = bool(messages[0]["entities"][0]["spheres"])
            return _decode_scene(messages, self.layout)
        if self.layout is None:
            self.layout = _layout(messages[0])
        fields: dict[str, np.ndarray] = {}
        _columns(messages, self.layout, "", fields)
        return fields

    def _template(self, message: bytes) -> tuple | bool:
        """The literals of ``message`` around its numbers, and the numbers' place in the fields:
        decoding the message with its numbers replaced by 2, 3, ... (0 and 1 would be booleans)
        gives each field's slots. False where that fails or a literal cannot follow a number."""
        literals, pos = [], 0
        for token in _NUMBER_TOKEN.finditer(message):
            if token.group(1):
                literals.append(message[pos:token.start()])
                pos = token.end()
        literals.append(message[pos:])
        if any(not lit or lit[0] not in _AFTER_VALUE for lit in literals[1:]):
            return False
        numbered = b"".join(lit + b"%d" % (k + 2) for k, lit in enumerate(literals[:-1])) + literals[-1]
        try:
            fields = self._decode([orjson.loads(numbered)])
        except (KeyError, IndexError, TypeError, ValueError):
            return False
        where: dict = {}
        for name, column in fields.items():
            if column.dtype.kind == "U":
                where[name] = str(column[0])
                continue
            slots = column[0] - 2
            if np.any(slots < 0):
                return False
            where[name] = slots.astype(np.intp)
        ends = np.cumsum([0] + [len(lit) for lit in literals], dtype=np.uint64)
        return np.frombuffer(b"".join(literals), np.uint8), ends, where

    def add(self, payload: bytes, buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, log_ns: np.ndarray,
            parsed: tuple = ()) -> None:
        """A batch; ``parsed``: (its numbers by the template, or None if they did not fit) if known."""
        if self.template is None:
            self.template = self._template(payload[starts[0]:ends[0]])
        values = parsed[0] if parsed else _parse_batch(buf, starts, ends, self.template) if self.template else None
        if values is not None:
            self.batches.append((log_ns, values))
            return
        messages = orjson.loads(b"[" + b",".join([payload[a:b] for a, b in zip(starts.tolist(), ends.tolist())]) + b"]")
        try:
            self.batches.append((log_ns, self._decode(messages)))
        except (KeyError, IndexError, TypeError, ValueError) as exc:
            raise self._misfit(exc) from None

    def _misfit(self, exc: Exception) -> LogError:
        return LogError(f"{self.topic}: messages do not fit the {self.schema_name} layout "
                        f"({type(exc).__name__}: {exc})")

    def _fields(self, values: np.ndarray) -> dict[str, np.ndarray]:
        """The fields of a table of parsed numbers."""
        return {name: np.full(len(values), slots) if isinstance(slots, str) else np.take(values, slots, axis=1)
                for name, slots in self.template[2].items()}

    def series(self) -> Series:
        if not self.batches:
            return Series(np.zeros(0), np.zeros(0), _empty_fields(self.schema_name))
        log_ns = np.concatenate([b[0] for b in self.batches])
        parts = [b[1] for b in self.batches]
        if all(isinstance(p, np.ndarray) for p in parts):
            fields = self._fields(np.concatenate(parts))
        else:
            parts = [self._fields(p) if isinstance(p, np.ndarray) else p for p in parts]
            try:
                fields = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            except ValueError:
                raise LogError(f"{self.topic}: the shape of a field changes within the log") from None
        sec, nsec = fields.pop("timestamp.sec"), fields.pop("timestamp.nsec")  # integers, exact as float64
        if not np.all(np.isfinite(sec) & np.isfinite(nsec)):
            raise self._misfit(ValueError("a timestamp is not a number"))
        return Series((sec.astype(np.int64) * _NS + nsec.astype(np.int64)) / 1e9, log_ns / 1e9, fields)


def _empty_fields(schema_name: str) -> dict[str, np.ndarray]:
    """The required fields of a flat schema with no samples (a channel without messages)."""
    out = {}
    for key, kind, _ in _FLAT_FIELDS.get(schema_name, ()):
        if kind == "str":
            out[key] = np.zeros(0, str)
        elif kind in ("xyz", "xyzw"):
            out |= {f"{key}.{a}": np.zeros(0) for a in kind}
        elif kind != "*":
            out[key] = np.zeros((0, kind) if kind else 0)
    return out


class _LogReader:
    def __init__(self, path: str, data: bytes, wanted: Callable[[str], bool]) -> None:
        self.path, self.data, self.wanted = path, data, wanted
        self.schemas: dict[int, Schema] = {}
        self.readers: dict[int, _ChannelReader] = {}
        self.skipped: set[int] = set()
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.loose: list[bytes] = []
        self.chunks: dict[int, concurrent.futures.Future] = {}  # by offset: chunks being opened
        self.count = 0
        self.last_log_ns = 0

    def run(self) -> str | None:
        """Read every record; return None or the damage found (what was read before it is kept).

        Threads open (:func:`_open_chunk`) the next :data:`_LOOKAHEAD` chunks while one is read.
        Messages outside chunks are collected and decoded together at the next other record."""
        data, size, view = self.data, len(self.data), memoryview(self.data)
        pos = len(_MAGIC)
        ahead = collections.deque(_chunk_offsets(data, pos))
        with concurrent.futures.ThreadPoolExecutor(max_workers=_THREADS) as pool:
            while True:
                if pos + 9 > size:
                    return self._damage(f"log truncated at byte {pos} of {size} (the writer did not finish)")
                opcode, length = struct.unpack_from("<BQ", data, pos)
                end = pos + 9 + length
                if end > size:
                    return self._damage(f"log truncated at byte {pos} of {size} (a record runs past the end of "
                                        f"the file: cut off, or its length is corrupt)")
                try:
                    if opcode not in _KNOWN_OPCODES and opcode < 0x80:  # 0x80-0xff are user records, skipped
                        raise _Damage("not a record")
                    if opcode == Opcode.MESSAGE:
                        self.loose.append(data[pos:end])
                        pos = end
                        continue
                    self._flush_loose()
                    if opcode == Opcode.DATA_END:
                        return self._data_end(pos, DataEnd.read(_stream(view[pos + 9:end])))
                    if opcode == Opcode.FOOTER:
                        return self._damage(f"log has no data end record (footer at byte {pos} of {size})")
                    if opcode == Opcode.CHUNK:
                        self._messages(*self._opened(pool, ahead, pos))
                    else:
                        self._record(opcode, view[pos + 9:end])
                except _CORRUPT as exc:
                    return self._damage(f"log corrupt at byte {pos} of {size} ({_record_name(opcode)}: "
                                        f"{str(exc) or type(exc).__name__})")
                pos = end

    def _opened(self, pool, ahead: collections.deque, pos: int) -> tuple:
        """:func:`_open_chunk` of the chunk at ``pos``, by a thread that was given it ahead; the
        next chunks in ``ahead`` go to threads (with the templates known so far)."""
        templates = {i: r.template for i, r in self.readers.items() if r.template}
        while ahead and len(self.chunks) <= _LOOKAHEAD:
            at = ahead.popleft()
            if at >= pos:
                self.chunks[at] = pool.submit(_open_chunk, self.path, self._body(at), templates)
        job = self.chunks.pop(pos, None)
        return job.result() if job else _open_chunk(self.path, self._body(pos), templates)

    def _body(self, pos: int) -> memoryview:
        return memoryview(self.data)[pos + 9:pos + 9 + struct.unpack_from("<Q", self.data, pos + 1)[0]]

    def _flush_loose(self) -> None:
        if self.loose:
            records, self.loose = b"".join(self.loose), []
            self._messages(records)

    def _damage(self, what: str) -> str:
        try:
            self._flush_loose()
        except _CORRUPT:
            pass  # those messages are part of the damage
        if not self.count:
            return f"{what}: no messages salvaged"
        return f"{what}: salvaged {self.count} messages up to t={self.last_log_ns / 1e9:.3f} s"

    def _data_end(self, pos: int, record: DataEnd) -> str | None:
        data, size = self.data, len(self.data)
        if record.data_section_crc and record.data_section_crc != zlib.crc32(memoryview(data)[:pos]):
            return f"data section CRC mismatch: a record outside the chunks is corrupt; {self.count} messages " \
                   f"were read from chunks whose own CRCs are valid"
        footer_pos = size - len(_MAGIC) - 29
        problem = None
        if footer_pos < pos or data[-len(_MAGIC):] != _MAGIC or data[footer_pos] != Opcode.FOOTER:
            problem = "summary or footer missing or truncated"
        else:
            footer = Footer.read(_stream(data[footer_pos + 9:footer_pos + 29]))
            covered = memoryview(data)[footer.summary_start or footer_pos:footer_pos + 25]
            if footer.summary_crc and footer.summary_crc != zlib.crc32(covered):
                problem = "summary CRC mismatch"
        if problem:
            return f"log damaged after the data section ({problem}): all {self.count} messages were read"
        return None

    def _record(self, opcode: int, body: memoryview) -> None:
        if opcode == Opcode.ATTACHMENT:
            if struct.unpack_from("<I", body, len(body) - 4)[0] not in (0, zlib.crc32(body[:-4])):
                raise _Damage("attachment CRC mismatch")
            attachment = Attachment.read(_stream(body))
            self.attachments[attachment.name] = attachment.data
        else:
            self._inline_record(opcode, body)

    def _inline_record(self, opcode: int, body) -> None:
        """Schema, channel and metadata records (outside chunks or inside them); others are skipped."""
        if opcode == Opcode.SCHEMA:
            schema = Schema.read(_stream(body))
            self.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel = McapChannel.read(_stream(body))
            if channel.id in self.readers or channel.id in self.skipped:
                return
            schema = self.schemas.get(channel.schema_id)
            if not self.wanted(channel.topic):
                self.skipped.add(channel.id)
                return
            if any(r.topic == channel.topic for r in self.readers.values()):
                raise LogError(f"{self.path}: two channels have the topic {channel.topic}")
            if channel.message_encoding != "json":
                raise LogError(f"{self.path}: channel {channel.topic} has message encoding "
                               f"{channel.message_encoding!r}; spa reads JSON channels only")
            self.readers[channel.id] = _ChannelReader(channel.topic, schema.name if schema else "")
        elif opcode == Opcode.METADATA:
            record = Metadata.read(_stream(body))
            self.metadata[record.name] = record.metadata

    def _message_table(self, payload: bytes, buf: np.ndarray) -> tuple[np.ndarray, ...]:
        """Channel ids, log times and data bounds of the message records in a run of records that
        holds others too (read on the way), or is damaged."""
        found, pos, size = [], 0, len(payload)
        unpack = struct.Struct("<BQ").unpack_from
        while pos < size:
            opcode, length = unpack(payload, pos)
            if pos + 9 + length > size:
                raise _Damage("a record runs past the end of its chunk")
            if opcode == Opcode.MESSAGE:
                found.append(pos)
            else:
                self._inline_record(opcode, payload[pos + 9:pos + 9 + length])
            pos += 9 + length
        offsets = np.asarray(found, dtype=np.int64)
        if np.any(offsets + _HEADER_SIZE > size):
            raise _Damage("a message record is too short")
        header = buf[offsets[:, None] + np.arange(_HEADER_SIZE)].view(_MESSAGE_HEADER).ravel()
        if np.any(header["length"] < _HEADER_SIZE - 9):
            raise _Damage("a message record is too short")
        return (header["channel_id"].astype(np.int64), header["log_time"].astype(np.int64), offsets + _HEADER_SIZE,
                offsets + 9 + header["length"].astype(np.int64))

    def _messages(self, payload: bytes, table: tuple | None = None, parsed: dict | None = None) -> None:
        """Decode a run of records (a chunk's content), a batch per channel; ``table`` and
        ``parsed`` as :func:`_open_chunk` found them (if None: the run has other records too)."""
        buf = np.frombuffer(payload, np.uint8)
        ids, log_ns, starts, ends = table if table is not None else self._message_table(payload, buf)
        if not ids.size:
            return
        present = np.unique(ids).tolist()
        unknown = set(present) - set(self.readers) - self.skipped
        if unknown:
            raise _Damage(f"messages on unknown channel ids {sorted(unknown)}")
        self.count += ids.size
        self.last_log_ns = max(self.last_log_ns, int(log_ns.max()))
        for channel_id in present:
            if channel_id in self.readers:
                mine = np.flatnonzero(ids == channel_id)
                done = (parsed[channel_id],) if parsed and channel_id in parsed else ()
                self.readers[channel_id].add(payload, buf, starts[mine], ends[mine], log_ns[mine], done)


def read_log(path, topics: Iterable[str] | None = None, topic_prefix: str | None = None) -> LogData:
    """Read an MCAP log (all CRCs checked); only the channels in ``topics`` / under ``topic_prefix``.

    Each channel comes back in log (arrival) order with float arrays per field (strings for text
    fields). A damaged log is salvaged up to the damage and ``damage`` says what survived; a file
    that is missing, empty or not MCAP raises LogError.
    """
    path = os.fspath(path)
    try:
        data = Path(path).read_bytes()
    except FileNotFoundError:
        raise LogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise LogError(f"{path}: is a directory, not an MCAP log") from None
    except OSError as exc:
        raise LogError(f"{path}: cannot read ({(exc.strerror or str(exc)).lower()})") from None
    if not data:
        raise LogError(f"{path}: empty file, not an MCAP log")
    if data[:len(_MAGIC)] != _MAGIC:
        if len(data) < len(_MAGIC) and _MAGIC.startswith(data):
            raise LogError(f"{path}: truncated to {len(data)} bytes")
        raise LogError(f"{path}: not an MCAP file")
    topic_set = None if topics is None else set(topics)

    def wanted(topic: str) -> bool:
        return (topic_set is None or topic in topic_set) and (topic_prefix is None or topic.startswith(topic_prefix))

    reader = _LogReader(path, data, wanted)
    with _gc_paused():
        damage = reader.run()
        channels = {r.topic: r.series() for r in reader.readers.values()}
    return LogData(path=path, channels=channels, schemas={r.topic: r.schema_name for r in reader.readers.values()},
                   metadata=reader.metadata, attachments=reader.attachments, damage=damage,
                   file_size_bytes=len(data))


# --- summary --------------------------------------------------------------------------------------


def _channel_summary(schema_name: str, series: Series) -> dict:
    n = len(series)
    out: dict = {"schema": schema_name, "count": n}
    keys = ("rate_hz", "first_sample_time_s", "last_sample_time_s", "largest_gap_s", "non_monotonic", "duplicated",
            "nan_samples", "latency_median_s", "latency_max_s")
    if n == 0:
        return out | dict.fromkeys(keys)
    t = series.sample_time_s
    ordered = np.sort(t)
    span = float(ordered[-1] - ordered[0])
    latency = series.arrival_time_s - t
    nan = np.zeros(n, dtype=bool)
    for values in series.fields.values():
        if values.dtype.kind == "f":
            nan |= np.isnan(values.reshape(n, -1)).any(axis=1)
    return out | {
        "rate_hz": (n - 1) / span if span > 0 else None,
        "first_sample_time_s": float(ordered[0]),
        "last_sample_time_s": float(ordered[-1]),
        "largest_gap_s": float(np.diff(ordered).max()) if n > 1 else None,
        "non_monotonic": int(np.count_nonzero(np.diff(t) < 0)),
        "duplicated": int(n - np.unique(t).size),
        "nan_samples": int(nan.sum()),
        "latency_median_s": float(np.median(latency)),
        "latency_max_s": float(latency.max()),
    }


def summarize(log: LogData) -> dict:
    """What ``spa inspect`` shows: per channel counts, rates, gaps, time order, NaNs and latency
    (arrival - sample time), plus metadata, attachments (name -> bytes) and damage. JSON-ready."""
    channels = {topic: _channel_summary(log.schemas[topic], s) for topic, s in log.channels.items()}
    return {"path": log.path, "file_size_bytes": log.file_size_bytes, "damage": log.damage,
            "message_count": sum(c["count"] for c in channels.values()), "channels": channels,
            "metadata": log.metadata, "attachments": {name: len(data) for name, data in log.attachments.items()}}
