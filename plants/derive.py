"""Derive the multibody equations of motion with sympy.physics.mechanics (Kane's method).

Run once, offline (``python -m plants.derive``); it writes ``plants/generated/dynamics.py``,
so nothing is derived at import or run time.  ``tests/test_derive.py`` re-derives and compares.

Model
-----
Bodies: chassis B (everything that pitches, rotor excluded), flywheel rotor F spinning about
body z, wheels WL, WR on the axle at y = ±d.  Frames: N world (z up); A = Rz(ψ) heading;
R = A·Rx(φ) roll; B = R·Ry(θ) chassis; F = B·Rz(α_f); W_i = B·Ry(α_i).

Generalised coordinates q = (x, y, z, φ, ψ, θ, α_f, α_L, α_R) and *unconstrained* speeds
u = (v, v_lat, v_z, φ̇, ψ̇, θ̇, ω_f, ω_L, ω_R): the velocity of O in heading-frame components,
the roll, yaw and pitch rates, and the rotor and wheel speeds relative to the chassis.  With no
constraints in Kane's method there is no ordering of independent/dependent speeds to get wrong;
contact is imposed at run time (plants/multibody.py) with the constraint Jacobians generated here:

    M(q) u̇ = f(q, u) + Σ_k J_kᵀ F_k + e₇ τ_f + e₈ τ_L + e₉ τ_R

where F_k are contact forces (heading-frame components) at points with velocity J_k u.  The
motor torques enter as unit generalised forces because each motor's power is τ times the
relative speed.  The roll φ and height z are held by the wheels (φ = 0, z = r, φ̇ = ż = 0);
the generated functions are evaluated on that manifold and their rows for ż and φ̇ yield the
wheel normal loads.

The rolling fast path (both wheels rolling, see ``rolling_expressions``) is generated from the same
M by projection onto the 4 independent speeds ν = (v, Ω, θ̇, ω_f), (Tᵀ M T) ν̇ = Tᵀ(f + τ − M w),
with the flywheel row eliminated first (Schur complement; a 3×3 SPD system remains).  Every
expression is expanded as a polynomial in sin θ, cos θ, the speeds and the torques, reduced with
sin² + cos² = 1, and each parameter-only coefficient becomes a κ_j (``rolling_coefficients``,
evaluated once per plant model), so what runs per evaluation is a short polynomial
(:class:`_Hoister`, then ``sympy.cse``).  tests/test_derive.py re-derives and compares the source,
evaluates the generated functions against the sympy expressions at random points, and checks the
fast path against an independent KanesMethod with the nonholonomic rolling constraints (speeds
ordered independent ν, dependent v_lat, ω_L, ω_R).

Wheel contact (at φ = 0) of wheel i at y = s_i d (s_L = +1, s_R = −1) has velocity
(v − s_i d ψ̇ − r(θ̇ + ω_i), v_lat + r φ̇, v_z + s_i d φ̇), linear in u with a constant Jacobian.
"""
from __future__ import annotations

import sys
from pathlib import Path

import sympy as sm
import sympy.physics.mechanics as me
from sympy.printing.pycode import PythonCodePrinter

PARAM_NAMES = (
    "g", "m_c", "c_x", "c_y", "c_z", "I_cx", "I_cy", "I_cz",
    "m_f", "f_x", "f_y", "f_z", "I_fa", "I_ft",
    "r", "d", "m_w", "I_wa", "I_wt",
)
SPEED_NAMES = ("v", "v_lat", "v_z", "phi_dot", "yaw_rate", "theta_dot", "flywheel_speed",
               "wheel_left_speed", "wheel_right_speed")


def build_model():
    """Return a dict with the sympy objects of the model (frames, points, KanesMethod, …)."""
    p = sm.symbols(PARAM_NAMES, real=True)
    P = dict(zip(PARAM_NAMES, p))
    q = me.dynamicsymbols("x y z phi psi theta alpha_f alpha_L alpha_R")
    u = me.dynamicsymbols("u1:10")
    x, y, z, phi, psi, th, af, aL, aR = q
    N = me.ReferenceFrame("N")
    A = N.orientnew("A", "Axis", (psi, N.z))
    Rf = A.orientnew("R", "Axis", (phi, A.x))
    B = Rf.orientnew("B", "Axis", (th, Rf.y))
    F = B.orientnew("F", "Axis", (af, B.z))
    WL = B.orientnew("WL", "Axis", (aL, B.y))
    WR = B.orientnew("WR", "Axis", (aR, B.y))
    # Angular velocities in terms of the generalised speeds.
    A.set_ang_vel(N, u[4] * N.z)
    Rf.set_ang_vel(A, u[3] * A.x)
    B.set_ang_vel(Rf, u[5] * Rf.y)
    F.set_ang_vel(B, u[6] * B.z)
    WL.set_ang_vel(B, u[7] * B.y)
    WR.set_ang_vel(B, u[8] * B.y)

    NO = me.Point("N_O")
    NO.set_vel(N, 0)
    O = NO.locatenew("O", x * N.x + y * N.y + z * N.z)
    O.set_vel(N, u[0] * A.x + u[1] * A.y + u[2] * A.z)
    Gc = O.locatenew("Gc", P["c_x"] * B.x + P["c_y"] * B.y + P["c_z"] * B.z)
    Gf = O.locatenew("Gf", P["f_x"] * B.x + P["f_y"] * B.y + P["f_z"] * B.z)
    CL = O.locatenew("CL", P["d"] * B.y)
    CR = O.locatenew("CR", -P["d"] * B.y)
    for pt, frame in ((Gc, B), (Gf, B), (CL, B), (CR, B)):
        pt.v2pt_theory(O, N, frame)

    kd = [sm.diff(x) - (u[0] * sm.cos(psi) - u[1] * sm.sin(psi)),
          sm.diff(y) - (u[0] * sm.sin(psi) + u[1] * sm.cos(psi)),
          sm.diff(z) - u[2], sm.diff(phi) - u[3], sm.diff(psi) - u[4], sm.diff(th) - u[5],
          sm.diff(af) - u[6], sm.diff(aL) - u[7], sm.diff(aR) - u[8]]

    Ic = me.inertia(B, P["I_cx"], P["I_cy"], P["I_cz"])
    If = me.inertia(B, P["I_ft"], P["I_ft"], P["I_fa"])
    IwL = me.inertia(B, P["I_wt"], P["I_wa"], P["I_wt"])
    chassis = me.RigidBody("chassis", Gc, B, P["m_c"], (Ic, Gc))
    rotor = me.RigidBody("rotor", Gf, F, P["m_f"], (If, Gf))
    wl = me.RigidBody("wheel_left", CL, WL, P["m_w"], (IwL, CL))
    wr = me.RigidBody("wheel_right", CR, WR, P["m_w"], (IwL, CR))
    bodies = [chassis, rotor, wl, wr]
    g = P["g"]
    loads = [(Gc, -P["m_c"] * g * N.z), (Gf, -P["m_f"] * g * N.z),
             (CL, -P["m_w"] * g * N.z), (CR, -P["m_w"] * g * N.z)]
    kane = me.KanesMethod(N, q_ind=q, u_ind=u, kd_eqs=kd)
    kane.kanes_equations(bodies, loads)
    return dict(P=P, params=p, q=q, u=u, N=N, A=A, R=Rf, B=B, F=F, WL=WL, WR=WR, O=O, CL=CL, CR=CR,
                bodies=bodies, kane=kane, Nframe=N, loads=loads, kd=kd)


def manifold_subs(model):
    """Substitutions that put an expression on the contact manifold (φ = 0, φ̇ = ż = 0)."""
    q, u = model["q"], model["u"]
    return {q[3]: 0, u[2]: 0, u[3]: 0}


def plain_symbols(model):
    """Replace dynamicsymbols by plain symbols (theta, u1..u9) for code generation."""
    q, u = model["q"], model["u"]
    th = sm.Symbol("theta", real=True)
    us = sm.symbols("u1:10", real=True)
    rep = {q[5]: th, **{u[i]: us[i] for i in range(9)}}
    return th, us, rep


def derived_expressions(model):
    """The expressions that are generated: M, f, chassis point Jacobian, energy, momentum."""
    kane = model["kane"]
    subs = manifold_subs(model)
    th, us, rep = plain_symbols(model)
    M = kane.mass_matrix.subs(subs).subs(rep)
    f = kane.forcing.subs(subs).subs(rep)
    A, B, N, O = model["A"], model["B"], model["N"], model["O"]
    u = model["u"]
    # Velocity of a chassis-fixed point p = (px, py, pz): partial velocities w.r.t. u, heading components.
    px, py, pz = sm.symbols("p_x p_y p_z", real=True)
    Pp = O.locatenew("Pp", px * B.x + py * B.y + pz * B.z)
    vP = Pp.v2pt_theory(O, N, B)
    Jp = sm.Matrix([[vP.diff(ui, N, var_in_dcm=False).dot(e) for ui in u] for e in (A.x, A.y, A.z)])
    Jp = Jp.subs(subs).subs(rep)
    # Height of that point above O (world z) and the chassis rotation in the heading frame.
    hP = Pp.pos_from(O).dot(N.z).subs(subs).subs(rep)
    # Energy and momentum (heading-frame components; yaw ψ enters only through A).
    bodies = model["bodies"]
    T = sum(b.kinetic_energy(N) for b in bodies)
    P = model["P"]
    zO = sm.Symbol("z_O", real=True)
    V = P["g"] * sum(b.mass * (b.masscenter.pos_from(O).dot(N.z) + zO) for b in bodies)
    lin = sum((b.linear_momentum(N) for b in bodies), sm.S(0) * A.x)
    # Angular momentum about O; about the world origin add r_O × P (done at run time with x, y).
    HO = sum((b.angular_momentum(O, N) for b in bodies), sm.S(0) * A.x)
    T = T.subs(subs).subs(rep)
    V = V.subs(subs).subs(rep)
    lin_A = [lin.dot(e).subs(subs).subs(rep) for e in (A.x, A.y, A.z)]
    HO_z = HO.dot(N.z).subs(subs).subs(rep)
    return dict(M=M, f=f, Jp=Jp, hP=hP, T=T, V=V, lin=lin_A, HO_z=HO_z, theta=th, u=us,
                p=sm.symbols("p_x p_y p_z", real=True), zO=zO)


# --- rolling fast path: projection onto the independent speeds ---------------------------------
#
# With both wheels rolling (and φ = 0, z = r held) the 9 speeds are u = T ν + (dependent part) with
# ν = (v, Ω, θ̇, ω_f) and v_lat = v_z = φ̇ = 0, ω_L = (v − dΩ)/r − θ̇, ω_R = (v + dΩ)/r − θ̇.  T spans
# the null space of the constraint rows (xL, xR, y, zL, zR of the wheel contact Jacobian), so the
# contact forces drop out of Tᵀ(M u̇ − f − τ) = Tᵀ Jᵀ F = 0 (Kane's nonholonomic equations):
#
#     (Tᵀ M T) ν̇ = Tᵀ (f + τ − M w)
#
# where w holds the Baumgarte-corrected dependent accelerations (v̇_lat = −β s_y,
# ω̇_L = β s_xL / r + …, see plants/multibody.py).  The contact forces then follow from the
# residual ρ = M u̇ − f − τ of the full equations (rows v_lat, v_z, φ̇, ω_L, ω_R).

ROLLING_INDEPENDENT = (0, 4, 5, 6)     # ν = (v, Ω, θ̇, ω_f) among the 9 speeds
ROLLING_DEPENDENT = (1, 7, 8)          # v_lat, ω_L, ω_R (v_z, φ̇ are held at zero)
REACTION_ROWS = (1, 2, 3, 7, 8)        # rows of the residual that give the contact forces
# Arguments of the generated fast-path functions: sin θ, cos θ, the 7 speeds of plants/state.py (in
# the 9-speed names of SPEED_NAMES: u1 v, u2 v_lat, u5 Ω, u6 θ̇, u7 ω_f, u8 ω_L, u9 ω_R) and the motor
# torques; ``nd0..nd3`` are the independent accelerations ν̇ and ``Q0..Q8`` a generalised force.
FAST_SPEEDS = (0, 1, 4, 5, 6, 7, 8)
GENERAL_FREE = (0, 1, 4, 5, 6, 7, 8)   # free speeds of the general path (v_z, φ̇ held at zero)
GENERAL_HELD = (2, 3)                  # held speeds: their rows of M u̇ = f + … give the normal loads


def rolling_basis(P):
    """T (9×4): u = T ν on the rolling manifold, ν = (v, Ω, θ̇, ω_f)."""
    r, d = P["r"], P["d"]
    T = sm.zeros(9, 4)
    T[0, 0] = 1
    T[4, 1] = 1
    T[5, 2] = 1
    T[6, 3] = 1
    # ω_L = (v − dΩ)/r − θ̇,  ω_R = (v + dΩ)/r − θ̇
    T[7, 0], T[7, 1], T[7, 2] = 1 / r, -d / r, -1
    T[8, 0], T[8, 1], T[8, 2] = 1 / r, d / r, -1
    return T


def rolling_symbols():
    """Plain symbols of the fast-path functions (see FAST_SPEEDS)."""
    return dict(st=sm.Symbol("st", real=True), ct=sm.Symbol("ct", real=True),
                tau=sm.symbols("tau_L tau_R tau_f", real=True), nd=sm.symbols("nd0:4", real=True),
                Q=sm.symbols("Q0:9", real=True), beta=sm.Symbol("beta", real=True))


def rolling_expressions(model, ex=None):
    """The rolling fast path (both wheels rolling, no hold) as explicit expressions.

    With u the 9 speeds, T = :func:`rolling_basis`, τ₉ = τ_f e₇ + τ_L e₈ + τ_R e₉ (the motor torques
    are unit generalised forces) and Q a further generalised force (the hull contact):

        s_xL = v − dΩ − r(θ̇ + ω_L),  s_xR = v + dΩ − r(θ̇ + ω_R),  s_y = v_lat      (contact slip)
        w = (v̇_lat, ω̇_L, ω̇_R)_corr = (−β s_y, β s_xL / r, β s_xR / r)           (Baumgarte: J u̇ = −β J u)
        y = f + τ₉ + Q − M_d w                          (M_d: the columns ROLLING_DEPENDENT of M)
        (Tᵀ M T) ν̇ = Tᵀ y                              (Kane's nonholonomic equations)
        u̇ = T ν̇ + w
        ρ = M u̇ − f − τ₉ − Q = Jᵀ F                    (rows REACTION_ROWS carry the contact forces)
        λ_xL = −ρ_ωL / r,  λ_xR = −ρ_ωR / r,  λ_y = ρ_vlat,
        N_L + N_R = ρ_vz,  N_L − N_R = (ρ_φ̇ − r λ_y) / d

    The flywheel row of Tᵀ M T couples only with Ω (a₃₀ = a₃₂ = 0: the rotor's absolute spin is
    ω_f + Ω cos θ), so ω̇_f is eliminated first (Schur complement) and a 3×3 SPD system remains:

        a₁₁' = a₁₁ − a₃₁² / a₃₃,   g₁' = g₁ − (a₃₁ / a₃₃) g₃,   ω̇_f = (g₃ − a₃₁ Ω̇) / a₃₃

    Returns a dict of lists: ``terms`` = (g₀, g₁', g₂) at Q = 0 followed by the lower triangle of the
    3×3 matrix (a₀₀, a₁₀, a₁₁', a₂₀, a₂₁, a₂₂) (9); ``dep`` = (v̇_lat, ω̇_L, ω̇_R, ω̇_f) in terms of
    (v̇, Ω̇, θ̈) = (nd0, nd1, nd2) (4); ``contact`` = (N_L + N_R, N_L − N_R, λ_xL, λ_xR, λ_y, s_xL,
    s_xR, s_y) at Q = 0 in terms of ν̇ = (nd0..nd3) (8); and the parts linear in Q: ``hull_terms``
    (added to g₀, g₁', g₂ and to ω̇_f, 4) and ``hull_contact`` (added to the first five of ``contact``).
    θ enters through ``st``, ``ct``.
    """
    ex = derived_expressions(model) if ex is None else ex
    sy = rolling_symbols()
    M, f, u = ex["M"], ex["f"], ex["u"]
    P = model["P"]
    r, d = P["r"], P["d"]
    beta = sy["beta"]
    tL, tR, tF = sy["tau"]
    Qv = sm.Matrix(sy["Q"])
    T = rolling_basis(P)
    s_xL = u[0] - d * u[4] - r * u[5] - r * u[7]
    s_xR = u[0] + d * u[4] - r * u[5] - r * u[8]
    s_y = u[1]
    w = sm.Matrix([-beta * s_y, beta * s_xL / r, beta * s_xR / r])
    tau9 = sm.Matrix([0, 0, 0, 0, 0, 0, tF, tL, tR])
    y = f + tau9 - M[:, list(ROLLING_DEPENDENT)] * w
    Mr = T.T * M * T
    g = T.T * y
    gQ = T.T * Qv
    if sm.simplify(Mr[3, 0]) != 0 or sm.simplify(Mr[3, 2]) != 0:
        raise RuntimeError("rolling mass matrix: the flywheel row is expected to couple with Ω only")
    ratio = sm.cancel(Mr[3, 1] / Mr[3, 3])
    nd = sy["nd"]
    # Schur complement of the flywheel row.
    A3 = [Mr[0, 0], Mr[1, 0], Mr[1, 1] - ratio * Mr[3, 1], Mr[2, 0], Mr[2, 1], Mr[2, 2]]
    g3 = [g[0], g[1] - ratio * g[3], g[2]]
    wf_dot = (g[3] - Mr[3, 1] * nd[1]) / Mr[3, 3]
    ud = T * sm.Matrix(nd)
    for k, i in enumerate(ROLLING_DEPENDENT):
        ud[i] += w[k]

    def forces(rho):
        rl, rz, rp, rL, rR = rho
        ly = rl
        return [rz, (rp - r * ly) / d, -rL / r, -rR / r, ly]
    rho = M * ud - f - tau9
    trig = {sm.sin(ex["theta"]): sy["st"], sm.cos(ex["theta"]): sy["ct"]}
    sub = lambda e: sm.sympify(e).subs(trig)   # noqa: E731
    return dict(
        terms=[sub(e) for e in g3 + A3],
        dep=[sub(ud[i]) for i in ROLLING_DEPENDENT] + [sub(wf_dot)],
        contact=[sub(e) for e in forces([rho[k] for k in REACTION_ROWS])] + [s_xL, s_xR, s_y],
        hull_terms=[sub(e) for e in (gQ[0], gQ[1] - ratio * gQ[3], gQ[2], gQ[3] / Mr[3, 3])],
        hull_contact=forces([-Qv[k] for k in REACTION_ROWS]),
        T=T, symbols=sy)


class _Hoister:
    """Rewrites state-and-parameter expressions as Σ (state monomial) · κ(parameters).

    Each expression is expanded as a polynomial in the state symbols, reduced modulo
    sin²θ + cos²θ − 1 (normal form: powers of cos θ, at most one sin θ), and every distinct
    parameter coefficient (up to sign) becomes a symbol κ_j.  The κ_j are evaluated once per plant
    model (``rolling_coefficients``); the per-evaluation code is only the state polynomial.
    """

    def __init__(self, state_syms, st, ct, prefix="k"):
        self.X = list(state_syms)
        self.prefix = prefix
        self.st, self.ct = st, ct
        self.defs = []          # (κ symbol, coefficient expression)
        self._index = {}

    def kappa(self, c):
        c = sm.expand(c)
        if c.is_Number:
            return c
        if c.free_symbols & set(self.X) or c.has(sm.sin, sm.cos):
            raise RuntimeError(f"coefficient {c} is not parameter-only")
        if c in self._index:
            return self._index[c]
        neg = sm.expand(-c)
        if neg in self._index:
            return -self._index[neg]
        k = sm.Symbol(f"{self.prefix}{len(self.defs)}", real=True)
        self._index[c] = k
        self.defs.append((k, c))
        return k

    def __call__(self, e):
        e = sm.expand(sm.sympify(e))
        if e == 0:
            return sm.S(0)
        X = self.X
        _, rem = sm.reduced(e, [self.st**2 + self.ct**2 - 1], *X)
        by_q, by_k = {}, {}
        for mon, co in sm.Poly(rem, *X).terms():
            trig = self.st**mon[0] * self.ct**mon[1]
            q = sm.Mul(*[x**k for x, k in zip(X[2:], mon[2:])])
            k = self.kappa(co)
            if trig == 1 and not k.is_Number:
                # κ · q terms with a shared κ: κ (q₁ ± q₂ …) saves multiplications.
                sign, ks = (-1, -k) if k.could_extract_minus_sign() else (1, k)
                by_k.setdefault(ks, []).append(sign * q)
            else:
                by_q.setdefault(q, []).append(k * trig)
        # Group the rest by the non-trigonometric monomial, q · (Σ κ · trig), and monomials that share
        # the same inner polynomial (up to sign) as (q₁ ± q₂) · P.
        by_inner = {}
        for q, ts in by_q.items():
            inner = sm.Add(*ts)
            if inner.could_extract_minus_sign():
                inner, q = -inner, -q
            by_inner.setdefault(inner, []).append(q)
        out = [ks * sm.Add(*qs) for ks, qs in by_k.items()]
        out += [sm.Add(*qs) * inner for inner, qs in by_inner.items()]
        return sm.Add(*out)


def rolling_fast_functions(model, ex=None):
    """Hoisted fast-path expressions: dict name -> (argument names, expressions), and the κ definitions."""
    rx = rolling_expressions(model, ex)
    sy = rx["symbols"]
    u = sm.symbols("u1:10", real=True)
    speeds = [u[i] for i in FAST_SPEEDS]
    X = [sy["st"], sy["ct"], *speeds, *sy["tau"], *sy["nd"], *sy["Q"]]
    h = _Hoister(X, sy["st"], sy["ct"])
    base = ["st", "ct"] + [str(s) for s in speeds] + [str(t) for t in sy["tau"]]
    nd = [str(s) for s in sy["nd"]]
    Q = [str(s) for s in sy["Q"]]
    funcs = {
        "rolling_terms": (base, [h(e) for e in rx["terms"]]),
        "rolling_dependent": (base + nd[:3], [h(e) for e in rx["dep"]]),
        "rolling_contact": (base + nd, [h(e) for e in rx["contact"]]),
        "rolling_hull_terms": (["st", "ct"] + Q, [h(e) for e in rx["hull_terms"]]),
        "rolling_hull_contact": (Q, [h(e) for e in rx["hull_contact"]]),
    }
    return funcs, h.defs


def general_fast_functions(model, ex=None):
    """Hoisted general-path expressions (any contact mode): dict name -> (arguments, expressions), κ_g.

    On the wheel manifold (v_z = φ̇ = 0, speeds u3 = u4 = 0) the general path needs the rows of M
    for the 7 free speeds F = (v, v_lat, Ω, θ̇, ω_f, ω_L, ω_R) and the 2 held ones C = (v_z, φ̇), and
    f.  Of M[F, F] (lower triangle; M is symmetric) and M[C, F], the nonzero entries that do not
    depend on θ come from ``general_mass_constant(g)`` (once per model) and the others from
    ``general_mass(st, ct, g)``, at the (row, column) pairs listed in ``GENERAL_MASS_CONSTANT`` and
    ``GENERAL_MASS_VARYING`` (indices into the 9 speeds); ``general_forcing`` gives the 9 entries of f.
    All are polynomials in sin θ, cos θ and the 7 free speeds with parameter-only coefficients κ_g
    (``general_coefficients``, evaluated once per plant model), like the rolling fast path.  Returns
    (functions, κ_g definitions, the two index tables).
    """
    ex = derived_expressions(model) if ex is None else ex
    st, ct = sm.Symbol("st", real=True), sm.Symbol("ct", real=True)
    u = ex["u"]
    free = [u[i] for i in GENERAL_FREE]
    held = {u[i]: 0 for i in GENERAL_HELD}
    trig = {sm.sin(ex["theta"]): st, sm.cos(ex["theta"]): ct}
    sub = lambda e: sm.sympify(e).subs(held).subs(trig)   # noqa: E731
    h = _Hoister([st, ct, *free], st, ct, prefix="g")
    M, f = ex["M"], ex["f"]
    pairs = [(GENERAL_FREE[i], GENERAL_FREE[j]) for i in range(7) for j in range(i + 1)]
    pairs += [(c, j) for c in GENERAL_HELD for j in GENERAL_FREE]
    const, vary = [], []
    for rc in pairs:
        e = h(sub(M[rc]))
        if e != 0:
            (vary if e.free_symbols & {st, ct} else const).append((rc, e))
    args = ["st", "ct"] + [str(s) for s in free]
    funcs = {
        "general_mass_constant": ([], [e for _, e in const]),
        "general_mass": (["st", "ct"], [e for _, e in vary]),
        "general_forcing": (args, [h(sub(e)) for e in f]),
    }
    entries = {"GENERAL_MASS_CONSTANT": tuple(rc for rc, _ in const), "GENERAL_MASS_VARYING": tuple(rc for rc, _ in vary)}
    return funcs, h.defs, entries


# --- code generation --------------------------------------------------------------------------

_HEADER = '''"""GENERATED by ``python -m plants.derive`` from sympy.physics.mechanics (Kane's method). Do not edit.

Functions take the pitch ``theta``, the 9 unconstrained speeds ``u1..u9`` (see plants/derive.py),
the parameter vector ``p`` (order PARAM_NAMES) and a backend ``B`` providing ``sin``, ``cos``
(numpy or casadi).  They return flat lists of entries: on numpy the entries broadcast over a
leading trial axis; on casadi they are SX/MX scalars.
"""
PARAM_NAMES = {params!r}
SPEED_NAMES = {speeds!r}
# Rolling fast path: independent speeds ν, dependent speeds and the residual rows giving the contact
# forces (indices into the 9 speeds); rolling_* functions use u = T ν, see plants/derive.py.
ROLLING_INDEPENDENT = {rind!r}
ROLLING_DEPENDENT = {rdep!r}
REACTION_ROWS = {rrows!r}
FAST_SPEEDS = {fast!r}

'''


def _emit(name, args, exprs, pnames):
    exprs = [sm.sympify(e) for e in exprs]
    repl, red = sm.cse(exprs, symbols=sm.numbered_symbols("t"), optimizations="basic")
    printer = _Printer()
    lines = [f"def {name}({', '.join(args)}, p, B):"]
    lines.append("    sin, cos = B.sin, B.cos")
    for i, n in enumerate(pnames):
        lines.append(f"    {n} = p[{i}]")
    for sym, e in repl:
        lines.append(f"    {sym} = {printer.doprint(e)}")
    lines.append("    return [" + ", ".join(printer.doprint(e) for e in red) + "]")
    return "\n".join(lines) + "\n\n\n"


def _emit_coefficients(kdefs, pnames, name="rolling_coefficients", args="p, beta", count="N_COEFFICIENTS",
                       what="rolling_*"):
    """``rolling_coefficients(p, beta)`` (or ``name(args)``): the κ_j of :class:`_Hoister`, parameters only."""
    repl, red = sm.cse([c for _, c in kdefs], symbols=sm.numbered_symbols("c"), optimizations="basic")
    printer = _Printer()
    used = set().union(*(sm.sympify(e).free_symbols for _, e in repl), *(e.free_symbols for e in red))
    lines = [f"def {name}({args}):",
             f'    """κ (list of {count}): parameter-only coefficients of the {what} functions."""']
    for i, n in enumerate(pnames):
        if sm.Symbol(n, real=True) in used:
            lines.append(f"    {n} = p[{i}]")
    for sym, e in repl:
        lines.append(f"    {sym} = {printer.doprint(e)}")
    lines.append("    return [" + ", ".join(printer.doprint(e) for e in red) + "]")
    return f"{count} = {len(kdefs)}\n\n\n" + "\n".join(lines) + "\n\n\n"


def _emit_fast(name, args, exprs, prefix="k"):
    """A fast-path function of the state arguments and the coefficient list ``k`` (symbols ``prefix``j)."""
    repl, red = sm.cse(exprs, symbols=sm.numbered_symbols("t"), optimizations="basic")
    printer = _Printer()
    used = set().union(*(sm.sympify(e).free_symbols for _, e in repl), *(sm.sympify(e).free_symbols for e in red))
    np_ = len(prefix)
    ks = sorted((s for s in used if s.name.startswith(prefix) and s.name[np_:].isdigit()),
                key=lambda s: int(s.name[np_:]))
    lines = [f"def {name}({', '.join([*args, prefix])}):"]
    for ksym in ks:
        lines.append(f"    {ksym.name} = {prefix}[{ksym.name[np_:]}]")
    for sym, e in repl:
        lines.append(f"    {sym} = {printer.doprint(e)}")
    lines.append("    return [" + ", ".join(printer.doprint(e) for e in red) + "]")
    return "\n".join(lines) + "\n\n\n"


class _Printer(PythonCodePrinter):
    def _print_Function(self, e):
        return f"{e.func.__name__}({', '.join(self._print(a) for a in e.args)})"

    def _print_sin(self, e):
        return f"sin({self._print(e.args[0])})"

    def _print_cos(self, e):
        return f"cos({self._print(e.args[0])})"

    def _print_Mul(self, e):
        # A square is printed as "(b)*(b)"; in a denominator the base printer would emit
        # "a/(b)*(b)" (= a), so such products are printed here with explicit parentheses.
        sq = [f for f in e.args if isinstance(f, sm.Pow) and f.exp == -2]
        if not sq:
            return super()._print_Mul(e)
        rest = sm.Mul(*[f for f in e.args if f not in sq])
        den = "*".join(f"({self._print(f.base)})*({self._print(f.base)})" for f in sq)
        return f"({self._print(rest)})/({den})"

    def _print_Pow(self, e, rational=False):
        b, ex = e.args
        if ex == 2:
            return f"({self._print(b)})*({self._print(b)})"
        if ex == -1:
            return f"1/({self._print(b)})"
        return f"({self._print(b)})**({self._print(ex)})"


def generate(path: Path | None = None, model=None, ex=None) -> str:
    """The source of plants/generated/dynamics.py (written to ``path`` if given).

    ``model`` / ``ex``: a :func:`build_model` result and its :func:`derived_expressions`, to reuse.
    """
    model = build_model() if model is None else model
    ex = derived_expressions(model) if ex is None else ex
    th, us = ex["theta"], ex["u"]
    pn = list(PARAM_NAMES)
    ua = ["theta"] + [str(s) for s in us]
    src = _HEADER.format(params=PARAM_NAMES, speeds=SPEED_NAMES, rind=ROLLING_INDEPENDENT,
                         rdep=ROLLING_DEPENDENT, rrows=REACTION_ROWS, fast=FAST_SPEEDS)
    src += _emit("mass_matrix", ["theta"], list(ex["M"]), pn)
    src += _emit("forcing", ua, list(ex["f"]), pn)
    src += _emit("point_jacobian", ["theta", "p_x", "p_y", "p_z"], list(ex["Jp"]), pn)
    src += _emit("point_height", ["theta", "p_x", "p_y", "p_z"], [ex["hP"]], pn)
    # Hull contact on the wheel manifold (v_z = φ̇ = 0): a point's heading-frame velocity J_p u and the
    # generalised force J_pᵀ F of a force F (heading-frame components) applied there.
    Jp = ex["Jp"]
    held = {us[i]: 0 for i in GENERAL_HELD}
    Fsym = sm.symbols("F_x F_y F_z", real=True)
    src += _emit("point_velocity", ["theta", "p_x", "p_y", "p_z"] + [str(us[i]) for i in GENERAL_FREE],
                 [sm.trigsimp(e) for e in (Jp * sm.Matrix(us)).subs(held)], pn)
    src += _emit("point_generalised_force", ["theta", "p_x", "p_y", "p_z"] + [str(f) for f in Fsym],
                 [sm.trigsimp(e) for e in Jp.T * sm.Matrix(Fsym)], pn)
    src += _emit("energy", ua + ["z_O"], [ex["T"], ex["V"]], pn)
    src += _emit("momentum", ua, ex["lin"] + [ex["HO_z"]], pn)
    # Rolling fast path: parameter-only coefficients κ, then polynomials in the state and κ.
    funcs, kdefs = rolling_fast_functions(model, ex)
    src += _emit_coefficients(kdefs, pn)
    for name, (args, exprs) in funcs.items():
        src += _emit_fast(name, args, exprs)
    # General path: the same hoisting for M (rows F, C) and f on the wheel manifold.
    gfuncs, gdefs, gentries = general_fast_functions(model, ex)
    src += _emit_coefficients(gdefs, pn, name="general_coefficients", args="p", count="N_GENERAL_COEFFICIENTS",
                              what="general_*")
    for name, rcs in gentries.items():
        src += f"{name} = {rcs!r}\n"
    src += "\n\n"
    for name, (args, exprs) in gfuncs.items():
        src += _emit_fast(name, args, exprs, prefix="g")
    if path is not None:
        path.write_text(src)
    return src


if __name__ == "__main__":
    out = Path(__file__).with_name("generated") / "dynamics.py"
    generate(out)
    print(f"wrote {out}", file=sys.stderr)
