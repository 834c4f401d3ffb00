"""The nonlinear multibody plant against invariants, closed forms and the paper's reduced model."""
import math

import numpy as np
import pytest

from plants import state as S
from plants.multibody import (ContactSettings, Hold, Plant, PlantModel, PlantSettings, energy, momentum,
                              motor_torque, rhs, rolling_state)
from plants.reduced import composite_inertias, simulate_eq22
from plants.symbolic import rolling_dynamics
from plants.vehicle import load_vehicle

REF = load_vehicle("reference")
NO_HULL = ContactSettings(hull=False)


def _run(plant, n_steps, record=None):
    out = []
    cmd = np.zeros((plant.model.n, 3))
    for k in range(n_steps):
        plant.substep(cmd)
        if record is not None and (k + 1) % record == 0:
            out.append(plant.x[0].copy())
    return np.array(out)


def test_unpowered_frictionless_conserves_energy_and_momentum():
    """Tumbling start, no friction anywhere, no motor torque, no hull: over 10 s energy, horizontal
    momentum and the vertical angular momentum about a fixed point are conserved."""
    model = PlantModel.from_vehicle(REF, 3, contact=NO_HULL)
    x0 = np.stack([rolling_state(model.p[0], theta=0.4, theta_dot=1.5, yaw_rate=2.0, flywheel_speed=400.0, forward_speed=0.3),
                   rolling_state(model.p[0], theta=-0.2, theta_dot=-2.0, yaw_rate=-1.0, flywheel_speed=-800.0),
                   rolling_state(model.p[0], theta=1.0, theta_dot=0.5, yaw_rate=3.0, flywheel_speed=100.0, forward_speed=-0.5)])
    plant = Plant(model, PlantSettings(dt=1e-3), mu_override=np.zeros(3))
    plant.reset(x0)
    plant.stick[:] = False
    T0, V0 = energy(plant.x, model.p)
    P0, H0 = momentum(plant.x, model.p)
    _run(plant, 10_000)
    T1, V1 = energy(plant.x, model.p)
    P1, H1 = momentum(plant.x, model.p)
    E0 = T0 + V0
    assert np.max(np.abs((T1 + V1) - E0) / E0) < 1e-6
    assert np.max(np.abs(P1[:, :2] - P0[:, :2])) < 1e-6      # kg m/s, RK4 truncation over 10 s
    assert np.max(np.abs(H1 - H0)) < 1e-6
    # It really tumbled: pitch and yaw moved a lot.
    assert np.all(np.abs(plant.x[:, S.YAW] - x0[:, S.YAW]) > 1.0)


def test_rolling_without_slip_conserves_energy():
    """Ideal rolling constraints do no work: unpowered rolling conserves energy (no hull)."""
    model = PlantModel.from_vehicle(REF, 2, contact=NO_HULL)
    model.mu[:] = 50.0     # never slips
    x0 = np.stack([rolling_state(model.p[0], theta=0.3, theta_dot=0.5, yaw_rate=1.0, flywheel_speed=300.0, forward_speed=0.2),
                   rolling_state(model.p[0], theta=-0.1, yaw_rate=-2.0, flywheel_speed=-500.0)])
    plant = Plant(model, PlantSettings(dt=5e-4))
    plant.reset(x0)
    E0 = sum(energy(plant.x, model.p))
    _run(plant, 4000)
    E1 = sum(energy(plant.x, model.p))
    assert plant.stick.all()
    assert np.max(np.abs(E1 - E0) / E0) < 1e-6


def _precession_rate(theta0, omega_f, seconds):
    v = REF
    model = PlantModel.from_vehicle(v, 1, contact=NO_HULL)
    pin = Hold(speeds=(S.V, S.VLAT), forces=(S.V, S.VLAT), targets=(0.0, 0.0))
    plant = Plant(model, PlantSettings(dt=5e-4), hold=pin, mu_override=np.zeros(1))
    x0 = rolling_state(model.p[0], theta=theta0, flywheel_speed=omega_f)
    plant.reset(x0)
    plant.stick[:] = False
    steps = int(seconds / 5e-4)
    _run(plant, steps)
    return (plant.x[0, S.YAW] - x0[S.YAW]) / seconds, plant


def test_pinned_spinning_top_precesses_at_mgh_over_H():
    """O pinned, flywheel spinning, body released from rest lying horizontal (θ = 90°): the mean
    precession rate is m g h / H (H = I'1 × absolute spin) within 1 %."""
    ci = composite_inertias(REF)
    omega_f = 2.0 * REF.flywheel.nominal_speed     # a fast top: nutation well separated from precession
    rate, plant = _precession_rate(math.pi / 2, omega_f, 3.0)
    H = ci.I1p * omega_f
    expected = ci.mh * ci.g / H
    assert rate == pytest.approx(expected, rel=0.01)
    # Sign: Ω H > 0 is the precession that holds the body up (same sign as the lifting product).
    assert rate > 0


def test_tilted_top_matches_exact_steady_precession():
    """At θ = 60° the yaw centrifugal term shifts the precession from m g h / H; the full plant follows
    the steady-precession root of ΔI cosθ Ω² − H Ω + m g h = 0 (eq. 21 with θ̈ = 0)."""
    ci = composite_inertias(REF)
    th = math.radians(60)
    omega_f = 2.0 * REF.flywheel.nominal_speed
    H = ci.I1p * omega_f
    a, b, c = ci.dI * math.cos(th), -H, ci.mh * ci.g
    steady = (-b - math.sqrt(b * b - 4 * a * c)) / (2 * a)
    # Start exactly in steady precession (absolute spin chosen so the relative speed is omega_f).
    model = PlantModel.from_vehicle(REF, 1, contact=NO_HULL)
    pin = Hold(speeds=(S.V, S.VLAT), forces=(S.V, S.VLAT), targets=(0.0, 0.0))
    fly = Hold(speeds=(S.V, S.VLAT, S.FW_SPEED), forces=(S.V, S.VLAT, S.FW_SPEED), targets=(0.0, 0.0, omega_f))
    plant = Plant(model, PlantSettings(dt=5e-4), hold=fly, mu_override=np.zeros(1))
    plant.reset(rolling_state(model.p[0], theta=th, yaw_rate=steady, flywheel_speed=omega_f))
    plant.stick[:] = False
    X = _run(plant, 2000, record=100)
    assert np.max(np.abs(X[:, S.THETA] - th)) < 1e-4          # it stays at 60°: steady precession
    assert np.max(np.abs(X[:, S.YAW_RATE] - steady)) < 1e-3
    assert abs(steady - c / H) / (c / H) > 0.005              # and that differs from m g h / H
    del pin


def _held_run(theta0, Omega, omega_f, t_end, *, by_wheels):
    """Full plant with Ω, ω_f held exactly and O held either by a pin or by the wheel motors."""
    model = PlantModel.from_vehicle(REF, 1, contact=NO_HULL)
    if by_wheels:
        model.mu[:] = 50.0
        hold = Hold(speeds=(S.V, S.YAW_RATE, S.FW_SPEED), forces=(S.WL_SPEED, S.WR_SPEED, S.FW_SPEED),
                    targets=(0.0, Omega, omega_f))
        plant = Plant(model, PlantSettings(dt=2.5e-4), hold=hold)
    else:
        hold = Hold(speeds=(S.V, S.VLAT, S.YAW_RATE, S.FW_SPEED), forces=(S.V, S.VLAT, S.YAW_RATE, S.FW_SPEED),
                    targets=(0.0, 0.0, Omega, omega_f))
        plant = Plant(model, PlantSettings(dt=2.5e-4), hold=hold, mu_override=np.zeros(1))
    plant.reset(rolling_state(model.p[0], theta=theta0, yaw_rate=Omega, flywheel_speed=omega_f))
    if not by_wheels:
        plant.stick[:] = False
    n = int(round(t_end / 2.5e-4))
    X = _run(plant, n, record=40)
    t = np.arange(1, len(X) + 1) * 40 * 2.5e-4
    return t, X, plant


def test_pinned_O_with_held_speeds_is_exactly_eq22():
    """O pinned (the pin supplies the centripetal force), Ω and ω_f held: the full plant reproduces
    eq. 22 without any O-holding moment."""
    Om, wf = 5.0, REF.flywheel.nominal_speed
    th0 = math.pi / 2 - 0.01
    t, X, _ = _held_run(th0, Om, wf, 0.25, by_wheels=False)
    t22, th22, _ = simulate_eq22(REF, Om, wf, t[-1], theta0=th0, n_eval=len(t) + 1)
    assert np.max(np.abs(X[:, S.THETA] - th22[1:])) < 1e-6
    assert X[:, S.THETA].min() < math.radians(30)   # it really rose


def test_O_held_by_the_wheels_matches_reduced_model_with_holding_moment():
    """O held by the wheels through rolling contact: the ground's centripetal push reaches the chassis as
    the O-holding moment r m h Ω² sinθ.  The full plant is then close to eq. 22 + holding moment and far
    from eq. 22 alone; it matches exactly the reduced model that also keeps the wheel-transmitted
    tangential terms r m h (θ̇² sinθ − θ̈ cosθ)."""
    ci = composite_inertias(REF)
    Om, wf = 5.0, REF.flywheel.nominal_speed
    th0 = math.pi / 2 - 0.01
    t, X, plant = _held_run(th0, Om, wf, 0.12, by_wheels=True)   # before the wheels would unload
    _, th_hold, _ = simulate_eq22(REF, Om, wf, t[-1], theta0=th0, n_eval=len(t) + 1, holding=True)
    _, th_22, _ = simulate_eq22(REF, Om, wf, t[-1], theta0=th0, n_eval=len(t) + 1, holding=False)
    th = X[:, S.THETA]
    err_hold = np.max(np.abs(th - th_hold[1:]))
    err_22 = np.max(np.abs(th - th_22[1:]))
    assert err_hold < 0.35 * err_22

    # Exact reduced model held by wheels: (J + r m h cosθ) θ̈ = (m g h − H Ω + r m h Ω²) sinθ
    #   + ΔI Ω² sinθ cosθ + r m h θ̇² sinθ.
    from scipy.integrate import solve_ivp
    H = ci.I1p * wf
    rmh = ci.r * ci.mh

    def f(_, y):
        s, c = math.sin(y[0]), math.cos(y[0])
        return [y[1], ((ci.mh * ci.g - H * Om + rmh * Om**2) * s + ci.dI * Om**2 * s * c + rmh * y[1] ** 2 * s)
                / (ci.J + rmh * c)]
    sol = solve_ivp(f, (0, t[-1]), [th0, 0.0], t_eval=t, rtol=1e-11, atol=1e-12, method="DOP853")
    assert np.max(np.abs(th - sol.y[0])) < 1e-5
    # The size of the O-holding moment at this yaw rate, against gravity's: about a quarter.
    ratio = rmh * Om**2 / (ci.mh * ci.g)
    assert 0.2 < ratio < 0.3


def test_batch_equals_single_and_casadi_equals_numpy():
    rng = np.random.default_rng(1)
    model1 = PlantModel.from_vehicle(REF, 1)
    n = 12
    modeln = PlantModel.from_vehicle(REF, n)
    X = np.stack([rolling_state(model1.p[0], theta=rng.uniform(-1.6, 1.6), theta_dot=rng.normal(),
                                yaw_rate=rng.normal(0, 3), forward_speed=rng.normal(0, 0.5),
                                flywheel_speed=rng.uniform(-1200, 1200)) for _ in range(n)])
    X[:, S.THETA][:3] = [1.62, 1.6, -1.62]          # some with the hull on the floor
    U = rng.uniform(-0.2, 0.2, size=(n, 3))
    stick = rng.uniform(size=(n, 2)) < 0.7
    xd_b, aux_b = rhs(X, U, stick, modeln)
    for i in range(n):
        xd_1, aux_1 = rhs(X[i:i + 1], U[i:i + 1], stick[i:i + 1], model1)
        np.testing.assert_allclose(xd_1[0], xd_b[i], rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(aux_1.normal[0], aux_b.normal[i], rtol=1e-13, atol=1e-12)
    f = rolling_dynamics(REF)
    nohull = PlantModel.from_vehicle(REF, n, contact=NO_HULL)
    xd_r, _ = rhs(X, U, np.ones((n, 2), bool), nohull)
    for i in range(n):
        np.testing.assert_allclose(np.asarray(f(X[i], U[i])).ravel(), xd_r[i], rtol=1e-10, atol=1e-9)
    fh = rolling_dynamics(REF, hull=True)
    xd_h, _ = rhs(X, U, np.ones((n, 2), bool), modeln)
    # The CasADi hull contact is a smoothed version: equal away from contact, close in contact.
    for i in range(3, n):
        np.testing.assert_allclose(np.asarray(fh(X[i], U[i])).ravel(), xd_h[i], rtol=1e-10, atol=1e-9)


def test_motor_limits_saturate_inside_the_plant():
    tau_max = np.array([[1.2, 1.2, 0.2]])
    speed_max = np.array([[60.0, 60.0, 1256.6]])
    tau = motor_torque(np.array([[5.0, -5.0, 1.0]]), np.array([[0.0, 0.0, 0.0]]), tau_max, speed_max)
    np.testing.assert_allclose(tau, [[1.2, -1.2, 0.2]])
    # At the speed limit no torque in the driving direction, full braking torque.
    tau = motor_torque(np.array([[1.0, 1.0, 0.1]]), np.array([[60.0, -60.0, 1256.6]]), tau_max, speed_max)
    np.testing.assert_allclose(tau, [[0.0, 1.0, 0.0]])


def test_integrator_converges_with_contact_and_slip():
    """Tilt-up from lying with hull contact and wheel slip: the 0.5 ms default step agrees with a 4x finer
    step to well below the quantities of interest, and the error shrinks as the step shrinks."""
    from plants.scenario import resting_state
    x0 = resting_state(REF, flywheel_speed=REF.flywheel.nominal_speed)
    cmd = np.array([[-9.375, 9.375, REF.flywheel.nominal_speed]])
    finals = {}
    for dt in (2e-3, 5e-4, 1.25e-4):
        plant = Plant(PlantModel.from_vehicle(REF, 1), PlantSettings(dt=dt), servo=(True, True, True))
        plant.reset(x0)
        plant.step(cmd, 0.5)
        finals[dt] = plant.x[0].copy()
    ref = finals[1.25e-4]
    e2 = abs(finals[2e-3][S.THETA] - ref[S.THETA])
    e05 = abs(finals[5e-4][S.THETA] - ref[S.THETA])
    assert e05 < math.radians(0.2)
    assert e2 > 5 * e05
    assert ref[S.THETA] < math.radians(50)       # it is rising: the comparison is not of a body at rest


def _random_states(rng, p, n, theta_range=(-1.75, 1.75)):
    """Rolling states, then nudged off the constraint manifold (so the Baumgarte terms are active)."""
    X = np.stack([rolling_state(p, theta=rng.uniform(*theta_range), theta_dot=rng.normal(0, 1.5),
                                yaw_rate=rng.normal(0, 3), forward_speed=rng.normal(0, 0.5),
                                flywheel_speed=rng.uniform(-1200, 1200), yaw=rng.uniform(-3, 3)) for _ in range(n)])
    X[:, S.VLAT] += rng.normal(0, 0.01, n)
    X[:, S.WL_SPEED] += rng.normal(0, 0.1, n)
    X[:, S.WR_SPEED] += rng.normal(0, 0.1, n)
    return X


def test_fast_path_equals_general_path_with_hull_contact_and_motor_limits():
    """rhs_rolling (generated polynomial, 3x3 LDL) = rhs_general (13x13 LU per trial) for ẋ and every Aux
    field; states off the manifold, some on the hull, torques beyond the limits, motors in the taper band."""
    from plants.multibody import rhs_general, rhs_rolling
    rng = np.random.default_rng(11)
    n = 40
    model = PlantModel.from_vehicle(REF, n)
    X = _random_states(rng, model.p[0], n)
    X[:4, S.WL_SPEED] = [59.0, -59.5, 60.5, 10.0]            # inside / past the 5 % taper band of 60 rad/s
    lo, hi = model.hull_free[:, 0]
    X[4:8, S.THETA] = [hi + 0.01, hi + 0.03, hi + 0.06, lo - 0.02]   # hull corners below the floor
    U = rng.uniform(-2.0, 2.0, size=(n, 3))                   # beyond the 1.2 N m wheel limit
    stick = np.ones((n, 2), bool)
    xa, aa = rhs_rolling(X, U, model)
    xb, ab = rhs_general(X, U, stick, model)
    assert np.sum(ab.hull_normal > 0) >= 4                    # the hull really is in contact for some
    np.testing.assert_allclose(xa, xb, rtol=1e-10, atol=1e-9)
    for name in ("normal", "ground", "slip", "hull_normal", "tau", "hold"):
        np.testing.assert_allclose(getattr(aa, name), getattr(ab, name), rtol=1e-10, atol=1e-8, err_msg=name)


def test_rk4_fast_path_equals_rk4_on_the_general_path_and_mixed_batches_split():
    from plants.multibody import rhs_general, rk4_step
    rng = np.random.default_rng(12)
    n = 16
    model = PlantModel.from_vehicle(REF, n)
    X = _random_states(rng, model.p[0], n)
    U = rng.uniform(-1.0, 1.0, size=(n, 3))
    dt = 5e-4
    stick = np.ones((n, 2), bool)
    x1, aux1 = rk4_step(X, U, stick, model, dt)

    def general_rk4(x, st):
        k1, a = rhs_general(x, U, st, model)
        k2, _ = rhs_general(x + 0.5 * dt * k1, U, st, model)
        k3, _ = rhs_general(x + 0.5 * dt * k2, U, st, model)
        k4, _ = rhs_general(x + dt * k3, U, st, model)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4), a
    x2, aux2 = general_rk4(X, stick)
    np.testing.assert_allclose(x1, x2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(aux1.normal, aux2.normal, rtol=1e-10, atol=1e-8)
    # Mixed contact modes: the rolling trials take the fast path, the others the general one, merged in order.
    stick[::3, 0] = False
    stick[1::4, 1] = False
    x3, aux3 = rk4_step(X, U, stick, model, dt)
    x4, aux4 = general_rk4(X, stick)
    np.testing.assert_allclose(x3, x4, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(aux3.ground, aux4.ground, rtol=1e-10, atol=1e-8)


def test_hull_free_interval_is_exact():
    """Inside (lo, hi) every hull corner is above the floor; just outside, the lowest one is below it."""
    model = PlantModel.from_vehicle(REF, 1)
    lo, hi = model.hull_free[:, 0]
    r = REF.wheels.radius
    cs = model.corners[0]

    def lowest(th):
        return r + np.min(-np.sin(th) * cs[:, 0] + np.cos(th) * cs[:, 2])
    assert -np.pi < lo < 0 < hi < np.pi
    for th in np.linspace(lo, hi, 2001)[1:-1]:
        assert lowest(th) > 0
    assert lowest(hi + 1e-6) < 0 and lowest(lo - 1e-6) < 0
    from plants.multibody import rest_angle
    assert hi == pytest.approx(rest_angle(REF), abs=1e-8)   # the front edge touches at the rest angle


def test_plant_model_is_validated_and_its_parameters_read_only():
    from dataclasses import replace
    from plants.checks import InputError
    model = PlantModel.from_vehicle(REF, 2)
    with pytest.raises(ValueError):
        model.p[0, 0] = 1.0                                   # κ were derived from p: no silent edits
    with pytest.raises(InputError, match="corners"):
        replace(model, corners=model.corners[:1])
    with pytest.raises(InputError, match="finite"):
        replace(model, p=np.where(np.arange(model.p.shape[1]) == 3, np.nan, model.p))
    with pytest.raises(InputError, match="speed_taper"):
        replace(model, speed_taper=0.0)
    # A replaced model recomputes κ: halving every mass changes them.
    p2 = model.p.copy()
    from plants.generated.dynamics import PARAM_NAMES
    for name in ("m_c", "m_f", "m_w"):
        p2[:, PARAM_NAMES.index(name)] *= 0.5
    assert not np.allclose(replace(model, p=p2).kappa[3], model.kappa[3])


def test_rolling_core_is_backend_generic_casadi_equals_numpy():
    """The fast-path core is plain arithmetic: evaluated on CasADi symbols it gives the numpy values."""
    import casadi as ca
    from plants.multibody import rhs_rolling, rolling_core
    rng = np.random.default_rng(13)
    model = PlantModel.from_vehicle(REF, 1, contact=NO_HULL)
    x = _random_states(rng, model.p[0], 1, theta_range=(-0.8, 0.8))[0]
    u = rng.uniform(-0.5, 0.5, size=3)
    st, ct = ca.SX.sym("st"), ca.SX.sym("ct")
    sp = [ca.SX.sym(f"s{i}") for i in range(7)]
    tau = [ca.SX.sym(f"t{i}") for i in range(3)]
    k = [float(c[0]) for c in model.kappa]
    udot, contact = rolling_core(st, ct, sp, tau, k)
    f = ca.Function("core", [st, ct, *sp, *tau], [ca.vertcat(*udot), ca.vertcat(*contact)])
    xd, aux = rhs_rolling(x[None], u[None], model)
    ud, cf = f(np.sin(x[S.THETA]), np.cos(x[S.THETA]), *x[S.V:], *aux.tau[0])   # the applied (saturated) torques
    np.testing.assert_allclose(np.asarray(ud).ravel(), xd[0, S.V:], rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(np.asarray(cf).ravel()[:2], aux.normal[0], rtol=1e-12, atol=1e-9)


def test_general_path_solves_its_equations_in_every_contact_mode():
    """rhs_general's ẋ and Aux satisfy the equations of the module docstring, rebuilt here from the
    plain generated M(θ) and f (not the hoisted general_* the path uses) and the wheel Jacobian:
    M u̇ = f + τ + Σ J_kᵀ F_k on all 9 rows, stick rows J u̇ = −β J u, slip rows the regularised
    Coulomb law, and an equal lateral split with both wheels sticking; every stick pattern, no hull."""
    from plants.generated import dynamics as dyn
    from plants.multibody import NUMPY, motor_speeds, rhs_general, wheel_contact_jacobian
    rng = np.random.default_rng(13)
    n = 24
    model = PlantModel.from_vehicle(REF, n, contact=NO_HULL)
    X = _random_states(rng, model.p[0], n)
    U = rng.uniform(-2.0, 2.0, size=(n, 3))
    stick = np.array([[a, b] for a in (True, False) for b in (True, False)] * (n // 4))
    xd, aux = rhs_general(X, U, stick, model)
    c = model.contact
    tau = motor_torque(U, motor_speeds(X), model.tau_max, model.speed_max, model.speed_taper)
    J = wheel_contact_jacobian(model.p)                        # rows xL, xR, yL, yR, zL, zR
    F = np.concatenate([aux.ground, aux.normal], axis=1)       # the forces on those rows
    for i in range(n):
        u = np.zeros(9)
        u[[0, 1, 4, 5, 6, 7, 8]] = X[i, S.V:]
        ud = np.zeros(9)
        ud[[0, 1, 4, 5, 6, 7, 8]] = xd[i, S.V:]
        M = np.array([float(e) for e in dyn.mass_matrix(X[i, S.THETA], model.p[i], NUMPY)]).reshape(9, 9)
        f = np.array([float(e) for e in dyn.forcing(X[i, S.THETA], *u, model.p[i], NUMPY)])
        gen = np.zeros(9)
        gen[[7, 8, 6]] = tau[i]                                # τ_L, τ_R, τ_f on ω_L, ω_R, ω_f
        np.testing.assert_allclose(M @ ud, f + gen + J[i].T @ F[i], rtol=1e-9, atol=1e-8)
        s = J[i, :4] @ u                                       # slip velocities xL, xR, yL, yR
        norm = np.sqrt(s[[0, 1]] ** 2 + s[[2, 3]] ** 2 + c.slip_velocity ** 2)   # per wheel (L, R)
        for w in (0, 1):
            if stick[i, w]:
                assert J[i, w] @ ud == pytest.approx(-c.baumgarte * s[w], rel=1e-9, abs=1e-9)
            else:
                N = aux.normal[i, w]
                assert aux.ground[i, w] == pytest.approx(-model.mu[i] * N * s[w] / norm[w], rel=1e-9, abs=1e-9)
                assert aux.ground[i, 2 + w] == pytest.approx(-model.mu[i] * N * s[2 + w] / norm[w], rel=1e-9, abs=1e-9)
        if stick[i].any():
            assert J[i, 2] @ ud == pytest.approx(-c.baumgarte * s[2], rel=1e-9, abs=1e-9)
        if stick[i].all():
            assert aux.ground[i, 2] == pytest.approx(aux.ground[i, 3], rel=1e-12, abs=1e-9)


def test_substep_k1_is_the_derivative_before_the_step():
    """Plant.xdot0 after a substep is exactly (bitwise) Plant.derivative() at the state the step left,
    in a batch with rolling, slipping and hull-contact trials (the closed loop's IMU uses it)."""
    rng = np.random.default_rng(14)
    n = 12
    model = PlantModel.from_vehicle(REF, n)
    plant = Plant(model)
    X = _random_states(rng, model.p[0], n)
    X[:3, S.THETA] = model.hull_free[1, :3] + 0.02                 # hull corners below the floor
    plant.reset(X)
    plant.stick[::3, 0] = False
    plant.stick[1::4, 1] = False
    U = rng.uniform(-1.0, 1.0, size=(n, 3))
    for _ in range(3):
        before, _ = plant.derivative(U)
        plant.substep(U)
        assert np.array_equal(plant.xdot0, before)
    plant.stick[:] = True                                           # all rolling: the fused fast step
    before, _ = plant.derivative(U)
    plant.substep(U)
    assert np.array_equal(plant.xdot0, before)
