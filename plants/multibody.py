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

Integrator: classic RK4 at a fixed step ``dt`` (default 0.5 ms, four substeps of the 2 ms control
period); the contact modes are frozen within a step.  The step is set by the stiffest regularised
terms (the wheel slip law, slope μN/v_ε on the wheel's effective mass I_w/r², and the hull spring).
Measured on the reference tilt-up from lying with slip and hull contact (tests/test_multibody.py,
``test_integrator_converges_with_contact_and_slip``): θ after 0.5 s differs from a 0.125 ms run by
0.04° at 0.5 ms, 2° at 1 ms and 8° at 2 ms.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import state as S
from .checks import InputError, as_array
from .generated import dynamics as dyn
from .vehicle import Vehicle, load_vehicle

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


@dataclass
class PlantModel:
    """Per-trial parameters of a batch of n plants (arrays with a leading trial axis)."""
    p: np.ndarray            #: (n, NP) dynamics parameters
    mu: np.ndarray           #: (n,) friction coefficient
    tau_max: np.ndarray      #: (n, 3) N m, motor torque limits (left, right, flywheel)
    speed_max: np.ndarray    #: (n, 3) rad/s, motor speed limits
    corners: np.ndarray      #: (n, 8, 3) m, hull corners, body frame
    contact: ContactSettings = field(default_factory=ContactSettings)
    speed_taper: float = 0.05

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


def _mass_forcing(theta, u9, p):
    """M (n,9,9) and f (n,9) on the contact manifold."""
    n = theta.shape[0]
    pt = p.T
    Mflat = dyn.mass_matrix(theta, pt, NUMPY)
    M = np.empty((n, 81))
    for i, e in enumerate(Mflat):
        M[:, i] = e
    ff = dyn.forcing(theta, *u9.T, pt, NUMPY)
    f = np.empty((n, 9))
    for i, e in enumerate(ff):
        f[:, i] = e
    return M.reshape(n, 9, 9), f


def _hull_forces(theta, u9, p, model: PlantModel):
    """Generalised hull-contact force (n, 9) and the total normal force on the hull (n,)."""
    n = theta.shape[0]
    c = model.contact
    cx, cy, cz = (model.corners[:, :, k] for k in range(3))
    th = theta[:, None]
    pt = p.T[:, :, None]
    r = _pget(p, "r")[:, None]
    h = r + dyn.point_height(th, cx, cy, cz, pt, NUMPY)[0]
    pen = -h
    Q = np.zeros((n, 9))
    if not np.any(pen > 0):
        return Q, np.zeros(n)
    Jl = dyn.point_jacobian(th, cx, cy, cz, pt, NUMPY)   # 27 entries, each (n, 8)
    J = np.empty((n, 8, 3, 9))
    for k, e in enumerate(Jl):
        J[:, :, k // 9, k % 9] = e
    vel = np.einsum("nckj,nj->nck", J, u9)
    Fn = np.where(pen > 0, np.maximum(0.0, c.hull_stiffness * pen - c.hull_damping * vel[:, :, 2]), 0.0)
    vt = vel[:, :, :2]
    scale = model.mu[:, None] * Fn / np.sqrt(np.sum(vt * vt, axis=2) + c.slip_velocity**2)
    F = np.concatenate([-vt * scale[:, :, None], Fn[:, :, None]], axis=2)
    Q = np.einsum("nckj,nck->nj", J, F)
    return Q, Fn.sum(axis=1)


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
    """
    n = x.shape[0]
    p = model.p
    theta = x[:, S.THETA]
    u9 = _u9(x)
    M, f = _mass_forcing(theta, u9, p)
    tau = motor_torque(tau_cmd, motor_speeds(x), model.tau_max, model.speed_max, model.speed_taper)
    if model.contact.hull:
        Qh, hullN = _hull_forces(theta, u9, p, model)
        f = f + Qh
    else:
        hullN = np.zeros(n)
    fF = f[:, _F].copy()
    fF[np.arange(n)[:, None], _TAU_ROWS[None, :]] += tau
    fC = f[:, _C]
    Jw = wheel_contact_jacobian(p)              # (n, 6, 9)
    Jt = Jw[:, :4, :]                            # tangential rows
    mu = model.mu if mu_override is None else mu_override
    eps = model.contact.slip_velocity
    beta = model.contact.baumgarte
    k = 0 if hold is None else len(hold.speeds)
    m = 13 + k
    Aug = np.zeros((n, m, m))
    b = np.zeros((n, m))
    # Dynamics rows.
    Aug[:, :7, :7] = M[:, _F[:, None], _F[None, :]]
    Aug[:, 7:9, :7] = M[:, _C[:, None], _F[None, :]]
    Aug[:, :7, 9:13] = -np.transpose(Jt[:, :, _F], (0, 2, 1))
    Aug[:, 7:9, 9:13] = -np.transpose(Jt[:, :, _C], (0, 2, 1))
    Aug[:, 7:9, 7:9] = -np.transpose(Jw[:, 4:6, _C], (0, 2, 1))
    b[:, :7] = fF
    b[:, 7:9] = fC
    # Friction rows.
    s = np.einsum("nij,nj->ni", Jt, u9)          # slip velocities xL, xR, yL, yR
    slip = np.stack([s[:, [0, 2]], s[:, [1, 3]]], axis=1)   # (n, wheel, [lon, lat])
    norm = np.sqrt(np.sum(slip**2, axis=2) + eps**2)          # (n, 2)
    stickL, stickR = stick[:, 0], stick[:, 1]
    for w, (rx, ry) in enumerate(((9, 11), (10, 12))):
        st = stick[:, w]
        # x row of wheel w.
        Aug[st, rx, :7] = Jt[st][:, w, _F]
        b[st, rx] = -beta * s[st, w]
        sl = ~st
        Aug[sl, rx, 9 + w] = 1.0
        Aug[sl, rx, 7 + w] = mu[sl] * slip[sl, w, 0] / norm[sl, w]
    # y rows: lateral stick constraint once; second sticking wheel shares the force equally.
    both = stickL & stickR
    onlyL = stickL & ~stickR
    onlyR = stickR & ~stickL
    for mask, row in ((stickL, 11), (onlyR, 12)):
        Aug[mask, row, :7] = Jt[mask][:, 2, _F]
        b[mask, row] = -beta * s[mask, 2]
    Aug[both, 12, 11] = 1.0
    Aug[both, 12, 12] = -1.0
    for w, row, mask in ((0, 11, ~stickL), (1, 12, ~stickR)):
        Aug[mask, row, row] = 1.0
        Aug[mask, row, 7 + w] = mu[mask] * slip[mask, w, 1] / norm[mask, w]
    del onlyL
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
    N = np.maximum(aux.normal, 0.0)
    demand = np.sqrt(aux.ground[:, [0, 1]] ** 2 + aux.ground[:, [2, 3]] ** 2)
    cone = mu[:, None] * N
    # Re-sticking is tentative: if the stick force then leaves the cone the wheel slips again next
    # step.  Without friction (μN = 0) a wheel can never stick.
    slow = (np.sqrt(np.sum(aux.slip**2, axis=2)) < stick_velocity) & (cone > 0)
    return np.where(stick, demand <= cone * (1 + 1e-9), slow)


def rk4_step(x, tau_cmd, stick, model: PlantModel, dt, hold=None, mu_override=None):
    """One RK4 step with frozen contact modes; returns (x_next, aux at the start of the step)."""
    k1, aux = rhs(x, tau_cmd, stick, model, hold, mu_override=mu_override)
    k2, _ = rhs(x + 0.5 * dt * k1, tau_cmd, stick, model, hold, mu_override=mu_override)
    k3, _ = rhs(x + 0.5 * dt * k2, tau_cmd, stick, model, hold, mu_override=mu_override)
    k4, _ = rhs(x + dt * k3, tau_cmd, stick, model, hold, mu_override=mu_override)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4), aux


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

    def reset(self, x0):
        x0 = as_array(x0, "x0")
        x0 = np.broadcast_to(x0, (self.model.n, S.NX)).copy() if x0.ndim == 1 else as_array(x0, "x0", (self.model.n, S.NX)).copy()
        self.x = x0
        self.stick = np.ones((self.model.n, 2), dtype=bool)
        self.aux = None
        return self.x

    def torque_command(self, command):
        if not self.servo.any():
            return command
        gains = np.asarray(self.settings.servo_gain)
        servo_tau = gains * (command - motor_speeds(self.x))
        return np.where(self.servo[None, :], servo_tau, command)

    def substep(self, command):
        """One RK4 step of ``settings.dt``; returns the aux outputs at the start of the step."""
        tau_cmd = self.torque_command(command)
        self.x, aux = rk4_step(self.x, tau_cmd, self.stick, self.model, self.settings.dt, self.hold, self.mu_override)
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
# (plants/state.py).  With u = T ν + (dependent part) (T from plants/derive.py, J T = 0):
#
#     w        = (v̇_lat, ω̇_L, ω̇_R)_corr = (−β s_y, β s_xL / r, β s_xR / r)    (J w = −β J u)
#     (Tᵀ M T) ν̇ = Tᵀ (f + Q_hull + τ − M w)
#     u̇        = T ν̇ + w
#     ρ        = M u̇ − f − Q_hull − τ = Jᵀ F                         (residual of the full rows)
#     λ_xL = −ρ_ωL / r,  λ_xR = −ρ_ωR / r,  λ_y = ρ_vlat,
#     N_L + N_R = ρ_vz,  N_L − N_R = (ρ_φ̇ − r λ_y) / d
#
# s_xL, s_xR, s_y are the contact slip velocities, so a state slightly off the constraint converges
# back at the Baumgarte rate β exactly as in the general path.  One 4×4 SPD solve (unrolled LDLᵀ,
# elementwise over the trial axis) replaces the 13×13 LU of the general path; tests/test_fastpath.py
# checks ẋ and Aux against rhs_general to ~1e-10.  The core below uses only arithmetic and the
# backend's sin/cos, so plants/compiled.py evaluates the same code on CasADi symbols.

_R_IDX = dyn.PARAM_NAMES.index("r")
_D_IDX = dyn.PARAM_NAMES.index("d")


def _is_zero(c):
    """True for the literal zeros the generated code returns (not for arrays or symbols)."""
    return isinstance(c, (int, float)) and c == 0


def _dot(coeffs, vals):
    """Σ c_i v_i skipping literal-zero coefficients (saves array operations); 0.0 if all are zero."""
    acc = None
    for c, v in zip(coeffs, vals):
        if _is_zero(c) or _is_zero(v):
            continue
        term = c * v
        acc = term if acc is None else acc + term
    return 0.0 if acc is None else acc


def solve_spd4(A, b):
    """Solve A x = b for a symmetric positive definite 4×4 A by an unrolled LDLᵀ factorisation.

    ``A`` is a flat row-major list of 16 entries (only the lower triangle is read), ``b`` a list of 4;
    entries may be numpy arrays (elementwise over trials), floats or CasADi symbols.  No pivoting is
    needed for SPD matrices (the rolling mass matrix Tᵀ M T is one: M is, and T has full rank).
    """
    a = lambda i, j: A[4 * i + j]   # noqa: E731
    # A = L D Lᵀ, column by column.
    D0 = a(0, 0)
    L10, L20, L30 = a(1, 0) / D0, a(2, 0) / D0, a(3, 0) / D0
    D1 = a(1, 1) - L10 * a(1, 0)
    L21 = (a(2, 1) - L20 * a(1, 0)) / D1
    L31 = (a(3, 1) - L30 * a(1, 0)) / D1
    D2 = a(2, 2) - L20 * a(2, 0) - L21 * L21 * D1
    L32 = (a(3, 2) - L30 * a(2, 0) - L31 * L21 * D1) / D2
    D3 = a(3, 3) - L30 * a(3, 0) - L31 * L31 * D1 - L32 * L32 * D2
    # L y = b
    y0 = b[0]
    y1 = b[1] - L10 * y0
    y2 = b[2] - L20 * y0 - L21 * y1
    y3 = b[3] - L30 * y0 - L31 * y1 - L32 * y2
    # D Lᵀ x = y
    x3 = y3 / D3
    x2 = y2 / D2 - L32 * x3
    x1 = y1 / D1 - L21 * x2 - L31 * x3
    x0 = y0 / D0 - L10 * x1 - L20 * x2 - L30 * x3
    return [x0, x1, x2, x3]


def rolling_core(theta, u, fb, p, beta, B):
    """Rolling accelerations and contact forces from the generalised forces (generic over backends).

    ``theta``: pitch; ``u``: the 9 speeds of plants/derive.py (v_z = φ̇ = 0); ``fb``: the 9
    generalised forces f + Q_hull + τ (N or N m); ``p``: the 19 parameters; ``beta``: Baumgarte
    rate (1/s); ``B``: backend with ``sin``/``cos``.  Returns ``(udot, normal, ground, slip)``:
    udot = the 7 free-speed derivatives (v, v_lat, Ω, θ̇, ω_f, ω_L, ω_R order), normal = (N_L, N_R) N,
    ground = (λ_xL, λ_xR, λ_y) N (λ_y the total lateral force), slip = (s_xL, s_xR, s_y) m/s.
    """
    r, d = p[_R_IDX], p[_D_IDX]
    # Contact slip velocities (rows xL, xR, y of wheel_contact_jacobian at φ̇ = ż = 0).
    s_xL = u[0] - d * u[4] - r * u[5] - r * u[7]
    s_xR = u[0] + d * u[4] - r * u[5] - r * u[8]
    s_y = u[1]
    # Dependent accelerations that make J u̇ = −β J u (the T ν̇ part satisfies J T ν̇ = 0).
    w_lat = -beta * s_y
    w_L = beta * s_xL / r
    w_R = beta * s_xR / r
    w = (w_lat, w_L, w_R)
    Md = dyn.dependent_mass_columns(theta, p, B)          # (9×3) row-major
    # y = f + Q + τ − M w
    y = [fb[k] - _dot(Md[3 * k:3 * k + 3], w) for k in range(9)]
    # g = Tᵀ y
    g = [y[0] + (y[7] + y[8]) / r, y[4] + d * (y[8] - y[7]) / r, y[5] - y[7] - y[8], y[6]]
    # (Tᵀ M T) ν̇ = g
    nd = solve_spd4(dyn.rolling_mass_matrix(theta, p, B), g)
    # u̇ = T ν̇ + w
    udot = [nd[0], w_lat, nd[1], nd[2], nd[3],
            nd[0] / r - d * nd[1] / r - nd[2] + w_L,
            nd[0] / r + d * nd[1] / r - nd[2] + w_R]
    # ρ_k = (M T ν̇)_k + (M w)_k − fb_k = (M T ν̇)_k − y_k on the rows v_lat, v_z, φ̇, ω_L, ω_R.
    MTr = dyn.rolling_reaction_matrix(theta, p, B)          # (5×4) row-major
    rho = [_dot(MTr[4 * j:4 * j + 4], nd) - y[k] for j, k in enumerate(dyn.REACTION_ROWS)]
    rho_lat, rho_z, rho_phi, rho_L, rho_R = rho
    lam_xL = -rho_L / r
    lam_xR = -rho_R / r
    lam_y = rho_lat
    n_sum = rho_z
    n_dif = (rho_phi - r * lam_y) / d
    normal = (0.5 * (n_sum + n_dif), 0.5 * (n_sum - n_dif))
    return udot, normal, (lam_xL, lam_xR, lam_y), (s_xL, s_xR, s_y)


def rolling_rows(stick, hold: Hold | None = None) -> np.ndarray:
    """(n,) bool: trials that take the rolling fast path (both wheels sticking, no active hold)."""
    if hold is not None and len(hold.speeds):
        return np.zeros(stick.shape[0], dtype=bool)
    return stick[:, 0] & stick[:, 1]


def rhs_rolling(x, tau_cmd, model: PlantModel):
    """ẋ (n, 13) and :class:`Aux` with both wheels rolling for every trial (no hold): the fast path.

    Same outputs as ``rhs_general(x, tau_cmd, ones((n, 2), bool), model)`` to rounding.
    """
    n = x.shape[0]
    xt = np.ascontiguousarray(x.T)        # (13, n): one contiguous row per state
    pt = np.ascontiguousarray(model.p.T)  # (19, n)
    theta = xt[S.THETA]
    u = [xt[S.V], xt[S.VLAT], 0.0, 0.0, xt[S.YAW_RATE], xt[S.THETA_DOT], xt[S.FW_SPEED],
         xt[S.WL_SPEED], xt[S.WR_SPEED]]
    fb = list(dyn.forcing(theta, *u, pt, NUMPY))
    tau = motor_torque(tau_cmd, motor_speeds(x), model.tau_max, model.speed_max, model.speed_taper)
    hullN = np.zeros(n)
    if model.contact.hull:
        Qh, hullN = _hull_forces(theta, _u9(x), model.p, model)
        if np.any(Qh):
            Qt = Qh.T
            fb = [fb[k] + Qt[k] for k in range(9)]
    # Motor torques are unit generalised forces on ω_f, ω_L, ω_R.
    fb[6] = fb[6] + tau[:, S.TAU_FW]
    fb[7] = fb[7] + tau[:, S.TAU_WL]
    fb[8] = fb[8] + tau[:, S.TAU_WR]
    udot, normal, ground, slip = rolling_core(theta, u, fb, pt, model.contact.baumgarte, NUMPY)
    out = np.empty((S.NX, n))
    psi = xt[S.YAW]
    v, vl = xt[S.V], xt[S.VLAT]
    out[S.X] = v * np.cos(psi) - vl * np.sin(psi)
    out[S.Y] = v * np.sin(psi) + vl * np.cos(psi)
    out[S.YAW] = xt[S.YAW_RATE]
    out[S.THETA] = xt[S.THETA_DOT]
    out[S.WL_ANG] = xt[S.WL_SPEED]
    out[S.WR_ANG] = xt[S.WR_SPEED]
    for i, e in enumerate(udot):
        out[S.V + i] = e
    lam_xL, lam_xR, lam_y = ground
    s_xL, s_xR, s_y = slip
    half = 0.5 * lam_y
    aux = Aux(normal=np.stack(normal, axis=1),
              ground=np.stack([lam_xL, lam_xR, half, half], axis=1),
              slip=np.stack([np.stack([s_xL, s_y], axis=1), np.stack([s_xR, s_y], axis=1)], axis=1),
              hull_normal=hullN, tau=tau, hold=np.zeros((n, 0)))
    return out.T, aux


def subset_model(model: PlantModel, idx) -> PlantModel:
    """The trials ``idx`` of a batch model (every per-trial array indexed on its leading axis)."""
    corners = model.corners[idx] if model.corners.ndim == 3 else model.corners
    return replace(model, p=model.p[idx], mu=model.mu[idx], tau_max=model.tau_max[idx],
                   speed_max=model.speed_max[idx], corners=corners)


def _rhs_split(x, tau_cmd, stick, model, fast, mu_override):
    """Fast path on the rolling trials, general path on the rest; outputs merged in trial order."""
    n = x.shape[0]
    fi, gi = np.flatnonzero(fast), np.flatnonzero(~fast)
    xd_f, a_f = rhs_rolling(x[fi], tau_cmd[fi], subset_model(model, fi))
    mo = mu_override if mu_override is None or np.ndim(mu_override) == 0 else np.asarray(mu_override)[gi]
    xd_g, a_g = rhs_general(x[gi], tau_cmd[gi], stick[gi], subset_model(model, gi), None, mu_override=mo)
    xdot = np.empty((n, S.NX))
    xdot[fi], xdot[gi] = xd_f, xd_g
    fields = {}
    for name in ("normal", "ground", "slip", "hull_normal", "tau", "hold"):
        ef, eg = getattr(a_f, name), getattr(a_g, name)
        out = np.empty((n,) + ef.shape[1:])
        out[fi], out[gi] = ef, eg
        fields[name] = out
    return xdot, Aux(**fields)
