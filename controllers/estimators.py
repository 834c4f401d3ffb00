"""Pitch, pitch-rate, gyro-bias, yaw-rate and wheel-speed estimators at the control rate.

Inputs are :class:`plants.sensors.ControlSample` (IMU averaged over the control
period, encoder counts); outputs are :class:`Estimate`.  Every block is batched
over trials (leading axis n) and comes as a *pure* step function
``step(state, ..., design) -> (state, out)`` plus a stateful wrapper with
``reset``/``step``.  Each per-step equation is written as a comment above the line
that computes it, in scalar form, so it can be re-implemented in plain C; the
constant coefficients are in the frozen design objects (:func:`export_coefficients`).

Frames and signs: plants/state.py.  Body rate ω_b = (−Ω sinθ, θ̇, Ω cosθ); at rest
the accelerometer reads f = (−g sinθ, 0, g cosθ), θ_acc = atan2(−f_x, f_z).

1. Accelerometer front end (:func:`front_end_step`), items (c) and (d) of issue 6.
   A yawing, pitching body's IMU at lever arm p sees, besides gravity,

       a_rot = ω̇_b × p + ω_b × (ω_b × p)        (body axes; Rᵀα = ω̇_b)

   and the acceleration of O.  With compensation on, the front end estimates
   ω̇_b by differencing the bias-corrected gyro (first-order low-pass), subtracts
   a_rot, and optionally subtracts the encoder-derived forward acceleration of O,
   a_O ≈ v̇ (cosθ, 0, sinθ) with v = r(θ̇ + (ω_L + ω_R)/2) (rolling without slip;
   off by default: during the multibody tilt-up the wheels slip and this makes the
   tilt worse).  It rejects the sample when | |f_c| − g | > threshold, when the
   accelerometer clipped, or (compensating) when the gyro clipped.  For a
   horizontal a_O, |f| − g ≈ |a_O|²/2g is second order, so the magnitude test
   cannot see the accelerations of balancing or of O sliding.

   Rest detector: "quiet" when |ω|, | |f_c| − g |, and the deviations of ω and f
   from their running means are all small; "still" after ``still_steps`` quiet steps in
   a row.  The means run over the n samples since the level bounds (|ω|, | |f_c| − g |,
   rejection) last failed, c = max(c_s, 1/(n + 1)), so a shock (the body dropping onto its
   hull) is forgotten as soon as it is over.  Still,
   the accelerometer sees gravity alone and is trusted to its sensor noise: this is where
   the gyro bias is calibrated (start-up lying still; the supervisor waits for it).

2. Tilt filters.  (a) Complementary filter (:func:`cf_step`), second order with
   a bias integrator (Mahony-style PI on the accelerometer tilt error):

       θ⁻ = θ + Δt (ω_y − b),  e = θ_acc − θ⁻,  θ = θ⁻ + k_θ e,  b = b − k_b e

   k_θ = 2ζω_c Δt, k_b = ω_c² Δt, so θ(s) = [(2ζω_c s + ω_c²) θ_acc + s² θ_gyro]/(s² + 2ζω_c s + ω_c²);
   one gain pair at rest (0.5 Hz), one moving (0.05 Hz).
   (b) Kalman filter (:func:`kf_step`) on x = (θ, θ̇, b): constant-rate model with
   white angular acceleration (PSD q_θ̈) and random-walk bias (PSD q_b);
   measurements z_g = θ̇ + b (gyro y, R_g) and z_a = θ_acc (variance r_a per step,
   :func:`accel_variance`: sensor noise at rest, plus ((σ_u0 + κ|ω|)/g)² moving, for
   the acceleration of O that nothing measures) and, while the front end reports the
   body still, the zero-rate pseudo-measurement z_0 = θ̇ = 0 (variance R_0: the gyro
   reading is then the bias, calibrated in a fraction of a second), applied as
   sequential scalar updates with the Joseph form (identical to filterpy's joint
   update; tested).  A saturated gyro skips the gyro update, a rejected accelerometer
   skips the accel update.  kf_step is a batched restatement of filterpy's predict/update (one
   ``KalmanFilter`` object per trial would be too slow for Monte Carlo);
   :func:`filterpy_filter` builds the equivalent filterpy object.

3. Wheels and yaw (:func:`wheel_step`, :func:`yaw_step`).  Each wheel angle is
   tracked by a steady-state α–β filter on the encoder counts (piecewise-constant
   acceleration model; gains from the discrete Riccati equation, equal to
   Kalata's closed form, tested).  Yaw rate: Ω_g = −sinθ ω_x + cosθ ω_z from the
   gyro, its slowly varying offset (x/z gyro bias) removed by a first-order
   complementary correction toward the encoder yaw rate Ω_e = r(ω_R − ω_L)/(2d).

Order of one control step (:func:`estimator_step`; a C port must follow it):

    1. b⁻ = tilt filter's current bias; ω_c = (ω_x, ω_y − b⁻, ω_z); θ⁻ = θ + Δt ω_c,y
    2. θ_g += Δt ω_c,y;  m_L, m_R = counts · 2π/cpr;  φ = θ_g + (m_L + m_R)/2
    3. α–β on (m_L, m_R, φ) → wheel speeds ω_L, ω_R and φ̇;  v = r φ̇
    4. front end (ω_c, f, v, θ⁻, clip flags) → θ_acc, rejected, still, |ω_c|
    5. first step only: θ = θ_acc (when reset without θ0)
    6. CF: cf_step(ω_y raw, ...) | KF: r_a = accel_variance(still, |ω_c|); kf_step(ω_y raw, ...):
       predict, gyro update, accelerometer update, zero-rate update (when still)
       (both take the raw ω_y: they estimate the bias themselves)
    7. yaw_step(ω raw, θ (after step 6), ω_L, ω_R)

References: W. Higgins, "A comparison of complementary and Kalman filtering",
IEEE Trans. AES 11(3), 1975; R. Mahony et al., IEEE TAC 53(5), 2008; P. Kalata,
"The tracking index", IEEE Trans. AES 20(2), 1984; I. Skog et al., "Zero-velocity
detection: an algorithm evaluation", IEEE Trans. BME 57(11), 2010 (rest detection);
R. Labbe, filterpy.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import NamedTuple, Union

import numpy as np
from scipy.linalg import solve_discrete_are

from plants.checks import InputError, as_array
from plants.sensors import ControlSample, ImuParams, SensorRecord, imu_per_control
from plants.state import THETA
from plants.vehicle import load_vehicle


def _ro(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _lowpass_coeff(cutoff_hz: float, dt: float) -> float:
    """c = 1 − exp(−2π f_c Δt): y ← y + c (u − y) is the step-invariant first-order low-pass."""
    return 1.0 - math.exp(-2 * math.pi * cutoff_hz * dt)


def _positive(name, value):
    if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
        raise InputError(f"{name} = {value!r}: must be a finite number > 0")
    return float(value)


def _wrap(a):
    # wrap an angle to (−π, π]:  atan2(sin a, cos a)
    return np.arctan2(np.sin(a), np.cos(a))


# --- 1. accelerometer front end ----------------------------------------------------------

@dataclass(frozen=True)
class FrontEndDesign:
    """Accelerometer tilt with rotation compensation and magnitude rejection."""
    dt: float                          #: s, control period
    gravity: float                     #: m/s²
    lever_arm: tuple                   #: m, IMU position from O, body axes
    wheel_radius: float                #: m
    compensate: bool                   #: subtract ω̇×p + ω×(ω×p) (item c)
    encoder_accel: bool                #: also subtract the encoder-derived forward acceleration of O
    reject: bool                       #: reject when | |f_c| − g | > reject_threshold (item d)
    reject_threshold: float            #: m/s²
    alpha_coeff: float                 #: 1, low-pass coefficient c_α on the differenced gyro
    accel_coeff: float                 #: 1, low-pass coefficient c_v on the differenced forward speed
    alpha_cutoff: float                #: Hz, the cut-off c_α was derived from
    accel_cutoff: float                #: Hz, the cut-off c_v was derived from
    still_rate: float = 0.1            #: rad/s, bound on the sample's |ω| for "quiet" (bias allowance + noise band)
    still_accel: float = 0.3           #: m/s², bound on the sample's | |f_c| − g | for "quiet" (bias allowance + noise band)
    still_rate_dev: float = 0.025      #: rad/s, bound on |ω − ω̄| (ω̄: running mean) for "quiet"
    still_accel_dev: float = 0.3       #: m/s², bound on |f − f̄| for "quiet"
    still_mean_coeff: float = 0.0063   #: 1, c_s: floor of the running means' coefficient max(c_s, 1/(n + 1))
    still_steps: int = 125             #: control steps of continuous quiet before the body counts as still
    # Derived in __post_init__:
    still_mean_cap: int = field(default=0, init=False)  #: the means' count n stops here: 1/(n + 1) ≤ c_s beyond

    def __post_init__(self):
        for name in ("dt", "gravity", "wheel_radius", "reject_threshold", "alpha_cutoff", "accel_cutoff",
                     "still_rate", "still_accel", "still_rate_dev", "still_accel_dev"):
            _positive(f"FrontEndDesign.{name}", getattr(self, name))
        if not 0 < self.still_mean_coeff <= 1:
            raise InputError(f"FrontEndDesign.still_mean_coeff = {self.still_mean_coeff!r}: must be in (0, 1]")
        if isinstance(self.still_steps, bool) or not isinstance(self.still_steps, int) or self.still_steps < 1:
            raise InputError(f"FrontEndDesign.still_steps = {self.still_steps!r}: must be an integer >= 1")
        # n_cap = ⌈1/c_s⌉ − 1: the smallest n with 1/(n + 1) ≤ c_s (from there on the mean is exponential)
        object.__setattr__(self, "still_mean_cap", max(0, math.ceil(1.0 / self.still_mean_coeff) - 1))
        for name in ("alpha_coeff", "accel_coeff"):
            c = getattr(self, name)
            if not 0 < c <= 1:
                raise InputError(f"FrontEndDesign.{name} = {c!r}: must be in (0, 1]")
        if len(self.lever_arm) != 3:
            raise InputError(f"FrontEndDesign.lever_arm = {self.lever_arm!r}: must be 3 numbers (m)")
        if self.encoder_accel and not self.compensate:
            raise InputError("FrontEndDesign.encoder_accel needs compensate=True")


def design_front_end(vehicle, *, compensate: bool = True, encoder_accel: bool = False, reject: bool = True,
                     reject_threshold: float = 1.0, alpha_cutoff: float = 50.0,
                     accel_cutoff: float = 10.0, still_rate: float = 0.1, still_accel: float = 0.3,
                     still_dev_sigmas: float = 6.0, still_mean_time: float = 0.3, still_time: float = 0.25,
                     imu_params: ImuParams | None = None) -> FrontEndDesign:
    """Front end for ``vehicle``: thresholds in m/s², rates in rad/s, cut-offs in Hz, times in s.

    Rest detector ("still": the accelerometer sees gravity alone).  A sample is quiet when
    |ω| < ``still_rate`` + δω (a level bound: an allowance above the unestimated x/z turn-on bias,
    |b| ≈ 4 σ_on = 0.035 rad/s at 99.9 %, plus the noise band δω of one sample), | |f_c| − g | <
    ``still_accel`` + δf (the allowance covers the accelerometer's turn-on bias along gravity; the
    noise band δf is added because a bound on the raw sample without it is crossed by the noise
    alone: with 0.14 m/s² of bias and the 0.047 m/s² per-sample noise, |f| − g reached −0.34 m/s²
    and a 0.3 m/s² bound kept two of 300 default-campaign trials from ever counting as still, so
    they never began the tilt-up), and the deviations of ω and f
    from their slow means (time constant ``still_mean_time``) stay below ``still_dev_sigmas``
    times the per-axis noise of one control sample (σ = N √f_s / √k; 6σ on the 3-axis norm is
    beyond its 99.99 % quantile, 4.6σ): the deviations see an oscillation whatever the biases.
    The means are running means over the samples since the level bounds last failed (the body
    was moving), exponential (time constant ``still_mean_time``) once that is longer, so a shock
    (the body dropping onto its hull: | |f| − g | of several m/s²) is forgotten as soon as it is
    over, while an oscillation inside the level bounds stays in the means and shows in the
    deviations.  (An exponential mean seeded with the first sample kept the drop in it: in the
    closed loop it never reported the reference body still during the ≈ 1 s it lies on its hull
    before the tilt-up, in 8 of 8 replayed quick-campaign trials, and the gyro bias was left
    uncalibrated.)
    ``still_time`` of continuous quiet makes the body still; one loud sample ends it.
    """
    v = load_vehicle(vehicle)
    dt = v.control_period
    ip = imu_params if imu_params is not None else ImuParams.from_vehicle(v)
    k = imu_per_control(v)
    sig = _positive("still_dev_sigmas", still_dev_sigmas)
    steps = int(round(_positive("still_time", still_time) / dt))
    # δω, δf = still_dev_sigmas × per-axis noise of one control sample
    rate_dev = sig * ip.scalar("gyro_noise_density") * math.sqrt(ip.rate / k)
    accel_dev = sig * ip.scalar("accel_noise_density") * math.sqrt(ip.rate / k)
    return FrontEndDesign(
        still_rate=_positive("still_rate", still_rate) + rate_dev,
        still_accel=_positive("still_accel", still_accel) + accel_dev,
        still_rate_dev=rate_dev, still_accel_dev=accel_dev,
        still_mean_coeff=1.0 - math.exp(-dt / _positive("still_mean_time", still_mean_time)),
        still_steps=max(1, steps),
        dt=dt, gravity=v.gravity, lever_arm=tuple(v.imu.position), wheel_radius=v.wheels.radius,
        compensate=bool(compensate), encoder_accel=bool(encoder_accel), reject=bool(reject),
        reject_threshold=_positive("reject_threshold", reject_threshold),
        alpha_coeff=_lowpass_coeff(_positive("alpha_cutoff", alpha_cutoff), dt),
        accel_coeff=_lowpass_coeff(_positive("accel_cutoff", accel_cutoff), dt),
        alpha_cutoff=float(alpha_cutoff), accel_cutoff=float(accel_cutoff))


class FrontEndState(NamedTuple):
    prev_gyro: np.ndarray     #: (n, 3) rad/s, last bias-corrected gyro
    alpha: np.ndarray         #: (n, 3) rad/s², low-passed ω̇_b
    prev_speed: np.ndarray    #: (n,) m/s, last forward-speed estimate
    fwd_accel: np.ndarray     #: (n,) m/s², low-passed v̇
    primed: np.ndarray        #: (n,) bool, a previous sample exists
    quiet_steps: np.ndarray   #: (n,) int, consecutive quiet steps, capped at still_steps
    mean_gyro: np.ndarray     #: (n, 3) rad/s, slow mean ω̄ of the bias-corrected gyro
    mean_accel: np.ndarray    #: (n, 3) m/s², slow mean f̄ of the accelerometer
    mean_count: np.ndarray    #: (n,) int, samples in the means since the level bounds last failed, capped at still_mean_cap


def front_end_initial(n: int) -> FrontEndState:
    z3, z = np.zeros((n, 3)), np.zeros(n)
    zi = np.zeros(n, np.int64)
    return FrontEndState(z3, z3.copy(), z, z.copy(), np.zeros(n, bool), zi, z3.copy(), z3.copy(), zi.copy())


class TiltMeasurement(NamedTuple):
    theta: np.ndarray          #: (n,) rad, accelerometer pitch θ_acc (after compensation if on)
    force: np.ndarray          #: (n, 3) m/s², the (compensated) specific force used
    magnitude_error: np.ndarray  #: (n,) m/s², |f_c| − g
    rejected: np.ndarray       #: (n,) bool
    still: np.ndarray          #: (n,) bool, quiet for still_steps control steps in a row
    rate_norm: np.ndarray      #: (n,) rad/s, |ω| of the bias-corrected gyro


def front_end_step(state: FrontEndState, gyro, accel, forward_speed, theta_prior, accel_saturated,
                   gyro_saturated, design: FrontEndDesign):
    """Pure front-end step.  gyro: (n, 3) bias-corrected rad/s; accel (n, 3) m/s²;
    forward_speed, theta_prior (n,) m/s, rad; accel_saturated, gyro_saturated (n,) bool."""
    d = design
    p = np.asarray(d.lever_arm)
    primed = state.primed
    # α_raw = (ω_k − ω_{k−1}) / Δt   (0 on the first sample)
    alpha_raw = np.where(primed[:, None], (gyro - state.prev_gyro) / d.dt, 0.0)
    # α ← α + c_α (α_raw − α)
    alpha = state.alpha + d.alpha_coeff * (alpha_raw - state.alpha)
    # v̇_raw = (v_k − v_{k−1}) / Δt ;  v̇ ← v̇ + c_v (v̇_raw − v̇)
    vd_raw = np.where(primed, (forward_speed - state.prev_speed) / d.dt, 0.0)
    fwd = state.fwd_accel + d.accel_coeff * (vd_raw - state.fwd_accel)
    f = accel
    if d.compensate:
        # a_rot = α × p + ω × (ω × p)
        a_rot = np.cross(alpha, p) + np.cross(gyro, np.cross(gyro, p))
        f = f - a_rot
        if d.encoder_accel:
            # a_O (body) = v̇ (cosθ, 0, sinθ)
            s, c = np.sin(theta_prior), np.cos(theta_prior)
            f = f - fwd[:, None] * np.stack([c, np.zeros_like(c), s], axis=1)
    # θ_acc = atan2(−f_x, f_z)
    theta = np.arctan2(-f[:, 0], f[:, 2])
    # e_g = √(f_x² + f_y² + f_z²) − g
    mag_err = np.sqrt(np.sum(f * f, axis=1)) - d.gravity
    gsat = np.asarray(gyro_saturated, bool)
    # rejected = accel clipped  or  (reject and |e_g| > e_max)  or  (compensate and gyro clipped:
    # a clipped rate makes a_rot wrong)
    rejected = np.asarray(accel_saturated, bool).copy()
    if d.reject:
        rejected |= np.abs(mag_err) > d.reject_threshold
    if d.compensate:
        rejected |= gsat
    # running means since the body was last moving (n samples; n = 0 on the first sample and after a
    # level violation):  c = max(c_s, 1/(n + 1)) ;  ω̄ ← ω̄ + c (ω − ω̄) ;  f̄ ← f̄ + c (f − f̄)
    c_m = np.maximum(d.still_mean_coeff, 1.0 / (state.mean_count + 1))[:, None]
    mg = state.mean_gyro + c_m * (gyro - state.mean_gyro)
    ma = state.mean_accel + c_m * (accel - state.mean_accel)
    dg, da = gyro - mg, accel - ma
    # |ω| = √(ω_x² + ω_y² + ω_z²)
    rate_norm = np.sqrt(np.sum(gyro * gyro, axis=1))
    # level = |ω| < ω_still  and  |e_g| < e_still  and not rejected
    level = (rate_norm < d.still_rate) & (np.abs(mag_err) < d.still_accel) & ~rejected
    # quiet = level  and  |ω − ω̄| < δω  and  |f − f̄| < δf
    quiet = (level & (np.sqrt(np.sum(dg * dg, axis=1)) < d.still_rate_dev)
             & (np.sqrt(np.sum(da * da, axis=1)) < d.still_accel_dev))
    # n_q = quiet ? min(n_q + 1, N_still) : 0 ;  still = (n_q ≥ N_still)
    count = np.where(quiet, np.minimum(state.quiet_steps + 1, d.still_steps), 0)
    still = count >= d.still_steps
    # n = level ? min(n + 1, n_cap) : 0   (moving restarts the means; an oscillation inside the level
    # bounds stays in them, so that its deviations from the mean keep showing it)
    m_count = np.where(level, np.minimum(state.mean_count + 1, d.still_mean_cap), 0)
    new = FrontEndState(gyro.copy(), alpha, np.asarray(forward_speed, float).copy(), fwd, np.ones_like(primed),
                        count, mg, ma, m_count)
    return new, TiltMeasurement(theta, f, mag_err, rejected, still, rate_norm)


# --- 2a. complementary filter ------------------------------------------------------------

@dataclass(frozen=True)
class ComplementaryDesign:
    """Second-order complementary filter with gyro-bias integrator; one gain pair at rest, one moving."""
    dt: float              #: s
    crossover: float       #: Hz, natural frequency f_c of the accel/gyro split while moving
    damping: float         #: 1, ζ
    k_theta: float         #: 1, per-step tilt correction gain 2ζω_cΔt (moving)
    k_bias: float          #: rad/s per rad, per-step bias gain ω_c²Δt (moving)
    crossover_still: float  #: Hz, f_c while the front end reports the body still
    k_theta_still: float   #: 1, 2ζω_sΔt
    k_bias_still: float    #: rad/s per rad, ω_s²Δt

    def __post_init__(self):
        for name in ("dt", "crossover", "damping", "k_theta", "k_bias", "crossover_still", "k_theta_still",
                     "k_bias_still"):
            _positive(f"ComplementaryDesign.{name}", getattr(self, name))
        for name in ("k_theta", "k_theta_still"):
            if getattr(self, name) >= 1:
                raise InputError(f"ComplementaryDesign.{name} = {getattr(self, name)}: must be < 1 (crossover too high)")


def design_complementary(vehicle, *, crossover: float = 0.05, crossover_still: float = 0.5,
                         damping: float = 1.0) -> ComplementaryDesign:
    """k_θ = 2ζω_cΔt, k_b = ω_c²Δt with ω_c = 2π·crossover (Hz); the same at rest with crossover_still.

    At rest the accelerometer sees gravity alone, so a fast split (0.5 Hz) calibrates the bias
    in about a second; moving, the acceleration of O (which nothing here measures reliably:
    the wheels slip during tilt-up) is what the accelerometer mostly adds, so the split is
    slow and the gyro, whose bias was calibrated at rest, carries the pitch.
    """
    v = load_vehicle(vehicle)
    dt = v.control_period
    wc = 2 * math.pi * _positive("crossover", crossover)
    ws = 2 * math.pi * _positive("crossover_still", crossover_still)
    z = _positive("damping", damping)
    return ComplementaryDesign(dt=dt, crossover=float(crossover), damping=z, k_theta=2 * z * wc * dt,
                               k_bias=wc * wc * dt, crossover_still=float(crossover_still),
                               k_theta_still=2 * z * ws * dt, k_bias_still=ws * ws * dt)


class CfState(NamedTuple):
    theta: np.ndarray        #: (n,) rad
    bias: np.ndarray         #: (n,) rad/s, gyro-y bias
    last_rate: np.ndarray    #: (n,) rad/s, last unsaturated gyro y


def cf_initial(n: int, theta0, bias0=0.0) -> CfState:
    th = np.broadcast_to(np.asarray(theta0, float), (n,)).copy()
    return CfState(th, np.broadcast_to(np.asarray(bias0, float), (n,)).copy(), np.zeros(n))


def cf_step(state: CfState, gyro_y, gyro_saturated, theta_acc, accel_ok, still, design: ComplementaryDesign):
    """Pure complementary-filter step; returns (state, (θ, θ̇, b)) in rad, rad/s, rad/s.

    gyro_y, theta_acc: (n,) rad/s, rad; gyro_saturated, accel_ok, still: (n,) bool.
    """
    d = design
    # ω = ω_y, or the last unsaturated ω_y while the gyro is at a rail
    rate = np.where(gyro_saturated, state.last_rate, gyro_y)
    # θ⁻ = θ + Δt (ω − b)
    th_p = state.theta + d.dt * (rate - state.bias)
    # e = wrap(θ_acc − θ⁻) if the accelerometer is accepted, else 0
    e = np.where(accel_ok, _wrap(theta_acc - th_p), 0.0)
    # (k_θ, k_b) = still ? (k_θs, k_bs) : (k_θm, k_bm)
    k_th = np.where(still, d.k_theta_still, d.k_theta)
    k_b = np.where(still, d.k_bias_still, d.k_bias)
    # θ = θ⁻ + k_θ e
    th = th_p + k_th * e
    # b = b − k_b e
    b = state.bias - k_b * e
    # θ̇ = ω − b
    thd = rate - b
    return CfState(th, b, rate), (th, thd, b)


# --- 2b. Kalman filter -------------------------------------------------------------------

H_GYRO = (0.0, 1.0, 1.0)    #: z_g = θ̇ + b
H_ACCEL = (1.0, 0.0, 0.0)   #: z_a = θ
H_ZERO_RATE = (0.0, 1.0, 0.0)   #: z_0 = θ̇ = 0 while the body is still (zero-rate pseudo-measurement)


@dataclass(frozen=True, eq=False)
class KalmanDesign:
    """Kalman filter on (θ rad, θ̇ rad/s, b rad/s); matrices read-only."""
    dt: float                  #: s
    F: np.ndarray              #: (3, 3) state transition
    Q: np.ndarray              #: (3, 3) process noise covariance per step (rad², rad²/s², ...)
    R_gyro: float              #: (rad/s)², gyro-y measurement variance per control sample
    R_accel_still: float       #: rad², accelerometer-tilt variance at rest (sensor noise only)
    P0: np.ndarray             #: (3, 3) initial covariance
    pitch_accel_psd: float     #: (rad/s²)²/Hz, q_θ̈
    bias_psd: float            #: rad²/s³, q_b
    gravity: float             #: m/s²
    unmodelled_accel: float = 0.0           #: m/s², σ_u0: unmodelled acceleration while moving, at |ω| = 0
    unmodelled_accel_per_rate: float = 0.0  #: m/s² per rad/s, κ: its growth with |ω|
    R_zero_rate: float = 0.0   #: (rad/s)², variance of the zero-rate update θ̇ = 0 applied while still (0: off)
    # Derived in __post_init__ (steady state of the filter with every update every step):
    R_accel: float = field(default=float("nan"), init=False)  #: rad², moving at |ω| = 0: R_still + (σ_u0/g)²
    K_ss: np.ndarray = field(default=None, init=False)        #: (3, 2) gain, columns (gyro, accel), moving
    P_ss: np.ndarray = field(default=None, init=False)        #: (3, 3) posterior covariance, moving
    P_ss_prior: np.ndarray = field(default=None, init=False)  #: (3, 3) prior covariance (DARE), moving
    bandwidth: float = field(default=float("nan"), init=False)  #: Hz, −3 dB of θ_acc → θ̂, moving
    K_ss_still: np.ndarray = field(default=None, init=False)  #: (3, 2) gain at rest, columns (gyro, accel)
    K_ss_still_zero_rate: np.ndarray = field(default=None, init=False)  #: (3,) gain of the zero-rate update at rest
    P_ss_still: np.ndarray = field(default=None, init=False)  #: (3, 3) posterior covariance at rest
    bandwidth_still: float = field(default=float("nan"), init=False)  #: Hz, −3 dB at rest

    def __post_init__(self):
        for name in ("dt", "R_gyro", "R_accel_still", "pitch_accel_psd", "bias_psd", "gravity"):
            _positive(f"KalmanDesign.{name}", getattr(self, name))
        for name in ("unmodelled_accel", "unmodelled_accel_per_rate", "R_zero_rate"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
                raise InputError(f"KalmanDesign.{name} = {val!r}: must be a finite number >= 0")
        object.__setattr__(self, "R_accel", self.R_accel_still + (self.unmodelled_accel / self.gravity) ** 2)
        for name, shape in (("F", (3, 3)), ("Q", (3, 3)), ("P0", (3, 3))):
            object.__setattr__(self, name, _ro(as_array(getattr(self, name), f"KalmanDesign.{name}", shape)))
        for suffix, r_a in (("", self.R_accel), ("_still", self.R_accel_still)):
            # at rest the zero-rate update joins the gyro and accelerometer ones (when on)
            r_0 = self.R_zero_rate if suffix else 0.0
            K, P_post, P_prior = _steady_state(self.F, self.Q, self.R_gyro, r_a, r_0)
            object.__setattr__(self, "K_ss" + suffix, _ro(K[:, :2]))
            object.__setattr__(self, "P_ss" + suffix, _ro(P_post))
            if not suffix:
                object.__setattr__(self, "P_ss_prior", _ro(P_prior))
            else:
                object.__setattr__(self, "K_ss_still_zero_rate", _ro(K[:, 2] if r_0 > 0 else np.zeros(3)))
            object.__setattr__(self, "bandwidth" + suffix, _kf_bandwidth(self.F, K, self.dt))


def _rows(r_0):
    # measurement rows (gyro, accel[, zero rate])
    return np.array([H_GYRO, H_ACCEL] + ([H_ZERO_RATE] if r_0 > 0 else []))


def _steady_state(F, Q, r_g, r_a, r_0=0.0):
    H = _rows(r_0)
    R = np.diag([r_g, r_a] + ([r_0] if r_0 > 0 else []))
    # Prior covariance of the filter: P = F P Fᵀ + Q − F P Hᵀ (H P Hᵀ + R)⁻¹ H P Fᵀ
    P = solve_discrete_are(F.T, H.T, Q, R)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(3) - K @ H
    P_post = I_KH @ P @ I_KH.T + K @ R @ K.T
    return K, P_post, P


def _kf_bandwidth(F, K, dt):
    # x_k = (I − K H) F x_{k−1} + K z_k  ⇒  θ̂/θ_acc = e₁ᵀ (I − A z⁻¹)⁻¹ K e₂
    H = _rows(1.0 if K.shape[1] == 3 else 0.0)
    A = (np.eye(3) - K @ H) @ F
    f = np.logspace(-4, math.log10(0.5 / dt), 4000)
    z = np.exp(1j * 2 * np.pi * f * dt)
    gain = np.array([abs(np.linalg.solve(np.eye(3) - A / zz, K[:, 1])[0]) for zz in z])
    below = np.nonzero(gain < gain[0] / math.sqrt(2))[0]
    return float(f[below[0]]) if below.size else float("nan")


def design_kalman(vehicle, *, imu_params: ImuParams | None = None, pitch_accel_psd: float = 10.0,
                  bias_psd: float | None = None, unmodelled_accel: float = 0.5,
                  unmodelled_accel_per_rate: float = 1.0, front_end: FrontEndDesign | None = None, initial_theta_std: float = math.radians(5.0),
                  initial_rate_std: float = 0.1, initial_bias_std: float | None = None,
                  zero_rate_std: float | None = None) -> KalmanDesign:
    """The pitch Kalman filter for ``vehicle`` from its IMU noise budget.

    R_gyro = (N_g² f_s + lsb²/12) / k for k IMU samples per control period.
    R_accel_still = (N_a² f_s / k + lsb_a²/12 / k + σ_α² |p|²) / g² at rest, where
    σ_α² = R_gyro · 2c²/((2 − c)Δt²) is the variance of the low-passed differenced gyro used by the
    compensation (0 if the front end does not compensate).  Moving, the accelerometer also sees
    the acceleration of O, which nothing here measures (the encoders would, but the wheels slip
    during tilt-up): it enters as σ_u = σ_u0 + κ |ω| (``unmodelled_accel`` m/s²,
    ``unmodelled_accel_per_rate`` m/s² per rad/s), R_a = R_accel_still + (σ_u/g)²
    (:func:`accel_variance`).  On the multibody tilt-up of the reference vehicle O accelerates at
    1.5 m/s² RMS (3.2 m/s² peak) while |ω| is 3–5 rad/s, so κ = 1 m/s² per rad/s; while
    balancing, |ω| ≈ 0.2 rad/s and σ_u0 = 0.5 m/s² lets the accelerometer hold the long-term
    pitch.  q_θ̈ (``pitch_accel_psd``, (rad/s²)²/Hz) is large so θ̇ follows the gyro
    (gain ≈ 1) rather than lagging it; q_b defaults to the IMU model's bias-drift PSD.

    The state θ̇ is the *mean* pitch rate over the last control period (what the averaged
    gyro measures), so θ_k = θ_{k−1} + Δt θ̇_k and the rate increment w_k (variance q_θ̈ Δt)
    enters through G = (Δt, 1, 0):  Q = q_θ̈ Δt G Gᵀ + diag(0, 0, q_b Δt).  With θ̇ known from
    the gyro, θ then carries only the gyro's own angle random walk.  (The continuous
    white-acceleration Q, q_θ̈[[Δt³/3, Δt²/2], [Δt²/2, Δt]], would add q_θ̈Δt³/3 of pitch
    noise per step that no gyro reading resolves — 400x the gyro's R_gyro Δt² at the default
    q_θ̈ — and so trust the accelerometer up to ≈ 1 Hz.)

    Zero-rate update (ZARU; Skog et al. 2010).  While the front end reports the body still, its
    pitch rate is zero: the pseudo-measurement z_0 = θ̇ = 0 makes the gyro reading itself the
    bias, b = ω_y − θ̇.  The accelerometer alone resolves the bias only from the drift of θ,
    σ_b ≈ √(12 R_a,still) / (T^{3/2} √f_c): 1.5 mrad/s after T = 0.6 s on the reference IMU,
    which the ≈ 3 s tilt-up integrates to 0.3°; with the zero-rate update σ_b ≈
    √((R_g + R_0)/(T f_c)) = 0.5 mrad/s.  R_0 = ``zero_rate_std``² (0 turns it off) stands for the
    rate of a motion that has begun but that the rest detector does not see yet (its deviation
    bound is 6 σ_g on the 3-axis norm): default σ_0 = 2 σ_g, R_0 = 4 R_gyro.  Measured: R_0 = R_gyro
    lets a balancing oscillation that grows out of rest pull the bias before the detector sees
    it (0.12° RMS on the synthetic balancing case, against 0.08° without the update); 4 R_gyro:
    0.10°, with the same handover errors in the closed loop; 16 R_gyro and more weaken the
    calibration (closed-loop balancing 0.08° → 0.10° RMS).
    """

    v = load_vehicle(vehicle)
    ip = imu_params if imu_params is not None else ImuParams.from_vehicle(v)
    k = imu_per_control(v)
    dt = v.control_period
    n_g, n_a = ip.scalar("gyro_noise_density"), ip.scalar("accel_noise_density")
    # R_g = (N_g² f_s + lsb_g²/12) / k
    r_g = (n_g ** 2 * ip.rate + ip.gyro_lsb ** 2 / 12) / k
    # σ_a² = (N_a² f_s + lsb_a²/12) / k  [+ σ_α² |p|² when compensating]
    var_a = (n_a ** 2 * ip.rate + ip.accel_lsb ** 2 / 12) / k
    if front_end is not None and front_end.compensate:
        c = front_end.alpha_coeff
        var_alpha = r_g * 2 * c * c / ((2 - c) * dt * dt)
        var_a += var_alpha * float(np.sum(np.square(front_end.lever_arm)))
    r_a_still = var_a / v.gravity ** 2
    if bias_psd is None:
        q_b = (ip.scalar("gyro_rate_random_walk") ** 2
               + 2 * ip.scalar("gyro_bias_instability") ** 2 / ip.scalar("gyro_bias_correlation_time"))
    else:
        q_b = _positive("bias_psd", bias_psd)
    q_acc = _positive("pitch_accel_psd", pitch_accel_psd)
    F = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    G = np.array([dt, 1.0, 0.0])
    Q = q_acc * dt * np.outer(G, G) + np.diag([0.0, 0.0, q_b * dt])
    b0 = ip.scalar("gyro_turn_on_bias") if initial_bias_std is None else float(initial_bias_std)
    P0 = np.diag([_positive("initial_theta_std", initial_theta_std) ** 2,
                  _positive("initial_rate_std", initial_rate_std) ** 2, max(b0, 1e-6) ** 2])
    if zero_rate_std is None:
        # σ_0 = 2 σ_g
        r_0 = 4.0 * r_g
    elif isinstance(zero_rate_std, (int, float)) and math.isfinite(zero_rate_std) and zero_rate_std >= 0:
        r_0 = float(zero_rate_std) ** 2
    else:
        raise InputError(f"zero_rate_std = {zero_rate_std!r}: must be a finite number >= 0 (rad/s; 0: off)")
    return KalmanDesign(dt=dt, F=F, Q=Q, R_gyro=r_g, R_accel_still=r_a_still, P0=P0, pitch_accel_psd=q_acc,
                        bias_psd=q_b, gravity=v.gravity, unmodelled_accel=float(unmodelled_accel),
                        unmodelled_accel_per_rate=float(unmodelled_accel_per_rate), R_zero_rate=r_0)


class KfState(NamedTuple):
    x: np.ndarray    #: (n, 3) (θ rad, θ̇ rad/s, b rad/s)
    P: np.ndarray    #: (n, 3, 3)


def kf_initial(n: int, design: KalmanDesign, theta0, theta_dot0=0.0, bias0=0.0) -> KfState:
    x = np.zeros((n, 3))
    x[:, 0], x[:, 1], x[:, 2] = theta0, theta_dot0, bias0
    return KfState(x, np.broadcast_to(design.P0, (n, 3, 3)).copy())


def _mv(M, v):
    """M v for a batch, (n|1, 3, 3) × (n, 3) → (n, 3), summed in a fixed order (k = 0, 1, 2).

    Written out rather than ``@``: BLAS picks its kernel by shape, so a trial's round-off would
    depend on how many trials share the batch, and the closed loop amplifies that into a different
    handover step (tests/test_batch_invariance.py).  The C step sums in the same order."""
    return M[..., 0] * v[:, None, 0] + M[..., 1] * v[:, None, 1] + M[..., 2] * v[:, None, 2]


def _mm(A, B):
    """A B for batches of 3×3 matrices (n|1, 3, 3), summed in a fixed order (see :func:`_mv`)."""
    return (A[..., :, 0, None] * B[..., None, 0, :] + A[..., :, 1, None] * B[..., None, 1, :]
            + A[..., :, 2, None] * B[..., None, 2, :])


def _scalar_update(x, P, z, h, r, ok, wrap):
    # y = z − h x
    y = z - (x[:, 0] * h[0] + x[:, 1] * h[1] + x[:, 2] * h[2])
    if wrap:
        y = _wrap(y)
    # Ph = P hᵀ ;  s = h P hᵀ + r
    Ph = P[:, :, 0] * h[0] + P[:, :, 1] * h[1] + P[:, :, 2] * h[2]
    s = Ph[:, 0] * h[0] + Ph[:, 1] * h[1] + Ph[:, 2] * h[2] + r
    # k = P hᵀ / s
    k = Ph / s[:, None]
    # x = x + k y
    xn = x + k * y[:, None]
    # P = (I − k h) P (I − k h)ᵀ + r k kᵀ   (Joseph form)
    IKH = np.eye(3)[None] - k[:, :, None] * h[None, None, :]
    Pn = _mm(_mm(IKH, P), np.swapaxes(IKH, 1, 2)) + np.reshape(r, (-1, 1, 1)) * k[:, :, None] * k[:, None, :]
    return np.where(ok[:, None], xn, x), np.where(ok[:, None, None], Pn, P)


def accel_variance(still, rate_norm, design: KalmanDesign) -> np.ndarray:
    """(n,) rad², variance of this step's accelerometer tilt (still: (n,) bool; rate_norm (n,) rad/s)."""
    d = design
    # r_a = R_a,still                                  when still
    #     = R_a,still + ((σ_u0 + κ |ω|) / g)²           otherwise
    s_u = (d.unmodelled_accel + d.unmodelled_accel_per_rate * np.asarray(rate_norm, float)) / d.gravity
    return np.where(np.asarray(still, bool), d.R_accel_still, d.R_accel_still + s_u * s_u)


def kf_step(state: KfState, gyro_y, gyro_ok, theta_acc, accel_ok, r_accel, design: KalmanDesign, still=None):
    """Pure Kalman step; returns (state, (θ, θ̇, b)).

    gyro_y, theta_acc: (n,) rad/s, rad; gyro_ok, accel_ok: (n,) bool; r_accel: (n,) rad², this
    step's accelerometer-tilt variance (:func:`accel_variance`); still: (n,) bool, the body is
    at rest (the zero-rate update runs when ``design.R_zero_rate`` > 0; None: not still).
    """
    F, Q = design.F, design.Q
    # x⁻ = F x
    x = _mv(F[None], state.x)
    # P⁻ = F P Fᵀ + Q
    P = _mm(_mm(F[None], state.P), F.T[None]) + Q[None]
    # gyro update (skipped while the gyro is saturated)
    x, P = _scalar_update(x, P, gyro_y, np.asarray(H_GYRO), design.R_gyro, np.asarray(gyro_ok, bool), False)
    # accelerometer-tilt update (skipped when rejected), variance r_a
    r_a = np.broadcast_to(np.asarray(r_accel, float), x.shape[:1])
    x, P = _scalar_update(x, P, theta_acc, np.asarray(H_ACCEL), r_a, np.asarray(accel_ok, bool), True)
    if design.R_zero_rate > 0 and still is not None:
        # zero-rate update z_0 = θ̇ = 0 while still (variance R_0)
        x, P = _scalar_update(x, P, np.zeros(x.shape[0]), np.asarray(H_ZERO_RATE), design.R_zero_rate,
                              np.asarray(still, bool), False)
    return KfState(x, P), (x[:, 0], x[:, 1], x[:, 2])


def filterpy_filter(design: KalmanDesign, x0, P0=None):
    """A ``filterpy.kalman.KalmanFilter`` with this design's F, Q, H, R (one trial, joint update).

    For single-trial use and as the reference :func:`kf_step` is tested against; R is set to the
    moving value at |ω| = 0 (pass ``R=`` to ``update`` for another step's value).
    """
    from filterpy.kalman import KalmanFilter

    kf = KalmanFilter(dim_x=3, dim_z=2)
    kf.F, kf.Q = np.array(design.F), np.array(design.Q)
    kf.H = np.array([H_GYRO, H_ACCEL])
    kf.R = np.diag([design.R_gyro, design.R_accel])
    kf.x = np.array(x0, float).reshape(3, 1)
    kf.P = np.array(design.P0 if P0 is None else P0, float)
    return kf


def kalman_filterpy_reference(design: KalmanDesign, gyro_y, gyro_ok, theta_acc, accel_ok, r_accel, x0, P0=None,
                              still=None):
    """Reference run of the same filter with filterpy's KalmanFilter, one trial at a time.

    Inputs (K, n) (the accelerometer innovation is not wrapped: keep θ away from ±π; ``still``
    adds the zero-rate row z_0 = θ̇ = 0 where true); returns (x (K, n, 3), P (K, n, 3, 3)).
    Slow; for tests.
    """
    gyro_y, theta_acc = np.asarray(gyro_y, float), np.asarray(theta_acc, float)
    K_, n = gyro_y.shape
    xs, Ps = np.empty((K_, n, 3)), np.empty((K_, n, 3, 3))
    H = np.array([H_GYRO, H_ACCEL, H_ZERO_RATE])
    zr = np.zeros((K_, n), bool) if still is None or design.R_zero_rate <= 0 else np.asarray(still, bool)
    for i in range(n):
        kf = filterpy_filter(design, x0[i], None if P0 is None else P0[i])
        for k in range(K_):
            kf.predict()
            r = np.array([design.R_gyro, r_accel[k, i], design.R_zero_rate])
            rows = [j for j, ok in enumerate((gyro_ok[k, i], accel_ok[k, i], zr[k, i])) if ok]
            if rows:
                z = np.array([gyro_y[k, i], theta_acc[k, i], 0.0])[rows]
                kf.dim_z = len(rows)   # filterpy checks z against dim_z
                kf.update(z, R=np.diag(r[rows]), H=H[rows])
            xs[k, i], Ps[k, i] = kf.x[:, 0], kf.P
    return xs, Ps


# --- 3. wheels and yaw -------------------------------------------------------------------

@dataclass(frozen=True)
class WheelDesign:
    """α–β wheel trackers and the yaw-rate complementary correction."""
    dt: float                 #: s
    counts_per_rev: int       #: encoder counts per wheel revolution
    wheel_radius: float       #: m
    half_track: float         #: m
    accel_std: float          #: rad/s², σ of the tracker's piecewise-constant wheel acceleration
    alpha: float              #: 1, tracker position gain
    beta: float               #: 1, tracker velocity gain (speed += β/Δt · residual)
    yaw_crossover: float      #: Hz
    k_yaw: float              #: 1, per-step yaw-offset gain

    def __post_init__(self):
        for name in ("dt", "wheel_radius", "half_track", "accel_std", "yaw_crossover"):
            _positive(f"WheelDesign.{name}", getattr(self, name))
        for name in ("alpha", "beta", "k_yaw"):
            if not 0 < getattr(self, name) < 2:
                raise InputError(f"WheelDesign.{name} = {getattr(self, name)!r}: must be in (0, 2)")

    @property
    def count_to_rad(self) -> float:
        """rad per count."""
        return 2 * math.pi / self.counts_per_rev


def alpha_beta_gains(dt: float, accel_std: float, meas_std: float) -> tuple[float, float]:
    """Steady-state (α, β) of the constant-velocity Kalman filter with piecewise-constant
    acceleration (σ_a, rad/s²) and measurement noise σ_m (rad), from the discrete Riccati equation."""
    from filterpy.common import Q_discrete_white_noise

    F = np.array([[1.0, dt], [0.0, 1.0]])
    H = np.array([[1.0, 0.0]])
    Q = Q_discrete_white_noise(dim=2, dt=dt, var=accel_std ** 2)
    P = solve_discrete_are(F.T, H.T, Q, np.array([[meas_std ** 2]]))
    K = P @ H.T / (P[0, 0] + meas_std ** 2)
    return float(K[0, 0]), float(K[1, 0] * dt)


def design_wheels(vehicle, *, accel_std: float = 50.0, yaw_crossover: float = 0.2) -> WheelDesign:
    """Wheel trackers for quantisation noise q²/12 (q = 2π/cpr) and wheel acceleration σ (rad/s²)."""
    v = load_vehicle(vehicle)
    dt = v.control_period
    q = 2 * math.pi / v.encoders.counts_per_rev
    a, b = alpha_beta_gains(dt, _positive("accel_std", accel_std), q / math.sqrt(12))
    return WheelDesign(dt=dt, counts_per_rev=v.encoders.counts_per_rev, wheel_radius=v.wheels.radius,
                       half_track=v.wheels.half_track, accel_std=float(accel_std), alpha=a, beta=b,
                       yaw_crossover=_positive("yaw_crossover", yaw_crossover),
                       k_yaw=_lowpass_coeff(yaw_crossover, dt))


class WheelState(NamedTuple):
    angle: np.ndarray     #: (n, 3) rad: left, right (relative to the chassis), rolling angle θ + mean
    speed: np.ndarray     #: (n, 3) rad/s
    primed: np.ndarray    #: (n,) bool


def wheel_initial(n: int) -> WheelState:
    return WheelState(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n, bool))


def wheel_measurement(counts, theta, design: WheelDesign) -> np.ndarray:
    """(n, 3) tracker inputs: wheel angles m_L, m_R (rad) and the rolling angle θ + (m_L + m_R)/2."""
    # m = counts · 2π / cpr
    m = np.asarray(counts, float) * design.count_to_rad
    # φ = θ + (m_L + m_R)/2 : wheel rotation relative to the ground, travel = r φ
    return np.concatenate([m, (theta + 0.5 * (m[:, 0] + m[:, 1]))[:, None]], axis=1)


def wheel_step(state: WheelState, m, design: WheelDesign):
    """Pure α–β step on every column of ``m`` (n, c) rad; returns (state, speeds (n, c) rad/s)."""
    d = design
    m = np.asarray(m, float)
    # first sample: a = m, w = 0
    a0 = np.where(state.primed[:, None], state.angle, m)
    # a⁻ = a + Δt w
    a_p = a0 + d.dt * state.speed
    # e = m − a⁻
    e = m - a_p
    # a = a⁻ + α e ;  w = w + (β/Δt) e
    a = a_p + d.alpha * e
    w = state.speed + (d.beta / d.dt) * e
    return WheelState(a, w, np.ones_like(state.primed)), w


def yaw_step(offset, gyro, theta, wheel_speeds, design: WheelDesign):
    """Pure yaw-rate step; returns (offset, Ω̂) in rad/s."""
    d = design
    # Ω_g = −sinθ ω_x + cosθ ω_z
    om_g = -np.sin(theta) * gyro[:, 0] + np.cos(theta) * gyro[:, 2]
    # Ω_e = r (ω_R − ω_L) / (2d)
    om_e = d.wheel_radius * (wheel_speeds[:, 1] - wheel_speeds[:, 0]) / (2 * d.half_track)
    # c = c + k_Ω ((Ω_g − Ω_e) − c)
    offset = offset + d.k_yaw * ((om_g - om_e) - offset)
    # Ω̂ = Ω_g − c
    return offset, om_g - offset


# --- the whole estimator -----------------------------------------------------------------

TiltDesign = Union[ComplementaryDesign, KalmanDesign]


@dataclass(frozen=True)
class EstimatorDesign:
    """Front end + tilt filter (complementary or Kalman) + wheel/yaw estimation."""
    front_end: FrontEndDesign
    tilt: TiltDesign
    wheels: WheelDesign
    name: str = ""

    def __post_init__(self):
        if not isinstance(self.tilt, (ComplementaryDesign, KalmanDesign)):
            raise InputError(f"EstimatorDesign.tilt: expected ComplementaryDesign or KalmanDesign, "
                             f"got {type(self.tilt).__name__}")
        dts = {self.front_end.dt, self.tilt.dt, self.wheels.dt}
        if len(dts) != 1:
            raise InputError(f"EstimatorDesign: blocks disagree on the control period {sorted(dts)}")


class TiltFilter(enum.Enum):
    COMPLEMENTARY = "complementary"
    KALMAN = "kalman"


def design_estimator(vehicle, *, tilt: TiltFilter = TiltFilter.KALMAN, compensate: bool = True,
                     reject: bool = True, encoder_accel: bool = False, front_end_options: dict | None = None,
                     tilt_options: dict | None = None, wheel_options: dict | None = None) -> EstimatorDesign:
    """Convenience: the default design of every block for ``vehicle``."""
    v = load_vehicle(vehicle)
    fe = design_front_end(v, compensate=compensate, reject=reject, encoder_accel=encoder_accel,
                          **(front_end_options or {}))
    if not isinstance(tilt, TiltFilter):
        raise InputError(f"tilt: expected a TiltFilter, got {tilt!r}")
    if tilt is TiltFilter.KALMAN:
        td = design_kalman(v, front_end=fe, **(tilt_options or {}))
    else:
        td = design_complementary(v, **(tilt_options or {}))
    label = (f"{'KF' if tilt is TiltFilter.KALMAN else 'CF'}"
             f"{', comp' if compensate else ', raw'}{' + enc a_O' if encoder_accel else ''}"
             f"{', reject' if reject else ''}")
    return EstimatorDesign(fe, td, design_wheels(v, **(wheel_options or {})), name=label)


class Estimate(NamedTuple):
    """Estimator output for n trials."""
    theta: np.ndarray           #: (n,) rad
    theta_dot: np.ndarray       #: (n,) rad/s
    gyro_bias: np.ndarray       #: (n,) rad/s, gyro-y bias
    yaw_rate: np.ndarray        #: (n,) rad/s
    wheel_speeds: np.ndarray    #: (n, 2) rad/s, relative to the chassis (left, right)
    forward_speed: np.ndarray   #: (n,) m/s, r φ̇, φ = θ + mean wheel angle (rolling)
    theta_accel: np.ndarray     #: (n,) rad, accelerometer tilt used this step
    accel_rejected: np.ndarray  #: (n,) bool, accelerometer not used this step
    gyro_saturated: np.ndarray  #: (n,) bool, some gyro axis at a rail during the period
    still: np.ndarray           #: (n,) bool, the front end's rest detector (accelerometer trusted)


class EstimatorState(NamedTuple):
    front: FrontEndState
    tilt: Union[CfState, KfState]
    wheels: WheelState
    yaw_offset: np.ndarray        #: (n,) rad/s
    gyro_pitch: np.ndarray        #: (n,) rad, ∫(ω_y − b) dt since reset (rolling-angle input)
    primed: np.ndarray            #: (n,) bool; False: initialise θ from the first accelerometer tilt
    n_accel_rejected: np.ndarray  #: (n,) int, steps with the accelerometer rejected (fallbacks)
    n_gyro_saturated: np.ndarray  #: (n,) int, steps with a saturated gyro (fallbacks)


def estimator_initial(design: EstimatorDesign, n: int, *, theta0=None, bias0=0.0) -> EstimatorState:
    """Initial state; ``theta0`` None takes θ from the first accelerometer tilt."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"n: must be a positive integer, got {n!r}")
    th = 0.0 if theta0 is None else as_array(np.broadcast_to(theta0, (n,)), "theta0", (n,))
    if isinstance(design.tilt, KalmanDesign):
        tilt = kf_initial(n, design.tilt, th, 0.0, bias0)
    else:
        tilt = cf_initial(n, th, bias0)
    primed = np.full(n, theta0 is not None)
    zi = np.zeros(n, np.int64)
    return EstimatorState(front_end_initial(n), tilt, wheel_initial(n), np.zeros(n), np.zeros(n), primed, zi,
                          zi.copy())


def _tilt_prior(tilt):
    if isinstance(tilt, KfState):
        return tilt.x[:, 0], tilt.x[:, 2]
    return tilt.theta, tilt.bias


def _set_theta(tilt, primed, theta):
    if isinstance(tilt, KfState):
        x = tilt.x.copy()
        x[:, 0] = np.where(primed, x[:, 0], theta)
        return KfState(x, tilt.P)
    return tilt._replace(theta=np.where(primed, tilt.theta, theta))


def estimator_step(state: EstimatorState, sample: ControlSample, design: EstimatorDesign):
    """Pure estimator step; returns (state, :class:`Estimate`)."""
    d = design
    theta_post, bias_prior = _tilt_prior(state.tilt)
    gyro = np.asarray(sample.gyro, float)
    # gyro corrected with the current y-bias estimate (x, z biases are not estimated)
    gyro_c = gyro - np.stack([np.zeros_like(bias_prior), bias_prior, np.zeros_like(bias_prior)], axis=1)
    # θ⁻ = θ + Δt (ω_y − b): pitch at this sample's time, for the direction of a_O
    theta_prior = theta_post + d.wheels.dt * gyro_c[:, 1]
    # θ_g = θ_g + Δt (ω_y − b): gyro-only pitch for the rolling angle.  Not the filter's θ: its
    # accelerometer corrections, differentiated twice into a_O, would feed back into θ_acc.
    theta_gyro = state.gyro_pitch + d.wheels.dt * gyro_c[:, 1]
    wheels, speeds = wheel_step(state.wheels, wheel_measurement(sample.counts, theta_gyro, d.wheels), d.wheels)
    ws = speeds[:, :2]
    # v = r φ̇ (rolling without slip)
    v_hat = d.wheels.wheel_radius * speeds[:, 2]
    gsat = np.asarray(sample.gyro_saturated, bool)
    front, tm = front_end_step(state.front, gyro_c, np.asarray(sample.accel, float), v_hat, theta_prior,
                               sample.accel_saturated, gsat, d.front_end)
    tilt = _set_theta(state.tilt, state.primed, tm.theta)
    if isinstance(d.tilt, KalmanDesign):
        r_a = accel_variance(tm.still, tm.rate_norm, d.tilt)
        tilt, (th, thd, b) = kf_step(tilt, gyro[:, 1], ~gsat, tm.theta, ~tm.rejected, r_a, d.tilt, tm.still)
    else:
        tilt, (th, thd, b) = cf_step(tilt, gyro[:, 1], gsat, tm.theta, ~tm.rejected, tm.still, d.tilt)
    offset, yaw = yaw_step(state.yaw_offset, gyro, th, ws, d.wheels)
    new = EstimatorState(front, tilt, wheels, offset, theta_gyro, np.ones_like(state.primed),
                         state.n_accel_rejected + tm.rejected, state.n_gyro_saturated + gsat)
    return new, Estimate(th, thd, b, yaw, ws, v_hat, tm.theta, tm.rejected, gsat, tm.still)


class Estimator:
    """Stateful wrapper: ``reset(n, theta0=None, bias0=0)`` then ``step(sample) -> Estimate``."""

    def __init__(self, design: EstimatorDesign):
        self.design = design
        self.state: EstimatorState | None = None

    def reset(self, n: int, *, theta0=None, bias0=0.0) -> None:
        self.state = estimator_initial(self.design, n, theta0=theta0, bias0=bias0)

    def step(self, sample: ControlSample) -> Estimate:
        if self.state is None:
            raise InputError("Estimator.step: call reset(n) first")
        n = self.state.primed.shape[0]
        sample = ControlSample(as_array(sample.gyro, "sample.gyro", (n, 3)),
                               as_array(sample.accel, "sample.accel", (n, 3)),
                               np.asarray(sample.gyro_saturated, bool), np.asarray(sample.accel_saturated, bool),
                               np.asarray(sample.counts, np.int64))
        self.state, est = estimator_step(self.state, sample, self.design)
        return est

    @property
    def fallbacks(self) -> dict:
        """Per-trial counts of steps run without the accelerometer or with a saturated gyro."""
        return {"accel_rejected": self.state.n_accel_rejected.copy(),
                "gyro_saturated": self.state.n_gyro_saturated.copy()}


# --- export ------------------------------------------------------------------------------

def export_coefficients(design: EstimatorDesign) -> dict:
    """Every constant the per-step equations use, as name -> (value, unit), for a C header.

    Booleans are exported as 0/1, counts as integers; matrices element by element (row, column).
    """
    fe, w = design.front_end, design.wheels
    out = {
        "dt": (fe.dt, "s"), "gravity": (fe.gravity, "m/s^2"),
        "lever_arm_x": (fe.lever_arm[0], "m"), "lever_arm_y": (fe.lever_arm[1], "m"),
        "lever_arm_z": (fe.lever_arm[2], "m"),
        "compensate": (int(fe.compensate), "bool"), "encoder_accel": (int(fe.encoder_accel), "bool"),
        "reject": (int(fe.reject), "bool"), "reject_threshold": (fe.reject_threshold, "m/s^2"),
        "alpha_lpf": (fe.alpha_coeff, "1"), "fwd_accel_lpf": (fe.accel_coeff, "1"),
        "still_rate": (fe.still_rate, "rad/s"), "still_accel": (fe.still_accel, "m/s^2"),
        "still_rate_dev": (fe.still_rate_dev, "rad/s"), "still_accel_dev": (fe.still_accel_dev, "m/s^2"),
        "still_mean_lpf": (fe.still_mean_coeff, "1"), "still_steps": (fe.still_steps, "steps"),
        "still_mean_cap": (fe.still_mean_cap, "steps"),
        "wheel_radius": (w.wheel_radius, "m"), "half_track": (w.half_track, "m"),
        "count_to_rad": (w.count_to_rad, "rad"), "wheel_alpha": (w.alpha, "1"), "wheel_beta": (w.beta, "1"),
        "k_yaw": (w.k_yaw, "1"),
    }
    t = design.tilt
    if isinstance(t, ComplementaryDesign):
        out.update(cf_k_theta=(t.k_theta, "1"), cf_k_bias=(t.k_bias, "rad/s per rad"),
                   cf_k_theta_still=(t.k_theta_still, "1"), cf_k_bias_still=(t.k_bias_still, "rad/s per rad"))
    else:
        out.update(kf_R_gyro=(t.R_gyro, "(rad/s)^2"), kf_R_accel_still=(t.R_accel_still, "rad^2"),
                   kf_sigma_u0=(t.unmodelled_accel, "m/s^2"), kf_kappa=(t.unmodelled_accel_per_rate, "m/s^2 per rad/s"),
                   kf_gravity=(t.gravity, "m/s^2"), kf_R_zero_rate=(t.R_zero_rate, "(rad/s)^2"))
        units = ("rad", "rad/s", "rad/s")
        for i in range(3):
            for j in range(3):
                u = f"{units[i]}*{units[j]}"
                out[f"kf_F{i}{j}"] = (float(t.F[i, j]), "1" if i == j else ("s" if (i, j) == (0, 1) else "1"))
                out[f"kf_Q{i}{j}"] = (float(t.Q[i, j]), u)
                out[f"kf_P0{i}{j}"] = (float(t.P0[i, j]), u)
                out[f"kf_Pss{i}{j}"] = (float(t.P_ss[i, j]), u)
            for j, nm in enumerate(("gyro", "accel")):
                out[f"kf_Kss_{nm}{i}"] = (float(t.K_ss[i, j]), f"{units[i]} per {('rad/s', 'rad')[j]}")
                out[f"kf_Kss_still_{nm}{i}"] = (float(t.K_ss_still[i, j]), f"{units[i]} per {('rad/s', 'rad')[j]}")
        out["kf_bandwidth"] = (t.bandwidth, "Hz")
        out["kf_bandwidth_still"] = (t.bandwidth_still, "Hz")
    return out


# --- evaluation over a sensor record -----------------------------------------------------

class EstimateRecord(NamedTuple):
    """Estimator output over a :class:`plants.sensors.SensorRecord`: each :class:`Estimate` field
    with leading axes (K steps, n trials)."""
    theta: np.ndarray
    theta_dot: np.ndarray
    gyro_bias: np.ndarray
    yaw_rate: np.ndarray
    wheel_speeds: np.ndarray
    forward_speed: np.ndarray
    theta_accel: np.ndarray
    accel_rejected: np.ndarray
    gyro_saturated: np.ndarray
    still: np.ndarray


_BOOL_FIELDS = ("accel_rejected", "gyro_saturated", "still")


def run_estimator(design: EstimatorDesign, record: SensorRecord, *, theta0=None, bias0=0.0) -> EstimateRecord:
    """Run the estimator over every control sample of ``record`` (preallocated outputs)."""
    K, n = record.gyro.shape[:2]
    out = EstimateRecord(*(np.empty((K, n, 2) if f == "wheel_speeds" else (K, n),
                                    dtype=bool if f in _BOOL_FIELDS else float)
                           for f in EstimateRecord._fields))
    st = estimator_initial(design, n, theta0=theta0, bias0=bias0)
    for k in range(K):
        st, e = estimator_step(st, record.sample(k), design)
        for name, arr in zip(Estimate._fields, e):
            getattr(out, name)[k] = arr
    return out


class PitchErrorStats(NamedTuple):
    """Pitch error θ̂ − θ over a window of a record, all trials pooled (degrees for the table)."""
    rms_deg: float
    max_deg: float
    rms_per_trial_deg: np.ndarray   #: (n,)
    steps: int                      #: control steps in the window


def pitch_error(estimate: EstimateRecord, record: SensorRecord, window, *, accel_only: bool = False) -> PitchErrorStats:
    """RMS and max |θ̂ − θ| over control instants t with window[0] < t ≤ window[1] (s).

    ``accel_only`` scores the accelerometer tilt θ_acc instead of the filter's θ̂ (what a filter
    that trusted the accelerometer blindly would report).
    """
    lo, hi = float(window[0]), float(window[1])
    m = (record.t > lo) & (record.t <= hi)
    if not m.any():
        raise InputError(f"window = ({lo}, {hi}) s: no control instant of the record falls in it")
    est = estimate.theta_accel if accel_only else estimate.theta
    e = _wrap(est[m] - record.x[m, None, THETA])
    return PitchErrorStats(float(np.degrees(np.sqrt(np.mean(e * e)))), float(np.degrees(np.max(np.abs(e)))),
                           np.degrees(np.sqrt(np.mean(e * e, axis=0))), int(m.sum()))
