"""The paper's Sec. 5 experiments on a closed-loop run: the channels ``spa control`` adds to a log, the
``"control"`` section ``spa evaluate`` computes from them, and the paper's Tables 2 and 3 as data to print
beside it.

Channels (besides everything ``spa simulate`` writes, the valve commands included):

- ``/control/reference`` (``spa.ControlReference``, one message per control tick): the scenario's set
  points after the reachability clip (``kind`` "pressure" [Pa] or "length" [m]) and their rates, where they
  were clipped, the inner loop's pressure set points (the length PIDs' outputs, or the scenario's pressures),
  and the camera marker position the set points put the actuator at (:func:`controllers.loop.desired_marker_m`);
- ``/estimate/<feedback>/state``: the feedback the controllers used, one row per result (state time),
  status ``applied_s`` (the control tick that first used it), ``tick_ms`` (its compute time), ``imu_live``.

The control section (:func:`control_section`): per step of the set points (a jump of more than
:data:`STEP_MIN_HEIGHT`) and chamber, the step metrics of controllers/metrics.py on the pressures or the
chamber lengths of the twin's ``/truth/state`` (on a bench log without truth: the measured pressures
``/bench/pressure``, as the paper's Table 2, or the feedback's lengths). On the twin the truth is used
because the metrics are meant for the actuator, not the sensor: the 5 % band of a 35 kPa step is 1.75 kPa,
2.5 sigma of the pressure sensor's noise, so on the measured pressures the settling time would be the last
noise spike's; and where the set points move (a rate != 0:
the circles), the distance of each camera marker sample to the desired marker path (a polyline).
"""

from __future__ import annotations

import numpy as np

from controllers import metrics
from controllers.loop import LoopRun, desired_marker_m
from estimation.estimate import Estimate
from models.params import Params
from models.series import Series

REFERENCE_TOPIC = "/control/reference"
STEP_MIN_HEIGHT = {"pressure": 1.0e3, "length": 1.0e-4}  # [Pa], [m]: smaller jumps are not steps

# Table 2 of the paper (pressure control, SMC vs "PID" = PI): per step time [s], (overshoot [Pa], rising time
# [ms], settling time 5 % [ms], control deviation [Pa]).
PAPER_TABLE_2: dict[str, dict[int, tuple[float, float, float, float]]] = {
    "smc": {5: (5218, 92, 275, 117), 10: (263, 191, 4778, 1939), 15: (3315, 182, 275, 427),
            20: (368, 250, 349, 1884), 25: (2714, 90, 164, 117), 30: (2832, 136, 497, 398),
            35: (5449, 114, 316, 123)},
    "pi": {5: (8943, 78, 698, 124), 10: (7838, 92, 672, 241), 15: (10511, 78, 723, 476),
           20: (11920, 80, 545, 219), 25: (8185, 77, 713, 131), 30: (7187, 102, 598, 475),
           35: (10078, 68, 546, 129)},
}
# Table 3 (chamber length PIDs): per (step time [s], chamber), (overshoot [mm], rising time [ms], settling
# time 5 % [ms], control deviation [mm]); the paper's falling-step overshoots are printed negative.
PAPER_TABLE_3: dict[tuple[int, int], tuple[float, float, float, float]] = {
    (20, 1): (3.88, 136, 1870, 0.02), (20, 2): (2.22, 132, 2613, 0.01), (20, 3): (3.71, 124, 1431, 0.04),
    (40, 1): (-0.81, 193, 761, 0.03), (40, 2): (-0.43, 173, 940, 0.02), (40, 3): (-0.63, 149, 1854, 0.03),
    (60, 1): (5.99, 131, 2605, 0.04), (60, 2): (3.28, 160, 1442, 0.02), (60, 3): (5.71, 142, 1444, 0.01),
    (80, 1): (-0.84, 164, 930, 0.02), (80, 2): (-0.51, 218, 1098, 0.03), (80, 3): (-0.71, 170, 2436, 0.05),
}
PAPER_CIRCLE_MAX_DEVIATION_MM = (4.0, 14.0)  # Sec. 5.2, Fig. 10-12: "between 4 and 14 mm" over T = 200, 100, 5 s


def control_channels(run: LoopRun, params: Params) -> dict[str, Series]:
    """The channels ``spa control`` adds to the plant's (module docstring), keyed by topic."""
    sp = run.set_points
    marker = desired_marker_m(sp, params)
    fields = {"kind": np.full(sp.t_s.size, sp.kind), "reference": sp.value, "reference_rate": sp.rate,
              "clipped": sp.clipped.astype(float), "pressure_ref_pa": run.pressure_ref_pa}
    fields |= {f"marker_position_m.{a}": marker[:, i] for i, a in enumerate("xyz")}
    fb = run.feedback
    x = fb["x"].reshape(-1, 9)
    estimate = Estimate(run.feedback_name, fb["t_s"], x, np.full((x.shape[0], 9, 9), np.nan),
                        {"applied_s": fb["applied_s"], "tick_ms": fb["tick_ms"], "imu_live": fb["imu_live"]})
    return {REFERENCE_TOPIC: Series(sp.t_s, sp.t_s, fields),
            f"/estimate/{run.feedback_name}/state": estimate.to_series(params)}


def _at(series: Series, field: str, t_s: np.ndarray) -> np.ndarray:
    """A (N, 3) field of ``series`` linearly interpolated at the times ``t_s``."""
    v = np.asarray(series.fields[field], dtype=float)
    return np.stack([np.interp(t_s, series.sample_time_s, v[:, i]) for i in range(3)], axis=1)


def control_section(channels: dict[str, Series], feedback: str) -> dict:
    """The ``"control"`` object of ``spa evaluate --json`` (module docstring) from a closed-loop log's channels."""
    ref = channels[REFERENCE_TOPIC]
    kind = str(ref.fields["kind"][0]) if len(ref) else "pressure"
    t = ref.sample_time_s
    value = np.asarray(ref.fields["reference"], dtype=float)
    truth = channels.get("/truth/state")
    if kind == "pressure":
        response = (_at(channels["/bench/pressure"], "chamber_pa", t) if truth is None
                    else _at(truth, "pressure_pa", t))
        letter, unit = "p", "Pa"
    else:
        state = channels[f"/estimate/{feedback}/state"] if truth is None else truth
        response, letter, unit = _at(state, "length_m", t), "l", "m"
    steps = metrics.steps_of_run(t, value, response, [f"{letter}{i}" for i in (1, 2, 3)], unit,
                                 STEP_MIN_HEIGHT[kind])
    path = None
    moving = np.flatnonzero(np.any(np.asarray(ref.fields["reference_rate"], dtype=float) != 0.0, axis=1))
    cam = channels.get("/camera/marker")
    if moving.size and cam is not None and len(cam):
        start = t[moving[0]]
        desired = np.stack([ref.fields[f"marker_position_m.{a}"] for a in "xyz"], axis=1)[moving[0]:]
        seen = cam.sample_time_s >= start
        actual = np.stack([cam.fields[f"position_m.{a}"] for a in "xyz"], axis=1)[seen]
        path = metrics.path_deviation(actual, desired)
    return metrics.control_report(feedback, steps, path)


def format_control(section: dict, pressure_controller: str | None = None) -> str:
    """The control section as markdown: path deviation, and the steps beside the paper's Table 2 (pressure
    steps, ``pressure_controller`` "smc" or "pi") or Table 3 (length steps)."""
    lines = [f"Control ({section['feedback']} feedback)"]
    path = section["path_deviation_mm"]
    if path is not None:
        lines.append(f"marker deviation from the desired path: mean {path['mean']:.2f} mm, max {path['max']:.2f} mm "
                     f"({path['n']} camera samples; the paper's circles: max "
                     f"{PAPER_CIRCLE_MAX_DEVIATION_MM[0]:g}-{PAPER_CIRCLE_MAX_DEVIATION_MM[1]:g} mm)")
    steps = section["steps"]
    if not steps:
        return "\n".join(lines)
    pressure = steps[0]["unit"] == "Pa"
    scale, unit = (1.0, "Pa") if pressure else (1e3, "mm")
    paper_name = "Table 2" if pressure else "Table 3"
    lines += ["", f"| t [s] | chamber | overshoot [{unit}] | rise [ms] | settling 5 % [ms] | deviation [{unit}] "
                  f"| paper ({paper_name}): overshoot, rise, settling, deviation |",
              "|---|---|---|---|---|---|---|"]

    def num(v, digits):
        return "-" if v is None else f"{v:.{digits}f}"

    for s in steps:
        chamber = int(s["channel"][1:])
        if pressure:
            paper = PAPER_TABLE_2.get(pressure_controller or "", {}).get(round(s["t_s"]))
        else:
            paper = PAPER_TABLE_3.get((round(s["t_s"]), chamber))
        digits = 0 if pressure else 3
        overshoot = s["overshoot"] * abs(s.get("height", float("nan"))) * scale
        deviation = None if s["control_deviation"] is None else s["control_deviation"] * scale
        paper_text = "-" if paper is None else ", ".join(f"{v:g}" for v in paper)
        lines.append(f"| {s['t_s']:g} | {chamber} | {num(overshoot, digits)} | {num(s['rise_time_ms'], 0)} | "
                     f"{num(s['settling_time_ms'], 0)} | {num(deviation, digits if pressure else 4)} | {paper_text} |")
    return "\n".join(lines)
