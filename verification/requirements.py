"""Per-trial requirements of a tilt-up-and-balance campaign, each as a quantitative margin.

A closed-loop trial reports *metrics* (``METRICS``, SI units, ``None`` when not
applicable, e.g. no handover happened).  Each requirement turns them into a
dimensionless margin m ∈ [−1, 1]:

* m > 0 met, m < 0 violated, m = 0 exactly on the threshold (counts as met);
* continuous requirements are normalised by their threshold, m = (limit − value)/limit,
  so the worst-case search (verification/falsify.py) has a slope to follow;
* the outright failures ("never handed over", "fell in BALANCE", a metric that
  should exist but is missing or non-finite) are m = −1, and continuous margins
  are clipped at −1 so that nothing is worse than an outright failure;
* a requirement that does not apply (everything judged after the handover, when
  there was none) has margin ``None``; the trial then already fails
  ``handover_within``.

A trial passes when every applicable margin is ≥ 0.

=====================  ==========================================================================
requirement            margin
=====================  ==========================================================================
handover_within        (T − t_h)/T;  −1 if never handed over
tilt_bound             (θ_max − max|θ| over tilt_window_s after the handover)/θ_max;  −1 if it fell
command_jump           (f·τ_max − largest per-motor command jump at the switch)/(f·τ_max), f = 0.1
torque_rate            (rate limit − max|du/dt| over torque_rate_window_s after the switch)/limit
saturation             (saturation_max_s − time the *unclipped* command exceeds the limit)/saturation_max_s
single_handover        +1 when exactly one handover and no chatter, else −min(1, defects/4) with
                       defects = |handovers − 1| + switches with dwell below min_dwell_s
settling               (settle_within_s − time after the handover until |θ| stays below
                       settle_band_rad)/settle_within_s;  −1 if it never settles
no_slip                (slip_max_s − time slipping in BALANCE)/slip_max_s
estimation_error       (estimation_error_max_rad − |θ̂ − θ| at the switch)/estimation_error_max_rad
simulation_valid       +1 when the simulation stayed finite, −1 when it blew up (never a silent pass)
=====================  ==========================================================================

The windows and bands (``tilt_window_s``, ``torque_rate_window_s``,
``settle_band_rad``, ``min_dwell_s``) are applied by the simulation when it
computes the metrics: it reads them from ``campaign.requirements``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Callable, Mapping, NamedTuple

from plants.checks import InputError

__all__ = ["METRICS", "Requirements", "Requirement", "REQUIREMENTS", "REQUIREMENT_NAMES",
           "margins", "trial_passed", "check_metrics"]

#: Metric keys every trial function must report (value ``None`` when not applicable), SI units.
METRICS = {
    "handover_time_s": "s, time from start to the handover (None if never)",
    "handover_count": "number of handovers to BALANCE",
    "mode_switches": "number of supervisor mode switches",
    "chatter_count": "switches with a dwell below requirements.min_dwell_s",
    "max_abs_theta_2s_after_handover_rad": "rad, max |θ| over tilt_window_s after the handover",
    "fell_in_balance": "0/1, fell while in BALANCE",
    "command_jump_max_Nm": "N m, largest per-motor command jump across the switch",
    "torque_limit_Nm": "N m, the wheel torque limit of that trial",
    "torque_rate_max_Nm_s": "N m/s, max |du/dt| over torque_rate_window_s after the switch",
    "torque_rate_limit_Nm_s": "N m/s, the torque-rate limit",
    "saturated_time_s": "s, time the unclipped command is beyond the torque limit",
    "settling_time_s": "s, after the handover until |θ| stays below settle_band_rad (None if never)",
    "slip_in_balance_s": "s, time with wheel slip while in BALANCE",
    "estimation_error_at_switch_rad": "rad, |θ̂ − θ| at the switch",
    "energy_J": "J, electrical/mechanical energy used (reported, not judged)",
    "peak_abs_theta_after_switch_rad": "rad, peak |θ| after the switch (reported, not judged)",
    "simulation_diverged": "0/1, the trial's integration blew up (non-finite state): the run is invalid",
}


@dataclass(frozen=True)
class Requirements:
    """Thresholds of the per-trial requirements and the campaign's statistical claim."""
    handover_within_s: float = 6.0                     #: s, T: the handover must happen by then
    tilt_bound_rad: float = math.radians(10.0)         #: rad, |θ| bound after the handover (10°)
    tilt_window_s: float = 2.0                         #: s, how long after the handover |θ| is judged
    command_jump_fraction: float = 0.10                #: jump at the switch ≤ this × wheel torque limit
    torque_rate_window_s: float = 0.2                  #: s, window after the switch for the rate limit
    saturation_max_s: float = 0.1                      #: s, allowed time with the unclipped command saturated
    min_dwell_s: float = 0.5                           #: s, a mode switch after a shorter dwell is chatter
    settle_band_rad: float = math.radians(2.0)         #: rad, settling band (2°)
    settle_within_s: float = 1.0                       #: s, settle into the band within this after the handover
    slip_max_s: float = 0.01                           #: s, allowed slip time in BALANCE (5 control periods at 500 Hz)
    estimation_error_max_rad: float = math.radians(1.0)  #: rad, |θ̂ − θ| bound at the switch (1°)
    target_failure_rate: float = 0.05                  #: claim: failure probability below this (dimensionless)
    confidence: float = 0.95                           #: at this one-sided confidence (Clopper–Pearson)

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"requirements.{f.name} = {v!r}: must be a finite number")
            if not v > 0:
                raise InputError(f"requirements.{f.name} = {v!r}: must be > 0")
            object.__setattr__(self, f.name, float(v))
        for name in ("command_jump_fraction", "target_failure_rate", "confidence"):
            v = getattr(self, name)
            if not v < 1:
                raise InputError(f"requirements.{name} = {v!r}: must lie in (0, 1)")


class Requirement(NamedTuple):
    """One requirement: a stable name, a one-line statement and its margin function."""
    name: str
    statement: Callable[[Requirements], str]
    margin: Callable[[Mapping[str, float | None], Requirements], float | None]


def _num(m, key):
    """A finite float, or None when absent/None/non-finite."""
    v = m.get(key)
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _ratio(limit, value):
    # m = (limit − value)/limit, clipped to [−1, 1]; a missing value is an outright failure
    if value is None:
        return -1.0
    return max(-1.0, min(1.0, (limit - value) / limit))


def _handed_over(m) -> bool:
    return _num(m, "handover_time_s") is not None


def _m_handover(m, r):
    t = _num(m, "handover_time_s")
    return _ratio(r.handover_within_s, t)


def _m_tilt(m, r):
    if not _handed_over(m):
        return None
    fell = _num(m, "fell_in_balance")
    if fell is None or fell != 0:
        return -1.0
    return _ratio(r.tilt_bound_rad, _num(m, "max_abs_theta_2s_after_handover_rad"))


def _m_jump(m, r):
    if not _handed_over(m):
        return None
    lim = _num(m, "torque_limit_Nm")
    if lim is None or lim <= 0:
        return -1.0
    return _ratio(r.command_jump_fraction * lim, _num(m, "command_jump_max_Nm"))


def _m_rate(m, r):
    if not _handed_over(m):
        return None
    lim = _num(m, "torque_rate_limit_Nm_s")
    if lim is None or lim <= 0:
        return -1.0
    return _ratio(lim, _num(m, "torque_rate_max_Nm_s"))


def _m_saturation(m, r):
    return _ratio(r.saturation_max_s, _num(m, "saturated_time_s"))


def _m_single(m, r):
    hc, ch = _num(m, "handover_count"), _num(m, "chatter_count")
    if hc is None or ch is None:
        return -1.0
    defects = abs(hc - 1) + ch
    return 1.0 if defects == 0 else -min(1.0, defects / 4.0)


def _m_settling(m, r):
    if not _handed_over(m):
        return None
    return _ratio(r.settle_within_s, _num(m, "settling_time_s"))


def _m_slip(m, r):
    if not _handed_over(m):
        return None
    return _ratio(r.slip_max_s, _num(m, "slip_in_balance_s"))


def _m_valid(m, r):
    v = _num(m, "simulation_diverged")
    return -1.0 if v is None or v > 0 else 1.0


def _m_estimation(m, r):
    if not _handed_over(m):
        return None
    return _ratio(r.estimation_error_max_rad, _num(m, "estimation_error_at_switch_rad"))


REQUIREMENTS: tuple[Requirement, ...] = (
    Requirement("handover_within", lambda r: f"handover to BALANCE within {r.handover_within_s:g} s", _m_handover),
    Requirement("tilt_bound", lambda r: f"|θ| < {math.degrees(r.tilt_bound_rad):g}° for {r.tilt_window_s:g} s after "
                "the handover and never falls in BALANCE", _m_tilt),
    Requirement("command_jump", lambda r: f"command jump at the switch ≤ {100 * r.command_jump_fraction:g} % "
                "of the wheel torque limit", _m_jump),
    Requirement("torque_rate", lambda r: f"torque rate within its limit for {1000 * r.torque_rate_window_s:g} ms "
                "after the switch", _m_rate),
    Requirement("saturation", lambda r: f"unclipped command saturated ≤ {1000 * r.saturation_max_s:g} ms", _m_saturation),
    Requirement("single_handover", lambda r: f"exactly one handover, no switch after a dwell < {r.min_dwell_s:g} s",
                _m_single),
    Requirement("settling", lambda r: f"settled within {math.degrees(r.settle_band_rad):g}° within "
                f"{r.settle_within_s:g} s of the handover", _m_settling),
    Requirement("no_slip", lambda r: f"wheel slip in BALANCE ≤ {1000 * r.slip_max_s:g} ms", _m_slip),
    Requirement("estimation_error", lambda r: f"|θ̂ − θ| at the switch < {math.degrees(r.estimation_error_max_rad):g}°",
                _m_estimation),
    Requirement("simulation_valid", lambda r: "the trial's simulation stayed finite (a blown-up run fails)", _m_valid),
)
REQUIREMENT_NAMES = tuple(q.name for q in REQUIREMENTS)


def check_metrics(metrics: Mapping, where: str = "trial") -> None:
    """Raise ``ValueError`` unless ``metrics`` has every key of :data:`METRICS` with a number or None."""
    missing = [k for k in METRICS if k not in metrics]
    if missing:
        raise ValueError(f"{where}: metrics lack {', '.join(missing)}")
    for k, v in metrics.items():
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
            try:
                float(v)
            except (TypeError, ValueError):
                raise ValueError(f"{where}: metric {k} = {v!r}: must be a number or None") from None


def margins(metrics: Mapping[str, float | None], requirements: Requirements) -> dict[str, float | None]:
    """Margin of every requirement (dimensionless, in [−1, 1], None = not applicable)."""
    return {q.name: q.margin(metrics, requirements) for q in REQUIREMENTS}


def trial_passed(m: Mapping[str, float | None]) -> bool:
    """A trial passes when every applicable margin is ≥ 0."""
    return all(v is None or v >= 0 for v in m.values())


def min_margin(m: Mapping[str, float | None], names=None) -> float:
    """Smallest applicable margin (over ``names``, default all); +1 when none applies."""
    vals = [v for k, v in m.items() if v is not None and (names is None or k in names)]
    return min(vals) if vals else 1.0
