"""The closed-loop trial function of Monte Carlo campaigns: ``simulate_trials(campaign, specs)``.

Per trial (verification/campaign.py): the parameters are drawn first from the trial's own stream
(``SeedSequence(root, spawn_key=(i,))``), then the same stream seeds the sensor noise, so a trial
is replayed exactly by its index and the root seed, whatever batch or worker ran it.  Vehicle
fields perturb the *plant* only; the controller is designed once, for the nominal vehicle, as the
firmware would be.  Knobs:

* ``motor.torque_constant_scale``: factor on every motor's torque (applied = factor × command);
* ``imu_bias.gyro_{x,y,z}`` (rad/s), ``imu_bias.accel_{x,y,z}`` (m/s²): fixed sensor biases;
* ``rest_pose.theta`` (rad), ``rest_pose.yaw`` (rad): the start pose (from rest; a pose above the
  hull's rest angle drops onto the hull first);
* ``control.delay_samples``: command delay, whole control periods;
* ``push.impulse`` (N s), ``push.height`` (m), ``push.time_after_handover_s`` (s): a horizontal push
  on the chassis along the heading, during BALANCE.

``[simulation]`` options: ``initial_flywheel_speed`` (rad/s, default 0: spin up from rest),
``handover_rule`` ("lyapunov" | "angle"), ``series_every`` (store every k-th control step, default 10),
and ``"supervisor.<field>"`` for any field of controllers.supervisor.SupervisorSettings (SI units),
e.g. ``"supervisor.switch_angle" = 0.52`` to verify a deliberately different supervisor.

The controller design is the trial function's *context* (verification/runner.py): ``prepare(campaign)``
designs it once, where the campaign starts, and every chunk receives it, so a pool worker does not
design it again; a chunk called without it designs it itself (the same, deterministic design).
"""
from __future__ import annotations

import numpy as np

from controllers.supervisor import HandoverRule, SupervisorSettings
from plants import state as S
from plants.checks import InputError
from plants.multibody import PlantModel, rolling_state
from plants.vehicle import load_vehicle
from .campaign import Campaign, TrialResult, TrialSpec, apply_parameters, draw_trial, nominal_parameters
from .closed_loop import LoopSettings, Push
from .metrics import trial_metrics
from .system import ControllerKind, build_system, controller_design

__all__ = ["simulate_trials", "prepare_trials", "run_trials", "TrialRun"]

_SERIES = ("theta", "theta_hat", "yaw_rate", "mode", "tau_left", "tau_right", "tau_flywheel")


def simulate_trials(campaign: Campaign, specs: list[TrialSpec], context=None) -> list[TrialResult]:
    """The results of ``specs``; ``context``: the controller design from :func:`prepare_trials` (None: design here)."""
    run = run_trials(campaign, specs, design=context)
    return run.results


def prepare_trials(campaign: Campaign):
    """The context of :func:`simulate_trials`: the controller design of the campaign's nominal vehicle."""
    return controller_design(load_vehicle(campaign.vehicle))


simulate_trials.prepare = prepare_trials     # the runner's context protocol (verification/runner.py)


class TrialRun:
    """The batched run behind :func:`simulate_trials`: the log, the results and the per-trial vehicles."""

    def __init__(self, log, results, vehicles, supervisor):
        self.log, self.results, self.vehicles, self.supervisor = log, results, vehicles, supervisor


def run_trials(campaign: Campaign, specs: list[TrialSpec], *, supervisor: SupervisorSettings | None = None,
               design=None) -> TrialRun:
    """Simulate ``specs`` of ``campaign`` in one batch (``supervisor`` overrides the campaign's settings;
    ``design``: the controller design of the campaign's vehicle, designed here if None)."""
    base = load_vehicle(campaign.vehicle)
    opts = campaign.options
    if design is None:
        design = controller_design(base)
    elif getattr(design, "vehicle", None) != base:
        raise InputError(f"{campaign.source}: the controller design given is for vehicle "
                         f"{getattr(getattr(design, 'vehicle', None), 'name', None)!r}, not the campaign's {base.name!r}")
    nominal = nominal_parameters(campaign, base)
    n = len(specs)
    params, rngs, vehicles, knobs = [], [], [], []
    for spec in specs:
        p, rng = draw_trial(campaign, spec, nominal, base)
        veh, kn = apply_parameters(base, p)
        params.append(p)
        rngs.append(rng)
        vehicles.append(veh)
        knobs.append(kn)
    k = lambda name, default: np.array([float(kn.get(name, default)) for kn in knobs])
    model = PlantModel.from_vehicles(vehicles)
    gyro = np.stack([k(f"imu_bias.gyro_{a}", 0.0) for a in "xyz"], axis=1)
    accel = np.stack([k(f"imu_bias.accel_{a}", 0.0) for a in "xyz"], axis=1)
    delay = np.rint(k("control.delay_samples", 0.0)).astype(np.int64)
    sup = supervisor_settings(campaign) if supervisor is None else supervisor
    loop = LoopSettings(duration=campaign.duration)
    system = build_system(design, n=n, model=model, controller=ControllerKind(campaign.controller.value),
                          supervisor=sup, loop=loop, delay_samples=delay,
                          torque_scale=k("motor.torque_constant_scale", 1.0), gyro_offset=gyro, accel_offset=accel)
    wf0 = float(opts.get("initial_flywheel_speed", 0.0))
    x0 = np.stack([rolling_state(model.p[i], theta=float(knobs[i].get("rest_pose.theta", _rest(design))),
                                 yaw=float(knobs[i].get("rest_pose.yaw", 0.0)), flywheel_speed=wf0) for i in range(n)])
    imp = k("push.impulse", 0.0)
    push = Push(impulse=np.stack([imp, np.zeros(n), np.zeros(n)], axis=1),
                point=np.array([0.0, 0.0, float(np.mean(k("push.height", 0.11)))]),
                delay=np.where(imp > 0, k("push.time_after_handover_s", 0.5), np.nan))
    log = system.run(x0, rngs, push=push)
    every = int(opts.get("series_every", 10))
    out = []
    for i, spec in enumerate(specs):
        m = trial_metrics(log, i, campaign.requirements, torque_limit=vehicles[i].motors.wheel.torque_limit,
                          torque_rate_limit=sup.torque_rate_limit)
        series = None
        if campaign.store_series:
            sl = slice(every - 1, None, every)
            series = {"t": log.t[sl], "theta": log.x[sl, i, S.THETA], "theta_hat": log.x_bal_hat[sl, i, 1],
                      "yaw_rate": log.x[sl, i, S.YAW_RATE], "mode": log.mode[sl, i].astype(float),
                      "tau_left": log.command[sl, i, 0], "tau_right": log.command[sl, i, 1],
                      "tau_flywheel": log.command[sl, i, 2]}
        out.append(TrialResult(spec.index, params[i], m, series))
    return TrialRun(log, out, vehicles, sup)


def supervisor_settings(campaign: Campaign) -> SupervisorSettings:
    """SupervisorSettings from the campaign's ``[simulation]`` table (module docstring)."""
    import dataclasses
    opts = campaign.options
    names = {f.name for f in dataclasses.fields(SupervisorSettings)}
    kw = {}
    for key, val in opts.items():
        if not key.startswith("supervisor."):
            continue
        name = key.split(".", 1)[1]
        if name not in names:
            raise InputError(f"{campaign.source}: simulation.\"{key}\" = {val!r}: not a supervisor setting "
                             f"(one of {', '.join(sorted(names))})")
        kw[name] = HandoverRule(val) if name == "handover_rule" else val
    if "handover_rule" in opts:
        kw.setdefault("handover_rule", HandoverRule(opts["handover_rule"]))
    try:
        return SupervisorSettings(**kw)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{campaign.source}: simulation: {exc}") from None


def _rest(design) -> float:
    from plants.scenario import resting_state
    return float(resting_state(design.vehicle)[S.THETA])
