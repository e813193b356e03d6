"""Recovery of the twin's truth by ``spa identify`` over held-out seeds (issue 11), and what it buys.

Per seed (each seed draws its own truth within the spread of design 4.1):

1. ``spa simulate identification --seed S`` (the twin writes its truth as the ``truth_params.toml``
   attachment; the identification never reads it);
2. ``spa identify`` from the nominal parameters, and again from a start 20 % off in stiffness and
   5 mm off in l0 (``--far``);
3. the errors against the truth: stiffness [% of the truth], geometry [mm], camera and mounting [deg],
   and the mounting against the effective one (:func:`effective_mounting_rpy_deg`: the physical mounting
   composed with the fused orientation's static tilt offset, the target a mounting from holds can reach);
4. what it buys: ``spa simulate validation-sine --seed S`` (the same actuator, other noise), smoothed
   with the identified and with the truth parameters, and with the truth plus the accelerometer bias the
   twin drew (``spa smooth --params``): batch, fixed-lag and static mean marker errors.

    python scripts/identify_recovery.py --seeds 101 102 103 104 105 --out build/identify_recovery
    python scripts/identify_recovery.py --seeds 101 --validation-s 30 --no-far   # a quick look
    python scripts/identify_recovery.py --validation-s 0 --no-far --twin-params off.toml   # one effect off

Measured (seeds 101-105, ``--validation-s 30``, 312 s identification runs with 6 s holds, session 6: the
tilt from the raw accelerometer), worst |error| from the nominal start and from the far start alike:
stiffness 0.38 % (knots eps >= 0.01; 2.3 % at 0.005), l0 0.027 mm, d_i 0.011 mm, d_mk 0.020 mm, camera
0.009 deg, mounting 0.010 deg against the physical one, the estimators' (turned by the identified bias)
0.016 deg against the effective one, bias 0.10 mg; identified over truth parameters on validation-sine:
static 0.99-1.00, fixed-lag 0.89-0.96, batch 0.59-0.92 (over the truth with the twin's bias known, seeds
101-103: static 0.99-1.00, fixed-lag 1.00, batch 0.84-0.92).

Writes ``<out>/seed<S>.json`` as each seed finishes and ``<out>/summary.json`` (worst |error| per
group over the seeds) at the end, and prints it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from estimation.factors.graph import Measurements  # noqa: E402
from estimation.identify import holds as hold_finder  # noqa: E402
from models import orientation, pcc  # noqa: E402
from models import params as model_params  # noqa: E402
from spa import identification, pipeline  # noqa: E402
from spa.io import read_log  # noqa: E402
from spa.report.identification import comparison  # noqa: E402

METHODS = ("static", "fixed-lag", "batch")


def far_start(nominal: model_params.Params) -> model_params.Params:
    """The nominal with every stiffness curve 20 % stiffer and l0 5 mm longer."""
    table = tuple(tuple(1.2 * v for v in row) for row in nominal.chamber.stiffness_pa)
    return nominal.replace(chamber=dataclasses.replace(nominal.chamber, stiffness_pa=table),
                           geometry=dataclasses.replace(nominal.geometry, l0_m=nominal.geometry.l0_m + 0.005))


def errors(result, truth) -> dict:
    return comparison(result.params, result.identified, truth)


def worst(cmp: dict) -> dict:
    """The largest |error| per group (stiffness over the knots with eps >= 0.01, each geometry key)."""
    out = {}
    for key, value in cmp.items():
        arr = np.abs(np.asarray(value, dtype=float))
        if key.startswith("stiffness"):
            out[key + " (eps >= 0.01)"] = float(arr[:, 1:].max())
            out[key + " (eps = 0.005)"] = float(arr[:, 0].max())
        else:
            out[key] = float(arr.max())
    return out


def effective_mounting_rpy_deg(log_path: Path, truth: model_params.Params) -> np.ndarray:
    """The mounting the holds' measured up directions see (analysis only: it reads the truth state): the
    rotation ``R`` that best maps the true up in (CF)1, ``base_R_1(kappa_true)^T e_z`` averaged over each
    hold, onto the measured one (Wahba, ``scipy`` ``align_vectors``), as RPY [deg]. It is the physical
    mounting composed with the AHRS's static tilt offset (the accelerometer bias, ~0.17 deg at 3 mg) and
    whatever tilt error the fusion still has in the holds; the target a mounting from holds can reach."""
    from scipy.spatial.transform import Rotation

    log = read_log(log_path)
    found = hold_finder.find_holds(Measurements.from_channels(log.channels, truth))
    state = log.channels["/truth/state"]
    t, lengths = state.sample_time_s, state.fields["length_m"]
    up_tip, up_meas = [], []
    for h in found:
        inside = (t >= h.t_from_s) & (t <= h.t_to_s)
        q = pcc.q_from_lengths(lengths[inside], truth.geometry)
        up_tip.append(orientation.tilt_with_jacobian(q[:, 1:], np.eye(3))[0].mean(axis=0))
        up_meas.append(h.up_imu)
    rot = Rotation.align_vectors(np.array(up_meas), np.array(up_tip))[0]
    return np.degrees(np.asarray(orientation.rpy_from_matrix(rot.as_matrix())))


def twin_accel_bias_m_s2(seed: int, nominal: model_params.Params) -> np.ndarray:
    """The accelerometer bias (3,) [m/s^2] the twin drew for ``seed`` (its first draw of the accelerometer
    stream, models/twin/sensors.py ``draw_accel``; analysis only)."""
    from models.twin import bench, sensors

    return sensors.draw_accel(1, nominal.sensors.imu, bench._rng(seed, bench.STREAM_ACCEL),
                              not nominal.twin.model_equals_truth)[0]


def mounting_errors(result, truth: model_params.Params, effective_rpy_deg: np.ndarray, bias_m_s2) -> dict:
    """The mounting the estimators use (the identified mounting turned by the identified accelerometer bias,
    ``orientation.fused_imu_R_tip``) against the effective one [deg], the effective minus the physical
    mounting [deg] and the identified minus the twin's accelerometer bias [mg]."""
    used = orientation.fused_imu_R_tip(result.params.geometry, result.params.sensors.imu)
    got = np.degrees(np.asarray(orientation.rpy_from_matrix(used)))
    phys = np.asarray(truth.geometry.imu_mounting_rpy_deg)
    bias = np.asarray(result.params.sensors.imu.accel_bias_m_s2) - bias_m_s2
    return {"imu_mounting_effective [deg]": np.round(got - effective_rpy_deg, 6).tolist(),
            "effective_minus_physical [deg]": np.round(effective_rpy_deg - phys, 6).tolist(),
            "accel_bias [mg]": np.round(bias / model_params.STANDARD_GRAVITY_M_S2 * 1e3, 4).tolist()}


def marker_means(log: Path, est: Path) -> dict:
    res = pipeline.evaluate(log, [est]).to_dict()
    return {m: res["methods"][m]["marker_error_mm"]["mean"] for m in METHODS if m in res["methods"]}


def run_seed(seed: int, out: Path, validation_s: float, far: bool, twin_params: Path | None = None) -> dict:
    nominal = model_params.load(twin_params)
    ident_log = out / f"ident{seed}.mcap"
    pipeline.simulate("identification", ident_log, twin_params, seed=seed)
    truth = model_params.from_dict(tomllib.loads(read_log(ident_log).attachments["truth_params.toml"].decode()))
    truth_toml = out / f"truth{seed}.toml"
    truth_toml.write_text(identification.params_toml(truth, [], ["the twin's truth of seed " + str(seed)]))
    bias = twin_accel_bias_m_s2(seed, nominal)
    truth_bias_toml(truth, bias, out, seed)
    record: dict = {"seed": seed}
    result = identification.identify([ident_log], out / f"identified{seed}.toml", report_dir=out / f"report{seed}")
    effective = effective_mounting_rpy_deg(ident_log, truth)
    record["nominal_start"] = errors(result, truth) | mounting_errors(result, truth, effective, bias)
    record["nuisance"] = result.nuisance
    if far:
        start = out / f"far_start{seed}.toml"
        start.write_text(identification.params_toml(far_start(nominal), [], ["20 % stiffer, l0 + 5 mm"]))
        far_result = identification.identify([ident_log], out / f"identified_far{seed}.toml", start)
        record["far_start"] = errors(far_result, truth) | mounting_errors(far_result, truth, effective, bias)
    if validation_s <= 0.0:
        (out / f"seed{seed}.json").write_text(json.dumps(record, indent=2) + "\n")
        return record
    val_log = out / f"val{seed}.mcap"
    pipeline.simulate("validation-sine", val_log, twin_params, seed=seed, duration_s=validation_s)
    record |= validation(out, seed, VALIDATION_FILES)
    (out / f"seed{seed}.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


#: The parameter files validation-sine is smoothed with: identified, the twin's truth, and the truth with
#: the accelerometer bias the twin drew (``sensors.imu.accel_bias_m_s2``: the estimators then turn the
#: fused tilt by it as they do with the identified file; the plain truth file knows no bias).
VALIDATION_FILES = {"identified": "identified{seed}.toml", "truth": "truth{seed}.toml",
                    "truth_with_bias": "truth_bias{seed}.toml"}


def truth_bias_toml(truth: model_params.Params, bias_m_s2: np.ndarray, out: Path, seed: int) -> Path:
    """``truth_bias<seed>.toml``: the truth with the twin's accelerometer bias as the known one."""
    bx, by, bz = (float(b) for b in bias_m_s2)
    imu = dataclasses.replace(truth.sensors.imu, accel_bias_m_s2=(bx, by, bz))
    path = out / VALIDATION_FILES["truth_with_bias"].format(seed=seed)
    path.write_text(identification.params_toml(truth.replace(sensors=dataclasses.replace(truth.sensors, imu=imu)),
                                               [], [f"the twin's truth of seed {seed} and its accelerometer bias"]))
    return path


def validation(out: Path, seed: int, files: dict[str, str]) -> dict:
    """validation-sine (``val<seed>.mcap``) smoothed with each parameter file: mean marker errors and the
    identified over the truth ratios."""
    val_log = out / f"val{seed}.mcap"
    options = pipeline.SmoothOptions(METHODS, keep_going=True)
    means = {}
    for name, pattern in files.items():
        est = out / f"val{seed}.{name}.mcap"
        pipeline.smooth(val_log, options, est, out / pattern.format(seed=seed))
        means[name] = marker_means(val_log, est)
    record = {"validation_mean_mm": means}
    for name in files.keys() - {"identified"}:
        key = "validation_ratio_identified_to_" + name
        record[key] = {m: means["identified"][m] / means[name][m] for m in METHODS}
    return record


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[101, 102, 103, 104, 105])
    ap.add_argument("--out", type=Path, default=ROOT / "build" / "identify_recovery")
    ap.add_argument("--validation-s", type=float, default=60.0, help="validation-sine length [s] (0: no validation)")
    ap.add_argument("--twin-params", type=Path, default=None,
                    help="the twin's parameter file (default: the defaults), e.g. one effect switched off")
    ap.add_argument("--no-far", action="store_true", help="skip the far-off start")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    records = []
    for seed in args.seeds:
        records.append(run_seed(seed, args.out, args.validation_s, not args.no_far, args.twin_params))
        print(json.dumps({"seed": seed, "worst": worst(records[-1]["nominal_start"]),
                          "ratio": records[-1].get("validation_ratio_identified_to_truth")}), flush=True)
    summary = {"seeds": args.seeds}
    for start in ("nominal_start", "far_start"):
        if all(start in r for r in records):
            per = [worst(r[start]) for r in records]
            summary[start] = {k: max(p[k] for p in per) for k in per[0]}
    if args.validation_s > 0.0:
        for key in sorted(k for k in records[0] if k.startswith("validation_ratio_")):
            summary[key + "_max"] = {m: max(r[key][m] for r in records) for m in METHODS}
            summary[key + "_min"] = {m: min(r[key][m] for r in records) for m in METHODS}
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
