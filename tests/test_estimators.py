"""Estimators (controllers/estimators.py) against independent answers.

* Pure step = stateful wrapper, step by step; batched = single trial.
* kf_step = filterpy's KalmanFilter (joint update) on the same sequence, with skipped updates and
  a varying accelerometer variance; the covariance recursion converges to scipy's DARE solution.
* Complementary filter: frequency response from python-control vs its closed-form z-transfer
  function, complementarity with the gyro path, and the continuous 2nd-order form at low frequency.
* α–β wheel trackers vs Kalata's closed form; wheel speeds and yaw rate from encoders + gyro.
* Front end: compensation removes the rotation-induced acceleration; magnitude and clipping rejection.
* The issue-6 table targets on the multibody tilt-up (plants/multibody via plant_truth) and the
  synthetic balancing truth; the accelerometer-trusting filter without compensation is worse.
* Gyro saturation flagged and counted; bias converges lying still; the zero-rate update's bias
  variance is its closed form; the rest detector forgets a shock and sees a rocking body.
"""
from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import control
import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from controllers.estimators import (ComplementaryDesign, Estimator, TiltFilter, accel_variance, alpha_beta_gains,
                                    cf_initial, cf_step, design_complementary, design_estimator,
                                    design_front_end, design_kalman, estimator_initial, estimator_step,
                                    export_coefficients, front_end_initial, front_end_step, kalman_filterpy_reference,
                                    kf_initial, kf_step, pitch_error, run_estimator)
from plants import state as S
from plants.checks import InputError
from plants.scenario import load_scenario
from plants.sensors import (ImuParams, SensorRecord, balancing_truth, plant_truth, sense, still_truth,
                            tiltup_truth, trial_generators)
from plants.vehicle import load_vehicle

SCENARIO = Path(__file__).resolve().parent.parent / "examples" / "scenarios" / "reference_tiltup.toml"
V = load_vehicle("reference")
NOISE_ONLY_R = {"unmodelled_accel": 0.0, "unmodelled_accel_per_rate": 0.0}


def _trial(rec: SensorRecord, i: int) -> SensorRecord:
    """Trial i of a record as a 1-trial record."""
    sl = slice(i, i + 1)
    return rec._replace(gyro=rec.gyro[:, sl], accel=rec.accel[:, sl], gyro_saturated=rec.gyro_saturated[:, sl],
                        accel_saturated=rec.accel_saturated[:, sl], counts=rec.counts[:, sl],
                        gyro_bias=rec.gyro_bias[:, sl])


@pytest.fixture(scope="module")
def reduced_rec():
    """Synthetic tilt-up (reduced model, O fixed) after 1 s still, 3 trials."""
    tr = tiltup_truth(V, yaw_rate=5.6, ramp_time=0.5, still_time=1.0)
    return tr, sense(tr, V, trial_generators(61, 3))


@pytest.fixture(scope="module")
def multibody_rec():
    """Multibody tilt-up to just past 10° after 2 s lying still, 3 trials."""
    tr = plant_truth(replace(load_scenario(SCENARIO), duration=1.0), still_time=2.0)
    assert math.isfinite(tr.events["handover"])
    return tr, sense(tr, V, trial_generators(62, 3))


@pytest.fixture(scope="module")
def balancing_rec():
    tr = balancing_truth(V, duration=6.0, still_time=2.0)
    return tr, sense(tr, V, trial_generators(63, 3))


# --- pure = wrapper, batched = single ----------------------------------------------------------

@pytest.mark.parametrize("tilt", list(TiltFilter))
def test_pure_step_equals_stateful_wrapper(reduced_rec, tilt):
    _, rec = reduced_rec
    d = design_estimator(V, tilt=tilt)
    est = Estimator(d)
    est.reset(3)
    st = estimator_initial(d, 3)
    for k in range(0, len(rec.t), 3):          # every third step of the record: still, ramp and rise
        st, e_pure = estimator_step(st, rec.sample(k), d)
        e_wrap = est.step(rec.sample(k))
        for name, a, b in zip(e_pure._fields, e_pure, e_wrap):
            np.testing.assert_array_equal(a, b, err_msg=f"{name} at step {k}")
    assert est.fallbacks["accel_rejected"].tolist() == st.n_accel_rejected.tolist()


@pytest.mark.parametrize("tilt", list(TiltFilter))
def test_batched_equals_single_trial(reduced_rec, tilt):
    _, rec = reduced_rec
    d = design_estimator(V, tilt=tilt)
    batch = run_estimator(d, rec)
    for i in range(3):
        one = run_estimator(d, _trial(rec, i))
        for name, a, b in zip(batch._fields, batch, one):
            np.testing.assert_allclose(a[:, i], b[:, 0], rtol=1e-12, atol=1e-15, err_msg=name)


def test_wrapper_rejects_wrong_shapes_and_unreset_use():
    d = design_estimator(V)
    est = Estimator(d)
    with pytest.raises(InputError, match="reset"):
        est.step(None)
    est.reset(2)
    _, rec = None, sense(still_truth(V, duration=0.01), V, trial_generators(1, 3))
    with pytest.raises(InputError, match="sample.gyro"):
        est.step(rec.sample(0))


# --- Kalman filter vs filterpy and the DARE ------------------------------------------------------

def test_kf_step_matches_filterpy_on_the_same_sequence():
    d = design_kalman(V, front_end=design_front_end(V))
    rng = np.random.default_rng(5)
    K, n = 400, 2
    t = np.arange(K) * d.dt
    theta = 0.3 * np.sin(2 * t)[:, None] + np.zeros(n)
    gyro = np.gradient(theta, d.dt, axis=0) + 0.01 + rng.normal(0, math.sqrt(d.R_gyro), (K, n))
    acc = theta + rng.normal(0, 0.05, (K, n))
    gyro_ok = rng.random((K, n)) > 0.1
    acc_ok = rng.random((K, n)) > 0.2
    still = rng.random((K, n)) > 0.5
    r_a = accel_variance(still, rng.uniform(0, 5, (K, n)), d)
    x0 = np.array([[0.1, 0.0, 0.0], [-0.1, 0.2, 0.005]])
    st = kf_initial(n, d, x0[:, 0], x0[:, 1], x0[:, 2])
    xs, Ps = np.empty((K, n, 3)), np.empty((K, n, 3, 3))
    assert d.R_zero_rate > 0        # the zero-rate row joins the update where still
    for k in range(K):
        st, _ = kf_step(st, gyro[k], gyro_ok[k], acc[k], acc_ok[k], r_a[k], d, still[k])
        xs[k], Ps[k] = st.x, st.P
    xr, Pr = kalman_filterpy_reference(d, gyro, gyro_ok, acc, acc_ok, r_a, x0, still=still)
    np.testing.assert_allclose(xs, xr, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(Ps, Pr, rtol=1e-8, atol=1e-18)


def test_steady_state_gain_is_the_dare_solution():
    # A bias PSD large enough that the recursion converges in a few thousand steps.
    d = design_kalman(V, bias_psd=1e-4, unmodelled_accel=0.5, zero_rate_std=0.0)
    st = kf_initial(1, d, 0.0)
    r_a = np.full(1, d.R_accel)
    for _ in range(20000):
        prior_P = d.F @ st.P[0] @ d.F.T + d.Q
        st, _ = kf_step(st, np.zeros(1), np.ones(1, bool), np.zeros(1), np.ones(1, bool), r_a, d)
    # recursion (kf_step) vs scipy.linalg.solve_discrete_are (inside design_kalman)
    np.testing.assert_allclose(prior_P, d.P_ss_prior, rtol=1e-6)
    np.testing.assert_allclose(st.P[0], d.P_ss, rtol=1e-6)
    H = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]])
    R = np.diag([d.R_gyro, d.R_accel])
    K = prior_P @ H.T @ np.linalg.inv(H @ prior_P @ H.T + R)
    np.testing.assert_allclose(d.K_ss, K, rtol=1e-6, atol=1e-12)
    # the still gain trusts the accelerometer more
    assert d.K_ss_still[0, 1] > d.K_ss[0, 1] and d.bandwidth_still > d.bandwidth


def test_steady_state_at_rest_with_the_zero_rate_update_is_the_dare_solution():
    d = design_kalman(V, bias_psd=1e-4)
    st = kf_initial(1, d, 0.0)
    r_a, yes = np.full(1, d.R_accel_still), np.ones(1, bool)
    for _ in range(20000):
        prior_P = d.F @ st.P[0] @ d.F.T + d.Q
        st, _ = kf_step(st, np.zeros(1), yes, np.zeros(1), yes, r_a, d, still=yes)
    # recursion with three sequential updates vs the DARE with the three rows (gyro, accel, zero rate)
    np.testing.assert_allclose(st.P[0], d.P_ss_still, rtol=1e-6)
    H = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    R = np.diag([d.R_gyro, d.R_accel_still, d.R_zero_rate])
    K = prior_P @ H.T @ np.linalg.inv(H @ prior_P @ H.T + R)
    np.testing.assert_allclose(np.column_stack([d.K_ss_still, d.K_ss_still_zero_rate]), K, rtol=1e-6, atol=1e-12)
    # With θ̇ pinned to 0, z_g − z_0 measures the random-walk bias with variance R = R_g + R_0 per step:
    # the scalar steady state P = (−q + √(q² + 4qR))/2, q = q_b Δt (the accelerometer adds a little)
    q, R1 = d.bias_psd * d.dt, d.R_gyro + d.R_zero_rate
    assert d.P_ss_still[2, 2] == pytest.approx((-q + math.sqrt(q * q + 4 * q * R1)) / 2, rel=0.01)
    off = design_kalman(V, bias_psd=1e-4, zero_rate_std=0.0)
    assert d.P_ss_still[2, 2] < off.P_ss_still[2, 2]


def test_kalman_bandwidth_is_the_minus_3db_point():
    d = design_kalman(V)
    rows = np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])     # gyro, accel, zero rate
    for K, bw in ((d.K_ss, d.bandwidth), (np.column_stack([d.K_ss_still, d.K_ss_still_zero_rate]), d.bandwidth_still)):
        H = rows[:K.shape[1]]
        A = (np.eye(3) - K @ H) @ d.F
        # x_k = A x_{k−1} + K z_k, output θ̂ = e₁ᵀ x_k: D = e₁ᵀ K
        sys = control.ss(A, A @ K[:, 1:2], np.array([[1.0, 0, 0]]), K[:1, 1:2], d.dt)
        g = lambda f: abs(sys(np.exp(2j * np.pi * f * d.dt)))
        assert g(bw) / g(1e-6) == pytest.approx(1 / math.sqrt(2), abs=0.01)


# --- complementary filter transfer function ----------------------------------------------------

def _cf_matrices(d: ComplementaryDesign, still: bool):
    """(A, B, C, D) of cf_step with x = (θ, b), u = (ω, θ_acc), y = θ, by probing the (linear) step."""
    def step(x, u):
        st = cf_initial(1, x[0], x[1])
        _, (th, _, b) = cf_step(st, np.array([u[0]]), np.zeros(1, bool), np.array([u[1]]), np.ones(1, bool),
                                np.array([still]), d)
        return np.array([th[0], b[0]])
    A = np.column_stack([step(e, np.zeros(2)) for e in np.eye(2)])
    B = np.column_stack([step(np.zeros(2), e) for e in np.eye(2)])
    return A, B, A[:1], B[:1]


@pytest.mark.parametrize("still", [False, True])
def test_complementary_frequency_response_matches_closed_form(still):
    d = design_complementary(V, crossover=0.05, crossover_still=0.5)
    A, B, C, D = _cf_matrices(d, still)
    sys = control.ss(A, B, C, D, d.dt)
    kt, kb = (d.k_theta_still, d.k_bias_still) if still else (d.k_theta, d.k_bias)
    fc = d.crossover_still if still else d.crossover
    f = np.logspace(-3, 2, 60)
    z = np.exp(2j * np.pi * f * d.dt)
    resp = sys(z)                                   # (1, 2, len(f)): gyro path, accelerometer path
    # T(z) = [k_θ(z² − z) + Δt k_b z] / [(1 − k_θ)(z − 1)² + k_θ(z² − z) + Δt k_b z]
    T = (kt * (z * z - z) + d.dt * kb * z) / ((1 - kt) * (z - 1) ** 2 + kt * (z * z - z) + d.dt * kb * z)
    np.testing.assert_allclose(resp[0, 1], T, rtol=1e-9)
    # complementary: a gyro reading the backward difference of θ and an accelerometer reading θ
    # reproduce θ exactly, i.e. G_ω(z)(1 − z⁻¹)/Δt + T(z) = 1
    np.testing.assert_allclose(resp[0, 0] * (1 - 1 / z) / d.dt + resp[0, 1], 1.0, atol=1e-9)
    # well below Nyquist the continuous form (2ζω_c s + ω_c²)/(s² + 2ζω_c s + ω_c²)
    wc, s = 2 * np.pi * fc, 2j * np.pi * f
    Tc = (2 * d.damping * wc * s + wc ** 2) / (s * s + 2 * d.damping * wc * s + wc ** 2)
    low = f < 5.0
    np.testing.assert_allclose(resp[0, 1][low], Tc[low], rtol=0.03, atol=1e-4)


# --- wheels and yaw -----------------------------------------------------------------------------

def test_alpha_beta_gains_match_kalata_closed_form():
    for dt, sa, sm in ((0.002, 50.0, 1e-3), (0.01, 1.0, 0.1), (0.1, 3.0, 0.5)):
        a, b = alpha_beta_gains(dt, sa, sm)
        lam = sa * dt * dt / sm                           # tracking index Λ
        r = (4 + lam - math.sqrt(8 * lam + lam * lam)) / 4
        a_k = 1 - r * r
        b_k = 2 * (2 - a_k) - 4 * math.sqrt(1 - a_k)
        assert a == pytest.approx(a_k, rel=1e-8) and b == pytest.approx(b_k, rel=1e-8)


def test_wheel_speeds_and_yaw_rate_from_encoders_and_gyro(reduced_rec):
    tr, rec = reduced_rec
    est = run_estimator(design_estimator(V), rec)
    x = rec.x
    after = rec.t > 0.1                                   # past the trackers' start-up
    ws_err = est.wheel_speeds[after] - x[after][:, None, [S.WL_SPEED, S.WR_SPEED]]
    yaw_err = est.yaw_rate[after] - x[after][:, None, S.YAW_RATE]
    assert np.abs(x[:, S.WR_SPEED]).max() > 10            # rad/s: the wheels do turn
    # the trackers' own steady-state speed std (quantisation q²/12, wheel acceleration σ_a = 50 rad/s²)
    wd = design_estimator(V).wheels
    F = np.array([[1.0, wd.dt], [0.0, 1.0]])
    Q = wd.accel_std ** 2 * np.array([[wd.dt ** 4 / 4, wd.dt ** 3 / 2], [wd.dt ** 3 / 2, wd.dt ** 2]])
    r = wd.count_to_rad ** 2 / 12
    P = solve_discrete_are(F.T, np.array([[1.0], [0.0]]), Q, np.array([[r]]))
    sd_speed = math.sqrt(P[1, 1] - P[1, 0] ** 2 / (P[0, 0] + r))          # posterior, ≈ 0.16 rad/s
    assert np.sqrt(np.mean(ws_err ** 2)) < sd_speed
    # yaw rate: gyro (noise 4 mrad/s per sample) with the encoder correction; measured ≈ 0.01 rad/s
    assert np.sqrt(np.mean(yaw_err ** 2)) < 0.03
    # forward speed of O is zero (O fixed): r (θ̇ + mean wheel speed) cancels
    assert np.abs(est.forward_speed[after]).max() < 0.05


def test_yaw_rate_offset_from_xz_gyro_bias_is_removed_by_the_encoders():
    ip = ImuParams.from_vehicle(V, gyro_turn_on_bias=0.02)         # 1.1 °/s per axis
    rec = sense(still_truth(V, theta=0.0, duration=6.0), V, trial_generators(64, 3), imu_params=ip)
    est = run_estimator(design_estimator(V), rec)
    raw = np.abs(rec.gyro_bias[0, :, 2])                             # Ω_g = ω_z at θ = 0: offset = b_z
    late = rec.t > 4.0                                                # 5 time constants of the 0.2 Hz correction
    assert raw.max() > 0.01
    # the mean offset is gone (the sample-to-sample gyro noise, 4 mrad/s, stays)
    assert np.all(np.abs(est.yaw_rate[late].mean(axis=0)) < 0.05 * raw)
    assert np.abs(est.yaw_rate[late]).max() < 0.5 * raw.max()


# --- front end ---------------------------------------------------------------------------------

def test_magnitude_and_clipping_rejection():
    fe = design_front_end(V, reject_threshold=1.0)
    th = 0.4
    g = np.array([-9.81 * math.sin(th), 0.0, 9.81 * math.cos(th)])
    accel = np.stack([g, 1.2 * g, g, g, 0.95 * g])
    no = np.zeros(5, bool)
    sat_a = np.array([False, False, True, False, False])
    sat_g = np.array([False, False, False, True, False])
    _, tm = front_end_step(front_end_initial(5), np.zeros((5, 3)), accel, np.zeros(5), np.full(5, th), sat_a,
                           sat_g, fe)
    # 0.2 g = 1.96 m/s² > 1 m/s² rejected; 0.05 g = 0.49 accepted; clipped accel or (compensating) gyro rejected
    assert tm.rejected.tolist() == [False, True, True, True, False]
    np.testing.assert_allclose(tm.theta, th, atol=1e-12)
    np.testing.assert_allclose(tm.magnitude_error, [0, 0.2 * 9.81, 0, 0, -0.05 * 9.81], atol=1e-9)
    _, tm = front_end_step(front_end_initial(5), np.zeros((5, 3)), accel, np.zeros(5), np.full(5, th), no, no,
                           design_front_end(V, reject=False))
    assert not tm.rejected.any()


def test_compensation_removes_rotation_induced_acceleration(reduced_rec):
    tr, _ = reduced_rec
    clean = ImuParams.from_vehicle(V, gyro_noise_density=0.0, accel_noise_density=0.0, gyro_bias_instability=0.0,
                                   gyro_rate_random_walk=0.0, gyro_turn_on_bias=0.0)
    rec = sense(tr, V, trial_generators(65, 1), imu_params=clean)
    win = (tr.events["yaw_start"], tr.events["handover"])
    comp = pitch_error(run_estimator(design_estimator(V, compensate=True, reject=False), rec), rec, win,
                       accel_only=True)
    raw = pitch_error(run_estimator(design_estimator(V, compensate=False, reject=False), rec), rec, win,
                      accel_only=True)
    # measured: compensated accelerometer tilt ≈ 0.2° RMS (lag of the differenced gyro), raw ≈ 14°
    assert raw.rms_deg > 5.0 and comp.rms_deg < 0.05 * raw.rms_deg, (comp, raw)


# --- the issue-6 targets and the table -----------------------------------------------------------

def test_compensated_kalman_meets_tiltup_target_on_multibody_plant(multibody_rec):
    tr, rec = multibody_rec
    win = (tr.events["yaw_start"], tr.events["handover"])
    est = run_estimator(design_estimator(V, compensate=True), rec)
    kf, acc = pitch_error(est, rec, win), pitch_error(est, rec, win, accel_only=True)
    assert kf.rms_deg <= 1.0, kf            # issue-6 target; measured ≈ 0.06°
    # the accelerometer alone is far off here (O accelerates, wheels slip): the gyro carries the pitch
    assert acc.rms_deg > 5.0, acc


def test_uncompensated_filter_that_trusts_the_accelerometer_is_worse_during_tiltup(multibody_rec, reduced_rec):
    for (tr, rec), margin in ((multibody_rec, 1.2), (reduced_rec, 3.0)):
        win = (tr.events["yaw_start"], tr.events["handover"])
        comp = pitch_error(run_estimator(design_estimator(V, compensate=True, tilt_options=NOISE_ONLY_R), rec),
                           rec, win)
        raw = pitch_error(run_estimator(design_estimator(V, compensate=False, tilt_options=NOISE_ONLY_R), rec),
                          rec, win)
        # measured (3 trials): multibody 2.0° vs 2.8° RMS; reduced model (O fixed) 0.1° vs 1.0° RMS
        assert raw.rms_deg > margin * comp.rms_deg and raw.max_deg > comp.max_deg, (comp, raw)


def test_compensated_kalman_meets_balancing_target(balancing_rec):
    tr, rec = balancing_rec
    kf = pitch_error(run_estimator(design_estimator(V), rec), rec, (tr.events["start"], tr.events["end"]))
    assert kf.rms_deg <= 0.2, kf            # issue-6 target; measured ≈ 0.1°


# --- saturation and start-up ---------------------------------------------------------------------

def test_gyro_saturation_is_detected_flagged_and_counted(reduced_rec):
    tr, rec_ok = reduced_rec
    assert not rec_ok.gyro_saturated.any()
    ip = ImuParams.from_vehicle(V, gyro_range=4.0)                  # below the 5.6 rad/s yaw rate
    rec = sense(tr, V, trial_generators(66, 2), imu_params=ip)
    assert rec.gyro_saturated.any()
    for tilt in TiltFilter:
        d = design_estimator(V, tilt=tilt)
        est = Estimator(d)
        est.reset(2)
        flags = np.array([est.step(rec.sample(k)).gyro_saturated for k in range(len(rec.t))])
        np.testing.assert_array_equal(flags, rec.gyro_saturated)
        np.testing.assert_array_equal(est.fallbacks["gyro_saturated"], rec.gyro_saturated.sum(axis=0))
        # the accelerometer is not used while the compensation's rates are clipped
        assert est.fallbacks["accel_rejected"].min() >= rec.gyro_saturated.sum(axis=0).min()


@pytest.mark.parametrize("tilt,tol", [(TiltFilter.KALMAN, 1e-3), (TiltFilter.COMPLEMENTARY, 2e-3)])
def test_gyro_bias_converges_lying_still(tilt, tol):
    rec = sense(still_truth(V, theta=math.pi / 2, duration=4.0), V, trial_generators(67, 4))
    est = run_estimator(design_estimator(V, tilt=tilt), rec)
    true_b = rec.gyro_bias[:, :, 1]
    err = est.gyro_bias - true_b
    assert np.abs(true_b[0]).max() > 5e-3                    # turn-on bias 0.5 °/s: something to find
    assert np.abs(err[-1]).max() < tol                         # rad/s after 4 s
    assert np.all(np.abs(err[-1]) < np.abs(err[100]) + 1e-4)   # still converging at 0.2 s
    assert est.still[-1].all() and not est.still[0].any()


def test_kalman_bias_error_is_within_its_covariance():
    d = design_estimator(V)
    rec = sense(still_truth(V, theta=math.pi / 2, duration=4.0), V, trial_generators(68, 8))
    st = estimator_initial(d, 8)
    for k in range(len(rec.t)):
        st, e = estimator_step(st, rec.sample(k), d)
    sd = np.sqrt(st.tilt.P[:, 2, 2])
    z = (e.gyro_bias - rec.gyro_bias[-1, :, 1]) / sd
    assert np.all(np.abs(z) < 4.0), z


def test_zero_rate_update_calibrates_the_bias_in_a_second():
    """Lying still 1 s: with the zero-rate update the bias variance is the closed form (R_g + R_0)/N over
    the N still steps (the gyro reading is the bias), the error is within it, and it is several times
    smaller than the accelerometer-only calibration's."""
    rec = sense(still_truth(V, theta=math.pi / 2, duration=1.0), V, trial_generators(69, 16))
    out = {}
    for name, opts in (("zaru", {}), ("accel only", {"zero_rate_std": 0.0})):
        d = design_estimator(V, tilt_options=opts)
        st, n_still = estimator_initial(d, 16), np.zeros(16)
        for k in range(len(rec.t)):
            st, e = estimator_step(st, rec.sample(k), d)
            n_still += e.still
        out[name] = (e.gyro_bias - rec.gyro_bias[-1, :, 1], np.sqrt(st.tilt.P[:, 2, 2]), n_still, d.tilt)
    err, sd, n_still, t = out["zaru"]
    assert n_still.min() > 250                               # still after the detector's 0.25 s
    np.testing.assert_allclose(sd, np.sqrt((t.R_gyro + t.R_zero_rate) / n_still), rtol=0.05)
    assert np.all(np.abs(err / sd) < 4.0)
    rms = lambda e: float(np.sqrt(np.mean(e * e)))
    assert rms(err) < 0.4 * rms(out["accel only"][0]), (rms(err), rms(out["accel only"][0]))   # measured 0.17 vs 0.84 mrad/s


def _front_end_run(fe, gyro, accel):
    st = front_end_initial(1)
    still, means = np.zeros(len(gyro), bool), np.empty((len(gyro), 3))
    z = np.zeros(1, bool)
    for k in range(len(gyro)):
        st, tm = front_end_step(st, gyro[k][None], accel[k][None], np.zeros(1), np.zeros(1), z, z, fe)
        still[k], means[k] = tm.still[0], st.mean_gyro[0]
    return still, means


def test_rest_detector_forgets_a_shock_and_sees_an_oscillation():
    # uncompensated, so that the shock ends on a known sample (compensating, the differenced gyro's
    # low-pass carries the rate step for a few more samples)
    fe = design_front_end(V, compensate=False)
    rng = np.random.default_rng(70)
    K, dt = 1000, fe.dt
    sg, sa = fe.still_rate_dev / 6, fe.still_accel_dev / 6           # one control sample's noise per axis
    gyro = 0.01 + sg * rng.standard_normal((K, 3))                   # a turn-on bias of 0.01 rad/s
    accel = np.array([-9.81, 0.0, 0.0]) + sa * rng.standard_normal((K, 3))   # lying, θ = π/2
    k0, k1 = 100, 125                                                # a 50 ms shock: the body drops onto its hull
    accel[k0:k1, 0] += 5.0
    gyro[k0:k1, 1] += 0.5
    still, means = _front_end_run(fe, gyro, accel)
    # the means are the plain means of the samples since the shock, until the exponential takes over
    m = np.arange(1, fe.still_mean_cap + 1)
    np.testing.assert_allclose(means[k1 + m - 1], np.cumsum(gyro[k1:], axis=0)[m - 1] / m[:, None], rtol=1e-12)
    # still exactly still_steps after the shock (the definition), and from then on
    assert not still[k0:k1 + fe.still_steps - 1].any() and still[k1 + fe.still_steps - 1:].all()
    # an oscillation inside the level bound |ω| < still_rate (a rocking body) is never still
    t = np.arange(K) * dt
    rock = gyro.copy()
    rock[:, 1] += 0.05 * np.sin(2 * np.pi * 1.5 * t)
    assert not _front_end_run(fe, rock, accel)[0].any()


# --- export and validation -------------------------------------------------------------------------

@pytest.mark.parametrize("tilt", list(TiltFilter))
def test_export_coefficients_name_value_unit(tilt):
    d = design_estimator(V, tilt=tilt)
    c = export_coefficients(d)
    assert all(isinstance(k, str) and len(v) == 2 and isinstance(v[1], str) and math.isfinite(v[0])
               for k, v in c.items())
    assert c["dt"][0] == pytest.approx(1 / V.control.rate) and c["lever_arm_z"][0] == V.imu.position[2]
    assert c["still_steps"][0] == d.front_end.still_steps
    if tilt is TiltFilter.KALMAN:
        assert c["kf_R_accel_still"][0] == d.tilt.R_accel_still and c["kf_Q11"][0] == d.tilt.Q[1, 1]
        assert c["kf_kappa"][0] == d.tilt.unmodelled_accel_per_rate
    else:
        assert c["cf_k_theta_still"][0] == d.tilt.k_theta_still


def test_design_validation():
    with pytest.raises(InputError, match="TiltFilter"):
        design_estimator(V, tilt="kalman")
    with pytest.raises(InputError, match="reject_threshold"):
        design_front_end(V, reject_threshold=-1.0)
    with pytest.raises(InputError, match="per trial"):
        design_kalman(V, imu_params=ImuParams.from_vehicle(V, gyro_noise_density=[1e-4, 2e-4]))
    with pytest.raises(InputError, match="crossover"):
        design_complementary(V, crossover=0.0)
    with pytest.raises(InputError, match="unmodelled_accel"):
        design_kalman(V, unmodelled_accel=-1.0)
