"""tests: the tilt-up law with an optimised trajectory as feed-forward (controllers/tiltup.py, issue 5 item 3).

Independent answers: the sampled feed-forward against ``TiltupTrajectory.reference`` (and θ̈_r
against a finite difference of it); on the reference the law must give back the optimiser's own
torques and yaw rate (the model residual ρ makes the inversion exact there); the pure step against
the stateful wrapper and a batch of 3 against each trial alone, bit for bit; the default law
(no feed-forward) against outputs saved from the code before the feed-forward existed
(tests/data/tiltup_law_default.npz: inputs and outputs of 40 steps × 6 trials of ``tiltup_step`` at
commit 8f181e7, reference vehicle); the closed loop on the nonlinear plant with sensors and
estimator (verification.system.build_system), where the body must hand over to BALANCE and θ(τ)
must stay within a band of θ_r(τ).

The trajectory is the time optimum of the reference vehicle on the default grid (~8 s of ipopt,
once per module), to the final set θ ≤ θ_t = 5°, |θ̇| ≤ 0.1 rad/s, |v| ≤ 0.1 m/s instead of the
optimiser's default 10°, 0.5 rad/s, 0.5 m/s: the default corner lies at V ≈ 8 ρ of the verified
handover set, and its end (θ̇ = +0.5 rad/s away from the upright) is left to the shaped approach,
which loses the body there (measured, seed 0: no handover within 4 s of the start of TILT_UP).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from controllers.balance import ScheduledLqr
from controllers.supervisor import Mode, Supervisor, SupervisorSettings
from controllers.tiltup import (TiltupError, TiltupLaw, TiltupState, check_feedforward,
                                feedforward_from_trajectory, tiltup_step)
from controllers.trajectory import Objective, OptimiserSettings, optimise_tiltup
from plants import state as S
from plants.checks import InputError
from plants.scenario import resting_state
from plants.sensors import trial_generators
from verification.cli import main
from verification.closed_loop import LoopSettings
from verification.metrics import handover_details, mode_timeline
from verification.system import build_system, controller_design, feedforward_gain, trajectory_feedforward

DATA = Path(__file__).parent / "data" / "tiltup_law_default.npz"
NOMINAL_WF = 1047.2
FINAL_SET = OptimiserSettings(final_theta_max=math.radians(5.0), final_theta_dot=0.1, final_forward_speed=0.1)
#: stated band of |θ − θ_r(τ)| during the tilt-up (measured 0.26–0.34° on 6 seeds; 1° leaves room for noise)
TRACKING_BAND = math.radians(1.0)
SEEDS = 11


@pytest.fixture(scope="module")
def design():
    return controller_design("reference")


@pytest.fixture(scope="module")
def traj():
    tr = optimise_tiltup("reference", objective=Objective.TIME, settings=FINAL_SET)
    assert tr.success, tr.status
    return tr


@pytest.fixture(scope="module")
def ff(design, traj):
    return trajectory_feedforward(design, traj)


# --- sampling and refusals --------------------------------------------------------------------------

def test_samples_equal_the_trajectory_reference(traj):
    dt = 0.002
    f = feedforward_from_trajectory(traj, dt)
    K = f.samples
    assert f.duration <= traj.final_time < f.duration + dt
    t = np.arange(K) * dt
    x, u = traj.reference(t)
    for name, col in (("theta", S.THETA), ("theta_dot", S.THETA_DOT), ("yaw_rate", S.YAW_RATE),
                      ("forward_speed", S.V), ("flywheel_speed", S.FW_SPEED)):
        np.testing.assert_array_equal(getattr(f, name), x[:, col], err_msg=name)
    np.testing.assert_array_equal(f.torque, u)
    # θ̈_r is the slope of the interpolated θ̇_r just after τ_k: a forward difference of reference()
    h = 1e-7
    fd = (traj.reference(t + h)[0][:, S.THETA_DOT] - x[:, S.THETA_DOT]) / h
    np.testing.assert_allclose(f.theta_ddot[:-1], fd[:-1], rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(f.gain, np.zeros(3))
    assert not f.theta.flags.writeable and not f.torque.flags.writeable


def test_refuses_failed_foreign_and_mismatched_trajectories(design, traj):
    p = design.tiltup
    failed = dataclasses.replace(traj, success=False, status="Infeasible_Problem_Detected")
    with pytest.raises(TiltupError, match="Infeasible_Problem_Detected"):
        feedforward_from_trajectory(failed, p.dt)
    with pytest.raises(InputError, match="not solved"):
        trajectory_feedforward(design, failed)
    with pytest.raises(TiltupError, match="another vehicle"):
        feedforward_from_trajectory(traj, p.dt, vehicle="paper-prototype")
    foreign = dataclasses.replace(feedforward_from_trajectory(traj, p.dt), vehicle="paper-prototype")
    with pytest.raises(InputError, match="another vehicle"):
        build_system(design, n=1, feedforward=foreign)
    f = feedforward_from_trajectory(traj, p.dt)
    # flywheel at the start: 4 % off is accepted, 6 % refused (by the law itself)
    TiltupLaw(p, dataclasses.replace(f, flywheel_speed=f.flywheel_speed * 1.04))
    with pytest.raises(TiltupError, match="flywheel speed at the start"):
        TiltupLaw(p, dataclasses.replace(f, flywheel_speed=f.flywheel_speed * 0.94))
    with pytest.raises(TiltupError, match="control period"):
        check_feedforward(feedforward_from_trajectory(traj, 2 * p.dt), p)
    with pytest.raises(TiltupError, match="one side"):
        dataclasses.replace(f, theta=np.where(np.arange(f.samples) == 3, -0.1, f.theta))
    with pytest.raises(TiltupError, match="NaN"):
        dataclasses.replace(f, yaw_rate=np.full(f.samples, np.nan))
    with pytest.raises(TiltupError, match="shape"):
        dataclasses.replace(f, torque=f.torque[:, :2])


def test_tracking_gain_is_the_balance_lqr_common_mode_row(design, ff):
    """τ_c = −½ (K_L + K_R)·x̃: the LQR's own command for a pure (θ, v, θ̇) offset, through the schedule."""
    sch = design.balance.schedule
    K, x_eq, u_eq = sch.gain(np.array([0.0]), np.array([NOMINAL_WF]))
    x = x_eq[0].copy()
    dx = np.array([0.01, -0.02, 0.03])
    x[1:4] += dx
    u = u_eq[0] - K[0] @ (x - x_eq[0])
    assert 0.5 * (u[0] + u[1]) == pytest.approx(float(ff.gain @ dx), rel=1e-12)
    np.testing.assert_array_equal(ff.gain, feedforward_gain(design))
    assert ff.gain[0] > 0          # θ > θ_r drives the base forward, under the body


# --- the law --------------------------------------------------------------------------------------

def _on_reference_state(f, k):
    """Law state and estimate exactly on the reference at grid point k (integrals zero)."""
    clock = np.array([k * f.dt])
    prev = np.array([f.yaw_rate[max(k - 1, 0)]])
    st = TiltupState(np.zeros(1), np.zeros(1), prev, clock)
    est = tuple(np.array([a[k]]) for a in (f.theta, f.theta_dot, f.yaw_rate, f.forward_speed, f.flywheel_speed))
    return st, est


def test_on_the_reference_the_law_returns_the_optimised_torques_and_yaw_rate(design, ff):
    p = design.tiltup
    for k in range(0, ff.samples, 7):
        st, est = _on_reference_state(ff, k)
        _, out = tiltup_step(st, *est, p, ff)
        np.testing.assert_allclose(out.yaw_rate_command[0], ff.yaw_rate[k], rtol=1e-9, atol=1e-9, err_msg=str(k))
        np.testing.assert_allclose(out.unclipped[0], ff.torque[k], rtol=1e-9, atol=1e-9, err_msg=str(k))


def test_after_the_reference_and_on_the_other_side_it_is_the_shaped_approach(design, ff):
    p = design.tiltup
    rng = np.random.default_rng(4)
    n = 6
    th = np.concatenate([rng.uniform(0.05, 0.5, 3), rng.uniform(-1.6, -0.2, 3)])
    args = (th, rng.normal(0, 0.5, n), rng.uniform(0, 4, n), rng.normal(0, 0.2, n), rng.uniform(1000, 1100, n))
    # trials 0-2 after the reference (τ > T_ff), trials 3-5 on the other side within it
    clock = np.concatenate([ff.duration + rng.uniform(0.01, 1.0, 3), rng.uniform(0.0, ff.duration, 3)])
    st = TiltupState(rng.normal(0, 0.05, n), rng.normal(0, 0.05, n), rng.uniform(0, 4, n), clock)
    s1, o1 = tiltup_step(st, *args, p, ff)
    s0, o0 = tiltup_step(st, *args, p)
    np.testing.assert_allclose(o1.unclipped, o0.unclipped, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(o1.yaw_rate_command, o0.yaw_rate_command, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(s1.pitch_integral, s0.pitch_integral, rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(s1.clock, clock + p.dt)
    np.testing.assert_array_equal(s0.clock, clock + p.dt)


def _random_inputs(rng, f, n, k):
    """Estimates near the reference at grid point k, plus noise (n trials)."""
    kk = min(k, f.samples - 1)
    return (f.theta[kk] + rng.normal(0, 0.02, n), f.theta_dot[kk] + rng.normal(0, 0.2, n),
            f.yaw_rate[kk] + rng.normal(0, 0.3, n), f.forward_speed[kk] + rng.normal(0, 0.05, n),
            f.flywheel_speed[kk] + rng.normal(0, 5, n))


def test_pure_step_equals_wrapper_and_batch_equals_single(design, ff):
    """Trials 0-2 at different points of the reference (trial 2 runs past its end), bit for bit."""
    p = design.tiltup
    rng = np.random.default_rng(7)
    n, steps = 3, 120
    offset = np.array([0, 200, ff.samples - 60])         # grid index each trial starts at
    law = TiltupLaw(p, ff)
    law.reset(n)
    law.state = law.state._replace(clock=offset * p.dt)
    st = law.state
    singles = [TiltupState(*(np.array([a[i]]) for a in st)) for i in range(n)]
    for j in range(steps):
        ins = [_random_inputs(rng, ff, 1, int(o) + j) for o in offset]
        args = tuple(np.concatenate([a[q] for a in ins]) for q in range(5))
        st, out = tiltup_step(st, *args, p, ff)
        out_w = law.step(*args)
        np.testing.assert_array_equal(out.unclipped, out_w.unclipped)
        np.testing.assert_array_equal(out.yaw_rate_command, out_w.yaw_rate_command)
        assert np.all(np.abs(out.command) <= p.torque_limit)
        for i in range(n):
            singles[i], o1 = tiltup_step(singles[i], *(a[i:i + 1] for a in args), p, ff)
            np.testing.assert_array_equal(o1.unclipped[0], out.unclipped[i])
            np.testing.assert_array_equal(o1.yaw_rate_command[0], out.yaw_rate_command[i])
    for f_ in TiltupState._fields:
        np.testing.assert_array_equal(getattr(st, f_), getattr(law.state, f_))
        np.testing.assert_array_equal(np.concatenate([getattr(s, f_) for s in singles]), getattr(st, f_))


def test_without_feedforward_the_law_is_bit_for_bit_the_old_one(design):
    d = np.load(DATA)
    p = design.tiltup
    n = d["theta"].shape[1]
    st = TiltupState(np.zeros(n), np.zeros(n), d["yaw_rate_ref0"])              # clock None: as before
    law = TiltupLaw(p)
    law.reset(n)
    law.state = law.state._replace(yaw_rate_ref=d["yaw_rate_ref0"].copy())
    for k in range(d["theta"].shape[0]):
        args = tuple(d[f][k] for f in ("theta", "theta_dot", "yaw_rate", "forward_speed", "flywheel_speed"))
        st, out = tiltup_step(st, *args, p)
        out_w = law.step(*args)
        for o in (out, out_w):
            assert np.array_equal(o.unclipped, d["unclipped"][k]), k
            assert np.array_equal(o.command, d["command"][k]), k
            assert np.array_equal(o.yaw_rate_command, d["yaw_rate_command"][k]), k
        assert np.array_equal(st.pitch_integral, d["pitch_integral"][k]), k
        assert np.array_equal(law.state.yaw_integral, d["yaw_integral"][k]), k
    assert st.clock is None
    np.testing.assert_allclose(law.state.clock, d["theta"].shape[0] * p.dt, rtol=1e-12)


class _Est:
    def __init__(self, n):
        self.theta = np.full(n, math.radians(92.85))
        self.theta_dot = np.zeros(n)
        self.yaw_rate = np.zeros(n)
        self.forward_speed = np.zeros(n)
        self.still = np.ones(n, bool)


def test_supervisor_starts_the_law_clock_on_entering_tilt_up(design, ff):
    sup = Supervisor(SupervisorSettings(), design.tiltup,
                     ScheduledLqr(design.balance.schedule, brake_rate=0.3, dt=design.tiltup.dt), design.handover,
                     feedforward=ff)
    sup.reset(1)
    est, k_tilt = _Est(1), None
    for k in range(800):
        out = sup.step(est, np.full(1, NOMINAL_WF))
        if k_tilt is None and out.mode[0] == Mode.TILT_UP:
            k_tilt = k
        if k_tilt is not None:
            # the step that entered TILT_UP ran at τ = 0 and left the clock at Δt
            assert sup.law.state.clock[0] == pytest.approx((k - k_tilt + 1) * design.tiltup.dt, rel=1e-9)
    assert k_tilt is not None and k_tilt * design.tiltup.dt > 0.9     # after LYING and SPIN_UP dwell


# --- closed loop on the nonlinear plant ------------------------------------------------------------

def _closed_loop(design, feedforward, n, duration):
    system = build_system(design, n=n, loop=LoopSettings(duration=duration), feedforward=feedforward)
    x0 = np.tile(resting_state("reference", flywheel_speed=NOMINAL_WF), (n, 1))
    return system.run(x0, trial_generators(SEEDS, n))


@pytest.fixture(scope="module")
def runs(design, ff):
    """Three noise seeds from lying with the flywheel at speed: with the feed-forward (4 s), without (5 s)."""
    return _closed_loop(design, ff, 3, 4.0), _closed_loop(design, None, 3, 5.0)


def _tilt_and_handover(log, i):
    tl = mode_timeline(log, i)
    t_tilt = next(t for t, m in tl if m is Mode.TILT_UP)
    h = handover_details(log, i)
    return tl, t_tilt, h


def test_closed_loop_follows_the_trajectory_and_hands_over(runs, ff):
    log, log0 = runs
    taus, taus0 = [], []
    for i in range(log.n):
        tl, t_tilt, h = _tilt_and_handover(log, i)
        assert [m for _, m in tl] == [Mode.LYING, Mode.SPIN_UP, Mode.TILT_UP, Mode.BALANCE], tl
        t_h = h["time_s"]
        theta = log.x[:, i, S.THETA]
        assert np.max(np.abs(theta[log.t >= t_h])) < math.radians(10)
        assert abs(theta[-1]) < math.radians(2)
        # θ(τ) against θ_r(τ) from the start of TILT_UP to the handover (or the reference's end)
        tau = log.t - t_tilt
        sel = (tau >= 0) & (tau <= ff.duration) & (log.t < t_h)
        k = np.round(tau[sel] / ff.dt).astype(int)
        dev = np.max(np.abs(theta[sel] - ff.theta[k]))
        print(f"seed {i}: |θ − θ_r| ≤ {math.degrees(dev):.2f}°, handover τ = {t_h - t_tilt:.3f} s "
              f"(T_ff = {ff.duration:.3f} s), θ = {math.degrees(h['theta_rad']):.2f}°, "
              f"θ̇ = {h['theta_dot_rad_s']:.2f} rad/s, V = {h['lyapunov']:.1f} ≤ ρ = {h['level']:.1f}")
        assert dev < TRACKING_BAND
        assert np.count_nonzero(sel) > 0.9 * ff.samples    # the band covers (almost) the whole rise
        taus.append(t_h - t_tilt)
        tl0, t_tilt0, h0 = _tilt_and_handover(log0, i)
        assert h0 is not None, tl0
        taus0.append(h0["time_s"] - t_tilt0)
    print(f"handover τ after the start of TILT_UP: with the feed-forward {np.round(taus, 3)} s, "
          f"shaped approach alone {np.round(taus0, 3)} s")


def test_cli_run_with_feedforward(traj, tmp_path, capsys):
    path = traj.to_json(tmp_path / "time.json")
    code = main(["run", "reference", "--flywheel-speed", str(NOMINAL_WF), "--duration", "2.6", "--feedforward",
                 str(path)])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "feed-forward:" in out and "BALANCE" in out


def test_cli_run_bad_feedforward_file_is_one_line_exit_2(traj, tmp_path, capsys):
    missing = tmp_path / "missing.json"
    assert main(["run", "reference", "--feedforward", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0]
    failed = dataclasses.replace(traj, success=False, status="Maximum_Iterations_Exceeded")
    bad = failed.to_json(tmp_path / "failed.json")
    assert main(["run", "reference", "--feedforward", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(bad) in err[0] and "Maximum_Iterations_Exceeded" in err[0]
    junk = tmp_path / "junk.json"
    junk.write_text("{")
    assert main(["run", "reference", "--feedforward", str(junk)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(junk) in err[0]


def test_cli_optimise_final_set_options_are_checked(capsys):
    """``tiltup optimise --final-theta`` etc. (the trajectory a feed-forward needs): bad values exit 2."""
    assert main(["optimise", "reference", "--final-theta", "95"]) == 2
    assert "final_theta_max" in capsys.readouterr().err
    assert main(["optimise", "reference", "--final-theta", "nan"]) == 2
    assert "--final-theta" in capsys.readouterr().err
    assert main(["optimise", "reference", "--final-forward-speed", "-1"]) == 2
    assert "final_forward_speed" in capsys.readouterr().err
