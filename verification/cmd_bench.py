"""``tiltup bench [--quick] [--json] [--rows 1,4]``: the benchmark table of verification/bench.py.

Exit 0; 1 if a row raised (it is printed as FAILED, the other rows still run); 2 on bad arguments.
"""
from __future__ import annotations

import sys

from plants.checks import InputError


def add_parser(sub):
    p = sub.add_parser("bench", help="benchmarks: ours beside the obvious alternative, as ratios (issue 10)")
    p.add_argument("--quick", action="store_true", help="fewer samples and cases (about a minute)")
    p.add_argument("--json", action="store_true", help="print JSON instead of the text table")
    p.add_argument("--rows", default=None, help="comma-separated row numbers to run (default: all)")
    p.set_defaults(func=run)
    return p


def _rows(text):
    if text is None:
        return None
    try:
        rows = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise InputError(f"--rows = {text!r}: must be comma-separated integers, e.g. 1,4") from None
    if not rows or any(r < 1 for r in rows):
        raise InputError(f"--rows = {text!r}: must be comma-separated integers >= 1")
    return rows


def run(args) -> int:
    from verification import bench
    rows = _rows(args.rows)
    info = bench.machine()
    results = bench.run_bench(args.quick, rows, progress=lambda m: print(m, file=sys.stderr, flush=True))
    out = bench.to_json(results, info, args.quick) if args.json else bench.format_table(results, info, args.quick)
    print(out)
    # A row that raised is printed as FAILED; the command then exits 1.
    return 1 if any(isinstance(r, bench.Skipped) and r.failed for r in results) else 0
