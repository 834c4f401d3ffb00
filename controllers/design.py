"""Balance design of a vehicle: settings from a design file, the nominal LQR, its margins and the gain schedule.

The design artefact (:class:`BalanceDesign`) is what later steps load: the MPC, the supervisor's
handover set (x̃ᵀ S x̃ ≤ ρ at every schedule node) and the firmware export.  It round-trips through
JSON (:meth:`BalanceDesign.to_dict` / :meth:`BalanceDesign.from_dict`) and carries
``inputs_hash``, the SHA-256 of the canonical vehicle table and design settings it came from.

Sign convention (controllers/lqr.py): u = u_eq − K (x − x_eq).

Design file (TOML, SI units; every key optional, defaults below)::

    method = "discrete"          # "discrete": control.dlqr on the ZOH model at the control rate;
                                 # "continuous": control.lqr on the continuous model
    delay_samples = 0            # whole control periods of input delay in the design model
    [state_max]                  # Bryson's rule Q_ii = 1/x_max,i²: acceptable excursion per balance state
    s = 0.5                      # m
    theta = 0.1745               # rad
    v = 1.2                      # m/s
    theta_dot = 2.26             # rad/s
    yaw_rate = 1.0               # rad/s
    flywheel_speed = 209.4       # rad/s
    [input_max]                  # R_ii = 1/u_max,i², N m
    tau_wheel_left = 1.2
    tau_wheel_right = 1.2
    tau_flywheel = 0.2
    [schedule]
    yaw_rate = [-8.0, -7.5, …, 8.0]          # rad/s, strictly increasing
    flywheel_speed_factor = [0.5, 0.6, …, 1.2]   # × nominal speed (or flywheel_speed = [...] in rad/s)
    [validity]                   # plants.linearise.validity_map
    tolerance = 0.05             # max_t |θ_nl − θ_lin| / θ₀, dimensionless
    max_angle_deg = 40.0
    step_deg = 1.0
    horizon = 1.0                # s
    [hold]                       # saturated hold / catch on the nonlinear plant (cmd_design)
    angle_deg = 10.0             # initial tilt, deg
    duration = 4.0               # s
    yaw_rates = [0.0, 2.0, 4.0, 6.0]  # rad/s, initial yaw rates (0: nominal LQR, else scheduled catch)
    pitch_rates = [-1.0, 0.0, 1.0]   # rad/s, initial θ̇ of the catch cases
    brake_rate = 2.0             # rad/s², Ω_ref ramps to zero at this rate
    settle_deg = 1.0             # deg, |θ| bound over the last 0.5 s for "held"
    [mpc]                        # read by controllers/mpc.py (MpcSettings.from_dict)

Defaults of ``state_max`` (Bryson's rule on the vehicle's limits, where the vehicle has one):
s 0.5 m (room to move); θ 10° (the handover angle θ_s); v a quarter of the wheels' top speed,
r ω_w,max / 4; θ̇ the rate a fall from θ_s builds up at the open-loop pitch pole λ (Ω = 0), λ θ_s;
Ω 1 rad/s; ω_f 20 % of the nominal flywheel speed.  ``input_max`` defaults to the motor torque limits.
The schedule grid is symmetric in Ω (the tilt-up may yaw either way; Ω·ω_f > 0 lifts) and covers the
handover yaw rates (|Ω| ≤ 6 rad/s for the reference) with margin, and 0.5–1.2 × the nominal
flywheel speed.
"""
from __future__ import annotations

import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, NamedTuple

import numpy as np

from plants.checks import InputError
from plants.linearise import (BALANCE_NAMES, BalanceDynamics, balance_dynamics,
                              delayed_state_names, delayed_state_units, linearise, operating_point)
from plants.reduced import SWITCH_ANGLE
from plants.state import INPUT_NAMES, INPUT_UNITS
from plants.vehicle import Vehicle, load_vehicle, to_dict as vehicle_to_dict
from .lqr import (SIGN_CONVENTION, DesignError, InputMargins, LqrMethod, LqrResult, bryson_weights, loop_margins,
                  lqr_design)
from .schedule import GainSchedule, design_schedule_grid

__all__ = ["DesignSettings", "DesignFileError", "load_design_settings", "BalanceDesign", "design_balance",
           "HoldCase", "HoldCheck", "hold_cases", "hold_check", "validity_check",
           "default_state_max", "default_input_max", "DEFAULT_YAW_RATE_NODES", "DEFAULT_FLYWHEEL_FACTORS"]

#: rad/s, default yaw-rate nodes: −8 … 8 in 0.5 rad/s steps (symmetric).
DEFAULT_YAW_RATE_NODES = tuple(float(x) for x in np.round(np.arange(-8.0, 8.0001, 0.5), 10))
#: × nominal flywheel speed, default flywheel-speed nodes: 0.5 … 1.2 in steps of 0.1.
DEFAULT_FLYWHEEL_FACTORS = tuple(float(x) for x in np.round(np.arange(0.5, 1.2001, 0.1), 10))


class DesignFileError(InputError):
    """A design file that cannot be used; the message names the file, the field and the value."""


def _fail(src, fld, value, why):
    raise DesignFileError(f"{src}: {fld} = {value!r}: {why}")


def _num(src, fld, v, *, positive=False, nonneg=False, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not math.isfinite(v)):
        _fail(src, fld, v, "must be a finite number")
    if integer and not isinstance(v, int):
        _fail(src, fld, v, "must be an integer")
    if positive and not v > 0:
        _fail(src, fld, v, "must be > 0")
    if nonneg and not v >= 0:
        _fail(src, fld, v, "must be >= 0")
    return int(v) if integer else float(v)


def _nodes(src, fld, v, *, positive=False):
    if not isinstance(v, (list, tuple)) or not v:
        _fail(src, fld, v, "must be a non-empty list of numbers")
    out = tuple(_num(src, f"{fld}[{i}]", x, positive=positive) for i, x in enumerate(v))
    if any(b <= a for a, b in zip(out, out[1:])):
        _fail(src, fld, list(v), "must be strictly increasing")
    return out


def _freeze(obj):
    """A hashable, immutable copy of a TOML value (tables → sorted tuples of pairs)."""
    if isinstance(obj, Mapping):
        return ("__table__", tuple(sorted((k, _freeze(v)) for k, v in obj.items())))
    if isinstance(obj, (list, tuple)):
        return ("__list__", tuple(_freeze(v) for v in obj))
    return obj


def _thaw(obj):
    if isinstance(obj, tuple) and len(obj) == 2 and obj[0] == "__table__":
        return {k: _thaw(v) for k, v in obj[1]}
    if isinstance(obj, tuple) and len(obj) == 2 and obj[0] == "__list__":
        return [_thaw(v) for v in obj[1]]
    return obj


@dataclass(frozen=True)
class DesignSettings:
    """Settings of the balance design (a design file); ``None`` entries take the vehicle-based defaults."""
    method: LqrMethod = LqrMethod.DISCRETE
    delay_samples: int = 0                          #: control periods of input delay in the design model
    state_max: tuple = (None,) * 6                  #: m, rad, m/s, rad/s, rad/s, rad/s (balance states)
    input_max: tuple = (None,) * 3                  #: N m (wheel left, wheel right, flywheel)
    yaw_rate_nodes: tuple = DEFAULT_YAW_RATE_NODES  #: rad/s, schedule nodes Ω_i
    flywheel_speed_nodes: tuple | None = None       #: rad/s, schedule nodes ω_f,j (None: factors × nominal)
    flywheel_speed_factors: tuple = DEFAULT_FLYWHEEL_FACTORS   #: × nominal, used if flywheel_speed_nodes is None
    validity_tolerance: float = 0.05                #: dimensionless, max_t |θ_nl − θ_lin| / θ₀
    validity_max_angle_deg: float = 40.0            #: deg
    validity_step_deg: float = 1.0                  #: deg
    validity_horizon: float = 1.0                   #: s
    hold_angle_deg: float = 10.0                    #: deg, initial tilt of the hold / catch checks
    hold_duration: float = 4.0                      #: s
    hold_yaw_rates: tuple = (0.0, 2.0, 4.0, 6.0)    #: rad/s, initial yaw rates (0: nominal LQR; else the catch cases)
    hold_pitch_rates: tuple = (-1.0, 0.0, 1.0)      #: rad/s, initial θ̇ of the catch cases
    hold_brake_rate: float = 2.0                    #: rad/s², |Ω_ref| decreases at this rate
    hold_settle_deg: float = 1.0                    #: deg, |θ| over the last 0.5 s for "held"
    mpc: tuple = ()                                 #: the [mpc] table, frozen (see :attr:`mpc_table`)
    source: str = field(default="<defaults>", compare=False)   #: file the settings came from (messages only)

    def __post_init__(self):
        src = self.source
        if not isinstance(self.method, LqrMethod):
            _fail(src, "method", self.method, f"must be one of {', '.join(m.value for m in LqrMethod)}")
        _num(src, "delay_samples", self.delay_samples, nonneg=True, integer=True)
        if len(self.state_max) != 6:
            _fail(src, "state_max", self.state_max, "needs 6 entries (one per balance state)")
        if len(self.input_max) != 3:
            _fail(src, "input_max", self.input_max, "needs 3 entries (one per motor)")
        for names, vals, tab in ((BALANCE_NAMES, self.state_max, "state_max"), (INPUT_NAMES, self.input_max, "input_max")):
            for n, x in zip(names, vals):
                if x is not None:
                    _num(src, f"{tab}.{n}", x, positive=True)
        _nodes(src, "schedule.yaw_rate", self.yaw_rate_nodes)
        if self.flywheel_speed_nodes is not None:
            _nodes(src, "schedule.flywheel_speed", self.flywheel_speed_nodes, positive=True)
        _nodes(src, "schedule.flywheel_speed_factor", self.flywheel_speed_factors, positive=True)
        _num(src, "validity.tolerance", self.validity_tolerance, positive=True)
        for fld, val, top in (("validity.max_angle_deg", self.validity_max_angle_deg, 90),
                              ("hold.angle_deg", self.hold_angle_deg, 90)):
            _num(src, fld, val, positive=True)
            if not val < top:
                _fail(src, fld, val, f"must be < {top} deg")
        _num(src, "validity.step_deg", self.validity_step_deg, positive=True)
        if self.validity_step_deg > self.validity_max_angle_deg:
            _fail(src, "validity.step_deg", self.validity_step_deg, "must be <= validity.max_angle_deg")
        _num(src, "validity.horizon", self.validity_horizon, positive=True)
        _num(src, "hold.duration", self.hold_duration, positive=True)
        if self.hold_duration < 0.5:
            _fail(src, "hold.duration", self.hold_duration, "must be >= 0.5 s (the settle window)")
        for fld, vals in (("hold.yaw_rates", self.hold_yaw_rates), ("hold.pitch_rates", self.hold_pitch_rates)):
            if not isinstance(vals, tuple):
                _fail(src, fld, vals, "must be a list of numbers")
            for i, x in enumerate(vals):
                _num(src, f"{fld}[{i}]", x)
        _num(src, "hold.brake_rate", self.hold_brake_rate, positive=True)
        _num(src, "hold.settle_deg", self.hold_settle_deg, positive=True)

    @property
    def mpc_table(self) -> dict:
        """The design file's ``[mpc]`` table as a dict (empty if none)."""
        return _thaw(self.mpc) if self.mpc else {}

    def to_dict(self) -> dict:
        """JSON-safe table of every setting (``source`` excluded: it does not change the design)."""
        return {"method": self.method.value, "delay_samples": self.delay_samples,
                "state_max": dict(zip(BALANCE_NAMES, self.state_max)),
                "input_max": dict(zip(INPUT_NAMES, self.input_max)),
                "schedule": {"yaw_rate": list(self.yaw_rate_nodes),
                             "flywheel_speed": None if self.flywheel_speed_nodes is None else list(self.flywheel_speed_nodes),
                             "flywheel_speed_factor": None if self.flywheel_speed_nodes is not None
                             else list(self.flywheel_speed_factors)},
                "validity": {"tolerance": self.validity_tolerance, "max_angle_deg": self.validity_max_angle_deg,
                             "step_deg": self.validity_step_deg, "horizon": self.validity_horizon},
                "hold": {"angle_deg": self.hold_angle_deg, "duration": self.hold_duration,
                         "yaw_rates": list(self.hold_yaw_rates), "pitch_rates": list(self.hold_pitch_rates),
                         "brake_rate": self.hold_brake_rate, "settle_deg": self.hold_settle_deg},
                "mpc": self.mpc_table}

    @classmethod
    def from_dict(cls, data: Mapping, source: str = "<memory>") -> "DesignSettings":
        """Parse a design table (the TOML document or :meth:`to_dict`'s output)."""
        src = source
        if not isinstance(data, Mapping):
            _fail(src, "<document>", data, "must be a table")
        tables = {"state_max": BALANCE_NAMES, "input_max": INPUT_NAMES,
                  "schedule": ("yaw_rate", "flywheel_speed", "flywheel_speed_factor"),
                  "validity": ("tolerance", "max_angle_deg", "step_deg", "horizon"),
                  "hold": ("angle_deg", "duration", "yaw_rates", "pitch_rates", "brake_rate", "settle_deg")}
        top = {"method", "delay_samples", "mpc", *tables}
        for k in data:
            if k not in top:
                _fail(src, k, data[k], f"unknown key (expected one of {', '.join(sorted(top))})")
        for t, keys in tables.items():
            tab = data.get(t, {})
            if not isinstance(tab, Mapping):
                _fail(src, t, tab, "must be a table")
            for k in tab:
                if k not in keys:
                    _fail(src, f"{t}.{k}", tab[k], f"unknown key (expected one of {', '.join(keys)})")
        kw: dict = {}
        if "method" in data:
            names = {m.value: m for m in LqrMethod}
            if data["method"] not in names:
                _fail(src, "method", data["method"], f"must be one of {', '.join(sorted(names))}")
            kw["method"] = names[data["method"]]
        if "delay_samples" in data:
            kw["delay_samples"] = _num(src, "delay_samples", data["delay_samples"], nonneg=True, integer=True)
        for t, names in (("state_max", BALANCE_NAMES), ("input_max", INPUT_NAMES)):
            tab = data.get(t, {})
            kw[t] = tuple(None if tab.get(n) is None else _num(src, f"{t}.{n}", tab[n], positive=True) for n in names)
        sch = data.get("schedule", {})
        if "yaw_rate" in sch:
            kw["yaw_rate_nodes"] = _nodes(src, "schedule.yaw_rate", sch["yaw_rate"])
        if sch.get("flywheel_speed") is not None and sch.get("flywheel_speed_factor") is not None:
            _fail(src, "schedule.flywheel_speed", sch["flywheel_speed"],
                  "give either flywheel_speed (rad/s) or flywheel_speed_factor (× nominal), not both")
        if sch.get("flywheel_speed") is not None:
            kw["flywheel_speed_nodes"] = _nodes(src, "schedule.flywheel_speed", sch["flywheel_speed"], positive=True)
        if sch.get("flywheel_speed_factor") is not None:
            kw["flywheel_speed_factors"] = _nodes(src, "schedule.flywheel_speed_factor", sch["flywheel_speed_factor"],
                                                  positive=True)
        val = data.get("validity", {})
        for k in tables["validity"]:
            if k in val:
                kw[f"validity_{k}"] = _num(src, f"validity.{k}", val[k])
        hold = data.get("hold", {})
        for k in ("angle_deg", "duration", "brake_rate", "settle_deg"):
            if k in hold:
                kw[f"hold_{k}"] = _num(src, f"hold.{k}", hold[k])
        for k in ("yaw_rates", "pitch_rates"):
            if k in hold:
                if not isinstance(hold[k], (list, tuple)):
                    _fail(src, f"hold.{k}", hold[k], "must be a list of numbers (rad/s)")
                kw[f"hold_{k}"] = tuple(_num(src, f"hold.{k}[{i}]", x) for i, x in enumerate(hold[k]))
        if data.get("mpc"):
            if not isinstance(data["mpc"], Mapping):
                _fail(src, "mpc", data["mpc"], "must be a table")
            kw["mpc"] = _freeze(data["mpc"])
        return cls(source=src, **kw)

    # -- resolution against a vehicle --------------------------------------------------------
    def resolved_state_max(self, vehicle, pitch_pole: float | None = None) -> np.ndarray:
        """state_max (6,) with defaults filled in (see the module doc); ``pitch_pole`` in rad/s."""
        d = default_state_max(vehicle, pitch_pole)
        return np.array([d[i] if x is None else x for i, x in enumerate(self.state_max)])

    def resolved_input_max(self, vehicle) -> np.ndarray:
        d = default_input_max(vehicle)
        return np.array([d[i] if x is None else x for i, x in enumerate(self.input_max)])

    def flywheel_nodes(self, vehicle) -> np.ndarray:
        v = load_vehicle(vehicle)
        if self.flywheel_speed_nodes is not None:
            return np.array(self.flywheel_speed_nodes)
        return v.flywheel.nominal_speed * np.array(self.flywheel_speed_factors)


def default_input_max(vehicle) -> np.ndarray:
    """N m: the motor torque limits (wheel, wheel, flywheel)."""
    v = load_vehicle(vehicle)
    return np.array([v.motors.wheel.torque_limit] * 2 + [v.motors.flywheel.torque_limit])


#: m, default Bryson excursion of the base position s (see default_state_max)
POSITION_EXCURSION = 2.0


def default_state_max(vehicle, pitch_pole: float | None = None) -> np.ndarray:
    """Default Bryson excursions (6,) in balance-state units (module doc).  ``pitch_pole`` (rad/s) is the
    open-loop unstable pitch pole at Ω = 0; computed from the linearisation if not given."""
    v = load_vehicle(vehicle)
    if pitch_pole is None:
        lin = linearise(v, discrete=False)
        pitch_pole = float(np.max(np.linalg.eigvals(np.asarray(lin.continuous.A)).real))
    # θ̇_max = λ θ_s: the rate a fall from the handover angle builds up; 1 rad/s if the upright is not unstable.
    thd = pitch_pole * SWITCH_ANGLE if pitch_pole > 1e-9 else 1.0
    # s: 2 m of base travel.  With 0.5 m the LQR pulled the base back to where the handover found it
    # so hard that the body leaned 2–5° the other way 1 s later, failing the 2° settling band in 8 of
    # 60 quick-campaign trials (replayed: 2 m settles them in 0.15–0.2 s).
    return np.array([POSITION_EXCURSION, SWITCH_ANGLE, 0.25 * v.wheels.radius * v.motors.wheel.speed_limit, thd, 1.0,
                     0.2 * v.flywheel.nominal_speed])


def load_design_settings(path=None) -> DesignSettings:
    """Settings from a design TOML file, or the defaults for ``None``.  Errors name file, field and value."""
    if path is None:
        return DesignSettings()
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            data = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise DesignFileError(f"{p}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise DesignFileError(f"{p}: not valid TOML: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise DesignFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    return DesignSettings.from_dict(data, source=str(p))


# --- the design artefact ------------------------------------------------------------------------

def _pairs(z) -> list:
    z = np.asarray(z, dtype=complex)
    return np.stack([z.real, z.imag], axis=-1).tolist()


def _complex(p) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    return a[..., 0] + 1j * a[..., 1]


def _jnum(x):
    """JSON-safe float: non-finite values as null (documented: null = none / unbounded)."""
    x = float(x)
    return x if math.isfinite(x) else None


def _margins_to_dict(m: InputMargins) -> dict:
    return {"input": m.input, "gain_margin_lower": _jnum(m.gain_margin_lower),
            "gain_margin_upper": _jnum(m.gain_margin_upper),
            "gain_margin_lower_db": _jnum(m.gain_margin_lower_db), "gain_margin_upper_db": _jnum(m.gain_margin_upper_db),
            "phase_margin_deg": _jnum(m.phase_margin_deg), "delay_margin_s": _jnum(m.delay_margin_s),
            "gain_crossover": _jnum(m.gain_crossover), "delay_crossover": _jnum(m.delay_crossover),
            "phase_crossovers": [float(w) for w in m.phase_crossovers],
            "open_loop_unstable_poles": int(m.open_loop_unstable_poles)}


def _margins_from_dict(d: dict) -> InputMargins:
    def f(k, none):
        return none if d[k] is None else float(d[k])
    return InputMargins(d["input"], f("gain_margin_lower", 0.0), f("gain_margin_upper", math.inf),
                        f("phase_margin_deg", math.inf), f("delay_margin_s", math.inf), f("gain_crossover", math.nan),
                        f("delay_crossover", math.nan), tuple(float(w) for w in d["phase_crossovers"]),
                        int(d["open_loop_unstable_poles"]))


@dataclass(frozen=True, eq=False)
class BalanceDesign:
    """The balance design of one vehicle (nominal LQR at Ω = 0, ω_f nominal, and the gain schedule)."""
    vehicle: str                 #: vehicle name
    dt: float                    #: s, control period (the design's sample period if discrete)
    method: LqrMethod
    delay_samples: int
    state_names: tuple           #: design state names (balance states, then delayed inputs)
    state_units: tuple
    input_names: tuple
    input_units: tuple
    yaw_rate: float              #: rad/s, nominal operating point (0)
    flywheel_speed: float        #: rad/s, nominal operating point
    x_eq: np.ndarray             #: (n_x,) nominal equilibrium of the design state
    u_eq: np.ndarray             #: (n_u,) N m
    open_loop_poles: np.ndarray  #: complex, rad/s: continuous poles at Ω = 0, ω_f nominal, motors torque-free
    lqr: LqrResult               #: nominal design: K (n_u, n_x), S, closed-loop poles (z if discrete)
    margins: tuple               #: InputMargins per motor (loop broken there, the others closed)
    schedule: GainSchedule
    state_max: np.ndarray        #: (6,) Bryson excursions used, balance-state units
    input_max: np.ndarray        #: (3,) N m, Bryson input scale used
    u_max: np.ndarray            #: (3,) N m, motor torque limits (saturation)
    settings: DesignSettings
    inputs_hash: str             #: sha256 of the canonical vehicle table + settings
    sign_convention: str = SIGN_CONVENTION

    @property
    def K(self) -> np.ndarray:
        return self.lqr.K

    @property
    def S(self) -> np.ndarray:
        return self.lqr.S

    @property
    def closed_loop_poles_s(self) -> np.ndarray:
        """Closed-loop poles in rad/s (s = ln z / T for a discrete design)."""
        return self.lqr.poles_s

    def to_dict(self) -> dict:
        L = self.lqr
        return {"format": "tiltup-balance-design-1", "vehicle": self.vehicle, "dt": self.dt,
                "method": self.method.value, "delay_samples": self.delay_samples,
                "sign_convention": self.sign_convention,
                "state_names": list(self.state_names), "state_units": list(self.state_units),
                "input_names": list(self.input_names), "input_units": list(self.input_units),
                "yaw_rate": self.yaw_rate, "flywheel_speed": self.flywheel_speed,
                "x_eq": self.x_eq.tolist(), "u_eq": self.u_eq.tolist(),
                "open_loop_poles": _pairs(self.open_loop_poles),
                "lqr": {"K": L.K.tolist(), "S": L.S.tolist(), "poles": _pairs(L.poles), "poles_s": _pairs(L.poles_s),
                        "method": L.method.value, "dt": L.dt, "Q": L.Q.tolist(), "R": L.R.tolist(),
                        "available": list(L.available)},
                "margins": [_margins_to_dict(m) for m in self.margins],
                "schedule": self.schedule.to_dict(),
                "state_max": self.state_max.tolist(), "input_max": self.input_max.tolist(),
                "u_max": self.u_max.tolist(), "settings": self.settings.to_dict(), "inputs_hash": self.inputs_hash}

    def to_json(self, **kw) -> str:
        return json.dumps(self.to_dict(), **kw)

    @classmethod
    def from_dict(cls, d: Mapping) -> "BalanceDesign":
        """Inverse of :meth:`to_dict` (extra keys, e.g. a report, are ignored)."""
        try:
            if d.get("format") != "tiltup-balance-design-1":
                raise InputError(f"design: format = {d.get('format')!r}: expected 'tiltup-balance-design-1'")
            L = d["lqr"]
            methods = {m.value: m for m in LqrMethod}
            lqr = LqrResult(K=np.asarray(L["K"], dtype=float), S=np.asarray(L["S"], dtype=float),
                            poles=_complex(L["poles"]), method=methods[L["method"]], dt=float(L["dt"]),
                            Q=np.asarray(L["Q"], dtype=float), R=np.asarray(L["R"], dtype=float),
                            available=tuple(bool(a) for a in L["available"]))
            return cls(vehicle=d["vehicle"], dt=float(d["dt"]), method=methods[d["method"]],
                       delay_samples=int(d["delay_samples"]), state_names=tuple(d["state_names"]),
                       state_units=tuple(d["state_units"]), input_names=tuple(d["input_names"]),
                       input_units=tuple(d["input_units"]), yaw_rate=float(d["yaw_rate"]),
                       flywheel_speed=float(d["flywheel_speed"]), x_eq=np.asarray(d["x_eq"], dtype=float),
                       u_eq=np.asarray(d["u_eq"], dtype=float), open_loop_poles=_complex(d["open_loop_poles"]),
                       lqr=lqr, margins=tuple(_margins_from_dict(m) for m in d["margins"]),
                       schedule=GainSchedule.from_dict(d["schedule"]),
                       state_max=np.asarray(d["state_max"], dtype=float),
                       input_max=np.asarray(d["input_max"], dtype=float), u_max=np.asarray(d["u_max"], dtype=float),
                       settings=DesignSettings.from_dict(d["settings"], source="<artefact>"),
                       inputs_hash=str(d["inputs_hash"]), sign_convention=str(d.get("sign_convention", SIGN_CONVENTION)))
        except KeyError as exc:
            raise InputError(f"design: missing key {exc.args[0]!r}") from None
        except (TypeError, ValueError, AttributeError) as exc:
            if isinstance(exc, InputError):
                raise
            raise InputError(f"design: malformed ({exc})") from None


def inputs_hash(vehicle: Vehicle, settings: DesignSettings) -> str:
    """sha256 of the canonical JSON of the vehicle table and the design settings."""
    doc = {"vehicle": vehicle_to_dict(vehicle), "settings": settings.to_dict()}
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def design_balance(vehicle, settings: DesignSettings | None = None, *,
                   dynamics: BalanceDynamics | None = None) -> BalanceDesign:
    """The nominal LQR (Ω = 0, nominal ω_f), its loop margins and the gain schedule.

    Raises :class:`DesignError` (an InputError) naming the cause if a design is impossible.
    """
    v = load_vehicle(vehicle)
    st = DesignSettings() if settings is None else settings
    if not isinstance(st, DesignSettings):
        raise InputError(f"settings: expected DesignSettings, got {type(st).__name__}")
    dyn = dynamics if dynamics is not None else balance_dynamics(v)
    discrete = st.method is LqrMethod.DISCRETE
    d = st.delay_samples
    nom = v.flywheel.nominal_speed
    op = operating_point(v, 0.0, nom, dynamics=dyn)
    lin = linearise(v, op, delay_samples=d, discrete=discrete, dynamics=dyn)
    ol = np.linalg.eigvals(np.asarray(lin.continuous.A))
    # The motors' torque-free open loop at the ordinary balancing point (u_eq = 0 for a centred CoM).
    lam = float(np.max(ol.real))
    xm = st.resolved_state_max(v, lam)
    um = st.resolved_input_max(v)
    u_max = default_input_max(v)
    available = u_max > 0
    W = bryson_weights(np.concatenate([xm, np.tile(um, d)]), um)
    sys = lin.discrete if discrete else lin.continuous
    try:
        res = lqr_design(sys, W.Q, W.R, available=available)
    except DesignError as exc:
        raise DesignError(f"{v.name}: nominal design (yaw_rate = 0 rad/s, flywheel_speed = {nom:.6g} rad/s): {exc}") \
            from None
    margins = loop_margins(sys, res.K)
    schedule = design_schedule_grid(v, st.yaw_rate_nodes, st.flywheel_nodes(v), state_max=xm, input_max=um,
                                    discrete=discrete, delay_samples=d, available=available, dynamics=dyn)
    x_eq = np.concatenate([lin.x_eq, np.tile(lin.u_eq, d)])
    return BalanceDesign(vehicle=v.name, dt=v.control_period, method=st.method, delay_samples=d,
                         state_names=delayed_state_names(d), state_units=delayed_state_units(d),
                         input_names=INPUT_NAMES, input_units=INPUT_UNITS, yaw_rate=0.0, flywheel_speed=nom,
                         x_eq=x_eq, u_eq=lin.u_eq.copy(), open_loop_poles=ol, lqr=res, margins=margins,
                         schedule=schedule, state_max=xm, input_max=um, u_max=u_max, settings=st,
                         inputs_hash=inputs_hash(v, st))


# --- checks on the nonlinear plant ----------------------------------------------------------------

class HoldCase(NamedTuple):
    """One start of the saturated hold / catch check."""
    theta0_deg: float            #: deg, initial tilt
    theta_dot0: float            #: rad/s, initial pitch rate
    yaw_rate0: float             #: rad/s, initial yaw rate (0: the nominal LQR; else the schedule, braked)
    held: bool                   #: settled (|θ| ≤ settle_deg over the last 0.5 s) and never past 45°
    max_theta_deg: float         #: deg, max |θ| over the whole run
    settle_theta_deg: float      #: deg, max |θ| over the last 0.5 s
    final_yaw_rate: float        #: rad/s
    final_distance: float        #: m, |s| travelled by O at the end (from its start)
    peak_wheel_torque: float     #: N m, max |commanded wheel torque| after saturation
    saturated_fraction: float    #: fraction of control steps with a wheel command at its limit
    slipped: bool                #: a wheel slipped at some point


class HoldCheck(NamedTuple):
    cases: tuple                 #: HoldCase per start
    duration: float              #: s
    brake_rate: float            #: rad/s²
    settle_deg: float            #: deg
    plant_dt: float              #: s, RK4 step of the nonlinear plant

    @property
    def all_held(self) -> bool:
        return all(c.held for c in self.cases)


def hold_cases(settings: DesignSettings) -> list[tuple[float, float, float]]:
    """(θ₀ rad, θ̇₀ rad/s, Ω₀ rad/s): −θ_h at rest with no yaw, then θ_h with every (θ̇₀, Ω₀) of
    hold.pitch_rates × hold.yaw_rates (Ω₀ = 0: the nominal LQR; the others are the states the scheduled
    handover has to catch)."""
    th = math.radians(settings.hold_angle_deg)
    cases = [(-th, 0.0, 0.0)]
    cases += [(th, float(thd), float(om)) for om in settings.hold_yaw_rates for thd in settings.hold_pitch_rates]
    return cases


def hold_check(vehicle, design: BalanceDesign, *, cases=None) -> HoldCheck:
    """Saturated LQR on the nonlinear multibody plant (plants.multibody.Plant: rolling/slip contact,
    hull contact, motor torque and speed limits), from the starts of :func:`hold_cases`.

    Ω₀ = 0 starts use the nominal LQR.  The others use the schedule at (Ω_ref, ω_f nominal) with the
    yaw-rate reference braked from Ω₀ to zero, Ω_ref ← sign(Ω_ref) max(|Ω_ref| − a Δt, 0)
    (a = hold.brake_rate), and the position reference held at the start.  Each control period:
    u = clip(u_eq − K (x − x_eq), ±u_max), held for T (zero-order hold); with a design delay of d
    periods the plant receives u_{k−d}.
    """
    from plants.linearise import balance_coordinates
    from plants.multibody import Plant, PlantModel, rolling_state
    from .lqr import feedback

    v = load_vehicle(vehicle)
    st = design.settings
    starts = hold_cases(st) if cases is None else list(cases)
    n = len(starts)
    nom = design.flywheel_speed
    plant = Plant(PlantModel.from_vehicle(v, n))
    x0 = np.stack([rolling_state(v, theta=a, theta_dot=b, yaw_rate=c, flywheel_speed=nom) for a, b, c in starts])
    plant.reset(x0)
    T = design.dt
    steps = int(round(st.hold_duration / T))
    settle = int(round(0.5 / T))
    d = design.delay_samples
    om_ref = np.array([c for _, _, c in starts], dtype=float)
    nominal = om_ref == 0.0
    s0 = balance_coordinates(plant.x, v)[:, 0]
    buf = np.broadcast_to(design.u_eq, (d, n, 3)).copy()     # buf[j] = u_{k−1−j}
    th = np.empty((steps, n))
    sat = np.zeros(n)
    peak = np.zeros(n)
    slipped = np.zeros(n, dtype=bool)
    for k in range(steps):
        xb = balance_coordinates(plant.x, v)
        # Ω_ref ← sign(Ω_ref) max(|Ω_ref| − a T, 0)
        om_ref = np.sign(om_ref) * np.maximum(np.abs(om_ref) - st.hold_brake_rate * T, 0.0)
        K, x_eq, u_eq = design.schedule.gain(om_ref, np.full(n, nom))
        K = np.array(K)
        x_eq = np.array(x_eq)
        u_eq = np.array(u_eq)
        K[nominal], x_eq[nominal], u_eq[nominal] = design.lqr.K, design.x_eq, design.u_eq
        x_eq[:, 0] = s0
        z = np.concatenate([xb] + [buf[j] for j in range(d)], axis=1) if d else xb
        u = feedback(z, K, x_eq, u_eq, design.u_max)
        sat += np.any(np.abs(u[:, :2]) >= design.u_max[:2] * (1 - 1e-12), axis=1)
        peak = np.maximum(peak, np.max(np.abs(u[:, :2]), axis=1))
        applied = buf[d - 1].copy() if d else u
        if d:
            buf[1:] = buf[:-1].copy()
            buf[0] = u
        _, slip = plant.step(applied, T)
        slipped |= slip
        th[k] = plant.x[:, 3]
    xb = balance_coordinates(plant.x, v)
    out = []
    for i, (a, b, c) in enumerate(starts):
        mx = float(np.degrees(np.max(np.abs(th[:, i]))))
        st_deg = float(np.degrees(np.max(np.abs(th[-settle:, i]))))
        # Held: settled, never fallen.  A wheel slip on the way is reported separately (``slipped``).
        held = bool(np.isfinite(mx) and mx < 45.0 and st_deg <= st.hold_settle_deg)
        out.append(HoldCase(math.degrees(a), b, c, held, mx, st_deg, float(plant.x[i, 8]), float(abs(xb[i, 0] - s0[i])),
                            float(peak[i]), float(sat[i] / steps), bool(slipped[i])))
    return HoldCheck(tuple(out), steps * T, st.hold_brake_rate, st.hold_settle_deg, plant.settings.dt)


def validity_check(vehicle, design: BalanceDesign, *, dynamics: BalanceDynamics | None = None):
    """plants.linearise.validity_map at the nominal point with the nominal gain (settings' tolerance/angles)."""
    from plants.linearise import validity_map
    v = load_vehicle(vehicle)
    dyn = dynamics if dynamics is not None else balance_dynamics(v)
    st = design.settings
    lin = linearise(v, operating_point(v, design.yaw_rate, design.flywheel_speed, dynamics=dyn),
                    delay_samples=design.delay_samples, discrete=True, dynamics=dyn)
    # A continuous design's gain is applied sampled at the control rate (what the controller does).
    return validity_map(lin, design.lqr.K, dynamics=dyn, tolerance=st.validity_tolerance, max_angle_deg=st.validity_max_angle_deg,
                        step_deg=st.validity_step_deg, horizon=st.validity_horizon)
