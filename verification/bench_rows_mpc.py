"""MPC timing: the balance MPC (controllers/mpc.py) beside a plain sparse OSQP MPC, and its C export.

Used by ``benchmarks/bench_mpc.py`` (the full table) and by ``tiltup bench`` (:func:`bench_mpc_row`).

The problem: the reference vehicle linearised at the ordinary balancing point (plants/linearise.py),
500 Hz ZOH, horizon N = 30, the vehicle's torque limits, wheel speeds within 95 % of the motor
limit (hard), tilt within ±10° (soft), Bryson weights.

The states: a closed-loop run of the condensed MPC (the sequence of the earlier measurements) on
the linear model from a 17° tilt with seeded random
pushes on θ̇ and v every 0.5 s (numpy Generator, seed 1), so the constraints become active and
inactive again.  Every controller is then timed over the same state sequence, each with its own
warm start carried from step to step as it would be in the loop:

* ours: ``LinearMpc.step`` (vector update, OSQP update + solve through osqp's Python API, status
  check, warm start), each formulation with its default settings; "ours" in the ratio is the
  default formulation (pre-stabilised);
* baseline: the textbook sparse MPC (OSQP's documentation example: z = [x_0..x_N, u_0..u_{N−1}, ε],
  x_0 fixed by equality rows, OSQP's default settings), set up once, then ``update(l=, u=)`` and
  ``solve()`` per step, through the same Python API;
* the OSQP-generated C code (controllers/mpc_codegen.py) in a compiled C loop timing each
  ``step`` (parameter update + solve) with ``clock_gettime(CLOCK_MONOTONIC)``.

Wall-clock times are ``time.perf_counter_ns`` around each call (C: ``CLOCK_MONOTONIC``); OSQP's own
``info.run_time`` (update + solve inside C) is reported beside them.  The machine is shared by
several agents, so the wall-clock p99 and max include the scheduler's preemptions; the thread's CPU
time (``time.thread_time_ns``, C: ``CLOCK_THREAD_CPUTIME_ID``) is reported too, which leaves them out.
"""
from __future__ import annotations

import math
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import osqp
import scipy.sparse as sp

from controllers import mpc as M

VEHICLE = "reference"
HORIZON = 30
#: Bryson's rule: acceptable |deviation| of [s, θ, v, θ̇, Ω, ω_f] (m, rad, m/s, rad/s, rad/s, rad/s).
BRYSON_STATE_MAX = (1.0, 0.1, 0.5, 1.0, 1.0, 100.0)
GOAL_MEDIAN_S = 50e-6
GOAL_P99_S = 200e-6
GOAL_C_S = 20e-6
GOAL_RATIO = 7.0          #: textbook median / ours median, same run (issue 10, row 3)
#: The C compile flag of the timed OSQP-generated code: the export's default (controllers/mpc_codegen.py)
C_OPT = None


def balance_model(vehicle=VEHICLE, yaw_rate: float = 0.0):
    from plants.linearise import linearise, operating_point
    op = operating_point(vehicle, yaw_rate) if yaw_rate else None
    return M.DiscreteLinearModel.from_linearisation(linearise(vehicle, op, delay_samples=0))


def balance_mpc(model, formulation=None, *, vehicle=VEHICLE, horizon=HORIZON, constraint_stride=None,
                **osqp_settings):
    """The MPC with the design-file defaults (``formulation`` None: MpcSettings' default, the one
    timed as "ours" in ``tiltup bench``), optionally another formulation or OSQP settings."""
    kw = {} if formulation is None else {"formulation": formulation}
    s = M.MpcSettings(horizon=horizon, bryson_state_max=BRYSON_STATE_MAX, osqp=osqp_settings,
                      **({} if constraint_stride is None else {"constraint_stride": constraint_stride}), **kw)
    return M.LinearMpc.for_vehicle(vehicle, model, s)


def benchmark_states(model, steps: int) -> np.ndarray:
    """The timed state sequence: the closed loop of the condensed MPC (the same sequence as the
    measurements before the pre-stabilised formulation, so the figures stay comparable)."""
    return closed_loop_states(balance_mpc(model, M.Formulation.CONDENSED), steps)


class TextbookMpc:
    """The OSQP documentation's sparse MPC of the same problem, OSQP's default settings.

    Same cost, dynamics and limits as ours; the textbook way: every predicted state x_0..x_N and
    input stacked, the soft bounds (tilt, and the wheel speeds when soft) with a slack per row and
    step, s_lo − ε ≤ C_s x ≤ s_hi + ε, ε ≥ 0, penalised ρ w ε², at every step 1..N.
    """

    def __init__(self, qp: M.MpcQp):
        m, c, N = qp.model, qp.constraints, qp.horizon
        nx, nu, ns, nb = m.nx, m.nu, c.n_soft, c.n_bound
        self.nx, self.nu, self.x_eq, self.u_eq = nx, nu, m.x_eq, m.u_eq
        w = np.ones(0) if ns == 0 else c.soft_weight
        P = sp.block_diag([sp.kron(sp.eye(N), qp.Q), qp.P_terminal, sp.kron(sp.eye(N), qp.R),
                           qp.soft_penalty * sp.diags(np.tile(w, N))], format="csc")
        nX, nU, nE = (N + 1) * nx, N * nu, N * ns
        # −x_0 = −x̃_0;  A x_k + B u_k − x_{k+1} = 0
        Ax = sp.kron(sp.eye(N + 1), -sp.eye(nx)) + sp.kron(sp.eye(N + 1, k=-1), m.A)
        Bu = sp.kron(sp.vstack([sp.csc_matrix((1, N)), sp.eye(N)]), m.B)
        blocks = [sp.hstack([Ax, Bu, sp.csc_matrix((nX, nE))]),
                  sp.hstack([sp.csc_matrix((nU, nX)), sp.eye(nU), sp.csc_matrix((nU, nE))])]
        lo = [np.zeros(nX), np.tile(c.u_min - m.u_eq, N)]
        hi = [np.zeros(nX), np.tile(c.u_max - m.u_eq, N)]
        sel = sp.hstack([sp.csc_matrix((N, 1)), sp.eye(N)])          # x_1..x_N
        if nb:
            blocks.append(sp.hstack([sp.kron(sel, c.C_bound), sp.csc_matrix((N * nb, nU + nE))]))
            lo.append(np.tile(c.w_min - c.C_bound @ m.x_eq, N))
            hi.append(np.tile(c.w_max - c.C_bound @ m.x_eq, N))
        if ns:
            Cs = sp.kron(sel, c.C_soft)
            E = sp.eye(nE)
            inf = np.full(nE, np.inf)
            blocks += [sp.hstack([Cs, sp.csc_matrix((nE, nU)), E]), sp.hstack([Cs, sp.csc_matrix((nE, nU)), -E]),
                       sp.hstack([sp.csc_matrix((nE, nX + nU)), E])]
            lo += [np.tile(c.soft_min - c.C_soft @ m.x_eq, N), -inf, np.zeros(nE)]
            hi += [inf, np.tile(c.soft_max - c.C_soft @ m.x_eq, N), inf]
        A = sp.vstack(blocks, format="csc")
        self.l = np.concatenate(lo)
        self.u = np.concatenate(hi)
        self.u0_index = nX
        self.solver = osqp.OSQP()
        self.solver.setup(P, np.zeros(P.shape[0]), A, self.l, self.u, verbose=False)
        self.n, self.m = P.shape[0], A.shape[0]

    def step(self, x):
        dx = x - self.x_eq
        self.l[:self.nx] = -dx
        self.u[:self.nx] = -dx
        self.solver.update(l=self.l, u=self.u)
        res = self.solver.solve(raise_error=False)
        return self.u_eq + res.x[self.u0_index:self.u0_index + self.nu], res


def closed_loop_states(mpc: M.LinearMpc, steps: int, *, seed: int = 1, theta0: float = 0.3,
                       push_every: int = 250) -> np.ndarray:
    """States (steps, nx) of the MPC closed loop on its linear model, from a tilt, with pushes."""
    rng = np.random.default_rng(seed)
    m = mpc.model
    ith, ithd, iv = m.state_index("theta"), m.state_index("theta_dot"), m.state_index("v")
    X = np.empty((steps, m.nx))
    x = m.x_eq.copy()
    x[ith] = theta0
    mpc.reset()
    for k in range(steps):
        if k and k % push_every == 0:
            x[ithd] += rng.normal(0.0, 1.0)    # rad/s
            x[iv] += rng.normal(0.0, 0.3)      # m/s
        X[k] = x
        st = mpc.step(x)
        x = m.x_eq + m.A @ (x - m.x_eq) + m.B @ (st.u - m.u_eq)
    return X


def stats(seconds) -> dict:
    a = np.asarray(seconds, float)
    return {"median_s": float(np.median(a)), "p99_s": float(np.percentile(a, 99)), "max_s": float(a.max()),
            "n": int(a.size)}


def time_ours(mpc: M.LinearMpc, X) -> dict:
    mpc.reset()
    t = np.empty(len(X))
    cpu = np.empty(len(X))
    run = np.empty(len(X))
    it = np.empty(len(X), int)
    for k, x in enumerate(X):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        st = mpc.step(x)
        t[k] = (time.perf_counter_ns() - t0) * 1e-9
        cpu[k] = (time.thread_time_ns() - c0) * 1e-9
        run[k] = st.solve_time
        it[k] = st.iterations
    s = mpc.stats
    return {"wall": stats(t), "cpu": stats(cpu), "osqp_run_time": stats(run), "iterations_median": float(np.median(it)),
            "iterations_p99": float(np.percentile(it, 99)), "iterations_max": int(it.max()),
            "fallbacks": s.fallbacks, "by_status": s.by_status, "n": mpc.qp.n, "m": mpc.qp.m,
            "nnz_P": int(mpc.qp.P.nnz), "nnz_A": int(mpc.qp.A.nnz), "settings": mpc.osqp_settings}


def time_textbook(base: TextbookMpc, X) -> dict:
    t = np.empty(len(X))
    run = np.empty(len(X))
    it = np.empty(len(X), int)
    cpu = np.empty(len(X))
    status = {}
    for k, x in enumerate(X):
        c0 = time.thread_time_ns()
        t0 = time.perf_counter_ns()
        _, res = base.step(x)
        t[k] = (time.perf_counter_ns() - t0) * 1e-9
        cpu[k] = (time.thread_time_ns() - c0) * 1e-9
        run[k] = res.info.run_time
        it[k] = res.info.iter
        name = osqp.SolverStatus(res.info.status_val).name
        status[name] = status.get(name, 0) + 1
    return {"wall": stats(t), "cpu": stats(cpu), "osqp_run_time": stats(run), "iterations_median": float(np.median(it)),
            "iterations_p99": float(np.percentile(it, 99)), "iterations_max": int(it.max()), "by_status": status,
            "n": base.n, "m": base.m}


_DRIVER = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "{prefix}mpc.h"
static long long now_ns(clockid_t c) {{
    struct timespec t;
    clock_gettime(c, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec;
}}
int main(int argc, char **argv) {{
    FILE *f, *g;
    int n, k, i;
    static {prefix}state s;
    {prefix}info info;
    double xd[{P}NX];
    OSQPFloat x[{P}NX], u[{P}NU];
    if (argc != 4) return 2;
    f = fopen(argv[1], "rb");
    g = fopen(argv[2], "w");
    n = atoi(argv[3]);
    if (!f || !g) return 3;
    {prefix}init(&s);
    for (k = 0; k < n; ++k) {{
        long long t0, t1, c0, c1;
        if (fread(xd, sizeof(double), {P}NX, f) != {P}NX) return 4;
        for (i = 0; i < {P}NX; ++i) x[i] = (OSQPFloat)xd[i];
        c0 = now_ns(CLOCK_THREAD_CPUTIME_ID);
        t0 = now_ns(CLOCK_MONOTONIC);
        {prefix}step(&s, x, u, &info);
        t1 = now_ns(CLOCK_MONOTONIC);
        c1 = now_ns(CLOCK_THREAD_CPUTIME_ID);
        fprintf(g, "%lld %d %d %ld %lld\n", t1 - t0, info.status, info.fallback, info.iterations, c1 - c0);
    }}
    fclose(f);
    fclose(g);
    return 0;
}}
"""


def time_c(mpc: M.LinearMpc, X, *, precision: str = "double", opt: str | None = None) -> dict:
    """Export the MPC to C, build a timing driver (ours: -Wall -Wextra -Werror), run it over X
    (``opt`` None: the export's default flag)."""
    from controllers import mpc_codegen as CG
    opt = CG.DEFAULT_OPT if opt is None else opt
    with tempfile.TemporaryDirectory(prefix="tiltup_bench_mpc_") as tmp:
        tmp = Path(tmp)
        prefix = "tiltup_mpc_"
        exp = CG.export_mpc_c(mpc, tmp / "mpc", precision=precision, prefix=prefix)
        drv = tmp / "driver.c"
        drv.write_text(_DRIVER.format(prefix=prefix, P=prefix.upper()))
        exe = CG.build_executable(exp, [drv], tmp / "driver", opt=opt)
        xs = tmp / "x.bin"
        np.ascontiguousarray(X, dtype=np.float64).tofile(xs)
        out = tmp / "out.txt"
        subprocess.run([str(exe), str(xs), str(out), str(len(X))], check=True)
        rows = np.loadtxt(out, ndmin=2)
    return {"wall": stats(rows[:, 0] * 1e-9), "cpu": stats(rows[:, 4] * 1e-9), "fallbacks": int(rows[:, 2].sum()),
            "iterations_median": float(np.median(rows[:, 3])), "iterations_max": int(rows[:, 3].max()),
            "precision": precision, "opt": opt}


def time_set_operating_point(mpc: M.LinearMpc, yaw_rates=(1.0, 2.0, 3.0, 4.0)) -> dict:
    """Wall time of ``set_operating_point`` (new DARE, QP matrices, OSQP ``update(Px=, Ax=)``),
    against building a new LinearMpc at the same point; linearisation excluded from both."""
    models = [balance_model(yaw_rate=w) for w in yaw_rates]
    t_upd, t_new = [], []
    for m in models:
        t0 = time.perf_counter_ns()
        mpc.set_operating_point(m)
        t_upd.append((time.perf_counter_ns() - t0) * 1e-9)
        t0 = time.perf_counter_ns()
        balance_mpc(m, mpc.qp.formulation)
        t_new.append((time.perf_counter_ns() - t0) * 1e-9)
    return {"update": stats(t_upd), "rebuild": stats(t_new), "yaw_rates": list(yaw_rates)}


def run_benchmark(quick: bool = False, *, with_c: bool = True) -> dict:
    """Every timing above as a dict (seconds)."""
    steps = 1000 if quick else 5000
    model = balance_model()
    X = benchmark_states(model, steps)
    out = {"vehicle": VEHICLE, "horizon": HORIZON, "rate_hz": 1.0 / model.dt, "steps": steps,
           "cores": os.cpu_count(), "osqp_version": osqp.__version__,
           "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
           "date": time.strftime("%Y-%m-%d")}
    ours = {f.value: time_ours(balance_mpc(model, f), X) for f in M.Formulation}
    out["ours"] = ours
    out["textbook_sparse"] = time_textbook(TextbookMpc(balance_mpc(model, M.Formulation.SPARSE).qp), X)
    # "ours" for the ratio is the default formulation (what LinearMpc.for_vehicle builds), not the
    # fastest of this run
    best = M.MpcSettings(bryson_state_max=BRYSON_STATE_MAX).formulation.value
    out["best"] = best
    out["ratio_median"] = out["textbook_sparse"]["wall"]["median_s"] / ours[best]["wall"]["median_s"]
    out["ratio_p99"] = out["textbook_sparse"]["wall"]["p99_s"] / ours[best]["wall"]["p99_s"]
    out["ratio_cpu_p99"] = out["textbook_sparse"]["cpu"]["p99_s"] / ours[best]["cpu"]["p99_s"]
    out["set_operating_point"] = time_set_operating_point(balance_mpc(model, M.Formulation(best)))
    if with_c:
        from controllers.mpc_codegen import CodegenError
        cases = (("c", None, "double", "-O3"), ("c_O2", None, "double", "-O2"), ("c_float", None, "float", "-O3"),
                 ("c_condensed", M.Formulation.CONDENSED, "double", "-O3"))
        for key, form, prec, opt in cases:
            try:
                out[key] = time_c(balance_mpc(model, form), X, precision=prec, opt=opt)
                out[key]["formulation"] = (form or M.Formulation(best)).value
            except (OSError, subprocess.CalledProcessError, CodegenError) as exc:   # no compiler: say so
                out[key] = {"error": str(exc).splitlines()[0]}
    return out


def bench_mpc_row(quick: bool) -> list[dict]:
    """``tiltup bench`` row 3: our MPC solve (default settings, Python API) against the textbook
    sparse OSQP MPC over the same closed-loop states; and the OSQP-generated C solve (timed in C)."""
    steps = 500 if quick else 3000
    model = balance_model()
    X = benchmark_states(model, steps)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    mpc = balance_mpc(model)
    ours = time_ours(mpc, X)
    base = time_textbook(TextbookMpc(balance_mpc(model, M.Formulation.SPARSE).qp), X)
    w, b = ours["wall"], base["wall"]
    form = f"{mpc.qp.formulation.value}, {mpc.qp.n} x {mpc.qp.m}"
    rows = [{"name": f"MPC solve (N = {HORIZON}, {1.0 / model.dt:.0f} Hz, {form}, Python API)", "per": "solve",
             "ours_median_s": w["median_s"], "ours_p99_s": w["p99_s"],
             "baseline_median_s": b["median_s"], "baseline_p99_s": b["p99_s"],
             "ratio": b["median_s"] / w["median_s"],
             "goal": (f">= {GOAL_RATIO:.0f}x, median <= {GOAL_MEDIAN_S * 1e6:.0f} us, "
                      f"p99 <= {GOAL_P99_S * 1e6:.0f} us"),
             "met": bool(w["median_s"] <= GOAL_MEDIAN_S and w["p99_s"] <= GOAL_P99_S
                         and b["median_s"] / w["median_s"] >= GOAL_RATIO),
             "baseline": "textbook sparse OSQP MPC, OSQP default settings, same Python API",
             "note": (f"iterations median {ours['iterations_median']:.0f}, p99 {ours['iterations_p99']:.0f}; "
                      f"fallbacks {ours['fallbacks']} of {steps}; CPU median {ours['cpu']['median_s'] * 1e6:.1f} us, "
                      f"p99 {ours['cpu']['p99_s'] * 1e6:.0f} us; baseline CPU p99 {base['cpu']['p99_s'] * 1e6:.0f} us; "
                      f"load {load:.1f}"),
             "fallbacks": ours["fallbacks"], "steps": steps}]
    from controllers.mpc_codegen import CodegenError
    try:
        c = time_c(mpc, X, opt=C_OPT)
    except (OSError, subprocess.CalledProcessError, CodegenError) as exc:    # no compiler: say so
        rows.append({"name": "MPC solve, OSQP-generated C", "per": "solve", "ours_median_s": math.nan,
                     "goal": f"<= {GOAL_C_S * 1e6:.0f} us", "met": None, "note": f"not built: {str(exc).splitlines()[0]}"})
        return rows
    cw = c["wall"]
    rows.append({"name": f"MPC solve, OSQP-generated C (double, {c['opt']}, timed in C)", "per": "solve",
                 "ours_median_s": cw["median_s"], "ours_p99_s": cw["p99_s"],
                 "baseline_median_s": w["median_s"], "baseline_p99_s": w["p99_s"],
                 "ratio": w["median_s"] / cw["median_s"], "goal": f"<= {GOAL_C_S * 1e6:.0f} us",
                 "met": bool(cw["median_s"] <= GOAL_C_S), "baseline": "the same MPC through OSQP's Python API",
                 "note": (f"{form}; fallbacks {c['fallbacks']} of {steps}; CPU median {c['cpu']['median_s'] * 1e6:.1f} us, "
                          f"p99 {c['cpu']['p99_s'] * 1e6:.0f} us"),
                 "steps": steps})
    return rows
