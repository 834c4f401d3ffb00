"""The tilt-up law: spin the flywheel up, then yaw the body so that gyroscopic precession lifts it.

Frames and signs: plants/state.py (θ = 0 upright, +π/2 lying on the front face; Ω = ψ̇ > 0 turns
the right wheel forward, ω_R − ω_L = 2dΩ/r).  Everything is batched over trials (leading axis n).

Pitch model used for shaping (physics notes; eq. 22 plus the O-holding moment r m h Ω²):

    J θ̈ = sinθ (m g h − H Ω + c Ω² cosθ),     H = I'₁ ω_f,   c = ΔI + r m h,   J = I₂ + I'₀

Ω is the *actuator* of the pitch: the law asks for the pitch acceleration of a rate-limited,
critically damped approach to a target angle θ_t near the upright (much as energy control swings up
a pendulum, it arrives slowly instead of swinging through the upright at several rad/s):

    e = θ − θ_t,   θ̇_ref = −θ̇_max tanh(ω_n e / θ̇_max),   a = −k_v (θ̇ − θ̇_ref) − k_i ∫(θ̇ − θ̇_ref) dt

with k_v = 3ω_n, so that near the target (θ̇_ref = −ω_n e) the loop is
s³ + k_v s² + (k_v ω_n + k_i) s + k_i ω_n (with ω_n = 2 rad/s and k_i = 12 s⁻²: poles −1.36 and
−2.32 ± 3.51j rad/s).  k_i is set by the hull, not by the approach: a body resting on its hull does
not move until H Ω exceeds its m g h, so the only thing that finds an m g h above the design value is the
integral, which ramps while the body is held (rate error θ̇_max) at J k_i θ̇_max of lift moment per second.
With k_i = ω_n² = 4 s⁻² that was 5 % of m g h per second and the integral's bound made up 9.6 % of m g h;
every trial of the 300-trial default campaign with a body more than 9.6 % heavier (m g h; up to +14 %
there) sat on its hull until the tilt-up timed out or handed over late.  Now the bound is a
fraction f_mgh of m g h (∫ ≤ f_mgh m g h / (J k_i)) and the ramp is 15.6 % of m g h per second.  The rise rate is capped because a rising flywheel takes yaw momentum,
d/dt(H cosθ) = −H sinθ θ̇, which the wheels must supply: θ̇_max = f · M_z,max / H with
M_z,max = 2 τ_grip d / r the largest yaw moment the wheels can put on the floor and f a budget fraction
(the rest is left for the yaw servo).  The integral of the rate error removes the droop left by a
model error in m g h (a heavier body, the drift-damping torque), which otherwise stalls the approach
tens of degrees short of the upright; it stays near zero while the rise tracks θ̇_ref (so it does not
wind up over the long initial error), integrates only while Ω_c is inside its limits, and is clamped.  The yaw-rate command is slew-limited, |dΩ_c/dt| ≤ α.

The law solves the pitch model for the yaw rate that gives it (the smaller root, so Ω stays on the
lifting branch H Ω > m g h):

    c cosθ Ω² − H Ω + (m g h − J a / sinθ) = 0

clamped to the usable window [0, Ω_max] (Ω_max from the friction and motor limits,
plants.reduced.yaw_rate_window) and with |sinθ| floored at sin θ_floor, where the lift authority
vanishes.  The rise-rate cap is sized on the grip the floor offers, τ_grip = f_μ μ (m_tot g / 2) r per wheel
(nominal friction; the fraction f_μ covers the friction the firmware does not know and the lateral
force that holds O): M_z,max = 2 τ_grip d / r.  A rise that demands more yaw moment than the grip
slips a wheel, loses the yaw mid-rise and falls through the upright (seen in Monte Carlo trials
with μ = 0.6 before this cap; the cap then was sized on the motor torque limit).
The yaw rate is servoed by the differential wheel torque τ_d = (τ_R − τ_L)/2 with a PI
loop on the yaw error plus the feed-forward of the yaw moment that the rising flywheel takes:

    M_z = J_z(θ) (k_Ω e + k_i ∫e) + d/dt(H cosθ) + J_z'(θ) θ̇ Ω,    τ_d = r M_z / (2 d)

with J_z(θ) = J_lying sin²θ + J_upright cos²θ the yaw inertia about the vertical through O and
e = Ω_c − Ω.  (d/dt(H cosθ) = −H sinθ θ̇ at constant ω_f: as the body rises the flywheel's
vertical momentum grows and the ground must supply it.)  The common-mode torque τ_c damps the drift
of O (τ_c = −k_v v), and the flywheel motor holds ω_f at the nominal speed (a proportional speed
servo at its torque limit).  Motor commands (τ_L, τ_R, τ_f) = (τ_c − τ_d, τ_c + τ_d, τ_f), clipped
to the motor torque limits; the unclipped command is returned as well.

The pure step is :func:`tiltup_step` (state = the yaw-error integral); :class:`TiltupLaw` is the
stateful wrapper with the common ``reset``/``step`` protocol.

Feed-forward (optional, Python only).  A solved trajectory of controllers/trajectory.py
(``optimise_tiltup``), sampled at the control period by :func:`feedforward_from_trajectory` into a
:class:`TiltupFeedforward` (θ_r, θ̇_r, θ̈_r, Ω_r, v_r, ω_f,r, u_r on τ_k = kΔt), is followed while
τ = time since TILT_UP began (``TiltupState.clock``; the supervisor zeroes it on entering TILT_UP)
is within its duration T_ff, and the body lies on the reference's side.  The optimiser drives the
pitch with the common-mode wheel torque as much as with the yaw (in the time optimum of the
reference vehicle θ̈_r and the pitch model above differ by up to ≈ 40 rad/s² during the rise, and
its final 25 ms brake θ̇ from −2.1 to +0.5 rad/s mostly with the wheels), so the torques themselves are
fed forward and the law closes its loops on the deviations from the reference:

    θ̇_ref = θ̇_r − θ̇_max tanh(ω_n (θ − θ_r)/θ̇_max),   a = θ̈_r − k_v (θ̇ − θ̇_ref) − k_i ∫(θ̇ − θ̇_ref) dt
    ρ = θ̈_r − f(θ_r, Ω_r, ω_f,r),   f(θ, Ω, ω_f) = sinθ (m g h − H Ω + c Ω² cosθ) / J
    Ω* solves f(θ, Ω*, ω_f) = a − ρ   (the smaller root, as above; on the reference Ω* = Ω_r)

ρ is what the torque feed-forward and the hull add to the pitch model, so the pitch model only maps
the tracking correction a − θ̈_r to a yaw-rate correction.  Ω* is clamped to [−Ω_max, Ω_max] (the
optimum brakes its rise with a negative yaw) and the slew limit acts on the deviation Ω_c − Ω_r.  Then

    M_z = J_z (k_Ω e + k_i ∫e) + g(x) − g(x_r),   g = −H sinθ θ̇ + J_z'(θ) θ̇ Ω,   e = Ω_c − Ω
    τ_d = τ_d,r + r M_z / (2d),   τ_c = τ_c,r − k_drift (v − v_r) + k_θ (θ − θ_r) + k_v (v − v_r) + k_θ̇ (θ̇ − θ̇_r)
    τ_f = τ_f,r + k_f (ω_f,r − ω_f)

with τ_c,r = (τ_L,r + τ_R,r)/2, τ_d,r = (τ_R,r − τ_L,r)/2.  The common-mode tracking gain
(k_θ, k_v, k_θ̇) does the tracking near the upright, where the yaw has lost its lift authority
(sinθ → 0) and the wheels have ≈ 200 rad/s² of pitch acceleration per N m: verification.system.trajectory_feedforward takes
the balance LQR's common-mode row at Ω = 0 (reference: 5.9 N m/rad, 1.07 N m s/m, 0.56 N m s/rad).
Without it the time optimum of the reference vehicle, tracked through Ω alone, fell through the
upright in the last 50 ms.  After the reference (τ > T_ff), and for a body on the other side, the law
is the shaped approach to θ_t above (the same equations, evaluated in another order, so equal to
rounding, not bit for bit).  Without a feed-forward (``ff=None``) :func:`tiltup_step` runs the
default law's code unchanged, bit for bit, and that is the law the C firmware step
(controllers/c/) mirrors: the feed-forward is not exported (the export builds from a
verification.system.ControllerDesign, which holds no feed-forward) and must not be taken for a
firmware feature.  A trajectory ending outside the verified handover set (the optimiser's default
final set, θ ≤ 10° with |θ̇| ≤ 0.5 rad/s and |v| ≤ 0.5 m/s, gives V ≈ 8 ρ at its corner) leaves the
catch to the shaped approach; optimise to θ ≤ θ_t with small θ̇ and v instead (README).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from plants import state as S
from plants.checks import InputError
from plants.reduced import composite_inertias, yaw_rate_window
from plants.vehicle import load_vehicle

__all__ = ["TiltupSettings", "TiltupParams", "design_tiltup", "TiltupState", "tiltup_step", "TiltupLaw",
           "flywheel_servo", "TiltupFeedforward", "feedforward_from_trajectory", "check_feedforward",
           "lift_yaw_rate", "pitch_model", "FEEDFORWARD_FLYWHEEL_TOLERANCE"]


class TiltupError(InputError):
    """Invalid tilt-up settings."""


def _finite_positive(name, value, *, allow_zero=False):
    ok = isinstance(value, (int, float)) and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        raise TiltupError(f"TiltupSettings.{name} = {value!r}: must be a finite number {'>= 0' if allow_zero else '> 0'}")


@dataclass(frozen=True)
class TiltupSettings:
    """Tuning of the tilt-up law (SI units)."""
    target_angle: float = math.radians(5.0)     #: rad, θ_t the approach aims at (inside the handover set)
    natural_frequency: float = 2.0              #: rad/s, ω_n of the shaped pitch approach (θ̇_ref slope; k_v = 3ω_n)
    pitch_integral_gain: float = 12.0           #: 1/s², k_i of the pitch-rate integral (module docstring)
    rise_budget: float = 0.5                    #: f: fraction of the wheels' yaw moment the rise may take
    grip_fraction: float = 0.6                  #: f_μ: share of the nominal friction the wheel torques may use
    mgh_uncertainty: float = 0.35               #: f_mgh: share of m g h the pitch integral may make up (its bound)
    yaw_slew: float = 20.0                      #: rad/s², α: slew limit of the yaw-rate command
    sin_floor_angle: float = math.radians(3.0)  #: rad, |sinθ| floor where the gyroscopic lift vanishes
    yaw_bandwidth: float = 20.0                 #: rad/s, k_Ω of the yaw-rate servo
    yaw_integral_limit: float = 0.5             #: rad, anti-windup bound of ∫e dt
    yaw_rate_margin: float = 0.9                #: Ω_max = margin × upper end of the usable window
    drift_gain: float = 0.5                     #: N m per m/s, common-mode damping of O's drift
    flywheel_gain: float = 0.05                 #: N m per rad/s, flywheel speed servo

    def __post_init__(self):
        for name in ("target_angle", "natural_frequency", "pitch_integral_gain", "rise_budget", "grip_fraction",
                     "mgh_uncertainty", "yaw_slew",
                     "sin_floor_angle", "yaw_bandwidth",
                     "yaw_integral_limit", "flywheel_gain"):
            _finite_positive(name, getattr(self, name))
        _finite_positive("drift_gain", self.drift_gain, allow_zero=True)
        if not 0 < self.yaw_rate_margin <= 1:
            raise TiltupError(f"TiltupSettings.yaw_rate_margin = {self.yaw_rate_margin!r}: must be in (0, 1]")
        if not self.target_angle < math.radians(10.0):
            raise TiltupError(f"TiltupSettings.target_angle = {self.target_angle!r} rad: must be below the 10° switch")


@dataclass(frozen=True)
class TiltupParams:
    """Constants of the law for one vehicle (every number the firmware needs, SI)."""
    J: float                    #: kg m², pitch inertia about the axle, I₂ + I'₀
    mgh: float                  #: N m, m g h
    c: float                    #: kg m², ΔI + r m h (yaw centrifugal + O-holding coefficient)
    I_fly: float                #: kg m², I'₁, flywheel axial inertia
    J_yaw_lying: float          #: kg m², yaw inertia about the vertical through O when lying
    J_yaw_upright: float        #: kg m², yaw inertia about the vertical through O when upright
    r_over_2d: float            #: 1, wheel radius / track width (τ_d = r M_z / 2d)
    k_e: float                  #: 1/s, ω_n (θ̇_ref slope)
    kd: float                   #: 1/s, k_v = 3ω_n
    ki: float                   #: 1/s², k_i of the pitch-rate integral
    rise_rate_max: float        #: rad/s, θ̇_max
    pitch_integral_limit: float  #: rad, f_mgh m g h / (J k_i)
    yaw_slew: float             #: rad/s²
    target_angle: float         #: rad
    sin_floor: float            #: 1
    yaw_rate_max: float         #: rad/s, Ω_max
    k_yaw: float                #: 1/s
    k_yaw_i: float              #: 1/s², k_Ω²/4 (critically damped PI)
    yaw_integral_limit: float   #: rad
    drift_gain: float           #: N m s/m
    wheel_grip: float           #: N m, τ_grip: wheel torque the floor takes without slipping (sizes θ̇_max)
    flywheel_gain: float        #: N m s/rad
    flywheel_speed: float       #: rad/s, nominal ω_f
    torque_limit: np.ndarray    #: (3,) N m, (left, right, flywheel)
    dt: float                   #: s, control period


def design_tiltup(vehicle, settings: TiltupSettings = TiltupSettings()) -> TiltupParams:
    """Constants of the law from the vehicle file (composite inertias about O, usable yaw window)."""
    v = load_vehicle(vehicle)
    ci = composite_inertias(v)
    w = v.wheels
    J_up = ci.I3 + ci.I1p + 2 * (w.transverse_inertia + w.mass * w.half_track ** 2)
    win = yaw_rate_window(v)
    # A vehicle without a usable window (it cannot lift off) still gets a law: it yaws at the
    # upper limit and the supervisor reports that it never arrives.
    hi = win.hi if win.hi is not None and math.isfinite(win.hi) else min(win.limits.values())
    w = settings.natural_frequency
    # τ_grip = min(τ_w,max, f_μ μ (m_tot g / 2) r);  θ̇_max = f M_z,max / H,  M_z,max = 2 τ_grip d / r
    grip = min(v.motors.wheel.torque_limit,
               settings.grip_fraction * v.ground.friction * v.total_mass * v.gravity / 2 * ci.r)
    mz_max = 2 * grip * ci.d / ci.r
    rise = settings.rise_budget * mz_max / (ci.I1p * v.flywheel.nominal_speed)
    return TiltupParams(J=ci.J, mgh=ci.mh * ci.g, c=ci.dI + ci.r * ci.mh, I_fly=ci.I1p,
                        J_yaw_lying=ci.J_yaw_lying, J_yaw_upright=J_up, r_over_2d=ci.r / (2 * ci.d),
                        k_e=w, kd=3 * w, ki=settings.pitch_integral_gain, rise_rate_max=rise,
                        # ∫ ≤ f_mgh m g h / (J k_i): the integral's lift moment J k_i ∫ stays within f_mgh m g h
                        pitch_integral_limit=settings.mgh_uncertainty * ci.mh * ci.g / (ci.J * settings.pitch_integral_gain),
                        yaw_slew=settings.yaw_slew, target_angle=settings.target_angle,
                        sin_floor=math.sin(settings.sin_floor_angle),
                        yaw_rate_max=settings.yaw_rate_margin * hi, k_yaw=settings.yaw_bandwidth,
                        k_yaw_i=settings.yaw_bandwidth ** 2 / 4, yaw_integral_limit=settings.yaw_integral_limit,
                        drift_gain=settings.drift_gain, wheel_grip=grip, flywheel_gain=settings.flywheel_gain,
                        flywheel_speed=v.flywheel.nominal_speed,
                        torque_limit=np.array([v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit]),
                        dt=v.control_period)


def flywheel_servo(flywheel_speed, p: TiltupParams) -> np.ndarray:
    """τ_f = clip(k_f (ω_f* − ω_f), ±τ_f,max): spin-up and speed hold (n,)."""
    return np.clip(p.flywheel_gain * (p.flywheel_speed - flywheel_speed), -p.torque_limit[2], p.torque_limit[2])


class TiltupState(NamedTuple):
    yaw_integral: np.ndarray    #: (n,) rad, ∫(Ω_c − Ω) dt
    pitch_integral: np.ndarray  #: (n,) rad, ∫(θ̇ − θ̇_ref) dt
    yaw_rate_ref: np.ndarray    #: (n,) rad/s, the slew-limited Ω_c of the previous step
    #: (n,) s, τ: time since TILT_UP began (the supervisor zeroes it on entry; the step adds Δt).
    #: Only the feed-forward reads it; None (a state built without it) is allowed without a feed-forward.
    clock: np.ndarray | None = None


class TiltupOutput(NamedTuple):
    command: np.ndarray         #: (n, 3) N m, clipped to the motor limits
    unclipped: np.ndarray       #: (n, 3) N m
    yaw_rate_command: np.ndarray  #: (n,) rad/s, Ω_c


def pitch_error(theta, p: TiltupParams) -> np.ndarray:
    """e = θ − θ_t, with θ_t on the side the body lies on (rad)."""
    return theta - np.where(theta >= 0, 1.0, -1.0) * p.target_angle


def rate_reference(theta, p: TiltupParams) -> np.ndarray:
    """θ̇_ref = −θ̇_max tanh(ω_n e / θ̇_max) (rad/s)."""
    return -p.rise_rate_max * np.tanh(p.k_e * pitch_error(theta, p) / p.rise_rate_max)


def yaw_rate_command(theta, theta_dot, pitch_integral, flywheel_speed, p: TiltupParams) -> np.ndarray:
    """Ω_c (n,) that gives the shaped pitch acceleration (module docstring), unclamped."""
    # a = −k_v (θ̇ − θ̇_ref) − k_i ∫(θ̇ − θ̇_ref)
    a = -p.kd * (theta_dot - rate_reference(theta, p)) - p.ki * pitch_integral
    return lift_yaw_rate(theta, a, flywheel_speed, p)


def lift_yaw_rate(theta, a, flywheel_speed, p: TiltupParams) -> np.ndarray:
    """Ω (n,) on the lifting branch with sinθ (m g h − H Ω + c Ω² cosθ) = J a (|sinθ| floored), unclamped."""
    H = p.I_fly * flywheel_speed
    side = np.where(theta >= 0, 1.0, -1.0)
    sn = side * np.maximum(np.abs(np.sin(theta)), p.sin_floor)
    # c cosθ Ω² − H Ω + M = 0,  M = m g h − J a / sinθ
    M = p.mgh - p.J * a / sn
    cc = p.c * np.cos(theta)
    disc = H * H - 4 * cc * M
    small = np.abs(cc) < 1e-12
    safe_cc = np.where(small, 1.0, cc)
    # Smaller root (H − √disc)/(2 c cosθ), written as 2M/(H + √disc) to stay finite as c cosθ → 0;
    # with no real root the lift is at its maximum, Ω = H/(2 c cosθ).
    with np.errstate(divide="ignore", invalid="ignore"):    # H = 0 before spin-up: unused there (np.where)
        root = 2 * M / (H + np.sqrt(np.maximum(disc, 0.0)))
    om = np.where(disc >= 0, root, H / (2 * safe_cc))
    return np.where(small, M / np.maximum(H, 1e-12), om)


def tiltup_step(state: TiltupState, theta, theta_dot, yaw_rate, forward_speed, flywheel_speed, p: TiltupParams,
                ff: "TiltupFeedforward | None" = None):
    """Pure step of the law: ``(state, TiltupOutput)`` from the estimated state (each (n,), SI).

    ``ff``: an optional :class:`TiltupFeedforward` that the law follows while τ = ``state.clock`` is
    inside it (module docstring, "Feed-forward"); None is the default law, unchanged.
    """
    if ff is not None:
        return _tiltup_step_ff(state, theta, theta_dot, yaw_rate, forward_speed, flywheel_speed, p, ff)
    om_raw = yaw_rate_command(theta, theta_dot, state.pitch_integral, flywheel_speed, p)
    om_sat = np.clip(om_raw, 0.0, p.yaw_rate_max)
    # Ω_c = Ω_c,prev + clip(Ω* − Ω_c,prev, ±α Δt)
    om_c = state.yaw_rate_ref + np.clip(om_sat - state.yaw_rate_ref, -p.yaw_slew * p.dt, p.yaw_slew * p.dt)
    # ∫(θ̇ − θ̇_ref) ← clip(∫ + (θ̇ − θ̇_ref) Δt, ±limit), only while Ω_c is not limited
    free = (om_raw == om_c) | ((np.abs(om_raw - om_c) < p.yaw_slew * p.dt) & (om_raw == om_sat))
    pint = np.clip(state.pitch_integral + np.where(free, (theta_dot - rate_reference(theta, p)) * p.dt, 0.0),
                   -p.pitch_integral_limit, p.pitch_integral_limit)
    e = om_c - yaw_rate
    # ∫e ← clip(∫e + e Δt, ±limit)   (anti-windup)
    integ = np.clip(state.yaw_integral + e * p.dt, -p.yaw_integral_limit, p.yaw_integral_limit)
    s, c = np.sin(theta), np.cos(theta)
    # J_z(θ) = J_lying sin²θ + J_upright cos²θ
    Jz = p.J_yaw_lying * s * s + p.J_yaw_upright * c * c
    dJz = 2 * s * c * (p.J_yaw_lying - p.J_yaw_upright)
    H = p.I_fly * flywheel_speed
    # M_z = J_z (k_Ω e + k_i ∫e) − H sinθ θ̇ + J_z' θ̇ Ω
    Mz = Jz * (p.k_yaw * e + p.k_yaw_i * integ) - H * s * theta_dot + dJz * theta_dot * yaw_rate
    # τ_d = r M_z / (2d);  τ_c = −k_v v
    td = p.r_over_2d * Mz
    tc = -p.drift_gain * forward_speed
    tf = p.flywheel_gain * (p.flywheel_speed - flywheel_speed)
    raw = np.stack([tc - td, tc + td, tf], axis=1)
    cmd = np.clip(raw, -p.torque_limit, p.torque_limit)
    clock = None if state.clock is None else state.clock + p.dt
    return TiltupState(integ, pint, om_c, clock), TiltupOutput(cmd, raw, om_c)


class TiltupLaw:
    """Stateful wrapper of :func:`tiltup_step` with ``reset(n)`` / ``step(...)``.

    ``feedforward``: an optional :class:`TiltupFeedforward` (checked against ``params`` by
    :func:`check_feedforward`); None is the default law.
    """

    def __init__(self, params: TiltupParams, feedforward: "TiltupFeedforward | None" = None):
        if feedforward is not None:
            check_feedforward(feedforward, params)
        self.params = params
        self.feedforward = feedforward
        self.state: TiltupState | None = None

    def reset(self, n: int) -> None:
        self.state = TiltupState(np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n))

    def step(self, theta, theta_dot, yaw_rate, forward_speed, flywheel_speed) -> TiltupOutput:
        if self.state is None:
            raise InputError("TiltupLaw.step: call reset(n) first")
        self.state, out = tiltup_step(self.state, theta, theta_dot, yaw_rate, forward_speed, flywheel_speed,
                                      self.params, self.feedforward)
        return out


# ---------------------------------------------------------------------------------------------
# Feed-forward of an optimised trajectory (Python only: not in the C export)
# ---------------------------------------------------------------------------------------------

#: the trajectory's flywheel speed at its start may differ from the law's nominal by this fraction
FEEDFORWARD_FLYWHEEL_TOLERANCE = 0.05

_FF_ARRAYS = ("theta", "theta_dot", "theta_ddot", "yaw_rate", "forward_speed", "flywheel_speed", "torque")


def _finite_number(value) -> bool:
    return not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)


@dataclass(frozen=True, eq=False)
class TiltupFeedforward:
    """An optimised tilt-up sampled on the law's grid τ_k = k Δt, k = 0 … K−1 (τ from TILT_UP's start).

    Built by :func:`feedforward_from_trajectory`; the arrays are read-only copies.  The state
    quantities are the trajectory's nodes linearly interpolated, θ̈_r the slope of that θ̇_r on the
    interval that holds τ_k, the torques held on their interval (zero-order hold), all as
    ``TiltupTrajectory.reference`` gives them.
    """
    vehicle: str                 #: the vehicle the trajectory was optimised for (its name)
    objective: str               #: the trajectory's objective ("time" or "energy")
    dt: float                    #: s, Δt of the grid (the law's control period)
    theta: np.ndarray            #: (K,) rad, θ_r
    theta_dot: np.ndarray        #: (K,) rad/s, θ̇_r
    theta_ddot: np.ndarray       #: (K,) rad/s², θ̈_r
    yaw_rate: np.ndarray         #: (K,) rad/s, Ω_r
    forward_speed: np.ndarray    #: (K,) m/s, v_r
    flywheel_speed: np.ndarray   #: (K,) rad/s, ω_f,r
    torque: np.ndarray           #: (K, 3) N m, u_r = (τ_L, τ_R, τ_f)
    #: (3,) common-mode tracking gain (k_θ N m/rad, k_v N m s/m, k_θ̇ N m s/rad) on (θ − θ_r, v − v_r, θ̇ − θ̇_r)
    gain: np.ndarray = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if not isinstance(self.vehicle, str) or not isinstance(self.objective, str):
            raise TiltupError(f"TiltupFeedforward.vehicle, objective = {self.vehicle!r}, {self.objective!r}: "
                              "must be strings")
        if not (_finite_number(self.dt) and self.dt > 0):
            raise TiltupError(f"TiltupFeedforward.dt = {self.dt!r}: must be a finite number > 0 s")
        K = None
        for name in _FF_ARRAYS + ("gain",):
            try:
                a = np.array(getattr(self, name), dtype=float)      # a copy: the caller's array stays theirs
            except (TypeError, ValueError):
                raise TiltupError(f"TiltupFeedforward.{name}: must be an array of numbers") from None
            if name == "theta" and a.ndim == 1:
                K = a.shape[0]
            want = (3,) if name == "gain" else (K, 3) if name == "torque" else (K,)
            if K is None or K < 2 or a.shape != want:
                raise TiltupError(f"TiltupFeedforward.{name}: shape {a.shape}: must be "
                                  f"{want if K is not None and K >= 2 else '(K,), K >= 2'}")
            if not np.all(np.isfinite(a)):
                raise TiltupError(f"TiltupFeedforward.{name}: contains NaN or inf")
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if not (np.all(self.theta > 0) or np.all(self.theta < 0)):
            raise TiltupError("TiltupFeedforward.theta: must stay on one side of the upright (one sign, never 0)")

    @property
    def samples(self) -> int:
        """K, the number of grid points."""
        return int(self.theta.shape[0])

    @property
    def duration(self) -> float:
        """s, T_ff = (K − 1) Δt, τ of the last grid point."""
        return (self.samples - 1) * self.dt


def feedforward_from_trajectory(traj, dt: float, *, gain=(0.0, 0.0, 0.0),
                                vehicle: str | None = None) -> TiltupFeedforward:
    """Sample a solved ``controllers.trajectory.TiltupTrajectory`` on τ_k = k Δt, 0 ≤ τ_k ≤ T.

    ``gain``: the common-mode tracking gain (k_θ, k_v, k_θ̇) (module docstring, "Feed-forward";
    verification.system.trajectory_feedforward takes it from the balance LQR).  Refuses
    (TiltupError) a trajectory that did not solve and, when ``vehicle`` (a name) is given, one
    optimised for another vehicle.  The flywheel-speed check needs the law's constants:
    :func:`check_feedforward` (TiltupLaw does it).
    """
    if not getattr(traj, "success", False):
        raise TiltupError(f"trajectory of {getattr(traj, 'vehicle', '?')}: status {getattr(traj, 'status', '?')}: "
                          "not solved, no feed-forward")
    if not (_finite_number(dt) and dt > 0):
        raise TiltupError(f"feedforward_from_trajectory: dt = {dt!r}: must be a finite number > 0 s")
    if vehicle is not None and traj.vehicle != vehicle:
        raise TiltupError(f"trajectory: vehicle = {traj.vehicle!r}: optimised for another vehicle than {vehicle!r}")
    T = float(traj.t[-1])
    K = int(math.floor(T / dt + 1e-9)) + 1
    if K < 2:
        raise TiltupError(f"trajectory: duration {T!r} s: shorter than one control period {dt!r} s")
    tau = np.arange(K) * dt
    x, u = traj.reference(tau)
    # θ̈_r: slope of the linearly interpolated θ̇_r on the interval [t_j, t_{j+1}) that holds τ_k
    t, thd = np.asarray(traj.t, float), np.asarray(traj.x, float)[:, S.THETA_DOT]
    j = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, len(t) - 2)
    thdd = (thd[j + 1] - thd[j]) / (t[j + 1] - t[j])
    return TiltupFeedforward(vehicle=traj.vehicle, objective=str(traj.objective), dt=float(dt),
                             theta=x[:, S.THETA], theta_dot=x[:, S.THETA_DOT], theta_ddot=thdd,
                             yaw_rate=x[:, S.YAW_RATE], forward_speed=x[:, S.V],
                             flywheel_speed=x[:, S.FW_SPEED], torque=u, gain=gain)


def check_feedforward(ff: TiltupFeedforward, p: TiltupParams, vehicle: str | None = None) -> None:
    """Refuse (TiltupError) a feed-forward that does not fit the law ``p`` (and the vehicle name, if given)."""
    if not isinstance(ff, TiltupFeedforward):
        raise TiltupError(f"feedforward: expected a TiltupFeedforward, got {type(ff).__name__}")
    if vehicle is not None and ff.vehicle != vehicle:
        raise TiltupError(f"feedforward: vehicle = {ff.vehicle!r}: optimised for another vehicle than {vehicle!r}")
    if ff.dt != p.dt:
        raise TiltupError(f"feedforward: dt = {ff.dt!r} s: the law's control period is {p.dt!r} s")
    wf0 = float(ff.flywheel_speed[0])
    if abs(wf0 - p.flywheel_speed) > FEEDFORWARD_FLYWHEEL_TOLERANCE * p.flywheel_speed:
        raise TiltupError(f"feedforward: flywheel speed at the start = {wf0:.6g} rad/s: differs from the law's "
                          f"nominal {p.flywheel_speed:.6g} rad/s by more than "
                          f"{100 * FEEDFORWARD_FLYWHEEL_TOLERANCE:g} %")


def pitch_model(theta, yaw_rate, flywheel_speed, p: TiltupParams) -> np.ndarray:
    """θ̈ (rad/s²) of the law's pitch model, J θ̈ = sinθ (m g h − H Ω + c Ω² cosθ), H = I'₁ ω_f."""
    return np.sin(theta) * (p.mgh - p.I_fly * flywheel_speed * yaw_rate + p.c * yaw_rate ** 2 * np.cos(theta)) / p.J


def _gyro_moment(theta, theta_dot, yaw_rate, flywheel_speed, p: TiltupParams) -> np.ndarray:
    """g(x) = −H sinθ θ̇ + J_z'(θ) θ̇ Ω (N m): the yaw moment that the pitching body and flywheel take."""
    s, c = np.sin(theta), np.cos(theta)
    return (-p.I_fly * flywheel_speed * s * theta_dot
            + 2 * s * c * (p.J_yaw_lying - p.J_yaw_upright) * theta_dot * yaw_rate)


def _tiltup_step_ff(state: TiltupState, theta, theta_dot, yaw_rate, forward_speed, flywheel_speed,
                    p: TiltupParams, ff: TiltupFeedforward):
    """The step with a feed-forward (module docstring, "Feed-forward"); the shaped approach where it is off."""
    if state.clock is None:
        raise InputError("tiltup_step: the feed-forward needs state.clock (time since TILT_UP began)")
    K = ff.samples
    # k = round(τ/Δt): the clock accumulates Δt, so rounding recovers the grid index
    k = np.floor(state.clock / ff.dt + 0.5).astype(np.int64)
    kc = np.clip(k, 0, K - 1)
    th_r, thd_r, thdd_r = ff.theta[kc], ff.theta_dot[kc], ff.theta_ddot[kc]
    om_r, wf_r, v_r, u_r = ff.yaw_rate[kc], ff.flywheel_speed[kc], ff.forward_speed[kc], ff.torque[kc]
    om_r_prev = ff.yaw_rate[np.maximum(kc - 1, 0)]
    # on while 0 ≤ τ ≤ T_ff and the body is on the reference's side (the other side gets the shaped approach)
    on = (k >= 0) & (k < K) & (theta * th_r > 0)

    # θ̇_ref = θ̇_r − θ̇_max tanh(ω_n (θ − θ_r)/θ̇_max)   (off: the shaped approach to θ_t, θ̇_r = 0)
    e = np.where(on, theta - th_r, pitch_error(theta, p))
    rate_ref = np.where(on, thd_r, 0.0) - p.rise_rate_max * np.tanh(p.k_e * e / p.rise_rate_max)
    # a = θ̈_r − k_v (θ̇ − θ̇_ref) − k_i ∫(θ̇ − θ̇_ref)
    a = np.where(on, thdd_r, 0.0) - p.kd * (theta_dot - rate_ref) - p.ki * state.pitch_integral
    # ρ = θ̈_r − f(θ_r, Ω_r, ω_f,r): the pitch acceleration of the torque feed-forward and the hull, which
    # the pitch model f leaves out; solving f(θ, Ω, ω_f) = a − ρ gives Ω = Ω_r on the reference
    rho = np.where(on, thdd_r - pitch_model(th_r, om_r, wf_r, p), 0.0)
    om_raw = lift_yaw_rate(theta, a - rho, flywheel_speed, p)
    # window [−Ω_max, Ω_max] while on (the reference brakes its rise with a negative yaw), else [0, Ω_max]
    om_sat = np.clip(om_raw, np.where(on, -p.yaw_rate_max, 0.0), p.yaw_rate_max)
    # slew limit on the deviation from the reference: Ω_c = b + clip(Ω* − b, ±α Δt),
    # b = Ω_c,prev + (Ω_r,k − Ω_r,k−1) while on, b = Ω_c,prev off
    b = state.yaw_rate_ref + np.where(on, om_r - om_r_prev, 0.0)
    om_c = b + np.clip(om_sat - b, -p.yaw_slew * p.dt, p.yaw_slew * p.dt)
    # ∫(θ̇ − θ̇_ref) ← clip(∫ + (θ̇ − θ̇_ref) Δt, ±limit), only while Ω_c is not limited
    free = (om_raw == om_c) | ((np.abs(om_raw - om_c) < p.yaw_slew * p.dt) & (om_raw == om_sat))
    pint = np.clip(state.pitch_integral + np.where(free, (theta_dot - rate_ref) * p.dt, 0.0),
                   -p.pitch_integral_limit, p.pitch_integral_limit)
    ey = om_c - yaw_rate
    # ∫e ← clip(∫e + e Δt, ±limit)   (anti-windup)
    integ = np.clip(state.yaw_integral + ey * p.dt, -p.yaw_integral_limit, p.yaw_integral_limit)
    s, c = np.sin(theta), np.cos(theta)
    # J_z(θ) = J_lying sin²θ + J_upright cos²θ
    Jz = p.J_yaw_lying * s * s + p.J_yaw_upright * c * c
    # M_z = J_z (k_Ω e + k_i ∫e) + g(x) − g(x_r): the reference's own gyroscopic moment g(x_r) is in u_r
    g_r = np.where(on, _gyro_moment(th_r, thd_r, om_r, wf_r, p), 0.0)
    Mz = Jz * (p.k_yaw * ey + p.k_yaw_i * integ) + _gyro_moment(theta, theta_dot, yaw_rate, flywheel_speed, p) - g_r
    # τ_d = τ_d,r + r M_z / (2d),  τ_d,r = (τ_R,r − τ_L,r)/2
    td = np.where(on, 0.5 * (u_r[:, 1] - u_r[:, 0]), 0.0) + p.r_over_2d * Mz
    # τ_c = τ_c,r − k_drift (v − v_r) + k_θ (θ − θ_r) + k_v (v − v_r) + k_θ̇ (θ̇ − θ̇_r),  τ_c,r = (τ_L,r + τ_R,r)/2
    track = ff.gain[0] * (theta - th_r) + ff.gain[1] * (forward_speed - v_r) + ff.gain[2] * (theta_dot - thd_r)
    tc = (np.where(on, 0.5 * (u_r[:, 0] + u_r[:, 1]) + track, 0.0)
          - p.drift_gain * (forward_speed - np.where(on, v_r, 0.0)))
    # τ_f = τ_f,r + k_f (ω_f,r − ω_f)   (off: the speed servo to the nominal ω_f)
    tf = np.where(on, u_r[:, 2], 0.0) + p.flywheel_gain * (np.where(on, wf_r, p.flywheel_speed) - flywheel_speed)
    raw = np.stack([tc - td, tc + td, tf], axis=1)
    cmd = np.clip(raw, -p.torque_limit, p.torque_limit)
    return TiltupState(integ, pint, om_c, state.clock + p.dt), TiltupOutput(cmd, raw, om_c)
