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
M by projection onto the 4 independent speeds; tests/test_derive.py checks it against a
KanesMethod with the nonholonomic rolling constraints.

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


def rolling_expressions(model, ex=None):
    """Expressions of the rolling fast path (all functions of θ and the parameters only).

    ``Mr`` = Tᵀ M T (4×4, reduced mass matrix); ``MT_rows`` = rows ``REACTION_ROWS`` of M T (5×4);
    ``Md`` = columns ``ROLLING_DEPENDENT`` of M (9×3), for the Baumgarte term M w.
    """
    ex = derived_expressions(model) if ex is None else ex
    M = ex["M"]
    T = rolling_basis(model["P"])
    MT = M * T
    return dict(T=T, Mr=T.T * MT, MT_rows=MT[list(REACTION_ROWS), :], Md=M[:, list(ROLLING_DEPENDENT)],
                theta=ex["theta"])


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


def generate(path: Path | None = None) -> str:
    model = build_model()
    ex = derived_expressions(model)
    th, us = ex["theta"], ex["u"]
    pn = list(PARAM_NAMES)
    ua = ["theta"] + [str(s) for s in us]
    src = _HEADER.format(params=PARAM_NAMES, speeds=SPEED_NAMES, rind=ROLLING_INDEPENDENT,
                         rdep=ROLLING_DEPENDENT, rrows=REACTION_ROWS)
    src += _emit("mass_matrix", ["theta"], list(ex["M"]), pn)
    src += _emit("forcing", ua, list(ex["f"]), pn)
    src += _emit("point_jacobian", ["theta", "p_x", "p_y", "p_z"], list(ex["Jp"]), pn)
    src += _emit("point_height", ["theta", "p_x", "p_y", "p_z"], [ex["hP"]], pn)
    src += _emit("energy", ua + ["z_O"], [ex["T"], ex["V"]], pn)
    src += _emit("momentum", ua, ex["lin"] + [ex["HO_z"]], pn)
    # Rolling fast path (row-major flat lists).
    rx = rolling_expressions(model, ex)
    src += _emit("rolling_mass_matrix", ["theta"], list(rx["Mr"]), pn)
    src += _emit("rolling_reaction_matrix", ["theta"], list(rx["MT_rows"]), pn)
    src += _emit("dependent_mass_columns", ["theta"], list(rx["Md"]), pn)
    # Only used (and thus only generated) speeds appear; u3, u4 are substituted to 0 already.
    if path is not None:
        path.write_text(src)
    return src


if __name__ == "__main__":
    out = Path(__file__).with_name("generated") / "dynamics.py"
    generate(out)
    print(f"wrote {out}", file=sys.stderr)
