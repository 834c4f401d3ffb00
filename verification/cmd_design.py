"""``tiltup design VEHICLE [--design FILE] [--json] [--out DIR]``: the balance design and its checks.

Designs the nominal LQR and the gain schedule (controllers/design.py) and reports, with units:
the open-loop poles at the ordinary balancing point (Ω = 0, nominal ω_f, motors torque-free), the gain
K and the closed-loop poles, the margins at each motor input, the schedule (nodes, and the interpolated
gains on the linearisation at every midpoint), the validity angle of the linear model
(plants.linearise.validity_map) and the saturated hold / catch check on the nonlinear plant.

The report is a list of sections (:data:`SECTIONS`), each ``section(ctx) -> (dict, lines)``: the dict
is merged into the ``--json`` object and the design artefact, the lines are printed.  Later steps add
their own with :func:`register_section` (e.g. the MPC), without touching these.

``--out DIR`` writes ``DIR/design.json`` atomically (temporary file + os.replace): the design artefact
(:meth:`controllers.design.BalanceDesign.to_dict`) plus ``"report"``, the sections' dicts.

Exit codes: 0 the design was made (the checks' verdicts are in the output, ``checks_passed``);
2 bad input (vehicle or design file) or a design that is impossible, with one line naming the cause.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from controllers.design import BalanceDesign, design_balance, hold_check, load_design_settings, validity_check
from controllers.lqr import SIGN_CONVENTION, LqrMethod
from controllers.schedule import midpoint_check
from plants.linearise import BalanceDynamics, balance_dynamics
from plants.vehicle import Vehicle, load_vehicle
from verification.mpc_report import mpc_section

__all__ = ["DesignContext", "Section", "SECTIONS", "register_section", "design_report", "add_parser", "run"]


@dataclass(frozen=True)
class DesignContext:
    """What every report section sees."""
    vehicle: Vehicle
    design: BalanceDesign
    dynamics: BalanceDynamics


class Section(NamedTuple):
    name: str
    build: Callable   #: build(ctx: DesignContext) -> (dict, list[str])


def _pairs(z):
    z = np.asarray(z, dtype=complex)
    return [[float(x.real), float(x.imag)] for x in z]


def _c(z):
    z = complex(z)
    if abs(z.imag) < 1e-9 * max(1.0, abs(z)):
        return f"{z.real:+.4g}"
    return f"{z.real:+.4g}{z.imag:+.4g}j"


def _jnum(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _fmt(x, spec=".4g", none="none"):
    return none if x is None or not math.isfinite(x) else format(x, spec)


# --- sections ------------------------------------------------------------------------------------

def _open_loop(ctx: DesignContext):
    d = ctx.design
    p = np.asarray(d.open_loop_poles)
    p = p[np.argsort(-p.real)]
    unstable = p[p.real > 1e-9]
    out = {"open_loop_poles": _pairs(p), "open_loop_unstable": len(unstable),
           "pitch_pole": _jnum(unstable[0].real) if len(unstable) else None}
    lines = [f"open-loop poles at Omega = 0, w_f = {d.flywheel_speed:.5g} rad/s, motors torque-free (rad/s): "
             + ", ".join(_c(z) for z in p),
             f"  unstable: {len(unstable)}" + (f" (pitch, {unstable[0].real:.4g} rad/s; "
                                               f"time to double {math.log(2) / unstable[0].real:.3g} s)"
                                               if len(unstable) else "")]
    return out, lines


def _lqr(ctx: DesignContext):
    d = ctx.design
    L = d.lqr
    ps = np.asarray(d.closed_loop_poles_s)
    order = np.argsort(-ps.real)
    out = {"method": d.method.value, "dt": d.dt, "delay_samples": d.delay_samples,
           "sign_convention": SIGN_CONVENTION, "K": L.K.tolist(), "K_units": _k_units(d),
           "closed_loop_poles": _pairs(ps[order]), "closed_loop_poles_z": _pairs(np.asarray(L.poles)[order])
           if d.method is LqrMethod.DISCRETE else None,
           "x_eq": d.x_eq.tolist(), "u_eq": d.u_eq.tolist(), "state_max": d.state_max.tolist(),
           "input_max": d.input_max.tolist(), "u_max": d.u_max.tolist()}
    how = (f"dlqr on the ZOH model at T = {d.dt * 1e3:.4g} ms" if d.method is LqrMethod.DISCRETE
           else "lqr on the continuous model")
    lines = [f"LQR ({how}, input delay {d.delay_samples} samples), {SIGN_CONVENTION}",
             "  Bryson state_max: " + ", ".join(f"{n} {x:.4g} {u}" for n, x, u in
                                                 zip(d.state_names, d.state_max, d.state_units)),
             "  Bryson input_max: " + ", ".join(f"{n} {x:.4g} N m" for n, x in zip(d.input_names, d.input_max))]
    w = max(len(n) for n in d.state_names)
    lines.append("  K (N m per state unit):" + " " * 2 + "  ".join(f"{n:>15}" for n in d.input_names))
    for j, (n, u) in enumerate(zip(d.state_names, d.state_units)):
        lines.append(f"    {n:<{w}} [N m/({u})]" .ljust(w + 24) + "  ".join(f"{L.K[i, j]:>+15.5g}" for i in range(L.K.shape[0])))
    lines.append("  closed-loop poles (rad/s): " + ", ".join(_c(z) for z in ps[order]))
    if d.method is LqrMethod.DISCRETE:
        lines.append(f"  spectral radius |z|max = {np.max(np.abs(L.poles)):.6f} (< 1: stable)")
    return out, lines


def _k_units(d):
    return [[f"N m/({u})" for u in d.state_units] for _ in d.input_names]


def _margins(ctx: DesignContext):
    d = ctx.design
    out = {"margins": {m.input: {"gain_margin_lower": _jnum(m.gain_margin_lower),
                                 "gain_margin_upper": _jnum(m.gain_margin_upper),
                                 "gain_margin_lower_db": _jnum(m.gain_margin_lower_db),
                                 "gain_margin_upper_db": _jnum(m.gain_margin_upper_db),
                                 "phase_margin_deg": _jnum(m.phase_margin_deg),
                                 "delay_margin_s": _jnum(m.delay_margin_s),
                                 "delay_margin_samples": _jnum(m.delay_margin_s / d.dt),
                                 "gain_crossover_rad_s": _jnum(m.gain_crossover),
                                 "open_loop_unstable_poles": m.open_loop_unstable_poles}
                       for m in d.margins}}
    lines = ["margins at each motor input (loop broken there, the others closed):"]
    for m in d.margins:
        lo = "none" if m.gain_margin_lower == 0 else f"x{m.gain_margin_lower:.3g} ({m.gain_margin_lower_db:+.1f} dB)"
        hi = "none" if math.isinf(m.gain_margin_upper) else f"x{m.gain_margin_upper:.3g} ({m.gain_margin_upper_db:+.1f} dB)"
        dm = "none" if math.isinf(m.delay_margin_s) else f"{m.delay_margin_s * 1e3:.3g} ms ({m.delay_margin_s / d.dt:.2f} samples)"
        lines.append(f"  {m.input:<16} gain down to {lo}, up to {hi}; phase {_fmt(m.phase_margin_deg, '.3g')} deg "
                     f"at {_fmt(m.gain_crossover, '.4g')} rad/s; delay {dm}")
    return out, lines


def _schedule(ctx: DesignContext):
    d = ctx.design
    sch = d.schedule
    mc = midpoint_check(sch, ctx.vehicle, dynamics=ctx.dynamics)
    unstable = ~mc.stable
    far = ~mc.crossed
    out = {"schedule": {"yaw_rate_nodes": sch.yaw_rate.tolist(), "flywheel_speed_nodes": sch.flywheel_speed.tolist(),
                        "nodes": int(sch.yaw_rate.size * sch.flywheel_speed.size),
                        "node_slowest_growth_rad_s": float(np.max(mc.node_growth)),
                        "midpoints": int(mc.growth.size), "midpoints_stable": int(np.sum(mc.stable)),
                        "midpoints_unstable_in_uncontrollable_cells": int(np.sum(unstable & mc.crossed)),
                        "midpoints_unstable_elsewhere": int(np.sum(mc.unexplained)),
                        "max_growth_rad_s": _jnum(np.max(mc.growth)) if mc.growth.size else None,
                        "max_growth_elsewhere_rad_s": _jnum(np.max(mc.growth[far])) if np.any(far) else None,
                        "uncontrollable_cells_points": int(np.sum(mc.crossed))}}
    s = out["schedule"]
    lines = [f"gain schedule: {sch.yaw_rate.size} yaw-rate nodes [{sch.yaw_rate[0]:.3g}, {sch.yaw_rate[-1]:.3g}] rad/s x "
             f"{sch.flywheel_speed.size} flywheel-speed nodes [{sch.flywheel_speed[0]:.4g}, {sch.flywheel_speed[-1]:.4g}] rad/s "
             f"(bilinear, clamped); slowest node mode {s['node_slowest_growth_rad_s']:.3g} rad/s",
             f"  interpolated gains on the linearisation at {s['midpoints']} midpoints: {s['midpoints_stable']} stable"
             + (f", slowest {s['max_growth_elsewhere_rad_s']:.3g} rad/s away from the uncontrollable-base curve"
                if s["max_growth_elsewhere_rad_s"] is not None else "")]
    if s["uncontrollable_cells_points"]:
        lines.append(f"  {s['uncontrollable_cells_points']} midpoints lie in cells crossed by the curve where the base speed "
                     f"is uncontrollable (no linear gain stabilises s, v there); {s['midpoints_unstable_in_uncontrollable_cells']} "
                     f"of them unstable, growth <= {_fmt(s['max_growth_rad_s'], '.3g')} rad/s (base drift only)")
    if s["midpoints_unstable_elsewhere"]:
        lines.append(f"  WARNING: {s['midpoints_unstable_elsewhere']} unstable midpoints away from that curve: refine the grid")
    return out, lines


def _validity(ctx: DesignContext):
    vm = validity_check(ctx.vehicle, ctx.design, dynamics=ctx.dynamics)
    idx = {float(a): i for i, a in enumerate(vm.angles_deg)}
    at = {f"{a:g}": _jnum(vm.pitch_error[idx[a]]) for a in (5.0, 10.0, 20.0, 30.0) if a in idx}
    out = {"validity_angle_deg": vm.validity_angle_deg,
           "validity": {"tolerance": vm.tolerance, "horizon_s": vm.horizon, "angles_deg": vm.angles_deg.tolist(),
                        "pitch_error": [_jnum(e) for e in vm.pitch_error], "pitch_error_at_deg": at}}
    lines = [f"validity of the linear model (same sampled LQR on linear and nonlinear plant, {vm.horizon:.3g} s, no limits): "
             f"max|theta_nl - theta_lin|/theta0 <= {vm.tolerance:g} up to {vm.validity_angle_deg:g} deg",
             "  error at " + ", ".join(f"{k} deg: {_fmt(e, '.3g')}" for k, e in at.items())]
    return out, lines


def _hold(ctx: DesignContext):
    hc = hold_check(ctx.vehicle, ctx.design)
    cases = [{"theta0_deg": c.theta0_deg, "theta_dot0": c.theta_dot0, "yaw_rate0": c.yaw_rate0, "held": c.held,
              "max_theta_deg": _jnum(c.max_theta_deg), "settle_theta_deg": _jnum(c.settle_theta_deg),
              "final_yaw_rate": _jnum(c.final_yaw_rate), "final_distance_m": _jnum(c.final_distance),
              "peak_wheel_torque": c.peak_wheel_torque, "saturated_fraction": c.saturated_fraction,
              "slipped": c.slipped} for c in hc.cases]
    nominal = [c for c in hc.cases if c.yaw_rate0 == 0]
    catch = [c for c in hc.cases if c.yaw_rate0 != 0]
    out = {"hold": {"duration_s": hc.duration, "brake_rate": hc.brake_rate, "settle_deg": hc.settle_deg,
                    "plant_dt": hc.plant_dt, "nominal_held": all(c.held for c in nominal),
                    "catch_held": all(c.held for c in catch), "slipped": sum(c.slipped for c in hc.cases),
                    "cases": cases}}
    lines = [f"saturated hold on the nonlinear plant (contact, torque limits {ctx.design.u_max[0]:.3g} N m per wheel), "
             f"{hc.duration:.3g} s; yaw braked at {hc.brake_rate:.3g} rad/s^2 with scheduled gains; held = |theta| <= "
             f"{hc.settle_deg:g} deg over the last 0.5 s, never past 45 deg:"]
    for c in hc.cases:
        lines.append(f"  theta0 {c.theta0_deg:+5.1f} deg, theta_dot0 {c.theta_dot0:+5.2f} rad/s, Omega0 {c.yaw_rate0:+5.2f} rad/s: "
                     f"{'held' if c.held else 'NOT held'} (max |theta| {_fmt(c.max_theta_deg, '.3g')} deg, last 0.5 s "
                     f"{_fmt(c.settle_theta_deg, '.2g')} deg, peak wheel torque {c.peak_wheel_torque:.3g} N m, "
                     f"saturated {100 * c.saturated_fraction:.1f} % of steps{', a wheel slipped' if c.slipped else ''})")
    if out["hold"]["slipped"]:
        lines.append(f"  {out['hold']['slipped']} of {len(hc.cases)} starts slipped a wheel on the way (friction "
                     f"{ctx.vehicle.ground.friction:g})")
    return out, lines


#: The report, in order.  Append with :func:`register_section`.
SECTIONS: list[Section] = [Section("open_loop", _open_loop), Section("lqr", _lqr), Section("margins", _margins),
                           Section("schedule", _schedule), Section("validity", _validity), Section("hold", _hold),
                           Section("mpc", mpc_section)]


def register_section(name: str, build: Callable, *, after: str | None = None) -> None:
    """Add a report section ``build(ctx) -> (dict, lines)`` (replacing one of the same name), at the end or
    after the section ``after``."""
    for i, s in enumerate(SECTIONS):
        if s.name == name:
            del SECTIONS[i]
            break
    sec = Section(name, build)
    if after is None:
        SECTIONS.append(sec)
        return
    for i, s in enumerate(SECTIONS):
        if s.name == after:
            SECTIONS.insert(i + 1, sec)
            return
    raise KeyError(f"no report section {after!r}")


def design_report(ctx: DesignContext, sections=None) -> tuple[dict, list[str]]:
    """Run the sections; returns the merged dict (with ``checks_passed``) and the text lines."""
    d = ctx.design
    data = {"vehicle": d.vehicle, "inputs_hash": d.inputs_hash, "state_names": list(d.state_names),
            "state_units": list(d.state_units), "input_names": list(d.input_names), "input_units": list(d.input_units)}
    lines = [f"balance design: {d.vehicle} (control period {d.dt * 1e3:.4g} ms; inputs {d.inputs_hash[:12]})"]
    for sec in (SECTIONS if sections is None else sections):
        out, text = sec.build(ctx)
        data.update(out)
        lines.append("")
        lines.extend(text)
    checks = []
    if "hold" in data:
        checks += [data["hold"]["nominal_held"], data["hold"]["catch_held"]]
    if "schedule" in data:
        checks.append(data["schedule"]["midpoints_unstable_elsewhere"] == 0)
    if "mpc" in data:
        checks += [c["passed"] for c in data["mpc"]["checks"].values()]
    data["checks_passed"] = bool(all(checks))
    lines += ["", f"checks: {'all passed' if data['checks_passed'] else 'SOME FAILED (see above)'}"]
    return data, lines


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".design-", suffix=".json.tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def add_parser(sub):
    p = sub.add_parser("design", help="balance LQR, margins, gain schedule, validity angle and hold check")
    p.add_argument("vehicle", help="preset name (reference, paper-prototype) or path to a vehicle TOML")
    p.add_argument("--design", metavar="FILE", help="design TOML (weights, schedule grid, checks); default: Bryson's "
                   "rule on the vehicle's limits")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--out", metavar="DIR", help="write DIR/design.json (the design artefact) atomically")
    p.set_defaults(func=run)


def run(args) -> int:
    v = load_vehicle(args.vehicle)
    settings = load_design_settings(args.design)
    dyn = balance_dynamics(v)
    design = design_balance(v, settings, dynamics=dyn)
    data, lines = design_report(DesignContext(v, design, dyn))
    if args.out:
        art = design.to_dict()
        art["report"] = data
        _write_atomic(Path(args.out) / "design.json", json.dumps(art, allow_nan=False))
    if args.json:
        print(json.dumps(data, indent=2, allow_nan=False))
    else:
        print("\n".join(lines))
        if args.out:
            print(f"\nwrote {Path(args.out) / 'design.json'}")
    return 0
