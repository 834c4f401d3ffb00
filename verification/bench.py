"""``tiltup bench``: speed measured beside the obvious alternative, in the same run, as ratios.

A *row* is a function ``row(quick: bool)`` returning a :class:`BenchRow` (or a list of them, one
per case, e.g. per batch size).  :data:`ROWS` lists them; adding one is a one-line registration
there, or, for a row that lives in its own module (``verification/bench_rows_<topic>.py``), one
line in :data:`OPTIONAL_ROWS` (skipped, with a note, when that module is absent).  A row function
may also return a plain dict with the keys ``name``, ``ours_median_s``, ``ours_p99_s``,
``baseline_median_s``, ``ratio``, ``goal`` and optionally ``baseline``, ``met``, ``note``
(:func:`row_from_dict`).

Every timing is a set of samples taken after warm-up calls, and is summarised by its median, p99
and interquartile range (:class:`Stats`) in seconds per unit of work (``per``: one trial-step, one
solve, …).  Wall-clock time (``time.perf_counter``) is the headline; the process CPU time of the
same samples is kept beside it (``ours_cpu_median``), because on a shared machine the wall clock
also counts the time the scheduler gave to others.  The ratio is baseline median / ours median
(how many times faster), from the same run.

Registered from other modules: 2 and 6 (closed-loop trial, campaign with 1 and 2 workers,
verification/bench_rows_loop.py), 3 (MPC solve, verification/bench_rows_mpc.py) and 5 (exported C
controller step, verification/bench_rows_c.py).  Rows implemented here:

1. plant throughput: :class:`plants.multibody.Plant` stepping a batch of 1, 100, 1,000 and 10,000
   trials (``Plant.step`` over a 2 ms control period = 4 RK4 substeps of 0.5 ms, the closed loop's
   step, stick/slip update included; per-trial parameters; balancing states near upright, reset
   every 20 ms, wheels rolling) against a per-trial ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-6,
   atol 1e-9) of the same plant (same ``rhs``, one trial, same initial state, command and 20 ms
   simulated); trial-steps/s = trials × RK4 steps of 0.5 ms / time.  Also the hull contact path
   (1,000 trials lying on the floor) without a baseline.
4. estimator step: :func:`controllers.estimators.kf_step` batched over 1,000 trials against
   filterpy's ``KalmanFilter`` ``predict``/``update`` per trial (the same filter: F, Q, H, R from
   the design), per trial-step; and the whole :func:`~controllers.estimators.estimator_step`
   (front end + Kalman filter + wheels + yaw) batched, against the same filterpy loop (which does
   less work, so that ratio is conservative).
"""
from __future__ import annotations

import dataclasses
import datetime
import importlib
import json
import math
import os
import platform
import sys
import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

#: Wall-clock and CPU clocks used for every sample.
WALL = time.perf_counter
CPU = time.process_time


@dataclass(frozen=True)
class Stats:
    """Summary of timing samples, seconds per unit of work."""
    median: float
    p99: float
    q25: float
    q75: float
    n: int            #: number of samples

    @property
    def iqr(self) -> float:
        return self.q75 - self.q25

    @classmethod
    def of(cls, samples) -> "Stats":
        a = np.asarray(samples, dtype=float)
        if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)):
            raise ValueError("Stats.of: need a non-empty 1-d array of finite samples")
        q25, med, q75, p99 = np.percentile(a, [25, 50, 75, 99])
        return cls(median=float(med), p99=float(p99), q25=float(q25), q75=float(q75), n=int(a.size))

    def scaled(self, factor: float) -> "Stats":
        """The same samples divided by ``factor`` units of work each."""
        return Stats(self.median / factor, self.p99 / factor, self.q25 / factor, self.q75 / factor, self.n)


@dataclass(frozen=True)
class BenchRow:
    row: int                         #: number in issue 10's table (1..6; 7 is issue 8's campaign figure)
    name: str                        #: what is timed, with the case (batch size, …)
    per: str                         #: the unit of work of one sample, e.g. "trial-step"
    ours: Stats                      #: seconds per ``per``, wall clock
    baseline: Stats | None = None    #: seconds per ``per``, wall clock
    baseline_name: str = ""
    goal: str = ""
    met: bool | None = None          #: None: no goal for this case
    ours_cpu_median: float | None = None   #: s per ``per``, process CPU time of the same samples
    baseline_cpu_median: float | None = None
    rate_unit: str = ""              #: e.g. "trial-steps/s": then rate = 1 / ours.median is shown
    note: str = ""

    @property
    def ratio(self) -> float | None:
        """Baseline median / ours median: how many times faster ours is."""
        if self.baseline is None or not self.ours.median > 0:
            return None
        return self.baseline.median / self.ours.median

    @property
    def cpu_ratio(self) -> float | None:
        """The same ratio from process CPU time (insensitive to other processes on the machine)."""
        if self.baseline_cpu_median is None or not self.ours_cpu_median:
            return None
        return self.baseline_cpu_median / self.ours_cpu_median

    @property
    def rate(self) -> float | None:
        return 1.0 / self.ours.median if self.rate_unit and self.ours.median > 0 else None

    @property
    def cpu_rate(self) -> float | None:
        if not self.rate_unit or not self.ours_cpu_median:
            return None
        return 1.0 / self.ours_cpu_median

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.update(ratio=self.ratio, cpu_ratio=self.cpu_ratio, rate=self.rate, cpu_rate=self.cpu_rate)
        for key in ("ours", "baseline"):
            if d[key] is not None:
                d[key]["iqr"] = d[key]["q75"] - d[key]["q25"]
        return d


def row_from_dict(row: int, d: dict) -> BenchRow:
    """A row from the plain-dict form (medians and p99 in seconds per call)."""
    med, p99 = float(d["ours_median_s"]), float(d.get("ours_p99_s", d["ours_median_s"]))
    ours = Stats(med, p99, float(d.get("ours_q25_s", math.nan)), float(d.get("ours_q75_s", math.nan)),
                 int(d.get("steps", d.get("n", 0))))
    base = None
    if d.get("baseline_median_s") is not None:
        bm = float(d["baseline_median_s"])
        base = Stats(bm, float(d.get("baseline_p99_s", math.nan)), math.nan, math.nan, int(d.get("steps", 0)))
    return BenchRow(row=row, name=str(d["name"]), per=str(d.get("per", "call")), ours=ours, baseline=base,
                    baseline_name=str(d.get("baseline", "")), goal=str(d.get("goal", "")), met=d.get("met"),
                    note=str(d.get("note", "")))


def sample(fn: Callable[[], object], *, repeats: int, warmup: int = 2,
           reset: Callable[[], object] | None = None, reset_every: int = 0):
    """Call ``fn`` ``warmup`` times, then ``repeats`` times; (wall, cpu) seconds per call (arrays).

    ``reset`` (untimed) runs before the warm-up and then every ``reset_every`` timed calls.
    """
    if reset is not None:
        reset()
    for _ in range(warmup):
        fn()
    wall = np.empty(repeats)
    cpu = np.empty(repeats)
    for i in range(repeats):
        if reset is not None and reset_every and i and i % reset_every == 0:
            reset()
        w0, c0 = WALL(), CPU()
        fn()
        cpu[i] = CPU() - c0
        wall[i] = WALL() - w0
    return wall, cpu


# --- row 1: plant throughput -------------------------------------------------------------------

PLANT_DT = 5.0e-4          #: s, the closed loop's RK4 substep (plants.multibody.PlantSettings)
CONTROL_PERIOD = 2.0e-3    #: s, one Plant.step of the closed loop
PLANT_GOAL = 1.0e6         #: trial-steps/s at 1,000 trials


def _plant_batch(n: int, rng, *, lying: bool = False):
    """A batch of the reference vehicle with per-trial parameters (masses, inertias ±2 %) and states."""
    from plants.multibody import PlantModel, rest_angle, rolling_state
    from plants.generated.dynamics import PARAM_NAMES
    from plants.vehicle import load_vehicle
    v = load_vehicle("reference")
    base = PlantModel.from_vehicle(v, n)
    p = base.p.copy()
    for name in ("m_c", "m_f", "I_cx", "I_cy", "I_cz", "I_fa", "I_ft"):
        p[:, PARAM_NAMES.index(name)] *= 1.0 + 0.02 * rng.standard_normal(n)
    model = dataclasses.replace(base, p=p)
    wf = v.flywheel.nominal_speed
    if lying:
        th = np.full(n, rest_angle(v) + 0.002)                 # on the hull, slightly pressed in
        x0 = np.stack([rolling_state(p[i], theta=th[i], yaw_rate=rng.uniform(3, 5), flywheel_speed=wf)
                       for i in range(n)])
    else:
        x0 = np.stack([rolling_state(p[i], theta=0.03 * rng.standard_normal(), theta_dot=0.1 * rng.standard_normal(),
                                     yaw_rate=rng.uniform(-1, 1), forward_speed=0.1 * rng.standard_normal(),
                                     flywheel_speed=wf * rng.uniform(0.9, 1.1)) for i in range(n)])
    cmd = np.column_stack([rng.uniform(-0.05, 0.05, n), rng.uniform(-0.05, 0.05, n), rng.uniform(-0.01, 0.01, n)])
    return model, x0, cmd


RESET_EVERY = 10           #: samples (20 ms simulated) between resets to the initial states


def _ours_plant(model, x0, cmd, repeats: int):
    """Plant.step samples; (stats s per trial-step, CPU median s per trial-step, trials that slipped)."""
    from plants.multibody import Plant, PlantSettings
    plant = Plant(model, PlantSettings(dt=PLANT_DT))
    slipped = np.zeros(model.n, bool)

    def one():
        _, s = plant.step(cmd, CONTROL_PERIOD)
        slipped[:] |= s
    wall, cpu = sample(one, repeats=repeats, warmup=2, reset=lambda: plant.reset(x0), reset_every=RESET_EVERY)
    work = model.n * round(CONTROL_PERIOD / PLANT_DT)          # trial-steps per sample
    return Stats.of(wall).scaled(work), float(np.median(cpu)) / work, int(slipped.sum())


def _solve_ivp_plant(model, x0, cmd, trials: int, t_end: float):
    """Per-trial solve_ivp of the same rhs over t_end.

    Returns (stats s per trial-step, CPU median s per trial-step, max |Δθ| vs RK4 rad, median rhs calls).
    """
    from scipy.integrate import solve_ivp
    from plants import state as S
    from plants.multibody import Plant, PlantSettings, rhs, subset_model
    wall = np.empty(trials)
    cpu = np.empty(trials)
    nfev = np.empty(trials)
    dth = 0.0
    for i in range(trials):
        m1 = subset_model(model, [i])
        c1 = cmd[i:i + 1]
        stick = np.ones((1, 2), bool)

        def f(_t, x, m1=m1, c1=c1, stick=stick):
            return rhs(x[None], c1, stick, m1)[0][0]
        f(0.0, x0[i])                                          # warm-up
        w0, c0 = WALL(), CPU()
        sol = solve_ivp(f, (0.0, t_end), x0[i], method="RK45", rtol=1e-6, atol=1e-9)
        cpu[i] = CPU() - c0
        wall[i] = WALL() - w0
        nfev[i] = sol.nfev
        plant = Plant(m1, PlantSettings(dt=PLANT_DT))
        plant.reset(x0[i])
        plant.step(c1, t_end)
        dth = max(dth, abs(sol.y[S.THETA, -1] - plant.x[0, S.THETA]))
    steps = t_end / PLANT_DT
    return Stats.of(wall).scaled(steps), float(np.median(cpu)) / steps, dth, float(np.median(nfev))


def plant_throughput(quick: bool) -> list[BenchRow]:
    """Row 1: batched plant (RHS + RK4) vs a per-trial solve_ivp of the same plant."""
    rng = np.random.default_rng(np.random.SeedSequence(2024, spawn_key=(1,)))
    sizes = (1, 100, 1000, 10000)
    repeats = {1: 20, 100: 20, 1000: 20, 10000: 5} if quick else {1: 100, 100: 100, 1000: 100, 10000: 25}
    t_end = RESET_EVERY * CONTROL_PERIOD                       # the simulated window of ours, 20 ms
    m_b, x_b, c_b = _plant_batch(4 if quick else 20, rng)
    base, base_cpu, dth, nfev = _solve_ivp_plant(m_b, x_b, c_b, m_b.n, t_end)
    base_name = (f"scipy solve_ivp RK45 rtol 1e-6 atol 1e-9, one trial at a time, {t_end * 1e3:.0f} ms simulated: "
                 f"{nfev:.0f} rhs calls (RK4: {4 * round(t_end / PLANT_DT)}), |Δθ| vs RK4 ≤ {dth:.1e} rad")
    rows = []
    for n in sizes:
        model, x0, cmd = _plant_batch(n, rng)
        ours, cpu, slipped = _ours_plant(model, x0, cmd, repeats[n])
        goal, met = "", None
        if n == 1000:
            goal = f">= {PLANT_GOAL:.0e} trial-steps/s at 1,000 trials (CPU time)"
            met = bool(1.0 / cpu >= PLANT_GOAL)
        rows.append(BenchRow(row=1, name=f"plant RHS + RK4 (dt 0.5 ms), {n:,} trial{'s' if n > 1 else ''}",
                             per="trial-step", ours=ours, baseline=base, baseline_name=base_name, goal=goal,
                             met=met, ours_cpu_median=cpu, baseline_cpu_median=base_cpu,
                             rate_unit="trial-steps/s",
                             note=f"{slipped} of {n} trials slipped (general path)" if slipped else ""))
    model, x0, cmd = _plant_batch(1000, rng, lying=True)
    ours, cpu, _ = _ours_plant(model, x0, cmd, repeats[1000] // 2)
    rows.append(BenchRow(row=1, name="plant RHS + RK4, 1,000 trials lying on the hull (contact path)",
                         per="trial-step", ours=ours, ours_cpu_median=cpu, rate_unit="trial-steps/s",
                         note="no goal: the stiff hull contact is the slower path"))
    return rows


# --- row 4: estimator step ---------------------------------------------------------------------

def _estimator_inputs(n: int, steps: int, rng):
    """Seeded gyro-y, accelerometer-tilt and IMU samples of a slowly rocking body (SI)."""
    t = np.arange(steps) * 2e-3
    th = 0.05 * np.sin(2 * np.pi * 0.5 * t)[:, None] + 0.01 * rng.standard_normal((1, n))
    thd = 0.05 * 2 * np.pi * 0.5 * np.cos(2 * np.pi * 0.5 * t)[:, None] + np.zeros((1, n))
    gyro_y = thd + 0.01 + 0.003 * rng.standard_normal((steps, n))
    theta_acc = th + 0.01 * rng.standard_normal((steps, n))
    return gyro_y, theta_acc, th, thd


def estimator_step_row(quick: bool) -> list[BenchRow]:
    """Row 4: batched Kalman step and whole estimator step vs filterpy per trial."""
    from controllers import estimators as E
    from plants.sensors import ControlSample
    rng = np.random.default_rng(np.random.SeedSequence(2024, spawn_key=(4,)))
    n = 1000
    steps = 60 if quick else 300
    design = E.design_estimator("reference")
    kd = design.tilt
    gyro_y, theta_acc, th, thd = _estimator_inputs(n, steps, rng)
    ok = np.ones(n, bool)
    r_a = np.full(n, kd.R_accel)
    # Ours: kf_step over the batch, one sample per step.
    state = {"kf": E.kf_initial(n, kd, 0.0), "k": 0}

    def kf_once():
        k = state["k"] % steps
        state["kf"], _ = E.kf_step(state["kf"], gyro_y[k], ok, theta_acc[k], ok, r_a, kd)
        state["k"] += 1
    wall, cpu = sample(kf_once, repeats=steps, warmup=3)
    ours_kf, cpu_kf = Stats.of(wall).scaled(n), float(np.median(cpu)) / n
    # Baseline: filterpy KalmanFilter predict + update per trial (same F, Q, H, R), one trial at a time.
    trials = 5 if quick else 20
    H = np.array([E.H_GYRO, E.H_ACCEL])
    R = np.diag([kd.R_gyro, kd.R_accel])
    bw, bc = [], []
    for i in range(trials):
        f = E.filterpy_filter(kd, [0.0, 0.0, 0.0])
        z = np.column_stack([gyro_y[:, i], theta_acc[:, i]])
        for k in range(3):
            f.predict()
            f.update(z[k], R=R, H=H)
        w0, c0 = WALL(), CPU()
        for k in range(steps):
            f.predict()
            f.update(z[k], R=R, H=H)
        bc.append((CPU() - c0) / steps)
        bw.append((WALL() - w0) / steps)
    base, base_cpu = Stats.of(bw), float(np.median(bc))
    bname = "filterpy KalmanFilter predict() + update() per trial (same F, Q, H, R)"
    rows = [BenchRow(row=4, name=f"Kalman tilt-filter step (kf_step), {n:,} trials batched", per="trial-step",
                     ours=ours_kf, baseline=base, baseline_name=bname, goal=">= 20x per trial-step (CPU time)",
                     met=bool(base_cpu / cpu_kf >= 20), ours_cpu_median=cpu_kf, baseline_cpu_median=base_cpu,
                     rate_unit="trial-steps/s")]
    # The whole estimator step (front end, KF, wheels, yaw) on synthetic IMU samples.
    g = 9.81
    gyro = np.zeros((steps, n, 3))
    gyro[:, :, 1] = gyro_y
    # at rest the accelerometer reads f = (−g sinθ, 0, g cosθ) (controllers/estimators.py), plus noise
    accel = np.stack([-g * np.sin(th), np.zeros_like(th), g * np.cos(th)], axis=2) \
        + 0.05 * rng.standard_normal((steps, n, 3))
    counts = np.zeros((n, 2), np.int64)
    est = {"s": E.estimator_initial(design, n, theta0=0.0), "k": 0}
    no = np.zeros(n, bool)

    def est_once():
        k = est["k"] % steps
        s = ControlSample(gyro[k], accel[k], no, no, counts)
        est["s"], _ = E.estimator_step(est["s"], s, design)
        est["k"] += 1
    wall, cpu = sample(est_once, repeats=steps, warmup=3)
    ours_e = Stats.of(wall).scaled(n)
    rows.append(BenchRow(row=4, name=f"whole estimator step (front end + KF + wheels + yaw), {n:,} trials batched",
                         per="trial-step", ours=ours_e, baseline=base, baseline_name=bname,
                         ours_cpu_median=float(np.median(cpu)) / n, baseline_cpu_median=base_cpu,
                         rate_unit="trial-steps/s",
                         note="informational: the baseline (filterpy KF only) does less work than this step"))
    return rows


# --- registry ----------------------------------------------------------------------------------

#: (issue-10 row number, row function), in display order.  Add a row with one line here.
ROWS: list[tuple[int, Callable]] = [
    (1, plant_throughput),
    (4, estimator_step_row),
]

#: (row number, module, function name): rows that live in their own module; skipped if absent.
OPTIONAL_ROWS: list[tuple[int, str, str]] = [
    (2, "verification.bench_rows_loop", "closed_loop_row"),
    (3, "verification.bench_rows_mpc", "bench_mpc_row"),
    (5, "verification.bench_rows_c", "bench_c_row"),
    (6, "verification.bench_rows_loop", "campaign_row"),
    (7, "verification.bench_rows_loop", "campaign_1000_row"),
]


@dataclass(frozen=True)
class Skipped:
    """A registered row that did not run: its module is absent, or it raised (``failed``)."""
    row: int
    name: str
    reason: str
    failed: bool = False


def registered_rows(rows: Sequence[int] | None = None):
    """[(number, callable or Skipped)] in row order; ``rows`` selects row numbers."""
    out = [(k, fn) for k, fn in ROWS]
    for k, mod, attr in OPTIONAL_ROWS:
        try:
            fn = getattr(importlib.import_module(mod), attr)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
            fn = Skipped(k, f"{mod}.{attr}", "module not present")
        out.append((k, fn))
    out.sort(key=lambda kv: kv[0])
    if rows is not None:
        out = [(k, fn) for k, fn in out if k in set(rows)]
    return out


def run_bench(quick: bool, rows: Sequence[int] | None = None, *, progress=None) -> list:
    """Run the registered rows (all, or the row numbers in ``rows``); a list of BenchRow / Skipped.

    A row that raises is reported as ``Skipped(failed=True)`` with the error, and the others still run.
    """
    results = []
    for k, fn in registered_rows(rows):
        if isinstance(fn, Skipped):
            results.append(fn)
            continue
        name = getattr(fn, "__name__", str(fn))
        if progress is not None:
            progress(f"row {k}: {name} …")
        try:
            out = fn(quick)
        except Exception as exc:      # noqa: BLE001 - a broken row must not hide the others
            results.append(Skipped(k, name, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
                                   failed=True))
            continue
        if isinstance(out, dict):
            out = [row_from_dict(k, out)]
        elif isinstance(out, BenchRow):
            out = [out]
        for r in out:
            results.append(row_from_dict(k, r) if isinstance(r, dict) else r)
    return results


def machine() -> dict:
    """Where and when: date, OS, CPU count (usable), Python and numpy versions."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count()
    return {"date": datetime.datetime.now().isoformat(timespec="seconds"), "platform": platform.platform(),
            "machine": platform.machine(), "processor": platform.processor() or platform.machine(),
            "cpus": usable, "python": sys.version.split()[0], "numpy": np.__version__,
            "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None}


def _fmt_time(s) -> str:
    if s is None or not np.isfinite(s):
        return "-"
    if s >= 1e-3:
        return f"{s * 1e3:.3g} ms"
    if s >= 1e-6:
        return f"{s * 1e6:.3g} us"
    return f"{s * 1e9:.3g} ns"


def format_table(results, info: dict | None = None, quick: bool = False) -> str:
    """Plain-text table: one line per case (times are per unit of work, wall clock)."""
    info = info or machine()
    head = (f"tiltup bench{' --quick' if quick else ''}: {info['date']}, {info['platform']}, {info['cpus']} CPUs, "
            f"Python {info['python']}, numpy {info['numpy']}"
            + (f", load {info['load_average'][0]:.1f}" if info.get("load_average") else ""))
    cols = ("row", "case", "per", "ours median", "p99", "IQR", "rate (wall)", "rate (CPU)", "baseline median",
            "ratio", "ratio (CPU)", "goal", "met")
    lines = []
    for r in results:
        if isinstance(r, Skipped):
            reason = r.reason if len(r.reason) <= 60 else r.reason[:57] + "..."
            lines.append((str(r.row), r.name, "", ("FAILED: " if r.failed else "skipped: ") + reason,
                          "", "", "", "", "", "", "", "", ""))
            continue
        rate = f"{r.rate:.3g} {r.rate_unit}" if r.rate else "-"
        cpu_rate = f"{r.cpu_rate:.3g}" if r.cpu_rate else "-"
        lines.append((str(r.row), r.name, r.per, _fmt_time(r.ours.median), _fmt_time(r.ours.p99),
                      _fmt_time(r.ours.iqr), rate, cpu_rate,
                      _fmt_time(r.baseline.median) if r.baseline else "-",
                      f"{r.ratio:.3g}x" if r.ratio else "-", f"{r.cpu_ratio:.3g}x" if r.cpu_ratio else "-",
                      r.goal or "-",
                      {True: "yes", False: "NO", None: "-"}[r.met]))
    widths = [max(len(c), *(len(l[i]) for l in lines)) if lines else len(c) for i, c in enumerate(cols)]
    fmt = "  ".join(f"{{:{w}}}" for w in widths)
    out = [head, fmt.format(*cols), fmt.format(*("-" * w for w in widths))]
    out += [fmt.format(*l) for l in lines]
    bases = {r.baseline_name for r in results if isinstance(r, BenchRow) and r.baseline_name}
    notes = [r for r in results if isinstance(r, BenchRow) and r.note]
    if bases:
        out.append("baselines: " + "; ".join(sorted(bases)))
    for r in notes:
        out.append(f"note (row {r.row}, {r.name}): {r.note}")
    return "\n".join(out)


def _finite(o):
    """JSON-safe copy: non-finite floats become null (JSON has no NaN)."""
    if isinstance(o, dict):
        return {k: _finite(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite(v) for v in o]
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.bool_):
        return bool(o)
    return o


def to_json(results, info: dict | None = None, quick: bool = False) -> str:
    rows = [r.to_dict() if isinstance(r, BenchRow)
            else {"row": r.row, "name": r.name, "skipped": r.reason, "failed": r.failed} for r in results]
    return json.dumps(_finite({"machine": info or machine(), "quick": quick, "rows": rows}), indent=2,
                      allow_nan=False, default=str)
