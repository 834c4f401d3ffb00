"""Campaign statistics against scipy.stats (independent implementations) and closed forms."""
import math

import numpy as np
import pytest
from scipy import stats as ss

from plants.checks import InputError
from verification.stats import (clopper_pearson_interval, clopper_pearson_upper, pass_rate, trials_needed,
                                wilson_interval)

CASES = [(0, 1), (0, 10), (0, 59), (1, 59), (3, 50), (7, 300), (20, 2995), (49, 50), (10, 10), (1, 1000)]


@pytest.mark.parametrize("k,n", CASES)
def test_clopper_pearson_upper_matches_scipy(k, n):
    up = clopper_pearson_upper(k, n, 0.95)
    expect = 1.0 if k == n else ss.beta.ppf(0.95, k + 1, n - k)
    assert up == pytest.approx(expect, rel=1e-10, abs=1e-14)
    # the one-sided 95 % bound is the upper end of the two-sided 90 % exact interval
    assert up == pytest.approx(ss.binomtest(k, n).proportion_ci(confidence_level=0.90, method="exact").high,
                               rel=1e-9, abs=1e-14)


@pytest.mark.parametrize("k,n", CASES)
@pytest.mark.parametrize("conf", [0.9, 0.95, 0.99])
def test_two_sided_intervals_match_scipy(k, n, conf):
    ci = ss.binomtest(k, n).proportion_ci(confidence_level=conf, method="exact")
    assert clopper_pearson_interval(k, n, conf) == pytest.approx((ci.low, ci.high), rel=1e-9, abs=1e-14)
    wi = ss.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
    assert wilson_interval(k, n, conf) == pytest.approx((wi.low, wi.high), rel=1e-9, abs=1e-14)


def test_zero_failure_closed_form():
    for n in (1, 7, 59, 300):
        assert clopper_pearson_upper(0, n, 0.95) == pytest.approx(1 - 0.05 ** (1 / n), rel=1e-12)


def test_trials_needed_known_values():
    assert trials_needed(0.05) == 59
    assert trials_needed(0.01) == 299
    assert trials_needed(0.001) == 2995


@pytest.mark.parametrize("k", [0, 1, 2, 5, 9])
@pytest.mark.parametrize("target", [0.05, 0.01])
def test_trials_needed_is_the_smallest(k, target):
    n = trials_needed(target, confidence=0.95, allowed_failures=k)
    assert ss.beta.ppf(0.95, k + 1, n - k) <= target
    assert n - 1 <= k or ss.beta.ppf(0.95, k + 1, n - 1 - k) > target


def test_clopper_pearson_coverage():
    # Exact bound: P[p <= p_U(K)] >= 95 % for every p; checked by simulation at a few p.
    rng = np.random.default_rng(4)
    n = 60
    for p in (0.01, 0.05, 0.2):
        ks = rng.binomial(n, p, size=4000)
        ups = np.array([clopper_pearson_upper(int(k), n) for k in range(n + 1)])[ks]
        assert np.mean(ups >= p) >= 0.95 - 3 * math.sqrt(0.95 * 0.05 / 4000)


def test_pass_rate_summary():
    s = pass_rate(0, 60)
    assert s.holds and s.failure_rate_upper < 0.05 and s.pass_rate == 1.0 and s.trials_needed == 59
    s = pass_rate(2, 60, target=0.05)
    assert not s.holds and s.failures == 2 and s.trials_needed == trials_needed(0.05, allowed_failures=2)
    assert s.failure_rate_upper == pytest.approx(ss.beta.ppf(0.95, 3, 58))


@pytest.mark.parametrize("args", [(-1, 10), (11, 10), (0, 0), (1.5, 10), (True, 10)])
def test_bad_counts(args):
    with pytest.raises(InputError):
        clopper_pearson_upper(*args)


def test_bad_levels():
    with pytest.raises(InputError, match="confidence"):
        clopper_pearson_upper(0, 10, 1.0)
    with pytest.raises(InputError, match="target"):
        trials_needed(0.0)
    with pytest.raises(InputError, match="allowed_failures"):
        trials_needed(0.05, allowed_failures=-1)
