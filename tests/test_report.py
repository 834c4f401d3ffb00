"""Reports and ``tiltup verify`` end to end with the toy trial function (no physics).

Checked against independent answers: the stored rows (counted with SQL), scipy's
Beta quantile for the bound, the requirement margins recomputed from the stored
metrics, and the files on disk.
"""
import base64
import importlib.util
import json
import sqlite3
import xml.etree.ElementTree as ET

import pytest
from scipy import stats as ss

from verification import report as report_mod
from verification.campaign import load_campaign, replay_command
from verification.cli import main
from verification.report import PLOTS, REPORT_FILES, summarise, write_report
from verification.requirements import REQUIREMENT_NAMES, margins
from verification.store import TrialStore

TOY = "verification.testing:toy_oscillator"


def _verify(*args):
    args = [str(a) for a in args]
    return main(["verify", *args, *([] if "--workers" in args else ["--workers", "1"]), "--no-progress"])


def _junit(path):
    suite = ET.parse(path).getroot().find("testsuite")
    return {tc.get("name"): tc for tc in suite.findall("testcase")}, suite


def test_quick_with_toy_passes_and_writes_every_file(tmp_path, capsys):
    out = tmp_path / "rep"
    assert _verify("--quick", "--trial-fn", TOY, "--out", out) == 0
    assert "HOLDS" in capsys.readouterr().out
    for name in REPORT_FILES:
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not list(out.glob(".report-*"))
    s = json.loads((out / "summary.json").read_text())
    con = sqlite3.connect(out / "trials.sqlite")
    n, k = con.execute("SELECT COUNT(*), SUM(passed = 0) FROM trials").fetchone()
    con.close()
    assert s["trials"] == n == load_campaign("quick").trials >= 60 and s["failures"] == k == 0
    assert s["failure_rate_upper_95"] == pytest.approx(ss.beta.ppf(0.95, 1, n))
    assert s["holds"] and s["failing_seeds"] == [] and set(s["requirements"]) == set(REQUIREMENT_NAMES)
    assert all({"failures", "worst_margin"} <= set(v) for v in s["requirements"].values())
    cases, suite = _junit(out / "junit.xml")
    assert set(cases) == set(REQUIREMENT_NAMES) | {"trial_pass_rate"} and suite.get("failures") == "0"
    assert all(tc.find("failure") is None for tc in cases.values())
    md, html = (out / "report.md").read_text(), (out / "report.html").read_text()
    for png in PLOTS:
        assert f"]({png})" in md
        assert base64.b64encode((out / png).read_bytes()).decode() in html
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_failing_campaign_exits_1_and_lists_every_failing_trial(toy_campaign, tmp_path):
    path = toy_campaign(trials=60, batch=16, requirements="handover_within_s = 3.2")
    out = tmp_path / "rep"
    assert _verify(path, "--out", out) == 1
    c = load_campaign(path)
    s = json.loads((out / "summary.json").read_text())
    with TrialStore(out / "trials.sqlite") as st:
        rows = list(st.trials())
    # independent recount: margins recomputed from the stored metrics
    recomputed = {t.index: margins(t.metrics, c.requirements) for t in rows}
    failing = sorted(i for i, m in recomputed.items() if any(v is not None and v < 0 for v in m.values()))
    assert 0 < len(failing) < 60 and s["failures"] == len(failing)
    assert [f["trial"] for f in s["failing_seeds"]] == failing
    assert all(f["root_seed"] == c.seed and f["command"] == replay_command(c, f["trial"]) for f in s["failing_seeds"])
    assert s["failing_seeds"][0]["command"].startswith("tiltup run reference --campaign ")
    for name in REQUIREMENT_NAMES:
        vals = [m[name] for m in recomputed.values() if m[name] is not None]
        r = s["requirements"][name]
        assert r["failures"] == sum(v < 0 for v in vals)
        assert r["worst_margin"] == (min(vals) if vals else None)
    assert s["failure_rate_upper_95"] == pytest.approx(ss.beta.ppf(0.95, len(failing) + 1, 60 - len(failing)))
    cases, _ = _junit(out / "junit.xml")
    assert cases["handover_within"].find("failure") is not None
    assert cases["trial_pass_rate"].find("failure") is not None
    props = {p.get("name"): p.get("value") for p in cases["handover_within"].find("properties")}
    assert props["failures"] == str(s["requirements"]["handover_within"]["failures"])
    assert cases["torque_rate"].find("failure") is None
    md = (out / "report.md").read_text()
    assert all(f"`{f['command']}`" in md for f in s["failing_seeds"])
    # run again: everything resumes from the store, nothing is simulated, same summary
    assert _verify(path, "--out", out) == 1
    s2 = json.loads((out / "summary.json").read_text())
    assert s2["run"]["simulated"] == 0 and s2["run"]["stored_before"] == 60
    assert {k: v for k, v in s2.items() if k != "run"} == {k: v for k, v in s.items() if k != "run"}


def test_falsification_is_reported_and_stored(toy_campaign, tmp_path):
    path = toy_campaign(trials=10, batch=10, duration=10.0,
                        extra='[falsify]\nbudget = 40\nseed = 2\npopsize = 1\n'
                              '[falsify.box]\n"push.time_after_handover_s" = [0.0, 2.0]\n')
    out = tmp_path / "rep"
    _verify(path, "--out", out)
    s = json.loads((out / "summary.json").read_text())
    f = s["falsification"]
    assert f["evaluations"] <= 40 and f["dims"][-1] == "push.time_after_handover_s"
    worst = json.loads((out / "worst_case.json").read_text())
    assert worst["min_margin"] == f["worst_margin"] and set(worst["params"]) >= set(f["dims"])
    assert len(list(out.glob("counterexample-*.json"))) == f["counterexamples"]


def test_failed_generation_leaves_no_half_written_output(toy_campaign, tmp_path, monkeypatch):
    c = load_campaign(toy_campaign(trials=8, batch=8, duration=10.0))
    out = tmp_path / "rep"
    assert _verify(c.source, "--out", out) in (0, 1)
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.name != "trials.sqlite"}
    assert set(before) >= set(REPORT_FILES)

    def boom(*a, **k):
        raise RuntimeError("plotting failed")
    monkeypatch.setattr(report_mod, "_plot_worst", boom)
    with TrialStore(out / "trials.sqlite") as st:
        s = summarise(c, st)
        with pytest.raises(RuntimeError, match="plotting failed"):
            write_report(s, st, out)
        fresh = tmp_path / "fresh"
        with pytest.raises(RuntimeError):
            write_report(s, st, fresh)
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.name != "trials.sqlite"} == before
    assert list(fresh.iterdir()) == []


def test_verify_bad_input_exits_2(toy_campaign, tmp_path, capsys):
    path = toy_campaign(trials=5)
    assert _verify(path, "--trial-fn", "no.such.module:fn", "--out", tmp_path / "a") == 2
    assert _verify(path, "--workers", "0", "--out", tmp_path / "b") == 2
    assert _verify(path, "--trials", "0", "--out", tmp_path / "c") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(line.startswith("tiltup verify: error: ") for line in err)
    # a store of another campaign is refused, not mixed
    other = toy_campaign(name="other", trials=5, seed=99)
    assert _verify(path, "--out", tmp_path / "d") in (0, 1)
    assert _verify(other, "--db", tmp_path / "d" / "trials.sqlite", "--out", tmp_path / "e") == 2
    assert "different campaign" in capsys.readouterr().err


@pytest.mark.skipif(importlib.util.find_spec("verification.closed_loop") is not None,
                    reason="the closed loop exists: --quick runs the physics")
def test_quick_without_closed_loop_says_so(tmp_path, capsys):
    assert _verify("--quick", "--out", tmp_path / "q") == 2
    assert "closed-loop trial function" in capsys.readouterr().err
