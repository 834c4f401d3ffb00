"""``tiltup verify [CAMPAIGN.toml] [--quick]``: run a Monte Carlo campaign and write its report.

Runs every trial of the campaign not yet in its store (a local process pool, or a
Dask cluster with ``--scheduler``; resumable), optionally the falsifier
(verification/falsify.py), then writes report.md, report.html, summary.json,
junit.xml and the plots into ``--out`` (default ``reports/<campaign name>/``;
the trial store is ``trials.sqlite`` there unless ``--db`` says otherwise).

Exit status: 0 when every requirement holds at the campaign's confidence
(Clopper–Pearson upper bound ≤ target failure rate), 1 when one does not,
2 on bad input.
"""
from __future__ import annotations

import sys
from pathlib import Path

from plants.checks import InputError
from .campaign import DEFAULT_TRIAL_FN, fingerprint, load_campaign
from .falsify import falsify
from .report import summarise, write_report
from .runner import resolve_trial_fn, run_campaign
from .store import TrialStore


def add_parser(sub):
    p = sub.add_parser("verify", help="Monte Carlo campaign on the closed loop: statistics, worst case, reports")
    p.add_argument("campaign", nargs="?", help="campaign TOML or built-in name (quick, default); default: default")
    p.add_argument("--quick", action="store_true", help="run the built-in quick campaign (60 trials)")
    p.add_argument("--out", metavar="DIR", help="report directory (default: reports/<campaign name>/)")
    p.add_argument("--workers", type=int, metavar="N", help="local worker processes (default: CPU count; 1 = inline)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address, e.g. tcp://host:8786")
    p.add_argument("--db", metavar="PATH", help="trial store (default: OUT/trials.sqlite); reused to resume")
    p.add_argument("--trials", type=int, metavar="N", help="override the campaign's number of trials")
    p.add_argument("--trial-fn", metavar="MODULE:FUNC", help=f"trial function (default: the campaign's, else {DEFAULT_TRIAL_FN})")
    p.add_argument("--no-falsify", action="store_true", help="skip the worst-case search")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    if args.quick and args.campaign:
        raise InputError("give a campaign file or --quick, not both")
    campaign = load_campaign("quick" if args.quick else (args.campaign or "default"))
    if args.trials is not None:
        if args.trials < 1:
            raise InputError(f"--trials {args.trials}: must be >= 1")
        campaign = campaign.with_trials(args.trials)
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: must be >= 1")
    ref = args.trial_fn or campaign.trial_fn or DEFAULT_TRIAL_FN
    try:
        resolve_trial_fn(ref)
    except InputError as exc:
        if ref == DEFAULT_TRIAL_FN:
            raise InputError(f"the closed-loop trial function {ref} is not available ({exc}); "
                             "name one with trial_fn in the campaign or --trial-fn MODULE:FUNC") from None
        raise
    if ref == DEFAULT_TRIAL_FN:
        # the closed loop's own options, checked before anything runs or is written
        from .trial import supervisor_settings
        supervisor_settings(campaign)
    out = Path(args.out) if args.out else Path("reports") / campaign.name
    db = Path(args.db) if args.db else out / "trials.sqlite"
    with TrialStore(db, fingerprint=fingerprint(campaign, ref)) as store:
        rep = run_campaign(campaign, ref, store=store, workers=args.workers, scheduler=args.scheduler,
                           progress=not args.no_progress)
        fal = None
        if campaign.falsify.budget > 0 and not args.no_falsify:
            print(f"falsifying: up to {campaign.falsify.budget} simulations", file=sys.stderr)
            def report_generation(gen, sims, best):
                print(f"  falsify: generation {gen}, {sims} simulations, smallest margin {best:.4g}",
                      file=sys.stderr, flush=True)
            fal = falsify(campaign, ref, progress=None if args.no_progress else report_generation)
        summary = summarise(campaign, store, falsification=fal, run=rep)
        write_report(summary, store, out)
    o = summary.overall
    lvl = f"{100 * o.confidence:g} %"
    print(f"{campaign.name}: {o.trials} trials ({rep.simulated} simulated now, {rep.stored_before} resumed), "
          f"{o.failures} failed")
    print(f"failure-rate upper bound {o.failure_rate_upper:.4g} at {lvl} (target {o.target:g}); "
          f"Wilson [{o.wilson[0]:.4g}, {o.wilson[1]:.4g}]")
    for r in summary.requirements:
        if r.failures:
            print(f"  {r.name}: {r.failures} failures, worst margin {r.worst_margin:.3g} (trial {r.worst_trial})")
    if fal is not None:
        print(f"worst case found: margin {fal.worst.min_margin:.4g} after {fal.evaluations} simulations")
    print(f"{'HOLDS' if summary.holds else 'DOES NOT HOLD'}; report in {out}/")
    return 0 if summary.holds else 1
