"""Gain schedule (controllers/schedule.py) and balance design (controllers/design.py).

- gain(node) is the node design exactly; interpolation is bilinear and clamped (against a hand
  computation), batched = one by one;
- a node's gain equals an independent LQR at that operating point;
- the interpolated gains stabilise the linearisation at every midpoint of the default grid for both
  presets, except in cells crossed by the curve where the base speed is uncontrollable; on that curve
  no LQR exists (PBH), which is why;
- the artefact round-trips through JSON; the inputs hash changes with the vehicle and the settings;
- design files: defaults = Bryson on the vehicle's limits; bad fields are named;
- the saturated LQR holds the nominal vehicle from 10° and the schedule catches handover states on the
  nonlinear multibody plant.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from controllers.design import (POSITION_EXCURSION, BalanceDesign, DesignFileError, DesignSettings, design_balance, hold_check,
                                load_design_settings)
from controllers.lqr import DesignError, bryson_weights, lqr_design
from controllers.schedule import (GainSchedule, base_controllability, design_schedule, design_schedule_grid,
                                  midpoint_check,
                                  schedule_stability)
from plants.linearise import balance_dynamics, linearise, operating_point
from plants.reduced import SWITCH_ANGLE
from plants.vehicle import load_vehicle

PRESETS = ("reference", "paper-prototype")


@pytest.fixture(scope="module")
def designs():
    out = {}
    for name in PRESETS:
        v = load_vehicle(name)
        dyn = balance_dynamics(v)
        out[name] = (v, dyn, design_balance(v, dynamics=dyn))
    return out


def test_gain_at_nodes_is_the_node_design_and_interpolation_is_bilinear_clamped(designs):
    v, dyn, d = designs["reference"]
    sch = d.schedule
    A, B = np.meshgrid(sch.yaw_rate, sch.flywheel_speed, indexing="ij")
    K, xe, ue = sch.gain(A.ravel(), B.ravel())
    assert np.array_equal(K, sch.K.reshape(-1, 3, 6))
    assert np.array_equal(xe, sch.x_eq.reshape(-1, 6))
    assert np.array_equal(ue, sch.u_eq.reshape(-1, 3))
    assert np.array_equal(sch.lyapunov(A.ravel(), B.ravel()), sch.S.reshape(-1, 6, 6))
    # A point a quarter into a cell: hand-computed bilinear weights.
    i, j = 20, 3
    a = sch.yaw_rate[i] + 0.25 * (sch.yaw_rate[i + 1] - sch.yaw_rate[i])
    b = sch.flywheel_speed[j] + 0.5 * (sch.flywheel_speed[j + 1] - sch.flywheel_speed[j])
    want = (0.75 * 0.5 * sch.K[i, j] + 0.25 * 0.5 * sch.K[i + 1, j] + 0.75 * 0.5 * sch.K[i, j + 1]
            + 0.25 * 0.5 * sch.K[i + 1, j + 1])
    np.testing.assert_allclose(sch.gain([a], [b])[0][0], want, rtol=1e-12, atol=1e-15)
    # Clamped outside the grid: the edge node's values, no extrapolation.
    Kc = sch.gain([100.0, -100.0], [1e5, 1.0])[0]
    assert np.array_equal(Kc[0], sch.K[-1, -1]) and np.array_equal(Kc[1], sch.K[0, 0])
    # Batched = one by one.
    rng = np.random.default_rng(np.random.SeedSequence(7, spawn_key=(0,)))
    qa = rng.uniform(-9, 9, 6)
    qb = rng.uniform(400, 1300, 6)
    Kb = sch.gain(qa, qb)[0]
    for k in range(6):
        assert np.array_equal(Kb[k], sch.gain(qa[k:k + 1], qb[k:k + 1])[0][0])
    # The nominal design is the node at (0, nominal).
    i0 = int(np.flatnonzero(sch.yaw_rate == 0.0)[0])
    j0 = int(np.flatnonzero(np.isclose(sch.flywheel_speed, v.flywheel.nominal_speed, rtol=1e-12))[0])
    np.testing.assert_allclose(sch.K[i0, j0], d.lqr.K, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sch.S[i0, j0], d.lqr.S, rtol=1e-9, atol=1e-12)


def test_node_gain_equals_independent_lqr_at_that_point(designs):
    v, dyn, d = designs["reference"]
    sch = d.schedule
    W = bryson_weights(d.state_max, d.input_max)
    for i, j in ((26, 5), (4, 0)):
        om, wf = sch.yaw_rate[i], sch.flywheel_speed[j]
        lin = linearise(v, operating_point(v, om, wf))
        res = lqr_design(lin.discrete, W.Q, W.R)
        np.testing.assert_allclose(sch.K[i, j], res.K, rtol=1e-8, atol=1e-12)
        assert np.max(np.abs(sch.poles[i, j])) < 1


def test_grid_covers_handover_yaw_rates_both_signs_and_flywheel_range(designs):
    v, _, d = designs["reference"]
    sch = d.schedule
    assert sch.yaw_rate[0] <= -6 and sch.yaw_rate[-1] >= 6
    np.testing.assert_allclose(sch.yaw_rate, -sch.yaw_rate[::-1])
    nom = v.flywheel.nominal_speed
    assert sch.flywheel_speed[0] <= 0.5 * nom * (1 + 1e-12) and sch.flywheel_speed[-1] >= 1.2 * nom * (1 - 1e-12)


@pytest.mark.parametrize("name", PRESETS)
def test_interpolated_gains_stabilise_midpoints_except_where_base_uncontrollable(name, designs):
    v, dyn, d = designs[name]
    mc = midpoint_check(d.schedule, v, dynamics=dyn)
    assert mc.growth.size == (2 * 33 - 1) * (2 * 8 - 1) - 33 * 8
    assert np.all(mc.node_growth < 0)
    # Every midpoint whose interpolating nodes agree on the sign of the base controllability is stable.
    assert not np.any(mc.unexplained)
    assert np.all(mc.growth[~mc.crossed] < -0.05)    # slowest -0.073 rad/s with the 2 m position excursion
    # Along the braking path at the nominal flywheel speed, 6 → 0 rad/s, the midpoints are stable.
    nom = v.flywheel.nominal_speed
    on_path = np.isclose(mc.flywheel_speed, nom) & (np.abs(mc.yaw_rate) <= 6)
    assert np.sum(on_path) == 24
    if name == "paper-prototype":
        # Its small flywheel never makes the pitch gyroscopically stiff: no such curve, all stable.
        assert not np.any(mc.crossed) and np.all(mc.stable)
    else:
        assert np.any(mc.crossed) and np.any(~mc.stable)
        # The few unstable ones drift slowly (the base mode), e-folding over more than a second.
        assert np.max(mc.growth) < 1.0


def test_on_the_uncontrollable_curve_no_lqr_exists(designs):
    """Where base_controllability = 0 the PBH rank at λ = 1 (z) drops: the design fails, naming the mode."""
    v = load_vehicle("reference")
    dyn = balance_dynamics(v)
    nom = v.flywheel.nominal_speed

    def c(om):
        lin = linearise(v, operating_point(v, om, nom, dynamics=dyn), discrete=False, dynamics=dyn)
        return base_controllability(lin.continuous.A, lin.continuous.B)

    om_c = brentq(c, 2.0, 3.5, xtol=1e-13)
    assert 2.5 < om_c < 2.8
    lin = linearise(v, operating_point(v, om_c, nom, dynamics=dyn), dynamics=dyn)
    d = designs["reference"][2]
    W = bryson_weights(d.state_max, d.input_max)
    with pytest.raises(DesignError, match=r"not stabilisable: the mode at z = \+1.*marginally stable"):
        lqr_design(lin.discrete, W.Q, W.R)
    # A schedule with a node on the curve fails and names the node.
    with pytest.raises(DesignError, match=rf"schedule node yaw_rate = {om_c:.6g} rad/s"):
        design_schedule_grid(v, [om_c], [nom], state_max=d.state_max, input_max=d.input_max, dynamics=dyn)
    # Just off it the LQR exists; its slowest pole is slow and the base gain changes sign across it.
    Ks = []
    for om in (om_c - 0.05, om_c + 0.05):
        res = lqr_design(linearise(v, operating_point(v, om, nom, dynamics=dyn), dynamics=dyn).discrete, W.Q, W.R)
        Ks.append(res.K)
    assert np.sign(Ks[0][0, 0]) != np.sign(Ks[1][0, 0])


def test_design_round_trip_and_inputs_hash(designs):
    v, _, d = designs["reference"]
    text = d.to_json()
    d2 = BalanceDesign.from_dict(json.loads(text))
    assert d2.to_json() == text
    np.testing.assert_array_equal(d2.schedule.K, d.schedule.K)
    np.testing.assert_array_equal(d2.lqr.poles, d.lqr.poles)
    assert d2.margins == d.margins
    assert d2.settings == d.settings
    # The export recomputes the hash from the artefact's own settings: it must come back identical.
    from controllers.design import inputs_hash
    assert inputs_hash(v, d2.settings) == d.inputs_hash
    st = load_design_settings(EXAMPLES / "reference.toml")
    dr = BalanceDesign.from_dict(json.loads(design_balance(v, DesignSettings.from_dict(
        {**st.to_dict(), "schedule": {"yaw_rate": [0.0], "flywheel_speed": [1000.0]}, "mpc": {"horizon": 5}})).to_json()))
    assert inputs_hash(v, dr.settings) == dr.inputs_hash and dr.settings.mpc_table == {"horizon": 5}
    # The hash depends on the vehicle and the settings, and only on them.
    d3 = design_balance(v, DesignSettings(yaw_rate_nodes=(-8.0, 0.0, 8.0), flywheel_speed_factors=(1.0,)))
    assert d3.inputs_hash != d.inputs_hash
    d4 = design_balance(v.replace(**{"chassis.mass": 2.9}), DesignSettings(yaw_rate_nodes=(-8.0, 0.0, 8.0),
                                                                          flywheel_speed_factors=(1.0,)))
    assert d4.inputs_hash not in (d.inputs_hash, d3.inputs_hash)
    d5 = design_balance(v, DesignSettings(yaw_rate_nodes=(-8.0, 0.0, 8.0), flywheel_speed_factors=(1.0,),
                                          source="elsewhere.toml"))
    assert d5.inputs_hash == d3.inputs_hash
    with pytest.raises(ValueError, match="format"):
        BalanceDesign.from_dict({"format": "other"})


def test_default_weights_are_bryson_on_vehicle_limits(designs):
    v, _, d = designs["reference"]
    lam = float(np.max(np.asarray(d.open_loop_poles).real))
    np.testing.assert_allclose(d.state_max, [POSITION_EXCURSION, SWITCH_ANGLE, 0.25 * 0.08 * 60.0, lam * SWITCH_ANGLE, 1.0,
                                             0.2 * v.flywheel.nominal_speed], rtol=1e-12)
    np.testing.assert_allclose(d.input_max, [1.2, 1.2, 0.2])
    np.testing.assert_allclose(np.diag(d.lqr.Q), 1 / d.state_max**2)
    np.testing.assert_allclose(np.diag(d.lqr.R), 1 / d.input_max**2)


def test_design_file_fields_and_errors(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text('method = "continuous"\n[state_max]\ntheta = 0.1\n[schedule]\nyaw_rate = [-2.0, 0.0, 2.0]\n'
                    'flywheel_speed = [900.0, 1100.0]\n[mpc]\nhorizon = 20\nQ = "bryson"\n')
    st = load_design_settings(good)
    assert st.state_max[1] == 0.1 and st.state_max[0] is None
    assert st.flywheel_speed_nodes == (900.0, 1100.0)
    assert st.mpc_table == {"horizon": 20, "Q": "bryson"}
    d = design_balance("reference", st)
    assert d.lqr.dt == 0.0 and d.schedule.K.shape == (3, 2, 3, 6)
    assert np.max(d.lqr.poles.real) < 0
    assert d.state_max[1] == 0.1
    cases = [
        ("method = 'fast'\n", r"bad.toml: method = 'fast': must be one of"),
        ("[state_max]\ntheta = -1.0\n", r"bad.toml: state_max.theta = -1.0: must be > 0"),
        ("[state_max]\ntheta_dott = 1.0\n", r"bad.toml: state_max.theta_dott = 1.0: unknown key"),
        ("[schedule]\nyaw_rate = [0.0, -1.0]\n", r"bad.toml: schedule.yaw_rate = \[0.0, -1.0\]: must be strictly"),
        ("[schedule]\nflywheel_speed = [1.0]\nflywheel_speed_factor = [1.0]\n", "not both"),
        ("delay_samples = 1.5\n", r"delay_samples = 1.5: must be an integer"),
        ("[validity]\nmax_angle_deg = 95\n", r"validity.max_angle_deg = 95.0: must be < 90"),
        ("weights = 1\n", r"bad.toml: weights = 1: unknown key"),
        ("[hold\n", r"bad.toml: not valid TOML"),
    ]
    for text, msg in cases:
        bad = tmp_path / "bad.toml"
        bad.write_text(text)
        with pytest.raises(DesignFileError, match=msg):
            load_design_settings(bad)
    with pytest.raises(DesignFileError, match="cannot read"):
        load_design_settings(tmp_path / "missing.toml")


def test_design_that_cannot_be_stabilised_names_the_cause():
    """A CoM 5 cm forward of the axis: near the yaw rate where the pitch stiffness vanishes the steady
    spinning upright leans far over (or is not found); the schedule node is named with the cause."""
    v = load_vehicle("reference").replace(**{"chassis.com": [0.05, 0.0, 0.11]})
    with pytest.raises(DesignError, match=r"schedule node yaw_rate = .* rad/s.*(not an upright|no steady)"):
        design_balance(v, DesignSettings(yaw_rate_nodes=tuple(float(x) for x in range(-8, 9)),
                                         flywheel_speed_factors=(1.0,)))


def test_saturated_lqr_holds_10deg_and_schedule_catches_handover_states(designs):
    """Nonlinear multibody plant with contact and torque limits: nominal LQR from ±10° (one start
    falling at 1 rad/s, which saturates the wheels), and the scheduled catch from 10° at Ω = 6 rad/s."""
    v, _, d = designs["reference"]
    th = math.radians(10)
    cases = [(th, 1.0, 0.0), (-th, 0.0, 0.0), (th, 0.0, 6.0), (th, -1.0, 6.0)]
    hc = hold_check(v, d, cases=cases)
    assert [c.held for c in hc.cases] == [True] * 4
    assert not any(c.slipped for c in hc.cases)
    nominal = hc.cases[0]
    assert nominal.peak_wheel_torque == pytest.approx(v.motors.wheel.torque_limit)
    assert nominal.saturated_fraction > 0
    for c in hc.cases[2:]:
        assert abs(c.final_yaw_rate) < 0.01          # yaw braked to zero
        assert c.final_distance < 0.2                # O stays near (m; 0.14 m with the 2 m position excursion)


EXAMPLES = __import__("pathlib").Path(__file__).resolve().parent.parent / "examples" / "designs"


def test_example_design_files(designs):
    v, dyn, d = designs["reference"]
    # reference.toml writes the defaults out: the same grid, checks and weights, hence the same gains.
    st = load_design_settings(EXAMPLES / "reference.toml")
    default = DesignSettings()
    assert st.yaw_rate_nodes == default.yaw_rate_nodes
    np.testing.assert_allclose(st.flywheel_nodes(v), d.schedule.flywheel_speed, rtol=1e-12)
    for k in ("method", "delay_samples", "validity_tolerance", "validity_max_angle_deg", "validity_step_deg",
              "validity_horizon", "hold_angle_deg", "hold_duration", "hold_yaw_rates", "hold_pitch_rates",
              "hold_brake_rate", "hold_settle_deg"):
        assert getattr(st, k) == getattr(default, k), k
    lam = float(np.max(np.asarray(d.open_loop_poles).real))
    np.testing.assert_allclose(st.resolved_state_max(v, lam), d.state_max, rtol=1e-12)
    np.testing.assert_allclose(st.resolved_input_max(v), d.input_max, rtol=1e-12)
    small = DesignSettings.from_dict({**st.to_dict(), "schedule": {"yaw_rate": [0.0], "flywheel_speed_factor": [1.0]}})
    dr = design_balance(v, small, dynamics=dyn)
    np.testing.assert_allclose(dr.lqr.K, d.lqr.K, rtol=1e-10, atol=1e-12)
    # design_schedule(vehicle, settings) is the design's schedule.
    sch = design_schedule(v, small, dynamics=dyn)
    assert np.array_equal(sch.K, dr.schedule.K) and np.array_equal(sch.S, dr.schedule.S)
    # delay1.toml: K acts on [x, u_{k-1}]; the delayed loop is stable and its x_eq buffer holds u_eq.
    st = load_design_settings(EXAMPLES / "delay1.toml")
    dd = design_balance(v, DesignSettings(delay_samples=st.delay_samples, yaw_rate_nodes=(-6.0, 0.0, 6.0),
                                          flywheel_speed_factors=(1.0,)), dynamics=dyn)
    assert dd.lqr.K.shape == (3, 9) and dd.schedule.K.shape == (3, 1, 3, 9)
    assert dd.state_names[6:] == ("tau_wheel_left_delay1", "tau_wheel_right_delay1", "tau_flywheel_delay1")
    lin = linearise(v, delay_samples=1)
    ev = np.linalg.eigvals(np.asarray(lin.discrete.A) - np.asarray(lin.discrete.B) @ dd.lqr.K)
    assert np.max(np.abs(ev)) < 1
    np.testing.assert_allclose(dd.x_eq[6:], dd.u_eq)
