"""ROS 2 bags in and out, with ``rosbags`` (pure Python: no ROS installation): :func:`read_bag` reads
the channels of a native log from a bag by a bench map (:class:`BenchMap`, a TOML file naming the
topic and field of each channel, see ``docs/examples/bench-map.toml``), :func:`write_bag` writes a
native log's sensor channels as a bag of standard ROS 2 messages (the map of that layout is
``docs/examples/bench-map.toml``).

Times, as in the native format (``logs/README.md``): a message's ``header.stamp`` is the sample time,
the bag's receive time (the storage's log time, when the recorder got it) the arrival time. A message
type without a header (``std_msgs/msg/Float64MultiArray``, what ros2_control's forward command
controller takes, carries the valve commands) has no sample time: the receive time is both.

Messages are deserialised from their CDR bytes with the Humble type store; a type the store lacks is
registered from the message definition the bag carries. Where ``sensor_msgs/msg/Imu`` marks a part
as missing (element 0 of its covariance = -1, the message's documented convention) that sample is
not read for that channel, so one Imu topic may carry the orientation and the rates or each its own.
"""

from __future__ import annotations

import os
import re
import shutil
import struct
import tempfile
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.series import Series
from spa.io.codec import to_ns, writable
from spa.io.data import LogData, LogError
from spa.io.schemas import schema_for_topic

#: Pressure units a map may name, in Pa per unit (psi: 0.45359237 kgf / 0.0254^2 m^2, exactly).
PRESSURE_UNITS_PA = {"Pa": 1.0, "kPa": 1e3, "bar": 1e5, "psi": 0.45359237 * 9.80665 / 0.0254**2}
REFERENCES = ("absolute", "gauge")
LENGTH_UNITS_M = {"m": 1.0, "mm": 1e-3}  # of the camera position
_PATH = re.compile(r"([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)(?:\[(\d+)(?::(\d+))?\])?")
_DECODE_ERRORS = (ValueError, IndexError, KeyError, TypeError, struct.error, UnicodeDecodeError, AssertionError)


@dataclass(frozen=True)
class Source:
    """One value of a bag message: ``topic`` and ``field``, a dotted path into the message with an
    optional index or slice (``fluid_pressure``, ``pose.position``, ``data[0:3]``); ``role`` says which
    channel it feeds (for the messages)."""

    role: str
    topic: str
    field: str

    def path(self) -> tuple[list[str], slice | None]:
        match = _PATH.fullmatch(self.field)
        if match is None:
            raise LogError(f"{self.role}: field {self.field!r} is not a dotted path with an optional "
                           "[i] or [a:b]")
        names, start, stop = match.group(1).split("."), match.group(2), match.group(3)
        if start is None:
            return names, None
        return names, slice(int(start), int(stop) if stop is not None else int(start) + 1)


@dataclass(frozen=True)
class BenchMap:
    """Which bag topic and field feeds each channel of the native log (module docstring; the file format
    is ``docs/examples/bench-map.toml``). Pressures in ``pressure_units``, ``reference`` gauge or absolute
    (the atmosphere is absolute); a constant ``*_pa`` stands for a topic [Pa absolute]."""

    source: str
    chambers: tuple[Source, ...]  # 1 source of 3 numbers or 3 of 1
    pressure_units: str = "Pa"
    reference: str = "absolute"
    supply: Source | None = None
    supply_pa: float | None = None
    atmosphere: Source | None = None
    atmosphere_pa: float | None = None
    valve_input: Source | None = None
    valve_voltage: Source | None = None
    orientation: Source | None = None
    angular_velocity: Source | None = None
    linear_acceleration: Source | None = None
    camera: Source | None = None
    camera_units: str = "m"

    def sources(self) -> list[Source]:
        optional = (self.supply, self.atmosphere, self.valve_input, self.valve_voltage, self.orientation,
                    self.angular_velocity, self.linear_acceleration, self.camera)
        return [*self.chambers, *(s for s in optional if s is not None)]

    @classmethod
    def load(cls, path: str | Path) -> BenchMap:
        """Read and check a map file; a LogError (one line, naming the file and key) if it does not fit."""
        try:
            table = tomllib.loads(Path(path).read_text(encoding="utf-8"))
        except OSError as exc:
            raise LogError(f"cannot read the map {path}: {(exc.strerror or str(exc)).lower()}") from None
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise LogError(f"the map {path} is not valid TOML ({exc})") from None
        return cls.from_dict(table, str(path))

    @classmethod
    def from_dict(cls, table: dict, where: str = "map") -> BenchMap:
        def fail(message: str) -> LogError:
            return LogError(f"{where}: {message}")

        def section(name: str, keys: tuple[str, ...], required: bool = False) -> dict:
            part = table.get(name, {})
            if not isinstance(part, dict) or (required and not part):
                raise fail(f"needs a [{name}] table" if required else f"[{name}] must be a table")
            unknown = sorted(set(part) - set(keys))
            if unknown:
                raise fail(f"[{name}] has unknown key {unknown[0]!r} (known: {', '.join(keys)})")
            return part

        def make(role: str, value) -> Source:
            if not (isinstance(value, dict) and set(value) == {"topic", "field"}
                    and all(isinstance(v, str) and v for v in value.values())):
                raise fail(f"{role} must be {{ topic = \"/...\", field = \"...\" }}")
            made = Source(role, value["topic"], value["field"])
            try:
                made.path()
            except LogError as exc:
                raise fail(str(exc)) from None
            return made

        def source(part: dict, section_name: str, key: str) -> Source | None:
            value = part.get(key)
            return None if value is None else make(f"[{section_name}] {key}", value)

        def number(part: dict, section_name: str, key: str) -> float | None:
            value = part.get(key)
            if value is not None and not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise fail(f"[{section_name}] {key} must be a positive number of Pa, got {value!r}")
            return None if value is None else float(value)

        unknown = sorted(set(table) - {"pressure", "valve_command", "imu", "camera"})
        if unknown:
            raise fail(f"unknown table [{unknown[0]}] (known: pressure, valve_command, imu, camera)")
        p = section("pressure", ("chambers", "units", "reference", "supply", "supply_pa", "atmosphere",
                                 "atmosphere_pa"), required=True)
        chambers = p.get("chambers")
        if isinstance(chambers, dict):
            chambers = [chambers]
        if not (isinstance(chambers, list) and len(chambers) in (1, 3)):
            raise fail("[pressure] chambers must be one source of 3 numbers or a list of 3 sources")
        names = ["chambers"] if len(chambers) == 1 else [f"chambers[{i}]" for i in range(3)]
        units, reference = p.get("units", "Pa"), p.get("reference", "absolute")
        if units not in PRESSURE_UNITS_PA:
            raise fail(f"[pressure] units must be one of {', '.join(PRESSURE_UNITS_PA)}, got {units!r}")
        if reference not in REFERENCES:
            raise fail(f"[pressure] reference must be absolute or gauge, got {reference!r}")
        for key in ("supply", "atmosphere"):
            if key in p and f"{key}_pa" in p:
                raise fail(f"[pressure] gives both {key} and {key}_pa: name one")
        v = section("valve_command", ("input_m2", "voltage_v"))
        imu = section("imu", ("orientation", "angular_velocity", "linear_acceleration"))
        cam = section("camera", ("position", "units"))
        camera_units = cam.get("units", "m")
        if camera_units not in LENGTH_UNITS_M:
            raise fail(f"[camera] units must be one of {', '.join(LENGTH_UNITS_M)}, got {camera_units!r}")
        return cls(
            where, tuple(make(f"[pressure] {n}", c) for n, c in zip(names, chambers, strict=True)), units, reference,
            source(p, "pressure", "supply"), number(p, "pressure", "supply_pa"), source(p, "pressure", "atmosphere"),
            number(p, "pressure", "atmosphere_pa"), source(v, "valve_command", "input_m2"),
            source(v, "valve_command", "voltage_v"), source(imu, "imu", "orientation"),
            source(imu, "imu", "angular_velocity"), source(imu, "imu", "linear_acceleration"),
            source(cam, "camera", "position"), camera_units)



# --- reading -----------------------------------------------------------------------------------------


@dataclass
class _Samples:
    """What one source gave: sample and arrival times [ns] and values (n, width)."""

    width: int
    sample_ns: list[int] = field(default_factory=list)
    arrival_ns: list[int] = field(default_factory=list)
    values: list[np.ndarray] = field(default_factory=list)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return (np.asarray(self.sample_ns, np.int64), np.asarray(self.arrival_ns, np.int64),
                np.asarray(self.values, float).reshape(len(self.values), self.width))


_WIDTHS = {"orientation": 4, "angular_velocity": 3, "linear_acceleration": 3, "position": 3, "input_m2": 3,
           "voltage_v": 3, "chambers": 3}


def _width(source: Source) -> int:
    key = source.role.split("] ")[1]
    return _WIDTHS.get(key, 1)


def _numbers(value, width: int) -> np.ndarray | None:
    """The numbers of a message value: a number, an array, or a message of x, y, z (, w); None if not numbers."""
    if hasattr(value, "x"):
        axes = "xyzw"[:width] if width in (3, 4) else "xyz"
        if not all(hasattr(value, a) for a in axes) or (width == 3 and hasattr(value, "w")):
            return None  # a vector where a quaternion is wanted, or the other way round
        value = [getattr(value, a) for a in axes]
    try:
        out = np.asarray(value, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        return None
    return out


class _Extractor:
    """Pulls one source's numbers out of decoded messages; the first message checks that the type fits."""

    def __init__(self, source: Source, bag: str, msgtype: str) -> None:
        self.source, self.bag, self.msgtype = source, bag, msgtype
        self.names, self.index = source.path()
        self.width = _width(source)
        self.samples = _Samples(self.width)
        self.checked = False

    def _misfit(self, why: str) -> LogError:
        s = self.source
        return LogError(f"{self.bag}: topic {s.topic} ({self.msgtype}) does not fit the map's {s.role} "
                        f"(field {s.field!r}): {why}")

    def take(self, message, stamp_ns: int, receive_ns: int) -> None:
        value = message
        for i, name in enumerate(self.names):
            if not hasattr(value, name):
                raise self._misfit(f"no field {'.'.join(self.names[:i + 1])!r}")
            parent, value = value, getattr(value, name)
            if i == len(self.names) - 1:
                covariance = getattr(parent, f"{name}_covariance", None)
                if covariance is not None and len(covariance) and covariance[0] == -1.0:
                    return  # sensor_msgs/Imu: "no estimate" of this part in this message
        numbers = _numbers(value, self.width)
        if numbers is not None and self.index is not None:
            if self.index.stop > numbers.size:
                raise self._misfit(f"has {numbers.size} numbers, the map reads [{self.index.start}:{self.index.stop}]")
            numbers = numbers[self.index]
        if numbers is None or numbers.size != self.width:
            got = f"{numbers.size} numbers" if numbers is not None else \
                f"a {getattr(value, '__msgtype__', type(value).__name__)}"
            raise self._misfit(f"expected {self.width} number{'s' if self.width > 1 else ''}, got {got}")
        self.samples.sample_ns.append(stamp_ns)
        self.samples.arrival_ns.append(receive_ns)
        self.samples.values.append(numbers)


def _typestore(reader, bag: str):
    """The Humble type store, with the types of the bag's connections that it lacks (from their definitions)."""
    from rosbags.interfaces import MessageDefinitionFormat
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE)
    for connection in reader.connections:
        if connection.msgtype in store.types:
            continue
        definition = connection.msgdef
        try:
            if definition.format == MessageDefinitionFormat.MSG:
                store.register(get_types_from_msg(definition.data, connection.msgtype))
            elif definition.format == MessageDefinitionFormat.IDL:
                store.register(get_types_from_idl(definition.data))
        except Exception as exc:  # noqa: BLE001 - the definition parser raises several kinds
            raise LogError(f"{bag}: topic {connection.topic}: the definition of {connection.msgtype} cannot be "
                           f"read ({' '.join(str(exc).split())})") from None
    return store


def _stamp_ns(message, receive_ns: int) -> int:
    header = getattr(message, "header", None)
    stamp = getattr(header, "stamp", None)
    if stamp is None:
        return receive_ns
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _read_sources(path: str, sources: list[Source], required: set[str]) -> tuple[dict[str, _Samples], list[Source]]:
    """Every source's samples, by role, and the sources whose topic the bag declares without messages
    (a recorder keeps a topic it subscribed to that never published: rosbag2's metadata lists it with
    count 0); one-line LogErrors for a bag that cannot be read or has no messages, a missing topic, an
    empty one of the ``required`` roles, or a message type that does not fit."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    try:
        reader = Reader(path)
        reader.open()
    except FileNotFoundError:
        raise LogError(f"no such bag: {path}") from None
    except (ReaderError, *_DECODE_ERRORS, OSError) as exc:
        raise LogError(f"{path}: not a readable ROS 2 bag ({' '.join(str(exc).split())})") from None
    try:
        if reader.message_count == 0:
            raise LogError(f"{path}: the bag has no messages")
        topics = reader.topics
        silent = []
        for s in sources:
            if s.topic not in topics:
                raise LogError(f"{path}: topic {s.topic} (the map's {s.role}) is not in the bag (it has "
                               f"{', '.join(sorted(topics)) or 'no topics'})")
            if topics[s.topic].msgcount == 0:
                if s.role in required:
                    raise LogError(f"{path}: topic {s.topic} (the map's {s.role}) has no messages in the bag")
                silent.append(s)
        store = _typestore(reader, path)
        by_topic: dict[str, list[_Extractor]] = {}
        for s in sources:
            by_topic.setdefault(s.topic, []).append(_Extractor(s, path, topics[s.topic].msgtype or "?"))
        connections = [c for c in reader.connections if c.topic in by_topic]
        for connection, receive_ns, raw in reader.messages(connections=connections):
            try:
                message = store.deserialize_cdr(raw, connection.msgtype)
            except _DECODE_ERRORS as exc:
                raise LogError(f"{path}: a message on {connection.topic} cannot be deserialised as "
                               f"{connection.msgtype} ({' '.join(str(exc).split()) or type(exc).__name__})") from None
            stamp_ns = _stamp_ns(message, receive_ns)
            for extractor in by_topic[connection.topic]:
                extractor.take(message, stamp_ns, receive_ns)
    except ReaderError as exc:
        raise LogError(f"{path}: the bag cannot be read ({' '.join(str(exc).split())})") from None
    finally:
        reader.close()
    return {e.source.role: e.samples for extractors in by_topic.values() for e in extractors}, silent


@dataclass
class BagChannels:
    """What :func:`read_bag` found: native topic -> samples, and notes for the user (what was not read)."""

    channels: dict[str, Series]
    notes: list[str]


def _at(times_ns: np.ndarray, samples: _Samples) -> np.ndarray:
    """``samples``' values (n, k) linearly interpolated at ``times_ns`` (exact where a sample time
    matches); NaN outside their span."""
    t, _, v = samples.arrays()
    if not t.size:
        return np.full((len(times_ns), samples.width), np.nan)
    order = np.argsort(t, kind="stable")
    t, v = t[order].astype(float), v[order]
    query = np.asarray(times_ns, float)
    return np.column_stack([np.interp(query, t, v[:, j], left=np.nan, right=np.nan) for j in range(v.shape[1])])


def read_bag(path: str | Path, bench_map: BenchMap, atmosphere_pa: float) -> BagChannels:
    """The native channels (``/bench/pressure``, ``/bench/valve_command``, ``/imu/orientation``, ``/imu/gyro``,
    ``/imu/accel`` where the log format has it, ``/camera/marker``) of the bag at ``path`` by ``bench_map``.

    ``/bench/pressure`` has a row per sample of the first chamber source; the other pressure sources are
    interpolated linearly to its sample times (exact where the stamps match, NaN outside their span), as
    are the valve voltages to the valve inputs. Gauge pressures become absolute by adding the mapped
    atmosphere, else ``atmosphere_pa`` [Pa] (the parameters')."""
    path = os.fspath(path)
    m = bench_map
    required = {s.role for s in m.chambers}  # the rows of /bench/pressure; gauge ones need their atmosphere
    if m.reference == "gauge" and m.atmosphere is not None:
        required.add(m.atmosphere.role)
    got, silent = _read_sources(path, m.sources(), required)
    interpolated = {s.role for s in (m.supply, m.atmosphere, m.valve_voltage) if s is not None}  # NaN when silent
    notes = [f"topic {s.topic} (the map's {s.role}) has no messages in the bag: "
             + ("its values are NaN" if s.role in interpolated else "its channel is empty") for s in silent]
    for role, samples in got.items():
        if samples.sample_ns and not any(samples.sample_ns) and any(samples.arrival_ns):
            samples.sample_ns = list(samples.arrival_ns)
            notes.append(f"{role}: every header.stamp is 0 (the publisher does not stamp): the receive times are "
                         "its sample times")
    channels: dict[str, Series] = {}
    scale = PRESSURE_UNITS_PA[m.pressure_units]

    first = got[m.chambers[0].role]
    rows_ns, arrival_ns, values = first.arrays()
    if len(m.chambers) == 1:
        chamber = values * scale
    else:
        chamber = np.column_stack([values[:, 0]] + [_at(rows_ns, got[s.role])[:, 0] for s in m.chambers[1:]]) * scale
    if m.atmosphere is not None:
        atmosphere = _at(rows_ns, got[m.atmosphere.role])[:, 0] * scale
    else:
        atmosphere = np.full(rows_ns.size, m.atmosphere_pa if m.atmosphere_pa is not None else np.nan)
    if m.supply is not None:
        supply = _at(rows_ns, got[m.supply.role])[:, 0] * scale
    else:
        supply = np.full(rows_ns.size, np.nan if m.supply_pa is None else m.supply_pa)
    if m.reference == "gauge":
        offset = atmosphere if m.atmosphere is not None or m.atmosphere_pa is not None else atmosphere_pa
        chamber = chamber + np.reshape(offset, (-1, 1))
        if m.supply is not None:
            supply = supply + offset
        if m.atmosphere is None and m.atmosphere_pa is None:
            notes.append(f"gauge pressures made absolute with the parameters' atmosphere_pa = {atmosphere_pa:g} Pa")
    channels["/bench/pressure"] = Series(rows_ns / 1e9, arrival_ns / 1e9, {
        "chamber_pa": chamber, "supply_pa": supply, "atmosphere_pa": atmosphere})

    if m.valve_input is not None:
        t_ns, a_ns, u = got[m.valve_input.role].arrays()
        voltage = np.full((t_ns.size, 3), np.nan) if m.valve_voltage is None else _at(t_ns, got[m.valve_voltage.role])
        channels["/bench/valve_command"] = Series(t_ns / 1e9, a_ns / 1e9, {"input_m2": u, "voltage_v": voltage})

    vectors = (("/imu/orientation", m.orientation, "orientation", "xyzw", 1.0),
               ("/imu/gyro", m.angular_velocity, "angular_velocity_rad_s", "xyz", 1.0),
               ("/imu/accel", m.linear_acceleration, "linear_acceleration_m_s2", "xyz", 1.0),
               ("/camera/marker", m.camera, "position_m", "xyz", LENGTH_UNITS_M[m.camera_units]))
    for topic, source, name, axes, unit in vectors:
        if source is None:
            continue
        if schema_for_topic(topic) is None:
            notes.append(f"{source.role} ({source.topic}) not read: this version's log format has no {topic}")
            continue
        t_ns, a_ns, v = got[source.role].arrays()
        if not t_ns.size and source not in silent:
            notes.append(f"{source.role} ({source.topic}): every message marks it as not measured (covariance -1)")
        channels[topic] = Series(t_ns / 1e9, a_ns / 1e9, {f"{name}.{a}": v[:, i] * unit for i, a in enumerate(axes)})
    return BagChannels(channels, notes)


# --- writing -----------------------------------------------------------------------------------------

#: The topics :func:`write_bag` writes (the layout of ``docs/examples/bench-map.toml``).
CHAMBER_TOPICS = ("/bench/chamber1/pressure", "/bench/chamber2/pressure", "/bench/chamber3/pressure")
BAG_TOPICS = {
    "supply": "/bench/supply/pressure",
    "atmosphere": "/bench/atmosphere/pressure",
    "valve": "/bench/valve_command",
    "orientation": "/imu/orientation",
    "gyro": "/imu/gyro",
    "accel": "/imu/accel",
    "camera": "/mocap/marker/pose",
}


@dataclass
class BagWritten:
    path: str
    messages: int
    topics: list[str]
    notes: list[str]


def write_bag(path: str | Path, log: LogData) -> BagWritten:
    """Write the sensor channels of a native log as a ROS 2 bag directory (rosbag2 version 9, MCAP storage)
    at ``path`` (refused if it exists; written beside it under a temporary name and renamed when complete).

    Pressures as ``sensor_msgs/msg/FluidPressure`` [Pa absolute], one topic per chamber, the supply and the
    atmosphere; valve commands as ``std_msgs/msg/Float64MultiArray`` ``[u1, u2, u3, V1, V2, V3]`` (no header:
    the arrival time is its only time); IMU orientation, rates (and accelerations) as ``sensor_msgs/msg/Imu``
    with the parts not measured marked -1; the camera marker as ``geometry_msgs/msg/PoseStamped`` (identity
    orientation, frame ``camera``). The truth and the estimates are not written (a bag from a bench has none)."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if path.exists():
        raise LogError(f"{path} exists: a bag is a new directory (remove it or name another)")
    store = get_typestore(Stores.ROS2_HUMBLE)
    types = store.types
    notes: list[str] = []
    plan: list[tuple[str, str, Series, Callable]] = []  # (topic, msgtype, series, message maker)

    def header(stamp_ns: int, frame: str):
        sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
        return types["std_msgs/msg/Header"](stamp=types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                            frame_id=frame)

    def fluid(column: np.ndarray, frame: str) -> Callable:
        maker = types["sensor_msgs/msg/FluidPressure"]
        return lambda i, stamp: maker(header=header(stamp, frame), fluid_pressure=float(column[i]), variance=0.0)

    vector3, quaternion = types["geometry_msgs/msg/Vector3"], types["geometry_msgs/msg/Quaternion"]
    missing = np.array([-1.0] + [0.0] * 8)

    def imu(series: Series, name: str, part: str) -> Callable:
        maker, zero = types["sensor_msgs/msg/Imu"], vector3(x=0.0, y=0.0, z=0.0)
        values = series.vector(name)
        cov = {k: np.zeros(9) if k == part else missing for k in ("orientation", "angular_velocity",
                                                                    "linear_acceleration")}

        def make(i: int, stamp: int):
            v = values[i]
            parts = {"orientation": quaternion(x=0.0, y=0.0, z=0.0, w=1.0), "angular_velocity": zero,
                     "linear_acceleration": zero}
            parts[part] = quaternion(x=v[0], y=v[1], z=v[2], w=v[3]) if part == "orientation" \
                else vector3(x=v[0], y=v[1], z=v[2])
            return maker(header=header(stamp, "imu"), **parts, **{f"{k}_covariance": c for k, c in cov.items()})
        return make

    channels = {topic: writable(series)[0] for topic, series in log.channels.items()}
    if "/bench/pressure" not in channels:
        raise LogError(f"{log.path}: the log has no /bench/pressure channel: nothing a bench map could read")
    pressure = channels["/bench/pressure"]
    chamber = np.asarray(pressure.fields["chamber_pa"], float)
    for i, topic in enumerate(CHAMBER_TOPICS):
        plan.append((topic, "sensor_msgs/msg/FluidPressure", pressure, fluid(chamber[:, i], f"chamber{i + 1}")))
    plan.append((BAG_TOPICS["supply"], "sensor_msgs/msg/FluidPressure", pressure,
                 fluid(pressure.fields["supply_pa"], "supply")))
    plan.append((BAG_TOPICS["atmosphere"], "sensor_msgs/msg/FluidPressure", pressure,
                 fluid(pressure.fields["atmosphere_pa"], "atmosphere")))
    if "/bench/valve_command" in channels:
        valve = channels["/bench/valve_command"]
        data = np.hstack([valve.fields["input_m2"], valve.fields["voltage_v"]]).astype(float)
        if np.any(to_ns(valve.sample_time_s, "valve") != to_ns(valve.arrival_time_s, "valve")):
            notes.append("/bench/valve_command: sample times differ from arrival times; a Float64MultiArray "
                         "has no header, so the bag keeps the arrival times only")
        array, layout = types["std_msgs/msg/Float64MultiArray"], types["std_msgs/msg/MultiArrayLayout"]
        plan.append((BAG_TOPICS["valve"], "std_msgs/msg/Float64MultiArray", valve,
                     lambda i, stamp: array(layout=layout(dim=[], data_offset=0), data=data[i].copy())))
    for topic, key, name, part in (("/imu/orientation", "orientation", "orientation", "orientation"),
                                   ("/imu/gyro", "gyro", "angular_velocity_rad_s", "angular_velocity"),
                                   ("/imu/accel", "accel", "linear_acceleration_m_s2", "linear_acceleration")):
        if topic in channels:
            plan.append((BAG_TOPICS[key], "sensor_msgs/msg/Imu", channels[topic], imu(channels[topic], name, part)))
    if "/camera/marker" in channels:
        camera = channels["/camera/marker"]
        p = camera.vector("position_m")
        pose, point = types["geometry_msgs/msg/Pose"], types["geometry_msgs/msg/Point"]
        stamped = types["geometry_msgs/msg/PoseStamped"]
        plan.append((BAG_TOPICS["camera"], "geometry_msgs/msg/PoseStamped", camera, lambda i, stamp: stamped(
            header=header(stamp, "camera"), pose=pose(position=point(x=p[i, 0], y=p[i, 1], z=p[i, 2]),
                                                      orientation=quaternion(x=0.0, y=0.0, z=0.0, w=1.0)))))

    # every message by receive time (stable: the plan's order, then the samples'), as a recorder writes them
    rows = []
    for k, (topic, _, series, _) in enumerate(plan):
        sample_ns = to_ns(series.sample_time_s, f"{topic}: sample time")
        arrival_ns = to_ns(series.arrival_time_s, f"{topic}: arrival time")
        rows.append(np.column_stack([arrival_ns, np.full(arrival_ns.size, k), np.arange(arrival_ns.size), sample_ns]))
    table = np.vstack(rows)
    table = table[np.lexsort((table[:, 2], table[:, 1], table[:, 0]))]
    temporary = None
    try:
        temporary = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent))
        with Writer(temporary / path.name, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            connections = [writer.add_connection(topic, msgtype, typestore=store) for topic, msgtype, _, _ in plan]
            for arrival, k, i, sample in table.tolist():
                message = plan[k][3](i, sample)
                writer.write(connections[k], arrival, store.serialize_cdr(message, plan[k][1]))
        os.replace(temporary / path.name, path)
    except OSError as exc:
        raise LogError(f"cannot write {path}: {(exc.strerror or str(exc)).lower()}") from None
    finally:
        if temporary is not None:
            shutil.rmtree(temporary, ignore_errors=True)
    return BagWritten(str(path), int(table.shape[0]), [topic for topic, *_ in plan], notes)
