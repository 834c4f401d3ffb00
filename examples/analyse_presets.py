"""Design script: the paper's tilt-up analysis of both presets, and θ(t) like the paper's Fig. 15.

For each preset it prints the eq. 24 lift-off numbers, the usable yaw-rate window, the eq. 26
times and the verdict (plants.reduced.analyse); for paper-prototype also at the paper's own
speeds, ω_w = 50.51 rad/s and ω_f = 628.319 rad/s.  It then integrates eq. 22 from rest lying
(θ = π/2) at constant yaw rate Ω = ω_w r/d and flywheel speed ω_f,

    J θ̈ = (m g h − H Ω [+ r m h Ω²]) sinθ + ΔI Ω² sinθ cosθ,

and plots θ(t) in degrees for a few wheel speeds:

(a) reference at its nominal ω_f, O-holding moment included (solid) and eq. 22 alone (dashed):
    inside the window it passes 10° and swings through the upright (the paper's "vibrating");
    below the window the swing turns back.
(b) paper-prototype at the paper's four Fig. 15 cases (ω_f = 6,000 / 7,000 rpm, ω_w = 50 /
    83.33 rpm, converted to rad/s) and at the paper's ω_w = 50.51 rad/s: by eq. 22 it never
    leaves the floor, or leaves it by less than a degree.

Usage::

    python examples/analyse_presets.py [--out DIR-or-file]

Every script in examples/ takes ``--out``: a file path is written as given; a directory (an
existing one, a path ending in "/", or a path without a suffix) is created if needed and the
script writes its default file name inside it (here ``fig15.png``).  Default:
``examples/out/fig15.png``.
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from plants.reduced import SWITCH_ANGLE, analyse, composite_inertias, fall_time, simulate_eq22

DEFAULT_NAME = "fig15.png"
DEFAULT_OUT = Path(__file__).resolve().parent / "out" / DEFAULT_NAME
RPM = 2 * math.pi / 60          # rad/s per rpm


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


def report(a) -> None:
    win = "none" if a.yaw_rate_window is None else "[{:.3g}, {:.3g}] rad/s (wheels [{:.3g}, {:.3g}] rad/s)".format(
        *a.yaw_rate_window, *a.wheel_speed_window)
    ts = "never" if a.switching_time_s is None else f"{a.switching_time_s:.3f} s"
    print(f"== {a.vehicle} at w_w = {a.wheel_speed:.4g} rad/s, w_f = {a.flywheel_speed:.4g} rad/s "
          f"(Omega = {a.yaw_rate:.4g} rad/s)")
    print(f"   eq. 24: w_w w_f = {a.liftoff_lhs:.4g} vs m g h d/(I'1 r) = {a.liftoff_rhs:.4g} rad^2/s^2, "
          f"margin {a.liftoff_margin:.4g}")
    print(f"   usable yaw-rate window: {win}; lower limit {a.lower_limit}, upper limit {a.binding_limit}")
    print(f"   first swing turns at {a.turning_angle_deg:.3g} deg with O held ({a.turning_angle_deg_eq22:.3g} deg "
          f"by eq. 22 alone); switching time t_s (10 deg, O held): {ts}")
    print(f"   verdict: {a.verdict}")
    print()


def theta_deg(vehicle, wheel_speed, flywheel_speed, t_end, *, holding):
    ci = composite_inertias(vehicle)
    Om = wheel_speed * ci.r / ci.d
    t, th, _ = simulate_eq22(vehicle, Om, flywheel_speed, t_end, holding=holding, n_eval=1501)
    # eq. 22 has no floor: a body that does not lift off would fall "through" it; it lies at 90°.
    return t, np.degrees(np.minimum(th, math.pi / 2)), fall_time(ci, Om, flywheel_speed, SWITCH_ANGLE,
                                                                 holding=holding)


def plot(path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_a, ax_b) = plt.subplots(2, 1, figsize=(8, 8), constrained_layout=True)

    ref = analyse("reference")
    wf = ref.flywheel_speed
    lo, hi = ref.wheel_speed_window
    # just below the window (lifts off, turns back above 10 deg), near its bottom, middle and top
    for i, ww in enumerate([0.98 * lo, lo + 0.1 * (hi - lo), ref.wheel_speed, hi]):
        color = f"C{i}"
        t, th, ts = theta_deg("reference", ww, wf, 1.5, holding=True)
        label = f"w_w = {ww:.3g} rad/s" + (f", t_s = {ts:.3f} s" if ts is not None else ", misses 10 deg")
        ax_a.plot(t, th, color=color, label=label)
        t, th, _ = theta_deg("reference", ww, wf, 1.5, holding=False)
        ax_a.plot(t, th, color=color, ls="--", lw=0.8)
    ax_a.set_title(f"(a) reference, w_f = {wf:.4g} rad/s: solid with O-holding moment, dashed eq. 22 alone")

    cases = [(6000 * RPM, 83.33 * RPM), (6000 * RPM, 50 * RPM), (7000 * RPM, 83.33 * RPM),
             (7000 * RPM, 50 * RPM), (628.319, 50.51)]
    for wf_p, ww in cases:
        t, th, _ = theta_deg("paper-prototype", ww, wf_p, 10.0, holding=False)
        ax_b.plot(t, th, label=f"w_f = {wf_p:.4g} rad/s, w_w = {ww:.4g} rad/s (min {th.min():.2f} deg)")
    ax_b.set_title("(b) paper-prototype, the paper's Fig. 15 cases in rad/s, eq. 22 (note the scale)")
    ax_b.set_ylim(88.5, 90.3)

    ax_a.axhline(math.degrees(SWITCH_ANGLE), color="k", lw=0.6, ls=":")
    for ax in (ax_a, ax_b):
        ax.set_xlabel("t (s)")
        ax.set_ylabel("pitch theta (deg), 90 = lying")
        ax.legend(fontsize=7, loc="lower right")
        ax.grid(alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", help=f"output PNG file, or a directory for {DEFAULT_NAME} (default {DEFAULT_OUT})")
    args = p.parse_args(argv)
    path = output_path(args.out)

    report(analyse("reference"))
    report(analyse("paper-prototype"))
    report(analyse("paper-prototype", wheel_speed=50.51, flywheel_speed=628.319))

    plot(path)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
