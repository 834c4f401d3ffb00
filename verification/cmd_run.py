"""``tiltup run [VEHICLE] [--controller lqr|mpc] [--seed N] [--plot out.png] [--feedforward TRAJ.json]``: one
closed-loop run from lying.

Prints the mode timeline and the handover metrics (verification/metrics.py) with units.  Exit code
0 when the run stands up and balances to the end, 1 when it does not (the reason is printed; for a
vehicle that cannot lift off at all, the reduced model's verdict says why), 2 on bad input.
``--feedforward``: a trajectory written by ``tiltup optimise --out`` that the tilt-up law follows
(controllers/tiltup.py, "Feed-forward"; Python only, not in the C export); a file that cannot be
read, did not solve, is another vehicle's or starts off the nominal flywheel speed is bad input.
"""
from __future__ import annotations

import math

import numpy as np

from controllers.supervisor import HandoverRule, Mode, SupervisorSettings
from plants import state as S
from plants.checks import InputError
from plants.files import atomic_write
from plants.reduced import analyse
from .closed_loop import LoopSettings
from .system import ControllerKind, controller_design, run_single, trajectory_feedforward

_UNITS = {"_s": "s", "_rad": "deg", "_Nm": "N m", "_Nm_s": "N m/s", "_J": "J"}


def add_parser(sub):
    p = sub.add_parser("run", help="one closed-loop run from lying: tilt up, hand over, balance")
    p.add_argument("vehicle", nargs="?", default="reference", help="preset name or vehicle TOML (default: reference)")
    p.add_argument("--controller", choices=[k.value for k in ControllerKind], default="lqr")
    p.add_argument("--seed", type=int, default=0, help="root seed of the sensor noise (default 0)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated time, s (default 20)")
    p.add_argument("--handover", choices=[r.value for r in HandoverRule], default="lyapunov",
                   help="handover guard: the verified Lyapunov set (default) or the paper's 10° rule")
    p.add_argument("--delay", type=int, default=0, help="command delay, control periods (default 0)")
    p.add_argument("--flywheel-speed", type=float, default=0.0,
                   help="flywheel speed at the start, rad/s (default 0: spin up from rest)")
    p.add_argument("--plot", help="write θ, Ω, torques and modes on a shared time axis to this PNG")
    p.add_argument("--campaign", help="replay one trial of this campaign (file or built-in name) exactly: "
                                      "its drawn parameters and noise stream; --seed is then the root seed")
    p.add_argument("--trial", type=int, help="trial index to replay (with --campaign)")
    p.add_argument("--feedforward", metavar="TRAJ", help="follow this optimised tilt-up (.json or .npz from "
                                                         "tiltup optimise --out) as the tilt-up law's feed-forward")
    p.set_defaults(func=run)


def _fmt(key, value):
    if value is None:
        return "n/a"
    if key.endswith("_rad"):
        return f"{math.degrees(value):.3f} deg"
    for suf, unit in sorted(_UNITS.items(), key=lambda kv: -len(kv[0])):
        if key.endswith(suf):
            return f"{value:.4g} {unit}"
    return f"{value:g}"


def plot_run(log, path, title=""):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = log.t
    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(9, 9))
    ax[0].plot(t, np.degrees(log.x[:, 0, S.THETA]), label="θ true")
    ax[0].plot(t, np.degrees(log.x_bal_hat[:, 0, 1]), "--", label="θ̂ estimate")
    ax[0].axhline(10, ls=":", c="gray")
    ax[0].set_ylabel("θ [deg]")
    ax[0].legend(loc="upper right")
    ax[1].plot(t, log.x[:, 0, S.YAW_RATE])
    ax[1].set_ylabel("Ω [rad/s]")
    for j, name in enumerate(("wheel L", "wheel R", "flywheel")):
        ax[2].plot(t, log.unclipped[:, 0, j], lw=0.8, alpha=0.6, label=f"{name} commanded")
        ax[2].plot(t, log.applied[:, 0, j], lw=1.2, label=f"{name} applied")
    ax[2].set_ylabel("torque [N m]")
    ax[2].legend(loc="upper right", fontsize=7, ncol=2)
    ax[3].step(t, log.mode[:, 0], where="post")
    ax[3].set_yticks([m.value for m in Mode], [m.name for m in Mode])
    ax[3].set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _replay(args) -> int:
    """Replay trial ``args.trial`` of ``args.campaign`` (the command a failing trial's report prints)."""
    from .campaign import TrialSpec, load_campaign
    from .metrics import mode_timeline
    from .requirements import margins, trial_passed
    from .trial import run_trials
    if args.trial is None or args.trial < 0:
        raise InputError(f"--trial = {args.trial!r}: give the index (>= 0) of the trial to replay with --campaign")
    c = load_campaign(args.campaign)
    if c.vehicle != args.vehicle and args.vehicle != "reference":
        raise InputError(f"{c.source}: vehicle = {c.vehicle!r}, but the command line names {args.vehicle!r}")
    # Trial i's draws come from SeedSequence(seed, spawn_key=(i,)) alone, not from the number of trials, so
    # an index beyond the file's count is still that trial (e.g. of `tiltup verify --trials 1000`).
    run = run_trials(c, [TrialSpec(args.trial, args.seed)])
    res, log = run.results[0], run.log
    print(f"tiltup run: replay of trial {args.trial} of campaign {c.name!r} ({c.source}), root seed {args.seed}, "
          f"{c.controller.value.upper()}, {c.duration:g} s")
    if args.trial >= c.trials:
        print(f"note: trial {args.trial} lies beyond the file's {c.trials} trials (0..{c.trials - 1}); it is the "
              f"trial {args.trial} of any run of this campaign with more trials (tiltup verify --trials N)")
    print("parameters:")
    for k, val in sorted(res.params.items()):
        print(f"  {k:40s} {val:.6g}")
    print("mode timeline:")
    for t, m in mode_timeline(log, 0):
        print(f"  {t:8.3f} s  {m.name}")
    print("handover metrics:")
    for k, val in res.metrics.items():
        print(f"  {k:40s} {_fmt(k, val)}")
    mg = margins(res.metrics, c.requirements)
    print("requirement margins (≥ 0 met):")
    for k, val in mg.items():
        print(f"  {k:40s} {'n/a' if val is None else f'{val:+.4f}'}")
    if args.plot:
        _write_plot(log, args.plot, f"{c.name} trial {args.trial}")
    ok = trial_passed(mg)
    print(f"result: trial {'passes' if ok else 'FAILS'}")
    return 0 if ok else 1


def _write_plot(log, where, title):
    path = atomic_write(where, lambda tmp: plot_run(log, tmp, title=title))
    print(f"plot written to {path}")


def run(args) -> int:
    if args.campaign is not None:
        if args.feedforward is not None:
            raise InputError("--feedforward: not with --campaign (a replay runs the campaign's own controller)")
        return _replay(args)
    if args.trial is not None:
        raise InputError("--trial needs --campaign (the campaign whose trial to replay)")
    if not (args.duration > 0 and math.isfinite(args.duration)):
        raise InputError(f"--duration = {args.duration!r}: must be a finite number of seconds > 0")
    if args.delay < 0:
        raise InputError(f"--delay = {args.delay}: must be >= 0 control periods")
    if not (math.isfinite(args.flywheel_speed) and args.flywheel_speed >= 0):
        raise InputError(f"--flywheel-speed = {args.flywheel_speed!r}: must be a finite number >= 0 rad/s")
    sup = SupervisorSettings(handover_rule=HandoverRule(args.handover))
    ff = None
    if args.feedforward is not None:
        # read and checked before the run: a bad file is one line naming it and exit 2, not a traceback
        design = controller_design(args.vehicle)
        try:
            ff = trajectory_feedforward(design, args.feedforward)
        except InputError as exc:
            if str(exc).startswith(str(args.feedforward)):
                raise
            raise InputError(f"--feedforward {args.feedforward}: {exc}") from None
    res = run_single(args.vehicle, controller=ControllerKind(args.controller), seed=args.seed, supervisor=sup,
                     loop=LoopSettings(duration=args.duration, delay_samples=args.delay),
                     flywheel_speed=args.flywheel_speed, feedforward=ff)
    v = res.design.vehicle
    print(f"tiltup run: {v.name}, {args.controller.upper()}, handover rule {args.handover}, seed {args.seed}, "
          f"{args.duration:g} s at {v.control.rate:g} Hz, delay {args.delay} period(s)")
    if ff is not None:
        t_tilt = next((t for t, m in res.timeline if m is Mode.TILT_UP), None)
        print(f"feed-forward: {args.feedforward} ({ff.objective}-optimal, {ff.duration:.3f} s from the start of "
              f"TILT_UP{'' if t_tilt is None else f' at {t_tilt:.3f} s'}; then the shaped approach)")
    print("mode timeline:")
    for t, m in res.timeline:
        print(f"  {t:8.3f} s  {m.name}")
    if res.handover is not None:
        h = res.handover
        print(f"handover at {h['time_s']:.3f} s: θ = {math.degrees(h['theta_rad']):.2f} deg, "
              f"θ̇ = {h['theta_dot_rad_s']:.3f} rad/s, Ω = {h['yaw_rate_rad_s']:.3f} rad/s, "
              f"V = {h['lyapunov']:.4g} (level ρ = {h['level']:.4g})")
        print("command jump at the switch: " + ", ".join(
            f"{n} {j:.4f} N m" for n, j in zip(("wheel L", "wheel R", "flywheel"), h["jump_Nm"]))
              + f"; total {h['jump_total_Nm']:.4f} N m")
    print("handover metrics:")
    for k, val in res.metrics.items():
        print(f"  {k:40s} {_fmt(k, val)}")
    if args.plot:
        _write_plot(res.log, args.plot, f"{v.name}: {args.controller.upper()}, {args.handover} handover")
    final_mode = Mode(int(res.log.mode[-1, 0]))
    ok = res.metrics["handover_count"] >= 1 and final_mode is Mode.BALANCE
    if ok:
        print(f"result: stood up and balancing at the end ({final_mode.name})")
        return 0
    a = analyse(v)
    print(f"result: did not stand up and balance (final mode {final_mode.name})")
    if not a.reaches_switch_angle:
        print(f"why: {a.verdict}")
    return 1
