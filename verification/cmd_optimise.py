"""``tiltup optimise VEHICLE [--objective time|energy] [--plot out.png] [--out traj.json|.npz]``.

The tilt-up trajectory optimiser (controllers.trajectory.optimise_tiltup): torque profiles from
lying at rest to θ ≤ 10° with small θ̇ and Ω, then (unless ``--no-replay``) the torques replayed
open loop on the full numpy plant as a check of the claim.

Exit codes: 0 solved (and, with the replay, the plant reaches the final pitch bound within
``--replay-tolerance``); 1 not solved (ipopt's status is printed: infeasible, iteration cap, …) or
the replay misses; 2 bad input.  Nothing is written unless the solve succeeded; files are written
through a temporary file and renamed.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from plants import state as S
from plants.checks import InputError
from plants.reduced import analyse
from plants.files import atomic_write


def add_parser(sub):
    p = sub.add_parser("optimise", help="optimal tilt-up torque profiles from lying (CasADi + ipopt)")
    p.add_argument("vehicle", help="preset name (reference, paper-prototype) or path to a vehicle TOML")
    p.add_argument("--objective", choices=("time", "energy"), default="time",
                   help="minimise the tilt-up time or the motors' driving work (default: time)")
    p.add_argument("--out", help="write the trajectory here (.json or .npz)")
    p.add_argument("--plot", help="write a PNG plot here")
    p.add_argument("--flywheel-speed", type=float, metavar="RAD_S", help="flywheel speed at the start, rad/s (default: nominal)")
    p.add_argument("--lying-intervals", type=int, metavar="N", help="shooting intervals lying on the hull (default 16)")
    p.add_argument("--rising-intervals", type=int, metavar="N", help="shooting intervals of the rise (default 24)")
    p.add_argument("--max-iter", type=int, metavar="N", help="ipopt iteration cap (default 500)")
    p.add_argument("--final-theta", type=float, metavar="DEG",
                   help="final pitch bound theta(T) <= this, deg (default 10; 5 for a tilt-up feed-forward)")
    p.add_argument("--final-theta-dot", type=float, metavar="RAD_S", help="|theta_dot(T)| bound, rad/s (default 0.5)")
    p.add_argument("--final-forward-speed", type=float, metavar="M_S", help="|v(T)| bound, m/s (default 0.5)")
    p.add_argument("--no-replay", action="store_true", help="skip the open-loop replay on the plant")
    p.add_argument("--replay-tolerance", type=float, default=0.5, metavar="DEG",
                   help="the replay may end this far above the final pitch bound, deg (default 0.5)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    p.set_defaults(func=run)


def plot_trajectory(traj, replay, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t, x = traj.t, traj.x
    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(8, 9))
    ax[0].plot(t, np.degrees(x[:, S.THETA]), "o-", ms=3, label="optimised")
    if replay is not None:
        ax[0].plot(replay.t, np.degrees(replay.x[:, S.THETA]), "--", label="plant, open-loop replay")
    ax[0].axhline(math.degrees(traj.settings.get("final_theta_max", math.radians(10))), ls=":", c="gray", lw=0.8)
    ax[0].axvline(traj.lying_time, ls=":", c="k", lw=0.8)
    ax[0].set_ylabel("θ [deg]")
    ax[0].legend(loc="upper right")
    ax[1].plot(t, x[:, S.YAW_RATE], label="Ω")
    ax[1].plot(t, x[:, S.THETA_DOT], label="dθ/dt")
    ax[1].set_ylabel("rate [rad/s]")
    ax[1].legend(loc="upper right")
    ax[2].plot(t, x[:, S.WL_SPEED], label="wheel left")
    ax[2].plot(t, x[:, S.WR_SPEED], label="wheel right")
    ax[2].set_ylabel("wheel speed [rad/s]")
    ax[2].legend(loc="upper right")
    for i, name in enumerate(("wheel left", "wheel right", "flywheel")):
        ax[3].step(t[:-1], traj.u[:, i], where="post", label=name)
    ax[3].set_ylabel("torque [N m]")
    ax[3].set_xlabel("t [s] from lying at rest with the flywheel spun up")
    ax[3].legend(loc="upper right")
    fig.suptitle(f"{traj.vehicle}: {traj.objective}-optimal tilt-up ({traj.status})")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run(args) -> int:
    # Imported here: building the optimiser pulls in CasADi, which the other commands do not need.
    from controllers.trajectory import OptimiserSettings, optimise_tiltup, replay_open_loop

    for p in (args.out, args.plot):
        if p and not Path(p).parent.exists():
            raise InputError(f"{p}: the folder does not exist")
    if args.out and Path(args.out).suffix not in (".json", ".npz"):
        raise InputError(f"--out {args.out}: suffix must be .json or .npz")
    if not (math.isfinite(args.replay_tolerance) and args.replay_tolerance >= 0):
        raise InputError(f"--replay-tolerance = {args.replay_tolerance!r}: must be finite and >= 0")
    kw = {}
    for opt, field_name in (("flywheel_speed", "flywheel_speed"), ("lying_intervals", "lying_intervals"),
                            ("rising_intervals", "rising_intervals"), ("max_iter", "max_iter")):
        val = getattr(args, opt)
        if val is not None:
            kw[field_name] = val
    if args.final_theta is not None:
        if not math.isfinite(args.final_theta):
            raise InputError(f"--final-theta = {args.final_theta!r}: must be a finite angle in deg")
        kw["final_theta_max"] = math.radians(args.final_theta)
    for opt in ("final_theta_dot", "final_forward_speed"):
        if getattr(args, opt) is not None:
            kw[opt] = getattr(args, opt)
    settings = OptimiserSettings(**kw)
    traj = optimise_tiltup(args.vehicle, objective=args.objective, settings=settings)
    replay = None
    if traj.success and not args.no_replay:
        replay = replay_open_loop(traj)
    theta_max = settings.final_theta_max
    replay_ok = replay is None or (replay.final_theta <= theta_max + math.radians(args.replay_tolerance)
                                   and not replay.slipping.any())
    summary = traj.summary()
    if replay is not None:
        summary["replay"] = {"final_theta": replay.final_theta, "final_theta_dot": float(replay.x[-1, S.THETA_DOT]),
                             "final_yaw_rate": float(replay.x[-1, S.YAW_RATE]),
                             "slipping_intervals": int(replay.slipping.sum()), "reaches": bool(replay_ok)}
    if args.json:
        print(json.dumps(_json_safe(summary), indent=2, allow_nan=False))
    if not traj.success:
        if not args.json:
            a = analyse(args.vehicle, flywheel_speed=settings.flywheel_speed)
            print(f"vehicle {traj.vehicle}, objective {traj.objective}: no tilt-up found")
            print(f"ipopt status {traj.status} after {traj.iterations} iterations ({traj.solve_time:.1f} s), "
                  f"constraint violation {traj.constraint_violation:.3g} at the last iterate; nothing written")
            print(f"solver runs: {traj.solver_log}")
            print(f"reduced-model analysis: {a.verdict}")
        return 1
    if not args.json:
        _print_table(traj, replay, replay_ok, settings, args)
    if args.out:
        writer = traj.to_npz if Path(args.out).suffix == ".npz" else traj.to_json
        writer(args.out)
        if not args.json:
            print(f"wrote {args.out}")
    if args.plot:
        atomic_write(args.plot, lambda p: plot_trajectory(traj, replay, p))
        if not args.json:
            print(f"wrote {args.plot}")
    return 0 if replay_ok else 1


def _json_safe(obj):
    """nan / inf → null (strict JSON), recursively."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _print_table(traj, replay, replay_ok, settings, args):
    deg = math.degrees
    x0 = traj.x[0]
    rows = [
        ("vehicle | objective", f"{traj.vehicle} | {traj.objective}", ""),
        ("ipopt status", f"{traj.status} ({traj.iterations} iterations, {traj.solve_time:.1f} s, "
         f"{traj.fallbacks} exact-Hessian fallbacks)", ""),
        ("initial guess", traj.initial_guess, ""),
        ("start: lying at rest, theta | flywheel", f"{deg(x0[S.THETA]):.2f} | {x0[S.FW_SPEED]:.1f}", "deg | rad/s"),
        ("flywheel spin-up before (analytic)", f"{traj.spin_up_time:.3f} s, {traj.spin_up_energy:.1f}", "J"),
        ("final time T (lying | lift-off)", f"{traj.final_time:.3f} ({traj.lying_time:.3f} | {traj.liftoff_time:.3f})", "s"),
        ("final theta | theta_dot | Omega", f"{deg(traj.final_theta):.2f} | {traj.final_theta_dot:.3f} | "
         f"{traj.final_yaw_rate:.3f}", "deg | rad/s | rad/s"),
        ("final forward speed", f"{traj.x[-1, S.V]:.3f}", "m/s"),
        ("yaw rate: lift-off | peak | mean", f"{traj.liftoff_yaw_rate:.3f} | {traj.peak_yaw_rate:.3f} | "
         f"{traj.mean_yaw_rate:.3f}", "rad/s"),
        ("wheel counter-rotation (w_R - w_L)/2: peak | mean", f"{traj.peak_wheel_speed:.3f} | {traj.mean_wheel_speed:.3f}", "rad/s"),
        ("peak torque use", f"{traj.max_torque_use:.3f}", "of the limit"),
        ("peak motor speed use", f"{traj.max_speed_use:.3f}", "of the limit"),
        ("peak friction use", f"{traj.max_friction_use:.3f}", f"of mu N (allowed {settings.friction_margin:g})"),
        ("smallest wheel normal load", f"{traj.min_normal_load:.3f}", "N"),
        ("energy (motors' driving work)", f"{traj.energy:.3f}", "J"),
        ("integral of torque^2", f"{traj.torque_squared:.4g}", "N^2 m^2 s"),
    ]
    if traj.time_bounds_active:
        rows.append(("phase-time bounds active", ", ".join(traj.time_bounds_active), ""))
    if replay is not None:
        rows.append(("open-loop replay on the plant: theta | theta_dot | Omega",
                     f"{deg(replay.final_theta):.2f} | {replay.x[-1, S.THETA_DOT]:.3f} | {replay.x[-1, S.YAW_RATE]:.3f}",
                     "deg | rad/s | rad/s"))
        rows.append(("replay: slipping intervals | reaches the bound",
                     f"{int(replay.slipping.sum())} of {len(replay.slipping)} | {replay_ok}",
                     f"(tolerance {args.replay_tolerance:g} deg)"))
    w = max(len(r[0]) for r in rows)
    for name, val, unit in rows:
        print(f"{name:<{w}}  {val} {unit}".rstrip())
