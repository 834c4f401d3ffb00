"""Worst-case search beyond random sampling: falsification by differential evolution.

Random trials estimate how often a requirement fails; they rarely visit the
corners of the uncertainty box.  The falsifier instead *minimises* the margin
(verification/requirements.py) over

* every uncertain parameter of the campaign, searched in its quantile space
  u ∈ [0, 1] and mapped through the distribution's quantile function (so a
  normal is searched over ±truncate σ, a choice over its values), and
* the extra dimensions of ``[falsify.box]`` (absolute [low, high]), e.g. the
  rest pose or the push timed from the handover (``push.time_after_handover_s``);
  a box entry for an uncertain key replaces its distribution's range.

    minimise  f(x) = min_r m_r(sim(params(x)))   over x in the box      (or one requirement r)

with scipy.optimize.differential_evolution (Storn & Price 1997), seeded, with
the population evaluated as one batch (``vectorized=True``,
``updating='deferred'``), no gradient polish, and a hard budget of simulations:
``maxiter = budget // population − 1``.  Every evaluation uses the same noise
stream (spawn key ``falsify.noise_trial`` of the campaign's root seed: common
random numbers), so f is a deterministic function of x and a counterexample
replays exactly.

Each counterexample is stored as JSON by its explicit parameters and its noise
stream (:class:`Counterexample`); :func:`replay` runs it again through the trial
function, to check a fix or to keep it as a regression case.
"""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.optimize import differential_evolution

from plants.checks import InputError
from plants.vehicle import load_vehicle
from .campaign import Campaign, FalsifySettings, Fixed, TrialSpec, fingerprint, nominal_parameters, vehicle_error
from .requirements import margins as margins_of, min_margin
from .runner import resolve_trial_fn, trial_fn_name

__all__ = ["SearchDim", "search_space", "Counterexample", "FalsifyResult", "falsify",
           "save_counterexample", "load_counterexample", "replay"]


class SearchDim(NamedTuple):
    key: str
    low: float              #: bound of the search variable (u-space [0, 1] or absolute, SI)
    high: float
    quantile: bool          #: True: x is u of the key's distribution; False: x is the value itself


def search_space(campaign: Campaign) -> list[SearchDim]:
    """The dimensions searched, in sorted key order (fixed parameters are not searched)."""
    box = {k: (lo, hi) for k, lo, hi in campaign.falsify.box}
    dims = []
    for key in sorted(set(campaign.distributions) | set(box)):
        if key in box:
            dims.append(SearchDim(key, box[key][0], box[key][1], False))
        elif not isinstance(campaign.distributions[key], Fixed):
            dims.append(SearchDim(key, 0.0, 1.0, True))
    return dims


def _params(campaign, dims, x, nominal) -> dict[str, float]:
    """Explicit values of every uncertain and box key for search point ``x``."""
    out = {}
    dist = campaign.distributions
    for key, d in dist.items():
        if isinstance(d, Fixed):
            out[key] = d.value
    for dim, xi in zip(dims, x):
        if dim.quantile:
            d = dist[dim.key]
            # u ∈ [0, 1]; ppf(1) of a choice is its last value, of a normal the +truncate σ edge
            out[dim.key] = d.ppf(min(max(float(xi), 0.0), 1.0), nominal.get(dim.key))
        else:
            out[dim.key] = float(xi)
    return out


@dataclass(frozen=True)
class Counterexample:
    """One searched case, replayable: explicit parameters + the noise stream (root_seed, trial)."""
    campaign: str                       #: campaign name
    campaign_file: str
    vehicle: str
    controller: str
    root_seed: int
    trial: int                          #: spawn key of the noise stream
    params: dict                        #: parameter path -> value (SI)
    margins: dict                       #: requirement -> margin when found
    min_margin: float                   #: the objective (dimensionless)
    requirement: str | None             #: what was minimised (None = the smallest of all)
    violates: bool                      #: min_margin < 0
    evaluations: int                    #: simulations the search had used when it stopped
    fingerprint: str                    #: campaign fingerprint when found
    trial_fn: str = ""
    found_by: str = "differential_evolution"

    def spec(self) -> TrialSpec:
        return TrialSpec(index=self.trial, root_seed=self.root_seed, params=dict(self.params))


class FalsifyResult(NamedTuple):
    worst: Counterexample               #: the smallest margin found (a counterexample if violates)
    counterexamples: tuple[Counterexample, ...]   #: distinct violating cases, worst first (≤ keep)
    evaluations: int                    #: search points evaluated (simulated, plus the `invalid` ones)
    budget: int
    generations: int
    dims: tuple[str, ...]
    history: np.ndarray                 #: best objective after each generation
    invalid: int = 0                    #: search points that give no valid vehicle (not simulated, margin +1)


def falsify(campaign: Campaign, trial_fn, *, settings: FalsifySettings | None = None,
            nominal: dict | None = None, progress=None) -> FalsifyResult:
    """Search the campaign's box for the smallest margin (module docstring).

    ``progress``: optional callable ``progress(generation, simulations, best_margin)`` after each
    generation (the CLI prints a line; the search itself does not depend on it).
    """
    if settings is not None:
        campaign = _with_falsify(campaign, settings)
    s = campaign.falsify
    fn = resolve_trial_fn(trial_fn)
    nominal = nominal_parameters(campaign) if nominal is None else nominal
    dims = search_space(campaign)
    d = len(dims)
    if d == 0:
        raise InputError(f"{campaign.source}: nothing to search: no uncertain parameter and no [falsify.box]")
    pop = max(5, s.popsize * d)   # scipy's population size
    if s.budget < 2 * pop:
        raise InputError(f"{campaign.source}: falsify.budget = {s.budget}: must be >= {2 * pop} "
                         f"(two generations of {pop} = popsize {s.popsize} x {d} dimensions)")
    maxiter = s.budget // pop - 1
    xs = np.empty((s.budget, d))
    fs = np.empty(s.budget)
    cases: list[dict] = [None] * s.budget
    count = 0
    invalid = 0
    history = []
    base = load_vehicle(campaign.vehicle)

    def objective(xt):
        nonlocal count, invalid
        x = np.atleast_2d(np.asarray(xt).T)          # (S, d)
        if count + len(x) > s.budget:
            raise RuntimeError("falsifier exceeded its budget (scipy called more often than planned)")
        params = [_params(campaign, dims, xi, nominal) for xi in x]
        out = np.ones(len(x))
        marg = [{} for _ in x]
        # A point of the box that gives no rigid body (e.g. inertias violating the triangle inequality)
        # is not simulated: it keeps the largest margin, +1, so the search moves away from it.
        good = [i for i, p in enumerate(params) if vehicle_error(base, p) is None]
        invalid += len(x) - len(good)
        for a in range(0, len(good), campaign.batch):
            idx = good[a:a + campaign.batch]
            specs = [TrialSpec(index=s.noise_trial, root_seed=campaign.seed, params=params[i]) for i in idx]
            for i, res in zip(idx, _run(fn, campaign, specs)):
                marg[i] = margins_of(res.metrics, campaign.requirements)
                out[i] = min_margin(marg[i], None if s.requirement is None else (s.requirement,))
        for i in range(len(x)):
            xs[count], fs[count], cases[count] = x[i], out[i], {"params": params[i], "margins": marg[i]}
            count += 1
        return out

    def callback(intermediate_result):
        history.append(float(intermediate_result.fun))
        if progress is not None:
            progress(len(history), count, float(np.min(fs[:count])))

    res = differential_evolution(
        objective, [(dm.low, dm.high) for dm in dims], popsize=s.popsize, maxiter=maxiter, tol=0.0, atol=0.0,
        polish=False, vectorized=True, updating="deferred", rng=np.random.default_rng(s.seed), callback=callback,
        init="latinhypercube")
    del res   # the record of every evaluation below is the ground truth (includes the best)

    fp = fingerprint(campaign, trial_fn_name(trial_fn))

    def make(i):
        return Counterexample(
            campaign=campaign.name, campaign_file=campaign.source, vehicle=campaign.vehicle,
            controller=campaign.controller.value, root_seed=campaign.seed, trial=s.noise_trial,
            params=cases[i]["params"], margins=cases[i]["margins"], min_margin=float(fs[i]),
            requirement=s.requirement, violates=bool(fs[i] < 0), evaluations=count, fingerprint=fp,
            trial_fn=trial_fn_name(trial_fn))

    order = np.argsort(fs[:count], kind="stable")
    worst = make(int(order[0]))
    # distinct violating cases: at least 0.05 apart in the unit box
    span = np.array([dm.high - dm.low for dm in dims])
    lows = np.array([dm.low for dm in dims])
    unit = (xs[:count] - lows) / span
    chosen: list[int] = []
    for i in order:
        if fs[i] >= 0 or len(chosen) >= s.keep:
            break
        if all(np.max(np.abs(unit[i] - unit[j])) > 0.05 for j in chosen):
            chosen.append(int(i))
    return FalsifyResult(worst=worst, counterexamples=tuple(make(i) for i in chosen), evaluations=count,
                         budget=s.budget, generations=len(history), dims=tuple(dm.key for dm in dims),
                         history=np.array(history), invalid=invalid)



def _with_falsify(campaign, settings):
    import dataclasses
    return dataclasses.replace(campaign, falsify=settings)


def _run(fn, campaign, specs):
    results = list(fn(campaign, specs))
    if len(results) != len(specs):
        raise RuntimeError(f"{trial_fn_name(fn)}: returned {len(results)} results for {len(specs)} trials")
    return results


def save_counterexample(cx: Counterexample, path) -> Path:
    """Write ``cx`` as JSON (atomically: temp file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(asdict(cx), f, indent=2, sort_keys=True, allow_nan=True)
        f.write("\n")
    os.chmod(tmp, 0o644)   # mkstemp makes it private; a report is for reading
    os.replace(tmp, path)
    return path


def load_counterexample(path) -> Counterexample:
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        return Counterexample(**data)
    except (OSError, json.JSONDecodeError, TypeError) as exc:
        raise InputError(f"{path}: not a counterexample file: {exc}") from None


class Replay(NamedTuple):
    margins: dict               #: requirement -> margin now
    min_margin: float           #: over the counterexample's requirement (or all)
    same_campaign: bool         #: the campaign's fingerprint equals the one it was found with


def replay(cx: Counterexample, campaign: Campaign, trial_fn) -> Replay:
    """Run counterexample ``cx`` again through ``trial_fn`` with ``campaign``'s requirements."""
    fn = resolve_trial_fn(trial_fn)
    (res,) = _run(fn, campaign, [cx.spec()])
    m = margins_of(res.metrics, campaign.requirements)
    return Replay(margins=m, min_margin=min_margin(m, None if cx.requirement is None else (cx.requirement,)),
                  same_campaign=fingerprint(campaign, trial_fn_name(trial_fn)) == cx.fingerprint)
