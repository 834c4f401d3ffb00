"""``tiltup analyse VEHICLE``: the paper's tilt-up analysis (plants.reduced.analyse)."""
from __future__ import annotations

import json
import math

from plants.reduced import analyse


def add_parser(sub):
    p = sub.add_parser("analyse", help="the paper's tilt-up analysis: eq. 24, first swing, eq. 26, yaw window")
    p.add_argument("vehicle", help="preset name (reference, paper-prototype) or path to a vehicle TOML")
    p.add_argument("--wheel-speed", type=float, metavar="RAD_S", help="wheel speed ω_w, rad/s (default: middle of the window)")
    p.add_argument("--flywheel-speed", type=float, metavar="RAD_S", help="flywheel speed ω_f, rad/s (default: nominal)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _fmt(x, spec=".4g"):
    return "never" if x is None else format(x, spec)


def run(args) -> int:
    a = analyse(args.vehicle, wheel_speed=args.wheel_speed, flywheel_speed=args.flywheel_speed)
    if args.json:
        print(json.dumps(a.to_json(), indent=2))
        return 0
    ci = a.inertias
    win = a.yaw_rate_window
    rows = [
        ("vehicle", a.vehicle, ""),
        ("m (chassis + rotor)", f"{ci['m']:.4g}", "kg"), ("h", f"{ci['h']:.4g}", "m"),
        ("I1, I2, I3 about O", f"{ci['I1']:.4g}, {ci['I2']:.4g}, {ci['I3']:.4g}", "kg m^2"),
        ("I'0, I'1", f"{ci['I0p']:.4g}, {ci['I1p']:.4g}", "kg m^2"), ("Delta I", f"{ci['dI']:.4g}", "kg m^2"),
        ("wheel speed w_w", f"{a.wheel_speed:.4g}", "rad/s"), ("flywheel speed w_f", f"{a.flywheel_speed:.4g}", "rad/s"),
        ("yaw rate Omega = w_w r/d", f"{a.yaw_rate:.4g}", "rad/s"),
        ("eq. 24: w_w w_f", f"{a.liftoff_lhs:.4g}", "rad^2/s^2"),
        ("eq. 24: m g h d/(I'1 r)", f"{a.liftoff_rhs:.4g}", "rad^2/s^2"),
        ("eq. 24 margin", f"{a.liftoff_margin:.4g}", ""),
        ("H Omega | m g h", f"{a.gyro_moment:.4g} | {a.gravity_moment:.4g}", "N m"),
        ("O-holding r m h Omega^2", f"{a.holding_moment:.4g}", "N m"),
        ("yaw centrifugal Delta I Omega^2", f"{a.centrifugal_coeff:.4g}", "N m"),
        ("first swing turns at (eq. 22 | held O)", f"{a.turning_angle_deg_eq22:.3g} | {a.turning_angle_deg:.3g}", "deg"),
        ("reaches 10 deg (eq. 22 | held O)", f"{a.reaches_switch_angle_eq22} | {a.reaches_switch_angle}", ""),
        ("eq. 26 first rise time (eq. 22 | held O)", f"{_fmt(a.first_rise_time_s)} | {_fmt(a.first_rise_time_holding_s)}", "s"),
        ("switching time t_s (held O)", _fmt(a.switching_time_s), "s"),
        ("usable yaw-rate window", "none" if win is None else f"[{win[0]:.4g}, {win[1]:.4g}]", "rad/s"),
        ("usable wheel-speed window", "none" if win is None else
         f"[{a.wheel_speed_window[0]:.4g}, {a.wheel_speed_window[1]:.4g}]", "rad/s"),
        ("lower | binding upper limit", f"{a.lower_limit} | {a.binding_limit}", ""),
        ("flywheel momentum needed / available", f"{a.momentum_factor_needed:.3g}", ""),
    ]
    w = max(len(r[0]) for r in rows)
    for name, val, unit in rows:
        print(f"{name:<{w}}  {val} {unit}".rstrip())
    print()
    print(a.verdict)
    return 0
