"""Pass-rate statistics for Monte Carlo campaigns: exact binomial bounds and trial counts.

A campaign of n independent trials with k failures estimates the failure
probability p.  The claim a campaign makes is one-sided: "p is below the target
at confidence c".  The exact (Clopper–Pearson) one-sided upper bound is the p
at which seeing k or fewer failures has probability 1 − c:

    P[K ≤ k | n, p_U] = 1 − c   ⇔   p_U = B⁻¹(c; k + 1, n − k)      (k < n),  p_U = 1 (k = n)

with B⁻¹ the quantile of the Beta distribution (Clopper & Pearson, Biometrika
26, 1934).  It is conservative: its coverage is at least c for every p.  With
k = 0 it reduces to p_U = 1 − (1 − c)^(1/n), so claiming p < 5 % at 95 %
needs n = 59 failure-free trials ("rule of three": p_U ≈ 3/n).

The Wilson score interval (Wilson, JASA 22, 1927) is reported beside it as
a less conservative two-sided estimate:

    centre = (k + z²/2) / (n + z²),   half = z √(k(n−k)/n + z²/4) / (n + z²),   z = Φ⁻¹(1 − (1−c)/2)

:func:`trials_needed` inverts the one-sided bound: the smallest n for which
``k_allowed`` failures still give p_U ≤ target (59 / 299 / 2,995 trials for
5 % / 1 % / 0.1 % with zero failures at 95 %).
"""
from __future__ import annotations

import math
from typing import NamedTuple

from scipy import special, stats

from plants.checks import InputError

__all__ = [
    "clopper_pearson_upper", "clopper_pearson_interval", "wilson_interval",
    "trials_needed", "PassRate", "pass_rate",
]


def _check_counts(k, n):
    if isinstance(k, bool) or isinstance(n, bool) or int(k) != k or int(n) != n:
        raise InputError(f"failures k = {k!r}, trials n = {n!r}: must be integers")
    k, n = int(k), int(n)
    if n < 1:
        raise InputError(f"trials n = {n}: must be >= 1")
    if not 0 <= k <= n:
        raise InputError(f"failures k = {k}: must lie in [0, n = {n}]")
    return k, n


def _check_level(c, name="confidence"):
    c = float(c)
    if not 0.0 < c < 1.0:
        raise InputError(f"{name} = {c!r}: must lie in (0, 1)")
    return c


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """Exact one-sided upper confidence bound on the failure probability (dimensionless)."""
    k, n = _check_counts(k, n)
    c = _check_level(confidence)
    if k == n:
        return 1.0
    # p_U = B⁻¹(c; k + 1, n − k)
    return float(special.betaincinv(k + 1, n - k, c))


def clopper_pearson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Exact two-sided (equal-tailed) interval on the failure probability."""
    k, n = _check_counts(k, n)
    a = 1.0 - _check_level(confidence)
    # p_L = B⁻¹(α/2; k, n − k + 1),  p_U = B⁻¹(1 − α/2; k + 1, n − k)
    lo = 0.0 if k == 0 else float(special.betaincinv(k, n - k + 1, a / 2))
    hi = 1.0 if k == n else float(special.betaincinv(k + 1, n - k, 1 - a / 2))
    return lo, hi


def wilson_interval(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided Wilson score interval on the failure probability (no continuity correction)."""
    k, n = _check_counts(k, n)
    c = _check_level(confidence)
    # z = Φ⁻¹(1 − (1 − c)/2)
    z = float(stats.norm.ppf(1 - (1 - c) / 2))
    # centre = (k + z²/2)/(n + z²),  half = z √(k(n−k)/n + z²/4)/(n + z²)
    centre = (k + z * z / 2) / (n + z * z)
    half = z * math.sqrt(k * (n - k) / n + z * z / 4) / (n + z * z)
    return max(0.0, centre - half), min(1.0, centre + half)


def trials_needed(target: float, *, confidence: float = 0.95, allowed_failures: int = 0) -> int:
    """Smallest n with ``clopper_pearson_upper(allowed_failures, n, confidence) <= target``.

    ``target`` is the failure rate to claim (dimensionless, e.g. 0.01).  The bound
    falls monotonically with n, so a bracket-and-bisect search is exact.
    """
    p = _check_level(target, "target failure rate")
    c = _check_level(confidence)
    if isinstance(allowed_failures, bool) or int(allowed_failures) != allowed_failures or allowed_failures < 0:
        raise InputError(f"allowed_failures = {allowed_failures!r}: must be an integer >= 0")
    k = int(allowed_failures)

    def ok(n):
        return n > k and special.betaincinv(k + 1, n - k, c) <= p

    lo, hi = k, max(k + 1, 2 * k + 2)
    while not ok(hi):
        lo, hi = hi, 2 * hi
    # invariant: not ok(lo), ok(hi)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid
    return hi


class PassRate(NamedTuple):
    """The headline statistics of a campaign (all rates dimensionless, in [0, 1])."""
    trials: int
    failures: int
    pass_rate: float
    failure_rate: float
    failure_rate_upper: float            #: one-sided Clopper–Pearson bound at ``confidence``
    failure_rate_upper_95: float         #: the same at 95 %
    wilson: tuple[float, float]          #: two-sided Wilson interval on the failure rate at ``confidence``
    confidence: float
    target: float
    holds: bool                          #: failure_rate_upper <= target
    trials_needed: int                   #: trials needed, with this many failures allowed, to claim the target


def pass_rate(failures: int, trials: int, *, target: float = 0.05, confidence: float = 0.95) -> PassRate:
    """Summarise ``failures`` out of ``trials`` against a target failure rate."""
    k, n = _check_counts(failures, trials)
    up = clopper_pearson_upper(k, n, confidence)
    return PassRate(
        trials=n, failures=k, pass_rate=(n - k) / n, failure_rate=k / n,
        failure_rate_upper=up, failure_rate_upper_95=clopper_pearson_upper(k, n, 0.95),
        wilson=wilson_interval(k, n, confidence), confidence=float(confidence), target=float(target),
        holds=bool(up <= target),
        trials_needed=trials_needed(target, confidence=confidence, allowed_failures=k),
    )
