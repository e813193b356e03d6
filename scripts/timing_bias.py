"""Timing bias of every estimate against the twin's truth (issue 14, item 6): the truth error of each method
when the estimate is delayed by a shift d, ``e(d) = est(t - d) - truth(t)``, for d over -5..+5 ms, and the
shift that minimises it (a parabola through the best three shifts). d > 0: the estimate LEADS the truth (it
shows at t what the truth does at t + d). Rows: the marker position (Eq. 45-46, the method's own parameters),
the chamber lengths, pressures and length rates; and, as a check of the twin's clocks, the sensors themselves
(camera marker, pressure sensor) against the truth they sample.

Finding (2026-12-16, validation-sine 60 s, seed 1): the batch marker leads by 1.9 ms (0.273 mm at d = 0,
0.266 mm at d = +1.9 ms) and its lengths by 2.6 ms; the sensors are on time (camera -0.04 ms, pressure -0.08 ms
against the truth they sample), so are the twin's clocks, the association and the estimator's own timing: with
``model_equals_truth`` every estimate is on time (batch marker -0.01 ms, lengths +0.09 ms; EKF 0.00 / -0.24 ms),
which rules out the valve's zero-order hold against the grid, the pressure latency, the Hermite interpolation
of the factors and the grid's time convention (each would shift that run too). Switching the twin's extras off
one at a time, only the viscoelastic hysteresis (``hysteresis_fraction``, a Maxwell element with tau = 0.3 s)
removes the lead (batch marker -0.57 ms, lengths -0.38 ms). It is physics the estimator's Eq. 21 does not
have: the element dissipates under motion, so the truth's lengths lag the pressure force by about
``h tau / (1 + (omega tau)^2)`` = 12 ms / (1 + (omega tau)^2), 2-6 ms at the sine's omega tau = 1-2, and
the batch estimate, which follows its model between the 40 Hz IMU samples, leads the truth by a part of it.
The causal EKF's own filter lag hides it (+0.34 ms). Not a bug: nothing to fix in the timing; a hysteresis
state in the estimator's model would remove it.

Usage (a 60 s validation-sine log, seed 1, and its estimates by every method):

    python -m spa simulate validation-sine -o v60.mcap --duration 60 --seed 1
    python -m spa smooth v60.mcap --method all -o v60.est.mcap
    python scripts/timing_bias.py v60.mcap v60.est.mcap [--step-ms 0.5] [--max-ms 5] [--methods batch,ekf]

``--twin-variants`` finds which of the twin's extras over the estimator's model (params [twin], design 4.1)
makes the shift: it simulates validation-sine (``--duration``, ``--seed``) with all of them, with each one
switched off in turn, with none (``model_equals_truth``) and with only the hysteresis, smooths each with the
batch smoother and the EKF in-process, and prints the marker and length rows of each:

    python scripts/timing_bias.py --twin-variants [--duration 60] [--seed 1] [--variants "only hysteresis_fraction"]
"""

from __future__ import annotations

import argparse
import re
import sys

import numpy as np

from estimation.estimate import Estimate
from estimation.evaluation import metrics as ev
from spa import io as logs


def _errors(t_s, values, t_truth_s, truth_values, shifts_s, metric) -> np.ndarray:
    """``metric(est(t) - truth(t + d))`` for each shift d, on the samples where every shift has a truth."""
    shifted = [ev.interpolate(t_s + d, t_truth_s, truth_values, 0.02) for d in shifts_s]
    common = np.logical_and.reduce([mask for mask, _ in shifted])
    return np.array([metric(values[common] - at[common[mask]]) for mask, at in shifted])


def _best(shifts_s, e) -> float:
    """The minimising shift [s], refined by a parabola through the best sample and its neighbours."""
    i = int(np.argmin(e))
    if 0 < i < e.size - 1:
        a, b, c = e[i - 1], e[i], e[i + 1]
        h = shifts_s[1] - shifts_s[0]
        den = a - 2.0 * b + c
        if den > 0:
            return float(shifts_s[i] + 0.5 * h * (a - c) / den)
    return float(shifts_s[i])


def _mean_norm_mm(e):
    return float(np.mean(np.linalg.norm(e, axis=1)) * 1e3)


def _rms(scale):
    return lambda e: float(np.sqrt(np.mean(e * e)) * scale)


class ShiftTable:
    """Rows ``(source, quantity, unit, e(0), min e(d), best d [ms])`` of estimates and sensors against a truth."""

    def __init__(self, truth, shifts_s):
        self.truth, self.shifts_s, self.rows = truth, shifts_s, []

    def add(self, name, what, unit, t, values, truth_values, metric):
        e = _errors(t, values, self.truth.sample_time_s, truth_values, self.shifts_s, metric)
        i0 = int(np.argmin(np.abs(self.shifts_s)))
        self.rows.append((name, what, unit, e[i0], float(e.min()), _best(self.shifts_s, e) * 1e3))

    def add_sensors(self, camera, pressure):
        t_cam, p_cam = ev.camera_samples(camera)
        self.add("camera", "marker (mean |e|)", "mm", t_cam, p_cam, self.truth.vector("marker_position_m"),
                 _mean_norm_mm)
        self.add("pressure sensor", "pressure (rms)", "kPa", pressure.sample_time_s, pressure.fields["chamber_pa"],
                 self.truth.fields["pressure_pa"], _rms(1e-3))

    def add_estimate(self, est: Estimate, params, quantities=("marker", "lengths", "pressures", "length rates")):
        tf = self.truth.fields
        ok = ev.usable_rows(est)
        t = est.t_s[ok]
        if "marker" in quantities:
            self.add(est.method, "marker (mean |e|)", "mm", *ev.marker_track(est, params),
                     self.truth.vector("marker_position_m"), _mean_norm_mm)
        parts = {"lengths": (slice(3, 6), "length_m", 1e3, "mm"),
                 "pressures": (slice(0, 3), "pressure_pa", 1e-3, "kPa"),
                 "length rates": (slice(6, 9), "length_rate_m_s", 1e3, "mm/s")}
        for what, (part, field, scale, unit) in parts.items():
            if what in quantities and np.all(np.isfinite(est.x[ok, part])):
                self.add(est.method, f"{what} (rms)", unit, t, est.x[ok, part], tf[field], _rms(scale))

    def print(self, label: str = "") -> None:
        for name, what, unit, e0, emin, best in self.rows:
            print(f"{label}{name:15s} {what:20s} {unit:5s} {e0:9.4f} {emin:9.4f} {best:9.2f}")


def _twin_variants(args, shifts_s) -> None:
    import dataclasses

    from estimation.baselines.ekf import ekf
    from estimation.factors.graph import Measurements
    from estimation.solvers.smoother import smooth
    from models import params as model_params
    from models.twin import bench

    nominal = model_params.default()
    off = {"spool_dynamics": False, "tube_delay": False, "coupling_n_m": 0.0, "hysteresis_fraction": 0.0,
           "end_effector_mass_kg": 0.0, "heat_exchange_time_s": 0.0, "stiffness_spread": 0.0,
           "geometry_spread_m": 0.0, "imu_mounting_spread_deg": 0.0}
    variants: dict[str, dict] = {"all extras": {}} | {f"no {k}": {k: v} for k, v in off.items()}
    variants["model_equals_truth"] = off
    variants["only hysteresis_fraction"] = {k: v for k, v in off.items() if k != "hysteresis_fraction"}
    chosen = args.variants.split(",") if args.variants else list(variants)
    for label in chosen:
        if label not in variants:
            raise SystemExit(f"timing_bias: no variant {label!r} (choose from: {', '.join(variants)})")
    for label in chosen:
        change = variants[label]
        p = nominal.replace(twin=dataclasses.replace(nominal.twin, **change))
        channels = bench.simulate("validation-sine", p, seed=args.seed, duration_s=args.duration).channels
        meas = Measurements.from_channels(channels, p)
        table = ShiftTable(channels["/truth/state"], shifts_s)
        for est in (smooth(meas, p)[0], ekf(meas, p)):
            table.add_estimate(est, p, ("marker", "lengths"))
        table.print(f"{label:28s} ")
        sys.stdout.flush()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("log", nargs="?")
    ap.add_argument("estimates", nargs="*")
    ap.add_argument("--step-ms", type=float, default=0.5)
    ap.add_argument("--max-ms", type=float, default=5.0)
    ap.add_argument("--methods", help="only these estimates (comma-separated)")
    ap.add_argument("--twin-variants", action="store_true")
    ap.add_argument("--variants", help="with --twin-variants: only these (comma-separated labels)")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    shifts_s = np.arange(-args.max_ms, args.max_ms + 1e-9, args.step_ms) * 1e-3
    print(f"shift d: estimate(t - d) against truth(t), d in [{-args.max_ms:g}, {args.max_ms:g}] ms, "
          f"step {args.step_ms:g} ms; d > 0: the estimate leads the truth")
    print(f"{'source':15s} {'quantity':20s} {'unit':5s} {'e(0)':>9s} {'min e(d)':>9s} {'best d ms':>9s}")
    if args.twin_variants:
        _twin_variants(args, shifts_s)
        return
    if args.log is None:
        ap.error("give a log (and its estimate files), or --twin-variants")
    files = [logs.read_log(p) for p in [args.log, *args.estimates]]
    log = files[0]
    table = ShiftTable(log.channels["/truth/state"], shifts_s)
    table.add_sensors(log.channels["/camera/marker"], log.channels["/bench/pressure"])
    params = log.params()
    for f in files:
        for topic, series in f.channels.items():
            match = re.fullmatch(r"/estimate/(.+)/state", topic)
            if match is None or (args.methods and match.group(1) not in args.methods.split(",")):
                continue
            name = f"estimate_params.{match.group(1)}.toml"
            table.add_estimate(Estimate.from_series(match.group(1), series),
                               f.params(name) if name in f.attachments else params)
    table.print()


if __name__ == "__main__":
    main()
