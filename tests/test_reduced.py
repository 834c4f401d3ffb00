"""The paper's reduced model (plants.reduced) against independent answers.

- the paper's published eq. 24 numbers (paper-prototype at ω_w = 50.51, ω_f = 628.319 rad/s);
- composite inertias against a parallel-axis computation by hand from the raw TOML;
- eq. 21 against a Lagrangian of chassis + rotor (O fixed, Ω and ω_f held) derived here with sympy;
- eq. 26 (Carlson R_F) against quad of the defining integral and against solve_ivp event times;
- the first-swing verdicts and the reference yaw-rate window against numerical integration of
  eq. 22 (+ O-holding moment) and the friction / motor-torque budget along the trajectory.

The right-hand side used for integration here is written out in this file, not taken from
plants.reduced, so the integrations are an independent check of the closed forms.
"""
from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
import sympy as sp
from scipy.integrate import quad, solve_ivp
from scipy.special import gamma

from plants.reduced import (
    SWITCH_ANGLE, analyse, composite_inertias, eq22_rhs, fall_integral, fall_time, momentum_factor_needed,
    reaches_switch_angle, simulate_eq22, turning_angle, yaw_rate_window, yaw_rate_from_wheel_speed,
    wheel_speed_from_yaw_rate,
)
from plants.vehicle import PRESETS, load_vehicle, preset_path

PAPER_WW = 50.51      # rad/s, the paper's ω_w = 88.4/1.75
PAPER_WF = 628.319    # rad/s, 6,000 rpm as the paper rounds it
RTOL, ATOL = 1e-12, 1e-13


def _raw(name):
    return tomllib.loads(preset_path(name).read_text())


# --- independent integration of eq. 22 ---------------------------------------------------

def _rhs(ci, Om, wf, holding):
    """J θ̈ = (m g h − H Ω + [r m h Ω²]) sinθ + ΔI Ω² sinθ cosθ, written out independently."""
    H = ci.I1p * wf
    hold = ci.r * ci.mh * Om**2 if holding else 0.0

    def f(t, y):
        th, thd = y
        return [thd, ((ci.mh * ci.g - H * Om + hold) * math.sin(th)
                      + ci.dI * Om**2 * math.sin(th) * math.cos(th)) / ci.J]
    return f


def _first_swing(ci, Om, wf, *, holding, stop_at=None, targets=(), t_end=30.0):
    """Integrate from rest at π/2 until the swing turns back (θ̇ = 0 again) or θ = ``stop_at``.

    Returns (sol, event_times) with event_times[i] the first time θ crosses targets[i] downward
    (None if never) and sol.t_events[-1] the turning time.
    """
    f = _rhs(ci, Om, wf, holding)
    if f(0.0, [math.pi / 2, 0.0])[1] >= 0:        # pushed into the floor: never lifts
        return None, [None] * len(targets)
    events = []
    for target in targets:
        ev = (lambda tt: (lambda t, y: y[0] - tt))(target)
        ev.direction = -1
        events.append(ev)
    if stop_at is not None:
        stop = lambda t, y: y[0] - stop_at        # noqa: E731
        stop.terminal, stop.direction = True, -1
        events.append(stop)

    def turn(t, y):
        return y[1]
    turn.terminal, turn.direction = True, 1
    events.append(turn)
    sol = solve_ivp(f, (0.0, t_end), [math.pi / 2, 0.0], method="DOP853", rtol=RTOL, atol=ATOL,
                    events=events, dense_output=True)
    assert sol.status in (0, 1), sol.message
    times = [float(te[0]) if len(te) else None for te in sol.t_events[:len(targets)]]
    return sol, times


def _min_theta(ci, Om, wf, *, holding, stop_at=None):
    sol, _ = _first_swing(ci, Om, wf, holding=holding, stop_at=stop_at)
    return math.pi / 2 if sol is None else float(np.min(sol.y[0]))


# --- the paper's numbers ------------------------------------------------------------------

def test_paper_eq24_numbers():
    a = analyse("paper-prototype", wheel_speed=PAPER_WW, flywheel_speed=PAPER_WF)
    assert f"{a.liftoff_lhs:.4g}" == "3.174e+04"
    assert f"{a.liftoff_rhs:.4g}" == "2.911e+04"
    assert f"{a.liftoff_margin:.4g}" == "1.09" and round(a.liftoff_margin, 3) == 1.090
    # the same from the paper's own list: m = 3.2, g = 9.8, h = 0.198, d = 0.15, I'1 = 3.9997e-4, r = 0.08
    assert a.liftoff_rhs == pytest.approx(3.2 * 9.8 * 0.198 * 0.15 / (3.9997e-4 * 0.08), rel=1e-12)
    assert a.liftoff_lhs == pytest.approx(PAPER_WW * PAPER_WF, rel=1e-15)
    # eq. 24 is eq. 23 with Ω = ω_w r/d: H Ω > m g h
    assert a.yaw_rate == pytest.approx(PAPER_WW * 0.08 / 0.15)
    assert a.gyro_moment / a.gravity_moment == pytest.approx(a.liftoff_margin, rel=1e-12)


def test_wheel_and_yaw_rate_conversion():
    for name in PRESETS:
        r, d = _raw(name)["wheels"]["radius"], _raw(name)["wheels"]["half_track"]
        assert yaw_rate_from_wheel_speed(name, 7.0) == pytest.approx(7.0 * r / d)
        assert wheel_speed_from_yaw_rate(name, yaw_rate_from_wheel_speed(name, 7.0)) == pytest.approx(7.0)


# --- composite inertias -------------------------------------------------------------------

def _parallel_axis(I_cm_diag, m, r):
    r = np.asarray(r, float)
    return np.diag(I_cm_diag) + m * (r @ r * np.eye(3) - np.outer(r, r))


@pytest.mark.parametrize("name", PRESETS)
def test_composite_inertias_by_parallel_axis(name):
    raw = _raw(name)
    c, f, w = raw["chassis"], raw["flywheel"], raw["wheels"]
    Ic = _parallel_axis(c["inertia"], c["mass"], c["com"])
    If = _parallel_axis([f["transverse_inertia"]] * 2 + [f["axial_inertia"]], f["mass"], f["position"])
    ci = composite_inertias(name)
    m = c["mass"] + f["mass"]
    first = c["mass"] * np.asarray(c["com"]) + f["mass"] * np.asarray(f["position"])
    assert ci.m == pytest.approx(m)
    assert ci.mh == pytest.approx(np.linalg.norm(first)) and ci.h == pytest.approx(np.linalg.norm(first) / m)
    assert (ci.I1, ci.I2, ci.I3) == pytest.approx((Ic[0, 0], Ic[1, 1], Ic[2, 2]), rel=1e-12)
    assert ci.I0p == pytest.approx(If[1, 1], rel=1e-12)       # rotor about the axle (body y) through O
    assert ci.I0p == pytest.approx(If[0, 0], rel=1e-12)       # = about body x: the rotor is on the z axis
    assert ci.I1p == f["axial_inertia"]
    assert ci.J == pytest.approx(Ic[1, 1] + If[1, 1], rel=1e-12)
    assert ci.dI == pytest.approx(Ic[0, 0] - Ic[2, 2] + If[1, 1] - f["axial_inertia"], rel=1e-12)
    # Lying at θ = π/2 the vertical is body x; wheels at y = ±d turn about a diameter.
    J_yaw = Ic[0, 0] + If[0, 0] + 2 * (w["transverse_inertia"] + w["mass"] * w["half_track"] ** 2)
    assert ci.J_yaw_lying == pytest.approx(J_yaw, rel=1e-12)
    assert ci.mass_total == pytest.approx(m + 2 * w["mass"])
    assert (ci.r, ci.d, ci.g) == (w["radius"], w["half_track"], raw["gravity"])


def test_reference_numbers_by_hand():
    # chassis 2.8 kg at z = 0.11 m, rotor 0.5 kg at z = 0.12 m (reference.toml)
    ci = composite_inertias("reference")
    assert ci.I1 == pytest.approx(0.018853 + 2.8 * 0.11**2)
    assert ci.I2 == pytest.approx(0.015867 + 2.8 * 0.11**2)
    assert ci.I3 == pytest.approx(0.012133)
    assert ci.I0p == pytest.approx(0.000754 + 0.5 * 0.12**2)
    assert ci.mh == pytest.approx(2.8 * 0.11 + 0.5 * 0.12)


# --- eq. 21 from a Lagrangian derived with sympy ------------------------------------------

@pytest.fixture(scope="module")
def lagrangian_theta_ddot():
    """θ̈(θ, θ̇, Ω, ω_f, ψ, φ, params) of chassis + rotor with O fixed, ψ̇ = Ω and φ̇ = ω_f held.

    Chassis orientation R = Rz(ψ) Ry(θ); the rotor turns by φ about body z relative to the
    chassis, R_rotor = R Rz(φ).  T = Σ ½ m |d(R c)/dt|² + ½ ωᵀ I_cm ω with ω from Rᵀ Ṙ (each
    body about its own CoM, principal axes), V = g Σ m (R c)_z.  No parallel-axis theorem and
    no composite inertia is used, so this checks composite_inertias and eq. 21 together.
    """
    t = sp.Symbol("t")
    th, psi, phi = (sp.Function(n)(t) for n in ("theta", "psi", "phi"))

    def Rz(a):
        return sp.Matrix([[sp.cos(a), -sp.sin(a), 0], [sp.sin(a), sp.cos(a), 0], [0, 0, 1]])

    def Ry(a):
        return sp.Matrix([[sp.cos(a), 0, sp.sin(a)], [0, 1, 0], [-sp.sin(a), 0, sp.cos(a)]])

    def body_rate(R):
        W = R.T * R.diff(t)              # skew matrix of the body-axes angular velocity
        return sp.Matrix([W[2, 1], W[0, 2], W[1, 0]])

    mc, mf, g, Ixx, Iyy, Izz, It, Ia = sp.symbols("m_c m_f g I_xx I_yy I_zz I_t I_a")
    cvec = sp.Matrix(sp.symbols("c_x c_y c_z"))
    pvec = sp.Matrix(sp.symbols("f_x f_y f_z"))
    R = Rz(psi) * Ry(th)
    Rr = R * Rz(phi)
    wc, wr = body_rate(R), body_rate(Rr)
    vc, vp = (R * cvec).diff(t), (R * pvec).diff(t)
    T = sp.Rational(1, 2) * (mc * vc.dot(vc) + (wc.T * sp.diag(Ixx, Iyy, Izz) * wc)[0]
                             + mf * vp.dot(vp) + (wr.T * sp.diag(It, It, Ia) * wr)[0])
    V = g * (mc * (R * cvec)[2] + mf * (R * pvec)[2])
    L = T - V
    EL = L.diff(th.diff(t)).diff(t) - L.diff(th)
    Om, wf, q, qd, qdd, ps, ph = sp.symbols("Omega omega_f q qd qdd ps ph")
    EL = (EL.subs({psi.diff(t, 2): 0, phi.diff(t, 2): 0}).subs({psi.diff(t): Om, phi.diff(t): wf})
          .subs({th.diff(t, 2): qdd}).subs({th.diff(t): qd}).subs({th: q, psi: ps, phi: ph}))
    assert EL.free_symbols.isdisjoint({t})
    a, b = EL.diff(qdd), EL.subs(qdd, 0)            # EL is linear in θ̈
    assert sp.simplify(a.diff(qdd)) == 0
    args = [q, qd, Om, wf, ps, ph, mc, mf, g, Ixx, Iyy, Izz, It, Ia, *cvec, *pvec]
    return sp.lambdify(args, -b / a, "math")


def _vehicles_for_eq21():
    rng = np.random.default_rng(20240521)
    out = [load_vehicle(n) for n in PRESETS]
    base = load_vehicle("reference")
    for _ in range(2):       # perturbed but valid vehicles: other masses, inertias and heights
        s = rng.uniform(0.7, 1.3, size=6)
        out.append(base.replace(**{
            "chassis.mass": 2.8 * s[0], "flywheel.mass": 0.5 * s[1],
            "chassis.inertia": (0.018853 * s[2], 0.015867 * s[3], 0.012133 * s[2]),
            "chassis.com": (0.0, 0.0, 0.11 * s[4]), "flywheel.position": (0.0, 0.0, 0.12 * s[5]),
            "flywheel.axial_inertia": 0.0015 * s[1], "flywheel.transverse_inertia": 0.000754 * s[1]}))
    return out


@pytest.mark.parametrize("vehicle", _vehicles_for_eq21(), ids=lambda v: f"{v.name}-{v.chassis.mass:.3f}")
def test_eq21_equals_sympy_lagrangian(lagrangian_theta_ddot, vehicle):
    v = vehicle
    c, f = v.chassis, v.flywheel
    params = [c.mass, f.mass, v.gravity, *c.inertia, f.transverse_inertia, f.axial_inertia, *c.com, *f.position]
    ci = composite_inertias(v)
    rng = np.random.default_rng(7)
    for _ in range(25):
        th, thd = rng.uniform(-math.pi, math.pi), rng.uniform(-5, 5)
        Om, wf = rng.uniform(-10, 10), rng.uniform(-1200, 1200)
        ps, ph = rng.uniform(0, 2 * math.pi, size=2)       # the result must not depend on them
        want = lagrangian_theta_ddot(th, thd, Om, wf, ps, ph, *params)
        got = eq22_rhs(ci, Om, wf)(0.0, [th, thd])[1]
        assert got == pytest.approx(want, rel=1e-9, abs=1e-9 * (1 + abs(want)))


def test_holding_moment_is_the_only_difference():
    ci = composite_inertias("reference")
    for th in (0.3, 1.0, 1.5):
        d = eq22_rhs(ci, 5.0, 1000.0, holding=True)(0, [th, 0.0])[1] - eq22_rhs(ci, 5.0, 1000.0)(0, [th, 0.0])[1]
        assert d == pytest.approx(ci.r * ci.mh * 25.0 * math.sin(th) / ci.J, rel=1e-12)


# --- eq. 26 -------------------------------------------------------------------------------

def _F_quad(theta, k2):
    """The defining integral ∫_θ^{π/2} dβ/√(cosβ − k² cos²β), by quad.

    β = π/2 − u² removes the 1/√ endpoint singularity at π/2; the part below 0 (past the
    upright) is smooth and integrated directly.
    """
    def g(u):
        c = math.sin(u * u)            # cos(π/2 − u²)
        return 2 * u / math.sqrt(c * (1 - k2 * c))
    top = max(theta, 0.0)
    val, err = quad(g, 0.0, math.sqrt(math.pi / 2 - top), epsabs=0, epsrel=1e-13, limit=200)
    if theta < 0:
        v2, _ = quad(lambda b: 1 / math.sqrt(math.cos(b) - k2 * math.cos(b) ** 2), theta, 0.0,
                     epsabs=0, epsrel=1e-13)
        val += v2
    return val


@pytest.mark.parametrize("k2", [-0.8, 0.0, 0.3, 0.7, 0.99])
@pytest.mark.parametrize("theta", [0.0, 0.05, math.radians(10), 0.7, 1.3, 1.55, -0.2, -1.0])
def test_F_matches_quad(theta, k2):
    F = fall_integral(theta, k2)
    assert F == pytest.approx(_F_quad(theta, k2), rel=1e-11)


def test_F_closed_forms_and_domain():
    # k = 0: F(0) = ∫_0^{π/2} cos^{-1/2} β dβ = Γ(1/4)² / (2 √(2π))
    assert fall_integral(0.0, 0.0) == pytest.approx(gamma(0.25) ** 2 / (2 * math.sqrt(2 * math.pi)), rel=1e-14)
    assert fall_integral(math.pi / 2, 0.5) == 0.0
    # k² > 1: turns back at cosθ = 1/k²; defined before it, not after
    assert fall_integral(math.acos(1 / 1.5) + 0.01, 1.5) == pytest.approx(_F_quad(math.acos(1 / 1.5) + 0.01, 1.5),
                                                                          rel=1e-10)
    assert fall_integral(math.acos(1 / 1.5) - 0.01, 1.5) is None
    assert fall_integral(-0.1, 1.0) is None            # k² = 1: the upright is reached only as t → ∞
    assert fall_integral(2.0, 0.0) is None and fall_integral(-2.0, 0.0) is None


CASES = [  # (vehicle, Ω rad/s, ω_f rad/s) at which the first swing reaches the upright
    ("reference", 3.0, 1047.2), ("reference", 5.6, 1047.2), ("reference", 8.0, 1047.2),
    ("reference", 4.0, 800.0), ("reference", 7.0, 1256.6),
    ("paper-prototype", 6.9, 8 * PAPER_WF),
]


@pytest.mark.parametrize("holding", [False, True])
@pytest.mark.parametrize("name,Om,wf", CASES)
def test_eq26_time_equals_integrated_time(name, Om, wf, holding):
    ci = composite_inertias(name)
    targets = [SWITCH_ANGLE, 0.0, -SWITCH_ANGLE, 1.0]
    sol, times = _first_swing(ci, Om, wf, holding=holding, targets=targets, stop_at=-SWITCH_ANGLE - 0.01)
    assert all(t is not None for t in times), f"case does not reach the upright: {times}"
    for theta, t_num in zip(targets, times):
        t26 = fall_time(ci, Om, wf, theta, holding=holding)
        assert t26 == pytest.approx(t_num, rel=1e-6), (theta, t26, t_num)
    assert fall_time(ci, Om, wf, math.pi / 2, holding=holding) == 0.0


def test_fall_time_none_when_never_reached():
    ci = composite_inertias("paper-prototype")
    Om = PAPER_WW * ci.r / ci.d
    assert fall_time(ci, Om, PAPER_WF, SWITCH_ANGLE) is None                      # turns back first
    assert fall_time(ci, Om, PAPER_WF, math.radians(89.0)) is None
    assert fall_time(ci, Om, PAPER_WF, math.radians(89.6)) is not None            # before the turn
    assert fall_time(ci, Om, PAPER_WF, math.radians(89.6), holding=True) is None  # held O: no lift-off
    assert fall_time(ci, 1.0, PAPER_WF, 1.0) is None                              # eq. 24 fails


@pytest.mark.parametrize("name,Om,wf,holding", [
    ("paper-prototype", PAPER_WW * 0.08 / 0.15, PAPER_WF, False),
    ("paper-prototype", 6.9, 6 * PAPER_WF, True),
    ("reference", 2.45, 1047.2, True),     # just above lift-off with O held
    ("reference", 28.0, 1047.2, True),     # above the first-swing upper root
])
def test_turning_angle_matches_integration(name, Om, wf, holding):
    ci = composite_inertias(name)
    sol, _ = _first_swing(ci, Om, wf, holding=holding)
    assert sol is not None and len(sol.t_events[-1]) == 1, "expected the swing to turn back"
    th_turn = float(sol.y_events[-1][0][0])
    assert turning_angle(ci, Om, wf, holding=holding) == pytest.approx(th_turn, abs=1e-8)
    assert th_turn > SWITCH_ANGLE


# --- paper-prototype: eq. 24 holds, the first swing fails ---------------------------------

def test_paper_prototype_lifts_off_but_does_not_reach_10_degrees():
    a = analyse("paper-prototype", wheel_speed=PAPER_WW, flywheel_speed=PAPER_WF)
    ci = composite_inertias("paper-prototype")
    Om = a.yaw_rate
    assert a.liftoff_margin > 1.0
    assert not a.reaches_switch_angle_eq22 and not a.reaches_switch_angle
    assert a.switching_time_s is None and a.switching_time_eq22_s is None
    # eq. 22 alone: numerically it turns back a fraction of a degree off the floor
    th_min = _min_theta(ci, Om, PAPER_WF, holding=False)
    assert math.degrees(th_min) > 89.0
    assert a.turning_angle_deg_eq22 == pytest.approx(math.degrees(th_min), abs=1e-6)
    # with the O-holding moment it is pushed into the floor from the start
    assert _rhs(ci, Om, PAPER_WF, True)(0, [math.pi / 2, 0.0])[1] > 0
    assert a.turning_angle_deg == 90.0
    # the verdict names both culprits, with the numbers
    v = a.verdict
    assert "satisfies eq. 24" in v and "1.090" in v
    assert "yaw centrifugal term" in v and f"{ci.dI * Om**2:.3g} N m" in v
    assert f"{math.degrees(th_min):.2f} deg" in v
    assert "O-holding moment" in v and f"{ci.r * ci.mh * Om**2:.3g} N m" in v
    assert "does not lift off at all once O is held" in v
    assert "friction limit" in v                      # 26.9 rad/s is far above what the ground can hold


def test_paper_prototype_momentum_factor_is_tight():
    """The flywheel-momentum factor in the verdict, checked by integrating at many Ω."""
    ci = composite_inertias("paper-prototype")
    need, Om_best = momentum_factor_needed(ci, PAPER_WF)
    assert 5 < need < 10
    # a little more momentum than needed reaches 10° at Ω*, with O held ...
    assert _min_theta(ci, Om_best, 1.01 * need * PAPER_WF, holding=True, stop_at=SWITCH_ANGLE) <= SWITCH_ANGLE + 1e-9
    # ... a little less reaches it at no yaw rate at all
    for Om in np.linspace(0.5, 30.0, 40):
        assert _min_theta(ci, Om, 0.99 * need * PAPER_WF, holding=True, stop_at=SWITCH_ANGLE) > SWITCH_ANGLE


# --- reference: the yaw-rate window, checked without the window code ---------------------

@pytest.fixture(scope="module")
def ref():
    v = load_vehicle("reference")
    a = analyse(v)
    lo, hi = a.yaw_rate_window
    return v, composite_inertias(v), a, lo, hi


def _holding_budget(v, ci, Om, wf):
    """Max over the first swing of the centripetal demand m h Ω² sinθ (N) and per-wheel torque (N m)."""
    sol, _ = _first_swing(ci, Om, wf, holding=True, stop_at=SWITCH_ANGLE)
    th = np.linspace(sol.t[0], sol.t[-1], 2001)
    F = ci.mh * Om**2 * np.sin(sol.sol(th)[0])
    return float(F.max()), float(ci.r * F.max() / 2)      # two wheels share F


def test_reference_window_is_printed_and_sane(ref):
    v, ci, a, lo, hi = ref
    assert a.reaches_switch_angle and lo < a.yaw_rate < hi
    assert 1.0 < lo < hi < 20.0
    w = yaw_rate_window(v)
    assert (w.lo, w.hi) == (lo, hi) and a.binding_limit == w.binding_limit
    assert a.wheel_speed_window == pytest.approx((lo * ci.d / ci.r, hi * ci.d / ci.r))


def test_reference_reaches_10_degrees_inside_the_window(ref):
    v, ci, a, lo, hi = ref
    wf = v.flywheel.nominal_speed
    for Om in np.concatenate([[lo * 1.002], np.linspace(lo, hi, 8)[1:]]):
        assert _min_theta(ci, Om, wf, holding=True, stop_at=SWITCH_ANGLE) <= SWITCH_ANGLE + 1e-9, Om
        assert reaches_switch_angle(v, Om, wf)


def test_reference_misses_10_degrees_below_the_window(ref):
    v, ci, a, lo, hi = ref
    wf = v.flywheel.nominal_speed
    for Om in (lo * 0.998, lo * 0.9, lo * 0.5):
        assert _min_theta(ci, Om, wf, holding=True) > SWITCH_ANGLE, Om
        assert not reaches_switch_angle(v, Om, wf)


def test_reference_ground_and_motor_budget_at_the_upper_edge(ref):
    v, ci, a, lo, hi = ref
    wf = v.flywheel.nominal_speed
    muN = v.ground.friction * v.total_mass * v.gravity          # N = total weight
    tau = v.motors.wheel.torque_limit
    F_hi, tau_hi = _holding_budget(v, ci, hi, wf)
    assert F_hi <= muN and tau_hi <= tau
    assert hi * ci.d / ci.r <= v.motors.wheel.speed_limit
    # the demand peaks at the start (θ = π/2) and the edge is close to the friction bound
    assert F_hi == pytest.approx(ci.mh * hi**2, rel=1e-9)
    assert F_hi > 0.95 * min(muN, 2 * tau / ci.r)
    # just above the window the swing still reaches 10°, but O can no longer be held
    Om = 1.02 * hi
    assert _min_theta(ci, Om, wf, holding=True, stop_at=SWITCH_ANGLE) <= SWITCH_ANGLE + 1e-9
    F_out, tau_out = _holding_budget(v, ci, Om, wf)
    assert F_out > muN or tau_out > tau
    assert not reaches_switch_angle(v, Om, wf)


def test_analyse_switching_time_matches_integration(ref):
    v, ci, a, lo, hi = ref
    _, (t_s,) = _first_swing(ci, a.yaw_rate, a.flywheel_speed, holding=True, targets=[SWITCH_ANGLE])
    assert a.switching_time_s == pytest.approx(t_s, rel=1e-6)
    _, (t_0,) = _first_swing(ci, a.yaw_rate, a.flywheel_speed, holding=False, targets=[0.0])
    assert a.first_rise_time_s == pytest.approx(t_0, rel=1e-6)


def test_simulate_eq22_agrees_with_fall_time(ref):
    v, ci, a, lo, hi = ref
    t, th, thd = simulate_eq22(v, a.yaw_rate, a.flywheel_speed, 0.5, holding=True, n_eval=5001)
    t_s = fall_time(ci, a.yaw_rate, a.flywheel_speed, SWITCH_ANGLE, holding=True)
    i = int(np.argmax(th <= SWITCH_ANGLE))
    assert t[i - 1] < t_s <= t[i]


# --- the window for a body with negative ΔI (no first-swing upper bound) ------------------

def test_window_with_negative_delta_I():
    # a wide, flat chassis: I3 large, so ΔI < −2 r m h / cosθ_s and ΔI Ω² helps the rise
    v = load_vehicle("reference").replace(**{"chassis.inertia": (0.01, 0.16, 0.16)})
    ci = composite_inertias(v)
    assert ci.r * ci.mh + 0.5 * ci.dI * math.cos(SWITCH_ANGLE) < 0
    w = yaw_rate_window(v)
    assert w.lo is not None and w.binding_limit in ("friction", "wheel_torque", "wheel_speed")
    wf = v.flywheel.nominal_speed
    for Om in np.linspace(w.lo * 1.002, w.hi, 5):
        assert _min_theta(ci, Om, wf, holding=True, stop_at=SWITCH_ANGLE) <= SWITCH_ANGLE + 1e-9
    assert _min_theta(ci, 0.99 * w.lo, wf, holding=True) > SWITCH_ANGLE
    assert all(math.isfinite(x) for x in w.limits.values())


# --- bad operating points -------------------------------------------------------------------

def test_analyse_rejects_non_finite_speeds():
    from plants.checks import InputError
    with pytest.raises(InputError, match="wheel_speed"):
        analyse("reference", wheel_speed=float("nan"))
    with pytest.raises(InputError, match="flywheel_speed"):
        analyse("reference", flywheel_speed=float("inf"))


def test_analyse_without_flywheel_momentum():
    a = analyse("reference", flywheel_speed=0.0)
    assert not a.reaches_switch_angle and a.liftoff_margin == 0.0
    assert a.momentum_factor_needed == math.inf and a.to_json()["momentum_factor_needed"] is None
    assert "no momentum" in a.verdict
