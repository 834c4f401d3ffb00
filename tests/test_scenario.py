"""Open-loop scenarios and `tiltup simulate`: lift-off from lying, CSV output and bad input."""
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from plants import state as S
from plants.scenario import CSV_COLUMNS, ScenarioError, initial_state, load_scenario, resting_state, simulate
from plants.multibody import PlantModel, rhs
from plants.vehicle import load_vehicle

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "scenarios"


def test_rest_pose_is_static():
    for name in ("reference", "paper-prototype"):
        x = resting_state(name)
        assert math.radians(90) < x[S.THETA] < math.radians(95)
        xd, aux = rhs(x[None], np.zeros((1, 3)), np.ones((1, 2), bool), PlantModel.from_vehicle(name, 1))
        assert abs(xd[0, S.THETA_DOT]) < 1e-6
        v = load_vehicle(name)
        # Wheels and hull share the weight; the total is the weight.
        total = aux.normal.sum() + aux.hull_normal[0]
        assert total == pytest.approx(v.total_mass * v.gravity, rel=1e-3)
        assert aux.hull_normal[0] > 0.2 * total


def test_reference_lifts_off_and_paper_prototype_does_not():
    """Both lying, flywheel at nominal speed, wheels counter-rotated by speed servos."""
    ref = simulate(load_scenario(EXAMPLES / "reference_tiltup.toml"))
    th = ref.x[:, S.THETA]
    assert np.min(np.abs(th)) < math.radians(10)          # passes the switching angle
    assert ref.x[np.argmax(np.abs(th) < math.radians(10)), S.YAW_RATE] > 2.5   # at the commanded yaw
    pp = simulate(load_scenario(EXAMPLES / "paper_prototype_tiltup.toml"))
    thp = pp.x[:, S.THETA]
    assert np.min(thp) > math.radians(85)                 # never leaves the floor by more than 5°
    assert pp.slipping.mean() > 0.5                       # the wheels cannot even hold the yaw


def _write(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD = """vehicle = "reference"
duration = 0.1
[initial]
theta = 0.05
[torques]
wheel_left = 0.1
"""


@pytest.mark.parametrize("text, field", [
    (GOOD.replace("duration = 0.1", "duration = 0.1\ncolour = 1"), "colour"),
    (GOOD.replace("theta = 0.05", "tilt = 0.05"), "initial.tilt"),
    (GOOD.replace("wheel_left", "wheel_middle"), "torques.wheel_middle"),
    (GOOD.replace("duration = 0.1\n", ""), "duration"),
    (GOOD.replace("duration = 0.1", "duration = -1.0"), "duration"),
    (GOOD.replace("theta = 0.05", "theta = nan"), "initial.theta"),
    (GOOD + "[speed_setpoints]\nwheel_left = 1.0\n", "speed_setpoints"),
    (GOOD.replace('"reference"', '"no-such-vehicle"'), "no-such-vehicle"),
])
def test_bad_scenarios(tmp_path, text, field):
    p = _write(tmp_path, text)
    with pytest.raises(ScenarioError if field != "no-such-vehicle" else ValueError, match=field.replace(".", r"\.")):
        load_scenario(p)
    r = subprocess.run([sys.executable, "-m", "verification.cli", "simulate", str(p), "--out", str(tmp_path / "o.csv")],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert field in r.stderr
    assert not (tmp_path / "o.csv").exists()


def test_simulate_cli_writes_csv_and_plot(tmp_path):
    p = _write(tmp_path, GOOD)
    out, png = tmp_path / "t.csv", tmp_path / "t.png"
    r = subprocess.run([sys.executable, "-m", "verification.cli", "simulate", str(p), "--out", str(out), "--plot", str(png)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    header = out.read_text().splitlines()[0].split(",")
    assert tuple(header) == CSV_COLUMNS
    data = np.loadtxt(out, delimiter=",", skiprows=1)
    assert data.shape == (51, len(CSV_COLUMNS))       # 0.1 s at the 500 Hz control rate, plus t = 0
    assert data[0, 1] == pytest.approx(0.05)
    assert png.read_bytes()[:4] == b"\x89PNG"
    # Consistent with rolling at the start: wheel speeds follow from v, Ω, θ̇.
    sc = load_scenario(p)
    x0 = initial_state(sc)
    r_, d_ = sc.vehicle.wheels.radius, sc.vehicle.wheels.half_track
    assert x0[S.WL_SPEED] == pytest.approx((x0[S.V] - d_ * x0[S.YAW_RATE]) / r_ - x0[S.THETA_DOT])
