"""Export the verified controller to firmware: a JSON artefact, a C99 parameter header, and the C step.

What is exported is the controller the closed-loop verification ran (verification/system.py):
the estimator (controllers/estimators.py), the supervisor with the tilt-up law and the scheduled
LQR (controllers/supervisor.py, controllers/tiltup.py, controllers/balance.py,
controllers/schedule.py) and the verified handover set (controllers/handover.py).

JSON artefact (:func:`export_controller`, :func:`load_export`).  One object::

    format, format_version        "tiltup-firmware", FORMAT_VERSION
    vehicle                       the vehicle's name
    inputs_hash                   sha256 of the design inputs (below)
    content_hash                  sha256 of the canonical JSON of "parameters" (integrity check)
    conventions                   state and input order with units, the sign convention
                                  u = u_eq − K (x − x_eq), the integer codes of modes, statuses, rules
    parameters                    section → name → {"value", "unit", "doc"[, "shape"]}
    mpc                           reference to the OSQP-codegen MPC export (controllers/mpc_codegen.py)
                                  when that module is present, else null

Sections of ``parameters``: ``control`` (period), ``estimator`` (tilt-filter selector),
``front_end``, ``kalman`` or ``complementary``, ``wheels`` (estimator coefficients and Kalman
gains), ``law`` (tilt-up law), ``supervisor`` (thresholds, dwell times and their step counts,
rate limits), ``schedule`` (LQR gains K, x_eq, u_eq on the (Ω, ω_f) grid), ``handover`` (S, ρ per
yaw-rate node), ``limits`` (the vehicle's).  Arrays are nested lists with their ``shape``; numbers
are written with Python's shortest round-trip repr, so loading gives the identical doubles.

Hash of the design inputs.  inputs_hash = sha256 of the canonical JSON (sorted keys, no spaces,
shortest repr of each double) of: the vehicle file's numbers (plants.vehicle.to_dict), the
balance design's own inputs hash (controllers/design.py: vehicle + design settings), the
supervisor settings, the tilt-up law constants, the estimator constants and the handover set
(S, ρ, θ_max).  Any change of a design input changes it; re-exporting the same design gives the
same hash.

Timers.  The Python supervisor accumulates t ← t + Δt in double precision and compares with its
thresholds.  The firmware counts steps instead: for each threshold τ the exporter writes
N(τ) = min{k : fl(Δt + Δt + … (k terms)) ≥ τ}, so "t ≥ τ" ⇔ "k ≥ N(τ)" exactly, in either
precision, with no drift.

C header (:func:`c_header`).  The same numbers as ``#define`` (scalars; integers without a cast,
reals as ``((tiltup_real)x)``) and ``static const`` arrays (flattened row-major, with ``_LEN`` and
``_DIMi`` macros), identifiers ``TILTUP_<SECTION>_<NAME>`` sanitised to [A-Z0-9_], the hashes in a
comment and as string constants.  ``TILTUP_USE_FLOAT`` (default from ``precision``, overridable
with -D) selects float or double.  The step itself is the hand-written portable C99 in
controllers/c/ (no heap, one state struct), copied next to the header by :func:`c_files`.
"""
from __future__ import annotations

import enum
import hashlib
import json
import math
import os
import re
import tempfile
from dataclasses import fields, is_dataclass
from importlib import resources
from importlib.util import find_spec
from pathlib import Path

import numpy as np

from plants.checks import InputError
from plants.state import INPUT_NAMES, INPUT_UNITS
from plants.vehicle import to_dict as vehicle_to_dict
from .balance import SolverStatus
from .estimators import EstimatorDesign, KalmanDesign, H_ACCEL, H_GYRO, H_ZERO_RATE, export_coefficients
from .handover import HandoverSet
from .supervisor import HandoverRule, Mode, SupervisorSettings
from .tiltup import TiltupParams

__all__ = ["FORMAT", "FORMAT_VERSION", "PRECISIONS", "ExportError", "export_controller", "load_export",
           "parameter", "content_hash", "inputs_hash", "steps_to_reach", "sanitize_identifier", "c_header",
           "c_files", "json_text", "write_files", "C_SOURCES"]

FORMAT = "tiltup-firmware"
FORMAT_VERSION = 1
PRECISIONS = ("float", "double")
#: hand-written C files shipped as package data (controllers/c/)
C_SOURCES = ("tiltup_controller.h", "tiltup_controller.c")
PARAMS_HEADER = "tiltup_params.h"
JSON_NAME = "tiltup_controller.json"

#: balance state and units (plants/linearise.py)
BALANCE_STATE = ("s", "theta", "v", "theta_dot", "yaw_rate", "flywheel_speed")
BALANCE_UNITS = ("m", "rad", "m/s", "rad/s", "rad/s", "rad/s")
TILT_FILTER_CODES = {"complementary": 0, "kalman": 1}
HANDOVER_RULE_CODES = {HandoverRule.LYAPUNOV.value: 0, HandoverRule.ANGLE.value: 1}
_MAX_STEPS = 10_000_000


class ExportError(InputError):
    """A design that cannot be exported, or an artefact that cannot be read."""


# --- helpers --------------------------------------------------------------------------------

def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=True)


def _sha256(obj) -> str:
    return "sha256:" + hashlib.sha256(_canonical(obj).encode("ascii")).hexdigest()


def _plain(x):
    """JSON-safe copy: arrays → nested lists, enums → values, non-finite floats → None."""
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (bool, np.bool_)):
        return int(bool(x))
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        return x if math.isfinite(x) else None
    if is_dataclass(x) and not isinstance(x, type):
        return {f.name: _plain(getattr(x, f.name)) for f in fields(x)}
    if isinstance(x, enum.Enum):
        return _plain(x.value)
    return x


def _leaf(value, unit: str, doc: str) -> dict:
    v = _plain(value)
    out = {"value": v, "unit": unit, "doc": doc}
    arr = np.asarray(value)
    if arr.ndim > 0:
        out["shape"] = list(arr.shape)
    return out


def steps_to_reach(threshold: float, dt: float) -> int:
    """N = min{k ≥ 0 : fl(Δt + … + Δt) (k terms, accumulated from 0.0 as the Python supervisor does) ≥ τ}."""
    if not (math.isfinite(threshold) and math.isfinite(dt) and dt > 0):
        raise ExportError(f"steps_to_reach: threshold = {threshold!r} s, dt = {dt!r} s: must be finite, dt > 0")
    t, k = 0.0, 0
    while not t >= threshold:
        t = t + dt
        k += 1
        if k > _MAX_STEPS:
            raise ExportError(f"threshold {threshold!r} s is more than {_MAX_STEPS} control periods of {dt!r} s")
    return k


def sanitize_identifier(*parts: str) -> str:
    """C identifier TILTUP_<PART>_<PART>…: upper case, runs of other characters → one '_'."""
    raw = "_".join(["TILTUP", *parts])
    s = re.sub(r"[^A-Za-z0-9]+", "_", raw).strip("_").upper()
    if not s or s[0].isdigit():
        s = "_" + s
    return s


# --- building the artefact ------------------------------------------------------------------

def _check_design(design, estimator: EstimatorDesign, supervisor: SupervisorSettings):
    if not isinstance(estimator, EstimatorDesign):
        raise ExportError(f"estimator: expected an EstimatorDesign, got {type(estimator).__name__}")
    if not isinstance(supervisor, SupervisorSettings):
        raise ExportError(f"supervisor: expected SupervisorSettings, got {type(supervisor).__name__}")
    for name in ("vehicle", "balance", "handover", "tiltup"):
        if not hasattr(design, name):
            raise ExportError(f"design: missing {name!r} (expected a verification.system.ControllerDesign)")
    if not isinstance(design.tiltup, TiltupParams):
        raise ExportError("design.tiltup: expected TiltupParams")
    if not isinstance(design.handover, HandoverSet):
        raise ExportError("design.handover: expected a HandoverSet")
    sch = design.balance.schedule
    if sch.delay_samples != 0 or sch.nx != len(BALANCE_STATE) or sch.nu != len(INPUT_NAMES):
        raise ExportError(f"schedule: the runtime LQR acts on the 6 balance states without delay augmentation; "
                          f"this schedule has nx = {sch.nx}, nu = {sch.nu}, delay_samples = {sch.delay_samples}")
    dt = design.tiltup.dt
    dts = {"estimator.front_end": estimator.front_end.dt, "estimator.tilt": estimator.tilt.dt,
           "estimator.wheels": estimator.wheels.dt, "vehicle": design.vehicle.control_period}
    for where, d in dts.items():
        if d != dt:
            raise ExportError(f"{where}: control period {d!r} s differs from the tilt-up law's {dt!r} s")
    if sch.dt not in (0.0, dt):
        raise ExportError(f"schedule.dt = {sch.dt!r} s: designed for another control period than {dt!r} s")
    if design.handover.S.shape[1:] != (6, 6):
        raise ExportError(f"handover.S: expected (m, 6, 6), got {design.handover.S.shape}")


def _estimator_sections(est: EstimatorDesign) -> dict:
    fe, w, t = est.front_end, est.wheels, est.tilt
    kind = "kalman" if isinstance(t, KalmanDesign) else "complementary"
    out = {"estimator": {
        "tilt_filter": _leaf(TILT_FILTER_CODES[kind], "code",
                             "tilt filter: 0 complementary, 1 Kalman (conventions.tilt_filters)"),
    }}
    out["front_end"] = {
        "gravity": _leaf(fe.gravity, "m/s^2", "g"),
        "lever_arm": _leaf(np.asarray(fe.lever_arm, float), "m", "IMU position p from O, body axes"),
        "compensate": _leaf(int(fe.compensate), "bool", "subtract alpha x p + w x (w x p) from the specific force"),
        "encoder_accel": _leaf(int(fe.encoder_accel), "bool", "also subtract the encoder forward acceleration of O"),
        "reject": _leaf(int(fe.reject), "bool", "reject the accelerometer when ||f| - g| > reject_threshold"),
        "reject_threshold": _leaf(fe.reject_threshold, "m/s^2", "magnitude rejection threshold"),
        "alpha_coeff": _leaf(fe.alpha_coeff, "1", "low-pass coefficient of the differenced gyro, 1 - exp(-2 pi f dt)"),
        "accel_coeff": _leaf(fe.accel_coeff, "1", "low-pass coefficient of the differenced forward speed"),
        "alpha_cutoff": _leaf(fe.alpha_cutoff, "Hz", "cut-off alpha_coeff was derived from"),
        "accel_cutoff": _leaf(fe.accel_cutoff, "Hz", "cut-off accel_coeff was derived from"),
        "still_rate": _leaf(fe.still_rate, "rad/s", "rest detector: |w| bound"),
        "still_accel": _leaf(fe.still_accel, "m/s^2", "rest detector: ||f| - g| bound"),
        "still_rate_dev": _leaf(fe.still_rate_dev, "rad/s", "rest detector: |w - mean w| bound"),
        "still_accel_dev": _leaf(fe.still_accel_dev, "m/s^2", "rest detector: |f - mean f| bound"),
        "still_mean_coeff": _leaf(fe.still_mean_coeff, "1", "rest detector: floor c_s of the running means' coefficient"),
        "still_steps": _leaf(int(fe.still_steps), "steps", "rest detector: quiet steps in a row before 'still'"),
        "still_mean_cap": _leaf(int(fe.still_mean_cap), "steps",
                                "rest detector: the running means' sample count n stops here "
                                "(coefficient max(still_mean_coeff, 1/(n + 1)))"),
    }
    if isinstance(t, KalmanDesign):
        out["kalman"] = {
            "F": _leaf(t.F, "SI", "state transition on (theta rad, theta_dot rad/s, bias rad/s)"),
            "Q": _leaf(t.Q, "SI", "process noise covariance per step"),
            "P0": _leaf(t.P0, "SI", "initial covariance"),
            "H_gyro": _leaf(np.asarray(H_GYRO), "1", "gyro-y measurement row, z_g = theta_dot + b"),
            "H_accel": _leaf(np.asarray(H_ACCEL), "1", "accelerometer-tilt measurement row, z_a = theta"),
            "H_zero_rate": _leaf(np.asarray(H_ZERO_RATE), "1", "zero-rate pseudo-measurement row, z_0 = theta_dot = 0 while still"),
            "R_zero_rate": _leaf(t.R_zero_rate, "(rad/s)^2", "zero-rate update variance while still (0: off)"),
            "R_gyro": _leaf(t.R_gyro, "(rad/s)^2", "gyro-y measurement variance per control sample"),
            "R_accel_still": _leaf(t.R_accel_still, "rad^2", "accelerometer-tilt variance at rest"),
            "R_accel": _leaf(t.R_accel, "rad^2", "accelerometer-tilt variance moving at |w| = 0"),
            "unmodelled_accel": _leaf(t.unmodelled_accel, "m/s^2", "sigma_u0 of the unmodelled acceleration"),
            "unmodelled_accel_per_rate": _leaf(t.unmodelled_accel_per_rate, "m/s^2 per rad/s", "kappa, growth with |w|"),
            "gravity": _leaf(t.gravity, "m/s^2", "g used by the accelerometer variance"),
            "pitch_accel_psd": _leaf(t.pitch_accel_psd, "(rad/s^2)^2/Hz", "q_theta_ddot"),
            "bias_psd": _leaf(t.bias_psd, "rad^2/s^3", "q_b"),
            "K_ss": _leaf(t.K_ss, "SI", "steady-state Kalman gain (3, 2), columns (gyro, accel), moving"),
            "P_ss": _leaf(t.P_ss, "SI", "steady-state posterior covariance, moving"),
            "K_ss_still": _leaf(t.K_ss_still, "SI", "steady-state Kalman gain at rest, columns (gyro, accel)"),
            "K_ss_still_zero_rate": _leaf(t.K_ss_still_zero_rate, "SI", "steady-state gain of the zero-rate update at rest"),
            "P_ss_still": _leaf(t.P_ss_still, "SI", "steady-state posterior covariance at rest"),
            "bandwidth": _leaf(t.bandwidth, "Hz", "-3 dB of theta_acc -> theta_hat, moving (null: not found)"),
            "bandwidth_still": _leaf(t.bandwidth_still, "Hz", "-3 dB of theta_acc -> theta_hat at rest (null: not found)"),
        }
        _element_units(out["kalman"], est)
    else:
        out["complementary"] = {
            "k_theta": _leaf(t.k_theta, "1", "2 zeta w_c dt, moving"),
            "k_bias": _leaf(t.k_bias, "rad/s per rad", "w_c^2 dt, moving"),
            "k_theta_still": _leaf(t.k_theta_still, "1", "2 zeta w_s dt, at rest"),
            "k_bias_still": _leaf(t.k_bias_still, "rad/s per rad", "w_s^2 dt, at rest"),
            "crossover": _leaf(t.crossover, "Hz", "f_c moving"),
            "crossover_still": _leaf(t.crossover_still, "Hz", "f_c at rest"),
            "damping": _leaf(t.damping, "1", "zeta"),
        }
    out["wheels"] = {
        "counts_per_rev": _leaf(int(w.counts_per_rev), "counts", "encoder counts per wheel revolution"),
        "count_to_rad": _leaf(w.count_to_rad, "rad", "2 pi / counts_per_rev"),
        "alpha": _leaf(w.alpha, "1", "alpha-beta tracker position gain"),
        "beta": _leaf(w.beta, "1", "alpha-beta tracker velocity gain (speed += beta/dt residual)"),
        "accel_std": _leaf(w.accel_std, "rad/s^2", "tracker acceleration sigma the gains were derived from"),
        "wheel_radius": _leaf(w.wheel_radius, "m", "r"),
        "half_track": _leaf(w.half_track, "m", "d"),
        "k_yaw": _leaf(w.k_yaw, "1", "per-step gain of the yaw-offset correction"),
        "yaw_crossover": _leaf(w.yaw_crossover, "Hz", "cut-off k_yaw was derived from"),
    }
    return out


def _element_units(kalman: dict, est: EstimatorDesign) -> None:
    """Per-element units of the Kalman matrices, from controllers/estimators.export_coefficients."""
    coeff = export_coefficients(est)
    for name, key in (("F", "kf_F{i}{j}"), ("Q", "kf_Q{i}{j}"), ("P0", "kf_P0{i}{j}"), ("P_ss", "kf_Pss{i}{j}")):
        units = [[coeff.get(key.format(i=i, j=j), (None, None))[1] for j in range(3)] for i in range(3)]
        if all(u is not None for row in units for u in row):
            kalman[name]["element_units"] = units
    for name, stem in (("K_ss", "kf_Kss_"), ("K_ss_still", "kf_Kss_still_")):
        units = [[coeff.get(f"{stem}{col}{i}", (None, None))[1] for col in ("gyro", "accel")] for i in range(3)]
        if all(u is not None for row in units for u in row):
            kalman[name]["element_units"] = units


_LAW_DOCS = {
    "J": ("kg m^2", "pitch inertia about the axle, I2 + I'0"), "mgh": ("N m", "m g h"),
    "c": ("kg m^2", "Delta I + r m h"), "I_fly": ("kg m^2", "flywheel axial inertia I'1"),
    "J_yaw_lying": ("kg m^2", "yaw inertia about the vertical through O, lying"),
    "J_yaw_upright": ("kg m^2", "yaw inertia about the vertical through O, upright"),
    "r_over_2d": ("1", "wheel radius / track width"), "k_e": ("1/s", "w_n, slope of theta_dot_ref"),
    "kd": ("1/s", "k_v = 3 w_n"), "ki": ("1/s^2", "w_n^2"), "rise_rate_max": ("rad/s", "theta_dot_max"),
    "pitch_integral_limit": ("rad", "anti-windup bound of int(theta_dot - theta_dot_ref) dt"),
    "yaw_slew": ("rad/s^2", "slew limit of the yaw-rate command"),
    "target_angle": ("rad", "theta_t of the shaped approach"), "sin_floor": ("1", "|sin theta| floor"),
    "yaw_rate_max": ("rad/s", "Omega_max"), "k_yaw": ("1/s", "yaw servo gain"),
    "k_yaw_i": ("1/s^2", "yaw servo integral gain"), "yaw_integral_limit": ("rad", "anti-windup bound"),
    "drift_gain": ("N m s/m", "common-mode damping of O's drift"),
    "wheel_grip": ("N m", "wheel torque the floor takes without slipping; sizes rise_rate_max (design time only)"),
    "flywheel_gain": ("N m s/rad", "flywheel speed servo gain"),
    "flywheel_speed": ("rad/s", "nominal flywheel speed"),
    "torque_limit": ("N m", "motor torque limits (left, right, flywheel)"), "dt": ("s", "control period"),
}


def _known_fields(obj, docs: dict, where: str):
    """Every field of ``obj`` must be one the exporter (and the C step) knows: a new parameter on the
    Python side must not be dropped silently from the firmware."""
    unknown = [f.name for f in fields(obj) if f.name not in docs]
    if unknown:
        raise ExportError(f"{where}: {', '.join(unknown)} not known to controllers/export.py and the C step "
                          f"(controllers/c/): port them first")


def _law_section(p: TiltupParams) -> dict:
    _known_fields(p, _LAW_DOCS, "TiltupParams")
    out = {}
    for f in fields(p):
        unit, doc = _LAW_DOCS[f.name]
        out[f.name] = _leaf(np.asarray(getattr(p, f.name), float) if f.name == "torque_limit"
                            else float(getattr(p, f.name)), unit, doc)
    return out


_SUPERVISOR_DOCS = {
    "handover_rule": ("code", "0 Lyapunov set V <= rho, 1 angle |theta| <= switch_angle"),
    "switch_angle": ("rad", "angle rule: |theta| <= this hands over"),
    "spin_up_fraction": ("1", "w_f >= this x nominal ends SPIN_UP"),
    "rest_rate": ("rad/s", "|theta_dot| below this is at rest"),
    "fall_angle": ("rad", "BALANCE -> FALLEN beyond this"),
    "lying_angle": ("rad", "FALLEN -> LYING beyond this, at rest"),
    "runaway_yaw_rate": ("rad/s", "BALANCE -> FALLEN beyond this yaw rate (grip lost)"),
    "dwell_s": ("s", "minimum time in a mode before a guard may fire"),
    "rest_dwell_s": ("s", "at rest this long before FALLEN -> LYING"),
    "tilt_timeout_s": ("s", "TILT_UP without a handover -> FALLEN"),
    "blend_s": ("s", "command blend into BALANCE, lambda = (t + dt)/blend_s"),
    "rate_window_s": ("s", "rate limiting after the switch (inclusive: while t < rate_window_s + 1.5 dt)"),
    "torque_rate_limit": ("N m/s", "per motor, within rate_window_s"),
    "brake_rate": ("rad/s^2", "yaw braking of the balance reference"),
    "calibration_s": ("s", "estimator still this long in a row before SPIN_UP -> TILT_UP (gyro-bias calibration)"),
}


#: the threshold each supervisor timer is compared with (Python: ``t_mode < rate_window_s + 1.5 dt``,
#: the window inclusive of the step at t = rate_window_s); the others are compared with the setting itself
_TIMER_THRESHOLDS = {"rate_window_s": lambda st, dt: st.rate_window_s + 1.5 * dt}


def _supervisor_section(st: SupervisorSettings, dt: float) -> dict:
    _known_fields(st, _SUPERVISOR_DOCS, "SupervisorSettings")
    out = {}
    steps = {}
    for f in fields(st):
        unit, doc = _SUPERVISOR_DOCS[f.name]
        if f.name == "handover_rule":
            out[f.name] = _leaf(HANDOVER_RULE_CODES[st.handover_rule.value], unit, doc)
            continue
        out[f.name] = _leaf(float(getattr(st, f.name)), unit, doc)
        if f.name.endswith("_s"):
            # the timer threshold as a step count (module docstring: Timers)
            thr = _TIMER_THRESHOLDS.get(f.name, lambda s_, d_: getattr(s_, f.name))(st, dt)
            steps[f.name] = steps_to_reach(thr, dt)
            out[f.name[:-2] + "_steps"] = _leaf(steps[f.name], "steps", f"{f.name} as a step count (threshold {thr!r} s)")
    out["step_cap"] = _leaf(max(steps.values()) + 1, "steps", "timer counters saturate here (beyond every threshold)")
    return out


def _schedule_section(sch) -> dict:
    return {
        "yaw_rate": _leaf(sch.yaw_rate, "rad/s", "grid nodes Omega_i (ascending)"),
        "flywheel_speed": _leaf(sch.flywheel_speed, "rad/s", "grid nodes w_f,j (ascending)"),
        "K": _leaf(sch.K, "N m per state unit", "LQR gains K[i][j] (3 x 6), u = u_eq - K (x - x_eq)"),
        "x_eq": _leaf(sch.x_eq, "balance-state units", "steady spinning upright at each node"),
        "u_eq": _leaf(sch.u_eq, "N m", "torques that hold it"),
        "design_dt": _leaf(float(sch.dt), "s", "sample period the gains were designed for (0: continuous)"),
    }


def _handover_section(hs: HandoverSet) -> dict:
    return {
        "yaw_rate": _leaf(hs.yaw_rate, "rad/s", "yaw-rate nodes (ascending)"),
        "S": _leaf(hs.S, "balance-state units", "Lyapunov matrices, V = x^T S x"),
        "rho": _leaf(hs.rho, "1", "verified levels"),
        "rho_theta": _leaf(hs.rho_theta, "1", "the |theta| < theta_max bound of each level"),
        "theta_max": _leaf(hs.theta_max, "rad", "angle bound of the set"),
    }


def _limits_section(v) -> dict:
    m = v.motors
    return {
        "torque_limit": _leaf(np.array([m.wheel.torque_limit] * 2 + [m.flywheel.torque_limit]), "N m",
                              "motor torque limits (left, right, flywheel)"),
        "wheel_speed_limit": _leaf(m.wheel.speed_limit, "rad/s", "wheel motor speed limit, relative to the chassis"),
        "flywheel_speed_limit": _leaf(m.flywheel.speed_limit, "rad/s", "flywheel motor speed limit"),
        "flywheel_max_speed": _leaf(v.flywheel.max_speed, "rad/s", "flywheel rotor speed limit"),
        "gyro_range": _leaf(v.imu.gyro_range, "rad/s", "gyro full scale"),
        "accel_range": _leaf(v.imu.accel_range, "m/s^2", "accelerometer full scale"),
        "imu_rate": _leaf(v.imu.rate, "Hz", "IMU sample rate"),
        "control_rate": _leaf(v.control.rate, "Hz", "controller loop rate"),
    }


def _mpc_reference():
    """A pointer to the OSQP-codegen MPC export if controllers/mpc_codegen.py is installed."""
    try:
        spec = find_spec("controllers.mpc_codegen")
    except (ImportError, ValueError):
        spec = None
    if spec is None:
        return None
    return {"module": "controllers.mpc_codegen", "entry": "export_mpc_c", "prefix": "tiltup_mpc_",
            "doc": "the MPC balance controller as OSQP-generated embedded C with the parameter update its step "
                   "calls; exported separately by controllers/mpc_codegen.export_mpc_c"}


def inputs_hash(design, estimator: EstimatorDesign, supervisor: SupervisorSettings) -> str:
    """sha256 of the design inputs (module docstring)."""
    v = vehicle_to_dict(design.vehicle)
    bal = design.balance
    bal_hash = getattr(bal, "inputs_hash", None)
    if bal_hash is None:   # a balance design without its own hash: hash its gains instead
        bal_hash = _sha256(_plain(bal.schedule.to_dict()))
    return _sha256({"format_version": FORMAT_VERSION, "vehicle": _plain(v), "balance": bal_hash,
                    "supervisor": _plain(supervisor), "tiltup": _plain(design.tiltup),
                    "estimator": {"kind": type(estimator.tilt).__name__, "design": _plain(estimator)},
                    "handover": _plain(design.handover.to_dict())})


def content_hash(parameters: dict) -> str:
    """sha256 of the canonical JSON of the ``parameters`` section."""
    return _sha256(parameters)


def export_controller(design, estimator: EstimatorDesign, supervisor: SupervisorSettings) -> dict:
    """The JSON artefact (a dict) of ``design`` (verification.system.ControllerDesign) with its
    estimator and supervisor settings."""
    _check_design(design, estimator, supervisor)
    dt = design.tiltup.dt
    params = {"control": {"dt": _leaf(dt, "s", "control period")}}
    params.update(_estimator_sections(estimator))
    params["law"] = _law_section(design.tiltup)
    params["supervisor"] = _supervisor_section(supervisor, dt)
    params["schedule"] = _schedule_section(design.balance.schedule)
    params["handover"] = _handover_section(design.handover)
    params["limits"] = _limits_section(design.vehicle)
    params = json.loads(_canonical(params))      # exactly what a reader will get back
    return {
        "format": FORMAT, "format_version": FORMAT_VERSION, "vehicle": design.vehicle.name,
        "inputs_hash": inputs_hash(design, estimator, supervisor), "content_hash": content_hash(params),
        "conventions": {
            "balance_state": [{"name": n, "unit": u} for n, u in zip(BALANCE_STATE, BALANCE_UNITS)],
            "inputs": [{"name": n, "unit": u} for n, u in zip(INPUT_NAMES, INPUT_UNITS)],
            "sign_convention": "u = u_eq - K (x - x_eq)",
            "frames": "plants/state.py: theta = 0 upright, +pi/2 lying on the front face; R = Rz(psi) Ry(theta)",
            "modes": {m.name: int(m.value) for m in Mode},
            "statuses": {s.name: int(s.value) for s in SolverStatus},
            "handover_rules": dict(HANDOVER_RULE_CODES),
            "tilt_filters": dict(TILT_FILTER_CODES),
            "estimator_name": estimator.name,
            "array_order": "row-major (C order), shapes as given",
        },
        "parameters": params,
        "mpc": _mpc_reference(),
    }


# --- reading ----------------------------------------------------------------------------------

_REQUIRED = ("control", "estimator", "front_end", "wheels", "law", "supervisor", "schedule", "handover", "limits")


def load_export(path) -> dict:
    """Read and check a JSON artefact; InputError naming the file and the field on any defect."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise ExportError(f"{path}: not UTF-8 text") from None
    except OSError as exc:
        raise ExportError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ExportError(f"{path}: not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    return check_export(data, str(path))


def check_export(data, source: str = "<memory>") -> dict:
    if not isinstance(data, dict):
        raise ExportError(f"{source}: expected a JSON object, got {type(data).__name__}")
    if data.get("format") != FORMAT:
        raise ExportError(f"{source}: format = {data.get('format')!r}: expected {FORMAT!r}")
    if data.get("format_version") != FORMAT_VERSION:
        raise ExportError(f"{source}: format_version = {data.get('format_version')!r}: this reader knows "
                          f"{FORMAT_VERSION}")
    params = data.get("parameters")
    if not isinstance(params, dict):
        raise ExportError(f"{source}: parameters: missing or not an object")
    for sec in _REQUIRED:
        if not isinstance(params.get(sec), dict):
            raise ExportError(f"{source}: parameters.{sec}: missing section")
    kind = params["estimator"].get("tilt_filter", {}).get("value")
    need = {0: "complementary", 1: "kalman"}.get(kind)
    if need is None:
        raise ExportError(f"{source}: parameters.estimator.tilt_filter = {kind!r}: expected 0 or 1")
    if not isinstance(params.get(need), dict):
        raise ExportError(f"{source}: parameters.{need}: missing section")
    for sec, table in params.items():
        for name, leaf in table.items():
            where = f"{source}: parameters.{sec}.{name}"
            if not (isinstance(leaf, dict) and "value" in leaf and isinstance(leaf.get("unit"), str)):
                raise ExportError(f"{where}: expected {{\"value\": ..., \"unit\": ...}}")
            if "shape" in leaf:
                try:
                    arr = np.asarray(leaf["value"], dtype=float)
                except (TypeError, ValueError):
                    raise ExportError(f"{where}: not a numeric array") from None
                if list(arr.shape) != leaf["shape"]:
                    raise ExportError(f"{where}: shape {list(arr.shape)} differs from the stated {leaf['shape']}")
                if not np.all(np.isfinite(arr)):
                    raise ExportError(f"{where}: contains null, NaN or inf")
            elif leaf["value"] is not None and (isinstance(leaf["value"], bool)
                                                or not isinstance(leaf["value"], (int, float))):
                raise ExportError(f"{where} = {leaf['value']!r}: expected a number")
    got = content_hash(params)
    if data.get("content_hash") != got:
        raise ExportError(f"{source}: content_hash = {data.get('content_hash')!r} does not match the parameters "
                          f"({got}): the numbers were edited or damaged")
    if not (isinstance(data.get("inputs_hash"), str) and data["inputs_hash"].startswith("sha256:")):
        raise ExportError(f"{source}: inputs_hash = {data.get('inputs_hash')!r}: expected 'sha256:<hex>'")
    return data


def parameter(artefact: dict, section: str, name: str):
    """A parameter's value: a float/int, or an ndarray of its stated shape."""
    try:
        leaf = artefact["parameters"][section][name]
    except KeyError:
        raise ExportError(f"parameters.{section}.{name}: not in the artefact") from None
    if "shape" in leaf:
        return np.asarray(leaf["value"], dtype=float).reshape(leaf["shape"])
    return leaf["value"]


# --- C ----------------------------------------------------------------------------------------

def _c_string(s: str) -> str:
    return '"' + "".join(c if (c.isascii() and c.isprintable() and c not in '"\\?') else f"\\{ord(c) & 0xFF:03o}"
                         for c in s) + '"'


def _c_real(x: float) -> str:
    r = repr(float(x))
    if not math.isfinite(float(x)):
        raise ExportError(f"cannot write {r} to C")
    return r


def _is_int_leaf(leaf) -> bool:
    return leaf["unit"] in ("bool", "steps", "code", "counts") and "shape" not in leaf


def c_header(artefact: dict, precision: str = "double") -> str:
    """The generated tiltup_params.h (module docstring)."""
    if precision not in PRECISIONS:
        raise ExportError(f"precision = {precision!r}: expected one of {PRECISIONS}")
    a = check_export(artefact)
    params = a["parameters"]
    lines = [
        f"/* tiltup_params.h -- generated by tiltup export (controllers/export.py); do not edit.",
        f" * vehicle: {a['vehicle']}",
        f" * format: {a['format']} version {a['format_version']}",
        f" * inputs_hash: {a['inputs_hash']}",
        f" * content_hash: {a['content_hash']}",
        f" * Units SI; sign convention {a['conventions']['sign_convention']}; arrays row-major. */",
        "#ifndef TILTUP_PARAMS_H", "#define TILTUP_PARAMS_H", "", "#include <stdint.h>", "",
        "/* 1: float, 0: double (override with -DTILTUP_USE_FLOAT=0/1) */",
        "#ifndef TILTUP_USE_FLOAT", f"#define TILTUP_USE_FLOAT {1 if precision == 'float' else 0}", "#endif",
        "#if TILTUP_USE_FLOAT", "typedef float tiltup_real;", "#else", "typedef double tiltup_real;", "#endif",
        "/* a real constant (the cast keeps -Wconversion quiet in float builds) */",
        "#define TILTUP_R(x) ((tiltup_real)(x))", "",
        f"#define TILTUP_FORMAT_VERSION {a['format_version']}",
        f"#define TILTUP_VEHICLE_NAME {_c_string(a['vehicle'])}",
        f"#define TILTUP_INPUTS_HASH {_c_string(a['inputs_hash'])}",
        f"#define TILTUP_CONTENT_HASH {_c_string(a['content_hash'])}",
        f"#define TILTUP_NX {len(BALANCE_STATE)}   /* balance state: {', '.join(BALANCE_STATE)} */",
        f"#define TILTUP_NU {len(INPUT_NAMES)}   /* inputs: {', '.join(INPUT_NAMES)} (N m) */", "",
    ]
    conv = a["conventions"]
    for group, prefix in (("modes", "MODE"), ("statuses", "STATUS"), ("handover_rules", "HANDOVER_RULE"),
                          ("tilt_filters", "TILT")):
        for name, code in conv[group].items():
            lines.append(f"#define {sanitize_identifier(prefix, name)} {int(code)}")
        lines.append("")
    seen = {}
    for sec, table in params.items():
        lines.append(f"/* --- {sec} --- */")
        for name, leaf in table.items():
            ident = sanitize_identifier(sec, name)
            if ident in seen:
                raise ExportError(f"parameters.{sec}.{name} and {seen[ident]} both become {ident}")
            seen[ident] = f"parameters.{sec}.{name}"
            doc = "/* " + f"{leaf['unit']}: {leaf.get('doc', '')}".replace("*/", "* /") + " */"
            v = leaf["value"]
            if v is None:
                lines.append(f"/* {ident}: not available (null in the JSON) */")
            elif "shape" in leaf:
                flat = np.asarray(v, dtype=float).ravel()
                dims = leaf["shape"]
                lines.append(f"#define {ident}_LEN {flat.size}")
                for i, d in enumerate(dims):
                    lines.append(f"#define {ident}_DIM{i} {int(d)}")
                body = ",\n    ".join(", ".join(f"TILTUP_R({_c_real(x)})" for x in flat[i:i + 4])
                                      for i in range(0, flat.size, 4))
                lines.append(f"static const tiltup_real {ident}[{flat.size}] = {{  {doc}\n    {body}\n}};")
            elif _is_int_leaf(leaf):
                lines.append(f"#define {ident} {int(v)}  {doc}")
            else:
                lines.append(f"#define {ident} TILTUP_R({_c_real(v)})  {doc}")
        lines.append("")
    lines += ["#endif /* TILTUP_PARAMS_H */", ""]
    return "\n".join(lines)


def c_files(artefact: dict, precision: str = "double") -> dict[str, str]:
    """{file name: text}: the generated header and the hand-written step (controllers/c/)."""
    out = {PARAMS_HEADER: c_header(artefact, precision)}
    base = resources.files("controllers") / "c"
    for name in C_SOURCES:
        out[name] = (base / name).read_text(encoding="utf-8")
    return out


def json_text(artefact: dict) -> str:
    return json.dumps(artefact, indent=1, allow_nan=False) + "\n"


def write_files(out_dir, files: dict[str, str]) -> list[Path]:
    """Write every file atomically (temp in the same directory, then os.replace); all or none."""
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ExportError(f"{out}: cannot create the output directory: {exc.strerror or exc}") from None
    temps = []
    try:
        for name, text in files.items():
            fd, tmp = tempfile.mkstemp(dir=out, prefix=f".{name}.", suffix=".tmp")
            temps.append((tmp, out / name))
            with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
                fh.write(text)
        for tmp, final in temps:
            os.replace(tmp, final)
    except OSError as exc:
        raise ExportError(f"{out}: cannot write: {exc.strerror or exc}") from None
    finally:
        for tmp, _ in temps:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return [final for _, final in temps]
