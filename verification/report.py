"""Campaign reports: the statistics of a finished campaign, written as md, html, json and JUnit.

:func:`summarise` reads the trial store and computes

* the trial pass rate with the exact one-sided Clopper–Pearson upper bound on
  the failure rate at the campaign's confidence (and at 95 %) and the Wilson
  interval (verification/stats.py); the verdict holds when the bound is at most
  the target failure rate;
* per requirement: applicable trials, failures, the worst margin and its trial,
  and the same bound on that requirement's failure rate;
* every failing trial with its root seed, spawn key and the one-line command
  that replays it (``tiltup run VEHICLE --campaign FILE --seed ROOT --trial I``).

:func:`write_report` writes, into a temporary directory first and then moved
into place (so a failure leaves no half-written report): ``report.md`` (links
the PNGs), ``report.html`` (PNGs embedded as base64), ``summary.json``,
``junit.xml`` (one testcase per requirement plus one for the trial pass rate,
counts as properties, a failure element when it does not hold at the stated
confidence), the plots (θ envelopes about the handover, a histogram of the
command jump at the switch, margins against each uncertain parameter, the worst
trial's time series) and the falsifier's counterexamples as JSON.

Plots use matplotlib's object API (``matplotlib.figure.Figure``, Agg canvas):
no pyplot, no global state.
"""
from __future__ import annotations

import base64
import html
import json
import math
import os
import shutil
import tempfile
import warnings
import xml.etree.ElementTree as ET
from dataclasses import asdict
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .campaign import Campaign, replay_command
from .falsify import FalsifyResult, save_counterexample
from .requirements import REQUIREMENTS, min_margin
from .runner import RunReport
from .stats import PassRate, clopper_pearson_upper, pass_rate
from .store import TrialStore

__all__ = ["RequirementSummary", "FailingTrial", "Summary", "summarise", "summary_json", "junit_xml",
           "write_report", "REPORT_FILES", "PLOTS"]

PLOTS = ("theta_envelope.png", "handover_jump_hist.png", "margins_vs_params.png", "worst_trial.png")
REPORT_FILES = ("report.md", "report.html", "summary.json", "junit.xml") + PLOTS


class RequirementSummary(NamedTuple):
    name: str
    statement: str
    applicable: int                 #: trials where it applies
    failures: int
    worst_margin: float | None      #: dimensionless, None if it never applied
    worst_trial: int | None
    failure_rate_upper: float       #: Clopper–Pearson bound over all trials at the campaign confidence
    holds: bool


class FailingTrial(NamedTuple):
    index: int
    root_seed: int
    failed: tuple[str, ...]         #: requirements with a negative margin
    min_margin: float
    command: str                    #: replays it


class Summary(NamedTuple):
    campaign: Campaign
    planned: int                    #: trials the campaign asks for
    overall: PassRate               #: over the stored trials with index < planned
    requirements: tuple[RequirementSummary, ...]
    failing: tuple[FailingTrial, ...]
    worst_trial: int | None         #: lowest min margin
    falsification: FalsifyResult | None
    run: RunReport | None

    @property
    def complete(self) -> bool:
        return self.overall.trials == self.planned

    @property
    def holds(self) -> bool:
        """Every requirement holds at the stated confidence, over the complete campaign."""
        return self.complete and self.overall.holds and all(r.holds for r in self.requirements)


def summarise(campaign: Campaign, store: TrialStore, *, falsification: FalsifyResult | None = None,
              run: RunReport | None = None) -> Summary:
    """Statistics of the stored trials of ``campaign`` (module docstring)."""
    req = campaign.requirements
    names = [q.name for q in REQUIREMENTS]
    app = dict.fromkeys(names, 0)
    fails = dict.fromkeys(names, 0)
    worst = dict.fromkeys(names)
    worst_at = dict.fromkeys(names)
    failing = []
    n = k = 0
    lowest, lowest_at = math.inf, None
    for t in store.trials(limit=campaign.trials):
        n += 1
        for name in names:
            m = t.margins.get(name)
            if m is None:
                continue
            app[name] += 1
            if m < 0:
                fails[name] += 1
            if worst[name] is None or m < worst[name]:
                worst[name], worst_at[name] = m, t.index
        mm = min_margin(t.margins)
        if mm < lowest:
            lowest, lowest_at = mm, t.index
        if not t.passed:
            k += 1
            failing.append(FailingTrial(
                index=t.index, root_seed=t.root_seed,
                failed=tuple(nm for nm in names if t.margins.get(nm) is not None and t.margins[nm] < 0),
                min_margin=mm, command=replay_command(campaign, t.index)))
    if n == 0:
        from plants.checks import InputError
        raise InputError(f"{store.path}: no trials stored for campaign {campaign.name!r}")
    reqs = []
    for q in REQUIREMENTS:
        up = clopper_pearson_upper(fails[q.name], n, req.confidence)
        reqs.append(RequirementSummary(
            name=q.name, statement=q.statement(req), applicable=app[q.name], failures=fails[q.name],
            worst_margin=worst[q.name], worst_trial=worst_at[q.name], failure_rate_upper=up,
            holds=bool(up <= req.target_failure_rate)))
    return Summary(campaign=campaign, planned=campaign.trials,
                   overall=pass_rate(k, n, target=req.target_failure_rate, confidence=req.confidence),
                   requirements=tuple(reqs), failing=tuple(failing), worst_trial=lowest_at,
                   falsification=falsification, run=run)


# --- machine-readable outputs -------------------------------------------------------------

def _cx_json(cx):
    return None if cx is None else asdict(cx)


def summary_json(s: Summary) -> dict:
    c, o = s.campaign, s.overall
    out = {
        "campaign": c.name, "campaign_file": c.source, "vehicle": c.vehicle, "controller": c.controller.value,
        "root_seed": c.seed, "planned_trials": s.planned, "complete": s.complete,
        "trials": o.trials, "failures": o.failures, "pass_rate": o.pass_rate, "failure_rate": o.failure_rate,
        "failure_rate_upper_95": o.failure_rate_upper_95,
        "failure_rate_upper": o.failure_rate_upper, "confidence": o.confidence,
        "target_failure_rate": o.target, "wilson_interval": list(o.wilson),
        "trials_needed": o.trials_needed, "holds": s.holds,
        "requirements": {r.name: {"statement": r.statement, "applicable": r.applicable, "failures": r.failures,
                                  "worst_margin": r.worst_margin, "worst_trial": r.worst_trial,
                                  "failure_rate_upper": r.failure_rate_upper, "holds": r.holds}
                         for r in s.requirements},
        "thresholds": asdict(c.requirements),
        "failing_seeds": [{"trial": f.index, "root_seed": f.root_seed, "spawn_key": [f.index], "failed": list(f.failed),
                           "min_margin": f.min_margin, "command": f.command} for f in s.failing],
        "worst_trial": s.worst_trial,
        "falsification": None,
        "run": None,
    }
    if s.falsification is not None:
        fr = s.falsification
        out["falsification"] = {"evaluations": fr.evaluations, "invalid_points": fr.invalid,
                                "budget": fr.budget, "generations": fr.generations,
                                "dims": list(fr.dims), "worst_margin": fr.worst.min_margin,
                                "worst": _cx_json(fr.worst),
                                "counterexamples": len(fr.counterexamples)}
    if s.run is not None:
        r = s.run
        out["run"] = {"simulated": r.simulated, "stored_before": r.stored_before, "elapsed_s": r.elapsed_s,
                      "backend": r.backend.value, "workers": r.workers}
    return out


def _fmt(x, spec=".3g"):
    return "–" if x is None else format(x, spec)


def junit_xml(s: Summary) -> bytes:
    """JUnit XML: one testcase per requirement and one for the trial pass rate."""
    o = s.overall
    suite_name = f"tiltup.verify.{s.campaign.name}"
    tests = len(s.requirements) + 1
    nfail = sum(not r.holds for r in s.requirements) + (not (o.holds and s.complete))
    root = ET.Element("testsuites", name="tiltup verify", tests=str(tests), failures=str(nfail))
    suite = ET.SubElement(root, "testsuite", name=suite_name, tests=str(tests), failures=str(nfail), errors="0",
                          skipped="0")
    props = ET.SubElement(suite, "properties")
    for key, val in (("campaign_file", s.campaign.source), ("vehicle", s.campaign.vehicle),
                     ("controller", s.campaign.controller.value), ("root_seed", s.campaign.seed),
                     ("trials", o.trials), ("failures", o.failures), ("confidence", o.confidence),
                     ("target_failure_rate", o.target)):
        ET.SubElement(props, "property", name=key, value=str(val))

    def case(name, holds, pairs, message):
        tc = ET.SubElement(suite, "testcase", classname=suite_name, name=name, time="0")
        p = ET.SubElement(tc, "properties")
        for k, v in pairs:
            ET.SubElement(p, "property", name=k, value=str(v))
        if not holds:
            f = ET.SubElement(tc, "failure", message=message, type="RequirementNotMet")
            f.text = message

    level = f"{100 * o.confidence:g} %"
    for r in s.requirements:
        case(r.name, r.holds,
             [("statement", r.statement), ("trials", o.trials), ("applicable", r.applicable), ("failures", r.failures),
              ("worst_margin", _fmt(r.worst_margin, ".6g")), ("worst_trial", r.worst_trial),
              ("failure_rate_upper", f"{r.failure_rate_upper:.6g}")],
             f"{r.name}: {r.failures} of {o.trials} trials fail; failure-rate upper bound {r.failure_rate_upper:.4g} "
             f"at {level} exceeds the target {o.target:g} ({r.statement})")
    msg = (f"{o.failures} of {o.trials} trials fail; upper bound {o.failure_rate_upper:.4g} at {level} exceeds the "
           f"target {o.target:g}; {o.trials_needed} trials with at most {o.failures} failures would be needed")
    if not s.complete:
        msg = f"incomplete campaign: {o.trials} of {s.planned} trials stored"
    case("trial_pass_rate", o.holds and s.complete,
         [("trials", o.trials), ("failures", o.failures), ("failure_rate_upper", f"{o.failure_rate_upper:.6g}"),
          ("wilson_low", f"{o.wilson[0]:.6g}"), ("wilson_high", f"{o.wilson[1]:.6g}")], msg)
    ET.indent(root)
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


# --- plots --------------------------------------------------------------------------------

class _PlotData(NamedTuple):
    mins: np.ndarray            # (n,) min margin per trial
    passed: np.ndarray          # (n,) bool
    params: dict                # key -> (n,) values (NaN where absent)
    jump_frac: np.ndarray       # (n,) command jump / torque limit (NaN where n/a)
    tau: np.ndarray | None      # time grid about the handover, s
    env: np.ndarray | None      # (n_h, len(tau)) θ about the handover, rad


def _collect(campaign: Campaign, store: TrialStore) -> _PlotData:
    n = min(store.count(), campaign.trials)
    keys = sorted({k for k, _ in campaign.uncertainty} | {k for k, _, _ in campaign.falsify.box})
    mins = np.empty(n)
    passed = np.empty(n, bool)
    params = {k: np.full(n, np.nan) for k in keys}
    jump = np.full(n, np.nan)
    tau = env = None
    if campaign.store_series:
        tau = np.linspace(-1.0, min(campaign.duration, campaign.requirements.tilt_window_s + 3.0), 401)
        env = np.full((n, tau.size), np.nan)
    for j, t in enumerate(store.trials(with_series=campaign.store_series, limit=campaign.trials)):
        if j >= n:
            break
        mins[j] = min_margin(t.margins)
        passed[j] = t.passed
        for k in keys:
            if k in t.params and t.params[k] is not None:
                params[k][j] = t.params[k]
        cj, tl = t.metrics.get("command_jump_max_Nm"), t.metrics.get("torque_limit_Nm")
        if cj is not None and tl:
            jump[j] = cj / tl
        th = t.metrics.get("handover_time_s")
        ser = t.series
        if env is not None and ser is not None and th is not None and "t" in ser and "theta" in ser:
            env[j] = np.interp(tau + th, ser["t"], ser["theta"], left=np.nan, right=np.nan)
    return _PlotData(mins[:n], passed[:n], params, jump, tau, env)


def _figure(w=7.0, h=4.0):
    from matplotlib.figure import Figure
    return Figure(figsize=(w, h), dpi=90, layout="constrained")


def _plot_envelope(d: _PlotData, campaign, path):
    fig = _figure()
    ax = fig.subplots()
    bound = math.degrees(campaign.requirements.tilt_bound_rad)
    ok = d.env is not None and np.isfinite(d.env).any()
    if ok:
        deg = np.degrees(d.env)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)   # columns where no trial has data
            lo, hi = np.nanmin(deg, axis=0), np.nanmax(deg, axis=0)
            p5, p50, p95 = np.nanpercentile(deg, [5, 50, 95], axis=0)
        ax.fill_between(d.tau, lo, hi, color="C0", alpha=0.2, label="min–max")
        ax.fill_between(d.tau, p5, p95, color="C0", alpha=0.4, label="5–95 %")
        ax.plot(d.tau, p50, color="C0", lw=1.2, label="median")
        if not d.passed.all():
            for row in deg[~d.passed][:20]:
                ax.plot(d.tau, row, color="C3", lw=0.6, alpha=0.7)
            ax.plot([], [], color="C3", lw=0.6, label="failing trials")
    else:
        ax.text(0.5, 0.5, "no θ series stored", transform=ax.transAxes, ha="center")
    for s in (1, -1):
        ax.axhline(s * bound, color="k", ls="--", lw=0.8)
    ax.axvline(0.0, color="k", lw=0.5)
    ax.axvspan(0.0, campaign.requirements.tilt_window_s, color="0.9", zorder=-1)
    ax.set_xlabel("time from handover (s)")
    ax.set_ylabel("θ (deg)")
    ax.set_title(f"θ envelope about the handover, ±{bound:g}° bound")
    ax.legend(loc="upper right", fontsize=8)
    fig.savefig(path)


def _plot_jump(d: _PlotData, campaign, path):
    fig = _figure()
    ax = fig.subplots()
    frac = d.jump_frac[np.isfinite(d.jump_frac)] * 100
    if frac.size:
        ax.hist(frac, bins=min(40, max(5, frac.size // 5)), color="C0")
    else:
        ax.text(0.5, 0.5, "no handover", transform=ax.transAxes, ha="center")
    ax.axvline(100 * campaign.requirements.command_jump_fraction, color="C3", ls="--", label="limit")
    ax.set_xlabel("command jump at the switch (% of the wheel torque limit)")
    ax.set_ylabel("trials")
    ax.legend()
    fig.savefig(path)


def _plot_margins(d: _PlotData, campaign, path):
    keys = [k for k, v in d.params.items() if np.isfinite(v).any()]
    ncol = 3 if len(keys) > 4 else max(1, len(keys))
    nrow = max(1, math.ceil(len(keys) / ncol))
    fig = _figure(3.0 * ncol, 2.4 * nrow)
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False)).ravel()
    for ax, k in zip(axes, keys):
        x = d.params[k]
        ax.scatter(x[d.passed], d.mins[d.passed], s=6, color="C0")
        ax.scatter(x[~d.passed], d.mins[~d.passed], s=10, color="C3")
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_xlabel(k, fontsize=8)
        ax.set_ylabel("min margin", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes[len(keys):]:
        ax.set_axis_off()
    if not keys:
        axes[0].text(0.5, 0.5, "no uncertain parameters", transform=axes[0].transAxes, ha="center")
    fig.savefig(path)


def _plot_worst(campaign, store, index, path):
    t = None if index is None else store.get(index, with_series=True)
    ser = None if t is None else t.series
    chans = [] if not ser or "t" not in ser else [k for k in ser if k != "t" and np.ndim(ser[k]) == 1]
    fig = _figure(7.0, 1.8 * max(1, len(chans)) + 0.6)
    axes = np.atleast_1d(fig.subplots(max(1, len(chans)), 1, sharex=True, squeeze=False)).ravel()
    if not chans:
        axes[0].text(0.5, 0.5, "no time series stored", transform=axes[0].transAxes, ha="center")
    th = None if t is None else t.metrics.get("handover_time_s")
    for ax, k in zip(axes, chans):
        y = ser[k]
        if k == "theta":
            ax.plot(ser["t"], np.degrees(y), lw=0.9)
            ax.set_ylabel("θ (deg)", fontsize=8)
        else:
            ax.plot(ser["t"], y, lw=0.9)
            ax.set_ylabel(k, fontsize=8)
        if th is not None:
            ax.axvline(th, color="k", ls=":", lw=0.8)
    axes[-1].set_xlabel("time (s)")
    if t is not None:
        axes[0].set_title(f"worst trial {t.index} (min margin {min_margin(t.margins):.3g})", fontsize=9)
    fig.savefig(path)


# --- documents ----------------------------------------------------------------------------

def _blocks(s: Summary):
    """The report as a list of (kind, payload) blocks, rendered to md and html."""
    c, o = s.campaign, s.overall
    lvl = f"{100 * o.confidence:g} %"
    verdict = "HOLDS" if s.holds else "DOES NOT HOLD"
    b = [("h1", f"tiltup verify: {c.name}"),
         ("p", f"Vehicle `{c.vehicle}`, controller `{c.controller.value}`, campaign file `{c.source}`, "
               f"root seed {c.seed}, {s.planned} trials of {c.duration:g} s."),
         ("p", f"**Verdict: {verdict}** — claim: failure rate ≤ {o.target:g} at {lvl} confidence "
               f"(exact one-sided Clopper–Pearson bound {o.failure_rate_upper:.4g}).")]
    if not s.complete:
        b.append(("p", f"**Incomplete:** only {o.trials} of {s.planned} trials are stored."))
    b.append(("h2", "Trials"))
    b.append(("table", ["quantity", "value"], [
        ["trials", str(o.trials)], ["failures", str(o.failures)], ["pass rate", f"{o.pass_rate:.4f}"],
        [f"failure-rate upper bound ({lvl}, Clopper–Pearson)", f"{o.failure_rate_upper:.4g}"],
        ["failure-rate upper bound (95 %)", f"{o.failure_rate_upper_95:.4g}"],
        [f"Wilson interval ({lvl}, two-sided)", f"[{o.wilson[0]:.4g}, {o.wilson[1]:.4g}]"],
        ["target failure rate", f"{o.target:g}"],
        [f"trials needed for the target with {o.failures} failures", str(o.trials_needed)],
    ]))
    b.append(("h2", "Requirements"))
    b.append(("p", "Margins are dimensionless, in [−1, 1]: positive = met, −1 = outright failure; "
                   "'applicable' counts the trials the requirement applies to."))
    b.append(("table", ["requirement", "statement", "applicable", "failures", "worst margin", "worst trial",
                        f"upper bound ({lvl})", "holds"],
              [[q.name, q.statement, str(q.applicable), str(q.failures), _fmt(q.worst_margin, ".4g"),
                _fmt(q.worst_trial, "d"), f"{q.failure_rate_upper:.4g}", "yes" if q.holds else "**no**"]
               for q in s.requirements]))
    b.append(("h2", "Failing trials"))
    if s.failing:
        b.append(("table", ["trial", "root seed", "failed", "min margin", "replay"],
                  [[str(f.index), str(f.root_seed), ", ".join(f.failed), f"{f.min_margin:.4g}", f"`{f.command}`"]
                   for f in s.failing]))
    else:
        b.append(("p", "None."))
    fr = s.falsification
    b.append(("h2", "Worst-case search (falsification)"))
    if fr is None:
        b.append(("p", "Not run (falsify.budget = 0 or --no-falsify)."))
    else:
        w = fr.worst
        b.append(("p", f"Differential evolution over {len(fr.dims)} dimensions ({', '.join(fr.dims)}), "
                       f"{fr.evaluations} search points of a budget of {fr.budget}"
                       f"{f' ({fr.invalid} gave no valid vehicle and were not simulated)' if fr.invalid else ''}, "
                       f"{fr.generations} generations. "
                       f"Smallest margin found: **{w.min_margin:.4g}** "
                       f"({'a counterexample' if w.violates else 'no violation found'}); "
                       f"{len(fr.counterexamples)} distinct counterexample(s) stored as JSON."))
        b.append(("table", ["parameter", "worst-case value (SI)"], [[k, f"{v:.6g}"] for k, v in sorted(w.params.items())]))
    b.append(("h2", "Plots"))
    for name, cap in zip(PLOTS, ("θ envelopes about the handover", "command jump at the switch",
                                 "min margin against each uncertain parameter", "worst trial's time series")):
        b.append(("img", name, cap))
    return b


def _md(blocks) -> str:
    out = []
    for kind, *p in blocks:
        if kind == "h1":
            out.append(f"# {p[0]}\n")
        elif kind == "h2":
            out.append(f"## {p[0]}\n")
        elif kind == "p":
            out.append(p[0] + "\n")
        elif kind == "table":
            head, rows = p
            cell = lambda x: str(x).replace("|", "\\|")  # noqa: E731
            out.append("| " + " | ".join(map(cell, head)) + " |")
            out.append("|" + "---|" * len(head))
            out.extend("| " + " | ".join(map(cell, row)) + " |" for row in rows)
            out.append("")
        elif kind == "img":
            out.append(f"![{p[1]}]({p[0]})\n")
    return "\n".join(out)


def _inline(text: str) -> str:
    # the small markdown subset used above: `code` and **bold**
    t = html.escape(text)
    parts = t.split("`")
    t = "".join(f"<code>{x}</code>" if i % 2 else x for i, x in enumerate(parts))
    parts = t.split("**")
    return "".join(f"<strong>{x}</strong>" if i % 2 else x for i, x in enumerate(parts))


def _html(blocks, tmp: Path, title: str) -> str:
    out = ["<!DOCTYPE html>", "<html><head><meta charset='utf-8'>", f"<title>{html.escape(title)}</title>",
           "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto}"
           "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;padding:3px 8px;"
           "font-size:90%;text-align:left}img{max-width:100%}</style></head><body>"]
    for kind, *p in blocks:
        if kind in ("h1", "h2"):
            out.append(f"<{kind}>{_inline(p[0])}</{kind}>")
        elif kind == "p":
            out.append(f"<p>{_inline(p[0])}</p>")
        elif kind == "table":
            head, rows = p
            out.append("<table><tr>" + "".join(f"<th>{_inline(h)}</th>" for h in head) + "</tr>")
            out.extend("<tr>" + "".join(f"<td>{_inline(x)}</td>" for x in row) + "</tr>" for row in rows)
            out.append("</table>")
        elif kind == "img":
            data = base64.b64encode((tmp / p[0]).read_bytes()).decode()
            out.append(f"<figure><img alt='{html.escape(p[1])}' src='data:image/png;base64,{data}'>"
                       f"<figcaption>{html.escape(p[1])}</figcaption></figure>")
    out.append("</body></html>")
    return "\n".join(out)


def write_report(summary: Summary, store: TrialStore, out_dir) -> list[Path]:
    """Write every report file into ``out_dir`` (module docstring); returns their paths.

    Everything is generated in a temporary directory inside ``out_dir`` and moved
    into place only when all of it succeeded; on failure the temporary directory
    is removed and the previous report, if any, is left as it was.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".report-"))
    try:
        c = summary.campaign
        d = _collect(c, store)
        _plot_envelope(d, c, tmp / PLOTS[0])
        _plot_jump(d, c, tmp / PLOTS[1])
        _plot_margins(d, c, tmp / PLOTS[2])
        _plot_worst(c, store, summary.worst_trial, tmp / PLOTS[3])
        names = list(REPORT_FILES)
        fr = summary.falsification
        if fr is not None:
            save_counterexample(fr.worst, tmp / "worst_case.json")
            names.append("worst_case.json")
            for i, cx in enumerate(fr.counterexamples, 1):
                save_counterexample(cx, tmp / f"counterexample-{i:02d}.json")
                names.append(f"counterexample-{i:02d}.json")
        (tmp / "summary.json").write_text(json.dumps(summary_json(summary), indent=2, allow_nan=True) + "\n")
        (tmp / "junit.xml").write_bytes(junit_xml(summary))
        blocks = _blocks(summary)
        (tmp / "report.md").write_text(_md(blocks))
        (tmp / "report.html").write_text(_html(blocks, tmp, f"tiltup verify: {c.name}"))
        # all generated: replace the old report (stale counterexamples of an older search go too)
        for old in list(out.glob("counterexample-*.json")) + [out / "worst_case.json"]:
            if old.name not in names and old.exists():
                old.unlink()
        for name in names:
            os.replace(tmp / name, out / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return [out / n for n in names]
