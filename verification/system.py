"""Assemble the closed-loop system for a vehicle: plant block, estimator, supervisor, balance controller.

One function, :func:`build_system`, follows the numbers from the vehicle file to the runtime
blocks: the vehicle's composite inertias and yaw window give the tilt-up law
(controllers/tiltup.py); the linearisations at the gain-schedule nodes give the LQR gains and the
Lyapunov matrices (controllers/design.py, controllers/schedule.py); those give the verified
handover set (controllers/handover.py); the IMU and encoder specs give the estimator
(controllers/estimators.py).  :func:`controller_design` is cached per vehicle and settings, since a
Monte Carlo campaign builds many systems for one design.
"""
from __future__ import annotations

import enum
import functools
from dataclasses import dataclass

import numpy as np

from controllers.balance import MpcBalance, ScheduledLqr
from controllers.estimators import TiltFilter, design_estimator, Estimator
from controllers.handover import HANDOVER_THETA_MAX, HandoverSet, design_handover_set
from controllers.supervisor import Supervisor, SupervisorSettings
from controllers.tiltup import TiltupFeedforward, TiltupParams, TiltupSettings, check_feedforward, design_tiltup, \
    feedforward_from_trajectory
from plants.checks import InputError
from plants.multibody import PlantModel
from plants.sensors import ImuParams
from plants.vehicle import Vehicle, load_vehicle
from .closed_loop import ClosedLoop, LoopSettings, PlantBlock

__all__ = ["ControllerKind", "ControllerDesign", "controller_design", "schedule_models", "build_system", "run_single",
           "feedforward_gain", "trajectory_feedforward"]


class ControllerKind(enum.Enum):
    LQR = "lqr"
    MPC = "mpc"


@dataclass(frozen=True)
class ControllerDesign:
    """Everything the runtime blocks need, designed once per vehicle."""
    vehicle: Vehicle
    balance: object            #: controllers.design.BalanceDesign (gains, schedule, S)
    handover: HandoverSet
    tiltup: TiltupParams


def schedule_models(vehicle, balance):
    """(Ω, A, B, K, S, u_eq) at the schedule's yaw-rate nodes, flywheel at the nominal speed."""
    from plants.linearise import balance_dynamics, linearise, operating_point
    sch = balance.schedule
    wf = vehicle.flywheel.nominal_speed
    dyn = balance_dynamics(vehicle)           # the CasADi functions once, not twice per node
    rows = []
    for om in sch.yaw_rate:
        K, x_eq, u_eq = sch.gain(np.array([om]), np.array([wf]))
        S_ = sch.lyapunov(np.array([om]), np.array([wf]))[0]
        lm = linearise(vehicle, operating_point(vehicle, float(om), wf, dynamics=dyn), delay_samples=0, dynamics=dyn)
        rows.append((float(om), np.asarray(lm.discrete.A), np.asarray(lm.discrete.B), K[0], S_, u_eq[0]))
    return rows


def controller_design_from_balance(vehicle, balance, *, tiltup: TiltupSettings = TiltupSettings(),
                                   theta_max: float = HANDOVER_THETA_MAX) -> ControllerDesign:
    """ControllerDesign of a given balance design: the handover set and the tilt-up law built from its
    gain schedule and the vehicle (the rest of :func:`controller_design`; also the export's path)."""
    v = load_vehicle(vehicle)
    u_max = np.array([v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit])
    hs = design_handover_set(schedule_models(v, balance), u_max=u_max, theta_max=theta_max)
    return ControllerDesign(v, balance, hs, design_tiltup(v, tiltup))


@functools.lru_cache(maxsize=8)
def _design_cached(v: Vehicle, tiltup: TiltupSettings, theta_max: float):
    from controllers.design import design_balance
    return controller_design_from_balance(v, design_balance(v), tiltup=tiltup, theta_max=theta_max)


def controller_design(vehicle, *, tiltup: TiltupSettings = TiltupSettings(),
                      theta_max: float = HANDOVER_THETA_MAX) -> ControllerDesign:
    v = load_vehicle(vehicle)
    return _design_cached(v, tiltup, float(theta_max))


def feedforward_gain(design: ControllerDesign) -> np.ndarray:
    """(k_θ, k_v, k_θ̇) of the feed-forward's common-mode tracking: the balance LQR's common-mode row
    at Ω = 0 and the nominal flywheel speed, τ_c = −½ (K_L + K_R)·x̃ on (θ, v, θ̇) (controllers/tiltup.py,
    "Feed-forward"; u = u_eq − K (x − x_eq), balance state (s, θ, v, θ̇, Ω, ω_f))."""
    K, _, _ = design.balance.schedule.gain(np.array([0.0]), np.array([design.vehicle.flywheel.nominal_speed]))
    return -0.5 * (K[0, 0, 1:4] + K[0, 1, 1:4])


def trajectory_feedforward(design: ControllerDesign, trajectory) -> TiltupFeedforward:
    """The feed-forward of ``trajectory`` (controllers.trajectory.TiltupTrajectory, or a path to its
    .json/.npz) for ``design``'s tilt-up law: sampled at the control period, with
    :func:`feedforward_gain`; refuses (InputError) a failed trajectory, another vehicle's, or one that
    starts more than 5 % off the nominal flywheel speed."""
    if not hasattr(trajectory, "reference"):
        from controllers.trajectory import TiltupTrajectory
        trajectory = TiltupTrajectory.from_file(trajectory)
    ff = feedforward_from_trajectory(trajectory, design.tiltup.dt, gain=feedforward_gain(design),
                                     vehicle=design.vehicle.name)
    check_feedforward(ff, design.tiltup, vehicle=design.vehicle.name)
    return ff


def build_system(design: ControllerDesign, *, n: int = 1, model: PlantModel | None = None,
                 controller: ControllerKind = ControllerKind.LQR,
                 supervisor: SupervisorSettings = SupervisorSettings(),
                 loop: LoopSettings = LoopSettings(), imu_params: ImuParams | None = None,
                 tilt_filter: TiltFilter = TiltFilter.KALMAN, compensate: bool = True, delay_samples=None,
                 torque_scale=None, gyro_offset=None, accel_offset=None, feedforward=None) -> ClosedLoop:
    """The closed loop for ``n`` trials of ``design``.

    ``feedforward``: an optional controllers.tiltup.TiltupFeedforward (an optimised tilt-up, e.g. from
    :func:`trajectory_feedforward`) that the supervisor's tilt-up law follows; checked against the
    design's law and vehicle name (Python only: the C export has no feed-forward).

    ``model``: per-trial plant parameters (default: the design's vehicle n times); ``delay_samples``
    (n,) per-trial command delays (default: ``loop.delay_samples``); ``torque_scale``, ``gyro_offset``,
    ``accel_offset``: per-trial motor and sensor errors (verification/closed_loop.PlantBlock).
    """
    v = design.vehicle
    model = PlantModel.from_vehicle(v, n) if model is None else model
    if model.n != n:
        raise InputError(f"model: describes {model.n} trials, n = {n}")
    plant = PlantBlock(v, model, loop.plant, imu_params, torque_scale=torque_scale, gyro_offset=gyro_offset,
                       accel_offset=accel_offset)
    est = Estimator(design_estimator(v, tilt=tilt_filter, compensate=compensate))
    sch = design.balance.schedule
    if controller is ControllerKind.LQR:
        bal = ScheduledLqr(sch, brake_rate=supervisor.brake_rate, dt=v.control_period)
    else:
        from controllers.mpc_runtime import mpc_factory
        bal = MpcBalance(mpc_factory(v, design.balance), sch, brake_rate=supervisor.brake_rate,
                         dt=v.control_period, yaw_nodes=sch.yaw_rate)
    if feedforward is not None:
        check_feedforward(feedforward, design.tiltup, vehicle=v.name)
    sup = Supervisor(supervisor, design.tiltup, bal, design.handover, feedforward=feedforward)
    return ClosedLoop(plant, est, sup, loop, delay_samples=delay_samples)


class SingleRun:
    """Result of :func:`run_single`: the log, trial 0's metrics, mode timeline and handover details."""

    def __init__(self, log, metrics, timeline, handover, design):
        self.log, self.metrics, self.timeline, self.handover, self.design = log, metrics, timeline, handover, design


def run_single(vehicle, *, controller: ControllerKind = ControllerKind.LQR, seed: int = 0,
               supervisor: SupervisorSettings = SupervisorSettings(), loop: LoopSettings = LoopSettings(),
               flywheel_speed: float = 0.0, push=None, requirements=None, feedforward=None) -> SingleRun:
    """One closed-loop run from lying at rest (flywheel at ``flywheel_speed`` rad/s), noise from ``seed``;
    ``feedforward`` as in :func:`build_system`."""
    from plants.scenario import resting_state
    from plants.sensors import trial_generators
    from .metrics import handover_details, mode_timeline, trial_metrics
    from .requirements import Requirements
    design = controller_design(vehicle)
    v = design.vehicle
    system = build_system(design, n=1, controller=controller, supervisor=supervisor, loop=loop,
                          feedforward=feedforward)
    x0 = resting_state(v, flywheel_speed=flywheel_speed)[None]
    log = system.run(x0, trial_generators(seed, 1), push=push)
    req = requirements if requirements is not None else Requirements()
    m = trial_metrics(log, 0, req, torque_limit=v.motors.wheel.torque_limit,
                      torque_rate_limit=supervisor.torque_rate_limit)
    return SingleRun(log, m, mode_timeline(log, 0), handover_details(log, 0), design)
