"""``tiltup simulate SCENARIO.toml [--out traj.csv] [--plot traj.png]``: open-loop run of the nonlinear plant."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from plants.scenario import load_scenario, simulate
from plants.files import atomic_write


def add_parser(sub):
    p = sub.add_parser("simulate", help="open-loop run of the nonlinear plant from a scenario file")
    p.add_argument("scenario", help="scenario TOML (see plants/scenario.py)")
    p.add_argument("--out", help="write the trajectory CSV here")
    p.add_argument("--plot", help="write a PNG plot of θ, Ω and the wheel speeds here")
    p.set_defaults(func=run)


def plot_trajectory(traj, path, title=""):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    c = traj.columns()
    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    ax[0].plot(c["t"], np.degrees(c["theta"]))
    ax[0].axhline(10, ls="--", c="gray", lw=0.8)
    ax[0].axhline(-10, ls="--", c="gray", lw=0.8)
    ax[0].set_ylabel("θ [deg]")
    ax[1].plot(c["t"], c["yaw_rate"])
    ax[1].set_ylabel("Ω [rad/s]")
    ax[2].plot(c["t"], c["wheel_left_speed"], label="left")
    ax[2].plot(c["t"], c["wheel_right_speed"], label="right")
    sl = c["slipping"] > 0
    if sl.any():
        ax[2].fill_between(c["t"], 0, 1, where=sl, transform=ax[2].get_xaxis_transform(), alpha=0.2, color="r", label="slipping")
    ax[2].set_ylabel("wheel speed [rad/s]")
    ax[2].set_xlabel("t [s]")
    ax[2].legend(loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run(args) -> int:
    sc = load_scenario(args.scenario)
    for p in (args.out, args.plot):
        if p and not Path(p).parent.exists():
            from plants.checks import InputError
            raise InputError(f"{p}: the folder does not exist")
    traj = simulate(sc)
    c = traj.columns()
    th = c["theta"]
    below = np.nonzero(np.abs(th) <= math.radians(10))[0]
    print(f"vehicle {sc.vehicle.name}, {sc.duration:g} s open loop ({'speed set-points' if sc.servo else 'torques'} "
          f"{', '.join(f'{v:g}' for v in sc.command)} {'rad/s' if sc.servo else 'N m'})")
    print(f"theta: start {math.degrees(th[0]):.2f} deg, min |theta| {math.degrees(np.min(np.abs(th))):.2f} deg, "
          f"end {math.degrees(th[-1]):.2f} deg")
    first = "never" if below.size == 0 else f"{c['t'][below[0]]:.3f} s"
    print(f"first |theta| <= 10 deg: {first}")
    print(f"peak |yaw rate| {np.max(np.abs(c['yaw_rate'])):.3f} rad/s, slipping {100 * np.mean(c['slipping']):.1f} % of samples")
    if args.out:
        atomic_write(args.out, traj.write_csv)
        print(f"wrote {args.out}")
    if args.plot:
        atomic_write(args.plot, lambda p: plot_trajectory(traj, p, f"{sc.vehicle.name}: {Path(args.scenario).name}"))
        print(f"wrote {args.plot}")
    return 0
