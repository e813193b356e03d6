"""Foxglove visuals of the actuator: ``foxglove.SceneUpdate`` arcs and ``foxglove.FrameTransform``
series, as :class:`models.series.Series` ready to write as channels."""

from __future__ import annotations

import numpy as np

from models.series import Series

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


