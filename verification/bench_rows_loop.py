"""``tiltup bench`` rows 2 (a closed-loop trial) and 6 (a campaign end to end, 1 and 2 workers).

Row 2: a closed-loop trial at the control rate (T = 2 ms), LQR, cost per trial per control period
--------------------------------------------------------------------------------------------------
*Ours* is the real closed loop, :class:`verification.closed_loop.ClosedLoop` built by
:func:`verification.system.build_system` (plant RK4 substeps of 0.5 ms with stick/slip, IMU at 1 kHz,
encoders, estimator, supervisor, tilt-up law, scheduled LQR), started lying on the hull with the
flywheel already spun up (:func:`plants.scenario.resting_state`, ω_f = 1047.2 rad/s), so a run covers
spin-up check, tilt-up, handover and balance: the workload of a campaign trial.  A batch of N
trials runs in one call; the figure is

    cost = wall time of the run × T / (N × simulated time)     [s per trial-period]

at N = 1, 30 and 100 (× 500 gives s per trial per simulated second; its inverse is the rate in
trial-periods/s).

*Baseline A* is what a user writes around ``scipy.integrate.solve_ivp``: the same loop (the same
:class:`ClosedLoop` code, sensors, estimator, supervisor and LQR, one trial) with the plant block
replaced by :class:`SolveIvpPlantBlock`: per 2 ms control period one ``solve_ivp`` call (RK45,
rtol 1e-6, atol 1e-9) of the same ``plants.multibody.rhs`` (same hull contact, motor limits and
stick flags), with ``t_eval`` at the two IMU sample times.  The IMU reads the exact ẋ at those
samples (one extra ``rhs`` call each, as ``PlantBlock`` does); the stick flags are frozen over the
period and updated at its end (ours updates them every 0.5 ms substep).  So the control work is
identical and only the plant integration differs.

*Baseline B* is python-control's ``input_output_response`` of a ``control.nlsys`` closed loop:
the same nonlinear plant ``rhs`` with a continuous-time saturated LQR on the *true* state
(u = sat(u_eq − K (x_b − x_eq)), K, x_eq, u_eq from the design's schedule at Ω = 0 and the nominal
flywheel speed), a 14th state s = ∫v dt for the position entry of the balance state, from a
balancing start (θ = 3°, rolling, flywheel at nominal speed; ``solve_ivp`` RK45 inside, with
python-control's default tolerances).  It does much less work than ours (no sensors, estimator,
supervisor, tilt-up, hull contact), so its ratio against the real closed loop is conservative; the
like-for-like case beside it times our batched :class:`plants.multibody.Plant` with the same
saturated LQR on the true state, held over each 2 ms period (the firmware's zero-order hold),
from the same start.

*Baseline C* is the same sampled-data loop written with python-control: the plant (same ``rhs``,
plus s = ∫v dt) as a ``control.nlsys`` with the three torques as inputs, and per 2 ms control period
one ``input_output_response`` call over [t, t + T] with the command held (zero-order hold), then the
discrete saturated LQR on the true state sampled at t + T: the firmware's loop at the control rate,
python-control's default RK45 tolerances.  Its like-for-like case is the same batched
``Plant`` + saturated LQR as for B; tests/test_bench.py checks that C and that case end at the same θ.

Row 6: a campaign end to end with 1 and 2 workers
-------------------------------------------------
:func:`verification.runner.run_campaign` on the built-in ``quick`` campaign as shipped (the real
closed-loop trial function, its uncertainty and requirements, 60 trials × 12 s, batch 30: two
chunks, one per worker), into a fresh temporary store per run.  Each run is a fresh spawned
process, as ``tiltup verify`` is, timed from its start to its exit, so both pay the imports and
the controller design (≈ 2 s), done once per campaign where it starts (the trial function's
context, verification/runner.py): the 2-worker run designs in the parent while the pool workers
start and import, then ships the design to them; the 1-worker run designs inline (timed
separately).  :data:`ROW6_REPEATS` pairs of runs, the order alternating (1 then 2 workers, then
2 then 1, …) so that a drift in the machine's speed favours neither; speed-up = median(T₁) /
median(T₂) (wall), goal ≥ :data:`ROW6_MIN`, with each pair's ratio, the load average at each start,
a probe of what the machine gives two processes (between the runs of each pair) and the CPU time
of all processes beside it; every store's per-trial metrics are compared for equality with the
first (trial i depends only on its own stream and its chunk, never on the worker).  The ceiling is
Amdahl's: the process start, imports and design (≈ 2 s of ≈ 50 s, the design slower with the
workers' imports beside it) are serial and the two chunks differ by ≈ 1 s, so two free, equal cores
give ≈ 1.85×.  ``--quick`` runs one pair of 4 trials × 2 s with the toy trial function
(verification/testing.py, no physics): it exercises the row and the runner's inline and pool
paths, but its speed-up is only process start-up overhead.

Row 7: issue 8's campaign figure, 1,000 trials × 10 s on LQR with 2 workers
---------------------------------------------------------------------------
The built-in ``quick`` campaign (its uncertainty, start lying with the flywheel spun up, and
requirements) with 1,000 trials of 10 s and ``batch`` = :data:`ROW7_BATCH` (a chunk per worker
and round: large batches amortise numpy's per-call cost), run end to end with 2 workers in a fresh
spawned process into a fresh store, as ``tiltup verify`` would.  Goal: under 2 minutes on this
2-core machine.  The baseline is baseline A of row 2 (the same closed loop with a per-period
``solve_ivp`` plant) measured in the same run on a sample of :data:`ROW7_SAMPLE` trials of 10 s,
scaled to 1,000 trials and spread ideally over 2 cores: ratio = (1,000 × its wall per trial / 2) /
our wall.  ``--quick`` runs 40 trials × 1 s with the toy trial function (no physics) and a
1-trial × 0.2 s baseline.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import multiprocessing
import os
import tempfile
from pathlib import Path

import numpy as np

from .bench import CPU, WALL, BenchRow, Stats

ROW2_GOAL = 20.0                     #: ratio per trial (issue 10)
ROW6_GOAL = "near 2x with 2 workers"
ROW6_MIN = 1.8                       #: speed-up read as "near 2x"
ROW6_REPEATS = 3                     #: pairs of runs (1 and 2 workers) in the full row 6
ROW7_GOAL_S = 120.0                  #: s, 1,000 trials × 10 s on 2 cores (issue 8)
ROW7_BATCH = 500                     #: trials per chunk in row 7
ROW7_SAMPLE = 2                      #: trials of the solve_ivp baseline in row 7
THETA_START = math.radians(3.0)      #: rad, balancing start of baseline B and its like-for-like case
RTOL, ATOL = 1e-6, 1e-9              #: solve_ivp tolerances of baseline A (as row 1's baseline)
RATE_UNIT = "trial-periods/s"        #: row 2's rate: 2 ms control periods simulated per second, all trials


@functools.lru_cache(maxsize=2)
def _design(quick: bool):
    """The reference vehicle's controller design; ``quick`` a 3 × 2 gain schedule (faster to design,
    the same work per control step) as in verification/bench_rows_c.py."""
    from .system import controller_design
    if not quick:
        return controller_design("reference")
    from controllers.design import DesignSettings, design_balance
    from .system import controller_design_from_balance
    st = DesignSettings(yaw_rate_nodes=(-4.0, 0.0, 4.0), flywheel_speed_factors=(0.9, 1.1))
    return controller_design_from_balance("reference", design_balance("reference", st))


# --- row 2, ours ---------------------------------------------------------------------------------

def _lying_start(design):
    from plants.scenario import resting_state
    v = design.vehicle
    return resting_state(v, flywheel_speed=v.flywheel.nominal_speed)


def _ours_closed_loop(design, n: int, duration: float, repeats: int):
    """Runs of the real closed loop; (wall samples, cpu samples) s per trial-period, last log."""
    from plants.sensors import trial_generators
    from .closed_loop import LoopSettings
    from .system import build_system
    system = build_system(design, n=n, loop=LoopSettings(duration=duration))
    x0 = np.broadcast_to(_lying_start(design), (n, 13)).copy()
    wall, cpu = np.empty(repeats), np.empty(repeats)
    log = None
    for i in range(repeats):
        rngs = trial_generators(np.random.SeedSequence(2024, spawn_key=(2, i)), n)
        w0, c0 = WALL(), CPU()
        log = system.run(x0, rngs)
        cpu[i], wall[i] = CPU() - c0, WALL() - w0
    work = n * duration / design.vehicle.control_period          # trial-periods
    return wall / work, cpu / work, log


# --- row 2, baseline A: solve_ivp per control period -------------------------------------------

class _PlantState:
    """What ClosedLoop reads of ``PlantBlock.plant``: the model and the current state."""

    def __init__(self, model):
        self.model = model
        self.x = None


class SolveIvpPlantBlock:
    """:class:`verification.closed_loop.PlantBlock`'s ``reset``/``step`` for one trial, with the plant
    integrated by one ``solve_ivp`` (RK45) call per control period instead of RK4 substeps.

    Same ``rhs``, IMU (its samples at t_eval, with the exact ẋ there), encoders and outputs; the
    stick flags are frozen over the period and updated from the contact forces at its end.
    """

    def __init__(self, vehicle, model, *, rtol: float = RTOL, atol: float = ATOL):
        from plants.sensors import Encoders, Imu, ImuParams
        if model.n != 1:
            raise ValueError(f"SolveIvpPlantBlock: one trial per block, model has {model.n}")
        self.vehicle = vehicle
        self.plant = _PlantState(model)
        self.imu = Imu(ImuParams.from_vehicle(vehicle))
        self.encoders = Encoders(vehicle)
        self.T = vehicle.control_period
        self.n_imu = int(round(self.T * vehicle.imu.rate))
        self.t_imu = self.T * np.arange(1, self.n_imu + 1) / self.n_imu
        self.position = np.asarray(vehicle.imu.position, float)
        self.g = vehicle.gravity
        self.rtol, self.atol = rtol, atol
        self.stick = None
        self.nfev = 0

    def reset(self, x0, rngs) -> None:
        from plants import state as S
        self.plant.x = np.array(x0, float).reshape(1, S.NX)
        self.stick = np.ones((1, 2), bool)
        self.imu.reset(rngs)
        self.encoders.reset(self.plant.x[:, [S.WL_ANG, S.WR_ANG]], rngs)
        self.nfev = 0

    def step(self, command):
        from scipy.integrate import solve_ivp
        from plants import state as S
        from plants.multibody import motor_speeds, rhs, update_stick
        from plants.sensors import average_samples, imu_truth
        from .closed_loop import PeriodTruth
        model, stick = self.plant.model, self.stick
        cmd = np.asarray(command, float).reshape(1, 3)

        def f(_t, y):
            return rhs(y[None], cmd, stick, model)[0][0]
        sol = solve_ivp(f, (0.0, self.T), self.plant.x[0], method="RK45", t_eval=self.t_imu,
                        rtol=self.rtol, atol=self.atol)
        if sol.status != 0:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
        self.nfev += sol.nfev
        samples, applied, power = [], np.zeros((1, 3)), np.zeros(1)
        for j in range(self.n_imu):
            xj = sol.y[:, j][None]
            xd, aux = rhs(xj, cmd, stick, model)
            w, fb = imu_truth(xj, xd, self.position, self.g)
            samples.append(self.imu.step(w, fb))
            applied += aux.tau
            power += np.sum(np.maximum(aux.tau * motor_speeds(xj), 0.0), axis=1)
        x = sol.y[:, -1][None].copy()
        self.plant.x = x
        # contact modes for the next period, from the forces at this period's end (the last sample)
        self.stick = update_stick(stick, aux, model.mu, model.contact.stick_velocity)
        counts = self.encoders.step(x[:, [S.WL_ANG, S.WR_ANG]])
        truth = dict(x=x, slipping=~self.stick.all(axis=1), applied=applied / self.n_imu, power=power / self.n_imu,
                     flywheel_speed_measured=x[:, S.FW_SPEED].copy())
        if "diverged" in PeriodTruth._fields:      # newer closed loops flag blown-up trials
            truth["diverged"] = ~np.isfinite(x).all(axis=1)
        return average_samples(samples, counts), PeriodTruth(**truth)


def _baseline_a(design, duration: float):
    """One trial of the closed loop with the solve_ivp plant; (wall, cpu) s per period, log, rhs calls."""
    from controllers.balance import ScheduledLqr
    from controllers.estimators import Estimator, design_estimator
    from controllers.supervisor import Supervisor, SupervisorSettings
    from plants.multibody import PlantModel
    from plants.sensors import trial_generators
    from .closed_loop import ClosedLoop, LoopSettings
    v = design.vehicle
    sup_settings = SupervisorSettings()
    # the blocks exactly as verification/system.build_system wires them for LQR
    block = SolveIvpPlantBlock(v, PlantModel.from_vehicle(v, 1))
    est = Estimator(design_estimator(v))
    bal = ScheduledLqr(design.balance.schedule, brake_rate=sup_settings.brake_rate, dt=v.control_period)
    loop = ClosedLoop(block, est, Supervisor(sup_settings, design.tiltup, bal, design.handover),
                      LoopSettings(duration=duration))
    rngs = trial_generators(np.random.SeedSequence(2024, spawn_key=(2, 0)), 1)
    w0, c0 = WALL(), CPU()
    log = loop.run(_lying_start(design)[None], rngs)
    cpu, wall = CPU() - c0, WALL() - w0
    periods = log.t.size
    return wall / periods, cpu / periods, log, block.nfev


# --- row 2, baseline B: python-control input_output_response -----------------------------------

def _lqr_at_nominal(design):
    """(K (3, 6), x_eq (6,), u_eq (3,), torque limits (3,)) at Ω = 0, nominal flywheel speed."""
    v = design.vehicle
    K, x_eq, u_eq = design.balance.schedule.gain(np.array([0.0]), np.array([v.flywheel.nominal_speed]))
    x_eq = np.array(x_eq[0], float)
    x_eq[0] = 0.0                        # position reference: the start
    u_max = np.array([v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit])
    return np.asarray(K[0]), x_eq, np.asarray(u_eq[0]), u_max


def _balance_state(x, s):
    """Balance state x_b = (s, θ, v, θ̇, Ω, ω_f) from plant states (n, 13) and positions s (n,)."""
    from plants import state as S
    return np.stack([s, x[:, S.THETA], x[:, S.V], x[:, S.THETA_DOT], x[:, S.YAW_RATE], x[:, S.FW_SPEED]], axis=1)


def _balancing_start(design):
    from plants.multibody import rolling_state
    v = design.vehicle
    return rolling_state(v, theta=THETA_START, flywheel_speed=v.flywheel.nominal_speed)


def _plant_with_position(design):
    """ż(z, τ) of one trial for baselines B and C: z = (x (13), s), the plant's ``rhs`` (both wheels
    rolling) and ṡ = v; returns it and a one-element list counting the rhs calls."""
    from plants import state as S
    from plants.multibody import PlantModel, rhs
    model = PlantModel.from_vehicle(design.vehicle, 1)
    stick = np.ones((1, 2), bool)
    calls = [0]

    def zdot(z, tau):
        calls[0] += 1
        xd = rhs(z[None, :S.NX], tau[None], stick, model)[0][0]
        return np.append(xd, z[S.V])     # ṡ = v
    return zdot, calls


def _saturated_lqr(z, K, x_eq, u_eq, u_max):
    """u = sat(u_eq − K (x_b − x_eq)) at z = (x (13), s)."""
    from plants import state as S
    return np.clip(u_eq - K @ (_balance_state(z[None, :S.NX], z[S.NX:])[0] - x_eq), -u_max, u_max)


def _baseline_b(design, duration: float, solve_ivp_kwargs=None):
    """python-control nlsys closed loop (plant + saturated LQR on the true state), one trial.

    ``solve_ivp_kwargs``: e.g. tolerances (default: python-control's, i.e. scipy's rtol 1e-3, atol 1e-6).
    Returns (wall, cpu) s per control period simulated, final θ rad, rhs calls.
    """
    import control as ct
    from plants import state as S
    K, x_eq, u_eq, u_max = _lqr_at_nominal(design)
    zdot, calls = _plant_with_position(design)

    def update(_t, z, _u, _params):
        # u = sat(u_eq − K (x_b − x_eq))
        return zdot(z, _saturated_lqr(z, K, x_eq, u_eq, u_max))

    sys_cl = ct.nlsys(update, None, inputs=0, states=S.NX + 1, outputs=S.NX + 1, name="tiltup_lqr")
    z0 = np.append(_balancing_start(design), 0.0)
    t = np.arange(0.0, duration + 1e-12, design.vehicle.control_period)
    w0, c0 = WALL(), CPU()
    resp = ct.input_output_response(sys_cl, t, 0.0, z0, solve_ivp_method="RK45", solve_ivp_kwargs=solve_ivp_kwargs)
    cpu, wall = CPU() - c0, WALL() - w0
    periods = t.size - 1
    return wall / periods, cpu / periods, float(resp.states[S.THETA, -1]), calls[0]


def _baseline_c(design, duration: float):
    """python-control at the control rate: per 2 ms period one ``input_output_response`` of the plant
    nlsys with the command held, then the saturated LQR on the sampled true state; one trial.

    Returns (wall, cpu) s per control period simulated, final θ rad, rhs calls.
    """
    import control as ct
    from plants import state as S
    K, x_eq, u_eq, u_max = _lqr_at_nominal(design)
    zdot, calls = _plant_with_position(design)
    plant = ct.nlsys(lambda _t, z, u, _params: zdot(z, np.asarray(u, float)), None, inputs=3, states=S.NX + 1,
                     outputs=S.NX + 1, name="tiltup_plant")
    T = design.vehicle.control_period
    steps = int(round(duration / T))
    z = np.append(_balancing_start(design), 0.0)
    w0, c0 = WALL(), CPU()
    for k in range(steps):
        # u = sat(u_eq − K (x_b − x_eq)) on the sampled state, held over [kT, (k + 1) T]
        tau = _saturated_lqr(z, K, x_eq, u_eq, u_max)
        resp = ct.input_output_response(plant, [k * T, (k + 1) * T], np.column_stack([tau, tau]), z)
        z = resp.states[:, -1]
    cpu, wall = CPU() - c0, WALL() - w0
    return wall / steps, cpu / steps, float(z[S.THETA]), calls[0]


def _ours_true_state_lqr(design, n: int, duration: float, repeats: int):
    """Like-for-like with baseline B: batched Plant + the same saturated LQR on the true state,
    held over each 2 ms period.  (wall, cpu) samples s per trial-period, final θ (n,)."""
    from plants import state as S
    from plants.multibody import Plant, PlantModel
    K, x_eq, u_eq, u_max = _lqr_at_nominal(design)
    T = design.vehicle.control_period
    steps = int(round(duration / T))
    plant = Plant(PlantModel.from_vehicle(design.vehicle, n))
    x0 = _balancing_start(design)
    wall, cpu = np.empty(repeats), np.empty(repeats)
    for i in range(repeats):
        plant.reset(x0)
        s = np.zeros(n)
        w0, c0 = WALL(), CPU()
        for _ in range(steps):
            x = plant.x
            # u = sat(u_eq − K (x_b − x_eq)), zero-order hold over the period; s = ∫ v dt
            tau = np.clip(u_eq - (_balance_state(x, s) - x_eq) @ K.T, -u_max, u_max)
            v0 = x[:, S.V].copy()
            plant.step(tau, T)
            s = s + 0.5 * T * (v0 + plant.x[:, S.V])
        cpu[i], wall[i] = CPU() - c0, WALL() - w0
    work = n * steps
    return wall / work, cpu / work, plant.x[:, S.THETA].copy()


def _first_handover(log, i: int = 0) -> float:
    """s, time of trial i's first handover to BALANCE (NaN: none)."""
    k = np.flatnonzero(log.switched[:, i])
    return float(log.t[k[0]]) if k.size else math.nan


def _seconds(t: float) -> str:
    return f"{t:.3f} s" if math.isfinite(t) else "none"


def closed_loop_row(quick: bool) -> list[BenchRow]:
    """Row 2: the closed-loop trial, batched, against a per-step solve_ivp loop and python-control."""
    from controllers.supervisor import Mode
    from plants import state as S
    design = _design(quick)
    sizes = (1, 30, 100)
    dur = 0.6 if quick else 10.0                      # s simulated per run of ours
    repeats = {1: 1, 30: 1, 100: 1} if quick else {1: 2, 30: 3, 100: 3}
    dur_a = dur                                       # s simulated by baseline A (same start, same phases)
    dur_b = 0.2 if quick else 2.0                     # s simulated by baseline B and its like-for-like case
    a_wall, a_cpu, a_log, a_nfev = _baseline_a(design, dur_a)
    base_a = Stats.of([a_wall])
    a_steps = a_log.t.size
    name_a = (f"A: the same loop (sensors, estimator, supervisor, LQR; one trial) with scipy solve_ivp RK45 "
              f"rtol {RTOL:g} atol {ATOL:g} per 2 ms period, {dur_a:g} s simulated, "
              f"{a_nfev / a_steps:.1f} rhs calls per period (ours: 16 + 1, the other IMU sample reuses an RK4 stage)")
    rows, ours_at = [], {}
    for n in sizes:
        w, c, log = _ours_closed_loop(design, n, dur, repeats[n])
        ours_at[n] = (Stats.of(w), float(np.median(c)), log)
        goal, met = "", None
        if n == sizes[-1]:
            goal = f">= {ROW2_GOAL:g}x per trial (CPU)"
            met = bool(a_cpu / float(np.median(c)) >= ROW2_GOAL)
        bal = float(np.mean(log.mode[-1] == Mode.BALANCE))
        note = ""
        if n == sizes[0]:
            th_o = _first_handover(log)
            th_a = _first_handover(a_log)
            note = (f"{dur:g} s from lying, flywheel spun up; first handover at {_seconds(th_o)} (ours) / "
                    f"{_seconds(th_a)} (baseline A, {dur_a:g} s run); final |θ| {abs(math.degrees(log.x[-1, 0, S.THETA])):.2f}° / "
                    f"{abs(math.degrees(a_log.x[-1, 0, S.THETA])):.2f}°")
        elif bal < 1.0 and not quick:
            note = f"{bal:.0%} of trials in BALANCE at the end"
        rows.append(BenchRow(row=2, name=f"closed loop, LQR, from lying: {n} trial{'s batched' if n > 1 else ''}",
                             per="trial-period", ours=ours_at[n][0], baseline=base_a, baseline_name=name_a,
                             goal=goal, met=met, ours_cpu_median=ours_at[n][1], baseline_cpu_median=a_cpu,
                             rate_unit=RATE_UNIT, note=note))
    # baselines B and C: python-control on the same plant, balance only, true state
    b_wall, b_cpu, b_theta, b_calls = _baseline_b(design, dur_b)
    c_wall, c_cpu, c_theta, c_calls = _baseline_c(design, dur_b)
    per_period = dur_b / design.vehicle.control_period
    name_b = (f"B: python-control {_control_version()} input_output_response of an nlsys (same rhs + saturated "
              f"LQR on the true state, continuous time, RK45, default tolerances), balancing from θ = 3°, "
              f"{dur_b:g} s simulated, {b_calls / per_period:.1f} rhs calls per 2 ms")
    name_c = (f"C: python-control {_control_version()} at the control rate: per 2 ms period one input_output_response "
              f"of the plant nlsys (same rhs) with the command held, then the saturated LQR on the sampled true "
              f"state (RK45, default tolerances), balancing from θ = 3°, {dur_b:g} s simulated, "
              f"{c_calls / per_period:.1f} rhs calls per period")
    tight = ""
    if not quick:
        _, t_cpu, _, t_calls = _baseline_b(design, dur_b, {"rtol": RTOL, "atol": ATOL})
        tight = (f"; B with baseline A's tolerances (rtol {RTOL:g}, atol {ATOL:g}): {t_cpu * 1e6:.0f} us CPU per "
                 f"period, {t_calls / per_period:.1f} rhs calls per 2 ms")
    n = sizes[-1]
    ours_s, ours_c, _ = ours_at[n]
    goal = f">= {ROW2_GOAL:g}x per trial (CPU)"
    rows.append(BenchRow(row=2, name=f"closed loop, LQR, from lying: {n} trials vs python-control at the control rate",
                         per="trial-period", ours=ours_s, baseline=Stats.of([c_wall]), baseline_name=name_c,
                         goal=goal, met=bool(c_cpu / ours_c >= ROW2_GOAL),
                         ours_cpu_median=ours_c, baseline_cpu_median=c_cpu, rate_unit=RATE_UNIT,
                         note="C does much less work than ours (no sensors, estimator, supervisor, tilt-up or hull "
                              "contact): conservative ratio; like-for-like below"))
    rows.append(BenchRow(row=2, name=f"closed loop, LQR, from lying: {n} trials vs python-control, continuous LQR",
                         per="trial-period", ours=ours_s, baseline=Stats.of([b_wall]), baseline_name=name_b,
                         goal="(indicative)", met=None,
                         ours_cpu_median=ours_c, baseline_cpu_median=b_cpu, rate_unit=RATE_UNIT,
                         note="B is not the loop at the control rate: a continuous-time LQR, so the adaptive RK45 "
                              "spans several 2 ms periods per step; it also does much less work than ours" + tight))
    for m, reps in ((100, 1 if quick else 3), (1000, 0 if quick else 1)):
        if not reps:
            continue
        w, c, th = _ours_true_state_lqr(design, m, dur_b, reps)
        cm = float(np.median(c))
        for base, bw, bc, bth, bname in (("C", c_wall, c_cpu, c_theta, name_c), ("B", b_wall, b_cpu, b_theta, name_b)):
            g = goal if (m == 100 and base == "C") else ("(indicative)" if base == "B" else "")
            hold = "both hold u over 2 ms" if base == "C" else "ours holds u over 2 ms, B is continuous"
            rows.append(BenchRow(row=2, name=f"plant + saturated LQR on the true state, balancing: {m:,} trials batched "
                                             f"vs {base}",
                                 per="trial-period", ours=Stats.of(w), baseline=Stats.of([bw]), baseline_name=bname,
                                 goal=g, met=bool(bc / cm >= ROW2_GOAL) if g == goal else None,
                                 ours_cpu_median=cm, baseline_cpu_median=bc, rate_unit=RATE_UNIT,
                                 note=f"the same work as baseline {base} ({hold}); final θ "
                                      f"{math.degrees(float(np.median(th))):.5f}° (ours, median) / "
                                      f"{math.degrees(bth):.5f}° ({base}) after {dur_b:g} s"))
    return rows


def _control_version() -> str:
    import control
    return control.__version__


# --- row 6: a campaign end to end, 1 and 2 workers ------------------------------------------------

TOY_TRIAL_FN = "verification.testing:toy_oscillator"   #: --quick: the runner without the physics


def _campaign(trials: int, duration: float, batch: int):
    """The built-in quick campaign with trials, duration (s) and batch overridden."""
    from .campaign import load_campaign
    return dataclasses.replace(load_campaign("quick"), trials=trials, duration=duration, batch=batch)


def _campaign_process(workers: int, trials: int, duration: float, batch: int, db: str, trial_fn: str) -> dict:
    """Run in a fresh (spawned) process: run_campaign into the store ``db``; wall times and the rows.

    With 1 worker the run is inline, so the controller design is timed first (the runner's
    ``prepare`` then finds it in this process's cache); with 2 the parent designs it inside the run,
    while the pool workers start, and ships it to them.
    """
    from plants.vehicle import load_vehicle
    from .campaign import DEFAULT_TRIAL_FN, fingerprint
    from .runner import run_campaign
    from .store import TrialStore
    from .system import controller_design
    camp = _campaign(trials, duration, batch)
    design_s = 0.0
    if workers == 1 and trial_fn == DEFAULT_TRIAL_FN:
        t0 = WALL()
        controller_design(load_vehicle(camp.vehicle))
        design_s = WALL() - t0
    with TrialStore(db, fingerprint=fingerprint(camp, trial_fn)) as store:
        rep = run_campaign(camp, trial_fn, store=store, workers=workers, progress=False)
        rows = store.raw_rows()
        metrics = {t.index: t.metrics for t in store.trials()}
        passed = sum(t.passed for t in store.trials())
    return {"design_s": design_s, "run_s": rep.elapsed_s, "workers": rep.workers, "backend": rep.backend.value,
            "simulated": rep.simulated, "rows": rows, "metrics": metrics, "passed": passed}


def _children_cpu() -> float:
    """s, CPU time (user + system) of this process's finished children and their descendants."""
    import resource
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _timed_campaign(workers: int, trials: int, duration: float, batch: int, tmp: str, trial_fn: str,
                    tag: str = "") -> dict:
    """One end-to-end run in a fresh spawned process into a fresh store (``tmp``/workers<n><tag>.sqlite);
    adds its wall time (start to exit) and CPU time."""
    from concurrent.futures import ProcessPoolExecutor
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    c0, w0 = _children_cpu(), WALL()
    with ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn")) as pool:
        out = pool.submit(_campaign_process, workers, trials, duration, batch,
                          str(Path(tmp) / f"workers{workers}{tag}.sqlite"), trial_fn).result()
    out.update(wall_s=WALL() - w0, cpu_s=_children_cpu() - c0, load=load)
    return out


def _probe_work(iterations: int) -> float:
    """s wall of a fixed numpy workload (elementwise ops on a (100, 13) array, like a batched rhs)."""
    x = np.linspace(-1.0, 1.0, 1300).reshape(100, 13)
    w0 = WALL()
    for _ in range(iterations):
        x = np.sin(x) * 1.0001 + 1e-3
    return WALL() - w0


def parallel_capacity(iterations: int = 40000) -> float:
    """Cores' worth the machine gives two processes now: 2 × T(one alone) / T(each of two at once).

    2.0 on two free cores, 1.0 when the others' load leaves the equivalent of one core.
    """
    from concurrent.futures import ProcessPoolExecutor
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=2, mp_context=ctx) as pool:
        list(pool.map(_probe_work, [100, 100]))                     # start both workers, warm numpy
        alone = pool.submit(_probe_work, iterations).result()
        both = list(pool.map(_probe_work, [iterations, iterations]))
    return 2.0 * alone / max(both)


def _same(x, y) -> bool:
    """Equal metric values (NaN equal to NaN, None to None)."""
    if x is None or y is None:
        return x is None and y is None
    return x == y or (isinstance(x, float) and isinstance(y, float) and math.isnan(x) and math.isnan(y))


def _metric_differences(a: dict, b: dict) -> dict:
    """{trial index: [metric keys that differ]} between two {index: metrics} maps (missing: ["<missing>"])."""
    out = {}
    for i in sorted(set(a) | set(b)):
        if i not in a or i not in b:
            out[i] = ["<missing>"]
            continue
        keys = sorted(k for k in set(a[i]) | set(b[i]) if not _same(a[i].get(k), b[i].get(k)))
        if keys:
            out[i] = keys
    return out


def campaign_row(quick: bool) -> BenchRow:
    """Row 6: the quick campaign end to end, 2 workers (ours) against 1 worker (baseline).

    Full: the built-in quick campaign as shipped (60 trials × 12 s, batch 30: one chunk per worker),
    :data:`ROW6_REPEATS` pairs of runs, the order alternating (1 then 2 workers, then 2 then 1, …) so
    that a drift in the machine's speed does not favour either; the ratio is median(T₁) / median(T₂).
    ``quick``: one pair of 4 × 2 s, batch 2, with the toy trial function (verification/testing.py, no
    physics): it checks the row and the runner's two paths; the design and closed loop would take a minute.
    """
    from .campaign import DEFAULT_TRIAL_FN
    trials, duration, batch = (4, 2.0, 2) if quick else (60, 12.0, 30)
    repeats = 1 if quick else ROW6_REPEATS
    fn = TOY_TRIAL_FN if quick else DEFAULT_TRIAL_FN
    runs: dict[int, list[dict]] = {1: [], 2: []}
    capacity = np.empty(repeats)
    with tempfile.TemporaryDirectory(prefix="tiltup-bench-campaign-") as tmp:
        for r in range(repeats):
            first, second = (1, 2) if r % 2 == 0 else (2, 1)
            runs[first].append(_timed_campaign(first, trials, duration, batch, tmp, fn, tag=str(r)))
            capacity[r] = parallel_capacity(10000 if quick else 40000)
            runs[second].append(_timed_campaign(second, trials, duration, batch, tmp, fn, tag=str(r)))
    one, two = runs[1], runs[2]
    ref = one[0]
    diffs = [_metric_differences(ref["metrics"], o["metrics"]) for o in one[1:] + two]
    diff = next((d for d in diffs if d), {})
    identical_rows = all(o["rows"] == ref["rows"] for o in one[1:] + two)
    keys = sorted({k for ks in diff.values() for k in ks})
    differ = "identical" if not diff else (f"DIFFER in {len(diff)} trial(s) (e.g. {min(diff)}; "
                                           f"{', '.join(keys[:4])}{', ...' if len(keys) > 4 else ''})")
    w1 = np.array([o["wall_s"] for o in one])
    w2 = np.array([o["wall_s"] for o in two])
    c1 = np.array([o["cpu_s"] for o in one])
    c2 = np.array([o["cpu_s"] for o in two])
    work = trials * duration                       # trial-seconds simulated
    ours, base = Stats.of(w2 / work), Stats.of(w1 / work)
    speedup = base.median / ours.median
    pairs = ", ".join(f"{a:.1f}/{b:.1f} s = {a / b:.2f}x" for a, b in zip(w1, w2))
    design = (f"run_campaign {np.median([o['run_s'] for o in one]):.1f} s + design "
              f"{np.median([o['design_s'] for o in one]):.1f} s inline / "
              f"{np.median([o['run_s'] for o in two]):.1f} s with the pool (designed in the parent while the "
              f"workers start, shipped to them); medians" if fn == DEFAULT_TRIAL_FN
              else f"trial function {fn} (no physics)")
    note = (f"{trials} trials x {duration:g} s, batch {batch} ({-(-trials // batch)} chunks), {repeats} pair(s) of "
            f"runs, order alternating; wall T1/T2 per pair (fresh process to exit): {pairs}; per-trial metrics "
            f"{differ} between the {2 * repeats} runs"
            f"{' (stored rows byte-identical)' if identical_rows else ''}; {ref['passed']}/{trials} passed; "
            f"load average at the starts {min(o['load'] for o in one + two):.1f}-{max(o['load'] for o in one + two):.1f}; "
            f"the machine gave two processes {np.median(capacity):.2f} cores' worth (median; "
            f"{capacity.min():.2f}-{capacity.max():.2f}; probe between the runs of each pair: 2 x T(one alone) / "
            f"T(each of two at once)); CPU medians {np.median(c1):.1f} s / {np.median(c2):.1f} s (all processes; "
            f"CPU1 / (CPU2 / 2) = {np.median(c1) / (np.median(c2) / 2):.2f}x, the speed-up two free cores would give "
            f"if the chunks cost the same); {design}")
    return BenchRow(row=6, name=f"campaign end to end ({trials} x {duration:g} s{', toy trial' if quick else ''}), "
                                f"2 workers", per="trial-second", ours=ours, baseline=base,
                    baseline_name="the same campaign with 1 worker (inline), fresh process, fresh store",
                    goal=f"{ROW6_GOAL} (>= {ROW6_MIN:g}x)", met=bool(speedup >= ROW6_MIN and not diff), note=note)


# --- row 7: issue 8's figure, 1,000 × 10 s with 2 workers -------------------------------------

def campaign_1000_row(quick: bool) -> BenchRow:
    """Row 7: 1,000 quick-campaign trials × 10 s, 2 workers, against the solve_ivp loop on a sample."""
    from .campaign import DEFAULT_TRIAL_FN
    trials, duration, batch = (40, 1.0, 10) if quick else (1000, 10.0, ROW7_BATCH)
    fn = TOY_TRIAL_FN if quick else DEFAULT_TRIAL_FN
    with tempfile.TemporaryDirectory(prefix="tiltup-bench-1000-") as tmp:
        ours = _timed_campaign(2, trials, duration, batch, tmp, fn)
    design = _design(quick)
    sample, dur_b = (1, 0.2) if quick else (ROW7_SAMPLE, duration)
    walls, cpus = np.empty(sample), np.empty(sample)
    for i in range(sample):
        w, c, _, _ = _baseline_a(design, dur_b)
        walls[i], cpus[i] = w, c                     # s per control period, one trial
    periods = duration / design.vehicle.control_period
    base_wall = trials * float(np.median(walls)) * periods / 2     # ideally spread over 2 cores
    base_cpu = trials * float(np.median(cpus)) * periods
    work = trials * duration
    met = bool(ours["wall_s"] < ROW7_GOAL_S) if not quick else None
    note = (f"{trials} trials x {duration:g} s, batch {batch}, 2 workers: wall {ours['wall_s']:.1f} s (fresh process "
            f"to exit, the design included), CPU {ours['cpu_s']:.1f} s, {ours['passed']}/{trials} passed, "
            f"load average {ours['load']:.1f} at the start; baseline: the solve_ivp loop on {sample} trial(s) of "
            f"{dur_b:g} s, {np.median(walls) * 1e3:.2f} ms wall / {np.median(cpus) * 1e3:.2f} ms CPU per period, "
            f"i.e. {base_wall:.0f} s wall for {trials} trials on 2 cores ({base_cpu:.0f} s CPU)")
    return BenchRow(row=7, name=f"campaign, {trials} x {duration:g} s{', toy trial' if quick else ''}, 2 workers",
                    per="trial-second", ours=Stats.of([ours["wall_s"] / work]),
                    baseline=Stats.of([base_wall / work]),
                    baseline_name=f"per-period solve_ivp closed loop (row 2 baseline A), {sample} trial(s), x{trials} / 2 cores",
                    goal=f"{trials} x {duration:g} s in < {ROW7_GOAL_S:g} s wall" if not quick else "",
                    met=met, ours_cpu_median=ours["cpu_s"] / work, baseline_cpu_median=base_cpu / work, note=note)
