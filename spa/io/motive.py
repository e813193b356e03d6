"""OptiTrack Motive CSV takes in and out: a rigid body's position as the camera channel ``/camera/marker``.

The layout, as Motive's "Export Tracking Data" writes it with header information on (OptiTrack's
"Data Export: CSV" pages, docs.optitrack.com/motive/data-export/data-export-csv and the older
v21.wiki.optitrack.com "Data Export: CSV"; the same rows that open-source readers of format 1.2x
expect):

1. one row of key/value pairs: ``Format Version``, ``Take Name``, ``Capture Frame Rate``, ``Export
   Frame Rate``, ``Capture Start Time``, ``Total Frames in Take``, ``Total Exported Frames``, ``Rotation
   Type`` (Quaternion or an Euler order), ``Length Units`` (Meters, Centimeters, Millimeters: the
   export's "Units" option), ``Coordinate Space`` (Global: the volume's frame, which the camera frame
   cam of this project is; Local: the asset's own, refused here);
2. a blank row;
3. header rows led by an empty cell and their name: ``Type`` (Rigid Body, Marker, Rigid Body Marker,
   ...), ``Name``, ``ID`` (newer versions add rows such as ``Parent``), then the row of quantities
   (Rotation, Position, Mean Marker Error, Marker Quality) under two empty cells;
4. the row ``Frame, Time (Seconds), X, Y, Z[, W], ...`` naming each column's axis;
5. a row per frame: frame number, time [s] from the take's start, the values. Where the rigid body
   was not tracked (occluded), its cells are empty: "the CSV file will contain blank cells" (the wiki).

The reader takes the rigid body's Position X, Y, Z in the export's length unit, converted to metres;
frames with an empty cell are dropped (counted for the caller's warning). The sample time is the take's
time plus ``time_offset_s`` (the bench time of the take's time 0; an export has no clock of the
bench), the arrival time the sample time (an export is made after the run). The camera-to-base
transform is not applied: the channel stays in the camera frame (cam_p_marker), as the parameters
expect it.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.series import Series
from spa.io.data import LogError

LENGTH_UNITS_M = {"Meters": 1.0, "Centimeters": 1e-2, "Millimeters": 1e-3}
_AXES_ROW_START = ("Frame", "Time (Seconds)")


@dataclass
class MotiveCamera:
    """A rigid body of a Motive take as the camera channel: ``series`` (fields ``position_m.x/y/z``,
    camera frame [m]), the header's key/value pairs, and how many frames were dropped of ``frames``."""

    series: Series
    info: dict[str, str]
    frames: int
    dropped: int


def _header_info(first_row: list[str], path: str) -> dict[str, str]:
    if not first_row or first_row[0].strip() != "Format Version":
        raise LogError(f"{path}: not a Motive CSV export (its first row must start with 'Format Version'; "
                       "export with the header information on)")
    cells = [c.strip() for c in first_row]
    return {cells[i]: cells[i + 1] if i + 1 < len(cells) else "" for i in range(0, len(cells), 2) if cells[i]}


def read_motive(path: str | Path, rigid_body: str, time_offset_s: float = 0.0) -> MotiveCamera:
    """The position of ``rigid_body`` in the Motive CSV export at ``path`` (module docstring); a LogError
    (one line) for a file that is not such an export, an unknown length unit, a Local coordinate space,
    a rigid body that is not in the take, or a take without one tracked frame of it."""
    path = os.fspath(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise LogError(f"cannot read {path}: {(exc.strerror or str(exc)).lower()}") from None
    except (UnicodeDecodeError, csv.Error) as exc:
        raise LogError(f"{path}: not a Motive CSV export ({exc})") from None
    info = _header_info(rows[0] if rows else [], path)
    units = info.get("Length Units")
    if units is None:
        raise LogError(f"{path}: the header names no Length Units (export from Motive 2 or later, which writes them)")
    if units not in LENGTH_UNITS_M:
        raise LogError(f"{path}: Length Units {units!r} is not one of {', '.join(LENGTH_UNITS_M)}")
    space = info.get("Coordinate Space", "Global")
    if space != "Global":
        raise LogError(f"{path}: Coordinate Space is {space!r}: the camera channel needs Global coordinates "
                       "(export with Coordinate Space = Global)")
    axes_at = next((i for i, r in enumerate(rows) if tuple(c.strip() for c in r[:2]) == _AXES_ROW_START), None)
    if axes_at is None or axes_at < 3:
        raise LogError(f"{path}: no 'Frame, Time (Seconds), ...' header row: not a Motive CSV export")
    named = {r[1].strip(): r for r in rows[1:axes_at] if len(r) > 1 and r[1].strip()}
    if "Type" not in named or "Name" not in named:
        raise LogError(f"{path}: the header has no Type and Name rows: not a Motive CSV export")
    kinds, names, quantities, axes = named["Type"], named["Name"], rows[axes_at - 1], rows[axes_at]
    width = len(axes)

    def cell(row: list[str], j: int) -> str:
        return row[j].strip() if j < len(row) else ""

    columns = {cell(axes, j): j for j in range(2, width) if cell(kinds, j) == "Rigid Body"
               and cell(names, j) == rigid_body and cell(quantities, j) == "Position"}
    if set(columns) != {"X", "Y", "Z"}:
        bodies = sorted({cell(names, j) for j in range(2, width) if cell(kinds, j) == "Rigid Body"})
        raise LogError(f"{path}: no rigid body {rigid_body!r} with Position X, Y, Z in the take (rigid bodies: "
                       f"{', '.join(bodies) or 'none'})")
    data = [r for r in rows[axes_at + 1:] if any(c.strip() for c in r)]
    time_s = np.full(len(data), np.nan)
    position = np.full((len(data), 3), np.nan)
    for k, r in enumerate(data):
        try:
            time_s[k] = float(cell(r, 1))
        except ValueError:
            raise LogError(f"{path}: frame row {axes_at + 2 + k} has no time ({cell(r, 1)!r})") from None
        texts = [cell(r, columns[a]) for a in "XYZ"]
        if all(texts):
            try:
                position[k] = [float(t) for t in texts]
            except ValueError:
                raise LogError(f"{path}: frame row {axes_at + 2 + k}: {rigid_body} position {texts} is not "
                               "numbers") from None
    tracked = np.all(np.isfinite(position), axis=1) & np.isfinite(time_s)
    if not tracked.any():
        raise LogError(f"{path}: rigid body {rigid_body!r} is not tracked in any of the {len(data)} frames")
    t = time_s[tracked] + time_offset_s
    p = position[tracked] * LENGTH_UNITS_M[units]
    series = Series(t, t, {f"position_m.{a}": p[:, i] for i, a in enumerate("xyz")})
    return MotiveCamera(series, info, len(data), int(np.count_nonzero(~tracked)))


def motive_text(camera: Series, rigid_body: str, units: str = "Millimeters", take_name: str = "spa export") -> str:
    """The camera channel (``position_m``, camera frame [m]) as the text of a Motive CSV export of one rigid
    body (quaternion rotation: identity, a marker has none), in ``units``; a non-finite position is an
    untracked frame (empty cells). Frame numbers count from round(t_0 * rate), the time column is the
    sample time [s] to the nanosecond."""
    if units not in LENGTH_UNITS_M:
        raise LogError(f"units must be one of {', '.join(LENGTH_UNITS_M)}, got {units!r}")
    t = camera.sample_time_s
    order = np.argsort(t, kind="stable")
    t, p = t[order], camera.vector("position_m")[order] / LENGTH_UNITS_M[units]
    rate_hz = 1.0 / float(np.median(np.diff(t))) if t.size > 1 else 0.0
    first_frame = round(t[0] * rate_hz) if t.size and math.isfinite(t[0]) else 0
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\r\n")
    w.writerow(["Format Version", "1.23", "Take Name", take_name, "Take Notes", "", "Capture Frame Rate",
                f"{rate_hz:.6f}", "Export Frame Rate", f"{rate_hz:.6f}", "Capture Start Time", "",
                "Capture Start Frame", str(first_frame), "Total Frames in Take", str(t.size),
                "Total Exported Frames", str(t.size), "Rotation Type", "Quaternion", "Length Units", units,
                "Coordinate Space", "Global"])
    w.writerow([])
    w.writerow(["", "Type"] + ["Rigid Body"] * 7)
    w.writerow(["", "Name"] + [rigid_body] * 7)
    w.writerow(["", "ID"] + ["1"] * 7)
    w.writerow(["", ""] + ["Rotation"] * 4 + ["Position"] * 3)
    w.writerow(["Frame", "Time (Seconds)", "X", "Y", "Z", "W", "X", "Y", "Z"])
    for k in range(t.size):
        tracked = bool(np.all(np.isfinite(p[k])))
        values = ["0", "0", "0", "1", *(repr(float(v)) for v in p[k])] if tracked else [""] * 7
        w.writerow([str(first_frame + k), f"{t[k]:.9f}", *values])
    return out.getvalue()
