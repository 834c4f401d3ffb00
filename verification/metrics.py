"""Handover metrics of a closed-loop run, per trial (SI units; keys of verification/requirements.METRICS).

Definitions (k_s = the control step of the first handover to BALANCE, T = control period):

* command jump: |u_{k_s} − u_{k_s − 1}| per motor, of the command sent to the motors; the metric
  is the largest over the two wheel motors (the total, Σ over all motors, is reported too);
* torque rate: max_k |u_k − u_{k−1}| / T over the ``torque_rate_window_s`` after the switch;
* saturated time: T × the number of BALANCE steps whose *unclipped* wheel command is beyond the
  wheel torque limit;
* settling time: from the handover until |θ| stays inside ``settle_band_rad``, judged up to the
  push (or the end of the run); None if it never settles;
* slip in BALANCE: T × the number of BALANCE steps with a slipping wheel;
* estimation error at the switch: |θ̂ − θ| at k_s;
* energy: Σ_k T · mean over the period of Σ_i max(τ_i ω_i, 0), the mechanical energy drawn
  (regeneration not credited);
* chatter: mode switches that follow the previous switch of that trial by less than
  ``min_dwell_s``.

Everything after the handover is None when there was none.
"""
from __future__ import annotations


import numpy as np

from controllers.supervisor import Mode
from plants import state as S
from .closed_loop import LoopLog
from .requirements import Requirements

__all__ = ["trial_metrics", "mode_timeline", "handover_details"]


def mode_timeline(log: LoopLog, i: int) -> list[tuple[float, Mode]]:
    """[(t, mode)] at each change of trial i's mode (the first entry is the initial mode)."""
    m = log.mode[:, i]
    ks = np.flatnonzero(np.diff(m) != 0) + 1
    out = [(0.0, Mode(int(m[0])))]
    out += [(float(log.t[k]), Mode(int(m[k]))) for k in ks]
    return out


def handover_details(log: LoopLog, i: int) -> dict | None:
    """Per-motor command jump (N m) and the jump total at trial i's first handover."""
    ks = np.flatnonzero(log.switched[:, i])
    if ks.size == 0:
        return None
    k = int(ks[0])
    prev = log.command[k - 1, i] if k > 0 else np.zeros(3)
    jump = np.abs(log.command[k, i] - prev)
    return {"step": k, "time_s": float(log.t[k]), "jump_Nm": jump.tolist(), "jump_total_Nm": float(jump.sum()),
            "theta_rad": float(log.x[k, i, S.THETA]), "theta_dot_rad_s": float(log.x[k, i, S.THETA_DOT]),
            "yaw_rate_rad_s": float(log.x[k, i, S.YAW_RATE]),
            "lyapunov": float(log.lyapunov[k, i]), "level": float(log.level[k, i])}


def trial_metrics(log: LoopLog, i: int, req: Requirements, *, torque_limit: float, torque_rate_limit: float
                  ) -> dict[str, float | None]:
    """The METRICS of trial i of ``log``."""
    T = log.dt
    mode = log.mode[:, i]
    theta = log.x[:, i, S.THETA]
    K = mode.shape[0]
    changes = np.flatnonzero(np.diff(mode.astype(int)) != 0) + 1
    t_changes = log.t[changes]
    dwell = np.diff(np.concatenate([[0.0], t_changes]))
    chatter = int(np.count_nonzero(dwell < req.min_dwell_s))
    handovers = np.flatnonzero(log.switched[:, i])
    in_bal = mode == Mode.BALANCE
    fell = bool(np.any((mode[:-1] == Mode.BALANCE) & (mode[1:] == Mode.FALLEN)))
    energy = float(np.sum(log.power[:, i]) * T)
    out = {"handover_time_s": None, "handover_count": int(handovers.size), "mode_switches": int(changes.size),
           "chatter_count": chatter, "max_abs_theta_2s_after_handover_rad": None, "fell_in_balance": int(fell),
           "command_jump_max_Nm": None, "torque_limit_Nm": float(torque_limit), "torque_rate_max_Nm_s": None,
           "torque_rate_limit_Nm_s": float(torque_rate_limit), "saturated_time_s": None, "settling_time_s": None,
           "slip_in_balance_s": float(np.count_nonzero(in_bal & log.slipping[:, i]) * T),
           "estimation_error_at_switch_rad": None, "energy_J": energy, "peak_abs_theta_after_switch_rad": None,
           "simulation_diverged": int(bool(log.diverged[-1, i]))}
    if handovers.size == 0:
        return out
    k = int(handovers[0])
    out["handover_time_s"] = float(log.t[k])
    u = log.command[:, i]
    prev = u[k - 1] if k > 0 else np.zeros(3)
    out["command_jump_max_Nm"] = float(np.max(np.abs(u[k, :2] - prev[:2])))
    kw = min(K, k + int(round(req.tilt_window_s / T)) + 1)
    out["max_abs_theta_2s_after_handover_rad"] = float(np.max(np.abs(theta[k:kw])))
    kr = min(K, k + int(round(req.torque_rate_window_s / T)) + 1)
    du = np.abs(np.diff(u[max(k - 1, 0):kr], axis=0)) / T
    out["torque_rate_max_Nm_s"] = float(np.max(du)) if du.size else 0.0
    sat = in_bal & np.any(np.abs(log.unclipped[:, i, :2]) > torque_limit * (1 + 1e-12), axis=1)
    out["saturated_time_s"] = float(np.count_nonzero(sat[k:]) * T)
    pushes = np.flatnonzero(log.pushed[:, i])
    kend = int(pushes[0]) if pushes.size else K
    seg = np.abs(theta[k:kend])
    if seg.size:
        out["peak_abs_theta_after_switch_rad"] = float(np.max(seg))
        outside = np.flatnonzero(seg >= req.settle_band_rad)
        if outside.size == 0:
            out["settling_time_s"] = 0.0
        elif outside[-1] < seg.size - 1:
            out["settling_time_s"] = float((outside[-1] + 1) * T)
    out["estimation_error_at_switch_rad"] = float(abs(log.x_bal_hat[k, i, 1] - theta[k]))
    return out
