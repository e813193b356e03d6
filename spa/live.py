"""``--live``: what ``spa control`` and ``spa smooth --method fixed-lag`` serve to Foxglove while they run
(:class:`spa.io.live.LiveView`: a process of its own), fed from the loop's and the replay's own results.

- :class:`LoopFeed` observes the closed loop (``controllers.loop.run_loop``'s ``observer``): the samples
  each tick receives (sensors and valve commands, as the log holds them), the feedback the controllers
  apply (``/estimate/<feedback>/state`` as ``spa control`` logs it, with its backbone and frame), and
  the twin's truth at the visual rate (``/truth/state``, ``/visual/actuator``, ``/tf``);
  :class:`LoopBuild` makes their channels in the view's process.
- :class:`ReplayFeed` observes the fixed-lag replay (``estimation.online.fixed_lag.replay``'s
  ``observer``): the estimate with its covariance, its backbone and frame, and the log's channels up to
  the replay's time (by arrival); :class:`ReplayBuild` makes their channels in the view's process.

The observers only append to lists between flushes; every :data:`FLUSH_S` of run time they turn what they
have into compact numpy arrays and hand them to the view without waiting (a view that fell behind drops
them); the view's process makes the channels (the estimate's, the visuals), encodes and publishes them.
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
from spa.io.live import BACKLOG_S, Build, LiveView

FLUSH_S = 0.1  # [s of run time] between batches handed to the view: 10 updates per second of the run


class Feed(Protocol):
    def flush(self, wait_s: float = 0.0) -> None: ...


@contextlib.contextmanager
def serving(port: int | None, channels: list[tuple[str, str]], build: Build, feed: Callable[[LiveView], Feed]):
    """A live view on ``port`` (None: none) serving ``channels``, whose batches ``build`` makes: yields the
    ``feed(view)`` to observe the run with (None without a view); on leaving, the feed's last batch is handed
    over (waiting at most BACKLOG_S for room: the run is done) and the view closed (on an error or Ctrl-C:
    ended at once)."""
    if port is None:
        yield None
        return
    with LiveView(channels, build, port) as view:
        print(f"spa: live view at {view.url} (Foxglove: Open connection, Foxglove WebSocket)", file=sys.stderr,
              flush=True)
        observer = feed(view)
        yield observer
        observer.flush(wait_s=BACKLOG_S)


def estimate_topics(method: str) -> list[tuple[str, str]]:
    """The channels of one estimate in a live view: its state, backbone and tip frame."""
    from spa.pipeline import estimate_visual_topics

    return [(topic(method), "spa.ChamberEstimate"), *estimate_visual_topics(method)]


def _concat(estimates: list[Estimate]) -> Estimate:
    first = estimates[0]
    return Estimate(first.method, np.concatenate([e.t_s for e in estimates]), np.concatenate([e.x for e in estimates]),
                    np.concatenate([e.cov for e in estimates]),
                    {k: np.concatenate([e.extra[k] for e in estimates]) for k in first.extra})


def _estimate_channels(est: Estimate, params: Params, after_s: float | None) -> dict[str, Series]:
    """An estimate's channels for a batch: the state series, its backbone and tip frame at the visual rate,
    continuing a series whose last sample was at ``after_s`` (the run's previous batch's, served or dropped:
    the visual's slots are the log's)."""
    from spa.pipeline import estimate_visual_channels

    series = est.to_series(params)
    drawn = estimate_visual_channels(est.method, series, params.geometry, after_s)
    return {topic(est.method): series} | {c.topic: c.series for c in drawn}


class LoopFeed:
    """The closed loop's observer (module docstring), handing its batches to ``view``."""

    def __init__(self, view: LiveView):
        from models.twin.plant import DELIVERED
        from spa.pipeline import VISUAL_RATE_HZ

        self.view = view
        self.topics = set(DELIVERED)
        self.arrivals: list = []
        self.rows: list[tuple] = []
        self.truth: list = []
        self.truth_slot = -1
        self.next_flush_s = 0.0
        self.feedback_after_s: float | None = None  # the last feedback and truth times handed over
        self.truth_after_s: float | None = None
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
        if now + 1e-12 >= self.next_flush_s:
            self.next_flush_s = now + FLUSH_S
            self.flush()

    def flush(self, wait_s: float = 0.0) -> None:
        """Hand what was observed since the last flush to the view, as arrays (:class:`LoopBuild`'s input)."""
        arrivals, rows, truth = self.arrivals, self.rows, self.truth
        self.arrivals, self.rows, self.truth = [], [], []
        by_topic: dict[str, list] = {}
        for a in arrivals:
            by_topic.setdefault(a.topic, []).append(a)
        inputs = {name: (np.array([a.sample_time_s for a in mine]), np.array([a.arrival_time_s for a in mine]),
                         {k: np.array([a.fields[k] for a in mine]) for k in mine[0].fields})
                  for name, mine in by_topic.items() if name in self.topics}
        feedback = None
        if rows:
            t, x, _, applied, ms, live = (np.array(c, dtype=float) for c in zip(*rows, strict=True))
            feedback = (self.feedback_after_s, t, x.reshape(-1, 9), applied, ms, live)
            self.feedback_after_s = float(t[-1])
        state = None
        if truth:
            fields = {name: np.array([getattr(s, name) for s in truth]) for name in (
                "pressure_pa", "length_m", "length_rate_m_s", "arc_length_m", "phi_rad", "theta_rad",
                "gyro_bias_rad_s")}
            for name in ("tip_position_m", "marker_position_m"):
                fields |= {f"{name}.{a}": np.array([getattr(s, name)[i] for s in truth]) for i, a in enumerate("xyz")}
            state = (self.truth_after_s, np.array([s.t_s for s in truth]), fields)
            self.truth_after_s = float(state[1][-1])
        self.view.send((inputs, feedback, state), wait_s)


class LoopBuild:
    """The closed loop's channels from :class:`LoopFeed`'s batches, in the view's process: ``feedback`` is the
    loop's feedback name, its estimate logged as ``spa control`` does (controllers/experiment.py: no
    covariance online); the truth drawn with the twin's true geometry (``params`` nominal, drawn by ``seed``)."""

    def __init__(self, params: Params, feedback: str, seed: int):
        self.params, self.feedback, self.seed = params, feedback, seed
        self.truth_geometry: Geometry | None = None

    def start(self) -> None:
        import spa.pipeline  # noqa: F401 - imported before the run, not at its first batch
        from models.twin.bench import truth_params

        self.truth_geometry = truth_params(self.params, self.seed).geometry

    def __call__(self, raw) -> dict[str, Series]:
        from spa.pipeline import TRUTH_RGBA, arc_channel, tip_transform_channel

        inputs, feedback, truth = raw
        batch = {name: Series(*columns) for name, columns in inputs.items()}
        if feedback is not None:
            after_s, t, x, applied, ms, live = feedback
            est = Estimate(self.feedback, t, x, np.full((t.size, 9, 9), np.nan),
                           {"applied_s": applied, "tick_ms": ms, "imu_live": live})
            batch |= _estimate_channels(est, self.params, after_s)
        if truth is not None:
            after_s, t, fields = truth
            state = Series(t, t, fields)
            arc = arc_channel("/visual/actuator", "actuator", TRUTH_RGBA, state, self.truth_geometry, after_s)
            frame = tip_transform_channel(state, self.truth_geometry, after_s=after_s)
            batch |= {"/truth/state": state, arc.topic: arc.series, frame.topic: frame.series}
        return batch


def loop_view(port: int | None, params: Params, feedback: str, seed: int):
    """:func:`serving` the closed loop with ``feedback`` on the twin drawn by ``seed`` (:class:`LoopFeed`)."""
    return serving(port, LoopFeed.channels(feedback), LoopBuild(params, feedback, seed), LoopFeed)


class ReplayFeed:
    """The fixed-lag replay's observer (module docstring) over the log's ``channels`` (topic -> Series),
    handing its batches to ``view``."""

    def __init__(self, view: LiveView, channels: dict[str, Series]):
        self.view = view
        self.inputs = {name: s.select(np.argsort(s.arrival_time_s, kind="stable")) for name, s in channels.items()}
        self.sent = dict.fromkeys(channels, 0)
        self.estimates: list[Estimate] = []
        self.next_flush_s = -math.inf
        self.after_s: float | None = None  # the last estimate time handed over

    def __call__(self, est: Estimate) -> None:
        self.estimates.append(est)
        now = float(est.t_s[-1])
        if now >= self.next_flush_s:
            self.next_flush_s = now + FLUSH_S
            self.flush_until(now)

    def flush(self, wait_s: float = 0.0) -> None:
        """Hand the estimates so far and every input left to the view (the replay is done)."""
        self.flush_until(math.inf, wait_s)

    def flush_until(self, now_s: float, wait_s: float = 0.0) -> None:
        """Hand the estimates so far and the inputs that arrived by ``now_s`` to the view (:class:`ReplayBuild`'s
        input)."""
        batch = {}
        for name, series in self.inputs.items():
            end = int(np.searchsorted(series.arrival_time_s, now_s, side="right"))
            if end > self.sent[name]:
                batch[name] = series.select(slice(self.sent[name], end))
                self.sent[name] = end
        estimate = None
        if self.estimates:
            estimate = (self.after_s, _concat(self.estimates))
            self.estimates, self.after_s = [], float(estimate[1].t_s[-1])
        self.view.send((batch, estimate), wait_s)


class ReplayBuild:
    """The fixed-lag replay's channels from :class:`ReplayFeed`'s batches, in the view's process: the inputs,
    the sensors' drawing and the estimate's channels."""

    def __init__(self, params: Params):
        self.params = params

    def start(self) -> None:
        import spa.pipeline  # noqa: F401 - imported before the run, not at its first batch

    def __call__(self, raw) -> dict[str, Series]:
        from spa.pipeline import sensor_visual_channels

        inputs, estimate = raw
        drawn = {c.topic: c.series for c in sensor_visual_channels(inputs, self.params.geometry)}
        return inputs | drawn | (_estimate_channels(estimate[1], self.params, estimate[0]) if estimate else {})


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
    return serving(port, channels, ReplayBuild(params), lambda view: ReplayFeed(view, inputs))
