"""IMU and encoder model (plants/sensors.py) against independent answers.

* Specific force at the lever arm vs second differences of the IMU point's world position on a
  trajectory of the full multibody plant (tilt-up from lying, wheels slipping); body rate vs
  the skew part of Rᵀ Ṙ by finite differences.
* White-noise standard deviation per sample N √f_s (plus the quantisation variance lsb²/12)
  inside the χ² acceptance interval; bias random walk std σ √t; Gauss–Markov variance.
* Saturation flags and quantisation; same seed → same noise; trial i's noise independent of the
  batch it runs in; per-trial parameter arrays = one IMU per parameter set.
* Encoder resolution and SensorSuite averaging.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from plants import state as S
from plants.checks import InputError
from plants.multibody import Plant, PlantModel, PlantSettings
from plants.scenario import initial_state, load_scenario
from plants.sensors import (PER_TRIAL_FIELDS, ControlSample, Encoders, Imu, ImuParams, SensorSuite,
                            average_samples, imu_position_world, imu_truth, plant_truth, sense, still_truth,
                            trial_generators)
from plants.vehicle import load_vehicle

SCENARIO = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "reference_tiltup.toml"
V = load_vehicle("reference")


def _rot(theta, psi):
    c, s, cp, sp = np.cos(theta), np.sin(theta), np.cos(psi), np.sin(psi)
    Rz = np.array([[cp, -sp, 0], [sp, cp, 0], [0, 0, 1]])
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return Rz @ Ry


@pytest.fixture(scope="module")
def plant_run():
    """0.6 s of the multibody tilt-up sampled at every RK4 step (0.5 ms): states, the plant's own ẋ,
    and a flag where ẋ may jump (a wheel's stick/slip mode or the hull's floor contact changed)."""
    sc = replace(load_scenario(SCENARIO), duration=0.6)
    plant = Plant(PlantModel.from_vehicle(sc.vehicle, 1), PlantSettings(), servo=(True,) * 3)
    plant.reset(initial_state(sc))
    cmd = np.array([sc.command])
    dt, m = plant.settings.dt, 1201
    x, xd, mode = np.empty((m, 13)), np.empty((m, 13)), np.empty((m, 3), bool)
    for j in range(m):
        d, aux = plant.derivative(cmd)
        x[j], xd[j] = plant.x[0], d[0]
        mode[j, :2], mode[j, 2] = plant.stick[0], aux.hull_normal[0] > 0
        plant.substep(cmd)
    jump = np.zeros(m, bool)
    jump[1:] = np.any(mode[1:] != mode[:-1], axis=1)
    return dt, x, xd, mode, jump


def test_specific_force_matches_second_difference_of_imu_position(plant_run):
    dt, x, xd, mode, jump = plant_run
    p = np.array(V.imu.position)
    _, f = imu_truth(x, xd, p, V.gravity)
    pos = imu_position_world(x, p)
    # a_P by central second difference (error ~ dt²/12 · a⁗)
    acc_fd = (pos[2:] - 2 * pos[1:-1] + pos[:-2]) / dt ** 2
    # f = Rᵀ (a_P − g⃗): back to world axes and remove gravity
    acc = np.array([_rot(a, b) @ ff for a, b, ff in zip(x[:, S.THETA], x[:, S.YAW], f)])[1:-1]
    acc[:, 2] -= V.gravity
    # A second difference straddling a jump of ẋ (contact mode change) is not an acceleration; nor
    # is it in the first 25 ms, where the servos switch on and the hull unloads in a few steps
    # (θ̈ changes by 10 rad/s² per RK4 step there).  Skip those samples only.
    t = np.arange(len(x)) * dt
    skip = (jump[:-2] | jump[1:-1] | jump[2:]) | (t[1:-1] < 0.025)
    ok = ~skip
    assert ok.sum() > 1100 and (~mode[:, :2]).any() and mode[:, 2].any() and mode[:, :2].all(axis=1).any(), \
        "the trajectory should include slipping, rolling and hull contact"
    err = np.abs(acc - acc_fd)[ok]
    scale = np.abs(acc_fd[ok]).max()
    assert scale > 2.0          # m/s²: a real test (lateral/forward accelerations of O, rotation)
    assert err.max() < 0.1 and np.percentile(err, 99) < 0.03, \
        f"max |a − a_fd| = {err.max():.3g} m/s² against accelerations up to {scale:.2f}"
    # and it matters: leaving out the acceleration of O (a_O) is far outside that tolerance
    x2, xd2 = x.copy(), xd.copy()
    x2[:, [S.V, S.VLAT]] = 0.0
    xd2[:, [S.V, S.VLAT]] = 0.0
    _, f2 = imu_truth(x2, xd2, p, V.gravity)
    acc2 = np.array([_rot(a, b) @ ff for a, b, ff in zip(x[:, S.THETA], x[:, S.YAW], f2)])[1:-1]
    acc2[:, 2] -= V.gravity
    assert np.abs(acc2 - acc_fd)[ok].max() > 10 * err.max()


def test_body_rate_matches_rotation_matrix_derivative(plant_run):
    dt, x, xd, _, _ = plant_run
    w, _ = imu_truth(x, xd, np.array(V.imu.position), V.gravity)
    R = np.array([_rot(a, b) for a, b in zip(x[:, S.THETA], x[:, S.YAW])])
    # [ω]× = Rᵀ Ṙ, Ṙ by central differences
    W = np.einsum("kji,kjl->kil", R[1:-1], (R[2:] - R[:-2]) / (2 * dt))
    w_fd = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=1)
    assert np.abs(w_fd - w[1:-1]).max() < 0.01 and np.abs(w).max() > 2.0


def test_specific_force_at_rest_is_gravity_in_body_axes():
    th = np.array([0.0, 0.3, math.pi / 2, -1.0])
    x = np.zeros((4, 13))
    x[:, S.THETA] = th
    w, f = imu_truth(x, np.zeros_like(x), (0.01, -0.02, 0.05), 9.81)
    np.testing.assert_allclose(f, np.stack([-9.81 * np.sin(th), 0 * th, 9.81 * np.cos(th)], 1), atol=1e-12)
    np.testing.assert_allclose(np.arctan2(-f[:, 0], f[:, 2]), th, atol=1e-12)
    assert not w.any()


def test_pure_yaw_gives_centripetal_force_at_lever_arm():
    # Upright (θ = 0), spinning at Ω about the vertical through O, IMU at p = (ρ, 0, h):
    # centripetal −Ω²ρ along body x, gravity along z, gyro (0, 0, Ω).
    Om, rho = 5.0, 0.04
    x = np.zeros((1, 13))
    x[0, S.YAW_RATE] = Om
    w, f = imu_truth(x, np.zeros_like(x), (rho, 0.0, 0.05), 9.81)
    np.testing.assert_allclose(f[0], [-Om ** 2 * rho, 0.0, 9.81], atol=1e-12)
    np.testing.assert_allclose(w[0], [0.0, 0.0, Om], atol=1e-12)


def test_plant_truth_holds_still_period_and_finds_handover():
    tr = plant_truth(replace(load_scenario(SCENARIO), duration=0.05), still_time=0.1)
    k = round(V.imu.rate * 0.1)
    assert np.all(tr.x[:k] == tr.x[0]) and not tr.xdot[:k].any()
    assert tr.events["yaw_start"] == pytest.approx(0.1)
    assert math.isnan(tr.events["handover"])          # 50 ms is not enough to rise to 10°
    with pytest.raises(InputError, match="not at rest"):
        moving = replace(load_scenario(SCENARIO), duration=0.01, lying=False, theta=0.2, theta_dot=1.0)
        plant_truth(moving, still_time=0.1)


# --- noise statistics ------------------------------------------------------------------------

def _quiet(**kw):
    """IMU params with every error term off except those given."""
    base = dict(gyro_noise_density=0.0, gyro_bias_instability=0.0, accel_noise_density=0.0,
                gyro_rate_random_walk=0.0, gyro_turn_on_bias=0.0, accel_bias=0.0)
    return ImuParams.from_vehicle(V, **{**base, **kw})


def _run_imu(params, gens, m, omega=None, f=None):
    imu = Imu(params)
    imu.reset(gens)
    n = len(gens)
    omega = np.zeros((n, 3)) if omega is None else omega
    f = np.zeros((n, 3)) if f is None else f
    g, a = np.empty((m, n, 3)), np.empty((m, n, 3))
    for j in range(m):
        smp = imu.step(omega, f)
        g[j], a[j] = smp.gyro, smp.accel
    return g, a, imu


def test_white_noise_std_per_sample_is_density_times_root_rate():
    ip = _quiet(gyro_noise_density=V.imu.gyro_noise_density, accel_noise_density=V.imu.accel_noise_density)
    m = 4000
    g, a, _ = _run_imu(ip, trial_generators(11, 2), m)
    for data, dens, lsb in ((g, ip.gyro_noise_density, ip.gyro_lsb), (a, ip.accel_noise_density, ip.accel_lsb)):
        x = data.reshape(-1)                 # 2 trials × 3 axes × m samples, independent
        nu = x.size - 1
        # rounding adds ≈ lsb²/12 (Sheppard) to the density's N² f_s
        var0 = dens ** 2 * ip.rate + lsb ** 2 / 12
        stat = nu * x.var(ddof=1) / var0
        lo, hi = stats.chi2.ppf([0.0005, 0.9995], nu)
        assert lo < stat < hi, f"sample variance {x.var(ddof=1):.4g} vs {var0:.4g}"
        assert abs(x.mean()) < 4 * math.sqrt(var0 / x.size)


def test_bias_random_walk_grows_as_root_time():
    sigma = 1e-3                                  # rad/s/√s, exaggerated for the test
    ip = _quiet(gyro_rate_random_walk=sigma)
    n, m = 300, 1600
    imu = Imu(ip)
    imu.reset(trial_generators(12, n))
    walk = np.empty((m, n, 3))
    for j in range(m):
        imu.step(np.zeros((n, 3)), np.zeros((n, 3)))
        walk[j] = imu.state.gyro_walk
    for j in (99, 399, 1599):                     # t = 0.1, 0.4, 1.6 s: std ∝ √t
        t = (j + 1) * ip.dt
        x = walk[j].reshape(-1)
        stat = (x.size) * np.mean(x ** 2) / (sigma ** 2 * t)      # χ²(3n) with known zero mean
        lo, hi = stats.chi2.ppf([0.0005, 0.9995], x.size)
        assert lo < stat < hi, f"t = {t}: std {x.std():.4g} vs σ√t = {sigma * math.sqrt(t):.4g}"


def test_gauss_markov_bias_variance_approaches_instability():
    ip = _quiet(gyro_bias_instability=1e-3, gyro_bias_correlation_time=0.05)
    n, m = 300, 300
    imu = Imu(ip)
    imu.reset(trial_generators(13, n))
    for _ in range(m):
        imu.step(np.zeros((n, 3)), np.zeros((n, 3)))
    phi = math.exp(-ip.dt / 0.05)
    var = 1e-6 * (1 - phi ** (2 * m))             # σ²(1 − φ^{2k}) from b₀ = 0
    x = imu.state.gyro_markov.reshape(-1)
    stat = x.size * np.mean(x ** 2) / var
    lo, hi = stats.chi2.ppf([0.0005, 0.9995], x.size)
    assert lo < stat < hi


def test_saturation_is_flagged_and_output_is_quantised():
    ip = _quiet()
    imu = Imu(ip)
    imu.reset(trial_generators(14, 3))
    w = np.array([[0.0, 1.234567, 0.0], [0.0, 40.0, 0.0], [-50.0, 0.0, 0.0]])      # range 34.9 rad/s
    f = np.array([[0.0, 0.0, 9.81], [0.0, 0.0, 9.81], [0.0, 200.0, 0.0]])           # range 156.9 m/s²
    smp = imu.step(w, f)
    assert smp.gyro_saturated.tolist() == [False, True, True]
    assert smp.accel_saturated.tolist() == [False, False, True]
    np.testing.assert_allclose(smp.gyro[1, 1], (2 ** 15 - 1) * ip.gyro_lsb)
    np.testing.assert_allclose(smp.gyro[2, 0], -ip.gyro_range)
    # quantised: integer multiples of the lsb, within half an lsb of the truth
    codes = smp.gyro[0] / ip.gyro_lsb
    np.testing.assert_allclose(codes, np.rint(codes), atol=1e-9)
    assert abs(smp.gyro[0, 1] - 1.234567) <= ip.gyro_lsb / 2
    assert ip.gyro_lsb == pytest.approx(34.9 / 2 ** 15)


def test_same_seed_same_noise_and_trial_independent_of_batch():
    ip = ImuParams.from_vehicle(V, gyro_scale_error=0.01)
    w = np.tile([0.1, -0.2, 0.3], (3, 1))
    children = np.random.SeedSequence(99).spawn(3)
    g3, a3, imu3 = _run_imu(ip, [np.random.default_rng(c) for c in children], 50, w, w)
    g3b, a3b, _ = _run_imu(ip, [np.random.default_rng(c) for c in children], 50, w, w)
    np.testing.assert_array_equal(g3, g3b)
    np.testing.assert_array_equal(a3, a3b)
    # trial 1 alone, and in a batch with other trials in front of it: identical
    g1, a1, imu1 = _run_imu(ip, [np.random.default_rng(children[1])], 50, w[:1], w[:1])
    other = np.random.default_rng(12345)
    g2, a2, _ = _run_imu(ip, [other, np.random.default_rng(children[1])], 50, w[:2], w[:2])
    np.testing.assert_array_equal(g3[:, 1], g1[:, 0])
    np.testing.assert_array_equal(g2[:, 1], g1[:, 0])
    np.testing.assert_array_equal(a3[:, 1], a1[:, 0])
    np.testing.assert_array_equal(imu3.gyro_bias[1], imu1.gyro_bias[0])
    assert not np.array_equal(g3[:, 0], g3[:, 1])
    # a different seed gives different noise
    gx, _, _ = _run_imu(ip, trial_generators(100, 3), 50, w, w)
    assert not np.array_equal(gx, g3)


def test_per_trial_parameter_arrays_equal_one_imu_per_parameter_set():
    dens = np.array([1e-4, 5e-4, 2e-3])
    bias = np.array([0.0, 0.01, 0.05])
    ip = ImuParams.from_vehicle(V, gyro_noise_density=dens, gyro_turn_on_bias=bias)
    assert ip.n_trials == 3 and set(("gyro_noise_density", "gyro_turn_on_bias")) <= set(PER_TRIAL_FIELDS)
    children = np.random.SeedSequence(7).spawn(3)
    w = np.zeros((3, 3))
    gb, _, _ = _run_imu(ip, [np.random.default_rng(c) for c in children], 30, w, w)
    for i in range(3):
        ipi = ImuParams.from_vehicle(V, gyro_noise_density=dens[i], gyro_turn_on_bias=bias[i])
        gi, _, _ = _run_imu(ipi, [np.random.default_rng(children[i])], 30, w[:1], w[:1])
        np.testing.assert_array_equal(gb[:, i], gi[:, 0])
    with pytest.raises(InputError, match="2 trials"):
        Imu(ImuParams.from_vehicle(V, gyro_noise_density=dens[:2])).reset(trial_generators(1, 3))
    with pytest.raises(InputError, match="different lengths"):
        ImuParams.from_vehicle(V, gyro_noise_density=dens[:2], accel_bias=bias)
    with pytest.raises(InputError, match="trial 1"):
        ImuParams.from_vehicle(V, gyro_noise_density=[1e-4, -1.0])
    with pytest.raises(InputError, match="unknown"):
        ImuParams.from_vehicle(V, gyro_colour=1.0)


@pytest.mark.parametrize("field,value", [("rate", 0.0), ("gyro_range", -1.0), ("gyro_noise_density", float("nan")),
                                         ("gyro_bits", 1), ("gyro_bits", 16.0), ("position", (0.0, 0.0)),
                                         ("gyro_turn_on_bias", -1e-3), ("accel_range", True)])
def test_imu_params_validation(field, value):
    with pytest.raises(InputError, match=field):
        ImuParams.from_vehicle(V, **{field: value})


# --- encoders and the control-rate suite -------------------------------------------------------

def test_encoder_resolution_and_counts():
    enc = Encoders(V)
    assert enc.resolution == pytest.approx(2 * math.pi / 2048)
    enc.reset(np.zeros((1, 2)))
    assert enc.step(np.array([[2 * math.pi, -2 * math.pi]])).tolist() == [[2048, -2048]]
    # one count is one resolution step: just below / at the first edge
    assert enc.step(np.array([[0.999 * enc.resolution, 1.001 * enc.resolution]])).tolist() == [[0, 1]]
    # with a sub-count phase the error is within one count either way
    enc.reset(np.zeros((50, 2)), trial_generators(3, 50))
    ang = np.random.default_rng(0).uniform(-20, 20, (50, 2))
    err = enc.step(ang) * enc.resolution - ang
    assert np.all(np.abs(err) <= enc.resolution)


def test_suite_averages_the_imu_samples_of_a_control_period():
    suite = SensorSuite(V)
    k = suite.k
    assert k == round(V.imu.rate / V.control.rate) == 2
    n = 2
    children = np.random.SeedSequence(5).spawn(n)
    suite.reset([np.random.default_rng(c) for c in children], np.zeros((n, 2)))
    rng = np.random.default_rng(1)
    w, f = rng.normal(0, 1, (k, n, 3)), rng.normal(0, 5, (k, n, 3))
    cs = suite.step(w, f, np.full((n, 2), 0.5))
    imu = Imu(V)
    gens = [np.random.default_rng(c) for c in children]
    imu.reset(gens)
    for g in gens:            # documented order: IMU power-on draws, encoder phases, then IMU noise
        g.random(2)
    s = [imu.step(w[j], f[j]) for j in range(k)]
    ref = average_samples(s, np.zeros((n, 2)))
    np.testing.assert_array_equal(cs.gyro, ref.gyro)
    np.testing.assert_array_equal(cs.accel, ref.accel)
    np.testing.assert_allclose(cs.gyro, (s[0].gyro + s[1].gyro) / 2)
    assert isinstance(cs, ControlSample) and cs.counts.dtype == np.int64
    assert np.all(np.abs(cs.counts - 0.5 / (2 * math.pi / 2048)) <= 1)


def test_sense_a_still_truth_reports_gravity_and_true_bias():
    tr = still_truth(V, theta=0.3, duration=0.2)
    rec = sense(tr, V, trial_generators(8, 3))
    assert rec.t[0] == pytest.approx(1 / V.control.rate) and rec.gyro.shape == (len(rec.t), 3, 3)
    # gyro mean = true bias (noise averages down); accel mean = gravity at θ = 0.3
    np.testing.assert_allclose(rec.gyro.mean(0), rec.gyro_bias.mean(0), atol=2e-3)
    np.testing.assert_allclose(rec.accel.mean((0, 1)), [-9.81 * math.sin(0.3), 0, 9.81 * math.cos(0.3)], atol=0.02)
    assert not rec.gyro_saturated.any() and not rec.accel_saturated.any()
