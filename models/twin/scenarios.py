"""The paper's experiments as data: scenarios in TOML (design 4.3).

A scenario says how the bench is driven for how long. It is a TOML file, built in by name from
``models/data/scenarios/`` or given as a path::

    name = "validation-sine"
    description = "..."
    duration_s = 60.0
    drive = "pressure"              # "pressure" | "valve" | "closed-loop"
    # controller = "pid-length"     # closed-loop only: "smc" | "pi" | "pid-length"
    # initial_pressure_pa = [1.2e5, 1.2e5, 1.2e5]   # optional start at rest (default: see Scenario)

    [pressure_pa]                   # one reference program (see below)
    steps = [[0.0, 1.2e5, 1.2e5, 1.2e5], [3.0, 1.8e5, 1.2e5, 1.2e5]]
    [[pressure_pa.sine]]
    start_s = 3.0
    blend_s = 1.0
    offset = 0.0
    amplitude = [1e4, 1e4, 1e4]
    period_s = 4.0
    phase_deg = [0.0, 120.0, 240.0]

    [[faults]]                      # optional, for tests of the estimator
    sensor = "imu"                  # "imu" | "gyro" | "imu_orientation" | "camera" | "pressure"
    kind = "dropout"                # "dropout" (start_s, duration_s) | "stop" (start_s)
    start_s = 10.0
    duration_s = 0.5

Reference programs, by drive: ``pressure`` tracks ``[pressure_pa]`` (absolute Pa, 3 chambers) with the
bench's own PI regulator; ``valve`` applies ``[input_m2]`` (signed valve input u = c_f A, 3 chambers)
open loop; ``closed-loop`` with ``smc``/``pi`` tracks ``[pressure_pa]``, with ``pid-length`` either
``[length_m]`` (3 chamber lengths) or the PCC configuration ``[phi_deg]``, ``[theta_deg]``,
``[arc_length_m]`` (1 value each). A program is the sum of its primitives, each optional:

- ``steps = [[t_s, v...], ...]``: piecewise constant, each value held from its time on (first at 0);
- ``ramps = [[t_s, v...], ...]``: piecewise linear between breakpoints, held before and after;
- ``[[X.sine]]`` segments ``offset + amplitude sin(2 pi int f dt + phase)`` with ``f = 1/period_s``. A
  segment takes over from the previous one at ``start_s`` by blending every parameter with a smoothstep
  over ``blend_s`` (the first blends in from zero amplitude and offset); the phase integrates the
  frequency, so period changes are smooth. Parameters are one value or one per component.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import tomli_w

from models.errors import SpaError

SCENARIO_DIR = Path(__file__).parent.parent / "data" / "scenarios"

DRIVES = ("pressure", "valve", "closed-loop")
CONTROLLERS = ("smc", "pi", "pid-length")
FAULT_SENSORS = ("imu", "gyro", "imu_orientation", "accel", "camera", "pressure")
FAULT_KINDS = ("dropout", "stop")

# Reference program name -> number of components.
PROGRAM_SIZES = {"pressure_pa": 3, "input_m2": 3, "length_m": 3, "phi_deg": 1, "theta_deg": 1,
                 "arc_length_m": 1}
_PCC = ("phi_deg", "theta_deg", "arc_length_m")
# (drive, controller) -> the sets of programs it accepts (exactly one of them).
_ACCEPTED: dict[tuple[str, str | None], list[tuple[str, ...]]] = {
    ("pressure", None): [("pressure_pa",)],
    ("valve", None): [("input_m2",)],
    ("closed-loop", "smc"): [("pressure_pa",)],
    ("closed-loop", "pi"): [("pressure_pa",)],
    ("closed-loop", "pid-length"): [("length_m",), _PCC],
}
# Physical bounds (lower, lower included, upper excluded) of a program's values, checked on a 1 ms grid
# at load; None: no bound. Bounds that need the parameters (supply, valve size) are checked by the bench.
_BOUNDS = {"pressure_pa": (0.0, False, None), "input_m2": (None, False, None), "length_m": (0.0, False, None),
           "phi_deg": (None, False, None), "theta_deg": (0.0, True, 180.0), "arc_length_m": (0.0, False, None)}
_TOP_KEYS = ("name", "description", "duration_s", "drive", "controller", "initial_pressure_pa", "faults",
             *PROGRAM_SIZES)


class ScenarioError(SpaError, ValueError):
    """A scenario that cannot be used: the message is one line naming the file and the key."""


@dataclass(frozen=True)
class SineSegment:
    """One sine segment of a program; every parameter has one value per component."""

    start_s: float
    blend_s: float
    offset: tuple[float, ...]
    amplitude: tuple[float, ...]
    period_s: tuple[float, ...]
    phase_deg: tuple[float, ...]


@dataclass(frozen=True)
class Program:
    """A reference: the sum of steps, ramps and blended sine segments (module docstring)."""

    size: int
    steps: tuple[tuple[float, ...], ...] = ()
    ramps: tuple[tuple[float, ...], ...] = ()
    sines: tuple[SineSegment, ...] = ()

    def __call__(self, t_s) -> np.ndarray:
        """Values at times ``t_s`` (any shape), shape ``t_s.shape + (size,)``."""
        t = np.asarray(t_s, dtype=float)
        out = np.zeros(t.shape + (self.size,))
        if self.steps:
            rows = np.asarray(self.steps)
            idx = np.searchsorted(rows[:, 0], t, side="right") - 1
            out += rows[np.clip(idx, 0, None), 1:]
        if self.ramps:
            rows = np.asarray(self.ramps)
            out += np.stack([np.interp(t, rows[:, 0], rows[:, 1 + j]) for j in range(self.size)], axis=-1)
        if self.sines:
            out += self._sine(t)
        return out

    def _sine(self, t: np.ndarray) -> np.ndarray:
        seg = self.sines
        starts = np.array([s.start_s for s in seg])
        blends = np.array([s.blend_s for s in seg])
        # Weight w of segment k over its predecessor (k = 0 blends in from zeros): a smoothstep over the
        # blend b, and its integral W = int_start^t w dt = b (s^3 - s^4/2) + max(t - start - b, 0).
        since = t[..., None] - starts                                        # (..., K)
        ramp = blends > 0.0
        s = np.clip(since / np.where(ramp, blends, 1.0), 0.0, 1.0)
        w = np.where(ramp, s * s * (3.0 - 2.0 * s), since >= 0.0)
        w_int = blends * s**3 * (1.0 - 0.5 * s) + np.maximum(since - blends, 0.0)

        def changes(name, first):  # (K, size): each segment's step from its predecessor
            values = np.array([getattr(x, name) for x in seg])
            return np.diff(np.concatenate([first[None], values]), axis=0)

        zero = np.zeros(self.size)
        freq = 1.0 / np.array([x.period_s for x in seg])
        offset = w @ changes("offset", zero)
        amplitude = w @ changes("amplitude", zero)
        phase = np.deg2rad(w @ changes("phase_deg", zero))
        cycles = freq[0] * t[..., None] + w_int @ np.diff(np.concatenate([freq[:1], freq]), axis=0)
        return offset + amplitude * np.sin(2.0 * np.pi * cycles + phase)


@dataclass(frozen=True)
class Fault:
    """No samples of ``sensor`` in ``[start_s, start_s + duration_s)`` (``stop``: duration is infinite)."""

    sensor: str
    kind: str
    start_s: float
    duration_s: float = math.inf

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    def covers(self, t_s) -> np.ndarray:
        """Boolean mask: sample times inside the fault window."""
        t = np.asarray(t_s, dtype=float)
        return (t >= self.start_s) & (t < self.end_s)


@dataclass(frozen=True)
class Scenario:
    """A bench experiment (module docstring). ``source`` names the file it came from.

    ``initial_pressure_pa``: the chamber pressures the bench starts from, at rest; None: the pressure
    reference at t = 0 for ``drive = "pressure"``, the atmosphere otherwise.
    """

    name: str
    description: str
    duration_s: float
    drive: str
    programs: dict[str, Program]
    controller: str | None = None
    initial_pressure_pa: tuple[float, float, float] | None = None
    faults: tuple[Fault, ...] = ()
    source: str = "<scenario>"

    @property
    def closed_loop(self) -> bool:
        return self.drive == "closed-loop"

    def reference(self, program: str, t_s) -> np.ndarray:
        """Program ``program`` at times ``t_s``: shape ``t_s.shape + (size,)`` in the program's unit."""
        if program not in self.programs:
            raise ScenarioError(f"{self.source}: scenario '{self.name}' has no [{program}] program "
                                f"(it has {', '.join(sorted(self.programs))})")
        return self.programs[program](t_s)

    def faults_of(self, sensor: str) -> tuple[Fault, ...]:
        """Faults that remove samples of ``sensor`` ("gyro", "imu_orientation", "accel", "camera",
        "pressure"); an "imu" fault removes every IMU channel."""
        hit = {"gyro": ("gyro", "imu"), "imu_orientation": ("imu_orientation", "imu"),
               "accel": ("accel", "imu")}.get(sensor, (sensor,))
        return tuple(f for f in self.faults if f.sensor in hit)

    def to_dict(self) -> dict:
        """Plain nested dict, the TOML form (and ``from_dict(to_dict())`` gives the same scenario)."""
        out: dict = {"name": self.name, "description": self.description, "duration_s": self.duration_s,
                     "drive": self.drive}
        if self.controller is not None:
            out["controller"] = self.controller
        if self.initial_pressure_pa is not None:
            out["initial_pressure_pa"] = list(self.initial_pressure_pa)
        for key, prog in self.programs.items():
            table: dict = {}
            if prog.steps:
                table["steps"] = [list(r) for r in prog.steps]
            if prog.ramps:
                table["ramps"] = [list(r) for r in prog.ramps]
            if prog.sines:
                table["sine"] = [{"start_s": s.start_s, "blend_s": s.blend_s, "offset": list(s.offset),
                                  "amplitude": list(s.amplitude), "period_s": list(s.period_s),
                                  "phase_deg": list(s.phase_deg)} for s in prog.sines]
            out[key] = table
        if self.faults:
            out["faults"] = [{"sensor": f.sensor, "kind": f.kind, "start_s": f.start_s}
                             | ({"duration_s": f.duration_s} if f.kind == "dropout" else {})
                             for f in self.faults]
        return out

    def to_toml(self) -> str:
        """The scenario as TOML text (stored in every log)."""
        return tomli_w.dumps(self.to_dict())


# --- loading -------------------------------------------------------------------------------------


class _Reader:
    """Typed access to a TOML table, raising ScenarioError that names the source and the key."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str):
        raise ScenarioError(f"{self.source}: {key}: {message}")

    def keys(self, table: dict, allowed, key: str) -> None:
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            where = f"{key}.{unknown[0]}" if key else unknown[0]
            self.fail(where, f"unknown key (known: {', '.join(allowed)})")

    def number(self, value, key: str, lo: float | None = None, lo_open: bool = False) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(key, f"expected a finite number, got {value!r}")
        if lo is not None and (value < lo or (lo_open and value == lo)):
            self.fail(key, f"must be {'>' if lo_open else '>='} {lo:g}, got {value!r}")
        return float(value)

    def string(self, value, key: str, choices=None) -> str:
        if not isinstance(value, str):
            self.fail(key, f"expected a string, got {value!r}")
        if choices is not None and value not in choices:
            self.fail(key, f"must be one of {', '.join(repr(c) for c in choices)}, got {value!r}")
        return value

    def vector(self, value, key: str, size: int, lo: float | None = None, lo_open: bool = False):
        """A number (broadcast) or a list of ``size`` numbers."""
        values = value if isinstance(value, list) else [value] * size
        if len(values) != size:
            self.fail(key, f"expected 1 or {size} values, got {len(values)}")
        return tuple(self.number(v, f"{key}[{i}]", lo, lo_open) for i, v in enumerate(values))

    def rows(self, value, key: str, size: int, duration_s: float) -> tuple[tuple[float, ...], ...]:
        """Breakpoint rows ``[t_s, v1..v_size]`` with strictly increasing times in [0, duration_s]."""
        if not isinstance(value, list) or not value:
            self.fail(key, "expected a non-empty list of [t_s, value...] rows")
        out = []
        for i, row in enumerate(value):
            if not isinstance(row, list) or len(row) != size + 1:
                self.fail(f"{key}[{i}]", f"expected [t_s, {size} value(s)], got {row!r}")
            out.append(tuple(self.number(v, f"{key}[{i}]") for v in row))
        times = [r[0] for r in out]
        for i, t in enumerate(times):
            if not 0.0 <= t <= duration_s:
                self.fail(f"{key}[{i}]", f"time {t:g} s outside [0, duration_s = {duration_s:g}]")
            if i and t <= times[i - 1]:
                self.fail(f"{key}[{i}]", f"times must increase strictly ({times[i - 1]:g} then {t:g})")
        return tuple(out)


def _program(r: _Reader, table, key: str, size: int, duration_s: float) -> Program:
    if not isinstance(table, dict):
        r.fail(key, f"expected a table, got {type(table).__name__}")
    r.keys(table, ("steps", "ramps", "sine"), key)
    if not table:
        r.fail(key, "a program needs steps, ramps or sine segments")
    steps = r.rows(table["steps"], f"{key}.steps", size, duration_s) if "steps" in table else ()
    if steps and steps[0][0] != 0.0:
        r.fail(f"{key}.steps[0]", f"the first step must be at t_s = 0 (got {steps[0][0]:g})")
    ramps = r.rows(table["ramps"], f"{key}.ramps", size, duration_s) if "ramps" in table else ()
    segments = table.get("sine", [])
    if not isinstance(segments, list) or not all(isinstance(s, dict) for s in segments):
        r.fail(f"{key}.sine", "expected [[sine]] tables")
    sines: list[SineSegment] = []
    for i, seg in enumerate(segments):
        where = f"{key}.sine[{i}]"
        r.keys(seg, ("start_s", "blend_s", "offset", "amplitude", "period_s", "phase_deg"), where)
        for req in ("amplitude", "period_s"):
            if req not in seg:
                r.fail(f"{where}.{req}", "missing")
        start = r.number(seg.get("start_s", 0.0), f"{where}.start_s", 0.0)
        if start > duration_s:
            r.fail(f"{where}.start_s", f"{start:g} s is after duration_s = {duration_s:g}")
        blend = r.number(seg.get("blend_s", 0.0), f"{where}.blend_s", 0.0)
        if sines and start < sines[-1].start_s + sines[-1].blend_s:
            r.fail(f"{where}.start_s", f"{start:g} s starts before the previous segment has blended in "
                                       f"({sines[-1].start_s + sines[-1].blend_s:g} s)")
        sines.append(SineSegment(start, blend, r.vector(seg.get("offset", 0.0), f"{where}.offset", size),
                                 r.vector(seg["amplitude"], f"{where}.amplitude", size),
                                 r.vector(seg["period_s"], f"{where}.period_s", size, 0.0, lo_open=True),
                                 r.vector(seg.get("phase_deg", 0.0), f"{where}.phase_deg", size)))
    prog = Program(size, steps, ramps, tuple(sines))
    lo, lo_inclusive, hi = _BOUNDS[key]
    grid = np.linspace(0.0, duration_s, max(2, int(duration_s * 1000.0) + 1))
    values = prog(grid)
    bad = np.zeros(values.shape, dtype=bool)
    if lo is not None:
        bad |= values < lo if lo_inclusive else values <= lo
    if hi is not None:
        bad |= values >= hi
    if bad.any():
        i, j = np.argwhere(bad)[0]
        interval = f"{'[' if lo_inclusive else '('}{lo:g}, {hi if hi is not None else 'inf'})"
        r.fail(key, f"value {values[i, j]:.6g} (component {j + 1}) at t = {grid[i]:.3f} s is outside {interval}")
    return prog


def _fault(r: _Reader, table, key: str, duration_s: float) -> Fault:
    if not isinstance(table, dict):
        r.fail(key, "expected a [[faults]] table")
    r.keys(table, ("sensor", "kind", "start_s", "duration_s"), key)
    for req in ("sensor", "kind", "start_s"):
        if req not in table:
            r.fail(f"{key}.{req}", "missing")
    sensor = r.string(table["sensor"], f"{key}.sensor", FAULT_SENSORS)
    kind = r.string(table["kind"], f"{key}.kind", FAULT_KINDS)
    start = r.number(table["start_s"], f"{key}.start_s", 0.0)
    if start > duration_s:
        r.fail(f"{key}.start_s", f"{start:g} s is after duration_s = {duration_s:g}")
    if kind == "stop":
        if "duration_s" in table:
            r.fail(f"{key}.duration_s", "a 'stop' fault lasts to the end: give no duration_s")
        return Fault(sensor, kind, start)
    if "duration_s" not in table:
        r.fail(f"{key}.duration_s", "missing (a 'dropout' needs it)")
    return Fault(sensor, kind, start, r.number(table["duration_s"], f"{key}.duration_s", 0.0, lo_open=True))


def from_dict(table: dict, source: str = "<scenario>") -> Scenario:
    """Scenario from a TOML table; ScenarioError (one line naming ``source`` and the key) if it is bad."""
    r = _Reader(source)
    r.keys(table, _TOP_KEYS, "")
    for req in ("name", "duration_s", "drive"):
        if req not in table:
            r.fail(req, "missing")
    name = r.string(table["name"], "name")
    if not name:
        r.fail("name", "must not be empty")
    description = r.string(table.get("description", ""), "description")
    duration = r.number(table["duration_s"], "duration_s", 0.0, lo_open=True)
    drive = r.string(table["drive"], "drive", DRIVES)
    controller = None
    if drive == "closed-loop":
        if "controller" not in table:
            r.fail("controller", "missing (a closed-loop scenario names its controller)")
        controller = r.string(table["controller"], "controller", CONTROLLERS)
    elif "controller" in table:
        r.fail("controller", f"only closed-loop scenarios have a controller (drive is {drive!r})")
    initial = None
    if "initial_pressure_pa" in table:
        if not isinstance(table["initial_pressure_pa"], list):
            r.fail("initial_pressure_pa", "expected a list of 3 pressures")
        initial = r.vector(table["initial_pressure_pa"], "initial_pressure_pa", 3, 0.0, lo_open=True)
    given = tuple(k for k in PROGRAM_SIZES if k in table)
    accepted = _ACCEPTED[(drive, controller)]
    if given not in accepted:
        what = " or ".join("+".join(f"[{k}]" for k in group) for group in accepted)
        label = drive + (f" ({controller})" if controller else "")
        r.fail(", ".join(given) or "programs", f"a {label} scenario needs exactly {what}, got "
                                               f"{', '.join(f'[{k}]' for k in given) or 'none'}")
    programs = {k: _program(r, table[k], k, PROGRAM_SIZES[k], duration) for k in given}
    faults = table.get("faults", [])
    if not isinstance(faults, list):
        r.fail("faults", "expected [[faults]] tables")
    return Scenario(name, description, duration, drive, programs, controller, initial,
                    tuple(_fault(r, f, f"faults[{i}]", duration) for i, f in enumerate(faults)), source)


def from_toml(text: str, source: str = "<scenario>") -> Scenario:
    """Scenario from TOML text."""
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML ({exc})") from None
    return from_dict(table, source)


def builtin_names() -> list[str]:
    """Names of the built-in scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name (``"validation-sine"``) or a scenario file by path."""
    text_name = str(name_or_path)
    if isinstance(name_or_path, Path) or text_name.endswith(".toml") or "/" in text_name:
        path = Path(name_or_path)
    else:
        path = SCENARIO_DIR / f"{text_name}.toml"
        if not path.is_file():
            raise ScenarioError(f"unknown scenario '{text_name}' (built in: {', '.join(builtin_names())}; "
                                f"or give the path of a .toml file)")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ScenarioError(f"{path}: is a directory, not a scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read ({exc})") from None
    return from_toml(text, str(path))
