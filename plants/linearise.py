"""Linearisation of the balancing plant about the upright, at an operating point (Ω, ω_f).

Balance coordinates.  With both wheels rolling, the lateral speed is zero and the wheel speeds
follow from the others, so the balance state is six numbers (SI units)::

    x_bal = [s, theta, v, theta_dot, yaw_rate, flywheel_speed]     [m, rad, m/s, rad/s, rad/s, rad/s]
    u     = [tau_wheel_left, tau_wheel_right, tau_flywheel]         [N m, N m, N m]

s is the distance travelled by O along the heading (ṡ = v); the others are as in
:mod:`plants.state`.  The dependent speeds come from the rolling constraint
(chain rule through them in every Jacobian):

    ω_L = (v − dΩ)/r − θ̇,   ω_R = (v + dΩ)/r − θ̇,   v_lat = 0.

The reduced dynamics are f_bal(x_bal, u) = [v, θ̇, v̇, θ̈, Ω̇, ω̇_f], with v̇ … ω̇_f taken from the
CasADi rolling dynamics (:func:`plants.symbolic.rolling_dynamics`) at the full state
``full_state(x_bal)``; the position, heading and wheel angles do not enter them.  Because the
rolling solution keeps the contact velocities at zero, the dependent speeds stay consistent and
this reduction is exact, not an approximation.

Operating point.  Near the upright with yaw on, the pitch stiffness is
m g h − H Ω + (ΔI + r m h) Ω² per radian (physics notes), so the linear model depends on
(Ω, ω_f).  At each (Ω, ω_f) the steady spinning upright (θ_eq, u_eq) solves, with v = θ̇ = 0,

    v̇ = θ̈ = Ω̇ = ω̇_f = 0        (4 equations in θ_eq, τ_L, τ_R, τ_f)

by Newton's method on the exact CasADi Jacobian.  For a body whose centre of mass lies on its
z axis (both presets) the answer is θ_eq = 0, u_eq = 0; Ω = 0 is the ordinary balancing point.

Linear model.  A = ∂f_bal/∂x_bal, B = ∂f_bal/∂u at (x_eq, u_eq) are exact (casadi.jacobian),
returned as python-control StateSpace objects with named states, inputs and outputs (y = x_bal);
the units are in :data:`BALANCE_UNITS` / :data:`INPUT_UNITS` and carried on the result.  The
discrete model is the zero-order-hold sampling at the vehicle's control period T
(``sys.sample(T, "zoh")``, i.e. A_d = e^{AT}, B_d = ∫₀ᵀ e^{Aτ} dτ B).  An input delay of
``delay_samples`` = d whole periods appends d copies of the input to the state:

    z_k = [x_k, u_{k−1}, …, u_{k−d}],   x_{k+1} = A_d x_k + B_d u_{k−d}.

Validity map.  :func:`validity_map` compares the linear and the nonlinear (CasADi rolling)
closed loops under the same sampled linear state feedback from initial tilts θ₀ with every other
deviation zero, and reports the largest θ₀ up to which the pitch error
max_t |θ_nl(t) − θ_lin(t)| / θ₀ stays within a stated tolerance.  Both open loops diverge from
the upright, so an open-loop comparison would measure the divergence, not the model; a
stabilising feedback gain (e.g. the LQR) is therefore an argument.  No saturation is applied:
this is a statement about the model, not about the torque limits.
The nonlinear loop is integrated by RK4 with 2 substeps per control period (:func:`sampled_step`);
4 substeps change the errors by less than 1e-8 of θ₀.  Measured with the default LQR, 5 % tolerance,
1 s: 25° for the reference, 27° for the paper prototype (``tiltup design``).
"""
from __future__ import annotations

import math
import re
from typing import NamedTuple

import casadi as ca
import control as ct
import numpy as np

from . import state as S
from .checks import InputError, as_array
from .symbolic import rolling_dynamics
from .vehicle import Vehicle, load_vehicle

BALANCE_NAMES = ("s", "theta", "v", "theta_dot", "yaw_rate", "flywheel_speed")
BALANCE_UNITS = ("m", "rad", "m/s", "rad/s", "rad/s", "rad/s")
INPUT_NAMES = S.INPUT_NAMES
INPUT_UNITS = S.INPUT_UNITS
NB = len(BALANCE_NAMES)
BS, BTHETA, BV, BTHETA_DOT, BYAW_RATE, BFW_SPEED = range(NB)
# Rows of the 13-state derivative that are the balance accelerations v̇, θ̈, Ω̇, ω̇_f.
_ACC_ROWS = (S.V, S.THETA_DOT, S.YAW_RATE, S.FW_SPEED)


class LinearisationError(InputError):
    """The operating point cannot be found or the arguments do not describe one."""


# --- coordinates -----------------------------------------------------------------------------

def _rd(vehicle: Vehicle):
    return vehicle.wheels.radius, vehicle.wheels.half_track


def balance_coordinates(x13, vehicle, s=None) -> np.ndarray:
    """Balance state (n, 6) of full states x13 (n, 13) (or (6,) of (13,)).

    ``s`` (m, shape (n,) or scalar) is the distance along the heading if the caller tracks it.
    Without it, s is the wheel odometry r·((φ_L + φ_R)/2 + θ), which under rolling satisfies
    ṡ = r((ω_L + ω_R)/2 + θ̇) = v exactly, and is zero when θ and both wheel angles are zero.
    The dependent speeds (v_lat, ω_L, ω_R) are dropped; :func:`rolling_residual` measures how far
    x13 is from rolling.
    """
    v = load_vehicle(vehicle)
    x = as_array(x13, "x13")
    one = x.ndim == 1
    x = as_array(x[None, :] if one else x, "x13", (None, S.NX))
    r, _ = _rd(v)
    out = np.empty((x.shape[0], NB))
    if s is None:
        out[:, BS] = r * (0.5 * (x[:, S.WL_ANG] + x[:, S.WR_ANG]) + x[:, S.THETA])
    else:
        out[:, BS] = np.broadcast_to(as_array(s, "s"), (x.shape[0],))
    out[:, BTHETA] = x[:, S.THETA]
    out[:, BV] = x[:, S.V]
    out[:, BTHETA_DOT] = x[:, S.THETA_DOT]
    out[:, BYAW_RATE] = x[:, S.YAW_RATE]
    out[:, BFW_SPEED] = x[:, S.FW_SPEED]
    return out[0] if one else out


def full_state(x_bal, vehicle, *, x=0.0, y=0.0, yaw=0.0) -> np.ndarray:
    """Full rolling state (n, 13) (or (13,)) of balance states (n, 6), inverse of
    :func:`balance_coordinates`: v_lat = 0, ω_L = (v − dΩ)/r − θ̇, ω_R = (v + dΩ)/r − θ̇, both wheel
    angles s/r − θ (so that the odometry gives back s).  ``x``, ``y`` (m) and ``yaw`` (rad) place O."""
    v = load_vehicle(vehicle)
    b = as_array(x_bal, "x_bal")
    one = b.ndim == 1
    b = as_array(b[None, :] if one else b, "x_bal", (None, NB))
    r, d = _rd(v)
    out = np.zeros((b.shape[0], S.NX))
    out[:, S.X], out[:, S.Y], out[:, S.YAW] = x, y, yaw
    out[:, S.THETA] = b[:, BTHETA]
    out[:, S.WL_ANG] = out[:, S.WR_ANG] = b[:, BS] / r - b[:, BTHETA]
    out[:, S.V] = b[:, BV]
    out[:, S.YAW_RATE] = b[:, BYAW_RATE]
    out[:, S.THETA_DOT] = b[:, BTHETA_DOT]
    out[:, S.FW_SPEED] = b[:, BFW_SPEED]
    out[:, S.WL_SPEED] = (b[:, BV] - d * b[:, BYAW_RATE]) / r - b[:, BTHETA_DOT]
    out[:, S.WR_SPEED] = (b[:, BV] + d * b[:, BYAW_RATE]) / r - b[:, BTHETA_DOT]
    return out[0] if one else out


def rolling_residual(x13, vehicle) -> np.ndarray:
    """(n, 3) residual of the rolling constraints [v_lat, ω_L − ω_L(v, Ω, θ̇), ω_R − …] (m/s, rad/s, rad/s)."""
    v = load_vehicle(vehicle)
    x = np.atleast_2d(as_array(x13, "x13"))
    r, d = _rd(v)
    return np.stack([x[:, S.VLAT],
                     x[:, S.WL_SPEED] - ((x[:, S.V] - d * x[:, S.YAW_RATE]) / r - x[:, S.THETA_DOT]),
                     x[:, S.WR_SPEED] - ((x[:, S.V] + d * x[:, S.YAW_RATE]) / r - x[:, S.THETA_DOT])], axis=1)


# --- CasADi balance dynamics -----------------------------------------------------------------

class BalanceDynamics(NamedTuple):
    """CasADi Functions of one vehicle in balance coordinates (build once, reuse)."""
    vehicle: Vehicle
    f: ca.Function          #: f(x_bal[6], u[3]) -> x_bal_dot[6]
    jacobians: ca.Function  #: J(x_bal, u) -> (A[6x6], B[6x3]), exact
    residual: ca.Function   #: g(z[4] = (θ, τ_L, τ_R, τ_f), Ω, ω_f) -> ([v̇, θ̈, Ω̇, ω̇_f], ∂g/∂z)


def balance_dynamics(vehicle) -> BalanceDynamics:
    """Build the balance-coordinate CasADi Functions of ``vehicle`` (about 0.4 s)."""
    v = load_vehicle(vehicle)
    f13 = rolling_dynamics(v)
    r, d = _rd(v)
    xb = ca.SX.sym("x_bal", NB)
    u = ca.SX.sym("u", S.NU)
    s, th, vel, thd, Om, wf = (xb[i] for i in range(NB))
    # The map x_bal -> x13 (rolling, O at the origin, heading 0); positions do not enter f13's speeds.
    x13 = ca.vertcat(0, 0, 0, th, s / r - th, s / r - th, vel, 0, Om, thd, wf,
                     (vel - d * Om) / r - thd, (vel + d * Om) / r - thd)
    xd = f13(x13, u)
    fb = ca.vertcat(vel, thd, *[xd[i] for i in _ACC_ROWS])
    f = ca.Function("balance_dynamics", [xb, u], [fb], ["x_bal", "u"], ["x_bal_dot"])
    jac = ca.Function("balance_jacobians", [xb, u], [ca.jacobian(fb, xb), ca.jacobian(fb, u)],
                      ["x_bal", "u"], ["A", "B"])
    z = ca.SX.sym("z", 4)
    Om_s, wf_s = ca.SX.sym("Omega"), ca.SX.sym("omega_f")
    g = f(ca.vertcat(0, z[0], 0, 0, Om_s, wf_s), z[1:4])[2:6]
    res = ca.Function("equilibrium_residual", [z, Om_s, wf_s], [g, ca.jacobian(g, z)],
                      ["z", "Omega", "omega_f"], ["g", "dg_dz"])
    return BalanceDynamics(vehicle=v, f=f, jacobians=jac, residual=res)


def _dynamics(vehicle, dynamics: BalanceDynamics | None) -> BalanceDynamics:
    if dynamics is not None:
        if not isinstance(dynamics, BalanceDynamics):
            raise LinearisationError(f"dynamics: expected a BalanceDynamics, got {type(dynamics).__name__}")
        return dynamics
    return balance_dynamics(vehicle)


# --- operating point -------------------------------------------------------------------------

class OperatingPoint(NamedTuple):
    """A steady spinning upright: O at rest, θ̇ = 0, yaw rate and flywheel speed held."""
    yaw_rate: float          #: rad/s, Ω
    flywheel_speed: float    #: rad/s, ω_f relative to the chassis
    x_eq: np.ndarray         #: (6,) balance state [0, θ_eq, 0, 0, Ω, ω_f]
    u_eq: np.ndarray         #: (3,) N m, torques that hold it
    residual: float          #: max |[v̇, θ̈, Ω̇, ω̇_f]| left at (x_eq, u_eq), m/s² and rad/s²
    iterations: int          #: Newton iterations used


def operating_point(vehicle, yaw_rate: float = 0.0, flywheel_speed: float | None = None, *,
                    dynamics: BalanceDynamics | None = None, tol: float = 1e-10,
                    max_iter: int = 30) -> OperatingPoint:
    """The steady spinning upright at (Ω, ω_f) by Newton's method on the exact Jacobian.

    ``flywheel_speed`` defaults to the vehicle's nominal speed (rad/s).  The Newton step is the
    least-squares solution (np.linalg.lstsq), so a singular Jacobian (a continuum of equilibria)
    returns the one nearest the upright with zero torque, where the iteration starts.  Raises
    :class:`LinearisationError` if the residual does not fall below ``tol`` (m/s², rad/s²) or if
    the pitch found is not within 45° of the upright.
    """
    dyn = _dynamics(vehicle, dynamics)
    v = dyn.vehicle
    wf = v.flywheel.nominal_speed if flywheel_speed is None else flywheel_speed
    Om = float(as_array(yaw_rate, "yaw_rate", ()))
    wf = float(as_array(wf, "flywheel_speed", ()))
    z = np.zeros(4)
    res = math.inf
    for it in range(max_iter + 1):
        g, J = dyn.residual(z, Om, wf)
        g = np.asarray(g).ravel()
        res = float(np.max(np.abs(g)))
        if res <= tol:
            break
        if it == max_iter:
            break
        # Newton: J Δz = −g (least squares if J is singular).
        dz = np.linalg.lstsq(np.asarray(J), -g, rcond=None)[0]
        z = z + dz
    if not res <= tol:
        raise LinearisationError(
            f"{v.name}: no steady spinning upright found at yaw_rate = {Om:.6g} rad/s, flywheel_speed = {wf:.6g} rad/s "
            f"(Newton residual {res:.3g} after {max_iter} iterations)")
    if not abs(z[0]) < math.pi / 4:
        raise LinearisationError(
            f"{v.name}: the steady spinning state at yaw_rate = {Om:.6g} rad/s, flywheel_speed = {wf:.6g} rad/s "
            f"leans at theta = {math.degrees(z[0]):.3g} deg: not an upright to balance about")
    x_eq = np.array([0.0, z[0], 0.0, 0.0, Om, wf])
    return OperatingPoint(yaw_rate=Om, flywheel_speed=wf, x_eq=x_eq, u_eq=z[1:].copy(), residual=res, iterations=it)


# --- linear model ------------------------------------------------------------------------------

class LinearModel(NamedTuple):
    """Linearisation of the balance plant at one operating point."""
    continuous: ct.StateSpace          #: ẋ = A x̃ + B ũ, y = x̃ (deviations from x_eq, u_eq); 6 states
    discrete: ct.StateSpace | None     #: ZOH at the control period, with the input delay states
    x_eq: np.ndarray                   #: (6,) balance state of the operating point
    u_eq: np.ndarray                   #: (3,) N m
    op: OperatingPoint
    dt: float                          #: s, sample period of ``discrete``
    delay_samples: int                 #: input delay of ``discrete``, whole periods
    state_units: tuple                 #: units of the discrete model's states (6 + 3 d)
    input_units: tuple                 #: N m

    @property
    def state_names(self) -> tuple:
        """Names of the discrete model's states (the balance states, then the delayed inputs)."""
        return delayed_state_names(self.delay_samples)


def delayed_state_names(delay_samples: int) -> tuple:
    """Balance state names followed by ``<input>_delay<k>`` for k = 1..d (u_{k−1} … u_{k−d})."""
    return BALANCE_NAMES + tuple(f"{n}_delay{k}" for k in range(1, delay_samples + 1) for n in INPUT_NAMES)


def delayed_state_units(delay_samples: int) -> tuple:
    return BALANCE_UNITS + INPUT_UNITS * delay_samples


def _check_delay(delay_samples) -> int:
    if isinstance(delay_samples, bool) or not isinstance(delay_samples, (int, np.integer)) or delay_samples < 0:
        raise LinearisationError(f"delay_samples = {delay_samples!r}: must be an integer >= 0 (control periods)")
    return int(delay_samples)


def add_input_delay(sysd: ct.StateSpace, delay_samples: int) -> ct.StateSpace:
    """Discrete system with ``delay_samples`` whole-period input delay as extra states.

    z_{k+1} = [[A, B, 0…], [0, 0, …], [0, I, 0…], …] z_k + [0; I; 0…] u_k: the first buffer holds
    u_{k−1}, the last u_{k−d}, and the plant is driven by the last.  Outputs stay y = C x.
    """
    d = _check_delay(delay_samples)
    if d == 0:
        return sysd
    A, B, C, D = (np.asarray(m) for m in (sysd.A, sysd.B, sysd.C, sysd.D))
    n, m = B.shape
    N = n + d * m
    Az = np.zeros((N, N))
    Bz = np.zeros((N, m))
    Az[:n, :n] = A
    Az[:n, N - m:] = B                      # x_{k+1} = A x_k + B u_{k−d}
    Bz[n:n + m, :] = np.eye(m)              # buffer 1 ← u_k
    for k in range(1, d):                   # buffer k+1 ← buffer k
        Az[n + k * m:n + (k + 1) * m, n + (k - 1) * m:n + k * m] = np.eye(m)
    Cz = np.hstack([C, np.zeros((C.shape[0], d * m))])
    names = list(sysd.state_labels) + [f"{u}_delay{k}" for k in range(1, d + 1) for u in sysd.input_labels]
    return ct.ss(Az, Bz, Cz, D, sysd.dt, states=names, inputs=list(sysd.input_labels),
                 outputs=list(sysd.output_labels), name=f"{sysd.name}_delay{d}")


def linearise(vehicle, op: OperatingPoint | None = None, *, delay_samples: int = 0, discrete: bool = True,
              dynamics: BalanceDynamics | None = None) -> LinearModel:
    """Exact linearisation of the balance plant at ``op`` (default: Ω = 0, nominal ω_f).

    The systems act on deviations x̃ = x_bal − x_eq, ũ = u − u_eq and output y = x̃.
    ``discrete``: also return the ZOH model at the vehicle's control period, with
    ``delay_samples`` whole periods of input delay appended as states.
    """
    dyn = _dynamics(vehicle, dynamics)
    v = dyn.vehicle
    d = _check_delay(delay_samples)
    if op is None:
        op = operating_point(v, 0.0, None, dynamics=dyn)
    if not isinstance(op, OperatingPoint):
        raise LinearisationError(f"op: expected an OperatingPoint, got {type(op).__name__}")
    A, B = (np.asarray(m) for m in dyn.jacobians(op.x_eq, op.u_eq))
    name = re.sub(r"[^A-Za-z0-9_]", "_", v.name) + "_balance"     # python-control forbids '.' in names
    sysc = ct.ss(A, B, np.eye(NB), np.zeros((NB, S.NU)), states=list(BALANCE_NAMES), inputs=list(INPUT_NAMES),
                 outputs=list(BALANCE_NAMES), name=name)
    sysd = None
    T = v.control_period
    if discrete:
        sysd = add_input_delay(sysc.sample(T, "zoh", name=f"{name}_zoh"), d)
    return LinearModel(continuous=sysc, discrete=sysd, x_eq=op.x_eq.copy(), u_eq=op.u_eq.copy(), op=op, dt=T,
                       delay_samples=d, state_units=delayed_state_units(d if discrete else 0),
                       input_units=INPUT_UNITS)


def open_loop_poles(vehicle, *, dynamics: BalanceDynamics | None = None) -> np.ndarray:
    """Continuous open-loop poles (rad/s) at the ordinary balancing point (Ω = 0, nominal ω_f, u = 0)."""
    lin = linearise(vehicle, None, discrete=False, dynamics=dynamics)
    return np.linalg.eigvals(np.asarray(lin.continuous.A))


# --- integration of the nonlinear balance dynamics ---------------------------------------------

def sampled_step(dynamics: BalanceDynamics, dt: float, substeps: int = 2) -> ca.Function:
    """CasADi Function ``F(x_bal, u) -> x_bal`` after one control period ``dt`` (s) with u held:
    classic RK4 with ``substeps`` steps of h = dt/substeps on the exact balance dynamics,

        k₁ = f(x, u), k₂ = f(x + h k₁/2, u), k₃ = f(x + h k₂/2, u), k₄ = f(x + h k₃, u),
        x ← x + h (k₁ + 2k₂ + 2k₃ + k₄)/6.
    """
    if not (isinstance(substeps, (int, np.integer)) and substeps >= 1):
        raise LinearisationError(f"substeps = {substeps!r}: must be an integer >= 1")
    if not (math.isfinite(dt) and dt > 0):
        raise LinearisationError(f"dt = {dt!r}: must be > 0 s")
    x = ca.MX.sym("x_bal", NB)
    u = ca.MX.sym("u", S.NU)
    h = dt / substeps
    xx = x
    for _ in range(int(substeps)):
        k1 = dynamics.f(xx, u)
        k2 = dynamics.f(xx + 0.5 * h * k1, u)
        k3 = dynamics.f(xx + 0.5 * h * k2, u)
        k4 = dynamics.f(xx + h * k3, u)
        xx = xx + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("balance_step", [x, u], [xx], ["x_bal", "u"], ["x_next"])


def simulate_sampled(dynamics: BalanceDynamics, x0, gain, x_eq, u_eq, *, dt: float, steps: int,
                     delay_samples: int = 0, substeps: int = 2, u_max=None) -> tuple[np.ndarray, np.ndarray]:
    """Nonlinear balance dynamics (CasADi rolling, no torque limits unless ``u_max``) under the
    sampled feedback u_k = u_eq − K (z_k − z_eq), held for ``dt`` (RK4, ``substeps`` per period,
    see :func:`sampled_step`).  With a delay d the plant is driven by u_{k−d} (the buffer starts at u_eq).

    ``x0`` (n, 6) balance states; ``gain`` (3, 6 + 3 d); ``u_max`` (3,) N m.
    Returns (x (steps+1, n, 6), u (steps, n, 3)), u the commands computed at each step.
    """
    x0 = as_array(x0, "x0", (None, NB))
    n = x0.shape[0]
    d = _check_delay(delay_samples)
    K = as_array(gain, "gain", (S.NU, NB + S.NU * d))
    x_eq = as_array(x_eq, "x_eq", (NB,))
    u_eq = as_array(u_eq, "u_eq", (S.NU,))
    step = sampled_step(dynamics, dt, substeps).map(n)
    x = np.empty((steps + 1, n, NB))
    u = np.empty((steps, n, S.NU))
    x[0] = x0
    # buf[j] holds u_{k−1−j}: buf[0] = u_{k−1}, buf[d−1] = u_{k−d}.
    buf = np.broadcast_to(u_eq, (d, n, S.NU)).copy()
    for k in range(steps):
        z = x[k] - x_eq
        zb = np.concatenate([z] + [buf[j] - u_eq for j in range(d)], axis=1) if d else z
        # u = u_eq − K (z − z_eq)
        uk = u_eq - zb @ K.T
        if u_max is not None:
            uk = np.clip(uk, -np.asarray(u_max), np.asarray(u_max))
        u[k] = uk
        applied = buf[d - 1].copy() if d else uk
        if d:
            buf[1:] = buf[:-1].copy()
            buf[0] = uk
        x[k + 1] = np.asarray(step(x[k].T, applied.T)).T
    return x, u


def simulate_linear(sysd: ct.StateSpace, z0, gain, *, steps: int) -> np.ndarray:
    """Deviation states (steps+1, n, nz) of z_{k+1} = (A_d − B_d K) z_k (no limits)."""
    A, B = np.asarray(sysd.A), np.asarray(sysd.B)
    K = as_array(gain, "gain", (B.shape[1], A.shape[0]))
    z0 = as_array(z0, "z0", (None, A.shape[0]))
    Acl = A - B @ K
    z = np.empty((steps + 1, z0.shape[0], A.shape[0]))
    z[0] = z0
    for k in range(steps):
        z[k + 1] = z[k] @ Acl.T
    return z


# --- validity map -------------------------------------------------------------------------------

class ValidityMap(NamedTuple):
    """Linear vs nonlinear closed loop from initial tilts; errors are relative to the initial tilt."""
    angles_deg: np.ndarray       #: (m,) deg, initial tilts θ₀ tried
    pitch_error: np.ndarray      #: (m,) max_t |θ_nl − θ_lin| / θ₀ (dimensionless; inf if non-finite)
    tolerance: float             #: dimensionless, the stated bound on pitch_error
    validity_angle_deg: float    #: deg, largest θ₀ with pitch_error ≤ tolerance for it and all smaller θ₀
                                 #: (0 if the smallest fails; the largest tried if none fails)
    horizon: float               #: s, length of each comparison
    yaw_rate: float              #: rad/s, operating point
    flywheel_speed: float        #: rad/s


def validity_map(model: LinearModel, gain, *, dynamics: BalanceDynamics | None = None, vehicle=None,
                 tolerance: float = 0.05, max_angle_deg: float = 40.0, step_deg: float = 1.0,
                 horizon: float = 1.0, substeps: int = 2) -> ValidityMap:
    """Largest initial tilt for which the linear model predicts the nonlinear closed loop.

    Both loops run the same sampled state feedback ``gain`` (3 × nz, on the discrete model's
    states), u = u_eq − K (z − z_eq), from x₀ = x_eq + θ₀ e_θ for θ₀ = step, 2·step, …,
    max_angle_deg, over ``horizon`` seconds, with no torque limits.  The nonlinear loop is the
    CasADi rolling dynamics integrated by RK4 (``substeps`` per control period).
    """
    if model.discrete is None:
        raise LinearisationError("validity_map: the model has no discrete system (linearise with discrete=True)")
    for name, val in (("tolerance", tolerance), ("max_angle_deg", max_angle_deg), ("step_deg", step_deg),
                      ("horizon", horizon)):
        if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
            raise LinearisationError(f"validity_map: {name} = {val!r}: must be a finite number > 0")
    if not max_angle_deg < 90:
        raise LinearisationError(f"validity_map: max_angle_deg = {max_angle_deg!r}: must be < 90")
    dyn = dynamics if dynamics is not None else balance_dynamics(vehicle)
    angles = np.arange(1, int(math.floor(max_angle_deg / step_deg + 1e-9)) + 1) * step_deg
    th0 = np.radians(angles)
    steps = max(1, int(round(horizon / model.dt)))
    nz = model.discrete.nstates
    z0 = np.zeros((angles.size, nz))
    z0[:, BTHETA] = th0
    x0 = model.x_eq + z0[:, :NB]
    with np.errstate(all="ignore"):
        z_lin = simulate_linear(model.discrete, z0, gain, steps=steps)
        x_nl, _ = simulate_sampled(dyn, x0, gain, model.x_eq, model.u_eq, dt=model.dt, steps=steps,
                                   delay_samples=model.delay_samples, substeps=substeps)
        diff = np.abs((x_nl[:, :, BTHETA] - model.x_eq[BTHETA]) - z_lin[:, :, BTHETA])
        err = np.max(diff, axis=0) / th0
    err = np.where(np.isfinite(err), err, np.inf)
    bad = np.nonzero(~(err <= tolerance))[0]
    if bad.size == 0:
        valid = float(angles[-1])
    else:
        valid = float(angles[bad[0] - 1]) if bad[0] > 0 else 0.0
    return ValidityMap(angles_deg=angles, pitch_error=err, tolerance=float(tolerance), validity_angle_deg=valid,
                       horizon=steps * model.dt, yaw_rate=model.op.yaw_rate, flywheel_speed=model.op.flywheel_speed)
