"""The paper's reduced tilt-up model (eqs. 21–26) and what it implies for a vehicle.

The reduced model holds O fixed and the yaw rate Ω and flywheel speed ω_f
constant.  Lagrange's equations then give exactly the paper's eq. 21:

    J θ̈ = (m g h − H Ω) sinθ + ΔI Ω² sinθ cosθ,
    J = I₂ + I'₀,  H = I'₁ ω_f,  ΔI = I₁ − I₃ + I'₀ − I'₁             (21, 22)

with I₁, I₂, I₃ the chassis inertias about O (body x, y, z), I'₀ the rotor's
transverse inertia about O and I'₁ its axial inertia; m h is the first moment
of chassis + rotor about O.  Holding O fixed makes the ground push the circling
CoM toward O with m h Ω² sinθ; the wheel motors transmit it, and its reaction
on the chassis is the *O-holding moment* r m h Ω² sinθ, which pushes the body
down (physics notes).  With ``holding=True`` it is added to the right side:

    J θ̈ = (m g h − H Ω + r m h Ω²) sinθ + ΔI Ω² sinθ cosθ.

Started at rest at θ = π/2, the first integral is
½ J θ̇² = η' cosθ − ½ χ' cos²θ with η' = H Ω − m g h (− r m h Ω²), χ' = ΔI Ω²,
so the time to fall from π/2 to θ is (eq. 26)

    t(θ) = F(θ)/√(2η),  F(θ) = ∫_θ^{π/2} dβ / √(cosβ − k² cos²β),  η = η'/J, k² = χ'/(2η').

Substituting c = cosβ, F is a complete/incomplete elliptic integral of the
first kind with four real branch points (0, ±1, 1/k²); in Carlson's form
(DLMF 19.29.4) with x = cosθ:

    F(θ) = 2 R_F((1 − x)/x, (1 + x)/x, (1 − k² x)/x).

The eq. 24 lift-off condition is η' > 0 at θ = π/2 (paper: ω_w ω_f > m g h d/(I'₁ r)
with Ω = ω_w r/d).  It is necessary, not sufficient: reaching the switching
angle θ_s on the first swing needs η' cosθ_s ≥ ½ χ' cos²θ_s, and holding O
needs friction and wheel-motor torque for the centripetal force m h Ω² sinθ.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import numpy as np
from scipy.integrate import solve_ivp
from scipy.special import elliprf

from .checks import InputError
from .vehicle import Vehicle, load_vehicle

SWITCH_ANGLE = math.radians(10.0)   #: rad, the paper's switching angle θ_s


@dataclass(frozen=True)
class CompositeInertias:
    """The paper's lumped parameters, derived from a vehicle file.  All about O."""
    m: float            #: kg, chassis + flywheel rotor (everything that pitches)
    h: float            #: m, distance from O to the CoM of m
    mh: float           #: kg m, first moment m h
    I1: float           #: kg m², chassis about body x through O
    I2: float           #: kg m², chassis about body y (axle) through O
    I3: float           #: kg m², chassis about body z through O
    I0p: float          #: kg m², rotor transverse inertia about O (paper I'_0)
    I1p: float          #: kg m², rotor axial inertia (paper I'_1)
    J: float            #: kg m², I2 + I'_0, pitch inertia of eq. 21
    dI: float           #: kg m², ΔI = I1 − I3 + I'_0 − I'_1
    r: float            #: m, wheel radius
    d: float            #: m, half track
    g: float            #: m/s²
    J_yaw_lying: float  #: kg m², yaw inertia about the vertical through O when lying (θ = π/2)
    mass_total: float   #: kg, everything including the wheels


def composite_inertias(vehicle) -> CompositeInertias:
    v = load_vehicle(vehicle)
    c, f, w = v.chassis, v.flywheel, v.wheels
    cx, cy, cz = c.com
    fx, fy, fz = f.position
    Ixx, Iyy, Izz = c.inertia
    m = c.mass + f.mass
    mh = c.mass * cz + f.mass * fz
    I1 = Ixx + c.mass * (cy**2 + cz**2)
    I2 = Iyy + c.mass * (cx**2 + cz**2)
    I3 = Izz + c.mass * (cx**2 + cy**2)
    I0p = f.transverse_inertia + f.mass * (fx**2 + fz**2)
    I1p = f.axial_inertia
    J_yaw = I1 + f.transverse_inertia + f.mass * (fy**2 + fz**2) + 2 * (w.transverse_inertia + w.mass * w.half_track**2)
    return CompositeInertias(m=m, h=mh / m, mh=mh, I1=I1, I2=I2, I3=I3, I0p=I0p, I1p=I1p, J=I2 + I0p,
                             dI=I1 - I3 + I0p - I1p, r=w.radius, d=w.half_track, g=v.gravity,
                             J_yaw_lying=J_yaw, mass_total=v.total_mass)


def yaw_rate_from_wheel_speed(vehicle, wheel_speed: float) -> float:
    """Ω = ω_w r / d for pure counter-rotation (rad/s)."""
    ci = composite_inertias(vehicle)
    return wheel_speed * ci.r / ci.d


def wheel_speed_from_yaw_rate(vehicle, yaw_rate: float) -> float:
    ci = composite_inertias(vehicle)
    return yaw_rate * ci.d / ci.r


def _coeffs(ci: CompositeInertias, Omega, omega_f, holding: bool):
    """η' (N m) and χ' (N m) of the first integral."""
    H = ci.I1p * omega_f
    eta_p = H * Omega - ci.mh * ci.g - (ci.r * ci.mh * Omega**2 if holding else 0.0)
    chi_p = ci.dI * Omega**2
    return eta_p, chi_p


def eq22_rhs(ci: CompositeInertias, Omega: float, omega_f: float, *, holding: bool = False):
    """Right-hand side f(t, [θ, θ̇]) of eq. 22 (plus the O-holding moment if ``holding``)."""
    H = ci.I1p * omega_f
    A = ci.mh * ci.g - H * Omega + (ci.r * ci.mh * Omega**2 if holding else 0.0)
    B = ci.dI * Omega**2

    def f(t, y):
        th, thd = y
        s = math.sin(th)
        return [thd, (A * s + B * s * math.cos(th)) / ci.J]
    return f


def simulate_eq22(vehicle, Omega: float, omega_f: float, t_end: float, *, holding: bool = False,
                  theta0: float = math.pi / 2, n_eval: int = 801, rtol: float = 1e-10, atol: float = 1e-12):
    """Integrate eq. 22 from rest at ``theta0``; returns (t, θ, θ̇) arrays."""
    ci = composite_inertias(vehicle)
    t_eval = np.linspace(0.0, t_end, n_eval)
    sol = solve_ivp(eq22_rhs(ci, Omega, omega_f, holding=holding), (0.0, t_end), [theta0, 0.0],
                    method="DOP853", t_eval=t_eval, rtol=rtol, atol=atol)
    return sol.t, sol.y[0], sol.y[1]


def fall_integral(theta: float, k2: float) -> float | None:
    """F(θ) of eq. 26 (dimensionless; θ in rad, k² dimensionless), or None where it is undefined.

        F(θ) = ∫_θ^{π/2} dβ / √(cosβ − k² cos²β)

    For 0 < θ ≤ π/2, with x = cosθ (DLMF 19.29.4, the lower limit c = 0 is a branch point),
    F(θ) = 2 R_F((1 − x)/x, (1 + x)/x, (1 − k² x)/x).  For −π/2 < θ < 0 the path runs through
    the upright and the integrand is even in β, so F(θ) = 2 F(0) − F(−θ).  None when the
    radicand is not positive somewhere on the path (the swing turns back before θ) or θ is
    outside (−π/2, π/2].
    """
    if not (-math.pi / 2 < theta <= math.pi / 2):
        return None
    if theta == math.pi / 2:
        return 0.0
    # Largest cosβ on the path [θ, π/2]: cosθ, or 1 if the path crosses the upright.
    x_max = 1.0 if theta <= 0 else math.cos(theta)
    if 1 - k2 * x_max <= 0:
        return None

    def F_pos(th):
        x = math.cos(th)
        return 2.0 * float(elliprf((1 - x) / x, (1 + x) / x, (1 - k2 * x) / x))

    if theta >= 0:
        return F_pos(theta)
    return 2.0 * F_pos(0.0) - F_pos(-theta)


def fall_time(ci: CompositeInertias, Omega: float, omega_f: float, theta: float, *, holding: bool = False):
    """Eq. 26: time from rest at π/2 to ``theta`` on the first swing, or None if never reached (s).

    ``theta`` in (−π/2, π/2] (rad); negative values are past the upright, on the same swing.
    """
    eta_p, chi_p = _coeffs(ci, Omega, omega_f, holding)
    if eta_p <= 0:
        return None
    # t = F(θ)/√(2η),  η = η'/J,  k² = χ'/(2η')
    F = fall_integral(theta, chi_p / (2 * eta_p))
    if F is None:
        return None
    eta = eta_p / ci.J
    return F / math.sqrt(2 * eta)


def turning_angle(ci: CompositeInertias, Omega, omega_f, *, holding: bool = False):
    """Smallest θ reached on the first swing (rad); π/2 if it never lifts off."""
    eta_p, chi_p = _coeffs(ci, Omega, omega_f, holding)
    if eta_p <= 0:
        return math.pi / 2
    if chi_p <= 2 * eta_p:
        return 0.0
    return math.acos(2 * eta_p / chi_p)


@dataclass(frozen=True)
class YawWindow:
    lo: float | None          #: rad/s, lowest usable Ω (None: no window)
    hi: float | None          #: rad/s, highest usable Ω
    lower_limit: str          #: what sets lo
    binding_limit: str        #: what sets hi (or why there is no window)
    limits: dict              #: rad/s, every individual upper bound, by name


def _quadratic_interval(a, b, c):
    """Interval of Ω > 0 where a Ω² + b Ω + c ≥ 0, for c < 0 (None if empty; hi may be inf).

    With c < 0 the set is one interval: [r₁, r₂] if a < 0, [r₊, ∞) if a > 0 (one root of
    each sign), [−c/b, ∞) if a = 0 and b > 0.  a ≥ 0 happens when ΔI is negative enough.
    """
    if a == 0:
        return (-c / b, math.inf) if b > 0 else None
    disc = b * b - 4 * a * c
    if disc < 0:
        return None
    r1 = (-b + math.sqrt(disc)) / (2 * a)
    r2 = (-b - math.sqrt(disc)) / (2 * a)
    lo, hi = min(r1, r2), max(r1, r2)
    if a > 0:
        return hi, math.inf
    if hi <= 0:
        return None
    return max(lo, 0.0), hi


def friction_yaw_limit(vehicle, *, yaw_accel: float = 1.0) -> dict:
    """Upper bounds on Ω from holding O (rad/s), at the start of the rise (θ = π/2, hull just unloaded).

    Each wheel carries half the weight N = M g/2 and must give the centripetal share m h Ω²/2
    plus the differential force J_yaw α/(2d) that spins the yaw up at ``yaw_accel`` (rad/s²):
    |F| ≤ μN (friction), |F| r ≤ τ_max (wheel motor); the wheel motor speed Ω d/r ≤ ω_max.
    """
    v = load_vehicle(vehicle)
    ci = composite_inertias(v)
    F_spin = ci.J_yaw_lying * yaw_accel / (2 * ci.d)
    N_wheel = ci.mass_total * ci.g / 2
    F_fric = v.ground.friction * N_wheel
    F_motor = v.motors.wheel.torque_limit / ci.r
    out = {}
    for name, Fmax in (("friction", F_fric), ("wheel_torque", F_motor)):
        avail = Fmax - F_spin
        out[name] = math.sqrt(2 * avail / ci.mh) if avail > 0 else 0.0
    out["wheel_speed"] = v.motors.wheel.speed_limit * ci.r / ci.d
    return out


def yaw_rate_window(vehicle, flywheel_speed: float | None = None, *, theta_s: float = SWITCH_ANGLE,
                    yaw_accel: float = 1.0) -> YawWindow:
    """The usable yaw-rate window [Ω_lo, Ω_hi] (rad/s) for reaching θ_s on the first swing.

    Ω_lo: lift-off with the O-holding moment, H Ω > m g h + r m h Ω², and the first-swing
    condition η' cosθ_s ≥ ½ ΔI Ω² cos²θ_s.  Ω_hi: the smallest of the first-swing upper root,
    friction, wheel-motor torque and wheel-motor speed (:func:`friction_yaw_limit`).
    """
    v = load_vehicle(vehicle)
    ci = composite_inertias(v)
    wf = v.flywheel.nominal_speed if flywheel_speed is None else flywheel_speed
    H = ci.I1p * wf
    mgh, rmh, cs = ci.mh * ci.g, ci.r * ci.mh, math.cos(theta_s)
    lift = _quadratic_interval(-rmh, H, -mgh)
    swing = _quadratic_interval(-(rmh + 0.5 * ci.dI * cs), H, -mgh)
    limits = friction_yaw_limit(v, yaw_accel=yaw_accel)
    if lift is None:
        return YawWindow(None, None, "liftoff", "liftoff", limits)
    if swing is None:
        return YawWindow(None, None, "first_swing", "first_swing", limits)
    # An unbounded first-swing interval (ΔI < 0 enough) gives no upper bound of its own.
    uppers = ({"first_swing": swing[1]} if math.isfinite(swing[1]) else {}) | limits
    binding = min(uppers, key=uppers.get)
    lo_name = "first_swing" if swing[0] >= lift[0] else "liftoff"
    lo = max(swing[0], lift[0])
    hi = uppers[binding]
    limits = {"liftoff_upper": lift[1], **uppers}
    if hi <= lo:
        return YawWindow(None, None, lo_name, binding, limits)
    return YawWindow(lo, hi, lo_name, binding, limits)


def reaches_switch_angle(vehicle, Omega: float, omega_f: float, *, holding: bool = True,
                         theta_s: float = SWITCH_ANGLE, yaw_accel: float = 1.0) -> bool:
    """Whether the first swing from lying reaches θ_s at constant (Ω, ω_f).

    With ``holding`` the O-holding moment is included and O must be holdable
    (friction, wheel-motor torque and speed at the start of the rise).
    """
    v = load_vehicle(vehicle)
    ci = composite_inertias(v)
    if turning_angle(ci, Omega, omega_f, holding=holding) > theta_s:
        return False
    if holding:
        lim = friction_yaw_limit(v, yaw_accel=yaw_accel)
        if abs(Omega) > min(lim.values()):
            return False
    return True


@dataclass(frozen=True)
class Analysis:
    """Everything ``tiltup analyse`` reports.  Speeds rad/s, times s, moments N m."""
    vehicle: str
    wheel_speed: float
    flywheel_speed: float
    yaw_rate: float
    liftoff_lhs: float             #: (rad/s)², ω_w ω_f
    liftoff_rhs: float             #: (rad/s)², m g h d/(I'_1 r)
    liftoff_margin: float          #: lhs / rhs
    gyro_moment: float             #: N m, H Ω
    gravity_moment: float          #: N m, m g h
    holding_moment: float          #: N m, r m h Ω² (at θ = π/2)
    centrifugal_coeff: float       #: N m, ΔI Ω² (coefficient of sinθ cosθ)
    turning_angle_deg_eq22: float  #: deg, lowest θ of the first swing, eq. 22 alone
    turning_angle_deg: float       #: deg, same with the O-holding moment
    reaches_switch_angle_eq22: bool
    reaches_switch_angle: bool     #: O-holding moment and holding limits included
    first_rise_time_s: float | None        #: s, eq. 26 to θ = 0 (paper's model)
    first_rise_time_holding_s: float | None  #: s, same with the O-holding moment
    switching_time_s: float | None  #: s, first θ ≤ 10°, holding included; None if never
    switching_time_eq22_s: float | None
    yaw_rate_window: tuple[float, float] | None  #: rad/s
    wheel_speed_window: tuple[float, float] | None  #: rad/s
    lower_limit: str
    binding_limit: str
    limits: dict
    inertias: dict
    momentum_factor_needed: float  #: H needed / H available at the best Ω (≤ 1: enough; inf if H = 0)
    verdict: str

    def to_json(self) -> dict:
        """A JSON-safe dict: windows as lists, non-finite numbers (e.g. no flywheel) as None."""
        d = asdict(self)
        d["yaw_rate_window"] = list(self.yaw_rate_window) if self.yaw_rate_window else None
        d["wheel_speed_window"] = list(self.wheel_speed_window) if self.wheel_speed_window else None
        return _json_safe(d)


def _json_safe(obj):
    # JSON has no inf/NaN; json.dumps would write the non-standard token Infinity.
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    return obj


def _best_yaw_rate(ci, wf, theta_s):
    """Ω that maximises the first-swing margin η' − ½ χ' cosθ_s (holding included)."""
    a = ci.r * ci.mh + 0.5 * ci.dI * math.cos(theta_s)
    H = ci.I1p * wf
    return H / (2 * a) if a > 0 else H / (ci.mh * ci.g)


def analyse(vehicle, *, wheel_speed: float | None = None, flywheel_speed: float | None = None,
            theta_s: float = SWITCH_ANGLE) -> Analysis:
    """The paper's tilt-up analysis of one vehicle at one operating point."""
    v = load_vehicle(vehicle)
    ci = composite_inertias(v)
    for name, val in (("wheel_speed", wheel_speed), ("flywheel_speed", flywheel_speed), ("theta_s", theta_s)):
        if val is not None and not math.isfinite(val):
            raise InputError(f"{name} = {val!r}: must be a finite number (rad/s, or rad for theta_s)")
    wf = v.flywheel.nominal_speed if flywheel_speed is None else float(flywheel_speed)
    win = yaw_rate_window(v, wf, theta_s=theta_s)
    if wheel_speed is None:
        Om = 0.5 * (win.lo + win.hi) if win.lo is not None else _best_yaw_rate(ci, wf, theta_s)
        ww = Om * ci.d / ci.r
    else:
        ww = float(wheel_speed)
        Om = ww * ci.r / ci.d
    lhs = ww * wf
    rhs = ci.mh * ci.g * ci.d / (ci.I1p * ci.r)
    H = ci.I1p * wf
    reach22 = reaches_switch_angle(v, Om, wf, holding=False, theta_s=theta_s)
    reach = reaches_switch_angle(v, Om, wf, holding=True, theta_s=theta_s)
    ta22 = turning_angle(ci, Om, wf, holding=False)
    ta = turning_angle(ci, Om, wf, holding=True)
    lim = friction_yaw_limit(v)
    verdict = _verdict(ci, v, Om, wf, H, lhs, rhs, reach22, reach, ta22, ta, lim, theta_s)
    return Analysis(
        vehicle=v.name, wheel_speed=ww, flywheel_speed=wf, yaw_rate=Om,
        liftoff_lhs=lhs, liftoff_rhs=rhs, liftoff_margin=lhs / rhs,
        gyro_moment=H * Om, gravity_moment=ci.mh * ci.g, holding_moment=ci.r * ci.mh * Om**2,
        centrifugal_coeff=ci.dI * Om**2,
        turning_angle_deg_eq22=math.degrees(ta22), turning_angle_deg=math.degrees(ta),
        reaches_switch_angle_eq22=reach22, reaches_switch_angle=reach,
        first_rise_time_s=fall_time(ci, Om, wf, 0.0),
        first_rise_time_holding_s=fall_time(ci, Om, wf, 0.0, holding=True),
        switching_time_s=fall_time(ci, Om, wf, theta_s, holding=True) if reach else None,
        switching_time_eq22_s=fall_time(ci, Om, wf, theta_s) if reach22 else None,
        yaw_rate_window=(win.lo, win.hi) if win.lo is not None else None,
        wheel_speed_window=(win.lo * ci.d / ci.r, win.hi * ci.d / ci.r) if win.lo is not None else None,
        lower_limit=win.lower_limit, binding_limit=win.binding_limit, limits=win.limits,
        inertias=asdict(ci), momentum_factor_needed=momentum_factor_needed(ci, wf, theta_s)[0],
        verdict=verdict)


def _verdict(ci, v, Om, wf, H, lhs, rhs, reach22, reach, ta22, ta, lim, theta_s):
    sdeg = math.degrees(theta_s)
    mgh, hold, cen = ci.mh * ci.g, ci.r * ci.mh * Om**2, ci.dI * Om**2
    if reach:
        return (f"{v.name} reaches {sdeg:.0f} deg on the first swing at Omega = {Om:.3g} rad/s "
                f"(H Omega = {H*Om:.3g} N m against m g h + r m h Omega^2 = {mgh + hold:.3g} N m).")
    need, Om_best = momentum_factor_needed(ci, wf, theta_s)
    need_txt = (f"to reach {sdeg:.0f} deg at any yaw rate its flywheel would need {need:.1f}x its momentum "
                f"(best at Omega = {Om_best:.3g} rad/s)." if math.isfinite(need) else
                "its flywheel has no momentum (H = 0 N m s), so no yaw rate can lift it.")
    if lhs <= rhs:
        return (f"{v.name} cannot lift off: eq. 24 fails, H Omega = {H*Om:.3g} N m < m g h = {mgh:.3g} N m "
                f"(margin {lhs/rhs:.3f}); " + need_txt)
    parts = [f"{v.name} satisfies eq. 24 (margin {lhs/rhs:.3f}) but cannot stand up at Omega = {Om:.3g} rad/s:"]
    if not reach22:
        parts.append(f"by eq. 22 alone the yaw centrifugal term Delta_I Omega^2 = {cen:.3g} N m overwhelms "
                     f"H Omega - m g h = {H*Om - mgh:.3g} N m and the first swing turns back at "
                     f"{math.degrees(ta22):.2f} deg ({90 - math.degrees(ta22):.2f} deg off the floor);")
    if H * Om - mgh - hold <= 0:
        parts.append(f"the O-holding moment r m h Omega^2 = {hold:.3g} N m exceeds H Omega - m g h = "
                     f"{H*Om - mgh:.3g} N m, so it does not lift off at all once O is held;")
    elif ta > theta_s:
        parts.append(f"with the O-holding moment r m h Omega^2 = {hold:.3g} N m the swing turns back at "
                     f"{math.degrees(ta):.2f} deg;")
    lim_min = min(lim, key=lim.get)
    if abs(Om) > lim[lim_min]:
        parts.append(f"holding O at this yaw rate exceeds the {lim_min.replace('_', ' ')} limit "
                     f"(Omega <= {lim[lim_min]:.3g} rad/s);")
    parts.append(need_txt)
    return " ".join(parts)


def momentum_factor_needed(ci: CompositeInertias, omega_f: float, theta_s: float = SWITCH_ANGLE):
    """(factor, Ω*): the smallest H_needed/H over Ω, holding included, and the Ω where it occurs.

    The first swing reaches θ_s when H Ω ≥ m g h + a Ω², a = r m h + ½ ΔI cosθ_s; the
    least H over Ω is 2√(m g h a) at Ω* = √(m g h / a).
    """
    a = ci.r * ci.mh + 0.5 * ci.dI * math.cos(theta_s)
    mgh = ci.mh * ci.g
    if a <= 0:
        return 1.0, float("inf")
    H = ci.I1p * omega_f
    # No momentum at all: no finite factor helps (and a negative H lifts only at Ω < 0).
    factor = 2 * math.sqrt(mgh * a) / abs(H) if H != 0 else math.inf
    return factor, math.sqrt(mgh / a)
