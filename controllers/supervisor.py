"""The hybrid supervisor: LYING → SPIN_UP → TILT_UP → BALANCE, FALLEN → LYING → … (batched).

Modes and guards (all on the *estimated* state; θ̂, θ̂̇ from the tilt estimator, Ω̂ from gyro and
encoders, ω_f from the flywheel motor's speed sensor).  A guard may fire only after the mode's
minimum dwell time, and the thresholds have hysteresis (handover inside 10°, fall beyond 30°), so
the supervisor cannot chatter::

    LYING    → SPIN_UP   after dwell_s                                  (power on / after a fall)
    SPIN_UP  → TILT_UP   ω_f ≥ spin_up_fraction · ω_f,nom  and  |θ̂̇| < rest_rate  and the
                         estimator has reported the body still for calibration_s in a row
    TILT_UP  → BALANCE   handover guard (below)
    TILT_UP  → FALLEN    no handover within tilt_timeout_s
    BALANCE  → FALLEN    |θ̂| > fall_angle, or |Ω̂| > runaway_yaw_rate (the wheels have lost
                         their grip and the body spins as a top: control is lost)
    FALLEN   → LYING     |θ̂| > lying_angle and |θ̂̇| < rest_rate for rest_dwell_s

Handover guard (:class:`HandoverRule`):

* ``LYAPUNOV`` (default): the estimated balance state, relative to the reference the balance
  controller would start from, lies in the verified set {x̃ᵀ S x̃ ≤ ρ} (controllers/handover.py);
* ``ANGLE``: the paper's rule, |θ̂| ≤ switch_angle (10°), kept for comparison.

Commands per mode: LYING zero; SPIN_UP the flywheel speed servo at its torque limit, wheels damp
O's drift; TILT_UP the tilt-up law (controllers/tiltup.py); BALANCE the balance controller
(controllers/balance.py); FALLEN brakes the yaw with the differential wheel torque (a body spinning
fast enough stays up as a gyroscopic top; braking lets it lie down) and holds the flywheel speed.

Bumpless transfer into BALANCE: the balance controller's reference starts at the current state,
and for ``blend_s`` the command is blended from the outgoing law's, u = (1 − λ) u_tilt + λ u_bal with
λ = t/blend_s; for ``rate_window_s`` after the switch the command's rate is limited to
``torque_rate_limit`` (N m/s per motor): u_k = u_{k−1} + clip(u − u_{k−1}, ±r Δt).  Every command
is finally clipped to the motor torque limits; the unclipped command is reported for the
saturation metric.

The supervisor keeps the position estimate ŝ = ∫ v̂ dt (reset to 0 at each handover).

Gyro calibration before the tilt-up: the tilt-up runs ≈ 3 s on the gyro (the accelerometer sees
O's acceleration and the hull's impacts), so a gyro-bias error b̃ left at its start reaches the
handover as ≈ 3 s · b̃ of pitch error (0.5 °/s of turn-on bias would be 1.5°).  The estimator
calibrates the bias while its rest detector reports the body still (controllers/estimators.py:
zero-rate update, σ_b ≈ 0.55 mrad/s after 0.5 s, 0.1° over the tilt-up); ``calibration_s`` of
continuous "still" is required before SPIN_UP may end.  A body that never comes to rest stays in
SPIN_UP.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from plants.checks import InputError
from .balance import BalanceOutput
from .handover import HandoverSet
from .tiltup import TiltupLaw, TiltupParams, flywheel_servo

__all__ = ["Mode", "HandoverRule", "SupervisorSettings", "SupervisorOutput", "Supervisor"]


class Mode(enum.IntEnum):
    LYING = 0
    SPIN_UP = 1
    TILT_UP = 2
    BALANCE = 3
    FALLEN = 4


class HandoverRule(enum.Enum):
    LYAPUNOV = "lyapunov"
    ANGLE = "angle"


class SupervisorError(InputError):
    """Invalid supervisor settings."""


@dataclass(frozen=True)
class SupervisorSettings:
    """Thresholds, dwell times and rate limits of the supervisor (SI units)."""
    handover_rule: HandoverRule = HandoverRule.LYAPUNOV
    switch_angle: float = math.radians(10.0)     #: rad, ANGLE rule: |θ̂| ≤ this hands over
    spin_up_fraction: float = 0.95               #: ω_f ≥ this × nominal ends SPIN_UP
    rest_rate: float = 0.2                       #: rad/s, |θ̂̇| below this counts as at rest
    fall_angle: float = math.radians(30.0)       #: rad, BALANCE → FALLEN beyond this
    lying_angle: float = math.radians(60.0)      #: rad, FALLEN → LYING beyond this (at rest)
    runaway_yaw_rate: float = 12.0               #: rad/s, BALANCE → FALLEN beyond this yaw rate
    dwell_s: float = 0.5                         #: s, minimum time in a mode before a guard may fire
    rest_dwell_s: float = 0.5                    #: s, at rest this long before FALLEN → LYING
    tilt_timeout_s: float = 8.0                  #: s, TILT_UP without a handover → FALLEN
    blend_s: float = 0.15                        #: s, command blend into BALANCE
    rate_window_s: float = 0.2                   #: s, rate limiting after the switch
    torque_rate_limit: float = 20.0              #: N m/s per motor, within rate_window_s
    brake_rate: float = 0.3                      #: rad/s², yaw braking in BALANCE (its gyroscopic pitch moment H·Ω̇ leans the body)
    calibration_s: float = 0.5                   #: s, estimator "still" this long in a row before SPIN_UP → TILT_UP (gyro-bias calibration)

    def __post_init__(self):
        if not isinstance(self.handover_rule, HandoverRule):
            raise SupervisorError(f"SupervisorSettings.handover_rule = {self.handover_rule!r}: "
                                  f"expected one of {[r.value for r in HandoverRule]}")
        for name in ("switch_angle", "spin_up_fraction", "rest_rate", "fall_angle", "lying_angle", "runaway_yaw_rate", "dwell_s",
                     "rest_dwell_s", "tilt_timeout_s", "blend_s", "rate_window_s", "torque_rate_limit",
                     "brake_rate", "calibration_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise SupervisorError(f"SupervisorSettings.{name} = {v!r}: must be a finite number > 0")
        if not self.switch_angle < self.fall_angle < self.lying_angle:
            raise SupervisorError("SupervisorSettings: need switch_angle < fall_angle < lying_angle (hysteresis)")


class SupervisorOutput(NamedTuple):
    command: np.ndarray      #: (n, 3) N m, to the motors (clipped, rate-limited)
    unclipped: np.ndarray    #: (n, 3) N m, before the torque limits
    mode: np.ndarray         #: (n,) int8, Mode after this step
    status: np.ndarray       #: (n,) int8, SolverStatus of the balance controller
    x_bal: np.ndarray        #: (n, 6) estimated balance state
    lyapunov: np.ndarray     #: (n,) V of the estimated state relative to the handover reference
    level: np.ndarray        #: (n,) ρ at the current yaw rate
    switched: np.ndarray     #: (n,) bool, a handover to BALANCE happened this step


class Supervisor:
    """The hybrid supervisor as a runtime block: ``reset(n)``, ``step(estimate, flywheel_speed)``."""

    def __init__(self, settings: SupervisorSettings, tiltup: TiltupParams, balance, handover: HandoverSet,
                 feedforward=None):
        self.settings = settings
        self.p = tiltup
        self.law = TiltupLaw(tiltup, feedforward)     # feedforward: controllers.tiltup.TiltupFeedforward or None
        self.balance = balance
        self.handover = handover
        self.dt = tiltup.dt

    def reset(self, n: int, mode: Mode = Mode.LYING) -> None:
        self.law.reset(n)
        self.balance.reset(n)
        self.mode = np.full(n, int(mode), np.int8)
        self.t_mode = np.zeros(n)
        self.t_rest = np.zeros(n)
        self.t_still = np.zeros(n)
        self.s_hat = np.zeros(n)
        self.u_prev = np.zeros((n, 3))

    def _x_bal(self, est, flywheel_speed):
        return np.stack([self.s_hat, est.theta, est.forward_speed, est.theta_dot, est.yaw_rate, flywheel_speed],
                        axis=1)

    def step(self, est, flywheel_speed) -> SupervisorOutput:
        st, p, dt = self.settings, self.p, self.dt
        n = self.mode.shape[0]
        # ŝ = ∫ v̂ dt
        self.s_hat = self.s_hat + est.forward_speed * dt
        xb = self._x_bal(est, flywheel_speed)
        mode = self.mode
        dwell = self.t_mode >= st.dwell_s
        at_rest = np.abs(est.theta_dot) < st.rest_rate
        # Handover guard, on the state relative to the reference BALANCE would start from (position,
        # yaw rate and flywheel speed held where they are: only θ − θ_eq, v, θ̇ are left).
        xt = np.zeros_like(xb)
        xt[:, 1:4] = xb[:, 1:4]
        V, rho = self.handover.value(xt, est.yaw_rate)
        if st.handover_rule is HandoverRule.LYAPUNOV:
            guard = V <= rho
        else:
            guard = np.abs(est.theta) <= st.switch_angle
        self.t_rest = np.where(at_rest & (np.abs(est.theta) > st.lying_angle), self.t_rest + dt, 0.0)
        # time the estimator has reported the body still, in a row (gyro-bias calibration)
        self.t_still = np.where(est.still, self.t_still + dt, 0.0)
        calibrated = self.t_still >= st.calibration_s

        new = mode.copy()
        new[(mode == Mode.LYING) & dwell] = Mode.SPIN_UP
        spun = flywheel_speed >= st.spin_up_fraction * p.flywheel_speed
        new[(mode == Mode.SPIN_UP) & dwell & spun & at_rest & calibrated] = Mode.TILT_UP
        handover = (mode == Mode.TILT_UP) & dwell & guard
        new[handover] = Mode.BALANCE
        new[(mode == Mode.TILT_UP) & (self.t_mode >= st.tilt_timeout_s) & ~guard] = Mode.FALLEN
        lost = (np.abs(est.theta) > st.fall_angle) | (np.abs(est.yaw_rate) > st.runaway_yaw_rate)
        new[(mode == Mode.BALANCE) & lost] = Mode.FALLEN
        new[(mode == Mode.FALLEN) & dwell & (self.t_rest >= st.rest_dwell_s)] = Mode.LYING
        changed = new != mode
        self.t_mode = np.where(changed, 0.0, self.t_mode + dt)
        # entering TILT_UP: fresh yaw integral, law clock τ = 0; entering BALANCE: position reset, references held
        if np.any(changed & (new == Mode.TILT_UP)):
            fresh = changed & (new == Mode.TILT_UP)
            self.law.state = self.law.state._replace(yaw_integral=np.where(fresh, 0.0, self.law.state.yaw_integral),
                                                     pitch_integral=np.where(fresh, 0.0, self.law.state.pitch_integral),
                                                     yaw_rate_ref=np.where(fresh, est.yaw_rate, self.law.state.yaw_rate_ref),
                                                     clock=np.where(fresh, 0.0, self.law.state.clock))
        if np.any(handover):
            self.s_hat = np.where(handover, 0.0, self.s_hat)
            xb[:, 0] = self.s_hat
            self.balance.start(handover, xb)
        self.mode = new

        in_bal = new == Mode.BALANCE
        tl = self.law.step(est.theta, est.theta_dot, est.yaw_rate, est.forward_speed, flywheel_speed)
        bo: BalanceOutput = self.balance.step(xb, in_bal)
        zeros = np.zeros((n, 3))
        spin = np.stack([-p.drift_gain * est.forward_speed, -p.drift_gain * est.forward_speed,
                         flywheel_servo(flywheel_speed, p)], axis=1)
        # yaw brake: τ_d = (r/2d) J_z,upright k_Ω (0 − Ω̂), common mode off
        td = -p.r_over_2d * p.J_yaw_upright * p.k_yaw * est.yaw_rate
        fallen = np.stack([-td, td, flywheel_servo(flywheel_speed, p)], axis=1)
        # blend into BALANCE: u = (1 − λ) u_tilt + λ u_bal, λ = t/blend
        lam = np.clip((self.t_mode + dt) / st.blend_s, 0.0, 1.0)[:, None]
        bal = (1 - lam) * tl.unclipped + lam * bo.command
        m = new[:, None]
        raw = np.where(m == Mode.LYING, zeros,
              np.where(m == Mode.SPIN_UP, spin,
              np.where(m == Mode.TILT_UP, tl.unclipped,
              np.where(m == Mode.BALANCE, bal, fallen))))
        cmd = np.clip(raw, -p.torque_limit, p.torque_limit)
        # rate limit after the switch: u = u_prev + clip(u − u_prev, ±r Δt)
        # (inclusive of the step at t = rate_window_s: the window is judged on u_k − u_{k−1} up to it)
        limit = in_bal & (self.t_mode < st.rate_window_s + 1.5 * dt)
        if np.any(limit):
            step = st.torque_rate_limit * dt * (1 - 1e-9)      # strictly inside the limit despite rounding
            du = np.clip(cmd - self.u_prev, -step, step)
            cmd = np.where(limit[:, None], self.u_prev + du, cmd)
        self.u_prev = cmd
        return SupervisorOutput(cmd, raw, new.copy(), bo.status, xb, V, rho, handover)
