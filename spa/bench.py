"""Speed of the twin and the estimators against the targets of design 8 (``spa bench``).

- Twin: simulated seconds per wall second of ``validation-sine`` (``models.twin.bench.measure_realtime_factor``).
- Online: the fixed-lag estimator replayed over the first seconds of the offline log's data at
  :data:`ONLINE_RATE_HZ`, with windows of 0.5 s and 2 s: per-tick compute time (median, p99, max,
  from ``extra['tick_ms']``) after the first :data:`WARMUP_S` (numba compilation, graph start-up), and
  the resident memory before and after the 0.5 s run (the replay's own output arrays included;
  the online runs come before the offline one, so the memory is theirs).
- Offline: a simulated ``validation-sine`` log is written to a temporary MCAP (not timed); then
  ``read_log`` -> ``Measurements`` -> batch smoothing with covariances -> ``write_log`` of the input
  channels plus ``/estimate/batch/state`` is timed, and the real-time factor is log duration / wall time.
  A 1 s log is first written, read and smoothed, so that the numba kernels of the log I/O and the
  smoother are compiled (or loaded from their cache) outside the timing, as a long-running user would
  have them. The chain solver runs its chunks on every core (estimation/smoother.py).
  (``spa smooth`` writes the 50 Hz Foxglove visual of the estimate as well; this figure leaves it out.)
- Closed loop: ``spa control`` 's loop (controllers/loop.py) for the online duration on :data:`LOOP_SCENARIO`
  with fixed-lag feedback: the estimator ticks' measured compute time, its deadline misses and the loop's
  real-time factor (:func:`closed_loop`).

Timings are measurements of this machine, never asserted.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import resource
import tempfile
import time
from pathlib import Path

import numpy as np
import tomli_w

from estimation.factors.graph import Measurements
from estimation.online import fixed_lag
from estimation.solvers.smoother import SmootherOptions, smooth
from models import params as model_params
from models.errors import SpaError
from models.series import Series
from models.twin import bench
from spa import io as logs
from spa.pipeline import estimate_channel, known_schema

SCENARIO = "validation-sine"
LOOP_SCENARIO = "circle-T100"  # the closed-loop benchmark: a slow circle, every sensor and the estimator busy
ONLINE_RATE_HZ = 200.0
WINDOWS_S = (0.5, 2.0)
WARMUP_S = 1.0
#: Durations [s] of the twin run, the offline log and the online replays.
FULL = {"twin_s": 60.0, "offline_s": 600.0, "online_s": 60.0}
QUICK = {"twin_s": 10.0, "offline_s": 60.0, "online_s": 20.0}


class BenchmarkError(SpaError, ValueError):
    """Benchmark settings that cannot be run: one line for the user."""


def rss_bytes() -> int:
    """The process's resident memory now (Linux ``/proc``); elsewhere its peak (``getrusage``)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak if platform.system() == "Darwin" else peak * 1024


def _until(channels: dict[str, Series], t_end_s: float) -> dict[str, Series]:
    """The samples that arrived before ``t_end_s``."""
    return {name: s.select(s.arrival_time_s < t_end_s) for name, s in channels.items()}


def offline(path: Path, out_path: Path) -> dict:
    """Time read -> smooth (batch, covariances) -> write of the log at ``path``; output to ``out_path``.
    ``duration_s`` is the span of the log's pressure record."""
    start = time.perf_counter()
    log = logs.read_log(path)
    params = log.params()
    meas = Measurements.from_channels(log.channels, params)
    read_done = time.perf_counter()
    est, reports = smooth(meas, params, SmootherOptions(covariance=True))
    smooth_done = time.perf_counter()
    channels = [logs.Channel(name, log.schemas[name], s) for name, s in log.channels.items()]
    channels.append(estimate_channel(est, params))
    logs.write_log(out_path, channels, log.metadata, log.attachments)
    end = time.perf_counter()
    t_first, t_last = meas.time_span()
    return {"duration_s": t_last - t_first, "wall_s": end - start, "read_s": read_done - start,
            "smooth_s": smooth_done - read_done, "write_s": end - smooth_done,
            "input_bytes": path.stat().st_size, "output_bytes": out_path.stat().st_size,
            "states": len(est), "chunks": len(reports), "iterations": [r.iterations for r in reports]}


def online(channels: dict[str, Series], params: model_params.Params, lag_s: float) -> dict:
    """Per-tick compute time [ms] of the fixed-lag replay of ``channels`` with window ``lag_s``."""
    est = fixed_lag.replay(channels, params, lag_s=lag_s)
    tick = est.extra["tick_ms"][est.t_s >= est.t_s[0] + WARMUP_S]
    return {"median": float(np.median(tick)), "p99": float(np.percentile(tick, 99)), "max": float(tick.max()),
            "n": int(tick.size)}


def closed_loop(duration_s: float, seed: int) -> dict:
    """The loop of Fig. 1 at 1 kHz with the fixed-lag estimator as feedback (controllers/loop.py) on
    ``LOOP_SCENARIO``: the estimator ticks' measured compute time (median, p99, max [ms]), the deadline
    misses (a tick finished after its 5 ms period) and the whole loop's real-time factor (twin included)."""
    import warnings

    from controllers import loop

    wall = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the circle's reachability clip
        r = loop.run_loop(LOOP_SCENARIO, model_params.default(), seed, "fixed-lag", duration_s=duration_s)
    wall = time.perf_counter() - wall
    t = r.tick_ms
    return {"tick_ms": {"median": float(np.median(t)), "p99": float(np.percentile(t, 99)), "max": float(np.max(t))},
            "ticks": int(t.size), "deadline_misses": r.deadline_misses, "duration_s": float(r.t_s[-1]),
            "realtime_factor": float(r.t_s[-1]) / wall}


def run(twin_s: float, offline_s: float, online_s: float, seed: int = 0, progress=None) -> dict:
    """Every benchmark (the online replays use the first ``online_s`` of the offline log, so
    ``online_s <= offline_s``); ``progress(stage)`` is called as each stage starts. JSON-ready (README)."""
    if not (0.0 < twin_s < np.inf and WARMUP_S < online_s <= offline_s < np.inf):
        raise BenchmarkError(f"the durations need twin > 0 and {WARMUP_S:g} s (warm-up) < online <= offline, got "
                             f"twin {twin_s:g} s, online {online_s:g} s, offline {offline_s:g} s")
    step = progress or (lambda stage: None)
    nominal = model_params.default()
    step("twin")
    twin_rtf = bench.measure_realtime_factor(twin_s, seed)

    step("simulating the test log")
    sim = bench.simulate(SCENARIO, nominal, seed, duration_s=offline_s)

    # Online first, so that the memory figures are not those the batch smoother leaves behind.
    params = nominal.replace(estimator=dataclasses.replace(nominal.estimator, rate_hz=ONLINE_RATE_HZ))
    replay_channels = _until(sim.channels, online_s)
    step(f"online, {WINDOWS_S[0]:g} s window")
    rss_before = rss_bytes()
    ticks = online(replay_channels, params, WINDOWS_S[0])
    rss_after = rss_bytes()
    step(f"online, {WINDOWS_S[1]:g} s window")
    ticks_2s = online(replay_channels, params, WINDOWS_S[1])
    step(f"closed loop, {online_s:g} s")
    closed = closed_loop(online_s, seed)

    with tempfile.TemporaryDirectory(prefix="spa-bench-") as tmp:
        path, out_path = Path(tmp) / "run.mcap", Path(tmp) / "run.est.mcap"
        logs.write_log(path, [logs.Channel(name, known_schema(name), s) for name, s in sim.channels.items()],
                       logs.provenance("spa bench", scenario=SCENARIO, seed=seed, duration_s=offline_s),
                       {"params.toml": tomli_w.dumps(nominal.to_dict()).encode()})
        step("offline warm-up")
        warm = Path(tmp) / "warm.mcap"
        logs.write_log(warm, [logs.Channel(name, known_schema(name), s)
                              for name, s in _until(sim.channels, 1.0).items()])
        smooth(Measurements.from_channels(logs.read_log(warm).channels, nominal), nominal)
        step("offline")
        off = offline(path, out_path)
    return {
        "online_tick_ms": ticks,
        "online_tick_ms_2s": ticks_2s,
        "closed_loop": closed,
        "offline_realtime_factor": off["duration_s"] / off["wall_s"],
        "twin_realtime_factor": twin_rtf,
        "online_rss_mb": {"before": rss_before / 1e6, "after": rss_after / 1e6},
        "offline": off,
        "settings": {"scenario": SCENARIO, "seed": seed, "twin_s": twin_s, "offline_s": offline_s,
                     "online_s": online_s, "online_rate_hz": ONLINE_RATE_HZ, "windows_s": list(WINDOWS_S),
                     "warmup_s": WARMUP_S},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
    }


def format_result(result: dict) -> str:
    """The human-readable table of :func:`run`, each figure beside its design-8 target."""
    s, off = result["settings"], result["offline"]
    period_ms = 1e3 / s["online_rate_hz"]

    def ticks(t: dict) -> str:
        return f"{t['median']:.3f} / {t['p99']:.3f} / {t['max']:.3f} ms"

    rows = [
        ("twin", f"{s['scenario']}, {s['twin_s']:g} s", f"{result['twin_realtime_factor']:.1f}x real time", ">= 20x"),
        ("offline batch", f"{off['duration_s']:g} s log, read + smooth + write",
         f"{result['offline_realtime_factor']:.1f}x real time", ">= 50x"),
        ("", "", f"read {off['read_s']:.2f} s, smooth {off['smooth_s']:.2f} s, write {off['write_s']:.2f} s", ""),
        ("online fixed-lag", f"{s['online_rate_hz']:g} Hz, 0.5 s window, tick median / p99 / max",
         ticks(result["online_tick_ms"]), f"p99 <= 1 ms ({period_ms:g} ms period)"),
        ("online fixed-lag", f"{s['online_rate_hz']:g} Hz, 2 s window, tick median / p99 / max",
         ticks(result["online_tick_ms_2s"]), ""),
        ("closed loop", f"{LOOP_SCENARIO}, 1 kHz control, fixed-lag feedback, tick median / p99 / max",
         ticks(result["closed_loop"]["tick_ms"]), f"0 of {result['closed_loop']['ticks']} ticks late"),
        ("", "", f"{result['closed_loop']['deadline_misses']} deadline misses, "
                 f"{result['closed_loop']['realtime_factor']:.1f}x real time (twin included)", ""),
        ("memory", "RSS before / after the 0.5 s window run",
         f"{result['online_rss_mb']['before']:.0f} / {result['online_rss_mb']['after']:.0f} MB", ""),
    ]
    header = ("benchmark", "what", "measured", "target (design 8)")
    widths = [max(len(r[i]) for r in (header, *rows)) for i in range(4)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in (header, *rows)]
    m = result["machine"]
    lines += ["", f"online ticks over {s['online_s']:g} s of data after a {s['warmup_s']:g} s warm-up; "
                  f"{m['cpus']} CPUs, {m['platform']}, Python {m['python']}"]
    return "\n".join(lines)
