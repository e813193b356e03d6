"""``--live``: what ``spa control`` and ``spa smooth --method fixed-lag`` serve to Foxglove while they run
(:class:`spa.io.live.LiveServer`), fed from the loop's and the replay's own results.

- :class:`LoopFeed` observes the closed loop (``controllers.loop.run_loop``'s ``observer``): the samples
  each tick receives (sensors and valve commands, as the log holds them), the feedback the controllers
  apply (``/estimate/<feedback>/state`` as ``spa control`` logs it, with its backbone and frame), and
  the twin's truth at the visual rate (``/truth/state``, ``/visual/actuator``, ``/tf``).
- :class:`ReplayFeed` observes the fixed-lag replay (``estimation.online.fixed_lag.replay``'s
  ``observer``): the estimate with its covariance, its backbone and frame, and the log's channels up to
  the replay's time (by arrival).

Both hand a batch to the server every :data:`FLUSH_S` of run time; the loop only appends to lists
between flushes. The server encodes and publishes in its own thread.
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Callable
from typing import Protocol

import numpy as np

from estimation.estimate import Estimate, topic
from models.params import Geometry, Params
from models.series import Series
from spa.io.live import LiveServer

FLUSH_S = 0.1  # [s of run time] between batches handed to the server: 10 updates per second of the run


class Feed(Protocol):
    def flush(self) -> None: ...


@contextlib.contextmanager
def serving(port: int | None, channels: list[tuple[str, str]], feed: Callable[[LiveServer], Feed]):
    """A live view on ``port`` (None: none) serving ``channels``: yields the ``feed(server)`` to observe
    the run with (None without a view); on leaving, the feed's last batch is published and the server
    stopped (always, on an error or Ctrl-C too)."""
    if port is None:
        yield None
        return
    with LiveServer(channels, port) as server:
        print(f"spa: live view at {server.url} (Foxglove: Open connection, Foxglove WebSocket)", file=sys.stderr,
              flush=True)
        observer = feed(server)
        yield observer
        observer.flush()


def estimate_topics(method: str) -> list[tuple[str, str]]:
    """The channels of one estimate in a live view: its state, backbone and tip frame."""
    from spa.pipeline import estimate_visual_topics

    return [(topic(method), "spa.ChamberEstimate"), *estimate_visual_topics(method)]


def _concat(estimates: list[Estimate]) -> Estimate:
    first = estimates[0]
    return Estimate(first.method, np.concatenate([e.t_s for e in estimates]), np.concatenate([e.x for e in estimates]),
                    np.concatenate([e.cov for e in estimates]),
                    {k: np.concatenate([e.extra[k] for e in estimates]) for k in first.extra})


class _EstimateVisuals:
    """An estimate's channels for a batch: the state series, its backbone and tip frame at the visual rate
    (continuing across batches as one series would)."""

    def __init__(self, method: str, params: Params):
        self.method, self.params = method, params
        self.after_s: float | None = None

    def batch(self, est: Estimate) -> dict[str, Series]:
        from spa.pipeline import estimate_visual_channels

        series = est.to_series(self.params)
        drawn = estimate_visual_channels(self.method, series, self.params.geometry, self.after_s)
        self.after_s = float(series.sample_time_s[-1])
        return {topic(self.method): series} | {c.topic: c.series for c in drawn}


class LoopFeed:
    """The closed loop's observer (module docstring): ``feedback`` is the loop's feedback name; its
    estimate is logged as ``spa control`` does (controllers/experiment.py: no covariance online)."""

    def __init__(self, server: LiveServer, params: Params, feedback: str):
        from models.twin.plant import DELIVERED

        self.server, self.params, self.feedback = server, params, feedback
        self.topics = list(DELIVERED)
        self.arrivals: list = []
        self.rows: list[tuple] = []
        self.truth: list = []
        self.truth_slot = -1
        self.next_flush_s = 0.0
        self.visuals = _EstimateVisuals(feedback, params)
        self.truth_after_s: float | None = None
        self.truth_geometry: Geometry | None = None
        from spa.pipeline import VISUAL_RATE_HZ

        self.visual_rate_hz = VISUAL_RATE_HZ  # looked up once: __call__ runs every control tick

    @staticmethod
    def channels(feedback: str) -> list[tuple[str, str]]:
        from models.twin.plant import DELIVERED
        from spa.pipeline import known_schema

        return ([(t, known_schema(t)) for t in DELIVERED] + estimate_topics(feedback)
                + [("/truth/state", "spa.ChamberState"), ("/visual/actuator", "foxglove.SceneUpdate"),
                   ("/tf", "foxglove.FrameTransform")])

    def __call__(self, plant, arrivals, applied) -> None:
        self.arrivals += arrivals
        if applied is not None:
            self.rows.append(applied)
        now = plant.t_s
        slot = math.floor(now * self.visual_rate_hz + 1e-9)
        if slot != self.truth_slot:
            self.truth_slot = slot
            self.truth.append(plant.truth())
        if self.truth_geometry is None:
            from models.twin.bench import truth_params

            self.truth_geometry = truth_params(plant.params, plant.seed).geometry
        if now + 1e-12 >= self.next_flush_s:
            self.next_flush_s = now + FLUSH_S
            self.flush()

    def flush(self) -> None:
        """Hand what was observed since the last flush to the server."""
        arrivals, rows, truth = self.arrivals, self.rows, self.truth
        self.arrivals, self.rows, self.truth = [], [], []
        self.server.add(lambda: self._batch(arrivals, rows, truth))

    def _batch(self, arrivals: list, rows: list[tuple], truth: list) -> dict[str, Series]:
        from spa.pipeline import TRUTH_RGBA, arc_channel, tip_transform_channel

        batch = {}
        for name in self.topics:
            mine = [a for a in arrivals if a.topic == name]
            if mine:
                batch[name] = Series(np.array([a.sample_time_s for a in mine]),
                                     np.array([a.arrival_time_s for a in mine]),
                                     {k: np.array([a.fields[k] for a in mine]) for k in mine[0].fields})
        if rows:
            t, x, _, applied, ms, live = (np.array(c, dtype=float) for c in zip(*rows, strict=True))
            est = Estimate(self.feedback, t, x.reshape(-1, 9), np.full((t.size, 9, 9), np.nan),
                           {"applied_s": applied, "tick_ms": ms, "imu_live": live})
            batch |= self.visuals.batch(est)
        if truth:
            t = np.array([s.t_s for s in truth])
            fields = {name: np.array([getattr(s, name) for s in truth]) for name in (
                "pressure_pa", "length_m", "length_rate_m_s", "arc_length_m", "phi_rad", "theta_rad",
                "gyro_bias_rad_s")}
            for name in ("tip_position_m", "marker_position_m"):
                fields |= {f"{name}.{a}": np.array([getattr(s, name)[i] for s in truth]) for i, a in enumerate("xyz")}
            state = Series(t, t, fields)
            arc = arc_channel("/visual/actuator", "actuator", TRUTH_RGBA, state, self.truth_geometry,
                              self.truth_after_s)
            frame = tip_transform_channel(state, self.truth_geometry, after_s=self.truth_after_s)
            self.truth_after_s = float(t[-1])
            batch |= {"/truth/state": state, arc.topic: arc.series, frame.topic: frame.series}
        return batch


class ReplayFeed:
    """The fixed-lag replay's observer (module docstring) over the log's ``channels`` (topic -> Series)."""

    def __init__(self, server: LiveServer, params: Params, channels: dict[str, Series]):
        self.server, self.params = server, params
        self.inputs = {name: s.select(np.argsort(s.arrival_time_s, kind="stable")) for name, s in channels.items()}
        self.sent = dict.fromkeys(channels, 0)
        self.estimates: list[Estimate] = []
        self.next_flush_s = -math.inf
        self.visuals = _EstimateVisuals("fixed-lag", params)

    def __call__(self, est: Estimate) -> None:
        self.estimates.append(est)
        now = float(est.t_s[-1])
        if now >= self.next_flush_s:
            self.next_flush_s = now + FLUSH_S
            self.flush(now)

    def flush(self, now_s: float = math.inf) -> None:
        """Hand the estimates so far and the inputs that arrived by ``now_s`` to the server."""
        batch = {}
        for name, series in self.inputs.items():
            end = int(np.searchsorted(series.arrival_time_s, now_s, side="right"))
            if end > self.sent[name]:
                batch[name] = series.select(slice(self.sent[name], end))
                self.sent[name] = end
        estimates, self.estimates = self.estimates, []
        self.server.add(lambda: self._batch(batch, estimates))

    def _batch(self, inputs: dict[str, Series], estimates: list[Estimate]) -> dict[str, Series]:
        from spa.pipeline import sensor_visual_channels

        drawn = {c.topic: c.series for c in sensor_visual_channels(inputs, self.params.geometry)}
        return inputs | drawn | (self.visuals.batch(_concat(estimates)) if estimates else {})


def replay_view(port: int | None, log, params: Params):
    """:func:`serving` the fixed-lag replay of ``log`` (:class:`~spa.io.LogData`) with :class:`ReplayFeed`: the
    channels of ``spa smooth``'s output, i.e. the log's of a schema spa writes, the estimate's and the sensors'
    drawing."""
    from spa.io import SCHEMAS
    from spa.pipeline import SENSOR_VISUALS

    new = dict(estimate_topics("fixed-lag")) | SENSOR_VISUALS  # a previous run's are not served again
    inputs = {name: series for name, series in log.channels.items()
              if log.schemas[name] in SCHEMAS and name not in new}
    channels = [(name, log.schemas[name]) for name in inputs] + list(new.items())
    return serving(port, channels, lambda server: ReplayFeed(server, params, inputs))
