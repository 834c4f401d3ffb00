"""Gain schedule of the balance LQR over yaw rate Ω and flywheel speed ω_f.

Near the upright with yaw on, the pitch stiffness is m g h − H Ω + (ΔI + r m h) Ω² per radian
(H = I'₁ ω_f; physics notes), so the balance plant linearised at (Ω, ω_f) changes with both: at the
reference vehicle's nominal flywheel speed the upright is unstable at Ω = 0 (pole +12.9 rad/s),
gyroscopically stable around Ω = +3 rad/s (poles ±6.8j rad/s) and more unstable at Ω = −6 rad/s
(+24.9 rad/s).  After the handover the yaw is braked to zero, so the balance controller must work
along the whole way; it is scheduled.

Design.  At every node (Ω_i, ω_f,j) of a rectangular grid the steady spinning upright
(x_eq, u_eq) is found and the plant linearised there (:func:`plants.linearise.operating_point`,
:func:`plants.linearise.linearise`); an LQR with the same weights gives K_ij and the Riccati
matrix S_ij (:func:`controllers.lqr.lqr_design`).

Interpolation (:meth:`GainSchedule.gain`).  Bilinear in (Ω, ω_f), with the query clamped to the
grid: outside [Ω_0, Ω_{n−1}] the edge nodes' values are used (no extrapolation):

    Ω* = clip(Ω, Ω_0, Ω_{n−1}),  i: Ω_i ≤ Ω* ≤ Ω_{i+1},  a = (Ω* − Ω_i)/(Ω_{i+1} − Ω_i)
    (same for ω_f with j, b)
    K(Ω, ω_f) = (1−a)(1−b) K_ij + a(1−b) K_{i+1,j} + (1−a) b K_{i,j+1} + a b K_{i+1,j+1}

and likewise x_eq, u_eq and S.  At a node the weights are exactly 0 and 1, so gain(node) returns
the node design bit for bit.  The interpolated S is not a Riccati solution; it is what a Lyapunov
level set between nodes uses (:meth:`GainSchedule.lyapunov`).  With a single node along an axis
that axis is constant.

Use.  The schedule is evaluated at the *reference* (Ω_ref, ω_f,ref), not at the measured state:
the loop u = u_eq(Ω_ref) − K(Ω_ref)(x − x_eq(Ω_ref)) then regulates the yaw-rate error Ω − Ω_ref,
and braking Ω_ref to zero brakes the yaw (controllers/balance.py).  Sign convention as in
controllers/lqr.py: u = u_eq − K (x − x_eq).

States.  Without input delay the state is the balance state x_bal = [s, θ, v, θ̇, Ω, ω_f]
(plants/linearise.py).  With ``delay_samples`` = d the design state appends the d past inputs
(u_{k−1} … u_{k−d}); their equilibrium entries in x_eq are u_eq.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from plants.checks import InputError, as_array
from plants.linearise import (BalanceDynamics, balance_dynamics, delayed_state_names, delayed_state_units,
                              linearise, operating_point)
from plants.state import INPUT_NAMES
from .lqr import DesignError, LqrResult, bryson_weights, lqr_design

__all__ = ["GainSchedule", "design_schedule", "design_schedule_grid", "bilinear_weights", "schedule_stability", "base_controllability",
           "MidpointCheck", "midpoint_check"]


def _grid(values, name: str) -> np.ndarray:
    a = as_array(values, name, (None,))
    if a.size < 1:
        raise InputError(f"{name}: needs at least one node")
    if a.size > 1 and not np.all(np.diff(a) > 0):
        raise InputError(f"{name} = {a.tolist()}: nodes must be strictly increasing")
    return a


def bilinear_weights(nodes: np.ndarray, q) -> tuple[np.ndarray, np.ndarray]:
    """Lower node index i (n,) and weight a (n,) in [0, 1] of queries q (n,) on ``nodes`` (clamped).

    a = (q* − x_i)/(x_{i+1} − x_i) with q* = clip(q, x_0, x_{n−1}); for a single node i = 0, a = 0.
    """
    q = np.asarray(q, dtype=float)
    if nodes.size == 1:
        return np.zeros(q.shape, dtype=int), np.zeros(q.shape)
    qc = np.clip(q, nodes[0], nodes[-1])
    i = np.clip(np.searchsorted(nodes, qc, side="right") - 1, 0, nodes.size - 2)
    a = (qc - nodes[i]) / (nodes[i + 1] - nodes[i])
    return i, np.clip(a, 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class GainSchedule:
    """LQR designs on a grid of yaw rate × flywheel speed (arrays read-only)."""
    yaw_rate: np.ndarray         #: (n_a,) rad/s, strictly increasing nodes Ω_i
    flywheel_speed: np.ndarray   #: (n_b,) rad/s, strictly increasing nodes ω_f,j
    K: np.ndarray                #: (n_a, n_b, n_u, n_x) N m per state unit; u = u_eq − K (x − x_eq)
    S: np.ndarray                #: (n_a, n_b, n_x, n_x) Riccati solutions (cost-to-go x̃ᵀ S x̃)
    x_eq: np.ndarray             #: (n_a, n_b, n_x) design state of the steady spinning upright
    u_eq: np.ndarray             #: (n_a, n_b, n_u) N m, torques that hold it
    poles: np.ndarray            #: (n_a, n_b, n_x) complex, closed-loop eigenvalues at each node (z if dt > 0)
    dt: float                    #: s, sample period of the designs (0: continuous)
    delay_samples: int = 0       #: whole periods of input delay in the design model
    state_names: tuple = field(default=())   #: n_x names (balance states, then delayed inputs)
    input_names: tuple = field(default=INPUT_NAMES)

    def __post_init__(self):
        a = _grid(self.yaw_rate, "schedule.yaw_rate")
        b = _grid(self.flywheel_speed, "schedule.flywheel_speed")
        K = as_array(self.K, "schedule.K", (a.size, b.size, None, None))
        nu, nx = K.shape[2:]
        arrays = {"yaw_rate": a, "flywheel_speed": b, "K": K,
                  "S": as_array(self.S, "schedule.S", (a.size, b.size, nx, nx)),
                  "x_eq": as_array(self.x_eq, "schedule.x_eq", (a.size, b.size, nx)),
                  "u_eq": as_array(self.u_eq, "schedule.u_eq", (a.size, b.size, nu))}
        poles = np.asarray(self.poles, dtype=complex)
        if poles.shape != (a.size, b.size, nx):
            raise InputError(f"schedule.poles: expected shape {(a.size, b.size, nx)}, got {poles.shape}")
        arrays["poles"] = poles
        for k, arr in arrays.items():
            arr = np.array(arr, copy=True)
            arr.setflags(write=False)
            object.__setattr__(self, k, arr)
        if not (math.isfinite(self.dt) and self.dt >= 0):
            raise InputError(f"schedule.dt = {self.dt!r}: must be >= 0 s")
        names = tuple(self.state_names) or delayed_state_names(self.delay_samples)
        if len(names) != nx:
            raise InputError(f"schedule.state_names: {len(names)} names for {nx} states")
        object.__setattr__(self, "state_names", names)
        object.__setattr__(self, "input_names", tuple(self.input_names))

    @property
    def shape(self) -> tuple[int, int]:
        return self.K.shape[:2]

    @property
    def nx(self) -> int:
        return self.K.shape[3]

    @property
    def nu(self) -> int:
        return self.K.shape[2]

    def _interp(self, table: np.ndarray, yaw_rate, flywheel_speed) -> np.ndarray:
        """Bilinear interpolation of ``table`` (n_a, n_b, …) at queries (n,) → (n, …)."""
        om = np.atleast_1d(np.asarray(yaw_rate, dtype=float))
        wf = np.atleast_1d(np.asarray(flywheel_speed, dtype=float))
        om, wf = np.broadcast_arrays(om, wf)
        if om.ndim != 1:
            raise InputError(f"yaw_rate, flywheel_speed: expected shape (n,), got {om.shape}")
        if not (np.all(np.isfinite(om)) and np.all(np.isfinite(wf))):
            raise InputError("yaw_rate, flywheel_speed: contain NaN or inf")
        i, a = bilinear_weights(self.yaw_rate, om)
        j, b = bilinear_weights(self.flywheel_speed, wf)
        i1 = np.minimum(i + 1, self.yaw_rate.size - 1)
        j1 = np.minimum(j + 1, self.flywheel_speed.size - 1)
        ext = (slice(None),) + (None,) * (table.ndim - 2)
        a, b = a[ext], b[ext]
        # K = (1−a)(1−b) K_ij + a(1−b) K_{i+1,j} + (1−a) b K_{i,j+1} + a b K_{i+1,j+1}
        return ((1 - a) * (1 - b) * table[i, j] + a * (1 - b) * table[i1, j]
                + (1 - a) * b * table[i, j1] + a * b * table[i1, j1])

    def gain(self, yaw_rate, flywheel_speed) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K (n, n_u, n_x), x_eq (n, n_x), u_eq (n, n_u)) at (Ω, ω_f) (n,) each, bilinear, clamped to the grid."""
        return (self._interp(self.K, yaw_rate, flywheel_speed), self._interp(self.x_eq, yaw_rate, flywheel_speed),
                self._interp(self.u_eq, yaw_rate, flywheel_speed))

    def lyapunov(self, yaw_rate, flywheel_speed) -> np.ndarray:
        """S (n, n_x, n_x) at (Ω, ω_f), bilinear, clamped (exact at the nodes)."""
        return self._interp(self.S, yaw_rate, flywheel_speed)

    def node(self, i: int, j: int) -> dict:
        """The design at node (i, j): yaw_rate, flywheel_speed, K, S, x_eq, u_eq, poles."""
        return {"yaw_rate": float(self.yaw_rate[i]), "flywheel_speed": float(self.flywheel_speed[j]),
                "K": self.K[i, j], "S": self.S[i, j], "x_eq": self.x_eq[i, j], "u_eq": self.u_eq[i, j],
                "poles": self.poles[i, j]}

    # -- serialisation (JSON-safe lists; poles as [re, im] pairs) ---------------------------
    def to_dict(self) -> dict:
        return {"yaw_rate": self.yaw_rate.tolist(), "flywheel_speed": self.flywheel_speed.tolist(),
                "K": self.K.tolist(), "S": self.S.tolist(), "x_eq": self.x_eq.tolist(), "u_eq": self.u_eq.tolist(),
                "poles": np.stack([self.poles.real, self.poles.imag], axis=-1).tolist(), "dt": self.dt,
                "delay_samples": self.delay_samples, "state_names": list(self.state_names),
                "input_names": list(self.input_names)}

    @classmethod
    def from_dict(cls, d: dict) -> "GainSchedule":
        try:
            p = np.asarray(d["poles"], dtype=float)
            return cls(yaw_rate=np.asarray(d["yaw_rate"], dtype=float),
                       flywheel_speed=np.asarray(d["flywheel_speed"], dtype=float),
                       K=np.asarray(d["K"], dtype=float), S=np.asarray(d["S"], dtype=float),
                       x_eq=np.asarray(d["x_eq"], dtype=float), u_eq=np.asarray(d["u_eq"], dtype=float),
                       poles=p[..., 0] + 1j * p[..., 1], dt=float(d["dt"]), delay_samples=int(d["delay_samples"]),
                       state_names=tuple(d["state_names"]), input_names=tuple(d["input_names"]))
        except KeyError as exc:
            raise InputError(f"schedule: missing key {exc.args[0]!r}") from None
        except (TypeError, ValueError, IndexError) as exc:
            raise InputError(f"schedule: malformed ({exc})") from None


def design_schedule(vehicle, settings=None, *, dynamics: BalanceDynamics | None = None) -> GainSchedule:
    """The schedule of a design file's settings (controllers.design.DesignSettings; None: the defaults):
    its grid, Bryson weights (defaults from the vehicle's limits), method and delay.  See
    :func:`design_schedule_grid` for the explicit form."""
    from .design import DesignSettings, default_input_max
    from .lqr import LqrMethod
    dyn = dynamics if dynamics is not None else balance_dynamics(vehicle)
    v = dyn.vehicle
    st = DesignSettings() if settings is None else settings
    if not isinstance(st, DesignSettings):
        raise InputError(f"settings: expected DesignSettings, got {type(st).__name__}")
    return design_schedule_grid(v, st.yaw_rate_nodes, st.flywheel_nodes(v), state_max=st.resolved_state_max(v),
                                input_max=st.resolved_input_max(v), discrete=st.method is LqrMethod.DISCRETE,
                                delay_samples=st.delay_samples, available=default_input_max(v) > 0, dynamics=dyn)


def design_schedule_grid(vehicle, yaw_rate_nodes, flywheel_speed_nodes, *, state_max, input_max,
                    discrete: bool = True, delay_samples: int = 0, available=None,
                    dynamics: BalanceDynamics | None = None) -> GainSchedule:
    """LQR at every node of the grid, Bryson weights Q = diag(1/state_max²), R = diag(1/input_max²).

    ``state_max`` has 6 entries (balance states); with a delay the delayed inputs get the weights of
    ``input_max``.  ``available`` marks the usable inputs (controllers.lqr.lqr_design).  A node whose
    upright cannot be found or stabilised raises :class:`DesignError` naming the node.
    """
    dyn = dynamics if dynamics is not None else balance_dynamics(vehicle)
    v = dyn.vehicle
    a = _grid(yaw_rate_nodes, "schedule.yaw_rate")
    b = _grid(flywheel_speed_nodes, "schedule.flywheel_speed")
    d = int(delay_samples)
    xm = np.concatenate([as_array(state_max, "state_max", (6,), finite=False),
                         np.tile(as_array(input_max, "input_max", (len(INPUT_NAMES),)), d)])
    W = bryson_weights(xm, input_max)
    nx, nu = 6 + 3 * d, len(INPUT_NAMES)
    K = np.empty((a.size, b.size, nu, nx))
    S = np.empty((a.size, b.size, nx, nx))
    xe = np.empty((a.size, b.size, nx))
    ue = np.empty((a.size, b.size, nu))
    poles = np.empty((a.size, b.size, nx), dtype=complex)
    dt = 0.0
    for i, om in enumerate(a):
        for j, wf in enumerate(b):
            where = f"schedule node yaw_rate = {om:.6g} rad/s, flywheel_speed = {wf:.6g} rad/s"
            try:
                op = operating_point(v, float(om), float(wf), dynamics=dyn)
                lin = linearise(v, op, delay_samples=d, discrete=discrete, dynamics=dyn)
                sys = lin.discrete if discrete else lin.continuous
                res: LqrResult = lqr_design(sys, W.Q, W.R, available=available)
            except InputError as exc:
                raise DesignError(f"{v.name}: {where}: {exc}") from None
            K[i, j], S[i, j], poles[i, j] = res.K, res.S, res.poles
            xe[i, j, :6] = lin.x_eq
            xe[i, j, 6:] = np.tile(lin.u_eq, d)
            ue[i, j] = lin.u_eq
            dt = res.dt
    names = delayed_state_names(d)
    return GainSchedule(yaw_rate=a, flywheel_speed=b, K=K, S=S, x_eq=xe, u_eq=ue, poles=poles, dt=dt,
                        delay_samples=d, state_names=names, input_names=INPUT_NAMES)


def schedule_stability(schedule: GainSchedule, vehicle, yaw_rates, flywheel_speeds, *,
                       dynamics: BalanceDynamics | None = None) -> np.ndarray:
    """Spectral abscissa of the linearisation at each (Ω, ω_f) pair closed with the *interpolated* gain.

    Returns (n,) max |eig(A_d − B_d K(Ω, ω_f))| for a discrete schedule (stable: < 1), or
    max Re eig(A − B K) in rad/s for a continuous one (stable: < 0).
    """
    dyn = dynamics if dynamics is not None else balance_dynamics(vehicle)
    v = dyn.vehicle
    om = np.atleast_1d(np.asarray(yaw_rates, dtype=float))
    wf = np.atleast_1d(np.asarray(flywheel_speeds, dtype=float))
    om, wf = np.broadcast_arrays(om, wf)
    K, _, _ = schedule.gain(om, wf)
    discrete = schedule.dt > 0
    out = np.empty(om.size)
    for k in range(om.size):
        lin = linearise(v, operating_point(v, float(om[k]), float(wf[k]), dynamics=dyn),
                        delay_samples=schedule.delay_samples, discrete=discrete, dynamics=dyn)
        sys = lin.discrete if discrete else lin.continuous
        ev = np.linalg.eigvals(np.asarray(sys.A) - np.asarray(sys.B) @ K[k])
        out[k] = np.max(np.abs(ev)) if discrete else np.max(ev.real)
    return out


def base_controllability(A, B) -> float:
    """Signed measure c of how far the base speed is from uncontrollable at λ = 0 (continuous A, B).

    With the pitch settled (θ̈ = 0, θ̇ = 0) a common-mode wheel torque τ (τ_L = τ_R = τ) accelerates the
    base by v̇ = (B_v − A_vθ A_θθ⁻¹ B_θ) τ: the direct push of the wheels less the push of the lean it
    causes.  c is the determinant of the (θ̇, θ̈, v̇) rows against the (θ, θ̇, τ) columns,

        c = det [[A_θ̇θ, A_θ̇θ̇, B_θ̇ e], [A_θ̈θ, A_θ̈θ̇, B_θ̈ e], [A_v̇θ, A_v̇θ̇, B_v̇ e]],   e = (1, 1, 0),

    which for these plants is −(A_θ̈θ B_v̇ − A_v̇θ B_θ̈).  Where c = 0 the PBH rank of (A, B) at λ = 0
    drops: the base speed cannot be changed by any input, so no linear controller (scheduled or not)
    makes s and v asymptotically stable there.  On the reference vehicle this happens on a curve in
    (Ω, ω_f) where the gyroscopic pitch stiffness has grown to A_v̇θ B_θ̈ / B_v̇ (Ω ≈ 2.64 rad/s at the
    nominal flywheel speed); the LQR gains on s and v change sign across it.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    e = np.array([1.0, 1.0, 0.0])
    rows = (1, 3, 2)                # θ̇ = d/dt θ, θ̈ = d/dt θ̇, v̇ (balance-state indices θ=1, v=2, θ̇=3)
    M = np.array([[A[r, 1], A[r, 3], B[r] @ e] for r in rows])
    return float(np.linalg.det(M))


class MidpointCheck(NamedTuple):
    """Interpolated schedule closed on the exact linearisation at off-grid points."""
    yaw_rate: np.ndarray         #: (m,) rad/s, query points (edge midpoints and cell centres)
    flywheel_speed: np.ndarray   #: (m,) rad/s
    growth: np.ndarray           #: (m,) rad/s, slowest closed-loop mode: ln(max|z|)/T (or max Re s); stable < 0
    crossed: np.ndarray          #: (m,) bool, the interpolating nodes straddle base_controllability = 0
    node_growth: np.ndarray      #: (n_a, n_b) rad/s, same at the nodes (the node designs themselves)

    @property
    def stable(self) -> np.ndarray:
        return self.growth < 0

    @property
    def unexplained(self) -> np.ndarray:
        """Unstable points whose cell is not crossed by the uncontrollable curve (should be none)."""
        return ~self.stable & ~self.crossed


def midpoint_check(schedule: GainSchedule, vehicle, *, dynamics: BalanceDynamics | None = None) -> MidpointCheck:
    """The schedule's interpolated gain on the linearisation at every edge midpoint and cell centre.

    For each point the nodes that interpolate it are recorded, and whether ``base_controllability``
    changes sign among them (the cell is crossed by the curve where the base is uncontrollable).
    """
    dyn = dynamics if dynamics is not None else balance_dynamics(vehicle)
    v = dyn.vehicle
    a, b = schedule.yaw_rate, schedule.flywheel_speed
    na, nb = a.size, b.size
    c = np.empty((na, nb))
    for i in range(na):
        for j in range(nb):
            lin = linearise(v, operating_point(v, float(a[i]), float(b[j]), dynamics=dyn), discrete=False,
                            dynamics=dyn)
            c[i, j] = base_controllability(lin.continuous.A, lin.continuous.B)
    # Query points on the refined grid (index 2i = node i, 2i+1 = midpoint between i and i+1), nodes excluded.
    pts, cells = [], []
    for I in range(2 * na - 1):
        for J in range(2 * nb - 1):
            if I % 2 == 0 and J % 2 == 0:
                continue
            ii = (I // 2, (I + 1) // 2)
            jj = (J // 2, (J + 1) // 2)
            pts.append((0.5 * (a[ii[0]] + a[ii[1]]), 0.5 * (b[jj[0]] + b[jj[1]])))
            cells.append([c[p, q] for p in ii for q in jj])
    pts = np.array(pts).reshape(-1, 2)
    crossed = np.array([min(cc) < 0 < max(cc) for cc in cells], dtype=bool)
    dt = schedule.dt

    def growth(rho):
        return np.log(rho) / dt if dt > 0 else rho

    g = growth(schedule_stability(schedule, v, pts[:, 0], pts[:, 1], dynamics=dyn)) if len(pts) else np.zeros(0)
    node_p = schedule.poles
    node_g = (np.log(np.max(np.abs(node_p), axis=-1)) / dt) if dt > 0 else np.max(node_p.real, axis=-1)
    return MidpointCheck(pts[:, 0], pts[:, 1], g, crossed, node_g)


# Units of the design state (for reports): balance units, then N m per delayed input.
def state_units(delay_samples: int) -> tuple:
    return delayed_state_units(delay_samples)
