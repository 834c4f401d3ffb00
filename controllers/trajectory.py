"""Tilt-up trajectory optimisation: wheel and flywheel torque profiles from lying to θ ≤ 10°.

Direct multiple shooting on the nonlinear rolling dynamics of the plant (the generated Kane
equations of plants/generated/dynamics.py that the numpy plant uses), solved by ipopt through
``casadi.Opti``.

Phases.  The body starts lying at rest on its hull with the flywheel already at speed ω_f0
(default: the nominal speed).

0. *Spin-up* (analytic, not optimised).  With the body at rest on the floor the flywheel motor
   accelerates the rotor alone, I'₁ ω̇_f = τ_f (its reaction is a roll moment that the wheels and the
   hull take), so at full torque t₀ = I'₁ ω_f0 / τ_f,max and the motor does E₀ = ½ I'₁ ω_f0² of work.
1. *Lying* (N₁ shooting intervals, duration T₁ free).  The hull's front-top edge is on the floor
   through the plant's contact law (plants/multibody.py) at the corners that touch at rest:
       F_n = σ(δ/δ₀) · sp_w(k δ − c ż),   F_t = −μ F_n v_t / √(|v_t|² + v_ε²)
   with δ the corner's penetration, ż its vertical speed, k, c, v_ε the plant's contact settings,
   sp_w(a) = max(a, 0) + w log(1 + e^{−|a|/w}) a smooth max(a, 0) (w = 0.25 N) and σ a smooth
   step (δ₀ = 0.1 mm) for the plant's "only while penetrating"; the lying edge stays within 2 mm
   of the floor, and phase 1 ends when every corner is off it.  The rest pose is that of the
   plant (plants.scenario.resting_state, the springs compressed).  A rigid contact (θ held at the
   touch angle, the normal force a multiplier) was tried first and dropped: at the same state its
   Ω̇ was ~5 % off the plant's (the spring's unloading moves the body by ≈ 0.2°, and that pitch
   rate couples into the yaw through the flywheel's momentum), and while lying the yaw rate is
   open-loop unstable (the hull drag falls as the gyroscopic lift unloads the hull: ∂Ω̇/∂Ω ≈
   +18 1/s at Ω = 1–2 rad/s), so the open-loop replay ended 1.2 rad/s off after 0.2 s.
2. *Rising* (N₂ intervals, T₂ free).  Free rolling without hull contact; no hull corner below the
   floor at any node, and at the junction all corners are off the floor.

State of both phases z = (θ, v, Ω, θ̇, ω_f); the wheel speeds follow from rolling without slip
(plants/state.py): ω_L = (v − dΩ)/r − θ̇, ω_R = (v + dΩ)/r − θ̇, v_lat = 0.  Rolling in the
independent speeds ν = (v, Ω, θ̇, ω_f): with u₉ = T ν,

    (Tᵀ M T) ν̇ = Tᵀ (f + τ + Q_hull),   ρ = M T ν̇ − f − τ − Q_hull = Jᵀ F_contact,

and the wheel normal loads and ground forces from ρ (:func:`_rolling`; the projection that the
numpy plant's rolling fast path uses; tests check it against plants.symbolic).  Torques are
piecewise constant on the grid (the zero-order hold of the plant's ``step``); each interval is
integrated by classic RK4, the plant's integrator, with M substeps (M from the phase's maximum
duration and ``lying_substep`` / ``rising_substep``).

Constraints (at every node; the wheel contact forces at every RK4 substep and interval end with
that interval's torque, because after a torque step the hull unloads within milliseconds and the
wheel forces with it: checked only at the interval ends, the replay slipped in mid-interval):
    |τ_i| ≤ τ_max,i                              motor torque limits
    |ω_L|, |ω_R| ≤ s ω_w,max,  |ω_f| ≤ s ω_f,max   motor speed limits (s = ``speed_margin`` keeps the
                                                 plant's torque taper, the last 5 %, out of use)
    √(λ_x,w² + (λ_y/2)² + δ_F²) ≤ m_μ μ N_w        friction at each wheel (m_μ = ``friction_margin``;
                                                 the lateral force shared equally as in the plant;
                                                 δ_F = 0.1 N); this also makes N_w > 0
    θ_f,min ≤ θ(T) ≤ θ_f,max,  |θ̇(T)| ≤ θ̇_f,  |Ω(T)| ≤ Ω_f,  |v(T)| ≤ v_f     final set

Objectives.
    TIME:    T₁ + T₂ + w_τ ∫ Σ (τ_i/τ_max,i)² dt
    ENERGY:  ∫ Σ_i s_ε(τ_i ω_i) dt + w_τ ∫ Σ (τ_i/τ_max,i)² dt,   s_ε(p) = ½ (p + √(p² + ε²))
ENERGY is the mechanical work drawn by the three motors (torque × motor speed relative to the
chassis), counting only the driving part: the drives are assumed not to regenerate, so braking is
free and energy once spent is not recovered.  This is what a battery pays, less the copper losses,
which need motor constants the vehicle file does not hold; ∫τ² would stand for those alone and
ignore that the wheels and the flywheel turn while the torque acts (the flywheel at ~1000 rad/s:
its torque is by far the dearest).  s_ε is a smooth positive part (ε = ``power_epsilon`` W); the
reported energy uses the exact positive part.  w_τ (``torque_weight``) is a small regulariser that
makes the singular arcs unique.  The final time is free within the phase bounds for both.

Initial guess: the paper's constant-yaw-rate tilt-up, Ω* from the reduced model
(plants.reduced.analyse: the middle of the usable window), run through the same phase dynamics
with the wheel motors as speed servos (the plant's servo gains, the wheel torques scaled into the
friction cone) until lift-off and θ ≤ θ_s.  ENERGY starts from the TIME solution (primal and
dual): from the servo guess it strayed into hovering on the hull edge and stalled.  Hessian: for
TIME ipopt's L-BFGS (measured: the same optimum in ~150 iterations and ~5 s, against ~30 s with
the exact Hessian), for ENERGY the exact one (L-BFGS hit 500 iterations); a failed L-BFGS solve
is repeated once with the exact Hessian, counted in ``fallbacks`` and listed in ``solver_log``.

A solver failure (infeasible, iteration or time cap, restoration failure) is not an exception:
the result carries ipopt's ``status`` and ``success = False``, with the last iterate for
diagnosis; :meth:`TiltupTrajectory.reference` refuses to serve it.

References: the paper in ../shared/paper (eqs. 21–26, its open question of the best wheel speed);
physics notes ../shared/design/physics.md; J. Andersson et al., CasADi, Math. Prog. Comp. 11 (2019);
A. Wächter, L. Biegler, ipopt, Math. Prog. 106 (2006); J. Betts, Practical Methods for Optimal
Control Using Nonlinear Programming (SIAM 2010), multiple shooting.
"""
from __future__ import annotations

import enum
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.optimize import brentq

from plants import state as S
from plants.checks import InputError
from plants.files import atomic_write
from plants.generated import dynamics as dyn
from plants.multibody import ContactSettings, Plant, PlantModel, PlantSettings, hull_corners, plant_parameters, \
    rest_angle
from plants.reduced import SWITCH_ANGLE, analyse
from plants.scenario import resting_state
from plants.symbolic import CASADI
from plants.vehicle import Vehicle, load_vehicle

__all__ = ["Objective", "OptimiserSettings", "TiltupTrajectory", "TrajectoryError", "optimise_tiltup",
           "PhaseModel", "phase_model", "Replay", "replay_open_loop", "SUCCESS_STATUSES"]

#: ipopt return statuses that count as solved.
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_FORMAT = "tiltup-trajectory"
_VERSION = 1
_SOFT_W = 0.25        # N, width of the smooth max of the hull spring force
_GATE_D = 1.0e-4      # m, width of the smooth "penetrating" step
_HOVER = 2.0e-3       # m, while lying the touching corners stay within this of the floor
_FRICTION_D = 0.1     # N, δ_F of the smooth friction cone


class TrajectoryError(InputError):
    """A trajectory file or argument that cannot be used; the message names file, field and value."""


class Objective(enum.Enum):
    TIME = "time"
    ENERGY = "energy"


@dataclass(frozen=True)
class OptimiserSettings:
    """Grid, bounds, margins and solver options of :func:`optimise_tiltup` (SI units)."""
    lying_intervals: int = 16            #: N₁, shooting intervals lying on the hull
    rising_intervals: int = 24           #: N₂, shooting intervals of the rise
    lying_substep: float = 8.0e-3        #: s, longest RK4 substep lying (hull spring: eigenvalues to −210 1/s)
    rising_substep: float = 1.25e-2      #: s, longest RK4 substep rising (nutation ≈ 25 rad/s)
    lying_time_max: float = 1.2          #: s, upper bound on T₁
    rising_time_max: float = 2.0         #: s, upper bound on T₂
    phase_time_min: float = 0.02         #: s, lower bound on T₁ and T₂
    flywheel_speed: float | None = None  #: rad/s, ω_f at the start (None: the vehicle's nominal speed)
    final_theta_max: float = SWITCH_ANGLE      #: rad, θ(T) ≤ this (0.1745 rad = 10°)
    final_theta_min: float = -SWITCH_ANGLE     #: rad, θ(T) ≥ this
    final_theta_dot: float = 0.5         #: rad/s, |θ̇(T)| ≤ this
    final_yaw_rate: float = 1.0          #: rad/s, |Ω(T)| ≤ this
    final_forward_speed: float = 0.5     #: m/s, |v(T)| ≤ this
    friction_margin: float = 0.9         #: fraction of μ the optimiser may use at each wheel
    speed_margin: float = 0.95           #: fraction of each motor speed limit the optimiser may use
    torque_weight: float = 1.0e-2        #: w_τ of ∫ Σ (τ_i/τ_max,i)² dt (s/s for TIME, W for ENERGY)
    power_epsilon: float = 0.05          #: W, ε of the smooth positive part of the motor power
    guess_yaw_rate: float | None = None  #: rad/s, Ω* of the initial guess (None: plants.reduced.analyse)
    max_iter: int = 500                  #: ipopt iteration cap
    tol: float = 1.0e-6                  #: ipopt tolerance
    acceptable_tol: float = 1.0e-4       #: ipopt acceptable tolerance (status Solved_To_Acceptable_Level)
    mu_strategy: str = "adaptive"        #: ipopt barrier update, "adaptive" or "monotone"
    hessian: str = "auto"                #: "limited-memory" (L-BFGS), "exact", or "auto": L-BFGS for TIME, exact for ENERGY
    max_cpu_time: float = 300.0          #: s, ipopt CPU-time cap
    print_level: int = 0                 #: ipopt print level (0 silent … 12)
    contact: ContactSettings = field(default_factory=ContactSettings)   #: hull k, c, v_ε (the plant's)

    def __post_init__(self):
        for name in ("lying_intervals", "rising_intervals", "max_iter"):
            val = getattr(self, name)
            if isinstance(val, bool) or not isinstance(val, int) or val < 1:
                raise InputError(f"OptimiserSettings.{name} = {val!r}: must be an integer >= 1")
        if isinstance(self.print_level, bool) or not isinstance(self.print_level, int) or not 0 <= self.print_level <= 12:
            raise InputError(f"OptimiserSettings.print_level = {self.print_level!r}: must be an integer in [0, 12]")
        for name in ("lying_substep", "rising_substep", "lying_time_max", "rising_time_max", "phase_time_min",
                     "final_theta_dot", "final_yaw_rate", "final_forward_speed", "power_epsilon", "tol",
                     "acceptable_tol", "max_cpu_time"):
            val = getattr(self, name)
            if isinstance(val, bool) or not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise InputError(f"OptimiserSettings.{name} = {val!r}: must be finite and > 0")
        if self.hessian not in ("auto", "exact", "limited-memory"):
            raise InputError(f"OptimiserSettings.hessian = {self.hessian!r}: must be auto, exact or limited-memory")
        if self.mu_strategy not in ("monotone", "adaptive"):
            raise InputError(f"OptimiserSettings.mu_strategy = {self.mu_strategy!r}: must be monotone or adaptive")
        if not (isinstance(self.torque_weight, (int, float)) and math.isfinite(self.torque_weight)
                and self.torque_weight >= 0):
            raise InputError(f"OptimiserSettings.torque_weight = {self.torque_weight!r}: must be finite and >= 0")
        for name in ("friction_margin", "speed_margin"):
            val = getattr(self, name)
            if not (isinstance(val, (int, float)) and math.isfinite(val) and 0 < val <= 1):
                raise InputError(f"OptimiserSettings.{name} = {val!r}: must be in (0, 1]")
        if not (math.isfinite(self.final_theta_min) and math.isfinite(self.final_theta_max)
                and -math.pi / 2 < self.final_theta_min < self.final_theta_max < math.pi / 2):
            raise InputError(f"OptimiserSettings.final_theta_min, final_theta_max = {self.final_theta_min!r}, "
                             f"{self.final_theta_max!r}: must satisfy -pi/2 < min < max < pi/2")
        if self.phase_time_min >= min(self.lying_time_max, self.rising_time_max):
            raise InputError(f"OptimiserSettings.phase_time_min = {self.phase_time_min!r}: must be below "
                             "lying_time_max and rising_time_max")
        for name in ("flywheel_speed", "guess_yaw_rate"):
            val = getattr(self, name)
            if val is not None and (isinstance(val, bool) or not (isinstance(val, (int, float))
                                                                  and math.isfinite(val) and val > 0)):
                raise InputError(f"OptimiserSettings.{name} = {val!r}: must be None or finite and > 0")

    def to_json(self) -> dict:
        d = asdict(self)
        d["contact"] = asdict(self.contact)
        return d


# ---------------------------------------------------------------------------------------------
# Phase dynamics
# ---------------------------------------------------------------------------------------------

PHASE_STATES = ("theta", "forward_speed", "yaw_rate", "theta_dot", "flywheel_speed")   #: z of both phases
_Z_IDX = [S.THETA, S.V, S.YAW_RATE, S.THETA_DOT, S.FW_SPEED]


@dataclass(frozen=True)
class PhaseModel:
    """CasADi Functions of the two optimised phases of one vehicle (see the module docstring).

    ``lying(z, u)`` and ``rising(z, u)`` → ``(zdot, normal, ground, motor, hull)``: ż (5), the wheel
    normal loads (2, N), the wheel ground forces xL, xR, y total (3, N), the motor speeds (left,
    right, flywheel; rad/s) and the total hull normal force (N; 0 rising).  ``full(z)`` → x (13,)
    with positions and yaw 0; ``heights(θ)`` → the 8 hull corner heights above the floor (m).
    """
    vehicle: Vehicle
    theta_touch: float           #: rad, pitch at which the hull's front-top edge touches the floor
    theta_rest: float            #: rad, rest pitch of ``lying`` (springs compressed, θ̈ = 0)
    corners: np.ndarray          #: (n_c, 3) m, body-frame corners of the lying contact
    lying: ca.Function
    rising: ca.Function
    full: ca.Function
    heights: ca.Function


def _full_state(z, r, d):
    """x (13) on the rolling manifold from z = (θ, v, Ω, θ̇, ω_f) (positions and yaw 0)."""
    th, v, Om, thd, wf = (z[i] for i in range(5))
    return ca.vertcat(0, 0, 0, th, 0, 0, v, 0, Om, thd, wf, (v - d * Om) / r - thd, (v + d * Om) / r - thd)


def _rolling(th, nu, u, pl, r, d, Q=None):
    """Rolling without slip in the independent speeds ν = (v, Ω, θ̇, ω_f), SX.

    With u₉ = T ν (the 9 speeds of plants/derive.py: v_lat = v_z = φ̇ = 0, ω_L = (v − dΩ)/r − θ̇,
    ω_R = (v + dΩ)/r − θ̇; T constant) the wheel contact forces drop out of Tᵀ(·):

        (Tᵀ M T) ν̇ = Tᵀ (f + τ + Q),   ρ = M T ν̇ − f − τ − Q = Jᵀ F,
        λ_xL = −ρ_ωL / r,  λ_xR = −ρ_ωR / r,  λ_y = ρ_vlat,  N_L + N_R = ρ_vz,  N_L − N_R = (ρ_φ̇ − r λ_y) / d

    (the projection of plants.multibody's rolling fast path; a 4×4 solve instead of the 12×12 of
    plants.symbolic, same equations).  Returns ν̇ (4), normal (N_L, N_R), ground (λ_xL, λ_xR, λ_y), u₉.
    """
    T = ca.DM.zeros(9, 4)
    T[0, 0] = 1
    T[4, 1] = 1
    T[5, 2] = 1
    T[6, 3] = 1
    T[7, :] = ca.DM([[1 / r, -d / r, -1, 0]])
    T[8, :] = ca.DM([[1 / r, d / r, -1, 0]])
    u9 = T @ nu
    M = ca.reshape(ca.vertcat(*[ca.SX(e) for e in dyn.mass_matrix(th, pl, CASADI)]), 9, 9).T
    fb = ca.vertcat(*[ca.SX(e) for e in dyn.forcing(th, *[u9[i] for i in range(9)], pl, CASADI)])
    tau = ca.SX.zeros(9)
    tau[6], tau[7], tau[8] = u[S.TAU_FW], u[S.TAU_WL], u[S.TAU_WR]   # unit generalised forces on ω_f, ω_L, ω_R
    fb = fb + tau + (Q if Q is not None else 0)
    nud = ca.solve(T.T @ M @ T, T.T @ fb)
    rho = M @ (T @ nud) - fb
    lam_xL, lam_xR, lam_y = -rho[7] / r, -rho[8] / r, rho[1]
    n_sum, n_dif = rho[2], (rho[3] - r * lam_y) / d
    normal = ca.vertcat(0.5 * (n_sum + n_dif), 0.5 * (n_sum - n_dif))
    return nud, normal, ca.vertcat(lam_xL, lam_xR, lam_y), u9


def _smooth_max0(a, w):
    # sp_w(a) = max(a, 0) + w log(1 + e^{−|a|/w}): smooth, ≥ max(a, 0), within w ln 2 of it.
    return ca.fmax(a, 0) + w * ca.log1p(ca.exp(-ca.fabs(a) / w))


def phase_model(vehicle, contact: ContactSettings | None = None) -> PhaseModel:
    """Build the phase dynamics of ``vehicle`` (preset name, path or Vehicle)."""
    v = load_vehicle(vehicle)
    c = contact or ContactSettings()
    r, d, mu = v.wheels.radius, v.wheels.half_track, v.ground.friction
    pl = [ca.SX(float(e)) for e in plant_parameters(v)]
    th_touch = rest_angle(v)
    allc = hull_corners(v)
    # Corner heights with the wheels on the floor: r − x sinθ + z cosθ (as plants.multibody.rest_angle).
    hc = r - np.sin(th_touch) * allc[:, 0] + np.cos(th_touch) * allc[:, 2]
    touch = allc[np.abs(hc - hc.min()) < 1e-9]

    z = ca.SX.sym("z", 5)
    u = ca.SX.sym("u", S.NU)
    th = z[0]
    nu = z[1:]
    x = _full_state(z, r, d)
    motor = ca.vertcat(x[S.WL_SPEED], x[S.WR_SPEED], x[S.FW_SPEED])
    u9 = ca.vertcat(x[S.V], x[S.VLAT], 0, 0, x[S.YAW_RATE], x[S.THETA_DOT], x[S.FW_SPEED], x[S.WL_SPEED],
                    x[S.WR_SPEED])
    # ---- phase 1: the plant's hull law at the touching corners, smoothed.
    Q = ca.SX.zeros(9)
    hull = 0
    for px, py, pz in touch:
        height = pl[dyn.PARAM_NAMES.index("r")] + dyn.point_height(th, float(px), float(py), float(pz), pl, CASADI)[0]
        J = ca.reshape(ca.vertcat(*[ca.SX(e) for e in dyn.point_jacobian(th, float(px), float(py), float(pz), pl,
                                                                           CASADI)]), 9, 3).T   # heading x, y, vertical
        vel = J @ u9
        pen = -height
        gate = 0.5 * (1 + ca.tanh(pen / _GATE_D))
        Fn = gate * _smooth_max0(c.hull_stiffness * pen - c.hull_damping * vel[2], _SOFT_W)
        scale = mu * Fn / ca.sqrt(vel[0] ** 2 + vel[1] ** 2 + c.slip_velocity ** 2)
        Q = Q + J.T @ ca.vertcat(-vel[0] * scale, -vel[1] * scale, Fn)
        hull = hull + Fn
    nud1, N1, g1, _ = _rolling(th, nu, u, pl, r, d, Q)
    lying = ca.Function("lying", [z, u], [ca.vertcat(z[3], nud1), N1, g1, motor, hull],
                        ["z", "u"], ["zdot", "normal", "ground", "motor", "hull"])
    # ---- phase 2: free rolling, no hull contact.
    nud2, N2, g2, _ = _rolling(th, nu, u, pl, r, d)
    rising = ca.Function("rising", [z, u], [ca.vertcat(z[3], nud2), N2, g2, motor, ca.SX(0)],
                         ["z", "u"], ["zdot", "normal", "ground", "motor", "hull"])
    full = ca.Function("full", [z], [x])
    tq = ca.SX.sym("theta")
    heights = ca.Function("heights", [tq], [r - ca.sin(tq) * ca.DM(allc[:, 0]) + ca.cos(tq) * ca.DM(allc[:, 2])])

    # Rest pitch of the smoothed contact: θ̈ = 0 at rest with no torque (just past the touch angle).
    def thdd(t):
        return float(lying(ca.DM([t, 0, 0, 0, 0]), ca.DM.zeros(3))[0][3])
    th_rest = brentq(thdd, th_touch - 1e-4, th_touch + 0.05, xtol=1e-13)
    return PhaseModel(vehicle=v, theta_touch=th_touch, theta_rest=th_rest, corners=touch, lying=lying,
                      rising=rising, full=full, heights=heights)


def _rk4_interval(fz, substeps: int) -> ca.Function:
    """F(z, u, h) → (z(h), Z_sub): ``substeps`` classic RK4 steps of ż = fz(z, u)[0] over h with the
    torque held; Z_sub (5, substeps) are the states at the start of each substep (the first is z)."""
    z = ca.SX.sym("z", 5)
    u = ca.SX.sym("u", S.NU)
    h = ca.SX.sym("h")
    hs = h / substeps
    zz = z
    subs = []
    for _ in range(substeps):
        subs.append(zz)
        k1 = fz(zz, u)[0]
        k2 = fz(zz + 0.5 * hs * k1, u)[0]
        k3 = fz(zz + 0.5 * hs * k2, u)[0]
        k4 = fz(zz + hs * k3, u)[0]
        zz = zz + hs / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [z, u, h], [zz, ca.horzcat(*subs)])


# ---------------------------------------------------------------------------------------------
# Result
# ---------------------------------------------------------------------------------------------

_ARRAYS = ("t", "x", "u", "phase")
_SCALARS = ("objective_value", "lying_time", "liftoff_time", "spin_up_time", "spin_up_energy", "energy",
            "torque_squared", "max_torque_use", "max_speed_use", "max_friction_use", "min_normal_load",
            "min_hull_clearance", "constraint_violation", "solve_time")


@dataclass(frozen=True, eq=False)
class TiltupTrajectory:
    """An optimised tilt-up from lying (phases 1 and 2; the analytic spin-up before it is summarised).

    Arrays: ``t`` (N+1,) s from the start of phase 1 (non-uniform: T₁/N₁ then T₂/N₂); ``x``
    (N+1, 13) states in the plants.state layout; ``u`` (N, 3) N m, torques (left wheel, right wheel,
    flywheel) held on [t_k, t_{k+1}); ``phase`` (N,) 1 lying on the hull, 2 rising.
    """
    vehicle: str
    objective: str                 #: "time" or "energy"
    status: str                    #: ipopt return status
    success: bool                  #: status in SUCCESS_STATUSES
    iterations: int
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    phase: np.ndarray
    objective_value: float         #: s (TIME) or J (ENERGY), including the regulariser
    lying_time: float              #: s, T₁, the end of phase 1
    liftoff_time: float            #: s, first node with every hull corner off the floor (nan: never)
    spin_up_time: float            #: s, analytic phase 0 before t = 0, I'₁ ω_f0 / τ_f,max
    spin_up_energy: float          #: J, ½ I'₁ ω_f0²
    energy: float                  #: J, ∫ Σ max(0, τ_i ω_i) dt over phases 1–2 (exact positive part)
    torque_squared: float          #: N² m² s, ∫ Σ τ_i² dt
    max_torque_use: float          #: max |τ_i| / τ_max,i
    max_speed_use: float           #: max |ω_i| / ω_max,i at the nodes
    max_friction_use: float        #: max √(λ_x² + (λ_y/2)²) / (μ N) over wheels, RK4 substeps and nodes
    min_normal_load: float         #: N, smallest wheel normal load there
    min_hull_clearance: float      #: m, lowest hull corner height over the rising nodes
    constraint_violation: float    #: ipopt's primal infeasibility at the returned iterate
    solve_time: float              #: s, wall time of the solve(s)
    initial_guess: str = ""        #: where the solve started
    solver_log: str = ""           #: every ipopt run: objective, Hessian, status, iterations
    fallbacks: int = 0             #: failed L-BFGS solves repeated with the exact Hessian
    settings: dict = field(default_factory=dict)   #: OptimiserSettings.to_json() used

    # --- derived figures -------------------------------------------------------------------
    @property
    def final_time(self) -> float:
        """s, T₁ + T₂ (the spin-up time is not included)."""
        return float(self.t[-1])

    @property
    def final_theta(self) -> float:
        return float(self.x[-1, S.THETA])

    @property
    def final_theta_dot(self) -> float:
        return float(self.x[-1, S.THETA_DOT])

    @property
    def final_yaw_rate(self) -> float:
        return float(self.x[-1, S.YAW_RATE])

    @property
    def wheel_speed(self) -> np.ndarray:
        """(N+1,) rad/s, the counter-rotation ω_w = (ω_R − ω_L)/2 (paper: Ω = ω_w r/d)."""
        return 0.5 * (self.x[:, S.WR_SPEED] - self.x[:, S.WL_SPEED])

    def _tmean(self, y):
        return float(np.trapezoid(y, self.t) / self.final_time) if self.final_time > 0 else float(y[0])

    @property
    def peak_yaw_rate(self) -> float:
        return float(np.max(np.abs(self.x[:, S.YAW_RATE])))

    @property
    def mean_yaw_rate(self) -> float:
        """rad/s, time average of |Ω| over phases 1–2."""
        return self._tmean(np.abs(self.x[:, S.YAW_RATE]))

    @property
    def peak_wheel_speed(self) -> float:
        return float(np.max(np.abs(self.wheel_speed)))

    @property
    def mean_wheel_speed(self) -> float:
        return self._tmean(np.abs(self.wheel_speed))

    @property
    def liftoff_yaw_rate(self) -> float:
        """rad/s, Ω at the lift-off node (``liftoff_time``; nan if the hull never leaves the floor)."""
        if not math.isfinite(self.liftoff_time):
            return math.nan
        k = int(np.argmin(np.abs(self.t - self.liftoff_time)))
        return float(self.x[k, S.YAW_RATE])

    @property
    def time_bounds_active(self) -> tuple[str, ...]:
        """Names of the phase-duration upper bounds that the solution sits on (the optimum may lie
        beyond them: e.g. ENERGY keeps falling with a longer rise when braking is free)."""
        out = []
        for name, T in (("lying_time_max", self.lying_time), ("rising_time_max", self.final_time - self.lying_time)):
            bound = self.settings.get(name)
            if isinstance(bound, (int, float)) and T >= bound * (1 - 1e-6):
                out.append(name)
        return tuple(out)

    def summary(self) -> dict:
        """Scalars for printing and JSON (SI units)."""
        out = {"vehicle": self.vehicle, "objective": self.objective, "status": self.status,
               "success": self.success, "iterations": self.iterations, "final_time": self.final_time,
               "final_theta": self.final_theta, "final_theta_dot": self.final_theta_dot,
               "final_yaw_rate": self.final_yaw_rate, "final_forward_speed": float(self.x[-1, S.V]),
               "peak_yaw_rate": self.peak_yaw_rate, "mean_yaw_rate": self.mean_yaw_rate,
               "liftoff_yaw_rate": self.liftoff_yaw_rate,
               "peak_wheel_speed": self.peak_wheel_speed, "mean_wheel_speed": self.mean_wheel_speed,
               "initial_guess": self.initial_guess, "solver_log": self.solver_log, "fallbacks": self.fallbacks,
               "time_bounds_active": list(self.time_bounds_active)}
        out.update({k: float(getattr(self, k)) for k in _SCALARS})
        return out

    # --- feed-forward reference ----------------------------------------------------------
    def reference(self, t):
        """(x_ref, u_ref) at time(s) ``t`` (s from the start of phase 1).

        x_ref: the nodes linearly interpolated; u_ref: the torque held on the interval that
        contains t (zero-order hold, as optimised).  t is clipped to [0, T]: before the start the
        first node and torque, from T on the final node and the last torque.  Scalar t gives
        (13,), (3,); an array of k times gives (k, 13), (k, 3).  Raises TrajectoryError for a
        trajectory that did not solve.
        """
        if not self.success:
            raise TrajectoryError(f"trajectory of {self.vehicle}: status {self.status}: not solved, no reference")
        tq = np.asarray(t, dtype=float)
        if not np.all(np.isfinite(tq)):
            raise TrajectoryError(f"reference: t = {t!r}: must be finite")
        tc = np.clip(np.atleast_1d(tq), self.t[0], self.t[-1])
        xr = np.stack([np.interp(tc, self.t, self.x[:, i]) for i in range(S.NX)], axis=-1)
        k = np.clip(np.searchsorted(self.t, tc, side="right") - 1, 0, len(self.u) - 1)
        ur = self.u[k]
        if tq.ndim == 0:
            return xr[0], ur[0]
        return xr, ur

    # --- files -----------------------------------------------------------------------------
    def _meta(self) -> dict:
        return {"format": _FORMAT, "version": _VERSION, "vehicle": self.vehicle, "objective": self.objective,
                "status": self.status, "success": self.success, "iterations": self.iterations,
                "state_names": list(S.STATE_NAMES), "state_units": list(S.STATE_UNITS),
                "input_names": list(S.INPUT_NAMES), "input_units": list(S.INPUT_UNITS),
                **{k: _finite_or_none(getattr(self, k)) for k in _SCALARS}, "initial_guess": self.initial_guess,
                "solver_log": self.solver_log, "fallbacks": self.fallbacks,
                "settings": self.settings}

    def to_json(self, path) -> Path:
        """Write the trajectory as JSON (atomic); returns the path."""
        data = self._meta() | {"t": self.t.tolist(), "x": self.x.tolist(), "u": self.u.tolist(),
                               "phase": self.phase.astype(int).tolist()}
        text = json.dumps(data, indent=1, allow_nan=False) + "\n"
        return _atomic(path, lambda p: Path(p).write_text(text, encoding="utf-8"))

    def to_npz(self, path) -> Path:
        """Write the trajectory as .npz (arrays + a JSON ``meta`` string; atomic); returns the path."""
        def write(p):
            with open(p, "wb") as fh:
                np.savez(fh, t=self.t, x=self.x, u=self.u, phase=self.phase,
                         meta=json.dumps(self._meta(), allow_nan=False))
        return _atomic(path, write)

    @classmethod
    def from_file(cls, path) -> "TiltupTrajectory":
        """Read a file written by :meth:`to_json` or :meth:`to_npz` (by suffix)."""
        path = Path(path)
        src = str(path)
        if not path.is_file():
            raise TrajectoryError(f"{src}: no such trajectory file")
        if path.suffix == ".npz":
            try:
                with np.load(path, allow_pickle=False) as z:
                    meta = json.loads(str(z["meta"]))
                    arrays = {k: np.array(z[k]) for k in _ARRAYS}
            except (OSError, ValueError, KeyError) as exc:
                raise TrajectoryError(f"{src}: not a trajectory .npz: {exc}") from None
        elif path.suffix == ".json":
            try:
                meta = json.loads(path.read_text(encoding="utf-8"))
            except (ValueError, UnicodeDecodeError) as exc:
                raise TrajectoryError(f"{src}: not valid JSON: {exc}") from None
            if not isinstance(meta, dict):
                raise TrajectoryError(f"{src}: top level = {type(meta).__name__}: must be an object")
            arrays = {}
            for k in _ARRAYS:
                if k not in meta:
                    raise TrajectoryError(f"{src}: {k} = None: missing")
                try:
                    arrays[k] = np.asarray(meta[k], dtype=float)
                except (TypeError, ValueError):
                    raise TrajectoryError(f"{src}: {k}: must be an array of numbers") from None
        else:
            raise TrajectoryError(f"{src}: suffix {path.suffix!r}: must be .json or .npz")
        return cls._from_parts(src, meta, arrays)

    @classmethod
    def _from_parts(cls, src, meta, arrays):
        if meta.get("format") != _FORMAT:
            raise TrajectoryError(f"{src}: format = {meta.get('format')!r}: must be {_FORMAT!r}")
        if meta.get("version") != _VERSION:
            raise TrajectoryError(f"{src}: version = {meta.get('version')!r}: must be {_VERSION}")
        t, x, u, ph = (np.asarray(arrays[k], dtype=float) for k in _ARRAYS)
        n = u.shape[0] if u.ndim == 2 else -1
        checks = (("t", t, (n + 1,)), ("x", x, (n + 1, S.NX)), ("u", u, (n, S.NU)), ("phase", ph, (n,)))
        for name, a, shape in checks:
            if n < 1 or a.shape != shape:
                raise TrajectoryError(f"{src}: {name}: shape {a.shape}: must be {shape if n >= 1 else '(N, 3), N >= 1'}")
            if not np.all(np.isfinite(a)):
                raise TrajectoryError(f"{src}: {name}: contains NaN or inf")
        if not np.all(np.diff(t) > 0):
            raise TrajectoryError(f"{src}: t: must be strictly increasing")
        if not np.all(np.isin(ph, (1, 2))):
            raise TrajectoryError(f"{src}: phase: entries must be 1 or 2")
        kw = {}
        for k, typ in (("vehicle", str), ("objective", str), ("status", str), ("success", bool), ("iterations", int)):
            val = meta.get(k)
            if not isinstance(val, typ) or (typ is int and isinstance(val, bool)):
                raise TrajectoryError(f"{src}: {k} = {val!r}: must be a {typ.__name__}")
            kw[k] = val
        if kw["objective"] not in {o.value for o in Objective}:
            raise TrajectoryError(f"{src}: objective = {kw['objective']!r}: must be time or energy")
        for k in _SCALARS:
            val = meta.get(k, "missing")
            if val is None:                     # written for nan / inf (strict JSON has neither)
                kw[k] = math.nan
                continue
            if isinstance(val, bool) or not isinstance(val, (int, float)):
                raise TrajectoryError(f"{src}: {k} = {val!r}: must be a number")
            kw[k] = float(val)
        for a in (t, x, u):
            a.setflags(write=False)
        ph = ph.astype(int)
        ph.setflags(write=False)
        for k, typ, default in (("initial_guess", str, ""), ("solver_log", str, ""), ("fallbacks", int, 0)):
            val = meta.get(k, default)
            if not isinstance(val, typ) or isinstance(val, bool):
                raise TrajectoryError(f"{src}: {k} = {val!r}: must be a {typ.__name__}")
            kw[k] = val
        return cls(t=t, x=x, u=u, phase=ph, settings=dict(meta.get("settings") or {}), **kw)


def _finite_or_none(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _atomic(path, write) -> Path:
    """Write through a temporary file in the same folder and os.replace (no half-written output)."""
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise TrajectoryError(f"{path}: the folder does not exist")
    return atomic_write(path, write)


# ---------------------------------------------------------------------------------------------
# Optimiser
# ---------------------------------------------------------------------------------------------

def _substeps(t_max: float, n: int, max_substep: float) -> int:
    return max(1, math.ceil(t_max / n / max_substep - 1e-9))


def _np(e) -> np.ndarray:
    return np.asarray(e, dtype=float).ravel()


def _rk4_np(fz, z, u, h):
    k1 = _np(fz(z, u)[0])
    k2 = _np(fz(z + 0.5 * h * k1, u)[0])
    k3 = _np(fz(z + 0.5 * h * k2, u)[0])
    k4 = _np(fz(z + h * k3, u)[0])
    return z + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def _servo_guess(pm: PhaseModel, st: OptimiserSettings, wf0: float, yaw_rate: float):
    """The paper's constant-Ω tilt-up through the phase dynamics: wheel speed servos at ∓Ω d/r and
    the flywheel held at ω_f0 (the plant's default servo gains, torques saturated), with the wheel
    torques scaled down where they would use more than 0.8 × ``friction_margin`` of the friction.

    Returns ((t, Z, U) lying, (t, Z, U) rising) sampled at the substeps: lying until every hull corner
    is off the floor (or ``lying_time_max``), rising until θ ≤ θ_f,max (or ``rising_time_max``).
    """
    v = pm.vehicle
    r, d = v.wheels.radius, v.wheels.half_track
    tmax = np.array([v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit])
    gain = np.array([1.0, 1.0, 0.05])           # N m s/rad, PlantSettings.servo_gain
    w_set = np.array([-yaw_rate * d / r, yaw_rate * d / r, wf0])
    cap = 0.8 * st.friction_margin
    mu = v.ground.friction

    def use(fz, z, u):
        _, nrm, grd, _, _ = fz(z, u)
        nrm, grd = _np(nrm), _np(grd)
        return max(math.hypot(grd[w], 0.5 * grd[2]) / max(mu * nrm[w], 1e-9) for w in (0, 1))

    def capped(fz, z, u):
        if use(fz, z, u) <= cap:
            return u
        lo, hi = 0.0, 1.0                       # bisection on the wheel-torque scale
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            if use(fz, z, np.r_[mid * u[:2], u[2]]) <= cap:
                lo = mid
            else:
                hi = mid
        return np.r_[lo * u[:2], u[2]]

    def run(fz, z0, stop, t_end, dt):
        n = max(1, int(math.ceil(t_end / dt)))
        Z = np.empty((n + 1, 5))
        U = np.zeros((n + 1, S.NU))
        Z[0] = z0
        k = 0
        while True:
            U[k] = capped(fz, Z[k], np.clip(gain * (w_set - _np(fz(Z[k], U[k])[3])), -tmax, tmax))
            if k == n or (k > 0 and stop(Z[k])):
                break
            Z[k + 1] = _rk4_np(fz, Z[k], U[k], dt)
            k += 1
        return np.arange(k + 1) * dt, Z[:k + 1], U[:k + 1]

    z0 = np.array([pm.theta_rest, 0.0, 0.0, 0.0, wf0])
    lying = run(pm.lying, z0, lambda z: float(np.min(_np(pm.heights(z[0])))) >= 0.0, st.lying_time_max,
                st.lying_substep)
    rising = run(pm.rising, lying[1][-1], lambda z: z[0] <= st.final_theta_max, st.rising_time_max,
                 st.rising_substep)
    return lying, rising


def _resample(t, Z, U, n, t_min):
    """States at n+1 equally spaced nodes over max(t[-1], t_min) and the mean torque of each interval."""
    T = max(float(t[-1]), t_min)
    tg = np.linspace(0.0, T, n + 1)
    Zg = np.stack([np.interp(tg, t, Z[:, i]) for i in range(Z.shape[1])], axis=1)
    Ug = np.empty((n, S.NU))
    for k in range(n):
        sel = (t >= tg[k]) & (t < tg[k + 1])
        Ug[k] = U[sel].mean(axis=0) if sel.any() else U[min(int(np.searchsorted(t, tg[k])), len(U) - 1)]
    return T, Zg, Ug


def _smooth_pos(p, eps):
    # s_ε(p) = ½ (p + √(p² + ε²)): smooth positive part of the motor power, W.
    return 0.5 * (p + ca.sqrt(p * p + eps * eps))


def optimise_tiltup(vehicle, *, objective: Objective | str = Objective.TIME,
                    settings: OptimiserSettings = OptimiserSettings(),
                    initial: "TiltupTrajectory | None" = None) -> TiltupTrajectory:
    """Optimise the tilt-up of ``vehicle`` (preset name, path or Vehicle) from lying at rest.

    ``initial``: a trajectory to start from (resampled onto this grid); by default the constant-Ω
    servo guess, and for ENERGY the time-optimal solution found from it first.  Returns a
    :class:`TiltupTrajectory`; check ``success`` and ``status`` (a failed solve is a result, not an
    exception).  Bad arguments raise InputError.
    """
    v = load_vehicle(vehicle)
    try:
        obj = objective if isinstance(objective, Objective) else Objective(objective)
    except ValueError:
        raise InputError(f"objective = {objective!r}: must be time or energy") from None
    if not isinstance(settings, OptimiserSettings):
        raise InputError(f"settings = {settings!r}: must be an OptimiserSettings")
    if initial is not None and (not isinstance(initial, TiltupTrajectory) or initial.vehicle != v.name):
        raise InputError(f"initial = {initial!r}: must be a TiltupTrajectory of vehicle {v.name!r}")
    st = settings
    wf0 = v.flywheel.nominal_speed if st.flywheel_speed is None else float(st.flywheel_speed)
    if wf0 > st.speed_margin * v.motors.flywheel.speed_limit:
        raise InputError(f"OptimiserSettings.flywheel_speed = {wf0!r}: above speed_margin x the flywheel motor "
                         f"speed limit ({st.speed_margin * v.motors.flywheel.speed_limit:.4g} rad/s)")
    pm = phase_model(v, st.contact)
    mu = v.ground.friction
    tau_max = np.array([v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit])
    w_max = st.speed_margin * np.array([v.motors.wheel.speed_limit] * 2 + [v.motors.flywheel.speed_limit])
    W = v.total_mass * v.gravity / 2        # N, a wheel's static load: the scale of the force constraints
    N1, N2 = st.lying_intervals, st.rising_intervals
    N = N1 + N2
    M1 = _substeps(st.lying_time_max, N1, st.lying_substep)
    M2 = _substeps(st.rising_time_max, N2, st.rising_substep)
    F1 = _rk4_interval(pm.lying, M1).map(N1)
    F2 = _rk4_interval(pm.rising, M2).map(N2)

    # ---- decision variables, scaled: z = o + s ∘ z̃ (ω_f about ω_f0), τ = τ_max ∘ ũ.
    # Lying, θ stays within a few mrad of the rest pose and θ̇ is small: scaled apart.
    o1, s1 = np.array([pm.theta_rest, 0.0, 0.0, 0.0, wf0]), np.array([0.01, 0.5, 5.0, 0.5, 50.0])
    o, s = np.array([0.0, 0.0, 0.0, 0.0, wf0]), np.array([1.0, 0.5, 5.0, 5.0, 50.0])
    opti = ca.Opti()
    Z1s = opti.variable(5, N1 + 1)
    Z2s = opti.variable(5, N2 + 1)
    Us = opti.variable(S.NU, N)
    T1 = opti.variable()
    T2 = opti.variable()
    Z1 = o1 + ca.diag(s1) @ Z1s
    Z2 = o + ca.diag(s) @ Z2s
    U = ca.diag(tau_max) @ Us
    U1, U2 = U[:, :N1], U[:, N1:]
    h1, h2 = T1 / N1, T2 / N2
    sN1, sN2 = ca.repmat(ca.DM(s1), N1, 1), ca.repmat(ca.DM(s), N2, 1)

    # Start lying at rest with the flywheel at ω_f0; shooting continuity; the phase junction.
    opti.subject_to((Z1[:, 0] - ca.DM([pm.theta_rest, 0.0, 0.0, 0.0, wf0])) / s1 == 0)
    E1, S1 = F1(Z1[:, :-1], U1, ca.repmat(h1, 1, N1))      # interval ends; substep states (5, N1·M1)
    E2, S2 = F2(Z2[:, :-1], U2, ca.repmat(h2, 1, N2))
    opti.subject_to(ca.vec(Z1[:, 1:] - E1) / sN1 == 0)
    opti.subject_to(ca.vec(Z2[:, 1:] - E2) / sN2 == 0)
    opti.subject_to((Z2[:, 0] - Z1[:, N1]) / s == 0)
    opti.subject_to(opti.bounded(-1.0, ca.vec(Us), 1.0))
    opti.subject_to(opti.bounded(st.phase_time_min, T1, st.lying_time_max))
    opti.subject_to(opti.bounded(st.phase_time_min, T2, st.rising_time_max))

    def friction_excess(normal, ground):
        """(2, n): (√(λ_x,w² + (λ_y/2)² + δ_F²) − m_μ μ N_w) / W for w = L, R; ≤ 0 within the cone."""
        return ca.vertcat(*[(ca.sqrt(ground[w, :] ** 2 + (0.5 * ground[2, :]) ** 2 + _FRICTION_D ** 2)
                             - st.friction_margin * mu * normal[w, :]) / W for w in (0, 1)])

    # Friction at every RK4 substep and at the end of each interval, with that interval's torque:
    # after a torque step the hull unloads within milliseconds and the wheel forces with it, so the
    # interval ends alone let the replay slip.
    for fz, Sub, Zp, Up, Np, Mp in ((pm.lying, S1, Z1, U1, N1, M1), (pm.rising, S2, Z2, U2, N2, M2)):
        _, nrm, grd, _, _ = fz.map(Np * Mp)(Sub, ca.repmat(Up, Mp, 1).reshape((S.NU, Np * Mp)))
        opti.subject_to(ca.vec(friction_excess(nrm, grd)) <= 0)
        _, nrm, grd, _, _ = fz.map(Np)(Zp[:, 1:], Up)
        opti.subject_to(ca.vec(friction_excess(nrm, grd)) <= 0)

    # Hull: off the floor from the junction on (all corners), and no corner but the lying edge
    # below the floor while lying.
    H2 = pm.heights.map(N2 + 1)(Z2[0, :])
    opti.subject_to(ca.vec(H2) >= 0)
    rows = _touching_rows(pm)
    free = np.flatnonzero(~np.isin(np.arange(8), rows))
    H1 = pm.heights.map(N1)(Z1[0, :-1])
    opti.subject_to(ca.vec(H1[free.tolist(), :]) >= 0)
    opti.subject_to(ca.vec(H1[rows, :]) <= _HOVER)
    # Motor speed limits at every node.
    zero = ca.DM.zeros(3, 1)
    Wn = ca.horzcat(pm.lying.map(N1)(Z1[:, :-1], ca.repmat(zero, 1, N1))[3],
                    pm.rising.map(N2 + 1)(Z2, ca.repmat(zero, 1, N2 + 1))[3])            # (3, N+1)
    opti.subject_to(opti.bounded(-1.0, ca.vec(Wn / w_max), 1.0))
    # Final set.
    zf = Z2[:, N2]
    opti.subject_to(opti.bounded(st.final_theta_min, zf[0], st.final_theta_max))
    opti.subject_to(opti.bounded(-st.final_forward_speed, zf[1], st.final_forward_speed))
    opti.subject_to(opti.bounded(-st.final_yaw_rate, zf[2], st.final_yaw_rate))
    opti.subject_to(opti.bounded(-st.final_theta_dot, zf[3], st.final_theta_dot))

    hk = ca.horzcat(ca.repmat(h1, 1, N1), ca.repmat(h2, 1, N2))        # (1, N) interval lengths
    reg = ca.sum2(hk * ca.sum1(Us ** 2))                                # ∫ Σ (τ_i/τ_max,i)² dt
    # Motor power τ_i ω_i at both ends of each interval (trapezoid), driving part only.
    P0, P1 = U * Wn[:, :-1], U * Wn[:, 1:]
    energy = ca.sum2(0.5 * hk * ca.sum1(_smooth_pos(P0, st.power_epsilon) + _smooth_pos(P1, st.power_epsilon)))
    goals = {Objective.TIME: T1 + T2 + st.torque_weight * reg, Objective.ENERGY: energy + st.torque_weight * reg}

    # ---- initial guess: a given trajectory, or the constant-Ω tilt-up at the reduced model's yaw rate.
    if initial is not None:
        T1g, Z1g, U1g, T2g, Z2g, U2g = _guess_from(initial, N1, N2, st)
        start = f"{initial.objective} trajectory ({initial.status})"
    else:
        yaw_guess = (st.guess_yaw_rate if st.guess_yaw_rate is not None
                     else abs(analyse(v, flywheel_speed=wf0).yaw_rate))
        (g1t, g1Z, g1U), (g2t, g2Z, g2U) = _servo_guess(pm, st, wf0, yaw_guess)
        T1g, Z1g, U1g = _resample(g1t, g1Z, g1U, N1, st.phase_time_min)
        T2g, Z2g, U2g = _resample(g2t, g2Z, g2U, N2, st.phase_time_min)
        start = f"constant yaw rate {yaw_guess:.4g} rad/s"
    opti.set_initial(Z1s, ((Z1g - o1) / s1).T)
    opti.set_initial(Z2s, ((Z2g - o) / s).T)
    opti.set_initial(Us, (np.vstack([U1g, U2g]) / tau_max).T)
    opti.set_initial(T1, min(T1g, st.lying_time_max))
    opti.set_initial(T2, min(T2g, st.rising_time_max))
    ipopt = {"print_level": st.print_level, "sb": "yes", "max_iter": st.max_iter, "tol": st.tol,
             "acceptable_tol": st.acceptable_tol, "acceptable_iter": 10, "max_cpu_time": st.max_cpu_time,
             "mu_strategy": st.mu_strategy}

    def solve(goal: Objective, warm: bool, hess: str):
        opti.minimize(goals[goal])
        opts = dict(ipopt, hessian_approximation=hess)
        if warm:
            # From a solved neighbour: keep its multipliers and start the barrier small.
            opts.update(warm_start_init_point="yes", mu_init=1e-4, warm_start_bound_push=1e-6,
                        warm_start_mult_bound_push=1e-6)
        opti.solver("ipopt", {"print_time": False}, opts)
        try:
            sol = opti.solve()
        except RuntimeError:
            # Opti raises on every non-success return status; that status is what the caller gets.
            sol = opti.debug
        stats = opti.stats()
        status = str(stats.get("return_status", "unknown"))
        it = int(stats.get("iter_count", -1))
        log.append(f"{goal.value}: {hess} Hessian, {status} ({it} iterations)")
        return sol, status, it, stats

    def solve_auto(goal: Objective, warm: bool):
        """``hessian = auto``: L-BFGS for TIME (measured: the same optimum in ~150 iterations and ~5 s,
        against ~30 s with the exact Hessian), exact for ENERGY (L-BFGS hit 500 iterations); a failed
        L-BFGS solve is repeated once with the exact Hessian from its last iterate (on the paper
        prototype that turns an iteration cap into ipopt's local-infeasibility verdict)."""
        nonlocal fallbacks
        if st.hessian != "auto":
            return solve(goal, warm, st.hessian)
        hess = "limited-memory" if goal is Objective.TIME else "exact"
        sol, status, it, stats = solve(goal, warm, hess)
        if status in SUCCESS_STATUSES or hess == "exact":
            return sol, status, it, stats
        fallbacks += 1
        opti.set_initial(sol.value_variables())
        sol, status, it2, stats = solve(goal, False, "exact")
        return sol, status, it + it2, stats

    log: list[str] = []
    fallbacks = 0
    t0 = time.perf_counter()
    iters = 0
    if obj is Objective.ENERGY and initial is None:
        # The energy problem from the servo guess strays into the hull-hovering region and stalls
        # there; from the time-optimal trajectory (feasible) it converges.
        sol, status0, it0, _ = solve_auto(Objective.TIME, warm=False)
        iters += it0
        start = f"time-optimal solve ({status0}, {it0} iterations) from {start}"
        if status0 in SUCCESS_STATUSES:
            opti.set_initial(sol.value_variables())
            opti.set_initial(opti.lam_g, sol.value(opti.lam_g))
        sol, status, it, stats = solve_auto(obj, warm=status0 in SUCCESS_STATUSES)
    else:
        sol, status, it, stats = solve_auto(obj, warm=False)
    iters += it
    wall = time.perf_counter() - t0
    inf_pr = stats.get("iterations", {}).get("inf_pr", [])
    viol = float(inf_pr[-1]) if len(inf_pr) else math.nan
    z1 = np.asarray(sol.value(Z1)).reshape(5, N1 + 1)
    z2 = np.asarray(sol.value(Z2)).reshape(5, N2 + 1)
    u = np.asarray(sol.value(U)).reshape(S.NU, N).T
    return _build_result(pm, obj, st, status, iters, viol, wall, float(sol.value(goals[obj])), z1, z2, u,
                         float(sol.value(T1)), float(sol.value(T2)), M1, M2, wf0, tau_max, start,
                         "; ".join(log), fallbacks)


def _guess_from(traj: "TiltupTrajectory", N1: int, N2: int, st: OptimiserSettings):
    """Nodes and interval torques of a stored trajectory, resampled onto this grid."""
    T1 = float(np.clip(traj.lying_time, st.phase_time_min, st.lying_time_max))
    T2 = float(np.clip(traj.final_time - traj.lying_time, st.phase_time_min, st.rising_time_max))
    z = traj.x[:, _Z_IDX]
    out = []
    for t0, T, n in ((0.0, T1, N1), (T1, T2, N2)):
        tg = t0 + np.linspace(0.0, T, n + 1)
        Zg = np.stack([np.interp(tg, traj.t, z[:, i]) for i in range(5)], axis=1)
        mid = 0.5 * (tg[:-1] + tg[1:])
        k = np.clip(np.searchsorted(traj.t, mid, side="right") - 1, 0, len(traj.u) - 1)
        out += [T, Zg, np.array(traj.u[k])]
    return tuple(out)


def _touching_rows(pm: PhaseModel) -> list[int]:
    allc = hull_corners(pm.vehicle)
    return [i for i, c in enumerate(allc) if any(np.allclose(c, t) for t in pm.corners)]


def _build_result(pm, obj, st, status, iters, viol, wall, objv, z1, z2, u, T1, T2, M1, M2, wf0, tau_max, start,
                  solver_log, fallbacks):
    """Full states, positions and the checked figures of a solution (evaluated anew, not taken from the NLP)."""
    v = pm.vehicle
    N1, N2 = z1.shape[1] - 1, z2.shape[1] - 1
    N = N1 + N2
    mu = v.ground.friction
    h = np.r_[np.full(N1, T1 / N1), np.full(N2, T2 / N2)]
    t = np.r_[0.0, np.cumsum(h)]
    phase = np.r_[np.ones(N1, int), np.full(N2, 2, int)]
    Z = np.hstack([z1[:, :N1], z2]).T                       # (N+1, 5), the junction node once
    x = np.empty((N + 1, S.NX))
    for k in range(N + 1):
        x[k] = _np(pm.full(Z[k]))
    # Positions (ψ, x, y, wheel angles): RK4 of the kinematics along each interval with the same
    # substeps; the wheel forces at every substep start and at each interval end.
    fric, normals = [], []

    def wheel_check(fz, z, uk):
        _, nrm, grd, _, _ = fz(z, uk)
        nrm, grd = _np(nrm), _np(grd)
        normals.extend(nrm)
        for w in (0, 1):
            fric.append(math.hypot(grd[w], 0.5 * grd[2]) / max(mu * nrm[w], 1e-12))

    pos = np.zeros(5)
    x[0, [S.YAW, S.X, S.Y, S.WL_ANG, S.WR_ANG]] = pos
    for k in range(N):
        fz, m = (pm.lying, M1) if phase[k] == 1 else (pm.rising, M2)

        def ext(e, uk=u[k], fz=fz):
            xs = _np(pm.full(e[:5]))
            psi = e[5]
            return np.r_[_np(fz(e[:5], uk)[0]), xs[S.YAW_RATE], xs[S.V] * math.cos(psi), xs[S.V] * math.sin(psi),
                         xs[S.WL_SPEED], xs[S.WR_SPEED]]
        e = np.r_[Z[k], pos]
        hs = h[k] / m
        for _ in range(m):
            wheel_check(fz, e[:5], u[k])
            k1 = ext(e)
            k2 = ext(e + 0.5 * hs * k1)
            k3 = ext(e + 0.5 * hs * k2)
            k4 = ext(e + hs * k3)
            e = e + hs / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        wheel_check(fz, Z[k + 1], u[k])
        pos = e[5:]
        x[k + 1, [S.YAW, S.X, S.Y, S.WL_ANG, S.WR_ANG]] = pos
    ws = x[:, [S.WL_SPEED, S.WR_SPEED, S.FW_SPEED]]
    w_lim = np.array([v.motors.wheel.speed_limit] * 2 + [v.motors.flywheel.speed_limit])
    # Exact positive part of the motor power, trapezoid over each interval with its held torque.
    energy = float(np.sum(0.5 * h * np.sum(np.maximum(0.0, u * ws[:-1]) + np.maximum(0.0, u * ws[1:]), axis=1)))
    clear = np.array([float(np.min(_np(pm.heights(x[k, S.THETA])))) for k in range(N + 1)])
    off = np.flatnonzero(clear >= -1e-6)      # the NLP holds the hull-off constraint to its tolerance
    liftoff = float(t[off[0]]) if off.size else math.nan
    I1p = v.flywheel.axial_inertia
    for a in (t, x, u, phase):
        a.setflags(write=False)
    return TiltupTrajectory(
        vehicle=v.name, objective=obj.value, status=status, success=status in SUCCESS_STATUSES, iterations=iters,
        t=t, x=x, u=u, phase=phase, objective_value=objv, lying_time=T1, liftoff_time=liftoff,
        spin_up_time=I1p * wf0 / v.motors.flywheel.torque_limit, spin_up_energy=0.5 * I1p * wf0 ** 2,
        energy=energy, torque_squared=float(np.sum(h * np.sum(u * u, axis=1))),
        max_torque_use=float(np.max(np.abs(u) / tau_max)), max_speed_use=float(np.max(np.abs(ws) / w_lim)),
        max_friction_use=float(max(fric)), min_normal_load=float(min(normals)),
        min_hull_clearance=float(np.min(clear[N1:])), constraint_violation=viol, solve_time=wall,
        initial_guess=start, solver_log=solver_log, fallbacks=fallbacks, settings=st.to_json())


# ---------------------------------------------------------------------------------------------
# Open-loop replay on the numpy plant
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Replay:
    """The optimiser's torques replayed open loop on plants.multibody.Plant (states at its nodes)."""
    t: np.ndarray          #: (N+1,) s, the trajectory's nodes
    x: np.ndarray          #: (N+1, 13) plant states
    slipping: np.ndarray   #: (N,) bool, a wheel slipped during the interval

    @property
    def final_theta(self) -> float:
        return float(self.x[-1, S.THETA])


def replay_open_loop(traj: TiltupTrajectory, *, dt_max: float = 5.0e-4, x0=None) -> Replay:
    """Hold each of ``traj.u`` for its interval (zero-order hold) on the full numpy plant (contact,
    slip and motor limits inside), starting from the plant's own rest pose lying with the flywheel
    at ``traj``'s initial speed (plants.scenario.resting_state) unless ``x0`` is given.  The RK4 step
    is the largest ≤ ``dt_max`` that divides each interval, so the grid matches exactly."""
    if not (math.isfinite(dt_max) and dt_max > 0):
        raise InputError(f"dt_max = {dt_max!r}: must be finite and > 0")
    model = PlantModel.from_vehicle(traj.vehicle, 1)
    x = (resting_state(traj.vehicle, flywheel_speed=float(traj.x[0, S.FW_SPEED])) if x0 is None
         else np.array(x0, dtype=float))
    n = len(traj.u)
    X = np.empty((n + 1, S.NX))
    slip = np.zeros(n, dtype=bool)
    X[0] = x
    stick = None
    for k in range(n):
        h = float(traj.t[k + 1] - traj.t[k])
        m = max(1, math.ceil(h / dt_max - 1e-9))
        plant = Plant(model, PlantSettings(dt=h / m))
        plant.reset(X[k])
        if stick is not None:
            plant.stick = stick            # carry the wheels' stick/slip modes across intervals
        xk, sl = plant.step(traj.u[k][None], h)
        stick = plant.stick.copy()
        X[k + 1] = xk[0]
        slip[k] = sl[0]
    return Replay(t=np.array(traj.t), x=X, slipping=slip)
