"""Issue 8 on the real closed loop (a small campaign; the 60-trial quick campaign is `tiltup verify --quick`).

* a trial's result does not depend on the batch it ran in (its own SeedSequence stream);
* `tiltup verify` on the closed loop writes the report, and its verdict and failure list agree with an
  independent recount of the margins from the stored trials;
* `tiltup run --campaign … --trial i` replays trial i exactly.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from verification.campaign import TrialSpec, load_campaign
from verification.requirements import margins, trial_passed
from verification.trial import run_trials

CAMPAIGN = """\
name = "tiny"
vehicle = "reference"
controller = "lqr"
trials = 3
seed = 4242
batch = 2
duration = 5.0

[uncertainty]
"chassis.mass" = {{ dist = "normal", rel_sigma = 0.05 }}
"ground.friction" = {{ dist = "uniform", low = 0.6, high = 1.0 }}
"imu_bias.gyro_y" = {{ dist = "normal", sigma = 0.001 }}
"control.delay_samples" = {{ dist = "choice", values = [0, 1] }}
"push.impulse" = {{ dist = "uniform", low = 0.0, high = 0.2 }}
"push.time_after_handover_s" = {{ dist = "uniform", low = 1.2, high = 1.5 }}

[requirements]
handover_within_s = 4.5
tilt_window_s = 1.0

[simulation]
initial_flywheel_speed = 1047.2
{extra}
"""


@pytest.fixture(scope="module")
def campaign_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("camp") / "tiny.toml"
    p.write_text(CAMPAIGN.format(extra=""))
    return p


@pytest.fixture(scope="module")
def verified(campaign_file, tmp_path_factory):
    out = tmp_path_factory.mktemp("rep")
    r = subprocess.run([sys.executable, "-m", "verification.cli", "verify", str(campaign_file), "--out", str(out),
                        "--workers", "1"], capture_output=True, text=True, timeout=900)
    return r, out


def test_trial_result_does_not_depend_on_its_batch(campaign_file, verified):
    c = load_campaign(campaign_file)
    alone = run_trials(c, [TrialSpec(1, c.seed)]).results[0]
    _, out = verified
    import sqlite3
    con = sqlite3.connect(out / "trials.sqlite")
    stored = json.loads(con.execute("select metrics from trials where idx = 1").fetchone()[0])
    # trial 1 ran in a batch with trial 0 under `verify`, alone here: identical to round-off
    for k, v in alone.metrics.items():
        if v is None:
            assert stored[k] is None, k
        else:
            assert stored[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k


def test_verify_report_agrees_with_an_independent_recount(campaign_file, verified):
    r, out = verified
    assert "Traceback" not in r.stderr
    assert r.returncode in (0, 1), r.stderr
    summary = json.loads((out / "summary.json").read_text())
    import sqlite3
    con = sqlite3.connect(out / "trials.sqlite")
    c = load_campaign(campaign_file)
    failed = []
    for idx, metrics in con.execute("select idx, metrics from trials order by idx"):
        m = margins(json.loads(metrics), c.requirements)
        if not trial_passed(m):
            failed.append(idx)
    assert summary["trials"] == 3 and summary["failures"] == len(failed)
    assert sorted(f["trial"] for f in summary["failing_seeds"]) == failed
    assert all(f["root_seed"] == c.seed for f in summary["failing_seeds"])
    for name in ("report.md", "report.html", "junit.xml"):
        assert (out / name).stat().st_size > 0
    # with 3 trials the failure-rate bound cannot be below 5 %: the campaign cannot claim to hold
    assert summary["holds"] is False and r.returncode == 1


def test_run_replays_a_campaign_trial_exactly(campaign_file, verified):
    _, out = verified
    import sqlite3
    con = sqlite3.connect(out / "trials.sqlite")
    stored = json.loads(con.execute("select metrics from trials where idx = 2").fetchone()[0])
    c = load_campaign(campaign_file)
    r = subprocess.run([sys.executable, "-m", "verification.cli", "run", "--campaign", str(campaign_file),
                        "--seed", str(c.seed), "--trial", "2"], capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 1), r.stderr
    ht = stored["handover_time_s"]
    line = [ln for ln in r.stdout.splitlines() if ln.strip().startswith("handover_time_s")][0]
    if ht is None:
        assert "n/a" in line
    else:
        assert float(line.split()[1]) == pytest.approx(ht, abs=5e-4)
    bad = subprocess.run([sys.executable, "-m", "verification.cli", "run", "--campaign", str(campaign_file),
                          "--trial", "-1"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr and "--trial" in bad.stderr


def test_run_replays_a_trial_beyond_the_files_count(tmp_path):
    """`tiltup verify --trials 1000` on a 300-trial file reports trials >= 300 with the file's replay command:
    that command must replay them (trial i's stream does not depend on the number of trials)."""
    camp = tmp_path / "short.toml"
    camp.write_text(CAMPAIGN.format(extra="").replace("duration = 5.0", "duration = 0.5"))
    c = load_campaign(camp)
    from verification.campaign import draw_trial, nominal_parameters
    from plants.vehicle import load_vehicle
    base = load_vehicle(c.vehicle)
    params, _ = draw_trial(c.with_trials(10), TrialSpec(7, c.seed), nominal_parameters(c, base), base)
    r = subprocess.run([sys.executable, "-m", "verification.cli", "run", "--campaign", str(camp),
                        "--seed", str(c.seed), "--trial", "7"], capture_output=True, text=True, timeout=300)
    assert r.returncode in (0, 1) and "Traceback" not in r.stderr, r.stderr
    assert "beyond the file's 3 trials" in r.stdout
    printed = {ln.split()[0]: float(ln.split()[1]) for ln in r.stdout.split("parameters:")[1].split("mode timeline:")[0]
               .splitlines() if ln.strip()}
    assert set(printed) == set(params)
    for k, v in params.items():
        assert printed[k] == pytest.approx(v, rel=1e-5, abs=1e-12), k          # printed with 6 significant digits


BROKEN = """
"supervisor.handover_rule" = "angle"
"supervisor.switch_angle" = 0.5236     # hands over at 30°: deliberately broken
"supervisor.fall_angle" = 0.8
"""


def test_a_broken_supervisor_fails_and_its_failing_seeds_replay(tmp_path):
    camp = tmp_path / "broken.toml"
    camp.write_text(CAMPAIGN.format(extra=BROKEN).replace("trials = 3", "trials = 1").replace("duration = 5.0",
                                                                                            "duration = 4.0"))
    out = tmp_path / "rep"
    r = subprocess.run([sys.executable, "-m", "verification.cli", "verify", str(camp), "--out", str(out),
                        "--workers", "1"], capture_output=True, text=True, timeout=900)
    assert r.returncode == 1, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failures"] >= 1
    assert summary["requirements"]["tilt_bound"]["failures"] >= 1
    c = load_campaign(camp)
    for f in summary["failing_seeds"]:
        rr = subprocess.run([sys.executable, "-m", "verification.cli", "run", "--campaign", str(camp),
                             "--seed", str(f["root_seed"]), "--trial", str(f["trial"])],
                            capture_output=True, text=True, timeout=600)
        assert rr.returncode == 1 and "result: trial FAILS" in rr.stdout, rr.stdout + rr.stderr
        for name in f["failed"]:
            line = [ln for ln in rr.stdout.splitlines() if ln.strip().startswith(name + " ")]
            assert line and float(line[0].split()[1]) < 0


def test_unknown_supervisor_setting_is_bad_input(tmp_path):
    camp = tmp_path / "typo.toml"
    camp.write_text(CAMPAIGN.format(extra='"supervisor.swtich_angle" = 0.2'))
    r = subprocess.run([sys.executable, "-m", "verification.cli", "verify", str(camp), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "swtich_angle" in r.stderr
    assert "Traceback" not in r.stderr and not (tmp_path / "o").exists()


@pytest.mark.slow
def test_reference_passes_the_quick_campaign(tmp_path):
    r = subprocess.run([sys.executable, "-m", "verification.cli", "verify", "--quick", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=3600)
    assert (tmp_path / "summary.json").exists(), (r.returncode, r.stderr[-2000:])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert r.returncode == 0, (summary["requirements"], summary["failing_seeds"])
    assert summary["trials"] >= 60 and summary["failures"] == 0


@pytest.mark.slow
def test_reference_passes_a_1000_trial_default_campaign(tmp_path):
    r = subprocess.run([sys.executable, "-m", "verification.cli", "verify", "default", "--trials", "1000",
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=6 * 3600)
    assert (tmp_path / "summary.json").exists(), (r.returncode, r.stderr[-2000:])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert r.returncode == 0, (summary["requirements"], summary["failing_seeds"])


def test_a_design_for_another_vehicle_is_refused(campaign_file):
    """The runner ships the controller design to the chunks (simulate_trials' context): a design of
    another vehicle than the campaign's is bad input, not a silently different controller."""
    from types import SimpleNamespace
    from plants.checks import InputError
    from plants.vehicle import load_vehicle
    from verification.trial import simulate_trials
    c = load_campaign(campaign_file)
    with pytest.raises(InputError, match="paper-prototype"):
        simulate_trials(c, [TrialSpec(0, c.seed)], context=SimpleNamespace(vehicle=load_vehicle("paper-prototype")))
