"""Campaign files: what a Monte Carlo verification run simulates, and how each trial is seeded.

A campaign (TOML) names the vehicle (preset or path), the controller (``lqr`` or
``mpc``), the uncertainty distributions, the number of trials, the root seed and
the requirements (verification/requirements.py)::

    name = "quick"
    vehicle = "reference"
    controller = "lqr"
    trials = 60
    seed = 20261213
    batch = 30            # trials simulated together in one batched call
    duration = 12.0       # s per trial
    [uncertainty]         # key = dotted parameter path; value = distribution table
    "chassis.mass" = { dist = "normal", rel_sigma = 0.05 }
    "chassis.com[2]" = { dist = "uniform", rel_halfwidth = 0.05 }
    "ground.friction" = { dist = "uniform", low = 0.6, high = 1.0 }
    "control.delay_samples" = { dist = "choice", values = [0, 1] }
    "push.impulse" = { dist = "uniform", low = 0.0, high = 0.3 }   # N s, during BALANCE
    [requirements]        # thresholds, see verification/requirements.py
    handover_within_s = 6.0
    [falsify]             # worst-case search, see verification/falsify.py
    budget = 200
    [falsify.box]         # extra search dimensions (or overrides), absolute bounds
    "push.time_after_handover_s" = [0.0, 2.0]
    [simulation]          # free options passed through to the trial function

Parameter paths.  A path whose first part is a vehicle section (chassis,
flywheel, wheels, motors, ground, imu, encoders, control) or ``gravity`` and
that names a numeric field of :class:`plants.vehicle.Vehicle` is a vehicle
parameter; ``name[i]`` picks element i of a vector field.  Otherwise the path
must be a simulation knob (:data:`KNOB_NAMES`, or under a head in
:data:`KNOB_HEADS`: push.*, rest_pose.*, imu_bias.*, motor.*), which the
simulation reads by name.  ``rel_*`` spreads are relative to the nominal value:
the vehicle's value, or :data:`KNOB_NOMINALS` for knobs.

Distributions (every one is drawn from exactly one uniform u ∈ [0, 1) mapped
through its quantile function, so a search in u-space covers the same box):

* ``normal``: ``sigma`` or ``rel_sigma`` (σ = rel_sigma·|nominal|), optional
  ``mean`` (default nominal), truncated at ±``truncate``·σ (default 3):
  x = mean + σ Φ⁻¹(Φ(−k) + u (Φ(k) − Φ(−k)));
* ``uniform``: ``low``/``high`` or ``rel_halfwidth`` (nominal·(1 ± h)):
  x = low + u (high − low);
* ``choice``: ``values`` (equally likely): x = values[⌊u n⌋];
* ``fixed``: ``value`` (u is drawn and ignored, so the streams of the other keys
  do not shift when a parameter is fixed).

Seeding.  Trial i of a campaign with root seed s draws from
``Generator(PCG64(SeedSequence(s, spawn_key=(i,))))``, identical to
``SeedSequence(s).spawn(n)[i]``: independent streams whose values do not depend
on the number of trials, on the worker that runs them or on the order.  The
simulation draws the parameters first (:func:`sample_parameters`, one uniform
per key in sorted key order), then its noise, from that one generator;
:func:`draw_trial` does the first part and applies explicit overrides.

Every validation error is an :class:`CampaignError` naming the file, the field
and the value.
"""
from __future__ import annotations

import enum
import hashlib
import json
import math
import re
import shlex
import tomllib
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import ClassVar, Mapping

import numpy as np
from scipy import special

from plants.checks import InputError
from plants.vehicle import PRESETS, Vehicle, VehicleError, load_vehicle, to_dict as vehicle_to_dict
from .requirements import REQUIREMENT_NAMES, Requirements

__all__ = [
    "CampaignError", "Controller", "Normal", "Uniform", "Choice", "Fixed", "Distribution",
    "FalsifySettings", "Campaign", "TrialSpec", "TrialResult", "load_campaign", "parse_campaign",
    "builtin_campaign_path", "BUILTIN_CAMPAIGNS", "DEFAULT_TRIAL_FN", "sample_parameters", "draw_trial",
    "nominal_parameters", "apply_parameters", "fingerprint", "replay_command",
    "KNOB_HEADS", "KNOB_NAMES", "KNOB_NOMINALS", "VEHICLE_HEADS",
]

BUILTIN_CAMPAIGNS = ("quick", "default")
#: The closed-loop trial function used when a campaign names none (``trial_fn``): "module:function".
DEFAULT_TRIAL_FN = "verification.trial:simulate_trials"
VEHICLE_HEADS = ("gravity", "chassis", "flywheel", "wheels", "motors", "ground", "imu", "encoders", "control")
#: Simulation knobs that are not Vehicle fields but live under a vehicle head.
KNOB_NAMES = ("control.delay_samples",)
#: Heads under which any knob name is accepted (read by the simulation by name).
KNOB_HEADS = ("push", "rest_pose", "imu_bias", "motor")
#: Nominal values of knobs, for ``rel_*`` spreads and ``normal`` without ``mean`` (SI units).
KNOB_NOMINALS = {
    "control.delay_samples": 0.0,          # control periods of extra delay
    "motor.torque_constant_scale": 1.0,    # factor on every motor torque constant
    "push.impulse": 0.0,                   # N s, horizontal impulse on the chassis during BALANCE
    "push.time_after_handover_s": 0.5,     # s, when the push is applied, from the handover
    "push.height": 0.11,                   # m, height of the push above O along body z
    "rest_pose.theta": math.pi / 2,        # rad, pitch at rest on the floor
    "rest_pose.yaw": 0.0,                  # rad
    "imu_bias.gyro_x": 0.0, "imu_bias.gyro_y": 0.0, "imu_bias.gyro_z": 0.0,   # rad/s
    "imu_bias.accel_x": 0.0, "imu_bias.accel_y": 0.0, "imu_bias.accel_z": 0.0,  # m/s²
}
_PATH = re.compile(r"^[a-z_][a-z0-9_]*(\.[a-z_][a-z0-9_]*)*(\[(\d+)\])?$")


class CampaignError(InputError):
    """A campaign file that cannot be used; the message names file, field and value."""


class Controller(enum.Enum):
    LQR = "lqr"
    MPC = "mpc"


def _fail(src, fld, value, why):
    raise CampaignError(f"{src}: {fld} = {value!r}: {why}")


def _number(src, fld, v, *, positive=False, nonneg=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(src, fld, v, "must be a number")
    if not math.isfinite(v):
        _fail(src, fld, v, "must be finite (no NaN or inf)")
    if positive and not v > 0:
        _fail(src, fld, v, "must be > 0")
    if nonneg and not v >= 0:
        _fail(src, fld, v, "must be >= 0")
    return float(v)


def _integer(src, fld, v, *, minimum=0):
    if isinstance(v, bool) or not isinstance(v, int):
        _fail(src, fld, v, "must be an integer")
    if v < minimum:
        _fail(src, fld, v, f"must be >= {minimum}")
    return int(v)


# --- distributions ------------------------------------------------------------------------

@dataclass(frozen=True)
class Normal:
    """Normal, truncated at ±truncate σ.  Give ``sigma`` (absolute) or ``rel_sigma`` (× |nominal|)."""
    sigma: float | None = None          #: same unit as the parameter
    rel_sigma: float | None = None      #: dimensionless
    mean: float | None = None           #: default: the nominal value
    truncate: float = 3.0               #: in σ, 0 < k ≤ 10
    dist: ClassVar[str] = "normal"

    def _ms(self, nominal):
        mean = nominal if self.mean is None else self.mean
        sigma = self.sigma if self.sigma is not None else self.rel_sigma * abs(nominal)
        return mean, sigma

    def ppf(self, u, nominal=None):
        mean, sigma = self._ms(nominal)
        k = self.truncate
        # x = mean + σ Φ⁻¹(Φ(−k) + u (Φ(k) − Φ(−k)))
        lo, hi = special.ndtr(-k), special.ndtr(k)
        return float(mean + sigma * special.ndtri(lo + u * (hi - lo)))

    def support(self, nominal=None):
        mean, sigma = self._ms(nominal)
        return mean - self.truncate * sigma, mean + self.truncate * sigma

    @property
    def needs_nominal(self):
        return self.mean is None or self.sigma is None

    def to_table(self):
        return {"dist": self.dist, **{k: getattr(self, k) for k in ("sigma", "rel_sigma", "mean", "truncate")
                                       if getattr(self, k) is not None}}


@dataclass(frozen=True)
class Uniform:
    """Uniform on [low, high], or on nominal·(1 ± rel_halfwidth)."""
    low: float | None = None
    high: float | None = None
    rel_halfwidth: float | None = None  #: dimensionless
    dist: ClassVar[str] = "uniform"

    def support(self, nominal=None):
        if self.rel_halfwidth is not None:
            h = self.rel_halfwidth * abs(nominal)
            return nominal - h, nominal + h
        return self.low, self.high

    def ppf(self, u, nominal=None):
        lo, hi = self.support(nominal)
        # x = low + u (high − low)
        return float(lo + u * (hi - lo))

    @property
    def needs_nominal(self):
        return self.rel_halfwidth is not None

    def to_table(self):
        return {"dist": self.dist, **{k: getattr(self, k) for k in ("low", "high", "rel_halfwidth")
                                       if getattr(self, k) is not None}}


@dataclass(frozen=True)
class Choice:
    """One of ``values``, equally likely."""
    values: tuple[float, ...] = ()
    dist: ClassVar[str] = "choice"

    def ppf(self, u, nominal=None):
        n = len(self.values)
        # x = values[⌊u n⌋]
        return float(self.values[min(int(u * n), n - 1)])

    def support(self, nominal=None):
        return min(self.values), max(self.values)

    needs_nominal = False

    def to_table(self):
        return {"dist": self.dist, "values": list(self.values)}


@dataclass(frozen=True)
class Fixed:
    """Always ``value``."""
    value: float = 0.0
    dist: ClassVar[str] = "fixed"

    def ppf(self, u, nominal=None):
        return float(self.value)

    def support(self, nominal=None):
        return self.value, self.value

    needs_nominal = False

    def to_table(self):
        return {"dist": self.dist, "value": self.value}


Distribution = Normal | Uniform | Choice | Fixed
_DISTS = {"normal": (Normal, {"sigma", "rel_sigma", "mean", "truncate"}),
          "uniform": (Uniform, {"low", "high", "rel_halfwidth"}),
          "choice": (Choice, {"values"}), "fixed": (Fixed, {"value"})}


def _parse_dist(src, key, table) -> Distribution:
    fld = f'uncertainty."{key}"'
    if not isinstance(table, dict):
        _fail(src, fld, table, 'must be a table such as { dist = "normal", rel_sigma = 0.05 }')
    kind = table.get("dist")
    if kind not in _DISTS:
        _fail(src, f"{fld}.dist", kind, f"must be one of {', '.join(_DISTS)}")
    cls, allowed = _DISTS[kind]
    for k in table:
        if k != "dist" and k not in allowed:
            _fail(src, f"{fld}.{k}", table[k], f"unknown key for dist = {kind!r} (expected {', '.join(sorted(allowed))})")
    kw = {}
    if kind == "choice":
        vals = table.get("values")
        if not isinstance(vals, list) or not vals:
            _fail(src, f"{fld}.values", vals, "must be a non-empty list of numbers")
        kw["values"] = tuple(_number(src, f"{fld}.values[{i}]", v) for i, v in enumerate(vals))
    elif kind == "fixed":
        if "value" not in table:
            _fail(src, f"{fld}.value", None, "missing")
        kw["value"] = _number(src, f"{fld}.value", table["value"])
    elif kind == "normal":
        if ("sigma" in table) == ("rel_sigma" in table):
            _fail(src, fld, table, "give exactly one of sigma, rel_sigma")
        for k in ("sigma", "rel_sigma"):
            if k in table:
                kw[k] = _number(src, f"{fld}.{k}", table[k], positive=True)
        if "mean" in table:
            kw["mean"] = _number(src, f"{fld}.mean", table["mean"])
        if "truncate" in table:
            kw["truncate"] = _number(src, f"{fld}.truncate", table["truncate"], positive=True)
            if kw["truncate"] > 10:
                _fail(src, f"{fld}.truncate", table["truncate"], "must be <= 10 (sigma)")
    else:  # uniform
        absolute = "low" in table or "high" in table
        if absolute == ("rel_halfwidth" in table):
            _fail(src, fld, table, "give low and high, or rel_halfwidth")
        if absolute:
            for k in ("low", "high"):
                if k not in table:
                    _fail(src, f"{fld}.{k}", None, "missing")
                kw[k] = _number(src, f"{fld}.{k}", table[k])
            if not kw["low"] < kw["high"]:
                _fail(src, f"{fld}.high", kw["high"], f"must exceed low = {kw['low']}")
        else:
            kw["rel_halfwidth"] = _number(src, f"{fld}.rel_halfwidth", table["rel_halfwidth"], positive=True)
    return cls(**kw)


# --- settings -----------------------------------------------------------------------------

@dataclass(frozen=True)
class FalsifySettings:
    """Worst-case search (verification/falsify.py).  ``budget = 0`` switches it off."""
    budget: int = 0                     #: simulations at most (the search stops before exceeding it)
    seed: int = 0                       #: seed of the optimiser's Generator
    popsize: int = 8                    #: population = popsize × search dimensions (scipy convention)
    requirement: str | None = None      #: minimise this requirement's margin; None = the smallest of all
    noise_trial: int = 0                #: spawn key of the noise stream shared by every evaluation
    keep: int = 5                       #: distinct failing cases stored as counterexamples, at most
    box: tuple[tuple[str, float, float], ...] = ()   #: extra or overriding dimensions, absolute [low, high]

    def __post_init__(self):
        for name in ("budget", "seed", "noise_trial"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise InputError(f"falsify.{name} = {v!r}: must be an integer >= 0")
        for name in ("popsize", "keep"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise InputError(f"falsify.{name} = {v!r}: must be an integer >= 1")
        if self.requirement is not None and self.requirement not in REQUIREMENT_NAMES:
            raise InputError(f"falsify.requirement = {self.requirement!r}: must be one of {', '.join(REQUIREMENT_NAMES)}")
        for key, lo, hi in self.box:
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InputError(f'falsify.box."{key}" = {[lo, hi]!r}: must be [low, high] with low < high')


@dataclass(frozen=True)
class Campaign:
    """A parsed, validated campaign.  ``uncertainty`` is sorted by key (the draw order)."""
    name: str
    vehicle: str                                        #: preset name or path
    controller: Controller
    trials: int                                         #: number of Monte Carlo trials
    seed: int                                           #: root seed (SeedSequence entropy)
    batch: int = 30                                     #: trials per batched simulation call
    duration: float = 12.0                              #: s, simulated time per trial
    uncertainty: tuple[tuple[str, Distribution], ...] = ()
    requirements: Requirements = field(default_factory=Requirements)
    falsify: FalsifySettings = field(default_factory=FalsifySettings)
    simulation: tuple[tuple[str, object], ...] = ()     #: free options for the trial function
    trial_fn: str | None = None                         #: "module:function"; None = the closed-loop default
    store_series: bool = True                           #: keep each trial's time series in the store
    source: str = "<memory>"                            #: the file it came from

    def __post_init__(self):
        src = self.source
        if not isinstance(self.name, str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            _fail(src, "name", self.name, "must be a non-empty name of letters, digits, _ . -")
        if not isinstance(self.controller, Controller):
            _fail(src, "controller", self.controller, "must be a Controller")
        _integer(src, "trials", self.trials, minimum=1)
        _integer(src, "seed", self.seed, minimum=0)
        _integer(src, "batch", self.batch, minimum=1)
        _number(src, "duration", self.duration, positive=True)
        keys = [k for k, _ in self.uncertainty]
        if keys != sorted(set(keys)):
            _fail(src, "uncertainty", keys, "keys must be unique and sorted")

    @property
    def distributions(self) -> dict[str, Distribution]:
        return dict(self.uncertainty)

    @property
    def options(self) -> dict[str, object]:
        """The ``[simulation]`` table."""
        return dict(self.simulation)

    def with_trials(self, trials: int) -> "Campaign":
        import dataclasses
        return dataclasses.replace(self, trials=trials)


@dataclass(frozen=True)
class TrialSpec:
    """Trial ``index`` of a campaign with root seed ``root_seed``.

    ``params`` (optional) are explicit parameter values that override the drawn
    ones (a replayed counterexample); the draws still happen, so the noise that
    follows is the same stream as in the original trial.
    """
    index: int
    root_seed: int
    params: tuple[tuple[str, float], ...] | None = None

    def __post_init__(self):
        for name in ("index", "root_seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise InputError(f"TrialSpec.{name} = {v!r}: must be an integer >= 0")
        if isinstance(self.params, dict):
            object.__setattr__(self, "params", tuple(sorted(self.params.items())))

    def rng(self) -> np.random.Generator:
        """A fresh Generator at the start of this trial's stream."""
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(self.root_seed), spawn_key=(int(self.index),))))


@dataclass(frozen=True)
class TrialResult:
    """What a trial function returns for one trial (SI units; see requirements.METRICS)."""
    index: int
    params: dict[str, float]
    metrics: dict[str, float | None]
    series: dict[str, np.ndarray] | None = None   #: 1-D arrays, "t" (s) first, all the same length


# --- parsing ------------------------------------------------------------------------------

_TOP = {"name", "vehicle", "controller", "trials", "seed", "batch", "duration", "uncertainty",
        "requirements", "falsify", "simulation", "trial_fn", "store_series"}


def _check_path(src, fld, key, vehicle: Vehicle | None):
    """Classify ``key``: ("vehicle", nominal) or ("knob", nominal or None)."""
    m = _PATH.match(key) if isinstance(key, str) else None
    if not m:
        _fail(src, fld, key, "not a parameter path (dotted lower-case names, optional [index])")
    base = key.split("[")[0]
    parts = base.split(".")
    head = parts[0]
    if base in KNOB_NAMES or (head in KNOB_HEADS and len(parts) > 1):
        if m.group(2):
            _fail(src, fld, key, "knobs take no [index]")
        return "knob", KNOB_NOMINALS.get(key)
    if head not in VEHICLE_HEADS:
        _fail(src, fld, key, f"unknown parameter (expected a vehicle field under {', '.join(VEHICLE_HEADS)}, "
              f"or a knob: {', '.join(KNOB_NAMES)}, {', '.join(h + '.*' for h in KNOB_HEADS)})")
    if vehicle is None:
        return "vehicle", None
    node = vehicle_to_dict(vehicle)
    for p in parts:
        if not isinstance(node, dict) or p not in node:
            _fail(src, fld, key, f"no such field of vehicle {vehicle.name!r}")
        node = node[p]
    if isinstance(node, list):
        if not m.group(2):
            _fail(src, fld, key, f"is a vector of {len(node)}: pick an element, e.g. {base}[0]")
        i = int(m.group(3))
        if i >= len(node):
            _fail(src, fld, key, f"index {i} out of range (vector of {len(node)})")
        node = node[i]
    elif m.group(2):
        _fail(src, fld, key, "is a scalar: drop the [index]")
    if isinstance(node, bool) or not isinstance(node, (int, float)):
        _fail(src, fld, key, "is not a numeric field")
    return "vehicle", float(node)


def parse_campaign(data: dict, source: str = "<memory>", *, check_vehicle: bool = True) -> Campaign:
    """Validate the TOML table of a campaign; raises :class:`CampaignError`."""
    src = source
    for k in data:
        if k not in _TOP:
            _fail(src, k, data[k], f"unknown key (expected one of {', '.join(sorted(_TOP))})")
    for k in ("name", "vehicle", "controller", "trials", "seed"):
        if k not in data:
            _fail(src, k, None, "missing")
    if not isinstance(data["vehicle"], str) or not data["vehicle"]:
        _fail(src, "vehicle", data["vehicle"], "must be a preset name or a path")
    vehicle = None
    vspec = data["vehicle"]
    if check_vehicle:
        # a relative vehicle path is taken relative to the campaign file
        if vspec not in PRESETS and source != "<memory>" and not Path(vspec).is_absolute():
            cand = Path(source).parent / vspec
            if cand.is_file():
                vspec = str(cand.resolve())
        try:
            vehicle = load_vehicle(vspec)
        except VehicleError as exc:
            _fail(src, "vehicle", data["vehicle"], f"cannot be loaded: {exc}")
    try:
        controller = Controller(data["controller"])
    except ValueError:
        _fail(src, "controller", data["controller"], f"must be one of {', '.join(c.value for c in Controller)}")
    kw = dict(name=data["name"], vehicle=vspec, controller=controller, source=src)
    if not isinstance(data["name"], str) or not re.fullmatch(r"[A-Za-z0-9_.-]+", data["name"]):
        _fail(src, "name", data["name"], "must be a non-empty name of letters, digits, _ . -")
    kw["trials"] = _integer(src, "trials", data["trials"], minimum=1)
    kw["seed"] = _integer(src, "seed", data["seed"], minimum=0)
    if "batch" in data:
        kw["batch"] = _integer(src, "batch", data["batch"], minimum=1)
    if "duration" in data:
        kw["duration"] = _number(src, "duration", data["duration"], positive=True)
    if "trial_fn" in data:
        tf = data["trial_fn"]
        if not isinstance(tf, str) or not re.fullmatch(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*", tf):
            _fail(src, "trial_fn", tf, 'must be "package.module:function"')
        kw["trial_fn"] = tf
    if "store_series" in data:
        if not isinstance(data["store_series"], bool):
            _fail(src, "store_series", data["store_series"], "must be true or false")
        kw["store_series"] = data["store_series"]

    unc = data.get("uncertainty", {})
    if not isinstance(unc, dict):
        _fail(src, "uncertainty", unc, "must be a table")
    items = []
    for key in sorted(unc):
        fld = f'uncertainty."{key}"'
        kind, nominal = _check_path(src, fld, key, vehicle)
        d = _parse_dist(src, key, unc[key])
        if d.needs_nominal and check_vehicle:
            if nominal is None:
                _fail(src, fld, unc[key], "knob has no nominal value: give absolute bounds (low/high, or sigma and mean)")
            if kind == "vehicle" and nominal == 0 and isinstance(d, (Normal, Uniform)) and \
                    (getattr(d, "rel_sigma", None) is not None or getattr(d, "rel_halfwidth", None) is not None):
                _fail(src, fld, unc[key], "relative spread of a nominal value 0 is no spread: give absolute bounds")
        items.append((key, d))
    kw["uncertainty"] = tuple(items)

    req = data.get("requirements", {})
    if not isinstance(req, dict):
        _fail(src, "requirements", req, "must be a table")
    names = {f.name for f in fields(Requirements)}
    for k in req:
        if k not in names:
            _fail(src, f"requirements.{k}", req[k], f"unknown key (expected one of {', '.join(sorted(names))})")
    try:
        kw["requirements"] = Requirements(**req)
    except InputError as exc:
        raise CampaignError(f"{src}: {exc}") from None

    fal = data.get("falsify", {})
    if not isinstance(fal, dict):
        _fail(src, "falsify", fal, "must be a table")
    fnames = {f.name for f in fields(FalsifySettings)}
    for k in fal:
        if k not in fnames:
            _fail(src, f"falsify.{k}", fal[k], f"unknown key (expected one of {', '.join(sorted(fnames))})")
    fkw = {k: v for k, v in fal.items() if k != "box"}
    if fkw.get("requirement") == "":
        fkw["requirement"] = None
    box = fal.get("box", {})
    if not isinstance(box, dict):
        _fail(src, "falsify.box", box, "must be a table of [low, high] pairs")
    boxes = []
    for key in sorted(box):
        fld = f'falsify.box."{key}"'
        _check_path(src, fld, key, vehicle)
        b = box[key]
        if not isinstance(b, list) or len(b) != 2:
            _fail(src, fld, b, "must be [low, high]")
        lo, hi = (_number(src, f"{fld}[{i}]", x) for i, x in enumerate(b))
        if not lo < hi:
            _fail(src, fld, b, "must have low < high")
        boxes.append((key, lo, hi))
    fkw["box"] = tuple(boxes)
    try:
        kw["falsify"] = FalsifySettings(**fkw)
    except (InputError, TypeError) as exc:
        raise CampaignError(f"{src}: {exc}") from None

    sim = data.get("simulation", {})
    if not isinstance(sim, dict):
        _fail(src, "simulation", sim, "must be a table")
    kw["simulation"] = tuple(sorted((k, tuple(v) if isinstance(v, list) else v) for k, v in sim.items()))
    return Campaign(**kw)


def builtin_campaign_path(name: str) -> Path:
    """Path of a built-in campaign (``quick``, ``default``)."""
    return Path(str(resources.files("verification").joinpath("campaigns", f"{name}.toml")))


def load_campaign(spec) -> Campaign:
    """Load a campaign from a built-in name, a path, or pass a :class:`Campaign` through."""
    if isinstance(spec, Campaign):
        return spec
    spec = str(spec)
    path = builtin_campaign_path(spec) if spec in BUILTIN_CAMPAIGNS else Path(spec)
    if not path.is_file():
        raise CampaignError(f"{spec}: no such campaign file (built-in: {', '.join(BUILTIN_CAMPAIGNS)})")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise CampaignError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise CampaignError(f"{path}: not a text file: {exc}") from None
    return parse_campaign(data, source=str(path.resolve()))


# --- sampling -----------------------------------------------------------------------------

def nominal_parameters(campaign: Campaign, vehicle: Vehicle | None = None) -> dict[str, float]:
    """Nominal value of every uncertain and box key: the vehicle's field or :data:`KNOB_NOMINALS`.

    Knobs without a nominal are left out (their distributions are absolute).
    """
    v = load_vehicle(campaign.vehicle) if vehicle is None else vehicle
    out = {}
    keys = [k for k, _ in campaign.uncertainty] + [k for k, _, _ in campaign.falsify.box]
    for key in keys:
        kind, nominal = _check_path(campaign.source, f'"{key}"', key, v)
        if nominal is not None:
            out[key] = nominal
    return out


def sample_parameters(campaign: Campaign, rng: np.random.Generator, nominal: Mapping[str, float]) -> dict[str, float]:
    """Draw one trial's parameters: one ``rng.random()`` per uncertain key, in sorted key order.

    Each uniform u is mapped through the key's quantile function (module docstring).
    """
    out = {}
    for key, d in campaign.uncertainty:
        u = rng.random()
        if d.needs_nominal and key not in nominal:
            raise CampaignError(f'{campaign.source}: uncertainty."{key}": no nominal value supplied for a relative spread')
        out[key] = d.ppf(u, nominal.get(key))
    return out


#: at most this many redraws of a trial's parameters in search of a physically valid vehicle
MAX_REDRAWS = 100
#: knob recording how many parameter sets of a trial were drawn and rejected (absent when none)
REDRAWS_KEY = "sampling.redraws"


class ImpossibleTrialError(InputError):
    """A trial's parameters give no valid vehicle (and redrawing cannot change that)."""


def draw_trial(campaign: Campaign, spec: TrialSpec, nominal: Mapping[str, float], vehicle: Vehicle | None = None):
    """``(params, rng)`` for one trial: drawn parameters with ``spec.params`` applied, and the
    generator positioned after the parameter draws, ready for the simulation's noise.

    With ``vehicle`` (the campaign's base vehicle) the draw is conditioned on a physically valid
    body: independent draws can give, e.g., principal inertias that violate the triangle
    inequality (I₀ ≤ I₁ + I₂), which no rigid body has.  Such a set is rejected and the whole set
    drawn again from the same stream (rejection sampling: the distributions become those
    conditioned on a valid vehicle), at most MAX_REDRAWS times; the count is recorded in the trial's
    parameters as ``sampling.redraws``.  A set made invalid by the explicit ``spec.params`` alone
    (a falsifier point, a replay) cannot be redrawn and raises :class:`ImpossibleTrialError`.
    """
    rng = spec.rng()
    explicit = {} if spec.params is None else {k: float(v) for k, v in spec.params}
    redraws = 0
    while True:
        params = sample_parameters(campaign, rng, nominal)
        params.update(explicit)
        if vehicle is None:
            return params, rng
        why = vehicle_error(vehicle, params)
        if why is None:
            break
        redraws += 1
        if redraws > MAX_REDRAWS or not set(campaign.distributions) - set(explicit):
            raise ImpossibleTrialError(f"{campaign.source}: trial {spec.index}: no physically valid vehicle "
                                       f"after {redraws} draw(s): {why}")
    if redraws:
        params[REDRAWS_KEY] = float(redraws)
    return params, rng


def vehicle_error(vehicle: Vehicle, params: Mapping[str, float]) -> str | None:
    """Why ``params`` give no valid vehicle (the VehicleError's message), or None when they do."""
    try:
        apply_parameters(vehicle, params)
    except VehicleError as exc:
        return str(exc)
    return None


def apply_parameters(vehicle: Vehicle, params: Mapping[str, float]) -> tuple[Vehicle, dict[str, float]]:
    """Split ``params`` into a modified Vehicle and the remaining simulation knobs.

    Indexed paths (``chassis.com[2]``) are merged into their vector before
    :meth:`Vehicle.replace`; integer fields are rounded.  The modified vehicle is
    validated again, so an impossible draw raises :class:`plants.vehicle.VehicleError`.
    """
    base = vehicle_to_dict(vehicle)
    changes: dict[str, object] = {}
    knobs = {}
    for key, val in params.items():
        path = key.split("[")[0]
        parts = path.split(".")
        if path in KNOB_NAMES or parts[0] not in VEHICLE_HEADS:
            knobs[key] = float(val)
            continue
        node = base
        for p in parts:
            node = node[p]
        if "[" in key:
            i = int(key[key.index("[") + 1:-1])
            vec = list(changes.get(path, node))
            vec[i] = float(val)
            changes[path] = tuple(vec)
        else:
            changes[path] = int(round(val)) if isinstance(node, int) and not isinstance(node, bool) else float(val)
    return (vehicle.replace(**changes) if changes else vehicle), knobs


def _jsonable(campaign: Campaign) -> dict:
    return {
        "name": campaign.name, "vehicle": campaign.vehicle, "controller": campaign.controller.value,
        "trials": campaign.trials, "seed": campaign.seed, "batch": campaign.batch, "duration": campaign.duration,
        "uncertainty": {k: d.to_table() for k, d in campaign.uncertainty},
        "requirements": {f.name: getattr(campaign.requirements, f.name) for f in fields(Requirements)},
        "simulation": {k: (list(v) if isinstance(v, tuple) else v) for k, v in campaign.simulation},
        "trial_fn": campaign.trial_fn, "store_series": campaign.store_series,
    }


# The modules a trial's result depends on (besides the campaign and the vehicle): the plants and
# controllers packages whole, and verification's trial path.
_TRIAL_CODE = ("plants", "controllers", "verification/campaign.py", "verification/closed_loop.py",
               "verification/system.py", "verification/trial.py", "verification/metrics.py",
               "verification/requirements.py")


def code_version() -> str:
    """sha256 of the source of every module a trial's result depends on (``_TRIAL_CODE``).

    Part of the fingerprint, so a store written by another version of the plant or the controllers
    is not resumed into a report of this one (a stale store then fails loudly instead of mixing).
    """
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for entry in _TRIAL_CODE:
        path = root / entry
        files = sorted(path.rglob("*.py")) if path.is_dir() else [path]
        for f in files:
            h.update(str(f.relative_to(root)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def fingerprint(campaign: Campaign, trial_fn_name: str = "") -> str:
    """sha256 of everything that determines a trial's stored result, including :func:`code_version`.

    Excludes the name, the trial count (a campaign may be extended with more
    trials), the falsifier settings and the statistical target/confidence.
    """
    d = _jsonable(campaign)
    for k in ("name", "trials", "batch"):
        d.pop(k)
    for k in ("target_failure_rate", "confidence"):
        d["requirements"].pop(k)
    try:
        vehicle = vehicle_to_dict(load_vehicle(campaign.vehicle))
    except VehicleError:
        vehicle = campaign.vehicle
    d["vehicle"] = vehicle
    d["trial_fn"] = trial_fn_name or campaign.trial_fn
    d["code"] = code_version()
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def replay_command(campaign: Campaign, index: int) -> str:
    """The one-line command that replays trial ``index``."""
    return "tiltup run {} --campaign {} --seed {} --trial {}".format(
        shlex.quote(campaign.vehicle), shlex.quote(campaign.source), campaign.seed, int(index))
