"""Vehicle files: the TOML description of one robot, parsed into frozen dataclasses.

Units are SI throughout (m, kg, s, rad, N, N m); angular rates in rad/s.

Frames (fixed by the header of ``presets/reference.toml``): the origin O is the
midpoint of the wheel axle; body z runs along the body's long axis (up when
upright), body y along the axle toward the left wheel, x = y × z (forward).
Pitch θ is the angle of body z from the vertical, positive when the top leans
toward +x; θ = +π/2 is lying on the front (+x) face.

Wherever tiltup asks for a vehicle, the user gives either a preset name
(``reference``, ``paper-prototype``) or a path to a TOML file.  Every
validation error is a :class:`VehicleError` whose message names the file, the
field and the value, e.g. ``bad.toml: chassis.mass = -1.0: must be > 0``.
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path

import numpy as np

from .checks import InputError

PRESETS = ("reference", "paper-prototype")


class VehicleError(InputError):
    """A vehicle file that cannot be used; the message names file, field and value."""


def _vec(v) -> tuple[float, float, float]:
    return tuple(float(x) for x in v)


@dataclass(frozen=True)
class Chassis:
    """Everything that pitches with the body, the flywheel rotor excluded."""
    mass: float                                  #: kg
    com: tuple[float, float, float]              #: m, from O in body axes
    inertia: tuple[float, float, float]          #: kg m², principal about the chassis CoM, body axes
    hull_min: tuple[float, float, float]         #: m, box hull lower corner, body axes
    hull_max: tuple[float, float, float]         #: m, box hull upper corner, body axes


@dataclass(frozen=True)
class Flywheel:
    """Rotor spinning about body z, driven by a motor fixed to the chassis."""
    mass: float                                  #: kg
    position: tuple[float, float, float]         #: m, rotor centre from O, body axes
    axial_inertia: float                         #: kg m², about the spin axis (paper I'_1)
    transverse_inertia: float                    #: kg m², about a diameter through its own CoM
    max_speed: float                             #: rad/s, relative to the chassis
    nominal_speed: float                         #: rad/s, relative to the chassis


@dataclass(frozen=True)
class Wheels:
    """Two identical wheels on the axle at y = ±half_track."""
    radius: float                                #: m (paper r)
    half_track: float                            #: m (paper d; axle length 2d)
    mass: float                                  #: kg, each
    axial_inertia: float                         #: kg m², each, about the axle
    transverse_inertia: float                    #: kg m², each, about a diameter


@dataclass(frozen=True)
class Motor:
    torque_limit: float                          #: N m
    speed_limit: float                           #: rad/s, relative to the chassis


@dataclass(frozen=True)
class Motors:
    wheel: Motor                                 #: each wheel motor, torque between chassis and wheel
    flywheel: Motor                              #: flywheel motor, torque between chassis and rotor


@dataclass(frozen=True)
class Ground:
    friction: float                              #: Coulomb coefficient μ (wheels and hull), dimensionless


@dataclass(frozen=True)
class Imu:
    position: tuple[float, float, float]         #: m, from O, body axes
    rate: float                                  #: Hz, sample rate
    gyro_noise_density: float                    #: rad/s/√Hz
    gyro_bias_instability: float                 #: rad/s
    gyro_range: float                            #: rad/s, ± full scale
    accel_noise_density: float                   #: m/s²/√Hz
    accel_range: float                           #: m/s², ± full scale


@dataclass(frozen=True)
class Encoders:
    counts_per_rev: int                          #: counts per wheel revolution, after quadrature


@dataclass(frozen=True)
class Control:
    rate: float                                  #: Hz, controller loop rate


@dataclass(frozen=True)
class Vehicle:
    """One robot.  ``source`` is the file it came from (for error messages)."""
    name: str
    gravity: float                               #: m/s²
    chassis: Chassis
    flywheel: Flywheel
    wheels: Wheels
    motors: Motors
    ground: Ground
    imu: Imu
    encoders: Encoders
    control: Control
    source: str = "<memory>"

    def __post_init__(self):
        _validate(self)

    # Derived quantities used everywhere -------------------------------------------------
    @property
    def control_period(self) -> float:
        """s, one controller step."""
        return 1.0 / self.control.rate

    @property
    def total_mass(self) -> float:
        """kg, chassis + flywheel + both wheels."""
        return self.chassis.mass + self.flywheel.mass + 2 * self.wheels.mass

    def replace(self, **changes) -> "Vehicle":
        """A copy with dotted-path changes, e.g. ``replace(**{"chassis.mass": 3.0})``."""
        return from_dict(_set_paths(to_dict(self), changes), source=self.source + " (modified)")


# --- schema -------------------------------------------------------------------------------

_SECTIONS = {
    "chassis": Chassis, "flywheel": Flywheel, "wheels": Wheels, "ground": Ground,
    "imu": Imu, "encoders": Encoders, "control": Control,
}
_VECTORS = {"com", "hull_min", "hull_max", "position", "inertia"}
# Fields that must be strictly positive.
_POSITIVE = {
    "gravity", "chassis.mass", "flywheel.mass", "flywheel.axial_inertia", "flywheel.transverse_inertia",
    "flywheel.max_speed", "flywheel.nominal_speed", "wheels.radius", "wheels.half_track", "wheels.mass",
    "wheels.axial_inertia", "wheels.transverse_inertia", "motors.wheel.torque_limit",
    "motors.wheel.speed_limit", "motors.flywheel.torque_limit", "motors.flywheel.speed_limit",
    "ground.friction", "imu.rate", "imu.gyro_noise_density", "imu.gyro_bias_instability", "imu.gyro_range",
    "imu.accel_noise_density", "imu.accel_range", "encoders.counts_per_rev", "control.rate",
}


def _fail(src: str, field: str, value, why: str):
    raise VehicleError(f"{src}: {field} = {value!r}: {why}")


def _number(src, field, value):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        _fail(src, field, value, "must be a number")
    if not math.isfinite(value):
        _fail(src, field, value, "must be finite (no NaN or inf)")
    return float(value)


def _section(src, prefix, cls, table):
    if not isinstance(table, dict):
        _fail(src, prefix, table, "must be a table")
    names = [f.name for f in fields(cls)]
    for key in table:
        if key not in names:
            _fail(src, f"{prefix}.{key}", table[key], f"unknown key (expected one of {', '.join(names)})")
    kwargs = {}
    for name in names:
        path = f"{prefix}.{name}"
        if name not in table:
            _fail(src, path, None, "missing")
        v = table[name]
        if name in _VECTORS:
            if not isinstance(v, list) or len(v) != 3:
                _fail(src, path, v, "must be a list of 3 numbers")
            kwargs[name] = tuple(_number(src, f"{path}[{i}]", x) for i, x in enumerate(v))
        elif name == "counts_per_rev":
            if isinstance(v, bool) or not isinstance(v, int):
                _fail(src, path, v, "must be an integer")
            kwargs[name] = v
        else:
            kwargs[name] = _number(src, path, v)
    return cls(**kwargs)


def from_dict(data: dict, source: str = "<memory>") -> Vehicle:
    """Parse the TOML table of a vehicle file; raises :class:`VehicleError`."""
    src = source
    top = {"name", "gravity", "motors", *_SECTIONS}
    for key in data:
        if key not in top:
            _fail(src, key, data[key], f"unknown key (expected one of {', '.join(sorted(top))})")
    for key in top:
        if key not in data:
            _fail(src, key, None, "missing")
    if not isinstance(data["name"], str) or not data["name"]:
        _fail(src, "name", data["name"], "must be a non-empty string")
    motors = data["motors"]
    if not isinstance(motors, dict):
        _fail(src, "motors", motors, "must be a table")
    for key in motors:
        if key not in ("wheel", "flywheel"):
            _fail(src, f"motors.{key}", motors[key], "unknown key (expected wheel, flywheel)")
    for key in ("wheel", "flywheel"):
        if key not in motors:
            _fail(src, f"motors.{key}", None, "missing")
    parts = {k: _section(src, k, cls, data[k]) for k, cls in _SECTIONS.items()}
    return Vehicle(
        name=data["name"], gravity=_number(src, "gravity", data["gravity"]),
        motors=Motors(wheel=_section(src, "motors.wheel", Motor, motors["wheel"]),
                      flywheel=_section(src, "motors.flywheel", Motor, motors["flywheel"])),
        source=src, **parts)


def _get(v: Vehicle, path: str):
    obj = v
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def _validate(v: Vehicle) -> None:
    src = v.source
    # from_dict checks every number, but a Vehicle can also be built directly: inf passes "> 0".
    parts = [("", v), ("motors.wheel.", v.motors.wheel), ("motors.flywheel.", v.motors.flywheel)]
    parts += [(f"{name}.", getattr(v, name)) for name in _SECTIONS]
    for prefix, obj in parts:
        for f in fields(obj):
            val = getattr(obj, f.name)
            for i, x in enumerate(val if isinstance(val, tuple) else (val,)):
                if isinstance(x, float) and not math.isfinite(x):
                    where = prefix + f.name + (f"[{i}]" if isinstance(val, tuple) else "")
                    _fail(src, where, x, "must be finite (no NaN or inf)")
    for path in sorted(_POSITIVE):
        val = _get(v, path)
        if not (val > 0):
            _fail(src, path, val, "must be > 0")
    for i, val in enumerate(v.chassis.inertia):
        if not (val > 0):
            _fail(src, f"chassis.inertia[{i}]", val, "must be > 0")
    a, b, c = v.chassis.inertia
    for i, (p, q, s) in enumerate(((a, b, c), (b, c, a), (c, a, b))):
        if p > q + s:
            _fail(src, f"chassis.inertia[{i}]", p,
                  f"violates the triangle inequality ({p} > {q} + {s}): no rigid body has these principal inertias")
    lo, hi = v.chassis.hull_min, v.chassis.hull_max
    for i in range(3):
        if not lo[i] < hi[i]:
            _fail(src, f"chassis.hull_max[{i}]", hi[i], f"must exceed hull_min[{i}] = {lo[i]}")
    for i in range(3):
        if not lo[i] <= v.chassis.com[i] <= hi[i]:
            _fail(src, f"chassis.com[{i}]", v.chassis.com[i], f"lies outside the hull [{lo[i]}, {hi[i]}]")
    for i in range(3):
        if not lo[i] <= v.flywheel.position[i] <= hi[i]:
            _fail(src, f"flywheel.position[{i}]", v.flywheel.position[i], f"lies outside the hull [{lo[i]}, {hi[i]}]")
    if v.flywheel.nominal_speed > v.flywheel.max_speed:
        _fail(src, "flywheel.nominal_speed", v.flywheel.nominal_speed,
              f"exceeds flywheel.max_speed = {v.flywheel.max_speed}")
    if 2 * v.wheels.transverse_inertia < v.wheels.axial_inertia * (1 - 1e-9):
        _fail(src, "wheels.axial_inertia", v.wheels.axial_inertia,
              "violates the triangle inequality with 2 x wheels.transverse_inertia")
    if 2 * v.flywheel.transverse_inertia < v.flywheel.axial_inertia * (1 - 1e-9):
        _fail(src, "flywheel.axial_inertia", v.flywheel.axial_inertia,
              "violates the triangle inequality with 2 x flywheel.transverse_inertia")
    if v.imu.rate < v.control.rate:
        _fail(src, "imu.rate", v.imu.rate, f"must be at least control.rate = {v.control.rate}")


# --- loading ------------------------------------------------------------------------------

def preset_path(name: str) -> Path:
    """Path of a built-in preset."""
    return Path(str(resources.files("plants.presets").joinpath(f"{name}.toml")))


def load_vehicle(spec) -> Vehicle:
    """Load a vehicle from a preset name, a path, or pass a :class:`Vehicle` through."""
    if isinstance(spec, Vehicle):
        return spec
    spec = str(spec)
    path = preset_path(spec) if spec in PRESETS else Path(spec)
    if not path.is_file():
        raise VehicleError(f"{spec}: no such vehicle file or preset (presets: {', '.join(PRESETS)})")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise VehicleError(f"{path}: not valid TOML: {exc}") from None
    except UnicodeDecodeError as exc:   # TOML is UTF-8 by definition
        raise VehicleError(f"{path}: not valid TOML: not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise VehicleError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return from_dict(data, source=str(path) if spec not in PRESETS else spec)


def to_dict(v: Vehicle) -> dict:
    """The TOML table of ``v`` (inverse of :func:`from_dict`)."""
    def sec(obj):
        return {f.name: (list(getattr(obj, f.name)) if isinstance(getattr(obj, f.name), tuple) else getattr(obj, f.name))
                for f in fields(obj)}
    out = {"name": v.name, "gravity": v.gravity}
    for k in _SECTIONS:
        out[k] = sec(getattr(v, k))
    out["motors"] = {"wheel": sec(v.motors.wheel), "flywheel": sec(v.motors.flywheel)}
    return out


def _set_paths(d: dict, changes: dict) -> dict:
    import copy
    d = copy.deepcopy(d)
    for path, val in changes.items():
        node = d
        parts = path.split(".")
        for p in parts[:-1]:
            node = node[p]
        node[parts[-1]] = list(val) if isinstance(val, (tuple, np.ndarray)) else val
    return d
