"""The generated dynamics (plants/generated/dynamics.py) against a fresh sympy derivation.

* the source is exactly what ``plants.derive.generate`` writes from a new derivation;
* every generated function equals the sympy expression it was printed from, at random states,
  torques and parameters (this checks the printer and the κ hoisting, not only the text);
* the rolling fast path equals an independent KanesMethod built with the nonholonomic rolling
  constraints (u_ind = v, Ω, θ̇, ω_f; u_dep = v_lat, ω_L, ω_R; contact points from the wheel
  kinematics, not from the Jacobian of plants/derive.py);
* rolling does no work: on the rolling manifold dE/dt equals the motor power τ·ω exactly.

The derivation takes ~10 s and is shared by the tests of this module.
"""
from pathlib import Path

import numpy as np
import pytest
import sympy as sm
import sympy.physics.mechanics as me

from plants import derive
from plants import state as S
from plants.generated import dynamics as dyn
from plants.multibody import NUMPY, PlantModel, energy, plant_parameters, rhs_rolling, rolling_state

P_REF = plant_parameters("reference")
BETA = 40.0


@pytest.fixture(scope="module")
def derived():
    model = derive.build_model()
    ex = derive.derived_expressions(model)
    return model, ex


def _random_params(rng, n):
    """(n, NP): the reference parameters each scaled by U(0.7, 1.3) (signs kept)."""
    return P_REF[None, :] * rng.uniform(0.7, 1.3, size=(n, len(P_REF)))


def test_generated_source_is_reproduced_by_a_fresh_derivation(derived):
    model, ex = derived
    src = derive.generate(model=model, ex=ex)
    on_disk = (Path(dyn.__file__)).read_text()
    assert src == on_disk, "plants/generated/dynamics.py is stale: run python -m plants.derive"


def test_mass_matrix_and_forcing_equal_the_sympy_expressions(derived):
    model, ex = derived
    rng = np.random.default_rng(3)
    th, u = ex["theta"], ex["u"]
    params = model["params"]
    fM = sm.lambdify([th, u, params], ex["M"], "numpy")
    ff = sm.lambdify([th, u, params], ex["f"], "numpy")
    for _ in range(5):
        p = _random_params(rng, 1)[0]
        theta = rng.uniform(-np.pi, np.pi)
        uu = rng.normal(0, 3, size=9)
        uu[[2, 3]] = 0.0                              # v_z = φ̇ = 0 on the contact manifold
        uu[6] = rng.uniform(-1200, 1200)
        M_ref = np.array(fM(theta, uu, p), dtype=float)
        f_ref = np.array(ff(theta, uu, p), dtype=float).ravel()
        M_gen = np.array([float(e) for e in dyn.mass_matrix(theta, p, NUMPY)]).reshape(9, 9)
        f_gen = np.array([float(e) for e in dyn.forcing(theta, *uu, p, NUMPY)])
        np.testing.assert_allclose(M_gen, M_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f_gen, f_ref, rtol=1e-11, atol=1e-9)
        # M is symmetric positive definite (a mass matrix).
        np.testing.assert_allclose(M_gen, M_gen.T, atol=1e-14)
        assert np.linalg.eigvalsh(M_gen).min() > 0


def test_rolling_functions_equal_the_unhoisted_expressions(derived):
    """Generated rolling_* (polynomials in κ) against the sympy expressions before hoisting."""
    model, ex = derived
    rx = derive.rolling_expressions(model, ex)
    sy = rx["symbols"]
    u = sm.symbols("u1:10", real=True)
    speeds = [u[i] for i in derive.FAST_SPEEDS]
    args = [sy["st"], sy["ct"], *speeds, *sy["tau"], *sy["nd"], *sy["Q"], sy["beta"], *model["params"]]
    lam = {k: sm.lambdify(args, rx[k], "numpy") for k in ("terms", "dep", "contact", "hull_terms", "hull_contact")}
    rng = np.random.default_rng(4)
    for _ in range(5):
        p = _random_params(rng, 1)[0]
        theta = rng.uniform(-np.pi, np.pi)
        st, ct = np.sin(theta), np.cos(theta)
        sp = rng.normal(0, 3, size=7)
        sp[4] = rng.uniform(-1200, 1200)
        tau = rng.normal(0, 1, size=3)
        nd = rng.normal(0, 10, size=4)
        Q = rng.normal(0, 20, size=9)
        beta = rng.uniform(1, 100)
        vals = [st, ct, *sp, *tau, *nd, *Q, beta, *p]
        k = dyn.rolling_coefficients(p, beta)
        assert len(k) == dyn.N_COEFFICIENTS
        got = {
            "terms": dyn.rolling_terms(st, ct, *sp, *tau, k),
            "dep": dyn.rolling_dependent(st, ct, *sp, *tau, *nd[:3], k),
            "contact": dyn.rolling_contact(st, ct, *sp, *tau, *nd, k),
            "hull_terms": dyn.rolling_hull_terms(st, ct, *Q, k),
            "hull_contact": dyn.rolling_hull_contact(*Q, k),
        }
        for name, g in got.items():
            ref = np.array(lam[name](*vals), dtype=float).ravel()
            np.testing.assert_allclose(np.array(g, dtype=float), ref, rtol=1e-10, atol=1e-8, err_msg=name)


def test_general_functions_equal_the_unhoisted_expressions(derived):
    """Generated general_* (M's rows F and C, f; polynomials in κ_g) and the hull point functions
    against the sympy M, f and point Jacobian before hoisting, on the manifold v_z = φ̇ = 0."""
    model, ex = derived
    th, u = ex["theta"], ex["u"]
    params = model["params"]
    fM = sm.lambdify([th, u, params], ex["M"], "numpy")
    ff = sm.lambdify([th, u, params], ex["f"], "numpy")
    pxyz = sm.symbols("p_x p_y p_z", real=True)
    fJ = sm.lambdify([th, *pxyz, params], ex["Jp"], "numpy")
    free, held = list(derive.GENERAL_FREE), list(derive.GENERAL_HELD)
    rng = np.random.default_rng(5)
    for _ in range(5):
        p = _random_params(rng, 1)[0]
        theta = rng.uniform(-np.pi, np.pi)
        uu = rng.normal(0, 3, size=9)
        uu[held] = 0.0
        uu[6] = rng.uniform(-1200, 1200)
        M_ref = np.array(fM(theta, uu, p), dtype=float)
        g = dyn.general_coefficients(p)
        assert len(g) == dyn.N_GENERAL_COEFFICIENTS
        M_gen = np.zeros((9, 9))
        for (r, c), e in zip(dyn.GENERAL_MASS_CONSTANT + dyn.GENERAL_MASS_VARYING,
                             dyn.general_mass_constant(g) + dyn.general_mass(np.sin(theta), np.cos(theta), g)):
            M_gen[r, c] = e
        # Every nonzero entry of the lower triangle of M[F, F] and of M[C, F] is listed exactly once.
        want = np.zeros((9, 9), dtype=bool)
        want[np.ix_(free, free)] = np.tril(np.ones((7, 7), dtype=bool))
        want[np.ix_(held, free)] = True
        listed = dyn.GENERAL_MASS_CONSTANT + dyn.GENERAL_MASS_VARYING
        assert len(set(listed)) == len(listed)
        np.testing.assert_allclose(M_gen[want], M_ref[want], rtol=1e-12, atol=1e-12)
        assert all(want[rc] for rc in listed)
        f_gen = np.array(dyn.general_forcing(np.sin(theta), np.cos(theta), *uu[free], g), dtype=float)
        np.testing.assert_allclose(f_gen, np.array(ff(theta, uu, p), dtype=float).ravel(), rtol=1e-11, atol=1e-9)
        c = rng.normal(0, 0.1, size=3)
        J = np.array(fJ(theta, *c, p), dtype=float)
        F = rng.normal(0, 50, size=3)
        np.testing.assert_allclose(np.array(dyn.point_velocity(theta, *c, *uu[free], p, NUMPY), dtype=float), J @ uu,
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.array(dyn.point_generalised_force(theta, *c, *F, p, NUMPY), dtype=float), J.T @ F,
                                   rtol=1e-12, atol=1e-12)


def _nonholonomic_kane():
    """Rolling vehicle built directly with nonholonomic constraints (no roll/height freedom)."""
    p = sm.symbols(derive.PARAM_NAMES, real=True)
    P = dict(zip(derive.PARAM_NAMES, p))
    x, y, psi, th, af, aL, aR = me.dynamicsymbols("x y psi theta alpha_f alpha_L alpha_R")
    v, W, thd, wf, vl, wL, wR = me.dynamicsymbols("v Omega thetadot omega_f v_lat omega_L omega_R")
    tL, tR, tF = sm.symbols("tau_L tau_R tau_f", real=True)
    N = me.ReferenceFrame("N")
    A = N.orientnew("A", "Axis", (psi, N.z))
    B = A.orientnew("B", "Axis", (th, A.y))
    F = B.orientnew("F", "Axis", (af, B.z))
    WL = B.orientnew("WL", "Axis", (aL, B.y))
    WR = B.orientnew("WR", "Axis", (aR, B.y))
    A.set_ang_vel(N, W * N.z)
    B.set_ang_vel(A, thd * A.y)
    F.set_ang_vel(B, wf * B.z)
    WL.set_ang_vel(B, wL * B.y)
    WR.set_ang_vel(B, wR * B.y)
    O = me.Point("O")
    O.set_vel(N, v * A.x + vl * A.y)
    Gc = O.locatenew("Gc", P["c_x"] * B.x + P["c_y"] * B.y + P["c_z"] * B.z)
    Gf = O.locatenew("Gf", P["f_x"] * B.x + P["f_y"] * B.y + P["f_z"] * B.z)
    CL = O.locatenew("CL", P["d"] * B.y)
    CR = O.locatenew("CR", -P["d"] * B.y)
    for pt in (Gc, Gf, CL, CR):
        pt.v2pt_theory(O, N, B)
    # The wheel material points touching the floor, r below each wheel centre: they do not slip.
    KL = CL.locatenew("KL", -P["r"] * N.z)
    KR = CR.locatenew("KR", -P["r"] * N.z)
    KL.v2pt_theory(CL, N, WL)
    KR.v2pt_theory(CR, N, WR)
    cons = [KL.vel(N).dot(A.x), KR.vel(N).dot(A.x), KL.vel(N).dot(A.y)]
    kd = [x.diff() - (v * sm.cos(psi) - vl * sm.sin(psi)), y.diff() - (v * sm.sin(psi) + vl * sm.cos(psi)),
          psi.diff() - W, th.diff() - thd, af.diff() - wf, aL.diff() - wL, aR.diff() - wR]
    Ic = me.inertia(B, P["I_cx"], P["I_cy"], P["I_cz"])
    If = me.inertia(B, P["I_ft"], P["I_ft"], P["I_fa"])
    Iw = me.inertia(B, P["I_wt"], P["I_wa"], P["I_wt"])
    bodies = [me.RigidBody("chassis", Gc, B, P["m_c"], (Ic, Gc)), me.RigidBody("rotor", Gf, F, P["m_f"], (If, Gf)),
              me.RigidBody("wl", CL, WL, P["m_w"], (Iw, CL)), me.RigidBody("wr", CR, WR, P["m_w"], (Iw, CR))]
    g = P["g"]
    # Motor torques act on the rotor/wheel and, reversed, on the chassis.
    loads = [(Gc, -P["m_c"] * g * N.z), (Gf, -P["m_f"] * g * N.z), (CL, -P["m_w"] * g * N.z),
             (CR, -P["m_w"] * g * N.z), (WL, tL * B.y), (WR, tR * B.y), (F, tF * B.z),
             (B, -(tL + tR) * B.y - tF * B.z)]
    kane = me.KanesMethod(N, q_ind=[x, y, psi, th, af, aL, aR], u_ind=[v, W, thd, wf], kd_eqs=kd,
                          u_dependent=[vl, wL, wR], velocity_constraints=cons)
    kane.kanes_equations(bodies, loads)
    ths, psis = sm.symbols("theta psi", real=True)
    us = sm.symbols("s0:7", real=True)
    rep = {th: ths, psi: psis, **dict(zip((v, W, thd, wf, vl, wL, wR), us))}
    M = kane.mass_matrix.subs(rep)
    f = kane.forcing.subs(rep)
    return sm.lambdify([ths, psis, us, (tL, tR, tF), p], [M, f], "numpy")


def test_fast_path_equals_a_nonholonomic_kane_model():
    """ẋ of the fast path (batched, per-trial parameters) = M⁻¹ f of the constrained Kane model."""
    fn = _nonholonomic_kane()
    rng = np.random.default_rng(5)
    n = 8
    p = _random_params(rng, n)
    base = PlantModel.from_vehicle("reference", n)
    model = PlantModel(p=p, mu=base.mu, tau_max=base.tau_max * 100, speed_max=base.speed_max * 100,
                       corners=base.corners, contact=base.contact)
    X = np.stack([rolling_state(p[i], theta=rng.uniform(-0.6, 0.6), theta_dot=rng.normal(0, 2),
                                yaw_rate=rng.normal(0, 4), forward_speed=rng.normal(0, 0.5),
                                flywheel_speed=rng.uniform(-1200, 1200), yaw=rng.uniform(-3, 3)) for i in range(n)])
    U = rng.normal(0, 0.5, size=(n, 3))
    xd, _ = rhs_rolling(X, U, model)
    order = [S.V, S.YAW_RATE, S.THETA_DOT, S.FW_SPEED, S.VLAT, S.WL_SPEED, S.WR_SPEED]
    for i in range(n):
        M, f = fn(X[i, S.THETA], X[i, S.YAW], X[i, order], U[i], p[i])
        ref = np.linalg.solve(np.array(M, dtype=float), np.array(f, dtype=float).ravel())
        np.testing.assert_allclose(xd[i, order], ref, rtol=1e-9, atol=1e-9)
    # The Kane equations do not depend on the heading (ψ enters only through the kinematics).
    M0, f0 = fn(X[0, S.THETA], 0.0, X[0, order], U[0], p[0])
    M1, f1 = fn(X[0, S.THETA], 2.0, X[0, order], U[0], p[0])
    np.testing.assert_allclose(np.array(M0, float), np.array(M1, float), atol=1e-12)
    np.testing.assert_allclose(np.array(f0, float), np.array(f1, float), atol=1e-10)


def test_rolling_does_no_work_energy_rate_is_motor_power():
    """On the rolling manifold dE/dt (central difference along ẋ) = τ_L ω_L + τ_R ω_R + τ_f ω_f."""
    rng = np.random.default_rng(6)
    n = 6
    model = PlantModel.from_vehicle("reference", n)
    model = PlantModel(p=model.p, mu=model.mu, tau_max=model.tau_max * 100, speed_max=model.speed_max * 100,
                       corners=model.corners, contact=model.contact)
    X = np.stack([rolling_state(model.p[0], theta=rng.uniform(-0.5, 0.5), theta_dot=rng.normal(0, 1),
                                yaw_rate=rng.normal(0, 3), forward_speed=rng.normal(0, 0.3),
                                flywheel_speed=rng.uniform(-900, 900)) for _ in range(n)])
    U = rng.normal(0, 0.5, size=(n, 3))
    xd, aux = rhs_rolling(X, U, model)
    h = 1e-6
    Ep = sum(energy(X + h * xd, model.p))
    Em = sum(energy(X - h * xd, model.p))
    dE = (Ep - Em) / (2 * h)
    power = np.sum(aux.tau * X[:, [S.WL_SPEED, S.WR_SPEED, S.FW_SPEED]], axis=1)
    scale = np.abs(power) + 1.0
    assert np.max(np.abs(dE - power) / scale) < 1e-6
    assert np.max(np.abs(power)) > 1.0           # the torques really do work
