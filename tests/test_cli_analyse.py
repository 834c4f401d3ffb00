"""``tiltup analyse`` as a user runs it: a subprocess, JSON on stdout, one-line errors, exit codes.

The process runs in ``tmp_path`` so nothing depends on the repository being the working directory.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from plants.reduced import analyse

REQUIRED_KEYS = {
    "liftoff_lhs", "liftoff_rhs", "liftoff_margin", "reaches_switch_angle", "switching_time_s",
    "first_rise_time_s", "yaw_rate_window", "binding_limit", "inertias",
}


def _tiltup(cwd, *args, timeout=120):
    return subprocess.run([sys.executable, "-m", "verification.cli", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout)


def _assert_one_line_error(p, *fragments):
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert p.stdout == ""
    assert "Traceback" not in p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and p.stderr.endswith("\n"), p.stderr
    for frag in fragments:
        assert frag in lines[0], (frag, lines[0])
    return lines[0]


def test_analyse_reference_json(tmp_path):
    p = _tiltup(tmp_path, "analyse", "reference", "--json")
    assert p.returncode == 0, p.stderr
    assert "Traceback" not in p.stderr
    out = json.loads(p.stdout)                  # strict JSON: one object, nothing else on stdout
    assert REQUIRED_KEYS <= out.keys()
    a = analyse("reference")                     # the same numbers as the Python API
    assert out["liftoff_margin"] == pytest.approx(out["liftoff_lhs"] / out["liftoff_rhs"])
    assert out["liftoff_lhs"] == pytest.approx(a.liftoff_lhs) and out["liftoff_rhs"] == pytest.approx(a.liftoff_rhs)
    assert out["reaches_switch_angle"] is True
    lo, hi = out["yaw_rate_window"]
    assert lo < out["yaw_rate"] < hi and [lo, hi] == pytest.approx(list(a.yaw_rate_window))
    assert 0 < out["first_rise_time_s"] and 0 < out["switching_time_s"] < out["first_rise_time_holding_s"]
    assert out["binding_limit"] == a.binding_limit
    assert {"m", "h", "I1", "I2", "I3", "I0p", "I1p", "J", "dI"} <= out["inertias"].keys()
    assert out["inertias"]["m"] == pytest.approx(3.3)


def test_analyse_paper_prototype_at_the_papers_speeds(tmp_path):
    args = ("analyse", "paper-prototype", "--wheel-speed", "50.51", "--flywheel-speed", "628.319")
    p = _tiltup(tmp_path, *args, "--json")
    assert p.returncode == 0, p.stderr
    out = json.loads(p.stdout)
    assert f"{out['liftoff_lhs']:.4g}" == "3.174e+04" and f"{out['liftoff_rhs']:.4g}" == "2.911e+04"
    assert round(out["liftoff_margin"], 3) == 1.090
    assert out["reaches_switch_angle"] is False and out["switching_time_s"] is None
    assert out["first_rise_time_s"] is None and out["yaw_rate_window"] is None
    assert all(v is None or math.isfinite(v) for v in out["limits"].values())
    # the human table carries units and the verdict names the terms that stop it
    p = _tiltup(tmp_path, *args)
    assert p.returncode == 0, p.stderr
    assert "rad/s" in p.stdout and "N m" in p.stdout and "kg m^2" in p.stdout
    last = p.stdout.strip().splitlines()[-1]
    assert "satisfies eq. 24" in last and "yaw centrifugal term" in last and "O-holding moment" in last


def test_bad_vehicle_file_is_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    from plants.vehicle import preset_path
    bad.write_text(preset_path("reference").read_text().replace("mass = 2.8", "mass = -2.8"))
    line = _assert_one_line_error(_tiltup(tmp_path, "analyse", str(bad), "--json"),
                                  str(bad), "chassis.mass = -2.8", "must be > 0")
    assert line.startswith("tiltup analyse: error: ")


@pytest.mark.parametrize("kind", ["missing", "not-toml", "not-utf8", "nan-speed"])
def test_other_bad_input_is_one_line_exit_2(tmp_path, kind):
    if kind == "missing":
        _assert_one_line_error(_tiltup(tmp_path, "analyse", "no-such-vehicle"), "no-such-vehicle", "presets")
    elif kind == "not-toml":
        f = tmp_path / "x.toml"
        f.write_text("[chassis\n")
        _assert_one_line_error(_tiltup(tmp_path, "analyse", str(f)), str(f), "not valid TOML")
    elif kind == "not-utf8":
        f = tmp_path / "x.toml"
        f.write_bytes(b"\xff\xfe\x00")
        _assert_one_line_error(_tiltup(tmp_path, "analyse", str(f)), str(f), "UTF-8")
    else:
        _assert_one_line_error(_tiltup(tmp_path, "analyse", "reference", "--wheel-speed", "nan"), "wheel_speed")
