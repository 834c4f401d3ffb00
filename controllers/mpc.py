"""Constrained linear MPC for the balance phase, solved by OSQP (set up once, updated every step).

The controller works on a discrete-time linearisation at an operating point
(x_eq, u_eq) — an equilibrium of the linear model — in deviation coordinates
x̃ = x − x_eq, ũ = u − u_eq:

    x̃_{k+1} = A x̃_k + B ũ_k

and solves, every control step, from the measured x̃_0,

    min   Σ_{k=0}^{N-1} [(x̃_k − r_k)ᵀ Q (x̃_k − r_k) + ũ_kᵀ R ũ_k] + (x̃_N − r_N)ᵀ P (x̃_N − r_N) + ρ ‖ε‖²
    s.t.  u_min ≤ u_eq + ũ_k ≤ u_max                        k = 0..N−1   (motor torques, hard)
          w_min ≤ C_b (x_eq + x̃_k) ≤ w_max                  k ∈ 𝒦        (hard state bounds, if any)
          s_min ≤ C_s (x_eq + x̃_k) − ε ≤ s_max,  ε free,  k ∈ 𝒦        (tilt and wheel speeds, soft)

with 𝒦 = {1} ∪ {s, 2s, …} ∪ {N} the constrained steps (``constraint_stride`` s; all steps for
s = 1) and the soft penalty ρ Σ_i w_i ε_i² (a weight per soft row, see :func:`balance_constraints`),

P the solution of the discrete algebraic Riccati equation (DARE) and
K = (R + BᵀPB)⁻¹BᵀPA, so that with no constraint active the first move is
exactly the LQR's, u = u_eq − K (x − x_eq) (Mayne et al. 2000; Rawlings, Mayne
& Diehl, *Model Predictive Control*, 2nd ed., §2.5).  The state constraints
start at k = 1 because x̃_0 is measured, not decided.  The soft bound has one
slack per soft quantity for the whole horizon (as MATLAB's MPC Toolbox does), one
row per step and no ε ≥ 0 rows: for a fixed plan, min ρ ε² over ε with
C_s x_k − ε ∈ [s_min, s_max] for all k is ρ·(largest violation over the horizon)²,
zero inside the bound.  It is a quadratic (not exact) penalty, so a large ρ keeps
the violation small; a soft row can always be met, so it never makes the QP
infeasible.  Sharing the slack keeps the QP small (n = N(nx+nu)+ns sparse,
N nu + ns condensed).

Two QP formulations (``Formulation``), both in OSQP's form
min ½ zᵀ P_qp z + qᵀz, l ≤ A_qp z ≤ u (cost scaled by ½):

* ``SPARSE``: z = [x̃_1..x̃_N, ũ_0..ũ_{N−1}, ε]; the dynamics are equality rows and
  x̃_0 is eliminated, so only the first nx rows of l = u change:  l = u = −A x̃_0.
* ``CONDENSED``: z = [ũ_0..ũ_{N−1}, ε]; X̃ = Φ x̃_0 + Γ Ũ is substituted, so P_qp is
  dense, q = ΓᵀQ̄(Φ x̃_0 − r̄) and the bounds of every state row move with x̃_0.
* ``PRESTABILISED`` (the default): the closed-loop paradigm (Rossiter, Kouvaritakis & Rice 1998;
  Rossiter, *Model-Based Predictive Control*, 2003, ch. 6) with move blocking.  The inputs are
  ũ_k = −K x̃_k + c_k with K the DARE gain, so x̃_{k+1} = (A − BK) x̃_k + B c_k, and the free
  perturbation c is held constant over blocks of steps (``move_blocks``, default 1, 2, 4, 8, 15
  for N = 30): z = [c̄_1..c̄_nc, ε].  Because the terminal cost is the DARE's, the unconstrained
  optimum is c = 0 *exactly* (q = Gq x̃_0 with Gq = 0 up to rounding), for any blocking, so with
  nothing active the first move is still the LQR's.  The input limits become general rows
  (ũ_k is affine in x̃_0 and c̄), imposed at k = 0 and at the constrained steps 𝒦 (the same
  stride as the state rows, :func:`prestabilised_input_steps`); the first move is
  ũ_0 = −K x̃_0 + c̄_1 (``MpcQp.u0_feedback``).  n = nc nu + ns = 18, m = 66 for the
  reference: a small, well-conditioned KKT system instead of the condensed 93 × 123 one.

Which one is faster, and the OSQP settings, were chosen by measurement
(``benchmarks/bench_mpc.py``; the numbers are in the README's "MPC" section).

Every step maps the measurement to the QP vectors by an affine map
(q, l, u) = (q₀, l₀, u₀) + G x̃_0 (+ H r̄ for references), updates OSQP's vectors,
warm-starts (``WarmStart.SHIFTED``: the last plan moved one stage on, the LQR on
the new last stage, the usual receding-horizon warm start; ``WarmStart.PREVIOUS``,
the pre-stabilised default: OSQP's last iterate as it is; after a reset or a
fallback: the LQR rollout from the measured state) and checks the solver status.  Anything
but ``OSQP_SOLVED`` (``OSQP_SOLVED_INACCURATE`` only if allowed) — infeasible,
iteration cap, time limit, non-finite numbers, an update error — hands the step
to saturated LQR, u = clip(u_eq − K (x − x_eq), u_min, u_max); the fallback is
counted, logged (logger ``controllers.mpc``, level WARNING) and reported in the
step result, and the solver is cold-started so a diverged iterate is not reused.

Gain scheduling: :meth:`LinearMpc.set_operating_point` accepts a new
(A, B, x_eq, u_eq) of the same dimensions and pushes the new matrix values into
the existing OSQP solver (same sparsity pattern, one refactorisation, no new
setup).  Call it only when the scheduled point changes.
"""
from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field
from typing import Mapping, NamedTuple

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from plants.checks import InputError, as_array

log = logging.getLogger(__name__)

SolverStatus = osqp.SolverStatus

#: OSQP statuses the controller never accepts as a usable solution.
_OK = frozenset({SolverStatus.OSQP_SOLVED})
_OK_INACCURATE = frozenset({SolverStatus.OSQP_SOLVED, SolverStatus.OSQP_SOLVED_INACCURATE})


class MpcError(InputError):
    """A model, option or settings table the MPC cannot use."""


class Formulation(enum.Enum):
    """How the finite-horizon problem is posed to OSQP (see the module docstring)."""
    SPARSE = "sparse"
    CONDENSED = "condensed"
    PRESTABILISED = "prestabilised"


class WarmStart(enum.Enum):
    """How each solve is warm-started from the last solution (both then cold-start after a fallback)."""
    PREVIOUS = "previous"   #: OSQP's own: the last (z, y) as they are
    SHIFTED = "shifted"     #: the last plan moved one stage on (receding horizon), LQR on the last stage


# OSQP settings that may appear in the design file, with their types.  time_limit is in s.
OSQP_SETTING_TYPES: dict[str, type] = {
    "rho": float, "sigma": float, "alpha": float, "eps_abs": float, "eps_rel": float,
    "eps_prim_inf": float, "eps_dual_inf": float, "max_iter": int, "check_termination": int,
    "scaling": int, "adaptive_rho": int, "adaptive_rho_interval": int, "adaptive_rho_tolerance": float,
    "adaptive_rho_fraction": float, "polishing": bool, "polish_refine_iter": int, "delta": float,
    "warm_starting": bool, "scaled_termination": bool, "check_dualgap": bool, "time_limit": float,
}

#: The controller's default OSQP settings, chosen by measurement (benchmarks/bench_mpc.py, README
#: "MPC"): with the condensed QP and the shifted warm start, a fixed rho = 0.1 (no adaptive-rho
#: refactorisations, which OSQP's vector-mode embedded C code cannot do) converged in a median of
#: 1 iteration (p99 6, max 82) over the benchmark's 5,000-state closed-loop run, where rho = 1
#: needed p99 108 and rho = 10 hit the iteration cap; termination is checked every iteration (a
#: warm start that is already optimal stops at once); 1e-3 tolerances; the iteration cap of 100 is
#: the deterministic time budget (the embedded code has no clock) and anything that hits it falls
#: back to LQR.  time_limit = 1e10 s is OSQP's "none": a wall-clock limit would make simulations
#: depend on the machine's load (and OSQP counts the setup time into the first solve's limit).
#: The sparse QP is scaled differently: there rho = 0.1 hit the cap on every step and rho = 10
#: converged best (median 15 iterations), so its default rho is 10 (``default_osqp_settings``).
#: The pre-stabilised QP (the default formulation), same 5,000 states: a median of 1 iteration for
#: every rho in 0.1-1; rho trades the post-push tail against the cold start (rho 0.3: tail max 68,
#: cold start from 40° 203 iterations; 0.4: 84 and 150; 0.5: 103 and 118), so rho = 0.4 with
#: max_iter = 200 (an iteration costs ~4 µs here against ~25 µs in the condensed QP, so 200 is less
#: time than the condensed 100); check_dualgap off (with it on the tail needed ~15 % more iterations).
DEFAULT_OSQP_SETTINGS: dict = {
    "rho": 0.1, "sigma": 1e-6, "alpha": 1.6, "eps_abs": 1e-3, "eps_rel": 1e-3,
    "max_iter": 100, "check_termination": 1, "adaptive_rho": 0, "polishing": False,
    "warm_starting": True, "scaling": 10, "time_limit": 1e10,
}
_FORMULATION_OSQP = {"condensed": {}, "sparse": {"rho": 10.0},
                     "prestabilised": {"rho": 0.4, "check_dualgap": False, "max_iter": 200}}


def default_warm_start(formulation: "Formulation") -> "WarmStart":
    """SHIFTED for the sparse and condensed QPs; PREVIOUS for the pre-stabilised one, whose
    blocked c does not shift by a stage (measured: the same iteration counts as SHIFTED, and no
    per-step shift and warm-start call)."""
    return WarmStart.PREVIOUS if formulation is Formulation.PRESTABILISED else WarmStart.SHIFTED


def default_osqp_settings(formulation: "Formulation") -> dict:
    """DEFAULT_OSQP_SETTINGS with the per-formulation changes (measured; see above)."""
    return {**DEFAULT_OSQP_SETTINGS, **_FORMULATION_OSQP[formulation.value]}


# --------------------------------------------------------------------------------------------
# Model, constraints
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class DiscreteLinearModel:
    """x̃_{k+1} = A x̃_k + B ũ_k about the equilibrium (x_eq, u_eq), sampled every ``dt``."""
    A: np.ndarray                     #: (nx, nx), dimensionless per step
    B: np.ndarray                     #: (nx, nu), state units per input unit per step
    dt: float                         #: s, sample period
    x_eq: np.ndarray                  #: (nx,), state units (SI)
    u_eq: np.ndarray                  #: (nu,), input units (SI, N m for torques)
    state_names: tuple[str, ...] = ()  #: optional, length nx
    input_names: tuple[str, ...] = ()  #: optional, length nu

    def __post_init__(self):
        A = as_array(self.A, "A", (None, None))
        nx = A.shape[0]
        if A.shape != (nx, nx):
            raise MpcError(f"A: expected a square matrix, got {A.shape}")
        B = as_array(self.B, "B", (nx, None))
        nu = B.shape[1]
        if nu < 1:
            raise MpcError("B: needs at least one input column")
        if not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise MpcError(f"dt = {self.dt!r}: must be a finite number > 0 (s)")
        x_eq = as_array(self.x_eq, "x_eq", (nx,))
        u_eq = as_array(self.u_eq, "u_eq", (nu,))
        for name, names, n in (("state_names", self.state_names, nx), ("input_names", self.input_names, nu)):
            if names and len(names) != n:
                raise MpcError(f"{name}: expected {n} names, got {len(names)}")
        for name, v in (("A", A), ("B", B), ("x_eq", x_eq), ("u_eq", u_eq)):
            v = v.copy()
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "input_names", tuple(self.input_names))

    @property
    def nx(self) -> int:
        return self.A.shape[0]

    @property
    def nu(self) -> int:
        return self.B.shape[1]

    @classmethod
    def from_linearisation(cls, lin) -> "DiscreteLinearModel":
        """From a :class:`plants.linearise.LinearModel` (its ZOH ``discrete`` system).

        The discrete system acts on deviations; with an input delay of d samples its state is
        z = [x_bal, u_{k−1}, …, u_{k−d}], so the absolute equilibrium is z_eq = [x_eq, u_eq, …, u_eq].
        """
        sysd = getattr(lin, "discrete", None)
        if sysd is None:
            raise MpcError("lin: needs a discrete model (plants.linearise.linearise(..., discrete=True))")
        d = int(lin.delay_samples)
        x_eq = np.concatenate([np.asarray(lin.x_eq, float)] + [np.asarray(lin.u_eq, float)] * d)
        return cls.from_statespace(sysd, x_eq, lin.u_eq, state_names=tuple(lin.state_names),
                                   input_names=tuple(sysd.input_labels))

    @classmethod
    def from_statespace(cls, sys, x_eq=None, u_eq=None, *, state_names=None, input_names=None):
        """From a discrete python-control ``StateSpace`` (``sys.dt`` > 0); names default to the system's."""
        dt = getattr(sys, "dt", None)
        if dt is None or dt is True or not dt:
            raise MpcError(f"sys.dt = {dt!r}: need a discrete-time system with a numeric sample period")
        nx, nu = sys.A.shape[0], sys.B.shape[1]
        if state_names is None:
            state_names = tuple(getattr(sys, "state_labels", ()) or ())
        if input_names is None:
            input_names = tuple(getattr(sys, "input_labels", ()) or ())
        return cls(A=np.asarray(sys.A), B=np.asarray(sys.B), dt=float(dt),
                   x_eq=np.zeros(nx) if x_eq is None else x_eq, u_eq=np.zeros(nu) if u_eq is None else u_eq,
                   state_names=state_names, input_names=input_names)

    def state_index(self, key) -> int:
        """Index of a state given by index or by name."""
        if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
            if not 0 <= key < self.nx:
                raise MpcError(f"state index {key}: out of range 0..{self.nx - 1}")
            return int(key)
        if key in self.state_names:
            return self.state_names.index(key)
        raise MpcError(f"state {key!r}: not one of {self.state_names or tuple(range(self.nx))}")


def _bounds(lo, hi, n, name):
    lo = np.full(n, -np.inf) if lo is None else np.broadcast_to(np.asarray(lo, float), (n,)).copy()
    hi = np.full(n, np.inf) if hi is None else np.broadcast_to(np.asarray(hi, float), (n,)).copy()
    if np.any(np.isnan(lo)) or np.any(np.isnan(hi)):
        raise MpcError(f"{name}: bounds contain NaN")
    if np.any(lo > hi):
        i = int(np.argmax(lo > hi))
        raise MpcError(f"{name}[{i}]: lower bound {lo[i]} exceeds upper bound {hi[i]}")
    return lo, hi


@dataclass(frozen=True)
class MpcConstraints:
    """Bounds in absolute (not deviation) units.  Rows with both bounds infinite are dropped.

    ``C_bound`` maps the state to quantities with hard bounds w = C_bound x (e.g. the two
    wheel speeds relative to the chassis, rad/s); ``C_soft`` to quantities with soft
    bounds (e.g. the tilt, rad), whose violation costs ``soft_penalty`` ε² in the MPC.
    """
    u_min: np.ndarray                          #: (nu,), input units (N m)
    u_max: np.ndarray                          #: (nu,), input units (N m)
    C_bound: np.ndarray | None = None          #: (nb, nx)
    w_min: np.ndarray | None = None            #: (nb,), units of C_bound x
    w_max: np.ndarray | None = None            #: (nb,)
    C_soft: np.ndarray | None = None           #: (ns, nx)
    soft_min: np.ndarray | None = None         #: (ns,), units of C_soft x
    soft_max: np.ndarray | None = None         #: (ns,)
    soft_weight: np.ndarray | None = None      #: (ns,) > 0, multiplies soft_penalty per soft row (default 1)

    def __post_init__(self):
        u_min = as_array(self.u_min, "u_min", (None,), finite=False)
        u_max = as_array(self.u_max, "u_max", (u_min.shape[0],), finite=False)
        u_min, u_max = _bounds(u_min, u_max, u_min.shape[0], "u_min/u_max")
        object.__setattr__(self, "u_min", u_min)
        object.__setattr__(self, "u_max", u_max)
        for C, lo, hi, what in (("C_bound", "w_min", "w_max", "hard bound"), ("C_soft", "soft_min", "soft_max", "soft bound")):
            Cv = getattr(self, C)
            if Cv is None:
                if getattr(self, lo) is not None or getattr(self, hi) is not None:
                    raise MpcError(f"{lo}/{hi}: given without {C}")
                object.__setattr__(self, C, None)
                continue
            Cv = as_array(Cv, C, (None, None))
            lov, hiv = _bounds(getattr(self, lo), getattr(self, hi), Cv.shape[0], f"{lo}/{hi}")
            keep = np.isfinite(lov) | np.isfinite(hiv)
            object.__setattr__(self, C, Cv[keep])
            object.__setattr__(self, lo, lov[keep])
            object.__setattr__(self, hi, hiv[keep])
            if C == "C_soft":
                w = np.ones(Cv.shape[0]) if self.soft_weight is None else as_array(self.soft_weight, "soft_weight", (Cv.shape[0],))
                if not np.all(w > 0):
                    raise MpcError(f"soft_weight = {w.tolist()}: must be > 0")
                object.__setattr__(self, "soft_weight", w[keep])
        if self.C_soft is None and self.soft_weight is not None:
            raise MpcError("soft_weight: given without C_soft")

    def check_model(self, model: DiscreteLinearModel) -> None:
        if self.u_min.shape[0] != model.nu:
            raise MpcError(f"u_min: expected shape ({model.nu},), got {self.u_min.shape}")
        for C in ("C_bound", "C_soft"):
            Cv = getattr(self, C)
            if Cv is not None and Cv.shape[1] != model.nx:
                raise MpcError(f"{C}: expected {model.nx} columns (one per state), got {Cv.shape[1]}")
        if np.any(model.u_eq < self.u_min) or np.any(model.u_eq > self.u_max):
            raise MpcError(f"u_eq = {model.u_eq.tolist()}: outside the input bounds [{self.u_min.tolist()}, {self.u_max.tolist()}]")

    @property
    def n_bound(self) -> int:
        return 0 if self.C_bound is None else self.C_bound.shape[0]

    @property
    def n_soft(self) -> int:
        return 0 if self.C_soft is None else self.C_soft.shape[0]


def balance_constraints(vehicle, model: DiscreteLinearModel, *, soft_tilt_deg: float = 10.0,
                        wheel_speed_fraction: float = 0.95,
                        flywheel_speed_fraction: float | None = None, soft_wheel_speed: bool = True) -> MpcConstraints:
    """The balance MPC's constraints from a vehicle's limits, for the state layout of
    :mod:`plants.linearise` (states found by name: ``theta``, ``v``, ``theta_dot``, ``yaw_rate``,
    ``flywheel_speed``; the inputs are the two wheel torques and the flywheel torque).

    * torques: |τ_L|, |τ_R| ≤ motors.wheel.torque_limit, |τ_f| ≤ motors.flywheel.torque_limit (N m);
    * wheel speeds relative to the chassis, hard (rolling, plants/state.py):
      ω_L = (v − dΩ)/r − θ̇,  ω_R = (v + dΩ)/r − θ̇,  |ω_{L,R}| ≤ ``wheel_speed_fraction`` × speed_limit —
      below 1 because the plant's motors lose driving torque over the last 5 % of their speed range;
    * flywheel speed, hard, only if ``flywheel_speed_fraction`` is given:
      |ω_f| ≤ ``flywheel_speed_fraction`` × motors.flywheel.speed_limit (rad/s).  Off by default:
      over a horizon of N T the flywheel speed moves at most N T τ_f,max / I'_1 (8 rad/s for the
      reference vehicle at N = 30, T = 2 ms, against a 209 rad/s margin at the nominal speed), so
      the rows would never bind while costing N dense rows in the condensed QP;
    * tilt, soft: |θ| ≤ ``soft_tilt_deg`` (deg).
    """
    from plants.vehicle import load_vehicle
    v = load_vehicle(vehicle)
    fracs = (("soft_tilt_deg", soft_tilt_deg, 90.0), ("wheel_speed_fraction", wheel_speed_fraction, 1.0))
    if flywheel_speed_fraction is not None:
        fracs += (("flywheel_speed_fraction", flywheel_speed_fraction, 1.0),)
    for name, val, hi in fracs:
        if isinstance(val, bool) or not isinstance(val, (int, float)) or not 0 < val <= hi or (hi == 90.0 and val == hi):
            raise MpcError(f"{name} = {val!r}: must be in (0, {hi:g}{')' if hi == 90.0 else ']'}")
    if model.nu != 3:
        raise MpcError(f"model: expected the 3 balance inputs (tau_wheel_left, tau_wheel_right, tau_flywheel), got {model.nu}")
    i = {n: model.state_index(n) for n in ("theta", "v", "theta_dot", "yaw_rate", "flywheel_speed")}
    r, d = v.wheels.radius, v.wheels.half_track
    Cb = np.zeros((3, model.nx))
    # ω_L = (v − dΩ)/r − θ̇
    Cb[0, i["v"]], Cb[0, i["yaw_rate"]], Cb[0, i["theta_dot"]] = 1.0 / r, -d / r, -1.0
    # ω_R = (v + dΩ)/r − θ̇
    Cb[1, i["v"]], Cb[1, i["yaw_rate"]], Cb[1, i["theta_dot"]] = 1.0 / r, d / r, -1.0
    Cb[2, i["flywheel_speed"]] = 1.0
    wmax = np.array([wheel_speed_fraction * v.motors.wheel.speed_limit] * 2
                    + [math.inf if flywheel_speed_fraction is None
                       else flywheel_speed_fraction * v.motors.flywheel.speed_limit])
    tmax = np.array([v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit])
    Cs = np.zeros((1, model.nx))
    Cs[0, i["theta"]] = 1.0
    b = math.radians(soft_tilt_deg)
    if not soft_wheel_speed:
        return MpcConstraints(u_min=-tmax, u_max=tmax, C_bound=Cb, w_min=-wmax, w_max=wmax,
                              C_soft=Cs, soft_min=[-b], soft_max=[b])
    # Soft wheel speeds: a state that is already past the bound (a push, a slip) keeps the QP
    # feasible instead of handing the step to LQR; each row's penalty is scaled by (b / w_max)²
    # so that a violation by the same fraction of its bound costs the same as the tilt's.
    keep = np.isfinite(wmax)
    Cs = np.vstack([Cs, Cb[keep]])
    lo = np.concatenate([[-b], -wmax[keep]])
    hi = np.concatenate([[b], wmax[keep]])
    return MpcConstraints(u_min=-tmax, u_max=tmax, C_soft=Cs, soft_min=lo, soft_max=hi,
                          soft_weight=np.square(b / hi))


# --------------------------------------------------------------------------------------------
# LQR: terminal cost and fallback
# --------------------------------------------------------------------------------------------

class LqrTerminal(NamedTuple):
    K: np.ndarray   #: (nu, nx), u = u_eq − K (x − x_eq)
    P: np.ndarray   #: (nx, nx), DARE solution, the terminal cost weight


def dlqr_terminal(A, B, Q, R) -> LqrTerminal:
    """Discrete LQR gain and DARE solution: P = AᵀPA − AᵀPB (R + BᵀPB)⁻¹ BᵀPA + Q."""
    try:
        P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise MpcError(f"DARE has no stabilising solution for this (A, B, Q, R): {exc}") from None
    # K = (R + BᵀPB)⁻¹ BᵀPA
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    P = 0.5 * (P + P.T)
    return LqrTerminal(K=K, P=P)


def saturated_lqr(x, K, x_eq, u_eq, u_min, u_max) -> np.ndarray:
    """u = clip(u_eq − K (x − x_eq), u_min, u_max); x may carry leading (trial) axes."""
    x = np.asarray(x, float)
    # u = u_eq − K (x − x_eq)
    u = u_eq - (x - x_eq) @ K.T
    return np.clip(u, u_min, u_max)


# --------------------------------------------------------------------------------------------
# Fixed-pattern sparse assembly (so an operating-point update keeps OSQP's sparsity pattern)
# --------------------------------------------------------------------------------------------

class _Triplets:
    """Collects (row, col, value) blocks in a fixed order; zeros are kept when asked."""

    def __init__(self):
        self.r, self.c, self.v = [], [], []

    def block(self, r0, c0, M, *, keep_zeros=True, upper=False, pattern=None):
        """``pattern``: a boolean array of M's shape, the structural non-zeros (kept whatever their value)."""
        M = np.atleast_2d(np.asarray(M, float))
        ii, jj = np.indices(M.shape)
        if pattern is not None:
            mask = np.asarray(pattern, bool).copy()
        else:
            mask = np.ones(M.shape, bool) if keep_zeros else (M != 0)
        if upper:
            mask &= (ii + r0) <= (jj + c0)
        self.r.append((ii[mask] + r0).ravel())
        self.c.append((jj[mask] + c0).ravel())
        self.v.append(M[mask].ravel())

    def csc(self, shape) -> sp.csc_matrix:
        r = np.concatenate(self.r) if self.r else np.zeros(0, int)
        c = np.concatenate(self.c) if self.c else np.zeros(0, int)
        v = np.concatenate(self.v) if self.v else np.zeros(0)
        order = np.lexsort((r, c))
        r, c, v = r[order], c[order], v[order]
        if r.size and np.any((np.diff(c) == 0) & (np.diff(r) == 0)):
            raise RuntimeError("duplicate entry in QP assembly")  # a bug in this module, not bad input
        indptr = np.concatenate(([0], np.cumsum(np.bincount(c, minlength=shape[1]))))
        return sp.csc_matrix((v, r.astype(np.int64), indptr.astype(np.int64)), shape=shape)


# --------------------------------------------------------------------------------------------
# The QP
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class MpcQp:
    """The MPC's QP and the affine map from measurement to its vectors.

    q = q0 + Gq x̃_0 + Hq r̄,  l = l0 + Gl x̃_0,  u = u0 + Gu x̃_0, with r̄ = [r_1..r_N] stacked
    (deviations).  Gq, Gl, Gu act only on the rows listed in q_rows / b_rows (the rest are
    constant).  The first move is ũ_0 = z[u0_index : u0_index + nu].
    """
    model: DiscreteLinearModel
    constraints: MpcConstraints
    Q: np.ndarray                 #: (nx, nx) stage state weight
    R: np.ndarray                 #: (nu, nu) stage input weight
    horizon: int                  #: N, steps
    soft_penalty: float           #: ρ, cost per (unit of C_soft x)² of violation
    formulation: Formulation
    K: np.ndarray                 #: (nu, nx) LQR gain (fallback, and the unconstrained first move)
    P_terminal: np.ndarray        #: (nx, nx) DARE solution
    P: sp.csc_matrix              #: (n, n) upper triangle
    A: sp.csc_matrix              #: (m, n)
    q0: np.ndarray
    l0: np.ndarray
    u0: np.ndarray
    q_rows: np.ndarray            #: rows of q that depend on x̃_0
    Gq: np.ndarray                #: (len(q_rows), nx)
    Hq: sp.csr_matrix             #: (n, N nx) reference map
    b_rows: np.ndarray            #: rows of l/u that depend on x̃_0
    Gl: np.ndarray                #: (len(b_rows), nx)
    Gu: np.ndarray                #: (len(b_rows), nx)
    u0_index: int
    eq_rows: np.ndarray           #: rows with l = u (dynamics), for information
    constraint_stride: int = 1    #: the state constraints are at ``stages`` only
    stages: np.ndarray | None = None  #: predicted steps k (1..N) with state constraints
    #: (nu, nx) or None: the first move is ũ_0 = z[u0_index : u0_index + nu] − u0_feedback x̃_0
    #: (PRESTABILISED: ũ_0 = −K x̃_0 + c_0); None for the other formulations (ũ_0 is a variable)
    u0_feedback: np.ndarray | None = None
    move_blocks: tuple = ()       #: PRESTABILISED: lengths (steps) of the blocks of c, summing to N

    def first_move(self, z, dx) -> np.ndarray:
        """ũ_0 from the QP solution z and the measured deviation x̃_0."""
        u = z[self.u0_index:self.u0_index + self.model.nu]
        return u if self.u0_feedback is None else u - self.u0_feedback @ dx

    @property
    def n(self) -> int:
        return self.P.shape[0]

    @property
    def m(self) -> int:
        return self.A.shape[0]


def _stage_weights(model, Q, R):
    Q = as_array(Q, "Q")
    R = as_array(R, "R")
    if Q.ndim == 1:
        Q = np.diag(Q)
    if R.ndim == 1:
        R = np.diag(R)
    if Q.shape != (model.nx, model.nx):
        raise MpcError(f"Q: expected shape ({model.nx}, {model.nx}) or ({model.nx},), got {Q.shape}")
    if R.shape != (model.nu, model.nu):
        raise MpcError(f"R: expected shape ({model.nu}, {model.nu}) or ({model.nu},), got {R.shape}")
    if not np.allclose(Q, Q.T) or np.min(np.linalg.eigvalsh(0.5 * (Q + Q.T))) < -1e-12 * max(1.0, np.abs(Q).max()):
        raise MpcError("Q: must be symmetric positive semidefinite")
    if not np.allclose(R, R.T) or np.min(np.linalg.eigvalsh(0.5 * (R + R.T))) <= 0:
        raise MpcError("R: must be symmetric positive definite")
    return 0.5 * (Q + Q.T), 0.5 * (R + R.T)


def constrained_stages(horizon: int, stride: int) -> np.ndarray:
    """Predicted steps k (1..N) that carry the state constraints: k = 1, then every ``stride``-th
    step and the last, k ∈ {1} ∪ {stride, 2 stride, …} ∪ {N}; all of them for stride = 1."""
    k = np.arange(1, horizon + 1)
    return k[(k == 1) | (k % stride == 0) | (k == horizon)]


def default_move_blocks(horizon: int) -> tuple[int, ...]:
    """Block lengths 1, 2, 4, 8, … (steps), the last one taking what is left of the horizon:
    (1, 2, 4, 8, 15) for N = 30.  Fine where the first moves matter, coarse at the end."""
    blocks, k, n = [], 1, int(horizon)
    while n > 0:
        b = k if n - k >= k else n
        blocks.append(b)
        n -= b
        k *= 2
    return tuple(blocks)


def _check_blocks(blocks, horizon: int) -> tuple[int, ...]:
    if blocks is None:
        return default_move_blocks(horizon)
    if (not isinstance(blocks, (tuple, list)) or not blocks
            or any(isinstance(b, bool) or not isinstance(b, (int, np.integer)) or b < 1 for b in blocks)):
        raise MpcError(f"move_blocks = {blocks!r}: must be a non-empty list of integers >= 1 (steps)")
    if sum(blocks) != horizon:
        raise MpcError(f"move_blocks = {list(blocks)!r}: must sum to the horizon {horizon} (steps), got {sum(blocks)}")
    return tuple(int(b) for b in blocks)


def design_mpc(model: DiscreteLinearModel, constraints: MpcConstraints, *, Q, R, horizon: int,
               soft_penalty: float = 1e4, formulation: Formulation = Formulation.SPARSE,
               constraint_stride: int = 1, move_blocks=None) -> MpcQp:
    """Build the MPC's QP (see the module docstring); terminal cost from the DARE.

    ``constraint_stride``: the state constraints (hard wheel speeds, soft tilt) are imposed at the
    predicted steps :func:`constrained_stages` only (the torque limits at every step).  A stride
    s > 1 removes rows — in the condensed QP those rows are dense, so this is what sets the cost of
    an iteration — at the price of checking the smooth predicted speeds every s T instead of every T.

    ``move_blocks`` (PRESTABILISED only; default :func:`default_move_blocks`): lengths of the blocks
    over which the perturbation c_k is held constant.
    """
    if not isinstance(model, DiscreteLinearModel):
        raise MpcError(f"model: expected a DiscreteLinearModel, got {type(model).__name__}")
    if not isinstance(constraints, MpcConstraints):
        raise MpcError(f"constraints: expected MpcConstraints, got {type(constraints).__name__}")
    constraints.check_model(model)
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 1:
        raise MpcError(f"horizon = {horizon!r}: must be an integer >= 1 (steps)")
    if not (isinstance(soft_penalty, (int, float)) and math.isfinite(soft_penalty) and soft_penalty > 0):
        raise MpcError(f"soft_penalty = {soft_penalty!r}: must be a finite number > 0")
    if not isinstance(formulation, Formulation):
        raise MpcError(f"formulation = {formulation!r}: expected a Formulation")
    if isinstance(constraint_stride, bool) or not isinstance(constraint_stride, (int, np.integer)) or constraint_stride < 1:
        raise MpcError(f"constraint_stride = {constraint_stride!r}: must be an integer >= 1 (steps)")
    Qs, Rs = _stage_weights(model, Q, R)
    term = dlqr_terminal(model.A, model.B, Qs, Rs)
    stages = constrained_stages(int(horizon), int(constraint_stride))
    args = (model, constraints, Qs, Rs, term.P, int(horizon), float(soft_penalty), stages)
    blocks = ()
    if formulation is Formulation.SPARSE:
        parts = _build_sparse(*args)
    elif formulation is Formulation.CONDENSED:
        parts = _build_condensed(*args)
    else:
        blocks = _check_blocks(move_blocks, int(horizon))
        parts = _build_prestabilised(*args, K=term.K, blocks=blocks)
    return MpcQp(model=model, constraints=constraints, Q=Qs, R=Rs, horizon=int(horizon),
                 soft_penalty=float(soft_penalty), formulation=formulation, K=term.K, P_terminal=term.P,
                 constraint_stride=int(constraint_stride), stages=stages, move_blocks=blocks, **parts)


def _common_rows(cons, model, N):
    """Absolute-to-deviation bounds for the per-step rows."""
    du_lo, du_hi = cons.u_min - model.u_eq, cons.u_max - model.u_eq
    if cons.n_bound:
        dw_lo, dw_hi = cons.w_min - cons.C_bound @ model.x_eq, cons.w_max - cons.C_bound @ model.x_eq
    else:
        dw_lo = dw_hi = np.zeros(0)
    if cons.n_soft:
        ds_lo, ds_hi = cons.soft_min - cons.C_soft @ model.x_eq, cons.soft_max - cons.C_soft @ model.x_eq
    else:
        ds_lo = ds_hi = np.zeros(0)
    return du_lo, du_hi, dw_lo, dw_hi, ds_lo, ds_hi


def _build_sparse(model, cons, Q, R, PN, N, rho, stages):
    nx, nu, nb, ns = model.nx, model.nu, cons.n_bound, cons.n_soft
    A, B = model.A, model.B
    ix = lambda k: (k - 1) * nx                  # column of x̃_k, k = 1..N
    iu = lambda k: N * nx + k * nu               # column of ũ_k, k = 0..N−1
    ie = N * nx + N * nu                         # column of ε (one slack per soft quantity, all stages)
    n = N * (nx + nu) + ns

    # Cost ½ zᵀ P z: Q on x̃_1..x̃_{N−1}, P_N on x̃_N, R on ũ, ρ on ε (cost J/2, so weights as given).
    Pt = _Triplets()
    for k in range(1, N):
        Pt.block(ix(k), ix(k), Q, keep_zeros=False, upper=True)
    Pt.block(ix(N), ix(N), PN, upper=True)
    for k in range(N):
        Pt.block(iu(k), iu(k), R, keep_zeros=False, upper=True)
    if ns:
        Pt.block(ie, ie, rho * np.diag(cons.soft_weight), keep_zeros=False, upper=True)
    P = Pt.csc((n, n))

    At = _Triplets()
    lo, hi = [], []
    row = 0
    # Dynamics: B ũ_0 − x̃_1 = −A x̃_0;  A x̃_k + B ũ_k − x̃_{k+1} = 0.
    for k in range(N):
        if k > 0:
            At.block(row, ix(k), A)
        At.block(row, iu(k), B)
        At.block(row, ix(k + 1), -np.eye(nx), keep_zeros=False)
        lo.append(np.zeros(nx)); hi.append(np.zeros(nx))
        row += nx
    eq_rows = np.arange(row)
    du_lo, du_hi, dw_lo, dw_hi, ds_lo, ds_hi = _common_rows(cons, model, N)
    for k in range(N):
        At.block(row, iu(k), np.eye(nu), keep_zeros=False)
        lo.append(du_lo); hi.append(du_hi)
        row += nu
    for k in stages:
        if nb:
            At.block(row, ix(k), cons.C_bound)
            lo.append(dw_lo); hi.append(dw_hi)
            row += nb
    for k in stages:
        if ns:
            # s_lo ≤ C_s x̃_k − ε ≤ s_hi, ε free (see the module docstring)
            At.block(row, ix(k), cons.C_soft)
            At.block(row, ie, -np.eye(ns), keep_zeros=False)
            lo.append(ds_lo); hi.append(ds_hi)
            row += ns
    Aqp = At.csc((row, n))

    # References: −Q̄ r̄ on the x̃ columns (r̄ = [r_1..r_N]).
    Qbar = sp.block_diag([Q] * (N - 1) + [PN], format="csr")
    Hq = sp.vstack([-Qbar, sp.csr_matrix((n - N * nx, N * nx))], format="csr")
    return dict(P=P, A=Aqp, q0=np.zeros(n), l0=np.concatenate(lo), u0=np.concatenate(hi),
                q_rows=np.zeros(0, int), Gq=np.zeros((0, nx)), Hq=Hq,
                b_rows=np.arange(nx), Gl=-A.copy(), Gu=-A.copy(), u0_index=iu(0), eq_rows=eq_rows)


def prediction_matrices(A, B, N):
    """Φ = [A; A²; …; A^N] and Γ with block (i, j) = A^{i−j} B for j ≤ i (X̃ = Φ x̃_0 + Γ Ũ)."""
    nx, nu = B.shape
    Phi = np.zeros((N * nx, nx))
    Gam = np.zeros((N * nx, N * nu))
    Ak = np.eye(nx)
    powers = []  # A^k B
    for k in range(N):
        powers.append(Ak @ B)
        Ak = A @ Ak
        Phi[k * nx:(k + 1) * nx] = Ak
    for i in range(N):
        for j in range(i + 1):
            Gam[i * nx:(i + 1) * nx, j * nu:(j + 1) * nu] = powers[i - j]
    return Phi, Gam


def _dense_hessian(H, cons, rho, n) -> sp.csc_matrix:
    """P (upper triangle, CSC) of a QP whose first variables have the dense Hessian ``H`` (symmetrised
    here) and whose last ``cons.n_soft`` are the slacks, with the diagonal soft penalty ρ·w."""
    H = 0.5 * (H + H.T)
    Pt = _Triplets()
    Pt.block(0, 0, H, upper=True)
    ns = cons.n_soft
    if ns:
        Pt.block(n - ns, n - ns, rho * np.diag(cons.soft_weight), keep_zeros=False, upper=True)
    return Pt.csc((n, n))


def _build_condensed(model, cons, Q, R, PN, N, rho, stages):
    nx, nu, nb, ns = model.nx, model.nu, cons.n_bound, cons.n_soft
    Phi, Gam = prediction_matrices(model.A, model.B, N)
    Qbar = scipy.linalg.block_diag(*([Q] * (N - 1) + [PN]))
    Rbar = scipy.linalg.block_diag(*([R] * N))
    nU, nE = N * nu, ns
    n = nU + nE
    # H = ΓᵀQ̄Γ + R̄ ;  q_U = ΓᵀQ̄(Φ x̃_0 − r̄)
    H = Gam.T @ Qbar @ Gam + Rbar
    P = _dense_hessian(H, cons, rho, n)
    Gq = Gam.T @ Qbar @ Phi
    Hq = sp.vstack([sp.csr_matrix(-Gam.T @ Qbar), sp.csr_matrix((nE, N * nx))], format="csr")

    du_lo, du_hi, dw_lo, dw_hi, ds_lo, ds_hi = _common_rows(cons, model, N)
    At = _Triplets()
    lo, hi, Gl = [], [], []
    row = 0
    At.block(0, 0, np.eye(nU), keep_zeros=False)
    lo.append(np.tile(du_lo, N)); hi.append(np.tile(du_hi, N)); Gl.append(np.zeros((nU, nx)))
    row += nU
    S = len(stages)
    sel = (stages - 1)[:, None] * nx + np.arange(nx)[None, :]       # rows of x̃_k in Φ, Γ
    if nb:
        Cb = scipy.linalg.block_diag(*([cons.C_bound] * S))
        # w_lo − C̄ Φ x̃_0 ≤ C̄ Γ Ũ ≤ w_hi − C̄ Φ x̃_0   (at the constrained steps)
        At.block(row, 0, Cb @ Gam[sel.ravel()])
        lo.append(np.tile(dw_lo, S)); hi.append(np.tile(dw_hi, S)); Gl.append(-Cb @ Phi[sel.ravel()])
        row += S * nb
    if ns:
        Cs = scipy.linalg.block_diag(*([cons.C_soft] * S))
        # s_lo − C̄_s Φ x̃_0 ≤ C̄_s Γ Ũ − E ≤ s_hi − C̄_s Φ x̃_0
        At.block(row, 0, Cs @ Gam[sel.ravel()])
        At.block(row, nU, -np.tile(np.eye(ns), (S, 1)), keep_zeros=False)
        lo.append(np.tile(ds_lo, S)); hi.append(np.tile(ds_hi, S)); Gl.append(-Cs @ Phi[sel.ravel()])
        row += S * ns
    Aqp = At.csc((row, n))
    Gl = np.vstack(Gl)
    # Rows that move with x̃_0, by structure (not by value, so a new operating point keeps them).
    rows = np.arange(nU, nU + S * nb + S * ns)
    return dict(P=P, A=Aqp, q0=np.zeros(n), l0=np.concatenate(lo), u0=np.concatenate(hi),
                q_rows=np.arange(nU), Gq=Gq, Hq=Hq, b_rows=rows, Gl=Gl[rows], Gu=Gl[rows].copy(),
                u0_index=0, eq_rows=np.zeros(0, int))


def prestabilised_input_steps(horizon: int, stages: np.ndarray) -> np.ndarray:
    """Steps k (0..N−1) whose input limits are rows of the PRESTABILISED QP: k = 0 (the move that
    is applied) and the constrained steps 𝒦 below N.  There ũ_k = −K x̃_k + c_k is a general
    (dense) row, so, like the state rows, it is sampled at the constraint stride (measured: an
    iteration costs about half as much as with all N steps, README "MPC")."""
    stages = np.asarray(stages, int)
    return np.unique(np.concatenate([[0], stages[stages < horizon]]))


def _build_prestabilised(model, cons, Q, R, PN, N, rho, stages, *, K, blocks):
    """The closed-loop ("pre-stabilised") paradigm with move blocking (module docstring).

    ũ_k = −K x̃_k + c_k, so x̃_{k+1} = A_K x̃_k + B c_k with A_K = A − B K, and
    X̃ = Φ_K x̃_0 + Γ_K C,  Ũ = Ψ x̃_0 + Λ C,  C = T c̄ (T: the blocking, c_k = c̄_{b(k)}),
    with Ψ's block k = −K A_K^k and Λ's block (k, j) = I (j = k), −K A_K^{k−1−j} B (j < k), 0 (j > k).
    """
    nx, nu, nb, ns = model.nx, model.nu, cons.n_bound, cons.n_soft
    AK = model.A - model.B @ K
    PhiK, GamK = prediction_matrices(AK, model.B, N)
    # Ψ: ũ_k's response to x̃_0;  Λ: to C
    X0 = np.vstack([np.eye(nx), PhiK[:(N - 1) * nx]])                     # x̃_0..x̃_{N−1} from x̃_0
    Psi = -np.kron(np.eye(N), K) @ X0
    G0 = np.vstack([np.zeros((nx, N * nu)), GamK[:(N - 1) * nx]])          # x̃_0..x̃_{N−1} from C
    Lam = np.eye(N * nu) - np.kron(np.eye(N), K) @ G0
    nc = len(blocks)
    start = np.concatenate(([0], np.cumsum(blocks)[:-1]))                  # first step of every block
    T0 = np.zeros((N, nc))
    for j, (a, b) in enumerate(zip(start, blocks)):
        T0[a:a + b, j] = 1.0
    T = np.kron(T0, np.eye(nu))
    Qbar = scipy.linalg.block_diag(*([Q] * (N - 1) + [PN]))
    Rbar = scipy.linalg.block_diag(*([R] * N))
    nC, nE = nc * nu, ns
    n = nC + nE
    GT, LT = GamK @ T, Lam @ T
    # H = Tᵀ(Γ_KᵀQ̄Γ_K + ΛᵀR̄Λ)T ;  q_c = Tᵀ(Γ_KᵀQ̄Φ_K + ΛᵀR̄Ψ) x̃_0 − TᵀΓ_KᵀQ̄ r̄
    # (with the DARE's P_N and K, Γ_KᵀQ̄Φ_K + ΛᵀR̄Ψ = 0: the unconstrained optimum is c = 0, ũ = −K x̃)
    H = GT.T @ Qbar @ GT + LT.T @ Rbar @ LT
    P = _dense_hessian(H, cons, rho, n)
    Gq = GT.T @ Qbar @ PhiK + LT.T @ Rbar @ Psi
    Hq = sp.vstack([sp.csr_matrix(-GT.T @ Qbar), sp.csr_matrix((nE, N * nx))], format="csr")

    # Structural pattern (by stage and block, not by value, so a new operating point keeps it):
    # ũ_k depends on the blocks that start at or before k, x̃_k (k ≥ 1) on those that start before k.
    ku = prestabilised_input_steps(N, stages)
    u_pat = np.kron(start[None, :] <= np.arange(N)[:, None], np.ones((nu, nu), bool))
    du_lo, du_hi, dw_lo, dw_hi, ds_lo, ds_hi = _common_rows(cons, model, N)
    At = _Triplets()
    lo, hi, Gl = [], [], []
    # du_lo − Ψ x̃_0 ≤ Λ T c̄ ≤ du_hi − Ψ x̃_0   at the steps k ∈ ku
    ur = (ku[:, None] * nu + np.arange(nu)[None, :]).ravel()
    At.block(0, 0, LT[ur], pattern=u_pat[ur])
    lo.append(np.tile(du_lo, len(ku))); hi.append(np.tile(du_hi, len(ku))); Gl.append(-Psi[ur])
    row = len(ku) * nu
    S = len(stages)
    sel = (stages - 1)[:, None] * nx + np.arange(nx)[None, :]
    x_pat = start[None, :] < stages[:, None]                               # (S, nc)
    if nb:
        Cb = scipy.linalg.block_diag(*([cons.C_bound] * S))
        # w_lo − C̄ Φ_K x̃_0 ≤ C̄ Γ_K T c̄ ≤ w_hi − C̄ Φ_K x̃_0
        At.block(row, 0, Cb @ GT[sel.ravel()], pattern=np.kron(x_pat, np.ones((nb, nu), bool)))
        lo.append(np.tile(dw_lo, S)); hi.append(np.tile(dw_hi, S)); Gl.append(-Cb @ PhiK[sel.ravel()])
        row += S * nb
    if ns:
        Cs = scipy.linalg.block_diag(*([cons.C_soft] * S))
        # s_lo − C̄_s Φ_K x̃_0 ≤ C̄_s Γ_K T c̄ − E ≤ s_hi − C̄_s Φ_K x̃_0
        At.block(row, 0, Cs @ GT[sel.ravel()], pattern=np.kron(x_pat, np.ones((ns, nu), bool)))
        At.block(row, nC, -np.tile(np.eye(ns), (S, 1)), keep_zeros=False)
        lo.append(np.tile(ds_lo, S)); hi.append(np.tile(ds_hi, S)); Gl.append(-Cs @ PhiK[sel.ravel()])
        row += S * ns
    Aqp = At.csc((row, n))
    Gl = np.vstack(Gl)
    rows = np.arange(row)                                                  # every row moves with x̃_0
    return dict(P=P, A=Aqp, q0=np.zeros(n), l0=np.concatenate(lo), u0=np.concatenate(hi),
                q_rows=np.arange(nC), Gq=Gq, Hq=Hq, b_rows=rows, Gl=Gl, Gu=Gl.copy(),
                u0_index=0, eq_rows=np.zeros(0, int), u0_feedback=K.copy())


def _reference_stack(qp: MpcQp, x_ref) -> np.ndarray | None:
    """r̄ (N nx,) in deviations from an absolute reference of shape (nx,) or (N, nx); None → none."""
    if x_ref is None:
        return None
    nx, N = qp.model.nx, qp.horizon
    r = np.asarray(x_ref, float)
    if r.shape == (nx,):
        r = np.broadcast_to(r, (N, nx))
    elif r.shape != (N, nx):
        raise MpcError(f"x_ref: expected shape ({nx},) or ({N}, {nx}), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise MpcError("x_ref: contains NaN or inf")
    return (r - qp.model.x_eq).ravel()


def qp_vectors(qp: MpcQp, x, x_ref=None):
    """(q, l, u) of the QP for the measured state x (absolute) and an optional reference."""
    x = as_array(x, "x", (qp.model.nx,))
    dx = x - qp.model.x_eq
    q = qp.q0.copy()
    # q = q0 + Gq x̃_0 + Hq r̄
    if qp.q_rows.size:
        q[qp.q_rows] += qp.Gq @ dx
    r = _reference_stack(qp, x_ref)
    if r is not None:
        q += qp.Hq @ r
    l, u = qp.l0.copy(), qp.u0.copy()
    # l = l0 + Gl x̃_0,  u = u0 + Gu x̃_0
    l[qp.b_rows] += qp.Gl @ dx
    u[qp.b_rows] += qp.Gu @ dx
    return q, l, u


def lqr_warm_start(qp: MpcQp, x) -> np.ndarray:
    """The primal z of the unconstrained LQR rollout from x (a warm start that meets the dynamics)."""
    m = qp.model
    dx = np.asarray(x, float) - m.x_eq
    N, nx, nu, ns = qp.horizon, m.nx, m.nu, qp.constraints.n_soft
    X = np.zeros((N, nx))
    U = np.zeros((N, nu))
    for k in range(N):
        U[k] = -qp.K @ dx
        dx = m.A @ dx + m.B @ U[k]
        X[k] = dx
    E = np.zeros(ns)
    if qp.formulation is Formulation.SPARSE:
        return np.concatenate([X.ravel(), U.ravel(), E])
    if qp.formulation is Formulation.PRESTABILISED:
        return np.zeros(qp.n)            # c = 0 is the LQR rollout
    return np.concatenate([U.ravel(), E])


def _stage_blocks(qp: MpcQp):
    """(start, width) of every per-stage block of z and of the constraint rows (N stages each)."""
    m, c, N = qp.model, qp.constraints, qp.horizon
    nx, nu, nb, ns = m.nx, m.nu, c.n_bound, c.n_soft
    S = N if qp.stages is None else len(qp.stages)
    # the state-constraint rows shift by one stage only if every step carries them (stride 1);
    # otherwise their duals are kept as they are
    if qp.formulation is Formulation.SPARSE:
        zb = [(0, nx), (N * nx, nu)]
        yb = [(0, nx), (N * nx, nu)] + ([(N * (nx + nu), nb), (N * (nx + nu) + S * nb, ns)] if S == N else [])
    elif qp.formulation is Formulation.PRESTABILISED:
        # c̄ is kept as it is (a block holds c over several steps, so it does not shift by a stage);
        # the input rows shift by a stage when every step carries them (stride 1)
        zb = []
        n_in = qp.m - S * (nb + ns)                      # input rows (every step, or a subset)
        yb = ([(0, nu)] if n_in == N * nu else []) + ([(n_in, nb), (n_in + S * nb, ns)] if S == N else [])
    else:
        zb = [(0, nu)]
        yb = [(0, nu)] + ([(N * nu, nb), (N * nu + S * nb, ns)] if S == N else [])
    return [b for b in zb if b[1]], [b for b in yb if b[1]]


def shift_maps(qp: MpcQp):
    """Index maps for the shifted warm start: z_new = z_old[z_perm], y_new = y_old[y_perm].

    Stage k of the new plan starts from stage k + 1 of the old one (the receding horizon); the
    last stage repeats the old last stage (the caller overwrites it).  Returns
    (z_perm, y_perm, y_last) with y_last the rows of the last stage (their duals are zeroed).
    """
    N = qp.horizon
    zb, yb = _stage_blocks(qp)

    def perm(blocks, size):
        p = np.arange(size)
        last = []
        for start, w in blocks:
            for k in range(N - 1):
                p[start + k * w:start + (k + 1) * w] = np.arange(start + (k + 1) * w, start + (k + 2) * w)
            last.append(np.arange(start + (N - 1) * w, start + N * w))
        return p, np.concatenate(last) if last else np.zeros(0, int)

    z_perm, _ = perm(zb, qp.n)
    y_perm, y_last = perm(yb, qp.m)
    return z_perm, y_perm, y_last


# --------------------------------------------------------------------------------------------
# Settings (the design file's [mpc] table)
# --------------------------------------------------------------------------------------------

def _fail(src, fld, value, why):
    raise MpcError(f"{src}: {fld} = {value!r}: {why}")


def _num(src, fld, v, *, positive=False, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        _fail(src, fld, v, "must be a finite number")
    if positive and not v > 0:
        _fail(src, fld, v, "must be > 0")
    if nonneg and not v >= 0:
        _fail(src, fld, v, "must be >= 0")
    return float(v)


def _vector(src, fld, v, *, positive=False, nonneg=False):
    if not isinstance(v, (list, tuple)) or not v:
        _fail(src, fld, v, "must be a non-empty list of numbers")
    return tuple(_num(src, f"{fld}[{i}]", x, positive=positive, nonneg=nonneg) for i, x in enumerate(v))


@dataclass(frozen=True)
class MpcSettings:
    """The ``[mpc]`` table of a design file.

    ``Q``/``R`` are the diagonals of the stage weights, or ``"bryson"``: Q_ii = 1/x_max_i²
    from ``bryson_state_max`` (state units), R_ii = 1/u_max_i² from ``bryson_input_max``
    (input units; default: the input bounds given to the controller).
    """
    horizon: int = 30                                  #: steps (N), at the model's dt
    Q: tuple[float, ...] | None = None                 #: diagonal of Q (1/state unit²); None = Bryson
    R: tuple[float, ...] | None = None                 #: diagonal of R (1/input unit²); None = Bryson
    bryson_state_max: tuple[float, ...] | None = None  #: acceptable |x_i − x_eq,i|, state units
    bryson_input_max: tuple[float, ...] | None = None  #: acceptable |u_i − u_eq,i|, input units
    soft_tilt_deg: float = 10.0                        #: deg, soft bound on |tilt|
    soft_penalty: float = 1e4                          #: cost per rad² of tilt-bound violation
    wheel_speed_fraction: float = 0.95                 #: hard wheel-speed bound, fraction of motors.wheel.speed_limit
    constraint_stride: int = 3                         #: steps between predicted state constraints (design_mpc; PRESTABILISED: input rows too); measured
    formulation: Formulation = Formulation.PRESTABILISED  #: chosen by measurement (README "MPC")
    #: PRESTABILISED: block lengths of c (steps, summing to horizon); None = default_move_blocks(horizon)
    move_blocks: tuple[int, ...] | None = None
    #: None: the formulation's default (:func:`default_warm_start`), chosen by measurement (README "MPC")
    warm_start: WarmStart | None = None
    accept_inaccurate: bool = False                    #: use OSQP_SOLVED_INACCURATE solutions
    osqp: Mapping = field(default_factory=dict)        #: OSQP settings over DEFAULT_OSQP_SETTINGS
    source: str = "<memory>"

    def __post_init__(self):
        src = self.source
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            _fail(src, "mpc.horizon", self.horizon, "must be an integer >= 1 (steps)")
        if (isinstance(self.constraint_stride, bool) or not isinstance(self.constraint_stride, int)
                or not 1 <= self.constraint_stride <= self.horizon):
            _fail(src, "mpc.constraint_stride", self.constraint_stride, "must be an integer in [1, horizon] (steps)")
        for name in ("Q", "R", "bryson_state_max", "bryson_input_max"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _vector(src, f"mpc.{name}", v, nonneg=name == "Q",
                                                       positive=name != "Q"))
        if self.Q is None and self.bryson_state_max is None:
            _fail(src, "mpc.bryson_state_max", None, 'required when mpc.Q = "bryson"')
        _num(src, "mpc.soft_tilt_deg", self.soft_tilt_deg, positive=True)
        if not self.soft_tilt_deg < 90:
            _fail(src, "mpc.soft_tilt_deg", self.soft_tilt_deg, "must be < 90 deg")
        _num(src, "mpc.soft_penalty", self.soft_penalty, positive=True)
        _num(src, "mpc.wheel_speed_fraction", self.wheel_speed_fraction, positive=True)
        if not self.wheel_speed_fraction <= 1:
            _fail(src, "mpc.wheel_speed_fraction", self.wheel_speed_fraction, "must be <= 1")
        if not isinstance(self.formulation, Formulation):
            _fail(src, "mpc.formulation", self.formulation, "must be a Formulation")
        if self.move_blocks is not None:
            b = self.move_blocks
            if (not isinstance(b, (list, tuple)) or not b
                    or any(isinstance(x, bool) or not isinstance(x, int) or x < 1 for x in b)):
                _fail(src, "mpc.move_blocks", b, "must be a non-empty list of integers >= 1 (steps)")
            if sum(b) != self.horizon:
                _fail(src, "mpc.move_blocks", list(b), f"must sum to mpc.horizon = {self.horizon} (steps)")
            object.__setattr__(self, "move_blocks", tuple(b))
        if self.warm_start is None and isinstance(self.formulation, Formulation):
            object.__setattr__(self, "warm_start", default_warm_start(self.formulation))
        if not isinstance(self.warm_start, WarmStart):
            _fail(src, "mpc.warm_start", self.warm_start, "must be a WarmStart")
        if not isinstance(self.accept_inaccurate, bool):
            _fail(src, "mpc.accept_inaccurate", self.accept_inaccurate, "must be true or false")
        if not isinstance(self.osqp, Mapping):
            _fail(src, "mpc.osqp", self.osqp, "must be a table")
        clean = {}
        for k, v in self.osqp.items():
            typ = OSQP_SETTING_TYPES.get(k)
            if typ is None:
                _fail(src, f"mpc.osqp.{k}", v, f"unknown OSQP setting (expected one of {', '.join(sorted(OSQP_SETTING_TYPES))})")
            if typ is bool:
                if not isinstance(v, bool):
                    _fail(src, f"mpc.osqp.{k}", v, "must be true or false")
            elif typ is int:
                if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                    _fail(src, f"mpc.osqp.{k}", v, "must be an integer >= 0")
            else:
                v = _num(src, f"mpc.osqp.{k}", v, nonneg=True)
            clean[k] = v
        for k in ("rho", "sigma", "time_limit"):
            if k in clean and not clean[k] > 0:
                _fail(src, f"mpc.osqp.{k}", clean[k], "must be > 0 (time_limit: OSQP's default 1e10 s means none)"
                      if k == "time_limit" else "must be > 0")
        if "alpha" in clean and not 0 < clean["alpha"] < 2:
            _fail(src, "mpc.osqp.alpha", clean["alpha"], "must be in (0, 2)")
        if clean.get("max_iter", 1) < 1:
            _fail(src, "mpc.osqp.max_iter", clean["max_iter"], "must be >= 1")
        object.__setattr__(self, "osqp", dict(clean))

    @classmethod
    def from_dict(cls, table: Mapping, source: str = "<memory>") -> "MpcSettings":
        """Parse an ``[mpc]`` table; errors name the file, the field and the value."""
        src = source
        if not isinstance(table, Mapping):
            _fail(src, "mpc", table, "must be a table")
        known = {"horizon", "Q", "R", "bryson_state_max", "bryson_input_max", "soft_tilt_deg",
                 "soft_penalty", "wheel_speed_fraction", "constraint_stride", "formulation", "warm_start",
                 "accept_inaccurate", "osqp", "move_blocks"}
        for k in table:
            if k not in known:
                _fail(src, f"mpc.{k}", table[k], f"unknown key (expected one of {', '.join(sorted(known))})")
        kw = {}
        for name in ("Q", "R"):
            v = table.get(name, "bryson")          # absent: Bryson's rule
            if isinstance(v, str):
                if v != "bryson":
                    _fail(src, f"mpc.{name}", v, 'must be a list of numbers or "bryson"')
                kw[name] = None
            else:
                kw[name] = _vector(src, f"mpc.{name}", v, nonneg=name == "Q", positive=name == "R")
        if "formulation" in table:
            v = table["formulation"]
            names = {f.value: f for f in Formulation}
            if v not in names:
                _fail(src, "mpc.formulation", v, f"must be one of {', '.join(sorted(names))}")
            kw["formulation"] = names[v]
        if "warm_start" in table:
            v = table["warm_start"]
            names = {f.value: f for f in WarmStart}
            if v not in names:
                _fail(src, "mpc.warm_start", v, f"must be one of {', '.join(sorted(names))}")
            kw["warm_start"] = names[v]
        for name in ("horizon", "bryson_state_max", "bryson_input_max", "soft_tilt_deg", "soft_penalty",
                     "wheel_speed_fraction", "constraint_stride", "accept_inaccurate", "osqp", "move_blocks"):
            if name in table:
                kw[name] = table[name]
        return cls(source=src, **kw)

    def osqp_settings(self) -> dict:
        """The formulation's default settings overridden by the file's ``[mpc.osqp]``."""
        return {**default_osqp_settings(self.formulation), **self.osqp}

    def weights(self, nx: int, nu: int, *, input_max=None, n_unweighted: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """(Q, R) as matrices; Bryson's rule where asked.  Lengths are checked against (nx, nu).

        ``n_unweighted``: the last states (the input-delay buffer) may be left out of the file's
        list; they get zero weight (they are nilpotent, so the DARE stays solvable).
        """
        src = self.source
        ok = (nx,) if not n_unweighted else (nx, nx - n_unweighted)
        want = f"{nx}" if not n_unweighted else f"{nx - n_unweighted} (or {nx})"
        if self.Q is not None:
            if len(self.Q) not in ok:
                _fail(src, "mpc.Q", list(self.Q), f"needs {want} entries, one per state")
            Q = np.diag(np.concatenate([self.Q, np.zeros(nx - len(self.Q))]))
        else:
            if len(self.bryson_state_max) not in ok:
                _fail(src, "mpc.bryson_state_max", list(self.bryson_state_max), f"needs {want} entries, one per state")
            qd = 1.0 / np.square(self.bryson_state_max)
            Q = np.diag(np.concatenate([qd, np.zeros(nx - len(qd))]))
        if self.R is not None:
            if len(self.R) != nu:
                _fail(src, "mpc.R", list(self.R), f"needs {nu} entries, one per input")
            R = np.diag(self.R)
        else:
            umax = self.bryson_input_max if self.bryson_input_max is not None else input_max
            if umax is None:
                _fail(src, "mpc.bryson_input_max", None, 'required when mpc.R = "bryson" and no input bound is known')
            umax = np.broadcast_to(np.asarray(umax, float), (nu,))
            if not np.all(np.isfinite(umax) & (umax > 0)):
                _fail(src, "mpc.bryson_input_max", umax.tolist(), "must be finite and > 0")
            R = np.diag(1.0 / np.square(umax))
        return Q, R


# --------------------------------------------------------------------------------------------
# Runtime: pure step function and stateful controller
# --------------------------------------------------------------------------------------------

class MpcStep(NamedTuple):
    """One controller step.  ``u`` is what to apply; check ``fallback``/``status``."""
    u: np.ndarray              #: (nu,), N m: MPC first move (clipped to bounds) or saturated LQR
    status: SolverStatus       #: OSQP status of this solve (OSQP_UNSOLVED if the update itself failed)
    fallback: bool        #: True: u is saturated LQR
    iterations: int            #: ADMM iterations
    solve_time: float          #: s, OSQP's own update + solve time (info.run_time)
    objective: float           #: QP objective (½-scaled cost, deviations), NaN when not solved
    clip: float                #: N m, largest amount the MPC move was clipped by (solver tolerance)
    z: np.ndarray | None       #: the QP primal solution (None on fallback)
    y: np.ndarray | None       #: the QP dual solution (None on fallback)


@dataclass(frozen=True)
class MpcStats:
    """Counters since the last reset."""
    steps: int
    solved: int
    fallbacks: int
    by_status: dict            #: status name -> count (all solves)
    max_clip: float            #: N m, largest clip of an accepted MPC move


def _osqp_setup(qp: MpcQp, q, l, u, settings: Mapping) -> osqp.OSQP:
    solver = osqp.OSQP()
    s = {"verbose": False, **settings}
    try:
        solver.setup(P=qp.P, q=q, A=qp.A, l=l, u=u, **s)
    except osqp.OSQPException as exc:
        code = exc.args[0] if exc.args else None
        name = osqp.SolverError(code).name if code in {e.value for e in osqp.SolverError} else code
        raise MpcError(f"OSQP setup failed ({name}) with settings {dict(settings)}") from None
    return solver


_INFTY = float(osqp.constant("OSQP_INFTY"))


class _Result:
    """The last solve of a compiled OSQP solver, with the fields of osqp's results namespace that
    :func:`_finish` reads (x and y are copied out by OSQP on access)."""
    __slots__ = ("x", "y", "info")

    def __init__(self, ext):
        self.info = ext.info
        self.x = ext.solution.x
        self.y = ext.solution.y


_STATUS = {int(s): s for s in SolverStatus}


def _finish(qp: MpcQp, x, res, accepted, *, solve_time=None, u_affine=None) -> MpcStep:
    """The step's result from a solve.  ``u_affine``: u_eq − F x̃_0 if the caller has it (F =
    ``qp.u0_feedback``, or 0), so that the first move is u_affine + z[u0_index : u0_index + nu].

    (Written for the control rate: each numpy call on these 3-vectors costs ~0.5 µs, so the clip
    amount is taken in Python floats, and SolverStatus, an IntEnum, compares and hashes as its int.)
    """
    c = qp.constraints
    info = res.info
    code = info.status_val
    status = _STATUS[code] if code in _STATUS else SolverStatus(code)
    z = res.x
    t = float(info.run_time if solve_time is None else solve_time)
    # the sum of the floats: one pass instead of isfinite + all (a NaN or an inf makes it non-finite)
    if code in accepted and z is not None and math.isfinite(sum(z.tolist())):
        if u_affine is None:
            u_mpc = qp.model.u_eq + qp.first_move(z, x - qp.model.x_eq)
        else:
            u_mpc = u_affine + z[qp.u0_index:qp.u0_index + qp.model.nu]
        u = np.minimum(np.maximum(u_mpc, c.u_min), c.u_max)
        clip = max(map(abs, (u - u_mpc).tolist()))
        return MpcStep(u, status, False, int(info.iter), t, float(info.obj_val), clip, z, res.y)
    u = saturated_lqr(x, qp.K, qp.model.x_eq, qp.model.u_eq, c.u_min, c.u_max)
    return MpcStep(u, status, True, int(info.iter), t, math.nan, 0.0, None, None)


def solve_mpc(qp: MpcQp, x, *, x_ref=None, osqp_settings: Mapping | None = None,
              accept_inaccurate: bool = False, warm_start=None) -> MpcStep:
    """Pure MPC step: a fresh OSQP solve of ``qp`` at state x (optionally warm-started with (z, y)).

    Slow (a full setup each call); the reference that :class:`LinearMpc` is tested against.
    """
    settings = {**default_osqp_settings(qp.formulation), **(osqp_settings or {})}
    q, l, u = qp_vectors(qp, x, x_ref)
    solver = _osqp_setup(qp, q, l, u, settings)
    if warm_start is not None:
        solver.warm_start(x=warm_start[0], y=warm_start[1])
    res = solver.solve(raise_error=False)
    return _finish(qp, np.asarray(x, float), res, _OK_INACCURATE if accept_inaccurate else _OK)


class LinearMpc:
    """Stateful MPC: one OSQP solver, set up once, updated and warm-started every step.

    State held (and reset by :meth:`reset`): the solver's warm start, the counters
    (:attr:`stats`), the current operating point, and the last reference.
    """

    def __init__(self, qp: MpcQp, *, osqp_settings: Mapping | None = None, accept_inaccurate: bool = False,
                 warm_start: WarmStart | None = None):
        if not isinstance(qp, MpcQp):
            raise MpcError(f"qp: expected an MpcQp (from design_mpc), got {type(qp).__name__}")
        if warm_start is None:
            warm_start = default_warm_start(qp.formulation)
        if not isinstance(warm_start, WarmStart):
            raise MpcError(f"warm_start = {warm_start!r}: expected a WarmStart")
        self.warm_start = warm_start
        self._z_perm, self._y_perm, self._y_last = shift_maps(qp)
        self._settings = {**default_osqp_settings(qp.formulation), **(osqp_settings or {})}
        for k in self._settings:
            if k not in OSQP_SETTING_TYPES:
                raise MpcError(f"osqp_settings.{k}: unknown OSQP setting")
        self._accepted = _OK_INACCURATE if accept_inaccurate else _OK
        self.accept_inaccurate = bool(accept_inaccurate)
        self.qp = qp
        q, l, u = qp_vectors(qp, qp.model.x_eq)
        self._solver = _osqp_setup(qp, q, l, u, self._settings)
        self._ext = self._solver._solver
        self._index(qp)
        self.reset()

    def _index(self, qp: MpcQp):
        """Per-QP constants of the step: the whole measurement-to-QP map as one affine map.

        v = c₀ + G x̃_0 with v = [l; u; q; a]: the bounds (within ±OSQP_INFTY), the linear cost and
        a = u_eq − F x̃_0, the first move's part that does not come from z (F = ``u0_feedback``, or 0).
        One matvec per step instead of one per block (each numpy call costs ~0.5-1 µs here).
        """
        n, m, nx, nu = qp.n, qp.m, qp.model.nx, qp.model.nu
        c0 = np.concatenate([np.clip(qp.l0, -_INFTY, _INFTY), np.clip(qp.u0, -_INFTY, _INFTY), qp.q0, qp.model.u_eq])
        G = np.zeros((2 * m + n + nu, nx))
        G[qp.b_rows] = qp.Gl
        G[m + qp.b_rows] = qp.Gu
        G[2 * m + qp.q_rows] = qp.Gq
        if qp.u0_feedback is not None:
            G[2 * m + n:] = -qp.u0_feedback
        self._c0, self._G = c0, G
        # rows whose bound is at ±OSQP_INFTY need the clip after adding G x̃_0 (none in the balance MPC)
        self._needs_clip = bool(np.any(np.abs(c0[:2 * m]) >= _INFTY))
        self._v = c0.copy()
        self._lv, self._uv = self._v[:m], self._v[m:2 * m]
        self._qv, self._av = self._v[2 * m:2 * m + n], self._v[2 * m + n:]
        self._y0 = np.zeros(qp.m)
        self._x_shape = (nx,)
        # Hq [I; I; …; I]: a constant reference over the horizon in one dense matvec
        self._Hr = np.asarray(qp.Hq @ np.tile(np.eye(nx), (qp.horizon, 1)))
        self._z_ident = bool(np.array_equal(self._z_perm, np.arange(n)))

    # -- construction from a design file --------------------------------------------------
    @classmethod
    def from_settings(cls, model: DiscreteLinearModel, settings: MpcSettings, *, u_min, u_max, tilt,
                      C_bound=None, w_min=None, w_max=None) -> "LinearMpc":
        """MPC from an ``[mpc]`` table: the tilt (state index or name) gets ±soft_tilt_deg."""
        if not isinstance(settings, MpcSettings):
            raise MpcError(f"settings: expected MpcSettings, got {type(settings).__name__}")
        i = model.state_index(tilt)
        C_soft = np.zeros((1, model.nx))
        C_soft[0, i] = 1.0
        b = math.radians(settings.soft_tilt_deg)
        cons = MpcConstraints(u_min=u_min, u_max=u_max, C_bound=C_bound, w_min=w_min, w_max=w_max,
                              C_soft=C_soft, soft_min=[-b], soft_max=[b])
        umax = np.minimum(np.abs(cons.u_min - model.u_eq), np.abs(cons.u_max - model.u_eq))
        Q, R = settings.weights(model.nx, model.nu, input_max=umax)
        qp = design_mpc(model, cons, Q=Q, R=R, horizon=settings.horizon, soft_penalty=settings.soft_penalty,
                        formulation=settings.formulation, constraint_stride=settings.constraint_stride,
                        move_blocks=settings.move_blocks)
        return cls(qp, osqp_settings=settings.osqp_settings(), accept_inaccurate=settings.accept_inaccurate,
                   warm_start=settings.warm_start)

    @classmethod
    def for_vehicle(cls, vehicle, model, settings: "MpcSettings") -> "LinearMpc":
        """MPC of a vehicle at one operating point: ``model`` is a :class:`DiscreteLinearModel` or a
        :class:`plants.linearise.LinearModel`; limits from the vehicle (:func:`balance_constraints`),
        horizon, weights, soft tilt bound and OSQP settings from ``settings``."""
        if not isinstance(settings, MpcSettings):
            raise MpcError(f"settings: expected MpcSettings, got {type(settings).__name__}")
        if not isinstance(model, DiscreteLinearModel):
            model = DiscreteLinearModel.from_linearisation(model)
        cons = balance_constraints(vehicle, model, soft_tilt_deg=settings.soft_tilt_deg,
                                   wheel_speed_fraction=settings.wheel_speed_fraction)
        umax = np.minimum(np.abs(cons.u_min - model.u_eq), np.abs(cons.u_max - model.u_eq))
        from plants.linearise import BALANCE_NAMES
        # States past the balance states are the input-delay buffer (plants.linearise.add_input_delay).
        n_delay = model.nx - len(BALANCE_NAMES) if model.state_names[:len(BALANCE_NAMES)] == BALANCE_NAMES else 0
        Q, R = settings.weights(model.nx, model.nu, input_max=umax, n_unweighted=n_delay)
        qp = design_mpc(model, cons, Q=Q, R=R, horizon=settings.horizon, soft_penalty=settings.soft_penalty,
                        formulation=settings.formulation, constraint_stride=settings.constraint_stride,
                        move_blocks=settings.move_blocks)
        return cls(qp, osqp_settings=settings.osqp_settings(), accept_inaccurate=settings.accept_inaccurate,
                   warm_start=settings.warm_start)

    @property
    def osqp_settings(self) -> dict:
        return dict(self._settings)

    @property
    def model(self) -> DiscreteLinearModel:
        return self.qp.model

    @property
    def K(self) -> np.ndarray:
        return self.qp.K

    # -- protocol -------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero the counters and cold-start the solver: the next step starts from the LQR rollout."""
        self._steps = 0
        self._solved = 0
        self._fallbacks = 0
        self._by_status: dict[SolverStatus, int] = {}
        self._max_clip = 0.0
        self._last_fallback = False
        self._cold_start()

    def _cold_start(self):
        # x = 0, y = 0 (then z = A x = 0): the same as OSQP's osqp_cold_start in C.  The next step
        # then starts from the LQR rollout at its own state instead (``_cold``).
        self._solver.warm_start(x=np.zeros(self.qp.n), y=np.zeros(self.qp.m))
        self._cold = True

    def step(self, x, *, x_ref=None) -> MpcStep:
        """One control step at the measured state x (absolute); x_ref optional (nx,) or (N, nx)."""
        qp = self.qp
        x = np.asarray(x, dtype=float)
        if x.shape != self._x_shape:
            raise MpcError(f"x: expected shape ({qp.model.nx},), got {x.shape}")
        dx = x - qp.model.x_eq
        # one sum instead of isfinite + all: a NaN or an inf anywhere makes the sum non-finite
        if not math.isfinite(sum(dx.tolist())) and not np.all(np.isfinite(x)):
            raise MpcError("x: contains NaN or inf")
        v = self._v
        # [l; u; q; a] = c₀ + G x̃_0:  l = l0 + Gl x̃_0,  u = u0 + Gu x̃_0,  q = q0 + Gq x̃_0,  a = u_eq − F x̃_0
        np.add(self._c0, self._G @ dx, out=v)
        if self._needs_clip:
            np.maximum(self._lv, -_INFTY, out=self._lv)
            np.minimum(self._uv, _INFTY, out=self._uv)
        if x_ref is not None:
            # q += Hq r̄
            if np.shape(x_ref) == self._x_shape:
                # a constant reference: Hq r̄ = Hr (r − x_eq), Hr = Hq [I; …; I] (dense n × nx)
                r = np.asarray(x_ref, float)
                if not math.isfinite(r.sum()):
                    raise MpcError("x_ref: contains NaN or inf")
                self._qv += self._Hr @ (r - qp.model.x_eq)
            else:
                self._qv += qp.Hq @ _reference_stack(qp, x_ref)
        l, u, q = self._lv, self._uv, self._qv
        ext = self._ext
        try:
            # OSQP's compiled solver object (what osqp.OSQP.update/solve call): the Python wrapper
            # around it re-clips the bounds and builds a results namespace every call (~15 µs a step).
            ext.update_data_vec(q=q, l=l, u=u)
            if self._cold:
                # After a reset or a fallback: start from the (feasible for the dynamics) LQR rollout.
                ext.warm_start(lqr_warm_start(qp, x), self._y0)
                self._cold = False
        except (osqp.OSQPException, ValueError, TypeError) as exc:
            return self._record(x, None, f"OSQP update failed: {exc!r}")
        ext.solve()
        out = self._record(x, _Result(ext), None, self._av)
        if not out.fallback and self.warm_start is WarmStart.SHIFTED:
            self._shift(out.z, out.y)
        return out

    def _shift(self, z, y):
        """Warm start the next solve from this plan moved one stage on (see :func:`shift_maps`)."""
        qp = self.qp
        zn = z if self._z_ident else z[self._z_perm]
        yn = y[self._y_perm]
        yn[self._y_last] = 0.0
        m, N = qp.model, qp.horizon
        if qp.formulation is Formulation.SPARSE:
            nx, nu = m.nx, m.nu
            xN = z[(N - 1) * nx:N * nx]
            # last stage by the LQR: ũ_{N−1} = −K x̃_N, x̃_{N+1} = A x̃_N + B ũ_{N−1}
            uN = -qp.K @ xN
            zn[N * nx + (N - 1) * nu:N * (nx + nu)] = uN
            zn[(N - 1) * nx:N * nx] = m.A @ xN + m.B @ uN
        self._ext.warm_start(zn, yn)

    def _record(self, x, res, error, u_affine=None) -> MpcStep:
        qp = self.qp
        self._steps += 1
        if res is None:
            c = qp.constraints
            out = MpcStep(u=saturated_lqr(x, qp.K, qp.model.x_eq, qp.model.u_eq, c.u_min, c.u_max),
                          status=SolverStatus.OSQP_UNSOLVED, fallback=True, iterations=0, solve_time=0.0,
                          objective=math.nan, clip=0.0, z=None, y=None)
        else:
            out = _finish(qp, x, res, self._accepted, u_affine=u_affine)
        # counted by status (an IntEnum: hashed as its int); names in ``stats``
        st = out.status
        self._by_status[st] = self._by_status.get(st, 0) + 1
        if out.fallback:
            self._fallbacks += 1
            self._cold_start()
            # One WARNING per run of consecutive fallbacks (the counts are in ``stats``), so a
            # solver that keeps failing does not flood the log at the control rate.
            if not self._last_fallback:
                log.warning("MPC step %d: %s (%d iterations); saturated LQR used instead (fallback %d of %d steps)",
                            self._steps, error or st.name, out.iterations, self._fallbacks, self._steps)
        elif self._last_fallback:
            log.info("MPC step %d: solved again after fallback (%d fallbacks in %d steps)",
                     self._steps, self._fallbacks, self._steps)
        self._last_fallback = out.fallback
        if not out.fallback:
            self._solved += 1
            if out.clip > self._max_clip:
                self._max_clip = out.clip
        return out

    @property
    def stats(self) -> MpcStats:
        return MpcStats(steps=self._steps, solved=self._solved, fallbacks=self._fallbacks,
                        by_status={k.name: v for k, v in self._by_status.items()}, max_clip=self._max_clip)

    # -- gain scheduling --------------------------------------------------------------------
    def set_operating_point(self, model: DiscreteLinearModel) -> None:
        """Switch to a new (A, B, x_eq, u_eq) of the same size: new DARE/K, matrices pushed into OSQP.

        Weights, horizon, constraints and formulation are kept.  The sparsity pattern is fixed
        by construction (dense A, B, P_N blocks), so OSQP refactors once and keeps its setup.
        """
        old = self.qp
        if not isinstance(model, DiscreteLinearModel):
            raise MpcError(f"model: expected a DiscreteLinearModel, got {type(model).__name__}")
        if (model.nx, model.nu) != (old.model.nx, old.model.nu):
            raise MpcError(f"model: expected nx = {old.model.nx}, nu = {old.model.nu}; got {model.nx}, {model.nu}")
        new = design_mpc(model, old.constraints, Q=old.Q, R=old.R, horizon=old.horizon,
                         soft_penalty=old.soft_penalty, formulation=old.formulation,
                         constraint_stride=old.constraint_stride, move_blocks=old.move_blocks or None)
        for name in ("P", "A"):
            a, b = getattr(old, name), getattr(new, name)
            if not (np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)):
                raise RuntimeError(f"{name}: sparsity pattern changed on an operating-point update")  # a bug here
        if not np.array_equal(old.b_rows, new.b_rows):
            raise RuntimeError("x0-dependent rows changed on an operating-point update")
        self._solver.update(Px=new.P.data, Ax=new.A.data)
        self.qp = new
        self._index(new)
        # the last plan is in deviations from the old point: start the next solve from the LQR rollout
        self._cold_start()
