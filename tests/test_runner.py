"""Runner, store and falsifier with the toy trial functions of verification/testing.py.

Reproducibility is checked on the stored bytes: batch composition, worker count
(inline vs a spawn process pool vs a Dask LocalCluster) and an interruption by
SIGKILL followed by a resume must all give identical rows.
"""
import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from verification.campaign import TrialSpec, draw_trial, load_campaign, nominal_parameters
from verification.falsify import falsify, load_counterexample, replay, save_counterexample, search_space
from verification.runner import Backend, TrialFunctionError, plan_chunks, run_campaign
from verification.store import StoreError, TrialStore, decode_series, encode_series
from verification.testing import BOWL_CENTRE, BOWL_WORST_MARGIN, toy_bowl, toy_oscillator

TOY = "verification.testing:toy_oscillator"


def _run(campaign, db, **kw):
    with TrialStore(db, fingerprint="toy") as st:
        rep = run_campaign(campaign, kw.pop("fn", TOY), store=st, progress=False, **kw)
        return rep, st.raw_rows()


def test_results_do_not_depend_on_batch_composition(toy_campaign):
    c = load_campaign(toy_campaign(trials=12))
    whole = {r.index: r for r in toy_oscillator(c, [TrialSpec(i, c.seed) for i in range(12)])}
    for group in ([3], [0, 5, 11], [11, 2, 7, 8], list(range(6, 12))):
        for r in toy_oscillator(c, [TrialSpec(i, c.seed) for i in group]):
            ref = whole[r.index]
            assert r.params == ref.params and r.metrics == ref.metrics
            assert all(np.array_equal(r.series[k], ref.series[k]) for k in ref.series)
    # and the toy really depends on the trial: parameters and metrics differ between trials
    assert whole[0].params != whole[1].params and whole[0].metrics != whole[1].metrics


def test_plan_chunks_by_index_not_workers():
    assert plan_chunks(10, 4) == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9]]
    assert plan_chunks(10, 4, done={0, 1, 5, 8, 9}) == [[2, 3], [4, 6, 7]]
    assert plan_chunks(3, 4, done={0, 1, 2}) == []


def test_workers_1_and_2_store_identical_results(toy_campaign, tmp_path):
    c = load_campaign(toy_campaign(trials=21, batch=5))
    rep1, rows1 = _run(c, tmp_path / "w1.sqlite", workers=1)
    rep2, rows2 = _run(c, tmp_path / "w2.sqlite", workers=2)
    assert rep1.backend is Backend.INLINE and rep2.backend is Backend.PROCESS and rep2.workers == 2
    assert rep1.simulated == rep2.simulated == 21 and len(rows1) == 21
    assert rows1 == rows2


def test_dask_local_cluster_equals_local(toy_campaign, tmp_path):
    distributed = pytest.importorskip("distributed")
    c = load_campaign(toy_campaign(trials=14, batch=4))
    _, local = _run(c, tmp_path / "local.sqlite", workers=1)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cl:
        rep, remote = _run(c, tmp_path / "dask.sqlite", scheduler=cl.scheduler_address)
    assert rep.backend is Backend.DASK and rep.workers == 2 and rep.simulated == 14
    assert remote == local


def test_context_is_prepared_once_where_the_campaign_starts(toy_campaign, tmp_path):
    """A trial function's ``prepare`` runs in the calling process, and every chunk, inline, in the process
    pool or on a Dask cluster, receives its result (the controller design in verification/trial.py);
    the stored trials are otherwise the same as without a context."""
    c = load_campaign(toy_campaign(trials=9, batch=4))
    fn = "verification.testing:toy_with_context"
    _, plain = _run(c, tmp_path / "plain.sqlite", workers=1)
    runs = {"inline": dict(workers=1), "pool": dict(workers=2)}
    distributed = pytest.importorskip("distributed")
    for name, kw in runs.items():
        _run(c, tmp_path / f"{name}.sqlite", fn=fn, **kw)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cl:
        _run(c, tmp_path / "dask.sqlite", fn=fn, scheduler=cl.scheduler_address)
    for name in (*runs, "dask"):
        with TrialStore(tmp_path / f"{name}.sqlite", fingerprint="toy") as st:
            trials = {t.index: t for t in st.trials()}
        assert len(trials) == 9
        assert {t.metrics["context_pid"] for t in trials.values()} == {float(os.getpid())}, name
    with TrialStore(tmp_path / "plain.sqlite", fingerprint="toy") as st:
        ref = {t.index: t for t in st.trials()}
    for i, t in trials.items():
        m = dict(t.metrics)
        del m["context_pid"]
        assert m == ref[i].metrics and t.margins == ref[i].margins


def test_resume_runs_only_missing_trials(toy_campaign, tmp_path):
    c = load_campaign(toy_campaign(trials=20, batch=6))
    _, full = _run(c, tmp_path / "full.sqlite", workers=1)
    db = tmp_path / "part.sqlite"
    _run(c, db, workers=1)
    con = sqlite3.connect(db)
    with con:
        con.execute("DELETE FROM trials WHERE idx IN (1, 7, 8, 19)")
    con.close()
    rep, rows = _run(c, db, workers=1)
    assert rep.stored_before == 16 and rep.simulated == 4 and rows == full
    rep, rows = _run(c, db, workers=1)          # nothing left to do
    assert rep.simulated == 0 and rows == full


def test_extending_a_campaign_keeps_earlier_trials(toy_campaign, tmp_path):
    c = load_campaign(toy_campaign(trials=10, batch=4))
    db = tmp_path / "ext.sqlite"
    _, first = _run(c, db, workers=1)
    rep, rows = _run(c.with_trials(18), db, workers=1)
    assert rep.stored_before == 10 and rep.simulated == 8 and rows[:10] == first
    _, direct = _run(c.with_trials(18), tmp_path / "direct.sqlite", workers=1)
    assert rows == direct


KILL_SCRIPT = """
import sys
from verification.campaign import load_campaign
from verification.runner import run_campaign
from verification.store import TrialStore
c = load_campaign(sys.argv[1])
with TrialStore(sys.argv[2], fingerprint="toy") as st:
    run_campaign(c, "verification.testing:toy_oscillator", store=st, workers=2, progress=False)
"""


def test_sigkill_mid_run_then_resume_equals_uninterrupted(toy_campaign, tmp_path):
    path = toy_campaign(trials=40, batch=4, simulation="sleep_s_per_trial = 0.04")
    c = load_campaign(path)
    db = tmp_path / "killed.sqlite"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(path), str(db)], start_new_session=True)
    try:
        seen, deadline = 0, time.monotonic() + 90
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
            if db.exists():
                try:
                    con = sqlite3.connect(db, timeout=1)
                    seen = con.execute("SELECT COUNT(*) FROM trials").fetchone()[0]
                    con.close()
                except sqlite3.OperationalError:
                    continue
                if seen >= 8:
                    break
        os.killpg(proc.pid, signal.SIGKILL)     # the runner and its pool workers
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    rep, resumed = _run(c, db, workers=1)
    assert 8 <= rep.stored_before < 40, "the kill must land mid-run"
    assert rep.simulated == 40 - rep.stored_before
    _, clean = _run(c, tmp_path / "clean.sqlite", workers=1)
    assert resumed == clean


def test_store_rejects_another_campaign(tmp_path):
    db = tmp_path / "s.sqlite"
    TrialStore(db, fingerprint="aaa").close()
    with pytest.raises(StoreError, match="different campaign"):
        TrialStore(db, fingerprint="bbb")
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    with pytest.raises(StoreError, match="not a trial store"):
        TrialStore(tmp_path / "junk.sqlite")


def test_series_encoding_round_trip_is_exact_and_deterministic():
    s = {"t": np.arange(5) * 0.1, "theta": np.array([1e-300, -0.0, np.pi, np.nan, np.inf]),
         "n": np.arange(3, dtype=np.int32)}
    blob = encode_series(s)
    back = decode_series(blob)
    assert encode_series(back) == blob and back["n"].dtype == np.int32
    assert all(np.array_equal(back[k], s[k], equal_nan=True) for k in s)


def test_trial_function_errors_keep_committed_trials(toy_campaign, tmp_path):
    c = load_campaign(toy_campaign(trials=12, batch=4, trial_fn="verification.testing:raises_on_trial",
                                   simulation="raise_on = 9"))
    db = tmp_path / "err.sqlite"
    with TrialStore(db, fingerprint="x") as st:
        with pytest.raises(RuntimeError, match="toy failure on trial 9"):
            run_campaign(c, "verification.testing:raises_on_trial", store=st, workers=1, progress=False)
        assert st.done() == set(range(8))

    def short(campaign, specs):
        return toy_oscillator(campaign, specs)[:-1]
    with TrialStore(tmp_path / "short.sqlite") as st:
        with pytest.raises(TrialFunctionError, match="returned 3 results for 4"):
            run_campaign(c, short, store=st, workers=1, progress=False)


# --- falsifier ------------------------------------------------------------------------------

BOWL = """
[uncertainty]
"ground.friction" = {{ dist = "uniform", low = 0.6, high = 1.0 }}
"push.impulse" = {{ dist = "uniform", low = 0.0, high = 0.3 }}
"chassis.mass" = {{ dist = "fixed", value = 2.8 }}
[falsify]
budget = {budget}
seed = {seed}
popsize = 10
"""


def _bowl(tmp_path, budget=400, seed=3):
    p = tmp_path / "bowl.toml"
    p.write_text('name = "bowl"\nvehicle = "reference"\ncontroller = "lqr"\ntrials = 10\nseed = 7\n'
                 'trial_fn = "verification.testing:toy_bowl"\n' + textwrap.dedent(BOWL.format(budget=budget, seed=seed)))
    return load_campaign(p)


def test_falsifier_finds_the_known_worst_case_and_it_replays(tmp_path):
    c = _bowl(tmp_path)
    assert [d.key for d in search_space(c)] == ["ground.friction", "push.impulse"]   # fixed keys are not searched
    r = falsify(c, toy_bowl)
    # the known minimum: −0.1 − 0.001|w|, w the first normal after the parameter draws of the noise stream
    _, rng = draw_trial(c, TrialSpec(0, c.seed), nominal_parameters(c))
    best = BOWL_WORST_MARGIN - 0.001 * abs(rng.standard_normal())
    assert r.evaluations <= 400 and r.evaluations == 20 * (1 + r.generations)
    assert best <= r.worst.min_margin < best + 0.003
    assert r.worst.params["push.impulse"] == pytest.approx(BOWL_CENTRE[0], abs=0.01)
    assert r.worst.params["ground.friction"] == pytest.approx(BOWL_CENTRE[1], abs=0.014)
    assert r.worst.violates and 1 <= len(r.counterexamples) <= 5 and r.counterexamples[0] == r.worst
    assert r.worst.params["chassis.mass"] == 2.8
    # random sampling of the same box rarely gets this close: the search beats its own budget of random draws
    rand = toy_bowl(c, [TrialSpec(i, c.seed) for i in range(r.evaluations)])
    rand_best = min(1 - m.metrics["max_abs_theta_2s_after_handover_rad"] / c.requirements.tilt_bound_rad for m in rand)
    assert r.worst.min_margin < rand_best
    # stored by its explicit parameters, the counterexample replays to the same margin
    path = save_counterexample(r.worst, tmp_path / "cx" / "worst.json")
    cx = load_counterexample(path)
    assert cx == r.worst
    rp = replay(cx, c, "verification.testing:toy_bowl")
    assert rp.min_margin == r.worst.min_margin and rp.margins == r.worst.margins and rp.same_campaign


def test_falsifier_is_seeded_and_budgeted(tmp_path):
    seen = []
    a = falsify(_bowl(tmp_path, budget=100, seed=5), toy_bowl, progress=lambda *g: seen.append(g))
    b = falsify(_bowl(tmp_path, budget=100, seed=5), toy_bowl)
    assert a.worst == b.worst and a.evaluations == b.evaluations <= 100
    # progress: one call per generation, simulations counted up to the total, best margin non-increasing
    assert [g[0] for g in seen] == list(range(1, a.generations + 1))
    assert seen[-1][1] == a.evaluations and all(x[2] >= y[2] for x, y in zip(seen, seen[1:]))
    assert seen[-1][2] == a.worst.min_margin
    from plants.checks import InputError
    with pytest.raises(InputError, match="budget"):
        falsify(_bowl(tmp_path, budget=30), toy_bowl)


def test_fingerprint_follows_the_trial_code(tmp_path, monkeypatch):
    """A store written by another version of the plant/controller code is refused, not resumed."""
    import shutil
    from pathlib import Path
    from verification import campaign as C
    c = load_campaign("quick")
    here = C.__file__
    version = C.code_version()
    assert len(version) == 64 and C.fingerprint(c) == C.fingerprint(c)
    # a copy of the trial code elsewhere hashes the same (paths relative to the package root) ...
    root = tmp_path / "tree"
    for entry in C._TRIAL_CODE:
        src = Path(here).resolve().parent.parent / entry
        dst = root / entry
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copytree(src, dst) if src.is_dir() else shutil.copy2(src, dst)
    monkeypatch.setattr(C, "__file__", str(root / "verification" / "campaign.py"))
    assert C.code_version() == version
    db = tmp_path / "s.sqlite"
    TrialStore(db, fingerprint=C.fingerprint(c)).close()
    # ... one changed byte in a controller changes it, and the store then refuses the campaign
    law = root / "controllers" / "tiltup.py"
    law.write_bytes(law.read_bytes() + b"\n")
    assert C.code_version() != version
    with pytest.raises(StoreError, match="different campaign or code version"):
        TrialStore(db, fingerprint=C.fingerprint(c))
