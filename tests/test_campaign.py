"""Campaign files: parsing and validation, distributions, per-trial seeding, requirement margins."""
import math
import subprocess
import sys

import numpy as np
import pytest
from scipy import stats as ss

from plants.vehicle import load_vehicle
from verification.campaign import (BUILTIN_CAMPAIGNS, CampaignError, Choice, Fixed, Normal, TrialSpec, Uniform,
                                   apply_parameters, draw_trial, fingerprint, load_campaign, nominal_parameters,
                                   parse_campaign, replay_command, sample_parameters)
from verification.cli import main
from verification.requirements import REQUIREMENT_NAMES, Requirements, margins, min_margin, trial_passed


# --- built-in campaigns and seeding ---------------------------------------------------------

@pytest.mark.parametrize("name", BUILTIN_CAMPAIGNS)
def test_builtin_campaigns_parse(name):
    c = load_campaign(name)
    assert c.name == name and c.trials >= 60
    nom = nominal_parameters(c)
    p = sample_parameters(c, TrialSpec(0, c.seed).rng(), nom)
    assert list(p) == sorted(p) == [k for k, _ in c.uncertainty]
    v, knobs = apply_parameters(load_vehicle(c.vehicle), p)     # every drawn vehicle is valid
    assert v.chassis.mass == p["chassis.mass"]
    assert set(knobs) == {k for k in p if k.split(".")[0] in ("push", "rest_pose", "imu_bias", "motor")
                          or k == "control.delay_samples"}


def test_quick_has_enough_trials_for_the_5_percent_claim():
    from verification.stats import clopper_pearson_upper
    c = load_campaign("quick")
    assert clopper_pearson_upper(0, c.trials, c.requirements.confidence) <= c.requirements.target_failure_rate


def test_trial_stream_is_the_spawned_child():
    root = 987654321
    kids = np.random.SeedSequence(root).spawn(12)
    for i in (0, 5, 11):
        a = TrialSpec(i, root).rng().random(8)
        b = np.random.Generator(np.random.PCG64(kids[i])).random(8)
        assert np.array_equal(a, b)
    assert not np.array_equal(TrialSpec(1, root).rng().random(8), TrialSpec(2, root).rng().random(8))


def test_sample_parameters_order_and_one_draw_per_key(toy_campaign):
    c = load_campaign(toy_campaign())
    nom = nominal_parameters(c)
    rng = TrialSpec(3, c.seed).rng()
    p = sample_parameters(c, rng, nom)
    u = TrialSpec(3, c.seed).rng().random(len(c.uncertainty) + 1)
    # the generator is left exactly len(keys) uniforms in
    assert rng.random() == u[-1]
    for (key, d), ui in zip(c.uncertainty, u):
        assert p[key] == d.ppf(ui, nom.get(key))
    # independent mapping: uniform keys by hand, the normal by scipy's truncnorm
    assert p["ground.friction"] == pytest.approx(0.6 + 0.4 * u[3])
    assert p["chassis.com[2]"] == pytest.approx(0.11 * (1 - 0.05) + 0.11 * 0.1 * u[0])
    assert p["chassis.mass"] == pytest.approx(ss.truncnorm.ppf(u[1], -3, 3, loc=2.8, scale=0.14), rel=1e-10)
    assert p["control.delay_samples"] == (0.0 if u[2] < 0.5 else 1.0)


def test_draw_trial_overrides_keep_the_noise_stream(toy_campaign):
    c = load_campaign(toy_campaign())
    nom = nominal_parameters(c)
    p1, r1 = draw_trial(c, TrialSpec(4, c.seed), nom)
    p2, r2 = draw_trial(c, TrialSpec(4, c.seed, params={"push.impulse": 0.25}), nom)
    assert p2["push.impulse"] == 0.25 and p1["push.impulse"] != 0.25
    assert {k: v for k, v in p2.items() if k != "push.impulse"} == {k: v for k, v in p1.items() if k != "push.impulse"}
    assert r1.random() == r2.random()


def test_distribution_samples():
    rng = np.random.default_rng(0)
    u = rng.random(20000)
    n = Normal(sigma=2.0, mean=10.0, truncate=2.0)
    x = np.array([n.ppf(ui) for ui in u])
    assert x.min() >= 6.0 and x.max() <= 14.0 and n.support() == (6.0, 14.0)
    tn = ss.truncnorm(-2, 2, loc=10, scale=2)
    assert x.mean() == pytest.approx(tn.mean(), abs=0.05) and x.std() == pytest.approx(tn.std(), rel=0.03)
    ch = Choice(values=(0.0, 1.0, 2.0))
    counts = np.bincount([int(ch.ppf(ui)) for ui in u])
    assert np.all(np.abs(counts / u.size - 1 / 3) < 0.015) and ch.ppf(1.0) == 2.0
    un = Uniform(rel_halfwidth=0.1)
    assert un.support(5.0) == pytest.approx((4.5, 5.5)) and un.ppf(0.25, 5.0) == pytest.approx(4.75)
    assert Fixed(value=3.0).ppf(0.9) == 3.0


def test_apply_parameters_indexed_paths():
    v = load_vehicle("reference")
    v2, knobs = apply_parameters(v, {"chassis.com[2]": 0.115, "chassis.inertia[0]": 0.02, "push.impulse": 0.1,
                                     "control.delay_samples": 1.0, "ground.friction": 0.7})
    assert v2.chassis.com == (0.0, 0.0, 0.115) and v2.chassis.inertia == (0.02, 0.015867, 0.012133)
    assert v2.ground.friction == 0.7 and v2.chassis.mass == v.chassis.mass
    assert knobs == {"push.impulse": 0.1, "control.delay_samples": 1.0}


def test_fingerprint_ignores_trial_count_not_seed(toy_campaign):
    c = load_campaign(toy_campaign())
    assert fingerprint(c) == fingerprint(c.with_trials(500))
    assert fingerprint(c) != fingerprint(load_campaign(toy_campaign(name="other", seed=1)))
    assert fingerprint(c, "a:b") != fingerprint(c, "a:c")


def test_replay_command(toy_campaign):
    path = toy_campaign()
    c = load_campaign(path)
    assert replay_command(c, 17) == f"tiltup run reference --campaign {path.resolve()} --seed 12345 --trial 17"


# --- validation -----------------------------------------------------------------------------

BASE = {"name": "t", "vehicle": "reference", "controller": "lqr", "trials": 10, "seed": 1}


@pytest.mark.parametrize("change,field,why", [
    ({"controller": "pid"}, "controller", "must be one of lqr, mpc"),
    ({"trials": 0}, "trials", ">= 1"),
    ({"seed": -3}, "seed", ">= 0"),
    ({"seed": 1.5}, "seed", "integer"),
    ({"duration": -1.0}, "duration", "> 0"),
    ({"bogus": 1}, "bogus", "unknown key"),
    ({"vehicle": "nope"}, "vehicle", "cannot be loaded"),
    ({"uncertainty": {"chassis.mas": {"dist": "normal", "rel_sigma": 0.1}}}, 'uncertainty."chassis.mas"',
     "no such field"),
    ({"uncertainty": {"chassis.com": {"dist": "normal", "rel_sigma": 0.1}}}, 'uncertainty."chassis.com"',
     "pick an element"),
    ({"uncertainty": {"chassis.com[3]": {"dist": "normal", "rel_sigma": 0.1}}}, 'uncertainty."chassis.com[3]"',
     "out of range"),
    ({"uncertainty": {"chassis.com[0]": {"dist": "normal", "rel_sigma": 0.1}}}, 'uncertainty."chassis.com[0]"',
     "nominal value 0"),
    ({"uncertainty": {"warp.factor": {"dist": "fixed", "value": 1}}}, 'uncertainty."warp.factor"', "unknown parameter"),
    ({"uncertainty": {"push.angle": {"dist": "normal", "rel_sigma": 0.1}}}, 'uncertainty."push.angle"', "no nominal"),
    ({"uncertainty": {"chassis.mass": {"dist": "gauss", "sigma": 0.1}}}, 'uncertainty."chassis.mass".dist',
     "must be one of"),
    ({"uncertainty": {"chassis.mass": {"dist": "normal", "sigma": -0.1}}}, 'uncertainty."chassis.mass".sigma', "> 0"),
    ({"uncertainty": {"chassis.mass": {"dist": "normal", "sigma": 0.1, "rel_sigma": 0.1}}}, 'uncertainty."chassis.mass"',
     "exactly one"),
    ({"uncertainty": {"chassis.mass": {"dist": "uniform", "low": 3.0, "high": 2.0}}},
     'uncertainty."chassis.mass".high', "must exceed low"),
    ({"uncertainty": {"chassis.mass": {"dist": "choice", "values": []}}}, 'uncertainty."chassis.mass".values',
     "non-empty"),
    ({"uncertainty": {"chassis.mass": {"dist": "normal", "sigma": 0.1, "width": 2}}},
     'uncertainty."chassis.mass".width', "unknown key"),
    ({"requirements": {"tilt_bound_rad": -0.1}}, "requirements.tilt_bound_rad", "> 0"),
    ({"requirements": {"confidence": 1.5}}, "requirements.confidence", "(0, 1)"),
    ({"requirements": {"tilt_bound_deg": 10}}, "requirements.tilt_bound_deg", "unknown key"),
    ({"falsify": {"budget": -1}}, "falsify.budget", ">= 0"),
    ({"falsify": {"requirement": "fly"}}, "falsify.requirement", "must be one of"),
    ({"falsify": {"box": {"push.time_after_handover_s": [2.0, 1.0]}}}, 'falsify.box."push.time_after_handover_s"',
     "low < high"),
])
def test_validation_errors_name_file_field_value(change, field, why):
    with pytest.raises(CampaignError) as e:
        parse_campaign({**BASE, **change}, source="bad.toml")
    msg = str(e.value)
    assert msg.startswith("bad.toml: ") and field in msg and why in msg


def test_bad_toml_and_missing_file(tmp_path):
    p = tmp_path / "broken.toml"
    p.write_text("name = [unclosed\n")
    with pytest.raises(CampaignError, match="not valid TOML"):
        load_campaign(p)
    with pytest.raises(CampaignError, match="no such campaign file"):
        load_campaign(tmp_path / "missing.toml")


def test_cli_bad_campaign_exits_2_with_one_line(tmp_path, capsys):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\nvehicle = "reference"\ncontroller = "lqr"\ntrials = 10\nseed = 1\n'
                 '[uncertainty]\n"chassis.mass" = { dist = "normal", sigma = -1 }\n')
    assert main(["verify", str(p), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "bad.toml" in err and "sigma = -1" in err
    assert not (tmp_path / "out").exists()
    assert main(["verify", str(p), "--quick"]) == 2
    # the real entry point, as a subprocess: one line on stderr, exit 2, no traceback
    r = subprocess.run([sys.executable, "-m", "verification.cli", "verify", str(tmp_path / "nope.toml")],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


# --- requirement margins --------------------------------------------------------------------

GOOD = dict(handover_time_s=3.0, handover_count=1, mode_switches=1, chatter_count=0,
            max_abs_theta_2s_after_handover_rad=math.radians(5.0), fell_in_balance=0, command_jump_max_Nm=0.06,
            torque_limit_Nm=1.2, torque_rate_max_Nm_s=50.0, torque_rate_limit_Nm_s=100.0, saturated_time_s=0.025,
            settling_time_s=0.75, slip_in_balance_s=0.0, estimation_error_at_switch_rad=math.radians(0.25),
            energy_J=3.0, peak_abs_theta_after_switch_rad=0.1, simulation_diverged=0)


def test_margins_closed_forms():
    r = Requirements()
    m = margins(GOOD, r)
    assert set(m) == set(REQUIREMENT_NAMES)
    expect = dict(handover_within=0.5, tilt_bound=0.5, command_jump=0.5, torque_rate=0.5, saturation=0.75,
                  single_handover=1.0, settling=0.25, no_slip=1.0, estimation_error=0.75, simulation_valid=1.0)
    assert m == pytest.approx(expect)
    # a blown-up simulation fails outright, whatever else it reports
    blown = margins(dict(GOOD, simulation_diverged=1), r)
    assert blown["simulation_valid"] == -1.0 and not trial_passed(blown)
    assert trial_passed(m) and min_margin(m) == pytest.approx(0.25)


def test_margins_failures_and_not_applicable():
    r = Requirements(handover_within_s=6.0)
    never = {**GOOD, "handover_time_s": None, "handover_count": 0}
    m = margins(never, r)
    assert m["handover_within"] == -1.0 and m["single_handover"] == -0.25
    assert all(m[k] is None for k in ("tilt_bound", "command_jump", "torque_rate", "settling", "no_slip",
                                      "estimation_error"))
    assert not trial_passed(m)
    assert margins({**GOOD, "fell_in_balance": 1}, r)["tilt_bound"] == -1.0
    assert margins({**GOOD, "settling_time_s": None}, r)["settling"] == -1.0
    assert margins({**GOOD, "command_jump_max_Nm": 10.0}, r)["command_jump"] == -1.0    # clipped
    assert margins({**GOOD, "handover_time_s": 7.5}, r)["handover_within"] == pytest.approx(-0.25)
    assert margins({**GOOD, "torque_rate_max_Nm_s": float("nan")}, r)["torque_rate"] == -1.0
    assert margins({**GOOD, "chatter_count": 2}, r)["single_handover"] == -0.5
    on_edge = margins({**GOOD, "handover_time_s": 6.0}, r)
    assert on_edge["handover_within"] == 0.0 and trial_passed(on_edge)


def test_thresholds_are_configurable():
    m = margins(GOOD, Requirements(handover_within_s=2.0, command_jump_fraction=0.04))
    assert m["handover_within"] == pytest.approx(-0.5) and m["command_jump"] == pytest.approx(-0.25)


def test_draws_are_conditioned_on_a_valid_vehicle(tmp_path):
    """Independent inertia draws can break the triangle inequality; such sets are redrawn (counted)."""
    from verification.campaign import REDRAWS_KEY, ImpossibleTrialError
    from plants.vehicle import VehicleError
    src = tmp_path / "wide.toml"
    src.write_text('name = "wide"\nvehicle = "reference"\ncontroller = "lqr"\ntrials = 60\nseed = 7\n[uncertainty]\n'
                   '"chassis.inertia[0]" = { dist = "normal", rel_sigma = 0.4 }\n'
                   '"chassis.inertia[1]" = { dist = "normal", rel_sigma = 0.4 }\n'
                   '"chassis.inertia[2]" = { dist = "normal", rel_sigma = 0.4 }\n')
    c = load_campaign(src)
    base = load_vehicle(c.vehicle)
    nom = nominal_parameters(c, base)
    redrawn = 0
    for i in range(60):
        raw = sample_parameters(c, TrialSpec(i, c.seed).rng(), nom)
        p, _ = draw_trial(c, TrialSpec(i, c.seed), nom, base)
        apply_parameters(base, p)                               # valid by construction
        if REDRAWS_KEY in p:
            redrawn += 1
            with pytest.raises(VehicleError):                   # the first draw really was impossible
                apply_parameters(base, raw)
        else:
            assert p == raw                                     # a valid first draw is kept as it is
        assert draw_trial(c, TrialSpec(i, c.seed), nom, base)[0] == p    # reproducible
    assert redrawn > 0
    # explicit parameters that make the body impossible cannot be redrawn
    bad = (("chassis.inertia[0]", 1.0), ("chassis.inertia[1]", 0.01), ("chassis.inertia[2]", 0.01))
    with pytest.raises(ImpossibleTrialError, match="trial 3: no physically valid vehicle"):
        draw_trial(c, TrialSpec(3, c.seed, params=bad), nom, base)
