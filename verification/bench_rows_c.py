"""``tiltup bench`` row: the exported C controller step (issue 9 goal ≤ 5 µs per step).

The step (controllers/c/tiltup_controller.c: estimator update, supervisor, tilt-up law, scheduled
LQR, saturation and rate limits) is compiled with ``-std=c99 -O2`` (verification/sil.build_library)
and timed inside C (``tiltup_bench`` in controllers/c/tiltup_sil.c) with
``clock_gettime(CLOCK_MONOTONIC)`` around every call, over the scripted sensor sequence of
verification/sil.scripted_log (10 s at 500 Hz through every mode).  The headline is the steps in
BALANCE (estimator + supervisor + LQR with the schedule interpolation all active); the mean over
all modes, timed as a whole loop without the per-call clock reads, is in the note.  Each per-call
sample includes one clock read (≈ 20–30 ns).

Baseline: the Python controller the C was ported from (Estimator.step then Supervisor.step, one
trial, as in the closed loop), timed per call with ``time.perf_counter`` over the same sequence.

``quick`` uses a 3 × 2 gain schedule (the node search is shorter; the work per step is otherwise
the same) so that the row does not wait for the full design; the full row uses the reference
vehicle's default design.
"""
from __future__ import annotations

import tempfile
import time

import numpy as np

from controllers.supervisor import Mode

GOAL_S = 5e-6


def _design(quick: bool):
    from .system import controller_design
    if not quick:
        return controller_design("reference")
    from controllers.design import DesignSettings, design_balance
    from .system import controller_design_from_balance
    st = DesignSettings(yaw_rate_nodes=(-4.0, 0.0, 4.0), flywheel_speed_factors=(0.9, 1.1))
    return controller_design_from_balance("reference", design_balance("reference", st))


def bench_c_row(quick: bool) -> dict:
    from . import sil
    design = _design(quick)
    art = sil.controller_artefact(design)
    log = sil.scripted_log(design.vehicle, seed=5).trial(0)
    with tempfile.TemporaryDirectory(prefix="tiltup-bench-c-") as tmp:
        c = sil.CController(sil.build_library(art, tmp, "double"), art)
        seq = np.zeros(log.steps, c.input_dtype)
        seq["gyro"], seq["accel"] = log.gyro[:, 0], log.accel[:, 0]
        seq["gyro_saturated"], seq["accel_saturated"] = log.gyro_saturated[:, 0], log.accel_saturated[:, 0]
        seq["counts"], seq["flywheel_speed"] = log.counts[:, 0], log.flywheel_speed[:, 0]
        modes = c.run(seq)["mode"]
        c.bench(seq, 3)                                  # warm-up
        loop_ns, step_ns = c.bench(seq, 20 if quick else 200)
    bal = modes == Mode.BALANCE
    ours = step_ns[:, bal].ravel() * 1e-9
    # Python baseline on the same sequence (BALANCE steps timed; the rest run to keep the state right)
    block = sil.PythonBlock(design, n=1)
    K = int(np.flatnonzero(bal)[-1]) + 1 if quick else log.steps
    py = []
    for rep in range(1 if quick else 3):
        block.reset(1)
        for k in range(K):
            s, wf = log.sample(k), log.flywheel_speed[k]
            t0 = time.perf_counter()
            block.step(s, wf)
            t1 = time.perf_counter()
            if bal[k]:
                py.append(t1 - t0)
    py = np.asarray(py)
    med, p99 = float(np.median(ours)), float(np.percentile(ours, 99))
    base = float(np.median(py))
    return {"name": f"C controller step (estimator + supervisor + scheduled LQR, double, "
                    f"{'3 x 2' if quick else '{} x {}'.format(*design.balance.schedule.shape)} schedule)",
            "per": "step", "ours_median_s": med, "ours_p99_s": p99,
            "ours_q25_s": float(np.percentile(ours, 25)), "ours_q75_s": float(np.percentile(ours, 75)),
            "baseline_median_s": base, "baseline_p99_s": float(np.percentile(py, 99)),
            "ratio": base / med, "goal": f"<= {GOAL_S * 1e6:.0f} us per step", "met": bool(med <= GOAL_S),
            "baseline": "the Python controller (Estimator.step + Supervisor.step, n = 1)",
            "note": f"BALANCE steps, per-call clock_gettime; all modes, whole-loop mean "
                    f"{float(np.median(loop_ns)):.0f} ns/step",
            "steps": int(ours.size)}
