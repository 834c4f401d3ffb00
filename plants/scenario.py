"""Open-loop scenarios for the nonlinear plant (``tiltup simulate SCENARIO.toml``).

A scenario file holds ``vehicle`` (preset name or path, relative paths resolved against the
scenario file) and ``duration`` (s); ``[initial]`` with ``theta`` (rad), ``theta_dot`` (rad/s),
``yaw_rate`` (rad/s), ``forward_speed`` (m/s, O along body x), ``flywheel_speed`` (rad/s,
relative to the chassis) and ``lying`` (bool: start resting on the floor at the static rest pose
instead of at ``theta``); then exactly one of ``[torques]`` (``wheel_left``, ``wheel_right``,
``flywheel``: constant N m) or ``[speed_setpoints]`` (same keys, rad/s, motors in speed-servo
mode).  Missing keys of ``[initial]`` default to 0 (``lying`` to false); missing motor keys to 0.

The trajectory is logged at the vehicle's control rate into preallocated arrays; its CSV columns
are ``t, theta, theta_dot, yaw, yaw_rate, x, y, forward_speed, flywheel_speed, wheel_left_speed,
wheel_right_speed, slipping`` in SI units (frames as in the vehicle file header).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import brentq

from . import state as S
from .checks import InputError
from .multibody import Plant, PlantModel, PlantSettings, rest_angle, rhs, rolling_state
from .vehicle import Vehicle, load_vehicle, PRESETS


class ScenarioError(InputError):
    """A scenario file that cannot be used; the message names file, field and value."""


_INITIAL = ("theta", "theta_dot", "yaw_rate", "forward_speed", "flywheel_speed", "lying")
_MOTORS = ("wheel_left", "wheel_right", "flywheel")
CSV_COLUMNS = ("t", "theta", "theta_dot", "yaw", "yaw_rate", "x", "y", "forward_speed", "flywheel_speed",
               "wheel_left_speed", "wheel_right_speed", "slipping")


@dataclass(frozen=True)
class Scenario:
    vehicle: Vehicle
    duration: float                      #: s
    theta: float = 0.0                   #: rad
    theta_dot: float = 0.0               #: rad/s
    yaw_rate: float = 0.0                #: rad/s
    forward_speed: float = 0.0           #: m/s
    flywheel_speed: float = 0.0          #: rad/s
    lying: bool = False
    command: tuple[float, float, float] = (0.0, 0.0, 0.0)   #: N m (torques) or rad/s (set-points)
    servo: bool = False                  #: True: command holds speed set-points
    source: str = "<memory>"


def _num(src, field, v, *, positive=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ScenarioError(f"{src}: {field} = {v!r}: must be a number")
    if not math.isfinite(v):
        raise ScenarioError(f"{src}: {field} = {v!r}: must be finite (no NaN or inf)")
    if positive and not v > 0:
        raise ScenarioError(f"{src}: {field} = {v!r}: must be > 0")
    return float(v)


def load_scenario(path) -> Scenario:
    path = Path(path)
    src = str(path)
    if not path.is_file():
        raise ScenarioError(f"{src}: no such scenario file")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{src}: not valid TOML: {exc}") from None
    allowed = {"vehicle", "duration", "initial", "torques", "speed_setpoints"}
    for k in data:
        if k not in allowed:
            raise ScenarioError(f"{src}: {k} = {data[k]!r}: unknown key (expected one of {', '.join(sorted(allowed))})")
    for k in ("vehicle", "duration"):
        if k not in data:
            raise ScenarioError(f"{src}: {k} = None: missing")
    duration = _num(src, "duration", data["duration"], positive=True)
    vspec = data["vehicle"]
    if not isinstance(vspec, str):
        raise ScenarioError(f"{src}: vehicle = {vspec!r}: must be a preset name or a path")
    if vspec not in PRESETS and not Path(vspec).is_absolute():
        vspec = str(path.parent / vspec)
    vehicle = load_vehicle(vspec)
    init = data.get("initial", {})
    if not isinstance(init, dict):
        raise ScenarioError(f"{src}: initial = {init!r}: must be a table")
    kw = {}
    for k, v in init.items():
        if k not in _INITIAL:
            raise ScenarioError(f"{src}: initial.{k} = {v!r}: unknown key (expected one of {', '.join(_INITIAL)})")
        if k == "lying":
            if not isinstance(v, bool):
                raise ScenarioError(f"{src}: initial.lying = {v!r}: must be true or false")
            kw[k] = v
        else:
            kw[k] = _num(src, f"initial.{k}", v)
    has_t, has_s = "torques" in data, "speed_setpoints" in data
    if has_t and has_s:
        raise ScenarioError(f"{src}: torques, speed_setpoints: give exactly one of [torques] or [speed_setpoints], not both")
    if not (has_t or has_s):
        raise ScenarioError(f"{src}: torques = None: missing (give [torques] or [speed_setpoints])")
    key = "torques" if has_t else "speed_setpoints"
    table = data[key]
    if not isinstance(table, dict):
        raise ScenarioError(f"{src}: {key} = {table!r}: must be a table")
    for k, v in table.items():
        if k not in _MOTORS:
            raise ScenarioError(f"{src}: {key}.{k} = {v!r}: unknown key (expected one of {', '.join(_MOTORS)})")
    cmd = tuple(_num(src, f"{key}.{m}", table.get(m, 0.0)) for m in _MOTORS)
    return Scenario(vehicle=vehicle, duration=duration, command=cmd, servo=has_s, source=src, **kw)


def resting_state(vehicle, *, flywheel_speed=0.0, yaw_rate=0.0) -> np.ndarray:
    """The static rest pose lying on the front face: wheels and the hull's front-top edge on the floor,
    with the hull springs compressed so that the pitch acceleration is zero (13,)."""
    v = load_vehicle(vehicle)
    model = PlantModel.from_vehicle(v, 1)
    th_touch = rest_angle(v)

    def thdd(th):
        x = rolling_state(model.p[0], theta=th)[None]
        xd, _ = rhs(x, np.zeros((1, 3)), np.ones((1, 2), bool), model)
        return xd[0, S.THETA_DOT]
    th = brentq(thdd, th_touch - 1e-6, th_touch + 0.05, xtol=1e-12)
    return rolling_state(model.p[0], theta=th, flywheel_speed=flywheel_speed, yaw_rate=yaw_rate)


@dataclass(frozen=True)
class Trajectory:
    t: np.ndarray          #: (k,) s
    x: np.ndarray          #: (k, 13) state, plants.state layout
    slipping: np.ndarray   #: (k,) bool, a wheel slipped during the preceding interval
    tau: np.ndarray        #: (k, 3) N m, applied motor torques

    def columns(self) -> dict:
        x = self.x
        return {"t": self.t, "theta": x[:, S.THETA], "theta_dot": x[:, S.THETA_DOT], "yaw": x[:, S.YAW],
                "yaw_rate": x[:, S.YAW_RATE], "x": x[:, S.X], "y": x[:, S.Y], "forward_speed": x[:, S.V],
                "flywheel_speed": x[:, S.FW_SPEED], "wheel_left_speed": x[:, S.WL_SPEED],
                "wheel_right_speed": x[:, S.WR_SPEED], "slipping": self.slipping.astype(int)}

    def write_csv(self, path):
        cols = self.columns()
        data = np.column_stack([cols[c] for c in CSV_COLUMNS])
        fmt = ["%.6f"] + ["%.9g"] * (len(CSV_COLUMNS) - 2) + ["%d"]
        np.savetxt(path, data, delimiter=",", header=",".join(CSV_COLUMNS), comments="", fmt=fmt)


def initial_state(sc: Scenario) -> np.ndarray:
    if sc.lying:
        x0 = resting_state(sc.vehicle, flywheel_speed=sc.flywheel_speed, yaw_rate=sc.yaw_rate)
        p = PlantModel.from_vehicle(sc.vehicle, 1).p[0]
        return rolling_state(p, theta=x0[S.THETA], theta_dot=sc.theta_dot, yaw_rate=sc.yaw_rate,
                             forward_speed=sc.forward_speed, flywheel_speed=sc.flywheel_speed)
    p = PlantModel.from_vehicle(sc.vehicle, 1).p[0]
    return rolling_state(p, theta=sc.theta, theta_dot=sc.theta_dot, yaw_rate=sc.yaw_rate,
                         forward_speed=sc.forward_speed, flywheel_speed=sc.flywheel_speed)


def simulate(sc: Scenario, *, settings: PlantSettings = PlantSettings(), log_rate: float | None = None) -> Trajectory:
    """Run a scenario open loop; logs at ``log_rate`` Hz (default: the vehicle's control rate)."""
    rate = sc.vehicle.control.rate if log_rate is None else log_rate
    period = 1.0 / rate
    k = int(round(sc.duration / period))
    model = PlantModel.from_vehicle(sc.vehicle, 1)
    plant = Plant(model, settings, servo=(sc.servo,) * 3)
    plant.reset(initial_state(sc))
    cmd = np.array([sc.command])
    t = np.arange(k + 1) * period
    X = np.empty((k + 1, S.NX))
    slip = np.zeros(k + 1, dtype=bool)
    tau = np.zeros((k + 1, 3))
    X[0] = plant.x[0]
    for i in range(1, k + 1):
        x, sl = plant.step(cmd, period)
        X[i] = x[0]
        slip[i] = sl[0]
        tau[i] = plant.aux.tau[0]
    tau[0] = tau[1] if k else 0.0
    return Trajectory(t=t, x=X, slipping=slip, tau=tau)
