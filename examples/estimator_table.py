"""Pitch-estimator table: RMS and max pitch error of each estimator, compensated or not (issue 6).

Truths (plants/sensors.py), each at the IMU rate, sensed by the reference vehicle's IMU and
encoders with ``--trials`` independent noise streams (seed ``--seed``):

* **tilt-up, multibody**: the full nonlinear plant (plants/multibody.Plant) running
  ``examples/scenarios/reference_tiltup.toml`` open loop (wheel speed servos at Ω = 5 rad/s, the
  body lying on the floor, wheels slipping while the hull drags), after 2 s lying still
  (start-up: the estimators calibrate the gyro bias).  Scored from the start of the yaw to the
  first θ ≤ 10° (the handover), and over the whole 2 s (the body then swings through the
  upright, yaw still on).
* **tilt-up, reduced model** (synthetic): eq. 22 with O held fixed, Ω ramped to 5.6 rad/s over
  0.5 s after 2 s still; scored from the yaw start to θ ≤ 10°.  Only rotation accelerates
  the IMU here, so it isolates what compensation (c) does.
* **balancing** (synthetic): 2 s still upright, then θ = 1°·sin(2π·1.5 Hz t) under a C² envelope
  for 10 s, O accelerating as the planar wheeled pendulum needs; scored after the still period.

Estimators (controllers/estimators.py): KF = Kalman filter on (θ, θ̇, b) whose accelerometer
variance grows with |ω| while moving (the default: σ_u = 0.5 m/s² + 1 m/s² per rad/s); CF =
complementary filter (0.5 Hz at rest, 0.05 Hz moving); "KF, noise-only R" = the same KF with
σ_u = 0, i.e. trusting the accelerometer as far as its sensor noise allows (the filter that
"trusts the accelerometer blindly"); "accel tilt" = atan2(−f_x, f_z) of the front end alone.  "comp" = with
compensation of ω̇×p + ω×(ω×p) (item c), "raw" = without; all with magnitude rejection (d).

Usage::

    python examples/estimator_table.py [--out DIR-or-file] [--trials N] [--seed S] [--gyro-scale-error S]

``--gyro-scale-error`` (std of the per-axis gyro scale-factor error, e.g. 0.01 for 1 %; default 0,
the vehicle file has none) shows what the gyro-dominated tilt-up estimate costs when the gyro's
scale is off.

Writes a Markdown table (default name ``estimator_table.md``; also printed) and a JSON file
beside it with the same numbers.  Default ``--out``: ``examples/out/estimator_table.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from controllers.estimators import TiltFilter, design_estimator, pitch_error, run_estimator
from plants.sensors import ImuParams, balancing_truth, plant_truth, sense, tiltup_truth, trial_generators

DEFAULT_NAME = "estimator_table.md"
HERE = Path(__file__).resolve().parent
DEFAULT_OUT = HERE / "out" / DEFAULT_NAME
SCENARIO = HERE / "scenarios" / "reference_tiltup.toml"
VEHICLE = "reference"

ESTIMATORS = (   # label, tilt filter, design_estimator tilt_options
    ("KF", TiltFilter.KALMAN, {}),
    ("CF", TiltFilter.COMPLEMENTARY, {}),
    ("KF, noise-only R", TiltFilter.KALMAN, {"unmodelled_accel": 0.0, "unmodelled_accel_per_rate": 0.0}),
)


def output_path(arg: str | None) -> Path:
    """Resolve ``--out``: a file as given, or ``DEFAULT_NAME`` inside a directory (created)."""
    if arg is None:
        path = DEFAULT_OUT
    else:
        p = Path(arg)
        is_dir = p.is_dir() or arg.endswith(("/", "\\")) or p.suffix == ""
        path = p / DEFAULT_NAME if is_dir else p
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def cases(trials: int, seed: int, gyro_scale_error: float = 0.0):
    """(name, record, window) for every scored case."""
    ip = ImuParams.from_vehicle(VEHICLE, gyro_scale_error=gyro_scale_error)
    mb = plant_truth(SCENARIO, still_time=2.0)
    rd = tiltup_truth(VEHICLE, yaw_rate=5.6, ramp_time=0.5, still_time=2.0)
    bal = balancing_truth(VEHICLE, duration=10.0, still_time=2.0)
    rec_mb = sense(mb, VEHICLE, trial_generators([seed, 0], trials), imu_params=ip)
    rec_rd = sense(rd, VEHICLE, trial_generators([seed, 1], trials), imu_params=ip)
    rec_bal = sense(bal, VEHICLE, trial_generators([seed, 2], trials), imu_params=ip)
    ev = mb.events
    return [
        ("tilt-up to 10 deg (multibody)", rec_mb, (ev["yaw_start"], ev["handover"])),
        ("tilt-up, 2 s (multibody)", rec_mb, (ev["yaw_start"], ev["end"])),
        ("tilt-up to 10 deg (reduced, O fixed)", rec_rd, (rd.events["yaw_start"], rd.events["handover"])),
        ("balancing, 10 s (synthetic)", rec_bal, (bal.events["start"], bal.events["end"])),
    ]


def table(trials: int, seed: int, gyro_scale_error: float = 0.0) -> dict:
    out = {"trials": trials, "seed": seed, "vehicle": VEHICLE, "gyro_scale_error": gyro_scale_error, "cases": {}}
    for name, rec, window in cases(trials, seed, gyro_scale_error):
        rows = {}
        for comp in (True, False):
            tag = "comp" if comp else "raw"
            for label, tilt, opts in ESTIMATORS:
                est = run_estimator(design_estimator(VEHICLE, tilt=tilt, compensate=comp, tilt_options=opts), rec)
                st = pitch_error(est, rec, window)
                rows[f"{label}, {tag}"] = {"rms_deg": st.rms_deg, "max_deg": st.max_deg}
                if label == "KF":   # the front end's tilt is the same for every filter
                    acc = pitch_error(est, rec, window, accel_only=True)
                    rows[f"accel tilt, {tag}"] = {"rms_deg": acc.rms_deg, "max_deg": acc.max_deg}
        out["cases"][name] = {"window_s": list(window), "rows": rows}
    return out


def markdown(res: dict) -> str:
    names = list(res["cases"])
    rows = list(next(iter(res["cases"].values()))["rows"])
    head = "| estimator | " + " | ".join(names) + " |\n|---|" + "---|" * len(names) + "\n"
    body = "".join("| " + r + " | " + " | ".join(
        f"{res['cases'][c]['rows'][r]['rms_deg']:.3f} / {res['cases'][c]['rows'][r]['max_deg']:.2f}"
        for c in names) + " |\n" for r in rows)
    scale = f", gyro scale error {res['gyro_scale_error']:g} (std)" if res["gyro_scale_error"] else ""
    return (f"Pitch error, RMS / max in degrees, {res['trials']} noise trials (seed {res['seed']}), "
            f"vehicle `{res['vehicle']}`{scale}.\n\n" + head + body)


def _write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="output file or directory (default examples/out/estimator_table.md)")
    ap.add_argument("--trials", type=int, default=4, help="noise trials per case (default 4)")
    ap.add_argument("--seed", type=int, default=6, help="root seed (default 6)")
    ap.add_argument("--gyro-scale-error", type=float, default=0.0,
                    help="std of the gyro scale-factor error per axis, 1 (default 0)")
    args = ap.parse_args(argv)
    if args.trials < 1:
        print(f"--trials = {args.trials}: must be >= 1", file=sys.stderr)
        return 2
    if not (args.gyro_scale_error >= 0 and args.gyro_scale_error < 1):
        print(f"--gyro-scale-error = {args.gyro_scale_error}: must be in [0, 1)", file=sys.stderr)
        return 2
    res = table(args.trials, args.seed, args.gyro_scale_error)
    md = markdown(res)
    path = output_path(args.out)
    _write(path, md)
    _write(path.with_suffix(".json"), json.dumps(res, indent=2) + "\n")
    print(md)
    print(f"wrote {path} and {path.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
