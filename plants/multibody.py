"""The full nonlinear plant: chassis, flywheel and two wheels, with floor contact, friction and motor limits.

Equations of motion come from ``plants/generated/dynamics.py`` (Kane's method, see plants/derive.py):
``M(θ) u̇ = f(θ, u) + Σ J_kᵀ F_k + e_f τ_f + e_L τ_L + e_R τ_R`` in the 9 unconstrained speeds.
Here the roll and height speeds are held at zero by the wheels (no roll degree of freedom: the
wheels never leave the floor; a negative normal load is flagged ``wheel_lift``), leaving the 7
speeds of :mod:`plants.state` (indices 6..12).  Each evaluation solves one linear system per trial
for the accelerations, the wheel normal loads N_L, N_R and the wheel ground forces λ:

    [ M_FF   0      −J_tFᵀ  −D ] [u̇_F]   [f_F + Q_hull,F + τ]
    [ M_CF  −J_NCᵀ  −J_tCᵀ   0 ] [ N ] = [f_C + Q_hull,C    ]
    [ rows per wheel: stick or slip ] [ λ ]   [ −β J u  or 0     ]
    [ G      0       0       0 ] [ μ_h]   [ −β (G u − target) ]

*Stick*: the contact velocity row J u̇ = −β J u (no slip, Baumgarte-stabilised).  *Slip*: regularised
Coulomb friction λ = −μ N s/√(|s|² + v_ε²), linear in N, with s the contact slip velocity.  A
sticking wheel whose demand |λ| exceeds μN starts slipping; a slipping wheel re-sticks when
|s| < ``stick_velocity``; the mode is updated once per integrator step and recorded as ``slipping``.
With both wheels sticking the lateral constraint appears once and the lateral force is shared
equally (the rigid model leaves the split undetermined).  Optional ideal *holds* (G, D) model
motors or fixtures that hold speeds exactly, with their effort μ_h as unknowns (tests and the
paper's open-loop model).

The hull (a box from the vehicle file) meets the floor at its 8 corners through a one-sided
spring–damper (stiffness ``hull_stiffness`` per corner) with regularised Coulomb friction.

Motors: torque saturates at ±τ_max; in the driving direction the available torque tapers linearly
to zero over the last ``speed_taper`` fraction of the speed limit (braking always gets full torque).
Optional speed servos: τ = K (ω_set − ω) before the limits.

Two evaluation paths give the same ẋ and Aux to rounding (tests/test_multibody.py): the general
one above (any contact mode, holds; the reference) and, when every trial rolls without a hold, the
rolling fast path at the end of this module (generated polynomial in sin θ, cos θ and the speeds
with per-model coefficients κ, a 3×3 LDLᵀ, no per-trial matrices; see plants/derive.py).

Integrator: classic RK4 at a fixed step ``dt`` (default 0.5 ms, four substeps of the 2 ms control
period); the contact modes are frozen within a step.  On the fast path the step runs on the
transposed state (13, n) and the contact forces are evaluated only at the first stage (the only
Aux it returns).  The step is set by the stiffest regularised
terms (the wheel slip law, slope μN/v_ε on the wheel's effective mass I_w/r², and the hull spring).
Measured on the reference tilt-up from lying with slip and hull contact (tests/test_multibody.py,
``test_integrator_converges_with_contact_and_slip``): θ after 0.5 s (36.2°) differs from a
0.125 ms run by 8.3° at 2 ms, 2.0° at 1 ms, 0.0002° at 0.5 ms and 0.001° at 0.25 ms (below 1 ms
the difference is set by when the contact and slip modes switch, not by the RK4 truncation).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import state as S
from .checks import InputError, as_array
from .generated import dynamics as dyn
from .vehicle import load_vehicle

NP = len(dyn.PARAM_NAMES)
_F = np.array([0, 1, 4, 5, 6, 7, 8])     # free speeds among the 9 (v, v_lat, Ω, θ̇, ω_f, ω_L, ω_R)
_C = np.array([2, 3])                     # held speeds (v_z, φ̇): their rows give the normal loads
# Index of each torque's generalised force among the free speeds (ω_f, ω_L, ω_R).
_TAU_ROWS = np.array([5, 6, 4])           # order of plants.state inputs: left, right, flywheel


class _NumpyBackend:
    sin = staticmethod(np.sin)
    cos = staticmethod(np.cos)


NUMPY = _NumpyBackend()


def plant_parameters(vehicle) -> np.ndarray:
    """The parameter vector p (order ``dynamics.PARAM_NAMES``) of a vehicle."""
    v = load_vehicle(vehicle)
    c, f, w = v.chassis, v.flywheel, v.wheels
    vals = dict(g=v.gravity, m_c=c.mass, c_x=c.com[0], c_y=c.com[1], c_z=c.com[2],
                I_cx=c.inertia[0], I_cy=c.inertia[1], I_cz=c.inertia[2],
                m_f=f.mass, f_x=f.position[0], f_y=f.position[1], f_z=f.position[2],
                I_fa=f.axial_inertia, I_ft=f.transverse_inertia,
                r=w.radius, d=w.half_track, m_w=w.mass, I_wa=w.axial_inertia, I_wt=w.transverse_inertia)
    return np.array([vals[n] for n in dyn.PARAM_NAMES])


def hull_corners(vehicle) -> np.ndarray:
    """(8, 3) body-frame corners of the box hull, m."""
    v = load_vehicle(vehicle)
    lo, hi = v.chassis.hull_min, v.chassis.hull_max
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])


@dataclass(frozen=True)
class ContactSettings:
    hull_stiffness: float = 1.0e4     #: N/m, per hull corner
    hull_damping: float = 150.0       #: N s/m, per hull corner
    slip_velocity: float = 0.05       #: m/s, v_ε of the regularised Coulomb law (wheels and hull)
    stick_velocity: float = 0.05      #: m/s, a slipping wheel re-sticks below this slip speed
    baumgarte: float = 40.0           #: 1/s, drift correction of the velocity constraints
    hull: bool = True                 #: include hull–floor contact

    def __post_init__(self):
        for name in ("hull_stiffness", "hull_damping", "slip_velocity", "stick_velocity", "baumgarte"):
            if not getattr(self, name) >= 0 or not np.isfinite(getattr(self, name)):
                raise InputError(f"ContactSettings.{name} = {getattr(self, name)!r}: must be finite and >= 0")


@dataclass(frozen=True)
class Hold:
    """Ideal holds: speeds ``speeds`` (state indices) held at ``targets`` by generalised forces along
    ``forces`` (state indices of speeds whose equations receive the holding effort)."""
    speeds: tuple[int, ...]
    forces: tuple[int, ...]
    targets: tuple[float, ...]

    def __post_init__(self):
        if not (len(self.speeds) == len(self.forces) == len(self.targets)):
            raise InputError("Hold: speeds, forces and targets must have the same length")
        for i in (*self.speeds, *self.forces):
            if not S.V <= i <= S.WR_SPEED:
                raise InputError(f"Hold: index {i} is not a speed of plants.state")


_R_IDX = dyn.PARAM_NAMES.index("r")
_D_IDX = dyn.PARAM_NAMES.index("d")
_TAU_FLR = [S.TAU_FW, S.TAU_WL, S.TAU_WR]   # input columns in the order of the state rows 10:13


def _hull_free_interval(corners, r):
    """(2, n) rad: the pitch interval (lo, hi) around θ = 0 in which no hull corner is below the floor.

    Corner (x, z) (body frame) with the wheels on the floor is at height r + z cos θ − x sin θ =
    r + ρ cos(θ + φ), ρ = √(x² + z²), φ = atan2(x, z); it is below the floor while θ + φ lies in
    (π − w, π + w) mod 2π, w = arccos(r / ρ) (never if ρ ≤ r).  The interval is shrunk by 1e-9 rad
    against rounding; lo = hi = 0 if a corner is below the floor upright.
    """
    x, z = corners[:, :, 0], corners[:, :, 2]
    rho = np.hypot(x, z)
    phi = np.arctan2(x, z)
    w = np.arccos(np.clip(r[:, None] / np.maximum(rho, 1e-300), -1.0, 1.0))
    touch = rho > r[:, None]
    two_pi = 2.0 * np.pi
    start = np.mod(np.pi - w - phi, two_pi)        # first contact going up from θ = 0
    end = np.mod(-(np.pi + w - phi), two_pi)       # first contact going down, as a positive distance
    hi = np.min(np.where(touch, start, np.inf), axis=1)
    lo = -np.min(np.where(touch, end, np.inf), axis=1)
    inside = np.any(touch & (np.mod(phi + w - np.pi, two_pi) < 2 * w), axis=1)   # 0 inside a contact arc
    hi = np.where(inside, 0.0, np.minimum(hi, 4 * np.pi) - 1e-9)
    lo = np.where(inside, 0.0, np.maximum(lo, -4 * np.pi) + 1e-9)
    return np.stack([lo, hi])


@dataclass(frozen=True)
class PlantModel:
    """Per-trial parameters of a batch of n plants (arrays with a leading trial axis).

    ``p``, ``corners``, ``tau_max`` and ``speed_max`` are validated and stored read-only: the
    parameter-only coefficients κ of the rolling fast path (``dynamics.rolling_coefficients``), the
    hull-free pitch interval and the transposed motor limits are derived from them once, here.  To
    change them build a new model (``dataclasses.replace``).  ``mu`` is read at every evaluation.
    """
    p: np.ndarray            #: (n, NP) dynamics parameters (SI, order dynamics.PARAM_NAMES)
    mu: np.ndarray           #: (n,) friction coefficient
    tau_max: np.ndarray      #: (n, 3) N m, motor torque limits (left, right, flywheel)
    speed_max: np.ndarray    #: (n, 3) rad/s, motor speed limits
    corners: np.ndarray      #: (n, 8, 3) m, hull corners, body frame
    contact: ContactSettings = field(default_factory=ContactSettings)
    speed_taper: float = 0.05  #: fraction of the speed limit over which the driving torque tapers to 0
    kappa: tuple = field(init=False, repr=False, compare=False)          #: κ_j, each (n,), read-only
    hull_free: np.ndarray = field(init=False, repr=False, compare=False)  #: (2, n) rad: no hull contact for lo < θ < hi
    motor_t: tuple = field(init=False, repr=False, compare=False)        #: (τ_max, ω_max, 1/(taper ω_max)), each (3, n), rows (f, L, R)
    kappa_g: tuple = field(init=False, repr=False, compare=False)        #: κ_g of the general path, each (n,), read-only
    aug0: np.ndarray = field(init=False, repr=False, compare=False)      #: (n, 13, 13) θ-independent part of the general path's matrix

    def __post_init__(self):
        p = np.array(self.p, dtype=float)
        if p.ndim != 2 or p.shape[1] != NP or p.shape[0] < 1:
            raise InputError(f"PlantModel.p: shape {p.shape}: must be (n, {NP}) with n >= 1")
        n = p.shape[0]
        if not np.all(np.isfinite(p)):
            raise InputError("PlantModel.p: must be finite")
        arrays = {"p": p}
        for name, shape in (("corners", (n, 8, 3)), ("tau_max", (n, 3)), ("speed_max", (n, 3))):
            a = np.array(getattr(self, name), dtype=float)
            if a.shape != shape or not np.all(np.isfinite(a)):
                raise InputError(f"PlantModel.{name}: shape {a.shape}: must be finite, shape {shape}")
            arrays[name] = a
        if np.shape(self.mu) != (n,):
            raise InputError(f"PlantModel.mu: shape {np.shape(self.mu)}: must be ({n},)")
        if not (0 < self.speed_taper <= 1):
            raise InputError(f"PlantModel.speed_taper = {self.speed_taper!r}: must be in (0, 1]")
        if not np.all(arrays["speed_max"] > 0):
            raise InputError("PlantModel.speed_max: must be > 0")
        for name, a in arrays.items():
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        kap = tuple(np.broadcast_to(np.asarray(c, dtype=float), (n,)).copy()
                    for c in dyn.rolling_coefficients(np.ascontiguousarray(p.T), self.contact.baumgarte))
        smax = np.ascontiguousarray(arrays["speed_max"][:, _TAU_FLR].T)
        motor = (np.ascontiguousarray(arrays["tau_max"][:, _TAU_FLR].T), smax, 1.0 / (self.speed_taper * smax))
        free = _hull_free_interval(arrays["corners"], p[:, _R_IDX])
        kap_g = tuple(np.broadcast_to(np.asarray(c, dtype=float), (n,)).copy()
                      for c in dyn.general_coefficients(np.ascontiguousarray(p.T)))
        aug0 = _general_template(p, kap_g)
        for a in (*kap, *motor, free, *kap_g, aug0):
            a.setflags(write=False)
        object.__setattr__(self, "kappa", kap)
        object.__setattr__(self, "motor_t", motor)
        object.__setattr__(self, "hull_free", free)
        object.__setattr__(self, "kappa_g", kap_g)
        object.__setattr__(self, "aug0", aug0)

    @property
    def n(self) -> int:
        return self.p.shape[0]

    @classmethod
    def from_vehicles(cls, vehicles, contact: ContactSettings | None = None, **kw) -> "PlantModel":
        vs = [load_vehicle(v) for v in vehicles]
        return cls(p=np.stack([plant_parameters(v) for v in vs]),
                   mu=np.array([v.ground.friction for v in vs]),
                   tau_max=np.array([[v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit] for v in vs]),
                   speed_max=np.array([[v.motors.wheel.speed_limit] * 2 + [v.motors.flywheel.speed_limit] for v in vs]),
                   corners=np.stack([hull_corners(v) for v in vs]), contact=contact or ContactSettings(), **kw)

    @classmethod
    def from_vehicle(cls, vehicle, n: int = 1, **kw) -> "PlantModel":
        return cls.from_vehicles([load_vehicle(vehicle)] * n, **kw)


def _pget(p, name):
    return p[:, dyn.PARAM_NAMES.index(name)]


# --- motors ---------------------------------------------------------------------------------

def motor_torque(tau_cmd, speeds, tau_max, speed_max, taper=0.05):
    """Applied motor torque (n, 3) after the torque limit and the speed taper (N m)."""
    tau = np.clip(tau_cmd, -tau_max, tau_max)
    # Fraction of torque available in the driving direction near the speed limit.
    avail = np.clip((speed_max - np.abs(speeds)) / (taper * speed_max), 0.0, 1.0)
    driving = tau * speeds > 0
    return np.where(driving, tau * avail, tau)


def motor_speeds(x):
    """Motor speeds relative to the chassis in input order (left, right, flywheel), rad/s."""
    return x[:, [S.WL_SPEED, S.WR_SPEED, S.FW_SPEED]]


# --- right-hand side -------------------------------------------------------------------------

def _u9(x):
    n = x.shape[0]
    u = np.zeros((n, 9))
    u[:, _F] = x[:, S.V:]
    return u


# Position of each of the 9 speeds among the general path's unknowns: F rows/columns 0..6, C rows 7, 8.
_POS = {int(j): i for i, j in enumerate(_F)} | {int(c): 7 + i for i, c in enumerate(_C)}


def _mass_slots(pairs):
    """(row, column, mirrored) in the general path's matrix of M's (row, column) entries; F×F entries
    are given as the lower triangle and mirrored (M is symmetric), C×F ones are the normal-load rows."""
    held = {int(c) for c in _C}
    return tuple((_POS[r], _POS[c], r not in held and r != c) for r, c in pairs)


_MASS_CONSTANT = _mass_slots(dyn.GENERAL_MASS_CONSTANT)
_MASS_VARYING = _mass_slots(dyn.GENERAL_MASS_VARYING)
# The same slots flattened for one fancy-indexed write: target rows, columns, and the index of the
# ``general_mass`` entry each takes (a mirrored entry appears twice).
_MV = [(i, j, e) for e, (i, j, mirrored) in enumerate(_MASS_VARYING) for (i, j) in ([(i, j), (j, i)] if mirrored else [(i, j)])]
_MV_ROWS, _MV_COLS, _MV_SRC = (np.array(c) for c in zip(*_MV))
# f's entries that are not literal zeros on the wheel manifold (evaluated once, at θ = 0.3, unit speeds
# and coefficients) and their rows.
_FORCING_NONZERO = tuple(i for i, e in enumerate(dyn.general_forcing(np.sin(0.3), np.cos(0.3), *[1.0] * 7,
                                                                     [1.0] * dyn.N_GENERAL_COEFFICIENTS))
                         if not (type(e) is int and e == 0))          # the generated code's literal zeros
_FORCING_ROWS = np.array([_POS[i] for i in _FORCING_NONZERO])


def _put_mass(A, slots, entries):
    for (i, j, mirrored), e in zip(slots, entries):
        A[:, i, j] = e
        if mirrored:
            A[:, j, i] = e


def _general_template(p, kappa_g) -> np.ndarray:
    """(n, 13, 13): the θ-independent part of the general path's matrix (module docstring): the
    wheel contact Jacobian blocks −J_tᵀ, −J_NCᵀ and the constant entries of M."""
    J = wheel_contact_jacobian(p)              # (n, 6, 9): xL, xR, yL, yR, zL, zR
    A = np.zeros((p.shape[0], 13, 13))
    A[:, :7, 9:13] = -np.transpose(J[:, :4, _F], (0, 2, 1))
    A[:, 7:9, 9:13] = -np.transpose(J[:, :4, _C], (0, 2, 1))
    A[:, 7:9, 7:9] = -np.transpose(J[:, 4:6, _C], (0, 2, 1))
    _put_mass(A, _MASS_CONSTANT, dyn.general_mass_constant(kappa_g))
    return A


def _hull_forces(theta, u9, p, corners, mu, contact: ContactSettings):
    """Generalised hull-contact force (n, 9) and the total normal force on the hull (n,).

    Each corner c below the floor (penetration δ = −(r + height) > 0) pushes with
    F_n = max(0, k δ − c_d ż) and drags with the regularised Coulomb force −μ F_n v_t / √(|v_t|² + v_ε²)
    (v = J_c u its heading-frame velocity); Q = Σ_c J_cᵀ F_c.  Computed with corners on the first
    axis, (8, n), by the generated ``point_velocity`` (J_c u) and ``point_generalised_force`` (J_cᵀ F).
    """
    n = theta.shape[0]
    cx, cy, cz = (np.ascontiguousarray(corners[:, :, k].T) for k in range(3))   # (8, n)
    pt = np.ascontiguousarray(p.T)
    h = pt[_R_IDX] + dyn.point_height(theta, cx, cy, cz, pt, NUMPY)[0]
    pen = -h
    touching = pen > 0
    rows = np.flatnonzero(touching.any(axis=1))
    if not len(rows):
        return np.zeros((n, 9)), np.zeros(n)
    if len(rows) < 8:
        # Only the corners that touch in some trial (typically the 2 or 4 of one edge or face).
        cx, cy, cz, pen, touching = cx[rows], cy[rows], cz[rows], pen[rows], touching[rows]
    c = contact
    # v = J_c u  (heading-frame components x, y, z of each corner's velocity)
    vx, vy, vz = dyn.point_velocity(theta, cx, cy, cz, *u9[:, _F].T, pt, NUMPY)
    # F_n = max(0, k δ − c_d ż) where touching
    Fn = np.where(touching, np.maximum(0.0, c.hull_stiffness * pen - c.hull_damping * vz), 0.0)
    scale = mu * Fn / np.sqrt(vx * vx + vy * vy + c.slip_velocity**2)
    # Q = Σ_c J_cᵀ F_c
    Q = np.zeros((n, 9))
    for j, col in enumerate(dyn.point_generalised_force(theta, cx, cy, cz, -vx * scale, -vy * scale, Fn, pt, NUMPY)):
        if not _is_zero(col):
            Q[:, j] = np.sum(col, axis=0)       # every F_k is (8, n), so col is too
    return Q, Fn.sum(axis=0)


def wheel_contact_jacobian(p):
    """Contact-point velocity rows (n, 6, 9): xL, xR, yL, yR, zL, zR (heading-frame components)."""
    n = p.shape[0]
    r, d = _pget(p, "r"), _pget(p, "d")
    J = np.zeros((n, 6, 9))
    J[:, 0, 0] = 1; J[:, 0, 4] = -d; J[:, 0, 5] = -r; J[:, 0, 7] = -r
    J[:, 1, 0] = 1; J[:, 1, 4] = d; J[:, 1, 5] = -r; J[:, 1, 8] = -r
    J[:, 2, 1] = 1; J[:, 2, 3] = r
    J[:, 3, 1] = 1; J[:, 3, 3] = r
    J[:, 4, 2] = 1; J[:, 4, 3] = d
    J[:, 5, 2] = 1; J[:, 5, 3] = -d
    return J


@dataclass
class Aux:
    """Per-evaluation outputs besides ẋ (all (n, …) arrays, SI)."""
    normal: np.ndarray        #: (n, 2) N, wheel normal loads (left, right)
    ground: np.ndarray        #: (n, 4) N, wheel ground forces xL, xR, yL, yR (heading frame)
    slip: np.ndarray          #: (n, 2, 2) m/s, contact slip velocities (wheel, [lon, lat])
    hull_normal: np.ndarray   #: (n,) N, total hull normal force
    tau: np.ndarray           #: (n, 3) N m, applied motor torques
    hold: np.ndarray          #: (n, k) holding efforts


def rhs(x, tau_cmd, stick, model: PlantModel, hold: Hold | None = None, *, mu_override=None):
    """ẋ (n, 13) and :class:`Aux` for states x (n, 13), torque commands (n, 3), stick flags (n, 2 bool).

    The torque commands are saturated inside (:func:`motor_torque`).  Trials with both wheels
    sticking and no hold take the rolling fast path (:func:`rhs_rolling`), the others the general
    path (:func:`rhs_general`, the reference); both give the same outputs to rounding.
    """
    fast = rolling_rows(stick, hold)
    if fast.all():
        return rhs_rolling(x, tau_cmd, model)
    if not fast.any():
        return rhs_general(x, tau_cmd, stick, model, hold, mu_override=mu_override)
    return _rhs_split(x, tau_cmd, stick, model, fast, mu_override)


def rhs_general(x, tau_cmd, stick, model: PlantModel, hold: Hold | None = None, *, mu_override=None):
    """The general path of :func:`rhs`: one augmented linear solve per trial (any contact mode, holds).

    M and f on the wheel manifold come from the hoisted ``general_*`` functions (polynomials in
    sin θ, cos θ and the 7 free speeds with per-model coefficients κ_g); the θ-independent part of
    the matrix is the model's template ``aug0``.  The stick/slip rows are selected per trial by 0/1
    weights rather than by boolean indexing (one array operation per row for the whole batch).
    """
    n = x.shape[0]
    theta = x[:, S.THETA]
    st, ct = np.sin(theta), np.cos(theta)
    sp = x[:, S.V:]                            # the 7 free speeds (v, v_lat, Ω, θ̇, ω_f, ω_L, ω_R)
    kg = model.kappa_g
    tau = motor_torque(tau_cmd, motor_speeds(x), model.tau_max, model.speed_max, model.speed_taper)
    mu = model.mu if mu_override is None else mu_override
    eps = model.contact.slip_velocity
    beta = model.contact.baumgarte
    k = 0 if hold is None else len(hold.speeds)
    m = 13 + k
    if k:
        Aug = np.zeros((n, m, m))
        Aug[:, :13, :13] = model.aug0
    else:
        Aug = model.aug0.copy()
    b = np.zeros((n, m))
    # Dynamics rows:  M_FF u̇_F − J_tFᵀ λ = f_F + Q_F + τ,   M_CF u̇_F − J_NCᵀ N − J_tCᵀ λ = f_C + Q_C
    # (the θ-dependent entries of M, mirrored ones included, and f's nonzero entries, each in one
    # fancy-indexed assignment)
    Aug[:, _MV_ROWS, _MV_COLS] = np.array(dyn.general_mass(st, ct, kg))[_MV_SRC].T
    fl = dyn.general_forcing(st, ct, *sp.T, kg)
    b[:, _FORCING_ROWS] = np.array([fl[i] for i in _FORCING_NONZERO]).T
    if model.contact.hull:
        Qh, hullN = _hull_forces(theta, _u9(x), model.p, model.corners, model.mu, model.contact)
        b[:, :7] += Qh[:, _F]
        b[:, 7:9] += Qh[:, _C]
    else:
        hullN = np.zeros(n)
    b[:, _TAU_ROWS] += tau
    # Slip velocities s = J_t u (xL, xR, yL, yR); the template holds −J_tFᵀ.
    JtF = Aug[:, :7, 9:13]
    s = -np.einsum("njk,nj->nk", JtF, sp)
    slip = np.stack([s[:, [0, 2]], s[:, [1, 3]]], axis=1)   # (n, wheel, [lon, lat])
    norm = np.sqrt(np.sum(slip**2, axis=2) + eps**2)          # (n, 2)
    w_st = stick.astype(float)                                # 1 where the wheel sticks
    w_sl = 1.0 - w_st
    # x rows.  Stick: J_x u̇ = −β s_x.  Slip: λ_x + μ N s_x/√(|s|² + v_ε²) = 0.
    for w in (0, 1):
        rx = 9 + w
        Aug[:, rx, :7] = -w_st[:, w, None] * JtF[:, :, w]
        b[:, rx] = -beta * s[:, w] * w_st[:, w]
        Aug[:, rx, 9 + w] = w_sl[:, w]
        Aug[:, rx, 7 + w] = w_sl[:, w] * mu * slip[:, w, 0] / norm[:, w]
    # y rows: the lateral stick constraint once (row 11 if the left wheel sticks, else row 12 if the
    # right one does); with both sticking the second row shares the force equally (λ_yL = λ_yR).
    both = w_st[:, 0] * w_st[:, 1]
    only_r = w_st[:, 1] * w_sl[:, 0]
    Jy = -JtF[:, :, 2]
    Aug[:, 11, :7] = w_st[:, 0, None] * Jy
    b[:, 11] = -beta * s[:, 2] * w_st[:, 0]
    Aug[:, 11, 11] = w_sl[:, 0]
    Aug[:, 11, 7] = w_sl[:, 0] * mu * slip[:, 0, 1] / norm[:, 0]
    Aug[:, 12, :7] = only_r[:, None] * Jy
    b[:, 12] = -beta * s[:, 2] * only_r
    Aug[:, 12, 11] = both
    Aug[:, 12, 12] = w_sl[:, 1] - both
    Aug[:, 12, 8] = w_sl[:, 1] * mu * slip[:, 1, 1] / norm[:, 1]
    if k:
        G = np.zeros((k, 7))
        D = np.zeros((7, k))
        for j, (si, fi, tg) in enumerate(zip(hold.speeds, hold.forces, hold.targets)):
            G[j, si - S.V] = 1.0
            D[fi - S.V, j] = 1.0
        Aug[:, :7, 13:] = -D
        Aug[:, 13:, :7] = G
        b[:, 13:] = -beta * (x[:, S.V:] @ G.T - np.asarray(hold.targets))
    z = np.linalg.solve(Aug, b[..., None])[..., 0]
    xdot = np.empty_like(x)
    psi = x[:, S.YAW]
    v, vl = x[:, S.V], x[:, S.VLAT]
    xdot[:, S.X] = v * np.cos(psi) - vl * np.sin(psi)
    xdot[:, S.Y] = v * np.sin(psi) + vl * np.cos(psi)
    xdot[:, S.YAW] = x[:, S.YAW_RATE]
    xdot[:, S.THETA] = x[:, S.THETA_DOT]
    xdot[:, S.WL_ANG] = x[:, S.WL_SPEED]
    xdot[:, S.WR_ANG] = x[:, S.WR_SPEED]
    xdot[:, S.V:] = z[:, :7]
    return xdot, Aux(normal=z[:, 7:9], ground=z[:, 9:13], slip=slip, hull_normal=hullN, tau=tau, hold=z[:, 13:])


def update_stick(stick, aux: Aux, mu, stick_velocity):
    """New stick flags after a step: slip when the demand leaves the friction cone, re-stick when slow."""
    # cone = μ max(N, 0);  demand² = λ_x² + λ_y² per wheel (ground columns xL, xR, yL, yR)
    cone = np.asarray(mu)[:, None] * np.maximum(aux.normal, 0.0)
    g = aux.ground
    demand2 = g[:, 0:2] * g[:, 0:2] + g[:, 2:4] * g[:, 2:4]
    keep = demand2 <= np.square(cone * (1 + 1e-9))
    if stick.all() and keep.all():
        return keep               # every wheel rolls and stays inside its cone (the usual case)
    # Re-sticking is tentative: if the stick force then leaves the cone the wheel slips again next
    # step.  Without friction (μN = 0) a wheel can never stick.
    slow = (np.sqrt(np.sum(aux.slip**2, axis=2)) < stick_velocity) & (cone > 0)
    return np.where(stick, keep, slow)


def rk4_step(x, tau_cmd, stick, model: PlantModel, dt, hold=None, mu_override=None):
    """One RK4 step with frozen contact modes; returns (x_next, aux at the start of the step).

    Trials rolling without a hold take the fast path in the transposed layout (:func:`_rk4_rolling`),
    the others four evaluations of :func:`rhs_general`; a mixed batch is split once per step.
    """
    x_next, aux, _ = rk4_step_k1(x, tau_cmd, stick, model, dt, hold, mu_override)
    return x_next, aux


def rk4_step_k1(x, tau_cmd, stick, model: PlantModel, dt, hold=None, mu_override=None):
    """:func:`rk4_step` that also returns its first stage k1 = ẋ(x) (n, 13): the same arithmetic as
    ``rhs(x, tau_cmd, stick, model, hold)``, so a caller that needs ẋ at x gets it for free."""
    fast = rolling_rows(stick, hold)
    if fast.all():
        return _rk4_rolling(x, tau_cmd, model, dt)
    if fast.any():
        # Mixed modes: the rolling trials take the fused fast step and the rest the general one, merged
        # once per step (trials do not interact).  A rolling trial then gets the same arithmetic
        # whatever the other trials of its batch do.
        n = x.shape[0]
        fi, gi, sub_f, sub_g = _split_models(model, fast)
        x_f, a_f, k_f = _rk4_rolling(x[fi], tau_cmd[fi], sub_f, dt)
        mo = mu_override if mu_override is None or np.ndim(mu_override) == 0 else np.asarray(mu_override)[gi]
        x_g, a_g, k_g = rk4_step_k1(x[gi], tau_cmd[gi], stick[gi], sub_g, dt, None, mo)
        out = np.empty((n, S.NX))
        out[fi], out[gi] = x_f, x_g
        k1 = np.empty((n, S.NX))
        k1[fi], k1[gi] = k_f, k_g
        return out, _merge_aux(n, fi, gi, a_f, a_g), k1
    k1, aux = rhs(x, tau_cmd, stick, model, hold, mu_override=mu_override)
    k2, _ = rhs(x + 0.5 * dt * k1, tau_cmd, stick, model, hold, mu_override=mu_override)
    k3, _ = rhs(x + 0.5 * dt * k2, tau_cmd, stick, model, hold, mu_override=mu_override)
    k4, _ = rhs(x + dt * k3, tau_cmd, stick, model, hold, mu_override=mu_override)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4), aux, k1


# --- initial states -------------------------------------------------------------------------

def rolling_state(vehicle_or_p, *, theta=0.0, theta_dot=0.0, yaw_rate=0.0, forward_speed=0.0,
                  flywheel_speed=0.0, yaw=0.0, x=0.0, y=0.0):
    """A state (13,) consistent with rolling without slip."""
    p = plant_parameters(vehicle_or_p) if not isinstance(vehicle_or_p, np.ndarray) else vehicle_or_p
    r, d = p[dyn.PARAM_NAMES.index("r")], p[dyn.PARAM_NAMES.index("d")]
    s = np.zeros(S.NX)
    s[S.X], s[S.Y], s[S.YAW], s[S.THETA] = x, y, yaw, theta
    s[S.V], s[S.YAW_RATE], s[S.THETA_DOT], s[S.FW_SPEED] = forward_speed, yaw_rate, theta_dot, flywheel_speed
    s[S.WL_SPEED] = (forward_speed - d * yaw_rate) / r - theta_dot
    s[S.WR_SPEED] = (forward_speed + d * yaw_rate) / r - theta_dot
    return s


def rest_angle(vehicle) -> float:
    """Pitch (rad) at which the hull's front-top edge touches the floor with the wheels on it."""
    from scipy.optimize import brentq
    v = load_vehicle(vehicle)
    r = v.wheels.radius
    cs = hull_corners(v)

    def lowest(th):
        return r + np.min(-np.sin(th) * cs[:, 0] + np.cos(th) * cs[:, 2])
    return float(brentq(lowest, 0.5, np.pi - 0.01))


# --- stateful wrapper -------------------------------------------------------------------------

@dataclass(frozen=True)
class PlantSettings:
    dt: float = 5.0e-4                       #: s, RK4 step
    servo_gain: tuple[float, float, float] = (1.0, 1.0, 0.05)   #: N m s/rad, speed-servo gains (L, R, flywheel)

    def __post_init__(self):
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise InputError(f"PlantSettings.dt = {self.dt!r}: must be > 0")


class Plant:
    """Batched nonlinear plant with the ``reset``/``step`` protocol.

    ``step(command, duration)`` holds the command (zero-order hold) for ``duration`` seconds of RK4
    substeps.  ``command`` is (n, 3): torques in N m, or speed set-points in rad/s for the motors
    whose ``servo`` flag is set.  The applied torque is saturated inside the plant.
    """

    def __init__(self, model: PlantModel, settings: PlantSettings = PlantSettings(), *,
                 servo=(False, False, False), hold: Hold | None = None, mu_override=None):
        self.model = model
        self.settings = settings
        self.servo = np.asarray(servo, dtype=bool)
        self.hold = hold
        self.mu_override = mu_override
        self.x = None
        self.stick = None
        self.aux = None
        self.xdot0 = None

    def reset(self, x0):
        x0 = as_array(x0, "x0")
        x0 = np.broadcast_to(x0, (self.model.n, S.NX)).copy() if x0.ndim == 1 else as_array(x0, "x0", (self.model.n, S.NX)).copy()
        self.x = x0
        self.stick = np.ones((self.model.n, 2), dtype=bool)
        self.aux = None
        self.xdot0 = None
        return self.x

    def torque_command(self, command):
        if not self.servo.any():
            return command
        gains = np.asarray(self.settings.servo_gain)
        servo_tau = gains * (command - motor_speeds(self.x))
        return np.where(self.servo[None, :], servo_tau, command)

    def substep(self, command):
        """One RK4 step of ``settings.dt``; returns the aux outputs at the start of the step.

        ``xdot0`` is then ẋ at the state the step started from (its first RK4 stage): exactly what
        :meth:`derivative` would have returned just before the step.
        """
        tau_cmd = self.torque_command(command)
        self.x, aux, self.xdot0 = rk4_step_k1(self.x, tau_cmd, self.stick, self.model, self.settings.dt, self.hold,
                                              self.mu_override)
        mu = self.model.mu if self.mu_override is None else self.mu_override
        self.stick = update_stick(self.stick, aux, mu, self.model.contact.stick_velocity)
        self.aux = aux
        return aux

    def step(self, command, duration):
        nsub = max(1, int(round(duration / self.settings.dt)))
        slipping = np.zeros(self.model.n, dtype=bool)
        for _ in range(nsub):
            self.substep(command)
            slipping |= ~self.stick.all(axis=1)
        return self.x, slipping

    def derivative(self, command):
        """ẋ at the current state (for sensors that need accelerations)."""
        return rhs(self.x, self.torque_command(command), self.stick, self.model, self.hold, mu_override=self.mu_override)


# --- invariants --------------------------------------------------------------------------------

def energy(x, p, z_O=None):
    """Kinetic and potential energy (n,), (n,) J; potential relative to O at height z_O (default r)."""
    u9 = _u9(x)
    r = p[:, dyn.PARAM_NAMES.index("r")]
    zO = r if z_O is None else z_O
    T, V = dyn.energy(x[:, S.THETA], *u9.T, zO, p.T, NUMPY)
    return np.broadcast_to(T, (x.shape[0],)).copy(), np.broadcast_to(V, (x.shape[0],)).copy()


def momentum(x, p):
    """Linear momentum (n, 3) in world axes, and the vertical angular momentum about the world origin (n,)."""
    u9 = _u9(x)
    lin_a = dyn.momentum(x[:, S.THETA], *u9.T, p.T, NUMPY)
    n = x.shape[0]
    la = np.stack([np.broadcast_to(e, (n,)) for e in lin_a[:3]], axis=1)
    psi = x[:, S.YAW]
    c, s = np.cos(psi), np.sin(psi)
    lw = np.stack([c * la[:, 0] - s * la[:, 1], s * la[:, 0] + c * la[:, 1], la[:, 2]], axis=1)
    HOz = np.broadcast_to(lin_a[3], (n,))
    Hz = HOz + x[:, S.X] * lw[:, 1] - x[:, S.Y] * lw[:, 0]
    return lw, Hz


# ==============================================================================================
# Rolling fast path (issue 3).  Separate from the general path above, which stays the reference.
# ==============================================================================================
#
# With both wheels sticking and no hold, the contact constraints leave the 4 independent speeds
# ν = (v, Ω, θ̇, ω_f); the dependent ones are v_lat = 0, ω_L = (v − dΩ)/r − θ̇, ω_R = (v + dΩ)/r − θ̇
# (plants/state.py).  plants/derive.py (``rolling_expressions``) projects the 9-speed equations onto
# them with T (u = T ν + w, J T = 0):
#
#     w        = (v̇_lat, ω̇_L, ω̇_R)_corr = (−β s_y, β s_xL / r, β s_xR / r)    (J w = −β J u)
#     (Tᵀ M T) ν̇ = Tᵀ (f + Q_hull + τ − M w)
#     u̇        = T ν̇ + w
#     ρ        = M u̇ − f − Q_hull − τ = Jᵀ F                         (residual of the full rows)
#     λ_xL = −ρ_ωL / r,  λ_xR = −ρ_ωR / r,  λ_y = ρ_vlat,
#     N_L + N_R = ρ_vz,  N_L − N_R = (ρ_φ̇ − r λ_y) / d
#
# s_xL, s_xR, s_y are the contact slip velocities, so a state slightly off the constraint converges
# back at the Baumgarte rate β exactly as in the general path.  The generated code is a polynomial
# in sin θ, cos θ, the speeds and the torques whose parameter-only coefficients κ are evaluated once
# per PlantModel; one 4×4 SPD solve (unrolled LDLᵀ, elementwise over the trial axis, literal zeros
# of Tᵀ M T skipped) replaces the 13×13 LU of the general path.  The evaluation works on the
# transposed state (13, n) so every quantity is one contiguous row; the integrator (rk4_step) keeps
# that layout through the four stages and computes the contact forces (Aux) only at the first.
# tests/test_derive.py and tests/test_multibody.py check ẋ and Aux against rhs_general and against
# an independent KanesMethod with the nonholonomic rolling constraints.



def _is_zero(c):
    """True for the literal zeros the generated code returns (not for arrays or symbols)."""
    return isinstance(c, (int, float)) and c == 0


def solve_spd3(A, b, out=None):
    """Solve A x = b for a symmetric positive definite 3×3 A by an unrolled LDLᵀ factorisation.

    ``A`` is the lower triangle, row-major: (a00, a10, a11, a20, a21, a22); ``b`` a list of 3.
    Entries may be numpy arrays (elementwise over trials), floats or CasADi symbols; ``out``: three
    numpy arrays that receive x (saves copies on the fast path).  No pivoting is needed for SPD matrices (the reduced rolling mass matrix is one: M is, T has full rank, and
    a Schur complement of an SPD matrix is SPD).
    """
    a00, a10, a11, a20, a21, a22 = A
    # A = L D Lᵀ:  D_j = a_jj − Σ_k L_jk² D_k,  L_ij = (a_ij − Σ_k L_ik L_jk D_k) / D_j
    i0 = 1.0 / a00
    L10 = a10 * i0
    L20 = a20 * i0
    D1 = a11 - L10 * a10
    i1 = 1.0 / D1
    e21 = a21 - L20 * a10            # = L21 D1
    L21 = e21 * i1
    i2 = 1.0 / (a22 - L20 * a20 - L21 * e21)
    # L y = b,  then  D Lᵀ x = y
    y1 = b[1] - L10 * b[0]
    y2 = b[2] - L20 * b[0] - L21 * y1
    if out is None:
        x2 = y2 * i2
        x1 = y1 * i1 - L21 * x2
        return [b[0] * i0 - L10 * x1 - L20 * x2, x1, x2]
    x0, x1, x2 = out
    np.multiply(y2, i2, out=x2)
    np.subtract(y1 * i1, L21 * x2, out=x1)
    np.subtract(b[0] * i0 - L10 * x1, L20 * x2, out=x0)
    return [x0, x1, x2]


def rolling_core(st, ct, speeds, tau, k, Q=None, need_contact=True, out=None):
    """Rolling accelerations and contact forces (generic over backends: only arithmetic).

    ``st``, ``ct``: sin θ, cos θ; ``speeds``: the 7 speeds of plants/state.py (v, v_lat, Ω, θ̇, ω_f,
    ω_L, ω_R); ``tau``: applied torques (τ_L, τ_R, τ_f), N m; ``k``: the κ of the model
    (``PlantModel.kappa``); ``Q``: optional 9 generalised hull forces (N or N m, plants/derive.py
    speed order).  Returns ``(udot, contact)``: udot = the 7 speed derivatives (state order) and,
    if ``need_contact``, contact = (N_L, N_R, λ_xL, λ_xR, λ_y, s_xL, s_xR, s_y) in N and m/s
    (λ_y the total lateral force), else None.
    """
    terms = dyn.rolling_terms(st, ct, *speeds, *tau, k)
    g = terms[:3]
    if Q is not None:
        hq = dyn.rolling_hull_terms(st, ct, *Q, k)
        g = [a + b for a, b in zip(g, hq)]
    # (v̇, Ω̇, θ̈) from the 3×3 Schur complement; then ω̇_f and the dependent accelerations.
    nd = solve_spd3(terms[3:], g, out)
    dep = dyn.rolling_dependent(st, ct, *speeds, *tau, *nd, k)
    wf = dep[3] if Q is None else dep[3] + hq[3]
    udot = [nd[0], dep[0], nd[1], nd[2], wf, dep[1], dep[2]]
    if not need_contact:
        return udot, None
    c = dyn.rolling_contact(st, ct, *speeds, *tau, *nd, wf, k)
    if Q is not None:
        c = [a + b for a, b in zip(c, dyn.rolling_hull_contact(*Q, k))] + c[5:]
    n_sum, n_dif = c[0], c[1]
    return udot, (0.5 * (n_sum + n_dif), 0.5 * (n_sum - n_dif), *c[2:])


def rolling_rows(stick, hold: Hold | None = None) -> np.ndarray:
    """(n,) bool: trials that take the rolling fast path (both wheels sticking, no active hold)."""
    if hold is not None and len(hold.speeds):
        return np.zeros(stick.shape[0], dtype=bool)
    return stick[:, 0] & stick[:, 1]


class _MotorLimits:
    """Torque commands clipped once per step, in the transposed layout of the fast path.

    Rows are (flywheel, left, right), the order of the motor speeds in the state (rows 10:13), so
    the speeds are a view, not a copy.  :func:`motor_torque` is the same law in input order.
    """

    def __init__(self, tau_cmd, model: PlantModel):
        tmax, self.smax, self.inv_band = model.motor_t
        c = np.asarray(tau_cmd, dtype=float).T
        self.cmd = np.minimum(np.maximum(c[_TAU_FLR], -tmax), tmax)

    def applied(self, xt):
        """Applied torques (τ_L, τ_R, τ_f) at the speeds of xt: braking always gets the full torque."""
        w = xt[S.FW_SPEED:S.WR_SPEED + 1]
        cmd = self.cmd
        # avail = clip((ω_max − |ω|) / (taper ω_max), 0, 1): the driving torque tapers to 0 at ω_max.
        avail = (self.smax - np.abs(w)) * self.inv_band
        if avail.min() < 1.0:      # some motor inside its taper band (else τ = cmd exactly)
            np.clip(avail, 0.0, 1.0, out=avail)
            cmd = np.where(cmd * w > 0, cmd * avail, cmd)
        return cmd[1], cmd[2], cmd[0]


def _rolling_eval(xt, motors: _MotorLimits, model: PlantModel, need_aux: bool):
    """ẋ (13, n) of the transposed state xt (13, n), and the Aux parts as rows if ``need_aux``."""
    n = xt.shape[1]
    # ψ and θ are adjacent rows: one sin and one cos call for both.
    sines, cosines = np.sin(xt[S.YAW:S.THETA + 1]), np.cos(xt[S.YAW:S.THETA + 1])
    sp, st = sines
    cp, ct = cosines
    th = xt[S.THETA]
    tau = motors.applied(xt)
    speeds = (xt[S.V], xt[S.VLAT], xt[S.YAW_RATE], xt[S.THETA_DOT], xt[S.FW_SPEED], xt[S.WL_SPEED], xt[S.WR_SPEED])
    Q = None
    hullN = None
    if model.contact.hull:
        lo, hi = model.hull_free
        near = (th <= lo) | (th >= hi)
        if near.all():
            Qn, Nn = _hull_forces(th, _u9(xt.T), model.p, model.corners, model.mu, model.contact)
            if np.any(Nn):
                Q, hullN = tuple(np.ascontiguousarray(Qn.T)), Nn
        elif near.any():
            # Hull forces only for the trials whose pitch allows a corner on the floor.
            idx = np.flatnonzero(near)
            Qi, Ni = _hull_forces(th[idx], _u9(xt[:, idx].T), model.p[idx], model.corners[idx], model.mu[idx],
                                  model.contact)
            if np.any(Ni):
                Qt = np.zeros((9, n))
                Qt[:, idx] = Qi.T
                Q = tuple(Qt)
                hullN = np.zeros(n)
                hullN[idx] = Ni
    out = np.empty((S.NX, n))
    # v̇, Ω̇, θ̈ are written straight into their rows of ẋ by the solve.
    udot, contact = rolling_core(st, ct, speeds, tau, model.kappa, Q, need_aux,
                                 out=(out[S.V], out[S.YAW_RATE], out[S.THETA_DOT]))
    v, vl = speeds[0], speeds[1]
    # Ẋ = v cψ − v_lat sψ,  Ẏ = v sψ + v_lat cψ; the angles' rates are speeds of the state.
    np.multiply(v, cp, out=out[S.X])
    out[S.X] -= vl * sp
    np.multiply(v, sp, out=out[S.Y])
    out[S.Y] += vl * cp
    out[S.YAW:S.THETA + 1] = xt[S.YAW_RATE:S.THETA_DOT + 1]
    out[S.WL_ANG:S.WR_ANG + 1] = xt[S.WL_SPEED:S.WR_SPEED + 1]
    out[S.VLAT] = udot[1]
    out[S.FW_SPEED:] = udot[4:]
    if not need_aux:
        return out, None
    return out, (contact, tau, hullN)


def _aux_from_rows(parts, n) -> "Aux":
    """Aux from the fast path's rows; (k, n) blocks transposed as views (same values as rhs_general)."""
    contact, tau, hullN = parts
    N_L, N_R, lam_xL, lam_xR, lam_y, s_xL, s_xR, s_y = contact
    half = 0.5 * lam_y
    # slip[:, wheel, (lon, lat)]
    slip = np.array([[s_xL, s_xR], [s_y, s_y]]).transpose(2, 1, 0)
    return Aux(normal=np.array([N_L, N_R]).T, ground=np.array([lam_xL, lam_xR, half, half]).T, slip=slip,
               hull_normal=np.zeros(n) if hullN is None else hullN,
               tau=np.array(np.broadcast_arrays(*tau)).T, hold=np.zeros((n, 0)))


def rhs_rolling(x, tau_cmd, model: PlantModel):
    """ẋ (n, 13) and :class:`Aux` with both wheels rolling for every trial (no hold): the fast path.

    Same outputs as ``rhs_general(x, tau_cmd, ones((n, 2), bool), model)`` to rounding.
    """
    xt = np.ascontiguousarray(np.asarray(x, dtype=float).T)
    out, parts = _rolling_eval(xt, _MotorLimits(tau_cmd, model), model, True)
    return np.ascontiguousarray(out.T), _aux_from_rows(parts, xt.shape[1])


def _rk4_rolling(x, tau_cmd, model: PlantModel, dt):
    """RK4 step on the fast path in the transposed layout; (x_next, Aux at the start, k1 (n, 13))."""
    xt = np.ascontiguousarray(np.asarray(x, dtype=float).T)
    motors = _MotorLimits(tau_cmd, model)
    k1, parts = _rolling_eval(xt, motors, model, True)
    h = 0.5 * dt
    k2, _ = _rolling_eval(xt + h * k1, motors, model, False)
    k3, _ = _rolling_eval(xt + h * k2, motors, model, False)
    k4, _ = _rolling_eval(xt + dt * k3, motors, model, False)
    # x⁺ = x + dt/6 (k1 + 2 k2 + 2 k3 + k4)
    k2 += k3
    k2 *= 2.0
    k2 += k1
    k2 += k4
    k2 *= dt / 6.0
    k2 += xt
    return np.ascontiguousarray(k2.T), _aux_from_rows(parts, xt.shape[1]), k1.T


def subset_model(model: PlantModel, idx) -> PlantModel:
    """The trials ``idx`` of a batch model (every per-trial array, κ included, indexed on its trial axis).

    Built without ``__post_init__``: the subset's derived arrays (κ, hull interval, motor limits) are
    columns of the parent's, so they are not evaluated again (this runs at every evaluation of a
    batch with mixed contact modes).
    """
    sub = object.__new__(PlantModel)
    for name, value in (("p", model.p[idx]), ("mu", model.mu[idx]), ("tau_max", model.tau_max[idx]),
                        ("speed_max", model.speed_max[idx]), ("corners", model.corners[idx]),
                        ("contact", model.contact), ("speed_taper", model.speed_taper),
                        ("kappa", tuple(c[idx] for c in model.kappa)), ("hull_free", model.hull_free[:, idx]),
                        ("motor_t", tuple(a[:, idx] for a in model.motor_t)),
                        ("kappa_g", tuple(c[idx] for c in model.kappa_g)), ("aug0", model.aug0[idx])):
        object.__setattr__(sub, name, value)
    return sub


# Memo of the last few splits: (id(model), fast mask bytes) -> (model, fi, gi, fast subset, general subset).
# The contact modes are frozen over an RK4 step and usually for many steps, so the same split recurs
# (at 250 trials, building the two subsets at every evaluation was 8 % of a campaign's time).  The
# entry holds the model itself, so its id cannot be reused while it is cached; a pure cache: a miss
# builds the same subsets.
_SPLITS: dict = {}
_SPLITS_MAX = 4


def _split_models(model, fast):
    key = (id(model), fast.tobytes())
    hit = _SPLITS.get(key)
    if hit is None:
        fi, gi = np.flatnonzero(fast), np.flatnonzero(~fast)
        hit = (model, fi, gi, subset_model(model, fi), subset_model(model, gi))
        if len(_SPLITS) >= _SPLITS_MAX:
            _SPLITS.pop(next(iter(_SPLITS)))
        _SPLITS[key] = hit
    return hit[1:]


def _rhs_split(x, tau_cmd, stick, model, fast, mu_override):
    """Fast path on the rolling trials, general path on the rest; outputs merged in trial order."""
    n = x.shape[0]
    fi, gi, sub_f, sub_g = _split_models(model, fast)
    xd_f, a_f = rhs_rolling(x[fi], tau_cmd[fi], sub_f)
    mo = mu_override if mu_override is None or np.ndim(mu_override) == 0 else np.asarray(mu_override)[gi]
    xd_g, a_g = rhs_general(x[gi], tau_cmd[gi], stick[gi], sub_g, None, mu_override=mo)
    xdot = np.empty((n, S.NX))
    xdot[fi], xdot[gi] = xd_f, xd_g
    return xdot, _merge_aux(n, fi, gi, a_f, a_g)


def _merge_aux(n, fi, gi, a_f, a_g) -> "Aux":
    """One Aux in trial order from those of the subsets fi and gi."""
    fields = {}
    for name in ("normal", "ground", "slip", "hull_normal", "tau", "hold"):
        ef, eg = getattr(a_f, name), getattr(a_g, name)
        out = np.empty((n,) + ef.shape[1:])
        out[fi], out[gi] = ef, eg
        fields[name] = out
    return Aux(**fields)
