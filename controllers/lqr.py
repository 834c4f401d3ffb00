"""Linear-quadratic regulators for the balance plant, their closed loop and their loop margins.

Sign convention, used everywhere in tiltup (LQR, schedule, MPC, supervisor, export)::

    u = u_eq − K (x − x_eq)                                                   (SIGN_CONVENTION)

with x the (balance) state, (x_eq, u_eq) the operating point and K (n_u × n_x) in N m per state unit.

Design.  Continuous: K = R⁻¹BᵀS with S the stabilising solution of the CARE
AᵀS + SA − SBR⁻¹BᵀS + Q = 0 (``control.lqr``).  Discrete: K = (R + BᵀSB)⁻¹BᵀSA with S the
stabilising solution of the DARE S = AᵀSA − AᵀSB(R + BᵀSB)⁻¹BᵀSA + Q (``control.dlqr``).
Both need (A, B) stabilisable and no mode on the stability boundary that Q does not see; these are
checked first (Popov–Belevitch–Hautus tests), so a design that cannot work fails with a
:class:`DesignError` naming the mode and its dominant states, not with a solver traceback.

Weights.  Bryson's rule (Bryson & Ho, *Applied Optimal Control*, 1975, §5.4; Franklin, Powell &
Emami-Naeini, *Feedback Control of Dynamic Systems*, §7.6): Q_ii = 1/x_max,i², R_ii = 1/u_max,i²,
with x_max the acceptable excursion of each state and u_max the torque limit.  An input whose limit
is 0 N m is not available: its column is left out of the design and its row of K is zero.

Margins (:func:`loop_margins`).  For input i the loop is broken there with the other loops closed:

    L_i(z) = K_i (zI − (A − B_¬i K_¬i))⁻¹ B_i       (continuous: z → s = jω)

so the closed loop is 1 + L_i = 0.  Gain margins are the factors k by which the gain of input i
can be lowered (k_low < 1) or raised (k_up > 1) before the closed loop loses stability: the
closed-loop eigenvalues cross the stability boundary only where k L_i(e^{jωT}) = −1, i.e. at the
phase crossovers (Im L_i = 0, Re L_i < 0), with k = −1/Re L_i.  Phase margin: the smallest angle
|∠L_i + 180°| at a gain crossover (|L_i| = 1); delay margin: the smallest extra delay
τ = ((∠L_i + π) mod 2π)/ω_c that rotates a gain crossover onto −1 (s).  For a sampled loop the delay is
e^{−jωτ} on L_i(e^{jωT}); at whole samples τ = dT this is exactly z^{−d}, so d < τ_max/T samples keep
the loop stable and d > τ_max/T do not (tests/test_lqr.py checks both on the delayed closed loop).  Crossovers are bracketed
on a dense logarithmic frequency grid and refined with Brent's method.  (control.stability_margins
was tried first: on these 6–12-state sampled loops its polynomial method is inaccurate and its
FRD fallback misses the crossovers near the Nyquist frequency.)
"""
from __future__ import annotations

import enum
import math
from typing import NamedTuple, Sequence

import control as ct
import numpy as np
from scipy.optimize import brentq

from plants.checks import InputError, as_array

SIGN_CONVENTION = "u = u_eq - K (x - x_eq)"


class DesignError(InputError):
    """A controller design that cannot be made; the message names the cause."""


class WeightError(DesignError):
    """A weight matrix of the wrong shape, not symmetric, or not (semi)definite."""


class LqrMethod(enum.Enum):
    CONTINUOUS = "continuous"   #: control.lqr on the continuous model
    DISCRETE = "discrete"       #: control.dlqr on the ZOH model at the control period


class Weights(NamedTuple):
    Q: np.ndarray     #: (n_x, n_x) 1/state unit²
    R: np.ndarray     #: (n_u, n_u) 1/(N m)²


# --- weights ---------------------------------------------------------------------------------

def bryson_weights(state_max, input_max) -> Weights:
    """Q = diag(1/x_max²), R = diag(1/u_max²) (Bryson's rule).

    ``state_max`` (n_x,) in state units; an entry of ``inf`` gives that state no weight.
    ``input_max`` (n_u,) in N m, > 0; an input with limit 0 is unavailable and must be dropped
    by the caller before (see :func:`lqr_design` ``available``).
    """
    xm = as_array(state_max, "state_max", (None,), finite=False)
    um = as_array(input_max, "input_max", (None,))
    for i, val in enumerate(xm):
        if not val > 0 or math.isnan(val):
            raise WeightError(f"state_max[{i}] = {float(val)!r}: must be > 0 (state units; inf for no weight)")
    for i, val in enumerate(um):
        if not val > 0:
            raise WeightError(f"input_max[{i}] = {float(val)!r}: must be > 0 N m (a zero torque limit means the input "
                              "is not available)")
    return Weights(Q=np.diag(1.0 / xm**2), R=np.diag(1.0 / um**2))


def check_weights(Q, R, nx: int, nu: int, *, tol: float = 1e-10) -> Weights:
    """Q (n_x × n_x) symmetric positive semidefinite, R (n_u × n_u) symmetric positive definite."""
    try:
        Q = as_array(Q, "Q", (nx, nx))
        R = as_array(R, "R", (nu, nu))
    except InputError as exc:
        raise WeightError(str(exc)) from None
    for name, M, strict in (("Q", Q, False), ("R", R, True)):
        scale = max(1.0, float(np.max(np.abs(M))))
        if not np.allclose(M, M.T, rtol=0, atol=tol * scale):
            raise WeightError(f"{name}: must be symmetric (max |{name} - {name}ᵀ| = {np.max(np.abs(M - M.T)):.3g})")
        ev = np.linalg.eigvalsh(0.5 * (M + M.T))
        if strict and not ev.min() > tol * scale:
            raise WeightError(f"{name}: must be positive definite (smallest eigenvalue {ev.min():.6g})")
        if not strict and ev.min() < -tol * scale:
            raise WeightError(f"{name}: must be positive semidefinite (indefinite: smallest eigenvalue {ev.min():.6g})")
    return Weights(Q=0.5 * (Q + Q.T), R=0.5 * (R + R.T))


# --- structural checks -----------------------------------------------------------------------

def _boundary_modes(A, discrete: bool, tol: float):
    """Eigenvalues (and right eigenvectors) on or outside the stability boundary, fastest-growing first
    (so that an error names the unstable mode before the marginal ones)."""
    lam, V = np.linalg.eig(A)
    bad = (np.abs(lam) >= 1 - tol) if discrete else (lam.real >= -tol)
    growth = np.abs(lam) if discrete else lam.real
    order = [i for i in np.argsort(-growth, kind="stable") if bad[i]]
    return lam[order], V[:, order], bad


def _mode_text(lam, vec, names, dt):
    mag = np.abs(vec)
    order = [i for i in np.argsort(-mag) if mag[i] >= 0.3 * mag.max()][:3]
    where = ", ".join(names[i] for i in order)
    if dt:
        s = complex(np.log(lam)) / dt if lam != 0 else complex(-np.inf)
        val = f"z = {lam.real:+.6g}{lam.imag:+.3g}j (s = {s.real:+.4g}{s.imag:+.3g}j rad/s)"
    else:
        val = f"s = {lam.real:+.6g}{lam.imag:+.3g}j rad/s"
    return f"the mode at {val} (mostly {where})"


def _pbh_rank_deficient(lam, A, M, tol, *, left: bool):
    """True if [λI − A, M] (left) or [λI − A; M] (right) loses rank."""
    n = A.shape[0]
    P = np.hstack([lam * np.eye(n) - A, M]) if left else np.vstack([lam * np.eye(n) - A, M])
    sv = np.linalg.svd(P, compute_uv=False)
    return sv[n - 1] <= tol * max(1.0, sv[0])


def check_design_structure(A, B, Q, *, discrete: bool, dt: float = 0.0, state_names: Sequence[str] | None = None,
                           input_note: str = "", tol: float = 1e-9) -> None:
    """Raise :class:`DesignError` unless (A, B) is stabilisable and Q sees every mode on the boundary.

    PBH: a mode λ with |λ| ≥ 1 (discrete) or Re λ ≥ 0 (continuous) is stabilisable iff
    rank [λI − A, B] = n; a mode on the boundary is seen by Q iff rank [λI − A; Q^{1/2}] = n.
    """
    n = A.shape[0]
    names = list(state_names) if state_names is not None else [f"x{i}" for i in range(n)]
    lam, V, _ = _boundary_modes(A, discrete, 1e-7)
    for k, l in enumerate(lam):
        if _pbh_rank_deficient(l, A, B, tol, left=True):
            on = abs(abs(l) - 1) < 1e-7 if discrete else abs(l.real) < 1e-7
            kind = "marginally stable" if on else "unstable"
            raise DesignError(f"(A, B) is not stabilisable: {_mode_text(l, V[:, k], names, dt)} is {kind} and no "
                              f"available input moves it{input_note}; LQR cannot make the loop asymptotically stable")
    # Q^{1/2} by the eigendecomposition (Q is symmetric PSD).
    w, U = np.linalg.eigh(Q)
    Qh = (U * np.sqrt(np.clip(w, 0, None))) @ U.T
    for k, l in enumerate(lam):
        on = abs(abs(l) - 1) < 1e-7 if discrete else abs(l.real) < 1e-7
        if on and _pbh_rank_deficient(l, A, Qh, tol, left=False):
            raise DesignError(f"Q gives no weight to {_mode_text(l, V[:, k], names, dt)}, which lies on the stability "
                              "boundary: the Riccati equation has no stabilising solution; weight those states")


# --- design ----------------------------------------------------------------------------------

class LqrResult(NamedTuple):
    K: np.ndarray               #: (n_u, n_x) N m per state unit; u = u_eq − K (x − x_eq)
    S: np.ndarray               #: (n_x, n_x) Riccati solution (cost-to-go xᵀSx)
    poles: np.ndarray           #: closed-loop eigenvalues of A − BK (z-plane if discrete, rad/s if continuous)
    method: LqrMethod
    dt: float                   #: s (0 for continuous)
    Q: np.ndarray
    R: np.ndarray
    available: tuple            #: bool per input: False for inputs left out (zero torque limit)

    @property
    def poles_s(self) -> np.ndarray:
        """Closed-loop poles in rad/s (continuous equivalents s = ln z / T for a discrete design)."""
        return continuous_poles(self.poles, self.dt)


def continuous_poles(poles, dt: float) -> np.ndarray:
    """s = ln(z)/T for discrete poles (−inf for z = 0); unchanged if dt = 0."""
    p = np.asarray(poles, dtype=complex)
    if not dt:
        return p
    with np.errstate(divide="ignore"):
        return np.log(p) / dt


def lqr_design(sys: ct.StateSpace, Q, R, *, available=None, state_names=None, input_names=None) -> LqrResult:
    """LQR gain of ``sys`` (continuous: ``control.lqr``; discrete: ``control.dlqr``).

    ``available`` (bool per input, default all): inputs marked False are left out (their rows of
    K are zero and R is restricted to the others).  Raises :class:`WeightError` for bad Q/R,
    :class:`DesignError` if the loop cannot be stabilised, naming the cause.
    """
    if not isinstance(sys, ct.StateSpace):
        raise DesignError(f"sys: expected a control.StateSpace, got {type(sys).__name__}")
    A, B = np.asarray(sys.A, dtype=float), np.asarray(sys.B, dtype=float)
    nx, nu = B.shape
    Qc, Rc = check_weights(Q, R, nx, nu)
    avail = np.ones(nu, dtype=bool) if available is None else np.asarray(available, dtype=bool)
    if avail.shape != (nu,):
        raise DesignError(f"available: expected {nu} flags, got shape {avail.shape}")
    snames = list(state_names) if state_names is not None else list(sys.state_labels)
    unames = list(input_names) if input_names is not None else list(sys.input_labels)
    if not avail.any():
        raise DesignError("no input is available (every torque limit is 0 N m): nothing can stabilise the plant")
    discrete = sys.isdtime(strict=True)
    dt = float(sys.dt) if discrete else 0.0
    off = [unames[i] for i in range(nu) if not avail[i]]
    note = f" ({', '.join(off)} {'has' if len(off) == 1 else 'have'} a zero torque limit)" if off else ""
    Ba = B[:, avail]
    Ra = Rc[np.ix_(avail, avail)]
    check_design_structure(A, Ba, Qc, discrete=discrete, dt=dt, state_names=snames, input_note=note)
    try:
        if discrete:
            Ka, S, E = ct.dlqr(A, Ba, Qc, Ra)
        else:
            Ka, S, E = ct.lqr(A, Ba, Qc, Ra)
    except (ValueError, np.linalg.LinAlgError, ct.ControlArgument) as exc:
        raise DesignError(f"the Riccati equation has no stabilising solution: {exc}") from None
    K = np.zeros((nu, nx))
    K[avail] = np.asarray(Ka)
    E = np.linalg.eigvals(A - B @ K)
    stable = np.all(np.abs(E) < 1) if discrete else np.all(E.real < 0)
    if not stable:
        raise DesignError(f"the LQR closed loop is not stable (closed-loop poles {np.round(E, 6).tolist()})")
    return LqrResult(K=K, S=np.asarray(S), poles=E, method=LqrMethod.DISCRETE if discrete else LqrMethod.CONTINUOUS,
                     dt=dt, Q=Qc, R=Rc, available=tuple(bool(a) for a in avail))


def closed_loop(sys: ct.StateSpace, K) -> ct.StateSpace:
    """The regulator loop ẋ = (A − BK) x (or x⁺ = …) with the same named states and outputs, no inputs' effect
    besides an additive torque disturbance at the plant input (B)."""
    A, B, C, D = (np.asarray(m) for m in (sys.A, sys.B, sys.C, sys.D))
    K = as_array(K, "K", (B.shape[1], A.shape[0]))
    return ct.ss(A - B @ K, B, C - D @ K, D, sys.dt, states=list(sys.state_labels), inputs=list(sys.input_labels),
                 outputs=list(sys.output_labels), name=f"{sys.name}_lqr")


def feedback(x, K, x_eq, u_eq, u_max=None) -> np.ndarray:
    """u = u_eq − K (x − x_eq), clipped to ±u_max (N m) if given.  Batched: x (n, n_x), K (n_u, n_x) or
    (n, n_u, n_x), x_eq (n_x,) or (n, n_x), u_eq (n_u,) or (n, n_u); returns (n, n_u)."""
    x = np.asarray(x, dtype=float)
    K = np.asarray(K, dtype=float)
    dx = x - x_eq
    # u = u_eq − K (x − x_eq)
    u = u_eq - (dx @ K.T if K.ndim == 2 else np.einsum("nij,nj->ni", K, dx))
    if u_max is not None:
        u = np.clip(u, -np.asarray(u_max), np.asarray(u_max))
    return u


# --- margins ---------------------------------------------------------------------------------

class InputMargins(NamedTuple):
    """Margins of the loop broken at one motor input, the others closed."""
    input: str
    gain_margin_lower: float        #: factor (< 1) below which the loop is unstable; 0 if none
    gain_margin_upper: float        #: factor (> 1) above which the loop is unstable; inf if none
    phase_margin_deg: float         #: deg, smallest |∠L + 180°| at a gain crossover; inf if no crossover
    delay_margin_s: float           #: s, smallest extra delay that destabilises; inf if no crossover
    gain_crossover: float           #: rad/s, crossover of the phase margin (nan if none)
    delay_crossover: float          #: rad/s, crossover of the delay margin (nan if none)
    phase_crossovers: tuple         #: rad/s, every phase crossover with Re L < 0
    open_loop_unstable_poles: int   #: poles of L_i outside the stability boundary

    @property
    def gain_margin_lower_db(self) -> float:
        return 20 * math.log10(self.gain_margin_lower) if self.gain_margin_lower > 0 else -math.inf

    @property
    def gain_margin_upper_db(self) -> float:
        return 20 * math.log10(self.gain_margin_upper) if math.isfinite(self.gain_margin_upper) else math.inf


def _loop(A, B, K, i):
    o = [j for j in range(B.shape[1]) if j != i]
    Ai = A - B[:, o] @ K[o]
    return Ai, B[:, i], K[i]


def loop_response(A, B, K, i, omega, dt: float = 0.0) -> np.ndarray:
    """L_i at frequencies ``omega`` (rad/s): K_i (zI − A_¬i)⁻¹ B_i with z = e^{jωT} (or jω if dt = 0)."""
    Ai, b, k = _loop(np.asarray(A), np.asarray(B), np.asarray(K), i)
    w = np.atleast_1d(np.asarray(omega, dtype=float))
    z = np.exp(1j * w * dt) if dt else 1j * w
    n = Ai.shape[0]
    M = z[:, None, None] * np.eye(n)[None] - Ai[None]
    return np.linalg.solve(M, np.broadcast_to(b.astype(complex), (w.size, n))[..., None])[..., 0] @ k


def _roots(fun, grid):
    """Brent-refined roots of a real function sampled on ``grid`` (sign changes only)."""
    vals = fun(grid)
    out = []
    for a, b, fa, fb in zip(grid[:-1], grid[1:], vals[:-1], vals[1:]):
        if fa == 0:
            out.append(a)
        elif fa * fb < 0 and np.isfinite(fa) and np.isfinite(fb):
            out.append(brentq(lambda w: float(fun(np.array([w]))[0]), a, b, xtol=1e-12 * max(1.0, a), maxiter=200))
    return out


def loop_margins(sys: ct.StateSpace, K, *, input_names=None, w_min: float = 1e-4, w_max: float | None = None,
                 points: int = 6000) -> tuple[InputMargins, ...]:
    """Gain, phase and delay margins at each input of the loop u = −K x on ``sys`` (see module doc).

    Frequencies from ``w_min`` to ``w_max`` rad/s (default: the Nyquist frequency π/T, or 1e5 rad/s
    for a continuous system) on ``points`` log-spaced samples, plus ω = 0⁺ and the Nyquist frequency.
    """
    A, B = np.asarray(sys.A, dtype=float), np.asarray(sys.B, dtype=float)
    K = as_array(K, "K", (B.shape[1], A.shape[0]))
    discrete = sys.isdtime(strict=True)
    dt = float(sys.dt) if discrete else 0.0
    wN = math.pi / dt if discrete else None
    top = w_max if w_max is not None else (wN if discrete else 1e5)
    grid = np.logspace(math.log10(w_min), math.log10(top), points)
    if discrete:
        grid[-1] = wN * (1 - 1e-12)
    names = list(input_names) if input_names is not None else list(sys.input_labels)
    out = []
    for i in range(B.shape[1]):
        if not np.any(K[i]):
            out.append(InputMargins(names[i], 0.0, math.inf, math.inf, math.inf, math.nan, math.nan, (), 0))
            continue
        Ai = _loop(A, B, K, i)[0]
        ev = np.linalg.eigvals(Ai)
        n_unst = int(np.sum(np.abs(ev) > 1 + 1e-9)) if discrete else int(np.sum(ev.real > 1e-9))

        def L(w, i=i):
            return loop_response(A, B, K, i, w, dt)

        # Phase crossovers: Im L = 0 with Re L < 0; the Nyquist frequency (z = −1) is real by symmetry.
        wpc = [w for w in _roots(lambda w: L(w).imag, grid) if L(np.array([w]))[0].real < 0]
        if discrete:
            LN = L(np.array([wN]))[0]
            if LN.real < 0 and abs(LN.imag) <= 1e-9 * max(1.0, abs(LN)):
                wpc.append(wN)
        ks = [-1.0 / L(np.array([w]))[0].real for w in wpc]
        lower = max([k for k in ks if k < 1], default=0.0)
        upper = min([k for k in ks if k > 1], default=math.inf)
        # Gain crossovers: |L| = 1.
        wgc = _roots(lambda w: np.abs(L(w)) - 1.0, grid)
        pm, dm, w_pm, w_dm = math.inf, math.inf, math.nan, math.nan
        for w in wgc:
            a = float(np.angle(L(np.array([w]))[0]))
            lag = (a + math.pi) % (2 * math.pi)               # extra phase lag that puts L on −1
            dist = abs((a + 2 * math.pi) % (2 * math.pi) - math.pi)  # |∠L + 180°| wrapped to [0, π]
            if math.degrees(dist) < pm:
                pm, w_pm = math.degrees(dist), w
            if lag / w < dm:
                dm, w_dm = lag / w, w
        out.append(InputMargins(names[i], float(lower), float(upper), float(pm), float(dm), float(w_pm), float(w_dm),
                                tuple(float(w) for w in wpc), n_unst))
    return tuple(out)
