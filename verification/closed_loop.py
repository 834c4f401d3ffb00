"""The firmware-rate closed loop that every verification run uses (batched over trials).

Timing, per control period T (vehicle ``control.rate``):

* the continuous plant (plants/multibody.Plant) is integrated in RK4 substeps of dt (0.5 ms);
* the IMU is sampled at its own rate (every T_imu/dt substeps), with the exact ẋ of the plant at
  the sample (``Plant.derivative``) for the specific force; the encoders are read at the end of
  the period; the IMU samples of the period are averaged (plants/sensors.average_samples);
* the estimator, the supervisor and the controller step once per period;
* the motor command is held (zero-order hold) over the next period, after an optional delay of
  ``delay_samples`` whole periods (a FIFO of commands).

The loop is three lines over blocks that share the ``reset``/``step`` protocol::

    sample, truth = plant.step(command)          # PlantBlock: plant + IMU + encoders
    estimate = estimator.step(sample)            # controllers/estimators.Estimator
    out = supervisor.step(estimate, truth.flywheel_speed_measured)   # controllers/supervisor

Everything is logged in preallocated arrays (:class:`LoopLog`): true state, estimated balance
state, mode, commanded (unclipped) and applied torques, solver status, slip flags, the Lyapunov
value of the handover guard and the mechanical motor power.

A push during BALANCE (an impulse on the chassis, plants/disturbance.py) is applied at a per-trial
time after that trial's first handover.

The flywheel speed is read from the flywheel motor's speed sensor (assumed exact: a BLDC driver's
commutation speed; the issue's sensor model covers the IMU and the wheel encoders).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from plants import state as S
from plants.checks import InputError
from plants.disturbance import apply_push
from plants.multibody import Plant, PlantModel, PlantSettings, motor_speeds
from plants.sensors import Encoders, Imu, ImuParams, average_samples, imu_truth

__all__ = ["LoopSettings", "Push", "PlantBlock", "CommandDelay", "LoopLog", "ClosedLoop"]


@dataclass(frozen=True)
class LoopSettings:
    """Closed-loop run settings (SI)."""
    duration: float = 20.0                       #: s
    delay_samples: int = 0                       #: whole control periods of command delay (all trials)
    plant: PlantSettings = field(default_factory=PlantSettings)

    def __post_init__(self):
        if not (self.duration > 0 and np.isfinite(self.duration)):
            raise InputError(f"LoopSettings.duration = {self.duration!r} s: must be > 0")
        if isinstance(self.delay_samples, bool) or not isinstance(self.delay_samples, (int, np.integer)) \
                or self.delay_samples < 0:
            raise InputError(f"LoopSettings.delay_samples = {self.delay_samples!r}: must be an integer >= 0")


class Push(NamedTuple):
    """Per-trial push during BALANCE: impulse (n, 3) N s (heading frame) at ``point`` (body, m),
    ``delay`` (n,) s after the trial's first handover (NaN: no push)."""
    impulse: np.ndarray
    point: np.ndarray
    delay: np.ndarray


class PeriodTruth(NamedTuple):
    x: np.ndarray                        #: (n, 13) true state at the end of the period
    slipping: np.ndarray                 #: (n,) a wheel slipped during the period
    applied: np.ndarray                  #: (n, 3) N m, mean applied motor torque over the period
    power: np.ndarray                    #: (n,) W, mean Σ max(τ_i ω_i, 0) over the period
    flywheel_speed_measured: np.ndarray  #: (n,) rad/s
    diverged: np.ndarray                 #: (n,) bool, the trial's integration blew up (frozen since)


class PlantBlock:
    """Plant + IMU + encoders at their own rates; ``step(command)`` advances one control period."""

    def __init__(self, vehicle, model: PlantModel, settings: PlantSettings, imu_params: ImuParams | None = None, *,
                 torque_scale=None, gyro_offset=None, accel_offset=None):
        """``torque_scale`` (n,): motor torque-constant factor (applied = factor × command, before the
        limits); ``gyro_offset``/``accel_offset`` (n, 3): fixed sensor biases added to the truth."""
        self.vehicle = vehicle
        n = model.n
        self.torque_scale = np.ones((n, 1)) if torque_scale is None else np.asarray(torque_scale, float).reshape(n, 1)
        self.gyro_offset = np.zeros((n, 3)) if gyro_offset is None else np.asarray(gyro_offset, float).reshape(n, 3)
        self.accel_offset = np.zeros((n, 3)) if accel_offset is None else np.asarray(accel_offset, float).reshape(n, 3)
        self.plant = Plant(model, settings)
        self.imu = Imu(imu_params if imu_params is not None else ImuParams.from_vehicle(vehicle))
        self.encoders = Encoders(vehicle)
        dt = settings.dt
        T = vehicle.control_period
        self.substeps = int(round(T / dt))
        self.imu_every = int(round(1.0 / (vehicle.imu.rate * dt)))
        if abs(self.substeps * dt - T) > 1e-9 * T or abs(self.imu_every * dt * vehicle.imu.rate - 1) > 1e-9 \
                or self.substeps % self.imu_every:
            raise InputError(f"{vehicle.name}: control period {T} s and IMU period {1 / vehicle.imu.rate} s must be "
                             f"whole multiples of the plant step {dt} s, the control period of the IMU period")
        self.n_imu = self.substeps // self.imu_every
        self.position = np.asarray(vehicle.imu.position, float)
        self.g = vehicle.gravity

    def reset(self, x0, rngs) -> None:
        self.plant.reset(x0)
        self.diverged = np.zeros(self.plant.model.n, bool)
        self._frozen = self.plant.x.copy()
        # rad/s or m/s: 10× the fastest motor's speed limit
        self.diverged_speed = 10.0 * float(np.max(self.plant.model.speed_max))
        self.imu.reset(rngs)
        # the encoder sub-count phase comes from the same per-trial streams, after the IMU's draws
        self.encoders.reset(self.plant.x[:, [S.WL_ANG, S.WR_ANG]], rngs)

    def step(self, command):
        n = self.plant.model.n
        command = command * self.torque_scale
        slipping = np.zeros(n, bool)
        applied = np.zeros((n, 3))
        power = np.zeros(n)
        samples = []
        waiting = None        # state of an IMU sample inside the period, whose ẋ the next substep gives
        for k in range(self.substeps):
            x_prev = self.plant.x.copy() if not self.diverged.all() else None
            aux = self.plant.substep(command)
            if waiting is not None:
                # ẋ at the sample's state is this substep's first RK4 stage (Plant.xdot0), the same
                # numbers Plant.derivative gives there: one plant evaluation fewer per sample.
                samples.append(self._imu_sample(waiting, self.plant.xdot0))
                waiting = None
            self._guard(x_prev)
            slipping |= ~self.plant.stick.all(axis=1)
            applied += aux.tau
            # mechanical power drawn by the motors, Σ max(τ ω, 0), at the start of the substep
            power += np.sum(np.maximum(aux.tau * motor_speeds(self.plant.x), 0.0), axis=1)
            if (k + 1) % self.imu_every == 0:
                if k + 1 < self.substeps:
                    waiting = self.plant.x
                else:
                    samples.append(self._imu_sample(self.plant.x, self.plant.derivative(command)[0]))
        x = self.plant.x
        counts = self.encoders.step(x[:, [S.WL_ANG, S.WR_ANG]])
        sample = average_samples(samples, counts)
        applied = np.where(self.diverged[:, None], 0.0, applied / self.substeps)
        power = np.where(self.diverged, 0.0, power / self.substeps)
        return sample, PeriodTruth(x, slipping, applied, power, x[:, S.FW_SPEED].copy(), self.diverged.copy())


    def _imu_sample(self, x, xd):
        w, f = imu_truth(x, xd, self.position, self.g)
        return self.imu.step(w + self.gyro_offset, f + self.accel_offset)

    def _guard(self, x_prev) -> None:
        """A trial whose integration blew up is frozen at its last pose, at rest, and flagged: the batch
        goes on, and the trial is reported as a failed simulation, never as a silent result
        (verification/metrics.py, requirement ``simulation_valid``).  Blown up = a non-finite state,
        or any speed beyond ``diverged_speed`` (10× the fastest motor's limit: no physical motion gets
        there, and the slip model's blow-up passes through such values before it overflows)."""
        x = self.plant.x
        bad = ~np.all(np.isfinite(x), axis=1)
        bad |= np.any(np.abs(x[:, S.V:]) > self.diverged_speed, axis=1)
        new = bad & ~self.diverged
        if new.any():
            frozen = x_prev[new].copy()
            frozen[:, S.V:] = 0.0
            self._frozen[new] = frozen
            self.diverged |= new
        if self.diverged.any():
            x[self.diverged] = self._frozen[self.diverged]
            self.plant.stick[self.diverged] = True


class CommandDelay:
    """Zero-order hold with a per-trial delay of d_i whole periods (d_i = 0 passes the command through).

    A ring of the last D + 1 commands (D = max d_i); trial i gets u_{k − d_i} (zero before the start).
    """

    def __init__(self, delay_samples):
        self.delay = np.atleast_1d(np.asarray(delay_samples, dtype=np.int64))
        if np.any(self.delay < 0):
            raise InputError(f"delay_samples = {delay_samples!r}: must be >= 0 control periods")
        self.hist = None
        self.k = 0

    def reset(self, n: int) -> None:
        self.d = np.broadcast_to(self.delay, (n,)).copy()
        self.hist = np.zeros((int(self.d.max()) + 1, n, 3))
        self.k = 0

    def step(self, command):
        L = self.hist.shape[0]
        self.hist[self.k % L] = command
        out = self.hist[(self.k - self.d) % L, np.arange(self.d.shape[0])]
        # before the start the history is zero (no command yet)
        out = np.where((self.k - self.d >= 0)[:, None], out, 0.0)
        self.k += 1
        return out


class LoopLog(NamedTuple):
    """Per control period k (leading axis K), per trial n; SI units."""
    t: np.ndarray            #: (K,) s, time at the end of period k
    x: np.ndarray            #: (K, n, 13) true state
    x_bal_hat: np.ndarray    #: (K, n, 6) estimated balance state
    mode: np.ndarray         #: (K, n) int8, supervisor mode after step k
    unclipped: np.ndarray    #: (K, n, 3) N m, commanded before the torque limits
    command: np.ndarray      #: (K, n, 3) N m, sent to the motors
    applied: np.ndarray      #: (K, n, 3) N m, mean torque the motors applied over period k
    status: np.ndarray       #: (K, n) int8, balance solver status
    slipping: np.ndarray     #: (K, n) bool
    lyapunov: np.ndarray     #: (K, n) V of the handover guard
    level: np.ndarray        #: (K, n) ρ of the handover guard
    switched: np.ndarray     #: (K, n) bool, handover to BALANCE at step k
    power: np.ndarray        #: (K, n) W, mean mechanical motor power over period k
    pushed: np.ndarray       #: (K, n) bool, a push was applied at the start of period k
    diverged: np.ndarray     #: (K, n) bool, the trial's integration has blown up (frozen since)
    dt: float                #: s, control period

    @property
    def n(self) -> int:
        return self.x.shape[1]


class ClosedLoop:
    """Plant block, estimator and supervisor wired at the firmware rate."""

    def __init__(self, plant: PlantBlock, estimator, supervisor, settings: LoopSettings, *, delay_samples=None):
        self.plant = plant
        self.estimator = estimator
        self.supervisor = supervisor
        self.settings = settings
        # per-trial delays (n,) override the settings' common one
        self.delay = CommandDelay(settings.delay_samples if delay_samples is None else delay_samples)

    def run(self, x0, rngs, *, push: Push | None = None, theta0=None) -> LoopLog:
        x0 = np.asarray(x0, float)
        n = self.plant.plant.model.n
        T = self.plant.vehicle.control_period
        K = int(round(self.settings.duration / T))
        log = LoopLog(t=(np.arange(K) + 1) * T, x=np.empty((K, n, S.NX)), x_bal_hat=np.empty((K, n, 6)),
                      mode=np.empty((K, n), np.int8), unclipped=np.empty((K, n, 3)), command=np.empty((K, n, 3)),
                      applied=np.empty((K, n, 3)), status=np.empty((K, n), np.int8), slipping=np.empty((K, n), bool),
                      lyapunov=np.empty((K, n)), level=np.empty((K, n)), switched=np.empty((K, n), bool),
                      power=np.empty((K, n)), pushed=np.zeros((K, n), bool), diverged=np.empty((K, n), bool),
                      dt=T)
        self.plant.reset(x0, rngs)
        self.estimator.reset(n, theta0=theta0)
        self.supervisor.reset(n)
        self.delay.reset(n)
        command = np.zeros((n, 3))
        t_handover = np.full(n, np.nan)
        push_due = np.zeros(n, bool) if push is None else np.isfinite(push.delay)
        for k in range(K):
            if push is not None and push_due.any():
                fire = push_due & np.isfinite(t_handover) & (k * T >= t_handover + push.delay)
                if fire.any():
                    imp = np.where(fire[:, None], push.impulse, 0.0)
                    self.plant.plant.x = apply_push(self.plant.plant.x, imp, push.point, self.plant.plant.model)
                    push_due &= ~fire
                    log.pushed[k] = fire
            sample, truth = self.plant.step(self.delay.step(command))
            estimate = self.estimator.step(sample)
            out = self.supervisor.step(estimate, truth.flywheel_speed_measured)
            command = out.command
            t_handover = np.where(np.isnan(t_handover) & out.switched, log.t[k], t_handover)
            log.x[k] = truth.x
            log.x_bal_hat[k] = out.x_bal
            log.mode[k] = out.mode
            log.unclipped[k] = out.unclipped
            log.command[k] = out.command
            log.applied[k] = truth.applied
            log.status[k] = out.status
            log.slipping[k] = truth.slipping
            log.lyapunov[k] = out.lyapunov
            log.level[k] = out.level
            log.switched[k] = out.switched
            log.power[k] = truth.power
            log.diverged[k] = truth.diverged
        return log
