"""Vehicle files: presets load, round-trip, and every validation rule rejects a bad file.

Each bad file is a preset with one change, written as TOML to ``tmp_path``; the
error must be a :class:`VehicleError` (an InputError) whose message names the
file, the field and the offending value as ``<file>: <field> = <value>: <why>``.
"""
from __future__ import annotations

import copy
import dataclasses
import json
import math
import tomllib

import pytest

from plants.checks import InputError
from plants.vehicle import PRESETS, Vehicle, VehicleError, load_vehicle, preset_path, to_dict


# --- a tiny TOML writer (enough for vehicle files) ---------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v)          # nan, inf, -inf are TOML floats too
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {v!r} as TOML")


def _dump_toml(d: dict) -> str:
    lines = []

    def table(prefix, t):
        scalars = {k: v for k, v in t.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in t.items() if isinstance(v, dict)}
        if prefix and (scalars or not subs):
            lines.append(f"[{prefix}]")
        lines.extend(f"{k} = {_toml_value(v)}" for k, v in scalars.items())
        for k, v in subs.items():
            table(f"{prefix}.{k}" if prefix else k, v)

    table("", d)
    return "\n".join(lines) + "\n"


_DELETE = object()


def _preset_dict(name="reference") -> dict:
    return tomllib.loads(preset_path(name).read_text())


def _write(tmp_path, changes: dict, name="reference", filename="bad.toml"):
    """Write preset ``name`` with dotted-path ``changes`` (value _DELETE removes the key)."""
    d = copy.deepcopy(_preset_dict(name))
    for path, val in changes.items():
        node = d
        *head, last = path.split(".")
        for p in head:
            node = node.setdefault(p, {})
        if val is _DELETE:
            del node[last]
        else:
            node[last] = val
    path = tmp_path / filename
    path.write_text(_dump_toml(d))
    return path


def _error(path) -> str:
    with pytest.raises(VehicleError) as exc:
        load_vehicle(path)
    assert isinstance(exc.value, InputError) and isinstance(exc.value, ValueError)
    return str(exc.value)


# --- good files ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", PRESETS)
def test_presets_load_with_their_numbers(name):
    v = load_vehicle(name)
    raw = _preset_dict(name)
    assert v.name == raw["name"] == name
    assert v.chassis.mass == raw["chassis"]["mass"]
    assert v.flywheel.axial_inertia == raw["flywheel"]["axial_inertia"]
    assert v.wheels.radius == raw["wheels"]["radius"]
    assert v.motors.wheel.torque_limit == raw["motors"]["wheel"]["torque_limit"]
    assert v.encoders.counts_per_rev == raw["encoders"]["counts_per_rev"]
    assert v.total_mass == pytest.approx(raw["chassis"]["mass"] + raw["flywheel"]["mass"] + 2 * raw["wheels"]["mass"])
    assert v.control_period == pytest.approx(1.0 / raw["control"]["rate"])


@pytest.mark.parametrize("name", PRESETS)
def test_written_file_round_trips(tmp_path, name):
    path = tmp_path / f"{name}.toml"
    path.write_text(_dump_toml(to_dict(load_vehicle(name))))
    again = load_vehicle(path)
    assert again.source == str(path)
    assert dataclasses.replace(again, source="x") == dataclasses.replace(load_vehicle(name), source="x")
    # The writer is exercised too: the file parses back to the preset's own table.
    assert tomllib.loads(path.read_text()) == _preset_dict(name)


def test_load_vehicle_passes_a_vehicle_through():
    v = load_vehicle("reference")
    assert load_vehicle(v) is v


def test_replace_changes_one_field_and_revalidates():
    v = load_vehicle("reference")
    w = v.replace(**{"chassis.mass": 3.1, "flywheel.position": (0.0, 0.0, 0.1)})
    assert w.chassis.mass == 3.1 and w.flywheel.position == (0.0, 0.0, 0.1)
    assert v.chassis.mass == 2.8                        # frozen original untouched
    with pytest.raises(VehicleError, match=r"chassis\.mass = -3\.0: must be > 0"):
        v.replace(**{"chassis.mass": -3.0})


def test_direct_construction_also_rejects_inf_and_nan():
    v = load_vehicle("reference")
    with pytest.raises(VehicleError, match=r"chassis\.mass = inf"):
        dataclasses.replace(v, chassis=dataclasses.replace(v.chassis, mass=math.inf))
    with pytest.raises(VehicleError, match=r"motors\.wheel\.torque_limit = nan"):
        dataclasses.replace(v, motors=dataclasses.replace(
            v.motors, wheel=dataclasses.replace(v.motors.wheel, torque_limit=math.nan)))


# --- bad files: every rule ----------------------------------------------------------------

# (changes, field named in the message, value text in the message, reason fragment)
BAD = {
    # missing keys, top level and in a section
    "missing top-level section": ({"ground": _DELETE}, "ground", "None", "missing"),
    "missing top-level scalar": ({"gravity": _DELETE}, "gravity", "None", "missing"),
    "missing key in section": ({"chassis.mass": _DELETE}, "chassis.mass", "None", "missing"),
    "missing motor": ({"motors.flywheel": _DELETE}, "motors.flywheel", "None", "missing"),
    "missing key in motor": ({"motors.wheel.speed_limit": _DELETE}, "motors.wheel.speed_limit", "None", "missing"),
    # unknown keys, top level and in sections
    "unknown top-level key": ({"colour": "red"}, "colour", "'red'", "unknown key"),
    "unknown key in section": ({"chassis.colour": 1.0}, "chassis.colour", "1.0", "unknown key"),
    "unknown motor": ({"motors.arm": {"torque_limit": 1.0}}, "motors.arm", "{'torque_limit': 1.0}", "unknown key"),
    "unknown key in motor": ({"motors.wheel.gear": 3.0}, "motors.wheel.gear", "3.0", "unknown key"),
    # non-positive mass / inertia / radius / rate
    "negative chassis mass": ({"chassis.mass": -1.0}, "chassis.mass", "-1.0", "must be > 0"),
    "zero flywheel mass": ({"flywheel.mass": 0.0}, "flywheel.mass", "0.0", "must be > 0"),
    "zero chassis inertia": ({"chassis.inertia": [0.0, 0.015867, 0.012133]}, "chassis.inertia[0]", "0.0", "must be > 0"),
    "negative chassis inertia": ({"chassis.inertia": [0.018853, 0.015867, -0.01]}, "chassis.inertia[2]", "-0.01",
                                 "must be > 0"),
    "negative rotor inertia": ({"flywheel.axial_inertia": -0.0015}, "flywheel.axial_inertia", "-0.0015", "must be > 0"),
    "zero wheel radius": ({"wheels.radius": 0.0}, "wheels.radius", "0.0", "must be > 0"),
    "negative half track": ({"wheels.half_track": -0.15}, "wheels.half_track", "-0.15", "must be > 0"),
    "zero imu rate": ({"imu.rate": 0.0}, "imu.rate", "0.0", "must be > 0"),
    "negative control rate": ({"control.rate": -500.0}, "control.rate", "-500.0", "must be > 0"),
    "zero encoder counts": ({"encoders.counts_per_rev": 0}, "encoders.counts_per_rev", "0", "must be > 0"),
    "zero friction": ({"ground.friction": 0.0}, "ground.friction", "0.0", "must be > 0"),
    # NaN and inf
    "nan mass": ({"chassis.mass": math.nan}, "chassis.mass", "nan", "finite"),
    "nan in a vector": ({"chassis.com": [0.0, math.nan, 0.11]}, "chassis.com[1]", "nan", "finite"),
    "inf gravity": ({"gravity": math.inf}, "gravity", "inf", "finite"),
    "inf motor torque": ({"motors.wheel.torque_limit": math.inf}, "motors.wheel.torque_limit", "inf", "finite"),
    "-inf radius": ({"wheels.radius": -math.inf}, "wheels.radius", "-inf", "finite"),
    # rigid-body triangle inequalities
    "chassis triangle inequality": ({"chassis.inertia": [0.05, 0.02, 0.02]}, "chassis.inertia[0]", "0.05",
                                    "triangle inequality"),
    "chassis triangle inequality (z)": ({"chassis.inertia": [0.01, 0.01, 0.03]}, "chassis.inertia[2]", "0.03",
                                        "triangle inequality"),
    "flywheel triangle inequality": ({"flywheel.axial_inertia": 0.002, "flywheel.transverse_inertia": 0.0009},
                                     "flywheel.axial_inertia", "0.002", "triangle inequality"),
    "wheel triangle inequality": ({"wheels.axial_inertia": 0.001}, "wheels.axial_inertia", "0.001",
                                  "triangle inequality"),
    # geometry: CoM and rotor inside the hull, hull non-degenerate
    "CoM above the hull": ({"chassis.com": [0.0, 0.0, 0.5]}, "chassis.com[2]", "0.5", "outside the hull"),
    "CoM beside the hull": ({"chassis.com": [0.0, -0.2, 0.11]}, "chassis.com[1]", "-0.2", "outside the hull"),
    "rotor outside the hull": ({"flywheel.position": [0.1, 0.0, 0.12]}, "flywheel.position[0]", "0.1",
                               "outside the hull"),
    "inverted hull": ({"chassis.hull_max": [0.07, -0.1, 0.22]}, "chassis.hull_max[1]", "-0.1", "must exceed"),
    # speeds and rates
    "nominal flywheel speed above max": ({"flywheel.nominal_speed": 1300.0}, "flywheel.nominal_speed", "1300.0",
                                         "exceeds flywheel.max_speed"),
    "imu slower than control": ({"imu.rate": 200.0}, "imu.rate", "200.0", "at least control.rate"),
    # wrong types
    "string mass": ({"chassis.mass": "heavy"}, "chassis.mass", "'heavy'", "must be a number"),
    "boolean mass": ({"flywheel.mass": True}, "flywheel.mass", "True", "must be a number"),
    "short vector": ({"chassis.com": [0.0, 0.11]}, "chassis.com", "[0.0, 0.11]", "list of 3 numbers"),
    "scalar for vector": ({"flywheel.position": 0.12}, "flywheel.position", "0.12", "list of 3 numbers"),
    "string in vector": ({"imu.position": [0.0, "a", 0.05]}, "imu.position[1]", "'a'", "must be a number"),
    "float counts": ({"encoders.counts_per_rev": 2048.5}, "encoders.counts_per_rev", "2048.5", "must be an integer"),
    "numeric name": ({"name": 5}, "name", "5", "non-empty string"),
    "empty name": ({"name": ""}, "name", "''", "non-empty string"),
    "section not a table": ({"ground": 0.8}, "ground", "0.8", "must be a table"),
    "motors not a table": ({"motors": 1.2}, "motors", "1.2", "must be a table"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_file_names_file_field_and_value(tmp_path, case):
    changes, field, value, why = BAD[case]
    path = _write(tmp_path, changes)
    msg = _error(path)
    assert msg.startswith(f"{path}: "), msg
    assert f"{field} = {value}" in msg, msg
    assert why in msg, msg


# Every field the schema requires to be strictly positive, written out here (not read from
# vehicle.py) so that dropping a rule from the loader fails this test.
POSITIVE_FIELDS = [
    "gravity", "chassis.mass", "flywheel.mass", "flywheel.axial_inertia", "flywheel.transverse_inertia",
    "flywheel.max_speed", "flywheel.nominal_speed", "wheels.radius", "wheels.half_track", "wheels.mass",
    "wheels.axial_inertia", "wheels.transverse_inertia", "motors.wheel.torque_limit", "motors.wheel.speed_limit",
    "motors.flywheel.torque_limit", "motors.flywheel.speed_limit", "ground.friction", "imu.rate",
    "imu.gyro_noise_density", "imu.gyro_bias_instability", "imu.gyro_range", "imu.accel_noise_density",
    "imu.accel_range", "encoders.counts_per_rev", "control.rate",
]


@pytest.mark.parametrize("field", POSITIVE_FIELDS)
@pytest.mark.parametrize("sign", [0, -1])
def test_every_positive_field_rejects_zero_and_negative(tmp_path, field, sign):
    raw = _preset_dict()
    node = raw
    for p in field.split("."):
        node = node[p]
    bad = sign * node if sign else type(node)(0)
    msg = _error(_write(tmp_path, {field: bad}))
    assert f"{field} = {bad!r}: must be > 0" in msg, msg


def test_not_toml_names_the_file(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("name = \"x\"\n[chassis\nmass = 1\n")
    msg = _error(path)
    assert msg.startswith(str(path)) and "not valid TOML" in msg


def test_not_utf8_is_an_input_error(tmp_path):
    path = tmp_path / "binary.toml"
    path.write_bytes(b"\xff\xfe\x00name")
    msg = _error(path)
    assert msg.startswith(str(path)) and "UTF-8" in msg


def test_missing_file_lists_the_presets(tmp_path):
    msg = _error(tmp_path / "nope.toml")
    assert "nope.toml" in msg and "reference" in msg and "paper-prototype" in msg


def test_vehicle_is_frozen():
    v = load_vehicle("reference")
    with pytest.raises(dataclasses.FrozenInstanceError):
        v.chassis.mass = 1.0          # type: ignore[misc]
    assert isinstance(v, Vehicle)
