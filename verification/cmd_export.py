"""``tiltup export DESIGN_OR_VEHICLE [--format json|c] [--precision float|double] --out DIR``.

Exports the controller that verification runs (verification/system.py: estimator, supervisor,
tilt-up law, scheduled LQR, handover set) to firmware (controllers/export.py):

* ``--format json`` (default): ``DIR/tiltup_controller.json``, every number with its unit;
* ``--format c``: ``DIR/tiltup_params.h`` (the same numbers as ``#define``/``static const``,
  float or double by ``--precision``) with the portable C99 step ``tiltup_controller.c/.h``.

DESIGN_OR_VEHICLE is a design artefact written by ``tiltup design --out`` (a ``.json`` file; its
vehicle is the preset it names, or ``--vehicle FILE``, and must match the artefact's inputs hash) or
a vehicle (preset name or TOML file), for which the default design is made.  Every file is written
atomically; a malformed design file is one line on stderr and exit code 2.
"""
from __future__ import annotations

import json
from pathlib import Path


from controllers.estimators import TiltFilter, design_estimator
from controllers.export import (JSON_NAME, PRECISIONS, c_files, export_controller, json_text, write_files)
from controllers.supervisor import HandoverRule, SupervisorSettings
from plants.checks import InputError
from plants.vehicle import PRESETS, load_vehicle


def add_parser(sub):
    p = sub.add_parser("export", help="export the verified controller to firmware: JSON, C header, C99 step")
    p.add_argument("design", metavar="DESIGN_OR_VEHICLE",
                   help="design artefact (design.json from tiltup design --out) or a vehicle (preset or TOML)")
    p.add_argument("--format", choices=("json", "c"), default="json", help="json (default) or c")
    p.add_argument("--precision", choices=PRECISIONS, default="double", help="C real type (default double)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory")
    p.add_argument("--vehicle", metavar="VEHICLE", help="the vehicle of a design artefact (default: the preset it names)")
    p.add_argument("--tilt-filter", choices=[t.value for t in TiltFilter], default=TiltFilter.KALMAN.value,
                   help="estimator tilt filter (default kalman, as verified)")
    p.add_argument("--handover-rule", choices=[r.value for r in HandoverRule], default=HandoverRule.LYAPUNOV.value,
                   help="supervisor handover guard (default lyapunov)")
    p.set_defaults(func=run)


def _is_design_file(spec: str) -> bool:
    path = Path(spec)
    return spec not in PRESETS and path.suffix.lower() == ".json"


def design_from_file(path, vehicle=None):
    """ControllerDesign from a ``tiltup design --out`` artefact (its vehicle must match its inputs hash)."""
    from controllers.design import BalanceDesign, inputs_hash

    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: no such design file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object (a design artefact), got {type(data).__name__}")
    try:
        balance = BalanceDesign.from_dict(data)
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    if vehicle is None and balance.vehicle not in PRESETS:
        raise InputError(f"{path}: vehicle = {balance.vehicle!r} is not a preset: pass --vehicle FILE")
    v = load_vehicle(vehicle if vehicle is not None else balance.vehicle)
    if inputs_hash(v, balance.settings) != balance.inputs_hash:
        raise InputError(f"{path}: inputs_hash = {balance.inputs_hash[:16]}…: the design was not made for vehicle "
                         f"{v.name!r} ({v.source}) with its settings")
    from .system import controller_design_from_balance
    return controller_design_from_balance(v, balance)


def run(args) -> int:
    from .system import controller_design
    if _is_design_file(args.design):
        design = design_from_file(args.design, args.vehicle)
    else:
        if args.vehicle is not None:
            raise InputError("--vehicle: only with a design artefact (DESIGN_OR_VEHICLE is already a vehicle)")
        design = controller_design(args.design)
    est = design_estimator(design.vehicle, tilt=TiltFilter(args.tilt_filter))
    sup = SupervisorSettings(handover_rule=HandoverRule(args.handover_rule))
    art = export_controller(design, est, sup)
    files = {JSON_NAME: json_text(art)} if args.format == "json" else c_files(art, args.precision)
    written = write_files(args.out, files)
    p = art["parameters"]
    sch, hs = p["schedule"], p["handover"]
    na, nb = sch["yaw_rate"]["shape"][0], sch["flywheel_speed"]["shape"][0]
    rows = [
        ("vehicle", art["vehicle"], ""),
        ("format", f"{art['format']} v{art['format_version']}" + (f", C {args.precision}" if args.format == "c" else ""), ""),
        ("inputs hash", art["inputs_hash"], ""),
        ("control period", f"{p['control']['dt']['value']:.6g}", "s"),
        ("estimator", art["conventions"]["estimator_name"], ""),
        ("gain schedule", f"{na} x {nb} nodes, yaw rate [{sch['yaw_rate']['value'][0]:.4g}, "
                          f"{sch['yaw_rate']['value'][-1]:.4g}] rad/s, flywheel [{sch['flywheel_speed']['value'][0]:.6g}, "
                          f"{sch['flywheel_speed']['value'][-1]:.6g}]", "rad/s"),
        ("handover set", f"{hs['yaw_rate']['shape'][0]} nodes, rho in [{min(hs['rho']['value']):.4g}, "
                         f"{max(hs['rho']['value']):.4g}], rule {args.handover_rule}", ""),
        ("torque limits", ", ".join(f"{x:.4g}" for x in p["limits"]["torque_limit"]["value"]), "N m"),
        ("MPC (OSQP codegen)", "controllers.mpc_codegen" if art["mpc"] else "not available", ""),
    ]
    w = max(len(r[0]) for r in rows)
    for name, val, unit in rows:
        print(f"{name:<{w}}  {val} {unit}".rstrip())
    for f in written:
        print(f"{'wrote':<{w}}  {f}")
    return 0
