"""The MPC section of ``tiltup design`` (verification/cmd_design.py): settings, QP, and two checks.

``mpc_section(ctx) -> (dict, lines)`` with ``ctx`` a :class:`verification.cmd_design.DesignContext`.
The MPC (controllers/mpc.py) is set up on the design's ZOH linearisation at the nominal operating
point (Ω = 0, nominal ω_f, the design's input delay), with the design file's ``[mpc]`` table over
the defaults; the stage weights default to the balance design's Bryson weights, so with no
constraint active its first move is the discrete LQR's.  Reported, with units:

* horizon (steps and seconds), formulation, warm start, constraint stride, move blocks (pre-stabilised),
  OSQP settings;
* the constraints: wheel torque and flywheel torque limits, the (soft) wheel-speed bound, the
  soft tilt bound and its penalty;
* the QP: variables, rows, non-zeros;
* check ``unconstrained_equals_lqr``: at a 0.5° tilt (nothing active), the first move with tight
  OSQP tolerances against python-control's dlqr on the same (A, B, Q, R), within 1e-6 N m;
* check ``closed_loop``: 1 s of the MPC (default settings) on its linear model from a 17° tilt:
  torques never beyond the limits, the fallbacks (count, statuses) and the median OSQP solve time.
"""
from __future__ import annotations

import math

import control as ct
import numpy as np

from controllers import mpc as M
from plants.linearise import linearise

UNCONSTRAINED_TOL = 1e-6   # N m
TIGHT = dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, adaptive_rho=1)   # (polishing prints to stdout)


def mpc_settings(design) -> M.MpcSettings:
    """The design file's ``[mpc]`` table over Bryson weights taken from the balance design."""
    table = {"Q": "bryson", "R": "bryson", "bryson_state_max": [float(x) for x in design.state_max],
             "bryson_input_max": [float(x) for x in design.input_max], **design.settings.mpc_table}
    return M.MpcSettings.from_dict(table, design.settings.source)


def mpc_section(ctx):
    d = ctx.design
    settings = mpc_settings(d)
    lin = linearise(ctx.vehicle, None, delay_samples=d.delay_samples, dynamics=ctx.dynamics)
    model = M.DiscreteLinearModel.from_linearisation(lin)
    mpc = M.LinearMpc.for_vehicle(ctx.vehicle, model, settings)
    qp, c = mpc.qp, mpc.qp.constraints
    ith = model.state_index("theta")

    # check 1: unconstrained first move = dlqr on the same (A, B, Q, R)
    tight = M.LinearMpc.for_vehicle(ctx.vehicle, model, M.MpcSettings(**{
        **{f: getattr(settings, f) for f in ("horizon", "Q", "R", "bryson_state_max", "bryson_input_max",
                                             "soft_tilt_deg", "soft_penalty", "wheel_speed_fraction",
                                             "constraint_stride", "formulation", "warm_start", "move_blocks")},
        "osqp": TIGHT, "source": settings.source}))
    K, _, _ = ct.dlqr(model.A, model.B, qp.Q, qp.R)
    x = model.x_eq.copy()
    x[ith] += math.radians(0.5)
    st = tight.step(x)
    u_lqr = model.u_eq - K @ (x - model.x_eq)
    diff = float(np.max(np.abs(st.u - u_lqr)))
    eq_ok = (not st.fallback) and diff <= UNCONSTRAINED_TOL

    # check 2: 1 s closed loop on the linear model from 17°
    x = model.x_eq.copy()
    x[ith] += 0.3
    over = 0.0
    times = []
    mpc.reset()
    for _ in range(int(round(1.0 / model.dt))):
        s = mpc.step(x)
        over = max(over, float(np.max(np.maximum(s.u - c.u_max, c.u_min - s.u))))
        if not s.fallback:
            times.append(s.solve_time)
        x = model.x_eq + model.A @ (x - model.x_eq) + model.B @ (s.u - model.u_eq)
    stats = mpc.stats
    med = float(np.median(times)) if times else math.nan
    loop_ok = over <= 0.0 and abs(x[ith] - model.x_eq[ith]) < 0.3

    n_soft = c.n_soft
    wheel = c.soft_max[1:3].tolist() if n_soft >= 3 else (c.w_max[:2].tolist() if c.n_bound else [])
    out = {"mpc": {
        "horizon": qp.horizon, "horizon_s": qp.horizon * model.dt, "dt": model.dt,
        "formulation": qp.formulation.value, "warm_start": mpc.warm_start.value,
        "constraint_stride": qp.constraint_stride, "constrained_steps": qp.stages.tolist(),
        "move_blocks": list(qp.move_blocks),
        "osqp": mpc.osqp_settings, "accept_inaccurate": mpc.accept_inaccurate,
        "u_max": c.u_max.tolist(), "wheel_speed_bound": wheel, "wheel_speed_soft": n_soft >= 3,
        "soft_tilt_deg": settings.soft_tilt_deg, "soft_penalty": qp.soft_penalty,
        "qp": {"n": qp.n, "m": qp.m, "nnz_P": int(qp.P.nnz), "nnz_A": int(qp.A.nnz)},
        "checks": {
            "unconstrained_equals_lqr": {"passed": bool(eq_ok), "max_abs_diff_Nm": diff, "tolerance_Nm": UNCONSTRAINED_TOL,
                                         "status": st.status.name},
            "closed_loop": {"passed": bool(loop_ok), "steps": stats.steps, "fallbacks": stats.fallbacks,
                            "by_status": stats.by_status, "max_over_limit_Nm": over,
                            "median_solve_s": med if math.isfinite(med) else None, "final_theta_rad": float(x[ith])},
        }}}
    lines = [
        f"MPC (controllers/mpc.py, OSQP): horizon {qp.horizon} steps = {qp.horizon * model.dt * 1e3:.4g} ms, "
        f"{qp.formulation.value} QP ({qp.n} variables, {qp.m} rows), {mpc.warm_start.value} warm start, "
        f"state constraints at steps {', '.join(map(str, qp.stages))}"
        + (f"; c blocked over {', '.join(map(str, qp.move_blocks))} steps" if qp.move_blocks else ""),
        f"  limits: wheel torque {c.u_max[0]:.4g} N m, flywheel torque {c.u_max[2]:.4g} N m (hard); "
        f"wheel speed {wheel[0] if wheel else float('nan'):.4g} rad/s ({'soft' if n_soft >= 3 else 'hard'}); "
        f"tilt {settings.soft_tilt_deg:.4g} deg (soft, penalty {qp.soft_penalty:.3g} per rad^2)",
        "  OSQP: " + ", ".join(f"{k} {v}" for k, v in mpc.osqp_settings.items()),
        f"  unconstrained first move vs dlqr at 0.5 deg: max |du| = {diff:.3g} N m "
        f"({'ok' if eq_ok else 'FAILED'}, tolerance {UNCONSTRAINED_TOL:g} N m)",
        f"  1 s from 17 deg on the linear model: max over limit {max(over, 0.0):.3g} N m, "
        f"fallbacks {stats.fallbacks} of {stats.steps}"
        + (f" ({', '.join(f'{k} {v}' for k, v in stats.by_status.items() if k != 'OSQP_SOLVED')})" if stats.fallbacks else "")
        + f", median OSQP solve {med * 1e6:.3g} us ({'ok' if loop_ok else 'FAILED'})",
    ]
    return out, lines
