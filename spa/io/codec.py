"""The fast JSON codec of the log's messages: records assembled from per-field ``orjson`` texts by
a numba kernel (writing), and messages parsed against their channel's template by a numba number
parser (reading), with ``orjson`` for messages that do not fit.

Writing serialises each field of a channel with one ``orjson`` call and interleaves those texts
with the channel's JSON literals into the records. Reading parses each channel's messages against
a template (its first message with the numbers cut out), converting the numbers exactly; a batch
with any message that does not fit is decoded by orjson, and a message orjson cannot read is
skipped and counted. Measured on a 60 s twin log (158,220 messages, best of 3, loaded machine):
reading 0.68 s with the templates, 2.49 s with orjson for every batch; writing the whole log 1.0 s,
against 4.4 s for orjson serialising the messages alone as flat dicts.
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import orjson
from numba import njit

from models.series import Series
from spa.io.container import HEADER_SIZE, MESSAGE_HEADER
from spa.io.data import Channel, LogError
from spa.io.schemas import FLAT_FIELDS, SCENE, check_schema, empty_fields, expected_fields
from spa.io.visuals import ARC_THICKNESS_M, MARKER_DIAMETER_M

NS = 1_000_000_000
NUMBER, ROW, STRING = 0, 1, 2  # slot kinds: JSON text "[a,b]", "[[a,b],[c,d]]" or '["a","b"]'


MAX_TIME_S = (2**63 - 1) / NS  # the latest time an int64 of nanoseconds holds (~292 years)


def writable(series: Series) -> tuple[Series, int]:
    """``series`` without the samples whose sample or arrival time the format cannot hold (see
    :func:`to_ns`: another writer's log can carry them), and how many were left out."""
    def ok(t_s: np.ndarray) -> np.ndarray:
        return np.isfinite(t_s) & (t_s >= 0.0) & (t_s < MAX_TIME_S)

    keep = ok(series.sample_time_s) & ok(series.arrival_time_s)
    dropped = int(keep.size - np.count_nonzero(keep))
    return (series.select(keep) if dropped else series), dropped


def to_ns(t_s: np.ndarray, what: str) -> np.ndarray:
    """Float seconds -> int64 nanoseconds; LogError (one line) for a time the log format cannot hold."""
    bad = ~(np.isfinite(t_s) & (t_s >= 0.0) & (t_s < MAX_TIME_S))
    if np.any(bad):
        raise LogError(f"{what}: {int(np.count_nonzero(bad))} times outside [0, {MAX_TIME_S:.4g}) s "
                       f"(first {float(t_s[np.argmax(bad)]):.6g} s) cannot be written")
    return np.rint(t_s * 1e9).astype(np.int64)


class Template:
    """Messages of one channel: JSON literals interleaved with slots, each slot a column of values
    serialised by one orjson call, which :func:`fill_records` interleaves (no Python object per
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
        """One number per row from (N,), or a list of k numbers per row from (N, k). NaN -> null; float32
        as float32 (its shortest text)."""
        values = np.ascontiguousarray(values, dtype=values.dtype if values.dtype == np.float32 else
                                      np.float64 if values.dtype.kind == "f" else None)
        self.literal("[" if brackets else "")
        self._slot(orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY), NUMBER if values.ndim == 1 else ROW)
        self.literal("]" if brackets else "")

    def strings(self, values: np.ndarray) -> None:
        self._slot(orjson.dumps(values.astype(str).tolist()), STRING)

    def vector(self, columns, axes: str) -> None:
        for i, axis in enumerate(axes):
            self.literal(("{" if i == 0 else ",") + f'"{axis}":')
            self.numbers(columns[i])
        self.literal("}")


@njit(cache=True, nogil=True)
def fill_records(template, header, literals, literal_ends, first_slot, text, cursor, kind, out, record_start):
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
            if kind[s] == STRING:  # '"' ... '"' with backslash escapes, then ',' or ']'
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
            elif kind[s] == NUMBER:  # up to ',' or ']'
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


#: The resolution each number is written with, by the unit its field's name ends with (longest first): a
#: 700 Pa-noise pressure needs no 17 digits. Pressures to 0.01 Pa, lengths and positions to 1 nm (the camera's
#: noise is 0.1 mm), angles and rates to 1e-9, the valve input (c_f A ~ 1e-8 m^2) to 1e-15 m^2, voltages to 1 uV;
#: the fields without a unit in their name: unit quaternions (IMU orientation, frame rotations) to 1e-9, frame
#: translations [m] to 1 nm. The covariances as float32 (7 digits: an
#: uncertainty needs no more); the rest (set points of either unit, status, colours) as they are.
RESOLUTION = (("_rad_s", 9), ("_m_s", 9), ("_m2", 15), ("_pa", 2), ("_rad", 9), ("_m", 9), ("_v", 6))
NAMED_RESOLUTION = {"orientation": 9, "rotation": 9, "translation": 9}
FLOAT32_FIELDS = ("covariance", "marker_covariance_m2")


def written(name: str, values: np.ndarray) -> np.ndarray:
    """``values`` of field ``name`` (a schema field name, e.g. ``chamber_pa``, ``position_m``) at the precision
    the log holds them with (:data:`RESOLUTION`): what reading the log gives back."""
    if values.dtype.kind != "f":
        return values
    if name in FLOAT32_FIELDS:
        return values.astype(np.float32)
    decimals = NAMED_RESOLUTION.get(name, next((d for unit, d in RESOLUTION if name.endswith(unit)), None))
    if decimals is None:
        return values
    coarse = ~(np.abs(values) < 2.0**52 / 10.0**decimals)  # no digit that fine (or NaN): as it is, no overflow
    with np.errstate(over="ignore", invalid="ignore"):
        return np.where(coarse, values, np.round(values, decimals))


def as_written(series: Series) -> Series:
    """``series`` as a log gives it back: each field at its written precision (:func:`written`; a flattened
    field ``key.x`` by its ``key``)."""
    def read_back(name: str, values: np.ndarray) -> np.ndarray:
        values = written(name.split(".")[0], values)
        if values.dtype != np.float32:
            return values
        text = orjson.dumps(values, option=orjson.OPT_SERIALIZE_NUMPY)  # the float32 texts, read as doubles
        return np.array(orjson.loads(text), dtype=float).reshape(values.shape)

    return Series(series.sample_time_s, series.arrival_time_s,
                  {name: read_back(name, v) for name, v in series.fields.items()})


def _key(name: str) -> str:
    return orjson.dumps(name).decode() + ":"


def _flat_messages(schema_name: str, fields: dict[str, np.ndarray], t: Template) -> None:
    for key, kind, _ in FLAT_FIELDS[schema_name]:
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
            t.vector([written(key, fields[f"{key}.{a}"]) for a in kind], kind)
        else:
            t.numbers(written(key, fields[key]), brackets=kind > 0)
    t.literal("}")


def _scene_messages(fields: dict[str, np.ndarray], t: Template) -> None:
    """One entity per message: the arc as a LINE_STRIP, the markers as spheres (Foxglove schema)."""
    color, arc = fields["color_rgba"], written("arc_points_m", fields["arc_points_m"])
    markers = written("marker_points_m", fields.get("marker_points_m", np.zeros((len(arc), 0, 3))))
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
class Encoder:
    """One channel to write, validated, its samples in arrival order (ties in series order)."""

    schema_name: str
    fields: dict[str, np.ndarray]
    sample_ns: np.ndarray
    arrival_ns: np.ndarray
    sequence: np.ndarray  # each sample's index in the series as given

    @classmethod
    def of(cls, channel: Channel) -> Encoder:
        series = channel.series
        check_schema(channel.topic, channel.schema_name)
        expected_fields(channel.topic, channel.schema_name, series)
        sample_ns = to_ns(series.sample_time_s, f"{channel.topic}: sample_time_s")
        arrival_ns = to_ns(series.arrival_time_s, f"{channel.topic}: arrival_time_s")
        if np.all(arrival_ns[1:] >= arrival_ns[:-1]):
            return cls(channel.schema_name, series.fields, sample_ns, arrival_ns, np.arange(len(series)))
        order = np.argsort(arrival_ns, kind="stable")
        return cls(channel.schema_name, {k: v[order] for k, v in series.fields.items()}, sample_ns[order],
                   arrival_ns[order], order)

    @classmethod
    def empty(cls, schema_name: str) -> Encoder:
        """A channel with no samples."""
        none = np.zeros(0, np.int64)
        return cls(schema_name, {}, none, none, none)

    def template(self, rows: slice) -> Template:
        """The messages of samples ``rows``."""
        t = Template()
        sec, nsec = np.divmod(self.sample_ns[rows], NS)
        fields = {k: v[rows] for k, v in self.fields.items()}
        scene = self.schema_name == SCENE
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


def window_inputs(encoders: list[Encoder], rows: list[slice], channel: np.ndarray, header: np.ndarray) -> tuple:
    """The arguments of :func:`fill_records` but the outputs, and the bytes those need, for the
    samples ``rows`` of each channel; ``channel`` and ``header`` are their records' channel indexes
    and headers (lengths unset), in record order."""
    active = [i for i, r in enumerate(rows) if r.stop > r.start]
    templates = [encoders[i].template(rows[i]) for i in active]
    template_of = np.zeros(len(encoders), np.uint64)
    template_of[active] = np.arange(len(active))
    columns = [c for t in templates for c in t.columns]
    kinds = np.array([k for t in templates for k in t.kinds], np.int64)
    cursor = np.cumsum([0] + [len(c) for c in columns[:-1]], dtype=np.uint64) + np.where(kinds == ROW, 2, 1).astype(
        np.uint64)
    literals = [lit for t in templates for lit in t.literals]
    literal_bytes = sum(sum(map(len, t.literals)) * (rows[i].stop - rows[i].start)
                        for t, i in zip(templates, active, strict=True))
    return ((template_of[channel], header.view(np.uint8).reshape(-1, HEADER_SIZE),
             np.frombuffer(b"".join(literals), np.uint8), np.cumsum([0] + list(map(len, literals)), dtype=np.uint64),
             np.cumsum([0] + [len(t.columns) for t in templates], dtype=np.uint64),
             np.frombuffer(b"".join(columns), np.uint8), cursor, kinds),
            header.size * HEADER_SIZE + literal_bytes + sum(map(len, columns)))


def messages(channel: Channel) -> tuple[np.ndarray, list[bytes]]:
    """The messages of one channel as a log holds them (the writer's bytes, :func:`fill_records`), in
    arrival order, and their log times (arrival) [ns]: what a live view publishes."""
    encoder = Encoder.of(channel)
    n = encoder.arrival_ns.size
    header = np.zeros(n, MESSAGE_HEADER)
    (template, header_bytes, literals, literal_ends, first_slot, text, cursor, kind), capacity = window_inputs(
        [encoder], [slice(0, n)], np.zeros(n, np.int64), header)
    out, record_start = np.empty(capacity, np.uint8), np.empty(n + 1, np.uint64)
    fill_records(template, header_bytes, literals, literal_ends, first_slot, text, cursor, kind, out, record_start)
    starts = record_start.astype(np.int64).tolist()
    return encoder.arrival_ns, [out[a + HEADER_SIZE:b].tobytes() for a, b in zip(starts[:-1], starts[1:], strict=True)]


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
    exponent = np.int64(0)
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
def parse_messages(buf, starts, ends, literals, literal_ends, values):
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


def parse_batch(buf: np.ndarray, starts: np.ndarray, ends: np.ndarray, template: tuple) -> np.ndarray | None:
    """The numbers of messages ``buf[starts[i]:ends[i]]`` by their template, None if one does not fit."""
    literals, literal_ends = template[:2]
    values = np.empty((starts.size, literal_ends.size - 2))
    fits = parse_messages(buf, starts.astype(np.uint64), ends.astype(np.uint64), literals, literal_ends, values)
    return values if fits else None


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


def _columns(values: Sequence, layout: dict, prefix: str, out: dict[str, np.ndarray]) -> None:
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
    columns = zip(*map(get, values), strict=True) if len(keys) > 1 else [list(map(get, values))]
    for key, column in zip(keys, columns, strict=True):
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


class ChannelReader:
    """Collects one channel's messages, a batch (its messages in one chunk) at a time: parsed
    against the channel's template (:meth:`_template`) into a table of numbers, or decoded."""

    def __init__(self, topic: str, schema_name: str) -> None:
        self.topic, self.schema_name = topic, schema_name
        self.layout: dict | bool | None = None  # the JSON layout (_layout); for SceneUpdates: spheres or not
        self.template: tuple | None | bool = None  # (literals, literal_ends, field -> slots or string); False: none
        self.batches: list[tuple[np.ndarray, np.ndarray | dict]] = []
        self.row_shapes: dict | None = None  # field -> the shape of one message's value
        # messages that are not JSON or do not fit, and the first reason
        self.kept, self.skipped, self.skip_reason = 0, 0, ""

    def _decode(self, messages: list[dict]) -> dict[str, np.ndarray]:
        """The fields of decoded messages, ``timestamp.sec`` and ``.nsec`` included."""
        if self.schema_name == SCENE:
            if self.layout is None:
                self.layout = bool(messages[0]["entities"][0]["spheres"])
            return _decode_scene(messages, self.layout is True)
        layout = self.layout if isinstance(self.layout, dict) else _layout(messages[0])
        self.layout = layout
        fields: dict[str, np.ndarray] = {}
        _columns(messages, layout, "", fields)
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
        template = self.parse_template
        values = parsed[0] if parsed else parse_batch(buf, starts, ends, template) if template else None
        if values is not None:
            self.row_shapes = self.row_shapes or {k: () if isinstance(v, str) else v.shape
                                                  for k, v in self._slots().items()}
            self._keep(log_ns, values)
            return
        texts = [payload[a:b] for a, b in zip(starts.tolist(), ends.tolist(), strict=True)]
        try:
            fields = self._decode(orjson.loads(b"[" + b",".join(texts) + b"]"))
            shapes = {k: v.shape[1:] for k, v in fields.items()}
            if self.row_shapes and shapes != self.row_shapes:
                raise ValueError("the shape of a field changes")
            self.row_shapes = shapes
            self._keep(log_ns, fields)
        except (KeyError, IndexError, TypeError, ValueError):
            self._add_one_by_one(texts, log_ns)

    def _add_one_by_one(self, texts: list[bytes], log_ns: np.ndarray) -> None:
        """A batch with a message that is not JSON or does not fit the layout: those are skipped
        and counted (:attr:`skipped`, :attr:`skip_reason`), the others kept."""
        kept, messages = [], []
        for i, text in enumerate(texts):
            try:
                message = orjson.loads(text)
                shapes = {k: v.shape[1:] for k, v in self._decode([message]).items()}
                self.row_shapes = self.row_shapes or shapes
                if shapes != self.row_shapes:
                    raise ValueError(f"its fields have the shapes {shapes}, the channel's are {self.row_shapes}")
            except (KeyError, IndexError, TypeError, ValueError) as exc:
                self.skipped += 1
                self.skip_reason = self.skip_reason or f"{type(exc).__name__}: {exc}"
                continue
            kept.append(i)
            messages.append(message)
        if messages:
            self._keep(log_ns[kept], self._decode(messages))

    def _keep(self, log_ns: np.ndarray, values: np.ndarray | dict) -> None:
        self.batches.append((log_ns, values))
        self.kept += log_ns.size

    def take(self) -> Series:
        """:meth:`series` of the messages added since the last take, which are then forgotten."""
        series = self.series()
        self.batches = []
        return series

    def _fields(self, values: np.ndarray) -> dict[str, np.ndarray]:
        """The fields of a table of parsed numbers."""
        return {name: np.full(len(values), slots) if isinstance(slots, str) else np.take(values, slots, axis=1)
                for name, slots in self._slots().items()}

    @property
    def parse_template(self) -> tuple | None:
        """The template numbers are parsed by (:func:`parse_batch`), None while there is none."""
        return self.template if isinstance(self.template, tuple) else None

    def _slots(self) -> dict:
        """The template's field -> slots (or string); only called once numbers were parsed by it."""
        template = self.parse_template
        if template is None:
            raise LogError(f"{self.topic}: parsed numbers without a template")
        return template[2]

    def series(self) -> Series:
        """The messages so far, in log order (messages skipped as :meth:`add` says); a LogError
        if there were messages but none fits."""
        if not self.batches and self.skipped and not self.kept:
            raise LogError(f"{self.topic}: messages do not fit the {self.schema_name} layout ({self.skip_reason})")
        if not self.batches:
            return Series(np.zeros(0), np.zeros(0), empty_fields(self.schema_name))
        log_ns = np.concatenate([b[0] for b in self.batches])
        parts = [b[1] for b in self.batches]
        tables = [p for p in parts if isinstance(p, np.ndarray)]
        if len(tables) == len(parts):
            fields = self._fields(np.concatenate(tables))
        else:
            parts = [self._fields(p) if isinstance(p, np.ndarray) else p for p in parts]
            try:
                fields = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
            except ValueError:
                raise LogError(f"{self.topic}: the shape of a field changes within the log") from None
        sec, nsec = fields.pop("timestamp.sec"), fields.pop("timestamp.nsec")  # integers, exact as float64
        stamped = np.isfinite(sec) & np.isfinite(nsec)
        if not np.all(stamped):
            self.skipped += int(np.count_nonzero(~stamped))
            self.skip_reason = self.skip_reason or "a timestamp is null"
            sec, nsec, log_ns = sec[stamped], nsec[stamped], log_ns[stamped]
            fields = {k: v[stamped] for k, v in fields.items()}
        return Series(_seconds(sec, nsec), log_ns / 1e9, fields)


_SEC_NS_MAX = float(2**63 // NS - 1)  # sec * NS + nsec fits int64


def _seconds(sec: np.ndarray, nsec: np.ndarray) -> np.ndarray:
    """A JSON timestamp in seconds: exactly rounded from integer nanoseconds where those fit int64,
    else (a time beyond year 2262 or before 1677, which only a foreign writer makes) sec + nsec/1e9."""
    fits = np.abs(sec) <= _SEC_NS_MAX
    if np.all(fits):
        return (sec.astype(np.int64) * NS + nsec.astype(np.int64)) / 1e9
    out = sec + nsec / 1e9
    out[fits] = (sec[fits].astype(np.int64) * NS + nsec[fits].astype(np.int64)) / 1e9
    return out
