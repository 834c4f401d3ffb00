"""Does this machine give two processes twice the throughput of one?  (Row 6's question, isolated.)

    python3 benchmarks/bench_concurrency.py [--trials 30] [--duration 12]

Row 6 of ``tiltup bench`` times the quick campaign end to end with 1 and 2 workers; its speed-up
mixes the runner's overhead (spawn, imports, a design per worker) with what the machine gives two
busy processes.  This script removes the runner: it runs the same batch of quick-campaign trials
(``verification.trial.run_trials``, the trial function of a campaign chunk) in one fresh process,
then in two fresh processes at once, and prints each process's CPU and wall time of the batch
alone (design and imports excluded).  Identical work in both copies, so on two free, equal cores
both copies take the time of the single run and "throughput of two vs one" is 2.0.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

_CHILD = r'''
import json, os, sys, time, dataclasses
os.environ["OPENBLAS_NUM_THREADS"] = "1"
from plants.vehicle import load_vehicle
from verification.campaign import TrialSpec, load_campaign
from verification.trial import controller_design, run_trials
trials, duration = int(sys.argv[1]), float(sys.argv[2])
camp = dataclasses.replace(load_campaign("quick"), duration=duration)
controller_design(load_vehicle(camp.vehicle))          # outside the timed part
specs = [TrialSpec(i, camp.seed) for i in range(trials)]
c0, w0 = time.process_time(), time.perf_counter()
run_trials(camp, specs)
print(json.dumps({"cpu_s": time.process_time() - c0, "wall_s": time.perf_counter() - w0}))
'''


def _launch(trials: int, duration: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _CHILD, str(trials), str(duration)], stdout=subprocess.PIPE,
                            text=True)


def _result(proc: subprocess.Popen) -> dict:
    out, _ = proc.communicate()
    if proc.returncode != 0:
        raise SystemExit(f"bench_concurrency: a child process failed (exit {proc.returncode})")
    return json.loads(out.strip().splitlines()[-1])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=30, help="trials in the batch (default 30: a quick-campaign chunk)")
    ap.add_argument("--duration", type=float, default=12.0, help="s simulated per trial (default 12)")
    args = ap.parse_args(argv)
    if args.trials < 1 or not args.duration > 0:
        print("bench_concurrency: --trials must be >= 1 and --duration > 0 s", file=sys.stderr)
        return 2
    alone = _result(_launch(args.trials, args.duration))
    pair = [_launch(args.trials, args.duration) for _ in range(2)]
    both = [_result(p) for p in pair]
    print(f"{args.trials} quick-campaign trials x {args.duration:g} s per process")
    print(f"alone:           CPU {alone['cpu_s']:.1f} s, wall {alone['wall_s']:.1f} s")
    for k, b in enumerate(both):
        print(f"two at once, #{k + 1}: CPU {b['cpu_s']:.1f} s, wall {b['wall_s']:.1f} s")
    print(f"CPU per copy, at once / alone: {sum(b['cpu_s'] for b in both) / 2 / alone['cpu_s']:.2f}")
    print(f"throughput of two vs one: {2 * alone['wall_s'] / max(b['wall_s'] for b in both):.2f} (2.00 on two free, equal cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
