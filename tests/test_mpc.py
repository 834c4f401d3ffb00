"""Linear MPC (controllers/mpc.py) against independent answers.

* No constraint active: the first move equals python-control's dlqr gain applied to the state,
  for both formulations (tight OSQP tolerances), and the terminal weight is the DARE solution.
* Sparse = condensed at a constrained state; pure ``solve_mpc`` = stateful ``LinearMpc``; an
  operating-point update in place = a controller built from scratch at that point.
* With constraints, in closed loop on the linear model: the solver's own move never exceeds the
  torque limits by more than the solver tolerance, the predicted and realised wheel speeds stay
  inside their hard bound.
* Infeasible (contradictory hard bounds), iteration cap and time limit: reported with their OSQP
  status, saturated LQR takes over, counted in ``stats``, logged at WARNING.
* Settings: a malformed ``[mpc]`` table names the field and the value.

The nonlinear-plant checks (never beyond the limits on plants.multibody.Plant, and the start that
saturated LQR cannot recover from) are in test_mpc_nonlinear below, kept short.
"""
from __future__ import annotations

import logging

import control as ct
import numpy as np
import pytest
import scipy.linalg

from controllers import mpc as M
from plants.linearise import linearise, operating_point

VEH = "reference"
BRYSON = (1.0, 0.1, 0.5, 1.0, 1.0, 100.0)   # s m, θ rad, v m/s, θ̇ rad/s, Ω rad/s, ω_f rad/s
TIGHT = dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, adaptive_rho=1,
             check_termination=5)
FORMS = list(M.Formulation)


@pytest.fixture(scope="module")
def lin():
    return linearise(VEH, None, delay_samples=0)


@pytest.fixture(scope="module")
def model(lin):
    return M.DiscreteLinearModel.from_linearisation(lin)


def settings(formulation=None, **osqp):
    """The production defaults (formulation, OSQP settings) unless overridden."""
    kw = {} if formulation is None else {"formulation": formulation}
    return M.MpcSettings(horizon=30, bryson_state_max=BRYSON, osqp=osqp, **kw)


def tilted(model, theta=0.0, theta_dot=0.0, v=0.0):
    x = model.x_eq.copy()
    x[model.state_index("theta")] = theta
    x[model.state_index("theta_dot")] = theta_dot
    x[model.state_index("v")] = v
    return x


def step_linear(model, x, u):
    return model.x_eq + model.A @ (x - model.x_eq) + model.B @ (u - model.u_eq)


# --- unconstrained = LQR --------------------------------------------------------------------

@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.value)
def test_unconstrained_first_move_equals_dlqr(model, form):
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings(form, **TIGHT))
    Q, R = mpc.qp.Q, mpc.qp.R
    K, S, _ = ct.dlqr(model.A, model.B, Q, R)            # independent: python-control
    np.testing.assert_allclose(mpc.qp.P_terminal, S, rtol=1e-8, atol=1e-10)
    for x in (tilted(model, 0.01), tilted(model, -0.005, 0.05, 0.02)):
        st = mpc.step(x)
        u_lqr = model.u_eq - K @ (x - model.x_eq)
        # nothing active: the LQR move is well inside the limits, and so is its rollout's tilt
        assert np.all(np.abs(u_lqr) < 0.5 * mpc.qp.constraints.u_max)
        assert not st.fallback and st.status is M.SolverStatus.OSQP_SOLVED
        np.testing.assert_allclose(st.u, u_lqr, rtol=1e-6, atol=1e-9)


def test_sparse_equals_condensed_when_constrained(model):
    x = tilted(model, 0.3, 0.5)                           # saturates the wheel torques
    moves = []
    for form in FORMS:
        mpc = M.LinearMpc.for_vehicle(VEH, model, settings(form, **TIGHT))
        st = mpc.step(x)
        assert st.status is M.SolverStatus.OSQP_SOLVED
        moves.append(st.u)
    c = mpc.qp.constraints
    assert np.any(np.isclose(np.abs(moves[0]), c.u_max, atol=1e-6)), "the test state should hit a torque limit"
    np.testing.assert_allclose(moves[0], moves[1], atol=1e-6)


def test_pure_step_equals_stateful(model):
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings(**TIGHT))
    for x in (tilted(model, 0.2), tilted(model, -0.1, 1.0)):
        mpc.reset()
        a = mpc.step(x)
        b = M.solve_mpc(mpc.qp, x, osqp_settings=mpc.osqp_settings)
        np.testing.assert_allclose(a.u, b.u, atol=1e-8)
        assert a.status is b.status


def test_reference_tracking_is_lqr_about_the_reference(model):
    # A constant reference r (an equilibrium: s shifted) moves the unconstrained optimum to
    # u = u_eq − K (x − r) for a terminal cost about r (the steady state of a shifted s is an equilibrium).
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings(**TIGHT))
    r = model.x_eq.copy()
    r[model.state_index("s")] = 0.05
    x = tilted(model, 0.002)
    st = mpc.step(x, x_ref=r)
    np.testing.assert_allclose(st.u, model.u_eq - mpc.K @ (x - r), rtol=1e-6, atol=1e-9)


# --- constraints in closed loop -------------------------------------------------------------

@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.value)
def test_closed_loop_linear_respects_limits(model, form):
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings(form))   # default OSQP settings
    c = mpc.qp.constraints
    wheels = M.balance_constraints(VEH, model, soft_wheel_speed=False)   # only for its wheel-speed rows
    x0 = x = tilted(model, 0.35, 1.0, 0.5)
    saturated = 0
    w_max_seen = 0.0
    eps = mpc.osqp_settings
    clips = []
    for _ in range(2500):                                  # 5 s: the position loop settles too
        st = mpc.step(x)
        assert np.all(st.u <= c.u_max) and np.all(st.u >= c.u_min)
        if not st.fallback:
            # the solver's own move (before the safety clip) is beyond the limits by at most OSQP's
            # primal tolerance ‖A z − Π(A z)‖∞ ≤ eps_abs + eps_rel ‖A z‖∞ (unscaled termination)
            tol = eps["eps_abs"] + eps["eps_rel"] * np.max(np.abs(mpc.qp.A @ st.z))
            assert st.clip <= tol * (1 + 1e-9)
            clips.append(st.clip)
        # constraints active: the unconstrained LQR move would be beyond a torque limit
        u_lqr = model.u_eq - mpc.K @ (x - model.x_eq)
        saturated += int(np.any(np.abs(u_lqr) > c.u_max))
        x = step_linear(model, x, st.u)
        w = wheels.C_bound[:2] @ x                        # the two wheel speeds, rad/s
        w_max_seen = max(w_max_seen, float(np.max(np.abs(w) / wheels.w_max[:2])))
    assert saturated > 5, "the start should saturate the torques for a while"
    assert w_max_seen <= 1.0
    # stable: the LQR cost-to-go x̃ᵀ P x̃ has decayed (the position loop's slowest pole is ~2 s,
    # so the state is not yet zero)
    P = mpc.qp.P_terminal
    assert (x - model.x_eq) @ P @ (x - model.x_eq) < 1e-2 * (x0 - model.x_eq) @ P @ (x0 - model.x_eq)
    assert mpc.stats.steps == 2500 and mpc.stats.solved + mpc.stats.fallbacks == 2500
    # a few hard solves (the cold first one at 20°, saturated transients) reach the 100-iteration
    # cap and hand over to saturated LQR for that step; they stay rare
    assert mpc.stats.fallbacks <= 0.01 * mpc.stats.steps


def test_soft_wheel_speed_bound_lowers_the_peak(model):
    # Rolling at 4.3 m/s (53.8 rad/s at the wheels) toward the position set-point: clipped LQR
    # drives the wheels to 78 rad/s on the linear model; the MPC, which sees the 57 rad/s bound
    # in its prediction, keeps the peak lower.  (Both exceed it: braking to the set-point needs
    # the wheels to run ahead first; the bound is soft so the QP stays feasible.)
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings())
    c = mpc.qp.constraints
    W = M.balance_constraints(VEH, model, soft_wheel_speed=False).C_bound[:2]
    peaks = {}
    for ctrl in ("lqr", "mpc"):
        x = tilted(model, v=4.3)
        mpc.reset()
        peak = 0.0
        for _ in range(1500):
            u = mpc.step(x).u if ctrl == "mpc" else M.saturated_lqr(x, mpc.K, model.x_eq, model.u_eq, c.u_min, c.u_max)
            x = step_linear(model, x, u)
            peak = max(peak, float(np.max(np.abs(W @ x))))
        peaks[ctrl] = peak
    assert peaks["mpc"] < 0.95 * peaks["lqr"]


# --- the nonlinear plant ----------------------------------------------------------------------

def test_nonlinear_plant_mpc_holds_where_saturated_lqr_falls(model):
    """From rest at θ₀ = 0.7 rad (40°) on plants.multibody.Plant (contact, slip, motor limits):
    clipped LQR swings through the upright, overshoots backward and falls (its wheels slip and
    spin up), while the MPC, with the same weights and limits, holds it; every MPC command is
    within the torque limits."""
    from plants import multibody as MB
    from plants.linearise import balance_coordinates
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings())
    c = mpc.qp.constraints
    pm = MB.PlantModel.from_vehicle(VEH, 1)
    x0 = MB.rolling_state(VEH, theta=0.7, flywheel_speed=model.x_eq[model.state_index("flywheel_speed")])
    result = {}
    for ctrl, seconds in (("lqr", 0.6), ("mpc", 2.0)):
        plant = MB.Plant(pm)
        plant.reset(x0)
        mpc.reset()
        theta_min, fell = 0.0, False
        for _ in range(int(round(seconds / model.dt))):
            xb = balance_coordinates(plant.x[0], VEH)
            if ctrl == "mpc":
                u = mpc.step(xb).u
                assert np.all(u <= c.u_max) and np.all(u >= c.u_min)
            else:
                u = M.saturated_lqr(xb, mpc.K, model.x_eq, model.u_eq, c.u_min, c.u_max)
            plant.step(u[None], model.dt)
            th = float(plant.x[0, 3])
            theta_min = min(theta_min, th)
            if abs(th) > 1.2:                      # past 69°: on its way to the floor
                fell = True
                break
        result[ctrl] = (fell, theta_min, th)
    assert result["lqr"][0], f"saturated LQR should fall from 0.7 rad: {result['lqr']}"
    fell, theta_min, th = result["mpc"]
    assert not fell and theta_min > -0.5 and abs(th) < 0.1, result["mpc"]
    # the hard solves at the start hand some steps to saturated LQR; the MPC carries the rest
    s = mpc.stats
    assert s.solved > 0.8 * s.steps, s


# --- failures hand over to saturated LQR ------------------------------------------------------

def _contradictory(model):
    c = M.balance_constraints(VEH, model, soft_wheel_speed=False)
    # the same wheel speed bounded to [1, 2] and to [−2, −1] rad/s: no x̃_1 can meet both
    Cb = np.vstack([c.C_bound, c.C_bound[:1], c.C_bound[:1]])
    w_min = np.concatenate([c.w_min, [1.0, -2.0]])
    w_max = np.concatenate([c.w_max, [2.0, -1.0]])
    return M.MpcConstraints(u_min=c.u_min, u_max=c.u_max, C_bound=Cb, w_min=w_min, w_max=w_max,
                            C_soft=c.C_soft, soft_min=c.soft_min, soft_max=c.soft_max)


@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.value)
def test_infeasible_is_reported_and_falls_back(model, form, caplog):
    qp = M.design_mpc(model, _contradictory(model), Q=np.diag(1 / np.square(BRYSON)), R=np.eye(3),
                      horizon=30, formulation=form)
    mpc = M.LinearMpc(qp, osqp_settings=dict(max_iter=20000, adaptive_rho=1))
    x = tilted(model, 0.05)
    with caplog.at_level(logging.WARNING, logger="controllers.mpc"):
        a = mpc.step(x)
        b = mpc.step(x)
    c = qp.constraints
    for st in (a, b):
        assert st.fallback
        assert st.status in (M.SolverStatus.OSQP_PRIMAL_INFEASIBLE, M.SolverStatus.OSQP_PRIMAL_INFEASIBLE_INACCURATE)
        np.testing.assert_allclose(st.u, np.clip(model.u_eq - qp.K @ (x - model.x_eq), c.u_min, c.u_max))
    s = mpc.stats
    assert s.fallbacks == 2 and s.solved == 0 and sum(s.by_status.values()) == 2
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "INFEASIBLE" in warnings[0].getMessage()   # one per run of fallbacks


@pytest.mark.parametrize("osqp, status", [
    (dict(max_iter=1), M.SolverStatus.OSQP_MAX_ITER_REACHED),
    (dict(time_limit=1e-9, max_iter=100000, eps_abs=1e-12, eps_rel=1e-12), M.SolverStatus.OSQP_TIME_LIMIT_REACHED),
], ids=["max_iter", "time_limit"])
def test_failed_solve_falls_back_and_recovers(model, osqp, status):
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings(**osqp))
    x = tilted(model, 0.3)
    st = mpc.step(x)
    c = mpc.qp.constraints
    assert st.fallback and st.status is status
    np.testing.assert_allclose(st.u, M.saturated_lqr(x, mpc.K, model.x_eq, model.u_eq, c.u_min, c.u_max))
    assert mpc.stats.fallbacks == 1 and mpc.stats.by_status == {status.name: 1}
    mpc.reset()
    # a few hard solves (the cold first one at 20°, saturated transients) reach the 100-iteration
    # cap and hand over to saturated LQR for that step; they stay rare
    assert mpc.stats.fallbacks <= 0.01 * mpc.stats.steps and mpc.stats.steps == 0


def test_inaccurate_accepted_only_when_asked(model):
    # OSQP_SOLVED_INACCURATE is a fallback by default; settings.accept_inaccurate makes it a solution.
    fake = type("R", (), {})()
    fake.info = type("I", (), dict(status_val=int(M.SolverStatus.OSQP_SOLVED_INACCURATE), iter=7, run_time=1e-5,
                                   obj_val=0.0))()
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings())
    fake.x = np.zeros(mpc.qp.n)
    fake.y = np.zeros(mpc.qp.m)
    x = tilted(model, 0.01)
    assert M._finish(mpc.qp, x, fake, M._OK).fallback
    assert not M._finish(mpc.qp, x, fake, M._OK_INACCURATE).fallback


# --- gain scheduling --------------------------------------------------------------------------

@pytest.mark.parametrize("form", FORMS, ids=lambda f: f.value)
def test_set_operating_point_equals_fresh_design(form):
    lin0 = linearise(VEH, None, delay_samples=0)
    op = operating_point(VEH, 3.0)                        # yawing at 3 rad/s, nominal flywheel speed
    lin1 = linearise(VEH, op, delay_samples=0)
    m1 = M.DiscreteLinearModel.from_linearisation(lin1)
    mpc = M.LinearMpc.for_vehicle(VEH, lin0, settings(form, **TIGHT))
    mpc.step(tilted(mpc.model, 0.1))
    mpc.set_operating_point(m1)
    fresh = M.LinearMpc.for_vehicle(VEH, m1, settings(form, **TIGHT))
    np.testing.assert_allclose(mpc.K, fresh.K, rtol=1e-10)
    assert not np.allclose(mpc.K, M.LinearMpc.for_vehicle(VEH, lin0, settings(form)).K)
    x = tilted(m1, 0.2, 0.3)
    mpc.reset()
    a, b = mpc.step(x), fresh.step(x)
    assert a.status is b.status is M.SolverStatus.OSQP_SOLVED
    np.testing.assert_allclose(a.u, b.u, atol=1e-7)


def test_set_operating_point_rejects_other_sizes(model):
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings())
    lin2 = linearise(VEH, None, delay_samples=1)
    with pytest.raises(M.MpcError, match="nx = 6"):
        mpc.set_operating_point(M.DiscreteLinearModel.from_linearisation(lin2))


def test_delay_states_get_zero_weight_and_design(model):
    lin2 = linearise(VEH, None, delay_samples=1)
    mpc = M.LinearMpc.for_vehicle(VEH, lin2, settings(**TIGHT))
    assert mpc.model.nx == 9 and np.all(mpc.qp.Q[6:, 6:] == 0)
    K, _, _ = ct.dlqr(mpc.model.A, mpc.model.B, mpc.qp.Q, mpc.qp.R)
    x = mpc.model.x_eq.copy()
    x[1] = 0.01
    np.testing.assert_allclose(mpc.step(x).u, mpc.model.u_eq - K @ (x - mpc.model.x_eq), rtol=1e-6, atol=1e-9)


# --- structure and settings -------------------------------------------------------------------

def test_prediction_matrices_match_simulation(model):
    N = 5
    Phi, Gam = M.prediction_matrices(model.A, model.B, N)
    rng = np.random.default_rng(1)
    x0 = rng.normal(size=model.nx)
    U = rng.normal(size=(N, model.nu))
    x = x0.copy()
    for k in range(N):
        x = model.A @ x + model.B @ U[k]
        np.testing.assert_allclose((Phi @ x0 + Gam @ U.ravel())[k * model.nx:(k + 1) * model.nx], x, rtol=1e-12, atol=1e-12)


def test_dlqr_terminal_solves_dare(model):
    Q, R = np.diag(1 / np.square(BRYSON)), np.eye(3)
    t = M.dlqr_terminal(model.A, model.B, Q, R)
    A, B, P = model.A, model.B, t.P
    res = A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A) + Q - P
    assert np.max(np.abs(res)) <= 1e-8 * np.max(np.abs(P))
    assert np.all(np.abs(np.linalg.eigvals(A - B @ t.K)) < 1)
    np.testing.assert_allclose(P, scipy.linalg.solve_discrete_are(A, B, Q, R), rtol=1e-12)


@pytest.mark.parametrize("table, match", [
    ({"horizon": 0, "Q": "bryson", "R": "bryson", "bryson_state_max": list(BRYSON)}, r"mpc\.horizon = 0"),
    ({"horizon": 30, "Q": [1.0, -1.0], "R": "bryson"}, r"mpc\.Q\[1\] = -1\.0: must be >= 0"),
    ({"Q": "bryson", "R": "bryson"}, r"mpc\.bryson_state_max = None"),
    ({"Q": "bryson", "R": "bryson", "bryson_state_max": list(BRYSON), "osqp": {"rhoo": 1.0}}, r"mpc\.osqp\.rhoo"),
    ({"Q": "bryson", "R": "bryson", "bryson_state_max": list(BRYSON), "formulation": "dense"}, r"mpc\.formulation = 'dense'"),
    ({"Q": "bryson", "R": "bryson", "bryson_state_max": list(BRYSON), "speed": 1}, r"mpc\.speed = 1: unknown key"),
])
def test_settings_errors_name_field_and_value(table, match):
    with pytest.raises(M.MpcError, match=match) as e:
        M.MpcSettings.from_dict(table, "design.toml")
    assert str(e.value).startswith("design.toml: ")


def test_settings_defaults_to_bryson_and_new_keys():
    s = M.MpcSettings.from_dict({"horizon": 12, "bryson_state_max": list(BRYSON), "constraint_stride": 4,
                                 "warm_start": "previous"}, "d.toml")
    assert s.Q is None and s.R is None and s.constraint_stride == 4 and s.warm_start is M.WarmStart.PREVIOUS
    with pytest.raises(M.MpcError, match=r"mpc\.constraint_stride = 13"):
        M.MpcSettings.from_dict({"horizon": 12, "bryson_state_max": list(BRYSON), "constraint_stride": 13}, "d.toml")
    with pytest.raises(M.MpcError, match=r"mpc\.warm_start = 'hot'"):
        M.MpcSettings.from_dict({"bryson_state_max": list(BRYSON), "warm_start": "hot"}, "d.toml")


def test_prestabilised_unblocked_equals_condensed_when_constrained(model):
    # u_k = −K x̃_k + c_k with one block per step and the input limits at every step is an exact
    # re-parametrisation of the condensed QP (c ↔ U one-to-one): the same optimum at a state that
    # saturates the torques; the blocked default differs from it only by the blocking.
    x = tilted(model, 0.3, 0.5)
    cond = M.LinearMpc.for_vehicle(VEH, model, M.MpcSettings(horizon=30, bryson_state_max=BRYSON, constraint_stride=1,
                                                             formulation=M.Formulation.CONDENSED, osqp=TIGHT))
    pre = M.LinearMpc.for_vehicle(VEH, model, M.MpcSettings(horizon=30, bryson_state_max=BRYSON, constraint_stride=1,
                                                            formulation=M.Formulation.PRESTABILISED,
                                                            move_blocks=(1,) * 30, osqp=TIGHT))
    assert pre.qp.n == cond.qp.n and pre.qp.m == cond.qp.m
    a, b = cond.step(x), pre.step(x)
    assert a.status is b.status is M.SolverStatus.OSQP_SOLVED
    assert np.any(np.isclose(np.abs(a.u), cond.qp.constraints.u_max, atol=1e-6))
    np.testing.assert_allclose(b.u, a.u, atol=1e-6)
    # the objectives differ by the constant x̃_0 terms that the condensed QP leaves out (the
    # pre-stabilised one keeps none either: both drop terms without z), so compare the plans:
    # the predicted inputs of the pre-stabilised plan, Ψ x̃_0 + Λ c, are the condensed plan's U
    dx = x - model.x_eq
    l = pre.qp.l0 + pre.qp.Gl @ dx
    du_lo = np.tile(pre.qp.constraints.u_min - model.u_eq, 30)
    U_pre = (pre.qp.A @ b.z)[:90] - (l[:90] - du_lo)
    np.testing.assert_allclose(U_pre, a.z[:90], atol=1e-5)


def test_prestabilised_structure_and_blocks(model):
    mpc = M.LinearMpc.for_vehicle(VEH, model, settings())
    qp = mpc.qp
    assert qp.formulation is M.Formulation.PRESTABILISED             # the default, by measurement
    assert qp.move_blocks == M.default_move_blocks(30) == (1, 2, 4, 8, 15)
    ns = qp.constraints.n_soft
    assert qp.n == 3 * len(qp.move_blocks) + ns
    # input rows at k = 0 and the constrained steps below N, then (soft rows) at every constrained step
    ku = M.prestabilised_input_steps(30, qp.stages)
    np.testing.assert_array_equal(ku, [0, 1, 3, 6, 9, 12, 15, 18, 21, 24, 27])
    assert qp.m == 3 * len(ku) + ns * len(qp.stages)
    # the rows are the predicted inputs: simulate u_k = −K x̃_k + c_{b(k)} with random c̄
    rng = np.random.default_rng(3)
    cbar = rng.normal(size=3 * len(qp.move_blocks))
    z = np.concatenate([cbar, np.zeros(ns)])
    x = tilted(model, 0.05, 0.2)
    dx = x - model.x_eq
    block_of = np.repeat(np.arange(len(qp.move_blocks)), qp.move_blocks)
    xs, us = dx.copy(), []
    X = []
    for k in range(30):
        u = -qp.K @ xs + cbar[3 * block_of[k]:3 * block_of[k] + 3]
        us.append(u)
        xs = model.A @ xs + model.B @ u
        X.append(xs)
    U = np.array(us)
    # row i of the input block: l_i = du_lo − (Ψ x̃_0)_i, so A z − (l − du_lo) = Ψ x̃_0 + Λ T c̄ = ũ_k
    n_in = 3 * len(ku)
    l = qp.l0 + qp.Gl @ dx
    du_lo = np.tile(qp.constraints.u_min - model.u_eq, len(ku))
    np.testing.assert_allclose((qp.A @ z)[:n_in] - (l[:n_in] - du_lo), U[ku].ravel(), rtol=1e-9, atol=1e-12)
    # first move = z[u0] − K x̃_0
    np.testing.assert_allclose(qp.first_move(z, dx), U[0], rtol=1e-12, atol=1e-15)
    # soft tilt rows at the constrained steps: C_s x̃_k (slack 0)
    ds_lo = np.tile(qp.constraints.soft_min - qp.constraints.C_soft @ model.x_eq, len(qp.stages))
    soft = (qp.A @ z)[n_in:] - (l[n_in:] - ds_lo)
    pred = np.array([qp.constraints.C_soft @ X[k - 1] for k in qp.stages]).ravel()
    np.testing.assert_allclose(soft, pred, rtol=1e-9, atol=1e-12)


def test_prestabilised_gradient_vanishes_with_the_dare(model):
    # with the DARE's P_N and K the unconstrained optimum is c = 0 exactly: q(x̃_0) = Gq x̃_0 ≈ 0
    # (no solver involved: the QP's own H and q), so the first move is −K x̃_0 whatever the blocking
    for blocks in (None, (5, 25), (30,)):
        mpc = M.LinearMpc.for_vehicle(VEH, model, M.MpcSettings(horizon=30, bryson_state_max=BRYSON,
                                                                move_blocks=blocks))
        qp = mpc.qp
        nc = 3 * len(qp.move_blocks)
        H = qp.P.toarray()[:nc, :nc]
        H = np.triu(H) + np.triu(H, 1).T
        dx = tilted(model, 0.05, 0.3, 0.1) - model.x_eq
        c_opt = -np.linalg.solve(H, qp.Gq @ dx)
        assert np.max(np.abs(c_opt)) <= 1e-9 * np.max(np.abs(qp.K @ dx))


def test_move_blocks_settings():
    assert M.default_move_blocks(12) == (1, 2, 4, 5) and M.default_move_blocks(1) == (1,)
    assert all(sum(M.default_move_blocks(n)) == n for n in range(1, 80))
    s = M.MpcSettings.from_dict({"horizon": 12, "bryson_state_max": list(BRYSON), "formulation": "prestabilised",
                                 "move_blocks": [3, 3, 6]}, "d.toml")
    assert s.move_blocks == (3, 3, 6) and s.warm_start is M.WarmStart.PREVIOUS
    assert M.MpcSettings(bryson_state_max=BRYSON, formulation=M.Formulation.CONDENSED).warm_start is M.WarmStart.SHIFTED
    with pytest.raises(M.MpcError, match=r"d\.toml: mpc\.move_blocks = \[3, 3\]: must sum to mpc\.horizon = 12"):
        M.MpcSettings.from_dict({"horizon": 12, "bryson_state_max": list(BRYSON), "move_blocks": [3, 3]}, "d.toml")
    with pytest.raises(M.MpcError, match=r"mpc\.move_blocks = \[0, 12\]"):
        M.MpcSettings.from_dict({"horizon": 12, "bryson_state_max": list(BRYSON), "move_blocks": [0, 12]}, "d.toml")


def test_constrained_stages():
    np.testing.assert_array_equal(M.constrained_stages(30, 3), [1, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30])
    np.testing.assert_array_equal(M.constrained_stages(5, 1), [1, 2, 3, 4, 5])
    np.testing.assert_array_equal(M.constrained_stages(10, 4), [1, 4, 8, 10])


def test_settings_round_trip_and_weight_lengths(model):
    s = M.MpcSettings.from_dict({"horizon": 20, "Q": "bryson", "R": "bryson", "bryson_state_max": list(BRYSON),
                                 "formulation": "condensed", "osqp": {"rho": 0.5, "max_iter": 50}}, "d.toml")
    assert s.horizon == 20 and s.formulation is M.Formulation.CONDENSED
    assert s.osqp_settings()["rho"] == 0.5 and s.osqp_settings()["max_iter"] == 50
    mpc = M.LinearMpc.for_vehicle(VEH, model, s)
    np.testing.assert_allclose(np.diag(mpc.qp.R), 1 / np.square(mpc.qp.constraints.u_max))
    with pytest.raises(M.MpcError, match="needs 6 entries"):
        M.MpcSettings(Q=(1.0,) * 5).weights(6, 3, input_max=np.ones(3))


def test_bad_models_and_constraints():
    with pytest.raises(M.MpcError, match="square"):
        M.DiscreteLinearModel(A=np.zeros((2, 3)), B=np.zeros((2, 1)), dt=0.01, x_eq=np.zeros(2), u_eq=np.zeros(1))
    with pytest.raises(M.MpcError, match="exceeds upper bound"):
        M.MpcConstraints(u_min=[1.0], u_max=[0.0])
    m = M.DiscreteLinearModel(A=np.eye(2), B=np.ones((2, 1)), dt=0.01, x_eq=np.zeros(2), u_eq=np.array([2.0]))
    with pytest.raises(M.MpcError, match="outside the input bounds"):
        M.design_mpc(m, M.MpcConstraints(u_min=[-1.0], u_max=[1.0]), Q=np.eye(2), R=np.eye(1), horizon=3)


def test_textbook_baseline_solves_the_same_problem(model):
    # The benchmark's baseline (OSQP's textbook sparse MPC) poses the same cost and limits with a
    # slack per step: where no soft bound is violated both give the LQR move; at a saturating
    # state both give the same saturated first move.
    from verification.bench_rows_mpc import TextbookMpc
    mpc = M.LinearMpc.for_vehicle(VEH, model, M.MpcSettings(horizon=30, bryson_state_max=BRYSON, constraint_stride=1,
                                                            osqp=TIGHT))
    base = TextbookMpc(mpc.qp)
    base.solver.update_settings(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000)
    for x in (tilted(model, 0.01), tilted(model, 0.12, 0.3)):
        np.testing.assert_allclose(base.step(x)[0], mpc.step(x).u, atol=1e-6)


def test_bench_rows_shape():
    from verification.bench import row_from_dict
    from verification.bench_rows_mpc import bench_mpc_row
    rows = bench_mpc_row(quick=True)
    assert len(rows) == 2
    for r in rows:
        assert {"name", "ours_median_s", "goal"} <= set(r)
        row_from_dict(3, r)                                   # what tiltup bench does with it
        if "ratio" in r:
            assert r["ratio"] == pytest.approx(r["baseline_median_s"] / r["ours_median_s"])
            assert 0 < r["ours_median_s"] <= r["ours_p99_s"]
