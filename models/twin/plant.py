"""The digital twin as a steppable plant for a closed control loop (paper Fig. 1, issue 10).

:class:`Plant` runs the same bench loop as :func:`models.twin.bench.simulate` (the ``_run`` kernel through
:class:`~models.twin.bench.BenchLoop`), one 1 kHz tick per :meth:`Plant.step`: the valve input u [m^2]
is held over the tick (turned into a voltage, spool, tube, coupling, hysteresis, heat extras exactly as
in ``simulate``), or :meth:`Plant.step_regulated` runs the bench's own PI pressure regulator on a
pressure reference. Every sensor draw is made up front from the run's seeded streams; a sample is
computed from the truth record once the ticks around its sample time are recorded, and a step returns
the samples whose arrival time has passed (:class:`Arrival`). After a run, :meth:`Plant.channels` holds
every channel ``simulate`` would have written for the same scenario, seed and drive, to the bit.

Timing: tick k is at ``t_k = k / rate``; the step at tick k records the command at ``t_k``, integrates to
``t_{k+1}`` and returns every sample with an arrival time ``<= t_{k+1}`` not returned before (so each
arrives at the first tick whose time is at or after its arrival time; the valve command of tick k,
which arrives at ``t_k``, is returned by the step that issues it). After the last tick ``N``
(``duration_s``) one more step may issue the command at ``t_N`` (it does not integrate).

Faults (the mechanism of the scenario's ``[[faults]]``, plus what a control loop test needs): the
scenario's faults; :meth:`Plant.add_fault` for a sensor dropout or stop from now on;
:meth:`Plant.set_supply_pressure` (a supply pressure drop: the truth's reservoir and the supply sensor);
:meth:`Plant.corrupt` (a NaN sample) and :meth:`Plant.delay` (a late sample).
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from models import pcc
from models.params import ParamError, Params
from models.series import Series
from models.twin import bench
from models.twin import scenarios as scenario_files
from models.twin.scenarios import FAULT_SENSORS, Fault, Scenario, ScenarioError

#: The topics a step can deliver (the truth is read with :meth:`Plant.truth`; its channel is in the log).
DELIVERED = bench.TOPICS[:-1]


class Arrival(NamedTuple):
    """One sample as it reaches the bench computer: ``fields`` maps the log's field names to this
    sample's value (a float or a (3,) row), as in :class:`~models.series.Series`."""

    topic: str
    sample_time_s: float
    arrival_time_s: float
    fields: dict

    def vector(self, prefix: str) -> np.ndarray:
        """Fields ``prefix.x``, ``.y``, ``.z`` (and ``.w``) as one array (a quaternion is x, y, z, w)."""
        return np.array([self.fields[f"{prefix}.{a}"] for a in ("x", "y", "z", "w") if f"{prefix}.{a}" in self.fields])


@dataclass
class PlantTruth:
    """The true state at ``t_s`` [s]: pressures [Pa], lengths [m], length rates [m/s] (3,); the PCC
    configuration (arc length [m], phi, theta [rad]); the tip (end of the PCC part, (CF)1) and the marker
    (cam_p_marker, noise free) [m] (3,); the gyro bias [rad/s] (3,)."""

    t_s: float
    pressure_pa: np.ndarray
    length_m: np.ndarray
    length_rate_m_s: np.ndarray
    arc_length_m: float
    phi_rad: float
    theta_rad: float
    tip_position_m: np.ndarray
    marker_position_m: np.ndarray
    gyro_bias_rad_s: np.ndarray


class _Stream:
    """Delivery state of one channel: clock (Python lists for the per-tick checks) and computed values."""

    def __init__(self, topic: str, clock: bench.Clock):
        self.topic, self.clock = topic, clock
        self.sample = clock.sample_time_s.tolist()
        self.arrival = clock.arrival_time_s.tolist()  # as drawn (a delayed sample's is in clock and the heap)
        self.need = clock.need.tolist()
        self.n = len(self.sample)
        self.values: dict[str, np.ndarray] | None = None
        self.computed = 0  # samples [0, computed) have values
        self.ready = 0  # samples [0, ready) can be computed (their ticks are recorded)
        self.next = 0  # samples [0, next) are delivered or dropped
        self.all_kept = bool(clock.keep.all())  # no occlusion or fault: batches are slices
        self.late: set[int] = set()  # delivered from the late heap instead
        self.nan: set[int] = set()


class Plant:
    """The twin stepped tick by tick (module docstring).

    ``scenario`` (object, built-in name or path; any drive, closed-loop included) gives the duration, the
    start and the faults; without it the plant starts at rest at ``initial_pressure_pa`` (3,) [Pa]
    (default: the atmosphere) and runs for ``duration_s`` [s]. ``params`` are the nominal parameters
    (the truth deviates from them by ``seed``, as in ``simulate``). ``deliver``: the topics a step returns
    (each costs its sensor model per batch of arrivals; the others are computed by :meth:`channels`).
    """

    def __init__(self, params: Params, seed: int, duration_s: float | None = None,
                 scenario: Scenario | str | Path | None = None, initial_pressure_pa=None, deliver=DELIVERED):
        bad = set(deliver) - set(DELIVERED)
        if bad:
            raise ValueError(f"deliver: {', '.join(sorted(bad))} not among {', '.join(DELIVERED)}")
        self._wall_start = time.perf_counter()
        if bench.effective_twin(params).mechanics != "pcc":  # its truth() and per-tick sampling are PCC's
            raise ParamError('the closed-loop plant runs the PCC twin only: set [twin] mechanics = "pcc"')
        if scenario is not None and initial_pressure_pa is not None:
            raise ScenarioError("give initial_pressure_pa in the scenario or without one, not both")
        if scenario is None:
            if duration_s is None:
                raise ScenarioError("a plant without a scenario needs duration_s")
            p0 = (None if initial_pressure_pa is None
                  else tuple(_vector(initial_pressure_pa, "initial_pressure_pa").tolist()))
            scenario = Scenario("plant", "the twin stepped by a control loop", float(duration_s), "closed-loop", {},
                                initial_pressure_pa=p0)
        elif not isinstance(scenario, Scenario):
            scenario = scenario_files.load(scenario)
        duration = scenario.duration_s if duration_s is None else float(duration_s)
        self._loop = loop = bench.BenchLoop(scenario, params, seed, duration)
        self.params, self.seed, self.duration_s, self.n_ticks = params, loop.seed, loop.duration_s, loop.n_ticks
        self._t_tick = loop.t_tick.tolist()
        self._streams = {topic: _Stream(topic, loop.clocks[topic]) for topic in bench.TOPICS}
        self._delivered = [self._streams[t] for t in DELIVERED if t in deliver]
        self._late: list[tuple[float, int, str, int]] = []  # heap of (arrival, order, topic, index)
        self._late_order = itertools.count()

    # --- time and truth ---------------------------------------------------------------------------

    @property
    def scenario(self) -> Scenario:
        return self._loop.scenario

    @property
    def tick(self) -> int:
        """Ticks run so far (the next step is tick ``tick``)."""
        return self._loop.ticks_run

    @property
    def t_s(self) -> float:
        """The plant's time [s]: the tick the state has reached."""
        return self._t_tick[min(self._loop.ticks_run, self.n_ticks)]

    @property
    def done(self) -> bool:
        """Every tick has run (the command at the last tick included)."""
        return self._loop.ticks_run > self.n_ticks

    def truth(self) -> PlantTruth:
        """The true state now (:class:`PlantTruth`)."""
        loop = self._loop
        x, geo = loop.x, loop.truth.geometry
        q = loop.config_m @ x[bench.L:bench.L + 3]
        phi, theta = pcc.phi_theta(q[1:])
        return PlantTruth(self.t_s, x[bench.P:bench.P + 3].copy(), x[bench.L:bench.L + 3].copy(),
                          x[bench.LD:bench.LD + 3].copy(), float(q[0]), float(phi), float(theta),
                          pcc.tip_pose(q)[1], pcc.marker_position(q, geo),
                          loop.bias[min(loop.ticks_run, self.n_ticks)].copy())

    # --- stepping ---------------------------------------------------------------------------------

    def step(self, u_m2) -> list[Arrival]:
        """One tick with the valve input ``u_m2`` (3,) [m^2] held (saturated at ``+-max_input_m2``); the
        samples that arrived by the end of the tick."""
        return self._step(u_m2, False, "u_m2")

    def step_regulated(self, p_ref_pa) -> list[Arrival]:
        """One tick of the bench's PI pressure regulator (as ``simulate`` runs it) on the pressure references
        ``p_ref_pa`` (3,) [Pa absolute]; the samples that arrived by the end of the tick."""
        return self._step(p_ref_pa, True, "p_ref_pa")

    def _step(self, value, regulate: bool, name: str) -> list[Arrival]:
        loop = self._loop
        k = loop.ticks_run
        if k > self.n_ticks:
            raise ScenarioError(f"the plant's run of {self.duration_s:g} s is over ({k} ticks)")
        loop.program[k] = _vector(value, name)
        loop.run(k + 1, regulate)
        return self._deliver(self.t_s)

    # --- delivery ---------------------------------------------------------------------------------

    def _deliver(self, now_s: float) -> list[Arrival]:
        out: list[Arrival] = []
        ticks = self._loop.ticks_run
        for st in self._delivered:
            j = st.next
            if j < st.n and st.arrival[j] <= now_s and st.need[j] <= ticks:
                end = j + 1
                while end < st.n and st.arrival[end] <= now_s and st.need[end] <= ticks:
                    end += 1
                if end > st.computed:
                    self._compute(st)
                keep = st.clock.keep
                for i in range(j, end):
                    if keep[i] and i not in st.late:
                        out.append(self._arrival(st, i, st.arrival[i]))
                st.next = end
        while self._late and self._late[0][0] <= now_s:
            arrival, _, topic, i = heapq.heappop(self._late)
            st = self._streams[topic]
            if i >= st.computed:
                self._compute(st)
            if st.clock.keep[i]:
                out.append(self._arrival(st, i, arrival))
        return out

    def _arrival(self, st: _Stream, i: int, arrival_s: float) -> Arrival:
        if st.values is None:
            raise RuntimeError(f"{st.topic}: sample {i} delivered before any of the stream's values were computed")
        return Arrival(st.topic, st.sample[i], arrival_s, {name: v[i] for name, v in st.values.items()})

    def _compute(self, st: _Stream) -> None:
        """Values of every sample whose ticks are recorded (the due ones among them), as one batch."""
        ticks = self._loop.ticks_run
        while st.ready < st.n and st.need[st.ready] <= ticks:
            st.ready += 1
        a, b = st.computed, st.ready
        if a == b:
            return
        index = slice(a, b) if st.all_kept else a + np.flatnonzero(st.clock.keep[a:b])
        if st.all_kept or (isinstance(index, np.ndarray) and index.size):
            fields = self._loop.fields(st.topic, index)
            if st.values is None:
                st.values = {name: np.zeros((st.n,) + v.shape[1:]) for name, v in fields.items()}
            for name, v in fields.items():
                st.values[name][index] = v
            for i in st.nan.intersection(range(a, b)) if st.nan else ():
                for v in st.values.values():
                    v[i] = np.nan
        st.computed = b

    # --- faults -----------------------------------------------------------------------------------

    def add_fault(self, sensor: str, start_s: float, duration_s: float = math.inf) -> None:
        """No samples of ``sensor`` (a scenario fault sensor: "imu", "gyro", "imu_orientation", "camera",
        "pressure") with a sample time in ``[start_s, start_s + duration_s)`` from now on (samples already
        delivered stay); ``duration_s = inf`` is a "stop". Recorded in the run's scenario."""
        if sensor not in FAULT_SENSORS:
            raise ScenarioError(f"fault sensor: expected one of {', '.join(FAULT_SENSORS)}, got {sensor!r}")
        if not (math.isfinite(start_s) and duration_s > 0.0):
            raise ScenarioError(f"fault: start_s must be finite and duration_s > 0, got {start_s!r}, {duration_s!r}")
        fault = Fault(sensor, "stop" if math.isinf(duration_s) else "dropout", float(start_s), float(duration_s))
        loop = self._loop
        loop.scenario = dataclasses.replace(loop.scenario, faults=loop.scenario.faults + (fault,))
        for topic, name in bench.TOPIC_SENSORS.items():
            if fault in loop.scenario.faults_of(name):
                st = self._streams[topic]
                st.clock.keep[st.next:] &= ~fault.covers(st.clock.sample_time_s[st.next:])
                st.all_kept = bool(st.clock.keep.all())

    def set_supply_pressure(self, supply_pa: float) -> None:
        """The supply pressure [Pa absolute] from now on: the valves' reservoir and the supply sensor."""
        supply_pa = float(supply_pa)
        if not (math.isfinite(supply_pa) and supply_pa > 0.0):
            raise ScenarioError(f"supply pressure must be finite and > 0, got {supply_pa!r}")
        loop = self._loop
        k = min(loop.ticks_run, self.n_ticks)
        loop.kp[0]["supply_pa"] = supply_pa
        loop.supply_pa[k:] = supply_pa
        st = self._streams["/bench/pressure"]
        st.computed = min(st.computed, k)  # computed ahead with the old supply: again

    def _undelivered(self, topic: str, sample_time_s: float) -> tuple[_Stream, int]:
        if topic not in DELIVERED:
            raise ScenarioError(f"topic: expected one of {', '.join(DELIVERED)}, got {topic!r}")
        st = self._streams[topic]
        for i in range(max(st.next, int(np.searchsorted(st.clock.sample_time_s, sample_time_s))), st.n):
            if st.clock.keep[i] and i not in st.late and i >= st.computed:
                return st, i
        raise ScenarioError(f"{topic}: no sample left to change at or after t = {sample_time_s:g} s")

    def corrupt(self, topic: str, sample_time_s: float) -> float:
        """The first sample of ``topic`` at or after ``sample_time_s`` not yet computed arrives with NaN
        values; returns its sample time [s]."""
        st, i = self._undelivered(topic, sample_time_s)
        st.nan.add(i)
        return st.sample[i]

    def delay(self, topic: str, sample_time_s: float, extra_s: float) -> float:
        """The first sample of ``topic`` at or after ``sample_time_s`` not yet computed arrives ``extra_s``
        [s] later (after samples taken behind it); returns its sample time [s]."""
        if not (math.isfinite(extra_s) and extra_s > 0.0):
            raise ScenarioError(f"delay: extra_s must be finite and > 0, got {extra_s!r}")
        st, i = self._undelivered(topic, sample_time_s)
        arrival = st.arrival[i] + extra_s
        st.clock.arrival_time_s[i] = arrival
        st.late.add(i)
        heapq.heappush(self._late, (arrival, next(self._late_order), topic, i))
        return st.sample[i]

    # --- the log ----------------------------------------------------------------------------------

    def channels(self) -> dict[str, Series]:
        """Every channel of the run so far, as ``simulate`` returns them: each kept sample whose ticks are
        recorded (delivered or not yet), the truth included."""
        out = {}
        for topic, st in self._streams.items():
            self._compute(st)
            index = np.flatnonzero(st.clock.keep[:st.computed])
            if st.values is None:  # nothing computed yet: the empty channel with its fields
                fields = self._loop.fields(topic, index)
            else:
                fields = {name: v[index] for name, v in st.values.items()}
            out[topic] = Series(st.clock.sample_time_s[index], st.clock.arrival_time_s[index], fields)
        return out

    def run(self) -> bench.BenchRun:
        """The run so far as :class:`~models.twin.bench.BenchRun` (the log ``spa simulate`` would write)."""
        loop = self._loop
        t = self.t_s
        wall = time.perf_counter() - self._wall_start
        return bench.BenchRun(self.channels(), loop.scenario, loop.scenario.to_toml(), self.params, loop.truth,
                              self.seed, t, t / wall if wall > 0 else math.inf)


def _vector(value, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=float)
    if v.shape != (3,) or not math.isfinite(v[0] + v[1] + v[2]):
        raise ValueError(f"{name}: expected 3 finite numbers, got {value!r}")
    return v
