"""Issue 7: tilt-up law, handover set, supervisor and the firmware-rate closed loop.

Unit checks compare against independent answers (the pitch model the law inverts, closed-form
ellipsoid extents, the nonlinear balance dynamics, the impulse-energy theorem); the closed-loop runs
are real simulations of the nonlinear plant with sensors and estimator, batched where they can be.
"""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from controllers.handover import largest_level, verify_level
from controllers.supervisor import HandoverRule, Mode, Supervisor, SupervisorSettings
from controllers.tiltup import TiltupLaw, TiltupState, design_tiltup, tiltup_step, yaw_rate_command
from plants import state as S
from plants.disturbance import apply_push, push_velocity_change
from plants.multibody import PlantModel, energy, rolling_state
from plants.scenario import resting_state
from plants.sensors import trial_generators
from verification.closed_loop import CommandDelay, LoopSettings, Push
from verification.metrics import handover_details, mode_timeline, trial_metrics
from verification.requirements import Requirements, margins
from verification.system import build_system, controller_design

NOMINAL_WF = 1047.2


# --- tilt-up law ---------------------------------------------------------------------------------

def test_yaw_rate_command_inverts_the_pitch_model():
    """Plugging Ω_c back into J θ̈ = sinθ (mgh − HΩ + cΩ²cosθ) gives the shaped acceleration."""
    p = design_tiltup("reference")
    th = np.radians([80.0, 60.0, 40.0, 25.0, -50.0])
    thd = np.array([-0.5, -0.3, 0.2, -0.1, 0.4])
    pint = np.array([0.0, 0.05, -0.05, 0.0, 0.0])
    wf = np.full(5, NOMINAL_WF)
    om = yaw_rate_command(th, thd, pint, wf, p)
    H = p.I_fly * wf
    thdd = np.sin(th) * (p.mgh - H * om + p.c * om ** 2 * np.cos(th)) / p.J
    e = th - np.sign(th) * p.target_angle
    from controllers.tiltup import rate_reference
    want = -p.kd * (thd - rate_reference(th, p)) - p.ki * pint
    np.testing.assert_allclose(thdd, want, rtol=1e-9, atol=1e-9)
    # on the lifting branch H Ω > m g h (the smaller root)
    assert np.all(H * om > p.mgh)


def test_tiltup_pure_step_equals_wrapper_and_respects_limits():
    p = design_tiltup("reference")
    rng = np.random.default_rng(3)
    n = 7
    law = TiltupLaw(p)
    law.reset(n)
    st = TiltupState(np.zeros(n), np.zeros(n), np.zeros(n))
    for _ in range(50):
        args = (rng.uniform(-1.6, 1.6, n), rng.normal(0, 2, n), rng.uniform(0, 8, n), rng.normal(0, 0.5, n),
                rng.uniform(500, 1200, n))
        st, out = tiltup_step(st, *args, p)
        out2 = law.step(*args)
        np.testing.assert_array_equal(out.command, out2.command)
        assert np.all(np.abs(out.command) <= p.torque_limit + 1e-15)
        assert np.all((out.yaw_rate_command >= 0) & (out.yaw_rate_command <= p.yaw_rate_max))
    np.testing.assert_array_equal(st.yaw_integral, law.state.yaw_integral)


# --- handover set ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def design():
    return controller_design("reference")


def test_handover_set_inside_9_degrees_and_verified(design):
    """The set stops the estimator's 1° allowance short of the 10° linearisation bound (controllers/handover.py)."""
    hs = design.handover
    assert hs.theta_max == pytest.approx(math.radians(9.0), rel=1e-12)
    assert np.all(hs.rho > 0) and np.all(hs.rho <= hs.rho_theta * (1 + 1e-12))
    sch = design.balance.schedule
    j = int(np.argmin(np.abs(sch.flywheel_speed - NOMINAL_WF)))
    for i, om in enumerate(hs.yaw_rate):
        S_ = hs.S[i]
        # the largest |θ| on {xᵀSx = ρ}: closed form vs the maximiser x* = ρ S⁻¹e/√(ρ eᵀS⁻¹e)
        Sinv = np.linalg.inv(S_)
        e = np.zeros(S_.shape[0]); e[1] = 1.0
        xstar = math.sqrt(hs.rho[i]) * Sinv @ e / math.sqrt(e @ Sinv @ e)
        assert xstar @ S_ @ xstar == pytest.approx(hs.rho[i], rel=1e-9)
        assert abs(xstar[1]) <= math.radians(9.0) * (1 + 1e-9)
    # V decreases on an independent sample (other seed) at the verified level
    from plants.linearise import linearise, operating_point
    node = sch.node(int(np.argmin(np.abs(sch.yaw_rate - 3.0))), j)
    lm = linearise("reference", operating_point("reference", node["yaw_rate"], node["flywheel_speed"]))
    u_max = np.array([1.2, 1.2, 0.2])
    rho = hs.value(np.zeros((1, 6)), np.array([node["yaw_rate"]]))[1][0]
    chk = verify_level(np.asarray(lm.discrete.A), np.asarray(lm.discrete.B), node["K"], node["S"], node["u_eq"],
                       u_max, rho, samples=3000, rng=np.random.default_rng(99))
    assert chk.violations == 0 and chk.worst_ratio < 1
    # and a level far beyond it is refuted by the same check (the check can fail)
    big = verify_level(np.asarray(lm.discrete.A), np.asarray(lm.discrete.B), node["K"], node["S"], node["u_eq"],
                       u_max, 400 * rho, samples=3000, rng=np.random.default_rng(99))
    assert big.violations > 0


def test_states_in_the_handover_set_are_caught_by_the_nonlinear_balance_loop(design):
    """Boundary states of the set, on the nonlinear (CasADi) balance dynamics with saturated LQR."""
    from plants.linearise import balance_dynamics, simulate_sampled
    sch = design.balance.schedule
    hs = design.handover
    om = 0.0
    K, x_eq, u_eq = sch.gain(np.array([om]), np.array([NOMINAL_WF]))
    S_ = sch.lyapunov(np.array([om]), np.array([NOMINAL_WF]))[0]
    rho = hs.value(np.zeros((1, 6)), np.array([om]))[1][0]
    rng = np.random.default_rng(5)
    z = rng.standard_normal((40, 6))
    z /= np.sqrt(np.einsum("ni,ij,nj->n", z, S_, z))[:, None]
    x0 = x_eq[0] + math.sqrt(rho) * z
    dyn = balance_dynamics("reference")
    x, u = simulate_sampled(dyn, x0, K[0], x_eq[0], u_eq[0], dt=0.002, steps=1500, u_max=np.array([1.2, 1.2, 0.2]))
    assert np.all(np.abs(x0[:, 1] - x_eq[0, 1]) <= math.radians(9) + 1e-9)
    assert np.max(np.abs(x[-1, :, 1])) < math.radians(0.5)      # all caught and settled
    assert np.max(np.abs(x[:, :, 1])) < math.radians(30)


# --- loop pieces ----------------------------------------------------------------------------------

def test_command_delay_is_a_per_trial_fifo():
    d = CommandDelay(np.array([0, 1, 2]))
    d.reset(3)
    seq = np.arange(1, 6, dtype=float)
    outs = [d.step(np.full((3, 3), s))[:, 0] for s in seq]
    outs = np.array(outs)
    np.testing.assert_array_equal(outs[:, 0], seq)
    np.testing.assert_array_equal(outs[:, 1], [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(outs[:, 2], [0, 0, 1, 2, 3])


def test_push_obeys_the_impulse_energy_theorem():
    """From rest, the kinetic energy after an impulse P is ½ P · v_point⁺ (Kelvin), and rolling holds."""
    m = PlantModel.from_vehicle("reference", 3)
    x = np.stack([rolling_state(m.p[0], theta=th, flywheel_speed=NOMINAL_WF) for th in (0.0, 0.1, -0.2)])
    P = np.array([[0.3, 0.0, 0.0], [0.5, 0.0, 0.1], [-0.2, 0.0, 0.0]])
    point = np.array([0.0, 0.0, 0.2])
    x2 = apply_push(x, P, point, m)
    dT = energy(x2, m.p)[0] - energy(x, m.p)[0]
    # point velocity after the push, heading frame, from the state (O moves with v, the body pitches)
    th, v, thd = x2[:, S.THETA], x2[:, S.V], x2[:, S.THETA_DOT]
    vp = np.stack([v + point[2] * np.cos(th) * thd, np.zeros(3), -point[2] * np.sin(th) * thd], axis=1)
    np.testing.assert_allclose(dT, 0.5 * np.sum(P * vp, axis=1), rtol=1e-9)
    r, dd = 0.08, 0.15
    np.testing.assert_allclose(x2[:, S.WL_SPEED], (x2[:, S.V] - dd * x2[:, S.YAW_RATE]) / r - x2[:, S.THETA_DOT])


class _Est:
    def __init__(self, theta, theta_dot, yaw_rate=0.0):
        n = theta.shape[0]
        self.theta, self.theta_dot = theta, theta_dot
        self.yaw_rate = np.full(n, yaw_rate)
        self.forward_speed = np.zeros(n)
        self.still = np.ones(n, bool)        # the rest detector's flag: gyro calibrated before TILT_UP


def test_supervisor_cannot_chatter_on_a_noisy_guard(design):
    """θ̂ dithering across the 10° rule and the 30° fall threshold: switches respect the dwell time."""
    st = SupervisorSettings(handover_rule=HandoverRule.ANGLE)
    from controllers.balance import ScheduledLqr
    sup = Supervisor(st, design.tiltup, ScheduledLqr(design.balance.schedule, brake_rate=1.0, dt=0.002),
                     design.handover)
    n = 4
    sup.reset(n)
    rng = np.random.default_rng(1)
    modes = []
    for k in range(3000):
        t = k * 0.002
        base = math.radians(10.0) if t < 3 else math.radians(30.0)
        th = base + rng.normal(0, math.radians(2.0), n)
        out = sup.step(_Est(th, rng.normal(0, 0.05, n)), np.full(n, NOMINAL_WF))
        modes.append(out.mode.copy())
        assert np.all(np.abs(out.command) <= design.tiltup.torque_limit + 1e-12)
    modes = np.array(modes)
    for i in range(n):
        ch = np.flatnonzero(np.diff(modes[:, i]) != 0)
        assert np.all(np.diff(ch) * 0.002 >= st.dwell_s - 1e-9)
        assert Mode.BALANCE in modes[:, i]


# --- closed-loop runs -----------------------------------------------------------------------------

PUSH_TIP = 1.6      # N s at the CoM height (0.11 m): tips the reference vehicle over (1.0 N s it catches)


@pytest.fixture(scope="module")
def batch_lyapunov(design):
    """Three trials from lying (flywheel pre-spun): nominal; a shove that tips it over; one sample of delay."""
    n = 3
    loop = LoopSettings(duration=16.0)
    system = build_system(design, n=n, loop=loop, delay_samples=np.array([0, 0, 1]))
    x0 = np.tile(resting_state("reference", flywheel_speed=NOMINAL_WF), (n, 1))
    push = Push(impulse=np.array([[0, 0, 0], [PUSH_TIP, 0, 0], [0, 0, 0]], float), point=np.array([0, 0, 0.11]),
                delay=np.array([np.nan, 1.0, np.nan]))
    return system.run(x0, trial_generators(11, n), push=push)


@pytest.fixture(scope="module")
def run_angle_rule(design):
    loop = LoopSettings(duration=8.0, delay_samples=1)
    system = build_system(design, n=1, loop=loop, supervisor=SupervisorSettings(handover_rule=HandoverRule.ANGLE))
    x0 = resting_state("reference", flywheel_speed=NOMINAL_WF)[None]
    return system.run(x0, trial_generators(11, 3)[2:3])


def _metrics(log, i):
    return trial_metrics(log, i, Requirements(), torque_limit=1.2, torque_rate_limit=20.0)


def test_reference_stands_up_and_balances_for_10_s_lqr(batch_lyapunov):
    log = batch_lyapunov
    m = _metrics(log, 0)
    tl = mode_timeline(log, 0)
    assert [md for _, md in tl] == [Mode.LYING, Mode.SPIN_UP, Mode.TILT_UP, Mode.BALANCE]
    assert m["handover_count"] == 1 and m["chatter_count"] == 0
    t_h = m["handover_time_s"]
    assert log.t[-1] - t_h >= 10.0
    theta = log.x[:, 0, S.THETA]
    after = log.t >= t_h
    assert np.max(np.abs(theta[after])) < math.radians(10)
    assert np.max(np.abs(theta[log.t > t_h + 2])) < math.radians(2)
    # the yaw is braked to zero in BALANCE
    assert abs(log.x[-1, 0, S.YAW_RATE]) < 0.05
    # bounded command jump at the switch: ≤ 10 % of the wheel torque limit (measured ~0.02 N m)
    h = handover_details(log, 0)
    assert max(h["jump_Nm"][:2]) <= 0.1 * 1.2
    failing = {k: v for k, v in margins(m, Requirements()).items() if v is not None and v < 0}
    assert not failing, (failing, m)


def test_shove_tips_it_over_and_it_recovers(batch_lyapunov):
    log = batch_lyapunov
    seq = [md for _, md in mode_timeline(log, 1)]
    assert seq[:4] == [Mode.LYING, Mode.SPIN_UP, Mode.TILT_UP, Mode.BALANCE]
    assert Mode.FALLEN in seq
    k_fall = seq.index(Mode.FALLEN)
    assert seq[k_fall:] == [Mode.FALLEN, Mode.LYING, Mode.SPIN_UP, Mode.TILT_UP, Mode.BALANCE]
    assert log.pushed[:, 1].sum() == 1
    m = _metrics(log, 1)
    assert m["fell_in_balance"] == 1 and m["handover_count"] == 2
    assert abs(log.x[-1, 1, S.THETA]) < math.radians(5)      # balancing again at the end


def test_angle_rule_with_delay_is_measurably_worse(batch_lyapunov, run_angle_rule):
    ly = _metrics(batch_lyapunov, 2)
    an = _metrics(run_angle_rule, 0)
    hl, ha = handover_details(batch_lyapunov, 2), handover_details(run_angle_rule, 0)
    print("verified set, delay 1:", ly, hl)
    print("10° rule, delay 1:", an, ha)
    assert ly["handover_count"] == 1 and an["handover_count"] >= 1
    # the angle rule switches earlier, farther from the equilibrium: a larger state at the switch,
    # a larger peak after it and a longer settling
    assert ha["lyapunov"] > hl["lyapunov"]
    assert an["peak_abs_theta_after_switch_rad"] > ly["peak_abs_theta_after_switch_rad"]
    assert (an["settling_time_s"] or math.inf) > ly["settling_time_s"]


def test_paper_prototype_reports_that_it_cannot_stand_up():
    r = subprocess.run([sys.executable, "-m", "verification.cli", "run", "paper-prototype", "--duration", "3",
                        "--flywheel-speed", "628.32"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert "cannot lift off" in r.stdout and "eq. 24" in r.stdout
    assert "did not stand up" in r.stdout


def test_reference_stands_up_and_balances_for_10_s_mpc(design):
    from controllers.balance import SolverStatus
    from verification.system import ControllerKind
    system = build_system(design, n=1, controller=ControllerKind.MPC, loop=LoopSettings(duration=15.0))
    x0 = resting_state("reference", flywheel_speed=NOMINAL_WF)[None]
    log = system.run(x0, trial_generators(12, 1))
    m = _metrics(log, 0)
    assert [md for _, md in mode_timeline(log, 0)] == [Mode.LYING, Mode.SPIN_UP, Mode.TILT_UP, Mode.BALANCE]
    assert m["handover_count"] == 1 and log.t[-1] - m["handover_time_s"] >= 10.0
    after = log.t >= m["handover_time_s"]
    assert np.max(np.abs(log.x[after, 0, S.THETA])) < math.radians(10)
    assert np.all(np.abs(log.command[:, 0]) <= design.tiltup.torque_limit + 1e-12)
    assert max(handover_details(log, 0)["jump_Nm"][:2]) <= 0.1 * 1.2
    # every BALANCE step was an MPC solve (status logged per step; a fallback would be counted here)
    st = log.status[after, 0]
    assert np.all(st != SolverStatus.INACTIVE)
    fallbacks = int(np.count_nonzero(st == SolverStatus.FALLBACK))
    assert fallbacks == int(system.supervisor.balance.fallbacks[0])
    assert fallbacks <= 0.01 * st.size
