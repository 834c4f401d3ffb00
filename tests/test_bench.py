"""``tiltup bench``: runs, prints every registered row, JSON round trip, bad input.  No timing asserts."""
import json
import math
import re

import numpy as np
import pytest

from verification import bench
from verification.cli import main


def test_bench_quick_prints_every_registered_row(capsys):
    registered = bench.registered_rows()
    assert {k for k, _ in registered} >= {1, 4}
    code = main(["bench", "--quick"])
    out = capsys.readouterr().out
    lines = out.splitlines()
    # Exit 1 exactly when some row raised (printed FAILED); rows 1 and 4 (this module's) never do.
    assert code == (1 if "FAILED" in out else 0)
    assert lines[0].startswith("tiltup bench --quick:") and "CPUs" in lines[0]
    body = [ln for ln in lines[3:] if ln[:1].isdigit()]
    for k, fn in registered:
        mine = [ln for ln in body if ln.split()[0] == str(k)]
        assert mine, f"row {k} not printed"
        if isinstance(fn, bench.Skipped):
            assert any("skipped" in ln for ln in mine)
        if k in (1, 2, 4, 6):
            assert not any("FAILED" in ln for ln in mine), mine
    # Row 1: the four batch sizes and the hull case, each with a rate and (batch sizes) a ratio.
    row1 = [ln for ln in body if ln.split()[0] == "1"]
    for n in ("1 trial", "100 trials", "1,000 trials", "10,000 trials"):
        assert any(re.split(r"\s{2,}", ln)[1].endswith(n) for ln in row1 if "hull" not in ln), n
    assert any("hull" in ln for ln in row1)
    assert all("trial-steps/s" in ln for ln in row1)
    assert "solve_ivp" in out and "filterpy" in out
    # Row 2: the three batch sizes against solve_ivp, the python-control cases (at the control rate, C, and
    # continuous, B) and their like-for-like cases.
    row2 = [re.split(r"\s{2,}", ln)[1] for ln in body if ln.split()[0] == "2"]
    for case in ("from lying: 1 trial", "from lying: 30 trials batched", "from lying: 100 trials batched",
                 "100 trials vs python-control at the control rate", "100 trials vs python-control, continuous LQR",
                 "true state, balancing: 100 trials batched vs C", "true state, balancing: 100 trials batched vs B"):
        assert any(c.endswith(case) for c in row2), (case, row2)
    assert "input_output_response" in out
    # Row 6: 2 workers against 1, and the two runs stored the same per-trial metrics (not a timing).
    assert any("2 workers" in ln for ln in body if ln.split()[0] == "6")
    assert re.search(r"note \(row 6, .*per-trial metrics identical between the \d+ runs", out)


def test_bench_json_rows_and_stats_are_consistent(capsys):
    assert main(["bench", "--quick", "--json", "--rows", "4"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["quick"] is True and doc["machine"]["cpus"] >= 1
    rows = doc["rows"]
    assert rows and all(r["row"] == 4 for r in rows)
    for r in rows:
        o = r["ours"]
        assert o["q25"] <= o["median"] <= o["q75"] <= o["p99"] or math.isclose(o["median"], o["p99"])
        assert o["iqr"] == pytest.approx(o["q75"] - o["q25"])
        assert r["ratio"] == pytest.approx(r["baseline"]["median"] / o["median"])
        assert r["rate"] == pytest.approx(1.0 / o["median"])
        assert r["per"] == "trial-step"


def test_stats_against_numpy_and_the_dict_adapter():
    rng = np.random.default_rng(0)
    x = rng.exponential(size=101)
    s = bench.Stats.of(x)
    assert s.median == pytest.approx(np.median(x)) and s.n == 101
    assert s.p99 == pytest.approx(np.percentile(x, 99))
    assert s.iqr == pytest.approx(np.percentile(x, 75) - np.percentile(x, 25))
    assert bench.Stats.of(x).scaled(4).median == pytest.approx(np.median(x) / 4)
    with pytest.raises(ValueError):
        bench.Stats.of([])
    r = bench.row_from_dict(3, {"name": "x", "ours_median_s": 2e-5, "ours_p99_s": 5e-5, "baseline_median_s": 1e-4,
                                "goal": "g", "baseline": "b"})
    assert r.ratio == pytest.approx(5.0) and r.row == 3 and r.met is None
    text = bench.format_table([r], quick=True)
    assert "20 us" in text and "5x" in text
    json.loads(bench.to_json([r]))                      # NaN quartiles become null, still valid JSON


def test_missing_or_failing_rows_are_reported_not_fatal(monkeypatch):
    def broken(quick):
        raise RuntimeError("boom")

    def fine(quick):
        return bench.BenchRow(row=2, name="fine", per="call", ours=bench.Stats.of([1e-3, 2e-3]))
    monkeypatch.setattr(bench, "ROWS", [(5, broken), (2, fine)])
    monkeypatch.setattr(bench, "OPTIONAL_ROWS", [(6, "verification.bench_rows_does_not_exist", "row")])
    res = bench.run_bench(True)
    assert [r.row for r in res] == [2, 5, 6]
    assert isinstance(res[0], bench.BenchRow)
    assert res[1].failed and "RuntimeError: boom" in res[1].reason
    assert isinstance(res[2], bench.Skipped) and not res[2].failed
    text = bench.format_table(res)
    assert "FAILED: RuntimeError: boom" in text and "skipped: module not present" in text


def test_bad_rows_argument_is_one_line_exit_2(capsys):
    assert main(["bench", "--rows", "one"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--rows" in err[0] and "Traceback" not in err[0]


def test_closed_loop_baselines_do_the_same_work():
    """Row 2's baselines simulate the same system: the solve_ivp plant block in the same loop follows
    the RK4 plant block, and python-control's nlsys closed loop (continuous, B, and at the control rate, C)
    follows the batched true-state LQR."""
    from controllers.supervisor import Mode
    from plants import state as S
    from verification import bench_rows_loop as L
    design = L._design(True)
    # baseline A vs ours: 1.1 s from lying (hull contact; LYING, SPIN_UP, start of TILT_UP), same noise
    _, _, log_a, nfev = L._baseline_a(design, 1.1)
    _, _, log_o = L._ours_closed_loop(design, 1, 1.1, 1)
    assert nfev > 0 and np.array_equal(log_a.mode, log_o.mode) and log_o.mode.max() == Mode.TILT_UP
    # until a wheel first slips the two integrators agree to their tolerances ...
    k = int(np.flatnonzero(log_o.slipping[:, 0] | log_a.slipping[:, 0])[0])
    assert k > 400
    np.testing.assert_allclose(log_a.x[:k], log_o.x[:k], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(log_a.command[:k], log_o.command[:k], atol=1e-6)                    # N m
    # ... then the baseline sees the slip up to one period later (its stick flags change per period)
    np.testing.assert_allclose(log_a.x[:, 0, S.THETA], log_o.x[:, 0, S.THETA], atol=3e-3)          # rad
    # baseline B vs its like-for-like case: 0.2 s balancing from 3 deg (continuous vs 2 ms hold)
    _, _, th_b, calls = L._baseline_b(design, 0.2)
    _, _, th_o = L._ours_true_state_lqr(design, 2, 0.2, 1)
    assert calls > 0 and abs(th_b - L.THETA_START) > 0.02          # it moved: the LQR pulled θ in
    np.testing.assert_allclose(th_o, th_b, atol=2e-4)
    # baseline C (python-control, command held per 2 ms period) is the same sampled-data loop as that case
    _, _, th_c, calls_c = L._baseline_c(design, 0.2)
    assert calls_c > 0
    np.testing.assert_allclose(th_o, th_c, atol=1e-6)


def test_campaign_row_compares_metrics_per_trial():
    from verification import bench_rows_loop as L
    a = {0: {"x": 1.0, "y": math.nan, "z": None}, 1: {"x": 2.0, "y": 0.0, "z": 1.0}}
    assert L._metric_differences(a, {i: dict(m) for i, m in a.items()}) == {}    # NaN = NaN, None = None
    b = {0: dict(a[0]), 1: {"x": 2.0 + 1e-15, "y": 0.0, "z": None}}
    assert L._metric_differences(a, b) == {1: ["x", "z"]}
    assert L._metric_differences(a, {0: a[0]}) == {1: ["<missing>"]}
