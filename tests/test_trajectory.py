"""tests: the tilt-up trajectory optimiser (controllers/trajectory.py) and ``tiltup optimise``.

Independent answers: the phase dynamics against plants.symbolic (12×12 rolling solve) and the numpy
plant's contact law; the solution's constraints re-evaluated on the numpy plant (plants.multibody.rhs,
not the optimiser's CasADi model); the claim θ(T) ≤ 10° checked by replaying the torques open loop
on the full plant (contact, slip, motor limits, 0.5 ms RK4) from the plant's own rest pose.
The optimisations here use a coarse grid (16 + 16 intervals, 25 ms rising substeps, rise ≤ 1.2 s:
~3 s for TIME, ~13 s for ENERGY including its TIME warm start); the default grid (16 + 24, 12.5 ms,
rise ≤ 2 s) is exercised by the slow test and by the CLI test.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controllers.trajectory import (SUCCESS_STATUSES, Objective, OptimiserSettings, TiltupTrajectory,
                                    TrajectoryError, optimise_tiltup, phase_model, replay_open_loop)
from plants import state as S
from plants.checks import InputError
from plants.multibody import PlantModel, hull_corners, rhs
from plants.scenario import resting_state
from plants.symbolic import ground_forces, rolling_dynamics
from plants.vehicle import load_vehicle
from verification.cli import main

FAST = OptimiserSettings(lying_intervals=16, rising_intervals=16, lying_time_max=0.96, rising_time_max=1.2,
                         rising_substep=0.025)
THETA_MAX = math.radians(10.0)
REPLAY_TOL = math.radians(0.5)   # stated tolerance of the open-loop replay on the final pitch


@pytest.fixture(scope="module")
def time_traj():
    return optimise_tiltup("reference", objective=Objective.TIME, settings=FAST)


@pytest.fixture(scope="module")
def energy_traj():
    return optimise_tiltup("reference", objective="energy", settings=FAST)


@pytest.fixture(scope="module")
def time_replay(time_traj):
    return replay_open_loop(time_traj)


# --- phase dynamics ----------------------------------------------------------------------------

def test_rising_dynamics_equal_the_symbolic_12x12_solve():
    pm = phase_model("reference")
    f, g = rolling_dynamics("reference"), ground_forces("reference")
    rng = np.random.default_rng(np.random.SeedSequence(5150))
    for _ in range(20):
        z = np.array([rng.uniform(-1.6, 1.6), rng.normal(0, 0.5), rng.normal(0, 4), rng.normal(0, 3),
                      rng.uniform(800, 1200)])
        u = rng.uniform(-1, 1, 3) * np.array([1.2, 1.2, 0.2])
        x = np.asarray(pm.full(z)).ravel()
        zdot, nrm, grd, motor, hull = (np.asarray(e).ravel() for e in pm.rising(z, u))
        xd = np.asarray(f(x, u)).ravel()
        n_ref, g_ref = (np.asarray(e).ravel() for e in g(x, u))
        np.testing.assert_allclose(zdot, xd[[S.THETA, S.V, S.YAW_RATE, S.THETA_DOT, S.FW_SPEED]], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(nrm, n_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(grd, g_ref, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(motor, x[[S.WL_SPEED, S.WR_SPEED, S.FW_SPEED]])
        assert hull[0] == 0.0
        # The state is on the rolling manifold of plants/state.py.
        r, d = 0.08, 0.15
        assert x[S.V] - d * x[S.YAW_RATE] - r * (x[S.THETA_DOT] + x[S.WL_SPEED]) == pytest.approx(0, abs=1e-12)
        assert x[S.V] + d * x[S.YAW_RATE] - r * (x[S.THETA_DOT] + x[S.WR_SPEED]) == pytest.approx(0, abs=1e-12)


def test_lying_dynamics_equal_the_plant_contact_law_and_rest_pose():
    """Where the hull springs are well compressed the smoothing is negligible: the lying model must
    give the numpy plant's accelerations, wheel loads and hull force (its non-smooth law)."""
    pm = phase_model("reference")
    x_rest = resting_state("reference", flywheel_speed=1047.2)
    assert pm.theta_rest == pytest.approx(x_rest[S.THETA], abs=1e-9)
    model = PlantModel.from_vehicle("reference", 1)
    rng = np.random.default_rng(np.random.SeedSequence(77))
    for _ in range(10):
        z = np.array([x_rest[S.THETA] + rng.uniform(-1e-4, 2e-4), rng.normal(0, 0.1), rng.uniform(0, 2),
                      rng.normal(0, 0.01), rng.uniform(900, 1100)])
        u = rng.uniform(-0.5, 0.5, 3) * np.array([1.2, 1.2, 0.2])
        x = np.asarray(pm.full(z)).ravel()
        xd, aux = rhs(x[None], u[None], np.ones((1, 2), bool), model)
        zdot, nrm, grd, _, hull = (np.asarray(e).ravel() for e in pm.lying(z, u))
        np.testing.assert_allclose(zdot, xd[0, [S.THETA, S.V, S.YAW_RATE, S.THETA_DOT, S.FW_SPEED]],
                                   rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(nrm, aux.normal[0], rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(grd[:2], aux.ground[0, :2], rtol=1e-5, atol=1e-5)
        assert grd[2] == pytest.approx(aux.ground[0, 2] + aux.ground[0, 3], abs=1e-5)
        assert hull[0] == pytest.approx(aux.hull_normal[0], rel=1e-5)


# --- the time-optimal solution -------------------------------------------------------------------

def _plant_check(traj, settings):
    """Constraint use of ``traj`` evaluated on the numpy plant at every node with both adjacent torques."""
    v = load_vehicle(traj.vehicle)
    model = PlantModel.from_vehicle(v, 1)
    mu = v.ground.friction
    fric, normal = [], []
    for k in range(len(traj.u)):
        for j in (k, k + 1):
            _, aux = rhs(traj.x[j][None], traj.u[k][None], np.ones((1, 2), bool), model)
            N, G = aux.normal[0], aux.ground[0]
            normal.extend(N)
            fric += [math.hypot(G[0], G[2]) / (mu * N[0]), math.hypot(G[1], G[3]) / (mu * N[1])]
    tau_use = np.max(np.abs(traj.u) / model.tau_max[0])
    speed_use = np.max(np.abs(traj.x[:, [S.WL_SPEED, S.WR_SPEED, S.FW_SPEED]]) / model.speed_max[0])
    corners = hull_corners(v)
    th = traj.x[int(np.sum(traj.phase == 1)):, S.THETA]          # the rising nodes, the junction included
    clearance = np.min(v.wheels.radius - np.sin(th)[:, None] * corners[:, 0] + np.cos(th)[:, None] * corners[:, 2])
    return max(fric), min(normal), tau_use, speed_use, clearance


def test_time_optimal_solves_into_the_final_set(time_traj):
    t = time_traj
    assert t.success and t.status in SUCCESS_STATUSES
    assert t.objective == "time"
    assert t.final_theta <= FAST.final_theta_max + 1e-6
    assert t.final_theta >= FAST.final_theta_min - 1e-6
    assert abs(t.final_theta_dot) <= FAST.final_theta_dot + 1e-6
    assert abs(t.final_yaw_rate) <= FAST.final_yaw_rate + 1e-6
    assert abs(t.x[-1, S.V]) <= FAST.final_forward_speed + 1e-6
    # Starts lying at rest on the plant's rest pose with the flywheel at the nominal speed.
    x0 = resting_state("reference", flywheel_speed=1047.2)
    np.testing.assert_allclose(t.x[0], x0, atol=1e-7)
    # It must lift off: the hull leaves the floor and the time is the objective (plus a small regulariser).
    assert 0 < t.liftoff_time <= t.lying_time + 1e-9 < t.final_time
    assert t.objective_value == pytest.approx(t.final_time, rel=0.05)
    assert t.constraint_violation < 1e-5


def test_constraints_hold_on_the_numpy_plant(time_traj, energy_traj):
    for traj in (time_traj, energy_traj):
        fric, n_min, tau_use, speed_use, clearance = _plant_check(traj, FAST)
        assert fric <= FAST.friction_margin + 1e-3        # friction cone with the optimiser's margin
        assert n_min > 0.0                                 # both wheels loaded
        assert tau_use <= 1.0 + 1e-6                       # motor torque limits
        assert speed_use <= FAST.speed_margin + 1e-6       # motor speed limits, out of the plant's taper
        assert clearance >= -1e-6                          # no hull corner below the floor while rising
        # The optimiser's own report agrees with the independent evaluation where they overlap.
        assert traj.max_friction_use >= fric - 1e-3
        assert traj.max_torque_use == pytest.approx(tau_use, abs=1e-9)


def test_open_loop_replay_on_the_plant_reaches_the_claim(time_traj, time_replay):
    """The issue's check: the optimiser's torques, held on its grid, on the full plant."""
    rp = time_replay
    assert not rp.slipping.any()
    assert rp.final_theta <= THETA_MAX + REPLAY_TOL
    # ...and it follows the optimised trajectory all the way, not only at the end.
    dev = np.abs(rp.x[:, S.THETA] - time_traj.x[:, S.THETA])
    assert np.max(dev) < math.radians(0.5)
    assert np.max(np.abs(rp.x[:, S.YAW_RATE] - time_traj.x[:, S.YAW_RATE])) < 0.1
    assert abs(rp.x[-1, S.THETA_DOT] - time_traj.final_theta_dot) < 0.1
    # Positions (integrated from the speeds in post-processing) agree with the plant's.
    assert np.max(np.hypot(rp.x[:, S.X] - time_traj.x[:, S.X], rp.x[:, S.Y] - time_traj.x[:, S.Y])) < 0.02
    # The reported energy against the same trapezoid on the plant's motor speeds.
    ws = rp.x[:, [S.WL_SPEED, S.WR_SPEED, S.FW_SPEED]]
    h = np.diff(time_traj.t)[:, None]
    e_plant = np.sum(0.5 * h * (np.maximum(0, time_traj.u * ws[:-1]) + np.maximum(0, time_traj.u * ws[1:])))
    assert time_traj.energy == pytest.approx(e_plant, rel=0.02)


def test_energy_objective_uses_less_energy_and_time_objective_is_faster(time_traj, energy_traj):
    e, t = energy_traj, time_traj
    assert e.success and e.objective == "energy"
    assert "time-optimal" in e.initial_guess
    assert e.energy < 0.5 * t.energy
    assert t.final_time < e.final_time
    assert e.final_theta <= FAST.final_theta_max + 1e-6
    # The energy objective is the reported energy up to the smoothing and the regulariser.
    assert e.objective_value == pytest.approx(e.energy, rel=0.1, abs=0.2)
    # The slower energy-optimal rise also holds up open loop on the plant.
    rp = replay_open_loop(e)
    assert not rp.slipping.any()
    assert rp.final_theta <= THETA_MAX + REPLAY_TOL


def test_best_yaw_rate_is_reported_and_lift_off_obeys_the_moment_balance(time_traj):
    """The paper's open question, the best wheel speed: the optimum's yaw rate and counter-rotation,
    recomputed here, and at lift-off the gyroscopic moment (with the wheel motors' reaction, which
    also pitches the body) must beat gravity, as in eq. 24."""
    from plants.reduced import composite_inertias
    t = time_traj
    yaw = np.abs(t.x[:, S.YAW_RATE])
    assert t.peak_yaw_rate == pytest.approx(np.max(yaw))
    assert t.mean_yaw_rate == pytest.approx(np.sum(0.5 * np.diff(t.t) * (yaw[1:] + yaw[:-1])) / t.final_time)
    # Rolling without slip: (ω_R − ω_L)/2 = Ω d/r exactly (paper: Ω = ω_w r/d).
    np.testing.assert_allclose(t.wheel_speed, t.x[:, S.YAW_RATE] * 0.15 / 0.08, atol=1e-9)
    assert t.peak_wheel_speed == pytest.approx(t.peak_yaw_rate * 0.15 / 0.08)
    ci = composite_inertias("reference")
    k = int(np.argmin(np.abs(t.t - t.liftoff_time)))
    th, Om, wf = t.x[k, S.THETA], t.x[k, S.YAW_RATE], t.x[k, S.FW_SPEED]
    wheel_pitch = abs(t.u[k - 1, 0] + t.u[k - 1, 1])
    assert ci.I1p * wf * Om + wheel_pitch >= ci.mh * ci.g * math.sin(th)
    # Lifting needs yaw in the sense that lifts (Ω ω_f > 0, plants/state.py).
    assert Om * wf > 0


def test_warm_start_from_a_stored_trajectory_returns_the_same_optimum(time_traj):
    again = optimise_tiltup("reference", settings=FAST, initial=time_traj)
    assert again.success
    assert "time trajectory" in again.initial_guess
    assert again.final_time == pytest.approx(time_traj.final_time, rel=1e-3)
    assert again.iterations < time_traj.iterations
    with pytest.raises(InputError, match="initial"):
        optimise_tiltup("paper-prototype", settings=FAST, initial=time_traj)


# --- infeasible vehicle ------------------------------------------------------------------------

def test_infeasible_vehicle_is_a_status_not_an_exception():
    """The paper's prototype cannot stand up (physics notes): a failed solve, counted fallback and all.
    (With the default 500 iterations ipopt ends Infeasible_Problem_Detected after ~750 iterations,
    ~65 s; capped here.)"""
    traj = optimise_tiltup("paper-prototype", settings=OptimiserSettings(max_iter=25))
    assert not traj.success
    assert traj.status not in SUCCESS_STATUSES
    assert traj.constraint_violation > 1e-3
    # L-BFGS failed, so the exact Hessian was tried once from its last iterate; both runs are logged.
    assert traj.fallbacks == 1
    assert "limited-memory" in traj.solver_log and "exact" in traj.solver_log
    assert traj.iterations == 50
    with pytest.raises(TrajectoryError, match="not solved"):
        traj.reference(0.1)


# --- reference interpolation ---------------------------------------------------------------------

def test_reference_interpolates_states_and_holds_torques(time_traj):
    t = time_traj
    for k in (0, 5, len(t.u) - 1):
        xr, ur = t.reference(t.t[k])
        np.testing.assert_allclose(xr, t.x[k], atol=1e-12)
        np.testing.assert_array_equal(ur, t.u[k])
        tm = 0.25 * t.t[k] + 0.75 * t.t[k + 1]
        xr, ur = t.reference(tm)
        np.testing.assert_allclose(xr, 0.25 * t.x[k] + 0.75 * t.x[k + 1], atol=1e-12)
        np.testing.assert_array_equal(ur, t.u[k])
    xr, ur = t.reference(np.array([-1.0, t.final_time, t.final_time + 5]))
    assert xr.shape == (3, S.NX) and ur.shape == (3, S.NU)
    np.testing.assert_array_equal(xr[0], t.x[0])
    np.testing.assert_array_equal(xr[2], t.x[-1])
    np.testing.assert_array_equal(ur[2], t.u[-1])
    with pytest.raises(TrajectoryError):
        t.reference(float("nan"))


# --- files -------------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".json", ".npz"])
def test_file_round_trip(time_traj, tmp_path, suffix):
    path = tmp_path / f"traj{suffix}"
    (time_traj.to_json if suffix == ".json" else time_traj.to_npz)(path)
    back = TiltupTrajectory.from_file(path)
    for name in ("t", "x", "u", "phase"):
        np.testing.assert_array_equal(getattr(back, name), getattr(time_traj, name))
    assert back.summary() == time_traj.summary()
    assert back.settings == time_traj.settings
    assert list(tmp_path.iterdir()) == [path]          # no temporary file left behind


def test_bad_trajectory_files_name_the_field(time_traj, tmp_path):
    good = tmp_path / "good.json"
    time_traj.to_json(good)
    data = json.loads(good.read_text())

    def write(name, mutate):
        d = json.loads(json.dumps(data))
        mutate(d)
        p = tmp_path / name
        p.write_text(json.dumps(d))
        return p
    cases = {
        "x": lambda d: d.pop("x"),
        "shape": lambda d: d.__setitem__("u", d["u"][:-1]),
        "t: must be strictly increasing": lambda d: d["t"].__setitem__(3, d["t"][2]),
        "format": lambda d: d.__setitem__("format", "other"),
        "energy": lambda d: d.__setitem__("energy", "lots"),
        "objective": lambda d: d.__setitem__("objective", "speed"),
    }
    for i, (field, mutate) in enumerate(cases.items()):
        with pytest.raises(TrajectoryError, match=field.split(":")[0]) as exc:
            TiltupTrajectory.from_file(write(f"bad{i}.json", mutate))
        assert f"bad{i}.json" in str(exc.value)
    nan = tmp_path / "nan.json"
    nan.write_text(good.read_text().replace(str(data["x"][2][3]), "NaN", 1))
    with pytest.raises(TrajectoryError, match="x: contains NaN"):
        TiltupTrajectory.from_file(nan)
    with pytest.raises(TrajectoryError, match="suffix"):
        TiltupTrajectory.from_file(good.rename(tmp_path / "good.txt"))
    with pytest.raises(TrajectoryError, match="no such"):
        TiltupTrajectory.from_file(tmp_path / "missing.json")


# --- settings ------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value", [
    ("lying_intervals", 0), ("rising_intervals", 2.5), ("lying_substep", -1e-3), ("rising_time_max", math.inf),
    ("friction_margin", 1.5), ("speed_margin", 0.0), ("final_theta_max", -0.5), ("torque_weight", -1.0),
    ("hessian", "newton"), ("mu_strategy", "fast"), ("flywheel_speed", -3.0), ("phase_time_min", 5.0),
])
def test_settings_are_validated(field, value):
    with pytest.raises(InputError, match=field):
        OptimiserSettings(**{field: value})


def test_bad_arguments_raise_input_error():
    with pytest.raises(InputError, match="objective"):
        optimise_tiltup("reference", objective="speed")
    with pytest.raises(InputError, match="flywheel_speed"):
        optimise_tiltup("reference", settings=OptimiserSettings(flywheel_speed=1250.0))


# --- CLI -------------------------------------------------------------------------------------------

def test_cli_optimise_writes_files_and_prints_units(tmp_path, capsys):
    out, png = tmp_path / "traj.json", tmp_path / "traj.png"
    code = main(["optimise", "reference", "--objective", "time", "--out", str(out), "--plot", str(png)])
    text = capsys.readouterr().out
    assert code == 0, text
    for needle in ("Solve_Succeeded", "final time T", " s", "deg | rad/s | rad/s", "of mu N", " J", "open-loop replay",
                   "0 exact-Hessian fallbacks"):
        assert needle in text
    back = TiltupTrajectory.from_file(out)
    assert back.success and back.final_theta <= THETA_MAX + 1e-6
    assert png.stat().st_size > 1000


def test_cli_infeasible_vehicle_exits_1_with_status(tmp_path, capsys):
    out = tmp_path / "pp.json"
    code = main(["optimise", "paper-prototype", "--max-iter", "10", "--out", str(out), "--json"])
    cap = capsys.readouterr()
    assert code == 1
    summary = json.loads(cap.out)                  # strict JSON (nan written as null)
    assert summary["success"] is False and summary["status"] not in SUCCESS_STATUSES
    code = main(["optimise", "paper-prototype", "--max-iter", "10", "--out", str(out)])
    cap = capsys.readouterr()
    assert code == 1
    assert "no tilt-up found" in cap.out and "ipopt status" in cap.out and "cannot lift off" in cap.out
    assert "solver runs:" in cap.out
    assert "Traceback" not in cap.out + cap.err
    assert not out.exists()


def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys):
    assert main(["optimise", "no-such-vehicle"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no-such-vehicle" in err[0]
    assert main(["optimise", "reference", "--out", str(tmp_path / "nofolder" / "t.json")]) == 2
    assert "folder does not exist" in capsys.readouterr().err


# --- default grid (slow) ---------------------------------------------------------------------------

@pytest.mark.slow
def test_default_grid_both_objectives_replay_on_the_plant():
    for obj in ("time", "energy"):
        traj = optimise_tiltup("reference", objective=obj)
        assert traj.success, traj.status
        rp = replay_open_loop(traj)
        assert not rp.slipping.any()
        assert rp.final_theta <= THETA_MAX + math.radians(1.0)
