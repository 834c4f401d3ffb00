"""``tiltup design``: text with units, --json keys and values against the Python API, the --out artefact
(atomic, loadable, = the design), bad design files → exit 2 with one line, and paper-prototype.

Each preset is designed once per module (in-process ``main``) to keep the file fast.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import tomllib

import numpy as np
import pytest

from controllers.design import BalanceDesign, DesignSettings, inputs_hash, load_design_settings
from controllers.lqr import bryson_weights, lqr_design
from plants.linearise import linearise, operating_point
from plants.vehicle import load_vehicle
from verification.cli import main

KEYS = ("open_loop_poles", "closed_loop_poles", "K", "state_names", "input_names", "margins", "validity_angle_deg")


# Default weights and checks on a coarser grid (the full default grid is checked in test_schedule.py,
# and end to end by the slow test below).
SMALL_GRID = "[schedule]\nyaw_rate = [-8.0, -6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0]\nflywheel_speed_factor = [0.5, 1.0, 1.2]\n"


@pytest.fixture(scope="module")
def reference_run(tmp_path_factory):
    """The reference with default weights and checks on SMALL_GRID, once: (exit code, stdout, out dir)."""
    out = tmp_path_factory.mktemp("design_out")
    grid = out.parent / "small_grid.toml"
    grid.write_text(SMALL_GRID)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["design", "reference", "--design", str(grid), "--json", "--out", str(out)])
    return rc, buf.getvalue(), out


def test_json_keys_and_values(reference_run):
    rc, text, _ = reference_run
    assert rc == 0
    data = json.loads(text)
    for k in KEYS:
        assert k in data
    assert data["state_names"] == ["s", "theta", "v", "theta_dot", "yaw_rate", "flywheel_speed"]
    assert data["input_names"] == ["tau_wheel_left", "tau_wheel_right", "tau_flywheel"]
    # Open loop at Ω = 0: [re, im] pairs in rad/s, exactly one unstable (the pitch pole).
    ol = np.array(data["open_loop_poles"])
    assert ol.shape == (6, 2)
    assert np.sum(ol[:, 0] > 1e-9) == 1
    assert data["pitch_pole"] == pytest.approx(12.9316, abs=1e-3)
    # Closed loop stable; K equals an independent dlqr with the reported Bryson weights.
    cl = np.array(data["closed_loop_poles"])
    assert np.all(cl[:, 0] < 0)
    W = bryson_weights(data["state_max"], data["input_max"])
    res = lqr_design(linearise("reference").discrete, W.Q, W.R)
    np.testing.assert_allclose(np.array(data["K"]), res.K, rtol=1e-9, atol=1e-12)
    for name in data["input_names"]:
        m = data["margins"][name]
        assert set(m) >= {"gain_margin_lower", "gain_margin_upper", "phase_margin_deg", "delay_margin_s"}
    assert data["margins"]["tau_wheel_left"]["delay_margin_s"] > 2 * 0.002
    # Validity angle pinned for the reference (5 % pitch error, 1 s, 1° steps).
    assert data["validity_angle_deg"] == 31.0        # pinned (s excursion 2 m; 25° with 0.5 m)
    assert data["hold"]["nominal_held"] and data["hold"]["catch_held"]
    assert data["schedule"]["midpoints_unstable_elsewhere"] == 0
    assert data["schedule"]["nodes"] == 27
    assert data["checks_passed"] is True


@pytest.mark.slow
def test_full_default_design_end_to_end(capsys):
    """``tiltup design reference`` exactly as documented (default grid 33 × 8)."""
    assert main(["design", "reference", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    s = data["schedule"]
    assert s["nodes"] == 264 and s["midpoints"] == 711
    assert s["midpoints_unstable_elsewhere"] == 0 and s["midpoints_stable"] >= 680
    assert data["validity_angle_deg"] == 31.0 and data["checks_passed"] is True


def test_out_writes_the_artefact_atomically(reference_run):
    _, text, out = reference_run
    files = sorted(p.name for p in out.iterdir())
    assert files == ["design.json"]                      # no temporary left behind
    art = json.loads((out / "design.json").read_text())
    assert art["report"] == json.loads(text)
    d = BalanceDesign.from_dict(art)
    art.pop("report")
    assert d.to_dict() == art
    assert d.inputs_hash == inputs_hash(load_vehicle("reference"), DesignSettings.from_dict(tomllib.loads(SMALL_GRID)))
    # The artefact's nodes are independent LQRs at those points (S for the handover set included).
    W = bryson_weights(d.state_max, d.input_max)
    for i, j in ((6, 1), (1, 2)):
        lin = linearise("reference", operating_point("reference", d.schedule.yaw_rate[i], d.schedule.flywheel_speed[j]))
        res = lqr_design(lin.discrete, W.Q, W.R)
        np.testing.assert_allclose(d.schedule.K[i, j], res.K, rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(d.schedule.S[i, j], res.S, rtol=1e-8)


def test_text_output_has_units(capsys, tmp_path):
    small = tmp_path / "small.toml"
    small.write_text("[schedule]\nyaw_rate = [-6.0, 0.0, 6.0]\nflywheel_speed_factor = [1.0]\n"
                     "[validity]\nmax_angle_deg = 12.0\nstep_deg = 4.0\nhorizon = 0.3\n"
                     "[hold]\nduration = 0.6\nyaw_rates = [0.0]\npitch_rates = [0.0]\n")
    rc = main(["design", "reference", "--design", str(small)])
    out = capsys.readouterr().out
    assert rc == 0
    for piece in ("open-loop poles", "(rad/s)", "+12.93", "N m/(rad)", "closed-loop poles (rad/s)", "dB", "deg at",
                  "ms (", "samples)", "flywheel-speed nodes", "validity", "up to 12 deg", "held"):
        assert piece in out, piece


def test_paper_prototype_designs_and_reports(capsys, tmp_path):
    small = tmp_path / "small.toml"
    small.write_text("[schedule]\nyaw_rate = [-6.0, -3.0, 0.0, 3.0, 6.0]\nflywheel_speed_factor = [0.5, 1.0, 1.2]\n"
                     "[hold]\nduration = 1.0\nyaw_rates = [0.0]\npitch_rates = [0.0]\n")
    rc = main(["design", "paper-prototype", "--design", str(small), "--json"])
    assert rc == 0
    data = json.loads(capsys.readouterr().out)
    ol = np.array(data["open_loop_poles"])
    assert np.sum(ol[:, 0] > 1e-9) == 1
    assert data["pitch_pole"] == pytest.approx(10.2528, abs=1e-3)
    assert np.all(np.array(data["closed_loop_poles"])[:, 0] < 0)
    # Validity angle pinned for the paper prototype.
    assert data["validity_angle_deg"] == 31.0        # pinned (27° with a 0.5 m s excursion)
    assert data["schedule"]["midpoints_unstable_elsewhere"] == 0


@pytest.mark.parametrize("text, piece", [
    ("[state_max]\ntheta = 0.0\n", "state_max.theta = 0.0: must be > 0"),
    ("[input_max]\ntau_flywheel = 'big'\n", "input_max.tau_flywheel = 'big': must be a finite number"),
    ("[schedule]\nyaw_rate = []\n", "schedule.yaw_rate = []: must be a non-empty list"),
    ("method = 3\n", "method = 3: must be one of"),
    ("[mpc\n", "not valid TOML"),
])
def test_bad_design_file_exits_2_with_one_line(text, piece, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    out_dir = tmp_path / "out"
    rc = main(["design", "reference", "--design", str(bad), "--out", str(out_dir)])
    cap = capsys.readouterr()
    assert rc == 2
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in cap.err
    assert str(bad) in lines[0] and piece in lines[0]
    assert cap.out == ""
    assert not out_dir.exists()


def test_impossible_design_exits_2_naming_the_cause(tmp_path, capsys):
    """A schedule node on the curve where the base speed is uncontrollable: no LQR exists there."""
    from scipy.optimize import brentq
    from controllers.schedule import base_controllability
    from plants.linearise import operating_point
    nom = 1047.2

    def c(om):
        lin = linearise("reference", operating_point("reference", om, nom), discrete=False)
        return base_controllability(lin.continuous.A, lin.continuous.B)

    om_c = brentq(c, 2.0, 3.5, xtol=1e-13)
    bad = tmp_path / "oncurve.toml"
    bad.write_text(f"[schedule]\nyaw_rate = [{om_c!r}]\nflywheel_speed = [{nom!r}]\n")
    assert load_design_settings(bad).yaw_rate_nodes == (om_c,)
    rc = main(["design", "reference", "--design", str(bad)])
    cap = capsys.readouterr()
    assert rc == 2
    line = cap.err.strip()
    assert "\n" not in line
    assert "schedule node yaw_rate" in line and "not stabilisable" in line and "marginally stable" in line
    assert not math.isnan(om_c)


def test_report_sections_can_be_appended(tmp_path, capsys):
    """The hook later steps use (e.g. the MPC): a registered section's dict and lines appear."""
    from verification import cmd_design

    def extra(ctx):
        return {"extra_section": {"K00": float(ctx.design.lqr.K[0, 0])}}, ["extra section: K[0, 0] = %.4g" % ctx.design.lqr.K[0, 0]]

    small = tmp_path / "small.toml"
    small.write_text("[schedule]\nyaw_rate = [0.0]\nflywheel_speed_factor = [1.0]\n"
                     "[validity]\nmax_angle_deg = 4.0\nstep_deg = 2.0\nhorizon = 0.2\n"
                     "[hold]\nduration = 0.5\nyaw_rates = [0.0]\npitch_rates = [0.0]\n")
    saved = list(cmd_design.SECTIONS)
    try:
        cmd_design.register_section("extra", extra, after="lqr")
        assert [s.name for s in cmd_design.SECTIONS][:3] == ["open_loop", "lqr", "extra"]
        assert main(["design", "reference", "--design", str(small), "--json"]) == 0
        data = json.loads(capsys.readouterr().out)
        assert data["extra_section"]["K00"] == pytest.approx(data["K"][0][0])
        assert main(["design", "reference", "--design", str(small)]) == 0
        assert "extra section: K[0, 0]" in capsys.readouterr().out
    finally:
        cmd_design.SECTIONS[:] = saved
