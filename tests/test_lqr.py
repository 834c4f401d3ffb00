"""LQR design and loop margins (controllers/lqr.py) against independent answers.

- the Riccati equations themselves (DARE / CARE residuals) and the gain formulas;
- lqr vs dlqr as the sample period shrinks (weights scaled by T);
- gain margins against the closed-loop eigenvalues with the gain of one input scaled to k_low / k_up;
- delay margins against the closed loop with whole samples of delay inserted at that input only;
- the error paths: wrong shapes, indefinite weights, an unstabilisable plant, an unweighted boundary mode;
- batched feedback = row-by-row feedback, and the saturation.
"""
from __future__ import annotations

import math

import control as ct
import numpy as np
import pytest

from controllers.lqr import (DesignError, WeightError, bryson_weights, check_weights, closed_loop, feedback,
                             loop_margins, lqr_design)
from plants.linearise import NB, balance_dynamics, linearise, operating_point
from plants.vehicle import load_vehicle

PRESETS = ("reference", "paper-prototype")


def _weights(v):
    xm = [0.5, math.radians(10), 1.0, 2.0, 1.0, 0.2 * v.flywheel.nominal_speed]
    um = [v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit]
    return bryson_weights(xm, um)


@pytest.fixture(scope="module")
def models():
    out = {}
    for name in PRESETS:
        v = load_vehicle(name)
        lin = linearise(v, dynamics=balance_dynamics(v))
        W = _weights(v)
        out[name] = (v, lin, W, lqr_design(lin.discrete, W.Q, W.R))
    return out


@pytest.mark.parametrize("name", PRESETS)
def test_dlqr_satisfies_dare_and_stabilises(name, models):
    _, lin, W, res = models[name]
    A, B = np.asarray(lin.discrete.A), np.asarray(lin.discrete.B)
    Q, R, S, K = W.Q, W.R, res.S, res.K
    G = R + B.T @ S @ B
    # DARE: S = AᵀSA − AᵀSB (R + BᵀSB)⁻¹ BᵀSA + Q
    resid = A.T @ S @ A - A.T @ S @ B @ np.linalg.solve(G, B.T @ S @ A) + Q - S
    assert np.max(np.abs(resid)) < 1e-8 * np.max(np.abs(S))
    np.testing.assert_allclose(K, np.linalg.solve(G, B.T @ S @ A), rtol=1e-8, atol=1e-10)
    assert np.all(np.linalg.eigvalsh(S) > 0)
    np.testing.assert_allclose(np.sort_complex(res.poles), np.sort_complex(np.linalg.eigvals(A - B @ K)), atol=1e-12)
    assert np.max(np.abs(res.poles)) < 1
    # poles_s maps back: exp(s T) = z.
    np.testing.assert_allclose(np.exp(res.poles_s * lin.dt), res.poles, atol=1e-12)


def test_lqr_satisfies_care_and_dlqr_converges_to_it_as_dt_shrinks(models):
    v, lin, W, _ = models["reference"]
    sysc = lin.continuous
    A, B = np.asarray(sysc.A), np.asarray(sysc.B)
    rc = lqr_design(sysc, W.Q, W.R)
    S = rc.S
    # CARE: AᵀS + SA − S B R⁻¹ Bᵀ S + Q = 0,  K = R⁻¹ Bᵀ S
    resid = A.T @ S + S @ A - S @ B @ np.linalg.solve(W.R, B.T @ S) + W.Q
    assert np.max(np.abs(resid)) < 1e-8 * np.max(np.abs(S))
    np.testing.assert_allclose(rc.K, np.linalg.solve(W.R, B.T @ S), rtol=1e-8, atol=1e-10)
    assert np.max(rc.poles.real) < 0
    # Σ_k (xᵀQx + uᵀRu) T → ∫ (xᵀQx + uᵀRu) dt: dlqr with Q T, R T tends to lqr, error O(T).
    errs = []
    for T in (1e-3, 1e-4):
        sd = sysc.sample(T, "zoh")
        rd = lqr_design(sd, W.Q * T, W.R * T)
        errs.append(np.max(np.abs(rd.K - rc.K)) / np.max(np.abs(rc.K)))
    assert errs[1] < 1e-2
    assert errs[0] / errs[1] == pytest.approx(10, rel=0.3)


@pytest.mark.parametrize("name", PRESETS)
def test_gain_margins_are_exactly_marginal_in_closed_loop_eigenvalues(name, models):
    _, lin, _, res = models[name]
    A, B = np.asarray(lin.discrete.A), np.asarray(lin.discrete.B)
    margins = loop_margins(lin.discrete, res.K)
    assert [m.input for m in margins] == ["tau_wheel_left", "tau_wheel_right", "tau_flywheel"]

    def rho(i, k):
        Kk = res.K.copy()
        Kk[i] *= k
        return np.max(np.abs(np.linalg.eigvals(A - B @ Kk)))

    for i, m in enumerate(margins):
        assert rho(i, 1.0) < 1
        for k, inside in ((m.gain_margin_lower, 1.001), (m.gain_margin_upper, 0.999)):
            if k == 0 or math.isinf(k):
                continue
            # Just inside the margin the loop is stable, just outside it is not.
            assert rho(i, k * inside) < 1 < rho(i, k / inside)
            assert rho(i, k) == pytest.approx(1.0, abs=1e-6)
        assert 30 < m.phase_margin_deg <= 180
    # The wheel loops are open-loop unstable (the pitch pole): a lower gain margin exists.
    assert 0 < margins[0].gain_margin_lower < 1 and margins[0].open_loop_unstable_poles >= 1
    # The symmetric vehicle has the same margins at both wheels.
    assert margins[0].gain_margin_upper == pytest.approx(margins[1].gain_margin_upper, rel=1e-9)


def _delayed_at_input(sysd, i, d):
    """Discrete plant with d samples of delay at input i only (shift register on that channel)."""
    A, B = np.asarray(sysd.A), np.asarray(sysd.B)
    n, m = B.shape
    N = n + d
    Az = np.zeros((N, N))
    Bz = np.zeros((N, m))
    Az[:n, :n] = A
    Bz[:n] = B
    Bz[:n, i] = 0
    Az[:n, N - 1] = B[:, i]         # the plant sees the oldest sample
    Bz[n, i] = 1.0
    for k in range(1, d):
        Az[n + k, n + k - 1] = 1.0
    return Az, Bz


@pytest.mark.parametrize("name", PRESETS)
def test_delay_margin_against_the_delayed_closed_loop(name, models):
    _, lin, _, res = models[name]
    T = lin.dt
    n = NB
    for i, m in enumerate(loop_margins(lin.discrete, res.K)[:2]):
        d_ok, d_bad = math.floor(m.delay_margin_s / T), math.ceil(m.delay_margin_s / T)
        assert d_ok >= 1 and d_bad > d_ok
        for d, stable in ((d_ok, True), (d_bad, False)):
            Az, Bz = _delayed_at_input(lin.discrete, i, d)
            Kz = np.hstack([res.K, np.zeros((3, d))])
            r = np.max(np.abs(np.linalg.eigvals(Az - Bz @ Kz)))
            assert (r < 1) == stable, (i, d, r, m.delay_margin_s)
        assert Az.shape[0] == n + d_bad


def test_continuous_margins_agree_with_eigenvalues():
    v = load_vehicle("reference")
    lin = linearise(v, discrete=False)
    W = _weights(v)
    res = lqr_design(lin.continuous, W.Q, W.R)
    A, B = np.asarray(lin.continuous.A), np.asarray(lin.continuous.B)
    m = loop_margins(lin.continuous, res.K)[0]
    Kk = res.K.copy()
    Kk[0] *= m.gain_margin_lower
    assert np.max(np.linalg.eigvals(A - B @ Kk).real) == pytest.approx(0.0, abs=1e-6)
    # Continuous LQR: upper gain margin infinite, lower ≤ 1/2, phase margin ≥ 60° (Safonov & Athans, 1977).
    assert math.isinf(m.gain_margin_upper)
    assert m.gain_margin_lower <= 0.5 + 1e-9
    assert m.phase_margin_deg >= 60 - 1e-6


def test_bad_weights_are_named():
    lin = linearise("reference")
    W = _weights(load_vehicle("reference"))
    with pytest.raises(WeightError, match=r"Q: expected shape \(6, 6\), got \(5, 5\)"):
        lqr_design(lin.discrete, np.eye(5), W.R)
    Qbad = W.Q.copy()
    Qbad[1, 1] = -1.0
    with pytest.raises(WeightError, match="Q: must be positive semidefinite.*indefinite"):
        lqr_design(lin.discrete, Qbad, W.R)
    with pytest.raises(WeightError, match="R: must be positive definite"):
        lqr_design(lin.discrete, W.Q, np.diag([1.0, 1.0, 0.0]))
    with pytest.raises(WeightError, match="R: must be symmetric"):
        check_weights(W.Q, W.R + np.triu(np.ones((3, 3)), 1), 6, 3)
    with pytest.raises(WeightError, match=r"input_max\[2\] = 0.0"):
        bryson_weights(np.ones(6), [1.0, 1.0, 0.0])
    with pytest.raises(WeightError, match=r"state_max\[1\] = -1.0"):
        bryson_weights([1.0, -1.0, 1, 1, 1, 1], [1.0, 1.0, 1.0])


def test_unstabilisable_and_unweighted_boundary_mode_are_named():
    v = load_vehicle("reference")
    lin = linearise(v)
    W = _weights(v)
    # Without the wheel motors only the flywheel acts; at Ω = 0 it cannot move the pitch.
    with pytest.raises(DesignError, match=r"not stabilisable: the mode at .*s = \+12.93.*theta.* is unstable.*tau_wheel_left, tau_wheel_right have a zero"):
        lqr_design(lin.discrete, W.Q, W.R, available=[False, False, True])
    # A boundary integrator that Q does not see: the distance s.
    Q = W.Q.copy()
    Q[0, 0] = 0.0
    with pytest.raises(DesignError, match=r"Q gives no weight.*\(mostly s"):
        lqr_design(lin.discrete, Q, W.R)
    # The flywheel alone at a spinning point couples to pitch through H Ω, but not to s and v.
    op = operating_point(v, 4.0)
    lin4 = linearise(v, op)
    with pytest.raises(DesignError, match="not stabilisable"):
        lqr_design(lin4.discrete, W.Q, W.R, available=[False, False, True])


def test_feedback_sign_batched_and_saturated():
    rng = np.random.default_rng(np.random.SeedSequence(5, spawn_key=(0,)))
    x = rng.normal(size=(7, 6))
    K = rng.normal(size=(3, 6))
    x_eq = rng.normal(size=6)
    u_eq = rng.normal(size=3)
    u = feedback(x, K, x_eq, u_eq)
    for j in range(7):
        np.testing.assert_allclose(u[j], u_eq - K @ (x[j] - x_eq), rtol=1e-12)
    Kn = rng.normal(size=(7, 3, 6))
    xe = rng.normal(size=(7, 6))
    ue = rng.normal(size=(7, 3))
    un = feedback(x, Kn, xe, ue)
    for j in range(7):
        np.testing.assert_allclose(un[j], feedback(x[j:j + 1], Kn[j], xe[j], ue[j])[0], rtol=1e-12)
    umax = np.array([0.1, 0.2, 0.05])
    us = feedback(x, Kn, xe, ue, umax)
    np.testing.assert_allclose(us, np.clip(un, -umax, umax))
    assert np.any(np.abs(un) > umax)


def test_closed_loop_system_keeps_names():
    lin = linearise("reference")
    W = _weights(load_vehicle("reference"))
    res = lqr_design(lin.discrete, W.Q, W.R)
    cl = closed_loop(lin.discrete, res.K)
    assert list(cl.state_labels) == list(lin.discrete.state_labels)
    np.testing.assert_allclose(np.sort_complex(ct.poles(cl)), np.sort_complex(res.poles), atol=1e-10)
