"""Benchmark of the balance MPC against a plain sparse OSQP MPC, and of its OSQP-generated C code.

    python3 benchmarks/bench_mpc.py [--quick] [--json] [--no-c]

The problem, the state sequence and what is timed are described in verification/bench_rows_mpc.py
(the code is there so that ``tiltup bench`` can import it).  Times in µs; "OSQP" is OSQP's own
update + solve time inside C (``info.run_time``), "wall" is around the Python call.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

# One BLAS thread: on the shared 2-core machine OpenBLAS's thread pool made the small dense
# algebra of a (re)design 10x slower (set before numpy loads; this script only).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from verification.bench_rows_mpc import GOAL_C_S, GOAL_MEDIAN_S, GOAL_P99_S, run_benchmark  # noqa: E402


def _us(s):
    return s * 1e6


def report(r) -> list[str]:
    lines = [f"MPC benchmark {r['date']}: {r['vehicle']}, horizon {r['horizon']}, {r['rate_hz']:.0f} Hz, "
             f"{r['steps']} closed-loop states, {r['cores']} cores (load {', '.join(f'{x:.1f}' for x in r['load_average'] or [])}), "
             f"osqp {r['osqp_version']}",
             "| solver | n, m | median µs | p99 µs | max µs | CPU median / p99 µs | OSQP median µs | iterations median / p99 / max | fallbacks |",
             "|---|---|---|---|---|---|---|---|---|"]
    rows = [(f"ours, {k}", v) for k, v in r["ours"].items()] + [("textbook sparse, OSQP defaults", r["textbook_sparse"])]
    for name, v in rows:
        w = v["wall"]
        cpu = v["cpu"]
        lines.append(f"| {name} | {v['n']}, {v['m']} | {_us(w['median_s']):.1f} | {_us(w['p99_s']):.1f} | {_us(w['max_s']):.0f} | "
                     f"{_us(cpu['median_s']):.1f} / {_us(cpu['p99_s']):.1f} | "
                     f"{_us(v['osqp_run_time']['median_s']):.1f} | {v['iterations_median']:.0f} / {v['iterations_p99']:.0f} / "
                     f"{v['iterations_max']} | {v.get('fallbacks', 0)} |")
    for key in ("c", "c_O2", "c_float", "c_condensed"):
        c = r.get(key)
        if c and "wall" in c:
            w = c["wall"]
            lines.append(f"| OSQP-generated C, {c['formulation']} ({c['precision']}, {c['opt']}) | | {_us(w['median_s']):.1f} | "
                         f"{_us(w['p99_s']):.1f} | {_us(w['max_s']):.0f} | {_us(c['cpu']['median_s']):.1f} / "
                         f"{_us(c['cpu']['p99_s']):.1f} | | {c['iterations_median']:.0f} / - / {c['iterations_max']} | "
                         f"{c['fallbacks']} |")
        elif c:
            lines.append(f"C code ({key}) not timed: {c['error']}")
    lines.append(f"ratio textbook / ours ({r['best']}, the default): median {r['ratio_median']:.2f}x, p99 {r['ratio_p99']:.2f}x "
                 f"(CPU time p99 {r['ratio_cpu_p99']:.2f}x); "
                 f"goals: median <= {GOAL_MEDIAN_S * 1e6:.0f} µs, p99 <= {GOAL_P99_S * 1e6:.0f} µs (Python), "
                 f"C solve <= {GOAL_C_S * 1e6:.0f} µs")
    so = r["set_operating_point"]
    lines.append(f"operating-point update in place (DARE + QP matrices + OSQP update(Px, Ax)): median "
                 f"{so['update']['median_s'] * 1e3:.2f} ms; a new LinearMpc: {so['rebuild']['median_s'] * 1e3:.2f} ms")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="1000 states instead of 5000")
    p.add_argument("--json", action="store_true", help="print the numbers as JSON")
    p.add_argument("--no-c", action="store_true", help="skip the C code (no compiler)")
    a = p.parse_args(argv)
    r = run_benchmark(quick=a.quick, with_c=not a.no_c)
    print(json.dumps(r, indent=2) if a.json else "\n".join(report(r)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
