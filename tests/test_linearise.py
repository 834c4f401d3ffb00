"""Linearisation of the balance plant (plants/linearise.py) against independent answers.

- the Ω = 0 unstable pitch pole against the planar closed form sqrt(m g h / J_eff) built from the
  composite inertias of plants/reduced.py, and against the growth of a small tilt on the numpy
  multibody plant (plants/multibody.py, torque-free motors);
- the exact CasADi Jacobians against central finite differences of the numpy plant;
- the steady spinning upright of a vehicle whose centre of mass is off its axis (Newton has work to do);
- ZOH sampling against scipy's matrix exponential, and the input-delay augmentation against a
  hand-driven buffer;
- the validity map against a direct comparison at one angle.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm

from plants import state as S
from plants.linearise import (BALANCE_NAMES, BTHETA, BYAW_RATE, LinearisationError, NB, add_input_delay,
                              balance_coordinates, balance_dynamics, full_state, linearise, operating_point,
                              rolling_residual, simulate_linear, simulate_sampled, validity_map)
from plants.multibody import Plant, PlantModel, rhs_general, rolling_state
from plants.reduced import composite_inertias
from plants.vehicle import load_vehicle

PRESETS = ("reference", "paper-prototype")


@pytest.fixture(scope="module")
def dyns():
    return {name: balance_dynamics(name) for name in PRESETS}


def planar_pitch_pole(vehicle) -> float:
    """sqrt(m g h / J_eff) for the planar wheeled pendulum with torque-free wheels.

    Lagrangian in (x_O, θ): T = ½ M ẋ² + m h cosθ ẋ θ̇ + ½ J θ̇², V = m g h cosθ, with
    M = m + 2 m_w + 2 I_w / r² (the wheels roll, spin ẋ/r, and the motors exert no torque).
    Linearised at θ = 0 the x equation has no stiffness, so λ² = m g h M / (M J − (m h)²),
    i.e. J_eff = J − (m h)²/M.  J = I₂ + I'₀ about O (plants.reduced, eq. 21).
    """
    v = load_vehicle(vehicle)
    ci = composite_inertias(v)
    w = v.wheels
    M = ci.m + 2 * w.mass + 2 * w.axial_inertia / w.radius**2
    J_eff = ci.J - ci.mh**2 / M
    return math.sqrt(ci.g * ci.mh / J_eff)


@pytest.mark.parametrize("name", PRESETS)
def test_zero_yaw_poles_one_unstable_pitch_pole_matches_planar_closed_form(name, dyns):
    lin = linearise(name, dynamics=dyns[name], discrete=False)
    ev = np.linalg.eigvals(np.asarray(lin.continuous.A))
    unstable = ev[ev.real > 1e-9]
    assert unstable.size == 1
    assert abs(unstable[0].imag) < 1e-12
    lam = planar_pitch_pole(name)
    assert unstable[0].real == pytest.approx(lam, rel=1e-9)
    # The mirror pole and four integrators (s, and the three speeds with no stiffness).
    assert np.sum(np.abs(ev + lam) < 1e-6 * lam) == 1
    assert np.sum(np.abs(ev) < 1e-9) == 4
    # The eigenvector of the unstable pole is mostly pitch (θ, θ̇, with v and s dragged along).
    w, V = np.linalg.eig(np.asarray(lin.continuous.A))
    vec = np.abs(V[:, np.argmax(w.real)])
    assert vec[BTHETA] > 0 and vec[3] > 0 and vec[BYAW_RATE] < 1e-12


@pytest.mark.parametrize("name", PRESETS)
def test_pitch_pole_matches_growth_of_small_tilt_on_numpy_plant(name, dyns):
    """At rest with θ₀ small and torque-free motors, θ(t) = θ₀ cosh(λ t) (the integrators do not feed back)."""
    v = load_vehicle(name)
    model = PlantModel.from_vehicle(v, 1)
    plant = Plant(model)
    th0 = 1e-5
    plant.reset(rolling_state(v, theta=th0, flywheel_speed=v.flywheel.nominal_speed))
    t_end = 0.4
    plant.step(np.zeros((1, 3)), t_end)
    lam_nl = math.acosh(plant.x[0, S.THETA] / th0) / t_end
    lin = linearise(name, dynamics=dyns[name], discrete=False)
    lam_lin = float(np.max(np.linalg.eigvals(np.asarray(lin.continuous.A)).real))
    assert lam_nl == pytest.approx(lam_lin, rel=1e-4)


def _numpy_balance_rhs(vehicle, model, xb, u):
    """f_bal(x_bal, u) from the numpy plant's general (reference) path with both wheels rolling."""
    x13 = full_state(xb, vehicle)[None]
    xd, _ = rhs_general(x13, np.asarray(u, dtype=float)[None], np.ones((1, 2), dtype=bool), model)
    return np.array([xb[2], xb[3], *xd[0, [S.V, S.THETA_DOT, S.YAW_RATE, S.FW_SPEED]]])


def _offset_vehicle():
    """The reference with its chassis CoM 8 mm forward: the upright equilibrium leans back and, when
    spinning, needs wheel torque to hold O (the CoM circles it)."""
    return load_vehicle("reference").replace(**{"chassis.com": [0.008, 0.0, 0.11]})


@pytest.mark.parametrize("case", [("reference", 0.0), ("reference", 4.0), ("paper-prototype", -3.0), ("offset", 6.0)])
def test_casadi_jacobians_match_central_differences_of_numpy_plant(case):
    name, Om = case
    v = _offset_vehicle() if name == "offset" else load_vehicle(name)
    dyn = balance_dynamics(v)
    op = operating_point(v, Om, dynamics=dyn)
    lin = linearise(v, op, dynamics=dyn, discrete=False)
    A, B = np.asarray(lin.continuous.A), np.asarray(lin.continuous.B)
    model = PlantModel.from_vehicle(v, 1)
    # The numpy plant is at rest at the equilibrium too (independent check of the Newton solution).
    f0 = _numpy_balance_rhs(v, model, op.x_eq, op.u_eq)
    assert np.max(np.abs(f0)) < 1e-8
    eps_x = np.array([1e-5, 1e-6, 1e-5, 1e-5, 1e-5, 1e-3])
    A_fd = np.empty_like(A)
    for j in range(NB):
        e = np.zeros(NB)
        e[j] = eps_x[j]
        A_fd[:, j] = (_numpy_balance_rhs(v, model, op.x_eq + e, op.u_eq)
                      - _numpy_balance_rhs(v, model, op.x_eq - e, op.u_eq)) / (2 * eps_x[j])
    B_fd = np.empty_like(B)
    for j in range(S.NU):
        e = np.zeros(S.NU)
        e[j] = 1e-4
        B_fd[:, j] = (_numpy_balance_rhs(v, model, op.x_eq, op.u_eq + e)
                      - _numpy_balance_rhs(v, model, op.x_eq, op.u_eq - e)) / 2e-4
    np.testing.assert_allclose(A, A_fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(A)))
    np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-7 * np.max(np.abs(B)))


def test_offset_vehicle_operating_point_leans_and_holds_o_with_wheel_torque():
    v = _offset_vehicle()
    dyn = balance_dynamics(v)
    ci = composite_inertias(v)
    op0 = operating_point(v, 0.0, dynamics=dyn)
    # At Ω = 0 the CoM must sit over O: c_x cosθ + m h_z sinθ = 0 for the first moments about O.
    mx = v.chassis.mass * 0.008
    assert op0.x_eq[BTHETA] == pytest.approx(-math.atan2(mx, ci.mh), rel=1e-9)
    np.testing.assert_allclose(op0.u_eq, 0.0, atol=1e-12)
    op = operating_point(v, 6.0, dynamics=dyn)
    assert op.iterations > 0 and op.residual <= 1e-10
    # Spinning, both wheels push O toward the circling CoM with the same torque; the flywheel needs none.
    assert op.u_eq[0] == pytest.approx(op.u_eq[1], rel=1e-9)
    assert abs(op.u_eq[0]) > 1e-4
    assert abs(op.u_eq[2]) < 1e-12


def test_no_upright_found_is_a_clear_error():
    v = _offset_vehicle()
    with pytest.raises(LinearisationError, match=r"reference: no steady spinning upright found at yaw_rate = 3 rad/s"):
        operating_point(v, 3.0, max_iter=1)
    # Near the yaw rate where the pitch stiffness m g h − H Ω + … changes sign, an 8 mm offset leans it far over.
    with pytest.raises(LinearisationError, match=r"yaw_rate = 20 rad/s.*not an upright"):
        operating_point(v, 20.0)
    with pytest.raises(LinearisationError, match="delay_samples"):
        linearise("reference", delay_samples=-1)


def test_named_states_inputs_outputs_and_units():
    lin = linearise("reference", delay_samples=1)
    assert tuple(lin.continuous.state_labels) == BALANCE_NAMES
    assert tuple(lin.continuous.input_labels) == S.INPUT_NAMES
    assert tuple(lin.continuous.output_labels) == BALANCE_NAMES
    assert tuple(lin.discrete.state_labels) == lin.state_names
    assert lin.state_names[NB:] == tuple(f"{u}_delay1" for u in S.INPUT_NAMES)
    assert lin.state_units == ("m", "rad", "m/s", "rad/s", "rad/s", "rad/s", "N m", "N m", "N m")
    assert lin.dt == pytest.approx(1 / 500.0) and lin.discrete.dt == pytest.approx(lin.dt)


def test_zoh_matches_matrix_exponential_and_delay_matches_buffer():
    lin = linearise("reference", delay_samples=0)
    A, B = np.asarray(lin.continuous.A), np.asarray(lin.continuous.B)
    T = lin.dt
    # ZOH: exp([[A, B], [0, 0]] T) = [[A_d, B_d], [0, I]].
    M = np.zeros((NB + 3, NB + 3))
    M[:NB, :NB], M[:NB, NB:] = A, B
    E = expm(M * T)
    np.testing.assert_allclose(np.asarray(lin.discrete.A), E[:NB, :NB], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(lin.discrete.B), E[:NB, NB:], rtol=1e-10, atol=1e-12)
    # Two-sample delay: drive the augmented model and a plain model fed u_{k-2} by hand.
    sysd2 = add_input_delay(lin.discrete, 2)
    rng = np.random.default_rng(np.random.SeedSequence(4, spawn_key=(0,)))
    us = rng.normal(size=(12, 3))
    z = np.zeros(sysd2.nstates)
    x = np.zeros(NB)
    Ad, Bd = E[:NB, :NB], E[:NB, NB:]
    for k in range(12):
        z = np.asarray(sysd2.A) @ z + np.asarray(sysd2.B) @ us[k]
        x = Ad @ x + Bd @ (us[k - 2] if k >= 2 else np.zeros(3))
        np.testing.assert_allclose(z[:NB], x, rtol=1e-12, atol=1e-14)


def test_balance_coordinates_round_trip_batched_and_rolling():
    v = load_vehicle("reference")
    rng = np.random.default_rng(np.random.SeedSequence(4, spawn_key=(1,)))
    xb = rng.normal(size=(5, NB))
    x13 = full_state(xb, v, x=0.3, y=-0.2, yaw=1.1)
    np.testing.assert_allclose(rolling_residual(x13, v), 0.0, atol=1e-12)
    np.testing.assert_allclose(balance_coordinates(x13, v), xb, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(balance_coordinates(x13[2], v), xb[2], rtol=1e-12, atol=1e-12)
    # s from odometry follows the integral of v on the plant (ṡ = v under rolling).
    plant = Plant(PlantModel.from_vehicle(v, 1))
    plant.reset(rolling_state(v, theta=0.05, forward_speed=0.4, flywheel_speed=v.flywheel.nominal_speed))
    s0 = balance_coordinates(plant.x, v)[0, 0]
    vs = []
    for _ in range(50):
        vs.append(plant.x[0, S.V])
        plant.step(np.zeros((1, 3)), 0.002)
    vs.append(plant.x[0, S.V])
    s_int = s0 + np.trapezoid(vs, dx=0.002)
    assert balance_coordinates(plant.x, v)[0, 0] == pytest.approx(s_int, abs=1e-6)
    with pytest.raises(ValueError, match="x13: expected shape"):
        balance_coordinates(np.zeros((3, 12)), v)


def test_validity_map_matches_direct_comparison(dyns):
    """The map's error at one angle equals a direct linear vs nonlinear run, and small tilts agree to O(θ₀)."""
    name = "reference"
    lin = linearise(name, dynamics=dyns[name])
    # Any stabilising gain will do: a pole-placement-free choice is the LQR (tested in test_lqr.py);
    # here a hand-tuned PD on pitch and speed, checked stable first.
    K = np.zeros((3, NB))
    K[0, [0, 1, 2, 3]] = K[1, [0, 1, 2, 3]] = [-1.5, -6.5, -2.0, -0.7]
    K[0, 4], K[1, 4] = -0.7, 0.7
    K[2, 4], K[2, 5] = -0.01, 0.001
    Acl = np.asarray(lin.discrete.A) - np.asarray(lin.discrete.B) @ K
    assert np.max(np.abs(np.linalg.eigvals(Acl))) < 1
    vm = validity_map(lin, K, dynamics=dyns[name], max_angle_deg=20.0, step_deg=5.0, horizon=0.6)
    np.testing.assert_allclose(vm.angles_deg, [5, 10, 15, 20])
    steps = int(round(0.6 / lin.dt))
    th0 = math.radians(15)
    z0 = np.zeros((1, NB))
    z0[0, BTHETA] = th0
    zl = simulate_linear(lin.discrete, z0, K, steps=steps)
    xn, _ = simulate_sampled(dyns[name], lin.x_eq + z0, K, lin.x_eq, lin.u_eq, dt=lin.dt, steps=steps)
    err = np.max(np.abs(xn[:, 0, BTHETA] - zl[:, 0, BTHETA])) / th0
    assert vm.pitch_error[2] == pytest.approx(err, rel=1e-9)
    # The relative error grows with the angle (a second-order effect: ~θ₀²) and is small at 5°.
    assert np.all(np.diff(vm.pitch_error) > 0)
    assert vm.pitch_error[0] < 0.01
    assert vm.pitch_error[1] / vm.pitch_error[0] == pytest.approx(4.0, rel=0.15)
    ok = vm.pitch_error <= vm.tolerance
    expect = vm.angles_deg[ok][-1] if ok[0] else 0.0
    assert vm.validity_angle_deg == expect
