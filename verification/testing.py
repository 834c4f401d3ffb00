"""Toy trial functions for testing the campaign machinery (runner, store, falsifier, report).

NO PHYSICS: these stand in for the closed loop so the Monte Carlo machinery can
be tested quickly and independently.  They honour the trial-function contract of
verification/runner.py: ``fn(campaign, specs) -> list[TrialResult]``, every
metric of verification/requirements.py, parameters drawn first and noise after
from each trial's own stream, batched over the trials with numpy.

:func:`toy_oscillator`: after a "handover" at t_h, θ follows a noisy damped
oscillator, integrated by semi-implicit Euler for the whole batch at once
(trial = leading axis):

    t_h = 3 + 20 (m/m₀ − 1) + 0.3 w₀,    ω = 6 μ / 0.8,    ζ = 0.7 − 0.25 d
    θ̈ = −ω² θ − 2 ζ ω θ̇ + 0.2 w(t),     θ(t_h) = 0.12 + 0.02 w₁,   θ̇ jumps by J/0.4 at t_h + 1 s
    u = −(3 θ + 0.3 θ̇),   command jump = 0.02 + 0.3 |θ(t_h) − 0.12|,   settling judged before the push

(m chassis.mass, μ ground.friction, d control.delay_samples, J push.impulse,
w white noise of the trial's stream).  Only +, −, ×, ÷ and comparisons act on
batched arrays, so every trial's numbers are bit-identical whichever other
trials share its batch.

:func:`toy_bowl`: a closed-form "margin landscape" with a known worst case for
testing the falsifier: the tilt metric peaks at push.impulse = 0.21 N s,
ground.friction = 0.7, where the tilt_bound margin is −0.1 (plus a small term
from the trial's noise stream, so a replay must reuse the stream to agree).
"""
from __future__ import annotations

import math
import os
import time

import numpy as np

from .campaign import Campaign, TrialResult, TrialSpec, draw_trial, nominal_parameters

__all__ = ["toy_oscillator", "toy_with_context", "toy_bowl", "BOWL_CENTRE", "BOWL_WORST_MARGIN", "raises_on_trial"]

_DT = 0.01   # s, toy integration step


def _nominal(campaign):
    nom = nominal_parameters(campaign)
    nom.setdefault("chassis.mass", 2.8)
    nom.setdefault("ground.friction", 0.8)
    return nom


def toy_oscillator(campaign: Campaign, specs: list[TrialSpec]) -> list[TrialResult]:
    """The noisy damped oscillator of the module docstring, for a batch of trials."""
    sleep = float(campaign.options.get("sleep_s_per_trial", 0.0))
    nom = _nominal(campaign)
    r = campaign.requirements
    b = len(specs)
    n = int(round(campaign.duration / _DT))
    t = np.arange(n) * _DT
    params = []
    w = np.empty((b, n))            # process noise, one row per trial
    w0 = np.empty(b)
    w1 = np.empty(b)
    e = np.empty(b)
    for j, spec in enumerate(specs):
        p, rng = draw_trial(campaign, spec, nom)
        params.append(p)
        w0[j], w1[j], e[j] = rng.standard_normal(3)
        w[j] = rng.standard_normal(n)
    m = np.array([p.get("chassis.mass", nom["chassis.mass"]) for p in params])
    mu = np.array([p.get("ground.friction", nom["ground.friction"]) for p in params])
    d = np.array([p.get("control.delay_samples", 0.0) for p in params])
    J = np.array([p.get("push.impulse", 0.0) for p in params])
    tau_max = np.array([p.get("motors.wheel.torque_limit", 1.2) for p in params])

    # t_h = 3 + 20 (m/m₀ − 1) + 0.3 w₀
    t_h = 3.0 + 20.0 * (m / nom["chassis.mass"] - 1.0) + 0.3 * w0
    handed = t_h < campaign.duration - 3.0
    k_h = np.where(handed, np.floor(t_h / _DT), n).astype(int)
    omega = 6.0 * mu / 0.8
    zeta = 0.7 - 0.25 * d
    th = np.where(handed, 0.12 + 0.02 * w1, 0.0)
    thd = np.zeros(b)
    theta = np.zeros((b, n))
    u = np.zeros((b, n))
    k_push = k_h + int(round(1.0 / _DT))
    for k in range(n):
        active = k >= k_h
        thd = thd + np.where(k == k_push, J / 0.4, 0.0)
        # θ̈ = −ω² θ − 2 ζ ω θ̇ + 0.2 w
        acc = -omega * omega * th - 2.0 * zeta * omega * thd + 0.2 * w[:, k]
        thd = np.where(active, thd + _DT * acc, 0.0)
        th = np.where(active, th + _DT * thd, th)
        theta[:, k] = th
        u[:, k] = np.where(active, -(3.0 * th + 0.3 * thd), 0.0)

    results = []
    for j, spec in enumerate(specs):
        mt = {k: None for k in ("handover_time_s", "max_abs_theta_2s_after_handover_rad", "command_jump_max_Nm",
                                "torque_rate_max_Nm_s", "settling_time_s", "estimation_error_at_switch_rad",
                                "peak_abs_theta_after_switch_rad")}
        mt.update(handover_count=0.0, mode_switches=0.0, chatter_count=0.0, fell_in_balance=0.0, simulation_diverged=0.0,
                  torque_limit_Nm=float(tau_max[j]), torque_rate_limit_Nm_s=200.0, slip_in_balance_s=0.0)
        absu = np.abs(u[j])
        mt["saturated_time_s"] = float(np.count_nonzero(absu > tau_max[j]) * _DT)
        mt["energy_J"] = math.fsum(u[j] * u[j]) * _DT   # fsum: exact, independent of memory layout
        if handed[j]:
            kh = int(k_h[j])
            after = np.abs(theta[j, kh:])
            win = after[: int(round(r.tilt_window_s / _DT))]
            mt["handover_time_s"] = float(t_h[j])
            mt["handover_count"] = 1.0
            mt["mode_switches"] = 1.0
            mt["max_abs_theta_2s_after_handover_rad"] = float(win.max())
            mt["peak_abs_theta_after_switch_rad"] = float(after.max())
            mt["fell_in_balance"] = float(after.max() > 0.6)
            mt["command_jump_max_Nm"] = 0.02 + 0.3 * abs(float(theta[j, kh]) - 0.12)
            rate = np.abs(np.diff(u[j, kh: kh + int(round(r.torque_rate_window_s / _DT)) + 1])) / _DT
            mt["torque_rate_max_Nm_s"] = float(rate.max()) if rate.size else 0.0
            before_push = after[: int(k_push[j] - kh)]
            outside = np.flatnonzero(before_push >= r.settle_band_rad)
            if outside.size == 0:
                mt["settling_time_s"] = 0.0
            elif outside[-1] < before_push.size - 1:
                mt["settling_time_s"] = float((outside[-1] + 1) * _DT)
            mt["slip_in_balance_s"] = float(np.count_nonzero(absu[kh:] > 1.2 * mu[j]) * _DT)
            mt["estimation_error_at_switch_rad"] = float(abs(0.004 * e[j]))
        series = {"t": t[::5].copy(), "theta": theta[j, ::5].copy(), "u": u[j, ::5].copy()}
        results.append(TrialResult(index=spec.index, params=params[j], metrics=mt, series=series))
    if sleep:
        time.sleep(sleep * b)
    return results


def toy_with_context(campaign: Campaign, specs: list[TrialSpec], context=None) -> list[TrialResult]:
    """:func:`toy_oscillator` with the runner's context protocol (``toy_with_context.prepare``): the extra
    metric ``context_pid`` is the id of the process where the context was prepared (−1 without one)."""
    results = toy_oscillator(campaign, specs)
    pid = -1.0 if context is None else float(context["pid"])
    for r in results:
        r.metrics["context_pid"] = pid
    return results


def _prepare_toy(campaign: Campaign) -> dict:
    return {"pid": os.getpid(), "campaign": campaign.name}


toy_with_context.prepare = _prepare_toy


#: where toy_bowl is worst: (push.impulse N s, ground.friction), and its tilt_bound margin there (noise aside)
BOWL_CENTRE = (0.21, 0.7)
BOWL_WORST_MARGIN = -0.1


def toy_bowl(campaign: Campaign, specs: list[TrialSpec]) -> list[TrialResult]:
    """Closed-form metrics with one known worst case (module docstring); no series."""
    nom = _nominal(campaign)
    bound = campaign.requirements.tilt_bound_rad
    out = []
    for spec in specs:
        p, rng = draw_trial(campaign, spec, nom)
        a = p.get("push.impulse", 0.0)
        mu = p.get("ground.friction", 0.8)
        bump = math.exp(-(((a - BOWL_CENTRE[0]) / 0.05) ** 2 + ((mu - BOWL_CENTRE[1]) / 0.07) ** 2))
        # tilt margin = 1 − max|θ|/bound = 0.5 − 0.6·bump − 0.001|w|
        theta_max = bound * (0.5 + 0.6 * bump + 0.001 * abs(rng.standard_normal()))
        mt = dict(handover_time_s=2.0, handover_count=1.0, mode_switches=1.0, chatter_count=0.0,
                  max_abs_theta_2s_after_handover_rad=theta_max, fell_in_balance=0.0, simulation_diverged=0.0,
                  command_jump_max_Nm=0.01,
                  torque_limit_Nm=1.2, torque_rate_max_Nm_s=10.0, torque_rate_limit_Nm_s=200.0,
                  saturated_time_s=0.0, settling_time_s=0.2, slip_in_balance_s=0.0,
                  estimation_error_at_switch_rad=0.001, energy_J=1.0, peak_abs_theta_after_switch_rad=theta_max)
        out.append(TrialResult(index=spec.index, params=p, metrics=mt, series=None))
    return out


def raises_on_trial(campaign: Campaign, specs: list[TrialSpec]) -> list[TrialResult]:
    """toy_oscillator that raises when the batch contains trial ``[simulation].raise_on``."""
    bad = campaign.options.get("raise_on")
    if any(s.index == bad for s in specs):
        raise RuntimeError(f"toy failure on trial {bad}")
    return toy_oscillator(campaign, specs)
