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
   a_O ≈ v̇ (cosθ, 0, sinθ) with v = r(θ̇ + (ω_L + ω_R)/2) (rolling without slip).
   It then rejects the sample when | |f_c| − g | > threshold, or when the
   accelerometer clipped.  Note: for a horizontal a_O, |f| − g ≈ |a_O|²/2g is
   second order, so the magnitude test cannot see the accelerations of balancing.

2. Tilt filters.  (a) Complementary filter (:func:`cf_step`), second order with
   a bias integrator (Mahony-style PI on the accelerometer tilt error):

       θ⁻ = θ + Δt (ω_y − b),  e = θ_acc − θ⁻,  θ = θ⁻ + k_θ e,  b = b − k_b e

   k_θ = 2ζω_c Δt, k_b = ω_c² Δt, so θ(s) = [(2ζω_c s + ω_c²) θ_acc + s² θ_gyro]/(s² + 2ζω_c s + ω_c²).
   (b) Kalman filter (:func:`kf_step`) on x = (θ, θ̇, b): constant-rate model with
   white angular acceleration (PSD q_θ̈) and random-walk bias (PSD q_b);
   measurements z_g = θ̇ + b (gyro y, R_g) and z_a = θ_acc (R_a), applied as
   sequential scalar updates with the Joseph form (identical to filterpy's joint
   update for diagonal R; tested).  A saturated gyro skips the gyro update, a
   rejected accelerometer skips the accel update.

3. Wheels and yaw (:func:`wheel_step`, :func:`yaw_step`).  Each wheel angle is
   tracked by a steady-state α–β filter on the encoder counts (piecewise-constant
   acceleration model; gains from the discrete Riccati equation, equal to
   Kalata's closed form, tested).  Yaw rate: Ω_g = −sinθ ω_x + cosθ ω_z from the
   gyro, its slowly varying offset (x/z gyro bias) removed by a first-order
   complementary correction toward the encoder yaw rate Ω_e = r(ω_R − ω_L)/(2d).

References: W. Higgins, "A comparison of complementary and Kalman filtering",
IEEE Trans. AES 11(3), 1975; R. Mahony et al., IEEE TAC 53(5), 2008; P. Kalata,
"The tracking index", IEEE Trans. AES 20(2), 1984; R. Labbe, filterpy.
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields
from typing import NamedTuple, Union

import numpy as np
from scipy.linalg import solve_discrete_are

from plants.checks import InputError, as_array
from plants.reduced import composite_inertias
from plants.sensors import ControlSample, ImuParams, SensorRecord, imu_per_control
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

    def __post_init__(self):
        for name in ("dt", "gravity", "wheel_radius", "reject_threshold", "alpha_cutoff", "accel_cutoff"):
            _positive(f"FrontEndDesign.{name}", getattr(self, name))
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
                     accel_cutoff: float = 10.0) -> FrontEndDesign:
    """Front end for ``vehicle``: thresholds in m/s², cut-offs in Hz."""
    v = load_vehicle(vehicle)
    dt = v.control_period
    return FrontEndDesign(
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


def front_end_initial(n: int) -> FrontEndState:
    z3, z = np.zeros((n, 3)), np.zeros(n)
    return FrontEndState(z3, z3.copy(), z, z.copy(), np.zeros(n, bool))


class TiltMeasurement(NamedTuple):
    theta: np.ndarray          #: (n,) rad, accelerometer pitch θ_acc (after compensation if on)
    force: np.ndarray          #: (n, 3) m/s², the (compensated) specific force used
    magnitude_error: np.ndarray  #: (n,) m/s², |f_c| − g
    rejected: np.ndarray       #: (n,) bool


def front_end_step(state: FrontEndState, gyro, accel, forward_speed, theta_prior, accel_saturated,
                   design: FrontEndDesign):
    """Pure front-end step.  gyro: (n, 3) bias-corrected rad/s; accel (n, 3) m/s²;
    forward_speed, theta_prior (n,) m/s, rad; accel_saturated (n,) bool."""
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
    rejected = np.asarray(accel_saturated, bool).copy()
    if d.reject:
        rejected |= np.abs(mag_err) > d.reject_threshold
    new = FrontEndState(gyro.copy(), alpha, np.asarray(forward_speed, float).copy(), fwd, np.ones_like(primed))
    return new, TiltMeasurement(theta, f, mag_err, rejected)


# --- 2a. complementary filter ------------------------------------------------------------

@dataclass(frozen=True)
class ComplementaryDesign:
    """Second-order complementary filter with gyro-bias integrator."""
    dt: float            #: s
    crossover: float     #: Hz, natural frequency f_c of the accel/gyro split
    damping: float       #: 1, ζ
    k_theta: float       #: 1, per-step tilt correction gain 2ζω_cΔt
    k_bias: float        #: rad/s per rad, per-step bias gain ω_c²Δt

    def __post_init__(self):
        for name in ("dt", "crossover", "damping", "k_theta", "k_bias"):
            _positive(f"ComplementaryDesign.{name}", getattr(self, name))
        if self.k_theta >= 1:
            raise InputError(f"ComplementaryDesign.k_theta = {self.k_theta}: must be < 1 (crossover too high)")


def design_complementary(vehicle, *, crossover: float = 0.1, damping: float = 1.0) -> ComplementaryDesign:
    """k_θ = 2ζω_cΔt, k_b = ω_c²Δt with ω_c = 2π·crossover (Hz)."""
    v = load_vehicle(vehicle)
    dt = v.control_period
    wc = 2 * math.pi * _positive("crossover", crossover)
    z = _positive("damping", damping)
    return ComplementaryDesign(dt=dt, crossover=float(crossover), damping=z, k_theta=2 * z * wc * dt,
                               k_bias=wc * wc * dt)


class CfState(NamedTuple):
    theta: np.ndarray        #: (n,) rad
    bias: np.ndarray         #: (n,) rad/s, gyro-y bias
    last_rate: np.ndarray    #: (n,) rad/s, last unsaturated gyro y


def cf_initial(n: int, theta0, bias0=0.0) -> CfState:
    th = np.broadcast_to(np.asarray(theta0, float), (n,)).copy()
    return CfState(th, np.broadcast_to(np.asarray(bias0, float), (n,)).copy(), np.zeros(n))


def cf_step(state: CfState, gyro_y, gyro_saturated, theta_acc, accel_ok, design: ComplementaryDesign):
    """Pure complementary-filter step; returns (state, (θ, θ̇, b)) in rad, rad/s, rad/s."""
    d = design
    # ω = ω_y, or the last unsaturated ω_y while the gyro is at a rail
    rate = np.where(gyro_saturated, state.last_rate, gyro_y)
    # θ⁻ = θ + Δt (ω − b)
    th_p = state.theta + d.dt * (rate - state.bias)
    # e = wrap(θ_acc − θ⁻) if the accelerometer is accepted, else 0
    e = np.where(accel_ok, _wrap(theta_acc - th_p), 0.0)
    # θ = θ⁻ + k_θ e
    th = th_p + d.k_theta * e
    # b = b − k_b e
    b = state.bias - d.k_bias * e
    # θ̇ = ω − b
    thd = rate - b
    return CfState(th, b, rate), (th, thd, b)


# --- 2b. Kalman filter -------------------------------------------------------------------

H_GYRO = (0.0, 1.0, 1.0)    #: z_g = θ̇ + b
H_ACCEL = (1.0, 0.0, 0.0)   #: z_a = θ


@dataclass(frozen=True, eq=False)
class KalmanDesign:
    """Kalman filter on (θ rad, θ̇ rad/s, b rad/s); matrices read-only."""
    dt: float                  #: s
    F: np.ndarray              #: (3, 3) state transition
    Q: np.ndarray              #: (3, 3) process noise covariance per step (rad², rad²/s², ...)
    R_gyro: float              #: (rad/s)², gyro-y measurement variance per control sample
    R_accel: float             #: rad², accelerometer-tilt measurement variance
    P0: np.ndarray             #: (3, 3) initial covariance
    pitch_accel_psd: float     #: (rad/s²)²/Hz, q_θ̈
    bias_psd: float            #: rad²/s³, q_b
    K_ss: np.ndarray = field(default=None)   #: (3, 2) steady-state gain, columns (gyro, accel)
    P_ss: np.ndarray = field(default=None)   #: (3, 3) steady-state posterior covariance
    P_ss_prior: np.ndarray = field(default=None)  #: (3, 3) steady-state prior covariance
    bandwidth: float = field(default=float("nan"))  #: Hz, −3 dB frequency of θ_acc → θ̂ (steady state)

    def __post_init__(self):
        for name in ("dt", "R_gyro", "R_accel", "pitch_accel_psd", "bias_psd"):
            _positive(f"KalmanDesign.{name}", getattr(self, name))
        for name, shape in (("F", (3, 3)), ("Q", (3, 3)), ("P0", (3, 3))):
            object.__setattr__(self, name, _ro(as_array(getattr(self, name), f"KalmanDesign.{name}", shape)))
        if self.K_ss is None:
            K, P_post, P_prior = _steady_state(self.F, self.Q, self.R_gyro, self.R_accel)
            object.__setattr__(self, "K_ss", _ro(K))
            object.__setattr__(self, "P_ss", _ro(P_post))
            object.__setattr__(self, "P_ss_prior", _ro(P_prior))
            object.__setattr__(self, "bandwidth", _kf_bandwidth(self.F, K, self.dt))


def _steady_state(F, Q, r_g, r_a):
    H = np.array([H_GYRO, H_ACCEL])
    R = np.diag([r_g, r_a])
    # Prior covariance of the filter: P = F P Fᵀ + Q − F P Hᵀ (H P Hᵀ + R)⁻¹ H P Fᵀ
    P = solve_discrete_are(F.T, H.T, Q, R)
    S = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S)
    I_KH = np.eye(3) - K @ H
    P_post = I_KH @ P @ I_KH.T + K @ R @ K.T
    return K, P_post, P


def _kf_bandwidth(F, K, dt):
    # x_k = (I − K H) F x_{k−1} + K z_k  ⇒  θ̂/θ_acc = e₁ᵀ (I − A z⁻¹)⁻¹ K e₂
    H = np.array([H_GYRO, H_ACCEL])
    A = (np.eye(3) - K @ H) @ F
    f = np.logspace(-4, math.log10(0.5 / dt), 4000)
    z = np.exp(1j * 2 * np.pi * f * dt)
    gain = np.array([abs(np.linalg.solve(np.eye(3) - A / zz, K[:, 1])[0]) for zz in z])
    below = np.nonzero(gain < gain[0] / math.sqrt(2))[0]
    return float(f[below[0]]) if below.size else float("nan")


def design_kalman(vehicle, *, imu_params: ImuParams | None = None, pitch_accel_psd: float = 10.0,
                  bias_psd: float | None = None, unmodelled_accel: float = 0.0,
                  front_end: FrontEndDesign | None = None, initial_theta_std: float = math.radians(5.0),
                  initial_rate_std: float = 0.1, initial_bias_std: float | None = None) -> KalmanDesign:
    """The pitch Kalman filter for ``vehicle`` from its IMU noise budget.

    R_gyro = (N_g² f_s + lsb²/12) / k for k IMU samples per control period.
    R_accel = (N_a² f_s / k + σ_α² |p|² + σ_u²) / g², where σ_α² = R_gyro · 2c²/((2 − c)Δt²) is the
    variance of the low-passed differenced gyro used by the compensation (0 if the front end does
    not compensate) and σ_u = ``unmodelled_accel`` (m/s²) stands for accelerations nothing
    compensates (a_O).  q_θ̈ (``pitch_accel_psd``, (rad/s²)²/Hz) is large so θ̇ follows the gyro
    (gain ≈ 1) rather than lagging it; q_b defaults to the IMU model's bias-drift PSD.

    The state θ̇ is the *mean* pitch rate over the last control period (what the averaged
    gyro measures), so θ_k = θ_{k−1} + Δt θ̇_k and the rate increment w_k (variance q_θ̈ Δt)
    enters through G = (Δt, 1, 0):  Q = q_θ̈ Δt G Gᵀ + diag(0, 0, q_b Δt).  With θ̇ known from
    the gyro, θ then carries only the gyro's own angle random walk.  (The continuous
    white-acceleration Q, q_θ̈[[Δt³/3, Δt²/2], [Δt²/2, Δt]], would add q_θ̈Δt³/3 of pitch
    noise per step that no gyro reading resolves — 400x the gyro's R_gyro Δt² at the default
    q_θ̈ — and so trust the accelerometer up to ≈ 1 Hz.)
    """

    v = load_vehicle(vehicle)
    ip = imu_params if imu_params is not None else ImuParams.from_vehicle(v)
    k = imu_per_control(v)
    dt = v.control_period
    r_g = (ip.gyro_sample_std ** 2 + ip.gyro_lsb ** 2 / 12) / k
    var_a = ip.accel_sample_std ** 2 / k + ip.accel_lsb ** 2 / 12 / k + float(unmodelled_accel) ** 2
    if front_end is not None and front_end.compensate:
        c = front_end.alpha_coeff
        var_alpha = r_g * 2 * c * c / ((2 - c) * dt * dt)
        var_a += var_alpha * float(np.sum(np.square(front_end.lever_arm)))
    r_a = var_a / v.gravity ** 2
    q_b = ip.gyro_bias_psd if bias_psd is None else _positive("bias_psd", bias_psd)
    q_acc = _positive("pitch_accel_psd", pitch_accel_psd)
    F = np.array([[1.0, dt, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    G = np.array([dt, 1.0, 0.0])
    Q = q_acc * dt * np.outer(G, G) + np.diag([0.0, 0.0, q_b * dt])
    b0 = ip.gyro_turn_on_bias if initial_bias_std is None else float(initial_bias_std)
    P0 = np.diag([initial_theta_std ** 2, initial_rate_std ** 2, max(b0, 1e-6) ** 2])
    return KalmanDesign(dt=dt, F=F, Q=Q, R_gyro=r_g, R_accel=r_a, P0=P0, pitch_accel_psd=q_acc, bias_psd=q_b)


class KfState(NamedTuple):
    x: np.ndarray    #: (n, 3) (θ rad, θ̇ rad/s, b rad/s)
    P: np.ndarray    #: (n, 3, 3)


def kf_initial(n: int, design: KalmanDesign, theta0, theta_dot0=0.0, bias0=0.0) -> KfState:
    x = np.zeros((n, 3))
    x[:, 0], x[:, 1], x[:, 2] = theta0, theta_dot0, bias0
    return KfState(x, np.broadcast_to(design.P0, (n, 3, 3)).copy())


def _scalar_update(x, P, z, h, r, ok, wrap):
    # y = z − h x
    y = z - x @ h
    if wrap:
        y = _wrap(y)
    # Ph = P hᵀ ;  s = h P hᵀ + r
    Ph = P @ h
    s = Ph @ h + r
    # k = P hᵀ / s
    k = Ph / s[:, None]
    # x = x + k y
    xn = x + k * y[:, None]
    # P = (I − k h) P (I − k h)ᵀ + r k kᵀ   (Joseph form)
    IKH = np.eye(3)[None] - k[:, :, None] * h[None, None, :]
    Pn = IKH @ P @ np.swapaxes(IKH, 1, 2) + r * k[:, :, None] * k[:, None, :]
    return np.where(ok[:, None], xn, x), np.where(ok[:, None, None], Pn, P)


def kf_step(state: KfState, gyro_y, gyro_ok, theta_acc, accel_ok, design: KalmanDesign):
    """Pure Kalman step; returns (state, (θ, θ̇, b))."""
    F, Q = design.F, design.Q
    # x⁻ = F x
    x = state.x @ F.T
    # P⁻ = F P Fᵀ + Q
    P = F[None] @ state.P @ F.T[None] + Q[None]
    # gyro update (skipped while the gyro is saturated)
    x, P = _scalar_update(x, P, gyro_y, np.asarray(H_GYRO), design.R_gyro, np.asarray(gyro_ok, bool), False)
    # accelerometer-tilt update (skipped when rejected)
    x, P = _scalar_update(x, P, theta_acc, np.asarray(H_ACCEL), design.R_accel, np.asarray(accel_ok, bool), True)
    return KfState(x, P), (x[:, 0], x[:, 1], x[:, 2])


def kalman_filterpy_reference(design: KalmanDesign, gyro_y, gyro_ok, theta_acc, accel_ok, x0, P0=None):
    """Reference run of the same filter with filterpy's KalmanFilter, one trial at a time.

    Inputs (K, n); returns (x (K, n, 3), P (K, n, 3, 3)).  Slow; for tests.
    """
    from filterpy.kalman import KalmanFilter

    gyro_y, theta_acc = np.asarray(gyro_y, float), np.asarray(theta_acc, float)
    K_, n = gyro_y.shape
    xs, Ps = np.empty((K_, n, 3)), np.empty((K_, n, 3, 3))
    H = np.array([H_GYRO, H_ACCEL])
    r = np.array([design.R_gyro, design.R_accel])
    for i in range(n):
        kf = KalmanFilter(dim_x=3, dim_z=2)
        kf.F, kf.Q = np.array(design.F), np.array(design.Q)
        kf.x = np.array(x0[i], float).reshape(3, 1)
        kf.P = np.array(design.P0 if P0 is None else P0[i], float)
        for k in range(K_):
            kf.predict()
            rows = [j for j, ok in enumerate((gyro_ok[k, i], accel_ok[k, i])) if ok]
            if rows:
                z = np.array([gyro_y[k, i], theta_acc[k, i]])[rows]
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
    accel_rejected: np.ndarray  #: (n,) bool
    gyro_saturated: np.ndarray  #: (n,) bool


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
    front, tm = front_end_step(state.front, gyro_c, np.asarray(sample.accel, float), v_hat, theta_prior,
                               sample.accel_saturated, d.front_end)
    tilt = _set_theta(state.tilt, state.primed, tm.theta)
    gsat = np.asarray(sample.gyro_saturated, bool)
    if isinstance(d.tilt, KalmanDesign):
        tilt, (th, thd, b) = kf_step(tilt, gyro[:, 1], ~gsat, tm.theta, ~tm.rejected, d.tilt)
    else:
        tilt, (th, thd, b) = cf_step(tilt, gyro[:, 1], gsat, tm.theta, ~tm.rejected, d.tilt)
    offset, yaw = yaw_step(state.yaw_offset, gyro, th, ws, d.wheels)
    new = EstimatorState(front, tilt, wheels, offset, theta_gyro, np.ones_like(state.primed),
                         state.n_accel_rejected + tm.rejected, state.n_gyro_saturated + gsat)
    return new, Estimate(th, thd, b, yaw, ws, v_hat, tm.theta, tm.rejected, gsat)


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
    """Every constant the per-step equations use, as name -> (value, unit), for a C header."""
    fe, w = design.front_end, design.wheels
    out = {
        "dt": (fe.dt, "s"), "gravity": (fe.gravity, "m/s^2"),
        "lever_arm_x": (fe.lever_arm[0], "m"), "lever_arm_y": (fe.lever_arm[1], "m"),
        "lever_arm_z": (fe.lever_arm[2], "m"),
        "compensate": (int(fe.compensate), "bool"), "encoder_accel": (int(fe.encoder_accel), "bool"),
        "reject": (int(fe.reject), "bool"), "reject_threshold": (fe.reject_threshold, "m/s^2"),
        "alpha_lpf": (fe.alpha_coeff, "1"), "fwd_accel_lpf": (fe.accel_coeff, "1"),
        "wheel_radius": (w.wheel_radius, "m"), "half_track": (w.half_track, "m"),
        "count_to_rad": (w.count_to_rad, "rad"), "wheel_alpha": (w.alpha, "1"), "wheel_beta": (w.beta, "1"),
        "k_yaw": (w.k_yaw, "1"),
    }
    t = design.tilt
    if isinstance(t, ComplementaryDesign):
        out.update(cf_k_theta=(t.k_theta, "1"), cf_k_bias=(t.k_bias, "rad/s per rad"))
    else:
        out.update(kf_R_gyro=(t.R_gyro, "(rad/s)^2"), kf_R_accel=(t.R_accel, "rad^2"))
        for i in range(3):
            for j in range(3):
                out[f"kf_Q{i}{j}"] = (float(t.Q[i, j]), "SI")
                out[f"kf_P0{i}{j}"] = (float(t.P0[i, j]), "SI")
                out[f"kf_Pss{i}{j}"] = (float(t.P_ss[i, j]), "SI")
            for j, nm in enumerate(("gyro", "accel")):
                out[f"kf_Kss_{nm}{i}"] = (float(t.K_ss[i, j]), "SI")
        out["kf_bandwidth"] = (t.bandwidth, "Hz")
    return out


# --- evaluation over a sensor record -----------------------------------------------------

class EstimateRecord(NamedTuple):
    """Estimator output over a :class:`plants.sensors.SensorRecord` (leading axes K steps, n trials)."""
    theta: np.ndarray
    theta_dot: np.ndarray
    gyro_bias: np.ndarray
    yaw_rate: np.ndarray
    wheel_speeds: np.ndarray
    forward_speed: np.ndarray
    theta_accel: np.ndarray
    accel_rejected: np.ndarray
    gyro_saturated: np.ndarray


def run_estimator(design: EstimatorDesign, record: SensorRecord, *, theta0=None, bias0=0.0) -> EstimateRecord:
    """Run the estimator over every control sample of ``record``."""
    K, n = record.gyro.shape[:2]
    out = EstimateRecord(*(np.empty((K, n, 2) if f == "wheel_speeds" else
                                    (K, n), dtype=bool if f in ("accel_rejected", "gyro_saturated") else float)
                           for f in EstimateRecord._fields))
    st = estimator_initial(design, n, theta0=theta0, bias0=bias0)
    for k in range(K):
        st, e = estimator_step(st, record.sample(k), design)
        for name, arr in zip(Estimate._fields, e):
            getattr(out, name)[k] = arr
    return out
